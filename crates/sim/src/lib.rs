//! pvmap-sim: synthetic indoor worlds with exact ground truth.
//!
//! Rooms built from labelled primitives ([`scene`], [`presets`]) with procedural textures
//! ([`texture`]), handheld-like camera paths ([`trajectory`]), a BVH ray caster ([`bvh`],
//! [`mod@render`]) producing colour, exact depth, labels and instances, a Kinect-like sensor model
//! ([`noise`]), and a writer of TUM-format sequences with labels and a labelled ground-truth
//! cloud ([`synth`]).
//!
//! ```
//! use pvmap_sim::{synthesize, SynthConfig, ScenePreset};
//!
//! let dir = std::env::temp_dir().join(format!("pvmap-sim-doc-{}", std::process::id()));
//! let config = SynthConfig {
//!     scene: ScenePreset::Bedroom,
//!     frames: 3,
//!     camera: pvmap_core::CameraPreset::PrimeSense.camera().scaled_to(64, 48)?,
//!     gt_cloud_spacing_m: Some(0.05),
//!     ..SynthConfig::default()
//! };
//! let summary = synthesize(&config, &dir, &mut |_, _| {})?;
//! let sequence = pvmap_core::Sequence::open(&dir, &Default::default())?;
//! assert_eq!(sequence.len(), 3);
//! # std::fs::remove_dir_all(&dir).ok();
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![deny(missing_docs)]

pub mod bvh;
pub mod error;
pub mod geometry;
pub mod gt_cloud;
pub mod noise;
pub mod presets;
pub mod render;
/// The shared random number generator (re-exported from `pvmap-core`).
pub use pvmap_core::rng;
pub mod scene;
pub mod synth;
pub mod texture;
pub mod trajectory;

pub use error::{Result, SimError};
pub use gt_cloud::ground_truth_cloud;
pub use noise::{kinect_depth_sigma_m, SensorModel};
pub use presets::ScenePreset;
pub use render::{render, RenderedFrame};
pub use scene::{Scene, SceneBuilder, SceneObject};
pub use synth::{
    render_on_path, render_with_sensor, synthesize, CaptureEffects, SynthConfig, SynthSummary,
};
pub use trajectory::{
    generate as generate_trajectory, interior_raycast, look_pose, MotionConfig, TrajectoryKind,
};
