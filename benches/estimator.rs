//! chiro-estimator hot paths: IMU preintegration per sample (with covariance and bias
//! Jacobians, against a deltas-only reference loop as the baseline) and single-point
//! positioning per epoch on the GEONET 0759 RINEX data (warm start vs a cold start from the
//! earth's centre as the baseline).
// A bench is a test harness: a failed setup should stop it loudly.
#![allow(clippy::expect_used, clippy::unwrap_used)]

use std::hint::black_box;
use std::path::PathBuf;

use chiro_estimator::gnss::{EphemerisStore, SppConfig, rinex, solve_epoch};
use chiro_estimator::preintegration::{ImuBias, ImuNoise, Preintegrated};
use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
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

criterion_group!(benches, preintegration, spp);
criterion_main!(benches);
