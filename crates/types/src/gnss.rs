//! GNSS vocabulary: satellites, raw observations (what RINEX and u-blox RXM-RAWX carry),
//! broadcast ephemerides and their evaluation to satellite position, velocity and clock
//! (IS-GPS-200 §20.3.3.4.3, Galileo OS SIS ICD §5.1, BDS ICD §5.2).
//!
//! All ephemeris times are on the GPS time scale ([`GpsTime`]): readers convert Galileo and
//! BeiDou times (BDT = GPST − 14 s) at the edge.

use std::fmt;
use std::str::FromStr;

use nalgebra::Vector3;

use crate::GpsTime;

/// Speed of light in vacuum, m/s.
pub const SPEED_OF_LIGHT: f64 = 299_792_458.0;
/// Earth rotation rate (WGS-84), rad/s.
pub const EARTH_ROTATION_RATE: f64 = 7.292_115_146_7e-5;
/// GPS value of the earth's gravitational constant μ, m³/s².
pub const GM_GPS: f64 = 3.986_005e14;
/// Galileo and BeiDou value of μ, m³/s².
pub const GM_GALILEO: f64 = 3.986_004_418e14;
/// Relativistic clock correction constant F = −2√μ/c², s/√m.
pub const RELATIVISTIC_F: f64 = -4.442_807_633e-10;
/// GPS L1 / Galileo E1 carrier frequency, Hz.
pub const FREQ_L1: f64 = 1_575.42e6;
/// GPS L2 carrier frequency, Hz.
pub const FREQ_L2: f64 = 1_227.60e6;
/// GPS L5 / Galileo E5a carrier frequency, Hz.
pub const FREQ_L5: f64 = 1_176.45e6;
/// BeiDou B1I carrier frequency, Hz.
pub const FREQ_B1I: f64 = 1_561.098e6;

/// A satellite constellation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
pub enum System {
    /// GPS (RINEX `G`).
    Gps,
    /// SBAS (RINEX `S`).
    Sbas,
    /// Galileo (RINEX `E`).
    Galileo,
    /// BeiDou (RINEX `C`).
    BeiDou,
    /// QZSS (RINEX `J`).
    Qzss,
    /// GLONASS (RINEX `R`).
    Glonass,
}

impl System {
    /// The RINEX system letter.
    pub fn letter(self) -> char {
        match self {
            System::Gps => 'G',
            System::Sbas => 'S',
            System::Galileo => 'E',
            System::BeiDou => 'C',
            System::Qzss => 'J',
            System::Glonass => 'R',
        }
    }

    /// From a RINEX system letter (a blank means GPS in RINEX 2).
    pub fn from_letter(c: char) -> Option<Self> {
        Some(match c {
            'G' | ' ' => System::Gps,
            'S' => System::Sbas,
            'E' => System::Galileo,
            'C' => System::BeiDou,
            'J' => System::Qzss,
            'R' => System::Glonass,
            _ => return None,
        })
    }

    /// From a u-blox `gnssId` (UBX RXM-RAWX / RXM-SFRBX).
    pub fn from_ublox_gnss_id(id: u8) -> Option<Self> {
        Some(match id {
            0 => System::Gps,
            1 => System::Sbas,
            2 => System::Galileo,
            3 => System::BeiDou,
            5 => System::Qzss,
            6 => System::Glonass,
            _ => return None,
        })
    }

    /// μ used by this system's broadcast orbit.
    pub fn gm(self) -> f64 {
        match self {
            System::Galileo | System::BeiDou => GM_GALILEO,
            _ => GM_GPS,
        }
    }
}

/// A satellite: constellation and PRN / slot number.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
pub struct SatId {
    /// The constellation.
    pub system: System,
    /// PRN (GPS, Galileo, BeiDou, QZSS, SBAS) or slot (GLONASS).
    pub prn: u8,
}

impl SatId {
    /// A satellite id.
    pub const fn new(system: System, prn: u8) -> Self {
        SatId { system, prn }
    }

    /// BeiDou geostationary satellites need a different orbit rotation (BDS ICD §5.2.4.12).
    pub fn is_beidou_geo(&self) -> bool {
        self.system == System::BeiDou && (self.prn <= 5 || self.prn >= 59)
    }
}

impl fmt::Display for SatId {
    /// RINEX 3 style: `G05`, `E11`, `C30`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}{:02}", self.system.letter(), self.prn)
    }
}

/// Why a satellite id does not parse.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("`{0}` is not a satellite id (expected a system letter and a number, like G05)")]
pub struct SatIdParseError(pub String);

impl FromStr for SatId {
    type Err = SatIdParseError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let err = || SatIdParseError(s.to_owned());
        let mut chars = s.chars();
        let first = chars.next().ok_or_else(err)?;
        let (system, rest) = if first.is_ascii_digit() {
            (System::Gps, s)
        } else {
            (System::from_letter(first).ok_or_else(err)?, chars.as_str())
        };
        let prn: u8 = rest.trim().parse().map_err(|_| err())?;
        if prn == 0 {
            return Err(err());
        }
        Ok(SatId { system, prn })
    }
}

/// A signal: the carrier band and tracking code, as a RINEX 3 observation code's last two
/// characters (`1C` = L1 C/A, `2W` = L2 P(Y), `7Q` = E5b Q, `2I` = B1I).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
pub struct Signal {
    /// The band digit (`1`, `2`, `5`, `6`, `7`, `8`).
    pub band: u8,
    /// The attribute letter (`C`, `W`, `P`, `I`, `Q`, `X`, …).
    pub code: char,
}

impl Signal {
    /// GPS L1 C/A.
    pub const L1C: Signal = Signal { band: 1, code: 'C' };

    /// Carrier frequency of this signal on `system`; `None` where unknown (GLONASS FDMA needs
    /// the channel number).
    pub fn frequency_hz(&self, system: System) -> Option<f64> {
        match (system, self.band) {
            (System::Gps | System::Qzss | System::Sbas | System::Galileo, 1) => Some(FREQ_L1),
            (System::Gps | System::Qzss, 2) => Some(FREQ_L2),
            (System::Gps | System::Qzss | System::Sbas | System::Galileo, 5) => Some(FREQ_L5),
            (System::Galileo | System::BeiDou, 7) => Some(1_207.14e6),
            (System::Galileo, 6) => Some(1_278.75e6),
            (System::BeiDou, 2) => Some(FREQ_B1I),
            (System::BeiDou, 1) => Some(FREQ_L1),
            (System::BeiDou, 6) => Some(1_268.52e6),
            _ => None,
        }
    }
}

impl fmt::Display for Signal {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}{}", self.band, self.code)
    }
}

/// One satellite's measurements on one signal at one epoch. Absent measurements are `None`;
/// readers never invent values.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SatObservation {
    /// The satellite.
    pub sat: SatId,
    /// The signal.
    pub signal: Signal,
    /// Pseudorange, m.
    pub pseudorange_m: Option<f64>,
    /// Carrier phase, cycles.
    pub carrier_phase_cycles: Option<f64>,
    /// Doppler, Hz (positive when approaching, RINEX convention).
    pub doppler_hz: Option<f64>,
    /// Carrier-to-noise density, dB-Hz.
    pub cn0_dbhz: Option<f64>,
    /// Time the carrier has been tracked without a slip, s.
    pub lock_time_s: Option<f64>,
    /// Standard deviation of the pseudorange as the receiver reports it, m.
    pub pseudorange_std_m: Option<f64>,
}

impl SatObservation {
    /// An observation with only its identity filled in.
    pub fn new(sat: SatId, signal: Signal) -> Self {
        SatObservation {
            sat,
            signal,
            pseudorange_m: None,
            carrier_phase_cycles: None,
            doppler_hz: None,
            cn0_dbhz: None,
            lock_time_s: None,
            pseudorange_std_m: None,
        }
    }
}

/// All observations of one receiver epoch.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct ObservationEpoch {
    /// Receiver time of the epoch (GPS time scale).
    pub time: Option<GpsTime>,
    /// The measurements, one per satellite and signal.
    pub observations: Vec<SatObservation>,
}

/// A Keplerian broadcast ephemeris (GPS LNAV, Galileo I/NAV or F/NAV, BeiDou D1/D2, QZSS).
/// Angles in radians, rates in rad/s; `toe`, `toc` on the GPS time scale.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[allow(missing_docs)] // The fields are the ICD's symbols.
pub struct KeplerEphemeris {
    pub sat: SatId,
    /// Reference time of the ephemeris.
    pub toe: GpsTime,
    /// Reference time of the clock.
    pub toc: GpsTime,
    /// Clock bias (s), drift (s/s), drift rate (s/s²).
    pub af0: f64,
    pub af1: f64,
    pub af2: f64,
    pub sqrt_a: f64,
    pub e: f64,
    pub i0: f64,
    pub omega0: f64,
    pub omega: f64,
    pub m0: f64,
    pub delta_n: f64,
    pub idot: f64,
    pub omega_dot: f64,
    pub cuc: f64,
    pub cus: f64,
    pub crc: f64,
    pub crs: f64,
    pub cic: f64,
    pub cis: f64,
    /// Group delay (GPS TGD, Galileo BGD E1/E5b, BeiDou TGD1), s.
    pub tgd: f64,
    /// Issue of data (IODE / IODnav / AODE).
    pub iode: u32,
    /// Satellite health (0 = healthy).
    pub health: u32,
    /// User range accuracy, m.
    pub ura_m: f64,
}

/// A satellite's state from its broadcast ephemeris at a time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SatState {
    /// ECEF position at the time of transmission, m (earth-fixed at that instant).
    pub position: Vector3<f64>,
    /// ECEF velocity, m/s.
    pub velocity: Vector3<f64>,
    /// Satellite clock offset including the relativistic term, not the group delay, s.
    pub clock_bias_s: f64,
    /// Satellite clock drift, s/s.
    pub clock_drift: f64,
}

impl KeplerEphemeris {
    /// Seconds from the ephemeris reference time to `t`.
    pub fn tk(&self, t: &GpsTime) -> f64 {
        t.diff_s(&self.toe)
    }

    /// Position (and the eccentric anomaly) at `t` without the clock.
    fn position_and_anomaly(&self, t: &GpsTime) -> (Vector3<f64>, f64) {
        let gm = self.sat.system.gm();
        let a = self.sqrt_a * self.sqrt_a;
        let tk = self.tk(t);
        let n = (gm / (a * a * a)).sqrt() + self.delta_n;
        let mk = self.m0 + n * tk;
        // Kepler's equation by Newton iteration; e < 0.03 for every navigation satellite.
        let mut ek = mk;
        for _ in 0..30 {
            let step = (ek - self.e * ek.sin() - mk) / (1.0 - self.e * ek.cos());
            ek -= step;
            if step.abs() < 1e-14 {
                break;
            }
        }
        let (se, ce) = ek.sin_cos();
        let vk = ((1.0 - self.e * self.e).sqrt() * se).atan2(ce - self.e);
        let phi = vk + self.omega;
        let (s2, c2) = (2.0 * phi).sin_cos();
        let uk = phi + self.cus * s2 + self.cuc * c2;
        let rk = a * (1.0 - self.e * ce) + self.crs * s2 + self.crc * c2;
        let ik = self.i0 + self.idot * tk + self.cis * s2 + self.cic * c2;
        let (xp, yp) = (rk * uk.cos(), rk * uk.sin());
        let toe_s = self.toe.tow_s;
        let position = if self.sat.is_beidou_geo() {
            // BDS ICD: GEO orbits are given in an inertial-like frame rotated by −5° about x.
            let om = self.omega0 + self.omega_dot * tk - EARTH_ROTATION_RATE * toe_s;
            let (so, co) = om.sin_cos();
            let (si, ci) = ik.sin_cos();
            let g = Vector3::new(xp * co - yp * ci * so, xp * so + yp * ci * co, yp * si);
            let (sx, cx) = (-5.0f64).to_radians().sin_cos();
            let (sz, cz) = (EARTH_ROTATION_RATE * tk).sin_cos();
            let rx = Vector3::new(g.x, cx * g.y + sx * g.z, -sx * g.y + cx * g.z);
            Vector3::new(cz * rx.x + sz * rx.y, -sz * rx.x + cz * rx.y, rx.z)
        } else {
            let om = self.omega0 + (self.omega_dot - EARTH_ROTATION_RATE) * tk - EARTH_ROTATION_RATE * toe_s;
            let (so, co) = om.sin_cos();
            let (si, ci) = ik.sin_cos();
            Vector3::new(xp * co - yp * ci * so, xp * so + yp * ci * co, yp * si)
        };
        (position, ek)
    }

    /// Satellite clock offset at `t` (polynomial plus relativistic correction), s. The group
    /// delay is not applied: single-frequency users subtract [`KeplerEphemeris::tgd`].
    pub fn clock_bias_s(&self, t: &GpsTime) -> f64 {
        let dt = t.diff_s(&self.toc);
        let (_, ek) = self.position_and_anomaly(t);
        self.af0 + self.af1 * dt + self.af2 * dt * dt + RELATIVISTIC_F * self.e * self.sqrt_a * ek.sin()
    }

    /// Position, velocity and clock at the transmission time `t`. Velocity and clock drift are
    /// central differences over ±1 ms of the analytic orbit (accurate to about 1 mm/s).
    pub fn state_at(&self, t: &GpsTime) -> SatState {
        const H: f64 = 1e-3;
        let shifted = |d: f64| GpsTime { week: t.week, tow_s: t.tow_s + d };
        let (position, _) = self.position_and_anomaly(t);
        let (p_plus, _) = self.position_and_anomaly(&shifted(H));
        let (p_minus, _) = self.position_and_anomaly(&shifted(-H));
        let clock_bias_s = self.clock_bias_s(t);
        let clock_drift = (self.clock_bias_s(&shifted(H)) - self.clock_bias_s(&shifted(-H))) / (2.0 * H);
        SatState { position, velocity: (p_plus - p_minus) / (2.0 * H), clock_bias_s, clock_drift }
    }

    /// `true` when `t` is within `max_age_s` of the reference time (GPS: 2 h, Galileo: 4 h).
    pub fn is_valid_at(&self, t: &GpsTime, max_age_s: f64) -> bool {
        self.tk(t).abs() <= max_age_s
    }
}

/// A GLONASS broadcast ephemeris: PZ-90 position, velocity and lunisolar acceleration at
/// `toe`, integrated by the user (GLONASS ICD §A.3.1.2).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GlonassEphemeris {
    /// The satellite (slot).
    pub sat: SatId,
    /// FDMA frequency channel, −7..6.
    pub frequency_channel: i8,
    /// Reference time (GPS time scale).
    pub toe: GpsTime,
    /// Position at `toe`, m.
    pub position: Vector3<f64>,
    /// Velocity at `toe`, m/s.
    pub velocity: Vector3<f64>,
    /// Lunisolar acceleration, m/s².
    pub acceleration: Vector3<f64>,
    /// −τn: clock bias, s.
    pub tau_n: f64,
    /// γn: relative frequency bias.
    pub gamma_n: f64,
    /// Health (0 = healthy).
    pub health: u32,
}

/// Any broadcast ephemeris.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Ephemeris {
    /// GPS, Galileo, BeiDou, QZSS.
    Kepler(KeplerEphemeris),
    /// GLONASS.
    Glonass(GlonassEphemeris),
}

impl Ephemeris {
    /// The satellite.
    pub fn sat(&self) -> SatId {
        match self {
            Ephemeris::Kepler(k) => k.sat,
            Ephemeris::Glonass(g) => g.sat,
        }
    }
}

/// The Klobuchar ionosphere model's broadcast coefficients (GPS LNAV page 18, RINEX `ION
/// ALPHA` / `ION BETA`).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct KlobucharParams {
    /// α0..α3 (s, s/semicircle, s/semicircle², s/semicircle³).
    pub alpha: [f64; 4],
    /// β0..β3 (s, s/semicircle, …).
    pub beta: [f64; 4],
}

/// Relative humidity of the standard atmosphere used with Saastamoinen (RTKLIB's value).
pub const STANDARD_RELATIVE_HUMIDITY: f64 = 0.7;
/// Sea-level temperature of the standard atmosphere, °C.
pub const STANDARD_TEMPERATURE_C: f64 = 15.0;
/// Sea-level pressure of the standard atmosphere, hPa.
pub const STANDARD_PRESSURE_HPA: f64 = 1013.25;

/// Klobuchar's minimum (night-time) vertical delay, s.
const KLOBUCHAR_NIGHT_DELAY_S: f64 = 5e-9;

/// Klobuchar ionospheric group delay on GPS L1 (IS-GPS-200 §20.3.3.5.2.5), m, for a receiver
/// at `rx` looking at azimuth `az_rad` and elevation `el_rad` at GPS time `t` (only its
/// seconds of week matter). Zero below the horizon. Scale by `(f_L1 / f)²` for another
/// frequency. The one copy the simulator and the estimator share, so they cannot drift apart.
pub fn klobuchar_delay_m(
    params: &KlobucharParams,
    t: &GpsTime,
    rx: &crate::geo::Geodetic,
    az_rad: f64,
    el_rad: f64,
) -> f64 {
    use std::f64::consts::PI;
    if rx.height_m < -1e3 || el_rad <= 0.0 {
        return 0.0;
    }
    // Earth-centred angle and ionospheric pierce point, in semicircles.
    let el_sc = el_rad / PI;
    let psi = 0.0137 / (el_sc + 0.11) - 0.022;
    let phi_i = (rx.lat / PI + psi * az_rad.cos()).clamp(-0.416, 0.416);
    let lambda_i = rx.lon / PI + psi * az_rad.sin() / (phi_i * PI).cos();
    let phi_m = phi_i + 0.064 * ((lambda_i - 1.617) * PI).cos();
    let local_time_s = (43_200.0 * lambda_i + t.tow_s).rem_euclid(86_400.0);
    let slant = 1.0 + 16.0 * (0.53 - el_sc).powi(3);
    let a = &params.alpha;
    let b = &params.beta;
    let amp = (a[0] + phi_m * (a[1] + phi_m * (a[2] + phi_m * a[3]))).max(0.0);
    let per = (b[0] + phi_m * (b[1] + phi_m * (b[2] + phi_m * b[3]))).max(72_000.0);
    let x = 2.0 * PI * (local_time_s - 50_400.0) / per;
    let delay_s = if x.abs() < 1.57 {
        KLOBUCHAR_NIGHT_DELAY_S + amp * (1.0 + x * x * (-0.5 + x * x / 24.0))
    } else {
        KLOBUCHAR_NIGHT_DELAY_S
    };
    SPEED_OF_LIGHT * slant * delay_s
}

/// Saastamoinen slant tropospheric delay (m) with the standard atmosphere at the receiver
/// height (RTKLIB's `tropmodel`), mapped by 1/cos(zenith). Zero below the horizon or outside
/// −100 m … 10 km.
pub fn saastamoinen_delay_m(rx: &crate::geo::Geodetic, el_rad: f64) -> f64 {
    if rx.height_m < -100.0 || rx.height_m > 1e4 || el_rad <= 0.0 {
        return 0.0;
    }
    let h = rx.height_m.max(0.0);
    let pressure_hpa = STANDARD_PRESSURE_HPA * (1.0 - 2.2557e-5 * h).powf(5.2568);
    let temp_k = STANDARD_TEMPERATURE_C - 6.5e-3 * h + 273.16;
    let e_hpa = 6.108 * STANDARD_RELATIVE_HUMIDITY * ((17.15 * temp_k - 4684.0) / (temp_k - 38.45)).exp();
    let cos_z = (std::f64::consts::FRAC_PI_2 - el_rad).cos();
    let hydrostatic = 0.002_276_8 * pressure_hpa / (1.0 - 0.002_66 * (2.0 * rx.lat).cos() - 0.000_28 * h / 1e3) / cos_z;
    let wet = 0.002_277 * (1255.0 / temp_k + 0.05) * e_hpa / cos_z;
    hydrostatic + wet
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    /// GPS PRN 3's two broadcast ephemerides of 2005-04-02 (toe 00:00 and 02:00 GPST), from
    /// the gnss-rinex data set's navigation file `07590920.05n`.
    fn prn3(second: bool) -> KeplerEphemeris {
        let t = GpsTime { week: 1316, tow_s: if second { 525_600.0 } else { 518_400.0 } };
        let base = KeplerEphemeris {
            sat: SatId::new(System::Gps, 3),
            toe: t,
            toc: t,
            af0: 9.673088788990e-05,
            af1: 3.069544618480e-12,
            af2: 0.0,
            sqrt_a: 5.153730749130e+03,
            e: 6.735791102980e-03,
            i0: 9.274337998890e-01,
            omega0: 5.354931929380e-01,
            omega: 6.038989687590e-01,
            m0: 2.471116819930,
            delta_n: 5.376652456590e-09,
            idot: -1.525063547670e-10,
            omega_dot: -8.278916219240e-09,
            cuc: 1.018866896630e-06,
            cus: 7.564201951030e-06,
            crc: 2.158750000000e+02,
            crs: 1.968750000000e+01,
            cic: -1.005828380580e-07,
            cis: -6.519258022310e-08,
            tgd: -4.190951585770e-09,
            iode: 83,
            health: 0,
            ura_m: 2.0,
        };
        if !second {
            return base;
        }
        KeplerEphemeris {
            af0: 9.675230830910e-05,
            sqrt_a: 5.153730754850e+03,
            e: 6.735803675840e-03,
            i0: 9.274327714580e-01,
            omega0: 5.354335995070e-01,
            omega: 6.039165179240e-01,
            m0: -2.761934047060,
            delta_n: 5.365223376690e-09,
            idot: -1.303625679630e-10,
            omega_dot: -8.276773044710e-09,
            cuc: 9.462237358090e-07,
            cus: 7.532536983490e-06,
            crc: 2.173437500000e+02,
            crs: 1.865625000000e+01,
            cic: -1.490116119380e-08,
            cis: -9.499490261080e-08,
            iode: 84,
            ..base
        }
    }

    #[test]
    fn sat_id_text() {
        let s: SatId = "G05".parse().unwrap();
        assert_eq!(s, SatId::new(System::Gps, 5));
        assert_eq!(s.to_string(), "G05");
        assert_eq!(" 7".trim().parse::<SatId>().unwrap(), SatId::new(System::Gps, 7));
        assert_eq!("E11".parse::<SatId>().unwrap().to_string(), "E11");
        assert!("C01".parse::<SatId>().unwrap().is_beidou_geo());
        assert!("X01".parse::<SatId>().is_err());
        assert!("G".parse::<SatId>().is_err());
        assert!("G00".parse::<SatId>().is_err());
        assert_eq!(System::from_ublox_gnss_id(2), Some(System::Galileo));
        assert_eq!(System::from_ublox_gnss_id(4), None);
        assert_eq!(Signal::L1C.frequency_hz(System::Gps), Some(FREQ_L1));
        assert_eq!(Signal { band: 2, code: 'I' }.frequency_hz(System::BeiDou), Some(FREQ_B1I));
        assert_eq!(Signal::L1C.frequency_hz(System::Glonass), None);
    }

    #[test]
    fn orbit_is_physical() {
        let eph = prn3(false);
        let mut checked = 0;
        for dt in [-7200.0, -600.0, 0.0, 1.0, 900.0, 7200.0] {
            let t = GpsTime { week: 1316, tow_s: 518_400.0 + dt };
            let s = eph.state_at(&t);
            let r = s.position.norm();
            let a = eph.sqrt_a * eph.sqrt_a;
            // On its ellipse (within the harmonic corrections' few hundred metres).
            assert!((r - a).abs() < a * eph.e + 1000.0, "r = {r}");
            // GPS orbital speed is 3.9 km/s inertial; earth-fixed between 1.3 and 3.9 km/s.
            let v = s.velocity.norm();
            assert!((1_000.0..4_000.0).contains(&v), "v = {v}");
            assert!(s.clock_bias_s.abs() < 1e-3);
            assert_relative_eq!(s.clock_drift, eph.af1, epsilon = 1e-10);
            checked += 1;
        }
        assert_eq!(checked, 6);
    }

    #[test]
    fn velocity_matches_position_difference() {
        let eph = prn3(false);
        let t0 = GpsTime { week: 1316, tow_s: 519_000.0 };
        let t1 = GpsTime { week: 1316, tow_s: 519_001.0 };
        let (s0, s1) = (eph.state_at(&t0), eph.state_at(&t1));
        let mean_v = (s0.velocity + s1.velocity) / 2.0;
        assert_relative_eq!(s1.position - s0.position, mean_v, epsilon = 1e-2);
    }

    #[test]
    fn consecutive_ephemerides_agree_between_their_epochs() {
        // Two independent broadcast fits of the same satellite must give the same orbit and
        // clock halfway between their reference times, to the broadcast accuracy (metres).
        let (a, b) = (prn3(false), prn3(true));
        let t = GpsTime { week: 1316, tow_s: 522_000.0 };
        let (sa, sb) = (a.state_at(&t), b.state_at(&t));
        let dp = (sa.position - sb.position).norm();
        assert!(dp < 5.0, "orbits differ by {dp} m");
        let dclock_m = (sa.clock_bias_s - sb.clock_bias_s).abs() * SPEED_OF_LIGHT;
        assert!(dclock_m < 1.0, "clocks differ by {dclock_m} m");
        assert!((sa.velocity - sb.velocity).norm() < 0.01);
    }

    #[test]
    fn validity_window() {
        let eph = prn3(false);
        assert!(eph.is_valid_at(&GpsTime { week: 1316, tow_s: 518_400.0 + 7000.0 }, 7200.0));
        assert!(!eph.is_valid_at(&GpsTime { week: 1316, tow_s: 518_400.0 + 8000.0 }, 7200.0));
        assert!(eph.is_valid_at(&GpsTime { week: 1317, tow_s: 0.0 }, 90_000.0));
    }
}

#[cfg(test)]
mod delay_model_tests {
    use super::*;
    use crate::geo::Geodetic;
    use approx::assert_relative_eq;
    use std::f64::consts::PI;

    #[test]
    fn troposphere_magnitudes() {
        let sea = Geodetic::from_deg(45.0, 0.0, 0.0);
        let zenith = saastamoinen_delay_m(&sea, PI / 2.0);
        // Zenith total delay at sea level is about 2.3–2.5 m.
        assert!((2.2..2.6).contains(&zenith), "{zenith}");
        let low = saastamoinen_delay_m(&sea, 10f64.to_radians());
        assert_relative_eq!(low, zenith / 10f64.to_radians().sin(), max_relative = 1e-9);
        let high = saastamoinen_delay_m(&Geodetic::from_deg(45.0, 0.0, 1600.0), PI / 2.0);
        assert!(high < zenith * 0.85, "{high}");
        assert_eq!(saastamoinen_delay_m(&sea, -0.1), 0.0);
        assert_eq!(saastamoinen_delay_m(&Geodetic::from_deg(45.0, 0.0, 2e4), PI / 2.0), 0.0);
    }

    #[test]
    fn klobuchar_night_value_and_day_shape() {
        // The gnss-rinex data set's coefficients (2005-04-02).
        let p = KlobucharParams {
            alpha: [1.1180e-08, 1.4900e-08, -5.9600e-08, -5.9600e-08],
            beta: [8.8060e+04, 1.6380e+04, -1.9660e+05, -1.3110e+05],
        };
        let rx = Geodetic::from_deg(35.2, 139.4, 100.0);
        // Local night: the constant night delay, scaled by the obliquity at the zenith.
        let night_t = GpsTime { week: 1316, tow_s: 518_400.0 - 9.0 * 3600.0 };
        let night = klobuchar_delay_m(&p, &night_t, &rx, 0.0, PI / 2.0);
        assert_relative_eq!(night, SPEED_OF_LIGHT * 5e-9 * (1.0 + 16.0 * (0.53f64 - 0.5).powi(3)), max_relative = 1e-9);
        let day_t = GpsTime { week: 1316, tow_s: 518_400.0 + 5.0 * 3600.0 };
        let day = klobuchar_delay_m(&p, &day_t, &rx, 0.0, PI / 2.0);
        assert!(day > night && day < 30.0, "{day}");
        let low = klobuchar_delay_m(&p, &day_t, &rx, 0.0, 15f64.to_radians());
        assert!(low > 1.5 * day, "{low} vs {day}");
        assert_eq!(klobuchar_delay_m(&p, &day_t, &rx, 0.0, -0.01), 0.0);
        // Zero coefficients leave only the night delay, at any hour.
        let zero = KlobucharParams::default();
        let flat = klobuchar_delay_m(&zero, &day_t, &rx, 1.0, PI / 2.0);
        assert_relative_eq!(flat, night, max_relative = 1e-12);
    }
}
