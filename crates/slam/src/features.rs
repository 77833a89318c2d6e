//! ORB features: FAST-9 corners on an image pyramid, spread over the image by a grid, with
//! intensity-centroid orientation and steered binary (rBRIEF-style) 256-bit descriptors.
//!
//! The default extractor, [`OrbExtractor`], is pure Rust and single-threaded (tracking runs on
//! one core). With the `opencv` cargo feature, `opencv_orb::OpencvOrb` wraps OpenCV's
//! ORB behind the same [`FeatureExtractor`] trait.
//!
//! Conventions: keypoint coordinates are pixel centres of the full-resolution image (`(0, 0)`
//! is the centre of the top-left pixel); `octave` is the pyramid level (level `l` is the image
//! scaled by `1 / scale_factor^l`); angles are radians, measured from +x towards +y (image
//! down), in `[0, 2π)`.
//!
//! What differs from OpenCV's ORB, on purpose: corners are ranked by the FAST score (as
//! ORB-SLAM does) rather than the Harris score; the test-pair pattern is sampled once from a
//! frozen seeded generator (isotropic Gaussian, σ = 31/5, inside a disc of radius 13, as in
//! BRIEF's G II) instead of OpenCV's learned table, so descriptors are not interchangeable with
//! OpenCV's; orientation is binned to 12° (30 pre-rotated patterns, as in the ORB paper).

use nalgebra::Point3;
use pvmap_core::image::{is_valid_depth, DepthImage, RgbImage};
use pvmap_core::rng::Rng;
use pvmap_core::PinholeCamera;

/// A 256-bit binary descriptor.
pub type Descriptor = [u64; 4];

/// Hamming distance between two descriptors.
#[inline]
pub fn hamming(a: &Descriptor, b: &Descriptor) -> u32 {
    (a[0] ^ b[0]).count_ones()
        + (a[1] ^ b[1]).count_ones()
        + (a[2] ^ b[2]).count_ones()
        + (a[3] ^ b[3]).count_ones()
}

/// One detected corner.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoint {
    /// Column of the full-resolution image, pixels.
    pub x: f32,
    /// Row of the full-resolution image, pixels.
    pub y: f32,
    /// Pyramid level it was found on.
    pub octave: u8,
    /// Orientation, radians in `[0, 2π)`.
    pub angle_rad: f32,
    /// FAST score (higher is stronger).
    pub response: f32,
}

/// An 8-bit greyscale image.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct GreyImage {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// Row-major intensities.
    pub data: Vec<u8>,
}

impl GreyImage {
    /// Luma (ITU-R BT.601 weights, 8-bit fixed point) of a colour image.
    pub fn from_rgb(rgb: &RgbImage) -> Self {
        let data = rgb
            .as_slice()
            .iter()
            .map(|p| {
                ((77 * u32::from(p[0]) + 150 * u32::from(p[1]) + 29 * u32::from(p[2]) + 128) >> 8)
                    as u8
            })
            .collect();
        Self {
            width: rgb.width() as usize,
            height: rgb.height() as usize,
            data,
        }
    }

    /// Bilinear resize to `width × height` (pixel centres aligned, as OpenCV's INTER_LINEAR).
    pub fn resized(&self, width: usize, height: usize) -> Self {
        let mut data = vec![0u8; width * height];
        if self.width == 0 || self.height == 0 || width == 0 || height == 0 {
            return Self {
                width,
                height,
                data,
            };
        }
        let sx = self.width as f32 / width as f32;
        let sy = self.height as f32 / height as f32;
        // Per-column source index and 8-bit weight.
        let cols: Vec<(usize, u32)> = (0..width)
            .map(|x| {
                let fx = ((x as f32 + 0.5) * sx - 0.5).max(0.0);
                let x0 = (fx as usize).min(self.width - 1);
                let w = ((fx - x0 as f32) * 256.0) as u32;
                (x0, w.min(256))
            })
            .collect();
        for y in 0..height {
            let fy = ((y as f32 + 0.5) * sy - 0.5).max(0.0);
            let y0 = (fy as usize).min(self.height - 1);
            let y1 = (y0 + 1).min(self.height - 1);
            let wy = ((fy - y0 as f32) * 256.0) as u32;
            let r0 = &self.data[y0 * self.width..(y0 + 1) * self.width];
            let r1 = &self.data[y1 * self.width..(y1 + 1) * self.width];
            let out = &mut data[y * width..(y + 1) * width];
            for (o, &(x0, wx)) in out.iter_mut().zip(&cols) {
                let x1 = (x0 + 1).min(self.width - 1);
                let top = u32::from(r0[x0]) * (256 - wx) + u32::from(r0[x1]) * wx;
                let bottom = u32::from(r1[x0]) * (256 - wx) + u32::from(r1[x1]) * wx;
                *o = ((top * (256 - wy) + bottom * wy + (1 << 15)) >> 16) as u8;
            }
        }
        Self {
            width,
            height,
            data,
        }
    }

    /// Gaussian blur, 7×7 separable, σ = 2 (8-bit fixed-point weights summing to 256, so
    /// every sum fits a u16 and the passes vectorise), borders clamped.
    fn blurred_into(&self, tmp: &mut Vec<u8>, out: &mut Vec<u8>) {
        const K: [u16; 7] = [18, 34, 49, 54, 49, 34, 18];
        let (w, h) = (self.width, self.height);
        tmp.clear();
        tmp.resize(w * h, 0);
        out.clear();
        out.resize(w * h, 0);
        if w == 0 || h == 0 {
            return;
        }
        let mut padded = vec![0u8; w + 6];
        let mut acc = vec![0u16; w];
        for y in 0..h {
            let row = &self.data[y * w..(y + 1) * w];
            padded[3..3 + w].copy_from_slice(row);
            for k in 0..3 {
                padded[k] = row[0];
                padded[w + 3 + k] = row[w - 1];
            }
            acc.iter_mut().for_each(|a| *a = 128);
            for (k, &kw) in K.iter().enumerate() {
                for (a, &v) in acc.iter_mut().zip(&padded[k..k + w]) {
                    *a += kw * u16::from(v);
                }
            }
            for (t, &a) in tmp[y * w..(y + 1) * w].iter_mut().zip(&acc) {
                *t = (a >> 8) as u8;
            }
        }
        for y in 0..h {
            acc.iter_mut().for_each(|a| *a = 128);
            for (k, &kw) in K.iter().enumerate() {
                let yy = (y + k).saturating_sub(3).min(h - 1);
                for (a, &v) in acc.iter_mut().zip(&tmp[yy * w..(yy + 1) * w]) {
                    *a += kw * u16::from(v);
                }
            }
            for (o, &a) in out[y * w..(y + 1) * w].iter_mut().zip(&acc) {
                *o = (a >> 8) as u8;
            }
        }
    }
}

/// Extracts keypoints and descriptors from a greyscale image.
pub trait FeatureExtractor: Send {
    /// Keypoints and their descriptors (same length, same order).
    fn extract(&mut self, image: &GreyImage) -> (Vec<Keypoint>, Vec<Descriptor>);

    /// The pyramid's scale factor (to turn an octave into a scale).
    fn scale_factor(&self) -> f32;
}

/// ORB settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OrbConfig {
    /// Keypoints wanted per frame (fewer where texture does not allow).
    pub features: usize,
    /// Pyramid levels.
    pub levels: usize,
    /// Scale between levels.
    pub scale_factor: f32,
    /// FAST threshold tried first.
    pub fast_threshold: u8,
    /// FAST threshold for grid cells where the first found nothing.
    pub min_fast_threshold: u8,
    /// Grid cell size at each level, pixels.
    pub cell_px: usize,
}

impl Default for OrbConfig {
    fn default() -> Self {
        Self {
            features: 1000,
            levels: 8,
            scale_factor: 1.2,
            fast_threshold: 20,
            min_fast_threshold: 7,
            cell_px: 30,
        }
    }
}

/// Half the orientation patch, pixels.
const HALF_PATCH: i32 = 15;
/// Distance from the level's border inside which no keypoint is kept.
const BORDER: usize = 16;
/// Radius of the disc the test pairs are sampled in.
const PATTERN_RADIUS: f64 = 13.0;
/// Orientation bins of the pre-rotated patterns.
const ANGLE_BINS: usize = 30;

/// The FAST circle of radius 3 (Bresenham), clockwise from the top.
const CIRCLE: [(i32, i32); 16] = [
    (0, -3),
    (1, -3),
    (2, -2),
    (3, -1),
    (3, 0),
    (3, 1),
    (2, 2),
    (1, 3),
    (0, 3),
    (-1, 3),
    (-2, 2),
    (-3, 1),
    (-3, 0),
    (-3, -1),
    (-2, -2),
    (-1, -3),
];

/// The pure-Rust ORB extractor (reuses its buffers across frames).
#[derive(Debug, Clone)]
pub struct OrbExtractor {
    config: OrbConfig,
    /// 256 test pairs, `(ax, ay, bx, by)`, per orientation bin.
    rotated: Vec<[(i8, i8, i8, i8); 256]>,
    /// Per row of the orientation disc, its half width.
    disc_half_width: Vec<i32>,
    scores: Vec<u8>,
    blur_tmp: Vec<u8>,
    blurred: Vec<u8>,
}

impl OrbExtractor {
    /// An extractor; settings out of range are clamped (≥ 1 level, scale > 1, ≥ 1 feature).
    pub fn new(mut config: OrbConfig) -> Self {
        config.levels = config.levels.clamp(1, 16);
        if !(config.scale_factor.is_finite() && config.scale_factor > 1.0) {
            config.scale_factor = 1.2;
        }
        config.features = config.features.max(1);
        config.cell_px = config.cell_px.max(8);
        config.min_fast_threshold = config.min_fast_threshold.min(config.fast_threshold);
        let pattern = sample_pattern();
        let rotated = (0..ANGLE_BINS)
            .map(|bin| {
                let theta = bin as f64 * std::f64::consts::TAU / ANGLE_BINS as f64;
                let (s, c) = theta.sin_cos();
                let rot = |x: f64, y: f64| -> (i8, i8) {
                    ((c * x - s * y).round() as i8, (s * x + c * y).round() as i8)
                };
                let mut pairs = [(0i8, 0i8, 0i8, 0i8); 256];
                for (p, &(ax, ay, bx, by)) in pairs.iter_mut().zip(&pattern) {
                    let (rax, ray) = rot(ax, ay);
                    let (rbx, rby) = rot(bx, by);
                    *p = (rax, ray, rbx, rby);
                }
                pairs
            })
            .collect();
        let disc_half_width = (-HALF_PATCH..=HALF_PATCH)
            .map(|dy| {
                let r2 = (HALF_PATCH * HALF_PATCH - dy * dy) as f64;
                r2.sqrt().floor() as i32
            })
            .collect();
        Self {
            config,
            rotated,
            disc_half_width,
            scores: Vec::new(),
            blur_tmp: Vec::new(),
            blurred: Vec::new(),
        }
    }

    /// The settings in use.
    pub fn config(&self) -> &OrbConfig {
        &self.config
    }

    /// Keypoints wanted on each level: geometric in the level's linear scale, as ORB-SLAM.
    fn per_level_targets(&self) -> Vec<usize> {
        let levels = self.config.levels;
        let factor = 1.0 / f64::from(self.config.scale_factor);
        let n = self.config.features as f64;
        let first = n * (1.0 - factor) / (1.0 - factor.powi(levels as i32));
        let mut targets = Vec::with_capacity(levels);
        let mut sum = 0usize;
        for l in 0..levels {
            let t = if l + 1 == levels {
                self.config.features.saturating_sub(sum)
            } else {
                (first * factor.powi(l as i32)).round() as usize
            };
            sum += t;
            targets.push(t);
        }
        targets
    }

    /// FAST-9 corners of one level with 3×3 non-maximum suppression, spread by the grid.
    fn detect_level(&mut self, image: &GreyImage, target: usize) -> Vec<(usize, usize, u8)> {
        let (w, h) = (image.width, image.height);
        if w <= 2 * BORDER || h <= 2 * BORDER || target == 0 {
            return Vec::new();
        }
        self.scores.clear();
        self.scores.resize(w * h, 0);
        let cell = self.config.cell_px;
        let (x_lo, x_hi, y_lo, y_hi) = (BORDER, w - BORDER, BORDER, h - BORDER);
        let cells_x = (x_hi - x_lo).div_ceil(cell);
        let cells_y = (y_hi - y_lo).div_ceil(cell);
        let offsets: [isize; 16] = CIRCLE.map(|(dx, dy)| dy as isize * w as isize + dx as isize);
        // The whole level at the main threshold (long rows vectorise), then cells where that
        // found nothing again at the low threshold.
        fast_region(
            &image.data,
            w,
            &offsets,
            (x_lo, y_lo, x_hi, y_hi),
            self.config.fast_threshold,
            &mut self.scores,
            None,
        );
        if self.config.min_fast_threshold < self.config.fast_threshold {
            // Per band of cell rows: which columns lie in a cell that found nothing.
            let mut allow = vec![false; w];
            for cy in 0..cells_y {
                let y0 = y_lo + cy * cell;
                let y1 = (y0 + cell).min(y_hi);
                let mut any = false;
                for cx in 0..cells_x {
                    let x0 = x_lo + cx * cell;
                    let x1 = (x0 + cell).min(x_hi);
                    let empty = (y0..y1)
                        .all(|y| self.scores[y * w + x0..y * w + x1].iter().all(|&s| s == 0));
                    allow[x0..x1].iter_mut().for_each(|a| *a = empty);
                    any |= empty;
                }
                if any {
                    fast_region(
                        &image.data,
                        w,
                        &offsets,
                        (x_lo, y0, x_hi, y1),
                        self.config.min_fast_threshold,
                        &mut self.scores,
                        Some(&allow),
                    );
                }
            }
        }
        // Non-maximum suppression, bucketed by cell.
        let mut buckets: Vec<Vec<(usize, usize, u8)>> = vec![Vec::new(); cells_x * cells_y];
        for y in y_lo..y_hi {
            let row = y * w;
            for x in x_lo..x_hi {
                let s = self.scores[row + x];
                if s == 0 {
                    continue;
                }
                let sc = &self.scores;
                // Strictly greater than earlier neighbours, at least as great as later ones.
                let before = [row - w + x - 1, row - w + x, row - w + x + 1, row + x - 1];
                let after = [row + x + 1, row + w + x - 1, row + w + x, row + w + x + 1];
                if before.iter().all(|&i| s > sc[i]) && after.iter().all(|&i| s >= sc[i]) {
                    let b = ((y - y_lo) / cell) * cells_x + (x - x_lo) / cell;
                    buckets[b].push((x, y, s));
                }
            }
        }
        for b in &mut buckets {
            // Strongest first; position breaks ties so the order is deterministic.
            b.sort_unstable_by(|a, c| c.2.cmp(&a.2).then((a.1, a.0).cmp(&(c.1, c.0))));
        }
        // Round robin over the cells: each cell's best, then each cell's second best, ...
        let mut out = Vec::with_capacity(target);
        let mut rank = 0;
        loop {
            let mut any = false;
            let mut round: Vec<(usize, usize, u8)> = buckets
                .iter()
                .filter_map(|b| {
                    let k = b.get(rank).copied();
                    any |= k.is_some();
                    k
                })
                .collect();
            if !any {
                break;
            }
            if out.len() + round.len() > target {
                round.sort_unstable_by(|a, c| c.2.cmp(&a.2).then((a.1, a.0).cmp(&(c.1, c.0))));
                round.truncate(target - out.len());
            }
            out.extend(round);
            if out.len() >= target {
                break;
            }
            rank += 1;
        }
        out
    }

    /// Intensity-centroid orientation at `(x, y)` of `image`.
    fn orientation(&self, image: &GreyImage, x: usize, y: usize) -> f32 {
        let mut m01 = 0i32;
        let mut m10 = 0i32;
        for (row, &half) in self.disc_half_width.iter().enumerate() {
            let dy = row as i32 - HALF_PATCH;
            let yy = (y as i32 + dy) as usize;
            let start = yy * image.width + x - half as usize;
            let span = &image.data[start..start + 2 * half as usize + 1];
            let mut sum_row = 0i32;
            for (dx, &v) in (-half..=half).zip(span) {
                m10 += dx * i32::from(v);
                sum_row += i32::from(v);
            }
            m01 += dy * sum_row;
        }
        let a = (m01 as f32).atan2(m10 as f32);
        if a < 0.0 {
            a + std::f32::consts::TAU
        } else {
            a
        }
    }

    /// The steered descriptor at `(x, y)` of the blurred level.
    fn describe(&self, width: usize, x: usize, y: usize, angle_rad: f32) -> Descriptor {
        let bin =
            ((angle_rad / std::f32::consts::TAU * ANGLE_BINS as f32).round() as usize) % ANGLE_BINS;
        let pairs = &self.rotated[bin];
        let centre = (y * width + x) as isize;
        let w = width as isize;
        let img = &self.blurred;
        let mut d = [0u64; 4];
        for (i, &(ax, ay, bx, by)) in pairs.iter().enumerate() {
            let a = img[(centre + isize::from(ay) * w + isize::from(ax)) as usize];
            let b = img[(centre + isize::from(by) * w + isize::from(bx)) as usize];
            if a < b {
                d[i / 64] |= 1u64 << (i % 64);
            }
        }
        d
    }
}

impl Default for OrbExtractor {
    fn default() -> Self {
        Self::new(OrbConfig::default())
    }
}

impl FeatureExtractor for OrbExtractor {
    fn extract(&mut self, image: &GreyImage) -> (Vec<Keypoint>, Vec<Descriptor>) {
        let targets = self.per_level_targets();
        let mut keypoints = Vec::with_capacity(self.config.features);
        let mut descriptors = Vec::with_capacity(self.config.features);
        let mut scale = 1.0f32;
        for (level, &target) in targets.iter().enumerate() {
            // Level 0 is the image itself; each further level is resized from it.
            let level_image = if level == 0 {
                std::borrow::Cow::Borrowed(image)
            } else {
                scale *= self.config.scale_factor;
                let w = (image.width as f32 / scale).round() as usize;
                let h = (image.height as f32 / scale).round() as usize;
                std::borrow::Cow::Owned(image.resized(w, h))
            };
            let corners = self.detect_level(&level_image, target);
            if corners.is_empty() {
                continue;
            }
            level_image.blurred_into(&mut self.blur_tmp, &mut self.blurred);
            for (x, y, score) in corners {
                let angle_rad = self.orientation(&level_image, x, y);
                descriptors.push(self.describe(level_image.width, x, y, angle_rad));
                // Level pixel centres map to full-resolution pixel centres.
                keypoints.push(Keypoint {
                    x: (x as f32 + 0.5) * scale - 0.5,
                    y: (y as f32 + 0.5) * scale - 0.5,
                    octave: level as u8,
                    angle_rad,
                    response: f32::from(score),
                });
            }
        }
        (keypoints, descriptors)
    }

    fn scale_factor(&self) -> f32 {
        self.config.scale_factor
    }
}

/// The frozen test-pair pattern: 256 pairs in a disc of radius 13, Gaussian σ = 31/5.
fn sample_pattern() -> Vec<(f64, f64, f64, f64)> {
    let mut rng = Rng::new(0x000b_5eed);
    let sigma = 31.0 / 5.0;
    let point = |rng: &mut Rng| loop {
        let (a, b) = rng.normal_pair();
        let (x, y) = ((a * sigma).round(), (b * sigma).round());
        if x * x + y * y <= PATTERN_RADIUS * PATTERN_RADIUS {
            return (x, y);
        }
    };
    let mut pairs = Vec::with_capacity(256);
    while pairs.len() < 256 {
        let (ax, ay) = point(&mut rng);
        let (bx, by) = point(&mut rng);
        if (ax, ay) != (bx, by) {
            pairs.push((ax, ay, bx, by));
        }
    }
    pairs
}

/// FAST-9 in a region, testing only columns where `allow` (indexed by column) is true if it
/// is given; writes the scores (≥ 1) of corners into `scores`.
///
/// A branch-free first pass over each row (which the compiler vectorises) looks at the eight
/// even positions of the circle: any 9-arc holds four consecutive ones, so a pixel is a
/// candidate only if four circularly consecutive even positions are all brighter, or all
/// darker, than the centre by more than the threshold. Only candidates get the full test.
fn fast_region(
    data: &[u8],
    width: usize,
    offsets: &[isize; 16],
    (x0, y0, x1, y1): (usize, usize, usize, usize),
    threshold: u8,
    scores: &mut [u8],
    allow: Option<&[bool]>,
) {
    let t = threshold.max(1);
    let ti = i16::from(t);
    let n = x1.saturating_sub(x0);
    let mut candidate = vec![0u8; n];
    let (mut hi, mut lo) = (vec![0u8; n], vec![0u8; n]);
    let (mut bright, mut dark) = (vec![0u8; n], vec![0u8; n]);
    // Even circle positions 0, 2, …, 14 as (dx, dy).
    let even: [(isize, isize); 8] = [
        (0, -3),
        (2, -2),
        (3, 0),
        (2, 2),
        (0, 3),
        (-2, 2),
        (-3, 0),
        (-2, -2),
    ];
    for y in y0..y1 {
        let centre_start = y * width + x0;
        let centre = &data[centre_start..centre_start + n];
        let ring: [&[u8]; 8] = even.map(|(dx, dy)| {
            let start = (centre_start as isize + dy * width as isize + dx) as usize;
            &data[start..start + n]
        });
        // Bit masks of the even positions brighter / darker than the centre, built one
        // position at a time (each pass is a plain vectorisable loop).
        for (h, &c) in hi.iter_mut().zip(centre) {
            *h = c.saturating_add(t);
        }
        for (l, &c) in lo.iter_mut().zip(centre) {
            *l = c.saturating_sub(t);
        }
        bright.iter_mut().for_each(|b| *b = 0);
        dark.iter_mut().for_each(|d| *d = 0);
        for (bit, r) in ring.iter().enumerate() {
            let flag = 1u8 << bit;
            for ((b, &v), &h) in bright.iter_mut().zip(&r[..n]).zip(&hi) {
                *b |= if v > h { flag } else { 0 };
            }
            for ((d, &v), &l) in dark.iter_mut().zip(&r[..n]).zip(&lo) {
                *d |= if v < l { flag } else { 0 };
            }
        }
        for ((c, &b), &d) in candidate.iter_mut().zip(&bright).zip(&dark) {
            let ab = b & b.rotate_right(1);
            let ad = d & d.rotate_right(1);
            *c = (ab & ab.rotate_right(2)) | (ad & ad.rotate_right(2));
        }
        for (k, &cand) in candidate.iter().enumerate() {
            if cand == 0 || allow.is_some_and(|a| !a[x0 + k]) {
                continue;
            }
            let i = centre_start + k;
            let p = i16::from(data[i]);
            let (hi, lo) = (p + ti, p - ti);
            let mut ring = [0i16; 16];
            let mut bright = 0u32;
            let mut dark = 0u32;
            for (q, r) in ring.iter_mut().enumerate() {
                let v = i16::from(data[(i as isize + offsets[q]) as usize]);
                *r = v - p;
                bright |= u32::from(v > hi) << q;
                dark |= u32::from(v < lo) << q;
            }
            if !has_arc9(bright) && !has_arc9(dark) {
                continue;
            }
            // Score: the largest threshold for which it is still a corner, i.e. the largest
            // over arcs of 9 of the smallest difference along the arc (sliding minima).
            let neg: [i16; 16] = ring.map(|v| -v);
            let best = arc9_max_min(&ring).max(arc9_max_min(&neg));
            scores[i] = best.clamp(1, 255) as u8;
        }
    }
}

/// The largest, over the 16 circular arcs of 9, of the smallest value on the arc.
#[inline]
fn arc9_max_min(r: &[i16; 16]) -> i16 {
    let m2: [i16; 16] = std::array::from_fn(|k| r[k].min(r[(k + 1) & 15]));
    let m4: [i16; 16] = std::array::from_fn(|k| m2[k].min(m2[(k + 2) & 15]));
    let m8: [i16; 16] = std::array::from_fn(|k| m4[k].min(m4[(k + 4) & 15]));
    (0..16)
        .map(|k| m8[k].min(r[(k + 8) & 15]))
        .max()
        .unwrap_or(0)
}

/// Whether a 16-bit circular mask has 9 consecutive set bits.
#[inline]
fn has_arc9(mask: u32) -> bool {
    let m = mask | (mask << 16);
    let a = m & (m >> 1);
    let b = a & (a >> 2);
    let c = b & (b >> 4);
    (c & (m >> 8)) != 0
}

/// Keypoints of one frame with their descriptors and, where depth is valid, their 3D points.
#[derive(Debug, Clone, Default)]
pub struct FrameFeatures {
    /// The keypoints.
    pub keypoints: Vec<Keypoint>,
    /// Their descriptors.
    pub descriptors: Vec<Descriptor>,
    /// Their points in the camera frame, metres (`None` without valid, consistent depth).
    pub points_in_camera: Vec<Option<Point3<f32>>>,
    /// A grid over the image for radius searches.
    pub grid: FeatureGrid,
}

/// A rolling-shutter colour camera in motion: row `v` of an image of height `h` is read at
/// `readout_s · (v / h − ½)` after the frame's timestamp, while the camera turns at
/// `angular_velocity_rad_s` (in its own frame, `camera_t_from_camera_{t+δ} = Exp(ω δ)`).
///
/// Only rotation is compensated: at hand-held speeds it moves pixels by an order of magnitude
/// more than translation does during a readout (80 °/s over 15 ms: 11 px at 525 px focal
/// length; 0.4 m/s at 2 m: 1.6 px).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RollingShutter {
    /// Time from the first row to the last, seconds.
    pub readout_s: f64,
    /// Angular velocity in the camera frame, radians per second.
    pub angular_velocity_rad_s: nalgebra::Vector3<f64>,
}

impl RollingShutter {
    /// Where a pixel observed at `(x, y)` by the moving shutter would be seen at the frame's
    /// timestamp.
    pub fn to_frame_time(&self, camera: &PinholeCamera, x: f32, y: f32) -> (f32, f32) {
        let delta_s = self.readout_s * (f64::from(y) / f64::from(camera.height.max(1)) - 0.5);
        let rotation = nalgebra::Rotation3::new(self.angular_velocity_rad_s * delta_s);
        let ray = nalgebra::Vector3::new(
            (f64::from(x) - camera.cx) / camera.fx,
            (f64::from(y) - camera.cy) / camera.fy,
            1.0,
        );
        let r = rotation * ray;
        if r.z <= 1e-9 {
            return (x, y);
        }
        (
            (camera.fx * r.x / r.z + camera.cx) as f32,
            (camera.fy * r.y / r.z + camera.cy) as f32,
        )
    }
}

/// Depth settings for lifting keypoints to 3D.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DepthRange {
    /// Nearest depth used, metres.
    pub min_depth_m: f32,
    /// Farthest depth used, metres.
    pub max_depth_m: f32,
    /// A keypoint's 3×3 depth neighbourhood may spread by at most this fraction of its depth
    /// (corners on depth edges are ambiguous).
    pub max_spread_ratio: f32,
}

impl Default for DepthRange {
    fn default() -> Self {
        Self {
            min_depth_m: 0.3,
            max_depth_m: 6.0,
            max_spread_ratio: 0.03,
        }
    }
}

impl FrameFeatures {
    /// Extracts features from a frame and lifts them to 3D with its depth.
    pub fn from_frame(
        extractor: &mut dyn FeatureExtractor,
        rgb: &RgbImage,
        depth_m: &DepthImage,
        camera: &PinholeCamera,
        range: &DepthRange,
    ) -> Self {
        Self::from_frame_with_shutter(extractor, rgb, depth_m, camera, range, None)
    }

    /// [`FrameFeatures::from_frame`] for a colour camera with a rolling shutter: each keypoint
    /// is moved to where the camera at the frame's timestamp (the depth image's) would have
    /// seen it, before it is lifted to 3D and used.
    pub fn from_frame_with_shutter(
        extractor: &mut dyn FeatureExtractor,
        rgb: &RgbImage,
        depth_m: &DepthImage,
        camera: &PinholeCamera,
        range: &DepthRange,
        shutter: Option<&RollingShutter>,
    ) -> Self {
        let grey = GreyImage::from_rgb(rgb);
        let (mut keypoints, descriptors) = extractor.extract(&grey);
        if let Some(shutter) = shutter {
            for k in &mut keypoints {
                (k.x, k.y) = shutter.to_frame_time(camera, k.x, k.y);
            }
        }
        let points_in_camera = keypoints
            .iter()
            .map(|k| lift(k, depth_m, camera, range))
            .collect();
        let grid = FeatureGrid::new(&keypoints, grey.width, grey.height);
        Self {
            keypoints,
            descriptors,
            points_in_camera,
            grid,
        }
    }

    /// Number of keypoints.
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    /// Keypoints with a 3D point.
    pub fn with_depth(&self) -> usize {
        self.points_in_camera.iter().filter(|p| p.is_some()).count()
    }
}

/// The 3D point of a keypoint: depth at its pixel if the 3×3 neighbourhood is valid and
/// consistent.
fn lift(
    k: &Keypoint,
    depth_m: &DepthImage,
    camera: &PinholeCamera,
    range: &DepthRange,
) -> Option<Point3<f32>> {
    let (w, h) = (depth_m.width() as i64, depth_m.height() as i64);
    let (u, v) = (k.x.round() as i64, k.y.round() as i64);
    if u < 1 || v < 1 || u + 1 >= w || v + 1 >= h {
        return None;
    }
    let d = *depth_m.get(u as u32, v as u32)?;
    if !is_valid_depth(d) || d < range.min_depth_m || d > range.max_depth_m {
        return None;
    }
    let (mut lo, mut hi) = (d, d);
    for dy in -1..=1 {
        for dx in -1..=1 {
            let n = *depth_m.get((u + dx) as u32, (v + dy) as u32)?;
            if !is_valid_depth(n) {
                return None;
            }
            lo = lo.min(n);
            hi = hi.max(n);
        }
    }
    if hi - lo > range.max_spread_ratio * d {
        return None;
    }
    let p = camera.back_project(
        &nalgebra::Point2::new(f64::from(k.x), f64::from(k.y)),
        f64::from(d),
    );
    Some(Point3::new(p.x as f32, p.y as f32, p.z as f32))
}

/// Keypoint indices bucketed on a regular grid of the full-resolution image.
#[derive(Debug, Clone, Default)]
pub struct FeatureGrid {
    cell_px: f32,
    cols: usize,
    rows: usize,
    /// CSR: `starts[c]..starts[c + 1]` indexes `items` for cell `c`.
    starts: Vec<u32>,
    items: Vec<u32>,
}

impl FeatureGrid {
    /// Cell size, pixels.
    const CELL_PX: f32 = 16.0;

    /// A grid over `width × height` holding `keypoints`.
    pub fn new(keypoints: &[Keypoint], width: usize, height: usize) -> Self {
        let cell_px = Self::CELL_PX;
        let cols = ((width as f32 / cell_px).ceil() as usize).max(1);
        let rows = ((height as f32 / cell_px).ceil() as usize).max(1);
        let cell_of = |k: &Keypoint| {
            let cx = ((k.x.max(0.0) / cell_px) as usize).min(cols - 1);
            let cy = ((k.y.max(0.0) / cell_px) as usize).min(rows - 1);
            cy * cols + cx
        };
        let mut counts = vec![0u32; cols * rows + 1];
        for k in keypoints {
            counts[cell_of(k) + 1] += 1;
        }
        for c in 1..counts.len() {
            counts[c] += counts[c - 1];
        }
        let starts = counts.clone();
        let mut fill = counts;
        let mut items = vec![0u32; keypoints.len()];
        for (i, k) in keypoints.iter().enumerate() {
            let c = cell_of(k);
            items[fill[c] as usize] = i as u32;
            fill[c] += 1;
        }
        Self {
            cell_px,
            cols,
            rows,
            starts,
            items,
        }
    }

    /// Calls `f` with every keypoint index within the square of half side `radius_px` about
    /// `(x, y)` (a superset of the disc; callers check distance if they need to).
    pub fn for_each_near(&self, x: f32, y: f32, radius_px: f32, mut f: impl FnMut(usize)) {
        if self.items.is_empty() || !(x.is_finite() && y.is_finite()) {
            return;
        }
        let c = self.cell_px;
        let lo_x = ((x - radius_px) / c).floor().max(0.0) as usize;
        let lo_y = ((y - radius_px) / c).floor().max(0.0) as usize;
        let hi_x = (((x + radius_px) / c).floor().max(0.0) as usize).min(self.cols - 1);
        let hi_y = (((y + radius_px) / c).floor().max(0.0) as usize).min(self.rows - 1);
        if lo_x > hi_x || lo_y > hi_y {
            return;
        }
        for cy in lo_y..=hi_y {
            for cx in lo_x..=hi_x {
                let cell = cy * self.cols + cx;
                let (s, e) = (self.starts[cell] as usize, self.starts[cell + 1] as usize);
                for &i in &self.items[s..e] {
                    f(i as usize);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {

    /// A camera yawing at 1 rad/s with a 30 ms readout: the middle row is read at the frame
    /// time and does not move; the top row was read 15 ms early, so a pixel on the optical
    /// axis's column moves by fx·tan(−0.015) exactly (a rotation about y keeps x/z = tan θ).
    #[test]
    fn rolling_shutter_moves_rows_by_the_rotation_during_readout() {
        let camera = PinholeCamera::new(500.0, 500.0, 320.0, 240.0, 640, 480).unwrap();
        let shutter = RollingShutter {
            readout_s: 0.03,
            angular_velocity_rad_s: nalgebra::Vector3::new(0.0, 1.0, 0.0),
        };
        let (u, v) = shutter.to_frame_time(&camera, 100.0, 240.0);
        assert!(
            (u - 100.0).abs() < 1e-4 && (v - 240.0).abs() < 1e-4,
            "{u} {v}"
        );
        let (u, _) = shutter.to_frame_time(&camera, 320.0, 0.0);
        let expected = 320.0 + 500.0 * (-0.015f64).tan();
        assert!((f64::from(u) - expected).abs() < 1e-3, "{u} vs {expected}");
        let still = RollingShutter {
            angular_velocity_rad_s: nalgebra::Vector3::zeros(),
            ..shutter
        };
        assert_eq!(still.to_frame_time(&camera, 17.0, 3.0), (17.0, 3.0));
    }

    use super::*;

    /// A deterministic textured test image: smoothed random blocks.
    fn texture(width: usize, height: usize, seed: u64) -> GreyImage {
        let mut rng = Rng::new(seed);
        let block = 6;
        let bw = width / block + 2;
        let bh = height / block + 2;
        let values: Vec<u8> = (0..bw * bh)
            .map(|_| (rng.uniform() * 255.0) as u8)
            .collect();
        let data = (0..width * height)
            .map(|i| values[(i / width / block) * bw + (i % width) / block])
            .collect();
        GreyImage {
            width,
            height,
            data,
        }
    }

    /// A single bright square on black: FAST fires at its four corners (within the 2 px a
    /// segment test localises a right-angle corner to) and nowhere else.
    #[test]
    fn fast_finds_the_corners_of_a_square() {
        let (w, h) = (80, 80);
        let mut data = vec![10u8; w * h];
        for y in 30..50 {
            for x in 30..50 {
                data[y * w + x] = 200;
            }
        }
        let img = GreyImage {
            width: w,
            height: h,
            data,
        };
        let mut orb = OrbExtractor::new(OrbConfig {
            levels: 1,
            features: 50,
            ..OrbConfig::default()
        });
        let corners = orb.detect_level(&img, 50);
        assert_eq!(corners.len(), 4, "{corners:?}");
        for &(x, y, _) in &corners {
            let near = |a: usize, b: usize| a.abs_diff(b) <= 2;
            assert!(
                (near(x, 30) || near(x, 49)) && (near(y, 30) || near(y, 49)),
                "{x},{y}"
            );
        }
    }

    /// The sliding-minimum score equals the direct max-over-arcs of min-over-arc.
    #[test]
    fn arc_score_matches_brute_force() {
        let mut rng = Rng::new(17);
        for _ in 0..2000 {
            let r: [i16; 16] = std::array::from_fn(|_| (rng.below(511) as i16) - 255);
            let direct = (0..16)
                .map(|s| (0..9).map(|q| r[(s + q) % 16]).min().unwrap())
                .max()
                .unwrap();
            assert_eq!(arc9_max_min(&r), direct);
        }
    }

    /// The arc test agrees with a direct count of the longest circular run.
    #[test]
    fn arc9_matches_brute_force() {
        for mask in 0u32..(1 << 16) {
            let mut longest = 0;
            for start in 0..16 {
                let mut run = 0;
                while run < 16 && mask & (1 << ((start + run) % 16)) != 0 {
                    run += 1;
                }
                longest = longest.max(run);
            }
            assert_eq!(has_arc9(mask), longest >= 9, "{mask:016b}");
        }
    }

    /// On a rich texture the extractor returns close to the requested count, spread over the
    /// image (every quarter holds at least a tenth), deterministically.
    #[test]
    fn count_and_spread() {
        let img = texture(640, 480, 3);
        let mut orb = OrbExtractor::default();
        let (kps, descs) = orb.extract(&img);
        assert_eq!(kps.len(), descs.len());
        assert!(kps.len() >= 900 && kps.len() <= 1000, "{}", kps.len());
        for (qx, qy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            let n = kps
                .iter()
                .filter(|k| (k.x >= 320.0) as i32 == qx && (k.y >= 240.0) as i32 == qy)
                .count();
            assert!(n >= kps.len() / 10, "quarter {qx},{qy}: {n}");
        }
        assert!(kps.iter().any(|k| k.octave >= 4));
        let (again, _) = orb.extract(&img);
        assert_eq!(again, kps);
    }

    /// Descriptors survive a 90° rotation of the image: most keypoints of the rotated image
    /// match the keypoint at the rotated position with a small Hamming distance.
    #[test]
    fn descriptors_are_rotation_invariant() {
        let img = texture(320, 320, 9);
        let n = img.width;
        // Rotate 90° clockwise: (x, y) → (n − 1 − y, x).
        let mut rot = vec![0u8; n * n];
        for y in 0..n {
            for x in 0..n {
                rot[x * n + (n - 1 - y)] = img.data[y * n + x];
            }
        }
        let rotated = GreyImage {
            width: n,
            height: n,
            data: rot,
        };
        let mut orb = OrbExtractor::new(OrbConfig {
            levels: 1,
            features: 3000,
            ..OrbConfig::default()
        });
        let (ka, da) = orb.extract(&img);
        let (kb, db) = orb.extract(&rotated);
        let mut checked = 0;
        let mut good = 0;
        for (k, d) in ka.iter().zip(&da) {
            let (tx, ty) = (n as f32 - 1.0 - k.y, k.x);
            if let Some(j) = kb
                .iter()
                .position(|q| (q.x - tx).abs() < 0.5 && (q.y - ty).abs() < 0.5)
            {
                checked += 1;
                if hamming(d, &db[j]) <= 40 {
                    good += 1;
                }
            }
        }
        assert!(checked >= 100, "{checked}");
        assert!(good * 10 >= checked * 8, "{good} of {checked}");
    }

    /// The grid returns exactly the keypoints a linear scan finds in the square.
    #[test]
    fn grid_matches_linear_scan() {
        let mut rng = Rng::new(5);
        let kps: Vec<Keypoint> = (0..500)
            .map(|_| Keypoint {
                x: rng.range(0.0, 640.0) as f32,
                y: rng.range(0.0, 480.0) as f32,
                octave: 0,
                angle_rad: 0.0,
                response: 1.0,
            })
            .collect();
        let grid = FeatureGrid::new(&kps, 640, 480);
        for _ in 0..50 {
            let (x, y, r) = (
                rng.range(-20.0, 660.0) as f32,
                rng.range(-20.0, 500.0) as f32,
                rng.range(1.0, 60.0) as f32,
            );
            let mut got = Vec::new();
            grid.for_each_near(x, y, r, |i| {
                if (kps[i].x - x).abs() <= r && (kps[i].y - y).abs() <= r {
                    got.push(i)
                }
            });
            got.sort_unstable();
            let want: Vec<usize> = (0..kps.len())
                .filter(|&i| (kps[i].x - x).abs() <= r && (kps[i].y - y).abs() <= r)
                .collect();
            assert_eq!(got, want);
        }
    }
}
