//! Front-end checks: subpixel KLT on an analytic texture, RANSAC on a known geometry, bad
//! input, allocation-free frames, determinism over thread counts, chiro-sim renders against
//! the true projections, and real 7-Scenes RGB-D frames against their ground-truth poses.

use super::*;
use chiro_types::ImageViewMut;
use nalgebra::{Isometry3, Matrix4, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use std::cell::Cell;
use std::path::PathBuf;

// ---------------------------------------------------------------- counting allocator

struct Counting;
thread_local! {
    static COUNT_ON: Cell<bool> = const { Cell::new(false) };
    static ALLOCS: Cell<usize> = const { Cell::new(0) };
}
// SAFETY: forwards every call to the system allocator unchanged; only counts.
unsafe impl std::alloc::GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        if COUNT_ON.with(Cell::get) {
            ALLOCS.with(|c| c.set(c.get() + 1));
        }
        // SAFETY: same contract as the caller's.
        unsafe { std::alloc::System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { std::alloc::System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: std::alloc::Layout, new_size: usize) -> *mut u8 {
        if COUNT_ON.with(Cell::get) {
            ALLOCS.with(|c| c.set(c.get() + 1));
        }
        // SAFETY: same contract as the caller's.
        unsafe { std::alloc::System.realloc(ptr, layout, new_size) }
    }
}
#[global_allocator]
static ALLOCATOR: Counting = Counting;

// ---------------------------------------------------------------- helpers

/// A smooth, corner-rich analytic texture: a sum of oriented sinusoids (band-limited, so
/// sampling it at shifted positions is an exact subpixel translation).
struct Texture {
    waves: Vec<(f64, f64, f64, f64)>,
}

impl Texture {
    fn new(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let waves = (0..24)
            .map(|_| {
                let f = rng.random_range(0.01..0.05) * std::f64::consts::TAU;
                let a = rng.random_range(0.0..std::f64::consts::PI);
                (f * a.cos(), f * a.sin(), rng.random_range(0.0..std::f64::consts::TAU), rng.random_range(4.0..12.0))
            })
            .collect();
        Texture { waves }
    }
    fn at(&self, x: f64, y: f64) -> f64 {
        128.0 + self.waves.iter().map(|(kx, ky, ph, a)| a * (kx * x + ky * y + ph).sin()).sum::<f64>()
    }
    fn rgb(&self, w: u32, h: u32, shift: [f64; 2]) -> Vec<u8> {
        let mut out = vec![0u8; (w * h * 3) as usize];
        for y in 0..h {
            for x in 0..w {
                let v = self.at(f64::from(x) - shift[0], f64::from(y) - shift[1]).round().clamp(0.0, 255.0) as u8;
                let o = ((y * w + x) * 3) as usize;
                out[o..o + 3].copy_from_slice(&[v, v, v]);
            }
        }
        out
    }
    fn gray(&self, w: usize, h: usize, shift: [f64; 2]) -> GrayImage {
        let data = (0..w * h).map(|i| self.at((i % w) as f64 - shift[0], (i / w) as f64 - shift[1]) as f32).collect();
        GrayImage::from_vec(w, h, data).unwrap()
    }
}

fn pyramid_of(img: &GrayImage, levels: usize) -> Pyramid {
    let mut p = Pyramid::new(img.width(), img.height(), levels);
    p.base_mut().unwrap().data_mut().copy_from_slice(img.data());
    p.build();
    p
}

fn klt_default() -> KltParams {
    let c = FrontEndConfig::default();
    KltParams {
        half_window: c.klt_half_window,
        max_iterations: c.klt_max_iterations,
        epsilon_px: c.klt_epsilon_px as f32,
        min_eigen: c.klt_min_eigen as f32,
    }
}

fn data_dir() -> Option<PathBuf> {
    if let Some(d) = std::env::var_os("CHIRO_DATA_DIR") {
        return Some(PathBuf::from(d)).filter(|p| p.is_dir());
    }
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data");
    p.is_dir().then_some(p)
}

fn median(v: &mut [f64]) -> f64 {
    assert!(!v.is_empty(), "median of nothing");
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

// ---------------------------------------------------------------- KLT

#[test]
fn klt_recovers_a_known_subpixel_translation() {
    let tex = Texture::new(7);
    // 640×480 as configured: the coarsest level (80×60) still holds the 21×21 windows.
    let (w, h) = (640, 480);
    let a = tex.gray(w, h, [0.0, 0.0]);
    for shift in [[0.37, -0.81], [2.6, 1.15], [-7.3, 4.6], [12.25, -9.5]] {
        let b = tex.gray(w, h, shift);
        let (pa, pb) = (pyramid_of(&a, 4), pyramid_of(&b, 4));
        let mut errors = Vec::new();
        for gy in 0..6 {
            for gx in 0..8 {
                let p = [176.0 + 40.0 * gx as f32, 136.0 + 40.0 * gy as f32];
                let q = track_point(&pa, &pb, p, p, &klt_default()).unwrap();
                errors.push(
                    ((f64::from(q[0] - p[0]) - shift[0]).powi(2) + (f64::from(q[1] - p[1]) - shift[1]).powi(2)).sqrt(),
                );
            }
        }
        let worst = errors.iter().copied().fold(0.0, f64::max);
        assert_eq!(errors.len(), 48);
        assert!(worst < 0.05, "shift {shift:?}: worst error {worst} px");
    }
}

/// The backward track of the forward–backward check over the finest two levels, started at the
/// point the forward track came from: it returns to that point as the 4-level track does, so an
/// honest track passes the 0.5 px check either way.
#[test]
fn two_level_backward_track_returns_to_the_start_like_the_full_pyramid() {
    let tex = Texture::new(11);
    let (w, h) = (640, 480);
    let a = tex.gray(w, h, [0.0, 0.0]);
    let b = tex.gray(w, h, [5.4, -3.2]);
    let (pa, pb) = (pyramid_of(&a, 4), pyramid_of(&b, 4));
    let mut s = KltScratch::default();
    let mut worst = (0.0f32, 0.0f32);
    for gy in 0..6 {
        for gx in 0..8 {
            let p = [176.0 + 40.0 * gx as f32, 136.0 + 40.0 * gy as f32];
            let q = track_point(&pa, &pb, p, p, &klt_default()).unwrap();
            let back2 = track_point_levels_with(&mut s, &pb, &pa, q, p, &klt_default(), 2).unwrap();
            let back4 = track_point_levels_with(&mut s, &pb, &pa, q, p, &klt_default(), usize::MAX).unwrap();
            assert_eq!(back4, track_point(&pb, &pa, q, p, &klt_default()).unwrap());
            let e = |r: [f32; 2]| ((r[0] - p[0]).powi(2) + (r[1] - p[1]).powi(2)).sqrt();
            worst = (worst.0.max(e(back2)), worst.1.max(e(back4)));
        }
    }
    assert!(worst.0 < 0.05 && worst.1 < 0.05, "worst return error (2 levels, 4 levels): {worst:?} px");
    // Zero levels means one: the finest.
    let p = [320.0, 240.0];
    let one = track_point_levels_with(&mut s, &pa, &pa, p, p, &klt_default(), 0).unwrap();
    assert!((one[0] - p[0]).abs() < 1e-3 && (one[1] - p[1]).abs() < 1e-3);
}

#[test]
fn klt_refuses_a_flat_window() {
    let flat = GrayImage::from_vec(64, 64, vec![100.0; 64 * 64]).unwrap();
    let p = pyramid_of(&flat, 3);
    assert_eq!(track_point(&p, &p, [32.0, 32.0], [32.0, 32.0], &klt_default()), Err(KltFailure::Textureless));
}

#[test]
fn pyramid_levels_halve() {
    let p = Pyramid::new(640, 480, 4);
    let sizes: Vec<_> = (0..p.len()).map(|i| (p.level(i).unwrap().width(), p.level(i).unwrap().height())).collect();
    assert_eq!(sizes, vec![(640, 480), (320, 240), (160, 120), (80, 60)]);
    // A constant image stays constant through the blur.
    let mut q = Pyramid::new(65, 37, 3);
    q.base_mut().unwrap().data_mut().iter_mut().for_each(|v| *v = 42.0);
    q.build();
    assert!(q.level(2).unwrap().data().iter().all(|v| (v - 42.0).abs() < 1e-4));
}

#[test]
fn padded_levels_replicate_the_edge() {
    // Odd sizes, so the halving rounds up and the pyramid's last column is a clamped tap.
    let tex = Texture::new(3);
    let p = pyramid_of(&tex.gray(65, 37, [0.0, 0.0]), 3);
    assert!(p.padded(0).is_none());
    for i in 1..p.len() {
        let (level, padded) = (p.level(i).unwrap(), p.padded(i).unwrap());
        assert_eq!((padded.width(), padded.height(), padded.pad()), (level.width(), level.height(), LEVEL_PAD_PX));
        let pad = padded.pad() as isize;
        let mut checked = 0;
        for y in -pad..level.height() as isize + pad {
            for x in -pad..level.width() as isize + pad {
                let v = padded.data()[(y + pad) as usize * padded.stride() + (x + pad) as usize];
                assert_eq!(v, level.at_clamped(x, y), "level {i} at {x},{y}");
                checked += 1;
            }
        }
        assert_eq!(checked, padded.data().len());
    }
}

// ---------------------------------------------------------------- RANSAC

#[test]
fn ransac_separates_outliers_on_a_known_geometry() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let r = Rotation3::from_euler_angles(0.02, -0.05, 0.03);
    let t = Vector3::new(0.2, -0.05, 0.03);
    let (mut x1, mut x2, mut truth) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..150 {
        let p = Vector3::new(rng.random_range(-2.0..2.0), rng.random_range(-1.5..1.5), rng.random_range(2.0..6.0));
        let q = r * p + t;
        x1.push([p.x / p.z, p.y / p.z]);
        let outlier = i % 5 == 0;
        let noise = if outlier { 0.05 } else { 0.0 };
        x2.push([q.x / q.z + rng.random_range(-noise..=noise), q.y / q.z + noise]);
        truth.push(!outlier);
    }
    let mut inlier = vec![false; 150];
    let mut scratch = vec![false; 150];
    let res = ransac_fundamental(&x1, &x2, 1.0 / 500.0, 500, 0.999, &mut rng, &mut inlier, &mut scratch).unwrap();
    assert_eq!(res.inliers, 120, "{res:?}");
    assert_eq!(inlier, truth);
    // The model is the essential matrix [t]× R up to scale.
    let e = t.cross_matrix() * r.matrix();
    let e = e / e.norm();
    let d = (res.f - e).norm().min((res.f + e).norm());
    assert!(d < 1e-6, "F differs from [t]x R by {d}");
    // Fewer than 8 correspondences: no model.
    assert!(ransac_fundamental(&x1[..7], &x2[..7], 0.01, 10, 0.99, &mut rng, &mut inlier, &mut scratch).is_none());
}

// ---------------------------------------------------------------- bad input, config

#[test]
fn config_default_validates_and_ranges_fail() {
    assert_eq!(FrontEndConfig::default().validate(), Ok(()));
    let nan = FrontEndConfig { min_distance_px: f64::NAN, ..FrontEndConfig::default() };
    assert!(matches!(nan.validate(), Err(VisionError::Config { field: "min_distance_px", .. })));
    let big = FrontEndConfig { klt_half_window: 40, ..FrontEndConfig::default() };
    assert!(matches!(big.validate(), Err(VisionError::Config { field: "klt_half_window", .. })));
    let depth = FrontEndConfig { min_depth_m: 5.0, max_depth_m: 1.0, ..FrontEndConfig::default() };
    assert!(depth.validate().is_err());
    let fb = FrontEndConfig { fb_levels: 0, ..FrontEndConfig::default() };
    assert!(matches!(fb.validate(), Err(VisionError::Config { field: "fb_levels", .. })));
}

#[test]
fn bad_input_is_refused_without_panic_and_counted() {
    let cam = PinholeCamera::new(160, 120, 150.0, 150.0, 80.0, 60.0).unwrap();
    let mut fe =
        FrontEnd::new(FrontEndConfig { grid_cell_px: 16, min_distance_px: 10.0, ..FrontEndConfig::default() }, cam)
            .unwrap();
    let tex = Texture::new(1);
    let good = tex.rgb(160, 120, [0.0, 0.0]);
    let small = tex.rgb(80, 60, [0.0, 0.0]);
    let view = ImageView::<Rgb8>::tight(160, 120, &good).unwrap();
    // Wrong colour size.
    let e = fe.process(Stamp::from_secs_f64(1.0), &ImageView::tight(80, 60, &small).unwrap(), None).unwrap_err();
    assert!(matches!(e, VisionError::ImageSize { what: "color", width: 80, .. }), "{e}");
    // A zero-size image cannot even be viewed (chiro-types refuses it).
    assert!(ImageView::<Rgb8>::tight(0, 0, &[]).is_err());
    // Depth of the wrong size.
    let depth_small = vec![0u8; 80 * 60 * 2];
    let dv = DepthInput::Mm(ImageView::tight(80, 60, &depth_small).unwrap());
    let e = fe.process(Stamp::from_secs_f64(1.0), &view, Some(dv)).unwrap_err();
    assert!(matches!(e, VisionError::ImageSize { what: "depth", .. }), "{e}");
    // NaN depth everywhere: accepted, no depth on any feature, all counted invalid.
    let nan_depth: Vec<u8> = (0..160 * 120).flat_map(|_| f32::NAN.to_le_bytes()).collect();
    let dv = DepthInput::M(ImageView::tight(160, 120, &nan_depth).unwrap());
    let out = fe.process(Stamp::from_secs_f64(1.0), &view, Some(dv)).unwrap();
    assert!(out.features.len() > 10);
    assert!(out.features.iter().all(|f| f.depth_m.is_none()));
    assert_eq!(out.stats.depth_invalid, out.features.len());
    // Same stamp again, then an earlier one: refused, tracks kept.
    let n = out.features.len();
    for s in [1.0, 0.5] {
        let e = fe.process(Stamp::from_secs_f64(s), &view, None).unwrap_err();
        assert!(matches!(e, VisionError::StampNotIncreasing { .. }), "{e}");
    }
    let c = fe.counters();
    assert_eq!((c.frames, c.refused_size, c.refused_depth_size, c.refused_stamp), (1, 1, 1, 2));
    let next = fe.process(Stamp::from_secs_f64(1.1), &view, None).unwrap();
    assert!(next.stats.tracked >= n * 9 / 10, "{} of {n}", next.stats.tracked);
    // A flat (dark) frame: degraded, not an error.
    let dark = vec![0u8; 160 * 120 * 3];
    let out = fe.process(Stamp::from_secs_f64(1.2), &ImageView::tight(160, 120, &dark).unwrap(), None).unwrap();
    assert_eq!(out.status, FrontEndStatus::FewFeatures);
    assert_eq!(fe.counters().degraded, 1);
}

#[test]
fn depth_validity_checks() {
    let cam = PinholeCamera::new(160, 120, 150.0, 150.0, 80.0, 60.0).unwrap();
    let tex = Texture::new(2);
    let rgb = tex.rgb(160, 120, [0.0, 0.0]);
    // Left half at 2.000 m, right half at 3.000 m (an edge at x = 80), a hole at the top.
    let mut depth = vec![0u8; 160 * 120 * 2];
    {
        let mut v = ImageViewMut::<DepthMm>::new(160, 120, 320, &mut depth).unwrap();
        for y in 0..120 {
            for x in 0..160 {
                let d = if y < 30 {
                    0
                } else if x < 80 {
                    2000
                } else {
                    3000
                };
                v.set(x, y, DepthMm(d));
            }
        }
    }
    let mut fe = FrontEnd::new(FrontEndConfig { border_px: 4, ..FrontEndConfig::default() }, cam).unwrap();
    let dv = DepthInput::Mm(ImageView::tight(160, 120, &depth).unwrap());
    let out = fe.process(Stamp::from_secs_f64(0.0), &ImageView::tight(160, 120, &rgb).unwrap(), Some(dv)).unwrap();
    assert!(out.stats.with_depth > 5 && out.stats.depth_invalid > 0, "{:?}", out.stats);
    for f in &out.features {
        let (x, y) = (f.px[0].round(), f.px[1].round());
        match f.depth_m {
            Some(d) => {
                assert!(y >= 31.0 && (x <= 78.0 || x >= 81.0), "depth {d} at an edge or hole {x},{y}");
                assert!((d - if x < 80.0 { 2.0 } else { 3.0 }).abs() < 1e-6);
            }
            None => assert!(y <= 30.0 || (79.0..=80.0).contains(&x), "no depth at {x},{y}"),
        }
    }
}

// ---------------------------------------------------------------- allocation, determinism

/// A 640×480 sequence: the analytic texture drifting 1.3 px right and 0.6 px down per frame.
fn drifting_frames(n: usize) -> Vec<Vec<u8>> {
    let tex = Texture::new(11);
    (0..n).map(|k| tex.rgb(640, 480, [1.3 * k as f64, 0.6 * k as f64])).collect()
}

fn run(fe: &mut FrontEnd, frames: &[Vec<u8>]) -> Vec<VisionFrame> {
    frames
        .iter()
        .enumerate()
        .map(|(k, f)| {
            let v = ImageView::<Rgb8>::tight(640, 480, f).unwrap();
            fe.process(Stamp::from_secs_f64(k as f64 * 0.033), &v, None).unwrap().clone()
        })
        .collect()
}

fn cam640() -> PinholeCamera {
    PinholeCamera::new(640, 480, 585.0, 585.0, 320.0, 240.0).unwrap()
}

#[test]
fn frames_are_allocation_free_after_warm_up() {
    let frames = drifting_frames(8);
    let mut fe = FrontEnd::new(FrontEndConfig { parallel: false, ..FrontEndConfig::default() }, cam640()).unwrap();
    let cap = fe.heap_capacity();
    run(&mut fe, &frames[..2]);
    assert_eq!(fe.heap_capacity(), cap, "capacity grew in warm-up");
    let mut tracked = 0;
    for (k, f) in frames.iter().enumerate().skip(2) {
        let v = ImageView::<Rgb8>::tight(640, 480, f).unwrap();
        ALLOCS.with(|c| c.set(0));
        COUNT_ON.with(|c| c.set(true));
        let out = fe.process(Stamp::from_secs_f64(k as f64), &v, None);
        COUNT_ON.with(|c| c.set(false));
        tracked += out.unwrap().stats.tracked;
        assert_eq!(ALLOCS.with(Cell::get), 0, "frame {k} allocated");
    }
    assert!(tracked > 6 * 100, "only {tracked} tracks over 6 frames");
    assert_eq!(fe.heap_capacity(), cap);
    // The parallel path keeps the buffers too.
    let mut par = FrontEnd::new(FrontEndConfig::default(), cam640()).unwrap();
    let cap = par.heap_capacity();
    run(&mut par, &frames);
    assert_eq!(par.heap_capacity(), cap);
}

#[test]
fn output_is_identical_for_any_thread_count() {
    let frames = drifting_frames(5);
    let seq = run(
        &mut FrontEnd::new(FrontEndConfig { parallel: false, ..FrontEndConfig::default() }, cam640()).unwrap(),
        &frames,
    );
    for threads in [1, 2, 3] {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        let par = pool.install(|| run(&mut FrontEnd::new(FrontEndConfig::default(), cam640()).unwrap(), &frames));
        assert_eq!(par, seq, "{threads} threads");
    }
    let tracked: usize = seq.iter().skip(1).map(|f| f.stats.tracked).sum();
    assert!(tracked > 4 * 120, "{tracked}");
    // The pure translation is tracked to well under a pixel: every survivor moved (1.3, 0.6).
    let mut drift_errors = Vec::new();
    for pair in seq.windows(2) {
        for f in &pair[1].features {
            if let Some(p) = pair[0].features.iter().find(|p| p.id == f.id) {
                let e = ((f.px[0] - p.px[0] - 1.3).powi(2) + (f.px[1] - p.px[1] - 0.6).powi(2)).sqrt();
                drift_errors.push(e);
            }
        }
    }
    let n = drift_errors.len();
    let med = median(&mut drift_errors);
    let p95 = drift_errors[n * 95 / 100];
    assert!(n > 400 && med < 0.05 && p95 < 0.2, "drift error over {n}: median {med} px, p95 {p95} px");
}

// ---------------------------------------------------------------- chiro-sim

/// Tracking errors on a noise-free chiro-sim flight against the true projections of each
/// corner's 3-D point (from the true depth at detection).
#[derive(Debug, Default)]
struct SimErrors {
    /// Static points, visible in the frame: errors by track length.
    by_len: std::collections::BTreeMap<u32, Vec<f64>>,
    /// Observations of corners detected on a person or pet (they move: no static truth).
    on_movers: usize,
    /// Observations of static points hidden in this frame (true depth at the projection is
    /// nearer than the point): the track sits on the occluder.
    occluded: usize,
    /// Tracks kept / carried in, over the frames after the first.
    kept: usize,
    previous: usize,
    lost_template: usize,
}

/// Renders `frames` noise-free 320×240 frames at 30 Hz from t = 2 s of the two-story office.
fn sim_frames(frames: u64) -> (PinholeCamera, Vec<(f64, chiro_sim::CameraFrame)>) {
    use chiro_sim::{Scenario, SimConfig, Simulation};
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
    let rendered = (0..frames)
        .map(|k| {
            let t = 2.0 + k as f64 / 30.0;
            let world_from_camera = sim.world_from_camera(t);
            let frame = sim.renderer().render(
                &cam,
                &world_from_camera,
                t,
                Stamp::from_secs_f64(t),
                k,
                &sim.config().depth,
                true,
                0,
            );
            (t, frame)
        })
        .collect();
    (cam, rendered)
}

fn sim_errors(config: FrontEndConfig, cam: PinholeCamera, frames: &[(f64, chiro_sim::CameraFrame)]) -> SimErrors {
    use chiro_sim::scene::Class;
    let mut fe = FrontEnd::new(config, cam).unwrap();
    let w = cam.width as usize;
    let mut points: std::collections::HashMap<u64, (Point3<f64>, bool)> = std::collections::HashMap::new();
    let mut out_errors = SimErrors::default();
    let movers = [Class::Person.id(), Class::Pet.id()];
    for (k, (t, frame)) in frames.iter().enumerate() {
        let t = *t;
        let world_from_camera = frame.world_from_camera;
        let rgb = frame.rgb_view().unwrap();
        let depth_bytes = frame.depth_mm_bytes();
        let dv = DepthInput::Mm(frame.depth_view(&depth_bytes).unwrap());
        let out = fe.process(Stamp::from_secs_f64(t), &rgb, Some(dv)).unwrap();
        if k > 0 {
            out_errors.kept += out.stats.tracked;
            out_errors.previous += out.stats.previous;
            out_errors.lost_template += out.stats.lost_template;
        }
        for f in &out.features {
            if f.track_len == 1 {
                // New corner at an integer pixel: its true 3-D point from the true depth.
                let (x, y) = (f.px[0] as usize, f.px[1] as usize);
                let z = f64::from(frame.depth_true_m[y * w + x]);
                // Only corners off depth edges: a corner on an occlusion boundary has no single
                // 3-D point (its patch mixes foreground and background).
                let smooth = (y - 1..=y + 1).all(|yy| {
                    (x - 1..=x + 1).all(|xx| (f64::from(frame.depth_true_m[yy * w + xx]) - z).abs() < 0.05 * z)
                });
                let mover = movers.contains(&frame.labels[y * w + x]);
                if smooth && z.is_finite() && z > 0.0 {
                    let p = Point3::new(f.normalized[0] * z, f.normalized[1] * z, z);
                    points.insert(f.id, (world_from_camera * p, mover));
                }
            } else if let Some((pw, mover)) = points.get(&f.id) {
                if *mover {
                    out_errors.on_movers += 1;
                    continue;
                }
                let pc = world_from_camera.inverse() * pw;
                let Some(px) = cam.project(&pc) else { continue };
                let (xi, yi) = (px.x.round() as usize, px.y.round() as usize);
                let visible = (xi < w && yi < cam.height as usize)
                    && f64::from(frame.depth_true_m[yi * w + xi]).is_finite()
                    && f64::from(frame.depth_true_m[yi * w + xi]) > 0.95 * pc.z;
                if !visible {
                    out_errors.occluded += 1;
                    continue;
                }
                let e = ((px.x - f.px[0]).powi(2) + (px.y - f.px[1]).powi(2)).sqrt();
                if e > 5.0 && std::env::var("SIM_DIAG").is_ok() {
                    let i = yi * w + xi;
                    println!(
                        "diag id {} len {} e {e:.1} at {:?} true {:.1},{:.1} z {:.2} label now {} inst {}",
                        f.id, f.track_len, f.px, px.x, px.y, pc.z, frame.labels[i], frame.instances[i]
                    );
                }
                out_errors.by_len.entry(f.track_len).or_default().push(e);
            }
        }
    }
    out_errors
}

/// Prints the figures by track length; returns (median, p80, p90, count) of the observations
/// 1–4 frames after detection and of those 10 or more frames after.
fn sim_report(label: &str, r: &mut SimErrors) -> [(f64, f64, f64, usize); 2] {
    println!(
        "sim {label}: kept {}/{}, lost to the template check {}, observations on movers {}, occluded {}",
        r.kept, r.previous, r.lost_template, r.on_movers, r.occluded
    );
    let (mut short, mut long) = (Vec::new(), Vec::new());
    for (len, e) in &mut r.by_len {
        let m = e.len();
        let med = median(e);
        println!("sim {label}: track length {len}: {m} observations, median {med:.3} px, p90 {:.3} px", e[m * 9 / 10]);
        match len {
            2..=5 => short.extend_from_slice(e),
            11.. => long.extend_from_slice(e),
            _ => {}
        }
    }
    let stats = |v: &mut Vec<f64>, what: &str| {
        let n = v.len().max(1);
        let med = median(v);
        let (p80, p90) =
            (v.get(n * 8 / 10).copied().unwrap_or(f64::NAN), v.get(n * 9 / 10).copied().unwrap_or(f64::NAN));
        println!("sim {label}: {what}: {} observations, median {med:.3} px, p80 {p80:.3} px, p90 {p90:.3} px", v.len());
        (med, p80, p90, v.len())
    };
    [stats(&mut short, "1-4 frames after detection"), stats(&mut long, ">= 10 frames after detection")]
}

#[test]
fn sim_tracks_match_true_projections() {
    let base = FrontEndConfig { max_features: 100, grid_cell_px: 24, ..FrontEndConfig::default() };
    let (cam, frames) = sim_frames(20);
    // The diagnostic: the same frames tracked frame to frame only (the front end before the
    // template refinement), then with the template but corners on depth edges kept.
    let old = FrontEndConfig { template_refine: false, detect_max_depth_curvature: 0.0, ..base.clone() };
    let [_, old_long] = sim_report("frame-to-frame", &mut sim_errors(old, cam, &frames));
    let edges = FrontEndConfig { detect_max_depth_curvature: 0.0, ..base.clone() };
    sim_report("template, edge corners kept", &mut sim_errors(edges, cam, &frames));
    let mut r = sim_errors(base, cam, &frames);
    let [short, long] = sim_report("template", &mut r);
    // Static, visible points: the error no longer grows with the track length. Measured
    // (BENCHMARKS.md): 1-4 frames after detection median 0.27 px, p80 0.62 px; 10-19 frames
    // after, median 0.52 px, p80 1.04 px, p90 1.64 px (frame to frame only: 1.61, 6.0, 8.5 px).
    assert!(short.3 > 100 && long.3 > 80, "too few observations: {short:?} {long:?}");
    assert!(short.0 < 0.4 && short.1 < 1.0, "1-4 frames after detection: {short:?}");
    assert!(long.0 < 0.7 && long.1 < 1.5 && long.2 < 3.0, ">= 10 frames after detection: {long:?}");
    assert!(long.0 < 0.5 * old_long.0, "no better than frame to frame: {long:?} vs {old_long:?}");
    assert!(r.kept as f64 > 0.8 * r.previous as f64, "kept {}/{}", r.kept, r.previous);
}

// ---------------------------------------------------------------- 7-Scenes

fn load_7scenes(dir: &std::path::Path, index: usize) -> (Vec<u8>, Vec<u8>, Isometry3<f64>) {
    let stem = dir.join(format!("frame-{index:06}"));
    let rgb = image::open(stem.with_extension("color.jpg")).unwrap().to_rgb8();
    let depth = image::open(stem.with_extension("depth.png")).unwrap().to_luma16();
    let depth_bytes = depth.as_raw().iter().flat_map(|d| d.to_le_bytes()).collect();
    let text = std::fs::read_to_string(stem.with_extension("pose.txt")).unwrap();
    let v: Vec<f64> = text.split_whitespace().map(|s| s.parse().unwrap()).collect();
    let m = Matrix4::from_row_slice(&v[..16]);
    let r = Rotation3::from_matrix(&m.fixed_view::<3, 3>(0, 0).into_owned());
    let pose = Isometry3::from_parts(
        Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        UnitQuaternion::from_rotation_matrix(&r),
    );
    (rgb.into_raw(), depth_bytes, pose)
}

#[test]
fn seven_scenes_tracks_agree_with_ground_truth_poses() {
    let Some(data) = data_dir() else {
        println!(
            "SKIP seven_scenes_tracks_agree_with_ground_truth_poses: no shared data (CHIRO_DATA_DIR or ../shared/data)"
        );
        return;
    };
    let dir = data.join("rgbd-7scenes");
    if !dir.is_dir() {
        println!("SKIP seven_scenes_tracks_agree_with_ground_truth_poses: {} missing", dir.display());
        return;
    }
    let cam = PinholeCamera::new(640, 480, 585.0, 585.0, 320.0, 240.0).unwrap();
    let mut fe = FrontEnd::new(FrontEndConfig::default(), cam).unwrap();
    let mut prev: Option<(Vec<FeatureObservation>, Isometry3<f64>)> = None;
    let mut errors = Vec::new();
    let (mut kept, mut offered, mut occupancy, mut frames, mut keyframes) = (0usize, 0usize, 0.0, 0, 0);
    for index in (0..60).step_by(2) {
        let (rgb, depth, world_from_camera) = load_7scenes(&dir, index);
        let dv = DepthInput::Mm(ImageView::tight(640, 480, &depth).unwrap());
        let out = fe
            .process(Stamp::from_secs_f64(index as f64 / 30.0), &ImageView::tight(640, 480, &rgb).unwrap(), Some(dv))
            .unwrap();
        frames += 1;
        keyframes += usize::from(out.is_keyframe);
        occupancy += out.stats.grid_occupancy;
        if let Some((features, prev_pose)) = &prev {
            kept += out.stats.tracked;
            offered += out.stats.tracked + out.stats.rejected_ransac;
            let cur_from_prev = world_from_camera.inverse() * prev_pose;
            for f in &out.features {
                let Some(p) = features.iter().find(|p| p.id == f.id) else { continue };
                let Some(z) = p.depth_m else { continue };
                let pc = cur_from_prev * Point3::new(p.normalized[0] * z, p.normalized[1] * z, z);
                if let Some(px) = cam.project(&pc) {
                    errors.push(((px.x - f.px[0]).powi(2) + (px.y - f.px[1]).powi(2)).sqrt());
                }
            }
        }
        prev = Some((out.features.clone(), world_from_camera));
    }
    let n = errors.len();
    assert!(n > 29 * 80, "only {n} tracked features with depth over 29 frame pairs");
    let med = median(&mut errors);
    let p90 = errors[n * 9 / 10];
    let ratio = kept as f64 / offered as f64;
    let occupancy = occupancy / frames as f64;
    println!(
        "7-Scenes: {n} reprojections, median {med:.2} px, p90 {p90:.2} px; RANSAC inlier ratio {ratio:.3}; \
         grid occupancy {occupancy:.2}; {keyframes} keyframes of {frames}"
    );
    assert!(med < 2.0, "median reprojection error {med} px");
    assert!(ratio > 0.9, "RANSAC inlier ratio {ratio}");
    assert!(occupancy > 0.35, "mean grid occupancy {occupancy}");
    assert!(keyframes >= 2 && keyframes < frames, "{keyframes} keyframes of {frames}");
}

/// `for_image_width`: unchanged from 320 px up; at 160 px the pixel sizes halve (with their
/// floors), at most 3 levels, and the small-image tracking settings.
#[test]
fn front_end_for_image_width() {
    let d = FrontEndConfig { grid_cell_px: 16, min_corner_score: 0.5, ..FrontEndConfig::default() };
    assert_eq!(d.clone().for_image_width(320), d);
    assert_eq!(d.clone().for_image_width(640), d);
    let s = d.clone().for_image_width(160);
    assert_eq!(
        (s.grid_cell_px, s.min_distance_px, s.border_px, s.pyramid_levels),
        (8, d.min_distance_px / 2.0, (d.border_px as f64 / 2.0).round() as usize, 3)
    );
    assert_eq!((s.fb_max_error_px, s.template_max_shift_px, s.klt_half_window, s.min_features_ok), (1.0, 2.0, 6, 6));
    assert_eq!((s.min_corner_score, s.max_features), (0.5, d.max_features));
    // The floors at a tiny width.
    let t = d.clone().for_image_width(32);
    assert_eq!((t.grid_cell_px, t.min_distance_px, t.border_px), (8, 4.0, 4));
}
