//! `paravla init paravla`, `paravla act` and `paravla eval --policy DIR` on a tiny random
//! ParaVLA checkpoint.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::common;
use common::{ok, paravla, shared, tmp};

fn init_tiny(d: &Path) -> PathBuf {
    common::init_tiny(d, 3, &[])
}

fn write_obs(path: &Path, b: usize, state_rows: usize) {
    let state: Vec<f32> = (0..state_rows * 8)
        .map(|i| (i as f32 * 0.37).sin())
        .collect();
    let px: Vec<u8> = (0..b * 224 * 224 * 3)
        .map(|i| (i * 7 % 251) as u8)
        .collect();
    let px2: Vec<u8> = px.iter().map(|v| 255 - v).collect();
    let seeds: Vec<i64> = (0..b as i64).map(|i| 40 + i).collect();
    let st_bytes = bytemuck::cast_slice(&state).to_vec();
    let seed_bytes = bytemuck::cast_slice(&seeds).to_vec();
    use safetensors::tensor::TensorView;
    use safetensors::Dtype;
    let views = vec![
        (
            "state",
            TensorView::new(Dtype::F32, vec![state_rows, 8], &st_bytes).unwrap(),
        ),
        (
            "agentview",
            TensorView::new(Dtype::U8, vec![b, 224, 224, 3], &px).unwrap(),
        ),
        (
            "wrist",
            TensorView::new(Dtype::U8, vec![b, 224, 224, 3], &px2).unwrap(),
        ),
        (
            "episode_seed",
            TensorView::new(Dtype::I64, vec![b], &seed_bytes).unwrap(),
        ),
    ];
    let texts: Vec<&str> = [
        "put the bowl on the plate",
        "open the middle drawer of the cabinet",
    ]
    .into_iter()
    .cycle()
    .take(b)
    .collect();
    let meta: HashMap<String, String> = [(
        "instructions".to_string(),
        serde_json::to_string(&texts).unwrap(),
    )]
    .into();
    safetensors::serialize_to_file(views, Some(meta), path).unwrap();
}

fn f32s(path: &Path, name: &str) -> (Vec<usize>, Vec<f32>) {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let t = st.tensor(name).unwrap();
    (t.shape().to_vec(), bytemuck::pod_collect_to_vec(t.data()))
}

/// `paravla act --policy ck --obs obs --out out`.
fn act(ck: &Path, obs: &Path, out: &Path) -> std::process::Output {
    paravla(&[
        "act",
        "--policy",
        ck.to_str().unwrap(),
        "--obs",
        obs.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ])
}

#[test]
fn init_then_act_writes_reproducible_chunks() {
    let d = tmp("act");
    let ck = init_tiny(&d);
    assert!(
        ck.join("model.safetensors").is_file() && ck.join("text_encoder/config.json").is_file()
    );
    // a second init into the same folder is refused
    let again = paravla(&[
        "init",
        "paravla",
        "--config",
        "tiny",
        "--out",
        ck.to_str().unwrap(),
    ]);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("refusing"));
    let obs = d.join("obs.safetensors");
    write_obs(&obs, 2, 2);
    let run = |out: &Path| {
        let s = ok(&act(&ck, &obs, out));
        assert!(s.contains("1 submit") || s.contains("2 submit"), "{s}");
    };
    let (o1, o2) = (d.join("a1.safetensors"), d.join("a2.safetensors"));
    run(&o1);
    run(&o2);
    let (shape, chunk) = f32s(&o1, "chunk");
    assert_eq!(shape, [2, 16, 7]);
    assert!(chunk.iter().all(|v| v.is_finite()));
    assert_eq!(chunk, f32s(&o2, "chunk").1, "same seeds, same chunks");
    let (ashape, actions) = f32s(&o1, "actions");
    assert_eq!(ashape, [2, 8, 7]);
    for e in 0..2 {
        assert_eq!(actions[e * 56..(e + 1) * 56], chunk[e * 112..e * 112 + 56]);
    }
    assert_ne!(chunk[..112], chunk[112..]);
    // a malformed observation file names the tensor
    write_obs(&obs, 2, 3);
    let bad = act(&ck, &obs, &o1);
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("`state`") && err.contains("[3, 8]"), "{err}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn eval_runs_a_checkpoint_folder() {
    let d = tmp("eval");
    let ck = init_tiny(&d);
    let out = d.join("r.jsonl");
    let assets = std::env::var("PARAVLA_LIBERO_ASSETS")
        .unwrap_or_else(|_| shared().join("libero/scene/assets").display().to_string());
    ok(&paravla(&[
        "eval",
        "--suite",
        "libero-goal",
        "--task",
        "8",
        "--limit",
        "2",
        "--envs",
        "2",
        "--max-steps",
        "16",
        "--policy",
        ck.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--assets",
        &assets,
        "--quiet",
    ]));
    let lines = testkit::jsonl(&out);
    assert_eq!(lines.len(), 2);
    for l in &lines {
        assert_eq!(l["policy"], ck.display().to_string());
        assert_eq!(l["steps"], 16);
    }
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn bench_policy_reports_one_submit_per_control_step() {
    let o = paravla(&[
        "bench", "policy", "--config", "tiny", "--batch", "1,2", "--steps", "3", "--repeat", "1",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&ok(&o)).unwrap();
    let f = &v["flop_per_env"];
    let per_env = f["dinov2"].as_f64().unwrap()
        + f["expert_once"].as_f64().unwrap()
        + 3.0 * f["expert_per_step"].as_f64().unwrap();
    let rows = v["results"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    for r in rows {
        let b = r["batch"].as_f64().unwrap();
        assert_eq!(r["submits"], 1);
        // 3 Euler steps of 2 blocks cannot take fewer than 3·2·15 dispatches
        assert!(r["dispatches"].as_u64().unwrap() > 90, "{r}");
        assert!(r["ms_per_step"].as_f64().unwrap() > 0.0);
        assert!((r["gflop"].as_f64().unwrap() - b * per_env * 1e-9).abs() < 1e-9);
    }
    // the same recording for any batch size: dispatch counts do not grow with environments
    assert_eq!(rows[0]["dispatches"], rows[1]["dispatches"]);
}

/// Rewrites the f32 tensor `name` of a safetensors file through `f` (other tensors and the
/// metadata kept).
fn rewrite_f32(path: &Path, name: &str, f: impl Fn(&mut Vec<f32>)) {
    use safetensors::tensor::TensorView;
    let bytes = std::fs::read(path).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut data: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    for (n, t) in st.tensors() {
        let mut raw = t.data().to_vec();
        if n == name {
            let mut v: Vec<f32> = bytemuck::pod_collect_to_vec(&raw);
            f(&mut v);
            raw = bytemuck::cast_slice(&v).to_vec();
        }
        data.push((n, t.dtype(), t.shape().to_vec(), raw));
    }
    let views: Vec<(String, TensorView)> = data
        .iter()
        .map(|(n, d, s, r)| (n.clone(), TensorView::new(*d, s.clone(), r).unwrap()))
        .collect();
    safetensors::serialize_to_file(views, header.metadata().clone(), path).unwrap();
}

#[test]
fn non_finite_states_and_weights_are_refused_naming_them() {
    let d = tmp("nonfinite");
    let ck = init_tiny(&d);
    let obs = d.join("obs.safetensors");
    write_obs(&obs, 1, 1);
    rewrite_f32(&obs, "state", |v| v[3] = f32::NAN);
    let out = d.join("a.safetensors");
    let o = act(&ck, &obs, &out);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && !out.exists(), "{err}");
    assert!(err.contains("state[3] is NaN"), "{err}");
    // a NaN weight: the checkpoint is refused at load, naming the tensor
    write_obs(&obs, 1, 1);
    rewrite_f32(&ck.join("model.safetensors"), "txt.proj.weight", |v| {
        v[5] = f32::INFINITY
    });
    let o = act(&ck, &obs, &out);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && !out.exists(), "{err}");
    assert!(
        err.contains("`txt.proj.weight`") && err.contains("non-finite") && err.contains("index 5"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn a_tiny_checkpoint_without_a_tokenizer_argument_is_complete() {
    let d = tmp("tiny-complete");
    let ck = d.join("ck");
    ok(&paravla(&[
        "init",
        "paravla",
        "--config",
        "tiny",
        "--out",
        ck.to_str().unwrap(),
    ]));
    assert!(ck.join("tokenizer.json").is_file());
    let obs = d.join("obs.safetensors");
    write_obs(&obs, 2, 2);
    let out = d.join("a.safetensors");
    ok(&act(&ck, &obs, &out));
    let (shape, chunk) = f32s(&out, "chunk");
    assert_eq!(shape, [2, 16, 7]);
    assert!(chunk.iter().all(|v| v.is_finite()));
    // the byte-level tokenizer encodes any text, one id per UTF-8 byte and </s>
    let t = ok(&paravla(&[
        "tokenize",
        "--tokenizer",
        ck.join("tokenizer.json").to_str().unwrap(),
        "--text",
        "öl",
        "--json",
    ]));
    let v: serde_json::Value = serde_json::from_str(t.trim()).unwrap();
    assert_eq!(v["ids"], serde_json::json!([195, 182, 108, 256]));
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn the_mini_preset_reads_a_pretrained_text_encoder_at_98_px() {
    let d = tmp("mini");
    let ck = d.join("ck");
    let o = paravla(&[
        "init",
        "paravla",
        "--config",
        "mini",
        "--out",
        ck.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("--text-encoder"),
        "{err}"
    );
    let minilm = testkit::minilm();
    ok(&paravla(&[
        "init",
        "paravla",
        "--config",
        "mini",
        "--out",
        ck.to_str().unwrap(),
        "--text-encoder",
        minilm.to_str().unwrap(),
    ]));
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ck.join("config.json")).unwrap()).unwrap();
    assert_eq!(cfg["image"]["size"], 98);
    let vis: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(ck.join("vision_encoder/config.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        (
            vis["hidden_size"].as_u64(),
            vis["num_hidden_layers"].as_u64()
        ),
        (Some(96), Some(4))
    );
    let (shape, _) = f32s(&ck.join("model.safetensors"), "txt.proj.weight");
    assert_eq!(shape, [128, 384]);
    let _ = std::fs::remove_dir_all(&d);
}

/// `init smolvla --config tiny --frame 64` of `variant` at `dir`.
fn init_smolvla(dir: &Path, variant: &str) {
    ok(&paravla(&[
        "init",
        "smolvla",
        "--config",
        "tiny",
        "--variant",
        variant,
        "--frame",
        "64",
        "--out",
        dir.to_str().unwrap(),
    ]));
}

/// `init smolvla` then `eval --policy DIR` and `bench policy --config DIR`: a lerobot-layout
/// SmolVLA folder (GSR, the smallest preset) runs closed loop on LIBERO through the CLI, one
/// submit per control step.
#[test]
fn a_smolvla_folder_evaluates_and_benchmarks() {
    let d = tmp("smolvla");
    let ck = d.join("gsr");
    init_smolvla(&ck, "gsr");
    let out = d.join("r.jsonl");
    let assets = common::assets();
    ok(&paravla(&[
        "eval",
        "--suite",
        "libero-goal",
        "--task",
        "8",
        "--limit",
        "2",
        "--envs",
        "2",
        "--max-steps",
        "12",
        "--policy",
        ck.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--assets",
        &assets,
        "--quiet",
    ]));
    let lines = testkit::jsonl(&out);
    assert_eq!(lines.len(), 2);
    assert!(
        lines
            .iter()
            .all(|l| l["status"] == "ok" && l["steps"] == 12),
        "{lines:?}"
    );
    let meta = std::fs::read_to_string(d.join("r.jsonl.meta.json")).unwrap();
    assert!(meta.contains("smolvla checkpoint"), "{meta}");
    let o = paravla(&[
        "bench",
        "policy",
        "--config",
        ck.to_str().unwrap(),
        "--batch",
        "1,2",
        "--repeat",
        "1",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&ok(&o)).unwrap();
    for r in v["results"].as_array().unwrap() {
        assert_eq!(r["submits"], 1, "{r}");
        assert!(r["dispatches"].as_u64().unwrap() > 100, "{r}");
    }
    let _ = std::fs::remove_dir_all(&d);
}

/// `paravla act --noise` on lerobot's tiny SmolVLA policies (models/tests/fixtures/smolvla):
/// frames as lerobot's policies take them (F32 (B, 3, H, W) in [0, 1], 40×56: padded by
/// resize_with_pad), the raw state, the instructions and lerobot's noise in; the chunk equals
/// lerobot's whole pipeline (preprocessor, predict_action_chunk, postprocessor) within 1e-4 of
/// max |ref|, native and GSR.
#[test]
fn act_runs_lerobots_smolvla_pipeline_from_files() {
    use testkit::st::{shape, u8s, write, Data};
    let io_f32 = testkit::st::f32s;
    let d = tmp("smolvla-act");
    for name in ["tiny_a", "tiny_a_gsr"] {
        let fx = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("models/tests/fixtures/smolvla")
            .join(name);
        let bytes = std::fs::read(fx.join("io.safetensors")).unwrap();
        let io = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let meta: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(fx.join("io.json")).unwrap()).unwrap();
        let s = shape(&io, "pipeline_frames_image");
        let (b, h, w) = (s[0], s[1], s[2]);
        let chw = |key: &str| -> Vec<f32> {
            let hwc = u8s(&io, key);
            let mut out = Vec::with_capacity(b * 3 * h * w);
            for n in 0..b {
                for c in 0..3 {
                    out.extend((0..h * w).map(|p| hwc[(n * h * w + p) * 3 + c] as f32 / 255.0));
                }
            }
            out
        };
        let obs = d.join(format!("{name}-obs.safetensors"));
        let noise = d.join(format!("{name}-noise.safetensors"));
        let out = d.join(format!("{name}-actions.safetensors"));
        let instructions = serde_json::to_string(&meta["instructions"]).unwrap();
        write(
            &obs,
            vec![
                (
                    "observation.images.image",
                    vec![b, 3, h, w],
                    Data::F32(chw("pipeline_frames_image")),
                ),
                (
                    "observation.images.image2",
                    vec![b, 3, h, w],
                    Data::F32(chw("pipeline_frames_image2")),
                ),
                (
                    "observation.state",
                    vec![b, 8],
                    Data::F32(io_f32(&io, "pipeline_state")),
                ),
            ],
            Some([("instructions".to_string(), instructions)].into()),
        );
        let n = shape(&io, "pipeline_noise");
        write(
            &noise,
            vec![("noise", n, Data::F32(io_f32(&io, "pipeline_noise")))],
            None,
        );
        ok(&paravla(&[
            "act",
            "--policy",
            fx.join("policy").to_str().unwrap(),
            "--obs",
            obs.to_str().unwrap(),
            "--noise",
            noise.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]));
        let (cs, chunk) = f32s(&out, "chunk");
        let want = {
            let bytes = std::fs::read(fx.join("io.safetensors")).unwrap();
            let io = safetensors::SafeTensors::deserialize(&bytes).unwrap();
            testkit::st::f32s(&io, "pipeline_actions")
        };
        assert_eq!(cs[0], b);
        let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
        let err = chunk
            .iter()
            .zip(&want)
            .fold(0f32, |m, (g, w)| m.max((g - w).abs()));
        assert!(
            err / scale < 1e-4,
            "{name}: act chunk {:.3e} of max |ref|",
            err / scale
        );
    }
    let _ = std::fs::remove_dir_all(&d);
}

/// `eval --routes`: a GSR policy runs each route-conflict condition closed loop, its results
/// file named by the condition; a single-route policy and a malformed condition are refused.
#[test]
fn eval_routes_runs_route_conflict_conditions() {
    let d = tmp("routes");
    let ck = d.join("gsr");
    init_smolvla(&ck, "gsr");
    let assets = common::assets();
    let eval = |routes: &str, policy: &Path, out: &Path| {
        paravla(&[
            "eval",
            "--suite",
            "libero-goal",
            "--task",
            "1,8",
            "--trials-per-task",
            "1",
            "--envs",
            "2",
            "--max-steps",
            "8",
            "--policy",
            policy.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--assets",
            &assets,
            "--quiet",
            "--routes",
            routes,
        ])
    };
    for cond in ["w/c", "neutral/off"] {
        let out = d.join(format!("{}.jsonl", cond.replace('/', "-")));
        ok(&eval(cond, &ck, &out));
        assert_eq!(std::fs::read_to_string(&out).unwrap().lines().count(), 2);
        let meta = std::fs::read_to_string(out.with_extension("jsonl.meta.json")).unwrap();
        assert!(meta.contains(&format!("routes {cond}")), "{meta}");
    }
    let o = eval("x/c", &ck, &d.join("bad.jsonl"));
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("NATIVE/TEXT"));
    let native = d.join("native");
    init_smolvla(&native, "native");
    let o = eval("w/c", &native, &d.join("native.jsonl"));
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("one language route"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn eval_trace_holds_what_the_policy_saw_and_replays_exactly() {
    let d = tmp("eval-trace");
    let ck = init_tiny(&d);
    let (out, trace) = (d.join("r.jsonl"), d.join("trace"));
    ok(&common::in_scene(&[
        "eval",
        "--suite",
        "libero-goal",
        "--task",
        "8",
        "--limit",
        "1",
        "--max-steps",
        "12",
        "--policy",
        ck.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--trace",
        trace.to_str().unwrap(),
        "--quiet",
    ]));
    let key = "put_the_bowl_on_the_plate_init0";
    let ep = testkit::json(&trace.join(key).join("episode.json"));
    assert_eq!(ep["episode_key"], key);
    assert_eq!(ep["steps"], 12);
    assert_eq!(ep["init_state"], 0);
    assert_eq!(ep["seed"], testkit::jsonl(&out)[0]["seed"]);
    let states = ep["states"].as_array().unwrap();
    assert_eq!(states.len(), 12);
    let calls: Vec<u64> = ep["calls"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_u64().unwrap())
        .collect();
    assert!(
        calls[0] == 0 && calls.windows(2).all(|w| w[0] < w[1]) && calls.len() >= 2,
        "{calls:?}"
    );

    // the executed actions, wait steps first, replay to the same states bit for bit
    let actions = trace.join(key).join("actions.json");
    let acts = testkit::json(&actions);
    let acts = acts.as_array().unwrap();
    assert_eq!(acts.len(), 10 + 12);
    assert!(acts[..10]
        .iter()
        .all(|a| a == &serde_json::json!([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])));
    let replay = d.join("replay.json");
    ok(&common::in_scene(&[
        "sim",
        "replay",
        "--task",
        "8",
        "--init-state",
        "0",
        "--actions",
        actions.to_str().unwrap(),
        "--out",
        replay.to_str().unwrap(),
    ]));
    let rows = testkit::json(&replay);
    for (k, s) in states.iter().enumerate() {
        // row 0 is the reset, rows 1..=10 the wait steps
        assert_eq!(&rows[11 + k]["obs"], s, "policy step {k}");
    }

    // each call's picture: the agent-view and the wrist frame the policy saw, side by side; the
    // first is the policy view `sim render` makes of the state after the 10 wait steps
    for c in &calls {
        assert!(
            trace.join(key).join(format!("call{c:03}.png")).is_file(),
            "call {c}"
        );
    }
    let (w, h, pic) = read_png(&trace.join(key).join("call000.png"));
    assert_eq!(w, 2 * h);
    for (half, cam) in ["agentview", "robot0_eye_in_hand"].iter().enumerate() {
        let png = d.join(format!("{cam}.png"));
        common::first_policy_view("8", cam, h, &png);
        let (_, _, want) = read_png(&png);
        let got: Vec<u8> = (0..h)
            .flat_map(|r| pic[(r * w + half * h) * 3..(r * w + half * h + h) * 3].to_vec())
            .collect();
        assert!(
            got == want,
            "{cam}: the traced frame differs from sim render's"
        );
    }
    let _ = std::fs::remove_dir_all(&d);
}

/// An 8-bit RGB PNG: (width, height, pixels top row first).
fn read_png(p: &Path) -> (usize, usize, Vec<u8>) {
    let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(p).unwrap()));
    let mut r = dec.read_info().unwrap();
    let mut buf = vec![0; r.output_buffer_size().unwrap()];
    let info = r.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgb, "{}", p.display());
    buf.truncate(info.buffer_size());
    (info.width as usize, info.height as usize, buf)
}
