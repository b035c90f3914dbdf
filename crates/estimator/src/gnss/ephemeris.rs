//! A store of broadcast ephemerides and the satellite state a pseudorange needs: position at
//! transmission, velocity, clock with the relativistic term and the group delay of the signal.

use chiro_types::GpsTime;
use chiro_types::gnss::{KeplerEphemeris, KlobucharParams, SPEED_OF_LIGHT, SatId, System};
use nalgebra::Vector3;

/// How far from its reference time an ephemeris may be used, s (RTKLIB's MAXDTOE values).
pub fn max_ephemeris_age_s(system: System) -> f64 {
    match system {
        System::Galileo => 14_400.0,
        System::BeiDou => 21_600.0,
        _ => 7_200.0,
    }
}

/// Broadcast ephemerides, kept sorted by satellite and reference time.
#[derive(Debug, Clone, Default)]
pub struct EphemerisStore {
    kepler: Vec<KeplerEphemeris>,
    /// GPS Klobuchar coefficients, from a RINEX header or LNAV subframe 4 page 18.
    pub klobuchar: Option<KlobucharParams>,
}

/// What a pseudorange model needs of one satellite at its transmission time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SatelliteAtTransmission {
    /// The satellite.
    pub sat: SatId,
    /// Transmission time on the GPS scale (corrected for the satellite clock).
    pub transmit_time: GpsTime,
    /// ECEF position at transmission (not yet rotated for earth rotation during flight), m.
    pub position: Vector3<f64>,
    /// ECEF velocity, m/s.
    pub velocity: Vector3<f64>,
    /// Satellite clock offset (polynomial + relativistic), referred to the broadcast's
    /// dual-frequency combination (GPS L1/L2, Galileo E1/E5b), s.
    pub clock_bias_s: f64,
    /// Group delay of the first frequency (GPS TGD, Galileo BGD E1/E5b, BeiDou TGD1), s:
    /// single-frequency users subtract it from `clock_bias_s`.
    pub group_delay_s: f64,
    /// Satellite clock drift, s/s.
    pub clock_drift: f64,
    /// The ephemeris' user range accuracy, m.
    pub ura_m: f64,
}

impl EphemerisStore {
    /// An empty store.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds an ephemeris; a second copy of the same (satellite, toe, issue of data) replaces
    /// the first.
    pub fn insert(&mut self, eph: KeplerEphemeris) {
        let key = |e: &KeplerEphemeris| (e.sat, e.toe.secs_since_epoch());
        let k = key(&eph);
        let pos = self.kepler.partition_point(|e| key(e) < k);
        match self.kepler.get(pos) {
            Some(e) if key(e) == k && e.iode == eph.iode => self.kepler[pos] = eph,
            _ => self.kepler.insert(pos, eph),
        }
    }

    /// All ephemerides, sorted by satellite and reference time.
    pub fn ephemerides(&self) -> &[KeplerEphemeris] {
        &self.kepler
    }

    /// Number of ephemerides.
    pub fn len(&self) -> usize {
        self.kepler.len()
    }

    /// `true` when the store is empty.
    pub fn is_empty(&self) -> bool {
        self.kepler.is_empty()
    }

    /// The healthy ephemeris of `sat` nearest in time to `t` within its validity.
    pub fn select(&self, sat: SatId, t: &GpsTime) -> Option<&KeplerEphemeris> {
        let start = self.kepler.partition_point(|e| e.sat < sat);
        let max_age = max_ephemeris_age_s(sat.system);
        self.kepler[start..]
            .iter()
            .take_while(|e| e.sat == sat)
            .filter(|e| e.health == 0 && e.is_valid_at(t, max_age))
            .min_by(|a, b| a.tk(t).abs().total_cmp(&b.tk(t).abs()))
    }

    /// The satellite behind a pseudorange `pseudorange_m` received at receiver time `t_rx`:
    /// transmission time `t_rx − P/c − dts`, state there, and the clock with group delay.
    pub fn satellite_for_pseudorange(
        &self,
        sat: SatId,
        t_rx: &GpsTime,
        pseudorange_m: f64,
    ) -> Option<SatelliteAtTransmission> {
        if !(pseudorange_m.is_finite() && pseudorange_m > 1e6 && pseudorange_m < 1e8) {
            return None;
        }
        let t_sv = GpsTime::from_secs_since_epoch(t_rx.secs_since_epoch() - pseudorange_m / SPEED_OF_LIGHT)?;
        let eph = self.select(sat, &t_sv)?;
        // dts depends on t only weakly: one fixed-point step is exact to picoseconds.
        let dts = eph.clock_bias_s(&t_sv);
        let t_tx = GpsTime::from_secs_since_epoch(t_sv.secs_since_epoch() - dts)?;
        let state = eph.state_at(&t_tx);
        Some(SatelliteAtTransmission {
            sat,
            transmit_time: t_tx,
            position: state.position,
            velocity: state.velocity,
            clock_bias_s: state.clock_bias_s,
            group_delay_s: eph.tgd,
            clock_drift: state.clock_drift,
            ura_m: eph.ura_m,
        })
    }
}
