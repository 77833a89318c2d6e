//! The frozen trunk: a pretrained ONNX segmentation network run once a frame for its decoder
//! features and class logits on its output grid, and the grid's geometry in the frame (which
//! frame pixel each cell stands on, its back-projected point).

use pvmap_core::{is_valid_depth, PinholeCamera, RgbImage, RgbdFrame};
use pvmap_onnx::OnnxSegmenter;
use pvmap_semantics::{LabelMap, LabelSet};
use rayon::prelude::*;

use super::PROBABILITY_FLOOR;
use crate::data::{point_features, CpuGrid};
use crate::{PvNetError, Result};

/// The shipped ADE20K model's decoder features (256 channels, before its last 1×1
/// convolution).
pub const ADE20K_FEATURES: &str = "conv_act_318";
/// The shipped ADE20K model's class logits on its output grid (before the resize to the input).
pub const ADE20K_LOGITS: &str = "conv_321";

/// The trunk and how its classes are summed into the target label set.
#[derive(Debug, Clone)]
pub struct Trunk {
    segmenter: OnnxSegmenter,
    features: String,
    logits: String,
    /// Trunk class → target class.
    table: Vec<u16>,
    classes: usize,
}

/// One frame through the trunk, on its output grid.
#[derive(Debug, Clone, PartialEq)]
pub struct TrunkOutput {
    /// Grid rows and columns.
    pub grid: [usize; 2],
    /// The trunk's input `[rows, columns]`.
    pub input_size: [usize; 2],
    /// `n × feature_channels`, one row a cell (row-major cells).
    pub features: Vec<f32>,
    /// Feature channels.
    pub feature_channels: usize,
    /// `n × classes`: ln of the trunk's probabilities summed into the target classes (floored
    /// at [`PROBABILITY_FLOOR`]).
    pub remap_log: Vec<f32>,
    /// Target classes.
    pub classes: usize,
}

impl TrunkOutput {
    /// Cells on the grid.
    pub fn cells(&self) -> usize {
        self.grid[0] * self.grid[1]
    }
}

impl Trunk {
    /// The ADE20K model of `segmenter` (its own classes, no remap) with its classes summed into
    /// `target`'s by [`LabelMap::ade20k_to`]; the feature and logit values are the shipped
    /// model's ([`ADE20K_FEATURES`], [`ADE20K_LOGITS`]).
    pub fn ade20k(segmenter: OnnxSegmenter, target: &LabelSet) -> Result<Self> {
        let ade = LabelSet::ade20k_150();
        if segmenter.card().labels.len() != ade.len() {
            return Err(PvNetError::Config(format!(
                "the trunk {} answers in {} classes, not ADE20K's {}",
                segmenter.card().name,
                segmenter.card().labels.len(),
                ade.len()
            )));
        }
        let map = LabelMap::ade20k_to(target)?;
        let table = (0..ade.len()).map(|k| map.map(k as u16)).collect();
        Ok(Self {
            segmenter,
            features: ADE20K_FEATURES.into(),
            logits: ADE20K_LOGITS.into(),
            table,
            classes: target.len(),
        })
    }

    /// The ONNX segmenter the trunk runs on.
    pub fn segmenter(&self) -> &OnnxSegmenter {
        &self.segmenter
    }

    /// The same trunk at another input size ([`OnnxSegmenter::with_input_size`]).
    pub fn with_input_size(mut self, size: [usize; 2]) -> Result<Self> {
        self.segmenter = self
            .segmenter
            .with_input_size(size)
            .map_err(|e| PvNetError::Config(format!("trunk: {e}")))?;
        Ok(self)
    }

    /// Target classes.
    pub fn classes(&self) -> usize {
        self.classes
    }

    /// Runs the trunk on a colour image.
    pub fn run(&self, rgb: &RgbImage) -> Result<TrunkOutput> {
        let fail = |e: pvmap_onnx::OnnxError| PvNetError::Input(format!("trunk: {e}"));
        let input = self.segmenter.input_for(rgb).map_err(fail)?;
        let size = self.segmenter.input_size();
        let model = self.segmenter.model();
        // The trunk's own output (its logits resized to the input) is not computed.
        let values = model
            .run_values(&input, size, &[&self.features, &self.logits])
            .map_err(fail)?;
        let [features, logits] = <[_; 2]>::try_from(values)
            .map_err(|_| PvNetError::Input("trunk: the values asked for did not come".into()))?;
        if [features.height, features.width] != [logits.height, logits.width]
            || logits.channels != self.table.len()
        {
            return Err(PvNetError::Input(format!(
                "trunk: features {}x{} and logits {}x{}x{} do not share a grid of {} classes",
                features.height,
                features.width,
                logits.height,
                logits.width,
                logits.channels,
                self.table.len()
            )));
        }
        let (k, c) = (logits.channels, self.classes);
        let mut remap_log = vec![0.0f32; logits.height * logits.width * c];
        remap_log
            .par_chunks_mut(c)
            .zip(logits.data.par_chunks(k))
            .for_each(|(out, cell)| {
                let max = cell.iter().copied().fold(f32::MIN, f32::max);
                out.fill(0.0);
                let mut sum = 0.0f32;
                for (&v, &t) in cell.iter().zip(&self.table) {
                    let e = (v - max).exp();
                    sum += e;
                    out[usize::from(t)] += e;
                }
                for v in out.iter_mut() {
                    *v = (*v / sum).max(PROBABILITY_FLOOR).ln();
                }
            });
        model.recycle(logits.data);
        // The engine's buffers are sized by its pool (up to its largest image): keep an exact
        // copy and hand the buffer back.
        let cells = features.height * features.width * features.channels;
        let kept = features
            .data
            .get(..cells)
            .unwrap_or(&features.data)
            .to_vec();
        model.recycle(features.data);
        Ok(TrunkOutput {
            grid: [features.height, features.width],
            input_size: size,
            feature_channels: features.channels,
            features: kept,
            remap_log,
            classes: c,
        })
    }
}

/// The frame pixel `(u, v)` each cell of `grid` stands on, row-major, for a trunk of input
/// `input_size` seeing a `width × height` frame stretched to it (module doc of
/// [`crate::adapted`]).
pub fn cell_pixels(
    grid: [usize; 2],
    input_size: [usize; 2],
    width: u32,
    height: u32,
) -> Vec<(u32, u32)> {
    let axis = |cells: usize, input: usize, frame: u32| -> Vec<u32> {
        let stride = if cells > 1 {
            (input.saturating_sub(1)) as f64 / (cells - 1) as f64
        } else {
            0.0
        };
        (0..cells)
            .map(|i| {
                let x = (i as f64 * stride + 0.5) * f64::from(frame) / input.max(1) as f64 - 0.5;
                x.round().clamp(0.0, f64::from(frame.saturating_sub(1))) as u32
            })
            .collect()
    };
    let ys = axis(grid[0], input_size[0], height);
    let xs = axis(grid[1], input_size[1], width);
    ys.iter()
        .flat_map(|&v| xs.iter().map(move |&u| (u, v)))
        .collect()
}

/// VoxelNet's input: the point of each cell's frame pixel (`6 × n`, channel-major, x, y, z in
/// metres in the camera frame, R, G, B in `[-½, ½]`), with the cells without valid depth
/// flagged 0.
pub fn cell_points(
    frame: &RgbdFrame,
    camera: &PinholeCamera,
    grid: [usize; 2],
    pixels: &[(u32, u32)],
) -> Result<CpuGrid> {
    let (w, h) = (frame.width(), frame.height());
    if (camera.width, camera.height) != (w, h) {
        return Err(PvNetError::Input(format!(
            "frame is {w}x{h} but the camera is {}x{}",
            camera.width, camera.height
        )));
    }
    let n = grid[0] * grid[1];
    if pixels.len() != n || pixels.iter().any(|&(u, v)| u >= w || v >= h) {
        return Err(PvNetError::Input(format!(
            "{} cell pixels for a {}x{} grid on a {w}x{h} frame",
            pixels.len(),
            grid[0],
            grid[1]
        )));
    }
    let mut points = vec![0.0f32; 6 * n];
    let mut valid = vec![0.0f32; n];
    let (depth, rgb) = (frame.depth_m.as_slice(), frame.rgb.as_slice());
    for (k, &(u, v)) in pixels.iter().enumerate() {
        let i = v as usize * w as usize + u as usize;
        let d = depth[i];
        if !is_valid_depth(d) {
            continue;
        }
        let f = point_features(camera, (f64::from(u), f64::from(v)), d, rgb[i]);
        for (ch, value) in f.iter().enumerate() {
            points[ch * n + k] = *value;
        }
        valid[k] = 1.0;
    }
    Ok(CpuGrid {
        points,
        valid,
        grid,
    })
}
