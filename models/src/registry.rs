//! Checkpoint folders as policies: the folder's `config.json` names its `model_type`, which
//! picks the model that loads it. [`register`] adds this to the policy factory every command
//! uses.

use std::path::Path;

use engine::{Context, ContextOptions};
use policy::{Factory, Policy, PolicyError};

use crate::error::{file_err, Result};
use crate::paravla::ParaVla;
use crate::smolvla::SmolVlaPolicy;

/// The model types a checkpoint folder may hold (ParaVLA's `model_type`; lerobot's `type`).
pub const MODEL_TYPES: &[&str] = &["paravla", "smolvla"];

/// The model type a checkpoint folder's config.json names (`model_type`, or lerobot's
/// `type`); None where it names none or cannot be read (the model's own loader then reports
/// the file and field).
pub fn model_type(dir: &Path) -> Option<String> {
    let json = std::fs::read_to_string(dir.join("config.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())?;
    json["model_type"]
        .as_str()
        .or_else(|| json["type"].as_str())
        .map(String::from)
}

/// Loads the policy a checkpoint folder holds.
pub fn load_policy(ctx: &Context, dir: &Path) -> Result<Box<dyn Policy>> {
    let cfg = dir.join("config.json");
    match model_type(dir).as_deref() {
        Some("paravla") | None => Ok(Box::new(ParaVla::load(ctx, dir)?)),
        Some("smolvla") => Ok(Box::new(SmolVlaPolicy::load(ctx, dir)?)),
        Some(other) => Err(file_err(
            cfg.display(),
            format!(
                "`model_type` {other:?} is not a model this build runs ({})",
                MODEL_TYPES.join(", ")
            ),
        )),
    }
}

/// Registers checkpoint folders with a policy factory; the GPU context is opened with
/// `device` when the first folder is loaded (built-in policies need none).
pub fn register(f: &mut Factory, device: ContextOptions) {
    f.folder(
        "a ParaVLA or SmolVLA (lerobot) checkpoint folder",
        Box::new(move |dir| {
            let ctx = Context::new(&device).map_err(PolicyError::new)?;
            load_policy(&ctx, Path::new(dir)).map_err(PolicyError::new)
        }),
    );
}
