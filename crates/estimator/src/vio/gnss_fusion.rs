//! GNSS in the VIO driver ([`crate::driver::DriverMode::Vio`]): SPP fixes (position and Doppler
//! velocity, PDOP gate) feed the GNSS–VI alignment ([`super::gnss_align::GnssViAligner`])
//! online, and the driver's estimates go into the world ENU frame once it has a fit; with
//! [`VioGnssConfig::tightly_coupled`], the alignment's ψ and anchor then start the GNSS
//! factors of the visual window itself ([`super::Vio::couple_gnss`], [`super::Vio::push_gnss`]):
//! pseudoranges and Dopplers of each epoch on the keyframe nearest in time, receiver clock
//! bias and drift per constellation, ψ a window variable.
//!
//! Times: the VIO runs on the camera stamp scale ([`chiro_types::Stamp::as_secs_f64`], UTC
//! seconds since the Unix epoch); an epoch's GPS receive time goes onto it with
//! [`chiro_types::time::GpsTime::to_stamp`].

use std::collections::VecDeque;

use chiro_types::geo::{EnuFrame, Geodetic};
use chiro_types::gnss::ObservationEpoch;
use nalgebra::{Matrix3, Vector3};

use super::Vio;
use super::gnss_align::{GnssAlignConfig, GnssViAligner};
use crate::driver::Estimate;
use crate::gnss::{EphemerisStore, SppConfig, solve_epoch};
use crate::window::GnssGeometry;
use crate::window::gnss_input::{GnssInputConfig, measurements_from_epoch};

/// GNSS settings of the VIO ([`super::VioConfig::gnss`]).
#[derive(Debug, Clone, PartialEq)]
pub struct VioGnssConfig {
    /// `false` (the default): loosely coupled — the GNSS–VI alignment (ψ, anchor) from SPP
    /// fixes takes the VIO estimates into the world frame, the window has no GNSS factor.
    /// `true`: tightly coupled — once the alignment has a fit, every accepted epoch's
    /// pseudoranges and Dopplers go into the visual window on the keyframe nearest in time,
    /// with ψ a window variable started from the alignment (σ from the fit), so GNSS corrects
    /// the VIO inside the solve.
    pub tightly_coupled: bool,
    /// The alignment.
    pub align: GnssAlignConfig,
    /// SPP fixes with a larger PDOP are left out (6; the door shades most of the sky).
    pub max_pdop: f64,
    /// σ per axis of an SPP fix, m per unit of PDOP (0.5).
    pub fix_sigma_m: f64,
    /// σ per axis of a Doppler velocity, m/s (0.2).
    pub velocity_sigma_mps: f64,
    /// Tight coupling: an epoch farther than this from every keyframe of the window is not
    /// attached, s (0.5).
    pub max_keyframe_gap_s: f64,
    /// Tight coupling: σ per axis of the alignment's anchor, m (1). At coupling the window's
    /// marginal prior forgets its absolute position (a VIO gauge) by this much
    /// ([`crate::window::SlidingWindow::release_position_gauge`]), so the pseudoranges, not
    /// the alignment's first fit, place the trajectory.
    pub anchor_sigma_m: f64,
}

impl Default for VioGnssConfig {
    fn default() -> Self {
        VioGnssConfig {
            tightly_coupled: false,
            align: GnssAlignConfig::default(),
            max_pdop: 6.0,
            fix_sigma_m: 0.5,
            velocity_sigma_mps: 0.2,
            max_keyframe_gap_s: 0.5,
            anchor_sigma_m: 1.0,
        }
    }
}

impl VioGnssConfig {
    /// Checks ranges (NaN fails).
    pub fn validate(&self) -> Result<(), String> {
        self.align.validate()?;
        for (name, v) in [
            ("max_pdop", self.max_pdop),
            ("fix_sigma_m", self.fix_sigma_m),
            ("velocity_sigma_mps", self.velocity_sigma_mps),
            ("max_keyframe_gap_s", self.max_keyframe_gap_s),
            ("anchor_sigma_m", self.anchor_sigma_m),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("gnss.{name} {v} must be positive"));
            }
        }
        Ok(())
    }
}

/// Counters of the GNSS side of the VIO driver.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct VioGnssCounters {
    /// Epochs processed.
    pub epochs: u64,
    /// Epochs without an SPP fix (too few satellites indoors, no ephemeris).
    pub no_fix: u64,
    /// Fixes left out for their PDOP.
    pub pdop_rejected: u64,
    /// Fixes with no VIO position at their time (VIO not running yet).
    pub unpaired: u64,
    /// Fixes used by the alignment.
    pub aligned: u64,
    /// Fixes rejected by the alignment's gate.
    pub gated: u64,
    /// Epochs given to the window (tight coupling).
    pub tight_epochs: u64,
}

/// `world_from_odom`: `p_world = rotation·p_odom + translation`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct WorldFromOdom {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
}

/// The driver's GNSS state in [`crate::driver::DriverMode::Vio`].
#[derive(Debug)]
pub(crate) struct VioGnssLink {
    cfg: VioGnssConfig,
    /// (VIO time, epoch), waiting for the IMU to reach them.
    queued: VecDeque<(f64, ObservationEpoch)>,
    /// (time, odometry position, odometry velocity) of the keyframe estimates, oldest first.
    history: VecDeque<(f64, Vector3<f64>, Vector3<f64>)>,
    aligner: GnssViAligner,
    world: Option<EnuFrame>,
    origin: Option<Geodetic>,
    prev_fix: Option<Vector3<f64>>,
    coupled: bool,
    counters: VioGnssCounters,
}

impl VioGnssLink {
    pub fn new(cfg: VioGnssConfig, origin: Option<Geodetic>) -> Result<Self, String> {
        cfg.validate()?;
        Ok(VioGnssLink {
            aligner: GnssViAligner::new(cfg.align.clone())?,
            cfg,
            queued: VecDeque::new(),
            history: VecDeque::new(),
            world: None,
            origin,
            prev_fix: None,
            coupled: false,
            counters: VioGnssCounters::default(),
        })
    }

    pub fn counters(&self) -> VioGnssCounters {
        self.counters
    }

    pub fn aligner(&self) -> &GnssViAligner {
        &self.aligner
    }

    /// The world frame, once the estimates are in it.
    pub fn world(&self) -> Option<&EnuFrame> {
        self.world_from_odom_possible().then_some(self.world.as_ref()).flatten()
    }

    fn world_from_odom_possible(&self) -> bool {
        self.coupled || self.aligner.alignment().is_some()
    }

    pub fn queue(&mut self, time_s: f64, epoch: ObservationEpoch) {
        self.queued.push_back((time_s, epoch));
        while self.queued.len() > 30 {
            self.queued.pop_front();
        }
    }

    /// Records a keyframe estimate (odometry frame) for pairing with later fixes.
    pub fn record(&mut self, e: &Estimate) {
        if self.history.back().is_some_and(|h| h.0 >= e.time_s) {
            return;
        }
        self.history.push_back((e.time_s, e.position_m, e.velocity_mps));
        while self.history.front().is_some_and(|h| e.time_s - h.0 > 20.0) {
            self.history.pop_front();
        }
    }

    /// The VIO position and velocity (odometry frame) at `t`: interpolated between keyframe
    /// estimates, or IMU-propagated past the newest.
    fn odom_at(&self, vio: &Vio, t: f64) -> Option<(Vector3<f64>, Vector3<f64>)> {
        let last = self.history.back()?;
        if t > last.0 {
            if let Some(x) = vio.predict(t) {
                return Some((x.position, x.velocity));
            }
            return (t - last.0 < 0.2).then(|| (last.1 + last.2 * (t - last.0), last.2));
        }
        let j = self.history.iter().position(|h| h.0 >= t)?;
        let b = self.history.get(j)?;
        if j == 0 {
            return (b.0 - t < 1e-6).then_some((b.1, b.2));
        }
        let a = self.history.get(j - 1)?;
        let u = (t - a.0) / (b.0 - a.0).max(1e-9);
        Some((a.1 + (b.1 - a.1) * u, a.2 + (b.2 - a.2) * u))
    }

    /// `world_from_odom` now: the window's ψ and anchor when tightly coupled, else the
    /// alignment's fit.
    pub fn world_from_odom(&self, vio: &Vio) -> Option<WorldFromOdom> {
        let world = self.world.as_ref()?;
        if self.coupled
            && let Some((geometry, psi)) = vio.gnss_coupling()
        {
            let r = world.enu_from_ecef() * geometry.anchor.enu_from_ecef().transpose() * rz(psi);
            return Some(WorldFromOdom { rotation: r, translation: world.to_enu(&geometry.anchor.origin_ecef()) });
        }
        let f = self.aligner.alignment()?;
        Some(WorldFromOdom { rotation: rz(f.yaw_rad), translation: f.translation_m })
    }

    /// `e` (odometry frame) in the world frame, once aligned.
    pub fn to_world(&self, vio: &Vio, mut e: Estimate) -> Estimate {
        let (Some(x), Some(world)) = (self.world_from_odom(vio), self.world.as_ref()) else { return e };
        let r = x.rotation;
        e.position_m = r * e.position_m + x.translation;
        e.velocity_mps = r * e.velocity_mps;
        let q = nalgebra::Rotation3::from_matrix_unchecked(r * e.orientation.to_rotation_matrix().matrix());
        e.orientation = nalgebra::UnitQuaternion::from_rotation_matrix(&q);
        e.position_covariance_m2 = e.position_covariance_m2.map(|p| r * p * r.transpose());
        e.geodetic = Geodetic::from_ecef(&world.to_ecef(&e.position_m));
        e
    }

    /// Processes the queued epochs up to `imu_s`: SPP, the alignment, and (tight) the window.
    pub fn poll(
        &mut self,
        vio: &mut Vio,
        store: &EphemerisStore,
        spp: &SppConfig,
        input: &GnssInputConfig,
        imu_s: f64,
    ) {
        while self.queued.front().is_some_and(|(t, _)| *t <= imu_s) {
            let Some((t, epoch)) = self.queued.pop_front() else { break };
            self.epoch(vio, store, spp, input, t, &epoch);
        }
    }

    fn epoch(
        &mut self,
        vio: &mut Vio,
        store: &EphemerisStore,
        spp: &SppConfig,
        input: &GnssInputConfig,
        t: f64,
        epoch: &ObservationEpoch,
    ) {
        self.counters.epochs += 1;
        let Ok(sol) = solve_epoch(epoch, store, spp, self.prev_fix) else {
            self.counters.no_fix += 1;
            return;
        };
        if !(sol.pdop.is_finite() && sol.pdop <= self.cfg.max_pdop) {
            self.counters.pdop_rejected += 1;
            return;
        }
        self.prev_fix = Some(sol.position_ecef);
        let world = match self.world {
            Some(w) => w,
            None => {
                let Some(origin) = self.origin.or_else(|| Geodetic::from_ecef(&sol.position_ecef)) else {
                    self.counters.no_fix += 1;
                    return;
                };
                *self.world.insert(EnuFrame::new(origin))
            }
        };
        let p = world.to_enu(&sol.position_ecef);
        let v = sol.velocity_ecef.map(|v| world.enu_from_ecef() * v);
        let Some((po, vo)) = self.odom_at(vio, t) else {
            self.counters.unpaired += 1;
            return;
        };
        let sigma = self.cfg.fix_sigma_m * sol.pdop.max(1.0);
        if self.coupled {
            // The window holds ψ now: gate the fix against the current world_from_odom.
            if let Some(x) = self.world_from_odom(vio)
                && (x.rotation * po + x.translation - p).norm() > self.cfg.align.gate_sigmas * sigma * 3f64.sqrt()
            {
                self.counters.gated += 1;
                return;
            }
        } else {
            match self.aligner.push_with_velocity(po, p, sigma, v.map(|v| (vo, v, self.cfg.velocity_sigma_mps))) {
                Ok(true) => self.counters.aligned += 1,
                Ok(false) => {
                    self.counters.gated += 1;
                    return;
                }
                Err(_) => {
                    self.counters.unpaired += 1;
                    return;
                }
            }
        }
        if !self.cfg.tightly_coupled {
            return;
        }
        if !self.coupled {
            let Some(fit) = self.aligner.alignment().copied() else { return };
            // The anchor: the world point of the odometry origin; p_ecef = anchor ⊕ Rz(ψ)·p.
            let Some(anchor) = Geodetic::from_ecef(&world.to_ecef(&fit.translation_m)) else { return };
            let geometry = GnssGeometry { anchor: EnuFrame::new(anchor), lever_arm_body_m: Vector3::zeros() };
            if vio.couple_gnss(geometry, fit.yaw_rad, fit.yaw_sigma_rad.max(1e-4)).is_err() {
                return;
            }
            self.coupled = true;
        }
        // Satellites the SPP dropped as outliers stay out of the window too.
        let kept = ObservationEpoch {
            time: epoch.time,
            observations: epoch.observations.iter().filter(|o| !sol.rejected.contains(&o.sat)).cloned().collect(),
        };
        let (ms, _) = measurements_from_epoch(&kept, store, &sol.position_ecef, input);
        if !ms.is_empty() && vio.push_gnss(t, ms) {
            self.counters.tight_epochs += 1;
        }
    }
}

fn rz(yaw: f64) -> Matrix3<f64> {
    let (s, c) = yaw.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}
