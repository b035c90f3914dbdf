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

/// The nav2 TurtleBot bag (`../shared/data/mcap`, rosbag2-written): `/odom` is
/// `nav_msgs/Odometry` and `/amcl_pose` `PoseWithCovarianceStamped`; each exports as its own
/// poses, checked against mcap-ros2-support's decoding of the same messages (the oracle). A
/// topic of another type is refused, naming it (issue 20: it used to be read as a PoseStamped
/// and gave poses like 7e230).
#[test]
fn a_users_odometry_and_amcl_poses_export_as_the_bags_own() {
    let data = std::env::var_os("CHIRO_DATA_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"));
    let bag = data.join("mcap/nav2_turtlebot.mcap");
    assert!(bag.is_file(), "{} is missing (set CHIRO_DATA_DIR)", bag.display());
    let python = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    assert!(python.is_file(), "{} is missing (make setup installs mcap-ros2-support)", python.display());
    let d = tempfile::tempdir().unwrap();
    for (topic, n) in [("/odom", 2639), ("/amcl_pose", 135)] {
        let tum = d.path().join("t.tum");
        let out = Command::new(env!("CARGO_BIN_EXE_chiro"))
            .args(["export", "trajectory", "--format", "tum", "--topic", topic, "-o"])
            .arg(&tum)
            .arg(&bag)
            .output()
            .unwrap();
        assert!(out.status.success(), "{topic}: {}", String::from_utf8_lossy(&out.stderr));
        let ours: Vec<Vec<f64>> = std::fs::read_to_string(&tum)
            .unwrap()
            .lines()
            .map(|l| l.split_whitespace().map(|x| x.parse().unwrap()).collect())
            .collect();
        assert_eq!(ours.len(), n, "{topic}");
        let script = format!(
            "from mcap_ros2.reader import read_ros2_messages\n\
             for m in read_ros2_messages({bag:?}, topics=[{topic:?}]):\n\
             \x20   h = m.ros_msg.header; p = m.ros_msg.pose.pose\n\
             \x20   print(h.stamp.sec + h.stamp.nanosec * 1e-9, p.position.x, p.position.y, p.position.z, \
             p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w)\n",
            bag = bag.to_str().unwrap()
        );
        let oracle = Command::new(&python).args(["-c", &script]).output().unwrap();
        assert!(oracle.status.success(), "{}", String::from_utf8_lossy(&oracle.stderr));
        let theirs: Vec<Vec<f64>> = String::from_utf8_lossy(&oracle.stdout)
            .lines()
            .map(|l| l.split_whitespace().map(|x| x.parse().unwrap()).collect())
            .collect();
        assert_eq!(theirs.len(), n, "{topic}: the oracle's count");
        for (i, (a, b)) in ours.iter().zip(&theirs).enumerate() {
            for (x, y) in a.iter().zip(b) {
                assert!((x - y).abs() <= 1e-6 * y.abs().max(1.0), "{topic} pose {i}: {a:?} vs {b:?}");
            }
        }
    }
    let out = Command::new(env!("CARGO_BIN_EXE_chiro"))
        .args(["export", "trajectory", "--format", "tum", "--topic", "/tf", "-o"])
        .arg(d.path().join("tf.tum"))
        .arg(&bag)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("/tf is tf2_msgs/msg/TFMessage, not a pose type chiro reads"), "{stderr}");
}
