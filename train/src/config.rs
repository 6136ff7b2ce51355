//! The training configuration (`train.toml`, saved in the run folder): the recipe of lerobot's
//! SmolVLA/pi0 trainer by default (docs/training.md), every field overridable.

use serde::{Deserialize, Serialize};

use crate::error::{invalid, Result};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Seeds the data order, the flow noise and the flow times (counter-based: by seed and step).
    pub seed: u64,
    /// Optimiser steps.
    pub steps: u64,
    /// Samples per optimiser step.
    pub batch: usize,
    /// Samples per recorded micro-batch; gradients accumulate over the micro-batches of a step
    /// (0: the whole batch at once).
    pub micro_batch: usize,
    /// A checkpoint (weights, optimiser state, data position) every this many steps.
    pub save_every: u64,
    /// Train the policy's text encoder (a BERT folder) with the expert, the instruction's
    /// features recomputed every step instead of cached (the control of docs/reproduction.md:
    /// a text tower trained from scratch). False: the text encoder is frozen.
    pub train_text_encoder: bool,
    /// SmolVLA checkpoints: whose loss, `lerobot-0.4.4` (the mean over every padded action
    /// dim, nothing masked) or `lerobot-0.6.1` (padded steps and dims left out)
    /// (docs/models/smolvla.md). ParaVLA declares its own (docs/training.md, "The loss").
    pub smolvla_loss: String,
    /// ParaVLA: train DINOv2's last this many blocks with the expert (the seed trains the last
    /// four of DINOv2-L); 0: the vision encoder is frozen. The input of the first trained block
    /// is what is computed once (and cached) per frame.
    pub vision_blocks: usize,
    /// ParaVLA: train DINOv2's patch embedding too; the gradient then runs back through the
    /// frozen blocks and every step encodes its frames (nothing visual is cached).
    pub train_patch_embed: bool,
    /// Learning-rate multipliers of the trained DINOv2 blocks and of the patch embedding.
    pub vision_lr_scale: f64,
    pub patch_lr_scale: f64,
    pub optimizer: OptimizerConfig,
    pub schedule: ScheduleConfig,
    pub flow: FlowConfig,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OptimizerConfig {
    /// Peak learning rate.
    pub lr: f64,
    pub betas: [f32; 2],
    pub eps: f32,
    pub weight_decay: f32,
    /// Global-norm gradient clipping threshold.
    pub clip_norm: f32,
}

/// Linear warmup then cosine decay (lerobot's `cosine_decay_with_warmup`): both lengths are
/// scaled by `steps / decay_steps` when training is shorter than the decay.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScheduleConfig {
    pub warmup_steps: u64,
    pub decay_steps: u64,
    pub decay_lr: f64,
}

/// Flow times `t = offset + scale · Beta(alpha, beta)`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FlowConfig {
    pub time_alpha: f64,
    pub time_beta: f64,
    pub time_scale: f64,
    pub time_offset: f64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            seed: 0,
            steps: 30_000,
            batch: 32,
            micro_batch: 0,
            save_every: 1_000,
            train_text_encoder: false,
            smolvla_loss: "lerobot-0.4.4".into(),
            vision_blocks: 0,
            train_patch_embed: false,
            vision_lr_scale: 0.1,
            patch_lr_scale: 0.1,
            optimizer: OptimizerConfig::default(),
            schedule: ScheduleConfig::default(),
            flow: FlowConfig::default(),
        }
    }
}

impl Default for OptimizerConfig {
    fn default() -> Self {
        OptimizerConfig {
            lr: 1e-4,
            betas: [0.9, 0.95],
            eps: 1e-8,
            weight_decay: 1e-10,
            clip_norm: 10.0,
        }
    }
}

impl Default for ScheduleConfig {
    fn default() -> Self {
        ScheduleConfig {
            warmup_steps: 1_000,
            decay_steps: 30_000,
            decay_lr: 2.5e-6,
        }
    }
}

impl Default for FlowConfig {
    fn default() -> Self {
        FlowConfig {
            time_alpha: 1.5,
            time_beta: 1.0,
            time_scale: 0.999,
            time_offset: 0.001,
        }
    }
}

/// Samples per recorded micro-batch of a step of `n` samples (`micro_batch` 0: the whole step).
pub fn micro_batch_size(micro_batch: usize, n: usize) -> usize {
    match micro_batch {
        0 => n,
        m => m,
    }
    .max(1)
}

impl TrainConfig {
    /// Whether any part of the vision encoder trains.
    pub fn trains_vision(&self) -> bool {
        self.vision_blocks > 0 || self.train_patch_embed
    }

    /// Reads a `train.toml` (every field optional; unknown fields are errors naming the key).
    pub fn from_toml(text: &str, file: &str) -> Result<TrainConfig> {
        let c: TrainConfig = toml::from_str(text).map_err(|e| invalid(format!("{file}: {e}")))?;
        c.validate(file)?;
        Ok(c)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a config serialises")
    }

    pub fn validate(&self, file: &str) -> Result<()> {
        let bad = |m: String| Err(invalid(format!("{file}: {m}")));
        if self.batch == 0 || self.steps == 0 {
            return bad(format!(
                "batch ({}) and steps ({}) must be ≥ 1",
                self.batch, self.steps
            ));
        }
        if self.micro_batch > self.batch {
            return bad(format!(
                "micro_batch {} exceeds batch {}",
                self.micro_batch, self.batch
            ));
        }
        if models::smolvla::train::LossConvention::parse(&self.smolvla_loss).is_none() {
            return bad(format!(
                "smolvla_loss {:?} is not lerobot-0.4.4 or lerobot-0.6.1",
                self.smolvla_loss
            ));
        }
        if !(self.vision_lr_scale > 0.0 && self.patch_lr_scale > 0.0) {
            return bad(format!(
                "vision_lr_scale {} and patch_lr_scale {} must be > 0",
                self.vision_lr_scale, self.patch_lr_scale
            ));
        }
        let f = &self.flow;
        if f.time_beta != 1.0 || !(f.time_alpha > 0.0) {
            return bad(format!(
                "flow.time_beta = {} / time_alpha = {}: flow times are drawn from Beta(alpha, 1) (alpha > 0) by inversion",
                f.time_beta, f.time_alpha
            ));
        }
        if !(f.time_offset >= 0.0 && f.time_scale > 0.0 && f.time_offset + f.time_scale <= 1.0) {
            return bad(format!(
                "flow times offset {} + scale {} must stay in [0, 1]",
                f.time_offset, f.time_scale
            ));
        }
        let o = &self.optimizer;
        if !(o.lr > 0.0)
            || !(o.clip_norm > 0.0)
            || !(0.0..1.0).contains(&o.betas[0])
            || !(0.0..1.0).contains(&o.betas[1])
        {
            return bad("optimizer: lr and clip_norm must be > 0, betas in [0, 1)".into());
        }
        if self.schedule.decay_steps == 0 || self.schedule.warmup_steps > self.schedule.decay_steps
        {
            return bad("schedule: 0 < warmup_steps ≤ decay_steps".into());
        }
        Ok(())
    }
}
