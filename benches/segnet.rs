//! chiro-segnet benches: a shipped BatNet model end to end through [`Segmenter`] (RGB8 →
//! planar float input, ONNX Runtime run, argmax and, where the camera's size differs from the
//! model's, the bilinear resize of the probabilities) on 1 and 2 ONNX Runtime threads, and the
//! pre- and post-processing steps alone, so that their share of the end-to-end time can be
//! read off. The matching figure for Python onnxruntime's `run` alone on the same model, size
//! and threads comes from `python -m batnet.speed run` (BENCHMARKS.md, "segnet / BatNet").
//!
//! Needs libonnxruntime (`ORT_DYLIB_PATH` or the project `.venv/`); skips with a message
//! otherwise. `cargo bench --bench segnet -- --warm-up-time 1 --measurement-time 3`
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use std::path::Path;

use chiro_segnet::preprocess::{Scratch, argmax_planar, resize_planar, rgb_to_planar};
use chiro_segnet::{Segmenter, SegnetConfig, ort_dylib};
use chiro_types::image::{ImageView, Rgb8};
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};

/// Same bytes as `batnet.data.synthetic_rgb`.
fn synthetic_rgb(w: usize, h: usize) -> Vec<u8> {
    let mut out = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            out.push((x * 255 / (w - 1).max(1)) as u8);
            out.push((y * 255 / (h - 1).max(1)) as u8);
            out.push((((x / 40 + y / 40) % 2) * 200 + 27) as u8);
        }
    }
    out
}

/// (model file, camera width, camera height): the camera at the model's own size, and for the
/// CamVid model also a camera of another size (resize in and out); the full BatNet
/// (`batnet-camvid.onnx`, int8 weights) at its own size for Tables 3–4.
const CASES: [(&str, u32, u32); 4] = [
    ("batnet-tiny-camvid.onnx", 480, 360),
    ("batnet-tiny-camvid.onnx", 640, 480),
    ("batnet-tiny-sim.onnx", 160, 120),
    ("batnet-camvid.onnx", 480, 360),
];

fn segnet(c: &mut Criterion) {
    if let Err(e) = ort_dylib::locate_from_search_roots() {
        eprintln!("SKIPPED the segnet benches: {e}");
        return;
    }
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
    let mut group = c.benchmark_group("segnet");
    group.sample_size(10);
    for (file, cw, ch) in CASES {
        let path = models.join(file);
        if !path.exists() {
            eprintln!("SKIPPED {file}: not in {}", models.display());
            continue;
        }
        let stem = file.trim_end_matches(".onnx");
        let data = synthetic_rgb(cw as usize, ch as usize);
        let image = ImageView::<Rgb8>::tight(cw, ch, &data).unwrap();
        let mut model_size = (0, 0);
        let mut classes = 0;
        for threads in [1usize, 2] {
            let config = SegnetConfig { intra_threads: threads, ..Default::default() };
            let mut seg = Segmenter::load(&path, &config).unwrap();
            model_size = seg.input_size().unwrap();
            classes = seg.labels().len();
            let id = format!("{stem}/{cw}x{ch}/threads={threads}");
            group.bench_function(BenchmarkId::new("end_to_end", &id), |b| {
                b.iter(|| seg.segment_at_image_size(&image).unwrap());
            });
        }
        let (mw, mh) = model_size;
        let id = format!("{stem}/{cw}x{ch}");
        let mut scratch = Scratch::default();
        let mut input = Vec::new();
        group.bench_function(BenchmarkId::new("preprocess", &id), |b| {
            b.iter(|| rgb_to_planar(&image, mw, mh, &mut scratch, &mut input));
        });
        // Post-processing on a plausible probability tensor (values do not change its cost).
        let probs: Vec<f32> = (0..classes * mw * mh).map(|i| ((i * 7919) % 1000) as f32 * 1e-3).collect();
        let mut labels = Vec::new();
        let mut resized = Vec::new();
        let (cwu, chu) = (cw as usize, ch as usize);
        group.bench_function(BenchmarkId::new("postprocess", &id), |b| {
            b.iter(|| {
                if (mw, mh) == (cwu, chu) {
                    argmax_planar(&probs, classes, mw * mh, &mut labels);
                } else {
                    resize_planar(&probs, classes, mw, mh, cwu, chu, &mut scratch, &mut resized);
                    argmax_planar(&resized, classes, cwu * chu, &mut labels);
                }
            });
        });
    }
    group.finish();
}

criterion_group!(benches, segnet);
criterion_main!(benches);
