//! From raw observations to window measurements: broadcast satellite state at transmission
//! (with the group delay), Klobuchar ionosphere and Saastamoinen troposphere at an approximate
//! receiver position, elevation and C/N0 masks, elevation-dependent sigmas.

use chiro_types::geo::{Geodetic, azimuth_elevation};
use chiro_types::gnss::{ObservationEpoch, SPEED_OF_LIGHT, System};
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use super::{GnssMeasurement, SatelliteTerms};
use crate::gnss::EphemerisStore;
use crate::gnss::models::{klobuchar_delay_m, saastamoinen_delay_m, scale_ionosphere_to};

/// Settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GnssInputConfig {
    /// Elevation mask, degrees (10).
    pub elevation_mask_deg: f64,
    /// C/N0 mask, dB-Hz (0: none).
    pub cn0_mask_dbhz: f64,
    /// Pseudorange sigma at zenith, m; divided by sin(elevation) (1.0).
    pub pseudorange_sigma_m: f64,
    /// Range-rate sigma at zenith, m/s; divided by sin(elevation) (0.1).
    pub range_rate_sigma_mps: f64,
    /// Constellations used (GPS, Galileo).
    pub systems: Vec<System>,
    /// Apply the Klobuchar model (true).
    pub ionosphere: bool,
    /// Apply the Saastamoinen model (true).
    pub troposphere: bool,
}

impl Default for GnssInputConfig {
    fn default() -> Self {
        GnssInputConfig {
            elevation_mask_deg: 10.0,
            cn0_mask_dbhz: 0.0,
            pseudorange_sigma_m: 1.0,
            range_rate_sigma_mps: 0.1,
            systems: vec![System::Gps, System::Galileo],
            ionosphere: true,
            troposphere: true,
        }
    }
}

impl GnssInputConfig {
    /// Checks ranges.
    pub fn validate(&self) -> Result<(), String> {
        if !(0.0..90.0).contains(&self.elevation_mask_deg) {
            return Err(format!("elevation_mask_deg {} must be in [0, 90)", self.elevation_mask_deg));
        }
        for (name, v) in
            [("pseudorange_sigma_m", self.pseudorange_sigma_m), ("range_rate_sigma_mps", self.range_rate_sigma_mps)]
        {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{name} {v} must be positive"));
            }
        }
        Ok(())
    }
}

/// What was left out of an epoch, and why.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Skipped {
    /// No valid healthy ephemeris.
    pub no_ephemeris: usize,
    /// Below the elevation or C/N0 mask.
    pub masked: usize,
    /// Non-finite or implausible values.
    pub invalid: usize,
}

/// The band used single-frequency on each constellation.
fn primary_band(system: System) -> u8 {
    match system {
        System::BeiDou => 2,
        _ => 1,
    }
}

/// The epoch's measurements for [`super::SlidingWindow::add_gnss`], modelled about `approx_ecef`
/// (the window's current antenna position or an SPP fix): one per satellite on its primary band.
pub fn measurements_from_epoch(
    epoch: &ObservationEpoch,
    store: &EphemerisStore,
    approx_ecef: &Vector3<f64>,
    config: &GnssInputConfig,
) -> (Vec<GnssMeasurement>, Skipped) {
    let mut out: Vec<GnssMeasurement> = Vec::new();
    let mut skipped = Skipped::default();
    let Some(t_rx) = epoch.time else {
        skipped.invalid += epoch.observations.len();
        return (out, skipped);
    };
    let geo = Geodetic::from_ecef(approx_ecef);
    let mask = config.elevation_mask_deg.to_radians();
    let mut seen = Vec::new();
    for obs in &epoch.observations {
        let sys = obs.sat.system;
        if !config.systems.contains(&sys) || obs.signal.band != primary_band(sys) || seen.contains(&obs.sat) {
            continue;
        }
        seen.push(obs.sat);
        let (Some(pr), Some(freq)) = (obs.pseudorange_m, obs.signal.frequency_hz(sys)) else {
            skipped.invalid += 1;
            continue;
        };
        if obs.cn0_dbhz.is_some_and(|c| c < config.cn0_mask_dbhz) {
            skipped.masked += 1;
            continue;
        }
        let Some(sv) = store.satellite_for_pseudorange(obs.sat, &t_rx, pr) else {
            skipped.no_ephemeris += 1;
            continue;
        };
        let Some((az, el)) = azimuth_elevation(approx_ecef, &sv.position) else {
            skipped.invalid += 1;
            continue;
        };
        if el < mask {
            skipped.masked += 1;
            continue;
        }
        let mut atmosphere_m = 0.0;
        if let Some(g) = &geo {
            if config.ionosphere
                && let Some(k) = &store.klobuchar
            {
                atmosphere_m += scale_ionosphere_to(klobuchar_delay_m(k, &t_rx, g, az, el), freq);
            }
            if config.troposphere {
                atmosphere_m += saastamoinen_delay_m(g, el);
            }
        }
        let s = el.sin().max(0.1);
        let range_rate = obs.doppler_hz.filter(|d| d.is_finite()).map(|d| -d * SPEED_OF_LIGHT / freq);
        out.push(GnssMeasurement {
            system: sys,
            satellite: SatelliteTerms {
                position: sv.position,
                velocity: sv.velocity,
                clock_m: SPEED_OF_LIGHT * (sv.clock_bias_s - sv.group_delay_s),
                clock_drift_mps: SPEED_OF_LIGHT * sv.clock_drift,
                atmosphere_m,
            },
            pseudorange_m: Some((pr, config.pseudorange_sigma_m / s)),
            range_rate_mps: range_rate.map(|r| (r, config.range_rate_sigma_mps / s)),
        });
    }
    (out, skipped)
}
