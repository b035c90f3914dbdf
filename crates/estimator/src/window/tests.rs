//! Window tests: Jacobians against finite differences, marginalization against the full batch,
//! and noise-free / noisy / outage runs on a synthetic IMU + GNSS drive.

use super::*;
use crate::so3;
use chiro_types::geo::{EnuFrame, Geodetic};
use nalgebra::{DMatrix, DVector, Matrix3, Rotation3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Compares a factor's analytic Jacobians with central differences on the manifold.
fn check_jacobians(f: &dyn Factor, values: &Values, step: f64, tol: f64) {
    let lin = f.linearize(values).unwrap();
    assert_eq!(lin.residual.len(), f.dim());
    assert_eq!(lin.jacobians.len(), f.keys().len());
    for (k, key) in f.keys().iter().enumerate() {
        let v = *values.get(*key).unwrap();
        assert_eq!(lin.jacobians[k].shape(), (f.dim(), v.dim()));
        for d in 0..v.dim() {
            let mut delta = vec![0.0; v.dim()];
            let eval = |h: f64, delta: &mut Vec<f64>| {
                delta[d] = h;
                let mut moved = values.clone();
                moved.set(*key, v.retract(delta));
                f.linearize(&moved).unwrap().residual
            };
            let fd = (eval(step, &mut delta) - eval(-step, &mut delta)) / (2.0 * step);
            let an = lin.jacobians[k].column(d);
            let err = (&fd - an).norm();
            let scale = fd.norm().max(1.0);
            assert!(err < tol * scale, "{:?} key {k} coord {d}: analytic {an} vs numeric {fd}", f.kind());
        }
    }
}

fn random_nav(rng: &mut ChaCha8Rng, scale: f64) -> NavState {
    let mut v = || Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
    NavState { rotation: so3::exp(&v()), velocity: v() * scale, position: v() * scale * 10.0 }
}

fn geometry() -> GnssGeometry {
    GnssGeometry {
        anchor: EnuFrame::new(Geodetic::from_deg(35.7, 139.5, 60.0)),
        lever_arm_body_m: Vector3::new(0.1, -0.05, 0.3),
    }
}

/// A satellite at `az`, `el` about 22,000 km away from the anchor, moving at 3.9 km/s.
fn satellite(geo: &GnssGeometry, az: f64, el: f64, k: f64) -> SatelliteTerms {
    let dir_enu = Vector3::new(az.sin() * el.cos(), az.cos() * el.cos(), el.sin());
    let ecef_from_enu = geo.anchor.enu_from_ecef().transpose();
    let position = geo.anchor.origin_ecef() + ecef_from_enu * dir_enu * 2.2e7;
    let along = ecef_from_enu * Vector3::new(az.cos(), -az.sin(), 0.3 * k).normalize();
    SatelliteTerms {
        position,
        velocity: along * 3.9e3,
        clock_m: 1e4 * k,
        clock_drift_mps: 0.01 * k,
        atmosphere_m: 3.0 + k,
    }
}

fn imu_preintegration(seed: u64) -> Preintegrated {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut p = Preintegrated::new(ImuNoise::default(), ImuBias::default());
    for _ in 0..100 {
        let a = Vector3::new(rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0), 9.81);
        let w = Vector3::new(rng.random_range(-0.5..0.5), rng.random_range(-0.5..0.5), rng.random_range(-0.5..0.5));
        p.integrate(&a, &w, 0.005).unwrap();
    }
    p
}

#[test]
fn factor_jacobians_match_finite_differences() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut values = Values::new();
    let n1 = values.insert(Variable::Nav(random_nav(&mut rng, 3.0)));
    let b1 = values.insert(Variable::Bias(ImuBias {
        accel: Vector3::new(0.05, -0.02, 0.1),
        gyro: Vector3::new(0.003, -0.001, 0.002),
    }));
    let n2 = values.insert(Variable::Nav(random_nav(&mut rng, 3.0)));
    let b2 = values.insert(Variable::Bias(ImuBias {
        accel: Vector3::new(0.04, -0.01, 0.12),
        gyro: Vector3::new(0.002, -0.002, 0.001),
    }));
    let c1 = values.insert(Variable::Clock(ClockState { bias_m: 1.2e4, drift_mps: 40.0 }));
    let c2 = values.insert(Variable::Clock(ClockState { bias_m: 1.3e4, drift_mps: 41.0 }));
    let yaw = values.insert(Variable::Yaw(0.7));
    let g = Vector3::new(0.0, 0.0, -9.81);
    let geo = geometry();

    let imu = ImuFactor::new(n1, b1, n2, b2, imu_preintegration(3), ImuNoise::default(), g).unwrap();
    check_jacobians(&imu, &values, 1e-6, 1e-5);
    let walk = BiasWalkFactor::new(b1, b2, 0.01, 1e-3).unwrap();
    check_jacobians(&walk, &values, 1e-6, 1e-7);
    let clock = ClockWalkFactor::new(c1, c2, 0.5, 0.1, 0.01).unwrap();
    check_jacobians(&clock, &values, 1e-3, 1e-7);
    let pos = PositionFactor::new(
        n1,
        Vector3::new(1.0, 2.0, 3.0),
        Vector3::new(0.5, 0.5, 1.0),
        geo.lever_arm_body_m,
        RobustKernel::None,
    )
    .unwrap();
    check_jacobians(&pos, &values, 1e-6, 1e-7);
    for k in 0..6 {
        let s = satellite(&geo, 0.9 * k as f64, 0.3 + 0.2 * k as f64, k as f64);
        let pr = PseudorangeFactor::new([n1, c1, yaw], geo, s, 2.2e7, 2.0, RobustKernel::None).unwrap();
        // Ranges of 2e7 m: a larger step keeps rounding (1e-16 × 2e7 / step) below the tolerance.
        check_jacobians(&pr, &values, 1e-3, 1e-5);
        let dop = DopplerFactor::new([n2, c2, yaw], geo, s, -300.0, 0.1, RobustKernel::None).unwrap();
        check_jacobians(&dop, &values, 1e-3, 1e-5);
    }
    let prior =
        PriorFactor::new(n2, Variable::Nav(random_nav(&mut rng, 1.0)), &[0.1, 0.1, 0.2, 1.0, 1.0, 1.0, 2.0, 2.0, 3.0])
            .unwrap();
    check_jacobians(&prior, &values, 1e-6, 1e-6);
    let jac = DMatrix::from_fn(5, 11, |r, c| ((r * 11 + c) as f64).sin());
    let marg = MarginalFactor::new(
        vec![n1, c1],
        vec![*values.get(n1).unwrap(), *values.get(c1).unwrap()],
        jac,
        DVector::from_element(5, 0.3),
    )
    .unwrap();
    // At its linearization point the fixed Jacobian is the exact one.
    check_jacobians(&marg, &values, 1e-6, 1e-6);
}

#[test]
fn robust_kernels_downweight_large_residuals() {
    for k in [RobustKernel::Huber(2.0), RobustKernel::Cauchy(2.0)] {
        let (rho_small, w_small) = k.evaluate(1.0);
        assert!((rho_small - 1.0).abs() < 0.2 && w_small > 0.7);
        let (rho_big, w_big) = k.evaluate(400.0);
        assert!(rho_big < 400.0 && w_big < 0.11, "{k:?}: {rho_big} {w_big}");
        // ρ′ is the derivative of ρ.
        let s = 30.0;
        let fd = (k.evaluate(s + 1e-6).0 - k.evaluate(s - 1e-6).0) / 2e-6;
        assert!((fd - k.evaluate(s).1).abs() < 1e-6);
    }
}

/// A linear problem (clocks under random walks, observed directly, plus scalars): marginalizing
/// the oldest variables one by one leaves exactly the batch estimate of the rest.
#[test]
fn marginalized_window_equals_full_batch_on_linear_problem() {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let build = |rng: &mut ChaCha8Rng| {
        let mut g = Graph::new();
        let mut clocks = Vec::new();
        let s = g.values.insert(Variable::Scalar(0.0));
        for k in 0..8 {
            let id = g.values.insert(Variable::Clock(ClockState::default()));
            let obs = ClockState { bias_m: 10.0 + k as f64 * 2.0 + rng.random_range(-1.0..1.0), drift_mps: 2.0 };
            g.add(Box::new(PriorFactor::new(id, Variable::Clock(obs), &[1.0, 5.0]).unwrap()));
            if let Some(prev) = clocks.last() {
                g.add(Box::new(ClockWalkFactor::new(*prev, id, 1.0, 0.5, 0.1).unwrap()));
            }
            clocks.push(id);
        }
        g.add(Box::new(PriorFactor::new(s, Variable::Scalar(rng.random_range(-1.0..1.0)), &[0.5]).unwrap()));
        (g, clocks)
    };
    let (mut batch, clocks) = build(&mut rng);
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let (mut window, _) = build(&mut rng);
    solver::solve(&mut batch, &SolverConfig::default()).unwrap();
    for (k, id) in clocks.iter().take(4).enumerate() {
        // Marginalize at a linearization point away from the optimum: the problem is linear,
        // so the prior is exact anyway.
        if k == 2 {
            solver::solve(&mut window, &SolverConfig::default()).unwrap();
        }
        assert!(marginal::marginalize(&mut window, &[*id]).unwrap().is_some());
        assert!(window.values.get(*id).is_none());
    }
    solver::solve(&mut window, &SolverConfig::default()).unwrap();
    for id in &clocks[4..] {
        let (a, b) = (batch.values.clock(*id).unwrap(), window.values.clock(*id).unwrap());
        assert!((a.bias_m - b.bias_m).abs() < 1e-9 && (a.drift_mps - b.drift_mps).abs() < 1e-9, "{a:?} vs {b:?}");
    }
    // The marginal covariance matches the batch's too.
    let ob = solver::Ordering::new(&batch, &clocks[4..]).unwrap();
    let ow = solver::Ordering::new(&window, &clocks[4..]).unwrap();
    let (cb, cw) = (solver::covariance(&batch, &ob).unwrap(), solver::covariance(&window, &ow).unwrap());
    let n = 8;
    assert!((cb.view((0, 0), (n, n)) - cw.view((0, 0), (n, n))).norm() < 1e-9 * cb.norm());
}

#[test]
fn sparse_and_dense_solves_agree() {
    let (truth, mut window) = drive(&DriveSpec { keyframes: 8, ..DriveSpec::default() }, 1);
    assert_eq!(truth.states.len(), 8);
    let o = solver::Ordering::new(&window.graph, &[]).unwrap();
    let (h, g, _) = solver::normal_equations(&window.graph, &o).unwrap();
    let sparse_cfg = SolverConfig { max_iterations: 1, initial_lambda: 0.0, ..SolverConfig::default() };
    let dense_cfg = SolverConfig { linear_solver: LinearSolver::DenseCholesky, ..sparse_cfg };
    let before = window.graph.values.clone();
    solver::solve(&mut window.graph, &sparse_cfg).unwrap();
    let after_sparse = window.graph.values.clone();
    window.graph.values = before.clone();
    solver::solve(&mut window.graph, &dense_cfg).unwrap();
    let expected = h.cholesky().unwrap().solve(&(-g));
    for (id, off, dim) in &o.blocks {
        let a = after_sparse.get(*id).unwrap().local(before.get(*id).unwrap()).unwrap();
        let b = window.graph.values.get(*id).unwrap().local(before.get(*id).unwrap()).unwrap();
        let e = expected.rows(*off, *dim);
        assert!((&a - &b).norm() <= 1e-6 * (1.0 + e.norm()), "{a} vs {b}");
    }
}

/// The synthetic drive: analytic body rates and specific force, integrated exactly as the
/// preintegration does (so the noise-free IMU is consistent to rounding), 200 Hz IMU.
#[derive(Debug, Clone)]
struct DriveSpec {
    keyframes: usize,
    keyframe_dt: f64,
    imu_dt: f64,
    satellites: usize,
    imu_noise: bool,
    gnss_noise: bool,
    outage: std::ops::Range<usize>,
    outlier_at: Option<usize>,
    window: usize,
}

impl Default for DriveSpec {
    fn default() -> Self {
        DriveSpec {
            keyframes: 12,
            keyframe_dt: 0.5,
            imu_dt: 0.005,
            satellites: 8,
            imu_noise: false,
            gnss_noise: false,
            outage: 0..0,
            outlier_at: None,
            window: 10,
        }
    }
}

const TRUE_YAW: f64 = 0.4;
const TRUE_CLOCK: ClockState = ClockState { bias_m: 3.0e4, drift_mps: 25.0 };
const PR_SIGMA: f64 = 1.0;
const RR_SIGMA: f64 = 0.05;

fn true_bias() -> ImuBias {
    ImuBias { accel: Vector3::new(0.05, -0.03, 0.08), gyro: Vector3::new(0.002, -0.001, 0.0015) }
}

fn specific_force(t: f64) -> Vector3<f64> {
    Vector3::new(1.0 + 0.5 * (0.7 * t).sin(), 0.4 * (1.1 * t).cos(), 9.81 + 0.3 * (0.9 * t).sin())
}
fn body_rate(t: f64) -> Vector3<f64> {
    Vector3::new(0.05 * (0.8 * t).sin(), 0.04 * (0.6 * t).cos(), 0.25 + 0.1 * (0.5 * t).sin())
}

struct Truth {
    states: Vec<NavState>,
    stamps: Vec<f64>,
}

/// Runs the whole drive through a window; returns the truth and the window at the end, with
/// per-keyframe outcomes collected by the callback.
fn drive_with(
    spec: &DriveSpec,
    seed: u64,
    mut each: impl FnMut(usize, &SlidingWindow, &Truth),
) -> (Truth, SlidingWindow) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let noise = ImuNoise::default();
    let geo = geometry();
    let g = Vector3::new(0.0, 0.0, -9.81);
    let steps = (spec.keyframe_dt / spec.imu_dt).round() as usize;
    let mut x = NavState {
        rotation: so3::exp(&Vector3::new(0.02, -0.01, 0.3)),
        velocity: Vector3::new(3.0, 1.0, 0.0),
        position: Vector3::new(5.0, -2.0, 1.0),
    };
    let mut truth = Truth { states: vec![x], stamps: vec![0.0] };
    let cfg =
        WindowConfig { max_keyframes: spec.window, imu_noise: noise, gnss_huber_k: 1e9, ..WindowConfig::default() };
    // Priors: with noise, their means are drawn from their own distributions (so that NEES is
    // meaningful); without, they are weak and wrong, and the data must win exactly.
    // Without noise the priors are exact too (the initial guess is not).
    let noisy = spec.imu_noise || spec.gnss_noise;
    let (rot_sigma, vel_sigma, pos_sigma, ba_sigma, bg_sigma) = (0.01, 0.5, 1.0, 0.1, 0.005);
    let draw = |s: f64, rng: &mut ChaCha8Rng| {
        if noisy { Vector3::new(gauss(rng), gauss(rng), gauss(rng)) * s } else { Vector3::zeros() }
    };
    let start = NavState {
        rotation: x.rotation * so3::exp(&draw(rot_sigma, &mut rng)),
        velocity: x.velocity + draw(vel_sigma, &mut rng),
        position: x.position + draw(pos_sigma, &mut rng),
    };
    let bias_prior = ImuBias {
        accel: true_bias().accel + draw(ba_sigma, &mut rng),
        gyro: true_bias().gyro + draw(bg_sigma, &mut rng),
    };
    let sig = [rot_sigma, rot_sigma, rot_sigma, vel_sigma, vel_sigma, vel_sigma, pos_sigma, pos_sigma, pos_sigma];
    let bsig = [ba_sigma, ba_sigma, ba_sigma, bg_sigma, bg_sigma, bg_sigma];
    let yaw0 = if noisy { TRUE_YAW + 0.5 * gauss(&mut rng) } else { TRUE_YAW };
    let prior = InitialPrior {
        stamp_s: 0.0,
        nav: start,
        nav_sigmas: sig,
        bias: bias_prior,
        bias_sigmas: bsig,
        yaw_rad: yaw0,
        yaw_sigma: 0.5,
    };
    let mut w = SlidingWindow::new(cfg, &prior).unwrap();
    if !noisy {
        // Start the solver away from the truth.
        let kf = w.keyframes()[0].clone();
        let mut guess = start;
        guess.position += Vector3::new(0.5, -0.3, 0.2);
        guess.velocity += Vector3::new(0.1, 0.1, 0.0);
        guess.rotation *= so3::exp(&Vector3::new(0.0, 0.0, 0.02));
        w.graph.values.set(kf.nav, Variable::Nav(guess));
        w.graph.values.set(kf.bias, Variable::Bias(ImuBias::default()));
        let y = w.yaw_id();
        w.graph.values.set(y, Variable::Yaw(0.0));
    }
    w.set_geometry(geo);
    let sats: Vec<(f64, f64)> =
        (0..spec.satellites).map(|k| (k as f64 * 2.4 + 0.3, 0.25 + 1.1 * ((k * 7 % 5) as f64) / 5.0)).collect();
    let gnss = |k: usize, x: &NavState, t: f64, rng: &mut ChaCha8Rng| -> Vec<GnssMeasurement> {
        let clock =
            ClockState { bias_m: TRUE_CLOCK.bias_m + TRUE_CLOCK.drift_mps * t, drift_mps: TRUE_CLOCK.drift_mps };
        sats.iter()
            .enumerate()
            .map(|(i, (az, el))| {
                let s = satellite(&geo, *az, *el, i as f64);
                let keys = [VarId(0), VarId(0), VarId(0)];
                let pr0 = PseudorangeFactor::new(keys, geo, s, 0.0, 1.0, RobustKernel::None).unwrap();
                let rr0 = DopplerFactor::new(keys, geo, s, 0.0, 1.0, RobustKernel::None).unwrap();
                let mut pr = pr0.predicted_m(x, &clock, TRUE_YAW);
                let mut rr = rr0.predicted_mps(x, &clock, TRUE_YAW);
                if spec.gnss_noise {
                    pr += PR_SIGMA * gauss(rng);
                    rr += RR_SIGMA * gauss(rng);
                }
                if spec.outlier_at == Some(k) && i == 2 {
                    pr += 80.0;
                }
                GnssMeasurement {
                    system: System::Gps,
                    satellite: s,
                    pseudorange_m: Some((pr, PR_SIGMA)),
                    range_rate_mps: Some((rr, RR_SIGMA)),
                }
            })
            .collect()
    };
    let first = gnss(0, &x, 0.0, &mut rng);
    w.add_gnss(0, &first).unwrap();
    let mut t = 0.0;
    let bias = true_bias();
    let (sa, sg) = (noise.accel_sigma / spec.imu_dt.sqrt(), noise.gyro_sigma / spec.imu_dt.sqrt());
    for k in 1..spec.keyframes {
        let (_, _, b_est) = w.latest().unwrap();
        let mut pim = Preintegrated::new(noise, b_est);
        for _ in 0..steps {
            let (a, om) = (specific_force(t), body_rate(t));
            let acc = x.rotation * a + g;
            x.position += x.velocity * spec.imu_dt + acc * (0.5 * spec.imu_dt * spec.imu_dt);
            x.velocity += acc * spec.imu_dt;
            x.rotation *= so3::exp(&(om * spec.imu_dt));
            let (mut am, mut wm) = (a + bias.accel, om + bias.gyro);
            if spec.imu_noise {
                am += Vector3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng)) * sa;
                wm += Vector3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng)) * sg;
            }
            pim.integrate(&am, &wm, spec.imu_dt).unwrap();
            t += spec.imu_dt;
        }
        truth.states.push(x);
        truth.stamps.push(t);
        let idx = w.add_keyframe(t, pim, None).unwrap();
        if !spec.outage.contains(&k) {
            let m = gnss(k, &x, t, &mut rng);
            w.add_gnss(idx, &m).unwrap();
        }
        let rep = w.solve().unwrap();
        if std::env::var("WINDOW_DEBUG").is_ok() {
            eprintln!("k {k}: {rep:?}");
        }
        each(k, &w, &truth);
        w.marginalize_if_full().unwrap();
    }
    (truth, w)
}

fn drive(spec: &DriveSpec, seed: u64) -> (Truth, SlidingWindow) {
    drive_with(spec, seed, |_, _, _| {})
}

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    // Box–Muller.
    let u1: f64 = rng.random_range(f64::MIN_POSITIVE..1.0);
    let u2: f64 = rng.random_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

fn errors(w: &SlidingWindow, truth: &Truth) -> (f64, f64, f64) {
    let n = w.keyframes().len();
    let (mut pos, mut rot, mut bias) = (0.0f64, 0.0f64, 0.0f64);
    for i in 0..n {
        let (est, b) = w.nav(i).unwrap();
        let k = truth.states.len() - n + i;
        let tr = &truth.states[k];
        pos = pos.max((est.position - tr.position).norm());
        rot = rot.max(so3::log(&(tr.rotation.inverse() * est.rotation)).norm());
        bias = bias.max((b.gyro - true_bias().gyro).norm());
    }
    (pos, rot, bias)
}

#[test]
fn noise_free_imu_and_gnss_are_recovered_exactly() {
    let spec = DriveSpec::default();
    let (truth, w) = drive(&spec, 1);
    let (pos, rot, gyro_bias) = errors(&w, &truth);
    // Sub-millimetre over a 25 m drive: what is left is the solver's convergence tolerance on a
    // system whose weights span 1e11 (bias walk against pseudoranges).
    assert!(pos < 5e-4 && rot < 2e-6 && gyro_bias < 1e-6, "pos {pos} m rot {rot} rad bias {gyro_bias}");
    assert!((w.yaw() - TRUE_YAW).abs() < 1e-5, "yaw {}", w.yaw());
    assert!(w.stats().marginalized >= 2);
    let (_, _, b) = w.latest().unwrap();
    assert!((b.accel - true_bias().accel).norm() < 1e-4, "{:?}", b.accel);
}

#[test]
fn three_satellites_are_enough_when_tightly_coupled() {
    let spec = DriveSpec { satellites: 3, keyframes: 14, ..DriveSpec::default() };
    let (truth, w) = drive(&spec, 2);
    let (pos, rot, _) = errors(&w, &truth);
    assert!(pos < 1e-3 && rot < 1e-5, "pos {pos} m rot {rot} rad");
}

#[test]
fn outlier_pseudorange_is_rejected() {
    let spec = DriveSpec { outlier_at: Some(6), ..DriveSpec::default() };
    let (truth, w) = drive(&spec, 3);
    assert!(w.stats().outliers_rejected >= 1);
    let (pos, _, _) = errors(&w, &truth);
    assert!(pos < 1e-3, "pos {pos}");
}

fn world(p: &Vector3<f64>, yaw: f64) -> Vector3<f64> {
    Rotation3::from_axis_angle(&Vector3::z_axis(), yaw) * p
}

#[test]
fn gnss_outage_carries_on_on_imu_and_reanchors_without_a_jump() {
    let spec = DriveSpec { keyframes: 24, outage: 8..18, gnss_noise: true, imu_noise: true, ..DriveSpec::default() };
    let mut worst_in_outage = 0.0f64;
    let mut worst_with_gnss = 0.0f64;
    let mut yaw_before = 0.0;
    let mut yaw_after = 0.0;
    let (truth, w) = drive_with(&spec, 4, |k, w, truth| {
        let (_, est, _) = w.latest().unwrap();
        let err = (world(&est.position, w.yaw()) - world(&truth.states[k].position, TRUE_YAW)).norm();
        if std::env::var("WINDOW_DEBUG").is_ok() {
            eprintln!("k {k} world error {err:.3} m yaw {:.4}", w.yaw());
        }
        if spec.outage.contains(&k) {
            worst_in_outage = worst_in_outage.max(err);
            yaw_before = w.yaw();
        } else if k > 4 {
            worst_with_gnss = worst_with_gnss.max(err);
        }
        if k == spec.outage.end {
            yaw_after = w.yaw();
        }
    });
    assert!(worst_with_gnss < 1.5, "error with GNSS {worst_with_gnss} m");
    assert!(worst_in_outage < 3.0, "drift during the outage {worst_in_outage} m");
    // Re-anchoring keeps the same anchor and ψ (no reset) ...
    assert!((yaw_after - yaw_before).abs() < 0.05, "ψ moved {yaw_before} -> {yaw_after}");
    // ... and the smoothed window across the return has no step: each keyframe-to-keyframe
    // displacement matches the truth's to well under the drift the outage accumulated.
    let n = w.keyframes().len();
    let first = truth.states.len() - n;
    assert!(first < spec.outage.end && first + n > spec.outage.end, "window must span the return");
    let mut worst_step = 0.0f64;
    for i in 1..n {
        let (a, _) = w.nav(i - 1).unwrap();
        let (b, _) = w.nav(i).unwrap();
        let est_step = world(&(b.position - a.position), w.yaw());
        let true_step = world(&(truth.states[first + i].position - truth.states[first + i - 1].position), TRUE_YAW);
        worst_step = worst_step.max((est_step - true_step).norm());
    }
    assert!(worst_step < 0.3, "largest step error in the window {worst_step} m");
    assert_eq!(w.stats().outliers_rejected, 0);
}

/// Normalized estimation error squared of the newest position over independent noisy runs:
/// mean near 3 (its dimension) when the window's covariance is consistent.
#[test]
fn noisy_estimate_is_consistent_nees() {
    let spec = DriveSpec { keyframes: 12, imu_noise: true, gnss_noise: true, ..DriveSpec::default() };
    let runs = 12;
    let mut nees = Vec::new();
    for seed in 0..runs {
        let (truth, w) = drive(&spec, 100 + seed);
        let n = w.keyframes().len();
        let kf = &w.keyframes()[n - 1];
        let o = solver::Ordering::new(&w.graph, &[kf.nav]).unwrap();
        let cov = solver::covariance(&w.graph, &o).unwrap();
        let p_cov: Matrix3<f64> = cov.fixed_view::<3, 3>(6, 6).into_owned();
        let est = w.graph.values.nav(kf.nav).unwrap();
        let e = est.position - truth.states[truth.states.len() - 1].position;
        nees.push((e.transpose() * p_cov.try_inverse().unwrap() * e)[0]);
    }
    let mean = nees.iter().sum::<f64>() / nees.len() as f64;
    // 12 runs of a 3-dof chi-square (36 dof in all): the mean's 99 % interval is [1.5, 4.9].
    assert!((1.5..4.9).contains(&mean), "mean NEES {mean}: {nees:?}");
    eprintln!("mean NEES of the newest position over {runs} runs: {mean:.2} (3 expected)");
    let _ = Rotation3::<f64>::identity();
}

/// `with_covariance_along` adds exactly σ²·G·Gᵀ to the prior's covariance and keeps its mean;
/// `release_position_gauge` does that along the common translation; `reset_yaw` swaps ψ's prior
/// while ψ is free and refuses once GNSS ties it.
#[test]
fn marginal_prior_inflation_and_yaw_reset() {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let lin = vec![Variable::Nav(random_nav(&mut rng, 1.0)), Variable::Bias(ImuBias::default())];
    let n = 15;
    let mut j = DMatrix::<f64>::from_fn(n, n, |_, _| rng.random_range(-1.0..1.0));
    j += DMatrix::<f64>::identity(n, n) * 3.0;
    let r0 = DVector::<f64>::from_fn(n, |_, _| rng.random_range(-1.0..1.0));
    let m = MarginalFactor::new(vec![VarId(0), VarId(1)], lin.clone(), j.clone(), r0.clone()).unwrap();
    let mut g = DMatrix::<f64>::zeros(n, 3);
    for k in 0..3 {
        g[(6 + k, k)] = 1.0;
    }
    let sigma = 0.7;
    let inflated = m.with_covariance_along(&g, sigma).unwrap();
    let mut values = Values::new();
    for v in &lin {
        values.insert(*v);
    }
    let a = m.linearize(&values).unwrap();
    let b = inflated.linearize(&values).unwrap();
    let jac = |l: &Linearization| {
        let mut out = DMatrix::<f64>::zeros(n, n);
        out.columns_mut(0, 9).copy_from(&l.jacobians[0]);
        out.columns_mut(9, 6).copy_from(&l.jacobians[1]);
        out
    };
    let (ja, jb) = (jac(&a), jac(&b));
    let cov_a = (ja.transpose() * &ja).try_inverse().unwrap();
    let cov_b = (jb.transpose() * &jb).try_inverse().unwrap();
    let expected = &cov_a + &g * g.transpose() * (sigma * sigma);
    assert!((&cov_b - &expected).amax() < 1e-9 * expected.amax(), "{}", (&cov_b - &expected).amax());
    // Same mean: −Λ⁻¹Jᵀr₀.
    let mean_a = -&cov_a * ja.transpose() * &a.residual;
    let mean_b = -&cov_b * jb.transpose() * &b.residual;
    assert!((mean_a - mean_b).amax() < 1e-9);
    assert!(m.with_covariance_along(&g, f64::NAN).is_err());
    assert!(m.with_covariance_along(&DMatrix::zeros(3, 1), 1.0).is_err());

    // A window with a marginal prior: the gauge released; ψ reset, then refused once tied.
    let prior = InitialPrior {
        stamp_s: 0.0,
        nav: NavState { rotation: Rotation3::identity(), velocity: Vector3::zeros(), position: Vector3::zeros() },
        nav_sigmas: [0.01; 9],
        bias: ImuBias::default(),
        bias_sigmas: [0.1, 0.1, 0.1, 0.01, 0.01, 0.01],
        yaw_rad: 0.0,
        yaw_sigma: 1.0,
    };
    let mut w = SlidingWindow::new(WindowConfig { max_keyframes: 2, ..WindowConfig::default() }, &prior).unwrap();
    for k in 1..=3 {
        w.add_keyframe(k as f64 * 0.1, imu_preintegration(k), None).unwrap();
        w.solve().unwrap();
        w.marginalize_if_full().unwrap();
    }
    let kf = w.keyframes()[0].nav;
    let before = w.marginal_covariance(kf).unwrap();
    assert_eq!(w.release_position_gauge(2.0).unwrap(), 1);
    let after = w.marginal_covariance(kf).unwrap();
    let dp = after.fixed_view::<3, 3>(6, 6) - before.fixed_view::<3, 3>(6, 6);
    assert!((dp - Matrix3::identity() * 4.0).amax() < 1e-6, "{dp}");
    assert!((after.fixed_view::<3, 3>(0, 0) - before.fixed_view::<3, 3>(0, 0)).amax() < 1e-9);
    w.reset_yaw(0.4, 0.05).unwrap();
    assert!((w.yaw() - 0.4).abs() < 1e-15);
    assert!(w.reset_yaw(f64::NAN, 0.05).is_err());
    w.set_geometry(geometry());
    let geo = geometry();
    let ms: Vec<GnssMeasurement> = (0..6)
        .map(|k| GnssMeasurement {
            system: chiro_types::gnss::System::Gps,
            satellite: satellite(&geo, k as f64, 0.6 + 0.1 * k as f64, k as f64),
            pseudorange_m: Some((2.2e7, 1.0)),
            range_rate_mps: None,
        })
        .collect();
    w.add_gnss(1, &ms).unwrap();
    assert!(w.reset_yaw(0.1, 0.05).is_err(), "psi is tied to GNSS now");
}
