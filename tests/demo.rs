//! `chiro demo` end to end on a short flight: the files exist and the report's figures are
//! those of a working pipeline (measured against the simulator's truth by the demo itself).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::Command;

/// The value of a `` `key`: value `` line of the report, parsed as a number.
fn figure(report: &str, key: &str) -> f64 {
    let tag = format!("`{key}`: ");
    let line = report.lines().find(|l| l.contains(&tag)).unwrap_or_else(|| panic!("no `{key}` in report:\n{report}"));
    let rest = &line[line.find(&tag).unwrap() + tag.len()..];
    let number: String = rest.chars().take_while(|c| c.is_ascii_digit() || *c == '.' || *c == '-').collect();
    number.parse().unwrap_or_else(|_| panic!("`{key}` is not a number in `{line}`"))
}

/// Whether ONNX Runtime can be found the way chiro-segnet looks for it (`ORT_DYLIB_PATH`, the
/// project `.venv/`).
fn onnx_runtime_available() -> bool {
    match chiro_segnet::ort_dylib::locate_from_search_roots() {
        Ok(_) => true,
        Err(e) => {
            eprintln!("SKIP (BatNet part): ONNX Runtime not found: {e}");
            false
        }
    }
}

/// The demo at its default 160×120 with the map at the simulator's poses (`--map-poses truth`:
/// its GNSS–VI alignment needs 14 s of this flight): BatNet-tiny-sim labels the frames (when ONNX
/// Runtime is available); the estimators run beside it. The files, the labels, SPP and LDMF.
#[test]
fn demo_runs_and_reports_measured_figures() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let batnet = onnx_runtime_available();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_chiro"));
    cmd.args(["demo", "--duration", "5", "--map-poses", "truth", "-o"]).arg(&out);
    if !batnet {
        cmd.arg("--true-labels");
    }
    let status = cmd.status().expect("running chiro demo");
    assert!(status.success(), "chiro demo failed: {status}");
    for f in [
        "report.md",
        "mesh.ply",
        "mesh_labels.ply",
        "truth_mesh.ply",
        "spp.tum",
        "ldmf.tum",
        "vio.tum",
        "truth.tum",
        "scene_graph.json",
        "scene_truth.json",
        "plan.png",
        "trajectory.png",
        "demo.mcap",
    ] {
        let p = out.join(f);
        assert!(p.is_file() && std::fs::metadata(&p).unwrap().len() > 0, "{} missing or empty", p.display());
    }
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    // Every frame's label image, at the camera's size.
    let labels: Vec<_> = std::fs::read_dir(out.join("labels")).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(labels.len(), 51);
    let img = image::open(out.join("labels/000050.png")).unwrap();
    assert_eq!((img.width(), img.height()), (160, 120));
    // 5 s at 10 Hz, both ends included.
    assert_eq!(figure(&report, "frames_fused"), 51.0);
    assert_eq!(figure(&report, "frames_at_true_pose"), 51.0);
    assert_eq!(figure(&report, "frames_skipped_no_estimate"), 0.0);
    assert!(figure(&report, "mesh_triangles") > 1000.0, "{report}");
    // The mesh lies on the true surfaces: the median vertex is within a voxel (5 cm) of a face.
    assert!(figure(&report, "mesh_error_median_m") < 0.05, "{report}");
    // 5 s at 1 Hz outdoors (the flight starts on the apron): every epoch solves, to metres.
    assert_eq!(figure(&report, "gnss_epochs"), 6.0);
    assert!(figure(&report, "spp_solved") >= 5.0, "{report}");
    let rms_3d = figure(&report, "spp_rms_3d_m");
    assert!(rms_3d > 0.0 && rms_3d < 15.0, "SPP 3-D RMS {rms_3d} m\n{report}");
    // The scene graph JSON is one the hsg crate reads back.
    let (graph, _) = chiro_hsg::io::read_file(&out.join("scene_graph.json"), None).unwrap();
    assert!(graph.num_vertices() >= 1, "no building vertex");
    // TUM rows: 8 columns, one per solved epoch.
    let spp = std::fs::read_to_string(out.join("spp.tum")).unwrap();
    let rows: Vec<&str> = spp.lines().filter(|l| !l.starts_with('#')).collect();
    assert_eq!(rows.len() as f64, figure(&report, "spp_solved"));
    assert!(rows.iter().all(|r| r.split_whitespace().count() == 8));
    assert!(Path::new(&out.join("truth.tum")).is_file());
    // The LDMF window: one keyframe per epoch, metres from the truth on the apron.
    assert_eq!(figure(&report, "ldmf_keyframes"), 6.0);
    let ldmf = figure(&report, "ldmf_rms_3d_m");
    assert!(ldmf > 0.0 && ldmf < 5.0, "LDMF 3-D RMS {ldmf} m\n{report}");
    // Labels: the mesh's labels agree with the classes of the true faces under them.
    let label_acc = figure(&report, "mesh_label_accuracy_pct");
    if batnet {
        // BatNet-tiny-sim's val mIoU on this flight is 43 % (models/batnet-tiny-sim.md).
        let miou = figure(&report, "segmentation_miou_pct");
        assert!(miou > 25.0 && miou <= 100.0, "BatNet mIoU {miou} %\n{report}");
        assert!(label_acc > 50.0, "mesh label accuracy {label_acc} %\n{report}");
    } else {
        assert!(label_acc > 80.0, "mesh label accuracy with true labels {label_acc} %\n{report}");
    }
    // The pictures decode; the plan has one panel per story found (at least one).
    for f in ["plan.png", "trajectory.png"] {
        let img = image::open(out.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert!(img.width() >= 200 && img.height() >= 100, "{f} is {}x{}", img.width(), img.height());
    }
    // The output MCAP reads back through `chiro export` like any `chiro run` output: the mesh is
    // the demo's mesh, the graph its graph, the trajectory its LDMF keyframes.
    let log = out.join("demo.mcap");
    let export = |args: &[&str], to: &Path| {
        let st =
            Command::new(env!("CARGO_BIN_EXE_chiro")).arg("export").args(args).arg(&log).arg("-o").arg(to).status();
        assert!(st.expect("running chiro export").success(), "chiro export {args:?} failed");
    };
    let mesh_out = dir.path().join("from_log.ply");
    export(&["mesh"], &mesh_out);
    let from_log = ply_counts(&mesh_out);
    let direct = ply_counts(&out.join("mesh.ply"));
    assert_eq!(from_log.1, direct.1, "triangles in the log's mesh vs mesh.ply");
    let hsg_out = dir.path().join("from_log.json");
    export(&["hsg"], &hsg_out);
    let (from_log_graph, _) = chiro_hsg::io::read_file(&hsg_out, None).unwrap();
    assert_eq!(from_log_graph.num_vertices(), graph.num_vertices());
    assert_eq!(from_log_graph.num_edges(), graph.num_edges());
    let tum_out = dir.path().join("from_log.tum");
    export(&["trajectory", "--format", "tum", "--topic", "/chiro/ldmf/pose"], &tum_out);
    let rows = |p: &Path| std::fs::read_to_string(p).unwrap().lines().filter(|l| !l.starts_with('#')).count();
    assert_eq!(rows(&tum_out), rows(&out.join("ldmf.tum")), "LDMF poses in the log vs ldmf.tum");
    // `/chiro/pose` carries the VIO's keyframes, as vio.tum (none when it never ran in these 5 s).
    let vio_rows = rows(&out.join("vio.tum"));
    assert_eq!(vio_rows, figure(&report, "vio_keyframes_running") as usize, "{report}");
    let st = Command::new(env!("CARGO_BIN_EXE_chiro"))
        .args(["export", "trajectory"])
        .arg(&log)
        .arg("-o")
        .arg(dir.path().join("vio_from_log.tum"))
        .output()
        .expect("running chiro export");
    if vio_rows > 0 {
        assert!(st.status.success());
        assert_eq!(rows(&dir.path().join("vio_from_log.tum")), vio_rows, "VIO poses in the log vs vio.tum");
    } else {
        assert!(String::from_utf8_lossy(&st.stderr).contains("no /chiro/pose messages"), "{st:?}");
    }
}

/// (vertices, triangles) from a PLY header.
fn ply_counts(path: &Path) -> (usize, usize) {
    let bytes = std::fs::read(path).unwrap();
    let end = bytes.windows(10).position(|w| w == b"end_header").expect("PLY header");
    let header = String::from_utf8_lossy(&bytes[..end]);
    let count = |what: &str| {
        header
            .lines()
            .find_map(|l| l.strip_prefix(&format!("element {what} ")).map(|n| n.trim().parse::<usize>().unwrap()))
            .unwrap_or(0)
    };
    (count("vertex"), count("face"))
}

/// Without ONNX Runtime the demo stops, naming how to get it (no silent fallback to true labels).
#[test]
fn demo_without_onnx_runtime_fails_with_instructions() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let output = Command::new(env!("CARGO_BIN_EXE_chiro"))
        .args(["demo", "--duration", "4", "--resolution", "32x24", "-o"])
        .arg(&out)
        .env("ORT_DYLIB_PATH", dir.path().join("no-such-libonnxruntime.so"))
        .output()
        .expect("running chiro demo");
    assert!(!output.status.success(), "chiro demo succeeded without ONNX Runtime");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("ORT_DYLIB_PATH") && stderr.contains("make setup"), "{stderr}");
    assert!(stderr.contains("--true-labels"), "{stderr}");
}

/// The whole 40 s flight into the building, at a tiny resolution and coarse voxels (the
/// estimator's figures do not depend on the images): the LDMF window estimates every epoch,
/// outdoors as well as SPP's good fixes, and its IMU-only drift through the outage indoors
/// stays bounded, where SPP refuses the one indoor fix (4 satellites at the door).
#[test]
fn demo_ldmf_window_outdoors_and_indoors() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let status = Command::new(env!("CARGO_BIN_EXE_chiro"))
        .args(["demo", "--duration", "40", "--resolution", "32x24", "--voxel-size", "0.2", "--true-labels"])
        .args(["--map-poses", "truth", "-o"])
        .arg(&out)
        .status()
        .expect("running chiro demo");
    assert!(status.success(), "chiro demo failed: {status}");
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    let epochs = figure(&report, "gnss_epochs");
    assert_eq!(epochs, 41.0);
    assert_eq!(figure(&report, "ldmf_keyframes"), epochs, "{report}");
    // Indoors most epochs track no satellite: the window carries on with the IMU alone.
    assert!(figure(&report, "ldmf_keyframes_imu_only") >= 5.0, "{report}");
    // Outdoors the window estimates every epoch (SPP refuses the weak 4-satellite ones near the
    // building) to the accuracy of SPP's good fixes or better.
    let (ldmf_out, spp_out) = (figure(&report, "ldmf_rms_3d_outdoors_m"), figure(&report, "spp_rms_3d_outdoors_m"));
    assert!(ldmf_out < 3.0 && ldmf_out < 1.2 * spp_out, "LDMF outdoors {ldmf_out} m vs SPP {spp_out} m\n{report}");
    let (ldmf_same, spp_same) =
        (figure(&report, "ldmf_rms_3d_spp_epochs_m"), figure(&report, "spp_rms_3d_same_epochs_m"));
    assert!(ldmf_same < 1.2 * spp_same, "same epochs: LDMF {ldmf_same} m vs SPP {spp_same} m\n{report}");
    // SPP's quality check refuses the 4-satellite fix at the door (PDOP above the threshold,
    // about 120 m off without it): no SPP fix indoors, the window carries on.
    assert!(figure(&report, "spp_refused_quality") >= 1.0, "{report}");
    assert_eq!(figure(&report, "spp_solved_indoors"), 0.0, "{report}");
    let ldmf_in = figure(&report, "ldmf_rms_3d_indoors_m");
    assert!(ldmf_in < 6.0, "LDMF indoors {ldmf_in} m\n{report}");
    let worst_in = figure(&report, "ldmf_max_3d_indoors_m");
    assert!(worst_in < 10.0, "LDMF worst indoor keyframe {worst_in} m\n{report}");
    // One TUM row per keyframe, 8 columns, times increasing.
    let tum = std::fs::read_to_string(out.join("ldmf.tum")).unwrap();
    let rows: Vec<Vec<f64>> = tum
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| l.split_whitespace().map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len() as f64, epochs);
    assert!(rows.iter().all(|r| r.len() == 8));
    assert!(rows.windows(2).all(|w| w[1][0] > w[0][0]));
}

/// The default demo (`--map-poses estimate`, 160×120), 20 s of it with the simulator's labels:
/// the VIO starts from the IMU at the first keyframe, every frame is fused at its pose in the
/// VIO's odometry frame, and the map is moved into the world by the GNSS–VI alignment's final
/// `world_from_odom` (first fit 14 s into this take-off). Measured: 198 of 201 frames fused (3
/// while the VIO was degraded), no init restart; VIO 0.174 m after an SE(3) alignment, 1.31 m
/// world ATE (the SPP anchor's error: SPP is about 1 m low on average on this flight); mesh median
/// 0.045 m after the oracle fit of the map, 0.95 m in the world (0.002 m at the true poses), at
/// 0.1 m voxels.
#[test]
fn demo_maps_at_estimated_poses() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let status = Command::new(env!("CARGO_BIN_EXE_chiro"))
        .args(["demo", "--duration", "20", "--voxel-size", "0.1", "--true-labels", "-o"])
        .arg(&out)
        .status()
        .expect("running chiro demo");
    assert!(status.success(), "chiro demo failed: {status}");
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    let (at_estimate, skipped) =
        (figure(&report, "frames_at_estimated_pose"), figure(&report, "frames_skipped_no_estimate"));
    assert_eq!(figure(&report, "frames_at_true_pose"), 0.0, "{report}");
    assert_eq!(at_estimate + skipped, 201.0, "{report}");
    assert_eq!(figure(&report, "frames_fused"), at_estimate, "{report}");
    // The map is built from the VIO's first keyframe on, not from the first GNSS fit (14 s).
    assert!(at_estimate >= 190.0, "{at_estimate} frames at estimated poses\n{report}");
    assert_eq!(figure(&report, "vio_init_restarts"), 0.0, "{report}");
    // The VIO itself (odometry frame, whole flight): centimetres after SE(3) alignment.
    let se3 = figure(&report, "vio_ate_se3_m");
    assert!(se3 < 0.3, "VIO ATE (SE(3)-aligned) {se3} m\n{report}");
    // In the world frame, without any alignment to the truth: the SPP anchor's metre.
    for key in ["vio_ate_world_m", "vio_ate_world_final_m", "camera_position_error_rms_m"] {
        let v = figure(&report, key);
        assert!(v < 2.5, "{key} {v} m\n{report}");
    }
    // The mesh in the world carries the anchor's error; the map itself is consistent to a
    // fraction of a voxel (after the oracle fit of its camera positions to the truth).
    let median = figure(&report, "mesh_error_median_m");
    assert!(median < 1.5, "mesh median {median} m at estimated poses\n{report}");
    let fit = figure(&report, "mesh_error_median_fit_m");
    assert!(fit < 0.1, "mesh median after the map fit {fit} m\n{report}");
    // The log's `/chiro/pose` is the VIO in the world frame, as vio.tum.
    let log = chiro_runtime::log::read_messages(&out.join("demo.mcap")).unwrap();
    let poses: Vec<chiro_runtime::wire::PoseStampedMsg> = log
        .iter()
        .filter(|m| m.topic == "/chiro/pose")
        .map(|m| chiro_runtime::wire::decode(&m.data).unwrap())
        .collect();
    assert_eq!(poses.len() as f64, figure(&report, "vio_keyframes_running"), "{report}");
    assert!(poses.iter().all(|p| p.header.frame_id == "world"));
    // vio.tum: the world-frame keyframes, 8 columns.
    let tum = std::fs::read_to_string(out.join("vio.tum")).unwrap();
    let rows: Vec<&str> = tum.lines().filter(|l| !l.starts_with('#')).collect();
    assert!(rows.len() >= 5 && rows.iter().all(|r| r.split_whitespace().count() == 8), "{tum}");
}
