#![allow(dead_code)]
//! Helpers shared by the simulator's reference tests.

use std::path::PathBuf;

use safetensors::SafeTensors;
use sim::tasks::{BodyPose, FixturePoses};
use sim::Scene;

/// ../shared (or `PARAVLA_SHARED`).
pub fn shared() -> PathBuf {
    std::env::var_os("PARAVLA_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared"))
}

/// The scene with assets from `PARAVLA_LIBERO_ASSETS`, else ../shared's copy.
pub fn load_scene() -> Scene {
    let assets = std::env::var_os(sim::scene::ASSETS_ENV)
        .map(PathBuf::from)
        .unwrap_or_else(|| shared().join("libero/scene/assets"));
    Scene::load(&assets).expect("LIBERO assets (set PARAVLA_LIBERO_ASSETS)")
}

pub fn f64s(st: &SafeTensors, name: &str) -> Vec<f64> {
    let t = st.tensor(name).unwrap_or_else(|_| panic!("tensor {name}"));
    assert_eq!(t.dtype(), safetensors::Dtype::F64, "{name}");
    t.data()
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

pub const FIXTURE_BODIES: [&str; 3] = [
    "wooden_cabinet_1_main",
    "flat_stove_1_main",
    "wine_rack_1_main",
];

/// Fixture poses from the reference files' (3, 3) positions and (3, 4) quaternions.
pub fn fixtures(pos: &[f64], quat: &[f64]) -> FixturePoses {
    FIXTURE_BODIES
        .iter()
        .enumerate()
        .map(|(i, b)| {
            (
                b.to_string(),
                BodyPose {
                    pos: pos[3 * i..3 * i + 3].try_into().unwrap(),
                    quat_wxyz: quat[4 * i..4 * i + 4].try_into().unwrap(),
                },
            )
        })
        .collect()
}
