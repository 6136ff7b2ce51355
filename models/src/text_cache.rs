//! Instruction text → T5 token features, computed once and reused: ParaVLA runs T5 once per
//! task, and an evaluation never encodes the same instruction twice. Entries live in memory and,
//! with a folder, on disk as safetensors (`last_hidden_state` (L, D) f32, `input_ids` (L) i64).
//!
//! Key = digest(encoder weights, tokenizer file, text); each file's metadata repeats the text
//! and both fingerprints and is checked on load, so a changed checkpoint, tokenizer or text
//! never returns stale features.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::checkpoint::digest;
use crate::t5::{T5Encoder, TokenBatch};
use crate::tokenizer::TextTokenizer;

#[derive(Clone, Debug, PartialEq)]
pub struct TextFeatures {
    pub text: String,
    pub ids: Vec<u32>,
    /// (L, D), L = ids.len().
    pub features: Vec<f32>,
    pub d_model: usize,
}

#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    #[error("{0}")]
    Tokenizer(#[from] crate::tokenizer::TokenizerError),
    #[error("{0}")]
    Encoder(#[from] crate::Error),
    #[error("{path}: {message}")]
    File { path: String, message: String },
}

pub struct TextFeatureCache {
    dir: Option<PathBuf>,
    mem: HashMap<u64, Arc<TextFeatures>>,
    /// Encoder runs so far (a hit costs none).
    pub encodes: usize,
}

fn meta(encoder: u64, tokenizer: u64, text: &str) -> HashMap<String, String> {
    HashMap::from([
        ("text".to_string(), text.to_string()),
        ("encoder_fingerprint".to_string(), format!("{encoder:016x}")),
        (
            "tokenizer_fingerprint".to_string(),
            format!("{tokenizer:016x}"),
        ),
    ])
}

impl TextFeatureCache {
    /// A cache in memory, persisted under `dir` when given.
    pub fn new(dir: Option<&Path>) -> Result<Self, CacheError> {
        if let Some(d) = dir {
            std::fs::create_dir_all(d).map_err(|e| CacheError::File {
                path: d.display().to_string(),
                message: e.to_string(),
            })?;
        }
        Ok(TextFeatureCache {
            dir: dir.map(Path::to_path_buf),
            mem: HashMap::new(),
            encodes: 0,
        })
    }

    fn key(enc: &T5Encoder, tok: &TextTokenizer, text: &str) -> u64 {
        digest(
            digest(
                enc.fingerprint ^ tok.fingerprint.rotate_left(17),
                &(text.len() as u64).to_le_bytes(),
            ),
            text.as_bytes(),
        )
    }

    fn load(path: &Path, want: &HashMap<String, String>) -> Option<TextFeatures> {
        let bytes = std::fs::read(path).ok()?;
        let (_, m) = safetensors::SafeTensors::read_metadata(&bytes).ok()?;
        if m.metadata().as_ref()? != want {
            return None;
        }
        let st = safetensors::SafeTensors::deserialize(&bytes).ok()?;
        let f = st.tensor("last_hidden_state").ok()?;
        let ids = st.tensor("input_ids").ok()?;
        Some(TextFeatures {
            text: want["text"].clone(),
            ids: ids
                .data()
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap()) as u32)
                .collect(),
            features: f
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect(),
            d_model: f.shape()[1],
        })
    }

    fn store(path: &Path, tf: &TextFeatures, m: HashMap<String, String>) -> Result<(), CacheError> {
        let err = |e: String| CacheError::File {
            path: path.display().to_string(),
            message: e,
        };
        let f: Vec<u8> = tf.features.iter().flat_map(|v| v.to_le_bytes()).collect();
        let ids: Vec<u8> = tf
            .ids
            .iter()
            .flat_map(|&v| (v as i64).to_le_bytes())
            .collect();
        let l = tf.ids.len();
        let tensors = [
            (
                "last_hidden_state",
                safetensors::tensor::TensorView::new(
                    safetensors::Dtype::F32,
                    vec![l, tf.d_model],
                    &f,
                )
                .map_err(|e| err(e.to_string()))?,
            ),
            (
                "input_ids",
                safetensors::tensor::TensorView::new(safetensors::Dtype::I64, vec![l], &ids)
                    .map_err(|e| err(e.to_string()))?,
            ),
        ];
        // write then rename: a killed run never leaves a torn entry
        let tmp = path.with_extension("tmp");
        safetensors::serialize_to_file(tensors, Some(m), &tmp).map_err(|e| err(e.to_string()))?;
        std::fs::rename(&tmp, path).map_err(|e| err(e.to_string()))
    }

    /// Features of `text`, encoding it (at its exact length) only on a miss.
    pub fn get(
        &mut self,
        enc: &T5Encoder,
        tok: &TextTokenizer,
        text: &str,
    ) -> Result<Arc<TextFeatures>, CacheError> {
        let key = Self::key(enc, tok, text);
        if let Some(f) = self.mem.get(&key) {
            return Ok(f.clone());
        }
        let m = meta(enc.fingerprint, tok.fingerprint, text);
        let path = self
            .dir
            .as_ref()
            .map(|d| d.join(format!("{key:016x}.safetensors")));
        if let Some(f) = path.as_ref().and_then(|p| Self::load(p, &m)) {
            let f = Arc::new(f);
            self.mem.insert(key, f.clone());
            return Ok(f);
        }
        let e = tok.encode_instruction(text)?;
        let features = enc.encode(&TokenBatch {
            ids: vec![e.ids.clone()],
            mask: vec![vec![1; e.ids.len()]],
        })?;
        self.encodes += 1;
        let tf = TextFeatures {
            text: text.to_string(),
            ids: e.ids,
            features,
            d_model: enc.config.d_model,
        };
        if let Some(p) = &path {
            Self::store(p, &tf, m)?;
        }
        let f = Arc::new(tf);
        self.mem.insert(key, f.clone());
        Ok(f)
    }
}
