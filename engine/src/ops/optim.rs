//! Optimiser steps on the device (shaders/optim.wgsl): the global gradient norm with its
//! clipping factor, and AdamW. Parameters, gradients and moments never leave the device, and
//! the clipping factor is read by the update from a device buffer, so a whole optimiser step
//! records into one submit.

use bytemuck::{Pod, Zeroable};

use super::{grid, need_f32, same_len, u32_of};
use crate::error::{shape_err, Result};
use crate::kernels::{Family, Kernel, KernelDef, Slot::*};
use crate::recorder::{Arg, Recorder};
use crate::tensor::{DType, Tensor};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct OptimParams {
    n: u32,
    slot: u32,
    count: u32,
    max_norm: f32,
    lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    wd: f32,
    bc1: f32,
    bc2: f32,
    _p0: u32,
}

/// Invocations per workgroup (`const WG`) and elements per sum-of-squares workgroup (`CHUNK`:
/// 32 per invocation; at 1,024 the tree barriers made `sumsq` 7% of a ParaVLA-mini training
/// step on lavapipe, at 8,192 under 2%, docs/performance.md).
const WG: usize = 256;
const CHUNK: usize = 8192;
const CONSTANTS: &[(&str, u32)] = &[("WG", WG as u32), ("CHUNK", CHUNK as u32)];

const SUMSQ: Kernel<OptimParams> = Kernel::new(
    Family::Optim,
    "sumsq",
    &[Uniform, Read, ReadWrite],
    CONSTANTS,
    &[],
);
const CLIP: Kernel<OptimParams> = Kernel::new(
    Family::Optim,
    "clip",
    &[Uniform, Absent, ReadWrite, ReadWrite],
    CONSTANTS,
    &[],
);
const ADAMW: Kernel<OptimParams> = Kernel::new(
    Family::Optim,
    "adamw",
    &[
        Uniform, Read, Absent, Absent, ReadWrite, ReadWrite, ReadWrite, Read,
    ],
    CONSTANTS,
    &[],
);
pub(crate) const KERNELS: &[&KernelDef] = &[&SUMSQ.def, &CLIP.def, &ADAMW.def];

/// The global L2 norm of every gradient and the clipping factor `min(1, max_norm/(norm + 1e-6))`,
/// computed on the device: returns a (2,) tensor `[norm, factor]`.
pub fn clip_factor(rec: &mut Recorder, grads: &[&Tensor], max_norm: f32) -> Result<Tensor> {
    const OP: &str = "clip_factor";
    let chunks: Vec<usize> = grads.iter().map(|g| g.len().div_ceil(CHUNK)).collect();
    let count: usize = chunks.iter().sum();
    let ctx = rec.context().clone();
    let partial = ctx.empty(&[count.max(1)], DType::F32)?;
    let coef = ctx.empty(&[2], DType::F32)?;
    let mut slot = 0;
    for (g, &c) in grads.iter().zip(&chunks) {
        need_f32(OP, "gradient", g)?;
        let p = OptimParams {
            n: u32_of(OP, "elements", g.len())?,
            slot: slot as u32,
            ..Zeroable::zeroed()
        };
        rec.dispatch(&SUMSQ, &[], &p, &[Arg::T(g), Arg::T(&partial)], grid(c))?;
        slot += c;
    }
    let p = OptimParams {
        count: u32_of(OP, "partial sums", count)?,
        max_norm,
        ..Zeroable::zeroed()
    };
    rec.dispatch(
        &CLIP,
        &[],
        &p,
        &[Arg::Unused, Arg::T(&partial), Arg::T(&coef)],
        [1, 1, 1],
    )?;
    Ok(coef)
}

/// AdamW's hyper-parameters (torch.optim.AdamW's names and meaning).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamW {
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    pub weight_decay: f32,
}

/// One AdamW update of `param` from `grad` scaled by the clipping factor `coef[1]`
/// ([`clip_factor`]), moments `m` and `v` (zeros before the first step), at learning rate `lr`
/// and step `step` ≥ 1 (for the bias corrections).
#[allow(clippy::too_many_arguments)]
pub fn adamw_step(
    rec: &mut Recorder,
    param: &Tensor,
    grad: &Tensor,
    m: &Tensor,
    v: &Tensor,
    coef: &Tensor,
    opt: &AdamW,
    lr: f32,
    step: u64,
) -> Result<()> {
    const OP: &str = "adamw";
    for (name, t) in [("param", param), ("grad", grad), ("m", m), ("v", v)] {
        need_f32(OP, name, t)?;
        same_len(OP, param, t)?;
    }
    if step == 0 || coef.len() != 2 {
        return Err(shape_err(OP, "steps count from 1; coef is (norm, factor)"));
    }
    let p = OptimParams {
        n: u32_of(OP, "elements", param.len())?,
        lr,
        beta1: opt.beta1,
        beta2: opt.beta2,
        eps: opt.eps,
        wd: opt.weight_decay,
        bc1: (1.0 - (opt.beta1 as f64).powi(step.min(i32::MAX as u64) as i32)) as f32,
        bc2: (1.0 - (opt.beta2 as f64).powi(step.min(i32::MAX as u64) as i32)) as f32,
        ..Zeroable::zeroed()
    };
    rec.dispatch(
        &ADAMW,
        &[],
        &p,
        &[
            Arg::T(grad),
            Arg::Unused,
            Arg::Unused,
            Arg::T(param),
            Arg::T(m),
            Arg::T(v),
            Arg::T(coef),
        ],
        grid(param.len().div_ceil(WG)),
    )
}

/// CPU twins in f64.
pub mod cpu {
    use super::AdamW;

    /// (global norm, clipping factor).
    pub fn clip_factor(grads: &[&[f32]], max_norm: f32) -> (f64, f64) {
        let norm = grads
            .iter()
            .flat_map(|g| g.iter())
            .map(|&g| g as f64 * g as f64)
            .sum::<f64>()
            .sqrt();
        (norm, (max_norm as f64 / (norm + 1e-6)).min(1.0))
    }

    /// One AdamW step in place (torch.optim.AdamW).
    #[allow(clippy::too_many_arguments)]
    pub fn adamw_step(
        p: &mut [f64],
        g: &[f32],
        m: &mut [f64],
        v: &mut [f64],
        factor: f64,
        opt: &AdamW,
        lr: f64,
        step: u64,
    ) {
        let (b1, b2) = (opt.beta1 as f64, opt.beta2 as f64);
        let bc1 = 1.0 - b1.powi(step as i32);
        let bc2 = 1.0 - b2.powi(step as i32);
        for i in 0..p.len() {
            let g = g[i] as f64 * factor;
            m[i] = b1 * m[i] + (1.0 - b1) * g;
            v[i] = b2 * v[i] + (1.0 - b2) * g * g;
            p[i] *= 1.0 - lr * opt.weight_decay as f64;
            p[i] -= lr / bc1 * m[i] / (v[i].sqrt() / bc2.sqrt() + opt.eps as f64);
        }
    }
}
