#![allow(dead_code, unused_imports)]
//! The `paravla` binary for the CLI tests, over the test kit.

use std::process::{Command, Output};

pub use testkit::cli::text;
pub use testkit::{fixtures, shared, tmp, Cli};

pub fn cli() -> Cli {
    Cli::new(env!("CARGO_BIN_EXE_paravla"))
}

/// The output of `paravla args`.
pub fn paravla(args: &[&str]) -> Output {
    cli().output(args)
}

/// (success, stdout, stderr) of `paravla args`.
pub fn run(args: &[&str]) -> (bool, String, String) {
    let o = paravla(args);
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// stdout of a call that succeeded (stdout and stderr in the failure).
pub fn ok(o: &Output) -> String {
    assert!(o.status.success(), "paravla failed:\n{}", text(o));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// The LIBERO asset folder the commands that load the scene are given.
pub fn assets() -> String {
    testkit::libero_assets().display().to_string()
}

/// `paravla args --assets DIR` (commands that load the scene).
pub fn in_scene(args: &[&str]) -> Output {
    Cli::with(env!("CARGO_BIN_EXE_paravla"), &["--assets", &assets()]).output(args)
}

/// The first frame an evaluated policy sees of `task`'s init state 0 from `camera`, `size`²:
/// `sim render` after the 10 wait steps, rotated as policies read it, written to `png`.
pub fn first_policy_view(task: &str, camera: &str, size: usize, png: &std::path::Path) {
    ok(&in_scene(&[
        "sim",
        "render",
        "--task",
        task,
        "--init-state",
        "0",
        "--wait-steps",
        "10",
        "--camera",
        camera,
        "--size",
        &size.to_string(),
        "--policy-view",
        "--out",
        png.to_str().unwrap(),
    ]));
}

/// `paravla args --assets DIR --quiet` as a command (runs that are killed or interrupted).
pub fn quiet_in_scene(args: &[&str]) -> Command {
    Cli::with(
        env!("CARGO_BIN_EXE_paravla"),
        &["--assets", &assets(), "--quiet"],
    )
    .command(args)
}

/// `paravla init paravla --config tiny` into `d/ck` with the shared test tokenizer, adaLN
/// modulation std 0.2 and `seed`, plus `extra` arguments.
pub fn init_tiny(d: &std::path::Path, seed: u64, extra: &[&str]) -> std::path::PathBuf {
    let ck = d.join("ck");
    let tok = shared().join("fixtures/models/tokenizer/tokenizer.json");
    let seed = seed.to_string();
    let mut args = vec![
        "init",
        "paravla",
        "--config",
        "tiny",
        "--out",
        ck.to_str().unwrap(),
        "--tokenizer",
        tok.to_str().unwrap(),
        "--ada-std",
        "0.2",
        "--seed",
        &seed,
    ];
    args.extend_from_slice(extra);
    ok(&paravla(&args));
    ck
}

/// robosuite's recorded actions for task 6, init state 0, fixture episode 0 (= LIBERO-Goal
/// episode put_the_cream_cheese_in_the_bowl_init0) after its 10 wait steps: its first success
/// is 90 policy steps in.
pub fn robosuite_task6_actions() -> Vec<Vec<f64>> {
    let bytes = std::fs::read(
        shared()
            .join("libero/reference/scripted_task6_arm_pick_place_cheese_into_bowl.safetensors"),
    )
    .unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let a: Vec<f64> = st
        .tensor("actions")
        .unwrap()
        .data()
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
        .collect();
    a.chunks_exact(7).skip(10).map(<[f64]>::to_vec).collect()
}
