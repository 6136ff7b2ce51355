//! ParaVLA and GSR model layer on `engine`. Today it holds the `Policy` interface the evaluator
//! drives; T5, DINOv2, the flow-matching expert and checkpoints are the next issues.

pub mod policy;

pub use policy::{Action, Frames, Observation, Policy, PolicyError};
