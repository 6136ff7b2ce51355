//! DINOv2 vision encoder (../shared/spec/models.md §3), exact to Hugging Face `Dinov2Model` and
//! `Dinov2WithRegistersModel` (transformers 4.53.3):
//!
//! ```text
//! E = conv14x14(img) (im2col + matmul);  x = [cls; E] + pos;  with registers: [cls, regs, E]
//! per layer:  x += λ1 ⊙ Attn(LN1(x)) · Wo + bo      (qkv fused, scale 1/√hd)
//!             x += λ2 ⊙ fc2(gelu_erf(fc1(LN2(x))))  (giant: SwiGLU weights_in / weights_out)
//! y = LN(x); pooler = y[:, 0]
//! ```
//! The position table is interpolated from the checkpoint's grid to the input's once per input
//! size: plain bicubic (A = −0.75) for `Dinov2Model`, antialiased bicubic for
//! `Dinov2WithRegistersModel`, as each HF class does.

use std::cell::RefCell;
use std::collections::HashMap;
use std::path::Path;

use engine::ops::{self, Activation, Epilogue};
use engine::{Context, Recorder, Tensor};

use crate::checkpoint::{Checkpoint, CheckpointError, Result};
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

enum Mlp {
    Gelu {
        fc1: (Tensor, Tensor),
        fc2: (Tensor, Tensor),
    },
    SwiGlu {
        w_in: (Tensor, Tensor),
        w_out: (Tensor, Tensor),
    },
}

struct Layer {
    norm1: (Tensor, Tensor),
    qkv: (Tensor, Tensor),
    out: (Tensor, Tensor),
    ls1: Tensor,
    norm2: (Tensor, Tensor),
    mlp: Mlp,
    ls2: Tensor,
}

pub struct Dinov2 {
    pub config: Dinov2Config,
    ctx: Context,
    patch_w: Tensor,
    patch_b: Tensor,
    cls: Vec<f32>,
    registers: Vec<f32>,
    /// (1 + grid², hidden) as stored.
    pos: Vec<f32>,
    layers: Vec<Layer>,
    norm: (Tensor, Tensor),
    /// Interpolated position tables per (grid h, grid w), on the host.
    pos_cache: RefCell<HashMap<(usize, usize), std::rc::Rc<Vec<f32>>>>,
    /// Overrides the device's binding limit that decides the sub-batch size (tests).
    pub binding_limit: Option<u64>,
}

impl Dinov2 {
    pub fn load(ctx: &Context, folder: &Path) -> Result<Dinov2> {
        let ck = Checkpoint::open(folder)?;
        let v = ck.config()?;
        let folder_s = folder.display().to_string();
        let field = |k: &str| -> Result<usize> {
            v[k].as_u64()
                .map(|x| x as usize)
                .ok_or_else(|| CheckpointError::File {
                    path: format!("{folder_s}/config.json"),
                    message: format!("missing integer field `{k}`"),
                })
        };
        let hidden = field("hidden_size")?;
        let patch = field("patch_size")?;
        let with_registers = v["model_type"].as_str() == Some("dinov2_with_registers")
            || ck.has("embeddings.register_tokens");
        let swiglu = v["use_swiglu_ffn"].as_bool().unwrap_or(false)
            || ck.has("encoder.layer.0.mlp.weights_in.weight");
        let mlp_ratio = v["mlp_ratio"].as_f64().unwrap_or(4.0);
        let mlp_hidden = if swiglu {
            // HF Dinov2SwiGLUFFN: hidden = int(hidden·ratio·2/3) rounded up to a multiple of 8
            (((hidden as f64 * mlp_ratio) as usize * 2 / 3) + 7) / 8 * 8
        } else {
            (hidden as f64 * mlp_ratio) as usize
        };
        let n_pos = ck.f32s_shape("embeddings.position_embeddings")?.1[1];
        let grid = ((n_pos - 1) as f64).sqrt().round() as usize;
        if grid * grid + 1 != n_pos {
            return Err(CheckpointError::File {
                path: folder_s.clone(),
                message: format!("position_embeddings has {n_pos} rows, not 1 + a square grid"),
            });
        }
        let cfg = Dinov2Config {
            hidden,
            layers: field("num_hidden_layers")?,
            heads: field("num_attention_heads")?,
            mlp_hidden,
            patch,
            channels: v["num_channels"].as_u64().unwrap_or(3) as usize,
            grid,
            registers: if with_registers {
                v["num_register_tokens"].as_u64().unwrap_or(4) as usize
            } else {
                0
            },
            eps: v["layer_norm_eps"].as_f64().unwrap_or(1e-6) as f32,
            swiglu,
            interpolation: if with_registers {
                PosInterpolation::BicubicAntialias
            } else {
                PosInterpolation::Bicubic
            },
        };
        let d = hidden;
        let wb = |name: &str, out: usize, inp: usize| -> Result<(Tensor, Tensor)> {
            Ok((
                ck.tensor(ctx, &format!("{name}.weight"), &[out, inp])?,
                ck.tensor(ctx, &format!("{name}.bias"), &[out])?,
            ))
        };
        let norm = |name: &str| -> Result<(Tensor, Tensor)> {
            Ok((
                ck.tensor(ctx, &format!("{name}.weight"), &[d])?,
                ck.tensor(ctx, &format!("{name}.bias"), &[d])?,
            ))
        };
        let mut layers = Vec::with_capacity(cfg.layers);
        for l in 0..cfg.layers {
            let p = |s: &str| format!("encoder.layer.{l}.{s}");
            let att = |w: &str, kind: &str| p(&format!("attention.attention.{w}.{kind}"));
            let qkv_w = ck.concat_rows(
                ctx,
                &[
                    att("query", "weight"),
                    att("key", "weight"),
                    att("value", "weight"),
                ],
                &[d],
            )?;
            let qkv_b = ck.concat_rows(
                ctx,
                &[
                    att("query", "bias"),
                    att("key", "bias"),
                    att("value", "bias"),
                ],
                &[],
            )?;
            let mlp = if swiglu {
                Mlp::SwiGlu {
                    w_in: wb(&p("mlp.weights_in"), 2 * cfg.mlp_hidden, d)?,
                    w_out: wb(&p("mlp.weights_out"), d, cfg.mlp_hidden)?,
                }
            } else {
                Mlp::Gelu {
                    fc1: wb(&p("mlp.fc1"), cfg.mlp_hidden, d)?,
                    fc2: wb(&p("mlp.fc2"), d, cfg.mlp_hidden)?,
                }
            };
            layers.push(Layer {
                norm1: norm(&p("norm1"))?,
                qkv: (qkv_w, qkv_b),
                out: wb(&p("attention.output.dense"), d, d)?,
                ls1: ck.tensor(ctx, &p("layer_scale1.lambda1"), &[d])?,
                norm2: norm(&p("norm2"))?,
                mlp,
                ls2: ck.tensor(ctx, &p("layer_scale2.lambda1"), &[d])?,
            });
        }
        let registers = if cfg.registers > 0 {
            ck.f32s("embeddings.register_tokens", &[1, cfg.registers, d])?
        } else {
            vec![]
        };
        Ok(Dinov2 {
            patch_w: ck.tensor(
                ctx,
                "embeddings.patch_embeddings.projection.weight",
                &[d, cfg.channels, patch, patch],
            )?,
            patch_b: ck.tensor(ctx, "embeddings.patch_embeddings.projection.bias", &[d])?,
            cls: ck.f32s("embeddings.cls_token", &[1, 1, d])?,
            registers,
            pos: ck.f32s("embeddings.position_embeddings", &[1, n_pos, d])?,
            layers,
            norm: norm("layernorm")?,
            config: cfg,
            ctx: ctx.clone(),
            pos_cache: RefCell::new(HashMap::new()),
            binding_limit: None,
        })
    }

    /// The position table for a (gh, gw) patch grid: (1 + gh·gw, hidden), CLS row first.
    pub fn position_table(&self, gh: usize, gw: usize) -> std::rc::Rc<Vec<f32>> {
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
        let t = std::rc::Rc::new(table);
        self.pos_cache.borrow_mut().insert((gh, gw), t.clone());
        t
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
        let c = &self.config;
        let (b, h, w) = match pixels.shape() {
            [b, ch, h, w] if *ch == c.channels => (*b, *h, *w),
            s => {
                return Err(CheckpointError::File {
                    path: "pixel_values".into(),
                    message: format!("shape {s:?} is not (B, {}, H, W)", c.channels),
                })
            }
        };
        if h % c.patch != 0 || w % c.patch != 0 {
            return Err(CheckpointError::File {
                path: "pixel_values".into(),
                message: format!(
                    "size {h}x{w} is not divisible by the patch size {}",
                    c.patch
                ),
            });
        }
        let (gh, gw, d) = (h / c.patch, w / c.patch, c.hidden);
        let n = gh * gw;
        // the widest activation (MLP hidden or fused QKV) of one image must fit a binding:
        // larger batches run as several sub-batches in the same recording
        let widest = (c.mlp_hidden * if c.swiglu { 2 } else { 1 }).max(3 * d);
        let per_image = ((1 + c.registers + n) * widest * 4) as u64;
        let lim = self.ctx.limits();
        let limit = self
            .binding_limit
            .unwrap_or((lim.max_storage_buffer_binding_size as u64).min(lim.max_buffer_size));
        let fit = (limit / per_image).max(1) as usize;
        if b > fit {
            let mut outs = Vec::new();
            let mut hidden: Vec<Vec<Tensor>> = Vec::new();
            for start in (0..b).step_by(fit) {
                let len = fit.min(b - start);
                let part = ops::slice(rec, pixels, 0, start, len)?;
                let (y, hs) = self.forward(rec, &part, keep_hidden)?;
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
            return Ok((y, joined));
        }
        let pos = self.position_table(gh, gw);
        let patches = ops::patch_embed(rec, pixels, &self.patch_w, Some(&self.patch_b))?; // (B, N, D)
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
        let mut x = ops::concat(rec, &[&head, &patches], 1)?; // (B, lead + N, D)
        let t = lead + n;
        let mut hidden = Vec::new();
        if keep_hidden {
            hidden.push(x.clone());
        }
        let hd = d / c.heads;
        for l in &self.layers {
            let hn = ops::layer_norm(rec, &x, &l.norm1.0, &l.norm1.1, c.eps)?;
            let qkv = ops::linear(rec, &hn, &l.qkv.0, Some(&l.qkv.1), Epilogue::default())?;
            let a = ops::fused_self_attention(
                rec,
                &qkv,
                b,
                t,
                c.heads,
                hd,
                1.0 / (hd as f32).sqrt(),
                None,
                None,
            )?;
            x = ops::linear(
                rec,
                &a,
                &l.out.0,
                Some(&l.out.1),
                Epilogue {
                    scale: Some(&l.ls1),
                    residual: Some(&x),
                    ..Default::default()
                },
            )?;
            let hn = ops::layer_norm(rec, &x, &l.norm2.0, &l.norm2.1, c.eps)?;
            x = match &l.mlp {
                Mlp::Gelu { fc1, fc2 } => {
                    let f = ops::linear(
                        rec,
                        &hn,
                        &fc1.0,
                        Some(&fc1.1),
                        Epilogue::act(Activation::Gelu),
                    )?;
                    ops::linear(
                        rec,
                        &f,
                        &fc2.0,
                        Some(&fc2.1),
                        Epilogue {
                            scale: Some(&l.ls2),
                            residual: Some(&x),
                            ..Default::default()
                        },
                    )?
                }
                Mlp::SwiGlu { w_in, w_out } => {
                    let g = ops::linear(rec, &hn, &w_in.0, Some(&w_in.1), Epilogue::default())?;
                    let f = ops::gated(rec, &g, Activation::Silu)?;
                    ops::linear(
                        rec,
                        &f,
                        &w_out.0,
                        Some(&w_out.1),
                        Epilogue {
                            scale: Some(&l.ls2),
                            residual: Some(&x),
                            ..Default::default()
                        },
                    )?
                }
            };
            if keep_hidden {
                hidden.push(x.clone());
            }
        }
        let y = ops::layer_norm(rec, &x, &self.norm.0, &self.norm.1, c.eps)?;
        Ok((y, hidden))
    }

    /// Bytes of weights on the device.
    pub fn weight_bytes(&self) -> u64 {
        let pair = |p: &(Tensor, Tensor)| p.0.bytes() + p.1.bytes();
        let mut b = self.patch_w.bytes() + self.patch_b.bytes() + pair(&self.norm);
        for l in &self.layers {
            b += pair(&l.norm1) + pair(&l.qkv) + pair(&l.out) + pair(&l.norm2);
            b += l.ls1.bytes() + l.ls2.bytes();
            b += match &l.mlp {
                Mlp::Gelu { fc1, fc2 } => pair(fc1) + pair(fc2),
                Mlp::SwiGlu { w_in, w_out } => pair(w_in) + pair(w_out),
            };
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

impl Dinov2 {
    /// A model of `config` with random weights drawn on the device (benchmarks at real size).
    pub fn random(ctx: &Context, config: Dinov2Config, seed: u64) -> Result<Dinov2> {
        let c = config.clone();
        let d = c.hidden;
        let mut rec = ctx.recorder("dinov2 random init");
        let mut stream = 0u64;
        let mut weight = |rec: &mut Recorder, shape: &[usize], std: f32| -> Result<Tensor> {
            stream += 1;
            Ok(ops::randn(rec, shape, seed, stream, std)?)
        };
        let filled = |n: usize, v: f32| ctx.upload_f32(&[n], &vec![v; n]);
        let mut layers = Vec::with_capacity(c.layers);
        for _ in 0..c.layers {
            layers.push(Layer {
                norm1: (filled(d, 1.0)?, filled(d, 0.0)?),
                qkv: (
                    weight(&mut rec, &[3 * d, d], (d as f32).powf(-0.5))?,
                    filled(3 * d, 0.01)?,
                ),
                out: (
                    weight(&mut rec, &[d, d], (d as f32).powf(-0.5))?,
                    filled(d, 0.0)?,
                ),
                ls1: filled(d, 1.0)?,
                norm2: (filled(d, 1.0)?, filled(d, 0.0)?),
                mlp: Mlp::Gelu {
                    fc1: (
                        weight(&mut rec, &[c.mlp_hidden, d], (d as f32).powf(-0.5))?,
                        filled(c.mlp_hidden, 0.0)?,
                    ),
                    fc2: (
                        weight(
                            &mut rec,
                            &[d, c.mlp_hidden],
                            (c.mlp_hidden as f32).powf(-0.5),
                        )?,
                        filled(d, 0.0)?,
                    ),
                },
                ls2: filled(d, 1.0)?,
            });
            if rec.dispatches() > 200 {
                std::mem::replace(&mut rec, ctx.recorder("dinov2 random init")).submit();
            }
        }
        let kdim = c.channels * c.patch * c.patch;
        let patch_w = weight(
            &mut rec,
            &[d, c.channels, c.patch, c.patch],
            (kdim as f32).powf(-0.5),
        )?;
        rec.submit();
        Ok(Dinov2 {
            patch_w,
            patch_b: filled(d, 0.0)?,
            cls: engine::rng::normal(seed, 1 << 40, 0, d),
            registers: engine::rng::normal(seed, 1 << 41, 0, c.registers * d),
            pos: engine::rng::normal(seed, 1 << 42, 0, (1 + c.grid * c.grid) * d),
            layers,
            norm: (filled(d, 1.0)?, filled(d, 0.0)?),
            config: c,
            ctx: ctx.clone(),
            pos_cache: RefCell::new(HashMap::new()),
            binding_limit: None,
        })
    }
}

impl Dinov2Config {
    /// A Hugging Face `config.json` for this encoder (`Dinov2Model`, GELU MLP).
    pub fn hf_config(&self) -> serde_json::Value {
        serde_json::json!({
            "architectures": ["Dinov2Model"],
            "model_type": "dinov2",
            "hidden_size": self.hidden,
            "num_hidden_layers": self.layers,
            "num_attention_heads": self.heads,
            "mlp_ratio": self.mlp_hidden / self.hidden,
            "patch_size": self.patch,
            "image_size": self.grid * self.patch,
            "num_channels": self.channels,
            "layer_norm_eps": self.eps,
            "hidden_act": "gelu",
            "use_swiglu_ffn": false,
            "layerscale_value": 1.0,
            "qkv_bias": true,
        })
    }

    /// Random `Dinov2Model` weights under Hugging Face's names (host Philox: weights
    /// N(0, 1/fan_in), biases N(0, 0.02²), norm weights 1 + N(0, 0.1²), LayerScale 1 + N(0, 0.1²),
    /// CLS and positions N(0, 1)).
    pub fn hf_random_tensors(&self, seed: u64) -> Vec<crate::checkpoint::NamedTensor> {
        assert!(
            !self.swiglu && self.registers == 0,
            "plain Dinov2Model only"
        );
        let (d, f) = (self.hidden, self.mlp_hidden);
        let mut r = crate::checkpoint::RandomTensors::new(seed);
        let mut push =
            |name: String, shape: Vec<usize>, std: f32, mean: f32| r.push(name, shape, std, mean);
        let inv = |n: usize| (n as f32).powf(-0.5);
        let kdim = self.channels * self.patch * self.patch;
        push(
            "embeddings.patch_embeddings.projection.weight".into(),
            vec![d, self.channels, self.patch, self.patch],
            inv(kdim),
            0.0,
        );
        push(
            "embeddings.patch_embeddings.projection.bias".into(),
            vec![d],
            0.02,
            0.0,
        );
        push("embeddings.cls_token".into(), vec![1, 1, d], 1.0, 0.0);
        push("embeddings.mask_token".into(), vec![1, d], 0.02, 0.0);
        push(
            "embeddings.position_embeddings".into(),
            vec![1, 1 + self.grid * self.grid, d],
            1.0,
            0.0,
        );
        for l in 0..self.layers {
            let p = |s: &str| format!("encoder.layer.{l}.{s}");
            for w in ["query", "key", "value"] {
                push(
                    p(&format!("attention.attention.{w}.weight")),
                    vec![d, d],
                    inv(d),
                    0.0,
                );
                push(
                    p(&format!("attention.attention.{w}.bias")),
                    vec![d],
                    0.02,
                    0.0,
                );
            }
            push(p("attention.output.dense.weight"), vec![d, d], inv(d), 0.0);
            push(p("attention.output.dense.bias"), vec![d], 0.02, 0.0);
            for n in ["norm1", "norm2"] {
                push(p(&format!("{n}.weight")), vec![d], 0.1, 1.0);
                push(p(&format!("{n}.bias")), vec![d], 0.02, 0.0);
            }
            push(p("layer_scale1.lambda1"), vec![d], 0.1, 1.0);
            push(p("layer_scale2.lambda1"), vec![d], 0.1, 1.0);
            push(p("mlp.fc1.weight"), vec![f, d], inv(d), 0.0);
            push(p("mlp.fc1.bias"), vec![f], 0.02, 0.0);
            push(p("mlp.fc2.weight"), vec![d, f], inv(f), 0.0);
            push(p("mlp.fc2.bias"), vec![d], 0.02, 0.0);
        }
        push("layernorm.weight".into(), vec![d], 0.1, 1.0);
        push("layernorm.bias".into(), vec![d], 0.02, 0.0);
        r.tensors
    }
}
