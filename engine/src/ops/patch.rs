//! Non-overlapping patch embedding (shaders/patch.wgsl): im2col, then an NT matmul against
//! the Conv2d weight viewed as (D, C·p·p).

use bytemuck::{Pod, Zeroable};

use super::{grid, linear, need_f32, Epilogue};
use crate::error::{shape_err, Result};
use crate::kernels::{Family, Kernel, KernelDef, Slot::*};
use crate::recorder::{Arg, Recorder};
use crate::tensor::{DType, Tensor};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct PatchParams {
    batch: u32,
    c: u32,
    h: u32,
    w: u32,
    p: u32,
    gh: u32,
    gw: u32,
    _p0: u32,
}

/// Invocations per workgroup, one output element each (`override WG`).
const WG: usize = 256;
const IM2COL: Kernel<PatchParams> = Kernel::new(
    Family::Patch,
    "im2col",
    &[Uniform, Read, ReadWrite],
    &[],
    &["WG"],
);
pub(crate) const KERNELS: &[&KernelDef] = &[&IM2COL.def];

/// img (B, C, H, W) → patches (B, (H/p)·(W/p), C·p·p), row-major over the patch grid.
pub fn im2col(rec: &mut Recorder, img: &Tensor, patch: usize) -> Result<Tensor> {
    need_f32("im2col", "image", img)?;
    let (bt, c, h, w) = match img.shape() {
        [b, c, h, w] => (*b, *c, *h, *w),
        s => {
            return Err(shape_err(
                "im2col",
                format!("image must be (B, C, H, W), got {s:?}"),
            ))
        }
    };
    if patch == 0 || h % patch != 0 || w % patch != 0 {
        return Err(shape_err(
            "im2col",
            format!("image size {h}x{w} is not divisible by the patch size {patch}"),
        ));
    }
    let (gh, gw) = (h / patch, w / patch);
    let y = rec
        .context()
        .empty(&[bt, gh * gw, c * patch * patch], DType::F32)?;
    let p = PatchParams {
        batch: bt as u32,
        c: c as u32,
        h: h as u32,
        w: w as u32,
        p: patch as u32,
        gh: gh as u32,
        gw: gw as u32,
        _p0: 0,
    };
    rec.dispatch(
        &IM2COL,
        &[("WG", WG as f64)],
        &p,
        &[Arg::T(img), Arg::T(&y)],
        grid(y.len().div_ceil(WG)),
    )?;
    Ok(y)
}

/// Conv2d patch embedding (kernel = stride = p): img (B, C, H, W), weight (D, C, p, p), bias (D)
/// → (B, N, D) = im2col(img) · weight.view(D, C·p·p)ᵀ + bias.
pub fn patch_embed(
    rec: &mut Recorder,
    img: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
) -> Result<Tensor> {
    let (d, c, p) = match weight.shape() {
        [d, c, p, q] if p == q => (*d, *c, *p),
        s => {
            return Err(shape_err(
                "patch_embed",
                format!("weight must be (D, C, p, p), got {s:?}"),
            ))
        }
    };
    if img.shape().get(1) != Some(&c) {
        return Err(shape_err(
            "patch_embed",
            format!(
                "image {:?} has the wrong channel count for weight {:?}",
                img.shape(),
                weight.shape()
            ),
        ));
    }
    let cols = im2col(rec, img, p)?;
    let w2 = weight.reshape(&[d, c * p * p])?;
    linear(rec, &cols, &w2, bias, Epilogue::default())
}

/// CPU twin.
pub mod cpu {
    /// img (B, C, H, W) → (B, (H/p)(W/p), C·p·p).
    pub fn im2col(img: &[f32], b: usize, c: usize, h: usize, w: usize, p: usize) -> Vec<f32> {
        let (gh, gw) = (h / p, w / p);
        let mut y = Vec::with_capacity(img.len());
        for bi in 0..b {
            for gy in 0..gh {
                for gx in 0..gw {
                    for ci in 0..c {
                        for ky in 0..p {
                            for kx in 0..p {
                                y.push(img[((bi * c + ci) * h + gy * p + ky) * w + gx * p + kx]);
                            }
                        }
                    }
                }
            }
        }
        y
    }
}
