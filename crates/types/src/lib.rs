//! Shared domain types of chiro: the vocabulary the estimator, the segmentation network, the
//! TSDF, the scene graph, the simulator and the runtime agree on. No I/O beyond parsing text
//! handed in by the caller.
//!
//! - [`Stamp`]: integer nanoseconds since the Unix epoch (UTC); [`GpsTime`] converts at the edge.
//! - [`Transform`]: a rigid transform typed by its two frames, `Transform<World, Body>` is
//!   `world_from_body`; compositions read right to left.
//! - [`ImuSample`] with [`Gyro`] / [`Accel`] newtypes so the two cannot be swapped.
//! - [`PinholeCamera`] with optional [`Distortion`].
//! - Borrowed image views with stride: [`ImageView`] for RGB8, depth (u16 mm / f32 m), labels,
//!   and [`ProbabilityView`] for per-class probabilities.
//! - [`LabelMap`]: id, name, color and [`Role`] per class, with its JSON file format.
//! - [`gnss`]: satellite ids, raw observations, broadcast ephemerides and orbit evaluation;
//!   [`geo`]: WGS-84 ECEF ↔ geodetic ↔ local ENU.
//!
//! ```
//! use chiro_types::{Body, Camera, Stamp, Transform};
//! use nalgebra::{Isometry3, Point3, Vector3};
//!
//! let body_from_camera: Transform<Body, Camera> =
//!     Transform::new(Isometry3::translation(0.1, 0.0, 0.0));
//! let point_in_camera = Point3::new(0.0, 0.0, 2.0);
//! let point_in_body = body_from_camera.transform_point(&point_in_camera);
//! assert_eq!(point_in_body, Point3::new(0.1, 0.0, 2.0));
//! assert_eq!(Stamp::from_secs_f64(1.5).as_nanos(), 1_500_000_000);
//! # let _ = Vector3::<f64>::zeros();
//! ```
#![warn(missing_docs)]

pub mod camera;
pub mod frame;
pub mod geo;
pub mod gnss;
pub mod image;
pub mod imu;
pub mod labels;
pub mod time;

pub use camera::{Distortion, PinholeCamera};
pub use frame::{Body, Camera, Frame, Odom, StampedTransform, Transform, World};
pub use image::{DepthM, DepthMm, ImageError, ImageView, ImageViewMut, Label, ProbabilityView, Rgb8};
pub use imu::{Accel, Gyro, ImuSample};
pub use labels::{LabelEntry, LabelMap, LabelMapError, Role};
pub use time::{GpsTime, Stamp};
