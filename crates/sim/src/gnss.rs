//! Raw GNSS: GPS L1 C/A pseudorange, Doppler and C/N0 from satellites placed by real broadcast
//! ephemerides (GEONET station 0759, 2005-04-02, from the gnss-rinex data set), with receiver
//! clock bias and drift, Klobuchar ionosphere, Saastamoinen troposphere, multipath, and
//! blockage by ray casting the building (each crossed surface attenuates the signal; below the
//! tracking threshold the satellite is lost): full sky outdoors, few or none indoors.
//!
//! The model, per satellite `s` at reception time `t` (true GPS time):
//!
//! `P = ρ + c·(dt_r − (dt_s − TGD)) + I + T + MP + ε`,
//! `D = −(ρ̇ + c·(ḋt_r − ḋt_s)) / λ_L1`
//!
//! with `ρ` the geometric range from the receiver to the satellite at transmission time, in the
//! earth-fixed frame at reception (Sagnac included), `dt_s` the broadcast clock with the
//! relativistic term ([`KeplerEphemeris::state_at`]). [`ObservationTruth`] carries every term,
//! so `P − ρ − c(dt_r − dt_s + TGD) = I + T + MP + ε` can be checked exactly.
//!
//! A small RINEX 2 GPS navigation parser ([`parse_rinex2_gps_nav`]) reads the ephemerides; the
//! twelve records of 02:00 GPST from the data set are embedded ([`builtin_nav`]).

use chiro_types::geo::{EnuFrame, Geodetic, azimuth_elevation};
use chiro_types::gnss::{EARTH_ROTATION_RATE, ObservationEpoch};
use chiro_types::gnss::{
    FREQ_L1, KeplerEphemeris, KlobucharParams, SPEED_OF_LIGHT, SatId, SatObservation, Signal, System,
    klobuchar_delay_m, saastamoinen_delay_m,
};
use chiro_types::time::days_from_civil;
use chiro_types::{GpsTime, Stamp};
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::SimError;
use crate::imu::normal;
use crate::render::Renderer;
use crate::scene::Class;

/// The embedded navigation records: the header and the twelve GPS ephemerides with
/// `toe` = 2005-04-02 02:00:00 GPST of `07590920.05n` (GEONET 0759, gnss-rinex data set).
pub const BUILTIN_NAV_TEXT: &str = include_str!("../data/0759_2005-04-02_0200.05n");
/// Reference time of the embedded ephemerides: GPS week 1316, 525 600 s.
pub const BUILTIN_NAV_TIME: GpsTime = GpsTime { week: 1316, tow_s: 525_600.0 };
/// GEONET 0759's surveyed ECEF position, m (the default world origin).
pub const STATION_0759_ECEF: [f64; 3] = [-3_976_219.508_2, 3_382_372.567_1, 3_652_512.984_9];

/// Parsed navigation data.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct NavData {
    /// Klobuchar coefficients from the header (`ION ALPHA` / `ION BETA`).
    pub ionosphere: Option<KlobucharParams>,
    /// GPS ephemerides in file order.
    pub ephemerides: Vec<KeplerEphemeris>,
}

impl NavData {
    /// The healthy ephemeris of `sat` nearest in time to `t`, within `max_age_s`.
    pub fn select(&self, sat: SatId, t: &GpsTime, max_age_s: f64) -> Option<&KeplerEphemeris> {
        self.ephemerides
            .iter()
            .filter(|e| e.sat == sat && e.health == 0 && e.is_valid_at(t, max_age_s))
            .min_by(|a, b| a.tk(t).abs().total_cmp(&b.tk(t).abs()))
    }

    /// Every satellite with an ephemeris, sorted.
    pub fn satellites(&self) -> Vec<SatId> {
        let mut s: Vec<SatId> = self.ephemerides.iter().map(|e| e.sat).collect();
        s.sort_unstable();
        s.dedup();
        s
    }
}

fn field(
    line: &str,
    from: usize,
    to: usize,
    source: &str,
    line_no: usize,
    name: &'static str,
) -> Result<f64, SimError> {
    let text = line.get(from..to.min(line.len())).unwrap_or("").trim();
    if text.is_empty() {
        return Ok(0.0);
    }
    text.replace(['D', 'd'], "E").parse::<f64>().ok().filter(|v| v.is_finite()).ok_or_else(|| SimError::Rinex {
        input: source.to_owned(),
        line: line_no,
        field: name,
        text: text.to_owned(),
    })
}

/// Parses the GPS records of a RINEX 2 navigation file (`N`). `source` names the input in
/// errors. Records are 8 lines; a truncated last record is an error naming its line.
pub fn parse_rinex2_gps_nav(text: &str, source: &str) -> Result<NavData, SimError> {
    let lines: Vec<&str> = text.lines().collect();
    let mut nav = NavData::default();
    let mut alpha = None;
    let mut beta = None;
    let mut i = 0;
    let mut header_done = false;
    while i < lines.len() {
        let l = lines[i];
        i += 1;
        let label = l.get(60..).unwrap_or("").trim();
        if i == 1 && !(l.get(20..21) == Some("N") && label.starts_with("RINEX VERSION")) {
            return Err(SimError::Rinex {
                input: source.to_owned(),
                line: 1,
                field: "RINEX VERSION / TYPE",
                text: l.to_owned(),
            });
        }
        let four = |name: &'static str| -> Result<[f64; 4], SimError> {
            Ok([
                field(l, 2, 14, source, i, name)?,
                field(l, 14, 26, source, i, name)?,
                field(l, 26, 38, source, i, name)?,
                field(l, 38, 50, source, i, name)?,
            ])
        };
        if label == "ION ALPHA" {
            alpha = Some(four("ION ALPHA")?);
        } else if label == "ION BETA" {
            beta = Some(four("ION BETA")?);
        }
        if label == "END OF HEADER" {
            header_done = true;
            break;
        }
    }
    if !header_done {
        return Err(SimError::Rinex {
            input: source.to_owned(),
            line: lines.len(),
            field: "END OF HEADER",
            text: "missing".into(),
        });
    }
    if let (Some(alpha), Some(beta)) = (alpha, beta) {
        nav.ionosphere = Some(KlobucharParams { alpha, beta });
    }
    while i < lines.len() {
        if lines[i].trim().is_empty() {
            i += 1;
            continue;
        }
        let first = i + 1;
        if i + 8 > lines.len() {
            return Err(SimError::Rinex {
                input: source.to_owned(),
                line: first,
                field: "record",
                text: "truncated record".into(),
            });
        }
        let rec: Vec<&str> = (0..8).map(|k| lines.get(i + k).copied().unwrap_or("")).collect();
        let f = |k: usize, col: usize, name: &'static str| -> Result<f64, SimError> {
            let (a, b) = if k == 0 { (22 + 19 * (col - 1), 22 + 19 * col) } else { (3 + 19 * col, 3 + 19 * (col + 1)) };
            field(rec[k], a, b, source, i + k + 1, name)
        };
        let prn = field(rec[0], 0, 2, source, first, "PRN")?;
        let yy = field(rec[0], 2, 5, source, first, "year")?;
        let mo = field(rec[0], 5, 8, source, first, "month")?;
        let dd = field(rec[0], 8, 11, source, first, "day")?;
        let hh = field(rec[0], 11, 14, source, first, "hour")?;
        let mi = field(rec[0], 14, 17, source, first, "minute")?;
        let ss = field(rec[0], 17, 22, source, first, "second")?;
        if !(1.0..=32.0).contains(&prn) || !(1.0..=12.0).contains(&mo) || !(1.0..=31.0).contains(&dd) {
            return Err(SimError::Rinex {
                input: source.to_owned(),
                line: first,
                field: "PRN / epoch",
                text: rec[0].to_owned(),
            });
        }
        let year = if yy < 80.0 { 2000 + yy as i32 } else { 1900 + yy as i32 };
        let days = days_from_civil(year, mo as u32, dd as u32) - days_from_civil(1980, 1, 6);
        let toc_s = days as f64 * 86_400.0 + hh * 3600.0 + mi * 60.0 + ss;
        let toc = GpsTime::from_secs_since_epoch(toc_s).ok_or_else(|| SimError::Rinex {
            input: source.to_owned(),
            line: first,
            field: "epoch",
            text: rec[0].to_owned(),
        })?;
        let week = f(5, 2, "GPS week")?;
        let toe_tow = f(3, 0, "Toe")?;
        let eph = KeplerEphemeris {
            sat: SatId::new(System::Gps, prn as u8),
            toe: GpsTime { week: week as u32, tow_s: toe_tow },
            toc,
            af0: f(0, 1, "af0")?,
            af1: f(0, 2, "af1")?,
            af2: f(0, 3, "af2")?,
            iode: f(1, 0, "IODE")? as u32,
            crs: f(1, 1, "Crs")?,
            delta_n: f(1, 2, "delta n")?,
            m0: f(1, 3, "M0")?,
            cuc: f(2, 0, "Cuc")?,
            e: f(2, 1, "e")?,
            cus: f(2, 2, "Cus")?,
            sqrt_a: f(2, 3, "sqrt A")?,
            cic: f(3, 1, "Cic")?,
            omega0: f(3, 2, "OMEGA0")?,
            cis: f(3, 3, "Cis")?,
            i0: f(4, 0, "i0")?,
            crc: f(4, 1, "Crc")?,
            omega: f(4, 2, "omega")?,
            omega_dot: f(4, 3, "OMEGA DOT")?,
            idot: f(5, 0, "IDOT")?,
            ura_m: f(6, 0, "SV accuracy")?,
            health: f(6, 1, "SV health")? as u32,
            tgd: f(6, 2, "TGD")?,
        };
        if !(eph.sqrt_a > 1000.0 && eph.e >= 0.0 && eph.e < 0.1 && week > 0.0) {
            return Err(SimError::Rinex {
                input: source.to_owned(),
                line: first,
                field: "orbit",
                text: format!("sqrt A {} e {}", eph.sqrt_a, eph.e),
            });
        }
        nav.ephemerides.push(eph);
        i += 8;
    }
    Ok(nav)
}

/// The embedded navigation data ([`BUILTIN_NAV_TEXT`]).
pub fn builtin_nav() -> Result<NavData, SimError> {
    parse_rinex2_gps_nav(BUILTIN_NAV_TEXT, "builtin 0759_2005-04-02_0200.05n")
}

/// GNSS receiver and signal model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GnssConfig {
    /// Epoch rate, Hz (default 1).
    pub rate_hz: f64,
    /// Elevation mask, degrees (default 10).
    pub elevation_mask_deg: f64,
    /// Clear-sky C/N0 at the horizon and the zenith, dB-Hz (defaults 35 and 48; linear in
    /// sin(elevation)).
    pub cn0_horizon_dbhz: f64,
    /// See `cn0_horizon_dbhz`.
    pub cn0_zenith_dbhz: f64,
    /// Satellites below this C/N0 are not tracked, dB-Hz (default 28).
    pub tracking_threshold_dbhz: f64,
    /// Attenuation per crossed wall, door, stair or furniture face, dB (default 7; a wall is two faces).
    pub attenuation_wall_db: f64,
    /// Attenuation per crossed floor, ceiling or roof face, dB (default 10).
    pub attenuation_slab_db: f64,
    /// Attenuation per crossed window face, dB (default 1.5).
    pub attenuation_window_db: f64,
    /// Attenuation per crossed tree face, dB (default 2).
    pub attenuation_tree_db: f64,
    /// Pseudorange noise σ at 45 dB-Hz, m (default 0.4; scales with 10^((45 − C/N0)/20)).
    pub pseudorange_std_m: f64,
    /// Doppler noise σ, Hz (default 0.05).
    pub doppler_std_hz: f64,
    /// C/N0 noise σ, dB (default 1).
    pub cn0_std_db: f64,
    /// Line-of-sight multipath amplitude at the horizon, m (default 0.6; × (1 − sin el)).
    pub multipath_amplitude_m: f64,
    /// Largest extra path of a signal received through walls (NLOS), m (default 8).
    pub nlos_bias_max_m: f64,
    /// Largest magnitude of the initial receiver clock bias, s (default 1e-4, 30 km).
    pub clock_bias_max_s: f64,
    /// Largest magnitude of the initial receiver clock drift, s/s (default 1e-7, 30 m/s).
    pub clock_drift_max: f64,
    /// Random walk of the clock drift, s/s/√s (default 1e-10).
    pub clock_drift_random_walk: f64,
    /// Random walk of the clock bias (white frequency noise), s/√s (default 1e-10).
    pub clock_bias_random_walk: f64,
}

impl Default for GnssConfig {
    fn default() -> Self {
        GnssConfig {
            rate_hz: 1.0,
            elevation_mask_deg: 10.0,
            cn0_horizon_dbhz: 35.0,
            cn0_zenith_dbhz: 48.0,
            tracking_threshold_dbhz: 28.0,
            attenuation_wall_db: 7.0,
            attenuation_slab_db: 10.0,
            attenuation_window_db: 1.5,
            attenuation_tree_db: 2.0,
            pseudorange_std_m: 0.4,
            doppler_std_hz: 0.05,
            cn0_std_db: 1.0,
            multipath_amplitude_m: 0.6,
            nlos_bias_max_m: 8.0,
            clock_bias_max_s: 1e-4,
            clock_drift_max: 1e-7,
            clock_drift_random_walk: 1e-10,
            clock_bias_random_walk: 1e-10,
        }
    }
}

impl GnssConfig {
    /// Range checks (NaN fails).
    pub fn validate(&self) -> Result<(), SimError> {
        let checks: [(&'static str, f64, bool, &'static str); 4] = [
            ("gnss.rate_hz", self.rate_hz, self.rate_hz > 0.0 && self.rate_hz <= 20.0, "in (0, 20]"),
            (
                "gnss.elevation_mask_deg",
                self.elevation_mask_deg,
                self.elevation_mask_deg >= 0.0 && self.elevation_mask_deg < 90.0,
                "in [0, 90)",
            ),
            (
                "gnss.cn0_zenith_dbhz",
                self.cn0_zenith_dbhz,
                self.cn0_zenith_dbhz >= self.cn0_horizon_dbhz && self.cn0_zenith_dbhz < 70.0,
                "in [cn0_horizon_dbhz, 70)",
            ),
            ("gnss.cn0_horizon_dbhz", self.cn0_horizon_dbhz, self.cn0_horizon_dbhz > 0.0, "positive"),
        ];
        for (field, value, ok, why) in checks {
            if !ok {
                return Err(SimError::Invalid { field, value, why });
            }
        }
        let non_negative = [
            ("gnss.tracking_threshold_dbhz", self.tracking_threshold_dbhz),
            ("gnss.attenuation_wall_db", self.attenuation_wall_db),
            ("gnss.attenuation_slab_db", self.attenuation_slab_db),
            ("gnss.attenuation_window_db", self.attenuation_window_db),
            ("gnss.attenuation_tree_db", self.attenuation_tree_db),
            ("gnss.pseudorange_std_m", self.pseudorange_std_m),
            ("gnss.doppler_std_hz", self.doppler_std_hz),
            ("gnss.cn0_std_db", self.cn0_std_db),
            ("gnss.multipath_amplitude_m", self.multipath_amplitude_m),
            ("gnss.nlos_bias_max_m", self.nlos_bias_max_m),
            ("gnss.clock_bias_max_s", self.clock_bias_max_s),
            ("gnss.clock_drift_max", self.clock_drift_max),
            ("gnss.clock_drift_random_walk", self.clock_drift_random_walk),
            ("gnss.clock_bias_random_walk", self.clock_bias_random_walk),
        ];
        for (field, value) in non_negative {
            if !(0.0..1e3).contains(&value) {
                return Err(SimError::Invalid { field, value, why: "in [0, 1000)" });
            }
        }
        Ok(())
    }

    fn attenuation_db(&self, class: Class) -> f64 {
        match class {
            Class::Floor | Class::Ceiling | Class::Roof => self.attenuation_slab_db,
            Class::Window => self.attenuation_window_db,
            Class::Tree | Class::Plant => self.attenuation_tree_db,
            Class::Pavement | Class::Grass => 1e3,
            _ => self.attenuation_wall_db,
        }
    }
}

/// Every term behind one simulated observation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ObservationTruth {
    /// The satellite.
    pub sat: SatId,
    /// Satellite ECEF position at transmission, rotated into the earth-fixed frame at reception, m.
    pub sat_position_ecef: Vector3<f64>,
    /// Geometric range (Sagnac included), m.
    pub geometric_range_m: f64,
    /// Range rate, m/s.
    pub range_rate_mps: f64,
    /// Satellite clock offset with the relativistic term, s.
    pub sat_clock_bias_s: f64,
    /// Satellite clock drift, s/s.
    pub sat_clock_drift: f64,
    /// Broadcast group delay, s.
    pub tgd_s: f64,
    /// Receiver clock bias, s.
    pub rx_clock_bias_s: f64,
    /// Ionospheric delay (Klobuchar), m.
    pub iono_m: f64,
    /// Tropospheric delay (Saastamoinen), m.
    pub tropo_m: f64,
    /// Multipath / NLOS error, m.
    pub multipath_m: f64,
    /// White pseudorange noise, m.
    pub noise_m: f64,
    /// Azimuth, rad.
    pub azimuth_rad: f64,
    /// Elevation, rad.
    pub elevation_rad: f64,
    /// Attenuation by the scene, dB (0 = clear line of sight).
    pub attenuation_db: f64,
}

/// One receiver epoch: the observations as a receiver reports them, and their truth.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GnssEpoch {
    /// Reception time (UTC stamp of the true GPS time).
    pub stamp: Stamp,
    /// The observations (`time` is the true reception time, GPS scale).
    pub observations: ObservationEpoch,
    /// Truth per tracked observation, same order.
    pub truth: Vec<ObservationTruth>,
    /// Satellites above the mask but not tracked (blocked).
    pub blocked: Vec<SatId>,
    /// True antenna position, ECEF, m.
    pub receiver_ecef: Vector3<f64>,
    /// Receiver clock bias, s.
    pub rx_clock_bias_s: f64,
    /// Receiver clock drift, s/s.
    pub rx_clock_drift: f64,
}

/// Makes GNSS epochs in time order.
#[derive(Debug, Clone)]
pub struct GnssSimulator {
    config: GnssConfig,
    nav: NavData,
    enu: EnuFrame,
    noise_free: bool,
    rng: ChaCha8Rng,
    clock: (f64, f64),
    last_t: Option<f64>,
    /// Per satellite: multipath period (s), phase, NLOS bias (m), lock start (s).
    per_sat: Vec<(SatId, f64, f64, f64, Option<f64>)>,
}

impl GnssSimulator {
    /// A simulator over `nav`, world frame `enu`.
    pub fn new(config: GnssConfig, nav: NavData, enu: EnuFrame, noise_free: bool, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6A55);
        let clock = (
            rng.random_range(-1.0..1.0) * config.clock_bias_max_s,
            rng.random_range(-1.0..1.0) * config.clock_drift_max,
        );
        let per_sat = nav
            .satellites()
            .into_iter()
            .map(|s| {
                (
                    s,
                    rng.random_range(30.0..120.0),
                    rng.random_range(0.0..std::f64::consts::TAU),
                    rng.random_range(0.2..1.0),
                    None,
                )
            })
            .collect();
        GnssSimulator { config, nav, enu, noise_free, rng, clock, last_t: None, per_sat }
    }

    /// The epoch at flight time `t_s` (GPS time `gps`) for the antenna at `position`
    /// (world) moving at `velocity` (world). Epochs must come in increasing time.
    pub fn epoch(
        &mut self,
        t_s: f64,
        gps: GpsTime,
        position: &Vector3<f64>,
        velocity: &Vector3<f64>,
        renderer: &Renderer,
    ) -> GnssEpoch {
        let c = SPEED_OF_LIGHT;
        let cfg = self.config;
        if let Some(last) = self.last_t {
            let dt = (t_s - last).max(0.0);
            self.clock.0 += self.clock.1 * dt;
            if !self.noise_free {
                self.clock.0 += normal(&mut self.rng) * cfg.clock_bias_random_walk * dt.sqrt();
                self.clock.1 += normal(&mut self.rng) * cfg.clock_drift_random_walk * dt.sqrt();
            }
        }
        self.last_t = Some(t_s);
        let (dt_r, drift_r) = self.clock;
        let rx = self.enu.to_ecef(position);
        let ecef_from_enu = self.enu.enu_from_ecef().transpose();
        let v_rx = ecef_from_enu * velocity;
        let rx_geo = Geodetic::from_ecef(&rx);
        let lambda = c / FREQ_L1;
        let mut out = GnssEpoch {
            stamp: gps.to_stamp(),
            observations: ObservationEpoch { time: Some(gps), observations: Vec::new() },
            truth: Vec::new(),
            blocked: Vec::new(),
            receiver_ecef: rx,
            rx_clock_bias_s: dt_r,
            rx_clock_drift: drift_r,
        };
        for k in 0..self.per_sat.len() {
            let (sat, mp_period, mp_phase, nlos_frac, lock_start) = self.per_sat[k];
            let Some(eph) = self.nav.select(sat, &gps, 7200.0).copied() else { continue };
            let mut tau = 0.075;
            let mut sat_pos = Vector3::zeros();
            let mut sat_vel = Vector3::zeros();
            let mut state = eph.state_at(&gps);
            for _ in 0..6 {
                let t_tx = GpsTime { week: gps.week, tow_s: gps.tow_s - tau };
                state = eph.state_at(&t_tx);
                let (s, co) = (EARTH_ROTATION_RATE * tau).sin_cos();
                let rot = |v: &Vector3<f64>| Vector3::new(co * v.x + s * v.y, -s * v.x + co * v.y, v.z);
                sat_pos = rot(&state.position);
                sat_vel = rot(&state.velocity);
                tau = (sat_pos - rx).norm() / c;
            }
            let rho = (sat_pos - rx).norm();
            let los = (sat_pos - rx) / rho;
            let rho_dot = los.dot(&(sat_vel - v_rx));
            let Some((az, el)) = azimuth_elevation(&rx, &sat_pos) else { continue };
            if el < cfg.elevation_mask_deg.to_radians() {
                self.per_sat[k].4 = None;
                continue;
            }
            let los_enu = self.enu.enu_from_ecef() * los;
            let crossings = renderer.crossings(position, &los_enu, 400.0, 16);
            let attenuation: f64 = crossings.iter().map(|c| cfg.attenuation_db(*c)).sum();
            let clear = cfg.cn0_horizon_dbhz + (cfg.cn0_zenith_dbhz - cfg.cn0_horizon_dbhz) * el.sin();
            let mut cn0 = clear - attenuation;
            if !self.noise_free {
                cn0 += cfg.cn0_std_db * normal(&mut self.rng);
            }
            if cn0 < cfg.tracking_threshold_dbhz {
                self.per_sat[k].4 = None;
                out.blocked.push(sat);
                continue;
            }
            let (iono_m, tropo_m) = match &rx_geo {
                Some(g) => (
                    self.nav.ionosphere.map_or(0.0, |p| klobuchar_delay_m(&p, &gps, g, az, el)),
                    saastamoinen_delay_m(g, el),
                ),
                None => (0.0, 0.0),
            };
            let pr_std = cfg.pseudorange_std_m * 10f64.powf((45.0 - cn0) / 20.0);
            let (multipath_m, noise_m, doppler_noise) = if self.noise_free {
                (0.0, 0.0, 0.0)
            } else {
                let los_mp = cfg.multipath_amplitude_m
                    * (1.0 - el.sin())
                    * (std::f64::consts::TAU * t_s / mp_period + mp_phase).sin();
                let nlos = if attenuation > 0.0 { nlos_frac * cfg.nlos_bias_max_m } else { 0.0 };
                (los_mp + nlos, pr_std * normal(&mut self.rng), cfg.doppler_std_hz * normal(&mut self.rng))
            };
            let pseudorange =
                rho + c * (dt_r - (state.clock_bias_s - eph.tgd)) + iono_m + tropo_m + multipath_m + noise_m;
            let doppler = -(rho_dot + c * (drift_r - state.clock_drift)) / lambda + doppler_noise;
            let start = lock_start.unwrap_or(t_s);
            self.per_sat[k].4 = Some(start);
            let mut obs = SatObservation::new(sat, Signal::L1C);
            obs.pseudorange_m = Some(pseudorange);
            obs.doppler_hz = Some(doppler);
            obs.cn0_dbhz = Some((cn0 * 4.0).round() / 4.0);
            obs.lock_time_s = Some(t_s - start);
            obs.pseudorange_std_m = Some(pr_std);
            out.observations.observations.push(obs);
            out.truth.push(ObservationTruth {
                sat,
                sat_position_ecef: sat_pos,
                geometric_range_m: rho,
                range_rate_mps: rho_dot,
                sat_clock_bias_s: state.clock_bias_s,
                sat_clock_drift: state.clock_drift,
                tgd_s: eph.tgd,
                rx_clock_bias_s: dt_r,
                iono_m,
                tropo_m,
                multipath_m,
                noise_m,
                azimuth_rad: az,
                elevation_rad: el,
                attenuation_db: attenuation,
            });
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::Scene;
    use crate::{Scenario, data_dir};

    #[test]
    fn builtin_nav_parses() {
        let nav = builtin_nav().unwrap();
        assert_eq!(nav.ephemerides.len(), 12);
        let ion = nav.ionosphere.unwrap();
        assert_eq!(ion.alpha[0], 1.1180e-08);
        assert_eq!(ion.beta[3], -1.3110e+05);
        let e = nav.ephemerides.iter().find(|e| e.sat.prn == 3).unwrap();
        // The values of chiro-types' own PRN 3 test record (02:00).
        assert_eq!(e.sqrt_a, 5.153730754850e+03);
        assert_eq!(e.m0, -2.761934047060);
        assert_eq!(e.toe, BUILTIN_NAV_TIME);
        assert_eq!(e.toc, BUILTIN_NAV_TIME);
        assert_eq!(e.iode, 84);
    }

    #[test]
    fn builtin_records_match_the_data_set() {
        let Some(dir) = data_dir() else {
            eprintln!("SKIP builtin_records_match_the_data_set: ../shared/data not found (set CHIRO_DATA_DIR)");
            return;
        };
        let path = dir.join("gnss-rinex/07590920.05n");
        let Ok(text) = std::fs::read_to_string(&path) else {
            eprintln!("SKIP builtin_records_match_the_data_set: {} not readable", path.display());
            return;
        };
        let full = parse_rinex2_gps_nav(&text, &path.display().to_string()).unwrap();
        assert!(full.ephemerides.len() > 100, "{}", full.ephemerides.len());
        let builtin = builtin_nav().unwrap();
        assert_eq!(full.ionosphere, builtin.ionosphere);
        let at_two: Vec<_> = full
            .ephemerides
            .iter()
            .filter(|e| e.toe == BUILTIN_NAV_TIME && e.toc == BUILTIN_NAV_TIME)
            .copied()
            .collect();
        assert_eq!(at_two, builtin.ephemerides);
    }

    #[test]
    fn parser_rejects_bad_input_with_a_line() {
        assert!(matches!(parse_rinex2_gps_nav("", "x"), Err(SimError::Rinex { .. })));
        let header_only: String = BUILTIN_NAV_TEXT.lines().take(12).map(|l| format!("{l}\n")).collect();
        assert_eq!(parse_rinex2_gps_nav(&header_only, "x").unwrap().ephemerides.len(), 0);
        let truncated: String = BUILTIN_NAV_TEXT.lines().take(16).map(|l| format!("{l}\n")).collect();
        let e = parse_rinex2_gps_nav(&truncated, "cut.05n").unwrap_err();
        assert!(e.to_string().contains("cut.05n") && e.to_string().contains("line 13"), "{e}");
        let corrupt = BUILTIN_NAV_TEXT.replacen("5.153730754850D+03", "5.15373075X850D+03", 1);
        let e = parse_rinex2_gps_nav(&corrupt, "bad.05n").unwrap_err();
        assert!(e.to_string().contains("sqrt A"), "{e}");
    }

    fn setup(noise_free: bool) -> (GnssSimulator, Renderer, Scene) {
        let origin = Geodetic::from_ecef(&Vector3::from(STATION_0759_ECEF)).unwrap();
        let scene =
            Scene::generate(Scenario::OutdoorToIndoor, 2, [origin.lat_deg(), origin.lon_deg(), origin.height_m]);
        let renderer = Renderer::new(&scene).unwrap();
        let sim =
            GnssSimulator::new(GnssConfig::default(), builtin_nav().unwrap(), EnuFrame::new(origin), noise_free, 3);
        (sim, renderer, scene)
    }

    /// Noise-free pseudoranges minus geometry and clocks are exactly the modelled delays, and
    /// the geometry is recomputed here independently from the ephemeris.
    #[test]
    fn noise_free_pseudoranges_are_consistent() {
        let (mut sim, renderer, _) = setup(true);
        let p = Vector3::new(-30.0, -30.0, 1.5);
        let v = Vector3::new(1.0, 0.5, 0.0);
        let gps = GpsTime { week: 1316, tow_s: 525_630.0 };
        let e = sim.epoch(0.0, gps, &p, &v, &renderer);
        assert!(e.truth.len() >= 6, "{} tracked outdoors", e.truth.len());
        let nav = builtin_nav().unwrap();
        let rx = sim.enu.to_ecef(&p);
        for (obs, t) in e.observations.observations.iter().zip(&e.truth) {
            let pr = obs.pseudorange_m.unwrap();
            let c = SPEED_OF_LIGHT;
            let residual = pr - t.geometric_range_m - c * (t.rx_clock_bias_s - t.sat_clock_bias_s + t.tgd_s);
            assert!((residual - t.iono_m - t.tropo_m).abs() < 1e-6, "{} residual {residual}", t.sat);
            assert!(t.iono_m > 0.5 && t.iono_m < 30.0 && t.tropo_m > 2.0 && t.tropo_m < 15.0);
            assert_eq!(t.multipath_m, 0.0);
            // Independent geometry: light time from the ephemeris.
            let eph = nav.select(t.sat, &gps, 7200.0).unwrap();
            let tau = t.geometric_range_m / c;
            let s = eph.state_at(&GpsTime { week: 1316, tow_s: gps.tow_s - tau });
            let th = EARTH_ROTATION_RATE * tau;
            let sp = Vector3::new(
                th.cos() * s.position.x + th.sin() * s.position.y,
                -th.sin() * s.position.x + th.cos() * s.position.y,
                s.position.z,
            );
            assert!(((sp - rx).norm() - t.geometric_range_m).abs() < 1e-3);
            // Doppler agrees with the range rate.
            let d = obs.doppler_hz.unwrap();
            let expect = -(t.range_rate_mps + c * (e.rx_clock_drift - t.sat_clock_drift)) / (c / FREQ_L1);
            assert!((d - expect).abs() < 1e-9);
        }
        // A second epoch: the clock advanced by its drift exactly.
        let e2 = sim.epoch(1.0, GpsTime { week: 1316, tow_s: 525_631.0 }, &p, &v, &renderer);
        assert!((e2.rx_clock_bias_s - e.rx_clock_bias_s - e.rx_clock_drift).abs() < 1e-18);
    }

    #[test]
    fn indoors_few_or_none() {
        let (mut sim, renderer, scene) = setup(false);
        let gps = GpsTime { week: 1316, tow_s: 525_630.0 };
        let out = sim.epoch(0.0, gps, &Vector3::new(-30.0, -30.0, 1.5), &Vector3::zeros(), &renderer);
        let inside = Vector3::new(scene.truth.footprint_max[0] * 0.4, scene.truth.footprint_max[1] / 2.0, 1.35);
        let ins = sim.epoch(1.0, GpsTime { week: 1316, tow_s: 525_631.0 }, &inside, &Vector3::zeros(), &renderer);
        assert!(out.truth.len() >= 6);
        assert!(
            ins.truth.len() <= 3 && ins.truth.len() < out.truth.len(),
            "{} inside vs {} outside",
            ins.truth.len(),
            out.truth.len()
        );
        assert!(!ins.blocked.is_empty());
        assert!(ins.truth.iter().all(|t| t.attenuation_db > 0.0));
    }

    #[test]
    fn klobuchar_and_troposphere_are_plausible() {
        let g = Geodetic::from_deg(35.0, 139.0, 50.0);
        let p = KlobucharParams {
            alpha: [1.118e-8, 1.49e-8, -5.96e-8, -5.96e-8],
            beta: [8.806e4, 1.638e4, -1.966e5, -1.311e5],
        };
        let t = GpsTime { week: 1316, tow_s: 7200.0 };
        let zen = klobuchar_delay_m(&p, &t, &g, 0.0, std::f64::consts::FRAC_PI_2);
        let low = klobuchar_delay_m(&p, &t, &g, 0.0, 0.2);
        assert!(zen > 1.0 && zen < 20.0 && low > 2.0 * zen, "{zen} {low}");
        let tz = saastamoinen_delay_m(&g, std::f64::consts::FRAC_PI_2);
        assert!((2.2..2.6).contains(&tz), "{tz}");
        assert_eq!(saastamoinen_delay_m(&g, -0.1), 0.0);
    }
}
