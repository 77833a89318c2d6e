//! [`PvNetSegmenter`]: the Pixel-Voxel network as a [`Segmenter`].
//!
//! Preprocessing as [`crate::data`] says; the scores are resized bilinearly back to the frame's
//! size and turned into probabilities by a softmax over classes.

use burn::tensor::activation::softmax;
use burn::tensor::Device;
use pvmap_core::{PinholeCamera, RgbdFrame};
use pvmap_semantics::{LabelSet, ProbabilityImage, Segmenter, SemanticsError};

use crate::data::{batch, prepare};
use crate::layers::resize;
use crate::net::{Branch, PvInput, PvNet, PvNetConfig};
use crate::{PvNetError, Result};

/// The network, its configuration and label set, on a device.
#[derive(Debug)]
pub struct PvNetSegmenter {
    net: PvNet,
    config: PvNetConfig,
    labels: LabelSet,
    device: Device,
    branch: Branch,
    name: String,
}

impl PvNetSegmenter {
    /// Wraps a network; its class count must equal the label set's.
    pub fn new(net: PvNet, config: PvNetConfig, labels: LabelSet, device: Device) -> Result<Self> {
        config.validate()?;
        if labels.len() != config.classes() {
            return Err(PvNetError::Config(format!(
                "the network scores {} classes but label set {} has {}",
                config.classes(),
                labels.name(),
                labels.len()
            )));
        }
        Ok(Self {
            net,
            config,
            labels,
            device,
            branch: Branch::Fused,
            name: "pvnet".into(),
        })
    }

    /// Uses only one branch (PixelNet or VoxelNet alone) or the whole network (default).
    pub fn with_branch(mut self, branch: Branch) -> Self {
        self.branch = branch;
        self
    }

    /// The network's input for one frame.
    pub fn prepare(&self, frame: &RgbdFrame, camera: &PinholeCamera) -> Result<PvInput> {
        let prepared = prepare(frame, camera, None, None, &self.config)?;
        Ok(batch(&[&prepared], &self.device)?.0)
    }

    /// The network.
    pub fn net(&self) -> &PvNet {
        &self.net
    }
}

impl Segmenter for PvNetSegmenter {
    fn name(&self) -> &str {
        &self.name
    }

    fn label_set(&self) -> &LabelSet {
        &self.labels
    }

    fn segment(
        &mut self,
        frame: &RgbdFrame,
        camera: &PinholeCamera,
    ) -> pvmap_semantics::Result<ProbabilityImage> {
        let fail = |e: PvNetError| SemanticsError::Segmenter {
            name: "pvnet".into(),
            message: e.to_string(),
        };
        let input = self.prepare(frame, camera).map_err(fail)?;
        let (w0, h0) = (frame.width() as usize, frame.height() as usize);
        let scores = resize(self.net.forward(input, self.branch), [h0, w0]);
        // [1, c, h, w] → [1, h, w, c]: probabilities contiguous over classes per pixel.
        let p = softmax(scores, 1).permute([0, 2, 3, 1]);
        let data = p
            .into_data()
            .try_to_vec::<f32>()
            .map_err(|e| fail(PvNetError::Input(format!("reading scores: {e:?}"))))?;
        ProbabilityImage::new(frame.width(), frame.height(), self.labels.len(), data)
    }
}
