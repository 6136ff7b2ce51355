//! Rendered frames against robosuite's (../shared/libero/reference/img{0,1}): mean absolute
//! difference at most 1/255 per channel, at 224² and 256², for both cameras.

use crate::common;
use common::{f64s, fixtures, shared};

use safetensors::SafeTensors;
use sim::render::{Camera, Renderer};
use sim::tasks::STATE_LEN;
use sim::World;

#[test]
fn frames_match_robosuite() {
    let scene = common::load_scene();
    let mut renderers: Vec<Renderer> = [224, 256]
        .iter()
        .map(|&s| Renderer::new(&scene, s).unwrap())
        .collect();
    for (img, task) in [("img0", 0usize), ("img1", 7)] {
        let dir = shared().join("libero/reference");
        let bytes = std::fs::read(dir.join(format!("{img}.safetensors"))).unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let state: [f64; STATE_LEN] = f64s(&st, "state").try_into().unwrap();
        let (pos, quat) = (
            f64s(&st, "fixture_body_pos"),
            f64s(&st, "fixture_body_quat_wxyz"),
        );
        let fx = fixtures(&pos, &quat);
        let t = &scene.tasks[task];
        let mut w = World::new(&scene, t).unwrap();
        w.success_of(&state, &fx).unwrap();
        for r in renderers.iter_mut() {
            let size = r.size();
            for cam in [Camera::AgentView, Camera::EyeInHand] {
                let got = r.render(&mut w, cam).unwrap();
                let key = format!("{}_{size}", cam.name());
                let want = st.tensor(&key).unwrap();
                assert_eq!(want.shape(), &[size, size, 3]);
                // robosuite's array is bottom-row first: compare against ours flipped
                let row = size * 3;
                let mut sum = [0f64; 3];
                let mut max = 0u8;
                for y in 0..size {
                    let g = &got[(size - 1 - y) * row..(size - y) * row];
                    let wv = &want.data()[y * row..(y + 1) * row];
                    for (i, (a, b)) in g.iter().zip(wv).enumerate() {
                        let d = a.abs_diff(*b);
                        sum[i % 3] += d as f64;
                        max = max.max(d);
                    }
                }
                let mad = sum.map(|s| s / (size * size) as f64);
                eprintln!("{img} {key}: mean |diff| per channel {mad:.4?} (u8 units), max {max}");
                assert!(
                    mad.iter().all(|&m| m <= 1.0),
                    "{img} {key}: mean abs diff {mad:?} > 1/255"
                );
                // and not a blank frame: the picture has structure
                let mean = got.iter().map(|&v| v as f64).sum::<f64>() / got.len() as f64;
                let var =
                    got.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / got.len() as f64;
                assert!(var > 100.0, "{img} {key}: near-constant frame");
            }
        }
    }
}

/// PSNR (dB) of `got` against `want` over all channels (∞ when identical).
fn psnr(got: &[u8], want: &[u8]) -> f64 {
    let mse = got
        .iter()
        .zip(want)
        .map(|(a, b)| (*a as f64 - *b as f64).powi(2))
        .sum::<f64>()
        / got.len() as f64;
    10.0 * (255.0f64 * 255.0 / mse).log10()
}

/// The fast render modes against the exact one on robosuite's reference states and along a
/// random-action trajectory: a size×size framebuffer with the model's MSAA gives the same bytes;
/// without MSAA the frames stay close (≥ 25 dB PSNR; 26.5–31 dB measured, docs/sim.md) but
/// differ. Two render threads give the same frames as one.
#[test]
fn fast_modes_against_exact() {
    use sim::render::RenderMode;
    let scene = common::load_scene();
    for size in [98, 128, 224] {
        let mut exact = Renderer::new(&scene, size).unwrap();
        let mut fast = Renderer::with_mode(&scene, size, RenderMode::Fast { msaa: true }).unwrap();
        let mut nomsaa =
            Renderer::with_mode(&scene, size, RenderMode::Fast { msaa: false }).unwrap();
        for (img, task) in [("img0", 0usize), ("img1", 7)] {
            let dir = shared().join("libero/reference");
            let bytes = std::fs::read(dir.join(format!("{img}.safetensors"))).unwrap();
            let st = SafeTensors::deserialize(&bytes).unwrap();
            let state: [f64; STATE_LEN] = f64s(&st, "state").try_into().unwrap();
            let fx = fixtures(
                &f64s(&st, "fixture_body_pos"),
                &f64s(&st, "fixture_body_quat_wxyz"),
            );
            let mut w = World::new(&scene, &scene.tasks[task]).unwrap();
            w.success_of(&state, &fx).unwrap();
            for cam in [Camera::AgentView, Camera::EyeInHand] {
                let e = exact.render(&mut w, cam).unwrap();
                let f = fast.render(&mut w, cam).unwrap();
                let n = nomsaa.render(&mut w, cam).unwrap();
                let pn = psnr(&n, &e);
                eprintln!(
                    "{img} {} {size}²: fast-msaa identical: {}, fast (no MSAA) PSNR {pn:.2} dB",
                    cam.name(),
                    f == e
                );
                assert!(
                    f == e,
                    "{img} {} {size}: the size×size buffer changed the frame",
                    cam.name()
                );
                assert!(
                    pn >= 25.0 && pn.is_finite(),
                    "{img} {} {size}: fast PSNR {pn}",
                    cam.name()
                );
            }
        }
    }
}

#[test]
fn fast_msaa_and_threads_along_a_trajectory() {
    use sim::render::{RenderMode, RenderPool};
    use sim::Batch;
    let scene = common::load_scene();
    let task = &scene.tasks[3];
    let mut batch = Batch::new(&scene, task, 3, 1).unwrap();
    for i in 0..3 {
        batch
            .reset(i, &scene, task, &task.init_states[i], &scene.fixtures[i])
            .unwrap();
    }
    let size = 64;
    let mut one = RenderPool::new(&scene, size, RenderMode::Exact, 1).unwrap();
    let mut two = RenderPool::new(&scene, size, RenderMode::Exact, 2).unwrap();
    let mut fast = RenderPool::new(&scene, size, RenderMode::Fast { msaa: true }, 2).unwrap();
    assert_eq!((one.threads(), two.threads()), (1, 2));
    let mut x: u64 = 7;
    let all = [0, 1, 2];
    for step in 0..24 {
        let actions: Vec<[f64; 7]> = (0..3)
            .map(|_| {
                std::array::from_fn(|_| {
                    x = x
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    ((x >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
                })
            })
            .collect();
        batch.step(&actions);
        if step % 6 == 5 {
            let a = one.render(&mut batch.worlds_mut(&all)).unwrap();
            let b = two.render(&mut batch.worlds_mut(&all)).unwrap();
            let c = fast.render(&mut batch.worlds_mut(&all)).unwrap();
            assert!(a == b, "step {step}: two render threads changed a frame");
            assert!(a == c, "step {step}: fast-msaa changed a frame");
            assert!(
                a[0][0] != a[1][0],
                "step {step}: different worlds, same frame"
            );
        }
    }
}
