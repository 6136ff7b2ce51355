//! GPU contexts on every selected adapter, and tensor helpers.

use std::cell::Cell;
use std::sync::OnceLock;

use engine::{BackendChoice, Context, ContextOptions, Tensor};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// The adapters the suites run on (`PARAVLA_TEST_ADAPTERS`), one context each, opened once
/// per test binary (device creation is the slow part on lavapipe). Weights stay as stored on
/// every test context (a GPU's default f16 storage would move outputs past the f32 references'
/// bounds); the tests that check the f16 storage turn it on themselves.
pub fn adapters() -> &'static [Context] {
    static ALL: OnceLock<Vec<Context>> = OnceLock::new();
    ALL.get_or_init(|| {
        let want = std::env::var("PARAVLA_TEST_ADAPTERS").unwrap_or_default();
        if want.is_empty() {
            let c = Context::new(&ContextOptions::default())
                .expect("a wgpu adapter (install mesa-vulkan-drivers)");
            c.set_half_weights(false);
            return vec![c];
        }
        // an adapter is "name (backend)": lavapipe is listed under Vulkan and GL
        let picked: Vec<(String, BackendChoice)> = engine::list_adapters(BackendChoice::Auto)
            .iter()
            .map(|a| a.get_info())
            .map(|i| {
                let backend = format!("{:?}", i.backend).to_lowercase();
                (format!("{} ({backend})", i.name), i.name, backend)
            })
            .filter(|(label, _, _)| {
                want == "all"
                    || want
                        .split(',')
                        .any(|w| label.to_lowercase().contains(&w.trim().to_lowercase()))
            })
            .map(|(_, name, backend)| (name, backend.parse().expect("a wgpu backend")))
            .collect();
        assert!(
            !picked.is_empty(),
            "PARAVLA_TEST_ADAPTERS={want} matches no adapter"
        );
        picked
            .into_iter()
            .map(|(name, backend)| {
                let opts = ContextOptions {
                    backend,
                    adapter_name: Some(name.clone()),
                };
                let c = Context::new(&opts)
                    .unwrap_or_else(|e| panic!("adapter {name} ({backend}): {e}"));
                c.set_half_weights(false);
                c
            })
            .collect()
    })
}

thread_local! {
    static CURRENT: Cell<usize> = const { Cell::new(0) };
    /// The context [`ctx`] returns instead of the adapter's, inside [`with_each_reduction`].
    static OVERRIDE: Cell<Option<&'static Context>> = const { Cell::new(None) };
}

/// A new context on `c`'s adapter and backend (named as `adapters` parses it), weights as
/// stored.
fn context_like(c: &Context) -> Context {
    let info = c.adapter_info();
    let backend = format!("{:?}", info.backend)
        .to_lowercase()
        .parse()
        .expect("a wgpu backend");
    let f = Context::new(&ContextOptions {
        backend,
        adapter_name: Some(info.name.clone()),
    })
    .expect("a second context on the same adapter");
    f.set_half_weights(false);
    f
}

/// A new context on the running test's adapter, for a test that changes the context's
/// choices (the shared ones serve tests running in parallel). Weights as stored.
pub fn fresh_ctx() -> Context {
    context_like(ctx())
}

/// A second context on the running test's adapter with a GPU's kernel choices (the norm
/// prologue fused into the GEMMs, key-parallel attention tiles, a workgroup per row in the norm
/// backward, fused attention sub-layers,
/// subgroup reductions where the adapter has subgroups) where the adapter is a CPU one, so
/// both sets of paths are tested on every adapter. Weights as stored (the f16 storage has its
/// own test).
pub fn gpu_defaults_ctx() -> &'static Context {
    static GPU_DEFAULTS: OnceLock<Vec<Context>> = OnceLock::new();
    let all = GPU_DEFAULTS.get_or_init(|| {
        adapters()
            .iter()
            .map(|c| {
                let f = context_like(c);
                f.set_norm_prologue(true);
                f.set_row_attention(false);
                f.set_row_norm_backward(false);
                f.set_fused_sublayers(true);
                f.set_subgroup_reductions(true);
                f
            })
            .collect()
    });
    &all[CURRENT.with(Cell::get)]
}

/// The context of the adapter the running test is on (the first selected one outside
/// [`on_each_adapter`]; inside [`with_each_reduction`], the reduction variant's).
pub fn ctx() -> &'static Context {
    OVERRIDE
        .with(Cell::get)
        .unwrap_or(&adapters()[CURRENT.with(Cell::get)])
}

/// Per adapter: a context whose workgroup reductions are the barrier tree, and one whose are
/// subgroup operations (None where the adapter lacks subgroups). The adapter's own context
/// serves whichever it already uses.
fn reduction_ctxs() -> &'static [(Context, Option<Context>)] {
    static ALL: OnceLock<Vec<(Context, Option<Context>)>> = OnceLock::new();
    ALL.get_or_init(|| {
        adapters()
            .iter()
            .map(|c| {
                let other = |on: bool| {
                    let f = context_like(c);
                    (f.set_subgroup_reductions(on) == on).then_some(f)
                };
                if c.subgroup_reductions() {
                    (
                        other(false).expect("the tree is always there"),
                        Some(c.clone()),
                    )
                } else {
                    (c.clone(), other(true))
                }
            })
            .collect()
    })
}

/// Runs `body` with [`ctx`] on a context whose workgroup reductions (norms, softmax, losses,
/// the gradient norm) are the barrier tree, then again on one whose are subgroup operations
/// where the adapter has them; a failure names the variant.
pub fn with_each_reduction(body: impl Fn()) {
    let (tree, subgroups): &'static (Context, Option<Context>) =
        &reduction_ctxs()[CURRENT.with(Cell::get)];
    let mut variants = vec![("workgroup tree", tree)];
    match subgroups {
        Some(c) => variants.push(("subgroup operations", c)),
        None => println!("   (no subgroups on this adapter: the tree only)"),
    }
    for (what, c) in variants {
        OVERRIDE.with(|o| o.set(Some(c)));
        let r = run_catching(&body);
        OVERRIDE.with(|o| o.set(None));
        if let Err(msg) = r {
            panic!("reductions by {what}: {msg}");
        }
    }
}

/// Per adapter: contexts whose norm backward is one invocation per row (tree reductions), a
/// workgroup per row with the barrier tree, and a workgroup per row with subgroup operations
/// (None where the adapter lacks subgroups).
fn norm_backward_ctxs() -> &'static [[Option<Context>; 3]] {
    static ALL: OnceLock<Vec<[Option<Context>; 3]>> = OnceLock::new();
    ALL.get_or_init(|| {
        adapters()
            .iter()
            .map(|c| {
                let variant = |rows: bool, subgroups: bool| {
                    let f = context_like(c);
                    f.set_row_norm_backward(rows);
                    (f.set_subgroup_reductions(subgroups) == subgroups).then_some(f)
                };
                [
                    variant(true, false),
                    variant(false, false),
                    variant(false, true),
                ]
            })
            .collect()
    })
}

/// Runs `body` with [`ctx`] on a context whose norm backward is one invocation per row (the
/// CPU adapters' default), then a workgroup per row with the barrier tree, then with subgroup
/// operations where the adapter has them (the GPUs' default); a failure names the variant.
pub fn with_each_norm_backward(body: impl Fn()) {
    let names = [
        "one invocation per row",
        "a workgroup per row, barrier tree",
        "a workgroup per row, subgroup operations",
    ];
    let ctxs = &norm_backward_ctxs()[CURRENT.with(Cell::get)];
    for (what, c) in names.iter().zip(ctxs) {
        let Some(c) = c else {
            println!("   (no subgroups on this adapter: {what} left out)");
            continue;
        };
        OVERRIDE.with(|o| o.set(Some(c)));
        let r = run_catching(&body);
        OVERRIDE.with(|o| o.set(None));
        if let Err(msg) = r {
            panic!("norm backward by {what}: {msg}");
        }
    }
}

/// Runs `body` once on every selected adapter ([`ctx`] returns that adapter's context); a
/// failure names the adapter.
pub fn on_each_adapter(body: impl Fn()) {
    for (i, c) in adapters().iter().enumerate() {
        CURRENT.with(|cur| cur.set(i));
        let name = c.adapter_info().name.clone();
        println!("== on adapter {name} ({:?})", c.backend());
        let r = run_catching(&body);
        CURRENT.with(|cur| cur.set(0));
        if let Err(msg) = r {
            panic!("on adapter {name} ({:?}): {msg}", c.backend());
        }
    }
}

/// Runs `body`, a panic caught as its message (for a wrapper that re-panics naming its case).
fn run_catching(body: &impl Fn()) -> Result<(), String> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(body)).map_err(|e| {
        e.downcast_ref::<String>()
            .cloned()
            .or_else(|| e.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_default()
    })
}

pub fn rng(seed: u64) -> StdRng {
    StdRng::seed_from_u64(seed)
}

/// Uniform in [-scale, scale): never zeros.
pub fn rand_vec(r: &mut StdRng, n: usize, scale: f32) -> Vec<f32> {
    (0..n).map(|_| r.random_range(-scale..scale)).collect()
}

/// An f32 tensor filled with NaN, so an unwritten output cannot pass.
pub fn poisoned(shape: &[usize]) -> Tensor {
    let n: usize = shape.iter().product();
    ctx().upload_f32(shape, &vec![f32::NAN; n]).unwrap()
}

pub fn read(t: &Tensor) -> Vec<f32> {
    ctx().read_f32(t).unwrap()
}

/// max |got − want| ≤ tol · max(|want|, tiny), and no NaN anywhere.
pub fn assert_close(got: &[f32], want: &[f32], tol: f32, what: &str) {
    let rel = rel_err(got, want, what);
    assert!(rel <= tol, "{what}: {rel:.3e} > {tol:.1e}");
}

/// max |got − want| relative to max |want|, asserting equal lengths and no NaN in `got`.
pub fn rel_err(got: &[f32], want: &[f32], what: &str) -> f32 {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-30);
    let mut worst = (0usize, 0f32);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(!g.is_nan(), "{what}: NaN at {i} (output not written?)");
        let e = (g - w).abs();
        if e > worst.1 {
            worst = (i, e);
        }
    }
    let rel = worst.1 / scale;
    if rel > 0.0 {
        // printed with --nocapture: the parity figures of a run
        println!(
            "{what}: max error {:.3e} relative to max |ref| {scale:.3e} = {rel:.3e} at {} (got {}, want {})",
            worst.1, worst.0, got[worst.0], want[worst.0]
        );
    }
    rel
}
