//! SmolVLM's vision tower and connector as transformers 4.57 builds them
//! (`SmolVLMVisionTransformer`, `SmolVLMConnector`; transformers/models/smolvlm/
//! modeling_smolvlm.py):
//!
//! ```text
//! E = conv_p×p(img) + pos[bucket ids]           (im2col + matmul; ids below)
//! per layer:  x += out(attn(LN1(x)))            (q, k, v with biases, scale 1/√hd)
//!             x += fc2(act(fc1(LN2(x))))        (act: gelu_pytorch_tanh)
//! y = post_layernorm(x);  tokens = proj(pixel_shuffle(y, s))   (proj: no bias)
//! ```
//! Position ids: transformers bucketises each patch's fractional coordinate
//! `i / n · (1 − 1e−6)` (f32) against the boundaries `arange(1/n, 1, 1/n)`, so at full
//! resolution rows and columns 0 and 1 share the first embedding (ids 0, 0, 1, …, n − 2):
//! reproduced here as computed, not as intended ([`position_buckets`]).

use engine::ops::{self, Epilogue};
use engine::{Context, Recorder, Tensor};

use super::config::SmolVlaConfig;
use crate::checkpoint::Weights;
use crate::error::{input_err, Result};
use crate::nn::{Attention, LayerNorm, Linear, Mlp};

struct Layer {
    norm1: LayerNorm,
    attn: Attention,
    norm2: LayerNorm,
    mlp: Mlp,
}

pub struct Vision {
    patch: Linear,
    /// (N, D) position embeddings gathered by bucket id, on the device.
    pos: Tensor,
    layers: Vec<Layer>,
    post_norm: LayerNorm,
    connector: Linear,
    grid: usize,
    patch_size: usize,
    hidden: usize,
    scale_factor: usize,
}

/// transformers' bucket index of patch row (or column) i of n at full resolution:
/// `bucketize(i / n · (1 − 1e−6), arange(1/n, 1, 1/n), right=True)` in f32 (the boundaries as
/// torch's CPU `arange` forms them: start + k·step in f64, rounded to f32).
pub fn position_buckets(n: usize) -> Vec<usize> {
    let step = 1.0 / n as f64;
    let count = ((1.0 - step) / step).ceil().max(0.0) as usize;
    let bounds: Vec<f32> = (0..count)
        .map(|k| (step + k as f64 * step) as f32)
        .collect();
    let factor = (1.0 - 1e-6f64) as f32;
    (0..n)
        .map(|i| {
            let x = (i as f32 / n as f32) * factor;
            bounds.iter().filter(|&&b| b <= x).count()
        })
        .collect()
}

impl Vision {
    pub(super) fn load(
        ctx: &Context,
        w: &Weights,
        base: &str,
        c: &SmolVlaConfig,
    ) -> Result<Vision> {
        let v = &c.vision;
        let d = v.hidden;
        let grid = v.image_size / v.patch;
        let p = |s: &str| format!("{base}.vision_model.{s}");
        let mut layers = Vec::with_capacity(v.layers);
        for l in 0..v.layers {
            let q = |s: &str| p(&format!("encoder.layers.{l}.{s}"));
            let att = |x: &str| q(&format!("self_attn.{x}"));
            layers.push(Layer {
                norm1: LayerNorm::load(w, &q("layer_norm1"), d, v.eps)?,
                attn: Attention {
                    q: Linear::fused(w, &[att("q_proj"), att("k_proj"), att("v_proj")], d, true)?,
                    kv: None,
                    o: Linear::load(w, &att("out_proj"), d, d)?,
                    heads: v.heads,
                    head_dim: d / v.heads,
                    scale: 1.0 / ((d / v.heads) as f32).sqrt(),
                },
                norm2: LayerNorm::load(w, &q("layer_norm2"), d, v.eps)?,
                mlp: Mlp::Plain {
                    fc1: Linear::load(w, &q("mlp.fc1"), v.intermediate, d)?,
                    fc2: Linear::load(w, &q("mlp.fc2"), d, v.intermediate)?,
                    act: v.act,
                },
            });
        }
        let n = grid * grid;
        let table = w.host(&p("embeddings.position_embedding.weight"), &[n, d])?;
        let buckets = position_buckets(grid);
        let mut pos = Vec::with_capacity(n * d);
        for &bh in &buckets {
            for &bw in &buckets {
                let id = bh * grid + bw;
                pos.extend_from_slice(&table[id * d..(id + 1) * d]);
            }
        }
        let kdim = 3 * v.patch * v.patch;
        let s = c.scale_factor;
        Ok(Vision {
            // the Conv2d (D, 3, p, p) as the (D, 3·p·p) matrix of im2col's patch rows
            patch: Linear {
                w: w.tensor(
                    &p("embeddings.patch_embedding.weight"),
                    &[d, 3, v.patch, v.patch],
                )?
                .reshape(&[d, kdim])?,
                b: Some(w.tensor(&p("embeddings.patch_embedding.bias"), &[d])?),
            },
            pos: ctx.upload_f32(&[n, d], &pos)?,
            layers,
            post_norm: LayerNorm::load(w, &p("post_layernorm"), d, v.eps)?,
            connector: Linear::load_no_bias(
                w,
                &format!("{base}.connector.modality_projection.proj"),
                c.text.hidden,
                d * s * s,
            )?,
            grid,
            patch_size: v.patch,
            hidden: d,
            scale_factor: s,
        })
    }

    /// (B, 3, S, S) pixels in [−1, 1] → the connector's tokens (B, (S/p)²/s², D_text).
    pub(super) fn forward(&self, rec: &mut Recorder, pixels: &Tensor) -> Result<Tensor> {
        let (b, g, d, s) = (pixels.shape()[0], self.grid, self.hidden, self.scale_factor);
        if pixels.shape() != [b, 3, g * self.patch_size, g * self.patch_size] {
            return Err(input_err(
                "pixel_values",
                format!(
                    "shape {:?} is not (B, 3, {n}, {n})",
                    pixels.shape(),
                    n = g * self.patch_size
                ),
            ));
        }
        let n = g * g;
        let cols = ops::im2col(rec, pixels, self.patch_size)?;
        let mut x = self.patch.forward(rec, &cols, Epilogue::default())?; // (B, N, D)
        x = ops::add(rec, &x, &self.pos)?;
        for l in &self.layers {
            let hn = l.norm1.forward(rec, &x)?;
            x = l
                .attn
                .self_attention(rec, &hn, b, n, None, None, Epilogue::residual(&x))?;
            let hn = l.norm2.forward(rec, &x)?;
            x = l.mlp.forward(rec, &hn, Epilogue::residual(&x))?;
        }
        let y = self.post_norm.forward(rec, &x)?;
        // pixel shuffle: (B·g/s, s, g/s, s·D) → (B·g/s, g/s, s, s·D): token (h1, w1) holds
        // features (h2·s + w2)·D + e of patch (h1·s + h2, w1·s + w2)
        let y = y.reshape(&[b * g / s, s, g / s, s * d])?;
        let y = ops::transpose(rec, &y, &[0, 2, 1, 3])?.reshape(&[b, n / (s * s), s * s * d])?;
        self.connector.forward(rec, &y, Epilogue::default())
    }
}
