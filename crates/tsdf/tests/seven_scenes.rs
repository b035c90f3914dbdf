//! Real data: 7-Scenes frames fused by chiro-tsdf, checked against Open3D's VoxelBlockGrid fused
//! from the same frames with the same voxel size, truncation and depth range (the oracle script
//! `tests/oracle/open3d_fuse.py`, run with `<repo>/.venv/bin/python` when it has `open3d`).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};

use chiro_tsdf::{
    Depth, DepthFrame, FreeSpace, MergedIntegrator, Mesher, PlyFormat, ProjectiveIntegrator, TsdfConfig, VolumetricMap,
    write_ply,
};
use chiro_types::{DepthMm, ImageView, PinholeCamera, Stamp, Transform};

fn data_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("CHIRO_DATA_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"))
        .join("rgbd-7scenes");
    dir.join("camera-intrinsics.txt").exists().then_some(dir)
}

fn numbers(path: &Path) -> Vec<f64> {
    std::fs::read_to_string(path).unwrap().split_whitespace().map(|t| t.parse().unwrap()).collect()
}

const VOXEL_M: f64 = 0.02;
const TRUNC_M: f64 = 0.08;
const MAX_DEPTH_M: f64 = 4.0;
/// Every 15th stored frame (every 30th of the sequence): 20 frames, so the debug test stays fast
/// (PNG decoding is unoptimised in the dev profile; color is left out for the same reason).
const STEP: usize = 15;

#[test]
fn seven_scenes_mesh_matches_open3d() {
    let Some(dir) = data_dir() else {
        println!("SKIPPED: no rgbd-7scenes under CHIRO_DATA_DIR or ../shared/data");
        return;
    };
    let k = numbers(&dir.join("camera-intrinsics.txt"));
    let cam = PinholeCamera::new(640, 480, k[0], k[4], k[2], k[5]).unwrap();
    let cfg = TsdfConfig {
        voxel_size_m: VOXEL_M,
        truncation_m: TRUNC_M,
        max_ray_length_m: MAX_DEPTH_M,
        free_space: FreeSpace::AllocatedBlocks,
        ..TsdfConfig::default()
    };
    let mut map = VolumetricMap::new(cfg.clone()).unwrap();
    let mut integ = MergedIntegrator::new(cfg.clone());
    // The fast (projective) integrator fused from the same frames is checked the same way.
    let mut pmap = VolumetricMap::new(cfg.clone()).unwrap();
    let mut pinteg = ProjectiveIntegrator::new(cfg);
    let mut stems = Vec::new();
    let (mut decode_s, mut integrate_s) = (0.0, 0.0);
    for i in (0..300).step_by(STEP) {
        let stem = format!("{:06}", 2 * i);
        let pose: [f64; 16] = numbers(&dir.join(format!("frame-{stem}.pose.txt"))).try_into().unwrap();
        let t0 = std::time::Instant::now();
        let depth = image::open(dir.join(format!("frame-{stem}.depth.png"))).unwrap().into_luma16();
        decode_s += t0.elapsed().as_secs_f64();
        let bytes: Vec<u8> = depth.as_raw().iter().flat_map(|d| d.to_le_bytes()).collect();
        let frame = DepthFrame {
            depth: Depth::Mm(ImageView::<DepthMm>::tight(640, 480, &bytes).unwrap()),
            color: None,
            camera: cam,
            world_from_camera: Transform::from_row_major_4x4(&pose).unwrap(),
            stamp: Stamp::from_nanos(i as i64 * 66_666_667),
        };
        let t1 = std::time::Instant::now();
        let st = integ.integrate(&mut map, &frame, None).unwrap();
        integrate_s += t1.elapsed().as_secs_f64();
        pinteg.integrate(&mut pmap, &frame, None).unwrap();
        assert!(st.pixels_integrated > 100_000, "frame {stem}: {st:?}");
        stems.push(stem);
    }
    println!("{} frames: PNG decoding {decode_s:.1} s, integration {integrate_s:.1} s", stems.len());
    let tmp = tempfile::tempdir().unwrap();
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let python = repo.join(".venv/bin/python");
    let has_open3d =
        std::process::Command::new(&python).args(["-c", "import open3d"]).output().is_ok_and(|o| o.status.success());
    for (name, map) in [("merged", &map), ("projective", &pmap)] {
        let mut mesher = Mesher::default();
        mesher.update(map.tsdf(), None);
        let mesh = mesher.combined();
        assert!(mesh.triangles.len() > 100_000, "{name}: {}", mesh.triangles.len());
        let ply = tmp.path().join(format!("chiro-{name}.ply"));
        write_ply(std::fs::File::create(&ply).unwrap(), &mesh, PlyFormat::BinaryLittleEndian, false).unwrap();
        if let Some(keep) = std::env::var_os("CHIRO_TSDF_KEEP_PLY") {
            std::fs::copy(&ply, Path::new(&keep).with_extension(format!("{name}.ply"))).unwrap();
        }
        if !has_open3d {
            println!(
                "SKIPPED the Open3D comparison: {} cannot import open3d (pip install open3d-cpu)",
                python.display()
            );
            return;
        }
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/oracle/open3d_fuse.py");
        let out = std::process::Command::new(&python)
            .arg(&script)
            .arg(&dir)
            .arg(&ply)
            .args([VOXEL_M, TRUNC_M, MAX_DEPTH_M].map(|v| v.to_string()))
            .args(&stems)
            .env("OMP_NUM_THREADS", "2")
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let text = String::from_utf8_lossy(&out.stdout);
        println!("open3d oracle, {name}: {text}");
        let line = text.lines().last().unwrap();
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        let two_sided = v["two_sided_mean_m"].as_f64().unwrap();
        // The check: mean two-sided surface distance under one voxel.
        assert!(two_sided < VOXEL_M, "{name}: two-sided mean {two_sided} m");
        // Measured on 20 frames (merged): two-sided mean 5 mm (a quarter voxel); 96 % of chiro's
        // vertices within a voxel of Open3D's mesh and 98 % of Open3D's within a voxel of chiro's.
        assert!(two_sided < 0.5 * VOXEL_M, "{name}: two-sided mean {two_sided} m");
        assert!(v["open3d_to_chiro"]["within_voxel"].as_f64().unwrap() > 0.93, "{name}: {line}");
        assert!(v["chiro_to_open3d"]["within_voxel"].as_f64().unwrap() > 0.93, "{name}: {line}");
    }
}
