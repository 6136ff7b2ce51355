//! Tokenisation with the `tokenizers` crate from a folder's `tokenizer.json`, as the model's
//! own post-processor defines it: T5's SentencePiece Unigram appends `</s>` (id 1, no BOS);
//! BERT's WordPiece wraps the text in `[CLS] … [SEP]`. Padding and truncation stored in the file
//! are switched off (all-MiniLM-L6-v2's pads and truncates at 128): an instruction is encoded at
//! its exact length, and an encoder with a length limit says so when it is exceeded.

use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum TokenizerError {
    #[error("{path}: {message}")]
    Load { path: String, message: String },
    #[error("cannot tokenize an empty instruction")]
    Empty,
    #[error("tokenizing {text:?}: {message}")]
    Encode { text: String, message: String },
}

pub struct TextTokenizer {
    inner: tokenizers::Tokenizer,
    /// Digest of the tokenizer.json bytes (for feature caches).
    pub fingerprint: u64,
}

/// Ids (EOS included) and the vocabulary pieces they name.
#[derive(Clone, Debug, PartialEq)]
pub struct Encoded {
    pub ids: Vec<u32>,
    pub tokens: Vec<String>,
}

impl TextTokenizer {
    pub fn from_file(path: &Path) -> Result<TextTokenizer, TokenizerError> {
        let load = |m: String| TokenizerError::Load {
            path: path.display().to_string(),
            message: m,
        };
        let bytes = std::fs::read(path).map_err(|e| load(e.to_string()))?;
        let mut inner =
            tokenizers::Tokenizer::from_bytes(&bytes).map_err(|e| load(e.to_string()))?;
        inner.with_padding(None);
        inner
            .with_truncation(None)
            .map_err(|e| load(e.to_string()))?;
        Ok(TextTokenizer {
            inner,
            fingerprint: crate::checkpoint::digest(0x9e37_79b9, &bytes),
        })
    }

    /// `tokenizer.json` in a model folder.
    pub fn from_folder(folder: &Path) -> Result<TextTokenizer, TokenizerError> {
        Self::from_file(&folder.join("tokenizer.json"))
    }

    /// As Hugging Face's fast tokenizer does (an empty text gives just EOS).
    pub fn encode(&self, text: &str) -> Result<Encoded, TokenizerError> {
        let e = self
            .inner
            .encode(text, true)
            .map_err(|e| TokenizerError::Encode {
                text: text.into(),
                message: e.to_string(),
            })?;
        let ids = e.get_ids().to_vec();
        let tokens = ids
            .iter()
            .map(|&i| self.inner.id_to_token(i).unwrap_or_else(|| "<unk>".into()))
            .collect();
        Ok(Encoded { ids, tokens })
    }

    /// An instruction for the encoder: refuses empty or blank text.
    pub fn encode_instruction(&self, text: &str) -> Result<Encoded, TokenizerError> {
        if text.trim().is_empty() {
            return Err(TokenizerError::Empty);
        }
        self.encode(text)
    }

    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    /// The id of a vocabulary token (added tokens included).
    pub fn token_id(&self, token: &str) -> Option<u32> {
        self.inner.token_to_id(token)
    }
}

/// GPT-2's byte → printable character table (the byte-level alphabet): printable Latin-1
/// bytes map to themselves, the others to U+0100 onwards, in byte order.
fn byte_alphabet() -> Vec<char> {
    let printable = |b: u32| (33..=126).contains(&b) || (161..=172).contains(&b) || b >= 174;
    let mut next = 256u32;
    (0u32..256)
        .map(|b| {
            if printable(b) {
                char::from_u32(b).expect("latin-1")
            } else {
                next += 1;
                char::from_u32(next - 1).expect("a code point")
            }
        })
        .collect()
}

/// Writes a byte-level tokenizer.json: one token per UTF-8 byte (ids 0–255, no merges) and
/// `</s>` (id 256) appended as T5 does, so any text encodes. The tokenizer of `init paravla
/// --config tiny` when none is given (small random text encoders need no real vocabulary).
pub fn write_byte_level(path: &Path) -> Result<(), TokenizerError> {
    use tokenizers::models::bpe::BPE;
    use tokenizers::pre_tokenizers::byte_level::ByteLevel;
    use tokenizers::processors::template::TemplateProcessing;
    use tokenizers::AddedToken;
    let fail = |m: String| TokenizerError::Load {
        path: path.display().to_string(),
        message: m,
    };
    let vocab: tokenizers::models::bpe::Vocab = byte_alphabet()
        .into_iter()
        .enumerate()
        .map(|(i, c)| (c.to_string(), i as u32))
        .collect();
    let bpe = BPE::builder()
        .vocab_and_merges(vocab, vec![])
        .build()
        .map_err(|e| fail(e.to_string()))?;
    let mut t = tokenizers::Tokenizer::new(bpe);
    t.with_pre_tokenizer(Some(ByteLevel::new(false, true, true)));
    t.with_decoder(Some(ByteLevel::default()));
    t.add_special_tokens([AddedToken::from("</s>", true)])
        .map_err(|e| fail(e.to_string()))?;
    let post = TemplateProcessing::builder()
        .try_single("$A </s>")
        .map_err(fail)?
        .special_tokens(vec![("</s>", 256)])
        .build()
        .map_err(|e| fail(e.to_string()))?;
    t.with_post_processor(Some(post));
    t.save(path, true).map_err(|e| fail(e.to_string()))
}
