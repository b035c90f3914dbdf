//! `chiro run`'s segnet and scene-graph stages on short simulated logs: what `chiro export`
//! takes out of the output, and byte-identical lock-step output across two runs.
#![allow(clippy::expect_used, clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::Command;

fn chiro(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_chiro")).args(args).output().expect("the chiro binary runs")
}

fn ok(args: &[&str]) -> String {
    let out = chiro(args);
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "chiro {args:?} failed:\n{text}");
    text
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A 1 s, 160x120 simulated flight (11 frames) of `scenario`.
fn sim_log(dir: &Path, scenario: &str) -> PathBuf {
    let log = dir.join(format!("{scenario}.mcap"));
    ok(&["sim", "--scenario", scenario, "--duration", "1", "--resolution", "160x120", "-o", s(&log)]);
    log
}

/// Runs `log` in lock-step twice with `config`; asserts the outputs are the same bytes.
/// Returns the output and the run's summary.
fn run_twice(dir: &Path, log: &Path, config: &str) -> (PathBuf, String) {
    let cfg = dir.join("config.toml");
    std::fs::write(&cfg, config).unwrap();
    let (a, b) = (dir.join("a.mcap"), dir.join("b.mcap"));
    let summary = ok(&["run", s(log), "-o", s(&a), "-c", s(&cfg), "--pace", "lockstep"]);
    ok(&["run", s(log), "-o", s(&b), "-c", s(&cfg), "--pace", "lockstep"]);
    assert!(std::fs::read(&a).unwrap() == std::fs::read(&b).unwrap(), "lock-step outputs differ");
    (a, summary)
}

#[test]
fn hsg_stage_publishes_a_scene_graph_with_a_story() {
    let tmp = tempfile::tempdir().unwrap();
    let log = sim_log(tmp.path(), "apartment");
    // The simulator's true labels are fused as semantics (floors give stories); a 1 s flight
    // sees little floor, so the floor area a story needs is lowered.
    let (out, _) = run_twice(
        tmp.path(),
        &log,
        "[runtime]\nlabels_source = \"/camera/labels/image_raw\"\n\
         [hsg]\nenabled = true\nperiod_s = 0.5\n[hsg.builder]\nmin_floor_area_m2 = 0.2\nmin_slab_floor_area_m2 = 0.05\n",
    );
    let json = tmp.path().join("graph.json");
    let text = ok(&["export", "hsg", s(&out), "-o", s(&json)]);
    // Every 0.5 s of the 1 s log plus the final one.
    assert!(text.contains("of 3 scene graphs"), "{text}");
    let (graph, _) = chiro_hsg::io::read_file(&json, Some(chiro_hsg::io::Format::Chiro)).unwrap();
    let stories = graph.layer_vertices(chiro_hsg::LayerId::STORIES).count();
    let rooms = graph.layer_vertices(chiro_hsg::LayerId::ROOMS).count();
    assert!(stories >= 1, "no story in the scene graph ({rooms} rooms)");

    // Without [hsg] nothing is published, and export says so.
    let plain = tmp.path().join("plain.mcap");
    ok(&["run", s(&log), "-o", s(&plain), "--pace", "lockstep"]);
    let e = chiro(&["export", "hsg", s(&plain), "-o", s(&json)]);
    assert!(!e.status.success() && String::from_utf8_lossy(&e.stderr).contains("/chiro/hsg"));
}

#[test]
fn segnet_stage_publishes_label_images() {
    if std::env::var_os("ORT_DYLIB_PATH").is_none() {
        eprintln!("skipping segnet_stage_publishes_label_images: ORT_DYLIB_PATH is not set (make test sets it)");
        return;
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let model = root.join("models/batnet-tiny-camvid.onnx");
    let labels_json = root.join("models/batnet-tiny-camvid.labels.json");
    let classes = chiro_types::labels::LabelMap::load(&labels_json).unwrap().len();
    let tmp = tempfile::tempdir().unwrap();
    let log = sim_log(tmp.path(), "apartment");
    // One intra-op thread: ONNX Runtime's result then does not depend on thread scheduling.
    let (out, summary) =
        run_twice(tmp.path(), &log, &format!("[segnet]\nenabled = true\nmodel = {:?}\nintra_threads = 1\n", s(&model)));
    // The TSDF stage takes segnet's 11 label images and its label map besides the 44 frames'
    // color, camera info, depth and pose messages.
    assert!(
        summary.contains("stage segnet: 11 processed") && summary.contains("stage tsdf: 56 processed"),
        "{summary}"
    );
    let dir = tmp.path().join("labels");
    let text = ok(&["export", "labels", s(&out), "-o", s(&dir)]);
    assert!(text.contains("wrote 11 label images"), "{text}");
    let mut seen = std::collections::BTreeSet::new();
    for i in 0..11 {
        let png = image::open(dir.join(format!("labels-{i:06}.png"))).unwrap();
        assert_eq!((png.width(), png.height()), (160, 120));
        let px = png.as_luma8().expect("8-bit gray").as_raw().clone();
        assert!(px.iter().all(|&l| usize::from(l) < classes), "label out of range (classes {classes})");
        seen.extend(px);
    }
    assert!(!seen.is_empty());

    // A model that is not there: a clear error naming the stage, not a panic.
    let bad = tmp.path().join("bad.toml");
    std::fs::write(&bad, "[segnet]\nenabled = true\nmodel = \"/nonexistent/m.onnx\"\n").unwrap();
    let e = chiro(&["run", s(&log), "-o", s(&tmp.path().join("c.mcap")), "-c", s(&bad)]);
    assert_eq!(e.status.code(), Some(1), "{}", String::from_utf8_lossy(&e.stderr));
    assert!(String::from_utf8_lossy(&e.stderr).contains("segnet"));
}
