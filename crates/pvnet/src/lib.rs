//! pvmap-pvnet: the Pixel-Voxel network (PixelNet, VoxelNet, softmax weighted fusion) and
//! its `Segmenter` implementation.
//!
//! Not implemented yet: this crate holds only its documentation until the Pixel-Voxel issue
//! lands. See `ARCHITECTURE.md` at the repository root.
