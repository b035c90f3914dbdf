//! The visual front end (paper section 3, the camera half of LDMF): Shi–Tomasi corners spread
//! over a grid, pyramidal Lucas–Kanade tracking frame to frame with a forward–backward check
//! (the backward track on the finest two levels, as VINS-Fusion's), then a full-resolution refinement against each feature's template from the frame it was
//! detected in (so per-frame errors do not add up along a track: on noise-free chiro-sim
//! renders the median error 10–19 frames after detection drops from 1.6 px to 0.5 px),
//! corners whose window straddles a depth edge refused where a depth image is given,
//! fundamental-matrix RANSAC on undistorted coordinates, VINS-Mono style keyframe selection by
//! parallax and track count, and depth for every feature from an aligned depth image or, where
//! a rectified stereo pair is given instead ([`FrontEnd::process_stereo`]), from ZNCC matching
//! along the epipolar line with a left–right check and subpixel refinement ([`stereo`]).
//!
//! One call per camera frame, [`FrontEnd::process`], returns a [`VisionFrame`]: the
//! features seen in this frame ([`FeatureObservation`]: a stable track id, the measured pixel,
//! the undistorted normalized coordinates the visual factors use, the depth where the depth
//! image has a trustworthy one, the track length), whether the frame is a keyframe, and per
//! frame counters ([`FrameStats`]). Cumulative counters, including frames refused for bad
//! input, are in [`FrontEnd::counters`].
//!
//! Allocation-free per frame after the first: the pyramids, score maps, track lists and the
//! output are allocated in [`FrontEnd::new`] for the configured camera and feature count and
//! reused ([`FrontEnd::heap_capacity`] does not change; the crate's tests count allocations
//! with a counting allocator on the sequential path). With [`FrontEndConfig::parallel`] the
//! per-feature tracking runs on rayon's pool (rayon's scheduler may allocate its own queue
//! blocks); each feature is tracked independently, so the output is identical for any thread
//! count. RANSAC draws from a ChaCha8 generator with a fixed seed: the output is reproducible.
//!
//! Not built: gyro-aided rotation compensation of the parallax and of the tracking guess.
//!
//! ```
//! use chiro_estimator::vision::{FrontEnd, FrontEndConfig};
//! use chiro_types::{ImageView, PinholeCamera, Rgb8, Stamp};
//!
//! let camera = PinholeCamera::new(160, 120, 150.0, 150.0, 80.0, 60.0).unwrap();
//! let mut front = FrontEnd::new(FrontEndConfig { max_features: 40, ..FrontEndConfig::default() }, camera).unwrap();
//! // A checkerboard-like texture, then the same shifted right by 2 px.
//! let frame = |shift: usize| -> Vec<u8> {
//!     let mut rgb = vec![0u8; 160 * 120 * 3];
//!     for y in 0..120 {
//!         for x in 0..160 {
//!             let u = x + 1000 - shift;
//!             let v = (((u / 7) * 31 + (y / 7) * 17) % 5 * 50) as u8;
//!             rgb[(y * 160 + x) * 3..][..3].copy_from_slice(&[v, v, v]);
//!         }
//!     }
//!     rgb
//! };
//! let (a, b) = (frame(0), frame(2));
//! let first = front.process(Stamp::from_secs_f64(0.0), &ImageView::<Rgb8>::tight(160, 120, &a).unwrap(), None).unwrap();
//! assert!(first.is_keyframe && first.features.len() > 10);
//! let second = front.process(Stamp::from_secs_f64(0.1), &ImageView::<Rgb8>::tight(160, 120, &b).unwrap(), None).unwrap();
//! assert!(second.stats.tracked > 10);
//! let moved = second.features.iter().filter(|f| f.track_len == 2).all(|f| f.px[0] > 1.0);
//! assert!(moved);
//! ```

mod detect;
mod klt;
mod pyramid;
mod ransac;
pub mod stereo;
#[cfg(test)]
mod tests;

pub use detect::{Corner, Detector};
pub use klt::{
    KltFailure, KltParams, KltScratch, MAX_HALF_WINDOW, refine_with_template, refine_with_template_with,
    store_template, template_len, track_point, track_point_levels_with, track_point_with,
};
pub use pyramid::{GrayImage, LEVEL_PAD_PX, PaddedImage, Pyramid};
pub use ransac::{RansacResult, ransac_fundamental, sampson_sq};
pub use stereo::{StereoConfig, StereoError, StereoMatch, StereoMatcher, StereoReject};

use chiro_types::camera::CameraError;
use chiro_types::{DepthM, DepthMm, ImageView, PinholeCamera, Rgb8, Stamp};
use nalgebra::Point2;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Tracks per rayon task in the parallel path (each task holds one [`KltScratch`]).
const PARALLEL_CHUNK: usize = 8;

/// Front-end settings. Every field has a default ([`FrontEndConfig::default`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FrontEndConfig {
    /// Target number of tracked features; new corners are detected when fewer remain
    /// (default 150).
    pub max_features: usize,
    /// Grid cell size for spreading new corners, px: at most one new corner per cell and none
    /// in a cell that holds a track (default 32).
    pub grid_cell_px: usize,
    /// Minimum distance of a new corner from every track, px (default 20).
    pub min_distance_px: f64,
    /// Corner score threshold relative to the frame's best (OpenCV's `qualityLevel`,
    /// default 0.01).
    pub quality_level: f64,
    /// Absolute corner score threshold: the smaller structure-tensor eigenvalue per pixel of
    /// a 5×5 box, grey levels² per px² (default 2).
    pub min_corner_score: f64,
    /// Keep corners this far from the image edge, px (default 12).
    pub border_px: usize,
    /// Pyramid levels including the full image (default 4).
    pub pyramid_levels: usize,
    /// Lucas–Kanade half window, px: the window is `2h+1` square (default 10: 21×21).
    pub klt_half_window: usize,
    /// Gauss–Newton iterations per level (default 30).
    pub klt_max_iterations: usize,
    /// Update size that ends a level, px (default 0.01).
    pub klt_epsilon_px: f64,
    /// A window whose smaller eigenvalue per pixel (grey levels² per px²) is below this is
    /// lost as textureless (default 1e-2).
    pub klt_min_eigen: f64,
    /// Forward–backward check: a track whose backward track lands farther than this from its
    /// start is lost, px (default 0.5).
    pub fb_max_error_px: f64,
    /// Pyramid levels of the backward track of that check, the finest ones (default 2, as
    /// VINS-Fusion's reverse check, `maxLevel` 1): it starts at the point the forward track
    /// came from, so the coarse levels have nothing left to find. At most `pyramid_levels`
    /// are used; a larger value (4) tracks back over the whole pyramid.
    pub fb_levels: usize,
    /// Refine every tracked position at full resolution against the feature's template from
    /// the frame it was detected in (the frame-to-frame estimate as the start), so the
    /// per-frame tracking errors do not add up along the track (default true).
    pub template_refine: bool,
    /// A track whose template refinement moves it farther than this from the frame-to-frame
    /// estimate is lost (it drifted, or its appearance changed), px (default 1.0).
    pub template_max_shift_px: f64,
    /// With a depth image, a new corner whose tracking window straddles a depth edge is not
    /// taken: the second difference of the inverse depth across the window, relative to the
    /// centre's, above this (a plane gives 0; default 0.1; 0 turns the check off).
    pub detect_max_depth_curvature: f64,
    /// RANSAC on the fundamental matrix (default true).
    pub ransac: bool,
    /// Sampson distance limit, px (converted with the mean focal length; default 1.0).
    pub ransac_threshold_px: f64,
    /// Most RANSAC iterations (adaptive below this; default 200).
    pub ransac_max_iterations: usize,
    /// RANSAC confidence for the adaptive iteration count (default 0.99).
    pub ransac_confidence: f64,
    /// Seed of the RANSAC generator (default 0).
    pub ransac_seed: u64,
    /// A frame is a keyframe when the mean parallax since the last keyframe reaches this, px
    /// (VINS-Mono's 10 px at its virtual focal length 460; default 10).
    pub keyframe_parallax_px: f64,
    /// ... or when fewer tracks than this survive from the last keyframe (default 50).
    pub keyframe_min_tracked: usize,
    /// Depth accepted from this, m (default 0.2).
    pub min_depth_m: f64,
    /// Depth accepted up to this, m (default 10).
    pub max_depth_m: f64,
    /// A depth is refused when the valid depths in the 3×3 neighbourhood spread (max − min)
    /// more than this fraction of their median: the pixel sits on a depth edge (default 0.05).
    pub depth_max_relative_spread: f64,
    /// Below this many tracked features the frame's status is [`FrontEndStatus::FewFeatures`]
    /// (default 20).
    pub min_features_ok: usize,
    /// Track features on rayon's pool (default true). The output does not depend on it.
    pub parallel: bool,
}

impl Default for FrontEndConfig {
    fn default() -> Self {
        FrontEndConfig {
            max_features: 150,
            grid_cell_px: 32,
            min_distance_px: 20.0,
            quality_level: 0.01,
            min_corner_score: 2.0,
            border_px: 12,
            pyramid_levels: 4,
            klt_half_window: 10,
            klt_max_iterations: 30,
            klt_epsilon_px: 0.01,
            klt_min_eigen: 1e-2,
            fb_max_error_px: 0.5,
            fb_levels: 2,
            template_refine: true,
            template_max_shift_px: 1.0,
            detect_max_depth_curvature: 0.1,
            ransac: true,
            ransac_threshold_px: 1.0,
            ransac_max_iterations: 200,
            ransac_confidence: 0.99,
            ransac_seed: 0,
            keyframe_parallax_px: 10.0,
            keyframe_min_tracked: 50,
            min_depth_m: 0.2,
            max_depth_m: 10.0,
            depth_max_relative_spread: 0.05,
            min_features_ok: 20,
            parallel: true,
        }
    }
}

/// The image width [`FrontEndConfig`]'s pixel sizes are meant for by [`FrontEndConfig::for_image_width`], px.
pub const REFERENCE_WIDTH_PX: u32 = 320;

impl FrontEndConfig {
    /// This config for images `width_px` wide, its pixel sizes taken as meant for
    /// [`REFERENCE_WIDTH_PX`]: unchanged from 320 px up; narrower, the grid cell (at least 8 px),
    /// the minimum corner distance (at least 4 px) and the border (at least 4 px) scale with
    /// the width, at most 3 pyramid levels, and the small-image tracking: a 1 px
    /// forward–backward check, a 2 px template shift, a 13×13 KLT window and a frame still
    /// usable with 6 features (tracks are short-lived there; measured with the `vio_door`
    /// example on the simulator's outdoor-to-indoor flight at 160×120: SE(3) ATE 0.26 m with
    /// every frame posed).
    pub fn for_image_width(self, width_px: u32) -> Self {
        let scale = f64::from(width_px) / f64::from(REFERENCE_WIDTH_PX);
        if scale >= 1.0 {
            return self;
        }
        FrontEndConfig {
            grid_cell_px: (self.grid_cell_px as f64 * scale).round().max(8.0) as usize,
            min_distance_px: (self.min_distance_px * scale).max(4.0),
            border_px: ((self.border_px as f64 * scale).round() as usize).max(4),
            pyramid_levels: self.pyramid_levels.min(3),
            fb_max_error_px: 1.0,
            template_max_shift_px: 2.0,
            klt_half_window: 6,
            min_features_ok: 6,
            ..self
        }
    }

    /// Positive range checks (so NaN fails).
    pub fn validate(&self) -> Result<(), VisionError> {
        let bad = |field: &'static str, value: f64, why: &'static str| Err(VisionError::Config { field, value, why });
        let count = |v: usize| v as f64;
        if !(1..=10_000).contains(&self.max_features) {
            return bad("max_features", count(self.max_features), "in 1..=10000");
        }
        if !(4..=512).contains(&self.grid_cell_px) {
            return bad("grid_cell_px", count(self.grid_cell_px), "in 4..=512");
        }
        if !(self.min_distance_px >= 0.0 && self.min_distance_px <= 1000.0) {
            return bad("min_distance_px", self.min_distance_px, "in [0, 1000]");
        }
        if !(self.quality_level >= 0.0 && self.quality_level < 1.0) {
            return bad("quality_level", self.quality_level, "in [0, 1)");
        }
        if !(self.min_corner_score >= 0.0 && self.min_corner_score.is_finite()) {
            return bad("min_corner_score", self.min_corner_score, "finite, >= 0");
        }
        if self.border_px > 1000 {
            return bad("border_px", count(self.border_px), "at most 1000");
        }
        if !(1..=8).contains(&self.pyramid_levels) {
            return bad("pyramid_levels", count(self.pyramid_levels), "in 1..=8");
        }
        if !(1..=MAX_HALF_WINDOW).contains(&self.klt_half_window) {
            return bad("klt_half_window", count(self.klt_half_window), "in 1..=15");
        }
        if !(1..=200).contains(&self.klt_max_iterations) {
            return bad("klt_max_iterations", count(self.klt_max_iterations), "in 1..=200");
        }
        if !(self.klt_epsilon_px > 0.0 && self.klt_epsilon_px <= 1.0) {
            return bad("klt_epsilon_px", self.klt_epsilon_px, "in (0, 1]");
        }
        if !(self.klt_min_eigen >= 0.0 && self.klt_min_eigen.is_finite()) {
            return bad("klt_min_eigen", self.klt_min_eigen, "finite, >= 0");
        }
        if !(self.fb_max_error_px > 0.0 && self.fb_max_error_px.is_finite()) {
            return bad("fb_max_error_px", self.fb_max_error_px, "finite, > 0");
        }
        if !(1..=16).contains(&self.fb_levels) {
            return bad("fb_levels", count(self.fb_levels), "in 1..=16");
        }
        if !(self.template_max_shift_px > 0.0 && self.template_max_shift_px.is_finite()) {
            return bad("template_max_shift_px", self.template_max_shift_px, "finite, > 0");
        }
        if !(self.detect_max_depth_curvature >= 0.0 && self.detect_max_depth_curvature.is_finite()) {
            return bad("detect_max_depth_curvature", self.detect_max_depth_curvature, "finite, >= 0");
        }
        if !(self.ransac_threshold_px > 0.0 && self.ransac_threshold_px.is_finite()) {
            return bad("ransac_threshold_px", self.ransac_threshold_px, "finite, > 0");
        }
        if !(1..=100_000).contains(&self.ransac_max_iterations) {
            return bad("ransac_max_iterations", count(self.ransac_max_iterations), "in 1..=100000");
        }
        if !(self.ransac_confidence > 0.0 && self.ransac_confidence < 1.0) {
            return bad("ransac_confidence", self.ransac_confidence, "in (0, 1)");
        }
        if !(self.keyframe_parallax_px > 0.0 && self.keyframe_parallax_px.is_finite()) {
            return bad("keyframe_parallax_px", self.keyframe_parallax_px, "finite, > 0");
        }
        if !(self.min_depth_m >= 0.0 && self.min_depth_m < self.max_depth_m && self.max_depth_m.is_finite()) {
            return bad("min_depth_m", self.min_depth_m, "in [0, max_depth_m), max_depth_m finite");
        }
        if !(self.depth_max_relative_spread >= 0.0 && self.depth_max_relative_spread.is_finite()) {
            return bad("depth_max_relative_spread", self.depth_max_relative_spread, "finite, >= 0");
        }
        Ok(())
    }
}

/// Why a frame or a configuration was refused. A refused frame changes no state: the tracks
/// carry over to the next good frame.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum VisionError {
    /// A configuration value is out of range.
    #[error("front-end config `{field}` = {value} is invalid (must be {why})")]
    Config {
        /// The field.
        field: &'static str,
        /// Its value.
        value: f64,
        /// The accepted range.
        why: &'static str,
    },
    /// The camera parameters are unusable.
    #[error("front-end camera: {0}")]
    Camera(#[from] CameraError),
    /// An image does not have the configured camera's size (or is empty).
    #[error("{what} image {index} is {width}x{height}, the camera is {expected_width}x{expected_height}")]
    ImageSize {
        /// `color` or `depth`.
        what: &'static str,
        /// The frame number (frames offered so far, from 0).
        index: u64,
        /// Its width.
        width: u32,
        /// Its height.
        height: u32,
        /// The camera's width.
        expected_width: u32,
        /// The camera's height.
        expected_height: u32,
    },
    /// The frame's stamp is not after the previous accepted frame's.
    #[error("frame {index} stamp {stamp_s:.9} s is not after the previous frame's {previous_s:.9} s")]
    StampNotIncreasing {
        /// The frame number.
        index: u64,
        /// Its stamp, s.
        stamp_s: f64,
        /// The previous accepted frame's stamp, s.
        previous_s: f64,
    },
    /// The stereo configuration or pair is unusable (see [`FrontEnd::process_stereo`]).
    #[error("frame {index}: {source}")]
    Stereo {
        /// The frame number (frames offered so far, from 0).
        index: u64,
        /// What is wrong.
        source: StereoError,
    },
}

/// One feature seen in a frame: what the visual factors and the pipeline consume.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct FeatureObservation {
    /// Track id, unique over the front end's life; the same physical point keeps its id
    /// while it is tracked (ids are never reused).
    pub id: u64,
    /// Measured (distorted) pixel coordinates, OpenCV convention (top-left pixel centre at 0, 0).
    pub px: [f64; 2],
    /// Undistorted normalized image coordinates (x/z, y/z in the camera's optical frame):
    /// the bearing `[x, y, 1]`.
    pub normalized: [f64; 2],
    /// Depth (z in the camera frame) from the depth image where it is valid, m.
    pub depth_m: Option<f64>,
    /// Frames this feature has been seen in, this one included (1 for a new corner).
    pub track_len: u32,
}

/// The front end's health for a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum FrontEndStatus {
    /// Enough features.
    #[default]
    Ok,
    /// Fewer than [`FrontEndConfig::min_features_ok`] features (textureless, dark or blurred
    /// view): the estimator should not trust vision for this frame.
    FewFeatures,
}

/// Per-frame counters.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct FrameStats {
    /// Tracks carried in from the previous frame.
    pub previous: usize,
    /// Tracks that survived tracking, the forward–backward check and RANSAC.
    pub tracked: usize,
    /// Lost in tracking (textureless window or left the image).
    pub lost_klt: usize,
    /// Lost by the forward–backward check.
    pub lost_fb: usize,
    /// Lost because the template refinement disagreed with the frame-to-frame estimate (see
    /// [`FrontEndConfig::template_max_shift_px`]) or failed.
    pub lost_template: usize,
    /// Lost because the pixel could not be undistorted.
    pub lost_undistort: usize,
    /// Rejected by RANSAC.
    pub rejected_ransac: usize,
    /// Whether RANSAC ran (it needs 8 tracks).
    pub ransac_ran: bool,
    /// RANSAC iterations.
    pub ransac_iterations: usize,
    /// Corners not taken because their window straddles a depth edge.
    pub rejected_depth_edge: usize,
    /// New corners detected this frame.
    pub detected: usize,
    /// Features with a depth.
    pub with_depth: usize,
    /// Features where the depth image had no valid depth (missing, NaN, out of range, edge).
    pub depth_invalid: usize,
    /// Mean parallax since the last keyframe over the tracks that were there, px.
    pub parallax_px: f64,
    /// Tracks that were there at the last keyframe.
    pub tracked_since_keyframe: usize,
    /// Fraction of grid cells holding a feature.
    pub grid_occupancy: f64,
}

/// What the front end saw in one frame.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct VisionFrame {
    /// The frame's stamp.
    pub stamp: Stamp,
    /// Frames accepted so far, from 0.
    pub frame_index: u64,
    /// Whether this frame is a keyframe (the first frame always is).
    pub is_keyframe: bool,
    /// The features, tracked ones first (in track order), then new ones.
    pub features: Vec<FeatureObservation>,
    /// Health.
    pub status: FrontEndStatus,
    /// Counters.
    pub stats: FrameStats,
}

/// Cumulative counters of a front end.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct FrontEndCounters {
    /// Frames processed.
    pub frames: u64,
    /// Keyframes.
    pub keyframes: u64,
    /// Frames refused: wrong or empty colour image.
    pub refused_size: u64,
    /// Frames refused: depth image of the wrong size.
    pub refused_depth_size: u64,
    /// Frames refused: stamp not increasing.
    pub refused_stamp: u64,
    /// Frames with [`FrontEndStatus::FewFeatures`].
    pub degraded: u64,
}

/// A depth image aligned with the colour image (same size and intrinsics).
#[derive(Debug, Clone, Copy)]
pub enum DepthInput<'a> {
    /// u16 millimetres (0 and 65535 are no measurement).
    Mm(ImageView<'a, DepthMm>),
    /// f32 metres (0, NaN, inf are no measurement).
    M(ImageView<'a, DepthM>),
}

impl DepthInput<'_> {
    fn size(&self) -> (u32, u32) {
        match self {
            DepthInput::Mm(v) => (v.width(), v.height()),
            DepthInput::M(v) => (v.width(), v.height()),
        }
    }
    fn metres(&self, x: u32, y: u32) -> Option<f32> {
        match self {
            DepthInput::Mm(v) => v.get(x, y)?.metres(),
            DepthInput::M(v) => v.get(x, y)?.metres(),
        }
    }
}

#[derive(Debug, Clone, Copy, Default)]
struct Track {
    id: u64,
    px: [f32; 2],
    normalized: [f64; 2],
    /// Normalized coordinates at the last keyframe, if the track was there.
    at_keyframe: Option<[f64; 2]>,
    len: u32,
    /// Slot of the detection template in `FrontEnd::templates`.
    slot: u32,
}

#[derive(Debug, Clone, Copy, Default)]
struct TrackResult {
    px: [f32; 2],
    outcome: Outcome,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
enum Outcome {
    #[default]
    Ok,
    Klt,
    ForwardBackward,
    Template,
}

/// The visual front end. See the [module documentation](self).
#[derive(Debug)]
pub struct FrontEnd {
    config: FrontEndConfig,
    camera: PinholeCamera,
    klt: KltParams,
    prev: Pyramid,
    cur: Pyramid,
    detector: Detector,
    tracks: Vec<Track>,
    next_tracks: Vec<Track>,
    results: Vec<TrackResult>,
    x1: Vec<[f64; 2]>,
    x2: Vec<[f64; 2]>,
    inlier: Vec<bool>,
    inlier_scratch: Vec<bool>,
    positions: Vec<[f32; 2]>,
    corners: Vec<Corner>,
    cells: Vec<bool>,
    /// One detection template per slot ([`template_len`] floats each), `max_features` slots.
    templates: Vec<f32>,
    template_len: usize,
    slot_used: Vec<bool>,
    rng: ChaCha8Rng,
    /// KLT scratch of the sequential path (the parallel path keeps one per chunk on the stack).
    klt_scratch: Box<KltScratch>,
    next_id: u64,
    offered: u64,
    last_stamp: Option<Stamp>,
    counters: FrontEndCounters,
    out: VisionFrame,
    /// The stereo matcher of [`FrontEnd::process_stereo`], made on first use.
    stereo: Option<StereoMatcher>,
}

impl FrontEnd {
    /// A front end for images of `camera`'s size; allocates every buffer.
    pub fn new(config: FrontEndConfig, camera: PinholeCamera) -> Result<FrontEnd, VisionError> {
        config.validate()?;
        camera.validate()?;
        let (w, h) = (camera.width as usize, camera.height as usize);
        let n = config.max_features;
        let klt = KltParams {
            half_window: config.klt_half_window,
            max_iterations: config.klt_max_iterations,
            epsilon_px: config.klt_epsilon_px as f32,
            min_eigen: config.klt_min_eigen as f32,
        };
        let detector = Detector::new(w, h, config.grid_cell_px);
        let (cols, rows) = detector.grid();
        let tlen = template_len(config.klt_half_window);
        Ok(FrontEnd {
            templates: vec![0.0; tlen * n],
            template_len: tlen,
            slot_used: vec![false; n],
            rng: ChaCha8Rng::seed_from_u64(config.ransac_seed),
            klt_scratch: Box::default(),
            klt,
            prev: Pyramid::new(w, h, config.pyramid_levels),
            cur: Pyramid::new(w, h, config.pyramid_levels),
            detector,
            tracks: Vec::with_capacity(n),
            next_tracks: Vec::with_capacity(n),
            results: Vec::with_capacity(n),
            x1: Vec::with_capacity(n),
            x2: Vec::with_capacity(n),
            inlier: Vec::with_capacity(n),
            inlier_scratch: Vec::with_capacity(n),
            positions: Vec::with_capacity(n),
            corners: Vec::with_capacity(n),
            cells: vec![false; cols * rows],
            next_id: 0,
            offered: 0,
            last_stamp: None,
            counters: FrontEndCounters::default(),
            out: VisionFrame { features: Vec::with_capacity(n), ..VisionFrame::default() },
            stereo: None,
            config,
            camera,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &FrontEndConfig {
        &self.config
    }
    /// The camera.
    pub fn camera(&self) -> &PinholeCamera {
        &self.camera
    }
    /// Cumulative counters.
    pub fn counters(&self) -> FrontEndCounters {
        self.counters
    }
    /// The last accepted frame's output.
    pub fn last_frame(&self) -> &VisionFrame {
        &self.out
    }

    /// Total heap capacity of every per-frame buffer, in elements of each buffer: constant
    /// after [`FrontEnd::new`] (the allocation-free check).
    pub fn heap_capacity(&self) -> usize {
        self.prev.capacity()
            + self.cur.capacity()
            + self.detector.capacity()
            + self.tracks.capacity()
            + self.next_tracks.capacity()
            + self.results.capacity()
            + self.x1.capacity()
            + self.x2.capacity()
            + self.inlier.capacity()
            + self.inlier_scratch.capacity()
            + self.positions.capacity()
            + self.corners.capacity()
            + self.cells.capacity()
            + self.templates.capacity()
            + self.slot_used.capacity()
            + self.out.features.capacity()
            + self.stereo.as_ref().map_or(0, StereoMatcher::capacity)
    }

    /// Sets the stereo matching of [`FrontEnd::process_stereo`] (allocates its buffers; without
    /// this call the first stereo frame makes one with [`StereoConfig::default`]).
    pub fn set_stereo(&mut self, config: StereoConfig) -> Result<(), VisionError> {
        let m = StereoMatcher::new(config, &self.camera)
            .map_err(|source| VisionError::Stereo { index: self.offered, source })?;
        self.stereo = Some(m);
        Ok(())
    }

    /// [`FrontEnd::process`] for a rectified stereo pair instead of a colour + depth pair:
    /// `left` is the frame (the camera's intrinsics), `right` the image of the same intrinsics
    /// from `baseline_m` metres along the left camera's +x axis. Every feature's depth comes
    /// from matching it along its row of `right` ([`StereoMatcher`]); depths outside
    /// [`FrontEndConfig::min_depth_m`]..[`FrontEndConfig::max_depth_m`] are dropped. A right
    /// image of the wrong size (counted in [`FrontEndCounters::refused_depth_size`]) or a
    /// baseline that is not finite and positive refuses the frame before anything changes but
    /// the counters. The pair must be rectified (no lens distortion left, rows aligned); the
    /// depth-edge check on new corners ([`FrontEndConfig::detect_max_depth_curvature`]) needs a
    /// depth image and is not applied here.
    pub fn process_stereo(
        &mut self,
        stamp: Stamp,
        left: &ImageView<'_, Rgb8>,
        right: &ImageView<'_, Rgb8>,
        baseline_m: f64,
    ) -> Result<&VisionFrame, VisionError> {
        let index = self.offered;
        let (cw, ch) = (self.camera.width, self.camera.height);
        if left.width() == cw && left.height() == ch && (right.width(), right.height()) != (cw, ch) {
            self.offered += 1;
            self.counters.refused_depth_size += 1;
            return Err(VisionError::ImageSize {
                what: "right",
                index,
                width: right.width(),
                height: right.height(),
                expected_width: cw,
                expected_height: ch,
            });
        }
        if !(baseline_m.is_finite() && baseline_m > 0.0) {
            self.offered += 1;
            return Err(VisionError::Stereo { index, source: StereoError::Baseline { baseline_m } });
        }
        if self.stereo.is_none() {
            self.set_stereo(StereoConfig::default())?;
        }
        self.process(stamp, left, None)?;
        let (lo, hi) = (self.config.min_depth_m, self.config.max_depth_m);
        let (Some(matcher), out) = (self.stereo.as_mut(), &mut self.out) else {
            return Ok(&self.out);
        };
        matcher.load(left, right, baseline_m).map_err(|source| VisionError::Stereo { index, source })?;
        for f in &mut out.features {
            f.depth_m = match matcher.match_point(f.px) {
                Ok(Ok(m)) if m.depth_m >= lo && m.depth_m <= hi => Some(m.depth_m),
                _ => None,
            };
            if f.depth_m.is_some() {
                out.stats.with_depth += 1;
            } else {
                out.stats.depth_invalid += 1;
            }
        }
        Ok(&self.out)
    }

    /// Processes one colour frame (with an aligned depth image where there is one): tracks
    /// the features of the previous frame into it, rejects outliers, detects new corners where
    /// tracks are missing, takes their depth and decides whether it is a keyframe. A refused
    /// frame (wrong size, empty, stamp not increasing) returns an error and changes nothing
    /// but the counters.
    pub fn process(
        &mut self,
        stamp: Stamp,
        color: &ImageView<'_, Rgb8>,
        depth: Option<DepthInput<'_>>,
    ) -> Result<&VisionFrame, VisionError> {
        let index = self.offered;
        self.offered += 1;
        let (cw, ch) = (self.camera.width, self.camera.height);
        if color.width() != cw || color.height() != ch {
            self.counters.refused_size += 1;
            return Err(VisionError::ImageSize {
                what: "color",
                index,
                width: color.width(),
                height: color.height(),
                expected_width: cw,
                expected_height: ch,
            });
        }
        if let Some(d) = &depth {
            let (dw, dh) = d.size();
            if (dw, dh) != (cw, ch) {
                self.counters.refused_depth_size += 1;
                return Err(VisionError::ImageSize {
                    what: "depth",
                    index,
                    width: dw,
                    height: dh,
                    expected_width: cw,
                    expected_height: ch,
                });
            }
        }
        if let Some(last) = self.last_stamp
            && stamp <= last
        {
            {
                self.counters.refused_stamp += 1;
                return Err(VisionError::StampNotIncreasing {
                    index,
                    stamp_s: stamp.as_secs_f64(),
                    previous_s: last.as_secs_f64(),
                });
            }
        }
        let first = self.last_stamp.is_none();
        self.last_stamp = Some(stamp);

        if let Some(base) = self.cur.base_mut() {
            base.fill_from_rgb(color);
        }
        self.cur.build();

        let mut stats = FrameStats { previous: self.tracks.len(), ..FrameStats::default() };
        if !first {
            self.track_all();
            self.collect_survivors(&mut stats);
            self.reject_outliers(&mut stats);
        }
        self.detect_new(depth.as_ref(), &mut stats);
        let is_keyframe = first || self.keyframe_decision(&mut stats);
        if is_keyframe {
            for t in &mut self.tracks {
                t.at_keyframe = Some(t.normalized);
            }
        }
        self.write_output(stamp, is_keyframe, depth.as_ref(), stats);
        std::mem::swap(&mut self.prev, &mut self.cur);
        Ok(&self.out)
    }

    fn track_all(&mut self) {
        let (prev, cur, klt) = (&self.prev, &self.cur, &self.klt);
        let fb_sq = (self.config.fb_max_error_px * self.config.fb_max_error_px) as f32;
        let fb_levels = self.config.fb_levels;
        let shift_sq = (self.config.template_max_shift_px * self.config.template_max_shift_px) as f32;
        let (templates, tlen, refine) = (&self.templates, self.template_len, self.config.template_refine);
        let base = cur.level(0);
        let one = |s: &mut KltScratch, t: &Track| -> TrackResult {
            let q = match track_point_with(s, prev, cur, t.px, t.px, klt) {
                Err(_) => return TrackResult { px: t.px, outcome: Outcome::Klt },
                Ok(q) => q,
            };
            match track_point_levels_with(s, cur, prev, q, t.px, klt, fb_levels) {
                Err(_) => return TrackResult { px: q, outcome: Outcome::ForwardBackward },
                Ok(back) => {
                    let e = (back[0] - t.px[0]).powi(2) + (back[1] - t.px[1]).powi(2);
                    if e > fb_sq {
                        return TrackResult { px: q, outcome: Outcome::ForwardBackward };
                    }
                }
            }
            if !refine {
                return TrackResult { px: q, outcome: Outcome::Ok };
            }
            let start = t.slot as usize * tlen;
            let (Some(base), Some(tpl)) = (base, templates.get(start..start + tlen)) else {
                return TrackResult { px: q, outcome: Outcome::Template };
            };
            match refine_with_template_with(s, base, tpl, q, klt) {
                Ok((r, _)) if (r[0] - q[0]).powi(2) + (r[1] - q[1]).powi(2) <= shift_sq => {
                    TrackResult { px: r, outcome: Outcome::Ok }
                }
                _ => TrackResult { px: q, outcome: Outcome::Template },
            }
        };
        self.results.clear();
        self.results.resize(self.tracks.len(), TrackResult::default());
        if self.config.parallel {
            // One scratch per chunk of tracks, on the worker's stack; every track is computed
            // alone, so the chunking does not change the output.
            self.results.par_chunks_mut(PARALLEL_CHUNK).zip(self.tracks.par_chunks(PARALLEL_CHUNK)).for_each(
                |(rs, ts)| {
                    let mut s = KltScratch::default();
                    for (r, t) in rs.iter_mut().zip(ts) {
                        *r = one(&mut s, t);
                    }
                },
            );
        } else {
            let s = &mut self.klt_scratch;
            for (r, t) in self.results.iter_mut().zip(&self.tracks) {
                *r = one(s, t);
            }
        }
    }

    fn collect_survivors(&mut self, stats: &mut FrameStats) {
        self.next_tracks.clear();
        self.x1.clear();
        self.x2.clear();
        for (t, r) in self.tracks.iter().zip(&self.results) {
            match r.outcome {
                Outcome::Klt => stats.lost_klt += 1,
                Outcome::ForwardBackward => stats.lost_fb += 1,
                Outcome::Template => stats.lost_template += 1,
                Outcome::Ok => {
                    let Some(ray) = self.camera.unproject(&Point2::new(f64::from(r.px[0]), f64::from(r.px[1]))) else {
                        stats.lost_undistort += 1;
                        continue;
                    };
                    self.x1.push(t.normalized);
                    self.x2.push([ray.x, ray.y]);
                    self.next_tracks.push(Track { px: r.px, normalized: [ray.x, ray.y], len: t.len + 1, ..*t });
                }
            }
        }
        std::mem::swap(&mut self.tracks, &mut self.next_tracks);
    }

    fn reject_outliers(&mut self, stats: &mut FrameStats) {
        let n = self.tracks.len();
        if !self.config.ransac || n < 8 {
            return;
        }
        self.inlier.clear();
        self.inlier.resize(n, true);
        self.inlier_scratch.clear();
        self.inlier_scratch.resize(n, false);
        let focal = 0.5 * (self.camera.fx + self.camera.fy);
        let result = ransac_fundamental(
            &self.x1,
            &self.x2,
            self.config.ransac_threshold_px / focal,
            self.config.ransac_max_iterations,
            self.config.ransac_confidence,
            &mut self.rng,
            &mut self.inlier,
            &mut self.inlier_scratch,
        );
        let Some(result) = result else { return };
        stats.ransac_ran = true;
        stats.ransac_iterations = result.iterations;
        let mut k = 0;
        self.tracks.retain(|_| {
            let keep = self.inlier.get(k).copied().unwrap_or(true);
            k += 1;
            keep
        });
        stats.rejected_ransac = n - self.tracks.len();
    }

    fn detect_new(&mut self, depth: Option<&DepthInput<'_>>, stats: &mut FrameStats) {
        stats.tracked = self.tracks.len();
        let missing = self.config.max_features.saturating_sub(self.tracks.len());
        if missing == 0 {
            return;
        }
        self.positions.clear();
        self.positions.extend(self.tracks.iter().map(|t| t.px));
        self.corners.clear();
        self.slot_used.iter_mut().for_each(|u| *u = false);
        for t in &self.tracks {
            if let Some(u) = self.slot_used.get_mut(t.slot as usize) {
                *u = true;
            }
        }
        let Some(base) = self.cur.level(0) else { return };
        self.detector.detect(
            base,
            &self.positions,
            missing,
            self.config.min_distance_px as f32,
            self.config.quality_level as f32,
            self.config.min_corner_score as f32,
            self.config.border_px,
            &mut self.corners,
        );
        let mut next_free = 0usize;
        for c in &self.corners {
            let Some(ray) = self.camera.unproject(&Point2::new(f64::from(c.x), f64::from(c.y))) else { continue };
            if let Some(d) = depth
                && self.window_on_depth_edge(d, [c.x, c.y])
            {
                stats.rejected_depth_edge += 1;
                continue;
            }
            let Some(slot) =
                (next_free..self.slot_used.len()).find(|&i| !self.slot_used.get(i).copied().unwrap_or(true))
            else {
                break;
            };
            next_free = slot + 1;
            let start = slot * self.template_len;
            let Some(out) = self.templates.get_mut(start..start + self.template_len) else { break };
            if !store_template(base, [c.x, c.y], &self.klt, out) {
                continue;
            }
            if let Some(u) = self.slot_used.get_mut(slot) {
                *u = true;
            }
            self.tracks.push(Track {
                slot: slot as u32,
                id: self.next_id,
                px: [c.x, c.y],
                normalized: [ray.x, ray.y],
                at_keyframe: None,
                len: 1,
            });
            self.next_id += 1;
            stats.detected += 1;
        }
    }

    fn keyframe_decision(&self, stats: &mut FrameStats) -> bool {
        let focal = 0.5 * (self.camera.fx + self.camera.fy);
        let (mut sum, mut n) = (0.0, 0usize);
        for t in &self.tracks {
            if let Some(k) = t.at_keyframe {
                sum += ((t.normalized[0] - k[0]).powi(2) + (t.normalized[1] - k[1]).powi(2)).sqrt() * focal;
                n += 1;
            }
        }
        stats.tracked_since_keyframe = n;
        stats.parallax_px = if n > 0 { sum / n as f64 } else { 0.0 };
        n < self.config.keyframe_min_tracked || stats.parallax_px >= self.config.keyframe_parallax_px
    }

    /// Whether the tracking window around `px` straddles a depth discontinuity: along four
    /// directions, the inverse depth at the centre and at ±half and ±full half-window offsets
    /// is not linear (inverse depth is linear in the pixel on a plane). Such a corner is
    /// usually an occlusion junction (a foreground edge over background texture), which
    /// slides as the camera moves. Samples without a valid depth are skipped.
    fn window_on_depth_edge(&self, depth: &DepthInput<'_>, px: [f32; 2]) -> bool {
        let limit = self.config.detect_max_depth_curvature;
        if limit <= 0.0 {
            return false;
        }
        let (x, y) = (px[0].round() as i64, px[1].round() as i64);
        let inv = |dx: i64, dy: i64| -> Option<f64> {
            let (xx, yy) = (x + dx, y + dy);
            if xx < 0 || yy < 0 || xx > i64::from(u32::MAX) || yy > i64::from(u32::MAX) {
                return None;
            }
            let m = f64::from(depth.metres(xx as u32, yy as u32)?);
            (m >= self.config.min_depth_m && m <= self.config.max_depth_m).then(|| 1.0 / m)
        };
        let Some(c) = inv(0, 0) else { return false };
        let h = self.config.klt_half_window as i64;
        for r in [h / 2, h] {
            for (dx, dy) in [(r, 0), (0, r), (r, r), (r, -r)] {
                if let (Some(a), Some(b)) = (inv(-dx, -dy), inv(dx, dy))
                    && (a + b - 2.0 * c).abs() > limit * c
                {
                    return true;
                }
            }
        }
        false
    }

    fn depth_at(&self, depth: &DepthInput<'_>, px: [f32; 2]) -> Option<f64> {
        let (x, y) = (px[0].round() as i64, px[1].round() as i64);
        let mut vals = [0.0f32; 9];
        let mut n = 0;
        for dy in -1..=1 {
            for dx in -1..=1 {
                let (xx, yy) = (x + dx, y + dy);
                if xx < 0 || yy < 0 || xx > i64::from(u32::MAX) || yy > i64::from(u32::MAX) {
                    continue;
                }
                if let Some(m) = depth.metres(xx as u32, yy as u32) {
                    let m64 = f64::from(m);
                    if m64 >= self.config.min_depth_m && m64 <= self.config.max_depth_m {
                        vals[n] = m;
                        n += 1;
                    }
                }
            }
        }
        // The centre must be valid, and most of its neighbours.
        let centre = depth.metres(x.max(0) as u32, y.max(0) as u32).map(f64::from)?;
        if n < 5 || !(centre >= self.config.min_depth_m && centre <= self.config.max_depth_m) {
            return None;
        }
        let v = &mut vals[..n];
        v.sort_unstable_by(f32::total_cmp);
        let median = f64::from(v[n / 2]);
        let spread = f64::from(v[n - 1] - v[0]);
        (spread <= self.config.depth_max_relative_spread * median).then_some(centre)
    }

    fn write_output(&mut self, stamp: Stamp, is_keyframe: bool, depth: Option<&DepthInput<'_>>, mut stats: FrameStats) {
        let mut features = std::mem::take(&mut self.out.features);
        features.clear();
        self.cells.iter_mut().for_each(|c| *c = false);
        for t in &self.tracks {
            let depth_m = depth.and_then(|d| self.depth_at(d, t.px));
            if depth.is_some() {
                if depth_m.is_some() {
                    stats.with_depth += 1;
                } else {
                    stats.depth_invalid += 1;
                }
            }
            if let Some(cell) = self.detector.cell_of(t.px[0], t.px[1]).and_then(|c| self.cells.get_mut(c)) {
                *cell = true;
            }
            features.push(FeatureObservation {
                id: t.id,
                px: [f64::from(t.px[0]), f64::from(t.px[1])],
                normalized: t.normalized,
                depth_m,
                track_len: t.len,
            });
        }
        stats.grid_occupancy = self.cells.iter().filter(|c| **c).count() as f64 / self.cells.len().max(1) as f64;
        let status = if features.len() < self.config.min_features_ok {
            self.counters.degraded += 1;
            FrontEndStatus::FewFeatures
        } else {
            FrontEndStatus::Ok
        };
        self.counters.frames += 1;
        self.counters.keyframes += u64::from(is_keyframe);
        self.out = VisionFrame { stamp, frame_index: self.counters.frames - 1, is_keyframe, features, status, stats };
    }
}
