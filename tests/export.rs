//! `chiro export` on logs with and without the channels it exports.
#![allow(clippy::expect_used, clippy::unwrap_used)]

use std::process::Command;

use chiro_runtime::import::topics;
use chiro_runtime::log::LogWriter;
use chiro_runtime::wire::{Header, NavSatFixMsg};

#[test]
fn export_llh_hsg_labels() {
    let d = tempfile::tempdir().unwrap();
    let log = d.path().join("fix.mcap");
    let mut w = LogWriter::create(&log).unwrap();
    let fix = NavSatFixMsg {
        header: Header { sec: 5, nanosec: 500_000_000, frame_id: "gps".into() },
        latitude_deg: 35.5,
        longitude_deg: 139.25,
        altitude_m: 40.0,
        ..Default::default()
    };
    w.write_ros(topics::FIX, 5_500_000_000, &fix).unwrap();
    w.finish().unwrap();
    let csv = d.path().join("t.csv");
    let out = Command::new(env!("CARGO_BIN_EXE_chiro"))
        .args(["export", "trajectory", "--format", "llh", "-o"])
        .arg(&csv)
        .arg(&log)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(
        std::fs::read_to_string(&csv).unwrap(),
        "time,lat_deg,lon_deg,height_m\n5.500000000,35.500000000,139.250000000,40.0000\n"
    );
    for what in ["hsg", "labels"] {
        let out = Command::new(env!("CARGO_BIN_EXE_chiro"))
            .args(["export", what, "-o"])
            .arg(d.path().join("x"))
            .arg(&log)
            .output()
            .unwrap();
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("fix.mcap") && err.contains("/chiro/"), "{err}");
    }
}
