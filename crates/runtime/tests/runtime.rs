//! chiro-runtime's integration tests: real MCAP files from ../shared/data and round trips
//! through the Python `mcap` / `mcap-ros2-support` readers where the project venv has them.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::Command;

use chiro_runtime::log::{self, LogWriter};

fn data_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("CHIRO_DATA_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"));
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!("SKIP: no data dir at {} (set CHIRO_DATA_DIR)", dir.display());
        None
    }
}

fn python() -> Option<PathBuf> {
    let py = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.venv/bin/python");
    let ok = py.is_file()
        && Command::new(&py).args(["-c", "import mcap, mcap_ros2"]).output().is_ok_and(|o| o.status.success());
    if ok {
        Some(py)
    } else {
        eprintln!("SKIP: {} lacks the `mcap` and `mcap-ros2-support` packages", py.display());
        None
    }
}

#[test]
fn info_on_every_shared_mcap_file() {
    let Some(dir) = data_dir() else { return };
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir.join("mcap"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    files.sort();
    assert!(files.len() >= 7, "{files:?}");
    for f in &files {
        let s = log::summarize(f).unwrap();
        println!("{s}");
    }
}

/// Message counts per topic from the Python `mcap` reader, or its error.
fn python_counts(py: &Path, file: &Path) -> Result<std::collections::BTreeMap<String, u64>, String> {
    let script = r#"
import sys, json, collections
from mcap.reader import make_reader
try:
    with open(sys.argv[1], 'rb') as f:
        c = collections.Counter(ch.topic for _, ch, _ in make_reader(f).iter_messages())
    print(json.dumps({"ok": c}))
except Exception as e:
    print(json.dumps({"err": f"{type(e).__name__}: {e}"}))
"#;
    let out = Command::new(py).arg("-c").arg(script).arg(file).output().unwrap();
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    if let Some(e) = v.get("err") {
        return Err(e.to_string());
    }
    Ok(v["ok"].as_object().unwrap().iter().map(|(k, n)| (k.clone(), n.as_u64().unwrap())).collect())
}

#[test]
fn shared_mcap_counts_match_the_readme_and_the_python_reader() {
    let Some(dir) = data_dir() else { return };
    let known: &[(&str, Option<u64>)] = &[
        ("compressed.mcap", Some(826)),
        ("uncompressed.mcap", Some(826)),
        ("nav2_turtlebot.mcap", Some(8197)),
        ("cdr_test_0.mcap", None),
        ("talker.mcap", None),
        ("chunk_not_closed.mcap", None),
        ("zstd_chunk_with_padding.mcap", None),
    ];
    for (name, count) in known {
        let s = log::summarize(&dir.join("mcap").join(name)).unwrap();
        if let Some(n) = count {
            assert_eq!(s.message_count, *n, "{name}");
            assert!(s.damage.is_none(), "{name}: {:?}", s.damage);
            assert_eq!(s.summary_message_count, Some(Some(*n)), "{name}");
        }
    }
    let broken = log::summarize(&dir.join("mcap/chunk_not_closed.mcap")).unwrap();
    assert!(broken.damage.is_some() && broken.message_count == 0);
    let Some(py) = python() else { return };
    for (name, _) in known {
        let f = dir.join("mcap").join(name);
        let s = log::summarize(&f).unwrap();
        match python_counts(&py, &f) {
            Ok(counts) => {
                assert!(s.damage.is_none(), "{name}: python reads it, we report {:?}", s.damage);
                let ours: std::collections::BTreeMap<String, u64> =
                    s.channels.values().map(|c| (c.topic.clone(), c.message_count)).collect();
                assert_eq!(ours, counts, "{name}");
            }
            Err(e) => assert!(s.damage.is_some(), "{name}: python fails ({e}) but we report no damage"),
        }
    }
}

/// A log with one message of every wire type, decoded back by `mcap-ros2-support` from the
/// schemas chiro writes: the schemas and the CDR layout agree with an independent decoder.
#[test]
fn python_decodes_what_chiro_writes() {
    use chiro_runtime::wire::*;
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("all.mcap");
    let h = |frame: &str| Header { sec: 12, nanosec: 345, frame_id: frame.into() };
    let pixels: Vec<u8> = (0..2 * 3 * 3).map(|i| i as u8).collect();
    let mut w = LogWriter::create(&path).unwrap();
    w.write_ros(
        "/image",
        1,
        &ImageMsg {
            header: h("cam"),
            height: 2,
            width: 3,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: 9,
            data: &pixels,
        },
    )
    .unwrap();
    let mut k = [0.0; 9];
    k[0] = 585.0;
    k[4] = 585.0;
    k[2] = 320.0;
    k[5] = 240.0;
    k[8] = 1.0;
    w.write_ros(
        "/camera_info",
        2,
        &CameraInfoMsg {
            header: h("cam"),
            height: 480,
            width: 640,
            distortion_model: "plumb_bob".into(),
            d: vec![0.1, -0.2, 0.0, 0.0, 0.0],
            k,
            roi: RegionOfInterest { do_rectify: true, width: 7, ..Default::default() },
            ..Default::default()
        },
    )
    .unwrap();
    w.write_ros(
        "/imu",
        3,
        &ImuMsg {
            header: h("imu"),
            angular_velocity: Vector3 { x: 0.5, y: -0.25, z: 1.0 },
            linear_acceleration: Vector3 { x: 0.0, y: 0.0, z: 9.81 },
            orientation_covariance: [-1.0, 0., 0., 0., 0., 0., 0., 0., 0.],
            ..Default::default()
        },
    )
    .unwrap();
    w.write_ros(
        "/fix",
        4,
        &NavSatFixMsg {
            header: h("gps"),
            status: -1,
            service: 9,
            latitude_deg: 35.5,
            longitude_deg: 139.25,
            altitude_m: 40.0,
            position_covariance_type: 2,
            ..Default::default()
        },
    )
    .unwrap();
    w.write_ros(
        "/pose",
        5,
        &PoseStampedMsg {
            header: h("world"),
            position: Vector3 { x: 1.0, y: 2.0, z: 3.0 },
            orientation: Quaternion { x: 0.0, y: 0.0, z: 0.6, w: 0.8 },
        },
    )
    .unwrap();
    w.write_ros("/point", 6, &PointStampedMsg { header: h("local"), point: Vector3 { x: -1.0, y: 0.5, z: 2.0 } })
        .unwrap();
    let t = TransformStampedMsg {
        header: h("world"),
        child_frame_id: "body".into(),
        translation: Vector3 { x: 4.0, y: 5.0, z: 6.0 },
        rotation: Quaternion::default(),
    };
    w.write_ros("/tf_one", 7, &t).unwrap();
    w.write_ros(
        "/tf",
        8,
        &TfMessage { transforms: vec![t.clone(), TransformStampedMsg { child_frame_id: "cam".into(), ..t }] },
    )
    .unwrap();
    w.finish().unwrap();

    let s = log::summarize(&path).unwrap();
    assert!(s.damage.is_none());
    assert_eq!(s.message_count, 8);
    assert_eq!(s.summary_message_count, Some(Some(8)));
    assert_eq!(s.chunk_compressions.get("zstd"), Some(&1));

    let Some(py) = python() else { return };
    let script = r#"
import sys, json
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
out = {}
with open(sys.argv[1], 'rb') as f:
    for schema, ch, msg, m in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
        t = ch.topic
        if t == '/image': out[t] = [m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id, m.height, m.width, m.encoding, m.step, list(m.data)]
        if t == '/camera_info': out[t] = [m.height, m.width, m.distortion_model, list(m.d), list(m.k), m.roi.width, m.roi.do_rectify]
        if t == '/imu': out[t] = [m.angular_velocity.y, m.linear_acceleration.z, m.orientation_covariance[0], m.orientation.w]
        if t == '/fix': out[t] = [m.status.status, m.status.service, m.latitude, m.longitude, m.altitude, m.position_covariance_type]
        if t == '/pose': out[t] = [m.header.frame_id, m.pose.position.z, m.pose.orientation.z, m.pose.orientation.w]
        if t == '/point': out[t] = [m.header.frame_id, m.point.x, m.point.y]
        if t == '/tf_one': out[t] = [m.child_frame_id, m.transform.translation.y, m.transform.rotation.w]
        if t == '/tf': out[t] = [[x.child_frame_id, x.transform.translation.x] for x in m.transforms]
print(json.dumps(out))
"#;
    let out = Command::new(&py).arg("-c").arg(script).arg(&path).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let expect = serde_json::json!({
        "/image": [12, 345, "cam", 2, 3, "rgb8", 9, pixels],
        "/camera_info": [480, 640, "plumb_bob", [0.1, -0.2, 0.0, 0.0, 0.0], k, 7, true],
        "/imu": [-0.25, 9.81, -1.0, 1.0],
        "/fix": [-1, 9, 35.5, 139.25, 40.0, 2],
        "/pose": ["world", 3.0, 0.6, 0.8],
        "/point": ["local", -1.0, 0.5],
        "/tf_one": ["body", 5.0, 1.0],
        "/tf": [["body", 4.0], ["cam", 4.0]],
    });
    assert_eq!(v, expect);
}

/// A recording cut anywhere (a crash) keeps every message of every chunk finished before the
/// cut, and the damaged tail is reported, never a panic.
#[test]
fn truncated_recording_keeps_all_finished_chunks() {
    use chiro_runtime::wire::{Header, PoseStampedMsg};
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("rec.mcap");
    let mut w = LogWriter::create_with(&path, log::Compression::Zstd, 4096).unwrap();
    const PER_FLUSH: u64 = 25;
    let mut snapshots: Vec<(u64, Vec<u8>)> = Vec::new();
    for i in 0..(PER_FLUSH * 6) {
        let msg = PoseStampedMsg {
            header: Header { sec: i as i32, nanosec: 0, frame_id: "world".into() },
            ..Default::default()
        };
        w.write_ros("/pose", i * 1_000_000_000, &msg).unwrap();
        // What a crash at this instant leaves on disk.
        snapshots.push((i + 1, std::fs::read(&path).unwrap()));
        if (i + 1) % PER_FLUSH == 0 {
            w.flush().unwrap();
            let on_disk = std::fs::read(&path).unwrap();
            let s = log::summarize_bytes(&on_disk, &path);
            assert_eq!(s.message_count, i + 1, "after an explicit flush everything is on disk");
        }
    }
    w.finish().unwrap();
    let full = std::fs::read(&path).unwrap();
    // Auto-finished 4 KiB chunks: a crash loses at most one chunk's worth of messages.
    let per_chunk_max = {
        let summary = mcap::Summary::read(&full).unwrap().unwrap();
        assert!(summary.chunk_indexes.len() >= 6);
        let mut most = 0u64;
        for ci in &summary.chunk_indexes {
            let n: u64 = summary.read_message_indexes(&full, ci).unwrap().values().map(|v| v.len() as u64).sum();
            most = most.max(n);
        }
        most
    };
    for (written, bytes) in &snapshots {
        let s = log::summarize_bytes(bytes, &path);
        assert!(s.message_count + per_chunk_max >= *written, "crash after {written}: only {} kept", s.message_count);
    }
    // Every cut of the finished file: no panic, a monotone count, the whole file at the end.
    let mut last = 0;
    for cut in (0..full.len()).step_by(97).chain([full.len()]) {
        let s = log::summarize_bytes(&full[..cut], &path);
        assert!(s.message_count >= last || cut < 8, "cut {cut}");
        last = s.message_count;
        if cut < full.len() && s.message_count < PER_FLUSH * 6 {
            assert!(s.damage.is_some(), "cut {cut}: lost messages without reporting damage");
        }
    }
    assert_eq!(last, PER_FLUSH * 6);
}

fn topic_counts(path: &Path) -> std::collections::BTreeMap<String, u64> {
    let s = log::summarize(path).unwrap();
    assert!(s.damage.is_none(), "{:?}", s.damage);
    s.channels.values().map(|c| (c.topic.clone(), c.message_count)).collect()
}

#[test]
fn import_rgbd_folder_first_frames() {
    use chiro_runtime::import::{self, RgbdOptions, topics};
    use chiro_runtime::wire::{self, ImageMsg, PoseStampedMsg};
    let Some(dir) = data_dir() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("rgbd.mcap");
    let opts = RgbdOptions { max_frames: Some(2), start_time_s: 100.0, ..Default::default() };
    let report = import::rgbd_folder(&dir.join("rgbd-7scenes"), &out, opts).unwrap();
    assert_eq!(report.messages.get(topics::COLOR), Some(&2));
    let counts = topic_counts(&out);
    for t in [topics::COLOR, topics::COLOR_INFO, topics::DEPTH, topics::GROUND_TRUTH_POSE] {
        assert_eq!(counts.get(t), Some(&2), "{t}");
    }
    let msgs = log::read_messages(&out).unwrap();
    let depth = msgs.iter().find(|m| m.topic == topics::DEPTH).unwrap();
    let img: ImageMsg = wire::decode(&depth.data).unwrap();
    assert_eq!((img.width, img.height, img.encoding.as_str(), img.step), (640, 480, "16UC1", 1280));
    let png = image::open(dir.join("rgbd-7scenes/frame-000000.depth.png")).unwrap().into_luma16();
    let d0 = u16::from_le_bytes([img.data[2 * (240 * 640 + 320)], img.data[2 * (240 * 640 + 320) + 1]]);
    assert_eq!(d0, png.get_pixel(320, 240).0[0]);
    // frame-000002 is stamped 2/30 s after the start.
    let poses: Vec<_> = msgs.iter().filter(|m| m.topic == topics::GROUND_TRUTH_POSE).collect();
    assert_eq!(poses[1].log_time_ns, 100_000_000_000 + 66_666_667);
    let p: PoseStampedMsg = wire::decode(&poses[0].data).unwrap();
    let text = std::fs::read_to_string(dir.join("rgbd-7scenes/frame-000000.pose.txt")).unwrap();
    let m: Vec<f64> = text.split_whitespace().map(|t| t.parse().unwrap()).collect();
    assert!((p.position.x - m[3]).abs() < 1e-12 && (p.position.z - m[11]).abs() < 1e-12);
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        p.orientation.w,
        p.orientation.x,
        p.orientation.y,
        p.orientation.z,
    ));
    let r = q.to_rotation_matrix();
    for i in 0..3 {
        for j in 0..3 {
            assert!((r[(i, j)] - m[i * 4 + j]).abs() < 1e-3, "R[{i}{j}]");
        }
    }
}

#[test]
fn import_gnss_and_imu_data_sets() {
    use chiro_runtime::import::{self, topics};
    let Some(dir) = data_dir() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let k = dir.join("imu-gps-kitti");
    let out = tmp.path().join("kitti.mcap");
    import::kitti_gtsam(&k.join("KittiEquivBiasedImu.txt"), &k.join("KittiGps_converted.txt"), &out).unwrap();
    let c = topic_counts(&out);
    assert_eq!((c[topics::IMU], c[topics::GPS_LOCAL]), (46_968, 470));

    let r = dir.join("gnss-rinex");
    let out = tmp.path().join("rinex.mcap");
    import::rinex(&r.join("07590920.05o"), &r.join("07590920.05n"), &out).unwrap();
    let c = topic_counts(&out);
    assert_eq!((c[topics::RINEX_OBS], c[topics::RINEX_OBS_HEADER], c[topics::RINEX_NAV]), (120, 1, 1));
    let s = log::summarize(&out).unwrap();
    // 2005-04-02 00:00:00 GPST = 23:59:47 UTC the day before (13 leap seconds); 30 s epochs.
    assert_eq!(s.start_ns, Some(chiro_types::Stamp::from_utc(2005, 4, 1, 23, 59, 47.0).as_nanos() as u64));
    // The last epoch is 00:59:30 plus the receiver's few-ms clock offset.
    let span_ns = s.end_ns.unwrap() - s.start_ns.unwrap();
    assert!(span_ns.abs_diff(119 * 30_000_000_000) < 10_000_000, "{span_ns}");

    let u = dir.join("gnss-imu-ublox-walk");
    let out = tmp.path().join("ublox.mcap");
    import::ublox(&u.join("gnss_1730.ubx"), Some(&u.join("imu_1730_sf.csv")), &out).unwrap();
    let msgs = log::read_messages(&out).unwrap();
    let frames: Vec<_> = msgs.iter().filter(|m| m.topic == topics::UBX).collect();
    let count = |class: u8, id: u8| frames.iter().filter(|m| m.data[2] == class && m.data[3] == id).count();
    assert_eq!((count(0x02, 0x15), count(0x02, 0x13), count(0x01, 0x07)), (536, 2328, 536));
    let raw = std::fs::read(u.join("gnss_1730.ubx")).unwrap();
    let kept: usize = frames.iter().map(|m| m.data.len()).sum();
    // The rest of the file (136,199 bytes, counted with a regex over `$G...\r\n`) is NMEA
    // text the receiver interleaved.
    assert_eq!(raw.len() - kept, 136_199);
    let imu = msgs.iter().filter(|m| m.topic == topics::IMU).count();
    assert!(imu > 10_000, "{imu}");
}

#[test]
fn importers_reject_bad_input_with_the_place() {
    use chiro_runtime::import;
    let tmp = tempfile::tempdir().unwrap();
    let imu = tmp.path().join("imu.txt");
    let gps = tmp.path().join("gps.txt");
    std::fs::write(&imu, "Time dt ax ay az wx wy wz\n1 0 0 0 9.8 0 0 0\n2 0 nan 0 0 0 0 0\n").unwrap();
    std::fs::write(&gps, "Time,X,Y,Z\n1,0,0,0\n").unwrap();
    let e = import::kitti_gtsam(&imu, &gps, &tmp.path().join("o.mcap")).unwrap_err().to_string();
    assert!(e.contains("imu.txt:3") && e.contains("nan"), "{e}");
    std::fs::write(&gps, "Time,X,Y,Z\n1,0,0\n").unwrap();
    std::fs::write(&imu, "Time dt ax ay az wx wy wz\n").unwrap();
    let e = import::kitti_gtsam(&imu, &gps, &tmp.path().join("o.mcap")).unwrap_err().to_string();
    assert!(e.contains("gps.txt:2") && e.contains("4 columns"), "{e}");
    let ubx = tmp.path().join("x.ubx");
    std::fs::write(&ubx, [0xB5u8, 0x62, 1, 7, 200, 0, 1, 2]).unwrap();
    let e = import::ublox(&ubx, None, &tmp.path().join("o.mcap")).unwrap_err().to_string();
    assert!(e.contains("no valid UBX frame"), "{e}");
    let e = import::rgbd_folder(tmp.path(), &tmp.path().join("o.mcap"), Default::default()).unwrap_err().to_string();
    assert!(e.contains("camera-intrinsics.txt"), "{e}");
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]
    /// The UBX framer on random bytes, and on valid frames cut anywhere: never a panic, and
    /// only checksum-valid frames come out.
    #[test]
    fn ubx_framer_never_panics(bytes in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..400), cut in 0usize..64) {
        let (frames, _) = chiro_runtime::import::ubx_frames(&bytes);
        for f in frames { proptest::prop_assert_eq!(f.raw.len(), f.payload.len() + 8); }
        let mut good = vec![0xB5u8, 0x62, 0x01, 0x07, 4, 0, 1, 2, 3, 4];
        let (mut a, mut b) = (0u8, 0u8);
        for x in &good[2..] { a = a.wrapping_add(*x); b = b.wrapping_add(a); }
        good.extend([a, b]);
        let twice = [good.clone(), good].concat();
        proptest::prop_assert_eq!(chiro_runtime::import::ubx_frames(&twice).0.len(), 2);
        let cut = cut.min(twice.len());
        let n = chiro_runtime::import::ubx_frames(&twice[..cut]).0.len();
        proptest::prop_assert_eq!(n, cut / 12);
    }
}

/// Lock-step runs of the same input give byte-identical logs; the pose stage turns the
/// ground-truth channel into `/chiro/pose` and `/tf`; inputs are passed through.
#[test]
fn lockstep_run_is_byte_identical_and_passes_inputs_through() {
    use chiro_runtime::import::{self, RgbdOptions, topics};
    use chiro_runtime::pipeline::{self, Pace, PoseStage, RuntimeConfig, Stage};
    let Some(dir) = data_dir() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("in.mcap");
    import::rgbd_folder(&dir.join("rgbd-7scenes"), &input, RgbdOptions { max_frames: Some(2), ..Default::default() })
        .unwrap();
    let cfg = RuntimeConfig::default();
    let stages = || -> Vec<Box<dyn Stage>> {
        let tsdf = chiro_runtime::tsdf_stage::TsdfStage::new(&Default::default(), &cfg.pose_source).unwrap();
        vec![Box::new(PoseStage::new(&cfg.pose_source)), Box::new(tsdf)]
    };
    let (a, b, c) = (tmp.path().join("a.mcap"), tmp.path().join("b.mcap"), tmp.path().join("c.mcap"));
    let report = pipeline::run(&input, &a, stages(), Pace::Lockstep, &cfg).unwrap();
    pipeline::run(&input, &b, stages(), Pace::Lockstep, &cfg).unwrap();
    assert_eq!(report.input_messages, 8);
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap(), "lockstep output differs between runs");
    let counts = topic_counts(&a);
    for t in [topics::COLOR, topics::DEPTH, topics::COLOR_INFO, topics::GROUND_TRUTH_POSE, topics::POSE, topics::TF] {
        assert_eq!(counts.get(t), Some(&2), "{t}");
    }
    assert_eq!(counts.get(topics::DIAGNOSTICS), Some(&1));
    assert_eq!(report.stages[1].processed, 8);
    let mesh = chiro_runtime::tsdf_stage::mesh_from_log(&a).unwrap();
    assert!(
        mesh.blocks > 10 && mesh.triangles.len() > 1000,
        "{} blocks {} triangles",
        mesh.blocks,
        mesh.triangles.len()
    );
    // The scene is about 4 m x 3 m x 3 m: every vertex lies within it.
    assert!(mesh.positions.iter().all(|p| p.iter().all(|x| x.abs() < 6.0)));
    // Threaded fast pacing: same messages (order and diagnostics may differ), none lost.
    let r = pipeline::run(&input, &c, stages(), Pace::Fast, &cfg).unwrap();
    let fast = topic_counts(&c);
    assert_eq!(fast.get(topics::POSE).copied().unwrap_or(0) + r.stages[0].dropped, 2);
    assert_eq!(fast.get(topics::COLOR), Some(&2));
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig {
        cases: 64,
        rng_seed: proptest::test_runner::RngSeed::Fixed(20261213),
        ..proptest::prelude::ProptestConfig::default()
    })]
    /// MCAP summaries of random bytes, with and without a valid magic in front, and of a real
    /// log truncated anywhere: never a panic; damage reported unless the file is whole.
    #[test]
    fn mcap_summary_of_random_or_truncated_bytes(
        bytes in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..600),
        at in 0usize..4000,
    ) {
        let p = Path::new("fuzz.mcap");
        let s = log::summarize_bytes(&bytes, p);
        proptest::prop_assert!(s.damage.is_some());
        let with_magic = [mcap::MAGIC, &bytes[..]].concat();
        let _ = log::summarize_bytes(&with_magic, p);
        let mut good = fuzz_log().clone();
        let at = at % good.len();
        good.truncate(at);
        let s = log::summarize_bytes(&good, p);
        proptest::prop_assert!(s.damage.is_some());
    }

    /// A real log with random bytes overwritten anywhere: never a panic or an abort. mcap 0.26's
    /// `MessageStream` reserved a corrupt record length found inside a chunk (it sets no record
    /// length limit) and the process aborted; the scan now opens chunks with a limit. Every
    /// message kept is one that was written, and fewer than all means damage was reported.
    #[test]
    fn mcap_summary_of_corrupted_log(
        at in 0usize..4000,
        junk in proptest::collection::vec(proptest::prelude::any::<u8>(), 1..16),
    ) {
        let p = Path::new("fuzz.mcap");
        let mut good = fuzz_log().clone();
        let at = at % good.len();
        for (i, b) in junk.iter().enumerate() {
            if let Some(x) = good.get_mut(at + i) { *x ^= b | 1; }
        }
        let s = log::summarize_bytes(&good, p);
        proptest::prop_assert!(s.message_count <= 100);
        if s.message_count < 100 { proptest::prop_assert!(s.damage.is_some()); }
    }
}

fn fuzz_log() -> &'static Vec<u8> {
    static LOG: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
    LOG.get_or_init(|| {
        use chiro_runtime::wire::{Header, PoseStampedMsg};
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("f.mcap");
        let mut w = LogWriter::create_with(&path, log::Compression::Zstd, 4096).unwrap();
        for i in 0..100 {
            let msg =
                PoseStampedMsg { header: Header { sec: i, nanosec: 0, frame_id: "w".into() }, ..Default::default() };
            w.write_ros("/p", i as u64, &msg).unwrap();
        }
        w.finish().unwrap();
        std::fs::read(&path).unwrap()
    })
}

/// Regression: a chunk header claiming ~1.5e18 B uncompressed made the mcap crate abort the
/// process on allocation (found by the property test above). It must be reported instead.
#[test]
fn chunk_claiming_an_impossible_size_is_damage_not_an_abort() {
    let mut bytes = fuzz_log().clone();
    // Walk the record framing (opcode u8, length u64) to the first chunk (opcode 0x06).
    let mut at = mcap::MAGIC.len();
    let chunk = loop {
        let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
        if bytes[at] == 0x06 {
            break at;
        }
        at += 9 + len;
    };
    // uncompressed_size sits after the record header and the two u64 times.
    bytes[chunk + 9 + 16..chunk + 9 + 24].copy_from_slice(&1_519_143_629_599_604_767u64.to_le_bytes());
    let s = log::summarize_bytes(&bytes, Path::new("huge.mcap"));
    let e = s.damage.expect("damage reported").to_string();
    assert!(e.contains("huge.mcap") && e.contains(&format!("byte {chunk}")) && e.contains("claims"), "{e}");
}

/// `--seek` skips the first seconds, `--loop` plays the rest again shifted in time, and the
/// periodic diagnostics carry per-stage counters (no timings in lockstep, so runs stay
/// byte-identical).
#[test]
fn seek_loop_and_periodic_diagnostics() {
    use chiro_runtime::import::topics;
    use chiro_runtime::pipeline::{self, Pace, PoseStage, RunOptions, RuntimeConfig, Stage};
    use chiro_runtime::wire::{Header, PoseStampedMsg, Quaternion};
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("in.mcap");
    let mut w = LogWriter::create(&input).unwrap();
    for i in 0..300u64 {
        let msg = PoseStampedMsg {
            header: Header { sec: 0, nanosec: 0, frame_id: "w".into() },
            orientation: Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 },
            ..Default::default()
        };
        w.write_ros(topics::GROUND_TRUTH_POSE, i * 10_000_000, &msg).unwrap();
    }
    w.finish().unwrap();
    let cfg = RuntimeConfig::default();
    let stages = || -> Vec<Box<dyn Stage>> { vec![Box::new(PoseStage::new(&cfg.pose_source))] };
    let opts = RunOptions { pace: Pace::Lockstep, seek_s: 1.0, loops: 2, stop: None };
    let (a, b) = (tmp.path().join("a.mcap"), tmp.path().join("b.mcap"));
    let report = pipeline::run_with(&input, &a, stages(), &opts, &cfg).unwrap();
    pipeline::run_with(&input, &b, stages(), &opts, &cfg).unwrap();
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    // 1 s of 3 skipped: 200 messages per pass.
    assert_eq!(report.input_messages, 400);
    let msgs = log::read_messages(&a).unwrap();
    let poses: Vec<u64> = msgs.iter().filter(|m| m.topic == topics::POSE).map(|m| m.log_time_ns).collect();
    assert_eq!(poses.len(), 400);
    assert_eq!(poses[0], 1_000_000_000);
    assert!(poses.windows(2).all(|w| w[0] < w[1]), "log time goes back between passes");
    // Pass 2 starts one span (1.99 s) plus the 1 ms gap after pass 1.
    assert_eq!(poses[200], 1_000_000_000 + 1_990_000_000 + pipeline::LOOP_GAP_NS);
    let diags: Vec<String> = msgs
        .iter()
        .filter(|m| m.topic == topics::DIAGNOSTICS)
        .map(|m| String::from_utf8(m.data.clone()).unwrap())
        .collect();
    // Every 1 s of log time over ~4 s, plus the final one.
    assert!(diags.len() >= 4, "{diags:?}");
    assert!(diags[0].contains("\"processed\":") && !diags[0].contains("latency"), "{}", diags[0]);
    assert!(diags.last().unwrap().contains("\"final\":true"));
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig {
        cases: 48,
        rng_seed: proptest::test_runner::RngSeed::Fixed(20261213),
        ..proptest::prelude::ProptestConfig::default()
    })]
    /// Every importer on random bytes, and on valid-looking headers followed by random fields
    /// (numbers, NaN, missing columns, junk): never a panic; an error or a log that reads back.
    #[test]
    fn importers_never_panic_on_random_input(
        junk in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..800),
        fields in proptest::collection::vec(
            proptest::prop_oneof![
                proptest::prelude::Just("nan".to_owned()),
                proptest::prelude::Just("".to_owned()),
                proptest::prelude::Just("1e308".to_owned()),
                proptest::prelude::Just("-0".to_owned()),
                proptest::prelude::Strategy::prop_map(-1e3f64..1e3, |x| format!("{x}")),
                proptest::prelude::Strategy::prop_map(0u32..5000, |x| x.to_string()),
            ],
            0..60,
        ),
        width in 1usize..10,
    ) {
        use chiro_runtime::import;
        let tmp = tempfile::tempdir().unwrap();
        let p = |n: &str| tmp.path().join(n);
        let out = p("o.mcap");
        let lines: Vec<String> = fields.chunks(width).map(|c| c.join(" ")).collect();
        let csv: Vec<String> = fields.chunks(width).map(|c| c.join(",")).collect();
        std::fs::write(p("imu.txt"), format!("Time dt ax ay az wx wy wz\n{}\n", lines.join("\n"))).unwrap();
        std::fs::write(p("gps.txt"), format!("Time,X,Y,Z\n{}\n", csv.join("\n"))).unwrap();
        std::fs::write(p("junk"), &junk).unwrap();
        let read_back = |r: Result<import::ImportReport, import::ImportError>| {
            if r.is_ok() { log::read_messages(&out).map(|_| ()).unwrap(); }
        };
        read_back(import::kitti_gtsam(&p("imu.txt"), &p("gps.txt"), &out));
        read_back(import::kitti_gtsam(&p("junk"), &p("junk"), &out));
        read_back(import::rinex(&p("junk"), &p("junk"), &out));
        let obs = format!(
            "     2.11           OBSERVATION DATA    G (GPS)             RINEX VERSION / TYPE\n\
                  2    C1    L1                                          # / TYPES OF OBSERV\n\
                                                                         END OF HEADER\n {}\n",
            lines.join("\n ")
        );
        std::fs::write(p("obs"), obs).unwrap();
        read_back(import::rinex(&p("obs"), &p("junk"), &out));
        read_back(import::ublox(&p("junk"), Some(&p("imu.txt")), &out));
        read_back(import::ublox(&p("junk"), Some(&p("junk")), &out));
        std::fs::write(p("camera-intrinsics.txt"), lines.join("\n")).unwrap();
        std::fs::write(p("frame-000000.pose.txt"), lines.join("\n")).unwrap();
        std::fs::write(p("frame-000000.depth.png"), &junk).unwrap();
        std::fs::write(p("frame-000000.color.png"), &junk).unwrap();
        read_back(import::rgbd_folder(tmp.path(), &out, Default::default()));
    }
}
