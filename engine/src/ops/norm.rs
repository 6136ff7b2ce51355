//! Row normalisations (shaders/norm.wgsl): PyTorch LayerNorm, T5 RMSNorm, Gemma RMSNorm,
//! LayerNorm without affine parameters, and adaLN (the modulated LayerNorm of the expert).

use bytemuck::{Pod, Zeroable};

use super::{grid, need_f32, need_float, opt, same_len, u32_of, View};
use crate::error::{shape_err, Result};
use crate::kernels::{Family, Kernel, KernelDef, Slot::*};
use crate::recorder::{Arg, Recorder};
use crate::tensor::{DType, Tensor};

/// Row normalisations of shaders/norm.wgsl.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NormKind {
    /// PyTorch LayerNorm with weight and bias.
    LayerNorm,
    /// T5LayerNorm: `w ⊙ x·rsqrt(mean(x²)+eps)`.
    T5Rms,
    /// Gemma RMSNorm: `(1 + w) ⊙ x·rsqrt(mean(x²)+eps)`.
    GemmaRms,
    /// LayerNorm without affine parameters (in front of adaLN modulation).
    LayerNormPlain,
}

impl NormKind {
    fn mode(self) -> u32 {
        match self {
            NormKind::LayerNorm => 0,
            NormKind::T5Rms => 1,
            NormKind::GemmaRms => 2,
            NormKind::LayerNormPlain => 3,
        }
    }
}

const SLOTS: &[crate::kernels::Slot] = &[Uniform, Read, Read, Read, ReadWrite, Read];
const NORM: Kernel<NormParams> =
    Kernel::new(Family::Norm, "norm", SLOTS, &[], &["MODE", "W_DTYPE"]);
const NORM_MODULATED: Kernel<NormParams> =
    Kernel::new(Family::Norm, "norm_modulated", SLOTS, &[], &[]);
const BACKWARD_SLOTS: &[crate::kernels::Slot] =
    &[Uniform, Read, Read, Read, ReadWrite, Read, Read, ReadWrite];
const NORM_BACKWARD: Kernel<NormParams> = Kernel::new(
    Family::Norm,
    "norm_backward",
    BACKWARD_SLOTS,
    &[],
    &["MODE", "W_DTYPE"],
);
const NORM_MODULATED_BACKWARD: Kernel<NormParams> = Kernel::new(
    Family::Norm,
    "norm_modulated_backward",
    BACKWARD_SLOTS,
    &[],
    &[],
);
/// Invocations per workgroup of the one-row-per-invocation backward (`const ROWS_WG`).
const ROWS_WG: usize = 64;
const ROWS_CONSTANTS: &[(&str, u32)] = &[("ROWS_WG", ROWS_WG as u32)];
/// One invocation per row, no barriers: the CPU adapters' backward (`Context::row_norm_backward`).
const NORM_BACKWARD_ROWS: Kernel<NormParams> = Kernel::new(
    Family::Norm,
    "norm_backward_rows",
    BACKWARD_SLOTS,
    ROWS_CONSTANTS,
    &["MODE", "W_DTYPE"],
);
const NORM_MODULATED_BACKWARD_ROWS: Kernel<NormParams> = Kernel::new(
    Family::Norm,
    "norm_modulated_backward_rows",
    BACKWARD_SLOTS,
    ROWS_CONSTANTS,
    &[],
);
pub(crate) const KERNELS: &[&KernelDef] = &[
    &NORM.def,
    &NORM_MODULATED.def,
    &NORM_BACKWARD.def,
    &NORM_MODULATED_BACKWARD.def,
    &NORM_BACKWARD_ROWS.def,
    &NORM_MODULATED_BACKWARD_ROWS.def,
];

/// The backward kernel and grid for `rows` rows: a workgroup per row, or on CPU adapters one
/// invocation per row.
fn backward_choice(
    rec: &Recorder,
    workgroups: &'static Kernel<NormParams>,
    rows_kernel: &'static Kernel<NormParams>,
    rows: usize,
) -> (&'static Kernel<NormParams>, [u32; 3]) {
    if rec.context().row_norm_backward() {
        (rows_kernel, grid(rows.div_ceil(ROWS_WG)))
    } else {
        (workgroups, grid(rows))
    }
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct NormParams {
    rows: u32,
    d: u32,
    x_rs: u32,
    y_rs: u32,
    x_offset: u32,
    y_offset: u32,
    eps: f32,
    group: u32,
    mod_rs: u32,
    shift_offset: u32,
    scale_offset: u32,
    _p0: u32,
}

impl NormParams {
    /// Contiguous (rows, d), no modulation.
    fn rows(rows: usize, d: usize, eps: f32) -> Self {
        NormParams {
            rows: rows as u32,
            d: d as u32,
            x_rs: d as u32,
            y_rs: d as u32,
            eps,
            group: 1,
            ..Zeroable::zeroed()
        }
    }
}

pub fn norm_into(
    rec: &mut Recorder,
    x: &Tensor,
    kind: NormKind,
    w: Option<&Tensor>,
    bias: Option<&Tensor>,
    eps: f32,
    y: &Tensor,
) -> Result<()> {
    const OP: &str = "norm";
    need_f32(OP, "x", x)?;
    need_f32(OP, "y", y)?;
    let d = x.cols();
    same_len(OP, x, y)?;
    let needs_w = kind != NormKind::LayerNormPlain;
    let needs_b = kind == NormKind::LayerNorm;
    for (name, t, needed) in [("weight", w, needs_w), ("bias", bias, needs_b)] {
        match (t, needed) {
            (Some(t), true) => {
                need_float(OP, name, t)?;
                if t.len() != d {
                    return Err(shape_err(
                        OP,
                        format!("{name} has {} elements, rows have {d}", t.len()),
                    ));
                }
            }
            (None, true) => return Err(shape_err(OP, format!("{kind:?} needs a {name}"))),
            _ => {}
        }
    }
    if let (Some(w), Some(bb)) = (w, bias) {
        if needs_b && w.dtype() != bb.dtype() {
            return Err(shape_err(OP, "weight and bias must share a dtype"));
        }
    }
    let rows = x.rows();
    let p = NormParams::rows(rows, d, eps);
    let wdt = w.map(|t| t.dtype()).unwrap_or(DType::F32);
    rec.dispatch(
        &NORM,
        &[("MODE", kind.mode() as f64), ("W_DTYPE", wdt.code() as f64)],
        &p,
        &[
            Arg::T(x),
            opt(w.filter(|_| needs_w)),
            opt(bias.filter(|_| needs_b)),
            Arg::T(y),
            Arg::Unused,
        ],
        grid(rows),
    )
}

/// Rows of adaLN modulation inside an f32 tensor: row g starts at `offset + g·row_stride`
/// (e.g. the rows of one integration step in a (B, steps, width) conditioning output).
#[derive(Clone, Copy, Debug)]
pub struct ModRows<'a> {
    pub tensor: &'a Tensor,
    pub offset: usize,
    pub row_stride: usize,
}

impl<'a> ModRows<'a> {
    /// Row g = row g of a contiguous (G, width) tensor.
    pub fn contiguous(t: &'a Tensor) -> Self {
        ModRows {
            tensor: t,
            offset: 0,
            row_stride: t.cols(),
        }
    }
}

/// adaLN: `y = LN(x)·(1 + scale) + shift` without affine weights, one modulation row per
/// `group` rows of x (e.g. the 16 action tokens of one environment). In modulation row g, shift
/// is at columns `shift_col..shift_col + D` and scale at `scale_col..scale_col + D`.
pub fn modulated_layer_norm(
    rec: &mut Recorder,
    x: &Tensor,
    modulation: ModRows<'_>,
    group: usize,
    shift_col: usize,
    scale_col: usize,
    eps: f32,
) -> Result<Tensor> {
    const OP: &str = "modulated_layer_norm";
    need_f32(OP, "x", x)?;
    need_f32(OP, "modulation", modulation.tensor)?;
    let (rows, d) = (x.rows(), x.cols());
    if group == 0 || rows % group != 0 {
        return Err(shape_err(
            OP,
            format!("{rows} rows are not whole groups of {group}"),
        ));
    }
    let groups = rows / group;
    let last =
        modulation.offset + (groups - 1) * modulation.row_stride + shift_col.max(scale_col) + d - 1;
    if last >= modulation.tensor.len() {
        return Err(shape_err(OP, format!("modulation {:?} does not hold {groups} rows of shift/scale at columns {shift_col}/{scale_col} (+{d}) from offset {} with stride {}", modulation.tensor.shape(), modulation.offset, modulation.row_stride)));
    }
    let y = rec.context().empty(x.shape(), DType::F32)?;
    let p = NormParams {
        group: group as u32,
        mod_rs: u32_of(OP, "modulation row stride", modulation.row_stride)?,
        shift_offset: u32_of(OP, "shift offset", modulation.offset + shift_col)?,
        scale_offset: u32_of(OP, "scale offset", modulation.offset + scale_col)?,
        ..NormParams::rows(rows, d, eps)
    };
    rec.dispatch(
        &NORM_MODULATED,
        &[],
        &p,
        &[
            Arg::T(x),
            Arg::Unused,
            Arg::Unused,
            Arg::T(&y),
            Arg::T(modulation.tensor),
        ],
        grid(rows),
    )?;
    Ok(y)
}

pub fn norm(
    rec: &mut Recorder,
    x: &Tensor,
    kind: NormKind,
    w: Option<&Tensor>,
    bias: Option<&Tensor>,
    eps: f32,
) -> Result<Tensor> {
    let y = rec.context().empty(x.shape(), DType::F32)?;
    norm_into(rec, x, kind, w, bias, eps, &y)?;
    Ok(y)
}

pub fn layer_norm(
    rec: &mut Recorder,
    x: &Tensor,
    w: &Tensor,
    bias: &Tensor,
    eps: f32,
) -> Result<Tensor> {
    norm(rec, x, NormKind::LayerNorm, Some(w), Some(bias), eps)
}

pub fn rms_norm(rec: &mut Recorder, x: &Tensor, w: &Tensor, eps: f32) -> Result<Tensor> {
    norm(rec, x, NormKind::T5Rms, Some(w), None, eps)
}

pub fn gemma_rms_norm(rec: &mut Recorder, x: &Tensor, w: &Tensor, eps: f32) -> Result<Tensor> {
    norm(rec, x, NormKind::GemmaRms, Some(w), None, eps)
}

/// Where the backward of a norm adds its parameter gradients.
#[derive(Clone, Copy, Debug, Default)]
pub struct NormGrads<'a> {
    /// (D): Σ over rows of dy ⊙ x̂ (Gemma RMS: the gradient of its offset weight, the same).
    pub dw: Option<&'a Tensor>,
    /// (D): Σ over rows of dy (LayerNorm).
    pub db: Option<&'a Tensor>,
}

fn backward_rows(
    rec: &mut Recorder,
    op: &'static str,
    x: &Tensor,
    dy: &Tensor,
) -> Result<(Tensor, Tensor)> {
    need_f32(op, "x", x)?;
    need_f32(op, "dy", dy)?;
    same_len(op, x, dy)?;
    let ctx = rec.context().clone();
    Ok((
        ctx.empty(x.shape(), DType::F32)?,
        ctx.empty(x.shape(), DType::F32)?,
    ))
}

/// The backward of [`norm`] over rows of x: returns dx, and adds the weight and bias gradients
/// to `grads`.
pub fn norm_backward(
    rec: &mut Recorder,
    x: &Tensor,
    kind: NormKind,
    w: Option<&Tensor>,
    eps: f32,
    dy: &Tensor,
    grads: NormGrads<'_>,
) -> Result<Tensor> {
    const OP: &str = "norm_backward";
    let (dx, gx) = backward_rows(rec, OP, x, dy)?;
    let needs_w = kind != NormKind::LayerNormPlain;
    if needs_w && w.is_none_or(|w| w.len() != x.cols()) {
        return Err(shape_err(
            OP,
            format!("{kind:?} needs a weight of {} elements", x.cols()),
        ));
    }
    let (rows, d) = (x.rows(), x.cols());
    let p = NormParams::rows(rows, d, eps);
    let wdt = w.map(|t| t.dtype()).unwrap_or(DType::F32);
    let (kernel, launch) = backward_choice(rec, &NORM_BACKWARD, &NORM_BACKWARD_ROWS, rows);
    rec.dispatch(
        kernel,
        &[("MODE", kind.mode() as f64), ("W_DTYPE", wdt.code() as f64)],
        &p,
        &[
            Arg::T(x),
            opt(w.filter(|_| needs_w)),
            Arg::Unused,
            Arg::T(&dx),
            Arg::Unused,
            Arg::T(dy),
            Arg::T(&gx),
        ],
        launch,
    )?;
    let sums = |rec: &mut Recorder, src: &Tensor, dst: Option<&Tensor>| -> Result<()> {
        let Some(dst) = dst else { return Ok(()) };
        if dst.len() != d {
            return Err(shape_err(
                OP,
                format!("a gradient of {} elements for rows of {d}", dst.len()),
            ));
        }
        super::matmul::row_group_sums_into(
            rec,
            View::shared(src, d),
            rows,
            d,
            1,
            View::shared(dst, d),
            true,
        )
    };
    sums(rec, &gx, grads.dw)?;
    sums(rec, dy, grads.db)?;
    Ok(dx)
}

/// The backward of [`modulated_layer_norm`]: returns dx, and adds the gradients of the shift
/// and scale rows to `dmod` (laid out as the modulation: row g at `offset + g·row_stride`,
/// shift at column `shift_col`, scale at `scale_col`).
#[allow(clippy::too_many_arguments)]
pub fn modulated_layer_norm_backward(
    rec: &mut Recorder,
    x: &Tensor,
    modulation: ModRows<'_>,
    group: usize,
    shift_col: usize,
    scale_col: usize,
    eps: f32,
    dy: &Tensor,
    dmod: ModRows<'_>,
) -> Result<Tensor> {
    const OP: &str = "modulated_layer_norm_backward";
    let (dx, gx) = backward_rows(rec, OP, x, dy)?;
    need_f32(OP, "modulation", modulation.tensor)?;
    need_f32(OP, "modulation gradient", dmod.tensor)?;
    let (rows, d) = (x.rows(), x.cols());
    if group == 0 || rows % group != 0 {
        return Err(shape_err(
            OP,
            format!("{rows} rows are not whole groups of {group}"),
        ));
    }
    let p = NormParams {
        group: group as u32,
        mod_rs: u32_of(OP, "modulation row stride", modulation.row_stride)?,
        shift_offset: u32_of(OP, "shift offset", modulation.offset + shift_col)?,
        scale_offset: u32_of(OP, "scale offset", modulation.offset + scale_col)?,
        ..NormParams::rows(rows, d, eps)
    };
    let (kernel, launch) = backward_choice(
        rec,
        &NORM_MODULATED_BACKWARD,
        &NORM_MODULATED_BACKWARD_ROWS,
        rows,
    );
    rec.dispatch(
        kernel,
        &[],
        &p,
        &[
            Arg::T(x),
            Arg::Unused,
            Arg::Unused,
            Arg::T(&dx),
            Arg::T(modulation.tensor),
            Arg::T(dy),
            Arg::T(&gx),
        ],
        launch,
    )?;
    let groups = rows / group;
    for (src, col) in [(dy, shift_col), (&gx, scale_col)] {
        let out = View {
            tensor: dmod.tensor,
            offset: dmod.offset + col,
            row_stride: dmod.row_stride,
            batch_stride: 0,
        };
        super::matmul::row_group_sums_into(rec, View::shared(src, d), rows, d, groups, out, true)?;
    }
    Ok(dx)
}

/// CPU twins in f64.
pub mod cpu {
    use super::NormKind;

    /// Twin of `ops::norm` over rows of length d.
    pub fn norm(
        x: &[f32],
        d: usize,
        kind: NormKind,
        w: Option<&[f32]>,
        b: Option<&[f32]>,
        eps: f32,
    ) -> Vec<f32> {
        let mut y = vec![0f32; x.len()];
        for (xr, yr) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)) {
            let n = d as f64;
            let centred = matches!(kind, NormKind::LayerNorm | NormKind::LayerNormPlain);
            let mean = if centred {
                xr.iter().map(|&v| v as f64).sum::<f64>() / n
            } else {
                0.0
            };
            let var = xr.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
            let inv = 1.0 / (var + eps as f64).sqrt();
            for j in 0..d {
                let mut v = (xr[j] as f64 - mean) * inv;
                match kind {
                    NormKind::LayerNorm => v = v * w.unwrap()[j] as f64 + b.unwrap()[j] as f64,
                    NormKind::T5Rms => v *= w.unwrap()[j] as f64,
                    NormKind::GemmaRms => v *= 1.0 + w.unwrap()[j] as f64,
                    NormKind::LayerNormPlain => {}
                }
                yr[j] = v as f32;
            }
        }
        y
    }

    /// Twin of `ops::modulated_layer_norm`.
    #[allow(clippy::too_many_arguments)]
    pub fn modulated_layer_norm(
        x: &[f32],
        d: usize,
        modulation: &[f32],
        mod_cols: usize,
        group: usize,
        shift_col: usize,
        scale_col: usize,
        eps: f32,
    ) -> Vec<f32> {
        let plain = norm(x, d, NormKind::LayerNormPlain, None, None, eps);
        plain
            .chunks_exact(d)
            .enumerate()
            .flat_map(|(r, row)| {
                let m = &modulation[(r / group) * mod_cols..(r / group + 1) * mod_cols];
                row.iter()
                    .enumerate()
                    .map(move |(j, &v)| {
                        (v as f64 * (1.0 + m[scale_col + j] as f64) + m[shift_col + j] as f64)
                            as f32
                    })
                    .collect::<Vec<_>>()
            })
            .collect()
    }

    /// Twin of `norm_backward`: (dx, Σ_rows dy ⊙ x̂, Σ_rows dy).
    pub fn norm_backward(
        x: &[f32],
        d: usize,
        kind: NormKind,
        w: Option<&[f32]>,
        eps: f32,
        dy: &[f32],
    ) -> (Vec<f32>, Vec<f64>, Vec<f64>) {
        let w_eff = |j: usize| -> f64 {
            match kind {
                NormKind::LayerNorm | NormKind::T5Rms => w.unwrap()[j] as f64,
                NormKind::GemmaRms => 1.0 + w.unwrap()[j] as f64,
                NormKind::LayerNormPlain => 1.0,
            }
        };
        let centred = matches!(kind, NormKind::LayerNorm | NormKind::LayerNormPlain);
        row_backward(x, d, centred, eps, dy, |_, j| w_eff(j))
    }

    /// The backward of one normalisation per row with effective weight `we(row, col)`.
    fn row_backward(
        x: &[f32],
        d: usize,
        centred: bool,
        eps: f32,
        dy: &[f32],
        we: impl Fn(usize, usize) -> f64,
    ) -> (Vec<f32>, Vec<f64>, Vec<f64>) {
        let n = d as f64;
        let mut dx = vec![0f32; x.len()];
        let (mut dw, mut db) = (vec![0f64; d], vec![0f64; d]);
        for (r, (xr, gr)) in x.chunks_exact(d).zip(dy.chunks_exact(d)).enumerate() {
            let mean = if centred {
                xr.iter().map(|&v| v as f64).sum::<f64>() / n
            } else {
                0.0
            };
            let var = xr.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
            let inv = 1.0 / (var + eps as f64).sqrt();
            let xh: Vec<f64> = xr.iter().map(|&v| (v as f64 - mean) * inv).collect();
            let dxh: Vec<f64> = (0..d).map(|j| gr[j] as f64 * we(r, j)).collect();
            let m1 = if centred {
                dxh.iter().sum::<f64>() / n
            } else {
                0.0
            };
            let m2 = dxh.iter().zip(&xh).map(|(a, b)| a * b).sum::<f64>() / n;
            for j in 0..d {
                dx[r * d + j] = (inv * (dxh[j] - m1 - xh[j] * m2)) as f32;
                dw[j] += gr[j] as f64 * xh[j];
                db[j] += gr[j] as f64;
            }
        }
        (dx, dw, db)
    }

    /// Twin of `modulated_layer_norm_backward`: (dx, d shift rows, d scale rows), the rows
    /// (groups, d).
    #[allow(clippy::too_many_arguments)]
    pub fn modulated_layer_norm_backward(
        x: &[f32],
        d: usize,
        modulation: &[f32],
        mod_cols: usize,
        group: usize,
        scale_col: usize,
        eps: f32,
        dy: &[f32],
    ) -> (Vec<f32>, Vec<f64>, Vec<f64>) {
        let we =
            |r: usize, j: usize| 1.0 + modulation[(r / group) * mod_cols + scale_col + j] as f64;
        let (dx, _, _) = row_backward(x, d, true, eps, dy, we);
        let groups = x.len() / d / group;
        let (mut dshift, mut dscale) = (vec![0f64; groups * d], vec![0f64; groups * d]);
        for (r, (xr, gr)) in x.chunks_exact(d).zip(dy.chunks_exact(d)).enumerate() {
            let (_, xh_sum, _) = row_backward(xr, d, true, eps, gr, |_, _| 1.0);
            for j in 0..d {
                dshift[(r / group) * d + j] += gr[j] as f64;
                dscale[(r / group) * d + j] += xh_sum[j];
            }
        }
        (dx, dshift, dscale)
    }
}
