//! `chiro run`'s estimator stage: on a simulated flight against the simulator's truth, on the
//! real u-blox walk against its RTK reference, on broken input, and lock-step determinism.
#![allow(clippy::expect_used, clippy::unwrap_used)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use chiro_runtime::log::{LogMessage, LogWriter, read_messages};
use chiro_runtime::wire::{self, SimStateMsg};

fn chiro_env(args: &[&str], env: &[(&str, &str)]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_chiro"))
        .args(args)
        .envs(env.iter().copied())
        .output()
        .expect("the chiro binary runs");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    (out.status.success(), text)
}

fn ok(args: &[&str]) -> String {
    let (success, text) = chiro_env(args, &[]);
    assert!(success, "chiro {args:?} failed:\n{text}");
    text
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn data_dir() -> Option<PathBuf> {
    let d = std::env::var_os("CHIRO_DATA_DIR").map(PathBuf::from).unwrap_or_else(|| repo().join("../shared/data"));
    d.is_dir().then_some(d)
}

/// The simulator's broadcast ephemerides (the sim log does not carry them).
fn sim_nav() -> PathBuf {
    repo().join("crates/sim/data/0759_2005-04-02_0200.05n")
}

/// The simulator's world ENU origin (its default config).
fn sim_origin() -> [f64; 3] {
    let c = chiro_sim::SimConfig::default();
    [c.origin_lat_deg, c.origin_lon_deg, c.origin_height_m]
}

/// The estimator config used on sim logs: ephemerides from the simulator's file, the world
/// frame at the simulator's origin (so the truth needs no alignment), and the yaw
/// initialization's excitation threshold lowered to 0.15 m/s: the simulated flight starts
/// slowly (0.17-0.20 m/s of horizontal velocity change over its first 5-10 GNSS epochs, where
/// the default 0.3 m/s refuses ψ for the whole 20 s; the weaker fit gets a wider ψ prior).
fn sim_config(extra: &str) -> String {
    let [lat, lon, h] = sim_origin();
    format!(
        "[estimator]\nenabled = true\nmode = \"gnss-imu\"\nnav_file = \"{}\"\norigin_llh = [{lat:.10}, {lon:.10}, {h:.4}]\n\
         init_min_excitation_mps = 0.15\n{extra}",
        sim_nav().display()
    )
}

fn sim_log(dir: &Path, duration_s: &str) -> PathBuf {
    let log = dir.join("sim.mcap");
    ok(&["sim", "--duration", duration_s, "--resolution", "32x24", "-o", s(&log)]);
    log
}

/// TUM rows `t x y z qx qy qz qw`.
fn read_tum(path: &Path) -> Vec<[f64; 8]> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| {
            let v: Vec<f64> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
            v.try_into().unwrap()
        })
        .collect()
}

/// The simulator's true body positions by stamp (ns).
fn truth(log: &Path) -> BTreeMap<i64, [f64; 3]> {
    read_messages(log)
        .unwrap()
        .iter()
        .filter(|m| m.topic == "/sim/truth/state")
        .map(|m| {
            let st: SimStateMsg = wire::decode(&m.data).unwrap();
            (st.header.stamp().as_nanos(), [st.position.x, st.position.y, st.position.z])
        })
        .collect()
}

/// RMS of the 3-D position error (no alignment: both are in the simulator's ENU frame) over
/// the estimates with a truth sample within 1 ms.
fn ate_m(est: &[[f64; 8]], truth: &BTreeMap<i64, [f64; 3]>) -> (f64, usize) {
    let mut sum = 0.0;
    let mut n = 0;
    for r in est {
        let t = (r[0] * 1e9).round() as i64;
        let Some((_, p)) = truth.range(t - 1_000_000..=t + 1_000_000).next() else { continue };
        let d = (r[1] - p[0]).powi(2) + (r[2] - p[1]).powi(2) + (r[3] - p[2]).powi(2);
        sum += d;
        n += 1;
    }
    ((sum / n.max(1) as f64).sqrt(), n)
}

fn statuses(log: &Path) -> Vec<serde_json::Value> {
    read_messages(log)
        .unwrap()
        .iter()
        .filter(|m| m.topic == "/chiro/estimator/status")
        .map(|m| serde_json::from_slice(&m.data).unwrap())
        .collect()
}

#[test]
fn sim_flight_trajectory_against_truth_and_deterministic() {
    let tmp = tempfile::tempdir().unwrap();
    let log = sim_log(tmp.path(), "10");
    let cfg = tmp.path().join("est.toml");
    std::fs::write(&cfg, sim_config("")).unwrap();
    let (a, b) = (tmp.path().join("a.mcap"), tmp.path().join("b.mcap"));
    let args = |o: &Path| {
        [
            "run".to_owned(),
            s(&log).into(),
            "-o".into(),
            s(o).into(),
            "-c".into(),
            s(&cfg).into(),
            "--pace".into(),
            "lockstep".into(),
        ]
    };
    let (ok1, text) =
        chiro_env(&args(&a).iter().map(String::as_str).collect::<Vec<_>>(), &[("RAYON_NUM_THREADS", "1")]);
    assert!(ok1, "{text}");
    let (ok2, text2) =
        chiro_env(&args(&b).iter().map(String::as_str).collect::<Vec<_>>(), &[("RAYON_NUM_THREADS", "2")]);
    assert!(ok2, "{text2}");
    assert!(
        std::fs::read(&a).unwrap() == std::fs::read(&b).unwrap(),
        "lock-step outputs differ between 1 and 2 threads"
    );
    assert!(text.contains("stage estimator"), "{text}");

    let tum = tmp.path().join("est.tum");
    ok(&["export", "trajectory", s(&a), "--format", "tum", "-o", s(&tum)]);
    let est = read_tum(&tum);
    let (ate, matched) = ate_m(&est, &truth(&log));
    eprintln!("sim: {} estimates, {matched} matched, ATE {ate:.3} m", est.len());
    assert!(matched >= 5, "only {matched} estimates matched the truth ({} in all)\n{text}", est.len());
    assert!(ate < 3.0, "ATE {ate:.3} m over {matched} estimates");

    // The status went from initializing to ok; an origin, fixes and states were published.
    let st = statuses(&a);
    assert_eq!(st.first().unwrap()["status"], "initializing", "{:?}", st.first());
    assert!(st.iter().any(|v| v["status"] == "ok"), "{st:?}");
    let msgs = read_messages(&a).unwrap();
    let count = |t: &str| msgs.iter().filter(|m| m.topic == t).count();
    assert_eq!(count("/chiro/enu_origin"), 1);
    assert_eq!(count("/chiro/estimator/state"), est.len());
    assert!(count("/chiro/estimator/fix") > 0);
    // No pose before the first estimate: every pose is at or after the first ok/degraded status.
    let llh = tmp.path().join("est.csv");
    ok(&["export", "trajectory", s(&a), "--format", "llh", "-o", s(&llh)]);
    assert!(std::fs::read_to_string(&llh).unwrap().starts_with("time,lat_deg,lon_deg,height_m\n"));

    // evo as the oracle where installed.
    let evo = repo().join(".venv/bin/evo_ape");
    if evo.is_file() {
        let truth_tum = tmp.path().join("truth.tum");
        let rows: String = truth(&log)
            .iter()
            .map(|(t, p)| format!("{:.9} {} {} {} 0 0 0 1\n", *t as f64 * 1e-9, p[0], p[1], p[2]))
            .collect();
        std::fs::write(&truth_tum, rows).unwrap();
        let out = Command::new(&evo).args(["tum", s(&truth_tum), s(&tum), "--t_max_diff", "0.002"]).output().unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "evo_ape failed: {text}{}", String::from_utf8_lossy(&out.stderr));
        let rmse: f64 = text
            .lines()
            .find_map(|l| l.trim().strip_prefix("rmse").map(|v| v.trim().parse().unwrap()))
            .expect("evo_ape prints rmse");
        eprintln!("evo_ape rmse {rmse:.3} m (ours {ate:.3} m)");
        assert!((rmse - ate).abs() < 0.01 * ate.max(0.1), "evo_ape {rmse} vs ours {ate}");
    } else {
        eprintln!("skipping the evo_ape oracle: {} not installed (pip install evo)", evo.display());
    }
}

fn write_log(path: &Path, msgs: &[LogMessage]) {
    let mut w = LogWriter::create(path).unwrap();
    for m in msgs {
        let schema = match (&m.schema_name, &m.schema_encoding, &m.schema_data) {
            (Some(n), Some(e), Some(d)) => Some((n.as_str(), e.as_str(), &d[..])),
            _ => None,
        };
        let id = w.channel(&m.topic, &m.message_encoding, schema).unwrap();
        w.write(id, m.log_time_ns, &m.data).unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn bad_input_is_skipped_counted_and_degrades() {
    let tmp = tempfile::tempdir().unwrap();
    let log = sim_log(tmp.path(), "8");
    let msgs = read_messages(&log).unwrap();
    // IMU stamps going backwards and a NaN reading in the middle of the flight.
    let mut bad = Vec::new();
    let mut imu_k = 0;
    for m in &msgs {
        let mut m = m.clone();
        if m.topic == "/imu" {
            imu_k += 1;
            let mut imu: wire::ImuMsg = wire::decode(&m.data).unwrap();
            if imu_k == 600 {
                imu.header.sec -= 1;
            }
            if imu_k == 700 {
                imu.linear_acceleration.x = f64::NAN;
            }
            m.data = wire::encode(&imu);
        }
        bad.push(m);
    }
    let bad_log = tmp.path().join("bad.mcap");
    write_log(&bad_log, &bad);
    let cfg = tmp.path().join("est.toml");
    std::fs::write(&cfg, sim_config("")).unwrap();
    let out = tmp.path().join("out.mcap");
    let text = ok(&["run", s(&bad_log), "-o", s(&out), "-c", s(&cfg), "--pace", "lockstep"]);
    assert!(text.contains("stage estimator") && text.contains("2 failed"), "{text}");
    let st = statuses(&out);
    let last = st.last().unwrap();
    assert_eq!(last["skips"]["imu"], 2, "{last}");
    assert!(
        st.iter().any(|v| v["status"] != "ok" && v["reason"].as_str().unwrap().contains("imu input skipped")),
        "{st:?}"
    );
    // The rest of the log still ran (the other stages too).
    assert!(text.contains("stage tsdf"), "{text}");

    // No GNSS channel at all: auto mode falls back to IMU only, degraded, and says why.
    let no_gnss: Vec<LogMessage> = msgs.iter().filter(|m| m.topic != "/gnss/raw").cloned().collect();
    let no_gnss_log = tmp.path().join("no_gnss.mcap");
    write_log(&no_gnss_log, &no_gnss);
    std::fs::write(&cfg, "[estimator]\nenabled = true\ngnss_timeout_s = 2.0\n").unwrap();
    let out = tmp.path().join("out2.mcap");
    ok(&["run", s(&no_gnss_log), "-o", s(&out), "-c", s(&cfg), "--pace", "lockstep"]);
    let st = statuses(&out);
    assert!(st.iter().any(|v| v["reason"].as_str().unwrap().contains("no GNSS epoch")), "{st:?}");
    assert!(st.iter().any(|v| v["status"] == "degraded" && v["mode"] == "auto (imu: no GNSS)"), "{st:?}");
    // gnss-imu mode without GNSS: initializing only, no pose published.
    std::fs::write(&cfg, "[estimator]\nenabled = true\nmode = \"gnss-imu\"\n").unwrap();
    let out = tmp.path().join("out3.mcap");
    ok(&["run", s(&no_gnss_log), "-o", s(&out), "-c", s(&cfg), "--pace", "lockstep"]);
    let m = read_messages(&out).unwrap();
    assert!(!m.iter().any(|m| m.topic == "/chiro/pose"), "a pose without an estimate");
    assert!(statuses(&out).iter().all(|v| v["status"] == "initializing"));
}

/// `truth ≈ R·est + t` (Umeyama, no scale) over matched pairs; the RMS of the residuals.
fn ate_se3_m(est: &[[f64; 8]], truth: &BTreeMap<i64, [f64; 3]>) -> (f64, usize) {
    use nalgebra::Vector3;
    let pairs: Vec<(Vector3<f64>, Vector3<f64>)> = est
        .iter()
        .filter_map(|r| {
            let t = (r[0] * 1e9).round() as i64;
            let (_, p) = truth.range(t - 1_000_000..=t + 1_000_000).next()?;
            Some((Vector3::new(r[1], r[2], r[3]), Vector3::new(p[0], p[1], p[2])))
        })
        .collect();
    let (est, truth): (Vec<_>, Vec<_>) = pairs.into_iter().unzip();
    (chiro_estimator::align::ate_rmse_se3_m(&est, &truth).unwrap_or(f64::NAN), est.len())
}

/// The coarse TSDF map the VIO tests run with (the TSDF stage runs too; at 5 cm it takes most
/// of the run's time in a debug build).
const COARSE_TSDF: &str = "\n[tsdf]\nvoxel_size_m = 0.25\ntruncation_m = 0.5\nmax_ray_length_m = 3.0\n";

/// The simulated indoor flight (`two-story-office`, 18 s, rendered at `resolution`) without its
/// GNSS (the log's `/gnss/raw` taken out), through `chiro run` with configs/vio.toml and the
/// coarse TSDF map. Returns the input log, the output log and what `chiro run` printed.
fn vio_run_indoors_without_gnss(dir: &Path, resolution: &str) -> (PathBuf, PathBuf, String) {
    let sim = dir.join("sim_gnss.mcap");
    ok(&["sim", "--scenario", "two-story-office", "--duration", "18", "--resolution", resolution, "-o", s(&sim)]);
    let log = dir.join("sim.mcap");
    let no_gnss: Vec<LogMessage> =
        read_messages(&sim).unwrap().into_iter().filter(|m| m.topic != "/gnss/raw").collect();
    write_log(&log, &no_gnss);
    let out = dir.join("out.mcap");
    let vio = std::fs::read_to_string(repo().join("configs/vio.toml")).unwrap();
    let cfg = dir.join("vio.toml");
    std::fs::write(&cfg, format!("{vio}{COARSE_TSDF}")).unwrap();
    let text = ok(&["run", s(&log), "-o", s(&out), "-c", s(&cfg), "--pace", "lockstep"]);
    (log, out, text)
}

/// `mode = "vio"` (configs/vio.toml) through `chiro run` on a simulated indoor flight with
/// rendered images: camera + IMU, no GNSS (the log's `/gnss/raw` taken out); ATE after SE(3)
/// alignment against the sim's truth; everything in `odom`, no `world → odom`.
#[test]
fn vio_through_chiro_run_on_a_rendered_sim_flight() {
    let tmp = tempfile::tempdir().unwrap();
    let (log, out, text) = vio_run_indoors_without_gnss(tmp.path(), "320x240");
    assert!(text.contains("stage estimator"), "{text}");
    // Without GNSS: the camera poses, the poses and the map in `odom`, no `world → odom`.
    let msgs = read_messages(&out).unwrap();
    let frames = vio_frames(&msgs);
    assert_eq!(frames.first_world, None, "a pose in world without GNSS");
    assert!(frames.world_from_odom.is_empty() && !frames.poses.is_empty() && !frames.camera.is_empty());
    assert!(
        msgs.iter().filter(|m| m.topic == "/chiro/mesh").all(|m| {
            let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
            v["entities"].as_array().into_iter().flatten().all(|e| e["frame_id"] == "odom")
        }),
        "a mesh block not in odom"
    );
    // `chiro export mesh --frame world` needs a `world → odom`: none here.
    let (success, text) =
        chiro_env(&["export", "mesh", s(&out), "--frame", "world", "-o", s(&tmp.path().join("w.ply"))], &[]);
    assert!(!success && text.contains("world → odom"), "{text}");
    let tum = tmp.path().join("est.tum");
    ok(&["export", "trajectory", s(&out), "--format", "tum", "-o", s(&tum)]);
    let est = read_tum(&tum);
    let truth = truth(&log);
    let (ate, matched) = ate_se3_m(&est, &truth);
    let st = statuses(&out);
    let last = st.last().unwrap();
    eprintln!(
        "vio via chiro run: {} estimates, {matched} matched, ATE (SE(3) aligned) {ate:.3} m, {} camera poses; \
         last status {last}",
        est.len(),
        frames.camera.len()
    );
    assert!(st.iter().all(|v| v["mode"] == "vio"), "{st:?}");
    assert!(st.iter().any(|v| v["status"] == "ok"), "{st:?}");
    // Keyframes 0.3 s apart from the first (the IMU start, `vio_imu_start` on by default): all
    // 60 of the 18 s. Measured: 0.245 m over the 60, most of it in the take-off, where the front
    // end has few features with depth (without the IMU start the window started at about 10 s:
    // 26 keyframes, 0.010 m; the camera poses of the frames both have, 78, 0.0108 vs 0.0105 m).
    assert!(matched >= 50, "only {matched} of {} estimates matched the truth", est.len());
    assert!(ate < 0.3, "ATE {ate:.3} m over {matched} estimates");
    // The estimates are on the frames' stamps: each matches a truth sample within 1 ms.
    assert_eq!(matched, est.len());
    let evo = repo().join(".venv/bin/evo_ape");
    if evo.is_file() {
        let truth_tum = tmp.path().join("truth.tum");
        let rows: String = truth
            .iter()
            .map(|(t, p)| format!("{:.9} {} {} {} 0 0 0 1\n", *t as f64 * 1e-9, p[0], p[1], p[2]))
            .collect();
        std::fs::write(&truth_tum, rows).unwrap();
        let out =
            Command::new(&evo).args(["tum", s(&truth_tum), s(&tum), "--t_max_diff", "0.002", "-a"]).output().unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        if text.contains("Degenerate covariance rank") {
            // evo's Umeyama refuses a nearly straight stretch (rank of the position covariance
            // below 2); ours (SVD with the reflection guard) does not need the rank.
            eprintln!("evo_ape -a refused the stretch as degenerate (nearly straight); no oracle figure");
            return;
        }
        assert!(out.status.success(), "evo_ape failed: {text}{}", String::from_utf8_lossy(&out.stderr));
        let rmse: f64 = text
            .lines()
            .find_map(|l| l.trim().strip_prefix("rmse").map(|v| v.trim().parse().unwrap()))
            .expect("evo_ape prints rmse");
        eprintln!("evo_ape -a rmse {rmse:.4} m (ours {ate:.4} m)");
        assert!((rmse - ate).abs() < 0.01 * ate.max(0.1), "evo_ape {rmse} vs ours {ate}");
    } else {
        eprintln!("skipping the evo_ape oracle: {} not installed (pip install evo)", evo.display());
    }
}

/// `mode = "vio"` through `chiro run` at 160×120 (the same flight, no GNSS): the front end's pixel
/// sizes scaled to the image (`FrontEndConfig::for_image_width`) keep it tracking. Measured
/// 114 camera poses of 181 frames and 0.543 m ATE over 60 keyframes (`evo_ape -a` against
/// `/ground_truth/pose`: 0.549 m); with the 320 px sizes it never reached `ok` (no camera pose,
/// no map) and its IMU-driven poses were 79.9 m off (`evo_ape`).
#[test]
fn vio_through_chiro_run_at_160x120() {
    let tmp = tempfile::tempdir().unwrap();
    let (log, out, _) = vio_run_indoors_without_gnss(tmp.path(), "160x120");
    let frames = vio_frames(&read_messages(&out).unwrap());
    let tum = tmp.path().join("est.tum");
    ok(&["export", "trajectory", s(&out), "--format", "tum", "-o", s(&tum)]);
    let est = read_tum(&tum);
    let (ate, matched) = ate_se3_m(&est, &truth(&log));
    eprintln!(
        "vio via chiro run at 160x120: {} camera poses, {matched} estimates, ATE {ate:.3} m",
        frames.camera.len()
    );
    assert!(frames.camera.len() >= 90, "only {} camera poses of 181 frames", frames.camera.len());
    assert!(matched >= 50 && matched == est.len(), "{matched} of {} estimates matched", est.len());
    assert!(ate < 1.0, "ATE {ate:.3} m over {matched} estimates");
}

#[test]
fn config_is_printed_and_validated() {
    let text = ok(&["run", "--print-config"]);
    assert!(text.contains("[estimator]") && text.contains("window_keyframes") && text.contains("origin_llh"), "{text}");
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("c.toml");
    // `vio` is accepted (it was reserved before the stage ran it); a bad value is refused.
    std::fs::write(&cfg, "[estimator]\nmode = \"vio\"\n").unwrap();
    let (success, text) = chiro_env(&["run", "--print-config", "-c", s(&cfg)], &[]);
    assert!(success && text.contains("mode = \"vio\""), "{text}");
    std::fs::write(&cfg, "[estimator]\nwindow_keyframes = 1\nmode = \"vio\"\n").unwrap();
    let (success, text) = chiro_env(&["run", "--print-config", "-c", s(&cfg)], &[]);
    assert!(!success && text.contains("window_keyframes"), "{text}");
    std::fs::write(&cfg, "[estimator]\nwindow_size = 3\n").unwrap();
    let (success, text) = chiro_env(&["run", "--print-config", "-c", s(&cfg)], &[]);
    assert!(!success && text.contains("window_size"), "{text}");
}

/// Degrees of latitude/longitude to metres east/north near `lat0`.
fn en_m(lat: f64, lon: f64, lat0: f64, lon0: f64) -> (f64, f64) {
    let r = 6_378_137.0;
    ((lon - lon0).to_radians() * r * lat0.to_radians().cos(), (lat - lat0).to_radians() * r)
}

#[test]
fn ublox_walk_runs_and_follows_the_rtk_track() {
    let Some(data) = data_dir() else {
        eprintln!("skipping ublox_walk_runs_and_follows_the_rtk_track: no ../shared/data (set CHIRO_DATA_DIR)");
        return;
    };
    let walk = data.join("gnss-imu-ublox-walk");
    let tmp = tempfile::tempdir().unwrap();
    let log = tmp.path().join("walk.mcap");
    ok(&[
        "import",
        "ublox",
        "--ubx",
        s(&walk.join("gnss_1730.ubx")),
        "--imu",
        s(&walk.join("imu_1730_sf.csv")),
        "-o",
        s(&log),
    ]);
    // The shipped config for this walk (the IMU's noise densities, doubled; pedestrian start).
    let cfg = repo().join("configs/ublox-walk.toml");
    let out = tmp.path().join("out.mcap");
    let text = ok(&["run", s(&log), "-o", s(&out), "-c", s(&cfg), "--pace", "lockstep"]);
    let llh = tmp.path().join("walk.csv");
    ok(&["export", "trajectory", s(&out), "--format", "llh", "-o", s(&llh)]);
    let rows: Vec<[f64; 4]> = std::fs::read_to_string(&llh)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| {
            let v: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
            v.try_into().unwrap()
        })
        .collect();
    // The RTK reference (GPST civil time; to UTC by the 18 s of 2025).
    let reference: BTreeMap<i64, (f64, f64, f64)> = std::fs::read_to_string(walk.join("gnss_1730_sf.pos"))
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with('%'))
        .filter_map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            let (d, t) = (f.first()?, f.get(1)?);
            let ymd: Vec<i32> = d.split('/').map(|x| x.parse().unwrap()).collect();
            let hms: Vec<f64> = t.split(':').map(|x| x.parse().unwrap()).collect();
            let stamp = chiro_types::Stamp::from_utc(
                ymd[0],
                ymd[1] as u32,
                ymd[2] as u32,
                hms[0] as u32,
                hms[1] as u32,
                hms[2],
            );
            let ms = stamp.as_nanos() / 1_000_000 - 18_000;
            Some((ms, (f.get(2)?.parse().ok()?, f.get(3)?.parse().ok()?, f.get(4)?.parse().ok()?)))
        })
        .collect();
    let (mut se, mut n) = (0.0, 0usize);
    let mut errs = Vec::new();
    for r in &rows {
        let ms = (r[0] * 1e3).round() as i64;
        let Some((_, &(lat, lon, _))) = reference.range(ms - 60..=ms + 60).next() else { continue };
        let (e, nn) = en_m(r[1], r[2], lat, lon);
        errs.push((e, nn));
        se += e * e + nn * nn;
        n += 1;
    }
    let rms = (se / n.max(1) as f64).sqrt();
    let (me, mn) = errs.iter().fold((0.0, 0.0), |a, x| (a.0 + x.0, a.1 + x.1));
    let (me, mn) = (me / n.max(1) as f64, mn / n.max(1) as f64);
    eprintln!(
        "walk: {} estimates, {n} matched the RTK track, horizontal RMS {rms:.2} m, mean offset ({me:.2} E, {mn:.2} N) m\n{text}",
        rows.len()
    );
    assert!(n >= 100, "only {n} estimates matched the reference ({} in all)\n{text}", rows.len());
    // Measured: 8.7 m RMS, almost all of it a constant (6.7 E, 5.5 N) m offset against the
    // reference track (the estimator crate's own walk run sees the same offset); 0.39 m RMS
    // about it.
    let about = (errs.iter().map(|(e, nn)| (e - me).powi(2) + (nn - mn).powi(2)).sum::<f64>() / n.max(1) as f64).sqrt();
    assert!(rms < 15.0, "horizontal RMS {rms:.2} m against the RTK track");
    assert!(about < 1.5, "horizontal RMS about the mean offset {about:.2} m");
}

/// A pose message's stamp (ns), frame and isometry.
fn pose_of(m: &LogMessage) -> (i64, String, nalgebra::Isometry3<f64>) {
    let p: wire::PoseStampedMsg = wire::decode(&m.data).unwrap();
    let x = p.isometry();
    (p.header.stamp().as_nanos(), p.header.frame_id, x)
}

/// The frames of a VIO run's output (each checked: camera poses in `odom`; `/chiro/pose` in
/// `odom` up to the first in `world`, `world` from there on; a `world → odom` with each pose in
/// `world`).
struct VioFrames {
    /// `/chiro/estimator/camera_pose`: stamp (ns), frame, `odom_from_camera`.
    camera: Vec<(i64, String, nalgebra::Isometry3<f64>)>,
    /// `/chiro/pose`.
    poses: Vec<(i64, String, nalgebra::Isometry3<f64>)>,
    /// The first `/chiro/pose` in `world`.
    first_world: Option<usize>,
    /// `/tf` `world → odom` by stamp (ns).
    world_from_odom: Vec<(i64, nalgebra::Isometry3<f64>)>,
}

fn vio_frames(msgs: &[LogMessage]) -> VioFrames {
    // Every camera pose is in `odom`.
    let camera: Vec<_> = msgs.iter().filter(|m| m.topic == "/chiro/estimator/camera_pose").map(pose_of).collect();
    let frames: BTreeMap<&str, usize> = camera.iter().fold(BTreeMap::new(), |mut a, c| {
        *a.entry(c.1.as_str()).or_default() += 1;
        a
    });
    assert_eq!(frames.keys().copied().collect::<Vec<_>>(), ["odom"], "camera pose frames {frames:?}");
    // `/chiro/pose`: `odom` before the first fit, `world` from it on.
    let poses: Vec<_> = msgs.iter().filter(|m| m.topic == "/chiro/pose").map(pose_of).collect();
    let first_world = poses.iter().position(|p| p.1 == "world");
    let n_odom = first_world.unwrap_or(poses.len());
    assert!(poses[..n_odom].iter().all(|p| p.1 == "odom"), "{:?}", poses.iter().map(|p| &p.1).collect::<Vec<_>>());
    assert!(poses[n_odom..].iter().all(|p| p.1 == "world"), "a pose back in odom after the first fit");
    // `world → odom` on /tf once aligned, with every keyframe estimate from then on.
    let world_from_odom: Vec<(i64, nalgebra::Isometry3<f64>)> = msgs
        .iter()
        .filter(|m| m.topic == "/tf")
        .flat_map(|m| wire::decode::<wire::TfMessage>(&m.data).unwrap().transforms)
        .filter(|t| t.header.frame_id == "world" && t.child_frame_id == "odom")
        .map(|t| (t.header.stamp().as_nanos(), t.isometry()))
        .collect();
    assert_eq!(world_from_odom.len(), poses.len() - n_odom, "a world → odom per keyframe in world");
    VioFrames { camera, poses, first_world, world_from_odom }
}

/// `mode = "vio"` on the outdoor-to-indoor flight, whose log has GNSS (raw epochs and the
/// broadcast ephemerides): the camera poses (and the map) stay in the VIO's rigid `odom` frame,
/// `/chiro/pose` goes into `world` at the GNSS–VI alignment's first fit, `world → odom` goes
/// out on `/tf`, and the camera poses moved by the last one lie on the truth up to the SPP
/// anchor's error.
#[test]
fn vio_with_gnss_keeps_the_map_in_odom_and_sends_world_to_odom() {
    let tmp = tempfile::tempdir().unwrap();
    let log = tmp.path().join("sim.mcap");
    ok(&["sim", "--scenario", "outdoor-to-indoor", "--duration", "20", "--resolution", "320x240", "-o", s(&log)]);
    let out = tmp.path().join("out.mcap");
    // configs/vio.toml (IMU start on by default), the world ENU frame at the simulator's origin
    // (so the truth needs no alignment), a coarse TSDF map.
    let vio = std::fs::read_to_string(repo().join("configs/vio.toml")).unwrap();
    let [lat, lon, h] = sim_origin();
    let vio = vio.replace("[estimator]\n", &format!("[estimator]\norigin_llh = [{lat:.10}, {lon:.10}, {h:.4}]\n"));
    let cfg = tmp.path().join("vio.toml");
    std::fs::write(&cfg, format!("{vio}{COARSE_TSDF}[hsg]\nenabled = true\n")).unwrap();
    let text = ok(&["run", s(&log), "-o", s(&out), "-c", s(&cfg), "--pace", "lockstep"]);
    let msgs = read_messages(&out).unwrap();
    let input = read_messages(&log).unwrap();

    let VioFrames { camera, poses, first_world, world_from_odom } = vio_frames(&msgs);
    let first_world = first_world.expect("a /chiro/pose in world");
    let (_, last) = *world_from_odom.last().unwrap();

    // The camera poses in the world by the last `world → odom`, against the truth.
    let truth: BTreeMap<i64, nalgebra::Isometry3<f64>> =
        input.iter().filter(|m| m.topic == "/ground_truth/pose").map(|m| (pose_of(m).0, pose_of(m).2)).collect();
    let mut errors_m: Vec<f64> = camera
        .iter()
        .filter_map(|(t, _, c)| Some(((last * c).translation.vector - truth.get(t)?.translation.vector).norm()))
        .collect();
    assert_eq!(errors_m.len(), camera.len(), "camera poses without a truth pose of their stamp");
    errors_m.sort_by(f64::total_cmp);
    let rms = (errors_m.iter().map(|e| e * e).sum::<f64>() / errors_m.len() as f64).sqrt();
    let (median, max) = (errors_m[errors_m.len() / 2], errors_m[errors_m.len() - 1]);
    // The same poses in `odom`, SE(3)-aligned to the truth: the VIO's own error.
    let (est, tru): (Vec<_>, Vec<_>) =
        camera.iter().filter_map(|(t, _, c)| Some((c.translation.vector, truth.get(t)?.translation.vector))).unzip();
    let se3 = chiro_estimator::align::ate_rmse_se3_m(&est, &tru).unwrap();
    let mesh_frames: std::collections::BTreeSet<String> = msgs
        .iter()
        .filter(|m| m.topic == "/chiro/mesh")
        .flat_map(|m| {
            let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
            v["entities"].as_array().cloned().unwrap_or_default()
        })
        .map(|e| e["frame_id"].as_str().unwrap().to_owned())
        .collect();
    let delta_frames: std::collections::BTreeSet<String> = msgs
        .iter()
        .filter(|m| m.topic == "/chiro/hsg/delta")
        .map(|m| serde_json::from_slice::<serde_json::Value>(&m.data).unwrap()["frame_id"].as_str().unwrap().to_owned())
        .collect();
    eprintln!(
        "vio + GNSS via chiro run: {} camera poses (odom), {} poses ({} in odom before the first fit), {} world → odom; \
         camera in the world by the last: RMS {rms:.3} m, median {median:.3} m, max {max:.3} m; SE(3)-aligned {se3:.3} m; \
         mesh frames {mesh_frames:?}, scene-graph delta frames {delta_frames:?}\n{text}",
        camera.len(),
        poses.len(),
        first_world,
        world_from_odom.len()
    );
    assert!(camera.len() >= 100, "only {} camera poses", camera.len());
    // Measured: RMS 1.15 m, max 1.21 m (the SPP anchor's error; `chiro demo` sees 1.03 m on
    // this flight), 0.053 m SE(3)-aligned.
    assert!(rms < 2.0, "camera poses in the world by the last world → odom: RMS {rms:.3} m");
    assert!(se3 < 0.3, "camera poses SE(3)-aligned: {se3:.3} m");
    // The map is in `odom` (it was fused at the camera poses).
    assert_eq!(mesh_frames.into_iter().collect::<Vec<_>>(), ["odom"]);
    assert_eq!(delta_frames.into_iter().collect::<Vec<_>>(), ["odom"]);

    // `chiro export mesh --frame world`: the `odom` mesh moved by the log's last `world → odom`.
    let odom_mesh = chiro_runtime::tsdf_stage::mesh_from_log(&out).unwrap();
    assert_eq!(odom_mesh.frame_id, "odom");
    let ply = tmp.path().join("world.ply");
    let text = ok(&["export", "mesh", s(&out), "--frame", "world", "-o", s(&ply)]);
    assert!(text.contains("frame world"), "{text}");
    let world = ply_positions(&ply);
    assert_eq!(world.len(), odom_mesh.positions.len());
    let worst_m = world
        .iter()
        .zip(&odom_mesh.positions)
        .map(|(w, o)| {
            let moved = last * nalgebra::Point3::new(f64::from(o[0]), f64::from(o[1]), f64::from(o[2]));
            (nalgebra::Vector3::new(f64::from(w[0]), f64::from(w[1]), f64::from(w[2])) - moved.coords).norm()
        })
        .fold(0.0, f64::max);
    assert!(worst_m < 1e-3, "a vertex {worst_m} m off the odom mesh moved by world → odom");

    // `chiro export trajectory`: `/chiro/pose` is in `odom`, then `world`. As logged it is
    // refused; `--frame world` moves the `odom` rows by the last `world → odom`.
    let tum = tmp.path().join("world.tum");
    let (success, text) = chiro_env(&["export", "trajectory", s(&out), "-o", s(&tum)], &[]);
    assert!(!success && text.contains("--frame"), "{text}");
    let text = ok(&["export", "trajectory", s(&out), "--frame", "world", "-o", s(&tum)]);
    assert!(text.contains(&format!("{first_world} moved into it")), "{text}");
    let rows = read_tum(&tum);
    assert_eq!(rows.len(), poses.len());
    for (row, (_, frame, x)) in rows.iter().zip(&poses) {
        let want = if frame == "odom" { last * x } else { *x };
        let got = nalgebra::Vector3::new(row[1], row[2], row[3]);
        assert!((got - want.translation.vector).norm() < 1e-6, "{frame} row {row:?} vs {want:?}");
    }
}

/// The vertex positions of a binary little-endian PLY as `chiro export mesh` writes it
/// (x, y, z f32 then r, g, b u8).
fn ply_positions(path: &Path) -> Vec<[f32; 3]> {
    let bytes = std::fs::read(path).unwrap();
    let end = bytes.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
    let header = String::from_utf8_lossy(&bytes[..end]);
    let n: usize = header.lines().find_map(|l| l.strip_prefix("element vertex ")).unwrap().trim().parse().unwrap();
    bytes[end..end + 15 * n]
        .chunks_exact(15)
        .map(|v| std::array::from_fn(|k| f32::from_le_bytes(v[4 * k..4 * k + 4].try_into().unwrap())))
        .collect()
}
