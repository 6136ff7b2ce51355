//! The frozen T5 text encoder (../shared/spec/models.md §2), exact to Hugging Face
//! `T5EncoderModel`:
//!
//! ```text
//! x = E[ids]                                   (CPU gather, no √d scaling)
//! B[h,i,j] = R[bucket(j − i), h]               (layer 0's table, shared by every layer)
//! per layer:  h = RMS(x);  x += Attn(h·Wq, h·Wk, h·Wv; scale 1, bias B, key mask)·Wo
//!             h = RMS(x);  x += relu(h·Wi)·Wo            (v1.0)
//!                     or   x += (gelu_new(h·Wi0) ⊙ h·Wi1)·Wo   (v1.1 / flan)
//! y = RMS(x)
//! ```
//! The feed-forward type is decided from the tensor names (`wi` vs `wi_0`/`wi_1`), not from
//! `feed_forward_proj` alone (an early flan-t5-large config names it wrongly).

use std::path::Path;

use engine::ops::{self, Activation, Epilogue};
use engine::{Context, DType, Recorder, Tensor};

use crate::checkpoint::{Checkpoint, CheckpointError, Result};

#[derive(Clone, Debug, PartialEq)]
pub struct T5Config {
    pub d_model: usize,
    pub d_kv: usize,
    pub num_heads: usize,
    pub d_ff: usize,
    pub num_layers: usize,
    pub vocab_size: usize,
    pub num_buckets: usize,
    pub max_distance: usize,
    pub eps: f32,
    pub gated: bool,
}

impl T5Config {
    fn from_json(v: &serde_json::Value, ckpt: &Checkpoint) -> Result<T5Config> {
        let folder = ckpt.folder.display().to_string();
        let field = |k: &str| -> Result<usize> {
            v[k].as_u64()
                .map(|x| x as usize)
                .ok_or_else(|| CheckpointError::File {
                    path: format!("{folder}/config.json"),
                    message: format!("missing integer field `{k}`"),
                })
        };
        let gated = if ckpt.has("encoder.block.0.layer.1.DenseReluDense.wi_0.weight") {
            true
        } else if ckpt.has("encoder.block.0.layer.1.DenseReluDense.wi.weight") {
            false
        } else {
            return Err(CheckpointError::Missing {
                folder,
                name: "encoder.block.0.layer.1.DenseReluDense.wi.weight (or wi_0/wi_1)".into(),
            });
        };
        Ok(T5Config {
            d_model: field("d_model")?,
            d_kv: field("d_kv")?,
            num_heads: field("num_heads")?,
            d_ff: field("d_ff")?,
            num_layers: field("num_layers")?,
            vocab_size: field("vocab_size")?,
            num_buckets: v["relative_attention_num_buckets"].as_u64().unwrap_or(32) as usize,
            max_distance: v["relative_attention_max_distance"].as_u64().unwrap_or(128) as usize,
            eps: v["layer_norm_epsilon"].as_f64().unwrap_or(1e-6) as f32,
            gated,
        })
    }

    pub fn inner(&self) -> usize {
        self.num_heads * self.d_kv
    }
}

/// HF `T5Attention._relative_position_bucket`, bidirectional, in torch's float32 arithmetic.
/// `rel` = key position − query position.
pub fn relative_position_bucket(rel: i64, num_buckets: usize, max_distance: usize) -> usize {
    let nb = (num_buckets / 2) as i64;
    let mut ret = if rel > 0 { nb } else { 0 };
    let n = rel.abs();
    let max_exact = nb / 2;
    if n < max_exact {
        return (ret + n) as usize;
    }
    let large = ((n as f32 / max_exact as f32).ln()
        / ((max_distance as f64 / max_exact as f64).ln() as f32)
        * (nb - max_exact) as f32) as i64;
    ret += (max_exact + large).min(nb - 1);
    ret as usize
}

enum FeedForward {
    Relu { wi: Tensor, wo: Tensor },
    Gated { wi01: Tensor, wo: Tensor },
}

struct Layer {
    ln0: Tensor,
    wqkv: Tensor,
    wo: Tensor,
    ln1: Tensor,
    ff: FeedForward,
}

pub struct T5Encoder {
    pub config: T5Config,
    ctx: Context,
    /// Embedding table on the host: t5-large's (131.6 MB in f32) exceeds a 128 MiB binding,
    /// and the gather runs once per instruction.
    embed: Vec<f32>,
    /// Layer 0's relative attention bias, (buckets, heads).
    rel_bias: Vec<f32>,
    layers: Vec<Layer>,
    final_norm: Tensor,
    /// Digest of the weights (for feature caches).
    pub fingerprint: u64,
}

/// A right-padded batch of token ids.
#[derive(Clone, Debug, PartialEq)]
pub struct TokenBatch {
    pub ids: Vec<Vec<u32>>,
    pub mask: Vec<Vec<u32>>,
}

impl TokenBatch {
    /// Pads sequences of different lengths on the right with id 0, mask 0.
    pub fn pad(seqs: &[Vec<u32>]) -> TokenBatch {
        let l = seqs.iter().map(Vec::len).max().unwrap_or(0);
        let ids = seqs
            .iter()
            .map(|s| {
                s.iter()
                    .copied()
                    .chain(std::iter::repeat(0))
                    .take(l)
                    .collect()
            })
            .collect();
        let mask = seqs
            .iter()
            .map(|s| (0..l).map(|i| (i < s.len()) as u32).collect())
            .collect();
        TokenBatch { ids, mask }
    }
    pub fn len(&self) -> usize {
        self.ids.first().map_or(0, Vec::len)
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl T5Encoder {
    /// Loads the encoder of a Hugging Face T5 folder (decoder tensors are ignored).
    pub fn load(ctx: &Context, folder: &Path) -> Result<T5Encoder> {
        let ckpt = Checkpoint::open(folder)?;
        let cfg = T5Config::from_json(&ckpt.config()?, &ckpt)?;
        let (d, inner, ff) = (cfg.d_model, cfg.inner(), cfg.d_ff);
        let embed_name = if ckpt.has("shared.weight") {
            "shared.weight"
        } else {
            "encoder.embed_tokens.weight"
        };
        let embed = ckpt.f32s(embed_name, &[cfg.vocab_size, d])?;
        let rel_bias = ckpt.f32s(
            "encoder.block.0.layer.0.SelfAttention.relative_attention_bias.weight",
            &[cfg.num_buckets, cfg.num_heads],
        )?;
        let mut layers = Vec::with_capacity(cfg.num_layers);
        for l in 0..cfg.num_layers {
            let p = |s: &str| format!("encoder.block.{l}.{s}");
            let sa = |w: &str| p(&format!("layer.0.SelfAttention.{w}.weight"));
            let ffn = if cfg.gated {
                FeedForward::Gated {
                    wi01: ckpt.concat_rows(
                        ctx,
                        &[
                            p("layer.1.DenseReluDense.wi_0.weight"),
                            p("layer.1.DenseReluDense.wi_1.weight"),
                        ],
                        &[d],
                    )?,
                    wo: ckpt.tensor(ctx, &p("layer.1.DenseReluDense.wo.weight"), &[d, ff])?,
                }
            } else {
                FeedForward::Relu {
                    wi: ckpt.tensor(ctx, &p("layer.1.DenseReluDense.wi.weight"), &[ff, d])?,
                    wo: ckpt.tensor(ctx, &p("layer.1.DenseReluDense.wo.weight"), &[d, ff])?,
                }
            };
            layers.push(Layer {
                ln0: ckpt.tensor(ctx, &p("layer.0.layer_norm.weight"), &[d])?,
                wqkv: ckpt.concat_rows(ctx, &[sa("q"), sa("k"), sa("v")], &[d])?,
                wo: ckpt.tensor(ctx, &sa("o"), &[d, inner])?,
                ln1: ckpt.tensor(ctx, &p("layer.1.layer_norm.weight"), &[d])?,
                ff: ffn,
            });
        }
        let final_norm = ckpt.tensor(ctx, "encoder.final_layer_norm.weight", &[d])?;
        Ok(T5Encoder {
            config: cfg,
            ctx: ctx.clone(),
            embed,
            rel_bias,
            layers,
            final_norm,
            fingerprint: ckpt.fingerprint,
        })
    }

    /// Position bias (1, H, L, L), `[h, i, j] = R[bucket(j − i), h]`.
    pub fn position_bias(&self, l: usize) -> Vec<f32> {
        let h = self.config.num_heads;
        let mut out = vec![0f32; h * l * l];
        for i in 0..l {
            for j in 0..l {
                let b = relative_position_bucket(
                    j as i64 - i as i64,
                    self.config.num_buckets,
                    self.config.max_distance,
                );
                for hh in 0..h {
                    out[(hh * l + i) * l + j] = self.rel_bias[b * h + hh];
                }
            }
        }
        out
    }

    fn check(&self, batch: &TokenBatch) -> Result<()> {
        let bad = |m: String| CheckpointError::File {
            path: self.ctx.adapter_info().name.clone(),
            message: m,
        };
        if batch.ids.is_empty() || batch.is_empty() {
            return Err(bad(
                "empty token batch (encode at least one token, e.g. EOS)".into(),
            ));
        }
        for (b, (ids, m)) in batch.ids.iter().zip(&batch.mask).enumerate() {
            if ids.len() != batch.len() || m.len() != batch.len() {
                return Err(bad(format!(
                    "sequence {b}: ids and mask must have the batch length {}",
                    batch.len()
                )));
            }
            if m.iter().all(|&x| x == 0) {
                return Err(bad(format!("sequence {b} has no unmasked token")));
            }
            if let Some((p, id)) = ids
                .iter()
                .enumerate()
                .find(|(_, &id)| id as usize >= self.config.vocab_size)
            {
                return Err(bad(format!("sequence {b}: token id {id} at position {p} is out of range for a vocabulary of {}", self.config.vocab_size)));
            }
        }
        Ok(())
    }

    /// Records the encoder into `rec`; returns `last_hidden_state` (B, L, D) and, when
    /// `keep_hidden`, the hidden states HF returns (embeddings, then each block's output; the
    /// last block's is before the final norm, HF's final entry is the returned state).
    pub fn forward(
        &self,
        rec: &mut Recorder,
        batch: &TokenBatch,
        keep_hidden: bool,
    ) -> Result<(Tensor, Vec<Tensor>)> {
        self.check(batch)?;
        let c = &self.config;
        let (bsz, l, d) = (batch.ids.len(), batch.len(), c.d_model);
        let mut x_host = Vec::with_capacity(bsz * l * d);
        for ids in &batch.ids {
            for &id in ids {
                x_host.extend_from_slice(&self.embed[id as usize * d..(id as usize + 1) * d]);
            }
        }
        let mut x = self.ctx.upload_f32(&[bsz, l, d], &x_host)?;
        let bias = self
            .ctx
            .upload_f32(&[1, c.num_heads, l, l], &self.position_bias(l))?;
        let mask_host: Vec<u32> = batch.mask.iter().flatten().copied().collect();
        let mask = self.ctx.upload_u32(&[bsz, l], &mask_host)?;
        let mut hidden = Vec::new();
        if keep_hidden {
            hidden.push(x.clone());
        }
        for layer in &self.layers {
            let h = ops::rms_norm(rec, &x, &layer.ln0, c.eps)?;
            let qkv = ops::linear(rec, &h, &layer.wqkv, None, Epilogue::default())?;
            let a = ops::fused_self_attention(
                rec,
                &qkv,
                bsz,
                l,
                c.num_heads,
                c.d_kv,
                1.0,
                Some(&bias),
                Some(&mask),
            )?;
            x = ops::linear(rec, &a, &layer.wo, None, Epilogue::residual(&x))?;
            let h = ops::rms_norm(rec, &x, &layer.ln1, c.eps)?;
            x = match &layer.ff {
                FeedForward::Relu { wi, wo } => {
                    let f = ops::linear(rec, &h, wi, None, Epilogue::act(Activation::Relu))?;
                    ops::linear(rec, &f, wo, None, Epilogue::residual(&x))?
                }
                FeedForward::Gated { wi01, wo } => {
                    let g = ops::linear(rec, &h, wi01, None, Epilogue::default())?;
                    let f = ops::gated(rec, &g, Activation::GeluTanh)?;
                    ops::linear(rec, &f, wo, None, Epilogue::residual(&x))?
                }
            };
            if keep_hidden {
                hidden.push(x.clone());
            }
        }
        let y = ops::rms_norm(rec, &x, &self.final_norm, c.eps)?;
        Ok((y, hidden))
    }

    /// One batch encoded with one submit; `last_hidden_state` (B, L, D) as host f32.
    pub fn encode(&self, batch: &TokenBatch) -> Result<Vec<f32>> {
        let mut rec = self.ctx.recorder("t5 encode");
        let (y, _) = self.forward(&mut rec, batch, false)?;
        let r = rec.read(&y);
        rec.submit();
        Ok(r.wait()?)
    }

    /// Bytes of weights on the device.
    pub fn weight_bytes(&self) -> u64 {
        let ff = |f: &FeedForward| match f {
            FeedForward::Relu { wi, wo } => wi.bytes() + wo.bytes(),
            FeedForward::Gated { wi01, wo } => wi01.bytes() + wo.bytes(),
        };
        self.layers
            .iter()
            .map(|l| l.ln0.bytes() + l.wqkv.bytes() + l.wo.bytes() + l.ln1.bytes() + ff(&l.ff))
            .sum::<u64>()
            + self.final_norm.bytes()
    }

    pub fn weight_dtype(&self) -> DType {
        self.layers
            .first()
            .map(|l| l.wqkv.dtype())
            .unwrap_or(DType::F32)
    }
}

impl T5Config {
    /// `google-t5/t5-large` (v1.0, ReLU feed-forward).
    pub fn t5_large() -> T5Config {
        T5Config {
            d_model: 1024,
            d_kv: 64,
            num_heads: 16,
            d_ff: 4096,
            num_layers: 24,
            vocab_size: 32128,
            num_buckets: 32,
            max_distance: 128,
            eps: 1e-6,
            gated: false,
        }
    }
    /// `google/flan-t5-large` (gated GELU feed-forward).
    pub fn flan_t5_large() -> T5Config {
        T5Config {
            d_ff: 2816,
            gated: true,
            ..T5Config::t5_large()
        }
    }

    /// Multiply-adds ×2 of one encoder pass over `l` tokens (batch 1).
    pub fn flops(&self, l: usize) -> f64 {
        let (d, inner, ff) = (self.d_model as f64, self.inner() as f64, self.d_ff as f64);
        let l = l as f64;
        let ffn = if self.gated { 3.0 } else { 2.0 } * 2.0 * l * d * ff;
        self.num_layers as f64
            * (2.0 * l * d * 3.0 * inner + 4.0 * l * l * inner + 2.0 * l * inner * d + ffn)
    }
}

impl T5Encoder {
    /// An encoder of `config` with random weights (normal, std 1/√fan_in, drawn on the device by
    /// the engine's counter-based RNG), for benchmarks at real sizes without a download.
    pub fn random(ctx: &Context, config: T5Config, seed: u64) -> Result<T5Encoder> {
        let c = &config;
        let (d, inner, ff) = (c.d_model, c.inner(), c.d_ff);
        let mut rec = ctx.recorder("t5 random init");
        let mut stream = 0u64;
        let mut weight = |rec: &mut Recorder, shape: &[usize], std: f32| -> Result<Tensor> {
            stream += 1;
            Ok(ops::randn(rec, shape, seed, stream, std)?)
        };
        let ones = |n: usize| ctx.upload_f32(&[n], &vec![1.0; n]);
        let mut layers = Vec::with_capacity(c.num_layers);
        for _ in 0..c.num_layers {
            let ffn = if c.gated {
                FeedForward::Gated {
                    wi01: weight(&mut rec, &[2 * ff, d], (d as f32).powf(-0.5))?,
                    wo: weight(&mut rec, &[d, ff], (ff as f32).powf(-0.5))?,
                }
            } else {
                FeedForward::Relu {
                    wi: weight(&mut rec, &[ff, d], (d as f32).powf(-0.5))?,
                    wo: weight(&mut rec, &[d, ff], (ff as f32).powf(-0.5))?,
                }
            };
            layers.push(Layer {
                ln0: ones(d)?,
                wqkv: weight(&mut rec, &[3 * inner, d], (d as f32).powf(-0.5))?,
                wo: weight(&mut rec, &[d, inner], (inner as f32).powf(-0.5))?,
                ln1: ones(d)?,
                ff: ffn,
            });
            // keep the recorder's uniform arena and kept buffers bounded
            if rec.dispatches() > 200 {
                std::mem::replace(&mut rec, ctx.recorder("t5 random init")).submit();
            }
        }
        rec.submit();
        let embed = engine::rng::normal(seed, 0, 0, c.vocab_size * d);
        let rel_bias = engine::rng::normal(seed, 1 << 32, 0, c.num_buckets * c.num_heads);
        Ok(T5Encoder {
            config,
            ctx: ctx.clone(),
            embed,
            rel_bias,
            layers,
            final_norm: ones(d)?,
            fingerprint: seed,
        })
    }
}

impl T5Config {
    /// A Hugging Face `config.json` for this encoder.
    pub fn hf_config(&self) -> serde_json::Value {
        serde_json::json!({
            "architectures": ["T5EncoderModel"],
            "model_type": "t5",
            "d_model": self.d_model,
            "d_kv": self.d_kv,
            "num_heads": self.num_heads,
            "d_ff": self.d_ff,
            "num_layers": self.num_layers,
            "vocab_size": self.vocab_size,
            "relative_attention_num_buckets": self.num_buckets,
            "relative_attention_max_distance": self.max_distance,
            "layer_norm_epsilon": self.eps,
            "feed_forward_proj": if self.gated { "gated-gelu" } else { "relu" },
            "is_gated_act": self.gated,
        })
    }

    /// Random encoder weights under Hugging Face's names (host Philox; weights N(0, 1/fan_in),
    /// norm weights 1 + N(0, 0.1²), embeddings and position bias N(0, 1)), so a small T5 can be
    /// written as a standard folder.
    pub fn hf_random_tensors(&self, seed: u64) -> Vec<crate::checkpoint::NamedTensor> {
        let (d, inner, ff) = (self.d_model, self.inner(), self.d_ff);
        let mut r = crate::checkpoint::RandomTensors::new(seed);
        let mut push =
            |name: String, shape: Vec<usize>, std: f32, mean: f32| r.push(name, shape, std, mean);
        push("shared.weight".into(), vec![self.vocab_size, d], 1.0, 0.0);
        push(
            "encoder.block.0.layer.0.SelfAttention.relative_attention_bias.weight".into(),
            vec![self.num_buckets, self.num_heads],
            0.5,
            0.0,
        );
        let inv = |n: usize| (n as f32).powf(-0.5);
        for l in 0..self.num_layers {
            let p = |s: &str| format!("encoder.block.{l}.{s}");
            for w in ["q", "k", "v"] {
                push(
                    p(&format!("layer.0.SelfAttention.{w}.weight")),
                    vec![inner, d],
                    inv(d),
                    0.0,
                );
            }
            push(
                p("layer.0.SelfAttention.o.weight"),
                vec![d, inner],
                inv(inner),
                0.0,
            );
            push(p("layer.0.layer_norm.weight"), vec![d], 0.1, 1.0);
            if self.gated {
                push(
                    p("layer.1.DenseReluDense.wi_0.weight"),
                    vec![ff, d],
                    inv(d),
                    0.0,
                );
                push(
                    p("layer.1.DenseReluDense.wi_1.weight"),
                    vec![ff, d],
                    inv(d),
                    0.0,
                );
            } else {
                push(
                    p("layer.1.DenseReluDense.wi.weight"),
                    vec![ff, d],
                    inv(d),
                    0.0,
                );
            }
            push(
                p("layer.1.DenseReluDense.wo.weight"),
                vec![d, ff],
                inv(ff),
                0.0,
            );
            push(p("layer.1.layer_norm.weight"), vec![d], 0.1, 1.0);
        }
        push("encoder.final_layer_norm.weight".into(), vec![d], 0.1, 1.0);
        r.tensors
    }
}
