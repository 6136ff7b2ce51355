//! SmolVLA on the engine, exact to lerobot 0.4.4's `SmolVLAPolicy` (lerobot/policies/smolvla/
//! modeling_smolvla.py and smolvlm_with_expert.py; docs/models/smolvla.md):
//!
//! ```text
//! per camera:  v = connector(SigLIP(resize_with_pad(img)·2 − 1))          (B, T, D)
//! prefix     = [v₁·√D ; v₂·√D ; embed(lang)·√D ; state_proj(pad₃₂(state))]
//!              image and language tokens attend each other; the state token attends all
//! VLM layer l (first num_vlm_layers of SmolLM2): x += o(attn(RoPE(q), RoPE(k), v)) with
//!              q, k, v = proj(RMSNorm(x)); x += down(silu(gate(h)) ⊙ up(h)), h = RMSNorm(x);
//!              its RoPE'd K and V are cached
//! Euler from x₁ = noise, dt = −1/steps:   x ← x + dt · v_θ(x, t)
//! v_θ:  s = mlp_out(silu(mlp_in([action_in(x) ; sincos(t)])))             (B, chunk, W)
//!       expert layer l (where it has one): self-attention layers attend [cached K/V of VLM
//!       layer l ; their own K/V] (actions causal among themselves); cross-attention layers
//!       attend k_proj(K_l), v_proj(V_l) of the prefix; then the SwiGLU MLP;
//!       v = action_out(RMSNorm(s))
//! ```
//! RoPE positions count the prefix's valid tokens (cumsum of the pad mask − 1); the actions
//! continue them in self-attention layers and restart at 0 in cross-attention layers, as
//! lerobot does. One recording (one submit) per control step: the prefix once, then every Euler
//! step reusing its K/V.

pub mod config;
pub mod init;
pub mod policy;
pub mod tokens;
pub mod train;
pub mod vision;

use std::path::Path;

use engine::ops::{self, Activation, Attention as AttentionSpec, Epilogue, Matmul, Strided, View};
use engine::{Context, DType, Tensor};

pub use config::{load_config, SmolVlaConfig};
pub use policy::SmolVlaPolicy;
use vision::Vision;

use crate::checkpoint::{Checkpoint, Weights};
use crate::error::{file_err, input_err, Result};
use crate::nn::{LayerNorm, Linear, Mlp};
use train::{ExpertLayerTape, ExpertTape, GroundingTape, PrefixTape, VlmLayerTape};

/// One decoder layer's weights (the VLM's and the expert's have the same parts; a
/// cross-attention expert layer's K/V projections read the VLM's K/V width instead of its own).
struct DecoderLayer {
    norm1: LayerNorm,
    /// Q, K, V stacked (self-attention), or Q alone (cross-attention).
    q: Linear,
    /// Cross-attention: K and V projections of the prefix's cached K and V.
    k: Option<Linear>,
    v: Option<Linear>,
    o: Linear,
    norm2: LayerNorm,
    mlp: Mlp,
}

/// A tensor name inside the checkpoint, whatever its top prefix (`model.` as lerobot saves it,
/// `model._orig_mod.` from a compiled model).
struct Names {
    prefix: String,
}

impl Names {
    fn of(&self, s: &str) -> String {
        format!("{}{s}", self.prefix)
    }
}

fn load_layer(
    w: &Weights,
    n: &Names,
    base: &str,
    c: &SmolVlaConfig,
    hidden: usize,
    intermediate: usize,
    cross: bool,
) -> Result<DecoderLayer> {
    let t = &c.text;
    let p = |s: &str| n.of(&format!("{base}.{s}"));
    let (qd, kvd) = (t.heads * t.head_dim, t.kv_heads * t.head_dim);
    let (q, k, v) = if cross {
        (
            Linear::load_no_bias(w, &p("self_attn.q_proj"), qd, hidden)?,
            Some(Linear::load_no_bias(w, &p("self_attn.k_proj"), kvd, kvd)?),
            Some(Linear::load_no_bias(w, &p("self_attn.v_proj"), kvd, kvd)?),
        )
    } else {
        let names: Vec<String> = ["q_proj", "k_proj", "v_proj"]
            .iter()
            .map(|s| p(&format!("self_attn.{s}")))
            .collect();
        (Linear::fused(w, &names, hidden, false)?, None, None)
    };
    Ok(DecoderLayer {
        norm1: LayerNorm::t5_rms(w, &p("input_layernorm.weight"), hidden, t.eps)?,
        q,
        k,
        v,
        o: Linear::load_no_bias(w, &p("self_attn.o_proj"), hidden, qd)?,
        norm2: LayerNorm::t5_rms(w, &p("post_attention_layernorm.weight"), hidden, t.eps)?,
        mlp: Mlp::Gated {
            up: Linear::fused(w, &[p("mlp.gate_proj"), p("mlp.up_proj")], hidden, false)?,
            down: Linear::load_no_bias(w, &p("mlp.down_proj"), hidden, intermediate)?,
            act: Activation::Silu,
        },
    })
}

/// The grounding of GSR and Native+T5 (spec §5.2; tests/reference/smolvla_gsr.py):
/// h~ = h + g·out(attn(q(LN_q(h)), kv(LN_kv(proj(T))))), 8 heads by default, over the language
/// slots of the prefix after the √D scaling.
struct Grounding {
    proj: Linear,
    ln_q: LayerNorm,
    ln_kv: LayerNorm,
    /// nn.MultiheadAttention's in_proj split: Q rows, then K and V rows (one GEMM).
    q: Linear,
    kv: Linear,
    o: Linear,
    /// g broadcast over the width (the out projection's per-column factor).
    gate: Tensor,
    /// g itself (1,), the trained parameter ([`SmolVla::record_gate_refresh`] broadcasts it).
    gate_scalar: Tensor,
    heads: usize,
    text_width: usize,
}

impl Grounding {
    fn load(
        ctx: &Context,
        w: &Weights,
        ck: &Checkpoint,
        n: &Names,
        width: usize,
        heads: usize,
    ) -> Result<Grounding> {
        let name = n.of("gsr.proj.weight");
        let text_width = match ck.shape(&name).as_deref() {
            Some([o, t]) if *o == width => *t,
            other => {
                return Err(file_err(
                    ck.folder.display(),
                    format!("`{name}` is {other:?}, expected ({width}, text width): a GSR checkpoint needs its grounding tensors"),
                ))
            }
        };
        if heads == 0 || width % heads != 0 {
            return Err(file_err(
                ck.folder.display(),
                format!("`gsr.heads` {heads} does not divide the width {width}"),
            ));
        }
        let inw = w.host(&n.of("gsr.attn.in_proj_weight"), &[3 * width, width])?;
        let inb = w.host(&n.of("gsr.attn.in_proj_bias"), &[3 * width])?;
        let split = |rows: std::ops::Range<usize>| -> Result<Linear> {
            Ok(Linear {
                w: ctx.upload_f32(
                    &[rows.len(), width],
                    &inw[rows.start * width..rows.end * width],
                )?,
                b: Some(ctx.upload_f32(&[rows.len()], &inb[rows.clone()])?),
            })
        };
        let g = w.host(&n.of("gsr.gate"), &[1])?[0];
        Ok(Grounding {
            proj: Linear::load(w, &n.of("gsr.proj"), width, text_width)?,
            ln_q: LayerNorm::load(w, &n.of("gsr.ln_q"), width, 1e-5)?,
            ln_kv: LayerNorm::load(w, &n.of("gsr.ln_kv"), width, 1e-5)?,
            q: split(0..width)?,
            kv: split(width..3 * width)?,
            // f32 like the gate it is scaled by (a matmul's bias and column factor share a dtype)
            o: Linear {
                w: ctx.upload_f32(
                    &[width, width],
                    &w.host(&n.of("gsr.attn.out_proj.weight"), &[width, width])?,
                )?,
                b: Some(ctx.upload_f32(
                    &[width],
                    &w.host(&n.of("gsr.attn.out_proj.bias"), &[width])?,
                )?),
            },
            gate: ctx.upload_f32(&[width], &vec![g; width])?,
            gate_scalar: ctx.upload_f32(&[1], &[g])?,
            heads,
            text_width,
        })
    }

    /// The grounded language slots (B, L, W) of `h` (B, L, W) given the text features; with a
    /// tape, what the backward needs (train.rs).
    fn forward(
        &self,
        rec: &mut engine::Recorder,
        h: &Tensor,
        text: &Tensor,
        mask: &Tensor,
        tape: Option<&mut Option<GroundingTape>>,
    ) -> Result<Tensor> {
        let (b, l, wd) = (h.shape()[0], h.shape()[1], h.shape()[2]);
        let lt = text.shape()[1];
        let hn = self.ln_q.forward(rec, h)?;
        let q = self.q.forward(rec, &hn, Epilogue::default())?;
        let p = self.proj.forward(rec, text, Epilogue::default())?;
        let pn = self.ln_kv.forward(rec, &p)?;
        let kv = self.kv.forward(rec, &pn, Epilogue::default())?;
        let spec = self.attention_spec(&q, &kv, mask, b, l, lt, wd);
        let ctx = rec.context().clone();
        let a = ctx.empty(&[b, l, wd], DType::F32)?;
        let Some(slot) = tape else {
            ops::attention_into(rec, &spec, View::contiguous(&a))?;
            return self.o.forward(
                rec,
                &a,
                Epilogue {
                    scale: Some(&self.gate),
                    residual: Some(h),
                    ..Default::default()
                },
            );
        };
        // training: the ungated output u is kept for the gate's gradient Σ dy ⊙ u
        let stats = ctx.empty(&[b, self.heads, l, 2], DType::F32)?;
        ops::attention_with_stats_into(rec, &spec, View::contiguous(&a), &stats)?;
        let u = self.o.forward(rec, &a, Epilogue::default())?;
        let out = crate::nn::train::gated_residual(rec, h, &u, Some(self.gate_columns()))?;
        *slot = Some(GroundingTape {
            h: h.clone(),
            hn,
            q,
            text: text.clone(),
            p,
            pn,
            kv,
            a,
            stats,
            u,
            mask: mask.clone(),
        });
        Ok(out)
    }

    /// The slots' queries `q` (B, L, W) over the text's keys and values `kv` (B, Lt, [K | V]).
    #[allow(clippy::too_many_arguments)]
    fn attention_spec<'a>(
        &self,
        q: &'a Tensor,
        kv: &'a Tensor,
        mask: &'a Tensor,
        b: usize,
        l: usize,
        lt: usize,
        wd: usize,
    ) -> AttentionSpec<'a> {
        let hd = wd / self.heads;
        let k = View {
            tensor: kv,
            offset: 0,
            row_stride: 2 * wd,
            batch_stride: lt * 2 * wd,
        };
        AttentionSpec {
            batch: b,
            lq: l,
            lk: lt,
            heads: self.heads,
            kv_heads: self.heads,
            head_dim: hd,
            q: View::contiguous(q),
            k,
            v: View { offset: wd, ..k },
            scale: 1.0 / (hd as f32).sqrt(),
            bias: None,
            key_mask: Some(mask),
            causal: false,
        }
    }

    /// The gate g broadcast over the columns, as a per-row factor shared by every row.
    fn gate_columns(&self) -> ops::Gate<'_> {
        ops::Gate {
            tensor: &self.gate,
            offset: 0,
            row_stride: 0,
            group: 1,
        }
    }
}

pub struct SmolVla {
    pub config: SmolVlaConfig,
    gsr: Option<Grounding>,
    ctx: Context,
    vision: Vision,
    /// The token embedding (V, D), on the device.
    embed: Tensor,
    vlm: Vec<DecoderLayer>,
    /// The expert layer of each VLM layer (None where it has none).
    expert: Vec<Option<DecoderLayer>>,
    expert_norm: LayerNorm,
    state_proj: Linear,
    action_in: Linear,
    action_out: Linear,
    time_in: Linear,
    time_out: Linear,
    /// Digest of the checkpoint's weights.
    pub fingerprint: u64,
    /// The tensor names' top prefix (`model.` or `model._orig_mod.`).
    names_prefix: String,
}

/// What the expert reads of the prefix, per control step: each expert layer's keys and values
/// (self-attention layers: [prefix ; the actions' rows, rewritten per step]; cross-attention:
/// the projected prefix K/V), the key masks and the actions' RoPE tables.
/// The recorded prefix: the expert's memory and, for traces, the vision tokens, the prefix
/// embeddings and each VLM layer's fused Q/K/V (K after RoPE).
struct Prefixed {
    memory: ExpertMemory,
    vision: Vec<Tensor>,
    prefix: Tensor,
    caches: Vec<Tensor>,
}

struct ExpertMemory {
    memories: Vec<Option<Tensor>>,
    self_mask: Tensor,
    pad: Tensor,
    rope_self: Tensor,
    rope_cross: Tensor,
    batch: usize,
    prefix_len: usize,
}

/// One batch of policy inputs as lerobot's `SmolVLAPolicy` takes them after its processor:
/// frames float in [0, 1], the state normalised, the instruction tokenised.
pub struct SmolVlaBatch<'a> {
    pub batch: usize,
    /// Per camera (config order): (B, 3, H, W) f32 in [0, 1].
    pub images: Vec<&'a [f32]>,
    pub image_size: (usize, usize),
    /// (B, state_dim), normalised.
    pub state: &'a [f32],
    /// (B, L) token ids and their mask (1 = token, 0 = padding).
    pub tokens: &'a [u32],
    pub token_mask: &'a [u32],
    pub tokens_len: usize,
    /// (B, chunk, max_action_dim) initial noise.
    pub noise: &'a [f32],
    /// GSR and Native+T5: the text encoder's token features of each instruction.
    pub text: Option<TextFeatures<'a>>,
    /// GSR and Native+T5 without their text route (`text` None): h~ = h.
    pub grounding_off: bool,
    /// The language slots (B, tokens_len, D) as the prefix takes them, from
    /// [`SmolVla::language_slots`] (a per-task cache), in place of embedding and grounding the
    /// tokens here; training ignores them (it forms the slots to train the grounding).
    pub lang_slots: Option<&'a [f32]>,
}

/// Token features (B, L, width) f32 of the instructions, right-padded, with their mask (B, L).
#[derive(Clone, Copy)]
pub struct TextFeatures<'a> {
    pub features: &'a [f32],
    pub mask: &'a [u32],
    pub len: usize,
}

/// What [`SmolVla::sample_actions`] returns: the chunk and, when traced, the intermediates
/// lerobot's fixtures hold.
#[derive(Default)]
pub struct Sampled {
    /// (B, chunk, action_dim), normalised.
    pub actions: Vec<f32>,
    /// Per camera (B, T, D): the connector's output before the √D scaling.
    pub vision: Vec<Vec<f32>>,
    /// (B, L_prefix, D).
    pub prefix: Vec<f32>,
    pub prefix_len: usize,
    /// Per VLM layer: (B, L_prefix, kv_heads·hd) keys (after RoPE) and values.
    pub keys: Vec<Vec<f32>>,
    pub values: Vec<Vec<f32>>,
    /// Per Euler step: (B, chunk, max_action_dim).
    pub velocities: Vec<Vec<f32>>,
    pub submits: usize,
    pub dispatches: u32,
}

/// lerobot's `resize_with_pad` then `·2 − 1` of float frames (B, 3, H, W) in [0, 1] into
/// (B, 3, S_h, S_w): bilinear (align_corners = False, no antialias) to fit, padded on the left
/// and top with 0 before the scaling (−1 after), on the host in f64.
pub fn resize_with_pad(img: &[f32], b: usize, h: usize, w: usize, out: (usize, usize)) -> Vec<f32> {
    let (ow, oh) = out;
    let ratio = (w as f64 / ow as f64).max(h as f64 / oh as f64);
    let (rh, rw) = ((h as f64 / ratio) as usize, (w as f64 / ratio) as usize);
    let (pad_h, pad_w) = (oh.saturating_sub(rh), ow.saturating_sub(rw));
    let rows = crate::resample::bilinear(h, rh);
    let cols = crate::resample::bilinear(w, rw);
    let mut y = vec![-1f32; b * 3 * oh * ow];
    for p in 0..b * 3 {
        let plane: Vec<f64> = img[p * h * w..(p + 1) * h * w]
            .iter()
            .map(|&x| x as f64)
            .collect();
        let r = crate::resample::resample_plane(&plane, w, &rows, &cols);
        for y0 in 0..rh.min(oh) {
            for x0 in 0..rw.min(ow) {
                // F.interpolate's f32 result, then ·2 − 1 in f32 as lerobot computes it
                let v = r[y0 * rw + x0] as f32;
                y[p * oh * ow + (y0 + pad_h) * ow + x0 + pad_w] = v * 2.0 - 1.0;
            }
        }
    }
    y
}

/// A VLM layer's two attentions over the prefix (lerobot's prefix mask), each with the view
/// of `att` (B, Lp, H·hd) it writes: the image and language rows attend the image and language
/// keys (not the state's); the state row (the last) attends every valid key. `qkv` is the
/// layer's fused projection (B, Lp, [Q | K | V]) after RoPE.
fn prefix_attentions<'a>(
    c: &SmolVlaConfig,
    qkv: &'a Tensor,
    att: &'a Tensor,
    b: usize,
    lp: usize,
    no_state: &'a Tensor,
    pad: &'a Tensor,
) -> [(AttentionSpec<'a>, View<'a>); 2] {
    let t = &c.text;
    let (qd, kvd) = (t.heads * t.head_dim, t.kv_heads * t.head_dim);
    let qkv_w = qd + 2 * kvd;
    let view = |off: usize| View {
        tensor: qkv,
        offset: off,
        row_stride: qkv_w,
        batch_stride: lp * qkv_w,
    };
    let spec = |lq: usize, q: View<'a>, key_mask: &'a Tensor| AttentionSpec {
        batch: b,
        lq,
        lk: lp,
        heads: t.heads,
        kv_heads: t.kv_heads,
        head_dim: t.head_dim,
        q,
        k: view(qd),
        v: view(qd + kvd),
        scale: 1.0 / (t.head_dim as f32).sqrt(),
        bias: None,
        key_mask: Some(key_mask),
        causal: false,
    };
    let rows = AttentionSpec {
        lk: lp - 1,
        ..spec(lp - 1, view(0), no_state)
    };
    let state_q = View {
        offset: (lp - 1) * qkv_w,
        ..view(0)
    };
    let state_out = View {
        tensor: att,
        offset: (lp - 1) * qd,
        row_stride: qd,
        batch_stride: lp * qd,
    };
    [
        (rows, View::contiguous(att)),
        (spec(1, state_q, pad), state_out),
    ]
}

/// The attention of the expert layer of VLM layer `l` given its query projection `proj` (the
/// fused Q | K | V of a self-attention layer, after RoPE, whose K | V are already in the
/// memory; a cross-attention layer's Q): self-attention layers attend [prefix ; actions], the
/// actions causal among themselves (action j sees the prefix and the actions up to j);
/// cross-attention layers attend the projected prefix.
fn expert_attention<'a>(
    c: &SmolVlaConfig,
    m: &'a ExpertMemory,
    l: usize,
    proj: &'a Tensor,
) -> AttentionSpec<'a> {
    let t = &c.text;
    let (qd, kvd) = (t.heads * t.head_dim, t.kv_heads * t.head_dim);
    let (lp, ch) = (m.prefix_len, c.chunk);
    let mem = m.memories[l].as_ref().expect("a memory per expert layer");
    let own = c.self_attends(l);
    let lk = if own { lp + ch } else { lp };
    let k = View {
        tensor: mem,
        offset: 0,
        row_stride: 2 * kvd,
        batch_stride: lk * 2 * kvd,
    };
    let q_w = if own { qd + 2 * kvd } else { qd };
    AttentionSpec {
        batch: m.batch,
        lq: ch,
        lk,
        heads: t.heads,
        kv_heads: t.kv_heads,
        head_dim: t.head_dim,
        q: View {
            tensor: proj,
            offset: 0,
            row_stride: q_w,
            batch_stride: ch * q_w,
        },
        k,
        v: View { offset: kvd, ..k },
        scale: 1.0 / (t.head_dim as f32).sqrt(),
        bias: None,
        key_mask: Some(if own { &m.self_mask } else { &m.pad }),
        causal: own,
    }
}

impl SmolVla {
    /// Loads a SmolVLA policy folder (config.json + model.safetensors in lerobot's layout).
    pub fn load(ctx: &Context, folder: &Path) -> Result<SmolVla> {
        Self::load_as(ctx, folder, false)
    }

    /// [`SmolVla::load`], every tensor uploaded as f32 when `f32` (for training: AdamW updates
    /// f32 weights in place).
    pub fn load_as(ctx: &Context, folder: &Path, f32: bool) -> Result<SmolVla> {
        let config = load_config(folder)?;
        let ck = Checkpoint::open(folder)?;
        let ck = if f32 { ck.as_f32() } else { ck };
        let prefix = ["model.", "model._orig_mod."]
            .into_iter()
            .find(|p| ck.has(&format!("{p}state_proj.weight")))
            .ok_or_else(|| {
                file_err(
                    folder.display(),
                    "no `model.state_proj.weight` (nor `model._orig_mod.state_proj.weight`): not a SmolVLA checkpoint",
                )
            })?;
        let n = Names {
            prefix: prefix.to_string(),
        };
        let w = Weights::new(ctx, &ck);
        let c = &config;
        let vlm_base = "vlm_with_expert.vlm.model";
        let vision = Vision::load(ctx, &w, &n.of(vlm_base), c)?;
        let t = &c.text;
        if let Some(name) = (c.vlm_layers..c.vlm_layers + 1)
            .map(|l| {
                n.of(&format!(
                    "{vlm_base}.text_model.layers.{l}.input_layernorm.weight"
                ))
            })
            .find(|name| ck.has(name))
        {
            // lerobot saves the truncated backbone; more layers means another num_vlm_layers
            return Err(file_err(
                folder.display(),
                format!("`{name}` exists but num_vlm_layers is {}", c.vlm_layers),
            ));
        }
        let vlm = (0..c.vlm_layers)
            .map(|l| {
                load_layer(
                    &w,
                    &n,
                    &format!("{vlm_base}.text_model.layers.{l}"),
                    c,
                    t.hidden,
                    t.intermediate,
                    false,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let expert = (0..c.vlm_layers)
            .map(|l| {
                c.expert_index(l)
                    .map(|e| {
                        load_layer(
                            &w,
                            &n,
                            &format!("vlm_with_expert.lm_expert.layers.{e}"),
                            c,
                            c.expert_hidden,
                            c.expert_intermediate,
                            !c.self_attends(l),
                        )
                    })
                    .transpose()
            })
            .collect::<Result<Vec<_>>>()?;
        let we = c.expert_hidden;
        let gsr = match &c.gsr {
            Some(g) => Some(Grounding::load(ctx, &w, &ck, &n, t.hidden, g.heads)?),
            None => None,
        };
        Ok(SmolVla {
            gsr,
            embed: w.tensor(
                &n.of(&format!("{vlm_base}.text_model.embed_tokens.weight")),
                &[t.vocab, t.hidden],
            )?,
            vision,
            vlm,
            expert,
            expert_norm: LayerNorm::t5_rms(
                &w,
                &n.of("vlm_with_expert.lm_expert.norm.weight"),
                we,
                t.eps,
            )?,
            state_proj: Linear::load(&w, &n.of("state_proj"), t.hidden, c.max_state_dim)?,
            action_in: Linear::load(&w, &n.of("action_in_proj"), we, c.max_action_dim)?,
            action_out: Linear::load(&w, &n.of("action_out_proj"), c.max_action_dim, we)?,
            time_in: Linear::load(&w, &n.of("action_time_mlp_in"), we, 2 * we)?,
            time_out: Linear::load(&w, &n.of("action_time_mlp_out"), we, we)?,
            fingerprint: ck.model_fingerprint(ctx),
            names_prefix: n.prefix.clone(),
            ctx: ctx.clone(),
            config,
        })
    }

    pub fn context(&self) -> &Context {
        &self.ctx
    }

    fn check(&self, x: &SmolVlaBatch) -> Result<()> {
        let c = &self.config;
        let b = x.batch;
        let (h, w) = x.image_size;
        let want = |name: &str, got: usize, n: usize| -> Result<()> {
            if got != n {
                return Err(input_err(
                    name,
                    format!("{got} values, expected {n} (batch {b})"),
                ));
            }
            Ok(())
        };
        if x.images.len() != c.cameras.len() {
            return Err(input_err(
                "images",
                format!(
                    "{} cameras, the policy takes {} ({})",
                    x.images.len(),
                    c.cameras.len(),
                    c.cameras.join(", ")
                ),
            ));
        }
        for (img, name) in x.images.iter().zip(&c.cameras) {
            want(name, img.len(), b * 3 * h * w)?;
        }
        want("observation.state", x.state.len(), b * c.state_dim)?;
        want("language tokens", x.tokens.len(), b * x.tokens_len)?;
        want("language mask", x.token_mask.len(), b * x.tokens_len)?;
        want("noise", x.noise.len(), b * c.chunk * c.max_action_dim)?;
        match (&self.gsr, &x.text) {
            (Some(g), Some(t)) => {
                want("text features", t.features.len(), b * t.len * g.text_width)?;
                want("text mask", t.mask.len(), b * t.len)?;
            }
            (Some(_), None) if x.grounding_off => {}
            (Some(_), None) => {
                return Err(input_err(
                    "text features",
                    "a GSR policy needs the text encoder's features of the instructions",
                ))
            }
            (None, Some(_)) => {
                return Err(input_err("text features", "a native SmolVLA takes none"))
            }
            (None, None) => {}
        }
        self.check_tokens(x.tokens)
    }

    fn check_tokens(&self, tokens: &[u32]) -> Result<()> {
        let vocab = self.config.text.vocab;
        if let Some(id) = tokens.iter().find(|&&id| id as usize >= vocab) {
            return Err(input_err(
                "language tokens",
                format!("token id {id} is outside the vocabulary of {vocab}"),
            ));
        }
        Ok(())
    }

    /// The expert's velocity v_θ(x_t, t) (B, chunk, max_action_dim) over the prefix `m`, each
    /// sample at its own time.
    fn velocity(
        &self,
        rec: &mut engine::Recorder,
        m: &ExpertMemory,
        xt: &Tensor,
        times: &[f32],
    ) -> Result<Tensor> {
        self.velocity_captured(rec, m, xt, times, None, None)
    }

    /// [`Self::velocity`], keeping the expert's hidden states at its capture points
    /// ([`Self::capture_points`]: each expert layer's output, then the final norm's).
    fn velocity_captured(
        &self,
        rec: &mut engine::Recorder,
        m: &ExpertMemory,
        xt: &Tensor,
        times: &[f32],
        mut capture: Option<&mut Vec<Tensor>>,
        mut tape: Option<&mut ExpertTape>,
    ) -> Result<Tensor> {
        let c = &self.config;
        let t = &c.text;
        let ctx = &self.ctx;
        let (b, lp, ch, we) = (m.batch, m.prefix_len, c.chunk, c.expert_hidden);
        let (hq, kv, hd) = (t.heads, t.kv_heads, t.head_dim);
        let (qd, kvd) = (hq * hd, kv * hd);
        let qkv_w = qd + 2 * kvd;
        let a = self.action_in.forward(rec, xt, Epilogue::default())?;
        // each sample's time, for each of its chunk's tokens
        let temb: Vec<f32> = times
            .iter()
            .flat_map(|&t| {
                let e = crate::flow::sinusoidal_embedding(t as f64, we, c.min_period, c.max_period);
                (0..ch).flat_map(move |_| e.clone())
            })
            .collect();
        let temb = ctx.upload_f32(&[b, ch, we], &temb)?;
        let at = ops::concat(rec, &[&a, &temb], 2)?;
        let at2 = match tape.as_deref_mut() {
            Some(tp) => {
                // the pre-activation kept for the SiLU's backward
                let z = self.time_in.forward(rec, &at, Epilogue::default())?;
                let at2 = crate::nn::train::silu(rec, &z)?;
                tp.xt = Some(xt.clone());
                tp.time_cat = Some(at);
                tp.time_z = Some(z);
                tp.time_act = Some(at2.clone());
                at2
            }
            None => self
                .time_in
                .forward(rec, &at, Epilogue::act(Activation::Silu))?,
        };
        let mut sfx = self.time_out.forward(rec, &at2, Epilogue::default())?;
        for (l, e) in self.expert.iter().enumerate() {
            let Some(e) = e else { continue };
            let mem = m.memories[l].as_ref().expect("a memory per expert layer");
            let sfx_in = sfx.clone();
            let hn = e.norm1.forward(rec, &sfx)?;
            let att = ctx.empty(&[b, ch, qd], DType::F32)?;
            let stats = if tape.is_some() {
                Some(ctx.empty(&[b, hq, ch, 2], DType::F32)?)
            } else {
                None
            };
            // the attention, keeping its softmax statistics when training
            let attend = |rec: &mut engine::Recorder, spec: &AttentionSpec| -> Result<()> {
                match &stats {
                    Some(st) => {
                        ops::attention_with_stats_into(rec, spec, View::contiguous(&att), st)?
                    }
                    None => ops::attention_into(rec, spec, View::contiguous(&att))?,
                }
                Ok(())
            };
            let proj = if c.self_attends(l) {
                let qkv = e.q.forward(rec, &hn, Epilogue::default())?;
                ops::rope(rec, &qkv, &m.rope_self, hq + kv, hd, 0, qkv_w)?;
                // the actions' K | V after the prefix's in this layer's memory
                ops::copy_strided_into(
                    rec,
                    &qkv,
                    Strided {
                        offset: qd,
                        strides: [ch * qkv_w, qkv_w, 1, 0],
                    },
                    mem,
                    Strided {
                        offset: lp * 2 * kvd,
                        strides: [(lp + ch) * 2 * kvd, 2 * kvd, 1, 0],
                    },
                    [b, ch, 2 * kvd, 1],
                )?;
                qkv
            } else {
                let q = e.q.forward(rec, &hn, Epilogue::default())?;
                ops::rope(rec, &q, &m.rope_cross, hq, hd, 0, qd)?;
                q
            };
            attend(rec, &expert_attention(c, m, l, &proj))?;
            sfx = e.o.forward(rec, &att, Epilogue::residual(&sfx))?;
            let hn2 = e.norm2.forward(rec, &sfx)?;
            match tape.as_deref_mut() {
                Some(tp) => {
                    let sfx_mid = sfx.clone();
                    let (out, mlp) = e.mlp.forward_train_residual(rec, &hn2, &sfx)?;
                    sfx = out;
                    tp.layers.push(ExpertLayerTape {
                        layer: l,
                        sfx_in,
                        n1: hn,
                        proj,
                        att,
                        stats: stats.expect("kept when training"),
                        sfx_mid,
                        mlp,
                    });
                }
                None => sfx = e.mlp.forward(rec, &hn2, Epilogue::residual(&sfx))?,
            }
            if let Some(c) = capture.as_deref_mut() {
                c.push(sfx.clone());
            }
        }
        let out = self.expert_norm.forward(rec, &sfx)?;
        if let Some(c) = capture.as_deref_mut() {
            c.push(out.clone());
        }
        if let Some(tp) = tape {
            tp.last = Some(sfx);
            tp.normed = Some(out.clone());
        }
        let v = self.action_out.forward(rec, &out, Epilogue::default())?;
        Ok(v)
    }

    /// The expert's capture points in depth order: `expert.L` after the expert layer of VLM
    /// layer L, then `expert.norm` (each (chunk, expert width) per observation).
    pub fn capture_points(&self) -> Vec<String> {
        self.expert
            .iter()
            .enumerate()
            .filter(|(_, e)| e.is_some())
            .map(|(l, _)| format!("expert.{l}"))
            .chain(["expert.norm".to_string()])
            .collect()
    }

    /// The probes' reading (docs/probes.md): one velocity evaluation at x = `x.noise`, t = `t`
    /// (B, chunk, max_action_dim) and the hidden states at [`Self::capture_points`]
    /// (B, chunk, expert width each), in one submit.
    pub fn probe_velocity(&self, x: &SmolVlaBatch, t: f32) -> Result<(Vec<f32>, Vec<Vec<f32>>)> {
        let c = &self.config;
        let mut rec = self.ctx.recorder("smolvla probe");
        let p = self.record_prefix(&mut rec, x, None)?;
        let xt = self
            .ctx
            .upload_f32(&[x.batch, c.chunk, c.max_action_dim], x.noise)?;
        let mut points = Vec::new();
        let v = self.velocity_captured(
            &mut rec,
            &p.memory,
            &xt,
            &vec![t; x.batch],
            Some(&mut points),
            None,
        )?;
        let rv = rec.read(&v);
        let rp: Vec<_> = points.iter().map(|t| rec.read(t)).collect();
        rec.submit();
        let v = rv.wait()?;
        let points = rp
            .into_iter()
            .map(|r| r.wait())
            .collect::<std::result::Result<Vec<_>, _>>()?;
        Ok((v, points))
    }

    /// lerobot's training loss, `SmolVLAPolicy.forward(batch, noise, time)` with the "mean"
    /// reduction, in one submit: the actions (B, chunk, action_dim) padded with zeros to
    /// max_action_dim, x_t = t·ε + (1 − t)·a, u = ε − a, and the mean of (u − v_θ(x_t, t))² over
    /// (B, chunk, max_action_dim), `x.noise` being ε and `time` each sample's t. lerobot 0.4.4
    /// reads its padding mask from the key `actions_id_pad`, which datasets never provide, so no
    /// step is masked (../shared/spec/models.md §4.1).
    pub fn flow_loss(&self, x: &SmolVlaBatch, actions: &[f32], time: &[f32]) -> Result<f64> {
        let c = &self.config;
        let (xt, u) = self.flow_targets(x, actions, time)?;
        let mut rec = self.ctx.recorder("smolvla loss");
        let p = self.record_prefix(&mut rec, x, None)?;
        let xt = self
            .ctx
            .upload_f32(&[x.batch, c.chunk, c.max_action_dim], &xt)?;
        let v = self.velocity(&mut rec, &p.memory, &xt, time)?;
        let r = rec.read(&v);
        rec.submit();
        let v = r.wait()?;
        let sum: f64 = v
            .iter()
            .zip(&u)
            .map(|(&v, &u)| {
                let d = (u - v) as f64;
                d * d
            })
            .sum();
        Ok(sum / v.len() as f64)
    }

    /// The flow-matching pair of a training batch: x_t = t·ε + (1 − t)·a and u = ε − a, the
    /// actions padded with zeros to max_action_dim, (B, chunk, max_action_dim) each.
    fn flow_targets(
        &self,
        x: &SmolVlaBatch,
        actions: &[f32],
        time: &[f32],
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let c = &self.config;
        let (b, ch, ad, pd) = (x.batch, c.chunk, c.action_dim, c.max_action_dim);
        if actions.len() != b * ch * ad || time.len() != b {
            return Err(input_err(
                "training batch",
                format!(
                    "{} action values and {} times for batch {b} of ({ch}, {ad}) chunks",
                    actions.len(),
                    time.len()
                ),
            ));
        }
        let mut a = vec![0f32; b * ch * pd];
        for (row, src) in a.chunks_mut(pd).zip(actions.chunks(ad)) {
            row[..ad].copy_from_slice(src);
        }
        if x.noise.len() != a.len() {
            return Err(input_err(
                "noise",
                format!("{} values, expected {}", x.noise.len(), a.len()),
            ));
        }
        let (mut xt, mut u) = (vec![0f32; a.len()], vec![0f32; a.len()]);
        for (k, (&eps, &av)) in x.noise.iter().zip(&a).enumerate() {
            let t = time[k / (ch * pd)];
            xt[k] = t * eps + (1.0 - t) * av;
            u[k] = eps - av;
        }
        Ok((xt, u))
    }

    /// The language slots (B, L, D) of the prefix: the tokens' embeddings ×√D, grounded in the
    /// text features under GSR and Native+T5.
    fn record_language(
        &self,
        rec: &mut engine::Recorder,
        tokens: &[u32],
        lt: usize,
        text: Option<&TextFeatures>,
        tape: Option<&mut Option<GroundingTape>>,
    ) -> Result<Tensor> {
        let d = self.config.text.hidden;
        let b = tokens.len() / lt.max(1);
        let lang = ops::embedding(rec, tokens, &self.embed)?.reshape(&[b, lt, d])?;
        let mut lang = ops::scale(rec, &lang, (d as f64).sqrt() as f32, 0.0)?;
        if let (Some(g), Some(t)) = (&self.gsr, text) {
            let feats = self.ctx.upload_f32(&[b, t.len, g.text_width], t.features)?;
            let mask = self.ctx.upload_u32(&[b, t.len], t.mask)?;
            lang = g.forward(rec, &lang, &feats, &mask, tape)?;
        }
        Ok(lang)
    }

    /// The language slots (B, L, D) the prefix takes for these tokens (B, L) and text features
    /// (embedded, ×√D, grounded), in one submit: they depend on the instruction alone, so a
    /// policy computes them once per task and passes them as [`SmolVlaBatch::lang_slots`].
    pub fn language_slots(
        &self,
        tokens: &[u32],
        tokens_len: usize,
        text: Option<&TextFeatures>,
    ) -> Result<Vec<f32>> {
        self.check_tokens(tokens)?;
        let mut rec = self.ctx.recorder("smolvla language");
        let lang = self.record_language(&mut rec, tokens, tokens_len, text, None)?;
        let r = rec.read(&lang);
        rec.submit();
        Ok(r.wait()?)
    }

    /// Records the prefix (vision, language, state through the VLM) and what the expert reads
    /// of it; with a tape, also what the backward needs (train.rs).
    fn record_prefix(
        &self,
        rec: &mut engine::Recorder,
        x: &SmolVlaBatch,
        mut tape: Option<&mut PrefixTape>,
    ) -> Result<Prefixed> {
        self.check(x)?;
        let c = &self.config;
        let t = &c.text;
        let (b, d) = (x.batch, t.hidden);
        let (hq, kv, hd) = (t.heads, t.kv_heads, t.head_dim);
        let (qd, kvd) = (hq * hd, kv * hd);
        let ctx = &self.ctx;
        let sqrt_d = (d as f64).sqrt() as f32;

        // ---- prefix embeddings
        let (ih, iw) = x.image_size;
        let (sw, sh) = c.resize;
        let mut parts = Vec::new();
        let mut vision_out = Vec::new();
        for img in &x.images {
            let px = resize_with_pad(img, b, ih, iw, c.resize);
            let px = ctx.upload_f32(&[b, 3, sh, sw], &px)?;
            let v = self.vision.forward(rec, &px)?; // (B, T, D)
            parts.push(ops::scale(rec, &v, sqrt_d, 0.0)?);
            vision_out.push(v);
        }
        let lt = x.tokens_len;
        let lang = match (x.lang_slots, tape.is_some()) {
            // precomputed slots (a policy's per-task cache); training forms them to train them
            (Some(slots), false) => {
                if slots.len() != b * lt * d {
                    return Err(input_err(
                        "language slots",
                        format!("{} values, expected {}", slots.len(), b * lt * d),
                    ));
                }
                ctx.upload_f32(&[b, lt, d], slots)?
            }
            _ => {
                let slot = tape.as_deref_mut().map(|t| &mut t.grounding);
                self.record_language(rec, x.tokens, lt, x.text.as_ref(), slot)?
            }
        };
        parts.push(lang);
        let mut state = vec![0f32; b * c.max_state_dim];
        for i in 0..b {
            state[i * c.max_state_dim..][..c.state_dim]
                .copy_from_slice(&x.state[i * c.state_dim..][..c.state_dim]);
        }
        let state = ctx.upload_f32(&[b, c.max_state_dim], &state)?;
        if let Some(tp) = tape.as_deref_mut() {
            tp.state = Some(state.clone());
        }
        let state = self
            .state_proj
            .forward(rec, &state, Epilogue::default())?
            .reshape(&[b, 1, d])?;
        parts.push(state);
        let refs: Vec<&Tensor> = parts.iter().collect();
        let mut h = ops::concat(rec, &refs, 1)?; // (B, Lp, D)
        let prefix = h.clone();
        let n_img = c.cameras.len() * c.tokens_per_image();
        let lp = n_img + lt + 1;

        // masks and positions (host): pad = [images 1; language mask; state 1]
        let mut pad = vec![1u32; b * lp];
        for i in 0..b {
            pad[i * lp + n_img..][..lt].copy_from_slice(&x.token_mask[i * lt..][..lt]);
        }
        let positions: Vec<i64> = (0..b)
            .flat_map(|i| {
                let mut acc = 0i64;
                pad[i * lp..(i + 1) * lp]
                    .iter()
                    .map(move |&m| {
                        acc += m as i64;
                        acc - 1
                    })
                    .collect::<Vec<_>>()
            })
            .collect();
        let valid: Vec<i64> = (0..b)
            .map(|i| pad[i * lp..(i + 1) * lp].iter().map(|&m| m as i64).sum())
            .collect();
        let pad_t = ctx.upload_u32(&[b, lp], &pad)?;
        let no_state: Vec<u32> = (0..b)
            .flat_map(|i| pad[i * lp..i * lp + lp - 1].to_vec())
            .collect();
        let no_state_t = ctx.upload_u32(&[b, lp - 1], &no_state)?;
        let rope_prefix =
            ctx.upload_f32(&[b * lp, hd], &ops::rope_table(&positions, hd, 10_000.0))?;

        // ---- the VLM over the prefix, caching each layer's K/V
        let qkv_w = qd + 2 * kvd;
        let mut caches: Vec<Tensor> = Vec::with_capacity(c.vlm_layers);
        for (l, layer) in self.vlm.iter().enumerate() {
            let hn = layer.norm1.forward(rec, &h)?;
            let qkv = layer.q.forward(rec, &hn, Epilogue::default())?; // (B, Lp, qkv_w)
            ops::rope(rec, &qkv, &rope_prefix, hq + kv, hd, 0, qkv_w)?;
            caches.push(qkv.clone());
            let mut layer_tape = tape.as_ref().map(|_| VlmLayerTape {
                h: h.clone(),
                n1: hn.clone(),
                qkv: qkv.clone(),
                rest: None,
            });
            if l + 1 == c.vlm_layers {
                if let (Some(tp), Some(t)) = (tape.as_deref_mut(), layer_tape.take()) {
                    tp.layers.push(t);
                }
                break; // the last layer's output is unused: only its K/V are read
            }
            let att = ctx.empty(&[b, lp, qd], DType::F32)?;
            // the softmax statistics of both attentions, kept when training
            let stats = if tape.is_some() {
                Some((
                    ctx.empty(&[b, hq, lp - 1, 2], DType::F32)?,
                    ctx.empty(&[b, hq, 1, 2], DType::F32)?,
                ))
            } else {
                None
            };
            let attend = |rec: &mut engine::Recorder,
                          spec: &AttentionSpec,
                          out: View,
                          st: Option<&Tensor>|
             -> Result<()> {
                match st {
                    Some(st) => ops::attention_with_stats_into(rec, spec, out, st)?,
                    None => ops::attention_into(rec, spec, out)?,
                }
                Ok(())
            };
            let [(rows, rows_out), (state_row, state_out)] =
                prefix_attentions(c, &qkv, &att, b, lp, &no_state_t, &pad_t);
            attend(rec, &rows, rows_out, stats.as_ref().map(|s| &s.0))?;
            attend(rec, &state_row, state_out, stats.as_ref().map(|s| &s.1))?;
            h = layer.o.forward(rec, &att, Epilogue::residual(&h))?;
            let hn = layer.norm2.forward(rec, &h)?;
            match (tape.as_deref_mut(), layer_tape, stats) {
                (Some(tp), Some(mut t), Some(stats)) => {
                    let h_mid = h.clone();
                    let (out, mlp) = layer.mlp.forward_train_residual(rec, &hn, &h)?;
                    h = out;
                    t.rest = Some(train::VlmLayerRest {
                        att,
                        stats,
                        h_mid,
                        mlp,
                    });
                    tp.layers.push(t);
                }
                _ => h = layer.mlp.forward(rec, &hn, Epilogue::residual(&h))?,
            }
        }
        if let Some(tp) = tape.as_deref_mut() {
            tp.rope = Some(rope_prefix.clone());
            tp.no_state = Some(no_state_t.clone());
            tp.pad = Some(pad_t.clone());
            tp.image_tokens = n_img;
            tp.tokens_len = lt;
        }

        // ---- per control step: the expert's view of the prefix K/V
        let ch = c.chunk;

        let mut memories: Vec<Option<Tensor>> = Vec::with_capacity(c.vlm_layers);
        for (l, e) in self.expert.iter().enumerate() {
            let Some(e) = e else {
                memories.push(None);
                continue;
            };
            let cache = &caches[l];
            let col = |off: usize| View {
                tensor: cache,
                offset: off,
                row_stride: qkv_w,
                batch_stride: lp * qkv_w,
            };
            if c.self_attends(l) {
                // [prefix K | V ; the actions' K | V], rows 0..Lp copied now
                let mem = ctx.empty(&[b, lp + ch, 2 * kvd], DType::F32)?;
                ops::copy_strided_into(
                    rec,
                    cache,
                    Strided {
                        offset: qd,
                        strides: [lp * qkv_w, qkv_w, 1, 0],
                    },
                    &mem,
                    Strided {
                        offset: 0,
                        strides: [(lp + ch) * 2 * kvd, 2 * kvd, 1, 0],
                    },
                    [b, lp, 2 * kvd, 1],
                )?;
                memories.push(Some(mem));
            } else {
                // k_proj(K), v_proj(V) of the prefix: (B, Lp, [K' | V'])
                let mem = ctx.empty(&[b, lp, 2 * kvd], DType::F32)?;
                for (proj, off, out) in [
                    (e.k.as_ref().expect("cross layer"), qd, 0),
                    (e.v.as_ref().expect("cross layer"), qd + kvd, kvd),
                ] {
                    ops::matmul_into(
                        rec,
                        &Matmul::nt(
                            b,
                            lp,
                            kvd,
                            kvd,
                            col(off),
                            View {
                                tensor: &proj.w,
                                offset: 0,
                                row_stride: kvd,
                                batch_stride: 0,
                            },
                        ),
                        View {
                            tensor: &mem,
                            offset: out,
                            row_stride: 2 * kvd,
                            batch_stride: lp * 2 * kvd,
                        },
                    )?;
                }
                memories.push(Some(mem));
            }
        }
        let self_mask: Vec<u32> = (0..b)
            .flat_map(|i| {
                pad[i * lp..(i + 1) * lp]
                    .iter()
                    .copied()
                    .chain(std::iter::repeat_n(1, ch))
                    .collect::<Vec<_>>()
            })
            .collect();
        let self_mask = ctx.upload_u32(&[b, lp + ch], &self_mask)?;
        let pos_self: Vec<i64> = valid
            .iter()
            .flat_map(|&n| (0..ch as i64).map(move |j| n + j))
            .collect();
        let pos_cross: Vec<i64> = (0..b).flat_map(|_| 0..ch as i64).collect();
        let rope_self = ctx.upload_f32(&[b * ch, hd], &ops::rope_table(&pos_self, hd, 10_000.0))?;
        let rope_cross =
            ctx.upload_f32(&[b * ch, hd], &ops::rope_table(&pos_cross, hd, 10_000.0))?;
        let memory = ExpertMemory {
            memories,
            self_mask,
            pad: pad_t,
            rope_self,
            rope_cross,
            batch: b,
            prefix_len: lp,
        };

        Ok(Prefixed {
            memory,
            vision: vision_out,
            prefix,
            caches,
        })
    }

    /// `sample_actions`: the action chunk for `x` (normalised), recorded as one submit;
    /// `trace` also reads back the intermediates.
    pub fn sample_actions(&self, x: &SmolVlaBatch, trace: bool) -> Result<Sampled> {
        let c = &self.config;
        let t = &c.text;
        let b = x.batch;
        let (qd, kvd) = (t.heads * t.head_dim, t.kv_heads * t.head_dim);
        let qkv_w = qd + 2 * kvd;
        let ctx = &self.ctx;
        let mut rec = ctx.recorder("smolvla");
        let Prefixed {
            memory,
            vision: vision_out,
            prefix,
            caches,
        } = self.record_prefix(&mut rec, x, None)?;
        let (lp, ch) = (memory.prefix_len, c.chunk);

        // ---- Euler steps
        let steps = c.num_steps;
        let dt = -1.0 / steps as f64;
        let mut xt = ctx.upload_f32(&[b, ch, c.max_action_dim], x.noise)?;
        let mut velocities = Vec::new();
        for s in 0..steps {
            let time = (1.0 + s as f64 * dt) as f32;
            let v = self.velocity(&mut rec, &memory, &xt, &vec![time; b])?;
            let step = ops::scale(&mut rec, &v, dt as f32, 0.0)?;
            xt = ops::add(&mut rec, &xt, &step)?;
            if trace {
                velocities.push(rec.read(&v));
            }
        }
        let dispatches = rec.dispatches();
        let final_read = rec.read(&xt);
        let vision_reads: Vec<_> = if trace {
            vision_out.iter().map(|v| rec.read(v)).collect()
        } else {
            vec![]
        };
        let prefix_read = trace.then(|| rec.read(&prefix));
        let cache_reads: Vec<_> = if trace {
            caches.iter().map(|c| rec.read(c)).collect()
        } else {
            vec![]
        };
        rec.submit();
        let full = final_read.wait()?;
        let mut out = Sampled {
            prefix_len: lp,
            submits: 1,
            dispatches,
            ..Default::default()
        };
        let ad = c.max_action_dim;
        out.actions = full
            .chunks(ad)
            .flat_map(|row| row[..c.action_dim].to_vec())
            .collect();
        if trace {
            for r in vision_reads {
                out.vision.push(r.wait()?);
            }
            out.prefix = prefix_read.expect("traced").wait()?;
            for r in cache_reads {
                let qkv = r.wait()?;
                let cols = |off: usize| -> Vec<f32> {
                    qkv.chunks(qkv_w)
                        .flat_map(|row| row[off..off + kvd].to_vec())
                        .collect()
                };
                out.keys.push(cols(qd));
                out.values.push(cols(qd + kvd));
            }
            for r in velocities {
                out.velocities.push(r.wait()?);
            }
        }
        Ok(out)
    }
}
