// Build script of the `paravla` binary: the libmujoco rpath (as every crate linking MuJoCo), and
// the source commit, so that `paravla --version` names the exact code that produced a result
// (scripts/reproduce_mini.sh records it in each model's training.json).
#[path = "rpath.rs"]
#[allow(dead_code)]
mod rpath;

use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    rpath::embed_mujoco_rpath();
    // Rerun when the commit moves or a source file changes (cargo scans directories
    // recursively), so a "+modified" mark appears and disappears with the tree's state.
    for path in [
        ".git/HEAD",
        "src",
        "engine",
        "policy",
        "data",
        "models",
        "sim",
        "eval",
        "train",
        "serve",
        "shaders",
        "Cargo.toml",
        "Cargo.lock",
    ] {
        println!("cargo::rerun-if-changed={path}");
    }
    if let Some(head) = git(&["symbolic-ref", "-q", "HEAD"]) {
        println!("cargo::rerun-if-changed=.git/{head}");
    }
    let commit = match git(&["rev-parse", "--short=12", "HEAD"]) {
        None => "unknown commit".to_string(),
        Some(c) => {
            // Only tracked files count (build outputs and scratch files are not the source);
            // no optional locks: a status that rewrote .git/index would not be read-only.
            let modified = git(&[
                "--no-optional-locks",
                "status",
                "--porcelain",
                "--untracked-files=no",
            ])
            .is_some_and(|s| !s.is_empty());
            format!("commit {c}{}", if modified { "+modified" } else { "" })
        }
    };
    println!("cargo::rustc-env=PARAVLA_BUILD_COMMIT={commit}");
}
