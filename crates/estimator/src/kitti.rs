//! GTSAM's `IMUKittiExampleGPS` on the sliding window: KITTI IMU (100 Hz) and GPS (1 Hz) in a
//! local metric frame, a keyframe at every GPS time, an IMU factor between keyframes, a GPS
//! position factor every `gps_skip`-th fix, priors as GTSAM's example sets them, and a
//! fixed-lag window instead of iSAM2's full smoother. By default the window is solved only after
//! keyframes that a GPS factor joined (see [`KittiConfig::solve_every_keyframe`]).
//!
//! The files: `KittiEquivBiasedImu.txt` (`Time dt accelX accelY accelZ omegaX omegaY omegaZ`),
//! `KittiEquivBiasedImu_metadata.txt` (noise sigmas) and `KittiGps_converted.txt`
//! (`Time,X,Y,Z`).

use std::path::{Path, PathBuf};

use nalgebra::{Rotation3, Vector3};

use crate::preintegration::{ImuBias, ImuNoise, NavState, Preintegrated};
use crate::window::{
    InitialPrior, PositionFactor, RobustKernel, SlidingWindow, SolverConfig, WindowConfig, WindowError,
};

/// One IMU row.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuRow {
    /// Time, s.
    pub time_s: f64,
    /// Integration interval of this sample, s.
    pub dt_s: f64,
    /// Specific force, m/s².
    pub accel: Vector3<f64>,
    /// Angular rate, rad/s.
    pub gyro: Vector3<f64>,
}

/// One GPS fix.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GpsRow {
    /// Time, s.
    pub time_s: f64,
    /// Position in the local frame, m.
    pub position: Vector3<f64>,
}

/// What can go wrong reading or running.
#[derive(Debug, thiserror::Error)]
pub enum KittiError {
    /// A file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A line could not be parsed.
    #[error("{path}:{line}: {what}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// What was wrong.
        what: String,
    },
    /// The window failed.
    #[error("window: {0}")]
    Window(#[from] WindowError),
    /// Too little data.
    #[error("{0}")]
    TooLittle(String),
}

/// Rows of numbers; a line that does not parse, is short or holds a non-finite number is
/// skipped with a warning naming the file and line.
fn read_rows(path: &Path, sep: &[char], width: usize) -> Result<(Vec<Vec<f64>>, Vec<String>), KittiError> {
    let text = std::fs::read_to_string(path).map_err(|source| KittiError::Io { path: path.to_path_buf(), source })?;
    let mut rows = Vec::new();
    let mut skipped = Vec::new();
    for (i, line) in text.lines().enumerate().skip(1) {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let v: Result<Vec<f64>, _> =
            line.split(sep).filter(|s| !s.is_empty()).map(|s| s.trim().parse::<f64>()).collect();
        match v {
            Ok(v) if v.len() >= width && v.iter().all(|x| x.is_finite()) => rows.push(v),
            Ok(v) => skipped.push(format!(
                "{}:{}: expected {width} finite numbers, got {} (skipped)",
                path.display(),
                i + 1,
                v.len()
            )),
            Err(e) => skipped.push(format!("{}:{}: {e} (skipped)", path.display(), i + 1)),
        }
    }
    Ok((rows, skipped))
}

/// Reads `KittiEquivBiasedImu.txt`: the rows, and a warning per skipped line.
pub fn read_imu(path: &Path) -> Result<(Vec<ImuRow>, Vec<String>), KittiError> {
    let (rows, skipped) = read_rows(path, &[' ', '\t'], 8)?;
    let rows = rows
        .into_iter()
        .map(|v| ImuRow {
            time_s: v[0],
            dt_s: v[1],
            accel: Vector3::new(v[2], v[3], v[4]),
            gyro: Vector3::new(v[5], v[6], v[7]),
        })
        .collect();
    Ok((rows, skipped))
}

/// Reads `KittiGps_converted.txt`: the fixes in increasing time (a fix not after the one before
/// is skipped), and a warning per skipped line.
pub fn read_gps(path: &Path) -> Result<(Vec<GpsRow>, Vec<String>), KittiError> {
    let (rows, mut skipped) = read_rows(path, &[','], 4)?;
    let mut out: Vec<GpsRow> = Vec::with_capacity(rows.len());
    for v in rows {
        let row = GpsRow { time_s: v[0], position: Vector3::new(v[1], v[2], v[3]) };
        match out.last() {
            Some(prev) if row.time_s <= prev.time_s => skipped.push(format!(
                "{}: fix at {} s is not after {} s (skipped)",
                path.display(),
                row.time_s,
                prev.time_s
            )),
            _ => out.push(row),
        }
    }
    Ok((out, skipped))
}

/// Reads the noise sigmas of `KittiEquivBiasedImu_metadata.txt`: (accel, gyro, integration,
/// accel bias, gyro bias, average dt).
pub fn read_metadata(path: &Path) -> Result<[f64; 6], KittiError> {
    let (rows, _) = read_rows(path, &[' ', '\t'], 12)?;
    let v = rows.first().ok_or_else(|| KittiError::TooLittle(format!("{}: no values", path.display())))?;
    Ok([v[6], v[7], v[8], v[9], v[10], v[11]])
}

/// The example's settings (GTSAM's values as defaults).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KittiConfig {
    /// The first GPS fix used (GTSAM: 1).
    pub first_gps: usize,
    /// A GPS factor every this many fixes (GTSAM: 10).
    pub gps_skip: usize,
    /// GPS standard deviation per axis, m (GTSAM: precision 1/0.07 → 0.265 m).
    pub gps_sigma_m: f64,
    /// Keyframes in the window.
    pub window: usize,
    /// Gravity, m/s² (GTSAM's example: 9.8).
    pub gravity_mps2: f64,
    /// GTSAM's Python example never resets its IMU sample counter, so the bias between-factor
    /// σ grows with √(all samples so far) instead of √(samples in the interval); `true` does
    /// the same (and reproduces its result), `false` uses the per-interval count (its C++
    /// version's intent).
    pub cumulative_bias_sigma: bool,
    /// The window's Levenberg–Marquardt relative tolerance.
    pub relative_tolerance: f64,
    /// Most Levenberg–Marquardt iterations per solve.
    pub max_iterations: usize,
    /// No iteration when ‖Jᵀr‖∞ is at or below this (whitened units): after a keyframe that
    /// only an IMU factor joined, the window is still at its optimum (‖Jᵀr‖∞ about 5e-6 there,
    /// against 10–40 when a GPS fix joins). 0: always iterate.
    pub gradient_tolerance: f64,
    /// The Levenberg–Marquardt damping λ each solve starts from (relative to diag(H)). The
    /// window is warm-started, so a small λ (near Gauss–Newton) converges in 3–4 iterations
    /// where the solver's default 1e-4 takes 8–18 (λ shrinks at most 3× per accepted step).
    pub initial_lambda: f64,
    /// Solve after every keyframe (`true`), or only after one that a GPS factor joined and at
    /// the first solve (`false`): a keyframe with only its IMU factor joins at its IMU
    /// prediction, which leaves the window at its optimum, and the solve would stop at the
    /// gradient check (‖Jᵀr‖∞ about 5e-6) without moving anything.
    pub solve_every_keyframe: bool,
}

impl Default for KittiConfig {
    fn default() -> Self {
        KittiConfig {
            first_gps: 1,
            gps_skip: 10,
            gps_sigma_m: 0.07f64.sqrt(),
            window: 50,
            gravity_mps2: 9.8,
            cumulative_bias_sigma: true,
            relative_tolerance: 1e-4,
            max_iterations: 20,
            gradient_tolerance: 1e-3,
            initial_lambda: 1e-8,
            solve_every_keyframe: false,
        }
    }
}

/// The result: one estimate per keyframe (at each GPS time from `first_gps`).
#[derive(Debug, Clone, PartialEq)]
pub struct KittiResult {
    /// (time, state) per keyframe: its estimate when it left the window (or at the end).
    pub states: Vec<(f64, NavState)>,
    /// 3-D RMS against every GPS fix at those times, m.
    pub rms_m: f64,
    /// Largest error, m.
    pub max_error_m: f64,
    /// Error of each state against its GPS fix, m.
    pub errors_m: Vec<f64>,
    /// GPS factors used.
    pub gps_factors: usize,
    /// Input lines skipped, with file, line and why.
    pub skipped_lines: Vec<String>,
}

/// Runs the example on rows already read. `noise` as from the metadata (bias sigmas per
/// sample, as GTSAM's example uses them) and `average_dt_s` the IMU period.
pub fn run(
    imu: &[ImuRow],
    gps: &[GpsRow],
    noise: &ImuNoise,
    average_dt_s: f64,
    config: &KittiConfig,
) -> Result<KittiResult, KittiError> {
    let n_gps = gps.len();
    let first = config.first_gps;
    let warmup = first + 2 * config.gps_skip;
    if n_gps <= warmup || imu.is_empty() {
        return Err(KittiError::TooLittle(format!("{n_gps} GPS fixes and {} IMU rows", imu.len())));
    }
    // GTSAM's bias between-factor has σ·√(samples) (set per factor below); as a density
    // that is σ/√dt.
    let window_noise = ImuNoise {
        accel_bias_sigma: noise.accel_bias_sigma / average_dt_s.sqrt(),
        gyro_bias_sigma: noise.gyro_bias_sigma / average_dt_s.sqrt(),
        ..*noise
    };
    let wc = WindowConfig {
        max_keyframes: config.window,
        imu_noise: window_noise,
        gravity_mps2: config.gravity_mps2,
        max_iterations: config.max_iterations,
        relative_tolerance: config.relative_tolerance,
        ..WindowConfig::default()
    };
    let g0 = gps[first];
    let start = NavState { rotation: Rotation3::identity(), velocity: Vector3::zeros(), position: g0.position };
    let inf = f64::INFINITY;
    let prior = InitialPrior {
        stamp_s: g0.time_s,
        nav: start,
        // GTSAM: rotation precision 0, position precision 1, velocity σ 1000.
        nav_sigmas: [inf, inf, inf, 1000.0, 1000.0, 1000.0, 1.0, 1.0, 1.0],
        bias: ImuBias::default(),
        bias_sigmas: [0.1, 0.1, 0.1, 5e-5, 5e-5, 5e-5],
        yaw_rad: 0.0,
        yaw_sigma: 1.0,
    };
    let mut w = SlidingWindow::new(wc, &prior)?;
    let sigma = Vector3::repeat(config.gps_sigma_m);
    let mut states: Vec<(f64, NavState)> = Vec::with_capacity(n_gps);
    let mut j = 0;
    let mut gps_factors = 0;
    let mut samples_so_far = 0usize;
    let mut solving = false;
    for i in (first + 1)..n_gps {
        let (t_prev, t) = (gps[i - 1].time_s, gps[i].time_s);
        if t <= t_prev {
            return Err(KittiError::TooLittle(format!(
                "GPS fix {i} at {t} s is not after fix {} at {t_prev} s",
                i - 1
            )));
        }
        let (_, _, bias) = w.latest().ok_or_else(|| KittiError::TooLittle("empty window".into()))?;
        let mut pim = Preintegrated::new(*noise, bias);
        let before = pim.num_samples();
        while let Some(row) = imu.get(j) {
            if row.time_s > t {
                break;
            }
            if row.time_s >= t_prev && row.dt_s > 0.0 {
                // Bad samples are refused by the preintegration; the row is then skipped.
                let _ = pim.integrate(&row.accel, &row.gyro, row.dt_s);
            }
            j += 1;
        }
        let in_interval = pim.num_samples() - before;
        samples_so_far += in_interval;
        let count = if config.cumulative_bias_sigma { samples_so_far } else { in_interval } as f64;
        let walk = (count.max(1.0).sqrt() * noise.accel_bias_sigma, count.max(1.0).sqrt() * noise.gyro_bias_sigma);
        if pim.num_samples() == 0 {
            return Err(KittiError::TooLittle(format!("no IMU samples between {t_prev} s and {t} s")));
        }
        let idx = w.add_keyframe_with_bias_walk(t, pim, None, Some(walk))?;
        let with_gps = i % config.gps_skip == 0;
        if with_gps {
            let nav = w.keyframes()[idx].nav;
            w.add_factor(Box::new(PositionFactor::new(
                nav,
                gps[i].position,
                sigma,
                Vector3::zeros(),
                RobustKernel::None,
            )?));
            gps_factors += 1;
        }
        let mut first_solve = false;
        if !solving && i > warmup {
            coarse_initialization(&mut w, gps, first, config.gps_skip);
            solving = true;
            first_solve = true;
        }
        if solving && (with_gps || first_solve || config.solve_every_keyframe) {
            // The window's own solve also rejects GNSS outliers and manages landmarks; there
            // are none here, so the solver runs directly with the example's settings.
            let solver = SolverConfig {
                max_iterations: config.max_iterations,
                relative_tolerance: config.relative_tolerance,
                gradient_tolerance: config.gradient_tolerance,
                initial_lambda: config.initial_lambda,
                ..SolverConfig::default()
            };
            crate::window::solver::solve(&mut w.graph, &solver)?;
        }
        if solving {
            while let Some((kf, nav, _)) = w.marginalize_if_full()? {
                states.push((kf.stamp_s, nav));
            }
        }
    }
    for i in 0..w.keyframes().len() {
        if let (Some(kf), Some((nav, _))) = (w.keyframes().get(i), w.nav(i)) {
            states.push((kf.stamp_s, nav));
        }
    }
    let mut sum = 0.0;
    let mut max_error_m = 0.0f64;
    let mut errors_m = Vec::with_capacity(states.len());
    for ((_, s), g) in states.iter().zip(&gps[first..]) {
        let e = (s.position - g.position).norm();
        errors_m.push(e);
        sum += e * e;
        max_error_m = max_error_m.max(e);
    }
    let rms_m = (sum / states.len().max(1) as f64).sqrt();
    Ok(KittiResult { states, rms_m, max_error_m, errors_m, gps_factors, skipped_lines: Vec::new() })
}

/// SPP-free coarse start (GVINS-style, from the fixes the factors use): heading and speed from
/// the GPS fixes `first + skip` and `first + 2·skip`, positions and velocities along them, then
/// every keyframe re-predicted with its IMU factor from there.
fn coarse_initialization(w: &mut SlidingWindow, gps: &[GpsRow], first: usize, skip: usize) {
    let (Some(a), Some(b), Some(g0)) = (gps.get(first + skip), gps.get(first + 2 * skip), gps.get(first)) else {
        return;
    };
    let d = b.position - a.position;
    let dt = b.time_s - a.time_s;
    if dt <= 0.0 || d.norm() < 1e-3 {
        return;
    }
    let heading = d.y.atan2(d.x);
    let rotation = Rotation3::from_axis_angle(&Vector3::z_axis(), heading);
    let velocity = d / dt;
    for i in 0..w.keyframes().len() {
        let Some(kf) = w.keyframes().get(i).cloned() else { continue };
        let along = kf.stamp_s - g0.time_s;
        let position = g0.position + velocity * along;
        let nav = NavState { rotation, velocity, position };
        w.graph.values.set(kf.nav, crate::window::Variable::Nav(nav));
    }
}

/// Reads the three files from `dir` and runs.
pub fn run_dir(dir: &Path, config: &KittiConfig) -> Result<KittiResult, KittiError> {
    let (imu, mut skipped) = read_imu(&dir.join("KittiEquivBiasedImu.txt"))?;
    let (gps, skipped_gps) = read_gps(&dir.join("KittiGps_converted.txt"))?;
    skipped.extend(skipped_gps);
    let [accel, gyro, integration, accel_bias, gyro_bias, avg_dt] =
        read_metadata(&dir.join("KittiEquivBiasedImu_metadata.txt"))?;
    let noise = ImuNoise {
        accel_sigma: accel,
        gyro_sigma: gyro,
        integration_sigma: integration,
        accel_bias_sigma: accel_bias,
        gyro_bias_sigma: gyro_bias,
    };
    noise.validate().map_err(|what| KittiError::Parse {
        path: dir.join("KittiEquivBiasedImu_metadata.txt"),
        line: 2,
        what,
    })?;
    if avg_dt.is_nan() || avg_dt <= 0.0 {
        return Err(KittiError::TooLittle(format!("average dt {avg_dt}")));
    }
    let mut r = run(&imu, &gps, &noise, avg_dt, config)?;
    r.skipped_lines = skipped;
    Ok(r)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_lines_are_skipped_and_named() {
        let dir = std::env::temp_dir().join(format!("chiro-kitti-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let gps = dir.join("gps.txt");
        std::fs::write(&gps, "Time,X,Y,Z\n1,0,0,0\n2,1,NaN,0\n3,2,0\n2.5,1,1,1\n4,3,0,0\nfoo,1,2,3\n0.5,0,0,0\n")
            .unwrap();
        let (rows, skipped) = read_gps(&gps).unwrap();
        assert_eq!(rows.iter().map(|r| r.time_s).collect::<Vec<_>>(), vec![1.0, 2.5, 4.0]);
        assert_eq!(skipped.len(), 4, "{skipped:?}");
        assert!(skipped.iter().any(|s| s.contains("gps.txt:3:")));
        let imu = dir.join("imu.txt");
        std::fs::write(&imu, "Time dt ax ay az gx gy gz\n0 0.01 0 0 9.8 0 0 0\n0.01 0.01 0 0 9.8 0 0\n").unwrap();
        let (rows, skipped) = read_imu(&imu).unwrap();
        assert_eq!((rows.len(), skipped.len()), (1, 1));
        assert!(matches!(read_imu(&dir.join("missing.txt")), Err(KittiError::Io { .. })));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
