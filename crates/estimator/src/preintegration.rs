//! On-manifold IMU preintegration (Forster, Carlone, Dellaert, Scaramuzza, "On-Manifold
//! Preintegration for Real-Time Visual-Inertial Odometry", T-RO 2017, §V–VI).
//!
//! Between two keyframes i and j the IMU samples are summarised in ΔR, Δv, Δp (eqs. 35–37),
//! their 9×9 covariance propagated sample by sample (eq. 63), and the Jacobians of the deltas
//! with respect to the gyro and accel biases (Appendix B) for the first-order bias correction
//! (eq. 44). Each sample's measurement holds until the next sample (zero-order hold), and the
//! rotation is integrated exactly as `ΔR·Exp(ω̂Δt)`.
//!
//! Conventions: state order inside this module is (δφ, δv, δp); [`Preintegrated::covariance_gtsam_order`]
//! gives GTSAM's (rotation, position, velocity). Perturbations: `R ← R·Exp(δφ)`, `v ← v + δv`,
//! `p ← p + δp` (world frame), `b ← b + δb`.

use nalgebra::{Matrix3, Rotation3, SMatrix, SVector, Vector3};

use crate::so3;

/// 9×9 matrix.
pub type Matrix9 = SMatrix<f64, 9, 9>;
/// 9-vector.
pub type Vector9 = SVector<f64, 9>;
/// 9×3 block (a residual's Jacobian with respect to a 3-vector).
pub type Matrix9x3 = SMatrix<f64, 9, 3>;

/// IMU noise densities (continuous time), as GTSAM's `PreintegrationParams` takes them.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImuNoise {
    /// Accelerometer white noise, m/s²/√Hz (0.01, the KITTI example's value).
    pub accel_sigma: f64,
    /// Gyro white noise, rad/s/√Hz (1.75e-4).
    pub gyro_sigma: f64,
    /// Velocity-to-position integration uncertainty, m/s/√Hz (0; GTSAM's default 1e-8 is
    /// negligible).
    pub integration_sigma: f64,
    /// Accelerometer bias random walk, m/s³/√Hz (1.67e-4).
    pub accel_bias_sigma: f64,
    /// Gyro bias random walk, rad/s²/√Hz (2.91e-6).
    pub gyro_bias_sigma: f64,
}

impl Default for ImuNoise {
    fn default() -> Self {
        ImuNoise {
            accel_sigma: 0.01,
            gyro_sigma: 1.75e-4,
            integration_sigma: 0.0,
            accel_bias_sigma: 1.67e-4,
            gyro_bias_sigma: 2.91e-6,
        }
    }
}

impl ImuNoise {
    /// Checks every density is finite and non-negative.
    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [
            ("accel_sigma", self.accel_sigma),
            ("gyro_sigma", self.gyro_sigma),
            ("integration_sigma", self.integration_sigma),
            ("accel_bias_sigma", self.accel_bias_sigma),
            ("gyro_bias_sigma", self.gyro_bias_sigma),
        ] {
            if !(0.0..1e3).contains(&v) {
                return Err(format!("{name} {v} must be in [0, 1000)"));
            }
        }
        Ok(())
    }
}

/// Accelerometer and gyro biases.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct ImuBias {
    /// Accelerometer bias, m/s².
    pub accel: Vector3<f64>,
    /// Gyro bias, rad/s.
    pub gyro: Vector3<f64>,
}

/// A navigation state: orientation `world_from_body`, velocity and position in the world.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavState {
    /// Orientation, `world_from_body`.
    pub rotation: Rotation3<f64>,
    /// Velocity in the world frame, m/s.
    pub velocity: Vector3<f64>,
    /// Position in the world frame, m.
    pub position: Vector3<f64>,
}

/// Why a sample was not integrated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PreintegrationError {
    /// A reading is NaN or infinite.
    #[error("sample {index}: non-finite reading")]
    NonFinite {
        /// Index of the sample since the last reset.
        index: usize,
    },
    /// The time step is not positive and finite (time going backwards or repeated).
    #[error("sample {index}: time step {dt_s} s is not positive")]
    BadTimeStep {
        /// Index of the sample since the last reset.
        index: usize,
        /// The step.
        dt_s: f64,
    },
}

/// The lower 3×3 blocks of the symmetric 9×9 covariance of (δφ, δv, δp).
#[derive(Debug, Clone, Copy, PartialEq)]
struct CovBlocks {
    rr: Matrix3<f64>,
    vr: Matrix3<f64>,
    vv: Matrix3<f64>,
    pr: Matrix3<f64>,
    pv: Matrix3<f64>,
    pp: Matrix3<f64>,
}

impl CovBlocks {
    fn zeros() -> Self {
        let z = Matrix3::zeros();
        CovBlocks { rr: z, vr: z, vv: z, pr: z, pv: z, pp: z }
    }

    /// The full matrix; the diagonal blocks are symmetrized (each step updates them whole, so
    /// they carry rounding-level asymmetry).
    fn full(&self) -> Matrix9 {
        let mut c = Matrix9::zeros();
        let sym = |m: &Matrix3<f64>| (m + m.transpose()) * 0.5;
        c.fixed_view_mut::<3, 3>(0, 0).copy_from(&sym(&self.rr));
        c.fixed_view_mut::<3, 3>(3, 3).copy_from(&sym(&self.vv));
        c.fixed_view_mut::<3, 3>(6, 6).copy_from(&sym(&self.pp));
        for (r, col, b) in [(3, 0, &self.vr), (6, 0, &self.pr), (6, 3, &self.pv)] {
            c.fixed_view_mut::<3, 3>(r, col).copy_from(b);
            c.fixed_view_mut::<3, 3>(col, r).copy_from(&b.transpose());
        }
        c
    }
}

/// One stored sample (kept for re-integration when the bias moves far).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Sample {
    accel: Vector3<f64>,
    gyro: Vector3<f64>,
    dt_s: f64,
}

/// The preintegrated measurement between two keyframes.
#[derive(Debug, Clone, PartialEq)]
pub struct Preintegrated {
    noise: ImuNoise,
    bias: ImuBias,
    dt_s: f64,
    delta_r: Matrix3<f64>,
    delta_v: Vector3<f64>,
    delta_p: Vector3<f64>,
    cov: CovBlocks,
    d_r_d_bg: Matrix3<f64>,
    d_v_d_ba: Matrix3<f64>,
    d_v_d_bg: Matrix3<f64>,
    d_p_d_ba: Matrix3<f64>,
    d_p_d_bg: Matrix3<f64>,
    samples: Vec<Sample>,
}

/// The bias Jacobians of the deltas.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BiasJacobians {
    /// ∂ΔR/∂b_g (right-perturbation on ΔR).
    pub d_r_d_bg: Matrix3<f64>,
    /// ∂Δv/∂b_a.
    pub d_v_d_ba: Matrix3<f64>,
    /// ∂Δv/∂b_g.
    pub d_v_d_bg: Matrix3<f64>,
    /// ∂Δp/∂b_a.
    pub d_p_d_ba: Matrix3<f64>,
    /// ∂Δp/∂b_g.
    pub d_p_d_bg: Matrix3<f64>,
}

/// The residual of an IMU factor (eq. 45) and its Jacobians.
#[derive(Debug, Clone, PartialEq)]
pub struct ImuResidual {
    /// (r_ΔR, r_Δv, r_Δp).
    pub residual: Vector9,
    /// With respect to (δφ_i, δv_i, δp_i, δφ_j, δv_j, δp_j), each 9×3.
    pub d_state: [Matrix9x3; 6],
    /// With respect to δb_a and δb_g at keyframe i.
    pub d_bias: [Matrix9x3; 2],
}

impl Preintegrated {
    /// Samples reserved up front so that integration does not allocate (2 s at 200 Hz).
    pub const RESERVED_SAMPLES: usize = 400;

    /// An empty preintegration at bias `bias`.
    pub fn new(noise: ImuNoise, bias: ImuBias) -> Self {
        Preintegrated {
            noise,
            bias,
            dt_s: 0.0,
            delta_r: Matrix3::identity(),
            delta_v: Vector3::zeros(),
            delta_p: Vector3::zeros(),
            cov: CovBlocks::zeros(),
            d_r_d_bg: Matrix3::zeros(),
            d_v_d_ba: Matrix3::zeros(),
            d_v_d_bg: Matrix3::zeros(),
            d_p_d_ba: Matrix3::zeros(),
            d_p_d_bg: Matrix3::zeros(),
            samples: Vec::with_capacity(Self::RESERVED_SAMPLES),
        }
    }

    /// Starts over at a new bias, keeping the sample buffer's memory.
    pub fn reset(&mut self, bias: ImuBias) {
        let mut samples = std::mem::take(&mut self.samples);
        samples.clear();
        *self = Preintegrated { samples, ..Preintegrated::new(self.noise, bias) };
    }

    /// Integrates one sample: `accel` (specific force, m/s²) and `gyro` (rad/s) held for
    /// `dt_s`. A non-finite reading or a non-positive step is refused and leaves the
    /// preintegration unchanged.
    pub fn integrate(
        &mut self,
        accel: &Vector3<f64>,
        gyro: &Vector3<f64>,
        dt_s: f64,
    ) -> Result<(), PreintegrationError> {
        let index = self.samples.len();
        if !(accel.iter().chain(gyro.iter()).all(|v| v.is_finite())) {
            return Err(PreintegrationError::NonFinite { index });
        }
        if !(dt_s > 0.0 && dt_s.is_finite()) {
            return Err(PreintegrationError::BadTimeStep { index, dt_s });
        }
        self.samples.push(Sample { accel: *accel, gyro: *gyro, dt_s });
        self.step(accel, gyro, dt_s);
        Ok(())
    }

    fn step(&mut self, accel: &Vector3<f64>, gyro: &Vector3<f64>, dt: f64) {
        let a = accel - self.bias.accel;
        let w = gyro - self.bias.gyro;
        let (d_r, jr, jr_jrt) = so3::exp_and_right_jacobian(&(w * dt));
        let d_rt = d_r.transpose();
        let r = self.delta_r;
        // R·[â]×, column by column: R·(a × e_k).
        let (c0, c1, c2) = (r.column(0), r.column(1), r.column(2));
        let r_ahat = Matrix3::from_columns(&[c1 * a.z - c2 * a.y, c2 * a.x - c0 * a.z, c0 * a.y - c1 * a.x]);
        let dt2 = dt * dt;
        let half_dt = 0.5 * dt;

        // Covariance, eq. 63: Σ ← A Σ Aᵀ + B Σ_g Bᵀ + C Σ_a Cᵀ, on the lower blocks only, with
        // A = [[dRᵀ, 0, 0], [M, I, 0], [½dt·M, dt·I, I]] and M = −R[â]×dt. Nine 3×3 products.
        let m = r_ahat * (-dt);
        let CovBlocks { rr: s00, vr: s10, vv: s11, pr: s20, pv: s21, pp: s22 } = self.cov;
        let t0 = m * s00;
        let t1 = m * s10.transpose();
        let t2 = m * s20.transpose();
        // Rows of A Σ (the blocks the lower triangle of (A Σ) Aᵀ needs).
        let m00 = d_rt * s00;
        let m10 = t0 + s10;
        let m11 = t1 + s11;
        let m20 = t0 * half_dt + s10 * dt + s20;
        let m21 = t1 * half_dt + s11 * dt + s21;
        let m22 = t2 * half_dt + s21.transpose() * dt + s22;
        let u2 = m20 * m.transpose();
        let gyro_var = self.noise.gyro_sigma * self.noise.gyro_sigma / dt;
        let accel_var = self.noise.accel_sigma * self.noise.accel_sigma / dt;
        let int_var = self.noise.integration_sigma * self.noise.integration_sigma * dt;
        // B Σ_g Bᵀ = Jr Jrᵀ σ²dt²; the accel noise is isotropic, so R Σ_a Rᵀ = σ² I.
        let q11 = accel_var * dt2;
        let q21 = accel_var * 0.5 * dt2 * dt;
        let q22 = accel_var * 0.25 * dt2 * dt2 + int_var;
        let rr = m00 * d_r + jr_jrt * (gyro_var * dt2);
        let mut vv = m10 * m.transpose() + m11;
        let mut pp = u2 * half_dt + m21 * dt + m22;
        let mut pv = u2 + m21;
        for k in 0..3 {
            vv[(k, k)] += q11;
            pv[(k, k)] += q21;
            pp[(k, k)] += q22;
        }
        self.cov = CovBlocks { rr, vr: m10 * d_r, vv, pr: m20 * d_r, pv, pp };

        // Bias Jacobians (Forster Appendix B), using the values before this step.
        let x = r_ahat * self.d_r_d_bg;
        self.d_p_d_ba += self.d_v_d_ba * dt - r * (0.5 * dt2);
        self.d_p_d_bg += self.d_v_d_bg * dt - x * (0.5 * dt2);
        self.d_v_d_ba -= r * dt;
        self.d_v_d_bg -= x * dt;
        self.d_r_d_bg = d_rt * self.d_r_d_bg - jr * dt;

        // Deltas, eqs. 35–37 (position first: it uses the old Δv and ΔR).
        let ra = r * a;
        self.delta_p += self.delta_v * dt + ra * (0.5 * dt2);
        self.delta_v += ra * dt;
        self.delta_r = r * d_r;
        self.dt_s += dt;
    }

    /// Integrates the stored samples again about a new bias (when the estimate has moved too
    /// far for the first-order correction). Does not allocate.
    pub fn reintegrate(&mut self, bias: ImuBias) {
        let samples = std::mem::take(&mut self.samples);
        self.reset(bias);
        for s in &samples {
            self.step(&s.accel, &s.gyro, s.dt_s);
        }
        self.samples = samples;
    }

    /// `true` when `bias` is further from the linearization bias than the first-order
    /// correction should be trusted (gyro in rad/s, accel in m/s²).
    pub fn needs_reintegration(&self, bias: &ImuBias, max_gyro_change: f64, max_accel_change: f64) -> bool {
        (bias.gyro - self.bias.gyro).norm() > max_gyro_change
            || (bias.accel - self.bias.accel).norm() > max_accel_change
    }

    /// Total integration time, s.
    pub fn dt_s(&self) -> f64 {
        self.dt_s
    }
    /// Number of samples integrated.
    pub fn num_samples(&self) -> usize {
        self.samples.len()
    }
    /// The linearization bias.
    pub fn bias(&self) -> &ImuBias {
        &self.bias
    }
    /// ΔR at the linearization bias.
    pub fn delta_r(&self) -> Rotation3<f64> {
        Rotation3::from_matrix_unchecked(self.delta_r)
    }
    /// Δv at the linearization bias.
    pub fn delta_v(&self) -> Vector3<f64> {
        self.delta_v
    }
    /// Δp at the linearization bias.
    pub fn delta_p(&self) -> Vector3<f64> {
        self.delta_p
    }
    /// Covariance of (δφ, δv, δp).
    pub fn covariance(&self) -> Matrix9 {
        self.cov.full()
    }
    /// Covariance in GTSAM's order (rotation, position, velocity).
    pub fn covariance_gtsam_order(&self) -> Matrix9 {
        const PERM: [usize; 9] = [0, 1, 2, 6, 7, 8, 3, 4, 5];
        let cov = self.cov.full();
        Matrix9::from_fn(|r, c| cov[(PERM[r], PERM[c])])
    }
    /// The bias Jacobians.
    pub fn bias_jacobians(&self) -> BiasJacobians {
        BiasJacobians {
            d_r_d_bg: self.d_r_d_bg,
            d_v_d_ba: self.d_v_d_ba,
            d_v_d_bg: self.d_v_d_bg,
            d_p_d_ba: self.d_p_d_ba,
            d_p_d_bg: self.d_p_d_bg,
        }
    }

    /// The deltas corrected to first order for `bias` (eq. 44).
    pub fn corrected_deltas(&self, bias: &ImuBias) -> (Rotation3<f64>, Vector3<f64>, Vector3<f64>) {
        let dbg = bias.gyro - self.bias.gyro;
        let dba = bias.accel - self.bias.accel;
        let r = Rotation3::from_matrix_unchecked(self.delta_r) * so3::exp(&(self.d_r_d_bg * dbg));
        let v = self.delta_v + self.d_v_d_ba * dba + self.d_v_d_bg * dbg;
        let p = self.delta_p + self.d_p_d_ba * dba + self.d_p_d_bg * dbg;
        (r, v, p)
    }

    /// The state at j predicted from the state at i (eq. 38) with `bias` and `gravity` (world
    /// frame, m/s², e.g. (0, 0, −9.81) for ENU).
    pub fn predict(&self, state_i: &NavState, bias: &ImuBias, gravity: &Vector3<f64>) -> NavState {
        let (dr, dv, dp) = self.corrected_deltas(bias);
        let t = self.dt_s;
        NavState {
            rotation: state_i.rotation * dr,
            velocity: state_i.velocity + gravity * t + state_i.rotation * dv,
            position: state_i.position + state_i.velocity * t + gravity * (0.5 * t * t) + state_i.rotation * dp,
        }
    }

    /// The IMU factor's residual (eq. 45) alone (what a cost evaluation needs).
    pub fn residual_only(
        &self,
        state_i: &NavState,
        state_j: &NavState,
        bias_i: &ImuBias,
        gravity: &Vector3<f64>,
    ) -> Vector9 {
        let t = self.dt_s;
        let (dr, dv, dp) = self.corrected_deltas(bias_i);
        let ri_t = state_i.rotation.matrix().transpose();
        let e_r = dr.inverse() * state_i.rotation.inverse() * state_j.rotation;
        let v_term = ri_t * (state_j.velocity - state_i.velocity - gravity * t);
        let p_term = ri_t * (state_j.position - state_i.position - state_i.velocity * t - gravity * (0.5 * t * t));
        let mut residual = Vector9::zeros();
        residual.fixed_rows_mut::<3>(0).copy_from(&so3::log(&e_r));
        residual.fixed_rows_mut::<3>(3).copy_from(&(v_term - dv));
        residual.fixed_rows_mut::<3>(6).copy_from(&(p_term - dp));
        residual
    }

    /// The IMU factor's residual (eq. 45) and its analytic Jacobians.
    pub fn residual(
        &self,
        state_i: &NavState,
        state_j: &NavState,
        bias_i: &ImuBias,
        gravity: &Vector3<f64>,
    ) -> ImuResidual {
        let t = self.dt_s;
        let dbg = bias_i.gyro - self.bias.gyro;
        let (dr, dv, dp) = self.corrected_deltas(bias_i);
        let ri_t = state_i.rotation.matrix().transpose();
        let rj = state_j.rotation.matrix();
        let e_r = dr.inverse() * state_i.rotation.inverse() * state_j.rotation;
        let r_r = so3::log(&e_r);
        let v_term = ri_t * (state_j.velocity - state_i.velocity - gravity * t);
        let p_term = ri_t * (state_j.position - state_i.position - state_i.velocity * t - gravity * (0.5 * t * t));
        let mut residual = Vector9::zeros();
        residual.fixed_rows_mut::<3>(0).copy_from(&r_r);
        residual.fixed_rows_mut::<3>(3).copy_from(&(v_term - dv));
        residual.fixed_rows_mut::<3>(6).copy_from(&(p_term - dp));

        let jr_inv = so3::right_jacobian_inverse(&r_r);
        let put = |blocks: [Matrix3<f64>; 3]| {
            let mut m = Matrix9x3::zeros();
            for (k, b) in blocks.iter().enumerate() {
                m.fixed_view_mut::<3, 3>(3 * k, 0).copy_from(b);
            }
            m
        };
        let z = Matrix3::zeros();
        let d_phi_i = put([-jr_inv * rj.transpose() * state_i.rotation.matrix(), so3::hat(&v_term), so3::hat(&p_term)]);
        let d_v_i = put([z, -ri_t, -ri_t * t]);
        let d_p_i = put([z, z, -ri_t]);
        let d_phi_j = put([jr_inv, z, z]);
        let d_v_j = put([z, ri_t, z]);
        let d_p_j = put([z, z, ri_t]);
        let d_rot_d_bg =
            -jr_inv * e_r.matrix().transpose() * so3::right_jacobian(&(self.d_r_d_bg * dbg)) * self.d_r_d_bg;
        let d_ba = put([z, -self.d_v_d_ba, -self.d_p_d_ba]);
        let d_bg = put([d_rot_d_bg, -self.d_v_d_bg, -self.d_p_d_bg]);
        ImuResidual { residual, d_state: [d_phi_i, d_v_i, d_p_i, d_phi_j, d_v_j, d_p_j], d_bias: [d_ba, d_bg] }
    }
}

/// Integrates buffered IMU readings `(t s, accel, gyro)` (sorted by time) into `pim` over
/// `[t0, t1]`, each reading holding until the next one (the reading at or before `t0` covers the
/// start). Steps the preintegration refuses (non-finite input) are skipped.
pub(crate) fn integrate_held(pim: &mut Preintegrated, imu: &[(f64, Vector3<f64>, Vector3<f64>)], t0: f64, t1: f64) {
    let start = imu.partition_point(|(ti, ..)| *ti <= t0).saturating_sub(1);
    let mut last = t0;
    let mut held = imu.get(start).map(|x| (x.1, x.2));
    for (ti, a, g) in imu.iter().skip(start) {
        if *ti > t1 {
            break;
        }
        if *ti > last {
            if let Some((ap, gp)) = held {
                let _ = pim.integrate(&ap, &gp, ti - last);
            }
            last = *ti;
        }
        held = Some((*a, *g));
    }
    if t1 > last
        && let Some((a, g)) = held
    {
        let _ = pim.integrate(&a, &g, t1 - last);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    const GRAVITY: Vector3<f64> = Vector3::new(0.0, 0.0, -9.81);

    fn random_samples(seed: u64, n: usize) -> Vec<(Vector3<f64>, Vector3<f64>, f64)> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut v = |s: f64| Vector3::new(rng.random_range(-s..s), rng.random_range(-s..s), rng.random_range(-s..s));
        (0..n).map(|_| (v(3.0) + Vector3::new(0.0, 0.0, 9.81), v(1.0), 0.005)).collect()
    }

    fn integrate_all(samples: &[(Vector3<f64>, Vector3<f64>, f64)], bias: ImuBias) -> Preintegrated {
        let mut p = Preintegrated::new(ImuNoise::default(), bias);
        for (a, w, dt) in samples {
            p.integrate(a, w, *dt).unwrap();
        }
        p
    }

    /// The deltas as (δφ, δv, δp) relative to a reference preintegration.
    fn delta_between(reference: &Preintegrated, other: (Rotation3<f64>, Vector3<f64>, Vector3<f64>)) -> Vector9 {
        let mut d = Vector9::zeros();
        d.fixed_rows_mut::<3>(0).copy_from(&so3::log(&(reference.delta_r().inverse() * other.0)));
        d.fixed_rows_mut::<3>(3).copy_from(&(other.1 - reference.delta_v()));
        d.fixed_rows_mut::<3>(6).copy_from(&(other.2 - reference.delta_p()));
        d
    }

    #[test]
    fn matches_exact_discrete_integration() {
        let samples = random_samples(1, 200);
        let bias = ImuBias { accel: Vector3::new(0.1, -0.2, 0.05), gyro: Vector3::new(0.01, 0.02, -0.03) };
        let p = integrate_all(&samples, bias);
        let (mut r, mut v, mut x) = (Rotation3::identity(), Vector3::zeros(), Vector3::zeros());
        for (a, w, dt) in &samples {
            let acc = r * (a - bias.accel);
            x += v * *dt + acc * (0.5 * dt * dt);
            v += acc * *dt;
            r *= Rotation3::new((w - bias.gyro) * *dt);
        }
        assert_relative_eq!(*p.delta_r().matrix(), *r.matrix(), epsilon = 1e-12);
        assert_relative_eq!(p.delta_v(), v, epsilon = 1e-10);
        assert_relative_eq!(p.delta_p(), x, epsilon = 1e-10);
        assert_relative_eq!(p.dt_s(), 1.0, epsilon = 1e-12);
        assert_eq!(p.num_samples(), 200);
    }

    #[test]
    fn noise_free_motion_is_recovered_exactly() {
        // Ground truth integrated with the same zero-order hold, from a non-trivial start.
        let samples = random_samples(2, 300);
        let bias = ImuBias { accel: Vector3::new(0.05, 0.0, -0.1), gyro: Vector3::new(-0.002, 0.004, 0.001) };
        let start = NavState {
            rotation: so3::exp(&Vector3::new(0.3, -0.2, 1.0)),
            velocity: Vector3::new(1.0, 2.0, -0.5),
            position: Vector3::new(10.0, -4.0, 2.0),
        };
        let mut truth = start;
        for (a, w, dt) in &samples {
            let acc = truth.rotation * (a - bias.accel) + GRAVITY;
            truth.position += truth.velocity * *dt + acc * (0.5 * dt * dt);
            truth.velocity += acc * *dt;
            truth.rotation *= so3::exp(&((w - bias.gyro) * *dt));
        }
        let p = integrate_all(&samples, bias);
        let pred = p.predict(&start, &bias, &GRAVITY);
        assert_relative_eq!(*pred.rotation.matrix(), *truth.rotation.matrix(), epsilon = 1e-12);
        assert_relative_eq!(pred.velocity, truth.velocity, epsilon = 1e-9);
        assert_relative_eq!(pred.position, truth.position, epsilon = 1e-9);
        let r = p.residual(&start, &truth, &bias, &GRAVITY);
        assert!(r.residual.norm() < 1e-9, "{}", r.residual);
    }

    #[test]
    fn bias_jacobians_match_finite_differences() {
        let samples = random_samples(3, 200);
        let bias = ImuBias { accel: Vector3::new(0.1, 0.2, -0.1), gyro: Vector3::new(0.01, -0.02, 0.03) };
        let p = integrate_all(&samples, bias);
        let j = p.bias_jacobians();
        const EPS: f64 = 1e-6;
        let mut checked = 0;
        for k in 0..3 {
            for gyro in [false, true] {
                let mut plus = bias;
                let mut minus = bias;
                let e = Vector3::ith(k, EPS);
                if gyro {
                    plus.gyro += e;
                    minus.gyro -= e;
                } else {
                    plus.accel += e;
                    minus.accel -= e;
                }
                let (pp, pm) = (integrate_all(&samples, plus), integrate_all(&samples, minus));
                let dp = delta_between(&p, (pp.delta_r(), pp.delta_v(), pp.delta_p()));
                let dm = delta_between(&p, (pm.delta_r(), pm.delta_v(), pm.delta_p()));
                let numeric = (dp - dm) / (2.0 * EPS);
                let analytic: Vector9 = if gyro {
                    let mut v = Vector9::zeros();
                    v.fixed_rows_mut::<3>(0).copy_from(&j.d_r_d_bg.column(k));
                    v.fixed_rows_mut::<3>(3).copy_from(&j.d_v_d_bg.column(k));
                    v.fixed_rows_mut::<3>(6).copy_from(&j.d_p_d_bg.column(k));
                    v
                } else {
                    let mut v = Vector9::zeros();
                    v.fixed_rows_mut::<3>(3).copy_from(&j.d_v_d_ba.column(k));
                    v.fixed_rows_mut::<3>(6).copy_from(&j.d_p_d_ba.column(k));
                    v
                };
                assert_relative_eq!(numeric, analytic, epsilon = 1e-6, max_relative = 1e-6);
                checked += 1;
            }
        }
        assert_eq!(checked, 6);
    }

    #[test]
    fn covariance_is_the_linear_propagation_of_sample_noise() {
        // Σ = Σ_k J_k Q_k J_kᵀ with J_k the numerical Jacobian of the deltas with respect to the
        // noise on sample k and Q_k = σ²/Δt (the discrete white noise of the densities).
        let samples = random_samples(4, 30);
        let noise = ImuNoise { integration_sigma: 0.0, ..ImuNoise::default() };
        let bias = ImuBias::default();
        let p = integrate_all(&samples, bias);
        let mut expected = Matrix9::zeros();
        const EPS: f64 = 1e-6;
        for k in 0..samples.len() {
            for dim in 0..6 {
                let mut perturbed = samples.clone();
                let e = Vector3::ith(dim % 3, EPS);
                if dim < 3 {
                    perturbed[k].0 += e;
                } else {
                    perturbed[k].1 += e;
                }
                let q = integrate_all(&perturbed, bias);
                let col = delta_between(&p, (q.delta_r(), q.delta_v(), q.delta_p())) / EPS;
                let sigma = if dim < 3 { noise.accel_sigma } else { noise.gyro_sigma };
                expected += col * col.transpose() * (sigma * sigma / samples[k].2);
            }
        }
        let got = p.covariance();
        assert_relative_eq!(got, expected, epsilon = 1e-12, max_relative = 1e-4);
        assert!(got.trace() > 0.0);
        // GTSAM order moves velocity after position.
        let g = p.covariance_gtsam_order();
        assert_eq!(g[(3, 3)], got[(6, 6)]);
        assert_eq!(g[(6, 0)], got[(3, 0)]);
    }

    #[test]
    fn residual_jacobians_match_numerical_differentiation() {
        let samples = random_samples(5, 100);
        let lin_bias = ImuBias { accel: Vector3::new(0.1, 0.0, 0.0), gyro: Vector3::new(0.0, 0.01, 0.0) };
        let p = integrate_all(&samples, lin_bias);
        let si = NavState {
            rotation: so3::exp(&Vector3::new(0.2, 0.5, -1.0)),
            velocity: Vector3::new(1.0, -1.0, 0.3),
            position: Vector3::new(3.0, 1.0, -2.0),
        };
        // A state j near, not at, the prediction; a bias away from the linearization point.
        let bias = ImuBias { accel: Vector3::new(0.12, -0.03, 0.02), gyro: Vector3::new(0.004, 0.007, -0.005) };
        let mut sj = p.predict(&si, &bias, &GRAVITY);
        sj.rotation *= so3::exp(&Vector3::new(0.02, -0.01, 0.03));
        sj.velocity += Vector3::new(0.1, 0.2, -0.1);
        sj.position += Vector3::new(-0.3, 0.1, 0.2);
        let r0 = p.residual(&si, &sj, &bias, &GRAVITY);
        assert_eq!(r0.residual, p.residual_only(&si, &sj, &bias, &GRAVITY));
        const EPS: f64 = 1e-6;
        let perturb = |which: usize, d: Vector3<f64>| {
            let (mut a, mut b, mut bb) = (si, sj, bias);
            match which {
                0 => a.rotation *= so3::exp(&d),
                1 => a.velocity += d,
                2 => a.position += d,
                3 => b.rotation *= so3::exp(&d),
                4 => b.velocity += d,
                5 => b.position += d,
                6 => bb.accel += d,
                _ => bb.gyro += d,
            }
            p.residual(&a, &b, &bb, &GRAVITY).residual
        };
        let mut checked = 0;
        for which in 0..8 {
            let analytic = if which < 6 { r0.d_state[which] } else { r0.d_bias[which - 6] };
            for k in 0..3 {
                let e = Vector3::ith(k, EPS);
                let numeric = (perturb(which, e) - perturb(which, -e)) / (2.0 * EPS);
                assert_relative_eq!(numeric, analytic.column(k).into_owned(), epsilon = 1e-6, max_relative = 1e-5);
                checked += 1;
            }
        }
        assert_eq!(checked, 24);
    }

    #[test]
    fn first_order_correction_and_reintegration() {
        let samples = random_samples(6, 200);
        let b0 = ImuBias::default();
        let mut p = integrate_all(&samples, b0);
        let b1 = ImuBias { accel: Vector3::new(0.01, -0.01, 0.02), gyro: Vector3::new(1e-3, -2e-3, 5e-4) };
        let fresh = integrate_all(&samples, b1);
        let (r, v, x) = p.corrected_deltas(&b1);
        // First order: the error is second order in the bias change.
        assert!(so3::log(&(fresh.delta_r().inverse() * r)).norm() < 1e-5);
        assert!((fresh.delta_v() - v).norm() < 1e-4 && (fresh.delta_p() - x).norm() < 1e-4);
        assert!(p.needs_reintegration(&b1, 5e-4, 0.1));
        assert!(!p.needs_reintegration(&b1, 1e-2, 0.1));
        p.reintegrate(b1);
        assert_relative_eq!(*p.delta_r().matrix(), *fresh.delta_r().matrix(), epsilon = 1e-14);
        assert_relative_eq!(p.delta_p(), fresh.delta_p(), epsilon = 1e-12);
        assert_eq!(p.covariance(), fresh.covariance());
        assert_eq!(p.num_samples(), 200);
    }

    #[test]
    fn bad_samples_are_refused_and_change_nothing() {
        let mut p = Preintegrated::new(ImuNoise::default(), ImuBias::default());
        let a = Vector3::new(0.0, 0.0, 9.81);
        p.integrate(&a, &Vector3::zeros(), 0.01).unwrap();
        let before = p.clone();
        assert_eq!(
            p.integrate(&Vector3::new(f64::NAN, 0.0, 0.0), &Vector3::zeros(), 0.01),
            Err(PreintegrationError::NonFinite { index: 1 })
        );
        assert!(matches!(p.integrate(&a, &Vector3::zeros(), -0.01), Err(PreintegrationError::BadTimeStep { .. })));
        assert!(matches!(p.integrate(&a, &Vector3::zeros(), 0.0), Err(PreintegrationError::BadTimeStep { .. })));
        assert!(p.integrate(&a, &Vector3::new(0.0, f64::INFINITY, 0.0), 0.01).is_err());
        assert_eq!(p, before);
        assert!(ImuNoise { gyro_sigma: f64::NAN, ..ImuNoise::default() }.validate().is_err());
        assert!(ImuNoise::default().validate().is_ok());
    }
}
