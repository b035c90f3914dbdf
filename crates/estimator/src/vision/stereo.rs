//! Depth from a rectified stereo pair by matching along the epipolar line (the image row).
//!
//! The pair is rectified: both images have the same intrinsics, and the right camera sits at
//! `(baseline_m, 0, 0)` in the left camera's optical frame (x right), so a point seen at
//! column `x` in the left image is at `x - d` on the same row of the right image, with
//! disparity `d > 0` and depth `fx · baseline / d`.
//!
//! For each left-image point, [`StereoMatcher::match_point`] compares the left patch (square,
//! `2h+1` wide) with right patches along the row over the configured disparity range by
//! zero-mean normalized cross-correlation (ZNCC), takes the best, and rejects it
//! ([`StereoReject`]) when the left patch is textureless, the best score is low, a second peak
//! of the score curve comes close to it (ambiguous: repeated texture), the best sits on the
//! edge of the searched range, or the left–right check fails (the right patch, searched back
//! along the left row, must find the same disparity within
//! [`StereoConfig::lr_max_diff_px`]). The integer disparity is refined by a parabola through
//! the scores on either side.
//!
//! Allocation-free per call after [`StereoMatcher::new`]: the grey images and the patch and
//! score buffers are allocated there for the camera's size and reused.

use super::GrayImage;
use chiro_types::{ImageView, PinholeCamera, Rgb8};
use serde::{Deserialize, Serialize};

/// Largest accepted patch half-size, px.
pub const MAX_STEREO_HALF_PATCH: usize = 15;
/// Largest accepted disparity, px.
pub const MAX_DISPARITY_PX: usize = 2048;

/// Stereo matching settings. Every field has a default ([`StereoConfig::default`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StereoConfig {
    /// Smallest disparity searched, px (default 1; at least 1, since disparity 0 is a point at
    /// infinity).
    pub min_disparity_px: usize,
    /// Largest disparity searched, px (default 64; at least `min_disparity_px + 2`, so a peak
    /// inside the range has a neighbour on each side for the parabola).
    pub max_disparity_px: usize,
    /// Patch half-size, px: the patch is `2h+1` square (default 4: 9×9).
    pub patch_half_px: usize,
    /// Lowest ZNCC accepted for the best match (default 0.8).
    pub min_zncc: f64,
    /// The best score must exceed every other peak of the score curve by this much (default
    /// 0.05; 0 turns the ambiguity check off).
    pub min_peak_margin: f64,
    /// Left–right check: the disparity found searching back from the right patch must be
    /// within this of the forward one, px (default 1.0).
    pub lr_max_diff_px: f64,
    /// A left patch whose grey-level standard deviation is below this is textureless and not
    /// matched (default 2.0 grey levels).
    pub min_patch_std: f64,
}

impl Default for StereoConfig {
    fn default() -> Self {
        StereoConfig {
            min_disparity_px: 1,
            max_disparity_px: 64,
            patch_half_px: 4,
            min_zncc: 0.8,
            min_peak_margin: 0.05,
            lr_max_diff_px: 1.0,
            min_patch_std: 2.0,
        }
    }
}

impl StereoConfig {
    /// Checks every field's range.
    pub fn validate(&self) -> Result<(), StereoError> {
        let bad = |field: &'static str, value: f64, why: &'static str| Err(StereoError::Config { field, value, why });
        if self.min_disparity_px < 1 || self.min_disparity_px > MAX_DISPARITY_PX {
            return bad("min_disparity_px", self.min_disparity_px as f64, "1..=2048");
        }
        if self.max_disparity_px < self.min_disparity_px + 2 || self.max_disparity_px > MAX_DISPARITY_PX {
            return bad("max_disparity_px", self.max_disparity_px as f64, "min_disparity_px + 2 ..= 2048");
        }
        if !(1..=MAX_STEREO_HALF_PATCH).contains(&self.patch_half_px) {
            return bad("patch_half_px", self.patch_half_px as f64, "1..=15");
        }
        if !(self.min_zncc.is_finite() && self.min_zncc > -1.0 && self.min_zncc < 1.0) {
            return bad("min_zncc", self.min_zncc, "in (-1, 1)");
        }
        if !(self.min_peak_margin.is_finite() && (0.0..2.0).contains(&self.min_peak_margin)) {
            return bad("min_peak_margin", self.min_peak_margin, "in [0, 2)");
        }
        if !(self.lr_max_diff_px.is_finite() && self.lr_max_diff_px >= 0.0) {
            return bad("lr_max_diff_px", self.lr_max_diff_px, "finite and >= 0");
        }
        if !(self.min_patch_std.is_finite() && self.min_patch_std >= 0.0) {
            return bad("min_patch_std", self.min_patch_std, "finite and >= 0");
        }
        Ok(())
    }
}

/// Why a stereo pair or configuration is refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StereoError {
    /// A configuration value is out of range.
    #[error("stereo config `{field}` = {value} is invalid (must be {why})")]
    Config {
        /// The field.
        field: &'static str,
        /// Its value.
        value: f64,
        /// The accepted range.
        why: &'static str,
    },
    /// The camera's focal length is not a positive finite number.
    #[error("stereo camera fx = {fx} is invalid (must be finite and > 0)")]
    FocalLength {
        /// The focal length, px.
        fx: f64,
    },
    /// An image does not have the camera's size.
    #[error("stereo {what} image is {width}x{height}, the camera is {expected_width}x{expected_height}")]
    ImageSize {
        /// `left` or `right`.
        what: &'static str,
        /// Its width.
        width: u32,
        /// Its height.
        height: u32,
        /// The camera's width.
        expected_width: u32,
        /// The camera's height.
        expected_height: u32,
    },
    /// The baseline is not a positive finite length.
    #[error("stereo baseline {baseline_m} m is invalid (must be finite and > 0)")]
    Baseline {
        /// The baseline, m.
        baseline_m: f64,
    },
    /// [`StereoMatcher::match_point`] was called before a pair was loaded.
    #[error("stereo matching called before a pair was loaded")]
    NoPair,
}

/// One accepted match.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StereoMatch {
    /// Subpixel disparity, px (left column minus right column).
    pub disparity_px: f64,
    /// Depth along the left camera's optical axis, m.
    pub depth_m: f64,
    /// ZNCC of the best integer match.
    pub zncc: f64,
}

/// Why a point got no match.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StereoReject {
    /// The point's coordinates are not finite.
    NonFinite,
    /// The left patch, or every right patch of the range, leaves the image.
    Border,
    /// The left patch is textureless ([`StereoConfig::min_patch_std`]).
    LowTexture,
    /// The best ZNCC is below [`StereoConfig::min_zncc`].
    LowScore,
    /// Another peak of the score curve is within [`StereoConfig::min_peak_margin`] of the best.
    Ambiguous,
    /// The best disparity is on the edge of the searched range (the true one may be outside).
    RangeEdge,
    /// The left–right check failed.
    LeftRight,
}

/// Matches points of a rectified pair; see the [module documentation](self).
#[derive(Debug, Clone)]
pub struct StereoMatcher {
    config: StereoConfig,
    width: u32,
    height: u32,
    fx: f64,
    left: GrayImage,
    right: GrayImage,
    baseline_m: Option<f64>,
    /// The zero-mean template patch.
    patch: Vec<f64>,
    /// One score per disparity of the range.
    scores: Vec<f64>,
}

impl StereoMatcher {
    /// A matcher for pairs of `camera`'s size; allocates every buffer.
    pub fn new(config: StereoConfig, camera: &PinholeCamera) -> Result<StereoMatcher, StereoError> {
        config.validate()?;
        if !(camera.fx.is_finite() && camera.fx > 0.0) {
            return Err(StereoError::FocalLength { fx: camera.fx });
        }
        let (w, h) = (camera.width as usize, camera.height as usize);
        let side = 2 * config.patch_half_px + 1;
        let range = config.max_disparity_px - config.min_disparity_px + 1;
        Ok(StereoMatcher {
            width: camera.width,
            height: camera.height,
            fx: camera.fx,
            left: GrayImage::new(w, h),
            right: GrayImage::new(w, h),
            baseline_m: None,
            patch: vec![0.0; side * side],
            scores: vec![f64::NEG_INFINITY; range],
            config,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &StereoConfig {
        &self.config
    }

    /// Total heap capacity of the buffers, in elements (constant after [`StereoMatcher::new`]).
    pub fn capacity(&self) -> usize {
        self.left.capacity() + self.right.capacity() + self.patch.capacity() + self.scores.capacity()
    }

    /// Loads a pair (converted to grey, no allocation). Refuses images of another size than
    /// the camera's and a baseline that is not finite and positive; a refused pair leaves the
    /// matcher without a pair.
    pub fn load(
        &mut self,
        left: &ImageView<'_, Rgb8>,
        right: &ImageView<'_, Rgb8>,
        baseline_m: f64,
    ) -> Result<(), StereoError> {
        self.baseline_m = None;
        for (what, v) in [("left", left), ("right", right)] {
            if (v.width(), v.height()) != (self.width, self.height) {
                return Err(StereoError::ImageSize {
                    what,
                    width: v.width(),
                    height: v.height(),
                    expected_width: self.width,
                    expected_height: self.height,
                });
            }
        }
        if !(baseline_m.is_finite() && baseline_m > 0.0) {
            return Err(StereoError::Baseline { baseline_m });
        }
        self.left.fill_from_rgb(left);
        self.right.fill_from_rgb(right);
        self.baseline_m = Some(baseline_m);
        Ok(())
    }

    /// Matches the left-image point `px` (matched at its nearest pixel) along its row of the
    /// right image. `Err(StereoError::NoPair)` before a pair was loaded; otherwise `Ok` with the
    /// match or the reason there is none.
    pub fn match_point(&mut self, px: [f64; 2]) -> Result<Result<StereoMatch, StereoReject>, StereoError> {
        let baseline_m = self.baseline_m.ok_or(StereoError::NoPair)?;
        Ok(self.match_loaded(px, baseline_m))
    }

    fn match_loaded(&mut self, px: [f64; 2], baseline_m: f64) -> Result<StereoMatch, StereoReject> {
        if !(px[0].is_finite() && px[1].is_finite()) {
            return Err(StereoReject::NonFinite);
        }
        let h = self.config.patch_half_px as i64;
        let (w, hh) = (i64::from(self.width), i64::from(self.height));
        let (x0, y0) = (px[0].round(), px[1].round());
        if x0 < (h as f64) || y0 < (h as f64) || x0 >= (w - h) as f64 || y0 >= (hh - h) as f64 {
            return Err(StereoReject::Border);
        }
        let (x0, y0) = (x0 as i64, y0 as i64);
        let (dmin, dmax) = (self.config.min_disparity_px as i64, self.config.max_disparity_px as i64);
        // The template: the left patch, zero-mean.
        let Some(norm) = load_patch(&self.left, x0, y0, h, &mut self.patch) else {
            return Err(StereoReject::LowTexture);
        };
        let n = self.patch.len() as f64;
        if norm / n.sqrt() < self.config.min_patch_std {
            return Err(StereoReject::LowTexture);
        }
        // Forward search along the right row.
        let mut best: Option<(usize, f64)> = None;
        for (i, s) in self.scores.iter_mut().enumerate() {
            let xr = x0 - (dmin + i as i64);
            *s = if xr - h < 0 { f64::NEG_INFINITY } else { zncc(&self.patch, norm, &self.right, xr, y0, h) };
            if s.is_finite() && best.is_none_or(|(_, b)| *s > b) {
                best = Some((i, *s));
            }
        }
        let Some((bi, bs)) = best else { return Err(StereoReject::Border) };
        if bs < self.config.min_zncc {
            return Err(StereoReject::LowScore);
        }
        let (Some(&sm), Some(&sp)) = (bi.checked_sub(1).and_then(|j| self.scores.get(j)), self.scores.get(bi + 1))
        else {
            return Err(StereoReject::RangeEdge);
        };
        if !(sm.is_finite() && sp.is_finite()) {
            return Err(StereoReject::RangeEdge);
        }
        // Ambiguity: any other local maximum (away from the best peak) close to the best.
        if self.config.min_peak_margin > 0.0 {
            let s = &self.scores;
            for j in 0..s.len() {
                if j + 1 >= bi && j <= bi + 1 {
                    continue;
                }
                let left_ok = j == 0 || s.get(j - 1).is_none_or(|v| s[j] >= *v);
                let right_ok = s.get(j + 1).is_none_or(|v| s[j] >= *v);
                if s[j].is_finite() && left_ok && right_ok && s[j] > bs - self.config.min_peak_margin {
                    return Err(StereoReject::Ambiguous);
                }
            }
        }
        let d_int = dmin + bi as i64;
        // Left-right check: the right patch as the template, searched along the left row.
        let xr = x0 - d_int;
        let Some(norm_r) = load_patch(&self.right, xr, y0, h, &mut self.patch) else {
            return Err(StereoReject::LeftRight);
        };
        let mut back: Option<(i64, f64)> = None;
        for d in dmin..=dmax {
            let xl = xr + d;
            if xl + h >= w {
                break;
            }
            let s = zncc(&self.patch, norm_r, &self.left, xl, y0, h);
            if s.is_finite() && back.is_none_or(|(_, b)| s > b) {
                back = Some((d, s));
            }
        }
        match back {
            Some((d, _)) if ((d - d_int).abs() as f64) <= self.config.lr_max_diff_px => {}
            _ => return Err(StereoReject::LeftRight),
        }
        // Subpixel: the parabola through the three scores around the peak.
        let denom = sm - 2.0 * bs + sp;
        let offset = if denom < 0.0 { (0.5 * (sm - sp) / denom).clamp(-0.5, 0.5) } else { 0.0 };
        let disparity_px = d_int as f64 + offset;
        let depth_m = self.fx * baseline_m / disparity_px;
        if !(depth_m.is_finite() && depth_m > 0.0) {
            return Err(StereoReject::RangeEdge);
        }
        Ok(StereoMatch { disparity_px, depth_m, zncc: bs })
    }
}

/// Loads the `2h+1` square patch of `img` centred at (`x`, `y`) (inside the image) into
/// `out`, zero-mean; returns its L2 norm, `None` when a pixel is not finite.
fn load_patch(img: &GrayImage, x: i64, y: i64, h: i64, out: &mut [f64]) -> Option<f64> {
    let mut sum = 0.0;
    let mut k = 0;
    for dy in -h..=h {
        for dx in -h..=h {
            let v = f64::from(img.at_clamped((x + dx) as isize, (y + dy) as isize));
            if !v.is_finite() {
                return None;
            }
            if let Some(o) = out.get_mut(k) {
                *o = v;
            }
            sum += v;
            k += 1;
        }
    }
    let mean = sum / k.max(1) as f64;
    let mut sq = 0.0;
    for o in out.iter_mut() {
        *o -= mean;
        sq += *o * *o;
    }
    Some(sq.sqrt())
}

/// ZNCC of the zero-mean template `tpl` (L2 norm `norm`) with the patch of `img` at (`x`, `y`);
/// NaN where either patch is flat or a pixel is not finite.
fn zncc(tpl: &[f64], norm: f64, img: &GrayImage, x: i64, y: i64, h: i64) -> f64 {
    let (mut s, mut s2, mut st) = (0.0, 0.0, 0.0);
    let mut k = 0;
    for dy in -h..=h {
        for dx in -h..=h {
            let v = f64::from(img.at_clamped((x + dx) as isize, (y + dy) as isize));
            s += v;
            s2 += v * v;
            st += v * tpl.get(k).copied().unwrap_or(0.0);
            k += 1;
        }
    }
    let n = k as f64;
    let var = s2 - s * s / n;
    if !(var > 1e-9 && norm > 1e-9) {
        return f64::NAN;
    }
    st / (norm * var.sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::{FrontEnd, FrontEndConfig, VisionError};
    use chiro_types::Stamp;

    fn textured(w: usize, h: usize, shift: usize) -> Vec<u8> {
        let mut rgb = vec![0u8; w * h * 3];
        for y in 0..h {
            for x in 0..w {
                let u = x + shift;
                let v = ((u.wrapping_mul(2654435761) ^ (y * 40503)) >> 7 & 0xFF) as u8;
                if let Some(p) = rgb.get_mut((y * w + x) * 3..(y * w + x) * 3 + 3) {
                    p.copy_from_slice(&[v, v, v]);
                }
            }
        }
        rgb
    }

    #[test]
    fn bad_input_is_refused_with_a_typed_error() {
        let cam = PinholeCamera::new(80, 60, 100.0, 100.0, 40.0, 30.0).unwrap();
        for (cfg, field) in [
            (StereoConfig { min_disparity_px: 0, ..StereoConfig::default() }, "min_disparity_px"),
            (StereoConfig { max_disparity_px: 2, ..StereoConfig::default() }, "max_disparity_px"),
            (StereoConfig { patch_half_px: 0, ..StereoConfig::default() }, "patch_half_px"),
            (StereoConfig { min_zncc: f64::NAN, ..StereoConfig::default() }, "min_zncc"),
            (StereoConfig { lr_max_diff_px: -1.0, ..StereoConfig::default() }, "lr_max_diff_px"),
        ] {
            let e = StereoMatcher::new(cfg, &cam).unwrap_err();
            assert!(matches!(e, StereoError::Config { field: f, .. } if f == field), "{e}");
        }
        let mut m = StereoMatcher::new(StereoConfig { max_disparity_px: 20, ..StereoConfig::default() }, &cam).unwrap();
        assert_eq!(m.match_point([40.0, 30.0]), Err(StereoError::NoPair));
        let (a, b, small) = (textured(80, 60, 0), textured(80, 60, 5), textured(40, 60, 0));
        let left = ImageView::<Rgb8>::tight(80, 60, &a).unwrap();
        let right = ImageView::<Rgb8>::tight(80, 60, &b).unwrap();
        let wrong = ImageView::<Rgb8>::tight(40, 60, &small).unwrap();
        let e = m.load(&left, &wrong, 0.1).unwrap_err();
        assert!(matches!(e, StereoError::ImageSize { what: "right", width: 40, .. }), "{e}");
        let e = m.load(&wrong, &right, 0.1).unwrap_err();
        assert!(matches!(e, StereoError::ImageSize { what: "left", .. }), "{e}");
        for bl in [0.0, -0.1, f64::NAN, f64::INFINITY] {
            let e = m.load(&left, &right, bl).unwrap_err();
            assert!(matches!(e, StereoError::Baseline { .. }), "{e}");
            assert_eq!(m.match_point([40.0, 30.0]), Err(StereoError::NoPair));
        }
        // The right image is the left one shifted by 5 px: disparity 5, depth fx * b / 5.
        let cap = m.capacity();
        m.load(&left, &right, 0.1).unwrap();
        let ok = m.match_point([40.0, 30.0]).unwrap().unwrap();
        assert!((ok.disparity_px - 5.0).abs() < 0.05 && (ok.depth_m - 2.0).abs() < 0.02, "{ok:?}");
        for (px, why) in [
            ([f64::NAN, 30.0], StereoReject::NonFinite),
            ([40.0, f64::INFINITY], StereoReject::NonFinite),
            ([1.0, 30.0], StereoReject::Border),
            ([40.0, 58.6], StereoReject::Border),
            ([-1e300, 30.0], StereoReject::Border),
        ] {
            assert_eq!(m.match_point(px).unwrap(), Err(why), "{px:?}");
        }
        // Near the left edge the true disparity is outside what the image allows.
        assert!(m.match_point([6.0, 30.0]).unwrap().is_err());
        assert_eq!(m.capacity(), cap);
        // A flat pair has no texture to match.
        let flat = vec![128u8; 80 * 60 * 3];
        let fv = ImageView::<Rgb8>::tight(80, 60, &flat).unwrap();
        m.load(&fv, &fv, 0.1).unwrap();
        assert_eq!(m.match_point([40.0, 30.0]).unwrap(), Err(StereoReject::LowTexture));

        // The front end refuses a wrong right image or baseline before changing anything.
        let mut fe = FrontEnd::new(FrontEndConfig { max_features: 40, ..FrontEndConfig::default() }, cam).unwrap();
        let e = fe.process_stereo(Stamp::from_secs_f64(0.0), &left, &wrong, 0.1).unwrap_err();
        assert!(matches!(e, VisionError::ImageSize { what: "right", .. }), "{e}");
        let e = fe.process_stereo(Stamp::from_secs_f64(0.0), &left, &right, f64::NAN).unwrap_err();
        assert!(matches!(e, VisionError::Stereo { source: StereoError::Baseline { .. }, .. }), "{e}");
        assert_eq!(fe.counters().frames, 0);
        assert_eq!(fe.counters().refused_depth_size, 1);
        let out = fe.process_stereo(Stamp::from_secs_f64(0.0), &left, &right, 0.1).unwrap();
        assert!(out.stats.with_depth > 0, "{:?}", out.stats);
        for f in out.features.iter().filter_map(|f| f.depth_m) {
            assert!((f - 2.0).abs() < 0.05, "{f}");
        }
    }

    /// Ground truth: a rectified pair rendered by chiro-sim (the right view at the left
    /// camera's pose moved by the baseline along its x axis), corners from the front end's
    /// detector, the stereo depth against the renderer's true depth at those pixels.
    #[test]
    fn stereo_depth_matches_the_rendered_depth() {
        use chiro_sim::{Scenario, SimConfig, Simulation};
        use nalgebra::{Isometry3, Translation3};
        let sim_config = SimConfig {
            scenario: Scenario::TwoStoryOffice,
            width: 320,
            height: 240,
            noise_free: true,
            duration_s: 10.0,
            ..SimConfig::default()
        };
        let sim = Simulation::new(sim_config).unwrap();
        let cam = *sim.camera();
        let baseline_m = 0.12;
        let mut fe = FrontEnd::new(FrontEndConfig::default(), cam).unwrap();
        fe.set_stereo(StereoConfig::default()).unwrap();
        let cap = fe.heap_capacity();
        let w = cam.width as usize;
        let (mut rel, mut disp_err, mut features, mut valid) = (Vec::new(), Vec::new(), 0usize, 0usize);
        for (k, t) in [2.0, 3.5, 5.0, 6.5, 8.0].into_iter().enumerate() {
            let left_pose = sim.world_from_camera(t);
            let right_pose: Isometry3<f64> = left_pose * Translation3::new(baseline_m, 0.0, 0.0);
            let render = |pose: &Isometry3<f64>| {
                sim.renderer().render(&cam, pose, t, Stamp::from_secs_f64(t), k as u64, &sim.config().depth, true, 0)
            };
            let (lf, rf) = (render(&left_pose), render(&right_pose));
            let (lv, rv) = (lf.rgb_view().unwrap(), rf.rgb_view().unwrap());
            let out = fe.process_stereo(Stamp::from_secs_f64(t), &lv, &rv, baseline_m).unwrap().clone();
            assert_eq!(fe.heap_capacity(), cap);
            let mut m = StereoMatcher::new(StereoConfig::default(), &cam).unwrap();
            m.load(&lv, &rv, baseline_m).unwrap();
            let mut why = std::collections::BTreeMap::new();
            for f in &out.features {
                *why.entry(format!("{:?}", m.match_point(f.px).unwrap().err())).or_insert(0) += 1;
            }
            println!("frame {k}: {} features, {why:?}", out.features.len());
            for f in &out.features {
                let (x, y) = (f.px[0].round() as usize, f.px[1].round() as usize);
                let z = f64::from(lf.depth_true_m.get(y * w + x).copied().unwrap_or(f32::NAN));
                if !(z.is_finite() && z > 0.2 && z < 10.0) {
                    continue;
                }
                features += 1;
                // The error only off depth edges: a corner on an occlusion boundary has no single
                // true depth (its patch mixes foreground and background).
                let smooth = (y.saturating_sub(2)..=y + 2).all(|yy| {
                    (x.saturating_sub(2)..=x + 2).all(|xx| {
                        lf.depth_true_m.get(yy * w + xx).is_some_and(|v| (f64::from(*v) - z).abs() < 0.05 * z)
                    })
                });
                if let Some(d) = f.depth_m {
                    valid += 1;
                    if !smooth {
                        continue;
                    }
                    rel.push((d - z).abs() / z);
                    disp_err.push((cam.fx * baseline_m / d - cam.fx * baseline_m / z).abs());
                }
            }
        }
        rel.sort_by(f64::total_cmp);
        let median = rel.get(rel.len() / 2).copied().unwrap_or(f64::INFINITY);
        let p90 = rel.get(rel.len() * 9 / 10).copied().unwrap_or(f64::INFINITY);
        disp_err.sort_by(f64::total_cmp);
        let disp_median = disp_err.get(disp_err.len() / 2).copied().unwrap_or(f64::INFINITY);
        println!("fx {} px, disparity error median {disp_median:.3} px", cam.fx);
        let fraction = valid as f64 / features.max(1) as f64;
        println!(
            "stereo vs rendered depth: {valid}/{features} valid ({fraction:.3}); {} off depth edges: relative error median {median:.4}, p90 {p90:.4}",
            rel.len()
        );
        // Measured: 0.72 valid; off depth edges median 2.0 %, p90 7.2 % (median 0.15 px of
        // disparity) at fx 160 px, 0.12 m.
        assert!(features > 100, "{features}");
        assert!(fraction > 0.5, "{fraction}");
        assert!(rel.len() > 40, "{}", rel.len());
        assert!(median < 0.05, "{median}");
        assert!(p90 < 0.2, "{p90}");
        assert!(disp_median < 0.35, "{disp_median}");
    }
}
