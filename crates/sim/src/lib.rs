//! A simulated building and flight with full ground truth: procedural multi-story scenes,
//! smooth trajectories, and RGB / depth / labels / instances / IMU / raw GNSS rendered along
//! them, deterministic from a seed for any thread count.
//!
//! - [`scene`]: the procedural building (stories, rooms, corridor, stairs, walls with doors
//!   and windows, furniture, persons and a pet, an outdoor apron), its label map
//!   ([`scene::label_map`]), its scene description as JSON ([`SceneTruth`]) and its labelled
//!   surface mesh (PLY).
//! - [`trajectory`]: the flight, a cubic B-spline with bounded speed, acceleration and yaw
//!   rate and exact derivatives.
//! - [`render`]: ray casting with parry3d into RGB, depth (true and measured), labels and
//!   instance ids.
//! - [`imu`]: specific force and angular rate from the exact derivatives, with white noise
//!   and bias random walks.
//! - [`gnss`]: GPS L1 pseudorange, Doppler and C/N0 from real broadcast ephemerides, with
//!   clock, ionosphere, troposphere, multipath and blockage by the building.
//! - [`Simulation::samples`]: the log as a time-ordered stream of [`SimSample`]s. This crate
//!   does no log I/O: `chiro sim -o log.mcap` writes the stream through chiro-runtime's MCAP
//!   writer and ROS 2 wire types.
//!
//! ```
//! use chiro_sim::{Scenario, SimConfig, SimSample, Simulation};
//! let config = SimConfig {
//!     scenario: "outdoor-to-indoor".parse().unwrap(),
//!     duration_s: 0.5,
//!     width: 32,
//!     height: 24,
//!     ..SimConfig::default()
//! };
//! let sim = Simulation::new(config).unwrap();
//! let frames = sim.samples().filter(|s| matches!(s, SimSample::Camera(_))).count();
//! assert_eq!(frames, 6); // 10 Hz over 0.5 s, both ends included
//! assert_eq!(sim.scene().truth.stories.len(), 2);
//! assert!(sim.label_map().id_of("stairs").is_some());
//! ```
#![warn(missing_docs)]

pub mod gnss;
pub mod imu;
pub mod render;
pub mod scene;
pub mod texture;
pub mod trajectory;

use std::collections::VecDeque;
use std::path::PathBuf;
use std::str::FromStr;

pub use chiro_types::Stamp;
use chiro_types::geo::{EnuFrame, Geodetic};
use chiro_types::{GpsTime, ImuSample, LabelMap, PinholeCamera};
use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

pub use gnss::{GnssConfig, GnssEpoch, GnssSimulator, NavData, ObservationTruth};
pub use imu::{ImuBiases, ImuNoise, ImuSimulator};
pub use render::{CameraFrame, DepthNoise, Renderer};
pub use scene::{Class, Scene, SceneTruth, SurfaceMesh};
pub use trajectory::{BodyState, FlightLimits, Trajectory};

/// A named procedural world.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Scenario {
    /// Two stories of offices and meeting rooms off a corridor, joined by stairs; the flight
    /// starts in the ground-floor corridor, visits a room, climbs the stairs and visits two more.
    TwoStoryOffice,
    /// One story of rooms with furniture, a person and a pet; the flight visits the rooms.
    Apartment,
    /// A flight from the outdoor apron in through the main door, along the corridor, then up
    /// the stairs into rooms of the upper story.
    OutdoorToIndoor,
}

impl Scenario {
    /// Every scenario.
    pub const ALL: [Scenario; 3] = [Scenario::TwoStoryOffice, Scenario::Apartment, Scenario::OutdoorToIndoor];

    /// The name used on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Scenario::TwoStoryOffice => "two-story-office",
            Scenario::Apartment => "apartment",
            Scenario::OutdoorToIndoor => "outdoor-to-indoor",
        }
    }
}

/// Why a simulation request is unusable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimError {
    /// Unknown scenario name.
    #[error("unknown scenario `{0}` (known: two-story-office, apartment, outdoor-to-indoor)")]
    UnknownScenario(String),
    /// A parameter is out of range.
    #[error("sim: `{field}` = {value} is invalid: {why}")]
    Invalid {
        /// The field.
        field: &'static str,
        /// Its value.
        value: f64,
        /// The allowed range.
        why: &'static str,
    },
    /// The scene geometry could not be built into a ray-casting structure.
    #[error("sim: scene geometry: {0}")]
    Geometry(String),
    /// A RINEX navigation file is malformed.
    #[error("RINEX nav {input}, line {line}: field `{field}` is unusable: `{text}`")]
    Rinex {
        /// The input's name (a path).
        input: String,
        /// 1-based line number.
        line: usize,
        /// The field.
        field: &'static str,
        /// The offending text.
        text: String,
    },
}

impl FromStr for Scenario {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Scenario::ALL.into_iter().find(|x| x.name() == s).ok_or_else(|| SimError::UnknownScenario(s.to_owned()))
    }
}

/// What to simulate. Every field has a default (see [`SimConfig::default`]); units in names.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// The world (default `outdoor-to-indoor`).
    pub scenario: Scenario,
    /// Random seed: the same seed gives the same bytes (default 0).
    pub seed: u64,
    /// Flight duration, s (default 60).
    pub duration_s: f64,
    /// Camera width, px (default 320).
    pub width: u32,
    /// Camera height, px (default 240).
    pub height: u32,
    /// Camera horizontal field of view, degrees (default 90).
    pub hfov_deg: f64,
    /// Camera rate, Hz (default 10).
    pub camera_rate_hz: f64,
    /// IMU rate, Hz (default 200; 100–1000 accepted).
    pub imu_rate_hz: f64,
    /// Render camera frames (default true; off for IMU/GNSS-only logs).
    pub render_images: bool,
    /// No random errors anywhere: exact IMU without biases, depth without noise or random
    /// dropouts, RGB without noise, GNSS without noise or multipath (deterministic delays,
    /// clock and blockage stay). For self-consistency checks.
    pub noise_free: bool,
    /// Start of the flight, GPS week (default 1316: the embedded ephemerides).
    pub start_gps_week: u32,
    /// Start of the flight, GPS seconds of week (default 525 630: 30 s after their `toe`).
    pub start_gps_tow_s: f64,
    /// Geodetic anchor of the world ENU frame: latitude, deg (default: GEONET 0759).
    pub origin_lat_deg: f64,
    /// Longitude, deg.
    pub origin_lon_deg: f64,
    /// Ellipsoidal height, m.
    pub origin_height_m: f64,
    /// Flight limits.
    pub flight: FlightLimits,
    /// IMU noise.
    pub imu: ImuNoise,
    /// Depth and RGB noise.
    pub depth: DepthNoise,
    /// GNSS model.
    pub gnss: GnssConfig,
}

impl Default for SimConfig {
    fn default() -> Self {
        let station = Vector3::from(gnss::STATION_0759_ECEF);
        let origin = Geodetic::from_ecef(&station).unwrap_or(Geodetic::from_deg(35.7, 139.5, 50.0));
        SimConfig {
            scenario: Scenario::OutdoorToIndoor,
            seed: 0,
            duration_s: 60.0,
            width: 320,
            height: 240,
            hfov_deg: 90.0,
            camera_rate_hz: 10.0,
            imu_rate_hz: 200.0,
            render_images: true,
            noise_free: false,
            start_gps_week: gnss::BUILTIN_NAV_TIME.week,
            start_gps_tow_s: gnss::BUILTIN_NAV_TIME.tow_s + 30.0,
            origin_lat_deg: origin.lat_deg(),
            origin_lon_deg: origin.lon_deg(),
            origin_height_m: origin.height_m,
            flight: FlightLimits::default(),
            imu: ImuNoise::default(),
            depth: DepthNoise::default(),
            gnss: GnssConfig::default(),
        }
    }
}

impl SimConfig {
    /// Positive range checks (so NaN fails).
    pub fn validate(&self) -> Result<(), SimError> {
        let checks: [(&'static str, f64, bool, &'static str); 9] = [
            ("duration_s", self.duration_s, self.duration_s > 0.0 && self.duration_s <= 3600.0, "in (0, 3600]"),
            ("width", f64::from(self.width), (16..=4096).contains(&self.width), "16..=4096 px"),
            ("height", f64::from(self.height), (16..=4096).contains(&self.height), "16..=4096 px"),
            ("hfov_deg", self.hfov_deg, self.hfov_deg >= 20.0 && self.hfov_deg <= 150.0, "in [20, 150]"),
            (
                "camera_rate_hz",
                self.camera_rate_hz,
                self.camera_rate_hz > 0.0 && self.camera_rate_hz <= 120.0,
                "in (0, 120]",
            ),
            (
                "imu_rate_hz",
                self.imu_rate_hz,
                self.imu_rate_hz >= 100.0 && self.imu_rate_hz <= 1000.0,
                "in [100, 1000]",
            ),
            (
                "start_gps_tow_s",
                self.start_gps_tow_s,
                (0.0..604_800.0).contains(&self.start_gps_tow_s),
                "in [0, 604800)",
            ),
            ("origin_lat_deg", self.origin_lat_deg, (-89.0..=89.0).contains(&self.origin_lat_deg), "in [-89, 89]"),
            ("origin_lon_deg", self.origin_lon_deg, (-180.0..=180.0).contains(&self.origin_lon_deg), "in [-180, 180]"),
        ];
        for (field, value, ok, why) in checks {
            if !ok {
                return Err(SimError::Invalid { field, value, why });
            }
        }
        if !(self.origin_height_m > -500.0 && self.origin_height_m < 9000.0) {
            return Err(SimError::Invalid {
                field: "origin_height_m",
                value: self.origin_height_m,
                why: "in (-500, 9000)",
            });
        }
        self.flight.validate()?;
        self.imu.validate()?;
        self.depth.validate()?;
        self.gnss.validate()
    }

    /// The configuration as pretty JSON (reads back with serde; the log's record of what made it).
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// Parses a `WxH` resolution such as `320x240`.
    pub fn parse_resolution(s: &str) -> Option<(u32, u32)> {
        let (w, h) = s.split_once(['x', 'X'])?;
        Some((w.trim().parse().ok()?, h.trim().parse().ok()?))
    }
}

/// The true state at an IMU tick.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TruthState {
    /// Time.
    pub stamp: Stamp,
    /// Body (IMU) state: pose, velocity, acceleration, angular rate.
    pub body: BodyState,
    /// IMU biases in the IMU sample of the same stamp.
    pub imu_biases: ImuBiases,
}

impl TruthState {
    /// The header of [`TruthState::csv_row`]: time (ns, UTC), position (m), `world_from_body`
    /// quaternion, velocity (m/s), acceleration (m/s²), body rate (rad/s), gyro bias (rad/s),
    /// accelerometer bias (m/s²).
    pub const CSV_HEADER: &'static str =
        "stamp_ns,px,py,pz,qx,qy,qz,qw,vx,vy,vz,ax,ay,az,wx,wy,wz,bgx,bgy,bgz,bax,bay,baz";

    /// One CSV row (shortest round-trip decimal for every number).
    pub fn csv_row(&self) -> String {
        let b = &self.body;
        let q = b.world_from_body.quaternion();
        let values = [
            b.position.x,
            b.position.y,
            b.position.z,
            q.i,
            q.j,
            q.k,
            q.w,
            b.velocity.x,
            b.velocity.y,
            b.velocity.z,
            b.acceleration.x,
            b.acceleration.y,
            b.acceleration.z,
            b.angular_velocity_body.x,
            b.angular_velocity_body.y,
            b.angular_velocity_body.z,
            self.imu_biases.gyro.x,
            self.imu_biases.gyro.y,
            self.imu_biases.gyro.z,
            self.imu_biases.accel.x,
            self.imu_biases.accel.y,
            self.imu_biases.accel.z,
        ];
        let mut row = self.stamp.as_nanos().to_string();
        for v in values {
            row.push(',');
            row.push_str(&v.to_string());
        }
        row
    }
}

/// The header of [`imu_csv_row`]: time (ns, UTC), gyro (rad/s), specific force (m/s²).
pub const IMU_CSV_HEADER: &str = "stamp_ns,gx,gy,gz,ax,ay,az";

/// One IMU sample as a CSV row.
pub fn imu_csv_row(s: &ImuSample) -> String {
    let (g, a) = (s.gyro.0, s.accel.0);
    format!("{},{},{},{},{},{},{}", s.stamp.as_nanos(), g.x, g.y, g.z, a.x, a.y, a.z)
}

impl GnssEpoch {
    /// The epoch (observations and truth) as one line of JSON.
    pub fn to_json_line(&self) -> String {
        serde_json::to_string(self).unwrap_or_default()
    }
}

/// One item of the simulated log, in time order.
#[derive(Debug, Clone, PartialEq)]
pub enum SimSample {
    /// Ground truth at an IMU tick (emitted just before the IMU sample of that tick).
    Truth(TruthState),
    /// An IMU sample (body frame = IMU frame).
    Imu(ImuSample),
    /// A raw GNSS epoch with its truth.
    Gnss(Box<GnssEpoch>),
    /// RGB, depth, labels and instances of one camera frame with its true pose.
    Camera(Box<CameraFrame>),
}

impl SimSample {
    /// The sample's time.
    pub fn stamp(&self) -> Stamp {
        match self {
            SimSample::Truth(t) => t.stamp,
            SimSample::Imu(i) => i.stamp,
            SimSample::Gnss(g) => g.stamp,
            SimSample::Camera(c) => c.stamp,
        }
    }

    /// A canonical byte encoding (JSON for the small samples, raw little-endian planes for
    /// frames): equal bytes ⇔ equal samples, NaN included. Used by the determinism checks.
    pub fn canonical_bytes(&self) -> Vec<u8> {
        match self {
            SimSample::Truth(t) => serde_json::to_vec(t).unwrap_or_default(),
            SimSample::Imu(i) => serde_json::to_vec(i).unwrap_or_default(),
            SimSample::Gnss(g) => serde_json::to_vec(g).unwrap_or_default(),
            SimSample::Camera(c) => {
                let mut out = Vec::with_capacity(c.rgb.len() * 4);
                out.extend_from_slice(&c.stamp.as_nanos().to_le_bytes());
                for v in c.world_from_camera.to_homogeneous().iter() {
                    out.extend_from_slice(&v.to_le_bytes());
                }
                out.extend_from_slice(&c.rgb);
                out.extend(c.depth_mm.iter().flat_map(|d| d.to_le_bytes()));
                out.extend(c.depth_true_m.iter().flat_map(|d| d.to_bits().to_le_bytes()));
                out.extend_from_slice(&c.labels);
                out.extend(c.instances.iter().flat_map(|d| d.to_le_bytes()));
                out
            }
        }
    }
}

/// `body_from_camera`: the camera looks along the body's x axis (optical z = body x, optical
/// x = −body y, optical y = −body z), 10 cm ahead of and 5 cm above the IMU.
pub fn body_from_camera() -> Isometry3<f64> {
    let r = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
    Isometry3::from_parts(Translation3::new(0.1, 0.0, 0.05), UnitQuaternion::from_matrix(&r))
}

/// A configured simulation: the world, the flight, the sensors. [`Simulation::samples`]
/// streams the log; everything else is its ground truth.
#[derive(Debug)]
pub struct Simulation {
    config: SimConfig,
    scene: Scene,
    renderer: Renderer,
    trajectory: Trajectory,
    camera: PinholeCamera,
    enu: EnuFrame,
    nav: NavData,
    start_gps: GpsTime,
}

fn count(duration_s: f64, rate_hz: f64) -> u64 {
    (duration_s * rate_hz + 1e-9).floor() as u64 + 1
}

fn tick_ns(k: u64, rate_hz: f64) -> i64 {
    (k as f64 * 1e9 / rate_hz).round() as i64
}

impl Simulation {
    /// Builds the world and the flight, with the embedded GPS ephemerides.
    pub fn new(config: SimConfig) -> Result<Simulation, SimError> {
        let nav = gnss::builtin_nav()?;
        Simulation::with_nav(config, nav)
    }

    /// As [`Simulation::new`] with other navigation data (e.g. a RINEX file read by the caller
    /// and parsed with [`gnss::parse_rinex2_gps_nav`]).
    pub fn with_nav(config: SimConfig, nav: NavData) -> Result<Simulation, SimError> {
        config.validate()?;
        let origin = Geodetic::from_deg(config.origin_lat_deg, config.origin_lon_deg, config.origin_height_m);
        let scene = Scene::generate(
            config.scenario,
            config.seed,
            [config.origin_lat_deg, config.origin_lon_deg, config.origin_height_m],
        );
        let renderer = Renderer::new(&scene)?;
        let trajectory = Trajectory::from_plan(&scene.flight_plan, &config.flight, config.duration_s)?;
        let fx = f64::from(config.width) / 2.0 / (config.hfov_deg.to_radians() / 2.0).tan();
        let camera = PinholeCamera::new(
            config.width,
            config.height,
            fx,
            fx,
            (f64::from(config.width) - 1.0) / 2.0,
            (f64::from(config.height) - 1.0) / 2.0,
        )
        .map_err(|e| SimError::Geometry(e.to_string()))?;
        let start_gps = GpsTime { week: config.start_gps_week, tow_s: config.start_gps_tow_s };
        Ok(Simulation { config, scene, renderer, trajectory, camera, enu: EnuFrame::new(origin), nav, start_gps })
    }

    /// The configuration.
    pub fn config(&self) -> &SimConfig {
        &self.config
    }
    /// The world.
    pub fn scene(&self) -> &Scene {
        &self.scene
    }
    /// The ray caster.
    pub fn renderer(&self) -> &Renderer {
        &self.renderer
    }
    /// The flight.
    pub fn trajectory(&self) -> &Trajectory {
        &self.trajectory
    }
    /// The camera intrinsics (ideal pinhole).
    pub fn camera(&self) -> &PinholeCamera {
        &self.camera
    }
    /// The world frame.
    pub fn enu(&self) -> &EnuFrame {
        &self.enu
    }
    /// The simulator's label map.
    pub fn label_map(&self) -> LabelMap {
        scene::label_map()
    }
    /// UTC stamp of the start of the flight.
    pub fn start_stamp(&self) -> Stamp {
        self.start_gps.to_stamp()
    }
    /// Numbers of IMU samples, camera frames and GNSS epochs the log holds.
    pub fn counts(&self) -> (u64, u64, u64) {
        let d = self.config.duration_s;
        let frames = if self.config.render_images { count(d, self.config.camera_rate_hz) } else { 0 };
        (count(d, self.config.imu_rate_hz), frames, count(d, self.config.gnss.rate_hz))
    }
    /// True `world_from_camera` at flight time `t_s`.
    pub fn world_from_camera(&self, t_s: f64) -> Isometry3<f64> {
        let s = self.trajectory.state(t_s);
        Isometry3::from_parts(Translation3::from(s.position), s.world_from_body) * body_from_camera()
    }

    /// Renders camera frame `index` (at `index / camera_rate_hz` seconds).
    pub fn render_frame(&self, index: u64) -> CameraFrame {
        let ns = tick_ns(index, self.config.camera_rate_hz);
        let t_s = ns as f64 * 1e-9;
        let stamp = Stamp::from_nanos(self.start_stamp().as_nanos() + ns);
        self.renderer.render(
            &self.camera,
            &self.world_from_camera(t_s),
            t_s,
            stamp,
            index,
            &self.config.depth,
            self.config.noise_free,
            self.config.seed,
        )
    }

    /// The log, in time order: per IMU tick a [`SimSample::Truth`] then a [`SimSample::Imu`];
    /// GNSS epochs and camera frames at their rates (ties: IMU, GNSS, camera). Frames are
    /// rendered when the iterator reaches them.
    pub fn samples(&self) -> Samples<'_> {
        let c = &self.config;
        Samples {
            sim: self,
            imu: ImuSimulator::new(c.imu, c.imu_rate_hz, c.noise_free, c.seed),
            gnss: GnssSimulator::new(c.gnss, self.nav.clone(), self.enu, c.noise_free, c.seed),
            next: [0, 0, 0],
            counts: self.counts(),
            pending: VecDeque::new(),
        }
    }
}

/// The iterator of [`Simulation::samples`].
#[derive(Debug)]
pub struct Samples<'a> {
    sim: &'a Simulation,
    imu: ImuSimulator,
    gnss: GnssSimulator,
    next: [u64; 3],
    counts: (u64, u64, u64),
    pending: VecDeque<SimSample>,
}

impl Iterator for Samples<'_> {
    type Item = SimSample;

    fn next(&mut self) -> Option<SimSample> {
        if let Some(s) = self.pending.pop_front() {
            return Some(s);
        }
        let c = &self.sim.config;
        let limits = [self.counts.0, self.counts.2, self.counts.1];
        let rates = [c.imu_rate_hz, c.gnss.rate_hz, c.camera_rate_hz];
        let mut best: Option<(i64, usize)> = None;
        for kind in 0..3 {
            if self.next[kind] < limits[kind] {
                let ns = tick_ns(self.next[kind], rates[kind]);
                if best.is_none_or(|(b, _)| ns < b) {
                    best = Some((ns, kind));
                }
            }
        }
        let (ns, kind) = best?;
        let k = self.next[kind];
        self.next[kind] += 1;
        let t_s = ns as f64 * 1e-9;
        let stamp = Stamp::from_nanos(self.sim.start_stamp().as_nanos() + ns);
        match kind {
            0 => {
                let body = self.sim.trajectory.state(t_s);
                let (imu, biases) = self.imu.sample(stamp, &body);
                self.pending.push_back(SimSample::Imu(imu));
                Some(SimSample::Truth(TruthState { stamp, body, imu_biases: biases }))
            }
            1 => {
                let body = self.sim.trajectory.state(t_s);
                let gps = GpsTime { week: self.sim.start_gps.week, tow_s: self.sim.start_gps.tow_s + t_s };
                let gps = GpsTime::from_secs_since_epoch(gps.secs_since_epoch()).unwrap_or(gps);
                let epoch = self.gnss.epoch(t_s, gps, &body.position, &body.velocity, &self.sim.renderer);
                Some(SimSample::Gnss(Box::new(epoch)))
            }
            _ => Some(SimSample::Camera(Box::new(self.sim.render_frame(k)))),
        }
    }
}

/// The shared data folder for tests: `CHIRO_DATA_DIR`, else `<repo>/../shared/data`.
pub fn data_dir() -> Option<PathBuf> {
    if let Some(d) = std::env::var_os("CHIRO_DATA_DIR") {
        return Some(PathBuf::from(d)).filter(|p| p.is_dir());
    }
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data");
    p.is_dir().then_some(p)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scenarios_and_validation() {
        for s in Scenario::ALL {
            assert_eq!(s.name().parse::<Scenario>().unwrap(), s);
        }
        assert!(matches!("castle".parse::<Scenario>(), Err(SimError::UnknownScenario(_))));
        assert!(SimConfig::default().validate().is_ok());
        let bad = SimConfig { duration_s: f64::NAN, ..SimConfig::default() };
        assert!(matches!(bad.validate(), Err(SimError::Invalid { field: "duration_s", .. })));
        assert!(SimConfig { imu_rate_hz: 50.0, ..SimConfig::default() }.validate().is_err());
        assert_eq!(SimConfig::parse_resolution("640x480"), Some((640, 480)));
        assert_eq!(SimConfig::parse_resolution("640*480"), None);
        let text = serde_json::to_string(&SimConfig::default()).unwrap();
        assert_eq!(serde_json::from_str::<SimConfig>(&SimConfig::default().to_json()).unwrap(), SimConfig::default());
        let back: SimConfig = serde_json::from_str(&text).unwrap();
        assert_eq!(back, SimConfig::default());
        assert!(serde_json::from_str::<SimConfig>(r#"{"sede": 3}"#).is_err());
        let c: SimConfig = serde_json::from_str(r#"{"scenario": "apartment"}"#).unwrap();
        assert_eq!(c.scenario, Scenario::Apartment);
    }

    fn small(seed: u64) -> SimConfig {
        SimConfig { seed, duration_s: 1.0, width: 40, height: 30, camera_rate_hz: 5.0, ..SimConfig::default() }
    }

    fn digest(sim: &Simulation) -> (Vec<u8>, [usize; 4]) {
        use std::hash::{Hash, Hasher};
        let mut h = std::collections::hash_map::DefaultHasher::new();
        let mut n = [0usize; 4];
        let mut last = Stamp::from_nanos(i64::MIN);
        for s in sim.samples() {
            assert!(s.stamp() >= last, "samples out of order");
            last = s.stamp();
            n[match s {
                SimSample::Truth(_) => 0,
                SimSample::Imu(_) => 1,
                SimSample::Gnss(_) => 2,
                SimSample::Camera(_) => 3,
            }] += 1;
            s.canonical_bytes().hash(&mut h);
        }
        (h.finish().to_le_bytes().to_vec(), n)
    }

    #[test]
    fn same_seed_same_bytes_for_any_thread_count() {
        let sim = Simulation::new(small(11)).unwrap();
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(|| digest(&sim));
        let three = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap()
            .install(|| digest(&Simulation::new(small(11)).unwrap()));
        assert_eq!(one, three);
        assert_eq!(one.1, [201, 201, 2, 6]);
        let other = digest(&Simulation::new(small(12)).unwrap());
        assert_ne!(one.0, other.0);
    }

    #[test]
    fn outdoor_to_indoor_goes_from_full_sky_to_blocked() {
        let config = SimConfig { duration_s: 60.0, render_images: false, noise_free: true, ..SimConfig::default() };
        let sim = Simulation::new(config).unwrap();
        let mut tracked = Vec::new();
        let mut inside = Vec::new();
        for s in sim.samples() {
            if let SimSample::Gnss(g) = s {
                let t = (g.stamp.as_nanos() - sim.start_stamp().as_nanos()) as f64 * 1e-9;
                let p = sim.trajectory().state(t).position;
                tracked.push(g.truth.len());
                inside.push(sim.scene().is_inside(&p));
            }
        }
        assert_eq!(tracked.len(), 61);
        assert!(!inside[0] && inside.iter().any(|x| *x), "the flight must go indoors");
        // Full sky at the start on the apron (the building shades part of the sky near the door).
        assert!(tracked[0] >= 6, "outdoors {tracked:?}");
        let in_min = tracked.iter().zip(&inside).filter(|(_, i)| **i).map(|(t, _)| *t).min().unwrap();
        eprintln!("tracked per epoch: {tracked:?}");
        assert!(in_min <= 3, "deep indoors {in_min}");
    }
}
