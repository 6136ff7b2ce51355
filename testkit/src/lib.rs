//! paravla's test kit (dev-dependency only): what every test suite of the workspace shares
//! (the GPU parts behind the `gpu` feature, so the evaluator's and simulator's suites build
//! without wgpu).
//!
//! - **GPU contexts on every adapter.** [`ctx`] is the context of the adapter a test runs on;
//!   [`on_each_adapter`] runs a test body once per adapter selected by `PARAVLA_TEST_ADAPTERS`
//!   (unset: the default adapter only, as CI runs; `all`: every adapter wgpu lists, e.g.
//!   lavapipe and the machine's GPU; or comma-separated name fragments), naming the adapter in a
//!   failure. `scripts/conformance.sh` runs the kernel and model parity suites that way.
//! - **Data paths**: [`shared`] (`../shared` or `PARAVLA_SHARED`), [`fixtures`], [`libero_assets`],
//!   [`minilm`], [`openpi_python`], [`tmp`].
//! - **Closeness**: [`assert_close`] (relative to max |ref|, NaN-poisoned outputs caught),
//!   [`poisoned`], random inputs [`rng`] and [`rand_vec`].
//! - **safetensors**: [`st`].
//! - **The CLI**: [`Cli`] runs the `paravla` binary.

use std::path::PathBuf;

pub mod cli;
#[cfg(feature = "gpu")]
mod gpu;
pub mod st;

pub use cli::Cli;
#[cfg(feature = "gpu")]
pub use gpu::*;

/// `../shared` beside the repository, or `PARAVLA_SHARED`.
pub fn shared() -> PathBuf {
    std::env::var_os("PARAVLA_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared"))
}

/// The tiny Hugging Face checkpoints with their reference inputs and outputs.
pub fn fixtures() -> PathBuf {
    shared().join("fixtures/models")
}

/// sentence-transformers' all-MiniLM-L6-v2 as scripts/setup_minilm.sh fetches it:
/// `PARAVLA_MINILM`, else third_party/all-MiniLM-L6-v2 of the repository (test.sh runs setup).
pub fn minilm() -> PathBuf {
    let p = std::env::var_os("PARAVLA_MINILM")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../third_party/all-MiniLM-L6-v2")
        });
    assert!(
        p.join("model.safetensors").is_file(),
        "{}: no all-MiniLM-L6-v2 (run scripts/setup_minilm.sh)",
        p.display()
    );
    p
}

/// The Python of the venv scripts/setup_openpi_client.sh makes (openpi's `openpi-client` from
/// PyPI, with Pillow, msgpack and websockets): the serving tests' independent client and server.
pub fn openpi_python() -> PathBuf {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../third_party/openpi-client-venv/bin/python");
    assert!(
        p.is_file(),
        "{}: no openpi-client venv (run scripts/setup_openpi_client.sh)",
        p.display()
    );
    p
}

/// The LIBERO meshes and textures: `PARAVLA_LIBERO_ASSETS`, else ../shared's copy.
pub fn libero_assets() -> PathBuf {
    std::env::var_os("PARAVLA_LIBERO_ASSETS")
        .map(PathBuf::from)
        .unwrap_or_else(|| shared().join("libero/scene/assets"))
}

/// A fresh, empty directory for one test of this process.
pub fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("paravla-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A JSON file, parsed.
pub fn json(path: &std::path::Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// A JSON-lines file (results, demonstration indexes), one value per line, parsed.
pub fn jsonl(path: &std::path::Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines()
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l)
                .unwrap_or_else(|e| panic!("{} line {}: {e}", path.display(), i + 1))
        })
        .collect()
}

/// A valid file damaged the way fuzzers damage it: each `(position, byte)` edit overwrites the
/// byte at `position` (modulo the length), `insert` bytes go in at `at`, and the result is cut
/// to `cut` bytes (modulo length + 1) when given. Property tests of parsers feed these.
pub fn mutate(
    valid: &[u8],
    edits: &[(usize, u8)],
    insert: &[u8],
    at: usize,
    cut: Option<usize>,
) -> Vec<u8> {
    let mut b = valid.to_vec();
    if !b.is_empty() {
        for &(p, v) in edits {
            let n = b.len();
            b[p % n] = v;
        }
    }
    let at = at % (b.len() + 1);
    b.splice(at..at, insert.iter().copied());
    if let Some(c) = cut {
        b.truncate(c % (b.len() + 1));
    }
    b
}
