//! The error type of `pvmap-map`.

use std::path::PathBuf;

/// Result alias for `pvmap-map`.
pub type Result<T, E = MapError> = std::result::Result<T, E>;

/// Everything that can go wrong in `pvmap-map`.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum MapError {
    /// A setting of [`crate::MapConfig`] is out of range.
    #[error("invalid map configuration: {0}")]
    Setting(#[from] pvmap_core::config::InvalidSetting),
    /// A configuration value is out of range.
    #[error("invalid map configuration: {0}")]
    Config(String),
    /// Sizes or class counts disagree.
    #[error("shape mismatch: {0}")]
    Shape(String),
    /// An observation id the map does not hold.
    #[error("observation {0} is not in the map")]
    UnknownObservation(crate::ObservationId),
    /// A native map file is corrupt, truncated or of another version.
    #[error("{path}: {message}")]
    File {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// Reading or writing failed.
    #[error(transparent)]
    Core(#[from] pvmap_core::Error),
}
