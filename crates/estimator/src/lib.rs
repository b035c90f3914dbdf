//! LDMF state estimation (paper section 3): camera, IMU and raw GNSS tightly coupled in a
//! sliding-window factor graph.
//!
//! This crate holds the numerics only: it takes `chiro-types` values and returns estimates; it
//! knows nothing of transports or file formats beyond the GNSS text/binary formats it parses.
//!
//! Built so far:
//! - [`so3`]: the rotation group's exponential and logarithm with their right Jacobians.
//! - [`gnss`]: RINEX 2.1x/3.0x observation and navigation readers ([`gnss::rinex`]),
//!   broadcast-ephemeris satellite states with group delay ([`gnss::EphemerisStore`]), the
//!   Klobuchar and Saastamoinen models ([`gnss::models`]), and single-point positioning with
//!   Doppler velocity ([`gnss::solve_epoch`]); a u-blox UBX reader ([`gnss::ubx`]: RXM-RAWX,
//!   RXM-SFRBX with GPS LNAV and Galileo I/NAV ephemeris decoding, NAV-PVT).
//! - [`preintegration`]: on-manifold IMU preintegration (Forster et al.) with covariance,
//!   bias Jacobians, first-order bias correction, re-integration, and the IMU factor's
//!   residual with analytic Jacobians.
//! - [`window`]: the tightly coupled sliding-window factor graph (Eq. 1 states: orientation,
//!   velocity, position, biases per keyframe; receiver clock bias and drift per GNSS epoch; the
//!   odometry-to-world yaw ψ): IMU, bias-walk, pseudorange, Doppler, clock-walk, position and
//!   prior factors with analytic Jacobians, Huber/Cauchy kernels and outlier rejection,
//!   Levenberg–Marquardt on faer's sparse Cholesky, and Schur-complement marginalization of
//!   the oldest keyframe into the prior of Eq. 2. [`window::init`] starts it coarse-to-fine
//!   as GVINS does: SPP with Doppler velocity on the first epochs, the ENU anchor at the first
//!   good fix, then ψ in closed form from the Doppler velocity increments against the
//!   IMU-propagated ones (a drift projected out), with typed errors for too few epochs or satellites and
//!   for a start whose velocity does not change (ψ unobservable).
//! - [`driver`]: the online driver of the window (IMU readings and GNSS epochs in, one
//!   estimate per keyframe out; initialization retried until it succeeds), which `chiro run`'s
//!   estimator stage runs.
//! - [`vio`]: RGB-D visual–inertial odometry: VINS-Mono-style initialization with
//!   depth-metric translations ([`window::init::align_visual_inertial`]: gyro bias, gravity,
//!   velocities), then the window with IMU and inverse-depth visual factors; degraded status,
//!   bounded IMU propagation and reinitialization when tracking is lost. The driver runs it as
//!   [`driver::DriverMode::Vio`] ([`driver::Driver::with_vio`]). [`vio::gnss_align`] fixes ψ
//!   and the ENU anchor of a VIO trajectory from SPP positions and Doppler velocities (closed
//!   form, refitted while satellites are there, kept indoors); [`vio::gnss_fusion`] runs it in
//!   the driver (`push_epoch` + `poll`: world ENU estimates once aligned) and, tightly coupled
//!   (`VioConfig::gnss.tightly_coupled`), puts each epoch's pseudoranges and Dopplers into the
//!   visual window (clocks, ψ as a variable, the VIO position gauge released).
//! - [`kitti`]: GTSAM's `IMUKittiExampleGPS` on the window (example `kitti_imu_gps`).
//! - [`vision`]: the visual front end (Shi–Tomasi corners on a grid, pyramidal KLT with a
//!   forward–backward check, fundamental-matrix RANSAC, parallax keyframes, depth from an
//!   RGB-D depth image): per frame a [`vision::VisionFrame`] of [`vision::FeatureObservation`]s.
//!
//! Not built yet: BeiDou/GLONASS broadcast decoding and GLONASS orbit integration, carrier
//! phase.
//!
//! ```
//! use chiro_estimator::so3;
//! use nalgebra::Vector3;
//!
//! let phi = Vector3::new(0.1, -0.2, 0.3);
//! let r = so3::exp(&phi);
//! assert!((so3::log(&r) - phi).norm() < 1e-12);
//!
//! // Preintegrate 1 s of a stationary, level IMU: the prediction stays put.
//! use chiro_estimator::preintegration::{ImuBias, ImuNoise, NavState, Preintegrated};
//! let mut pim = Preintegrated::new(ImuNoise::default(), ImuBias::default());
//! for _ in 0..100 {
//!     pim.integrate(&Vector3::new(0.0, 0.0, 9.81), &Vector3::zeros(), 0.01).unwrap();
//! }
//! let start = NavState { rotation: so3::exp(&Vector3::zeros()), velocity: Vector3::zeros(), position: Vector3::zeros() };
//! let end = pim.predict(&start, &ImuBias::default(), &Vector3::new(0.0, 0.0, -9.81));
//! assert!(end.position.norm() < 1e-12 && (pim.dt_s() - 1.0).abs() < 1e-12);
//!
//! // A two-keyframe window: the IMU says "stood still for 1 s", a fix says "1 m east"; the
//! // solve splits the difference by the sigmas.
//! use chiro_estimator::window::{InitialPrior, PositionFactor, RobustKernel, SlidingWindow, WindowConfig};
//! let prior = InitialPrior {
//!     stamp_s: 0.0,
//!     nav: start,
//!     nav_sigmas: [0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01],
//!     bias: ImuBias::default(),
//!     bias_sigmas: [0.1, 0.1, 0.1, 0.01, 0.01, 0.01],
//!     yaw_rad: 0.0,
//!     yaw_sigma: 1.0,
//! };
//! let mut window = SlidingWindow::new(WindowConfig::default(), &prior).unwrap();
//! let k = window.add_keyframe(1.0, pim, None).unwrap();
//! let nav = window.keyframes()[k].nav;
//! let fix = PositionFactor::new(nav, Vector3::new(1.0, 0.0, 0.0), Vector3::repeat(1.0), Vector3::zeros(), RobustKernel::None);
//! window.add_factor(Box::new(fix.unwrap()));
//! window.solve().unwrap();
//! let (_, est, _) = window.latest().unwrap();
//! assert!(est.position.x > 0.0 && est.position.x < 0.1, "{}", est.position.x);
//! ```
#![warn(missing_docs)]
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used))]

pub mod align;
pub mod driver;
pub mod gnss;
pub mod kitti;
pub mod preintegration;
pub mod rgbd;
pub mod so3;
pub mod vio;
pub mod vision;
pub mod window;

/// What can go wrong in estimation.
#[derive(Debug, thiserror::Error)]
pub enum EstimatorError {
    /// A measurement was not finite or out of its physical range.
    #[error("invalid measurement at {stamp}: {what}")]
    InvalidMeasurement {
        /// When.
        stamp: chiro_types::Stamp,
        /// What was wrong.
        what: String,
    },
}
