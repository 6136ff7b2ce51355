//! The `paravla` binary end to end.

use std::process::Command;

fn paravla(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_paravla"))
        .args(args)
        .output()
        .expect("run paravla");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn info_reports_the_vulkan_adapter_as_json() {
    let (ok, out, err) = paravla(&["info", "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let want = std::env::var("PARAVLA_EXPECT_BACKEND").unwrap_or_else(|_| "vulkan".into());
    assert_eq!(
        v["chosen"]["backend"].as_str().unwrap().to_lowercase(),
        want
    );
    assert!(v["adapters"].as_array().unwrap().len() >= 1);
    assert!(v["chosen"]["max storage binding"]
        .as_str()
        .unwrap()
        .ends_with(" B"));
}

#[test]
fn bench_kernels_prints_gpu_and_cpu_figures() {
    let (ok, out, err) = paravla(&[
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
    let (ok, _, err) = paravla(&["info", "--backend", "cuda"]);
    assert!(!ok);
    assert!(err.contains("unknown backend `cuda`"), "{err}");
}
