//! Network inputs on the CPU: preprocessing of frames (and their labels), batching and the
//! horizontal flip of image and cloud together.
//!
//! Preprocessing: the colour image is resized to the network's input size ([`ResizeKind`]:
//! bilinear, or the paper's edge-preserving bilateral resize) and normalised with ImageNet's mean and standard deviation (what pretrained trunks expect); the
//! three point grids sample the frame's depth at the grid cells' centres (nearest pixel of the
//! full-resolution frame), back-projected with the frame's intrinsics into the camera frame,
//! with that pixel's colour scaled to `[−0.5, 0.5]`. Label images are resized by nearest
//! neighbour.

use burn::tensor::{Device, Int, Tensor, TensorData};
use pvmap_core::{is_valid_depth, LabelImage, PinholeCamera, RgbdFrame};

pub use crate::input::ResizeKind;
use crate::input::{PointGrid, PvInput, POINT_STRIDES};
use crate::layers::resize;
use crate::net::PvNetConfig;
use crate::{PvNetError, Result};

/// Colour similarity scale of the bilateral resize, in units of the 0–1 colour range.
const BILATERAL_SIGMA_RANGE: f32 = 0.1;

/// Resizes an RGB image (`w0 × h0` pixels, 0–255) to `w × h`, channel-major in 0–1. Sizes
/// must be positive and `rgb` must hold `w0 · h0` pixels.
pub fn resize_rgb(
    rgb: &[[u8; 3]],
    (w0, h0): (usize, usize),
    (w, h): (usize, usize),
    kind: ResizeKind,
) -> Result<Vec<f32>> {
    if w0 == 0 || h0 == 0 || w == 0 || h == 0 || rgb.len() != w0 * h0 {
        return Err(PvNetError::Input(format!(
            "cannot resize {} pixels as {w0}x{h0} to {w}x{h}",
            rgb.len()
        )));
    }
    let (sx, sy) = (w0 as f64 / w as f64, h0 as f64 / h as f64);
    let px = |yy: usize, xx: usize, c: usize| f32::from(rgb[yy * w0 + xx][c]) / 255.0;
    let mut out = vec![0.0f32; 3 * h * w];
    let bilinear = |fx: f64, fy: f64| -> [f32; 3] {
        let fx = fx.clamp(0.0, (w0 - 1) as f64);
        let fy = fy.clamp(0.0, (h0 - 1) as f64);
        let (x0, tx) = (fx.floor() as usize, (fx - fx.floor()) as f32);
        let (y0, ty) = (fy.floor() as usize, (fy - fy.floor()) as f32);
        let (x1, y1) = ((x0 + 1).min(w0 - 1), (y0 + 1).min(h0 - 1));
        std::array::from_fn(|c| {
            let top = px(y0, x0, c) * (1.0 - tx) + px(y0, x1, c) * tx;
            let bottom = px(y1, x0, c) * (1.0 - tx) + px(y1, x1, c) * tx;
            top * (1.0 - ty) + bottom * ty
        })
    };
    // The spatial Gaussian is separable: its taps along each axis depend only on the output
    // column (row), so they are computed once per column (row), not once per pixel.
    let taps = |outputs: usize, scale: f64, inputs: usize| -> Vec<(usize, Vec<f32>)> {
        let sigma = (scale / 2.0).max(0.5);
        let radius = (2.0 * sigma).ceil();
        (0..outputs)
            .map(|o| {
                let f = (o as f64 + 0.5) * scale - 0.5;
                let lo = (f - radius).ceil().max(0.0) as usize;
                let hi = ((f + radius).floor() as i64).clamp(0, inputs as i64 - 1) as usize;
                let weights = (lo..=hi)
                    .map(|i| {
                        let d = (i as f64 - f) / sigma;
                        (-0.5 * d * d).exp() as f32
                    })
                    .collect();
                (lo, weights)
            })
            .collect()
    };
    let (x_taps, y_taps) = match kind {
        ResizeKind::Bilinear => (Vec::new(), Vec::new()),
        ResizeKind::Bilateral => (taps(w, sx, w0), taps(h, sy, h0)),
    };
    let inv_range = 1.0 / (2.0 * BILATERAL_SIGMA_RANGE * BILATERAL_SIGMA_RANGE);
    for y in 0..h {
        let fy = (y as f64 + 0.5) * sy - 0.5;
        for x in 0..w {
            let fx = (x as f64 + 0.5) * sx - 0.5;
            let value = match kind {
                ResizeKind::Bilinear => bilinear(fx, fy),
                ResizeKind::Bilateral => {
                    let nx = (fx.round().max(0.0) as usize).min(w0 - 1);
                    let ny = (fy.round().max(0.0) as usize).min(h0 - 1);
                    let centre = [px(ny, nx, 0), px(ny, nx, 1), px(ny, nx, 2)];
                    let ((x_lo, gx), (y_lo, gy)) = (&x_taps[x], &y_taps[y]);
                    let (mut sum, mut total) = ([0.0f32; 3], 0.0f32);
                    for (yy, wy) in (*y_lo..).zip(gy) {
                        for (xx, wx) in (*x_lo..).zip(gx) {
                            let c = [px(yy, xx, 0), px(yy, xx, 1), px(yy, xx, 2)];
                            let d2: f32 = (0..3).map(|k| (c[k] - centre[k]).powi(2)).sum();
                            let wgt = wy * wx * (-d2 * inv_range).exp();
                            for k in 0..3 {
                                sum[k] += wgt * c[k];
                            }
                            total += wgt;
                        }
                    }
                    if total > 0.0 {
                        sum.map(|v| v / total)
                    } else {
                        centre
                    }
                }
            };
            for c in 0..3 {
                out[c * h * w + y * w + x] = value[c];
            }
        }
    }
    Ok(out)
}

const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const STD: [f32; 3] = [0.229, 0.224, 0.225];

/// VoxelNet's six inputs for a pixel `(u, v)` with depth `depth_m` and colour `rgb`: its
/// back-projected point (x, y, z in metres, camera frame) and its colour centred on 0.
pub fn point_features(
    camera: &PinholeCamera,
    (u, v): (f64, f64),
    depth_m: f32,
    rgb: [u8; 3],
) -> [f32; 6] {
    let p = camera.back_project(&nalgebra::Point2::new(u, v), f64::from(depth_m));
    [
        p.x as f32,
        p.y as f32,
        p.z as f32,
        f32::from(rgb[0]) / 255.0 - 0.5,
        f32::from(rgb[1]) / 255.0 - 0.5,
        f32::from(rgb[2]) / 255.0 - 0.5,
    ]
}

/// One point sampling on the CPU.
#[derive(Debug, Clone, PartialEq)]
pub struct CpuGrid {
    /// `6 × n`, channel-major: x, y, z, R, G, B.
    pub points: Vec<f32>,
    /// `n`: 1 where the cell has a point.
    pub valid: Vec<f32>,
    /// Rows and columns (`n` = rows · columns).
    pub grid: [usize; 2],
}

/// One frame's network input on the CPU.
#[derive(Debug, Clone, PartialEq)]
pub struct Prepared {
    /// `3 × h × w` normalised colour at the network's input size.
    pub rgb: Vec<f32>,
    /// Input rows and columns.
    pub size: [usize; 2],
    /// The samplings at strides 4, 8, 16.
    pub clouds: [CpuGrid; 3],
    /// `h × w` class ids at the input size, if labelled (void pixels hold 0 and mask 0).
    pub labels: Option<(Vec<i64>, Vec<f32>)>,
}

/// Preprocesses a frame (and its labels, resized by nearest neighbour; `void` masked out).
pub fn prepare(
    frame: &RgbdFrame,
    camera: &PinholeCamera,
    labels: Option<&LabelImage>,
    void: Option<u16>,
    config: &PvNetConfig,
) -> Result<Prepared> {
    let (w0, h0) = (frame.width() as usize, frame.height() as usize);
    if w0 == 0 || h0 == 0 || (camera.width as usize, camera.height as usize) != (w0, h0) {
        return Err(PvNetError::Input(format!(
            "frame is {w0}x{h0} but the camera is {}x{}",
            camera.width, camera.height
        )));
    }
    if let Some(l) = labels {
        if (l.width() as usize, l.height() as usize) != (w0, h0) {
            return Err(PvNetError::Input(format!(
                "label image is {}x{} but the frame is {w0}x{h0}",
                l.width(),
                l.height()
            )));
        }
    }
    let [h, w] = config.input_size;
    let (sx, sy) = (w0 as f64 / w as f64, h0 as f64 / h as f64);
    let rgb = frame.rgb.as_slice();
    let mut out = resize_rgb(rgb, (w0, h0), (w, h), config.resize)?;
    for (c, plane) in out.chunks_mut(h * w).enumerate() {
        for v in plane {
            *v = (*v - MEAN[c]) / STD[c];
        }
    }
    let nearest = |x: usize, y: usize, stride: f64| {
        let u = ((x as f64 + 0.5) * stride * sx - 0.5)
            .round()
            .clamp(0.0, (w0 - 1) as f64);
        let v = ((y as f64 + 0.5) * stride * sy - 0.5)
            .round()
            .clamp(0.0, (h0 - 1) as f64);
        (u, v)
    };
    let depth = frame.depth_m.as_slice();
    let cloud = |s: usize| {
        let grid = [h / s, w / s];
        let n = grid[0] * grid[1];
        let mut points = vec![0.0f32; 6 * n];
        let mut valid = vec![0.0f32; n];
        for gy in 0..grid[0] {
            for gx in 0..grid[1] {
                let k = gy * grid[1] + gx;
                let (u, v) = nearest(gx, gy, s as f64);
                let idx = v as usize * w0 + u as usize;
                let d = depth[idx];
                if !is_valid_depth(d) {
                    continue;
                }
                let f = point_features(camera, (u, v), d, rgb[idx]);
                for (ch, value) in f.iter().enumerate() {
                    points[ch * n + k] = *value;
                }
                valid[k] = 1.0;
            }
        }
        CpuGrid {
            points,
            valid,
            grid,
        }
    };
    let labels = labels.map(|l| {
        let ids = l.as_slice();
        let mut classes = vec![0i64; h * w];
        let mut mask = vec![0.0f32; h * w];
        for y in 0..h {
            for x in 0..w {
                let (u, v) = nearest(x, y, 1.0);
                let id = ids[v as usize * w0 + u as usize];
                if Some(id) != void && (id as usize) < config.classes() {
                    classes[y * w + x] = i64::from(id);
                    mask[y * w + x] = 1.0;
                }
            }
        }
        (classes, mask)
    });
    Ok(Prepared {
        rgb: out,
        size: [h, w],
        clouds: POINT_STRIDES.map(cloud),
        labels,
    })
}

/// Mirrors `data` (`channels × rows × columns`, channel-major) left to right.
fn mirror<T: Copy>(data: &[T], channels: usize, rows: usize, columns: usize) -> Vec<T> {
    let mut out = data.to_vec();
    for c in 0..channels {
        for y in 0..rows {
            let row = (c * rows + y) * columns;
            for x in 0..columns {
                out[row + x] = data[row + columns - 1 - x];
            }
        }
    }
    out
}

impl Prepared {
    /// The horizontal mirror of image, labels and cloud together (x of every point negated).
    pub fn flipped(&self) -> Self {
        let [h, w] = self.size;
        let clouds = self.clouds.clone().map(|g| {
            let [gh, gw] = g.grid;
            let mut points = mirror(&g.points, 6, gh, gw);
            for x in points.iter_mut().take(gh * gw) {
                *x = -*x;
            }
            CpuGrid {
                points,
                valid: mirror(&g.valid, 1, gh, gw),
                grid: g.grid,
            }
        });
        Self {
            rgb: mirror(&self.rgb, 3, h, w),
            size: self.size,
            clouds,
            labels: self
                .labels
                .as_ref()
                .map(|(l, m)| (mirror(l, 1, h, w), mirror(m, 1, h, w))),
        }
    }
}

/// A batch's targets: class ids `[batch, h, w]` and the mask of counted pixels.
pub type Targets = (Tensor<3, Int>, Tensor<3>);

/// A batch on `device`: the input, and labels and mask where every sample is labelled.
pub fn batch(samples: &[&Prepared], device: &Device) -> Result<(PvInput, Option<Targets>)> {
    let Some(first) = samples.first() else {
        return Err(PvNetError::Input("an empty batch".into()));
    };
    let [h, w] = first.size;
    if samples.iter().any(|s| s.size != first.size) {
        return Err(PvNetError::Input(
            "samples of different sizes in one batch".into(),
        ));
    }
    let b = samples.len();
    let rgb: Vec<f32> = samples.iter().flat_map(|s| s.rgb.iter().copied()).collect();
    let rgb = Tensor::<4>::from_data(TensorData::new(rgb, [b, 3, h, w]), device);
    let cloud = |k: usize| {
        let grid = first.clouds[k].grid;
        let n = grid[0] * grid[1];
        let points: Vec<f32> = samples
            .iter()
            .flat_map(|s| s.clouds[k].points.iter().copied())
            .collect();
        let valid: Vec<f32> = samples
            .iter()
            .flat_map(|s| s.clouds[k].valid.iter().copied())
            .collect();
        PointGrid {
            points: Tensor::from_data(TensorData::new(points, [b, 6, n]), device),
            valid: Tensor::from_data(TensorData::new(valid, [b, 1, n]), device),
            grid,
        }
    };
    let input = PvInput {
        rgb,
        clouds: [cloud(0), cloud(1), cloud(2)],
    };
    let labels = if samples.iter().all(|s| s.labels.is_some()) {
        let ids: Vec<i64> = samples
            .iter()
            .flat_map(|s| s.labels.iter().flat_map(|(l, _)| l.iter().copied()))
            .collect();
        let mask: Vec<f32> = samples
            .iter()
            .flat_map(|s| s.labels.iter().flat_map(|(_, m)| m.iter().copied()))
            .collect();
        Some((
            Tensor::<3, Int>::from_data(TensorData::new(ids, [b, h, w]), device),
            Tensor::<3>::from_data(TensorData::new(mask, [b, h, w]), device),
        ))
    } else {
        None
    };
    Ok((input, labels))
}

/// Resizes a score map back to a frame's size (bilinear).
///
/// # Shapes
/// - `scores`: `[batch, classes, h, w]` → `[batch, classes, rows, columns]`
pub fn to_frame_size(scores: Tensor<4>, rows: usize, columns: usize) -> Tensor<4> {
    resize(scores, [rows, columns])
}
