//! [`AdaptedSegmenter`]: the adapted Pixel-Voxel network as a [`Segmenter`].
//!
//! A frame goes through the trunk once (features and logits on its grid), its cells' points
//! through VoxelNet, both through the fusion stack; the grid's scores are resized to the
//! trunk's input size as the trunk resizes its own (bilinear, align corners) and made
//! probabilities there, which the map reads by scaled coordinates as it reads the trunk's. A
//! frame without any valid depth is segmented by the pixel branch alone.

use burn::tensor::Device;
use pvmap_core::{PinholeCamera, RgbdFrame};
use pvmap_nn::resize::{axis_taps, resize, Coordinates, Interpolation};
use pvmap_semantics::{LabelSet, ProbabilityImage, Segmenter, SemanticsError};

use super::trunk::{cell_pixels, cell_points};
use super::{AdaptedConfig, AdaptedPvNet, Trunk, TrunkOutput};
use crate::data::CpuGrid;
use crate::infer::CpuAdapted;
use crate::{Branch, PvNetError, Result};

/// The adapted network behind the [`Segmenter`] trait (module doc).
#[derive(Debug)]
pub struct AdaptedSegmenter {
    trunk: Trunk,
    net: AdaptedPvNet,
    engine: CpuAdapted,
    labels: LabelSet,
    branch: Branch,
    name: String,
    spare: Option<Vec<f32>>,
}

impl AdaptedSegmenter {
    /// Wraps a trained network and its trunk; the label set must have the network's classes.
    pub fn new(trunk: Trunk, net: AdaptedPvNet, labels: LabelSet) -> Result<Self> {
        let engine = CpuAdapted::compile(&net)?;
        if labels.len() != engine.classes() || trunk.classes() != engine.classes() {
            return Err(PvNetError::Config(format!(
                "the network scores {} classes, the trunk remaps into {} and label set {} has {}",
                engine.classes(),
                trunk.classes(),
                labels.name(),
                labels.len()
            )));
        }
        Ok(Self {
            trunk,
            net,
            engine,
            labels,
            branch: Branch::Fused,
            name: "pvnet-real".into(),
            spare: None,
        })
    }

    /// The network before any training: the pixel branch is the remapped trunk exactly.
    pub fn untrained(trunk: Trunk, labels: LabelSet, config: &AdaptedConfig) -> Result<Self> {
        let net = config.init(&Device::flex())?;
        Self::new(trunk, net, labels).map(|s| s.with_branch(Branch::Pixel))
    }

    /// Uses one branch (PixelNet or VoxelNet alone) or the whole network (default).
    pub fn with_branch(mut self, branch: Branch) -> Self {
        self.branch = branch;
        self
    }

    /// The trunk.
    pub fn trunk(&self) -> &Trunk {
        &self.trunk
    }

    /// The trainable part.
    pub fn net(&self) -> &AdaptedPvNet {
        &self.net
    }

    /// The trunk's output and the cells' points for a frame.
    pub fn prepare(
        &self,
        frame: &RgbdFrame,
        camera: &PinholeCamera,
    ) -> Result<(TrunkOutput, CpuGrid)> {
        let trunk = self.trunk.run(&frame.rgb)?;
        let pixels = cell_pixels(trunk.grid, trunk.input_size, frame.width(), frame.height());
        let mut cloud = cell_points(frame, camera, trunk.grid, &pixels)?;
        self.net.points.apply(&mut cloud);
        Ok((trunk, cloud))
    }

    /// Scores on the trunk's grid, `classes × n` channel-major, from the segmenter's branch (the
    /// pixel branch where the frame has no valid depth).
    pub fn grid_scores(&self, trunk: &TrunkOutput, cloud: &CpuGrid) -> Result<Vec<f32>> {
        let branch = if cloud.valid.iter().all(|&v| v == 0.0) {
            Branch::Pixel
        } else {
            self.branch
        };
        self.engine.forward(trunk, cloud, branch)
    }
}

impl Segmenter for AdaptedSegmenter {
    fn name(&self) -> &str {
        &self.name
    }

    fn label_set(&self) -> &LabelSet {
        &self.labels
    }

    fn output_size(&self, _width: u32, _height: u32) -> (u32, u32) {
        let [h, w] = self.trunk.segmenter().input_size();
        (w as u32, h as u32)
    }

    fn recycle(&mut self, probabilities: ProbabilityImage) {
        self.spare = Some(probabilities.into_vec());
    }

    fn segment(
        &mut self,
        frame: &RgbdFrame,
        camera: &PinholeCamera,
    ) -> pvmap_semantics::Result<ProbabilityImage> {
        let fail = |e: PvNetError| SemanticsError::model("pvnet-real", e);
        let (trunk, cloud) = self.prepare(frame, camera).map_err(fail)?;
        let scores = self.grid_scores(&trunk, &cloud).map_err(fail)?;
        let c = self.labels.len();
        let n = trunk.cells();
        let [gh, gw] = trunk.grid;
        // Channel-major to pixel-major.
        let mut cells = vec![0.0f32; n * c];
        for (k, plane) in scores.chunks_exact(n).enumerate() {
            for (p, &v) in plane.iter().enumerate() {
                cells[p * c + k] = v;
            }
        }
        let spare = self.spare.take().unwrap_or_default();
        let [h, w] = trunk.input_size;
        let taps = |from: usize, to: usize| {
            axis_taps(
                from,
                to,
                to as f32 / from.max(1) as f32,
                Coordinates::AlignCorners,
                Interpolation::Linear,
            )
        };
        let (ys, xs) = (taps(gh, h), taps(gw, w));
        let mut data = resize(&cells, c, [gh, gw], &ys, &xs, spare);
        if !pvmap_semantics::softmax::softmax_pixels(&mut data, c) {
            return Err(SemanticsError::model(
                "pvnet-real",
                PvNetError::Input("the network gave non-finite scores for this frame".into()),
            ));
        }
        ProbabilityImage::from_normalised(w as u32, h as u32, c, data)
    }
}
