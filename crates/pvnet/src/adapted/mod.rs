//! The Pixel-Voxel network on a real pretrained trunk, adapted to a label set from a map's own
//! consensus ([`AdaptedPvNet`]).
//!
//! PixelNet's trunk is a network trained on real images that stays frozen: the shipped
//! DeepLabv3-MobileNetV2 (ADE20K), run by pvmap's ONNX engine ([`trunk::Trunk`]). From one
//! forward it gives, on its output grid (129 × 129 at 513 × 513, stride 4), the decoder's
//! features `f` (256 channels) and the trunk's own class logits. The trainable part is small:
//!
//! ```text
//! pixel(c) = ln Σ_{k ∈ group(c)} softmax(logits)_k  +  (W f + b)_c     (W, b start at zero)
//! voxel    = VoxelNet(the cell's back-projected point and colour)      (one point a cell)
//! fused    = softmax weighted fusion(pixel, voxel)                      (paper, Sec. III-D)
//! ```
//!
//! **Which classes the correction may touch.** Targets from a map only speak of the classes the
//! mapped scenes hold; a free correction would learn their absence (every other class pushed
//! down, a prior that does not carry to other rooms). With
//! [`AdaptedConfig::corrected_classes`] = `S` the correction only moves probability among
//! `S`, keeping the trunk's total on `S` and every other class's probability:
//! `pixel(c) = z_c − LSE_S(z) + LSE_S(r)` for `c ∈ S` (`z = r + W f + b`, `r` the log remapped
//! probabilities), `pixel(c) = r_c` elsewhere; at zero correction it is `r` again.
//!
//! `group(c)` is the set of trunk classes the remap sends to class `c`
//! ([`pvmap_semantics::LabelMap::ade20k_to`]), so **before any training the pixel branch's
//! softmax is exactly the remapped trunk's probabilities** (a softmax of log-sums of the
//! trunk's probabilities is their sum): training starts from the teacher and learns a
//! correction from the trunk's features. A class no trunk class maps to starts at probability
//! ~0 (`ln` of [`PROBABILITY_FLOOR`]).
//!
//! **Grid and frame.** The trunk sees the frame stretched to its input size (Pillow's
//! resize, half-pixel centres); output cell `(i, j)` sits on input pixel `(s·i, s·j)` with
//! `s = (input − 1)/(grid − 1)` (the align-corners geometry of the trunk's odd sizes), which
//! is frame pixel `((s·j + ½)·W/input − ½, …)` rounded. That pixel gives the cell's point for
//! VoxelNet (the paper's input: the frame's back-projected points with their colour, in the
//! camera frame as [`crate::net::VoxelNet`] says, then put in the card's [`PointFrame`]) and its
//! training target.
//!
//! **Training** ([`train`]) follows the paper's stages on targets from the map: the pixel
//! branch's correction, then VoxelNet, then the fusion stack, each with the others frozen.
//!
//! **Inference** runs the trunk on the ONNX engine and the trainable part on the CPU engine
//! ([`crate::infer::CpuAdapted`]); [`segmenter::AdaptedSegmenter`] is the whole network
//! behind pvmap's `Segmenter` trait. Weight files: [`weights`].

use burn::module::Module;
use burn::nn::{Initializer, Linear, LinearConfig};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::data::CpuGrid;
use crate::fusion::{Fusion, FusionKind};
use crate::voxelnet::{VoxelNet, VoxelNetConfig};
use crate::{Branch, PvNetError, Result};

pub mod gravity;
pub mod segmenter;
pub mod train;
pub mod trunk;
pub mod weights;

pub use segmenter::AdaptedSegmenter;
pub use trunk::{Trunk, TrunkOutput};

/// The least remapped trunk probability the pixel branch takes the log of (classes no trunk
/// class maps to start there).
pub const PROBABILITY_FLOOR: f32 = 1e-30;

/// The trainable part's shape.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdaptedConfig {
    /// Classes scored (void included).
    pub classes: usize,
    /// Channels of the trunk's features.
    pub feature_channels: usize,
    /// VoxelNet's per-point widths before the local feature.
    pub voxel_local: Vec<usize>,
    /// VoxelNet's widths from the local to the global feature.
    pub voxel_global: Vec<usize>,
    /// VoxelNet's widths on the concatenated features.
    pub voxel_head: Vec<usize>,
    /// `softmax` (the paper's) or `equal`.
    pub fusion: String,
    /// The classes the pixel branch's correction may move probability between (module doc);
    /// empty: every class.
    #[serde(default)]
    pub corrected_classes: Vec<usize>,
    /// The frame of VoxelNet's points (cards without it: the camera frame).
    #[serde(default)]
    pub points: PointFrame,
}

/// The frame VoxelNet's points are given in.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PointFrame {
    /// The camera frame (x right, y down, z forward).
    #[default]
    Camera,
    /// Gravity-aligned from the frame's own geometry, heights from its lowest points
    /// ([`gravity`]).
    Gravity,
    /// What carries between rooms: the normal's up component, the height above the lowest
    /// points and the horizontal distance from the camera ([`gravity::surface_features`]).
    Surface,
}

impl PointFrame {
    /// The frame's name in cards and on the command line.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Camera => "camera",
            Self::Gravity => "gravity",
            Self::Surface => "surface",
        }
    }

    /// Every frame.
    pub const ALL: [PointFrame; 3] = [Self::Camera, Self::Gravity, Self::Surface];

    /// The channel a left-right mirror of the frame negates (`x` of the camera and gravity
    /// frames); `None` for [`PointFrame::Surface`], whose features a mirror leaves as they are.
    pub fn mirror_channel(&self) -> Option<usize> {
        match self {
            Self::Camera | Self::Gravity => Some(0),
            Self::Surface => None,
        }
    }

    /// Puts a grid's camera-frame points (from [`trunk::cell_points`]) into this frame.
    pub fn apply(&self, cloud: &mut CpuGrid) {
        match self {
            Self::Camera => {}
            Self::Gravity => gravity::gravity_align(cloud),
            Self::Surface => gravity::surface_features(cloud),
        }
    }
}

impl std::fmt::Display for PointFrame {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for PointFrame {
    type Err = PvNetError;

    /// A frame by its [`PointFrame::name`].
    fn from_str(text: &str) -> Result<Self> {
        Self::ALL
            .into_iter()
            .find(|f| f.name() == text)
            .ok_or_else(|| {
                PvNetError::Config(format!(
                    "point frame {text:?}: choose camera, gravity or surface"
                ))
            })
    }
}

impl AdaptedConfig {
    /// The shipped shape: the ADE20K trunk's 256 decoder channels, VoxelNet at the CPU
    /// model's widths, softmax weighted fusion.
    pub fn new(classes: usize, feature_channels: usize) -> Self {
        let voxel = VoxelNetConfig::small(classes);
        Self {
            classes,
            feature_channels,
            voxel_local: voxel.local,
            voxel_global: voxel.global,
            voxel_head: voxel.head,
            fusion: "softmax".into(),
            corrected_classes: Vec::new(),
            points: PointFrame::Surface,
        }
    }

    /// Whether the correction acts on each class.
    pub fn corrected(&self) -> Vec<bool> {
        let mut out = vec![self.corrected_classes.is_empty(); self.classes];
        for &c in &self.corrected_classes {
            if let Some(v) = out.get_mut(c) {
                *v = true;
            }
        }
        out
    }

    /// VoxelNet's configuration.
    pub fn voxel(&self) -> VoxelNetConfig {
        VoxelNetConfig {
            classes: self.classes,
            local: self.voxel_local.clone(),
            global: self.voxel_global.clone(),
            head: self.voxel_head.clone(),
        }
    }

    /// The fusion kind.
    pub fn fusion_kind(&self) -> Result<FusionKind> {
        match self.fusion.as_str() {
            "softmax" => Ok(FusionKind::SoftmaxWeighted),
            "equal" => Ok(FusionKind::EqualWeight),
            other => Err(PvNetError::Config(format!(
                "fusion {other:?}: choose softmax or equal"
            ))),
        }
    }

    /// Checks the sizes; names what is wrong.
    pub fn validate(&self) -> Result<()> {
        if self.classes < 2 || self.feature_channels == 0 {
            return Err(PvNetError::Config(format!(
                "{} classes on {} feature channels: need at least 2 classes and 1 channel",
                self.classes, self.feature_channels
            )));
        }
        let widths = [&self.voxel_local, &self.voxel_global, &self.voxel_head];
        if widths.iter().any(|w| w.is_empty() || w.contains(&0)) {
            return Err(PvNetError::Config(
                "VoxelNet's widths must be non-empty and positive".into(),
            ));
        }
        if let Some(c) = self.corrected_classes.iter().find(|&&c| c >= self.classes) {
            return Err(PvNetError::Config(format!(
                "corrected class {c} of {} classes",
                self.classes
            )));
        }
        self.fusion_kind().map(|_| ())
    }

    /// A network whose pixel branch is exactly the remapped trunk (zero correction), with
    /// VoxelNet and the fusion stack randomly initialised.
    pub fn init(&self, device: &Device) -> Result<AdaptedPvNet> {
        self.validate()?;
        Ok(AdaptedPvNet {
            pixel: LinearConfig::new(self.feature_channels, self.classes)
                .with_initializer(Initializer::Zeros)
                .init(device),
            voxel: self.voxel().init(device),
            fusion: Fusion::new(self.fusion_kind()?, 2, self.classes, device),
            corrected: self.corrected(),
            points: self.points,
        })
    }
}

/// The trainable part of the adapted Pixel-Voxel network (module doc).
#[derive(Module, Debug)]
pub struct AdaptedPvNet {
    /// The pixel branch's correction from the trunk's features.
    pub pixel: Linear,
    /// VoxelNet.
    pub voxel: VoxelNet,
    /// The fusion stack (two maps: pixel, voxel).
    pub fusion: Fusion,
    /// Whether the correction acts on each class ([`AdaptedConfig::corrected_classes`]).
    #[module(skip)]
    pub corrected: Vec<bool>,
    /// The frame of VoxelNet's points ([`AdaptedConfig::points`]).
    #[module(skip)]
    pub points: PointFrame,
}

/// One frame's input on a device: the trunk's output and the grid's points.
#[derive(Debug, Clone)]
pub struct AdaptedInput {
    /// `[n, feature_channels]` trunk features, one row a cell.
    pub features: Tensor<2>,
    /// `[n, classes]` log remapped trunk probabilities.
    pub remap_log: Tensor<2>,
    /// `[1, 6, n]` points (x, y, z in metres, R, G, B centred on 0).
    pub points: Tensor<3>,
    /// `[1, 1, n]`: 1 where the cell has a point.
    pub valid: Tensor<3>,
    /// Grid rows and columns (`n` = rows · columns).
    pub grid: [usize; 2],
}

impl AdaptedPvNet {
    /// The pixel branch's scores (module doc).
    ///
    /// # Shapes
    /// - `features`: `[n, feature_channels]`, `remap_log`: `[n, classes]` → `[n, classes]`
    pub fn pixel_scores(&self, features: Tensor<2>, remap_log: Tensor<2>) -> Tensor<2> {
        let delta = self.pixel.forward(features);
        if self.corrected.iter().all(|&b| b) {
            return delta + remap_log;
        }
        let c = self.corrected.len();
        let device = remap_log.device();
        let values: Vec<f32> = self
            .corrected
            .iter()
            .map(|&b| f32::from(u8::from(b)))
            .collect();
        let mask = Tensor::<2>::from_data(burn::tensor::TensorData::new(values, [1, c]), &device);
        // Corrected classes: z − LSE_S(z) + LSE_S(r), z = r + Δ; the others keep r.
        let outside = (mask.clone() - 1.0) * 1.0e4;
        let z = remap_log.clone() + delta * mask.clone();
        let lse = |x: Tensor<2>| {
            let m = x.clone().max_dim(1).detach();
            m.clone() + (x - m).exp().sum_dim(1).log()
        };
        let shift = lse(remap_log + outside.clone()) - lse(z.clone() + outside);
        z + shift * mask
    }

    /// Scores on the grid from `branch`.
    ///
    /// # Shapes
    /// - output: `[1, classes, grid[0], grid[1]]`
    pub fn forward(&self, input: AdaptedInput, branch: Branch) -> Tensor<4> {
        let [gh, gw] = input.grid;
        let pixel = |net: &Self, input: &AdaptedInput| {
            let s = net.pixel_scores(input.features.clone(), input.remap_log.clone());
            let [_, c] = s.dims();
            s.swap_dims(0, 1).reshape([1, c, gh, gw])
        };
        match branch {
            Branch::Pixel => pixel(self, &input),
            Branch::Voxel => self.voxel.forward(input.points, input.valid, input.grid),
            Branch::Fused => {
                let p = pixel(self, &input);
                let v = self.voxel.forward(input.points, input.valid, input.grid);
                self.fusion.forward(vec![p, v])
            }
        }
    }
}
