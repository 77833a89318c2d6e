//! The SE(3) exponential and logarithm maps, adjoint and Jacobians.
//!
//! Conventions, stated once for the pose graph:
//! - Tangent vectors are `ξ = [ρ; ω]`: translation part first, then rotation (g2o's order of
//!   the information matrix).
//! - Perturbations are on the right: `T ⊕ ξ = T · Exp(ξ)`.
//! - `Exp([ρ; ω]) = (R = exp(ω^), t = V(ω) ρ)` with `V` the left Jacobian of SO(3).

use nalgebra::{
    Isometry3, Matrix3, Matrix6, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6,
};

/// An element of SE(3): pvmap's one pose type, [`pvmap_core::Se3`] (`Isometry3<f64>`).
pub use pvmap_core::Se3;

/// The skew-symmetric matrix `v^` with `v^ · w = v × w`.
pub fn hat(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// The left Jacobian of SO(3), `V(ω)`.
fn so3_left_jacobian(omega: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = omega.norm_squared();
    let w = hat(omega);
    if theta2 < 1e-12 {
        return Matrix3::identity() + w * 0.5 + w * w / 6.0;
    }
    let theta = theta2.sqrt();
    Matrix3::identity()
        + w * ((1.0 - theta.cos()) / theta2)
        + w * w * ((theta - theta.sin()) / (theta2 * theta))
}

/// The inverse of the left Jacobian of SO(3).
fn so3_left_jacobian_inverse(omega: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = omega.norm_squared();
    let w = hat(omega);
    if theta2 < 1e-12 {
        return Matrix3::identity() - w * 0.5 + w * w / 12.0;
    }
    let theta = theta2.sqrt();
    let half = theta / 2.0;
    Matrix3::identity() - w * 0.5 + w * w * ((1.0 - half * half.cos() / half.sin()) / theta2)
}

/// `Exp(ξ)`.
pub fn exp(xi: &Vector6<f64>) -> Se3 {
    let rho = Vector3::new(xi[0], xi[1], xi[2]);
    let omega = Vector3::new(xi[3], xi[4], xi[5]);
    let rotation = UnitQuaternion::from_scaled_axis(omega);
    let t = so3_left_jacobian(&omega) * rho;
    Isometry3::from_parts(Translation3::from(t), rotation)
}

/// `Log(T)`, with the rotation angle in `[0, π]`.
pub fn log(t: &Se3) -> Vector6<f64> {
    let omega = t.rotation.scaled_axis();
    let rho = so3_left_jacobian_inverse(&omega) * t.translation.vector;
    Vector6::new(rho.x, rho.y, rho.z, omega.x, omega.y, omega.z)
}

/// The adjoint `Ad(T)` in `[ρ; ω]` order: `T · Exp(ξ) · T⁻¹ = Exp(Ad(T) ξ)`.
pub fn adjoint(t: &Se3) -> Matrix6<f64> {
    let r = t.rotation.to_rotation_matrix().into_inner();
    let p = hat(&t.translation.vector) * r;
    let mut m = Matrix6::zeros();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    m.fixed_view_mut::<3, 3>(0, 3).copy_from(&p);
    m.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
    m
}

/// The small adjoint `ad(ξ)` in `[ρ; ω]` order.
pub fn small_adjoint(xi: &Vector6<f64>) -> Matrix6<f64> {
    let rho = hat(&Vector3::new(xi[0], xi[1], xi[2]));
    let omega = hat(&Vector3::new(xi[3], xi[4], xi[5]));
    let mut m = Matrix6::zeros();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&omega);
    m.fixed_view_mut::<3, 3>(0, 3).copy_from(&rho);
    m.fixed_view_mut::<3, 3>(3, 3).copy_from(&omega);
    m
}

/// The inverse right Jacobian `J_r⁻¹(ξ)`, to second order in `ξ`:
/// `I + ½ ad(ξ) + 1/12 ad(ξ)²`. `Log(Exp(ξ) Exp(δ)) ≈ ξ + J_r⁻¹(ξ) δ`; the error is O(|ξ|³),
/// below 1e-4 relative for the residuals of a converging pose graph (|ξ| < 0.1).
pub fn right_jacobian_inverse(xi: &Vector6<f64>) -> Matrix6<f64> {
    let ad = small_adjoint(xi);
    Matrix6::identity() + ad * 0.5 + ad * ad / 12.0
}

/// A rotation matrix to the nearest unit quaternion.
pub fn quaternion_from_matrix(m: &Matrix3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(m))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn xi_strategy(scale: f64) -> impl Strategy<Value = Vector6<f64>> {
        prop::array::uniform6(-scale..scale).prop_map(|a| Vector6::from_row_slice(&a))
    }

    proptest! {
        /// Log ∘ Exp is the identity (rotation angles below π).
        #[test]
        fn log_inverts_exp(xi in xi_strategy(1.5)) {
            let back = log(&exp(&xi));
            prop_assert!((back - xi).norm() < 1e-9, "{:?} vs {:?}", back, xi);
        }

        /// The adjoint law: T Exp(ξ) T⁻¹ = Exp(Ad(T) ξ).
        #[test]
        fn adjoint_law(a in xi_strategy(2.0), xi in xi_strategy(0.5)) {
            let t = exp(&a);
            let lhs = t * exp(&xi) * t.inverse();
            let rhs = exp(&(adjoint(&t) * xi));
            prop_assert!((lhs.to_homogeneous() - rhs.to_homogeneous()).abs().max() < 1e-9);
        }

        /// J_r⁻¹ matches a finite difference of Log(Exp(ξ) Exp(δ)) for small ξ.
        #[test]
        fn right_jacobian_inverse_is_the_derivative(xi in xi_strategy(0.1)) {
            let j = right_jacobian_inverse(&xi);
            let h = 1e-6;
            for k in 0..6 {
                let mut d = Vector6::zeros();
                d[k] = h;
                let numeric = (log(&(exp(&xi) * exp(&d))) - log(&(exp(&xi) * exp(&(-d))))) / (2.0 * h);
                let err = (numeric - j.column(k)).norm();
                prop_assert!(err < 1e-3 * xi.norm().powi(2).max(1e-4) * 10.0 + 1e-6, "column {k}: {err}");
            }
        }
    }

    /// Exp of a pure rotation about z by π/2 is that rotation; of a pure translation, that shift.
    #[test]
    fn known_values() {
        let r = exp(&Vector6::new(
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            std::f64::consts::FRAC_PI_2,
        ));
        assert!((r.rotation.angle() - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        let t = exp(&Vector6::new(1.0, 2.0, 3.0, 0.0, 0.0, 0.0));
        assert!((t.translation.vector - Vector3::new(1.0, 2.0, 3.0)).norm() < 1e-15);
    }
}
