//! pvmap-pvnet: the Pixel-Voxel network of Zhao, Sun, Purkait and Stolkin in burn.
//!
//! - [`dataset`]: labelled RGB-D datasets ([`dataset::LabelledRgbdDataset`], SUN RGB-D and
//!   NYUv2 readers, frames with mostly invalid depth left out).
//! - [`data`]: preprocessing of frames and labels, batches, flips.
//! - [`backend`]: [`Backend`], where the network runs (CPU, or wgpu behind the feature), so
//!   that embedding code does not name burn.
//! - [`backbone`]: truncated trunks (VGG-16, ResNet-18/34/101, and a small CPU trunk).
//! - [`pixelnet`]: PixelNet — trunk, context stack, skip architecture.
//! - [`voxelnet`]: VoxelNet — PointNet-style per-point MLPs, global max pool, the reshape R.
//! - [`fusion`]: softmax weighted fusion of any number of score maps, and equal weights.
//! - [`infer`]: the CPU inference engine, compiled from a trained network (the same scores as
//!   burn's forward, faster: folded batch norm, GEMMs in place, Winograd convolutions).
//! - [`input`]: what the network consumes ([`PvInput`], the point samplings, the colour resize).
//! - [`net`]: the whole network and how its three fusion stacks are wired.
//! - [`loss`]: the class-weighted negative log-likelihood.
//! - [`train`]: the three training stages, learning-rate policies, evaluation.
//! - [`weights`]: weight files (burn records with a model card).
//! - [`segmenter`]: [`PvNetSegmenter`], the network behind pvmap's `Segmenter` trait.
//! - [`adapted`]: the network on a frozen real pretrained trunk (the ADE20K DeepLabv3-MobileNetV2),
//!   adapted to a label set from a map's consensus; [`adapted::AdaptedSegmenter`].
//!
//! Tensors live on a burn [`burn::tensor::Device`]: `Device::flex()` (CPU, the default build),
//! `Device::flex().autodiff()` for training, and the wgpu device behind the `wgpu` feature.
//!
//! ```
//! use burn::tensor::{Device, Tensor};
//! use pvmap_pvnet::fusion::{Fusion, FusionKind};
//!
//! let device = Device::flex();
//! let fusion = Fusion::new(FusionKind::SoftmaxWeighted, 2, 4, &device);
//! let a = Tensor::<4>::ones([1, 4, 8, 8], &device);
//! let b = Tensor::<4>::zeros([1, 4, 8, 8], &device);
//! assert_eq!(fusion.forward(vec![a, b]).dims(), [1, 4, 8, 8]);
//! ```
#![deny(missing_docs)]

pub mod adapted;
pub mod backbone;
pub mod backend;
pub mod data;
pub mod dataset;
pub mod error;
pub mod fusion;
pub mod infer;
pub mod input;
pub mod layers;
pub mod loss;
pub mod net;
pub mod pixelnet;
pub mod segmenter;
pub mod train;
pub mod voxelnet;
pub mod weights;

pub use backend::Backend;
pub use burn;
pub use error::{PvNetError, Result};
pub use net::{Branch, PvInput, PvNet, PvNetConfig};
pub use segmenter::PvNetSegmenter;

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests;
