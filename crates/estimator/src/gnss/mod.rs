//! Raw GNSS: file readers (RINEX, u-blox UBX), broadcast-ephemeris satellite states with the
//! atmospheric and group-delay corrections, and single-point positioning.

pub mod ephemeris;
pub mod models;
pub mod rinex;
pub mod spp;
pub mod ubx;

pub use ephemeris::EphemerisStore;
pub use spp::{SppConfig, SppError, SppSolution, solve_all, solve_epoch};
