//! pvmap-map: the semantic voxel map.
//!
//! Any segmenter's class probabilities are fused into hashed 8³ voxel blocks by the paper's
//! recursive Bayesian update ([`fusion`]), in full (`LabelStorage::Full`) or memory-bounded
//! (`LabelStorage::TopK(k)`) form. Keyframes keep their aggregated observations so the map
//! follows a corrected pose graph ([`SemanticVoxelMap::reanchor`]). Export to PLY, a native
//! checksummed file ([`io`]), and evaluation against a labelled ground-truth cloud ([`eval`]).
//!
//! ```
//! use pvmap_core::{CameraPreset, DepthImage, RgbImage, RgbdFrame, Se3};
//! use pvmap_map::{ObservationId, MapConfig, SemanticVoxelMap};
//! use pvmap_semantics::ProbabilityImage;
//!
//! let camera = CameraPreset::PrimeSense.camera().scaled_to(64, 48)?;
//! let frame = RgbdFrame::new(0.0, RgbImage::filled(64, 48, [200; 3]), DepthImage::filled(64, 48, 1.5))?;
//! let mut probabilities = vec![0.1f32; 64 * 48 * 3];
//! probabilities.iter_mut().skip(1).step_by(3).for_each(|p| *p = 0.8); // class 1 everywhere
//! let probabilities = ProbabilityImage::new(64, 48, 3, probabilities)?;
//! let mut map = SemanticVoxelMap::new(MapConfig::default(), 3)?;
//! map.integrate(ObservationId(0), &Se3::identity(), &frame, &camera, &probabilities)?;
//! let voxel = map.query(&nalgebra::Point3::new(0.0, 0.0, 1.5)).ok_or("not observed")?;
//! assert_eq!(voxel.label, 1);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![deny(missing_docs)]

pub mod config;
pub mod consistency;
pub mod error;
pub mod eval;
pub mod fusion;
mod integrate;
pub mod io;
pub mod map;
pub mod mesh;
pub mod observation;
mod rounding;
mod simd;
pub mod surface;
mod table;
pub mod targets;
pub mod tsdf;

pub use error::{MapError, Result};
pub use eval::{evaluate, Evaluation3d};
pub use io::{PointColors, FORMAT_VERSION};
pub use map::{
    FrameMemoryBound, IntegrationStats, LabelStorage, MapConfig, ObservationId, SemanticVoxelMap,
    VoxelInfo,
};
pub use mesh::Mesh;
pub use observation::{observe, Observation};
pub use surface::{SemanticMesh, UNLABELLED};
pub use tsdf::{TsdfConfig, TsdfVolume};
