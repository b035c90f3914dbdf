//! The estimator stage: chiro-estimator's sliding window ([`chiro_estimator::driver`]) on the
//! log's IMU and raw GNSS, one estimate per GNSS epoch (per keyframe in IMU-only mode).
//!
//! Inputs: [`topics::IMU`] (`sensor_msgs/Imu`), [`GNSS_RAW`] (`chiro_msgs/GnssEpoch`, what
//! `chiro sim` writes), [`topics::UBX`] (raw UBX frames: RXM-RAWX epochs, RXM-SFRBX
//! ephemerides; what `chiro import ublox` writes), [`topics::RINEX_NAV`] (a RINEX navigation
//! file as text, what `chiro import rinex` writes) and `[estimator] nav_file`. Camera images,
//! depth and camera info are used in mode `rgbd-odometry` ([`chiro_estimator::rgbd`]: the visual
//! front end and the window's visual factors with depth, camera only): each colour frame is paired
//! with the depth image of the same stamp (a colour frame whose depth never comes is processed
//! without depth, counted in [`Skips::depth_missing`]), and every frame gets a pose. In mode
//! `vio` ([`chiro_estimator::vio`], camera + IMU; GNSS only places it in the world) the same colour/depth pairs go through
//! the front end into the visual–inertial window with the IMU; the IMU is taken on the image
//! stamp scale (the messages' header stamps, not GPS time), one estimate per keyframe (none
//! while the VIO has dead reckoned on the IMU alone for longer than
//! [`EstimatorStageConfig::vio_max_dead_reckoning_s`]); below 320 px wide the front end's pixel
//! sizes are scaled to the image (`FrontEndConfig::for_image_width`). In the other modes they
//! are counted only.
//!
//! Frames in `vio` (ROS REP-105): the VIO's odometry frame `odom` is gravity-aligned with the
//! first keyframe's yaw and position, and rigid: the map is built there. With GNSS in the log
//! (raw epochs and ephemerides) the GNSS–VI alignment fits `world_from_odom` (ψ and anchor from
//! the SPP fixes, refit as fixes come; [`Driver::world_from_odom`]); from its first fit on
//! [`topics::POSE`] is in `world` and each keyframe estimate also sends the `world → odom`
//! transform on [`topics::TF`]. Without GNSS everything is in `odom` and no `world → odom` goes
//! out. [`CAMERA_POSE`] is always in `odom`, so the map never jumps at a fit.
//!
//! Outputs, only once the window is initialized (before that, [`STATUS`] alone):
//! - [`topics::POSE`] `geometry_msgs/PoseStamped` `world_from_body` in the world ENU frame
//!   (frame `world`; in `vio` frame `odom` until the GNSS–VI alignment's first fit), and the
//!   same as a [`topics::TF`] transform `world → body` (`odom → body`);
//! - `vio`, once aligned: [`topics::TF`] `world → odom` (header frame `world`, child `odom`)
//!   with each keyframe estimate;
//! - [`STATE`] (JSON with a JSON schema): velocity, IMU biases, position and orientation
//!   covariance, status, GNSS measurements used;
//! - [`FIX`] `sensor_msgs/NavSatFix` of the body (GNSS runs, or with a configured origin);
//! - [`topics::ENU_ORIGIN`] `sensor_msgs/NavSatFix` once, when the world frame is known;
//! - [`CAMERA_POSE`] `world_from_camera` at each depth frame's stamp (the latest keyframe
//!   propagated with the IMU since, then `body_from_camera` from `/tf_static` or identity),
//!   which the TSDF stage can take as its poses (`runtime.pose_source = "estimator"`). In `vio`:
//!   `odom_from_camera` (frame `odom`) at each colour+depth frame while the VIO runs with status
//!   `ok` (a degraded VIO's pose, on the IMU alone or with too few tracked features, can drift
//!   by metres in seconds and is not sent), as `chiro demo --map-poses estimate` fuses.
//!
//! [`STATUS`] (JSON with a JSON schema) goes out whenever the status changes and with each
//! estimate: `initializing` / `ok` / `degraded` with the reason and the skip counters. Bad
//! inputs (IMU time going backwards, NaN, undecodable messages) are skipped, counted
//! ([`Stage::failed`]) and make the next status `degraded` with the reason; never fatal.

use std::sync::Arc;

use chiro_estimator::driver::{Driver, DriverConfig, DriverMode, Estimate, Status};
use chiro_estimator::gnss::{EphemerisStore, SppConfig, models, ubx};
use chiro_estimator::preintegration::ImuNoise;
use chiro_estimator::rgbd::{RgbdConfig, RgbdEstimate, RgbdOdometry};
use chiro_estimator::vio::{ImuStartConfig, Vio, VioConfig};
use chiro_estimator::vision::{DepthInput, FrontEndConfig};
use chiro_estimator::window::WindowConfig;
use chiro_estimator::window::gnss_input::GnssInputConfig;
use chiro_estimator::window::init::InitConfig;
use chiro_types::geo::Geodetic;
use chiro_types::gnss::{ObservationEpoch, SatId, SatObservation, Signal};
use chiro_types::time::GpsTime;
use chiro_types::{DepthMm, ImageView, PinholeCamera, Rgb8, Stamp};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use crate::import::topics;
use crate::pipeline::{Envelope, Stage};
use crate::wire::{self, GnssEpochMsg, Header, ImuMsg, NavSatFixMsg, PoseStampedMsg, TfMessage, TransformStampedMsg};

/// Raw GNSS epochs (`chiro_msgs/GnssEpoch`), as `chiro sim` writes them.
pub const GNSS_RAW: &str = "/gnss/raw";
/// The estimator's per-epoch state (JSON).
pub const STATE: &str = "/chiro/estimator/state";
/// The estimator's status (JSON).
pub const STATUS: &str = "/chiro/estimator/status";
/// The estimated body position as a fix (`sensor_msgs/NavSatFix`).
pub const FIX: &str = "/chiro/estimator/fix";
/// `world_from_camera` at each depth frame (`geometry_msgs/PoseStamped`); in mode `vio`
/// `odom_from_camera`, frame `odom`.
pub const CAMERA_POSE: &str = "/chiro/estimator/camera_pose";
/// The static transforms (`body → camera`).
pub const TF_STATIC: &str = "/tf_static";

/// What the estimator runs on (`[estimator] mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EstimatorMode {
    /// IMU + raw GNSS when GNSS comes; IMU only if no GNSS epoch arrives within
    /// `gnss_timeout_s` of the first IMU reading.
    #[default]
    Auto,
    /// IMU + raw GNSS, tightly coupled.
    GnssImu,
    /// IMU only (dead reckoning; drifts).
    Imu,
    /// No estimator (as `enabled = false`).
    Off,
    /// RGB-D odometry: camera only (colour + depth + camera info), no IMU, no GNSS; the world
    /// frame is the first camera frame and the body is the camera.
    RgbdOdometry,
    /// Visual–inertial odometry: camera (colour + depth + camera info) and IMU in the odometry
    /// frame `odom` (gravity-aligned with the first keyframe's yaw and position); with GNSS in
    /// the log the GNSS–VI alignment's `world → odom` places it in the world ENU frame.
    Vio,
}

/// The `[estimator]` table of the config.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EstimatorStageConfig {
    /// Run the stage (default false; with it, `/chiro/pose` and `/tf` are the estimator's).
    pub enabled: bool,
    /// `auto` (default), `gnss-imu`, `imu`, `off`, `rgbd-odometry`, `vio`.
    pub mode: EstimatorMode,
    /// Keyframes in the sliding window before the oldest is marginalized (10).
    pub window_keyframes: usize,
    /// Accelerometer white noise, m/s²/√Hz (4e-3: chiro-sim's IMU, doubled).
    pub accel_noise_density: f64,
    /// Gyro white noise, rad/s/√Hz (3.4e-4).
    pub gyro_noise_density: f64,
    /// Accelerometer bias random walk, m/s³/√Hz (3e-3).
    pub accel_bias_walk: f64,
    /// Gyro bias random walk, rad/s²/√Hz (2e-5).
    pub gyro_bias_walk: f64,
    /// Gravity, m/s² (9.80665).
    pub gravity_mps2: f64,
    /// Pseudorange sigma, m (3).
    pub pseudorange_sigma_m: f64,
    /// Range-rate (Doppler) sigma, m/s (0.1).
    pub range_rate_sigma_mps: f64,
    /// Elevation mask, degrees (10).
    pub elevation_mask_deg: f64,
    /// Receiver clock bias white noise, m²/s (10).
    pub clock_bias_q: f64,
    /// Receiver clock drift white noise, m²/s³ (1).
    pub clock_drift_q: f64,
    /// Levenberg–Marquardt iterations per solve (10).
    pub max_iterations: usize,
    /// SPP (initialization) refuses a fix with PDOP above this (8).
    pub spp_max_pdop: f64,
    /// SPP refuses a fix with a post-fit residual RMS above this, m (15).
    pub spp_max_residual_rms_m: f64,
    /// Epochs with an SPP fix needed to initialize (5).
    pub init_min_epochs: usize,
    /// Initialization is retried on at most this many latest epochs (30).
    pub init_max_epochs: usize,
    /// Horizontal velocity change needed to see the yaw at initialization, m/s (0.3).
    pub init_min_excitation_mps: f64,
    /// The world ENU origin as `[lat_deg, lon_deg, height_m]`; empty (default): the first
    /// good SPP fix (the window's anchor).
    pub origin_llh: Vec<f64>,
    /// A RINEX navigation file with the broadcast ephemerides (default empty: those in the
    /// log, on `/gnss/rinex/nav` or in UBX RXM-SFRBX).
    pub nav_file: String,
    /// Keyframe period in IMU-only mode, s (1).
    pub imu_keyframe_period_s: f64,
    /// In `auto`, IMU only if no GNSS epoch came this long after the first IMU reading, s (5).
    pub gnss_timeout_s: f64,
    /// GNSS antenna position in the body (IMU) frame, m.
    pub lever_arm_body_m: [f64; 3],
    /// `rgbd-odometry`: refine keyframe poses in the sliding window (default true; false:
    /// frame-to-frame motion-only poses against depth points only).
    pub rgbd_use_window: bool,
    /// `vio`: start the window at the first keyframe from the IMU (roll and pitch from the mean
    /// accelerometer over 0.5 s, velocity 0, at rest the mean gyro as its bias; chiro-estimator's
    /// `ImuStartConfig` defaults) instead of after the visual–inertial alignment of 8 keyframes
    /// tracked by depth points, which restarts while few features have depth (outdoors, façades
    /// beyond the depth range). A reinitialization then restarts at once from the IMU-propagated
    /// state. Default true.
    pub vio_imu_start: bool,
    /// `vio`: a keyframe with fewer tracked landmarks than this is `degraded` (its camera pose
    /// is not sent), count (12, chiro-estimator's default; `chiro demo` uses 8 at 160x120).
    pub vio_min_tracked: usize,
    /// `vio`: after this long without tracked landmarks or GNSS, the VIO sends no pose until
    /// it is constrained again (its IMU-only pose drifts by hundreds of metres in a minute), s
    /// (5, chiro-estimator's default).
    pub vio_max_dead_reckoning_s: f64,
    /// `vio`: the front end's feature grid cell at 320 px image width, px (scaled with the
    /// width; default 32, chiro-estimator's; `chiro run` takes 16 on a simulated log, whose
    /// flat-shaded surfaces give few corners).
    pub vio_grid_cell_px: usize,
    /// `vio`: the front end's absolute corner threshold (smaller structure-tensor eigenvalue,
    /// grey levels² per px²; default 2, chiro-estimator's; 0.5 on a simulated log).
    pub vio_min_corner_score: f64,
}

impl Default for EstimatorStageConfig {
    fn default() -> Self {
        EstimatorStageConfig {
            enabled: false,
            mode: EstimatorMode::Auto,
            window_keyframes: 10,
            accel_noise_density: 4e-3,
            gyro_noise_density: 3.4e-4,
            accel_bias_walk: 3e-3,
            gyro_bias_walk: 2e-5,
            gravity_mps2: chiro_types::imu::STANDARD_GRAVITY,
            pseudorange_sigma_m: 3.0,
            range_rate_sigma_mps: 0.1,
            elevation_mask_deg: 10.0,
            clock_bias_q: 10.0,
            clock_drift_q: 1.0,
            max_iterations: 10,
            spp_max_pdop: 8.0,
            spp_max_residual_rms_m: 15.0,
            init_min_epochs: 5,
            init_max_epochs: 30,
            init_min_excitation_mps: 0.3,
            origin_llh: Vec::new(),
            nav_file: String::new(),
            imu_keyframe_period_s: 1.0,
            gnss_timeout_s: 5.0,
            lever_arm_body_m: [0.0; 3],
            rgbd_use_window: true,
            vio_imu_start: true,
            vio_min_tracked: 12,
            vio_max_dead_reckoning_s: 5.0,
            vio_grid_cell_px: FrontEndConfig::default().grid_cell_px,
            vio_min_corner_score: FrontEndConfig::default().min_corner_score,
        }
    }
}

impl EstimatorStageConfig {
    /// Whether the stage runs.
    pub fn runs(&self) -> bool {
        self.enabled && self.mode != EstimatorMode::Off
    }

    /// Range checks; errors name the field.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("accel_noise_density", self.accel_noise_density),
            ("gyro_noise_density", self.gyro_noise_density),
            ("accel_bias_walk", self.accel_bias_walk),
            ("gyro_bias_walk", self.gyro_bias_walk),
            ("gravity_mps2", self.gravity_mps2),
            ("pseudorange_sigma_m", self.pseudorange_sigma_m),
            ("range_rate_sigma_mps", self.range_rate_sigma_mps),
            ("clock_bias_q", self.clock_bias_q),
            ("clock_drift_q", self.clock_drift_q),
            ("spp_max_pdop", self.spp_max_pdop),
            ("spp_max_residual_rms_m", self.spp_max_residual_rms_m),
            ("init_min_excitation_mps", self.init_min_excitation_mps),
            ("imu_keyframe_period_s", self.imu_keyframe_period_s),
            ("gnss_timeout_s", self.gnss_timeout_s),
            ("vio_max_dead_reckoning_s", self.vio_max_dead_reckoning_s),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("estimator.{name} must be finite and > 0, is {v}"));
            }
        }
        if !(self.elevation_mask_deg.is_finite() && (0.0..90.0).contains(&self.elevation_mask_deg)) {
            return Err(format!("estimator.elevation_mask_deg must be in [0, 90), is {}", self.elevation_mask_deg));
        }
        if !(2..=1000).contains(&self.window_keyframes) {
            return Err(format!("estimator.window_keyframes must be in 2..=1000, is {}", self.window_keyframes));
        }
        if self.max_iterations == 0 {
            return Err("estimator.max_iterations must be at least 1".into());
        }
        if !(4..=512).contains(&self.vio_grid_cell_px) {
            return Err(format!("estimator.vio_grid_cell_px must be in 4..=512, is {}", self.vio_grid_cell_px));
        }
        if !(self.vio_min_corner_score.is_finite() && self.vio_min_corner_score > 0.0) {
            return Err(format!(
                "estimator.vio_min_corner_score must be finite and > 0, is {}",
                self.vio_min_corner_score
            ));
        }
        if !(1..=10_000).contains(&self.vio_min_tracked) {
            return Err(format!("estimator.vio_min_tracked must be in 1..=10000, is {}", self.vio_min_tracked));
        }
        if self.init_min_epochs < 2 || self.init_max_epochs < self.init_min_epochs {
            return Err(format!(
                "estimator.init_min_epochs ({}) must be >= 2 and estimator.init_max_epochs ({}) at least that",
                self.init_min_epochs, self.init_max_epochs
            ));
        }
        match self.origin_llh[..] {
            [] => {}
            [lat, lon, h] if lat.abs() <= 90.0 && lon.abs() <= 180.0 && h.is_finite() && h.abs() < 1e5 => {}
            _ => {
                return Err(format!(
                    "estimator.origin_llh must be empty or [lat_deg, lon_deg, height_m] in range, is {:?}",
                    self.origin_llh
                ));
            }
        }
        if self.lever_arm_body_m.iter().any(|v| !v.is_finite()) {
            return Err("estimator.lever_arm_body_m must be finite".into());
        }
        self.driver_config(DriverMode::GnssImu).and_then(|c| {
            c.window.validate()?;
            c.input.validate()?;
            c.spp.validate()?;
            c.init.validate()
        })
    }

    /// The driver settings for `mode`.
    pub fn driver_config(&self, mode: DriverMode) -> Result<DriverConfig, String> {
        let noise = ImuNoise {
            accel_sigma: self.accel_noise_density,
            gyro_sigma: self.gyro_noise_density,
            integration_sigma: 0.0,
            accel_bias_sigma: self.accel_bias_walk,
            gyro_bias_sigma: self.gyro_bias_walk,
        };
        let window = WindowConfig {
            max_keyframes: self.window_keyframes,
            imu_noise: noise,
            gravity_mps2: self.gravity_mps2,
            clock_bias_q: self.clock_bias_q,
            clock_drift_q: self.clock_drift_q,
            max_iterations: self.max_iterations,
            relative_tolerance: 1e-6,
            ..WindowConfig::default()
        };
        let input = GnssInputConfig {
            pseudorange_sigma_m: self.pseudorange_sigma_m,
            range_rate_sigma_mps: self.range_rate_sigma_mps,
            elevation_mask_deg: self.elevation_mask_deg,
            ..GnssInputConfig::default()
        };
        let spp = SppConfig {
            elevation_mask_deg: self.elevation_mask_deg,
            max_pdop: Some(self.spp_max_pdop),
            max_residual_rms_m: Some(self.spp_max_residual_rms_m),
            ..SppConfig::default()
        };
        let init = InitConfig {
            min_epochs: self.init_min_epochs,
            min_excitation_mps: self.init_min_excitation_mps,
            gravity_mps2: self.gravity_mps2,
            lever_arm_body_m: self.lever_arm_body_m,
            ..InitConfig::default()
        };
        let origin = match self.origin_llh[..] {
            [lat, lon, h] => Some(Geodetic::from_deg(lat, lon, h)),
            _ => None,
        };
        Ok(DriverConfig {
            mode,
            window,
            input,
            spp,
            init,
            init_max_epochs: self.init_max_epochs,
            origin,
            imu_keyframe_period_s: self.imu_keyframe_period_s,
        })
    }
}

/// Skip counters (in the status messages and the stage summary).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct Skips {
    /// IMU messages refused (undecodable, non-finite, time not increasing).
    pub imu: u64,
    /// GNSS epochs refused (undecodable, no time, time not increasing) or failed in the window.
    pub gnss: u64,
    /// Navigation messages (UBX frames, RINEX nav text) that could not be used.
    pub nav: u64,
    /// Camera frames refused in `rgbd-odometry` (undecodable, wrong size, stamp not increasing,
    /// depth without a colour frame).
    pub camera: u64,
    /// Colour frames processed without depth (no depth image of the same stamp, or an
    /// undecodable one) in `rgbd-odometry`.
    pub depth_missing: u64,
}

/// The estimator stage.
pub struct EstimatorStage {
    cfg: EstimatorStageConfig,
    driver: Driver,
    store: EphemerisStore,
    nav_decoder: ubx::NavDecoder,
    skips: Skips,
    /// The reason of the latest skip, reported (degraded) with the next status.
    problem: Option<String>,
    last_status: Option<(String, String)>,
    origin_sent: bool,
    first_imu_s: Option<f64>,
    gnss_seen: bool,
    auto_fell_back: bool,
    images_seen: u64,
    body_from_camera: Isometry3<f64>,
    latest: Option<Estimate>,
    estimates: u64,
    last_log_time_ns: u64,
    /// `rgbd-odometry`: the odometry once the camera info came.
    rgbd: Option<RgbdOdometry>,
    /// `rgbd-odometry`: the colour frame waiting for its depth image.
    pending_color: Option<Envelope>,
    /// How far apart a colour frame's and its depth image's stamps may be, ns.
    sync_tolerance_ns: i64,
    /// `rgbd-odometry`: the latest frame's tracking problem (None: ok; no frame yet: initializing).
    rgbd_status: Option<Option<String>>,
    /// `rgbd-odometry`: the latest estimate's stamp.
    rgbd_last_stamp: Option<Stamp>,
    /// `vio`: the driver runs the VIO (built when the camera info came).
    vio_ready: bool,
    /// `vio`: the header of the frame last given to the VIO (its keyframe estimate's stamp).
    frame_header: Option<Header>,
}

impl std::fmt::Debug for EstimatorStage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EstimatorStage").field("driver", &self.driver).field("skips", &self.skips).finish()
    }
}

fn to_gps_s(stamp: Stamp) -> Option<f64> {
    GpsTime::from_stamp(stamp).map(|t| t.secs_since_epoch())
}

fn header_stamp(h: &Header) -> Stamp {
    Stamp::from_nanos(i64::from(h.sec) * 1_000_000_000 + i64::from(h.nanosec))
}

fn gps_header(time_s: f64, frame: &str) -> Header {
    let stamp = GpsTime::from_secs_since_epoch(time_s).map_or(Stamp::ZERO, |t| t.to_stamp());
    Header::new(stamp, frame)
}

/// A raw GNSS epoch message as an observation epoch; NaN fields are "not measured".
pub fn observation_epoch(msg: &GnssEpochMsg) -> Result<ObservationEpoch, String> {
    if !(msg.gps_tow_s.is_finite() && (0.0..604_800.0).contains(&msg.gps_tow_s)) {
        return Err(format!("gps_tow_s {} out of range", msg.gps_tow_s));
    }
    let time = Some(GpsTime { week: msg.gps_week, tow_s: msg.gps_tow_s });
    let finite = |v: f64| v.is_finite().then_some(v);
    let mut observations = Vec::with_capacity(msg.observations.len());
    for o in &msg.observations {
        let sat: SatId = o.sat_id.parse().map_err(|e| format!("{e}"))?;
        let mut c = o.signal.chars();
        let (Some(band), Some(code), None) = (c.next().and_then(|b| b.to_digit(10)), c.next(), c.next()) else {
            return Err(format!("signal `{}` is not a RINEX 3 code like 1C", o.signal));
        };
        let mut s = SatObservation::new(sat, Signal { band: band as u8, code });
        s.pseudorange_m = finite(o.pseudorange_m);
        s.carrier_phase_cycles = finite(o.carrier_phase_cycles);
        s.doppler_hz = finite(o.doppler_hz);
        s.cn0_dbhz = finite(o.cn0_dbhz);
        s.lock_time_s = finite(o.lock_time_s);
        s.pseudorange_std_m = finite(o.pseudorange_std_m);
        observations.push(s);
    }
    Ok(ObservationEpoch { time, observations })
}

fn json_schema_envelope(topic: &str, name: &str, schema: &str, log_time_ns: u64, v: &serde_json::Value) -> Envelope {
    Envelope {
        schema: Some(Arc::new((name.to_owned(), "jsonschema".to_owned(), schema.as_bytes().to_vec()))),
        ..Envelope::json(topic, log_time_ns, v)
    }
}

pub(crate) const STATUS_SCHEMA: &str = r#"{"type":"object","title":"chiro.EstimatorStatus","properties":{"stamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"status":{"type":"string","enum":["initializing","ok","degraded"]},"reason":{"type":"string"},"mode":{"type":"string"},"estimates":{"type":"integer"},"skips":{"type":"object","properties":{"imu":{"type":"integer"},"gnss":{"type":"integer"},"nav":{"type":"integer"},"camera":{"type":"integer"},"depth_missing":{"type":"integer"}}},"ephemerides":{"type":"integer"},"images_seen":{"type":"integer"}}}"#;
pub(crate) const STATE_SCHEMA: &str = r#"{"type":"object","title":"chiro.EstimatorState","properties":{"stamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"frame_id":{"type":"string"},"status":{"type":"string"},"reason":{"type":"string"},"position_m":{"type":"array","items":{"type":"number"}},"orientation_xyzw":{"type":"array","items":{"type":"number"}},"velocity_mps":{"type":"array","items":{"type":"number"}},"accel_bias_mps2":{"type":"array","items":{"type":"number"}},"gyro_bias_radps":{"type":"array","items":{"type":"number"}},"position_covariance_m2":{"type":["array","null"],"items":{"type":"number"}},"orientation_covariance_rad2":{"type":["array","null"],"items":{"type":"number"}},"gnss_measurements":{"type":"integer"}}}"#;

fn stamp_json(h: &Header) -> serde_json::Value {
    serde_json::json!({ "sec": h.sec, "nsec": h.nanosec })
}

fn v3(v: &Vector3<f64>) -> wire::Vector3 {
    wire::Vector3 { x: v.x, y: v.y, z: v.z }
}

fn quat(q: &UnitQuaternion<f64>) -> wire::Quaternion {
    wire::Quaternion { x: q.i, y: q.j, z: q.k, w: q.w }
}

impl EstimatorStage {
    /// Pairs a colour frame with a depth image whose stamp is within `tolerance_s` of its own
    /// (`runtime.sync_tolerance_s`); 0 (the default of `new`): the same stamp only.
    pub fn with_sync_tolerance(mut self, tolerance_s: f64) -> Self {
        self.sync_tolerance_ns =
            if tolerance_s.is_finite() && tolerance_s > 0.0 { (tolerance_s * 1e9) as i64 } else { 0 };
        self
    }

    /// A stage with `cfg` (validated here; a `nav_file` is read here).
    pub fn new(cfg: &EstimatorStageConfig) -> Result<Self, String> {
        cfg.validate()?;
        let mode = match cfg.mode {
            EstimatorMode::Imu => DriverMode::Imu,
            _ => DriverMode::GnssImu,
        };
        let driver = Driver::new(cfg.driver_config(mode)?).map_err(|e| format!("estimator: {e}"))?;
        let mut store = EphemerisStore::new();
        if !cfg.nav_file.is_empty() {
            let nav = chiro_estimator::gnss::rinex::read_navigation_file(std::path::Path::new(&cfg.nav_file))
                .map_err(|e| format!("estimator.nav_file: {e}"))?;
            for e in nav.kepler {
                store.insert(e);
            }
            store.klobuchar = nav.klobuchar;
        }
        Ok(EstimatorStage {
            cfg: cfg.clone(),
            driver,
            store,
            nav_decoder: ubx::NavDecoder::new(),
            skips: Skips::default(),
            problem: None,
            last_status: None,
            origin_sent: false,
            first_imu_s: None,
            gnss_seen: false,
            auto_fell_back: false,
            images_seen: 0,
            body_from_camera: Isometry3::identity(),
            latest: None,
            estimates: 0,
            last_log_time_ns: 0,
            rgbd: None,
            pending_color: None,
            sync_tolerance_ns: 0,
            rgbd_status: None,
            rgbd_last_stamp: None,
            vio_ready: false,
            frame_header: None,
        })
    }

    /// The skips so far.
    pub fn skips(&self) -> Skips {
        self.skips
    }

    fn skip(&mut self, which: &str, reason: String) {
        match which {
            "imu" => self.skips.imu += 1,
            "gnss" => self.skips.gnss += 1,
            "camera" => self.skips.camera += 1,
            "depth" => self.skips.depth_missing += 1,
            _ => self.skips.nav += 1,
        }
        self.problem = Some(format!("{which} input skipped: {reason}"));
    }

    fn mode_name(&self) -> &'static str {
        match (self.cfg.mode, self.auto_fell_back) {
            (EstimatorMode::Auto, true) => "auto (imu: no GNSS)",
            (EstimatorMode::Auto, false) => "auto",
            (EstimatorMode::GnssImu, _) => "gnss-imu",
            (EstimatorMode::Imu, _) => "imu",
            (EstimatorMode::RgbdOdometry, _) => "rgbd-odometry",
            (EstimatorMode::Vio, _) => "vio",
            _ => "off",
        }
    }

    /// The status to report now: the driver's, degraded by a skip since the last report.
    fn current_status(&mut self) -> (String, String) {
        let s = if self.cfg.mode == EstimatorMode::RgbdOdometry {
            match &self.rgbd_status {
                None => Status::Initializing("waiting for camera info, colour and depth".into()),
                Some(None) => Status::Ok,
                Some(Some(r)) => Status::Degraded(r.clone()),
            }
        } else if self.cfg.mode == EstimatorMode::Vio && !self.vio_ready {
            Status::Initializing("waiting for camera info".into())
        } else {
            self.driver.status().clone()
        };
        let problem = self.problem.take();
        match (&s, problem) {
            (Status::Ok, Some(p)) => ("degraded".into(), p),
            (Status::Degraded(r), Some(p)) => ("degraded".into(), format!("{r}; {p}")),
            (Status::Initializing(r), Some(p)) => ("initializing".into(), format!("{r}; {p}")),
            (s, None) => (s.name().into(), s.reason().into()),
        }
    }

    fn status_envelope(&self, log_time_ns: u64, header: &Header, status: &(String, String)) -> Envelope {
        let v = serde_json::json!({
            "stamp": stamp_json(header),
            "status": status.0,
            "reason": status.1,
            "mode": self.mode_name(),
            "estimates": self.estimates,
            "skips": self.skips,
            "ephemerides": self.store.len(),
            "images_seen": self.images_seen,
        });
        json_schema_envelope(STATUS, "chiro.EstimatorStatus", STATUS_SCHEMA, log_time_ns, &v)
    }

    /// A status message if the status changed (or `force`).
    fn maybe_status(&mut self, log_time_ns: u64, header: &Header, force: bool, out: &mut Vec<Envelope>) {
        let st = self.current_status();
        if force || self.last_status.as_ref() != Some(&st) {
            out.push(self.status_envelope(log_time_ns, header, &st));
            self.last_status = Some(st);
        }
    }

    /// `vio`: `world_from_odom` once the GNSS–VI alignment has a fit (else `None`: the
    /// estimates are in `odom`); `None` in the other modes.
    fn world_from_odom(&self) -> Option<Isometry3<f64>> {
        if self.cfg.mode == EstimatorMode::Vio { self.driver.world_from_odom() } else { None }
    }

    /// The frame [`topics::POSE`] is in now: `odom` in `vio` before the GNSS–VI alignment's
    /// first fit (and without GNSS), else `world`.
    fn pose_frame(&self) -> &'static str {
        if self.cfg.mode == EstimatorMode::Vio && self.world_from_odom().is_none() { "odom" } else { "world" }
    }

    fn publish(&mut self, e: Estimate, log_time_ns: u64, out: &mut Vec<Envelope>) {
        self.estimates += 1;
        let world_from_odom = self.world_from_odom();
        let frame = self.pose_frame();
        // VIO runs on the image stamps: its keyframe is the frame just given to it.
        let header = match (&self.frame_header, self.cfg.mode) {
            (Some(h), EstimatorMode::Vio) => Header { frame_id: frame.into(), ..h.clone() },
            _ => gps_header(e.time_s, frame),
        };
        if !self.origin_sent
            && let Some(world) = self.driver.world()
        {
            let o = world.origin();
            let msg = NavSatFixMsg {
                header: header.clone(),
                status: 0,
                service: 1,
                latitude_deg: o.lat_deg(),
                longitude_deg: o.lon_deg(),
                altitude_m: o.height_m,
                ..Default::default()
            };
            out.push(Envelope::ros(topics::ENU_ORIGIN, log_time_ns, &msg));
            self.origin_sent = true;
        }
        let pose =
            PoseStampedMsg { header: header.clone(), position: v3(&e.position_m), orientation: quat(&e.orientation) };
        out.push(Envelope::ros(topics::POSE, log_time_ns, &pose));
        let tf = TransformStampedMsg {
            header: header.clone(),
            child_frame_id: "body".into(),
            translation: pose.position,
            rotation: pose.orientation,
        };
        out.push(Envelope::ros(topics::TF, log_time_ns, &TfMessage { transforms: vec![tf] }));
        if let Some(w) = world_from_odom {
            // REP-105's `world → odom` (refit while GNSS comes): the map built in `odom` goes
            // into the world by it.
            let tf = TransformStampedMsg {
                header: Header { frame_id: "world".into(), ..header.clone() },
                child_frame_id: "odom".into(),
                translation: v3(&w.translation.vector),
                rotation: quat(&w.rotation),
            };
            out.push(Envelope::ros(topics::TF, log_time_ns, &TfMessage { transforms: vec![tf] }));
        }
        let st = self.current_status();
        let flat = |m: &Option<nalgebra::Matrix3<f64>>| m.map(|m| m.transpose().iter().copied().collect::<Vec<f64>>());
        let state = serde_json::json!({
            "stamp": stamp_json(&header),
            "frame_id": frame,
            "status": st.0,
            "reason": st.1,
            "position_m": [e.position_m.x, e.position_m.y, e.position_m.z],
            "orientation_xyzw": [e.orientation.i, e.orientation.j, e.orientation.k, e.orientation.w],
            "velocity_mps": [e.velocity_mps.x, e.velocity_mps.y, e.velocity_mps.z],
            "accel_bias_mps2": [e.bias.accel.x, e.bias.accel.y, e.bias.accel.z],
            "gyro_bias_radps": [e.bias.gyro.x, e.bias.gyro.y, e.bias.gyro.z],
            "position_covariance_m2": flat(&e.position_covariance_m2),
            "orientation_covariance_rad2": flat(&e.orientation_covariance_rad2),
            "gnss_measurements": e.gnss_measurements,
        });
        out.push(json_schema_envelope(STATE, "chiro.EstimatorState", STATE_SCHEMA, log_time_ns, &state));
        if let Some(g) = e.geodetic {
            let mut cov = [0.0; 9];
            let cov_type = match e.position_covariance_m2 {
                Some(c) => {
                    for (k, v) in cov.iter_mut().enumerate() {
                        *v = c[(k / 3, k % 3)];
                    }
                    3
                }
                None => 0,
            };
            let fix = NavSatFixMsg {
                header: Header { frame_id: "body".into(), ..header.clone() },
                status: if e.gnss_measurements > 0 { 0 } else { -1 },
                service: 1,
                latitude_deg: g.lat_deg(),
                longitude_deg: g.lon_deg(),
                altitude_m: g.height_m,
                position_covariance: cov,
                position_covariance_type: cov_type,
            };
            out.push(Envelope::ros(FIX, log_time_ns, &fix));
        }
        out.push(self.status_envelope(log_time_ns, &header, &st));
        self.last_status = Some(st);
        self.latest = Some(e);
    }

    fn on_imu(&mut self, input: &Envelope, out: &mut Vec<Envelope>) {
        let msg: ImuMsg = match wire::decode(&input.data) {
            Ok(m) => m,
            Err(e) => return self.skip("imu", e.to_string()),
        };
        let a = Vector3::new(msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z);
        let g = Vector3::new(msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z);
        if self.cfg.mode == EstimatorMode::Vio {
            // On the image stamp scale (the frames' header stamps), as the VIO pairs them.
            if !self.vio_ready {
                return self.maybe_status(input.log_time_ns, &msg.header, false, out);
            }
            let t = header_stamp(&msg.header).as_secs_f64();
            if let Err(e) = self.driver.push_imu(t, a, g) {
                self.skip("imu", e.to_string());
            }
            return self.maybe_status(input.log_time_ns, &msg.header, false, out);
        }
        let Some(t) = to_gps_s(header_stamp(&msg.header)) else {
            return self.skip("imu", "stamp before the GPS epoch".into());
        };
        let first = *self.first_imu_s.get_or_insert(t);
        if self.cfg.mode == EstimatorMode::Auto
            && !self.gnss_seen
            && !self.auto_fell_back
            && t - first > self.cfg.gnss_timeout_s
        {
            // No GNSS: IMU only from here.
            if let Ok(c) = self.cfg.driver_config(DriverMode::Imu)
                && let Ok(d) = Driver::new(c)
            {
                self.driver = d;
                self.auto_fell_back = true;
                self.problem =
                    Some(format!("no GNSS epoch within {} s of the first IMU reading", self.cfg.gnss_timeout_s));
            }
        }
        match self.driver.push_imu(t, a, g) {
            Ok(Some(e)) => self.publish(e, input.log_time_ns, out),
            Ok(None) => self.poll(&msg.header, input.log_time_ns, out),
            Err(e) => {
                self.skip("imu", e.to_string());
                self.maybe_status(input.log_time_ns, &msg.header, false, out);
            }
        }
    }

    fn on_epoch(&mut self, epoch: ObservationEpoch, header: &Header, log_time_ns: u64, out: &mut Vec<Envelope>) {
        self.gnss_seen = true;
        if self.auto_fell_back {
            self.skips.gnss += 1;
            return;
        }
        if let Err(e) = self.driver.push_epoch(&epoch) {
            self.skip("gnss", e.to_string());
        }
        self.poll(header, log_time_ns, out);
    }

    /// Runs the GNSS epochs the IMU has reached; publishes what they gave.
    fn poll(&mut self, header: &Header, log_time_ns: u64, out: &mut Vec<Envelope>) {
        match self.driver.poll(&self.store) {
            Ok(estimates) if !estimates.is_empty() => {
                for e in estimates {
                    self.publish(e, log_time_ns, out);
                }
            }
            Ok(_) => self.maybe_status(log_time_ns, header, false, out),
            Err(e) => {
                self.skip("gnss", e.to_string());
                self.maybe_status(log_time_ns, header, false, out);
            }
        }
    }

    fn on_ubx(&mut self, input: &Envelope, out: &mut Vec<Envelope>) {
        let week_hint = GpsTime::from_stamp(Stamp::from_nanos(input.log_time_ns as i64)).map_or(0, |t| t.week);
        let data = input.data.clone();
        for frame in ubx::frames(&data) {
            let f = match frame {
                Ok(f) => f,
                Err(e) => {
                    self.skip("nav", format!("UBX frame: {e:?}"));
                    continue;
                }
            };
            match (f.class, f.id) {
                (0x02, 0x15) => match ubx::decode_rawx(f.payload) {
                    Ok(r) => {
                        let header = Header::new(Stamp::from_nanos(input.log_time_ns as i64), "gnss");
                        self.on_epoch(r.epoch, &header, input.log_time_ns, out);
                    }
                    Err(e) => self.skip("gnss", format!("RXM-RAWX: {e}")),
                },
                (0x02, 0x13) => match self.nav_decoder.feed(f.payload, week_hint) {
                    Ok(Some(ubx::NavEvent::Ephemeris(e))) => self.store.insert(e),
                    Ok(Some(ubx::NavEvent::Klobuchar(k))) => self.store.klobuchar = Some(k),
                    Ok(None) => {}
                    // Subframes the decoder cannot use (other signals, parity) are common.
                    Err(_) => {}
                },
                _ => {}
            }
        }
    }

    /// `world_from_camera` at the frame's stamp: the latest keyframe propagated with the IMU
    /// since ([`Driver::predict`]), then `body_from_camera`.
    fn camera_pose(&self, header: &Header, log_time_ns: u64) -> Option<Envelope> {
        let t = to_gps_s(header_stamp(header))?;
        let (p, q) = self.driver.predict(t)?;
        let c = Isometry3::from_parts(Translation3::from(p), q) * self.body_from_camera;
        let msg = PoseStampedMsg {
            header: Header { frame_id: "world".into(), ..header.clone() },
            position: v3(&c.translation.vector),
            orientation: quat(&c.rotation),
        };
        Some(Envelope::ros(CAMERA_POSE, log_time_ns, &msg))
    }
}

/// `rgbd-odometry`: camera info, colour and depth in; a pose per colour frame out.
impl EstimatorStage {
    /// `vio`: `odom_from_camera` at the frame's stamp (the VIO's odometry frame, never moved by
    /// the GNSS–VI alignment: the newest keyframe propagated with the IMU since, then
    /// `body_from_camera`), while the VIO runs with status `ok`.
    fn vio_camera_pose(&self, header: &Header, log_time_ns: u64) -> Option<Envelope> {
        if *self.driver.status() != Status::Ok {
            return None;
        }
        let x = self.driver.vio()?.predict(header_stamp(header).as_secs_f64())?;
        let body =
            Isometry3::from_parts(Translation3::from(x.position), UnitQuaternion::from_rotation_matrix(&x.rotation));
        let c = body * self.body_from_camera;
        if !(c.translation.vector.iter().all(|v| v.is_finite()) && c.rotation.coords.iter().all(|v| v.is_finite())) {
            return None;
        }
        let msg = PoseStampedMsg {
            header: Header { frame_id: "odom".into(), ..header.clone() },
            position: v3(&c.translation.vector),
            orientation: quat(&c.rotation),
        };
        Some(Envelope::ros(CAMERA_POSE, log_time_ns, &msg))
    }

    fn on_rgbd_input(&mut self, input: &Envelope, out: &mut Vec<Envelope>) {
        match &*input.topic {
            t if t == topics::COLOR_INFO && self.cfg.mode == EstimatorMode::Vio => {
                if self.vio_ready {
                    return;
                }
                let made = wire::decode::<wire::CameraInfoMsg>(&input.data)
                    .map_err(|e| e.to_string())
                    .and_then(|i| {
                        PinholeCamera::from_ros(i.width, i.height, &i.k, &i.distortion_model, &i.d)
                            .map_err(|e| e.to_string())
                    })
                    .and_then(|cam| {
                        let dc = self.cfg.driver_config(DriverMode::Vio)?;
                        let cfg = VioConfig {
                            window: WindowConfig { relative_tolerance: 1e-9, ..dc.window },
                            body_from_camera: self.body_from_camera,
                            min_tracked: self.cfg.vio_min_tracked,
                            max_dead_reckoning_s: self.cfg.vio_max_dead_reckoning_s,
                            // Pixel sizes meant for 320 px, scaled below it (as `chiro demo` does).
                            front_end: FrontEndConfig {
                                grid_cell_px: self.cfg.vio_grid_cell_px,
                                min_corner_score: self.cfg.vio_min_corner_score,
                                ..FrontEndConfig::default()
                            }
                            .for_image_width(cam.width),
                            imu_start: self.cfg.vio_imu_start.then(ImuStartConfig::default),
                            ..VioConfig::default()
                        };
                        let vio = Vio::with_camera(cfg, cam)?;
                        Driver::with_vio(dc, vio)
                    });
                match made {
                    Ok(d) => {
                        self.driver = d;
                        self.vio_ready = true;
                    }
                    Err(e) => self.skip("camera", format!("camera_info: {e}")),
                }
            }
            t if t == topics::COLOR_INFO => {
                if self.rgbd.is_some() {
                    return;
                }
                let made = wire::decode::<wire::CameraInfoMsg>(&input.data)
                    .map_err(|e| e.to_string())
                    .and_then(|i| {
                        PinholeCamera::from_ros(i.width, i.height, &i.k, &i.distortion_model, &i.d)
                            .map_err(|e| e.to_string())
                    })
                    .and_then(|cam| {
                        let cfg = RgbdConfig {
                            window_keyframes: self.cfg.window_keyframes,
                            max_iterations: self.cfg.max_iterations,
                            use_window: self.cfg.rgbd_use_window,
                            ..RgbdConfig::default()
                        };
                        RgbdOdometry::new(cfg, cam).map_err(|e| e.to_string())
                    });
                match made {
                    Ok(o) => self.rgbd = Some(o),
                    Err(e) => self.skip("camera", format!("camera_info: {e}")),
                }
            }
            t if t == topics::COLOR => {
                self.images_seen += 1;
                if let Some(prev) = self.pending_color.replace(input.clone()) {
                    self.skip("depth", "a colour frame without a depth image of its stamp".into());
                    self.on_rgbd_frame(&prev, None, out);
                }
            }
            t if t == topics::DEPTH => {
                self.images_seen += 1;
                let Some(color) = self.pending_color.take() else {
                    self.skip("camera", "a depth image without a colour frame before it".into());
                    return;
                };
                let stamps = wire::decode::<wire::ImageMsg>(&color.data)
                    .and_then(|c| wire::decode::<wire::ImageMsg>(&input.data).map(|d| (c.header, d.header)));
                match stamps {
                    Ok((c, d))
                        if (header_stamp(&c).as_nanos() - header_stamp(&d).as_nanos()).abs()
                            <= self.sync_tolerance_ns =>
                    {
                        self.on_rgbd_frame(&color, Some(input), out)
                    }
                    Ok(_) => {
                        // Not this frame's depth: the colour frame goes without it.
                        self.skip("depth", "the depth image's stamp differs from the colour frame's".into());
                        self.on_rgbd_frame(&color, None, out);
                    }
                    Err(e) => {
                        self.skip("depth", format!("depth image: {e}"));
                        self.on_rgbd_frame(&color, None, out);
                    }
                }
            }
            _ => {}
        }
    }

    /// Runs the odometry on a colour frame (with its depth image).
    fn on_rgbd_frame(&mut self, color: &Envelope, depth: Option<&Envelope>, out: &mut Vec<Envelope>) {
        let log_time_ns = color.log_time_ns;
        let c = match wire::decode::<wire::ImageMsg>(&color.data) {
            Ok(c) => c,
            Err(e) => return self.skip("camera", format!("colour image: {e}")),
        };
        let header = c.header.clone();
        let view =
            match ImageView::<Rgb8>::from_ros(c.width, c.height, &c.encoding, c.is_bigendian != 0, c.step, c.data) {
                Ok(v) => v,
                Err(e) => {
                    self.skip("camera", format!("colour image at {} ns: {e}", log_time_ns));
                    return self.maybe_status(log_time_ns, &header, false, out);
                }
            };
        let d = depth.and_then(|d| wire::decode::<wire::ImageMsg>(&d.data).ok());
        let dview = match &d {
            Some(d) => match ImageView::<DepthMm>::from_ros(
                d.width,
                d.height,
                &d.encoding,
                d.is_bigendian != 0,
                d.step,
                d.data,
            ) {
                Ok(v) => Some(v),
                Err(e) => {
                    self.skip("depth", format!("depth image at {log_time_ns} ns: {e}"));
                    None
                }
            },
            None => None,
        };
        if self.cfg.mode == EstimatorMode::Vio {
            if !self.vio_ready {
                self.skip("camera", "a colour frame before the camera info".into());
                return self.maybe_status(log_time_ns, &header, false, out);
            }
            self.frame_header = Some(header.clone());
            let stamp = header_stamp(&header);
            let has_depth = dview.is_some();
            match self.driver.push_frame(stamp, &view, dview.map(DepthInput::Mm)) {
                Ok(Some(e)) => self.publish(e, log_time_ns, out),
                Ok(None) => self.maybe_status(log_time_ns, &header, false, out),
                Err(e) => {
                    self.skip("camera", e.to_string());
                    return self.maybe_status(log_time_ns, &header, false, out);
                }
            }
            if has_depth && let Some(e) = self.vio_camera_pose(&header, log_time_ns) {
                out.push(e);
            }
            return;
        }
        let Some(odo) = self.rgbd.as_mut() else {
            self.skip("camera", "a colour frame before the camera info".into());
            return self.maybe_status(log_time_ns, &header, false, out);
        };
        match odo.process(header_stamp(&header), &view, dview.map(DepthInput::Mm)) {
            Ok(e) => self.publish_rgbd(e, &header, log_time_ns, out),
            Err(e) => {
                self.skip("camera", e.to_string());
                self.maybe_status(log_time_ns, &header, false, out);
            }
        }
    }

    fn publish_rgbd(&mut self, e: RgbdEstimate, image: &Header, log_time_ns: u64, out: &mut Vec<Envelope>) {
        self.estimates += 1;
        self.rgbd_last_stamp = Some(e.stamp);
        if let Some(r) = &e.degraded {
            self.problem = Some(match self.problem.take() {
                Some(p) => format!("{r}; {p}"),
                None => r.clone(),
            });
        }
        self.rgbd_status = Some(None);
        let header = Header { frame_id: "world".into(), ..image.clone() };
        let t = &e.world_from_camera;
        let pose = PoseStampedMsg {
            header: header.clone(),
            position: v3(&t.translation.vector),
            orientation: quat(&t.rotation),
        };
        out.push(Envelope::ros(topics::POSE, log_time_ns, &pose));
        let tf = TransformStampedMsg {
            header: header.clone(),
            child_frame_id: "body".into(),
            translation: pose.position,
            rotation: pose.orientation,
        };
        out.push(Envelope::ros(topics::TF, log_time_ns, &TfMessage { transforms: vec![tf] }));
        out.push(Envelope::ros(CAMERA_POSE, log_time_ns, &pose));
        let st = self.current_status();
        let counters = self.rgbd.as_ref().map(|o| o.counters()).unwrap_or_default();
        let state = serde_json::json!({
            "stamp": stamp_json(&header),
            "frame_id": "world",
            "status": st.0,
            "reason": st.1,
            "position_m": [t.translation.x, t.translation.y, t.translation.z],
            "orientation_xyzw": [t.rotation.i, t.rotation.j, t.rotation.k, t.rotation.w],
            "keyframe": e.is_keyframe,
            "tracked_features": e.tracked,
            "rgbd": counters,
        });
        out.push(json_schema_envelope(STATE, "chiro.EstimatorState", STATE_SCHEMA, log_time_ns, &state));
        out.push(self.status_envelope(log_time_ns, &header, &st));
        self.last_status = Some(st);
    }
}

impl Stage for EstimatorStage {
    fn name(&self) -> &str {
        "estimator"
    }
    fn accepts(&self, topic: &str) -> bool {
        [
            topics::IMU,
            GNSS_RAW,
            topics::UBX,
            topics::RINEX_NAV,
            topics::COLOR,
            topics::COLOR_INFO,
            topics::DEPTH,
            TF_STATIC,
        ]
        .contains(&topic)
    }
    fn outputs(&self) -> &[&'static str] {
        &[CAMERA_POSE]
    }
    /// IMU, GNSS, navigation data and the static transforms are never dropped by the stage's
    /// queue in `fast` pacing (images are, oldest first): the window needs every IMU sample.
    fn lossless(&self, topic: &str) -> bool {
        [topics::IMU, GNSS_RAW, topics::UBX, topics::RINEX_NAV, TF_STATIC, topics::COLOR_INFO].contains(&topic)
    }
    fn failed(&self) -> u64 {
        self.skips.imu + self.skips.gnss + self.skips.nav + self.skips.camera + self.skips.depth_missing
    }
    fn start(&mut self) -> Result<(), String> {
        if self.store.klobuchar.is_none() {
            self.store.klobuchar = Some(models::FALLBACK_KLOBUCHAR);
        }
        Ok(())
    }
    fn process(&mut self, input: &Envelope, out: &mut Vec<Envelope>) -> Result<(), String> {
        self.last_log_time_ns = self.last_log_time_ns.max(input.log_time_ns);
        if self.cfg.mode == EstimatorMode::RgbdOdometry {
            self.on_rgbd_input(input, out);
            return Ok(());
        }
        if self.cfg.mode == EstimatorMode::Vio
            && [topics::COLOR, topics::COLOR_INFO, topics::DEPTH].contains(&&*input.topic)
        {
            self.on_rgbd_input(input, out);
            return Ok(());
        }
        match &*input.topic {
            t if t == topics::IMU => self.on_imu(input, out),
            GNSS_RAW => match wire::decode::<GnssEpochMsg>(&input.data) {
                Ok(m) => match observation_epoch(&m) {
                    Ok(e) => self.on_epoch(e, &m.header, input.log_time_ns, out),
                    Err(e) => {
                        self.skip("gnss", e);
                        self.maybe_status(input.log_time_ns, &m.header, false, out);
                    }
                },
                Err(e) => self.skip("gnss", e.to_string()),
            },
            t if t == topics::UBX => self.on_ubx(input, out),
            t if t == topics::RINEX_NAV => {
                let text = String::from_utf8_lossy(&input.data);
                match chiro_estimator::gnss::rinex::parse_navigation(&text, topics::RINEX_NAV) {
                    Ok(nav) => {
                        for e in nav.kepler {
                            self.store.insert(e);
                        }
                        if nav.klobuchar.is_some() {
                            self.store.klobuchar = nav.klobuchar;
                        }
                    }
                    Err(e) => self.skip("nav", e.to_string()),
                }
            }
            TF_STATIC => {
                // body → camera (the first transform whose child is a camera frame).
                let m = match wire::decode::<TfMessage>(&input.data) {
                    Ok(m) => m,
                    Err(e) => {
                        self.skip("camera", format!("{TF_STATIC}: {e}"));
                        return Ok(());
                    }
                };
                if let Some(t) = m.transforms.iter().find(|t| t.child_frame_id.contains("camera")) {
                    let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                        t.rotation.w,
                        t.rotation.x,
                        t.rotation.y,
                        t.rotation.z,
                    ));
                    let p = Vector3::new(t.translation.x, t.translation.y, t.translation.z);
                    if !(p.iter().all(|v| v.is_finite()) && q.coords.iter().all(|v| v.is_finite())) {
                        self.skip("camera", format!("{TF_STATIC}: non-finite body-to-camera transform"));
                    } else if self.vio_ready && Isometry3::from_parts(Translation3::from(p), q) != self.body_from_camera
                    {
                        // The VIO was built with the extrinsics known at the camera info.
                        self.skip(
                            "camera",
                            format!(
                                "{TF_STATIC} arrived after the camera info: the VIO keeps its body-to-camera transform"
                            ),
                        );
                    } else {
                        self.body_from_camera = Isometry3::from_parts(Translation3::from(p), q);
                    }
                }
            }
            t if t == topics::DEPTH => {
                // The visual front end's input (not used by the window yet); a camera pose at
                // the frame's stamp when a keyframe falls on it.
                self.images_seen += 1;
                if let Ok(m) = wire::decode::<wire::ImageMsg>(&input.data)
                    && let Some(e) = self.camera_pose(&m.header, input.log_time_ns)
                {
                    out.push(e);
                }
            }
            _ => self.images_seen += 1,
        }
        Ok(())
    }
    fn stop(&mut self, out: &mut Vec<Envelope>) -> Result<(), String> {
        if let Some(c) = self.pending_color.take() {
            self.skip("depth", "the last colour frame has no depth image".into());
            self.on_rgbd_frame(&c, None, out);
        }
        if self.cfg.mode == EstimatorMode::RgbdOdometry {
            let header = Header::new(self.rgbd_last_stamp.unwrap_or(Stamp::ZERO), "world");
            self.maybe_status(self.last_log_time_ns, &header, true, out);
            return Ok(());
        }
        let header = match (self.cfg.mode, &self.frame_header) {
            (EstimatorMode::Vio, Some(h)) => Header { frame_id: self.pose_frame().into(), ..h.clone() },
            _ => self
                .latest
                .as_ref()
                .map_or_else(|| Header::new(Stamp::ZERO, "world"), |e| gps_header(e.time_s, "world")),
        };
        self.maybe_status(self.last_log_time_ns, &header, true, out);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_defaults_validate_and_errors_name_the_field() {
        assert!(EstimatorStageConfig::default().validate().is_ok());
        assert!(EstimatorStageConfig { mode: EstimatorMode::RgbdOdometry, ..Default::default() }.validate().is_ok());
        EstimatorStageConfig { mode: EstimatorMode::Vio, ..Default::default() }.validate().unwrap();
        let e = EstimatorStageConfig { pseudorange_sigma_m: -1.0, ..Default::default() }.validate().unwrap_err();
        assert!(e.contains("estimator.pseudorange_sigma_m"), "{e}");
        let e = EstimatorStageConfig { vio_min_tracked: 0, ..Default::default() }.validate().unwrap_err();
        assert!(e.contains("estimator.vio_min_tracked"), "{e}");
        for bad in [0.0, -1.0, f64::NAN] {
            let e =
                EstimatorStageConfig { vio_max_dead_reckoning_s: bad, ..Default::default() }.validate().unwrap_err();
            assert!(e.contains("estimator.vio_max_dead_reckoning_s"), "{e}");
        }
        let e = EstimatorStageConfig { origin_llh: vec![1.0], ..Default::default() }.validate().unwrap_err();
        assert!(e.contains("estimator.origin_llh"), "{e}");
        assert!(EstimatorStageConfig { origin_llh: vec![35.0, 139.0, 40.0], ..Default::default() }.validate().is_ok());
    }

    #[test]
    fn a_malformed_tf_static_is_a_counted_camera_skip_naming_the_topic() {
        let mut stage = EstimatorStage::new(&EstimatorStageConfig::default()).unwrap();
        let input = Envelope {
            topic: TF_STATIC.into(),
            message_encoding: "cdr".into(),
            schema: None,
            log_time_ns: 1,
            data: vec![0xff_u8; 3].into(),
        };
        let mut out = Vec::new();
        stage.process(&input, &mut out).unwrap();
        assert_eq!(stage.skips().camera, 1);
        assert!(stage.problem.as_deref().is_some_and(|p| p.contains(TF_STATIC)), "{:?}", stage.problem);
        assert_eq!(stage.body_from_camera, Isometry3::identity());
    }

    #[test]
    fn gnss_epoch_messages_convert_and_bad_ones_are_refused() {
        let obs = wire::GnssObservationMsg {
            sat_id: "G05".into(),
            signal: "1C".into(),
            pseudorange_m: 2.1e7,
            carrier_phase_cycles: f64::NAN,
            doppler_hz: -100.0,
            cn0_dbhz: 45.0,
            lock_time_s: f64::NAN,
            pseudorange_std_m: f64::NAN,
        };
        let msg =
            GnssEpochMsg { gps_week: 1316, gps_tow_s: 100.0, observations: vec![obs.clone()], ..Default::default() };
        let e = observation_epoch(&msg).unwrap();
        assert_eq!(e.observations.len(), 1);
        assert_eq!(e.observations[0].signal, Signal::L1C);
        assert_eq!(e.observations[0].carrier_phase_cycles, None);
        let bad =
            GnssEpochMsg { observations: vec![wire::GnssObservationMsg { sat_id: "X".into(), ..obs }], ..msg.clone() };
        assert!(observation_epoch(&bad).is_err());
        assert!(observation_epoch(&GnssEpochMsg { gps_tow_s: f64::NAN, ..msg }).is_err());
    }
}
