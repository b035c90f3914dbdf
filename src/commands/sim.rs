//! `chiro sim`: a procedural building and flight into sensor data with full ground truth.
//!
//! The simulator (chiro-sim) streams the log as `SimSample`s; this command writes them into an
//! MCAP log (`-o`, through chiro-runtime's writer and ROS 2 CDR wire types) and/or a training
//! export folder (`--images`), in one pass. Both are byte-identical for the same arguments, for
//! any `RAYON_NUM_THREADS`.

use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use chiro_hsg::{Aabb, Attributes, Common, EdgeKind, LayerId, NodeId, RoomKind, SceneGraph, Track};
use chiro_runtime::import::topics;
use chiro_runtime::log::LogWriter;
use chiro_runtime::wire::{
    self, CameraInfoMsg, GnssEpochMsg, GnssObservationMsg, GnssSatelliteTruthMsg, Header, ImageMsg, ImuMsg,
    NavSatFixMsg, PoseStampedMsg, Quaternion, SimGnssTruthMsg, SimStateMsg, StringMsg, TfMessage, TransformStampedMsg,
};
use chiro_sim::scene::{ElementTruth, Scene};
use chiro_sim::{CameraFrame, GnssEpoch, SimConfig, SimSample, Simulation, TruthState, gnss, imu_csv_row};
use chiro_types::geo::Geodetic;
use chiro_types::{ImuSample, Stamp};
use clap::Args;
use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};

/// Topics of a simulated log beyond the importers' (`chiro_runtime::import::topics`: color,
/// camera info, depth, IMU and the ground-truth camera pose, which `chiro run` consumes).
pub mod sim_topics {
    /// `sensor_msgs/Image` mono8: class label per pixel (ids of the `/sim/label_map`).
    pub const LABELS: &str = "/camera/labels/image_raw";
    /// `sensor_msgs/Image` mono16: instance id per pixel (0 = sky).
    pub const INSTANCES: &str = "/camera/instances/image_raw";
    /// `chiro_msgs/GnssEpoch`: raw GPS L1 pseudorange, Doppler, C/N0 per receiver epoch.
    pub const GNSS_RAW: &str = "/gnss/raw";
    /// `chiro_msgs/SimState`: true body pose, velocity, acceleration, rate and IMU biases per IMU tick.
    pub const TRUTH_STATE: &str = "/sim/truth/state";
    /// `chiro_msgs/SimGnssTruth`: true antenna position, receiver clock and per-satellite terms.
    pub const TRUTH_GNSS: &str = "/sim/truth/gnss";
    /// `sensor_msgs/NavSatFix`: the true antenna position as latitude, longitude, height.
    pub const TRUTH_FIX: &str = "/sim/truth/fix";
    /// `tf2_msgs/TFMessage`, once at the start: `body → camera`.
    pub const TF_STATIC: &str = "/tf_static";
    /// `std_msgs/String`, once at the start: the building's scene graph in chiro HSG JSON.
    pub const SCENE_GRAPH: &str = "/sim/scene_graph";
    /// `std_msgs/String`, once at the start: the label map JSON.
    pub const LABEL_MAP: &str = "/sim/label_map";
}

#[derive(Debug, Args)]
#[command(after_help = "\
MCAP topics (-o): /camera/color/image_raw (rgb8), /camera/color/camera_info, /camera/depth/image_raw \
(16UC1 mm, noisy, 0 = invalid), /camera/labels/image_raw (mono8), /camera/instances/image_raw (mono16), \
/ground_truth/pose (world_from_camera at each frame: for scoring; `chiro run` maps at the estimator's poses unless a config names it), /imu, /gnss/raw \
(chiro_msgs/GnssEpoch), /sim/truth/state (chiro_msgs/SimState: pose, velocity, IMU biases), /sim/truth/gnss \
(chiro_msgs/SimGnssTruth: receiver clock bias and drift, per-satellite geometry and errors), /sim/truth/fix, \
/tf_static, /sim/scene_graph and /sim/label_map (std_msgs/String, once), /gnss/rinex/nav (the broadcast \
ephemerides as RINEX 2 navigation text, once). Attachments: scene_hsg.json, \
scene.json, label_map.json, camera.json, sim_config.json, mesh.ply.")]
pub struct SimArgs {
    /// Scenario: two-story-office, apartment, outdoor-to-indoor.
    #[arg(long, default_value = "outdoor-to-indoor")]
    pub scenario: String,
    /// Random seed; the same seed gives the same bytes.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Flight duration in seconds.
    #[arg(long, default_value_t = 60.0)]
    pub duration: f64,
    /// Camera resolution, WxH.
    #[arg(long, default_value = "320x240")]
    pub resolution: String,
    /// Output MCAP log (ROS 2 CDR, zstd chunks): sensors, ground truth, scene graph and mesh.
    #[arg(short, long)]
    pub output: Option<PathBuf>,
    /// Write the training export here: rgb/, labels/, depth/, instances/ PNGs per frame plus
    /// imu.csv, truth.csv, gnss.jsonl, camera_poses.tum, scene.json (simulator schema), scene_hsg.json
    /// (chiro's scene-graph JSON), label_map.json, camera.json, mesh.ply.
    #[arg(long)]
    pub images: Option<PathBuf>,
    /// No random errors (exact IMU, noise-free depth, RGB and GNSS) for consistency checks.
    #[arg(long)]
    pub noise_free: bool,
    /// GPS broadcast ephemerides from this RINEX 2 navigation file instead of the embedded
    /// ones (set the start time to match with the config defaults' GPS week and second).
    #[arg(long)]
    pub nav: Option<PathBuf>,
}

fn create(path: &Path) -> anyhow::Result<BufWriter<File>> {
    Ok(BufWriter::new(File::create(path).with_context(|| format!("cannot create {}", path.display()))?))
}

fn aabb(min: [f64; 3], max: [f64; 3]) -> Aabb {
    Aabb::from_corners(min.into(), max.into())
}

fn touches(a: &Aabb, b: &Aabb, margin_xy: f64, margin_z: f64) -> bool {
    let m = [margin_xy, margin_xy, margin_z];
    (0..3).all(|i| a.min[i] <= b.max[i] + m[i] && b.min[i] <= a.max[i] + m[i])
}

/// Rate of the persons' and the pet's tracks in the scene graph, Hz. They walk straight
/// segments at constant speed, so linear interpolation between samples is exact except at the
/// corners of their paths (at 1.2 m/s, at most 6 cm off there).
const TRACK_RATE_HZ: f64 = 10.0;

/// Offsets of `t_s` from the flight start, ns, for samples at `rate_hz` over `[0, duration_s]`.
fn ticks_ns(duration_s: f64, rate_hz: f64) -> impl Iterator<Item = (f64, i64)> {
    let n = (duration_s * rate_hz + 1e-9).floor() as u64;
    (0..=n).map(move |k| {
        let ns = (k as f64 * 1e9 / rate_hz).round() as i64;
        (ns as f64 * 1e-9, ns)
    })
}

/// The simulator's ground-truth scene as chiro's hierarchical scene graph: building →
/// stories → rooms (corridors and stairwells by kind) → constructions (parents: the rooms they
/// bound) → entities (parent: their room); doors give `connected` edges between rooms. Persons
/// and the pet are time-varying entities with their tracks over the flight (`start` to
/// `start + duration_s`), seen over the whole flight, parented to the room they walk in.
fn scene_graph(scene: &Scene, start: Stamp, duration_s: f64) -> anyhow::Result<SceneGraph> {
    let truth = &scene.truth;
    let mut g = SceneGraph::new();
    let fp = aabb(
        [truth.footprint_min[0], truth.footprint_min[1], 0.0],
        [truth.footprint_max[0], truth.footprint_max[1], truth.story_height_m * truth.stories.len() as f64],
    );
    let building =
        g.add_vertex(LayerId::BUILDING, Attributes::building(Common::at(fp.center()).named("building").with_bbox(fp)))?;
    let mut stories = Vec::new();
    for s in &truth.stories {
        let c = Common::at([fp.center().x, fp.center().y, s.floor_z_m].into()).named(format!("story {}", s.index));
        let id = g.add_vertex(LayerId::STORIES, Attributes::story(c, s.floor_z_m, s.ceiling_z_m))?;
        g.add_parent(building, id, Stamp::ZERO)?;
        stories.push(id);
    }
    let mut rooms: Vec<(u32, u32, NodeId, Aabb)> = Vec::new();
    for r in &truth.rooms {
        let b = aabb(r.min, r.max);
        let kind = match r.kind.as_str() {
            "corridor" => RoomKind::Corridor,
            "stairwell" => RoomKind::Stairs,
            _ => RoomKind::Room,
        };
        let mut c = Common::at(b.center()).named(r.name.clone()).with_bbox(b);
        c.class = r.kind.clone();
        let id = g.add_vertex(LayerId::ROOMS, Attributes::room(c, kind))?;
        if let Some(&story) = stories.get(r.story as usize) {
            g.add_parent(story, id, Stamp::ZERO)?;
        }
        rooms.push((r.id, r.story, id, b));
    }
    let room_node = |id: u32| rooms.iter().find(|r| r.0 == id).map(|r| r.2);
    for r in &truth.rooms {
        for &other in r.adjacent.iter().filter(|&&o| o > r.id) {
            if let (Some(a), Some(b)) = (room_node(r.id), room_node(other)) {
                g.add_relation(a, b, EdgeKind::Connected, None, Stamp::ZERO)?;
            }
        }
    }
    let common_of = |e: &ElementTruth| {
        let b = aabb(e.min, e.max);
        let mut c =
            Common::at(b.center()).named(format!("{} {}", e.class.name(), e.instance)).with_role(e.role).with_bbox(b);
        c.class = e.class.name().to_owned();
        c.extra.insert("instance".to_owned(), e.instance.into());
        c
    };
    for e in &truth.constructions {
        let c = common_of(e);
        let b = c.bbox.unwrap_or(fp);
        let id = g.add_vertex(LayerId::CONSTRUCTIONS, Attributes::construction(c))?;
        // A construction bounds the rooms it touches (a slab half: the story it faces; a wall:
        // the rooms on both sides; the stairs: the halls of both stories).
        for (_, _, node, rb) in &rooms {
            if touches(&b, rb, 0.2, 0.05) {
                g.add_parent(*node, id, Stamp::ZERO)?;
            }
        }
    }
    for e in truth.entities.iter().filter(|e| e.room.is_some()) {
        let id = g.add_vertex(LayerId::ENTITIES, Attributes::entity(common_of(e)))?;
        if let Some(room) = e.room.and_then(room_node) {
            g.add_parent(room, id, Stamp::ZERO)?;
        }
    }
    let end = Stamp::from_nanos(start.as_nanos() + (duration_s * 1e9).round() as i64);
    for a in &truth.agents {
        let Some(agent) = scene.agents.iter().find(|x| x.instance == a.instance) else {
            bail!("agent {} of the scene truth has no geometry", a.instance);
        };
        // Tracked point: the middle of the body (what a map sees), above the feet.
        let half_height_m = agent.parts.iter().map(|(_, max)| max.z).fold(0.0, f64::max) / 2.0;
        let center = |t_s: f64| Point3::from(agent.pose_at(t_s).0 + Vector3::new(0.0, 0.0, half_height_m));
        let mut track = Track::new();
        for (t_s, ns) in ticks_ns(duration_s, TRACK_RATE_HZ) {
            track.push(Stamp::from_nanos(start.as_nanos() + ns), center(t_s))?;
        }
        let mut c = Common::at(center(0.0))
            .named(format!("{} {}", a.class.name(), a.instance))
            .with_role(a.role)
            .seen(start, end);
        c.class = a.class.name().to_owned();
        c.extra.insert("instance".to_owned(), a.instance.into());
        c.extra.insert("speed_mps".to_owned(), a.speed_mps.into());
        let id = g.add_vertex(LayerId::ENTITIES, Attributes::Entity { common: c, track: Some(track) })?;
        if let Some(room) = a.room.and_then(room_node) {
            g.add_parent(room, id, Stamp::ZERO)?;
        }
    }
    Ok(g)
}

/// The ground-truth documents both exports carry.
pub(crate) struct Documents {
    label_map_json: String,
    scene_json: String,
    scene_hsg_json: String,
    camera_json: String,
    config_json: String,
    mesh_ply: Vec<u8>,
}

impl Documents {
    pub(crate) fn new(sim: &Simulation) -> anyhow::Result<Documents> {
        let graph = scene_graph(sim.scene(), sim.start_stamp(), sim.config().duration_s)
            .context("scene graph of the simulated building")?;
        let cam = sim.camera();
        let body_from_camera = chiro_sim::body_from_camera().to_homogeneous();
        let camera_json = format!(
            "{{\n  \"width\": {},\n  \"height\": {},\n  \"fx\": {},\n  \"fy\": {},\n  \"cx\": {},\n  \"cy\": {},\n  \"body_from_camera_row_major\": {:?}\n}}\n",
            cam.width,
            cam.height,
            cam.fx,
            cam.fy,
            cam.cx,
            cam.cy,
            body_from_camera.transpose().as_slice()
        );
        let mut mesh_ply = Vec::new();
        sim.scene().mesh().write_ply(&mut mesh_ply).context("labelled mesh as PLY")?;
        Ok(Documents {
            label_map_json: sim.label_map().to_json_string(),
            scene_json: sim.scene().to_json(),
            scene_hsg_json: chiro_hsg::io::chiro::to_string(&graph),
            camera_json,
            config_json: sim.config().to_json(),
            mesh_ply,
        })
    }

    /// (file name, media type, bytes).
    fn files(&self) -> [(&'static str, &'static str, &[u8]); 6] {
        [
            ("scene_hsg.json", "application/json", self.scene_hsg_json.as_bytes()),
            ("scene.json", "application/json", self.scene_json.as_bytes()),
            ("label_map.json", "application/json", self.label_map_json.as_bytes()),
            ("camera.json", "application/json", self.camera_json.as_bytes()),
            ("sim_config.json", "application/json", self.config_json.as_bytes()),
            ("mesh.ply", "application/x-ply", &self.mesh_ply),
        ]
    }
}

/// The `--images` training export.
struct ImageExport {
    dir: PathBuf,
    imu: BufWriter<File>,
    truth: BufWriter<File>,
    gnss: BufWriter<File>,
    poses: BufWriter<File>,
}

impl ImageExport {
    fn create(dir: &Path, docs: &Documents) -> anyhow::Result<ImageExport> {
        for sub in ["rgb", "labels", "depth", "instances"] {
            let d = dir.join(sub);
            fs::create_dir_all(&d).with_context(|| format!("cannot create {}", d.display()))?;
        }
        for (name, _, bytes) in docs.files() {
            fs::write(dir.join(name), bytes).with_context(|| format!("cannot write {}", dir.join(name).display()))?;
        }
        let mut imu = create(&dir.join("imu.csv"))?;
        writeln!(imu, "{}", chiro_sim::IMU_CSV_HEADER)?;
        let mut truth = create(&dir.join("truth.csv"))?;
        writeln!(truth, "{}", TruthState::CSV_HEADER)?;
        let gnss = create(&dir.join("gnss.jsonl"))?;
        let mut poses = create(&dir.join("camera_poses.tum"))?;
        writeln!(poses, "# frame stamp_s tx ty tz qx qy qz qw (world_from_camera, optical frame)")?;
        Ok(ImageExport { dir: dir.to_owned(), imu, truth, gnss, poses })
    }

    fn sample(&mut self, sample: &SimSample) -> anyhow::Result<()> {
        match sample {
            SimSample::Truth(t) => writeln!(self.truth, "{}", t.csv_row())?,
            SimSample::Imu(s) => writeln!(self.imu, "{}", imu_csv_row(s))?,
            SimSample::Gnss(g) => writeln!(self.gnss, "{}", g.to_json_line())?,
            SimSample::Camera(f) => self.frame(f)?,
        }
        Ok(())
    }

    fn frame(&mut self, f: &CameraFrame) -> anyhow::Result<()> {
        let dir = &self.dir;
        let name = format!("{:06}.png", f.index);
        let (w, h) = (f.width, f.height);
        let save = |sub: &str, result: image::ImageResult<()>| {
            result.with_context(|| format!("cannot write {}", dir.join(sub).join(&name).display()))
        };
        let rgb = image::RgbImage::from_raw(w, h, f.rgb.clone()).context("RGB frame size")?;
        save("rgb", rgb.save(dir.join("rgb").join(&name)))?;
        let labels = image::GrayImage::from_raw(w, h, f.labels.clone()).context("label frame size")?;
        save("labels", labels.save(dir.join("labels").join(&name)))?;
        let depth = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w, h, f.depth_mm.clone())
            .context("depth frame size")?;
        save("depth", depth.save(dir.join("depth").join(&name)))?;
        let instances = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w, h, f.instances.clone())
            .context("instance frame size")?;
        save("instances", instances.save(dir.join("instances").join(&name)))?;
        let t = f.world_from_camera.translation.vector;
        let q = f.world_from_camera.rotation.quaternion();
        writeln!(
            self.poses,
            "{} {} {} {} {} {} {} {} {}",
            f.index,
            f.stamp.as_secs_f64(),
            t.x,
            t.y,
            t.z,
            q.i,
            q.j,
            q.k,
            q.w
        )?;
        Ok(())
    }

    fn finish(mut self) -> anyhow::Result<()> {
        for w in [&mut self.imu, &mut self.truth, &mut self.gnss, &mut self.poses] {
            w.flush().with_context(|| format!("cannot write into {}", self.dir.display()))?;
        }
        Ok(())
    }
}

pub(crate) fn log_time_ns(stamp: Stamp) -> anyhow::Result<u64> {
    u64::try_from(stamp.as_nanos()).map_err(|_| anyhow::anyhow!("stamp {} ns is before 1970", stamp.as_nanos()))
}

pub(crate) fn v3(v: &Vector3<f64>) -> wire::Vector3 {
    wire::Vector3 { x: v.x, y: v.y, z: v.z }
}

pub(crate) fn quat(q: &UnitQuaternion<f64>) -> Quaternion {
    Quaternion { x: q.i, y: q.j, z: q.k, w: q.w }
}

fn diagonal(variance: f64) -> [f64; 9] {
    [variance, 0.0, 0.0, 0.0, variance, 0.0, 0.0, 0.0, variance]
}

/// NaN for a quantity the receiver did not measure.
fn or_nan(v: Option<f64>) -> f64 {
    v.unwrap_or(f64::NAN)
}

/// The `-o` MCAP log (also the input half of `chiro demo`'s output log).
pub(crate) struct McapExport {
    path: PathBuf,
    pub(crate) writer: LogWriter,
    camera_info: CameraInfoMsg,
    /// Per-sample white-noise variances of gyro and accelerometer (0 when noise-free).
    imu_variances: (f64, f64),
}

impl McapExport {
    pub(crate) fn create(path: &Path, sim: &Simulation, docs: &Documents) -> anyhow::Result<McapExport> {
        let mut writer = LogWriter::create(path)?;
        let start = sim.start_stamp();
        let t0 = log_time_ns(start)?;
        for (name, media_type, bytes) in docs.files() {
            writer.attach(name, media_type, t0, bytes)?;
        }
        writer.write_ros(sim_topics::SCENE_GRAPH, t0, &StringMsg { data: docs.scene_hsg_json.clone() })?;
        writer.write_ros(sim_topics::LABEL_MAP, t0, &StringMsg { data: docs.label_map_json.clone() })?;
        let body_from_camera = chiro_sim::body_from_camera();
        let tf = TransformStampedMsg {
            header: Header::new(start, "body"),
            child_frame_id: "camera".into(),
            translation: v3(&body_from_camera.translation.vector),
            rotation: quat(&body_from_camera.rotation),
        };
        writer.write_ros(sim_topics::TF_STATIC, t0, &TfMessage { transforms: vec![tf] })?;
        // The broadcast ephemerides the GNSS epochs were made with (RINEX 2 navigation text, what
        // `chiro import rinex` writes), so the estimator stage needs no `nav_file`.
        let nav = writer.channel(topics::RINEX_NAV, chiro_runtime::import::RINEX_ENCODING, None)?;
        writer.write(nav, t0, gnss::BUILTIN_NAV_TEXT.as_bytes())?;
        let cam = sim.camera();
        let camera_info = CameraInfoMsg {
            header: Header::new(start, "camera"),
            height: cam.height,
            width: cam.width,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            k: [cam.fx, 0.0, cam.cx, 0.0, cam.fy, cam.cy, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [cam.fx, 0.0, cam.cx, 0.0, 0.0, cam.fy, cam.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
            binning_x: 0,
            binning_y: 0,
            roi: Default::default(),
        };
        let c = sim.config();
        let imu_variances = if c.noise_free {
            (0.0, 0.0)
        } else {
            (c.imu.gyro_noise_density.powi(2) * c.imu_rate_hz, c.imu.accel_noise_density.powi(2) * c.imu_rate_hz)
        };
        Ok(McapExport { path: path.to_owned(), writer, camera_info, imu_variances })
    }

    pub(crate) fn sample(&mut self, sample: &SimSample) -> anyhow::Result<()> {
        let t = log_time_ns(sample.stamp())?;
        match sample {
            SimSample::Truth(s) => self.truth(t, s),
            SimSample::Imu(s) => self.imu(t, s),
            SimSample::Gnss(g) => self.gnss(t, g),
            SimSample::Camera(f) => self.frame(t, f),
        }
        .with_context(|| format!("writing {}", self.path.display()))
    }

    fn truth(&mut self, t: u64, s: &TruthState) -> anyhow::Result<()> {
        let b = &s.body;
        let msg = SimStateMsg {
            header: Header::new(s.stamp, "world"),
            child_frame_id: "body".into(),
            position: v3(&b.position),
            orientation: quat(&b.world_from_body),
            velocity: v3(&b.velocity),
            acceleration: v3(&b.acceleration),
            angular_velocity_body: v3(&b.angular_velocity_body),
            gyro_bias: v3(&s.imu_biases.gyro),
            accel_bias: v3(&s.imu_biases.accel),
        };
        Ok(self.writer.write_ros(sim_topics::TRUTH_STATE, t, &msg)?)
    }

    fn imu(&mut self, t: u64, s: &ImuSample) -> anyhow::Result<()> {
        let mut orientation_covariance = [0.0; 9];
        orientation_covariance[0] = -1.0; // no orientation estimate
        let msg = ImuMsg {
            header: Header::new(s.stamp, "body"),
            orientation: Quaternion::default(),
            orientation_covariance,
            angular_velocity: v3(&s.gyro.0),
            angular_velocity_covariance: diagonal(self.imu_variances.0),
            linear_acceleration: v3(&s.accel.0),
            linear_acceleration_covariance: diagonal(self.imu_variances.1),
        };
        Ok(self.writer.write_ros(topics::IMU, t, &msg)?)
    }

    fn gnss(&mut self, t: u64, g: &GnssEpoch) -> anyhow::Result<()> {
        let time = g.observations.time;
        let raw = GnssEpochMsg {
            header: Header::new(g.stamp, "gnss"),
            gps_week: time.map_or(0, |x| x.week),
            gps_tow_s: time.map_or(f64::NAN, |x| x.tow_s),
            observations: g
                .observations
                .observations
                .iter()
                .map(|o| GnssObservationMsg {
                    sat_id: o.sat.to_string(),
                    signal: o.signal.to_string(),
                    pseudorange_m: or_nan(o.pseudorange_m),
                    carrier_phase_cycles: or_nan(o.carrier_phase_cycles),
                    doppler_hz: or_nan(o.doppler_hz),
                    cn0_dbhz: or_nan(o.cn0_dbhz),
                    lock_time_s: or_nan(o.lock_time_s),
                    pseudorange_std_m: or_nan(o.pseudorange_std_m),
                })
                .collect(),
        };
        self.writer.write_ros(sim_topics::GNSS_RAW, t, &raw)?;
        let truth = SimGnssTruthMsg {
            header: Header::new(g.stamp, "ecef"),
            receiver_ecef: v3(&g.receiver_ecef),
            rx_clock_bias_s: g.rx_clock_bias_s,
            rx_clock_drift: g.rx_clock_drift,
            satellites: g
                .truth
                .iter()
                .map(|s| GnssSatelliteTruthMsg {
                    sat_id: s.sat.to_string(),
                    sat_position_ecef: v3(&s.sat_position_ecef),
                    geometric_range_m: s.geometric_range_m,
                    range_rate_mps: s.range_rate_mps,
                    sat_clock_bias_s: s.sat_clock_bias_s,
                    sat_clock_drift: s.sat_clock_drift,
                    tgd_s: s.tgd_s,
                    iono_m: s.iono_m,
                    tropo_m: s.tropo_m,
                    multipath_m: s.multipath_m,
                    noise_m: s.noise_m,
                    azimuth_rad: s.azimuth_rad,
                    elevation_rad: s.elevation_rad,
                    attenuation_db: s.attenuation_db,
                })
                .collect(),
            blocked: g.blocked.iter().map(ToString::to_string).collect(),
        };
        self.writer.write_ros(sim_topics::TRUTH_GNSS, t, &truth)?;
        if let Some(p) = Geodetic::from_ecef(&g.receiver_ecef) {
            let fix = NavSatFixMsg {
                header: Header::new(g.stamp, "gnss"),
                status: 0,
                service: 1,
                latitude_deg: p.lat_deg(),
                longitude_deg: p.lon_deg(),
                altitude_m: p.height_m,
                position_covariance: [0.0; 9],
                position_covariance_type: 3,
            };
            self.writer.write_ros(sim_topics::TRUTH_FIX, t, &fix)?;
        }
        Ok(())
    }

    fn frame(&mut self, t: u64, f: &CameraFrame) -> anyhow::Result<()> {
        let header = Header::new(f.stamp, "camera");
        let depth = f.depth_mm_bytes();
        let instances: Vec<u8> = f.instances.iter().flat_map(|i| i.to_le_bytes()).collect();
        let image = |encoding: &str, step: u32, data| ImageMsg {
            header: header.clone(),
            height: f.height,
            width: f.width,
            encoding: encoding.into(),
            is_bigendian: 0,
            step,
            data,
        };
        let w = &mut self.writer;
        w.write_ros(topics::COLOR, t, &image("rgb8", f.width * 3, &f.rgb))?;
        self.camera_info.header = header.clone();
        w.write_ros(topics::COLOR_INFO, t, &self.camera_info)?;
        w.write_ros(topics::DEPTH, t, &image("16UC1", f.width * 2, &depth))?;
        w.write_ros(sim_topics::LABELS, t, &image("mono8", f.width, &f.labels))?;
        w.write_ros(sim_topics::INSTANCES, t, &image("mono16", f.width * 2, &instances))?;
        let pose: &Isometry3<f64> = &f.world_from_camera;
        let msg = PoseStampedMsg {
            header: Header::new(f.stamp, "world"),
            position: v3(&pose.translation.vector),
            orientation: quat(&pose.rotation),
        };
        w.write_ros(topics::GROUND_TRUTH_POSE, t, &msg)?;
        Ok(())
    }

    pub(crate) fn finish(self) -> anyhow::Result<()> {
        Ok(self.writer.finish()?)
    }
}

pub fn run(args: SimArgs) -> anyhow::Result<()> {
    let scenario = args.scenario.parse()?;
    let Some((width, height)) = SimConfig::parse_resolution(&args.resolution) else {
        bail!("--resolution `{}` is not WxH (like 320x240)", args.resolution);
    };
    if args.output.is_none() && args.images.is_none() {
        bail!("nothing to write: give -o log.mcap and/or --images DIR");
    }
    let config = SimConfig {
        scenario,
        seed: args.seed,
        duration_s: args.duration,
        width,
        height,
        noise_free: args.noise_free,
        ..SimConfig::default()
    };
    let sim = match &args.nav {
        Some(path) => {
            let text = fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
            let nav = gnss::parse_rinex2_gps_nav(&text, &path.display().to_string())?;
            Simulation::with_nav(config, nav)?
        }
        None => Simulation::new(config)?,
    };
    let docs = Documents::new(&sim)?;
    let mut images = args.images.as_deref().map(|dir| ImageExport::create(dir, &docs)).transpose()?;
    let mut mcap = args.output.as_deref().map(|path| McapExport::create(path, &sim, &docs)).transpose()?;

    let (n_imu, n_frames, n_gnss) = sim.counts();
    let bar = indicatif::ProgressBar::new(2 * n_imu + n_frames + n_gnss);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{spinner} {elapsed_precise} [{bar:40}] {percent}% {msg} (eta {eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_message(format!("{} s of {}", args.duration, args.scenario));
    for sample in sim.samples() {
        bar.inc(1);
        if let Some(x) = images.as_mut() {
            x.sample(&sample)?;
        }
        if let Some(x) = mcap.as_mut() {
            x.sample(&sample)?;
        }
    }
    if let Some(x) = images {
        x.finish()?;
    }
    if let Some(x) = mcap {
        x.finish()?;
    }
    bar.finish_and_clear();
    let written: Vec<String> = args.output.iter().chain(args.images.iter()).map(|p| p.display().to_string()).collect();
    eprintln!(
        "chiro sim: {} frames, {} IMU samples, {} GNSS epochs of `{}` (seed {}) into {}",
        n_frames,
        n_imu,
        n_gnss,
        args.scenario,
        args.seed,
        written.join(" and ")
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scene_graph_has_persons_and_the_pet_with_tracks_in_their_rooms() {
        let config = SimConfig { duration_s: 4.0, render_images: false, ..SimConfig::default() };
        let sim = Simulation::new(config).unwrap_or_else(|e| panic!("{e}"));
        let start = sim.start_stamp();
        let g = scene_graph(sim.scene(), start, 4.0).unwrap_or_else(|e| panic!("{e}"));
        g.check_invariants().unwrap_or_else(|e| panic!("{e}"));
        let agents = &sim.scene().truth.agents;
        assert!(!agents.is_empty());
        let moving: Vec<&chiro_hsg::Vertex> =
            g.layer_vertices(LayerId::ENTITIES).filter(|v| v.attributes.is_time_varying()).collect();
        assert_eq!(moving.len(), agents.len());
        for a in agents {
            let name = format!("{} {}", a.class.name(), a.instance);
            let v = moving.iter().find(|v| v.attributes.common().name == name).unwrap_or_else(|| panic!("{name}"));
            let track = v.attributes.track().unwrap_or_else(|| panic!("{name} has no track"));
            assert_eq!(track.samples().len(), 41, "10 Hz over 4 s, both ends");
            // The track follows the agent: 2.5 s in, within a centimetre of its feet + half height.
            let agent = sim.scene().agents.iter().find(|x| x.instance == a.instance).unwrap_or_else(|| panic!());
            let at = Stamp::from_nanos(start.as_nanos() + 2_500_000_000);
            let p = g.position_at(v.id(), at).unwrap_or_else(|| panic!());
            let feet = agent.pose_at(2.5).0;
            assert!((p.x - feet.x).hypot(p.y - feet.y) < 0.01 && p.z > feet.z, "{p:?} vs {feet:?}");
            if let Some(room) = a.room {
                let room_name = &sim.scene().truth.rooms.iter().find(|r| r.id == room).unwrap_or_else(|| panic!()).name;
                let parent = g.parent(v.id()).and_then(|p| g.attributes(p)).map(|x| x.common().name.clone());
                assert_eq!(parent.as_deref(), Some(room_name.as_str()));
                assert_eq!(
                    g.room_of(v.id()).and_then(|r| g.attributes(r)).map(|x| x.common().name.clone()).as_deref(),
                    Some(room_name.as_str()),
                    "{name} must walk inside its room"
                );
            }
        }
    }
}
