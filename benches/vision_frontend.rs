//! chiro-estimator's visual front end per 640×480 frame (150 features: Shi–Tomasi on a grid,
//! 4-level pyramidal KLT 21×21 with the forward–backward check, fundamental-matrix RANSAC,
//! depth lookup, keyframe decision) on real 7-Scenes RGB-D frames, on a rayon pool of one
//! thread and of all threads; the baseline arms are the same front end without the pyramid
//! (one level: what the coarse-to-fine scheme saves or costs) and with the forward–backward
//! check's backward track over all 4 levels (as before `fb_levels`, now the finest 2). Each
//! 1-thread arm also prints the pool thread's CPU time and the wall time of `process` alone.
//! The OpenCV peer figure (`goodFeaturesToTrack` + `calcOpticalFlowPyrLK` forward and backward +
//! `findFundamentalMat`) on the same frames comes from `benches/vision_frontend_cv2.py`, see
//! BENCHMARKS.md.
//! Without the shared data the frames are an analytic texture drifting 1.3 px per frame.
// A bench is a test harness: a failed setup should stop it loudly.
#![allow(clippy::expect_used, clippy::unwrap_used)]

use std::path::PathBuf;

use chiro_estimator::vision::{DepthInput, FrontEnd, FrontEndConfig};
use chiro_types::{ImageView, PinholeCamera, Stamp};
use criterion::{Criterion, criterion_group, criterion_main};

const W: u32 = 640;
const H: u32 = 480;

fn data_dir() -> Option<PathBuf> {
    if let Some(d) = std::env::var_os("CHIRO_DATA_DIR") {
        return Some(PathBuf::from(d)).filter(|p| p.is_dir());
    }
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data");
    if p.is_dir() {
        return Some(p);
    }
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data");
    p.is_dir().then_some(p)
}

/// RGB and u16-mm depth bytes of 20 consecutive 7-Scenes frames, or synthetic ones.
/// RGB8 bytes and u16-millimetre depth bytes of one frame.
type Frame = (Vec<u8>, Vec<u8>);

fn frames() -> (Vec<Frame>, &'static str) {
    if let Some(dir) = data_dir().map(|d| d.join("rgbd-7scenes")).filter(|d| d.is_dir()) {
        let out = (0..40)
            .step_by(2)
            .map(|i| {
                let stem = dir.join(format!("frame-{i:06}"));
                let rgb = image::open(stem.with_extension("color.jpg")).unwrap().to_rgb8().into_raw();
                let d = image::open(stem.with_extension("depth.png")).unwrap().to_luma16();
                (rgb, d.as_raw().iter().flat_map(|v| v.to_le_bytes()).collect())
            })
            .collect();
        return (out, "7scenes");
    }
    let tex = |x: f64, y: f64| {
        128.0
            + 40.0 * (0.21 * x + 0.1 * y).sin() * (0.17 * y - 0.05 * x).cos()
            + 20.0 * (0.5 * x).sin() * (0.4 * y).sin()
    };
    let out = (0..20)
        .map(|k| {
            let mut rgb = vec![0u8; (W * H * 3) as usize];
            for y in 0..H {
                for x in 0..W {
                    let v = tex(f64::from(x) - 1.3 * k as f64, f64::from(y) - 0.6 * k as f64) as u8;
                    let o = ((y * W + x) * 3) as usize;
                    rgb[o..o + 3].copy_from_slice(&[v, v, v]);
                }
            }
            (rgb, vec![0u8; (W * H * 2) as usize])
        })
        .collect();
    (out, "synthetic")
}

/// CPU time the calling thread has run, ns (Linux `/proc/thread-self/schedstat`), so the
/// 1-thread arms can also be reported as CPU time per frame, which a loaded machine inflates
/// far less than wall time (time spent waiting for a core is not counted).
fn thread_cpu_ns() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    s.split_whitespace().next()?.parse().ok()
}

fn bench(c: &mut Criterion) {
    let (frames, source) = frames();
    // Ping-pong through the sequence so consecutive frames are always neighbours.
    let order: Vec<usize> = (0..frames.len()).chain((1..frames.len() - 1).rev()).collect();
    let cam = PinholeCamera::new(W, H, 585.0, 585.0, 320.0, 240.0).unwrap();
    let mut group = c.benchmark_group(format!("vision_frontend_{source}_640x480_150"));
    // (name, pyramid levels, levels of the forward–backward check's backward track, threads).
    let arms: [(&str, usize, usize, Option<usize>); 4] = [
        ("pyramid4_1thread", 4, 2, Some(1)),
        ("pyramid4_1thread_backward_track_4_levels", 4, 4, Some(1)),
        ("pyramid4_all_threads", 4, 2, None),
        ("baseline_no_pyramid_1thread", 1, 1, Some(1)),
    ];
    for (name, levels, fb_levels, threads) in arms {
        let pool = match threads {
            Some(n) => rayon::ThreadPoolBuilder::new().num_threads(n).build().unwrap(),
            None => rayon::ThreadPoolBuilder::new().build().unwrap(),
        };
        let config = FrontEndConfig { pyramid_levels: levels, fb_levels, ..FrontEndConfig::default() };
        let mut fe = FrontEnd::new(config, cam).unwrap();
        let mut k = 0usize;
        let mut tracked = 0usize;
        let mut processed = 0usize;
        let mut cpu_ns = 0u64;
        let mut inner_ns = 0u128;
        // The criterion group is not `Send`: each frame is handed to the pool (a few µs).
        group.bench_function(name, |b| {
            b.iter(|| {
                let (rgb, depth) = &frames[order[k % order.len()]];
                let stamp = Stamp::from_nanos(k as i64 * 33_000_000 + 1);
                let (t, n, cpu, inner) = pool.install(|| {
                    let view = ImageView::tight(W, H, rgb).unwrap();
                    let dv = DepthInput::Mm(ImageView::tight(W, H, depth).unwrap());
                    let t0 = thread_cpu_ns();
                    let w0 = std::time::Instant::now();
                    let out = fe.process(stamp, &view, Some(dv)).unwrap();
                    let inner = w0.elapsed().as_nanos();
                    let cpu = t0.zip(thread_cpu_ns()).map_or(0, |(a, b)| b.saturating_sub(a));
                    (out.stats.tracked, out.features.len(), cpu, inner)
                });
                cpu_ns += cpu;
                inner_ns += inner;
                tracked += t;
                processed += 1;
                k += 1;
                n
            })
        });
        let per_frame = processed.max(1) as f64;
        let cpu = if threads == Some(1) {
            format!(", CPU time of the pool thread {:.3} ms per frame", cpu_ns as f64 * 1e-6 / per_frame)
        } else {
            String::new()
        };
        // The wall time of `process` alone, in the pool (criterion's figure adds the hand-over
        // to the pool and back).
        let cpu = format!("{cpu}, wall of process() {:.3} ms per frame", inner_ns as f64 * 1e-6 / per_frame);
        eprintln!("{name}: mean tracked per frame {:.1} over {processed} frames{cpu}", tracked as f64 / per_frame);
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
