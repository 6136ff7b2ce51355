//! Batched matmul with a fused epilogue (shaders/matmul.wgsl): `nn.Linear`, NT and NN batched
//! products over strided views, with bias, activation, LayerScale, per-row-group gate and
//! residual applied before the single store.

use bytemuck::{Pod, Zeroable};

use super::{flag, need_f32, need_float, opt, u32_of, Activation, ModRows, View};
use crate::error::{shape_err, Result};
use crate::kernels::{Family, Kernel, KernelDef, Slot::*};
use crate::recorder::{Arg, Recorder};
use crate::tensor::{DType, Tensor};

/// `Y[b] = act(alpha·X[b]·op(W[b]) + bias)·scale + R[b]`, op(W) = Wᵀ (NT, `nn.Linear`) or W (NN).
#[derive(Clone, Copy, Debug)]
pub struct Matmul<'a> {
    pub batch: usize,
    pub m: usize,
    pub n: usize,
    pub k: usize,
    /// (M, K) rows, or (K, M) rows when `x_transposed` (dW = dYᵀ·X of a backward pass).
    pub x: View<'a>,
    pub x_transposed: bool,
    /// (N, K) rows when `w_transposed` is false, (K, N) rows otherwise.
    pub w: View<'a>,
    pub w_transposed: bool,
    pub bias: Option<&'a Tensor>,
    pub scale: Option<&'a Tensor>,
    pub residual: Option<View<'a>>,
    /// Per-row-group factor before the residual (adaLN-zero gate).
    pub gate: Option<Gate<'a>>,
    pub act: Activation,
    pub alpha: f32,
    /// Add the result to what `y` holds (gradient accumulation) instead of overwriting it.
    pub accumulate: bool,
    /// adaLN applied to X's rows as they are read (batch 1; see [`Prologue`]).
    pub prologue: Option<Prologue<'a>>,
}

/// The adaLN normalisation fused in front of a GEMM (DiT's `LN(x)·(1 + scale) + shift`, the
/// same formula as [`super::modulated_layer_norm`]): X's row r reads shift and scale from
/// modulation row `r / group` at columns `shift_col` and `scale_col`. Saves the norm's dispatch
/// and its output; the row statistics are computed once per workgroup row. Runs fused on the
/// vec4 path when K, the columns, the offset and the stride are multiples of 4 and `group` is
/// too; otherwise [`linear_prologue`] falls back to the separate norm.
#[derive(Clone, Copy, Debug)]
pub struct Prologue<'a> {
    pub rows: ModRows<'a>,
    pub group: usize,
    pub shift_col: usize,
    pub scale_col: usize,
    pub eps: f32,
    /// An affine LayerNorm instead (`LN(x)·γ + β`): `rows` is one f32 row holding γ at
    /// `scale_col` and β at `shift_col` (row stride 0, `group` unused); see
    /// [`Prologue::layer_norm`].
    pub affine: bool,
}

impl<'a> Prologue<'a> {
    /// PyTorch's LayerNorm with γ and β side by side in `pair` ([γ | β], f32, 2·K values).
    pub fn layer_norm(pair: &'a Tensor, k: usize, eps: f32) -> Self {
        Prologue {
            rows: ModRows {
                tensor: pair,
                offset: 0,
                row_stride: 0,
            },
            group: TILE,
            shift_col: k,
            scale_col: 0,
            eps,
            affine: true,
        }
    }
}

impl<'a> Matmul<'a> {
    /// `X[b]·W[b]ᵀ` with no epilogue; set the other fields with struct update syntax.
    pub fn nt(batch: usize, m: usize, n: usize, k: usize, x: View<'a>, w: View<'a>) -> Self {
        Matmul {
            batch,
            m,
            n,
            k,
            x,
            x_transposed: false,
            w,
            w_transposed: false,
            bias: None,
            scale: None,
            residual: None,
            gate: None,
            act: Activation::Identity,
            alpha: 1.0,
            accumulate: false,
            prologue: None,
        }
    }
}

/// Gate rows inside an f32 tensor: output row r (of every batch) is multiplied by the row
/// `r / group` starting at `offset + (r / group)·row_stride` (N values).
#[derive(Clone, Copy, Debug)]
pub struct Gate<'a> {
    pub tensor: &'a Tensor,
    pub offset: usize,
    pub row_stride: usize,
    pub group: usize,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct MatmulParams {
    m: u32,
    n: u32,
    k: u32,
    alpha: f32,
    x_offset: u32,
    x_rs: u32,
    x_bs: u32,
    g_offset: u32,
    w_offset: u32,
    w_rs: u32,
    w_bs: u32,
    g_rs: u32,
    y_offset: u32,
    y_rs: u32,
    y_bs: u32,
    g_group: u32,
    r_offset: u32,
    r_rs: u32,
    r_bs: u32,
    eps: f32,
    pro_shift: u32,
    pro_scale: u32,
    pro_rs: u32,
    pro_group: u32,
}

/// Outputs per invocation along each axis (`const TILE` in shaders/matmul.wgsl: 4x4 registers).
const TILE: usize = 4;
/// Invocations per workgroup side: 8x8 invocations of 4x4 outputs, a 32x32 tile (16x64 when
/// M <= 16); the `WG_X`/`WG_Y` overrides.
const MM_WG: usize = 8;

const OVERRIDES: &[&str] = &[
    "W_DTYPE",
    "B_DTYPE",
    "TRANS_W",
    "ACT",
    "HAS_BIAS",
    "HAS_SCALE",
    "HAS_RES",
    "HAS_GATE",
    "TRANS_X",
    "ACC",
    "WG_X",
    "WG_Y",
    "PRO",
];
// binding:                                    x     w     bias  scale res   y          gate  pro
const BINDINGS: &[crate::kernels::Slot] = &[Uniform, Read, Read, Read, Read, Read, ReadWrite, Read];
const BINDINGS_VEC4: &[crate::kernels::Slot] =
    &[Uniform, Read, Read, Read, Read, Read, ReadWrite, Read, Read];
const MATMUL: Kernel<MatmulParams> = Kernel::new(
    Family::Matmul,
    "matmul",
    BINDINGS,
    &[("TILE", TILE as u32)],
    OVERRIDES,
);
/// NT with K and X/W offsets and strides aligned to a vec4 word: the same products, the same
/// order, a quarter of the loads.
const MATMUL_VEC4: Kernel<MatmulParams> = Kernel::new(
    Family::Matmul,
    "matmul_vec4",
    BINDINGS_VEC4,
    &[("TILE", TILE as u32)],
    OVERRIDES,
);
/// The same product with X's rows shared through subgroups of 8 (no prologue; only where
/// Context::subgroup_matmul holds): 3 loads per K quad for 64 fmas instead of 8, the same order.
const MATMUL_VEC4_SG: Kernel<MatmulParams> = Kernel::new(
    Family::MatmulSubgroup,
    "matmul_vec4_sg",
    BINDINGS_VEC4,
    SG_CONSTANTS,
    OVERRIDES,
);
/// NN (W stored (K, N), f32, aligned as for `matmul_vec4_kn`) with X (M, K) aligned as
/// `matmul_vec4` reads it, X's rows through subgroups of 8: a linear's dX = dY·W with 5 loads
/// per K quad instead of 20, the same order.
const MATMUL_VEC4_KN_SG: Kernel<MatmulParams> = Kernel::new(
    Family::MatmulSubgroup,
    "matmul_vec4_kn_sg",
    BINDINGS,
    SG_CONSTANTS,
    OVERRIDES,
);
/// NN with X stored (K, M) as for `matmul_vec4_kn_xt`, X's rows through subgroups of 8: a
/// linear's dW = dYᵀ·X with 5 loads per four k instead of 8, the same order.
const MATMUL_VEC4_KN_XT_SG: Kernel<MatmulParams> = Kernel::new(
    Family::MatmulSubgroup,
    "matmul_vec4_kn_xt_sg",
    BINDINGS,
    SG_CONSTANTS,
    OVERRIDES,
);
/// The subgroup kernels' workgroup tile: 8 rows (one per lane of a subgroup) by 64 invocations
/// x 2 columns (shaders/matmul_subgroup.wgsl's SG_ROWS, SG_COLS).
const SG_ROWS: usize = 8;
const SG_COLS: usize = 2;
const SG_CONSTANTS: &[(&str, u32)] = &[
    ("TILE", TILE as u32),
    ("SG_ROWS", SG_ROWS as u32),
    ("SG_COLS", SG_COLS as u32),
];
/// NN (W stored (K, N), f32) with N and W's offset and strides aligned to a vec4 word, X as
/// `matmul` reads it: a linear's dX = dY·W, the same order, 5 loads per k instead of 8.
const MATMUL_VEC4_KN: Kernel<MatmulParams> = Kernel::new(
    Family::Matmul,
    "matmul_vec4_kn",
    BINDINGS,
    &[("TILE", TILE as u32)],
    OVERRIDES,
);
/// The same with X stored (K, M) and aligned too, read as vec4s: a linear's dW = dYᵀ·X, 2
/// loads per k.
const MATMUL_VEC4_KN_XT: Kernel<MatmulParams> = Kernel::new(
    Family::Matmul,
    "matmul_vec4_kn_xt",
    BINDINGS,
    &[("TILE", TILE as u32)],
    OVERRIDES,
);
pub(crate) const KERNELS: &[&KernelDef] = &[
    &MATMUL.def,
    &MATMUL_VEC4.def,
    &MATMUL_VEC4_SG.def,
    &MATMUL_VEC4_KN.def,
    &MATMUL_VEC4_KN_SG.def,
    &MATMUL_VEC4_KN_XT_SG.def,
    &MATMUL_VEC4_KN_XT.def,
];

/// Whether `matmul_vec4_kn` (and `_xt`) can run this product: W stored (K, N) in f32 with N and every W
/// offset and stride a multiple of 4 (each invocation's four columns one vec4 word per k).
fn vec4_kn_aligned(s: &Matmul<'_>, w_bs: usize) -> bool {
    s.w_transposed
        && s.w.tensor.dtype() == DType::F32
        && [s.n, s.w.offset, s.w.row_stride, w_bs]
            .iter()
            .all(|v| v % 4 == 0)
}

/// Whether `matmul_vec4_kn_xt` can read X as vec4s: X stored (K, M) with M and every X offset
/// and stride a multiple of 4.
fn vec4_kn_x(s: &Matmul<'_>) -> bool {
    let x_bs = if s.batch == 1 { 0 } else { s.x.batch_stride };
    s.x_transposed
        && [s.m, s.x.offset, s.x.row_stride, x_bs]
            .iter()
            .all(|v| v % 4 == 0)
}

/// Whether `matmul_vec4` can run this product: NT, X not transposed, and K plus every offset
/// and stride of X (f32: 4 per word) and W (4 f32 or 8 halves per vec4 word) a whole number
/// of words, so each row starts on a word.
fn vec4_aligned(s: &Matmul<'_>, w_bs: usize) -> bool {
    if s.w_transposed || s.x_transposed {
        return false;
    }
    let per_w = s.w.tensor.dtype().per_vec4_word();
    let x_bs = if s.batch == 1 { 0 } else { s.x.batch_stride };
    let x_ok = [s.k, s.x.offset, s.x.row_stride, x_bs]
        .iter()
        .all(|v| v % 4 == 0);
    let w_ok = [s.k, s.w.offset, s.w.row_stride, w_bs]
        .iter()
        .all(|v| v % per_w == 0);
    x_ok && w_ok && s.k > 0
}

pub fn matmul_into(rec: &mut Recorder, s: &Matmul<'_>, y: View<'_>) -> Result<()> {
    const OP: &str = "matmul";
    need_f32(OP, "x", s.x.tensor)?;
    need_float(OP, "w", s.w.tensor)?;
    need_f32(OP, "y", y.tensor)?;
    if s.x_transposed {
        s.x.check(OP, "x (K, M)", s.batch, s.k, s.m)?;
    } else {
        s.x.check(OP, "x", s.batch, s.m, s.k)?;
    }
    if s.w_transposed {
        s.w.check(OP, "w (K, N)", s.batch, s.k, s.n)?;
    } else {
        s.w.check(OP, "w (N, K)", s.batch, s.n, s.k)?;
    }
    y.check(OP, "y", s.batch, s.m, s.n)?;
    let aux_dtype = s.bias.or(s.scale).map(|t| t.dtype()).unwrap_or(DType::F32);
    for (name, t) in [("bias", s.bias), ("scale", s.scale)] {
        if let Some(t) = t {
            need_float(OP, name, t)?;
            if t.len() != s.n {
                return Err(shape_err(
                    OP,
                    format!("{name} has {} elements, N = {}", t.len(), s.n),
                ));
            }
            if t.dtype() != aux_dtype {
                return Err(shape_err(OP, "bias and scale must share a dtype"));
            }
        }
    }
    if let Some(r) = &s.residual {
        need_f32(OP, "residual", r.tensor)?;
        r.check(OP, "residual", s.batch, s.m, s.n)?;
    }
    if let Some(g) = &s.gate {
        need_f32(OP, "gate", g.tensor)?;
        if g.group == 0 {
            return Err(shape_err(OP, "gate group must be at least 1"));
        }
        let last = g.offset + (s.m - 1) / g.group * g.row_stride + s.n - 1;
        if s.m > 0 && s.n > 0 && last >= g.tensor.len() {
            return Err(shape_err(
                OP,
                format!(
                    "gate rows (offset {}, stride {}, group {}) reach element {last} of {:?}",
                    g.offset,
                    g.row_stride,
                    g.group,
                    g.tensor.shape()
                ),
            ));
        }
    }
    let w_bs = if s.batch == 1 { 0 } else { s.w.batch_stride };
    let vec4 = rec.context().vec4_matmul() && vec4_aligned(s, w_bs);
    if let Some(p) = &s.prologue {
        if !vec4 || !prologue_fits(s.batch, s.m, p) {
            return Err(shape_err(
                OP,
                "the adaLN prologue needs batch 1, the vec4 path (K, offsets and strides multiples of 4), group a multiple of 4 dividing M, and modulation columns multiples of 4 (linear_prologue falls back)",
            ));
        }
        need_f32(OP, "modulation", p.rows.tensor)?;
        let groups = s.m / p.group;
        let last =
            p.rows.offset + (groups - 1) * p.rows.row_stride + p.shift_col.max(p.scale_col) + s.k
                - 1;
        if last >= p.rows.tensor.len() {
            return Err(shape_err(
                OP,
                format!(
                    "modulation {:?} does not hold {groups} rows of shift/scale at columns {}/{} (+{})",
                    p.rows.tensor.shape(),
                    p.shift_col,
                    p.scale_col,
                    s.k
                ),
            ));
        }
    }
    let res = s.residual.unwrap_or(View {
        tensor: y.tensor,
        offset: 0,
        row_stride: 0,
        batch_stride: 0,
    });
    let p = MatmulParams {
        m: u32_of(OP, "m", s.m)?,
        n: u32_of(OP, "n", s.n)?,
        k: u32_of(OP, "k", s.k)?,
        alpha: s.alpha,
        x_offset: u32_of(OP, "x offset", s.x.offset)?,
        x_rs: u32_of(OP, "x row stride", s.x.row_stride)?,
        x_bs: u32_of(OP, "x batch stride", s.x.batch_stride)?,
        w_offset: u32_of(OP, "w offset", s.w.offset)?,
        w_rs: u32_of(OP, "w row stride", s.w.row_stride)?,
        w_bs: u32_of(OP, "w batch stride", w_bs)?,
        y_offset: u32_of(OP, "y offset", y.offset)?,
        y_rs: u32_of(OP, "y row stride", y.row_stride)?,
        y_bs: u32_of(OP, "y batch stride", y.batch_stride)?,
        r_offset: u32_of(OP, "residual offset", res.offset)?,
        r_rs: u32_of(OP, "residual row stride", res.row_stride)?,
        r_bs: u32_of(OP, "residual batch stride", res.batch_stride)?,
        g_offset: u32_of(OP, "gate offset", s.gate.map_or(0, |g| g.offset))?,
        g_rs: u32_of(OP, "gate row stride", s.gate.map_or(0, |g| g.row_stride))?,
        g_group: u32_of(OP, "gate group", s.gate.map_or(1, |g| g.group))?,
        eps: s.prologue.map_or(0.0, |p| p.eps),
        pro_shift: u32_of(
            OP,
            "shift offset",
            s.prologue.map_or(0, |p| p.rows.offset + p.shift_col),
        )?,
        pro_scale: u32_of(
            OP,
            "scale offset",
            s.prologue.map_or(0, |p| p.rows.offset + p.scale_col),
        )?,
        pro_rs: u32_of(
            OP,
            "modulation row stride",
            s.prologue.map_or(0, |p| p.rows.row_stride),
        )?,
        pro_group: u32_of(OP, "modulation group", s.prologue.map_or(1, |p| p.group))?,
    };
    // skinny products (the expert's 16 action tokens): a 16 x 64 tile keeps every invocation busy
    let (wg_x, wg_y) = if s.m <= 16 {
        (2 * MM_WG, MM_WG / 2)
    } else {
        (MM_WG, MM_WG)
    };
    let mut overrides = vec![
        ("W_DTYPE", s.w.tensor.dtype().code() as f64),
        ("B_DTYPE", aux_dtype.code() as f64),
        ("TRANS_W", flag(s.w_transposed)),
        ("ACT", s.act.code() as f64),
        ("HAS_BIAS", flag(s.bias.is_some())),
        ("HAS_SCALE", flag(s.scale.is_some())),
        ("HAS_RES", flag(s.residual.is_some())),
        ("HAS_GATE", flag(s.gate.is_some())),
        ("WG_X", wg_x as f64),
        ("WG_Y", wg_y as f64),
    ];
    // set only when on, so a forward's pipelines are the ones it always had
    for (name, on) in [("TRANS_X", s.x_transposed), ("ACC", s.accumulate)] {
        if on {
            overrides.push((name, 1.0));
        }
    }
    if let Some(p) = &s.prologue {
        overrides.push(("PRO", if p.affine { 2.0 } else { 1.0 }));
    }
    let mut groups = [
        s.n.div_ceil(TILE * wg_x) as u32,
        s.m.div_ceil(TILE * wg_y) as u32,
        s.batch as u32,
    ];
    let kn = !vec4 && rec.context().vec4_matmul() && vec4_kn_aligned(s, w_bs);
    let subgroups = rec.context().subgroup_matmul();
    let sg = vec4 && s.prologue.is_none() && subgroups;
    // dX = dY·W of a linear: X (M, K) on vec4 words as matmul_vec4 reads it
    let kn_sg = kn && subgroups && !s.x_transposed && {
        let x_bs = if s.batch == 1 { 0 } else { s.x.batch_stride };
        [s.k, s.x.offset, s.x.row_stride, x_bs]
            .iter()
            .all(|v| v % 4 == 0)
    };
    // dW = dYᵀ·X of a linear: X stored (K, M) on vec4 words
    let kn_xt_sg = kn && subgroups && vec4_kn_x(s);
    if sg || kn_sg || kn_xt_sg {
        groups[0] = s.n.div_ceil(64 * SG_COLS) as u32;
        groups[1] = s.m.div_ceil(SG_ROWS) as u32;
    }
    let kernel = if sg {
        &MATMUL_VEC4_SG
    } else if kn_sg {
        &MATMUL_VEC4_KN_SG
    } else if kn_xt_sg {
        &MATMUL_VEC4_KN_XT_SG
    } else if vec4 {
        &MATMUL_VEC4
    } else if kn && vec4_kn_x(s) {
        &MATMUL_VEC4_KN_XT
    } else if kn {
        &MATMUL_VEC4_KN
    } else {
        &MATMUL
    };
    let mut args = vec![
        Arg::T(s.x.tensor),
        Arg::T(s.w.tensor),
        opt(s.bias),
        opt(s.scale),
        opt(s.residual.map(|r| r.tensor)),
        Arg::T(y.tensor),
        opt(s.gate.map(|g| g.tensor)),
    ];
    if vec4 {
        args.push(opt(s.prologue.map(|p| p.rows.tensor)));
    }
    rec.dispatch(kernel, &overrides, &p, &args, groups)
}

/// Whether prologue `p` can serve `batch` products of `m` rows (the vec4 path is checked apart):
/// batch 1, groups of a multiple of 4 rows dividing M (adaLN), modulation offsets on vec4 words.
fn prologue_fits(batch: usize, m: usize, p: &Prologue<'_>) -> bool {
    batch == 1
        && p.group > 0
        && p.group % TILE == 0
        && (p.affine || m % p.group == 0)
        && [p.rows.offset, p.rows.row_stride, p.shift_col, p.scale_col]
            .iter()
            .all(|v| v % 4 == 0)
}

/// Options fused into a linear layer's epilogue.
#[derive(Clone, Copy, Debug)]
pub struct Epilogue<'a> {
    pub act: Activation,
    /// Per-output-column factor after the activation (LayerScale).
    pub scale: Option<&'a Tensor>,
    /// Per-row-group factor before the residual (adaLN-zero gate).
    pub gate: Option<Gate<'a>>,
    /// Added last, same shape as the output (residual stream).
    pub residual: Option<&'a Tensor>,
    pub alpha: f32,
}

impl Default for Epilogue<'_> {
    fn default() -> Self {
        Epilogue {
            act: Activation::Identity,
            scale: None,
            gate: None,
            residual: None,
            alpha: 1.0,
        }
    }
}

impl<'a> Epilogue<'a> {
    pub fn act(act: Activation) -> Self {
        Epilogue {
            act,
            ..Default::default()
        }
    }
    pub fn residual(r: &'a Tensor) -> Self {
        Epilogue {
            residual: Some(r),
            ..Default::default()
        }
    }
}

/// `nn.Linear`: x (.., K) · w (N, K)ᵀ + bias (N) → (.., N), with a fused epilogue.
pub fn linear(
    rec: &mut Recorder,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    epi: Epilogue<'_>,
) -> Result<Tensor> {
    if w.shape().len() != 2 {
        return Err(shape_err(
            "linear",
            format!("weight must be (N, K), got {:?}", w.shape()),
        ));
    }
    let y = linear_output(rec, x, w)?;
    linear_into(rec, x, w, bias, epi, &y)?;
    Ok(y)
}

/// The (.., N) output of `x` (.., K) through a linear layer of weight `w` (N, K).
fn linear_output(rec: &Recorder, x: &Tensor, w: &Tensor) -> Result<Tensor> {
    let mut shape = x.shape().to_vec();
    *shape
        .last_mut()
        .ok_or_else(|| shape_err("linear", "x is a scalar"))? = w.shape()[0];
    Ok(rec.context().empty(&shape, DType::F32)?)
}

pub fn linear_into(
    rec: &mut Recorder,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    epi: Epilogue<'_>,
    y: &Tensor,
) -> Result<()> {
    linear_spec_into(rec, x, w, bias, epi, None, y)
}

/// `nn.Linear` of a norm's output, `norm(x)·wᵀ + bias` with a fused epilogue: adaLN
/// (`LN(x)·(1 + scale) + shift`, the modulation as in [`super::modulated_layer_norm`]) or an
/// affine LayerNorm ([`Prologue::layer_norm`]); one dispatch where [`prologue_fuses`]
/// ([`linear_modulated_into`] into a new tensor).
pub fn linear_prologue(
    rec: &mut Recorder,
    x: &Tensor,
    p: Prologue<'_>,
    w: &Tensor,
    bias: Option<&Tensor>,
    epi: Epilogue<'_>,
) -> Result<Tensor> {
    if w.shape().len() != 2 {
        return Err(shape_err(
            "linear",
            format!("weight must be (N, K), got {:?}", w.shape()),
        ));
    }
    let y = linear_output(rec, x, w)?;
    linear_modulated_into(rec, x, p, w, bias, epi, &y)?;
    Ok(y)
}

/// The adaLN (or affine, [`Prologue::layer_norm`]) norm then `nn.Linear`, into `y`: fused where
/// [`prologue_fuses`], else (adaLN only) the norm then the GEMM; an affine prologue that does
/// not fuse is refused (its caller holds γ and β apart and runs the norm itself).
pub fn linear_modulated_into(
    rec: &mut Recorder,
    x: &Tensor,
    p: Prologue<'_>,
    w: &Tensor,
    bias: Option<&Tensor>,
    epi: Epilogue<'_>,
    y: &Tensor,
) -> Result<()> {
    let (m, k) = (x.rows(), x.cols());
    if !fusable(rec, x, m, k, w, &p) {
        let h = separate_norm(rec, x, &p)?;
        return linear_into(rec, &h, w, bias, epi, y);
    }
    linear_spec_into(rec, x, w, bias, epi, Some(p), y)
}

/// `s` (batch 1, X the contiguous rows of `x`, no prologue of its own) with adaLN `p` applied
/// to X first: fused where [`Prologue`] allows, else [`super::modulated_layer_norm`] then `s`.
pub fn matmul_modulated_into(
    rec: &mut Recorder,
    s: &Matmul<'_>,
    x: &Tensor,
    p: Prologue<'_>,
    y: View<'_>,
) -> Result<()> {
    if s.batch != 1 || s.prologue.is_some() || x.rows() != s.m || x.cols() != s.k {
        return Err(shape_err(
            "matmul",
            "an adaLN prologue reads the contiguous (M, K) rows of one batch",
        ));
    }
    if fusable(rec, x, s.m, s.k, s.w.tensor, &p) {
        return matmul_into(
            rec,
            &Matmul {
                x: View::contiguous(x),
                prologue: Some(p),
                ..*s
            },
            y,
        );
    }
    let h = separate_norm(rec, x, &p)?;
    matmul_into(
        rec,
        &Matmul {
            x: View::contiguous(&h),
            ..*s
        },
        y,
    )
}

/// The adaLN of a prologue that does not fuse, on its own; an affine one is refused (its caller
/// holds γ and β apart and runs the norm itself).
fn separate_norm(rec: &mut Recorder, x: &Tensor, p: &Prologue<'_>) -> Result<Tensor> {
    if p.affine {
        return Err(shape_err(
            "linear",
            "this LayerNorm prologue cannot run fused",
        ));
    }
    super::modulated_layer_norm(rec, x, p.rows, p.group, p.shift_col, p.scale_col, p.eps)
}

/// Whether prologue `p` runs inside the GEMM of the contiguous rows `x` against `w` (N, K).
pub fn prologue_fuses(rec: &Recorder, x: &Tensor, w: &Tensor, p: &Prologue<'_>) -> bool {
    fusable(rec, x, x.rows(), x.cols(), w, p)
}

fn fusable(rec: &Recorder, x: &Tensor, m: usize, k: usize, w: &Tensor, p: &Prologue<'_>) -> bool {
    x.dtype() == DType::F32
        && p.rows.tensor.dtype() == DType::F32
        && rec.context().vec4_matmul()
        && rec.context().norm_prologue()
        && k % w.dtype().per_vec4_word() == 0
        && m > 0
        && prologue_fits(1, m, p)
}

fn linear_spec_into(
    rec: &mut Recorder,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    epi: Epilogue<'_>,
    prologue: Option<Prologue<'_>>,
    y: &Tensor,
) -> Result<()> {
    let (n, k) = match w.shape() {
        [n, k] => (*n, *k),
        s => {
            return Err(shape_err(
                "linear",
                format!("weight must be (N, K), got {s:?}"),
            ))
        }
    };
    if x.cols() != k {
        return Err(shape_err(
            "linear",
            format!(
                "x {:?} has K = {}, weight {:?} expects {k}",
                x.shape(),
                x.cols(),
                w.shape()
            ),
        ));
    }
    let m = x.rows();
    if y.len() != m * n {
        return Err(shape_err(
            "linear",
            format!("output {:?} does not hold ({m}, {n})", y.shape()),
        ));
    }
    if let Some(r) = epi.residual {
        if r.len() != m * n {
            return Err(shape_err(
                "linear",
                format!("residual {:?} does not match output ({m}, {n})", r.shape()),
            ));
        }
    }
    let mat = |t| View {
        tensor: t,
        offset: 0,
        row_stride: 0,
        batch_stride: 0,
    };
    let spec = Matmul {
        batch: 1,
        m,
        n,
        k,
        x: View {
            row_stride: k,
            ..mat(x)
        },
        x_transposed: false,
        w: View {
            row_stride: k,
            ..mat(w)
        },
        w_transposed: false,
        bias,
        scale: epi.scale,
        residual: epi.residual.map(|r| View {
            row_stride: n,
            ..mat(r)
        }),
        gate: epi.gate,
        act: epi.act,
        alpha: epi.alpha,
        accumulate: false,
        prologue,
    };
    matmul_into(
        rec,
        &spec,
        View {
            row_stride: n,
            ..mat(y)
        },
    )
}

fn bmm(rec: &mut Recorder, a: &Tensor, w: &Tensor, transposed: bool) -> Result<Tensor> {
    let op = "bmm";
    let (bt, m, k) = match a.shape() {
        [bt, m, k] => (*bt, *m, *k),
        s => return Err(shape_err(op, format!("a must be (B, M, K), got {s:?}"))),
    };
    let (wb, n) = match (w.shape(), transposed) {
        ([wb, kk, n], true) if *kk == k => (*wb, *n),
        ([wb, n, kk], false) if *kk == k => (*wb, *n),
        (s, _) => {
            return Err(shape_err(
                op,
                format!("b {s:?} does not match a {:?}", a.shape()),
            ))
        }
    };
    if wb != bt && wb != 1 {
        return Err(shape_err(op, format!("batch {bt} vs {wb}")));
    }
    let y = rec.context().empty(&[bt, m, n], DType::F32)?;
    let mut wv = View::contiguous(w);
    if wb == 1 {
        wv.batch_stride = 0;
    }
    let spec = Matmul {
        w_transposed: transposed,
        ..Matmul::nt(bt, m, n, k, View::contiguous(a), wv)
    };
    matmul_into(rec, &spec, View::contiguous(&y))?;
    Ok(y)
}

/// Batched `a (B, M, K) · b (B, N, K)ᵀ → (B, M, N)` (b may have batch 1, shared).
pub fn bmm_nt(rec: &mut Recorder, a: &Tensor, b: &Tensor) -> Result<Tensor> {
    bmm(rec, a, b, false)
}

/// Batched `a (B, M, K) · b (B, K, N) → (B, M, N)` (b may have batch 1, shared).
pub fn bmm_nn(rec: &mut Recorder, a: &Tensor, b: &Tensor) -> Result<Tensor> {
    bmm(rec, a, b, true)
}

/// Row sums of `x` in `groups` groups of consecutive rows: `out[g] (+)= Σ_{r in g} x[r]` over
/// the `rows` rows of `n` values x holds; out row g at `out.offset + g·out.row_stride`. A product
/// with a row of ones (the bias, LayerScale, shift/scale and gate gradients).
#[allow(clippy::too_many_arguments)]
pub fn row_group_sums_into(
    rec: &mut Recorder,
    x: View<'_>,
    rows: usize,
    n: usize,
    groups: usize,
    out: View<'_>,
    accumulate: bool,
) -> Result<()> {
    if groups == 0 || rows % groups != 0 {
        return Err(shape_err(
            "row_group_sums",
            format!("{rows} rows are not whole groups of {groups}"),
        ));
    }
    let per = rows / groups;
    let ones = rec.context().ones(per)?;
    let spec = Matmul {
        w_transposed: true,
        accumulate,
        ..Matmul::nt(
            groups,
            1,
            n,
            per,
            View::shared(&ones, 0),
            View {
                batch_stride: per * x.row_stride,
                ..x
            },
        )
    };
    let y = View {
        batch_stride: out.row_stride,
        ..out
    };
    matmul_into(rec, &spec, y)
}

/// Where the backward of a linear layer adds its parameter gradients.
#[derive(Clone, Copy, Debug, Default)]
pub struct LinearGrads<'a> {
    /// (N, K), accumulated with dyᵀ·x.
    pub dw: Option<&'a Tensor>,
    /// (N), accumulated with the column sums of dy.
    pub db: Option<&'a Tensor>,
}

/// The backward of `y = x·Wᵀ + b` for x (.., K) of M rows and W (N, K) (f32, f16 or bf16) given
/// dy (M, N): adds `dyᵀ·x` to `dw` and `Σ_m dy` to `db`, and returns `dx = dy·W` (x's shape)
/// when `want_dx`.
pub fn linear_backward(
    rec: &mut Recorder,
    x: &Tensor,
    w: &Tensor,
    dy: &Tensor,
    grads: LinearGrads<'_>,
    want_dx: bool,
) -> Result<Option<Tensor>> {
    const OP: &str = "linear_backward";
    let (n, k) = match w.shape() {
        [n, k] => (*n, *k),
        s => return Err(shape_err(OP, format!("weight must be (N, K), got {s:?}"))),
    };
    let m = x.rows();
    if x.cols() != k || dy.cols() != n || dy.rows() != m {
        return Err(shape_err(
            OP,
            format!(
                "x {:?}, weight {:?} and dy {:?} do not make (M, K)·(N, K)ᵀ = (M, N)",
                x.shape(),
                w.shape(),
                dy.shape()
            ),
        ));
    }
    if let Some(dw) = grads.dw {
        if dw.shape() != [n, k] {
            return Err(shape_err(
                OP,
                format!("dw {:?} is not ({n}, {k})", dw.shape()),
            ));
        }
        // dW (N, K) = dyᵀ (N × M) · x (M × K)
        let spec = Matmul {
            x_transposed: true,
            w_transposed: true,
            accumulate: true,
            ..Matmul::nt(1, n, k, m, View::shared(dy, n), View::shared(x, k))
        };
        matmul_into(rec, &spec, View::shared(dw, k))?;
    }
    if let Some(db) = grads.db {
        if db.len() != n {
            return Err(shape_err(
                OP,
                format!("db has {} elements, N = {n}", db.len()),
            ));
        }
        row_group_sums_into(rec, View::shared(dy, n), m, n, 1, View::shared(db, n), true)?;
    }
    if !want_dx {
        return Ok(None);
    }
    // dx (M, K) = dy (M × N) · W (N × K)
    let dx = rec.context().empty(x.shape(), DType::F32)?;
    let spec = Matmul {
        w_transposed: true,
        ..Matmul::nt(1, m, k, n, View::shared(dy, n), View::shared(w, k))
    };
    matmul_into(rec, &spec, View::shared(&dx, k))?;
    Ok(Some(dx))
}

/// CPU twins in f64.
pub mod cpu {
    use super::super::elementwise::cpu::activate;
    use super::Activation;

    /// One operand of [`matmul`]: element (b, r, c) at `offset + b·batch_stride + r·row_stride + c`.
    #[derive(Clone, Copy, Debug)]
    pub struct Mat<'a> {
        pub data: &'a [f32],
        pub offset: usize,
        pub row_stride: usize,
        pub batch_stride: usize,
    }

    impl<'a> Mat<'a> {
        pub fn new(data: &'a [f32], row_stride: usize, batch_stride: usize) -> Self {
            Mat {
                data,
                offset: 0,
                row_stride,
                batch_stride,
            }
        }
        fn at(&self, b: usize, r: usize, c: usize) -> f64 {
            self.data[self.offset + b * self.batch_stride + r * self.row_stride + c] as f64
        }
    }

    /// Twin of `ops::matmul_into`; returns Y as contiguous (batch, m, n).
    #[allow(clippy::too_many_arguments)]
    pub fn matmul(
        batch: usize,
        m: usize,
        n: usize,
        k: usize,
        x: Mat<'_>,
        w: Mat<'_>,
        w_transposed: bool,
        bias: Option<&[f32]>,
        scale: Option<&[f32]>,
        residual: Option<Mat<'_>>,
        act: Activation,
        alpha: f32,
    ) -> Vec<f32> {
        let mut y = vec![0f32; batch * m * n];
        for b in 0..batch {
            for i in 0..m {
                for j in 0..n {
                    let mut acc = 0f64;
                    for kk in 0..k {
                        let wv = if w_transposed {
                            w.at(b, kk, j)
                        } else {
                            w.at(b, j, kk)
                        };
                        acc += x.at(b, i, kk) * wv;
                    }
                    let mut v = alpha as f64 * acc;
                    if let Some(bb) = bias {
                        v += bb[j] as f64;
                    }
                    v = activate(v, act);
                    if let Some(s) = scale {
                        v *= s[j] as f64;
                    }
                    if let Some(r) = &residual {
                        v += r.at(b, i, j);
                    }
                    y[(b * m + i) * n + j] = v as f32;
                }
            }
        }
        y
    }

    /// `nn.Linear` on contiguous rows: x (m, k), w (n, k) → (m, n).
    pub fn linear(
        x: &[f32],
        m: usize,
        k: usize,
        w: &[f32],
        n: usize,
        bias: Option<&[f32]>,
        act: Activation,
    ) -> Vec<f32> {
        matmul(
            1,
            m,
            n,
            k,
            Mat::new(x, k, 0),
            Mat::new(w, k, 0),
            false,
            bias,
            None,
            None,
            act,
            1.0,
        )
    }
}
