//! openpi's websocket policy protocol (openpi `packages/openpi-client`,
//! `src/openpi/serving/websocket_policy_server.py`) both ways (docs/serve.md):
//!
//! * [`server::serve`]: any paravla policy that reads no simulator ground truth, to openpi
//!   clients (a robot, openpi's LIBERO example), batching requests that arrive together;
//! * [`client::RemotePolicy`]: a served policy (pi0, pi0.5, lerobot behind a server, or
//!   `paravla serve`) as a paravla [`policy::Policy`], so the evaluator scores it.
//!
//! Frames are msgpack maps with openpi's numpy extension ([`numpy`]); observations follow
//! openpi's LIBERO client ([`libero`]).

pub mod bench;
pub mod client;
pub mod libero;
pub mod numpy;
pub mod server;

pub use client::{ClientConfig, Connection, RemotePolicy};
pub use server::{metadata, serve, ServeConfig, ServeStats};

#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct Error(pub String);

/// Registers `ws://HOST:PORT` (a served policy, default client options) with a policy factory.
pub fn register(f: &mut policy::Factory) {
    f.prefix(
        "ws://",
        "ws://HOST:PORT (an openpi policy server)",
        Box::new(|rest| {
            Ok(Box::new(RemotePolicy::connect(
                &format!("ws://{rest}"),
                ClientConfig::default(),
            )?))
        }),
    );
}
