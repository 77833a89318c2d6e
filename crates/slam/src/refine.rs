//! Robust nonlinear refinement of a camera pose from 3D points seen in a reference frame and
//! their observations (pixel, and depth where valid) in the current frame.
//!
//! Residuals, whitened: `[(u − û)/σ_px, (v − v̂)/σ_px, (z − ẑ)/σ_z]` with `σ_px` growing with
//! the keypoint's pyramid scale and `σ_z` the Kinect-class axial noise at that depth; the depth
//! row is dropped where the current frame has no depth. Huber weights (δ = √χ²₀.₉₅), Gauss–Newton,
//! and a few rounds that drop observations whose χ² exceeds the 95 % bound, as ORB-SLAM's pose
//! optimisation does.
//!
//! Convention (this module only): the update is on the left, `T ← Exp(δ) · T`, with
//! `δ = [ρ; ω]` (translation first), so `∂(T X)/∂δ = [I | −(T X)^]`.

use nalgebra::{Matrix6, Point3, Vector3, Vector6};
use pvmap_core::PinholeCamera;

use crate::lie::{self, Se3};

/// One observation of a reference point in the current frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// The point in the reference camera, metres.
    pub point_in_reference: Point3<f64>,
    /// Where it was seen, pixels.
    pub pixel: [f64; 2],
    /// Its depth in the current frame, if measured, metres.
    pub depth_m: Option<f64>,
    /// Pixel noise σ, pixels (1 at octave 0, times the octave's scale).
    pub sigma_px: f64,
}

/// Axial depth noise σ of a Kinect-class sensor at `depth_m` (Khoshelham & Elberink),
/// floored at 2 mm.
pub fn depth_sigma_m(depth_m: f64) -> f64 {
    (0.0012 + 0.0019 * (depth_m - 0.4).powi(2)).max(0.002)
}

/// The result of [`refine_pose`].
#[derive(Debug, Clone, PartialEq)]
pub struct Refined {
    /// The refined `current_from_reference`.
    pub current_from_reference: Se3,
    /// Which observations are inliers at the end.
    pub inliers: Vec<bool>,
    /// Final whitened cost over inliers (Σ χ²).
    pub cost: f64,
    /// The Gauss–Newton information of the pose (`JᵀWJ` over inliers), tangent `[ρ; ω]`.
    pub information: Matrix6<f64>,
}

impl Refined {
    /// Number of inliers.
    pub fn inlier_count(&self) -> usize {
        self.inliers.iter().filter(|&&b| b).count()
    }
}

/// χ² bounds at 95 % for 2 and 3 degrees of freedom.
const CHI2_2: f64 = 5.991;
const CHI2_3: f64 = 7.815;

/// Refines `initial` (`current_from_reference`) over `observations`; `None` when fewer than
/// six inliers remain or the normal equations are singular.
pub fn refine_pose(
    observations: &[Observation],
    initial: &Se3,
    camera: &PinholeCamera,
    rounds: usize,
    iterations: usize,
) -> Option<Refined> {
    let mut pose = *initial;
    let mut inliers = vec![true; observations.len()];
    let mut information = Matrix6::zeros();
    let mut cost = 0.0;
    for round in 0..rounds.max(1) {
        for _ in 0..iterations.max(1) {
            let mut h = Matrix6::<f64>::zeros();
            let mut g = Vector6::<f64>::zeros();
            let mut used = 0;
            for (o, &inl) in observations.iter().zip(&inliers) {
                if !inl {
                    continue;
                }
                let Some((e, j, dof)) = whitened(o, &pose, camera) else {
                    continue;
                };
                let chi2 = e.iter().take(dof).map(|v| v * v).sum::<f64>();
                let delta = if dof == 3 { CHI2_3 } else { CHI2_2 }.sqrt();
                let norm = chi2.sqrt();
                let w = if norm <= delta { 1.0 } else { delta / norm };
                for r in 0..dof {
                    let jr = j.row(r).transpose();
                    h += jr * jr.transpose() * w;
                    g += jr * (e[r] * w);
                }
                used += 1;
            }
            if used < 6 {
                return None;
            }
            let step = h.cholesky()?.solve(&(-g));
            pose = lie::exp(&step) * pose;
            information = h;
            if step.norm() < 1e-9 {
                break;
            }
        }
        // Classify with the current pose; the last round keeps its classification.
        cost = 0.0;
        for (o, inl) in observations.iter().zip(inliers.iter_mut()) {
            match whitened(o, &pose, camera) {
                Some((e, _, dof)) => {
                    let chi2 = e.iter().take(dof).map(|v| v * v).sum::<f64>();
                    let bound = if dof == 3 { CHI2_3 } else { CHI2_2 };
                    *inl = chi2 <= bound;
                    if *inl {
                        cost += chi2;
                    }
                }
                None => *inl = false,
            }
        }
        if round + 1 < rounds && inliers.iter().filter(|&&b| b).count() < 6 {
            return None;
        }
    }
    let count = inliers.iter().filter(|&&b| b).count();
    (count >= 6).then_some(Refined {
        current_from_reference: pose,
        inliers,
        cost,
        information,
    })
}

/// Whitened residual (first `dof` rows used), its Jacobian, and `dof` (2 or 3).
#[allow(clippy::type_complexity)]
fn whitened(
    o: &Observation,
    pose: &Se3,
    camera: &PinholeCamera,
) -> Option<(Vector3<f64>, nalgebra::Matrix3x6<f64>, usize)> {
    let p = pose * o.point_in_reference;
    if p.z.is_nan() || p.z <= 1e-6 {
        return None;
    }
    let inv_z = 1.0 / p.z;
    let u = camera.fx * p.x * inv_z + camera.cx;
    let v = camera.fy * p.y * inv_z + camera.cy;
    let s = 1.0 / o.sigma_px;
    // ∂π/∂P, rows u and v.
    let du = Vector3::new(camera.fx * inv_z, 0.0, -camera.fx * p.x * inv_z * inv_z);
    let dv = Vector3::new(0.0, camera.fy * inv_z, -camera.fy * p.y * inv_z * inv_z);
    let dz = Vector3::new(0.0, 0.0, 1.0);
    // ∂P/∂δ = [I | −P^].
    let row = |d: Vector3<f64>| -> nalgebra::RowVector6<f64> {
        let rot = p.coords.cross(&d); // d · (−P^ ω) = (P × d) · ω
        nalgebra::RowVector6::new(d.x, d.y, d.z, rot.x, rot.y, rot.z)
    };
    let mut j = nalgebra::Matrix3x6::zeros();
    j.set_row(0, &(row(du) * s));
    j.set_row(1, &(row(dv) * s));
    let mut e = Vector3::new((u - o.pixel[0]) * s, (v - o.pixel[1]) * s, 0.0);
    let dof = match o.depth_m {
        Some(z) => {
            let sz = 1.0 / depth_sigma_m(z);
            e.z = (p.z - z) * sz;
            j.set_row(2, &(row(dz) * sz));
            3
        }
        None => 2,
    };
    Some((e, j, dof))
}

#[cfg(test)]
mod tests {
    use super::*;
    use pvmap_core::rng::Rng;

    /// From a perturbed start, refinement lands on the true pose (to 2 mm / 0.06°, a few σ of
    /// what 130 noisy points determine) despite
    /// 20 % gross outliers, and flags exactly those outliers.
    #[test]
    fn recovers_pose_and_rejects_outliers() {
        let camera = pvmap_core::CameraPreset::PrimeSense.camera();
        let truth = lie::exp(&Vector6::new(0.04, -0.02, 0.05, 0.01, 0.03, -0.02));
        let mut rng = Rng::new(8);
        let mut obs = Vec::new();
        for k in 0..200 {
            let x = Point3::new(
                rng.range(-1.5, 1.5),
                rng.range(-1.0, 1.0),
                rng.range(1.0, 4.0),
            );
            let p = truth * x;
            let px = camera.project(&p).unwrap();
            let mut pixel = [px.x + rng.normal() * 0.5, px.y + rng.normal() * 0.5];
            let mut depth = p.z + rng.normal() * depth_sigma_m(p.z) * 0.5;
            if k % 5 == 0 {
                pixel[0] += 40.0 + rng.uniform() * 40.0;
                depth += 0.3;
            }
            obs.push(Observation {
                point_in_reference: x,
                pixel,
                depth_m: (k % 3 != 0).then_some(depth),
                sigma_px: 1.0,
            });
        }
        let start = lie::exp(&Vector6::new(0.01, 0.01, -0.01, 0.01, -0.01, 0.005)) * truth;
        let r = refine_pose(&obs, &start, &camera, 4, 10).unwrap();
        let err = lie::log(&(truth.inverse() * r.current_from_reference));
        let (dt, dr) = (err.fixed_rows::<3>(0).norm(), err.fixed_rows::<3>(3).norm());
        assert!(dt < 2e-3 && dr < 1e-3, "{dt} {dr}");
        for (k, &inl) in r.inliers.iter().enumerate() {
            if k % 5 == 0 {
                assert!(!inl, "outlier {k} kept");
            }
        }
        assert!(r.inlier_count() >= 150, "{}", r.inlier_count());
    }

    /// The analytic Jacobian matches central finite differences of the left update.
    #[test]
    fn jacobian_matches_finite_differences() {
        let camera = pvmap_core::CameraPreset::PrimeSense.camera();
        let pose = lie::exp(&Vector6::new(0.1, -0.2, 0.3, 0.2, -0.1, 0.05));
        let o = Observation {
            point_in_reference: Point3::new(0.3, -0.2, 2.0),
            pixel: [300.0, 200.0],
            depth_m: Some(2.1),
            sigma_px: 1.2,
        };
        let (_, j, _) = whitened(&o, &pose, &camera).unwrap();
        let h = 1e-6;
        for c in 0..6 {
            let mut d = Vector6::zeros();
            d[c] = h;
            let (ep, _, _) = whitened(&o, &(lie::exp(&d) * pose), &camera).unwrap();
            let (em, _, _) = whitened(&o, &(lie::exp(&(-d)) * pose), &camera).unwrap();
            let num = (ep - em) / (2.0 * h);
            for r in 0..3 {
                assert!(
                    (num[r] - j[(r, c)]).abs() < 1e-4 * (1.0 + j[(r, c)].abs()),
                    "{r},{c}"
                );
            }
        }
    }
}
