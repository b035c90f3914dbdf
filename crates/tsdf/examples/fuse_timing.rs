//! Times the integrators on 7-Scenes frames (dev aid): `cargo run -p chiro-tsdf --release
//! --example fuse_timing -- <rgbd-7scenes dir> [frames]`.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Instant;

use chiro_tsdf::{
    Depth, DepthFrame, FreeSpace, MergedIntegrator, ProjectiveIntegrator, ReferenceIntegrator, TsdfConfig,
    VolumetricMap,
};
use chiro_types::{DepthMm, ImageView, PinholeCamera, Stamp, Transform};

/// CPU time of all the process's threads, ns (Linux /proc; 0 elsewhere): under a loaded machine
/// this is what the work costs, whatever the wall clock says.
fn cpu_ns() -> u64 {
    let Ok(dir) = std::fs::read_dir("/proc/self/task") else { return 0 };
    dir.filter_map(|e| std::fs::read_to_string(e.ok()?.path().join("schedstat")).ok())
        .filter_map(|s| s.split_whitespace().next()?.parse::<u64>().ok())
        .sum()
}

fn main() {
    let mut args = std::env::args().skip(1);
    let dir = std::path::PathBuf::from(args.next().unwrap_or_else(|| "../shared/data/rgbd-7scenes".into()));
    let n: usize = args.next().map_or(10, |s| s.parse().unwrap());
    // VOXEL (m, default 0.02; truncation 4 voxels), ONLY (projective|merged|reference),
    // FREE (band|allocated|carve), SKIP_REFERENCE select what runs.
    let voxel_m: f64 = std::env::var("VOXEL").ok().and_then(|v| v.parse().ok()).unwrap_or(0.02);
    // REPEAT (default 1): passes over the frames into the same map (steady state, for profiling).
    let repeat: usize = std::env::var("REPEAT").ok().and_then(|v| v.parse().ok()).unwrap_or(1);
    let cam = PinholeCamera::new(640, 480, 585.0, 585.0, 320.0, 240.0).unwrap();
    let frames: Vec<(Vec<u8>, Transform<_, _>)> = (0..n)
        .map(|i| {
            let stem = format!("{:06}", 20 * i);
            let text = std::fs::read_to_string(dir.join(format!("frame-{stem}.pose.txt"))).unwrap();
            let m: Vec<f64> = text.split_whitespace().map(|t| t.parse().unwrap()).collect();
            let depth = image::open(dir.join(format!("frame-{stem}.depth.png"))).unwrap().into_luma16();
            let bytes = depth.as_raw().iter().flat_map(|d| d.to_le_bytes()).collect();
            (bytes, Transform::from_row_major_4x4(&m.try_into().unwrap()).unwrap())
        })
        .collect();
    for (name, free_space) in
        [("band", FreeSpace::Band), ("allocated", FreeSpace::AllocatedBlocks), ("carve", FreeSpace::Carve)]
    {
        let cfg = TsdfConfig {
            voxel_size_m: voxel_m,
            truncation_m: 4.0 * voxel_m,
            max_ray_length_m: 4.0,
            free_space,
            ..TsdfConfig::default()
        };
        for which in ["projective", "merged", "reference"] {
            if which == "reference" && std::env::var_os("SKIP_REFERENCE").is_some() {
                continue;
            }
            if std::env::var("ONLY").is_ok_and(|o| o != which) || std::env::var("FREE").is_ok_and(|o| o != name) {
                continue;
            }
            let mut map = VolumetricMap::new(cfg.clone()).unwrap();
            let mut mi = MergedIntegrator::new(cfg.clone());
            let mut pi = ProjectiveIntegrator::new(cfg.clone());
            let mut ri = ReferenceIntegrator::new(cfg.clone());
            let t0 = Instant::now();
            let c0 = cpu_ns();
            let mut rays = 0;
            for (i, (d, pose)) in frames.iter().cycle().take(n * repeat).enumerate() {
                let f = DepthFrame {
                    depth: Depth::Mm(ImageView::<DepthMm>::tight(640, 480, d).unwrap()),
                    color: None,
                    camera: cam,
                    world_from_camera: *pose,
                    stamp: Stamp::from_nanos(i as i64),
                };
                let s = match which {
                    "projective" => pi.integrate(&mut map, &f, None),
                    "merged" => mi.integrate(&mut map, &f, None),
                    _ => ri.integrate(&mut map, &f, None),
                };
                let s = s.unwrap();
                rays += s.rays;
                if std::env::var_os("STATS").is_some() {
                    eprintln!("frame {i}: blocks touched {}, voxels updated {}", s.blocks_touched, s.voxels_updated);
                }
            }
            let ms = t0.elapsed().as_secs_f64() * 1e3 / (n * repeat) as f64;
            let cpu_ms = (cpu_ns() - c0) as f64 * 1e-6 / (n * repeat) as f64;
            if std::env::var_os("STATS").is_some() {
                // A checksum of the whole volume: changes that must not alter results are checked with it.
                let mut h = 0xcbf2_9ce4_8422_2325u64;
                for (k, b) in map.tsdf().sorted_blocks() {
                    for v in b.voxels().iter() {
                        for x in [k.x as u32, k.y as u32, k.z as u32, v.sdf_m.to_bits(), v.weight.to_bits()] {
                            h = (h ^ u64::from(x)).wrapping_mul(0x100_0000_01b3);
                        }
                    }
                }
                eprintln!("volume checksum {h:016x}");
            }
            println!(
                "{name:9} {which:10}: {ms:7.1} ms/frame wall, {cpu_ms:7.1} ms/frame CPU, {} rays/frame, {} blocks",
                rays / (n * repeat),
                map.tsdf().block_count()
            );
        }
    }
}
