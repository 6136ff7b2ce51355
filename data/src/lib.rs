//! Training data on disk, read and written without the simulator or the GPU: the project's
//! demonstration episodes ([`demos`], docs/demonstrations.md), which the recorder (eval) writes,
//! `paravla sim replay` checks and training (paravla-train) reads; and LeRobot v2.x datasets
//! ([`lerobot`], docs/training.md), which training reads.

pub mod demos;
pub mod lerobot;
pub mod lock;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{file}: {msg}")]
    File { file: String, msg: String },
}

pub type Result<T> = std::result::Result<T, Error>;

pub(crate) fn file_err(file: impl std::fmt::Display, msg: impl std::fmt::Display) -> Error {
    Error::File {
        file: file.to_string(),
        msg: msg.to_string(),
    }
}
