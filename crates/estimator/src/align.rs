//! Trajectory alignment for evaluation: the rigid (SE(3), no scale) Umeyama fit that `evo_ape -a`
//! does, and the absolute trajectory error after it.

use nalgebra::{Matrix3, Vector3};

/// The rotation and translation with `truth ≈ R·est + t` in the least-squares sense (Umeyama
/// 1991 without scale; a reflection is turned into the nearest rotation). `None` with fewer than
/// 3 pairs, slices of different lengths, a non-finite point or a failed SVD.
pub fn umeyama_se3(est: &[Vector3<f64>], truth: &[Vector3<f64>]) -> Option<(Matrix3<f64>, Vector3<f64>)> {
    if est.len() != truth.len() || est.len() < 3 || est.iter().chain(truth).any(|p| !p.iter().all(|v| v.is_finite())) {
        return None;
    }
    let n = est.len() as f64;
    let me = est.iter().sum::<Vector3<f64>>() / n;
    let mt = truth.iter().sum::<Vector3<f64>>() / n;
    let mut h = Matrix3::zeros();
    for (e, t) in est.iter().zip(truth) {
        h += (t - mt) * (e - me).transpose();
    }
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let d = (u * vt).determinant().signum();
    let r = u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * vt;
    Some((r, mt - r * me))
}

/// The RMS of `|R·est + t − truth|` after [`umeyama_se3`], m (evo's APE RMSE with `-a`); `None`
/// where the fit is.
pub fn ate_rmse_se3_m(est: &[Vector3<f64>], truth: &[Vector3<f64>]) -> Option<f64> {
    let (r, t) = umeyama_se3(est, truth)?;
    let sum: f64 = est.iter().zip(truth).map(|(e, g)| (r * e + t - g).norm_squared()).sum();
    Some((sum / est.len() as f64).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, UnitQuaternion};

    #[test]
    fn recovers_a_rigid_motion_and_refuses_degenerate_input() {
        let est: Vec<Vector3<f64>> =
            (0..20).map(|k| Vector3::new(k as f64 * 0.3, (k as f64 * 0.7).sin(), 0.1 * (k * k) as f64)).collect();
        let r = *UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1).to_rotation_matrix().matrix();
        let t = Vector3::new(4.0, -2.0, 0.5);
        let truth: Vec<Vector3<f64>> = est.iter().map(|p| r * p + t).collect();
        let (rf, tf) = umeyama_se3(&est, &truth).unwrap();
        assert!((rf - r).norm() < 1e-9 && (tf - t).norm() < 1e-9);
        assert!(ate_rmse_se3_m(&est, &truth).unwrap() < 1e-9);
        // A known residual survives the alignment: one point 0.2 m off gives 0.2/√20 at most.
        let mut off = truth.clone();
        off[7].z += 0.2;
        let ate = ate_rmse_se3_m(&est, &off).unwrap();
        assert!(ate > 0.0 && ate <= 0.2 / 20f64.sqrt() + 1e-12, "{ate}");
        assert!(Rotation3::from_matrix_unchecked(rf).matrix().determinant() > 0.0);
        assert_eq!(umeyama_se3(&est[..2], &truth[..2]), None);
        assert_eq!(umeyama_se3(&est, &truth[..19]), None);
        let mut nan = est.clone();
        nan[3].x = f64::NAN;
        assert_eq!(ate_rmse_se3_m(&nan, &truth), None);
    }
}
