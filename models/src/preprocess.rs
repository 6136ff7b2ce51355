//! Camera frames → normalised model input on the GPU (docs/models/dinov2.md, "Preprocessing"): RGB8 (H, W,
//! 3) → resize → `(x/255 − mean)/std`, channel first. A policy configuration names the filter:
//!
//! * `bilinear` — `F.interpolate(bilinear, align_corners=False)`, lerobot's resize_with_pad path;
//! * `bilinear-aa` — torchvision `Resize` on tensors (antialias, triangle filter);
//! * `bicubic`, `bicubic-aa` — `F.interpolate(bicubic)` without / with antialias;
//! * `resize256-crop224` — Hugging Face `BitImageProcessor`: shortest edge to 256 (bicubic,
//!   antialiased; a no-op on 256² LIBERO frames), centre crop 224. PIL rounds the resized image
//!   to 8 bits and this does not, so frames of other sizes differ by up to ~0.5/255.

use std::cell::RefCell;
use std::collections::HashMap;

use engine::ops::{self, Taps};
use engine::{Context, Recorder, Tensor};

use crate::resample::{self, Taps as HostTaps};

pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Resize {
    Bilinear,
    BilinearAntialias,
    Bicubic,
    BicubicAntialias,
    HfResize256Crop224,
}

impl Resize {
    /// The filter's name in configurations and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Resize::Bilinear => "bilinear",
            Resize::BilinearAntialias => "bilinear-aa",
            Resize::Bicubic => "bicubic",
            Resize::BicubicAntialias => "bicubic-aa",
            Resize::HfResize256Crop224 => "resize256-crop224",
        }
    }

    pub const ALL: [Resize; 5] = [
        Resize::Bilinear,
        Resize::BilinearAntialias,
        Resize::Bicubic,
        Resize::BicubicAntialias,
        Resize::HfResize256Crop224,
    ];

    pub fn parse(s: &str) -> Option<Resize> {
        Resize::ALL.into_iter().find(|r| r.name() == s)
    }
}

fn identity(n: usize) -> HostTaps {
    (0..n).map(|i| vec![(i, 1.0)]).collect()
}

/// Host taps for one axis of `input` pixels to `out` (for the HF path `short` is the image's
/// shorter side, which decides the intermediate size).
pub fn axis_taps(resize: Resize, input: usize, short: usize, out: usize) -> HostTaps {
    match resize {
        Resize::Bilinear => resample::bilinear(input, out),
        Resize::BilinearAntialias => resample::bilinear_antialias(input, out),
        Resize::Bicubic => resample::bicubic(input, out),
        Resize::BicubicAntialias => resample::bicubic_antialias(input, out),
        Resize::HfResize256Crop224 => {
            let mid = if input == short {
                256
            } else {
                (256.0 * input as f64 / short as f64) as usize
            };
            let resized = if mid == input {
                identity(input)
            } else {
                resample::bicubic_antialias(input, mid)
            };
            let top = (mid - 224.min(mid)) / 2;
            resized[top..top + 224.min(mid)].to_vec()
        }
    }
}

pub struct Preprocess {
    pub resize: Resize,
    /// Output side (the HF path is always 224).
    pub size: usize,
    pub mean: [f32; 3],
    pub std: [f32; 3],
    ctx: Context,
    taps: RefCell<HashMap<(usize, usize), (Taps, Taps)>>,
}

impl Preprocess {
    pub fn new(ctx: &Context, resize: Resize, size: usize) -> Preprocess {
        let size = if resize == Resize::HfResize256Crop224 {
            224
        } else {
            size
        };
        Preprocess {
            resize,
            size,
            mean: IMAGENET_MEAN,
            std: IMAGENET_STD,
            ctx: ctx.clone(),
            taps: RefCell::new(HashMap::new()),
        }
    }

    /// Host taps (rows, columns) for an (h, w) frame.
    pub fn host_taps(&self, h: usize, w: usize) -> (HostTaps, HostTaps) {
        let short = h.min(w);
        (
            axis_taps(self.resize, h, short, self.size),
            axis_taps(self.resize, w, short, self.size),
        )
    }

    /// Records preprocessing of `frames` (B, H, W, 3) RGB8 (from `Context::upload_rgb8`):
    /// (B, 3, size, size) f32. Taps are uploaded once per frame size.
    pub fn record(
        &self,
        rec: &mut Recorder,
        frames: &Tensor,
        b: usize,
        h: usize,
        w: usize,
    ) -> engine::Result<Tensor> {
        if !self.taps.borrow().contains_key(&(h, w)) {
            let (r, c) = self.host_taps(h, w);
            let k = r.iter().chain(&c).map(Vec::len).max().unwrap_or(1);
            let entry = (self.ctx.upload_taps(&r, k)?, self.ctx.upload_taps(&c, k)?);
            self.taps.borrow_mut().insert((h, w), entry);
        }
        let t = self.taps.borrow();
        let (rows, cols) = &t[&(h, w)];
        ops::resample_normalize(rec, frames, b, h, w, rows, cols, self.mean, self.std)
    }
}
