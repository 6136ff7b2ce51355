//! Training a SmolVLA checkpoint on demonstrations, as lerobot 0.4.4 fine-tunes
//! `smolvla_base` with `train_expert_only` (docs/training.md, "SmolVLA"): the VLM frozen, the
//! expert, the state/action/time projections and (GSR, Native+T5) the grounding trained, with
//! the recipe's AdamW, clipping, schedule and flow times. One submit per optimiser step: zero
//! the gradients, the forward and backward of every micro-batch, the global norm and AdamW on
//! every trainable tensor, and the grounding gate's broadcast.
//!
//! The frames go through SigLIP every step (nothing is cached: the state token and the
//! grounded slots change what the frozen VLM computes). The dataset's statistics become the
//! policy's processor statistics (lerobot's MEAN_STD normaliser and unnormaliser), saved with
//! the checkpoint in lerobot's layout.

use std::path::{Path, PathBuf};

use engine::ops::{self, AdamW};
use engine::{Context, DType, Tensor};
use models::checkpoint::{self, Checkpoint, NamedTensor};
use models::smolvla::policy::{unit_chw, FloatFrames, MeanStd};
use models::smolvla::train::{LossConvention, SmolVlaGrads};
use models::smolvla::SmolVlaPolicy;

use crate::config::TrainConfig;
use crate::dataset::{Dataset, FrameCache};
use crate::error::{file_err, invalid, Result};
use crate::sampler::{flow_time, Sampler};
use crate::schedule::Schedule;
use crate::trainer::StepStats;

pub struct SmolVlaTrainer {
    /// The policy, every weight f32; its trainable tensors are updated in place.
    pub policy: SmolVlaPolicy,
    grads: SmolVlaGrads,
    m: SmolVlaGrads,
    v: SmolVlaGrads,
    adamw: AdamW,
    convention: LossConvention,
    pub config: TrainConfig,
    schedule: Schedule,
    sampler: Sampler,
    /// Optimiser steps done.
    pub step: u64,
    frames: FrameCache,
}

/// A step's host inputs.
struct Host {
    images: Vec<Vec<f32>>,
    state: Vec<f32>,
    instructions: Vec<String>,
    actions: Vec<f32>,
    pad: Vec<bool>,
    noise: Vec<f32>,
    time: Vec<f32>,
}

fn mean_std(mean: &[f32], std: &[f32]) -> MeanStd {
    MeanStd {
        mean: mean.to_vec(),
        std: std.to_vec(),
        eps: 1e-8,
    }
}

impl SmolVlaTrainer {
    /// The checkpoint `folder` loaded for training over `ds`; `fresh`: the processors take the
    /// dataset's statistics (a resumed run keeps the checkpoint's).
    pub fn new(
        ctx: &Context,
        folder: &Path,
        config: TrainConfig,
        ds: &Dataset,
        fresh: bool,
    ) -> Result<SmolVlaTrainer> {
        let mut policy = SmolVlaPolicy::load_as(ctx, folder, true)?;
        // the grounding trains: its slots are formed every step
        policy.cache_language = false;
        let c = &policy.model.config;
        let side = policy.frame_side();
        if c.cameras.len() != 2 || side.is_none() {
            return Err(file_err(
                folder.display(),
                format!(
                    "{} cameras of {:?}: training reads the demonstrations' two square views",
                    c.cameras.len(),
                    c.frame_size
                ),
            ));
        }
        let (sd, ad) = (data::demos::STATE_DIM, data::demos::ACTION_DIM);
        if c.state_dim > sd || c.action_dim != ad {
            return Err(file_err(
                folder.display(),
                format!(
                    "state {} / action {} dims; the demonstrations have {sd} / {ad}",
                    c.state_dim, c.action_dim
                ),
            ));
        }
        if fresh {
            let n = ds.normalization();
            policy.processors.state = Some(mean_std(
                &n.state_mean[..c.state_dim],
                &n.state_std[..c.state_dim],
            ));
            policy.processors.action = Some(mean_std(&n.action_mean, &n.action_std));
        }
        let convention = LossConvention::parse(&config.smolvla_loss)
            .ok_or_else(|| invalid(format!("smolvla_loss {:?}", config.smolvla_loss)))?;
        let o = &config.optimizer;
        let model = &policy.model;
        Ok(SmolVlaTrainer {
            grads: model.zero_grads()?,
            m: model.zero_grads()?,
            v: model.zero_grads()?,
            adamw: AdamW {
                beta1: o.betas[0],
                beta2: o.betas[1],
                eps: o.eps,
                weight_decay: o.weight_decay,
            },
            convention,
            schedule: Schedule::new(&config),
            sampler: Sampler::new(config.seed, ds.samples.len()),
            step: 0,
            config,
            frames: FrameCache::default(),
            policy,
        })
    }

    fn host_batch(&mut self, ds: &Dataset) -> Result<Host> {
        let c = self.policy.model.config.clone();
        let side = self.policy.frame_side().expect("checked in new");
        let (ch, ad, pd) = (c.chunk, c.action_dim, c.max_action_dim);
        let idx = self.sampler.batch(self.step, self.config.batch);
        let fl = &self.config.flow;
        let action = self
            .policy
            .processors
            .action
            .clone()
            .unwrap_or_else(|| mean_std(&vec![0.0; ad], &vec![1.0; ad]));
        let mut h = Host {
            images: vec![Vec::new(), Vec::new()],
            state: Vec::new(),
            instructions: Vec::new(),
            actions: Vec::new(),
            pad: Vec::new(),
            noise: Vec::new(),
            time: Vec::new(),
        };
        for (i, &s) in idx.iter().enumerate() {
            let (av, wr, size) = self.frames.at(ds, s)?;
            if size != side {
                return Err(invalid(format!(
                    "{}: frames of {size}px, the policy takes {side}px (init it with --frame {size})",
                    ds.episodes[ds.samples[s].0].name()
                )));
            }
            h.images[0].extend(unit_chw(av, 1, side, side));
            h.images[1].extend(unit_chw(wr, 1, side, side));
            h.state.extend_from_slice(ds.state(s));
            h.instructions.push(ds.instruction(s).to_string());
            let (chunk, pad) = ds.chunk(s, ch);
            for a in &chunk {
                let a: Vec<f32> = a.iter().map(|&v| v as f32).collect();
                h.actions.extend(action.normalize(&a));
            }
            h.pad.extend(pad);
            h.noise.extend(self.sampler.noise(self.step, i, ch * pd));
            let u = self.sampler.time_uniform(self.step, i);
            h.time
                .push(flow_time(u, fl.time_alpha, fl.time_scale, fl.time_offset) as f32);
        }
        Ok(h)
    }

    /// The next optimiser step.
    pub fn step(&mut self, ds: &Dataset) -> Result<StepStats> {
        let start = std::time::Instant::now();
        let h = self.host_batch(ds)?;
        let lr = self.schedule.lr(self.step);
        let c = self.policy.model.config.clone();
        let (b, ch, pd) = (h.time.len(), c.chunk, c.max_action_dim);
        let side = self.policy.frame_side().expect("checked in new");
        let (weights, denom) = self.policy.model.loss_weights(&h.pad, self.convention);
        if denom <= 0.0 {
            return Err(invalid(format!(
                "step {}: every sampled action is padding",
                self.step + 1
            )));
        }
        let micro = crate::config::micro_batch_size(self.config.micro_batch, b);
        // the host inputs of every micro-batch (text features are encoded once per instruction)
        let mut parts = Vec::new();
        for start_i in (0..b).step_by(micro) {
            let end = (start_i + micro).min(b);
            let instr: Vec<&str> = h.instructions[start_i..end]
                .iter()
                .map(String::as_str)
                .collect();
            let sd = data::demos::STATE_DIM;
            let p =
                self.policy
                    .prepare(&h.state[start_i * sd..end * sd], sd, &instr, None, true)?;
            parts.push((start_i, end, p));
        }
        let model = &self.policy.model;
        let ctx = model.context().clone();
        let mut rec = ctx.recorder("smolvla train step");
        self.grads.record_zero(&mut rec)?;
        let px = 3 * side * side;
        let mut loss: Option<Tensor> = None;
        for (s0, s1, p) in &parts {
            let frames = FloatFrames {
                images: h.images.iter().map(|v| &v[s0 * px..s1 * px]).collect(),
                size: (side, side),
            };
            let n = ch * pd;
            let x = p.batch(&frames, &h.noise[s0 * n..s1 * n]);
            let l = model.record_loss_and_grads(
                &mut rec,
                &x,
                &h.actions[s0 * ch * c.action_dim..s1 * ch * c.action_dim],
                &h.time[*s0..*s1],
                &weights[s0 * n..s1 * n],
                denom,
                &self.grads,
            )?;
            loss = Some(match loss {
                Some(acc) => ops::add(&mut rec, &acc, &l)?,
                None => l,
            });
        }
        let loss = loss.ok_or_else(|| invalid("an empty batch"))?;
        let grads = self.grads.tensors();
        let coef = ops::clip_factor(&mut rec, &grads, self.config.optimizer.clip_norm)?;
        let params = model.trainable_tensors();
        for (((p, g), m), v) in params
            .iter()
            .zip(&grads)
            .zip(self.m.tensors())
            .zip(self.v.tensors())
        {
            ops::adamw_step(
                &mut rec,
                p,
                g,
                m,
                v,
                &coef,
                &self.adamw,
                lr as f32,
                self.step + 1,
            )?;
        }
        model.record_gate_refresh(&mut rec)?;
        let (rl, rc) = (rec.read(&loss), rec.read(&coef));
        rec.submit();
        let (l, cf) = (rl.wait()?[0] as f64, rc.wait()?[0] as f64);
        self.step += 1;
        if !l.is_finite() || !cf.is_finite() {
            return Err(invalid(format!(
                "step {}: loss {l}, gradient norm {cf}: training diverged (the weights of the last checkpoint are intact)",
                self.step
            )));
        }
        Ok(StepStats {
            step: self.step,
            loss: l,
            lr,
            grad_norm: cf,
            samples: b,
            seconds: start.elapsed().as_secs_f64(),
        })
    }

    /// The policy checkpoint of the current weights in lerobot's layout (loadable by `paravla
    /// eval`, `act`, and lerobot): the source folder's config.json with its backbone, text
    /// encoder and tokenizer paths made absolute; model.safetensors with the frozen tensors as
    /// stored and the trained ones in f32; the processors with the training statistics.
    pub fn save_policy(&self, dir: &Path) -> Result<()> {
        let src = self.policy.folder();
        std::fs::create_dir_all(dir).map_err(|e| file_err(dir.display(), e))?;
        let absolute = |p: &str| -> String {
            let path = Path::new(p);
            if path.is_absolute() {
                return p.to_string();
            }
            src.join(path)
                .canonicalize()
                .map(|a| a.display().to_string())
                .unwrap_or_else(|_| p.to_string())
        };
        let read = |name: &str| -> Result<serde_json::Value> {
            let p = src.join(name);
            let text = std::fs::read_to_string(&p).map_err(|e| file_err(p.display(), e))?;
            serde_json::from_str(&text).map_err(|e| file_err(p.display(), e))
        };
        let mut config = read("config.json")?;
        if let Some(v) = config["vlm_model_name"].as_str() {
            let a = absolute(v);
            config["vlm_model_name"] = a.into();
        }
        if let Some(g) = config.get_mut("gsr") {
            if let Some(p) = g["text_encoder"]["path"].as_str() {
                let a = absolute(p);
                g["text_encoder"]["path"] = a.into();
            }
            if let Some(t) = g["tokenizer"].as_str() {
                let a = absolute(t);
                g["tokenizer"] = a.into();
            }
        }
        write_json(&dir.join("config.json"), &config)?;
        // the processors: the tokenizer's folder absolute, the statistics the training's
        let c = &self.policy.model.config;
        let pr = &self.policy.processors;
        let identity = |d: usize| mean_std(&vec![0.0; d], &vec![1.0; d]);
        let state = pr.state.clone().unwrap_or_else(|| identity(c.state_dim));
        let action = pr.action.clone().unwrap_or_else(|| identity(c.action_dim));
        let stats = vec![
            named("observation.state.mean", &state.mean),
            named("observation.state.std", &state.std),
            named("action.mean", &action.mean),
            named("action.std", &action.std),
        ];
        for (file, registry) in [
            ("policy_preprocessor.json", "normalizer_processor"),
            ("policy_postprocessor.json", "unnormalizer_processor"),
        ] {
            let mut json = read(file)?;
            let steps = json["steps"]
                .as_array_mut()
                .ok_or_else(|| file_err(src.join(file).display(), "no `steps` list"))?;
            for step in steps.iter_mut() {
                if step["registry_name"] == "tokenizer_processor" {
                    if let Some(t) = step["config"]["tokenizer_name"].as_str() {
                        let a = absolute(t);
                        step["config"]["tokenizer_name"] = a.into();
                    }
                }
                if step["registry_name"] == registry {
                    step["config"]["norm_map"]["STATE"] = "MEAN_STD".into();
                    step["config"]["norm_map"]["ACTION"] = "MEAN_STD".into();
                    let state_file = format!("{}_{registry}.safetensors", &file[..file.len() - 5]);
                    checkpoint::write_tensors(&dir.join(&state_file), &stats)?;
                    step["state_file"] = state_file.into();
                }
            }
            write_json(&dir.join(file), &json)?;
        }
        // the weights: trained tensors replace the source's
        let trained = self.policy.model.named_trainables()?;
        let names: std::collections::HashSet<&str> =
            trained.iter().map(|t| t.name.as_str()).collect();
        let ck = Checkpoint::open(src)?;
        let mut tensors = trained.clone();
        let mut frozen: Vec<&String> = ck.names().filter(|n| !names.contains(n.as_str())).collect();
        frozen.sort();
        for n in frozen {
            let (data, shape) = ck.f32s_shape(n)?;
            tensors.push(NamedTensor {
                name: n.clone(),
                shape,
                data,
            });
        }
        let bytes = checkpoint::serialize_with(
            &tensors,
            |name| {
                if names.contains(name) {
                    DType::F32
                } else {
                    ck.dtype_of(name).unwrap_or(DType::F32)
                }
            },
            &dir.display().to_string(),
        )?;
        let st = dir.join("model.safetensors");
        let tmp = dir.join("model.safetensors.partial");
        std::fs::write(&tmp, bytes).map_err(|e| file_err(tmp.display(), e))?;
        std::fs::rename(&tmp, &st).map_err(|e| file_err(st.display(), e))?;
        Ok(())
    }

    /// AdamW's moments, `m.<i>` and `v.<i>` by trainable tensor index.
    pub fn optimizer_tensors(&self) -> Result<Vec<NamedTensor>> {
        let ctx = self.policy.model.context();
        let mut out = Vec::new();
        for (prefix, g) in [("m", &self.m), ("v", &self.v)] {
            for (i, t) in g.tensors().into_iter().enumerate() {
                out.push(NamedTensor {
                    name: format!("{prefix}.{i}"),
                    shape: t.shape().to_vec(),
                    data: ctx.read_f32(t)?,
                });
            }
        }
        Ok(out)
    }

    /// Restores AdamW's moments and the step count (a resumed run).
    pub fn restore(&mut self, optimizer: &Path, step: u64) -> Result<()> {
        let bytes = std::fs::read(optimizer).map_err(|e| file_err(optimizer.display(), e))?;
        let st = safetensors::SafeTensors::deserialize(&bytes)
            .map_err(|e| file_err(optimizer.display(), e))?;
        let ctx = self.policy.model.context().clone();
        for (prefix, g) in [("m", &self.m), ("v", &self.v)] {
            for (i, t) in g.tensors().into_iter().enumerate() {
                let key = format!("{prefix}.{i}");
                let v = st.tensor(&key).map_err(|_| {
                    file_err(optimizer.display(), format!("tensor `{key}` is missing"))
                })?;
                if v.dtype() != safetensors::Dtype::F32 || v.shape() != t.shape() {
                    return Err(file_err(
                        optimizer.display(),
                        format!(
                            "tensor `{key}` is {:?} {:?}, expected F32 {:?}",
                            v.dtype(),
                            v.shape(),
                            t.shape()
                        ),
                    ));
                }
                ctx.write_f32(t, &bytemuck::pod_collect_to_vec::<u8, f32>(v.data()))?;
            }
        }
        self.step = step;
        Ok(())
    }
}

fn named(name: &str, v: &[f32]) -> NamedTensor {
    NamedTensor {
        name: name.into(),
        shape: vec![v.len()],
        data: v.to_vec(),
    }
}

fn write_json(path: &PathBuf, v: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_string_pretty(v).expect("json") + "\n";
    std::fs::write(path, text).map_err(|e| file_err(path.display(), e))
}
