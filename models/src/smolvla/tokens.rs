//! SmolVLA's language input as its lerobot 0.4.4 processor makes it: `SmolVLANewLineProcessor`
//! appends "\n" to the task, then `TokenizerProcessorStep` tokenises with the backbone's
//! tokenizer (`add_special_tokens`, truncation to `tokenizer_max_length` = 48, padding to the
//! longest of the batch on the right with the tokenizer's pad token, attention mask 1/0).

use std::path::{Path, PathBuf};

use crate::error::{file_err, input_err, Result};
use crate::tokenizer::TextTokenizer;

pub struct SmolVlaTokenizer {
    inner: TextTokenizer,
    pub pad_id: u32,
    pub max_length: usize,
    pub path: PathBuf,
}

/// A tokenised batch, (B, len) row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Tokens {
    pub ids: Vec<u32>,
    pub mask: Vec<u32>,
    pub len: usize,
}

impl SmolVlaTokenizer {
    /// The first folder of `folders` holding a tokenizer.json; its pad token from
    /// tokenizer_config.json or special_tokens_map.json (`pad_token`, a string or
    /// `{"content": ...}`).
    pub fn find(folders: &[&Path], max_length: usize) -> Result<SmolVlaTokenizer> {
        let dir = folders
            .iter()
            .find(|d| d.join("tokenizer.json").is_file())
            .ok_or_else(|| {
                file_err(
                    folders
                        .iter()
                        .map(|d| d.display().to_string())
                        .collect::<Vec<_>>()
                        .join(", "),
                    "no tokenizer.json (put SmolVLM2's tokenizer files in the policy folder)",
                )
            })?;
        let path = dir.join("tokenizer.json");
        let inner = TextTokenizer::from_file(&path).map_err(|e| file_err(path.display(), e))?;
        let mut pad = None;
        for f in ["tokenizer_config.json", "special_tokens_map.json"] {
            let p = dir.join(f);
            let Ok(raw) = std::fs::read_to_string(&p) else {
                continue;
            };
            let v: serde_json::Value =
                serde_json::from_str(&raw).map_err(|e| file_err(p.display(), e))?;
            let tok = match &v["pad_token"] {
                serde_json::Value::String(s) => Some(s.clone()),
                serde_json::Value::Object(o) => {
                    o.get("content").and_then(|c| c.as_str()).map(String::from)
                }
                _ => None,
            };
            if let Some(t) = tok {
                pad = Some(inner.token_id(&t).ok_or_else(|| {
                    file_err(
                        p.display(),
                        format!("pad_token {t:?} is not in the vocabulary"),
                    )
                })?);
                break;
            }
        }
        let pad_id = pad.ok_or_else(|| {
            file_err(
                dir.display(),
                "no pad_token in tokenizer_config.json or special_tokens_map.json",
            )
        })?;
        Ok(SmolVlaTokenizer {
            inner,
            pad_id,
            max_length,
            path,
        })
    }

    /// Digest of the tokenizer.json bytes.
    pub fn fingerprint(&self) -> u64 {
        self.inner.fingerprint
    }

    /// The tokens of a batch of tasks.
    pub fn encode(&self, tasks: &[&str]) -> Result<Tokens> {
        let mut rows = Vec::with_capacity(tasks.len());
        for t in tasks {
            if t.trim().is_empty() {
                return Err(input_err("task", "an empty instruction"));
            }
            let text = if t.ends_with('\n') {
                t.to_string()
            } else {
                format!("{t}\n")
            };
            let mut ids = self
                .inner
                .encode(&text)
                .map_err(|e| input_err("task", e))?
                .ids;
            ids.truncate(self.max_length);
            rows.push(ids);
        }
        let len = rows.iter().map(Vec::len).max().unwrap_or(0);
        let mut out = Tokens {
            ids: Vec::with_capacity(rows.len() * len),
            mask: Vec::with_capacity(rows.len() * len),
            len,
        };
        for r in rows {
            out.mask.extend((0..len).map(|i| (i < r.len()) as u32));
            out.ids.extend(
                r.iter()
                    .copied()
                    .chain(std::iter::repeat_n(self.pad_id, len - r.len())),
            );
        }
        Ok(out)
    }
}
