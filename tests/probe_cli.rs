//! `paravla probe score` against an independent numpy implementation of the audit's formulas
//! (tests/reference/probe_score.py), and `paravla probe audit`, `patch` and `subspace` end to
//! end on tiny ParaVLA checkpoints (the subspace's estimation against
//! tests/reference/wording_subspace.py).

use std::collections::HashMap;
use std::path::Path;

use crate::common;
use common::{in_scene, ok, paravla, tmp};

fn numpy_reference(file: &Path) -> serde_json::Value {
    python_reference("probe_score.py", file)
}

fn python_reference(script: &str, file: &Path) -> serde_json::Value {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let site = root.join("third_party/reference-python");
    assert!(
        site.join("numpy").is_dir(),
        "{} is missing: run scripts/setup_reference.sh",
        site.display()
    );
    let o = std::process::Command::new("python3")
        .arg(root.join("tests/reference").join(script))
        .arg(file)
        .env("PYTHONPATH", &site)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", testkit::cli::text(&o));
    serde_json::from_slice(&o.stdout).unwrap()
}

#[test]
fn probe_score_matches_numpy_on_random_arrays() {
    use rand::{Rng, SeedableRng};
    use safetensors::tensor::TensorView;
    use safetensors::Dtype;
    let d = tmp("probe-score");
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    let (m, k, c, a) = (13usize, 10usize, 5usize, 7usize);
    let mut r = |n: usize| -> Vec<f64> { (0..n).map(|_| rng.random_range(-1.0..1.0)).collect() };
    let canonical = r(m * k * c * a);
    // paraphrases near their own task's canonical chunk, some nearer another task's
    let paraphrase: Vec<f64> = (0..m)
        .flat_map(|n| {
            let y = n % k;
            canonical[(n * k + y) * c * a..(n * k + y + 1) * c * a].to_vec()
        })
        .zip(r(m * c * a))
        .map(|(x, e)| x + 2.5 * e)
        .collect();
    let wrong = r(m * c * a);
    let mean: Vec<f64> = r(c * a).iter().map(|v| 0.1 * v).collect();
    let patched = r(m * c * a);
    let label: Vec<i64> = (0..m as i64).map(|n| n % k as i64).collect();
    let b = |v: &[f64]| bytemuck::cast_slice::<f64, u8>(v).to_vec();
    let data = [
        ("canonical", vec![m, k, c, a], b(&canonical), Dtype::F64),
        ("paraphrase", vec![m, c, a], b(&paraphrase), Dtype::F64),
        ("wrong", vec![m, c, a], b(&wrong), Dtype::F64),
        ("mean", vec![c, a], b(&mean), Dtype::F64),
        ("patched", vec![m, c, a], b(&patched), Dtype::F64),
        (
            "label",
            vec![m],
            bytemuck::cast_slice(&label).to_vec(),
            Dtype::I64,
        ),
    ];
    let views: Vec<(&str, TensorView)> = data
        .iter()
        .map(|(n, s, bytes, dt)| (*n, TensorView::new(*dt, s.clone(), bytes).unwrap()))
        .collect();
    let file = d.join("a.safetensors");
    safetensors::serialize_to_file(views, None::<HashMap<String, String>>, &file).unwrap();
    let got: serde_json::Value = serde_json::from_str(&ok(&paravla(&[
        "probe",
        "score",
        "--actions",
        file.to_str().unwrap(),
        "--json",
    ])))
    .unwrap();
    let want = numpy_reference(&file);
    for key in [
        "retrieval_at_1",
        "R",
        "delta_para",
        "delta_wrong",
        "ratio",
        "gap",
        "recovery",
    ] {
        let (g, w) = (got[key].as_f64().unwrap(), want[key].as_f64().unwrap());
        assert!(
            (g - w).abs() <= 1e-9 * w.abs().max(1.0),
            "{key}: {g} vs numpy {w}"
        );
    }
    assert_eq!(got["n"], 13);
    // retrieval is neither 0 nor 1 here: the comparison covers the argmin
    let r1 = got["retrieval_at_1"].as_f64().unwrap();
    assert!(r1 > 0.0 && r1 < 1.0, "{got}");
    // a bad file names the tensor
    let o = paravla(&[
        "probe",
        "score",
        "--actions",
        d.join("nope.safetensors").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
}

#[test]
fn probe_audit_runs_end_to_end_on_a_tiny_checkpoint() {
    let d = tmp("probe-audit");
    let ck = common::init_tiny(&d, 3, &["--image-size", "56"]);
    let out = d.join("audit");
    ok(&in_scene(&[
        "probe",
        "audit",
        "--policy",
        ck.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--inits",
        "0-1",
        "--mean-inits",
        "2",
        "--quiet",
    ]));
    let report = testkit::json(&out.join("audit.json"));
    // the sampled chunk, the velocity trace, then the expert's capture points in depth order
    let points = report["points"].as_array().unwrap();
    assert_eq!(points[0]["point"], "action chunk");
    assert_eq!(points[1]["point"], "velocity trace");
    let hidden: Vec<&str> = points[2..]
        .iter()
        .map(|p| p["point"].as_str().unwrap())
        .collect();
    assert_eq!(hidden.first(), Some(&"hidden block0"), "{hidden:?}");
    assert_eq!(hidden.last(), Some(&"hidden final_norm"), "{hidden:?}");
    assert!(hidden.contains(&"hidden block1"), "{hidden:?}");
    let svg = std::fs::read_to_string(out.join("audit.svg")).unwrap();
    assert!(svg.contains("<polyline") && svg.contains("final_norm"));
    for point in report["points"].as_array().unwrap() {
        let scores = &point["scores"];
        assert_eq!(scores["n"], 20, "{report}");
        let r = scores["R"].as_f64().unwrap();
        assert!(r.is_finite() && (-1.0..=1.0).contains(&r), "{report}");
        // the saved arrays rescore to the same numbers, in paravla and in numpy
        let file = out.join(point["file"].as_str().unwrap());
        let again: serde_json::Value = serde_json::from_str(&ok(&paravla(&[
            "probe",
            "score",
            "--actions",
            file.to_str().unwrap(),
            "--json",
        ])))
        .unwrap();
        assert_eq!(&again, scores);
        let want = numpy_reference(&file);
        let (g, w) = (again["R"].as_f64().unwrap(), want["R"].as_f64().unwrap());
        assert!((g - w).abs() < 1e-9, "{g} vs {w}");
    }
    assert_ne!(report["points"][0]["scores"], report["points"][1]["scores"]);
    assert!(std::fs::read_to_string(out.join("audit.md"))
        .unwrap()
        .contains("Retrieval@1"));
    // the test cases and the mean's corpus must be disjoint
    let o = in_scene(&[
        "probe",
        "audit",
        "--policy",
        ck.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--inits",
        "0-1",
        "--mean-inits",
        "1",
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("disjoint"));
}

/// Activation patching at the text route of a tiny checkpoint: the identity patch changes no
/// bit; patching every block's text K/V from the other instruction gives that instruction's
/// chunk (recovery and task control 1); one block alone lies in between; a policy without
/// patch points is refused by name.
#[test]
fn probe_patch_is_exact_at_the_identity_and_the_whole_route() {
    let d = tmp("probe-patch");
    let ck = common::init_tiny(&d, 4, &["--image-size", "56"]);
    let out = d.join("patch");
    ok(&in_scene(&[
        "probe",
        "patch",
        "--policy",
        ck.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--inits",
        "0",
        "--quiet",
    ]));
    let report = testkit::json(&out.join("patch.json"));
    let points = report["points"].as_array().unwrap();
    let names: Vec<&str> = points
        .iter()
        .map(|p| p["point"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["text_kv", "block0.text_kv", "block1.text_kv"]);
    for p in points {
        assert_eq!(p["n"], 10);
        assert_eq!(p["identity"].as_f64().unwrap(), 0.0, "{p}");
        assert!(
            p["d_para"].as_f64().unwrap() > 0.0,
            "the paraphrase changes the chunk: {p}"
        );
    }
    let whole = &points[0];
    assert!(whole["d_patched"].as_f64().unwrap() < 1e-6, "{whole}");
    assert!(whole["d_controlled"].as_f64().unwrap() < 1e-6, "{whole}");
    assert!(
        (whole["recovery"].as_f64().unwrap() - 1.0).abs() < 1e-6,
        "{whole}"
    );
    for p in &points[1..] {
        let r = p["recovery"].as_f64().unwrap();
        assert!(
            r.is_finite() && r < 1.0 - 1e-6,
            "one block alone is not the whole route: {p}"
        );
    }
    assert!(std::fs::read_to_string(out.join("patch.md"))
        .unwrap()
        .contains("| block1.text_kv |"));
    let svg = std::fs::read_to_string(out.join("patch.svg")).unwrap();
    assert!(svg.contains("<rect") && svg.contains(">block1.text_kv</text>"));
    let o = in_scene(&[
        "probe",
        "patch",
        "--policy",
        "noop",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("no patch points"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let o = in_scene(&[
        "probe",
        "patch",
        "--policy",
        ck.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--points",
        "block9.text_kv",
    ]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("no patch point `block9.text_kv`"));
}

/// The wording subspace on a tiny checkpoint (5 task-disjoint folds, k = 4): the directions
/// and the feature shift left recomputed in numpy from the written features; no removal
/// leaves the chunks as they are; `eval --remove-subspace` runs closed loop under the
/// directions as a run of its own; policies and points without features are refused by name.
#[test]
fn probe_subspace_matches_numpy_and_is_exact_without_removal() {
    let d = tmp("probe-subspace");
    let ck = common::init_tiny(&d, 5, &["--image-size", "56"]);
    let out = d.join("subspace");
    let run = |extra: &[&str]| {
        let mut args = vec![
            "probe",
            "subspace",
            "--policy",
            ck.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--inits",
            "0",
            "--k",
            "4",
            "--paraphrases-per-task",
            "6",
            "--quiet",
        ];
        args.extend_from_slice(extra);
        in_scene(&args)
    };
    ok(&run(&[]));
    let report = testkit::json(&out.join("subspace.json"));
    let scores = report["scores"].as_array().unwrap();
    let names: Vec<&str> = scores
        .iter()
        .map(|s| s["condition"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["none", "wording", "random", "task"]);
    for s in scores {
        assert_eq!(s["n"], 10, "5 folds × 2 held-out tasks × 1 init state: {s}");
        assert!(s["gap"].as_f64().unwrap() > 0.0, "{s}");
    }
    assert_eq!(scores[0]["shift"].as_f64().unwrap(), 0.0);
    assert_eq!(scores[0]["left"].as_f64().unwrap(), 1.0);
    for s in &scores[1..] {
        assert!(
            s["shift"].as_f64().unwrap() > 0.0,
            "a removal moves the action: {s}"
        );
    }
    let folds = report["folds"].as_array().unwrap();
    assert_eq!(folds.len(), 5);
    for f in folds {
        assert_eq!(f["held_out"].as_array().unwrap().len(), 2);
        assert_eq!(f["pairs"], 48, "8 estimation tasks × 6 paraphrases: {f}");
        assert_eq!(f["wording"], 4);
    }
    let want = python_reference("wording_subspace.py", &out);
    for key in [
        "wording_projector_diff",
        "task_projector_diff",
        "random_orthonormal_err",
    ] {
        let v = want[key].as_f64().unwrap();
        assert!(v < 1e-8, "{key} = {v}: {want}");
    }
    for (f, fold) in folds.iter().enumerate() {
        assert_eq!(fold["task"], want[format!("fold{f}_task_rank")], "{want}");
    }
    for s in scores {
        let c = s["condition"].as_str().unwrap();
        let (g, w) = (
            s["left"].as_f64().unwrap(),
            want["left"][c].as_f64().unwrap(),
        );
        assert!((g - w).abs() < 1e-9, "{c}: left {g} vs numpy {w}");
    }
    assert!(std::fs::read_to_string(out.join("subspace.md"))
        .unwrap()
        .contains("| wording | 4 | 10 |"));
    let svg = std::fs::read_to_string(out.join("subspace.svg")).unwrap();
    assert!(svg.contains("<rect") && svg.contains(">wording</text>"));
    let err = |o: std::process::Output| String::from_utf8_lossy(&o.stderr).to_string();
    // closed loop: the episode runs under its fold's directions, a run of its own
    let results = d.join("removed.jsonl");
    let eval = |extra: &[&str]| {
        let mut args = vec![
            "eval",
            "--suite",
            "libero-goal",
            "--limit",
            "1",
            "--max-steps",
            "16",
            "--envs",
            "1",
            "--policy",
            ck.to_str().unwrap(),
            "--out",
            results.to_str().unwrap(),
            "--quiet",
        ];
        args.extend_from_slice(extra);
        in_scene(&args)
    };
    let e = err(eval(&[
        "--remove-subspace",
        out.to_str().unwrap(),
        "--removal",
        "words",
    ]));
    assert!(e.contains("wording, random or task"), "{e}");
    ok(&eval(&["--remove-subspace", out.to_str().unwrap()]));
    let meta = std::fs::read_to_string(d.join("removed.jsonl.meta.json")).unwrap();
    assert!(meta.contains("text removal"), "{meta}");
    assert!(
        !eval(&[]).status.success(),
        "a plain run resumed a results file made under a removal"
    );
    let e = err(run(&["--point", "block0"]));
    assert!(e.contains("no feature point `block0`"), "{e}");
    let e = err(run(&["--folds", "1"]));
    assert!(e.contains("1 folds"), "{e}");
    let e = err(in_scene(&[
        "probe",
        "subspace",
        "--policy",
        "noop",
        "--out",
        out.to_str().unwrap(),
    ]));
    assert!(e.contains("no feature points"), "{e}");
}
