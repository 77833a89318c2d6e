//! pvmap: dense RGB-D semantic mapping in Rust.
//!
//! The umbrella crate. Each part of the system is its own crate, re-exported here:
//!
//! | module | crate | what |
//! |---|---|---|
//! | [`core`] | `pvmap-core` | images, cameras, frames, SE(3), point clouds, sequence and file IO |
//! | [`slam`] | `pvmap-slam` | graph-based RGB-D SLAM: ORB front end, relocalisation, loop closure, pose graph |
//! | [`semantics`] | `pvmap-semantics` | label sets, probability images, the `Segmenter` trait, the oracle, metrics |
//! | [`map`] | `pvmap-map` | the semantic voxel map with Bayesian label fusion |
//! | [`pvnet`] | `pvmap-pvnet` | the Pixel-Voxel network: model, training, weights, datasets |
//! | [`onnx`] | `pvmap-onnx` | ONNX segmentation models (any exporter) as segmenters, on pvmap's CPU engine |
//! | [`sim`] | `pvmap-sim` | synthetic indoor worlds with exact ground truth |
//! | [`datasets`] | `pvmap` | the synthetic worlds as a labelled RGB-D dataset |
//! | [`pipeline`] | `pvmap` | SLAM + any segmenter + the map, with a segmentation worker |
//! | [`pictures`] | `pvmap` | PNG pictures of a run: trajectory, rendered map, confusion |
//! | `viewer` | `pvmap` | a live 3D view of a run in rerun (the `rerun` feature) |
//!
//! ```no_run
//! use pvmap::core::{Sequence, SequenceOptions};
//!
//! let sequence = Sequence::open("rgbd_dataset_freiburg1_xyz", &SequenceOptions::default())?;
//! println!("{} frames, camera {:?}", sequence.len(), sequence.camera());
//! for frame in sequence.frames() {
//!     let frame = frame?;
//!     println!("{} s: {:.0} % valid depth", frame.timestamp_s, 100.0 * frame.depth_m.valid_fraction());
//! }
//! # Ok::<(), pvmap::core::Error>(())
//! ```
#![deny(missing_docs)]

pub mod datasets;
pub mod models;
pub mod pictures;
pub mod pipeline;
pub mod run;
#[cfg(feature = "rerun")]
pub mod viewer;

pub use pvmap_core as core;
pub use pvmap_map as map;
pub use pvmap_nn as nn;
pub use pvmap_onnx as onnx;
pub use pvmap_pvnet as pvnet;
pub use pvmap_semantics as semantics;
pub use pvmap_sim as sim;
pub use pvmap_slam as slam;

/// The README's Rust examples, compiled as doctests.
#[doc = include_str!("../README.md")]
#[cfg(doctest)]
pub struct ReadmeDoctests;
