//! Factors of the sliding window: each gives a whitened residual and its analytic Jacobians
//! with respect to the tangent spaces of its variables (see [`super::values`]).
//!
//! New kinds (the visual inverse-depth reprojection factors of the second estimator issue)
//! implement [`Factor`] over the same [`Values`] and drop into [`super::solver`] unchanged.

use chiro_types::geo::EnuFrame;
use chiro_types::gnss::{EARTH_ROTATION_RATE, SPEED_OF_LIGHT};
use nalgebra::{DMatrix, DVector, Matrix3, RowVector3, SMatrix, Vector3};

use super::WindowError;
use super::values::{ClockState, Values, VarId, Variable};
use crate::preintegration::{ImuBias, ImuNoise, Matrix9, NavState, Preintegrated, Vector9};
use crate::so3;

/// A robust loss ρ(s) on the squared whitened residual norm s.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum RobustKernel {
    /// Plain least squares, ρ(s) = s.
    #[default]
    None,
    /// Huber with threshold k (in whitened units, i.e. sigmas).
    Huber(f64),
    /// Cauchy with scale c (sigmas).
    Cauchy(f64),
}

impl RobustKernel {
    /// (ρ(s), ρ′(s)).
    pub fn evaluate(&self, s: f64) -> (f64, f64) {
        match *self {
            RobustKernel::None => (s, 1.0),
            RobustKernel::Huber(k) => {
                if s <= k * k {
                    (s, 1.0)
                } else {
                    let r = s.sqrt();
                    (2.0 * k * r - k * k, k / r)
                }
            }
            RobustKernel::Cauchy(c) => {
                let c2 = c * c;
                (c2 * (1.0 + s / c2).ln(), 1.0 / (1.0 + s / c2))
            }
        }
    }
}

/// What a factor measures (for statistics and outlier rejection).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FactorKind {
    /// IMU preintegration with the bias random walk.
    Imu,
    /// Bias random walk alone.
    BiasWalk,
    /// A pseudorange.
    Pseudorange,
    /// A Doppler range rate.
    Doppler,
    /// Receiver clock random walk.
    ClockWalk,
    /// A position fix.
    Position,
    /// A prior on one variable.
    Prior,
    /// The marginalization prior.
    Marginal,
    /// A visual reprojection (inverse-depth landmark in another keyframe).
    Reprojection,
    /// A measured depth of a landmark.
    Depth,
    /// Anything else (a visual factor, say).
    Other,
}

/// A factor's whitened residual and Jacobians (one `dim × dim(key)` block per key).
#[derive(Debug, Clone, PartialEq)]
pub struct Linearization {
    /// Whitened residual.
    pub residual: DVector<f64>,
    /// Whitened Jacobians in key order.
    pub jacobians: Vec<DMatrix<f64>>,
}

/// A factor of the window.
pub trait Factor: std::fmt::Debug + Send + Sync {
    /// The variables it connects.
    fn keys(&self) -> &[VarId];
    /// Residual dimension.
    fn dim(&self) -> usize;
    /// Residual and Jacobians at `values`, whitened by the measurement's square-root information.
    fn linearize(&self, values: &Values) -> Result<Linearization, WindowError>;
    /// What it measures.
    fn kind(&self) -> FactorKind;
    /// Its robust kernel.
    fn kernel(&self) -> RobustKernel {
        RobustKernel::None
    }
    /// The factor as a marginal prior (`None` for every other kind).
    fn as_marginal(&self) -> Option<&MarginalFactor> {
        None
    }
    /// The squared whitened residual norm ‖r‖² at `values` without the Jacobians (what a
    /// Levenberg–Marquardt trial step needs). The default linearizes; cheap factors override it.
    fn residual_norm_squared(&self, values: &Values) -> Result<f64, WindowError> {
        Ok(self.linearize(values)?.residual.norm_squared())
    }
    /// The whitened residual and Jacobians written into preallocated buffers: `residual` holds
    /// [`Self::dim`] values, `jacobian` the `dim × dim(key)` blocks in key order, each
    /// column-major, one after another. The default copies [`Self::linearize`]; factors on the
    /// hot path (the reprojections) override it without heap allocation.
    fn linearize_into(&self, values: &Values, residual: &mut [f64], jacobian: &mut [f64]) -> Result<(), WindowError> {
        let l = self.linearize(values)?;
        for (d, v) in residual.iter_mut().zip(l.residual.iter()) {
            *d = *v;
        }
        let mut at = 0;
        for j in &l.jacobians {
            let n = j.len();
            if let Some(dst) = jacobian.get_mut(at..at + n) {
                dst.copy_from_slice(j.as_slice());
            }
            at += n;
        }
        Ok(())
    }
    /// The factor's normal-equation blocks at `values`: `JᵀJ` into `hessian` (`width × width`,
    /// column-major, `width` the sum of the key dims, columns in key order) and `Jᵀr` into
    /// `gradient` (`width`), of the whitened residual and Jacobians (no robust kernel); returns
    /// ‖r‖². `residual` and `jacobian` are scratch buffers as for [`Self::linearize_into`]. The
    /// default linearizes into them and multiplies; factors with structured Jacobians (the IMU
    /// factor) override it with fixed-size products.
    fn normal_into(
        &self,
        values: &Values,
        width: usize,
        scratch: (&mut [f64], &mut [f64]),
        hessian: &mut [f64],
        gradient: &mut [f64],
    ) -> Result<f64, WindowError> {
        let m = self.dim();
        let (residual, jacobian) = scratch;
        let (Some(r), Some(j), Some(h), Some(g)) = (
            residual.get_mut(..m),
            jacobian.get_mut(..m * width),
            hessian.get_mut(..width * width),
            gradient.get_mut(..width),
        ) else {
            return Err(WindowError::BadCovariance { factor: "normal equations (buffer size)" });
        };
        self.linearize_into(values, r, j)?;
        // Small dots on the lower triangle, mirrored; all-zero columns (a reprojection does not
        // depend on velocity) are skipped.
        let col = |c: usize| &j[c * m..(c + 1) * m];
        let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
        h.fill(0.0);
        for c in 0..width {
            let cc = col(c);
            g[c] = dot(cc, r);
            if cc.iter().all(|x| *x == 0.0) {
                continue;
            }
            for rr in c..width {
                let v = dot(col(rr), cc);
                h[c * width + rr] = v;
                h[rr * width + c] = v;
            }
        }
        Ok(r.iter().map(|x| x * x).sum())
    }
    /// Called before each solver iteration with the current estimate (IMU factors re-integrate
    /// here when the bias estimate has moved too far). Returns `true` when the factor changed.
    fn update(&mut self, _values: &Values) -> bool {
        false
    }
}

/// `L⁻¹` for `Σ = L Lᵀ`: multiplying a residual by it whitens it.
pub fn whitener(cov: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    let n = cov.nrows();
    let chol = cov.clone().cholesky()?;
    chol.l().solve_lower_triangular(&DMatrix::identity(n, n))
}

/// `a·b` by plain loops: for the small blocks of the window this beats a general GEMM call
/// (and keeps debug builds fast, where the GEMM crate is not optimized).
pub fn mul(a: &DMatrix<f64>, b: &DMatrix<f64>) -> DMatrix<f64> {
    let (n, k, m) = (a.nrows(), a.ncols(), b.ncols());
    let mut out = DMatrix::<f64>::zeros(n, m);
    for c in 0..m {
        for l in 0..k {
            let blc = b[(l, c)];
            if blc == 0.0 {
                continue;
            }
            for r in 0..n {
                out[(r, c)] += a[(r, l)] * blc;
            }
        }
    }
    out
}

/// `aᵀ·b` by plain loops.
pub fn mul_tn(a: &DMatrix<f64>, b: &DMatrix<f64>) -> DMatrix<f64> {
    let (k, n, m) = (a.nrows(), a.ncols(), b.ncols());
    DMatrix::from_fn(n, m, |r, c| (0..k).map(|l| a[(l, r)] * b[(l, c)]).sum())
}

fn missing(id: VarId, what: &'static str) -> WindowError {
    WindowError::MissingVariable { id: id.0, what }
}

fn nav_of(values: &Values, id: VarId) -> Result<&NavState, WindowError> {
    values.nav(id).ok_or_else(|| missing(id, "navigation state"))
}
fn bias_of(values: &Values, id: VarId) -> Result<&ImuBias, WindowError> {
    values.bias(id).ok_or_else(|| missing(id, "IMU bias"))
}
fn clock_of(values: &Values, id: VarId) -> Result<&ClockState, WindowError> {
    values.clock(id).ok_or_else(|| missing(id, "receiver clock"))
}
fn scalar_of(values: &Values, id: VarId) -> Result<f64, WindowError> {
    values.scalar(id).ok_or_else(|| missing(id, "yaw or scalar"))
}

fn put(m: &mut DMatrix<f64>, r: usize, c: usize, b: &Matrix3<f64>) {
    m.view_mut((r, c), (3, 3)).copy_from(b);
}

/// The IMU factor between keyframes i and j (15-dim): the preintegration residual (eq. 45 of
/// Forster et al., with first-order bias correction) and the bias random walk `b_j − b_i`.
/// Keys: (nav_i, bias_i, nav_j, bias_j).
#[derive(Debug, Clone)]
pub struct ImuFactor {
    keys: [VarId; 4],
    preintegrated: Preintegrated,
    noise: ImuNoise,
    gravity: Vector3<f64>,
    /// The square-root information is block diagonal: `L⁻¹` of the 9×9 preintegration
    /// covariance (lower triangular), and one weight per bias-walk axis.
    whiten: Whitener,
    /// Re-integrate when the gyro bias estimate moves more than this from the linearization
    /// bias, rad/s.
    pub max_gyro_bias_change: f64,
    /// Re-integrate when the accel bias estimate moves more than this, m/s².
    pub max_accel_bias_change: f64,
    reintegrations: usize,
    bias_walk_sigmas: Option<[f64; 2]>,
}

impl ImuFactor {
    /// A factor from a preintegration; `gravity` in the odometry frame (e.g. (0, 0, −9.81)).
    pub fn new(
        nav_i: VarId,
        bias_i: VarId,
        nav_j: VarId,
        bias_j: VarId,
        preintegrated: Preintegrated,
        noise: ImuNoise,
        gravity: Vector3<f64>,
    ) -> Result<Self, WindowError> {
        let whiten = Self::whitener_for(&preintegrated, &noise, None)?;
        Ok(ImuFactor {
            keys: [nav_i, bias_i, nav_j, bias_j],
            preintegrated,
            noise,
            gravity,
            whiten,
            max_gyro_bias_change: 1e-2,
            max_accel_bias_change: 0.2,
            reintegrations: 0,
            bias_walk_sigmas: None,
        })
    }

    /// Replaces the bias random walk's `σ·√dt` by explicit standard deviations of the change
    /// over this interval (accel m/s², gyro rad/s), as GTSAM's KITTI example sets them.
    pub fn with_bias_walk_sigmas(mut self, accel_sigma: f64, gyro_sigma: f64) -> Result<Self, WindowError> {
        if !(accel_sigma > 0.0 && gyro_sigma > 0.0 && accel_sigma.is_finite() && gyro_sigma.is_finite()) {
            return Err(WindowError::BadCovariance { factor: "IMU bias walk" });
        }
        self.bias_walk_sigmas = Some([accel_sigma, gyro_sigma]);
        self.whiten = Self::whitener_for(&self.preintegrated, &self.noise, self.bias_walk_sigmas)?;
        Ok(self)
    }

    fn whitener_for(
        p: &Preintegrated,
        noise: &ImuNoise,
        bias_walk_sigmas: Option<[f64; 2]>,
    ) -> Result<Whitener, WindowError> {
        let bad = || WindowError::BadCovariance { factor: "IMU" };
        // A tiny floor keeps noise-free (zero-covariance) setups factorizable.
        let cov = p.covariance() + Matrix9::from_diagonal_element(1e-18);
        let l = cov.cholesky().ok_or_else(bad)?.l();
        let nav = l.solve_lower_triangular(&Matrix9::identity()).ok_or_else(bad)?;
        let dt = p.dt_s();
        let [va, vg] = match bias_walk_sigmas {
            Some([a, g]) => [a * a, g * g],
            None => [noise.accel_bias_sigma.powi(2) * dt, noise.gyro_bias_sigma.powi(2) * dt],
        };
        let (wa, wg) = (1.0 / (va + 1e-18).sqrt(), 1.0 / (vg + 1e-18).sqrt());
        let bias = [wa, wa, wa, wg, wg, wg];
        if !(nav.iter().all(|v| v.is_finite()) && bias.iter().all(|v| v.is_finite())) {
            return Err(bad());
        }
        Ok(Whitener { nav, bias })
    }

    /// The unwhitened residual (preintegration, then bias walk).
    fn raw_residual(&self, values: &Values) -> Result<(Vector9, [f64; 6]), WindowError> {
        let [ni, bi, nj, bj] = self.keys;
        let (xi, xj) = (nav_of(values, ni)?, nav_of(values, nj)?);
        let (b_i, b_j) = (bias_of(values, bi)?, bias_of(values, bj)?);
        let r = self.preintegrated.residual_only(xi, xj, b_i, &self.gravity);
        let (da, dg) = (b_j.accel - b_i.accel, b_j.gyro - b_i.gyro);
        Ok((r, [da.x, da.y, da.z, dg.x, dg.y, dg.z]))
    }

    /// The preintegrated measurement.
    pub fn preintegrated(&self) -> &Preintegrated {
        &self.preintegrated
    }
    /// How often it has re-integrated.
    pub fn reintegrations(&self) -> usize {
        self.reintegrations
    }
}

impl Factor for ImuFactor {
    fn keys(&self) -> &[VarId] {
        &self.keys
    }
    fn dim(&self) -> usize {
        15
    }
    fn kind(&self) -> FactorKind {
        FactorKind::Imu
    }
    fn update(&mut self, values: &Values) -> bool {
        if let Some(b) = values.bias(self.keys[1])
            && self.preintegrated.needs_reintegration(b, self.max_gyro_bias_change, self.max_accel_bias_change)
        {
            self.preintegrated.reintegrate(*b);
            if let Ok(w) = Self::whitener_for(&self.preintegrated, &self.noise, self.bias_walk_sigmas) {
                self.whiten = w;
            }
            self.reintegrations += 1;
            return true;
        }
        false
    }
    fn residual_norm_squared(&self, values: &Values) -> Result<f64, WindowError> {
        let (r, rb) = self.raw_residual(values)?;
        let w = &self.whiten;
        Ok((w.nav * r).norm_squared() + rb.iter().zip(&w.bias).map(|(x, s)| (x * s).powi(2)).sum::<f64>())
    }
    /// Blocks (15×9, 15×6, 15×9, 15×6), column-major one after another: 450 values.
    fn linearize_into(&self, values: &Values, residual: &mut [f64], jacobian: &mut [f64]) -> Result<(), WindowError> {
        let [ni, bi, nj, bj] = self.keys;
        let (xi, xj) = (nav_of(values, ni)?, nav_of(values, nj)?);
        let (b_i, b_j) = (bias_of(values, bi)?, bias_of(values, bj)?);
        let res = self.preintegrated.residual(xi, xj, b_i, &self.gravity);
        let (Some(residual), Some(jacobian)) = (residual.get_mut(..15), jacobian.get_mut(..450)) else {
            return Err(WindowError::BadCovariance { factor: "IMU (buffer size)" });
        };
        let w = &self.whiten;
        let r9 = w.nav * res.residual;
        residual[..9].copy_from_slice(r9.as_slice());
        let (da, dg) = (b_j.accel - b_i.accel, b_j.gyro - b_i.gyro);
        for (k, v) in [da.x, da.y, da.z, dg.x, dg.y, dg.z].into_iter().enumerate() {
            residual[9 + k] = v * w.bias[k];
        }
        // The preintegration rows depend on (nav_i, bias_i, nav_j): 24 columns.
        let mut j9 = SMatrix::<f64, 9, 24>::zeros();
        for (k, b) in res.d_state[..3].iter().chain(&res.d_bias).chain(&res.d_state[3..]).enumerate() {
            j9.fixed_view_mut::<9, 3>(0, 3 * k).copy_from(b);
        }
        let wj = w.nav * j9;
        jacobian.fill(0.0);
        // Global column c (0..30) of the 15-row Jacobian starts at 15·c.
        for c in 0..24 {
            jacobian[15 * c..15 * c + 9].copy_from_slice(wj.column(c).as_slice());
        }
        for k in 0..6 {
            jacobian[15 * (9 + k) + 9 + k] = -w.bias[k];
            jacobian[15 * (24 + k) + 9 + k] = w.bias[k];
        }
        Ok(())
    }
    /// `JᵀJ` from the 9×24 whitened preintegration block (fixed size) plus the bias walk's
    /// diagonal terms; the zero blocks of the 15×30 Jacobian are never multiplied.
    fn normal_into(
        &self,
        values: &Values,
        width: usize,
        _scratch: (&mut [f64], &mut [f64]),
        hessian: &mut [f64],
        gradient: &mut [f64],
    ) -> Result<f64, WindowError> {
        let (Some(h), Some(g)) = (hessian.get_mut(..900), gradient.get_mut(..30)) else {
            return Err(WindowError::BadCovariance { factor: "IMU (buffer size)" });
        };
        if width != 30 {
            return Err(WindowError::BadCovariance { factor: "IMU (width)" });
        }
        let [ni, bi, nj, bj] = self.keys;
        let (xi, xj) = (nav_of(values, ni)?, nav_of(values, nj)?);
        let (b_i, b_j) = (bias_of(values, bi)?, bias_of(values, bj)?);
        let res = self.preintegrated.residual(xi, xj, b_i, &self.gravity);
        let w = &self.whiten;
        let r9 = w.nav * res.residual;
        let mut j9 = SMatrix::<f64, 9, 24>::zeros();
        for (k, b) in res.d_state[..3].iter().chain(&res.d_bias).chain(&res.d_state[3..]).enumerate() {
            j9.fixed_view_mut::<9, 3>(0, 3 * k).copy_from(b);
        }
        let wj = w.nav * j9;
        let h24 = wj.transpose() * wj;
        let g24 = wj.transpose() * r9;
        h.fill(0.0);
        for c in 0..24 {
            h[30 * c..30 * c + 24].copy_from_slice(h24.column(c).as_slice());
        }
        g[..24].copy_from_slice(g24.as_slice());
        g[24..].fill(0.0);
        let (da, dg) = (b_j.accel - b_i.accel, b_j.gyro - b_i.gyro);
        let mut s2 = r9.norm_squared();
        for (k, d) in [da.x, da.y, da.z, dg.x, dg.y, dg.z].into_iter().enumerate() {
            let wk = w.bias[k];
            let (a, b) = (9 + k, 24 + k);
            let w2 = wk * wk;
            h[30 * a + a] += w2;
            h[30 * b + b] += w2;
            h[30 * a + b] -= w2;
            h[30 * b + a] -= w2;
            let rk = wk * d;
            g[a] -= wk * rk;
            g[b] += wk * rk;
            s2 += rk * rk;
        }
        Ok(s2)
    }
    fn linearize(&self, values: &Values) -> Result<Linearization, WindowError> {
        let (mut r, mut j) = ([0.0; 15], [0.0; 450]);
        self.linearize_into(values, &mut r, &mut j)?;
        let (a, b, c) = (15 * 9, 15 * 15, 15 * 24);
        Ok(Linearization {
            residual: DVector::from_column_slice(&r),
            jacobians: vec![
                DMatrix::from_column_slice(15, 9, &j[..a]),
                DMatrix::from_column_slice(15, 6, &j[a..b]),
                DMatrix::from_column_slice(15, 9, &j[b..c]),
                DMatrix::from_column_slice(15, 6, &j[c..]),
            ],
        })
    }
}

/// The IMU factor's square-root information.
#[derive(Debug, Clone)]
struct Whitener {
    nav: Matrix9,
    bias: [f64; 6],
}

/// The bias random walk alone (GTSAM's `BetweenFactor<ConstantBias>` with a zero mean):
/// `b_j − b_i` with standard deviations per axis. Keys: (bias_i, bias_j).
#[derive(Debug, Clone)]
pub struct BiasWalkFactor {
    keys: [VarId; 2],
    inv_sigma: [f64; 6],
}

impl BiasWalkFactor {
    /// Standard deviations of the change: accel (m/s²) and gyro (rad/s).
    pub fn new(bias_i: VarId, bias_j: VarId, accel_sigma: f64, gyro_sigma: f64) -> Result<Self, WindowError> {
        if !(accel_sigma > 0.0 && gyro_sigma > 0.0 && accel_sigma.is_finite() && gyro_sigma.is_finite()) {
            return Err(WindowError::BadCovariance { factor: "bias walk" });
        }
        let (a, g) = (1.0 / accel_sigma, 1.0 / gyro_sigma);
        Ok(BiasWalkFactor { keys: [bias_i, bias_j], inv_sigma: [a, a, a, g, g, g] })
    }
}

impl Factor for BiasWalkFactor {
    fn keys(&self) -> &[VarId] {
        &self.keys
    }
    fn dim(&self) -> usize {
        6
    }
    fn kind(&self) -> FactorKind {
        FactorKind::BiasWalk
    }
    fn linearize(&self, values: &Values) -> Result<Linearization, WindowError> {
        let (bi, bj) = (bias_of(values, self.keys[0])?, bias_of(values, self.keys[1])?);
        let d = [bj.accel - bi.accel, bj.gyro - bi.gyro];
        let r = DVector::from_fn(6, |k, _| d[k / 3][k % 3] * self.inv_sigma[k]);
        let w = DMatrix::from_diagonal(&DVector::from_row_slice(&self.inv_sigma));
        Ok(Linearization { residual: r, jacobians: vec![-&w, w] })
    }
}

/// Receiver clock random walk between two epochs: white noise on the drift (`q_drift`,
/// m²/s³) and on the bias (`q_bias`, m²/s), integrated over `dt_s`. Keys: (clock_i, clock_j).
#[derive(Debug, Clone)]
pub struct ClockWalkFactor {
    keys: [VarId; 2],
    dt_s: f64,
    whiten: SMatrix<f64, 2, 2>,
}

impl ClockWalkFactor {
    /// A clock random walk over `dt_s`.
    pub fn new(clock_i: VarId, clock_j: VarId, dt_s: f64, q_bias: f64, q_drift: f64) -> Result<Self, WindowError> {
        let bad = WindowError::BadCovariance { factor: "clock walk" };
        if !(dt_s.is_finite() && dt_s > 0.0 && q_bias >= 0.0 && q_drift >= 0.0) {
            return Err(bad);
        }
        let cov = SMatrix::<f64, 2, 2>::new(
            q_bias * dt_s + q_drift * dt_s.powi(3) / 3.0 + 1e-12,
            q_drift * dt_s * dt_s / 2.0,
            q_drift * dt_s * dt_s / 2.0,
            q_drift * dt_s + 1e-12,
        );
        let l = cov.cholesky().ok_or(bad)?.l();
        let whiten = l.try_inverse().ok_or(WindowError::BadCovariance { factor: "clock walk" })?;
        Ok(ClockWalkFactor { keys: [clock_i, clock_j], dt_s, whiten })
    }
}

impl Factor for ClockWalkFactor {
    fn keys(&self) -> &[VarId] {
        &self.keys
    }
    fn dim(&self) -> usize {
        2
    }
    fn kind(&self) -> FactorKind {
        FactorKind::ClockWalk
    }
    fn linearize(&self, values: &Values) -> Result<Linearization, WindowError> {
        let (ci, cj) = (clock_of(values, self.keys[0])?, clock_of(values, self.keys[1])?);
        let r = nalgebra::Vector2::new(cj.bias_m - ci.bias_m - ci.drift_mps * self.dt_s, cj.drift_mps - ci.drift_mps);
        let ji = SMatrix::<f64, 2, 2>::new(-1.0, -self.dt_s, 0.0, -1.0);
        let w = self.whiten;
        let to_d = |m: SMatrix<f64, 2, 2>| DMatrix::from_column_slice(2, 2, m.as_slice());
        Ok(Linearization {
            residual: DVector::from_column_slice((w * r).as_slice()),
            jacobians: vec![to_d(w * ji), to_d(w)],
        })
    }
}

/// A position fix of the antenna in the odometry frame (the KITTI example's GPS factor,
/// GTSAM's `GPSFactor`). Keys: (nav).
#[derive(Debug, Clone)]
pub struct PositionFactor {
    keys: [VarId; 1],
    measured: Vector3<f64>,
    lever_arm_body_m: Vector3<f64>,
    inv_sigma_m: Vector3<f64>,
    kernel: RobustKernel,
}

impl PositionFactor {
    /// A fix `measured` (m) with per-axis standard deviations `sigma_m`; the antenna sits at
    /// `lever_arm_body_m` in the body frame.
    pub fn new(
        nav: VarId,
        measured: Vector3<f64>,
        sigma_m: Vector3<f64>,
        lever_arm_body_m: Vector3<f64>,
        kernel: RobustKernel,
    ) -> Result<Self, WindowError> {
        if !(sigma_m.iter().all(|s| *s > 0.0 && s.is_finite()) && measured.iter().all(|m| m.is_finite())) {
            return Err(WindowError::BadCovariance { factor: "position" });
        }
        Ok(PositionFactor { keys: [nav], measured, lever_arm_body_m, inv_sigma_m: sigma_m.map(|s| 1.0 / s), kernel })
    }
}

impl Factor for PositionFactor {
    fn keys(&self) -> &[VarId] {
        &self.keys
    }
    fn dim(&self) -> usize {
        3
    }
    fn kind(&self) -> FactorKind {
        FactorKind::Position
    }
    fn kernel(&self) -> RobustKernel {
        self.kernel
    }
    fn linearize(&self, values: &Values) -> Result<Linearization, WindowError> {
        let x = nav_of(values, self.keys[0])?;
        let w = Matrix3::from_diagonal(&self.inv_sigma_m);
        let r = w * (x.position + x.rotation * self.lever_arm_body_m - self.measured);
        let mut j = DMatrix::<f64>::zeros(3, 9);
        put(&mut j, 0, 0, &(w * -(x.rotation.matrix() * so3::hat(&self.lever_arm_body_m))));
        put(&mut j, 0, 6, &w);
        Ok(Linearization { residual: DVector::from_column_slice(r.as_slice()), jacobians: vec![j] })
    }
}

/// Where the odometry frame sits on the earth: an ENU anchor, and the antenna's lever arm.
/// A point `p` of the odometry frame is `anchor ⊕ Rz(ψ)·p` in ECEF.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GnssGeometry {
    /// The world (ENU) frame.
    pub anchor: EnuFrame,
    /// Antenna position in the body frame, m.
    pub lever_arm_body_m: Vector3<f64>,
}

fn rz(psi: f64) -> (Matrix3<f64>, Matrix3<f64>) {
    let (s, c) = psi.sin_cos();
    (Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0), Matrix3::new(-s, -c, 0.0, c, -s, 0.0, 0.0, 0.0, 0.0))
}

/// The antenna in ECEF and the Jacobians of that point with respect to (δφ, δp, ψ).
struct AntennaEcef {
    position: Vector3<f64>,
    velocity: Vector3<f64>,
    ecef_from_odom: Matrix3<f64>,
    d_pos_d_phi: Matrix3<f64>,
    d_pos_d_psi: Vector3<f64>,
    d_vel_d_psi: Vector3<f64>,
}

impl GnssGeometry {
    fn antenna(&self, x: &NavState, psi: f64) -> AntennaEcef {
        let (rz, drz) = rz(psi);
        let ecef_from_enu = self.anchor.enu_from_ecef().transpose();
        let ecef_from_odom = ecef_from_enu * rz;
        let p_odom = x.position + x.rotation * self.lever_arm_body_m;
        AntennaEcef {
            position: self.anchor.origin_ecef() + ecef_from_odom * p_odom,
            velocity: ecef_from_odom * x.velocity,
            ecef_from_odom,
            d_pos_d_phi: -(ecef_from_odom * x.rotation.matrix() * so3::hat(&self.lever_arm_body_m)),
            d_pos_d_psi: ecef_from_enu * drz * p_odom,
            d_vel_d_psi: ecef_from_enu * drz * x.velocity,
        }
    }

    /// The antenna's ECEF position for a navigation state and yaw.
    pub fn antenna_ecef(&self, x: &NavState, psi: f64) -> Vector3<f64> {
        self.antenna(x, psi).position
    }
}

/// One satellite's part of a GNSS measurement model, fixed while the window solves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SatelliteTerms {
    /// ECEF position at transmission, m.
    pub position: Vector3<f64>,
    /// ECEF velocity, m/s.
    pub velocity: Vector3<f64>,
    /// `c·(dts − TGD)`: the satellite clock as the pseudorange sees it, m.
    pub clock_m: f64,
    /// `c·ḋts`, m/s.
    pub clock_drift_mps: f64,
    /// Ionosphere + troposphere delay along the path, m.
    pub atmosphere_m: f64,
}

const OMEGA_OVER_C: f64 = EARTH_ROTATION_RATE / SPEED_OF_LIGHT;

/// A pseudorange (tightly coupled: one factor per satellite, no minimum count).
/// Keys: (nav, clock, yaw). Model `|s − r| + Sagnac + δt − c·dts + I + T`.
#[derive(Debug, Clone)]
pub struct PseudorangeFactor {
    keys: [VarId; 3],
    geometry: GnssGeometry,
    satellite: SatelliteTerms,
    measured_m: f64,
    inv_sigma_m: f64,
    kernel: RobustKernel,
}

impl PseudorangeFactor {
    /// A pseudorange `measured_m` with standard deviation `sigma_m`.
    pub fn new(
        keys: [VarId; 3],
        geometry: GnssGeometry,
        satellite: SatelliteTerms,
        measured_m: f64,
        sigma_m: f64,
        kernel: RobustKernel,
    ) -> Result<Self, WindowError> {
        if !(sigma_m > 0.0 && sigma_m.is_finite() && measured_m.is_finite()) {
            return Err(WindowError::BadCovariance { factor: "pseudorange" });
        }
        Ok(PseudorangeFactor { keys, geometry, satellite, measured_m, inv_sigma_m: 1.0 / sigma_m, kernel })
    }

    /// The modelled pseudorange, m.
    pub fn predicted_m(&self, x: &NavState, clock: &ClockState, psi: f64) -> f64 {
        let a = self.geometry.antenna(x, psi);
        let s = &self.satellite;
        (s.position - a.position).norm()
            + OMEGA_OVER_C * (s.position.x * a.position.y - s.position.y * a.position.x)
            + clock.bias_m
            - s.clock_m
            + s.atmosphere_m
    }
}

impl Factor for PseudorangeFactor {
    fn keys(&self) -> &[VarId] {
        &self.keys
    }
    fn dim(&self) -> usize {
        1
    }
    fn kind(&self) -> FactorKind {
        FactorKind::Pseudorange
    }
    fn kernel(&self) -> RobustKernel {
        self.kernel
    }
    fn linearize(&self, values: &Values) -> Result<Linearization, WindowError> {
        let x = nav_of(values, self.keys[0])?;
        let clock = clock_of(values, self.keys[1])?;
        let psi = scalar_of(values, self.keys[2])?;
        let a = self.geometry.antenna(x, psi);
        let s = &self.satellite;
        let d = s.position - a.position;
        let u = d / d.norm();
        let model = self.predicted_m(x, clock, psi);
        // ∂model/∂r (row).
        let g = -u.transpose() + RowVector3::new(-s.position.y, s.position.x, 0.0) * OMEGA_OVER_C;
        let k = -self.inv_sigma_m;
        let mut j_nav = DMatrix::<f64>::zeros(1, 9);
        j_nav.view_mut((0, 0), (1, 3)).copy_from(&(g * a.d_pos_d_phi * k));
        j_nav.view_mut((0, 6), (1, 3)).copy_from(&(g * a.ecef_from_odom * k));
        let j_clock = DMatrix::from_row_slice(1, 2, &[k, 0.0]);
        let j_yaw = DMatrix::from_element(1, 1, (g * a.d_pos_d_psi)[0] * k);
        Ok(Linearization {
            residual: DVector::from_element(1, (self.measured_m - model) * self.inv_sigma_m),
            jacobians: vec![j_nav, j_clock, j_yaw],
        })
    }
}

/// A Doppler measurement as a range rate `−λ·D` (m/s). Keys: (nav, clock, yaw). The lever
/// arm's rotation-induced velocity is neglected.
#[derive(Debug, Clone)]
pub struct DopplerFactor {
    keys: [VarId; 3],
    geometry: GnssGeometry,
    satellite: SatelliteTerms,
    measured_mps: f64,
    inv_sigma_mps: f64,
    kernel: RobustKernel,
}

impl DopplerFactor {
    /// A range rate `measured_mps` (= −wavelength × Doppler in Hz) with standard deviation
    /// `sigma_mps`.
    pub fn new(
        keys: [VarId; 3],
        geometry: GnssGeometry,
        satellite: SatelliteTerms,
        measured_mps: f64,
        sigma_mps: f64,
        kernel: RobustKernel,
    ) -> Result<Self, WindowError> {
        if !(sigma_mps > 0.0 && sigma_mps.is_finite() && measured_mps.is_finite()) {
            return Err(WindowError::BadCovariance { factor: "Doppler" });
        }
        Ok(DopplerFactor { keys, geometry, satellite, measured_mps, inv_sigma_mps: 1.0 / sigma_mps, kernel })
    }

    /// The modelled range rate, m/s.
    pub fn predicted_mps(&self, x: &NavState, clock: &ClockState, psi: f64) -> f64 {
        let a = self.geometry.antenna(x, psi);
        Self::model(&self.satellite, &a.position, &a.velocity) + clock.drift_mps
    }

    fn model(s: &SatelliteTerms, r: &Vector3<f64>, v: &Vector3<f64>) -> f64 {
        let d = s.position - r;
        let u = d / d.norm();
        (s.velocity - v).dot(&u)
            + OMEGA_OVER_C * (s.velocity.y * r.x + s.position.y * v.x - s.velocity.x * r.y - s.position.x * v.y)
            - s.clock_drift_mps
    }
}

impl Factor for DopplerFactor {
    fn keys(&self) -> &[VarId] {
        &self.keys
    }
    fn dim(&self) -> usize {
        1
    }
    fn kind(&self) -> FactorKind {
        FactorKind::Doppler
    }
    fn kernel(&self) -> RobustKernel {
        self.kernel
    }
    fn linearize(&self, values: &Values) -> Result<Linearization, WindowError> {
        let x = nav_of(values, self.keys[0])?;
        let clock = clock_of(values, self.keys[1])?;
        let psi = scalar_of(values, self.keys[2])?;
        let a = self.geometry.antenna(x, psi);
        let s = &self.satellite;
        let d = s.position - a.position;
        let range = d.norm();
        let u = d / range;
        let rel = s.velocity - a.velocity;
        let model = Self::model(s, &a.position, &a.velocity) + clock.drift_mps;
        // ∂u/∂r = −(I − u uᵀ)/range.
        let du_dr = -(Matrix3::identity() - u * u.transpose()) / range;
        let g_r = rel.transpose() * du_dr + RowVector3::new(s.velocity.y, -s.velocity.x, 0.0) * OMEGA_OVER_C;
        let g_v = -u.transpose() + RowVector3::new(s.position.y, -s.position.x, 0.0) * OMEGA_OVER_C;
        let k = -self.inv_sigma_mps;
        let mut j_nav = DMatrix::<f64>::zeros(1, 9);
        j_nav.view_mut((0, 0), (1, 3)).copy_from(&(g_r * a.d_pos_d_phi * k));
        j_nav.view_mut((0, 3), (1, 3)).copy_from(&(g_v * a.ecef_from_odom * k));
        j_nav.view_mut((0, 6), (1, 3)).copy_from(&(g_r * a.ecef_from_odom * k));
        let j_clock = DMatrix::from_row_slice(1, 2, &[0.0, k]);
        let j_yaw = DMatrix::from_element(1, 1, ((g_r * a.d_pos_d_psi)[0] + (g_v * a.d_vel_d_psi)[0]) * k);
        Ok(Linearization {
            residual: DVector::from_element(1, (self.measured_mps - model) * self.inv_sigma_mps),
            jacobians: vec![j_nav, j_clock, j_yaw],
        })
    }
}

/// A prior on one variable: `U·(x ⊟ x₀)` with square-root information `U`.
#[derive(Debug, Clone)]
pub struct PriorFactor {
    keys: [VarId; 1],
    prior: Variable,
    sqrt_info: DMatrix<f64>,
}

impl PriorFactor {
    /// A prior with per-coordinate standard deviations (in the variable's tangent order). An
    /// infinite sigma leaves that coordinate free.
    pub fn new(id: VarId, prior: Variable, sigmas: &[f64]) -> Result<Self, WindowError> {
        let n = prior.dim();
        if sigmas.len() != n || sigmas.iter().any(|s| s.is_nan() || *s <= 0.0) {
            return Err(WindowError::BadCovariance { factor: "prior" });
        }
        let sqrt_info = DMatrix::from_diagonal(&DVector::from_iterator(n, sigmas.iter().map(|s| 1.0 / s)));
        Ok(PriorFactor { keys: [id], prior, sqrt_info })
    }
}

impl Factor for PriorFactor {
    fn keys(&self) -> &[VarId] {
        &self.keys
    }
    fn dim(&self) -> usize {
        self.prior.dim()
    }
    fn kind(&self) -> FactorKind {
        FactorKind::Prior
    }
    fn linearize(&self, values: &Values) -> Result<Linearization, WindowError> {
        let id = self.keys[0];
        let x = values.get(id).ok_or_else(|| missing(id, "prior's variable"))?;
        let d = x.local(&self.prior).ok_or(WindowError::WrongKind { id: id.0 })?;
        let n = d.len();
        let mut j = DMatrix::<f64>::identity(n, n);
        if let Variable::Nav(_) | Variable::Pose { .. } = x {
            let phi = Vector3::new(d[0], d[1], d[2]);
            put(&mut j, 0, 0, &so3::right_jacobian_inverse(&phi));
        }
        Ok(Linearization { residual: &self.sqrt_info * d, jacobians: vec![&self.sqrt_info * j] })
    }
}

/// The marginalization prior of Eq. 2, `r_p + J_p·(χ ⊟ χ_lin)`: the Schur complement of the
/// marginalized variables, factored as `J_pᵀJ_p = H*`, `J_pᵀ r_p = g*`. Its Jacobian stays the
/// one at the linearization point χ_lin (first-estimate Jacobians).
#[derive(Debug, Clone)]
pub struct MarginalFactor {
    keys: Vec<VarId>,
    linearization_point: Vec<Variable>,
    offsets: Vec<usize>,
    jacobian: DMatrix<f64>,
    residual0: DVector<f64>,
}

impl MarginalFactor {
    /// From the variables kept, their values at linearization, `J_p` and `r_p`.
    pub fn new(
        keys: Vec<VarId>,
        linearization_point: Vec<Variable>,
        jacobian: DMatrix<f64>,
        residual0: DVector<f64>,
    ) -> Result<Self, WindowError> {
        let mut offsets = Vec::with_capacity(keys.len());
        let mut n = 0;
        for v in &linearization_point {
            offsets.push(n);
            n += v.dim();
        }
        if keys.len() != linearization_point.len() || jacobian.ncols() != n || jacobian.nrows() != residual0.len() {
            return Err(WindowError::BadCovariance { factor: "marginal" });
        }
        Ok(MarginalFactor { keys, linearization_point, offsets, jacobian, residual0 })
    }
    /// The linearization point of each key.
    pub fn linearization_point(&self) -> &[Variable] {
        &self.linearization_point
    }

    /// The same prior with `σ²·G·Gᵀ` added to its covariance, `G` (one column per direction,
    /// rows in the order of the keys' tangent spaces) spanning directions along which the prior
    /// should know less (a gauge it fixed arbitrarily). In information form (Woodbury):
    /// `Λ' = Jᵀ·W·J` with `W = I − A·(AᵀA + I/σ²)⁻¹·Aᵀ`, `A = J·G`; the new factor is
    /// `W^½·(r₀ + J·δ)`, so its mean is unchanged. The linearization point stays.
    pub fn with_covariance_along(&self, directions: &DMatrix<f64>, sigma: f64) -> Result<Self, WindowError> {
        let n = self.jacobian.ncols();
        if directions.nrows() != n || !(sigma.is_finite() && sigma > 0.0) {
            return Err(WindowError::BadCovariance { factor: "marginal (inflated)" });
        }
        let d = directions.ncols();
        let a = &self.jacobian * directions;
        let inner = a.transpose() * &a + DMatrix::<f64>::identity(d, d) / (sigma * sigma);
        let inv = inner.cholesky().ok_or(WindowError::BadCovariance { factor: "marginal (inflated)" })?.inverse();
        let rows = self.jacobian.nrows();
        let w = DMatrix::<f64>::identity(rows, rows) - &a * inv * a.transpose();
        let w = (&w + w.transpose()) * 0.5;
        let eig = w.symmetric_eigen();
        let sqrt_l = eig.eigenvalues.map(|l| l.max(0.0).sqrt());
        // W^½ = V·diag(√l)·Vᵀ (symmetric square root).
        let half = &eig.eigenvectors * DMatrix::from_diagonal(&sqrt_l) * eig.eigenvectors.transpose();
        MarginalFactor::new(
            self.keys.clone(),
            self.linearization_point.clone(),
            &half * &self.jacobian,
            &half * &self.residual0,
        )
    }
}

impl Factor for MarginalFactor {
    fn keys(&self) -> &[VarId] {
        &self.keys
    }
    fn dim(&self) -> usize {
        self.residual0.len()
    }
    fn kind(&self) -> FactorKind {
        FactorKind::Marginal
    }
    fn as_marginal(&self) -> Option<&MarginalFactor> {
        Some(self)
    }
    fn linearize(&self, values: &Values) -> Result<Linearization, WindowError> {
        let n = self.jacobian.ncols();
        let mut dx = DVector::<f64>::zeros(n);
        for ((id, lin), off) in self.keys.iter().zip(&self.linearization_point).zip(&self.offsets) {
            let x = values.get(*id).ok_or_else(|| missing(*id, "marginal prior's variable"))?;
            let d = x.local(lin).ok_or(WindowError::WrongKind { id: id.0 })?;
            dx.rows_mut(*off, d.len()).copy_from(&d);
        }
        let residual = &self.residual0 + &self.jacobian * dx;
        let jacobians = self
            .linearization_point
            .iter()
            .zip(&self.offsets)
            .map(|(v, off)| self.jacobian.columns(*off, v.dim()).into_owned())
            .collect();
        Ok(Linearization { residual, jacobians })
    }
}
