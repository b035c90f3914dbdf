//! The sliding-window factor graph of LDMF (paper section 3, Eqs. 1–2): IMU, GNSS and visual
//! factors.
//!
//! - [`values`]: the state blocks of Eq. 1 — per keyframe orientation, velocity, position
//!   ([`Variable::Nav`]) and gyro/accel bias ([`Variable::Bias`]); per GNSS epoch and
//!   constellation the receiver clock δt, δt′ ([`Variable::Clock`]); the yaw ψ between the
//!   odometry frame and the world ENU frame ([`Variable::Yaw`]); scalars for the inverse depths
//!   λ of the visual half.
//! - [`factors`]: IMU preintegration (15-dim, with the bias random walk), bias walk, pseudorange
//!   and Doppler per satellite (tightly coupled), clock random walk, position fix, priors and
//!   the marginal prior; robust kernels.
//! - [`solver`]: Levenberg–Marquardt over the sparse normal equations (faer).
//! - [`marginal`]: Schur-complement marginalization into the prior of Eq. 2.
//! - [`gnss_input`]: raw epochs to pseudorange and Doppler measurements.
//! - [`visual`]: inverse-depth reprojection factors (anchor keyframe, λ, optional extrinsic and
//!   time offset) and RGB-D depth factors; the window's landmark bookkeeping
//!   ([`SlidingWindow::enable_vision`], [`SlidingWindow::add_features`],
//!   [`SlidingWindow::visual_status`]): landmarks enter with ≥ 2 observations and parallax (or
//!   a depth), are triangulated, dropped when their depth leaves range or an observation is an
//!   outlier, and leave with their anchor keyframe (dropped by default, or marginalized).
//! - [`init`]: the coarse-to-fine start (SPP → ENU anchor → ψ) that gives the first keyframe's
//!   prior and the anchor.
//! - [`SlidingWindow`]: keyframe bookkeeping on top: add keyframes with their preintegration,
//!   attach GNSS epochs or fixes, solve with outlier rejection, marginalize the oldest.
//!
//! Frames: keyframe states live in the odometry frame, whose z axis is up (gravity
//! `(0, 0, −g)`); a point `p` of it is `anchor ⊕ Rz(ψ)·p` in ECEF.

pub mod factors;
pub mod gnss_input;
pub mod init;
mod landmarks;
pub mod marginal;
mod schur;
pub mod solver;
pub mod values;
pub mod visual;

use std::collections::VecDeque;

use chiro_types::gnss::System;
use nalgebra::Vector3;

pub use factors::{
    BiasWalkFactor, ClockWalkFactor, DopplerFactor, Factor, FactorKind, GnssGeometry, ImuFactor, Linearization,
    MarginalFactor, PositionFactor, PriorFactor, PseudorangeFactor, RobustKernel, SatelliteTerms,
};
pub use landmarks::{VisualStats, VisualStatus};
pub use solver::{FactorId, Graph, LinearSolver, SolveReport, SolverConfig};
pub use values::{ClockState, Values, VarId, Variable};
pub use visual::{DepthFactor, Extrinsic, FeatureObservation, ReprojectionFactor, VisualConfig};

use crate::preintegration::{ImuBias, ImuNoise, NavState, Preintegrated};

/// What can go wrong in the window.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WindowError {
    /// A factor refers to a variable that is not there (or of another kind).
    #[error("variable {id} ({what}) is missing")]
    MissingVariable {
        /// The id.
        id: usize,
        /// What the factor expected.
        what: &'static str,
    },
    /// A variable is of another kind than its factor expects.
    #[error("variable {id} is of the wrong kind")]
    WrongKind {
        /// The id.
        id: usize,
    },
    /// A covariance or standard deviation is not positive definite / finite.
    #[error("{factor} factor: covariance not positive definite or not finite")]
    BadCovariance {
        /// Which factor.
        factor: &'static str,
    },
    /// The normal equations could not be factored.
    #[error("normal equations are singular")]
    Singular,
    /// A setting is out of range or a call came in the wrong order.
    #[error("invalid window configuration: {what}")]
    InvalidConfig {
        /// What is wrong.
        what: String,
    },
    /// A keyframe index is out of the window.
    #[error("keyframe {index} is not in the window ({len} keyframes)")]
    NoKeyframe {
        /// Asked for.
        index: usize,
        /// Window length.
        len: usize,
    },
}

/// Window settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WindowConfig {
    /// Keyframes kept before the oldest is marginalized.
    pub max_keyframes: usize,
    /// IMU noise densities.
    pub imu_noise: ImuNoise,
    /// Gravity magnitude, m/s².
    pub gravity_mps2: f64,
    /// Receiver clock bias white noise, m²/s.
    pub clock_bias_q: f64,
    /// Receiver clock drift white noise, m²/s³.
    pub clock_drift_q: f64,
    /// Huber threshold for pseudorange and Doppler factors, sigmas.
    pub gnss_huber_k: f64,
    /// A GNSS factor whose whitened residual exceeds this many sigmas after a solve is dropped
    /// as an outlier and the window solved again.
    pub outlier_sigma: f64,
    /// At most this many outliers are dropped per solve.
    pub max_outliers_per_solve: usize,
    /// Levenberg–Marquardt iterations.
    pub max_iterations: usize,
    /// Levenberg–Marquardt stops when the cost decreases by less than this fraction.
    pub relative_tolerance: f64,
}

impl Default for WindowConfig {
    fn default() -> Self {
        WindowConfig {
            max_keyframes: 10,
            imu_noise: ImuNoise::default(),
            gravity_mps2: 9.81,
            clock_bias_q: 0.1,
            clock_drift_q: 0.01,
            gnss_huber_k: 3.0,
            outlier_sigma: 6.0,
            max_outliers_per_solve: 4,
            max_iterations: 30,
            relative_tolerance: 1e-9,
        }
    }
}

impl WindowConfig {
    /// Checks ranges.
    pub fn validate(&self) -> Result<(), String> {
        if self.max_keyframes < 2 {
            return Err(format!("max_keyframes {} must be at least 2", self.max_keyframes));
        }
        self.imu_noise.validate()?;
        let pos = [self.gravity_mps2, self.gnss_huber_k, self.outlier_sigma];
        if pos.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
            return Err("gravity_mps2, gnss_huber_k and outlier_sigma must be positive".into());
        }
        if !(self.relative_tolerance > 0.0 && self.relative_tolerance < 1.0) {
            return Err(format!("relative_tolerance {} must be in (0, 1)", self.relative_tolerance));
        }
        if !(self.clock_bias_q >= 0.0 && self.clock_drift_q >= 0.0) {
            return Err("clock noise must be non-negative".into());
        }
        Ok(())
    }
}

/// One GNSS measurement for [`SlidingWindow::add_gnss`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GnssMeasurement {
    /// The constellation (each has its own receiver clock variable).
    pub system: System,
    /// The satellite's side of the model.
    pub satellite: SatelliteTerms,
    /// Pseudorange and its standard deviation, m.
    pub pseudorange_m: Option<(f64, f64)>,
    /// Range rate (−λ·Doppler) and its standard deviation, m/s.
    pub range_rate_mps: Option<(f64, f64)>,
}

/// The prior on the first keyframe and on ψ (the gauge of the odometry frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InitialPrior {
    /// Time of the first keyframe, s.
    pub stamp_s: f64,
    /// Orientation, velocity, position.
    pub nav: NavState,
    /// Standard deviations of (δφ, δv, δp) (rad, m/s, m).
    pub nav_sigmas: [f64; 9],
    /// IMU bias.
    pub bias: ImuBias,
    /// Standard deviations of (δb_a, δb_g) (m/s², rad/s).
    pub bias_sigmas: [f64; 6],
    /// ψ, rad.
    pub yaw_rad: f64,
    /// Its standard deviation, rad.
    pub yaw_sigma: f64,
}

/// A keyframe of the window.
#[derive(Debug, Clone, PartialEq)]
pub struct Keyframe {
    /// Time, s (any consistent scale).
    pub stamp_s: f64,
    /// Orientation, velocity, position.
    pub nav: VarId,
    /// IMU bias.
    pub bias: VarId,
    /// Receiver clocks of the GNSS epoch at this keyframe, per constellation.
    pub clocks: Vec<(System, VarId)>,
}

/// Counters.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct WindowStats {
    /// GNSS factors dropped as outliers.
    pub outliers_rejected: usize,
    /// Keyframes marginalized.
    pub marginalized: usize,
    /// GNSS measurements refused (non-finite, bad sigma).
    pub measurements_refused: usize,
}

/// The sliding window.
#[derive(Debug)]
pub struct SlidingWindow {
    config: WindowConfig,
    /// Variables and factors.
    pub graph: Graph,
    keyframes: VecDeque<Keyframe>,
    yaw: VarId,
    geometry: Option<GnssGeometry>,
    /// The latest clock per constellation (possibly already marginalized: then its value).
    last_clock: Vec<(System, f64, VarId, ClockState)>,
    stats: WindowStats,
    /// Landmarks and the visual settings, once [`SlidingWindow::enable_vision`] was called.
    vision: Option<landmarks::Vision>,
}

impl SlidingWindow {
    /// A window whose first keyframe is `prior` (its means are also the initial estimate).
    pub fn new(config: WindowConfig, prior: &InitialPrior) -> Result<Self, WindowError> {
        let InitialPrior { stamp_s, nav: first, nav_sigmas, bias, bias_sigmas, yaw_rad, yaw_sigma } = *prior;
        let mut graph = Graph::new();
        let nav = graph.values.insert(Variable::Nav(first));
        let b = graph.values.insert(Variable::Bias(bias));
        let yaw = graph.values.insert(Variable::Yaw(yaw_rad));
        graph.add(Box::new(PriorFactor::new(nav, Variable::Nav(first), &nav_sigmas)?));
        graph.add(Box::new(PriorFactor::new(b, Variable::Bias(bias), &bias_sigmas)?));
        graph.add(Box::new(PriorFactor::new(yaw, Variable::Yaw(yaw_rad), &[yaw_sigma])?));
        let mut keyframes = VecDeque::new();
        keyframes.push_back(Keyframe { stamp_s, nav, bias: b, clocks: Vec::new() });
        Ok(SlidingWindow {
            config,
            graph,
            keyframes,
            yaw,
            geometry: None,
            last_clock: Vec::new(),
            stats: WindowStats::default(),
            vision: None,
        })
    }

    /// Settings.
    pub fn config(&self) -> &WindowConfig {
        &self.config
    }
    /// Counters.
    pub fn stats(&self) -> WindowStats {
        self.stats
    }
    /// Keyframes, oldest first.
    pub fn keyframes(&self) -> &VecDeque<Keyframe> {
        &self.keyframes
    }
    /// The yaw variable ψ.
    pub fn yaw_id(&self) -> VarId {
        self.yaw
    }
    /// The current ψ.
    pub fn yaw(&self) -> f64 {
        self.graph.values.scalar(self.yaw).unwrap_or(0.0)
    }
    /// Sets the earth anchor for GNSS factors.
    pub fn set_geometry(&mut self, geometry: GnssGeometry) {
        self.geometry = Some(geometry);
    }
    /// Replaces ψ's value and its prior (mean `yaw_rad`, σ `yaw_sigma_rad`) while ψ is tied to
    /// nothing else: no GNSS factor has been added yet, so neither the window nor its marginal
    /// prior holds any information on ψ besides that prior, and swapping it is exact. This is
    /// how a VIO window, whose ψ is a free gauge, takes the GNSS–VI alignment's ψ before its
    /// first GNSS factors. Fails once ψ has other factors, or on a non-finite value or σ ≤ 0.
    pub fn reset_yaw(&mut self, yaw_rad: f64, yaw_sigma_rad: f64) -> Result<(), WindowError> {
        if !(yaw_rad.is_finite() && yaw_sigma_rad.is_finite() && yaw_sigma_rad > 0.0) {
            return Err(WindowError::BadCovariance { factor: "yaw prior" });
        }
        let attached = self.graph.factors_of(self.yaw);
        let mut priors = Vec::new();
        for id in attached {
            match self.graph.factor(id).map(|f| f.kind()) {
                Some(FactorKind::Prior) => priors.push(id),
                Some(_) => {
                    return Err(WindowError::InvalidConfig {
                        what: "reset_yaw: yaw is already tied to GNSS (or marginal) factors".into(),
                    });
                }
                None => {}
            }
        }
        for id in priors {
            self.graph.remove(id);
        }
        self.graph.values.set(self.yaw, Variable::Yaw(yaw_rad));
        self.graph.add(Box::new(PriorFactor::new(self.yaw, Variable::Yaw(yaw_rad), &[yaw_sigma_rad])?));
        Ok(())
    }
    /// Makes the marginal prior forget the window's absolute position by `sigma_m` (per axis):
    /// `σ²` is added to its covariance along a common translation of every navigation state it
    /// holds ([`MarginalFactor::with_covariance_along`]). In a VIO window that position is a
    /// gauge (the first keyframe's prior); before the first GNSS factors it is released so the
    /// pseudoranges can move the trajectory to where the satellites put it, with the GNSS
    /// anchor's own uncertainty. Priors on one variable (a first keyframe not yet
    /// marginalized) are left as they are. Returns the number of marginal priors changed.
    pub fn release_position_gauge(&mut self, sigma_m: f64) -> Result<usize, WindowError> {
        let ids: Vec<FactorId> =
            self.graph.factors().filter(|(_, f)| f.kind() == FactorKind::Marginal).map(|(id, _)| id).collect();
        let mut changed = 0;
        for id in ids {
            let Some(m) = self.graph.factor(id).and_then(|f| f.as_marginal()) else { continue };
            let lin = m.linearization_point();
            let n: usize = lin.iter().map(|v| v.dim()).sum();
            let mut g = nalgebra::DMatrix::<f64>::zeros(n, 3);
            let mut off = 0;
            let mut any = false;
            for v in lin {
                if matches!(v, Variable::Nav(_)) {
                    // δp (world axes) is at 6..9 of a navigation state's tangent.
                    for k in 0..3 {
                        g[(off + 6 + k, k)] = 1.0;
                    }
                    any = true;
                }
                off += v.dim();
            }
            if !any {
                continue;
            }
            let inflated = m.with_covariance_along(&g, sigma_m)?;
            self.graph.remove(id);
            self.graph.add(Box::new(inflated));
            changed += 1;
        }
        Ok(changed)
    }
    /// The earth anchor.
    pub fn geometry(&self) -> Option<&GnssGeometry> {
        self.geometry.as_ref()
    }
    fn gravity(&self) -> Vector3<f64> {
        Vector3::new(0.0, 0.0, -self.config.gravity_mps2)
    }
    fn keyframe(&self, index: usize) -> Result<&Keyframe, WindowError> {
        self.keyframes.get(index).ok_or(WindowError::NoKeyframe { index, len: self.keyframes.len() })
    }
    /// The estimate of keyframe `index` (0 = oldest in the window).
    pub fn nav(&self, index: usize) -> Option<(NavState, ImuBias)> {
        let k = self.keyframes.get(index)?;
        Some((*self.graph.values.nav(k.nav)?, *self.graph.values.bias(k.bias)?))
    }
    /// The newest keyframe's estimate.
    pub fn latest(&self) -> Option<(f64, NavState, ImuBias)> {
        let i = self.keyframes.len().checked_sub(1)?;
        let (n, b) = self.nav(i)?;
        Some((self.keyframes.get(i)?.stamp_s, n, b))
    }

    /// Adds a keyframe at `stamp_s` with the preintegration since the previous one (integrated
    /// about the previous keyframe's bias estimate). `initial` defaults to the IMU prediction.
    pub fn add_keyframe(
        &mut self,
        stamp_s: f64,
        preintegrated: Preintegrated,
        initial: Option<NavState>,
    ) -> Result<usize, WindowError> {
        self.add_keyframe_with_bias_walk(stamp_s, preintegrated, initial, None)
    }

    /// [`Self::add_keyframe`] with explicit standard deviations (accel, gyro) of the bias
    /// change over this interval instead of the configured densities.
    pub fn add_keyframe_with_bias_walk(
        &mut self,
        stamp_s: f64,
        preintegrated: Preintegrated,
        initial: Option<NavState>,
        bias_walk_sigmas: Option<(f64, f64)>,
    ) -> Result<usize, WindowError> {
        let last = self.keyframes.len().saturating_sub(1);
        let prev = self.keyframe(last)?.clone();
        let (nav_i, bias_i) = (
            *self.graph.values.nav(prev.nav).ok_or(WindowError::MissingVariable { id: prev.nav.0, what: "nav" })?,
            *self.graph.values.bias(prev.bias).ok_or(WindowError::MissingVariable { id: prev.bias.0, what: "bias" })?,
        );
        let guess = initial.unwrap_or_else(|| preintegrated.predict(&nav_i, &bias_i, &self.gravity()));
        let nav = self.graph.values.insert(Variable::Nav(guess));
        let bias = self.graph.values.insert(Variable::Bias(bias_i));
        let mut f =
            ImuFactor::new(prev.nav, prev.bias, nav, bias, preintegrated, self.config.imu_noise, self.gravity())?;
        if let Some((a, g)) = bias_walk_sigmas {
            f = f.with_bias_walk_sigmas(a, g)?;
        }
        self.graph.add(Box::new(f));
        self.keyframes.push_back(Keyframe { stamp_s, nav, bias, clocks: Vec::new() });
        Ok(self.keyframes.len() - 1)
    }

    /// Adds a factor (a position fix, a prior, a visual factor).
    pub fn add_factor(&mut self, f: Box<dyn Factor>) -> FactorId {
        self.graph.add(f)
    }

    /// Attaches a GNSS epoch to keyframe `index`: one clock per constellation (linked to that
    /// constellation's previous clock by a random walk, across outages too) and one factor per
    /// pseudorange and Doppler. Returns the number of factors added; measurements with
    /// non-finite values are skipped and counted in [`WindowStats::measurements_refused`].
    pub fn add_gnss(&mut self, index: usize, measurements: &[GnssMeasurement]) -> Result<usize, WindowError> {
        let geometry = self.geometry.ok_or(WindowError::MissingVariable { id: self.yaw.0, what: "GNSS anchor" })?;
        let kf = self.keyframe(index)?.clone();
        let nav = *self.graph.values.nav(kf.nav).ok_or(WindowError::MissingVariable { id: kf.nav.0, what: "nav" })?;
        let psi = self.yaw();
        let k = RobustKernel::Huber(self.config.gnss_huber_k);
        let mut added = 0;
        let mut systems: Vec<System> = measurements.iter().map(|m| m.system).collect();
        systems.dedup();
        systems.sort_by_key(|s| s.letter());
        systems.dedup();
        for sys in systems {
            let ms: Vec<&GnssMeasurement> = measurements.iter().filter(|m| m.system == sys).collect();
            let clock = match kf.clocks.iter().find(|(s, _)| *s == sys) {
                Some((_, id)) => *id,
                None => {
                    let init = self.initial_clock(sys, kf.stamp_s, &ms, &geometry, &nav, psi);
                    let id = self.graph.values.insert(Variable::Clock(init));
                    if let Some(pos) = self.last_clock.iter().position(|(s, ..)| *s == sys) {
                        let (_, t, prev, _) = self.last_clock[pos];
                        if self.graph.values.get(prev).is_some() && kf.stamp_s > t {
                            let f = ClockWalkFactor::new(
                                prev,
                                id,
                                kf.stamp_s - t,
                                self.config.clock_bias_q,
                                self.config.clock_drift_q,
                            )?;
                            self.graph.add(Box::new(f));
                        }
                        self.last_clock[pos] = (sys, kf.stamp_s, id, init);
                    } else {
                        self.last_clock.push((sys, kf.stamp_s, id, init));
                    }
                    if let Some(k) = self.keyframes.get_mut(index) {
                        k.clocks.push((sys, id));
                    }
                    id
                }
            };
            let keys = [kf.nav, clock, self.yaw];
            for m in ms {
                if let Some((pr, sigma)) = m.pseudorange_m {
                    match PseudorangeFactor::new(keys, geometry, m.satellite, pr, sigma, k) {
                        Ok(f) => {
                            self.graph.add(Box::new(f));
                            added += 1;
                        }
                        Err(_) => self.stats.measurements_refused += 1,
                    }
                }
                if let Some((rr, sigma)) = m.range_rate_mps {
                    match DopplerFactor::new(keys, geometry, m.satellite, rr, sigma, k) {
                        Ok(f) => {
                            self.graph.add(Box::new(f));
                            added += 1;
                        }
                        Err(_) => self.stats.measurements_refused += 1,
                    }
                }
            }
        }
        Ok(added)
    }

    /// The clock to start from: the previous one propagated, else the mean pseudorange residual.
    fn initial_clock(
        &self,
        sys: System,
        stamp_s: f64,
        ms: &[&GnssMeasurement],
        geometry: &GnssGeometry,
        nav: &NavState,
        psi: f64,
    ) -> ClockState {
        if let Some((_, t, id, fallback)) = self.last_clock.iter().find(|(s, ..)| *s == sys) {
            let c = self.graph.values.clock(*id).copied().unwrap_or(*fallback);
            return ClockState { bias_m: c.bias_m + c.drift_mps * (stamp_s - t), drift_mps: c.drift_mps };
        }
        let zero = ClockState::default();
        let r = geometry.antenna_ecef(nav, psi);
        let mut bias = Vec::new();
        let mut drift = Vec::new();
        for m in ms {
            let s = &m.satellite;
            if let Some((pr, _)) = m.pseudorange_m
                && pr.is_finite()
            {
                bias.push(pr - ((s.position - r).norm() - s.clock_m + s.atmosphere_m));
            }
            if let Some((rr, _)) = m.range_rate_mps
                && rr.is_finite()
            {
                let u = (s.position - r).normalize();
                drift.push(
                    rr - ((s.velocity - geometry.anchor.enu_from_ecef().transpose() * nav.velocity).dot(&u)
                        - s.clock_drift_mps),
                );
            }
        }
        let median = |mut v: Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v.get(v.len() / 2).copied().unwrap_or(0.0)
        };
        ClockState { bias_m: median(bias), drift_mps: median(drift).min(1e6) + zero.drift_mps }
    }

    /// Solves the window: first puts the landmarks that qualify into the problem; after the solve
    /// drops landmarks whose depth left range and outlier observations (and solves again if any
    /// went); then drops GNSS factors beyond `outlier_sigma` (worst first, at most
    /// `max_outliers_per_solve`) and solves again after each.
    pub fn solve(&mut self) -> Result<SolveReport, WindowError> {
        let cfg = SolverConfig {
            max_iterations: self.config.max_iterations,
            relative_tolerance: self.config.relative_tolerance,
            ..SolverConfig::default()
        };
        self.activate_landmarks()?;
        let mut report = solver::solve(&mut self.graph, &cfg)?;
        if self.prune_landmarks()? > 0 {
            report = solver::solve(&mut self.graph, &cfg)?;
        }
        for _ in 0..self.config.max_outliers_per_solve {
            let mut worst: Option<(FactorId, f64)> = None;
            for kind in [FactorKind::Pseudorange, FactorKind::Doppler] {
                for (id, chi2) in self.graph.chi2_of(kind)? {
                    if worst.is_none_or(|(_, w)| chi2 > w) {
                        worst = Some((id, chi2));
                    }
                }
            }
            match worst {
                Some((id, chi2)) if chi2 > self.config.outlier_sigma.powi(2) => {
                    self.graph.remove(id);
                    self.stats.outliers_rejected += 1;
                    report = solver::solve(&mut self.graph, &cfg)?;
                }
                _ => break,
            }
        }
        Ok(report)
    }

    /// Marginalizes the oldest keyframe (its navigation state, bias and clocks) into the prior
    /// when the window holds more than `max_keyframes`; returns the keyframe and its final
    /// estimate.
    pub fn marginalize_if_full(&mut self) -> Result<Option<(Keyframe, NavState, ImuBias)>, WindowError> {
        if self.keyframes.len() <= self.config.max_keyframes {
            return Ok(None);
        }
        self.marginalize_oldest()
    }

    /// Marginalizes the oldest keyframe unconditionally (keeps at least one).
    pub fn marginalize_oldest(&mut self) -> Result<Option<(Keyframe, NavState, ImuBias)>, WindowError> {
        if self.keyframes.len() < 2 {
            return Ok(None);
        }
        let Some((nav, bias)) = self.nav(0) else { return Ok(None) };
        let Some(kf) = self.keyframes.pop_front() else { return Ok(None) };
        let mut vars = vec![kf.nav, kf.bias];
        vars.extend(kf.clocks.iter().map(|(_, id)| *id));
        vars.extend(self.take_landmarks_of(kf.nav));
        // The clock kept for a later walk factor must not be one that is going away.
        for (_, _, id, value) in &mut self.last_clock {
            if vars.contains(id)
                && let Some(c) = self.graph.values.clock(*id)
            {
                *value = *c;
            }
        }
        marginal::marginalize(&mut self.graph, &vars)?;
        self.stats.marginalized += 1;
        Ok(Some((kf, nav, bias)))
    }
}

#[cfg(test)]
mod tests;
#[cfg(test)]
mod visual_tests;
