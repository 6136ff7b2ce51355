//! A SmolVLA checkpoint as a [`Policy`]: lerobot 0.4.4's whole inference pipeline around
//! [`SmolVla`], read from the files lerobot saves beside the weights:
//!
//! - `policy_preprocessor.json`: the tokenizer step (its `tokenizer_name`, `max_length`) and the
//!   normaliser (`eps`, `norm_map`, its `state_file` with `observation.state.{mean,std}`):
//!   state ← (state − mean) / (std + eps);
//! - `policy_postprocessor.json`: the unnormaliser (`action.{mean,std}`): a ← a·std + mean.
//!
//! Observations map as lerobot's LIBERO environment feeds SmolVLA: the cameras in the config's
//! order take the agent view then the wrist view (already rotated 180°, [`policy::Frames`]),
//! uint8 / 255; the state is LIBERO's 8-d `[eef_pos, axis_angle, gripper_qpos]`. Each call
//! samples a chunk from the flow noise of (episode seed, step) and returns its first
//! `n_action_steps` actions (lerobot's action queue).

use std::path::{Path, PathBuf};

use engine::Context;
use policy::{Action, Observation, Policy, PolicyError};
use safetensors::SafeTensors;

use super::config::GsrVariant;
use super::tokens::SmolVlaTokenizer;
use super::{SmolVla, SmolVlaBatch, TextFeatures};
use crate::error::{file_err, input_err, Result};
use crate::paravla::EncoderSource;
use crate::t5::TokenBatch;
use crate::text::TextEncoder;
use crate::tokenizer::TextTokenizer;

/// GSR's frozen text encoder with its tokenizer, and each instruction's token features
/// (computed once per instruction, then reused: the grounding's input is per task).
pub struct GroundingText {
    ctx: Context,
    pub encoder: TextEncoder,
    pub tokenizer: TextTokenizer,
    cache: std::collections::HashMap<String, Vec<f32>>,
}

impl GroundingText {
    /// The token features (L, width) of each instruction, encoding the new ones in one submit.
    pub fn features(&mut self, instructions: &[&str]) -> Result<Vec<Vec<f32>>> {
        let mut new: Vec<&str> = instructions
            .iter()
            .copied()
            .filter(|i| !self.cache.contains_key(*i))
            .collect();
        new.sort();
        new.dedup();
        if !new.is_empty() {
            let mut rec = self.ctx.recorder("smolvla text");
            let mut reads = Vec::new();
            for text in &new {
                let ids = self
                    .tokenizer
                    .encode_instruction(text)
                    .map_err(|e| input_err("instruction", e))?
                    .ids;
                let (t, _) = self
                    .encoder
                    .forward(&mut rec, &TokenBatch::pad(&[ids]), false)?;
                reads.push(rec.read(&t));
            }
            rec.submit();
            for (text, r) in new.iter().zip(reads) {
                self.cache.insert(text.to_string(), r.wait()?);
            }
        }
        Ok(instructions
            .iter()
            .map(|i| self.cache[*i].clone())
            .collect())
    }
}

/// Mean/std statistics of one feature (`MEAN_STD`), or none (`IDENTITY`).
#[derive(Clone, Debug, PartialEq)]
pub struct MeanStd {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    pub eps: f32,
}

impl MeanStd {
    pub fn normalize(&self, x: &[f32]) -> Vec<f32> {
        x.iter()
            .zip(self.mean.iter().zip(&self.std))
            .map(|(&v, (&m, &s))| (v - m) / (s + self.eps))
            .collect()
    }

    pub fn unnormalize(&self, x: &[f32]) -> Vec<f32> {
        x.iter()
            .zip(self.mean.iter().zip(&self.std))
            .map(|(&v, (&m, &s))| v * s + m)
            .collect()
    }
}

/// The processors' statistics and the tokenizer's location.
pub struct Processors {
    pub state: Option<MeanStd>,
    pub action: Option<MeanStd>,
    pub tokenizer_name: Option<String>,
    pub max_length: usize,
}

fn read_json(path: &Path) -> Result<serde_json::Value> {
    let raw = std::fs::read_to_string(path).map_err(|e| file_err(path.display(), e))?;
    serde_json::from_str(&raw).map_err(|e| file_err(path.display(), e))
}

/// The statistics of `feature` (of kind `kind`: STATE, ACTION) from a normaliser step.
fn stats(
    folder: &Path,
    json: &Path,
    step: &serde_json::Value,
    feature: &str,
    kind: &str,
    dim: usize,
) -> Result<Option<MeanStd>> {
    let cfg = &step["config"];
    let mode = cfg["norm_map"][kind].as_str().unwrap_or("IDENTITY");
    match mode {
        "IDENTITY" => return Ok(None),
        "MEAN_STD" => {}
        other => {
            return Err(file_err(
                json.display(),
                format!("`norm_map.{kind}` {other:?} is not supported yet (MEAN_STD, IDENTITY)"),
            ))
        }
    }
    let eps = cfg["eps"].as_f64().unwrap_or(1e-8) as f32;
    let file = step["state_file"].as_str().ok_or_else(|| {
        file_err(
            json.display(),
            format!("the {} step has no `state_file`", step["registry_name"]),
        )
    })?;
    let path = folder.join(file);
    let bytes = std::fs::read(&path).map_err(|e| file_err(path.display(), e))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| file_err(path.display(), e))?;
    let get = |name: &str| -> Result<Vec<f32>> {
        let t = st
            .tensor(name)
            .map_err(|_| file_err(path.display(), format!("tensor `{name}` is missing")))?;
        if t.dtype() != safetensors::Dtype::F32 || t.shape() != [dim] {
            return Err(file_err(
                path.display(),
                format!(
                    "tensor `{name}` is {:?} {:?}, expected F32 [{dim}]",
                    t.dtype(),
                    t.shape()
                ),
            ));
        }
        Ok(t.data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect())
    };
    Ok(Some(MeanStd {
        mean: get(&format!("{feature}.mean"))?,
        std: get(&format!("{feature}.std"))?,
        eps,
    }))
}

impl Processors {
    /// Reads lerobot's processor files in `folder` (both must exist).
    pub fn load(folder: &Path, state_dim: usize, action_dim: usize) -> Result<Processors> {
        let pre_path = folder.join("policy_preprocessor.json");
        let post_path = folder.join("policy_postprocessor.json");
        let pre = read_json(&pre_path)?;
        let post = read_json(&post_path)?;
        let steps = |v: &serde_json::Value, p: &Path| -> Result<Vec<serde_json::Value>> {
            v["steps"]
                .as_array()
                .cloned()
                .ok_or_else(|| file_err(p.display(), "no `steps` list"))
        };
        let find = |steps: &[serde_json::Value], name: &str| {
            steps.iter().find(|s| s["registry_name"] == name).cloned()
        };
        let pre_steps = steps(&pre, &pre_path)?;
        let post_steps = steps(&post, &post_path)?;
        let tok = find(&pre_steps, "tokenizer_processor");
        let state = match find(&pre_steps, "normalizer_processor") {
            Some(s) => stats(
                folder,
                &pre_path,
                &s,
                "observation.state",
                "STATE",
                state_dim,
            )?,
            None => None,
        };
        let action = match find(&post_steps, "unnormalizer_processor") {
            Some(s) => stats(folder, &post_path, &s, "action", "ACTION", action_dim)?,
            None => None,
        };
        Ok(Processors {
            state,
            action,
            tokenizer_name: tok
                .as_ref()
                .and_then(|t| t["config"]["tokenizer_name"].as_str().map(String::from)),
            max_length: tok
                .as_ref()
                .and_then(|t| t["config"]["max_length"].as_u64())
                .map_or(48, |v| v as usize),
        })
    }
}

enum RouteOut {
    Chunks(Vec<f32>),
    /// The velocity (B, chunk, max_action_dim) and each capture point's (B, chunk, width).
    Probe(Vec<f32>, Vec<Vec<f32>>),
}

/// uint8 frames (B, H, W, 3) as a simulator gives them → (B, 3, H, W) f32 in [0, 1], as
/// lerobot's environments hand them to its policies (`/ 255`).
pub fn unit_chw(hwc: &[u8], b: usize, h: usize, w: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(b * 3 * h * w);
    for n in 0..b {
        let img = &hwc[n * h * w * 3..(n + 1) * h * w * 3];
        for ch in 0..3 {
            out.extend((0..h * w).map(|p| img[p * 3 + ch] as f32 / 255.0));
        }
    }
    out
}

/// Camera frames as lerobot's policies take them: per camera (config order) (B, 3, H, W) f32
/// in [0, 1].
pub struct FloatFrames<'a> {
    pub images: Vec<&'a [f32]>,
    pub size: (usize, usize),
}

/// A batch's host inputs after lerobot's processor ([`SmolVlaPolicy::prepare`]).
pub struct Prepared {
    pub batch: usize,
    /// (B, state_dim), normalised.
    pub state: Vec<f32>,
    pub tokens: Vec<u32>,
    pub token_mask: Vec<u32>,
    pub tokens_len: usize,
    /// The text features (B, L, width), their mask and L.
    pub text: Option<(Vec<f32>, Vec<u32>, usize)>,
    pub ground: bool,
    /// The language slots from the policy's per-task cache (B, tokens_len, D).
    pub lang_slots: Option<Vec<f32>>,
}

impl Prepared {
    /// The model's batch over `frames` with the flow noise `noise`.
    pub fn batch<'a>(&'a self, frames: &FloatFrames<'a>, noise: &'a [f32]) -> SmolVlaBatch<'a> {
        SmolVlaBatch {
            batch: self.batch,
            images: frames.images.clone(),
            image_size: frames.size,
            state: &self.state,
            tokens: &self.tokens,
            token_mask: &self.token_mask,
            tokens_len: self.tokens_len,
            noise,
            text: self.text.as_ref().map(|(f, m, l)| TextFeatures {
                features: f,
                mask: m,
                len: *l,
            }),
            grounding_off: !self.ground,
            lang_slots: self.lang_slots.as_deref(),
        }
    }
}

pub struct SmolVlaPolicy {
    pub model: SmolVla,
    pub tokenizer: SmolVlaTokenizer,
    /// GSR and Native+T5: the text encoder the grounding reads.
    pub text: Option<GroundingText>,
    pub processors: Processors,
    folder: PathBuf,
    /// The prefix's language slots per (native-route text, text-route instruction): embedded,
    /// ×√D and grounded once per task (spec §5.2's per-task cache), (L_task, D) each.
    slots: std::collections::HashMap<(String, String), Vec<f32>>,
    /// Whether [`Self::prepare`] gives cached language slots (off while the grounding trains).
    pub cache_language: bool,
    /// Submits and dispatches of the last call.
    pub last_submits: usize,
    pub last_dispatches: u32,
}

impl SmolVlaPolicy {
    pub fn load(ctx: &Context, folder: &Path) -> Result<SmolVlaPolicy> {
        Self::load_as(ctx, folder, false)
    }

    /// [`SmolVlaPolicy::load`] with every weight f32 when `f32` (for training).
    pub fn load_as(ctx: &Context, folder: &Path, f32: bool) -> Result<SmolVlaPolicy> {
        let model = SmolVla::load_as(ctx, folder, f32)?;
        let c = &model.config;
        let processors = Processors::load(folder, c.state_dim, c.action_dim)?;
        // the tokenizer the processor names (a folder relative to the policy), else the
        // policy folder's own, else the backbone folder's
        let mut dirs: Vec<PathBuf> = Vec::new();
        if let Some(name) = &processors.tokenizer_name {
            dirs.push(folder.join(name));
        }
        dirs.push(folder.to_path_buf());
        if let Some(v) = &c.vlm_folder {
            dirs.push(v.clone());
        }
        let refs: Vec<&Path> = dirs.iter().map(PathBuf::as_path).collect();
        let tokenizer = SmolVlaTokenizer::find(&refs, processors.max_length)?;
        let text = match &c.gsr {
            None => None,
            Some(g) => {
                let encoder = crate::paravla::load_text(ctx, folder, &g.text_encoder)?;
                let tok_path = match (&g.tokenizer, &g.text_encoder) {
                    (Some(p), _) => folder.join(p),
                    (None, EncoderSource::Folder { path }) => {
                        folder.join(path).join("tokenizer.json")
                    }
                    (None, EncoderSource::Random { .. }) => {
                        return Err(file_err(
                            folder.join("config.json").display(),
                            "`gsr.tokenizer` is needed with a random text encoder",
                        ))
                    }
                };
                let tokenizer = TextTokenizer::from_file(&tok_path)
                    .map_err(|e| file_err(tok_path.display(), e))?;
                Some(GroundingText {
                    ctx: ctx.clone(),
                    encoder,
                    tokenizer,
                    cache: Default::default(),
                })
            }
        };
        Ok(SmolVlaPolicy {
            model,
            tokenizer,
            text,
            processors,
            folder: folder.to_path_buf(),
            slots: Default::default(),
            cache_language: true,
            last_submits: 0,
            last_dispatches: 0,
        })
    }

    /// The folder the policy was loaded from.
    pub fn folder(&self) -> &Path {
        &self.folder
    }

    /// The (square) frame side the cameras' features declare.
    pub fn frame_side(&self) -> Option<usize> {
        let c = &self.model.config;
        (c.frame_size.0 == c.frame_size.1).then_some(c.frame_size.0)
    }

    /// Whole chunks (B, chunk, action_dim) unnormalised, from the given initial noise
    /// (B, chunk, max_action_dim).
    pub fn chunks_with_noise(&mut self, obs: &[Observation], noise: &[f32]) -> Result<Vec<f32>> {
        let own: Vec<String> = obs.iter().map(|o| o.instruction.clone()).collect();
        match self.obs_routes(obs, None, Some(&own), noise, None)? {
            RouteOut::Chunks(c) => Ok(c),
            RouteOut::Probe(..) => unreachable!("no probe time was given"),
        }
    }

    /// The chunks (`probe` None) or the probes' reading at time `probe` of observations, the
    /// native route reading `native` (None: what the variant gives it: the instruction, or the
    /// neutral prompt under GSR) and the text route `text` (None: the grounding off), whatever
    /// the observations' own instructions (route conflict).
    fn obs_routes(
        &mut self,
        obs: &[Observation],
        native: Option<&[&str]>,
        text: Option<&[String]>,
        noise: &[f32],
        probe: Option<f32>,
    ) -> Result<RouteOut> {
        let c = &self.model.config;
        let b = obs.len();
        if c.cameras.len() > 2 {
            return Err(input_err(
                "observation",
                format!("{} cameras; LIBERO gives two", c.cameras.len()),
            ));
        }
        let side = self.frame_side().ok_or_else(|| {
            input_err(
                "observation",
                format!("the policy's frames are {:?}, not square", c.frame_size),
            )
        })?;
        let mut images = vec![Vec::with_capacity(b * 3 * side * side); c.cameras.len()];
        let mut state = Vec::with_capacity(b * 8);
        for o in obs {
            let f = o
                .frames
                .as_ref()
                .ok_or_else(|| input_err(format!("observation of env {}", o.env), "no frames"))?;
            if f.size != side {
                return Err(input_err(
                    format!("observation of env {}", o.env),
                    format!("frames of {}px, the policy takes {side}px", f.size),
                ));
            }
            for (cam, img) in images.iter_mut().enumerate() {
                let hwc = if cam == 0 { &f.agentview } else { &f.wrist };
                img.extend(unit_chw(hwc, 1, side, side));
            }
            state.extend(o.state.iter().map(|&v| v as f32));
        }
        let own: Vec<&str> = obs.iter().map(|o| o.instruction.as_str()).collect();
        let instructions: Vec<&str> = match text {
            Some(t) if t.len() == obs.len() => t.iter().map(String::as_str).collect(),
            Some(t) => {
                return Err(input_err(
                    "text route",
                    format!("{} instructions for {} observations", t.len(), obs.len()),
                ))
            }
            None => own,
        };
        let frames = FloatFrames {
            images: images.iter().map(Vec::as_slice).collect(),
            size: (side, side),
        };
        self.run_routes(
            &frames,
            &state,
            8,
            &instructions,
            native,
            text.is_some(),
            noise,
            probe,
        )
    }

    /// The chunks (B, chunk, action_dim), unnormalised, of frames as lerobot's policies take
    /// them (per camera (B, 3, H, W) float in [0, 1]), the raw state (B, `state_width`; its
    /// first state_dim values are the policy's) and the instructions, from `noise`.
    pub fn chunks_from_frames(
        &mut self,
        frames: &FloatFrames,
        raw_state: &[f32],
        state_width: usize,
        instructions: &[&str],
        native: Option<&[&str]>,
        noise: &[f32],
    ) -> Result<Vec<f32>> {
        match self.run_routes(
            frames,
            raw_state,
            state_width,
            instructions,
            native,
            true,
            noise,
            None,
        )? {
            RouteOut::Chunks(c) => Ok(c),
            RouteOut::Probe(..) => unreachable!("no probe time was given"),
        }
    }

    /// The host inputs of B observations after lerobot's processor: the state normalised
    /// (from the raw state, B × `state_width`, the first state_dim values the policy's), the
    /// native route's tokens (`native`, None: the variant's: the instruction, or the neutral
    /// prompt under GSR) and, for GSR and Native+T5 with `ground`, the text encoder's features
    /// of `instructions`.
    pub fn prepare(
        &mut self,
        raw_state: &[f32],
        state_width: usize,
        instructions: &[&str],
        native: Option<&[&str]>,
        ground: bool,
    ) -> Result<Prepared> {
        let c = &self.model.config;
        let b = instructions.len();
        if state_width < c.state_dim || raw_state.len() != b * state_width {
            return Err(input_err(
                "observation.state",
                format!(
                    "{} values for {b} observations of {state_width}; the policy reads {} each",
                    raw_state.len(),
                    c.state_dim
                ),
            ));
        }
        let mut state = Vec::with_capacity(b * c.state_dim);
        for row in raw_state.chunks(state_width) {
            let s = &row[..c.state_dim];
            state.extend(match &self.processors.state {
                Some(n) => n.normalize(s),
                None => s.to_vec(),
            });
        }
        let instructions = instructions.to_vec();
        let prompt = c.gsr.as_ref().map(|g| (g.variant, g.prompt.clone()));
        let tasks: Vec<&str> = match (native, &prompt) {
            (Some(n), _) if n.len() == b => n.to_vec(),
            (Some(n), _) => {
                return Err(input_err(
                    "native route",
                    format!("{} instructions for {b} observations", n.len()),
                ))
            }
            (None, Some((GsrVariant::Gsr, p))) => vec![p.as_str(); b],
            (None, _) => instructions.clone(),
        };
        let tokens = self.tokenizer.encode(&tasks)?;
        let text = match &mut self.text {
            None => None,
            Some(_) if !ground => None,
            Some(t) => {
                let feats = t.features(&instructions)?;
                let w = t.encoder.width();
                let len = feats.iter().map(|f| f.len() / w).max().unwrap_or(0);
                let mut flat = vec![0f32; b * len * w];
                let mut mask = vec![0u32; b * len];
                for (i, f) in feats.iter().enumerate() {
                    flat[i * len * w..][..f.len()].copy_from_slice(f);
                    mask[i * len..][..f.len() / w].fill(1);
                }
                Some((flat, mask, len))
            }
        };
        let lang_slots = if self.cache_language {
            let texts: Vec<&str> = match &text {
                Some(_) => instructions.clone(),
                None => vec![""; b],
            };
            Some(self.language_slots(&tasks, &texts, &tokens, text.as_ref())?)
        } else {
            None
        };
        Ok(Prepared {
            batch: b,
            state,
            tokens: tokens.ids,
            token_mask: tokens.mask,
            tokens_len: tokens.len,
            text,
            ground,
            lang_slots,
        })
    }

    /// The batch's language slots (B, L, D), each task's from the cache or computed now (one
    /// submit for the new ones); rows past a sample's tokens are zeros (padding: no query
    /// reads them).
    fn language_slots(
        &mut self,
        tasks: &[&str],
        texts: &[&str],
        tokens: &super::tokens::Tokens,
        text: Option<&(Vec<f32>, Vec<u32>, usize)>,
    ) -> Result<Vec<f32>> {
        let (b, lt, d) = (tasks.len(), tokens.len, self.model.config.text.hidden);
        let keys: Vec<(String, String)> = tasks
            .iter()
            .zip(texts)
            .map(|(t, x)| (t.to_string(), x.to_string()))
            .collect();
        let mut missing: Vec<usize> = Vec::new();
        for (i, k) in keys.iter().enumerate() {
            if !self.slots.contains_key(k) && !missing.iter().any(|&j| keys[j] == *k) {
                missing.push(i);
            }
        }
        let valid = |i: usize| {
            tokens.mask[i * lt..(i + 1) * lt]
                .iter()
                .filter(|&&m| m != 0)
                .count()
        };
        if !missing.is_empty() {
            let ids: Vec<u32> = missing
                .iter()
                .flat_map(|&i| tokens.ids[i * lt..(i + 1) * lt].to_vec())
                .collect();
            let sub = text.map(|(f, m, l)| {
                let w = f.len() / (b * l).max(1);
                let feats: Vec<f32> = missing
                    .iter()
                    .flat_map(|&i| f[i * l * w..(i + 1) * l * w].to_vec())
                    .collect();
                let mask: Vec<u32> = missing
                    .iter()
                    .flat_map(|&i| m[i * l..(i + 1) * l].to_vec())
                    .collect();
                (feats, mask, *l)
            });
            let tf = sub.as_ref().map(|(f, m, l)| TextFeatures {
                features: f,
                mask: m,
                len: *l,
            });
            let slots = self.model.language_slots(&ids, lt, tf.as_ref())?;
            for (k, &i) in missing.iter().enumerate() {
                let rows = &slots[k * lt * d..(k * lt + valid(i)) * d];
                self.slots.insert(keys[i].clone(), rows.to_vec());
            }
        }
        let mut out = vec![0f32; b * lt * d];
        for (i, k) in keys.iter().enumerate() {
            let rows = &self.slots[k];
            out[i * lt * d..][..rows.len()].copy_from_slice(rows);
        }
        Ok(out)
    }

    /// [`Self::chunks_from_frames`] with the text route reading `instructions` (or off, without
    /// `ground`) and the native route `native` (None: the variant's), sampled (`probe` None) or
    /// read at one velocity evaluation at time `probe` from x = noise (the probes' trace, in
    /// normalised units) with the expert's capture points.
    #[allow(clippy::too_many_arguments)]
    fn run_routes(
        &mut self,
        frames: &FloatFrames,
        raw_state: &[f32],
        state_width: usize,
        instructions: &[&str],
        native: Option<&[&str]>,
        ground: bool,
        noise: &[f32],
        probe: Option<f32>,
    ) -> Result<RouteOut> {
        let p = self.prepare(raw_state, state_width, instructions, native, ground)?;
        let c = &self.model.config;
        let batch = p.batch(frames, noise);
        if let Some(t) = probe {
            let (v, points) = self.model.probe_velocity(&batch, t)?;
            return Ok(RouteOut::Probe(v, points));
        }
        let out = self.model.sample_actions(&batch, false)?;
        self.last_submits = out.submits;
        self.last_dispatches = out.dispatches;
        Ok(RouteOut::Chunks(match &self.processors.action {
            Some(n) => out
                .actions
                .chunks(c.action_dim)
                .flat_map(|a| n.unnormalize(a))
                .collect(),
            None => out.actions,
        }))
    }

    fn chunks(&mut self, obs: &[Observation], keep: usize) -> Result<Vec<Vec<Action>>> {
        let own: Vec<String> = obs.iter().map(|o| o.instruction.clone()).collect();
        self.routed_actions(obs, None, Some(&own), keep)
    }

    fn routed_actions(
        &mut self,
        obs: &[Observation],
        native: Option<&[&str]>,
        text: Option<&[String]>,
        keep: usize,
    ) -> Result<Vec<Vec<Action>>> {
        let c = &self.model.config;
        if c.action_dim != 7 {
            return Err(input_err(
                "action",
                format!(
                    "the policy acts in {} dimensions, LIBERO in 7",
                    c.action_dim
                ),
            ));
        }
        let per = c.chunk * c.max_action_dim;
        let (ch, a) = (c.chunk, c.action_dim);
        let noise: Vec<f32> = obs
            .iter()
            .flat_map(|o| crate::paravla::flow_noise(o.episode_seed, o.step, per))
            .collect();
        let flat = match self.obs_routes(obs, native, text, &noise, None)? {
            RouteOut::Chunks(c) => c,
            RouteOut::Probe(..) => unreachable!("no probe time was given"),
        };
        Ok(flat
            .chunks(ch * a)
            .map(|chunk| {
                chunk
                    .chunks(a)
                    .take(keep)
                    .map(|v| std::array::from_fn(|j| v[j] as f64))
                    .collect()
            })
            .collect())
    }
}

impl Policy for SmolVlaPolicy {
    fn id(&self) -> String {
        self.folder.display().to_string()
    }

    fn identity(&self) -> String {
        let c = &self.model.config;
        let routes = match (&c.gsr, &self.text) {
            (Some(g), Some(t)) => format!(
                "; {:?} grounding, text encoder {:016x}, prompt {:?}",
                g.variant,
                t.encoder.fingerprint(),
                g.prompt
            ),
            _ => String::new(),
        };
        format!(
            "smolvla checkpoint {:016x}; tokenizer {:016x}; chunk {}, execute {}, flow steps {}{routes}",
            self.model.fingerprint,
            self.tokenizer.fingerprint(),
            c.chunk,
            c.n_action_steps,
            c.num_steps
        )
    }

    fn frame_size(&self) -> Option<usize> {
        Some(self.model.config.frame_size.0)
    }

    fn chunk_len(&self) -> Option<usize> {
        Some(self.model.config.chunk)
    }

    fn execute_len(&self) -> Option<usize> {
        Some(self.model.config.n_action_steps)
    }

    fn act(&mut self, obs: &[Observation]) -> std::result::Result<Vec<Vec<Action>>, PolicyError> {
        let keep = self.model.config.n_action_steps;
        self.chunks(obs, keep).map_err(PolicyError::new)
    }

    fn raw_chunks(
        &mut self,
        obs: &[Observation],
    ) -> std::result::Result<Vec<Vec<Action>>, PolicyError> {
        let keep = self.model.config.chunk;
        self.chunks(obs, keep).map_err(PolicyError::new)
    }

    /// The seed's trace (one velocity evaluation at x = ε, t = 0.5, in normalised units,
    /// (chunk, action_dim)) and the expert's hidden states at its capture points.
    fn probe(
        &mut self,
        obs: &[Observation],
    ) -> Option<std::result::Result<policy::Probe, PolicyError>> {
        let c = self.model.config.clone();
        let per = c.chunk * c.max_action_dim;
        let noise: Vec<f32> = obs
            .iter()
            .flat_map(|o| crate::paravla::flow_noise(o.episode_seed, o.step, per))
            .collect();
        let own: Vec<String> = obs.iter().map(|o| o.instruction.clone()).collect();
        let names = self.model.capture_points();
        Some(
            match self.obs_routes(obs, None, Some(&own), &noise, Some(0.5)) {
                Ok(RouteOut::Probe(v, points)) => Ok(policy::Probe {
                    trace: v
                        .chunks(per)
                        .map(|chunk| {
                            chunk
                                .chunks(c.max_action_dim)
                                .flat_map(|row| row[..c.action_dim].iter().map(|&x| x as f64))
                                .collect()
                        })
                        .collect(),
                    trace_dims: (c.chunk, c.action_dim),
                    points: names
                        .into_iter()
                        .zip(points)
                        .map(|(name, values)| policy::ProbePoint {
                            name,
                            dims: (c.chunk, c.expert_hidden),
                            values: values
                                .chunks(c.chunk * c.expert_hidden)
                                .map(|r| r.iter().map(|&x| x as f64).collect())
                                .collect(),
                        })
                        .collect(),
                }),
                Ok(RouteOut::Chunks(_)) => unreachable!("a probe time was given"),
                Err(e) => Err(PolicyError::new(e)),
            },
        )
    }

    fn language_routes(&self) -> Option<String> {
        self.model.config.gsr.as_ref().map(|g| g.prompt.clone())
    }

    fn act_routed(
        &mut self,
        obs: &[Observation],
        native: &[String],
        text: Option<&[String]>,
    ) -> std::result::Result<Vec<Vec<Action>>, PolicyError> {
        if self.text.is_none() {
            return Err(PolicyError(format!(
                "{} is native SmolVLA (one language route); route conflict needs GSR or Native+T5",
                self.id()
            )));
        }
        let keep = self.model.config.n_action_steps;
        let native: Vec<&str> = native.iter().map(String::as_str).collect();
        self.routed_actions(obs, Some(&native), text, keep)
            .map_err(PolicyError::new)
    }
}
