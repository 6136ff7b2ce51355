//! The evaluator's tests: metrics, results integrity, parsers: one test binary whose modules are
//! the files beside this one (one link and one set of adapter contexts for all of them, instead of
//! one per file).

mod fuzz_parsers;
mod integrity;
mod metrics;
