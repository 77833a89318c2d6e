//! pvmap-core: the types every part of pvmap shares, and the files they come from.
//!
//! - [`image`]: colour, depth (metres) and label images;
//! - [`camera`]: the pinhole model and sensor presets;
//! - [`config`]: how every component's config reads and writes (TOML, `"off"` knobs);
//! - [`distortion`]: Brown–Conrady lens distortion and the undistortion of frames;
//! - [`cpu`]: the CPU model and vector extensions that benchmark figures are printed beside;
//! - [`frame`]: registered RGB-D frames;
//! - [`se3`]: SE(3) conventions and helpers on nalgebra (pose naming, quaternion order);
//! - [`trajectory`]: timestamped poses, TUM and Redwood `.log` files;
//! - [`cloud`]: point clouds and parallel depth back-projection;
//! - [`ply`]: PLY read/write;
//! - [`resample`]: resizing 8-bit images with Pillow's filters and arithmetic, to the bit;
//! - [`rng`]: the frozen, seedable random number generator every pvmap component uses;
//! - [`io`]: image files, `camera.toml`, and RGB-D sequences in the TUM, Redwood/ICL-NUIM,
//!   3DMatch/7-Scenes and ScanNet layouts.
//!
//! ```
//! use pvmap_core::{back_project, BackProjectOptions, CameraPreset, DepthImage};
//!
//! let camera = CameraPreset::PrimeSense.camera();
//! let depth_m = DepthImage::filled(camera.width, camera.height, 1.5);
//! let cloud = back_project(&depth_m, None, &camera, &BackProjectOptions::default())?;
//! assert_eq!(cloud.len(), 640 * 480);
//! # Ok::<(), pvmap_core::Error>(())
//! ```
#![deny(missing_docs)]

pub mod anchor;
pub mod camera;
pub mod cloud;
pub mod config;
pub mod cpu;
pub mod distortion;
pub mod error;
pub mod frame;
pub mod image;
pub mod io;
pub mod ply;
pub mod resample;
pub mod rng;
pub mod se3;
pub mod trajectory;

pub use anchor::{Anchor, KeyframeId};
pub use camera::{CameraPreset, PinholeCamera};
pub use cloud::{back_project, BackProjectOptions, PointCloud, PointProperty, ScalarKind};
pub use distortion::{BrownConrady, UndistortionMap};
pub use error::{Error, Result};
pub use frame::RgbdFrame;
pub use image::{is_valid_depth, DepthImage, GreyImage, Image, LabelImage, RgbImage};
pub use io::sequence::{
    CameraChoice, CameraSource, FrameEntry, ImageSource, RecordedImage, Sequence, SequenceLayout,
    SequenceOptions, SkippedEntry,
};
pub use io::tum::TumWriter;
pub use ply::{read_ply, write_mesh_ply, write_ply, PlyEncoding};
pub use se3::Se3;
pub use trajectory::{StampedPose, Trajectory};
