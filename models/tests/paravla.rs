//! The whole ParaVLA policy on a tiny random checkpoint written by `paravla::init`: submits per
//! control step, reproducible noise, batch independence, temporal ensembling, clear errors.

use std::path::PathBuf;

use engine::DType;
use models::paravla::{self, InitOptions, ParaVla, Preset};
use models::{Frames, Observation, Policy};

use testkit::ctx;

fn tiny_checkpoint(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("paravla-policy-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    paravla::init(
        &dir,
        &InitOptions {
            image_size: 224,
            preset: Preset::Tiny,
            seed: 5,
            text_encoder: None,
            dinov2: None,
            tokenizer: Some(testkit::fixtures().join("tokenizer/tokenizer.json")),
            text_scratch: None,
            dtype: DType::F32,
            ada_std: 0.2,
        },
    )
    .unwrap();
    dir
}

fn frame(seed: u64) -> Vec<u8> {
    engine::rng::normal(seed, 3, 0, 224 * 224 * 3)
        .iter()
        .map(|v| (128.0 + 60.0 * v).clamp(0.0, 255.0) as u8)
        .collect()
}

fn obs(env: usize, seed: u64, step: u64, text: &str) -> Observation {
    Observation {
        env,
        episode_seed: seed,
        step,
        task_id: 0,
        instruction: text.into(),
        state: [0.1, -0.2, 1.0, 3.0, 0.1, -0.1, 0.04, -0.04].map(|v| v + env as f64 * 0.01),
        frames: Some(Frames {
            size: 224,
            agentview: frame(seed * 2 + step),
            wrist: frame(seed * 2 + step + 1),
        }),
        privileged: None,
    }
}

const TEXTS: [&str; 3] = [
    "put the bowl on the plate",
    "open the middle drawer of the cabinet",
    "put the wine bottle on top of the cabinet",
];

#[test]
fn one_submit_per_control_step_and_reproducible_chunks() {
    let dir = tiny_checkpoint("submits");
    let mut p = ParaVla::load(ctx(), &dir).unwrap();
    let batch: Vec<Observation> = (0..8)
        .map(|e| obs(e, 100 + e as u64, 0, TEXTS[e % 3]))
        .collect();
    let a = p.chunks(&batch).unwrap();
    assert_eq!(p.last_submits, 2, "text encoding + one control step");
    println!("dispatches per control step: {}", p.last_dispatches);
    assert_eq!((a.len(), a[0].len(), a[0][0].len()), (8, 16, 7));
    let b = p.chunks(&batch).unwrap();
    assert_eq!(p.last_submits, 1, "cached text: one submit");
    assert_eq!(a, b, "same seeds, same chunks");
    // a fresh process-equivalent (new policy) gives the same bits
    let mut q = ParaVla::load(ctx(), &dir).unwrap();
    assert_eq!(q.chunks(&batch).unwrap(), a);
    // environment 5 alone equals environment 5 inside the batch of 8
    let alone = q.chunks(&batch[5..6]).unwrap();
    assert_eq!(alone[0], a[5]);
    // the noise depends on (episode seed, step): a different step changes the chunk
    let later = q.chunks(&[obs(5, 105, 8, TEXTS[2])]).unwrap();
    assert_ne!(later[0], a[5]);
    // chunks differ between environments (frames, states and texts reach the actions)
    assert_ne!(a[0], a[3]);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn executed_actions_are_temporally_ensembled() {
    let dir = tiny_checkpoint("te");
    let mut p = ParaVla::load(ctx(), &dir).unwrap();
    let c0 = p.chunks(&[obs(0, 9, 0, TEXTS[0])]).unwrap().remove(0);
    let c1 = p.chunks(&[obs(0, 9, 8, TEXTS[0])]).unwrap().remove(0);
    p.reset(0, "episode");
    let first = p.act(&[obs(0, 9, 0, TEXTS[0])]).unwrap().remove(0);
    let second = p.act(&[obs(0, 9, 8, TEXTS[0])]).unwrap().remove(0);
    assert_eq!(first.len(), 8);
    let w_old = 1.0 / (1.0 + (-0.9f64).exp()); // 0.71095, ACT oldest-first
    for k in 0..8 {
        for j in 0..7 {
            assert_eq!(first[k][j], c0[k][j]);
            let want = w_old * c0[8 + k][j] + (1.0 - w_old) * c1[k][j];
            assert!((second[k][j] - want).abs() < 1e-12, "step {k} dim {j}");
        }
    }
    // a reset forgets the previous chunk
    p.reset(0, "next");
    let again = p.act(&[obs(0, 9, 8, TEXTS[0])]).unwrap().remove(0);
    assert_eq!(again[0].to_vec(), c1[0]);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_inputs_are_named() {
    let dir = tiny_checkpoint("errors");
    let mut p = ParaVla::load(ctx(), &dir).unwrap();
    let mut o = obs(3, 1, 0, TEXTS[0]);
    o.frames = None;
    let e = p.act(&[o]).unwrap_err().to_string();
    assert!(e.contains("environment 3") && e.contains("frames"), "{e}");
    let mut o = obs(0, 1, 0, TEXTS[0]);
    o.frames.as_mut().unwrap().size = 256;
    assert!(p.act(&[o]).unwrap_err().to_string().contains("256"));
    let e = p.act(&[obs(0, 1, 0, "  ")]).unwrap_err().to_string();
    assert!(e.contains("empty"), "{e}");
    // a config naming another model type
    let cfg = dir.join("config.json");
    let text = std::fs::read_to_string(&cfg).unwrap();
    std::fs::write(&cfg, text.replace("\"paravla\"", "\"smolvla\"")).unwrap();
    let e = ParaVla::load(ctx(), &dir).err().unwrap().to_string();
    assert!(e.contains("config.json") && e.contains("model_type"), "{e}");
    // init refuses to overwrite
    let e = paravla::init(
        &dir,
        &InitOptions {
            image_size: 224,
            preset: Preset::Tiny,
            seed: 1,
            text_encoder: None,
            dinov2: None,
            tokenizer: None,
            text_scratch: None,
            dtype: DType::F32,
            ada_std: 0.0,
        },
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("refusing"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The wording-subspace hook (`Policy::set_removal`, docs/probes.md): an instruction under a
/// removal of no directions goes through the host projection and comes back bit-identical; a
/// removal changes only the chunks of the instructions it names; the projection leaves no
/// component along the removed directions; features are read without removal; the removal's
/// identity is distinct, bad directions are named, and clearing restores the plain chunks.
#[test]
fn text_feature_removal_is_exact_and_scoped() {
    use std::collections::HashMap;
    use std::sync::Arc;
    let dir = tiny_checkpoint("removal");
    let mut p = ParaVla::load(ctx(), &dir).unwrap();
    let batch: Vec<Observation> = (0..3)
        .map(|e| obs(e, 200 + e as u64, 0, TEXTS[e]))
        .collect();
    let plain = p.chunks(&batch).unwrap();
    let plain_id = p.identity();
    assert_eq!(p.feature_points(), ["text"]);
    let texts: Vec<String> = TEXTS.iter().map(|s| s.to_string()).collect();
    let f = p.instruction_features("text", &texts).unwrap();
    let d = f[0].len();
    assert!(f.iter().all(|v| v.len() == d) && d > 2);

    // no directions: the host round trip changes no bit
    let none: HashMap<String, policy::Directions> =
        HashMap::from([(texts[0].clone(), Arc::new(Vec::new()))]);
    p.set_removal("text", none).unwrap();
    assert_eq!(p.chunks(&batch).unwrap(), plain);
    assert_ne!(
        p.identity(),
        plain_id,
        "a run under a removal is told apart"
    );

    // two orthonormal directions removed from instruction 1 only
    let mut u0 = vec![0.0; d];
    let mut u1 = vec![0.0; d];
    u0[0] = 0.6;
    u0[1] = 0.8;
    u1[2] = 1.0;
    let dirs = Arc::new(vec![u0.clone(), u1.clone()]);
    p.set_removal("text", HashMap::from([(texts[1].clone(), dirs.clone())]))
        .unwrap();
    let removed = p.chunks(&batch).unwrap();
    assert_eq!(removed[0], plain[0]);
    assert_eq!(removed[2], plain[2]);
    assert_ne!(removed[1], plain[1], "the removal reaches the action");
    // the same removal by hand on the token features: pooling commutes with the projection
    let mut tokens: Vec<f32> = p.text_features(TEXTS[1]).unwrap();
    policy::remove_directions_rows(&mut tokens, d, &dirs);
    let l = tokens.len() / d;
    for (j, u) in [(0usize, &u0), (2, &u1)] {
        let along: f64 = (0..d)
            .map(|i| u[i] * (0..l).map(|t| tokens[t * d + i] as f64).sum::<f64>() / l as f64)
            .sum();
        assert!(along.abs() < 1e-6, "direction {j} left {along}");
    }
    // features are what the model computes without removal, whatever is set
    assert_eq!(p.instruction_features("text", &texts).unwrap(), f);
    // bad input is named
    let e = p
        .set_removal(
            "text",
            HashMap::from([(texts[0].clone(), Arc::new(vec![vec![1.0; d + 1]]))]),
        )
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("direction 0") && e.contains(&format!("{}", d + 1)),
        "{e}"
    );
    assert!(p.set_removal("block0", HashMap::new()).is_err());
    // cleared: the plain chunks again
    p.set_removal("text", HashMap::new()).unwrap();
    assert_eq!(p.chunks(&batch).unwrap(), plain);
    assert_eq!(p.identity(), plain_id);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_gpu_defaults_give_the_same_policy() {
    // the whole policy on a GPU's choices (norms in the GEMMs, attention tiles, fused attention
    // sub-layers, subgroup reductions where the adapter has subgroups) and then also with f16
    // weight matrices, against the CPU adapters' choices:
    // the same chunks to f32 rounding (f16's bound with f16 matrices), fewer dispatches, the
    // same shapes through the T5/DINOv2/expert chain
    testkit::on_each_adapter(|| {
        let dir = tiny_checkpoint("gpu-defaults");
        let batch: Vec<Observation> = (0..3)
            .map(|e| obs(e, 300 + e as u64, 0, TEXTS[e]))
            .collect();
        let mut p = ParaVla::load(ctx(), &dir).unwrap();
        let want = p.chunks(&batch).unwrap();
        let n_ctx = p.last_dispatches;
        let gpu = testkit::fresh_ctx();
        gpu.set_norm_prologue(true);
        gpu.set_row_attention(false);
        gpu.set_fused_sublayers(true);
        let subgroups = gpu.set_subgroup_reductions(true);
        let mut f = ParaVla::load(&gpu, &dir).unwrap();
        let got = f.chunks(&batch).unwrap();
        let n_gpu = f.last_dispatches;
        gpu.set_half_weights(true);
        let mut h = ParaVla::load(&gpu, &dir).unwrap();
        let half = h.chunks(&batch).unwrap();
        let flat = |c: &Vec<Vec<Vec<f64>>>| -> Vec<f64> {
            c.iter().flatten().flatten().copied().collect()
        };
        let (w, g, hf) = (flat(&want), flat(&got), flat(&half));
        let scale = w.iter().fold(0f64, |m, v| m.max(v.abs()));
        let err = |a: &[f64]| {
            a.iter()
                .zip(&w)
                .fold(0f64, |m, (a, b)| m.max((a - b).abs()))
        };
        println!(
            "GPU defaults (subgroup reductions: {subgroups}): max |Δ| {:.2e}, with f16 matrices {:.2e}, of {scale:.3}; dispatches {n_gpu} vs {n_ctx}",
            err(&g),
            err(&hf)
        );
        assert!(err(&g) <= 1e-4 * scale, "GPU defaults: {}", err(&g));
        assert!(err(&hf) <= 2e-2 * scale, "f16 matrices: {}", err(&hf));
        if !ctx().fused_sublayers() {
            assert!(n_gpu < n_ctx, "{n_gpu} dispatches against {n_ctx}");
        }
    });
}
