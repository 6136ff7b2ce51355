//! ParaVLA and GSR models on `engine` (docs/models/): checkpoint loading, a layer vocabulary
//! ([`nn`]), the text encoders (T5, BERT) and their tokenizer, DINOv2 with GPU preprocessing, the
//! flow-matching action expert, ParaVLA as a [`policy::Policy`], random-initialised models for
//! benchmarks, and the model benchmarks.

pub mod bench;
pub mod bert;
pub mod bert_train;
pub mod checkpoint;
pub mod dinov2;
pub mod dinov2_train;
pub mod error;
pub mod expert;
pub mod flow;
pub mod nn;
pub mod paravla;
pub mod preprocess;
pub mod random;
pub mod registry;
pub mod resample;
pub mod smolvla;
pub mod t5;
pub mod text;
pub mod text_cache;
pub mod tokenizer;

pub use error::{Error, Result};
pub use policy::{Action, Frames, Observation, Policy, PolicyError};
pub use registry::{load_policy, register};
