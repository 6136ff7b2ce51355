//! Training DINOv2's last blocks and its patch embedding with the policy (docs/training.md,
//! "Training the vision encoder"): the seed's ParaVLA fine-tunes blocks 20–23 of DINOv2-L and
//! the patch embedding, every other tensor frozen (../shared/spec/models.md §3.2).
//!
//! The same equations as [`crate::dinov2`], each layer's residual unfused so its LayerScale's
//! gradient can be formed:
//!
//! ```text
//! x1 = x + λ1 ⊙ u1,  u1 = SelfAttn(LN1(x))      dλ1 = Σ_rows dx1 ⊙ u1,  du1 = λ1 ⊙ dx1
//! x2 = x1 + λ2 ⊙ u2, u2 = MLP(LN2(x1))          dλ2 = Σ_rows dx2 ⊙ u2,  du2 = λ2 ⊙ dx2
//! y  = LN(x_L)                                   (the final norm is frozen)
//! ```
//! With the patch embedding trained the gradient also runs back through the frozen blocks
//! (input gradients only) to the patch tokens: dW_patch = Σ d(patch token)ᵀ · im2col(pixels).
//! Without it the forward may start at the first trained block's input (cached features).

use std::path::Path;

use engine::ops::{self, Gate, View};
use engine::{Context, DType, Recorder, Tensor};

use crate::checkpoint::{NamedTensor, Result};
use crate::dinov2::{Dinov2, Layer};
use crate::error::input_err;
use crate::expert::Param;
use crate::nn::train::{f32_copy, zeros_like, AttentionTape, MlpTape};
use crate::nn::{Attention, LayerNorm, Linear, Mlp};

/// The trained part of a DINOv2: its last `layers.len()` blocks and optionally the patch
/// embedding, f32 on the device (the model that trains, its gradient and AdamW's moments all
/// have this shape).
pub struct Dinov2Trainable {
    ctx: Context,
    /// Index of the first trained block.
    pub first: usize,
    pub(crate) layers: Vec<Layer>,
    pub(crate) patch: Option<Linear>,
}

struct LayerTape {
    x: Tensor,
    attn: AttentionTape,
    u1: Tensor,
    x1: Tensor,
    mlp: MlpTape,
    u2: Tensor,
}

/// What the backward needs from a training forward.
pub struct Dinov2Tape {
    /// The im2col columns (patch embedding trained).
    cols: Option<Tensor>,
    /// Each taped block's tape, first block first: every block when the patch embedding
    /// trains, else the trained ones.
    layers: Vec<LayerTape>,
    /// The final norm's input.
    last: Tensor,
    batch: usize,
    lead: usize,
    patches: usize,
}

fn copy_layer(ctx: &Context, l: &Layer) -> Result<Layer> {
    let lin = |x: &Linear| -> Result<Linear> {
        Ok(Linear {
            w: f32_copy(ctx, &x.w)?,
            b: x.b.as_ref().map(|b| f32_copy(ctx, b)).transpose()?,
        })
    };
    let norm = |n: &LayerNorm| -> Result<LayerNorm> {
        Ok(LayerNorm {
            kind: n.kind,
            w: n.w.as_ref().map(|t| f32_copy(ctx, t)).transpose()?,
            b: n.b.as_ref().map(|t| f32_copy(ctx, t)).transpose()?,
            eps: n.eps,
            pair: Default::default(),
        })
    };
    let Mlp::Plain { fc1, fc2, act } = &l.mlp else {
        return Err(input_err(
            "vision encoder",
            "training a SwiGLU DINOv2 (giant) is not supported",
        ));
    };
    Ok(Layer {
        norm1: norm(&l.norm1)?,
        attn: Attention {
            q: lin(&l.attn.q)?,
            kv: None,
            o: lin(&l.attn.o)?,
            heads: l.attn.heads,
            head_dim: l.attn.head_dim,
            scale: l.attn.scale,
        },
        ls1: f32_copy(ctx, &l.ls1)?,
        norm2: norm(&l.norm2)?,
        mlp: Mlp::Plain {
            fc1: lin(fc1)?,
            fc2: lin(fc2)?,
            act: *act,
        },
        ls2: f32_copy(ctx, &l.ls2)?,
    })
}

fn zero_layer(ctx: &Context, l: &Layer) -> Result<Layer> {
    Ok(Layer {
        norm1: l.norm1.zeros_like(ctx)?,
        attn: l.attn.zeros_like(ctx)?,
        ls1: zeros_like(ctx, &l.ls1)?,
        norm2: l.norm2.zeros_like(ctx)?,
        mlp: l.mlp.zeros_like(ctx)?,
        ls2: zeros_like(ctx, &l.ls2)?,
    })
}

/// `x + λ ⊙ u` (λ per column).
fn scaled_residual(rec: &mut Recorder, x: &Tensor, u: &Tensor, ls: &Tensor) -> Result<Tensor> {
    let su = ops::gate_rows(rec, u, per_column(ls))?;
    Ok(ops::add(rec, x, &su)?)
}

fn per_column(ls: &Tensor) -> Gate<'_> {
    Gate {
        tensor: ls,
        offset: 0,
        row_stride: 0,
        group: 1,
    }
}

/// Adds Σ_rows dy ⊙ u into `dls` (a LayerScale's gradient).
fn scale_grad(rec: &mut Recorder, dy: &Tensor, u: &Tensor, dls: &Tensor) -> Result<()> {
    let prod = ops::mul(rec, dy, u)?;
    let d = dls.len();
    Ok(ops::row_group_sums_into(
        rec,
        View::shared(&prod, d),
        prod.len() / d,
        d,
        1,
        View::shared(dls, d),
        true,
    )?)
}

fn layer_forward_train(
    rec: &mut Recorder,
    l: &Layer,
    x: &Tensor,
    b: usize,
    t: usize,
) -> Result<(Tensor, LayerTape)> {
    let n1 = l.norm1.forward(rec, x)?;
    let (u1, attn) = l.attn.self_attention_train(rec, &n1, b, t, None)?;
    let x1 = scaled_residual(rec, x, &u1, &l.ls1)?;
    let n2 = l.norm2.forward(rec, &x1)?;
    let (u2, mlp) = l.mlp.forward_train(rec, &n2)?;
    let x2 = scaled_residual(rec, &x1, &u2, &l.ls2)?;
    let tape = LayerTape {
        x: x.clone(),
        attn,
        u1,
        x1,
        mlp,
        u2,
    };
    Ok((x2, tape))
}

/// The backward of one block from dx2; with `grad`, adds the block's parameter gradients.
fn layer_backward(
    rec: &mut Recorder,
    l: &Layer,
    tape: &LayerTape,
    dx2: &Tensor,
    grad: Option<&Layer>,
) -> Result<Tensor> {
    if let Some(g) = grad {
        scale_grad(rec, dx2, &tape.u2, &g.ls2)?;
    }
    let du2 = ops::gate_rows(rec, dx2, per_column(&l.ls2))?;
    let dn2 = match grad {
        Some(g) => l.mlp.backward(rec, &tape.mlp, &du2, &g.mlp)?,
        None => l.mlp.backward_input(rec, &tape.mlp, &du2)?,
    };
    let dres = match grad {
        Some(g) => l.norm2.backward(rec, &tape.x1, &dn2, &g.norm2)?,
        None => l.norm2.backward_input(rec, &tape.x1, &dn2)?,
    };
    let dx1 = ops::add(rec, dx2, &dres)?;
    if let Some(g) = grad {
        scale_grad(rec, &dx1, &tape.u1, &g.ls1)?;
    }
    let du1 = ops::gate_rows(rec, &dx1, per_column(&l.ls1))?;
    let dn1 = match grad {
        Some(g) => l
            .attn
            .self_attention_backward(rec, &tape.attn, None, &du1, &g.attn)?,
        None => l
            .attn
            .self_attention_backward_input(rec, &tape.attn, None, &du1)?,
    };
    let dres = match grad {
        Some(g) => l.norm1.backward(rec, &tape.x, &dn1, &g.norm1)?,
        None => l.norm1.backward_input(rec, &tape.x, &dn1)?,
    };
    Ok(ops::add(rec, &dx1, &dres)?)
}

impl Dinov2Trainable {
    /// f32 copies of the last `blocks` blocks of `encoder` and, with `patch`, its patch
    /// embedding.
    pub fn new(encoder: &Dinov2, blocks: usize, patch: bool) -> Result<Dinov2Trainable> {
        let n = encoder.layers.len();
        if blocks > n {
            return Err(input_err(
                "vision_blocks",
                format!("{blocks} blocks of a {n}-block DINOv2"),
            ));
        }
        let ctx = encoder.ctx.clone();
        let layers = encoder.layers[n - blocks..]
            .iter()
            .map(|l| copy_layer(&ctx, l))
            .collect::<Result<Vec<_>>>()?;
        let patch = patch
            .then(|| -> Result<Linear> {
                Ok(Linear {
                    w: f32_copy(&ctx, &encoder.patch.w)?,
                    b: encoder
                        .patch
                        .b
                        .as_ref()
                        .map(|b| f32_copy(&ctx, b))
                        .transpose()?,
                })
            })
            .transpose()?;
        Ok(Dinov2Trainable {
            first: n - blocks,
            layers,
            patch,
            ctx,
        })
    }

    /// The same shape with every tensor zero: a gradient, or an AdamW moment.
    pub fn zeros_like(&self) -> Result<Dinov2Trainable> {
        let ctx = &self.ctx;
        Ok(Dinov2Trainable {
            first: self.first,
            layers: self
                .layers
                .iter()
                .map(|l| zero_layer(ctx, l))
                .collect::<Result<_>>()?,
            patch: self.patch.as_ref().map(|p| p.zeros_like(ctx)).transpose()?,
            ctx: ctx.clone(),
        })
    }

    /// Every tensor under Hugging Face's `Dinov2Model` names (the fused Q | K | V as its three
    /// tensors' rows).
    pub fn params(&self) -> Vec<Param<'_>> {
        let mut out: Vec<Param<'_>> = Vec::new();
        fn put<'a>(out: &mut Vec<Param<'a>>, names: Vec<String>, t: &'a Tensor) {
            out.push(Param { names, tensor: t });
        }
        macro_rules! push {
            ($names:expr, $t:expr) => {
                put(&mut out, $names, $t)
            };
        }
        if let Some(p) = &self.patch {
            let conv = "embeddings.patch_embeddings.projection";
            push!(vec![format!("{conv}.weight")], &p.w);
            if let Some(b) = &p.b {
                push!(vec![format!("{conv}.bias")], b);
            }
        }
        for (i, l) in self.layers.iter().enumerate() {
            let p = |s: &str| format!("encoder.layer.{}.{s}", self.first + i);
            let qkv = |k: &str| -> Vec<String> {
                ["query", "key", "value"]
                    .iter()
                    .map(|w| p(&format!("attention.attention.{w}.{k}")))
                    .collect()
            };
            push!(qkv("weight"), &l.attn.q.w);
            if let Some(b) = &l.attn.q.b {
                push!(qkv("bias"), b);
            }
            push!(vec![p("attention.output.dense.weight")], &l.attn.o.w);
            if let Some(b) = &l.attn.o.b {
                push!(vec![p("attention.output.dense.bias")], b);
            }
            for (name, n) in [("norm1", &l.norm1), ("norm2", &l.norm2)] {
                for (k, t) in [("weight", &n.w), ("bias", &n.b)] {
                    if let Some(t) = t {
                        push!(vec![p(&format!("{name}.{k}"))], t);
                    }
                }
            }
            push!(vec![p("layer_scale1.lambda1")], &l.ls1);
            push!(vec![p("layer_scale2.lambda1")], &l.ls2);
            let Mlp::Plain { fc1, fc2, .. } = &l.mlp else {
                unreachable!("checked in new")
            };
            for (name, lin) in [("fc1", fc1), ("fc2", fc2)] {
                push!(vec![p(&format!("mlp.{name}.weight"))], &lin.w);
                if let Some(b) = &lin.b {
                    push!(vec![p(&format!("mlp.{name}.bias"))], b);
                }
            }
        }
        out
    }

    /// Whether the forward starts at the pixels (the patch embedding trains) rather than at
    /// the first trained block's input.
    pub fn from_pixels(&self) -> bool {
        self.patch.is_some()
    }

    /// The training forward: from `input`, the pixels (B, C, H, W) when the patch embedding
    /// trains, else the first trained block's input (B, T, D); returns `last_hidden_state`
    /// (B, T, D) and the tape.
    pub fn forward_train(
        &self,
        rec: &mut Recorder,
        encoder: &Dinov2,
        input: &Tensor,
    ) -> Result<(Tensor, Dinov2Tape)> {
        let c = &encoder.config;
        let lead = 1 + c.registers;
        let mut tapes = Vec::new();
        let (mut x, cols, b, t) = match &self.patch {
            Some(patch) => {
                let (b, gh, gw) = encoder.grid_of(input)?;
                let (x0, cols) = encoder.embeddings_with(rec, input, gh, gw, patch)?;
                let t = lead + gh * gw;
                let mut x = x0;
                // the frozen blocks, taped for their input gradients
                for l in &encoder.layers[..self.first] {
                    let (y, tape) = layer_forward_train(rec, l, &x, b, t)?;
                    tapes.push(tape);
                    x = y;
                }
                (x, Some(cols), b, t)
            }
            None => match input.shape() {
                [b, t, d] if *d == c.hidden => (input.clone(), None, *b, *t),
                s => {
                    return Err(input_err(
                        "vision features",
                        format!("shape {s:?} is not (B, T, {})", c.hidden),
                    ))
                }
            },
        };
        for l in &self.layers {
            let (y, tape) = layer_forward_train(rec, l, &x, b, t)?;
            tapes.push(tape);
            x = y;
        }
        let y = encoder.norm.forward(rec, &x)?;
        let tape = Dinov2Tape {
            cols,
            layers: tapes,
            last: x,
            batch: b,
            lead,
            patches: t - lead,
        };
        Ok((y, tape))
    }

    /// The backward from `dy` (laid out as the forward's output): adds the trained tensors'
    /// gradients into `grad`.
    pub fn backward(
        &self,
        rec: &mut Recorder,
        encoder: &Dinov2,
        tape: Dinov2Tape,
        dy: &Tensor,
        grad: &Dinov2Trainable,
    ) -> Result<()> {
        let mut dx = encoder.norm.backward_input(rec, &tape.last, dy)?;
        let frozen = tape.layers.len() - self.layers.len();
        for (i, lt) in tape.layers.iter().enumerate().rev() {
            if i >= frozen {
                let k = i - frozen;
                dx = layer_backward(rec, &self.layers[k], lt, &dx, Some(&grad.layers[k]))?;
            } else if self.patch.is_some() {
                dx = layer_backward(rec, &encoder.layers[i], lt, &dx, None)?;
            }
        }
        if let (Some(p), Some(g), Some(cols)) = (&self.patch, &grad.patch, &tape.cols) {
            let d = encoder.config.hidden;
            let dpatch = ops::slice(rec, &dx, 1, tape.lead, tape.patches)?
                .reshape(&[tape.batch * tape.patches, d])?;
            let cols = cols.reshape(&[tape.batch * tape.patches, cols.cols()])?;
            p.backward(rec, &cols, &dpatch, g, false)?;
        }
        Ok(())
    }

    /// Sets every tensor to zero (a gradient before accumulating into it).
    pub fn zero(&self, rec: &mut Recorder) -> Result<()> {
        for p in self.params() {
            ops::fill(rec, p.tensor, 0.0)?;
        }
        Ok(())
    }

    /// Every tensor of `encoder` under Hugging Face's names with the trained ones in place of
    /// the encoder's: a whole `Dinov2Model` (plain: no registers, GELU MLP).
    pub fn full_tensors(&self, encoder: &Dinov2) -> Result<Vec<NamedTensor>> {
        let c = &encoder.config;
        if c.registers > 0 || c.swiglu {
            return Err(input_err(
                "vision encoder",
                "saving a trained DINOv2 with registers or SwiGLU is not supported",
            ));
        }
        let ctx = &self.ctx;
        let d = c.hidden;
        let read = |t: &Tensor| -> Result<Vec<f32>> { Ok(ctx.read_f32(t)?) };
        let mut out = Vec::new();
        let mut push = |name: String, shape: Vec<usize>, data: Vec<f32>| {
            out.push(NamedTensor { name, shape, data });
        };
        let patch = self.patch.as_ref().unwrap_or(&encoder.patch);
        let conv = "embeddings.patch_embeddings.projection";
        push(
            format!("{conv}.weight"),
            vec![d, c.channels, c.patch, c.patch],
            read(&patch.w)?,
        );
        if let Some(b) = &patch.b {
            push(format!("{conv}.bias"), vec![d], read(b)?);
        }
        push(
            "embeddings.cls_token".into(),
            vec![1, 1, d],
            encoder.cls.clone(),
        );
        // HF's mask token is unused at inference (no bool_masked_pos); kept zero
        push("embeddings.mask_token".into(), vec![1, d], vec![0.0; d]);
        push(
            "embeddings.position_embeddings".into(),
            vec![1, encoder.pos.len() / d, d],
            encoder.pos.clone(),
        );
        for (i, frozen) in encoder.layers.iter().enumerate() {
            let l = if i >= self.first {
                &self.layers[i - self.first]
            } else {
                frozen
            };
            let p = |s: &str| format!("encoder.layer.{i}.{s}");
            let qkv_w = read(&l.attn.q.w)?;
            let qkv_b = l.attn.q.b.as_ref().map(read).transpose()?;
            for (j, w) in ["query", "key", "value"].iter().enumerate() {
                let base = p(&format!("attention.attention.{w}"));
                push(
                    format!("{base}.weight"),
                    vec![d, d],
                    qkv_w[j * d * d..(j + 1) * d * d].to_vec(),
                );
                if let Some(b) = &qkv_b {
                    push(
                        format!("{base}.bias"),
                        vec![d],
                        b[j * d..(j + 1) * d].to_vec(),
                    );
                }
            }
            let mut linear = |name: String, lin: &Linear, n: usize, k: usize| -> Result<()> {
                push(format!("{name}.weight"), vec![n, k], read(&lin.w)?);
                if let Some(b) = &lin.b {
                    push(format!("{name}.bias"), vec![n], read(b)?);
                }
                Ok(())
            };
            linear(p("attention.output.dense"), &l.attn.o, d, d)?;
            let Mlp::Plain { fc1, fc2, .. } = &l.mlp else {
                unreachable!("checked above")
            };
            linear(p("mlp.fc1"), fc1, c.mlp_hidden, d)?;
            linear(p("mlp.fc2"), fc2, d, c.mlp_hidden)?;
            for (name, n) in [("norm1", &l.norm1), ("norm2", &l.norm2)] {
                for (k, t) in [("weight", &n.w), ("bias", &n.b)] {
                    if let Some(t) = t {
                        push(p(&format!("{name}.{k}")), vec![d], read(t)?);
                    }
                }
            }
            push(p("layer_scale1.lambda1"), vec![d], read(&l.ls1)?);
            push(p("layer_scale2.lambda1"), vec![d], read(&l.ls2)?);
        }
        for (k, t) in [("weight", &encoder.norm.w), ("bias", &encoder.norm.b)] {
            if let Some(t) = t {
                push(format!("layernorm.{k}"), vec![d], read(t)?);
            }
        }
        Ok(out)
    }

    /// Writes the whole encoder with the trained tensors as a Hugging Face `Dinov2Model` folder
    /// (config.json, model.safetensors f32) that [`Dinov2::load`] and transformers read.
    pub fn save(&self, encoder: &Dinov2, dir: &Path) -> Result<()> {
        let tensors = self.full_tensors(encoder)?;
        let config = crate::random::dinov2_hf_config(&encoder.config);
        crate::checkpoint::write_folder(dir, &config, &tensors, DType::F32)
    }
}
