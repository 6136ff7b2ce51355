//! The frozen T5 text encoder, exact to Hugging Face `T5EncoderModel` (docs/models/t5.md):
//!
//! ```text
//! x = E[ids]                                   (host gather, no √d scaling)
//! B[h,i,j] = R[bucket(j − i), h]               (layer 0's table, shared by every layer)
//! per layer:  x += SelfAttn(RMS(x); scale 1, bias B, key mask)
//!             x += FF(RMS(x))      FF = relu(h·Wi)·Wo  (v1.0)  or  (gelu_new(h·Wi0) ⊙ h·Wi1)·Wo
//! y = RMS(x)
//! ```
//! The feed-forward type is decided from the tensor names (`wi` vs `wi_0`/`wi_1`), not from
//! `feed_forward_proj` alone (an early flan-t5-large config names it wrongly).

use std::path::Path;

use engine::ops::{Activation, Epilogue};
use engine::{Context, DType, Recorder, Tensor};
use serde::Deserialize;

use crate::checkpoint::{Checkpoint, Weights};
use crate::error::{input_err, parse_config, Error, Result};
use crate::nn::{Attention, LayerNorm, Linear, Mlp};

#[derive(Clone, Debug, PartialEq, Deserialize)]
pub struct T5Config {
    pub d_model: usize,
    pub d_kv: usize,
    pub num_heads: usize,
    pub d_ff: usize,
    pub num_layers: usize,
    pub vocab_size: usize,
    #[serde(rename = "relative_attention_num_buckets", default = "default_buckets")]
    pub num_buckets: usize,
    #[serde(
        rename = "relative_attention_max_distance",
        default = "default_distance"
    )]
    pub max_distance: usize,
    #[serde(rename = "layer_norm_epsilon", default = "default_eps")]
    pub eps: f32,
    /// Gated-GELU feed-forward (v1.1, flan) rather than ReLU (v1.0): from the tensor names.
    #[serde(skip)]
    pub gated: bool,
}

fn default_buckets() -> usize {
    32
}
fn default_distance() -> usize {
    128
}
fn default_eps() -> f32 {
    1e-6
}

impl T5Config {
    pub fn inner(&self) -> usize {
        self.num_heads * self.d_kv
    }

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

    /// The named presets: `t5-large`, `flan-t5-large`.
    pub fn preset(name: &str) -> Option<T5Config> {
        match name {
            "t5-large" => Some(T5Config::t5_large()),
            "flan-t5-large" => Some(T5Config::flan_t5_large()),
            _ => None,
        }
    }

    pub const PRESETS: &'static str = "t5-large, flan-t5-large";

    /// Multiply-adds ×2 of one encoder pass over `l` tokens (batch 1).
    pub fn flops(&self, l: usize) -> f64 {
        let (d, inner, ff) = (self.d_model as f64, self.inner() as f64, self.d_ff as f64);
        let l = l as f64;
        let ffn = if self.gated { 3.0 } else { 2.0 } * 2.0 * l * d * ff;
        self.num_layers as f64
            * (2.0 * l * d * 3.0 * inner + 4.0 * l * l * inner + 2.0 * l * inner * d + ffn)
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

pub(crate) struct Layer {
    pub ln0: LayerNorm,
    pub attn: Attention,
    pub ln1: LayerNorm,
    pub ff: Mlp,
}

pub struct T5Encoder {
    pub config: T5Config,
    pub(crate) ctx: Context,
    /// Embedding table on the host: t5-large's (131.6 MB in f32) exceeds a 128 MiB binding,
    /// and the gather runs once per instruction.
    pub(crate) embed: Vec<f32>,
    /// Layer 0's relative attention bias, (buckets, heads).
    pub(crate) rel_bias: Vec<f32>,
    pub(crate) layers: Vec<Layer>,
    pub(crate) final_norm: LayerNorm,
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

    /// What every encoder needs of a batch: at least one sequence with an unmasked token each,
    /// ids and masks of the batch length, masks of 0 or 1, ids inside the vocabulary.
    pub fn validate(&self, vocab_size: usize) -> Result<()> {
        let bad = |m: String| input_err("token ids", m);
        if self.ids.is_empty() || self.is_empty() {
            return Err(bad(
                "empty token batch (encode at least one token, e.g. EOS)".into(),
            ));
        }
        if self.mask.len() != self.ids.len() {
            return Err(bad(format!(
                "{} masks for {} sequences",
                self.mask.len(),
                self.ids.len()
            )));
        }
        for (b, (ids, m)) in self.ids.iter().zip(&self.mask).enumerate() {
            if let Some(x) = m.iter().find(|&&x| x > 1) {
                return Err(bad(format!(
                    "sequence {b}: mask value {x} (masks are 0 or 1)"
                )));
            }
            if ids.len() != self.len() || m.len() != self.len() {
                return Err(bad(format!(
                    "sequence {b}: ids and mask must have the batch length {}",
                    self.len()
                )));
            }
            if m.iter().all(|&x| x == 0) {
                return Err(bad(format!("sequence {b} has no unmasked token")));
            }
            if let Some((p, id)) = ids
                .iter()
                .enumerate()
                .find(|(_, &id)| id as usize >= vocab_size)
            {
                return Err(bad(format!(
                    "sequence {b}: token id {id} at position {p} is out of range for a vocabulary of {vocab_size}"
                )));
            }
        }
        Ok(())
    }

    /// The (B, H, L, L) attention of `heads` heads over this batch must fit one storage
    /// binding of `ctx`'s device; the error names the most tokens that would.
    pub fn check_attention_fits(&self, ctx: &Context, heads: usize) -> Result<()> {
        let lim = ctx.limits();
        let limit = lim.max_storage_buffer_binding_size.min(lim.max_buffer_size);
        let per_row = (self.ids.len() * heads * 4) as u64;
        let l = self.len() as u64;
        if per_row * l * l > limit {
            let most = ((limit / per_row) as f64).sqrt() as u64;
            return Err(input_err(
                "token ids",
                format!(
                    "{l} tokens: the attention over them needs {} MB, more than this device binds ({} MB); at most {most} tokens per sequence at batch {}",
                    per_row * l * l / 1_000_000,
                    limit / 1_000_000,
                    self.ids.len()
                ),
            ));
        }
        Ok(())
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

const GATED_WI: &str = "encoder.block.0.layer.1.DenseReluDense.wi_0.weight";
const RELU_WI: &str = "encoder.block.0.layer.1.DenseReluDense.wi.weight";

impl T5Encoder {
    /// Loads the encoder of a Hugging Face T5 folder (decoder tensors are ignored).
    pub fn load(ctx: &Context, folder: &Path) -> Result<T5Encoder> {
        let ck = Checkpoint::open(folder)?;
        let gated = match (ck.has(GATED_WI), ck.has(RELU_WI)) {
            (true, _) => true,
            (false, true) => false,
            _ => {
                return Err(Error::Missing {
                    folder: folder.display().to_string(),
                    name: format!("{RELU_WI} (or wi_0/wi_1)"),
                })
            }
        };
        let cfg = T5Config {
            gated,
            ..parse_config(&folder.join("config.json"), ck.config()?)?
        };
        let w = Weights::new(ctx, &ck);
        let (d, inner, ff) = (cfg.d_model, cfg.inner(), cfg.d_ff);
        let embed_name = if ck.has("shared.weight") {
            "shared.weight"
        } else {
            "encoder.embed_tokens.weight"
        };
        let mut layers = Vec::with_capacity(cfg.num_layers);
        for l in 0..cfg.num_layers {
            let p = |s: &str| format!("encoder.block.{l}.{s}");
            let sa = |x: &str| p(&format!("layer.0.SelfAttention.{x}"));
            let dense = |x: &str| p(&format!("layer.1.DenseReluDense.{x}"));
            let wo = Linear::load_no_bias(&w, &dense("wo"), d, ff)?;
            let ff = if gated {
                Mlp::Gated {
                    up: Linear::fused(&w, &[dense("wi_0"), dense("wi_1")], d, false)?,
                    down: wo,
                    act: Activation::GeluTanh,
                }
            } else {
                Mlp::Plain {
                    fc1: Linear::load_no_bias(&w, &dense("wi"), ff, d)?,
                    fc2: wo,
                    act: Activation::Relu,
                }
            };
            layers.push(Layer {
                ln0: LayerNorm::t5_rms(&w, &p("layer.0.layer_norm.weight"), d, cfg.eps)?,
                attn: Attention {
                    q: Linear::fused(&w, &[sa("q"), sa("k"), sa("v")], d, false)?,
                    kv: None,
                    o: Linear::load_no_bias(&w, &sa("o"), d, inner)?,
                    heads: cfg.num_heads,
                    head_dim: cfg.d_kv,
                    // T5 folds 1/√d_kv into its initialisation
                    scale: 1.0,
                },
                ln1: LayerNorm::t5_rms(&w, &p("layer.1.layer_norm.weight"), d, cfg.eps)?,
                ff,
            });
        }
        Ok(T5Encoder {
            embed: w.host(embed_name, &[cfg.vocab_size, d])?,
            rel_bias: w.host(
                "encoder.block.0.layer.0.SelfAttention.relative_attention_bias.weight",
                &[cfg.num_buckets, cfg.num_heads],
            )?,
            layers,
            final_norm: LayerNorm::t5_rms(&w, "encoder.final_layer_norm.weight", d, cfg.eps)?,
            config: cfg,
            ctx: ctx.clone(),
            fingerprint: ck.model_fingerprint(ctx),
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
        batch.validate(self.config.vocab_size)?;
        // the (B or 1, H, L, L) position bias and attention scores must fit one binding
        batch.check_attention_fits(&self.ctx, self.config.num_heads)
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
        for &id in batch.ids.iter().flatten() {
            x_host.extend_from_slice(&self.embed[id as usize * d..(id as usize + 1) * d]);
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
            let h = layer.ln0.forward(rec, &x)?;
            x = layer.attn.self_attention(
                rec,
                &h,
                bsz,
                l,
                Some(&bias),
                Some(&mask),
                Epilogue::residual(&x),
            )?;
            let h = layer.ln1.forward(rec, &x)?;
            x = layer.ff.forward(rec, &h, Epilogue::residual(&x))?;
            if keep_hidden {
                hidden.push(x.clone());
            }
        }
        let y = self.final_norm.forward(rec, &x)?;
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
        self.layers
            .iter()
            .map(|l| l.ln0.bytes() + l.attn.bytes() + l.ln1.bytes() + l.ff.bytes())
            .sum::<u64>()
            + self.final_norm.bytes()
    }

    pub fn weight_dtype(&self) -> DType {
        self.layers
            .first()
            .map(|l| l.attn.q.w.dtype())
            .unwrap_or(DType::F32)
    }
}
