//! `paravla train grad`: the loss and every trainable tensor's gradient for one batch with
//! explicit noise and flow times, for checking against other implementations
//! (docs/training.md, "Checking gradients").
//!
//! Input safetensors (f32): `vis` (N, cameras·Tv, Dv) the vision encoder's last hidden state
//! per camera before `vis.cam_embed`; `text` (N, L, Dt) and `text_mask` (N, L), 1 for valid
//! tokens (valid tokens first); `state` (N, S) and `actions` (N, C, A) raw (normalised inside
//! with the checkpoint's statistics); `noise` (N, C, A); `t` (N); optionally `action_is_pad`
//! (N, C), 1 past the episode's end. Output: `loss` (a scalar) and `grad.<name>` for every
//! tensor of model.safetensors but `normalization.*`.
//!
//! With `text_ids` (N, L) (token ids as f32, padding after the valid tokens) in place of
//! `text`, the text features come from the policy's BERT text encoder as it trains
//! (`train_text_encoder`), and the output also holds `grad.text_encoder.<name>` for every
//! tensor of that encoder's folder.

use std::path::Path;

use engine::Context;
use models::checkpoint::NamedTensor;
use models::expert::{Sample, TrainBatch};
use models::paravla::EncoderSource;
use models::t5::TokenBatch;
use safetensors::SafeTensors;

use crate::error::{file_err, Result};
use crate::trainer::TextTraining;

fn tensor(
    file: &str,
    st: &SafeTensors<'_>,
    name: &str,
    rank: usize,
) -> Result<(Vec<f32>, Vec<usize>)> {
    let t = st
        .tensor(name)
        .map_err(|_| file_err(file, format!("tensor `{name}` is missing")))?;
    if t.dtype() != safetensors::Dtype::F32 || t.shape().len() != rank {
        return Err(file_err(
            file,
            format!(
                "tensor `{name}` is {:?} {:?}; expected F32 of rank {rank}",
                t.dtype(),
                t.shape()
            ),
        ));
    }
    Ok((bytemuck::pod_collect_to_vec(t.data()), t.shape().to_vec()))
}

/// Integer-valued tensors (token ids, masks) as i64, from any integer, bool or f32 dtype.
fn integers(
    file: &str,
    st: &SafeTensors<'_>,
    name: &str,
    rank: usize,
) -> Result<(Vec<i64>, Vec<usize>)> {
    use safetensors::Dtype;
    let t = st
        .tensor(name)
        .map_err(|_| file_err(file, format!("tensor `{name}` is missing")))?;
    if t.shape().len() != rank {
        return Err(file_err(
            file,
            format!("tensor `{name}` is {:?}; expected rank {rank}", t.shape()),
        ));
    }
    let d = t.data();
    let v: Vec<i64> = match t.dtype() {
        Dtype::I64 => bytemuck::pod_collect_to_vec(d),
        Dtype::I32 => bytemuck::pod_collect_to_vec::<u8, i32>(d)
            .into_iter()
            .map(i64::from)
            .collect(),
        Dtype::U8 | Dtype::BOOL => d.iter().map(|&x| x as i64).collect(),
        Dtype::F32 => {
            let f: Vec<f32> = bytemuck::pod_collect_to_vec(d);
            if let Some(x) = f.iter().find(|x| x.fract() != 0.0 || !x.is_finite()) {
                return Err(file_err(
                    file,
                    format!("tensor `{name}` holds {x}, not an integer"),
                ));
            }
            f.into_iter().map(|x| x as i64).collect()
        }
        other => {
            return Err(file_err(
                file,
                format!("tensor `{name}` is {other:?}; expected I64, I32, U8, BOOL or F32"),
            ))
        }
    };
    Ok((v, t.shape().to_vec()))
}

/// SmolVLA's batch as lerobot 0.4.4's `SmolVLAPolicy.forward(batch, noise, time)` takes it
/// after its processor (docs/training.md, "SmolVLA"): per camera of the config
/// `observation.images.<name>` (N, 3, H, W) f32 in [0, 1]; `observation.state` (N, state_dim)
/// normalised; `observation.language.tokens` and `observation.language.attention_mask`
/// (N, L) (any integer dtype); `action` (N, chunk, action_dim) normalised; `noise` (N, chunk,
/// max_action_dim); `time` (N); GSR and Native+T5 also `text_features` (N, Lt, Dt) and
/// `text_mask` (N, Lt).
fn smolvla(ctx: &Context, policy: &Path, batch: &Path) -> Result<(f64, Vec<NamedTensor>)> {
    let p = models::smolvla::SmolVla::load(ctx, policy)?;
    let c = &p.config;
    let file = batch.display().to_string();
    let bytes = std::fs::read(batch).map_err(|e| file_err(&file, e))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| file_err(&file, e))?;
    let mut images = Vec::new();
    let mut size = None;
    for cam in &c.cameras {
        let (img, s) = tensor(&file, &st, cam, 4)?;
        if s[1] != 3 || size.is_some_and(|z| z != (s[0], s[2], s[3])) {
            return Err(file_err(
                &file,
                format!("tensor `{cam}` is {s:?}; every camera is (N, 3, H, W) of one size"),
            ));
        }
        size = Some((s[0], s[2], s[3]));
        images.push(img);
    }
    let (n, h, w) = size.ok_or_else(|| file_err(policy.display(), "the policy has no camera"))?;
    let (state, _) = tensor(&file, &st, "observation.state", 2)?;
    let (tokens, ts) = integers(&file, &st, "observation.language.tokens", 2)?;
    let (mask, ms) = integers(&file, &st, "observation.language.attention_mask", 2)?;
    if ms != ts || ts[0] != n {
        return Err(file_err(
            &file,
            format!("the language tokens {ts:?} and mask {ms:?} are not (N = {n}, L) both"),
        ));
    }
    let (actions, _) = tensor(&file, &st, "action", 3)?;
    let (noise, _) = tensor(&file, &st, "noise", 3)?;
    let (time, _) = tensor(&file, &st, "time", 1)?;
    let text = if st.names().iter().any(|k| *k == "text_features") {
        let (f, fs) = tensor(&file, &st, "text_features", 3)?;
        let (m, mshape) = integers(&file, &st, "text_mask", 2)?;
        if mshape != fs[..2] {
            return Err(file_err(
                &file,
                format!("`text_mask` is {mshape:?}, the features {fs:?}"),
            ));
        }
        Some((
            f,
            m.iter().map(|&x| (x != 0) as u32).collect::<Vec<_>>(),
            fs[1],
        ))
    } else {
        None
    };
    let as_ids = |v: &[i64], name: &str| -> Result<Vec<u32>> {
        v.iter()
            .map(|&x| u32::try_from(x).map_err(|_| file_err(&file, format!("`{name}` holds {x}"))))
            .collect()
    };
    let tokens = as_ids(&tokens, "observation.language.tokens")?;
    let mask: Vec<u32> = mask.iter().map(|&x| (x != 0) as u32).collect();
    let x = models::smolvla::SmolVlaBatch {
        batch: n,
        images: images.iter().map(|v| v.as_slice()).collect(),
        image_size: (h, w),
        state: &state,
        tokens: &tokens,
        token_mask: &mask,
        tokens_len: ts[1],
        noise: &noise,
        text: text
            .as_ref()
            .map(|(f, m, l)| models::smolvla::TextFeatures {
                features: f,
                mask: m,
                len: *l,
            }),
        grounding_off: false,
        lang_slots: None,
    };
    let (loss, mut grads) = p.loss_and_gradients(&x, &actions, &time)?;
    for g in &mut grads {
        g.name = format!("grad.{}", g.name);
    }
    Ok((loss, grads))
}

/// The loss and the gradients of the policy folder's trainable tensors on the batch file
/// (ParaVLA's expert, or SmolVLA's in lerobot's batch format).
pub fn loss_and_gradients(
    ctx: &Context,
    policy: &Path,
    batch: &Path,
) -> Result<(f64, Vec<NamedTensor>)> {
    if models::registry::model_type(policy).as_deref() == Some("smolvla") {
        return smolvla(ctx, policy, batch);
    }
    let (cfg, expert, norm) = models::paravla::load_expert(ctx, policy, true)?;
    let c = expert.config.clone();
    let file = batch.display().to_string();
    let bytes = std::fs::read(batch).map_err(|e| file_err(&file, e))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| file_err(&file, e))?;
    let (vis, vs) = tensor(&file, &st, "vis", 3)?;
    let trains_text = st.names().iter().any(|k| *k == "text_ids");
    let (text, ts, text_ids) = if trains_text {
        let (ids, is) = tensor(&file, &st, "text_ids", 2)?;
        // placeholder features: only their lengths matter, the encoder replaces them
        let zeros = vec![0f32; is[0] * is[1] * c.txt_dim];
        (zeros, vec![is[0], is[1], c.txt_dim], Some(ids))
    } else {
        let (text, ts) = tensor(&file, &st, "text", 3)?;
        (text, ts, None)
    };
    let (mask, ms) = tensor(&file, &st, "text_mask", 2)?;
    let (state, ss) = tensor(&file, &st, "state", 2)?;
    let (actions, as_) = tensor(&file, &st, "actions", 3)?;
    let (noise, ns) = tensor(&file, &st, "noise", 3)?;
    let (t, tt) = tensor(&file, &st, "t", 1)?;
    let n = vs[0];
    let (cc, a) = (c.chunk, c.action_dim);
    let pad = if st.names().iter().any(|k| *k == "action_is_pad") {
        let (p, ps) = tensor(&file, &st, "action_is_pad", 2)?;
        if ps != [n, cc] {
            return Err(file_err(
                &file,
                format!("`action_is_pad` is {ps:?}, expected [{n}, {cc}]"),
            ));
        }
        p.iter().map(|v| *v != 0.0).collect()
    } else {
        vec![false; n * cc]
    };
    let want = [
        ("text", ts[0], ts.get(2).copied() == Some(c.txt_dim)),
        ("text_mask", ms[0], ms.get(1) == ts.get(1)),
        ("state", ss[0], ss[1] == c.state_dim),
        ("actions", as_[0], as_[1..] == [cc, a]),
        ("noise", ns[0], ns[1..] == [cc, a]),
        ("t", tt[0], true),
    ];
    for (name, rows, ok) in want {
        if rows != n || !ok {
            return Err(file_err(
                &file,
                format!("tensor `{name}` does not fit N = {n} samples of this expert (C {cc}, A {a}, S {}, Dt {})", c.state_dim, c.txt_dim),
            ));
        }
    }
    let l = ts[1];
    let (per_vis, per_text) = (vs[1] * vs[2], l * c.txt_dim);
    let mut lens = Vec::with_capacity(n);
    for i in 0..n {
        let row = &mask[i * l..(i + 1) * l];
        let len = row.iter().take_while(|m| **m != 0.0).count();
        if row[len..].iter().any(|m| *m != 0.0) || len == 0 {
            return Err(file_err(
                &file,
                format!("`text_mask` row {i}: valid tokens must come first, at least one"),
            ));
        }
        lens.push(len);
    }
    let norm_state: Vec<Vec<f32>> = state
        .chunks_exact(c.state_dim)
        .map(|s| norm.state(&s.iter().map(|v| *v as f64).collect::<Vec<_>>()))
        .collect();
    let norm_actions: Vec<f32> = actions
        .iter()
        .enumerate()
        .map(|(i, v)| {
            ((*v as f64 - norm.action_mean[i % a] as f64) / norm.action_std[i % a] as f64) as f32
        })
        .collect();
    let samples: Vec<Sample<'_>> = (0..n)
        .map(|i| Sample {
            vis: &vis[i * per_vis..(i + 1) * per_vis],
            text: &text[i * per_text..i * per_text + lens[i] * c.txt_dim],
            state: &norm_state[i],
            actions: &norm_actions[i * cc * a..(i + 1) * cc * a],
            noise: &noise[i * cc * a..(i + 1) * cc * a],
            t: t[i] as f64,
            pad: &pad[i * cc..(i + 1) * cc],
        })
        .collect();
    let mut tb = TrainBatch::new(ctx, &c, &samples)?;
    let grads = expert.zeros_like()?;
    let mut rec = ctx.recorder("train grad");
    grads.zero(&mut rec)?;
    let (loss, text) = match &text_ids {
        None => (expert.loss_and_grads(&mut rec, &tb, &grads)?, None),
        Some(ids) => {
            let src = match &cfg.text_encoder {
                EncoderSource::Folder { path } if path.is_absolute() => path.clone(),
                EncoderSource::Folder { path } => policy.join(path),
                EncoderSource::Random { .. } => {
                    return Err(file_err(
                        policy.display(),
                        "`text_ids` needs a BERT text encoder folder to train",
                    ))
                }
            };
            let tt = TextTraining::load(ctx, &src)?;
            tt.grads.zero(&mut rec)?;
            let seqs: Vec<Vec<u32>> = (0..n)
                .map(|i| {
                    ids[i * l..i * l + lens[i]]
                        .iter()
                        .map(|v| *v as u32)
                        .collect()
                })
                .collect();
            let (y, tape) = tt.model.forward_train(&mut rec, &TokenBatch::pad(&seqs))?;
            tb.set_text(y)?;
            let (loss, dtext) = expert.loss_and_grads_with_text(&mut rec, &tb, &grads)?;
            tt.model.backward(&mut rec, tape, &dtext, &tt.grads)?;
            (loss, Some(tt))
        }
    };
    let r = rec.read(&loss);
    rec.submit();
    let loss = r.wait()?[0] as f64;
    let mut out = grads.tensors()?;
    for g in &mut out {
        g.name = format!("grad.{}", g.name);
    }
    if let Some(tt) = text {
        for mut g in tt.grads.tensors()? {
            g.name = format!("grad.text_encoder.{}", g.name);
            out.push(g);
        }
    }
    Ok((loss, out))
}

/// Writes `loss` (a 0-d tensor) and the gradients to `out`.
pub fn write(out: &Path, loss: f64, grads: &[NamedTensor]) -> Result<()> {
    let mut all = vec![NamedTensor {
        name: "loss".into(),
        shape: vec![],
        data: vec![loss as f32],
    }];
    all.extend(grads.iter().cloned());
    Ok(models::checkpoint::write_tensors(out, &all)?)
}
