//! The `paravla` binary end to end.

use crate::common;
use common::{assets, in_scene, run, shared};

#[test]
fn info_reports_the_vulkan_adapter_as_json() {
    let (ok, out, err) = run(&["info", "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let want = std::env::var("PARAVLA_EXPECT_BACKEND").unwrap_or_else(|_| "vulkan".into());
    assert_eq!(
        v["chosen"]["backend"].as_str().unwrap().to_lowercase(),
        want
    );
    assert!(v["adapters"].as_array().unwrap().len() >= 1);
    // the kernel choices (rows/separate on CPU adapters, tiles/fused on GPUs) are stated
    let device = v["chosen"]["device type"].as_str().unwrap_or("");
    let attention = v["chosen"]["attention"].as_str().unwrap();
    let norms = v["chosen"]["norms"].as_str().unwrap();
    let sublayers = v["chosen"]["attention sub-layers"].as_str().unwrap();
    let weights = v["chosen"]["weights"].as_str().unwrap();
    let reductions = v["chosen"]["reductions"].as_str().unwrap();
    let norm_backward = v["chosen"]["norm backward"].as_str().unwrap();
    let subgroups = v["chosen"]["subgroups"] == "yes";
    if device == "Cpu" {
        assert!(weights.starts_with("as stored"), "{weights}");
        assert!(
            norm_backward.starts_with("one invocation per row"),
            "{norm_backward}"
        );
        assert!(reductions.starts_with("workgroup tree"), "{reductions}");
        assert!(
            attention.starts_with("rows")
                && norms.starts_with("separate")
                && sublayers.starts_with("separate"),
            "{attention} / {norms} / {sublayers}"
        );
    } else {
        assert!(
            norm_backward.starts_with("a workgroup per row"),
            "{norm_backward}"
        );
        assert_eq!(
            reductions.starts_with("subgroup"),
            subgroups,
            "{reductions}"
        );
        assert!(
            attention.starts_with("tiles")
                && norms.starts_with("fused")
                && sublayers.starts_with("one dispatch"),
            "{attention} / {norms} / {sublayers}"
        );
    }
    assert!(v["chosen"]["max storage binding"]
        .as_str()
        .unwrap()
        .ends_with(" B"));
}

#[test]
fn bench_kernels_prints_gpu_and_cpu_figures() {
    let (ok, out, err) = run(&[
        "bench",
        "kernels",
        "--filter",
        "expert-a",
        "--min-time",
        "0.01",
        "--json",
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let cases = v["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 6, "the six expert-a shapes");
    for c in cases {
        assert!(
            c["gpu_gflops"].as_f64().unwrap() > 0.0 && c["cpu_gflops"].as_f64().unwrap() > 0.0,
            "{c}"
        );
        assert_eq!(c["dispatches_per_op"], 1);
    }
    assert_eq!(
        cases[1]["flop"].as_f64().unwrap(),
        2.0 * 16.0 * 1152.0 * 384.0
    );
}

#[test]
fn unknown_backend_is_a_clear_error() {
    let (ok, _, err) = run(&["info", "--backend", "cuda"]);
    assert!(!ok);
    assert!(err.contains("unknown backend `cuda`"), "{err}");
}

fn assets_args() -> Vec<String> {
    vec!["--assets".into(), assets()]
}

#[test]
fn sim_replay_writes_one_row_per_step() {
    let dir = std::env::temp_dir().join(format!("paravla-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let actions = dir.join("actions.json");
    let out = dir.join("out.json");
    let acts: Vec<[f64; 7]> = (0..12)
        .map(|i| {
            if i < 10 {
                [0., 0., 0., 0., 0., 0., -1.]
            } else {
                [0.5, 0., -0.3, 0., 0., 0.2, 1.]
            }
        })
        .collect();
    std::fs::write(&actions, serde_json::to_string(&acts).unwrap()).unwrap();
    let mut args: Vec<String> = [
        "sim",
        "replay",
        "--task",
        "open the middle drawer of the cabinet",
        "--init-state",
        "3",
        "--actions",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    args.push(actions.display().to_string());
    args.push("--out".into());
    args.push(out.display().to_string());
    args.extend(assets_args());
    let (ok, _, err) = run(&args.iter().map(|s| s.as_str()).collect::<Vec<_>>());
    assert!(ok, "{err}");
    let rows: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(rows.len(), 13);
    assert_eq!(rows[0]["state"].as_array().unwrap().len(), 79);
    assert_eq!(rows[5]["obs"].as_array().unwrap().len(), 8);
    // time advances 0.05 s per control step
    let t = |r: usize| rows[r]["state"][0].as_f64().unwrap();
    assert!((t(12) - t(0) - 0.6).abs() < 1e-9);
    // the last two actions moved the end effector
    assert_ne!(rows[10]["obs"], rows[12]["obs"]);
    // bad actions are refused with the file and row named
    std::fs::write(&actions, "[[0,0,0,0,0,0,-1],[1,2]]").unwrap();
    let (ok, _, err) = run(&args.iter().map(|s| s.as_str()).collect::<Vec<_>>());
    assert!(
        !ok && err.contains("row 1") && err.contains("expected 7"),
        "{err}"
    );
}

#[test]
fn sim_success_reproduces_liberos_predicate_answers() {
    let bytes = std::fs::read(shared().join("libero/reference/predicates.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let f64s = |n: &str| -> Vec<f64> {
        st.tensor(n)
            .unwrap()
            .data()
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
            .collect()
    };
    let states = f64s("states");
    let tasks: Vec<i64> = st
        .tensor("task_id")
        .unwrap()
        .data()
        .chunks_exact(8)
        .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
        .collect();
    let eps: Vec<i64> = st
        .tensor("fixture_pose_episode_index")
        .unwrap()
        .data()
        .chunks_exact(8)
        .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
        .collect();
    let want = st.tensor("check_success").unwrap().data().to_vec();
    let dir = std::env::temp_dir().join(format!("paravla-cli-s-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for task in [1i64, 5, 9] {
        let rows: Vec<usize> = (0..tasks.len()).filter(|&i| tasks[i] == task).collect();
        let items: Vec<serde_json::Value> = rows.iter().map(|&i| serde_json::json!({"state": &states[i * 79..(i + 1) * 79], "fixture_episode": eps[i]})).collect();
        let file = dir.join(format!("states{task}.json"));
        std::fs::write(&file, serde_json::to_string(&items).unwrap()).unwrap();
        let mut args = vec![
            "sim".to_string(),
            "success".into(),
            "--task".into(),
            task.to_string(),
            "--states".into(),
            file.display().to_string(),
        ];
        args.extend(assets_args());
        let (ok, out, err) = run(&args.iter().map(|s| s.as_str()).collect::<Vec<_>>());
        assert!(ok, "{err}");
        let got: Vec<bool> = serde_json::from_str(&out).unwrap();
        let expect: Vec<bool> = rows.iter().map(|&i| want[i] == 1).collect();
        assert_eq!(got, expect, "task {task}");
    }
}

#[test]
fn sim_render_writes_a_png_of_the_requested_size() {
    let out = std::env::temp_dir().join(format!("paravla-render-{}.png", std::process::id()));
    let mut args: Vec<String> = [
        "sim",
        "render",
        "--task",
        "0",
        "--init-state",
        "2",
        "--camera",
        "robot0_eye_in_hand",
        "--size",
        "224",
        "--out",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    args.push(out.display().to_string());
    args.extend(assets_args());
    let (ok, _, err) = run(&args.iter().map(|s| s.as_str()).collect::<Vec<_>>());
    assert!(ok, "{err}");
    let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&out).unwrap()));
    let mut reader = dec.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(
        (info.width, info.height, info.color_type),
        (224, 224, png::ColorType::Rgb)
    );
    let px = &buf[..info.buffer_size()];
    assert!(px.iter().any(|&v| v != px[0]), "blank frame");
    let mut bad = args.clone();
    let i = bad.iter().position(|a| a == "robot0_eye_in_hand").unwrap();
    bad[i] = "frontcam".into();
    let (ok, _, err) = run(&bad.iter().map(|s| s.as_str()).collect::<Vec<_>>());
    assert!(!ok && err.contains("unknown camera `frontcam`"), "{err}");
}

#[test]
fn out_of_range_sizes_and_task_ids_are_named() {
    let (ok, _, err) = run(&[
        "encode-image",
        "--encoder",
        "x",
        "--size",
        "0",
        "--out",
        "y",
    ]);
    assert!(!ok && err.contains("'0' for '--size <SIZE>'"), "{err}");
    let o = in_scene(&[
        "eval",
        "--suite",
        "libero-goal",
        "--task",
        "10",
        "--out",
        "unused.jsonl",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("--task 10: LIBERO-Goal has tasks 0..=9"),
        "{err}"
    );
}

#[test]
fn an_unstable_replay_exits_non_zero_naming_the_step() {
    // an init state with a huge qpos: MuJoCo warns (bad qpos) and resets at the first step
    let d = std::env::temp_dir().join(format!("paravla-unstable-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let mut state = vec![0.0f64; 79];
    state[1] = 1e300;
    let (s, acts, out) = (d.join("s.json"), d.join("a.json"), d.join("rows.json"));
    std::fs::write(&s, serde_json::to_string(&state).unwrap()).unwrap();
    std::fs::write(
        &acts,
        "[[0,0,0,0,0,0,-1],[0,0,0,0,0,0,-1],[0,0,0,0,0,0,-1]]",
    )
    .unwrap();
    let o = in_scene(&[
        "sim",
        "replay",
        "--task",
        "7",
        "--state",
        s.to_str().unwrap(),
        "--actions",
        acts.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(err.contains("step 0") && err.contains("bad qpos"), "{err}");
    let _ = std::fs::remove_dir_all(&d);
}
