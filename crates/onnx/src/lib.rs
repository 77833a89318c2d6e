//! pvmap-onnx: segmentation models exported to ONNX (from PyTorch, TensorFlow, …) as pvmap
//! [`Segmenter`](pvmap_semantics::Segmenter)s, run by pvmap's own CPU engine.
//!
//! - [`OnnxModel`] reads an ONNX file (protocol buffers, the schema in [`proto`]) and runs it:
//!   planned once per input size, shape arithmetic folded, batch norms and activations fused
//!   into convolutions, channel-last images, GEMMs on faer ([`graph`] and the kernels).
//! - [`ModelCard`] says what the file cannot: input size, colour order, normalisation, output
//!   kind, label set ([`card`]).
//! - [`OnnxSegmenter`] puts both behind the `Segmenter` trait.
//!
//! Nothing is downloaded, generated or linked natively: the protobuf messages are declared in
//! Rust. Models with operators outside [`SUPPORTED_OPERATORS`] are refused, naming the node and
//! operator.
//!
//! ```no_run
//! use pvmap_semantics::Segmenter;
//! use pvmap_core::RgbImage;
//! let segmenter = pvmap_onnx::OnnxSegmenter::from_card("model/card.toml")?;
//! let labels = segmenter.labels(&RgbImage::filled(640, 480, [128; 3]))?;
//! println!("{} classes; pixel (0, 0) is {}", segmenter.label_set().len(), labels.as_slice()[0]);
//! # Ok::<(), pvmap_onnx::OnnxError>(())
//! ```
#![deny(missing_docs)]

pub mod card;
pub mod error;
pub mod graph;
pub mod proto;
pub mod segmenter;
mod tensor;

pub use card::{ModelCard, ResolvedCard};
pub use error::{OnnxError, Result};
pub use graph::{OnnxModel, Scores, StepTime, SUPPORTED_OPERATORS};
pub use segmenter::OnnxSegmenter;
