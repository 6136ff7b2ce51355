//! Training SmolVLA as lerobot 0.4.4 does with `train_expert_only` (docs/models/smolvla.md,
//! "Training"): the VLM (SigLIP, the connector, the token embedding and the SmolLM2 layers) is
//! frozen; the expert, the state projection, the action and time projections and, for GSR and
//! Native+T5, the grounding train.
//!
//! The state token and the grounded language slots sit in the prefix, so their gradients come
//! back through the frozen SmolLM2 layers: the gradient of VLM layer l's (B, Lp, [Q | K | V])
//! is its own attention's (from the layer's output gradient) plus the K/V gradient of the
//! expert layer that reads that layer's keys and values; it goes back through RoPE (rotation
//! by −θ), the fused projection and the RMSNorm into the residual stream. Native SmolVLA's
//! only prefix parameter is `state_proj`, GSR's also the grounding.
//!
//! The loss is lerobot 0.4.4's `forward(batch, noise, time)`: the mean of (u − v)² over
//! (B, chunk, max_action_dim), nothing masked (see [`SmolVla::flow_loss`]).

use engine::ops::{self, AttentionGrads, Strided, View};
use engine::{DType, Recorder, Tensor};

use super::{expert_attention, prefix_attentions, DecoderLayer, Grounding, SmolVla, SmolVlaBatch};
use crate::checkpoint::NamedTensor;
use crate::error::Result;
use crate::nn::train::{silu_backward, MlpTape};
use crate::nn::{LayerNorm, Linear};

/// The [`Parts`] of a model or of its gradient (fields of the same names; the grounding's
/// scalar gate is the field `$gate`).
macro_rules! parts {
    ($m:expr, $gate:ident) => {
        Parts {
            expert: &$m.expert,
            expert_norm: &$m.expert_norm,
            linears: [
                &$m.state_proj,
                &$m.action_in,
                &$m.action_out,
                &$m.time_in,
                &$m.time_out,
            ],
            gsr: $m.gsr.as_ref().map(|g| GsrParts {
                proj: &g.proj,
                ln_q: &g.ln_q,
                ln_kv: &g.ln_kv,
                q: &g.q,
                kv: &g.kv,
                o: &g.o,
                gate: &g.$gate,
            }),
        }
    };
}

/// lerobot's SmolVLA training loss, by release (docs/models/smolvla.md, "lerobot 0.4.4
/// against the newest release").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum LossConvention {
    /// 0.4.4: the mean of (u − v)² over (B, chunk, max_action_dim), nothing masked.
    #[default]
    Lerobot044,
    /// 0.6.1: the steps past the episode's end (`action_is_pad`) and the padded action dims
    /// left out: the sum over the remaining (step, dim < action_dim) entries over their count.
    Lerobot061,
}

impl LossConvention {
    pub fn parse(s: &str) -> Option<LossConvention> {
        match s {
            "lerobot-0.4.4" => Some(LossConvention::Lerobot044),
            "lerobot-0.6.1" => Some(LossConvention::Lerobot061),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            LossConvention::Lerobot044 => "lerobot-0.4.4",
            LossConvention::Lerobot061 => "lerobot-0.6.1",
        }
    }
}

/// What the grounding's backward needs.
pub(super) struct GroundingTape {
    pub h: Tensor,
    pub hn: Tensor,
    pub q: Tensor,
    pub text: Tensor,
    pub p: Tensor,
    pub pn: Tensor,
    pub kv: Tensor,
    pub a: Tensor,
    pub stats: Tensor,
    /// The out projection before the gate.
    pub u: Tensor,
    pub mask: Tensor,
}

/// A VLM layer's input, normalised input and fused Q | K | V after RoPE; `rest` for every
/// layer but the last (whose output nothing reads).
pub(super) struct VlmLayerTape {
    pub h: Tensor,
    pub n1: Tensor,
    pub qkv: Tensor,
    pub rest: Option<VlmLayerRest>,
}

pub(super) struct VlmLayerRest {
    pub att: Tensor,
    /// The softmax statistics of the image/language rows' attention and the state row's.
    pub stats: (Tensor, Tensor),
    pub h_mid: Tensor,
    pub mlp: MlpTape,
}

#[derive(Default)]
pub(super) struct PrefixTape {
    /// The padded state (B, max_state_dim), state_proj's input.
    pub state: Option<Tensor>,
    pub grounding: Option<GroundingTape>,
    pub layers: Vec<VlmLayerTape>,
    pub rope: Option<Tensor>,
    pub no_state: Option<Tensor>,
    pub pad: Option<Tensor>,
    pub image_tokens: usize,
    pub tokens_len: usize,
}

pub(super) struct ExpertLayerTape {
    /// The VLM layer this expert layer belongs to.
    pub layer: usize,
    pub sfx_in: Tensor,
    pub n1: Tensor,
    /// Self-attention: the fused Q | K | V after RoPE; cross-attention: Q after RoPE.
    pub proj: Tensor,
    pub att: Tensor,
    pub stats: Tensor,
    pub sfx_mid: Tensor,
    pub mlp: MlpTape,
}

#[derive(Default)]
pub(super) struct ExpertTape {
    pub xt: Option<Tensor>,
    /// [action_in(x_t) ; sincos(t)], the time MLP's pre-activation and its SiLU.
    pub time_cat: Option<Tensor>,
    pub time_z: Option<Tensor>,
    pub time_act: Option<Tensor>,
    pub layers: Vec<ExpertLayerTape>,
    /// The last expert layer's output and its norm.
    pub last: Option<Tensor>,
    pub normed: Option<Tensor>,
}

fn taped(t: &Option<Tensor>) -> &Tensor {
    t.as_ref().expect("recorded by the training forward")
}

/// The grounding's gradients: its layers again, the gate a scalar (1,).
struct GroundingGrads {
    proj: Linear,
    ln_q: LayerNorm,
    ln_kv: LayerNorm,
    q: Linear,
    kv: Linear,
    o: Linear,
    gate: Tensor,
}

/// The trainable tensors' gradients (f32), laid out as the model's own layers
/// (nn::train's convention: a gradient of a layer is a layer of the same shape).
pub struct SmolVlaGrads {
    expert: Vec<Option<DecoderLayer>>,
    expert_norm: LayerNorm,
    state_proj: Linear,
    action_in: Linear,
    action_out: Linear,
    time_in: Linear,
    time_out: Linear,
    gsr: Option<GroundingGrads>,
}

impl DecoderLayer {
    fn zeros_like(&self, ctx: &engine::Context) -> Result<DecoderLayer> {
        Ok(DecoderLayer {
            norm1: self.norm1.zeros_like(ctx)?,
            q: self.q.zeros_like(ctx)?,
            k: self.k.as_ref().map(|l| l.zeros_like(ctx)).transpose()?,
            v: self.v.as_ref().map(|l| l.zeros_like(ctx)).transpose()?,
            o: self.o.zeros_like(ctx)?,
            norm2: self.norm2.zeros_like(ctx)?,
            mlp: self.mlp.zeros_like(ctx)?,
        })
    }
}

impl Grounding {
    fn zeros_like(&self, ctx: &engine::Context) -> Result<GroundingGrads> {
        Ok(GroundingGrads {
            proj: self.proj.zeros_like(ctx)?,
            ln_q: self.ln_q.zeros_like(ctx)?,
            ln_kv: self.ln_kv.zeros_like(ctx)?,
            q: self.q.zeros_like(ctx)?,
            kv: self.kv.zeros_like(ctx)?,
            o: self.o.zeros_like(ctx)?,
            gate: ctx.upload_f32(&[1], &[0.0])?,
        })
    }

    /// The backward of the grounding given the grounded slots' gradient `dy` (B, L, W): adds
    /// the grounding's gradients into `g` (the language embeddings are frozen, so the slots'
    /// own input gradient is not formed past LN_q).
    fn backward(
        &self,
        rec: &mut Recorder,
        t: &GroundingTape,
        dy: &Tensor,
        g: &GroundingGrads,
    ) -> Result<()> {
        let (b, l, wd) = (t.h.shape()[0], t.h.shape()[1], t.h.shape()[2]);
        let lt = t.text.shape()[1];
        // h~ = h + g·u:  dg = Σ dy ⊙ u,  du = g·dy
        let prod = ops::mul(rec, dy, &t.u)?;
        ops::row_group_sums_into(
            rec,
            View::shared(&prod, 1),
            prod.len(),
            1,
            1,
            View::shared(&g.gate, 1),
            true,
        )?;
        let du = ops::gate_rows(rec, dy, self.gate_columns())?;
        let da = self.o.backward_dx(rec, &t.a, &du, &g.o)?;
        let spec = self.attention_spec(&t.q, &t.kv, &t.mask, b, l, lt, wd);
        let dq = rec.context().empty(t.q.shape(), DType::F32)?;
        let dkv = rec.context().empty(t.kv.shape(), DType::F32)?;
        let grads = AttentionGrads {
            dq: Some(&dq),
            dk: Some(&dkv),
            dv: Some(&dkv),
        };
        ops::attention_backward(rec, &spec, View::contiguous(&t.a), &t.stats, &da, grads)?;
        let dpn = self.kv.backward_dx(rec, &t.pn, &dkv, &g.kv)?;
        let dp = self.ln_kv.backward(rec, &t.p, &dpn, &g.ln_kv)?;
        self.proj.backward(rec, &t.text, &dp, &g.proj, false)?;
        let dhn = self.q.backward_dx(rec, &t.hn, &dq, &g.q)?;
        self.ln_q.backward(rec, &t.h, &dhn, &g.ln_q)?;
        Ok(())
    }
}

/// One gradient as lerobot names it: the rows `rows` of a gradient tensor, or two tensors'
/// rows stacked (nn.MultiheadAttention's in_proj).
struct Entry<'a> {
    name: String,
    parts: Vec<(&'a Tensor, std::ops::Range<usize>)>,
}

impl SmolVla {
    /// Zero gradients of every trainable tensor.
    pub fn zero_grads(&self) -> Result<SmolVlaGrads> {
        let ctx = &self.ctx;
        Ok(SmolVlaGrads {
            expert: self
                .expert
                .iter()
                .map(|e| e.as_ref().map(|e| e.zeros_like(ctx)).transpose())
                .collect::<Result<_>>()?,
            expert_norm: self.expert_norm.zeros_like(ctx)?,
            state_proj: self.state_proj.zeros_like(ctx)?,
            action_in: self.action_in.zeros_like(ctx)?,
            action_out: self.action_out.zeros_like(ctx)?,
            time_in: self.time_in.zeros_like(ctx)?,
            time_out: self.time_out.zeros_like(ctx)?,
            gsr: self.gsr.as_ref().map(|g| g.zeros_like(ctx)).transpose()?,
        })
    }

    /// Each (sample, chunk step, padded action dim)'s weight in the loss and their sum, by
    /// `convention`; `pad` (B, chunk) flags the steps past the episode's end.
    pub fn loss_weights(&self, pad: &[bool], convention: LossConvention) -> (Vec<f32>, f64) {
        let c = &self.config;
        let pd = c.max_action_dim;
        let w: Vec<f32> = pad
            .iter()
            .flat_map(|&p| {
                (0..pd).map(move |d| match convention {
                    LossConvention::Lerobot044 => 1.0,
                    LossConvention::Lerobot061 => (!p && d < c.action_dim) as u8 as f32,
                })
            })
            .collect();
        let denom = w.iter().map(|&v| v as f64).sum();
        (w, denom)
    }

    /// Records lerobot's training loss on `x` (its `noise` ε) with the actions (B, chunk,
    /// action_dim) and each sample's time, weighted by `weights` ([`Self::loss_weights`]) over
    /// `denom` (the whole batch's, when this is one micro-batch of it), and its backward,
    /// adding every trainable tensor's gradient into `grads`; returns the loss (1,) on the
    /// device.
    #[allow(clippy::too_many_arguments)]
    pub fn record_loss_and_grads(
        &self,
        rec: &mut Recorder,
        x: &SmolVlaBatch,
        actions: &[f32],
        time: &[f32],
        weights: &[f32],
        denom: f64,
        grads: &SmolVlaGrads,
    ) -> Result<Tensor> {
        let c = &self.config;
        let (xt, u) = self.flow_targets(x, actions, time)?;
        let shape = [x.batch, c.chunk, c.max_action_dim];
        let mut prefix_tape = PrefixTape::default();
        let p = self.record_prefix(rec, x, Some(&mut prefix_tape))?;
        let xt = self.ctx.upload_f32(&shape, &xt)?;
        let u = self.ctx.upload_f32(&shape, &u)?;
        let mut expert_tape = ExpertTape::default();
        let v = self.velocity_captured(rec, &p.memory, &xt, time, None, Some(&mut expert_tape))?;
        if weights.len() != v.len() {
            return Err(crate::error::input_err(
                "loss weights",
                format!("{} for {} values", weights.len(), v.len()),
            ));
        }
        let w = self.ctx.upload_f32(v.shape(), weights)?;
        let (loss, dv) = ops::mse_weighted(rec, &v, &u, &w, denom)?;
        let dkv = self.expert_backward(rec, &p, &expert_tape, &dv, grads)?;
        self.prefix_backward(rec, &prefix_tape, dkv, grads)?;
        Ok(loss)
    }

    /// `paravla train grad`: the loss and every trainable tensor's gradient, named as
    /// lerobot's `named_parameters` (the checkpoint's prefix), in one submit.
    pub fn loss_and_gradients(
        &self,
        x: &SmolVlaBatch,
        actions: &[f32],
        time: &[f32],
    ) -> Result<(f64, Vec<NamedTensor>)> {
        let grads = self.zero_grads()?;
        let mut rec = self.ctx.recorder("smolvla train grad");
        let pad = vec![false; x.batch * self.config.chunk];
        let (w, denom) = self.loss_weights(&pad, LossConvention::Lerobot044);
        let loss = self.record_loss_and_grads(&mut rec, x, actions, time, &w, denom, &grads)?;
        let r = rec.read(&loss);
        rec.submit();
        let loss = r.wait()?[0] as f64;
        Ok((loss, self.named_gradients(&grads)?))
    }

    /// The expert's backward from dv: adds the expert-side gradients; returns, per VLM layer,
    /// the gradient of that layer's prefix Q | K | V (B, Lp, qkv_w; Q columns zero) where an
    /// expert layer reads it.
    fn expert_backward(
        &self,
        rec: &mut Recorder,
        p: &super::Prefixed,
        tape: &ExpertTape,
        dv: &Tensor,
        g: &SmolVlaGrads,
    ) -> Result<Vec<Option<Tensor>>> {
        let c = &self.config;
        let t = &c.text;
        let ctx = rec.context().clone();
        let m = &p.memory;
        let (b, lp, ch, we) = (m.batch, m.prefix_len, c.chunk, c.expert_hidden);
        let (hq, kv, hd) = (t.heads, t.kv_heads, t.head_dim);
        let (qd, kvd) = (hq * hd, kv * hd);
        let qkv_w = qd + 2 * kvd;
        let dout = self
            .action_out
            .backward_dx(rec, taped(&tape.normed), dv, &g.action_out)?;
        let mut dsfx = self
            .expert_norm
            .backward(rec, taped(&tape.last), &dout, &g.expert_norm)?;
        let mut dprefix: Vec<Option<Tensor>> = (0..c.vlm_layers).map(|_| None).collect();
        for lt in tape.layers.iter().rev() {
            let l = lt.layer;
            let e = self.expert[l].as_ref().expect("a taped expert layer");
            let ge = g.expert[l].as_ref().expect("a gradient per expert layer");
            let dn2 = e.mlp.backward(rec, &lt.mlp, &dsfx, &ge.mlp)?;
            let dres = e.norm2.backward(rec, &lt.sfx_mid, &dn2, &ge.norm2)?;
            let dmid = ops::add(rec, &dsfx, &dres)?;
            let da = e.o.backward_dx(rec, &lt.att, &dmid, &ge.o)?;
            let spec = expert_attention(c, m, l, &lt.proj);
            let mem = m.memories[l].as_ref().expect("a memory per expert layer");
            let dmem = ctx.empty(mem.shape(), DType::F32)?;
            let dproj = ctx.empty(lt.proj.shape(), DType::F32)?;
            let grads = AttentionGrads {
                dq: Some(&dproj),
                dk: Some(&dmem),
                dv: Some(&dmem),
            };
            ops::attention_backward(rec, &spec, View::contiguous(&lt.att), &lt.stats, &da, grads)?;
            // the prefix's K/V gradient, in the VLM layer's Q | K | V layout
            let dkv = ctx.empty(&[b, lp, qkv_w], DType::F32)?;
            ops::fill(rec, &dkv, 0.0)?;
            let into_prefix = |rec: &mut Recorder,
                               src: &Tensor,
                               off: usize,
                               rs: usize,
                               width: usize,
                               col: usize|
             -> Result<()> {
                ops::copy_strided_into(
                    rec,
                    src,
                    Strided {
                        offset: off,
                        strides: [src.len() / b, rs, 1, 0],
                    },
                    &dkv,
                    Strided {
                        offset: col,
                        strides: [lp * qkv_w, qkv_w, 1, 0],
                    },
                    [b, lp, width, 1],
                )?;
                Ok(())
            };
            let dn1 = if c.self_attends(l) {
                // the actions' own K | V rows go back into their projection's gradient
                ops::copy_strided_into(
                    rec,
                    &dmem,
                    Strided {
                        offset: lp * 2 * kvd,
                        strides: [(lp + ch) * 2 * kvd, 2 * kvd, 1, 0],
                    },
                    &dproj,
                    Strided {
                        offset: qd,
                        strides: [ch * qkv_w, qkv_w, 1, 0],
                    },
                    [b, ch, 2 * kvd, 1],
                )?;
                into_prefix(rec, &dmem, 0, 2 * kvd, 2 * kvd, qd)?;
                ops::rope_backward(rec, &dproj, &m.rope_self, hq + kv, hd, 0, qkv_w)?;
                e.q.backward_dx(rec, &lt.n1, &dproj, &ge.q)?
            } else {
                // memory = [k_proj(K_l) | v_proj(V_l)] of the prefix
                let cache = &p.caches[l];
                for (proj, gproj, col, mcol) in [(&e.k, &ge.k, qd, 0), (&e.v, &ge.v, qd + kvd, kvd)]
                {
                    let (proj, gproj) = (
                        proj.as_ref().expect("cross layer"),
                        gproj.as_ref().expect("cross layer"),
                    );
                    let contiguous = |rec: &mut Recorder,
                                      src: &Tensor,
                                      off: usize,
                                      rs: usize|
                     -> Result<Tensor> {
                        let y = ctx.empty(&[b, lp, kvd], DType::F32)?;
                        ops::copy_strided_into(
                            rec,
                            src,
                            Strided {
                                offset: off,
                                strides: [lp * rs, rs, 1, 0],
                            },
                            &y,
                            Strided {
                                offset: 0,
                                strides: [lp * kvd, kvd, 1, 0],
                            },
                            [b, lp, kvd, 1],
                        )?;
                        Ok(y)
                    };
                    let x = contiguous(rec, cache, col, qkv_w)?;
                    let dy = contiguous(rec, &dmem, mcol, 2 * kvd)?;
                    let dx = proj.backward_dx(rec, &x, &dy, gproj)?;
                    into_prefix(rec, &dx, 0, kvd, kvd, col)?;
                }
                ops::rope_backward(rec, &dproj, &m.rope_cross, hq, hd, 0, qd)?;
                e.q.backward_dx(rec, &lt.n1, &dproj, &ge.q)?
            };
            let dres = e.norm1.backward(rec, &lt.sfx_in, &dn1, &ge.norm1)?;
            dsfx = ops::add(rec, &dmid, &dres)?;
            dprefix[l] = Some(dkv);
        }
        // s = time_out(silu(time_in([action_in(x_t) ; sincos(t)])))
        let dact = self
            .time_out
            .backward_dx(rec, taped(&tape.time_act), &dsfx, &g.time_out)?;
        let dz = silu_backward(rec, taped(&tape.time_z), &dact)?;
        let dcat = self
            .time_in
            .backward_dx(rec, taped(&tape.time_cat), &dz, &g.time_in)?;
        let da = ops::slice(rec, &dcat, 2, 0, we)?;
        self.action_in
            .backward(rec, taped(&tape.xt), &da, &g.action_in, false)?;
        Ok(dprefix)
    }

    /// The backward through the frozen VLM layers, from the expert's K/V gradients down to
    /// the prefix embeddings, then into state_proj and the grounding.
    fn prefix_backward(
        &self,
        rec: &mut Recorder,
        tape: &PrefixTape,
        dkv: Vec<Option<Tensor>>,
        g: &SmolVlaGrads,
    ) -> Result<()> {
        let c = &self.config;
        let t = &c.text;
        let ctx = rec.context().clone();
        let (hq, kv, hd) = (t.heads, t.kv_heads, t.head_dim);
        let qkv_w = (hq + 2 * kv) * hd;
        let (rope, no_state, pad) = (taped(&tape.rope), taped(&tape.no_state), taped(&tape.pad));
        // the gradient of the current layer's output (None: nothing reaches it)
        let mut dh: Option<Tensor> = None;
        for (l, lt) in tape.layers.iter().enumerate().rev() {
            let layer = &self.vlm[l];
            let (b, lp) = (lt.h.shape()[0], lt.h.shape()[1]);
            let mut dmid = None;
            let mut dqkv = None;
            if let (Some(dy), Some(r)) = (&dh, &lt.rest) {
                let dn2 = layer.mlp.backward_input(rec, &r.mlp, dy)?;
                let dres = layer.norm2.backward_input(rec, &r.h_mid, &dn2)?;
                let dm = ops::add(rec, dy, &dres)?;
                let da = layer.o.backward_input(rec, &r.att, &dm)?;
                // both attentions write into one Q | K | V gradient, except the state row's
                // keys and values (its attention reads them all), summed after
                let d = ctx.empty(&[b, lp, qkv_w], DType::F32)?;
                let dstate = ctx.empty(&[b, lp, qkv_w], DType::F32)?;
                ops::fill(rec, &d, 0.0)?;
                ops::fill(rec, &dstate, 0.0)?;
                let [(rows, rows_out), (state, state_out)] =
                    prefix_attentions(c, &lt.qkv, &r.att, b, lp, no_state, pad);
                let all = AttentionGrads {
                    dq: Some(&d),
                    dk: Some(&d),
                    dv: Some(&d),
                };
                ops::attention_backward(rec, &rows, rows_out, &r.stats.0, &da, all)?;
                let split = AttentionGrads {
                    dq: Some(&d),
                    dk: Some(&dstate),
                    dv: Some(&dstate),
                };
                ops::attention_backward(rec, &state, state_out, &r.stats.1, &da, split)?;
                dqkv = Some(ops::add(rec, &d, &dstate)?);
                dmid = Some(dm);
            }
            if let Some(k) = &dkv[l] {
                dqkv = Some(match dqkv {
                    Some(d) => ops::add(rec, &d, k)?,
                    None => k.clone(),
                });
            }
            dh = match dqkv {
                Some(dqkv) => {
                    ops::rope_backward(rec, &dqkv, rope, hq + kv, hd, 0, qkv_w)?;
                    let dn1 = layer.q.backward_input(rec, &lt.n1, &dqkv)?;
                    let dres = layer.norm1.backward_input(rec, &lt.h, &dn1)?;
                    Some(match dmid {
                        Some(m) => ops::add(rec, &m, &dres)?,
                        None => dres,
                    })
                }
                None => dmid,
            };
        }
        let Some(dh) = dh else { return Ok(()) };
        let lp = dh.shape()[1];
        let b = dh.shape()[0];
        let dstate = ops::slice(rec, &dh, 1, lp - 1, 1)?.reshape(&[b, t.hidden])?;
        self.state_proj
            .backward(rec, taped(&tape.state), &dstate, &g.state_proj, false)?;
        if let (Some(gr), Some(gt), Some(gg)) = (&self.gsr, &tape.grounding, &g.gsr) {
            let dlang = ops::slice(rec, &dh, 1, tape.image_tokens, tape.tokens_len)?;
            gr.backward(rec, gt, &dlang, gg)?;
        }
        Ok(())
    }

    /// Every trainable tensor's gradient under lerobot's parameter name, read back.
    pub fn named_gradients(&self, g: &SmolVlaGrads) -> Result<Vec<NamedTensor>> {
        self.read_named(&g.parts())
    }

    /// The trainable tensors' current values under lerobot's parameter names.
    pub fn named_trainables(&self) -> Result<Vec<NamedTensor>> {
        self.read_named(&self.parts())
    }

    /// The trainable tensors themselves, in the order of [`SmolVlaGrads::tensors`].
    pub fn trainable_tensors(&self) -> Vec<&Tensor> {
        self.parts().tensors()
    }

    /// Broadcasts the grounding's trained gate g into the per-column factor its forward reads
    /// (after an optimiser step changed g).
    pub fn record_gate_refresh(&self, rec: &mut Recorder) -> Result<()> {
        if let Some(g) = &self.gsr {
            let w = g.gate.len();
            ops::copy_strided_into(
                rec,
                &g.gate_scalar,
                Strided {
                    offset: 0,
                    strides: [0; 4],
                },
                &g.gate,
                Strided {
                    offset: 0,
                    strides: [w, 1, 1, 1],
                },
                [1, w, 1, 1],
            )?;
        }
        Ok(())
    }

    fn parts(&self) -> Parts<'_> {
        parts!(self, gate_scalar)
    }

    fn read_named(&self, parts: &Parts<'_>) -> Result<Vec<NamedTensor>> {
        let mut out = Vec::new();
        for e in parts.entries(&self.config, &self.names_prefix) {
            let mut data = Vec::new();
            let mut shape = e.parts[0].0.shape().to_vec();
            shape[0] = 0;
            for (x, r) in &e.parts {
                let all = self.ctx.read_f32(x)?;
                let row = x.len() / x.shape()[0];
                data.extend_from_slice(&all[r.start * row..r.end * row]);
                shape[0] += r.len();
            }
            out.push(NamedTensor {
                name: e.name,
                shape,
                data,
            });
        }
        Ok(out)
    }
}

/// The trainable layers of a model or of its gradient (the same structure).
struct Parts<'a> {
    expert: &'a [Option<DecoderLayer>],
    expert_norm: &'a LayerNorm,
    /// state_proj, action_in_proj, action_out_proj, action_time_mlp_in, action_time_mlp_out.
    linears: [&'a Linear; 5],
    gsr: Option<GsrParts<'a>>,
}

struct GsrParts<'a> {
    proj: &'a Linear,
    ln_q: &'a LayerNorm,
    ln_kv: &'a LayerNorm,
    q: &'a Linear,
    kv: &'a Linear,
    o: &'a Linear,
    /// (1,).
    gate: &'a Tensor,
}

const LINEAR_NAMES: [&str; 5] = [
    "state_proj",
    "action_in_proj",
    "action_out_proj",
    "action_time_mlp_in",
    "action_time_mlp_out",
];

fn norm_tensors(n: &LayerNorm) -> impl Iterator<Item = &Tensor> {
    n.w.iter().chain(n.b.iter())
}

fn linear_tensors(l: &Linear) -> impl Iterator<Item = &Tensor> {
    std::iter::once(&l.w).chain(l.b.iter())
}

impl<'a> Parts<'a> {
    /// Every tensor once, in a fixed order (AdamW pairs parameters, gradients and moments by
    /// it).
    fn tensors(&self) -> Vec<&'a Tensor> {
        let mut out: Vec<&'a Tensor> = Vec::new();
        for e in self.expert.iter().flatten() {
            out.extend(norm_tensors(&e.norm1));
            out.extend(linear_tensors(&e.q));
            for l in e.k.iter().chain(e.v.iter()) {
                out.extend(linear_tensors(l));
            }
            out.extend(linear_tensors(&e.o));
            out.extend(norm_tensors(&e.norm2));
            let crate::nn::Mlp::Gated { up, down, .. } = &e.mlp else {
                unreachable!("SmolLM2's MLP is gated")
            };
            out.extend(linear_tensors(up));
            out.extend(linear_tensors(down));
        }
        out.extend(norm_tensors(self.expert_norm));
        for l in self.linears {
            out.extend(linear_tensors(l));
        }
        if let Some(g) = &self.gsr {
            for l in [g.proj, g.q, g.kv, g.o] {
                out.extend(linear_tensors(l));
            }
            out.extend(norm_tensors(g.ln_q));
            out.extend(norm_tensors(g.ln_kv));
            out.push(g.gate);
        }
        out
    }

    /// Each tensor as lerobot names it (`prefix`: the checkpoint's top prefix): fused
    /// projections split into their rows, nn.MultiheadAttention's in_proj stacked.
    fn entries(&self, c: &super::SmolVlaConfig, prefix: &str) -> Vec<Entry<'a>> {
        let t = &c.text;
        let (qd, kvd) = (t.heads * t.head_dim, t.kv_heads * t.head_dim);
        let n = |s: &str| format!("{prefix}{s}");
        fn whole(name: String, x: &Tensor) -> Entry<'_> {
            Entry {
                name,
                parts: vec![(x, 0..x.shape()[0])],
            }
        }
        fn linear<'a>(entries: &mut Vec<Entry<'a>>, name: String, l: &'a Linear) {
            entries.push(whole(format!("{name}.weight"), &l.w));
            if let Some(b) = &l.b {
                entries.push(whole(format!("{name}.bias"), b));
            }
        }
        fn bias(l: &Linear) -> &Tensor {
            l.b.as_ref().expect("in_proj has a bias")
        }
        let mut entries: Vec<Entry<'a>> = Vec::new();
        for (l, e) in self.expert.iter().enumerate() {
            let Some(e) = e else { continue };
            let idx = c.expert_index(l).expect("an expert layer");
            let base = format!("vlm_with_expert.lm_expert.layers.{idx}");
            let rows = |name: &str, x: &'a Tensor, r: std::ops::Range<usize>| Entry {
                name: n(&format!("{base}.{name}.weight")),
                parts: vec![(x, r)],
            };
            let attn = |s: &str| n(&format!("{base}.self_attn.{s}.weight"));
            match (&e.k, &e.v) {
                (Some(k), Some(v)) => {
                    entries.push(whole(attn("q_proj"), &e.q.w));
                    entries.push(whole(attn("k_proj"), &k.w));
                    entries.push(whole(attn("v_proj"), &v.w));
                }
                _ => {
                    entries.push(rows("self_attn.q_proj", &e.q.w, 0..qd));
                    entries.push(rows("self_attn.k_proj", &e.q.w, qd..qd + kvd));
                    entries.push(rows("self_attn.v_proj", &e.q.w, qd + kvd..qd + 2 * kvd));
                }
            }
            entries.push(whole(attn("o_proj"), &e.o.w));
            let crate::nn::Mlp::Gated { up, down, .. } = &e.mlp else {
                unreachable!("SmolLM2's MLP is gated")
            };
            let f = up.w.shape()[0] / 2;
            entries.push(rows("mlp.gate_proj", &up.w, 0..f));
            entries.push(rows("mlp.up_proj", &up.w, f..2 * f));
            entries.push(whole(n(&format!("{base}.mlp.down_proj.weight")), &down.w));
            for (name, norm) in [
                ("input_layernorm", &e.norm1),
                ("post_attention_layernorm", &e.norm2),
            ] {
                let w = norm.w.as_ref().expect("RMSNorm has a weight");
                entries.push(whole(n(&format!("{base}.{name}.weight")), w));
            }
        }
        let w = self.expert_norm.w.as_ref().expect("RMSNorm has a weight");
        entries.push(whole(n("vlm_with_expert.lm_expert.norm.weight"), w));
        for (base, l) in LINEAR_NAMES.iter().zip(self.linears) {
            linear(&mut entries, n(base), l);
        }
        if let Some(g) = &self.gsr {
            linear(&mut entries, n("gsr.proj"), g.proj);
            for (base, norm) in [("gsr.ln_q", g.ln_q), ("gsr.ln_kv", g.ln_kv)] {
                for (s, x) in [("weight", &norm.w), ("bias", &norm.b)] {
                    let x = x.as_ref().expect("LayerNorm is affine");
                    entries.push(whole(n(&format!("{base}.{s}")), x));
                }
            }
            // nn.MultiheadAttention's in_proj: the Q rows, then K and V
            let (qr, kvr) = (g.q.w.shape()[0], g.kv.w.shape()[0]);
            entries.push(Entry {
                name: n("gsr.attn.in_proj_weight"),
                parts: vec![(&g.q.w, 0..qr), (&g.kv.w, 0..kvr)],
            });
            entries.push(Entry {
                name: n("gsr.attn.in_proj_bias"),
                parts: vec![(bias(g.q), 0..qr), (bias(g.kv), 0..kvr)],
            });
            linear(&mut entries, n("gsr.attn.out_proj"), g.o);
            entries.push(whole(n("gsr.gate"), g.gate));
        }
        entries
    }
}

impl SmolVlaGrads {
    fn parts(&self) -> Parts<'_> {
        parts!(self, gate)
    }

    /// Every gradient tensor, in the order of [`SmolVla::trainable_tensors`].
    pub fn tensors(&self) -> Vec<&Tensor> {
        self.parts().tensors()
    }

    /// Records zeroing every gradient (before a step accumulates into them).
    pub fn record_zero(&self, rec: &mut Recorder) -> Result<()> {
        for t in self.tensors() {
            ops::fill(rec, t, 0.0)?;
        }
        Ok(())
    }
}
