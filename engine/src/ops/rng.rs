//! Counter-based standard normal noise (shaders/rng.wgsl): Philox4x32-10 and a Box-Muller
//! transform, bit-identical to its CPU twin [`crate::rng::normal`].

use bytemuck::{Pod, Zeroable};

use super::{grid, need_f32, scale, u32_of};
use crate::error::Result;
use crate::kernels::{Family, Kernel, KernelDef, Slot::*};
use crate::recorder::{Arg, Recorder};
use crate::tensor::{DType, Tensor};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct RngParams {
    n: u32,
    offset_lo: u32,
    offset_hi: u32,
    zero: u32,
    seed_lo: u32,
    seed_hi: u32,
    stream_lo: u32,
    stream_hi: u32,
}

/// Philox blocks (four values each) per workgroup (`override WG`).
const WG: usize = 64;
const NORMAL: Kernel<RngParams> =
    Kernel::new(Family::Rng, "normal", &[Uniform, ReadWrite], &[], &["WG"]);
pub(crate) const KERNELS: &[&KernelDef] = &[&NORMAL.def];

/// Standard normal noise, elements `[offset, offset + n)` of the stream `(seed, stream)`;
/// bit-identical to [`crate::rng::normal`].
pub fn normal_into(
    rec: &mut Recorder,
    seed: u64,
    stream: u64,
    offset: u64,
    y: &Tensor,
) -> Result<()> {
    need_f32("normal", "y", y)?;
    let n = y.len();
    let p = RngParams {
        n: u32_of("normal", "elements", n)?,
        offset_lo: offset as u32,
        offset_hi: (offset >> 32) as u32,
        zero: 0,
        seed_lo: seed as u32,
        seed_hi: (seed >> 32) as u32,
        stream_lo: stream as u32,
        stream_hi: (stream >> 32) as u32,
    };
    let blocks = ((offset & 3) as usize + n).div_ceil(4);
    rec.dispatch(
        &NORMAL,
        &[("WG", WG as f64)],
        &p,
        &[Arg::T(y)],
        grid(blocks.div_ceil(WG)),
    )
}

/// Random weights `std · N(0, 1)` of stream `(seed, stream)` (initialisations for benchmarks).
pub fn randn(
    rec: &mut Recorder,
    shape: &[usize],
    seed: u64,
    stream: u64,
    std: f32,
) -> Result<Tensor> {
    let n = normal(rec, shape, seed, stream, 0)?;
    scale(rec, &n, std, 0.0)
}

pub fn normal(
    rec: &mut Recorder,
    shape: &[usize],
    seed: u64,
    stream: u64,
    offset: u64,
) -> Result<Tensor> {
    let y = rec.context().empty(shape, DType::F32)?;
    normal_into(rec, seed, stream, offset, &y)?;
    Ok(y)
}
