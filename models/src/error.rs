//! Everything the models refuse, each naming the file, tensor, field or input involved.

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file or folder that cannot be read or holds something unexpected (a config field).
    #[error("{path}: {message}")]
    File { path: String, message: String },
    #[error("{folder}: tensor `{name}` is missing")]
    Missing { folder: String, name: String },
    #[error("{folder}: tensor `{name}` has shape {got:?}, expected {want:?}")]
    Shape {
        folder: String,
        name: String,
        got: Vec<usize>,
        want: Vec<usize>,
    },
    /// A run-time input the model cannot take (a tensor of the wrong shape, an empty text).
    #[error("{input}: {message}")]
    Input { input: String, message: String },
    #[error(transparent)]
    Engine(#[from] engine::Error),
}

pub type Result<T> = std::result::Result<T, Error>;

pub(crate) fn file_err(path: impl std::fmt::Display, m: impl std::fmt::Display) -> Error {
    Error::File {
        path: path.to_string(),
        message: m.to_string(),
    }
}

pub(crate) fn input_err(input: impl std::fmt::Display, m: impl std::fmt::Display) -> Error {
    Error::Input {
        input: input.to_string(),
        message: m.to_string(),
    }
}

/// A typed configuration from JSON, an error naming the file and the field's path
/// (`expert.eps: invalid type: string "0.5", expected f64`).
pub(crate) fn parse_config<T: serde::de::DeserializeOwned>(
    path: &std::path::Path,
    v: serde_json::Value,
) -> Result<T> {
    serde_path_to_error::deserialize(v).map_err(|e| {
        let field = e.path().to_string();
        let message = if field == "." {
            e.inner().to_string()
        } else {
            format!("`{field}`: {}", e.inner())
        };
        file_err(path.display(), message)
    })
}
