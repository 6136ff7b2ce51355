//! Training the layer vocabulary (docs/models/layers.md, "Training"): a gradient of a layer is
//! a layer of the same shape ([`Linear::zeros_like`] …), so a model's gradients, and AdamW's
//! moments, are that model again with other tensors in it. Each layer has a training forward
//! that keeps what its backward needs (a tape) and a backward that returns the input's gradient
//! and adds the parameters' gradients into the gradient layer.
//!
//! The training forward of a residual sub-layer is not fused with its residual: the sub-layer's
//! output `u` is kept, and `x + g ⊙ u` is its own step ([`gated_residual`]), because the gate's
//! gradient needs `u`.

use engine::ops::{
    self, Activation, AttentionGrads, Epilogue, Gate, LinearGrads, ModRows, NormGrads,
};
use engine::{Context, DType, Recorder, Tensor};

use super::{AdaLn, Attention, LayerNorm, Linear, Memory, Mlp, PreNorm};
use crate::checkpoint::Result;

/// f32 zeros of `t`'s shape.
pub fn zeros_like(ctx: &Context, t: &Tensor) -> Result<Tensor> {
    Ok(ctx.upload_f32(t.shape(), &vec![0.0; t.len()])?)
}

/// f32 copies of `t`'s values (an f32 master copy of a weight stored f16 or bf16).
pub fn f32_copy(ctx: &Context, t: &Tensor) -> Result<Tensor> {
    if t.dtype() == DType::F32 {
        return Ok(t.clone());
    }
    Ok(ctx.upload_f32(t.shape(), &ctx.read_f32(t)?)?)
}

impl Linear {
    pub fn zeros_like(&self, ctx: &Context) -> Result<Linear> {
        Ok(Linear {
            w: zeros_like(ctx, &self.w)?,
            b: self.b.as_ref().map(|b| zeros_like(ctx, b)).transpose()?,
        })
    }

    /// The backward of `y = x·Wᵀ + b`: adds into `grad`'s W and b, returns dx when `want_dx`.
    pub fn backward(
        &self,
        rec: &mut Recorder,
        x: &Tensor,
        dy: &Tensor,
        grad: &Linear,
        want_dx: bool,
    ) -> Result<Option<Tensor>> {
        let g = LinearGrads {
            dw: Some(&grad.w),
            db: grad.b.as_ref(),
        };
        Ok(ops::linear_backward(rec, x, &self.w, dy, g, want_dx)?)
    }

    /// The backward through a frozen layer: dx alone, no parameter gradient.
    pub fn backward_input(&self, rec: &mut Recorder, x: &Tensor, dy: &Tensor) -> Result<Tensor> {
        Ok(
            ops::linear_backward(rec, x, &self.w, dy, LinearGrads::default(), true)?
                .expect("dx was asked for"),
        )
    }

    /// The backward when dx is wanted.
    pub fn backward_dx(
        &self,
        rec: &mut Recorder,
        x: &Tensor,
        dy: &Tensor,
        grad: &Linear,
    ) -> Result<Tensor> {
        Ok(self
            .backward(rec, x, dy, grad, true)?
            .expect("dx was asked for"))
    }
}

impl LayerNorm {
    pub fn zeros_like(&self, ctx: &Context) -> Result<LayerNorm> {
        let z = |t: &Option<Tensor>| t.as_ref().map(|t| zeros_like(ctx, t)).transpose();
        Ok(LayerNorm {
            kind: self.kind,
            w: z(&self.w)?,
            b: z(&self.b)?,
            eps: self.eps,
            pair: Default::default(),
        })
    }

    pub fn backward(
        &self,
        rec: &mut Recorder,
        x: &Tensor,
        dy: &Tensor,
        grad: &LayerNorm,
    ) -> Result<Tensor> {
        self.backward_into(rec, x, dy, Some(grad))
    }

    /// The backward through a frozen norm: dx alone.
    pub fn backward_input(&self, rec: &mut Recorder, x: &Tensor, dy: &Tensor) -> Result<Tensor> {
        self.backward_into(rec, x, dy, None)
    }

    fn backward_into(
        &self,
        rec: &mut Recorder,
        x: &Tensor,
        dy: &Tensor,
        grad: Option<&LayerNorm>,
    ) -> Result<Tensor> {
        let g = NormGrads {
            dw: grad.and_then(|g| g.w.as_ref()),
            db: grad.and_then(|g| g.b.as_ref()),
        };
        Ok(ops::norm_backward(
            rec,
            x,
            self.kind,
            self.w.as_ref(),
            self.eps,
            dy,
            g,
        )?)
    }
}

impl AdaLn {
    /// Adds the shift and scale gradients into `dm` (rows laid out as the modulation's).
    pub fn backward(
        &self,
        rec: &mut Recorder,
        x: &Tensor,
        m: ModRows<'_>,
        dy: &Tensor,
        dm: ModRows<'_>,
    ) -> Result<Tensor> {
        let (shift, scale) = (self.col, self.col + self.width);
        Ok(ops::modulated_layer_norm_backward(
            rec, x, m, self.group, shift, scale, self.eps, dy, dm,
        )?)
    }

    /// The gradient destination of the gate rows inside the modulation gradient.
    pub fn gate_grad<'a>(&self, dm: ModRows<'a>) -> Gate<'a> {
        self.gate(dm)
    }
}

impl PreNorm {
    pub fn zeros_like(&self, ctx: &Context) -> Result<PreNorm> {
        Ok(match self {
            PreNorm::Affine(n) => PreNorm::Affine(n.zeros_like(ctx)?),
            PreNorm::Adaptive(a) => PreNorm::Adaptive(*a),
        })
    }

    /// `m`/`dm`: the modulation rows and their gradient (adaptive norms).
    pub fn backward(
        &self,
        rec: &mut Recorder,
        x: &Tensor,
        m: Option<ModRows<'_>>,
        dy: &Tensor,
        grad: &PreNorm,
        dm: Option<ModRows<'_>>,
    ) -> Result<Tensor> {
        match (self, grad, m, dm) {
            (PreNorm::Affine(n), PreNorm::Affine(g), _, _) => n.backward(rec, x, dy, g),
            (PreNorm::Adaptive(a), _, Some(m), Some(dm)) => a.backward(rec, x, m, dy, dm),
            _ => unreachable!("a gradient mirrors its norm; an adaptive norm has modulation rows"),
        }
    }
}

/// `x + g ⊙ u` with g the gate rows (none: `x + u`).
pub fn gated_residual(
    rec: &mut Recorder,
    x: &Tensor,
    u: &Tensor,
    gate: Option<Gate<'_>>,
) -> Result<Tensor> {
    Ok(match gate {
        Some(g) => {
            let gu = ops::gate_rows(rec, u, g)?;
            ops::add(rec, x, &gu)?
        }
        None => ops::add(rec, x, u)?,
    })
}

/// The backward of [`gated_residual`] given dy: the residual's gradient is dy itself; returns
/// du, and adds `Σ_{rows of a group} dy ⊙ u` into the gate gradient rows `dgate`.
pub fn gated_residual_backward(
    rec: &mut Recorder,
    u: &Tensor,
    dy: &Tensor,
    gate: Option<Gate<'_>>,
    dgate: Option<Gate<'_>>,
) -> Result<Tensor> {
    let (Some(g), Some(dg)) = (gate, dgate) else {
        return Ok(dy.clone());
    };
    let (rows, n) = (u.rows(), u.cols());
    let prod = ops::mul(rec, dy, u)?;
    let out = ops::View {
        tensor: dg.tensor,
        offset: dg.offset,
        row_stride: dg.row_stride,
        batch_stride: 0,
    };
    ops::row_group_sums_into(
        rec,
        ops::View::shared(&prod, n),
        rows,
        n,
        rows / g.group,
        out,
        true,
    )?;
    Ok(ops::gate_rows(rec, dy, g)?)
}

/// What an attention's backward needs from its training forward.
pub struct AttentionTape {
    /// The normalised input, the projection (Q|K|V or Q), the heads' output and the softmax
    /// statistics.
    n: Tensor,
    proj: Tensor,
    a: Tensor,
    stats: Tensor,
    batch: usize,
    lq: usize,
}

impl Attention {
    pub fn zeros_like(&self, ctx: &Context) -> Result<Attention> {
        Ok(Attention {
            q: self.q.zeros_like(ctx)?,
            kv: self.kv.as_ref().map(|kv| kv.zeros_like(ctx)).transpose()?,
            o: self.o.zeros_like(ctx)?,
            heads: self.heads,
            head_dim: self.head_dim,
            scale: self.scale,
        })
    }

    fn stats(&self, rec: &Recorder, batch: usize, lq: usize) -> Result<Tensor> {
        Ok(rec
            .context()
            .empty(&[batch, self.heads, lq, 2], DType::F32)?)
    }

    /// `u = o(SelfAttn(n))` over the `len` tokens of each of `batch` sequences (no residual),
    /// and the tape of its backward.
    pub fn self_attention_train(
        &self,
        rec: &mut Recorder,
        n: &Tensor,
        batch: usize,
        len: usize,
        mask: Option<&Tensor>,
    ) -> Result<(Tensor, AttentionTape)> {
        let qkv = self.q.forward(rec, n, Epilogue::default())?;
        let spec = self.self_spec(&qkv, batch, len, None, mask);
        let a = rec
            .context()
            .empty(&[batch, len, self.inner()], DType::F32)?;
        let stats = self.stats(rec, batch, len)?;
        ops::attention_with_stats_into(rec, &spec, ops::View::contiguous(&a), &stats)?;
        let u = self.o.forward(rec, &a, Epilogue::default())?;
        let tape = AttentionTape {
            n: n.clone(),
            proj: qkv,
            a,
            stats,
            batch,
            lq: len,
        };
        Ok((u, tape))
    }

    /// The backward of [`Attention::self_attention_train`] given du: returns dn and adds the
    /// projections' gradients into `grad`.
    pub fn self_attention_backward(
        &self,
        rec: &mut Recorder,
        tape: &AttentionTape,
        mask: Option<&Tensor>,
        du: &Tensor,
        grad: &Attention,
    ) -> Result<Tensor> {
        self.self_attention_backward_into(rec, tape, mask, du, Some(grad))
    }

    /// The backward through a frozen self-attention: dn alone.
    pub fn self_attention_backward_input(
        &self,
        rec: &mut Recorder,
        tape: &AttentionTape,
        mask: Option<&Tensor>,
        du: &Tensor,
    ) -> Result<Tensor> {
        self.self_attention_backward_into(rec, tape, mask, du, None)
    }

    fn self_attention_backward_into(
        &self,
        rec: &mut Recorder,
        tape: &AttentionTape,
        mask: Option<&Tensor>,
        du: &Tensor,
        grad: Option<&Attention>,
    ) -> Result<Tensor> {
        let da = match grad {
            Some(g) => self.o.backward_dx(rec, &tape.a, du, &g.o)?,
            None => self.o.backward_input(rec, &tape.a, du)?,
        };
        let spec = self.self_spec(&tape.proj, tape.batch, tape.lq, None, mask);
        let dqkv = rec.context().empty(tape.proj.shape(), DType::F32)?;
        let g = Some(&dqkv);
        let grads = AttentionGrads {
            dq: g,
            dk: g,
            dv: g,
        };
        ops::attention_backward(
            rec,
            &spec,
            ops::View::contiguous(&tape.a),
            &tape.stats,
            &da,
            grads,
        )?;
        match grad {
            Some(g) => self.q.backward_dx(rec, &tape.n, &dqkv, &g.q),
            None => self.q.backward_input(rec, &tape.n, &dqkv),
        }
    }

    /// `u = o(Attn(q(n), memory))` (no residual) and the tape of its backward.
    pub fn cross_attention_train(
        &self,
        rec: &mut Recorder,
        n: &Tensor,
        batch: usize,
        lq: usize,
        memory: Memory<'_>,
    ) -> Result<(Tensor, AttentionTape)> {
        let q = self.q.forward(rec, n, Epilogue::default())?;
        let q = q.reshape(&[batch, lq, self.inner()])?;
        let spec = self.cross_spec(&q, batch, lq, memory);
        let a = rec
            .context()
            .empty(&[batch, lq, self.inner()], DType::F32)?;
        let stats = self.stats(rec, batch, lq)?;
        ops::attention_with_stats_into(rec, &spec, ops::View::contiguous(&a), &stats)?;
        let u = self.o.forward(rec, &a, Epilogue::default())?;
        let tape = AttentionTape {
            n: n.clone(),
            proj: q,
            a,
            stats,
            batch,
            lq,
        };
        Ok((u, tape))
    }

    /// The backward of [`Attention::cross_attention_train`]: returns dn, writes the memory's
    /// gradient into `dmemory` (laid out as the memory's `[K | V]`), and adds the query and
    /// output projections' gradients into `grad`.
    pub fn cross_attention_backward(
        &self,
        rec: &mut Recorder,
        tape: &AttentionTape,
        memory: Memory<'_>,
        du: &Tensor,
        grad: &Attention,
        dmemory: &Tensor,
    ) -> Result<Tensor> {
        let da = self.o.backward_dx(rec, &tape.a, du, &grad.o)?;
        let spec = self.cross_spec(&tape.proj, tape.batch, tape.lq, memory);
        let dq = rec.context().empty(tape.proj.shape(), DType::F32)?;
        let grads = AttentionGrads {
            dq: Some(&dq),
            dk: Some(dmemory),
            dv: Some(dmemory),
        };
        ops::attention_backward(
            rec,
            &spec,
            ops::View::contiguous(&tape.a),
            &tape.stats,
            &da,
            grads,
        )?;
        self.q.backward_dx(rec, &tape.n, &dq, &grad.q)
    }
}

/// What an MLP's backward needs.
pub struct MlpTape {
    n: Tensor,
    z: Tensor,
    h: Tensor,
}

impl Mlp {
    pub fn zeros_like(&self, ctx: &Context) -> Result<Mlp> {
        Ok(match self {
            Mlp::Plain { fc1, fc2, act } => Mlp::Plain {
                fc1: fc1.zeros_like(ctx)?,
                fc2: fc2.zeros_like(ctx)?,
                act: *act,
            },
            Mlp::Gated { up, down, act } => Mlp::Gated {
                up: up.zeros_like(ctx)?,
                down: down.zeros_like(ctx)?,
                act: *act,
            },
        })
    }

    /// `u = fc2(act(fc1(n)))` keeping the pre-activation; gated: `u = down(act(a) ⊙ b)` with
    /// `[a | b] = up(n)` kept.
    pub fn forward_train(&self, rec: &mut Recorder, n: &Tensor) -> Result<(Tensor, MlpTape)> {
        self.forward_train_with(rec, n, None)
    }

    /// [`Mlp::forward_train`] with a residual added to the output in the last linear's
    /// epilogue: `x + u` (the residual's gradient is the output's).
    pub fn forward_train_residual(
        &self,
        rec: &mut Recorder,
        n: &Tensor,
        residual: &Tensor,
    ) -> Result<(Tensor, MlpTape)> {
        self.forward_train_with(rec, n, Some(residual))
    }

    fn forward_train_with(
        &self,
        rec: &mut Recorder,
        n: &Tensor,
        residual: Option<&Tensor>,
    ) -> Result<(Tensor, MlpTape)> {
        let (fc1, fc2, act) = match self {
            Mlp::Plain { fc1, fc2, act }
            | Mlp::Gated {
                up: fc1,
                down: fc2,
                act,
            } => (fc1, fc2, *act),
        };
        let z = fc1.forward(rec, n, Epilogue::default())?;
        let h = match self {
            Mlp::Plain { .. } => ops::activation(rec, &z, act)?,
            Mlp::Gated { .. } => ops::gated(rec, &z, act)?,
        };
        let epi = Epilogue {
            residual,
            ..Default::default()
        };
        let y = fc2.forward(rec, &h, epi)?;
        Ok((y, MlpTape { n: n.clone(), z, h }))
    }

    pub fn backward(
        &self,
        rec: &mut Recorder,
        tape: &MlpTape,
        du: &Tensor,
        grad: &Mlp,
    ) -> Result<Tensor> {
        self.backward_into(rec, tape, du, Some(grad))
    }

    /// The backward through a frozen MLP: dn alone.
    pub fn backward_input(
        &self,
        rec: &mut Recorder,
        tape: &MlpTape,
        du: &Tensor,
    ) -> Result<Tensor> {
        self.backward_into(rec, tape, du, None)
    }

    fn backward_into(
        &self,
        rec: &mut Recorder,
        tape: &MlpTape,
        du: &Tensor,
        grad: Option<&Mlp>,
    ) -> Result<Tensor> {
        // a frozen linear's backward: dx alone
        let back =
            |rec: &mut Recorder, l: &Linear, x: &Tensor, dy: &Tensor, g: Option<&Linear>| match g {
                Some(g) => l.backward_dx(rec, x, dy, g),
                None => l.backward_input(rec, x, dy),
            };
        match (self, grad) {
            (Mlp::Plain { fc1, fc2, act }, g) => {
                let (g1, g2) = match g {
                    Some(Mlp::Plain { fc1, fc2, .. }) => (Some(fc1), Some(fc2)),
                    None => (None, None),
                    Some(_) => unreachable!("a gradient holder of another MLP kind"),
                };
                let dh = back(rec, fc2, &tape.h, du, g2)?;
                let dz = ops::activation_backward(rec, &tape.z, &dh, *act)?;
                back(rec, fc1, &tape.n, &dz, g1)
            }
            (Mlp::Gated { up, down, act }, g) => {
                let (gu, gd) = match g {
                    Some(Mlp::Gated { up, down, .. }) => (Some(up), Some(down)),
                    None => (None, None),
                    Some(_) => unreachable!("a gradient holder of another MLP kind"),
                };
                // h = act(a) ⊙ b:  da = dh ⊙ b ⊙ act'(a),  db = dh ⊙ act(a)
                let dh = back(rec, down, &tape.h, du, gd)?;
                let last = tape.z.shape().len() - 1;
                let f = tape.z.shape()[last] / 2;
                let a = ops::slice(rec, &tape.z, last, 0, f)?;
                let b = ops::slice(rec, &tape.z, last, f, f)?;
                let dhb = ops::mul(rec, &dh, &b)?;
                let da = ops::activation_backward(rec, &a, &dhb, *act)?;
                let act_a = ops::activation(rec, &a, *act)?;
                let db = ops::mul(rec, &dh, &act_a)?;
                let dz = ops::concat(rec, &[&da, &db], last)?;
                back(rec, up, &tape.n, &dz, gu)
            }
        }
    }
}

/// The activation layers the training forward of a model applies between its linears.
pub fn silu(rec: &mut Recorder, z: &Tensor) -> Result<Tensor> {
    Ok(ops::activation(rec, z, Activation::Silu)?)
}

pub fn silu_backward(rec: &mut Recorder, z: &Tensor, dy: &Tensor) -> Result<Tensor> {
    Ok(ops::activation_backward(rec, z, dy, Activation::Silu)?)
}
