//! Golden regression tests of the `chiro demo` pipeline: short simulated flights (6 s, 0.2 m
//! voxels, the simulator's labels so that no ONNX Runtime is needed) played back in lock-step
//! through the estimators, the TSDF, the mesher and the scene-graph builder; their outputs are
//! compared with the committed files in `tests/golden/<case>/`:
//!
//! - `demo_6s`: 32×24, the map at the simulator's poses (`--map-poses truth`: at 32×24 the VIO
//!   has too few features), the LDMF window's trajectory `ldmf.tum`;
//! - `demo_6s_vio`: 160×120, the default `--map-poses estimate`: the map fused at the VIO's poses
//!   (in its odometry frame: the GNSS–VI alignment's first fit comes later than 6 s), the VIO's
//!   trajectory `vio.tum` and `ldmf.tum`.
//!
//! Each trajectory row must be within 1 mm (position) and 1e-5 (quaternion components) of the
//! golden one at the same time; `summary.json` holds the mesh (vertex and triangle counts within
//! 0.5 %, the vertex centroid within 5 mm) and the scene graph (vertex and edge counts per layer,
//! exactly).
//!
//! When a change of output is intended, regenerate the golden files with
//!
//! ```text
//! CHIRO_BLESS=1 cargo test --test demo_golden
//! ```
//!
//! and commit them with the change (the diff of `summary.json` shows what moved).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::Command;

/// Position tolerance of the trajectory rows, m.
const TUM_POSITION_TOL_M: f64 = 1e-3;
/// Quaternion component tolerance of the trajectory rows.
const TUM_QUATERNION_TOL: f64 = 1e-5;
/// Relative tolerance of the mesh vertex and triangle counts.
const MESH_COUNT_TOL: f64 = 0.005;
/// Tolerance of the mesh vertex centroid, m.
const MESH_CENTROID_TOL_M: f64 = 5e-3;

fn golden_dir(case: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden").join(case)
}

/// TUM rows (8 numbers each), comments skipped.
fn read_tum(path: &Path) -> Vec<[f64; 8]> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| {
            let v: Vec<f64> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
            assert_eq!(v.len(), 8, "{}: row `{l}`", path.display());
            [v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7]]
        })
        .collect()
}

/// Vertex count, triangle count and vertex centroid of a binary little-endian PLY as
/// chiro-tsdf writes it (float x y z, uchar properties, face lists of uchar count + int).
fn read_ply_summary(path: &Path) -> (usize, usize, [f64; 3]) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let end = b"end_header\n";
    let header_len = bytes.windows(end.len()).position(|w| w == end).expect("PLY header") + end.len();
    let header = std::str::from_utf8(&bytes[..header_len]).unwrap();
    assert!(header.contains("format binary_little_endian"), "{header}");
    let (mut vertices, mut faces, mut vertex_size, mut in_vertex) = (0usize, 0usize, 0usize, false);
    for line in header.lines() {
        let w: Vec<&str> = line.split_whitespace().collect();
        match w.as_slice() {
            ["element", "vertex", n] => {
                vertices = n.parse().unwrap();
                in_vertex = true;
            }
            ["element", "face", n] => {
                faces = n.parse().unwrap();
                in_vertex = false;
            }
            ["property", ty, _] if in_vertex => {
                vertex_size += match *ty {
                    "float" => 4,
                    "uchar" => 1,
                    other => panic!("unexpected vertex property type {other}"),
                }
            }
            _ => {}
        }
    }
    let mut c = [0.0f64; 3];
    for i in 0..vertices {
        let o = header_len + i * vertex_size;
        for (k, ck) in c.iter_mut().enumerate() {
            let b = &bytes[o + 4 * k..o + 4 * k + 4];
            *ck += f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]]));
        }
    }
    if vertices > 0 {
        for ck in &mut c {
            *ck /= vertices as f64;
        }
    }
    (vertices, faces, c)
}

/// What is compared beside the trajectory: the mesh and the scene graph.
fn summary(out: &Path) -> serde_json::Value {
    let (vertices, triangles, centroid) = read_ply_summary(&out.join("mesh.ply"));
    let (graph, _) = chiro_hsg::io::read_file(&out.join("scene_graph.json"), None).unwrap();
    let layers: Vec<serde_json::Value> =
        [chiro_hsg::LayerId::STORIES, chiro_hsg::LayerId::ROOMS, chiro_hsg::LayerId::ENTITIES]
            .iter()
            .map(|&l| serde_json::json!(graph.layer_vertices(l).count()))
            .collect();
    serde_json::json!({
        "mesh_vertices": vertices,
        "mesh_triangles": triangles,
        "mesh_centroid_m": centroid,
        "graph_vertices": graph.num_vertices(),
        "graph_edges": graph.num_edges(),
        "graph_stories_rooms_entities": layers,
    })
}

/// Runs `chiro demo -o OUT ARGS` and compares `trajectories` (TUM files in OUT) and the summary
/// with the golden files of `case` (or writes them with `CHIRO_BLESS=1`).
fn check_golden(case: &str, args: &[&str], trajectories: &[&str]) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let status = Command::new(env!("CARGO_BIN_EXE_chiro"))
        .arg("demo")
        .args(args)
        .arg("-o")
        .arg(&out)
        .status()
        .expect("running chiro demo");
    assert!(status.success(), "chiro demo failed: {status}");
    let golden = golden_dir(case);
    let got_summary = summary(&out);
    if std::env::var_os("CHIRO_BLESS").is_some_and(|v| !v.is_empty() && v != "0") {
        std::fs::create_dir_all(&golden).unwrap();
        for t in trajectories {
            std::fs::copy(out.join(t), golden.join(t)).unwrap();
        }
        let text = serde_json::to_string_pretty(&got_summary).unwrap() + "\n";
        std::fs::write(golden.join("summary.json"), text).unwrap();
        println!("CHIRO_BLESS: golden files written to {}", golden.display());
        return;
    }
    assert!(
        golden.join("summary.json").is_file(),
        "no golden files in {}: run `CHIRO_BLESS=1 cargo test --test demo_golden` and commit them",
        golden.display()
    );
    // The trajectories, row by row.
    for t in trajectories {
        let (got, want) = (read_tum(&out.join(t)), read_tum(&golden.join(t)));
        assert!(!want.is_empty(), "the golden {t} is empty");
        assert_eq!(got.len(), want.len(), "{t} rows: got {}, golden {}", got.len(), want.len());
        for (g, w) in got.iter().zip(&want) {
            assert!((g[0] - w[0]).abs() < 1e-6, "{t}: row time {} vs golden {}", g[0], w[0]);
            let dp = ((g[1] - w[1]).powi(2) + (g[2] - w[2]).powi(2) + (g[3] - w[3]).powi(2)).sqrt();
            assert!(dp < TUM_POSITION_TOL_M, "{t}: at {} s the position moved {dp} m from the golden one", g[0]);
            for k in 4..8 {
                assert!(
                    (g[k] - w[k]).abs() < TUM_QUATERNION_TOL,
                    "{t}: at {} s quaternion component {k}: {} vs golden {}",
                    g[0],
                    g[k],
                    w[k]
                );
            }
        }
    }
    // The mesh and the graph.
    let want_summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(golden.join("summary.json")).unwrap()).unwrap();
    let num = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap_or_else(|| panic!("`{k}` in {v}"));
    for key in ["mesh_vertices", "mesh_triangles"] {
        let (g, w) = (num(&got_summary, key), num(&want_summary, key));
        assert!(w > 0.0, "golden {key} is 0");
        assert!((g - w).abs() <= MESH_COUNT_TOL * w, "{key}: got {g}, golden {w} (tolerance {MESH_COUNT_TOL})");
    }
    let centroid = |v: &serde_json::Value| -> Vec<f64> {
        v["mesh_centroid_m"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
    };
    let (gc, wc) = (centroid(&got_summary), centroid(&want_summary));
    let dc = gc.iter().zip(&wc).map(|(a, b)| (a - b).powi(2)).sum::<f64>().sqrt();
    assert!(dc < MESH_CENTROID_TOL_M, "mesh centroid moved {dc} m: {gc:?} vs golden {wc:?}");
    for key in ["graph_vertices", "graph_edges", "graph_stories_rooms_entities"] {
        assert_eq!(got_summary[key], want_summary[key], "scene graph `{key}` differs from the golden one");
    }
}

#[test]
fn demo_matches_golden_outputs() {
    let args =
        ["--duration", "6", "--resolution", "32x24", "--voxel-size", "0.2", "--true-labels", "--map-poses", "truth"];
    check_golden("demo_6s", &args, &["ldmf.tum"]);
}

#[test]
fn demo_at_estimated_poses_matches_golden_outputs() {
    let args = ["--duration", "6", "--resolution", "160x120", "--voxel-size", "0.2", "--true-labels"];
    check_golden("demo_6s_vio", &args, &["vio.tum", "ldmf.tum"]);
}
