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

/// `paravla args --assets DIR --quiet` as a command (runs that are killed or interrupted).
pub fn quiet_in_scene(args: &[&str]) -> Command {
    Cli::with(
        env!("CARGO_BIN_EXE_paravla"),
        &["--assets", &assets(), "--quiet"],
    )
    .command(args)
}
