//! Row normalisations (shaders/norm.wgsl): PyTorch LayerNorm, T5 RMSNorm, Gemma RMSNorm,
//! LayerNorm without affine parameters, and adaLN (the modulated LayerNorm of the expert).

use bytemuck::{Pod, Zeroable};

use super::{grid, need_f32, need_float, opt, same_len, u32_of};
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
pub(crate) const KERNELS: &[&KernelDef] = &[&NORM.def, &NORM_MODULATED.def];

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
}
