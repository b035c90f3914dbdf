//! Grayscale f32 images, RGB conversion and the image pyramid, all over buffers allocated once.

use chiro_types::{ImageView, Rgb8};

/// A row-major single-channel f32 image (grey levels 0–255), tightly packed.
#[derive(Debug, Clone, Default)]
pub struct GrayImage {
    width: usize,
    height: usize,
    data: Vec<f32>,
}

impl GrayImage {
    /// A black `width`×`height` image.
    pub fn new(width: usize, height: usize) -> Self {
        GrayImage { width, height, data: vec![0.0; width * height] }
    }

    /// From tightly packed grey levels; `None` when the length does not match.
    pub fn from_vec(width: usize, height: usize, data: Vec<f32>) -> Option<Self> {
        (data.len() == width * height).then_some(GrayImage { width, height, data })
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }
    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }
    /// The pixels, row-major.
    pub fn data(&self) -> &[f32] {
        &self.data
    }
    /// The pixels, row-major, writable.
    pub fn data_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }
    /// Heap capacity of the pixel buffer (for the allocation-free checks).
    pub fn capacity(&self) -> usize {
        self.data.capacity()
    }

    /// The pixel at integer coordinates, clamped to the image (edge replication).
    #[inline]
    pub fn at_clamped(&self, x: isize, y: isize) -> f32 {
        let xi = x.clamp(0, self.width as isize - 1) as usize;
        let yi = y.clamp(0, self.height as isize - 1) as usize;
        self.data.get(yi * self.width + xi).copied().unwrap_or(0.0)
    }

    /// Bilinear sample at (x, y) with edge replication outside the image.
    #[inline]
    pub fn bilinear(&self, x: f32, y: f32) -> f32 {
        let x0 = x.floor();
        let y0 = y.floor();
        let (ax, ay) = (x - x0, y - y0);
        let (xi, yi) = (x0 as isize, y0 as isize);
        let p00 = self.at_clamped(xi, yi);
        let p10 = self.at_clamped(xi + 1, yi);
        let p01 = self.at_clamped(xi, yi + 1);
        let p11 = self.at_clamped(xi + 1, yi + 1);
        (1.0 - ay) * ((1.0 - ax) * p00 + ax * p10) + ay * ((1.0 - ax) * p01 + ax * p11)
    }

    /// Fills this image (which must already be `view`'s size) with the luma of an RGB view
    /// (BT.601 weights 0.299, 0.587, 0.114), respecting its stride. No allocation. The
    /// weighted channels come from 256-entry tables (the same products, summed in the same
    /// order, so the same floats as computing them).
    pub fn fill_from_rgb(&mut self, view: &ImageView<'_, Rgb8>) {
        let w = self.width;
        let (lr, lg, lb) = (&LUMA_R, &LUMA_G, &LUMA_B);
        for (y, out_row) in self.data.chunks_exact_mut(w.max(1)).enumerate() {
            let Some(row) = view.row_bytes(y as u32) else { continue };
            for (o, px) in out_row.iter_mut().zip(row.chunks_exact(3)) {
                if let [r, g, b] = *px {
                    *o = lr[usize::from(r)] + lg[usize::from(g)] + lb[usize::from(b)];
                }
            }
        }
    }
}

/// `weight · v` for every byte value `v`.
const fn luma_table(weight: f32) -> [f32; 256] {
    let mut t = [0.0f32; 256];
    let mut v = 0;
    while v < 256 {
        t[v] = weight * v as f32;
        v += 1;
    }
    t
}
static LUMA_R: [f32; 256] = luma_table(0.299);
static LUMA_G: [f32; 256] = luma_table(0.587);
static LUMA_B: [f32; 256] = luma_table(0.114);

/// Writes into `dst` (half of `src`'s size, rounded up) the 2×-downsampled image after the
/// separable 5-tap binomial blur (1 4 6 4 1)/16, edges replicated. The vertical pass runs
/// first, at the even rows only, over whole rows (plain slice arithmetic, packed SIMD); the
/// horizontal pass then takes the even columns of that one row. `tmp` is scratch of at least
/// `src.width` values. No allocation.
fn pyr_down(src: &GrayImage, dst: &mut GrayImage, tmp: &mut [f32]) {
    let (sw, sh) = (src.width, src.height);
    let (dw, dh) = (dst.width, dst.height);
    if sw == 0 || sh == 0 || tmp.len() < sw || dw != sw.div_ceil(2) || dh != sh.div_ceil(2) {
        return;
    }
    let s = &src.data;
    let tmp = &mut tmp[..sw];
    const NORM: f32 = 1.0 / 256.0;
    for (yd, out) in dst.data.chunks_exact_mut(dw).enumerate() {
        let yc = 2 * yd as isize;
        let r = |y: isize| {
            let yy = y.clamp(0, sh as isize - 1) as usize;
            &s[yy * sw..(yy + 1) * sw]
        };
        let (r0, r1, r2, r3, r4) = (r(yc - 2), r(yc - 1), r(yc), r(yc + 1), r(yc + 2));
        for (t, ((((a, b), c), d), e)) in tmp.iter_mut().zip(r0.iter().zip(r1).zip(r2).zip(r3).zip(r4)) {
            *t = (a + e) + 4.0 * (b + d) + 6.0 * c;
        }
        let at = |x: isize| tmp[x.clamp(0, sw as isize - 1) as usize];
        let tap = |xd: usize| {
            let xc = 2 * xd as isize;
            ((at(xc - 2) + at(xc + 2)) + 4.0 * (at(xc - 1) + at(xc + 1)) + 6.0 * at(xc)) * NORM
        };
        // Interior output columns 1..=last_inner read tmp[2xd-2..=2xd+3] without clamping.
        let last_inner = (sw.saturating_sub(4) / 2).min(dw.saturating_sub(1));
        if let Some(o) = out.first_mut() {
            *o = tap(0);
        }
        if last_inner >= 1 {
            let prev = tmp.chunks_exact(2);
            let here = tmp[2..].chunks_exact(2);
            let next = tmp[4..].chunks_exact(2);
            for (o, ((p, c), n)) in out[1..=last_inner].iter_mut().zip(prev.zip(here).zip(next)) {
                *o = ((p[0] + n[0]) + 4.0 * (p[1] + c[1]) + 6.0 * c[0]) * NORM;
            }
        }
        for (xd, o) in out.iter_mut().enumerate().skip(last_inner + 1) {
            *o = tap(xd);
        }
    }
}

/// Border of the padded copies of the coarse levels, px: enough for the largest tracking
/// window with its gradient rim and the bilinear neighbour around any point of the image.
pub const LEVEL_PAD_PX: usize = super::klt::MAX_HALF_WINDOW + 2;

/// A copy of an image inside a border of `pad` replicated pixels (row stride `width + 2·pad`),
/// so that patches near the edge are sampled without clamping each pixel. Sampling it at
/// (x, y) within the border gives what edge replication of the image gives.
#[derive(Debug, Clone, Default)]
pub struct PaddedImage {
    width: usize,
    height: usize,
    pad: usize,
    data: Vec<f32>,
}

impl PaddedImage {
    /// A black `width`×`height` image inside a `pad` border.
    pub fn new(width: usize, height: usize, pad: usize) -> Self {
        PaddedImage { width, height, pad, data: vec![0.0; (width + 2 * pad) * (height + 2 * pad)] }
    }
    /// Width of the image (without the border), px.
    pub fn width(&self) -> usize {
        self.width
    }
    /// Height of the image (without the border), px.
    pub fn height(&self) -> usize {
        self.height
    }
    /// The border, px.
    pub fn pad(&self) -> usize {
        self.pad
    }
    /// Row stride of [`PaddedImage::data`]: `width + 2·pad`.
    pub fn stride(&self) -> usize {
        self.width + 2 * self.pad
    }
    /// All pixels with the border, row-major; the image's (0, 0) is at `pad · stride + pad`.
    pub fn data(&self) -> &[f32] {
        &self.data
    }
    /// Copies `img` (which must be this size) in and replicates its edge into the border.
    pub fn fill_from(&mut self, img: &GrayImage) {
        let (w, h, pad) = (self.width, self.height, self.pad);
        let stride = self.stride();
        if img.width != w || img.height != h || w == 0 || h == 0 || self.data.len() != stride * (h + 2 * pad) {
            return;
        }
        for (y, src) in img.data.chunks_exact(w).enumerate() {
            let row = &mut self.data[(y + pad) * stride..(y + pad + 1) * stride];
            let (left, rest) = row.split_at_mut(pad);
            let (mid, right) = rest.split_at_mut(w);
            mid.copy_from_slice(src);
            left.fill(src[0]);
            right.fill(src[w - 1]);
        }
        let (top, rest) = self.data.split_at_mut(pad * stride);
        let first = &rest[..stride];
        for row in top.chunks_exact_mut(stride) {
            row.copy_from_slice(first);
        }
        let (body, bottom) = self.data.split_at_mut((pad + h) * stride);
        let last = &body[(pad + h - 1) * stride..];
        for row in bottom.chunks_exact_mut(stride) {
            row.copy_from_slice(last);
        }
    }
    /// Heap capacity of the pixel buffer (for the allocation-free checks).
    pub fn capacity(&self) -> usize {
        self.data.capacity()
    }
}

/// An image pyramid: level 0 is the full image, each next level half the size. The levels
/// above 0 also keep a [`PaddedImage`] copy (border [`LEVEL_PAD_PX`]) for the tracker: at
/// the coarse levels most tracking windows reach over the edge.
#[derive(Debug, Clone, Default)]
pub struct Pyramid {
    levels: Vec<GrayImage>,
    /// Padded copies of levels 1.. (index `i − 1` for level `i`).
    padded: Vec<PaddedImage>,
    scratch: Vec<f32>,
}

impl Pyramid {
    /// Allocates `levels` levels for a `width`×`height` image (at least one level; a level
    /// stops the pyramid once it would be smaller than 8 pixels on a side).
    pub fn new(width: usize, height: usize, levels: usize) -> Self {
        let mut out = Vec::with_capacity(levels.max(1));
        let (mut w, mut h) = (width, height);
        out.push(GrayImage::new(w, h));
        while out.len() < levels.max(1) && w.div_ceil(2) >= 8 && h.div_ceil(2) >= 8 {
            w = w.div_ceil(2);
            h = h.div_ceil(2);
            out.push(GrayImage::new(w, h));
        }
        let scratch = vec![0.0; width];
        let padded = out.iter().skip(1).map(|l| PaddedImage::new(l.width, l.height, LEVEL_PAD_PX)).collect();
        Pyramid { levels: out, padded, scratch }
    }

    /// Number of levels.
    pub fn len(&self) -> usize {
        self.levels.len()
    }
    /// `true` when there are no levels (never, for a pyramid from [`Pyramid::new`]).
    pub fn is_empty(&self) -> bool {
        self.levels.is_empty()
    }
    /// Level `i` (0 = full resolution).
    pub fn level(&self, i: usize) -> Option<&GrayImage> {
        self.levels.get(i)
    }
    /// The padded copy of level `i` (`None` for level 0, which has none).
    pub fn padded(&self, i: usize) -> Option<&PaddedImage> {
        i.checked_sub(1).and_then(|k| self.padded.get(k))
    }
    /// The full-resolution level, writable, to fill before [`Pyramid::build`].
    pub fn base_mut(&mut self) -> Option<&mut GrayImage> {
        self.levels.first_mut()
    }

    /// Rebuilds levels 1.. from level 0. No allocation.
    pub fn build(&mut self) {
        for i in 1..self.levels.len() {
            let (lo, hi) = self.levels.split_at_mut(i);
            if let (Some(src), Some(dst)) = (lo.last(), hi.first_mut()) {
                pyr_down(src, dst, &mut self.scratch);
                if let Some(p) = self.padded.get_mut(i - 1) {
                    p.fill_from(dst);
                }
            }
        }
    }

    /// Total heap capacity of the buffers (for the allocation-free checks).
    pub fn capacity(&self) -> usize {
        self.levels.iter().map(GrayImage::capacity).sum::<usize>()
            + self.padded.iter().map(PaddedImage::capacity).sum::<usize>()
            + self.scratch.capacity()
            + self.levels.capacity()
            + self.padded.capacity()
    }
}
