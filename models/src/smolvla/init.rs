//! Random-initialised SmolVLA checkpoints in lerobot's layout (`paravla init smolvla`): the
//! policy's `config.json` (lerobot's fields, `"type": "smolvla"`, LIBERO's features),
//! `model.safetensors` under lerobot's tensor names, the processors lerobot saves (identity
//! statistics: mean 0, std 1), and the backbone folder `vlm/` with a SmolVLM `config.json` and a
//! byte-level tokenizer (random weights need no real vocabulary). `base` has smolvla_base's
//! sizes (SmolVLM2-500M, 16 VLM layers, a 720-wide expert); `tiny` is small enough for tests.
//! GSR and Native+T5 add the grounding and name a text encoder (random T5-large for base, a small
//! random T5 written beside the policy for tiny, or a given folder).

use std::path::{Path, PathBuf};

use engine::DType;
use serde_json::json;

use super::config::{expert_intermediate, GsrVariant, TextConfig, VisionConfig};
use crate::checkpoint::{serialize, write_folder, NamedTensor};
use crate::error::{file_err, Result};
use crate::random::RandomTensors;
use crate::t5::T5Config;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SmolVlaPreset {
    Base,
    Tiny,
}

impl SmolVlaPreset {
    pub fn parse(s: &str) -> Option<SmolVlaPreset> {
        match s {
            "base" => Some(SmolVlaPreset::Base),
            "tiny" => Some(SmolVlaPreset::Tiny),
            _ => None,
        }
    }
}

pub struct SmolVlaInit {
    pub preset: SmolVlaPreset,
    /// None: native.
    pub variant: Option<GsrVariant>,
    /// A Hugging Face text encoder folder for GSR (default: see the module's doc).
    pub text_encoder: Option<PathBuf>,
    pub seed: u64,
    /// Storage dtype of the weights (lerobot stores smolvla_base's VLM in bf16).
    pub dtype: DType,
    /// Side of the square LIBERO frames (lerobot's LIBERO datasets: 256).
    pub frame: usize,
}

struct Sizes {
    vision: VisionConfig,
    text: TextConfig,
    scale_factor: usize,
    vlm_layers: usize,
    width_multiplier: f64,
    chunk: usize,
    steps: usize,
    resize: usize,
}

fn sizes(p: SmolVlaPreset) -> Sizes {
    use engine::ops::Activation::GeluTanh;
    match p {
        SmolVlaPreset::Base => {
            // SmolVLM2-500M's sizes, its text model truncated to SmolVLA's 16 layers
            let (vision, mut text, scale_factor) = super::config::smolvlm2_500m();
            text.layers = 16;
            Sizes {
                vision,
                text,
                scale_factor,
                vlm_layers: 16,
                width_multiplier: 0.75,
                chunk: 50,
                steps: 10,
                resize: 512,
            }
        }
        SmolVlaPreset::Tiny => Sizes {
            vision: VisionConfig {
                hidden: 32,
                intermediate: 64,
                layers: 2,
                heads: 4,
                image_size: 64,
                patch: 8,
                eps: 1e-6,
                act: GeluTanh,
            },
            text: TextConfig {
                hidden: 48,
                intermediate: 96,
                heads: 3,
                kv_heads: 1,
                head_dim: 16,
                eps: 1e-5,
                vocab: 300,
                layers: 4,
            },
            scale_factor: 2,
            vlm_layers: 4,
            width_multiplier: 0.75,
            chunk: 10,
            steps: 4,
            resize: 64,
        },
    }
}

/// Every tensor of the policy under lerobot's names, `N(0, 1/fan_in)` for matrices (norm
/// weights 1, biases 0): a random policy that runs, not a trained one.
fn tensors(s: &Sizes, gsr_text_width: Option<usize>, seed: u64) -> Vec<NamedTensor> {
    let mut r = RandomTensors::new(seed);
    let (v, t) = (&s.vision, &s.text);
    let lin = |r: &mut RandomTensors, name: String, n: usize, k: usize, bias: bool| {
        r.push(
            format!("{name}.weight"),
            vec![n, k],
            1.0 / (k as f32).sqrt(),
            0.0,
        );
        if bias {
            r.push(format!("{name}.bias"), vec![n], 0.0, 0.0);
        }
    };
    let vm = "model.vlm_with_expert.vlm.model";
    let e = format!("{vm}.vision_model");
    r.push(
        format!("{e}.embeddings.patch_embedding.weight"),
        vec![v.hidden, 3, v.patch, v.patch],
        1.0 / ((3 * v.patch * v.patch) as f32).sqrt(),
        0.0,
    );
    r.push(
        format!("{e}.embeddings.patch_embedding.bias"),
        vec![v.hidden],
        0.0,
        0.0,
    );
    let grid = v.image_size / v.patch;
    r.push(
        format!("{e}.embeddings.position_embedding.weight"),
        vec![grid * grid, v.hidden],
        0.02,
        0.0,
    );
    for l in 0..v.layers {
        let p = format!("{e}.encoder.layers.{l}");
        for n in ["layer_norm1", "layer_norm2"] {
            r.push(format!("{p}.{n}.weight"), vec![v.hidden], 0.0, 1.0);
            r.push(format!("{p}.{n}.bias"), vec![v.hidden], 0.0, 0.0);
        }
        for n in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            lin(
                &mut r,
                format!("{p}.self_attn.{n}"),
                v.hidden,
                v.hidden,
                true,
            );
        }
        lin(
            &mut r,
            format!("{p}.mlp.fc1"),
            v.intermediate,
            v.hidden,
            true,
        );
        lin(
            &mut r,
            format!("{p}.mlp.fc2"),
            v.hidden,
            v.intermediate,
            true,
        );
    }
    r.push(
        format!("{e}.post_layernorm.weight"),
        vec![v.hidden],
        0.0,
        1.0,
    );
    r.push(format!("{e}.post_layernorm.bias"), vec![v.hidden], 0.0, 0.0);
    let sf = s.scale_factor;
    lin(
        &mut r,
        format!("{vm}.connector.modality_projection.proj"),
        t.hidden,
        v.hidden * sf * sf,
        false,
    );
    r.push(
        format!("{vm}.text_model.embed_tokens.weight"),
        vec![t.vocab, t.hidden],
        0.02,
        0.0,
    );
    let (qd, kvd) = (t.heads * t.head_dim, t.kv_heads * t.head_dim);
    let decoder = |r: &mut RandomTensors, p: &str, d: usize, ff: usize, cross: bool| {
        let mut lin = |name: String, n: usize, k: usize| {
            r.push(
                format!("{name}.weight"),
                vec![n, k],
                1.0 / (k as f32).sqrt(),
                0.0,
            )
        };
        lin(format!("{p}.self_attn.q_proj"), qd, d);
        let kin = if cross { kvd } else { d };
        lin(format!("{p}.self_attn.k_proj"), kvd, kin);
        lin(format!("{p}.self_attn.v_proj"), kvd, kin);
        lin(format!("{p}.self_attn.o_proj"), d, qd);
        lin(format!("{p}.mlp.gate_proj"), ff, d);
        lin(format!("{p}.mlp.up_proj"), ff, d);
        lin(format!("{p}.mlp.down_proj"), d, ff);
        r.push(format!("{p}.input_layernorm.weight"), vec![d], 0.0, 1.0);
        r.push(
            format!("{p}.post_attention_layernorm.weight"),
            vec![d],
            0.0,
            1.0,
        );
    };
    for l in 0..s.vlm_layers {
        decoder(
            &mut r,
            &format!("{vm}.text_model.layers.{l}"),
            t.hidden,
            t.intermediate,
            false,
        );
    }
    r.push(
        format!("{vm}.text_model.norm.weight"),
        vec![t.hidden],
        0.0,
        1.0,
    );
    let we = (t.hidden as f64 * s.width_multiplier) as usize;
    let fe = expert_intermediate(we);
    for l in 0..s.vlm_layers {
        // lerobot's defaults: self-attention every 2nd layer, as many expert layers as VLM ones
        decoder(
            &mut r,
            &format!("model.vlm_with_expert.lm_expert.layers.{l}"),
            we,
            fe,
            l % 2 != 0,
        );
    }
    r.push(
        "model.vlm_with_expert.lm_expert.norm.weight".into(),
        vec![we],
        0.0,
        1.0,
    );
    lin(&mut r, "model.state_proj".into(), t.hidden, 32, true);
    lin(&mut r, "model.action_in_proj".into(), we, 32, true);
    lin(&mut r, "model.action_out_proj".into(), 32, we, true);
    lin(&mut r, "model.action_time_mlp_in".into(), we, 2 * we, true);
    lin(&mut r, "model.action_time_mlp_out".into(), we, we, true);
    if let Some(tw) = gsr_text_width {
        let w = t.hidden;
        lin(&mut r, "model.gsr.proj".into(), w, tw, true);
        for n in ["ln_q", "ln_kv"] {
            r.push(format!("model.gsr.{n}.weight"), vec![w], 0.0, 1.0);
            r.push(format!("model.gsr.{n}.bias"), vec![w], 0.0, 0.0);
        }
        r.push(
            "model.gsr.attn.in_proj_weight".into(),
            vec![3 * w, w],
            1.0 / (w as f32).sqrt(),
            0.0,
        );
        r.push("model.gsr.attn.in_proj_bias".into(), vec![3 * w], 0.0, 0.0);
        lin(&mut r, "model.gsr.attn.out_proj".into(), w, w, true);
        // g initialised to 1.0 (spec §5.2)
        r.push("model.gsr.gate".into(), vec![1], 0.0, 1.0);
    }
    r.tensors
}

/// An f32 as the shortest decimal that reads back as it (1e-5, not 9.999999747378752e-6).
fn decimal(x: f32) -> f64 {
    x.to_string().parse().expect("a float prints as a float")
}

fn write_json(path: &Path, v: &serde_json::Value) -> Result<()> {
    std::fs::write(path, serde_json::to_string_pretty(v).expect("json") + "\n")
        .map_err(|e| file_err(path.display(), e))
}

/// Writes a random SmolVLA policy folder at `out`.
pub fn init(out: &Path, o: &SmolVlaInit) -> Result<()> {
    let s = sizes(o.preset);
    std::fs::create_dir_all(out).map_err(|e| file_err(out.display(), e))?;
    // the backbone: SmolVLM's config and a byte-level tokenizer whose `</s>` pads
    let vlm = out.join("vlm");
    std::fs::create_dir_all(&vlm).map_err(|e| file_err(vlm.display(), e))?;
    let (v, t) = (&s.vision, &s.text);
    write_json(
        &vlm.join("config.json"),
        &json!({
            "model_type": "smolvlm",
            "scale_factor": s.scale_factor,
            "vision_config": {
                "model_type": "smolvlm_vision", "hidden_size": v.hidden,
                "intermediate_size": v.intermediate, "num_hidden_layers": v.layers,
                "num_attention_heads": v.heads, "image_size": v.image_size,
                "patch_size": v.patch, "layer_norm_eps": decimal(v.eps), "hidden_act": "gelu_pytorch_tanh",
            },
            "text_config": {
                "model_type": "llama", "hidden_size": t.hidden,
                "intermediate_size": t.intermediate, "num_hidden_layers": t.layers,
                "num_attention_heads": t.heads, "num_key_value_heads": t.kv_heads,
                "head_dim": t.head_dim, "rms_norm_eps": decimal(t.eps), "vocab_size": t.vocab,
            },
        }),
    )?;
    crate::tokenizer::write_byte_level(&vlm.join("tokenizer.json"))
        .map_err(|e| file_err(vlm.display(), e))?;
    write_json(
        &vlm.join("tokenizer_config.json"),
        &json!({"pad_token": "</s>"}),
    )?;

    // GSR's text encoder
    let (gsr_block, text_width) = match o.variant {
        None => (None, None),
        Some(variant) => {
            let (source, width) = match (&o.text_encoder, o.preset) {
                (Some(dir), _) => {
                    // T5's d_model or BERT's hidden_size
                    let path = dir.join("config.json");
                    let raw =
                        std::fs::read_to_string(&path).map_err(|e| file_err(path.display(), e))?;
                    let v: serde_json::Value =
                        serde_json::from_str(&raw).map_err(|e| file_err(path.display(), e))?;
                    let width = v["d_model"]
                        .as_u64()
                        .or_else(|| v["hidden_size"].as_u64())
                        .ok_or_else(|| {
                            file_err(path.display(), "neither `d_model` nor `hidden_size`")
                        })?;
                    let abs = std::fs::canonicalize(dir).map_err(|e| file_err(dir.display(), e))?;
                    (json!({"path": abs}), width as usize)
                }
                (None, SmolVlaPreset::Base) => {
                    let c = T5Config::preset("t5-large").expect("a preset");
                    (json!({"random": "t5-large", "seed": o.seed}), c.d_model)
                }
                (None, SmolVlaPreset::Tiny) => {
                    let c = T5Config {
                        vocab_size: 257,
                        d_model: 32,
                        d_kv: 8,
                        d_ff: 64,
                        num_layers: 2,
                        num_heads: 4,
                        gated: true,
                        ..T5Config::preset("t5-large").expect("a preset")
                    };
                    let dir = out.join("text_encoder");
                    write_folder(
                        &dir,
                        &crate::random::t5_hf_config(&c),
                        &crate::random::t5_tensors(&c, o.seed + 7),
                        DType::F32,
                    )?;
                    crate::tokenizer::write_byte_level(&dir.join("tokenizer.json"))
                        .map_err(|e| file_err(dir.display(), e))?;
                    (json!({"path": "text_encoder"}), c.d_model)
                }
            };
            let name = match variant {
                GsrVariant::Gsr => "gsr",
                GsrVariant::NativeT5 => "native-t5",
            };
            let mut block = json!({"variant": name, "text_encoder": source, "heads": 8,
                                   "prompt": "perform the task."});
            if o.text_encoder.is_none() && o.preset == SmolVlaPreset::Base {
                // a random T5 has no tokenizer of its own: the backbone's byte-level one
                block["tokenizer"] = json!("vlm/tokenizer.json");
            }
            (Some(block), Some(width))
        }
    };

    let f = o.frame;
    let mut cfg = json!({
        "type": "smolvla",
        "n_obs_steps": 1,
        "input_features": {
            "observation.images.image": {"type": "VISUAL", "shape": [3, f, f]},
            "observation.images.image2": {"type": "VISUAL", "shape": [3, f, f]},
            "observation.state": {"type": "STATE", "shape": [8]},
        },
        "output_features": {"action": {"type": "ACTION", "shape": [7]}},
        "chunk_size": s.chunk,
        "n_action_steps": s.chunk,
        "normalization_mapping": {"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ACTION": "MEAN_STD"},
        "max_state_dim": 32,
        "max_action_dim": 32,
        "resize_imgs_with_padding": [s.resize, s.resize],
        "tokenizer_max_length": 48,
        "num_steps": s.steps,
        "vlm_model_name": "vlm",
        "load_vlm_weights": false,
        "attention_mode": "cross_attn",
        "num_expert_layers": -1,
        "num_vlm_layers": s.vlm_layers,
        "self_attn_every_n_layers": 2,
        "expert_width_multiplier": s.width_multiplier,
        "min_period": 4e-3,
        "max_period": 4.0,
    });
    if let Some(b) = gsr_block {
        cfg["gsr"] = b;
    }
    write_json(&out.join("config.json"), &cfg)?;
    let st = out.join("model.safetensors");
    let bytes = serialize(
        &tensors(&s, text_width, o.seed),
        o.dtype,
        &st.display().to_string(),
    )?;
    let tmp = out.join("model.safetensors.partial");
    std::fs::write(&tmp, bytes).map_err(|e| file_err(tmp.display(), e))?;
    std::fs::rename(&tmp, &st).map_err(|e| file_err(st.display(), e))?;

    // lerobot's processors with identity statistics
    let stats = || -> Vec<NamedTensor> {
        let mut v = Vec::new();
        for (feature, dim) in [("observation.state", 8), ("action", 7)] {
            v.push(NamedTensor {
                name: format!("{feature}.mean"),
                shape: vec![dim],
                data: vec![0.0; dim],
            });
            v.push(NamedTensor {
                name: format!("{feature}.std"),
                shape: vec![dim],
                data: vec![1.0; dim],
            });
        }
        v
    };
    let norm = json!({"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ACTION": "MEAN_STD"});
    let pre_state = "policy_preprocessor_step_5_normalizer_processor.safetensors";
    let post_state = "policy_postprocessor_step_0_unnormalizer_processor.safetensors";
    crate::checkpoint::write_tensors(&out.join(pre_state), &stats())?;
    crate::checkpoint::write_tensors(&out.join(post_state), &stats())?;
    write_json(
        &out.join("policy_preprocessor.json"),
        &json!({"name": "policy_preprocessor", "steps": [
            {"registry_name": "rename_observations_processor", "config": {"rename_map": {}}},
            {"registry_name": "to_batch_processor", "config": {}},
            {"registry_name": "smolvla_new_line_processor", "config": {}},
            {"registry_name": "tokenizer_processor", "config": {"max_length": 48, "task_key": "task",
                "padding_side": "right", "padding": "longest", "truncation": true,
                "tokenizer_name": "vlm"}},
            {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": null}},
            {"registry_name": "normalizer_processor", "config": {"eps": 1e-8, "norm_map": norm},
             "state_file": pre_state},
        ]}),
    )?;
    write_json(
        &out.join("policy_postprocessor.json"),
        &json!({"name": "policy_postprocessor", "steps": [
            {"registry_name": "unnormalizer_processor", "config": {"eps": 1e-8, "norm_map": norm},
             "state_file": post_state},
            {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": null}},
        ]}),
    )?;
    Ok(())
}
