use std::fmt;

/// Everything the engine can refuse, each naming what it refused.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("no GPU adapter for backend `{backend}` (adapters seen: {seen})")]
    NoAdapter { backend: String, seen: String },
    #[error("requesting a device on `{adapter}`: {message}")]
    RequestDevice { adapter: String, message: String },
    #[error("unknown backend `{0}` (expected auto, vulkan, metal, dx12 or gl)")]
    UnknownBackend(String),
    #[error("device limit: {0}")]
    Limit(String),
    #[error("tensor `{name}`: {message}")]
    Tensor { name: String, message: String },
    #[error("{op}: {message}")]
    Shape { op: &'static str, message: String },
    #[error("GPU validation in {what}: {message}")]
    Gpu { what: String, message: String },
    #[error("readback: {0}")]
    Readback(String),
}

pub type Result<T> = std::result::Result<T, Error>;

pub(crate) fn shape_err(op: &'static str, message: impl fmt::Display) -> Error {
    Error::Shape {
        op,
        message: message.to_string(),
    }
}
