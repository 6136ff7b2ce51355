//! Training the expert (docs/models/expert.md, "Training"): the flow-matching loss of a batch
//! and the gradient of every expert tensor, recorded into one command encoder.
//!
//! ```text
//! x_t = t·ε + (1 − t)·a,  u = ε − a,  L = Σ w·(v(x_t, t) − u)² / Σ w   (w = 0 past an episode)
//! ```
//! Each sample has its own t, so the conditioning and the modulation are one row per sample
//! (group = C rows of action tokens), and every sample has its own visual and text memory. The
//! forward keeps what the backward needs (the tapes of nn::train); the backward runs the
//! sub-layers in reverse and adds every parameter's gradient into a gradient expert of the
//! same shape ([`Expert::zeros_like`]), which AdamW's moments are too.

use engine::ops::{self, Epilogue, Matmul, ModRows, View};
use engine::{Context, DType, Recorder, Tensor};

use super::{Block, Expert};
use crate::checkpoint::{NamedTensor, Result};
use crate::error::input_err;
use crate::flow;
use crate::nn::train::{
    gated_residual, gated_residual_backward, silu, silu_backward, zeros_like, AttentionTape,
    MlpTape,
};
use crate::nn::{Linear, Memory, PreNorm};

/// One training sample on the host: the frozen features, the normalised state and actions,
/// the noise and flow time, and which chunk steps are padding.
pub struct Sample<'a> {
    /// (cameras·T, vis_dim) in camera order, before `vis.cam_embed`.
    pub vis: &'a [f32],
    /// (L, txt_dim), the valid text tokens only.
    pub text: &'a [f32],
    pub state: &'a [f32],
    /// (C, A) normalised actions and noise.
    pub actions: &'a [f32],
    pub noise: &'a [f32],
    pub t: f64,
    /// (C): chunk steps past the episode's end (weight 0 in the loss).
    pub pad: &'a [bool],
}

/// A batch on the device, built by [`TrainBatch::new`] from [`Sample`]s.
pub struct TrainBatch {
    pub batch: usize,
    /// (B, nv, vis_dim).
    pub vis: Tensor,
    /// (B, L_max, txt_dim) zero-padded, with its (B, L_max) key mask when lengths differ.
    pub text: Tensor,
    pub text_mask: Option<Tensor>,
    /// (B, S).
    pub state: Tensor,
    /// (B, C, A): `x_t`, the target `u` and the loss weights.
    pub x_t: Tensor,
    pub target: Tensor,
    pub weights: Tensor,
    /// (B, d): sincos(t) of each sample.
    pub time_features: Tensor,
    /// Σ weights.
    pub denom: f64,
}

impl TrainBatch {
    pub fn new(
        ctx: &Context,
        config: &super::ExpertConfig,
        samples: &[Sample<'_>],
    ) -> Result<Self> {
        let c = config;
        let (cc, a) = (c.chunk, c.action_dim);
        let b = samples.len();
        let bad = |what: &str, i: usize, got: usize, want: String| {
            input_err(
                "training batch",
                format!("sample {i}: {what} has {got} values, expected {want}"),
            )
        };
        let Some(first) = samples.first() else {
            return Err(input_err("training batch", "no samples"));
        };
        let nv_len = first.vis.len();
        if nv_len == 0 || nv_len % (c.vis_dim * c.cameras) != 0 {
            return Err(bad(
                "vis",
                0,
                nv_len,
                format!("cameras × T × {}", c.vis_dim),
            ));
        }
        let lmax = samples
            .iter()
            .map(|s| s.text.len() / c.txt_dim)
            .max()
            .unwrap_or(0);
        let (mut vis, mut text, mut mask) = (Vec::new(), vec![0f32; b * lmax * c.txt_dim], vec![]);
        let (mut state, mut x_t, mut target, mut weights, mut times) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut denom = 0.0;
        for (i, s) in samples.iter().enumerate() {
            if s.vis.len() != nv_len {
                return Err(bad("vis", i, s.vis.len(), nv_len.to_string()));
            }
            let l = s.text.len() / c.txt_dim;
            if l == 0 || s.text.len() % c.txt_dim != 0 {
                return Err(bad(
                    "text",
                    i,
                    s.text.len(),
                    format!("L × {} with L ≥ 1", c.txt_dim),
                ));
            }
            for (what, got, want) in [
                ("state", s.state.len(), c.state_dim),
                ("actions", s.actions.len(), cc * a),
                ("noise", s.noise.len(), cc * a),
                ("pad", s.pad.len(), cc),
            ] {
                if got != want {
                    return Err(bad(what, i, got, want.to_string()));
                }
            }
            if !(0.0..=1.0).contains(&s.t) {
                return Err(input_err(
                    "training batch",
                    format!("sample {i}: flow time {} is outside [0, 1]", s.t),
                ));
            }
            vis.extend_from_slice(s.vis);
            text[i * lmax * c.txt_dim..][..s.text.len()].copy_from_slice(s.text);
            mask.extend((0..lmax).map(|j| (j < l) as u32));
            state.extend_from_slice(s.state);
            for (j, (e, act)) in s.noise.iter().zip(s.actions).enumerate() {
                let (e, act) = (*e as f64, *act as f64);
                x_t.push((s.t * e + (1.0 - s.t) * act) as f32);
                target.push((e - act) as f32);
                let w = if s.pad[j / a] { 0.0 } else { 1.0 };
                weights.push(w as f32);
                denom += w;
            }
            times.extend(flow::sinusoidal_time_embedding(s.t, c.width));
        }
        let ragged = mask.iter().any(|m| *m == 0);
        let nv = nv_len / c.vis_dim;
        Ok(TrainBatch {
            batch: b,
            vis: ctx.upload_f32(&[b, nv, c.vis_dim], &vis)?,
            text: ctx.upload_f32(&[b, lmax, c.txt_dim], &text)?,
            text_mask: ragged
                .then(|| ctx.upload_u32(&[b, lmax], &mask))
                .transpose()?,
            state: ctx.upload_f32(&[b, c.state_dim], &state)?,
            x_t: ctx.upload_f32(&[b, cc, a], &x_t)?,
            target: ctx.upload_f32(&[b, cc, a], &target)?,
            weights: ctx.upload_f32(&[b, cc, a], &weights)?,
            time_features: ctx.upload_f32(&[b, c.width], &times)?,
            denom,
        })
    }
}

impl TrainBatch {
    /// Replaces the text features with `text` computed on the device (a text encoder that
    /// trains): the same (B, L_max, txt_dim) as the samples' lengths gave, valid tokens first.
    pub fn set_text(&mut self, text: Tensor) -> Result<()> {
        if text.shape() != self.text.shape() {
            return Err(input_err(
                "training batch",
                format!(
                    "text features {:?}, expected {:?}",
                    text.shape(),
                    self.text.shape()
                ),
            ));
        }
        self.text = text;
        Ok(())
    }

    /// Replaces the visual features with `vis` (B, cameras·Tv, vis_dim) computed on the device
    /// (a vision encoder that trains; the samples' own `vis` may then be empty).
    pub fn set_vis(&mut self, vis: Tensor) -> Result<()> {
        match vis.shape() {
            [b, _, _] if *b == self.batch => {
                self.vis = vis;
                Ok(())
            }
            s => Err(input_err(
                "training batch",
                format!("visual features {s:?} for {} samples", self.batch),
            )),
        }
    }
}

/// A trainable tensor and the checkpoint names of its rows: one name, or several when layers
/// that read the same input are stacked as one GEMM (Q|K|V, K|V), each owning an equal share
/// of the rows.
pub struct Param<'a> {
    pub names: Vec<String>,
    pub tensor: &'a Tensor,
}

/// The training forward's loss and what its backward needs.
pub struct Forward {
    /// (1,).
    pub loss: Tensor,
    dv: Tensor,
    v0: Tensor,
    vn: Tensor,
    vp: Tensor,
    tn: Tensor,
    tp: Tensor,
    vkv: Vec<Tensor>,
    tkv: Vec<Tensor>,
    z_t: Tensor,
    h_t: Tensor,
    z_s: Tensor,
    h_s: Tensor,
    pre: Tensor,
    cond: Tensor,
    mods: Vec<Option<Tensor>>,
    fmod: Tensor,
    tapes: Vec<BlockTape>,
    h: Tensor,
    nf: Tensor,
}

/// What a block's backward needs: each sub-layer's input and output, and the sub-layers' tapes.
struct BlockTape {
    inputs: [Tensor; 4],
    outputs: [Tensor; 4],
    sa: AttentionTape,
    cv: AttentionTape,
    ct: AttentionTape,
    mlp: MlpTape,
}

/// A per-sample memory (B, len, 2d).
fn memory<'a>(kv: &'a Tensor, len: usize, mask: Option<&'a Tensor>, d: usize) -> Memory<'a> {
    Memory {
        kv,
        len,
        batch_stride: len * 2 * d,
        mask,
    }
}

/// The K/V projection of a block's visual (cv) or text cross-attention.
fn gkv(g: &Block, visual: bool) -> &Linear {
    let att = if visual { &g.cv } else { &g.ct };
    att.kv.as_ref().expect("cross K/V")
}

fn mod_rows(t: &Tensor) -> ModRows<'_> {
    ModRows {
        tensor: t,
        offset: 0,
        row_stride: t.cols(),
    }
}

fn zeroed(rec: &mut Recorder, shape: &[usize]) -> Result<Tensor> {
    let t = rec.context().empty(shape, DType::F32)?;
    ops::fill(rec, &t, 0.0)?;
    Ok(t)
}

/// `a + b`, where `a` may not exist yet.
fn sum_into(rec: &mut Recorder, acc: Option<Tensor>, x: Tensor) -> Result<Tensor> {
    Ok(match acc {
        Some(a) => ops::add(rec, &a, &x)?,
        None => x,
    })
}

impl Block {
    fn zeros_like(&self, ctx: &Context) -> Result<Block> {
        let [a, b, c, d] = &self.norms;
        Ok(Block {
            norms: [
                a.zeros_like(ctx)?,
                b.zeros_like(ctx)?,
                c.zeros_like(ctx)?,
                d.zeros_like(ctx)?,
            ],
            sa: self.sa.zeros_like(ctx)?,
            cv: self.cv.zeros_like(ctx)?,
            ct: self.ct.zeros_like(ctx)?,
            mlp: self.mlp.zeros_like(ctx)?,
            ada: self.ada.as_ref().map(|l| l.zeros_like(ctx)).transpose()?,
        })
    }

    #[allow(clippy::too_many_arguments)]
    fn forward_train(
        &self,
        rec: &mut Recorder,
        x: Tensor,
        m: Option<ModRows<'_>>,
        vis: Memory<'_>,
        txt: Memory<'_>,
        batch: usize,
        chunk: usize,
    ) -> Result<(Tensor, BlockTape)> {
        let [n_sa, n_cv, n_ct, n_mlp] = &self.norms;
        let x0 = x;
        let n = n_sa.forward(rec, &x0, m)?;
        let (u0, sa) = self.sa.self_attention_train(rec, &n, batch, chunk, None)?;
        let x1 = gated_residual(rec, &x0, &u0, n_sa.gate(m))?;
        let n = n_cv.forward(rec, &x1, m)?;
        let (u1, cv) = self.cv.cross_attention_train(rec, &n, batch, chunk, vis)?;
        let x2 = gated_residual(rec, &x1, &u1, n_cv.gate(m))?;
        let n = n_ct.forward(rec, &x2, m)?;
        let (u2, ct) = self.ct.cross_attention_train(rec, &n, batch, chunk, txt)?;
        let x3 = gated_residual(rec, &x2, &u2, n_ct.gate(m))?;
        let n = n_mlp.forward(rec, &x3, m)?;
        let (u3, mlp) = self.mlp.forward_train(rec, &n)?;
        let y = gated_residual(rec, &x3, &u3, n_mlp.gate(m))?;
        let tape = BlockTape {
            inputs: [x0, x1, x2, x3],
            outputs: [u0, u1, u2, u3],
            sa,
            cv,
            ct,
            mlp,
        };
        Ok((y, tape))
    }

    /// Returns dx; adds the block's parameter gradients into `grad`, the modulation's into
    /// `dm`, and writes the memories' gradients into `dvis` and `dtxt` (laid out as the
    /// memories).
    #[allow(clippy::too_many_arguments)]
    fn backward(
        &self,
        rec: &mut Recorder,
        tape: &BlockTape,
        m: Option<ModRows<'_>>,
        vis: Memory<'_>,
        txt: Memory<'_>,
        dy: Tensor,
        grad: &Block,
        dm: Option<ModRows<'_>>,
        dvis: &Tensor,
        dtxt: &Tensor,
    ) -> Result<Tensor> {
        let mut dx = dy;
        for s in (0..4).rev() {
            let norm: &PreNorm = &self.norms[s];
            let du =
                gated_residual_backward(rec, &tape.outputs[s], &dx, norm.gate(m), norm.gate(dm))?;
            let dn = match s {
                0 => self
                    .sa
                    .self_attention_backward(rec, &tape.sa, None, &du, &grad.sa)?,
                1 => self
                    .cv
                    .cross_attention_backward(rec, &tape.cv, vis, &du, &grad.cv, dvis)?,
                2 => self
                    .ct
                    .cross_attention_backward(rec, &tape.ct, txt, &du, &grad.ct, dtxt)?,
                _ => self.mlp.backward(rec, &tape.mlp, &du, &grad.mlp)?,
            };
            let dnorm = norm.backward(rec, &tape.inputs[s], m, &dn, &grad.norms[s], dm)?;
            dx = ops::add(rec, &dx, &dnorm)?;
        }
        Ok(dx)
    }

    fn params<'a>(&'a self, l: usize, out: &mut Vec<Param<'a>>) {
        let p = |s: &str| format!("blocks.{l}.{s}");
        if let Some(ada) = &self.ada {
            push_linear(out, &[p("ada")], ada);
        }
        for (s, norm) in self.norms.iter().enumerate() {
            if let PreNorm::Affine(n) = norm {
                push_norm(out, &p(&format!("norm_{}", super::SUBLAYERS[s])), n);
            }
        }
        let names = |att: &str, ws: &[&str]| -> Vec<String> {
            ws.iter().map(|w| p(&format!("{att}.{w}"))).collect()
        };
        push_linear(out, &names("sa", &["q", "k", "v"]), &self.sa.q);
        push_linear(out, &names("sa", &["o"]), &self.sa.o);
        for (att, a) in [("cv", &self.cv), ("ct", &self.ct)] {
            push_linear(out, &names(att, &["q"]), &a.q);
            push_linear(
                out,
                &names(att, &["k", "v"]),
                a.kv.as_ref().expect("cross K/V"),
            );
            push_linear(out, &names(att, &["o"]), &a.o);
        }
        let crate::nn::Mlp::Plain { fc1, fc2, .. } = &self.mlp else {
            unreachable!("the expert's MLP is plain")
        };
        push_linear(out, &[p("mlp.fc1")], fc1);
        push_linear(out, &[p("mlp.fc2")], fc2);
    }
}

fn push_linear<'a>(out: &mut Vec<Param<'a>>, prefixes: &[String], l: &'a Linear) {
    let names = |kind: &str| prefixes.iter().map(|p| format!("{p}.{kind}")).collect();
    out.push(Param {
        names: names("weight"),
        tensor: &l.w,
    });
    if let Some(b) = &l.b {
        out.push(Param {
            names: names("bias"),
            tensor: b,
        });
    }
}

impl Expert {
    /// An expert of the same shape with every tensor zero, in f32: the gradient of this one,
    /// or an AdamW moment.
    pub fn zeros_like(&self) -> Result<Expert> {
        let ctx = &self.ctx;
        Ok(Expert {
            fingerprint: 0,
            config: self.config.clone(),
            ctx: ctx.clone(),
            cam_embed: zeros_like(ctx, &self.cam_embed)?,
            vis_norm: self.vis_norm.zeros_like(ctx)?,
            vis_proj: self.vis_proj.zeros_like(ctx)?,
            txt_norm: self.txt_norm.zeros_like(ctx)?,
            txt_proj: self.txt_proj.zeros_like(ctx)?,
            state_fc1: self.state_fc1.zeros_like(ctx)?,
            state_fc2: self.state_fc2.zeros_like(ctx)?,
            time_fc1: self.time_fc1.zeros_like(ctx)?,
            time_fc2: self.time_fc2.zeros_like(ctx)?,
            in_proj: self.in_proj.zeros_like(ctx)?,
            pos_embed: zeros_like(ctx, &self.pos_embed)?,
            blocks: self
                .blocks
                .iter()
                .map(|b| b.zeros_like(ctx))
                .collect::<Result<_>>()?,
            final_ada: self.final_ada.zeros_like(ctx)?,
            final_norm: self.final_norm,
            head: self.head.zeros_like(ctx)?,
            cam_tables: Default::default(),
            time_tables: Default::default(),
        })
    }

    /// Every tensor of the expert, in the order of [`super::ExpertConfig::tensor_shapes`]
    /// except that stacked layers appear once.
    pub fn params(&self) -> Vec<Param<'_>> {
        let mut out = vec![Param {
            names: vec!["vis.cam_embed".into()],
            tensor: &self.cam_embed,
        }];
        push_norm(&mut out, "vis.norm", &self.vis_norm);
        push_linear(&mut out, &["vis.proj".into()], &self.vis_proj);
        push_norm(&mut out, "txt.norm", &self.txt_norm);
        for (p, l) in [
            ("txt.proj", &self.txt_proj),
            ("state.fc1", &self.state_fc1),
            ("state.fc2", &self.state_fc2),
            ("time.fc1", &self.time_fc1),
            ("time.fc2", &self.time_fc2),
            ("act.in_proj", &self.in_proj),
        ] {
            push_linear(&mut out, &[p.to_string()], l);
        }
        out.push(Param {
            names: vec!["act.pos_embed".into()],
            tensor: &self.pos_embed,
        });
        for (l, b) in self.blocks.iter().enumerate() {
            b.params(l, &mut out);
        }
        push_linear(&mut out, &["final.ada".into()], &self.final_ada);
        push_linear(&mut out, &["head".into()], &self.head);
        out
    }

    /// Every tensor under its checkpoint name and shape, read back from the device (stacked
    /// layers split into their rows), in [`super::ExpertConfig::tensor_shapes`] order.
    pub fn tensors(&self) -> Result<Vec<NamedTensor>> {
        let shapes: std::collections::HashMap<String, Vec<usize>> =
            self.config.tensor_shapes().into_iter().collect();
        let mut by_name = std::collections::HashMap::new();
        for p in self.params() {
            let data = self.ctx.read_f32(p.tensor)?;
            let share = data.len() / p.names.len();
            for (i, name) in p.names.iter().enumerate() {
                by_name.insert(name.clone(), data[i * share..(i + 1) * share].to_vec());
            }
        }
        Ok(self
            .config
            .tensor_shapes()
            .into_iter()
            .map(|(name, _)| NamedTensor {
                data: by_name.remove(&name).expect("every tensor is a parameter"),
                shape: shapes[&name].clone(),
                name,
            })
            .collect())
    }

    fn check_trainable(&self) -> Result<()> {
        if self.params().iter().any(|p| p.tensor.dtype() != DType::F32) {
            return Err(input_err(
                "expert",
                format!(
                    "weights are {:?}; training updates f32 weights (load the checkpoint as f32)",
                    self.weight_dtype()
                ),
            ));
        }
        Ok(())
    }

    /// Records the loss of `batch` and the backward: adds every tensor's gradient into `grad`
    /// (zero it first, [`Expert::zero`]) and returns the loss, a (1,) tensor.
    pub fn loss_and_grads(
        &self,
        rec: &mut Recorder,
        batch: &TrainBatch,
        grad: &Expert,
    ) -> Result<Tensor> {
        Ok(self.loss_and_grads_with_text(rec, batch, grad)?.0)
    }

    /// [`Expert::loss_and_grads`], and the gradient of the text features `batch.text`
    /// (B, L_max, txt_dim) for a text encoder that trains with the expert.
    pub fn loss_and_grads_with_text(
        &self,
        rec: &mut Recorder,
        batch: &TrainBatch,
        grad: &Expert,
    ) -> Result<(Tensor, Tensor)> {
        let (loss, dtext, _) = self.loss_and_grads_with_inputs(rec, batch, grad)?;
        Ok((loss, dtext))
    }

    /// [`Expert::loss_and_grads`], and the gradients of the text features and of the visual
    /// features `batch.vis` (B, cameras·Tv, vis_dim), for encoders that train with the expert.
    pub fn loss_and_grads_with_inputs(
        &self,
        rec: &mut Recorder,
        batch: &TrainBatch,
        grad: &Expert,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let f = self.forward_train(rec, batch)?;
        let loss = f.loss.clone();
        let (dtext, dvis) = self.backward(rec, batch, f, grad)?;
        Ok((loss, dtext, dvis))
    }

    /// Records the training forward of `batch`: the loss, and what the backward needs.
    pub fn forward_train(&self, rec: &mut Recorder, batch: &TrainBatch) -> Result<Forward> {
        self.check_trainable()?;
        let c = &self.config;
        let (b, cc, d, a) = (batch.batch, c.chunk, c.width, c.action_dim);
        let nv = batch.vis.shape()[1];
        let lt = batch.text.shape()[1];
        if batch.vis.cols() != c.vis_dim || nv % c.cameras != 0 || batch.x_t.shape() != [b, cc, a] {
            return Err(input_err(
                "training batch",
                format!(
                    "vis {:?} / x_t {:?} do not fit this expert",
                    batch.vis.shape(),
                    batch.x_t.shape()
                ),
            ));
        }
        // inputs at policy width, then every block's memories
        let cam = self.cam_broadcast(rec, b, nv)?;
        let v0 = ops::add(rec, &batch.vis, &cam)?;
        let vn = self.vis_norm.forward(rec, &v0)?;
        let vp = self.vis_proj.forward(rec, &vn, Epilogue::default())?;
        let tn = self.txt_norm.forward(rec, &batch.text)?;
        let tp = self.txt_proj.forward(rec, &tn, Epilogue::default())?;
        let mut vkv = Vec::with_capacity(c.blocks);
        let mut tkv = Vec::with_capacity(c.blocks);
        for blk in &self.blocks {
            vkv.push(blk.cv.keys_values(rec, &vp)?.reshape(&[b, nv, 2 * d])?);
            tkv.push(blk.ct.keys_values(rec, &tp)?.reshape(&[b, lt, 2 * d])?);
        }
        let mask = batch.text_mask.as_ref();
        // conditioning c = SiLU(time(sincos t) + state(s)) and the modulation, one row per sample
        let z_t = self
            .time_fc1
            .forward(rec, &batch.time_features, Epilogue::default())?;
        let h_t = silu(rec, &z_t)?;
        let e_t = self.time_fc2.forward(rec, &h_t, Epilogue::default())?;
        let z_s = self
            .state_fc1
            .forward(rec, &batch.state, Epilogue::default())?;
        let h_s = silu(rec, &z_s)?;
        let pre = self.state_fc2.forward(
            rec,
            &h_s,
            Epilogue {
                residual: Some(&e_t),
                ..Default::default()
            },
        )?;
        let cond = silu(rec, &pre)?;
        let mods = self
            .blocks
            .iter()
            .map(|blk| {
                blk.ada
                    .as_ref()
                    .map(|l| l.forward(rec, &cond, Epilogue::default()))
                    .transpose()
            })
            .collect::<Result<Vec<_>>>()?;
        let fmod = self.final_ada.forward(rec, &cond, Epilogue::default())?;
        // action tokens X = x_t·in_projᵀ + b + pos_embed
        let x = rec.context().empty(&[b * cc, d], DType::F32)?;
        let spec = Matmul {
            bias: self.in_proj.b.as_ref(),
            residual: Some(View::shared(&self.pos_embed, d)),
            ..Matmul::nt(
                b,
                cc,
                d,
                a,
                View::contiguous(&batch.x_t),
                View::shared(&self.in_proj.w, a),
            )
        };
        let rows = View {
            tensor: &x,
            offset: 0,
            row_stride: d,
            batch_stride: cc * d,
        };
        ops::matmul_into(rec, &spec, rows)?;
        let mut h = x;
        let mut tapes = Vec::with_capacity(c.blocks);
        for (l, blk) in self.blocks.iter().enumerate() {
            let m = mods[l].as_ref().map(mod_rows);
            let (y, tape) = blk.forward_train(
                rec,
                h,
                m,
                memory(&vkv[l], nv, None, d),
                memory(&tkv[l], lt, mask, d),
                b,
                cc,
            )?;
            tapes.push(tape);
            h = y;
        }
        let nf = self.final_norm.forward(rec, &h, mod_rows(&fmod))?;
        let v = self.head.forward(rec, &nf, Epilogue::default())?;
        let v = v.reshape(&[b, cc, a])?;
        let (loss, dv) = ops::mse_weighted(rec, &v, &batch.target, &batch.weights, batch.denom)?;
        Ok(Forward {
            loss,
            dv,
            v0,
            vn,
            vp,
            tn,
            tp,
            vkv,
            tkv,
            z_t,
            h_t,
            z_s,
            h_s,
            pre,
            cond,
            mods,
            fmod,
            tapes,
            h,
            nf,
        })
    }

    /// Records the backward of [`Expert::forward_train`], adding every tensor's gradient into
    /// `grad`; returns the gradients of the text features `batch.text` and of the visual
    /// features `batch.vis` (the cameras' embedding is added to them: its gradient is theirs).
    pub fn backward(
        &self,
        rec: &mut Recorder,
        batch: &TrainBatch,
        f: Forward,
        grad: &Expert,
    ) -> Result<(Tensor, Tensor)> {
        let Forward {
            dv,
            v0,
            vn,
            vp,
            tn,
            tp,
            vkv,
            tkv,
            z_t,
            h_t,
            z_s,
            h_s,
            pre,
            cond,
            mods,
            fmod,
            tapes,
            h,
            nf,
            ..
        } = f;
        let c = &self.config;
        let (b, cc, d, a) = (batch.batch, c.chunk, c.width, c.action_dim);
        let (nv, lt) = (batch.vis.shape()[1], batch.text.shape()[1]);
        let mask = batch.text_mask.as_ref();
        let dv = dv.reshape(&[b * cc, a])?;
        let dnf = self.head.backward_dx(rec, &nf, &dv, &grad.head)?;
        let dfmod = zeroed(rec, fmod.shape())?;
        let mut dh = self
            .final_norm
            .backward(rec, &h, mod_rows(&fmod), &dnf, mod_rows(&dfmod))?;
        let mut dcond = self
            .final_ada
            .backward_dx(rec, &cond, &dfmod, &grad.final_ada)?;
        let (mut dvp, mut dtp) = (None, None);
        for (l, blk) in self.blocks.iter().enumerate().rev() {
            let m = mods[l].as_ref().map(mod_rows);
            let dm = mods[l]
                .as_ref()
                .map(|t| zeroed(rec, t.shape()))
                .transpose()?;
            let dvkv = rec.context().empty(vkv[l].shape(), DType::F32)?;
            let dtkv = rec.context().empty(tkv[l].shape(), DType::F32)?;
            dh = blk.backward(
                rec,
                &tapes[l],
                m,
                memory(&vkv[l], nv, None, d),
                memory(&tkv[l], lt, mask, d),
                dh,
                &grad.blocks[l],
                dm.as_ref().map(mod_rows),
                &dvkv,
                &dtkv,
            )?;
            let dvkv = dvkv.reshape(&[b * nv, 2 * d])?;
            let dtkv = dtkv.reshape(&[b * lt, 2 * d])?;
            let x = gkv(blk, true).backward_dx(rec, &vp, &dvkv, gkv(&grad.blocks[l], true))?;
            dvp = Some(sum_into(rec, dvp, x)?);
            let x = gkv(blk, false).backward_dx(rec, &tp, &dtkv, gkv(&grad.blocks[l], false))?;
            dtp = Some(sum_into(rec, dtp, x)?);
            if let (Some(ada), Some(dm)) = (&blk.ada, &dm) {
                let g = grad.blocks[l]
                    .ada
                    .as_ref()
                    .expect("gradient mirrors the block");
                let x = ada.backward_dx(rec, &cond, dm, g)?;
                dcond = ops::add(rec, &dcond, &x)?;
            }
        }
        // the action tokens: in_proj, and pos_embed summed over the batch
        let dh2 = dh.reshape(&[b * cc, d])?;
        let x_rows = batch.x_t.reshape(&[b * cc, a])?;
        self.in_proj
            .backward(rec, &x_rows, &dh2, &grad.in_proj, false)?;
        let per_sample = View {
            tensor: &dh2,
            offset: 0,
            row_stride: cc * d,
            batch_stride: 0,
        };
        let pos_out = View {
            tensor: &grad.pos_embed,
            offset: 0,
            row_stride: cc * d,
            batch_stride: 0,
        };
        ops::row_group_sums_into(rec, per_sample, b, cc * d, 1, pos_out, true)?;
        // conditioning
        let dpre = silu_backward(rec, &pre, &dcond)?;
        let dh_t = self
            .time_fc2
            .backward_dx(rec, &h_t, &dpre, &grad.time_fc2)?;
        let dz_t = silu_backward(rec, &z_t, &dh_t)?;
        self.time_fc1
            .backward(rec, &batch.time_features, &dz_t, &grad.time_fc1, false)?;
        let dh_s = self
            .state_fc2
            .backward_dx(rec, &h_s, &dpre, &grad.state_fc2)?;
        let dz_s = silu_backward(rec, &z_s, &dh_s)?;
        self.state_fc1
            .backward(rec, &batch.state, &dz_s, &grad.state_fc1, false)?;
        // text and visual inputs
        let dtp = dtp.expect("at least one block");
        let dtn = self.txt_proj.backward_dx(rec, &tn, &dtp, &grad.txt_proj)?;
        let dtext = self
            .txt_norm
            .backward(rec, &batch.text, &dtn, &grad.txt_norm)?;
        let dvp = dvp.expect("at least one block");
        let dvn = self.vis_proj.backward_dx(rec, &vn, &dvp, &grad.vis_proj)?;
        let dv0 = self.vis_norm.backward(rec, &v0, &dvn, &grad.vis_norm)?;
        // cam_embed: sum over each camera's tokens, then over the batch
        let vd = c.vis_dim;
        let per_cam = rec.context().empty(&[b * c.cameras, vd], DType::F32)?;
        ops::row_group_sums_into(
            rec,
            View::shared(&dv0, vd),
            b * nv,
            vd,
            b * c.cameras,
            View::contiguous(&per_cam),
            false,
        )?;
        let cam_out = View {
            tensor: &grad.cam_embed,
            offset: 0,
            row_stride: c.cameras * vd,
            batch_stride: 0,
        };
        let per_env = View {
            tensor: &per_cam,
            offset: 0,
            row_stride: c.cameras * vd,
            batch_stride: 0,
        };
        ops::row_group_sums_into(rec, per_env, b, c.cameras * vd, 1, cam_out, true)?;
        Ok((dtext, dv0))
    }

    /// Sets every tensor to zero (a gradient before accumulating into it).
    pub fn zero(&self, rec: &mut Recorder) -> Result<()> {
        for p in self.params() {
            ops::fill(rec, p.tensor, 0.0)?;
        }
        Ok(())
    }
}

fn push_norm<'a>(out: &mut Vec<Param<'a>>, prefix: &str, n: &'a crate::nn::LayerNorm) {
    for (kind, t) in [("weight", &n.w), ("bias", &n.b)] {
        if let Some(t) = t {
            out.push(Param {
                names: vec![format!("{prefix}.{kind}")],
                tensor: t,
            });
        }
    }
}
