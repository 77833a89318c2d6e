//! The pure-Rust ORB extractor: pyramid, FAST-9 spread by a grid, intensity-centroid angle,
//! steered 256-bit descriptors.

use pvmap_core::rng::Rng;

use super::fast::fast_region;
use super::{blurred_into, resized, Descriptor, FeatureExtractor, GreyImage, Keypoint};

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
    pub(super) fn detect_level(
        &mut self,
        image: &GreyImage,
        target: usize,
    ) -> Vec<(usize, usize, u8)> {
        let (w, h) = (image.width() as usize, image.height() as usize);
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
            image.as_slice(),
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
                        image.as_slice(),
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
            let start = yy * image.width() as usize + x - half as usize;
            let span = &image.as_slice()[start..start + 2 * half as usize + 1];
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
                let w = (image.width() as f32 / scale).round() as usize;
                let h = (image.height() as f32 / scale).round() as usize;
                std::borrow::Cow::Owned(resized(image, w, h))
            };
            let corners = self.detect_level(&level_image, target);
            if corners.is_empty() {
                continue;
            }
            blurred_into(&level_image, &mut self.blur_tmp, &mut self.blurred);
            for (x, y, score) in corners {
                let angle_rad = self.orientation(&level_image, x, y);
                descriptors.push(self.describe(level_image.width() as usize, x, y, angle_rad));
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
