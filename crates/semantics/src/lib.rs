//! pvmap-semantics: label sets, probability images, the [`Segmenter`] trait and segmentation
//! metrics.
//!
//! ```
//! use pvmap_semantics::{FnSegmenter, LabelSet, ProbabilityImage, Segmenter};
//! use pvmap_core::{CameraPreset, DepthImage, RgbImage, RgbdFrame};
//!
//! // A user's model in one line: here, "everything is uniform".
//! let labels = LabelSet::sun_rgbd_37();
//! let classes = labels.len();
//! let mut segmenter = FnSegmenter::new("uniform", labels, move |frame: &RgbdFrame, _camera: &_| {
//!     ProbabilityImage::uniform(frame.width(), frame.height(), classes)
//! });
//! let camera = CameraPreset::PrimeSense.camera().scaled_to(64, 48)?;
//! let frame = RgbdFrame::new(0.0, RgbImage::filled(64, 48, [0; 3]), DepthImage::filled(64, 48, 1.0))?;
//! let probabilities = segmenter.segment(&frame, &camera)?;
//! assert_eq!(probabilities.classes(), 38);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
#![deny(missing_docs)]

pub mod error;
pub mod labels;
pub mod metrics;
pub mod oracle;
pub mod probability;
pub mod remap;
pub mod segmenter;
pub mod softmax;
pub mod truth;

pub use error::{Result, SemanticsError};
pub use labels::{LabelClass, LabelSet, BUILTIN_LABEL_SETS};
pub use metrics::{class_weights, ConfusionMatrix, CLASS_WEIGHT_DELTA};
pub use oracle::{OracleConfig, OracleSegmenter, TruthProvider};
pub use probability::ProbabilityImage;
pub use remap::LabelMap;
pub use segmenter::{check_output, FnSegmenter, Segmenter};
