//! A BERT text encoder, exact to Hugging Face `BertModel` (transformers 4.53.3, absolute
//! positions, eager attention; docs/models/bert.md). Post-LN blocks:
//!
//! ```text
//! x = LN_emb(W[ids] + T[0] + P[0..L])          (host gather; token type 0 everywhere)
//! per layer:  x = LN1(x + Wo·SelfAttn(x; scale 1/√hd, key mask))
//!             x = LN2(x + W2·gelu_erf(W1·x))
//! y = x                                         (last_hidden_state; no final norm, no pooler)
//! ```
//! all-MiniLM-L6-v2 (sentence-transformers) is this model; its token embeddings are
//! `last_hidden_state`. The checkpoint may carry the `bert.` prefix of the task heads'
//! classes (`BertForMaskedLM`, ...): it is detected and the heads are ignored.

use std::path::Path;

use engine::ops::{Activation, Epilogue};
use engine::{Context, DType, Recorder, Tensor};
use serde::Deserialize;

use crate::checkpoint::{Checkpoint, Weights};
use crate::error::{file_err, input_err, parse_config, Result};
use crate::nn::{Attention, LayerNorm, Linear, Mlp};
use crate::t5::TokenBatch;

#[derive(Clone, Debug, PartialEq, Deserialize)]
pub struct BertConfig {
    pub hidden_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub intermediate_size: usize,
    pub vocab_size: usize,
    pub max_position_embeddings: usize,
    #[serde(default = "default_type_vocab")]
    pub type_vocab_size: usize,
    #[serde(default = "default_eps")]
    pub layer_norm_eps: f32,
    #[serde(default = "default_act")]
    pub hidden_act: String,
    #[serde(default = "default_position_type")]
    pub position_embedding_type: String,
}

fn default_type_vocab() -> usize {
    2
}
fn default_eps() -> f32 {
    1e-12
}
fn default_act() -> String {
    "gelu".into()
}
fn default_position_type() -> String {
    "absolute".into()
}

impl BertConfig {
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }

    /// `sentence-transformers/all-MiniLM-L6-v2`.
    pub fn minilm_l6() -> BertConfig {
        BertConfig {
            hidden_size: 384,
            num_hidden_layers: 6,
            num_attention_heads: 12,
            intermediate_size: 1536,
            vocab_size: 30522,
            max_position_embeddings: 512,
            type_vocab_size: 2,
            layer_norm_eps: 1e-12,
            hidden_act: "gelu".into(),
            position_embedding_type: "absolute".into(),
        }
    }

    /// Multiply-adds ×2 of one encoder pass over `l` tokens (batch 1).
    pub fn flops(&self, l: usize) -> f64 {
        let (d, f, l) = (
            self.hidden_size as f64,
            self.intermediate_size as f64,
            l as f64,
        );
        self.num_hidden_layers as f64
            * (2.0 * l * d * 4.0 * d + 4.0 * l * l * d + 2.0 * 2.0 * l * d * f)
    }

    /// The activations this implementation runs: HF `gelu` (erf) and `gelu_new` (tanh).
    fn activation(&self, config: &Path) -> Result<Activation> {
        match self.hidden_act.as_str() {
            "gelu" => Ok(Activation::Gelu),
            "gelu_new" | "gelu_pytorch_tanh" => Ok(Activation::GeluTanh),
            "relu" => Ok(Activation::Relu),
            other => Err(file_err(
                config.display(),
                format!("hidden_act {other:?} is not supported (gelu, gelu_new, relu)"),
            )),
        }
    }
}

pub(crate) struct Layer {
    pub attn: Attention,
    pub ln1: LayerNorm,
    pub mlp: Mlp,
    pub ln2: LayerNorm,
}

pub struct BertEncoder {
    pub config: BertConfig,
    pub(crate) ctx: Context,
    /// Word, position and token-type tables on the host (the gather runs once per instruction).
    pub(crate) word: Vec<f32>,
    pub(crate) position: Vec<f32>,
    pub(crate) token_type: Vec<f32>,
    pub(crate) embed_norm: LayerNorm,
    pub(crate) layers: Vec<Layer>,
    /// Digest of the weights (for feature caches).
    pub fingerprint: u64,
}

impl BertEncoder {
    /// Loads a Hugging Face BERT folder (config.json and model.safetensors, sharded or not).
    pub fn load(ctx: &Context, folder: &Path) -> Result<BertEncoder> {
        Self::load_as(ctx, folder, false)
    }

    /// [`BertEncoder::load`], with every weight uploaded as f32 when `f32` (to train it).
    pub fn load_as(ctx: &Context, folder: &Path, f32: bool) -> Result<BertEncoder> {
        let ck = Checkpoint::open(folder)?;
        let ck = if f32 { ck.as_f32() } else { ck };
        let cfg_path = folder.join("config.json");
        let cfg: BertConfig = parse_config(&cfg_path, ck.config()?)?;
        if cfg.position_embedding_type != "absolute" {
            return Err(file_err(
                cfg_path.display(),
                format!(
                    "position_embedding_type {:?}: only \"absolute\" is supported",
                    cfg.position_embedding_type
                ),
            ));
        }
        if cfg.num_attention_heads == 0 || cfg.hidden_size % cfg.num_attention_heads != 0 {
            return Err(file_err(
                cfg_path.display(),
                format!(
                    "hidden_size {} is not a multiple of num_attention_heads {}",
                    cfg.hidden_size, cfg.num_attention_heads
                ),
            ));
        }
        let act = cfg.activation(&cfg_path)?;
        let root = if ck.has("bert.embeddings.word_embeddings.weight") {
            "bert."
        } else {
            ""
        };
        let w = Weights::new(ctx, &ck);
        let (d, f, eps) = (cfg.hidden_size, cfg.intermediate_size, cfg.layer_norm_eps);
        let n = |s: &str| format!("{root}{s}");
        let mut layers = Vec::with_capacity(cfg.num_hidden_layers);
        for l in 0..cfg.num_hidden_layers {
            let p = |s: &str| n(&format!("encoder.layer.{l}.{s}"));
            let sa = |x: &str| p(&format!("attention.self.{x}"));
            layers.push(Layer {
                attn: Attention {
                    q: Linear::fused(&w, &[sa("query"), sa("key"), sa("value")], d, true)?,
                    kv: None,
                    o: Linear::load(&w, &p("attention.output.dense"), d, d)?,
                    heads: cfg.num_attention_heads,
                    head_dim: cfg.head_dim(),
                    scale: 1.0 / (cfg.head_dim() as f32).sqrt(),
                },
                ln1: LayerNorm::load(&w, &p("attention.output.LayerNorm"), d, eps)?,
                mlp: Mlp::Plain {
                    fc1: Linear::load(&w, &p("intermediate.dense"), f, d)?,
                    fc2: Linear::load(&w, &p("output.dense"), d, f)?,
                    act,
                },
                ln2: LayerNorm::load(&w, &p("output.LayerNorm"), d, eps)?,
            });
        }
        Ok(BertEncoder {
            word: w.host(
                &n("embeddings.word_embeddings.weight"),
                &[cfg.vocab_size, d],
            )?,
            position: w.host(
                &n("embeddings.position_embeddings.weight"),
                &[cfg.max_position_embeddings, d],
            )?,
            token_type: w.host(
                &n("embeddings.token_type_embeddings.weight"),
                &[cfg.type_vocab_size, d],
            )?,
            embed_norm: LayerNorm::load(&w, &n("embeddings.LayerNorm"), d, eps)?,
            layers,
            config: cfg,
            ctx: ctx.clone(),
            fingerprint: ck.model_fingerprint(ctx),
        })
    }

    fn check(&self, batch: &TokenBatch) -> Result<()> {
        let c = &self.config;
        batch.validate(c.vocab_size)?;
        if batch.len() > c.max_position_embeddings {
            return Err(input_err(
                "token ids",
                format!(
                    "{} tokens; this encoder takes at most {} (max_position_embeddings)",
                    batch.len(),
                    c.max_position_embeddings
                ),
            ));
        }
        batch.check_attention_fits(&self.ctx, c.num_attention_heads)
    }

    /// `(W[id] + T[0]) + P[i]` per token, in HF's order of additions: (B, L, D) on the host.
    fn embeddings(&self, batch: &TokenBatch) -> Vec<f32> {
        let d = self.config.hidden_size;
        let mut x = Vec::with_capacity(batch.ids.len() * batch.len() * d);
        for ids in &batch.ids {
            for (i, &id) in ids.iter().enumerate() {
                let word = &self.word[id as usize * d..][..d];
                let pos = &self.position[i * d..][..d];
                let typ = &self.token_type[..d];
                x.extend((0..d).map(|k| (word[k] + typ[k]) + pos[k]));
            }
        }
        x
    }

    /// Records the encoder into `rec`; returns `last_hidden_state` (B, L, D) and, when
    /// `keep_hidden`, HF's hidden states (the embeddings' output, then each layer's).
    pub fn forward(
        &self,
        rec: &mut Recorder,
        batch: &TokenBatch,
        keep_hidden: bool,
    ) -> Result<(Tensor, Vec<Tensor>)> {
        self.check(batch)?;
        let (bsz, l, d) = (batch.ids.len(), batch.len(), self.config.hidden_size);
        let e = self.ctx.upload_f32(&[bsz, l, d], &self.embeddings(batch))?;
        let mask_host: Vec<u32> = batch.mask.iter().flatten().copied().collect();
        let mask = self.ctx.upload_u32(&[bsz, l], &mask_host)?;
        let mut x = self.embed_norm.forward(rec, &e)?;
        let mut hidden = Vec::new();
        if keep_hidden {
            hidden.push(x.clone());
        }
        for layer in &self.layers {
            let a = layer.attn.self_attention(
                rec,
                &x,
                bsz,
                l,
                None,
                Some(&mask),
                Epilogue::residual(&x),
            )?;
            x = layer.ln1.forward(rec, &a)?;
            let h = layer.mlp.forward(rec, &x, Epilogue::residual(&x))?;
            x = layer.ln2.forward(rec, &h)?;
            if keep_hidden {
                hidden.push(x.clone());
            }
        }
        Ok((x, hidden))
    }

    /// One batch encoded with one submit; `last_hidden_state` (B, L, D) as host f32.
    pub fn encode(&self, batch: &TokenBatch) -> Result<Vec<f32>> {
        let mut rec = self.ctx.recorder("bert encode");
        let (y, _) = self.forward(&mut rec, batch, false)?;
        let r = rec.read(&y);
        rec.submit();
        Ok(r.wait()?)
    }

    /// Bytes of weights on the device.
    pub fn weight_bytes(&self) -> u64 {
        self.layers
            .iter()
            .map(|l| l.attn.bytes() + l.ln1.bytes() + l.mlp.bytes() + l.ln2.bytes())
            .sum::<u64>()
            + self.embed_norm.bytes()
    }

    pub fn weight_dtype(&self) -> DType {
        self.layers
            .first()
            .map(|l| l.attn.q.w.dtype())
            .unwrap_or(DType::F32)
    }
}
