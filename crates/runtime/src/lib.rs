//! The chiro pipeline: stages over iceoryx2, MCAP record and replay, and the configuration.
//! The only crate that knows transports and file formats.
//!
//! Built so far:
//! - [`config::Config`]: one TOML table per crate, typed, unknown fields rejected with their
//!   place named, validated once at start.
//! - [`wire`]: the one wire module (version [`wire::WIRE_VERSION`]): ROS 2 CDR codecs for
//!   `sensor_msgs/Image`, `CameraInfo`, `Imu`, `NavSatFix`, `geometry_msgs/PoseStamped`,
//!   `PointStamped`, `TransformStamped`, `tf2_msgs/TFMessage`, with their `ros2msg` schemas.
//! - [`log`]: MCAP reading of our own (top-level records bounds-checked, chunks through mcap's
//!   sans-io reader with a record length limit, data-section and summary CRCs checked) that
//!   stops at the first damage with its byte offset and keeps what came before; the chunked,
//!   zstd-compressed, indexed log writer, which pushes every finished chunk to the file (a
//!   kill -9 loses at most the open chunk).
//! - [`import`]: RGB-D folders, KITTI/GTSAM IMU+GPS, u-blox UBX+IMU and RINEX into logs; the
//!   channel names of everything chiro reads and writes are [`import::topics`]; a log with
//!   other input names is read through the config's `[runtime.topics]`
//!   ([`pipeline::InputTopics`]) by `chiro run` and `chiro replay`.
//! - [`pipeline`]: the stage lifecycle, drop-oldest bounded queues, `realtime`/`fast`/`lockstep`
//!   pacing, seek and loop, an external stop (Ctrl-C / SIGTERM finish the output log), per-stage
//!   diagnostics every `diagnostics_period_s` of log time, and the pose stage (trajectory and
//!   `/tf` from a log's pose channel).
//! - [`ipc`]: iceoryx2 services with `#[repr(C)]` [`ipc::FrameHeader`]s in front of `[u8]`
//!   slices written in place, sized deliberately (the shared memory is logged); `replay`,
//!   `record` and `run_node` for running stages as separate processes; dead nodes' resources
//!   are cleaned at start (scoped to the pipeline's prefix) and Ctrl-C / SIGTERM end them
//!   cleanly. The recorder finds a stage process that died (kill -9) by iceoryx2's node
//!   liveness, warns naming the stage, counts it on `/chiro/diagnostics` and in its summary,
//!   and removes its stale resources so the stage can be started again.
//! - [`tsdf_stage`]: depth + color + poses into chiro-tsdf, each changed mesh block out as a
//!   Foxglove `SceneUpdate` entity; [`tsdf_stage::mesh_from_log`] rebuilds the mesh for PLY.
//!   Optionally fuses class-id images of a log channel (`runtime.labels_source`, e.g. a
//!   simulator's true labels) as semantics, and (`[hsg]`) runs chiro-hsg's builder over the map
//!   every `period_s` of log time and at the end, the graph out as chiro HSG JSON on
//!   `/chiro/hsg`.
//! - [`segnet_stage`] (`[segnet]`, off by default): BatNet on each color frame, `mono8` label
//!   images on `/chiro/labels` with the input's stamp, the label map on `/chiro/label_map`;
//!   bad frames are counted drops with a warning. A stage's [`pipeline::Stage::outputs`] go on
//!   to the later stages that accept them (segnet's labels into the TSDF stage).
//! - [`export`]: the trajectory as latitude/longitude/height, the last scene graph, label
//!   images as PNGs.
//!
//! - [`estimator_stage`] (`[estimator]`, off by default): chiro-estimator's sliding window
//!   ([`chiro_estimator::driver`]) on the log's IMU and raw GNSS (`/gnss/raw`, UBX, RINEX nav),
//!   publishing per GNSS epoch `world_from_body` on `/chiro/pose` and `/tf`, velocity, biases,
//!   covariance and status, a NavSatFix, the ENU origin once, and camera poses at the depth
//!   frames for the TSDF stage (`runtime.pose_source = "estimator"`); status only until it is
//!   initialized; bad inputs are skipped and counted.
//!
//! - [`stages`]: the stages a config asks for, all for `chiro run` or one for `chiro node
//!   <stage>` (pose, estimator, segnet, tsdf, hsg), which runs it as its own process on the
//!   same iceoryx2 services ([`ipc::run_node`], channels [`ipc::service_topics`]); each node
//!   publishes its own diagnostics (latency, drops from sequence gaps, the stage's counters)
//!   and the recorder writes `stage_started` / `stage_died` events, so a stage killed mid-run is
//!   reported and started again without the others: by hand, or automatically by `chiro node
//!   <stage> --restart` (a supervisor that waits for the recorder to report the death,
//!   [`ipc::dead_node_pids`], and starts the stage again, at most `--max-restarts` times).
//! - The TSDF stage's integrator is chiro-tsdf's projective one by default (`[tsdf] integrator
//!   = "merged"` for the paper's); `[tsdf] max_blocks` / `keep_radius_m` bound the map, the
//!   dropped blocks counted in the stage's diagnostics. The scene graph also goes out as
//!   deltas (`/chiro/hsg/delta`, [`tsdf_stage::HsgDelta`]).
//!
//! Not built yet: visual factors in the estimator stage in GNSS/IMU mode (it subscribes to the
//! images but ignores them); restart of a dead stage thread inside `chiro run` (one process:
//! a stage that must be restartable runs as `chiro node <stage> --restart`); the HSG process
//! keeps its own map (chiro-tsdf has no way to ship its volume between processes).
//!
//! ```
//! use chiro_runtime::config::Config;
//! use chiro_runtime::wire::{self, Header, PoseStampedMsg};
//! let cfg = Config::from_toml_str("[tsdf]\nvoxel_size_m = 0.1\ntruncation_m = 0.3\n", "inline").unwrap();
//! assert_eq!(cfg.tsdf.map.voxel_size_m, 0.1);
//! assert!(Config::from_toml_str("[tsdf]\nvoxel_size = 0.1\n", "inline").is_err());
//!
//! let pose = PoseStampedMsg { header: Header { sec: 3, nanosec: 0, frame_id: "world".into() }, ..Default::default() };
//! let bytes = wire::encode(&pose);
//! assert_eq!(wire::decode::<PoseStampedMsg>(&bytes).unwrap(), pose);
//! assert!(wire::decode::<PoseStampedMsg>(&bytes[..bytes.len() - 1]).is_err());
//! ```
#![warn(missing_docs)]

pub mod config;
pub mod estimator_stage;
pub mod export;
pub mod fit;
pub mod import;
pub mod ipc;
pub mod log;
pub mod normalize;
pub mod pipeline;
pub mod segnet_stage;
pub mod stages;
pub mod tsdf_stage;
pub mod wire;
