//! Strided 4-D copies (shaders/layout.wgsl): transpose, slice and concatenation are all one
//! kernel over permuted strides and offsets.

use bytemuck::{Pod, Zeroable};

use super::{grid, need_f32, u32_of};
use crate::error::{shape_err, Result};
use crate::kernels::{Family, Kernel, KernelDef, Slot::*};
use crate::recorder::{Arg, Recorder};
use crate::tensor::numel;
use crate::tensor::{DType, Tensor};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct CopyParams {
    s: [u32; 4],
    x_st: [u32; 4],
    y_st: [u32; 4],
    x_offset: u32,
    y_offset: u32,
    n: u32,
    _p0: u32,
}

/// Invocations per workgroup, one element each (`override WG`).
const WG: usize = 256;
const COPY_STRIDED: Kernel<CopyParams> = Kernel::new(
    Family::Layout,
    "copy_strided",
    &[Uniform, Read, ReadWrite],
    &[],
    &["WG"],
);
pub(crate) const KERNELS: &[&KernelDef] = &[&COPY_STRIDED.def];

/// A 4-D strided view: `offset + Σ i_d·strides_d`.
#[derive(Clone, Copy, Debug)]
pub struct Strided {
    pub offset: usize,
    pub strides: [usize; 4],
}

fn contiguous_strides(shape: &[usize; 4]) -> [usize; 4] {
    [
        shape[1] * shape[2] * shape[3],
        shape[2] * shape[3],
        shape[3],
        1,
    ]
}

fn as4(shape: &[usize]) -> Result<[usize; 4]> {
    if shape.len() > 4 {
        return Err(shape_err(
            "layout",
            format!("rank {} > 4 ({shape:?})", shape.len()),
        ));
    }
    let mut s = [1usize; 4];
    s[4 - shape.len()..].copy_from_slice(shape);
    Ok(s)
}

fn strided_last(v: &Strided, shape: &[usize; 4]) -> usize {
    v.offset + (0..4).map(|d| (shape[d] - 1) * v.strides[d]).sum::<usize>()
}

/// Copies a strided 4-D view of x into a strided 4-D view of y.
pub fn copy_strided_into(
    rec: &mut Recorder,
    x: &Tensor,
    xv: Strided,
    y: &Tensor,
    yv: Strided,
    shape: [usize; 4],
) -> Result<()> {
    need_f32("copy", "x", x)?;
    need_f32("copy", "y", y)?;
    let n = numel(&shape);
    if n == 0 {
        return Ok(());
    }
    if strided_last(&xv, &shape) >= x.len() || strided_last(&yv, &shape) >= y.len() {
        return Err(shape_err(
            "copy",
            format!(
                "view {shape:?} out of range of {:?} or {:?}",
                x.shape(),
                y.shape()
            ),
        ));
    }
    let c = |v: [usize; 4]| v.map(|e| e as u32);
    let p = CopyParams {
        s: c(shape),
        x_st: c(xv.strides),
        y_st: c(yv.strides),
        x_offset: xv.offset as u32,
        y_offset: yv.offset as u32,
        n: u32_of("copy", "elements", n)?,
        _p0: 0,
    };
    rec.dispatch(
        &COPY_STRIDED,
        &[("WG", WG as f64)],
        &p,
        &[Arg::T(x), Arg::T(y)],
        grid(n.div_ceil(WG)),
    )
}

/// Permutes the dimensions (rank ≤ 4): `y.shape[i] = x.shape[perm[i]]`.
pub fn transpose(rec: &mut Recorder, x: &Tensor, perm: &[usize]) -> Result<Tensor> {
    let r = x.shape().len();
    let mut seen = vec![false; r];
    if perm.len() != r
        || perm
            .iter()
            .any(|&p| p >= r || std::mem::replace(&mut seen[p], true))
    {
        return Err(shape_err(
            "transpose",
            format!("{perm:?} is not a permutation of {r} dimensions"),
        ));
    }
    let out_shape: Vec<usize> = perm.iter().map(|&p| x.shape()[p]).collect();
    let y = rec.context().empty(&out_shape, DType::F32)?;
    // strides of x in its own rank, then picked in output order and padded to 4-D
    let xs = as4(x.shape())?;
    let xst4 = contiguous_strides(&xs);
    let xst = &xst4[4 - r..];
    let mut in_st = [0usize; 4];
    for (i, &p) in perm.iter().enumerate() {
        in_st[4 - r + i] = xst[p];
    }
    let shape4 = as4(&out_shape)?;
    copy_strided_into(
        rec,
        x,
        Strided {
            offset: 0,
            strides: in_st,
        },
        &y,
        Strided {
            offset: 0,
            strides: contiguous_strides(&shape4),
        },
        shape4,
    )?;
    Ok(y)
}

/// `x[.., start..start+len, ..]` along `dim`.
pub fn slice(
    rec: &mut Recorder,
    x: &Tensor,
    dim: usize,
    start: usize,
    len: usize,
) -> Result<Tensor> {
    let shape = x.shape();
    if dim >= shape.len() || start + len > shape[dim] {
        return Err(shape_err(
            "slice",
            format!("[{start}, {}) along dim {dim} of {shape:?}", start + len),
        ));
    }
    let mut out = shape.to_vec();
    out[dim] = len;
    let y = rec.context().empty(&out, DType::F32)?;
    let pad = 4 - shape.len();
    let xst = contiguous_strides(&as4(shape)?);
    let o4 = as4(&out)?;
    copy_strided_into(
        rec,
        x,
        Strided {
            offset: start * xst[dim + pad],
            strides: xst,
        },
        &y,
        Strided {
            offset: 0,
            strides: contiguous_strides(&o4),
        },
        o4,
    )?;
    Ok(y)
}

/// Concatenation along `dim` (same rank, equal other dimensions).
pub fn concat(rec: &mut Recorder, xs: &[&Tensor], dim: usize) -> Result<Tensor> {
    let first = xs.first().ok_or_else(|| shape_err("concat", "no inputs"))?;
    let rank = first.shape().len();
    if dim >= rank {
        return Err(shape_err("concat", format!("dim {dim} of rank {rank}")));
    }
    let mut out = first.shape().to_vec();
    out[dim] = 0;
    for (i, x) in xs.iter().enumerate() {
        let s = x.shape();
        if s.len() != rank || (0..rank).any(|d| d != dim && s[d] != first.shape()[d]) {
            return Err(shape_err(
                "concat",
                format!(
                    "input {i} {s:?} does not match {:?} outside dim {dim}",
                    first.shape()
                ),
            ));
        }
        out[dim] += s[dim];
    }
    let y = rec.context().empty(&out, DType::F32)?;
    let pad = 4 - rank;
    let yst = contiguous_strides(&as4(&out)?);
    let mut at = 0;
    for x in xs {
        let s4 = as4(x.shape())?;
        copy_strided_into(
            rec,
            x,
            Strided {
                offset: 0,
                strides: contiguous_strides(&s4),
            },
            &y,
            Strided {
                offset: at * yst[dim + pad],
                strides: yst,
            },
            s4,
        )?;
        at += x.shape()[dim];
    }
    Ok(y)
}

/// CPU twins.
pub mod cpu {
    fn strides(shape: &[usize]) -> Vec<usize> {
        let mut s = vec![1; shape.len()];
        for d in (0..shape.len().saturating_sub(1)).rev() {
            s[d] = s[d + 1] * shape[d + 1];
        }
        s
    }

    fn unravel(mut i: usize, shape: &[usize]) -> Vec<usize> {
        let mut idx = vec![0; shape.len()];
        for d in (0..shape.len()).rev() {
            idx[d] = i % shape[d];
            i /= shape[d];
        }
        idx
    }

    pub fn transpose(x: &[f32], shape: &[usize], perm: &[usize]) -> Vec<f32> {
        let out: Vec<usize> = perm.iter().map(|&p| shape[p]).collect();
        let xs = strides(shape);
        (0..x.len())
            .map(|i| {
                let o = unravel(i, &out);
                x[(0..perm.len()).map(|d| o[d] * xs[perm[d]]).sum::<usize>()]
            })
            .collect()
    }

    pub fn slice(x: &[f32], shape: &[usize], dim: usize, start: usize, len: usize) -> Vec<f32> {
        let mut out = shape.to_vec();
        out[dim] = len;
        let xs = strides(shape);
        (0..out.iter().product())
            .map(|i| {
                let mut o = unravel(i, &out);
                o[dim] += start;
                x[o.iter().zip(&xs).map(|(a, b)| a * b).sum::<usize>()]
            })
            .collect()
    }

    pub fn concat(xs: &[(&[f32], &[usize])], dim: usize) -> Vec<f32> {
        let mut out = xs[0].1.to_vec();
        out[dim] = xs.iter().map(|(_, s)| s[dim]).sum();
        (0..out.iter().product())
            .map(|i| {
                let mut o = unravel(i, &out);
                let mut which = 0;
                while o[dim] >= xs[which].1[dim] {
                    o[dim] -= xs[which].1[dim];
                    which += 1;
                }
                let (data, shape) = xs[which];
                data[o
                    .iter()
                    .zip(strides(shape))
                    .map(|(a, b)| a * b)
                    .sum::<usize>()]
            })
            .collect()
    }
}
