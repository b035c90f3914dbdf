//! chiro-estimator hot paths: IMU preintegration per sample (with covariance and bias
//! Jacobians, against a deltas-only reference loop as the baseline) and single-point
//! positioning per epoch on the GEONET 0759 RINEX data (warm start vs a cold start from the
//! earth's centre as the baseline); the sliding-window solve (10 keyframes, 12 satellites,
//! Levenberg–Marquardt to convergence) with faer's sparse Cholesky against nalgebra's dense
//! Cholesky as the baseline.
// A bench is a test harness: a failed setup should stop it loudly.
#![allow(clippy::expect_used, clippy::unwrap_used)]

use std::hint::black_box;
use std::path::PathBuf;

use chiro_estimator::gnss::{EphemerisStore, SppConfig, rinex, solve_epoch};
use chiro_estimator::preintegration::{ImuBias, ImuNoise, Preintegrated};
use chiro_estimator::window::solver as window_solver;
use chiro_estimator::window::{
    ClockState, DopplerFactor, GnssGeometry, GnssMeasurement, InitialPrior, LinearSolver, PseudorangeFactor,
    RobustKernel, SatelliteTerms, SlidingWindow, SolverConfig, VarId, Variable, WindowConfig,
};
use chiro_types::geo::{EnuFrame, Geodetic};
use chiro_types::gnss::System;
use criterion::{BatchSize, BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use nalgebra::{Rotation3, Vector3};

/// Deterministic, varied IMU samples (200 Hz) without a random-number dependency.
fn samples(n: usize) -> Vec<(Vector3<f64>, Vector3<f64>)> {
    (0..n)
        .map(|i| {
            let t = i as f64 * 0.005;
            (
                Vector3::new((3.0 * t).sin(), (2.0 * t).cos(), 9.81 + 0.5 * (5.0 * t).sin()),
                Vector3::new(0.3 * (1.3 * t).sin(), -0.2 * (0.7 * t).cos(), 0.5 * (0.9 * t).sin()),
            )
        })
        .collect()
}

fn preintegration(c: &mut Criterion) {
    let mut group = c.benchmark_group("preintegration");
    for &n in &[200usize, 2000] {
        let data = samples(n);
        group.throughput(Throughput::Elements(n as u64));
        let mut pim = Preintegrated::new(ImuNoise::default(), ImuBias::default());
        group.bench_with_input(BenchmarkId::new("with_covariance_and_jacobians", n), &data, |b, d| {
            b.iter(|| {
                pim.reset(ImuBias::default());
                for (a, w) in d {
                    let _ = pim.integrate(a, w, 0.005);
                }
                black_box(pim.delta_p())
            })
        });
        group.bench_with_input(BenchmarkId::new("deltas_only_baseline", n), &data, |b, d| {
            b.iter(|| {
                let (mut r, mut v, mut p) = (Rotation3::identity(), Vector3::zeros(), Vector3::zeros());
                for (a, w) in d {
                    let acc = r * a;
                    p += v * 0.005 + acc * (0.5 * 0.005 * 0.005);
                    v += acc * 0.005;
                    r *= chiro_estimator::so3::exp(&(w * 0.005));
                }
                black_box(p)
            })
        });
    }
    group.finish();
}

fn spp(c: &mut Criterion) {
    // Built from the root package or from chiro-estimator (crates/estimator).
    let manifest = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let base = std::env::var_os("CHIRO_DATA_DIR").map(PathBuf::from).unwrap_or_else(|| {
        [manifest.join("../shared/data"), manifest.join("../../../shared/data")]
            .into_iter()
            .find(|p| p.is_dir())
            .unwrap_or_else(|| manifest.join("../shared/data"))
    });
    let dir = base.join("gnss-rinex");
    let (Ok(obs), Ok(nav)) = (
        rinex::read_observation_file(&dir.join("07590920.05o")),
        rinex::read_navigation_file(&dir.join("07590920.05n")),
    ) else {
        eprintln!("SKIPPED spp bench: {} not found (set CHIRO_DATA_DIR)", dir.display());
        return;
    };
    let mut store = EphemerisStore::new();
    for e in nav.kepler {
        store.insert(e);
    }
    store.klobuchar = nav.klobuchar;
    let config = SppConfig::default();
    let Some(epoch) = obs.epochs.first() else { return };
    let Ok(seed) = solve_epoch(epoch, &store, &config, None) else { return };
    let mut group = c.benchmark_group("spp_epoch");
    group.bench_function("warm_start", |b| {
        b.iter(|| black_box(solve_epoch(black_box(epoch), &store, &config, Some(seed.position_ecef))))
    });
    group.bench_function("cold_start_baseline", |b| {
        b.iter(|| black_box(solve_epoch(black_box(epoch), &store, &config, None)))
    });
    group.finish();
}

/// A window of 10 keyframes (0.5 s apart, IMU at 200 Hz) with 12 satellites per keyframe
/// (pseudorange and Doppler), its estimate pushed 0.5 m / 0.05 rad off the noise-free truth.
fn window_problem() -> SlidingWindow {
    use chiro_estimator::preintegration::NavState;
    use chiro_estimator::so3;
    let geo = GnssGeometry {
        anchor: EnuFrame::new(Geodetic::from_deg(35.7, 139.5, 60.0)),
        lever_arm_body_m: Vector3::new(0.1, 0.0, 0.2),
    };
    let g = Vector3::new(0.0, 0.0, -9.81);
    let mut x = NavState {
        rotation: so3::exp(&Vector3::new(0.0, 0.0, 0.3)),
        velocity: Vector3::new(3.0, 1.0, 0.0),
        position: Vector3::zeros(),
    };
    let prior = InitialPrior {
        stamp_s: 0.0,
        nav: x,
        nav_sigmas: [0.01, 0.01, 0.01, 0.5, 0.5, 0.5, 1.0, 1.0, 1.0],
        bias: ImuBias::default(),
        bias_sigmas: [0.1, 0.1, 0.1, 0.005, 0.005, 0.005],
        yaw_rad: 0.4,
        yaw_sigma: 0.5,
    };
    let config = WindowConfig { max_keyframes: 10, ..WindowConfig::default() };
    let mut w = SlidingWindow::new(config, &prior).expect("window");
    w.set_geometry(geo);
    let ecef_from_enu = geo.anchor.enu_from_ecef().transpose();
    let sats: Vec<SatelliteTerms> = (0..12)
        .map(|k| {
            let (az, el) = (k as f64 * 0.52, 0.25 + 0.1 * (k % 7) as f64);
            let dir = Vector3::new(az.sin() * el.cos(), az.cos() * el.cos(), el.sin());
            SatelliteTerms {
                position: geo.anchor.origin_ecef() + ecef_from_enu * dir * 2.2e7,
                velocity: ecef_from_enu * Vector3::new(az.cos(), -az.sin(), 0.1) * 3.9e3,
                clock_m: 1e4,
                clock_drift_mps: 0.0,
                atmosphere_m: 3.0,
            }
        })
        .collect();
    let mut truth = vec![x];
    let gnss = |x: &NavState, t: f64| -> Vec<GnssMeasurement> {
        let clock = ClockState { bias_m: 3e4 + 20.0 * t, drift_mps: 20.0 };
        sats.iter()
            .map(|s| {
                let keys = [VarId(0), VarId(0), VarId(0)];
                let pr = PseudorangeFactor::new(keys, geo, *s, 0.0, 1.0, RobustKernel::None).expect("pr");
                let rr = DopplerFactor::new(keys, geo, *s, 0.0, 1.0, RobustKernel::None).expect("rr");
                GnssMeasurement {
                    system: System::Gps,
                    satellite: *s,
                    pseudorange_m: Some((pr.predicted_m(x, &clock, 0.4), 1.0)),
                    range_rate_mps: Some((rr.predicted_mps(x, &clock, 0.4), 0.05)),
                }
            })
            .collect()
    };
    w.add_gnss(0, &gnss(&x, 0.0)).expect("gnss");
    let mut t = 0.0f64;
    for _ in 1..10 {
        let mut pim = Preintegrated::new(ImuNoise::default(), ImuBias::default());
        for _ in 0..100 {
            let (a, om) = (Vector3::new(0.5 * (0.7 * t).sin(), 0.3, 9.81), Vector3::new(0.0, 0.02, 0.2));
            let acc = x.rotation * a + g;
            x.position += x.velocity * 0.005 + acc * (0.5 * 0.005 * 0.005);
            x.velocity += acc * 0.005;
            x.rotation *= so3::exp(&(om * 0.005));
            pim.integrate(&a, &om, 0.005).expect("imu");
            t += 0.005;
        }
        truth.push(x);
        let idx = w.add_keyframe(t, pim, Some(x)).expect("keyframe");
        w.add_gnss(idx, &gnss(&x, t)).expect("gnss");
    }
    // Push the estimate off the truth.
    for (i, kf) in w.keyframes().clone().iter().enumerate() {
        let mut s = truth[i];
        s.position += Vector3::new(0.5, -0.3, 0.2);
        s.rotation *= so3::exp(&Vector3::new(0.0, 0.0, 0.05));
        w.graph.values.set(kf.nav, Variable::Nav(s));
    }
    w
}

fn window_solve(c: &mut Criterion) {
    let report = window_solver::solve(&mut window_problem().graph, &SolverConfig::default()).expect("solve");
    eprintln!(
        "window solve: {} iterations, dimension {}, cost {:.3e} -> {:.3e}",
        report.iterations, report.dimension, report.initial_cost, report.final_cost
    );
    let mut group = c.benchmark_group("window_solve_10kf_12sat");
    for (name, linear_solver) in
        [("sparse_cholesky", LinearSolver::SparseCholesky), ("dense_cholesky", LinearSolver::DenseCholesky)]
    {
        let config = SolverConfig { linear_solver, ..SolverConfig::default() };
        group.bench_function(name, |b| {
            b.iter_batched(
                window_problem,
                |mut w| black_box(window_solver::solve(&mut w.graph, &config).expect("solve")),
                BatchSize::SmallInput,
            )
        });
    }
    group.finish();
}

criterion_group!(benches, preintegration, spp, window_solve);
criterion_main!(benches);
