//! SmolVLA's configuration as lerobot 0.4.4 stores it (`config.json` of a `SmolVLAPolicy`,
//! `"type": "smolvla"`) and the SmolVLM2 backbone's sizes (`vlm_model_name`: a local folder with
//! a SmolVLM `config.json`, or the Hub id of SmolVLM2-500M-Video-Instruct, whose sizes are
//! vendored here). Defaults are `SmolVLAConfig`'s (lerobot/policies/smolvla/
//! configuration_smolvla.py); spec: ../shared/spec/models.md §4.3, docs/models/smolvla.md.

use std::path::{Path, PathBuf};

use engine::ops::Activation;
use serde::Deserialize;

use crate::error::{file_err, parse_config, Result};
use crate::paravla::EncoderSource;

/// Which of the seed's SmolVLA rows a checkpoint is (config.json `gsr.variant`; no `gsr` block:
/// native, lerobot's own).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
pub enum GsrVariant {
    /// The native prompt replaced by a neutral one; the instruction reaches the policy only
    /// through the frozen text encoder's grounding.
    #[serde(rename = "gsr")]
    Gsr,
    /// The instruction kept in the VLM, the grounding added.
    #[serde(rename = "native-t5")]
    NativeT5,
}

fn d_heads() -> usize {
    8
}
fn d_prompt() -> String {
    "perform the task.".into()
}

/// The `gsr` block of a GSR-SmolVLA config.json (spec §5.2; tests/reference/smolvla_gsr.py):
/// h~ = h + g·MHA(LN_q(h), LN_kv(P), LN_kv(P)), P = proj(text encoder(instruction)).
#[derive(Clone, Debug, PartialEq, Deserialize)]
pub struct GsrConfig {
    pub variant: GsrVariant,
    /// As ParaVLA names its encoders: `{"path": DIR}` (relative to the policy folder) or
    /// `{"random": PRESET, "seed": N}`.
    pub text_encoder: EncoderSource,
    /// The text encoder's tokenizer.json when its folder has none (relative to the policy).
    #[serde(default)]
    pub tokenizer: Option<PathBuf>,
    #[serde(default = "d_heads")]
    pub heads: usize,
    /// The native route's prompt under `gsr`.
    #[serde(default = "d_prompt")]
    pub prompt: String,
}

/// The SigLIP vision tower of SmolVLM (`SmolVLMVisionTransformer`).
#[derive(Clone, Debug, PartialEq)]
pub struct VisionConfig {
    pub hidden: usize,
    pub intermediate: usize,
    pub layers: usize,
    pub heads: usize,
    pub image_size: usize,
    pub patch: usize,
    pub eps: f32,
    pub act: Activation,
}

/// The SmolLM2 (Llama) text decoder.
#[derive(Clone, Debug, PartialEq)]
pub struct TextConfig {
    pub hidden: usize,
    pub intermediate: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    pub eps: f32,
    pub vocab: usize,
    /// Layers of the stored backbone (SmolVLA keeps the first `num_vlm_layers`).
    pub layers: usize,
}

#[derive(Clone, Debug, PartialEq)]
pub struct SmolVlaConfig {
    pub vision: VisionConfig,
    pub text: TextConfig,
    /// The connector's pixel-shuffle factor.
    pub scale_factor: usize,
    /// VLM layers run (the checkpoint holds exactly these).
    pub vlm_layers: usize,
    pub expert_layers: usize,
    pub expert_hidden: usize,
    pub expert_intermediate: usize,
    /// Expert layers with index % n == 0 are self-attention (over the prefix and the actions),
    /// the others cross-attention (`attention_mode = "cross_attn"`); ≤ 0: every layer
    /// cross-attends unless the mode is self-attention.
    pub self_attn_every_n_layers: i64,
    pub cross_attention: bool,
    pub chunk: usize,
    pub n_action_steps: usize,
    pub max_state_dim: usize,
    pub max_action_dim: usize,
    pub num_steps: usize,
    /// `resize_imgs_with_padding` (width, height).
    pub resize: (usize, usize),
    pub tokenizer_max_length: usize,
    pub min_period: f64,
    pub max_period: f64,
    /// Image feature keys in the order the prefix takes them.
    pub cameras: Vec<String>,
    /// (height, width) of the first camera's feature (3, H, W): the frames a simulator gives.
    pub frame_size: (usize, usize),
    pub state_dim: usize,
    pub action_dim: usize,
    /// Where the backbone's config and tokenizer were found (None: the vendored preset).
    pub vlm_folder: Option<PathBuf>,
    pub vlm_model_name: String,
    /// GSR or Native+T5; None: native.
    pub gsr: Option<GsrConfig>,
}

/// `get_intermediate_size` of lerobot's smolvlm_with_expert.py: ⌈4·⌊2h/3⌋ / 256⌉·256.
pub fn expert_intermediate(hidden: usize) -> usize {
    let h = 4 * (2 * hidden / 3);
    h.div_ceil(256) * 256
}

impl SmolVlaConfig {
    /// Whether expert layer index `i` (of the VLM's layers) self-attends.
    pub fn self_attends(&self, i: usize) -> bool {
        !self.cross_attention
            || (self.self_attn_every_n_layers > 0 && i as i64 % self.self_attn_every_n_layers == 0)
    }

    /// The expert layer paired with VLM layer `i` (lerobot's `get_model_layers`): with fewer
    /// expert layers than VLM layers, only every (vlm / expert)-th VLM layer has one.
    pub fn expert_index(&self, i: usize) -> Option<usize> {
        let multiple = self.vlm_layers / self.expert_layers;
        if multiple > 0 && i > 0 && i % multiple != 0 {
            None
        } else if multiple > 0 {
            Some(i / multiple)
        } else {
            Some(i)
        }
    }

    /// Visual tokens per camera after the connector.
    pub fn tokens_per_image(&self) -> usize {
        let grid = self.vision.image_size / self.vision.patch;
        grid * grid / (self.scale_factor * self.scale_factor)
    }
}

#[derive(Deserialize)]
struct Feature {
    #[serde(rename = "type")]
    kind: String,
    shape: Vec<usize>,
}

fn d_chunk() -> usize {
    50
}
fn d_32() -> usize {
    32
}
fn d_resize() -> (usize, usize) {
    (512, 512)
}
fn d_max_len() -> usize {
    48
}
fn d_steps() -> usize {
    10
}
fn d_vlm() -> String {
    SMOLVLM2_500M.into()
}
fn d_mode() -> String {
    "cross_attn".into()
}
fn d_minus1() -> i64 {
    -1
}
fn d_vlm_layers() -> i64 {
    16
}
fn d_every() -> i64 {
    2
}
fn d_width() -> f64 {
    0.75
}
fn d_min_period() -> f64 {
    4e-3
}
fn d_max_period() -> f64 {
    4.0
}

/// The fields of a SmolVLA `config.json` the engine reads.
#[derive(Deserialize)]
struct PolicyJson {
    #[serde(rename = "type")]
    kind: String,
    input_features: std::collections::BTreeMap<String, Feature>,
    output_features: std::collections::BTreeMap<String, Feature>,
    #[serde(default = "d_chunk")]
    chunk_size: usize,
    #[serde(default = "d_chunk")]
    n_action_steps: usize,
    #[serde(default = "d_32")]
    max_state_dim: usize,
    #[serde(default = "d_32")]
    max_action_dim: usize,
    #[serde(default = "d_resize")]
    resize_imgs_with_padding: (usize, usize),
    #[serde(default)]
    empty_cameras: usize,
    #[serde(default)]
    adapt_to_pi_aloha: bool,
    #[serde(default = "d_max_len")]
    tokenizer_max_length: usize,
    #[serde(default = "d_steps")]
    num_steps: usize,
    #[serde(default = "d_vlm")]
    vlm_model_name: String,
    #[serde(default)]
    add_image_special_tokens: bool,
    #[serde(default = "d_mode")]
    attention_mode: String,
    #[serde(default = "d_minus1")]
    prefix_length: i64,
    #[serde(default = "d_minus1")]
    num_expert_layers: i64,
    #[serde(default = "d_vlm_layers")]
    num_vlm_layers: i64,
    #[serde(default = "d_every")]
    self_attn_every_n_layers: i64,
    #[serde(default = "d_width")]
    expert_width_multiplier: f64,
    #[serde(default = "d_min_period")]
    min_period: f64,
    #[serde(default = "d_max_period")]
    max_period: f64,
}

/// The Hub id of SmolVLA's backbone.
pub const SMOLVLM2_500M: &str = "HuggingFaceTB/SmolVLM2-500M-Video-Instruct";

fn d_eps6() -> f32 {
    1e-6
}
fn d_act() -> String {
    "gelu_pytorch_tanh".into()
}
fn d_scale() -> usize {
    2
}

#[derive(Deserialize)]
struct VisionJson {
    hidden_size: usize,
    intermediate_size: usize,
    num_hidden_layers: usize,
    num_attention_heads: usize,
    image_size: usize,
    patch_size: usize,
    #[serde(default = "d_eps6")]
    layer_norm_eps: f32,
    #[serde(default = "d_act")]
    hidden_act: String,
}

#[derive(Deserialize)]
struct TextJson {
    hidden_size: usize,
    intermediate_size: usize,
    num_hidden_layers: usize,
    num_attention_heads: usize,
    #[serde(default)]
    num_key_value_heads: Option<usize>,
    #[serde(default)]
    head_dim: Option<usize>,
    #[serde(default = "d_eps6")]
    rms_norm_eps: f32,
    vocab_size: usize,
}

#[derive(Deserialize)]
struct VlmJson {
    vision_config: VisionJson,
    text_config: TextJson,
    #[serde(default = "d_scale")]
    scale_factor: usize,
}

/// SmolVLM2-500M-Video-Instruct's sizes (its config.json on the Hub).
pub(crate) fn smolvlm2_500m() -> (VisionConfig, TextConfig, usize) {
    (
        VisionConfig {
            hidden: 768,
            intermediate: 3072,
            layers: 12,
            heads: 12,
            image_size: 512,
            patch: 16,
            eps: 1e-6,
            act: Activation::GeluTanh,
        },
        TextConfig {
            hidden: 960,
            intermediate: 2560,
            heads: 15,
            kv_heads: 5,
            head_dim: 64,
            eps: 1e-5,
            vocab: 49280,
            layers: 32,
        },
        4,
    )
}

fn activation(path: &Path, name: &str) -> Result<Activation> {
    match name {
        "gelu_pytorch_tanh" | "gelu_new" => Ok(Activation::GeluTanh),
        "gelu" => Ok(Activation::Gelu),
        other => Err(file_err(
            path.display(),
            format!(
                "`vision_config.hidden_act` {other:?} is not supported (gelu_pytorch_tanh, gelu)"
            ),
        )),
    }
}

/// The backbone folder `name` points to: absolute, relative to the policy folder, or None
/// (a Hub id).
fn vlm_folder(policy: &Path, name: &str) -> Option<PathBuf> {
    let p = Path::new(name);
    let candidate = if p.is_absolute() {
        p.to_path_buf()
    } else {
        policy.join(p)
    };
    candidate.join("config.json").is_file().then_some(candidate)
}

/// Reads `folder/config.json` of a SmolVLA policy and its backbone's config.
pub fn load_config(folder: &Path) -> Result<SmolVlaConfig> {
    let path = folder.join("config.json");
    let text = std::fs::read_to_string(&path).map_err(|e| file_err(path.display(), e))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| file_err(path.display(), e))?;
    let gsr: Option<GsrConfig> = match v.get("gsr") {
        None | Some(serde_json::Value::Null) => None,
        Some(g) => Some(parse_config(&path, serde_json::json!({ "gsr": g })).map(
            |w: std::collections::HashMap<String, GsrConfig>| {
                w.into_values().next().expect("one key")
            },
        )?),
    };
    let p: PolicyJson = parse_config(&path, v)?;
    if p.kind != "smolvla" {
        return Err(file_err(
            path.display(),
            format!("`type` is {:?}, not \"smolvla\"", p.kind),
        ));
    }
    let unsupported = |field: &str, why: &str| {
        Err(file_err(
            path.display(),
            format!("`{field}`: {why} is not supported yet"),
        ))
    };
    if p.add_image_special_tokens {
        return unsupported("add_image_special_tokens", "true");
    }
    if p.prefix_length > 0 {
        return unsupported("prefix_length", "a padded prefix");
    }
    if p.empty_cameras > 0 {
        return unsupported("empty_cameras", "empty cameras");
    }
    if p.adapt_to_pi_aloha {
        return unsupported("adapt_to_pi_aloha", "the Aloha conversion");
    }
    let cameras: Vec<String> = p
        .input_features
        .iter()
        .filter(|(_, f)| f.kind == "VISUAL")
        .map(|(k, _)| k.clone())
        .collect();
    // lerobot iterates `image_features` in the config's order; serde_json keeps a BTreeMap
    // sorted, so read the keys' order from the JSON text itself
    let cameras = {
        let mut c = cameras;
        c.sort_by_key(|k| text.find(&format!("\"{k}\"")).unwrap_or(usize::MAX));
        c
    };
    if cameras.is_empty() {
        return Err(file_err(
            path.display(),
            "`input_features` has no VISUAL feature",
        ));
    }
    let frame_size = match p.input_features[&cameras[0]].shape.as_slice() {
        [3, h, w] => (*h, *w),
        s => {
            return Err(file_err(
                path.display(),
                format!(
                    "`input_features.{}.shape` {s:?} is not (3, H, W)",
                    cameras[0]
                ),
            ))
        }
    };
    let state_dim = p
        .input_features
        .iter()
        .find(|(_, f)| f.kind == "STATE")
        .map(|(_, f)| f.shape.iter().product())
        .unwrap_or(0);
    let action_dim = p
        .output_features
        .get("action")
        .map(|f| f.shape.iter().product())
        .ok_or_else(|| file_err(path.display(), "`output_features` has no `action`"))?;
    if state_dim > p.max_state_dim || action_dim > p.max_action_dim {
        return Err(file_err(
            path.display(),
            format!(
                "state ({state_dim}) or action ({action_dim}) wider than max_state_dim {} / max_action_dim {}",
                p.max_state_dim, p.max_action_dim
            ),
        ));
    }
    let vlm_dir = vlm_folder(folder, &p.vlm_model_name);
    let (vision, text_cfg, scale_factor) = match &vlm_dir {
        Some(dir) => {
            let vpath = dir.join("config.json");
            let raw = std::fs::read_to_string(&vpath).map_err(|e| file_err(vpath.display(), e))?;
            let v: serde_json::Value =
                serde_json::from_str(&raw).map_err(|e| file_err(vpath.display(), e))?;
            let j: VlmJson = parse_config(&vpath, v)?;
            let t = &j.text_config;
            let heads = t.num_attention_heads;
            (
                VisionConfig {
                    hidden: j.vision_config.hidden_size,
                    intermediate: j.vision_config.intermediate_size,
                    layers: j.vision_config.num_hidden_layers,
                    heads: j.vision_config.num_attention_heads,
                    image_size: j.vision_config.image_size,
                    patch: j.vision_config.patch_size,
                    eps: j.vision_config.layer_norm_eps,
                    act: activation(&vpath, &j.vision_config.hidden_act)?,
                },
                TextConfig {
                    hidden: t.hidden_size,
                    intermediate: t.intermediate_size,
                    heads,
                    kv_heads: t.num_key_value_heads.unwrap_or(heads),
                    head_dim: t.head_dim.unwrap_or(t.hidden_size / heads),
                    eps: t.rms_norm_eps,
                    vocab: t.vocab_size,
                    layers: t.num_hidden_layers,
                },
                j.scale_factor,
            )
        }
        None if p.vlm_model_name == SMOLVLM2_500M => smolvlm2_500m(),
        None => {
            return Err(file_err(
                path.display(),
                format!(
                    "`vlm_model_name` {:?} is neither a folder with a SmolVLM config.json (absolute or relative to the policy) nor {SMOLVLM2_500M:?}",
                    p.vlm_model_name
                ),
            ))
        }
    };
    let vlm_layers = if p.num_vlm_layers > 0 {
        (p.num_vlm_layers as usize).min(text_cfg.layers)
    } else {
        text_cfg.layers
    };
    let expert_layers = if p.num_expert_layers > 0 {
        p.num_expert_layers as usize
    } else {
        vlm_layers
    };
    if vlm_layers % expert_layers != 0 {
        return Err(file_err(
            path.display(),
            format!(
                "`num_expert_layers` {expert_layers} does not divide the {vlm_layers} VLM layers"
            ),
        ));
    }
    let expert_hidden = (text_cfg.hidden as f64 * p.expert_width_multiplier) as usize;
    let grid = vision.image_size / vision.patch;
    if grid * vision.patch != vision.image_size || grid % scale_factor != 0 {
        return Err(file_err(
            path.display(),
            format!(
                "a {}px image in {}px patches does not shuffle by {scale_factor}",
                vision.image_size, vision.patch
            ),
        ));
    }
    let cfg = SmolVlaConfig {
        expert_intermediate: expert_intermediate(expert_hidden),
        vision,
        text: text_cfg,
        scale_factor,
        vlm_layers,
        expert_layers,
        expert_hidden,
        self_attn_every_n_layers: p.self_attn_every_n_layers,
        cross_attention: p.attention_mode.contains("cross"),
        chunk: p.chunk_size,
        n_action_steps: p.n_action_steps,
        max_state_dim: p.max_state_dim,
        max_action_dim: p.max_action_dim,
        num_steps: p.num_steps,
        resize: p.resize_imgs_with_padding,
        tokenizer_max_length: p.tokenizer_max_length,
        min_period: p.min_period,
        max_period: p.max_period,
        cameras,
        frame_size,
        state_dim,
        action_dim,
        vlm_folder: vlm_dir,
        vlm_model_name: p.vlm_model_name,
        gsr,
    };
    // lerobot's forward needs an expert layer wherever the expert self-attends
    if let Some(i) =
        (0..cfg.vlm_layers).find(|&i| cfg.self_attends(i) && cfg.expert_index(i).is_none())
    {
        return Err(file_err(
            path.display(),
            format!("VLM layer {i} self-attends but has no expert layer (num_expert_layers {expert_layers}, self_attn_every_n_layers {})", cfg.self_attn_every_n_layers),
        ));
    }
    Ok(cfg)
}
