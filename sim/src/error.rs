/// Simulator errors; each names the file, task or field involved.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{what}: {message}")]
    Data { what: String, message: String },
    #[error("unknown task `{0}` (use 0..9 or a LIBERO-Goal task name, e.g. open_the_middle_drawer_of_the_cabinet)")]
    UnknownTask(String),
    #[error("MuJoCo: {0}")]
    MuJoCo(String),
    #[error("assets: {0}")]
    Assets(String),
    #[error("render: {0}")]
    Render(String),
}

pub type Result<T> = std::result::Result<T, Error>;

pub(crate) fn data_err(what: impl Into<String>, message: impl std::fmt::Display) -> Error {
    Error::Data {
        what: what.into(),
        message: message.to_string(),
    }
}
