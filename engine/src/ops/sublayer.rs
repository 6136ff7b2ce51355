//! A pre-norm transformer's attention sub-layer in one dispatch (shaders/sublayer.wgsl): the
//! norm, the query projection, multi-head attention, the output projection and the gated
//! residual, `y = x + g ⊙ o(attn(q(norm(x)), K, V))`, or from a given query view (a fused QKV
//! projection) the last three. It saves two dispatches per sub-layer, for GPUs where a small
//! model's control step is launch latency (docs/kernels.md, "Fused sub-layers"); on CPU adapters
//! the separate ops are faster and stay the default ([`crate::Context::fused_sublayers`]).

use bytemuck::{Pod, Zeroable};

use super::{flag, need_f32, need_float, opt, u32_of, Gate, Prologue, View};
use crate::error::{shape_err, Result};
use crate::kernels::{Family, Kernel, KernelDef, Slot::*};
use crate::recorder::{Arg, Recorder};
use crate::tensor::{DType, Tensor};

/// Where the sub-layer's queries come from.
#[derive(Clone, Copy, Debug)]
pub enum Queries<'a> {
    /// `norm(x)·Wqᵀ + bq`: `norm` as a GEMM prologue would apply it (adaLN with one modulation
    /// row per sequence, `group` = lq, or an affine LayerNorm's [γ | β]); `w` (inner, d).
    Projected {
        norm: Prologue<'a>,
        w: &'a Tensor,
        b: &'a Tensor,
    },
    /// Already projected: (B, lq, inner) at the view (e.g. the Q columns of a fused QKV).
    Given(View<'a>),
}

/// One attention sub-layer over the residual stream `x` (B·lq rows of d; any shape with d last).
#[derive(Clone, Copy, Debug)]
pub struct AttentionSublayer<'a> {
    pub batch: usize,
    pub lq: usize,
    pub lk: usize,
    pub heads: usize,
    pub head_dim: usize,
    pub scale: f32,
    pub x: &'a Tensor,
    pub queries: Queries<'a>,
    /// (B or shared, lk, ·) views of keys and values, inside one tensor (which, for
    /// [`Queries::Given`], also holds the queries).
    pub k: View<'a>,
    pub v: View<'a>,
    /// (B, lk) u32, 1 = attend.
    pub key_mask: Option<&'a Tensor>,
    /// The output projection `wo` (d, inner) and its bias (d).
    pub wo: &'a Tensor,
    pub bo: &'a Tensor,
    /// One gate row per sequence (`group` = lq), in the prologue's modulation tensor when both
    /// are there.
    pub gate: Option<Gate<'a>>,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct SublayerParams {
    lq: u32,
    lk: u32,
    heads: u32,
    hd: u32,
    d: u32,
    rows: u32,
    scale: f32,
    eps: f32,
    k_offset: u32,
    k_rs: u32,
    k_bs: u32,
    v_offset: u32,
    v_rs: u32,
    v_bs: u32,
    q_offset: u32,
    q_rs: u32,
    q_bs: u32,
    n_shift: u32,
    n_scale: u32,
    n_rs: u32,
    g_offset: u32,
    g_rs: u32,
    _pad: [u32; 2],
}

/// Invocations per workgroup (`const WG`): rows·heads of them own a (row, head) pair.
const WG: usize = 64;
/// The widest head (`const MAX_HD`: the query and accumulator registers).
pub const SUBLAYER_HEAD_DIM: usize = 64;
/// Floats of workgroup memory for the rows (`const XS`): rows·max(d, inner) at most.
const XS: usize = 3968;
/// Workgroup memory the kernel declares: xs plus 64 row statistics (vec2).
const WORKGROUP_BYTES: u32 = (XS * 4 + WG * 8) as u32;
/// Storage buffers it binds.
const STORAGE_BINDINGS: u32 = 9;

// binding:                               x     modu  wq    bq    kv    mask  wo    bo    y
const BINDINGS: &[crate::kernels::Slot] = &[
    Uniform, Read, Read, Read, Read, Read, Read, Read, Read, ReadWrite,
];
const OVERRIDES: &[&str] = &[
    "W_DTYPE", "B_DTYPE", "QPROJ", "NORM", "HAS_GATE", "HAS_MASK",
];
const SUBLAYER: Kernel<SublayerParams> = Kernel::new(
    Family::Sublayer,
    "attention_sublayer",
    BINDINGS,
    &[
        ("WG", WG as u32),
        ("MAX_HD", SUBLAYER_HEAD_DIM as u32),
        ("XS", XS as u32),
    ],
    OVERRIDES,
);
const SUBLAYER_VEC4: Kernel<SublayerParams> = Kernel::new(
    Family::Sublayer,
    "attention_sublayer_vec4",
    BINDINGS,
    &[
        ("WG", WG as u32),
        ("MAX_HD", SUBLAYER_HEAD_DIM as u32),
        ("XS4", (XS / 4) as u32),
    ],
    OVERRIDES,
);
pub(crate) const KERNELS: &[&KernelDef] = &[&SUBLAYER.def, &SUBLAYER_VEC4.def];

impl AttentionSublayer<'_> {
    fn d(&self) -> usize {
        self.x.cols()
    }

    /// Query rows per workgroup: one invocation per (row, head), the rows in workgroup memory.
    fn rows(&self) -> usize {
        let widest = self.d().max(self.heads * self.head_dim);
        (WG / self.heads.max(1))
            .min(XS / widest.max(1))
            .min(self.lq)
    }

    /// Whether the vec4 kernel reads this sub-layer: widths in whole vec4 words (4 f32 or 8
    /// halves of weights), heads of whole quads, every key/value/query offset and stride a
    /// multiple of 4.
    pub fn vec4_fits(&self) -> bool {
        let epw = self.wo.dtype().per_vec4_word();
        let quads =
            |v: &View<'_>| v.offset % 4 == 0 && v.row_stride % 4 == 0 && v.batch_stride % 4 == 0;
        let queries = match &self.queries {
            Queries::Given(q) => quads(q),
            Queries::Projected { .. } => true,
        };
        self.d() % epw == 0
            && (self.heads * self.head_dim) % epw == 0
            && self.head_dim % 4 == 0
            && quads(&self.k)
            && quads(&self.v)
            && queries
    }

    fn norm(&self) -> Option<&Prologue<'_>> {
        match &self.queries {
            Queries::Projected { norm, .. } => Some(norm),
            Queries::Given(_) => None,
        }
    }
}

/// Whether the context runs `s` as one dispatch: fused sub-layers on, the device's limits
/// (9 storage buffers, 16 KiB of workgroup memory), heads up to 64 wide and at most 64 of
/// them, the rows of a sequence fitting workgroup memory, gate and modulation in one tensor,
/// adaLN rows one per sequence. Otherwise the caller records the separate ops.
pub fn sublayer_fuses(rec: &Recorder, s: &AttentionSublayer<'_>) -> bool {
    let ctx = rec.context();
    let l = ctx.limits();
    let one_modulation = match (s.norm(), &s.gate) {
        (Some(n), Some(g)) => n.rows.tensor.same_buffer(g.tensor),
        _ => true,
    };
    let norm_ok = s.norm().is_none_or(|n| n.affine || n.group == s.lq);
    ctx.fused_sublayers()
        && l.max_storage_buffers_per_shader_stage >= STORAGE_BINDINGS
        && l.max_compute_workgroup_storage_size >= WORKGROUP_BYTES
        && s.head_dim <= SUBLAYER_HEAD_DIM
        && s.heads > 0
        && s.batch > 0
        && s.heads <= WG
        && s.lq > 0
        && s.rows() > 0
        && one_modulation
        && norm_ok
        && s.gate.is_none_or(|g| g.group == s.lq)
}

/// Records the sub-layer as one dispatch into a fresh tensor of `x`'s shape (as the output
/// GEMM with a residual gives); errors when [`sublayer_fuses`] is false.
pub fn attention_sublayer(rec: &mut Recorder, s: &AttentionSublayer<'_>) -> Result<Tensor> {
    let y = rec.context().empty(s.x.shape(), DType::F32)?;
    attention_sublayer_into(rec, s, &y)?;
    Ok(y)
}

/// [`attention_sublayer`] into `y` (B·lq, d) f32, which must not alias `x`.
pub fn attention_sublayer_into(
    rec: &mut Recorder,
    s: &AttentionSublayer<'_>,
    y: &Tensor,
) -> Result<()> {
    const OP: &str = "attention_sublayer";
    if !sublayer_fuses(rec, s) {
        return Err(shape_err(
            OP,
            "this sub-layer does not fit the fused kernel on this context (sublayer_fuses)",
        ));
    }
    let (b, lq, lk, d) = (s.batch, s.lq, s.lk, s.d());
    let inner = s.heads * s.head_dim;
    need_f32(OP, "x", s.x)?;
    if s.x.len() != b * lq * d {
        return Err(shape_err(
            OP,
            format!("x {:?} is not ({b}·{lq}, {d})", s.x.shape()),
        ));
    }
    let kv = s.k.tensor;
    if !kv.same_buffer(s.v.tensor) {
        return Err(shape_err(OP, "keys and values must share one tensor"));
    }
    need_f32(OP, "keys/values", kv)?;
    s.k.check(OP, "k", b, lk, inner)?;
    s.v.check(OP, "v", b, lk, inner)?;
    let w_dtype = s.wo.dtype();
    need_float(OP, "wo", s.wo)?;
    need_float(OP, "bo", s.bo)?;
    if s.wo.shape() != [d, inner] || s.bo.len() != d {
        return Err(shape_err(
            OP,
            format!(
                "output projection {:?} + bias {:?}, expected ({d}, {inner}) + ({d})",
                s.wo.shape(),
                s.bo.shape()
            ),
        ));
    }
    let b_dtype = s.bo.dtype();
    let mut q_view = View {
        tensor: kv,
        offset: 0,
        row_stride: 0,
        batch_stride: 0,
    };
    let mut norm = None;
    let mut wq_bq = (Arg::Unused, Arg::Unused);
    match &s.queries {
        Queries::Projected { norm: n, w, b: bq } => {
            if w.shape() != [inner, d] || bq.len() != inner {
                return Err(shape_err(
                    OP,
                    format!(
                        "query projection {:?} + bias {:?}, expected ({inner}, {d}) + ({inner})",
                        w.shape(),
                        bq.shape()
                    ),
                ));
            }
            if w.dtype() != w_dtype || bq.dtype() != b_dtype {
                return Err(shape_err(
                    OP,
                    "the query and output projections must share weight and bias dtypes",
                ));
            }
            need_f32(OP, "modulation", n.rows.tensor)?;
            let rows = if n.affine { 1 } else { b };
            let last =
                n.rows.offset + (rows - 1) * n.rows.row_stride + n.shift_col.max(n.scale_col) + d
                    - 1;
            if last >= n.rows.tensor.len() {
                return Err(shape_err(
                    OP,
                    format!(
                        "modulation {:?} does not hold {rows} rows of shift/scale at columns {}/{} (+{d})",
                        n.rows.tensor.shape(),
                        n.shift_col,
                        n.scale_col
                    ),
                ));
            }
            norm = Some(*n);
            wq_bq = (Arg::T(w), Arg::T(bq));
        }
        Queries::Given(q) => {
            if !q.tensor.same_buffer(kv) {
                return Err(shape_err(
                    OP,
                    "given queries must sit in the keys' tensor (a fused QKV projection)",
                ));
            }
            q.check(OP, "q", b, lq, inner)?;
            q_view = *q;
        }
    }
    if let Some(g) = &s.gate {
        need_f32(OP, "gate", g.tensor)?;
        let last = g.offset + (b - 1) * g.row_stride + d - 1;
        if last >= g.tensor.len() {
            return Err(shape_err(
                OP,
                format!(
                    "gate rows (offset {}, stride {}) reach element {last} of {:?}",
                    g.offset,
                    g.row_stride,
                    g.tensor.shape()
                ),
            ));
        }
    }
    if let Some(m) = s.key_mask {
        if m.dtype() != DType::U32 || m.len() != b * lk {
            return Err(shape_err(
                OP,
                format!(
                    "key mask must be ({b}, {lk}) u32, got {:?} {:?}",
                    m.shape(),
                    m.dtype()
                ),
            ));
        }
    }
    let rows = s.rows();
    let modu = norm.map(|n| n.rows.tensor).or(s.gate.map(|g| g.tensor));
    let p = SublayerParams {
        lq: u32_of(OP, "lq", lq)?,
        lk: u32_of(OP, "lk", lk)?,
        heads: s.heads as u32,
        hd: s.head_dim as u32,
        d: u32_of(OP, "d", d)?,
        rows: rows as u32,
        scale: s.scale,
        eps: norm.map_or(0.0, |n| n.eps),
        k_offset: u32_of(OP, "k offset", s.k.offset)?,
        k_rs: u32_of(OP, "k row stride", s.k.row_stride)?,
        k_bs: u32_of(OP, "k batch stride", s.k.batch_stride)?,
        v_offset: u32_of(OP, "v offset", s.v.offset)?,
        v_rs: u32_of(OP, "v row stride", s.v.row_stride)?,
        v_bs: u32_of(OP, "v batch stride", s.v.batch_stride)?,
        q_offset: u32_of(OP, "q offset", q_view.offset)?,
        q_rs: u32_of(OP, "q row stride", q_view.row_stride)?,
        q_bs: u32_of(OP, "q batch stride", q_view.batch_stride)?,
        n_shift: u32_of(
            OP,
            "shift offset",
            norm.map_or(0, |n| n.rows.offset + n.shift_col),
        )?,
        n_scale: u32_of(
            OP,
            "scale offset",
            norm.map_or(0, |n| n.rows.offset + n.scale_col),
        )?,
        n_rs: u32_of(
            OP,
            "modulation row stride",
            norm.map_or(0, |n| if n.affine { 0 } else { n.rows.row_stride }),
        )?,
        g_offset: u32_of(OP, "gate offset", s.gate.map_or(0, |g| g.offset))?,
        g_rs: u32_of(OP, "gate row stride", s.gate.map_or(0, |g| g.row_stride))?,
        _pad: [0; 2],
    };
    let overrides = [
        ("W_DTYPE", w_dtype.code() as f64),
        ("B_DTYPE", b_dtype.code() as f64),
        ("QPROJ", flag(norm.is_some())),
        (
            "NORM",
            norm.map_or(0.0, |n| if n.affine { 2.0 } else { 1.0 }),
        ),
        ("HAS_GATE", flag(s.gate.is_some())),
        ("HAS_MASK", flag(s.key_mask.is_some())),
    ];
    need_f32(OP, "y", y)?;
    if y.len() != b * lq * d || y.same_buffer(s.x) {
        return Err(shape_err(
            OP,
            format!("y {:?} must be a fresh ({b}·{lq}, {d}) tensor", y.shape()),
        ));
    }
    // the vec4 kernel where the widths allow, as the GEMMs pick matmul_vec4
    let kernel = if rec.context().vec4_matmul() && s.vec4_fits() {
        &SUBLAYER_VEC4
    } else {
        &SUBLAYER
    };
    rec.dispatch(
        kernel,
        &overrides,
        &p,
        &[
            Arg::T(s.x),
            opt(modu),
            wq_bq.0,
            wq_bq.1,
            Arg::T(kv),
            opt(s.key_mask),
            Arg::T(s.wo),
            Arg::T(s.bo),
            Arg::T(y),
        ],
        [u32_of(OP, "workgroups", lq.div_ceil(rows))?, b as u32, 1],
    )?;
    Ok(())
}

/// CPU twin in f64.
pub mod cpu {
    /// The sub-layer's norm on the CPU: adaLN (`shift`, `scale` per sequence, d each) or an
    /// affine LayerNorm (`gamma`, `beta`, d each).
    #[derive(Clone, Copy, Debug)]
    pub enum Norm<'a> {
        AdaLn { shift: &'a [f32], scale: &'a [f32] },
        Affine { gamma: &'a [f32], beta: &'a [f32] },
    }

    /// `x` (B, lq, d); queries projected (`Some((norm, eps, wq (inner, d), bq))`) or given
    /// (`q` (B, lq, inner)); `k`, `v` (B, lk, inner); `mask` (B, lk); `wo` (d, inner), `bo`;
    /// `gate` (B, d). Returns `x + g ⊙ (attn·Woᵀ + bo)`.
    #[allow(clippy::too_many_arguments, clippy::type_complexity)]
    pub fn attention_sublayer(
        x: &[f32],
        projected: Option<(Norm<'_>, f32, &[f32], &[f32])>,
        q: Option<&[f32]>,
        k: &[f32],
        v: &[f32],
        mask: Option<&[u32]>,
        wo: &[f32],
        bo: &[f32],
        gate: Option<&[f32]>,
        (batch, lq, lk, heads, hd, d): (usize, usize, usize, usize, usize, usize),
        scale: f32,
    ) -> Vec<f32> {
        let inner = heads * hd;
        let q: Vec<f32> = match (projected, q) {
            (Some((norm, eps, wq, bq)), _) => {
                let mut out = vec![0f32; batch * lq * inner];
                for b in 0..batch {
                    for i in 0..lq {
                        let row = &x[(b * lq + i) * d..][..d];
                        let mean = row.iter().map(|&v| v as f64).sum::<f64>() / d as f64;
                        let var =
                            row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / d as f64;
                        let rstd = 1.0 / (var + eps as f64).sqrt();
                        let xn: Vec<f64> = (0..d)
                            .map(|c| {
                                let n = (row[c] as f64 - mean) * rstd;
                                match norm {
                                    Norm::AdaLn { shift, scale } => {
                                        n * (1.0 + scale[b * d + c] as f64)
                                            + shift[b * d + c] as f64
                                    }
                                    Norm::Affine { gamma, beta } => {
                                        n * gamma[c] as f64 + beta[c] as f64
                                    }
                                }
                            })
                            .collect();
                        for n in 0..inner {
                            let s: f64 = (0..d).map(|c| xn[c] * wq[n * d + c] as f64).sum();
                            out[(b * lq + i) * inner + n] = (s + bq[n] as f64) as f32;
                        }
                    }
                }
                out
            }
            (None, Some(q)) => q.to_vec(),
            (None, None) => panic!("queries projected or given"),
        };
        let a = crate::ops::attention::cpu::attention(
            &q, k, v, batch, lq, lk, heads, hd, scale, None, mask, false,
        );
        let mut y = vec![0f32; batch * lq * d];
        for b in 0..batch {
            for i in 0..lq {
                let r = b * lq + i;
                for n in 0..d {
                    let s: f64 = (0..inner)
                        .map(|c| a[r * inner + c] as f64 * wo[n * inner + c] as f64)
                        .sum();
                    let g = gate.map_or(1.0, |g| g[b * d + n] as f64);
                    y[r * d + n] = (x[r * d + n] as f64 + g * (s + bo[n] as f64)) as f32;
                }
            }
        }
        y
    }
}
