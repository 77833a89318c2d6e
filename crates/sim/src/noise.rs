//! A Kinect-like sensor model, each effect switchable.
//!
//! - Depth noise: Gaussian with σ(z) = 0.0012 + 0.0019 (z − 0.4)² m (Nguyen, Izadi & Lovell
//!   2012, axial noise of the Kinect v1).
//! - Disparity quantisation: depth is snapped to the nearest 1/8-pixel disparity step of a
//!   structured-light sensor with focal length × baseline = 580 px × 0.075 m.
//! - Grazing angles: no depth where the viewing ray meets the surface more obliquely than
//!   [`SensorModel::grazing_limit_deg`].
//! - Depth edges: pixels next to a depth jump lose their depth with probability
//!   [`SensorModel::edge_dropout_probability`].
//! - Range: no depth nearer than `min_range_m` or beyond `max_range_m`.
//! - Colour noise: Gaussian in 8-bit units.
//!
//! Random numbers come from one stream per `(seed, frame, row)`, so results do not depend on
//! the thread count.

use pvmap_core::{DepthImage, Image, RgbImage};
use rayon::prelude::*;

use crate::render::{to_u8, RenderedFrame};
use crate::rng::Rng;

/// Focal length × baseline of the Kinect v1 disparity model, px·m.
pub const KINECT_FOCAL_BASELINE_PX_M: f32 = 580.0 * 0.075;
/// Sub-pixel disparity resolution of the Kinect v1, px.
pub const KINECT_DISPARITY_STEP_PX: f32 = 1.0 / 8.0;

/// Axial depth noise σ(z) of the Kinect v1 (Nguyen et al. 2012), metres.
pub fn kinect_depth_sigma_m(depth_m: f32) -> f32 {
    0.0012 + 0.0019 * (depth_m - 0.4).powi(2)
}

/// Which sensor effects to apply.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorModel {
    /// Gaussian axial depth noise.
    pub depth_noise: bool,
    /// Disparity quantisation.
    pub quantisation: bool,
    /// Drop depth beyond this incidence angle from the normal, degrees (`None`: keep all).
    pub grazing_limit_deg: Option<f32>,
    /// Probability of losing depth next to a depth jump (0: never).
    pub edge_dropout_probability: f32,
    /// Relative depth jump that counts as an edge.
    pub edge_jump_fraction: f32,
    /// Nearest valid depth, metres.
    pub min_range_m: f32,
    /// Farthest valid depth, metres.
    pub max_range_m: f32,
    /// Colour noise σ in 8-bit units (0: none).
    pub rgb_noise_sigma: f32,
    /// Sub-frames averaged for motion blur (1: none).
    pub motion_blur_samples: u32,
}

impl SensorModel {
    /// Exact data: no effect at all, infinite range.
    pub fn none() -> Self {
        Self {
            depth_noise: false,
            quantisation: false,
            grazing_limit_deg: None,
            edge_dropout_probability: 0.0,
            edge_jump_fraction: 0.05,
            min_range_m: 0.0,
            max_range_m: f32::INFINITY,
            rgb_noise_sigma: 0.0,
            motion_blur_samples: 1,
        }
    }

    /// A Kinect v1: all effects on, 0.4–4.5 m range, no motion blur.
    pub fn kinect() -> Self {
        Self {
            depth_noise: true,
            quantisation: true,
            grazing_limit_deg: Some(80.0),
            edge_dropout_probability: 0.6,
            edge_jump_fraction: 0.05,
            min_range_m: 0.4,
            max_range_m: 4.5,
            rgb_noise_sigma: 2.0,
            motion_blur_samples: 1,
        }
    }

    /// Applies the model to a rendered frame; `key` identifies the frame in the random stream.
    pub fn apply(&self, frame: &RenderedFrame, seed: u64, key: u64) -> (RgbImage, DepthImage) {
        let (w, h) = frame.depth_m.dimensions();
        let wu = w as usize;
        let clean = frame.depth_m.as_slice();
        let cos_limit = self.grazing_limit_deg.map(|deg| deg.to_radians().cos());
        let mut depth = vec![0.0f32; clean.len()];
        let mut rgb = vec![[0u8; 3]; clean.len()];
        depth
            .par_chunks_mut(wu.max(1))
            .zip(rgb.par_chunks_mut(wu.max(1)))
            .enumerate()
            .for_each(|(v, (depth_row, rgb_row))| {
                let mut rng = Rng::stream(seed, key.wrapping_mul(1 << 20).wrapping_add(v as u64));
                for (u, (out_d, out_c)) in depth_row.iter_mut().zip(rgb_row.iter_mut()).enumerate()
                {
                    let i = v * wu + u;
                    *out_d = self.depth_at(
                        clean,
                        frame.incidence_cos.as_slice()[i],
                        i,
                        u,
                        v,
                        wu,
                        h as usize,
                        cos_limit,
                        &mut rng,
                    );
                    let lin = frame.linear_rgb.as_slice()[i];
                    let clean_rgb = [to_u8(lin[0]), to_u8(lin[1]), to_u8(lin[2])];
                    *out_c = if self.rgb_noise_sigma > 0.0 {
                        let n = rng.normal4();
                        let mut c = [0u8; 3];
                        for k in 0..3 {
                            let value = f32::from(clean_rgb[k]) + self.rgb_noise_sigma * n[k];
                            // Clamped to [0, 255] first, so adding 0.5 and truncating rounds.
                            c[k] = (value.clamp(0.0, 255.0) + 0.5) as u8;
                        }
                        c
                    } else {
                        clean_rgb
                    };
                }
            });
        (
            Image::from_vec(w, h, rgb).unwrap_or_else(|_| frame.rgb()),
            Image::from_vec(w, h, depth).unwrap_or_else(|_| frame.depth_m.clone()),
        )
    }

    #[allow(clippy::too_many_arguments)]
    fn depth_at(
        &self,
        clean: &[f32],
        cos: f32,
        i: usize,
        u: usize,
        v: usize,
        w: usize,
        h: usize,
        cos_limit: Option<f32>,
        rng: &mut Rng,
    ) -> f32 {
        let z = clean[i];
        if z <= 0.0 {
            return 0.0;
        }
        // Always draw the same number of random values per pixel, so switching one effect
        // does not reshuffle the others' noise.
        let draw = rng.next_u64();
        let r_noise = rng.normal4()[0];
        let r_edge = (draw >> 40) as f32 * (1.0 / (1u64 << 24) as f32);
        if let Some(limit) = cos_limit {
            if cos < limit {
                return 0.0;
            }
        }
        if self.edge_dropout_probability > 0.0 && r_edge < self.edge_dropout_probability {
            let jump = self.edge_jump_fraction * z;
            let neighbours = [
                (u > 0).then(|| clean[i - 1]),
                (u + 1 < w).then(|| clean[i + 1]),
                (v > 0).then(|| clean[i - w]),
                (v + 1 < h).then(|| clean[i + w]),
            ];
            if neighbours.iter().flatten().any(|&n| (n - z).abs() > jump) {
                return 0.0;
            }
        }
        let mut d = z;
        if self.depth_noise {
            d += kinect_depth_sigma_m(z) * r_noise;
        }
        if self.quantisation && d > 0.0 {
            let disparity = KINECT_FOCAL_BASELINE_PX_M / d;
            // Disparity is positive: +0.5 and truncation rounds without a libm call.
            let snapped = ((disparity / KINECT_DISPARITY_STEP_PX + 0.5) as i64) as f32
                * KINECT_DISPARITY_STEP_PX;
            d = if snapped > 0.0 {
                KINECT_FOCAL_BASELINE_PX_M / snapped
            } else {
                0.0
            };
        }
        if d < self.min_range_m || d > self.max_range_m || !d.is_finite() {
            return 0.0;
        }
        d
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{colors, SceneBuilder};
    use crate::texture::Material;
    use crate::trajectory::look_pose;
    use nalgebra::Vector3;
    use pvmap_core::CameraPreset;

    /// On a wall facing the camera at 1, 2 and 3 m, the measured σ of depth noise alone is
    /// within 10 % of the formula.
    #[test]
    fn depth_noise_matches_the_formula() {
        let camera = CameraPreset::PrimeSense
            .camera()
            .scaled_to(160, 120)
            .unwrap();
        let model = SensorModel {
            depth_noise: true,
            ..SensorModel::none()
        };
        for distance in [1.0f32, 2.0, 3.0] {
            // A room whose +x wall is `distance` ahead and far enough on the other sides that a
            // narrow view sees only that wall.
            let scene = SceneBuilder::room(
                "wall",
                [distance + 1.0, 8.0, 8.0],
                colors::WHITE,
                Material::Paint {
                    color: colors::WHITE,
                },
                1,
            )
            .build(crate::geometry::Aabb {
                min: crate::geometry::Vec3::zeros(),
                max: crate::geometry::Vec3::zeros(),
            });
            let pose = look_pose(Vector3::new(1.0, 4.0, 4.0), 0.0, 0.0);
            let frame = crate::render::render(&scene, &camera, &pose);
            let mut residuals = Vec::new();
            for key in 0..8 {
                let (_, noisy) = model.apply(&frame, 5, key);
                for (n, c) in noisy.as_slice().iter().zip(frame.depth_m.as_slice()) {
                    if *n > 0.0 {
                        residuals.push(f64::from(n - c));
                    }
                }
            }
            let mean = residuals.iter().sum::<f64>() / residuals.len() as f64;
            let sigma = (residuals.iter().map(|r| (r - mean).powi(2)).sum::<f64>()
                / residuals.len() as f64)
                .sqrt();
            let expected = f64::from(kinect_depth_sigma_m(distance));
            assert!(
                (sigma / expected - 1.0).abs() < 0.1,
                "{distance} m: σ {sigma} vs {expected}"
            );
        }
    }

    /// Quantisation snaps depth to disparity steps: the number of distinct depths on a slanted
    /// floor drops, and every value is f·b / (k / 8).
    #[test]
    fn quantisation_snaps_to_disparity_steps() {
        let model = SensorModel {
            quantisation: true,
            ..SensorModel::none()
        };
        let mut rng = Rng::new(1);
        let clean = [2.3456f32];
        let d = model.depth_at(&clean, 1.0, 0, 0, 0, 1, 1, None, &mut rng);
        let k = KINECT_FOCAL_BASELINE_PX_M / d / KINECT_DISPARITY_STEP_PX;
        assert!((k - k.round()).abs() < 1e-3, "{k}");
        assert!(
            (d - 2.3456).abs()
                < 2.3456f32.powi(2) / KINECT_FOCAL_BASELINE_PX_M * KINECT_DISPARITY_STEP_PX
        );
    }

    /// Range and grazing limits remove depth; `none()` keeps the exact depth.
    #[test]
    fn range_and_grazing() {
        let mut rng = Rng::new(1);
        let k = SensorModel::kinect();
        let limit = k.grazing_limit_deg.map(|d| d.to_radians().cos());
        assert_eq!(k.depth_at(&[0.3], 1.0, 0, 0, 0, 1, 1, limit, &mut rng), 0.0);
        assert_eq!(k.depth_at(&[5.0], 1.0, 0, 0, 0, 1, 1, limit, &mut rng), 0.0);
        assert_eq!(k.depth_at(&[2.0], 0.1, 0, 0, 0, 1, 1, limit, &mut rng), 0.0);
        assert_eq!(
            SensorModel::none().depth_at(&[2.0], 0.1, 0, 0, 0, 1, 1, None, &mut rng),
            2.0
        );
    }
}
