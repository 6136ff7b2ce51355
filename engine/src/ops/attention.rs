//! Multi-head scaled dot-product attention (shaders/attention.wgsl): self and cross, an
//! additive bias (T5's position bias), a key mask and a causal flag, over strided views so q/k/v
//! may be column slices of a fused projection.

use bytemuck::{Pod, Zeroable};

use super::{flag, need_f32, opt, u32_of, View};
use crate::error::{shape_err, Result};
use crate::kernels::{Family, Kernel, KernelDef, Slot::*};
use crate::recorder::{Arg, Recorder};
use crate::tensor::{DType, Tensor};

/// Multi-head attention over token rows; q/k/v/out rows hold `heads · head_dim` values at the
/// view's offset, so they may be column slices of a fused QKV projection.
#[derive(Clone, Copy, Debug)]
pub struct Attention<'a> {
    pub batch: usize,
    pub lq: usize,
    pub lk: usize,
    pub heads: usize,
    pub head_dim: usize,
    pub q: View<'a>,
    pub k: View<'a>,
    pub v: View<'a>,
    pub scale: f32,
    /// Additive bias (B or 1, H, Lq, Lk) f32 (T5 position bias).
    pub bias: Option<&'a Tensor>,
    /// (B, Lk) u32, 1 = attend.
    pub key_mask: Option<&'a Tensor>,
    pub causal: bool,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct AttentionParams {
    lq: u32,
    lk: u32,
    heads: u32,
    hd: u32,
    q_offset: u32,
    q_rs: u32,
    q_bs: u32,
    scale: f32,
    k_offset: u32,
    k_rs: u32,
    k_bs: u32,
    causal_offset: i32,
    v_offset: u32,
    v_rs: u32,
    v_bs: u32,
    bias_bs: u32,
    o_offset: u32,
    o_rs: u32,
    o_bs: u32,
    _p0: u32,
}

/// The widest head the kernel's workgroup query tile holds (`const MAX_HD`).
pub const MAX_HEAD_DIM: usize = 256;
/// Query rows per attention workgroup (`const QT`).
const QUERY_TILE: usize = 4;

const ATTENTION: Kernel<AttentionParams> = Kernel::new(
    Family::Attention,
    "attention",
    &[Uniform, Read, Read, Read, Read, Read, ReadWrite],
    &[("QT", QUERY_TILE as u32), ("MAX_HD", MAX_HEAD_DIM as u32)],
    &["HAS_BIAS", "HAS_MASK", "CAUSAL"],
);
pub(crate) const KERNELS: &[&KernelDef] = &[&ATTENTION.def];

pub fn attention_into(rec: &mut Recorder, s: &Attention<'_>, out: View<'_>) -> Result<()> {
    const OP: &str = "attention";
    if s.head_dim == 0 || s.head_dim > MAX_HEAD_DIM {
        return Err(shape_err(
            OP,
            format!("head_dim {} outside 1..={MAX_HEAD_DIM}", s.head_dim),
        ));
    }
    if s.lq == 0 || s.lk == 0 || s.heads == 0 || s.batch == 0 {
        return Err(shape_err(
            OP,
            format!(
                "empty attention (B {}, Lq {}, Lk {}, H {})",
                s.batch, s.lq, s.lk, s.heads
            ),
        ));
    }
    let width = s.heads * s.head_dim;
    for (name, v, rows) in [
        ("q", &s.q, s.lq),
        ("k", &s.k, s.lk),
        ("v", &s.v, s.lk),
        ("out", &out, s.lq),
    ] {
        need_f32(OP, name, v.tensor)?;
        v.check(OP, name, s.batch, rows, width)?;
    }
    let mut bias_bs = 0;
    if let Some(bias) = s.bias {
        need_f32(OP, "bias", bias)?;
        let per = s.heads * s.lq * s.lk;
        bias_bs = match bias.len() {
            n if n == per => 0,
            n if n == per * s.batch => per,
            _ => {
                return Err(shape_err(
                    OP,
                    format!(
                        "bias {:?} is neither (1 or {}, {}, {}, {})",
                        bias.shape(),
                        s.batch,
                        s.heads,
                        s.lq,
                        s.lk
                    ),
                ))
            }
        };
    }
    if let Some(m) = s.key_mask {
        if m.dtype() != DType::U32 || m.len() != s.batch * s.lk {
            return Err(shape_err(
                OP,
                format!(
                    "key mask must be ({}, {}) u32, got {:?} {:?}",
                    s.batch,
                    s.lk,
                    m.shape(),
                    m.dtype()
                ),
            ));
        }
    }
    let p = AttentionParams {
        lq: s.lq as u32,
        lk: s.lk as u32,
        heads: s.heads as u32,
        hd: s.head_dim as u32,
        q_offset: u32_of(OP, "q offset", s.q.offset)?,
        q_rs: u32_of(OP, "q row stride", s.q.row_stride)?,
        q_bs: u32_of(OP, "q batch stride", s.q.batch_stride)?,
        scale: s.scale,
        k_offset: u32_of(OP, "k offset", s.k.offset)?,
        k_rs: u32_of(OP, "k row stride", s.k.row_stride)?,
        k_bs: u32_of(OP, "k batch stride", s.k.batch_stride)?,
        causal_offset: s.lk as i32 - s.lq as i32,
        v_offset: u32_of(OP, "v offset", s.v.offset)?,
        v_rs: u32_of(OP, "v row stride", s.v.row_stride)?,
        v_bs: u32_of(OP, "v batch stride", s.v.batch_stride)?,
        bias_bs: bias_bs as u32,
        o_offset: u32_of(OP, "out offset", out.offset)?,
        o_rs: u32_of(OP, "out row stride", out.row_stride)?,
        o_bs: u32_of(OP, "out batch stride", out.batch_stride)?,
        _p0: 0,
    };
    let overrides = [
        ("HAS_BIAS", flag(s.bias.is_some())),
        ("HAS_MASK", flag(s.key_mask.is_some())),
        ("CAUSAL", flag(s.causal)),
    ];
    rec.dispatch(
        &ATTENTION,
        &overrides,
        &p,
        &[
            Arg::T(s.q.tensor),
            Arg::T(s.k.tensor),
            Arg::T(s.v.tensor),
            opt(s.bias),
            opt(s.key_mask),
            Arg::T(out.tensor),
        ],
        [
            u32_of(OP, "lq", s.lq.div_ceil(QUERY_TILE))?,
            s.heads as u32,
            s.batch as u32,
        ],
    )
}

/// Self-attention over a fused projection `qkv` (B, L, 3·H·hd) laid out [Q | K | V] per row
/// (one GEMM against concatenated weights): returns (B, L, H·hd).
#[allow(clippy::too_many_arguments)]
pub fn fused_self_attention(
    rec: &mut Recorder,
    qkv: &Tensor,
    batch: usize,
    l: usize,
    heads: usize,
    head_dim: usize,
    scale: f32,
    bias: Option<&Tensor>,
    key_mask: Option<&Tensor>,
) -> Result<Tensor> {
    let inner = heads * head_dim;
    let q = View {
        tensor: qkv,
        offset: 0,
        row_stride: 3 * inner,
        batch_stride: l * 3 * inner,
    };
    let spec = Attention {
        batch,
        lq: l,
        lk: l,
        heads,
        head_dim,
        q,
        k: View { offset: inner, ..q },
        v: View {
            offset: 2 * inner,
            ..q
        },
        scale,
        bias,
        key_mask,
        causal: false,
    };
    attention(rec, &spec)
}

/// Attention with a freshly allocated output (B, Lq, H·hd).
pub fn attention(rec: &mut Recorder, s: &Attention<'_>) -> Result<Tensor> {
    let out = rec
        .context()
        .empty(&[s.batch, s.lq, s.heads * s.head_dim], DType::F32)?;
    attention_into(rec, s, View::contiguous(&out))?;
    Ok(out)
}

/// CPU twin in f64.
pub mod cpu {
    /// Twin of `ops::attention` on contiguous (B, L, H·hd) q/k/v; bias (B or 1, H, Lq, Lk);
    /// mask (B, Lk), 1 = attend; causal: j ≤ i + (Lk − Lq).
    #[allow(clippy::too_many_arguments)]
    pub fn attention(
        q: &[f32],
        k: &[f32],
        v: &[f32],
        batch: usize,
        lq: usize,
        lk: usize,
        heads: usize,
        hd: usize,
        scale: f32,
        bias: Option<&[f32]>,
        mask: Option<&[u32]>,
        causal: bool,
    ) -> Vec<f32> {
        let w = heads * hd;
        let mut out = vec![0f32; batch * lq * w];
        let per = heads * lq * lk;
        for b in 0..batch {
            for h in 0..heads {
                for i in 0..lq {
                    let mut s = vec![f64::NEG_INFINITY; lk];
                    for (j, sj) in s.iter_mut().enumerate() {
                        if mask.is_some_and(|m| m[b * lk + j] == 0) {
                            continue;
                        }
                        if causal && (j as i64) > i as i64 + lk as i64 - lq as i64 {
                            continue;
                        }
                        let mut dot = 0f64;
                        for d in 0..hd {
                            dot += q[(b * lq + i) * w + h * hd + d] as f64
                                * k[(b * lk + j) * w + h * hd + d] as f64;
                        }
                        let mut val = scale as f64 * dot;
                        if let Some(bb) = bias {
                            let bs = if bb.len() == per { 0 } else { per };
                            val += bb[b * bs + (h * lq + i) * lk + j] as f64;
                        }
                        *sj = val;
                    }
                    let mx = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let p: Vec<f64> = s
                        .iter()
                        .map(|&x| {
                            if x == f64::NEG_INFINITY {
                                0.0
                            } else {
                                (x - mx).exp()
                            }
                        })
                        .collect();
                    let l: f64 = p.iter().sum();
                    for d in 0..hd {
                        let mut acc = 0f64;
                        for j in 0..lk {
                            acc += p[j] * v[(b * lk + j) * w + h * hd + d] as f64;
                        }
                        out[(b * lq + i) * w + h * hd + d] =
                            if l > 0.0 { (acc / l) as f32 } else { 0.0 };
                    }
                }
            }
        }
        out
    }
}
