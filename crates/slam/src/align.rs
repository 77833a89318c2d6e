//! Least-squares rigid (or similarity) alignment of point sets: Umeyama (1991), which is
//! Horn's / Kabsch's method with an optional scale.
//!
//! Finds `s, R, t` minimising `Σ ‖q_k − (s R p_k + t)‖²`, with `det R = +1` enforced.

use nalgebra::{Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::lie::Se3;

/// A similarity transform: `q = scale · (rotation · p) + translation`, as a rigid part and a
/// scale.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Similarity {
    /// The rigid part.
    pub rigid: Se3,
    /// The scale (1 for rigid alignment).
    pub scale: f64,
}

impl Similarity {
    /// Applies the transform to a point.
    pub fn apply(&self, p: &Point3<f64>) -> Point3<f64> {
        let r = self.rigid.rotation * p.coords * self.scale;
        Point3::from(r + self.rigid.translation.vector)
    }
}

/// The transform taking `from[k]` onto `to[k]`; `None` for fewer than 3 pairs or a degenerate
/// (collinear) configuration.
pub fn umeyama(from: &[Point3<f64>], to: &[Point3<f64>], with_scale: bool) -> Option<Similarity> {
    let n = from.len();
    if n < 3 || to.len() != n {
        return None;
    }
    let inv_n = 1.0 / n as f64;
    let mu_p = from.iter().fold(Vector3::zeros(), |a, p| a + p.coords) * inv_n;
    let mu_q = to.iter().fold(Vector3::zeros(), |a, q| a + q.coords) * inv_n;
    let mut cov = Matrix3::zeros();
    let mut var_p = 0.0;
    for (p, q) in from.iter().zip(to) {
        let dp = p.coords - mu_p;
        cov += (q.coords - mu_q) * dp.transpose();
        var_p += dp.norm_squared();
    }
    cov *= inv_n;
    var_p *= inv_n;
    let svd = cov.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    // Rank check: at most one vanishing singular value (collinear points have two).
    let mut sv = svd.singular_values;
    sv.as_mut_slice().sort_by(|a, b| b.total_cmp(a));
    if sv[1] <= 1e-12 * sv[0].max(1e-300) {
        return None;
    }
    // Flip the direction of the smallest singular value if needed, so det R = +1
    // (nalgebra does not sort singular values).
    let d = svd.singular_values;
    let mut s = Matrix3::identity();
    if u.determinant() * vt.determinant() < 0.0 {
        let m = smallest(&d);
        s[(m, m)] = -1.0;
    }
    let r = u * s * vt;
    let scale = if with_scale {
        (0..3).map(|i| d[i] * s[(i, i)]).sum::<f64>() / var_p
    } else {
        1.0
    };
    let t = mu_q - r * mu_p * scale;
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Some(Similarity {
        rigid: Se3::from_parts(Translation3::from(t), rotation),
        scale,
    })
}

fn smallest(d: &Vector3<f64>) -> usize {
    (0..3).min_by(|&a, &b| d[a].total_cmp(&d[b])).unwrap_or(2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lie;
    use nalgebra::Vector6;
    use pvmap_core::rng::Rng;

    /// A known similarity is recovered exactly from noise-free points.
    #[test]
    fn recovers_a_known_transform() {
        let mut rng = Rng::new(4);
        let truth = lie::exp(&Vector6::new(0.3, -1.0, 2.0, 0.4, -0.2, 1.1));
        let points: Vec<Point3<f64>> = (0..50)
            .map(|_| {
                Point3::new(
                    rng.range(-2.0, 2.0),
                    rng.range(-2.0, 2.0),
                    rng.range(0.0, 4.0),
                )
            })
            .collect();
        for scale in [1.0, 2.5] {
            let moved: Vec<Point3<f64>> = points
                .iter()
                .map(|p| Point3::from(truth.rotation * p.coords * scale + truth.translation.vector))
                .collect();
            let s = umeyama(&points, &moved, scale != 1.0).unwrap();
            assert!((s.scale - scale).abs() < 1e-9, "{}", s.scale);
            assert!(
                (s.rigid.to_homogeneous() - truth.to_homogeneous())
                    .abs()
                    .max()
                    < 1e-9
            );
            for (p, q) in points.iter().zip(&moved) {
                assert!((s.apply(p) - q).norm() < 1e-9);
            }
        }
    }

    /// A reflection is never returned, and collinear points are refused.
    #[test]
    fn proper_rotation_and_degenerate_input() {
        let p = vec![
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(1.0, 0.0, 0.0),
            Point3::new(0.0, 1.0, 0.0),
            Point3::new(0.0, 0.0, 1.0),
        ];
        let mirrored: Vec<Point3<f64>> = p.iter().map(|x| Point3::new(-x.x, x.y, x.z)).collect();
        let s = umeyama(&p, &mirrored, false).unwrap();
        assert!(s.rigid.rotation.to_rotation_matrix().matrix().determinant() > 0.0);
        let line: Vec<Point3<f64>> = (0..5).map(|k| Point3::new(k as f64, 0.0, 0.0)).collect();
        assert!(umeyama(&line, &line, false).is_none());
        assert!(umeyama(&p[..2], &p[..2], false).is_none());
    }
}
