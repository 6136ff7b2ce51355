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
    /// Query heads.
    pub heads: usize,
    /// Key/value heads: `heads` for multi-head attention, a divisor of it for grouped-query
    /// attention (query head h reads key/value head h / (heads / kv_heads); k and v rows hold
    /// `kv_heads · head_dim` values).
    pub kv_heads: usize,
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
    batch: u32,
    kv_group: u32,
    _pad: [u32; 3],
}

/// The widest head the kernel's workgroup query tile holds (`const MAX_HD`).
pub const MAX_HEAD_DIM: usize = 256;

impl<'a> Attention<'a> {
    /// Self-attention over a fused projection `qkv` (B, L, 3·H·hd) laid out `[Q | K | V]` per
    /// row (one GEMM against concatenated weights).
    #[allow(clippy::too_many_arguments)]
    pub fn fused_self(
        qkv: &'a Tensor,
        batch: usize,
        len: usize,
        heads: usize,
        head_dim: usize,
        scale: f32,
        bias: Option<&'a Tensor>,
        key_mask: Option<&'a Tensor>,
    ) -> Self {
        let inner = heads * head_dim;
        let q = View {
            tensor: qkv,
            offset: 0,
            row_stride: 3 * inner,
            batch_stride: len * 3 * inner,
        };
        Attention {
            batch,
            lq: len,
            lk: len,
            heads,
            kv_heads: heads,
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
        }
    }
}
/// Query rows per attention workgroup (`const QT`).
const QUERY_TILE: usize = 4;

// binding:                 q     k     v     bias  mask  o          stats      dO    grad
const FORWARD: &[crate::kernels::Slot] =
    &[Uniform, Read, Read, Read, Read, Read, ReadWrite, ReadWrite];
const DELTA: &[crate::kernels::Slot] = &[
    Uniform, Absent, Absent, Absent, Absent, Absent, ReadWrite, ReadWrite, Read,
];
const DQ_DK: &[crate::kernels::Slot] = &[
    Uniform, Read, Read, Read, Read, Read, Absent, ReadWrite, Read, ReadWrite,
];
const CONSTANTS: &[(&str, u32)] = &[
    ("QT", QUERY_TILE as u32),
    ("MAX_HD", MAX_HEAD_DIM as u32),
    ("WG", BACKWARD_WG as u32),
];
/// The backward's gradients: the forward's constants and the register block (`ROW_HD`).
const BACKWARD_CONSTANTS: &[(&str, u32)] = &[
    ("QT", QUERY_TILE as u32),
    ("MAX_HD", MAX_HEAD_DIM as u32),
    ("WG", BACKWARD_WG as u32),
    ("ROW_HD", ROW_HEAD_DIM as u32),
];
const OVERRIDES: &[&str] = &["HAS_BIAS", "HAS_MASK", "CAUSAL", "HAS_LSE"];
const ATTENTION: Kernel<AttentionParams> = Kernel::new(
    Family::Attention,
    "attention",
    FORWARD,
    CONSTANTS,
    OVERRIDES,
);
/// One invocation per (query, head), no barriers: the CPU adapters' forward.
const ATTENTION_ROWS: Kernel<AttentionParams> = Kernel::new(
    Family::Attention,
    "attention_rows",
    FORWARD,
    ROW_CONSTANTS,
    OVERRIDES,
);
const ROW_CONSTANTS: &[(&str, u32)] = &[("ROW_HD", ROW_HEAD_DIM as u32), ("ROW_WG", ROW_WG as u32)];
/// The widest head `attention_rows` holds in registers (`const ROW_HD`).
pub const ROW_HEAD_DIM: usize = 64;
const ROW_WG: usize = 64;
const ATTENTION_DELTA: Kernel<AttentionParams> = Kernel::new(
    Family::Attention,
    "attention_delta",
    DELTA,
    CONSTANTS,
    OVERRIDES,
);
const ATTENTION_DQ: Kernel<AttentionParams> = Kernel::new(
    Family::Attention,
    "attention_dq",
    DQ_DK,
    BACKWARD_CONSTANTS,
    OVERRIDES,
);
const ATTENTION_DK: Kernel<AttentionParams> = Kernel::new(
    Family::Attention,
    "attention_dk",
    DQ_DK,
    BACKWARD_CONSTANTS,
    OVERRIDES,
);
const ATTENTION_DV: Kernel<AttentionParams> = Kernel::new(
    Family::Attention,
    "attention_dv",
    DQ_DK,
    BACKWARD_CONSTANTS,
    OVERRIDES,
);
pub(crate) const KERNELS: &[&KernelDef] = &[
    &ATTENTION.def,
    &ATTENTION_ROWS.def,
    &ATTENTION_DELTA.def,
    &ATTENTION_DQ.def,
    &ATTENTION_DK.def,
    &ATTENTION_DV.def,
];

/// Invocations per workgroup (`const WG`); the backward kernels give each one (row, head).
const BACKWARD_WG: usize = 64;

/// Validates an attention over `out` and builds its parameters.
fn params(op: &'static str, s: &Attention<'_>, out: View<'_>) -> Result<AttentionParams> {
    if s.head_dim == 0 || s.head_dim > MAX_HEAD_DIM {
        return Err(shape_err(
            op,
            format!("head_dim {} outside 1..={MAX_HEAD_DIM}", s.head_dim),
        ));
    }
    if s.lq == 0 || s.lk == 0 || s.heads == 0 || s.batch == 0 {
        return Err(shape_err(
            op,
            format!(
                "empty attention (B {}, Lq {}, Lk {}, H {})",
                s.batch, s.lq, s.lk, s.heads
            ),
        ));
    }
    if s.kv_heads == 0 || s.heads % s.kv_heads != 0 {
        return Err(shape_err(
            op,
            format!(
                "{} key/value heads do not divide {} query heads",
                s.kv_heads, s.heads
            ),
        ));
    }
    let width = s.heads * s.head_dim;
    let kv_width = s.kv_heads * s.head_dim;
    for (name, v, rows, w) in [
        ("q", &s.q, s.lq, width),
        ("k", &s.k, s.lk, kv_width),
        ("v", &s.v, s.lk, kv_width),
        ("out", &out, s.lq, width),
    ] {
        need_f32(op, name, v.tensor)?;
        v.check(op, name, s.batch, rows, w)?;
    }
    let mut bias_bs = 0;
    if let Some(bias) = s.bias {
        need_f32(op, "bias", bias)?;
        let per = s.heads * s.lq * s.lk;
        bias_bs = match bias.len() {
            n if n == per => 0,
            n if n == per * s.batch => per,
            _ => {
                return Err(shape_err(
                    op,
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
                op,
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
    Ok(AttentionParams {
        lq: s.lq as u32,
        lk: s.lk as u32,
        heads: s.heads as u32,
        hd: s.head_dim as u32,
        q_offset: u32_of(op, "q offset", s.q.offset)?,
        q_rs: u32_of(op, "q row stride", s.q.row_stride)?,
        q_bs: u32_of(op, "q batch stride", s.q.batch_stride)?,
        scale: s.scale,
        k_offset: u32_of(op, "k offset", s.k.offset)?,
        k_rs: u32_of(op, "k row stride", s.k.row_stride)?,
        k_bs: u32_of(op, "k batch stride", s.k.batch_stride)?,
        causal_offset: s.lk as i32 - s.lq as i32,
        v_offset: u32_of(op, "v offset", s.v.offset)?,
        v_rs: u32_of(op, "v row stride", s.v.row_stride)?,
        v_bs: u32_of(op, "v batch stride", s.v.batch_stride)?,
        bias_bs: bias_bs as u32,
        o_offset: u32_of(op, "out offset", out.offset)?,
        o_rs: u32_of(op, "out row stride", out.row_stride)?,
        o_bs: u32_of(op, "out batch stride", out.batch_stride)?,
        batch: u32_of(op, "batch", s.batch)?,
        kv_group: (s.heads / s.kv_heads) as u32,
        _pad: [0; 3],
    })
}

fn flags(s: &Attention<'_>) -> [(&'static str, f64); 3] {
    [
        ("HAS_BIAS", flag(s.bias.is_some())),
        ("HAS_MASK", flag(s.key_mask.is_some())),
        ("CAUSAL", flag(s.causal)),
    ]
}

fn check_stats(op: &'static str, s: &Attention<'_>, stats: &Tensor) -> Result<()> {
    need_f32(op, "stats", stats)?;
    if stats.len() != s.batch * s.heads * s.lq * 2 {
        return Err(shape_err(
            op,
            format!(
                "stats {:?} is not ({}, {}, {}, 2)",
                stats.shape(),
                s.batch,
                s.heads,
                s.lq
            ),
        ));
    }
    Ok(())
}

pub fn attention_into(rec: &mut Recorder, s: &Attention<'_>, out: View<'_>) -> Result<()> {
    record_forward(rec, s, out, None)
}

/// The forward, also writing each query row's softmax statistics (log-sum-exp) into `stats`
/// (B, H, Lq, 2) for [`attention_backward`].
pub fn attention_with_stats_into(
    rec: &mut Recorder,
    s: &Attention<'_>,
    out: View<'_>,
    stats: &Tensor,
) -> Result<()> {
    check_stats("attention", s, stats)?;
    record_forward(rec, s, out, Some(stats))
}

fn record_forward(
    rec: &mut Recorder,
    s: &Attention<'_>,
    out: View<'_>,
    stats: Option<&Tensor>,
) -> Result<()> {
    const OP: &str = "attention";
    let p = params(OP, s, out)?;
    let mut overrides = flags(s).to_vec();
    if stats.is_some() {
        overrides.push(("HAS_LSE", 1.0));
    }
    let rows = rec.context().row_attention() && s.head_dim <= ROW_HEAD_DIM;
    let (kernel, grid) = if rows {
        let n = (s.lq * s.heads).div_ceil(ROW_WG);
        // 2-D over (x, y) past 65535 workgroups (linear_workgroup)
        let x = n.min(32768);
        (
            &ATTENTION_ROWS,
            [x as u32, n.div_ceil(x) as u32, s.batch as u32],
        )
    } else {
        (
            &ATTENTION,
            [
                u32_of(OP, "lq", s.lq.div_ceil(QUERY_TILE))?,
                s.heads as u32,
                s.batch as u32,
            ],
        )
    };
    rec.dispatch(
        kernel,
        &overrides,
        &p,
        &[
            Arg::T(s.q.tensor),
            Arg::T(s.k.tensor),
            Arg::T(s.v.tensor),
            opt(s.bias),
            opt(s.key_mask),
            Arg::T(out.tensor),
            opt(stats),
        ],
        grid,
    )
}

/// Where the backward writes the gradients of q, k and v: each at the addressing of the view
/// it belongs to (offset and strides of `s.q`, `s.k`, `s.v`), so one fused dQKV tensor can take
/// all three. Keys and values shared by the batch (batch stride 0) get their sum over it.
#[derive(Clone, Copy, Debug)]
pub struct AttentionGrads<'a> {
    pub dq: Option<&'a Tensor>,
    pub dk: Option<&'a Tensor>,
    pub dv: Option<&'a Tensor>,
}

/// The backward of an attention recorded with [`attention_with_stats_into`]: `out` its output
/// and `stats` its statistics; `dout` the output's gradient, laid out as `out`.
pub fn attention_backward(
    rec: &mut Recorder,
    s: &Attention<'_>,
    out: View<'_>,
    stats: &Tensor,
    dout: &Tensor,
    grads: AttentionGrads<'_>,
) -> Result<()> {
    const OP: &str = "attention_backward";
    let p = params(OP, s, out)?;
    check_stats(OP, s, stats)?;
    need_f32(OP, "dout", dout)?;
    let width = s.heads * s.head_dim;
    View {
        tensor: dout,
        ..out
    }
    .check(OP, "dout", s.batch, s.lq, width)?;
    let shared = s.k.batch_stride == 0 && s.v.batch_stride == 0 && s.batch > 1;
    if !shared && (s.k.batch_stride == 0) != (s.v.batch_stride == 0) && s.batch > 1 {
        return Err(shape_err(
            OP,
            "keys and values must both be shared or both per sequence",
        ));
    }
    let overrides = flags(s);
    let launch = |rows: usize, heads: usize, batches: usize| -> [u32; 3] {
        let g = super::grid((rows * heads).div_ceil(BACKWARD_WG));
        [g[0], g[1], batches as u32]
    };
    rec.dispatch(
        &ATTENTION_DELTA,
        &overrides,
        &p,
        &[
            Arg::Unused,
            Arg::Unused,
            Arg::Unused,
            Arg::Unused,
            Arg::Unused,
            Arg::T(out.tensor),
            Arg::T(stats),
            Arg::T(dout),
        ],
        launch(s.lq, s.heads, s.batch),
    )?;
    let inputs = [
        Arg::T(s.q.tensor),
        Arg::T(s.k.tensor),
        Arg::T(s.v.tensor),
        opt(s.bias),
        opt(s.key_mask),
    ];
    let key_batches = if shared { 1 } else { s.batch };
    // dq per (query row, query head); dk and dv per (key row, key/value head)
    let kv_width = s.kv_heads * s.head_dim;
    for (kernel, view, grad, rows, heads, w, batches) in [
        (&ATTENTION_DQ, &s.q, grads.dq, s.lq, s.heads, width, s.batch),
        (
            &ATTENTION_DK,
            &s.k,
            grads.dk,
            s.lk,
            s.kv_heads,
            kv_width,
            key_batches,
        ),
        (
            &ATTENTION_DV,
            &s.v,
            grads.dv,
            s.lk,
            s.kv_heads,
            kv_width,
            key_batches,
        ),
    ] {
        let Some(g) = grad else { continue };
        need_f32(OP, "gradient", g)?;
        View { tensor: g, ..*view }.check(OP, "gradient", batches, rows, w)?;
        let mut args = inputs.to_vec();
        args.extend([Arg::Unused, Arg::T(stats), Arg::T(dout), Arg::T(g)]);
        rec.dispatch(kernel, &overrides, &p, &args, launch(rows, heads, batches))?;
    }
    Ok(())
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
        attention_grouped(
            q, k, v, batch, lq, lk, heads, heads, hd, scale, bias, mask, causal,
        )
    }

    /// [`attention`] with `kv_heads` key/value heads (k and v (B, Lk, kv_heads·hd)): query
    /// head h reads key/value head h / (heads / kv_heads).
    #[allow(clippy::too_many_arguments)]
    pub fn attention_grouped(
        q: &[f32],
        k: &[f32],
        v: &[f32],
        batch: usize,
        lq: usize,
        lk: usize,
        heads: usize,
        kv_heads: usize,
        hd: usize,
        scale: f32,
        bias: Option<&[f32]>,
        mask: Option<&[u32]>,
        causal: bool,
    ) -> Vec<f32> {
        let w = heads * hd;
        let kw = kv_heads * hd;
        let group = heads / kv_heads;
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
                                * k[(b * lk + j) * kw + (h / group) * hd + d] as f64;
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
                            acc += p[j] * v[(b * lk + j) * kw + (h / group) * hd + d] as f64;
                        }
                        out[(b * lq + i) * w + h * hd + d] =
                            if l > 0.0 { (acc / l) as f32 } else { 0.0 };
                    }
                }
            }
        }
        out
    }

    /// Twin of `attention_backward` on contiguous (B, L, H·hd) q/k/v/dout: (dq, dk, dv).
    #[allow(clippy::too_many_arguments)]
    pub fn attention_backward(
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
        dout: &[f32],
    ) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        attention_backward_grouped(
            q, k, v, batch, lq, lk, heads, heads, hd, scale, bias, mask, causal, dout,
        )
    }

    /// [`attention_backward`] with `kv_heads` key/value heads: dk and dv (B, Lk, kv_heads·hd)
    /// sum over the query heads that read each key/value head.
    #[allow(clippy::too_many_arguments)]
    pub fn attention_backward_grouped(
        q: &[f32],
        k: &[f32],
        v: &[f32],
        batch: usize,
        lq: usize,
        lk: usize,
        heads: usize,
        kv_heads: usize,
        hd: usize,
        scale: f32,
        bias: Option<&[f32]>,
        mask: Option<&[u32]>,
        causal: bool,
        dout: &[f32],
    ) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let w = heads * hd;
        let kw = kv_heads * hd;
        let group = heads / kv_heads;
        let per = heads * lq * lk;
        let (mut dq, mut dk, mut dv) = (
            vec![0f64; batch * lq * w],
            vec![0f64; batch * lk * kw],
            vec![0f64; batch * lk * kw],
        );
        // q and dout rows hold every query head; k and v rows the key/value heads
        let at = |t: &[f32], b: usize, l: usize, r: usize, h: usize, d: usize| {
            t[(b * l + r) * w + h * hd + d] as f64
        };
        let kat = |t: &[f32], b: usize, l: usize, r: usize, h: usize, d: usize| {
            t[(b * l + r) * kw + (h / group) * hd + d] as f64
        };
        for b in 0..batch {
            for h in 0..heads {
                for i in 0..lq {
                    let visible = |j: usize| {
                        !(mask.is_some_and(|m| m[b * lk + j] == 0)
                            || causal && (j as i64) > i as i64 + lk as i64 - lq as i64)
                    };
                    let s: Vec<f64> = (0..lk)
                        .map(|j| {
                            if !visible(j) {
                                return f64::NEG_INFINITY;
                            }
                            let dot: f64 = (0..hd)
                                .map(|d| at(q, b, lq, i, h, d) * kat(k, b, lk, j, h, d))
                                .sum();
                            let bs = bias.map_or(0.0, |bb| {
                                let off = if bb.len() == per { 0 } else { b * per };
                                bb[off + (h * lq + i) * lk + j] as f64
                            });
                            scale as f64 * dot + bs
                        })
                        .collect();
                    let mx = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let e: Vec<f64> = s
                        .iter()
                        .map(|&x| {
                            if x == f64::NEG_INFINITY {
                                0.0
                            } else {
                                (x - mx).exp()
                            }
                        })
                        .collect();
                    let z: f64 = e.iter().sum();
                    if z == 0.0 {
                        continue;
                    }
                    let p: Vec<f64> = e.iter().map(|x| x / z).collect();
                    let dp: Vec<f64> = (0..lk)
                        .map(|j| {
                            (0..hd)
                                .map(|d| at(dout, b, lq, i, h, d) * kat(v, b, lk, j, h, d))
                                .sum()
                        })
                        .collect();
                    let delta: f64 = (0..lk).map(|j| p[j] * dp[j]).sum();
                    for j in 0..lk {
                        let ds = p[j] * (dp[j] - delta) * scale as f64;
                        for d in 0..hd {
                            let kv = (b * lk + j) * kw + (h / group) * hd + d;
                            dq[(b * lq + i) * w + h * hd + d] += ds * kat(k, b, lk, j, h, d);
                            dk[kv] += ds * at(q, b, lq, i, h, d);
                            dv[kv] += p[j] * at(dout, b, lq, i, h, d);
                        }
                    }
                }
            }
        }
        (dq, dk, dv)
    }
}
