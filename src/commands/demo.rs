//! `chiro demo`: the whole pipeline that exists today, end to end on a simulated flight, with
//! every figure measured against the simulator's ground truth.
//!
//! 1. chiro-sim renders an `outdoor-to-indoor` flight (RGB, measured depth, labels, IMU, raw
//!    GPS L1 epochs).
//! 2. chiro-tsdf fuses each frame's measured depth and color at the simulator's TRUE camera
//!    pose (the estimate below is reported but not used for the map yet), with class probabilities made
//!    from the simulator's label image; marching cubes gives the mesh, compared with the
//!    simulator's box geometry.
//! 3. chiro-estimator solves single-point positions from the simulated GNSS epochs with the
//!    broadcast ephemerides the simulator used, refusing fixes beyond a PDOP / post-fit residual
//!    threshold; the error is taken against the true antenna.
//!    Then the tightly coupled LDMF sliding window runs on the simulated IMU (200 Hz) and the
//!    raw epochs: a keyframe per epoch (1 Hz), IMU-only where no satellite is tracked indoors.
//!    `window::init` gives ψ when the start moves enough; otherwise the simulator's initial
//!    orientation and velocity are the stated prior (the report says which).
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

#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Output folder.
    #[arg(short, long, default_value = "out/demo")]
    pub output: PathBuf,
    /// Simulated flight duration, seconds.
    #[arg(long = "duration", default_value_t = 40.0)]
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
}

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
/// SPP refuses a solution whose post-fit residual RMS exceeds this, m.
const SPP_MAX_RESIDUAL_RMS_M: f64 = 15.0;

/// Wall-clock time per stage.
#[derive(Debug, Default)]
struct Timings {
    setup: Duration,
    render: Duration,
    integrate: Duration,
    mesh: Duration,
    accuracy: Duration,
    spp: Duration,
    ldmf: Duration,
    esdf: Duration,
    hsg: Duration,
    write: Duration,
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

/// Unsigned distance from `p` to the nearest face of the simulator's static boxes, m.
fn distance_to_boxes(p: &Vector3<f64>, boxes: &[chiro_sim::scene::SceneBox]) -> f64 {
    let mut best = f64::INFINITY;
    for b in boxes {
        let c = (b.min + b.max) * 0.5;
        let h = (b.max - b.min) * 0.5;
        let q = (p - c).abs() - h;
        let outside = q.map(|v| v.max(0.0)).norm();
        let inside = q.max().min(0.0);
        best = best.min((outside + inside).abs());
    }
    best
}

fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "n/a".to_owned(), |x| format!("{x:.digits$}"))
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
        ..SimConfig::default()
    };
    let sim = Simulation::new(config).context("setting up the simulation")?;
    let label_map = sim.label_map();
    let classes = label_map.len();
    let camera = *sim.camera();
    let (_, n_frames, n_epochs) = sim.counts();

    // ---- 2. the TSDF ----
    let tsdf_cfg =
        TsdfConfig { voxel_size_m: args.voxel_size_m, truncation_m: 3.0 * args.voxel_size_m, ..TsdfConfig::default() };
    tsdf_cfg.validate().context("TSDF parameters")?;
    let mut map = VolumetricMap::with_semantics(tsdf_cfg.clone(), label_map.clone()).context("creating the map")?;
    let mut integrator = MergedIntegrator::new(tsdf_cfg.clone());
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
    let mut truth_rows: Vec<String> = Vec::new();
    let mut rooms_visited: BTreeSet<u32> = BTreeSet::new();
    let (mut truth_ticks, mut ticks_indoors) = (0usize, 0usize);
    let mut imu: Vec<(f64, Vector3<f64>, Vector3<f64>)> = Vec::new();
    let mut initial_state: Option<(f64, UnitQuaternion<f64>, Vector3<f64>)> = None;
    let gps_s = |stamp: Stamp| GpsTime::from_stamp(stamp).map(|g| g.secs_since_epoch());
    let mut last_stamp = sim.start_stamp();
    let mut samples = sim.samples();
    loop {
        let t_render = Instant::now();
        let Some(sample) = samples.next() else { break };
        times.render += t_render.elapsed();
        last_stamp = sample.stamp();
        match sample {
            SimSample::Truth(t) => {
                let p = t.body.position;
                if initial_state.is_none() {
                    initial_state = gps_s(t.stamp).map(|s| (s, t.body.world_from_body, t.body.velocity));
                }
                if truth_ticks % TRUTH_DECIMATION == 0 {
                    let q = t.body.world_from_body.quaternion();
                    truth_rows.push(format!(
                        "{} {:.6} {:.6} {:.6} {:.9} {:.9} {:.9} {:.9}",
                        tum_time(t.stamp),
                        p.x,
                        p.y,
                        p.z,
                        q.i,
                        q.j,
                        q.k,
                        q.w
                    ));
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
                if let Some(s) = gps_s(i.stamp) {
                    imu.push((s, i.accel.0, i.gyro.0));
                }
            }
            SimSample::Gnss(g) => {
                let truth_enu = sim.enu().to_enu(&g.receiver_ecef);
                let indoors = sim.scene().is_inside(&truth_enu);
                epochs.push((g.observations, g.stamp, truth_enu, indoors));
            }
            SimSample::Camera(frame) => {
                bar.inc(1);
                for &i in &frame.instances {
                    if i != 0 {
                        *instance_pixels.entry(i).or_default() += 1;
                    }
                }
                // One-hot-ish probabilities from the true labels, planar C×H×W.
                let plane = frame.labels.len();
                let rest = if classes > 1 { (1.0 - TRUE_CLASS_PROBABILITY) / (classes - 1) as f32 } else { 0.0 };
                probs.clear();
                probs.resize(classes * plane, rest);
                for (px, &label) in frame.labels.iter().enumerate() {
                    if let Some(p) = probs.get_mut(usize::from(label) * plane + px) {
                        *p = TRUE_CLASS_PROBABILITY;
                    }
                }
                let t_int = Instant::now();
                let outcome = (|| -> anyhow::Result<usize> {
                    let depth_bytes = frame.depth_mm_bytes();
                    let df = DepthFrame {
                        depth: Depth::Mm(frame.depth_view(&depth_bytes)?),
                        color: Some(frame.rgb_view()?),
                        camera,
                        world_from_camera: Transform::new(frame.world_from_camera),
                        stamp: frame.stamp,
                    };
                    let pv = ProbabilityView::new(classes, frame.width, frame.height, &probs)?;
                    let stats = integrator.integrate(&mut map, &df, Some(&pv))?;
                    Ok(stats.pixels_integrated)
                })();
                times.integrate += t_int.elapsed();
                match outcome {
                    Ok(n) => {
                        frames_ok += 1;
                        pixels_integrated += n;
                    }
                    Err(e) => {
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
        bail!("none of the {n_frames} simulated frames could be fused");
    }

    // ---- mesh ----
    let t_mesh = Instant::now();
    let mut mesher = Mesher::default();
    mesher.update(map.tsdf(), map.semantic());
    let mesh = mesher.combined();
    times.mesh = t_mesh.elapsed();

    // Mesh accuracy: distance of the vertices to the true (static box) surfaces.
    let t_acc = Instant::now();
    let stride = mesh.positions.len().div_ceil(MAX_ACCURACY_VERTICES).max(1);
    let mut dists: Vec<f64> = mesh
        .positions
        .iter()
        .step_by(stride)
        .map(|v| {
            distance_to_boxes(&Vector3::new(f64::from(v[0]), f64::from(v[1]), f64::from(v[2])), &sim.scene().boxes)
        })
        .collect();
    dists.sort_by(f64::total_cmp);
    let mesh_mean_m = (!dists.is_empty()).then(|| dists.iter().sum::<f64>() / dists.len() as f64);
    let mesh_median_m = percentile(&dists, 0.5);
    let mesh_p90_m = percentile(&dists, 0.9);
    let within_voxel = dists.iter().filter(|&&d| d <= args.voxel_size_m).count();
    // Vertex labels vs the class of the nearest true face would need a face lookup; count labelled vertices.
    let labelled = mesh.labels.iter().filter(|l| l.is_some()).count();
    times.accuracy = t_acc.elapsed();

    // ---- 3. GNSS single-point positioning ----
    let t_spp = Instant::now();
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
    let ldmf = run_ldmf(&epochs, &store, &imu, initial, sim.enu(), &spp_cfg)?;
    times.ldmf = t_ldmf.elapsed();
    let ldmf_err = |indoors: Option<bool>| {
        rms(ldmf
            .poses
            .iter()
            .filter_map(|(k, p, _)| epochs.get(*k).map(|e| (p - e.2, e.3)))
            .filter(|(_, ind)| indoors.is_none_or(|want| *ind == want))
            .map(|(e, _)| e.norm()))
    };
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
    let radius = (hi - lo).norm() / 2.0;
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
    times.hsg = t_hsg.elapsed();
    let truth = &sim.scene().truth;
    let found_rooms: Vec<_> = graph.layer_vertices(LayerId::ROOMS).map(|v| v.attributes.common().position).collect();
    let matched_rooms: BTreeSet<u32> =
        found_rooms.iter().filter_map(|p| sim.scene().room_at(&p.coords).map(|r| r.id)).collect();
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
    {
        let mut w = create(&spp_path)?;
        writeln!(w, "# chiro demo: GPS L1 single-point fixes in the world ENU frame (no attitude: identity)")?;
        for r in &spp_rows {
            if let Some((p, _)) = r.fix {
                writeln!(w, "{} {:.4} {:.4} {:.4} 0 0 0 1", tum_time(r.stamp), p.x, p.y, p.z)?;
            }
        }
        w.flush().with_context(|| format!("writing {}", spp_path.display()))?;
    }
    let ldmf_path = out.join("ldmf.tum");
    {
        let mut w = create(&ldmf_path)?;
        writeln!(w, "# chiro demo: LDMF sliding-window keyframes (IMU + raw GNSS), world ENU, world_from_body")?;
        for (k, p, q) in &ldmf.poses {
            let Some(e) = epochs.get(*k) else { continue };
            writeln!(
                w,
                "{} {:.4} {:.4} {:.4} {:.9} {:.9} {:.9} {:.9}",
                tum_time(e.1),
                p.x,
                p.y,
                p.z,
                q.i,
                q.j,
                q.k,
                q.w
            )?;
        }
        w.flush().with_context(|| format!("writing {}", ldmf_path.display()))?;
    }
    let truth_path = out.join("truth.tum");
    {
        let mut w = create(&truth_path)?;
        writeln!(
            w,
            "# chiro demo: true body trajectory (world ENU, world_from_body), every {TRUTH_DECIMATION} IMU ticks"
        )?;
        for row in &truth_rows {
            writeln!(w, "{row}")?;
        }
        w.flush().with_context(|| format!("writing {}", truth_path.display()))?;
    }
    let hsg_path = out.join("scene_graph.json");
    chiro_hsg::io::write_file(&graph, &hsg_path, chiro_hsg::io::Format::Chiro)
        .with_context(|| format!("writing {}", hsg_path.display()))?;
    let scene_path = out.join("scene_truth.json");
    std::fs::write(&scene_path, sim.scene().to_json()).with_context(|| format!("writing {}", scene_path.display()))?;
    times.write = t_write.elapsed();

    // ---- report ----
    let total_s = t_total.elapsed().as_secs_f64();
    let frame_s = (times.render + times.integrate).as_secs_f64();
    let fps = if frame_s > 0.0 { frames_ok as f64 / frame_s } else { 0.0 };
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
    let _ = writeln!(r, "## What ran\n");
    let _ = writeln!(
        r,
        "1. **chiro-sim** rendered the flight (RGB, measured depth with noise and dropouts, labels, instances, \
         IMU at 200 Hz, GPS L1 epochs at 1 Hz from the embedded broadcast ephemerides).\n\
         2. **chiro-tsdf** fused measured depth + color of every frame with the simulator's **true** \
         `world_from_camera` (not the LDMF estimate of step 3), class probabilities \
         {TRUE_CLASS_PROBABILITY} on the true label of each pixel (the simulator's label image, not a network), \
         then marching cubes.\n\
         3. **chiro-estimator** single-point positioning (pseudorange least squares, Klobuchar + troposphere models) \
         on every simulated epoch, with an ephemeris store built from the same broadcast ephemerides; then the \
         tightly coupled LDMF sliding window (IMU + pseudorange + Doppler) over the whole flight.\n\
         4. **chiro-hsg** `Builder` over `TsdfVolume` (the map's surface voxels with the label map's roles + an ESDF \
         over the whole map), one update at the end of the flight.\n"
    );
    let _ = writeln!(r, "## Figures\n");
    let _ = writeln!(r, "Machine-readable lines are `` `key`: value ``.\n");
    let _ = writeln!(r, "### Reconstruction (chiro-tsdf)\n");
    let _ = writeln!(r, "- `frames_fused`: {frames_ok} ({frames_skipped} skipped)");
    let _ = writeln!(r, "- `pixels_integrated`: {pixels_integrated}");
    let _ = writeln!(r, "- `tsdf_blocks`: {}", map.tsdf().block_count());
    let _ = writeln!(r, "- `map_memory_mib`: {:.1}", map.memory_bytes() as f64 / (1024.0 * 1024.0));
    let _ = writeln!(r, "- `mesh_vertices`: {}", mesh.positions.len());
    let _ = writeln!(r, "- `mesh_triangles`: {}", mesh.triangles.len());
    let _ = writeln!(r, "- `mesh_labelled_vertices`: {labelled}");
    let _ = writeln!(
        r,
        "- Mesh accuracy: unsigned distance of {} mesh vertices (every {stride}th) to the nearest face of the \
         simulator's static boxes (a lower bound where boxes overlap; moving persons are not in the static map):",
        dists.len()
    );
    let _ = writeln!(r, "  - `mesh_error_mean_m`: {}", fmt_opt(mesh_mean_m, 4));
    let _ = writeln!(r, "  - `mesh_error_median_m`: {}", fmt_opt(mesh_median_m, 4));
    let _ = writeln!(r, "  - `mesh_error_p90_m`: {}", fmt_opt(mesh_p90_m, 4));
    let _ = writeln!(
        r,
        "  - `mesh_within_voxel_pct`: {:.1}",
        if dists.is_empty() { 0.0 } else { 100.0 * within_voxel as f64 / dists.len() as f64 }
    );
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
    let _ = writeln!(r, "\n### Time per stage (this machine)\n");
    let _ = writeln!(r, "| stage | s |\n|---|---|");
    for (name, d) in [
        ("setup (scene, ray-casting structure)", times.setup),
        ("simulation (render + IMU + GNSS)", times.render),
        ("TSDF integration", times.integrate),
        ("meshing", times.mesh),
        ("mesh accuracy", times.accuracy),
        ("SPP", times.spp),
        ("LDMF window (IMU + GNSS)", times.ldmf),
        ("ESDF", times.esdf),
        ("scene graph", times.hsg),
        ("writing files", times.write),
    ] {
        let _ = writeln!(r, "| {name} | {:.3} |", d.as_secs_f64());
    }
    let _ = writeln!(r, "\n- `frames_per_second`: {fps:.1} (render + integration)");
    let _ = writeln!(r, "- `integration_ms_per_frame`: {:.2}", times.integrate.as_secs_f64() * 1e3 / frames_ok as f64);
    let _ = writeln!(r, "- `total_s`: {total_s:.2} (before writing this report)");
    let _ = writeln!(r, "\n## Not built yet (so not in this demo)\n");
    let _ = writeln!(
        r,
        "- **LDMF visual factors** and **mapping at estimated poses**: the window runs on IMU + GNSS only, and the \
         TSDF is still fused at the simulator's true poses, not at the window's estimate.\n\
         - **BatNet-sim segmentation**: no trained model is run; the semantic layer is fed the simulator's true labels.\n\
         - **The live runtime pipeline** (iceoryx2 nodes, MCAP logging of this run): not used by the demo.\n\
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
        (&truth_path, "true trajectory (TUM, world ENU)"),
        (&hsg_path, "scene graph (chiro HSG JSON)"),
        (&scene_path, "simulator scene truth (JSON)"),
    ];
    for (p, what) in &files {
        let _ = writeln!(r, "- `{}`: {what}", p.display());
    }
    let report_path = out.join("report.md");
    std::fs::write(&report_path, &r).with_context(|| format!("writing {}", report_path.display()))?;

    println!(
        "chiro demo: {frames_ok} frames fused at {fps:.1} FPS, mesh {} triangles (median error {} m), \
         SPP {}/{} epochs (3-D RMS {} m), scene graph {} stories / {} rooms / {} objects, {total_s:.1} s",
        mesh.triangles.len(),
        fmt_opt(mesh_median_m, 3),
        solved.len(),
        spp_rows.len(),
        fmt_opt(spp_3d_rms, 2),
        hsg_stats.stories,
        hsg_stats.rooms,
        hsg_stats.entities,
    );
    for (p, what) in &files {
        println!("  {:<40} {what}", p.display());
    }
    println!("  {:<40} report", report_path.display());
    Ok(())
}
