//! CPU twins of the GPU ops, accumulating in f64. Tests compare every kernel against these.
//! Weights are passed as the f32 values the GPU decodes (f16/bf16 widened exactly).

use crate::ops::{Activation, NormKind};

pub fn activate(x: f64, act: Activation) -> f64 {
    match act {
        Activation::Identity => x,
        Activation::Relu => x.max(0.0),
        Activation::Gelu => 0.5 * x * (1.0 + libm::erf(x / std::f64::consts::SQRT_2)),
        Activation::GeluTanh => {
            0.5 * x
                * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x * x * x)).tanh())
        }
        Activation::Silu => x / (1.0 + (-x).exp()),
    }
}

/// One operand of [`matmul`]: element (b, r, c) at `offset + b·batch_stride + r·row_stride + c`.
#[derive(Clone, Copy, Debug)]
pub struct Mat<'a> {
    pub data: &'a [f32],
    pub offset: usize,
    pub row_stride: usize,
    pub batch_stride: usize,
}

impl<'a> Mat<'a> {
    pub fn new(data: &'a [f32], row_stride: usize, batch_stride: usize) -> Self {
        Mat {
            data,
            offset: 0,
            row_stride,
            batch_stride,
        }
    }
    fn at(&self, b: usize, r: usize, c: usize) -> f64 {
        self.data[self.offset + b * self.batch_stride + r * self.row_stride + c] as f64
    }
}

/// Twin of `ops::matmul_into`; returns Y as contiguous (batch, m, n).
#[allow(clippy::too_many_arguments)]
pub fn matmul(
    batch: usize,
    m: usize,
    n: usize,
    k: usize,
    x: Mat<'_>,
    w: Mat<'_>,
    w_transposed: bool,
    bias: Option<&[f32]>,
    scale: Option<&[f32]>,
    residual: Option<Mat<'_>>,
    act: Activation,
    alpha: f32,
) -> Vec<f32> {
    let mut y = vec![0f32; batch * m * n];
    for b in 0..batch {
        for i in 0..m {
            for j in 0..n {
                let mut acc = 0f64;
                for kk in 0..k {
                    let wv = if w_transposed {
                        w.at(b, kk, j)
                    } else {
                        w.at(b, j, kk)
                    };
                    acc += x.at(b, i, kk) * wv;
                }
                let mut v = alpha as f64 * acc;
                if let Some(bb) = bias {
                    v += bb[j] as f64;
                }
                v = activate(v, act);
                if let Some(s) = scale {
                    v *= s[j] as f64;
                }
                if let Some(r) = &residual {
                    v += r.at(b, i, j);
                }
                y[(b * m + i) * n + j] = v as f32;
            }
        }
    }
    y
}

/// `nn.Linear` on contiguous rows: x (m, k), w (n, k) → (m, n).
pub fn linear(
    x: &[f32],
    m: usize,
    k: usize,
    w: &[f32],
    n: usize,
    bias: Option<&[f32]>,
    act: Activation,
) -> Vec<f32> {
    matmul(
        1,
        m,
        n,
        k,
        Mat::new(x, k, 0),
        Mat::new(w, k, 0),
        false,
        bias,
        None,
        None,
        act,
        1.0,
    )
}

/// Twin of `ops::attention` on contiguous (B, L, H·hd) q/k/v; bias (B or 1, H, Lq, Lk);
/// mask (B, Lk), 1 = attend; causal: j ≤ i + (Lk − Lq).
#[allow(clippy::too_many_arguments)]
pub fn attention(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    batch: usize,
    lq: usize,
    lk: usize,
    heads: usize,
    hd: usize,
    scale: f32,
    bias: Option<&[f32]>,
    mask: Option<&[u32]>,
    causal: bool,
) -> Vec<f32> {
    let w = heads * hd;
    let mut out = vec![0f32; batch * lq * w];
    let per = heads * lq * lk;
    for b in 0..batch {
        for h in 0..heads {
            for i in 0..lq {
                let mut s = vec![f64::NEG_INFINITY; lk];
                for (j, sj) in s.iter_mut().enumerate() {
                    if mask.is_some_and(|m| m[b * lk + j] == 0) {
                        continue;
                    }
                    if causal && (j as i64) > i as i64 + lk as i64 - lq as i64 {
                        continue;
                    }
                    let mut dot = 0f64;
                    for d in 0..hd {
                        dot += q[(b * lq + i) * w + h * hd + d] as f64
                            * k[(b * lk + j) * w + h * hd + d] as f64;
                    }
                    let mut val = scale as f64 * dot;
                    if let Some(bb) = bias {
                        let bs = if bb.len() == per { 0 } else { per };
                        val += bb[b * bs + (h * lq + i) * lk + j] as f64;
                    }
                    *sj = val;
                }
                let mx = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let p: Vec<f64> = s
                    .iter()
                    .map(|&x| {
                        if x == f64::NEG_INFINITY {
                            0.0
                        } else {
                            (x - mx).exp()
                        }
                    })
                    .collect();
                let l: f64 = p.iter().sum();
                for d in 0..hd {
                    let mut acc = 0f64;
                    for j in 0..lk {
                        acc += p[j] * v[(b * lk + j) * w + h * hd + d] as f64;
                    }
                    out[(b * lq + i) * w + h * hd + d] =
                        if l > 0.0 { (acc / l) as f32 } else { 0.0 };
                }
            }
        }
    }
    out
}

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

pub fn unary(x: &[f32], act: Activation, alpha: f32, beta: f32) -> Vec<f32> {
    x.iter()
        .map(|&v| activate(alpha as f64 * v as f64 + beta as f64, act) as f32)
        .collect()
}

pub fn binary(a: &[f32], b: &[f32], mul: bool) -> Vec<f32> {
    a.iter()
        .enumerate()
        .map(|(i, &x)| {
            let y = b[i % b.len()];
            if mul {
                x * y
            } else {
                x + y
            }
        })
        .collect()
}

pub fn gated(x: &[f32], f: usize, act: Activation) -> Vec<f32> {
    x.chunks_exact(2 * f)
        .flat_map(|r| (0..f).map(move |j| (activate(r[j] as f64, act) * r[f + j] as f64) as f32))
        .collect()
}

pub fn embedding(ids: &[u32], table: &[f32], d: usize) -> Vec<f32> {
    ids.iter()
        .flat_map(|&id| {
            table[id as usize * d..(id as usize + 1) * d]
                .iter()
                .copied()
        })
        .collect()
}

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

/// Twin of `ops::modulated_layer_norm`.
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
                    (v as f64 * (1.0 + m[scale_col + j] as f64) + m[shift_col + j] as f64) as f32
                })
                .collect::<Vec<_>>()
        })
        .collect()
}
