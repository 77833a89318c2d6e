//! VoxelNet (paper, Sec. III-C): a PointNet-style network on `n × 6` points (x, y, z, R, G, B).
//!
//! Shared per-point MLPs (1×1 Conv+BN+ReLU) give local features; more MLPs and a max pool over
//! the points give the global feature, which is tiled and concatenated with the local ones; a
//! last stack of MLPs gives per-point class scores.
//!
//! **Sampling and the reshape R.** The points are sampled uniformly on a regular pixel grid of
//! the network's input image: with 512×512 input, strides 4, 8 and 16 give exactly the paper's
//! 16384, 4096 and 1024 points. A sampled point back-projected from pixel `(u, v)` projects
//! through the intrinsics back onto `(u, v)`, so R places each point's scores at its grid cell:
//! the `n × c` scores become a `(h/s) × (w/s) × c` map (`[batch, c, h/s, w/s]`), which the
//! fusion stacks resize like any score map.
//!
//! **Pixels no sampled point lands on** get their scores by bilinear interpolation between the
//! four grid cells around them (the fusion stacks' resize). **Grid cells without a point** (no
//! valid depth there) get zero scores — a uniform distribution after the softmax — and are
//! left out of the max pool, so the fusion learns to trust PixelNet there.
//!
//! **Coordinates.** A [`pvmap_semantics::Segmenter`] sees a frame without its pose, so points are
//! given in the camera frame (metres); the paper uses the world frame. The network itself takes
//! any frame: a caller with poses may pass world coordinates.

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use crate::layers::PointMlp;

/// VoxelNet's widths.
#[derive(Debug, Clone, PartialEq)]
pub struct VoxelNetConfig {
    /// Classes scored.
    pub classes: usize,
    /// Per-point MLPs before the local feature is taken (paper/PointNet: 64, 64).
    pub local: Vec<usize>,
    /// MLPs from the local feature to the global one (PointNet: 64, 128, 1024).
    pub global: Vec<usize>,
    /// MLPs on the concatenated local + global features (PointNet: 512, 256, 128).
    pub head: Vec<usize>,
}

impl VoxelNetConfig {
    /// PointNet's segmentation widths.
    pub fn paper(classes: usize) -> Self {
        Self {
            classes,
            local: vec![64, 64],
            global: vec![64, 128, 1024],
            head: vec![512, 256, 128],
        }
    }

    /// The CPU model's widths (a quarter of the paper's, roughly).
    pub fn small(classes: usize) -> Self {
        Self {
            classes,
            local: vec![32, 32],
            global: vec![32, 64, 256],
            head: vec![128, 64, 64],
        }
    }

    /// A randomly initialised VoxelNet.
    pub fn init(&self, device: &Device) -> VoxelNet {
        let chain = |cin: usize, widths: &[usize]| -> (Vec<PointMlp>, usize) {
            let mut c = cin;
            let layers = widths
                .iter()
                .map(|&w| {
                    let l = PointMlp::new(c, w, device);
                    c = w;
                    l
                })
                .collect();
            (layers, c)
        };
        let (local, c_local) = chain(6, &self.local);
        let (global, c_global) = chain(c_local, &self.global);
        let (head, c_head) = chain(c_local + c_global, &self.head);
        VoxelNet {
            local,
            global,
            head,
            score: burn::nn::conv::Conv1dConfig::new(c_head, self.classes, 1).init(device),
        }
    }
}

/// The VoxelNet module.
#[derive(Module, Debug)]
pub struct VoxelNet {
    pub(crate) local: Vec<PointMlp>,
    pub(crate) global: Vec<PointMlp>,
    pub(crate) head: Vec<PointMlp>,
    pub(crate) score: burn::nn::conv::Conv1d,
}

impl VoxelNet {
    /// Per-point scores; points with `valid = 0` score zero and do not enter the max pool.
    ///
    /// # Shapes
    /// - `points`: `[batch, 6, n]` (x, y, z in metres, R, G, B centred on 0)
    /// - `valid`: `[batch, 1, n]`, 1 for a point, 0 for an empty grid cell
    /// - output: `[batch, classes, n]`
    pub fn point_scores(&self, points: Tensor<3>, valid: Tensor<3>) -> Tensor<3> {
        let [_, _, n] = points.dims();
        let mut local = points;
        for l in &self.local {
            local = l.forward(local);
        }
        let mut g = local.clone();
        for l in &self.global {
            g = l.forward(g);
        }
        // Empty cells sink far below any real feature before the max over points.
        let sink = (valid.clone() - 1.0) * 1.0e4;
        let global = (g + sink).max_dim(2).repeat_dim(2, n);
        let mut y = Tensor::cat(vec![local, global], 1);
        for l in &self.head {
            y = l.forward(y);
        }
        self.score.forward(y) * valid
    }

    /// The reshape R: per-point scores of a `grid[0] × grid[1]` sampling as a score map.
    ///
    /// # Shapes
    /// - `points`: `[batch, 6, grid[0]·grid[1]]` in row-major grid order, `valid` `[batch, 1, n]`
    /// - output: `[batch, classes, grid[0], grid[1]]`
    pub fn forward(&self, points: Tensor<3>, valid: Tensor<3>, grid: [usize; 2]) -> Tensor<4> {
        let scores = self.point_scores(points, valid);
        let [b, c, _] = scores.dims();
        scores.reshape([b, c, grid[0], grid[1]])
    }
}
