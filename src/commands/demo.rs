//! `chiro demo`: the whole pipeline that exists today, end to end on a simulated flight, with
//! every figure measured against the simulator's ground truth.
//!
//! 1. chiro-sim renders an `outdoor-to-indoor` flight (RGB, measured depth, labels, IMU, raw
//!    GPS L1 epochs), consumed in lock-step (one sample at a time, in time order).
//! 2. chiro-segnet labels every frame with BatNet-tiny-sim (`models/batnet-tiny-sim.onnx`,
//!    trained on the simulator's frames) through ONNX Runtime; its softmax probabilities are
//!    what the map fuses, and its labels are scored (mIoU) against the simulator's. Without
//!    ONNX Runtime the demo stops with chiro-segnet's instructions (no silent fallback);
//!    `--true-labels` fuses the simulator's labels instead.
//! 3. chiro-estimator, in lock-step with the log:
//!    - the visual–inertial odometry (`chiro_estimator::driver::Driver::with_vio`, the code of
//!      `chiro run`'s `vio` mode) on every rendered frame (colour + measured depth) and the IMU,
//!      with the raw GNSS epochs (`push_epoch` + `poll`) feeding its GNSS–VI alignment: from the
//!      alignment's first fit on its poses are in the world ENU frame. With `--map-poses
//!      estimate` each frame is fused (chiro-tsdf) at the VIO's camera pose at the exposure
//!      (`Driver::predict` × `body_from_camera`); frames without one (VIO initializing, not yet
//!      aligned) are skipped and counted. With `--map-poses truth` (the default) every frame is
//!      fused at the simulator's pose. A reference map at the true poses is scored beside an
//!      estimated-pose map.
//!    - the IMU + GNSS LDMF window (`chiro_estimator::driver` in GnssImu mode): `window::init`
//!      retried until it accepts ψ, then a keyframe per epoch. If it never initializes, the
//!      demo's own window loop runs afterwards from a stated prior (the simulator's initial
//!      orientation and velocity, ψ = 0) and the report says so. SPP fixes are solved and
//!      scored too.
//! 4. chiro-hsg builds the scene graph from the fused map (its `TsdfVolume` adapter over the
//!    map and an ESDF) and compares stories, rooms and objects with the simulator's truth.
//! 5. A report (`report.md`) with the figures, and the files beside it.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use chiro_estimator::gnss::{EphemerisStore, SppConfig, SppError, models, solve_all};
use chiro_hsg::volume::{SemanticVolume, TsdfVolume};
use chiro_hsg::{Builder, BuilderConfig, LayerId, SceneGraph};
use chiro_sim::{Scenario, SimConfig, SimSample, Simulation};
use chiro_tsdf::{Depth, DepthFrame, Esdf, EsdfConfig, MergedIntegrator, Mesher, PlyFormat, TsdfConfig, VolumetricMap};
use chiro_types::geo::EnuFrame;
use chiro_types::gnss::ObservationEpoch;
use chiro_types::time::GpsTime;
use chiro_types::{ProbabilityView, Stamp, Transform};
use clap::Args;
use nalgebra::{Point3, Rotation3, UnitQuaternion, Vector3};

#[path = "demo_log.rs"]
mod demo_log;

#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Output folder.
    #[arg(short, long, default_value = "out/demo")]
    pub output: PathBuf,
    /// Simulated flight duration, seconds: at least 4 (the LDMF window's `window::init` needs 5
    /// GNSS epochs, and the simulator gives one a second from 0 s).
    #[arg(
        long = "duration",
        default_value_t = 40.0,
        // The minimum from its sources, chiro-estimator's `InitConfig` and chiro-sim's GNSS rate:
        // a shorter flight simulates, labels and fuses everything before `window::init` refuses it.
        value_parser = |text: &str| -> Result<f64, String> {
            let duration_s: f64 = text.parse().map_err(|e| format!("`{text}` is not a number of seconds: {e}"))?;
            let min_epochs = chiro_estimator::window::init::InitConfig::default().min_epochs;
            let gnss_rate_hz = SimConfig::default().gnss.rate_hz;
            let min_s = min_epochs.saturating_sub(1) as f64 / gnss_rate_hz;
            if duration_s.is_finite() && duration_s >= min_s {
                Ok(duration_s)
            } else {
                Err(format!(
                    "the demo needs at least {min_s} s: its LDMF window initializes on {min_epochs} GNSS epochs, \
                     simulated at {gnss_rate_hz} Hz from 0 s"
                ))
            }
        }
    )]
    pub duration_s: f64,
    /// Camera resolution, WxH.
    #[arg(long, default_value = "160x120")]
    pub resolution: String,
    /// TSDF voxel edge length, metres.
    #[arg(long = "voxel-size", default_value_t = 0.05)]
    pub voxel_size_m: f64,
    /// Simulator seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Fly the same path K times faster: the simulator's speed, heading-rate and (K²)
    /// acceleration limits scaled, so the trajectory is the default one in K times less time.
    #[arg(long = "flight-speedup", default_value_t = 1.0, value_name = "K")]
    pub flight_speedup: f64,
    /// The BatNet ONNX model that labels the frames (its label map `MODEL.labels.json` beside it
    /// must be the simulator's). A relative path is tried from the current directory, then from
    /// the chiro source tree. Needs ONNX Runtime (`ORT_DYLIB_PATH` or the project `.venv/`,
    /// `make setup`); without it the demo stops with the instructions.
    #[arg(long, default_value = "models/batnet-tiny-sim.onnx")]
    pub model: PathBuf,
    /// The camera poses the map (TSDF, mesh, scene graph) is fused at: `estimate` = the
    /// visual–inertial odometry's (chiro-estimator `vio`, camera + IMU) in its odometry frame,
    /// frames without a healthy one (VIO initializing or degraded) skipped and counted; the
    /// finished map, mesh and
    /// graph are then moved into the world ENU frame by the GNSS–VI alignment's final
    /// `world_from_odom` (ψ and anchor from the SPP fixes; the default). `truth` = the
    /// simulator's true `world_from_camera`. The estimators run either way and are scored in
    /// metres (world ENU) against the truth.
    #[arg(long = "map-poses", value_enum, default_value_t = MapPoses::Estimate)]
    pub map_poses: MapPoses,
    /// Fuse the simulator's true labels instead of BatNet's (for comparison; no ONNX Runtime needed).
    #[arg(long)]
    pub true_labels: bool,
}

/// Which camera poses the map is fused at (`--map-poses`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum MapPoses {
    /// The simulator's true camera pose.
    Truth,
    /// The VIO's pose (the map built in its odometry frame, moved into the world by the final
    /// GNSS–VI alignment); frames without an `ok` one are skipped.
    Estimate,
}

/// Why a frame is not fused at an estimated pose: no VIO pose.
const FRAME_VIO_NOT_RUNNING: &str = "VIO not running (initializing or reinitializing)";
/// The ESDF (for the scene graph's free space) covers at most this radius about the map's
/// centre, m: a map spread by a drifting estimate must not make it unbounded.
const MAX_ESDF_RADIUS_M: f64 = 60.0;
/// The LDMF window's (IMU + GNSS) keyframe poses in `demo.mcap` (`/chiro/pose` carries the VIO's).
const LDMF_POSE_TOPIC: &str = "/chiro/ldmf/pose";
/// Probability given to the true class of a pixel (the rest is spread over the other classes).
const TRUE_CLASS_PROBABILITY: f32 = 0.9;
/// Truth trajectory rows are written every this many IMU ticks.
const TRUTH_DECIMATION: usize = 20;
/// A true entity counts as seen when its instance covered at least this many pixels in all.
const MIN_SEEN_PIXELS: u64 = 100;
/// Floor surface a story needs in the scene-graph builder, m² (the builder's default is 2).
const MIN_FLOOR_AREA_M2: f64 = 0.5;
/// At most this many mesh vertices are compared with the true geometry (evenly strided).
const MAX_ACCURACY_VERTICES: usize = 60_000;

/// SPP refuses a solution whose PDOP exceeds this.
const SPP_MAX_PDOP: f64 = 8.0;
/// Largest side of one story panel of `plan.png`, pixels.
const PLAN_PANEL_PX: u32 = 900;
/// Width of `trajectory.png`, pixels.
const TRAJECTORY_PX: u32 = 900;
/// SPP refuses a solution whose post-fit residual RMS exceeds this, m.
const SPP_MAX_RESIDUAL_RMS_M: f64 = 15.0;
/// The front end's feature grid at 320 px image width (scaled with the width, at least 8 px):
/// half chiro-estimator's default 32 px. With the default grid and corner threshold the
/// simulator's apron and façades give too few corners with depth, and the initialization
/// keeps restarting (measured at 320×240 on the 40 s flight: 306 of 401 frames initializing).
const VIO_GRID_CELL_PX_AT_320: usize = 16;
/// The front end's absolute corner threshold (smaller structure-tensor eigenvalue, grey
/// levels² per px²; chiro-estimator's default 2): the simulator's flat-shaded surfaces are
/// weakly textured.
const VIO_MIN_CORNER_SCORE: f64 = 0.5;
/// Inlier features a VIO keyframe needs to be tracked (chiro-estimator's default 12).
const VIO_MIN_TRACKED: usize = 8;
/// Whether the GNSS epochs go into the visual window (chiro-estimator's
/// `VioGnssConfig::tightly_coupled`) or only into the GNSS–VI alignment.
const VIO_GNSS_TIGHTLY_COUPLED: bool = false;

/// Wall-clock time per stage.
#[derive(Debug, Default)]
struct Timings {
    setup: Duration,
    render: Duration,
    segment: Duration,
    integrate: Duration,
    mesh: Duration,
    accuracy: Duration,
    spp: Duration,
    ldmf: Duration,
    vio: Duration,
    align: Duration,
    esdf: Duration,
    hsg: Duration,
    write: Duration,
    log: Duration,
}

/// One epoch's SPP outcome against the truth.
#[derive(Debug, Clone, Copy)]
struct SppRow {
    stamp: Stamp,
    indoors: bool,
    tracked: usize,
    /// SPP position (world ENU) and its error vector, when solved.
    fix: Option<(Vector3<f64>, Vector3<f64>)>,
}

/// Seconds of a stamp, exact to the nanosecond.
fn tum_time(stamp: Stamp) -> String {
    let ns = stamp.as_nanos();
    format!("{}.{:09}", ns.div_euclid(1_000_000_000), ns.rem_euclid(1_000_000_000))
}

fn rms(values: impl Iterator<Item = f64>) -> Option<f64> {
    let (mut sum, mut n) = (0.0, 0usize);
    for v in values {
        sum += v * v;
        n += 1;
    }
    (n > 0).then(|| (sum / n as f64).sqrt())
}

fn percentile(sorted: &[f64], q: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted.get(i.min(sorted.len() - 1)).copied()
}

/// Distance from `p` to the nearest face of the simulator's static boxes, m, and that face's class.
fn nearest_face(p: &Vector3<f64>, boxes: &[chiro_sim::scene::SceneBox]) -> Option<(f64, chiro_sim::Class)> {
    let mut best: Option<(f64, chiro_sim::Class)> = None;
    for b in boxes {
        // The closest point of each face rectangle: p clamped to the box, then moved onto the face's plane.
        let clamped = p.sup(&b.min).inf(&b.max);
        for (face, class) in b.faces.iter().enumerate() {
            let axis = face / 2;
            let mut q = clamped;
            if let Some(c) = q.get_mut(axis) {
                *c = if face % 2 == 0 { b.min[axis] } else { b.max[axis] };
            }
            let d = (p - q).norm();
            if best.is_none_or(|(bd, _)| d < bd) {
                best = Some((d, *class));
            }
        }
    }
    best
}

/// Mean intersection over union of `confusion` (`[truth][predicted]` pixel counts) over the
/// classes present in the truth or predicted, and the pixel accuracy.
fn miou(confusion: &[Vec<u64>]) -> (Option<f64>, Option<f64>) {
    let n = confusion.len();
    let (mut sum, mut count, mut correct, mut total) = (0.0, 0usize, 0u64, 0u64);
    for c in 0..n {
        let tp = confusion.get(c).and_then(|r| r.get(c)).copied().unwrap_or(0);
        let truth: u64 = confusion.get(c).map_or(0, |r| r.iter().sum());
        let predicted: u64 = confusion.iter().filter_map(|r| r.get(c)).sum();
        let union = truth + predicted - tp;
        if union > 0 {
            sum += tp as f64 / union as f64;
            count += 1;
        }
        correct += tp;
        total += truth;
    }
    ((count > 0).then(|| sum / count as f64), (total > 0).then(|| correct as f64 / total as f64))
}

fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "n/a".to_owned(), |x| format!("{x:.digits$}"))
}

/// A TUM trajectory file (`stamp x y z qx qy qz qw`, `evo` reads it) with a `# chiro demo:` header.
fn write_tum(
    path: &Path,
    header: &str,
    rows: impl Iterator<Item = (Stamp, Vector3<f64>, UnitQuaternion<f64>)>,
) -> anyhow::Result<()> {
    let ctx = || format!("writing {}", path.display());
    let mut w = create(path)?;
    writeln!(w, "# chiro demo: {header}").with_context(ctx)?;
    for (t, p, q) in rows {
        writeln!(w, "{} {:.6} {:.6} {:.6} {:.9} {:.9} {:.9} {:.9}", tum_time(t), p.x, p.y, p.z, q.i, q.j, q.k, q.w)
            .with_context(ctx)?;
    }
    w.flush().with_context(ctx)
}

/// `v` in metres, or `n/a` (no unit) when there is none.
fn fmt_m(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "n/a".to_owned(), |v| format!("{v:.digits$} m"))
}

/// A frame's label image as `DIR/NNNNNN.png` (frame index), each class in its simulator color
/// (ids: `chiro export labels demo.mcap`).
fn write_label_png(dir: &Path, index: u64, width: u32, height: u32, labels: &[u8]) -> anyhow::Result<()> {
    let path = dir.join(format!("{index:06}.png"));
    let rgb: Vec<u8> =
        labels.iter().flat_map(|&l| chiro_sim::Class::from_id(l).map_or([0, 0, 0], |c| c.color())).collect();
    let img = image::RgbImage::from_raw(width, height, rgb)
        .with_context(|| format!("{}: {} labels for {width}x{height}", path.display(), labels.len()))?;
    img.save(&path).with_context(|| format!("writing {}", path.display()))
}

fn create(path: &Path) -> anyhow::Result<std::io::BufWriter<std::fs::File>> {
    let f = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    Ok(std::io::BufWriter::new(f))
}

/// The LDMF window's outcome over the flight.
struct LdmfRun {
    /// Per GNSS epoch index: the estimated body position (world ENU) and `world_from_body`.
    poses: Vec<(usize, Vector3<f64>, UnitQuaternion<f64>)>,
    /// How ψ and the first keyframe were initialized (for the report).
    init_note: String,
    /// Keyframes with GNSS factors / IMU only.
    keyframes_gnss: usize,
    keyframes_imu_only: usize,
    outliers_rejected: usize,
    yaw_final_rad: f64,
}

/// Epochs given to `window::init` (the first seconds of the flight).
const LDMF_INIT_EPOCHS: usize = 10;

/// The tightly coupled sliding window (chiro-estimator) on the simulated IMU and raw GNSS
/// epochs: a keyframe at every GNSS epoch (1 Hz), with pseudorange and Doppler factors when
/// satellites were tracked and IMU only when not. `imu` holds (GPS s, accel, gyro);
/// `initial` is the simulator's state at the start (used as the stated prior only when
/// `window::init` cannot see ψ).
fn run_ldmf(
    epochs: &[(ObservationEpoch, Stamp, Vector3<f64>, bool)],
    store: &EphemerisStore,
    imu: &[(f64, Vector3<f64>, Vector3<f64>)],
    initial: (f64, UnitQuaternion<f64>, Vector3<f64>),
    sim_enu: &EnuFrame,
    spp_cfg: &SppConfig,
) -> anyhow::Result<LdmfRun> {
    use chiro_estimator::preintegration::{ImuBias, ImuNoise, NavState, Preintegrated};
    use chiro_estimator::window::gnss_input::{GnssInputConfig, measurements_from_epoch};
    use chiro_estimator::window::init::{InitConfig, InitError, initialize};
    use chiro_estimator::window::{GnssGeometry, InitialPrior, SlidingWindow, WindowConfig};
    let gravity = chiro_types::imu::STANDARD_GRAVITY;
    // The simulator's IMU densities (chiro-sim defaults), accel/gyro white noise doubled.
    let noise = ImuNoise {
        accel_sigma: 4e-3,
        gyro_sigma: 3.4e-4,
        integration_sigma: 0.0,
        accel_bias_sigma: 3e-3,
        gyro_bias_sigma: 2e-5,
    };
    let init_cfg = InitConfig { gravity_mps2: gravity, ..InitConfig::default() };
    let obs: Vec<ObservationEpoch> = epochs.iter().map(|e| e.0.clone()).collect();
    let n_init = LDMF_INIT_EPOCHS.min(obs.len());
    let (prior, geometry, first_epoch, init_note) =
        match initialize(&obs[..n_init], store, imu, None, spp_cfg, noise, &init_cfg) {
            Ok(init) => {
                let note = format!(
                    "`window::init` on the first {n_init} epochs: SPP, ENU anchor at epoch {}, ψ {:.3} rad from the \
                     Doppler velocities (prior sigma {:.3} rad)",
                    init.first_epoch, init.yaw.yaw_rad, init.prior.yaw_sigma
                );
                (init.prior, init.geometry, init.first_epoch, note)
            }
            Err(e @ (InitError::YawUnobservable { .. } | InitError::TooFewSatellites { .. })) => {
                // The stated prior: the simulator's initial orientation and velocity (the flight's
                // known start), the position from the first SPP fix (the ENU anchor), ψ = 0 with
                // the odometry frame taken as the anchor's ENU axes.
                let (index, fix) = obs
                    .iter()
                    .enumerate()
                    .find_map(|(i, o)| chiro_estimator::gnss::solve_epoch(o, store, spp_cfg, None).ok().map(|s| (i, s)))
                    .context("no GNSS epoch of the flight gives an SPP fix to anchor the window")?;
                let origin = chiro_types::geo::Geodetic::from_ecef(&fix.position_ecef)
                    .context("the first SPP fix is not a valid position")?;
                let anchor = EnuFrame::new(origin);
                let geometry = GnssGeometry { anchor, lever_arm_body_m: Vector3::zeros() };
                // World (sim ENU) axes to the anchor's ENU axes.
                let anchor_from_world = anchor.enu_from_ecef() * sim_enu.enu_from_ecef().transpose();
                let t_anchor = fix.time.secs_since_epoch();
                let (t0, q0, v0) = initial;
                // The start state propagated to the anchor epoch would need the IMU; the anchor is the
                // first epoch of the flight, at (or within a second of) the start.
                let rotation = Rotation3::from_matrix_unchecked(anchor_from_world * q0.to_rotation_matrix().matrix());
                let prior = InitialPrior {
                    stamp_s: t_anchor,
                    nav: NavState { rotation, velocity: anchor_from_world * v0, position: Vector3::zeros() },
                    nav_sigmas: [0.01, 0.01, 0.01, 0.1, 0.1, 0.1, 10.0, 10.0, 10.0],
                    bias: ImuBias::default(),
                    bias_sigmas: init_cfg.bias_sigmas,
                    yaw_rad: 0.0,
                    yaw_sigma: 0.01,
                };
                let note = format!(
                    "`window::init` refused ({e}); stated prior instead: the simulator's initial orientation and \
                     velocity (at {:.1} s of the flight), position from the first SPP fix (epoch {index}), ψ = 0",
                    t_anchor - t0
                );
                (prior, geometry, index, note)
            }
            Err(e) => return Err(anyhow::Error::new(e).context("initializing the LDMF window")),
        };
    let input = GnssInputConfig { pseudorange_sigma_m: 3.0, range_rate_sigma_mps: 0.1, ..GnssInputConfig::default() };
    let config = WindowConfig {
        imu_noise: noise,
        gravity_mps2: gravity,
        clock_bias_q: 10.0,
        clock_drift_q: 1.0,
        max_iterations: 10,
        relative_tolerance: 1e-6,
        ..WindowConfig::default()
    };
    let mut w = SlidingWindow::new(config, &prior).context("creating the LDMF window")?;
    w.set_geometry(geometry);
    let to_world = |w: &SlidingWindow, p: &NavState| -> (Vector3<f64>, UnitQuaternion<f64>) {
        let ecef = geometry.antenna_ecef(p, w.yaw());
        let (s, c) = w.yaw().sin_cos();
        let rz = nalgebra::Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0);
        let r = sim_enu.enu_from_ecef() * geometry.anchor.enu_from_ecef().transpose() * rz * p.rotation.matrix();
        (sim_enu.to_enu(&ecef), UnitQuaternion::from_matrix(&r))
    };
    let mut poses = Vec::new();
    let mut kf_epoch: std::collections::VecDeque<usize> = std::collections::VecDeque::new();
    let (mut keyframes_gnss, mut keyframes_imu_only) = (0usize, 0usize);
    let mut j = imu.partition_point(|(t, ..)| *t < prior.stamp_s);
    for (k, (epoch, ..)) in epochs.iter().enumerate().skip(first_epoch) {
        let Some(t) = epoch.time.map(|t| t.secs_since_epoch()) else { continue };
        let idx = if k == first_epoch {
            0
        } else {
            let (t_prev, _, bias) = w.latest().context("the window has no keyframe")?;
            let mut pim = Preintegrated::new(noise, bias);
            let mut last = t_prev;
            while let Some((ti, a, g)) = imu.get(j) {
                if *ti > t {
                    break;
                }
                if *ti > last {
                    // The reading at `last` holds until `ti`.
                    if let Some((_, ap, gp)) = imu.get(j.saturating_sub(1)) {
                        let _ = pim.integrate(ap, gp, ti - last);
                    } else {
                        let _ = pim.integrate(a, g, ti - last);
                    }
                    last = *ti;
                }
                j += 1;
            }
            if t > last
                && let Some((_, a, g)) = imu.get(j.saturating_sub(1))
            {
                let _ = pim.integrate(a, g, t - last);
            }
            w.add_keyframe(t, pim, None).with_context(|| format!("LDMF keyframe at epoch {k}"))?
        };
        kf_epoch.push_back(k);
        let (_, p, _) = w.latest().context("the window has no keyframe")?;
        let approx = geometry.antenna_ecef(&p, w.yaw());
        let (m, _) = measurements_from_epoch(epoch, store, &approx, &input);
        if m.is_empty() {
            keyframes_imu_only += 1;
        } else {
            keyframes_gnss += 1;
            w.add_gnss(idx, &m).with_context(|| format!("LDMF GNSS factors at epoch {k}"))?;
        }
        w.solve().with_context(|| format!("LDMF solve at epoch {k}"))?;
        while let Some((_, p, _)) = w.marginalize_if_full().context("LDMF marginalization")? {
            let (pos, q) = to_world(&w, &p);
            if let Some(e) = kf_epoch.pop_front() {
                poses.push((e, pos, q));
            }
        }
    }
    for (i, e) in kf_epoch.iter().enumerate() {
        if let Some((p, _)) = w.nav(i) {
            let (pos, q) = to_world(&w, &p);
            poses.push((*e, pos, q));
        }
    }
    Ok(LdmfRun {
        poses,
        init_note,
        keyframes_gnss,
        keyframes_imu_only,
        outliers_rejected: w.stats().outliers_rejected,
        yaw_final_rad: w.yaw(),
    })
}

/// The estimator driver's settings for the simulated sensors: the simulator's IMU densities
/// (accel/gyro white noise doubled), GNSS sigmas, the SPP quality checks, and the world ENU
/// frame at the simulator's origin (so estimates are in the simulator's world frame).
fn driver_config(spp: &SppConfig, origin: chiro_types::geo::Geodetic) -> chiro_estimator::driver::DriverConfig {
    use chiro_estimator::driver::{DriverConfig, DriverMode};
    use chiro_estimator::preintegration::ImuNoise;
    use chiro_estimator::window::WindowConfig;
    use chiro_estimator::window::gnss_input::GnssInputConfig;
    use chiro_estimator::window::init::InitConfig;
    let gravity = chiro_types::imu::STANDARD_GRAVITY;
    let noise = ImuNoise {
        accel_sigma: 4e-3,
        gyro_sigma: 3.4e-4,
        integration_sigma: 0.0,
        accel_bias_sigma: 3e-3,
        gyro_bias_sigma: 2e-5,
    };
    DriverConfig {
        mode: DriverMode::GnssImu,
        window: WindowConfig {
            imu_noise: noise,
            gravity_mps2: gravity,
            clock_bias_q: 10.0,
            clock_drift_q: 1.0,
            max_iterations: 10,
            relative_tolerance: 1e-6,
            ..WindowConfig::default()
        },
        input: GnssInputConfig { pseudorange_sigma_m: 3.0, range_rate_sigma_mps: 0.1, ..GnssInputConfig::default() },
        spp: spp.clone(),
        init: InitConfig { gravity_mps2: gravity, ..InitConfig::default() },
        origin: Some(origin),
        ..DriverConfig::default()
    }
}

/// The VIO's settings for the simulated camera and IMU: the simulator's IMU densities, its
/// `body_from_camera`, the front end's grid, corner spacing and border scaled to the image
/// width (chiro-estimator's defaults are for 320 px and up).
fn vio_config(sim: &Simulation) -> chiro_estimator::vio::VioConfig {
    use chiro_estimator::preintegration::ImuNoise;
    use chiro_estimator::vio::VioConfig;
    use chiro_estimator::vision::FrontEndConfig;
    use chiro_estimator::window::WindowConfig;
    let n = sim.config().imu;
    // The grid and corner score for the simulator's weakly textured surfaces, scaled from 320 px
    // (and the small-image tracking below it: chiro-estimator's `for_image_width`).
    let front_end = FrontEndConfig {
        grid_cell_px: VIO_GRID_CELL_PX_AT_320,
        min_corner_score: VIO_MIN_CORNER_SCORE,
        ..FrontEndConfig::default()
    }
    .for_image_width(sim.camera().width);
    VioConfig {
        window: WindowConfig {
            max_keyframes: 10,
            imu_noise: ImuNoise {
                accel_sigma: n.accel_noise_density,
                gyro_sigma: n.gyro_noise_density,
                integration_sigma: 0.0,
                accel_bias_sigma: n.accel_bias_random_walk,
                gyro_bias_sigma: n.gyro_bias_random_walk,
            },
            gravity_mps2: -chiro_sim::imu::gravity_world().z,
            max_iterations: 10,
            relative_tolerance: 1e-9,
            ..WindowConfig::default()
        },
        front_end,
        body_from_camera: chiro_sim::body_from_camera(),
        // Outdoors only 3-12 features a frame have depth (the façades lie beyond the 8 m depth
        // range): the window starts at the first keyframe from the IMU (gravity from the mean
        // accelerometer, at rest the gyro bias from the mean gyro) instead of waiting for 8
        // keyframes tracked by depth points (which restarted 39 times at 160x120).
        min_tracked: VIO_MIN_TRACKED,
        imu_start: Some(chiro_estimator::vio::ImuStartConfig::default()),
        gnss: chiro_estimator::vio::gnss_fusion::VioGnssConfig {
            tightly_coupled: VIO_GNSS_TIGHTLY_COUPLED,
            ..Default::default()
        },
        ..VioConfig::default()
    }
}

/// `truth ≈ R·est + t` (Umeyama, no scale): the RMS of the residuals after that SE(3) alignment.
fn ate_se3_m(pairs: &[(Vector3<f64>, Vector3<f64>)]) -> Option<f64> {
    let (est, truth): (Vec<_>, Vec<_>) = pairs.iter().copied().unzip();
    chiro_estimator::align::ate_rmse_se3_m(&est, &truth)
}

/// `world_from_body` of a navigation state.
fn nav_iso(x: &chiro_estimator::preintegration::NavState) -> nalgebra::Isometry3<f64> {
    nalgebra::Isometry3::from_parts(
        nalgebra::Translation3::from(x.position),
        UnitQuaternion::from_rotation_matrix(&x.rotation),
    )
}

/// The yaw of a rotation (about z), rad.
fn yaw_of(q: &UnitQuaternion<f64>) -> f64 {
    let m = q.to_rotation_matrix();
    m[(1, 0)].atan2(m[(0, 0)])
}

/// `mesh` with every vertex moved by `iso` (the map frame into the world).
fn moved_mesh(mesh: &chiro_tsdf::BlockMesh, iso: &nalgebra::Isometry3<f64>) -> chiro_tsdf::BlockMesh {
    let mut m = mesh.clone();
    for v in &mut m.positions {
        let q = iso * Point3::new(f64::from(v[0]), f64::from(v[1]), f64::from(v[2]));
        *v = [q.x as f32, q.y as f32, q.z as f32];
    }
    m
}

/// Mesh accuracy against the simulator's static boxes: distances of (at most
/// [`MAX_ACCURACY_VERTICES`], evenly strided) vertices to the nearest true face, sorted, and
/// (labelled vertices within `voxel_m` of a face, of them with that face's class).
struct MeshScore {
    stride: usize,
    dists: Vec<f64>,
    label_checked: usize,
    label_correct: usize,
}

fn score_mesh(mesh: &chiro_tsdf::BlockMesh, boxes: &[chiro_sim::scene::SceneBox], voxel_m: f64) -> MeshScore {
    let stride = mesh.positions.len().div_ceil(MAX_ACCURACY_VERTICES).max(1);
    let (mut label_checked, mut label_correct) = (0usize, 0usize);
    let mut dists: Vec<f64> = Vec::new();
    for (v, l) in mesh.positions.iter().zip(mesh.labels.iter().map(Some).chain(std::iter::repeat(None))).step_by(stride)
    {
        let Some((d, class)) = nearest_face(&Vector3::new(f64::from(v[0]), f64::from(v[1]), f64::from(v[2])), boxes)
        else {
            continue;
        };
        dists.push(d);
        // Vertex label vs the class of the nearest true face, where the vertex lies on it.
        if d <= voxel_m
            && let Some(Some(l)) = l
        {
            label_checked += 1;
            if l.0 == class.id() {
                label_correct += 1;
            }
        }
    }
    dists.sort_by(f64::total_cmp);
    MeshScore { stride, dists, label_checked, label_correct }
}

impl MeshScore {
    fn median(&self) -> Option<f64> {
        percentile(&self.dists, 0.5)
    }
    fn p90(&self) -> Option<f64> {
        percentile(&self.dists, 0.9)
    }
    fn mean(&self) -> Option<f64> {
        (!self.dists.is_empty()).then(|| self.dists.iter().sum::<f64>() / self.dists.len() as f64)
    }
    fn within_pct(&self, voxel_m: f64) -> f64 {
        let n = self.dists.iter().filter(|&&d| d <= voxel_m).count();
        if self.dists.is_empty() { 0.0 } else { 100.0 * n as f64 / self.dists.len() as f64 }
    }
}

/// One VIO keyframe of the run.
#[derive(Debug, Clone)]
struct VioRow {
    /// Its stamp.
    stamp: Stamp,
    /// `world_from_body` in the VIO's odometry frame (the frame `--map-poses estimate` builds
    /// the map in).
    odom: Option<nalgebra::Isometry3<f64>>,
    /// Body position and `world_from_body` in the world ENU frame with the GNSS–VI alignment
    /// current at its time (from the first alignment on).
    world: Option<(Vector3<f64>, UnitQuaternion<f64>)>,
    /// The true body position, m, and whether it is indoors.
    truth_m: Vector3<f64>,
    indoors: bool,
    /// The VIO status name at this keyframe.
    status: &'static str,
}

/// The simulator's flight limits for a flight `k` times faster along the same path (speed and
/// heading rate times `k`, acceleration times `k²`: every knot interval divided by `k`).
fn flight_limits(k: f64) -> anyhow::Result<chiro_sim::FlightLimits> {
    if !(k.is_finite() && k > 0.0) {
        bail!("--flight-speedup must be a finite number > 0, is {k}");
    }
    let d = chiro_sim::FlightLimits::default();
    Ok(chiro_sim::FlightLimits {
        max_speed_mps: d.max_speed_mps * k,
        max_accel_mps2: d.max_accel_mps2 * k * k,
        max_yaw_rate_rad_s: d.max_yaw_rate_rad_s * k,
        ..d
    })
}

/// `model` as given when it exists, else relative to the chiro source tree (the default
/// `models/...` from any directory).
fn resolve_model(model: &Path) -> PathBuf {
    if model.is_file() || model.is_absolute() {
        return model.to_owned();
    }
    let in_tree = Path::new(env!("CARGO_MANIFEST_DIR")).join(model);
    if in_tree.is_file() { in_tree } else { model.to_owned() }
}

pub fn run(args: DemoArgs) -> anyhow::Result<()> {
    let t_total = Instant::now();
    let mut times = Timings::default();
    let (width, height) = SimConfig::parse_resolution(&args.resolution)
        .with_context(|| format!("--resolution `{}` is not WxH (e.g. 160x120)", args.resolution))?;
    std::fs::create_dir_all(&args.output)
        .with_context(|| format!("creating output folder {}", args.output.display()))?;

    // ---- 1. the simulation ----
    let t0 = Instant::now();
    let config = SimConfig {
        scenario: Scenario::OutdoorToIndoor,
        seed: args.seed,
        duration_s: args.duration_s,
        width,
        height,
        flight: flight_limits(args.flight_speedup)?,
        ..SimConfig::default()
    };
    let sim = Simulation::new(config).context("setting up the simulation")?;
    let label_map = sim.label_map();
    let classes = label_map.len();
    let camera = *sim.camera();
    let (_, n_frames, n_epochs) = sim.counts();

    // ---- labels: BatNet through ONNX Runtime, or the simulator's truth ----
    let mut segmenter = if args.true_labels {
        None
    } else {
        let model = resolve_model(&args.model);
        let seg = chiro_segnet::Segmenter::load(&model, &chiro_segnet::SegnetConfig::default()).with_context(|| {
            format!(
                "loading the segmentation model {} (run with --true-labels to fuse the simulator's labels instead)",
                model.display()
            )
        })?;
        let theirs: Vec<(u8, &str)> = seg.labels().classes.iter().map(|c| (c.id, c.name.as_str())).collect();
        let ours: Vec<(u8, &str)> = label_map.classes.iter().map(|c| (c.id, c.name.as_str())).collect();
        if theirs != ours {
            bail!(
                "model {} labels {} classes that are not the simulator's {} (ids and names must match)",
                model.display(),
                theirs.len(),
                ours.len()
            );
        }
        Some(seg)
    };
    let mut confusion = vec![vec![0u64; classes]; classes];

    // ---- the estimator, in lock-step with the log (chiro_estimator::driver, as in `chiro run`) ----
    let nav = chiro_sim::gnss::builtin_nav().context("loading the simulator's broadcast ephemerides")?;
    let mut store = EphemerisStore::new();
    for e in &nav.ephemerides {
        store.insert(*e);
    }
    store.klobuchar = nav.ionosphere.or(Some(models::FALLBACK_KLOBUCHAR));
    // Solutions with weak geometry or large post-fit residuals are refused (counted by reason).
    let spp_cfg = SppConfig {
        max_pdop: Some(SPP_MAX_PDOP),
        max_residual_rms_m: Some(SPP_MAX_RESIDUAL_RMS_M),
        ..SppConfig::default()
    };
    let mut driver = chiro_estimator::driver::Driver::new(driver_config(&spp_cfg, *sim.enu().origin()))
        .map_err(|e| anyhow::anyhow!("estimator driver config: {e}"))?;
    let mut estimates: Vec<chiro_estimator::driver::Estimate> = Vec::new();
    let mut driver_refused = 0usize;
    let mut driver_first_init_reason: Option<String> = None;
    let (mut frames_at_estimate, mut frames_at_truth) = (0usize, 0usize);
    let mut camera_errors_m: Vec<f64> = Vec::new();
    let mut camera_rot_errors_rad: Vec<f64> = Vec::new();
    let body_from_camera = chiro_sim::body_from_camera();
    // The map's estimator: visual–inertial odometry (camera frames as rendered, colour + measured
    // depth, and the IMU, on the stamp time scale) in `chiro_estimator::driver`'s Vio mode, as
    // `chiro run`'s `vio` mode; the GNSS–VI alignment takes it into the world ENU frame.
    let vio = chiro_estimator::vio::Vio::with_camera(vio_config(&sim), camera)
        .map_err(|e| anyhow::anyhow!("VIO config: {e}"))?;
    let mut vio_driver = chiro_estimator::driver::Driver::with_vio(
        chiro_estimator::driver::DriverConfig {
            mode: chiro_estimator::driver::DriverMode::Vio,
            ..driver_config(&spp_cfg, *sim.enu().origin())
        },
        vio,
    )
    .map_err(|e| anyhow::anyhow!("VIO driver config: {e}"))?;
    let mut first_alignment_stamp: Option<Stamp> = None;
    let mut vio_rows: Vec<VioRow> = Vec::new();
    let mut vio_refused = 0usize;
    let mut frames_without_estimate: BTreeMap<&'static str, usize> = BTreeMap::new();
    let mut frames_by_vio_status: BTreeMap<&'static str, usize> = BTreeMap::new();
    // (map-frame camera position, true camera position) of each frame fused at an estimate.
    let mut map_camera_pairs: Vec<(Vector3<f64>, Vector3<f64>)> = Vec::new();

    // ---- 2. the TSDF ----
    let tsdf_cfg =
        TsdfConfig { voxel_size_m: args.voxel_size_m, truncation_m: 3.0 * args.voxel_size_m, ..TsdfConfig::default() };
    tsdf_cfg.validate().context("TSDF parameters")?;
    let mut map = VolumetricMap::with_semantics(tsdf_cfg.clone(), label_map.clone()).context("creating the map")?;
    let mut integrator = MergedIntegrator::new(tsdf_cfg.clone());
    // The reference map at the true poses (geometry only), scored beside the estimated-pose map.
    let mut ref_map = if args.map_poses == MapPoses::Truth {
        None
    } else {
        Some(VolumetricMap::new(tsdf_cfg.clone()).context("creating the true-pose reference map")?)
    };
    times.setup = t0.elapsed();

    let bar = indicatif::ProgressBar::new(n_frames);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} frames {msg} [{elapsed} < {eta}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let mut probs: Vec<f32> = Vec::new();
    let (mut frames_ok, mut frames_skipped) = (0usize, 0usize);
    let mut pixels_integrated = 0usize;
    let mut instance_pixels: HashMap<u16, u64> = HashMap::new();
    let mut epochs: Vec<(ObservationEpoch, Stamp, Vector3<f64>, bool)> = Vec::new();
    let mut truth_rows: Vec<(Stamp, Vector3<f64>, UnitQuaternion<f64>)> = Vec::new();
    let mut truth_xyz: Vec<(f64, Vector3<f64>)> = Vec::new();
    let mut rooms_visited: BTreeSet<u32> = BTreeSet::new();
    let (mut truth_ticks, mut ticks_indoors) = (0usize, 0usize);
    let mut imu: Vec<(f64, Vector3<f64>, Vector3<f64>)> = Vec::new();
    let mut initial_state: Option<(f64, UnitQuaternion<f64>, Vector3<f64>)> = None;
    let gps_s = |stamp: Stamp| GpsTime::from_stamp(stamp).map(|g| g.secs_since_epoch());
    let mut last_stamp = sim.start_stamp();
    let mcap_path = args.output.join("demo.mcap");
    let labels_dir = args.output.join("labels");
    std::fs::create_dir_all(&labels_dir).with_context(|| format!("creating {}", labels_dir.display()))?;
    let mut log = demo_log::DemoLog::create(&mcap_path, &sim)?;
    let mut samples = sim.samples();
    loop {
        let t_render = Instant::now();
        let Some(sample) = samples.next() else { break };
        times.render += t_render.elapsed();
        let t_log = Instant::now();
        log.input(&sample)?;
        times.log += t_log.elapsed();
        last_stamp = sample.stamp();
        match sample {
            SimSample::Truth(t) => {
                let p = t.body.position;
                if initial_state.is_none() {
                    initial_state = gps_s(t.stamp).map(|s| (s, t.body.world_from_body, t.body.velocity));
                }
                if truth_ticks % TRUTH_DECIMATION == 0 {
                    truth_xyz.push((t.stamp.secs_since(sim.start_stamp()), p));
                    truth_rows.push((t.stamp, p, t.body.world_from_body));
                }
                truth_ticks += 1;
                if sim.scene().is_inside(&p) {
                    ticks_indoors += 1;
                }
                if let Some(r) = sim.scene().room_at(&p) {
                    rooms_visited.insert(r.id);
                }
            }
            SimSample::Imu(i) => {
                let t_vio = Instant::now();
                if vio_driver.push_imu(i.stamp.as_secs_f64(), i.accel.0, i.gyro.0).is_err() {
                    vio_refused += 1;
                }
                times.vio += t_vio.elapsed();
                // The GNSS epochs the IMU has reached: SPP fixes into the GNSS–VI alignment.
                let t_align = Instant::now();
                if vio_driver.poll(&store).is_err() {
                    vio_refused += 1;
                }
                if first_alignment_stamp.is_none() && vio_driver.world().is_some() {
                    first_alignment_stamp = Some(i.stamp);
                }
                times.align += t_align.elapsed();
                if let Some(s) = gps_s(i.stamp) {
                    imu.push((s, i.accel.0, i.gyro.0));
                    let t_est = Instant::now();
                    if driver.push_imu(s, i.accel.0, i.gyro.0).is_err() {
                        driver_refused += 1;
                    }
                    match driver.poll(&store) {
                        Ok(e) => estimates.extend(e),
                        Err(_) => driver_refused += 1,
                    }
                    if let chiro_estimator::driver::Status::Initializing(why) = driver.status()
                        && driver_first_init_reason.is_none()
                        && why.contains("window::init")
                    {
                        driver_first_init_reason = Some(why.clone());
                    }
                    times.ldmf += t_est.elapsed();
                }
            }
            SimSample::Gnss(g) => {
                let truth_enu = sim.enu().to_enu(&g.receiver_ecef);
                let indoors = sim.scene().is_inside(&truth_enu);
                if vio_driver.push_epoch(&g.observations).is_err() {
                    vio_refused += 1;
                }
                if driver.push_epoch(&g.observations).is_err() {
                    driver_refused += 1;
                }
                epochs.push((g.observations, g.stamp, truth_enu, indoors));
            }
            SimSample::Camera(frame) => {
                bar.inc(1);
                // The VIO first (this frame may become a keyframe), then the frame's pose from it.
                let t_vio = Instant::now();
                let frame_s = frame.stamp.as_secs_f64();
                let depth_bytes = frame.depth_mm_bytes();
                let pushed = match (frame.rgb_view(), frame.depth_view(&depth_bytes)) {
                    (Ok(rgb), Ok(depth)) => vio_driver
                        .push_frame(frame.stamp, &rgb, Some(chiro_estimator::vision::DepthInput::Mm(depth)))
                        .map_err(|e| e.to_string()),
                    (Err(e), _) | (_, Err(e)) => Err(e.to_string()),
                };
                // `world_from_body` in the VIO's odometry frame now (the keyframe's state on a
                // keyframe), propagated once for the keyframe row, the map and the scores.
                let odom_body = vio_driver.vio().and_then(|v| v.predict(frame_s)).map(|x| nav_iso(&x));
                match pushed {
                    Ok(Some(e)) => {
                        let truth = sim.trajectory().state(frame_s - sim.start_stamp().as_secs_f64()).position;
                        // In the world frame once the alignment has a fit, else the VIO's own.
                        let in_world = vio_driver.world().is_some();
                        vio_rows.push(VioRow {
                            stamp: frame.stamp,
                            odom: odom_body,
                            world: in_world.then_some((e.position_m, e.orientation)),
                            truth_m: truth,
                            indoors: sim.scene().is_inside(&truth),
                            status: e.status.name(),
                        });
                    }
                    Ok(None) => {}
                    Err(_) => vio_refused += 1,
                }
                let vio_status = vio_driver.status().name();
                // The map's pose in `--map-poses estimate`: the VIO's, in its odometry frame (the
                // map is built there and taken into the world once, at the end, with the final
                // `world_from_odom`: one rigid motion for the whole map, as a `world → odom`
                // transform would in ROS).
                let odom_camera = odom_body.map(|x| x * body_from_camera);
                // The same pose in the world by the GNSS–VI alignment current now (scored only).
                let world_camera = odom_camera.zip(vio_driver.world_from_odom()).map(|(c, w)| w * c);
                times.vio += t_vio.elapsed();
                if let Some(e) = &world_camera {
                    camera_errors_m.push((e.translation.vector - frame.world_from_camera.translation.vector).norm());
                    camera_rot_errors_rad.push(e.rotation.angle_to(&frame.world_from_camera.rotation));
                }
                // Only a healthy VIO's poses go into the map: a degraded one (reinitializing on the
                // IMU alone, or too few tracked features) can drift by metres in seconds.
                let odom_camera = match vio_driver.status() {
                    chiro_estimator::driver::Status::Ok => odom_camera.ok_or(FRAME_VIO_NOT_RUNNING),
                    _ if odom_camera.is_none() => Err(FRAME_VIO_NOT_RUNNING),
                    _ => Err("VIO degraded (its pose is not trusted for the map)"),
                };
                let world_from_camera = match (args.map_poses, odom_camera) {
                    (MapPoses::Truth, _) => {
                        frames_at_truth += 1;
                        Some(frame.world_from_camera)
                    }
                    (MapPoses::Estimate, Ok(e)) => {
                        frames_at_estimate += 1;
                        *frames_by_vio_status.entry(vio_status).or_default() += 1;
                        map_camera_pairs.push((e.translation.vector, frame.world_from_camera.translation.vector));
                        Some(e)
                    }
                    (MapPoses::Estimate, Err(why)) => {
                        // Not fused (still in the true-pose reference map and the label scores).
                        *frames_without_estimate.entry(why).or_default() += 1;
                        None
                    }
                };
                for &i in &frame.instances {
                    if i != 0 {
                        *instance_pixels.entry(i).or_default() += 1;
                    }
                }
                let plane = frame.labels.len();
                if let Some(seg) = segmenter.as_mut() {
                    // BatNet's softmax, planar C×H×W at the camera's size.
                    let t_seg = Instant::now();
                    let out = frame
                        .rgb_view()
                        .context("frame RGB")
                        .and_then(|rgb| Ok(seg.segment_at_image_size(&rgb)?))
                        .with_context(|| format!("segmenting frame {}", frame.index))?;
                    times.segment += t_seg.elapsed();
                    let t_log = Instant::now();
                    log.labels(frame.stamp, frame.width, frame.height, out.labels())?;
                    write_label_png(&labels_dir, frame.index, frame.width, frame.height, out.labels())?;
                    times.log += t_log.elapsed();
                    for (&t, &p) in frame.labels.iter().zip(out.labels()) {
                        if let Some(c) = confusion.get_mut(usize::from(t)).and_then(|r| r.get_mut(usize::from(p))) {
                            *c += 1;
                        }
                    }
                    probs.clear();
                    probs.extend_from_slice(out.probability_data());
                } else {
                    log.labels(frame.stamp, frame.width, frame.height, &frame.labels)?;
                    write_label_png(&labels_dir, frame.index, frame.width, frame.height, &frame.labels)?;
                    // One-hot-ish probabilities from the true labels, planar C×H×W.
                    let rest = if classes > 1 { (1.0 - TRUE_CLASS_PROBABILITY) / (classes - 1) as f32 } else { 0.0 };
                    probs.clear();
                    probs.resize(classes * plane, rest);
                    for (px, &label) in frame.labels.iter().enumerate() {
                        if let Some(p) = probs.get_mut(usize::from(label) * plane + px) {
                            *p = TRUE_CLASS_PROBABILITY;
                        }
                    }
                }
                let t_int = Instant::now();
                if let Some(rm) = ref_map.as_mut()
                    && let Ok(depth) = frame.depth_view(&depth_bytes)
                {
                    let df = DepthFrame {
                        depth: Depth::Mm(depth),
                        color: None,
                        camera,
                        world_from_camera: Transform::new(frame.world_from_camera),
                        stamp: frame.stamp,
                    };
                    let _ = integrator.integrate(rm, &df, None);
                }
                let outcome = world_from_camera.map(|world_from_camera| -> anyhow::Result<usize> {
                    let df = DepthFrame {
                        depth: Depth::Mm(frame.depth_view(&depth_bytes)?),
                        color: Some(frame.rgb_view()?),
                        camera,
                        world_from_camera: Transform::new(world_from_camera),
                        stamp: frame.stamp,
                    };
                    let pv = ProbabilityView::new(classes, frame.width, frame.height, &probs)?;
                    let stats = integrator.integrate(&mut map, &df, Some(&pv))?;
                    Ok(stats.pixels_integrated)
                });
                times.integrate += t_int.elapsed();
                match outcome {
                    None => {}
                    Some(Ok(n)) => {
                        frames_ok += 1;
                        pixels_integrated += n;
                    }
                    Some(Err(e)) => {
                        frames_skipped += 1;
                        bar.println(format!("skipped frame {}: {e:#}", frame.index));
                    }
                }
                bar.set_message(format!("{} blocks", map.tsdf().block_count()));
            }
        }
    }
    bar.finish_and_clear();
    if frames_ok == 0 {
        let without: Vec<String> = frames_without_estimate.iter().map(|(k, n)| format!("{k}: {n}")).collect();
        bail!(
            "none of the {n_frames} simulated frames could be fused ({}); `--map-poses truth` fuses them at the \
             simulator's poses",
            if without.is_empty() { "integration failed".to_owned() } else { without.join(", ") }
        );
    }

    // ---- mesh ----
    let t_mesh = Instant::now();
    let mut mesher = Mesher::default();
    mesher.update(map.tsdf(), map.semantic());
    // The map's frame in the world: the world itself at true poses; the VIO's odometry frame at
    // estimated ones, taken into the world by the GNSS–VI alignment's final `world_from_odom`
    // (None if it never fitted: the outputs then stay in the odometry frame).
    let world_from_map: Option<nalgebra::Isometry3<f64>> = match args.map_poses {
        MapPoses::Truth => Some(nalgebra::Isometry3::identity()),
        MapPoses::Estimate => vio_driver.world_from_odom(),
    };
    let map_mesh = mesher.combined();
    let mesh = match &world_from_map {
        Some(w) if args.map_poses == MapPoses::Estimate => moved_mesh(&map_mesh, w),
        _ => map_mesh.clone(),
    };
    times.mesh = t_mesh.elapsed();

    // Mesh accuracy: distance of the vertices to the true (static box) surfaces, in the world
    // frame the system put the map in (none without a GNSS–VI alignment).
    let t_acc = Instant::now();
    let score = world_from_map.is_some().then(|| score_mesh(&mesh, &sim.scene().boxes, args.voxel_size_m));
    // At estimated poses also: the map after the SE(3) fit of its fused camera positions to the
    // true ones (an oracle the system does not have): the map's own consistency, without the
    // GNSS anchor's error.
    let (fit_est, fit_truth): (Vec<_>, Vec<_>) = map_camera_pairs.iter().copied().unzip();
    let truth_from_map_fit = chiro_estimator::align::umeyama_se3(&fit_est, &fit_truth).map(|(r, t)| {
        let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
        nalgebra::Isometry3::from_parts(nalgebra::Translation3::from(t), q)
    });
    let fit_score = truth_from_map_fit
        .as_ref()
        .map(|f| score_mesh(&moved_mesh(&map_mesh, f), &sim.scene().boxes, args.voxel_size_m));
    let stride = score.as_ref().map_or(1, |s| s.stride);
    let (label_checked, label_correct) = score.as_ref().map_or((0, 0), |s| (s.label_checked, s.label_correct));
    let mesh_label_accuracy = (label_checked > 0).then(|| label_correct as f64 / label_checked as f64);
    let (seg_miou, seg_pixel_acc) = miou(&confusion);
    let mesh_mean_m = score.as_ref().and_then(MeshScore::mean);
    let mesh_median_m = score.as_ref().and_then(MeshScore::median);
    let mesh_p90_m = score.as_ref().and_then(MeshScore::p90);
    let scored_vertices = score.as_ref().map_or(0, |s| s.dists.len());
    let labelled = mesh.labels.iter().filter(|l| l.is_some()).count();
    // The same figures for the map fused at the true poses (when the main map used estimates).
    // (None when every frame was fused at the truth: the main map is then the reference.)
    let ref_figures = ref_map.as_ref().filter(|_| frames_at_estimate > 0).map(|rm| {
        let mut m = Mesher::default();
        m.update(rm.tsdf(), None);
        let ref_mesh = m.combined();
        let sc = score_mesh(&ref_mesh, &sim.scene().boxes, args.voxel_size_m);
        (ref_mesh.triangles.len(), sc.median(), sc.p90(), sc.within_pct(args.voxel_size_m))
    });
    times.accuracy = t_acc.elapsed();

    // ---- 3. GNSS single-point positioning ----
    let t_spp = Instant::now();
    let obs: Vec<ObservationEpoch> = epochs.iter().map(|e| e.0.clone()).collect();
    let solutions = solve_all(&obs, &store, &spp_cfg);
    let spp_rows: Vec<SppRow> = epochs
        .iter()
        .zip(&solutions)
        .map(|((o, stamp, truth, indoors), sol)| SppRow {
            stamp: *stamp,
            indoors: *indoors,
            tracked: o.observations.len(),
            fix: sol.as_ref().ok().map(|s| {
                let enu = sim.enu().to_enu(&s.position_ecef);
                (enu, enu - truth)
            }),
        })
        .collect();
    times.spp = t_spp.elapsed();
    let solved: Vec<&SppRow> = spp_rows.iter().filter(|r| r.fix.is_some()).collect();
    let err = |r: &&SppRow| r.fix.map_or(Vector3::zeros(), |f| f.1);
    let spp_h_rms = rms(solved.iter().map(|r| err(r).xy().norm()));
    let spp_3d_rms = rms(solved.iter().map(|r| err(r).norm()));
    let spp_v_rms = rms(solved.iter().map(|r| err(r).z));
    let out_total = spp_rows.iter().filter(|r| !r.indoors).count();
    let in_total = spp_rows.len() - out_total;
    let out_solved = solved.iter().filter(|r| !r.indoors).count();
    let in_solved = solved.len() - out_solved;
    let spp_out_3d = rms(solved.iter().filter(|r| !r.indoors).map(|r| err(r).norm()));
    let spp_in_3d = rms(solved.iter().filter(|r| r.indoors).map(|r| err(r).norm()));
    let mean_tracked = |indoors: bool| {
        let v: Vec<usize> = spp_rows.iter().filter(|r| r.indoors == indoors).map(|r| r.tracked).collect();
        (!v.is_empty()).then(|| v.iter().sum::<usize>() as f64 / v.len() as f64)
    };
    let mut spp_errors: BTreeMap<String, usize> = BTreeMap::new();
    for e in solutions.iter().filter_map(|s| s.as_ref().err()) {
        let text = e.to_string();
        let key = text.split(':').next().unwrap_or(&text).to_owned();
        *spp_errors.entry(key).or_default() += 1;
    }

    // ---- 3b. the LDMF window (IMU + raw GNSS, tightly coupled) ----
    let t_ldmf = Instant::now();
    let initial = initial_state.context("the simulation produced no truth state")?;
    let epoch_of =
        |t: f64| epochs.iter().position(|e| e.0.time.is_some_and(|g| (g.secs_since_epoch() - t).abs() < 1e-3));
    let ldmf = if estimates.is_empty() {
        // The driver's init never accepted ψ on this flight: the demo's own loop from the stated prior.
        let mut run = run_ldmf(&epochs, &store, &imu, initial, sim.enu(), &spp_cfg)?;
        run.init_note = format!(
            "**fallback**: `chiro_estimator::driver` never initialized ({}), so no frame was fused at an estimated \
             pose; the demo's own window loop ran afterwards: {}",
            driver.status().reason(),
            run.init_note
        );
        run
    } else {
        let poses: Vec<(usize, Vector3<f64>, UnitQuaternion<f64>)> =
            estimates.iter().filter_map(|e| epoch_of(e.time_s).map(|k| (k, e.position_m, e.orientation))).collect();
        let first = poses.first().map_or(0, |p| p.0);
        let refusals = driver_first_init_reason
            .as_deref()
            .map_or_else(String::new, |r| format!("; before that it reported `{r}`"));
        LdmfRun {
            init_note: format!(
                "`chiro_estimator::driver` (the `chiro run` estimator stage's code) in lock-step with the log: \
                 `window::init` succeeded with the ENU anchor at epoch {first}, the buffered epochs were replayed{refusals}"
            ),
            keyframes_gnss: estimates.iter().filter(|e| e.gnss_measurements > 0).count(),
            keyframes_imu_only: estimates.iter().filter(|e| e.gnss_measurements == 0).count(),
            outliers_rejected: driver.window().map_or(0, |w| w.stats().outliers_rejected),
            yaw_final_rad: driver.window().map_or(0.0, |w| w.yaw()),
            poses,
        }
    };
    times.ldmf += t_ldmf.elapsed();
    let ldmf_err = |indoors: Option<bool>| {
        rms(ldmf
            .poses
            .iter()
            .filter_map(|(k, p, _)| epochs.get(*k).map(|e| (p - e.2, e.3)))
            .filter(|(_, ind)| indoors.is_none_or(|want| *ind == want))
            .map(|(e, _)| e.norm()))
    };
    for (k, p, q) in &ldmf.poses {
        if let Some(e) = epochs.get(*k) {
            log.pose(LDMF_POSE_TOPIC, "world", e.1, p, q)?;
        }
    }
    let ldmf_3d = ldmf_err(None);
    let ldmf_out_3d = ldmf_err(Some(false));
    let ldmf_in_3d = ldmf_err(Some(true));
    let ldmf_max_in = ldmf
        .poses
        .iter()
        .filter_map(|(k, p, _)| epochs.get(*k).filter(|e| e.3).map(|e| (p - e.2).norm()))
        .fold(None, |m: Option<f64>, v| Some(m.map_or(v, |m| m.max(v))));
    // Side by side on the same epochs: those SPP solved (outdoors) that the window estimated.
    let (mut same_ldmf, mut same_spp) = (Vec::new(), Vec::new());
    for (k, p, _) in &ldmf.poses {
        if let (Some(row), Some(e)) = (spp_rows.get(*k), epochs.get(*k))
            && let Some((_, spp_err)) = row.fix
            && !row.indoors
        {
            same_ldmf.push((p - e.2).norm());
            same_spp.push(spp_err.norm());
        }
    }
    let ldmf_same_out = rms(same_ldmf.iter().copied());
    let spp_same_out = rms(same_spp.iter().copied());

    // ---- 3c. the VIO's trajectory against the truth ----
    // World ATE, no alignment: the keyframes made once the GNSS–VI alignment existed, each put
    // into the world with the fit current at its time (as the map used them).
    let vio_world_err = |indoors: Option<bool>| {
        rms(vio_rows
            .iter()
            .filter(|r| indoors.is_none_or(|want| r.indoors == want))
            .filter_map(|r| r.world.map(|(p, _)| (p - r.truth_m).norm())))
    };
    let vio_world_rows = vio_rows.iter().filter(|r| r.world.is_some()).count();
    let vio_ate_world = vio_world_err(None);
    let vio_ate_world_out = vio_world_err(Some(false));
    let vio_ate_world_in = vio_world_err(Some(true));
    // Every keyframe in the VIO's odometry frame (yaw and origin arbitrary): the ATE after an
    // SE(3) alignment to the truth, the VIO's own drift.
    let vio_odom_pairs: Vec<(Vector3<f64>, Vector3<f64>)> =
        vio_rows.iter().filter_map(|r| r.odom.map(|x| (x.translation.vector, r.truth_m))).collect();
    let vio_ate_se3 = ate_se3_m(&vio_odom_pairs);
    // Every keyframe taken into the world with the final `world_from_odom` (as the map at
    // estimated poses is): no alignment to the truth.
    let world_from_odom_final = vio_driver.world_from_odom();
    // (In the odometry frame if the alignment never fitted: `vio_frame` says which.)
    let vio_frame = if world_from_odom_final.is_some() { "world" } else { "odom" };
    let vio_final: Vec<(Stamp, nalgebra::Isometry3<f64>)> =
        vio_rows.iter().filter_map(|r| r.odom.map(|x| (r.stamp, world_from_odom_final.map_or(x, |w| w * x)))).collect();
    let vio_ate_world_final = rms(vio_rows
        .iter()
        .filter_map(|r| Some((world_from_odom_final? * r.odom?).translation.vector - r.truth_m))
        .map(|e| e.norm()));
    // `/chiro/pose` (and `/tf`) in the log: the map's estimator, the VIO, in the world by the final
    // fit (in its odometry frame if the alignment never fitted).
    for (t, x) in &vio_final {
        log.pose(chiro_runtime::import::topics::POSE, vio_frame, *t, &x.translation.vector, &x.rotation)?;
    }
    let mut vio_status_counts: BTreeMap<&'static str, usize> = BTreeMap::new();
    for r in &vio_rows {
        *vio_status_counts.entry(r.status).or_default() += 1;
    }
    let vio_counters = vio_driver.vio().map(|v| v.counters()).unwrap_or_default();
    let alignment = vio_driver.gnss_alignment().copied();
    let gnss_counters = vio_driver.vio_gnss_counters().unwrap_or_default();

    // ---- 4. the scene graph ----
    let t_esdf = Instant::now();
    let blocks = map.tsdf().sorted_indices();
    let bs = tsdf_cfg.block_size_m();
    let (mut lo, mut hi) =
        (Point3::from(Vector3::repeat(f64::INFINITY)), Point3::from(Vector3::repeat(f64::NEG_INFINITY)));
    for b in &blocks {
        let o = b.origin(bs);
        lo = lo.inf(&o);
        hi = hi.sup(&(o + Vector3::repeat(bs)));
    }
    let center = nalgebra::center(&lo, &hi);
    let radius = ((hi - lo).norm() / 2.0).min(MAX_ESDF_RADIUS_M);
    let mut esdf = Esdf::new(EsdfConfig::default(), tsdf_cfg.voxel_size_m);
    let esdf_blocks = if blocks.is_empty() { 0 } else { esdf.update(map.tsdf(), &center, radius) };
    times.esdf = t_esdf.elapsed();
    let t_hsg = Instant::now();
    let mut graph = SceneGraph::new();
    // The flight sees the floor only at grazing angles (its camera looks ahead): the default 2 m² of
    // floor surface per story is lowered to what it observes.
    let builder_cfg = BuilderConfig { min_floor_area_m2: MIN_FLOOR_AREA_M2, ..BuilderConfig::default() };
    let mut builder = Builder::new(builder_cfg).context("scene-graph builder")?;
    let volume = TsdfVolume::new(&map, &esdf);
    let mut surface_roles: BTreeMap<String, usize> = BTreeMap::new();
    volume.occupied(&mut |o| *surface_roles.entry(o.role.as_str().to_owned()).or_default() += 1);
    let hsg_stats = builder.update(&mut graph, &volume, last_stamp).context("building the scene graph")?;
    // Built in the map's frame; into the world with the mesh (a yaw and a translation).
    if args.map_poses == MapPoses::Estimate
        && let Some(w) = &world_from_map
    {
        graph.move_by_yaw(yaw_of(&w.rotation), &w.translation.vector).context("moving the scene graph")?;
    }
    times.hsg = t_hsg.elapsed();
    let truth = &sim.scene().truth;
    let found_rooms: Vec<_> = graph.layer_vertices(LayerId::ROOMS).map(|v| v.attributes.common().position).collect();
    let matched_rooms: BTreeSet<u32> =
        found_rooms.iter().filter_map(|p| sim.scene().room_at(&p.coords).map(|r| r.id)).collect();
    // At estimated poses, also with the map taken to the truth by the oracle fit (the graph's
    // structure without the GNSS anchor's metre, which puts room centres below their floors).
    let matched_rooms_fit: Option<BTreeSet<u32>> = match (args.map_poses, &world_from_map, &truth_from_map_fit) {
        (MapPoses::Estimate, Some(w), Some(f)) => Some(
            found_rooms
                .iter()
                .filter_map(|p| sim.scene().room_at(&(f * w.inverse() * p).coords).map(|r| r.id))
                .collect(),
        ),
        _ => None,
    };
    let found_stories: Vec<f64> = graph
        .layer_vertices(LayerId::STORIES)
        .filter_map(|v| match v.attributes {
            chiro_hsg::Attributes::Story { floor_z_m, .. } => Some(floor_z_m),
            _ => None,
        })
        .collect();
    let stories_visited: BTreeSet<u32> =
        rooms_visited.iter().filter_map(|id| truth.rooms.iter().find(|r| r.id == *id).map(|r| r.story)).collect();
    let seen_entities: Vec<_> = truth
        .entities
        .iter()
        .filter(|e| {
            u16::try_from(e.instance).ok().and_then(|i| instance_pixels.get(&i)).is_some_and(|&n| n >= MIN_SEEN_PIXELS)
        })
        .collect();
    let mut found_by_class: BTreeMap<String, usize> = BTreeMap::new();
    for v in graph.layer_vertices(LayerId::ENTITIES) {
        let c = v.attributes.common();
        if c.role.is_some_and(|r| r.is_time_varying()) {
            continue;
        }
        let name = c
            .class
            .parse::<u8>()
            .ok()
            .and_then(chiro_sim::Class::from_id)
            .map_or_else(|| format!("unlabelled ({})", c.class), |k| k.name().to_owned());
        *found_by_class.entry(name).or_default() += 1;
    }
    let mut seen_by_class: BTreeMap<String, usize> = BTreeMap::new();
    for e in &seen_entities {
        *seen_by_class.entry(e.class.name().to_owned()).or_default() += 1;
    }

    // ---- files ----
    let t_write = Instant::now();
    let out = &args.output;
    let mesh_path = out.join("mesh.ply");
    chiro_tsdf::write_ply(create(&mesh_path)?, &mesh, PlyFormat::BinaryLittleEndian, true)
        .with_context(|| format!("writing {}", mesh_path.display()))?;
    let mut sem_mesh = mesh.clone();
    for (c, l) in sem_mesh.colors.iter_mut().zip(&mesh.labels) {
        *c = l.and_then(|l| chiro_sim::Class::from_id(l.0)).map_or([128, 128, 128], |k| k.color());
    }
    let sem_path = out.join("mesh_labels.ply");
    chiro_tsdf::write_ply(create(&sem_path)?, &sem_mesh, PlyFormat::BinaryLittleEndian, true)
        .with_context(|| format!("writing {}", sem_path.display()))?;
    let truth_mesh_path = out.join("truth_mesh.ply");
    sim.scene()
        .write_ply(create(&truth_mesh_path)?)
        .with_context(|| format!("writing {}", truth_mesh_path.display()))?;
    let spp_path = out.join("spp.tum");
    write_tum(
        &spp_path,
        "GPS L1 single-point fixes in the world ENU frame (no attitude: identity)",
        spp_rows.iter().filter_map(|r| r.fix.map(|(p, _)| (r.stamp, p, UnitQuaternion::identity()))),
    )?;
    let ldmf_path = out.join("ldmf.tum");
    write_tum(
        &ldmf_path,
        "LDMF sliding-window keyframes (IMU + raw GNSS), world ENU, world_from_body",
        ldmf.poses.iter().filter_map(|(k, p, q)| epochs.get(*k).map(|e| (e.1, *p, *q))),
    )?;
    let vio_path = out.join("vio.tum");
    write_tum(
        &vio_path,
        &format!(
            "VIO keyframes (camera + IMU), {}, world_from_body",
            if world_from_odom_final.is_some() {
                "in the world ENU frame by the GNSS-VI alignment's final world_from_odom"
            } else {
                "in the VIO's odometry frame (the GNSS-VI alignment never fitted)"
            }
        ),
        vio_final.iter().map(|(t, x)| (*t, x.translation.vector, x.rotation)),
    )?;
    let truth_path = out.join("truth.tum");
    write_tum(
        &truth_path,
        &format!("true body trajectory (world ENU, world_from_body), every {TRUTH_DECIMATION} IMU ticks"),
        truth_rows.iter().copied(),
    )?;
    let hsg_path = out.join("scene_graph.json");
    chiro_hsg::io::write_file(&graph, &hsg_path, chiro_hsg::io::Format::Chiro)
        .with_context(|| format!("writing {}", hsg_path.display()))?;
    // Pictures: the semantic mesh from above with the room graph over it, and the trajectories.
    let plan_path = out.join("plan.png");
    let (plan, plan_stats) = crate::render::plan_view(
        crate::render::MeshRef {
            positions: &sem_mesh.positions,
            colors: &sem_mesh.colors,
            triangles: &sem_mesh.triangles,
        },
        &graph,
        PLAN_PANEL_PX,
    );
    plan.save(&plan_path).with_context(|| format!("writing {}", plan_path.display()))?;
    let start = sim.start_stamp();
    let traj_path = out.join("trajectory.png");
    let series = [
        crate::render::Series {
            name: "truth".into(),
            color: [30, 30, 30],
            style: crate::render::Style::Line,
            points: truth_xyz.clone(),
        },
        crate::render::Series {
            name: "GPS SPP".into(),
            color: [240, 140, 0],
            style: crate::render::Style::Dots,
            points: spp_rows.iter().filter_map(|r| r.fix.map(|f| (r.stamp.secs_since(start), f.0))).collect(),
        },
        crate::render::Series {
            name: "LDMF window".into(),
            color: [0, 90, 220],
            style: crate::render::Style::Line,
            points: ldmf
                .poses
                .iter()
                .filter_map(|(k, p, _)| epochs.get(*k).map(|e| (e.1.secs_since(start), *p)))
                .collect(),
        },
        crate::render::Series {
            name: "VIO + GNSS alignment".into(),
            color: [0, 160, 60],
            style: crate::render::Style::Line,
            points: if world_from_odom_final.is_some() {
                vio_final.iter().map(|(t, x)| (t.secs_since(start), x.translation.vector)).collect()
            } else {
                Vec::new()
            },
        },
    ];
    crate::render::trajectory_view(&series, TRAJECTORY_PX)
        .save(&traj_path)
        .with_context(|| format!("writing {}", traj_path.display()))?;
    let scene_path = out.join("scene_truth.json");
    std::fs::write(&scene_path, sim.scene().to_json()).with_context(|| format!("writing {}", scene_path.display()))?;
    times.write = t_write.elapsed();

    // ---- report ----
    let total_s = t_total.elapsed().as_secs_f64();
    let frame_s = (times.render + times.segment + times.integrate).as_secs_f64();
    // Every frame rendered and labelled counts, fused or not.
    let frames_processed = frames_ok + frames_skipped + frames_without_estimate.values().sum::<usize>();
    let fps = if frame_s > 0.0 { frames_processed as f64 / frame_s } else { 0.0 };
    let mut r = String::new();
    let _ = writeln!(r, "# chiro demo report\n");
    let _ = writeln!(
        r,
        "Scenario `outdoor-to-indoor`, seed {}, {:.1} s flight, {}x{} camera at 10 Hz, {} frames, {} GNSS epochs, \
         voxel {:.3} m. Built by `chiro demo` {}.\n",
        args.seed,
        args.duration_s,
        width,
        height,
        n_frames,
        n_epochs,
        args.voxel_size_m,
        env!("CARGO_PKG_VERSION")
    );
    let labels_line = match &segmenter {
        Some(seg) => format!(
            "**chiro-segnet** labelled every frame with BatNet `{}` through ONNX Runtime (CPU): its softmax \
             probabilities are what the map fuses (the simulator's labels only score it).",
            seg.model_path().display()
        ),
        None => format!(
            "**The simulator's true labels** (`--true-labels`): probability {TRUE_CLASS_PROBABILITY} on the true \
             class of each pixel, the rest spread over the others; no network ran."
        ),
    };
    let skipped_no_estimate: usize = frames_without_estimate.values().sum();
    let pose_line = match args.map_poses {
        MapPoses::Truth => "the simulator's **true** `world_from_camera` (`--map-poses truth`)".to_owned(),
        MapPoses::Estimate => format!(
            "the **estimated** camera pose (`--map-poses estimate`: the VIO of step 4 in its odometry frame, in \
             lock-step: {frames_at_estimate} frames; {skipped_no_estimate} frames without such a pose not fused; the \
             map then moved into the world ENU frame by the GNSS–VI alignment's final `world_from_odom`)"
        ),
    };
    let _ = writeln!(r, "## What ran\n");
    let _ = writeln!(
        r,
        "1. **chiro-sim** rendered the flight (RGB, measured depth with noise and dropouts, labels, instances, \
         IMU at 200 Hz, GPS L1 epochs at 1 Hz from the embedded broadcast ephemerides).\n\
         2. {labels_line}\n\
         3. **chiro-tsdf** fused measured depth + color of every frame at {pose_line} with the class \
         probabilities of step 2, then marching cubes.\n\
         4. **chiro-estimator** single-point positioning (pseudorange least squares, Klobuchar + troposphere models) \
         on every simulated epoch, with an ephemeris store built from the same broadcast ephemerides; then the \
         tightly coupled LDMF sliding window (IMU + pseudorange + Doppler) over the whole flight; and the \
         visual–inertial odometry (`chiro_estimator::driver` in Vio mode: the front end on the rendered colour + \
         measured depth, the LDMF window with IMU and inverse-depth visual factors), taken into the world ENU frame by \
         the GNSS–VI alignment (ψ and anchor fitted online from the SPP fixes and Doppler velocities).\n\
         5. **chiro-hsg** `Builder` over `TsdfVolume` (the map's surface voxels with the label map's roles + an ESDF \
         over the whole map), one update at the end of the flight.\n"
    );
    let _ = writeln!(r, "## Figures\n");
    let _ = writeln!(r, "Machine-readable lines are `` `key`: value ``.\n");
    let _ = writeln!(r, "### Segmentation (chiro-segnet) vs the simulator's labels\n");
    if segmenter.is_some() {
        let _ = writeln!(
            r,
            "Every fused frame's BatNet labels against the simulator's label image (mean IoU over the classes \
             present in the truth or predicted; no ignore id).\n"
        );
        let _ = writeln!(r, "- `segmentation_miou_pct`: {}", fmt_opt(seg_miou.map(|v| 100.0 * v), 1));
        let _ = writeln!(r, "- `segmentation_pixel_accuracy_pct`: {}", fmt_opt(seg_pixel_acc.map(|v| 100.0 * v), 1));
        let _ = writeln!(
            r,
            "- `segmentation_ms_per_frame`: {:.1}",
            times.segment.as_secs_f64() * 1e3 / (frames_ok + frames_skipped).max(1) as f64
        );
        let names: Vec<&str> = label_map.classes.iter().map(|c| c.name.as_str()).collect();
        let _ = writeln!(r, "\n| class | IoU % | true pixels |\n|---|---|---|");
        for (c, name) in names.iter().enumerate() {
            let tp = confusion.get(c).and_then(|row| row.get(c)).copied().unwrap_or(0);
            let truth: u64 = confusion.get(c).map_or(0, |row| row.iter().sum());
            let predicted: u64 = confusion.iter().filter_map(|row| row.get(c)).sum();
            let union = truth + predicted - tp;
            if union > 0 {
                let _ = writeln!(r, "| {name} | {:.1} | {truth} |", 100.0 * tp as f64 / union as f64);
            }
        }
        let _ = writeln!(r);
    } else {
        let _ = writeln!(r, "- Not run (`--true-labels`): the map fused the simulator's labels.\n");
    }
    let _ = writeln!(r, "### Reconstruction (chiro-tsdf)\n");
    let _ = writeln!(r, "- `frames_fused`: {frames_ok} ({frames_skipped} skipped)");
    let _ = writeln!(r, "- `pixels_integrated`: {pixels_integrated}");
    let _ = writeln!(r, "- `tsdf_blocks`: {}", map.tsdf().block_count());
    let _ = writeln!(r, "- `map_memory_mib`: {:.1}", map.memory_bytes() as f64 / (1024.0 * 1024.0));
    let _ = writeln!(r, "- `mesh_vertices`: {}", mesh.positions.len());
    let _ = writeln!(r, "- `mesh_triangles`: {}", mesh.triangles.len());
    let _ = writeln!(r, "- `mesh_labelled_vertices`: {labelled}");
    let frame_line = match (args.map_poses, &world_from_map) {
        (MapPoses::Truth, _) => "the world ENU frame (fused at true poses)".to_owned(),
        (MapPoses::Estimate, Some(w)) => format!(
            "the VIO's odometry frame, then moved into the world ENU frame by the GNSS–VI alignment's final \
             `world_from_odom` (yaw {:.4} rad, translation ({:.2}, {:.2}, {:.2}) m; no alignment to the truth)",
            yaw_of(&w.rotation),
            w.translation.x,
            w.translation.y,
            w.translation.z
        ),
        (MapPoses::Estimate, None) => "the VIO's odometry frame: **the GNSS–VI alignment never fitted**, so the map \
             and its files stay there and are not scored in the world"
            .to_owned(),
    };
    let _ = writeln!(r, "- The map was built in {frame_line}.");
    let _ = writeln!(
        r,
        "- Mesh accuracy: unsigned distance of {scored_vertices} mesh vertices (every {stride}th) to the nearest face \
         of the simulator's static boxes (a lower bound where boxes overlap; moving persons are not in the static \
         map):"
    );
    let _ = writeln!(r, "  - `mesh_error_mean_m`: {}", fmt_opt(mesh_mean_m, 4));
    let _ = writeln!(r, "  - `mesh_error_median_m`: {}", fmt_opt(mesh_median_m, 4));
    let _ = writeln!(r, "  - `mesh_error_p90_m`: {}", fmt_opt(mesh_p90_m, 4));
    let _ = writeln!(
        r,
        "  - `mesh_within_voxel_pct`: {}",
        fmt_opt(score.as_ref().map(|s| s.within_pct(args.voxel_size_m)), 1)
    );
    if let Some(fs) = &fit_score {
        let _ = writeln!(
            r,
            "  - The same mesh after the SE(3) fit of its {} fused camera positions to the true ones (an oracle the \
             system lacks; what is left is the VIO's drift, not the GNSS anchor): `mesh_error_median_fit_m`: {}, \
             `mesh_error_p90_fit_m`: {}, `mesh_within_voxel_fit_pct`: {:.1}",
            map_camera_pairs.len(),
            fmt_opt(fs.median(), 4),
            fmt_opt(fs.p90(), 4),
            fs.within_pct(args.voxel_size_m)
        );
    }
    let _ = writeln!(
        r,
        "- `mesh_label_accuracy_pct`: {} ({label_checked} labelled vertices within a voxel of a true face, label = \
         that face's class)",
        fmt_opt(mesh_label_accuracy.map(|v| 100.0 * v), 1)
    );
    let _ = writeln!(
        r,
        "- Camera poses the map was fused at: `frames_at_estimated_pose`: {frames_at_estimate}, \
         `frames_at_true_pose`: {frames_at_truth}, `frames_skipped_no_estimate`: {skipped_no_estimate} ({})",
        match args.map_poses {
            MapPoses::Truth => "`--map-poses truth`: every frame at the simulator's pose",
            MapPoses::Estimate =>
                "`--map-poses estimate`: the VIO's pose at each exposure (`Vio::predict`, the newest keyframe \
                 propagated with the IMU) in its odometry frame, times the simulator's `body_from_camera`; a frame \
                 without one is not fused",
        }
    );
    for (why, n) in &frames_without_estimate {
        let _ = writeln!(r, "  - not fused, {why}: {n}");
    }
    for (status, n) in &frames_by_vio_status {
        let _ = writeln!(r, "  - fused at an estimated pose while the VIO was `{status}`: {n}");
    }
    camera_errors_m.sort_by(f64::total_cmp);
    let _ = writeln!(
        r,
        "  - `camera_position_error_rms_m`: {} (median {}, max {}) over the {} frames with an estimated world pose \
         (fused or not; the GNSS–VI alignment current at each frame)",
        fmt_opt(rms(camera_errors_m.iter().copied()), 3),
        fmt_opt(percentile(&camera_errors_m, 0.5), 3),
        fmt_opt(camera_errors_m.last().copied(), 3),
        camera_errors_m.len()
    );
    let _ = writeln!(
        r,
        "  - `camera_rotation_error_rms_deg`: {}",
        fmt_opt(rms(camera_rot_errors_rad.iter().map(|a| a.to_degrees())), 2)
    );
    if let Some((tris, median, p90, within)) = ref_figures {
        let _ = writeln!(
            r,
            "- The same depth fused at the simulator's **true** poses (reference map, geometry only): \
             `ref_mesh_triangles`: {tris}, `ref_mesh_error_median_m`: {}, `ref_mesh_error_p90_m`: {}, \
             `ref_mesh_within_voxel_pct`: {within:.1}",
            fmt_opt(median, 4),
            fmt_opt(p90, 4)
        );
    }
    let _ = writeln!(r, "\n### GNSS single-point positioning (chiro-estimator)\n");
    let _ = writeln!(r, "- `gnss_epochs`: {}", spp_rows.len());
    let _ = writeln!(r, "- `spp_solved`: {}", solved.len());
    let _ = writeln!(
        r,
        "- `spp_solved_outdoors`: {out_solved} of {out_total} (mean {} satellites tracked)",
        fmt_opt(mean_tracked(false), 1)
    );
    let _ = writeln!(
        r,
        "- `spp_solved_indoors`: {in_solved} of {in_total} (mean {} satellites tracked)",
        fmt_opt(mean_tracked(true), 1)
    );
    let _ = writeln!(r, "- `spp_rms_horizontal_m`: {}", fmt_opt(spp_h_rms, 2));
    let _ = writeln!(r, "- `spp_rms_vertical_m`: {}", fmt_opt(spp_v_rms, 2));
    let _ = writeln!(r, "- `spp_rms_3d_m`: {}", fmt_opt(spp_3d_rms, 2));
    let _ = writeln!(r, "- `spp_rms_3d_outdoors_m`: {}", fmt_opt(spp_out_3d, 2));
    let _ = writeln!(r, "- `spp_rms_3d_indoors_m`: {}", fmt_opt(spp_in_3d, 2));
    if !spp_errors.is_empty() {
        let list: Vec<String> = spp_errors.iter().map(|(k, n)| format!("{k} ({n})")).collect();
        let _ = writeln!(r, "- Unsolved epochs by reason: {}", list.join(", "));
    }
    let _ = writeln!(
        r,
        "- Quality checks: a fix with PDOP above {SPP_MAX_PDOP} or post-fit residual RMS above \
         {SPP_MAX_RESIDUAL_RMS_M} m is refused; `spp_refused_quality`: {}",
        solutions
            .iter()
            .filter(|s| matches!(s, Err(SppError::PdopTooHigh { .. } | SppError::ResidualsTooLarge { .. })))
            .count()
    );
    for (row, e) in spp_rows.iter().zip(&solutions).filter_map(|(row, s)| s.as_ref().err().map(|e| (row, e))) {
        if matches!(e, SppError::PdopTooHigh { .. } | SppError::ResidualsTooLarge { .. }) {
            let _ = writeln!(
                r,
                "  - refused at {} s ({}): {e}",
                tum_time(row.stamp),
                if row.indoors { "indoors" } else { "outdoors" }
            );
        }
    }
    let _ = writeln!(
        r,
        "- Flight time indoors: {:.0} % of the IMU ticks.",
        if truth_ticks == 0 { 0.0 } else { 100.0 * ticks_indoors as f64 / truth_ticks as f64 }
    );
    let _ = writeln!(r, "\n### LDMF sliding window, IMU + raw GNSS (chiro-estimator)\n");
    let _ = writeln!(
        r,
        "Tightly coupled window (pseudorange + Doppler factors per satellite, IMU preintegration between 1 Hz \
         keyframes at the GNSS epochs, IMU-only keyframes where no satellite was tracked, clock random walk, \
         marginalization of the oldest keyframe). Error of each keyframe's body position (at marginalization, or \
         the final window for the last ones) against the simulator's truth.\n"
    );
    let _ = writeln!(r, "- Initialization: {}.", ldmf.init_note);
    let _ = writeln!(r, "- `ldmf_keyframes`: {}", ldmf.poses.len());
    let _ = writeln!(r, "- `ldmf_inputs_refused`: {driver_refused} (IMU readings / epochs the driver refused)");
    let _ = writeln!(r, "- `ldmf_keyframes_gnss`: {}", ldmf.keyframes_gnss);
    let _ = writeln!(r, "- `ldmf_keyframes_imu_only`: {}", ldmf.keyframes_imu_only);
    let _ = writeln!(r, "- `ldmf_outliers_rejected`: {}", ldmf.outliers_rejected);
    let _ = writeln!(r, "- `ldmf_yaw_final_rad`: {:.4}", ldmf.yaw_final_rad);
    let _ = writeln!(
        r,
        "- `ldmf_rms_3d_m`: {} over all {} keyframes (SPP: {} over its {} fixes)",
        fmt_opt(ldmf_3d, 2),
        ldmf.poses.len(),
        fmt_opt(spp_3d_rms, 2),
        solved.len()
    );
    let _ = writeln!(r, "- `ldmf_rms_3d_outdoors_m`: {} (every outdoor epoch)", fmt_opt(ldmf_out_3d, 2));
    let _ = writeln!(
        r,
        "- `ldmf_rms_3d_spp_epochs_m`: {} on the {} outdoor epochs SPP solved (`spp_rms_3d_same_epochs_m`: {})",
        fmt_opt(ldmf_same_out, 2),
        same_ldmf.len(),
        fmt_opt(spp_same_out, 2)
    );
    let _ = writeln!(r, "- `ldmf_rms_3d_indoors_m`: {} (SPP: {})", fmt_opt(ldmf_in_3d, 2), fmt_opt(spp_in_3d, 2));
    let _ = writeln!(r, "- `ldmf_max_3d_indoors_m`: {}", fmt_opt(ldmf_max_in, 2));
    let _ = writeln!(r, "- `ldmf_s`: {:.3}", times.ldmf.as_secs_f64());
    let _ = writeln!(r, "\n### VIO (camera + IMU) with the GNSS–VI alignment (chiro-estimator)\n");
    let gc = vio_driver.vio().map(|v| v.config().gnss.clone()).unwrap_or_default();
    let _ = writeln!(
        r,
        "`chiro_estimator::driver::Driver::with_vio` on every rendered frame (colour + measured depth) and the 200 Hz \
         IMU, a keyframe every {} s of camera time, and the raw GNSS epochs (`push_epoch` + `poll`): SPP fixes with \
         PDOP ≤ {} (σ {} m × PDOP, Doppler velocity σ {} m/s) refit the GNSS–VI alignment (ψ and anchor, \
         `vio::gnss_fusion`, {}) while the VIO runs; indoors the last fit is kept. From the first fit on the \
         estimates are in the world ENU frame.\n",
        vio_driver.vio().map_or(f64::NAN, |v| v.config().keyframe_period_s),
        gc.max_pdop,
        gc.fix_sigma_m,
        gc.velocity_sigma_mps,
        if gc.tightly_coupled {
            "tightly coupled: pseudoranges and Dopplers in the visual window after the first fit"
        } else {
            "loosely coupled: the VIO window has no GNSS factors"
        }
    );
    let _ = writeln!(
        r,
        "- `vio_keyframes`: {} (`vio_keyframes_running`: {} with a window state, in `vio.tum` and on `/chiro/pose`)",
        vio_rows.len(),
        vio_final.len()
    );
    let statuses: Vec<String> = vio_status_counts.iter().map(|(k, n)| format!("{k} {n}")).collect();
    let _ = writeln!(r, "- VIO status at its keyframes: {}", statuses.join(", "));
    let _ = writeln!(
        r,
        "- VIO counters: `vio_initializations`: {}, `vio_untracked_keyframes`: {}, `vio_alignment_failures`: {}, \
         `vio_init_restarts`: {}, `vio_solve_failures`: {}, `vio_withheld_keyframes`: {} (dead reckoning beyond {:.1} s: \
         no estimate); inputs refused: {vio_refused}",
        vio_counters.initializations,
        vio_counters.untracked_keyframes,
        vio_counters.alignment_failures,
        vio_counters.init_restarts,
        vio_counters.solve_failures,
        vio_counters.withheld_keyframes,
        vio_driver.vio().map_or(f64::NAN, |v| v.config().max_dead_reckoning_s)
    );
    let _ = writeln!(
        r,
        "- GNSS side: {} epochs, {} without an SPP fix, {} refused for PDOP, {} before the VIO ran, `vio_gnss_fixes_aligned`: \
         {}, gated {}",
        gnss_counters.epochs,
        gnss_counters.no_fix,
        gnss_counters.pdop_rejected,
        gnss_counters.unpaired,
        gnss_counters.aligned,
        gnss_counters.gated
    );
    match &alignment {
        Some(f) => {
            let _ = writeln!(
                r,
                "- GNSS–VI alignment: first fit at {:.1} s of the flight; final ψ {:.4} rad (σ {:.4}), fit RMS {:.2} m \
                 over {} positions and {} velocities",
                first_alignment_stamp.map_or(f64::NAN, |s| s.secs_since(sim.start_stamp())),
                f.yaw_rad,
                f.yaw_sigma_rad,
                f.rms_m,
                f.positions,
                f.velocities
            );
        }
        None => {
            let _ = writeln!(r, "- GNSS–VI alignment: **never fitted**, so no estimate reached the world frame");
        }
    }
    let _ = writeln!(
        r,
        "- `vio_ate_world_m`: {} over the {vio_world_rows} keyframes after the first alignment (world ENU, **no \
         alignment to the truth**: the GNSS-anchored estimate as the map used it); outdoors \
         `vio_ate_world_outdoors_m`: {}, indoors `vio_ate_world_indoors_m`: {}",
        fmt_opt(vio_ate_world, 3),
        fmt_opt(vio_ate_world_out, 3),
        fmt_opt(vio_ate_world_in, 3)
    );
    let _ = writeln!(
        r,
        "- `vio_ate_world_final_m`: {} over all {} keyframes, each taken into the world by the **final** \
         `world_from_odom` (as the map at estimated poses is; `vio.tum`)",
        fmt_opt(vio_ate_world_final, 3),
        vio_final.len()
    );
    let _ = writeln!(
        r,
        "- `vio_ate_se3_m`: {} over all {} keyframes in the VIO's odometry frame (yaw and origin arbitrary), **after \
         an SE(3) (Umeyama) alignment** to the truth: the VIO's drift",
        fmt_opt(vio_ate_se3, 3),
        vio_odom_pairs.len()
    );
    let _ = writeln!(
        r,
        "- `vio_s`: {:.3} (front end + window), `gnss_alignment_s`: {:.3} (online SPP + fits); `vio_ms_per_frame`: \
         {:.1}",
        times.vio.as_secs_f64(),
        times.align.as_secs_f64(),
        times.vio.as_secs_f64() * 1e3 / n_frames.max(1) as f64
    );
    let _ = writeln!(r, "\n### Scene graph (chiro-hsg) vs the simulator's truth\n");
    let _ = writeln!(r, "- `esdf_blocks`: {esdf_blocks}");
    let _ = writeln!(
        r,
        "- `hsg_stories`: {} (floors at {} m); truth {} stories, {} visited by the flight",
        hsg_stats.stories,
        found_stories.iter().map(|z| format!("{z:.2}")).collect::<Vec<_>>().join(", "),
        truth.stories.len(),
        stories_visited.len()
    );
    let _ = writeln!(
        r,
        "- `hsg_rooms`: {}; their centres lie in {} distinct true rooms (`hsg_rooms_matched`: {}); truth {} rooms, \
         {} visited by the flight",
        hsg_stats.rooms,
        matched_rooms.len(),
        matched_rooms.len(),
        truth.rooms.len(),
        rooms_visited.len()
    );
    if let Some(m) = &matched_rooms_fit {
        let _ = writeln!(
            r,
            "  - after the oracle fit of the map to the truth (as `mesh_error_median_fit_m`): `hsg_rooms_matched_fit`: {}",
            m.len()
        );
    }
    let _ = writeln!(r, "- `hsg_constructions`: {}", hsg_stats.constructions);
    let roles: Vec<String> = surface_roles.iter().map(|(k, n)| format!("{k} {n}")).collect();
    let _ = writeln!(r, "- Builder: default config except `min_floor_area_m2` = {MIN_FLOOR_AREA_M2} (default 2).");
    let _ = writeln!(r, "- Surface voxels the builder read, by role: {}", roles.join(", "));
    let _ = writeln!(
        r,
        "- `hsg_objects`: {}; truth {} static objects, {} of them seen (instance on at least {MIN_SEEN_PIXELS} pixels)",
        hsg_stats.entities,
        truth.entities.len(),
        seen_entities.len()
    );
    let _ = writeln!(r, "- `hsg_tracked`: {} (persons/pets; truth {} agents)", hsg_stats.tracked, truth.agents.len());
    let classes_all: BTreeSet<&String> = found_by_class.keys().chain(seen_by_class.keys()).collect();
    if !classes_all.is_empty() {
        let _ = writeln!(r, "\n| class | objects found | true objects seen |\n|---|---|---|");
        for c in classes_all {
            let _ = writeln!(
                r,
                "| {c} | {} | {} |",
                found_by_class.get(c).copied().unwrap_or(0),
                seen_by_class.get(c).copied().unwrap_or(0)
            );
        }
    }
    let _ = writeln!(r, "\n### Pictures\n");
    let _ = writeln!(
        r,
        "![plan](plan.png)\n\n`plan.png`: {} story panel(s), {} mesh triangles, {} rooms, {} door connections, {} objects \
         drawn (ceilings cut away; walls as outlines).\n\n![trajectory](trajectory.png)\n\n`trajectory.png`: truth \
         (black), GPS SPP fixes (orange), LDMF (IMU + GNSS) keyframes (blue), VIO keyframes in the world frame by the \
         GNSS–VI alignment (green), from above and height over time.",
        plan_stats.panels,
        plan_stats.triangles_drawn,
        plan_stats.rooms_drawn,
        plan_stats.connections_drawn,
        plan_stats.objects_drawn
    );
    let _ = writeln!(r, "\n### Time per stage (this machine)\n");
    let _ = writeln!(r, "| stage | s |\n|---|---|");
    for (name, d) in [
        ("setup (scene, ray-casting structure)", times.setup),
        ("simulation (render + IMU + GNSS)", times.render),
        ("segmentation (BatNet, ONNX Runtime)", times.segment),
        ("TSDF integration", times.integrate),
        ("meshing", times.mesh),
        ("mesh accuracy", times.accuracy),
        ("SPP", times.spp),
        ("LDMF window (IMU + GNSS)", times.ldmf),
        ("VIO (front end + visual-inertial window)", times.vio),
        ("GNSS-VI alignment (online SPP + fits)", times.align),
        ("ESDF", times.esdf),
        ("scene graph", times.hsg),
        ("writing files", times.write),
        ("output MCAP (inputs and outputs, zstd)", times.log),
    ] {
        let _ = writeln!(r, "| {name} | {:.3} |", d.as_secs_f64());
    }
    let _ = writeln!(
        r,
        "\n- `frames_per_second`: {fps:.1} ({frames_processed} frames; render + segmentation + integration)"
    );
    let _ = writeln!(r, "- `integration_ms_per_frame`: {:.2}", times.integrate.as_secs_f64() * 1e3 / frames_ok as f64);
    let _ = writeln!(r, "- `total_s`: {total_s:.2} (before writing this report)");
    let _ = writeln!(r, "\n## Not built yet (so not in this demo)\n");
    let _ = writeln!(
        r,
        "- **One tightly coupled GNSS + visual + IMU window**: the VIO window has no GNSS factors; the GNSS–VI \
         alignment is loosely coupled (ψ and anchor fitted to the SPP fixes), and the IMU + GNSS LDMF window runs \
         beside it for its own figures.\n\
         - **The live runtime pipeline** (`chiro run`, iceoryx2 stages): not used; the demo runs the crates in \
         its own loop and writes `demo.mcap` itself.\n\
         - The scene graph is built once at the end, not incrementally during the flight.\n\
         - SPP fixes carry no attitude (identity quaternion in `spp.tum`)."
    );
    let _ = writeln!(r, "\n## Files\n");
    let files = [
        (&mesh_path, "fused mesh, RGB colors + `label` vertex property (binary PLY)"),
        (&sem_path, "the same mesh colored by class"),
        (&truth_mesh_path, "the simulator's true surface mesh"),
        (&spp_path, "SPP trajectory (TUM, world ENU)"),
        (&ldmf_path, "LDMF window keyframes (TUM, world ENU)"),
        (&vio_path, "VIO keyframes, moved into the world by the final GNSS-VI alignment as the map (TUM)"),
        (&truth_path, "true trajectory (TUM, world ENU)"),
        (&hsg_path, "scene graph (chiro HSG JSON)"),
        (&scene_path, "simulator scene truth (JSON)"),
        (&plan_path, "top-down plan per story: semantic mesh with the room graph over it (PNG)"),
        (&labels_dir, "every frame's labels, NNNNNN.png by frame index, classes in their colors"),
        (&traj_path, "trajectories from above and height over time: truth, SPP, LDMF, VIO (PNG)"),
        (
            &mcap_path,
            "output MCAP: the simulated inputs plus /chiro/pose and /tf (VIO), /chiro/ldmf/pose, /chiro/labels, \
             /chiro/mesh (Foxglove SceneUpdate), /chiro/hsg and this report (attachment)",
        ),
    ];
    for (p, what) in &files {
        let _ = writeln!(r, "- `{}`: {what}", p.display());
    }
    let report_path = out.join("report.md");
    std::fs::write(&report_path, &r).with_context(|| format!("writing {}", report_path.display()))?;
    let mesh_frame = match (args.map_poses, &world_from_map) {
        (MapPoses::Estimate, Some(w)) => demo_log::MeshFrame::Moved(*w),
        (MapPoses::Estimate, None) => demo_log::MeshFrame::Odom,
        (MapPoses::Truth, _) => demo_log::MeshFrame::World,
    };
    let log_counts = log.finish(last_stamp, &mesher, mesh_frame, &graph, &r)?;

    println!(
        "chiro demo: {frames_ok} of {frames_processed} frames fused ({fps:.1} FPS), mesh {} triangles (median error {}), \
         SPP {}/{} epochs (3-D RMS {}), VIO {} keyframes (world ATE {}, no alignment to the truth), map at {} poses \
         ({frames_at_estimate} estimated, {skipped_no_estimate} skipped), scene graph {} stories / {} rooms / {} \
         objects, {total_s:.1} s",
        mesh.triangles.len(),
        fmt_m(mesh_median_m, 3),
        solved.len(),
        spp_rows.len(),
        fmt_m(spp_3d_rms, 2),
        vio_rows.len(),
        fmt_m(vio_ate_world_final, 3),
        match args.map_poses {
            MapPoses::Truth => "true",
            MapPoses::Estimate => "estimated",
        },
        hsg_stats.stories,
        hsg_stats.rooms,
        hsg_stats.entities,
    );
    for (p, what) in files.iter().filter(|(p, _)| **p != mcap_path) {
        println!("  {:<40} {what}", p.display());
    }
    println!(
        "  {:<40} output log: the inputs plus {} poses, {} label images, {} mesh blocks, the scene graph, report.md \
         (chiro info / chiro export / Foxglove)",
        mcap_path.display(),
        log_counts.poses,
        log_counts.label_images,
        log_counts.mesh_blocks
    );
    println!("  {:<40} report", report_path.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::flight_limits;

    #[test]
    fn flight_speedup_scales_the_limits_and_refuses_nonsense() {
        let d = chiro_sim::FlightLimits::default();
        assert_eq!(flight_limits(1.0).unwrap(), d, "K = 1 is the simulator's own flight");
        let f = flight_limits(2.0).unwrap();
        assert_eq!(
            (f.max_speed_mps, f.max_accel_mps2, f.max_yaw_rate_rad_s, f.spacing_m),
            (2.0 * d.max_speed_mps, 4.0 * d.max_accel_mps2, 2.0 * d.max_yaw_rate_rad_s, d.spacing_m)
        );
        for k in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(flight_limits(k).unwrap_err().to_string().contains("--flight-speedup"), "{k}");
        }
    }
}
