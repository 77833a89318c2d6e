//! The engine's errors.

/// What an operator or a compiled layer refuses.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NnError {
    /// Shapes that do not fit together (an input of other channels, sizes a layer cannot
    /// take, parameters of other lengths): what was given and what was needed.
    #[error("{0}")]
    Shape(String),
    /// Weights the engine cannot lay out (a kernel, stride or padding it does not run).
    #[error("{0}")]
    Unsupported(String),
    /// A step of a plan ([`crate::plan`]) failed: the node (or layer) it runs, and why.
    #[error("{node}: {message}")]
    Step {
        /// The node or layer.
        node: String,
        /// What went wrong.
        message: String,
    },
}
