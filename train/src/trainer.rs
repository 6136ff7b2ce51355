//! One optimiser step on the device, recorded into one command encoder and submitted once:
//! zero the gradients, the forward and backward of every micro-batch (gradients accumulate),
//! the global gradient norm and clipping factor, and AdamW on every tensor. The parameters, the
//! gradients and both moments stay on the device; the loss and the norm are read back.
//!
//! Micro-batches share the whole batch's denominator, so their losses and gradients sum to
//! exactly the batch's (the mean over every valid (sample, chunk step, action dim)).

use std::path::{Path, PathBuf};

use std::collections::HashMap;

use engine::ops::{self, AdamW};
use engine::{DType, Recorder, Tensor};
use models::bert_train::BertTrainable;
use models::checkpoint::{self, Checkpoint, NamedTensor};
use models::dinov2::Dinov2;
use models::dinov2_train::Dinov2Trainable;
use models::expert::{Expert, Sample, TrainBatch};
use models::paravla::{EncoderSource, Normalization, ParaVla};
use models::t5::TokenBatch;

use crate::config::{OptimizerConfig, TrainConfig};
use crate::dataset::{Dataset, FrameCache};
use crate::error::{file_err, invalid, Result};
use crate::features::Features;
use crate::sampler::{flow_time, Sampler};
use crate::schedule::Schedule;

/// What one optimiser step did.
#[derive(Clone, Debug, PartialEq)]
pub struct StepStats {
    /// Steps done, this one included (1-based).
    pub step: u64,
    pub loss: f64,
    pub lr: f64,
    /// The global gradient norm before clipping.
    pub grad_norm: f64,
    pub samples: usize,
    pub seconds: f64,
}

/// A text encoder that trains with the expert (`train_text_encoder`): the model, its gradient
/// and AdamW's moments, all f32 on the device.
pub struct TextTraining {
    pub model: BertTrainable,
    pub grads: BertTrainable,
    pub m: BertTrainable,
    pub v: BertTrainable,
}

impl TextTraining {
    pub fn load(ctx: &engine::Context, folder: &Path) -> Result<TextTraining> {
        let model = BertTrainable::load(ctx, folder)?;
        Ok(TextTraining {
            grads: model.zeros_like()?,
            m: model.zeros_like()?,
            v: model.zeros_like()?,
            model,
        })
    }
}

/// DINOv2's trained blocks and patch embedding (`vision_blocks`, `train_patch_embed`), their
/// gradient and AdamW's moments, and their learning-rate multipliers.
pub struct VisionTraining {
    pub model: Dinov2Trainable,
    pub grads: Dinov2Trainable,
    pub m: Dinov2Trainable,
    pub v: Dinov2Trainable,
    pub blocks_lr_scale: f64,
    pub patch_lr_scale: f64,
}

impl VisionTraining {
    pub fn new(encoder: &Dinov2, c: &TrainConfig) -> Result<VisionTraining> {
        let model = Dinov2Trainable::new(encoder, c.vision_blocks, c.train_patch_embed)?;
        Ok(VisionTraining {
            grads: model.zeros_like()?,
            m: model.zeros_like()?,
            v: model.zeros_like()?,
            model,
            blocks_lr_scale: c.vision_lr_scale,
            patch_lr_scale: c.patch_lr_scale,
        })
    }
}

/// What a step's vision encoder reads: the encoder, and per micro-batch the preprocessed
/// pixels (2·B, C, S, S) when the patch embedding trains (else the samples' `vis` are the first
/// trained block's inputs).
pub struct VisionStep<'a> {
    pub encoder: &'a Dinov2,
    pub pixels: Option<Vec<Tensor>>,
}

/// The gradients and AdamW's moments of an expert (experts of the same shape), those of a text
/// encoder and of DINOv2's blocks that train with it, and one recorded update.
pub struct Optimizer {
    pub grads: Expert,
    pub m: Expert,
    pub v: Expert,
    pub text: Option<TextTraining>,
    pub vision: Option<VisionTraining>,
    pub adamw: AdamW,
    pub clip_norm: f32,
    /// Samples per recorded micro-batch (0: all at once).
    pub micro_batch: usize,
}

impl Optimizer {
    pub fn new(expert: &Expert, c: &OptimizerConfig, micro_batch: usize) -> Result<Optimizer> {
        Ok(Optimizer {
            grads: expert.zeros_like()?,
            m: expert.zeros_like()?,
            v: expert.zeros_like()?,
            text: None,
            vision: None,
            adamw: AdamW {
                beta1: c.betas[0],
                beta2: c.betas[1],
                eps: c.eps,
                weight_decay: c.weight_decay,
            },
            clip_norm: c.clip_norm,
            micro_batch,
        })
    }

    /// Samples per micro-batch of a step of `n` (the whole step when `micro_batch` is 0).
    pub fn micro(&self, n: usize) -> usize {
        crate::config::micro_batch_size(self.micro_batch, n)
    }

    /// Records one update of `expert` (and of the text encoder that trains with it, reading
    /// each sample's token ids `ids`) on `samples` at learning rate `lr` (`step` ≥ 1 counts the
    /// updates, for AdamW's bias corrections): returns the loss (1,) and `[norm, factor]` of the
    /// gradient clipping.
    pub fn record_step(
        &self,
        rec: &mut Recorder,
        expert: &Expert,
        samples: &[Sample<'_>],
        ids: &[Vec<u32>],
        lr: f64,
        step: u64,
    ) -> Result<(Tensor, Tensor)> {
        self.record_step_with(rec, expert, samples, ids, None, lr, step)
    }

    /// [`Self::record_step`] with DINOv2's trained part (`vision`: what it reads this step).
    #[allow(clippy::too_many_arguments)]
    pub fn record_step_with(
        &self,
        rec: &mut Recorder,
        expert: &Expert,
        samples: &[Sample<'_>],
        ids: &[Vec<u32>],
        vision: Option<&VisionStep<'_>>,
        lr: f64,
        step: u64,
    ) -> Result<(Tensor, Tensor)> {
        let ctx = rec.context().clone();
        let c = &expert.config;
        let micro = self.micro(samples.len());
        let denom: f64 = samples
            .iter()
            .map(|s| (s.pad.iter().filter(|p| !**p).count() * c.action_dim) as f64)
            .sum();
        self.grads.zero(rec)?;
        if let Some(vt) = &self.vision {
            vt.grads.zero(rec)?;
        }
        let vision = match (&self.vision, vision) {
            (Some(vt), Some(vs)) => Some((vt, vs)),
            (None, _) => None,
            (Some(_), None) => {
                return Err(invalid("DINOv2 trains but the step has no vision input"))
            }
        };
        if let Some(tt) = &self.text {
            tt.grads.zero(rec)?;
            if ids.len() != samples.len() {
                return Err(invalid(format!(
                    "{} token sequences for {} samples",
                    ids.len(),
                    samples.len()
                )));
            }
        }
        let mut loss: Option<Tensor> = None;
        for (k, part) in samples.chunks(micro).enumerate() {
            let mut batch = TrainBatch::new(&ctx, c, part)?;
            batch.denom = denom;
            let mut text_tape = None;
            if let Some(tt) = &self.text {
                // the text features of this micro-batch from the encoder that trains
                let tokens = TokenBatch::pad(&ids[k * micro..k * micro + part.len()]);
                let (y, tape) = tt.model.forward_train(rec, &tokens)?;
                batch.set_text(y)?;
                text_tape = Some((tt, tape));
            }
            let mut vision_tape = None;
            if let Some((vt, vs)) = vision {
                // the visual features of this micro-batch from DINOv2's trained part: the two
                // cameras' images of each sample, (2·B, T, D), then (B, 2·T, D)
                let nb = part.len();
                let input = match &vs.pixels {
                    Some(p) => p[k].clone(),
                    None => {
                        let nv = batch.vis.shape()[1];
                        batch
                            .vis
                            .reshape(&[c.cameras * nb, nv / c.cameras, c.vis_dim])?
                    }
                };
                let (y, tape) = vt.model.forward_train(rec, vs.encoder, &input)?;
                let t = y.shape()[1];
                batch.set_vis(y.reshape(&[nb, c.cameras * t, c.vis_dim])?)?;
                vision_tape = Some((vt, vs, tape, t));
            }
            let (l, dtext, dvis) = expert.loss_and_grads_with_inputs(rec, &batch, &self.grads)?;
            if let Some((tt, tape)) = text_tape {
                tt.model.backward(rec, tape, &dtext, &tt.grads)?;
            }
            if let Some((vt, vs, tape, t)) = vision_tape {
                let dvis = dvis.reshape(&[c.cameras * part.len(), t, c.vis_dim])?;
                vt.model.backward(rec, vs.encoder, tape, &dvis, &vt.grads)?;
            }
            loss = Some(match loss {
                Some(acc) => ops::add(rec, &acc, &l)?,
                None => l,
            });
        }
        let loss = loss.ok_or_else(|| invalid("an empty batch"))?;
        let mut pp = expert.params();
        let mut gp = self.grads.params();
        let (mut mp, mut vp) = (self.m.params(), self.v.params());
        if let Some(tt) = &self.text {
            pp.extend(tt.model.params());
            gp.extend(tt.grads.params());
            mp.extend(tt.m.params());
            vp.extend(tt.v.params());
        }
        let mut scales = vec![1.0; pp.len()];
        if let Some(vt) = &self.vision {
            for p in vt.model.params() {
                let patch = p.names[0].starts_with("embeddings.");
                scales.push(if patch {
                    vt.patch_lr_scale
                } else {
                    vt.blocks_lr_scale
                });
            }
            pp.extend(vt.model.params());
            gp.extend(vt.grads.params());
            mp.extend(vt.m.params());
            vp.extend(vt.v.params());
        }
        let grads: Vec<&Tensor> = gp.iter().map(|p| p.tensor).collect();
        let coef = ops::clip_factor(rec, &grads, self.clip_norm)?;
        for ((((p, g), m), v), scale) in pp.iter().zip(&gp).zip(&mp).zip(&vp).zip(&scales) {
            ops::adamw_step(
                rec,
                p.tensor,
                g.tensor,
                m.tensor,
                v.tensor,
                &coef,
                &self.adamw,
                (lr * scale) as f32,
                step,
            )?;
        }
        Ok((loss, coef))
    }
}

pub struct Trainer {
    /// The policy whose expert trains (f32 weights); its encoders are frozen.
    pub policy: ParaVla,
    pub optimizer: Optimizer,
    pub config: TrainConfig,
    pub schedule: Schedule,
    /// Optimiser steps done.
    pub step: u64,
    sampler: Sampler,
    pub normalization: Normalization,
    /// Token ids per instruction (a text encoder that trains).
    ids: HashMap<String, Vec<u32>>,
    /// Decoded frames per episode (the patch embedding trains: frames are encoded every step).
    frames: FrameCache,
}

/// Host copies of a step's samples.
struct Host {
    ids: Vec<Vec<u32>>,
    /// Each sample's two frames (agent view, wrist), when the patch embedding trains.
    frames: Vec<u8>,
    frame_size: usize,
    vis: Vec<Vec<f32>>,
    text: Vec<Vec<f32>>,
    state: Vec<Vec<f32>>,
    actions: Vec<Vec<f32>>,
    noise: Vec<Vec<f32>>,
    t: Vec<f64>,
    pad: Vec<Vec<bool>>,
}

impl Host {
    fn samples(&self) -> Vec<Sample<'_>> {
        (0..self.t.len())
            .map(|i| Sample {
                vis: &self.vis[i],
                text: &self.text[i],
                state: &self.state[i],
                actions: &self.actions[i],
                noise: &self.noise[i],
                t: self.t[i],
                pad: &self.pad[i],
            })
            .collect()
    }
}

impl Trainer {
    /// `policy` loaded for training ([`ParaVla::load_as`]), over a dataset of `samples`
    /// samples normalised with `normalization`.
    pub fn new(
        mut policy: ParaVla,
        config: TrainConfig,
        normalization: Normalization,
        samples: usize,
    ) -> Result<Trainer> {
        let e = &policy.expert;
        if e.weight_dtype() != DType::F32 {
            return Err(invalid(format!(
                "{}: the expert's weights are {:?}; load it for training (f32)",
                policy.folder.display(),
                e.weight_dtype()
            )));
        }
        let mut optimizer = Optimizer::new(e, &config.optimizer, config.micro_batch)?;
        if config.train_text_encoder {
            let folder = policy
                .text_encoder_folder()
                .filter(|_| policy.text.kind() == "bert");
            let Some(folder) = folder else {
                return Err(invalid(format!(
                    "{}: train_text_encoder needs a BERT text encoder folder (this one is {})",
                    policy.folder.display(),
                    policy.text.kind()
                )));
            };
            optimizer.text = Some(TextTraining::load(policy.context(), &folder)?);
        }
        if config.trains_vision() {
            optimizer.vision = Some(VisionTraining::new(&policy.dinov2, &config)?);
        }
        policy.normalization = normalization.clone();
        Ok(Trainer {
            optimizer,
            schedule: Schedule::new(&config),
            sampler: Sampler::new(config.seed, samples),
            step: 0,
            config,
            normalization,
            policy,
            ids: HashMap::new(),
            frames: FrameCache::default(),
        })
    }

    fn host_batch(&mut self, ds: &Dataset, f: &Features) -> Result<Host> {
        let c = &self.policy.expert.config;
        let (cc, a) = (c.chunk, c.action_dim);
        let idx = self.sampler.batch(self.step, self.config.batch);
        let n = &self.normalization;
        let fl = &self.config.flow;
        let from_frames = self.config.train_patch_embed;
        let mut h = Host {
            ids: vec![],
            frames: vec![],
            frame_size: 0,
            vis: vec![],
            text: vec![],
            state: vec![],
            actions: vec![],
            noise: vec![],
            t: vec![],
            pad: vec![],
        };
        for (i, &s) in idx.iter().enumerate() {
            let (chunk, pad) = ds.chunk(s, cc);
            if from_frames {
                // the step encodes the frames; one placeholder token per camera until then
                let (av, wr, size) = self.frames.at(ds, s)?;
                h.frames.extend_from_slice(av);
                h.frames.extend_from_slice(wr);
                h.frame_size = size;
                h.vis.push(vec![0.0; c.cameras * c.vis_dim]);
            } else {
                h.vis.push(f.vis(ds, s)?);
            }
            // with a text encoder that trains, these frozen features only give the token count:
            // the step replaces them on the device
            h.text.push(f.text[ds.instruction(s)].clone());
            if self.optimizer.text.is_some() {
                let text = ds.instruction(s);
                if !self.ids.contains_key(text) {
                    let ids = self.policy.instruction_ids(text)?;
                    self.ids.insert(text.to_string(), ids);
                }
                h.ids.push(self.ids[text].clone());
            }
            let st: Vec<f64> = ds.state(s).iter().map(|v| *v as f64).collect();
            h.state.push(n.state(&st));
            h.actions.push(
                chunk
                    .iter()
                    .flat_map(|act| {
                        (0..a).map(move |j| {
                            ((act[j] - n.action_mean[j] as f64) / n.action_std[j] as f64) as f32
                        })
                    })
                    .collect(),
            );
            h.noise.push(self.sampler.noise(self.step, i, cc * a));
            let u = self.sampler.time_uniform(self.step, i);
            h.t.push(flow_time(u, fl.time_alpha, fl.time_scale, fl.time_offset));
            h.pad.push(pad);
        }
        Ok(h)
    }

    /// The next optimiser step on `ds` (with its frozen features `f`).
    pub fn step(&mut self, ds: &Dataset, f: &Features) -> Result<StepStats> {
        let start = std::time::Instant::now();
        let host = self.host_batch(ds, f)?;
        let samples = host.samples();
        let lr = self.schedule.lr(self.step);
        let frames = (!host.frames.is_empty()).then_some((&host.frames[..], host.frame_size));
        let (loss, grad_norm) = self.apply(&samples, &host.ids, frames, lr)?;
        self.step += 1;
        if !loss.is_finite() || !grad_norm.is_finite() {
            return Err(invalid(format!(
                "step {}: loss {loss}, gradient norm {grad_norm}: training diverged (the weights of the last checkpoint are intact)",
                self.step
            )));
        }
        Ok(StepStats {
            step: self.step,
            loss,
            lr,
            grad_norm,
            samples: samples.len(),
            seconds: start.elapsed().as_secs_f64(),
        })
    }

    /// Loss and gradient norm of one update with `samples` at learning rate `lr`.
    fn apply(
        &mut self,
        samples: &[Sample<'_>],
        ids: &[Vec<u32>],
        frames: Option<(&[u8], usize)>,
        lr: f64,
    ) -> Result<(f64, f64)> {
        let mut rec = self.policy.context().recorder("train step");
        let vision = match &self.optimizer.vision {
            None => None,
            Some(_) => {
                // the pixels of each micro-batch, when the patch embedding trains
                let pixels = match frames {
                    None => None,
                    Some((bytes, size)) => {
                        let micro = self.optimizer.micro(samples.len());
                        let per = 2 * size * size * 3;
                        let mut out = Vec::new();
                        for start in (0..samples.len()).step_by(micro) {
                            let end = (start + micro).min(samples.len());
                            out.push(self.policy.record_pixels(
                                &mut rec,
                                &bytes[start * per..end * per],
                                end - start,
                                size,
                            )?);
                        }
                        Some(out)
                    }
                };
                Some(VisionStep {
                    encoder: &self.policy.dinov2,
                    pixels,
                })
            }
        };
        let (loss, coef) = self.optimizer.record_step_with(
            &mut rec,
            &self.policy.expert,
            samples,
            ids,
            vision.as_ref(),
            lr,
            self.step + 1,
        )?;
        let rl = rec.read(&loss);
        let rc = rec.read(&coef);
        rec.submit();
        let (l, cf) = (rl.wait()?, rc.wait()?);
        self.policy.expert.clear_caches();
        Ok((l[0] as f64, cf[0] as f64))
    }

    /// The policy checkpoint folder of the current weights (loadable by `paravla eval` and
    /// `paravla act`): config.json with the encoders' folders as absolute paths and the
    /// tokenizer copied beside, model.safetensors (f32) with the normalisation statistics.
    pub fn save_policy(&self, dir: &Path) -> Result<()> {
        let p = &self.policy;
        let mut config = p.config.clone();
        let absolute = |src: &EncoderSource| -> Result<EncoderSource> {
            Ok(match src {
                EncoderSource::Folder { path } => {
                    let full = if path.is_absolute() {
                        path.clone()
                    } else {
                        p.folder.join(path)
                    };
                    EncoderSource::Folder {
                        path: full
                            .canonicalize()
                            .map_err(|e| file_err(full.display(), e))?,
                    }
                }
                other => other.clone(),
            })
        };
        config.text_encoder = absolute(&p.config.text_encoder)?;
        if let Some(tt) = &self.optimizer.text {
            // the trained text encoder lives in the checkpoint, as a BERT folder
            tt.model.save(&dir.join("text_encoder"))?;
            config.text_encoder = EncoderSource::Folder {
                path: PathBuf::from("text_encoder"),
            };
        }
        config.vision_encoder = absolute(&p.config.vision_encoder)?;
        if let Some(vt) = &self.optimizer.vision {
            // the trained DINOv2 lives in the checkpoint, as a Dinov2Model folder
            vt.model.save(&p.dinov2, &dir.join("vision_encoder"))?;
            config.vision_encoder = EncoderSource::Folder {
                path: PathBuf::from("vision_encoder"),
            };
        }
        std::fs::create_dir_all(dir).map_err(|e| file_err(dir.display(), e))?;
        let tokenizer = match (&p.config.tokenizer, &p.config.text_encoder) {
            (Some(t), _) => Some(p.folder.join(t)),
            (None, EncoderSource::Folder { path }) => {
                Some(p.folder.join(path).join("tokenizer.json"))
            }
            _ => None,
        };
        if let Some(t) = tokenizer.filter(|t| t.is_file()) {
            let dst = dir.join("tokenizer.json");
            if t != dst {
                std::fs::copy(&t, &dst).map_err(|e| file_err(t.display(), e))?;
            }
            config.tokenizer = Some(PathBuf::from("tokenizer.json"));
        }
        let mut tensors = p.expert.tensors()?;
        tensors.extend(self.normalization.tensors());
        checkpoint::write_folder(dir, &config.to_json(), &tensors, DType::F32)?;
        Ok(())
    }

    /// AdamW's moments under `m.<name>` and `v.<name>`.
    pub fn optimizer_tensors(&self) -> Result<Vec<NamedTensor>> {
        let mut out = Vec::new();
        for (prefix, e) in [("m", &self.optimizer.m), ("v", &self.optimizer.v)] {
            for mut t in e.tensors()? {
                t.name = format!("{prefix}.{}", t.name);
                out.push(t);
            }
        }
        if let Some(tt) = &self.optimizer.text {
            for (prefix, e) in [("m", &tt.m), ("v", &tt.v)] {
                for mut t in e.tensors()? {
                    t.name = format!("{prefix}.text_encoder.{}", t.name);
                    out.push(t);
                }
            }
        }
        if let Some(vt) = &self.optimizer.vision {
            let ctx = self.policy.context();
            for (prefix, e) in [("m", &vt.m), ("v", &vt.v)] {
                for p in e.params() {
                    out.push(NamedTensor {
                        name: format!("{prefix}.vision_encoder.{}", p.names.join("+")),
                        shape: vec![p.tensor.len()],
                        data: ctx.read_f32(p.tensor)?,
                    });
                }
            }
        }
        Ok(out)
    }

    /// Restores AdamW's moments and the step count (a resumed run).
    pub fn restore(&mut self, optimizer: &Path, step: u64) -> Result<()> {
        let bytes = std::fs::read(optimizer).map_err(|e| file_err(optimizer.display(), e))?;
        let st = safetensors::SafeTensors::deserialize(&bytes)
            .map_err(|e| file_err(optimizer.display(), e))?;
        let c = self.policy.expert.config.clone();
        let ctx = self.policy.context().clone();
        let (heads, eps) = (self.policy.config.heads, self.policy.config.eps);
        let load = |prefix: &str| -> Result<Expert> {
            let mut tensors = Vec::new();
            for (name, _) in c.tensor_shapes() {
                let key = format!("{prefix}.{name}");
                let v = st.tensor(&key).map_err(|_| {
                    file_err(optimizer.display(), format!("tensor `{key}` is missing"))
                })?;
                if v.dtype() != safetensors::Dtype::F32 {
                    return Err(file_err(
                        optimizer.display(),
                        format!("tensor `{key}` is not F32"),
                    ));
                }
                tensors.push(NamedTensor {
                    name,
                    shape: v.shape().to_vec(),
                    data: bytemuck::pod_collect_to_vec(v.data()),
                });
            }
            let ck = Checkpoint::from_tensors(&optimizer.display().to_string(), &tensors)?.as_f32();
            Ok(Expert::load(&ctx, &ck, heads, eps)?)
        };
        self.optimizer.m = load("m")?;
        self.optimizer.v = load("v")?;
        if let Some(tt) = &self.optimizer.text {
            for (prefix, e) in [("m", &tt.m), ("v", &tt.v)] {
                for p in e.params() {
                    let mut data = Vec::with_capacity(p.tensor.len());
                    for name in &p.names {
                        let key = format!("{prefix}.text_encoder.{name}");
                        let v = st.tensor(&key).map_err(|_| {
                            file_err(optimizer.display(), format!("tensor `{key}` is missing"))
                        })?;
                        data.extend(bytemuck::pod_collect_to_vec::<u8, f32>(v.data()));
                    }
                    if data.len() != p.tensor.len() {
                        return Err(file_err(
                            optimizer.display(),
                            format!(
                                "`{prefix}.text_encoder.{}` has {} values, expected {}",
                                p.names[0],
                                data.len(),
                                p.tensor.len()
                            ),
                        ));
                    }
                    ctx.write_f32(p.tensor, &data)?;
                }
            }
        }
        if let Some(vt) = &self.optimizer.vision {
            for (prefix, e) in [("m", &vt.m), ("v", &vt.v)] {
                for p in e.params() {
                    let key = format!("{prefix}.vision_encoder.{}", p.names.join("+"));
                    let v = st.tensor(&key).map_err(|_| {
                        file_err(optimizer.display(), format!("tensor `{key}` is missing"))
                    })?;
                    if v.dtype() != safetensors::Dtype::F32 || v.shape() != [p.tensor.len()] {
                        return Err(file_err(
                            optimizer.display(),
                            format!("tensor `{key}` is not F32 [{}]", p.tensor.len()),
                        ));
                    }
                    ctx.write_f32(p.tensor, &bytemuck::pod_collect_to_vec::<u8, f32>(v.data()))?;
                }
            }
        }
        self.step = step;
        Ok(())
    }
}
