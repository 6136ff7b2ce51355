//! Runs the `paravla` binary (its path is `env!("CARGO_BIN_EXE_paravla")` in the root
//! package's tests).

use std::process::{Command, Output};

pub struct Cli {
    bin: &'static str,
    /// Arguments appended to every call (e.g. `--assets DIR`).
    extra: Vec<String>,
}

impl Cli {
    pub fn new(bin: &'static str) -> Cli {
        Cli { bin, extra: vec![] }
    }

    /// The same binary with `args` appended to every call.
    pub fn with(bin: &'static str, args: &[&str]) -> Cli {
        Cli {
            bin,
            extra: args.iter().map(|s| s.to_string()).collect(),
        }
    }

    pub fn command(&self, args: &[&str]) -> Command {
        let mut c = Command::new(self.bin);
        c.args(args).args(&self.extra);
        c
    }

    pub fn output(&self, args: &[&str]) -> Output {
        self.command(args).output().expect("run paravla")
    }

    /// stdout of a call that must succeed (stdout and stderr in the failure).
    pub fn ok(&self, args: &[&str]) -> String {
        let o = self.output(args);
        assert!(o.status.success(), "paravla {args:?} failed:\n{}", text(&o));
        String::from_utf8_lossy(&o.stdout).into_owned()
    }

    /// stderr of a call that must fail.
    pub fn fails(&self, args: &[&str]) -> String {
        let o = self.output(args);
        assert!(
            !o.status.success(),
            "paravla {args:?} succeeded:\n{}",
            text(&o)
        );
        String::from_utf8_lossy(&o.stderr).into_owned()
    }
}

/// stdout then stderr.
pub fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}
