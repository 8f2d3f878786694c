//! The error type of the policies crate.

use std::path::PathBuf;

use thiserror::Error;

/// Everything that can fail while training, saving or loading a policy.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum PolicyError {
    /// A tensor operation failed (shape bug or allocation).
    #[error("tensor error: {0}")]
    Candle(#[from] candle_core::Error),
    /// The environment rejected a request.
    #[error("environment error: {0}")]
    Env(String),
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A checkpoint or config file is not what it should be.
    #[error("{path}: {reason}")]
    BadFile {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A configuration value is invalid.
    #[error("invalid config: {0}")]
    Config(String),
}

impl From<codimad_sim::SimError> for PolicyError {
    fn from(e: codimad_sim::SimError) -> Self {
        PolicyError::Env(e.to_string())
    }
}

/// Result alias of the policies crate.
pub type PolicyResult<T> = Result<T, PolicyError>;

/// Attaches a path to an I/O error.
pub(crate) fn io_err(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> PolicyError + '_ {
    move |source| PolicyError::Io {
        path: path.to_path_buf(),
        source,
    }
}
