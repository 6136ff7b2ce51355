//! `paravla bench serve`: the cost of the protocol, side by side in one run: one call of a
//! policy in-process vs the same call as a websocket round trip over loopback, and requests/s
//! with several concurrent clients (the server batches them) vs one in-process batch of as many.

use std::net::TcpListener;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Barrier};
use std::time::{Duration, Instant};

use policy::{Frames, Observation, Policy};
use rmpv::Value;

use crate::numpy::{str_map, NdArray};
use crate::server::{serve, ServeConfig};
use crate::{libero, Connection, Error};

#[derive(Clone, Debug)]
pub struct ServeBench {
    pub policy: String,
    pub frame_size: Option<usize>,
    pub calls: usize,
    pub clients: usize,
    pub in_process_ms: f64,
    pub round_trip_ms: f64,
    pub in_process_batch_rps: f64,
    pub concurrent_rps: f64,
    /// Requests per batched policy call the server made for the concurrent clients.
    pub mean_server_batch: f64,
}

/// A LIBERO-shaped observation at the policy's frame size (deterministic bytes).
fn observation(env: usize, frame_size: Option<usize>) -> Observation {
    let frames = frame_size.map(|s| {
        let img = |k: usize| -> Vec<u8> {
            (0..s * s * 3)
                .map(|i| ((i * 31 + k * 17) % 251) as u8)
                .collect()
        };
        Frames {
            size: s,
            agentview: img(1),
            wrist: img(2),
        }
    });
    Observation {
        env,
        episode_seed: 0,
        step: 0,
        task_id: 0,
        instruction: "put the bowl on the plate".into(),
        state: [0.1, 0.0, 1.1, 3.1, 0.0, 0.0, 0.04, -0.04],
        frames,
        privileged: None,
    }
}

/// The request for [`observation`], frames sent at their own size.
fn request(o: &Observation) -> Value {
    let mut m = Vec::new();
    if let Some(f) = &o.frames {
        m.push((
            libero::IMAGE,
            NdArray::from_u8(&[f.size, f.size, 3], &f.agentview).to_value(),
        ));
        m.push((
            libero::WRIST_IMAGE,
            NdArray::from_u8(&[f.size, f.size, 3], &f.wrist).to_value(),
        ));
    }
    m.push((libero::STATE, NdArray::from_f64(&[8], &o.state).to_value()));
    m.push((libero::PROMPT, Value::from(o.instruction.as_str())));
    str_map(m)
}

/// Runs the benchmark: `in_process` is called on this thread; `make` builds the served copy on
/// the server's thread.
pub fn run(
    in_process: &mut dyn Policy,
    make: impl FnOnce() -> Result<Box<dyn Policy>, String> + Send + 'static,
    calls: usize,
    clients: usize,
) -> Result<ServeBench, Error> {
    let calls = calls.max(1);
    let clients = clients.max(1);
    let fs = in_process.frame_size();
    let one = observation(0, fs);
    let err = |e: policy::PolicyError| Error(e.to_string());
    for _ in 0..2 {
        in_process
            .raw_chunks(std::slice::from_ref(&one))
            .map_err(err)?;
    }
    let t0 = Instant::now();
    for _ in 0..calls {
        in_process
            .raw_chunks(std::slice::from_ref(&one))
            .map_err(err)?;
    }
    let in_process_ms = t0.elapsed().as_secs_f64() * 1e3 / calls as f64;
    let batch: Vec<Observation> = (0..clients).map(|e| observation(e, fs)).collect();
    in_process.raw_chunks(&batch).map_err(err)?;
    let t0 = Instant::now();
    for _ in 0..calls {
        in_process.raw_chunks(&batch).map_err(err)?;
    }
    let in_process_batch_rps = (calls * clients) as f64 / t0.elapsed().as_secs_f64();

    let listener = TcpListener::bind("127.0.0.1:0").map_err(|e| Error(e.to_string()))?;
    let url = format!(
        "ws://{}",
        listener.local_addr().map_err(|e| Error(e.to_string()))?
    );
    let stop = Arc::new(AtomicBool::new(false));
    let server = {
        let stop = stop.clone();
        std::thread::spawn(move || -> Result<crate::ServeStats, Error> {
            let mut p = make().map_err(Error)?;
            let cfg = ServeConfig {
                batch_wait: Duration::from_millis(2),
                max_batch: 64,
                ..Default::default()
            };
            serve(listener, p.as_mut(), &cfg, stop, |_| {})
        })
    };
    let req = request(&one);
    let result = (|| -> Result<(f64, f64), Error> {
        let mut c = Connection::open_retrying(&url, &Default::default()).map_err(Error)?;
        for _ in 0..2 {
            c.infer(&req).map_err(Error)?;
        }
        let t0 = Instant::now();
        for _ in 0..calls {
            c.infer(&req).map_err(Error)?;
        }
        let round_trip_ms = t0.elapsed().as_secs_f64() * 1e3 / calls as f64;
        c.close();
        let barrier = Arc::new(Barrier::new(clients + 1));
        let threads: Vec<_> = (0..clients)
            .map(|_| {
                let (url, req, barrier) = (url.clone(), req.clone(), barrier.clone());
                std::thread::spawn(move || -> Result<(), String> {
                    let mut c = Connection::open_retrying(&url, &Default::default())?;
                    c.infer(&req)?;
                    barrier.wait();
                    for _ in 0..calls {
                        c.infer(&req)?;
                    }
                    c.close();
                    Ok(())
                })
            })
            .collect();
        barrier.wait();
        let t0 = Instant::now();
        for t in threads {
            t.join()
                .map_err(|_| Error("a client thread panicked".into()))?
                .map_err(Error)?;
        }
        Ok((
            round_trip_ms,
            (calls * clients) as f64 / t0.elapsed().as_secs_f64(),
        ))
    })();
    stop.store(true, Ordering::SeqCst);
    let stats = server
        .join()
        .map_err(|_| Error("the server thread panicked".into()))??;
    let (round_trip_ms, concurrent_rps) = result?;
    // the single client's 2 + calls requests went one per call; the rest were concurrent
    let single = 2 + calls;
    let concurrent_requests = stats.requests.saturating_sub(single);
    let concurrent_calls = stats.calls.saturating_sub(single).max(1);
    Ok(ServeBench {
        policy: in_process.id(),
        frame_size: fs,
        calls,
        clients,
        in_process_ms,
        round_trip_ms,
        in_process_batch_rps,
        concurrent_rps,
        mean_server_batch: concurrent_requests as f64 / concurrent_calls as f64,
    })
}
