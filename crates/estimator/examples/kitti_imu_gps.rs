//! GTSAM's `IMUKittiExampleGPS` on chiro's sliding window.
//!
//! ```text
//! cargo run -p chiro-estimator --release --example kitti_imu_gps -- [DIR] [--window N] [--errors]
//!     [--relative-tolerance T] [--gradient-tolerance G] [--max-iterations N] [--initial-lambda L]
//!     [--solve-every-keyframe] [--per-interval-bias-sigma]
//! ```
//!
//! `DIR` holds `KittiEquivBiasedImu.txt`, `KittiEquivBiasedImu_metadata.txt` and
//! `KittiGps_converted.txt` (default `../shared/data/imu-gps-kitti`, or
//! `$CHIRO_DATA_DIR/imu-gps-kitti`). Prints the 3-D RMS against every GPS fix and the run time.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use chiro_estimator::kitti::{KittiConfig, run_dir};

fn main() -> ExitCode {
    let mut dir: Option<PathBuf> = None;
    let mut config = KittiConfig::default();
    let mut print_errors = false;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--gravity" => match args.next().and_then(|v| v.parse().ok()) {
                Some(g) => config.gravity_mps2 = g,
                None => {
                    eprintln!("--gravity needs a number (m/s²)");
                    return ExitCode::FAILURE;
                }
            },
            "--errors" => print_errors = true,
            "--relative-tolerance" => match args.next().and_then(|v| v.parse().ok()) {
                Some(t) => config.relative_tolerance = t,
                None => {
                    eprintln!("--relative-tolerance needs a number");
                    return ExitCode::FAILURE;
                }
            },
            "--gradient-tolerance" => match args.next().and_then(|v| v.parse().ok()) {
                Some(t) => config.gradient_tolerance = t,
                None => {
                    eprintln!("--gradient-tolerance needs a number");
                    return ExitCode::FAILURE;
                }
            },
            "--max-iterations" => match args.next().and_then(|v| v.parse().ok()) {
                Some(n) if n >= 1 => config.max_iterations = n,
                _ => {
                    eprintln!("--max-iterations needs a positive integer");
                    return ExitCode::FAILURE;
                }
            },
            "--initial-lambda" => match args.next().and_then(|v| v.parse().ok()) {
                Some(l) if l > 0.0 => config.initial_lambda = l,
                _ => {
                    eprintln!("--initial-lambda needs a positive number");
                    return ExitCode::FAILURE;
                }
            },
            "--solve-every-keyframe" => config.solve_every_keyframe = true,
            "--per-interval-bias-sigma" => config.cumulative_bias_sigma = false,
            "--window" => match args.next().and_then(|v| v.parse().ok()) {
                Some(n) if n >= 2 => config.window = n,
                _ => {
                    eprintln!("--window needs an integer of at least 2");
                    return ExitCode::FAILURE;
                }
            },
            _ => dir = Some(PathBuf::from(a)),
        }
    }
    let dir = dir.unwrap_or_else(|| {
        std::env::var_os("CHIRO_DATA_DIR")
            .map(PathBuf::from)
            .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"))
            .join("imu-gps-kitti")
    });
    let t0 = Instant::now();
    match run_dir(&dir, &config) {
        Ok(r) => {
            let secs = t0.elapsed().as_secs_f64();
            for w in r.skipped_lines.iter().take(10) {
                eprintln!("warning: {w}");
            }
            if r.skipped_lines.len() > 10 {
                eprintln!("warning: {} lines skipped in all", r.skipped_lines.len());
            }
            // A closed pipe (`| head`) ends the output quietly.
            let mut out = std::io::stdout().lock();
            if print_errors {
                for ((t, s), e) in r.states.iter().zip(&r.errors_m) {
                    if writeln!(out, "{t:.3},{:.3},{:.3},{:.3},{e:.3}", s.position.x, s.position.y, s.position.z)
                        .is_err()
                    {
                        return ExitCode::SUCCESS;
                    }
                }
            }
            let _ = writeln!(
                out,
                "{} states, {} GPS factors, window {} keyframes: 3-D RMS {:.3} m, max {:.3} m, run time {:.3} s",
                r.states.len(),
                r.gps_factors,
                config.window,
                r.rms_m,
                r.max_error_m,
                secs
            );
            let _ = writeln!(
                out,
                "GTSAM 4.3.0 IMUKittiExampleGPS.py on the same files: 469 states, 3-D RMS 0.77 m, 1.65 s"
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("kitti_imu_gps: {e}");
            ExitCode::FAILURE
        }
    }
}
