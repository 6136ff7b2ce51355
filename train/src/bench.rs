//! `paravla bench train`: the trainable part (the expert and its projections) on random frozen
//! features of the real shapes, one optimiser step split into forward, backward and update
//! (three recordings of the same batch: forward; forward + backward; the whole step), with
//! the dispatches and submits of a step. Wall clock from submit to read-back. With
//! `vision_blocks` the last blocks of a random DINOv2 train with the expert, as `train` does
//! with `vision_blocks` in its train.toml: the samples' features are then those blocks' input,
//! and forward and backward include them.

use std::time::Instant;

use engine::{Context, Tensor};
use models::checkpoint::Checkpoint;
use models::dinov2::{Dinov2, Dinov2Config};
use models::dinov2_train::{Dinov2Tape, Dinov2Trainable};
use models::expert::{Expert, ExpertConfig, Sample, TrainBatch};
use serde::Serialize;

use crate::config::OptimizerConfig;
use crate::error::Result;
use crate::trainer::{Optimizer, VisionStep, VisionTraining};

/// Visual tokens of one sample: DINOv2's CLS and patches on both cameras of `image_size`².
pub fn visual_tokens(image_size: usize) -> usize {
    2 * (1 + (image_size / 14) * (image_size / 14))
}

#[derive(Clone, Debug, Serialize)]
pub struct TrainRow {
    pub batch: usize,
    pub ms_per_step: f64,
    pub forward_ms: f64,
    pub backward_ms: f64,
    pub update_ms: f64,
    pub samples_per_s: f64,
    pub dispatches: u32,
    pub submits: u32,
    /// Per kernel GPU time of one more optimiser step (with `profile`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub profile: Option<Vec<models::bench::KernelTime>>,
}

pub struct TrainBench {
    pub config: ExpertConfig,
    expert: Expert,
    optimizer: Optimizer,
    /// The DINOv2 whose last blocks train (the optimiser holds their copies), if any.
    vision: Option<Dinov2>,
    pub text_tokens: usize,
    pub visual_tokens: usize,
    pub repeat: usize,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn timed(
    ctx: &Context,
    label: &str,
    f: impl FnOnce(&mut engine::Recorder) -> Result<Tensor>,
) -> Result<(f64, u32)> {
    let mut rec = ctx.recorder(label);
    let out = f(&mut rec)?;
    let r = rec.read(&out);
    let n = rec.dispatches();
    let t = Instant::now();
    rec.submit();
    r.wait()?;
    Ok((t.elapsed().as_secs_f64(), n))
}

impl TrainBench {
    pub fn new(
        ctx: &Context,
        config: ExpertConfig,
        text_tokens: usize,
        visual_tokens: usize,
        repeat: usize,
    ) -> Result<TrainBench> {
        let tensors = models::random::expert_tensors(&config, 3, 0.02, 0.02);
        let ck = Checkpoint::from_tensors("random expert", &tensors)?.as_f32();
        let expert = Expert::load(ctx, &ck, config.heads, config.eps)?;
        let optimizer = Optimizer::new(&expert, &OptimizerConfig::default(), 0)?;
        Ok(TrainBench {
            config,
            expert,
            optimizer,
            vision: None,
            text_tokens,
            visual_tokens,
            repeat: repeat.max(1),
        })
    }

    /// Trains the last `blocks` blocks of a random DINOv2 of `dinov2` (its width the expert's
    /// `vis_dim`) with the expert, at the expert's learning rate.
    pub fn with_vision(
        mut self,
        ctx: &Context,
        dinov2: Dinov2Config,
        blocks: usize,
    ) -> Result<TrainBench> {
        if dinov2.hidden != self.config.vis_dim {
            return Err(crate::error::invalid(format!(
                "a DINOv2 {} wide for an expert reading {} visual features",
                dinov2.hidden, self.config.vis_dim
            )));
        }
        let encoder = models::random::dinov2(ctx, dinov2, 5)?;
        let model = Dinov2Trainable::new(&encoder, blocks, false)?;
        self.optimizer.vision = Some(VisionTraining {
            grads: model.zeros_like()?,
            m: model.zeros_like()?,
            v: model.zeros_like()?,
            model,
            blocks_lr_scale: 1.0,
            patch_lr_scale: 1.0,
        });
        self.vision = Some(encoder);
        Ok(self)
    }

    /// The trained DINOv2 blocks' forward into `batch`'s visual features, its tape and tokens
    /// per camera (as `Optimizer::record_step_with` does).
    fn vision_forward(
        &self,
        rec: &mut engine::Recorder,
        batch: &mut TrainBatch,
    ) -> Result<Option<(Dinov2Tape, usize)>> {
        let (Some(encoder), Some(vt)) = (&self.vision, &self.optimizer.vision) else {
            return Ok(None);
        };
        let c = &self.config;
        let (nb, nv) = (batch.batch, batch.vis.shape()[1]);
        let input = batch
            .vis
            .reshape(&[c.cameras * nb, nv / c.cameras, c.vis_dim])?;
        let (y, tape) = vt.model.forward_train(rec, encoder, &input)?;
        let t = y.shape()[1];
        batch.set_vis(y.reshape(&[nb, c.cameras * t, c.vis_dim])?)?;
        Ok(Some((tape, t)))
    }

    /// One batch of `b` samples with random features, every text of `text_tokens` tokens.
    fn batch(&self, b: usize) -> Vec<(Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>, f64)> {
        let c = &self.config;
        let ca = c.chunk * c.action_dim;
        (0..b)
            .map(|i| {
                let r =
                    |stream: u64, n: usize| engine::rng::normal(11, stream * 1000 + i as u64, 0, n);
                let l = self.text_tokens;
                (
                    r(1, self.visual_tokens * c.vis_dim),
                    r(2, l * c.txt_dim),
                    r(3, c.state_dim),
                    r(4, ca),
                    r(5, ca),
                    (i as f64 + 0.5) / b as f64,
                )
            })
            .collect()
    }

    /// [`TrainBench::step_profiled`] without the profile.
    pub fn step(&self, ctx: &Context, b: usize) -> Result<TrainRow> {
        self.step_profiled(ctx, b, false)
    }

    /// The step's timings; with `profile` one more whole step recorded with GPU timestamps
    /// after every dispatch, its time per kernel in the row.
    pub fn step_profiled(&self, ctx: &Context, b: usize, profile: bool) -> Result<TrainRow> {
        let data = self.batch(b);
        let pad = vec![false; self.config.chunk];
        let samples: Vec<Sample<'_>> = data
            .iter()
            .map(|(vis, text, state, actions, noise, t)| Sample {
                vis,
                text,
                state,
                actions,
                noise,
                t: *t,
                pad: &pad,
            })
            .collect();
        let (e, o) = (&self.expert, &self.optimizer);
        let c = &self.config;
        let (mut fwd, mut both, mut all, mut disp) = (vec![], vec![], vec![], 0);
        // one untimed step first: pipelines compile, the pool fills
        let vision = self.vision.as_ref().map(|encoder| VisionStep {
            encoder,
            pixels: None,
        });
        for k in 0..=self.repeat {
            let (f, _) = timed(ctx, "bench forward", |rec| {
                let mut batch = TrainBatch::new(ctx, c, &samples)?;
                self.vision_forward(rec, &mut batch)?;
                Ok(e.forward_train(rec, &batch)?.loss)
            })?;
            let (fb, _) = timed(ctx, "bench forward+backward", |rec| {
                let mut batch = TrainBatch::new(ctx, c, &samples)?;
                o.grads.zero(rec)?;
                let tape = self.vision_forward(rec, &mut batch)?;
                let (loss, _, dvis) = e.loss_and_grads_with_inputs(rec, &batch, &o.grads)?;
                if let (Some((tape, t)), Some(encoder), Some(vt)) = (tape, &self.vision, &o.vision)
                {
                    vt.grads.zero(rec)?;
                    let dvis = dvis.reshape(&[c.cameras * samples.len(), t, c.vis_dim])?;
                    vt.model.backward(rec, encoder, tape, &dvis, &vt.grads)?;
                }
                Ok(loss)
            })?;
            let (s, n) = timed(ctx, "bench step", |rec| {
                Ok(
                    o.record_step_with(rec, e, &samples, &[], vision.as_ref(), 1e-9, k as u64 + 1)?
                        .0,
                )
            })?;
            if k > 0 {
                fwd.push(f);
                both.push(fb);
                all.push(s);
                disp = n;
            }
        }
        let (f, fb, s) = (median(fwd), median(both), median(all));
        let mut kernels = None;
        if profile {
            let mut rec = ctx.recorder("bench step profiled");
            if rec.enable_profile() {
                let out = o
                    .record_step_with(
                        &mut rec,
                        e,
                        &samples,
                        &[],
                        vision.as_ref(),
                        1e-9,
                        self.repeat as u64 + 2,
                    )?
                    .0;
                let r = rec.read(&out);
                let (_, p) = rec.submit_profiled();
                r.wait()?;
                kernels = p.as_ref().map(models::bench::kernel_times);
            }
        }
        Ok(TrainRow {
            batch: b,
            ms_per_step: s * 1e3,
            forward_ms: f * 1e3,
            backward_ms: (fb - f).max(0.0) * 1e3,
            update_ms: (s - fb).max(0.0) * 1e3,
            samples_per_s: b as f64 / s,
            dispatches: disp,
            submits: 1,
            profile: kernels,
        })
    }
}
