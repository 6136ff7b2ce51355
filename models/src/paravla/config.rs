//! `config.json` of a ParaVLA checkpoint (docs/paravla-checkpoint.md): the expert's heads and
//! eps (the only dimensions its tensor shapes do not show), the flow and ensembling options, the
//! image input, and where the encoders come from.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{file_err, parse_config, Result};
use crate::preprocess::Resize;

pub const FORMAT_VERSION: u64 = 1;

/// Where an encoder's weights come from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum EncoderSource {
    /// A Hugging Face folder (relative paths are relative to the checkpoint folder):
    /// `{"path": DIR}`.
    Folder { path: PathBuf },
    /// Random weights of a named preset (`t5-large`, `flan-t5-large`, `dinov2-large`), drawn on
    /// the device at load: benchmarks at real size without a download.
    /// `{"random": PRESET, "seed": N}`.
    Random {
        #[serde(rename = "random")]
        preset: String,
        #[serde(default)]
        seed: u64,
    },
}

impl std::fmt::Display for EncoderSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            EncoderSource::Folder { path } => write!(f, "{}", path.display()),
            EncoderSource::Random { preset, seed } => write!(f, "random {preset} (seed {seed})"),
        }
    }
}

/// Temporal ensembling options (docs/models/paravla.md): weights exp(−m·i), i = 0 the oldest
/// prediction when `oldest_first` (ACT), else the newest.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Ensembling {
    #[serde(default = "default_m")]
    pub m: f64,
    #[serde(default = "yes")]
    pub oldest_first: bool,
    #[serde(default = "yes")]
    pub ensemble_gripper: bool,
}

impl Default for Ensembling {
    fn default() -> Self {
        Ensembling {
            m: default_m(),
            oldest_first: true,
            ensemble_gripper: true,
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct ParaVlaConfig {
    pub heads: usize,
    pub eps: f32,
    pub flow_steps: usize,
    /// Actions executed per chunk before replanning.
    pub execute: usize,
    pub ensembling: Ensembling,
    pub image_size: usize,
    pub resize: Resize,
    pub text_encoder: EncoderSource,
    pub vision_encoder: EncoderSource,
    /// tokenizer.json, relative to the checkpoint folder; None: the text encoder folder's.
    pub tokenizer: Option<PathBuf>,
}

fn default_m() -> f64 {
    0.9
}
fn yes() -> bool {
    true
}

/// The file as written: nested sections with defaults for every optional field.
#[derive(Serialize, Deserialize)]
struct File {
    model_type: String,
    #[serde(default)]
    format_version: Option<u64>,
    #[serde(default)]
    expert: ExpertSection,
    #[serde(default)]
    flow: FlowSection,
    #[serde(default)]
    temporal_ensembling: Ensembling,
    #[serde(default)]
    image: ImageSection,
    #[serde(default)]
    normalization: Option<String>,
    text_encoder: EncoderSource,
    vision_encoder: EncoderSource,
    #[serde(default)]
    tokenizer: Option<PathBuf>,
}

#[derive(Serialize, Deserialize)]
struct ExpertSection {
    #[serde(default = "default_heads")]
    heads: usize,
    /// f64 in the file so that 1e-6 is written as 1e-6 (not f32's 9.99999997e-7).
    #[serde(default = "default_eps")]
    eps: f64,
}

#[derive(Serialize, Deserialize)]
struct FlowSection {
    #[serde(default = "default_steps")]
    steps: usize,
    #[serde(default = "default_execute")]
    execute: usize,
}

#[derive(Serialize, Deserialize)]
struct ImageSection {
    #[serde(default = "default_size")]
    size: usize,
    #[serde(default = "default_resize")]
    resize: String,
    #[serde(default = "cameras")]
    cameras: Vec<String>,
}

fn default_heads() -> usize {
    16
}
fn default_eps() -> f64 {
    1e-6
}
fn default_steps() -> usize {
    20
}
fn default_execute() -> usize {
    8
}
fn default_size() -> usize {
    224
}
fn default_resize() -> String {
    "bilinear".into()
}
fn cameras() -> Vec<String> {
    vec!["agentview".into(), "wrist".into()]
}

impl Default for ExpertSection {
    fn default() -> Self {
        ExpertSection {
            heads: default_heads(),
            eps: default_eps(),
        }
    }
}
impl Default for FlowSection {
    fn default() -> Self {
        FlowSection {
            steps: default_steps(),
            execute: default_execute(),
        }
    }
}
impl Default for ImageSection {
    fn default() -> Self {
        ImageSection {
            size: default_size(),
            resize: default_resize(),
            cameras: cameras(),
        }
    }
}

impl ParaVlaConfig {
    pub fn to_json(&self) -> serde_json::Value {
        let file = File {
            model_type: "paravla".into(),
            format_version: Some(FORMAT_VERSION),
            expert: ExpertSection {
                heads: self.heads,
                // f32 → its shortest decimal, then f64
                eps: self.eps.to_string().parse::<f64>().unwrap_or(1e-6),
            },
            flow: FlowSection {
                steps: self.flow_steps,
                execute: self.execute,
            },
            temporal_ensembling: self.ensembling.clone(),
            image: ImageSection {
                size: self.image_size,
                resize: self.resize.name().into(),
                cameras: cameras(),
            },
            normalization: Some("mean_std".into()),
            text_encoder: self.text_encoder.clone(),
            vision_encoder: self.vision_encoder.clone(),
            tokenizer: self.tokenizer.clone(),
        };
        serde_json::to_value(file).expect("a config serialises")
    }

    pub fn from_json(v: &serde_json::Value, path: &Path) -> Result<ParaVlaConfig> {
        if v["model_type"].as_str() != Some("paravla") {
            return Err(file_err(path.display(), "`model_type` is not \"paravla\""));
        }
        for field in ["text_encoder", "vision_encoder"] {
            let e = &v[field];
            if e["path"].as_str().is_none() && e["random"].as_str().is_none() {
                return Err(file_err(
                    path.display(),
                    format!(
                        "`{field}` needs {{\"path\": DIR}} or {{\"random\": PRESET, \"seed\": N}}"
                    ),
                ));
            }
        }
        let f: File = parse_config(path, v.clone())?;
        if let Some(n) = f.format_version.filter(|n| *n > FORMAT_VERSION) {
            return Err(file_err(
                path.display(),
                format!("`format_version` {n} is newer than this build reads ({FORMAT_VERSION})"),
            ));
        }
        if let Some(n) = f.normalization.as_deref().filter(|n| *n != "mean_std") {
            return Err(file_err(
                path.display(),
                format!("`normalization` {n:?}: only \"mean_std\""),
            ));
        }
        let resize = Resize::parse(&f.image.resize).ok_or_else(|| {
            file_err(
                path.display(),
                format!("`image.resize` {:?} is not a known filter", f.image.resize),
            )
        })?;
        if f.flow.steps == 0 || f.flow.execute == 0 {
            return Err(file_err(
                path.display(),
                "`flow.steps` and `flow.execute` must be at least 1",
            ));
        }
        Ok(ParaVlaConfig {
            heads: f.expert.heads,
            eps: f.expert.eps as f32,
            flow_steps: f.flow.steps,
            execute: f.flow.execute,
            ensembling: f.temporal_ensembling,
            image_size: f.image.size,
            resize,
            text_encoder: f.text_encoder,
            vision_encoder: f.vision_encoder,
            tokenizer: f.tokenizer,
        })
    }
}
