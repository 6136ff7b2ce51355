//! Training data on disk, read and written without the simulator or the GPU: the project's
//! demonstration episodes ([`demos`], docs/demonstrations.md). The recorder (eval) writes them,
//! `paravla sim replay` checks them and training (paravla-train) reads them.

pub mod demos;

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
