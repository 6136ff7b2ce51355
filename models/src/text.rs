//! The frozen text encoders a policy may read its instruction with: T5's encoder or BERT (e.g.
//! all-MiniLM-L6-v2). Both give token-level last hidden states (B, L, D) with padding masked;
//! the folder's config.json `model_type` decides which (`t5`, `bert`), or, without one, the
//! tensor names.

use std::path::Path;

use engine::{Context, DType, Recorder, Tensor};

use crate::bert::BertEncoder;
use crate::checkpoint::Checkpoint;
use crate::error::{file_err, Result};
use crate::t5::{T5Encoder, TokenBatch};

pub enum TextEncoder {
    T5(T5Encoder),
    Bert(BertEncoder),
}

impl TextEncoder {
    /// Loads the encoder of a Hugging Face folder.
    pub fn load(ctx: &Context, folder: &Path) -> Result<TextEncoder> {
        let cfg_path = folder.join("config.json");
        let text =
            std::fs::read_to_string(&cfg_path).map_err(|e| file_err(cfg_path.display(), e))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| file_err(cfg_path.display(), e))?;
        let kind = match v.get("model_type") {
            Some(serde_json::Value::String(t)) => t.clone(),
            Some(other) => {
                return Err(file_err(
                    cfg_path.display(),
                    format!("`model_type`: expected a string, found {other}"),
                ))
            }
            // without a model_type: BERT's embedding table names it
            None => {
                let ck = Checkpoint::open(folder)?;
                let bert = ck.has("embeddings.word_embeddings.weight")
                    || ck.has("bert.embeddings.word_embeddings.weight");
                if bert { "bert" } else { "t5" }.to_string()
            }
        };
        match kind.as_str() {
            "t5" | "mt5" | "umt5" => Ok(TextEncoder::T5(T5Encoder::load(ctx, folder)?)),
            "bert" => Ok(TextEncoder::Bert(BertEncoder::load(ctx, folder)?)),
            other => Err(file_err(
                folder.join("config.json").display(),
                format!("model_type {other:?} is not a text encoder paravla runs (t5, bert)"),
            )),
        }
    }

    /// `t5` or `bert`.
    pub fn kind(&self) -> &'static str {
        match self {
            TextEncoder::T5(_) => "t5",
            TextEncoder::Bert(_) => "bert",
        }
    }

    /// Width of the token features.
    pub fn width(&self) -> usize {
        match self {
            TextEncoder::T5(e) => e.config.d_model,
            TextEncoder::Bert(e) => e.config.hidden_size,
        }
    }

    /// The longest token sequence the encoder takes, where it has a limit.
    pub fn max_len(&self) -> Option<usize> {
        match self {
            TextEncoder::T5(_) => None,
            TextEncoder::Bert(e) => Some(e.config.max_position_embeddings),
        }
    }

    /// Digest of the weights (for feature caches).
    pub fn fingerprint(&self) -> u64 {
        match self {
            TextEncoder::T5(e) => e.fingerprint,
            TextEncoder::Bert(e) => e.fingerprint,
        }
    }

    /// Records the encoder; `last_hidden_state` (B, L, D) and, with `keep_hidden`, the hidden
    /// states Hugging Face returns.
    pub fn forward(
        &self,
        rec: &mut Recorder,
        batch: &TokenBatch,
        keep_hidden: bool,
    ) -> Result<(Tensor, Vec<Tensor>)> {
        match self {
            TextEncoder::T5(e) => e.forward(rec, batch, keep_hidden),
            TextEncoder::Bert(e) => e.forward(rec, batch, keep_hidden),
        }
    }

    /// One batch, one submit; `last_hidden_state` (B, L, D) on the host.
    pub fn encode(&self, batch: &TokenBatch) -> Result<Vec<f32>> {
        match self {
            TextEncoder::T5(e) => e.encode(batch),
            TextEncoder::Bert(e) => e.encode(batch),
        }
    }

    pub fn weight_bytes(&self) -> u64 {
        match self {
            TextEncoder::T5(e) => e.weight_bytes(),
            TextEncoder::Bert(e) => e.weight_bytes(),
        }
    }

    pub fn weight_dtype(&self) -> DType {
        match self {
            TextEncoder::T5(e) => e.weight_dtype(),
            TextEncoder::Bert(e) => e.weight_dtype(),
        }
    }
}

impl From<T5Encoder> for TextEncoder {
    fn from(e: T5Encoder) -> Self {
        TextEncoder::T5(e)
    }
}

impl From<BertEncoder> for TextEncoder {
    fn from(e: BertEncoder) -> Self {
        TextEncoder::Bert(e)
    }
}
