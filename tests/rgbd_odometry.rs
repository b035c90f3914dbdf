//! `chiro run` in `rgbd-odometry` mode (configs/rgbd-odometry.toml: camera only) on the first
//! 60 frames of the real 7-Scenes track against its ground truth, SE(3)-aligned (Umeyama
//! here, cross-checked with `evo_ape -a` when `.venv` has it) with no frame losing tracking; and
//! broken camera input.
#![allow(clippy::expect_used, clippy::unwrap_used)]

mod common;

use common::{ok, repo, s, scenes};

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use chiro_runtime::log::{LogMessage, LogWriter, read_messages};
use chiro_runtime::wire::{self, PoseStampedMsg};
use nalgebra::Vector3;

fn config() -> String {
    s(&repo().join("configs/rgbd-odometry.toml")).to_owned()
}

/// Positions by stamp (ns) of a topic's `PoseStamped` messages.
fn poses(log: &Path, topic: &str) -> BTreeMap<i64, Vector3<f64>> {
    read_messages(log)
        .unwrap()
        .iter()
        .filter(|m| m.topic == topic)
        .map(|m| {
            let p: PoseStampedMsg = wire::decode(&m.data).unwrap();
            let t = i64::from(p.header.sec) * 1_000_000_000 + i64::from(p.header.nanosec);
            (t, Vector3::new(p.position.x, p.position.y, p.position.z))
        })
        .collect()
}

#[test]
fn seven_scenes_first_60_frames_ate() {
    let Some(dir) = scenes() else {
        eprintln!("SKIP: rgbd-7scenes not found (set CHIRO_DATA_DIR)");
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let (log, out, tum) = (tmp.path().join("log.mcap"), tmp.path().join("out.mcap"), tmp.path().join("est.tum"));
    ok(&["import", "rgbd-folder", s(&dir), "-o", s(&log), "--max-frames", "60"]);
    ok(&["run", s(&log), "-o", s(&out), "-c", &config(), "--pace", "lockstep"]);
    ok(&["export", "trajectory", s(&out), "--format", "tum", "-o", s(&tum)]);
    let gt = poses(&log, "/ground_truth/pose");
    let est = poses(&out, "/chiro/pose");
    assert_eq!(est.len(), 60, "a pose per frame");
    // No frame loses tracking. The counters ride on every state message; the last has them
    // all. Before commit 6981cc1 (the KLT's coarse levels polished to 0.01 px) 23 of these 60
    // frames were lost from frame 31 on, where the camera speeds up (183 of all 300).
    let last_state: serde_json::Value = read_messages(&out)
        .unwrap()
        .iter()
        .rfind(|m| m.topic == "/chiro/estimator/state")
        .map(|m| serde_json::from_slice(&m.data).unwrap())
        .expect("state messages");
    assert_eq!(last_state["rgbd"]["frames"], 60, "{last_state}");
    assert_eq!(last_state["rgbd"]["lost"], 0, "tracking lost: {last_state}");
    assert_eq!(last_state["rgbd"]["restarts"], 0, "{last_state}");
    let (e, g): (Vec<_>, Vec<_>) = est.iter().filter_map(|(t, p)| gt.get(t).map(|g| (*p, *g))).unzip();
    assert_eq!(e.len(), 60, "every estimate has the ground truth of its stamp");
    let ate = chiro_estimator::align::ate_rmse_se3_m(&e, &g).expect("enough matched poses");
    eprintln!("7-Scenes 60 frames: ATE RMSE {ate:.4} m (SE(3)-aligned)");
    // Measured 0.083 m before 6981cc1, 0.0103 m since (see BENCHMARKS.md); the bound leaves margin.
    assert!(ate < 0.15, "ATE RMSE {ate} m");
    let evo = repo().join(".venv/bin/evo_ape");
    if !evo.is_file() {
        eprintln!("SKIP (evo cross-check): {} not found", evo.display());
        return;
    }
    let gt_tum = tmp.path().join("gt.tum");
    let text: String =
        gt.iter().map(|(t, p)| format!("{:.9} {} {} {} 0 0 0 1\n", *t as f64 * 1e-9, p.x, p.y, p.z)).collect();
    std::fs::write(&gt_tum, text).unwrap();
    let o = Command::new(&evo).args(["tum", s(&gt_tum), s(&tum), "-a"]).output().unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    let rmse: f64 = text
        .lines()
        .find_map(|l| l.trim().strip_prefix("rmse").map(|v| v.trim().parse().unwrap()))
        .unwrap_or_else(|| panic!("no rmse in evo_ape output:\n{text}"));
    assert!((rmse - ate).abs() < 1e-3, "evo_ape {rmse} vs ours {ate}");
}

fn write_log(path: &Path, msgs: &[LogMessage]) {
    let mut w = LogWriter::create(path).unwrap();
    for m in msgs {
        let schema = match (&m.schema_name, &m.schema_encoding, &m.schema_data) {
            (Some(n), Some(e), Some(d)) => Some((n.as_str(), e.as_str(), &d[..])),
            _ => None,
        };
        let id = w.channel(&m.topic, &m.message_encoding, schema).unwrap();
        w.write(id, m.log_time_ns, &m.data).unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn missing_depth_and_duplicated_stamp_degrade_and_are_counted() {
    let Some(dir) = scenes() else {
        eprintln!("SKIP: rgbd-7scenes not found (set CHIRO_DATA_DIR)");
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let (log, bad, out) = (tmp.path().join("log.mcap"), tmp.path().join("bad.mcap"), tmp.path().join("out.mcap"));
    ok(&["import", "rgbd-folder", s(&dir), "-o", s(&log), "--max-frames", "10"]);
    let msgs = read_messages(&log).unwrap();
    let times: Vec<u64> = {
        let mut t: Vec<u64> = msgs.iter().map(|m| m.log_time_ns).collect();
        t.dedup();
        t
    };
    let mut broken = Vec::new();
    for m in &msgs {
        // Frames 3 and 4 lose their depth image.
        if m.topic == "/camera/depth/image_raw" && (m.log_time_ns == times[3] || m.log_time_ns == times[4]) {
            continue;
        }
        broken.push(m.clone());
        // Frame 6's colour and depth come twice (a duplicated timestamp).
        if m.log_time_ns == times[6] && m.topic != "/ground_truth/pose" {
            broken.push(m.clone());
        }
    }
    write_log(&bad, &broken);
    let text = ok(&["run", s(&bad), "-o", s(&out), "-c", &config(), "--pace", "lockstep"]);
    assert!(text.contains("failed"), "skips are counted in the summary:\n{text}");
    let m = read_messages(&out).unwrap();
    let statuses: Vec<serde_json::Value> = m
        .iter()
        .filter(|m| m.topic == "/chiro/estimator/status")
        .map(|m| serde_json::from_slice(&m.data).unwrap())
        .collect();
    let last = statuses.last().unwrap();
    // Frames 3 and 4 have no depth; the first copy of frame 6 is replaced by the second before
    // its depth comes (processed without depth), the second copy is refused (stamp not after
    // the first's), and the second depth image has no colour frame: depth_missing 3, camera 2.
    assert_eq!(last["skips"]["depth_missing"], 3, "{last}");
    assert_eq!(last["skips"]["camera"], 2, "the duplicated frame is refused: {last}");
    assert!(statuses.iter().any(|s| s["status"] == "degraded"), "degraded at the bad frames");
    assert_eq!(poses(&out, "/chiro/pose").len(), 10, "every distinct frame still gets a pose");
}
