#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{file}: {message}")]
    File { file: String, message: String },
    #[error("{0}")]
    Invalid(String),
    #[error(transparent)]
    Model(#[from] models::Error),
    #[error(transparent)]
    Engine(#[from] engine::Error),
    #[error(transparent)]
    Data(#[from] data::Error),
}

pub type Result<T> = std::result::Result<T, Error>;

pub(crate) fn file_err(file: impl std::fmt::Display, message: impl std::fmt::Display) -> Error {
    Error::File {
        file: file.to_string(),
        message: message.to_string(),
    }
}

pub(crate) fn invalid(m: impl std::fmt::Display) -> Error {
    Error::Invalid(m.to_string())
}
