//! `scripts/device-bench.sh run --local`: the GPU machine's one prepared script, run here at
//! tiny sizes on this machine's adapter with the test build's binary, so that it works the
//! first time it meets a GPU (issue #18).

use crate::common;
use common::tmp;

use std::process::Command;

#[test]
fn device_bench_runs_every_step_locally_and_writes_its_summary() {
    let dir = tmp("devbench");
    // a prepared folder as `prepare` leaves it, with this build's binary (libmujoco and the
    // LIBERO assets come from the test environment: scripts/env.sh)
    let prepared = dir.join("prepared");
    std::fs::create_dir_all(prepared.join("lib")).unwrap();
    std::os::unix::fs::symlink(env!("CARGO_BIN_EXE_paravla"), prepared.join("paravla")).unwrap();
    let out = dir.join("out");
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let o = Command::new("bash")
        .arg(root.join("scripts/device-bench.sh"))
        .args(["run", "--local"])
        .env("DEVBENCH_DIR", &prepared)
        .env("OUT", &out)
        .env("PARAVLA_LIBERO_ASSETS", testkit::libero_assets())
        .output()
        .unwrap();
    let log = format!(
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "device-bench failed:\n{log}");

    let s = testkit::json(&out.join("summary.json"));
    let steps = s["steps"].as_object().unwrap();
    for name in [
        "info",
        "kernels-f32",
        "kernels-f16",
        "policy",
        "policy-f16",
        "train",
        "train-vision",
        "serve",
        "eval-scripted",
        "eval-paravla",
    ] {
        assert_eq!(steps[name]["status"], "ok", "{name}:\n{log}");
        assert!(steps[name]["result"].is_object(), "{name} wrote no JSON");
    }
    // every kernel choice side by side: 8 modes (× 1 batch size locally), one submit each, and the
    // fused sub-layers always fewer dispatches than the separate ops with the same norms
    let rows = steps["policy"]["result"]["results"].as_array().unwrap();
    assert_eq!(rows.len(), 8);
    for r in rows {
        assert_eq!(r["submits"], 1);
        if r["sublayers"] == "fused" {
            let twin = rows
                .iter()
                .find(|t| {
                    t["sublayers"] == "separate"
                        && t["norms"] == r["norms"]
                        && t["attention"] == r["attention"]
                        && t["batch"] == r["batch"]
                })
                .unwrap();
            assert!(r["dispatches"].as_u64() < twin["dispatches"].as_u64());
        }
    }
    assert_eq!(steps["policy-f16"]["result"]["dtype"], "F16");
    // the vision-training step: DINOv2's last 2 blocks forward and backward on top of the
    // expert's step, one submit, more dispatches at every batch size
    let (train, vision) = (&steps["train"]["result"], &steps["train-vision"]["result"]);
    assert_eq!(train["vision_blocks"], 0);
    assert_eq!(vision["vision_blocks"], 2);
    let (tr, vr) = (
        train["rows"].as_array().unwrap(),
        vision["rows"].as_array().unwrap(),
    );
    assert_eq!(tr.len(), vr.len());
    for (t, v) in tr.iter().zip(vr) {
        assert_eq!(t["batch"], v["batch"]);
        assert_eq!(v["submits"], 1);
        assert!(v["dispatches"].as_u64() > t["dispatches"].as_u64(), "{v}");
    }
    // the subgroup reductions beside the tree where the adapter has subgroups (lavapipe's
    // Vulkan driver does): the same dispatches, one submit
    if steps["info"]["result"]["chosen"]["subgroups"] == "yes" {
        for name in ["policy-reductions", "train-reductions"] {
            assert_eq!(steps[name]["status"], "ok", "{name}:\n{log}");
        }
        let rows = steps["policy-reductions"]["result"]["results"]
            .as_array()
            .unwrap();
        assert_eq!(rows.len(), 2);
        for r in rows.iter().filter(|r| r["reductions"] == "subgroups") {
            let tree = rows
                .iter()
                .find(|t| t["reductions"] == "tree" && t["batch"] == r["batch"])
                .unwrap();
            assert_eq!(r["dispatches"], tree["dispatches"]);
            assert_eq!(r["submits"], 1);
        }
    } else {
        assert!(steps["policy-reductions"]["status"]
            .as_str()
            .unwrap()
            .starts_with("skipped"));
    }
    for name in ["eval-scripted", "eval-paravla"] {
        let e = &steps[name]["result"];
        assert_eq!(e["episodes"], 2, "{name}: {e}");
        assert!(e["episodes_per_minute"].as_f64().unwrap() > 0.0);
    }
    let md = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert!(
        md.contains("episodes per minute") && md.contains("| policy | ok |"),
        "{md}"
    );
}
