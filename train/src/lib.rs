//! Training on the engine (docs/training.md): the ParaVLA expert and its projections learn by
//! flow matching on demonstrations, with the encoders frozen and their features computed once.
//!
//! - [`config`]: the recipe (`train.toml`), lerobot's SmolVLA/pi0 defaults;
//! - [`schedule`]: warmup and cosine decay of the learning rate;
//! - [`sampler`]: data order, flow noise and times from the seed and the step (resumable);
//! - [`dataset`]: samples and normalisation statistics from demonstration folders and LeRobot
//!   datasets;
//! - [`features`]: the frozen encoders' outputs, in memory or in an f16 cache on disk;
//! - [`trainer`]: one optimiser step in one submit (forward, backward, clip, AdamW);
//! - [`run`]: the resumable run folder behind `paravla train`;
//! - [`smolvla`]: the same for SmolVLA checkpoints (lerobot's train_expert_only);
//! - [`grad`]: `paravla train grad`, one batch's loss and gradients.

pub mod bench;
pub mod config;
pub mod dataset;
pub mod error;
pub mod features;
pub mod grad;
pub mod run;
pub mod sampler;
pub mod schedule;
pub mod smolvla;
pub mod trainer;

pub use config::TrainConfig;
pub use error::{Error, Result};
pub use trainer::{StepStats, Trainer};
