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
    /// A forward would need more memory than the model's limit allows; refused when the model
    /// is planned for that size, before anything is allocated.
    #[error(
        "{path}: a forward at {width}x{height} needs {:.2} GB (node {node:?} makes a {shape:?} \
         image there), over the memory limit of {:.2} GB; use a smaller input size, or raise the \
         limit (`--memory-limit GB`, `OnnxModel::set_memory_limit`)",
        *needed as f64 / 1e9,
        *limit as f64 / 1e9
    )]
    Memory {
        /// The model file.
        path: PathBuf,
        /// The input's columns.
        width: usize,
        /// The input's rows.
        height: usize,
        /// The node at the peak.
        node: String,
        /// That node's output `[h, w, c]`.
        shape: [usize; 3],
        /// Bytes the forward would hold at its peak.
        needed: u64,
        /// The limit, in bytes.
        limit: u64,
    },
    /// An input of the wrong size or kind.
    #[error("input: {0}")]
    Input(String),
    /// A label-set or probability error.
    #[error(transparent)]
    Semantics(#[from] pvmap_semantics::SemanticsError),
}
