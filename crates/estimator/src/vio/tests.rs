//! VIO checks on chiro-sim flights: synthetic landmarks (sampled in the view of the true camera
//! along the flight, observed with their true depth) and the simulated IMU.

use chiro_sim::imu::ImuSimulator;
use chiro_sim::{Scenario, SimConfig, Simulation, body_from_camera};
use chiro_types::Stamp;
use nalgebra::{Matrix3, Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::preintegration::ImuNoise;

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random_range(1e-12..1.0);
    let u2: f64 = rng.random_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

const FRAME_DT_S: f64 = 0.1;

pub(super) struct Flight {
    pub sim: Simulation,
    pub fx: f64,
    points: Vec<Vector3<f64>>,
}

impl Flight {
    pub fn new(scenario: Scenario, duration_s: f64, seed: u64, points_per_frame: usize) -> Flight {
        let config = SimConfig { scenario, render_images: false, duration_s, seed, ..SimConfig::default() };
        let sim = Simulation::new(config).unwrap();
        let fx = sim.camera().fx;
        let (hw, hh) = (f64::from(sim.camera().width) / 2.0 / fx, f64::from(sim.camera().height) / 2.0 / fx);
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
        let mut points = Vec::new();
        let mut t = 0.0;
        while t <= duration_s {
            let w_c = sim.world_from_camera(t);
            for _ in 0..points_per_frame {
                let (x, y, d) =
                    (rng.random_range(-0.9..0.9) * hw, rng.random_range(-0.9..0.9) * hh, rng.random_range(1.0..6.0));
                points.push((w_c * nalgebra::Point3::new(x * d, y * d, d)).coords);
            }
            t += 0.5;
        }
        Flight { sim, fx, points }
    }

    pub fn imu_noise(&self) -> ImuNoise {
        let n = self.sim.config().imu;
        ImuNoise {
            accel_sigma: n.accel_noise_density,
            gyro_sigma: n.gyro_noise_density,
            integration_sigma: 0.0,
            accel_bias_sigma: n.accel_bias_random_walk,
            gyro_bias_sigma: n.gyro_bias_random_walk,
        }
    }

    pub fn config(&self) -> VioConfig {
        VioConfig {
            window: WindowConfig {
                max_keyframes: 10,
                imu_noise: self.imu_noise(),
                gravity_mps2: -chiro_sim::imu::gravity_world().z,
                max_iterations: 10,
                ..WindowConfig::default()
            },
            visual: VisualConfig { observation_sigma_px: 1.0, marginalize_landmarks: true, ..VisualConfig::default() },
            body_from_camera: body_from_camera(),
            ..VioConfig::default()
        }
    }

    /// The landmarks in view at `t`: normalized coordinates with `noise_px`, true depth.
    pub fn observe(&self, t: f64, noise_px: f64, rng: &mut ChaCha8Rng) -> Vec<FeatureObservation> {
        let c_w = self.sim.world_from_camera(t).inverse();
        let cam = self.sim.camera();
        let (hw, hh) = (f64::from(cam.width) / 2.0 / self.fx, f64::from(cam.height) / 2.0 / self.fx);
        let mut out = Vec::new();
        for (id, p) in self.points.iter().enumerate() {
            let pc = c_w * nalgebra::Point3::from(*p);
            if pc.z < 0.3 || pc.z > 10.0 || (pc.x / pc.z).abs() > hw || (pc.y / pc.z).abs() > hh {
                continue;
            }
            let noise = Vector2::new(gauss(rng), gauss(rng)) * (noise_px / self.fx);
            out.push(FeatureObservation {
                id: id as u64,
                point_normalized: Vector2::new(pc.x / pc.z, pc.y / pc.z) + noise,
                velocity_normalized_per_s: Vector2::zeros(),
                depth_m: Some(pc.z),
            });
        }
        out
    }
}

/// Per keyframe: (estimate, true body state at its time).
pub(super) type Run = Vec<(Estimate, chiro_sim::BodyState)>;

/// Feeds `vio` the flight's IMU (noise-free or not, plus `gyro_bias`) and frames from `t0_s` to
/// `t1_s`; frames in `dark` (time ranges) have no features.
#[allow(clippy::too_many_arguments)]
pub(super) fn run(
    vio: &mut Vio,
    flight: &Flight,
    (t0_s, t1_s): (f64, f64),
    imu_noise_free: bool,
    gyro_bias: Vector3<f64>,
    noise_px: f64,
    dark: &[(f64, f64)],
    (imu_rate_hz, seed): (f64, u64),
) -> Run {
    let mut imu = ImuSimulator::new(flight.sim.config().imu, imu_rate_hz, imu_noise_free, seed);
    let mut rng = ChaCha8Rng::seed_from_u64(seed + 7);
    let mut out = Vec::new();
    let steps_per_frame = (FRAME_DT_S * imu_rate_hz).round() as usize;
    let frames = ((t1_s - t0_s) / FRAME_DT_S).round() as usize;
    let dt = 1.0 / imu_rate_hz;
    for f in 0..=frames {
        let tf = t0_s + f as f64 * FRAME_DT_S;
        // IMU up to and including the frame time.
        let first = if f == 0 { 0 } else { 1 };
        for s in first..=steps_per_frame {
            let t = tf - FRAME_DT_S + s as f64 * dt;
            if f == 0 && s < steps_per_frame {
                continue;
            }
            let state = flight.sim.trajectory().state(t);
            let (sample, _) = imu.sample(Stamp::from_nanos((t * 1e9).round() as i64), &state);
            vio.push_imu(t, sample.accel.0, sample.gyro.0 + gyro_bias).unwrap();
        }
        let obs = if dark.iter().any(|(a, b)| tf >= *a && tf <= *b) {
            Vec::new()
        } else {
            flight.observe(tf, noise_px, &mut rng)
        };
        let nobs = obs.len();
        if let Some(e) = vio.push_features(tf, &obs).unwrap() {
            if std::env::var("VIO_DEBUG").is_ok() {
                eprintln!(
                    "t {tf:.1} obs {nobs} tracked {} {:?}",
                    vio.tracked_landmarks(),
                    vio.window().and_then(|w| w.visual_status())
                );
            }
            out.push((e, flight.sim.trajectory().state(tf)));
        }
    }
    out
}

#[test]
fn alignment_recovers_gyro_bias_gravity_and_velocities_noise_free() {
    let flight = Flight::new(Scenario::TwoStoryOffice, 12.0, 3, 40);
    let bias = Vector3::new(0.012, -0.02, 0.008);
    let mut vio = Vio::new(flight.config(), flight.fx).unwrap();
    let t0 = 4.0;
    let _ = run(&mut vio, &flight, (t0, t0 + 2.4), true, bias, 0.0, &[], (1000.0, 1));
    // (At 1 kHz: a reading holds until the next, so the preintegrated rotation is off by about
    // ½·dt·Δω per interval, which the bias absorbs: 5e-4 rad/s at 200 Hz on this stretch.)
    let al = vio.last_alignment().expect("initialized").clone();
    assert_eq!(vio.counters().initializations, 1);
    // The visual frame is the first keyframe's camera frame.
    let w_c0 = flight.sim.world_from_camera(t0);
    let c0_w = w_c0.rotation.inverse();
    let g_true = c0_w * chiro_sim::imu::gravity_world();
    let bias_err = (al.gyro_bias - bias).norm();
    let g_err = al.gravity_visual_mps2.angle(&g_true);
    let mut worst_v: f64 = 0.0;
    for (k, v) in al.velocities_visual_mps.iter().enumerate() {
        let t = t0 + 0.3 * k as f64;
        let v_true = c0_w * flight.sim.trajectory().state(t).velocity;
        worst_v = worst_v.max((v - v_true).norm());
    }
    let speed = flight.sim.trajectory().state(t0 + 1.0).velocity.norm();
    eprintln!(
        "noise-free VI alignment: gyro bias error {bias_err:.2e} rad/s, gravity direction error {g_err:.2e} rad, \
         unconstrained |g| {:.4}, worst velocity error {worst_v:.2e} m/s (speed {speed:.2} m/s), rms {:.2e}",
        al.unconstrained_gravity_mps2, al.residual_rms
    );
    assert!(bias_err < 2e-4, "gyro bias error {bias_err} rad/s");
    assert!(g_err < 2e-3, "gravity direction error {g_err} rad");
    assert!(worst_v < 0.01, "velocity error {worst_v} m/s");
    assert!((al.unconstrained_gravity_mps2 - 9.80665).abs() < 0.05, "{}", al.unconstrained_gravity_mps2);
    // The window started from it and stays on the truth (its yaw and origin: the first keyframe).
    assert_eq!(vio.status(), &Status::Ok);
    let w = vio.window().unwrap();
    let (_, nav, b) = w.latest().unwrap();
    assert!((b.gyro - bias).norm() < 1e-3, "{:?}", b.gyro);
    let _ = (nav, Matrix3::<f64>::identity());
}

#[test]
fn alignment_refuses_bad_input() {
    let pims = vec![Preintegrated::new(ImuNoise::default(), ImuBias::default()); 2];
    let poses = vec![(Rotation3::identity(), Vector3::zeros()); 3];
    assert!(matches!(
        align_visual_inertial(&poses[..2], &pims, 9.81, 0.5),
        Err(ViInitError::NotEnoughKeyframes { .. })
    ));
    assert!(matches!(align_visual_inertial(&poses, &pims, 9.81, 0.5), Err(ViInitError::Invalid { .. })));
    let mut bad = poses.clone();
    bad[1].1.x = f64::NAN;
    assert!(matches!(align_visual_inertial(&bad, &pims, 9.81, 0.5), Err(ViInitError::Invalid { index: 1, .. })));
    assert!(VioConfig { init_keyframes: 2, ..VioConfig::default() }.validate().is_err());
    assert!(VioConfig { max_imu_only_s: f64::NAN, ..VioConfig::default() }.validate().is_err());
}

/// `truth ≈ R·est + t` (Umeyama, no scale); returns (R, t).
pub(super) fn umeyama(est: &[Vector3<f64>], truth: &[Vector3<f64>]) -> (Matrix3<f64>, Vector3<f64>) {
    crate::align::umeyama_se3(est, truth).unwrap()
}

fn write_tum(path: &std::path::Path, rows: &[(f64, Vector3<f64>, UnitQuaternion<f64>)]) {
    let mut s = String::new();
    for (t, p, q) in rows {
        s += &format!("{t:.6} {:.6} {:.6} {:.6} {:.9} {:.9} {:.9} {:.9}\n", p.x, p.y, p.z, q.i, q.j, q.k, q.w);
    }
    std::fs::write(path, s).unwrap();
}

/// ATE RMSE after SE(3) alignment, and the aligned errors.
fn ate_se3(run: &Run) -> (f64, Vec<f64>) {
    let est: Vec<Vector3<f64>> = run.iter().map(|(e, _)| e.position_m).collect();
    let truth: Vec<Vector3<f64>> = run.iter().map(|(_, s)| s.position).collect();
    let (r, t) = umeyama(&est, &truth);
    let errs: Vec<f64> = est.iter().zip(&truth).map(|(e, g)| (r * e + t - g).norm()).collect();
    ((errs.iter().map(|e| e * e).sum::<f64>() / errs.len() as f64).sqrt(), errs)
}

/// The indoor flight (two-story office), IMU and 1 px noise, with a 1 s dark stretch (IMU
/// propagation, then tracking again) and a 2.6 s one (beyond `max_imu_only_s`: reinitialized).
#[test]
fn indoor_flight_ate_nees_drift_and_recovery() {
    let (t0, t1) = (1.0, 21.0);
    let flight = Flight::new(Scenario::TwoStoryOffice, t1 + 1.0, 11, 20);
    let cfg = flight.config();
    let mut vio = Vio::new(cfg.clone(), flight.fx).unwrap();
    let dark = if std::env::var("VIO_NODARK").is_ok() { vec![] } else { vec![(8.0, 8.95), (13.0, 15.55)] };
    let nf = std::env::var("VIO_NF").is_ok();
    let run = run(&mut vio, &flight, (t0, t1), nf, Vector3::zeros(), if nf { 0.0 } else { 1.0 }, &dark, (200.0, 11));
    let c = vio.counters();
    eprintln!("counters {c:?}, status {:?}", vio.status());
    if !dark.is_empty() {
        assert_eq!(c.initializations, 2, "{c:?}");
        assert!(c.untracked_keyframes >= 3, "{c:?}");
        // Status through the dark stretches.
        let statuses = |a: f64, b: f64| -> Vec<&str> {
            run.iter().filter(|(e, _)| e.time_s >= a && e.time_s <= b).map(|(e, _)| e.status.name()).collect()
        };
        assert!(statuses(8.1, 8.95).iter().all(|s| *s == "degraded"), "{:?}", statuses(8.1, 8.95));
        assert!(statuses(9.5, 12.9).iter().all(|s| *s == "ok"), "{:?}", statuses(9.5, 12.9));
        assert!(statuses(13.1, 15.5).iter().all(|s| *s == "degraded"), "{:?}", statuses(13.1, 15.5));
        eprintln!("statuses 13-21 s: {:?}", statuses(13.0, 21.0));
        assert_eq!(run.last().map(|(e, _)| e.status.name()), Some("ok"));
    }
    // ATE with SE(3) alignment over every keyframe estimate.
    let (ate, errs) = ate_se3(&run);

    let path_m: f64 = run.windows(2).map(|w| (w[1].1.position - w[0].1.position).norm()).sum();
    // NEES (3-dim position) in the first keyframe's gauge: the world's yaw and origin are the
    // first keyframe's body yaw and position.
    let (e0, s0) = &run[0];
    let r0 = s0.world_from_body.to_rotation_matrix();
    let q0 = e0.orientation.to_rotation_matrix();
    let g_from_truth = rz(yaw_of(q0.matrix()) - yaw_of(r0.matrix()));
    let to_gauge = |p: &Vector3<f64>| g_from_truth * (p - s0.position) + e0.position_m;
    // The step between consecutive keyframes against the true step (in the estimate's yaw).
    let (largest_step, step_at_s) = run
        .windows(2)
        .map(|w| {
            (
                ((w[1].0.position_m - w[0].0.position_m) - g_from_truth * (w[1].1.position - w[0].1.position)).norm(),
                w[1].0.time_s,
            )
        })
        .fold((0.0, 0.0), |a, b| if b.0 > a.0 { b } else { a });
    if std::env::var("VIO_DEBUG").is_ok() {
        for ((e, s), err) in run.iter().zip(&errs) {
            let g = to_gauge(&s.position) - e.position_m;
            eprintln!(
                "{:.1} {} aligned {err:.3} gauge {:.3} {:.3} {:.3} |v| {:.2}",
                e.time_s,
                e.status.name(),
                g.x,
                g.y,
                g.z,
                s.velocity.norm()
            );
        }
    }
    let (mut nees_sum, mut nees_n) = (0.0, 0);
    for (e, s) in &run {
        if let Some(p) = e.position_covariance_m2
            && let Some(inv) = p.try_inverse()
        {
            let d = to_gauge(&s.position) - e.position_m;
            nees_sum += (d.transpose() * inv * d)[(0, 0)];
            nees_n += 1;
        }
    }
    let nees = nees_sum / f64::from(nees_n);
    let final_err = run.last().map(|(e, s)| (to_gauge(&s.position) - e.position_m).norm()).unwrap();
    eprintln!(
        "indoor VIO: {} keyframes over {path_m:.1} m; ATE (SE(3)) {ate:.3} m, max {:.3} m; final error \
         {final_err:.3} m = {:.2} % of distance; mean position NEES {nees:.2} over {nees_n}; largest step error {largest_step:.3} m at {step_at_s:.1} s",
        run.len(),
        errs.iter().copied().fold(0.0, f64::max),
        100.0 * final_err / path_m
    );
    assert!(path_m > 4.0, "{path_m}");
    assert!(ate < 0.15, "ATE {ate} m");
    assert!(final_err / path_m < 0.04, "drift {final_err} m over {path_m} m");
    // Overconfident (no first-estimate Jacobians in the marginalization): the band is wide.
    assert!(nees > 1.0 && nees < 40.0, "NEES {nees}");
    assert!(largest_step < 0.05, "a jump of {largest_step} m at {step_at_s} s");
    // TUM export for evo_ape (when the project venv has it).
    let dir = std::env::temp_dir().join(format!("chiro-vio-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let est: Vec<_> = run.iter().map(|(e, _)| (e.time_s, e.position_m, e.orientation)).collect();
    let gt: Vec<_> = run.iter().map(|(e, s)| (e.time_s, s.position, s.world_from_body)).collect();
    write_tum(&dir.join("est.tum"), &est);
    write_tum(&dir.join("gt.tum"), &gt);
    let evo = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.venv/bin/evo_ape");
    if evo.exists() {
        let out = std::process::Command::new(&evo)
            .args(["tum", "gt.tum", "est.tum", "-a", "--no_warnings"])
            .current_dir(&dir)
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        let rmse: f64 = text
            .lines()
            .find_map(|l| l.trim().strip_prefix("rmse").map(|v| v.trim().parse().unwrap()))
            .unwrap_or_else(|| panic!("no rmse in evo_ape output: {text}"));
        eprintln!("evo_ape -a: rmse {rmse:.4} m (ours {ate:.4} m)");
        assert!((rmse - ate).abs() < 1e-3, "evo_ape {rmse} vs {ate}");
    } else {
        eprintln!("SKIP evo_ape check: {} not found", evo.display());
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The driver's `vio` mode: built with `Driver::with_vio`, fed IMU and features, initializes;
/// camera frames to a features-only VIO and GNSS epochs are handled.
#[test]
fn driver_vio_mode() {
    use crate::driver::{Driver, DriverConfig, DriverMode};
    assert!(Driver::new(DriverConfig { mode: DriverMode::Vio, ..DriverConfig::default() }).is_err());
    let flight = Flight::new(Scenario::Apartment, 8.0, 5, 30);
    let vio = Vio::new(flight.config(), flight.fx).unwrap();
    assert!(Driver::with_vio(DriverConfig::default(), Vio::new(flight.config(), flight.fx).unwrap()).is_err());
    let mut d = Driver::with_vio(DriverConfig { mode: DriverMode::Vio, ..DriverConfig::default() }, vio).unwrap();
    assert_eq!(d.status().name(), "initializing");
    let mut imu = ImuSimulator::new(flight.sim.config().imu, 200.0, true, 1);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut estimates = 0;
    for k in 0..=600 {
        let t = 4.0 + k as f64 * 0.005;
        let state = flight.sim.trajectory().state(t);
        let (s, _) = imu.sample(Stamp::from_nanos((t * 1e9).round() as i64), &state);
        assert!(d.push_imu(t, s.accel.0, s.gyro.0).unwrap().is_none());
        if k % 20 == 0
            && let Some(e) = d.push_features(t, &flight.observe(t, 0.0, &mut rng)).unwrap()
        {
            let err = (e.position_m - d.predict(t).unwrap().0).norm();
            assert!(err < 1e-9);
            estimates += 1;
        }
    }
    assert!(d.is_running(), "{:?}", d.status());
    assert_eq!(d.status().name(), "ok");
    assert!(estimates >= 3);
    assert!(d.push_imu(1.0, Vector3::zeros(), Vector3::zeros()).is_err());
    assert!(d.push_features(1.0, &[]).is_err());
    let rgb = vec![0u8; 3 * 4 * 4];
    let view = chiro_types::ImageView::<chiro_types::Rgb8>::new(4, 4, 12, &rgb).unwrap();
    assert!(matches!(d.push_frame(Stamp::from_nanos(20_000_000_000), &view, None), Err(InputError::NoCamera)));
}

/// What a driver run on the outdoor-to-indoor flight measured (world frame, no alignment).
#[derive(Debug, Clone, Copy)]
struct DoorRun {
    /// Keyframes in the world frame, outdoors and indoors.
    outdoor: usize,
    indoor: usize,
    /// Circular-mean heading error of the world orientations outdoors, rad.
    heading_err_rad: f64,
    /// ψ: the alignment's fit (loose) or the window's (tight), rad.
    psi_rad: f64,
    /// ATE RMSE without alignment, m.
    ate_out_m: f64,
    ate_in_m: f64,
    /// Largest keyframe-step error within ±3 s of the door, m.
    door_step_m: f64,
    /// Indoor error growth over the indoor distance.
    drift_m: f64,
    path_in_m: f64,
    /// First keyframe in the world frame, s of flight.
    first_world_s: f64,
}

/// The outdoor-to-indoor flight through [`crate::driver::Driver`] in `Vio` mode: IMU, features
/// and the simulated GNSS epochs (push_epoch + poll) on the sim's stamp scale.
fn door_run(tight: bool, dir: &std::path::Path) -> (DoorRun, crate::vio::gnss_fusion::VioGnssCounters, VioCounters) {
    use crate::driver::{Driver, DriverConfig, DriverMode};
    use crate::gnss::EphemerisStore;
    let (t0, t1) = (0.5, 34.0);
    let flight = Flight::new(Scenario::OutdoorToIndoor, t1 + 1.0, 5, 20);
    let sim = &flight.sim;
    let inside = |t: f64| sim.scene().is_inside(&sim.trajectory().state(t).position);
    let t_door = (0..=((t1 * 10.0) as usize)).map(|k| k as f64 * 0.1).find(|t| inside(*t)).expect("goes indoors");
    let mut store = EphemerisStore::new();
    let nav = chiro_sim::gnss::builtin_nav().unwrap();
    store.klobuchar = nav.ionosphere;
    for e in nav.ephemerides {
        store.insert(e);
    }
    let epochs: Vec<(f64, chiro_types::gnss::ObservationEpoch)> = sim
        .samples()
        .filter_map(|s| match s {
            chiro_sim::SimSample::Gnss(g) => {
                Some(((g.stamp.as_nanos() - sim.start_stamp().as_nanos()) as f64 * 1e-9, g.observations))
            }
            _ => None,
        })
        .take_while(|(t, _)| *t <= t1)
        .collect();
    let mut cfg = flight.config();
    cfg.gnss.tightly_coupled = tight;
    let vio = Vio::new(cfg, flight.fx).unwrap();
    let dcfg = DriverConfig { mode: DriverMode::Vio, origin: Some(*sim.enu().origin()), ..DriverConfig::default() };
    let mut d = Driver::with_vio(dcfg, vio).unwrap();
    // The camera stamp scale: UTC seconds since the Unix epoch.
    let base_s = sim.start_stamp().as_secs_f64();
    let imu_rate_hz = 200.0;
    let mut imu = ImuSimulator::new(sim.config().imu, imu_rate_hz, false, 5);
    let mut rng = ChaCha8Rng::seed_from_u64(5 + 7);
    let steps = (FRAME_DT_S * imu_rate_hz).round() as usize;
    let frames = ((t1 - t0) / FRAME_DT_S).round() as usize;
    let mut next_epoch = 0;
    // (flight time, estimate, truth)
    let mut rows: Vec<(f64, Estimate, chiro_sim::BodyState)> = Vec::new();
    for f in 0..=frames {
        let tf = t0 + f as f64 * FRAME_DT_S;
        for s in (if f == 0 { steps } else { 1 })..=steps {
            let t = tf - FRAME_DT_S + s as f64 / imu_rate_hz;
            let state = sim.trajectory().state(t);
            let (sample, _) = imu.sample(Stamp::from_nanos((t * 1e9).round() as i64), &state);
            d.push_imu(base_s + t, sample.accel.0, sample.gyro.0).unwrap();
        }
        while let Some((te, e)) = epochs.get(next_epoch)
            && *te <= tf
        {
            next_epoch += 1;
            d.push_epoch(e).unwrap();
            assert!(d.poll(&store).unwrap().is_empty(), "VIO estimates come from the keyframes");
        }
        if let Some(e) = d.push_features(base_s + tf, &flight.observe(tf, 1.0, &mut rng)).unwrap() {
            // Before the first fit: the odometry frame, and the driver says so.
            assert_eq!(e.geodetic.is_some(), d.world().is_some(), "at {tf} s");
            assert!((e.time_s - base_s - tf).abs() < 1e-6, "on the camera stamp scale");
            if e.geodetic.is_some() {
                rows.push((tf, e, sim.trajectory().state(tf)));
            }
        }
    }
    let gc = d.vio_gnss_counters().unwrap();
    let vc = d.vio().unwrap().counters();
    let psi = if tight {
        d.vio().unwrap().gnss_coupling().expect("coupled outdoors").1
    } else {
        d.gnss_alignment().expect("aligned outdoors").yaw_rad
    };
    let out: Vec<_> = rows.iter().filter(|r| r.0 < t_door).collect();
    let inn: Vec<_> = rows.iter().filter(|r| r.0 >= t_door).collect();
    let rms = |v: &[&(f64, Estimate, chiro_sim::BodyState)]| {
        (v.iter().map(|r| (r.1.position_m - r.2.position).norm_squared()).sum::<f64>() / v.len().max(1) as f64).sqrt()
    };
    let (mut sx, mut cx) = (0.0, 0.0);
    for r in &out {
        let dq = r.1.orientation * r.2.world_from_body.inverse();
        let m = dq.to_rotation_matrix();
        let yaw = m[(1, 0)].atan2(m[(0, 0)]);
        sx += yaw.sin();
        cx += yaw.cos();
    }
    let mut door_step: f64 = 0.0;
    for w in rows.windows(2) {
        if (w[1].0 - t_door).abs() <= 3.0 {
            door_step =
                door_step.max(((w[1].1.position_m - w[0].1.position_m) - (w[1].2.position - w[0].2.position)).norm());
        }
    }
    let path_in: f64 = inn.windows(2).map(|w| (w[1].2.position - w[0].2.position).norm()).sum();
    let err = |r: &(f64, Estimate, chiro_sim::BodyState)| r.1.position_m - r.2.position;
    let drift = match (inn.first(), inn.last()) {
        (Some(a), Some(b)) => (err(b) - err(a)).norm(),
        _ => f64::NAN,
    };
    let name = if tight { "tight" } else { "loose" };
    write_tum(
        &dir.join(format!("door_{name}_est.tum")),
        &rows.iter().map(|r| (r.1.time_s, r.1.position_m, r.1.orientation)).collect::<Vec<_>>(),
    );
    write_tum(
        &dir.join(format!("door_{name}_gt.tum")),
        &rows.iter().map(|r| (r.1.time_s, r.2.position, r.2.world_from_body)).collect::<Vec<_>>(),
    );
    let run = DoorRun {
        outdoor: out.len(),
        indoor: inn.len(),
        heading_err_rad: sx.atan2(cx),
        psi_rad: psi,
        ate_out_m: rms(&out),
        ate_in_m: rms(&inn),
        door_step_m: door_step,
        drift_m: drift,
        path_in_m: path_in,
        first_world_s: rows.first().map_or(f64::NAN, |r| r.0),
    };
    eprintln!(
        "{} (door at {t_door:.1} s): {run:?}; indoor drift {:.2} %; GNSS {gc:?}; VIO {vc:?}",
        if tight { "tight" } else { "loose" },
        100.0 * drift / path_in
    );
    (run, gc, vc)
}

/// Loose (alignment only) against tight (GNSS factors in the visual window) on the simulated
/// outdoor-to-indoor flight, both through the driver: the world trajectory is GNSS-anchored
/// outdoors, carried by VIO indoors, without a jump at the door.
#[test]
fn driver_vio_gnss_loose_vs_tight_on_the_outdoor_to_indoor_flight() {
    // TUM files of both world trajectories (and the truth) for evo_ape, no alignment.
    let keep = std::env::var_os("VIO_TUM_DIR").map(std::path::PathBuf::from);
    let dir = keep.clone().unwrap_or_else(|| std::env::temp_dir().join(format!("chiro-door-{}", std::process::id())));
    std::fs::create_dir_all(&dir).unwrap();
    // The two runs side by side (each its own flight, VIO and driver).
    let ((loose, lg, _), (tight, tg, tv)) = std::thread::scope(|scope| {
        let l = scope.spawn(|| door_run(false, &dir));
        let t = door_run(true, &dir);
        (l.join().unwrap(), t)
    });
    for (name, r, g) in [("loose", &loose, &lg), ("tight", &tight, &tg)] {
        assert!(r.outdoor > 20 && r.indoor > 20, "{name}: {r:?}");
        assert!(g.aligned >= 5 && g.pdop_rejected + g.no_fix > 0, "{name}: {g:?}");
        assert!(r.heading_err_rad.abs() < 0.06, "{name}: heading error {} rad", r.heading_err_rad);
        assert!(r.ate_out_m < 0.6 && r.ate_in_m < 0.8, "{name}: ATE {} / {} m", r.ate_out_m, r.ate_in_m);
        assert!(r.door_step_m < 0.03, "{name}: door step {} m", r.door_step_m);
        assert!(r.drift_m / r.path_in_m < 0.03, "{name}: drift {} over {} m", r.drift_m, r.path_in_m);
        assert!(r.first_world_s < 20.0 && r.psi_rad.is_finite(), "{name}: aligned late: {r:?}");
    }
    // GNSS inside the solve places the trajectory better than the alignment's anchor alone.
    assert!(tight.ate_out_m < loose.ate_out_m && tight.ate_in_m < loose.ate_in_m, "{tight:?} vs {loose:?}");
    assert_eq!(lg.tight_epochs, 0);
    // Cross-check of the ATE with evo (when the project venv has it): no alignment.
    let evo = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.venv/bin/evo_ape");
    for (name, r) in [("loose", &loose), ("tight", &tight)] {
        let n = (r.outdoor + r.indoor) as f64;
        let ours = ((r.outdoor as f64 * r.ate_out_m.powi(2) + r.indoor as f64 * r.ate_in_m.powi(2)) / n).sqrt();
        if !evo.exists() {
            eprintln!("SKIP evo_ape check: {} not found", evo.display());
            break;
        }
        let out = std::process::Command::new(&evo)
            .args(["tum", &format!("door_{name}_gt.tum"), &format!("door_{name}_est.tum"), "--no_warnings"])
            .current_dir(&dir)
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        let rmse: f64 = text
            .lines()
            .find_map(|l| l.trim().strip_prefix("rmse").map(|v| v.trim().parse().unwrap()))
            .unwrap_or_else(|| panic!("no rmse in evo_ape output: {text}"));
        eprintln!("{name}: evo_ape (no alignment) rmse {rmse:.4} m, ours {ours:.4} m");
        assert!((rmse - ours).abs() < 1e-3, "{name}: evo_ape {rmse} vs {ours}");
    }
    if keep.is_none() {
        let _ = std::fs::remove_dir_all(&dir);
    }
    assert!(tg.tight_epochs >= 5 && tv.gnss_epochs_attached >= 5, "{tg:?} {tv:?}");
}

/// GNSS in the driver's `vio` mode on bad input: an epoch without a time or not after the
/// previous one is refused (the driver unchanged), epochs with NaN/inf measurements or without
/// ephemerides give no fix and no panic, an epoch ahead of the IMU waits for it.
#[test]
fn driver_vio_gnss_bad_epochs_are_refused_or_counted() {
    use crate::driver::{Driver, DriverConfig, DriverMode};
    use crate::gnss::EphemerisStore;
    use chiro_types::gnss::{ObservationEpoch, SatObservation, Signal};
    use chiro_types::time::GpsTime;
    let vio = Vio::new(VioConfig::default(), 500.0).unwrap();
    let mut d = Driver::with_vio(DriverConfig { mode: DriverMode::Vio, ..DriverConfig::default() }, vio).unwrap();
    let t0 = 1.4e9;
    let base_s = GpsTime::from_secs_since_epoch(t0).unwrap().to_stamp().as_secs_f64();
    for k in 0..300 {
        d.push_imu(base_s + k as f64 * 0.01, Vector3::new(0.0, 0.0, 9.81), Vector3::zeros()).unwrap();
    }
    let nav = chiro_sim::gnss::builtin_nav().unwrap();
    let mut store = EphemerisStore::new();
    store.klobuchar = nav.ionosphere;
    let sats: Vec<_> = nav.ephemerides.iter().map(|e| e.sat).collect();
    for e in nav.ephemerides {
        store.insert(e);
    }
    let epoch = |s: f64, pr: f64, dop: f64| ObservationEpoch {
        time: GpsTime::from_secs_since_epoch(t0 + s),
        observations: sats
            .iter()
            .take(8)
            .map(|sat| SatObservation {
                pseudorange_m: Some(pr),
                doppler_hz: Some(dop),
                cn0_dbhz: Some(45.0),
                ..SatObservation::new(*sat, Signal::L1C)
            })
            .collect(),
    };
    d.push_epoch(&epoch(0.5, f64::NAN, f64::INFINITY)).unwrap();
    assert!(matches!(d.push_epoch(&epoch(0.5, 2.2e7, 0.0)), Err(InputError::NotIncreasing { .. })));
    assert!(matches!(d.push_epoch(&ObservationEpoch { time: None, observations: vec![] }), Err(InputError::NoTime)));
    d.push_epoch(&epoch(1.0, 2.2e7, 0.0)).unwrap();
    d.push_epoch(&epoch(2.0, 1e300, f64::NAN)).unwrap();
    d.push_epoch(&epoch(9.0, 2.2e7, 0.0)).unwrap();
    assert!(d.poll(&store).unwrap().is_empty());
    assert!(d.poll(&EphemerisStore::new()).unwrap().is_empty());
    let c = d.vio_gnss_counters().unwrap();
    assert_eq!(c.epochs, 3, "the epoch at 9 s waits for the IMU: {c:?}");
    assert_eq!(c.aligned, 0, "{c:?}");
    assert!(d.world().is_none() && d.gnss_alignment().is_none());
}

/// `chiro demo`'s VIO on its flight: the outdoor-to-indoor scenario (seed 0, 40 s) rendered at
/// 160×120, colour + measured depth (u16 mm) through the front end, the 200 Hz IMU and the GNSS
/// epochs through [`crate::driver::Driver`] in `Vio` mode, in the demo's order, with the demo's
/// settings and [`VioConfig::imu_start`]. Outdoors at this resolution only 3–12 features a
/// frame have depth (the façade is beyond the 8 m range), so the alignment start, which tracks
/// 8 keyframes by their depth points, restarted 39 times and ran from 16.2 s (66 of 401 frames
/// with a pose). Started from the IMU at rest, the window runs from the first frame.
#[test]
fn imu_start_on_the_rendered_outdoor_to_indoor_flight_at_160x120() {
    use crate::driver::{Driver, DriverConfig, DriverMode};
    use crate::gnss::{EphemerisStore, SppConfig};
    use chiro_sim::SimSample;
    let config = SimConfig {
        scenario: Scenario::OutdoorToIndoor,
        seed: 0,
        duration_s: 40.0,
        width: 160,
        height: 120,
        ..SimConfig::default()
    };
    let sim = Simulation::new(config).unwrap();
    let n = sim.config().imu;
    // The demo's `vio_config()` at 160 px: its grid and corner score scaled from 320 px with
    // the small-image tracking (`for_image_width`), the IMU start, 8 tracked landmarks for "ok".
    let front_end =
        FrontEndConfig { grid_cell_px: 16, min_corner_score: 0.5, ..FrontEndConfig::default() }.for_image_width(160);
    let cfg = VioConfig {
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
        body_from_camera: body_from_camera(),
        min_tracked: 8,
        imu_start: Some(ImuStartConfig::default()),
        ..VioConfig::default()
    };
    let vio = Vio::with_camera(cfg, *sim.camera()).unwrap();
    let spp = SppConfig { max_pdop: Some(8.0), max_residual_rms_m: Some(15.0), ..SppConfig::default() };
    let dcfg =
        DriverConfig { mode: DriverMode::Vio, spp, origin: Some(*sim.enu().origin()), ..DriverConfig::default() };
    let mut drv = Driver::with_vio(dcfg, vio).unwrap();
    let nav = chiro_sim::gnss::builtin_nav().unwrap();
    let mut store = EphemerisStore::new();
    for e in &nav.ephemerides {
        store.insert(*e);
    }
    store.klobuchar = nav.ionosphere;
    let t_start = sim.start_stamp().as_secs_f64();
    let (mut frames, mut predicted) = (0usize, 0usize);
    let mut first_ok: Option<f64> = None;
    let mut kf_ok = 0usize;
    let mut pairs: (Vec<Vector3<f64>>, Vec<Vector3<f64>>) = (Vec::new(), Vec::new());
    for sample in sim.samples() {
        match sample {
            SimSample::Imu(i) => {
                drv.push_imu(i.stamp.as_secs_f64(), i.accel.0, i.gyro.0).unwrap();
                drv.poll(&store).unwrap();
            }
            SimSample::Gnss(g) => drv.push_epoch(&g.observations).unwrap(),
            SimSample::Camera(frame) => {
                frames += 1;
                let ts = frame.stamp.as_secs_f64();
                let bytes = frame.depth_mm_bytes();
                let depth = DepthInput::Mm(frame.depth_view(&bytes).unwrap());
                if let Some(e) = drv.push_frame(frame.stamp, &frame.rgb_view().unwrap(), Some(depth)).unwrap() {
                    kf_ok += usize::from(e.status == Status::Ok);
                }
                if drv.status() == &Status::Ok {
                    first_ok.get_or_insert(ts - t_start);
                }
                if drv.predict(ts).is_some() {
                    predicted += 1;
                }
                // The odometry frame's pose (before and after the GNSS fit) against the truth.
                if let Some(x) = drv.vio().and_then(|v| v.predict(ts)) {
                    pairs.0.push(x.position);
                    pairs.1.push(sim.trajectory().state(ts - t_start).position);
                }
            }
            SimSample::Truth(_) => {}
        }
    }
    let c = drv.vio().unwrap().counters();
    let ate = crate::align::ate_rmse_se3_m(&pairs.0, &pairs.1).unwrap();
    let coverage = predicted as f64 / frames as f64;
    eprintln!(
        "160x120 door flight, IMU start: first ok {first_ok:?} s, {predicted}/{frames} frames with a pose, \
         {kf_ok}/{} keyframes ok, SE(3) ATE {ate:.3} m, world frame {}; {c:?}",
        c.keyframes,
        drv.world().is_some()
    );
    assert!(first_ok.is_some_and(|t| t < 3.0), "first ok at {first_ok:?} s");
    assert!(c.initializations <= 2 && c.init_restarts == 0, "{c:?}");
    assert!(coverage >= 0.9, "{predicted} of {frames} frames with a pose");
    assert!(kf_ok as f64 >= 0.8 * c.keyframes as f64, "{kf_ok} of {} keyframes ok", c.keyframes);
    assert!(ate < 0.5, "SE(3) ATE {ate} m");
    assert!(drv.world().is_some(), "the GNSS-VI alignment has a fit");
}

/// [`VioConfig::imu_start`] at rest: 0.5 s of a tilted, still IMU with a gyro bias, then one
/// keyframe: the window starts there with roll and pitch from the accelerometer, zero velocity
/// and the mean gyro as its bias; an IMU that moves gets the gyro bias 0.
#[test]
fn imu_start_at_rest_takes_gravity_and_gyro_bias_from_the_imu() {
    let g = 9.80665;
    let tilt = Rotation3::from_euler_angles(0.05, -0.08, 0.7);
    let bias = Vector3::new(0.004, -0.003, 0.002);
    let cfg = VioConfig {
        window: WindowConfig { gravity_mps2: g, ..VioConfig::default().window },
        imu_start: Some(ImuStartConfig::default()),
        ..VioConfig::default()
    };
    let mut vio = Vio::new(cfg.clone(), 300.0).unwrap();
    // At rest the specific force is gravity's reaction, +g up, in the body frame.
    let f_body = tilt.inverse() * Vector3::new(0.0, 0.0, g);
    for k in 0..=100 {
        vio.push_imu(k as f64 * 0.005, f_body, bias).unwrap();
    }
    let obs: Vec<FeatureObservation> = (0..20)
        .map(|i| FeatureObservation {
            depth_m: Some(2.0),
            ..FeatureObservation::new(i, Vector2::new(0.01 * i as f64 - 0.1, 0.005 * i as f64))
        })
        .collect();
    let e = vio.push_features(0.5, &obs).unwrap().expect("the window starts at the first keyframe");
    assert_eq!(vio.counters().initializations, 1);
    assert!(vio.window().is_some() && vio.predict(0.5).is_some());
    assert_eq!(e.status.name(), "initializing", "{:?}", e.status);
    // Roll and pitch: the estimate's up axis in the body frame is the true one.
    let up_est = e.orientation.inverse() * Vector3::z();
    let up_true = tilt.inverse() * Vector3::z();
    assert!(up_est.angle(&up_true) < 1e-6, "tilt error {} rad", up_est.angle(&up_true));
    assert!(e.velocity_mps.norm() < 1e-6 && e.position_m.norm() < 1e-6, "{e:?}");
    assert!((e.bias.gyro - bias).norm() < 1e-9, "{:?}", e.bias.gyro);
    // Moving (a 1 m/s² sway): no gyro bias taken from it.
    let mut vio = Vio::new(cfg, 300.0).unwrap();
    for k in 0..=100 {
        let sway = Vector3::new((k as f64 * 0.2).sin(), 0.0, 0.0);
        vio.push_imu(k as f64 * 0.005, f_body + sway, bias).unwrap();
    }
    let e = vio.push_features(0.5, &obs).unwrap().unwrap();
    assert_eq!(e.bias.gyro, Vector3::zeros());
    assert!(e.status.reason().contains("not at rest"), "{:?}", e.status);
    assert!(
        VioConfig { imu_start: Some(ImuStartConfig { window_s: 0.0, ..Default::default() }), ..VioConfig::default() }
            .validate()
            .is_err()
    );
}

/// [`VioConfig::imu_start`] on the indoor flight (synthetic landmarks, noisy IMU, 1 px) with
/// the same dark stretches as [`indoor_flight_ate_nees_drift_and_recovery`]: the 1 s one is
/// bridged by the IMU, the 2.6 s one restarts the window at once from the IMU-propagated
/// state (no keyframe without an estimate, no jump), and the trajectory stays on the truth.
#[test]
fn imu_start_restarts_from_the_imu_after_a_long_dark_stretch() {
    let (t0, t1) = (1.0, 21.0);
    let flight = Flight::new(Scenario::TwoStoryOffice, t1 + 1.0, 11, 20);
    let cfg = VioConfig { imu_start: Some(ImuStartConfig::default()), ..flight.config() };
    let mut vio = Vio::new(cfg, flight.fx).unwrap();
    let dark = [(8.0, 8.95), (13.0, 15.55)];
    let run = run(&mut vio, &flight, (t0, t1), false, Vector3::zeros(), 1.0, &dark, (200.0, 11));
    let c = vio.counters();
    let statuses = |a: f64, b: f64| -> Vec<&str> {
        run.iter().filter(|(e, _)| e.time_s >= a && e.time_s <= b).map(|(e, _)| e.status.name()).collect()
    };
    let (ate, _) = ate_se3(&run);
    let largest_step = run
        .windows(2)
        .map(|w| ((w[1].0.position_m - w[0].0.position_m).norm() - (w[1].1.position - w[0].1.position).norm()).abs())
        .fold(0.0, f64::max);
    eprintln!("IMU start, indoor flight: {c:?}; ATE {ate:.3} m; largest step error {largest_step:.3} m");
    assert_eq!(c.initializations, 2, "{c:?}");
    assert_eq!(c.init_restarts + c.alignment_failures, 0, "{c:?}");
    // One estimate per keyframe from the first frame on (t0 to t1 at 0.3 s, the dark ones too).
    assert_eq!(run.len() as u64, c.keyframes, "{c:?}");
    assert!(statuses(8.1, 8.95).iter().all(|s| *s == "degraded"), "{:?}", statuses(8.1, 8.95));
    assert!(statuses(9.5, 12.9).iter().all(|s| *s == "ok"), "{:?}", statuses(9.5, 12.9));
    assert!(statuses(13.1, 15.5).iter().all(|s| *s == "degraded"), "{:?}", statuses(13.1, 15.5));
    assert!(statuses(17.0, 21.0).iter().all(|s| *s == "ok"), "{:?}", statuses(17.0, 21.0));
    assert!(ate < 0.15, "ATE {ate} m");
    assert!(largest_step < 0.05, "a jump of {largest_step} m");
}

/// An 8 s dark stretch (9–17 s) with the IMU start: the IMU-only estimates stop once the
/// VIO has dead reckoned for `max_dead_reckoning_s` (5 s), and they come back with tracking.
#[test]
fn dead_reckoning_beyond_the_bound_gives_no_estimate() {
    let (t0, t1) = (1.0, 24.0);
    let flight = Flight::new(Scenario::TwoStoryOffice, t1 + 1.0, 11, 20);
    let cfg = VioConfig { imu_start: Some(ImuStartConfig::default()), ..flight.config() };
    assert_eq!(cfg.max_dead_reckoning_s, 5.0);
    let mut vio = Vio::new(cfg, flight.fx).unwrap();
    let dark = [(9.0, 17.0)];
    let run = run(&mut vio, &flight, (t0, t1), false, Vector3::zeros(), 1.0, &dark, (200.0, 11));
    let c = vio.counters();
    let times: Vec<f64> = run.iter().map(|(e, _)| e.time_s).collect();
    let statuses = |a: f64, b: f64| -> Vec<&str> {
        run.iter().filter(|(e, _)| e.time_s >= a && e.time_s <= b).map(|(e, _)| e.status.name()).collect()
    };
    eprintln!("dead reckoning: {c:?}; statuses 17-24 s {:?}", statuses(17.0, 24.0));
    // Keyframes every 0.3 s from 1 s: the last tracked one is at 8.8 s, so the estimates of
    // 9.1–13.6 s are given (degraded) and those of 13.9–16.9 s withheld, with the one of 17.2 s:
    // the window restarts there and has no tracked landmark yet.
    assert!(statuses(9.1, 13.7).len() >= 15 && statuses(9.1, 13.7).iter().all(|s| *s == "degraded"));
    assert!(!times.iter().any(|t| (13.85..=17.25).contains(t)), "{times:?}");
    assert_eq!(c.withheld_keyframes, 12, "{c:?}");
    assert_eq!(run.len() as u64 + c.withheld_keyframes, c.keyframes, "{c:?}");
    // Tracking again after the dark stretch, from the propagated state.
    assert!(statuses(19.0, 24.0).iter().all(|s| *s == "ok"), "{:?}", statuses(19.0, 24.0));
}

#[test]
fn max_dead_reckoning_must_be_positive_or_infinite() {
    let bad = |v: f64| VioConfig { max_dead_reckoning_s: v, ..VioConfig::default() }.validate().is_err();
    assert!(bad(0.0) && bad(-1.0) && bad(f64::NAN));
    assert!(!bad(f64::INFINITY) && !bad(5.0));
}
