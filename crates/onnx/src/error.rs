//! The error type of `pvmap-onnx`: every error names the file (model or card) it is about and,
//! for the graph, the node.

use std::path::PathBuf;

/// Result alias for `pvmap-onnx`.
pub type Result<T, E = OnnxError> = std::result::Result<T, E>;

/// Everything that can go wrong reading or running an ONNX model.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum OnnxError {
    /// A file could not be read.
    #[error(transparent)]
    Core(#[from] pvmap_core::Error),
    /// The file is not a readable ONNX model (truncated, not protobuf, no graph).
    #[error("{path}: not a readable ONNX model: {message}")]
    Decode {
        /// The model file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A node uses an operator or attribute the engine does not run.
    #[error("{path}: node {node:?} ({op}): {message}; pvmap's engine runs {supported}")]
    Unsupported {
        /// The model file.
        path: PathBuf,
        /// The node's name (or its first output's, where it has none).
        node: String,
        /// The operator.
        op: String,
        /// What is not supported.
        message: String,
        /// The operators it runs.
        supported: &'static str,
    },
    /// The graph is malformed: an input never produced, a weight of the wrong shape, shapes that
    /// do not agree at some node.
    #[error("{path}: node {node:?}: {message}")]
    Graph {
        /// The model file.
        path: PathBuf,
        /// The node's name (or its first output's).
        node: String,
        /// What is wrong.
        message: String,
    },
    /// A model card is malformed or disagrees with its model.
    #[error("{path}: {message}")]
    Card {
        /// The card file.
        path: PathBuf,
        /// What is wrong, naming both sides where card and model disagree.
        message: String,
    },
    /// An input of the wrong size or kind.
    #[error("input: {0}")]
    Input(String),
    /// A label-set or probability error.
    #[error(transparent)]
    Semantics(#[from] pvmap_semantics::SemanticsError),
}
