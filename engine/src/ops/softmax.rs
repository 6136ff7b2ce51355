//! Row softmax over the last dimension of `scale · x` (shaders/softmax.wgsl).

use bytemuck::{Pod, Zeroable};

use super::{grid, need_f32, same_len};
use crate::error::Result;
use crate::kernels::{Family, Kernel, KernelDef, Slot::*};
use crate::recorder::{Arg, Recorder};
use crate::tensor::{DType, Tensor};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct SoftmaxParams {
    rows: u32,
    d: u32,
    scale: f32,
    _p0: u32,
}

const SOFTMAX: Kernel<SoftmaxParams> = Kernel::new(
    Family::Softmax,
    "softmax",
    &[Uniform, Read, ReadWrite],
    &[],
    &[],
);
const SOFTMAX_BACKWARD: Kernel<SoftmaxParams> = Kernel::new(
    Family::Softmax,
    "softmax_backward",
    &[Uniform, Read, Absent, Read, ReadWrite],
    &[],
    &[],
);
pub(crate) const KERNELS: &[&KernelDef] = &[&SOFTMAX.def, &SOFTMAX_BACKWARD.def];

/// Softmax over the last dimension of `scale · x`.
pub fn softmax_into(rec: &mut Recorder, x: &Tensor, scale: f32, y: &Tensor) -> Result<()> {
    need_f32("softmax", "x", x)?;
    need_f32("softmax", "y", y)?;
    same_len("softmax", x, y)?;
    let p = SoftmaxParams {
        rows: x.rows() as u32,
        d: x.cols() as u32,
        scale,
        _p0: 0,
    };
    rec.dispatch(&SOFTMAX, &[], &p, &[Arg::T(x), Arg::T(y)], grid(x.rows()))
}

pub fn softmax(rec: &mut Recorder, x: &Tensor, scale: f32) -> Result<Tensor> {
    let y = rec.context().empty(x.shape(), DType::F32)?;
    softmax_into(rec, x, scale, &y)?;
    Ok(y)
}

/// The backward of `y = softmax(scale·x)` given y and dy: `dx = scale·y ⊙ (dy − Σ dy ⊙ y)`.
pub fn softmax_backward(rec: &mut Recorder, y: &Tensor, dy: &Tensor, scale: f32) -> Result<Tensor> {
    const OP: &str = "softmax_backward";
    need_f32(OP, "y", y)?;
    need_f32(OP, "dy", dy)?;
    same_len(OP, y, dy)?;
    let dx = rec.context().empty(y.shape(), DType::F32)?;
    let p = SoftmaxParams {
        rows: y.rows() as u32,
        d: y.cols() as u32,
        scale,
        _p0: 0,
    };
    rec.dispatch(
        &SOFTMAX_BACKWARD,
        &[],
        &p,
        &[Arg::T(y), Arg::Unused, Arg::T(dy), Arg::T(&dx)],
        grid(y.rows()),
    )?;
    Ok(dx)
}

/// CPU twins in f64.
pub mod cpu {
    pub fn softmax(x: &[f32], d: usize, scale: f32) -> Vec<f32> {
        let mut y = vec![0f32; x.len()];
        for (xr, yr) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)) {
            let s: Vec<f64> = xr.iter().map(|&v| scale as f64 * v as f64).collect();
            let mx = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = s.iter().map(|&v| (v - mx).exp()).collect();
            let z: f64 = e.iter().sum();
            for (o, ev) in yr.iter_mut().zip(e) {
                *o = (ev / z) as f32;
            }
        }
        y
    }

    /// Twin of `softmax_backward`.
    pub fn softmax_backward(y: &[f32], dy: &[f32], d: usize, scale: f32) -> Vec<f32> {
        y.chunks_exact(d)
            .zip(dy.chunks_exact(d))
            .flat_map(|(yr, gr)| {
                let dot: f64 = yr.iter().zip(gr).map(|(a, b)| *a as f64 * *b as f64).sum();
                yr.iter()
                    .zip(gr)
                    .map(move |(y, g)| (scale as f64 * *y as f64 * (*g as f64 - dot)) as f32)
            })
            .collect()
    }
}
