//! Coarse-to-fine initialization of the window, as GVINS does it: single-point positioning on
//! the first epochs, the ENU anchor at the first good fix, then the yaw ψ between the odometry
//! frame and ENU.
//!
//! ψ comes in closed form. Over the epochs `k`, the Doppler velocity in ENU is
//! `v_k = Rz(ψ)·(v₀ + d_k)`, where `d_k = g·t_k + R₀·Δv_k` is the IMU-propagated velocity change
//! in the odometry frame (from the first epoch, zero bias) and `v₀` the unknown initial velocity.
//! Differencing consecutive epochs removes `v₀` and keeps the zero-bias integration error from
//! accumulating over the span: `v_{k+1} − v_k = Rz(ψ)·(d_{k+1} − d_k) + c·Δt_k`, where the
//! drift `c·Δt_k` (an accelerometer bias, a small tilt error) is projected out. The
//! least-squares ψ is then the 2-D Procrustes angle `atan2(Σ d × v, Σ d · v)` over the
//! horizontal increments; its sigma follows from their residuals, and `v₀` from the velocities
//! with ψ fixed. ψ is observable only when the velocity changes: a static or constant-velocity
//! start gives [`InitError::YawUnobservable`] (measured on the velocities about their mean and
//! trend). The antenna's lever-arm velocity (ω × lever arm) is neglected here.
//!
//! The result is an [`InitialPrior`] and a [`GnssGeometry`] for [`super::SlidingWindow::new`]
//! and [`super::SlidingWindow::set_geometry`]; the tightly coupled solve refines ψ from there.

use chiro_types::geo::{EnuFrame, Geodetic};
use chiro_types::gnss::ObservationEpoch;
use nalgebra::{Rotation3, Vector3};
use serde::{Deserialize, Serialize};

use super::{GnssGeometry, InitialPrior};
use crate::gnss::{EphemerisStore, SppConfig, SppSolution, solve_epoch};
use crate::preintegration::{ImuBias, ImuNoise, NavState, Preintegrated, PreintegrationError};

/// One IMU reading: (time s, on the GNSS epochs' `secs_since_epoch` scale; specific force,
/// m/s²; angular rate, rad/s). A reading holds over the interval that ends at its time.
pub type ImuReading = (f64, Vector3<f64>, Vector3<f64>);

/// Initialization settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct InitConfig {
    /// Epochs with an SPP fix and a Doppler velocity needed at least (5).
    pub min_epochs: usize,
    /// Satellites an SPP fix must use to count (5).
    pub min_satellites: usize,
    /// The horizontal velocity change (RMS about its mean over the epochs, in the IMU and in the
    /// GNSS velocities alike) below which ψ is unobservable, m/s (0.3).
    pub min_excitation_mps: f64,
    /// Fit a velocity drift linear in time (a constant acceleration bias, a small tilt error)
    /// alongside ψ (true). Costs observability: the velocity must change other than linearly.
    pub remove_drift: bool,
    /// Gravity magnitude, m/s² (9.81).
    pub gravity_mps2: f64,
    /// When no orientation is given, roll and pitch come from the mean specific force over this
    /// long from the first epoch (the platform should be still), s (0.5).
    pub level_window_s: f64,
    /// The prior sigmas of the first keyframe's (δφ, δv, δp) (rad, m/s, m).
    pub nav_sigmas: [f64; 9],
    /// The prior sigmas of the bias (δb_a m/s², δb_g rad/s).
    pub bias_sigmas: [f64; 6],
    /// The prior sigma of ψ is the fit's sigma times this (3) ...
    pub yaw_sigma_scale: f64,
    /// ... but at least this, rad (0.05).
    pub yaw_sigma_floor_rad: f64,
    /// Antenna position in the body frame, m.
    pub lever_arm_body_m: [f64; 3],
}

impl Default for InitConfig {
    fn default() -> Self {
        InitConfig {
            min_epochs: 5,
            min_satellites: 5,
            min_excitation_mps: 0.3,
            remove_drift: true,
            gravity_mps2: 9.81,
            level_window_s: 0.5,
            nav_sigmas: [0.05, 0.05, 0.01, 1.0, 1.0, 1.0, 20.0, 20.0, 20.0],
            bias_sigmas: [0.2, 0.2, 0.2, 0.01, 0.01, 0.01],
            yaw_sigma_scale: 3.0,
            yaw_sigma_floor_rad: 0.05,
            lever_arm_body_m: [0.0; 3],
        }
    }
}

impl InitConfig {
    /// Checks ranges (written so that NaN fails).
    pub fn validate(&self) -> Result<(), String> {
        if self.min_epochs < 3 {
            return Err(format!("min_epochs {} must be at least 3", self.min_epochs));
        }
        if self.min_satellites < 4 {
            return Err(format!("min_satellites {} must be at least 4", self.min_satellites));
        }
        for (name, v) in [
            ("min_excitation_mps", self.min_excitation_mps),
            ("gravity_mps2", self.gravity_mps2),
            ("level_window_s", self.level_window_s),
            ("yaw_sigma_scale", self.yaw_sigma_scale),
            ("yaw_sigma_floor_rad", self.yaw_sigma_floor_rad),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{name} {v} must be positive"));
            }
        }
        if self.nav_sigmas.iter().chain(&self.bias_sigmas).any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err("nav_sigmas and bias_sigmas must be positive".into());
        }
        if self.lever_arm_body_m.iter().any(|v| !v.is_finite()) {
            return Err("lever_arm_body_m must be finite".into());
        }
        Ok(())
    }
}

/// Why the window could not be initialized.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InitError {
    /// The settings are out of range.
    #[error("init config: {0}")]
    BadConfig(String),
    /// Fewer epochs were given than the fit needs.
    #[error("{have} epochs given, {need} needed")]
    NotEnoughEpochs {
        /// Given.
        have: usize,
        /// `min_epochs`.
        need: usize,
    },
    /// Too few epochs had an SPP fix with enough satellites and a Doppler velocity.
    #[error(
        "{good} epochs with an SPP fix of at least {need_satellites} satellites and a Doppler velocity, {need} needed \
         (most satellites in an epoch: {most_satellites}; last SPP error: {last_error})"
    )]
    TooFewSatellites {
        /// Good epochs.
        good: usize,
        /// `min_epochs`.
        need: usize,
        /// `min_satellites`.
        need_satellites: usize,
        /// The most satellites any fix used.
        most_satellites: usize,
        /// The last SPP failure, if any (else "none").
        last_error: String,
    },
    /// Epoch times must increase.
    #[error("epoch {index}: time {time_s} s is not after the previous good epoch")]
    TimeNotIncreasing {
        /// Index in the given epochs.
        index: usize,
        /// Its time.
        time_s: f64,
    },
    /// The IMU readings do not cover the epochs.
    #[error("IMU readings do not cover {from_s:.3} s .. {to_s:.3} s")]
    ImuGap {
        /// Start of the uncovered span.
        from_s: f64,
        /// End of the uncovered span.
        to_s: f64,
    },
    /// An IMU reading was refused.
    #[error("IMU reading {index}: {source}")]
    Imu {
        /// Index in the given readings.
        index: usize,
        /// Why.
        source: PreintegrationError,
    },
    /// No specific force to level from (no readings in the level window, or zero/non-finite).
    #[error("cannot level: no usable specific force in the first {window_s} s")]
    CannotLevel {
        /// The window.
        window_s: f64,
    },
    /// The velocity did not change enough to see ψ.
    #[error(
        "yaw unobservable: horizontal velocity change {imu_mps:.3} m/s (IMU) / {gnss_mps:.3} m/s (GNSS), \
         {need_mps} m/s needed"
    )]
    YawUnobservable {
        /// RMS of the IMU velocity change about its mean.
        imu_mps: f64,
        /// RMS of the GNSS velocity about its mean.
        gnss_mps: f64,
        /// `min_excitation_mps`.
        need_mps: f64,
    },
}

/// The ψ fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct YawFit {
    /// ψ, rad, in (−π, π].
    pub yaw_rad: f64,
    /// Its standard deviation from the residuals, rad.
    pub yaw_sigma_rad: f64,
    /// The odometry-frame velocity at the first fix, m/s.
    pub velocity_odom_mps: Vector3<f64>,
    /// Orientation (odometry from body) at the first fix.
    pub rotation: Rotation3<f64>,
    /// RMS of the horizontal velocity residuals (about their mean and trend) with ψ applied, m/s.
    pub residual_rms_mps: f64,
    /// RMS of the horizontal IMU velocity change about its mean, m/s.
    pub excitation_mps: f64,
    /// Velocities used.
    pub epochs: usize,
}

/// Roll and pitch (yaw zero) of the body from a mean specific force (which points up).
pub fn level_rotation(mean_specific_force: &Vector3<f64>) -> Option<Rotation3<f64>> {
    if !(mean_specific_force.iter().all(|v| v.is_finite()) && mean_specific_force.norm() > 1e-3) {
        return None;
    }
    let tilt = Rotation3::rotation_between(mean_specific_force, &Vector3::z())
        .unwrap_or_else(|| Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI));
    // Remove the yaw `rotation_between` may add: the odometry yaw is the body's.
    let x = tilt * Vector3::x();
    let yaw = x.y.atan2(x.x);
    Some(Rotation3::from_axis_angle(&Vector3::z_axis(), -yaw) * tilt)
}

/// The mean specific force over `[t0_s, t0_s + window_s]`.
fn level_from(imu: &[ImuReading], t0_s: f64, window_s: f64) -> Option<Rotation3<f64>> {
    let (sum, n) = imu
        .iter()
        .filter(|(t, a, _)| *t >= t0_s && *t <= t0_s + window_s && a.iter().all(|v| v.is_finite()))
        .fold((Vector3::zeros(), 0usize), |(s, n), (_, a, _)| (s + a, n + 1));
    if n == 0 {
        return None;
    }
    level_rotation(&(sum / n as f64))
}

/// ψ from GNSS velocities `(time s, ENU velocity m/s)` (increasing times) and the IMU readings
/// between them, starting from orientation `rotation` (odometry from body) at the first
/// velocity's time. The IMU is integrated at zero bias.
pub fn fit_yaw(
    velocities_enu: &[(f64, Vector3<f64>)],
    imu: &[ImuReading],
    rotation: &Rotation3<f64>,
    noise: ImuNoise,
    config: &InitConfig,
) -> Result<YawFit, InitError> {
    config.validate().map_err(InitError::BadConfig)?;
    let need = config.min_epochs;
    if velocities_enu.len() < need {
        return Err(InitError::NotEnoughEpochs { have: velocities_enu.len(), need });
    }
    let (Some(&(t0, _)), Some(&(t_end, _))) = (velocities_enu.first(), velocities_enu.last()) else {
        return Err(InitError::NotEnoughEpochs { have: 0, need });
    };
    // The readings must reach the last epoch; gaps (a late start included) are checked below.
    if imu.last().is_none_or(|(t, ..)| *t < t_end) {
        return Err(InitError::ImuGap { from_s: imu.last().map_or(t0, |(t, ..)| t.max(t0)), to_s: t_end });
    }
    let first_after = imu.partition_point(|(t, ..)| *t <= t0);
    let g = Vector3::new(0.0, 0.0, -config.gravity_mps2);
    let bias = ImuBias::default();
    let start = NavState { rotation: *rotation, velocity: Vector3::zeros(), position: Vector3::zeros() };
    let mut pim = Preintegrated::new(noise, bias);
    let mut last = t0;
    let mut j = first_after;
    let mut changes: Vec<Vector3<f64>> = Vec::with_capacity(velocities_enu.len());
    let mut max_gap = 0.0f64;
    for (k, &(t, _)) in velocities_enu.iter().enumerate() {
        if k > 0 && t <= last {
            return Err(InitError::TimeNotIncreasing { index: k, time_s: t });
        }
        while let Some((ti, a, w)) = imu.get(j) {
            if *ti > t {
                break;
            }
            if *ti > last {
                max_gap = max_gap.max(ti - last);
                pim.integrate(a, w, ti - last).map_err(|source| InitError::Imu { index: j, source })?;
                last = *ti;
            }
            j += 1;
        }
        if t > last
            && let Some((_, a, w)) = imu.get(j)
        {
            max_gap = max_gap.max(t - last);
            pim.integrate(a, w, t - last).map_err(|source| InitError::Imu { index: j, source })?;
            last = t;
        }
        changes.push(pim.predict(&start, &bias, &g).velocity);
    }
    if max_gap > 0.5 {
        return Err(InitError::ImuGap { from_s: t0, to_s: t_end });
    }
    let n = changes.len() as f64;
    let times: Vec<f64> = velocities_enu.iter().map(|(t, _)| t - t0).collect();
    let vs: Vec<Vector3<f64>> = velocities_enu.iter().map(|(_, v)| *v).collect();
    // Observability on the velocities themselves (about their mean and trend).
    let (detrend_d, _) = detrend(&changes, &times, config.remove_drift);
    let (detrend_v, _) = detrend(&vs, &times, config.remove_drift);
    let d2: f64 = detrend_d.iter().map(|d| d.xy().norm_squared()).sum();
    let v2: f64 = detrend_v.iter().map(|v| v.xy().norm_squared()).sum();
    let (imu_mps, gnss_mps) = ((d2 / n).sqrt(), (v2 / n).sqrt());
    if !(imu_mps >= config.min_excitation_mps && gnss_mps >= config.min_excitation_mps) {
        return Err(InitError::YawUnobservable { imu_mps, gnss_mps, need_mps: config.min_excitation_mps });
    }
    // ψ from the increments between consecutive epochs, so that the zero-bias integration error
    // does not accumulate over the span; a drift proportional to the interval (bias, tilt) is
    // projected out.
    let steps: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
    let inc_d = project_out(&changes.windows(2).map(|w| w[1] - w[0]).collect::<Vec<_>>(), &steps, config.remove_drift);
    let inc_v = project_out(&vs.windows(2).map(|w| w[1] - w[0]).collect::<Vec<_>>(), &steps, config.remove_drift);
    let (mut dot, mut cross, mut i2) = (0.0, 0.0, 0.0);
    for (d, v) in inc_d.iter().zip(&inc_v) {
        let (dd, vv) = (d.xy(), v.xy());
        dot += dd.dot(&vv);
        cross += dd.x * vv.y - dd.y * vv.x;
        i2 += dd.norm_squared();
    }
    if i2.is_nan() || i2 <= 0.0 {
        return Err(InitError::YawUnobservable { imu_mps, gnss_mps, need_mps: config.min_excitation_mps });
    }
    let yaw = cross.atan2(dot);
    let rz = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw);
    let ri2: f64 = inc_d.iter().zip(&inc_v).map(|(d, v)| (v - rz * d).xy().norm_squared()).sum();
    // 2(n−1) horizontal increment equations; ψ (and the horizontal drift) estimated.
    let unknowns = if config.remove_drift { 3.0 } else { 1.0 };
    let dof = (2.0 * (n - 1.0) - unknowns).max(1.0);
    let yaw_sigma = (ri2 / dof).sqrt() / i2.sqrt();
    let r2: f64 = detrend_d.iter().zip(&detrend_v).map(|(d, v)| (v - rz * d).xy().norm_squared()).sum();
    // The ENU velocity the IMU does not explain, at the first epoch: v₀ (rotated).
    let rest: Vec<Vector3<f64>> = vs.iter().zip(&changes).map(|(v, d)| v - rz * d).collect();
    let (_, (mean, slope, mean_t)) = detrend(&rest, &times, config.remove_drift);
    let v0 = rz.inverse() * (mean - slope * mean_t);
    Ok(YawFit {
        yaw_rad: yaw,
        yaw_sigma_rad: yaw_sigma,
        velocity_odom_mps: v0,
        rotation: *rotation,
        residual_rms_mps: (r2 / n).sqrt(),
        excitation_mps: imu_mps,
        epochs: changes.len(),
    })
}

/// The residuals of `x` after removing its mean (and, with `drift`, its trend in `t`), and
/// (mean, slope, mean time).
#[allow(clippy::type_complexity)]
fn detrend(x: &[Vector3<f64>], t: &[f64], drift: bool) -> (Vec<Vector3<f64>>, (Vector3<f64>, Vector3<f64>, f64)) {
    let n = x.len().max(1) as f64;
    let mean = x.iter().sum::<Vector3<f64>>() / n;
    let mean_t = t.iter().sum::<f64>() / n;
    let stt: f64 = t.iter().map(|ti| (ti - mean_t).powi(2)).sum();
    let slope = if drift && stt > 0.0 {
        x.iter().zip(t).map(|(xi, ti)| (xi - mean) * (ti - mean_t)).sum::<Vector3<f64>>() / stt
    } else {
        Vector3::zeros()
    };
    let res = x.iter().zip(t).map(|(xi, ti)| xi - mean - slope * (ti - mean_t)).collect();
    (res, (mean, slope, mean_t))
}

/// `x` less its least-squares component along `w` (per axis) when `drift`.
fn project_out(x: &[Vector3<f64>], w: &[f64], drift: bool) -> Vec<Vector3<f64>> {
    let ww: f64 = w.iter().map(|v| v * v).sum();
    if !drift || ww.is_nan() || ww <= 0.0 {
        return x.to_vec();
    }
    let c = x.iter().zip(w).map(|(xi, wi)| xi * *wi).sum::<Vector3<f64>>() / ww;
    x.iter().zip(w).map(|(xi, wi)| xi - c * *wi).collect()
}

/// A window ready for the tightly coupled solve.
#[derive(Debug, Clone, PartialEq)]
pub struct Initialization {
    /// The first keyframe (at the anchor epoch) and ψ, with their sigmas.
    pub prior: InitialPrior,
    /// The ENU anchor at the first good SPP fix.
    pub geometry: GnssGeometry,
    /// The index, in the given epochs, of the anchor epoch: the window starts there.
    pub first_epoch: usize,
    /// The anchor fix.
    pub anchor_fix: SppSolution,
    /// The ψ fit.
    pub yaw: YawFit,
}

/// Initializes from the first raw GNSS epochs and the IMU over them: SPP (with Doppler
/// velocity) on each epoch, the ENU anchor at the first fix of at least `min_satellites`,
/// then [`fit_yaw`] over the good epochs from there. Epochs before the first IMU reading are
/// left out. `rotation` is the body orientation (odometry from body; its yaw defines the
/// odometry frame) at the first epoch the IMU covers; `None` levels it from the specific force
/// (the platform must be still for `level_window_s` from then).
pub fn initialize(
    epochs: &[ObservationEpoch],
    store: &EphemerisStore,
    imu: &[ImuReading],
    rotation: Option<Rotation3<f64>>,
    spp: &SppConfig,
    noise: ImuNoise,
    config: &InitConfig,
) -> Result<Initialization, InitError> {
    config.validate().map_err(InitError::BadConfig)?;
    spp.validate().map_err(|e| InitError::BadConfig(format!("spp: {e}")))?;
    let need = config.min_epochs;
    if epochs.len() < need {
        return Err(InitError::NotEnoughEpochs { have: epochs.len(), need });
    }
    let mut seed = None;
    let mut good: Vec<(usize, SppSolution, Vector3<f64>)> = Vec::new();
    let mut most_satellites = 0;
    let mut last_error = String::from("none");
    let mut anchor: Option<EnuFrame> = None;
    // Epochs before the first IMU reading cannot be propagated: left out.
    let imu_start = imu.first().map_or(f64::INFINITY, |(t, ..)| *t);
    let covered = |e: &ObservationEpoch| e.time.is_some_and(|t| t.secs_since_epoch() >= imu_start);
    for (i, e) in epochs.iter().enumerate() {
        if !covered(e) {
            continue;
        }
        match solve_epoch(e, store, spp, seed) {
            Ok(s) => {
                seed = Some(s.position_ecef);
                most_satellites = most_satellites.max(s.satellites.len());
                let Some(v) = s.velocity_ecef else { continue };
                if s.satellites.len() < config.min_satellites {
                    continue;
                }
                if anchor.is_none() {
                    let Some(origin) = Geodetic::from_ecef(&s.position_ecef) else { continue };
                    anchor = Some(EnuFrame::new(origin));
                }
                let Some(frame) = &anchor else { continue };
                good.push((i, s.clone(), frame.enu_from_ecef() * v));
            }
            Err(err) => last_error = err.to_string(),
        }
    }
    let (Some(frame), Some((first_epoch, anchor_fix, _))) = (anchor, good.first().cloned()) else {
        return Err(InitError::TooFewSatellites {
            good: 0,
            need,
            need_satellites: config.min_satellites,
            most_satellites,
            last_error,
        });
    };
    if good.len() < need {
        return Err(InitError::TooFewSatellites {
            good: good.len(),
            need,
            need_satellites: config.min_satellites,
            most_satellites,
            last_error,
        });
    }
    let t0 = epochs.iter().find(|e| covered(e)).and_then(|e| e.time).map(|t| t.secs_since_epoch());
    let t_anchor = anchor_fix.time.secs_since_epoch();
    let rotation0 = match rotation {
        Some(r) => r,
        None => level_from(imu, t0.unwrap_or(t_anchor), config.level_window_s)
            .ok_or(InitError::CannotLevel { window_s: config.level_window_s })?,
    };
    // The orientation at the anchor: propagate the gyro from the first epoch.
    let rotation_anchor = match t0 {
        Some(t0) if t_anchor > t0 => {
            let mut pim = Preintegrated::new(noise, ImuBias::default());
            let mut last = t0;
            for (index, (t, a, w)) in imu.iter().enumerate() {
                if *t <= last {
                    continue;
                }
                let end = t.min(t_anchor);
                pim.integrate(a, w, end - last).map_err(|source| InitError::Imu { index, source })?;
                last = end;
                if last >= t_anchor {
                    break;
                }
            }
            let g = Vector3::new(0.0, 0.0, -config.gravity_mps2);
            let s = NavState { rotation: rotation0, velocity: Vector3::zeros(), position: Vector3::zeros() };
            pim.predict(&s, &ImuBias::default(), &g).rotation
        }
        _ => rotation0,
    };
    let velocities: Vec<(f64, Vector3<f64>)> = good.iter().map(|(_, s, v)| (s.time.secs_since_epoch(), *v)).collect();
    let yaw = fit_yaw(&velocities, imu, &rotation_anchor, noise, config)?;
    let geometry = GnssGeometry { anchor: frame, lever_arm_body_m: Vector3::from(config.lever_arm_body_m) };
    let prior = InitialPrior {
        stamp_s: t_anchor,
        // The antenna, not the body, is at the anchor.
        nav: NavState {
            rotation: rotation_anchor,
            velocity: yaw.velocity_odom_mps,
            position: -(rotation_anchor * geometry.lever_arm_body_m),
        },
        nav_sigmas: config.nav_sigmas,
        bias: ImuBias::default(),
        bias_sigmas: config.bias_sigmas,
        yaw_rad: yaw.yaw_rad,
        yaw_sigma: (yaw.yaw_sigma_rad * config.yaw_sigma_scale).max(config.yaw_sigma_floor_rad),
    };
    Ok(Initialization { prior, geometry, first_epoch, anchor_fix, yaw })
}

/// Why the visual–inertial alignment failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ViInitError {
    /// Fewer keyframes than the alignment needs, or a preintegration count that does not match.
    #[error(
        "visual-inertial alignment: {have} keyframes and {pims} preintegrations given, at least {need} keyframes and one preintegration between each pair needed"
    )]
    NotEnoughKeyframes {
        /// Keyframes given.
        have: usize,
        /// Preintegrations given.
        pims: usize,
        /// Keyframes needed.
        need: usize,
    },
    /// A pose or preintegration was not finite, or an interval was not positive.
    #[error("visual-inertial alignment: keyframe {index}: {what}")]
    Invalid {
        /// Keyframe (or interval) index.
        index: usize,
        /// What was wrong.
        what: &'static str,
    },
    /// A least-squares system was singular (no rotation, no motion).
    #[error("visual-inertial alignment: the {what} system is singular")]
    Singular {
        /// Which system.
        what: &'static str,
    },
    /// The unconstrained gravity's magnitude is far from the configured one: the visual poses
    /// and the IMU disagree (wrong scale, wrong extrinsic, bad tracking).
    #[error("visual-inertial alignment: gravity magnitude {found_mps2:.3} m/s², expected {expected_mps2:.3}")]
    GravityMagnitude {
        /// Found.
        found_mps2: f64,
        /// `gravity_mps2`.
        expected_mps2: f64,
    },
}

/// The result of [`align_visual_inertial`]: everything in the visual frame `v` (the frame the
/// keyframe poses are given in, metric from depth).
#[derive(Debug, Clone, PartialEq)]
pub struct ViAlignment {
    /// The gyroscope bias, rad/s.
    pub gyro_bias: Vector3<f64>,
    /// Gravity in the visual frame, of magnitude `gravity_mps2`, m/s².
    pub gravity_visual_mps2: Vector3<f64>,
    /// The magnitude of the unconstrained least-squares gravity (before it was fixed to
    /// `gravity_mps2`), m/s²: a consistency check of scale and extrinsic.
    pub unconstrained_gravity_mps2: f64,
    /// Each keyframe's body velocity in the visual frame, m/s.
    pub velocities_visual_mps: Vec<Vector3<f64>>,
    /// `world_from_visual`: the smallest rotation taking gravity to `(0, 0, −g)` (a gravity-aligned
    /// frame whose yaw is the visual frame's).
    pub world_from_visual: Rotation3<f64>,
    /// RMS of the position/velocity residuals of the final velocity solve (m, m/s mixed).
    pub residual_rms: f64,
}

/// Visual–inertial alignment as VINS-Mono does it, with metric translations (RGB-D depth gives
/// the scale, so no scale unknown):
///
/// 1. **Gyroscope bias** from the keyframe rotations against the preintegrated rotations:
///    minimize `Σ ‖log(ΔR_ij(b_g)ᵀ · R_iᵀ R_j)‖²` with `ΔR_ij(b_g) ≈ ΔR_ij · exp(J_bg δb_g)`
///    (Gauss–Newton, three iterations on the first-order corrected deltas).
/// 2. **Velocities and gravity** by linear least squares over the keyframe pairs, with the
///    preintegrations re-integrated at that gyro bias (zero accelerometer bias):
///    `p_j − p_i − R_i Δp_ij = v_i Δt + ½ g Δt²` and `v_j − v_i − g Δt = R_i Δv_ij`.
/// 3. **Gravity refinement**: `|g|` is fixed to `gravity_mps2` and the direction refined on its
///    2-D tangent space with the velocities (four iterations), as VINS-Mono's `RefineGravity`.
///
/// `poses[k]` is keyframe k's body pose `(visual_from_body rotation, body position)`;
/// `pims[k]` the preintegration from keyframe k to k + 1 (any linearization bias).
pub fn align_visual_inertial(
    poses: &[(Rotation3<f64>, Vector3<f64>)],
    pims: &[Preintegrated],
    gravity_mps2: f64,
    max_gravity_error_mps2: f64,
) -> Result<ViAlignment, ViInitError> {
    use nalgebra::{DMatrix, DVector, Matrix3};
    let n = poses.len();
    if n < 3 || pims.len() + 1 != n {
        return Err(ViInitError::NotEnoughKeyframes { have: n, pims: pims.len(), need: 3 });
    }
    for (index, (r, p)) in poses.iter().enumerate() {
        if !(r.matrix().iter().all(|v| v.is_finite()) && p.iter().all(|v| v.is_finite())) {
            return Err(ViInitError::Invalid { index, what: "non-finite pose" });
        }
    }
    for (index, pim) in pims.iter().enumerate() {
        if !(pim.dt_s().is_finite() && pim.dt_s() > 0.0) {
            return Err(ViInitError::Invalid { index, what: "preintegration interval not positive" });
        }
    }
    // 1. Gyro bias.
    let mut bg = pims.first().map_or_else(Vector3::zeros, |p| p.bias().gyro);
    for _ in 0..3 {
        let mut h = Matrix3::zeros();
        let mut g = Vector3::zeros();
        for (k, pim) in pims.iter().enumerate() {
            let (ri, rj) = (&poses[k].0, &poses[k + 1].0);
            let bias = ImuBias { accel: pim.bias().accel, gyro: bg };
            let (dr, _, _) = pim.corrected_deltas(&bias);
            let r = crate::so3::log(&(dr.inverse() * ri.inverse() * rj));
            // d/dδbg of log(exp(−Jδ)·E) ≈ −J; the first-order corrected ΔR already holds
            // the current bg, so J is the Jacobian about the linearization bias.
            let j = pim.bias_jacobians().d_r_d_bg;
            h += j.transpose() * j;
            g += j.transpose() * r;
        }
        let Some(delta) = h.cholesky().map(|c| c.solve(&g)) else {
            return Err(ViInitError::Singular { what: "gyro bias" });
        };
        bg += delta;
        if delta.norm() < 1e-12 {
            break;
        }
    }
    let bias = ImuBias { accel: Vector3::zeros(), gyro: bg };
    let pims: Vec<Preintegrated> = pims
        .iter()
        .map(|p| {
            let mut q = p.clone();
            q.reintegrate(bias);
            q
        })
        .collect();
    // 2. Velocities and gravity, unconstrained. Unknowns: v_0..v_{n−1}, g.
    let dim = 3 * n + 3;
    let rows = 6 * (n - 1);
    let build = |g_fixed: Option<(&Vector3<f64>, &nalgebra::Matrix3x2<f64>)>| {
        let cols = if g_fixed.is_some() { 3 * n + 2 } else { dim };
        let mut a = DMatrix::<f64>::zeros(rows, cols);
        let mut b = DVector::<f64>::zeros(rows);
        for (k, pim) in pims.iter().enumerate() {
            let dt = pim.dt_s();
            let (ri, pi) = (poses[k].0.matrix(), poses[k].1);
            let pj = poses[k + 1].1;
            let r0 = 6 * k;
            let eye = Matrix3::<f64>::identity();
            // Position: v_i dt + ½ g dt² = p_j − p_i − R_i Δp.
            a.fixed_view_mut::<3, 3>(r0, 3 * k).copy_from(&(eye * dt));
            let mut bp = pj - pi - ri * pim.delta_p();
            // Velocity: v_j − v_i − g dt = R_i Δv.
            a.fixed_view_mut::<3, 3>(r0 + 3, 3 * k).copy_from(&(-eye));
            a.fixed_view_mut::<3, 3>(r0 + 3, 3 * (k + 1)).copy_from(&eye);
            let mut bv = ri * pim.delta_v();
            match g_fixed {
                None => {
                    a.fixed_view_mut::<3, 3>(r0, 3 * n).copy_from(&(eye * (0.5 * dt * dt)));
                    a.fixed_view_mut::<3, 3>(r0 + 3, 3 * n).copy_from(&(-eye * dt));
                }
                Some((g0, basis)) => {
                    bp -= g0 * (0.5 * dt * dt);
                    bv += g0 * dt;
                    a.fixed_view_mut::<3, 2>(r0, 3 * n).copy_from(&(basis * (0.5 * dt * dt)));
                    a.fixed_view_mut::<3, 2>(r0 + 3, 3 * n).copy_from(&(-basis * dt));
                }
            }
            b.fixed_rows_mut::<3>(r0).copy_from(&bp);
            b.fixed_rows_mut::<3>(r0 + 3).copy_from(&bv);
        }
        (a, b)
    };
    let solve = |a: &DMatrix<f64>, b: &DVector<f64>, what: &'static str| {
        let ata = a.transpose() * a;
        let atb = a.transpose() * b;
        let x = ata.cholesky().map(|c| c.solve(&atb)).ok_or(ViInitError::Singular { what })?;
        let rms = ((a * &x - b).norm_squared() / b.len() as f64).sqrt();
        Ok::<_, ViInitError>((x, rms))
    };
    let (a, b) = build(None);
    let (x, _) = solve(&a, &b, "velocity-gravity")?;
    let g_free = Vector3::new(x[3 * n], x[3 * n + 1], x[3 * n + 2]);
    let found = g_free.norm();
    if !(found.is_finite() && (found - gravity_mps2).abs() <= max_gravity_error_mps2) {
        return Err(ViInitError::GravityMagnitude { found_mps2: found, expected_mps2: gravity_mps2 });
    }
    // 3. Refine the direction with |g| fixed.
    let mut g0 = g_free * (gravity_mps2 / found);
    let mut x = x;
    let mut rms = 0.0;
    for _ in 0..4 {
        let dir = g0.normalize();
        let tmp = if dir.x.abs() < 0.9 { Vector3::x() } else { Vector3::z() };
        let b1 = (tmp - dir * dir.dot(&tmp)).normalize();
        let b2 = dir.cross(&b1);
        let basis = nalgebra::Matrix3x2::from_columns(&[b1, b2]);
        let (a, b) = build(Some((&g0, &basis)));
        let (xr, r) = solve(&a, &b, "gravity refinement")?;
        let w = nalgebra::Vector2::new(xr[3 * n], xr[3 * n + 1]);
        g0 = (g0 + basis * w).normalize() * gravity_mps2;
        x = xr;
        rms = r;
    }
    let velocities = (0..n).map(|k| Vector3::new(x[3 * k], x[3 * k + 1], x[3 * k + 2])).collect();
    let down = Vector3::new(0.0, 0.0, -1.0);
    let world_from_visual = Rotation3::rotation_between(&g0, &down)
        .unwrap_or_else(|| Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI));
    Ok(ViAlignment {
        gyro_bias: bg,
        gravity_visual_mps2: g0,
        unconstrained_gravity_mps2: found,
        velocities_visual_mps: velocities,
        world_from_visual,
        residual_rms: rms,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use chiro_types::GpsTime;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn gauss(rng: &mut ChaCha8Rng) -> f64 {
        let u1: f64 = rng.random_range(f64::MIN_POSITIVE..1.0);
        let u2: f64 = rng.random_range(0.0..1.0);
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
    fn gauss3(rng: &mut ChaCha8Rng, s: f64) -> Vector3<f64> {
        Vector3::new(gauss(rng), gauss(rng), gauss(rng)) * s
    }

    const G: f64 = 9.81;

    /// A trajectory in the odometry frame: heading θ(t), a constant tilt, velocity v(t).
    struct Motion {
        heading: fn(f64) -> f64,
        heading_rate: fn(f64) -> f64,
        velocity: fn(f64) -> Vector3<f64>,
        accel: fn(f64) -> Vector3<f64>,
    }

    fn tilt() -> Rotation3<f64> {
        Rotation3::from_euler_angles(0.03, -0.02, 0.0)
    }
    fn rotation(m: &Motion, t: f64) -> Rotation3<f64> {
        Rotation3::from_axis_angle(&Vector3::z_axis(), (m.heading)(t)) * tilt()
    }

    /// 200 Hz readings over [0, duration] (each evaluated at the middle of the interval it
    /// holds over) with biases and white noise; 1 Hz GNSS velocities `Rz(ψ)·v(t)` with noise.
    fn simulate(
        m: &Motion,
        yaw: f64,
        duration_s: f64,
        seed: u64,
        noisy: bool,
    ) -> (Vec<ImuReading>, Vec<(f64, Vector3<f64>)>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let dt = 0.005;
        let amp = if noisy { 1.0 } else { 0.0 };
        let (ba, bg) = (Vector3::new(0.02, -0.01, 0.03) * amp, Vector3::new(2e-4, -1e-4, 1e-4) * amp);
        let n = (duration_s / dt).round() as usize;
        let mut imu = Vec::with_capacity(n + 1);
        for i in 0..=n {
            let t = i as f64 * dt;
            let tm = t - 0.5 * dt;
            let r = rotation(m, tm);
            let f = r.inverse() * ((m.accel)(tm) + Vector3::new(0.0, 0.0, G)) + ba + gauss3(&mut rng, 0.02 * amp);
            let w = tilt().inverse() * Vector3::new(0.0, 0.0, (m.heading_rate)(tm)) + bg + gauss3(&mut rng, 1e-3 * amp);
            imu.push((t, f, w));
        }
        let rz = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw);
        let gnss = (0..=duration_s as usize)
            .map(|k| {
                let t = k as f64;
                (t, rz * (m.velocity)(t) + gauss3(&mut rng, 0.05 * amp))
            })
            .collect();
        (imu, gnss)
    }

    fn walk() -> Motion {
        Motion {
            heading: |t| 0.2 * t + 0.3 * (0.5 * t).sin(),
            heading_rate: |t| 0.2 + 0.15 * (0.5 * t).cos(),
            velocity: |t| Vector3::new(1.5 * (0.4 * t).sin(), 1.2 * (1.0 - (0.3 * t).cos()), 0.1 * t.sin()),
            accel: |t| Vector3::new(0.6 * (0.4 * t).cos(), 0.36 * (0.3 * t).sin(), 0.1 * t.cos()),
        }
    }

    fn wrap(a: f64) -> f64 {
        (a + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI
    }

    #[test]
    fn known_yaw_is_recovered_on_a_synthetic_walk() {
        let m = walk();
        let config = InitConfig::default();
        // Exact readings: ψ and v₀ to the integration error.
        let (imu, gnss) = simulate(&m, 1.1, 10.0, 0, false);
        let fit = fit_yaw(&gnss, &imu, &rotation(&m, 0.0), ImuNoise::default(), &config).unwrap();
        eprintln!(
            "noise-free: psi error {:.2e} rad, v0 error {:.2e} m/s",
            (fit.yaw_rad - 1.1).abs(),
            (fit.velocity_odom_mps - (m.velocity)(0.0)).norm()
        );
        assert!((fit.yaw_rad - 1.1).abs() < 1e-3 && fit.residual_rms_mps < 1e-2, "{fit:?}");
        assert!((fit.velocity_odom_mps - (m.velocity)(0.0)).norm() < 1e-2, "{fit:?}");
        let mut worst = 0.0f64;
        for (seed, yaw) in [(1, 1.1), (2, -2.5), (3, 3.0), (4, -0.4)] {
            let (imu, gnss) = simulate(&m, yaw, 10.0, seed, true);
            let fit = fit_yaw(&gnss, &imu, &rotation(&m, 0.0), ImuNoise::default(), &config).unwrap();
            let err = wrap(fit.yaw_rad - yaw).abs();
            eprintln!(
                "psi {yaw}: fit {:.4} rad (error {err:.4}, sigma {:.4}), residual RMS {:.3} m/s, excitation {:.2} m/s",
                fit.yaw_rad, fit.yaw_sigma_rad, fit.residual_rms_mps, fit.excitation_mps
            );
            worst = worst.max(err);
            // 0.02 m/s² accel bias, 2e-4 rad/s gyro bias, 0.05 m/s velocity noise: about a
            // hundredth of a radian, well inside the prior the window gets.
            assert!(err < 0.03, "psi {yaw}: error {err} rad");
            let prior_sigma = (fit.yaw_sigma_rad * config.yaw_sigma_scale).max(config.yaw_sigma_floor_rad);
            assert!(err < prior_sigma, "error {err} vs prior sigma {prior_sigma}");
            assert!((fit.velocity_odom_mps - (m.velocity)(0.0)).xy().norm() < 0.2, "{:?}", fit.velocity_odom_mps);
            assert_eq!(fit.epochs, 11);
        }
        eprintln!("worst psi error {worst:.4} rad");
    }

    #[test]
    fn static_start_is_yaw_unobservable() {
        let still = Motion {
            heading: |_| 0.7,
            heading_rate: |_| 0.0,
            velocity: |_| Vector3::zeros(),
            accel: |_| Vector3::zeros(),
        };
        let (imu, gnss) = simulate(&still, 0.5, 10.0, 7, true);
        let err = fit_yaw(&gnss, &imu, &rotation(&still, 0.0), ImuNoise::default(), &InitConfig::default());
        assert!(matches!(err, Err(InitError::YawUnobservable { .. })), "{err:?}");
        // Constant velocity, no turn: the velocity never changes either.
        let cruise = Motion {
            heading: |_| 0.0,
            heading_rate: |_| 0.0,
            velocity: |_| Vector3::new(1.3, 0.0, 0.0),
            accel: |_| Vector3::zeros(),
        };
        let (imu, gnss) = simulate(&cruise, 0.5, 10.0, 8, true);
        let err = fit_yaw(&gnss, &imu, &rotation(&cruise, 0.0), ImuNoise::default(), &InitConfig::default());
        assert!(matches!(err, Err(InitError::YawUnobservable { .. })), "{err:?}");
    }

    #[test]
    fn bad_inputs_give_typed_errors() {
        let m = walk();
        let (imu, gnss) = simulate(&m, 0.3, 10.0, 9, true);
        let r = rotation(&m, 0.0);
        let cfg = InitConfig::default();
        let noise = ImuNoise::default();
        assert!(matches!(
            fit_yaw(&gnss[..3], &imu, &r, noise, &cfg),
            Err(InitError::NotEnoughEpochs { have: 3, need: 5 })
        ));
        // The IMU stops at 5 s.
        let short: Vec<ImuReading> = imu.iter().filter(|(t, ..)| *t < 5.0).copied().collect();
        assert!(matches!(fit_yaw(&gnss, &short, &r, noise, &cfg), Err(InitError::ImuGap { .. })));
        // A hole of 2 s.
        let holed: Vec<ImuReading> = imu.iter().filter(|(t, ..)| !(3.0..5.0).contains(t)).copied().collect();
        assert!(matches!(fit_yaw(&gnss, &holed, &r, noise, &cfg), Err(InitError::ImuGap { .. })));
        let mut nan = imu.clone();
        nan[300].1.x = f64::NAN;
        assert!(matches!(fit_yaw(&gnss, &nan, &r, noise, &cfg), Err(InitError::Imu { index: 300, .. })));
        let mut backwards = gnss.clone();
        backwards.swap(4, 5);
        assert!(matches!(
            fit_yaw(&backwards, &imu, &r, noise, &cfg),
            Err(InitError::TimeNotIncreasing { index: 5, .. })
        ));
        assert!(InitConfig::default().validate().is_ok());
        assert!(InitConfig { min_epochs: 2, ..InitConfig::default() }.validate().is_err());
        assert!(InitConfig { min_satellites: 3, ..InitConfig::default() }.validate().is_err());
        assert!(InitConfig { nav_sigmas: [0.0; 9], ..InitConfig::default() }.validate().is_err());
        let bad = InitConfig { min_excitation_mps: f64::NAN, ..InitConfig::default() };
        assert!(matches!(fit_yaw(&gnss, &imu, &r, noise, &bad), Err(InitError::BadConfig(_))));
        // Raw epochs without satellites: no fix at all.
        let epochs: Vec<ObservationEpoch> = (0..6)
            .map(|k| ObservationEpoch {
                time: GpsTime::from_secs_since_epoch(1.4e9 + k as f64),
                observations: Vec::new(),
            })
            .collect();
        let store = EphemerisStore::new();
        let spp = SppConfig::default();
        let got = initialize(&epochs, &store, &imu, None, &spp, noise, &cfg);
        assert!(matches!(got, Err(InitError::TooFewSatellites { good: 0, .. })), "{got:?}");
        let got = initialize(&epochs[..2], &store, &imu, None, &spp, noise, &cfg);
        assert!(matches!(got, Err(InitError::NotEnoughEpochs { have: 2, need: 5 })), "{got:?}");
    }

    #[test]
    fn level_rotation_recovers_roll_and_pitch() {
        let r = tilt();
        let f = r.inverse() * Vector3::new(0.0, 0.0, G);
        let level = level_rotation(&f).unwrap();
        assert!(((level * f) - Vector3::new(0.0, 0.0, G)).norm() < 1e-9);
        let x = level * Vector3::x();
        assert!(x.y.abs() < 1e-12, "{x:?}");
        assert!(level_rotation(&Vector3::new(f64::NAN, 0.0, 1.0)).is_none());
        assert!(level_rotation(&Vector3::zeros()).is_none());
    }
}
