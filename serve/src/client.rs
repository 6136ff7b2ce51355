//! A policy served over openpi's websocket protocol, as a paravla [`Policy`]
//! (`paravla eval --policy ws://HOST:PORT`; docs/serve.md).
//!
//! Each environment opens its own connection per episode (servers keep no state between
//! episodes then, whatever they are), sends the observation exactly as openpi's LIBERO client
//! builds it ([`crate::libero`]) and executes the first `replan_steps` actions of each chunk.
//! All environments' requests go out before any reply is read, so a batching server batches
//! them. A connection lost mid-episode fails that episode alone (an error record, retried on
//! resume); a server that cannot be reached within `connect_timeout` stops the run.

use std::collections::BTreeMap;
use std::net::{TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

use policy::{Action, Observation, Policy, PolicyError};
use rmpv::Value;
use tungstenite::protocol::WebSocketConfig;
use tungstenite::{Message, WebSocket};

use crate::libero;
use crate::numpy::{pack, unpack};

#[derive(Clone, Debug)]
pub struct ClientConfig {
    /// Actions of each chunk executed before asking again (openpi's LIBERO client: 5).
    pub replan_steps: usize,
    /// How long to keep retrying a refused connection before giving up.
    pub connect_timeout: Duration,
    /// How long to wait for one reply.
    pub timeout: Duration,
}

impl Default for ClientConfig {
    fn default() -> Self {
        ClientConfig {
            replan_steps: libero::REPLAN_STEPS,
            connect_timeout: Duration::from_secs(30),
            timeout: Duration::from_secs(300),
        }
    }
}

/// One websocket connection to a policy server, after the metadata arrived.
pub struct Connection {
    ws: WebSocket<TcpStream>,
    pub metadata: Value,
}

fn host_port(url: &str) -> Result<String, String> {
    let rest = url
        .strip_prefix("ws://")
        .ok_or_else(|| format!("`{url}` is not a ws:// URL"))?;
    let authority = rest.split('/').next().unwrap_or_default();
    if authority.is_empty() {
        return Err(format!("`{url}` names no host"));
    }
    Ok(if authority.contains(':') {
        authority.to_string()
    } else {
        format!("{authority}:80")
    })
}

impl Connection {
    /// Connects once (no retries) and reads the metadata.
    pub fn open(url: &str, timeout: Duration) -> Result<Connection, String> {
        let hp = host_port(url)?;
        let addr = hp
            .to_socket_addrs()
            .map_err(|e| format!("{url}: {e}"))?
            .next()
            .ok_or_else(|| format!("{url}: the host resolves to no address"))?;
        let stream = TcpStream::connect_timeout(&addr, Duration::from_secs(10))
            .map_err(|e| format!("{url}: {e}"))?;
        stream
            .set_read_timeout(Some(timeout))
            .map_err(|e| e.to_string())?;
        let _ = stream.set_nodelay(true);
        let cfg = WebSocketConfig::default()
            .max_message_size(None)
            .max_frame_size(None);
        let (ws, _) = tungstenite::client::client_with_config(url, stream, Some(cfg))
            .map_err(|e| format!("{url}: websocket handshake: {e}"))?;
        let mut c = Connection {
            ws,
            metadata: Value::Nil,
        };
        c.metadata = c.recv().map_err(|e| format!("{url}: metadata: {e}"))?;
        Ok(c)
    }

    /// [`Connection::open`], retried until `deadline` while the server refuses (it may be
    /// starting or restarting).
    pub fn open_retrying(url: &str, cfg: &ClientConfig) -> Result<Connection, String> {
        let t0 = Instant::now();
        let mut wait = Duration::from_millis(100);
        loop {
            match Connection::open(url, cfg.timeout) {
                Ok(c) => return Ok(c),
                Err(e) if t0.elapsed() >= cfg.connect_timeout => {
                    return Err(format!(
                        "{e} (still unreachable after {:.0} s)",
                        cfg.connect_timeout.as_secs_f64()
                    ))
                }
                Err(_) => {
                    std::thread::sleep(wait);
                    wait = (wait * 2).min(Duration::from_secs(2));
                }
            }
        }
    }

    pub fn send(&mut self, v: &Value) -> Result<(), String> {
        self.ws
            .send(Message::binary(pack(v)))
            .map_err(|e| format!("sending: {e}"))
    }

    /// The next binary reply; a text frame is the server's error.
    pub fn recv(&mut self) -> Result<Value, String> {
        loop {
            match self.ws.read() {
                Ok(Message::Binary(b)) => return unpack(&b),
                Ok(Message::Text(t)) => return Err(format!("server error: {}", t.as_str())),
                Ok(Message::Close(_)) => return Err("the server closed the connection".into()),
                Ok(_) => continue,
                Err(e) => return Err(format!("receiving: {e}")),
            }
        }
    }

    pub fn infer(&mut self, obs: &Value) -> Result<Value, String> {
        self.send(obs)?;
        self.recv()
    }

    pub fn close(mut self) {
        let _ = self.ws.close(None);
        let _ = self.ws.flush();
    }
}

/// The metadata as canonical JSON (keys sorted; binary as hex), for the run identity.
pub fn to_json(v: &Value) -> serde_json::Value {
    use serde_json::Value as J;
    match v {
        Value::Nil => J::Null,
        Value::Boolean(b) => J::Bool(*b),
        Value::Integer(i) => i
            .as_i64()
            .map(J::from)
            .or_else(|| i.as_u64().map(J::from))
            .unwrap_or(J::Null),
        Value::F32(f) => J::from(*f as f64),
        Value::F64(f) => J::from(*f),
        Value::String(s) => J::String(s.as_str().unwrap_or_default().to_string()),
        Value::Binary(b) | Value::Ext(_, b) => {
            J::String(b.iter().map(|x| format!("{x:02x}")).collect())
        }
        Value::Array(a) => J::Array(a.iter().map(to_json).collect()),
        Value::Map(m) => {
            let sorted: BTreeMap<String, J> = m
                .iter()
                .map(|(k, v)| {
                    let k = match k {
                        Value::String(s) => s.as_str().unwrap_or_default().to_string(),
                        Value::Binary(b) => String::from_utf8_lossy(b).into_owned(),
                        other => other.to_string(),
                    };
                    (k, to_json(v))
                })
                .collect();
            J::Object(sorted.into_iter().collect())
        }
    }
}

/// A served policy: `act` sends one request per environment and returns the first
/// `replan_steps` actions of each reply.
pub struct RemotePolicy {
    url: String,
    cfg: ClientConfig,
    metadata: Value,
    /// The connection of each environment's current episode.
    conns: Vec<Option<Connection>>,
    /// The connection that fetched the metadata, handed to the first episode.
    spare: Option<Connection>,
}

impl RemotePolicy {
    /// Connects (retrying up to `connect_timeout`) and reads the server's metadata.
    pub fn connect(url: &str, cfg: ClientConfig) -> Result<RemotePolicy, PolicyError> {
        if cfg.replan_steps == 0 {
            return Err(PolicyError::new("--replan-steps must be at least 1"));
        }
        let c = Connection::open_retrying(url, &cfg).map_err(PolicyError::new)?;
        Ok(RemotePolicy {
            url: url.to_string(),
            cfg,
            metadata: c.metadata.clone(),
            conns: Vec::new(),
            spare: Some(c),
        })
    }

    pub fn metadata(&self) -> &Value {
        &self.metadata
    }

    fn slot(&mut self, env: usize) -> &mut Option<Connection> {
        while self.conns.len() <= env {
            self.conns.push(None);
        }
        &mut self.conns[env]
    }
}

impl Policy for RemotePolicy {
    fn id(&self) -> String {
        self.url.clone()
    }

    /// The server's URL and its metadata: a restarted server that says the same resumes a run.
    fn identity(&self) -> String {
        format!(
            "openpi policy server {} (metadata {}); observations openpi-libero, replan steps {}",
            self.url,
            to_json(&self.metadata),
            self.cfg.replan_steps
        )
    }

    /// openpi's LIBERO client renders 256² and sends 224² (resize-with-pad).
    fn frame_size(&self) -> Option<usize> {
        Some(libero::RENDER_SIZE)
    }

    fn execute_len(&self) -> Option<usize> {
        Some(self.cfg.replan_steps)
    }

    fn reset(&mut self, env: usize, _episode_key: &str) {
        if let Some(c) = self.slot(env).take() {
            c.close();
        }
    }

    fn act(&mut self, obs: &[Observation]) -> Result<Vec<Vec<Action>>, PolicyError> {
        self.act_each(obs)?.into_iter().collect()
    }

    fn act_each(
        &mut self,
        obs: &[Observation],
    ) -> Result<Vec<Result<Vec<Action>, PolicyError>>, PolicyError> {
        // connect every environment that starts an episode (an unreachable server stops the run)
        for o in obs {
            if self.slot(o.env).is_none() {
                let c = match self.spare.take() {
                    Some(c) => c,
                    None => {
                        Connection::open_retrying(&self.url, &self.cfg).map_err(PolicyError::new)?
                    }
                };
                *self.slot(o.env) = Some(c);
            }
        }
        let mut sent: Vec<Result<(), String>> = Vec::with_capacity(obs.len());
        for o in obs {
            let req = libero::client_observation(o);
            let c = self.conns[o.env].as_mut().unwrap();
            sent.push(c.send(&req));
        }
        let mut out = Vec::with_capacity(obs.len());
        for (o, s) in obs.iter().zip(sent) {
            let r = s
                .and_then(|_| self.conns[o.env].as_mut().unwrap().recv())
                .and_then(|v| libero::parse_actions(&v))
                .and_then(|chunk| {
                    if chunk.len() < self.cfg.replan_steps {
                        Err(format!(
                            "the server returned {} actions, fewer than the {} replan steps",
                            chunk.len(),
                            self.cfg.replan_steps
                        ))
                    } else {
                        Ok(chunk[..self.cfg.replan_steps].to_vec())
                    }
                });
            out.push(r.map_err(|e| {
                // the episode's server state is gone with the connection
                self.conns[o.env] = None;
                PolicyError(format!("{}: {e}", self.url))
            }));
        }
        Ok(out)
    }
}
