#![allow(dead_code)]
use std::sync::OnceLock;

use engine::{Context, ContextOptions, Tensor};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// One context per test binary (device creation is the slow part on lavapipe).
pub fn ctx() -> &'static Context {
    static CTX: OnceLock<Context> = OnceLock::new();
    CTX.get_or_init(|| {
        Context::new(&ContextOptions::default())
            .expect("a wgpu adapter (install mesa-vulkan-drivers)")
    })
}

pub fn rng(seed: u64) -> StdRng {
    StdRng::seed_from_u64(seed)
}

/// Uniform in [-scale, scale): never zeros.
pub fn rand_vec(r: &mut StdRng, n: usize, scale: f32) -> Vec<f32> {
    (0..n).map(|_| r.random_range(-scale..scale)).collect()
}

/// An f32 tensor filled with NaN, so an unwritten output cannot pass.
pub fn poisoned(shape: &[usize]) -> Tensor {
    let n: usize = shape.iter().product();
    ctx().upload_f32(shape, &vec![f32::NAN; n]).unwrap()
}

/// max |got − want| ≤ tol · max(|want|, tiny), and no NaN anywhere.
pub fn assert_close(got: &[f32], want: &[f32], tol: f32, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-30);
    let mut worst = (0usize, 0f32);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(!g.is_nan(), "{what}: NaN at {i} (output not written?)");
        let e = (g - w).abs();
        if e > worst.1 {
            worst = (i, e);
        }
    }
    let rel = worst.1 / scale;
    assert!(rel <= tol, "{what}: max error {:.3e} relative to max |ref| {scale:.3e} = {rel:.3e} > {tol:.1e} at {} (got {}, want {})", worst.1, worst.0, got[worst.0], want[worst.0]);
}

pub fn read(t: &Tensor) -> Vec<f32> {
    ctx().read_f32(t).unwrap()
}
