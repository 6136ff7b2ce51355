//! `paravla train` and `paravla train grad`: gradients against a JAX float64 implementation
//! written from docs/ (tests/reference/expert_grad.py), a tiny policy learning its recorded
//! demonstration, and a killed run resuming to the same records.

use crate::common;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use common::{cli, in_scene, ok, text, tmp};
use safetensors::SafeTensors;
use testkit::st::{self, Data};

fn tokenizer() -> String {
    testkit::fixtures()
        .join("tokenizer/tokenizer.json")
        .display()
        .to_string()
}

/// Python with the reference packages (scripts/setup_reference.sh, which scripts/test.sh runs).
fn reference_python(script: &str, args: &[&Path]) -> std::process::Output {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let site = root.join("third_party/reference-python");
    assert!(
        site.join("jax").is_dir(),
        "{} is missing: run scripts/setup_reference.sh",
        site.display()
    );
    std::process::Command::new("python3")
        .arg(root.join("tests/reference").join(script))
        .args(args)
        .env("PYTHONPATH", &site)
        .env("JAX_PLATFORMS", "cpu")
        .output()
        .expect("python3")
}

fn normal(seed: u64, n: usize) -> Vec<f32> {
    engine::rng::normal(seed, 5, 0, n)
}

#[test]
fn train_grad_matches_a_jax_float64_reference() {
    let d = tmp("grad");
    let policy = d.join("policy");
    ok(&cli().output(&[
        "init",
        "paravla",
        "--config",
        "tiny",
        "--out",
        policy.to_str().unwrap(),
        "--tokenizer",
        &tokenizer(),
        "--ada-std",
        "0.3",
        "--seed",
        "4",
    ]));
    // non-trivial normalisation statistics, so the reference checks their use too
    let model = policy.join("model.safetensors");
    let bytes = st::read(&model);
    let weights = SafeTensors::deserialize(&bytes).unwrap();
    let names: Vec<String> = weights.names().into_iter().map(str::to_string).collect();
    let mut tensors = Vec::new();
    for name in &names {
        let mut v = st::f32s(&weights, name);
        if name.starts_with("normalization.") {
            for (i, x) in v.iter_mut().enumerate() {
                *x = if name.ends_with(".std") {
                    0.5 + 0.1 * i as f32
                } else {
                    0.2 - 0.05 * i as f32
                };
            }
        }
        tensors.push((name.as_ref(), st::shape(&weights, name), Data::F32(v)));
    }
    let rewritten = d.join("model.safetensors");
    st::write(&rewritten, tensors, None);
    std::fs::rename(&rewritten, &model).unwrap();

    // three samples, 2 cameras × 5 visual tokens, text of 6, 2 and 4 tokens, padding at the
    // end of the second sample's chunk
    let (n, nv, dv, l, dt, s, c, a) = (3, 10, 48, 6, 64, 8, 16, 7);
    let lens = [6usize, 2, 4];
    let mut words = normal(1, n * l * dt);
    let mut mask = vec![0f32; n * l];
    for (i, len) in lens.iter().enumerate() {
        mask[i * l..i * l + len].fill(1.0);
        words[(i * l + len) * dt..(i + 1) * l * dt].fill(0.0);
    }
    let mut pad = vec![0f32; n * c];
    pad[c + 12..2 * c].fill(1.0);
    let batch = d.join("batch.safetensors");
    st::write(
        &batch,
        vec![
            ("vis", vec![n, nv, dv], Data::F32(normal(2, n * nv * dv))),
            ("text", vec![n, l, dt], Data::F32(words)),
            ("text_mask", vec![n, l], Data::F32(mask)),
            ("state", vec![n, s], Data::F32(normal(3, n * s))),
            ("actions", vec![n, c, a], Data::F32(normal(4, n * c * a))),
            ("noise", vec![n, c, a], Data::F32(normal(6, n * c * a))),
            ("t", vec![n], Data::F32(vec![0.1, 0.5, 0.93])),
            ("action_is_pad", vec![n, c], Data::F32(pad)),
        ],
        None,
    );
    let grads = d.join("grads.safetensors");
    let out = ok(&cli().output(&[
        "train",
        "grad",
        "--policy",
        policy.to_str().unwrap(),
        "--batch",
        batch.to_str().unwrap(),
        "--out",
        grads.to_str().unwrap(),
    ]));
    assert!(out.contains("gradients written"), "{out}");
    let r = reference_python("expert_grad.py", &[&policy, &batch, &grads]);
    println!("{}", text(&r));
    assert!(
        r.status.success(),
        "against the JAX reference:\n{}",
        text(&r)
    );

    // a batch that does not fit is named
    st::write(
        &batch,
        vec![("vis", vec![n, nv, dv], Data::F32(normal(2, n * nv * dv)))],
        None,
    );
    let err = cli().fails(&[
        "train",
        "grad",
        "--policy",
        policy.to_str().unwrap(),
        "--batch",
        batch.to_str().unwrap(),
        "--out",
        grads.to_str().unwrap(),
    ]);
    assert!(
        err.contains("batch.safetensors") && err.contains("`text`"),
        "{err}"
    );
}

/// `train grad` on a SmolVLA checkpoint (GSR on the tiny_b fixture) takes lerobot's batch
/// keys and gives lerobot's loss and gradients (`SmolVLAPolicy.forward(batch, noise, time)`,
/// train_expert_only; models/tests/fixtures/smolvla, written by
/// tests/reference/smolvla_fixture.py).
#[test]
fn train_grad_of_a_smolvla_checkpoint_matches_lerobot() {
    let dir =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("models/tests/fixtures/smolvla/tiny_b_gsr");
    let bytes = st::read(&dir.join("io.safetensors"));
    let io = SafeTensors::deserialize(&bytes).unwrap();
    let d = tmp("smolvla-grad");
    let batch = d.join("batch.safetensors");
    let f = |name: &str| Data::F32(st::f32s(&io, name));
    st::write(
        &batch,
        vec![
            (
                "observation.images.image",
                st::shape(&io, "image"),
                f("image"),
            ),
            (
                "observation.images.image2",
                st::shape(&io, "image2"),
                f("image2"),
            ),
            ("observation.state", st::shape(&io, "state"), f("state")),
            (
                "observation.language.tokens",
                st::shape(&io, "lang_tokens"),
                Data::I64(st::i64s(&io, "lang_tokens")),
            ),
            (
                "observation.language.attention_mask",
                st::shape(&io, "lang_mask"),
                Data::U8(st::u8s(&io, "lang_mask")),
            ),
            (
                "action",
                st::shape(&io, "train_actions"),
                f("train_actions"),
            ),
            ("noise", st::shape(&io, "train_noise"), f("train_noise")),
            ("time", st::shape(&io, "train_time"), f("train_time")),
            (
                "text_features",
                st::shape(&io, "text_features"),
                f("text_features"),
            ),
            (
                "text_mask",
                st::shape(&io, "text_mask"),
                Data::U8(st::u8s(&io, "text_mask")),
            ),
        ],
        None,
    );
    let grads = d.join("grads.safetensors");
    let policy = dir.join("policy");
    let args = [
        "train",
        "grad",
        "--policy",
        policy.to_str().unwrap(),
        "--batch",
        batch.to_str().unwrap(),
        "--out",
        grads.to_str().unwrap(),
    ];
    let out = ok(&cli().output(&args));
    assert!(out.contains("gradients written"), "{out}");
    let gb = st::read(&grads);
    let got = SafeTensors::deserialize(&gb).unwrap();
    let loss = st::f32s(&got, "loss")[0];
    let want = st::f32s(&io, "loss")[0];
    assert!(
        (loss - want).abs() / want < 1e-5,
        "loss {loss} vs lerobot's {want}"
    );
    let names: Vec<&str> = io
        .names()
        .into_iter()
        .filter(|n| n.starts_with("grad."))
        .collect();
    assert!(names.iter().any(|n| n.contains("gsr.gate")) && names.len() > 30);
    for name in names {
        let (g, w) = (st::f32s(&got, name), st::f32s(&io, name));
        assert_eq!(st::shape(&got, name), st::shape(&io, name), "{name}");
        let scale = w.iter().fold(0f32, |m, x| m.max(x.abs()));
        let err = g
            .iter()
            .zip(&w)
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(err <= 1e-3 * scale, "{name}: {err} of max {scale}");
    }

    // a batch without the grounding's text features is named
    let without: Vec<(&str, Vec<usize>, Data)> = ["image", "image2", "state"]
        .iter()
        .zip([
            "observation.images.image",
            "observation.images.image2",
            "observation.state",
        ])
        .map(|(k, name)| (name, st::shape(&io, k), f(k)))
        .collect();
    st::write(&batch, without, None);
    let err = cli().fails(&args);
    assert!(
        err.contains("batch.safetensors") && err.contains("observation.language.tokens"),
        "{err}"
    );
}

/// The control of the mini reproduction: a BERT text encoder trained from scratch with the
/// expert. `train grad` with token ids differentiates through it; the JAX reference runs
/// transformers' BertModel equations on the same ids.
#[test]
fn train_grad_through_a_text_encoder_from_scratch_matches_jax() {
    let d = tmp("grad-text");
    let policy = d.join("policy");
    ok(&cli().output(&[
        "init",
        "paravla",
        "--config",
        "tiny",
        "--out",
        policy.to_str().unwrap(),
        "--tokenizer",
        &tokenizer(),
        "--text-encoder-scratch",
        "2,24,3",
        "--ada-std",
        "0.3",
        "--seed",
        "6",
    ]));
    let te = std::fs::read_to_string(policy.join("text_encoder/config.json")).unwrap();
    assert!(
        te.contains("\"bert\"") && te.contains("\"hidden_size\": 24"),
        "{te}"
    );
    // three samples of 5, 1 and 3 tokens; id 7 repeats inside and across samples (its
    // embedding row sums their gradients)
    let (n, nv, dv, l, s, c, a) = (3, 10, 48, 5, 8, 16, 7);
    let lens = [5usize, 1, 3];
    let rows: [&[f32]; 3] = [&[2., 7., 113., 7., 399.], &[7.], &[54., 3., 7.]];
    let (mut ids, mut mask) = (vec![0f32; n * l], vec![0f32; n * l]);
    for (i, len) in lens.iter().enumerate() {
        ids[i * l..i * l + len].copy_from_slice(rows[i]);
        mask[i * l..i * l + len].fill(1.0);
    }
    let batch = d.join("batch.safetensors");
    st::write(
        &batch,
        vec![
            ("vis", vec![n, nv, dv], Data::F32(normal(2, n * nv * dv))),
            ("text_ids", vec![n, l], Data::F32(ids)),
            ("text_mask", vec![n, l], Data::F32(mask)),
            ("state", vec![n, s], Data::F32(normal(3, n * s))),
            ("actions", vec![n, c, a], Data::F32(normal(4, n * c * a))),
            ("noise", vec![n, c, a], Data::F32(normal(6, n * c * a))),
            ("t", vec![n], Data::F32(vec![0.2, 0.6, 0.9])),
        ],
        None,
    );
    let grads = d.join("grads.safetensors");
    ok(&cli().output(&[
        "train",
        "grad",
        "--policy",
        policy.to_str().unwrap(),
        "--batch",
        batch.to_str().unwrap(),
        "--out",
        grads.to_str().unwrap(),
    ]));
    let bytes = st::read(&grads);
    let g = SafeTensors::deserialize(&bytes).unwrap();
    let word = st::f32s(&g, "grad.text_encoder.embeddings.word_embeddings.weight");
    let row = |id: usize| {
        word[id * 24..(id + 1) * 24]
            .iter()
            .map(|v| v.abs())
            .sum::<f32>()
    };
    assert!(
        row(7) > 0.0 && row(113) > 0.0 && row(8) == 0.0,
        "only the ids read get gradients"
    );
    let r = reference_python("expert_grad.py", &[&policy, &batch, &grads]);
    println!("{}", text(&r));
    assert!(
        r.status.success(),
        "against the JAX reference:\n{}",
        text(&r)
    );
    // embeddings 3 + their norm 2, and 16 tensors per layer
    assert!(
        text(&r).contains("(37 of the text encoder): ok"),
        "{}",
        text(&r)
    );
}

/// One scripted demonstration at 112² (recorded once per test process).
fn demo() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let d = tmp("train-demo");
        let o = in_scene(&[
            "demos",
            "record",
            "--tasks",
            "6",
            "--episodes-per-task",
            "1",
            "--envs",
            "1",
            "--size",
            "112",
            "--out",
            d.to_str().unwrap(),
            "--quiet",
        ]);
        assert!(text(&o).contains("1 saved"), "{}", text(&o));
        d
    })
}

fn tiny_policy(dir: &Path) {
    ok(&cli().output(&[
        "init",
        "paravla",
        "--config",
        "tiny",
        "--out",
        dir.to_str().unwrap(),
        "--tokenizer",
        &tokenizer(),
        "--image-size",
        "112",
        "--seed",
        "1",
    ]));
}

/// `paravla train` of `init` on the recorded demonstration with a fast recipe (lr, warmup,
/// decay over `steps`), `--quiet`, plus `extra` arguments; the run folder.
fn train_fast(
    d: &Path,
    init: &Path,
    lr: f64,
    warmup: usize,
    steps: usize,
    batch: usize,
    extra: &[&str],
) -> PathBuf {
    let config = d.join("train.toml");
    std::fs::write(
        &config,
        format!("seed = 3\n[optimizer]\nlr = {lr}\n[schedule]\nwarmup_steps = {warmup}\ndecay_steps = {steps}\ndecay_lr = {}\n", lr / 10.0),
    )
    .unwrap();
    let run = d.join("run");
    let (steps, batch) = (steps.to_string(), batch.to_string());
    let mut args = vec![
        "train",
        "--policy",
        init.to_str().unwrap(),
        "--data",
        demo().to_str().unwrap(),
        "--config",
        config.to_str().unwrap(),
        "--steps",
        &steps,
        "--batch",
        &batch,
        "--out",
        run.to_str().unwrap(),
        "--quiet",
    ];
    args.extend(extra);
    println!("{}", ok(&cli().output(&args)));
    run
}

fn records(path: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// The chunk `paravla act` samples for step `t` of the demonstration, and the demonstrated
/// actions from t, in units of the policy's action std.
fn act_on_demo(policy: &Path, t: usize, dir: &Path) -> f64 {
    let wb = st::read(&policy.join("model.safetensors"));
    let std = st::f32s(
        &SafeTensors::deserialize(&wb).unwrap(),
        "normalization.action.std",
    );
    act_error(policy, t, dir, &std)
}

/// The mean |error| / std of `policy`'s chunk at step t of the recorded demonstration (`act`
/// on its frames, state and instruction) against the demonstration's actions.
fn act_error(policy: &Path, t: usize, dir: &Path, std: &[f32]) -> f64 {
    let file = std::fs::read_dir(demo().join("episodes"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let bytes = st::read(&file);
    let ep = SafeTensors::deserialize(&bytes).unwrap();
    let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
    let instruction = header.metadata().as_ref().unwrap()["instruction"].clone();
    let frame = 112 * 112 * 3;
    let state = st::f32s(&ep, "state");
    let action = st::f64s(&ep, "action");
    let av = ep.tensor("agentview").unwrap().data()[t * frame..(t + 1) * frame].to_vec();
    let wr = ep.tensor("wrist").unwrap().data()[t * frame..(t + 1) * frame].to_vec();
    let obs = dir.join("obs.safetensors");
    let meta: HashMap<String, String> = [(
        "instructions".to_string(),
        serde_json::to_string(&[&instruction]).unwrap(),
    )]
    .into();
    st::write(
        &obs,
        vec![
            (
                "state",
                vec![1, 8],
                Data::F32(state[t * 8..(t + 1) * 8].to_vec()),
            ),
            ("agentview", vec![1, 112, 112, 3], Data::U8(av)),
            ("wrist", vec![1, 112, 112, 3], Data::U8(wr)),
        ],
        Some(meta),
    );
    let out = dir.join("act.safetensors");
    ok(&cli().output(&[
        "act",
        "--policy",
        policy.to_str().unwrap(),
        "--obs",
        obs.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]));
    let ab = st::read(&out);
    let chunk = st::f32s(&SafeTensors::deserialize(&ab).unwrap(), "chunk");
    let steps = action.len() / 7;
    let (mut err, mut count) = (0.0, 0);
    for k in 0..(chunk.len() / 7).min(16) {
        if t + k >= steps {
            break;
        }
        for j in 0..7 {
            err += ((chunk[k * 7 + j] as f64 - action[(t + k) * 7 + j]) / std[j] as f64).abs();
            count += 1;
        }
    }
    err / count as f64
}

/// A tiny GSR SmolVLA in lerobot's layout trains on the recorded demonstration as lerobot's
/// train_expert_only does (the frames through the frozen VLM every step, the instruction
/// through the frozen text encoder): the loss falls, the trained checkpoint (lerobot's layout,
/// the data's statistics in its processors) loads and acts in the data's units, and a run
/// resumed from its middle checkpoint writes the same records.
#[test]
fn a_tiny_gsr_smolvla_learns_its_demonstration_and_resumes() {
    let d = tmp("smolvla-train");
    let init = d.join("init");
    ok(&cli().output(&[
        "init",
        "smolvla",
        "--config",
        "tiny",
        "--variant",
        "gsr",
        "--frame",
        "112",
        "--out",
        init.to_str().unwrap(),
    ]));
    let run = train_fast(&d, &init, 1e-3, 3, 12, 4, &["--save-every", "6"]);
    let recs = records(&run.join("metrics.jsonl"));
    assert_eq!(recs.len(), 12);
    let loss = |r: &[serde_json::Value]| {
        r.iter().map(|v| v["loss"].as_f64().unwrap()).sum::<f64>() / r.len() as f64
    };
    let (first, last) = (loss(&recs[..4]), loss(&recs[8..]));
    println!("loss {first:.4} → {last:.4}");
    assert!(last < 0.85 * first, "loss {first} → {last}");
    // the data's action statistics, lerobot's postprocessor file
    let fin = run.join("final");
    let post = st::read(&fin.join("policy_postprocessor_unnormalizer_processor.safetensors"));
    let std = st::f32s(&SafeTensors::deserialize(&post).unwrap(), "action.std");
    assert!(std.iter().all(|s| *s > 0.0) && std.iter().any(|s| (*s - 1.0).abs() > 1e-3));
    let (before, after) = (
        act_error(&init, 10, &d, &std),
        act_error(&fin, 10, &d, &std),
    );
    // the random checkpoint's identity statistics leave its chunk in normalised units; the
    // trained one acts in the data's (12 steps do not make it a good policy: that takes the
    // recipe's thousands)
    println!("chunk error / std at step 10: {before:.3} → {after:.3}");
    assert!(
        after.is_finite() && after < 3.0 && before > 10.0 * after,
        "{before} → {after}"
    );
    // resumed from step 6: the same records as the uninterrupted run
    let cut = d.join("cut");
    cut_at(&run, &cut, 6);
    ok(&cli().output(&[
        "train",
        "--policy",
        init.to_str().unwrap(),
        "--data",
        demo().to_str().unwrap(),
        "--steps",
        "12",
        "--batch",
        "4",
        "--save-every",
        "6",
        "--out",
        cut.to_str().unwrap(),
        "--resume",
        "--quiet",
    ]));
    assert_eq!(
        strip_timing(records(&cut.join("metrics.jsonl"))),
        strip_timing(recs),
        "the resumed run's records"
    );
}

/// DINOv2's last block and patch embedding train with the expert (the seed's recipe, scaled
/// down): the loss falls, the checkpoint carries the trained encoder as a Dinov2Model folder
/// (the trained tensors changed, the frozen ones as they were), the trained policy acts, and a
/// run resumed from its middle checkpoint writes the same records (AdamW's moments of the
/// encoder included). Then the last block alone, from cached block inputs.
#[test]
fn dinov2_blocks_and_patch_embedding_train_with_the_expert() {
    let d = tmp("vision-train");
    let init = d.join("init");
    tiny_policy(&init);
    let config = d.join("train.toml");
    let toml = |patch: bool| {
        format!("seed = 3\nvision_blocks = 1\ntrain_patch_embed = {patch}\nvision_lr_scale = 0.5\n[optimizer]\nlr = 1e-3\n[schedule]\nwarmup_steps = 3\ndecay_steps = 12\ndecay_lr = 1e-4\n")
    };
    std::fs::write(&config, toml(true)).unwrap();
    let args = |out: &Path, resume: bool, steps: &str| -> Vec<String> {
        let mut v: Vec<String> = [
            "train",
            "--policy",
            init.to_str().unwrap(),
            "--data",
            demo().to_str().unwrap(),
            "--config",
            config.to_str().unwrap(),
            "--steps",
            steps,
            "--batch",
            "4",
            "--save-every",
            "6",
            "--out",
            out.to_str().unwrap(),
            "--quiet",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        if resume {
            v.push("--resume".into());
        }
        v
    };
    let run = d.join("run");
    let a = args(&run, false, "12");
    println!(
        "{}",
        ok(&cli().output(&a.iter().map(String::as_str).collect::<Vec<_>>()))
    );
    let recs = records(&run.join("metrics.jsonl"));
    let loss = |r: &[serde_json::Value]| {
        r.iter().map(|v| v["loss"].as_f64().unwrap()).sum::<f64>() / r.len() as f64
    };
    let (first, last) = (loss(&recs[..4]), loss(&recs[8..]));
    println!("loss {first:.4} → {last:.4}");
    assert!(last < 0.8 * first, "loss {first} → {last}");
    // the trained encoder in the checkpoint: block 1 and the patch embedding moved, block 0 not
    let fin = run.join("final");
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fin.join("config.json")).unwrap()).unwrap();
    assert_eq!(cfg["vision_encoder"]["path"], "vision_encoder");
    let trained = st::read(&fin.join("vision_encoder/model.safetensors"));
    let trained = SafeTensors::deserialize(&trained).unwrap();
    let layers = trained
        .names()
        .iter()
        .filter(|n| n.ends_with("norm1.weight"))
        .count();
    let top = layers - 1;
    let before = d.join("before");
    ok(&cli().output(&[
        "train",
        "--policy",
        init.to_str().unwrap(),
        "--data",
        demo().to_str().unwrap(),
        "--config",
        config.to_str().unwrap(),
        "--steps",
        "1",
        "--batch",
        "1",
        "--out",
        before.to_str().unwrap(),
        "--quiet",
    ]));
    // the 12-step run's trained tensors moved from where one step left them, the frozen ones
    // not at all
    let one = st::read(&before.join("final/vision_encoder/model.safetensors"));
    let one = SafeTensors::deserialize(&one).unwrap();
    let moved = |name: &str| -> f32 {
        st::f32s(&trained, name)
            .iter()
            .zip(st::f32s(&one, name))
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()))
    };
    assert_eq!(moved("encoder.layer.0.mlp.fc1.weight"), 0.0);
    assert_eq!(moved("layernorm.weight"), 0.0);
    assert!(moved(&format!("encoder.layer.{top}.mlp.fc1.weight")) > 1e-3);
    assert!(moved("embeddings.patch_embeddings.projection.weight") > 1e-4);
    let err = act_on_demo(&fin, 10, &d);
    assert!(err.is_finite(), "{err}");
    // the data's 1st and 99th percentiles beside mean and std, as numpy computes them
    let (mut states, mut actions) = (Vec::new(), Vec::new());
    for e in std::fs::read_dir(demo().join("episodes")).unwrap() {
        let bytes = st::read(&e.unwrap().path());
        let ep = SafeTensors::deserialize(&bytes).unwrap();
        let (s, a) = (st::f32s(&ep, "state"), st::f64s(&ep, "action"));
        states.extend(
            s.chunks(8)
                .map(|r| r.iter().map(|v| *v as f64).collect::<Vec<_>>()),
        );
        actions.extend(a.chunks(7).map(|r| r.to_vec()));
    }
    let rows = d.join("rows.json");
    std::fs::write(
        &rows,
        serde_json::json!({"state": states, "action": actions}).to_string(),
    )
    .unwrap();
    let r = reference_python("quantiles.py", &[&rows]);
    assert!(r.status.success(), "{}", text(&r));
    let want: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    let wb = st::read(&fin.join("model.safetensors"));
    let weights = SafeTensors::deserialize(&wb).unwrap();
    for name in ["state.q01", "state.q99", "action.q01", "action.q99"] {
        let got = st::f32s(&weights, &format!("normalization.{name}"));
        let want: Vec<f64> = want[name]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(got.len(), want.len(), "{name}");
        for (g, w) in got.iter().zip(&want) {
            assert!(
                (*g as f64 - w).abs() <= 1e-6 * w.abs().max(1.0),
                "{name}: {g} vs {w}"
            );
        }
    }
    // resumed from step 6
    let cut = d.join("cut");
    cut_at(&run, &cut, 6);
    let a = args(&cut, true, "12");
    ok(&cli().output(&a.iter().map(String::as_str).collect::<Vec<_>>()));
    assert_eq!(
        strip_timing(records(&cut.join("metrics.jsonl"))),
        strip_timing(recs),
        "the resumed run's records"
    );
    // the last block alone, from the cached inputs of that block
    std::fs::write(&config, toml(false)).unwrap();
    let blocks = d.join("blocks");
    let a = args(&blocks, false, "3");
    let out = ok(&cli().output(&a.iter().map(String::as_str).collect::<Vec<_>>()));
    assert!(
        out.contains("frozen features of 1 episodes encoded"),
        "{out}"
    );
    assert_eq!(records(&blocks.join("metrics.jsonl")).len(), 3);
    assert!(blocks
        .join("final/vision_encoder/model.safetensors")
        .is_file());
}

/// A run folder `cut` as `run` was after `step` steps: its configuration, that checkpoint and
/// the records up to it (what a run killed after that checkpoint leaves).
fn cut_at(run: &Path, cut: &Path, step: usize) {
    std::fs::create_dir_all(cut.join("checkpoints")).unwrap();
    for f in ["run.json", "train.toml"] {
        std::fs::copy(run.join(f), cut.join(f)).unwrap();
    }
    let ck = format!("checkpoints/step-{step}");
    copy_dir(&run.join(&ck), &cut.join(&ck));
    let lines: Vec<String> = std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .take(step)
        .map(|l| l.to_string() + "\n")
        .collect();
    std::fs::write(cut.join("metrics.jsonl"), lines.concat()).unwrap();
}

fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &dst.join(e.file_name()));
        } else {
            std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
        }
    }
}

fn strip_timing(mut v: Vec<serde_json::Value>) -> Vec<serde_json::Value> {
    for r in &mut v {
        r.as_object_mut().unwrap().remove("elapsed_s");
        r.as_object_mut().unwrap().remove("samples_per_s");
    }
    v
}

#[test]
fn a_tiny_policy_learns_its_demonstration() {
    let d = tmp("learn");
    let init = d.join("init");
    tiny_policy(&init);
    let run = train_fast(&d, &init, 0.005, 10, 800, 8, &["--save-every", "400"]);
    let rec = records(&run.join("metrics.jsonl"));
    assert_eq!(rec.len(), 800);
    let loss: Vec<f64> = rec.iter().map(|r| r["loss"].as_f64().unwrap()).collect();
    let last = loss[750..].iter().sum::<f64>() / 50.0;
    println!("loss: first {:.4}, mean of the last 50 {last:.4}", loss[0]);
    assert!(last < loss[0] / 10.0, "loss {} → {last}", loss[0]);
    for f in [
        "final/config.json",
        "final/model.safetensors",
        "loss.svg",
        "train.toml",
    ] {
        assert!(run.join(f).is_file(), "{f}");
    }
    assert!(run
        .join("checkpoints/step-400/trainer_state.json")
        .is_file());
    // the trained policy reproduces the demonstration on a training frame; the untrained one
    // does not
    let trained = act_on_demo(&run.join("final"), 20, &d);
    let untrained = act_on_demo(&init, 20, &d);
    println!("mean |chunk − demonstration| / std: trained {trained:.3}, initial {untrained:.3}");
    assert!(
        trained < 0.25 && trained < untrained / 3.0,
        "trained {trained}, initial {untrained}"
    );
}

/// The control's recipe on the tiny policy: its BERT text encoder from scratch trains with the
/// expert (`train_text_encoder`), is saved into every checkpoint as a BERT folder the policy
/// then reads, and a run resumed from a checkpoint continues with the same records (the text
/// encoder's weights and AdamW moments restored).
#[test]
fn a_text_encoder_from_scratch_trains_saves_and_resumes() {
    let d = tmp("text-scratch");
    let init = d.join("init");
    ok(&cli().output(&[
        "init",
        "paravla",
        "--config",
        "tiny",
        "--out",
        init.to_str().unwrap(),
        "--tokenizer",
        &tokenizer(),
        "--text-encoder-scratch",
        "1,32,4",
        "--image-size",
        "112",
        "--seed",
        "2",
    ]));
    let config = d.join("train.toml");
    std::fs::write(&config, "seed = 5\ntrain_text_encoder = true\n[optimizer]\nlr = 1e-3\n[schedule]\nwarmup_steps = 1\ndecay_steps = 6\n").unwrap();
    let run = d.join("run");
    let args = |resume: bool| {
        let mut a = vec![
            "train",
            "--policy",
            init.to_str().unwrap(),
            "--data",
            demo().to_str().unwrap(),
            "--config",
            config.to_str().unwrap(),
            "--steps",
            "6",
            "--batch",
            "4",
            "--save-every",
            "3",
            "--out",
            run.to_str().unwrap(),
            "--quiet",
        ];
        if resume {
            a.push("--resume");
        }
        a.into_iter().map(String::from).collect::<Vec<_>>()
    };
    let a = args(false);
    ok(&cli().output(&a.iter().map(String::as_str).collect::<Vec<_>>()));
    let whole = records(&run.join("metrics.jsonl"));
    assert_eq!(whole.len(), 6);
    // the trained encoder is the checkpoint's own BERT folder, changed by training
    let cfg = std::fs::read_to_string(run.join("final/config.json")).unwrap();
    assert!(cfg.contains("\"path\": \"text_encoder\""), "{cfg}");
    let name = "embeddings.word_embeddings.weight";
    let table = |p: &Path| {
        let b = st::read(&p.join("text_encoder/model.safetensors"));
        st::f32s(&SafeTensors::deserialize(&b).unwrap(), name)
    };
    let (before, after) = (table(&init), table(&run.join("final")));
    let changed = before.iter().zip(&after).filter(|(x, y)| x != y).count();
    assert!(
        changed > 0 && changed < before.len(),
        "{changed} of {} changed",
        before.len()
    );
    // the trained policy loads its trained encoder and acts
    assert!(act_on_demo(&run.join("final"), 10, &d).is_finite());
    // resume from step 3: steps 4-6 again, the same records
    std::fs::remove_dir_all(run.join("checkpoints/step-6")).unwrap();
    std::fs::remove_dir_all(run.join("final")).unwrap();
    let a = args(true);
    ok(&cli().output(&a.iter().map(String::as_str).collect::<Vec<_>>()));
    let strip = |r: &serde_json::Value| {
        let mut r = r.clone();
        r.as_object_mut().unwrap().remove("elapsed_s");
        r.as_object_mut().unwrap().remove("samples_per_s");
        r
    };
    let resumed = records(&run.join("metrics.jsonl"));
    assert_eq!(
        whole.iter().map(strip).collect::<Vec<_>>(),
        resumed.iter().map(strip).collect::<Vec<_>>()
    );
    assert_eq!(
        table(&run.join("final")),
        after,
        "the resumed run ends on the same weights"
    );
}

#[test]
fn a_killed_run_resumes_to_the_same_records() {
    let d = tmp("train-resume");
    let init = d.join("init");
    tiny_policy(&init);
    let args = |out: &Path| -> Vec<String> {
        [
            "train",
            "--policy",
            init.to_str().unwrap(),
            "--data",
            demo().to_str().unwrap(),
            "--steps",
            "30",
            "--batch",
            "4",
            "--save-every",
            "3",
            "--out",
            out.to_str().unwrap(),
            "--quiet",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    };
    let whole = d.join("whole");
    let a = args(&whole);
    ok(&cli().output(&a.iter().map(String::as_str).collect::<Vec<_>>()));

    let cut = d.join("cut");
    let a = args(&cut);
    let mut child = cli()
        .command(&a.iter().map(String::as_str).collect::<Vec<_>>())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mark = cut.join("checkpoints/step-6/trainer_state.json");
    let t0 = std::time::Instant::now();
    while !mark.exists() {
        assert!(t0.elapsed().as_secs() < 600, "no checkpoint at step 6");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child.kill().unwrap(); // SIGKILL
    let status = child.wait().unwrap();
    assert!(!status.success(), "the run finished before it was killed");
    let before = records(&cut.join("metrics.jsonl")).len();
    assert!(before < 30, "{before} records before the resume");
    // --resume is required to continue, and continues
    let err = cli().fails(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(err.contains("--resume"), "{err}");
    let mut resumed = a.clone();
    resumed.push("--resume".into());
    ok(&cli().output(&resumed.iter().map(String::as_str).collect::<Vec<_>>()));

    let strip = |r: &serde_json::Value| {
        let mut r = r.clone();
        r.as_object_mut().unwrap().remove("elapsed_s");
        r.as_object_mut().unwrap().remove("samples_per_s");
        r
    };
    let (w, c) = (
        records(&whole.join("metrics.jsonl")),
        records(&cut.join("metrics.jsonl")),
    );
    assert_eq!(w.len(), 30);
    assert_eq!(c.len(), 30);
    for (x, y) in w.iter().zip(&c) {
        assert_eq!(strip(x), strip(y), "killed after {before} records");
    }
    assert_eq!(
        st::read(&whole.join("final/model.safetensors")),
        st::read(&cut.join("final/model.safetensors")),
        "the resumed run ends with other weights"
    );
}

#[test]
fn a_lerobot_dataset_written_by_pyarrow_reads_as_its_demonstrations() {
    let d = tmp("lerobot");
    let lr = d.join("libero");
    let r = reference_python(
        "write_lerobot.py",
        &[demo(), &lr, Path::new("--first-index"), Path::new("379")],
    );
    assert!(r.status.success(), "{}", text(&r));
    let want = train::dataset::Dataset::open(demo(), None).unwrap();
    let got = train::dataset::Dataset::open(&lr, Some((379, 806))).unwrap();
    assert_eq!(got.episodes.len(), 1);
    let (w, g) = (&want.episodes[0], &got.episodes[0]);
    assert_eq!(g.instruction, w.instruction);
    assert_eq!(g.state, w.state);
    assert_eq!(g.action.len(), w.action.len());
    for (a, b) in g.action.iter().zip(&w.action) {
        assert_eq!(a.map(|v| v as f32), b.map(|v| v as f32));
    }
    let (fg, fw) = (g.frames().unwrap(), w.frames().unwrap());
    assert_eq!(fg.size, 112);
    assert!(
        fg.agentview == fw.agentview && fg.wrist == fw.wrist,
        "decoded frames differ"
    );
    // episodes outside the range are not read; a range with none is an error naming it
    let err = train::dataset::Dataset::open(&lr, Some((0, 10)))
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("no episodes"), "{err}");

    // the run reads it like a demonstration folder
    let init = d.join("init");
    tiny_policy(&init);
    let out = ok(&cli().output(&[
        "train",
        "--policy",
        init.to_str().unwrap(),
        "--data",
        lr.to_str().unwrap(),
        "--episodes",
        "379-806",
        "--steps",
        "2",
        "--batch",
        "4",
        "--out",
        d.join("run").to_str().unwrap(),
        "--quiet",
    ]));
    assert!(out.contains("2 steps"), "{out}");

    // a dataset without its state column is named
    let info = lr.join("meta/info.json");
    let text_info = std::fs::read_to_string(&info).unwrap();
    std::fs::write(&info, text_info.replace("\"state\"", "\"joint_state\"")).unwrap();
    let err = train::dataset::Dataset::open(&lr, None)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("info.json") && err.contains("state"), "{err}");
}

#[test]
fn frozen_features_are_cached_on_disk_keyed_by_weights_and_frames() {
    let d = tmp("features");
    let (init, other) = (d.join("init"), d.join("other"));
    tiny_policy(&init);
    ok(&cli().output(&[
        "init",
        "paravla",
        "--config",
        "tiny",
        "--out",
        other.to_str().unwrap(),
        "--tokenizer",
        &tokenizer(),
        "--image-size",
        "112",
        "--seed",
        "2",
    ]));
    let cache = d.join("cache");
    let train = |policy: &Path, out: &str, cached: bool| -> String {
        let run = d.join(out);
        let mut args = vec![
            "train",
            "--policy",
            policy.to_str().unwrap(),
            "--data",
            demo().to_str().unwrap(),
            "--steps",
            "3",
            "--batch",
            "4",
            "--out",
            run.to_str().unwrap(),
            "--quiet",
        ]
        .into_iter()
        .map(String::from)
        .collect::<Vec<_>>();
        if cached {
            args.extend(["--feature-cache".into(), cache.display().to_string()]);
        }
        ok(&cli().output(&args.iter().map(String::as_str).collect::<Vec<_>>()))
    };
    let losses = |out: &str| -> Vec<f64> {
        records(&d.join(out).join("metrics.jsonl"))
            .iter()
            .map(|r| r["loss"].as_f64().unwrap())
            .collect()
    };
    let files = || std::fs::read_dir(&cache).unwrap().count();
    let first = train(&init, "a", true);
    assert!(
        first.contains("1 episodes encoded, 0 from the cache"),
        "{first}"
    );
    assert_eq!(files(), 1);
    let again = train(&init, "b", true);
    assert!(
        again.contains("0 episodes encoded, 1 from the cache"),
        "{again}"
    );
    assert_eq!(
        losses("a"),
        losses("b"),
        "cached features give other losses"
    );
    // in memory (f32) the losses differ from the f16 cache's only by its rounding
    train(&init, "c", false);
    for (x, y) in losses("a").iter().zip(losses("c")) {
        assert!((x - y).abs() <= 1e-2 * y, "f16 cache {x} vs f32 {y}");
    }
    // other vision weights: the cache does not answer for them
    let third = train(&other, "d", true);
    assert!(
        third.contains("1 episodes encoded, 0 from the cache"),
        "{third}"
    );
    assert_eq!(files(), 2);
}

#[test]
fn a_policy_over_the_pretrained_minilm_text_encoder_trains_and_acts() {
    let d = tmp("minilm");
    let init = d.join("init");
    let minilm = testkit::minilm();
    ok(&cli().output(&[
        "init",
        "paravla",
        "--config",
        "tiny",
        "--out",
        init.to_str().unwrap(),
        "--text-encoder",
        minilm.to_str().unwrap(),
        "--image-size",
        "112",
        "--seed",
        "5",
    ]));
    // the checkpoint names the encoder folder (its tokenizer.json is used) and reads its width
    let cfg = testkit::json(&init.join("config.json"));
    let named = PathBuf::from(cfg["text_encoder"]["path"].as_str().unwrap());
    assert_eq!(named, std::fs::canonicalize(&minilm).unwrap());
    assert!(!init.join("text_encoder").exists());
    let wb = st::read(&init.join("model.safetensors"));
    assert_eq!(
        st::shape(&SafeTensors::deserialize(&wb).unwrap(), "txt.proj.weight")[1],
        384
    );
    let run = train_fast(&d, &init, 0.005, 5, 120, 8, &[]);
    let loss: Vec<f64> = records(&run.join("metrics.jsonl"))
        .iter()
        .map(|r| r["loss"].as_f64().unwrap())
        .collect();
    let last = loss[100..].iter().sum::<f64>() / 20.0;
    println!("loss: first {:.4}, mean of the last 20 {last:.4}", loss[0]);
    assert!(last < loss[0] / 2.0, "loss {} → {last}", loss[0]);
    let trained = act_on_demo(&run.join("final"), 20, &d);
    let untrained = act_on_demo(&init, 20, &d);
    println!("mean |chunk − demonstration| / std: trained {trained:.3}, initial {untrained:.3}");
    assert!(
        trained < untrained,
        "trained {trained}, initial {untrained}"
    );
}
