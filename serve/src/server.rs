//! `paravla serve`: any policy that needs no privileged state, behind openpi's websocket policy
//! protocol (docs/serve.md).
//!
//! One thread per connection parses and validates requests; the policy lives on the thread that
//! calls [`serve`] and answers every request that arrives within `batch_wait` of the first in one
//! batched call (one call per frame size). Each connection holds one policy slot (`env`), its
//! episode state (temporal ensembling, the step that seeds the flow noise) and the seed every
//! connection starts from, so identical requests on fresh connections get identical actions.
//! The episode restarts on `{"__ctrl__": "episode_start"}` and when the prompt changes.

use std::collections::HashMap;
use std::io::Write;
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};

use policy::{Action, Observation, Policy};
use rmpv::Value;
use tungstenite::protocol::WebSocketConfig;
use tungstenite::{Message, WebSocket};

use crate::libero::{self, Request};
use crate::numpy::{get, pack, str_map, unpack, NdArray};
use crate::Error;

#[derive(Clone, Debug)]
pub struct ServeConfig {
    /// The episode seed of every connection (the flow noise is drawn from it and the call's step).
    pub seed: u64,
    /// Return the temporally ensembled executed actions instead of the raw chunk.
    pub ensemble: bool,
    /// How long the first request of a batch waits for others.
    pub batch_wait: Duration,
    pub max_batch: usize,
}

impl Default for ServeConfig {
    fn default() -> Self {
        ServeConfig {
            seed: 0,
            ensemble: false,
            batch_wait: Duration::from_millis(2),
            max_batch: 32,
        }
    }
}

/// Counts of one [`serve`] run.
#[derive(Clone, Debug, Default)]
pub struct ServeStats {
    pub connections: usize,
    pub requests: usize,
    /// Batched policy calls (requests / calls is the mean batch).
    pub calls: usize,
}

/// The metadata map sent on connect: what the policy is, its action dims and what it reads.
pub fn metadata(policy: &dyn Policy, cfg: &ServeConfig) -> Value {
    let opt = |v: Option<usize>| v.map_or(Value::Nil, |v| Value::from(v as u64));
    let mut keys = Vec::new();
    if policy.frame_size().is_some() {
        keys.push(libero::IMAGE);
        keys.push(libero::WRIST_IMAGE);
    }
    keys.push(libero::STATE);
    keys.push(libero::PROMPT);
    let mut m = vec![
        ("server", Value::from("paravla")),
        ("version", Value::from(env!("CARGO_PKG_VERSION"))),
        ("policy", Value::from(policy.id())),
        ("identity", Value::from(policy.identity())),
        ("action_dim", Value::from(7u64)),
        ("chunk", opt(policy.chunk_len())),
        (
            "actions",
            Value::from(if cfg.ensemble { "ensembled" } else { "chunk" }),
        ),
        ("observation_format", Value::from("openpi-libero")),
        (
            "observation_keys",
            Value::Array(keys.into_iter().map(Value::from).collect()),
        ),
        ("image_size", opt(policy.frame_size())),
        ("seed", Value::from(cfg.seed)),
        (
            "controls",
            Value::Array(vec!["episode_start".into(), "episode_end".into()]),
        ),
    ];
    if cfg.ensemble {
        m.push(("execute_steps", opt(policy.execute_len())));
    }
    str_map(m)
}

type Reply = Result<(Vec<Action>, f64), String>;

enum Job {
    Act {
        conn: u64,
        request: Request,
        reply: mpsc::Sender<Reply>,
    },
    EpisodeStart {
        conn: u64,
    },
    Closed {
        conn: u64,
    },
}

struct ConnState {
    env: usize,
    step: u64,
    prompt: Option<String>,
}

/// Serves `policy` to the connections `listener` accepts until `stop` is set. `log` receives
/// one line per connection event and error.
pub fn serve(
    listener: TcpListener,
    policy: &mut dyn Policy,
    cfg: &ServeConfig,
    stop: Arc<AtomicBool>,
    log: impl Fn(&str) + Send + Sync + 'static,
) -> Result<ServeStats, Error> {
    if policy.privileged() {
        return Err(Error(format!(
            "{} reads simulator ground truth, which no client sends: it cannot be served",
            policy.id()
        )));
    }
    let meta = Arc::new(pack(&metadata(policy, cfg)));
    let frames = policy.frame_size().is_some();
    let (tx, rx) = mpsc::channel::<Job>();
    let log = Arc::new(log);
    // open websocket connections: a batch waits no longer once each of them has a request in it
    let open = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    {
        let log = log.clone();
        let stop = stop.clone();
        let open = open.clone();
        std::thread::spawn(move || {
            let mut next = 0u64;
            for stream in listener.incoming() {
                if stop.load(Ordering::SeqCst) {
                    break;
                }
                let Ok(stream) = stream else { continue };
                let (tx, meta, log, open) = (tx.clone(), meta.clone(), log.clone(), open.clone());
                let conn = next;
                next += 1;
                std::thread::spawn(move || {
                    let peer = stream
                        .peer_addr()
                        .map_or("?".to_string(), |a| a.to_string());
                    if let Err(e) = connection(stream, conn, &meta, frames, &tx, &open) {
                        log(&format!("connection {conn} ({peer}): {e}"));
                    }
                    let _ = tx.send(Job::Closed { conn });
                });
            }
        });
    }
    let mut stats = ServeStats::default();
    let mut conns: HashMap<u64, ConnState> = HashMap::new();
    let mut free_envs: Vec<usize> = Vec::new();
    let mut next_env = 0;
    while !stop.load(Ordering::SeqCst) {
        let first = match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(j) => j,
            Err(mpsc::RecvTimeoutError::Timeout) => continue,
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        };
        let mut jobs = vec![first];
        if matches!(jobs[0], Job::Act { .. }) {
            let deadline = Instant::now() + cfg.batch_wait;
            let mut acts = 1;
            while acts < cfg.max_batch && acts < open.load(Ordering::SeqCst) {
                let left = deadline.saturating_duration_since(Instant::now());
                match rx.recv_timeout(left) {
                    Ok(j) => {
                        acts += matches!(j, Job::Act { .. }) as usize;
                        jobs.push(j);
                    }
                    Err(_) => break,
                }
            }
        }
        // (observation, reply channel) of this batch, in arrival order
        let mut batch: Vec<(Observation, mpsc::Sender<Reply>)> = Vec::new();
        for job in jobs {
            match job {
                Job::Act {
                    conn,
                    request,
                    reply,
                } => {
                    let st = conns.entry(conn).or_insert_with(|| {
                        stats.connections += 1;
                        let env = free_envs.pop().unwrap_or_else(|| {
                            next_env += 1;
                            next_env - 1
                        });
                        policy.reset(env, &format!("connection {conn}"));
                        ConnState {
                            env,
                            step: 0,
                            prompt: None,
                        }
                    });
                    if st.prompt.as_deref().is_some_and(|p| p != request.prompt) {
                        policy.reset(st.env, &format!("connection {conn}"));
                        st.step = 0;
                    }
                    st.prompt = Some(request.prompt.clone());
                    batch.push((
                        Observation {
                            env: st.env,
                            episode_seed: cfg.seed,
                            step: st.step,
                            task_id: 0,
                            instruction: request.prompt,
                            state: request.state,
                            frames: request.frames,
                            privileged: None,
                        },
                        reply,
                    ));
                    st.step += 1;
                    stats.requests += 1;
                }
                Job::EpisodeStart { conn } => {
                    if let Some(st) = conns.get_mut(&conn) {
                        policy.reset(st.env, &format!("connection {conn}"));
                        st.step = 0;
                        st.prompt = None;
                    }
                }
                Job::Closed { conn } => {
                    if let Some(st) = conns.remove(&conn) {
                        free_envs.push(st.env);
                    }
                }
            }
        }
        // one policy call per frame size (the observations move into their group: frames are
        // not copied)
        let mut groups: std::collections::BTreeMap<Option<usize>, Vec<_>> = Default::default();
        for (o, r) in batch {
            groups
                .entry(o.frames.as_ref().map(|f| f.size))
                .or_default()
                .push((o, r));
        }
        for group in groups.into_values() {
            let (obs, replies): (Vec<Observation>, Vec<mpsc::Sender<Reply>>) =
                group.into_iter().unzip();
            stats.calls += 1;
            let t0 = Instant::now();
            let call = |policy: &mut dyn Policy, obs: &[Observation]| {
                if cfg.ensemble {
                    policy.act(obs)
                } else {
                    policy.raw_chunks(obs)
                }
            };
            match call(policy, &obs) {
                Ok(chunks) if chunks.len() == obs.len() => {
                    let ms = t0.elapsed().as_secs_f64() * 1e3;
                    for (c, r) in chunks.into_iter().zip(replies) {
                        let _ = r.send(Ok((c, ms)));
                    }
                }
                Ok(chunks) => {
                    let e = format!("{} chunks for {} observations", chunks.len(), obs.len());
                    for r in replies {
                        let _ = r.send(Err(e.clone()));
                    }
                }
                // a failed batch is retried one observation at a time, so only the request that
                // caused it gets the error
                Err(e) if obs.len() == 1 => {
                    let _ = replies[0].send(Err(e.to_string()));
                }
                Err(_) => {
                    for (o, r) in obs.iter().zip(replies) {
                        stats.calls += 1;
                        let t0 = Instant::now();
                        let one = call(policy, std::slice::from_ref(o))
                            .map_err(|e| e.to_string())
                            .and_then(|mut c| c.pop().ok_or_else(|| "no chunk".to_string()))
                            .map(|c| (c, t0.elapsed().as_secs_f64() * 1e3));
                        let _ = r.send(one);
                    }
                }
            }
        }
    }
    Ok(stats)
}

/// Answers `GET /healthz` (200) before any websocket handshake; false when the request is
/// something else (left unread for the handshake).
fn health_check(stream: &mut TcpStream) -> std::io::Result<bool> {
    let mut buf = [0u8; 4096];
    let t0 = Instant::now();
    loop {
        let n = stream.peek(&mut buf)?;
        let head = &buf[..n];
        if head.windows(4).any(|w| w == b"\r\n\r\n") || n == buf.len() || n == 0 {
            let line = head.split(|&b| b == b'\n').next().unwrap_or_default();
            if line.starts_with(b"GET /healthz ") || line.starts_with(b"GET /healthz?") {
                // read what was peeked: closing with unread bytes would reset the connection
                std::io::Read::read_exact(stream, &mut buf[..n])?;
                stream.write_all(
                    b"HTTP/1.1 200 OK\r\nContent-Type: text/plain\r\nContent-Length: 3\r\nConnection: close\r\n\r\nOK\n",
                )?;
                let _ = stream.shutdown(std::net::Shutdown::Write);
                return Ok(true);
            }
            return Ok(false);
        }
        if t0.elapsed() > Duration::from_secs(10) {
            return Ok(false);
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

fn ws_config() -> WebSocketConfig {
    WebSocketConfig::default()
        .max_message_size(None)
        .max_frame_size(None)
}

/// Sends the error text frame and closes (openpi's server behaviour).
fn fail(ws: &mut WebSocket<TcpStream>, msg: &str) -> Result<(), String> {
    let _ = ws.send(Message::text(msg));
    let _ = ws.close(None);
    let _ = ws.flush();
    Err(msg.to_string())
}

fn connection(
    mut stream: TcpStream,
    conn: u64,
    meta: &[u8],
    frames: bool,
    jobs: &mpsc::Sender<Job>,
    open: &std::sync::atomic::AtomicUsize,
) -> Result<(), String> {
    stream
        .set_read_timeout(Some(Duration::from_secs(30)))
        .map_err(|e| e.to_string())?;
    let _ = stream.set_nodelay(true);
    if health_check(&mut stream).map_err(|e| e.to_string())? {
        return Ok(());
    }
    let ws = tungstenite::accept_with_config(stream, Some(ws_config()))
        .map_err(|e| format!("websocket handshake: {e}"))?;
    open.fetch_add(1, Ordering::SeqCst);
    let r = session(ws, conn, meta, frames, jobs);
    open.fetch_sub(1, Ordering::SeqCst);
    r
}

/// One websocket connection after the handshake: metadata, then requests until it closes.
fn session(
    mut ws: WebSocket<TcpStream>,
    conn: u64,
    meta: &[u8],
    frames: bool,
    jobs: &mpsc::Sender<Job>,
) -> Result<(), String> {
    // clients may idle between episodes
    ws.get_mut()
        .set_read_timeout(None)
        .map_err(|e| e.to_string())?;
    ws.send(Message::binary(meta.to_vec()))
        .map_err(|e| e.to_string())?;
    loop {
        let msg = match ws.read() {
            Ok(m) => m,
            Err(tungstenite::Error::ConnectionClosed) | Err(tungstenite::Error::AlreadyClosed) => {
                return Ok(())
            }
            Err(tungstenite::Error::Protocol(
                tungstenite::error::ProtocolError::ResetWithoutClosingHandshake,
            )) => return Ok(()),
            Err(e) => return Err(e.to_string()),
        };
        let bytes =
            match msg {
                Message::Binary(b) => b,
                Message::Close(_) => return Ok(()),
                Message::Ping(_) | Message::Pong(_) | Message::Frame(_) => continue,
                Message::Text(_) => return fail(
                    &mut ws,
                    "a text frame: requests are binary msgpack maps (openpi_client.msgpack_numpy)",
                ),
            };
        let value = match unpack(&bytes) {
            Ok(v) => v,
            Err(e) => return fail(&mut ws, &format!("the request is {e}")),
        };
        if let Some(ctrl) = get(&value, "__ctrl__") {
            let name = ctrl.as_str().unwrap_or_default().to_string();
            if name == "episode_start" {
                let _ = jobs.send(Job::EpisodeStart { conn });
            }
            let ack = str_map(vec![("__ack__", Value::from(name.as_str()))]);
            ws.send(Message::binary(pack(&ack)))
                .map_err(|e| e.to_string())?;
            continue;
        }
        let request = match libero::parse_request(&value, frames) {
            Ok(r) => r,
            Err(e) => return fail(&mut ws, &e),
        };
        let (tx, rx) = mpsc::channel();
        jobs.send(Job::Act {
            conn,
            request,
            reply: tx,
        })
        .map_err(|_| "the server is stopping".to_string())?;
        let (chunk, ms) = match rx.recv() {
            Ok(Ok(r)) => r,
            Ok(Err(e)) => return fail(&mut ws, &format!("policy error: {e}")),
            Err(_) => return fail(&mut ws, "the server is stopping"),
        };
        let flat: Vec<f64> = chunk.iter().flatten().copied().collect();
        let reply = str_map(vec![
            (
                "actions",
                NdArray::from_f64(&[chunk.len(), 7], &flat).to_value(),
            ),
            (
                "server_timing",
                str_map(vec![("infer_ms", Value::from(ms))]),
            ),
        ]);
        ws.send(Message::binary(pack(&reply)))
            .map_err(|e| e.to_string())?;
    }
}
