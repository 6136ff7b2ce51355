//! The command-line tests (the `paravla` binary end to end): one test binary whose modules are the
//! files beside this one (one link and one set of adapter contexts for all of them, instead of one
//! per file).

mod common;

mod cli;
mod demos_cli;
mod device_bench;
mod eval_cli;
mod models_cli;
mod policy_cli;
mod probe_cli;
mod recipe_cli;
mod serve_cli;
mod train_cli;
