//! A simulated building and flight with full ground truth: procedural multi-story scenes,
//! smooth trajectories, and RGB / depth / labels / IMU / raw GNSS rendered along them,
//! deterministic from a seed.
//!
//! Built so far: the scenario vocabulary ([`Scenario`]) and the simulation request
//! ([`SimConfig`]) with its validation.
//!
//! ```
//! use chiro_sim::{Scenario, SimConfig};
//! let s: Scenario = "outdoor-to-indoor".parse().unwrap();
//! assert_eq!(s.name(), "outdoor-to-indoor");
//! SimConfig { scenario: s, ..SimConfig::default() }.validate().unwrap();
//! ```
#![warn(missing_docs)]

use std::str::FromStr;

/// A named procedural world.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Scenario {
    /// Two stories of offices and corridors joined by stairs.
    TwoStoryOffice,
    /// One story of rooms with furniture, a person and a pet.
    Apartment,
    /// A flight from the outdoor apron in through a door, then up the stairs.
    OutdoorToIndoor,
}

impl Scenario {
    /// Every scenario.
    pub const ALL: [Scenario; 3] = [Scenario::TwoStoryOffice, Scenario::Apartment, Scenario::OutdoorToIndoor];

    /// The name used on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Scenario::TwoStoryOffice => "two-story-office",
            Scenario::Apartment => "apartment",
            Scenario::OutdoorToIndoor => "outdoor-to-indoor",
        }
    }
}

/// Why a simulation request is unusable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimError {
    /// Unknown scenario name.
    #[error("unknown scenario `{0}` (known: two-story-office, apartment, outdoor-to-indoor)")]
    UnknownScenario(String),
    /// A parameter is out of range.
    #[error("sim: `{field}` = {value} is invalid: {why}")]
    Invalid {
        /// The field.
        field: &'static str,
        /// Its value.
        value: f64,
        /// The allowed range.
        why: &'static str,
    },
}

impl FromStr for Scenario {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Scenario::ALL.into_iter().find(|x| x.name() == s).ok_or_else(|| SimError::UnknownScenario(s.to_owned()))
    }
}

/// What to simulate.
#[derive(Debug, Clone, PartialEq)]
pub struct SimConfig {
    /// The world.
    pub scenario: Scenario,
    /// Random seed: the same seed gives the same bytes.
    pub seed: u64,
    /// Flight duration, s.
    pub duration_s: f64,
    /// Camera width, px.
    pub width: u32,
    /// Camera height, px.
    pub height: u32,
    /// Camera rate, Hz.
    pub camera_rate_hz: f64,
    /// IMU rate, Hz (200–400).
    pub imu_rate_hz: f64,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            scenario: Scenario::OutdoorToIndoor,
            seed: 0,
            duration_s: 60.0,
            width: 320,
            height: 240,
            camera_rate_hz: 10.0,
            imu_rate_hz: 200.0,
        }
    }
}

impl SimConfig {
    /// Positive range checks (so NaN fails).
    pub fn validate(&self) -> Result<(), SimError> {
        let checks: [(&'static str, f64, bool, &'static str); 5] = [
            ("duration_s", self.duration_s, self.duration_s > 0.0 && self.duration_s <= 3600.0, "in (0, 3600]"),
            ("width", f64::from(self.width), (16..=4096).contains(&self.width), "16..=4096 px"),
            ("height", f64::from(self.height), (16..=4096).contains(&self.height), "16..=4096 px"),
            (
                "camera_rate_hz",
                self.camera_rate_hz,
                self.camera_rate_hz > 0.0 && self.camera_rate_hz <= 120.0,
                "in (0, 120]",
            ),
            (
                "imu_rate_hz",
                self.imu_rate_hz,
                self.imu_rate_hz >= 100.0 && self.imu_rate_hz <= 1000.0,
                "in [100, 1000]",
            ),
        ];
        for (field, value, ok, why) in checks {
            if !ok {
                return Err(SimError::Invalid { field, value, why });
            }
        }
        Ok(())
    }

    /// Parses a `WxH` resolution such as `320x240`.
    pub fn parse_resolution(s: &str) -> Option<(u32, u32)> {
        let (w, h) = s.split_once(['x', 'X'])?;
        Some((w.trim().parse().ok()?, h.trim().parse().ok()?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scenarios_and_validation() {
        for s in Scenario::ALL {
            assert_eq!(s.name().parse::<Scenario>().unwrap(), s);
        }
        assert!(matches!("castle".parse::<Scenario>(), Err(SimError::UnknownScenario(_))));
        assert!(SimConfig::default().validate().is_ok());
        let bad = SimConfig { duration_s: f64::NAN, ..SimConfig::default() };
        assert!(matches!(bad.validate(), Err(SimError::Invalid { field: "duration_s", .. })));
        assert!(SimConfig { imu_rate_hz: 50.0, ..SimConfig::default() }.validate().is_err());
        assert_eq!(SimConfig::parse_resolution("640x480"), Some((640, 480)));
        assert_eq!(SimConfig::parse_resolution("640*480"), None);
    }
}
