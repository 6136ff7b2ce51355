//! ParaVLA (docs/models/paravla.md): a frozen text encoder (T5 or BERT) on the instruction
//! (once per task, cached), a shared DINOv2 on both cameras (once per control step), and the
//! flow-matching expert that fuses them (20 Euler steps over a 16-action chunk), with ACT
//! temporal ensembling of the executed actions.
//!
//! One control step (every environment of the batch) is recorded as one submit: frame
//! preprocessing, DINOv2, the visual K/V, the conditioning of every integration step, the 20
//! Euler steps and the read-back. A new instruction costs one more submit (the text encoder and
//! its K/V), once per process.
//!
//! Checkpoint folder (docs/paravla-checkpoint.md): `config.json` (`model_type: "paravla"`) and
//! `model.safetensors` with the expert's tensors and the normalisation statistics; the encoders
//! are Hugging Face folders named by the config (or random presets for benchmarks).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use engine::{Context, Tensor};
use policy::{Action, Directions, Observation, Policy, PolicyError, Probe, ProbePoint};

use crate::checkpoint::{Checkpoint, NamedTensor};
use crate::dinov2::{Dinov2, Dinov2Config};
use crate::error::{file_err, input_err, Result};
use crate::expert::{Caching, Expert, KeyValues, TextInput};
use crate::flow::TemporalEnsembler;
use crate::preprocess::Preprocess;
use crate::t5::{T5Config, TokenBatch};
use crate::text::TextEncoder;
use crate::tokenizer::TextTokenizer;

pub mod act_file;
pub mod config;
pub mod init;
pub mod pack;

pub use config::{EncoderSource, Ensembling, ParaVlaConfig, FORMAT_VERSION};
pub use init::{init, InitOptions, Preset};
pub use pack::{pack, PackOptions};

/// Mean/std normalisation of states and actions (`normalization.{state,action}.{mean,std}`),
/// with the training data's 1st and 99th percentiles where training wrote them.
#[derive(Clone, Debug)]
pub struct Normalization {
    pub state_mean: Vec<f32>,
    pub state_std: Vec<f32>,
    pub action_mean: Vec<f32>,
    pub action_std: Vec<f32>,
    pub quantiles: Option<Quantiles>,
}

/// `normalization.{state,action}.{q01,q99}`: per dimension, the 1st and 99th percentiles of
/// the training data (the statistics of quantile normalisation, as openpi's pi0.5 uses;
/// ParaVLA normalises by mean and std and only carries them).
#[derive(Clone, Debug, PartialEq)]
pub struct Quantiles {
    pub state_q01: Vec<f32>,
    pub state_q99: Vec<f32>,
    pub action_q01: Vec<f32>,
    pub action_q99: Vec<f32>,
}

const QUANTILE_NAMES: [&str; 4] = ["state.q01", "state.q99", "action.q01", "action.q99"];

impl Normalization {
    pub fn identity(state_dim: usize, action_dim: usize) -> Normalization {
        Normalization {
            state_mean: vec![0.0; state_dim],
            state_std: vec![1.0; state_dim],
            action_mean: vec![0.0; action_dim],
            action_std: vec![1.0; action_dim],
            quantiles: None,
        }
    }

    pub fn tensors(&self) -> Vec<NamedTensor> {
        let t = |n: &str, v: &[f32]| NamedTensor {
            name: format!("normalization.{n}"),
            shape: vec![v.len()],
            data: v.to_vec(),
        };
        let mut v = vec![
            t("state.mean", &self.state_mean),
            t("state.std", &self.state_std),
            t("action.mean", &self.action_mean),
            t("action.std", &self.action_std),
        ];
        if let Some(q) = &self.quantiles {
            for (name, x) in QUANTILE_NAMES.iter().zip([
                &q.state_q01,
                &q.state_q99,
                &q.action_q01,
                &q.action_q99,
            ]) {
                v.push(t(name, x));
            }
        }
        v
    }

    fn load(ck: &Checkpoint, s: usize, a: usize) -> Result<Normalization> {
        let full = |n: &str| format!("normalization.{n}");
        let quantiles = if QUANTILE_NAMES.iter().all(|n| ck.has(&full(n))) {
            Some(Quantiles {
                state_q01: ck.f32s(&full("state.q01"), &[s])?,
                state_q99: ck.f32s(&full("state.q99"), &[s])?,
                action_q01: ck.f32s(&full("action.q01"), &[a])?,
                action_q99: ck.f32s(&full("action.q99"), &[a])?,
            })
        } else {
            None
        };
        let n = Normalization {
            state_mean: ck.f32s("normalization.state.mean", &[s])?,
            state_std: ck.f32s("normalization.state.std", &[s])?,
            action_mean: ck.f32s("normalization.action.mean", &[a])?,
            action_std: ck.f32s("normalization.action.std", &[a])?,
            quantiles,
        };
        for (name, v) in [("state.std", &n.state_std), ("action.std", &n.action_std)] {
            if let Some(x) = v.iter().find(|x| !(**x > 0.0 && x.is_finite())) {
                return Err(file_err(
                    ck.folder.display(),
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
    /// The frozen text encoder (T5 or BERT).
    pub text: TextEncoder,
    tokenizer: Option<TextTokenizer>,
    pub dinov2: Dinov2,
    pub expert: Expert,
    pub normalization: Normalization,
    preprocess: Preprocess,
    pub caching: Caching,
    /// Text K/V per instruction: per block (L, 2d).
    text_kv: HashMap<String, Vec<Tensor>>,
    /// The last batch's text K/V, reused while the batch's instructions do not change.
    batch_text: Option<(Vec<String>, KeyValues)>,
    /// Directions removed from instructions' text features ([`Policy::set_removal`]).
    removal: HashMap<String, Directions>,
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

fn unknown_preset(folder: &Path, field: &str, preset: &str, known: &str) -> crate::Error {
    file_err(
        folder.join("config.json").display(),
        format!("{field} preset {preset:?} ({known})"),
    )
}

pub(crate) fn load_text(ctx: &Context, folder: &Path, src: &EncoderSource) -> Result<TextEncoder> {
    match src {
        EncoderSource::Folder { path } => TextEncoder::load(ctx, &resolve(folder, path)),
        EncoderSource::Random { preset, seed } => {
            let c = T5Config::preset(preset)
                .ok_or_else(|| unknown_preset(folder, "text_encoder", preset, T5Config::PRESETS))?;
            Ok(crate::random::t5_encoder(ctx, c, *seed)?.into())
        }
    }
}

fn load_dinov2(ctx: &Context, folder: &Path, src: &EncoderSource) -> Result<Dinov2> {
    match src {
        EncoderSource::Folder { path } => Dinov2::load(ctx, &resolve(folder, path)),
        EncoderSource::Random { preset, seed } => {
            let c = Dinov2Config::preset(preset).ok_or_else(|| {
                unknown_preset(folder, "vision_encoder", preset, Dinov2Config::PRESETS)
            })?;
            crate::random::dinov2(ctx, c, *seed)
        }
    }
}

/// The configuration, the expert (f32 weights when `train`) and the normalisation statistics
/// of a checkpoint folder, without its encoders.
pub fn load_expert(
    ctx: &Context,
    folder: &Path,
    train: bool,
) -> Result<(ParaVlaConfig, Expert, Normalization)> {
    let cfg_path = folder.join("config.json");
    let text = std::fs::read_to_string(&cfg_path).map_err(|e| file_err(cfg_path.display(), e))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| file_err(cfg_path.display(), e))?;
    let config = ParaVlaConfig::from_json(&v, &cfg_path)?;
    let mut ck = Checkpoint::open(folder)?;
    ck.upload_f32 = train;
    let expert = Expert::load(ctx, &ck, config.heads, config.eps)?;
    let ec = &expert.config;
    let normalization = Normalization::load(&ck, ec.state_dim, ec.action_dim)?;
    Ok((config, expert, normalization))
}

impl ParaVla {
    pub fn load(ctx: &Context, folder: &Path) -> Result<ParaVla> {
        ParaVla::load_as(ctx, folder, false)
    }

    /// [`ParaVla::load`], with the expert's weights uploaded as f32 when `train` (an f32 master
    /// copy whatever the stored dtype; the encoders stay as stored and frozen).
    pub fn load_as(ctx: &Context, folder: &Path, train: bool) -> Result<ParaVla> {
        let cfg_path = folder.join("config.json");
        let (config, expert, normalization) = load_expert(ctx, folder, train)?;
        let ec = &expert.config;
        let text = load_text(ctx, folder, &config.text_encoder)?;
        let dinov2 = load_dinov2(ctx, folder, &config.vision_encoder)?;
        if text.width() != ec.txt_dim {
            return Err(file_err(
                folder.display(),
                format!(
                    "text encoder width {} but `txt.proj.weight` expects {}",
                    text.width(),
                    ec.txt_dim
                ),
            ));
        }
        if dinov2.config.hidden != ec.vis_dim {
            return Err(file_err(
                folder.display(),
                format!(
                    "vision encoder width {} but `vis.cam_embed` expects {}",
                    dinov2.config.hidden, ec.vis_dim
                ),
            ));
        }
        if ec.cameras != 2 {
            return Err(file_err(
                folder.display(),
                format!("`vis.cam_embed` has {} cameras; LIBERO gives 2", ec.cameras),
            ));
        }
        if config.execute > ec.chunk {
            return Err(file_err(
                cfg_path.display(),
                format!(
                    "`flow.execute` {} exceeds the chunk ({})",
                    config.execute, ec.chunk
                ),
            ));
        }
        let tok_path = match (&config.tokenizer, &config.text_encoder) {
            (Some(p), _) => Some(resolve(folder, p)),
            (None, EncoderSource::Folder { path }) => {
                Some(resolve(folder, path).join("tokenizer.json"))
            }
            (None, EncoderSource::Random { .. }) => None,
        };
        let tokenizer = match tok_path {
            Some(p) if p.is_file() => {
                Some(TextTokenizer::from_file(&p).map_err(|e| file_err(p.display(), e))?)
            }
            Some(p) if config.tokenizer.is_some() => {
                return Err(file_err(p.display(), "tokenizer file not found"));
            }
            _ => None,
        };
        let preprocess = Preprocess::new(ctx, config.resize, config.image_size);
        Ok(ParaVla {
            folder: folder.to_path_buf(),
            ctx: ctx.clone(),
            text,
            tokenizer,
            dinov2,
            expert,
            normalization,
            preprocess,
            caching: Caching::default(),
            text_kv: HashMap::new(),
            batch_text: None,
            removal: HashMap::new(),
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
        let mut rec = self.ctx.recorder("paravla text");
        let mut submits = 1;
        let mut out = Vec::new();
        let w = self.text.width();
        for text in &new {
            let ids = self.instruction_ids(text)?;
            let (t, _) = self
                .text
                .forward(&mut rec, &TokenBatch::pad(&[ids]), false)?;
            let l = t.shape()[1];
            let mut t = t.reshape(&[l, w])?;
            if let Some(dirs) = self.removal.get(*text) {
                // the projection runs on the host: what is recorded so far is submitted first
                let r = rec.read(&t);
                std::mem::replace(&mut rec, self.ctx.recorder("paravla text")).submit();
                submits += 1;
                let mut h = r.wait()?;
                policy::remove_directions_rows(&mut h, w, dirs);
                t = self.ctx.upload_f32(&[l, w], &h)?;
            }
            out.push((text.to_string(), self.expert.text_kv(&mut rec, &t)?));
        }
        rec.submit();
        self.text_kv.extend(out);
        Ok(submits)
    }

    /// Each instruction's text-encoder output (its tokens' last hidden states), mean-pooled
    /// over its tokens: the `text` feature point, without any removal.
    pub fn pooled_text_features(&self, instructions: &[String]) -> Result<Vec<Vec<f64>>> {
        let w = self.text.width();
        let texts: Vec<&str> = instructions.iter().map(|s| s.as_str()).collect();
        Ok(self
            .text_features_batch(&texts)?
            .into_iter()
            .map(|h| {
                let l = h.len() / w;
                (0..w)
                    .map(|j| (0..l).map(|i| h[i * w + j] as f64).sum::<f64>() / l as f64)
                    .collect()
            })
            .collect())
    }

    /// Records the frozen vision features of `b` environments' frames, laid out per
    /// environment agentview then wrist, each `frame_size`² RGB (resized to the policy's
    /// `image_size` by the preprocessing): DINOv2's last hidden state (b, 2·T, hidden), the
    /// cameras in order (what the expert's `vis` input is).
    pub fn record_vision(
        &self,
        rec: &mut engine::Recorder,
        frames: &[u8],
        b: usize,
        frame_size: usize,
    ) -> Result<Tensor> {
        let pixels = self.record_pixels(rec, frames, b, frame_size)?;
        let (vis, _) = self.dinov2.forward(rec, &pixels, false)?;
        let t = vis.shape()[1];
        Ok(vis.reshape(&[b, 2 * t, self.dinov2.config.hidden])?)
    }

    /// The preprocessed pixels (2B, 3, S, S) of B observations' two frames (uint8 RGB, each
    /// observation's agent view then wrist view).
    pub fn record_pixels(
        &self,
        rec: &mut engine::Recorder,
        frames: &[u8],
        b: usize,
        frame_size: usize,
    ) -> Result<Tensor> {
        let size = frame_size;
        if frames.len() != 2 * b * size * size * 3 {
            return Err(input_err(
                "frames",
                format!(
                    "{} bytes are not {b} × 2 cameras × {size}² RGB",
                    frames.len()
                ),
            ));
        }
        let frames_t = self.ctx.upload_rgb8(2 * b, size, size, frames)?;
        Ok(self.preprocess.record(rec, &frames_t, 2 * b, size, size)?)
    }

    /// The input of DINOv2 block `block` for B observations' two frames, (B, 2·T, D): the
    /// cached visual features of a training whose blocks from `block` on train.
    pub fn record_vision_until(
        &self,
        rec: &mut engine::Recorder,
        frames: &[u8],
        b: usize,
        frame_size: usize,
        block: usize,
    ) -> Result<Tensor> {
        let pixels = self.record_pixels(rec, frames, b, frame_size)?;
        let x = self.dinov2.forward_until(rec, &pixels, block)?;
        let t = x.shape()[1];
        Ok(x.reshape(&[b, 2 * t, self.dinov2.config.hidden])?)
    }

    pub fn context(&self) -> &Context {
        &self.ctx
    }

    /// The frozen text features of an instruction (L, d_model), read back to the host.
    pub fn text_features(&self, instruction: &str) -> Result<Vec<f32>> {
        Ok(self.text_features_batch(&[instruction])?.remove(0))
    }

    /// [`Self::text_features`] of each instruction (each encoded alone, unpadded, as `act`
    /// encodes it), one submit per 32 instructions: a recording of hundreds of encoder passes
    /// exhausts software drivers.
    pub fn text_features_batch(&self, instructions: &[&str]) -> Result<Vec<Vec<f32>>> {
        let mut out = Vec::with_capacity(instructions.len());
        for batch in instructions.chunks(32) {
            let mut rec = self.ctx.recorder("paravla text features");
            let mut reads = Vec::with_capacity(batch.len());
            for text in batch {
                let ids = self.instruction_ids(text)?;
                let (t, _) = self
                    .text
                    .forward(&mut rec, &TokenBatch::pad(&[ids]), false)?;
                reads.push(rec.read(&t));
            }
            rec.submit();
            for r in reads {
                out.push(r.wait()?);
            }
        }
        Ok(out)
    }

    /// The token ids the text encoder reads for `instruction`.
    pub fn instruction_ids(&self, instruction: &str) -> Result<Vec<u32>> {
        let tok = self.tokenizer.as_ref().ok_or_else(|| {
            file_err(
                self.folder.display(),
                "no tokenizer: set `tokenizer` in config.json (or give the text encoder folder a tokenizer.json)",
            )
        })?;
        Ok(tok
            .encode_instruction(instruction)
            .map_err(|e| input_err("instruction", e))?
            .ids)
    }

    /// The text encoder's folder, where the config names one (relative paths resolved).
    pub fn text_encoder_folder(&self) -> Option<PathBuf> {
        match &self.config.text_encoder {
            EncoderSource::Folder { path } => Some(resolve(&self.folder, path)),
            EncoderSource::Random { .. } => None,
        }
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
        Ok(self.call(obs, None, false, None)?.0)
    }

    /// The seed's probe trace: one velocity evaluation v(x = ε, t) per observation, ε the
    /// call's flow noise, in the expert's normalised units (B, C, A).
    pub fn velocity_trace(&mut self, obs: &[Observation], t: f64) -> Result<Vec<Vec<Vec<f64>>>> {
        Ok(self.call(obs, Some(t), false, None)?.0)
    }

    /// [`ParaVla::velocity_trace`] with the expert's capture points of that evaluation: per
    /// point its name and, per observation, its (C, d) hidden state flattened.
    #[allow(clippy::type_complexity)]
    pub fn velocity_probe(
        &mut self,
        obs: &[Observation],
        t: f64,
    ) -> Result<(Vec<Vec<Vec<f64>>>, Vec<(String, Vec<Vec<f64>>)>)> {
        self.call(obs, Some(t), true, None)
    }

    /// Activation patching at the text route (docs/probes.md): the raw chunks (B, C, A) of
    /// `obs`, with every block in `blocks` reading the text K/V of `sources[i]` (the same
    /// observation's other instruction) instead of its own; the other blocks and everything
    /// else as in [`ParaVla::chunks`]. Patching with the observation's own instruction gives
    /// exactly [`ParaVla::chunks`].
    pub fn chunks_patched(
        &mut self,
        obs: &[Observation],
        sources: &[String],
        blocks: &[usize],
    ) -> Result<Vec<Vec<Vec<f64>>>> {
        if sources.len() != obs.len() {
            return Err(input_err(
                "patch",
                format!(
                    "{} source instructions for {} observations",
                    sources.len(),
                    obs.len()
                ),
            ));
        }
        let n = self.expert.config.blocks;
        if let Some(l) = blocks.iter().find(|l| **l >= n) {
            return Err(input_err(
                "patch",
                format!("block {l}: the expert has blocks 0..{n}"),
            ));
        }
        Ok(self.call(obs, None, false, Some((sources, blocks)))?.0)
    }

    /// The points [`ParaVla::chunks_patched`] patches: the whole text route (`text_kv`: every
    /// block's text K/V) and each block's alone (`block<l>.text_kv`).
    pub fn text_patch_points(&self) -> Vec<(String, Vec<usize>)> {
        let n = self.expert.config.blocks;
        let mut out = vec![("text_kv".to_string(), (0..n).collect())];
        out.extend((0..n).map(|l| (format!("block{l}.text_kv"), vec![l])));
        out
    }

    #[allow(clippy::type_complexity)]
    fn call(
        &mut self,
        obs: &[Observation],
        velocity_at: Option<f64>,
        capture: bool,
        patch: Option<(&[String], &[usize])>,
    ) -> Result<(Vec<Vec<Vec<f64>>>, Vec<(String, Vec<Vec<f64>>)>)> {
        let ec = self.expert.config.clone();
        let b = obs.len();
        if b == 0 {
            return Ok((vec![], vec![]));
        }
        if let Some((o, k)) = obs
            .iter()
            .find_map(|o| o.state.iter().position(|v| !v.is_finite()).map(|k| (o, k)))
        {
            return Err(input_err(
                "observation",
                format!(
                    "environment {}: state[{k}] is {} (a non-finite state is refused)",
                    o.env, o.state[k]
                ),
            ));
        }
        let instructions: Vec<&str> = obs.iter().map(|o| o.instruction.as_str()).collect();
        let mut submits = self.ensure_text(&instructions)?;
        if let Some((sources, _)) = patch {
            let s: Vec<&str> = sources.iter().map(String::as_str).collect();
            submits += self.ensure_text(&s)?;
        }
        // frames of any (square) size: the preprocessing resizes them to `image_size` with the
        // checkpoint's filter; one batch shares one size
        let size = obs[0]
            .frames
            .as_ref()
            .map_or(self.config.image_size, |f| f.size);
        let mut frames = Vec::with_capacity(2 * b * size * size * 3);
        for o in obs {
            let f = o.frames.as_ref().ok_or_else(|| {
                input_err(
                    "observation",
                    format!("environment {} has no camera frames", o.env),
                )
            })?;
            if f.size != size {
                return Err(input_err(
                    "observation",
                    format!(
                        "frames of environment {} are {}², others in the batch {size}² (one batch shares one frame size)",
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
        let patched = match patch {
            None => None,
            Some((sources, blocks)) => {
                let kvs: Vec<Vec<&Tensor>> = (0..b)
                    .map(|i| {
                        (0..ec.blocks)
                            .map(|l| {
                                let from = if blocks.contains(&l) {
                                    sources[i].as_str()
                                } else {
                                    instructions[i]
                                };
                                &self.text_kv[from][l]
                            })
                            .collect()
                    })
                    .collect();
                Some(self.expert.batch_text_blocks(&mut rec, &kvs)?)
            }
        };
        if patched.is_none()
            && self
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
        let vis = self.record_vision(&mut rec, &frames, b, size)?;
        let state_t = self.ctx.upload_f32(&[b, ec.state_dim], &state)?;
        let noise_t = self.ctx.upload_f32(&[b, ec.chunk, ec.action_dim], &noise)?;
        let text = match &patched {
            Some(kv) => kv,
            None => &self.batch_text.as_ref().unwrap().1,
        };
        let mut captured: Vec<(String, Tensor)> = Vec::new();
        let x = match velocity_at {
            None => self.expert.sample(
                &mut rec,
                &noise_t,
                &vis,
                TextInput::Cached(text),
                &state_t,
                self.config.flow_steps,
                self.caching,
            )?,
            Some(t) => self.expert.velocity_captured(
                &mut rec,
                &noise_t,
                &vis,
                TextInput::Cached(text),
                &state_t,
                t,
                capture.then_some(&mut captured),
            )?,
        };
        self.last_dispatches = rec.dispatches();
        let r = rec.read(&x);
        let reads: Vec<(String, _)> = captured
            .iter()
            .map(|(n, t)| (n.clone(), rec.read(t)))
            .collect();
        rec.submit();
        submits += 1;
        self.last_submits = submits;
        let x = r.wait()?;
        let mut points = Vec::with_capacity(reads.len());
        for (name, r) in reads {
            let v = r.wait()?;
            let per_env = v.len() / b;
            points.push((
                name,
                v.chunks_exact(per_env)
                    .map(|c| c.iter().map(|&x| x as f64).collect())
                    .collect(),
            ));
        }
        let out = x
            .chunks_exact(per)
            .map(|c| {
                c.chunks_exact(ec.action_dim)
                    .map(|a| match velocity_at {
                        None => self.normalization.action(a),
                        Some(_) => a.iter().map(|&v| v as f64).collect(),
                    })
                    .collect()
            })
            .collect();
        Ok((out, points))
    }
}

impl Policy for ParaVla {
    fn id(&self) -> String {
        self.folder.display().to_string()
    }

    /// The weights (expert and normalisation, text and vision encoders, by digest) and the
    /// options that change the actions.
    fn identity(&self) -> String {
        let c = &self.config;
        let e = &c.ensembling;
        format!(
            "paravla checkpoint {:016x} (text {} {:016x}, vision {:016x}); image {} {}, flow steps {}, execute {}, ensembling m {} oldest_first {} gripper {}",
            self.expert.fingerprint,
            self.text.kind(),
            self.text.fingerprint(),
            self.dinov2.fingerprint,
            c.image_size,
            c.resize.name(),
            c.flow_steps,
            c.execute,
            e.m,
            e.oldest_first,
            e.ensemble_gripper,
        ) + &self.removal_identity()
    }

    fn frame_size(&self) -> Option<usize> {
        Some(self.config.image_size)
    }

    fn chunk_len(&self) -> Option<usize> {
        Some(self.expert.config.chunk)
    }

    fn execute_len(&self) -> Option<usize> {
        Some(self.config.execute)
    }

    fn reset(&mut self, env: usize, _episode_key: &str) {
        self.ensembler(env).reset();
    }

    fn act_patched(
        &mut self,
        obs: &[Observation],
        sources: &[String],
        point: &str,
    ) -> std::result::Result<Vec<Vec<Action>>, PolicyError> {
        let chunks = self.raw_chunks_patched(obs, sources, point)?;
        Ok(self.ensemble(obs, chunks))
    }

    fn act(&mut self, obs: &[Observation]) -> std::result::Result<Vec<Vec<Action>>, PolicyError> {
        let chunks = self.raw_chunks(obs)?;
        Ok(self.ensemble(obs, chunks))
    }

    fn probe(&mut self, obs: &[Observation]) -> Option<std::result::Result<Probe, PolicyError>> {
        let ec = &self.expert.config;
        let (chunk, a, d) = (ec.chunk, ec.action_dim, ec.width);
        Some(
            self.velocity_probe(obs, 0.5)
                .map_err(|e| PolicyError(e.to_string()))
                .map(|(trace, points)| Probe {
                    trace: trace.into_iter().map(|c| c.concat()).collect(),
                    trace_dims: (chunk, a),
                    points: points
                        .into_iter()
                        .map(|(name, values)| ProbePoint {
                            name,
                            dims: (chunk, d),
                            values,
                        })
                        .collect(),
                }),
        )
    }

    fn feature_points(&self) -> Vec<String> {
        vec!["text".to_string()]
    }

    fn instruction_features(
        &mut self,
        point: &str,
        instructions: &[String],
    ) -> std::result::Result<Vec<Vec<f64>>, PolicyError> {
        self.check_feature_point(point)?;
        self.pooled_text_features(instructions)
            .map_err(|e| PolicyError(e.to_string()))
    }

    fn set_removal(
        &mut self,
        point: &str,
        removal: HashMap<String, Directions>,
    ) -> std::result::Result<(), PolicyError> {
        self.check_feature_point(point)?;
        let w = self.text.width();
        for (text, dirs) in &removal {
            if let Some((j, u)) = dirs
                .iter()
                .enumerate()
                .find(|(_, u)| u.len() != w || u.iter().any(|x| !x.is_finite()))
            {
                return Err(PolicyError(format!(
                    "removal for `{text}`: direction {j} has {} values (finite: {}), the text features {w}",
                    u.len(),
                    u.iter().all(|x| x.is_finite())
                )));
            }
        }
        // the cached text K/V were made with the previous removal
        self.text_kv.clear();
        self.batch_text = None;
        self.removal = removal;
        Ok(())
    }

    fn patch_points(&self) -> Vec<String> {
        self.text_patch_points()
            .into_iter()
            .map(|(n, _)| n)
            .collect()
    }

    fn raw_chunks_patched(
        &mut self,
        obs: &[Observation],
        sources: &[String],
        point: &str,
    ) -> std::result::Result<Vec<Vec<Action>>, PolicyError> {
        let Some((_, blocks)) = self
            .text_patch_points()
            .into_iter()
            .find(|(n, _)| n == point)
        else {
            return Err(PolicyError(format!(
                "{}: no patch point `{point}` (it has {})",
                self.folder.display(),
                self.patch_points().join(", ")
            )));
        };
        self.check_libero()?;
        let chunks = self
            .chunks_patched(obs, sources, &blocks)
            .map_err(|e| PolicyError(e.to_string()))?;
        Ok(libero_actions(chunks))
    }

    fn raw_chunks(
        &mut self,
        obs: &[Observation],
    ) -> std::result::Result<Vec<Vec<Action>>, PolicyError> {
        self.check_libero()?;
        let chunks = self.chunks(obs).map_err(|e| PolicyError(e.to_string()))?;
        Ok(libero_actions(chunks))
    }
}

impl ParaVla {
    /// Each environment's executed actions: its chunk through its temporal ensembler.
    fn ensemble(&mut self, obs: &[Observation], chunks: Vec<Vec<Action>>) -> Vec<Vec<Action>> {
        let execute = self.config.execute;
        obs.iter()
            .zip(chunks)
            .map(|(o, chunk)| self.ensembler(o.env).push(chunk, execute))
            .collect()
    }

    /// `; text removal <digest> (<n> instructions)` while a removal is set, else empty.
    fn removal_identity(&self) -> String {
        if self.removal.is_empty() {
            return String::new();
        }
        let mut keys: Vec<&String> = self.removal.keys().collect();
        keys.sort();
        let mut h = 0xcbf2_9ce4_8422_2325u64;
        for k in &keys {
            h = crate::checkpoint::digest(h, k.as_bytes());
            for u in self.removal[*k].iter() {
                for x in u {
                    h = crate::checkpoint::digest(h, &x.to_le_bytes());
                }
            }
        }
        format!("; text removal {h:016x} ({} instructions)", keys.len())
    }

    fn check_feature_point(&self, point: &str) -> std::result::Result<(), PolicyError> {
        if point != "text" {
            return Err(PolicyError(format!(
                "{}: no feature point `{point}` (it has text)",
                self.folder.display()
            )));
        }
        Ok(())
    }

    fn check_libero(&self) -> std::result::Result<(), PolicyError> {
        if self.expert.config.action_dim != 7 || self.expert.config.state_dim != 8 {
            return Err(PolicyError(format!(
                "{}: LIBERO needs 7-d actions and 8-d states, the expert has {} and {}",
                self.folder.display(),
                self.expert.config.action_dim,
                self.expert.config.state_dim
            )));
        }
        Ok(())
    }
}

/// Chunks in action units as LIBERO's 7-d actions (the dimensions checked by `check_libero`).
fn libero_actions(chunks: Vec<Vec<Vec<f64>>>) -> Vec<Vec<Action>> {
    chunks
        .iter()
        .map(|chunk| {
            chunk
                .iter()
                .map(|a| std::array::from_fn(|i| a[i]))
                .collect()
        })
        .collect()
}
