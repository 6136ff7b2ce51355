#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{file}: {message}")]
    File { file: String, message: String },
    #[error("{0}")]
    Invalid(String),
    #[error(transparent)]
    Sim(#[from] sim::Error),
    #[error(transparent)]
    Data(#[from] data::Error),
    #[error("policy {policy}: {message}")]
    Policy { policy: String, message: String },
}

pub type Result<T> = std::result::Result<T, Error>;

pub(crate) fn file_err(file: impl std::fmt::Display, message: impl std::fmt::Display) -> Error {
    Error::File {
        file: file.to_string(),
        message: message.to_string(),
    }
}
