//! Rotary position embedding (shaders/rope.wgsl), in place on token rows: the half-split
//! rotation of lerobot's SmolVLA `apply_rope` (and HF Llama's `rotate_half`), with the angles
//! of each row's position tabulated on the host ([`rope_table`]).

use bytemuck::{Pod, Zeroable};

use super::{grid, need_f32, u32_of};
use crate::error::{shape_err, Result};
use crate::kernels::{Family, Kernel, KernelDef, Slot::*};
use crate::recorder::{Arg, Recorder};
use crate::tensor::Tensor;

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct RopeParams {
    rows: u32,
    heads: u32,
    hd: u32,
    offset: u32,
    rs: u32,
    _pad: [u32; 3],
}

/// Invocations per workgroup (`override WG`).
const WG: usize = 256;

// binding:                       table  x
const SLOTS: &[crate::kernels::Slot] = &[Uniform, Read, ReadWrite];
const ROPE: Kernel<RopeParams> = Kernel::new(Family::Rope, "rope", SLOTS, &[], &["WG", "INVERSE"]);
pub(crate) const KERNELS: &[&KernelDef] = &[&ROPE.def];

/// The angles' table of [`rope`] for `positions` (one per row): per row, cos θ_i then sin θ_i
/// for i < hd/2, θ_i = p / max_wavelength^(2i/hd). The angle is formed in f32 as lerobot's
/// `apply_rope` forms it (f32 exponents, power and division), its cosine and sine in f64.
pub fn rope_table(positions: &[i64], hd: usize, max_wavelength: f32) -> Vec<f32> {
    let half = hd / 2;
    let timescale: Vec<f32> = (0..half)
        .map(|i| max_wavelength.powf((2.0 / hd as f32) * i as f32))
        .collect();
    let mut t = Vec::with_capacity(positions.len() * hd);
    for &p in positions {
        let angles: Vec<f64> = timescale.iter().map(|&s| (p as f32 / s) as f64).collect();
        t.extend(angles.iter().map(|a| a.cos() as f32));
        t.extend(angles.iter().map(|a| a.sin() as f32));
    }
    t
}

/// Rotates, in place, `heads` heads of `hd` values starting at column `offset` of every row of
/// `x` (rows of `row_stride` values, e.g. the Q and K heads of a fused QKV projection) by the
/// angles of `table` (rows, hd) ([`rope_table`]).
pub fn rope(
    rec: &mut Recorder,
    x: &Tensor,
    table: &Tensor,
    heads: usize,
    hd: usize,
    offset: usize,
    row_stride: usize,
) -> Result<()> {
    record(rec, x, table, heads, hd, offset, row_stride, false)
}

/// The backward of [`rope`], in place on the gradient: the rotation by −θ (its transpose).
pub fn rope_backward(
    rec: &mut Recorder,
    grad: &Tensor,
    table: &Tensor,
    heads: usize,
    hd: usize,
    offset: usize,
    row_stride: usize,
) -> Result<()> {
    record(rec, grad, table, heads, hd, offset, row_stride, true)
}

#[allow(clippy::too_many_arguments)]
fn record(
    rec: &mut Recorder,
    x: &Tensor,
    table: &Tensor,
    heads: usize,
    hd: usize,
    offset: usize,
    row_stride: usize,
    inverse: bool,
) -> Result<()> {
    const OP: &str = "rope";
    need_f32(OP, "x", x)?;
    need_f32(OP, "table", table)?;
    if hd == 0 || hd % 2 != 0 {
        return Err(shape_err(OP, format!("head_dim {hd} is not even")));
    }
    if row_stride == 0 || x.len() % row_stride != 0 || offset + heads * hd > row_stride {
        return Err(shape_err(
            OP,
            format!(
                "{heads} heads of {hd} at column {offset} do not fit rows of {row_stride} in {:?}",
                x.shape()
            ),
        ));
    }
    let rows = x.len() / row_stride;
    if table.len() != rows * hd {
        return Err(shape_err(
            OP,
            format!(
                "table {:?} is not ({rows}, {hd}) (one row per token row)",
                table.shape()
            ),
        ));
    }
    let n = rows * heads * (hd / 2);
    let p = RopeParams {
        rows: u32_of(OP, "rows", rows)?,
        heads: heads as u32,
        hd: hd as u32,
        offset: u32_of(OP, "offset", offset)?,
        rs: u32_of(OP, "row stride", row_stride)?,
        _pad: [0; 3],
    };
    u32_of(OP, "elements", n)?;
    rec.dispatch(
        &ROPE,
        &[("WG", WG as f64), ("INVERSE", super::flag(inverse))],
        &p,
        &[Arg::T(table), Arg::T(x)],
        grid(n.div_ceil(WG)),
    )
}

/// CPU twin in f64.
pub mod cpu {
    /// Twin of [`super::rope`] (`inverse`: of [`super::rope_backward`]): the rotated copy of
    /// `x`.
    pub fn rope(
        x: &[f32],
        table: &[f32],
        heads: usize,
        hd: usize,
        offset: usize,
        row_stride: usize,
        inverse: bool,
    ) -> Vec<f32> {
        let sign = if inverse { -1.0 } else { 1.0 };
        let half = hd / 2;
        let mut y = x.to_vec();
        for r in 0..x.len() / row_stride {
            for h in 0..heads {
                let base = r * row_stride + offset + h * hd;
                for i in 0..half {
                    let (c, s) = (
                        table[r * hd + i] as f64,
                        sign * table[r * hd + half + i] as f64,
                    );
                    let (x1, x2) = (x[base + i] as f64, x[base + half + i] as f64);
                    y[base + i] = (x1 * c - x2 * s) as f32;
                    y[base + half + i] = (x2 * c + x1 * s) as f32;
                }
            }
        }
        y
    }
}
