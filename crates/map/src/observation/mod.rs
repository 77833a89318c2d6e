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
//!
//! | file | owns |
//! |---|---|
//! | `mod.rs` | `Observation`, the band scan of a frame's rows and the merge of the bands |
//! | `row_keys.rs` | the packed cell keys of a row, eight pixels at a time on AVX2 |
//! | `tests.rs` | the grid, the scan against a plain loop and the real kitchen, the AVX2 keys against the portable ones |

use pvmap_core::cpu::{Avx2, Portable, Simd};
use pvmap_core::resample::nearest_indices;
use pvmap_core::{is_valid_depth, PinholeCamera, RgbdFrame};
use pvmap_semantics::ProbabilityImage;
use rayon::prelude::*;

mod row_keys;
#[cfg(test)]
mod tests;

#[cfg(target_arch = "x86_64")]
use row_keys::row_keys_avx2;
use row_keys::KeyRange;

use crate::error::{MapError, Result};
use crate::rounding;
use crate::table::{self, KeyTable};

/// Grid steps per metre of an observation's points (1/8192 m ≈ 0.12 mm, far below a depth
/// sensor's noise and a voxel): points are kept on it so that the map file stores them as
/// integers, which compress to about half of raw `f32`s, and loads them back exactly.
pub const POINT_STEPS_PER_M: f32 = 8192.0;

/// `v` on the grid of [`POINT_STEPS_PER_M`], rounding half away from zero as `f32::round`
/// does (exact for |v| < 1024 m: the result is a multiple of 2⁻¹³), without its libm call.
#[inline]
pub fn grid_point(v: f32) -> f32 {
    crate::rounding::round_half_away(v * POINT_STEPS_PER_M) / POINT_STEPS_PER_M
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

/// The key of a pixel without valid depth (no packed key is `u64::MAX`).
const INVALID: u64 = u64::MAX;

/// Accumulator of one cell within a band; its class sums are `sums[index × C ..]`.
#[derive(Debug, Clone, Copy)]
struct Cell {
    /// The packed cell coordinates ([`table::pack_floor`]).
    key: u64,
    sum_point: [f32; 3],
    sum_color: [u32; 3],
    pixels: u32,
    /// The cell's cube projects inside its band's rows, so no other band can see it and the
    /// merge need not look it up.
    alone: bool,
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

/// `acc[i] += add[i]`, eight lanes at a time through local arrays, which the compiler turns
/// into vector adds (slices of one element type may alias once inlined, which keeps the plain
/// loop scalar). Every lane is still one sum, so the result equals the plain loop's.
#[inline(always)]
fn add_into(acc: &mut [f32], add: &[f32]) {
    let mut a8 = acc.chunks_exact_mut(8);
    let mut b8 = add.chunks_exact(8);
    for (a, b) in (&mut a8).zip(&mut b8) {
        let mut x = [0.0f32; 8];
        let mut y = [0.0f32; 8];
        x.copy_from_slice(a);
        y.copy_from_slice(b);
        for k in 0..8 {
            x[k] += y[k];
        }
        a.copy_from_slice(&x);
    }
    for (a, b) in a8.into_remainder().iter_mut().zip(b8.remainder()) {
        *a += b;
    }
}

/// [`add_into`], on AVX2 where `simd` proves it: the same additions.
#[inline(always)]
fn add_lanes<S: Simd>(simd: S, acc: &mut [f32], add: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    if let Some(avx2) = simd.avx2() {
        return crate::simd::add_assign(avx2, acc, add);
    }
    let _ = simd;
    add_into(acc, add)
}

/// `x` clamped to `[0, 255]` and rounded half up, as `(x + 0.5) as u8` does, in float
/// arithmetic only, so that a loop of it vectorises ([`crate::rounding`]).
#[inline(always)]
fn round_u8(x: f32) -> u8 {
    let floor = rounding::floor_small(x.clamp(0.0, 255.0) + 0.5);
    rounding::small_integer(floor.min(255.0)) as u8
}

/// One band's cells, in order of first sight, with their class sums, and the buffers that
/// found them. Kept in an [`ObserveScratch`] between frames, so that a frame reuses memory
/// already mapped rather than faulting in ~10 MB of fresh pages.
#[derive(Debug, Default)]
struct Band {
    cells: Vec<Cell>,
    sums: Vec<f32>,
    index: KeyTable,
    /// This row's and the previous row's packed keys (`INVALID`: no valid depth) and the
    /// cells of this row and the previous one, by column.
    keys: Vec<u64>,
    above_keys: Vec<u64>,
    slots: Vec<u32>,
    above_slots: Vec<u32>,
    /// This row's depths by column (every `stride`-th pixel), when the stride is not 1.
    depth_columns: Vec<f32>,
}

impl Band {
    /// Empties the band for a frame of `columns` columns and about `expected` cells.
    fn reset(&mut self, columns: usize, expected: usize) {
        self.cells.clear();
        self.sums.clear();
        self.index.reset(expected);
        for row in [&mut self.keys, &mut self.above_keys] {
            row.clear();
            row.resize(columns, INVALID);
        }
        for row in [&mut self.slots, &mut self.above_slots] {
            row.clear();
            row.resize(columns, 0);
        }
    }
}

/// Buffers of [`observe`] kept between frames (a map keeps one).
#[derive(Debug, Default)]
pub(crate) struct ObserveScratch {
    bands: Vec<Band>,
    index: KeyTable,
    order: Vec<(u32, u32)>,
}

impl ObserveScratch {
    /// Heap bytes held.
    pub(crate) fn bytes(&self) -> usize {
        let band = |b: &Band| {
            b.cells.capacity() * std::mem::size_of::<Cell>()
                + b.sums.capacity() * 4
                + b.index.bytes()
                + (b.keys.capacity() + b.above_keys.capacity()) * 8
                + (b.slots.capacity() + b.above_slots.capacity()) * 4
        };
        self.bands.iter().map(band).sum::<usize>() + self.index.bytes() + self.order.capacity() * 8
    }
}

/// What every band of one frame reads.
struct Scan<'a> {
    depth: &'a [f32],
    rgb: &'a [[u8; 3]],
    probs: &'a [f32],
    /// The probability pixel each frame column and row reads (Pillow's nearest neighbour).
    prob_column: &'a [u32],
    prob_row: &'a [u32],
    prob_width: usize,
    ray_x: &'a [f32],
    /// `ray_x` by column (every `stride`-th pixel's).
    ray_x_columns: &'a [f32],
    ray_y: &'a [f32],
    width: usize,
    height: usize,
    stride: usize,
    columns: usize,
    classes: usize,
    inv_cell: f32,
    min_depth_m: f32,
    max_depth_m: f32,
    limit_m: f32,
    cell_m: f32,
    /// Focal length and principal point's row, pixels.
    fy: f32,
    cy: f32,
    /// The AVX2 token where this CPU runs the AVX2 build ([`crate::simd`]).
    avx2: Option<Avx2>,
}

/// The position, row and depth of a pixel too far for packed keys.
type TooFar = (usize, usize, f32);

impl Scan<'_> {
    /// Aggregates band `band`, on the widest vector instructions this CPU has (the same
    /// arithmetic on every path, so the result does not depend on the CPU).
    fn band(&self, band: usize, buffers: &mut Band) -> std::result::Result<(), TooFar> {
        #[cfg(target_arch = "x86_64")]
        if let Some(avx2) = self.avx2 {
            #[allow(unsafe_code)]
            // SAFETY: an `Avx2` token exists only where detection found AVX2.
            return unsafe { self.band_avx2(avx2, band, buffers) };
        }
        self.band_with(Portable, band, buffers)
    }

    /// [`Scan::band_with`] compiled for AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn band_avx2(
        &self,
        avx2: Avx2,
        band: usize,
        buffers: &mut Band,
    ) -> std::result::Result<(), TooFar> {
        self.band_with(avx2, band, buffers)
    }

    /// The band's scan on the kernels `simd` proves this CPU runs.
    #[inline(always)]
    fn band_with<S: Simd>(
        &self,
        simd: S,
        band: usize,
        buffers: &mut Band,
    ) -> std::result::Result<(), TooFar> {
        let Scan {
            depth,
            rgb,
            probs,
            prob_column,
            prob_row,
            prob_width,
            ray_x,
            ray_x_columns,
            ray_y,
            width: wu,
            height: hu,
            stride,
            columns,
            classes,
            inv_cell,
            min_depth_m,
            max_depth_m,
            limit_m,
            cell_m,
            fy,
            cy,
            avx2: _,
        } = *self;
        // Sized for about one cell per 6 pixels; the tables grow if a frame needs more.
        let expected = (wu * BAND_ROWS / (6 * stride * stride)).max(16);
        buffers.reset(columns, expected);
        let Band {
            cells,
            sums,
            index,
            keys,
            above_keys,
            slots,
            above_slots,
            depth_columns,
        } = buffers;
        let first_row = (band * BAND_ROWS).div_ceil(stride) * stride;
        for v in (first_row..((band + 1) * BAND_ROWS).min(hu)).step_by(stride) {
            let row = &depth[v * wu..(v + 1) * wu];
            // Keys of the row, without branches (a loop the compiler vectorises).
            // A valid pixel beyond `limit_m` is flagged by an integer OR, which vectorises (a
            // float maximum would keep the loop scalar).
            let key_of = |d: f32, ray_x: f32| {
                let valid = is_valid_depth(d) && d >= min_depth_m && d <= max_depth_m;
                let packed = table::pack_floor([
                    ray_x * d * inv_cell,
                    ray_y[v] * d * inv_cell,
                    d * inv_cell,
                ]);
                (
                    if valid { packed } else { INVALID },
                    u32::from(valid && d > limit_m),
                )
            };
            // The row's depths by column: contiguous, eight a vector (on AVX2 by intrinsics,
            // the same values), whatever the stride.
            let depths: &[f32] = if stride == 1 {
                row
            } else {
                depth_columns.clear();
                depth_columns.extend(row.iter().step_by(stride));
                depth_columns
            };
            let mut beyond = 0u32;
            let mut done = 0;
            #[cfg(target_arch = "x86_64")]
            if let Some(_avx2) = simd.avx2() {
                let range = KeyRange {
                    ray_y: ray_y[v],
                    inv_cell,
                    min_depth_m,
                    max_depth_m,
                    limit_m,
                };
                #[allow(unsafe_code)]
                // SAFETY: an `Avx2` token exists only where detection found AVX2.
                let (whole, far) = unsafe { row_keys_avx2(keys, depths, ray_x_columns, range) };
                done = whole;
                beyond |= far;
            }
            for ((key, &d), &r) in keys[done..]
                .iter_mut()
                .zip(&depths[done..])
                .zip(&ray_x_columns[done..])
            {
                let (k, far) = key_of(d, r);
                *key = k;
                beyond |= far;
            }
            if beyond != 0 {
                let u = (0..wu)
                    .step_by(stride)
                    .find(|&u| row[u] > limit_m && row[u] <= max_depth_m)
                    .unwrap_or(0);
                return Err((u, v, row[u]));
            }
            let prob_row_start = prob_row[v] as usize * prob_width;
            // Runs of equal keys: one lookup a run, skipped when the pixel above the
            // run's first or last pixel, or the pixel two to the left, lies in the same
            // cell (a quarter fewer lookups).
            let mut start = 0;
            while start < columns {
                let key = keys[start];
                let mut end = start + 1;
                while end < columns && keys[end] == key {
                    end += 1;
                }
                if key != INVALID {
                    let slot = if above_keys[start] == key {
                        above_slots[start]
                    } else if above_keys[end - 1] == key {
                        above_slots[end - 1]
                    } else if start >= 2 && keys[start - 2] == key {
                        // A one-pixel flicker of the depth into the next cell and back.
                        slots[start - 2]
                    } else {
                        index.get_or_insert_with(key, || {
                            cells.push(Cell {
                                key,
                                sum_point: [0.0; 3],
                                sum_color: [0; 3],
                                pixels: 0,
                                alone: false,
                            });
                            sums.resize(sums.len() + classes, 0.0);
                            (cells.len() - 1) as u32
                        })
                    };
                    slots[start..end].fill(slot);
                    let s = slot as usize;
                    let cell = &mut cells[s];
                    let acc = &mut sums[s * classes..(s + 1) * classes];
                    for column in start..end {
                        let u = column * stride;
                        let i = v * wu + u;
                        let d = row[u];
                        let p = [ray_x[u] * d, ray_y[v] * d, d];
                        for k in 0..3 {
                            cell.sum_point[k] += p[k];
                            cell.sum_color[k] += u32::from(rgb[i][k]);
                        }
                        let pi = prob_row_start + prob_column[u] as usize;
                        add_lanes(simd, acc, &probs[pi * classes..(pi + 1) * classes]);
                    }
                    cell.pixels += (end - start) as u32;
                }
                start = end;
            }
            std::mem::swap(keys, above_keys);
            std::mem::swap(slots, above_slots);
        }
        // Which cells no other band can see: those whose cube projects strictly inside this
        // band's rows (a pixel sees a cell only through the cell's projection; half a row of
        // margin covers rounding).
        let (top, bottom) = (
            (band * BAND_ROWS) as f32 - 0.5,
            (((band + 1) * BAND_ROWS).min(hu)) as f32 - 0.5,
        );
        for cell in cells.iter_mut() {
            let [_, y, z] = table::unpack(cell.key);
            let (y0, y1) = (y as f32 * cell_m, (y + 1) as f32 * cell_m);
            let (z0, z1) = (z as f32 * cell_m, (z + 1) as f32 * cell_m);
            if z0 <= 0.0 {
                continue;
            }
            let row = |y: f32, z: f32| fy * y / z + cy;
            let rows = [row(y0, z0), row(y0, z1), row(y1, z0), row(y1, z1)];
            let first = rows.iter().fold(f32::INFINITY, |m, &r| m.min(r));
            let last = rows.iter().fold(f32::NEG_INFINITY, |m, &r| m.max(r));
            cell.alone = first >= top && last <= bottom;
        }
        Ok(())
    }
}

/// Aggregates a frame's valid pixels (depth in `[min_depth_m, max_depth_m]`, every `stride`-th
/// pixel in each direction) into cells of `cell_m`.
///
/// Cells are numbered in order of first sight in row-major scan order, so the result does
/// not depend on the number of threads. Each band of rows aggregates on its own: a row's keys
/// are computed first, then each run of equal keys is looked up once (in a hash table only
/// when neither the pixels above the run's ends nor the pixel two to its left lie in the same
/// cell); bands are then merged.
///
/// The probabilities may have another size than the frame (a segmenter's own resolution, e.g.
/// 160×128 or 513×513 for 640×480): pixel `(u, v)` then reads the probability pixel Pillow's
/// nearest-neighbour resize gives it (`pvmap_core::resample::nearest_indices` along each axis),
/// which gives exactly the observation of that resize, without making it (16× less to read at
/// a quarter of the resolution).
///
/// Errors: the frame and camera disagree in size, the probabilities are empty, or a valid pixel lies more than 2²⁰ cells from the optical axis (packed keys hold no more;
/// 21 km at 2 cm).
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
    observe_with(
        &mut ObserveScratch::default(),
        frame,
        camera,
        probabilities,
        cell_m,
        min_depth_m,
        max_depth_m,
        stride,
    )
}

/// [`observe`] on buffers kept from earlier frames.
#[allow(clippy::too_many_arguments)]
pub(crate) fn observe_with(
    scratch: &mut ObserveScratch,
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
    let (pw, ph) = (probabilities.width(), probabilities.height());
    if pw == 0 || ph == 0 {
        return Err(MapError::Shape(format!(
            "probabilities are {pw}x{ph} (empty) for a {w}x{h} frame"
        )));
    }
    let classes = probabilities.classes();
    let stride = stride.max(1);
    let inv_cell = 1.0 / cell_m;
    let (wu, hu) = (w as usize, h as usize);
    let (ray_x, ray_y) = camera.ray_tables();
    let ray_x_columns: Vec<f32> = ray_x.iter().copied().step_by(stride).collect();
    let depth = frame.depth_m.as_slice();
    let rgb = frame.rgb.as_slice();
    let probs = probabilities.as_slice();
    let columns = wu.div_ceil(stride);
    // Nearest probability pixel of each frame column and row (the identity at full size).
    let (prob_column, prob_row) = (nearest_indices(pw, w), nearest_indices(ph, h));

    // The farthest a pixel reaches from the optical axis, in cells: packed keys hold
    // ±2²⁰ cells on each axis (`table::LIMIT`).
    let reach = |rays: &[f32]| rays.iter().fold(1.0f32, |m, r| m.max(r.abs()));
    let limit_m = (table::LIMIT - 1) as f32 * cell_m / reach(&ray_x).max(reach(&ray_y));

    let scan = Scan {
        depth,
        rgb,
        probs,
        prob_column: &prob_column,
        prob_row: &prob_row,
        prob_width: pw as usize,
        ray_x: &ray_x,
        ray_x_columns: &ray_x_columns,
        ray_y: &ray_y,
        width: wu,
        height: hu,
        stride,
        columns,
        classes,
        inv_cell,
        min_depth_m,
        max_depth_m,
        limit_m,
        cell_m,
        fy: camera.fy as f32,
        cy: camera.cy as f32,
        avx2: crate::simd::avx2(),
    };
    let band_count = hu.div_ceil(BAND_ROWS);
    let ObserveScratch {
        bands,
        index,
        order,
    } = scratch;
    bands.resize_with(band_count, Band::default);
    let bands = &mut bands[..band_count];
    let scanned: Vec<std::result::Result<(), TooFar>> = bands
        .par_iter_mut()
        .enumerate()
        .map(|(band, buffers)| scan.band(band, buffers))
        .collect();
    if let Some(Err((u, v, d))) = scanned.into_iter().find(|r| r.is_err()) {
        return Err(MapError::Config(format!(
            "pixel ({u}, {v}) at depth {d} m lies beyond the {limit_m:.0} m that cells of \
             {cell_m} m can address; lower max_depth_m or use larger voxels"
        )));
    }

    // Merge bands: a cell may straddle two bands. Duplicates are added into their first
    // occurrence (in band order, for determinism).
    // Only cells another band may also see enter the table (a fifth of them, typically):
    // sized for those, it stays in cache.
    let shared: usize = bands
        .iter()
        .map(|b| b.cells.iter().filter(|c| !c.alone).count())
        .sum();
    index.reset(shared);
    order.clear();
    for b in 0..bands.len() {
        let (earlier, later) = bands.split_at_mut(b);
        let this = &later[0];
        for (c, cell) in this.cells.iter().enumerate() {
            if cell.alone {
                order.push((b as u32, c as u32));
                continue;
            }
            let next = order.len() as u32;
            let first = index.get_or_insert_with(cell.key, || next);
            if first == next {
                order.push((b as u32, c as u32));
                continue;
            }
            // The first occurrence lies in an earlier band.
            let (fb, fc) = order[first as usize];
            let (fb, fc) = (fb as usize, fc as usize);
            let into = &mut earlier[fb];
            let m = &mut into.cells[fc];
            for k in 0..3 {
                m.sum_point[k] += cell.sum_point[k];
                m.sum_color[k] += cell.sum_color[k];
            }
            m.pixels += cell.pixels;
            add_into(
                &mut into.sums[fc * classes..(fc + 1) * classes],
                &this.sums[c * classes..(c + 1) * classes],
            );
        }
    }

    // The cells' means, in parallel chunks.
    let cells = order.len();
    let mut obs = Observation {
        points_in_camera: vec![[0.0; 3]; cells],
        colors: vec![[0; 3]; cells],
        pixels: vec![0; cells],
        probabilities: vec![0; cells * classes],
        classes,
    };
    const CHUNK: usize = 512;
    obs.points_in_camera
        .par_chunks_mut(CHUNK)
        .zip(obs.colors.par_chunks_mut(CHUNK))
        .zip(obs.pixels.par_chunks_mut(CHUNK))
        .zip(obs.probabilities.par_chunks_mut(CHUNK * classes.max(1)))
        .zip(order.par_chunks(CHUNK))
        .for_each(|((((points, colors), pixels), probabilities), order)| {
            for (c, &(b, i)) in order.iter().enumerate() {
                let band = &bands[b as usize];
                let i = i as usize;
                let cell = &band.cells[i];
                let n = cell.pixels as f32;
                points[c] = std::array::from_fn(|k| grid_point(cell.sum_point[k] / n));
                colors[c] = std::array::from_fn(|k| ((cell.sum_color[k] as f32 / n) + 0.5) as u8);
                pixels[c] = cell.pixels;
                let dist = &band.sums[i * classes..(i + 1) * classes];
                let inv_total = 1.0 / crate::fusion::lane_sum(dist);
                for (o, p) in probabilities[c * classes..(c + 1) * classes]
                    .iter_mut()
                    .zip(dist)
                {
                    *o = round_u8(p * inv_total * 255.0);
                }
            }
        });
    Ok(obs)
}
