//! Times the incremental ESDF update against a full recomputation, side by side on the same frames
//! (dev aid): `cargo run -p chiro-tsdf --release --example esdf_timing -- <rgbd-7scenes dir>
//! [frames]`. Stored frames 0, STEP, 2·STEP, … (STEP env, default 1: consecutive stored frames,
//! every 2nd camera frame) are fused at VOXEL (default 0.05 m) with carved free space; after
//! each, one ESDF is updated incrementally and another recomputed over the same region (within
//! RADIUS m, default 3, of the camera) with MAX_DISTANCE (default 0.5 m); their distances are
//! compared voxel by voxel and both times printed. Then one small change, timed the same way: the
//! next stored frame with depth only in a central WINDOW×WINDOW pixel square (default 80).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Instant;

use chiro_tsdf::{Depth, DepthFrame, Esdf, EsdfConfig, FreeSpace, ProjectiveIntegrator, TsdfConfig, VolumetricMap};
use chiro_types::{DepthMm, ImageView, PinholeCamera, Stamp, Transform};

fn env_or<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn main() {
    let mut args = std::env::args().skip(1);
    let dir = std::path::PathBuf::from(args.next().unwrap_or_else(|| "../shared/data/rgbd-7scenes".into()));
    let n: usize = args.next().map_or(30, |s| s.parse().unwrap());
    let step: usize = env_or("STEP", 1);
    let voxel_m: f64 = env_or("VOXEL", 0.05);
    let radius_m: f64 = env_or("RADIUS", 3.0);
    let max_m: f32 = env_or("MAX_DISTANCE", 0.5);
    let cam = PinholeCamera::new(640, 480, 585.0, 585.0, 320.0, 240.0).unwrap();
    let cfg = TsdfConfig {
        voxel_size_m: voxel_m,
        truncation_m: 4.0 * voxel_m,
        max_ray_length_m: 4.0,
        free_space: FreeSpace::Carve,
        ..TsdfConfig::default()
    };
    let ecfg = EsdfConfig { max_distance_m: max_m, ..EsdfConfig::default() };
    let mut map = VolumetricMap::new(cfg.clone()).unwrap();
    let mut integ = ProjectiveIntegrator::new(cfg);
    let mut inc = Esdf::new(ecfg, voxel_m);
    let mut full = Esdf::new(ecfg, voxel_m);
    let (mut t_inc, mut t_full) = (Vec::new(), Vec::new());
    let window: usize = env_or("WINDOW", 80);
    println!("voxel {voxel_m} m, max distance {max_m} m, radius {radius_m} m, stored-frame step {step}");
    for i in 0..=n {
        let small = i == n;
        let stem = format!("{:06}", 2 * step * i);
        let text = std::fs::read_to_string(dir.join(format!("frame-{stem}.pose.txt"))).unwrap();
        let m: Vec<f64> = text.split_whitespace().map(|t| t.parse().unwrap()).collect();
        let pose = Transform::from_row_major_4x4(&m.try_into().unwrap()).unwrap();
        let depth = image::open(dir.join(format!("frame-{stem}.depth.png"))).unwrap().into_luma16();
        let (x0, y0) = (320 - window.min(640) / 2, 240 - window.min(480) / 2);
        let keep =
            |p: usize| !small || ((x0..x0 + window).contains(&(p % 640)) && (y0..y0 + window).contains(&(p / 640)));
        let bytes: Vec<u8> = depth
            .as_raw()
            .iter()
            .enumerate()
            .flat_map(|(p, d)| if keep(p) { d.to_le_bytes() } else { [0, 0] })
            .collect();
        let f = DepthFrame {
            depth: Depth::Mm(ImageView::<DepthMm>::tight(640, 480, &bytes).unwrap()),
            color: None,
            camera: cam,
            world_from_camera: pose,
            stamp: Stamp::from_nanos(i as i64),
        };
        integ.integrate(&mut map, &f, None).unwrap();
        let center = nalgebra::Point3::from(pose.translation());
        let t0 = Instant::now();
        let st = inc.update_incremental(map.tsdf(), &center, radius_m);
        let dt_inc = t0.elapsed().as_secs_f64() * 1e3;
        let t0 = Instant::now();
        let region = full.update(map.tsdf(), &center, radius_m);
        let dt_full = t0.elapsed().as_secs_f64() * 1e3;
        let mut differ = 0usize;
        for (k, b) in full.layer().sorted_blocks() {
            for (lin, v) in b.voxels().iter().enumerate() {
                let g = k.voxel([lin % 8, (lin / 8) % 8, lin / 64]);
                let mine = inc.layer().voxel(g).copied().unwrap_or_default();
                differ += usize::from(mine.observed != v.observed || (v.observed && mine.distance_m != v.distance_m));
            }
        }
        if small {
            println!(
                "small change (frame {i}, depth in a {window}x{window} px window only): incremental {dt_inc:.2} ms ({} changed, {} recomputed of {} region blocks), full {dt_full:.2} ms: {:.2}x, {differ} voxels differ",
                st.changed_blocks,
                st.recomputed_blocks,
                st.region_blocks,
                dt_inc / dt_full
            );
            break;
        }
        println!(
            "frame {i:3}: incremental {dt_inc:7.2} ms ({} changed, {} recomputed of {} region blocks), full {dt_full:7.2} ms ({region} blocks), {differ} voxels differ",
            st.changed_blocks, st.recomputed_blocks, st.region_blocks
        );
        // The first frame builds the field from nothing in both.
        if i > 0 {
            t_inc.push(dt_inc);
            t_full.push(dt_full);
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
    };
    let (si, sf) = (t_inc.iter().sum::<f64>(), t_full.iter().sum::<f64>());
    println!(
        "frames 1..{n}: incremental median {:.2} ms, full median {:.2} ms; totals {si:.1} / {sf:.1} ms: incremental takes {:.2}x the full recomputation's time",
        median(&mut t_inc),
        median(&mut t_full),
        si / sf
    );
}
