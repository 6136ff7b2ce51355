//! ParaVLA (models.md §6): frozen T5 on the instruction (once per task, cached), a shared
//! DINOv2 on both cameras (once per control step), and the flow-matching expert that fuses them
//! (20 Euler steps over a 16-action chunk), with ACT temporal ensembling of the executed actions.
//!
//! One control step (every environment of the batch) is recorded as one submit: frame
//! preprocessing, DINOv2, the visual K/V, the conditioning of every integration step, the 20
//! Euler steps and the read-back. A new instruction costs one more submit (T5 and its K/V),
//! once per process.
//!
//! Checkpoint folder (docs/paravla-checkpoint.md): `config.json` (`model_type: "paravla"`) and
//! `model.safetensors` with the expert's tensors and the normalisation statistics; the encoders
//! are Hugging Face folders named by the config (or random presets for benchmarks).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use engine::{Context, DType, Tensor};

use crate::checkpoint::{self, Checkpoint, CheckpointError, NamedTensor, Result};
use crate::dinov2::{Dinov2, Dinov2Config};
use crate::expert::{Caching, Expert, ExpertConfig, KeyValues, TextInput};
use crate::flow::TemporalEnsembler;
use crate::preprocess::{Preprocess, Resize};
use crate::t5::{T5Config, T5Encoder, TokenBatch};
use crate::tokenizer::T5Tokenizer;
use policy::{Action, Observation, Policy, PolicyError};

pub const FORMAT_VERSION: u64 = 1;

/// Where an encoder's weights come from.
#[derive(Clone, Debug, PartialEq)]
pub enum EncoderSource {
    /// A Hugging Face folder (relative paths are relative to the checkpoint folder).
    Folder(PathBuf),
    /// Random weights of a named preset (`t5-large`, `flan-t5-large`, `dinov2-large`), drawn on
    /// the device at load: benchmarks at real size without a download.
    Random { preset: String, seed: u64 },
}

impl EncoderSource {
    fn to_json(&self) -> serde_json::Value {
        match self {
            EncoderSource::Folder(p) => serde_json::json!({ "path": p }),
            EncoderSource::Random { preset, seed } => {
                serde_json::json!({ "random": preset, "seed": seed })
            }
        }
    }

    fn from_json(v: &serde_json::Value, field: &str, cfg_path: &Path) -> Result<EncoderSource> {
        if let Some(p) = v["path"].as_str() {
            return Ok(EncoderSource::Folder(PathBuf::from(p)));
        }
        if let Some(r) = v["random"].as_str() {
            return Ok(EncoderSource::Random {
                preset: r.into(),
                seed: v["seed"].as_u64().unwrap_or(0),
            });
        }
        Err(bad(
            cfg_path,
            format!("`{field}` needs {{\"path\": DIR}} or {{\"random\": PRESET, \"seed\": N}}"),
        ))
    }
}

/// Temporal ensembling options (models.md §7): weights exp(−m·i), i = 0 the oldest prediction
/// when `oldest_first` (ACT), else the newest.
#[derive(Clone, Debug, PartialEq)]
pub struct Ensembling {
    pub m: f64,
    pub oldest_first: bool,
    pub ensemble_gripper: bool,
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

fn bad(path: &Path, m: impl std::fmt::Display) -> CheckpointError {
    CheckpointError::File {
        path: path.display().to_string(),
        message: m.to_string(),
    }
}

fn resize_name(r: Resize) -> &'static str {
    match r {
        Resize::Bilinear => "bilinear",
        Resize::BilinearAntialias => "bilinear-aa",
        Resize::Bicubic => "bicubic",
        Resize::BicubicAntialias => "bicubic-aa",
        Resize::HfResize256Crop224 => "resize256-crop224",
    }
}

impl ParaVlaConfig {
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "model_type": "paravla",
            "format_version": FORMAT_VERSION,
            // f32 → shortest decimal (1e-6, not 9.99999997e-7)
            "expert": { "heads": self.heads, "eps": self.eps.to_string().parse::<f64>().unwrap_or(1e-6) },
            "flow": { "steps": self.flow_steps, "execute": self.execute },
            "temporal_ensembling": {
                "m": self.ensembling.m,
                "oldest_first": self.ensembling.oldest_first,
                "ensemble_gripper": self.ensembling.ensemble_gripper,
            },
            "image": { "size": self.image_size, "resize": resize_name(self.resize),
                       "cameras": ["agentview", "wrist"] },
            "normalization": "mean_std",
            "text_encoder": self.text_encoder.to_json(),
            "vision_encoder": self.vision_encoder.to_json(),
            "tokenizer": self.tokenizer,
        })
    }

    pub fn from_json(v: &serde_json::Value, path: &Path) -> Result<ParaVlaConfig> {
        if v["model_type"].as_str() != Some("paravla") {
            return Err(bad(path, "`model_type` is not \"paravla\""));
        }
        if let Some(f) = v["format_version"].as_u64() {
            if f > FORMAT_VERSION {
                return Err(bad(
                    path,
                    format!(
                        "`format_version` {f} is newer than this build reads ({FORMAT_VERSION})"
                    ),
                ));
            }
        }
        if let Some(n) = v["normalization"].as_str() {
            if n != "mean_std" {
                return Err(bad(
                    path,
                    format!("`normalization` {n:?}: only \"mean_std\""),
                ));
            }
        }
        let uint = |ptr: &str, default: usize| -> Result<usize> {
            match v.pointer(ptr) {
                None | Some(serde_json::Value::Null) => Ok(default),
                Some(x) => x
                    .as_u64()
                    .map(|x| x as usize)
                    .ok_or_else(|| bad(path, format!("`{ptr}` is not a non-negative integer"))),
            }
        };
        let te = &v["temporal_ensembling"];
        let resize_s = v
            .pointer("/image/resize")
            .and_then(|x| x.as_str())
            .unwrap_or("bilinear");
        let c = ParaVlaConfig {
            heads: uint("/expert/heads", 16)?,
            eps: v
                .pointer("/expert/eps")
                .and_then(|x| x.as_f64())
                .unwrap_or(1e-6) as f32,
            flow_steps: uint("/flow/steps", 20)?,
            execute: uint("/flow/execute", 8)?,
            ensembling: Ensembling {
                m: te["m"].as_f64().unwrap_or(0.9),
                oldest_first: te["oldest_first"].as_bool().unwrap_or(true),
                ensemble_gripper: te["ensemble_gripper"].as_bool().unwrap_or(true),
            },
            image_size: uint("/image/size", 224)?,
            resize: Resize::parse(resize_s).ok_or_else(|| {
                bad(
                    path,
                    format!("`image.resize` {resize_s:?} is not a known filter"),
                )
            })?,
            text_encoder: EncoderSource::from_json(&v["text_encoder"], "text_encoder", path)?,
            vision_encoder: EncoderSource::from_json(&v["vision_encoder"], "vision_encoder", path)?,
            tokenizer: v["tokenizer"].as_str().map(PathBuf::from),
        };
        if c.flow_steps == 0 || c.execute == 0 {
            return Err(bad(
                path,
                "`flow.steps` and `flow.execute` must be at least 1",
            ));
        }
        Ok(c)
    }
}

/// Mean/std normalisation of states and actions (`normalization.{state,action}.{mean,std}`).
#[derive(Clone, Debug)]
pub struct Normalization {
    pub state_mean: Vec<f32>,
    pub state_std: Vec<f32>,
    pub action_mean: Vec<f32>,
    pub action_std: Vec<f32>,
}

impl Normalization {
    pub fn identity(state_dim: usize, action_dim: usize) -> Normalization {
        Normalization {
            state_mean: vec![0.0; state_dim],
            state_std: vec![1.0; state_dim],
            action_mean: vec![0.0; action_dim],
            action_std: vec![1.0; action_dim],
        }
    }

    fn tensors(&self) -> Vec<NamedTensor> {
        let t = |n: &str, v: &[f32]| NamedTensor {
            name: format!("normalization.{n}"),
            shape: vec![v.len()],
            data: v.to_vec(),
        };
        vec![
            t("state.mean", &self.state_mean),
            t("state.std", &self.state_std),
            t("action.mean", &self.action_mean),
            t("action.std", &self.action_std),
        ]
    }

    fn load(ck: &Checkpoint, s: usize, a: usize) -> Result<Normalization> {
        let n = Normalization {
            state_mean: ck.f32s("normalization.state.mean", &[s])?,
            state_std: ck.f32s("normalization.state.std", &[s])?,
            action_mean: ck.f32s("normalization.action.mean", &[a])?,
            action_std: ck.f32s("normalization.action.std", &[a])?,
        };
        for (name, v) in [("state.std", &n.state_std), ("action.std", &n.action_std)] {
            if let Some(x) = v.iter().find(|x| !(**x > 0.0 && x.is_finite())) {
                return Err(bad(
                    &ck.folder,
                    format!("tensor `normalization.{name}` holds {x}; every std must be > 0"),
                ));
            }
        }
        Ok(n)
    }

    pub fn state(&self, s: &[f64]) -> Vec<f32> {
        s.iter()
            .enumerate()
            .map(|(i, v)| ((*v - self.state_mean[i] as f64) / self.state_std[i] as f64) as f32)
            .collect()
    }

    pub fn action(&self, a: &[f32]) -> Vec<f64> {
        a.iter()
            .enumerate()
            .map(|(i, v)| *v as f64 * self.action_std[i] as f64 + self.action_mean[i] as f64)
            .collect()
    }
}

/// Seed of the flow noise of one control step: the episode seed and the policy step, through
/// the engine's counter-based Philox (stream = step), so any backend and batch reproduces it.
pub fn flow_noise(episode_seed: u64, step: u64, n: usize) -> Vec<f32> {
    engine::rng::normal(episode_seed, step, 0, n)
}

pub struct ParaVla {
    pub config: ParaVlaConfig,
    pub folder: PathBuf,
    ctx: Context,
    pub t5: T5Encoder,
    tokenizer: Option<T5Tokenizer>,
    pub dinov2: Dinov2,
    pub expert: Expert,
    pub normalization: Normalization,
    preprocess: Preprocess,
    pub caching: Caching,
    /// Text K/V per instruction: per block (L, 2d).
    text_kv: HashMap<String, Vec<Tensor>>,
    /// The last batch's text K/V, reused while the batch's instructions do not change.
    batch_text: Option<(Vec<String>, KeyValues)>,
    ensemblers: Vec<TemporalEnsembler>,
    /// Submits of the last `act` (control step, plus text encodings).
    pub last_submits: usize,
    pub last_dispatches: u32,
}

fn resolve(folder: &Path, p: &Path) -> PathBuf {
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        folder.join(p)
    }
}

fn load_t5(ctx: &Context, folder: &Path, src: &EncoderSource) -> Result<T5Encoder> {
    match src {
        EncoderSource::Folder(p) => T5Encoder::load(ctx, &resolve(folder, p)),
        EncoderSource::Random { preset, seed } => {
            let c = match preset.as_str() {
                "t5-large" => T5Config::t5_large(),
                "flan-t5-large" => T5Config::flan_t5_large(),
                other => {
                    return Err(bad(
                        &folder.join("config.json"),
                        format!("text_encoder preset {other:?} (t5-large, flan-t5-large)"),
                    ))
                }
            };
            T5Encoder::random(ctx, c, *seed)
        }
    }
}

fn load_dinov2(ctx: &Context, folder: &Path, src: &EncoderSource) -> Result<Dinov2> {
    match src {
        EncoderSource::Folder(p) => Dinov2::load(ctx, &resolve(folder, p)),
        EncoderSource::Random { preset, seed } => match preset.as_str() {
            "dinov2-large" => Dinov2::random(ctx, Dinov2Config::large(), *seed),
            other => Err(bad(
                &folder.join("config.json"),
                format!("vision_encoder preset {other:?} (dinov2-large)"),
            )),
        },
    }
}

impl ParaVla {
    pub fn load(ctx: &Context, folder: &Path) -> Result<ParaVla> {
        let cfg_path = folder.join("config.json");
        let text = std::fs::read_to_string(&cfg_path).map_err(|e| bad(&cfg_path, e))?;
        let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(&cfg_path, e))?;
        let config = ParaVlaConfig::from_json(&v, &cfg_path)?;
        let ck = Checkpoint::open(folder)?;
        let expert = Expert::load(ctx, &ck, config.heads, config.eps)?;
        let ec = &expert.config;
        let normalization = Normalization::load(&ck, ec.state_dim, ec.action_dim)?;
        let t5 = load_t5(ctx, folder, &config.text_encoder)?;
        let dinov2 = load_dinov2(ctx, folder, &config.vision_encoder)?;
        if t5.config.d_model != ec.txt_dim {
            return Err(bad(
                folder,
                format!(
                    "text encoder width {} but `txt.proj.weight` expects {}",
                    t5.config.d_model, ec.txt_dim
                ),
            ));
        }
        if dinov2.config.hidden != ec.vis_dim {
            return Err(bad(
                folder,
                format!(
                    "vision encoder width {} but `vis.cam_embed` expects {}",
                    dinov2.config.hidden, ec.vis_dim
                ),
            ));
        }
        if ec.cameras != 2 {
            return Err(bad(
                folder,
                format!("`vis.cam_embed` has {} cameras; LIBERO gives 2", ec.cameras),
            ));
        }
        if config.execute > ec.chunk {
            return Err(bad(
                &cfg_path,
                format!(
                    "`flow.execute` {} exceeds the chunk ({})",
                    config.execute, ec.chunk
                ),
            ));
        }
        let tok_path = match (&config.tokenizer, &config.text_encoder) {
            (Some(p), _) => Some(resolve(folder, p)),
            (None, EncoderSource::Folder(p)) => Some(resolve(folder, p).join("tokenizer.json")),
            (None, EncoderSource::Random { .. }) => None,
        };
        let tokenizer = match tok_path {
            Some(p) if p.is_file() => Some(T5Tokenizer::from_file(&p).map_err(|e| bad(&p, e))?),
            Some(p) if config.tokenizer.is_some() => {
                return Err(bad(&p, "tokenizer file not found"));
            }
            _ => None,
        };
        let preprocess = Preprocess::new(ctx, config.resize, config.image_size);
        Ok(ParaVla {
            folder: folder.to_path_buf(),
            ctx: ctx.clone(),
            t5,
            tokenizer,
            dinov2,
            expert,
            normalization,
            preprocess,
            caching: Caching::default(),
            text_kv: HashMap::new(),
            batch_text: None,
            ensemblers: Vec::new(),
            last_submits: 0,
            last_dispatches: 0,
            config,
        })
    }

    /// Encodes any instruction not seen before (T5 + text K/V, one submit for all of them).
    fn ensure_text(&mut self, instructions: &[&str]) -> Result<usize> {
        let mut new: Vec<&str> = instructions
            .iter()
            .copied()
            .filter(|i| !self.text_kv.contains_key(*i))
            .collect();
        new.sort();
        new.dedup();
        if new.is_empty() {
            return Ok(0);
        }
        let tok = self.tokenizer.as_ref().ok_or_else(|| {
            bad(
                &self.folder,
                "no tokenizer: set `tokenizer` in config.json (or give the text encoder folder a tokenizer.json)",
            )
        })?;
        let mut rec = self.ctx.recorder("paravla text");
        let mut out = Vec::new();
        for text in &new {
            let ids = tok
                .encode_instruction(text)
                .map_err(|e| bad(&self.folder, e))?
                .ids;
            let (t, _) = self.t5.forward(&mut rec, &TokenBatch::pad(&[ids]), false)?;
            let l = t.shape()[1];
            let t = t.reshape(&[l, self.t5.config.d_model])?;
            out.push((text.to_string(), self.expert.text_kv(&mut rec, &t)?));
        }
        rec.submit();
        self.text_kv.extend(out);
        Ok(1)
    }

    fn ensembler(&mut self, env: usize) -> &mut TemporalEnsembler {
        while self.ensemblers.len() <= env {
            let e = &self.config.ensembling;
            let mut te = TemporalEnsembler::new(e.m, e.oldest_first);
            te.ensemble_gripper = e.ensemble_gripper;
            self.ensemblers.push(te);
        }
        &mut self.ensemblers[env]
    }

    /// One batched model call: the raw action chunks (B, C, A) in action units, before
    /// ensembling (one submit, plus one per batch of new instructions).
    pub fn chunks(&mut self, obs: &[Observation]) -> Result<Vec<Vec<Vec<f64>>>> {
        let ec = self.expert.config.clone();
        let b = obs.len();
        if b == 0 {
            return Ok(vec![]);
        }
        let instructions: Vec<&str> = obs.iter().map(|o| o.instruction.as_str()).collect();
        let mut submits = self.ensure_text(&instructions)?;
        let size = self.config.image_size;
        let mut frames = Vec::with_capacity(2 * b * size * size * 3);
        for o in obs {
            let f = o.frames.as_ref().ok_or_else(|| {
                bad(
                    Path::new("observation"),
                    format!("environment {} has no camera frames", o.env),
                )
            })?;
            if f.size != size {
                return Err(bad(
                    Path::new("observation"),
                    format!(
                        "frames of environment {} are {}², the policy reads {size}²",
                        o.env, f.size
                    ),
                ));
            }
            frames.extend_from_slice(&f.agentview);
            frames.extend_from_slice(&f.wrist);
        }
        let state: Vec<f32> = obs
            .iter()
            .flat_map(|o| self.normalization.state(&o.state))
            .collect();
        let per = ec.chunk * ec.action_dim;
        let noise: Vec<f32> = obs
            .iter()
            .flat_map(|o| flow_noise(o.episode_seed, o.step, per))
            .collect();
        let key: Vec<String> = instructions.iter().map(|s| s.to_string()).collect();
        let mut rec = self.ctx.recorder("paravla control step");
        if self
            .batch_text
            .as_ref()
            .map(|(k, _)| k != &key)
            .unwrap_or(true)
        {
            let kvs: Vec<&[Tensor]> = instructions
                .iter()
                .map(|i| self.text_kv[*i].as_slice())
                .collect();
            let shared = instructions.iter().all(|i| *i == instructions[0]);
            let kv = self.expert.batch_text(&mut rec, &kvs, shared)?;
            self.batch_text = Some((key, kv));
        }
        let frames_t = self.ctx.upload_rgb8(2 * b, size, size, &frames)?;
        let pixels = self
            .preprocess
            .record(&mut rec, &frames_t, 2 * b, size, size)?;
        let (vis, _) = self.dinov2.forward(&mut rec, &pixels, false)?;
        let t = vis.shape()[1];
        let vis = vis.reshape(&[b, 2 * t, self.dinov2.config.hidden])?;
        let state_t = self.ctx.upload_f32(&[b, ec.state_dim], &state)?;
        let noise_t = self.ctx.upload_f32(&[b, ec.chunk, ec.action_dim], &noise)?;
        let text = &self.batch_text.as_ref().unwrap().1;
        let x = self.expert.sample(
            &mut rec,
            &noise_t,
            &vis,
            TextInput::Cached(text),
            &state_t,
            self.config.flow_steps,
            self.caching,
        )?;
        self.last_dispatches = rec.dispatches();
        let r = rec.read(&x);
        rec.submit();
        submits += 1;
        self.last_submits = submits;
        let x = r.wait()?;
        Ok(x.chunks_exact(per)
            .map(|c| {
                c.chunks_exact(ec.action_dim)
                    .map(|a| self.normalization.action(a))
                    .collect()
            })
            .collect())
    }
}

impl Policy for ParaVla {
    fn id(&self) -> String {
        self.folder.display().to_string()
    }

    fn frame_size(&self) -> Option<usize> {
        Some(self.config.image_size)
    }

    fn reset(&mut self, env: usize, _episode_key: &str) {
        self.ensembler(env).reset();
    }

    fn act(&mut self, obs: &[Observation]) -> std::result::Result<Vec<Vec<Action>>, PolicyError> {
        if self.expert.config.action_dim != 7 || self.expert.config.state_dim != 8 {
            return Err(PolicyError(format!(
                "{}: LIBERO needs 7-d actions and 8-d states, the expert has {} and {}",
                self.folder.display(),
                self.expert.config.action_dim,
                self.expert.config.state_dim
            )));
        }
        let chunks = self.chunks(obs).map_err(|e| PolicyError(e.to_string()))?;
        let execute = self.config.execute;
        Ok(obs
            .iter()
            .zip(chunks)
            .map(|(o, chunk)| {
                let chunk: Vec<[f64; 7]> = chunk
                    .iter()
                    .map(|a| std::array::from_fn(|i| a[i]))
                    .collect();
                self.ensembler(o.env).push(chunk, execute)
            })
            .collect())
    }
}

/// Preset sizes for `paravla init paravla`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Preset {
    /// Config A (d = 384) over t5-large and dinov2-large.
    PaperA,
    /// Config B (d = 1024).
    PaperB,
    /// A small model with small random encoders written beside it (tests, demos).
    Tiny,
}

impl Preset {
    pub fn parse(s: &str) -> Option<Preset> {
        Some(match s {
            "paper-a" => Preset::PaperA,
            "paper-b" => Preset::PaperB,
            "tiny" => Preset::Tiny,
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
        }
    }
}

pub struct InitOptions {
    pub preset: Preset,
    pub seed: u64,
    /// Hugging Face folders for the encoders (paper presets; random presets otherwise).
    pub t5: Option<PathBuf>,
    pub dinov2: Option<PathBuf>,
    /// tokenizer.json copied into the checkpoint.
    pub tokenizer: Option<PathBuf>,
    pub dtype: DType,
    /// Std of the adaLN weights: 0 is adaLN-zero (training init); > 0 makes every block act.
    pub ada_std: f32,
}

fn width_of(folder: &Path, field: &str) -> Result<usize> {
    let p = folder.join("config.json");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).map_err(|e| bad(&p, e))?)
            .map_err(|e| bad(&p, e))?;
    v[field]
        .as_u64()
        .map(|x| x as usize)
        .ok_or_else(|| bad(&p, format!("missing integer field `{field}`")))
}

/// Writes a random-initialised ParaVLA checkpoint into `dir` (created; an existing
/// config.json is not overwritten).
pub fn init(dir: &Path, o: &InitOptions) -> Result<ParaVlaConfig> {
    let cfg_path = dir.join("config.json");
    if cfg_path.exists() {
        return Err(bad(&cfg_path, "exists; refusing to overwrite a checkpoint"));
    }
    std::fs::create_dir_all(dir).map_err(|e| bad(dir, e))?;
    let mut ec = o.preset.expert();
    let mut tokenizer = None;
    if let Some(t) = &o.tokenizer {
        let dst = dir.join("tokenizer.json");
        std::fs::copy(t, &dst).map_err(|e| bad(t, e))?;
        tokenizer = Some(PathBuf::from("tokenizer.json"));
    }
    let (text_encoder, vision_encoder) = if o.preset == Preset::Tiny {
        let vocab = match &o.tokenizer {
            Some(t) => T5Tokenizer::from_file(t)
                .map_err(|e| bad(t, e))?
                .vocab_size(),
            None => 32128,
        };
        let t5 = T5Config {
            d_model: ec.txt_dim,
            d_kv: 16,
            num_heads: 4,
            d_ff: 128,
            num_layers: 2,
            vocab_size: vocab,
            ..T5Config::t5_large()
        };
        checkpoint::write_folder(
            &dir.join("text_encoder"),
            &t5.hf_config(),
            &t5.hf_random_tensors(o.seed ^ 0x75),
            o.dtype,
        )?;
        let dino = Dinov2Config {
            hidden: ec.vis_dim,
            layers: 2,
            heads: 4,
            mlp_hidden: 4 * ec.vis_dim,
            grid: 16,
            ..Dinov2Config::large()
        };
        checkpoint::write_folder(
            &dir.join("vision_encoder"),
            &dino.hf_config(),
            &dino.hf_random_tensors(o.seed ^ 0xd2),
            o.dtype,
        )?;
        (
            EncoderSource::Folder("text_encoder".into()),
            EncoderSource::Folder("vision_encoder".into()),
        )
    } else {
        let t = match &o.t5 {
            Some(p) => {
                ec.txt_dim = width_of(p, "d_model")?;
                EncoderSource::Folder(p.clone())
            }
            None => EncoderSource::Random {
                preset: "t5-large".into(),
                seed: o.seed ^ 0x75,
            },
        };
        let v = match &o.dinov2 {
            Some(p) => {
                ec.vis_dim = width_of(p, "hidden_size")?;
                EncoderSource::Folder(p.clone())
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
        ensembling: Ensembling {
            m: 0.9,
            oldest_first: true,
            ensemble_gripper: true,
        },
        image_size: 224,
        resize: Resize::Bilinear,
        text_encoder,
        vision_encoder,
        tokenizer,
    };
    let mut tensors = ec.random_tensors(o.seed, 0.02, o.ada_std);
    tensors.extend(Normalization::identity(ec.state_dim, ec.action_dim).tensors());
    // model.safetensors first: config.json marks a complete checkpoint
    let st = serde_json::json!({});
    let tmp_dir = dir.join(".weights");
    checkpoint::write_folder(&tmp_dir, &st, &tensors, o.dtype)?;
    let dst = dir.join("model.safetensors");
    std::fs::rename(tmp_dir.join("model.safetensors"), &dst).map_err(|e| bad(&dst, e))?;
    let _ = std::fs::remove_dir_all(&tmp_dir);
    std::fs::write(
        &cfg_path,
        serde_json::to_string_pretty(&config.to_json()).expect("json") + "\n",
    )
    .map_err(|e| bad(&cfg_path, e))?;
    Ok(config)
}
