//! LIBERO-Goal and LIBERO-Para evaluation: episode sets, the batched policy–simulator runner,
//! resumable JSONL results, the benchmark's metrics and reports.
//! Metrics: docs/metrics.md; results files: docs/results.md.

pub mod demos;
pub mod episodes;
pub mod error;
pub mod metrics;
pub mod offline;
pub mod report;
pub mod results;
pub mod routes;

pub use episodes::{Episode, Filter, Suite};
pub use error::{Error, Result};
pub mod policies;
pub mod probe;
pub mod runner;
pub mod scripted;
pub mod subspace;
pub mod trace;
