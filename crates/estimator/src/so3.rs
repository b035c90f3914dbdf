//! The rotation group SO(3): exponential and logarithm maps and the right Jacobian
//! (Forster et al., "On-Manifold Preintegration", eqs. 2–8).

use nalgebra::{Matrix3, Rotation3, Vector3};

/// Below this angle the closed forms switch to their Taylor expansions.
const SMALL_ANGLE: f64 = 1e-8;

/// The skew-symmetric matrix `[v]×` with `[v]× w = v × w`.
pub fn hat(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// The vector of a skew-symmetric matrix (inverse of [`hat`]).
pub fn vee(m: &Matrix3<f64>) -> Vector3<f64> {
    Vector3::new(m[(2, 1)] - m[(1, 2)], m[(0, 2)] - m[(2, 0)], m[(1, 0)] - m[(0, 1)]) * 0.5
}

/// `Exp(φ)`: the rotation by angle ‖φ‖ about φ (Rodrigues' formula).
pub fn exp(phi: &Vector3<f64>) -> Rotation3<f64> {
    let theta2 = phi.norm_squared();
    let k = hat(phi);
    let (a, b) = if theta2 < SMALL_ANGLE * SMALL_ANGLE {
        (1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0)
    } else {
        let theta = theta2.sqrt();
        (theta.sin() / theta, (1.0 - theta.cos()) / theta2)
    };
    Rotation3::from_matrix_unchecked(Matrix3::identity() + k * a + k * k * b)
}

/// Below this sine of the angle, near π, the axis comes from the symmetric part of `R`.
const NEAR_PI_SIN: f64 = 1e-3;

/// `Log(R)`: the rotation vector of `R`, with angle in [0, π].
///
/// The angle is `atan2(sin θ, cos θ)` from the skew and the trace, accurate to machine
/// precision at every angle (an `acos` of the trace, as in nalgebra's `scaled_axis`, loses half
/// the digits near the identity: about 1e-8 rad, far too coarse for preintegration residuals).
pub fn log(r: &Rotation3<f64>) -> Vector3<f64> {
    let m = r.matrix();
    let cos = ((m.trace() - 1.0) * 0.5).clamp(-1.0, 1.0);
    // vee((R − Rᵀ)/2) = sin θ · axis.
    let s = vee(m);
    let sin = s.norm();
    let theta = sin.atan2(cos);
    if sin < NEAR_PI_SIN && cos < 0.0 {
        // (R + Rᵀ)/2 = I + (1 − cos θ)(a aᵀ − I): take the best-conditioned column of a aᵀ.
        let sym = (m + m.transpose()) * 0.5;
        let aat = (sym - Matrix3::identity()) / (1.0 - cos) + Matrix3::identity();
        let k = (0..3).max_by(|&i, &j| aat[(i, i)].total_cmp(&aat[(j, j)])).unwrap_or(0);
        let mut axis = aat.column(k).into_owned() / aat[(k, k)].max(f64::MIN_POSITIVE).sqrt();
        if axis.dot(&s) < 0.0 {
            axis = -axis;
        }
        return axis.normalize() * theta;
    }
    if theta < SMALL_ANGLE {
        // θ / sin θ = 1 + θ²/6 + …
        return s * (1.0 + theta * theta / 6.0);
    }
    s * (theta / sin)
}

/// The right Jacobian `Jr(φ)`: `Exp(φ + δφ) ≈ Exp(φ) Exp(Jr(φ) δφ)`.
pub fn right_jacobian(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = phi.norm_squared();
    let k = hat(phi);
    if theta2 < SMALL_ANGLE * SMALL_ANGLE {
        return Matrix3::identity() - k * 0.5 + k * k / 6.0;
    }
    let theta = theta2.sqrt();
    Matrix3::identity() - k * ((1.0 - theta.cos()) / theta2) + k * k * ((theta - theta.sin()) / (theta2 * theta))
}

/// `Exp(φ)`, `Jr(φ)` and `Jr(φ)·Jr(φ)ᵀ` together, sharing one sine, one cosine and `[φ]×²`
/// (the preintegration's per-sample step needs all three).
///
/// With `Jr = I − a[φ]× + b[φ]×²` and `[φ]×³ = −θ²[φ]×`: `Jr Jrᵀ = I + (2b − a² − b²θ²)[φ]×²`.
pub fn exp_and_right_jacobian(phi: &Vector3<f64>) -> (Matrix3<f64>, Matrix3<f64>, Matrix3<f64>) {
    let theta2 = phi.norm_squared();
    let k = hat(phi);
    // [φ]×² = φφᵀ − θ² I.
    let k2 = phi * phi.transpose() - Matrix3::from_diagonal_element(theta2);
    let (s, a, b) = if theta2 < SMALL_ANGLE * SMALL_ANGLE {
        (1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0, 1.0 / 6.0 - theta2 / 120.0)
    } else {
        let theta = theta2.sqrt();
        let (sin, cos) = theta.sin_cos();
        (sin / theta, (1.0 - cos) / theta2, (theta - sin) / (theta2 * theta))
    };
    let i = Matrix3::identity();
    let r = i + k * s + k2 * a;
    let jr = i - k * a + k2 * b;
    let jjt = i + k2 * (2.0 * b - a * a - b * b * theta2);
    (r, jr, jjt)
}

/// The inverse of the right Jacobian.
pub fn right_jacobian_inverse(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = phi.norm_squared();
    let k = hat(phi);
    if theta2 < SMALL_ANGLE * SMALL_ANGLE {
        return Matrix3::identity() + k * 0.5 + k * k / 12.0;
    }
    let theta = theta2.sqrt();
    let c = 1.0 / theta2 - (1.0 + theta.cos()) / (2.0 * theta * theta.sin());
    Matrix3::identity() + k * 0.5 + k * k * c
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use rand::{Rng, SeedableRng};

    fn samples() -> Vec<Vector3<f64>> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut v: Vec<Vector3<f64>> = (0..200)
            .map(|_| {
                let dir =
                    Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
                dir.normalize() * rng.random_range(0.0..3.1)
            })
            .collect();
        v.push(Vector3::zeros());
        v.push(Vector3::new(1e-10, 0.0, -2e-10));
        v.push(Vector3::new(3e-7, 1e-7, 0.0));
        v.push(Vector3::new(0.0, 0.0, std::f64::consts::PI - 1e-5));
        v.push(Vector3::new(1.0, -2.0, 0.5).normalize() * (std::f64::consts::PI - 1e-9));
        v
    }

    #[test]
    fn exp_log_laws() {
        let s = samples();
        assert!(s.len() > 100, "law test must not pass on zero examples");
        for phi in &s {
            let r = exp(phi);
            assert_relative_eq!(log(&r), *phi, epsilon = 1e-9);
            assert_relative_eq!(r.matrix() * r.matrix().transpose(), Matrix3::identity(), epsilon = 1e-12);
            assert_relative_eq!(r.matrix().determinant(), 1.0, epsilon = 1e-12);
            assert_relative_eq!(vee(&hat(phi)), *phi);
            // Matches nalgebra's independent axis-angle constructor.
            assert_relative_eq!(*r.matrix(), *Rotation3::new(*phi).matrix(), epsilon = 1e-12);
        }
    }

    #[test]
    fn right_jacobian_first_order() {
        let s = samples();
        assert!(s.len() > 100);
        let d = Vector3::new(1e-6, -2e-6, 1.5e-6);
        for phi in &s {
            let lhs = exp(&(phi + d));
            let rhs = exp(phi) * exp(&(right_jacobian(phi) * d));
            assert_relative_eq!(log(&(lhs.inverse() * rhs)), Vector3::zeros(), epsilon = 1e-10);
            assert_relative_eq!(right_jacobian(phi) * right_jacobian_inverse(phi), Matrix3::identity(), epsilon = 1e-8);
            let (r, jr, jjt) = exp_and_right_jacobian(phi);
            assert_relative_eq!(r, *exp(phi).matrix(), epsilon = 1e-14);
            assert_relative_eq!(jr, right_jacobian(phi), epsilon = 1e-14);
            assert_relative_eq!(jjt, jr * jr.transpose(), epsilon = 1e-13);
        }
    }
}
