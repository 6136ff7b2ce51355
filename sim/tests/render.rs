//! Rendered frames against robosuite's (../shared/libero/reference/img{0,1}): mean absolute
//! difference at most 1/255 per channel, at 224² and 256², for both cameras.

mod common;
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
