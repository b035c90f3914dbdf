//! `chiro sim -o log.mcap`: the log is byte-identical across runs and thread counts, and a
//! noise-free log read back through chiro-runtime's reader and wire types is self-consistent:
//! depth and labels agree with the labelled mesh, the IMU integrates to the logged true
//! trajectory, the pseudoranges agree with the logged geometry, clocks and delays, and the
//! scene graph carries the persons and the pet with their tracks.
// A test: a failed step should stop it loudly.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use chiro_runtime::import::topics;
use chiro_runtime::log::{LogMessage, read_messages};
use chiro_runtime::wire::{
    CameraInfoMsg, GnssEpochMsg, ImageMsg, ImuMsg, PoseStampedMsg, SimGnssTruthMsg, SimStateMsg, StringMsg, decode,
};
use chiro_sim::scene::Class;
use chiro_sim::{SimConfig, Simulation};
use chiro_types::gnss::{FREQ_L1, SPEED_OF_LIGHT};
use nalgebra::{Quaternion, Translation3, UnitQuaternion, Vector3};

const DURATION_S: &str = "3";
const RESOLUTION: &str = "48x36";

fn chiro_sim(out: &Path, seed: u64, threads: usize, noise_free: bool) {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_chiro"));
    cmd.args(["sim", "--duration", DURATION_S, "--resolution", RESOLUTION, "--seed", &seed.to_string(), "-o"])
        .arg(out)
        .env("RAYON_NUM_THREADS", threads.to_string());
    if noise_free {
        cmd.arg("--noise-free");
    }
    let o = cmd.output().unwrap();
    assert!(o.status.success(), "chiro sim failed: {}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn same_seed_same_bytes_across_runs_and_thread_counts() {
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| -> PathBuf { dir.path().join(name) };
    chiro_sim(&path("a.mcap"), 5, 1, false);
    chiro_sim(&path("b.mcap"), 5, 2, false);
    chiro_sim(&path("c.mcap"), 5, 2, false);
    chiro_sim(&path("d.mcap"), 6, 2, false);
    let bytes = |name: &str| std::fs::read(path(name)).unwrap();
    let a = bytes("a.mcap");
    assert!(a.len() > 100_000, "{} bytes", a.len());
    assert!(a == bytes("b.mcap"), "1 and 2 threads differ");
    assert!(a == bytes("c.mcap"), "two runs differ");
    assert!(a != bytes("d.mcap"), "another seed gives the same log");
}

fn by_topic(messages: &[LogMessage]) -> BTreeMap<&str, Vec<&LogMessage>> {
    let mut out: BTreeMap<&str, Vec<&LogMessage>> = BTreeMap::new();
    for m in messages {
        out.entry(m.topic.as_str()).or_default().push(m);
    }
    out
}

#[test]
fn noise_free_log_is_self_consistent() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("nf.mcap");
    chiro_sim(&path, 2, 2, true);
    let messages = read_messages(&path).unwrap();
    let topics_ = by_topic(&messages);

    // The same simulation in process: the log holds every sample, on the topics `chiro run` reads.
    let config = SimConfig {
        seed: 2,
        duration_s: DURATION_S.parse().unwrap(),
        width: 48,
        height: 36,
        noise_free: true,
        ..SimConfig::default()
    };
    let sim = Simulation::new(config).unwrap();
    let (n_imu, n_frames, n_gnss) = sim.counts();
    let count = |t: &str| topics_.get(t).map_or(0, Vec::len) as u64;
    for t in [topics::COLOR, topics::COLOR_INFO, topics::DEPTH, topics::GROUND_TRUTH_POSE] {
        assert_eq!(count(t), n_frames, "{t}");
    }
    assert_eq!(count("/camera/labels/image_raw"), n_frames);
    assert_eq!(count("/camera/instances/image_raw"), n_frames);
    assert_eq!(count(topics::IMU), n_imu);
    assert_eq!(count("/sim/truth/state"), n_imu);
    assert_eq!(count("/gnss/raw"), n_gnss);
    assert_eq!(count("/sim/truth/gnss"), n_gnss);
    let mut last = 0;
    for m in &messages {
        assert!(m.log_time_ns >= last, "log time goes backwards on {}", m.topic);
        last = m.log_time_ns;
    }

    // Depth and labels against the labelled mesh, from the logged intrinsics and poses.
    let mesh = sim.scene().mesh();
    let info: CameraInfoMsg = decode(&topics_[topics::COLOR_INFO][0].data).unwrap();
    let (fx, fy, cx, cy) = (info.k[0], info.k[4], info.k[2], info.k[5]);
    let mut checked = 0;
    for k in [0usize, 15, 30] {
        let pose: PoseStampedMsg = decode(&topics_[topics::GROUND_TRUTH_POSE][k].data).unwrap();
        let depth: ImageMsg = decode(&topics_[topics::DEPTH][k].data).unwrap();
        let labels: ImageMsg = decode(&topics_["/camera/labels/image_raw"][k].data).unwrap();
        let instances: ImageMsg = decode(&topics_["/camera/instances/image_raw"][k].data).unwrap();
        assert_eq!((depth.encoding.as_str(), labels.encoding.as_str()), ("16UC1", "mono8"));
        assert_eq!(instances.encoding, "mono16");
        let q = pose.orientation;
        let rotation = UnitQuaternion::from_quaternion(Quaternion::new(q.w, q.x, q.y, q.z));
        let origin = Translation3::new(pose.position.x, pose.position.y, pose.position.z).vector;
        for y in (0..info.height as usize).step_by(3) {
            for x in (0..info.width as usize).step_by(3) {
                let i = y * info.width as usize + x;
                let label = labels.data[i];
                if label == Class::Person.id() || label == Class::Pet.id() {
                    continue; // agents move; the static mesh does not hold them
                }
                let dir = rotation * Vector3::new((x as f64 - cx) / fx, (y as f64 - cy) / fy, 1.0);
                let mm = u16::from_le_bytes([depth.data[2 * i], depth.data[2 * i + 1]]);
                let instance = u16::from_le_bytes([instances.data[2 * i], instances.data[2 * i + 1]]);
                match chiro_sim::render::cast_all_triangles(&mesh, &origin, &dir) {
                    Some((z, tri)) => {
                        assert_eq!(label, mesh.classes[tri].id(), "frame {k} pixel {x},{y}");
                        assert_eq!(u32::from(instance), mesh.instances[tri], "frame {k} pixel {x},{y}");
                        if mm > 0 {
                            let err = (f64::from(mm) / 1000.0 - z).abs();
                            assert!(err < 5e-4 + 1e-4 * z, "frame {k} pixel {x},{y}: {mm} mm vs {z} m");
                            checked += 1;
                        }
                    }
                    None => assert_eq!((mm, instance), (0, 0), "sky at frame {k} pixel {x},{y}"),
                }
            }
        }
    }
    assert!(checked > 150, "only {checked} depth pixels checked");

    // The logged IMU integrates to the logged true trajectory (strapdown, trapezoid rule).
    let states: Vec<SimStateMsg> = topics_["/sim/truth/state"].iter().map(|m| decode(&m.data).unwrap()).collect();
    let imu: Vec<ImuMsg> = topics_[topics::IMU].iter().map(|m| decode(&m.data).unwrap()).collect();
    let v = |x: &chiro_runtime::wire::Vector3| Vector3::new(x.x, x.y, x.z);
    let rot =
        |q: &chiro_runtime::wire::Quaternion| UnitQuaternion::from_quaternion(Quaternion::new(q.w, q.x, q.y, q.z));
    let gravity = Vector3::new(0.0, 0.0, -chiro_types::imu::STANDARD_GRAVITY);
    let (mut r, mut vel, mut p) = (rot(&states[0].orientation), v(&states[0].velocity), v(&states[0].position));
    let mut worst = (0.0f64, 0.0f64);
    for k in 1..imu.len() {
        let dt = imu[k].header.stamp().secs_since(imu[k - 1].header.stamp());
        let (g0, g1) = (v(&imu[k - 1].angular_velocity), v(&imu[k].angular_velocity));
        let r_next = r * UnitQuaternion::from_scaled_axis((g0 + g1) * 0.5 * dt);
        let a0 = r * v(&imu[k - 1].linear_acceleration) + gravity;
        let a1 = r_next * v(&imu[k].linear_acceleration) + gravity;
        p += vel * dt + (a0 * 2.0 + a1) * (dt * dt / 6.0);
        vel += (a0 + a1) * (dt * 0.5);
        r = r_next;
        worst.0 = worst.0.max((p - v(&states[k].position)).norm());
        worst.1 = worst.1.max(r.angle_to(&rot(&states[k].orientation)));
        assert_eq!(v(&states[k].gyro_bias), Vector3::zeros(), "noise-free: no biases");
    }
    assert!(worst.0 < 5e-3, "position drift {} m over {DURATION_S} s", worst.0);
    assert!(worst.1 < 1e-4, "attitude drift {} rad", worst.1);

    // Pseudoranges minus geometry and clocks are exactly the logged delays; Doppler is the range rate.
    let mut tracked = 0;
    for (raw, truth) in topics_["/gnss/raw"].iter().zip(&topics_["/sim/truth/gnss"]) {
        let raw: GnssEpochMsg = decode(&raw.data).unwrap();
        let truth: SimGnssTruthMsg = decode(&truth.data).unwrap();
        assert_eq!(raw.header.stamp(), truth.header.stamp());
        assert_eq!(raw.observations.len(), truth.satellites.len());
        for (o, t) in raw.observations.iter().zip(&truth.satellites) {
            assert_eq!(o.sat_id, t.sat_id);
            let c = SPEED_OF_LIGHT;
            let residual =
                o.pseudorange_m - t.geometric_range_m - c * (truth.rx_clock_bias_s - t.sat_clock_bias_s + t.tgd_s);
            assert!((residual - t.iono_m - t.tropo_m).abs() < 1e-6, "{}: residual {residual}", t.sat_id);
            assert!(((v(&t.sat_position_ecef) - v(&truth.receiver_ecef)).norm() - t.geometric_range_m).abs() < 1e-3);
            let expect = -(t.range_rate_mps + c * (truth.rx_clock_drift - t.sat_clock_drift)) / (c / FREQ_L1);
            assert!((o.doppler_hz - expect).abs() < 1e-9, "{}: Doppler", t.sat_id);
            assert_eq!((t.multipath_m, t.noise_m), (0.0, 0.0));
            tracked += 1;
        }
    }
    assert!(tracked >= 6 * n_gnss as usize, "{tracked} observations over {n_gnss} outdoor epochs");

    // The scene graph: persons and the pet as time-varying entities with tracks over the flight.
    let hsg: StringMsg = decode(&topics_["/sim/scene_graph"][0].data).unwrap();
    let g = chiro_hsg::io::chiro::from_str(&hsg.data, "/sim/scene_graph").unwrap();
    let moving: Vec<_> = g.vertices().filter(|v| v.attributes.is_time_varying()).collect();
    assert_eq!(moving.len(), sim.scene().truth.agents.len());
    assert!(moving.iter().all(|v| v.attributes.track().is_some_and(|t| t.samples().len() == 31)));
    let label_map: StringMsg = decode(&topics_["/sim/label_map"][0].data).unwrap();
    assert_eq!(label_map.data, sim.label_map().to_json_string());
}
