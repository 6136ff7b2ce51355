//! Image preprocessing (shaders/image.wgsl): separable resampling of RGB8 frames with
//! precomputed taps, then `(x/255 − mean)/std`, written channel-first.

use bytemuck::{Pod, Zeroable};

use super::grid;
use crate::error::{shape_err, Result};
use crate::kernels::{Family, Kernel, KernelDef, Slot::*};
use crate::recorder::{Arg, Recorder};
use crate::tensor::{DType, Tensor};

/// A resampling taps table on the device: for each of `out` output indices, `k` pairs
/// (input index, weight); unused pairs have weight 0.
#[derive(Clone, Debug)]
pub struct Taps {
    pub out: usize,
    pub k: usize,
    pub table: Tensor,
}

/// Packs taps `[(index, weight)]` per output into `k`-wide pairs (k = the widest row, at least
/// `min_k`).
pub fn pack_taps(taps: &[Vec<(usize, f64)>], min_k: usize) -> (usize, Vec<f32>) {
    let k = taps
        .iter()
        .map(Vec::len)
        .max()
        .unwrap_or(1)
        .max(min_k)
        .max(1);
    let mut data = vec![0f32; taps.len() * k * 2];
    for (o, row) in taps.iter().enumerate() {
        for (j, &(i, w)) in row.iter().enumerate() {
            data[(o * k + j) * 2] = i as f32;
            data[(o * k + j) * 2 + 1] = w as f32;
        }
    }
    (k, data)
}

impl crate::Context {
    /// Uploads a taps table for [`resample_normalize`], at least `min_k` pairs wide (row and
    /// column tables of one call must share k).
    pub fn upload_taps(&self, taps: &[Vec<(usize, f64)>], min_k: usize) -> Result<Taps> {
        let (k, data) = pack_taps(taps, min_k);
        Ok(Taps {
            out: taps.len(),
            k,
            table: self.upload_f32(&[taps.len(), k, 2], &data)?,
        })
    }

    /// RGB8 frames (B, H, W, 3) as bytes, stored four per u32 word.
    pub fn upload_rgb8(&self, b: usize, h: usize, w: usize, bytes: &[u8]) -> Result<Tensor> {
        if bytes.len() != b * h * w * 3 {
            return Err(shape_err(
                "upload_rgb8",
                format!("{} bytes for ({b}, {h}, {w}, 3) frames", bytes.len()),
            ));
        }
        // stated up front: a frame batch larger than one storage binding cannot be read
        let lim = self.limits();
        let limit = lim.max_storage_buffer_binding_size.min(lim.max_buffer_size);
        if bytes.len() as u64 > limit {
            return Err(shape_err(
                "frames",
                format!(
                    "{b} frame(s) of {w}×{h} RGB are {} MB, more than this device binds ({} MB); at most {} pixels per frame at this batch",
                    bytes.len() / 1_000_000,
                    limit / 1_000_000,
                    limit / (3 * b.max(1) as u64)
                ),
            ));
        }
        let mut padded = bytes.to_vec();
        padded.resize(bytes.len().div_ceil(4) * 4, 0);
        self.upload_bytes(&[padded.len() / 4], DType::U32, &padded)
    }
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ImageParams {
    b: u32,
    h: u32,
    w: u32,
    k: u32,
    oh: u32,
    ow: u32,
    _p0: u32,
    _p1: u32,
    mean: [f32; 4],
    inv_std: [f32; 4],
}

/// Invocations per workgroup, one output element each (`override WG`).
const WG: usize = 256;
const RESAMPLE_NORMALIZE: Kernel<ImageParams> = Kernel::new(
    Family::Image,
    "resample_normalize",
    &[Uniform, Read, Read, Read, ReadWrite],
    &[],
    &["WG"],
);
pub(crate) const KERNELS: &[&KernelDef] = &[&RESAMPLE_NORMALIZE.def];

/// Resamples RGB8 frames (B, H, W, 3) with `rows`/`cols` taps and normalises:
/// `(x/255 − mean[c]) / std[c]`, written (B, 3, OH, OW) f32.
#[allow(clippy::too_many_arguments)]
pub fn resample_normalize(
    rec: &mut Recorder,
    frames: &Tensor,
    b: usize,
    h: usize,
    w: usize,
    rows: &Taps,
    cols: &Taps,
    mean: [f32; 3],
    std: [f32; 3],
) -> Result<Tensor> {
    const OP: &str = "resample_normalize";
    if frames.dtype() != DType::U32 || frames.len() * 4 < b * h * w * 3 {
        return Err(shape_err(
            OP,
            format!("frames must hold ({b}, {h}, {w}, 3) bytes (Context::upload_rgb8)"),
        ));
    }
    if rows.k != cols.k {
        return Err(shape_err(
            OP,
            format!(
                "row taps k = {} differ from column taps k = {}",
                rows.k, cols.k
            ),
        ));
    }
    let y = rec
        .context()
        .empty(&[b, 3, rows.out, cols.out], DType::F32)?;
    let p = ImageParams {
        b: b as u32,
        h: h as u32,
        w: w as u32,
        k: rows.k as u32,
        oh: rows.out as u32,
        ow: cols.out as u32,
        _p0: 0,
        _p1: 0,
        mean: [mean[0], mean[1], mean[2], 0.0],
        inv_std: [1.0 / std[0], 1.0 / std[1], 1.0 / std[2], 0.0],
    };
    rec.dispatch(
        &RESAMPLE_NORMALIZE,
        &[("WG", WG as f64)],
        &p,
        &[
            Arg::T(frames),
            Arg::T(&rows.table),
            Arg::T(&cols.table),
            Arg::T(&y),
        ],
        grid(y.len().div_ceil(WG)),
    )?;
    Ok(y)
}

/// CPU twin in f64.
pub mod cpu {
    /// Twin of `ops::resample_normalize`: frames (B, H, W, 3) u8 → (B, 3, OH, OW).
    #[allow(clippy::too_many_arguments)]
    pub fn resample_normalize(
        frames: &[u8],
        b: usize,
        h: usize,
        w: usize,
        rows: &[Vec<(usize, f64)>],
        cols: &[Vec<(usize, f64)>],
        mean: [f32; 3],
        std: [f32; 3],
    ) -> Vec<f32> {
        let _ = h;
        let (oh, ow) = (rows.len(), cols.len());
        let mut y = vec![0f32; b * 3 * oh * ow];
        for bi in 0..b {
            for c in 0..3 {
                for oy in 0..oh {
                    for ox in 0..ow {
                        let mut acc = 0f64;
                        for &(ri, rw) in &rows[oy] {
                            for &(ci, cw) in &cols[ox] {
                                acc += rw * cw * frames[((bi * h + ri) * w + ci) * 3 + c] as f64;
                            }
                        }
                        y[((bi * 3 + c) * oh + oy) * ow + ox] =
                            ((acc / 255.0 - mean[c] as f64) / std[c] as f64) as f32;
                    }
                }
            }
        }
        y
    }
}
