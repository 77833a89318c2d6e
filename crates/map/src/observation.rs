//! A keyframe's observation: its labelled pixels aggregated into camera-frame cells.
//!
//! Pixels are binned in the camera frame at the map's voxel size; each cell keeps the mean
//! position, mean colour, pixel count and mean class distribution of its pixels. The map fuses
//! each cell as one observation, and keeps the cells so a keyframe can be re-anchored under a
//! corrected pose (the map is a function of the stored observations and their poses).
//!
//! Aggregating per cell rather than fusing every pixel also treats the ~25 pixels that see one
//! 2 cm voxel from 2 m as one measurement, not 25 independent ones (which would make the
//! posterior overconfident after a single frame).

use rustc_hash::FxHashMap as HashMap;

use pvmap_core::{is_valid_depth, PinholeCamera, RgbdFrame};
use pvmap_semantics::ProbabilityImage;
use rayon::prelude::*;

use crate::error::{MapError, Result};

/// Grid steps per metre of an observation's points (1/8192 m ≈ 0.12 mm, far below a depth
/// sensor's noise and a voxel): points are kept on it so that the map file stores them as
/// integers, which compress to about half of raw `f32`s, and loads them back exactly.
pub const POINT_STEPS_PER_M: f32 = 8192.0;

/// `v` on the grid of [`POINT_STEPS_PER_M`], rounding half away from zero as `f32::round`
/// does (exact for |v| < 1024 m: the result is a multiple of 2⁻¹³). Written with a truncating
/// conversion rather than `round`, which is a libm call on x86-64 (three per cell).
#[inline]
pub fn grid_point(v: f32) -> f32 {
    let q = v * POINT_STEPS_PER_M;
    let rounded = (q.abs() + 0.5) as i32 as f32;
    rounded.copysign(q) / POINT_STEPS_PER_M
}

/// One keyframe's aggregated cells, all in the camera frame.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Observation {
    /// Mean point of each cell, camera frame, metres, on the grid of [`POINT_STEPS_PER_M`]:
    /// the map fuses the gridded values, so a file stores them exactly as integers.
    pub points_in_camera: Vec<[f32; 3]>,
    /// Mean colour of each cell.
    pub colors: Vec<[u8; 3]>,
    /// Pixels in each cell.
    pub pixels: Vec<u32>,
    /// Mean class distribution of each cell, `cells × classes`, quantised to 1/255 (see
    /// [`Observation::distribution`]): a quarter of the memory of f32, and the map always
    /// fuses the quantised values, so re-anchoring reproduces integration exactly.
    pub probabilities: Vec<u8>,
    /// Number of classes.
    pub classes: usize,
}

impl Observation {
    /// Number of cells.
    pub fn len(&self) -> usize {
        self.pixels.len()
    }

    /// Whether there are no cells.
    pub fn is_empty(&self) -> bool {
        self.pixels.is_empty()
    }

    /// Bytes held.
    pub fn memory_bytes(&self) -> usize {
        self.len() * (12 + 3 + 4) + self.probabilities.len()
    }

    /// The dequantised, renormalised distribution of cell `cell`, written into `out`
    /// (length = classes).
    pub fn distribution(&self, cell: usize, out: &mut [f32]) {
        let c = self.classes;
        let q = &self.probabilities[cell * c..(cell + 1) * c];
        let total: u32 = q.iter().map(|&v| u32::from(v)).sum();
        if total == 0 {
            out.iter_mut().for_each(|o| *o = 1.0 / c as f32);
            return;
        }
        let inv = 1.0 / total as f32;
        for (o, &v) in out.iter_mut().zip(q) {
            *o = f32::from(v) * inv;
        }
    }
}

/// Accumulator of one cell.
#[derive(Clone)]
struct Cell {
    sum_point: [f32; 3],
    sum_color: [u32; 3],
    pixels: u32,
    first_prob: usize,
}

/// `⌊x⌋` as an integer without a libm call.
#[inline(always)]
pub(crate) fn floor_i32(x: f32) -> i32 {
    let t = x as i32;
    // Branchless: coordinates change sign across the image, so a branch would mispredict.
    t - i32::from((t as f32) > x)
}

/// Rows per parallel band.
const BAND_ROWS: usize = 32;

/// Aggregates a frame's valid pixels (depth in `[min_depth_m, max_depth_m]`, every `stride`-th
/// pixel in each direction) into cells of `cell_m`.
#[allow(clippy::too_many_arguments)]
pub fn observe(
    frame: &RgbdFrame,
    camera: &PinholeCamera,
    probabilities: &ProbabilityImage,
    cell_m: f32,
    min_depth_m: f32,
    max_depth_m: f32,
    stride: usize,
) -> Result<Observation> {
    let (w, h) = (frame.width(), frame.height());
    if (camera.width, camera.height) != (w, h) {
        return Err(MapError::Shape(format!(
            "frame is {w}x{h} but the camera is {}x{}",
            camera.width, camera.height
        )));
    }
    if (probabilities.width(), probabilities.height()) != (w, h) {
        return Err(MapError::Shape(format!(
            "probabilities are {}x{} but the frame is {w}x{h}",
            probabilities.width(),
            probabilities.height()
        )));
    }
    let classes = probabilities.classes();
    let stride = stride.max(1);
    let inv_cell = 1.0 / cell_m;
    let (wu, hu) = (w as usize, h as usize);
    let (ray_x, ray_y) = camera.ray_tables();
    let depth = frame.depth_m.as_slice();
    let rgb = frame.rgb.as_slice();
    let probs = probabilities.as_slice();

    // Each band of rows aggregates into its own table; bands merge in order afterwards.
    type Band = (Vec<([i32; 3], Cell)>, Vec<f32>);
    let bands: Vec<Band> = (0..hu.div_ceil(BAND_ROWS))
        .into_par_iter()
        .map(|band| {
            // Sized for about one cell per 4 pixels, so tables rarely grow.
            let expected = wu * BAND_ROWS / (4 * stride * stride);
            let mut index: HashMap<[i32; 3], usize> =
                HashMap::with_capacity_and_hasher(expected, Default::default());
            let mut cells: Vec<([i32; 3], Cell)> = Vec::with_capacity(expected);
            let mut sums: Vec<f32> = Vec::with_capacity(expected * classes);
            let mut last: Option<([i32; 3], usize)> = None;
            for v in
                (band * BAND_ROWS..((band + 1) * BAND_ROWS).min(hu)).filter(|v| v % stride == 0)
            {
                for u in (0..wu).step_by(stride) {
                    let i = v * wu + u;
                    let d = depth[i];
                    if !is_valid_depth(d) || d < min_depth_m || d > max_depth_m {
                        continue;
                    }
                    let p = [ray_x[u] * d, ray_y[v] * d, d];
                    let key = [
                        floor_i32(p[0] * inv_cell),
                        floor_i32(p[1] * inv_cell),
                        floor_i32(p[2] * inv_cell),
                    ];
                    let slot = match last {
                        Some((k, s)) if k == key => s,
                        _ => {
                            let s = *index.entry(key).or_insert_with(|| {
                                cells.push((
                                    key,
                                    Cell {
                                        sum_point: [0.0; 3],
                                        sum_color: [0; 3],
                                        pixels: 0,
                                        first_prob: sums.len(),
                                    },
                                ));
                                sums.resize(sums.len() + classes, 0.0);
                                cells.len() - 1
                            });
                            last = Some((key, s));
                            s
                        }
                    };
                    let cell = &mut cells[slot].1;
                    for k in 0..3 {
                        cell.sum_point[k] += p[k];
                        cell.sum_color[k] += u32::from(rgb[i][k]);
                    }
                    cell.pixels += 1;
                    let acc = &mut sums[cell.first_prob..cell.first_prob + classes];
                    for (a, &q) in acc.iter_mut().zip(&probs[i * classes..(i + 1) * classes]) {
                        *a += q;
                    }
                }
            }
            (cells, sums)
        })
        .collect();

    // Merge bands: a cell may straddle two bands. Duplicates are added into their first
    // occurrence (in band order, for determinism); sums stay in the band buffers.
    let total: usize = bands.iter().map(|b| b.0.len()).sum();
    let mut index: HashMap<[i32; 3], (usize, usize)> =
        HashMap::with_capacity_and_hasher(total, Default::default());
    let mut order: Vec<(usize, usize)> = Vec::with_capacity(total);
    let mut bands = bands;
    for b in 0..bands.len() {
        for c in 0..bands[b].0.len() {
            let key = bands[b].0[c].0;
            match index.get(&key) {
                Some(&(fb, fc)) => {
                    let cell = bands[b].0[c].1.clone();
                    let src: Vec<f32> =
                        bands[b].1[cell.first_prob..cell.first_prob + classes].to_vec();
                    let (first_cells, first_sums) = &mut bands[fb];
                    let m = &mut first_cells[fc].1;
                    for k in 0..3 {
                        m.sum_point[k] += cell.sum_point[k];
                        m.sum_color[k] += cell.sum_color[k];
                    }
                    m.pixels += cell.pixels;
                    let first = m.first_prob;
                    for (a, x) in first_sums[first..first + classes].iter_mut().zip(&src) {
                        *a += x;
                    }
                }
                None => {
                    index.insert(key, (b, c));
                    order.push((b, c));
                }
            }
        }
    }

    let mut obs = Observation {
        points_in_camera: Vec::with_capacity(order.len()),
        colors: Vec::with_capacity(order.len()),
        pixels: Vec::with_capacity(order.len()),
        probabilities: Vec::with_capacity(order.len() * classes),
        classes,
    };
    for &(b, c) in &order {
        let cell = &bands[b].0[c].1;
        let n = cell.pixels as f32;
        obs.points_in_camera.push([
            grid_point(cell.sum_point[0] / n),
            grid_point(cell.sum_point[1] / n),
            grid_point(cell.sum_point[2] / n),
        ]);
        let color = |k: usize| ((cell.sum_color[k] as f32 / n) + 0.5) as u8;
        obs.colors.push([color(0), color(1), color(2)]);
        obs.pixels.push(cell.pixels);
        let dist = &bands[b].1[cell.first_prob..cell.first_prob + classes];
        let inv_total = 1.0 / dist.iter().sum::<f32>();
        obs.probabilities.extend(
            dist.iter()
                .map(|p| (p * inv_total * 255.0 + 0.5).min(255.0) as u8),
        );
    }
    Ok(obs)
}

#[cfg(test)]
mod grid_tests {
    use super::*;

    /// `grid_point` equals rounding with `f32::round` on a sweep of values (both signs, halves,
    /// the limits of the sensor range), and is idempotent.
    #[test]
    fn grid_point_is_round() {
        let mut v = -12.0f32;
        while v < 12.0 {
            for x in [
                v,
                v + 0.5 / POINT_STEPS_PER_M,
                -(v + 0.5 / POINT_STEPS_PER_M),
            ] {
                let expected = (x * POINT_STEPS_PER_M).round() / POINT_STEPS_PER_M;
                assert_eq!(grid_point(x), expected, "{x}");
                assert_eq!(grid_point(grid_point(x)), grid_point(x));
            }
            v += 0.000_731;
        }
    }
}
