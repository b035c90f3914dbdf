//! The VIO's start on `chiro demo`'s flight: the simulator's outdoor-to-indoor scenario (seed 0,
//! 40 s) rendered at each resolution given (default 160x120 and 320x240), run through
//! [`Driver::with_vio`] on the rendered colour + measured depth (u16 mm), the 200 Hz IMU and the
//! GNSS epochs, in the demo's order (per sample: IMU then `poll`, epochs, frames then
//! `predict`), with the demo's VIO settings (`vio_config` of `src/commands/demo.rs`).
//!
//! Prints per resolution: the time of the first `Status::Ok`, the counters, keyframes by
//! status, the fraction of camera frames with a predicted pose, the SE(3)-aligned ATE of those
//! predicted body positions (the VIO's odometry frame) against the truth, and the world-frame
//! ATE (no alignment) once the GNSS–VI alignment has a fit.
//!
//! Each resolution runs twice: with the demo's settings as they are ("before") and with
//! [`recommended`] on top ("after": the IMU start).
//!
//! `cargo run -p chiro-estimator --example vio_door [--] [WxH ...] [--duration S] [--seed N] [--verbose]`
//! (`--verbose`: every status change, with the frame's feature count; `VIO_ONLY=before|after`
//! runs one of the two; `VIO_SET="fb=1.0 mintr=8 ..."` overrides settings, see `env_tweaks`;
//! `VIO_KF=1` prints the front end's and window's counters per keyframe, `VIO_ERR=1` the aligned
//! error every 20 frames, `VIO_DUMP=DIR` writes every 20th frame's colour and depth as PNG).

use std::collections::BTreeMap;

use chiro_estimator::driver::{Driver, DriverConfig, DriverMode, Status};
use chiro_estimator::gnss::{EphemerisStore, SppConfig, models};
use chiro_estimator::preintegration::ImuNoise;
use chiro_estimator::vio::{Vio, VioConfig};
use chiro_estimator::vision::{DepthInput, FrontEndConfig};
use chiro_estimator::window::WindowConfig;
use chiro_sim::{Scenario, SimConfig, SimSample, Simulation};
use nalgebra::Vector3;

/// `vio_config()` of `src/commands/demo.rs` (its VIO_* constants: grid 16 px at 320 px width,
/// corner score 0.5, loose GNSS).
fn demo_vio_config(sim: &Simulation) -> VioConfig {
    let n = sim.config().imu;
    let scale = (f64::from(sim.camera().width) / 320.0).min(1.0);
    let d = FrontEndConfig::default();
    let front_end = FrontEndConfig {
        grid_cell_px: (16.0 * scale).round().max(8.0) as usize,
        min_distance_px: (d.min_distance_px * scale).max(4.0),
        border_px: ((d.border_px as f64 * scale).round() as usize).max(4),
        pyramid_levels: if scale < 1.0 { d.pyramid_levels.min(3) } else { d.pyramid_levels },
        min_corner_score: 0.5,
        ..d
    };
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
        gnss: chiro_estimator::vio::gnss_fusion::VioGnssConfig { tightly_coupled: false, ..Default::default() },
        ..VioConfig::default()
    }
}

/// The demo's `driver_config` (the parts the VIO mode uses: SPP checks, origin).
fn demo_driver_config(sim: &Simulation) -> DriverConfig {
    let spp = SppConfig { max_pdop: Some(8.0), max_residual_rms_m: Some(15.0), ..SppConfig::default() };
    DriverConfig { mode: DriverMode::Vio, spp, origin: Some(*sim.enu().origin()), ..DriverConfig::default() }
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|e| e * e).sum::<f64>() / v.len().max(1) as f64).sqrt()
}

/// What this example recommends on top of the demo's settings: the IMU start
/// ([`VioConfig::imu_start`]), 8 tracked landmarks for "ok" and, below 320 px width, a looser
/// forward–backward check (1 px) and template shift (2 px), a 13×13 KLT window and frames with
/// 6 features still used (the front end's defaults are for 320 px and up).
fn recommended(c: &mut VioConfig, width: u32) {
    c.imu_start = Some(chiro_estimator::vio::ImuStartConfig::default());
    c.min_tracked = 8;
    if width < 320 {
        c.front_end.fb_max_error_px = 1.0;
        c.front_end.template_max_shift_px = 2.0;
        c.front_end.klt_half_window = 6;
        c.front_end.min_features_ok = 6;
    }
}

#[allow(clippy::too_many_arguments)]
fn run(
    label: &str,
    width: u32,
    height: u32,
    duration_s: f64,
    seed: u64,
    verbose: bool,
    tweak: &dyn Fn(&mut VioConfig),
) -> Result<(), Box<dyn std::error::Error>> {
    let config =
        SimConfig { scenario: Scenario::OutdoorToIndoor, seed, duration_s, width, height, ..SimConfig::default() };
    let sim = Simulation::new(config)?;
    let mut cfg = demo_vio_config(&sim);
    tweak(&mut cfg);
    let vio = Vio::with_camera(cfg, *sim.camera())?;
    let mut d = Driver::with_vio(demo_driver_config(&sim), vio)?;
    let nav = chiro_sim::gnss::builtin_nav()?;
    let mut store = EphemerisStore::new();
    for e in &nav.ephemerides {
        store.insert(*e);
    }
    store.klobuchar = nav.ionosphere.or(Some(models::FALLBACK_KLOBUCHAR));
    let t_start = sim.start_stamp().as_secs_f64();
    let wall = std::time::Instant::now();
    let (mut frames, mut predicted) = (0usize, 0usize);
    let mut first_ok: Option<f64> = None;
    let mut first_predict: Option<f64> = None;
    let mut first_world: Option<f64> = None;
    let mut kf_status: BTreeMap<&'static str, usize> = BTreeMap::new();
    // (odometry-frame predicted body position, truth) per frame with a prediction.
    let mut odom_pairs: Vec<(Vector3<f64>, Vector3<f64>)> = Vec::new();
    let mut world_errs: Vec<f64> = Vec::new();
    let mut last_reason = String::new();
    let mut refused = 0usize;
    for sample in sim.samples() {
        match sample {
            SimSample::Imu(i) => {
                if d.push_imu(i.stamp.as_secs_f64(), i.accel.0, i.gyro.0).is_err() {
                    refused += 1;
                }
                if d.poll(&store).is_err() {
                    refused += 1;
                }
            }
            SimSample::Gnss(g) => {
                if d.push_epoch(&g.observations).is_err() {
                    refused += 1;
                }
            }
            SimSample::Camera(frame) => {
                frames += 1;
                let ts = frame.stamp.as_secs_f64();
                let t = ts - t_start;
                if let Ok(dir) = std::env::var("VIO_DUMP")
                    && frame.index % 20 == 0
                {
                    let path = format!("{dir}/{width}_{:03}.png", frame.index);
                    let _ = image::save_buffer(
                        &path,
                        &frame.rgb,
                        frame.width,
                        frame.height,
                        image::ExtendedColorType::Rgb8,
                    );
                    let dm: Vec<u8> = frame.depth_mm.iter().map(|d| (*d / 32).min(255) as u8).collect();
                    let path = format!("{dir}/{width}_{:03}_depth.png", frame.index);
                    let _ = image::save_buffer(&path, &dm, frame.width, frame.height, image::ExtendedColorType::L8);
                }
                let depth_bytes = frame.depth_mm_bytes();
                let (rgb, depth) = (frame.rgb_view()?, frame.depth_view(&depth_bytes)?);
                match d.push_frame(frame.stamp, &rgb, Some(DepthInput::Mm(depth))) {
                    Ok(Some(e)) => {
                        *kf_status.entry(e.status.name()).or_default() += 1;
                        if std::env::var("VIO_KF").is_ok()
                            && let Some(v) = d.vio()
                            && let Some(f) = v.front_end()
                        {
                            let fr = f.last_frame();
                            let long = fr.features.iter().filter(|x| x.track_len >= 4).count();
                            let long_d = fr.features.iter().filter(|x| x.track_len >= 4 && x.depth_m.is_some()).count();
                            eprintln!(
                                "  kf {t:5.1} {} feats {} (>=4 frames {long}, with depth {long_d}) stats {:?} window {:?} {:?}",
                                e.status.name(),
                                fr.features.len(),
                                fr.stats,
                                v.window().and_then(|w| w.visual_status()),
                                v.window().map(|w| w.visual_stats())
                            );
                        }
                    }
                    Ok(None) => {}
                    Err(_) => refused += 1,
                }
                if matches!(d.status(), Status::Ok) && first_ok.is_none() {
                    first_ok = Some(t);
                }
                let truth = sim.trajectory().state(t).position;
                if let Some(nav) = d.vio().and_then(|v| v.predict(ts)) {
                    odom_pairs.push((nav.position, truth));
                }
                if let Some((p, _)) = d.predict(ts) {
                    predicted += 1;
                    first_predict.get_or_insert(t);
                    if d.world().is_some() {
                        first_world.get_or_insert(t);
                        world_errs.push((p - truth).norm());
                    }
                }
                let reason = format!("{} {}", d.status().name(), d.status().reason());
                if verbose && reason != last_reason {
                    let feats = d.vio().and_then(|v| v.front_end()).map(|f| f.last_frame().features.len()).unwrap_or(0);
                    let with_depth = d
                        .vio()
                        .and_then(|v| v.front_end())
                        .map(|f| f.last_frame().features.iter().filter(|x| x.depth_m.is_some()).count())
                        .unwrap_or(0);
                    eprintln!(
                        "  {t:5.1} s  |v| {:.2} m/s features {feats:3} (depth {with_depth:3}) tracked {:3}  {reason}",
                        sim.trajectory().state(t).velocity.norm(),
                        d.vio().map_or(0, |v| v.tracked_landmarks())
                    );
                    last_reason = reason;
                }
            }
            SimSample::Truth(_) => {}
        }
    }
    let c = d.vio().map(|v| v.counters()).unwrap_or_default();
    let (est, truth): (Vec<_>, Vec<_>) = odom_pairs.iter().copied().unzip();
    let ate = chiro_estimator::align::ate_rmse_se3_m(&est, &truth);
    if std::env::var("VIO_ERR").is_ok()
        && let Some((r, tr)) = chiro_estimator::align::umeyama_se3(&est, &truth)
    {
        for (k, (e, g)) in est.iter().zip(&truth).enumerate().step_by(20) {
            let d = r * e + tr - g;
            eprintln!("  err #{k:3}: {:.3} m ({:.2}, {:.2}, {:.2})", d.norm(), d.x, d.y, d.z);
        }
    }
    let fmt = |x: Option<f64>| x.map_or("never".to_string(), |v| format!("{v:.1} s"));
    println!(
        "{label} {width}x{height} seed {seed} {duration_s} s: first Ok {}, first predicted pose {}, first world {}; \
         {predicted}/{frames} frames predicted ({:.1} %); keyframes {kf_status:?}; SE(3) ATE {} m over {} frames; \
         world ATE {} m over {} frames; refused {refused}; {c:?}; {:.1} s wall",
        fmt(first_ok),
        fmt(first_predict),
        fmt(first_world),
        100.0 * predicted as f64 / frames.max(1) as f64,
        ate.map_or("n/a".into(), |a| format!("{a:.3}")),
        odom_pairs.len(),
        if world_errs.is_empty() { "n/a".into() } else { format!("{:.3}", rms(&world_errs)) },
        world_errs.len(),
        wall.elapsed().as_secs_f64(),
    );
    Ok(())
}

/// Experiment overrides from the environment (`VIO_SET="fb=1.0 tpl=2 ..."`).
fn env_tweaks(c: &mut VioConfig) {
    let Ok(spec) = std::env::var("VIO_SET") else { return };
    for kv in spec.split_whitespace() {
        let Some((k, v)) = kv.split_once('=') else { continue };
        let Ok(x) = v.parse::<f64>() else { panic!("VIO_SET: {kv} is not KEY=NUMBER") };
        match k {
            "fb" => c.front_end.fb_max_error_px = x,
            "fbl" => c.front_end.fb_levels = x as usize,
            "tpl" => c.front_end.template_max_shift_px = x,
            "tref" => c.front_end.template_refine = x > 0.0,
            "hw" => c.front_end.klt_half_window = x as usize,
            "grid" => c.front_end.grid_cell_px = x as usize,
            "mind" => c.front_end.min_distance_px = x,
            "score" => c.front_end.min_corner_score = x,
            "lev" => c.front_end.pyramid_levels = x as usize,
            "curv" => c.front_end.detect_max_depth_curvature = x,
            "spread" => c.front_end.depth_max_relative_spread = x,
            "ransac" => c.front_end.ransac_threshold_px = x,
            "minok" => c.front_end.min_features_ok = x as usize,
            "maxf" => c.front_end.max_features = x as usize,
            "mintr" => c.min_tracked = x as usize,
            "imustart" => c.imu_start = (x > 0.0).then(chiro_estimator::vio::ImuStartConfig::default),
            "rvsig" => {
                if let Some(s) = c.imu_start.as_mut() {
                    s.restart_nav_sigmas[3..6].fill(x);
                }
            }
            "initkf" => c.init_keyframes = x as usize,
            "kfp" => c.keyframe_period_s = x,
            "inlier" => c.inlier_px = x,
            "huber" => c.huber_px = x,
            "imuonly" => c.max_imu_only_s = x,
            "sigpx" => c.visual.observation_sigma_px = x,
            "outl" => c.visual.outlier_sigma = x,
            "par" => c.visual.min_parallax_rad = x,
            "vmintr" => c.visual.min_tracked_landmarks = x as usize,
            _ => panic!("unknown key {k}"),
        }
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let verbose = args.iter().any(|a| a == "--verbose");
    let duration_s = args
        .iter()
        .position(|a| a == "--duration")
        .and_then(|i| args.get(i + 1))
        .and_then(|s| s.parse().ok())
        .unwrap_or(40.0);
    let seed =
        args.iter().position(|a| a == "--seed").and_then(|i| args.get(i + 1)).and_then(|s| s.parse().ok()).unwrap_or(0);
    let mut res: Vec<(u32, u32)> = args.iter().filter_map(|a| SimConfig::parse_resolution(a)).collect();
    if res.is_empty() {
        res = vec![(160, 120), (320, 240)];
    }
    for (w, h) in res {
        let only = std::env::var("VIO_ONLY").unwrap_or_default();
        if only != "after" {
            run("before (demo settings)", w, h, duration_s, seed, verbose, &env_tweaks)?;
        }
        if only != "before" {
            let after = |c: &mut VioConfig| {
                recommended(c, w);
                env_tweaks(c);
            };
            run("after (recommended)", w, h, duration_s, seed, verbose, &after)?;
        }
    }
    Ok(())
}
