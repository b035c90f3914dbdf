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

/// The quality checks: a PDOP or post-fit residual RMS beyond the configured threshold refuses
/// the solution with that reason; thresholds above the solution's values accept it unchanged.
#[test]
fn spp_quality_thresholds_refuse_with_the_reason() {
    use chiro_estimator::gnss::SppError;
    let Some(dir) = data_dir("gnss-rinex") else { return };
    let obs = rinex::read_observation_file(&dir.join("07590920.05o")).unwrap();
    let nav = rinex::read_navigation_file(&dir.join("07590920.05n")).unwrap();
    let mut store = EphemerisStore::new();
    for e in nav.kepler {
        store.insert(e);
    }
    store.klobuchar = nav.klobuchar;
    let epoch = &obs.epochs[0];
    let plain = solve_epoch(epoch, &store, &SppConfig::default(), None).unwrap();
    let n = plain.satellites.len() as f64;
    let rms = (plain.residuals_m.iter().map(|r| r * r).sum::<f64>() / n).sqrt();
    assert!(plain.pdop > 1.0 && rms > 0.0, "pdop {} rms {rms}", plain.pdop);
    let strict_pdop = SppConfig { max_pdop: Some(plain.pdop * 0.99), ..SppConfig::default() };
    match solve_epoch(epoch, &store, &strict_pdop, None) {
        Err(SppError::PdopTooHigh { pdop, satellites, .. }) => {
            assert!((pdop - plain.pdop).abs() < 1e-9 && satellites == plain.satellites.len())
        }
        other => panic!("{other:?}"),
    }
    let strict_rms = SppConfig { max_residual_rms_m: Some(rms * 0.99), ..SppConfig::default() };
    match solve_epoch(epoch, &store, &strict_rms, None) {
        Err(SppError::ResidualsTooLarge { rms_m, .. }) => assert!((rms_m - rms).abs() < 1e-9),
        other => panic!("{other:?}"),
    }
    let loose =
        SppConfig { max_pdop: Some(plain.pdop * 1.01), max_residual_rms_m: Some(rms * 1.01), ..SppConfig::default() };
    assert_eq!(solve_epoch(epoch, &store, &loose, None).unwrap(), plain);
    assert!(SppConfig { max_pdop: Some(f64::NAN), ..SppConfig::default() }.validate().is_err());
    assert!(SppConfig { max_residual_rms_m: Some(0.0), ..SppConfig::default() }.validate().is_err());
}

/// A satellite with no ephemeris (its records removed from the store) is skipped and named in the
/// solution's `missing_ephemeris`; the epoch still solves from the others, to metres.
#[test]
fn satellite_without_ephemeris_is_skipped_and_named() {
    let Some(dir) = data_dir("gnss-rinex") else { return };
    let obs = rinex::read_observation_file(&dir.join("07590920.05o")).unwrap();
    let nav = rinex::read_navigation_file(&dir.join("07590920.05n")).unwrap();
    let epoch = &obs.epochs[0];
    let dropped = epoch.observations[0].sat;
    let mut store = EphemerisStore::new();
    for e in nav.kepler.into_iter().filter(|e| e.sat != dropped) {
        store.insert(e);
    }
    store.klobuchar = nav.klobuchar;
    let sol = solve_epoch(epoch, &store, &SppConfig::default(), None).unwrap();
    assert_eq!(sol.missing_ephemeris, vec![dropped]);
    let err = (sol.position_ecef - Vector3::from(STATION_0759)).norm();
    assert!(err < 10.0, "{err} m without {dropped}");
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
        assert!(sol.missing_ephemeris.is_empty(), "{:?}", sol.missing_ephemeris);
        sum_sq += err * err;
        n += 1;
    }
    let rms = (sum_sq / n as f64).sqrt();
    eprintln!("SPP 3-D RMS vs surveyed 0759: {rms:.3} m over {n} epochs");
    assert_eq!(n, 120);
    assert!(rms < 2.5, "3-D RMS {rms} m");
}

mod ublox_walk {
    use super::*;
    use chiro_estimator::gnss::ubx;
    use chiro_types::geo::Geodetic;

    #[test]
    fn ubx_log_decodes_completely() {
        let Some(dir) = data_dir("gnss-imu-ublox-walk") else { return };
        let log = ubx::read_file(&dir.join("gnss_1730.ubx")).unwrap();
        let count = |c, i| log.frame_counts.iter().find(|(k, _)| *k == (c, i)).map_or(0, |(_, n)| *n);
        assert_eq!(count(0x02, 0x15), 536);
        assert_eq!(count(0x02, 0x13), 2328);
        assert_eq!(count(0x01, 0x07), 536);
        assert_eq!(log.epochs.len(), 536);
        assert_eq!(log.pvt.len(), 536);
        assert!(log.issues.is_empty(), "{:?}", &log.issues[..log.issues.len().min(5)]);
        let gps = log.ephemerides.iter().filter(|e| e.sat.system == chiro_types::gnss::System::Gps).count();
        let gal = log.ephemerides.iter().filter(|e| e.sat.system == chiro_types::gnss::System::Galileo).count();
        eprintln!("decoded {gps} GPS LNAV and {gal} Galileo I/NAV ephemerides; klobuchar {:?}", log.klobuchar);
        assert!(gps >= 3 && gal >= 3);
        // Every decoded ephemeris puts its satellite where the pseudorange says it is, seen
        // from the receiver's own fix, to within the receiver clock (common to all) plus metres.
        let pvt = log.pvt[log.pvt.len() / 2];
        let rx = Geodetic::from_deg(pvt.lat_deg, pvt.lon_deg, pvt.height_m).to_ecef();
        let epoch = log
            .epochs
            .iter()
            .find(|e| e.time.is_some_and(|t| (t.tow_s * 1e3 - f64::from(pvt.itow_ms)).abs() < 60.0))
            .unwrap();
        let mut store = EphemerisStore::new();
        for e in &log.ephemerides {
            store.insert(*e);
        }
        let t = epoch.time.unwrap();
        let mut offsets = Vec::new();
        for o in epoch.observations.iter().filter(|o| o.signal.band == 1) {
            let Some(pr) = o.pseudorange_m else { continue };
            let Some(sv) = store.satellite_for_pseudorange(o.sat, &t, pr) else { continue };
            let range = (sv.position - rx).norm();
            offsets
                .push((o.sat, pr - range + (sv.clock_bias_s - sv.group_delay_s) * chiro_types::gnss::SPEED_OF_LIGHT));
        }
        assert!(offsets.len() >= 6, "{offsets:?}");
        let median = {
            let mut v: Vec<f64> = offsets.iter().map(|(_, o)| *o).collect();
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        for (sat, o) in &offsets {
            // Per-system clock offsets (GPS vs Galileo) are a few ns; atmosphere a few m.
            assert!((o - median).abs() < 60.0, "{sat}: {o} vs median {median}");
        }
    }

    /// Where the walk's (6.4 E, 5.3 N) m offset and 21 m height offset come from: the `.pos`
    /// "RTK reference" is the receiver's own real-time RTK fix. Its latitude and longitude equal
    /// NAV-PVT's at every one of the 536 epochs, and its height column is NAV-PVT's `hMSL`
    /// (above the geoid), not the ellipsoidal height SPP gives: the receiver's geoid separation
    /// here is −21.39 m (its NMEA GGA sentences in the same log say the same, with fix quality
    /// 4/5 = RTK fixed/float and a correction age of 0.3–1.3 s). An RTK fix is relative to its
    /// base station's coordinates, so an error in those shifts the whole track by a constant:
    /// SPP (broadcast orbits, absolute; 1.09 m against GEONET 0759's surveyed position) and the
    /// IMU+GNSS window both sit 8.3 m from it with 1.2 m and 0.5 m of scatter about that
    /// constant (the noisier ionosphere-free SPP, 3.8 m of scatter, agrees within its noise);
    /// a timing error would flip sign with the walking direction (the walk goes back and forth),
    /// and datum (ITRF vs NAD83, about 1.5 m here) or antenna offsets are far smaller. The
    /// horizontal offset is the reference's (its base position), the height offset its datum.
    #[test]
    fn rtk_reference_is_the_receivers_own_fix_with_msl_heights() {
        let Some(dir) = data_dir("gnss-imu-ublox-walk") else { return };
        let log = ubx::read_file(&dir.join("gnss_1730.ubx")).unwrap();
        let text = std::fs::read_to_string(dir.join("gnss_1730_sf.pos")).unwrap();
        let mut matched = 0;
        for line in text.lines().filter(|l| !l.starts_with('%')) {
            let f: Vec<&str> = line.split_whitespace().collect();
            let d: Vec<u32> = f[0].split('/').map(|x| x.parse().unwrap()).collect();
            let hms: Vec<f64> = f[1].split(':').map(|x| x.parse().unwrap()).collect();
            let t = rinex::gps_time_from_civil(d[0] as i32, d[1], d[2], hms[0] as u32, hms[1] as u32, hms[2]).unwrap();
            // The .pos stamps are NAV-PVT's iTOW less 1 ms of rounding.
            let itow = ((t.tow_s * 1e3 / 250.0).round() * 250.0) as u32;
            let Some(pvt) = log.pvt.iter().find(|p| p.itow_ms == itow) else { continue };
            let (lat, lon, h): (f64, f64, f64) = (f[2].parse().unwrap(), f[3].parse().unwrap(), f[4].parse().unwrap());
            assert!((lat - pvt.lat_deg).abs() < 1.5e-7 && (lon - pvt.lon_deg).abs() < 1.5e-7, "{line}");
            assert!((h - pvt.height_msl_m).abs() < 2e-3, "{line}: height {h} vs hMSL {}", pvt.height_msl_m);
            assert!((pvt.height_m - pvt.height_msl_m + 21.387).abs() < 0.01, "geoid separation");
            matched += 1;
        }
        eprintln!("RTK reference = NAV-PVT at {matched} epochs (lat/lon to 1e-7 deg, height = hMSL)");
        assert_eq!(matched, 536);
    }

    /// The RTK reference track: (GPS time, ECEF).
    /// The `.pos` heights are above the geoid: the receiver's NAV-PVT gives the undulation
    /// (ellipsoidal − MSL height, 21.4 m here), applied to every fix.
    fn rtk_track(dir: &std::path::Path, undulation_m: f64) -> Vec<(f64, Vector3<f64>, Vector3<f64>)> {
        let text = std::fs::read_to_string(dir.join("gnss_1730_sf.pos")).unwrap();
        let mut out = Vec::new();
        for line in text.lines().filter(|l| !l.starts_with('%')) {
            let f: Vec<&str> = line.split_whitespace().collect();
            let d: Vec<u32> = f[0].split('/').map(|x| x.parse().unwrap()).collect();
            let hms: Vec<f64> = f[1].split(':').map(|x| x.parse().unwrap()).collect();
            let t = rinex::gps_time_from_civil(d[0] as i32, d[1], d[2], hms[0] as u32, hms[1] as u32, hms[2]).unwrap();
            let h: f64 = f[4].parse().unwrap();
            let g = Geodetic::from_deg(f[2].parse().unwrap(), f[3].parse().unwrap(), h - undulation_m);
            // Velocity columns are north, east, up.
            let v: Vec<f64> = f[15..18].iter().map(|x| x.parse().unwrap()).collect();
            out.push((t.secs_since_epoch(), g.to_ecef(), Vector3::new(v[1], v[0], v[2])));
        }
        out
    }

    #[test]
    fn spp_on_the_walk_against_rtk() {
        let Some(dir) = data_dir("gnss-imu-ublox-walk") else { return };
        let log = ubx::read_file(&dir.join("gnss_1730.ubx")).unwrap();
        let mut store = EphemerisStore::new();
        for e in &log.ephemerides {
            store.insert(*e);
        }
        store.klobuchar = log.klobuchar.or(Some(chiro_estimator::gnss::models::FALLBACK_KLOBUCHAR));
        let undulation_m = log.pvt[0].height_msl_m - log.pvt[0].height_m;
        let rtk = rtk_track(&dir, undulation_m);
        // (ionosphere-free, bound on horizontal RMS, on 3-D RMS, on horizontal RMS about the mean)
        for (iono_free, h_bound, d_bound, demeaned_bound) in [(false, 10.0, 15.0, 2.5), (true, 12.0, 18.0, 5.0)] {
            let config = SppConfig { cn0_mask_dbhz: 25.0, ionosphere_free: iono_free, ..SppConfig::default() };
            let sols = chiro_estimator::gnss::solve_all(&log.epochs, &store, &config);
            let (mut h2, mut d2, mut n, mut failed) = (0.0, 0.0, 0usize, 0usize);
            let mut mean = Vector3::zeros();
            let mut errors = Vec::new();
            let (mut vel2, mut nv) = (0.0, 0usize);
            let mut vel_sq_axes = Vector3::zeros();
            for s in &sols {
                let Ok(s) = s else {
                    failed += 1;
                    continue;
                };
                let t = s.time.secs_since_epoch();
                let Some((_, truth, truth_vel)) = rtk.iter().find(|(tr, ..)| (tr - t).abs() < 0.02) else { continue };
                let frame = chiro_types::geo::EnuFrame::new(Geodetic::from_ecef(truth).unwrap());
                let e = frame.to_enu(&s.position_ecef);
                if let Some(v) = s.velocity_ecef {
                    let dv = frame.enu_from_ecef() * v - truth_vel;
                    vel2 += dv.norm_squared();
                    vel_sq_axes += dv.component_mul(&dv);
                    nv += 1;
                }
                mean += e;
                errors.push(e);
                h2 += e.x * e.x + e.y * e.y;
                d2 += e.norm_squared();
                n += 1;
            }
            let (h, d) = ((h2 / n as f64).sqrt(), (d2 / n as f64).sqrt());
            mean /= n as f64;
            // The error about its mean: what remains once the reference's constant offset (its
            // base position, see the report) is removed.
            let h_demeaned = (errors.iter().map(|e| (e - mean).xy().norm_squared()).sum::<f64>() / n as f64).sqrt();
            eprintln!(
                "walk SPP (iono-free {iono_free}) vs RTK: {n} epochs matched, {failed} failed, horizontal RMS {h:.2} m, \
             3-D RMS {d:.2} m, mean ENU {:.2?}, horizontal RMS about the mean {h_demeaned:.2} m",
                mean.as_slice()
            );
            assert!(h_demeaned < demeaned_bound, "{h_demeaned}");
            let vel_rms = (vel2 / nv as f64).sqrt();
            let axes = (vel_sq_axes / nv as f64).map(f64::sqrt);
            eprintln!(
                "  Doppler velocity vs RTK velocity: 3-D RMS {vel_rms:.3} m/s over {nv} epochs (E, N, U RMS {:.3?})",
                axes.as_slice()
            );
            // Unweighted, no outlier rejection yet: 0.6 m/s, mostly vertical (see the crate report).
            assert!(nv > 500 && vel_rms < 1.0, "{vel_rms}");
            assert!(n > 500, "{n}");
            assert!(h < h_bound && d < d_bound, "{h} {d}");
        }
    }

    /// Tightly coupled IMU + GNSS on the walk: pseudorange and Doppler factors per satellite
    /// (1 Hz keyframes, GPS + Galileo clocks), the IMU between them; against the RTK track, next
    /// to SPP on the same epochs. ψ (IMU heading against ENU) comes from `window::init`.
    #[test]
    fn imu_gnss_window_on_the_walk_against_rtk() {
        use chiro_estimator::preintegration::{ImuNoise, Preintegrated};
        use chiro_estimator::window::gnss_input::{GnssInputConfig, measurements_from_epoch};
        use chiro_estimator::window::init::{InitConfig, fit_yaw, initialize};
        use chiro_estimator::window::{SlidingWindow, WindowConfig};
        use chiro_types::geo::EnuFrame;
        let Some(dir) = data_dir("gnss-imu-ublox-walk") else { return };
        let log = ubx::read_file(&dir.join("gnss_1730.ubx")).unwrap();
        let mut store = EphemerisStore::new();
        for e in &log.ephemerides {
            store.insert(*e);
        }
        store.klobuchar = log.klobuchar.or(Some(chiro_estimator::gnss::models::FALLBACK_KLOBUCHAR));
        let undulation_m = log.pvt[0].height_msl_m - log.pvt[0].height_m;
        let rtk = rtk_track(&dir, undulation_m);
        // IMU: GPST since 1970 without leap seconds; accel in g, gyro in rad/s.
        let text = std::fs::read_to_string(dir.join("imu_1730_sf.csv")).unwrap();
        let imu: Vec<(f64, Vector3<f64>, Vector3<f64>)> = text
            .lines()
            .filter_map(|l| {
                let v: Vec<f64> = l.split(',').filter_map(|x| x.trim().parse().ok()).collect();
                (v.len() >= 7).then(|| {
                    (v[0] - 315_964_800.0, Vector3::new(v[1], v[2], v[3]) * 9.80665, Vector3::new(v[4], v[5], v[6]))
                })
            })
            .collect();
        let spp_config = SppConfig { cn0_mask_dbhz: 25.0, ..SppConfig::default() };
        let epochs: Vec<_> = log.epochs.iter().step_by(4).filter(|e| e.time.is_some()).cloned().collect();
        let spp = chiro_estimator::gnss::solve_all(&epochs, &store, &spp_config);
        let input = GnssInputConfig {
            cn0_mask_dbhz: 25.0,
            pseudorange_sigma_m: 3.0,
            range_rate_sigma_mps: 0.2,
            ..GnssInputConfig::default()
        };
        let noise = ImuNoise {
            accel_sigma: 0.05,
            gyro_sigma: 2e-3,
            integration_sigma: 0.0,
            accel_bias_sigma: 2e-3,
            gyro_bias_sigma: 2e-4,
        };
        // Coarse-to-fine initialization on the first 20 epochs (20 s): SPP, the ENU anchor at the
        // first fix, ψ from the Doppler velocities against the IMU's.
        let init_config = InitConfig::default();
        let init = initialize(&epochs[..20], &store, &imu, None, &spp_config, noise, &init_config).unwrap();
        let geometry = init.geometry;
        eprintln!(
            "walk init: anchor at epoch {}, psi {:.3} rad (fit sigma {:.3}, prior sigma {:.3}), residual RMS {:.3} m/s, \
             excitation {:.2} m/s over {} epochs",
            init.first_epoch,
            init.yaw.yaw_rad,
            init.yaw.yaw_sigma_rad,
            init.prior.yaw_sigma,
            init.yaw.residual_rms_mps,
            init.yaw.excitation_mps,
            init.yaw.epochs
        );
        // The same fit on the RTK velocities of those epochs: ψ as the reference sees it.
        let rtk_velocities: Vec<(f64, Vector3<f64>)> = epochs[init.first_epoch..20]
            .iter()
            .filter_map(|e| {
                let t = e.time?.secs_since_epoch();
                rtk.iter().find(|(tr, ..)| (tr - t).abs() < 0.02).map(|(_, _, v)| (t, *v))
            })
            .collect();
        let rtk_fit = fit_yaw(&rtk_velocities, &imu, &init.prior.nav.rotation, noise, &init_config).unwrap();
        // Without the drift term the zero-bias IMU velocity drifts into ψ.
        let plain = InitConfig { remove_drift: false, ..InitConfig::default() };
        let rtk_plain = fit_yaw(&rtk_velocities, &imu, &init.prior.nav.rotation, noise, &plain).unwrap();
        eprintln!(
            "walk init without the drift term: psi from RTK velocities {:.3} rad (residual RMS {:.3} m/s)",
            rtk_plain.yaw_rad, rtk_plain.residual_rms_mps
        );
        let yaw_error = (init.yaw.yaw_rad - rtk_fit.yaw_rad + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
            - std::f64::consts::PI;
        eprintln!(
            "walk init: psi from RTK velocities {:.3} rad (residual RMS {:.3} m/s); SPP/Doppler psi off by {yaw_error:.3} rad",
            rtk_fit.yaw_rad, rtk_fit.residual_rms_mps
        );
        assert!(yaw_error.abs() < init.prior.yaw_sigma && yaw_error.abs() < 0.25, "psi off by {yaw_error} rad");
        for n in [10, 15, 30, 40] {
            match initialize(&epochs[..n], &store, &imu, None, &spp_config, noise, &init_config) {
                Ok(other) => {
                    let rv: Vec<(f64, Vector3<f64>)> = epochs[other.first_epoch..n]
                        .iter()
                        .filter_map(|e| {
                            let t = e.time?.secs_since_epoch();
                            rtk.iter().find(|(tr, ..)| (tr - t).abs() < 0.02).map(|(_, _, v)| (t, *v))
                        })
                        .collect();
                    let rf = fit_yaw(&rv, &imu, &other.prior.nav.rotation, noise, &init_config).unwrap();
                    eprintln!(
                        "walk init on {n} epochs: psi {:.3} rad (prior sigma {:.3}), residual RMS {:.3} m/s; from RTK velocities {:.3} rad",
                        other.yaw.yaw_rad, other.prior.yaw_sigma, other.yaw.residual_rms_mps, rf.yaw_rad
                    )
                }
                Err(e) => eprintln!("walk init on {n} epochs: {e}"),
            }
        }
        // The walker stands still for the first ten seconds: ψ cannot be seen there.
        let standing = initialize(&epochs[..10], &store, &imu, None, &spp_config, noise, &init_config);
        assert!(
            matches!(standing, Err(chiro_estimator::window::init::InitError::YawUnobservable { .. })),
            "{standing:?}"
        );
        // A C/N0 mask no satellite passes: a typed error, not a guess.
        let strict = SppConfig { cn0_mask_dbhz: 60.0, ..spp_config.clone() };
        let refused = initialize(&epochs[..20], &store, &imu, None, &strict, noise, &init_config);
        assert!(
            matches!(refused, Err(chiro_estimator::window::init::InitError::TooFewSatellites { good: 0, .. })),
            "{refused:?}"
        );
        let epochs = &epochs[init.first_epoch..];
        let t_start = init.prior.stamp_s;
        let run = |n: usize| -> (Vec<(f64, Vector3<f64>)>, f64) {
            let config = WindowConfig {
                imu_noise: noise,
                clock_bias_q: 10.0,
                clock_drift_q: 1.0,
                max_iterations: 15,
                relative_tolerance: 1e-6,
                ..WindowConfig::default()
            };
            let mut w = SlidingWindow::new(config, &init.prior).unwrap();
            w.set_geometry(geometry);
            let mut out = Vec::new();
            let mut j = imu.partition_point(|(t, ..)| *t < t_start);
            for (k, epoch) in epochs.iter().take(n).enumerate() {
                let t = epoch.time.unwrap().secs_since_epoch();
                let idx = if k == 0 {
                    0
                } else {
                    let (t_prev, _, bias) = w.latest().unwrap();
                    let mut pim = Preintegrated::new(noise, bias);
                    let mut last = t_prev;
                    while let Some((ti, a, g)) = imu.get(j) {
                        if *ti > t {
                            break;
                        }
                        if *ti > last {
                            let _ = pim.integrate(a, g, ti - last);
                            last = *ti;
                        }
                        j += 1;
                    }
                    if t > last
                        && let Some((_, a, g)) = imu.get(j.saturating_sub(1))
                    {
                        let _ = pim.integrate(a, g, t - last);
                    }
                    w.add_keyframe(t, pim, None).unwrap()
                };
                let (_, p, _) = w.latest().unwrap();
                let approx = geometry.antenna_ecef(&p, w.yaw());
                let (m, _) = measurements_from_epoch(epoch, &store, &approx, &input);
                w.add_gnss(idx, &m).unwrap();
                w.solve().unwrap();
                while let Some((kf, p, _)) = w.marginalize_if_full().unwrap() {
                    out.push((kf.stamp_s, geometry.antenna_ecef(&p, w.yaw())));
                }
            }
            for i in 0..w.keyframes().len() {
                let (p, _) = w.nav(i).unwrap();
                out.push((w.keyframes()[i].stamp_s, geometry.antenna_ecef(&p, w.yaw())));
            }
            (out, w.yaw())
        };
        let (track, yaw_final) = run(epochs.len());
        let stats = |fixes: &[(f64, Vector3<f64>)]| {
            let mut errors = Vec::new();
            for (t, x) in fixes {
                let Some((_, truth, _)) = rtk.iter().find(|(tr, ..)| (tr - t).abs() < 0.02) else { continue };
                let frame = EnuFrame::new(Geodetic::from_ecef(truth).unwrap());
                errors.push((*t, frame.to_enu(x)));
            }
            let n = errors.len() as f64;
            let mean = errors.iter().map(|(_, e)| *e).sum::<Vector3<f64>>() / n;
            let h = (errors.iter().map(|(_, e)| e.xy().norm_squared()).sum::<f64>() / n).sqrt();
            let d = (errors.iter().map(|(_, e)| e.norm_squared()).sum::<f64>() / n).sqrt();
            let hd = (errors.iter().map(|(_, e)| (e - mean).xy().norm_squared()).sum::<f64>() / n).sqrt();
            (errors.len(), h, d, hd, mean)
        };
        let spp_fixes: Vec<(f64, Vector3<f64>)> =
            spp.iter().filter_map(|s| s.as_ref().ok()).map(|s| (s.time.secs_since_epoch(), s.position_ecef)).collect();
        // The same epochs for both: those the window estimated and SPP solved.
        let common: Vec<(f64, Vector3<f64>)> =
            track.iter().filter(|(t, _)| spp_fixes.iter().any(|(ts, _)| (ts - t).abs() < 1e-3)).copied().collect();
        let spp_common: Vec<(f64, Vector3<f64>)> =
            spp_fixes.iter().filter(|(t, _)| common.iter().any(|(tc, _)| (tc - t).abs() < 1e-3)).copied().collect();
        let (nw, hw, dw, hdw, mw) = stats(&common);
        let (ns, hs, ds, hds, ms) = stats(&spp_common);
        eprintln!(
            "walk, psi init {:.3} rad, final {yaw_final:.3} rad: window {nw} epochs: horizontal RMS {hw:.2} m, 3-D {dw:.2} m, horizontal about the mean {hdw:.2} m, mean ENU {:.2?}",
            init.yaw.yaw_rad,
            mw.as_slice()
        );
        eprintln!(
            "walk SPP same epochs {ns}: horizontal RMS {hs:.2} m, 3-D {ds:.2} m, horizontal about the mean {hds:.2} m, mean ENU {:.2?}",
            ms.as_slice()
        );
        assert!(nw > 100 && nw == ns);
        // The reference's constant offset (see the SPP test) dominates both absolute RMS; about
        // the mean the window halves SPP's error.
        assert!(hdw < 0.7 * hds, "window {hdw} m vs SPP {hds} m about the mean");
        assert!(dw < ds && hw < hs + 0.1, "window {hw} / {dw} m vs SPP {hs} / {ds} m");
    }
}

/// GTSAM's IMUKittiExampleGPS on the same files: 469 states, 3-D RMS 0.77 m against the GPS
/// fixes (`gtsam_reference_result.csv`). The fixed-lag window (50 keyframes) must stay near it.
#[test]
fn kitti_imu_gps_matches_gtsam_example() {
    use chiro_estimator::kitti::{KittiConfig, run_dir};
    let Some(dir) = data_dir("imu-gps-kitti") else { return };
    let r = run_dir(&dir, &KittiConfig::default()).unwrap();
    eprintln!("KITTI IMU+GPS: {} states, 3-D RMS {:.3} m, max {:.3} m", r.states.len(), r.rms_m, r.max_error_m);
    assert_eq!(r.states.len(), 469);
    assert_eq!(r.gps_factors, 46);
    assert!(r.rms_m < 0.85, "3-D RMS {} m (GTSAM 0.77 m)", r.rms_m);
    assert!(r.max_error_m < 3.5, "max {} m (GTSAM about 2.8 m)", r.max_error_m);
    // Monotonic times, one state per GPS fix from the first used.
    assert!(r.states.windows(2).all(|w| w[1].0 > w[0].0));
}

/// The KITTI example's fast settings (a small initial λ, solves only after keyframes that a GPS
/// factor joined) against the solver's defaults (λ 1e-4, a solve after every keyframe): the
/// same estimate to a few millimetres at every state.
#[test]
fn kitti_fast_settings_match_solving_every_keyframe() {
    use chiro_estimator::kitti::{KittiConfig, run_dir};
    let Some(dir) = data_dir("imu-gps-kitti") else { return };
    let fast = run_dir(&dir, &KittiConfig::default()).unwrap();
    let every = KittiConfig { solve_every_keyframe: true, initial_lambda: 1e-4, ..KittiConfig::default() };
    let slow = run_dir(&dir, &every).unwrap();
    assert_eq!(fast.states.len(), slow.states.len());
    let worst = fast
        .states
        .iter()
        .zip(&slow.states)
        .map(|((ta, a), (tb, b))| {
            assert_eq!(ta, tb);
            (a.position - b.position).norm()
        })
        .fold(0.0f64, f64::max);
    eprintln!("KITTI fast vs every-keyframe solves: largest position difference {worst:.2e} m");
    assert!(worst < 5e-3, "largest position difference {worst} m");
    assert!((fast.rms_m - slow.rms_m).abs() < 1e-3, "RMS {} vs {} m", fast.rms_m, slow.rms_m);
}

/// The tightly coupled window on GEONET 0759's real pseudoranges and broadcast ephemerides: a
/// static receiver (a stationary, noise-free IMU between the 30-s epochs), ENU anchored at the
/// first SPP fix. Against the surveyed position, next to SPP on the same epochs.
#[test]
fn window_on_geonet_pseudoranges_beats_spp() {
    use chiro_estimator::preintegration::{ImuBias, ImuNoise, NavState, Preintegrated};
    use chiro_estimator::window::gnss_input::{GnssInputConfig, measurements_from_epoch};
    use chiro_estimator::window::{GnssGeometry, InitialPrior, SlidingWindow, WindowConfig};
    use chiro_types::geo::{EnuFrame, Geodetic};
    let Some(dir) = data_dir("gnss-rinex") else { return };
    let obs = rinex::read_observation_file(&dir.join("07590920.05o")).unwrap();
    let nav = rinex::read_navigation_file(&dir.join("07590920.05n")).unwrap();
    let mut store = EphemerisStore::new();
    for e in nav.kepler {
        store.insert(e);
    }
    store.klobuchar = nav.klobuchar;
    let truth = Vector3::from(STATION_0759);
    let first = solve_epoch(&obs.epochs[0], &store, &SppConfig::default(), None).unwrap();
    let anchor = EnuFrame::new(Geodetic::from_ecef(&first.position_ecef).unwrap());
    let geometry = GnssGeometry { anchor, lever_arm_body_m: Vector3::zeros() };
    // Geodetic receivers steer their clocks in jumps: let the clock walk freely between epochs.
    let config = WindowConfig { clock_bias_q: 1e8, clock_drift_q: 1e2, ..WindowConfig::default() };
    let rot = chiro_estimator::so3::exp(&Vector3::zeros());
    let start = NavState { rotation: rot, velocity: Vector3::zeros(), position: Vector3::zeros() };
    let prior = InitialPrior {
        stamp_s: 0.0,
        nav: start,
        nav_sigmas: [0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 100.0, 100.0, 100.0],
        bias: ImuBias::default(),
        bias_sigmas: [0.01, 0.01, 0.01, 1e-4, 1e-4, 1e-4],
        yaw_rad: 0.0,
        yaw_sigma: 1e-3,
    };
    let mut w = SlidingWindow::new(config, &prior).unwrap();
    w.set_geometry(geometry);
    let input = GnssInputConfig::default();
    let t0 = obs.epochs[0].time.unwrap().secs_since_epoch();
    let (mut window_sq, mut spp_sq, mut n) = (0.0, 0.0, 0usize);
    let record = |w: &SlidingWindow, p: &NavState, t: f64, window_sq: &mut f64, spp_sq: &mut f64, n: &mut usize| {
        let ecef = w.geometry().unwrap().antenna_ecef(p, w.yaw());
        let epoch = obs.epochs.iter().find(|e| (e.time.unwrap().secs_since_epoch() - t0 - t).abs() < 1e-3).unwrap();
        if let Ok(s) = solve_epoch(epoch, &store, &SppConfig::default(), Some(truth)) {
            *spp_sq += (s.position_ecef - truth).norm_squared();
            *window_sq += (ecef - truth).norm_squared();
            *n += 1;
        }
    };
    for (k, epoch) in obs.epochs.iter().enumerate() {
        let t = epoch.time.unwrap().secs_since_epoch() - t0;
        let idx = if k == 0 {
            0
        } else {
            let (t_prev, _, bias) = w.latest().unwrap();
            let mut pim = Preintegrated::new(ImuNoise::default(), bias);
            let steps = ((t - t_prev) / 0.1).round() as usize;
            for _ in 0..steps {
                pim.integrate(&Vector3::new(0.0, 0.0, 9.81), &Vector3::zeros(), (t - t_prev) / steps as f64).unwrap();
            }
            w.add_keyframe(t, pim, None).unwrap()
        };
        let (_, p, _) = w.latest().unwrap();
        let approx = w.geometry().unwrap().antenna_ecef(&p, w.yaw());
        let (m, _) = measurements_from_epoch(epoch, &store, &approx, &input);
        w.add_gnss(idx, &m).unwrap();
        w.solve().unwrap();
        while let Some((kf, p, _)) = w.marginalize_if_full().unwrap() {
            record(&w, &p, kf.stamp_s, &mut window_sq, &mut spp_sq, &mut n);
        }
    }
    let (window_rms, spp_rms) = ((window_sq / n as f64).sqrt(), (spp_sq / n as f64).sqrt());
    eprintln!("GEONET 0759, {n} epochs: window 3-D RMS {window_rms:.3} m, SPP {spp_rms:.3} m");
    assert!(n > 100);
    assert!(window_rms < spp_rms, "window {window_rms} m vs SPP {spp_rms} m");
}
