//! [`PvNetSegmenter`]: the Pixel-Voxel network as a [`Segmenter`].
//!
//! Preprocessing: the colour image is resized bilinearly to the network's input size and
//! normalised with ImageNet's mean and standard deviation (what pretrained trunks expect); the
//! three point grids sample the frame's depth at the grid cells' centres (nearest pixel of the
//! full-resolution frame), back-projected with the frame's intrinsics into the camera frame,
//! with that pixel's colour scaled to `[−0.5, 0.5]`. The scores are resized bilinearly back to
//! the frame's size and turned into probabilities by a softmax over classes.

use burn::tensor::activation::softmax;
use burn::tensor::{Device, Tensor, TensorData};
use pvmap_core::{is_valid_depth, PinholeCamera, RgbdFrame};
use pvmap_semantics::{LabelSet, ProbabilityImage, Segmenter, SemanticsError};

use crate::layers::resize;
use crate::net::{Branch, PointGrid, PvInput, PvNet, PvNetConfig, POINT_STRIDES};
use crate::{PvNetError, Result};

const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const STD: [f32; 3] = [0.229, 0.224, 0.225];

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
        prepare(frame, camera, &self.config, &self.device)
    }

    /// The network.
    pub fn net(&self) -> &PvNet {
        &self.net
    }
}

/// The network's input for one frame (see the module doc).
pub fn prepare(
    frame: &RgbdFrame,
    camera: &PinholeCamera,
    config: &PvNetConfig,
    device: &Device,
) -> Result<PvInput> {
    let (w0, h0) = (frame.width() as usize, frame.height() as usize);
    if w0 == 0 || h0 == 0 || (camera.width as usize, camera.height as usize) != (w0, h0) {
        return Err(PvNetError::Input(format!(
            "frame is {w0}x{h0} but the camera is {}x{}",
            camera.width, camera.height
        )));
    }
    let [h, w] = config.input_size;
    // Colour, planar [3, h0, w0], normalised; resized on the device.
    let rgb = frame.rgb.as_slice();
    let mut planar = vec![0.0f32; 3 * h0 * w0];
    for (i, px) in rgb.iter().enumerate() {
        for c in 0..3 {
            planar[c * h0 * w0 + i] = (f32::from(px[c]) / 255.0 - MEAN[c]) / STD[c];
        }
    }
    let full = Tensor::<4>::from_data(TensorData::new(planar, [1, 3, h0, w0]), device);
    let rgb_in = resize(full, [h, w]);
    let (sx, sy) = (w0 as f64 / w as f64, h0 as f64 / h as f64);
    let depth = frame.depth_m.as_slice();
    let cloud = |s: usize| {
        let grid = [h / s, w / s];
        let n = grid[0] * grid[1];
        let mut points = vec![0.0f32; 6 * n];
        let mut valid = vec![0.0f32; n];
        for gy in 0..grid[0] {
            for gx in 0..grid[1] {
                let k = gy * grid[1] + gx;
                // Cell centre in network pixels, then the nearest frame pixel.
                let u = (((gx as f64 + 0.5) * s as f64) * sx - 0.5)
                    .round()
                    .clamp(0.0, (w0 - 1) as f64);
                let v = (((gy as f64 + 0.5) * s as f64) * sy - 0.5)
                    .round()
                    .clamp(0.0, (h0 - 1) as f64);
                let idx = v as usize * w0 + u as usize;
                let d = depth[idx];
                if !is_valid_depth(d) {
                    continue;
                }
                let p = camera.back_project(&nalgebra::Point2::new(u, v), f64::from(d));
                let c = rgb[idx];
                let f = [
                    p.x as f32,
                    p.y as f32,
                    p.z as f32,
                    f32::from(c[0]) / 255.0 - 0.5,
                    f32::from(c[1]) / 255.0 - 0.5,
                    f32::from(c[2]) / 255.0 - 0.5,
                ];
                for (ch, value) in f.iter().enumerate() {
                    points[ch * n + k] = *value;
                }
                valid[k] = 1.0;
            }
        }
        PointGrid {
            points: Tensor::from_data(TensorData::new(points, [1, 6, n]), device),
            valid: Tensor::from_data(TensorData::new(valid, [1, 1, n]), device),
            grid,
        }
    };
    Ok(PvInput {
        rgb: rgb_in,
        clouds: POINT_STRIDES.map(cloud),
    })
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
