//! The error type of `pvmap-sim`.

/// Result alias for `pvmap-sim`.
pub type Result<T, E = SimError> = std::result::Result<T, E>;

/// Everything that can go wrong in `pvmap-sim`.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SimError {
    /// Writing the sequence failed.
    #[error(transparent)]
    Core(#[from] pvmap_core::Error),
    /// A configuration value is out of range.
    #[error("invalid synthetic-sequence configuration: {0}")]
    InvalidConfig(String),
}
