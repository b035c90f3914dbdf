//! The chiro pipeline: stages over iceoryx2, MCAP record and replay, and the configuration.
//! The only crate that knows transports and file formats.
//!
//! Built so far:
//! - [`config::Config`]: one TOML table per crate, typed, unknown fields rejected with their
//!   place named, validated once at start.
//! - [`wire`]: the one wire module (version [`wire::WIRE_VERSION`]): ROS 2 CDR codecs for
//!   `sensor_msgs/Image`, `CameraInfo`, `Imu`, `NavSatFix`, `geometry_msgs/PoseStamped`,
//!   `PointStamped`, `TransformStamped`, `tf2_msgs/TFMessage`, with their `ros2msg` schemas.
//! - [`log`]: MCAP summaries that degrade gracefully on damaged files, and the chunked,
//!   zstd-compressed, indexed log writer.
//! - [`import`]: RGB-D folders, KITTI/GTSAM IMU+GPS, u-blox UBX+IMU and RINEX into logs.
//! - [`pipeline`]: the stage lifecycle, drop-oldest bounded queues, `realtime`/`fast`/`lockstep`
//!   pacing, and the pose stage (trajectory and `/tf` from a log's pose channel).
//! - [`ipc`]: iceoryx2 services with `#[repr(C)]` [`ipc::FrameHeader`]s in front of `[u8]`
//!   slices written in place, sized deliberately (the shared memory is logged); `replay`,
//!   `record` and `run_node` for running stages as separate processes; dead nodes' resources
//!   are cleaned at start and Ctrl-C / SIGTERM end them cleanly.
//! - [`tsdf_stage`]: depth + color + poses into chiro-tsdf, each changed mesh block out as a
//!   Foxglove `SceneUpdate` entity; [`tsdf_stage::mesh_from_log`] rebuilds the mesh for PLY.
//!
//! Not built yet: the estimator, segnet and HSG stages in the pipeline (and so label and
//! scene-graph outputs and their exports), seek/loop in `chiro run`, per-stage process
//! supervision/restart.
//!
//! ```
//! use chiro_runtime::config::Config;
//! use chiro_runtime::wire::{self, Header, PoseStampedMsg};
//! let cfg = Config::from_toml_str("[tsdf]\nvoxel_size_m = 0.1\ntruncation_m = 0.3\n", "inline").unwrap();
//! assert_eq!(cfg.tsdf.voxel_size_m, 0.1);
//! assert!(Config::from_toml_str("[tsdf]\nvoxel_size = 0.1\n", "inline").is_err());
//!
//! let pose = PoseStampedMsg { header: Header { sec: 3, nanosec: 0, frame_id: "world".into() }, ..Default::default() };
//! let bytes = wire::encode(&pose);
//! assert_eq!(wire::decode::<PoseStampedMsg>(&bytes).unwrap(), pose);
//! assert!(wire::decode::<PoseStampedMsg>(&bytes[..bytes.len() - 1]).is_err());
//! ```
#![warn(missing_docs)]

pub mod config;
pub mod import;
pub mod ipc;
pub mod log;
pub mod pipeline;
pub mod tsdf_stage;
pub mod wire;
