//! Real RGB-D frames mapped through `chiro run`: the first 7-Scenes frames imported
//! (`chiro import rgbd-folder`), run with `configs/rgbd-7scenes-map.toml` (poses from the log's
//! ground-truth channel, segnet, the semantic TSDF and the scene graph), the mesh exported
//! (`chiro export mesh`) and checked against the depth images themselves, back-projected here
//! with the same ground-truth poses and intrinsics read from the data folder (not from the log):
//! the mesh's vertices lie on the measured surfaces (accuracy) and the measured surfaces are
//! covered by the mesh (completeness).
#![allow(clippy::expect_used, clippy::unwrap_used)]

mod common;

use common::{ok, repo, s, scenes};

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use nalgebra::{Matrix4, Vector3, Vector4};

/// Frames imported (of the 300): enough for a desk corner, short enough for a debug test.
const FRAMES: usize = 40;
/// Every how many pixels (both ways) the depth images are back-projected for the oracle.
const STRIDE_PX: u32 = 4;
/// The depth range the map takes (`configs/rgbd-7scenes-map.toml`: `min_ray_length_m`,
/// `max_ray_length_m`).
const DEPTH_RANGE_M: (f64, f64) = (0.1, 4.0);

/// Whitespace-separated numbers of a text file.
fn numbers(path: &Path) -> Vec<f64> {
    std::fs::read_to_string(path).unwrap().split_whitespace().map(|v| v.parse().unwrap()).collect()
}

/// Vertex positions and colours of a binary little-endian PLY as `chiro export mesh` writes it
/// (x, y, z float; red, green, blue uchar), read by its header.
fn ply_vertices(path: &Path) -> Vec<([f64; 3], [u8; 3])> {
    let bytes = std::fs::read(path).unwrap();
    let end = bytes.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
    let header = std::str::from_utf8(&bytes[..end]).unwrap();
    assert!(header.contains("binary_little_endian"), "{header}");
    let props: Vec<&str> = header
        .lines()
        .skip_while(|l| !l.starts_with("element vertex"))
        .skip(1)
        .take_while(|l| l.starts_with("property"))
        .collect();
    assert_eq!(
        props,
        [
            "property float x",
            "property float y",
            "property float z",
            "property uchar red",
            "property uchar green",
            "property uchar blue"
        ],
        "vertex layout"
    );
    let n: usize = header.lines().find_map(|l| l.strip_prefix("element vertex ")).unwrap().trim().parse().unwrap();
    (0..n)
        .map(|i| {
            let v = &bytes[end + i * 15..end + i * 15 + 15];
            let f = |k: usize| f64::from(f32::from_le_bytes(v[4 * k..4 * k + 4].try_into().unwrap()));
            ([f(0), f(1), f(2)], [v[12], v[13], v[14]])
        })
        .collect()
}

/// Points in cells of `cell_m`: the nearest point within `cell_m` of a query, exactly.
struct Grid {
    cell_m: f64,
    cells: HashMap<[i32; 3], Vec<Vector3<f64>>>,
}

impl Grid {
    fn new(cell_m: f64, points: impl IntoIterator<Item = Vector3<f64>>) -> Self {
        let mut g = Grid { cell_m, cells: HashMap::new() };
        for p in points {
            g.cells.entry(g.key(&p)).or_default().push(p);
        }
        g
    }

    fn key(&self, p: &Vector3<f64>) -> [i32; 3] {
        [0, 1, 2].map(|k| (p[k] / self.cell_m).floor() as i32)
    }

    /// Distance to the nearest point if it is within `cell_m`.
    fn nearest_m(&self, q: &Vector3<f64>) -> Option<f64> {
        let k = self.key(q);
        let mut best = f64::INFINITY;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(ps) = self.cells.get(&[k[0] + dx, k[1] + dy, k[2] + dz]) {
                        for p in ps {
                            best = best.min((p - q).norm());
                        }
                    }
                }
            }
        }
        (best <= self.cell_m).then_some(best)
    }
}

/// The depth images of the first `FRAMES` frames (by name, as the import takes them) in world coordinates, every `STRIDE_PX`th
/// pixel, by the folder's own intrinsics and `world_from_camera` poses.
fn back_projected(dir: &Path) -> Vec<Vector3<f64>> {
    let k = numbers(&dir.join("camera-intrinsics.txt"));
    let (fx, fy, cx, cy) = (k[0], k[4], k[2], k[5]);
    let mut stems: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.unwrap().file_name().to_str()?.strip_suffix(".pose.txt").map(|n| dir.join(n)))
        .collect();
    stems.sort();
    assert!(stems.len() >= FRAMES, "{} frames in {}", stems.len(), dir.display());
    let mut points = Vec::new();
    for stem in &stems[..FRAMES] {
        let pose = Matrix4::from_row_slice(&numbers(&stem.with_extension("pose.txt")));
        let depth = image::open(stem.with_extension("depth.png")).unwrap().into_luma16();
        for v in (0..depth.height()).step_by(STRIDE_PX as usize) {
            for u in (0..depth.width()).step_by(STRIDE_PX as usize) {
                let mm = depth.get_pixel(u, v).0[0];
                let z = f64::from(mm) * 1e-3;
                if mm == 0 || mm == u16::MAX || z < DEPTH_RANGE_M.0 || z > DEPTH_RANGE_M.1 {
                    continue;
                }
                let c = Vector4::new((f64::from(u) - cx) * z / fx, (f64::from(v) - cy) * z / fy, z, 1.0);
                points.push((pose * c).xyz());
            }
        }
    }
    points
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

#[test]
fn seven_scenes_frames_mapped_through_chiro_run_match_their_depth() {
    let Some(dir) = scenes() else {
        eprintln!("SKIP: rgbd-7scenes not found (set CHIRO_DATA_DIR)");
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let (log, out) = (tmp.path().join("log.mcap"), tmp.path().join("out.mcap"));
    let (ply, hsg) = (tmp.path().join("mesh.ply"), tmp.path().join("hsg.json"));
    let mut config = repo().join("configs/rgbd-7scenes-map.toml");
    let segnet = match chiro_segnet::ort_dylib::locate_from_search_roots() {
        Ok(_) => true,
        Err(e) => {
            eprintln!("SKIP (segnet part): ONNX Runtime not found, mapping without labels: {e}");
            let text = std::fs::read_to_string(&config).unwrap();
            config = tmp.path().join("no-segnet.toml");
            let text = text.replace("[segnet]\nenabled = true", "[segnet]\nenabled = false");
            assert!(text.contains("[segnet]\nenabled = false"), "the config's segnet table starts with enabled");
            std::fs::write(&config, text).unwrap();
            false
        }
    };
    ok(&["import", "rgbd-folder", s(&dir), "-o", s(&log), "--max-frames", &FRAMES.to_string()]);
    let summary = ok(&["run", s(&log), "-o", s(&out), "-c", s(&config), "--pace", "lockstep"]);
    eprintln!("{summary}");
    assert!(summary.contains(&format!("stage pose: {FRAMES} processed")), "{summary}");
    if segnet {
        assert!(summary.contains(&format!("stage segnet: {FRAMES} processed, 0 dropped")), "{summary}");
    }
    ok(&["export", "mesh", s(&out), "-o", s(&ply)]);
    ok(&["export", "hsg", s(&out), "-o", s(&hsg)]);

    let mesh = ply_vertices(&ply);
    let measured = back_projected(&dir);
    assert!(mesh.len() > 5_000 && measured.len() > 100_000, "{} vertices, {} points", mesh.len(), measured.len());

    // Accuracy: each vertex to the nearest measured point (within 5 cm; farther counts as
    // infinitely far in the quantiles).
    let measured_grid = Grid::new(0.05, measured.iter().copied());
    let mut d: Vec<f64> =
        mesh.iter().map(|(p, _)| measured_grid.nearest_m(&Vector3::from(*p)).unwrap_or(f64::INFINITY)).collect();
    d.sort_by(f64::total_cmp);
    let (median, p90) = (quantile(&d, 0.5), quantile(&d, 0.9));
    let far_share = d.iter().filter(|x| x.is_infinite()).count() as f64 / d.len() as f64;
    // Completeness: each measured point (every 2nd) to the nearest vertex within 4 cm.
    let mesh_grid = Grid::new(0.05, mesh.iter().map(|(p, _)| Vector3::from(*p)));
    let sample: Vec<&Vector3<f64>> = measured.iter().step_by(2).collect();
    let covered = sample.iter().filter(|q| mesh_grid.nearest_m(q).is_some_and(|x| x <= 0.04)).count();
    let covered_share = covered as f64 / sample.len() as f64;
    let colours: std::collections::BTreeSet<[u8; 3]> = mesh.iter().map(|(_, c)| *c).collect();
    eprintln!(
        "7-Scenes {FRAMES} frames through chiro run: {} vertices, {} colours; vertex to measured depth: median {:.1} mm, \
         90 % {:.1} mm, {:.2} % beyond 5 cm; measured points within 4 cm of the mesh: {:.1} %",
        mesh.len(),
        colours.len(),
        median * 1e3,
        p90 * 1e3,
        far_share * 100.0,
        covered_share * 100.0
    );
    // Measured: median 3.8 mm, 90 % 27 mm, 4.8 % beyond 5 cm, 95 % covered (every 4th pixel;
    // every 2nd: 2.4 mm, 23 mm, 4.1 %). Open3D 0.20's VoxelBlockGrid on the same frames and
    // settings scores 2.6 mm, 27 mm, 4.7 %, 99 % against every 2nd pixel: the vertices beyond
    // 5 cm are the surfaces either TSDF extends past the edges of what was seen. The bounds
    // leave margin.
    assert!(median < 0.006, "median vertex distance {median} m");
    assert!(p90 < 0.035, "90th percentile vertex distance {p90} m");
    assert!(far_share < 0.08, "{far_share} of the vertices are more than 5 cm from any measured point");
    assert!(covered_share > 0.90, "only {covered_share} of the measured surface is meshed");
    if segnet {
        assert!(colours.len() > 1, "the mesh carries segnet's labels as colours");
    }
    open3d_cross_check(&dir, &ply);

    // The scene graph of the map: chiro HSG JSON with its layers.
    let g: serde_json::Value = serde_json::from_slice(&std::fs::read(&hsg).unwrap()).unwrap();
    assert_eq!(g["format"], "chiro-hsg");
    assert!(g["layers"].as_array().is_some_and(|l| l.len() >= 4), "{}", g["layers"]);
}

/// With the project `.venv` (Open3D): chiro-tsdf's Open3D oracle script fuses the same frames
/// with Open3D's VoxelBlockGrid at the config's voxel size, truncation and depth range and
/// measures chiro's mesh against Open3D's.
fn open3d_cross_check(dir: &Path, ply: &Path) {
    let python = repo().join(".venv/bin/python");
    let script = repo().join("crates/tsdf/tests/oracle/open3d_fuse.py");
    let has_open3d = python.is_file()
        && Command::new(&python).args(["-c", "import open3d"]).output().is_ok_and(|o| o.status.success());
    if !has_open3d {
        eprintln!("SKIP (Open3D cross-check): no .venv with open3d");
        return;
    }
    let mut stems: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| {
            let name = e.unwrap().file_name().into_string().ok()?;
            Some(name.strip_prefix("frame-")?.strip_suffix(".pose.txt")?.to_owned())
        })
        .collect();
    stems.sort();
    stems.truncate(FRAMES);
    let out = Command::new(&python)
        .arg(&script)
        .arg(dir)
        .arg(ply)
        .args(["0.04", "0.12", "4.0"])
        .args(&stems)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}{}", String::from_utf8_lossy(&out.stderr));
    eprintln!("Open3D cross-check: {text}");
    let j: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
    // Measured: chiro to Open3D median 2.9 mm, 98.5 % of chiro's vertices within a voxel of
    // Open3D's mesh.
    let (median, within) =
        (j["chiro_to_open3d"]["median"].as_f64().unwrap(), j["chiro_to_open3d"]["within_voxel"].as_f64().unwrap());
    assert!(median < 0.01 && within > 0.95, "chiro's mesh against Open3D's: {j}");
}
