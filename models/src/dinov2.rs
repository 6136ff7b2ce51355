//! DINOv2 vision encoder, exact to Hugging Face `Dinov2Model` and `Dinov2WithRegistersModel`
//! (transformers 4.53.3; docs/models/dinov2.md):
//!
//! ```text
//! E = conv14x14(img) (im2col + matmul);  x = [cls; E] + pos;  with registers: [cls, regs, E]
//! per layer:  x += λ1 ⊙ SelfAttn(LN1(x))          (qkv fused, scale 1/√hd)
//!             x += λ2 ⊙ MLP(LN2(x))               (gelu_erf; giant: SwiGLU)
//! y = LN(x); pooler = y[:, 0]
//! ```
//! The position table is interpolated from the checkpoint's grid to the input's once per input
//! size: plain bicubic (A = −0.75) for `Dinov2Model`, antialiased bicubic for
//! `Dinov2WithRegistersModel`, as each HF class does.

use std::cell::RefCell;
use std::collections::HashMap;
use std::path::Path;
use std::rc::Rc;

use engine::ops::{self, Activation, Epilogue};
use engine::{Context, Recorder, Tensor};
use serde::Deserialize;

use crate::checkpoint::{Checkpoint, Weights};
use crate::error::{file_err, input_err, parse_config, Result};
use crate::nn::{Attention, LayerNorm, Linear, Mlp};
use crate::resample;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PosInterpolation {
    /// `interpolate(size, mode="bicubic", align_corners=False)` (Dinov2Model, transformers ≥ 4.45).
    Bicubic,
    /// The same with `antialias=True` (Dinov2WithRegistersModel).
    BicubicAntialias,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Dinov2Config {
    pub hidden: usize,
    pub layers: usize,
    pub heads: usize,
    pub mlp_hidden: usize,
    pub patch: usize,
    pub channels: usize,
    /// Side of the checkpoint's position grid (image_size / patch).
    pub grid: usize,
    pub registers: usize,
    pub eps: f32,
    pub swiglu: bool,
    pub interpolation: PosInterpolation,
}

/// The fields of a Hugging Face DINOv2 `config.json` the encoder reads.
#[derive(Deserialize)]
struct HfConfig {
    hidden_size: usize,
    patch_size: usize,
    num_hidden_layers: usize,
    num_attention_heads: usize,
    #[serde(default)]
    model_type: Option<String>,
    #[serde(default)]
    use_swiglu_ffn: bool,
    #[serde(default = "default_mlp_ratio")]
    mlp_ratio: f64,
    #[serde(default = "default_channels")]
    num_channels: usize,
    #[serde(default = "default_registers")]
    num_register_tokens: usize,
    #[serde(default = "default_eps")]
    layer_norm_eps: f32,
}

fn default_mlp_ratio() -> f64 {
    4.0
}
fn default_channels() -> usize {
    3
}
fn default_registers() -> usize {
    4
}
fn default_eps() -> f32 {
    1e-6
}

impl Dinov2Config {
    /// `facebook/dinov2-large`.
    pub fn large() -> Dinov2Config {
        Dinov2Config {
            hidden: 1024,
            layers: 24,
            heads: 16,
            mlp_hidden: 4096,
            patch: 14,
            channels: 3,
            grid: 37,
            registers: 0,
            eps: 1e-6,
            swiglu: false,
            interpolation: PosInterpolation::Bicubic,
        }
    }

    /// The named presets: `dinov2-large`.
    pub fn preset(name: &str) -> Option<Dinov2Config> {
        (name == "dinov2-large").then(Dinov2Config::large)
    }

    pub const PRESETS: &'static str = "dinov2-large";

    /// Multiply-adds ×2 of one image at (h, w).
    pub fn flops(&self, h: usize, w: usize) -> f64 {
        let n = (h / self.patch) * (w / self.patch);
        let t = (1 + self.registers + n) as f64;
        let d = self.hidden as f64;
        let mlp = if self.swiglu { 3.0 } else { 2.0 } * 2.0 * t * d * self.mlp_hidden as f64;
        let patch = 2.0 * n as f64 * (self.channels * self.patch * self.patch) as f64 * d;
        patch
            + self.layers as f64 * (2.0 * t * d * 3.0 * d + 4.0 * t * t * d + 2.0 * t * d * d + mlp)
    }
}

/// Interpolated position tables by patch grid (gh, gw).
pub(crate) type PositionTables = RefCell<HashMap<(usize, usize), Rc<Vec<f32>>>>;

pub(crate) struct Layer {
    pub norm1: LayerNorm,
    pub attn: Attention,
    /// LayerScale λ1, λ2.
    pub ls1: Tensor,
    pub norm2: LayerNorm,
    pub mlp: Mlp,
    pub ls2: Tensor,
}

pub struct Dinov2 {
    pub config: Dinov2Config,
    pub(crate) ctx: Context,
    pub(crate) patch: Linear,
    pub(crate) cls: Vec<f32>,
    pub(crate) registers: Vec<f32>,
    /// (1 + grid², hidden) as stored.
    pub(crate) pos: Vec<f32>,
    pub(crate) layers: Vec<Layer>,
    pub(crate) norm: LayerNorm,
    /// Interpolated position tables per (grid h, grid w), on the host.
    pub(crate) pos_cache: PositionTables,
    /// Overrides the device's binding limit that decides the sub-batch size (tests).
    pub binding_limit: Option<u64>,
    /// Identifies the weights: the checkpoint's digest, or the random preset's name and seed
    /// (keys cached features).
    pub fingerprint: u64,
}

impl Dinov2 {
    pub fn load(ctx: &Context, folder: &Path) -> Result<Dinov2> {
        let ck = Checkpoint::open(folder)?;
        let hf: HfConfig = parse_config(&folder.join("config.json"), ck.config()?)?;
        let d = hf.hidden_size;
        let with_registers = hf.model_type.as_deref() == Some("dinov2_with_registers")
            || ck.has("embeddings.register_tokens");
        let swiglu = hf.use_swiglu_ffn || ck.has("encoder.layer.0.mlp.weights_in.weight");
        let mlp_hidden = if swiglu {
            // HF Dinov2SwiGLUFFN: hidden = int(hidden·ratio·2/3) rounded up to a multiple of 8
            ((d as f64 * hf.mlp_ratio) as usize * 2 / 3).div_ceil(8) * 8
        } else {
            (d as f64 * hf.mlp_ratio) as usize
        };
        let n_pos = ck.f32s_shape("embeddings.position_embeddings")?.1[1];
        let grid = ((n_pos - 1) as f64).sqrt().round() as usize;
        if grid * grid + 1 != n_pos {
            return Err(file_err(
                folder.display(),
                format!("position_embeddings has {n_pos} rows, not 1 + a square grid"),
            ));
        }
        let cfg = Dinov2Config {
            hidden: d,
            layers: hf.num_hidden_layers,
            heads: hf.num_attention_heads,
            mlp_hidden,
            patch: hf.patch_size,
            channels: hf.num_channels,
            grid,
            registers: if with_registers {
                hf.num_register_tokens
            } else {
                0
            },
            eps: hf.layer_norm_eps,
            swiglu,
            interpolation: if with_registers {
                PosInterpolation::BicubicAntialias
            } else {
                PosInterpolation::Bicubic
            },
        };
        let w = Weights::new(ctx, &ck);
        let (f, eps) = (cfg.mlp_hidden, cfg.eps);
        let mut layers = Vec::with_capacity(cfg.layers);
        for l in 0..cfg.layers {
            let p = |s: &str| format!("encoder.layer.{l}.{s}");
            let att = |x: &str| p(&format!("attention.attention.{x}"));
            let mlp = if swiglu {
                Mlp::Gated {
                    up: Linear::load(&w, &p("mlp.weights_in"), 2 * f, d)?,
                    down: Linear::load(&w, &p("mlp.weights_out"), d, f)?,
                    act: Activation::Silu,
                }
            } else {
                Mlp::Plain {
                    fc1: Linear::load(&w, &p("mlp.fc1"), f, d)?,
                    fc2: Linear::load(&w, &p("mlp.fc2"), d, f)?,
                    act: Activation::Gelu,
                }
            };
            layers.push(Layer {
                norm1: LayerNorm::load(&w, &p("norm1"), d, eps)?,
                attn: Attention {
                    q: Linear::fused(&w, &[att("query"), att("key"), att("value")], d, true)?,
                    kv: None,
                    o: Linear::load(&w, &p("attention.output.dense"), d, d)?,
                    heads: cfg.heads,
                    head_dim: d / cfg.heads,
                    scale: 1.0 / ((d / cfg.heads) as f32).sqrt(),
                },
                ls1: w.tensor(&p("layer_scale1.lambda1"), &[d])?,
                norm2: LayerNorm::load(&w, &p("norm2"), d, eps)?,
                mlp,
                ls2: w.tensor(&p("layer_scale2.lambda1"), &[d])?,
            });
        }
        let registers = if cfg.registers > 0 {
            w.host("embeddings.register_tokens", &[1, cfg.registers, d])?
        } else {
            vec![]
        };
        let kdim = cfg.channels * cfg.patch * cfg.patch;
        let conv = "embeddings.patch_embeddings.projection";
        Ok(Dinov2 {
            fingerprint: ck.fingerprint,
            // the Conv2d (D, C, p, p) as the (D, C·p·p) matrix of im2col's patch rows
            patch: Linear {
                w: w.tensor(
                    &format!("{conv}.weight"),
                    &[d, cfg.channels, cfg.patch, cfg.patch],
                )?
                .reshape(&[d, kdim])?,
                b: Some(w.tensor(&format!("{conv}.bias"), &[d])?),
            },
            cls: w.host("embeddings.cls_token", &[1, 1, d])?,
            registers,
            pos: w.host("embeddings.position_embeddings", &[1, n_pos, d])?,
            layers,
            norm: LayerNorm::load(&w, "layernorm", d, eps)?,
            config: cfg,
            ctx: ctx.clone(),
            pos_cache: RefCell::new(HashMap::new()),
            binding_limit: None,
        })
    }

    /// The position table for a (gh, gw) patch grid: (1 + gh·gw, hidden), CLS row first.
    pub fn position_table(&self, gh: usize, gw: usize) -> Rc<Vec<f32>> {
        if let Some(t) = self.pos_cache.borrow().get(&(gh, gw)) {
            return t.clone();
        }
        let (g, d) = (self.config.grid, self.config.hidden);
        let table = if gh == g && gw == g {
            self.pos.clone()
        } else {
            let (rows, cols) = match self.config.interpolation {
                PosInterpolation::Bicubic => (resample::bicubic(g, gh), resample::bicubic(g, gw)),
                PosInterpolation::BicubicAntialias => (
                    resample::bicubic_antialias(g, gh),
                    resample::bicubic_antialias(g, gw),
                ),
            };
            let mut out = vec![0f32; (1 + gh * gw) * d];
            out[..d].copy_from_slice(&self.pos[..d]);
            for c in 0..d {
                let plane: Vec<f64> = (0..g * g)
                    .map(|i| self.pos[(1 + i) * d + c] as f64)
                    .collect();
                let r = resample::resample_plane(&plane, g, &rows, &cols);
                for (i, v) in r.into_iter().enumerate() {
                    out[(1 + i) * d + c] = v as f32;
                }
            }
            out
        };
        let t = Rc::new(table);
        self.pos_cache.borrow_mut().insert((gh, gw), t.clone());
        t
    }

    /// Images per sub-batch: the widest activation (MLP hidden or fused QKV) of a sub-batch
    /// must fit a storage binding.
    fn images_per_pass(&self, tokens: usize) -> usize {
        let c = &self.config;
        let widest = (c.mlp_hidden * if c.swiglu { 2 } else { 1 }).max(3 * c.hidden);
        let per_image = (tokens * widest * 4) as u64;
        let lim = self.ctx.limits();
        let limit = self
            .binding_limit
            .unwrap_or(lim.max_storage_buffer_binding_size.min(lim.max_buffer_size));
        (limit / per_image).max(1) as usize
    }

    /// `[cls + pos₀; registers; patches + pos]` for each image: (B, 1 + R + N, D).
    fn embeddings(
        &self,
        rec: &mut Recorder,
        pixels: &Tensor,
        gh: usize,
        gw: usize,
    ) -> Result<Tensor> {
        Ok(self.embeddings_with(rec, pixels, gh, gw, &self.patch)?.0)
    }

    /// [`Self::embeddings`] through the patch embedding `patch` (a trained copy, or the
    /// encoder's own), with the im2col columns it read (B, N, C·P·P) for its backward.
    pub(crate) fn embeddings_with(
        &self,
        rec: &mut Recorder,
        pixels: &Tensor,
        gh: usize,
        gw: usize,
        patch: &Linear,
    ) -> Result<(Tensor, Tensor)> {
        let (c, d, b, n) = (&self.config, self.config.hidden, pixels.shape()[0], gh * gw);
        let pos = self.position_table(gh, gw);
        let cols = ops::im2col(rec, pixels, c.patch)?;
        let patches = patch.forward(rec, &cols, Epilogue::default())?; // (B, N, D)
        let pos_patches = self.ctx.upload_f32(&[n, d], &pos[d..])?;
        let patches = ops::add(rec, &patches, &pos_patches)?;
        // CLS (+ its position) and the registers (no position), per image, from the host
        let lead = 1 + c.registers;
        let mut head = Vec::with_capacity(b * lead * d);
        for _ in 0..b {
            head.extend(self.cls.iter().zip(&pos[..d]).map(|(a, p)| a + p));
            head.extend_from_slice(&self.registers);
        }
        let head = self.ctx.upload_f32(&[b, lead, d], &head)?;
        Ok((ops::concat(rec, &[&head, &patches], 1)?, cols))
    }

    /// The patch grid of `pixels` (B, C, H, W), checked.
    pub(crate) fn grid_of(&self, pixels: &Tensor) -> Result<(usize, usize, usize)> {
        let c = &self.config;
        let (b, h, w) = match pixels.shape() {
            [b, ch, h, w] if *ch == c.channels => (*b, *h, *w),
            s => {
                return Err(input_err(
                    "pixel_values",
                    format!("shape {s:?} is not (B, {}, H, W)", c.channels),
                ))
            }
        };
        if h % c.patch != 0 || w % c.patch != 0 {
            return Err(input_err(
                "pixel_values",
                format!(
                    "size {h}x{w} is not divisible by the patch size {}",
                    c.patch
                ),
            ));
        }
        Ok((b, h / c.patch, w / c.patch))
    }

    /// Records the encoder for `pixels` (B, C, H, W) f32 (already normalised). Returns
    /// `last_hidden_state` (B, 1 + R + N, D) and, with `keep_hidden`, HF's hidden states
    /// (embeddings, then each layer's output before the final norm).
    pub fn forward(
        &self,
        rec: &mut Recorder,
        pixels: &Tensor,
        keep_hidden: bool,
    ) -> Result<(Tensor, Vec<Tensor>)> {
        self.forward_blocks(rec, pixels, keep_hidden, None)
    }

    /// The input of block `block` (B, 1 + R + N, D): the embeddings through the blocks before
    /// it (the cached features of a training whose blocks from `block` on train).
    pub fn forward_until(
        &self,
        rec: &mut Recorder,
        pixels: &Tensor,
        block: usize,
    ) -> Result<Tensor> {
        Ok(self.forward_blocks(rec, pixels, false, Some(block))?.0)
    }

    /// [`Self::forward`], or with `until` the hidden state before that block (no final norm).
    fn forward_blocks(
        &self,
        rec: &mut Recorder,
        pixels: &Tensor,
        keep_hidden: bool,
        until: Option<usize>,
    ) -> Result<(Tensor, Vec<Tensor>)> {
        let c = &self.config;
        let (b, gh, gw) = self.grid_of(pixels)?;
        let t = 1 + c.registers + gh * gw;
        let fit = self.images_per_pass(t);
        if b > fit {
            return self.forward_in_parts(rec, pixels, fit, keep_hidden, until);
        }
        let mut x = self.embeddings(rec, pixels, gh, gw)?;
        let mut hidden = Vec::new();
        if keep_hidden {
            hidden.push(x.clone());
        }
        for l in &self.layers[..until.unwrap_or(self.layers.len()).min(self.layers.len())] {
            // each norm inside the GEMM that reads it (nn::LayerNorm::linear)
            let qkv = l.norm1.linear(rec, &x, &l.attn.q, Epilogue::default())?;
            let out = Epilogue {
                scale: Some(&l.ls1),
                residual: Some(&x),
                ..Default::default()
            };
            x = l.attn.self_attention_of(rec, &qkv, b, t, None, None, out)?;
            let out = Epilogue {
                scale: Some(&l.ls2),
                residual: Some(&x),
                ..Default::default()
            };
            x = l.mlp.forward_layer_normed(rec, &x, &l.norm2, out)?;
            if keep_hidden {
                hidden.push(x.clone());
            }
        }
        if until.is_some() {
            return Ok((x, hidden));
        }
        let y = self.norm.forward(rec, &x)?;
        Ok((y, hidden))
    }

    /// The forward as sub-batches of `fit` images in the same recording (bit-identical to one
    /// batch: images never attend to each other).
    fn forward_in_parts(
        &self,
        rec: &mut Recorder,
        pixels: &Tensor,
        fit: usize,
        keep_hidden: bool,
        until: Option<usize>,
    ) -> Result<(Tensor, Vec<Tensor>)> {
        let b = pixels.shape()[0];
        let mut outs = Vec::new();
        let mut hidden: Vec<Vec<Tensor>> = Vec::new();
        for start in (0..b).step_by(fit) {
            let len = fit.min(b - start);
            let part = ops::slice(rec, pixels, 0, start, len)?;
            let (y, hs) = self.forward_blocks(rec, &part, keep_hidden, until)?;
            outs.push(y);
            hidden.push(hs);
        }
        let refs: Vec<&Tensor> = outs.iter().collect();
        let y = ops::concat(rec, &refs, 0)?;
        let mut joined = Vec::new();
        for i in 0..hidden.first().map_or(0, Vec::len) {
            let refs: Vec<&Tensor> = hidden.iter().map(|h| &h[i]).collect();
            joined.push(ops::concat(rec, &refs, 0)?);
        }
        Ok((y, joined))
    }

    /// The number of blocks.
    pub fn layers(&self) -> usize {
        self.layers.len()
    }

    /// Bytes of weights on the device.
    pub fn weight_bytes(&self) -> u64 {
        let mut b = self.patch.bytes() + self.norm.bytes();
        for l in &self.layers {
            b += l.norm1.bytes() + l.attn.bytes() + l.norm2.bytes() + l.mlp.bytes();
            b += l.ls1.bytes() + l.ls2.bytes();
        }
        b
    }

    /// `last_hidden_state` (B, T, D) and `pooler_output` (B, D) on the host, one submit.
    pub fn encode(&self, pixels: &Tensor) -> Result<(Vec<f32>, Vec<f32>)> {
        let mut rec = self.ctx.recorder("dinov2");
        let (y, _) = self.forward(&mut rec, pixels, false)?;
        let r = rec.read(&y);
        rec.submit();
        let y = r.wait()?;
        let (t, d) = (y.len() / pixels.shape()[0], self.config.hidden);
        let pooler = y.chunks(t).flat_map(|img| img[..d].to_vec()).collect();
        Ok((y, pooler))
    }
}
