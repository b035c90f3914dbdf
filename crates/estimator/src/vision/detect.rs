//! Shi–Tomasi corners (the smaller eigenvalue of the structure tensor) spread over the image:
//! at most one new corner per grid cell, none in a cell that already holds a track, none
//! closer than a minimum distance to any track, strongest first.
//!
//! Only the free cells are scored (after the first frame most cells hold a track): each one
//! with a rim for the box sums and the non-maximum suppression, in a small buffer whose rows
//! are summed with plain slice arithmetic (packed SSE2 / NEON). A pixel's score is the same
//! float whichever cell computes it, so overlapping rims agree.

use super::pyramid::GrayImage;

/// A candidate corner: level-0 pixel and its score.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Corner {
    /// Column, px.
    pub x: f32,
    /// Row, px.
    pub y: f32,
    /// Smaller structure-tensor eigenvalue (mean over the window, grey levels² per px²).
    pub score: f32,
    /// Grid cell index (row-major), the deterministic tie-break.
    pub cell: u32,
}

/// Reusable buffers for the score map.
#[derive(Debug, Clone, Default)]
pub struct Detector {
    width: usize,
    height: usize,
    cell_px: usize,
    cols: usize,
    rows: usize,
    /// Gradient products of one cell with its rim, `patch_side²` each.
    ixx: Vec<f32>,
    ixy: Vec<f32>,
    iyy: Vec<f32>,
    /// Vertical box sums of one row of a cell's products (three channels).
    row_sums: Vec<f32>,
    /// Full box sums of one row (three channels).
    box_sums: Vec<f32>,
    /// Full-image score map; valid only in the free cells scored this frame and their rims.
    score: Vec<f32>,
    /// Per cell: whether a track occupies it.
    occupied: Vec<bool>,
    /// Candidates (one per free cell at most).
    candidates: Vec<Corner>,
}

/// Half size of the box over which the structure tensor is summed (a 5×5 box).
const BOX_HALF: usize = 2;

/// Side of the product buffer of one cell: the cell, the one-pixel suppression rim and the
/// box rim on both sides.
fn patch_side(cell_px: usize) -> usize {
    cell_px + 2 + 2 * BOX_HALF
}

impl Detector {
    /// Buffers for a `width`×`height` image and grid cells of `cell_px`.
    pub fn new(width: usize, height: usize, cell_px: usize) -> Self {
        let cell_px = cell_px.max(4);
        let cols = width.div_ceil(cell_px);
        let rows = height.div_ceil(cell_px);
        let n = width * height;
        let patch = patch_side(cell_px);
        Detector {
            width,
            height,
            cell_px,
            cols,
            rows,
            ixx: vec![0.0; patch * patch],
            ixy: vec![0.0; patch * patch],
            iyy: vec![0.0; patch * patch],
            row_sums: vec![0.0; 3 * patch],
            box_sums: vec![0.0; 3 * patch],
            score: vec![0.0; n],
            occupied: vec![false; cols * rows],
            candidates: Vec::with_capacity(cols * rows),
        }
    }

    /// Number of grid cells (columns, rows).
    pub fn grid(&self) -> (usize, usize) {
        (self.cols, self.rows)
    }

    /// The grid cell of a pixel, `None` outside the image.
    pub fn cell_of(&self, x: f32, y: f32) -> Option<usize> {
        if !(x >= 0.0 && y >= 0.0) {
            return None;
        }
        let (cx, cy) = (x as usize / self.cell_px, y as usize / self.cell_px);
        (cx < self.cols && cy < self.rows).then_some(cy * self.cols + cx)
    }

    /// Heap capacity of the buffers (for the allocation-free checks).
    pub fn capacity(&self) -> usize {
        self.ixx.capacity()
            + self.ixy.capacity()
            + self.iyy.capacity()
            + self.row_sums.capacity()
            + self.box_sums.capacity()
            + self.score.capacity()
            + self.occupied.capacity()
            + self.candidates.capacity()
    }

    /// Scores the pixels `x0..x1` × `y0..y1` of `img` into the score map (the box of every
    /// pixel inside the image: `BOX_HALF ≤ x0`, `x1 + BOX_HALF ≤ width`, same for y) and
    /// returns their best score. Gradients are central differences with edge replication.
    fn score_rect(&mut self, img: &GrayImage, x0: usize, x1: usize, y0: usize, y1: usize) -> f32 {
        let (w, h) = (self.width, self.height);
        let d = img.data();
        let (pw, ph) = (x1 - x0 + 2 * BOX_HALF, y1 - y0 + 2 * BOX_HALF);
        if d.len() != w * h || x1 <= x0 || y1 <= y0 || pw * ph > self.ixx.len() || x1 + BOX_HALF > w {
            return 0.0;
        }
        let (px0, py0) = (x0 - BOX_HALF, y0 - BOX_HALF);
        // Gradient products over the rect and its box rim.
        for r in 0..ph {
            let y = py0 + r;
            let ym = y.saturating_sub(1);
            let yp = (y + 1).min(h - 1);
            let (row, above, below) = (&d[y * w..(y + 1) * w], &d[ym * w..(ym + 1) * w], &d[yp * w..(yp + 1) * w]);
            let xx = &mut self.ixx[r * pw..(r + 1) * pw];
            let xy = &mut self.ixy[r * pw..(r + 1) * pw];
            let yy = &mut self.iyy[r * pw..(r + 1) * pw];
            // Interior columns without clamping; the image's first and last columns replicate.
            let lo = usize::from(px0 == 0);
            let hi = pw - usize::from(px0 + pw == w);
            let left = &row[px0 + lo - 1..px0 + hi - 1];
            let right = &row[px0 + lo + 1..px0 + hi + 1];
            let up = &above[px0 + lo..px0 + hi];
            let down = &below[px0 + lo..px0 + hi];
            let outs = xx[lo..hi].iter_mut().zip(xy[lo..hi].iter_mut()).zip(yy[lo..hi].iter_mut());
            for (((a, b), c), ((l, rr), (u, dd))) in outs.zip(left.iter().zip(right).zip(up.iter().zip(down))) {
                let dx = 0.5 * (rr - l);
                let dy = 0.5 * (dd - u);
                *a = dx * dx;
                *b = dx * dy;
                *c = dy * dy;
            }
            for c in (0..lo).chain(hi..pw) {
                let x = px0 + c;
                let dx = 0.5 * (row[(x + 1).min(w - 1)] - row[x.saturating_sub(1)]);
                let dy = 0.5 * (below[x] - above[x]);
                xx[c] = dx * dx;
                xy[c] = dx * dy;
                yy[c] = dy * dy;
            }
        }
        let norm = 1.0 / ((2 * BOX_HALF + 1) * (2 * BOX_HALF + 1)) as f32;
        let mut best = 0.0f32;
        for (r, y) in (y0..y1).enumerate() {
            // Vertical box sums of the three channels, rows r..r+2·BOX_HALF of the products.
            let (sxx, rest) = self.row_sums.split_at_mut(pw);
            let (sxy, syy) = rest.split_at_mut(pw);
            let syy = &mut syy[..pw];
            for (sum, src) in [(&mut *sxx, &self.ixx), (&mut *sxy, &self.ixy), (&mut *syy, &self.iyy)] {
                vsum5(&src[r * pw..(r + 2 * BOX_HALF + 1) * pw], pw, sum);
            }
            // Horizontal box sums and the smaller eigenvalue.
            let m = x1 - x0;
            let (hxx, rest) = self.box_sums.split_at_mut(m);
            let (hxy, rest) = rest.split_at_mut(m);
            let hyy = &mut rest[..m];
            for (dst, src) in [(&mut *hxx, &*sxx), (&mut *hxy, &*sxy), (&mut *hyy, &*syy)] {
                hsum5(src, dst);
            }
            let out = &mut self.score[y * w + x0..y * w + x1];
            for (o, ((a, b), c)) in out.iter_mut().zip(hxx.iter().zip(&*hxy).zip(&*hyy)) {
                let tr = 0.5 * (a + c);
                let disc = (0.25 * (a - c) * (a - c) + b * b).sqrt();
                *o = (tr - disc) * norm;
            }
            best = best.max(lane_max(out));
        }
        best
    }

    /// Detects new corners in `img` given the `existing` tracks (level-0 pixels): at most one
    /// per free cell, at least `min_distance_px` from every existing and accepted corner, the
    /// score above `max(quality_level × best score, min_score)`, at most `max_new` of them,
    /// strongest first. `border_px` keeps corners away from the image edge. Results are
    /// appended to `out`. No allocation once `out` has the capacity.
    #[allow(clippy::too_many_arguments)]
    pub fn detect(
        &mut self,
        img: &GrayImage,
        existing: &[[f32; 2]],
        max_new: usize,
        min_distance_px: f32,
        quality_level: f32,
        min_score: f32,
        border_px: usize,
        out: &mut Vec<Corner>,
    ) {
        if max_new == 0 || img.width() != self.width || img.height() != self.height {
            return;
        }
        self.occupied.iter_mut().for_each(|o| *o = false);
        for p in existing {
            if let Some(o) = self.cell_of(p[0], p[1]).and_then(|c| self.occupied.get_mut(c)) {
                *o = true;
            }
        }
        if self.occupied.iter().all(|o| *o) {
            return;
        }
        let (w, h) = (self.width, self.height);
        let border = border_px.max(BOX_HALF + 1);
        if w <= 2 * border || h <= 2 * border || img.data().len() != w * h {
            return;
        }
        // Score every free cell's candidate pixels and their one-pixel rim (for the
        // non-maximum suppression); the best over them sets the relative threshold (as
        // OpenCV's `goodFeaturesToTrack` takes the best inside its mask).
        let mut best = 0.0f32;
        for cy in 0..self.rows {
            for cx in 0..self.cols {
                if self.occupied.get(cy * self.cols + cx).copied().unwrap_or(true) {
                    continue;
                }
                let x0 = (cx * self.cell_px).max(border) - 1;
                let x1 = ((cx + 1) * self.cell_px).min(w - border) + 1;
                let y0 = (cy * self.cell_px).max(border) - 1;
                let y1 = ((cy + 1) * self.cell_px).min(h - border) + 1;
                if x0 + 2 < x1 && y0 + 2 < y1 {
                    best = best.max(self.score_rect(img, x0, x1, y0, y1));
                }
            }
        }
        let threshold = (quality_level * best).max(min_score);
        self.candidates.clear();
        for cy in 0..self.rows {
            for cx in 0..self.cols {
                let cell = cy * self.cols + cx;
                if self.occupied.get(cell).copied().unwrap_or(true) {
                    continue;
                }
                let x0 = (cx * self.cell_px).max(border);
                let x1 = ((cx + 1) * self.cell_px).min(w - border);
                let y0 = (cy * self.cell_px).max(border);
                let y1 = ((cy + 1) * self.cell_px).min(h - border);
                let mut top: Option<Corner> = None;
                for y in y0..y1 {
                    let row = &self.score[y * w..(y + 1) * w];
                    // A row whose best score does not beat the bar has no candidate: skip it
                    // (the same corner as scanning it; most rows of a cell are skipped).
                    let bar = top.map_or(threshold, |t| t.score.max(threshold));
                    if row.get(x0..x1).is_none_or(|r| lane_max(r) <= bar) {
                        continue;
                    }
                    for (x, &s) in row.iter().enumerate().take(x1).skip(x0) {
                        // A local maximum in its 3×3 neighbourhood (non-maximum suppression).
                        if s > threshold && top.is_none_or(|t| s > t.score) && is_local_max(&self.score, w, x, y) {
                            top = Some(Corner { x: x as f32, y: y as f32, score: s, cell: cell as u32 });
                        }
                    }
                }
                if let Some(t) = top {
                    self.candidates.push(t);
                }
            }
        }
        self.candidates.sort_unstable_by(|a, b| b.score.total_cmp(&a.score).then(a.cell.cmp(&b.cell)));
        let d2 = min_distance_px * min_distance_px;
        let first_new = out.len();
        for c in &self.candidates {
            if out.len() - first_new >= max_new {
                break;
            }
            let far = |p: [f32; 2]| (p[0] - c.x) * (p[0] - c.x) + (p[1] - c.y) * (p[1] - c.y) >= d2;
            if existing.iter().all(|p| far(*p)) && out[first_new..].iter().all(|q| far([q.x, q.y])) {
                out.push(*c);
            }
        }
    }
}

/// The largest value of `v` (NaN ignored; `f32::MIN` for an empty or all-NaN slice), in 8
/// independent lanes so that it compiles to packed max instructions.
#[inline]
fn lane_max(v: &[f32]) -> f32 {
    let mut m = [f32::MIN; 8];
    let chunks = v.chunks_exact(8);
    let tail = chunks.remainder();
    for c in chunks {
        for (mk, &x) in m.iter_mut().zip(c) {
            if x > *mk {
                *mk = x;
            }
        }
    }
    let mut best = tail.iter().fold(f32::MIN, |a, &x| if x > a { x } else { a });
    for x in m {
        if x > best {
            best = x;
        }
    }
    best
}

fn is_local_max(score: &[f32], w: usize, x: usize, y: usize) -> bool {
    let s = score[y * w + x];
    for dy in [-1isize, 0, 1] {
        for dx in [-1isize, 0, 1] {
            if dx == 0 && dy == 0 {
                continue;
            }
            let i = (y as isize + dy) as usize * w + (x as isize + dx) as usize;
            if score.get(i).is_some_and(|n| *n > s) {
                return false;
            }
        }
    }
    true
}

/// `dst[c] = rows[0][c] + … + rows[2·BOX_HALF][c]` over the `2·BOX_HALF + 1` rows of `rows`
/// (row stride `pw`), summed in that order (the same floats as adding the rows one by one), in
/// one pass over the columns.
#[inline]
fn vsum5(rows: &[f32], pw: usize, dst: &mut [f32]) {
    const _: () = assert!(BOX_HALF == 2, "vsum5 is written for a 5-tap box");
    let (Some(r0), Some(r1), Some(r2), Some(r3), Some(r4)) = (
        rows.get(..pw),
        rows.get(pw..2 * pw),
        rows.get(2 * pw..3 * pw),
        rows.get(3 * pw..4 * pw),
        rows.get(4 * pw..5 * pw),
    ) else {
        return;
    };
    let taps = r0.iter().zip(r1).zip(r2).zip(r3).zip(r4);
    for (o, ((((a, b), c), d), e)) in dst.iter_mut().zip(taps) {
        *o = (((a + b) + c) + d) + e;
    }
}

/// `dst[c] = src[c] + … + src[c + 2·BOX_HALF]` (a 5-tap box along the row), for every `c` of
/// `dst` (`src` is `2·BOX_HALF` longer).
#[inline]
fn hsum5(src: &[f32], dst: &mut [f32]) {
    const _: () = assert!(BOX_HALF == 2, "hsum5 is written for a 5-tap box");
    let taps = src.iter().zip(&src[1..]).zip(&src[2..]).zip(&src[3..]).zip(&src[4..]);
    for (o, ((((a, b), c), d), e)) in dst.iter_mut().zip(taps) {
        *o = (((a + b) + c) + d) + e;
    }
}
