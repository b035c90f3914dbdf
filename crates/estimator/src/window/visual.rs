//! Visual factors of the window (paper section 3, Eq. 1: the inverse depths λ of the state).
//!
//! Each feature is anchored in the first keyframe that saw it, with its undistorted,
//! normalized bearing `u_i = (x_i, y_i, 1)` there and an inverse depth λ (1/m, along the
//! camera's optical z axis): the point is `p_ci = u_i / λ` in the anchor camera. Every later
//! observation `z_j` (normalized image plane) gives a [`ReprojectionFactor`]:
//!
//! ```text
//! p_w  = R_i (R_bc p_ci + t_bc) + p_i            (anchor camera → body i → odometry frame)
//! p_cj = R_bcᵀ (R_jᵀ (p_w − p_j) − t_bc)         (→ body j → camera j)
//! r    = (p_cj.x / p_cj.z, p_cj.y / p_cj.z) − z_j   (normalized image plane, whitened by f/σ_px)
//! ```
//!
//! with analytic Jacobians with respect to the anchor and observing keyframes' navigation
//! states, λ, optionally the extrinsic `T_bc = body_from_camera` ([`Variable::Pose`]) and the
//! camera–IMU time offset `t_d` (VINS-Mono: each bearing is moved along its image velocity,
//! `u − t_d·u̇`). A [`DepthFactor`] turns an RGB-D depth of the anchor observation into a prior
//! on λ with a depth-dependent σ, which gives metric scale without an IMU.

use nalgebra::{DMatrix, DVector, Matrix2x3, Matrix3, Rotation3, SMatrix, Vector2, Vector3};

use super::WindowError;
use super::factors::{Factor, FactorKind, Linearization, RobustKernel};
use super::values::{Values, VarId, Variable};
use crate::so3::hat;

/// The smallest |z| of a point in the observing camera used in the projection (a point behind
/// or at the camera is removed by the window after the solve; this only keeps the numbers
/// finite).
const MIN_PROJECTION_DEPTH_M: f64 = 1e-9;

/// One feature observation of a keyframe, as the visual front end gives it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeatureObservation {
    /// The feature's track id (stable across frames).
    pub id: u64,
    /// Undistorted normalized image coordinates `(x/z, y/z)` in the camera frame.
    pub point_normalized: Vector2<f64>,
    /// Image velocity of the feature in normalized coordinates, 1/s (zero when unknown; used
    /// only when the time offset is estimated).
    pub velocity_normalized_per_s: Vector2<f64>,
    /// Depth along the optical axis from an RGB-D or stereo depth, m.
    pub depth_m: Option<f64>,
}

impl FeatureObservation {
    /// An observation without velocity or depth.
    pub fn new(id: u64, point_normalized: Vector2<f64>) -> Self {
        FeatureObservation { id, point_normalized, velocity_normalized_per_s: Vector2::zeros(), depth_m: None }
    }
    /// Finite coordinates and velocity, and a finite positive depth if there is one.
    pub fn is_valid(&self) -> bool {
        self.point_normalized.iter().chain(self.velocity_normalized_per_s.iter()).all(|v| v.is_finite())
            && self.depth_m.is_none_or(|d| d.is_finite() && d > 0.0)
    }
}

/// The visual front end's observation ([`crate::vision::FeatureObservation`]) as the window
/// takes it: its undistorted normalized coordinates and depth (no image velocity: t_d then
/// stays unobserved by that feature).
impl From<&crate::vision::FeatureObservation> for FeatureObservation {
    fn from(o: &crate::vision::FeatureObservation) -> Self {
        FeatureObservation {
            id: o.id,
            point_normalized: Vector2::new(o.normalized[0], o.normalized[1]),
            velocity_normalized_per_s: Vector2::zeros(),
            depth_m: o.depth_m,
        }
    }
}

/// Settings of the visual half of the window.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VisualConfig {
    /// Standard deviation of a feature position, pixels (default 1).
    pub observation_sigma_px: f64,
    /// Focal length that converts pixels to the normalized image plane, pixels (default 500).
    pub focal_length_px: f64,
    /// Huber threshold of the reprojection factors, sigmas (default 2).
    pub huber_k: f64,
    /// A reprojection factor whose whitened residual exceeds this many sigmas after a solve is
    /// an outlier: the observation is dropped (default 5).
    pub outlier_sigma: f64,
    /// Observations (keyframes) a landmark needs before it enters the problem (default 2).
    pub min_observations: usize,
    /// Rotation-compensated parallax a landmark without depth needs before it enters, rad
    /// (default 0.02, about 10 px at 500 px focal length).
    pub min_parallax_rad: f64,
    /// Landmarks nearer than this are dropped, m (default 0.1).
    pub min_depth_m: f64,
    /// Landmarks farther than this (or behind the anchor camera) are dropped, m (default 200).
    pub max_depth_m: f64,
    /// Depth σ = `depth_sigma_base_m + depth_sigma_quadratic_per_m · d²` (default 0.005 m).
    pub depth_sigma_base_m: f64,
    /// See `depth_sigma_base_m` (default 0.003 1/m: 1.2 cm at 2 m, like a structured-light
    /// sensor).
    pub depth_sigma_quadratic_per_m: f64,
    /// Estimate the camera–IMU extrinsic (default false: it stays as given).
    pub estimate_extrinsic: bool,
    /// Prior σ of the extrinsic when estimated: rotation rad, translation m (default 0.02, 0.02).
    pub extrinsic_prior_sigmas: [f64; 2],
    /// Estimate the camera–IMU time offset t_d (default false: t_d = 0).
    pub estimate_time_offset: bool,
    /// Prior σ of t_d about 0, s (default 0.02).
    pub time_offset_sigma_s: f64,
    /// The newest keyframe is degraded when fewer landmarks in the problem observe it
    /// (default 10).
    pub min_tracked_landmarks: usize,
    /// Marginalize the landmarks anchored in the oldest keyframe into the prior with it (true)
    /// or drop them and their observations (false).
    pub marginalize_landmarks: bool,
}

impl Default for VisualConfig {
    fn default() -> Self {
        VisualConfig {
            observation_sigma_px: 1.0,
            focal_length_px: 500.0,
            huber_k: 2.0,
            outlier_sigma: 5.0,
            min_observations: 2,
            min_parallax_rad: 0.02,
            min_depth_m: 0.1,
            max_depth_m: 200.0,
            depth_sigma_base_m: 0.005,
            depth_sigma_quadratic_per_m: 0.003,
            estimate_extrinsic: false,
            extrinsic_prior_sigmas: [0.02, 0.02],
            estimate_time_offset: false,
            time_offset_sigma_s: 0.02,
            min_tracked_landmarks: 10,
            marginalize_landmarks: false,
        }
    }
}

impl VisualConfig {
    /// Checks ranges (positive checks, so NaN fails).
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("observation_sigma_px", self.observation_sigma_px),
            ("focal_length_px", self.focal_length_px),
            ("huber_k", self.huber_k),
            ("outlier_sigma", self.outlier_sigma),
            ("min_depth_m", self.min_depth_m),
            ("depth_sigma_base_m", self.depth_sigma_base_m),
            ("extrinsic_prior_sigmas[0]", self.extrinsic_prior_sigmas[0]),
            ("extrinsic_prior_sigmas[1]", self.extrinsic_prior_sigmas[1]),
            ("time_offset_sigma_s", self.time_offset_sigma_s),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("visual {name} = {v} must be positive and finite"));
            }
        }
        if !(self.min_parallax_rad >= 0.0 && self.min_parallax_rad < 1.0) {
            return Err(format!("visual min_parallax_rad {} must be in [0, 1)", self.min_parallax_rad));
        }
        if !(self.max_depth_m > self.min_depth_m && self.max_depth_m.is_finite()) {
            return Err(format!("visual max_depth_m {} must exceed min_depth_m", self.max_depth_m));
        }
        if !(self.depth_sigma_quadratic_per_m >= 0.0 && self.depth_sigma_quadratic_per_m.is_finite()) {
            return Err("visual depth_sigma_quadratic_per_m must be non-negative".into());
        }
        if self.min_observations < 2 {
            return Err(format!("visual min_observations {} must be at least 2", self.min_observations));
        }
        Ok(())
    }
    /// σ of a normalized image coordinate.
    pub fn normalized_sigma(&self) -> f64 {
        self.observation_sigma_px / self.focal_length_px
    }
    /// σ of a depth measurement `depth_m`, m.
    pub fn depth_sigma_m(&self, depth_m: f64) -> f64 {
        self.depth_sigma_base_m + self.depth_sigma_quadratic_per_m * depth_m * depth_m
    }
}

/// A fixed or estimated rigid transform `body_from_camera`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Extrinsic {
    /// Rotation `body_from_camera`.
    pub rotation: Rotation3<f64>,
    /// Camera origin in the body frame, m.
    pub translation: Vector3<f64>,
}

impl Extrinsic {
    /// From an isometry `body_from_camera`.
    pub fn from_isometry(body_from_camera: &nalgebra::Isometry3<f64>) -> Self {
        Extrinsic {
            rotation: body_from_camera.rotation.to_rotation_matrix(),
            translation: body_from_camera.translation.vector,
        }
    }
    /// As a [`Variable::Pose`].
    pub fn variable(&self) -> Variable {
        Variable::Pose { rotation: self.rotation, translation: self.translation }
    }
}

/// The reprojection of an anchored inverse-depth landmark into another keyframe.
/// Keys: (anchor nav, observing nav, λ, then the extrinsic and t_d when estimated).
#[derive(Debug, Clone)]
pub struct ReprojectionFactor {
    keys: Vec<VarId>,
    extrinsic_key: Option<usize>,
    time_offset_key: Option<usize>,
    fixed_extrinsic: Extrinsic,
    anchor: Vector2<f64>,
    anchor_velocity: Vector2<f64>,
    observed: Vector2<f64>,
    observed_velocity: Vector2<f64>,
    sqrt_info: f64,
    kernel: RobustKernel,
}

/// The unwhitened pieces of a reprojection (for the factor and its tests).
/// Fixed-size blocks: no heap allocation per factor.
struct Projection {
    residual: Vector2<f64>,
    anchor: SMatrix<f64, 2, 9>,
    observing: SMatrix<f64, 2, 9>,
    lambda: Vector2<f64>,
    extrinsic: SMatrix<f64, 2, 6>,
    time_offset: Vector2<f64>,
}

/// The transformed point of a reprojection, shared by the residual-only evaluation and the
/// linearization.
struct Transformed {
    lambda: f64,
    rbc: Matrix3<f64>,
    ri: Matrix3<f64>,
    rj: Matrix3<f64>,
    u_i: Vector3<f64>,
    p_ci: Vector3<f64>,
    p_bi: Vector3<f64>,
    p_bj: Vector3<f64>,
    p_cj: Vector3<f64>,
    z: f64,
    residual: Vector2<f64>,
}

impl ReprojectionFactor {
    /// A factor for `observed` (normalized coordinates in the observing keyframe) of the landmark
    /// anchored at `anchor` (normalized coordinates in the anchor keyframe) with inverse depth
    /// `lambda`. `extrinsic` is the fixed `body_from_camera` unless `extrinsic_var` names an
    /// estimated one; `time_offset_var` names an estimated t_d (then the image velocities move
    /// the bearings). `sigma_normalized` is the σ of a normalized coordinate.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        anchor_nav: VarId,
        observing_nav: VarId,
        lambda: VarId,
        anchor: &FeatureObservation,
        observed: &FeatureObservation,
        extrinsic: Extrinsic,
        extrinsic_var: Option<VarId>,
        time_offset_var: Option<VarId>,
        sigma_normalized: f64,
        kernel: RobustKernel,
    ) -> Result<Self, WindowError> {
        let valid = sigma_normalized.is_finite() && sigma_normalized > 0.0 && anchor.is_valid() && observed.is_valid();
        if !valid {
            return Err(WindowError::BadCovariance { factor: "reprojection" });
        }
        let mut keys = vec![anchor_nav, observing_nav, lambda];
        let extrinsic_key = extrinsic_var.map(|id| {
            keys.push(id);
            keys.len() - 1
        });
        let time_offset_key = time_offset_var.map(|id| {
            keys.push(id);
            keys.len() - 1
        });
        Ok(ReprojectionFactor {
            keys,
            extrinsic_key,
            time_offset_key,
            fixed_extrinsic: extrinsic,
            anchor: anchor.point_normalized,
            anchor_velocity: anchor.velocity_normalized_per_s,
            observed: observed.point_normalized,
            observed_velocity: observed.velocity_normalized_per_s,
            sqrt_info: 1.0 / sigma_normalized,
            kernel,
        })
    }

    /// The inverse-depth variable.
    pub fn lambda_key(&self) -> VarId {
        self.keys[2]
    }

    fn key(&self, k: Option<usize>) -> Option<VarId> {
        k.and_then(|k| self.keys.get(k).copied())
    }

    fn transform(&self, values: &Values) -> Result<Transformed, WindowError> {
        let nav = |id: VarId| values.nav(id).ok_or(WindowError::MissingVariable { id: id.0, what: "keyframe" });
        let xi = nav(self.keys[0])?;
        let xj = nav(self.keys[1])?;
        let lambda_id = self.keys[2];
        let lambda =
            values.scalar(lambda_id).ok_or(WindowError::MissingVariable { id: lambda_id.0, what: "inverse depth" })?;
        let (rbc, tbc) = match self.key(self.extrinsic_key) {
            Some(id) => {
                let (r, t) = values.pose(id).ok_or(WindowError::MissingVariable { id: id.0, what: "extrinsic" })?;
                (*r, *t)
            }
            None => (self.fixed_extrinsic.rotation, self.fixed_extrinsic.translation),
        };
        let td = match self.key(self.time_offset_key) {
            Some(id) => values.scalar(id).ok_or(WindowError::MissingVariable { id: id.0, what: "time offset" })?,
            None => 0.0,
        };
        let ri = *xi.rotation.matrix();
        let rj = *xj.rotation.matrix();
        let rbc = *rbc.matrix();
        let a = self.anchor - td * self.anchor_velocity;
        let u_i = Vector3::new(a.x, a.y, 1.0);
        let z_j = self.observed - td * self.observed_velocity;
        let p_ci = u_i / lambda;
        let p_bi = rbc * p_ci + tbc;
        let p_w = ri * p_bi + xi.position;
        let p_bj = rj.transpose() * (p_w - xj.position);
        let p_cj = rbc.transpose() * (p_bj - tbc);
        let z = if p_cj.z.abs() < MIN_PROJECTION_DEPTH_M { MIN_PROJECTION_DEPTH_M.copysign(p_cj.z) } else { p_cj.z };
        let residual = Vector2::new(p_cj.x / z - z_j.x, p_cj.y / z - z_j.y);
        Ok(Transformed { lambda, rbc, ri, rj, u_i, p_ci, p_bi, p_bj, p_cj, z, residual })
    }

    fn project(&self, values: &Values) -> Result<Projection, WindowError> {
        let Transformed { lambda, rbc, ri, rj, u_i, p_ci, p_bi, p_bj, p_cj, z, residual } = self.transform(values)?;
        let jp = Matrix2x3::new(1.0 / z, 0.0, -p_cj.x / (z * z), 0.0, 1.0 / z, -p_cj.y / (z * z));
        // d r / d p_w and the chain from the anchor camera to the observing camera.
        let cj_from_w: Matrix3<f64> = rbc.transpose() * rj.transpose();
        let dr_dpw = jp * cj_from_w;
        let cj_from_ci: Matrix3<f64> = cj_from_w * ri * rbc;
        let mut anchor = SMatrix::<f64, 2, 9>::zeros();
        anchor.fixed_view_mut::<2, 3>(0, 0).copy_from(&(dr_dpw * (-ri * hat(&p_bi))));
        anchor.fixed_view_mut::<2, 3>(0, 6).copy_from(&dr_dpw);
        let mut observing = SMatrix::<f64, 2, 9>::zeros();
        observing.fixed_view_mut::<2, 3>(0, 0).copy_from(&(jp * rbc.transpose() * hat(&p_bj)));
        observing.fixed_view_mut::<2, 3>(0, 6).copy_from(&(-dr_dpw));
        let d_lambda = jp * cj_from_ci * (-u_i / (lambda * lambda));
        let mut extrinsic = SMatrix::<f64, 2, 6>::zeros();
        let d_theta = jp * (hat(&p_cj) - cj_from_ci * hat(&p_ci));
        let d_t = jp * rbc.transpose() * (rj.transpose() * ri - Matrix3::identity());
        extrinsic.fixed_view_mut::<2, 3>(0, 0).copy_from(&d_theta);
        extrinsic.fixed_view_mut::<2, 3>(0, 3).copy_from(&d_t);
        let du_dtd = Vector3::new(-self.anchor_velocity.x, -self.anchor_velocity.y, 0.0);
        let time_offset = jp * cj_from_ci * du_dtd / lambda + self.observed_velocity;
        Ok(Projection { residual, anchor, observing, lambda: d_lambda, extrinsic, time_offset })
    }
}

impl Factor for ReprojectionFactor {
    fn keys(&self) -> &[VarId] {
        &self.keys
    }
    fn dim(&self) -> usize {
        2
    }
    fn kind(&self) -> FactorKind {
        FactorKind::Reprojection
    }
    fn kernel(&self) -> RobustKernel {
        self.kernel
    }
    fn linearize(&self, values: &Values) -> Result<Linearization, WindowError> {
        let p = self.project(values)?;
        let s = self.sqrt_info;
        let dm = |m: &[f64], cols: usize| DMatrix::from_column_slice(2, cols, m) * s;
        let mut jacobians = vec![dm(p.anchor.as_slice(), 9), dm(p.observing.as_slice(), 9), dm(p.lambda.as_slice(), 1)];
        if self.extrinsic_key.is_some() {
            jacobians.push(dm(p.extrinsic.as_slice(), 6));
        }
        if self.time_offset_key.is_some() {
            jacobians.push(DMatrix::from_column_slice(2, 1, (p.time_offset * s).as_slice()));
        }
        Ok(Linearization { residual: DVector::from_column_slice((p.residual * s).as_slice()), jacobians })
    }
    fn residual_norm_squared(&self, values: &Values) -> Result<f64, WindowError> {
        Ok((self.transform(values)?.residual * self.sqrt_info).norm_squared())
    }
    fn normal_into(
        &self,
        values: &Values,
        width: usize,
        _scratch: (&mut [f64], &mut [f64]),
        hessian: &mut [f64],
        gradient: &mut [f64],
    ) -> Result<f64, WindowError> {
        // Only the columns a reprojection depends on: rotation and position of the two
        // keyframes (not their velocities), λ, and the optional extrinsic and time offset.
        let p = self.project(values)?;
        let s = self.sqrt_info;
        let (Some(h), Some(g)) = (hessian.get_mut(..width * width), gradient.get_mut(..width)) else {
            return Err(WindowError::BadCovariance { factor: "reprojection normal equations (buffer size)" });
        };
        let mut cols = [[0.0f64; 2]; 26];
        let mut at = [0usize; 26];
        let mut n = 0;
        let mut push = |full: usize, c: &[f64]| {
            if let (Some(dst), Some(i)) = (cols.get_mut(n), at.get_mut(n)) {
                *dst = [c[0] * s, c[1] * s];
                *i = full;
                n += 1;
            }
        };
        for (base, m) in [(0, &p.anchor), (9, &p.observing)] {
            for c in [0, 1, 2, 6, 7, 8] {
                push(base + c, m.column(c).as_slice());
            }
        }
        push(18, p.lambda.as_slice());
        let mut next = 19;
        if self.extrinsic_key.is_some() {
            for c in 0..6 {
                push(next + c, p.extrinsic.column(c).as_slice());
            }
            next += 6;
        }
        if self.time_offset_key.is_some() {
            push(next, p.time_offset.as_slice());
            next += 1;
        }
        if next != width {
            return Err(WindowError::BadCovariance { factor: "reprojection normal equations (width)" });
        }
        let r = [p.residual.x * s, p.residual.y * s];
        h.fill(0.0);
        g.fill(0.0);
        for a in 0..n {
            let (ca, fa) = (cols[a], at[a]);
            g[fa] = ca[0] * r[0] + ca[1] * r[1];
            for b in a..n {
                let (cb, fb) = (cols[b], at[b]);
                let v = ca[0] * cb[0] + ca[1] * cb[1];
                h[fa * width + fb] = v;
                h[fb * width + fa] = v;
            }
        }
        Ok(r[0] * r[0] + r[1] * r[1])
    }
    fn linearize_into(&self, values: &Values, residual: &mut [f64], jacobian: &mut [f64]) -> Result<(), WindowError> {
        let p = self.project(values)?;
        let s = self.sqrt_info;
        let put = |dst: &mut [f64], src: &[f64]| {
            for (d, v) in dst.iter_mut().zip(src) {
                *d = v * s;
            }
        };
        put(residual, p.residual.as_slice());
        let mut blocks: [&[f64]; 5] = [p.anchor.as_slice(), p.observing.as_slice(), p.lambda.as_slice(), &[], &[]];
        let mut n = 3;
        if self.extrinsic_key.is_some() {
            blocks[n] = p.extrinsic.as_slice();
            n += 1;
        }
        if self.time_offset_key.is_some() {
            blocks[n] = p.time_offset.as_slice();
            n += 1;
        }
        let mut at = 0;
        for b in blocks.iter().take(n) {
            put(jacobian.get_mut(at..at + b.len()).unwrap_or(&mut []), b);
            at += b.len();
        }
        Ok(())
    }
}

/// A measured depth `d` of a landmark's anchor observation as a prior on its inverse depth:
/// `r = (λ − 1/d) / σ_λ` with `σ_λ = σ_d / d²` (first order in the depth noise).
#[derive(Debug, Clone)]
pub struct DepthFactor {
    keys: [VarId; 1],
    inverse_depth: f64,
    sqrt_info: f64,
}

impl DepthFactor {
    /// A factor for depth `depth_m` with standard deviation `sigma_m`.
    pub fn new(lambda: VarId, depth_m: f64, sigma_m: f64) -> Result<Self, WindowError> {
        if !(depth_m.is_finite() && depth_m > 0.0 && sigma_m.is_finite() && sigma_m > 0.0) {
            return Err(WindowError::BadCovariance { factor: "depth" });
        }
        let sigma_lambda = sigma_m / (depth_m * depth_m);
        Ok(DepthFactor { keys: [lambda], inverse_depth: 1.0 / depth_m, sqrt_info: 1.0 / sigma_lambda })
    }
}

impl Factor for DepthFactor {
    fn keys(&self) -> &[VarId] {
        &self.keys
    }
    fn dim(&self) -> usize {
        1
    }
    fn kind(&self) -> FactorKind {
        FactorKind::Depth
    }
    fn linearize(&self, values: &Values) -> Result<Linearization, WindowError> {
        let id = self.keys[0];
        let l = values.scalar(id).ok_or(WindowError::MissingVariable { id: id.0, what: "inverse depth" })?;
        Ok(Linearization {
            residual: DVector::from_element(1, (l - self.inverse_depth) * self.sqrt_info),
            jacobians: vec![DMatrix::from_element(1, 1, self.sqrt_info)],
        })
    }
    fn residual_norm_squared(&self, values: &Values) -> Result<f64, WindowError> {
        let id = self.keys[0];
        let l = values.scalar(id).ok_or(WindowError::MissingVariable { id: id.0, what: "inverse depth" })?;
        Ok(((l - self.inverse_depth) * self.sqrt_info).powi(2))
    }
}
