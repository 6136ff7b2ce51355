//! `paravla init paravla`: random-initialised ParaVLA checkpoints at the paper's sizes (over
//! Hugging Face encoder folders or random encoder presets), or a tiny one with small random
//! encoders written beside it, for tests and demonstrations.

use std::path::{Path, PathBuf};

use engine::DType;

use super::{EncoderSource, Ensembling, Normalization, ParaVlaConfig};
use crate::checkpoint;
use crate::dinov2::Dinov2Config;
use crate::error::{file_err, Result};
use crate::expert::ExpertConfig;
use crate::preprocess::Resize;
use crate::random;
use crate::t5::T5Config;
use crate::tokenizer::TextTokenizer;

/// Preset sizes for `paravla init paravla`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Preset {
    /// Config A (d = 384) over t5-large and dinov2-large.
    PaperA,
    /// Config B (d = 1024).
    PaperB,
    /// A small model with small random encoders written beside it (tests, demos).
    Tiny,
    /// ParaVLA-mini (issue 14's candidate size for CPU machines): a 4-block, width-128 expert
    /// over a pretrained text encoder given with `--text-encoder` (all-MiniLM-L6-v2, 384 wide)
    /// and a small random 4-layer, width-96 DINOv2 at 98 px (7×7 patches).
    Mini,
}

impl Preset {
    pub fn parse(s: &str) -> Option<Preset> {
        Some(match s {
            "paper-a" => Preset::PaperA,
            "paper-b" => Preset::PaperB,
            "tiny" => Preset::Tiny,
            "mini" => Preset::Mini,
            _ => return None,
        })
    }

    pub fn expert(self) -> ExpertConfig {
        match self {
            Preset::PaperA => ExpertConfig::paper_a(),
            Preset::PaperB => ExpertConfig::paper_b(),
            Preset::Tiny => ExpertConfig {
                width: 64,
                heads: 4,
                blocks: 2,
                mlp_hidden: 256,
                vis_dim: 48,
                txt_dim: 64,
                ..ExpertConfig::paper_a()
            },
            Preset::Mini => ExpertConfig {
                width: 128,
                heads: 4,
                blocks: 4,
                mlp_hidden: 512,
                vis_dim: 96,
                txt_dim: 384,
                ..ExpertConfig::paper_a()
            },
        }
    }

    /// The frame side the preset reads by default.
    pub fn image_size(self) -> usize {
        match self {
            Preset::Mini => 98,
            _ => 224,
        }
    }

    /// The vision encoder the preset runs: DINOv2-L, or the tiny checkpoint's small one.
    pub fn dinov2(self) -> Dinov2Config {
        match self {
            Preset::PaperA | Preset::PaperB => Dinov2Config::large(),
            Preset::Tiny | Preset::Mini => {
                let e = self.expert();
                Dinov2Config {
                    hidden: e.vis_dim,
                    layers: if self == Preset::Mini { 4 } else { 2 },
                    heads: 4,
                    mlp_hidden: 4 * e.vis_dim,
                    grid: self.image_size() / 14,
                    ..Dinov2Config::large()
                }
            }
        }
    }

    /// The text encoder the preset runs (the tiny one over a `vocab`-token tokenizer).
    pub fn t5(self, vocab: usize) -> T5Config {
        match self {
            Preset::PaperA | Preset::PaperB => T5Config::t5_large(),
            Preset::Tiny | Preset::Mini => T5Config {
                d_model: self.expert().txt_dim,
                d_kv: 16,
                num_heads: 4,
                d_ff: 128,
                num_layers: 2,
                vocab_size: vocab,
                ..T5Config::t5_large()
            },
        }
    }
}

pub struct InitOptions {
    pub preset: Preset,
    pub seed: u64,
    /// Hugging Face folders for the encoders (random presets otherwise); the text encoder may be
    /// T5 or BERT, for every preset.
    pub text_encoder: Option<PathBuf>,
    pub dinov2: Option<PathBuf>,
    /// tokenizer.json copied into the checkpoint.
    pub tokenizer: Option<PathBuf>,
    /// A BERT text encoder to train from scratch, written beside the checkpoint
    /// (`text_encoder/`, transformers' initialisation) over the vocabulary of `tokenizer`,
    /// instead of a pretrained `text_encoder`: (layers, hidden size, heads).
    pub text_scratch: Option<(usize, usize, usize)>,
    pub dtype: DType,
    /// Std of the adaLN weights: 0 is adaLN-zero (training init); > 0 makes every block act.
    pub ada_std: f32,
    /// Side of the square frames the policy reads (224: DINOv2's 16×16 patch grid).
    pub image_size: usize,
}

/// The feature width a Hugging Face encoder folder's config.json gives in `field`.
fn width_of(folder: &Path, field: &str) -> Result<usize> {
    let p = folder.join("config.json");
    let text = std::fs::read_to_string(&p).map_err(|e| file_err(p.display(), e))?;
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| file_err(p.display(), e))?;
    v[field]
        .as_u64()
        .map(|x| x as usize)
        .ok_or_else(|| file_err(p.display(), format!("missing integer field `{field}`")))
}

/// The token-feature width of a text encoder folder: `hidden_size` for BERT, `d_model` for T5.
fn text_width_of(folder: &Path) -> Result<usize> {
    let p = folder.join("config.json");
    let text = std::fs::read_to_string(&p).map_err(|e| file_err(p.display(), e))?;
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| file_err(p.display(), e))?;
    let field = if v["model_type"] == "bert" {
        "hidden_size"
    } else {
        "d_model"
    };
    width_of(folder, field)
}

/// Writes a random-initialised ParaVLA checkpoint into `dir` (created; an existing
/// config.json is not overwritten).
pub fn init(dir: &Path, o: &InitOptions) -> Result<ParaVlaConfig> {
    let cfg_path = dir.join("config.json");
    if cfg_path.exists() {
        return Err(file_err(
            cfg_path.display(),
            "exists; refusing to overwrite a checkpoint",
        ));
    }
    if o.image_size == 0 || o.image_size % 14 != 0 {
        return Err(file_err(
            cfg_path.display(),
            format!(
                "image size {} is not a multiple of DINOv2's 14-pixel patches",
                o.image_size
            ),
        ));
    }
    std::fs::create_dir_all(dir).map_err(|e| file_err(dir.display(), e))?;
    let mut ec = o.preset.expert();
    let mut tokenizer = None;
    if let Some(t) = &o.tokenizer {
        let dst = dir.join("tokenizer.json");
        std::fs::copy(t, &dst).map_err(|e| file_err(t.display(), e))?;
        tokenizer = Some(PathBuf::from("tokenizer.json"));
    }
    let folder = |p: &str| EncoderSource::Folder { path: p.into() };
    if let Some((layers, hidden, heads)) = o.text_scratch {
        let (Some(t), None) = (&o.tokenizer, &o.text_encoder) else {
            return Err(file_err(
                cfg_path.display(),
                "a text encoder from scratch needs --tokenizer (its vocabulary) and no --text-encoder",
            ));
        };
        if layers == 0 || heads == 0 || hidden % heads != 0 {
            return Err(file_err(
                cfg_path.display(),
                format!("text encoder from scratch: {layers} layers, hidden {hidden}, {heads} heads (hidden must be a multiple of heads, ≥ 1 layer)"),
            ));
        }
        let vocab = TextTokenizer::from_file(t)
            .map_err(|e| file_err(t.display(), e))?
            .vocab_size();
        let bert = crate::bert::BertConfig {
            hidden_size: hidden,
            num_hidden_layers: layers,
            num_attention_heads: heads,
            intermediate_size: 4 * hidden,
            vocab_size: vocab,
            max_position_embeddings: 128,
            ..crate::bert::BertConfig::minilm_l6()
        };
        checkpoint::write_folder(
            &dir.join("text_encoder"),
            &random::bert_hf_config(&bert),
            &random::bert_tensors(&bert, o.seed ^ 0xbe),
            DType::F32,
        )?;
        ec.txt_dim = hidden;
    }
    let given_text = match &o.text_encoder {
        Some(p) => {
            ec.txt_dim = text_width_of(p)?;
            // an absolute path: the checkpoint folder may move, the encoder stays
            let abs = std::fs::canonicalize(p).map_err(|e| file_err(p.display(), e))?;
            Some(EncoderSource::Folder { path: abs })
        }
        None if o.text_scratch.is_some() => Some(folder("text_encoder")),
        None => None,
    };
    if o.preset == Preset::Mini && given_text.is_none() {
        return Err(file_err(
            cfg_path.display(),
            "--config mini reads a pretrained text encoder: give --text-encoder (e.g. third_party/all-MiniLM-L6-v2, which setup fetches)",
        ));
    }
    let (text_encoder, vision_encoder) = if matches!(o.preset, Preset::Tiny | Preset::Mini) {
        let text_encoder = match given_text {
            Some(t) => t,
            None => {
                let vocab = match &o.tokenizer {
                    Some(t) => TextTokenizer::from_file(t)
                        .map_err(|e| file_err(t.display(), e))?
                        .vocab_size(),
                    None => {
                        // a complete checkpoint needs a tokenizer: a byte-level one encodes any
                        // text for a random text encoder
                        let dst = dir.join("tokenizer.json");
                        crate::tokenizer::write_byte_level(&dst)
                            .map_err(|e| file_err(dst.display(), e))?;
                        tokenizer = Some(PathBuf::from("tokenizer.json"));
                        TextTokenizer::from_file(&dst)
                            .map_err(|e| file_err(dst.display(), e))?
                            .vocab_size()
                    }
                };
                let t5 = o.preset.t5(vocab);
                checkpoint::write_folder(
                    &dir.join("text_encoder"),
                    &random::t5_hf_config(&t5),
                    &random::t5_tensors(&t5, o.seed ^ 0x75),
                    o.dtype,
                )?;
                folder("text_encoder")
            }
        };
        let dino = o.preset.dinov2();
        checkpoint::write_folder(
            &dir.join("vision_encoder"),
            &random::dinov2_hf_config(&dino),
            &random::dinov2_tensors(&dino, o.seed ^ 0xd2),
            o.dtype,
        )?;
        (text_encoder, folder("vision_encoder"))
    } else {
        let t = given_text.unwrap_or(EncoderSource::Random {
            preset: "t5-large".into(),
            seed: o.seed ^ 0x75,
        });
        let v = match &o.dinov2 {
            Some(p) => {
                ec.vis_dim = width_of(p, "hidden_size")?;
                EncoderSource::Folder { path: p.clone() }
            }
            None => EncoderSource::Random {
                preset: "dinov2-large".into(),
                seed: o.seed ^ 0xd2,
            },
        };
        (t, v)
    };
    let config = ParaVlaConfig {
        heads: ec.heads,
        eps: ec.eps,
        flow_steps: 20,
        execute: 8,
        ensembling: Ensembling::default(),
        image_size: o.image_size,
        resize: Resize::Bilinear,
        text_encoder,
        vision_encoder,
        tokenizer,
    };
    let mut tensors = random::expert_tensors(&ec, o.seed, 0.02, o.ada_std);
    tensors.extend(Normalization::identity(ec.state_dim, ec.action_dim).tensors());
    // model.safetensors first: config.json marks a complete checkpoint
    let tmp_dir = dir.join(".weights");
    checkpoint::write_folder(&tmp_dir, &serde_json::json!({}), &tensors, o.dtype)?;
    let dst = dir.join("model.safetensors");
    std::fs::rename(tmp_dir.join("model.safetensors"), &dst)
        .map_err(|e| file_err(dst.display(), e))?;
    let _ = std::fs::remove_dir_all(&tmp_dir);
    std::fs::write(
        &cfg_path,
        serde_json::to_string_pretty(&config.to_json()).expect("json") + "\n",
    )
    .map_err(|e| file_err(cfg_path.display(), e))?;
    Ok(config)
}
