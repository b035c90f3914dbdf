//! Image to network input, and network output back to the image's size.
//!
//! Resizing is bilinear with half-pixel centres and edge clamping, the convention of
//! PyTorch's `interpolate(mode="bilinear", align_corners=False)` and ONNX `Resize`
//! (`half_pixel`): a model exported from PyTorch sees the same pixels as in training. BatNet
//! models normalize inside the graph, so the input is RGB scaled to `[0, 1]`.

use chiro_types::image::{ImageView, Rgb8};

/// Where one output coordinate samples its source: the two neighbours and the weight of the
/// second.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Tap {
    i0: usize,
    i1: usize,
    w1: f32,
}

/// Bilinear taps for resizing `src` samples to `dst` samples (half-pixel centres).
fn taps(src: usize, dst: usize, out: &mut Vec<Tap>) {
    out.clear();
    let scale = src as f64 / dst as f64;
    let last = src.saturating_sub(1);
    for d in 0..dst {
        let s = ((d as f64 + 0.5) * scale - 0.5).max(0.0);
        // `s` is finite and non-negative; truncation is the floor.
        let i0 = (s as usize).min(last);
        let i1 = (i0 + 1).min(last);
        out.push(Tap { i0, i1, w1: (s - i0 as f64) as f32 });
    }
}

/// Reusable scratch of the resizers (no allocation per frame once warm).
#[derive(Debug, Default)]
pub struct Scratch {
    xs: Vec<Tap>,
    ys: Vec<Tap>,
    row: Vec<f32>,
}

/// 8-bit to `[0, 1]`. Divided, not multiplied by a reciprocal, so that the values are
/// bit-identical to numpy's `uint8_array / 255.0` in float32 (the Python tools').
const MAX_U8: f32 = 255.0;

/// Writes `image` resized to `width`×`height` into `out` as planar RGB `3×H×W` in `[0, 1]`
/// (`out` is resized to fit). A same-size image is converted without resampling.
pub fn rgb_to_planar(
    image: &ImageView<'_, Rgb8>,
    width: usize,
    height: usize,
    scratch: &mut Scratch,
    out: &mut Vec<f32>,
) {
    let plane = width * height;
    out.resize(3 * plane, 0.0);
    let (sw, sh) = (image.width() as usize, image.height() as usize);
    if sw == width && sh == height {
        for y in 0..height {
            let Some(row) = image.row_bytes(y as u32) else { continue };
            for (x, px) in row.chunks_exact(3).take(width).enumerate() {
                let i = y * width + x;
                out[i] = f32::from(px[0]) / MAX_U8;
                out[plane + i] = f32::from(px[1]) / MAX_U8;
                out[2 * plane + i] = f32::from(px[2]) / MAX_U8;
            }
        }
        return;
    }
    taps(sw, width, &mut scratch.xs);
    taps(sh, height, &mut scratch.ys);
    for (y, ty) in scratch.ys.iter().enumerate() {
        let (Some(r0), Some(r1)) = (image.row_bytes(ty.i0 as u32), image.row_bytes(ty.i1 as u32)) else {
            continue;
        };
        for (x, tx) in scratch.xs.iter().enumerate() {
            let i = y * width + x;
            for c in 0..3 {
                let p = |row: &[u8], xi: usize| f32::from(row.get(3 * xi + c).copied().unwrap_or(0));
                let top = p(r0, tx.i0) + tx.w1 * (p(r0, tx.i1) - p(r0, tx.i0));
                let bottom = p(r1, tx.i0) + tx.w1 * (p(r1, tx.i1) - p(r1, tx.i0));
                out[c * plane + i] = (top + ty.w1 * (bottom - top)) / MAX_U8;
            }
        }
    }
}

/// Resizes planar `classes×src_h×src_w` data to `classes×dst_h×dst_w` into `out` (bilinear,
/// half-pixel centres). Probabilities stay probabilities: each output is a convex
/// combination of inputs, so per-pixel sums are kept.
#[allow(clippy::too_many_arguments)]
pub fn resize_planar(
    data: &[f32],
    classes: usize,
    src_w: usize,
    src_h: usize,
    dst_w: usize,
    dst_h: usize,
    scratch: &mut Scratch,
    out: &mut Vec<f32>,
) {
    let (src_plane, dst_plane) = (src_w * src_h, dst_w * dst_h);
    out.resize(classes * dst_plane, 0.0);
    if data.len() < classes * src_plane {
        return;
    }
    taps(src_w, dst_w, &mut scratch.xs);
    taps(src_h, dst_h, &mut scratch.ys);
    scratch.row.resize(dst_w * 2, 0.0);
    let xs = &scratch.xs;
    // Source rows resized horizontally once each and kept while the output rows use them
    // (consecutive output rows share source rows); the same arithmetic, in the same order, as
    // interpolating each output pixel from its four neighbours.
    let horizontal = |row: &[f32], out: &mut [f32]| {
        for (d, tx) in out.iter_mut().zip(xs) {
            *d = row[tx.i0] + tx.w1 * (row[tx.i1] - row[tx.i0]);
        }
    };
    let (slot_a, slot_b) = scratch.row.split_at_mut(dst_w);
    for c in 0..classes {
        let src = &data[c * src_plane..(c + 1) * src_plane];
        let dst = &mut out[c * dst_plane..(c + 1) * dst_plane];
        let (mut top, mut bottom) = (&mut *slot_a, &mut *slot_b);
        let (mut top_row, mut bottom_row) = (usize::MAX, usize::MAX);
        for (y, ty) in scratch.ys.iter().enumerate() {
            if ty.i0 != top_row {
                if ty.i0 == bottom_row {
                    std::mem::swap(&mut top, &mut bottom);
                    (top_row, bottom_row) = (bottom_row, usize::MAX);
                } else {
                    horizontal(&src[ty.i0 * src_w..(ty.i0 + 1) * src_w], top);
                    top_row = ty.i0;
                }
            }
            if ty.i1 != bottom_row {
                horizontal(&src[ty.i1 * src_w..(ty.i1 + 1) * src_w], bottom);
                bottom_row = ty.i1;
            }
            let drow = &mut dst[y * dst_w..(y + 1) * dst_w];
            for ((d, &t), &b) in drow.iter_mut().zip(top.iter()).zip(bottom.iter()) {
                *d = t + ty.w1 * (b - t);
            }
        }
    }
}

/// Per-pixel argmax of planar `classes×(plane)` probabilities into `labels` (lowest id on
/// ties, as numpy's and PyTorch's `argmax`).
pub fn argmax_planar(probs: &[f32], classes: usize, plane: usize, labels: &mut Vec<u8>) {
    labels.clear();
    labels.resize(plane, 0);
    if classes == 0 || probs.len() < classes * plane {
        return;
    }
    let mut best = probs[..plane].to_vec();
    for c in 1..classes {
        let class = u8::try_from(c).unwrap_or(u8::MAX);
        let p = &probs[c * plane..(c + 1) * plane];
        for ((b, l), &v) in best.iter_mut().zip(labels.iter_mut()).zip(p) {
            if v > *b {
                *b = v;
                *l = class;
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn view(w: u32, h: u32, data: &[u8]) -> ImageView<'_, Rgb8> {
        ImageView::tight(w, h, data).unwrap()
    }

    #[test]
    fn same_size_is_a_plain_conversion() {
        let data: Vec<u8> = (0..2 * 2 * 3).map(|v| (v * 20) as u8).collect();
        let mut out = Vec::new();
        rgb_to_planar(&view(2, 2, &data), 2, 2, &mut Scratch::default(), &mut out);
        // Planar: R of the four pixels, then G, then B.
        let want: Vec<f32> = [0, 3, 6, 9, 1, 4, 7, 10, 2, 5, 8, 11].iter().map(|&i| (i * 20) as f32 / 255.0).collect();
        assert_eq!(out, want);
    }

    #[test]
    fn padded_rows_are_skipped() {
        // 1×2 image whose rows are padded to 4 bytes.
        let data = [10, 20, 30, 99, 40, 50, 60];
        let v = ImageView::<Rgb8>::new(1, 2, 4, &data).unwrap();
        let mut out = Vec::new();
        rgb_to_planar(&v, 1, 2, &mut Scratch::default(), &mut out);
        let want: Vec<f32> = [10, 40, 20, 50, 30, 60].iter().map(|&v| v as f32 / 255.0).collect();
        assert_eq!(out, want);
    }

    #[test]
    fn constant_image_stays_constant_under_resize() {
        let data = vec![51u8; 7 * 5 * 3];
        let mut out = Vec::new();
        rgb_to_planar(&view(7, 5, &data), 16, 9, &mut Scratch::default(), &mut out);
        assert_eq!(out.len(), 3 * 16 * 9);
        assert!(out.iter().all(|&v| (v - 0.2).abs() < 1e-6));
    }

    #[test]
    fn half_pixel_upsampling_matches_pytorch() {
        // torch.nn.functional.interpolate(torch.tensor([[[[0., 3.]]]]), size=(1, 4),
        // mode="bilinear", align_corners=False) == [0, 0.75, 2.25, 3].
        let mut out = Vec::new();
        resize_planar(&[0.0, 3.0], 1, 2, 1, 4, 1, &mut Scratch::default(), &mut out);
        assert_eq!(out, vec![0.0, 0.75, 2.25, 3.0]);
    }

    #[test]
    fn resized_probabilities_still_sum_to_one() {
        let (w, h) = (5, 3);
        let mut probs = Vec::new();
        for c in 0..3 {
            for i in 0..w * h {
                probs.push(((c + i) % 3) as f32 / 3.0);
            }
        }
        let mut out = Vec::new();
        resize_planar(&probs, 3, w, h, 13, 8, &mut Scratch::default(), &mut out);
        let plane = 13 * 8;
        for i in 0..plane {
            let s: f32 = (0..3).map(|c| out[c * plane + i]).sum();
            assert!((s - 1.0).abs() < 1e-5, "pixel {i}: {s}");
        }
    }

    /// The row-cached resize gives bit for bit the four-neighbour formula, up and down.
    #[test]
    fn resize_equals_the_four_neighbour_formula() {
        let (classes, sw, sh) = (2, 7, 5);
        let data: Vec<f32> = (0..classes * sw * sh).map(|i| ((i * 37) % 11) as f32 / 7.0).collect();
        for (dw, dh) in [(13, 9), (3, 2), (7, 5), (16, 4), (4, 11)] {
            let mut out = Vec::new();
            resize_planar(&data, classes, sw, sh, dw, dh, &mut Scratch::default(), &mut out);
            let (mut xs, mut ys) = (Vec::new(), Vec::new());
            taps(sw, dw, &mut xs);
            taps(sh, dh, &mut ys);
            for c in 0..classes {
                let src = &data[c * sw * sh..(c + 1) * sw * sh];
                for (y, ty) in ys.iter().enumerate() {
                    for (x, tx) in xs.iter().enumerate() {
                        let p = |yy: usize, xx: usize| src[yy * sw + xx];
                        let top = p(ty.i0, tx.i0) + tx.w1 * (p(ty.i0, tx.i1) - p(ty.i0, tx.i0));
                        let bottom = p(ty.i1, tx.i0) + tx.w1 * (p(ty.i1, tx.i1) - p(ty.i1, tx.i0));
                        let want = top + ty.w1 * (bottom - top);
                        assert_eq!(out[c * dw * dh + y * dw + x].to_bits(), want.to_bits(), "{dw}x{dh} c{c} ({x},{y})");
                    }
                }
            }
        }
    }

    #[test]
    fn argmax_prefers_the_lowest_id_on_ties() {
        // Two pixels, three planar classes: pixel 0 ties classes 1 and 2; pixel 1 is class 2.
        let probs = [0.2, 0.1, /* class 1 */ 0.4, 0.2, /* class 2 */ 0.4, 0.7];
        let mut labels = Vec::new();
        argmax_planar(&probs, 3, 2, &mut labels);
        assert_eq!(labels, vec![1, 2]);
    }
}
