//! The error type of `pvmap-semantics`.

use std::path::PathBuf;

/// Result alias for `pvmap-semantics`.
pub type Result<T, E = SemanticsError> = std::result::Result<T, E>;

/// Everything that can go wrong in `pvmap-semantics`.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SemanticsError {
    /// A label-set file line could not be parsed.
    #[error("{path}:{line}: {message}")]
    Parse {
        /// The file (or a built-in set's name).
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// A file could not be read.
    #[error(transparent)]
    Core(#[from] pvmap_core::Error),
    /// A probability image is malformed.
    #[error("invalid probability image: {0}")]
    InvalidProbabilities(String),
    /// Sizes or class counts do not agree.
    #[error("shape mismatch: {0}")]
    Shape(String),
    /// A ground-truth label file holds what its encoding cannot mean.
    #[error("{path}: {message}")]
    GroundTruth {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A segmenter failed.
    #[error("segmenter {name} failed: {message}")]
    Segmenter {
        /// The segmenter's name.
        name: String,
        /// What went wrong.
        message: String,
    },
    /// A segmentation model's own error, kept whole (`source()` gives it back), so a
    /// [`Segmenter`](crate::Segmenter) wrapping a model can pass its errors on with
    /// [`SemanticsError::model`] instead of turning them into strings.
    #[error("segmenter {name} failed: {source}")]
    Model {
        /// The segmenter's name.
        name: String,
        /// The model's error.
        #[source]
        source: Box<dyn std::error::Error + Send + Sync + 'static>,
    },
}

impl SemanticsError {
    /// A model's error under a segmenter's name.
    ///
    /// ```
    /// use pvmap_semantics::SemanticsError;
    /// let io = std::io::Error::new(std::io::ErrorKind::NotFound, "weights.bin");
    /// let e = SemanticsError::model("mine", io);
    /// assert!(std::error::Error::source(&e).is_some());
    /// assert_eq!(e.to_string(), "segmenter mine failed: weights.bin");
    /// ```
    pub fn model(
        name: impl Into<String>,
        source: impl std::error::Error + Send + Sync + 'static,
    ) -> Self {
        Self::Model {
            name: name.into(),
            source: Box::new(source),
        }
    }
}
