//! Losses (shaders/loss.wgsl), value and gradient in one dispatch.

use bytemuck::{Pod, Zeroable};

use super::{need_f32, same_len};
use crate::error::{shape_err, Result};
use crate::kernels::{Family, Kernel, KernelDef, Slot::*};
use crate::recorder::{Arg, Recorder};
use crate::tensor::{DType, Tensor};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct LossParams {
    n: u32,
    inv_denom: f32,
    _p0: u32,
    _p1: u32,
}

const MSE_WEIGHTED: Kernel<LossParams> = Kernel::new(
    Family::Loss,
    "mse_weighted",
    &[Uniform, Read, Read, Read, ReadWrite, ReadWrite],
    &[],
    &[],
);
pub(crate) const KERNELS: &[&KernelDef] = &[&MSE_WEIGHTED.def];

/// The weighted mean squared error `Σ w (v − u)² / Σ w` and its gradient with respect to v:
/// returns (loss (1,), dv (v's shape)). `weights` (0 for padding) decide what the mean is over;
/// `denom` is Σ w (known to the caller, who built the weights).
pub fn mse_weighted(
    rec: &mut Recorder,
    v: &Tensor,
    target: &Tensor,
    weights: &Tensor,
    denom: f64,
) -> Result<(Tensor, Tensor)> {
    const OP: &str = "mse_weighted";
    for (name, t) in [("v", v), ("target", target), ("weights", weights)] {
        need_f32(OP, name, t)?;
        same_len(OP, t, v)?;
    }
    if denom.is_nan() || denom <= 0.0 {
        return Err(shape_err(
            OP,
            format!("the weights sum to {denom}; nothing to average"),
        ));
    }
    let ctx = rec.context().clone();
    let loss = ctx.empty(&[1], DType::F32)?;
    let dv = ctx.empty(v.shape(), DType::F32)?;
    let p = LossParams {
        n: super::u32_of(OP, "elements", v.len())?,
        inv_denom: (1.0 / denom) as f32,
        ..Zeroable::zeroed()
    };
    rec.dispatch(
        &MSE_WEIGHTED,
        &[],
        &p,
        &[
            Arg::T(v),
            Arg::T(target),
            Arg::T(weights),
            Arg::T(&dv),
            Arg::T(&loss),
        ],
        [1, 1, 1],
    )?;
    Ok((loss, dv))
}

/// CPU twin in f64: (loss, dv).
pub mod cpu {
    pub fn mse_weighted(v: &[f32], u: &[f32], w: &[f32], denom: f64) -> (f64, Vec<f32>) {
        let mut loss = 0.0;
        let dv = v
            .iter()
            .zip(u)
            .zip(w)
            .map(|((&v, &u), &w)| {
                let e = v as f64 - u as f64;
                loss += w as f64 * e * e;
                (2.0 * w as f64 * e / denom) as f32
            })
            .collect();
        (loss / denom, dv)
    }
}
