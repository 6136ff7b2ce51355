#![allow(dead_code)]
//! Helpers shared by the simulator's reference tests.

use sim::tasks::{BodyPose, FixturePoses};
use sim::Scene;

#[allow(unused_imports)]
pub use testkit::shared;
#[allow(unused_imports)]
pub use testkit::st::f64s;

/// The scene with assets from `PARAVLA_LIBERO_ASSETS`, else ../shared's copy.
pub fn load_scene() -> Scene {
    Scene::load(&testkit::libero_assets()).expect("LIBERO assets (set PARAVLA_LIBERO_ASSETS)")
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
