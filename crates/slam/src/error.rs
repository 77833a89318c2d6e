//! The error type of `pvmap-slam`.

use std::path::PathBuf;

/// Result alias for `pvmap-slam`.
pub type Result<T, E = SlamError> = std::result::Result<T, E>;

/// Everything that can go wrong in `pvmap-slam`.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SlamError {
    /// A setting of [`crate::SlamConfig`] is out of range.
    #[error("config: {0}")]
    Setting(#[from] pvmap_core::config::InvalidSetting),
    /// A pose graph is malformed.
    #[error("invalid pose graph: {0}")]
    Graph(String),
    /// The linear solver failed.
    #[error("solver failure: {0}")]
    Solver(String),
    /// A line of a file could not be used.
    #[error("{path}:{line}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// A frame does not fit the system (for example its size differs from the camera's).
    #[error("unusable frame: {0}")]
    Frame(String),
    /// Reading or writing failed.
    #[error(transparent)]
    Core(#[from] pvmap_core::Error),
}
