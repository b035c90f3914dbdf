//! RGB-D odometry: the visual front end ([`crate::vision::FrontEnd`]) and the window's visual
//! factors ([`crate::window::SlidingWindow::enable_vision`]) with depth priors, camera only (no
//! IMU, no GNSS).
//!
//! Per colour(+depth) frame, [`RgbdOdometry::process`]:
//! 1. runs the front end;
//! 2. predicts the camera pose with a constant-velocity model and refines it with a
//!    **motion-only solve** (Gauss–Newton on the pose alone, Huber on the reprojection error in
//!    pixels) against the 3-D points of the features tracked into this frame (the window's
//!    landmark positions where the window has them, else the point from the depth image where
//!    the feature was first seen). This is the pose of every non-keyframe.
//! 3. at a front-end keyframe, adds a window keyframe ([`SlidingWindow::add_keyframe_without_imu`])
//!    with the motion-only pose as its initial guess, its features with depth, solves the window,
//!    marginalizes the oldest keyframe when full, and takes the window's pose for the frame.
//!
//! The world frame is the first camera frame; the body is the camera (identity extrinsic).
//! When the motion-only solve has fewer than [`RgbdConfig::min_tracked`] inliers (a dark or
//! textureless frame, a fast turn) the frame's pose is the prediction, the status is degraded,
//! and the window and point map restart at that pose with the frame's features (the
//! estimator recovers without restarting the process; the trajectory keeps going from the
//! predicted pose, so a restart costs the drift of one prediction).
//!
//! ```
//! use chiro_estimator::rgbd::{RgbdConfig, RgbdOdometry};
//! use chiro_types::PinholeCamera;
//!
//! let camera = PinholeCamera::new(640, 480, 585.0, 585.0, 320.0, 240.0).unwrap();
//! let odo = RgbdOdometry::new(RgbdConfig::default(), camera).unwrap();
//! assert_eq!(odo.frames(), 0);
//! ```

use std::collections::HashMap;

use chiro_types::{ImageView, PinholeCamera, Rgb8, Stamp};
use nalgebra::{Isometry3, Matrix6, Translation3, UnitQuaternion, Vector2, Vector3, Vector6};

use crate::preintegration::{ImuBias, NavState};
use crate::vision::{DepthInput, FrontEnd, FrontEndConfig, FrontEndStatus, VisionError};
use crate::window::visual::{FeatureObservation, VisualConfig};
use crate::window::{InitialPrior, SlidingWindow, WindowConfig, WindowError};

/// RGB-D odometry settings.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbdConfig {
    /// The front end.
    pub front_end: FrontEndConfig,
    /// The window's visual factors (`focal_length_px` is set from the camera).
    pub visual: VisualConfig,
    /// Keyframes in the window (default 5).
    pub window_keyframes: usize,
    /// Levenberg–Marquardt iterations per window solve (default 8).
    pub max_iterations: usize,
    /// Motion-only solve inliers needed to call a frame tracked (default 12).
    pub min_tracked: usize,
    /// Huber threshold of the motion-only solve, px (default 2).
    pub huber_px: f64,
    /// A feature is a motion-only inlier below this reprojection error, px (default 4).
    pub inlier_px: f64,
    /// Refine keyframe poses in the window (default true; false: motion-only poses throughout,
    /// the points from depth at first sight).
    pub use_window: bool,
    /// A window keyframe pose farther than this from its motion-only pose is refused (the
    /// window restarts at the motion-only pose), m (default 0.1); also the largest frame-to-frame
    /// jump the motion-only solve may make from its prediction.
    pub max_jump_m: f64,
}

impl Default for RgbdConfig {
    fn default() -> Self {
        RgbdConfig {
            front_end: FrontEndConfig::default(),
            visual: VisualConfig { marginalize_landmarks: true, ..VisualConfig::default() },
            window_keyframes: 5,
            max_iterations: 8,
            min_tracked: 12,
            huber_px: 2.0,
            inlier_px: 4.0,
            use_window: true,
            max_jump_m: 0.1,
        }
    }
}

/// Why a frame gave no estimate.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RgbdError {
    /// The front end refused the frame (wrong size, stamp not increasing).
    #[error("rgbd odometry: {0}")]
    Vision(#[from] VisionError),
    /// The settings are unusable.
    #[error("rgbd odometry config: {0}")]
    Config(String),
}

/// The estimate of one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbdEstimate {
    /// The frame's stamp.
    pub stamp: Stamp,
    /// `world_from_camera` (= `world_from_body`), world = the first camera frame.
    pub world_from_camera: Isometry3<f64>,
    /// Whether the frame was a window keyframe.
    pub is_keyframe: bool,
    /// Motion-only inliers.
    pub tracked: usize,
    /// `None` when tracking is fine, else why the estimate is degraded.
    pub degraded: Option<String>,
}

/// Counters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct RgbdCounters {
    /// Frames with an estimate.
    pub frames: u64,
    /// Window keyframes added.
    pub keyframes: u64,
    /// Frames whose tracking failed (pose = prediction, restart).
    pub lost: u64,
    /// Restarts of the window (tracking lost or a window error).
    pub restarts: u64,
    /// Window solves that failed.
    pub solve_failures: u64,
}

/// Camera-only RGB-D odometry. See the [module documentation](self).
#[derive(Debug)]
pub struct RgbdOdometry {
    cfg: RgbdConfig,
    front: FrontEnd,
    fx: f64,
    window: Option<SlidingWindow>,
    /// World points of the features tracked now, by track id.
    points: HashMap<u64, Vector3<f64>>,
    /// The last two frame poses (`world_from_camera`) and their times, s.
    last: Option<(f64, Isometry3<f64>)>,
    before: Option<(f64, Isometry3<f64>)>,
    counters: RgbdCounters,
    obs: Vec<FeatureObservation>,
}

fn nav_of(t: &Isometry3<f64>) -> NavState {
    NavState { rotation: t.rotation.to_rotation_matrix(), velocity: Vector3::zeros(), position: t.translation.vector }
}

fn iso_of(n: &NavState) -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::from(n.position), UnitQuaternion::from_rotation_matrix(&n.rotation))
}

impl RgbdOdometry {
    /// Odometry for `camera` (the colour camera; depth aligned with it).
    pub fn new(mut cfg: RgbdConfig, camera: PinholeCamera) -> Result<Self, RgbdError> {
        cfg.visual.focal_length_px = 0.5 * (camera.fx + camera.fy);
        cfg.visual.validate().map_err(RgbdError::Config)?;
        if cfg.window_keyframes < 2 || cfg.max_iterations == 0 || cfg.min_tracked < 4 {
            return Err(RgbdError::Config(format!(
                "window_keyframes ({}) must be >= 2, max_iterations ({}) >= 1, min_tracked ({}) >= 4",
                cfg.window_keyframes, cfg.max_iterations, cfg.min_tracked
            )));
        }
        if !(cfg.huber_px > 0.0 && cfg.inlier_px > 0.0 && cfg.max_jump_m > 0.0) {
            return Err(RgbdError::Config("huber_px, inlier_px and max_jump_m must be > 0".into()));
        }
        let fx = cfg.visual.focal_length_px;
        let front = FrontEnd::new(cfg.front_end.clone(), camera)?;
        Ok(RgbdOdometry {
            cfg,
            front,
            fx,
            window: None,
            points: HashMap::new(),
            last: None,
            before: None,
            counters: RgbdCounters::default(),
            obs: Vec::new(),
        })
    }

    /// Frames with an estimate so far.
    pub fn frames(&self) -> u64 {
        self.counters.frames
    }

    /// Counters.
    pub fn counters(&self) -> RgbdCounters {
        self.counters
    }

    /// The front end (its counters include the refused frames).
    pub fn front_end(&self) -> &FrontEnd {
        &self.front
    }

    /// Constant-velocity prediction of the pose at `t`.
    fn predict(&self, t: f64) -> Isometry3<f64> {
        match (self.before, self.last) {
            (Some((t0, a)), Some((t1, b)))
                if t1 > t0 && (a.inverse() * b).translation.vector.norm() < self.cfg.max_jump_m =>
            {
                let delta = a.inverse() * b;
                let s = ((t - t1) / (t1 - t0)).clamp(0.0, 3.0);
                let scaled = Isometry3::from_parts(
                    Translation3::from(delta.translation.vector * s),
                    UnitQuaternion::identity().slerp(&delta.rotation, s),
                );
                b * scaled
            }
            (_, Some((_, b))) => b,
            _ => Isometry3::identity(),
        }
    }

    /// Motion-only Gauss–Newton of `world_from_camera` from `start` against the tracked
    /// features' world points; returns the pose and the inlier count.
    fn motion_only(&self, start: Isometry3<f64>) -> (Isometry3<f64>, usize) {
        let frame = self.front.last_frame();
        let pairs: Vec<(Vector3<f64>, Vector2<f64>)> = frame
            .features
            .iter()
            .filter_map(|f| self.points.get(&f.id).map(|p| (*p, Vector2::new(f.normalized[0], f.normalized[1]))))
            .collect();
        let mut cw = start.inverse();
        let count_inliers = |cw: &Isometry3<f64>| {
            pairs
                .iter()
                .filter(|(p, z)| {
                    let c = cw * nalgebra::Point3::from(*p);
                    c.z > 1e-3 && ((Vector2::new(c.x / c.z, c.y / c.z) - z) * self.fx).norm() < self.cfg.inlier_px
                })
                .count()
        };
        if pairs.len() < 4 {
            return (start, 0);
        }
        for _ in 0..10 {
            let mut h = Matrix6::<f64>::zeros();
            let mut g = Vector6::<f64>::zeros();
            for (p, z) in &pairs {
                let c = cw * nalgebra::Point3::from(*p);
                if c.z < 1e-3 {
                    continue;
                }
                let r = (Vector2::new(c.x / c.z, c.y / c.z) - z) * self.fx;
                let n = r.norm();
                let w = if n <= self.cfg.huber_px { 1.0 } else { self.cfg.huber_px / n };
                let iz = 1.0 / c.z;
                let jp = nalgebra::Matrix2x3::new(iz, 0.0, -c.x * iz * iz, 0.0, iz, -c.y * iz * iz) * self.fx;
                let mut jx = nalgebra::Matrix3x6::<f64>::zeros();
                jx.fixed_view_mut::<3, 3>(0, 0).copy_from(&nalgebra::Matrix3::identity());
                jx.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-crate::so3::hat(&c.coords)));
                let j = jp * jx;
                h += j.transpose() * j * w;
                g += j.transpose() * r * w;
            }
            let Some(dx) = (h + Matrix6::identity() * 1e-6).cholesky().map(|c| c.solve(&(-g))) else { break };
            if !dx.iter().all(|v| v.is_finite()) {
                break;
            }
            let step = Isometry3::new(dx.fixed_rows::<3>(0).into_owned(), dx.fixed_rows::<3>(3).into_owned());
            cw = step * cw;
            if dx.norm() < 1e-8 {
                break;
            }
        }
        let inliers = count_inliers(&cw);
        (cw.inverse(), inliers)
    }

    /// A fresh window whose first keyframe is this frame at `pose`.
    fn restart(&mut self, t: f64, pose: Isometry3<f64>) -> Result<(), WindowError> {
        let prior = InitialPrior {
            stamp_s: t,
            nav: nav_of(&pose),
            nav_sigmas: [1e-6, 1e-6, 1e-6, 1.0, 1.0, 1.0, 1e-6, 1e-6, 1e-6],
            bias: ImuBias::default(),
            bias_sigmas: [1.0; 6],
            yaw_rad: 0.0,
            yaw_sigma: 1.0,
        };
        let wc = WindowConfig {
            max_keyframes: self.cfg.window_keyframes,
            max_iterations: self.cfg.max_iterations,
            relative_tolerance: 1e-6,
            ..WindowConfig::default()
        };
        let mut w = SlidingWindow::new(wc, &prior)?;
        w.enable_vision(self.cfg.visual, &Isometry3::identity())?;
        self.fill_obs();
        w.add_features(0, &self.obs)?;
        self.window = Some(w);
        Ok(())
    }

    fn fill_obs(&mut self) {
        self.obs.clear();
        self.obs.extend(self.front.last_frame().features.iter().map(FeatureObservation::from));
    }

    /// Keeps the points of the features tracked now; adds those of new features with depth at
    /// `pose`; takes the window's landmark positions where it has them.
    fn update_points(&mut self, pose: &Isometry3<f64>) {
        let frame = self.front.last_frame();
        let mut next = HashMap::with_capacity(frame.features.len());
        for f in &frame.features {
            let from_window = self.window.as_ref().and_then(|w| w.landmark_position(f.id));
            let p = from_window.or_else(|| self.points.get(&f.id).copied()).or_else(|| {
                f.depth_m
                    .map(|d| pose * nalgebra::Point3::new(f.normalized[0] * d, f.normalized[1] * d, d))
                    .map(|p| p.coords)
            });
            if let Some(p) = p.filter(|p| p.iter().all(|v| v.is_finite())) {
                next.insert(f.id, p);
            }
        }
        self.points = next;
    }

    /// Processes one frame (see the [module documentation](self)). A frame the front end
    /// refuses returns an error and changes nothing.
    pub fn process(
        &mut self,
        stamp: Stamp,
        color: &ImageView<'_, Rgb8>,
        depth: Option<DepthInput<'_>>,
    ) -> Result<RgbdEstimate, RgbdError> {
        let t = stamp.as_secs_f64();
        let (is_keyframe, few) = {
            let f = self.front.process(stamp, color, depth)?;
            (f.is_keyframe, f.status == FrontEndStatus::FewFeatures)
        };
        self.counters.frames += 1;
        let mut degraded = None;
        let mut pose;
        let mut tracked = 0;
        let mut keyframe = false;
        if self.window.is_none() {
            pose = self.predict(t);
            if let Err(e) = self.restart(t, pose) {
                degraded = Some(format!("window start failed: {e}"));
                self.window = None;
            }
            keyframe = self.window.is_some();
        } else {
            let predicted = self.predict(t);
            let (p, inliers) = self.motion_only(predicted);
            tracked = inliers;
            pose = p;
            let jump_m = (predicted.inverse() * p).translation.vector.norm();
            if inliers < self.cfg.min_tracked || few || jump_m.is_nan() || jump_m >= self.cfg.max_jump_m {
                self.counters.lost += 1;
                self.counters.restarts += 1;
                degraded = Some(format!(
                    "tracking lost: {inliers} features tracked (need {}), jump {jump_m:.3} m; pose predicted, odometry restarted",
                    self.cfg.min_tracked
                ));
                pose = predicted;
                // No velocity through a loss: the next prediction holds this pose.
                self.last = None;
                self.points.clear();
                if let Err(e) = self.restart(t, pose) {
                    degraded = Some(format!("tracking lost and window restart failed: {e}"));
                    self.window = None;
                }
                keyframe = self.window.is_some();
            } else if is_keyframe && !self.cfg.use_window {
                keyframe = true;
            } else if is_keyframe {
                keyframe = true;
                match self.add_keyframe(t, pose) {
                    Ok(p) => pose = p,
                    Err(e) => {
                        self.counters.solve_failures += 1;
                        self.counters.restarts += 1;
                        degraded = Some(format!("window failed ({e}); restarted at the motion-only pose"));
                        if let Err(e) = self.restart(t, pose) {
                            degraded = Some(format!("window failed and restart failed: {e}"));
                            self.window = None;
                        }
                    }
                }
            }
        }
        if keyframe {
            self.counters.keyframes += 1;
        }
        self.update_points(&pose);
        self.before = self.last;
        self.last = Some((t, pose));
        Ok(RgbdEstimate { stamp, world_from_camera: pose, is_keyframe: keyframe, tracked, degraded })
    }

    fn add_keyframe(&mut self, t: f64, guess: Isometry3<f64>) -> Result<Isometry3<f64>, WindowError> {
        self.fill_obs();
        let Some(w) = self.window.as_mut() else { return Ok(guess) };
        let i = w.add_keyframe_without_imu(t, nav_of(&guess))?;
        w.add_features(i, &self.obs)?;
        w.solve()?;
        let pose = w.latest().map_or(guess, |(_, n, _)| iso_of(&n));
        w.marginalize_if_full()?;
        let jump_m = (guess.inverse() * pose).translation.vector.norm();
        if jump_m.is_nan() || jump_m >= self.cfg.max_jump_m {
            return Err(WindowError::InvalidConfig {
                what: format!("keyframe pose {jump_m:.3} m from its motion-only pose"),
            });
        }
        Ok(pose)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix4, Rotation3};
    use std::path::PathBuf;

    fn scenes() -> Option<PathBuf> {
        let base = std::env::var_os("CHIRO_DATA_DIR")
            .map(PathBuf::from)
            .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"));
        let d = base.join("rgbd-7scenes");
        d.join("camera-intrinsics.txt").is_file().then_some(d)
    }

    /// RGB bytes, u16-mm depth bytes and the ground-truth `world_from_camera` of 7-Scenes
    /// frame `2k` (the importer's stamps: frame N at N/30 s).
    fn frame(dir: &std::path::Path, k: usize) -> (Vec<u8>, Vec<u8>, Isometry3<f64>) {
        let stem = dir.join(format!("frame-{:06}", 2 * k));
        let rgb = image::open(stem.with_extension("color.jpg")).unwrap().to_rgb8().into_raw();
        let d = image::open(stem.with_extension("depth.png")).unwrap().to_luma16();
        let depth = d.as_raw().iter().flat_map(|v| v.to_le_bytes()).collect();
        let v: Vec<f64> = std::fs::read_to_string(stem.with_extension("pose.txt"))
            .unwrap()
            .split_whitespace()
            .map(|s| s.parse().unwrap())
            .collect();
        let m = Matrix4::from_row_slice(&v[..16]);
        let r = Rotation3::from_matrix(&m.fixed_view::<3, 3>(0, 0).into_owned());
        let pose = Isometry3::from_parts(
            Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
            UnitQuaternion::from_rotation_matrix(&r),
        );
        (rgb, depth, pose)
    }

    /// The 7-Scenes track's first 60 frames (the camera speeds up to 2–4 cm per frame from
    /// frame 30 on): no frame loses tracking. With the KLT's coarse levels polished to
    /// 0.01 px, as before commit 6981cc1, 23 of these 60 frames were lost (183 of 300) in a
    /// cascade of restarts. A dark frame costs that frame and the next one only (the front end
    /// re-detects on the next), and the trajectory goes on. Errors against the ground truth in
    /// the first camera's frame (the odometry's world), no alignment.
    #[test]
    fn seven_scenes_keeps_tracking_and_recovers_from_a_dark_frame() {
        let Some(dir) = scenes() else {
            println!(
                "SKIP seven_scenes_keeps_tracking_and_recovers_from_a_dark_frame: no rgbd-7scenes (CHIRO_DATA_DIR)"
            );
            return;
        };
        let cam = PinholeCamera::new(640, 480, 585.0, 585.0, 320.0, 240.0).unwrap();
        let frames: Vec<_> = (0..60).map(|k| frame(&dir, k)).collect();
        let first_inv = frames[0].2.inverse();
        for dark in [None, Some(40)] {
            let mut odo = RgbdOdometry::new(RgbdConfig::default(), cam).unwrap();
            let mut lost_at = Vec::new();
            let mut sq = 0.0;
            for (k, (rgb, depth, truth)) in frames.iter().enumerate() {
                let black = vec![0u8; rgb.len()];
                let rgb = if dark == Some(k) { &black } else { rgb };
                let dv = DepthInput::Mm(ImageView::tight(640, 480, depth).unwrap());
                let stamp = Stamp::from_secs_f64((2 * k) as f64 / 30.0);
                let e = odo.process(stamp, &ImageView::tight(640, 480, rgb).unwrap(), Some(dv)).unwrap();
                if e.degraded.is_some() {
                    lost_at.push(k);
                }
                let t = (first_inv * truth).translation.vector;
                sq += (e.world_from_camera.translation.vector - t).norm_squared();
            }
            let rmse = (sq / frames.len() as f64).sqrt();
            println!(
                "7-Scenes 60 frames, dark frame {dark:?}: lost at {lost_at:?}, position RMSE {rmse:.4} m, {:?}",
                odo.counters()
            );
            match dark {
                None => assert!(lost_at.is_empty(), "lost at {lost_at:?}"),
                Some(d) => {
                    assert!(lost_at.iter().all(|k| *k == d || *k == d + 1), "dark frame {d}: lost at {lost_at:?}")
                }
            }
            assert_eq!(odo.counters().lost as usize, lost_at.len());
            // The pipeline test's bound on these frames (SE(3)-aligned there; none here).
            assert!(rmse < 0.15, "position RMSE {rmse} m");
        }
    }
}
