//! ParaVLA and GSR model layer on `engine`: checkpoint loading, the T5 text encoder and its
//! tokenizer, and the `Policy` interface the evaluator drives. DINOv2, the flow-matching expert
//! and ParaVLA are the next issues.

pub mod checkpoint;
pub mod dinov2;
pub mod expert;
pub mod flow;
pub mod paravla;
pub mod preprocess;
pub mod registry;
pub mod resample;
pub mod t5;
pub mod text_cache;
pub mod tokenizer;

pub use policy::{Action, Frames, Observation, Policy, PolicyError};
pub use registry::{load_policy, register};
