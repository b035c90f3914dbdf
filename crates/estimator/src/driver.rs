//! An online driver of the sliding window: IMU readings and raw GNSS epochs in, one estimate
//! per keyframe out. This is the code path `chiro run`'s estimator stage runs (and the one
//! `chiro demo`'s LDMF loop follows): a keyframe per GNSS epoch, the IMU preintegrated
//! between them (the reading at a time holds until the next), pseudorange and Doppler
//! factors when satellites are usable, IMU only otherwise, a solve, and marginalization of
//! the oldest keyframe once the window is full.
//!
//! Initialization is [`crate::window::init::initialize`] retried on the epochs seen so far
//! (up to [`DriverConfig::init_max_epochs`], the oldest dropped beyond it) until it succeeds;
//! the buffered epochs from its anchor on are then replayed into the window, so the first
//! estimates come out together. Until then [`Driver::status`] says why not (no estimate is
//! made up). In [`DriverMode::Imu`] the window is levelled from the first
//! `init.level_window_s` of specific force, starts at rest at the origin and takes a keyframe
//! every [`DriverConfig::imu_keyframe_period_s`]; its estimates drift and say so.
//!
//! Times are GPS seconds since the GPS epoch ([`chiro_types::time::GpsTime::secs_since_epoch`]).
//!
//! In [`DriverMode::Vio`] ([`Driver::with_vio`]) the driver wraps [`crate::vio::Vio`]: IMU
//! readings and camera frames ([`Driver::push_frame`]) or tracked features
//! ([`Driver::push_features`]) in, one estimate per VIO keyframe out. GNSS epochs
//! ([`Driver::push_epoch`], then [`Driver::poll`] with the ephemerides) give SPP fixes (with
//! Doppler velocity; PDOP-gated) that feed the GNSS–VI alignment online
//! ([`crate::vio::gnss_fusion`]); from its first fit on, the estimates are in the world ENU
//! frame ([`Driver::world`]); indoors (no fixes) the last alignment is kept. With
//! [`crate::vio::gnss_fusion::VioGnssConfig::tightly_coupled`] the epochs' pseudoranges and
//! Dopplers also go into the visual window. In this mode all times are on the camera stamp
//! scale ([`chiro_types::Stamp::as_secs_f64`]: the IMU's, the frames', the estimates'); an
//! epoch's GPS time is put on it with [`chiro_types::time::GpsTime::to_stamp`].
//!
//! ```
//! use chiro_estimator::driver::{Driver, DriverConfig, DriverMode};
//! use chiro_estimator::gnss::EphemerisStore;
//! use chiro_estimator::vio::{Vio, VioConfig};
//! use chiro_types::gnss::ObservationEpoch;
//! use chiro_types::time::GpsTime;
//! use nalgebra::Vector3;
//!
//! let vio = Vio::new(VioConfig::default(), 500.0).unwrap(); // or Vio::with_camera + push_frame
//! let cfg = DriverConfig { mode: DriverMode::Vio, ..DriverConfig::default() };
//! let mut driver = Driver::with_vio(cfg, vio).unwrap();
//! let store = EphemerisStore::new(); // the broadcast ephemerides (and Klobuchar) seen so far
//! let gps = GpsTime::from_secs_since_epoch(1.4e9).unwrap();
//! let t = gps.to_stamp().as_secs_f64(); // the IMU and camera stamps' scale
//! driver.push_imu(t, Vector3::new(0.0, 0.0, 9.81), Vector3::zeros()).unwrap();
//! driver.push_epoch(&ObservationEpoch { time: Some(gps), observations: vec![] }).unwrap();
//! // Estimates come from push_frame / push_features; poll feeds GNSS to the alignment.
//! assert!(driver.poll(&store).unwrap().is_empty());
//! assert!(driver.world().is_none(), "no fix yet: estimates in the VIO odometry frame");
//! assert_eq!(driver.vio_gnss_counters().unwrap().epochs, 1);
//! ```
//!
//! The visual front end plugs in at [`Driver::add_factor_to_latest`]: factors on the newest
//! keyframe's variables ([`Driver::latest_keyframe`]) before the solve of the next keyframe.

use std::collections::VecDeque;

use chiro_types::geo::{EnuFrame, Geodetic};
use chiro_types::gnss::ObservationEpoch;
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use crate::gnss::{EphemerisStore, SppConfig};
use crate::preintegration::{ImuBias, ImuNoise, NavState, Preintegrated};
use crate::window::gnss_input::{GnssInputConfig, measurements_from_epoch};
use crate::window::init::{InitConfig, initialize, level_rotation};
use crate::window::{Factor, GnssGeometry, InitialPrior, Keyframe, SlidingWindow, WindowConfig, WindowError};

/// What the driver estimates from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DriverMode {
    /// IMU and raw GNSS, tightly coupled.
    GnssImu,
    /// IMU only (dead reckoning from a level start at rest).
    Imu,
    /// IMU and an RGB-D camera ([`crate::vio`]), with GNSS when epochs are given (the
    /// GNSS–VI alignment, optionally tightly coupled); built with [`Driver::with_vio`].
    Vio,
}

/// Driver settings.
#[derive(Debug, Clone, PartialEq)]
pub struct DriverConfig {
    /// The source of estimates.
    pub mode: DriverMode,
    /// The window.
    pub window: WindowConfig,
    /// GNSS measurement selection and sigmas.
    pub input: GnssInputConfig,
    /// SPP for initialization.
    pub spp: SppConfig,
    /// Initialization.
    pub init: InitConfig,
    /// Initialization is tried on at most this many of the latest epochs.
    pub init_max_epochs: usize,
    /// The world ENU frame's origin; `None`: the anchor (first good SPP fix).
    pub origin: Option<Geodetic>,
    /// Keyframe period in [`DriverMode::Imu`], s.
    pub imu_keyframe_period_s: f64,
}

impl Default for DriverConfig {
    fn default() -> Self {
        DriverConfig {
            mode: DriverMode::GnssImu,
            window: WindowConfig::default(),
            input: GnssInputConfig::default(),
            spp: SppConfig::default(),
            init: InitConfig::default(),
            init_max_epochs: 30,
            origin: None,
            imu_keyframe_period_s: 1.0,
        }
    }
}

/// An input the driver refused (counted by the caller; the driver state is unchanged).
#[derive(Debug, thiserror::Error)]
pub enum InputError {
    /// A NaN or infinite value.
    #[error("non-finite {what} at {time_s} s")]
    NonFinite {
        /// Which value.
        what: &'static str,
        /// Its time.
        time_s: f64,
    },
    /// Not after the previous input of its kind.
    #[error("{what} at {time_s} s is not after the previous one at {previous_s} s")]
    NotIncreasing {
        /// IMU or GNSS.
        what: &'static str,
        /// Its time.
        time_s: f64,
        /// The previous time.
        previous_s: f64,
    },
    /// A GNSS epoch without a time.
    #[error("GNSS epoch without a time")]
    NoTime,
    /// The window failed on this input (it is left as it was before the solve).
    #[error("window: {0}")]
    Window(#[from] WindowError),
    /// The visual front end refused a frame (wrong size, stamp not increasing).
    #[error("camera frame: {0}")]
    Vision(crate::vision::VisionError),
    /// A camera frame was given to a driver without a camera (not [`DriverMode::Vio`], or a
    /// VIO built for features only).
    #[error("camera frame given, but this driver has no camera")]
    NoCamera,
}

/// Where the driver is.
#[derive(Debug, Clone, PartialEq)]
pub enum Status {
    /// No estimate yet, and why.
    Initializing(String),
    /// Estimating normally.
    Ok,
    /// Estimating, with a reason the estimate is weaker (IMU only, no GNSS this epoch).
    Degraded(String),
}

impl Status {
    /// `initializing`, `ok` or `degraded`.
    pub fn name(&self) -> &'static str {
        match self {
            Status::Initializing(_) => "initializing",
            Status::Ok => "ok",
            Status::Degraded(_) => "degraded",
        }
    }
    /// The reason (empty when ok).
    pub fn reason(&self) -> &str {
        match self {
            Status::Initializing(r) | Status::Degraded(r) => r,
            Status::Ok => "",
        }
    }
}

/// One keyframe's estimate in the world ENU frame.
///
/// Frames and times per mode: in [`DriverMode::GnssImu`] the world ENU frame
/// ([`Driver::world`]: the configured origin or the anchor), times in GPS seconds since the
/// GPS epoch. In [`DriverMode::Imu`] the levelled start frame. In [`DriverMode::Vio`] the
/// world ENU frame once the GNSS–VI alignment has a fit ([`Driver::world`] is `Some` and
/// `geodetic` is set), before that (or without GNSS) the VIO's gravity-aligned odometry
/// frame (yaw and origin of its first keyframe); times on the camera stamp scale.
#[derive(Debug, Clone, PartialEq)]
pub struct Estimate {
    /// Time, s: GPS seconds since the GPS epoch; in [`DriverMode::Vio`] the camera stamp
    /// scale ([`chiro_types::Stamp::as_secs_f64`]).
    pub time_s: f64,
    /// Body position in the world ENU frame, m.
    pub position_m: Vector3<f64>,
    /// `world_from_body`.
    pub orientation: UnitQuaternion<f64>,
    /// Body velocity in the world ENU frame, m/s.
    pub velocity_mps: Vector3<f64>,
    /// IMU biases.
    pub bias: ImuBias,
    /// Covariance of the position in the world ENU frame, m²; `None` if the window's normal
    /// matrix is singular.
    pub position_covariance_m2: Option<Matrix3<f64>>,
    /// Covariance of the orientation error (right perturbation, body axes), rad².
    pub orientation_covariance_rad2: Option<Matrix3<f64>>,
    /// The body as latitude, longitude, height (with a GNSS anchor or a configured origin).
    pub geodetic: Option<Geodetic>,
    /// GNSS measurements used at this keyframe.
    pub gnss_measurements: usize,
    /// The status it was made under.
    pub status: Status,
}

enum State {
    Waiting,
    Running { window: Box<SlidingWindow>, geometry: Option<GnssGeometry> },
}

/// The online driver.
pub struct Driver {
    cfg: DriverConfig,
    state: State,
    status: Status,
    /// (t, accel, gyro), ascending; trimmed to what the next keyframe needs.
    imu: Vec<(f64, Vector3<f64>, Vector3<f64>)>,
    /// Epochs buffered for initialization.
    pending: VecDeque<ObservationEpoch>,
    /// Epochs waiting for the IMU to reach them.
    queued: VecDeque<ObservationEpoch>,
    last_imu_s: Option<f64>,
    last_epoch_s: Option<f64>,
    world: Option<EnuFrame>,
    /// The visual–inertial odometry in [`DriverMode::Vio`].
    vio: Option<Box<crate::vio::Vio>>,
    /// Its GNSS side (alignment, tight coupling).
    vio_gnss: Option<Box<crate::vio::gnss_fusion::VioGnssLink>>,
}

impl std::fmt::Debug for Driver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Driver").field("status", &self.status).field("imu", &self.imu.len()).finish()
    }
}

impl Driver {
    /// A driver waiting for its first inputs.
    pub fn new(cfg: DriverConfig) -> Result<Self, String> {
        cfg.window.validate()?;
        cfg.input.validate()?;
        cfg.spp.validate()?;
        cfg.init.validate()?;
        if cfg.init_max_epochs < cfg.init.min_epochs {
            return Err(format!(
                "init_max_epochs {} is below init.min_epochs {}",
                cfg.init_max_epochs, cfg.init.min_epochs
            ));
        }
        if !(cfg.imu_keyframe_period_s.is_finite() && cfg.imu_keyframe_period_s > 0.0) {
            return Err(format!("imu_keyframe_period_s must be > 0, is {}", cfg.imu_keyframe_period_s));
        }
        let world = cfg.origin.map(EnuFrame::new);
        let status = Status::Initializing(match cfg.mode {
            DriverMode::GnssImu => "waiting for GNSS epochs and IMU".to_owned(),
            DriverMode::Imu => "waiting for IMU to level".to_owned(),
            DriverMode::Vio => return Err("DriverMode::Vio needs a camera: build it with Driver::with_vio".into()),
        });
        Ok(Driver {
            cfg,
            state: State::Waiting,
            status,
            imu: Vec::new(),
            pending: VecDeque::new(),
            queued: VecDeque::new(),
            last_imu_s: None,
            last_epoch_s: None,
            world,
            vio: None,
            vio_gnss: None,
        })
    }

    /// A [`DriverMode::Vio`] driver around `vio` (`cfg.mode` must be `Vio`; its window and
    /// GNSS settings are unused, `vio` has its own). Feed it [`Driver::push_imu`] and
    /// [`Driver::push_frame`] (images) or [`Driver::push_features`] (tracked features).
    pub fn with_vio(cfg: DriverConfig, vio: crate::vio::Vio) -> Result<Self, String> {
        if cfg.mode != DriverMode::Vio {
            return Err(format!("Driver::with_vio needs mode Vio, not {:?}", cfg.mode));
        }
        let mut d = Driver::new(DriverConfig { mode: DriverMode::Imu, ..cfg })?;
        d.cfg.mode = DriverMode::Vio;
        d.status = vio.status().clone();
        d.vio_gnss =
            Some(Box::new(crate::vio::gnss_fusion::VioGnssLink::new(vio.config().gnss.clone(), d.cfg.origin)?));
        d.vio = Some(Box::new(vio));
        Ok(d)
    }

    /// The GNSS–VI alignment's current fit ([`DriverMode::Vio`], once it has one). With tight
    /// coupling the world frame follows the window's ψ from the first fit on.
    pub fn gnss_alignment(&self) -> Option<&crate::vio::gnss_align::GnssViAlignment> {
        self.vio_gnss.as_ref().and_then(|g| g.aligner().alignment())
    }

    /// The GNSS counters of [`DriverMode::Vio`].
    pub fn vio_gnss_counters(&self) -> Option<crate::vio::gnss_fusion::VioGnssCounters> {
        self.vio_gnss.as_ref().map(|g| g.counters())
    }

    /// A VIO keyframe estimate (odometry frame): recorded for the GNSS pairing, returned in
    /// the world frame once aligned.
    fn vio_out(&mut self, e: Option<Estimate>) -> Option<Estimate> {
        let e = e?;
        let (Some(link), Some(vio)) = (self.vio_gnss.as_mut(), self.vio.as_ref()) else { return Some(e) };
        link.record(&e);
        Some(link.to_world(vio, e))
    }

    /// The VIO (in [`DriverMode::Vio`]).
    pub fn vio(&self) -> Option<&crate::vio::Vio> {
        self.vio.as_deref()
    }

    /// One colour(+depth) camera frame ([`DriverMode::Vio`] with a camera); the keyframe's
    /// estimate when it became one. Refused frames (wrong size, stamp not increasing) leave the
    /// driver unchanged.
    pub fn push_frame(
        &mut self,
        stamp: chiro_types::Stamp,
        color: &chiro_types::ImageView<'_, chiro_types::Rgb8>,
        depth: Option<crate::vision::DepthInput<'_>>,
    ) -> Result<Option<Estimate>, InputError> {
        let vio = self.vio.as_mut().ok_or(InputError::NoCamera)?;
        let r = vio.push_frame(stamp, color, depth);
        self.status = vio.status().clone();
        r.map(|e| self.vio_out(e))
    }

    /// Tracked features of one camera frame ([`DriverMode::Vio`]), see
    /// [`crate::vio::Vio::push_features`].
    pub fn push_features(
        &mut self,
        time_s: f64,
        features: &[crate::window::FeatureObservation],
    ) -> Result<Option<Estimate>, InputError> {
        let vio = self.vio.as_mut().ok_or(InputError::NoCamera)?;
        let r = vio.push_features(time_s, features);
        self.status = vio.status().clone();
        r.map(|e| self.vio_out(e))
    }

    /// The current status.
    pub fn status(&self) -> &Status {
        &self.status
    }

    /// The world ENU frame, once known. In [`DriverMode::Vio`]: once the estimates are in it
    /// (from the GNSS–VI alignment's first fit on; its origin is the configured one or the
    /// first accepted SPP fix).
    pub fn world(&self) -> Option<&EnuFrame> {
        if let Some(g) = &self.vio_gnss {
            return g.world();
        }
        self.world.as_ref()
    }

    /// [`DriverMode::Vio`] with GNSS, once aligned: `world_from_odom`, the VIO's odometry frame
    /// (where [`crate::vio::Vio::predict`] and a map built at its poses live) in the world ENU
    /// frame of [`Driver::world`], as it stands now (the alignment's latest fit, or the window's
    /// ψ and anchor when tightly coupled).
    pub fn world_from_odom(&self) -> Option<nalgebra::Isometry3<f64>> {
        let vio = self.vio.as_ref()?;
        let w = self.vio_gnss.as_ref()?.world_from_odom(vio)?;
        let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(w.rotation));
        Some(nalgebra::Isometry3::from_parts(nalgebra::Translation3::from(w.translation), rotation))
    }

    /// Whether estimates are being made.
    pub fn is_running(&self) -> bool {
        if let Some(v) = &self.vio {
            return v.window().is_some();
        }
        matches!(self.state, State::Running { .. })
    }

    /// The window (once running), e.g. for the visual factors' variable ids.
    pub fn window(&self) -> Option<&SlidingWindow> {
        if let Some(v) = &self.vio {
            return v.window();
        }
        match &self.state {
            State::Running { window, .. } => Some(window),
            State::Waiting => None,
        }
    }

    /// The newest keyframe (once running).
    pub fn latest_keyframe(&self) -> Option<&Keyframe> {
        self.window().and_then(|w| w.keyframes().back())
    }

    /// Adds a factor (e.g. a visual one) on the window's variables; it is solved with the next
    /// keyframe. `None` while not running.
    pub fn add_factor_to_latest(&mut self, f: Box<dyn Factor>) -> Option<()> {
        if self.vio.is_some() {
            return None;
        }
        match &mut self.state {
            State::Running { window, .. } => {
                window.add_factor(f);
                Some(())
            }
            State::Waiting => None,
        }
    }

    /// One IMU reading (specific force m/s², angular rate rad/s, body axes). In IMU mode it may
    /// complete a keyframe, whose estimate is returned.
    pub fn push_imu(
        &mut self,
        time_s: f64,
        accel: Vector3<f64>,
        gyro: Vector3<f64>,
    ) -> Result<Option<Estimate>, InputError> {
        if let Some(v) = self.vio.as_mut() {
            v.push_imu(time_s, accel, gyro)?;
            self.last_imu_s = Some(time_s);
            return Ok(None);
        }
        check_imu(time_s, &accel, &gyro, self.last_imu_s)?;
        self.last_imu_s = Some(time_s);
        self.imu.push((time_s, accel, gyro));
        if self.cfg.mode != DriverMode::Imu {
            // Before initialization keep what the epochs buffered need (plus a little).
            if let (State::Waiting, Some(first)) = (&self.state, self.pending.front().and_then(|e| e.time)) {
                let keep_from = first.secs_since_epoch() - 1.0;
                let cut = self.imu.partition_point(|(t, ..)| *t < keep_from);
                self.imu.drain(..cut);
            } else if matches!(self.state, State::Waiting) && self.imu.len() > 100_000 {
                self.imu.drain(..50_000);
            }
            return Ok(None);
        }
        self.imu_mode_step(time_s)
    }

    fn imu_mode_step(&mut self, now_s: f64) -> Result<Option<Estimate>, InputError> {
        match &mut self.state {
            State::Waiting => {
                let first = self.imu.first().map_or(now_s, |x| x.0);
                if now_s - first < self.cfg.init.level_window_s {
                    return Ok(None);
                }
                let n = self.imu.len() as f64;
                let mean = self.imu.iter().fold(Vector3::zeros(), |s, x| s + x.1) / n;
                let Some(rotation) = level_rotation(&mean) else {
                    self.status = Status::Initializing("cannot level: no usable specific force".into());
                    self.imu.clear();
                    return Ok(None);
                };
                let prior = InitialPrior {
                    stamp_s: now_s,
                    nav: NavState { rotation, velocity: Vector3::zeros(), position: Vector3::zeros() },
                    nav_sigmas: [0.02, 0.02, 0.01, 0.05, 0.05, 0.05, 0.01, 0.01, 0.01],
                    bias: ImuBias::default(),
                    bias_sigmas: self.cfg.init.bias_sigmas,
                    yaw_rad: 0.0,
                    yaw_sigma: 0.01,
                };
                let window = SlidingWindow::new(self.cfg.window, &prior)?;
                self.imu.drain(..self.imu.len().saturating_sub(1));
                self.state = State::Running { window: Box::new(window), geometry: None };
                self.status = Status::Degraded("IMU only: position and yaw drift".into());
                self.estimate(0)
            }
            State::Running { window, .. } => {
                let last = window.latest().map_or(now_s, |x| x.0);
                if now_s - last < self.cfg.imu_keyframe_period_s {
                    return Ok(None);
                }
                self.keyframe(now_s, None, None).map(Some)
            }
        }
    }

    /// One raw GNSS epoch. It waits until the IMU has reached its time; [`Driver::poll`]
    /// then processes it.
    pub fn push_epoch(&mut self, epoch: &ObservationEpoch) -> Result<(), InputError> {
        let Some(t) = epoch.time.map(|t| t.secs_since_epoch()) else { return Err(InputError::NoTime) };
        if !t.is_finite() {
            return Err(InputError::NonFinite { what: "GNSS epoch time", time_s: t });
        }
        if let Some(previous_s) = self.last_epoch_s
            && t <= previous_s
        {
            return Err(InputError::NotIncreasing { what: "GNSS epoch", time_s: t, previous_s });
        }
        self.last_epoch_s = Some(t);
        if let (Some(link), Some(gps)) = (self.vio_gnss.as_mut(), epoch.time) {
            link.queue(gps.to_stamp().as_secs_f64(), epoch.clone());
            return Ok(());
        }
        if matches!(self.cfg.mode, DriverMode::Imu | DriverMode::Vio) {
            return Ok(());
        }
        self.queued.push_back(epoch.clone());
        // An IMU that stopped must not hold GNSS back without bound.
        while self.queued.len() > 30 {
            self.queued.pop_front();
        }
        Ok(())
    }

    /// Processes the queued GNSS epochs the IMU has reached, with the ephemerides known now.
    /// Returns the estimates made (none before initialization; several when initialization
    /// replays the buffered epochs). In [`DriverMode::Vio`] it feeds the epochs to the GNSS–VI
    /// alignment (and, tightly coupled, to the window) and returns none: the estimates come
    /// from the camera keyframes.
    pub fn poll(&mut self, store: &EphemerisStore) -> Result<Vec<Estimate>, InputError> {
        let mut out = Vec::new();
        let imu_s = self.last_imu_s.unwrap_or(f64::NEG_INFINITY);
        if let (Some(link), Some(vio)) = (self.vio_gnss.as_mut(), self.vio.as_mut()) {
            link.poll(vio, store, &self.cfg.spp, &self.cfg.input, imu_s);
            return Ok(out);
        }
        while let Some(e) = self.queued.front() {
            let t = e.time.map_or(f64::INFINITY, |t| t.secs_since_epoch());
            if t > imu_s {
                break;
            }
            let Some(epoch) = self.queued.pop_front() else { break };
            match self.state {
                State::Running { .. } => out.push(self.keyframe(t, Some(&epoch), Some(store))?),
                State::Waiting => {
                    self.pending.push_back(epoch);
                    while self.pending.len() > self.cfg.init_max_epochs {
                        self.pending.pop_front();
                    }
                    out.extend(self.try_initialize(store)?);
                }
            }
        }
        Ok(out)
    }

    fn try_initialize(&mut self, store: &EphemerisStore) -> Result<Vec<Estimate>, InputError> {
        let n = self.pending.len();
        if n < self.cfg.init.min_epochs {
            self.status = Status::Initializing(format!("{n} of {} GNSS epochs buffered", self.cfg.init.min_epochs));
            return Ok(Vec::new());
        }
        if self.imu.is_empty() {
            self.status = Status::Initializing(format!("{n} GNSS epochs but no IMU reading"));
            return Ok(Vec::new());
        }
        let epochs: Vec<ObservationEpoch> = self.pending.iter().cloned().collect();
        let init =
            match initialize(&epochs, store, &self.imu, None, &self.cfg.spp, self.cfg.window.imu_noise, &self.cfg.init)
            {
                Ok(i) => i,
                Err(e) => {
                    self.status = Status::Initializing(format!("window::init on {n} epochs: {e}"));
                    return Ok(Vec::new());
                }
            };
        let mut window = SlidingWindow::new(self.cfg.window, &init.prior)?;
        window.set_geometry(init.geometry);
        if self.world.is_none() {
            self.world = Some(init.geometry.anchor);
        }
        let cut = self.imu.partition_point(|(t, ..)| *t < init.prior.stamp_s).saturating_sub(1);
        self.imu.drain(..cut);
        self.state = State::Running { window: Box::new(window), geometry: Some(init.geometry) };
        let mut out = Vec::new();
        let replay: Vec<ObservationEpoch> = epochs.into_iter().skip(init.first_epoch).collect();
        for (k, e) in replay.iter().enumerate() {
            let t = e.time.map_or(init.prior.stamp_s, |t| t.secs_since_epoch());
            let est = if k == 0 { self.first_gnss(e, store)? } else { self.keyframe(t, Some(e), Some(store))? };
            out.push(est);
        }
        self.pending.clear();
        Ok(out)
    }

    /// The GNSS factors of the first keyframe (the prior's), a solve, its estimate.
    fn first_gnss(&mut self, epoch: &ObservationEpoch, store: &EphemerisStore) -> Result<Estimate, InputError> {
        let used = self.add_gnss(0, epoch, store)?;
        if let State::Running { window, .. } = &mut self.state {
            window.solve()?;
        }
        self.status_for(used);
        self.estimate(used).map(|e| e.unwrap_or_else(|| unreachable_estimate(epoch)))
    }

    fn add_gnss(
        &mut self,
        index: usize,
        epoch: &ObservationEpoch,
        store: &EphemerisStore,
    ) -> Result<usize, InputError> {
        let State::Running { window, geometry: Some(geometry) } = &mut self.state else { return Ok(0) };
        let Some((_, p, _)) = window.latest() else { return Ok(0) };
        let approx = geometry.antenna_ecef(&p, window.yaw());
        let (m, _) = measurements_from_epoch(epoch, store, &approx, &self.cfg.input);
        if m.is_empty() {
            return Ok(0);
        }
        window.add_gnss(index, &m)?;
        Ok(m.len())
    }

    fn status_for(&mut self, used: usize) {
        self.status = match self.cfg.mode {
            DriverMode::Imu | DriverMode::Vio => Status::Degraded("IMU only: position and yaw drift".into()),
            DriverMode::GnssImu if used == 0 => {
                Status::Degraded("no usable GNSS measurement this epoch: IMU only".into())
            }
            DriverMode::GnssImu => Status::Ok,
        };
    }

    /// A keyframe at `t` from the IMU since the previous one, GNSS factors if given, a solve,
    /// marginalization; the new keyframe's estimate.
    fn keyframe(
        &mut self,
        t: f64,
        epoch: Option<&ObservationEpoch>,
        store: Option<&EphemerisStore>,
    ) -> Result<Estimate, InputError> {
        let noise: ImuNoise = self.cfg.window.imu_noise;
        let State::Running { window, .. } = &mut self.state else {
            return Err(InputError::Window(WindowError::NoKeyframe { index: 0, len: 0 }));
        };
        let Some((t_prev, _, bias)) = window.latest() else {
            return Err(InputError::Window(WindowError::NoKeyframe { index: 0, len: 0 }));
        };
        let mut pim = Preintegrated::new(noise, bias);
        crate::preintegration::integrate_held(&mut pim, &self.imu, t_prev, t);
        let idx = window.add_keyframe(t, pim, None)?;
        let keep = self.imu.partition_point(|(ti, ..)| *ti <= t).saturating_sub(1);
        self.imu.drain(..keep);
        let used = match (epoch, store) {
            (Some(e), Some(s)) => self.add_gnss(idx, e, s)?,
            _ => 0,
        };
        let State::Running { window, .. } = &mut self.state else {
            return Err(InputError::Window(WindowError::NoKeyframe { index: idx, len: 0 }));
        };
        window.solve()?;
        while window.marginalize_if_full()?.is_some() {}
        self.status_for(used);
        self.estimate(used).map(|e| e.unwrap_or_else(|| Estimate::empty(t, self.status.clone())))
    }

    /// `world_from_odom` (rotation), the position in the world frame and the geodetic
    /// position of an odometry-frame state.
    fn to_world(&self, nav: &NavState, psi: f64) -> (Matrix3<f64>, Vector3<f64>, Option<Geodetic>) {
        let geometry = match &self.state {
            State::Running { geometry, .. } => geometry.as_ref(),
            State::Waiting => None,
        };
        let (s, c) = psi.sin_cos();
        let rz = Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0);
        match (geometry, &self.world) {
            (Some(g), Some(world)) => {
                let ecef = g.anchor.origin_ecef() + g.anchor.enu_from_ecef().transpose() * rz * nav.position;
                let r = world.enu_from_ecef() * g.anchor.enu_from_ecef().transpose() * rz;
                (r, world.to_enu(&ecef), Geodetic::from_ecef(&ecef))
            }
            (_, Some(world)) => (rz, rz * nav.position, Geodetic::from_ecef(&world.to_ecef(&(rz * nav.position)))),
            _ => (rz, rz * nav.position, None),
        }
    }

    /// The body pose (world position, `world_from_body`) at `time_s`: the newest keyframe
    /// propagated with the IMU readings since. `None` before initialization, before the
    /// newest keyframe, more than 2 s after it, or beyond the IMU received.
    pub fn predict(&self, time_s: f64) -> Option<(Vector3<f64>, UnitQuaternion<f64>)> {
        if let Some(v) = &self.vio {
            let x = v.predict(time_s)?;
            if let Some(w) = self.vio_gnss.as_ref().and_then(|g| g.world_from_odom(v)) {
                let rot = Rotation3::from_matrix_unchecked(w.rotation * x.rotation.matrix());
                return Some((w.rotation * x.position + w.translation, UnitQuaternion::from_rotation_matrix(&rot)));
            }
            return Some((x.position, UnitQuaternion::from_rotation_matrix(&x.rotation)));
        }
        let State::Running { window, .. } = &self.state else { return None };
        let (t_kf, nav, bias) = window.latest()?;
        let last_imu = self.last_imu_s?;
        if !(time_s >= t_kf && time_s - t_kf <= 2.0 && last_imu >= time_s - 0.05) {
            return None;
        }
        let mut pim = Preintegrated::new(self.cfg.window.imu_noise, bias);
        let start = self.imu.partition_point(|(ti, ..)| *ti <= t_kf).saturating_sub(1);
        let mut last = t_kf;
        let mut held = self.imu.get(start).map(|x| (x.1, x.2));
        for (ti, a, g) in self.imu.iter().skip(start) {
            if *ti > time_s {
                break;
            }
            if *ti > last {
                if let Some((ap, gp)) = held {
                    pim.integrate(&ap, &gp, ti - last).ok()?;
                }
                last = *ti;
            }
            held = Some((*a, *g));
        }
        if time_s > last
            && let Some((a, g)) = held
        {
            pim.integrate(&a, &g, time_s - last).ok()?;
        }
        let gravity = Vector3::new(0.0, 0.0, -self.cfg.window.gravity_mps2);
        let x = if pim.dt_s() > 0.0 { pim.predict(&nav, &bias, &gravity) } else { nav };
        let (world_from_odom, p, _) = self.to_world(&x, window.yaw());
        let rot = Rotation3::from_matrix_unchecked(world_from_odom * x.rotation.matrix());
        Some((p, UnitQuaternion::from_rotation_matrix(&rot)))
    }

    /// The newest keyframe's estimate in the world frame.
    fn estimate(&self, used: usize) -> Result<Option<Estimate>, InputError> {
        let State::Running { window, .. } = &self.state else { return Ok(None) };
        let Some((t, nav, bias)) = window.latest() else { return Ok(None) };
        let Some(kf) = window.keyframes().back() else { return Ok(None) };
        let (world_from_odom, position, geodetic) = self.to_world(&nav, window.yaw());
        let cov = crate::window::solver::Ordering::new(&window.graph, &[kf.nav])
            .and_then(|o| crate::window::solver::covariance(&window.graph, &o))
            .ok();
        let block = |r: usize| -> Option<Matrix3<f64>> {
            let c = cov.as_ref()?;
            (c.nrows() >= 9).then(|| c.fixed_view::<3, 3>(r, r).into_owned())
        };
        let rot = Rotation3::from_matrix_unchecked(world_from_odom * nav.rotation.matrix());
        Ok(Some(Estimate {
            time_s: t,
            position_m: position,
            orientation: UnitQuaternion::from_rotation_matrix(&rot),
            velocity_mps: world_from_odom * nav.velocity,
            bias,
            position_covariance_m2: block(6).map(|p| world_from_odom * p * world_from_odom.transpose()),
            orientation_covariance_rad2: block(0),
            geodetic,
            gnss_measurements: used,
            status: self.status.clone(),
        }))
    }
}

impl Estimate {
    fn empty(time_s: f64, status: Status) -> Self {
        Estimate {
            time_s,
            position_m: Vector3::zeros(),
            orientation: UnitQuaternion::identity(),
            velocity_mps: Vector3::zeros(),
            bias: ImuBias::default(),
            position_covariance_m2: None,
            orientation_covariance_rad2: None,
            geodetic: None,
            gnss_measurements: 0,
            status,
        }
    }
}

fn unreachable_estimate(epoch: &ObservationEpoch) -> Estimate {
    Estimate::empty(epoch.time.map_or(0.0, |t| t.secs_since_epoch()), Status::Initializing("no keyframe".into()))
}

/// Refuses an IMU reading with a non-finite time or value, or a time not after `last_s`.
pub(crate) fn check_imu(
    time_s: f64,
    accel: &Vector3<f64>,
    gyro: &Vector3<f64>,
    last_s: Option<f64>,
) -> Result<(), InputError> {
    if !time_s.is_finite() {
        return Err(InputError::NonFinite { what: "IMU time", time_s });
    }
    if !(accel.iter().all(|v| v.is_finite()) && gyro.iter().all(|v| v.is_finite())) {
        return Err(InputError::NonFinite { what: "IMU reading", time_s });
    }
    if let Some(previous_s) = last_s
        && time_s <= previous_s
    {
        return Err(InputError::NotIncreasing { what: "IMU reading", time_s, previous_s });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn imu_mode_levels_and_keyframes_and_refuses_bad_input() {
        let cfg = DriverConfig { mode: DriverMode::Imu, ..DriverConfig::default() };
        let mut d = Driver::new(cfg).unwrap();
        let f = Vector3::new(0.0, 0.0, 9.81);
        let mut out = Vec::new();
        for k in 0..400 {
            if let Some(e) = d.push_imu(k as f64 * 0.01, f, Vector3::zeros()).unwrap() {
                out.push(e);
            }
        }
        // Level at 0.5 s, then a keyframe each second.
        assert_eq!(out.len(), 4, "{out:?}");
        let last = out.last().unwrap();
        assert!(last.position_m.norm() < 1e-3, "{:?}", last.position_m);
        assert_eq!(last.status.name(), "degraded");
        assert!(last.position_covariance_m2.is_some());
        assert!(matches!(d.push_imu(1.0, f, Vector3::zeros()), Err(InputError::NotIncreasing { .. })));
        assert!(matches!(d.push_imu(9.0, Vector3::new(f64::NAN, 0.0, 0.0), f), Err(InputError::NonFinite { .. })));
        assert!(d.push_imu(9.0, f, Vector3::zeros()).is_ok(), "a refused reading leaves the driver usable");
    }

    #[test]
    fn gnss_mode_waits_and_says_why() {
        let mut d = Driver::new(DriverConfig::default()).unwrap();
        assert_eq!(d.status().name(), "initializing");
        let e =
            ObservationEpoch { time: chiro_types::time::GpsTime::from_secs_since_epoch(100.0), observations: vec![] };
        d.push_epoch(&e).unwrap();
        // The epoch waits for the IMU.
        assert!(d.poll(&EphemerisStore::new()).unwrap().is_empty());
        assert!(d.status().reason().contains("waiting"), "{:?}", d.status());
        d.push_imu(100.5, Vector3::new(0.0, 0.0, 9.81), Vector3::zeros()).unwrap();
        assert!(d.poll(&EphemerisStore::new()).unwrap().is_empty());
        assert!(d.status().reason().contains("epochs"), "{:?}", d.status());
        assert!(matches!(d.push_epoch(&e), Err(InputError::NotIncreasing { .. })));
    }
}
