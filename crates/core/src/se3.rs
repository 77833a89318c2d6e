//! SE(3) helpers on [`nalgebra::Isometry3<f64>`].
//!
//! Conventions, stated once for all of pvmap:
//! - A pose is `a_from_b: Isometry3<f64>`, mapping points in frame `b` to frame `a`
//!   (`point_in_a = a_from_b * point_in_b`). Camera poses are `world_from_camera`.
//! - Quaternions in files are written in the TUM order `qx qy qz qw` (scalar last);
//!   nalgebra stores them as `(i, j, k, w)` too. Quaternions read from files are normalised.
//! - Interpolation is linear in translation and spherical-linear (shortest arc) in rotation.

use nalgebra::{Isometry3, Matrix3, Matrix4, Quaternion, Rotation3, Translation3, UnitQuaternion};

/// An element of SE(3): a rigid transform, `a_from_b`.
pub type Se3 = Isometry3<f64>;

/// Largest deviation of a rotation matrix read from a file from a true rotation, accepted: the
/// largest entry of `|RᵀR − I|` and `|det R − 1|`. Real ground truth (7-Scenes' KinectFusion
/// poses, written to 7 digits) is off by about 1e-4; such a matrix is replaced by the nearest
/// rotation (SVD). Anything worse is refused: it is not a rotation that lost digits.
pub const ROTATION_MATRIX_TOLERANCE: f64 = 1e-2;

/// Builds a pose from TUM's `tx ty tz qx qy qz qw`.
///
/// The quaternion is normalised unless it already has unit norm to within rounding, so that
/// a pose written by [`tum_from_pose`] reads back bit for bit. Fails (with a message) on
/// non-finite values or a quaternion of (near) zero norm.
pub fn pose_from_tum(values: [f64; 7]) -> Result<Se3, String> {
    if let Some(bad) = values.iter().find(|v| !v.is_finite()) {
        return Err(format!("pose value {bad} is not finite"));
    }
    let [tx, ty, tz, qx, qy, qz, qw] = values;
    let q = Quaternion::new(qw, qx, qy, qz);
    let largest = [qw, qx, qy, qz].iter().fold(0.0f64, |m, v| m.max(v.abs()));
    if q.norm() < 1e-6 && largest < 1e-6 {
        return Err(format!(
            "quaternion ({qx}, {qy}, {qz}, {qw}) has zero norm and is not a rotation"
        ));
    }
    let rotation = if (q.norm() - 1.0).abs() <= 4.0 * f64::EPSILON {
        UnitQuaternion::new_unchecked(q)
    } else {
        // Scaled by its largest component first: the norm of a quaternion with components
        // near f64::MAX overflows to infinity (found by fuzzing: a 1e206 component became a
        // zero rotation).
        UnitQuaternion::from_quaternion(q / largest)
    };
    Ok(Isometry3::from_parts(
        Translation3::new(tx, ty, tz),
        rotation,
    ))
}

/// A pose as TUM's `[tx, ty, tz, qx, qy, qz, qw]`.
pub fn tum_from_pose(pose: &Se3) -> [f64; 7] {
    let t = &pose.translation.vector;
    let q = pose.rotation.quaternion();
    [t.x, t.y, t.z, q.i, q.j, q.k, q.w]
}

/// The homogeneous 4×4 matrix of a pose.
pub fn matrix_from_pose(pose: &Se3) -> Matrix4<f64> {
    pose.to_homogeneous()
}

/// Builds a pose from a homogeneous 4×4 matrix.
///
/// The bottom row must be `0 0 0 1` and the rotation block a rotation to within
/// [`ROTATION_MATRIX_TOLERANCE`]; it is then replaced by the nearest rotation.
pub fn pose_from_matrix(m: &Matrix4<f64>) -> Result<Se3, String> {
    pose_from_matrix_with_deviation(m).map(|(pose, _)| pose)
}

/// [`pose_from_matrix`] that also returns how far the rotation block was from a rotation (the
/// larger of the largest entry of `|RᵀR − I|` and `|det R − 1|`), for readers to report.
///
/// The rotation kept is the nearest rotation in the Frobenius norm, `U diag(1, 1, det UVᵀ) Vᵀ`
/// from the SVD `R = U Σ Vᵀ` (the orthogonal Procrustes solution).
pub fn pose_from_matrix_with_deviation(m: &Matrix4<f64>) -> Result<(Se3, f64), String> {
    if let Some(bad) = m.iter().find(|v| !v.is_finite()) {
        return Err(format!("matrix entry {bad} is not finite"));
    }
    let bottom = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
    if bottom
        .iter()
        .zip([0.0, 0.0, 0.0, 1.0])
        .any(|(a, b)| (a - b).abs() > ROTATION_MATRIX_TOLERANCE)
    {
        return Err(format!("bottom row {bottom:?} is not 0 0 0 1"));
    }
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    let orthogonality = (r.transpose() * r - Matrix3::identity()).abs().max();
    let det = r.determinant();
    let deviation = orthogonality.max((det - 1.0).abs());
    if orthogonality > ROTATION_MATRIX_TOLERANCE || (det - 1.0).abs() > ROTATION_MATRIX_TOLERANCE {
        return Err(format!(
            "rotation block is not a rotation (|RᵀR − I| = {orthogonality:.2e}, det = {det:.6}; \
             at most {ROTATION_MATRIX_TOLERANCE:.0e} is accepted and projected onto the nearest \
             rotation)"
        ));
    }
    let rotation = nearest_rotation(&r);
    Ok((
        Isometry3::from_parts(
            Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
            UnitQuaternion::from_rotation_matrix(&rotation),
        ),
        deviation,
    ))
}

/// The rotation nearest to `r` in the Frobenius norm (orthogonal Procrustes, by SVD). `r` must
/// be close to a rotation (determinant near +1) for the answer to mean anything.
pub fn nearest_rotation(r: &Matrix3<f64>) -> Rotation3<f64> {
    let svd = r.svd(true, true);
    match (svd.u, svd.v_t) {
        (Some(u), Some(v_t)) => {
            let sign = (u * v_t).determinant().signum();
            let d = Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0, 1.0, sign));
            Rotation3::from_matrix_unchecked(u * d * v_t)
        }
        // nalgebra computes U and Vᵀ whenever asked; fall back to the iterative projection.
        _ => Rotation3::from_matrix_eps(r, 1e-15, 100, Rotation3::identity()),
    }
}

/// Interpolates between two poses: `alpha = 0` gives `a`, `alpha = 1` gives `b`.
pub fn interpolate(a: &Se3, b: &Se3, alpha: f64) -> Se3 {
    let translation = a.translation.vector.lerp(&b.translation.vector, alpha);
    // `slerp` follows the shortest arc; quaternions q and −q are the same rotation.
    let rotation = a.rotation.slerp(&b.rotation, alpha);
    Isometry3::from_parts(Translation3::from(translation), rotation)
}

/// The rotation angle of a pose in radians, in `[0, π]`.
pub fn rotation_angle_rad(pose: &Se3) -> f64 {
    pose.rotation.angle()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Point3, Vector3};
    use proptest::prelude::*;

    fn pose_strategy() -> impl Strategy<Value = Se3> {
        (
            prop::array::uniform3(-10.0..10.0f64),
            prop::array::uniform3(-3.2..3.2f64),
        )
            .prop_map(|(t, w)| {
                Isometry3::new(
                    Vector3::new(t[0], t[1], t[2]),
                    Vector3::new(w[0], w[1], w[2]),
                )
            })
    }

    proptest! {
        /// TUM values → pose → TUM values is bit-exact for unit quaternions.
        #[test]
        fn tum_round_trip_is_exact(pose in pose_strategy()) {
            let values = tum_from_pose(&pose);
            let back = pose_from_tum(values).unwrap();
            prop_assert_eq!(tum_from_pose(&back), values);
        }

        /// Matrix → pose recovers the pose to rounding.
        #[test]
        fn matrix_round_trip(pose in pose_strategy()) {
            let back = pose_from_matrix(&matrix_from_pose(&pose)).unwrap();
            prop_assert!((back.to_homogeneous() - pose.to_homogeneous()).abs().max() < 1e-12);
        }

        /// Interpolation hits both end points and its midpoint is equidistant in angle.
        #[test]
        fn interpolation_end_points_and_midpoint(a in pose_strategy(), b in pose_strategy()) {
            let at0 = interpolate(&a, &b, 0.0);
            let at1 = interpolate(&a, &b, 1.0);
            prop_assert!((at0.to_homogeneous() - a.to_homogeneous()).abs().max() < 1e-9);
            prop_assert!((at1.to_homogeneous() - b.to_homogeneous()).abs().max() < 1e-9);
            let mid = interpolate(&a, &b, 0.5);
            let da = a.rotation.angle_to(&mid.rotation);
            let db = b.rotation.angle_to(&mid.rotation);
            prop_assert!((da - db).abs() < 1e-6);
            let expected_t = (a.translation.vector + b.translation.vector) / 2.0;
            prop_assert!((mid.translation.vector - expected_t).norm() < 1e-9);
        }

        /// Composition with the inverse is the identity, on points.
        #[test]
        fn inverse_law(pose in pose_strategy(), p in prop::array::uniform3(-5.0..5.0f64)) {
            let point = Point3::new(p[0], p[1], p[2]);
            let back = pose.inverse() * (pose * point);
            prop_assert!((back - point).norm() < 1e-9);
        }
    }

    /// Zero, non-finite quaternions and non-rigid matrices are refused with a message.
    #[test]
    fn bad_values_are_refused() {
        assert!(pose_from_tum([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]).is_err());
        assert!(pose_from_tum([f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]).is_err());
        let mut m = Matrix4::identity();
        m[(0, 0)] = 2.0;
        assert!(pose_from_matrix(&m).is_err());
        let mut m = Matrix4::identity();
        m[(0, 0)] = -1.0; // a reflection
        assert!(pose_from_matrix(&m).is_err());
        let mut m = Matrix4::identity();
        m[(3, 0)] = 1.0;
        assert!(pose_from_matrix(&m).is_err());
    }

    /// A non-unit quaternion is normalised: (0,0,0,2) is the identity rotation.
    #[test]
    fn quaternions_are_normalised() {
        let pose = pose_from_tum([1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 2.0]).unwrap();
        assert_eq!(pose.rotation.quaternion().w, 1.0);
        // Components whose squares overflow still give the rotation they point at (fuzzing
        // found 1e206 turning into a zero quaternion).
        let huge = pose_from_tum([0.0, 0.0, 0.0, 0.0, 0.0, 1e300, 1e300]).unwrap();
        let q = huge.rotation.quaternion();
        assert!(
            (q.k - std::f64::consts::FRAC_1_SQRT_2).abs() < 1e-12,
            "{q:?}"
        );
        assert!(
            (q.w - std::f64::consts::FRAC_1_SQRT_2).abs() < 1e-12,
            "{q:?}"
        );
    }

    /// A rotation written to a few digits (as 7-Scenes' ground truth is) is accepted, its
    /// deviation reported, and replaced by the rotation it rounds: the SVD projection of a
    /// rounded rotation is within the rounding of the original.
    #[test]
    fn rounded_rotations_are_projected_and_gross_ones_refused() {
        let truth = Isometry3::new(Vector3::new(0.3, -0.2, 1.5), Vector3::new(0.4, -1.1, 0.7));
        let rounded = truth.to_homogeneous().map(|v: f64| (v * 1e4).round() / 1e4);
        let (pose, deviation) = pose_from_matrix_with_deviation(&rounded).unwrap();
        assert!(deviation > 1e-6 && deviation < 1e-3, "{deviation}");
        assert!(pose.rotation.angle_to(&truth.rotation) < 1e-4);
        let r = pose.rotation.to_rotation_matrix().into_inner();
        assert!((r.transpose() * r - Matrix3::identity()).abs().max() < 1e-12);
        // The 7-Scenes matrix of the issue: |RᵀR − I| = 1.12e-4 reads.
        let mut scaled = truth.to_homogeneous();
        scaled.fixed_view_mut::<3, 3>(0, 0).scale_mut(1.0 + 5.6e-5);
        assert!(pose_from_matrix(&scaled).is_ok());
        // 2 % off is not a rounded rotation.
        let mut gross = truth.to_homogeneous();
        gross[(0, 0)] += 0.02;
        let message = pose_from_matrix(&gross).unwrap_err();
        assert!(message.contains("not a rotation"), "{message}");
    }

    /// A quarter turn about z halfway interpolates to an eighth turn.
    #[test]
    fn slerp_known_value() {
        let a = Se3::identity();
        let b = Isometry3::new(
            Vector3::zeros(),
            Vector3::new(0.0, 0.0, std::f64::consts::FRAC_PI_2),
        );
        let mid = interpolate(&a, &b, 0.5);
        assert!((rotation_angle_rad(&mid) - std::f64::consts::FRAC_PI_4).abs() < 1e-12);
    }
}
