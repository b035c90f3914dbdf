//! Checks on the recorded data sets in `../shared/data` (or `$CHIRO_DATA_DIR`). Each test that
//! does not find its data says so and returns.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;

use chiro_estimator::gnss::{EphemerisStore, SppConfig, rinex, solve_epoch};
use nalgebra::Vector3;

fn data_dir(set: &str) -> Option<PathBuf> {
    let base = std::env::var_os("CHIRO_DATA_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"));
    let dir = base.join(set);
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!("SKIPPED: data set {} not found (set CHIRO_DATA_DIR)", dir.display());
        None
    }
}

/// GEONET 0759's surveyed position (the RINEX header's, per the data set README).
const STATION_0759: [f64; 3] = [-3_976_219.508_2, 3_382_372.567_1, 3_652_512.984_9];

#[test]
fn rinex_files_read_completely() {
    let Some(dir) = data_dir("gnss-rinex") else { return };
    let obs = rinex::read_observation_file(&dir.join("07590920.05o")).unwrap();
    assert!(obs.issues.is_empty(), "{:?}", obs.issues);
    assert_eq!(obs.epochs.len(), 120);
    assert_eq!(obs.header.marker_name, "0759");
    let nav = rinex::read_navigation_file(&dir.join("07590920.05n")).unwrap();
    assert!(nav.issues.is_empty(), "{:?}", nav.issues);
    assert!(nav.klobuchar.is_some());
    // Each record is 8 lines after the 11-line header.
    let text = std::fs::read_to_string(dir.join("07590920.05n")).unwrap();
    let records = (text.lines().count() - 11) / 8;
    assert_eq!(nav.kepler.len(), records);
}

#[test]
fn spp_on_geonet_0759_against_surveyed_position() {
    let Some(dir) = data_dir("gnss-rinex") else { return };
    let obs = rinex::read_observation_file(&dir.join("07590920.05o")).unwrap();
    let nav = rinex::read_navigation_file(&dir.join("07590920.05n")).unwrap();
    let mut store = EphemerisStore::new();
    for e in nav.kepler {
        store.insert(e);
    }
    store.klobuchar = nav.klobuchar;
    let truth = Vector3::from(STATION_0759);
    let config = SppConfig::default();
    let mut sum_sq = 0.0;
    let mut n = 0;
    let mut prev = None;
    for epoch in &obs.epochs {
        let sol = solve_epoch(epoch, &store, &config, prev).unwrap();
        prev = Some(sol.position_ecef);
        let err = (sol.position_ecef - truth).norm();
        assert!(err < 10.0, "epoch {:?}: {err} m", sol.time);
        assert!(sol.pdop > 1.0 && sol.pdop < 10.0);
        // The file carries no Doppler: no velocity is invented.
        assert!(sol.velocity_ecef.is_none());
        sum_sq += err * err;
        n += 1;
    }
    let rms = (sum_sq / n as f64).sqrt();
    eprintln!("SPP 3-D RMS vs surveyed 0759: {rms:.3} m over {n} epochs");
    assert_eq!(n, 120);
    assert!(rms < 2.5, "3-D RMS {rms} m");
}
