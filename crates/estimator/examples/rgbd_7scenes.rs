//! `chiro_estimator::rgbd` on the 7-Scenes folder directly (no log, no `chiro run`): with `-v`
//! per frame the tracked features, the motion-only inliers, the keyframe flag and why tracking
//! was lost; at the end the losses, restarts and the ATE after the SE(3) alignment (Umeyama).
//! A quick diagnostic of the `rgbd-odometry` mode (release, about 8 s for 300 frames); the
//! oracle check is `tests/rgbd_odometry.rs` (`chiro run` + `evo_ape`). `FB_LEVELS=4` sets the
//! front end's backward-track levels, `DARK_FRAMES=100,101` blanks those frames' colour.
//!
//! `cargo run --release -p chiro-estimator --example rgbd_7scenes -- ../shared/data/rgbd-7scenes [FRAMES] [-v]`
// A diagnostic harness: a failed setup should stop it loudly.
#![allow(clippy::expect_used, clippy::unwrap_used)]

use chiro_estimator::rgbd::{RgbdConfig, RgbdOdometry};
use chiro_estimator::vision::DepthInput;
use chiro_types::{ImageView, PinholeCamera, Stamp};
use nalgebra::{Isometry3, Matrix4, Rotation3, Translation3, UnitQuaternion};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let dir = std::path::PathBuf::from(args.get(1).expect("usage: rgbd_7scenes DIR [FRAMES] [-v]"));
    let frames: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(300);
    let verbose = args.iter().any(|a| a == "-v");
    let dark: Vec<usize> = std::env::var("DARK_FRAMES")
        .ok()
        .map(|s| s.split(',').filter_map(|v| v.trim().parse().ok()).collect())
        .unwrap_or_default();
    let cam = PinholeCamera::new(640, 480, 585.0, 585.0, 320.0, 240.0).unwrap();
    let mut cfg = RgbdConfig::default();
    if let Some(n) = std::env::var("FB_LEVELS").ok().and_then(|s| s.parse().ok()) {
        cfg.front_end.fb_levels = n;
    }
    let mut odo = RgbdOdometry::new(cfg, cam).unwrap();
    let (mut est, mut gt) = (Vec::new(), Vec::new());
    for k in 0..frames {
        let stem = dir.join(format!("frame-{:06}", 2 * k));
        if !stem.with_extension("color.jpg").is_file() {
            break;
        }
        let mut rgb = image::open(stem.with_extension("color.jpg")).unwrap().to_rgb8().into_raw();
        // A dark frame at the given indices (a lost-tracking test): the odometry must recover.
        if dark.contains(&k) {
            rgb.iter_mut().for_each(|v| *v = 0);
        }
        let depth = image::open(stem.with_extension("depth.png")).unwrap().to_luma16();
        let depth: Vec<u8> = depth.as_raw().iter().flat_map(|d| d.to_le_bytes()).collect();
        let v: Vec<f64> = std::fs::read_to_string(stem.with_extension("pose.txt"))
            .unwrap()
            .split_whitespace()
            .map(|s| s.parse().unwrap())
            .collect();
        let m = Matrix4::from_row_slice(&v[..16]);
        let r = Rotation3::from_matrix(&m.fixed_view::<3, 3>(0, 0).into_owned());
        let truth = Isometry3::from_parts(
            Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
            UnitQuaternion::from_rotation_matrix(&r),
        );
        let dv = DepthInput::Mm(ImageView::tight(640, 480, &depth).unwrap());
        let stamp = Stamp::from_secs_f64((2 * k) as f64 / 30.0);
        let e = odo.process(stamp, &ImageView::tight(640, 480, &rgb).unwrap(), Some(dv)).unwrap();
        let fs = odo.front_end().last_frame();
        if verbose {
            // Frame-to-frame truth motion against the estimate's.
            println!(
                "frame {k:3}: tracked {:3} inliers {:3} kf {} {}",
                fs.stats.tracked,
                e.tracked,
                u8::from(e.is_keyframe),
                e.degraded.as_deref().unwrap_or("")
            );
        }
        est.push(e.world_from_camera.translation.vector);
        gt.push(truth.translation.vector);
    }
    let c = odo.counters();
    let ate = chiro_estimator::align::ate_rmse_se3_m(&est, &gt).unwrap_or(f64::NAN);
    let length: f64 = gt.windows(2).map(|w| (w[1] - w[0]).norm()).sum();
    println!(
        "{} frames: lost {} (restarts {}, window solve failures {}), keyframes {}, ATE RMSE (SE(3)) {ate:.4} m over a {length:.2} m path",
        c.frames, c.lost, c.restarts, c.solve_failures, c.keyframes
    );
}
