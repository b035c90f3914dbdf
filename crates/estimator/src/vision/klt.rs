//! Pyramidal Lucas–Kanade tracking of single points (Bouguet's scheme, as OpenCV's
//! `calcOpticalFlowPyrLK`): translation only, the template's gradient held fixed (the
//! inverse-compositional form for a pure translation, so the Hessian is built once per level),
//! bilinear sampling, coarse to fine.
//!
//! The inner loops run over flat f32 patches with [`LANES`] independent partial sums, so they
//! compile to packed SSE2 / NEON arithmetic without target-specific flags (a float sum in one
//! accumulator is a dependency chain the compiler may not reorder). All scratch lives in a
//! [`KltScratch`] that the caller reuses, so a call neither allocates nor clears memory.

use super::pyramid::{GrayImage, PaddedImage, Pyramid};

/// Largest half window the stack scratch holds (a 31×31 window).
pub const MAX_HALF_WINDOW: usize = 15;
const MAX_SIDE: usize = 2 * MAX_HALF_WINDOW + 1;
const MAX_SAMPLES: usize = MAX_SIDE * MAX_SIDE;
const MAX_RIM_SAMPLES: usize = (MAX_SIDE + 2) * (MAX_SIDE + 2);
/// Update size that ends a coarse level (above 0), in that level's pixels, when
/// [`KltParams::epsilon_px`] is smaller: a coarse estimate only seeds the next finer level,
/// which converges from it anyway, so polishing it to the final precision costs iterations
/// (about one per level) and gains nothing. Level 0 always stops at `epsilon_px`.
pub const COARSE_LEVEL_EPSILON_PX: f32 = 0.05;
/// Independent partial sums in the reductions (two SSE2 / NEON registers of f32).
const LANES: usize = 8;

/// Parameters of one tracking call.
#[derive(Debug, Clone, Copy)]
pub struct KltParams {
    /// Half window, px (the window is `2h+1` square).
    pub half_window: usize,
    /// Most Gauss–Newton iterations per level.
    pub max_iterations: usize,
    /// Stop a level once the update is below this, px.
    pub epsilon_px: f32,
    /// Lose the point when the template's smaller structure-tensor eigenvalue, per window
    /// pixel and in grey levels² per px², falls below this (a textureless window).
    pub min_eigen: f32,
}

/// Why a point could not be tracked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KltFailure {
    /// The template has too little texture (see [`KltParams::min_eigen`]).
    Textureless,
    /// The estimate left the image or became non-finite.
    OutOfImage,
}

/// Reusable scratch of the tracking calls (about 20 KB: the template with its rim, its two
/// gradients and the current patch at the largest window). One per thread; its contents
/// between calls do not matter.
#[derive(Debug, Clone)]
pub struct KltScratch {
    rim: [f32; MAX_RIM_SAMPLES],
    tpl: [f32; MAX_SAMPLES],
    gx: [f32; MAX_SAMPLES],
    gy: [f32; MAX_SAMPLES],
    cur: [f32; MAX_SAMPLES],
}

impl Default for KltScratch {
    fn default() -> Self {
        KltScratch {
            rim: [0.0; MAX_RIM_SAMPLES],
            tpl: [0.0; MAX_SAMPLES],
            gx: [0.0; MAX_SAMPLES],
            gy: [0.0; MAX_SAMPLES],
            cur: [0.0; MAX_SAMPLES],
        }
    }
}

/// A pyramid level as the sampler sees it: pixels at `(y + pad) · stride + x + pad`.
#[derive(Clone, Copy)]
struct Plane<'a> {
    data: &'a [f32],
    stride: usize,
    pad: usize,
    width: usize,
    height: usize,
}

impl<'a> Plane<'a> {
    fn gray(img: &'a GrayImage) -> Self {
        Plane { data: img.data(), stride: img.width(), pad: 0, width: img.width(), height: img.height() }
    }
    fn padded(img: &'a PaddedImage) -> Self {
        Plane { data: img.data(), stride: img.stride(), pad: img.pad(), width: img.width(), height: img.height() }
    }
    /// Level `i` of `p`: its padded copy where there is one.
    fn of(p: &'a Pyramid, i: usize) -> Option<Self> {
        p.padded(i).map(Plane::padded).or_else(|| p.level(i).map(Plane::gray))
    }
    /// The pixel at integer image coordinates, clamped to the image (edge replication).
    #[inline]
    fn at_clamped(&self, x: isize, y: isize) -> f32 {
        let xi = x.clamp(0, self.width as isize - 1) as usize + self.pad;
        let yi = y.clamp(0, self.height as isize - 1) as usize + self.pad;
        self.data.get(yi * self.stride + xi).copied().unwrap_or(0.0)
    }
}

/// Samples a `side`×`side` patch centred on (x, y) into `out` (row-major), bilinear with
/// edge replication. The bilinear weights are shared by the whole patch (same subpixel
/// offset), so the inner loop is four loads and multiply-adds; a patch that reaches past the
/// plane's border (rare: the coarse levels are padded) is sampled pixel by pixel, clamped.
#[inline]
fn sample_patch(img: Plane<'_>, x: f32, y: f32, half: usize, out: &mut [f32]) {
    let side = 2 * half + 1;
    let x0 = x.floor();
    let y0 = y.floor();
    let (ax, ay) = (x - x0, y - y0);
    let (w00, w10, w01, w11) = ((1.0 - ax) * (1.0 - ay), ax * (1.0 - ay), (1.0 - ax) * ay, ax * ay);
    let left = x0 as isize - half as isize;
    let top = y0 as isize - half as isize;
    let pad = img.pad as isize;
    let (w, h) = (img.width as isize, img.height as isize);
    let inside = left >= -pad && top >= -pad && left + (side as isize) < w + pad && top + (side as isize) < h + pad;
    if inside {
        let stride = img.stride;
        for (r, dst) in out.chunks_exact_mut(side).take(side).enumerate() {
            let base = (top + pad) as usize * stride + r * stride + (left + pad) as usize;
            let (Some(row0), Some(row1)) =
                (img.data.get(base..base + side + 1), img.data.get(base + stride..base + stride + side + 1))
            else {
                return;
            };
            let pairs0 = row0.iter().zip(&row0[1..]);
            let pairs1 = row1.iter().zip(&row1[1..]);
            for (o, ((a, b), (c, d))) in dst.iter_mut().zip(pairs0.zip(pairs1)) {
                *o = w00 * a + w10 * b + w01 * c + w11 * d;
            }
        }
    } else {
        for r in 0..side {
            for c in 0..side {
                let xi = left + c as isize;
                let yi = top + r as isize;
                if let Some(o) = out.get_mut(r * side + c) {
                    *o = w00 * img.at_clamped(xi, yi)
                        + w10 * img.at_clamped(xi + 1, yi)
                        + w01 * img.at_clamped(xi, yi + 1)
                        + w11 * img.at_clamped(xi + 1, yi + 1);
                }
            }
        }
    }
}

/// Adds up the lanes of a partial-sum vector in a fixed order.
#[inline]
fn lane_sum(v: &[f32; LANES]) -> f32 {
    ((v[0] + v[4]) + (v[1] + v[5])) + ((v[2] + v[6]) + (v[3] + v[7]))
}

/// The patch (`tpl`), its central-difference gradients and their structure tensor
/// (`Σgx², Σgx·gy, Σgy²`) and the patch sum, from a patch with a one-pixel rim (`rim`,
/// `(side+2)²`).
fn template_from_rim(
    rim: &[f32],
    side: usize,
    tpl: &mut [f32],
    gx: &mut [f32],
    gy: &mut [f32],
) -> (f32, f32, f32, f32) {
    let gside = side + 2;
    let rows = tpl.chunks_exact_mut(side).zip(gx.chunks_exact_mut(side)).zip(gy.chunks_exact_mut(side));
    for (r, ((t, dx), dy)) in rows.take(side).enumerate() {
        let (Some(up), Some(mid), Some(down)) = (
            rim.get(r * gside + 1..r * gside + 1 + side),
            rim.get((r + 1) * gside..(r + 2) * gside),
            rim.get((r + 2) * gside + 1..(r + 2) * gside + 1 + side),
        ) else {
            return (0.0, 0.0, 0.0, 0.0);
        };
        let horizontal = mid.iter().zip(&mid[1..]).zip(&mid[2..]);
        for ((((t, dx), dy), ((l, c), rr)), (u, d)) in
            t.iter_mut().zip(dx.iter_mut()).zip(dy.iter_mut()).zip(horizontal).zip(up.iter().zip(down))
        {
            *t = *c;
            *dx = 0.5 * (rr - l);
            *dy = 0.5 * (d - u);
        }
    }
    let n = side * side;
    let (mut axx, mut axy, mut ayy, mut asum) = ([0.0f32; LANES], [0.0f32; LANES], [0.0f32; LANES], [0.0f32; LANES]);
    let chunks = gx[..n].chunks_exact(LANES).zip(gy[..n].chunks_exact(LANES)).zip(tpl[..n].chunks_exact(LANES));
    for ((x, y), t) in chunks {
        for k in 0..LANES {
            axx[k] += x[k] * x[k];
            axy[k] += x[k] * y[k];
            ayy[k] += y[k] * y[k];
            asum[k] += t[k];
        }
    }
    let tail = n - n % LANES;
    let (mut hxx, mut hxy, mut hyy, mut sum) = (lane_sum(&axx), lane_sum(&axy), lane_sum(&ayy), lane_sum(&asum));
    for ((x, y), t) in gx[tail..n].iter().zip(&gy[tail..n]).zip(&tpl[tail..n]) {
        hxx += x * x;
        hxy += x * y;
        hyy += y * y;
        sum += t;
    }
    (hxx, hxy, hyy, sum)
}

/// `(Σ gx·e, Σ gy·e, Σ e²)` with `e = cur − tpl − offset`, over equal-length patches.
#[inline]
fn residual_products(cur: &[f32], tpl: &[f32], gx: &[f32], gy: &[f32], offset: f32) -> (f32, f32, f32) {
    let n = cur.len().min(tpl.len()).min(gx.len()).min(gy.len());
    let (cur, tpl, gx, gy) = (&cur[..n], &tpl[..n], &gx[..n], &gy[..n]);
    let (mut ax, mut ay, mut ae) = ([0.0f32; LANES], [0.0f32; LANES], [0.0f32; LANES]);
    let chunks =
        cur.chunks_exact(LANES).zip(tpl.chunks_exact(LANES)).zip(gx.chunks_exact(LANES).zip(gy.chunks_exact(LANES)));
    for ((c, t), (x, y)) in chunks {
        for k in 0..LANES {
            let e = c[k] - t[k] - offset;
            ax[k] += x[k] * e;
            ay[k] += y[k] * e;
            ae[k] += e * e;
        }
    }
    let tail = n - n % LANES;
    let (mut bx, mut by, mut ss) = (lane_sum(&ax), lane_sum(&ay), lane_sum(&ae));
    for (((c, t), x), y) in cur[tail..].iter().zip(&tpl[tail..]).zip(&gx[tail..]).zip(&gy[tail..]) {
        let e = c - t - offset;
        bx += x * e;
        by += y * e;
        ss += e * e;
    }
    (bx, by, ss)
}

/// The sum of a patch.
#[inline]
fn patch_sum(v: &[f32]) -> f32 {
    let mut acc = [0.0f32; LANES];
    let chunks = v.chunks_exact(LANES);
    let tail = chunks.remainder();
    for c in chunks {
        for k in 0..LANES {
            acc[k] += c[k];
        }
    }
    lane_sum(&acc) + tail.iter().sum::<f32>()
}

/// The smaller eigenvalue per pixel of the structure tensor `[hxx hxy; hxy hyy]` over `n`.
#[inline]
fn min_eigen_per_px(hxx: f32, hxy: f32, hyy: f32, n: usize) -> f32 {
    let tr = 0.5 * (hxx + hyy);
    (tr - (0.25 * (hxx - hyy) * (hxx - hyy) + hxy * hxy).sqrt()) / n as f32
}

/// Tracks one point from `from` (at `p0`, level-0 pixels) into `to`, starting at `guess`.
/// Returns the level-0 position in `to`. Uses a scratch of its own (on the stack); see
/// [`track_point_with`] to reuse one.
pub fn track_point(
    from: &Pyramid,
    to: &Pyramid,
    p0: [f32; 2],
    guess: [f32; 2],
    params: &KltParams,
) -> Result<[f32; 2], KltFailure> {
    track_point_with(&mut KltScratch::default(), from, to, p0, guess, params)
}

/// [`track_point`] with the caller's scratch (no allocation, no clearing).
pub fn track_point_with(
    scratch: &mut KltScratch,
    from: &Pyramid,
    to: &Pyramid,
    p0: [f32; 2],
    guess: [f32; 2],
    params: &KltParams,
) -> Result<[f32; 2], KltFailure> {
    track_point_levels_with(scratch, from, to, p0, guess, params, usize::MAX)
}

/// [`track_point_with`] over the finest `max_levels` levels of the pyramids only (at least one):
/// for a `guess` that is already close, such as the backward track of the forward–backward
/// check, which starts at the point the forward track came from (VINS-Fusion's reverse check
/// uses two levels, `maxLevel` 1, with the initial flow). `usize::MAX` uses every level.
pub fn track_point_levels_with(
    scratch: &mut KltScratch,
    from: &Pyramid,
    to: &Pyramid,
    p0: [f32; 2],
    guess: [f32; 2],
    params: &KltParams,
    max_levels: usize,
) -> Result<[f32; 2], KltFailure> {
    let half = params.half_window.clamp(1, MAX_HALF_WINDOW);
    let side = 2 * half + 1;
    let n = side * side;
    let gside = side + 2;
    let KltScratch { rim, tpl, gx, gy, cur } = scratch;
    let (tpl, gx, gy, cur) = (&mut tpl[..n], &mut gx[..n], &mut gy[..n], &mut cur[..n]);
    let levels = from.len().min(to.len()).min(max_levels.max(1));
    let mut g = [0.0f32; 2]; // guess offset carried down the pyramid, at the current level
    let top_scale = (1u32 << (levels.saturating_sub(1))) as f32;
    // The initial guess as a displacement from p0, at the coarsest level.
    let mut d_guess = [(guess[0] - p0[0]) / top_scale, (guess[1] - p0[1]) / top_scale];
    for level in (0..levels).rev() {
        let eps = if level > 0 { params.epsilon_px.max(COARSE_LEVEL_EPSILON_PX) } else { params.epsilon_px };
        let eps_sq = eps * eps;
        let (Some(img_from), Some(img_to)) = (Plane::of(from, level), Plane::of(to, level)) else {
            return Err(KltFailure::OutOfImage);
        };
        let scale = (1u32 << level) as f32;
        let px = p0[0] / scale;
        let py = p0[1] / scale;
        sample_patch(img_from, px, py, half + 1, &mut rim[..gside * gside]);
        let (hxx, hxy, hyy, _) = template_from_rim(&rim[..gside * gside], side, tpl, gx, gy);
        let min_eig = min_eigen_per_px(hxx, hxy, hyy, n);
        let det = hxx * hyy - hxy * hxy;
        if min_eig.is_nan() || min_eig < params.min_eigen || det.abs() < f32::EPSILON {
            return Err(KltFailure::Textureless);
        }
        let inv_det = 1.0 / det;
        let mut d = d_guess;
        for _ in 0..params.max_iterations {
            let qx = px + d[0];
            let qy = py + d[1];
            if !qx.is_finite() || !qy.is_finite() {
                return Err(KltFailure::OutOfImage);
            }
            sample_patch(img_to, qx, qy, half, cur);
            let (bx, by, _) = residual_products(cur, tpl, gx, gy, 0.0);
            let sx = -(hyy * bx - hxy * by) * inv_det;
            let sy = -(hxx * by - hxy * bx) * inv_det;
            d[0] += sx;
            d[1] += sy;
            if sx * sx + sy * sy < eps_sq {
                break;
            }
        }
        g = d;
        if level > 0 {
            d_guess = [2.0 * d[0], 2.0 * d[1]];
        }
    }
    let out = [p0[0] + g[0], p0[1] + g[1]];
    let Some(base) = to.level(0) else { return Err(KltFailure::OutOfImage) };
    let inside = |v: f32, size: usize| v.is_finite() && v >= 0.0 && v <= size as f32 - 1.0;
    if inside(out[0], base.width()) && inside(out[1], base.height()) { Ok(out) } else { Err(KltFailure::OutOfImage) }
}

/// Floats one stored template takes for a half window `half`: the patch, its two gradients
/// and the three distinct entries of its Hessian, plus the patch mean.
pub fn template_len(half: usize) -> usize {
    let side = 2 * half.clamp(1, MAX_HALF_WINDOW) + 1;
    3 * side * side + 4
}

/// Stores into `out` (length [`template_len`]) the level-0 template of the point `p` of
/// `img`: the bilinear patch, its central-difference gradients, the Hessian of the
/// translation (inverse-compositional) problem and the patch mean. `false` when the window is
/// textureless (see [`KltParams::min_eigen`]) or `out` is too short.
pub fn store_template(img: &GrayImage, p: [f32; 2], params: &KltParams, out: &mut [f32]) -> bool {
    let half = params.half_window.clamp(1, MAX_HALF_WINDOW);
    let side = 2 * half + 1;
    let n = side * side;
    let gside = side + 2;
    if out.len() < template_len(half) {
        return false;
    }
    let mut rim = [0.0f32; MAX_RIM_SAMPLES];
    sample_patch(Plane::gray(img), p[0], p[1], half + 1, &mut rim[..gside * gside]);
    let (tpl, rest) = out.split_at_mut(n);
    let (gx, rest) = rest.split_at_mut(n);
    let (gy, h) = rest.split_at_mut(n);
    let (hxx, hxy, hyy, sum) = template_from_rim(&rim[..gside * gside], side, tpl, gx, gy);
    let min_eig = min_eigen_per_px(hxx, hxy, hyy, n);
    let det = hxx * hyy - hxy * hxy;
    if min_eig.is_nan() || min_eig < params.min_eigen || det.abs() < f32::EPSILON {
        return false;
    }
    if let [a, b, c, m] = h {
        (*a, *b, *c, *m) = (hxx, hxy, hyy, sum / n as f32);
    }
    true
}

/// Refines, at full resolution, the position of a stored template (from [`store_template`],
/// taken when the feature was detected) in `img`, starting at `guess` (the frame-to-frame
/// estimate). Tracking against the first template instead of the previous frame keeps the
/// per-frame errors from adding up along the track. The mean brightness difference of the two
/// patches is removed (an exposure change). Returns the position and the RMS photometric
/// residual, grey levels. Uses a scratch of its own; see [`refine_with_template_with`].
pub fn refine_with_template(
    img: &GrayImage,
    template: &[f32],
    guess: [f32; 2],
    params: &KltParams,
) -> Result<([f32; 2], f32), KltFailure> {
    refine_with_template_with(&mut KltScratch::default(), img, template, guess, params)
}

/// [`refine_with_template`] with the caller's scratch (no allocation, no clearing).
pub fn refine_with_template_with(
    scratch: &mut KltScratch,
    img: &GrayImage,
    template: &[f32],
    guess: [f32; 2],
    params: &KltParams,
) -> Result<([f32; 2], f32), KltFailure> {
    let half = params.half_window.clamp(1, MAX_HALF_WINDOW);
    let side = 2 * half + 1;
    let n = side * side;
    let (Some(tpl), Some(gx), Some(gy), Some(&[hxx, hxy, hyy, mean_t])) =
        (template.get(..n), template.get(n..2 * n), template.get(2 * n..3 * n), template.get(3 * n..3 * n + 4))
    else {
        return Err(KltFailure::Textureless);
    };
    let det = hxx * hyy - hxy * hxy;
    if det.is_nan() || det.abs() < f32::EPSILON {
        return Err(KltFailure::Textureless);
    }
    let inv_det = 1.0 / det;
    let cur = &mut scratch.cur[..n];
    let mut q = guess;
    let mut rms = 0.0f32;
    let eps_sq = params.epsilon_px * params.epsilon_px;
    for it in 0..params.max_iterations.max(1) {
        if !q[0].is_finite() || !q[1].is_finite() {
            return Err(KltFailure::OutOfImage);
        }
        sample_patch(Plane::gray(img), q[0], q[1], half, cur);
        let mean_c = patch_sum(cur) / n as f32;
        let (bx, by, ss) = residual_products(cur, tpl, gx, gy, mean_c - mean_t);
        rms = (ss / n as f32).sqrt();
        let sx = -(hyy * bx - hxy * by) * inv_det;
        let sy = -(hxx * by - hxy * bx) * inv_det;
        q[0] += sx;
        q[1] += sy;
        if sx * sx + sy * sy < eps_sq || it + 1 == params.max_iterations {
            break;
        }
    }
    let inside = |v: f32, size: usize| v.is_finite() && v >= 0.0 && v <= size as f32 - 1.0;
    if inside(q[0], img.width()) && inside(q[1], img.height()) { Ok((q, rms)) } else { Err(KltFailure::OutOfImage) }
}
