//! Times the integrators on 7-Scenes frames (dev aid): `cargo run -p chiro-tsdf --release
//! --example fuse_timing -- <rgbd-7scenes dir> [frames]`.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Instant;

use chiro_tsdf::{Depth, DepthFrame, FreeSpace, MergedIntegrator, ReferenceIntegrator, TsdfConfig, VolumetricMap};
use chiro_types::{DepthMm, ImageView, PinholeCamera, Stamp, Transform};

fn main() {
    let mut args = std::env::args().skip(1);
    let dir = std::path::PathBuf::from(args.next().unwrap_or_else(|| "../shared/data/rgbd-7scenes".into()));
    let n: usize = args.next().map_or(10, |s| s.parse().unwrap());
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
            voxel_size_m: 0.02,
            truncation_m: 0.08,
            max_ray_length_m: 4.0,
            free_space,
            ..TsdfConfig::default()
        };
        for merged in [true, false] {
            let mut map = VolumetricMap::new(cfg.clone()).unwrap();
            let mut mi = MergedIntegrator::new(cfg.clone());
            let mut ri = ReferenceIntegrator::new(cfg.clone());
            let t0 = Instant::now();
            let mut rays = 0;
            for (i, (d, pose)) in frames.iter().enumerate() {
                let f = DepthFrame {
                    depth: Depth::Mm(ImageView::<DepthMm>::tight(640, 480, d).unwrap()),
                    color: None,
                    camera: cam,
                    world_from_camera: *pose,
                    stamp: Stamp::from_nanos(i as i64),
                };
                let s = if merged { mi.integrate(&mut map, &f, None) } else { ri.integrate(&mut map, &f, None) };
                rays += s.unwrap().rays;
            }
            let ms = t0.elapsed().as_secs_f64() * 1e3 / n as f64;
            println!(
                "{name:9} {:9}: {ms:7.1} ms/frame, {} rays/frame, {} blocks",
                if merged { "merged" } else { "reference" },
                rays / n,
                map.tsdf().block_count()
            );
        }
    }
}
