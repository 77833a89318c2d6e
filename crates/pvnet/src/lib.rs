//! pvmap-pvnet: the Pixel-Voxel network of Zhao, Sun, Purkait and Stolkin in burn.
//!
//! What an embedding user needs is at the root: [`PvNetSegmenter`] (the network behind
//! pvmap's `Segmenter` trait), [`Backend`] (where it runs: CPU, or wgpu behind the feature, so
//! that embedding code does not name burn), [`PvNet`] and its [`PvNetConfig`], and the
//! errors. The public modules, for training and tools:
//!
//! - [`net`]: the whole network and its parts: PixelNet (truncated trunks VGG-16,
//!   ResNet-18/34/101 or a small CPU trunk, the context stack, the skip architecture),
//!   VoxelNet (PointNet-style per-point MLPs, global max pool, the reshape R), the softmax
//!   weighted fusion of any number of score maps, what the network consumes ([`PvInput`]),
//!   and how its three fusion stacks are wired.
//! - [`dataset`]: labelled RGB-D datasets ([`dataset::LabelledRgbdDataset`], SUN RGB-D and
//!   NYUv2 readers, frames with mostly invalid depth left out).
//! - [`data`]: preprocessing of frames and labels, batches, flips.
//! - [`infer`]: the CPU inference engine, compiled from a trained network (the same scores as
//!   burn's forward, faster: folded batch norm, GEMMs in place, Winograd convolutions).
//! - [`train`]: the three training stages (the class-weighted negative log-likelihood),
//!   learning-rate policies, evaluation.
//! - [`weights`]: weight files (burn records with a model card).
//! - [`adapted`]: the network on a frozen real pretrained trunk (the ADE20K DeepLabv3-MobileNetV2),
//!   adapted to a label set from a map's consensus; [`adapted::AdaptedSegmenter`].
//!
//! Tensors live on a burn `Device` (training and the PyTorch bridge name burn, a dependency of
//! their own at the version this crate uses): `Device::flex()` (CPU, the default build),
//! `Device::flex().autodiff()` for training, and the wgpu device behind the `wgpu` feature.
//!
//! ```
//! use burn::tensor::{Device, Tensor};
//! use pvmap_pvnet::net::{Fusion, FusionKind};
//!
//! let device = Device::flex();
//! let fusion = Fusion::new(FusionKind::SoftmaxWeighted, 2, 4, &device);
//! let a = Tensor::<4>::ones([1, 4, 8, 8], &device);
//! let b = Tensor::<4>::zeros([1, 4, 8, 8], &device);
//! assert_eq!(fusion.forward(vec![a, b]).dims(), [1, 4, 8, 8]);
//! ```
#![deny(missing_docs)]

pub mod adapted;
mod backbone;
mod backend;
pub mod data;
pub mod dataset;
mod error;
mod fusion;
pub mod infer;
mod input;
mod layers;
mod loss;
pub mod net;
mod pixelnet;
mod segmenter;
pub mod train;
mod voxelnet;
pub mod weights;

pub use backend::Backend;
pub use error::{PvNetError, Result};
pub use net::{
    BackboneKind, Branch, FusionKind, PixelNetConfig, PvInput, PvNet, PvNetConfig, ResizeKind,
    VoxelNetConfig,
};
pub use segmenter::PvNetSegmenter;

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests;
