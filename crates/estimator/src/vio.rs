//! Visual–inertial odometry for an RGB-D camera and an IMU (no GNSS): the `vio` mode of
//! [`crate::driver`].
//!
//! **Initialization** (VINS-Mono's, with the depth image giving metric scale):
//! 1. keyframes (one every [`VioConfig::keyframe_period_s`] of camera time) are tracked by a
//!    motion-only solve against the points their features had at first sight (from depth), in
//!    the first keyframe's camera frame;
//! 2. once [`VioConfig::init_keyframes`] are in, [`align_visual_inertial`] finds the gyroscope
//!    bias from the keyframe rotations against the preintegrated ones, and gravity and every
//!    keyframe's velocity by linear least squares (|g| then fixed and its direction refined);
//! 3. the window ([`SlidingWindow`]) starts from that: a prior on the first keyframe, the IMU
//!    factors between the keyframes (re-integrated at the gyro bias) and the inverse-depth
//!    visual factors with depth ([`SlidingWindow::enable_vision`], [`SlidingWindow::add_features`]).
//!
//! **IMU start** ([`VioConfig::imu_start`], off by default): for a camera whose features lack
//! depth at the start (outdoors, beyond the depth range) or that sees few of them (low
//! resolution), the window starts at the first keyframe from the IMU instead (OpenVINS'
//! `StaticInitializer`): roll and pitch from the mean accelerometer, velocity 0, and at rest the
//! gyro bias from the mean gyro ([`ImuStartConfig`]); the window's IMU and visual factors
//! (features without depth triangulated once they have parallax) then estimate the rest. A
//! reinitialization starts the next window at once from the IMU-propagated state. On the
//! simulator's outdoor-to-indoor flight (`chiro demo`'s; example `vio_door`) it runs from the
//! first frame at 160×120 and 320×240, where the alignment start ran from 16 s and 2 s.
//!
//! The world frame is gravity-aligned (z up, `|g|` = [`WindowConfig::gravity_mps2`]); its yaw
//! and origin are the first keyframe's body yaw and position, or, after a reinitialization, the
//! IMU-propagated pose at the new first keyframe (so the trajectory does not jump).
//!
//! **Running**: per keyframe, the IMU preintegrated since the last one, the features, a solve,
//! marginalization of the oldest keyframe once the window is full; one [`Estimate`] per
//! keyframe (covariance from the window's marginal).
//!
//! **Failure handling**: a keyframe with fewer than [`VioConfig::min_tracked`] landmarks tracked
//! in the window (a dark or flat frame, a fast turn, features lost) makes the status
//! [`Status::Degraded`]; the window then rests on the IMU (its keyframes go on with IMU factors
//! only). After [`VioConfig::max_imu_only_s`] without tracking (or a failed solve) the window is
//! dropped and initialization starts again from the IMU-propagated pose, without a restart of
//! the process; during that reinitialization the estimates are the visual odometry poses
//! chained to that pose (status degraded). A VIO that has had neither tracked landmarks nor
//! GNSS for longer than [`VioConfig::max_dead_reckoning_s`] gives no estimate (its IMU-only
//! pose drifts quadratically in time: hundreds of metres in a minute) until tracking or GNSS
//! constrains it again; the state is still propagated meanwhile, so the trajectory goes on
//! where it was.
//!
//! **GNSS** ([`gnss_fusion`], driven by [`crate::driver::Driver`] in its `Vio` mode):
//! [`gnss_align`] takes the VIO trajectory into the world ENU frame (ψ and the anchor from SPP
//! fixes). With [`gnss_fusion::VioGnssConfig::tightly_coupled`] the window also gets GNSS
//! factors: [`Vio::couple_gnss`] gives it the anchor and the alignment's ψ (as the prior of its
//! ψ variable, see [`SlidingWindow::reset_yaw`]), and [`Vio::push_gnss`] attaches each epoch's
//! pseudoranges and Dopplers to the keyframe nearest in time (clock bias and drift per
//! constellation, linked by a random walk; the pseudoranges moved to the keyframe's time along
//! the line of sight with its velocity). A reinitialization starts its window with the same
//! anchor and the last ψ.
//!
//! ```
//! use chiro_estimator::vio::{Vio, VioConfig};
//! let vio = Vio::new(VioConfig::default(), 500.0).unwrap();
//! assert_eq!(vio.status().name(), "initializing");
//! ```

pub mod gnss_align;
pub mod gnss_fusion;

use std::collections::HashMap;

use chiro_types::{ImageView, PinholeCamera, Rgb8, Stamp};
use nalgebra::{Isometry3, Matrix3, Matrix6, Rotation3, Translation3, UnitQuaternion, Vector2, Vector3, Vector6};

use crate::driver::{Estimate, InputError, Status};
use crate::preintegration::{ImuBias, NavState, Preintegrated};
use crate::vision::{DepthInput, FrontEnd, FrontEndConfig, FrontEndStatus};
use crate::window::init::{ViAlignment, ViInitError, align_visual_inertial};
use crate::window::visual::{FeatureObservation, VisualConfig};
use crate::window::{GnssGeometry, GnssMeasurement, InitialPrior, SlidingWindow, WindowConfig};

/// VIO settings.
#[derive(Debug, Clone, PartialEq)]
pub struct VioConfig {
    /// The window (IMU noise, gravity, size).
    pub window: WindowConfig,
    /// The visual factors (`focal_length_px` is set from the camera).
    pub visual: VisualConfig,
    /// The front end (image input only).
    pub front_end: FrontEndConfig,
    /// `body_from_camera` (the camera–IMU extrinsic).
    pub body_from_camera: Isometry3<f64>,
    /// A frame becomes a keyframe this long after the previous one, s (0.3).
    pub keyframe_period_s: f64,
    /// Keyframes of the initialization (8).
    pub init_keyframes: usize,
    /// The unconstrained gravity may differ from `gravity_mps2` by this much, m/s² (0.5).
    pub max_gravity_error_mps2: f64,
    /// Fewer landmarks tracked in a keyframe than this: degraded (12).
    pub min_tracked: usize,
    /// IMU-only propagation lasts at most this long before reinitializing, s (2).
    pub max_imu_only_s: f64,
    /// A degraded VIO with neither tracked landmarks nor GNSS for longer than this gives no
    /// estimate (counted in [`VioCounters::withheld_keyframes`]) until it is constrained again,
    /// s (5; `f64::INFINITY`: always give one).
    pub max_dead_reckoning_s: f64,
    /// Prior σ of the first keyframe (δφ rad, δv m/s, δp m).
    pub init_nav_sigmas: [f64; 9],
    /// Prior σ of the biases (accel m/s², gyro rad/s).
    pub init_bias_sigmas: [f64; 6],
    /// Huber threshold of the initialization's motion-only solve, px (2).
    pub huber_px: f64,
    /// Motion-only inlier threshold, px (4).
    pub inlier_px: f64,
    /// Start the window from the IMU at the first keyframe instead of after the
    /// visual–inertial alignment (default false). See [`ImuStartConfig`].
    pub imu_start: Option<ImuStartConfig>,
    /// GNSS: alignment and (optionally) tight coupling, used by the driver's `Vio` mode.
    pub gnss: gnss_fusion::VioGnssConfig,
}

impl Default for VioConfig {
    fn default() -> Self {
        VioConfig {
            window: WindowConfig { max_keyframes: 10, max_iterations: 10, ..WindowConfig::default() },
            // Landmarks go into the prior with their anchor keyframe: dropping them loses the
            // yaw and position chain (noise-free sim: 0.1–0.25 m horizontal jitter dropped, 3 mm
            // marginalized).
            visual: VisualConfig { marginalize_landmarks: true, ..VisualConfig::default() },
            front_end: FrontEndConfig::default(),
            body_from_camera: Isometry3::identity(),
            keyframe_period_s: 0.3,
            init_keyframes: 8,
            max_gravity_error_mps2: 0.5,
            min_tracked: 12,
            max_imu_only_s: 2.0,
            max_dead_reckoning_s: 5.0,
            init_nav_sigmas: [0.01, 0.01, 0.01, 0.05, 0.05, 0.05, 0.01, 0.01, 0.01],
            init_bias_sigmas: [0.1, 0.1, 0.1, 0.005, 0.005, 0.005],
            huber_px: 2.0,
            inlier_px: 4.0,
            imu_start: None,
            gnss: gnss_fusion::VioGnssConfig::default(),
        }
    }
}

/// The IMU start ([`VioConfig::imu_start`]), for an RGB-D camera whose features lack depth at
/// the start (outdoors, far scenes) or a low-resolution one: instead of tracking
/// [`VioConfig::init_keyframes`] keyframes by the depth points and aligning them with the IMU
/// (VINS-Mono), the window starts at the first keyframe with features, as OpenVINS'
/// `StaticInitializer` does:
/// - roll and pitch from the mean accelerometer over the last [`ImuStartConfig::window_s`]
///   (the specific force at rest is `−g`), yaw 0, position 0;
/// - velocity 0 and the gyro bias the mean gyro reading when the IMU shows the vehicle at
///   rest over that window (accelerometer spread and gyro rate under the thresholds), else
///   velocity 0 with [`ImuStartConfig::moving_velocity_sigma_mps`] and gyro bias 0;
/// - then the window (IMU factors, the features with depth as depth priors, those without
///   triangulated once they have parallax) estimates velocity, gravity direction and biases
///   as it runs.
///
/// A reinitialization (tracking lost for [`VioConfig::max_imu_only_s`], a failed solve)
/// starts a new window at once from the IMU-propagated state, with
/// [`ImuStartConfig::restart_nav_sigmas`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuStartConfig {
    /// IMU readings over this long before the first keyframe give gravity and the rest test, s
    /// (0.5; fewer at the start of the log: those there are).
    pub window_s: f64,
    /// At rest: every accelerometer reading within this of their mean, m/s² (0.3).
    pub rest_max_accel_dev_mps2: f64,
    /// At rest: every gyro reading within this of their mean, rad/s (0.02).
    pub rest_max_gyro_dev_radps: f64,
    /// Prior σ of the first keyframe at rest (δφ rad, δv m/s, δp m).
    pub rest_nav_sigmas: [f64; 9],
    /// The velocity σ when not at rest, m/s (1).
    pub moving_velocity_sigma_mps: f64,
    /// Prior σ of a restarted window's first keyframe about the IMU-propagated state.
    pub restart_nav_sigmas: [f64; 9],
}

impl Default for ImuStartConfig {
    fn default() -> Self {
        ImuStartConfig {
            window_s: 0.5,
            rest_max_accel_dev_mps2: 0.3,
            rest_max_gyro_dev_radps: 0.02,
            rest_nav_sigmas: [0.02, 0.02, 0.01, 0.05, 0.05, 0.05, 0.01, 0.01, 0.01],
            moving_velocity_sigma_mps: 1.0,
            restart_nav_sigmas: [0.03, 0.03, 0.01, 0.2, 0.2, 0.2, 0.01, 0.01, 0.01],
        }
    }
}

impl ImuStartConfig {
    /// Checks ranges (NaN fails).
    pub fn validate(&self) -> Result<(), String> {
        let all =
            [self.window_s, self.rest_max_accel_dev_mps2, self.rest_max_gyro_dev_radps, self.moving_velocity_sigma_mps];
        if all.iter().chain(&self.rest_nav_sigmas).chain(&self.restart_nav_sigmas).any(|v| !(v.is_finite() && *v > 0.0))
        {
            return Err(format!("imu_start: every value must be positive: {self:?}"));
        }
        Ok(())
    }
}

impl VioConfig {
    /// Checks ranges (NaN fails).
    pub fn validate(&self) -> Result<(), String> {
        self.window.validate()?;
        self.visual.validate()?;
        self.gnss.validate()?;
        if let Some(s) = &self.imu_start {
            s.validate()?;
        }
        if self.init_keyframes < 3 || self.min_tracked < 4 {
            return Err(format!(
                "init_keyframes ({}) must be >= 3 and min_tracked ({}) >= 4",
                self.init_keyframes, self.min_tracked
            ));
        }
        for (name, v) in [
            ("keyframe_period_s", self.keyframe_period_s),
            ("max_gravity_error_mps2", self.max_gravity_error_mps2),
            ("max_imu_only_s", self.max_imu_only_s),
            ("huber_px", self.huber_px),
            ("inlier_px", self.inlier_px),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{name} {v} must be positive"));
            }
        }
        if self.max_dead_reckoning_s.is_nan() || self.max_dead_reckoning_s <= 0.0 {
            return Err(format!("max_dead_reckoning_s {} must be positive (or infinite)", self.max_dead_reckoning_s));
        }
        if self.init_nav_sigmas.iter().chain(&self.init_bias_sigmas).any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err("init_nav_sigmas and init_bias_sigmas must be positive".into());
        }
        let t = &self.body_from_camera;
        if !(t.translation.vector.iter().all(|v| v.is_finite()) && t.rotation.coords.iter().all(|v| v.is_finite())) {
            return Err("body_from_camera must be finite".into());
        }
        Ok(())
    }
}

/// Counters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct VioCounters {
    /// Keyframes processed.
    pub keyframes: u64,
    /// Keyframes with too few tracked landmarks (IMU only).
    pub untracked_keyframes: u64,
    /// Initializations completed (the first one included).
    pub initializations: u64,
    /// Alignment attempts that failed (the oldest keyframe is dropped and it is tried again).
    pub alignment_failures: u64,
    /// Initializations restarted because tracking was lost during them.
    pub init_restarts: u64,
    /// Window solves that failed.
    pub solve_failures: u64,
    /// GNSS epochs attached to a keyframe of the window (tight coupling).
    pub gnss_epochs_attached: u64,
    /// GNSS epochs not attached (no keyframe near enough in time, or one already with an epoch).
    pub gnss_epochs_unattached: u64,
    /// Keyframes without an estimate: dead reckoning beyond [`VioConfig::max_dead_reckoning_s`].
    pub withheld_keyframes: u64,
}

/// The GNSS side of a tightly coupled window: the anchor and ψ to start a window with.
#[derive(Debug, Clone, Copy)]
struct GnssCoupling {
    geometry: GnssGeometry,
    yaw_rad: f64,
    yaw_sigma_rad: f64,
}

struct InitKeyframe {
    t: f64,
    /// `visual_from_camera` (visual frame = the first init keyframe's camera).
    camera: Isometry3<f64>,
    obs: Vec<FeatureObservation>,
}

/// Where a reinitialization starts: the pose at its first keyframe.
#[derive(Debug, Clone, Copy)]
struct Anchor {
    t: f64,
    nav: NavState,
    bias: ImuBias,
}

enum Phase {
    Init { kfs: Vec<InitKeyframe>, points: HashMap<u64, Vector3<f64>> },
    Running { window: Box<SlidingWindow>, last_tracked_s: f64 },
}

/// The RGB-D visual–inertial odometry. See the [module documentation](self).
pub struct Vio {
    cfg: VioConfig,
    fx: f64,
    front: Option<FrontEnd>,
    imu: Vec<(f64, Vector3<f64>, Vector3<f64>)>,
    last_imu_s: Option<f64>,
    last_frame_s: Option<f64>,
    last_keyframe_s: Option<f64>,
    phase: Phase,
    /// `world_from_body` at the first keyframe of a reinitialization (`None`: first start).
    anchor: Option<Anchor>,
    status: Status,
    counters: VioCounters,
    last_alignment: Option<ViAlignment>,
    tracked: usize,
    /// Tight coupling, once [`Vio::couple_gnss`] was called.
    coupling: Option<GnssCoupling>,
    /// GNSS epochs (time, measurements) after the newest keyframe, waiting for the next one.
    pending_gnss: Vec<(f64, Vec<GnssMeasurement>)>,
    /// GNSS measurements attached with the newest keyframe's step.
    gnss_used: usize,
    /// The last keyframe time with tracked landmarks, visual odometry or GNSS (or the first
    /// start); `None` before the first keyframe.
    last_constrained_s: Option<f64>,
}

impl std::fmt::Debug for Vio {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Vio").field("status", &self.status).field("counters", &self.counters).finish()
    }
}

fn yaw_of(r: &Matrix3<f64>) -> f64 {
    r[(1, 0)].atan2(r[(0, 0)])
}

fn rz(yaw: f64) -> Rotation3<f64> {
    Rotation3::from_axis_angle(&Vector3::z_axis(), yaw)
}

/// Motion-only Gauss–Newton of `world_from_camera` from `start` against (world point,
/// normalized observation) pairs; returns the pose and the inlier count.
pub(crate) fn motion_only_pose(
    pairs: &[(Vector3<f64>, Vector2<f64>)],
    start: Isometry3<f64>,
    fx: f64,
    huber_px: f64,
    inlier_px: f64,
) -> (Isometry3<f64>, usize) {
    if pairs.len() < 4 {
        return (start, 0);
    }
    let mut cw = start.inverse();
    for _ in 0..10 {
        let mut h = Matrix6::<f64>::zeros();
        let mut g = Vector6::<f64>::zeros();
        for (p, z) in pairs {
            let c = cw * nalgebra::Point3::from(*p);
            if c.z < 1e-3 {
                continue;
            }
            let r = (Vector2::new(c.x / c.z, c.y / c.z) - z) * fx;
            let n = r.norm();
            let w = if n <= huber_px { 1.0 } else { huber_px / n };
            let iz = 1.0 / c.z;
            let jp = nalgebra::Matrix2x3::new(iz, 0.0, -c.x * iz * iz, 0.0, iz, -c.y * iz * iz) * fx;
            let mut jx = nalgebra::Matrix3x6::<f64>::zeros();
            jx.fixed_view_mut::<3, 3>(0, 0).copy_from(&Matrix3::identity());
            jx.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-crate::so3::hat(&c.coords)));
            let j = jp * jx;
            h += j.transpose() * j * w;
            g += j.transpose() * r * w;
        }
        let Some(dx) = (h + Matrix6::identity() * 1e-6).cholesky().map(|c| c.solve(&(-g))) else { break };
        if !dx.iter().all(|v| v.is_finite()) {
            break;
        }
        let step = Isometry3::new(dx.fixed_rows::<3>(0).into_owned(), dx.fixed_rows::<3>(3).into_owned());
        cw = step * cw;
        if dx.norm() < 1e-10 {
            break;
        }
    }
    let inliers = pairs
        .iter()
        .filter(|(p, z)| {
            let c = cw * nalgebra::Point3::from(*p);
            c.z > 1e-3 && ((Vector2::new(c.x / c.z, c.y / c.z) - z) * fx).norm() < inlier_px
        })
        .count();
    (cw.inverse(), inliers)
}

fn nav_iso(n: &NavState) -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::from(n.position), UnitQuaternion::from_rotation_matrix(&n.rotation))
}

impl Vio {
    /// VIO on features whose normalized coordinates come from a camera of focal length
    /// `focal_length_px` (for the pixel sigmas), without a front end: feed
    /// [`Vio::push_features`].
    pub fn new(mut cfg: VioConfig, focal_length_px: f64) -> Result<Self, String> {
        cfg.visual.focal_length_px = focal_length_px;
        cfg.validate()?;
        Ok(Vio {
            fx: focal_length_px,
            cfg,
            front: None,
            imu: Vec::new(),
            last_imu_s: None,
            last_frame_s: None,
            last_keyframe_s: None,
            phase: Phase::Init { kfs: Vec::new(), points: HashMap::new() },
            anchor: None,
            status: Status::Initializing("waiting for keyframes with depth".into()),
            counters: VioCounters::default(),
            last_alignment: None,
            tracked: 0,
            coupling: None,
            pending_gnss: Vec::new(),
            gnss_used: 0,
            last_constrained_s: None,
        })
    }

    /// VIO with the visual front end on `camera`'s images: feed [`Vio::push_frame`].
    pub fn with_camera(cfg: VioConfig, camera: PinholeCamera) -> Result<Self, String> {
        let front = FrontEnd::new(cfg.front_end.clone(), camera).map_err(|e| e.to_string())?;
        let mut v = Vio::new(cfg, 0.5 * (camera.fx + camera.fy))?;
        v.front = Some(front);
        Ok(v)
    }

    /// The status.
    pub fn status(&self) -> &Status {
        &self.status
    }

    /// Counters.
    pub fn counters(&self) -> VioCounters {
        self.counters
    }

    /// Landmarks of the window tracked in the newest keyframe.
    pub fn tracked_landmarks(&self) -> usize {
        self.tracked
    }

    /// The settings.
    pub fn config(&self) -> &VioConfig {
        &self.cfg
    }

    /// The last successful visual–inertial alignment.
    pub fn last_alignment(&self) -> Option<&ViAlignment> {
        self.last_alignment.as_ref()
    }

    /// The window while running.
    pub fn window(&self) -> Option<&SlidingWindow> {
        match &self.phase {
            Phase::Running { window, .. } => Some(window),
            Phase::Init { .. } => None,
        }
    }

    /// The front end (image input).
    pub fn front_end(&self) -> Option<&FrontEnd> {
        self.front.as_ref()
    }

    /// The time of the newest IMU reading.
    pub fn last_imu_s(&self) -> Option<f64> {
        self.last_imu_s
    }

    /// Tight coupling: from now on the window has GNSS factors. `geometry.anchor` is the world
    /// point of the odometry origin (`p_ecef = anchor ⊕ Rz(ψ)·p_odom`), `yaw_rad` and
    /// `yaw_sigma_rad` the GNSS–VI alignment's ψ and its σ: they replace the window's free ψ
    /// prior ([`SlidingWindow::reset_yaw`]), and the marginal prior forgets the absolute
    /// position by [`gnss_fusion::VioGnssConfig::anchor_sigma_m`]
    /// ([`SlidingWindow::release_position_gauge`]). Later windows (after a reinitialization)
    /// start from the same anchor, the ψ the window had and their own first-keyframe prior. Fails when already coupled or on a bad
    /// value; the VIO is then unchanged.
    pub fn couple_gnss(&mut self, geometry: GnssGeometry, yaw_rad: f64, yaw_sigma_rad: f64) -> Result<(), String> {
        if self.coupling.is_some() {
            return Err("the window is already coupled to GNSS".into());
        }
        let c = GnssCoupling { geometry, yaw_rad, yaw_sigma_rad };
        if let Phase::Running { window, .. } = &mut self.phase {
            Self::apply_coupling(window, &c).map_err(|e| e.to_string())?;
            window.release_position_gauge(self.cfg.gnss.anchor_sigma_m).map_err(|e| e.to_string())?;
        } else if !(yaw_rad.is_finite() && yaw_sigma_rad.is_finite() && yaw_sigma_rad > 0.0) {
            return Err(format!("bad yaw {yaw_rad} rad or sigma {yaw_sigma_rad} rad"));
        }
        self.coupling = Some(c);
        Ok(())
    }

    fn apply_coupling(window: &mut SlidingWindow, c: &GnssCoupling) -> Result<(), crate::window::WindowError> {
        window.reset_yaw(c.yaw_rad, c.yaw_sigma_rad)?;
        window.set_geometry(c.geometry);
        Ok(())
    }

    /// The GNSS anchor and the current ψ (the window's while running), once coupled.
    pub fn gnss_coupling(&self) -> Option<(GnssGeometry, f64)> {
        let c = self.coupling?;
        let psi = match &self.phase {
            Phase::Running { window, .. } if window.geometry().is_some() => window.yaw(),
            _ => c.yaw_rad,
        };
        Some((c.geometry, psi))
    }

    /// Tight coupling: one GNSS epoch's measurements at `time_s` (VIO time scale, modelled
    /// about an approximate position: [`crate::window::gnss_input::measurements_from_epoch`]).
    /// They go onto the keyframe nearest in time (now, when the newest keyframe is at or after
    /// `time_s`; otherwise with the next keyframe) and are solved with the next keyframe.
    /// Returns `false` when not coupled or while not running (the epoch is dropped).
    pub fn push_gnss(&mut self, time_s: f64, measurements: Vec<GnssMeasurement>) -> bool {
        if self.coupling.is_none() || !time_s.is_finite() {
            return false;
        }
        let Phase::Running { window, .. } = &mut self.phase else { return false };
        let newest = window.latest().map_or(f64::NEG_INFINITY, |x| x.0);
        if time_s <= newest {
            let n = Self::attach_gnss(window, time_s, &measurements, self.cfg.gnss.max_keyframe_gap_s);
            self.count_attach(n);
        } else {
            self.pending_gnss.push((time_s, measurements));
            // Epochs never reached by a keyframe (the camera stopped) do not pile up.
            while self.pending_gnss.len() > 8 {
                self.pending_gnss.remove(0);
                self.counters.gnss_epochs_unattached += 1;
            }
        }
        true
    }

    fn count_attach(&mut self, n: Option<usize>) {
        match n {
            Some(n) => {
                self.counters.gnss_epochs_attached += 1;
                self.gnss_used += n;
            }
            None => self.counters.gnss_epochs_unattached += 1,
        }
    }

    /// Attaches an epoch to the keyframe nearest `t` (within `max_gap_s`, and one without an
    /// epoch yet: its clocks are that epoch's). The pseudoranges are moved from `t` to the
    /// keyframe's time along each line of sight with the keyframe's velocity
    /// (`ρ(t_k) ≈ ρ(t) + u·v·(t − t_k)`); the range rates are kept. `None`: not attached.
    fn attach_gnss(window: &mut SlidingWindow, t: f64, ms: &[GnssMeasurement], max_gap_s: f64) -> Option<usize> {
        let geometry = *window.geometry()?;
        let (index, kf) = window
            .keyframes()
            .iter()
            .enumerate()
            .min_by(|a, b| (a.1.stamp_s - t).abs().total_cmp(&(b.1.stamp_s - t).abs()))?;
        if (kf.stamp_s - t).abs() > max_gap_s || !kf.clocks.is_empty() {
            return None;
        }
        let dt = t - kf.stamp_s;
        let (nav, _) = window.nav(index)?;
        let psi = window.yaw();
        let r = geometry.antenna_ecef(&nav, psi);
        let v_ecef = geometry.anchor.enu_from_ecef().transpose() * (rz(psi) * nav.velocity);
        let moved: Vec<GnssMeasurement> = ms
            .iter()
            .map(|m| {
                let mut m = *m;
                let u = (m.satellite.position - r).try_normalize(1e-9).unwrap_or_else(Vector3::zeros);
                if let Some((pr, s)) = m.pseudorange_m {
                    m.pseudorange_m = Some((pr + u.dot(&v_ecef) * dt, s));
                }
                m
            })
            .collect();
        window.add_gnss(index, &moved).ok()
    }

    /// One IMU reading (specific force m/s², angular rate rad/s, body axes); the reading holds
    /// until the next one.
    pub fn push_imu(&mut self, time_s: f64, accel: Vector3<f64>, gyro: Vector3<f64>) -> Result<(), InputError> {
        crate::driver::check_imu(time_s, &accel, &gyro, self.last_imu_s)?;
        self.last_imu_s = Some(time_s);
        self.imu.push((time_s, accel, gyro));
        // Keep what the oldest keyframe still needed (the init keyframes, or the window's newest).
        let keep_from = match &self.phase {
            Phase::Init { kfs, .. } => kfs.first().map(|k| k.t),
            Phase::Running { window, .. } => window.latest().map(|x| x.0),
        }
        .unwrap_or(time_s - 1.0);
        let cut = self.imu.partition_point(|(t, ..)| *t < keep_from).saturating_sub(1);
        if cut > 4096 {
            self.imu.drain(..cut);
        }
        Ok(())
    }

    /// One colour(+depth) frame through the front end; a keyframe's estimate when this frame
    /// became one. Needs [`Vio::with_camera`].
    pub fn push_frame(
        &mut self,
        stamp: Stamp,
        color: &ImageView<'_, Rgb8>,
        depth: Option<DepthInput<'_>>,
    ) -> Result<Option<Estimate>, InputError> {
        let Some(front) = self.front.as_mut() else {
            return Err(InputError::NoCamera);
        };
        let frame = front.process(stamp, color, depth).map_err(InputError::Vision)?;
        let dark = frame.status == FrontEndStatus::FewFeatures;
        let obs: Vec<FeatureObservation> =
            if dark { Vec::new() } else { frame.features.iter().map(FeatureObservation::from).collect() };
        self.push_features(stamp.as_secs_f64(), &obs)
    }

    /// The features of one camera frame at `time_s` (IMU time scale; track ids stable across
    /// frames, depth where measured). Returns a keyframe's estimate when this frame became one.
    pub fn push_features(&mut self, time_s: f64, obs: &[FeatureObservation]) -> Result<Option<Estimate>, InputError> {
        if !time_s.is_finite() {
            return Err(InputError::NonFinite { what: "frame time", time_s });
        }
        if let Some(previous_s) = self.last_frame_s
            && time_s <= previous_s
        {
            return Err(InputError::NotIncreasing { what: "camera frame", time_s, previous_s });
        }
        self.last_frame_s = Some(time_s);
        if let Some(last) = self.last_keyframe_s
            && time_s - last < self.cfg.keyframe_period_s - 1e-3
        {
            return Ok(None);
        }
        match self.last_imu_s {
            Some(t) if t >= time_s - 0.05 && self.imu.first().is_some_and(|x| x.0 <= time_s) => {}
            _ => {
                self.status = Status::Degraded(format!("no IMU up to the frame at {time_s:.3} s; frame skipped"));
                return Ok(None);
            }
        }
        self.last_keyframe_s = Some(time_s);
        self.counters.keyframes += 1;
        let obs: Vec<FeatureObservation> = obs.iter().filter(|o| o.is_valid()).copied().collect();
        let est = if matches!(self.phase, Phase::Init { .. }) {
            self.init_keyframe(time_s, obs)
        } else {
            Some(self.running_keyframe(time_s, &obs))
        };
        Ok(self.withhold_dead_reckoning(time_s, est))
    }

    /// `est`, or `None` when the VIO has been dead reckoning (no tracked landmarks, no visual
    /// odometry, no GNSS) for longer than [`VioConfig::max_dead_reckoning_s`].
    fn withhold_dead_reckoning(&mut self, t: f64, est: Option<Estimate>) -> Option<Estimate> {
        let est = est?;
        let since = t - self.last_constrained_s.unwrap_or(t);
        if !matches!(est.status, Status::Degraded(_)) || since <= self.cfg.max_dead_reckoning_s {
            return Some(est);
        }
        self.counters.withheld_keyframes += 1;
        self.status = Status::Degraded(format!(
            "lost: {since:.1} s without tracked landmarks or GNSS; no estimate after {:.1} s of IMU only ({})",
            self.cfg.max_dead_reckoning_s,
            est.status.reason()
        ));
        None
    }

    /// The IMU preintegrated over `[t0, t1]` about `bias` (the reading at or before a time holds
    /// until the next).
    fn preintegrate(&self, t0: f64, t1: f64, bias: ImuBias) -> Preintegrated {
        let mut pim = Preintegrated::new(self.cfg.window.imu_noise, bias);
        crate::preintegration::integrate_held(&mut pim, &self.imu, t0, t1);
        pim
    }

    fn gravity(&self) -> Vector3<f64> {
        Vector3::new(0.0, 0.0, -self.cfg.window.gravity_mps2)
    }

    /// The newest window state propagated with the IMU to `time_s`.
    fn propagate(&self, time_s: f64) -> Option<NavState> {
        let Phase::Running { window, .. } = &self.phase else { return None };
        let (t, nav, bias) = window.latest()?;
        if time_s <= t {
            return Some(nav);
        }
        let pim = self.preintegrate(t, time_s, bias);
        Some(if pim.dt_s() > 0.0 { pim.predict(&nav, &bias, &self.gravity()) } else { nav })
    }

    /// The body pose `world_from_body` at `time_s` (IMU-propagated from the newest keyframe),
    /// while running.
    pub fn predict(&self, time_s: f64) -> Option<NavState> {
        self.propagate(time_s)
    }

    /// `anchor` propagated with the IMU to `t`.
    fn propagate_anchor(&self, a: Anchor, t: f64) -> Anchor {
        if t <= a.t {
            return a;
        }
        let pim = self.preintegrate(a.t, t, a.bias);
        let nav = if pim.dt_s() > 0.0 { pim.predict(&a.nav, &a.bias, &self.gravity()) } else { a.nav };
        Anchor { t, nav, bias: a.bias }
    }

    /// The estimate of a reinitialization frame that cannot start or continue the visual
    /// odometry: the anchor propagated with the IMU (which moves the anchor there).
    fn imu_only_init(&mut self, t: f64, why: &str) -> Option<Estimate> {
        let a = self.propagate_anchor(self.anchor?, t);
        self.anchor = Some(a);
        self.status = Status::Degraded(format!("reinitializing ({why}): IMU propagation"));
        Some(self.nav_estimate(t, &a.nav, a.bias, self.status.clone()))
    }

    fn init_keyframe(&mut self, t: f64, obs: Vec<FeatureObservation>) -> Option<Estimate> {
        if let Some(start) = self.cfg.imu_start {
            return self.imu_start_keyframe(t, &obs, &start);
        }
        let with_depth = obs.iter().filter(|o| o.depth_m.is_some_and(|d| d.is_finite() && d > 0.0)).count();
        let Phase::Init { kfs, .. } = &self.phase else { return None };
        if kfs.is_empty()
            && with_depth >= self.cfg.min_tracked
            && let Some(a) = self.anchor
        {
            // The anchor moves on with the IMU to this first keyframe.
            self.anchor = Some(self.propagate_anchor(a, t));
        }
        let Phase::Init { kfs, points } = &mut self.phase else { return None };
        let camera = match kfs.last() {
            None if with_depth < self.cfg.min_tracked => {
                // Not a first keyframe: too few features with depth.
                if self.anchor.is_none() {
                    self.status = Status::Initializing(format!(
                        "{with_depth} features with depth, {} needed to start the initialization",
                        self.cfg.min_tracked
                    ));
                    return None;
                }
                return self.imu_only_init(t, "too few features");
            }
            None => Some(Isometry3::identity()),
            Some(prev) => {
                let pairs: Vec<(Vector3<f64>, Vector2<f64>)> =
                    obs.iter().filter_map(|o| points.get(&o.id).map(|p| (*p, o.point_normalized))).collect();
                let (pose, inliers) =
                    motion_only_pose(&pairs, prev.camera, self.fx, self.cfg.huber_px, self.cfg.inlier_px);
                (inliers >= self.cfg.min_tracked).then_some(pose)
            }
        };
        let Some(camera) = camera else {
            // Lost during initialization: start it again from this frame. A reinitialization
            // moves its anchor to the last pose it output, then on with the IMU.
            self.counters.init_restarts += 1;
            let last_index = kfs.len().saturating_sub(1);
            let last = self.visual_anchor(last_index);
            let Phase::Init { kfs, points } = &mut self.phase else { return None };
            kfs.clear();
            points.clear();
            if let Some(a) = last {
                self.anchor = Some(self.propagate_anchor(a, t));
            }
            self.status = Status::Initializing("tracking lost during initialization; started again".into());
            return self.init_keyframe(t, obs);
        };
        for o in &obs {
            if let Some(d) = o.depth_m.filter(|d| d.is_finite() && *d > 0.0) {
                let p = camera * nalgebra::Point3::new(o.point_normalized.x * d, o.point_normalized.y * d, d);
                points.entry(o.id).or_insert(p.coords);
            }
        }
        kfs.push(InitKeyframe { t, camera, obs });
        // A visual odometry pose (or the first keyframe of one, with enough depth).
        self.last_constrained_s = Some(t);
        let n = kfs.len();
        if n < self.cfg.init_keyframes {
            if self.anchor.is_none() {
                self.status = Status::Initializing(format!(
                    "visual-inertial initialization: {n} of {} keyframes",
                    self.cfg.init_keyframes
                ));
            }
            return self.visual_estimate(t, n - 1);
        }
        match self.try_align() {
            Ok(()) => {
                self.counters.initializations += 1;
                self.status = Status::Ok;
                self.running_estimate()
            }
            Err(e) => {
                self.counters.alignment_failures += 1;
                let out = self.visual_estimate(t, n - 1);
                // The anchor (if any) moves to the keyframe that is now first.
                if self.anchor.is_some() {
                    self.anchor = self.visual_anchor(1);
                }
                if let Phase::Init { kfs, .. } = &mut self.phase {
                    kfs.remove(0);
                }
                self.status = match self.anchor {
                    None => Status::Initializing(format!("{e}; trying again with the next keyframe")),
                    Some(_) => Status::Degraded(format!("reinitializing: {e}")),
                };
                out
            }
        }
    }

    /// `world_from_body` (and a finite-difference velocity) of init keyframe `k` chained to the
    /// anchor (reinitialization only).
    fn visual_anchor(&self, k: usize) -> Option<Anchor> {
        let Phase::Init { kfs, .. } = &self.phase else { return None };
        let anchor = self.anchor?;
        let first = kfs.first()?;
        let b_c = self.cfg.body_from_camera;
        let pose = |k: usize| -> Option<Isometry3<f64>> {
            let kf = kfs.get(k)?;
            Some(nav_iso(&anchor.nav) * b_c * first.camera.inverse() * kf.camera * b_c.inverse())
        };
        let w = pose(k)?;
        let velocity = match (k.checked_sub(1).and_then(pose), k.checked_sub(1).and_then(|j| kfs.get(j))) {
            (Some(prev), Some(kp)) => (w.translation.vector - prev.translation.vector) / (kfs[k].t - kp.t).max(1e-3),
            _ => anchor.nav.velocity,
        };
        Some(Anchor {
            t: kfs[k].t,
            nav: NavState { rotation: w.rotation.to_rotation_matrix(), velocity, position: w.translation.vector },
            bias: anchor.bias,
        })
    }

    /// During a reinitialization: the visual odometry pose chained to the anchor.
    fn visual_estimate(&self, t: f64, k: usize) -> Option<Estimate> {
        let a = self.visual_anchor(k)?;
        Some(self.nav_estimate(t, &a.nav, a.bias, Status::Degraded("reinitializing: visual odometry only".into())))
    }

    fn nav_estimate(&self, t: f64, nav: &NavState, bias: ImuBias, status: Status) -> Estimate {
        Estimate {
            time_s: t,
            position_m: nav.position,
            orientation: UnitQuaternion::from_rotation_matrix(&nav.rotation),
            velocity_mps: nav.velocity,
            bias,
            position_covariance_m2: None,
            orientation_covariance_rad2: None,
            geodetic: None,
            gnss_measurements: 0,
            status,
        }
    }

    /// The IMU at `t` for a first start: roll and pitch from the mean accelerometer, and
    /// whether the vehicle was at rest (then the gyro bias is the mean gyro). `None` without
    /// readings.
    fn imu_gravity_start(&self, t: f64, start: &ImuStartConfig) -> Option<(NavState, ImuBias, bool)> {
        let readings: Vec<&(f64, Vector3<f64>, Vector3<f64>)> =
            self.imu.iter().filter(|(ti, ..)| *ti <= t + 1e-9 && *ti >= t - start.window_s).collect();
        if readings.is_empty() {
            return None;
        }
        let n = readings.len() as f64;
        let mean_a = readings.iter().map(|r| r.1).sum::<Vector3<f64>>() / n;
        let mean_g = readings.iter().map(|r| r.2).sum::<Vector3<f64>>() / n;
        let at_rest = readings.iter().all(|r| {
            (r.1 - mean_a).norm() <= start.rest_max_accel_dev_mps2
                && (r.2 - mean_g).norm() <= start.rest_max_gyro_dev_radps
        }) && (mean_a.norm() - self.cfg.window.gravity_mps2).abs() <= self.cfg.max_gravity_error_mps2;
        // world_from_body takes the specific force at rest (up, in the body frame) to +z.
        let up = mean_a.try_normalize(1e-6)?;
        let rotation = Rotation3::rotation_between(&up, &Vector3::z())
            .unwrap_or_else(|| Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI));
        // Yaw 0 (the gauge): remove the yaw the shortest rotation carries.
        let rotation = rz(-yaw_of(rotation.matrix())) * rotation;
        let bias = ImuBias { accel: Vector3::zeros(), gyro: if at_rest { mean_g } else { Vector3::zeros() } };
        Some((NavState { rotation, velocity: Vector3::zeros(), position: Vector3::zeros() }, bias, at_rest))
    }

    /// [`VioConfig::imu_start`]: the window starts at this keyframe, from the IMU (first start)
    /// or from the IMU-propagated anchor (reinitialization).
    fn imu_start_keyframe(&mut self, t: f64, obs: &[FeatureObservation], start: &ImuStartConfig) -> Option<Estimate> {
        let first = self.anchor.is_none();
        let (nav, bias, sigmas, why) = match self.anchor {
            Some(a) => {
                let a = self.propagate_anchor(a, t);
                (a.nav, a.bias, start.restart_nav_sigmas, "restarted from the IMU-propagated state".to_string())
            }
            None => {
                let Some((nav, bias, at_rest)) = self.imu_gravity_start(t, start) else {
                    self.status = Status::Initializing("no IMU reading up to the first keyframe".into());
                    return None;
                };
                let mut sigmas = start.rest_nav_sigmas;
                if !at_rest {
                    sigmas[3..6].fill(start.moving_velocity_sigma_mps);
                }
                let why = if at_rest { "started from the IMU at rest" } else { "started from the IMU (not at rest)" };
                (nav, bias, sigmas, why.to_string())
            }
        };
        let prior = InitialPrior {
            stamp_s: t,
            nav,
            nav_sigmas: sigmas,
            bias,
            bias_sigmas: self.cfg.init_bias_sigmas,
            yaw_rad: 0.0,
            yaw_sigma: 1.0,
        };
        let started = (|| -> Result<SlidingWindow, String> {
            let mut window = SlidingWindow::new(self.cfg.window, &prior).map_err(|e| e.to_string())?;
            window.enable_vision(self.cfg.visual, &self.cfg.body_from_camera).map_err(|e| e.to_string())?;
            window.add_features(0, obs).map_err(|e| e.to_string())?;
            if let Some(c) = &self.coupling {
                Self::apply_coupling(&mut window, c).map_err(|e| e.to_string())?;
            }
            Ok(window)
        })();
        match started {
            Ok(window) => {
                self.counters.initializations += 1;
                if first {
                    self.last_constrained_s = Some(t);
                }
                self.anchor = None;
                self.tracked = 0;
                self.phase = Phase::Running { window: Box::new(window), last_tracked_s: t };
                self.status = if first {
                    Status::Initializing(format!("{why}; waiting for tracked landmarks"))
                } else {
                    Status::Degraded(format!("{why}; waiting for tracked landmarks"))
                };
                let est = self.running_estimate();
                if first {
                    est
                } else {
                    est.map(|mut e| {
                        e.status = self.status.clone();
                        e
                    })
                }
            }
            Err(e) => {
                self.counters.solve_failures += 1;
                self.status = Status::Degraded(format!("IMU start failed: {e}"));
                if first { None } else { self.imu_only_init(t, "IMU start failed") }
            }
        }
    }

    fn try_align(&mut self) -> Result<(), String> {
        let Phase::Init { kfs, .. } = &self.phase else { return Err("not initializing".into()) };
        let b_c = self.cfg.body_from_camera;
        let c_b = b_c.inverse();
        // Body poses in the visual frame.
        let poses: Vec<(Rotation3<f64>, Vector3<f64>)> = kfs
            .iter()
            .map(|k| {
                let v_b = k.camera * c_b;
                (v_b.rotation.to_rotation_matrix(), v_b.translation.vector)
            })
            .collect();
        let pims: Vec<Preintegrated> =
            kfs.windows(2).map(|w| self.preintegrate(w[0].t, w[1].t, ImuBias::default())).collect();
        let al = align_visual_inertial(&poses, &pims, self.cfg.window.gravity_mps2, self.cfg.max_gravity_error_mps2)
            .map_err(|e: ViInitError| e.to_string())?;
        // world = Rz(δ)·world_from_visual·visual + t, with yaw and origin from the anchor.
        let g_from_v = al.world_from_visual;
        let r0 = g_from_v * poses[0].0;
        let p0 = g_from_v * poses[0].1;
        let (yaw_target, p_target) = match &self.anchor {
            Some(a) => (yaw_of(a.nav.rotation.matrix()), a.nav.position),
            None => (yaw_of(r0.matrix()), Vector3::zeros()),
        };
        let delta = rz(yaw_target - yaw_of(r0.matrix()));
        let w_from_v = delta * g_from_v;
        let offset = p_target - delta * p0;
        let navs: Vec<NavState> = poses
            .iter()
            .zip(&al.velocities_visual_mps)
            .map(|((r, p), v)| NavState {
                rotation: w_from_v * r,
                velocity: w_from_v * v,
                position: w_from_v * p + offset,
            })
            .collect();
        let bias = ImuBias { accel: Vector3::zeros(), gyro: al.gyro_bias };
        let prior = InitialPrior {
            stamp_s: kfs[0].t,
            nav: navs[0],
            nav_sigmas: self.cfg.init_nav_sigmas,
            bias,
            bias_sigmas: self.cfg.init_bias_sigmas,
            yaw_rad: 0.0,
            yaw_sigma: 1.0,
        };
        let mut window = SlidingWindow::new(self.cfg.window, &prior).map_err(|e| e.to_string())?;
        window.enable_vision(self.cfg.visual, &b_c).map_err(|e| e.to_string())?;
        window.add_features(0, &kfs[0].obs).map_err(|e| e.to_string())?;
        for (k, pair) in kfs.windows(2).enumerate() {
            let mut pim = pims[k].clone();
            pim.reintegrate(bias);
            let i = window.add_keyframe(pair[1].t, pim, Some(navs[k + 1])).map_err(|e| e.to_string())?;
            window.add_features(i, &pair[1].obs).map_err(|e| e.to_string())?;
        }
        if let Some(c) = &self.coupling {
            Self::apply_coupling(&mut window, c).map_err(|e| e.to_string())?;
        }
        window.solve().map_err(|e| e.to_string())?;
        while window.marginalize_if_full().map_err(|e| e.to_string())?.is_some() {}
        let last_t = kfs.last().map_or(0.0, |k| k.t);
        self.last_alignment = Some(al);
        self.anchor = None;
        self.phase = Phase::Running { window: Box::new(window), last_tracked_s: last_t };
        Ok(())
    }

    fn running_keyframe(&mut self, t: f64, obs: &[FeatureObservation]) -> Estimate {
        let step = (|| -> Result<bool, String> {
            let Phase::Running { window, .. } = &self.phase else { return Err("not running".into()) };
            let (t0, _, bias) = window.latest().ok_or("empty window")?;
            let pim = self.preintegrate(t0, t, bias);
            let Phase::Running { window, .. } = &mut self.phase else { return Err("not running".into()) };
            let i = window.add_keyframe(t, pim, None).map_err(|e| e.to_string())?;
            window.add_features(i, obs).map_err(|e| e.to_string())?;
            // GNSS epochs up to this keyframe, each on its nearest keyframe.
            let due: Vec<(f64, Vec<GnssMeasurement>)> = {
                let (due, later) = std::mem::take(&mut self.pending_gnss).into_iter().partition(|(te, _)| *te <= t);
                self.pending_gnss = later;
                due
            };
            for (te, ms) in due {
                let Phase::Running { window, .. } = &mut self.phase else { return Err("not running".into()) };
                let n = Self::attach_gnss(window, te, &ms, self.cfg.gnss.max_keyframe_gap_s);
                self.count_attach(n);
            }
            let Phase::Running { window, .. } = &mut self.phase else { return Err("not running".into()) };
            window.solve().map_err(|e| e.to_string())?;
            let tracked = window.visual_status().map_or(0, |s| s.newest_keyframe_tracked);
            self.tracked = tracked;
            if self.gnss_used > 0 {
                self.last_constrained_s = Some(t);
            }
            Ok(tracked >= self.cfg.min_tracked)
        })();
        let tracked = match step {
            Ok(tr) => Some(tr),
            Err(e) => {
                self.counters.solve_failures += 1;
                self.status = Status::Degraded(format!("window solve failed ({e}); reinitializing"));
                None
            }
        };
        let Phase::Running { last_tracked_s, .. } = &mut self.phase else {
            return self.fallback_estimate(t);
        };
        match tracked {
            Some(true) => {
                *last_tracked_s = t;
                self.last_constrained_s = Some(t);
                self.status = Status::Ok;
            }
            Some(false) => {
                self.counters.untracked_keyframes += 1;
                let since = t - *last_tracked_s;
                self.status = Status::Degraded(format!(
                    "visual tracking lost for {since:.2} s: IMU propagation (reinitializing after {:.1} s)",
                    self.cfg.max_imu_only_s
                ));
            }
            None => {}
        }
        let reinit = match (&tracked, &self.phase) {
            (None, _) => true,
            (Some(false), Phase::Running { last_tracked_s, .. }) => t - *last_tracked_s > self.cfg.max_imu_only_s,
            _ => false,
        };
        if reinit
            && let (Some(c), Phase::Running { window, .. }) = (&mut self.coupling, &self.phase)
            && window.geometry().is_some()
        {
            // The next window starts from the ψ this one had.
            c.yaw_rad = window.yaw();
        }
        let est = if tracked.is_some() { self.running_estimate() } else { None };
        let est = est.unwrap_or_else(|| self.fallback_estimate(t));
        if reinit {
            self.anchor = Some(Anchor {
                t,
                nav: NavState {
                    rotation: est.orientation.to_rotation_matrix(),
                    velocity: est.velocity_mps,
                    position: est.position_m,
                },
                bias: est.bias,
            });
            self.phase = Phase::Init { kfs: Vec::new(), points: HashMap::new() };
            if !matches!(self.status, Status::Degraded(_)) {
                self.status = Status::Degraded("reinitializing".into());
            }
            // This keyframe starts the new initialization.
            let _ = self.init_keyframe(t, obs.to_vec());
            self.status = Status::Degraded(format!("reinitializing after: {}", est.status.reason()));
        } else if let Phase::Running { window, .. } = &mut self.phase
            && let Err(e) = (|| -> Result<(), crate::window::WindowError> {
                while window.marginalize_if_full()?.is_some() {}
                Ok(())
            })()
        {
            self.status = Status::Degraded(format!("marginalization failed: {e}"));
        }
        self.gnss_used = 0;
        est
    }

    /// An estimate at `t` from the IMU-propagated state (after a failed solve).
    fn fallback_estimate(&self, t: f64) -> Estimate {
        let nav = self.propagate(t).or(self.anchor.map(|a| a.nav)).unwrap_or(NavState {
            rotation: Rotation3::identity(),
            velocity: Vector3::zeros(),
            position: Vector3::zeros(),
        });
        Estimate {
            time_s: t,
            position_m: nav.position,
            orientation: UnitQuaternion::from_rotation_matrix(&nav.rotation),
            velocity_mps: nav.velocity,
            bias: ImuBias::default(),
            position_covariance_m2: None,
            orientation_covariance_rad2: None,
            geodetic: None,
            gnss_measurements: 0,
            status: self.status.clone(),
        }
    }

    /// The newest keyframe's estimate with its marginal covariance.
    fn running_estimate(&self) -> Option<Estimate> {
        let Phase::Running { window, .. } = &self.phase else { return None };
        let (t, nav, bias) = window.latest()?;
        let kf = window.keyframes().back()?;
        let cov = window.marginal_covariance(kf.nav).ok();
        let block = |r: usize| -> Option<Matrix3<f64>> {
            let c = cov.as_ref()?;
            (c.nrows() >= 9).then(|| c.fixed_view::<3, 3>(r, r).into_owned())
        };
        Some(Estimate {
            time_s: t,
            position_m: nav.position,
            orientation: UnitQuaternion::from_rotation_matrix(&nav.rotation),
            velocity_mps: nav.velocity,
            bias,
            position_covariance_m2: block(6),
            orientation_covariance_rad2: block(0),
            geodetic: None,
            gnss_measurements: self.gnss_used,
            status: self.status.clone(),
        })
    }
}

#[cfg(test)]
mod tests;
