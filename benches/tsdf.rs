//! chiro-tsdf benches: per-frame integration of 640×480 RGB-D frames (7-Scenes, or a synthetic
//! room when the data is absent) by the projective per-block integrator and the merged (packaged
//! raycasting) integrator against the simple per-pixel reference, at 2 and 5 cm, on 1 and 2 threads; meshing of the changed blocks per frame;
//! the ESDF update per frame. Memory per block is printed.
//!
//! `cargo bench --bench tsdf -- --warm-up-time 1 --measurement-time 3`
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use chiro_tsdf::{
    Depth, DepthFrame, Esdf, EsdfConfig, FreeSpace, MergedIntegrator, Mesher, ProjectiveIntegrator,
    ReferenceIntegrator, TsdfConfig, VolumetricMap,
};
use chiro_types::{Camera, DepthMm, ImageView, PinholeCamera, Rgb8, Stamp, Transform, World};
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};

const W: u32 = 640;
const H: u32 = 480;
/// Frames loaded and cycled through.
const FRAMES: usize = 12;

struct Frame {
    depth: Vec<u8>,
    color: Vec<u8>,
    pose: Transform<World, Camera>,
}

fn camera() -> PinholeCamera {
    PinholeCamera::new(W, H, 585.0, 585.0, 320.0, 240.0).unwrap()
}

fn data_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("CHIRO_DATA_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"))
        .join("rgbd-7scenes");
    dir.join("camera-intrinsics.txt").exists().then_some(dir)
}

/// 7-Scenes frames 0, 10, 20, … (every 10th stored frame), or a synthetic room.
fn load_frames() -> (Vec<Frame>, &'static str) {
    if let Some(dir) = data_dir() {
        let frames = (0..FRAMES)
            .map(|i| {
                let stem = format!("{:06}", 20 * i);
                let text = std::fs::read_to_string(dir.join(format!("frame-{stem}.pose.txt"))).unwrap();
                let m: Vec<f64> = text.split_whitespace().map(|t| t.parse().unwrap()).collect();
                let pose = Transform::from_row_major_4x4(&m.try_into().unwrap()).unwrap();
                let depth = image::open(dir.join(format!("frame-{stem}.depth.png"))).unwrap().into_luma16();
                let color = image::open(dir.join(format!("frame-{stem}.color.jpg"))).unwrap().into_rgb8();
                Frame {
                    depth: depth.as_raw().iter().flat_map(|d| d.to_le_bytes()).collect(),
                    color: color.into_raw(),
                    pose,
                }
            })
            .collect();
        return (frames, "7-Scenes");
    }
    eprintln!("rgbd-7scenes not found: benchmarking a synthetic room");
    let frames = (0..FRAMES)
        .map(|i| {
            let yaw = i as f64 * 0.05;
            let pose = Transform::from_parts(
                nalgebra::Vector3::new(0.0, 0.0, 0.0),
                nalgebra::UnitQuaternion::from_euler_angles(0.0, yaw, 0.0),
            );
            let mut depth = Vec::with_capacity((W * H * 2) as usize);
            for y in 0..H {
                for x in 0..W {
                    // A wall 2.5 m ahead with a 20 cm bump pattern.
                    let z = 2.5 + 0.2 * ((f64::from(x) * 0.02).sin() * (f64::from(y) * 0.03).cos());
                    depth.extend_from_slice(&((z * 1000.0) as u16).to_le_bytes());
                }
            }
            Frame { depth, color: vec![128; (W * H * 3) as usize], pose }
        })
        .collect();
    (frames, "synthetic")
}

fn view(f: &Frame, i: usize) -> DepthFrame<'_> {
    DepthFrame {
        depth: Depth::Mm(ImageView::<DepthMm>::tight(W, H, &f.depth).unwrap()),
        color: Some(ImageView::<Rgb8>::tight(W, H, &f.color).unwrap()),
        camera: camera(),
        world_from_camera: f.pose,
        stamp: Stamp::from_nanos(i as i64 * 33_333_333),
    }
}

fn cfg(voxel_m: f64) -> TsdfConfig {
    TsdfConfig {
        voxel_size_m: voxel_m,
        truncation_m: 4.0 * voxel_m,
        max_ray_length_m: 4.0,
        free_space: FreeSpace::AllocatedBlocks,
        ..TsdfConfig::default()
    }
}

fn pool(threads: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap()
}

/// Which integrator a bench runs.
#[derive(Clone, Copy)]
enum Which {
    Projective,
    Merged,
    Reference,
}

fn bench_integrator(
    group: &mut criterion::BenchmarkGroup<'_, criterion::measurement::WallTime>,
    frames: &[Frame],
    which: Which,
    cfg: &TsdfConfig,
    threads: usize,
    name: &str,
) {
    let p = pool(threads);
    group.bench_function(BenchmarkId::new(name, format!("{threads}t")), |b| {
        let mut map = VolumetricMap::new(cfg.clone()).unwrap();
        let mut pi = ProjectiveIntegrator::new(cfg.clone());
        let mut mi = MergedIntegrator::new(cfg.clone());
        let mut ri = ReferenceIntegrator::new(cfg.clone());
        let mut i = 0;
        b.iter(|| {
            let f = &frames[i % frames.len()];
            let v = view(f, i);
            p.install(|| match which {
                Which::Projective => pi.integrate(&mut map, &v, None).unwrap(),
                Which::Merged => mi.integrate(&mut map, &v, None).unwrap(),
                Which::Reference => ri.integrate(&mut map, &v, None).unwrap(),
            });
            i += 1;
        });
    });
}

fn integration(c: &mut Criterion) {
    let (frames, source) = load_frames();
    for voxel_m in [0.02f64, 0.05] {
        let cm = (voxel_m * 100.0).round() as u32;
        let mut group = c.benchmark_group(format!("tsdf_integrate_640x480_{cm}cm_{source}"));
        group.sample_size(10);
        // Band only: the per-pixel reference (the baseline; sequential) against the two fast ones.
        let band = TsdfConfig { free_space: FreeSpace::Band, ..cfg(voxel_m) };
        bench_integrator(&mut group, &frames, Which::Reference, &band, 1, "reference_band");
        bench_integrator(&mut group, &frames, Which::Merged, &band, 2, "merged_band");
        for threads in [1usize, 2] {
            bench_integrator(&mut group, &frames, Which::Projective, &band, threads, "projective_band");
        }
        // Free space inside existing blocks (Open3D's semantics; what `chiro fuse` uses).
        let allocated = cfg(voxel_m);
        for threads in [1usize, 2] {
            bench_integrator(&mut group, &frames, Which::Merged, &allocated, threads, "merged_allocated");
            bench_integrator(&mut group, &frames, Which::Projective, &allocated, threads, "projective_allocated");
        }
        group.finish();
    }

    // Memory per block (printed, not timed): the map after all frames at 2 cm.
    let mut map = VolumetricMap::new(cfg(0.02)).unwrap();
    let mut integ = ProjectiveIntegrator::new(cfg(0.02));
    for (i, f) in frames.iter().enumerate() {
        integ.integrate(&mut map, &view(f, i), None).unwrap();
    }
    let blocks = map.tsdf().block_count();
    eprintln!(
        "memory: {} blocks at 2 cm after {} frames, {:.0} B per block ({:.1} MiB)",
        blocks,
        frames.len(),
        map.tsdf().memory_bytes() as f64 / blocks as f64,
        map.tsdf().memory_bytes() as f64 / (1024.0 * 1024.0)
    );
}

fn meshing_and_esdf(c: &mut Criterion) {
    let (frames, source) = load_frames();
    let mut group = c.benchmark_group(format!("tsdf_per_frame_{source}"));
    group.sample_size(10);
    let p = pool(2);
    group.bench_function("mesh_changed_blocks_2cm_2t", |b| {
        let mut map = VolumetricMap::new(cfg(0.02)).unwrap();
        let mut integ = ProjectiveIntegrator::new(cfg(0.02));
        let mut mesher = Mesher::default();
        let mut i = 0;
        b.iter_custom(|iters| {
            let mut t = Duration::ZERO;
            for _ in 0..iters {
                let f = &frames[i % frames.len()];
                p.install(|| integ.integrate(&mut map, &view(f, i), None).unwrap());
                let t0 = Instant::now();
                p.install(|| mesher.update(map.tsdf(), None));
                t += t0.elapsed();
                i += 1;
            }
            t
        });
    });
    // The ESDF needs carved free space; 5 cm, within 3 m of the camera.
    let esdf_cfg = TsdfConfig { free_space: FreeSpace::Carve, ..cfg(0.05) };
    // Full recomputation of the region (the baseline) against the incremental update.
    for (incremental, max_m) in [(false, 2.0f32), (true, 2.0), (false, 0.5), (true, 0.5)] {
        let kind = if incremental { "incremental" } else { "full" };
        let name = format!("esdf_{kind}_5cm_3m_max{max_m}m");
        group.bench_function(name, |b| {
            let mut map = VolumetricMap::new(esdf_cfg.clone()).unwrap();
            let mut integ = ProjectiveIntegrator::new(esdf_cfg.clone());
            let mut esdf = Esdf::new(EsdfConfig { max_distance_m: max_m, ..EsdfConfig::default() }, 0.05);
            let mut i = 0;
            b.iter_custom(|iters| {
                let mut t = Duration::ZERO;
                for _ in 0..iters {
                    let f = &frames[i % frames.len()];
                    p.install(|| integ.integrate(&mut map, &view(f, i), None).unwrap());
                    let center = nalgebra::Point3::from(f.pose.translation());
                    let t0 = Instant::now();
                    if incremental {
                        esdf.update_incremental(map.tsdf(), &center, 3.0);
                    } else {
                        esdf.update(map.tsdf(), &center, 3.0);
                    }
                    t += t0.elapsed();
                    i += 1;
                }
                t
            });
        });
    }
    group.finish();
}

criterion_group!(benches, integration, meshing_and_esdf);
criterion_main!(benches);
