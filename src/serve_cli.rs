//! `paravla serve`: a policy behind openpi's websocket protocol (docs/serve.md).

use std::net::TcpListener;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context as _, Result};
use clap::Args;
use serve::ServeConfig;

#[derive(Args)]
pub struct ServeArgs {
    /// noop, replay:FILE, or a checkpoint folder (policies that read simulator ground truth,
    /// such as `scripted`, cannot be served).
    #[arg(long)]
    policy: String,
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// 0 picks a free port (the chosen one is printed).
    #[arg(long, default_value_t = 8000)]
    port: u16,
    /// The episode seed every connection starts from: the flow noise of a connection's n-th
    /// request of an episode is drawn from (seed, n).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Return the temporally ensembled executed actions (the metadata's `execute_steps` says
    /// how many) instead of the raw chunk.
    #[arg(long)]
    ensemble: bool,
    /// Milliseconds the first request of a batch waits for requests of other connections.
    #[arg(long, default_value_t = 2.0)]
    batch_wait_ms: f64,
    /// The most requests in one batched policy call.
    #[arg(long, default_value_t = 32)]
    max_batch: usize,
    #[command(flatten)]
    device: crate::DeviceArgs,
}

pub fn serve(a: ServeArgs) -> Result<()> {
    let mut policy = crate::policies(&a.device)?.load(&a.policy)?;
    let listener = TcpListener::bind((a.host.as_str(), a.port))
        .with_context(|| format!("listening on {}:{}", a.host, a.port))?;
    let addr = listener.local_addr()?;
    let cfg = ServeConfig {
        seed: a.seed,
        ensemble: a.ensemble,
        batch_wait: Duration::from_secs_f64(a.batch_wait_ms.max(0.0) / 1e3),
        max_batch: a.max_batch.max(1),
    };
    let meta = serve::client::to_json(&serve::metadata(policy.as_ref(), &cfg));
    // the first stdout line names the address (scripts and tests read the port from it)
    println!("serving on ws://{addr}");
    eprintln!(
        "{} on ws://{addr} (GET /healthz answers 200); metadata {meta}",
        policy.id()
    );
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || stop.store(true, Ordering::SeqCst))?;
    }
    let stats = serve::serve(listener, policy.as_mut(), &cfg, stop, |line| {
        eprintln!("{line}")
    })?;
    eprintln!(
        "stopped: {} connections, {} requests in {} policy calls",
        stats.connections, stats.requests, stats.calls
    );
    Ok(())
}
