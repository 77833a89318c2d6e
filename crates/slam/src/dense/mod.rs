//! Dense refinement of a relative pose: point-to-plane ICP with projective association.
//!
//! The feature front end registers frames from a few hundred keypoints; the depth images hold
//! tens of thousands of points more. [`align_point_to_plane`] takes points sampled from frame A
//! (a keyframe's [`DenseCloud`]), moves them into frame B with the current estimate of
//! `b_from_a`, projects each into B's depth image, and pairs it with the point and normal
//! found there ([`DepthGrid`]): no search structure, one projection per point, as KinectFusion
//! and Open3D's RGB-D odometry associate. The residual `nᵀ(q − t)` (q the moved point, t and n
//! the target point and normal) is whitened by the Kinect-class axial noise at t's depth and
//! Huber-weighted; pairs farther apart than a gate that shrinks over the iterations are
//! dropped.
//!
//! Convention (this module only, as in [`crate::refine`]): the update is on the left,
//! `T ← Exp(δ) · T`, `δ = [ρ; ω]`, so `∂(nᵀ T p)/∂δ = [nᵀ, (Tp × n)ᵀ]`.
//!
//! A planar scene leaves the alignment free to slide along the plane; [`DenseAlignment`]
//! therefore reports the conditioning of the normal equations, and the tracker keeps the
//! feature estimate when the dense one is ill-conditioned or moves too far from it.

use nalgebra::{Matrix6, Point3, SymmetricEigen, Vector3, Vector6};
use pvmap_core::{is_valid_depth, DepthImage, PinholeCamera, RgbImage};

use crate::lie::{self, Se3};
use crate::refine::depth_sigma_m;

/// When dense refinement runs in the tracker.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DenseMode {
    /// Never: poses come from features alone.
    Off,
    /// On the edges of the pose graph: each new keyframe against its reference, the
    /// covisibility and loop-closure edges.
    Keyframes,
    /// On every tracked frame too (the most accurate; about 2–4 ms a frame more).
    EveryFrame,
}

/// Dense refinement settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DenseConfig {
    /// When it runs (default [`DenseMode::EveryFrame`]).
    pub mode: DenseMode,
    /// Pixel stride of the target grid built from each frame's depth (default 2).
    pub target_stride: u32,
    /// Pixel stride of the points a keyframe keeps as ICP sources (default 6).
    pub source_stride: u32,
    /// Points deeper than this are not used, metres (default 4).
    pub max_depth_m: f32,
    /// Gauss–Newton iterations at most (default 8).
    pub max_iterations: usize,
    /// The association gate at the first iteration, metres (default 0.04); it shrinks to a
    /// quarter of this by the last.
    pub max_pair_distance_m: f64,
    /// The dense pose is kept only if it moved this little from the feature pose, metres
    /// (default 0.03) ...
    pub max_correction_m: f64,
    /// ... and degrees (default 1.5).
    pub max_correction_deg: f64,
    /// ... and at least this fraction of the source points paired (default 0.3) ...
    pub min_inlier_fraction: f64,
    /// ... and the smallest eigenvalue of its normal equations is at least this fraction of
    /// the largest, after scaling rotation by 1 m (default 1e-3).
    pub min_conditioning: f64,
    /// The photometric term: the noise of a colour frame's intensity (0–1), which weighs the
    /// intensity residual against the point-to-plane one (default 0.1; `None`: geometry
    /// only). It needs registered colour, which pvmap's readers provide. On the synthetic rooms
    /// 0.04 halves the drift, but real Kinect colour (rolling shutter, auto-exposure, a
    /// calibration that is only the sensor model's) is less consistent: 0.1 lowers the drift
    /// on 7-Scenes by a fifth where 0.04 raises it (BENCHMARKS.md, issue #17).
    #[serde(with = "pvmap_core::config::off")]
    pub photometric_sigma: Option<f64>,
    /// Frame-to-model tracking: the keyframes before the reference whose points join its own
    /// (moved into the reference's frame at the graph's poses, [`DenseCloud::merged`]) as the
    /// source each frame is aligned to (default 0: the reference's points alone). One more
    /// view lowers the drift on 7-Scenes, TUM fr1/rpy and the synthetic loops but raises it on
    /// two of the three synthetic fast-rotation rooms (BENCHMARKS.md, issue #34).
    pub model_keyframes: usize,
}

impl Default for DenseConfig {
    fn default() -> Self {
        Self {
            mode: DenseMode::EveryFrame,
            target_stride: 2,
            source_stride: 6,
            max_depth_m: 4.0,
            max_iterations: 8,
            max_pair_distance_m: 0.04,
            max_correction_m: 0.03,
            max_correction_deg: 1.5,
            min_inlier_fraction: 0.3,
            min_conditioning: 1e-3,
            photometric_sigma: Some(0.1),
            model_keyframes: 0,
        }
    }
}

/// Points and normals sampled from one depth image on a regular pixel grid, in that camera's
/// frame. Cells without depth, at a depth discontinuity or beyond the depth limit hold no
/// point.
#[derive(Debug, Clone, Default)]
pub struct DepthGrid {
    stride: u32,
    width: u32,
    height: u32,
    points: Vec<Option<(Point3<f32>, Vector3<f32>)>>,
    /// Scratch: the points before normals, kept to reuse its allocation.
    raw: Vec<Option<Point3<f32>>>,
    /// Intensity (0–1) of each cell, the mean of its `stride × stride` pixels; empty without
    /// a colour image.
    intensity: Vec<f32>,
}

impl DepthGrid {
    /// Samples `depth_m` every `stride` pixels (at least 1) and estimates each cell's normal
    /// from grid neighbours two cells away, facing the camera.
    pub fn new(
        depth_m: &DepthImage,
        camera: &PinholeCamera,
        stride: u32,
        max_depth_m: f32,
    ) -> Self {
        let mut grid = Self::default();
        grid.rebuild(depth_m, None, camera, stride, max_depth_m);
        grid
    }

    /// [`DepthGrid::new`] that also keeps each cell's intensity from `rgb` (registered to
    /// `depth_m`), for the photometric term.
    pub fn with_color(
        depth_m: &DepthImage,
        rgb: &RgbImage,
        camera: &PinholeCamera,
        stride: u32,
        max_depth_m: f32,
    ) -> Self {
        let mut grid = Self::default();
        grid.rebuild(depth_m, Some(rgb), camera, stride, max_depth_m);
        grid
    }

    /// [`DepthGrid::new`] into this grid's buffers (a tracker calls it every frame; fresh
    /// megabyte buffers cost a page fault per 4 KiB).
    pub fn rebuild(
        &mut self,
        depth_m: &DepthImage,
        rgb: Option<&RgbImage>,
        camera: &PinholeCamera,
        stride: u32,
        max_depth_m: f32,
    ) {
        let stride = stride.max(1);
        // Only pixels both the image and the camera have (they agree in the tracker).
        let (width, height) = (
            depth_m.width().min(camera.width) / stride,
            depth_m.height().min(camera.height) / stride,
        );
        let (ray_x, ray_y) = camera.ray_tables();
        let mut raw = std::mem::take(&mut self.raw);
        raw.clear();
        for gy in 0..height {
            let y = gy * stride;
            let row = depth_m.row(y).unwrap_or(&[]);
            let ry = ray_y[y as usize];
            raw.extend((0..width).map(|gx| {
                let x = (gx * stride) as usize;
                let d = *row.get(x)?;
                (is_valid_depth(d) && d <= max_depth_m)
                    .then(|| Point3::new(ray_x[x] * d, ry * d, d))
            }));
        }
        let at = |gx: u32, gy: u32| raw[(gy * width + gx) as usize];
        let mut points = std::mem::take(&mut self.points);
        points.clear();
        points.resize(raw.len(), None);
        // Normals from neighbours REACH cells away: a longer baseline than adjacent cells
        // averages depth noise out of the normal.
        const REACH: u32 = 2;
        for gy in REACH..height.saturating_sub(REACH) {
            for gx in REACH..width.saturating_sub(REACH) {
                let Some(p) = at(gx, gy) else { continue };
                let (Some(l), Some(r), Some(u), Some(d)) = (
                    at(gx - REACH, gy),
                    at(gx + REACH, gy),
                    at(gx, gy - REACH),
                    at(gx, gy + REACH),
                ) else {
                    continue;
                };
                // A neighbour much nearer or farther than the centre marks a discontinuity.
                let limit = 0.05 * p.z * (stride * REACH) as f32;
                if [l, r, u, d].iter().any(|q| (q.z - p.z).abs() > limit) {
                    continue;
                }
                let n = (r - l).cross(&(d - u));
                let norm = n.norm();
                if !(norm > 0.0 && norm.is_finite()) {
                    continue;
                }
                let mut n = n / norm;
                if n.dot(&p.coords) > 0.0 {
                    n = -n;
                }
                points[(gy * width + gx) as usize] = Some((p, n));
            }
        }
        let mut intensity = std::mem::take(&mut self.intensity);
        intensity.clear();
        if let Some(rgb) = rgb.filter(|c| c.dimensions() == depth_m.dimensions()) {
            let scale = 1.0 / (255.0 * 3.0 * (stride * stride) as f32);
            for gy in 0..height {
                for gx in 0..width {
                    let mut sum = 0u32;
                    for y in gy * stride..(gy + 1) * stride {
                        let row = rgb.row(y).unwrap_or(&[]);
                        for px in row
                            .iter()
                            .skip((gx * stride) as usize)
                            .take(stride as usize)
                        {
                            sum += u32::from(px[0]) + u32::from(px[1]) + u32::from(px[2]);
                        }
                    }
                    intensity.push(sum as f32 * scale);
                }
            }
        }
        *self = Self {
            stride,
            width,
            height,
            points,
            raw,
            intensity,
        };
    }

    /// Bilinear intensity and its gradient (per pixel, not per cell) at pixel `(u, v)`, if a
    /// colour image was given and the 2×2 cells around it are inside.
    fn intensity_at(&self, u: f32, v: f32) -> Option<(f32, f32, f32)> {
        if self.intensity.is_empty() {
            return None;
        }
        let s = 1.0 / self.stride as f32;
        // Cell g's mean is the intensity of the point sampled at pixel g·stride (its source
        // intensity, see `sample`): the same operator on both sides, so no offset.
        let (x, y) = (u * s, v * s);
        let (w, h) = (self.width as f32, self.height as f32);
        if !(x >= 1.0 && y >= 1.0 && x < w - 2.0 && y < h - 2.0) {
            return None;
        }
        let (x0, y0) = (x as usize, y as usize);
        let (ax, ay) = (x - x0 as f32, y - y0 as f32);
        let stride = self.width as usize;
        let at = |xx: usize, yy: usize| self.intensity[yy * stride + xx];
        let sample = |xx: usize, yy: usize, ax: f32, ay: f32| {
            let top = at(xx, yy) * (1.0 - ax) + at(xx + 1, yy) * ax;
            let bottom = at(xx, yy + 1) * (1.0 - ax) + at(xx + 1, yy + 1) * ax;
            top * (1.0 - ay) + bottom * ay
        };
        let value = sample(x0, y0, ax, ay);
        // Central differences of the bilinear surface, one cell either side.
        let gx = (sample(x0 + 1, y0, ax, ay) - sample(x0 - 1, y0, ax, ay)) * 0.5 * s;
        let gy = (sample(x0, y0 + 1, ax, ay) - sample(x0, y0 - 1, ax, ay)) * 0.5 * s;
        Some((value, gx, gy))
    }

    /// The point and normal nearest to pixel `(u, v)`, if that cell has one.
    fn lookup(&self, u: f32, v: f32) -> Option<(Point3<f32>, Vector3<f32>)> {
        let s = 1.0 / self.stride as f32;
        let (x, y) = (u * s + 0.5, v * s + 0.5);
        // Truncation is flooring for the non-negative values that pass.
        if !(x >= 0.0 && y >= 0.0 && x < self.width as f32 && y < self.height as f32) {
            return None;
        }
        self.points[y as usize * self.width as usize + x as usize]
    }

    /// Cells that hold a point.
    pub fn valid(&self) -> usize {
        self.points.iter().filter(|p| p.is_some()).count()
    }

    /// The points (without normals) of every `step`-th cell in each direction: a keyframe's
    /// ICP sources.
    pub fn sample(&self, step: u32) -> DenseCloud {
        let step = step.max(1);
        let cells: Vec<usize> = (0..self.height)
            .step_by(step as usize)
            .flat_map(|gy| {
                (0..self.width)
                    .step_by(step as usize)
                    .map(move |gx| (gx, gy))
            })
            .map(|(gx, gy)| (gy * self.width + gx) as usize)
            .filter(|&i| self.points[i].is_some())
            .collect();
        let points = cells
            .iter()
            .filter_map(|&i| self.points[i].map(|(p, _)| p))
            .collect();
        let intensities = if self.intensity.is_empty() {
            Vec::new()
        } else {
            cells.iter().map(|&i| self.intensity[i]).collect()
        };
        DenseCloud {
            points,
            intensities,
        }
    }
}

/// The points a keyframe keeps for dense registration, in its camera frame.
#[derive(Debug, Clone, Default)]
pub struct DenseCloud {
    /// Points, metres.
    pub points: Vec<Point3<f32>>,
    /// Each point's intensity (0–1), or empty where the keyframe had no colour.
    pub intensities: Vec<f32>,
}

impl DenseCloud {
    /// A model of several views in this cloud's frame: its own points, then each other's moved
    /// by its `this_from_other` (frame-to-model tracking, [`DenseConfig::model_keyframes`]).
    /// Intensities are kept only if every cloud has them (a brightness offset is estimated
    /// for the whole model, not per view).
    pub fn merged(&self, others: &[(&DenseCloud, Se3)]) -> DenseCloud {
        let total = self.points.len() + others.iter().map(|(c, _)| c.points.len()).sum::<usize>();
        let mut points = Vec::with_capacity(total);
        points.extend_from_slice(&self.points);
        for (other, this_from_other) in others {
            let moved = this_from_other.cast::<f32>();
            points.extend(other.points.iter().map(|p| moved * p));
        }
        let coloured =
            !self.intensities.is_empty() && others.iter().all(|(c, _)| !c.intensities.is_empty());
        let intensities = if coloured {
            let mut all = self.intensities.clone();
            for (other, _) in others {
                all.extend_from_slice(&other.intensities);
            }
            all
        } else {
            Vec::new()
        };
        DenseCloud {
            points,
            intensities,
        }
    }
}

/// The result of [`align_point_to_plane`].
#[derive(Debug, Clone, PartialEq)]
pub struct DenseAlignment {
    /// The refined `b_from_a`.
    pub b_from_a: Se3,
    /// Source points paired at the last iteration.
    pub inliers: usize,
    /// `inliers` over the source points.
    pub inlier_fraction: f64,
    /// Root mean square of the point-to-plane distances of the inliers, metres.
    pub rms_m: f64,
    /// Smallest over largest eigenvalue of the normal equations (rotation scaled by 1 m).
    pub conditioning: f64,
    /// Iterations run.
    pub iterations: usize,
    /// The normal equations' matrix `JᵀWJ` at the last iteration (residuals whitened by the
    /// depth noise), in the update's tangent `[ρ; ω]`.
    pub hessian: Matrix6<f64>,
}

/// Refines `b_from_a` so that `source` (points in A) lies on the surfaces of `target` (B's
/// depth grid), starting from `initial_b_from_a`. `None` when fewer than 6 points pair.
pub fn align_point_to_plane(
    source: &DenseCloud,
    target: &DepthGrid,
    camera: &PinholeCamera,
    initial_b_from_a: &Se3,
    config: &DenseConfig,
) -> Option<DenseAlignment> {
    let mut b_from_a = *initial_b_from_a;
    let iterations = config.max_iterations.max(1);
    // Coarse iterations on every 4th point while the pose still moves, then three on all.
    let fine = 3.min(iterations);
    let mut coarse_left = iterations - fine;
    let mut last = None;
    let mut it = 0;
    // The brightness offset between the frames (auto-exposure), re-estimated every iteration
    // as the mean intensity residual of the last.
    let mut brightness_offset = 0.0f64;
    while it < iterations {
        let (mut offset_sum, mut offset_count) = (0.0f64, 0usize);
        let coarse = coarse_left > 0;
        let point_step = if coarse { 4 } else { 1 };
        let shrink = if coarse {
            1.0 - 0.5 * it as f64 / (iterations - fine).max(1) as f64
        } else {
            0.4
        };
        let gate = config.max_pair_distance_m * shrink;
        let gate2 = (gate * gate) as f32;
        // Upper triangle of H (21, row-major) and the gradient (6), accumulated per point.
        let mut upper = [0.0f64; 21];
        let mut g = [0.0f64; 6];
        let (mut inliers, mut sum_r2) = (0usize, 0.0f64);
        let rotation = b_from_a
            .rotation
            .to_rotation_matrix()
            .matrix()
            .cast::<f32>();
        let translation = b_from_a.translation.vector.cast::<f32>();
        let (fx, fy, cx, cy) = (
            camera.fx as f32,
            camera.fy as f32,
            camera.cx as f32,
            camera.cy as f32,
        );
        let photometric = config
            .photometric_sigma
            .filter(|_| source.intensities.len() == source.points.len())
            .filter(|_| !target.intensity.is_empty());
        let mut visited = 0usize;
        for (index, p) in source.points.iter().enumerate().step_by(point_step) {
            visited += 1;
            let q = rotation * p.coords + translation;
            if q.z <= 0.0 {
                continue;
            }
            let u = fx * q.x / q.z + cx;
            let v = fy * q.y / q.z + cy;
            let Some((t, n)) = target.lookup(u, v) else {
                continue;
            };
            let diff = q - t.coords;
            if diff.norm_squared() > gate2 {
                continue;
            }
            let r = f64::from(n.dot(&diff));
            let sigma = depth_sigma_m(f64::from(t.z));
            let whitened = r / sigma;
            // Huber, δ = 2σ.
            let w = if whitened.abs() <= 2.0 {
                1.0
            } else {
                2.0 / whitened.abs()
            } / (sigma * sigma);
            let (q, n) = (q.cast::<f64>(), n.cast::<f64>());
            let c = q.cross(&n);
            let j = [n.x, n.y, n.z, c.x, c.y, c.z];
            accumulate(&mut upper, &mut g, &j, w, r);
            inliers += 1;
            sum_r2 += r * r;
            // The intensity the keyframe saw at p, where the moved point lands in B.
            if let (Some(sigma_i), Some((value, gu, gv))) = (photometric, target.intensity_at(u, v))
            {
                let raw = f64::from(value - source.intensities[index]);
                offset_sum += raw;
                offset_count += 1;
                let r_i = raw - brightness_offset;
                let whitened = r_i / sigma_i;
                let w_i = if whitened.abs() <= 2.0 {
                    1.0
                } else {
                    2.0 / whitened.abs()
                } / (sigma_i * sigma_i);
                // ∂I/∂q = ∇I · ∂π/∂q; the update moves q by ρ + ω × q.
                let (iz, (gu, gv)) = (1.0 / q.z, (f64::from(gu), f64::from(gv)));
                let a = nalgebra::Vector3::new(
                    gu * f64::from(fx) * iz,
                    gv * f64::from(fy) * iz,
                    -(gu * f64::from(fx) * q.x + gv * f64::from(fy) * q.y) * iz * iz,
                );
                let c = q.cross(&a);
                accumulate(
                    &mut upper,
                    &mut g,
                    &[a.x, a.y, a.z, c.x, c.y, c.z],
                    w_i,
                    r_i,
                );
            }
        }
        if inliers < 6 {
            return last;
        }
        if offset_count > 0 {
            brightness_offset = offset_sum / offset_count as f64;
        }
        let mut h = Matrix6::<f64>::zeros();
        let mut k = 0;
        for a in 0..6 {
            for b in a..6 {
                h[(a, b)] = upper[k];
                h[(b, a)] = upper[k];
                k += 1;
            }
        }
        let g = Vector6::from_column_slice(&g);
        // A whisker of damping keeps degenerate (planar) problems solvable; their
        // conditioning below says they are not to be trusted.
        let damping = 1e-9 * h.trace().max(1e-30);
        let delta = (h + Matrix6::identity() * damping)
            .cholesky()
            .map(|c| -c.solve(&g))?;
        b_from_a = lie::exp(&delta) * b_from_a;
        let conditioning = {
            // Scale rotation columns by 1 m: units of both blocks become metres.
            let eig = SymmetricEigen::new(h).eigenvalues;
            let (lo, hi) = eig.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), &e| {
                (lo.min(e), hi.max(e))
            });
            if hi > 0.0 {
                lo / hi
            } else {
                0.0
            }
        };
        last = Some(DenseAlignment {
            b_from_a,
            inliers,
            inlier_fraction: inliers as f64 / visited.max(1) as f64,
            rms_m: (sum_r2 / inliers as f64).sqrt(),
            conditioning,
            iterations: it + 1,
            hessian: h,
        });
        let converged = delta.norm() < 1e-5;
        if coarse {
            coarse_left = if converged { 0 } else { coarse_left - 1 };
        } else if converged {
            break;
        }
        it += 1;
    }
    last
}

/// Adds one weighted residual `r` with Jacobian row `j` to the upper triangle of `JᵀWJ`
/// (21 entries, row-major) and to `JᵀWr`.
fn accumulate(upper: &mut [f64; 21], g: &mut [f64; 6], j: &[f64; 6], w: f64, r: f64) {
    let mut k = 0;
    for a in 0..6 {
        let wa = w * j[a];
        g[a] += wa * r;
        for &jb in &j[a..] {
            upper[k] += wa * jb;
            k += 1;
        }
    }
}

/// Whether a dense result may replace the feature estimate `feature_b_from_a` (see the
/// acceptance fields of [`DenseConfig`]).
pub fn acceptable(
    alignment: &DenseAlignment,
    feature_b_from_a: &Se3,
    config: &DenseConfig,
) -> bool {
    let change = feature_b_from_a.inverse() * alignment.b_from_a;
    alignment.inlier_fraction >= config.min_inlier_fraction
        && alignment.conditioning >= config.min_conditioning
        && change.translation.vector.norm() <= config.max_correction_m
        && change.rotation.angle().to_degrees() <= config.max_correction_deg
}

#[cfg(test)]
mod tests;
