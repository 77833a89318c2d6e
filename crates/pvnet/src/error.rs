//! Errors of the Pixel-Voxel network crate.

use std::path::PathBuf;

/// What can go wrong building, running, training or loading the network.
#[derive(Debug, thiserror::Error)]
pub enum PvNetError {
    /// A configuration value is out of range.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// An input does not fit the network.
    #[error("invalid input: {0}")]
    Input(String),
    /// A weight file cannot be read or does not fit the network.
    #[error("{}: {message}", path.display())]
    Weights {
        /// The file.
        path: PathBuf,
        /// What is wrong (a missing or wrongly shaped tensor is named).
        message: String,
    },
    /// A dataset's file or folder is missing or malformed.
    #[error("{}: {message}", path.display())]
    Dataset {
        /// The file or folder.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The inference engine refused a layer or an input (shapes that do not fit).
    #[error("inference engine: {0}")]
    Engine(#[from] pvmap_nn::NnError),
    /// An error of the semantics crate (label sets, probability images).
    #[error(transparent)]
    Semantics(#[from] pvmap_semantics::SemanticsError),
}

/// Result alias of this crate.
pub type Result<T, E = PvNetError> = std::result::Result<T, E>;
