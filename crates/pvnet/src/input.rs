//! What the network consumes: a colour batch and three point samplings ([`PvInput`]), and how
//! colour is resized to the input size. Both the burn network ([`crate::net`]) and the
//! preprocessing ([`crate::data`]) use these; neither imports the other for them.

use burn::tensor::Tensor;

/// One point sampling for VoxelNet.
#[derive(Debug, Clone)]
pub struct PointGrid {
    /// `[batch, 6, grid[0]·grid[1]]`: x, y, z (metres), R, G, B (centred on 0).
    pub points: Tensor<3>,
    /// `[batch, 1, n]`: 1 where the cell has a point.
    pub valid: Tensor<3>,
    /// Grid rows and columns.
    pub grid: [usize; 2],
}

/// A batch the network consumes.
#[derive(Debug, Clone)]
pub struct PvInput {
    /// `[batch, 3, h, w]` normalised colour.
    pub rgb: Tensor<4>,
    /// Samplings at strides 4, 8 and 16 (16384, 4096, 1024 points at 512×512).
    pub clouds: [PointGrid; 3],
}

/// Strides of the three VoxelNet samplings.
pub const POINT_STRIDES: [usize; 3] = [4, 8, 16];

/// How [`crate::data::prepare`] resizes colour images to the network's input size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ResizeKind {
    /// Bilinear interpolation with half-pixel centres.
    #[default]
    Bilinear,
    /// The paper's edge-preserving resize: each output pixel is a joint-bilateral mean of the
    /// input pixels under its footprint (a Gaussian of half the scale factor, at least half a
    /// pixel, over a window of twice that), weighted by colour similarity to the bilinear sample
    /// the input pixel nearest its centre (σ = 0.1 of the colour range). Flat regions come out as an area average;
    /// across an edge, pixels of the other side barely count, so edges stay sharp instead of
    /// blending into a band of intermediate colours.
    Bilateral,
}

impl ResizeKind {
    /// Parses `bilinear` or `bilateral`.
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "bilinear" => Some(Self::Bilinear),
            "bilateral" => Some(Self::Bilateral),
            _ => None,
        }
    }

    /// The name [`ResizeKind::parse`] reads.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Bilinear => "bilinear",
            Self::Bilateral => "bilateral",
        }
    }
}
