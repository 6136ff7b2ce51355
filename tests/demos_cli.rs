//! `paravla demos record` and `paravla sim replay --demo`: a recorded scripted episode replays
//! to the same states and success, and is recorded again where a stopped run left its result
//! without its file; failures are counted and not saved.

use crate::common;
use common::{in_scene, text, tmp};

#[test]
fn a_recorded_demonstration_replays_to_its_success() {
    let d = tmp("ok");
    let record = || {
        in_scene(&[
            "demos",
            "record",
            "--tasks",
            "6",
            "--episodes-per-task",
            "1",
            "--envs",
            "1",
            "--out",
            d.to_str().unwrap(),
            "--quiet",
        ])
    };
    let o = record();
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        text(&o).contains("1 attempted, 1 saved, 0 failed"),
        "{}",
        text(&o)
    );
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("meta.json")).unwrap()).unwrap();
    assert_eq!(meta["per_task"]["6"]["saved"], 1);
    assert_eq!(meta["render_mode"], "exact", "{meta}");
    let file = d.join("episodes/put_the_cream_cheese_in_the_bowl_init0.safetensors");
    let bytes = std::fs::read(&file).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let t = st.tensor("action").unwrap().shape()[0];
    assert!(t > 20 && t < 300);
    assert_eq!(st.tensor("agentview").unwrap().shape(), [t, 224, 224, 3]);
    assert_eq!(st.tensor("wrist").unwrap().shape(), [t, 224, 224, 3]);
    assert_eq!(st.tensor("state").unwrap().shape(), [t, 8]);
    // frames are real renders, not blank
    let av = st.tensor("agentview").unwrap().data();
    let (lo, hi) = av
        .iter()
        .fold((255u8, 0u8), |(l, h), v| (l.min(*v), h.max(*v)));
    assert!(hi - lo > 100);
    let r = in_scene(&["sim", "replay", "--demo", file.to_str().unwrap()]);
    assert!(r.status.success(), "{}", text(&r));
    assert!(
        text(&r).contains("max |state − recorded| 0.00e0"),
        "{}",
        text(&r)
    );
    assert!(
        text(&r).contains(&format!("first at policy step Some({t})")),
        "{}",
        text(&r)
    );
    // a success whose file is gone (what a build that recorded results before writing the
    // episode's file left after a crash) is recorded again by a rerun, to the same bytes
    std::fs::remove_file(&file).unwrap();
    let o = record();
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        text(&o).contains("1 successful episodes have no saved file")
            && text(&o).contains("1 attempted, 1 saved, 0 failed"),
        "{}",
        text(&o)
    );
    // the same tensors and metadata (the header's key order is the writer's HashMap's)
    let again = std::fs::read(&file).unwrap();
    let st2 = safetensors::SafeTensors::deserialize(&again).unwrap();
    for name in ["action", "state", "agentview", "wrist"] {
        assert!(
            st.tensor(name).unwrap().data() == st2.tensor(name).unwrap().data(),
            "{name} differs"
        );
    }
    let meta_of = |b: &[u8]| {
        safetensors::SafeTensors::read_metadata(b)
            .unwrap()
            .1
            .metadata()
            .clone()
    };
    assert_eq!(meta_of(&bytes), meta_of(&again));
    // a tampered demonstration does not replay to its recording
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let meta = header.metadata().clone().unwrap();
    let mut action: Vec<f64> = bytemuck::pod_collect_to_vec(st.tensor("action").unwrap().data());
    for a in action.iter_mut().step_by(7) {
        *a = -*a;
    }
    let ab = bytemuck::cast_slice(&action).to_vec();
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = st
        .tensors()
        .into_iter()
        .map(|(n, v)| {
            if n == "action" {
                (
                    n,
                    safetensors::tensor::TensorView::new(v.dtype(), v.shape().to_vec(), &ab)
                        .unwrap(),
                )
            } else {
                (n, v)
            }
        })
        .collect();
    let bad = d.join("tampered.safetensors");
    safetensors::serialize_to_file(views, Some(meta), &bad).unwrap();
    let r = in_scene(&["sim", "replay", "--demo", bad.to_str().unwrap()]);
    assert!(!r.status.success(), "{}", text(&r));
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn failed_episodes_are_counted_not_saved() {
    let d = tmp("fail");
    let o = in_scene(&[
        "demos",
        "record",
        "--tasks",
        "8",
        "--episodes-per-task",
        "2",
        "--envs",
        "2",
        "--max-steps",
        "15",
        "--out",
        d.to_str().unwrap(),
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        text(&o).contains("2 attempted, 0 saved, 2 failed"),
        "{}",
        text(&o)
    );
    assert_eq!(std::fs::read_dir(d.join("episodes")).unwrap().count(), 0);
    assert_eq!(std::fs::read_to_string(d.join("index.jsonl")).unwrap(), "");
    // an unknown task is refused by name
    let o = in_scene(&[
        "demos",
        "record",
        "--tasks",
        "12",
        "--out",
        d.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(text(&o).contains("no task 12"), "{}", text(&o));
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn demonstrations_from_sampled_starts_name_and_keep_their_start() {
    let d = tmp("starts");
    let starts = d.join("starts.json");
    let o = in_scene(&[
        "sim",
        "sample-init",
        "--task",
        "6",
        "--seed",
        "2",
        "--count",
        "2",
        "--out",
        starts.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let rows: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(&starts).unwrap()).unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[1]["index"], 1);
    assert_eq!(rows[1]["seed"], 2);
    assert_eq!(rows[0]["state"].as_array().unwrap().len(), 79);
    for body in [
        "wooden_cabinet_1_main",
        "flat_stove_1_main",
        "wine_rack_1_main",
    ] {
        assert_eq!(
            rows[0]["fixture_poses"][body]["quat_wxyz"]
                .as_array()
                .unwrap()
                .len(),
            4
        );
    }
    let out = d.join("demos");
    let o = in_scene(&[
        "demos",
        "record",
        "--tasks",
        "6",
        "--starts",
        starts.to_str().unwrap(),
        "--episodes-per-task",
        "1",
        "--envs",
        "1",
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("1 attempted, 1 saved"), "{}", text(&o));
    let index = std::fs::read_to_string(out.join("index.jsonl")).unwrap();
    let line: serde_json::Value = serde_json::from_str(index.lines().next().unwrap()).unwrap();
    assert_eq!(line["start_index"], 0);
    let file = out.join(line["file"].as_str().unwrap());
    let bytes = std::fs::read(&file).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let meta = header.metadata().clone().unwrap();
    assert_eq!(meta["format"], "paravla-demos/2");
    assert_eq!(meta["start_file"], line["start_file"].as_str().unwrap());
    let kept: Vec<f64> = serde_json::from_str(&meta["start_state"]).unwrap();
    assert_eq!(serde_json::json!(kept), rows[0]["state"]);
    // the replay starts from the kept start and reproduces the recording exactly
    let r = in_scene(&["sim", "replay", "--demo", file.to_str().unwrap()]);
    assert!(r.status.success(), "{}", text(&r));
    assert!(
        text(&r).contains("max |state − recorded| 0.00e0"),
        "{}",
        text(&r)
    );
    // the same starts evaluated (`eval --starts`): canonical LIBERO-Goal episodes under the
    // demonstration's key, whatever --suite says
    let results = d.join("eval.jsonl");
    let o = in_scene(&[
        "eval",
        "--starts",
        starts.to_str().unwrap(),
        "--task",
        "6",
        "--policy",
        "scripted",
        "--envs",
        "2",
        "--out",
        results.to_str().unwrap(),
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        text(&o).contains("2 episodes of libero-goal from sampled starts"),
        "{}",
        text(&o)
    );
    let rows = testkit::jsonl(&results);
    assert_eq!(rows.len(), 2);
    for r in &rows {
        assert_eq!(r["suite"], "libero-goal");
        assert_eq!(r["instruction"], "put the cream cheese in the bowl");
    }
    assert!(
        rows.iter().any(|r| r["episode_key"] == line["key"]),
        "{rows:?} vs {}",
        line["key"]
    );
    // a starts file belongs to one task
    let o = in_scene(&[
        "demos",
        "record",
        "--tasks",
        "6,8",
        "--starts",
        starts.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ]);
    assert!(!o.status.success());
    assert!(text(&o).contains("exactly one task"), "{}", text(&o));
    let _ = std::fs::remove_dir_all(&d);
}

/// `--action-noise` (DART): the robot executes the expert's actions with Gaussian noise of the
/// given σ on the six end-effector dimensions while the file keeps the expert's actions as the
/// labels and what was sent as `executed_action` (format 3); the replay steps with the
/// executed ones and reproduces the recording; a folder refuses a resume with another σ.
#[test]
fn noisy_rollouts_keep_the_experts_labels_and_replay_exactly() {
    let d = tmp("dart");
    let record = |noise: &str| {
        in_scene(&[
            "demos",
            "record",
            "--tasks",
            "6",
            "--episodes-per-task",
            "1",
            "--envs",
            "1",
            "--size",
            "98",
            "--action-noise",
            noise,
            "--out",
            d.to_str().unwrap(),
            "--quiet",
        ])
    };
    let o = record("0.3");
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("1 attempted, 1 saved"), "{}", text(&o));
    let index = std::fs::read_to_string(d.join("index.jsonl")).unwrap();
    let line: serde_json::Value = serde_json::from_str(index.lines().next().unwrap()).unwrap();
    assert_eq!(line["action_noise"], 0.3);
    let file = d.join(line["file"].as_str().unwrap());
    let bytes = std::fs::read(&file).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let meta = header.metadata().clone().unwrap();
    assert_eq!(meta["format"], "paravla-demos/3");
    assert_eq!(meta["action_noise"], "0.3");
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let label: Vec<f64> = bytemuck::pod_collect_to_vec(st.tensor("action").unwrap().data());
    let sent: Vec<f64> = bytemuck::pod_collect_to_vec(st.tensor("executed_action").unwrap().data());
    assert_eq!(label.len(), sent.len());
    // the gripper as the expert commands it; the other dimensions moved by N(0, 0.3²), clipped
    let mut z = Vec::new();
    for (l, s) in label.chunks_exact(7).zip(sent.chunks_exact(7)) {
        assert_eq!(l[6], s[6]);
        for k in 0..6 {
            assert!(s[k].abs() <= 1.0, "{s:?}");
            if s[k].abs() < 1.0 {
                z.push((s[k] - l[k]) / 0.3);
            }
        }
    }
    let n = z.len() as f64;
    let mean = z.iter().sum::<f64>() / n;
    let sd = (z.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
    assert!(
        n > 100.0 && mean.abs() < 0.2 && (sd - 1.0).abs() < 0.15,
        "{n} {mean} {sd}"
    );
    // the replay steps with the executed actions and lands on every recorded state
    let r = in_scene(&["sim", "replay", "--demo", file.to_str().unwrap()]);
    assert!(r.status.success(), "{}", text(&r));
    assert!(
        text(&r).contains("max |state − recorded| 0.00e0"),
        "{}",
        text(&r)
    );
    // the folder holds σ = 0.3 rollouts: another σ is refused, naming the file
    let o = record("0");
    assert!(!o.status.success());
    assert!(
        text(&o).contains("meta.json was recorded with --action-noise 0.3"),
        "{}",
        text(&o)
    );
}
