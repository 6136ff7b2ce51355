//! LIBERO-Goal on MuJoCo 3.17 without Python: the scene (vendored MJCF, assets from a folder),
//! robosuite's OSC_POSE controller with LIBERO's parameters and quirks, the 10 tasks with their
//! init states, openpi fixture poses and success predicates, and batched worlds.
//! Described in docs/sim.md; the tests check it against robosuite's references
//! (../shared/libero/reference).

pub mod batch;
pub mod bench;
pub mod controller;
pub mod error;
mod mj;
pub mod observe;
pub mod predicates;
pub mod render;
pub mod sample;
pub mod scene;
pub mod tasks;
pub mod world;

pub use batch::Batch;
pub use controller::OscController;
pub use error::{Error, Result};
pub use observe::{Observer, PolicyFrames, WorldObservation};
pub use scene::{EpisodeStart, Scene};
pub use tasks::{FixturePoses, Task};
pub use world::{Obs8, ReplayRow, StepOutput, World, WAIT_ACTION};

/// What results files record as the simulator: the physics library and this scene's build.
pub const SIMULATOR: &str = "MuJoCo 3.17.0; LIBERO-Goal scene of robosuite 1.4.1 (paravla-sim)";
