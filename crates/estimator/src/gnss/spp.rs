//! Single-point positioning: weighted pseudorange least squares, iterated (Gauss–Newton), one
//! receiver clock per constellation, and a Doppler velocity with one clock drift.

use chiro_types::GpsTime;
use chiro_types::geo::{Geodetic, enu_from_ecef_rotation};
use chiro_types::gnss::{EARTH_ROTATION_RATE, ObservationEpoch, SPEED_OF_LIGHT, SatId, SatObservation, System};
use nalgebra::{DMatrix, DVector, Vector3};

use super::ephemeris::{EphemerisStore, SatelliteAtTransmission};
use super::models::{klobuchar_delay_m, saastamoinen_delay_m, scale_ionosphere_to};

/// Single-point positioning settings.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SppConfig {
    /// Satellites below this elevation are not used, degrees (10).
    pub elevation_mask_deg: f64,
    /// Measurements below this C/N0 are not used, dB-Hz (0: every measurement; receivers that
    /// report C/N0 are usually run with 25–30).
    pub cn0_mask_dbhz: f64,
    /// Gauss–Newton iterations at most (10).
    pub max_iterations: usize,
    /// The iteration stops when the position step is below this, m (1e-4).
    pub convergence_m: f64,
    /// A measurement whose post-fit residual exceeds this many sigmas is dropped and the
    /// epoch solved again, while more than the minimum number remain (5).
    pub outlier_sigma: f64,
    /// Apply the broadcast Klobuchar ionosphere (true) to single-frequency measurements.
    pub ionosphere: bool,
    /// Where a satellite also has a pseudorange on its second band (GPS L5/L2, Galileo
    /// E5a/E5b), use the ionosphere-free combination instead of a model (false).
    pub ionosphere_free: bool,
    /// Apply the Saastamoinen troposphere (true).
    pub troposphere: bool,
    /// Constellations to use (GPS, Galileo, BeiDou, QZSS).
    pub systems: Vec<System>,
    /// A solution whose PDOP exceeds this is refused ([`SppError::PdopTooHigh`]); `None`
    /// (the default) accepts any geometry.
    pub max_pdop: Option<f64>,
    /// A solution whose post-fit residual RMS exceeds this, m, is refused
    /// ([`SppError::ResidualsTooLarge`]); `None` (the default) accepts any. With exactly as
    /// many satellites as unknowns the residuals are zero and only the PDOP check can refuse.
    pub max_residual_rms_m: Option<f64>,
}

impl Default for SppConfig {
    fn default() -> Self {
        SppConfig {
            elevation_mask_deg: 10.0,
            cn0_mask_dbhz: 0.0,
            max_iterations: 10,
            convergence_m: 1e-4,
            outlier_sigma: 5.0,
            ionosphere: true,
            ionosphere_free: false,
            troposphere: true,
            systems: vec![System::Gps, System::Galileo, System::BeiDou, System::Qzss],
            max_pdop: None,
            max_residual_rms_m: None,
        }
    }
}

impl SppConfig {
    /// Checks the ranges (written so that NaN fails).
    pub fn validate(&self) -> Result<(), String> {
        if !(0.0..90.0).contains(&self.elevation_mask_deg) {
            return Err(format!("elevation_mask_deg {} must be in [0, 90)", self.elevation_mask_deg));
        }
        if !(0.0..=60.0).contains(&self.cn0_mask_dbhz) {
            return Err(format!("cn0_mask_dbhz {} must be in [0, 60]", self.cn0_mask_dbhz));
        }
        if !(1..=100).contains(&self.max_iterations) {
            return Err(format!("max_iterations {} must be in [1, 100]", self.max_iterations));
        }
        if !(self.convergence_m > 0.0 && self.convergence_m < 1.0) {
            return Err(format!("convergence_m {} must be in (0, 1)", self.convergence_m));
        }
        if self.outlier_sigma.is_nan() || self.outlier_sigma <= 1.0 {
            return Err(format!("outlier_sigma {} must be > 1", self.outlier_sigma));
        }
        if self.systems.is_empty() {
            return Err("systems must not be empty".to_owned());
        }
        if let Some(p) = self.max_pdop
            && !(p.is_finite() && p >= 1.0)
        {
            return Err(format!("max_pdop {p} must be finite and at least 1"));
        }
        if let Some(r) = self.max_residual_rms_m
            && !(r.is_finite() && r > 0.0)
        {
            return Err(format!("max_residual_rms_m {r} must be finite and positive"));
        }
        Ok(())
    }
}

/// Why an epoch has no solution.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SppError {
    /// The epoch carries no time.
    #[error("epoch has no time")]
    NoTime,
    /// Too few usable satellites for the unknowns.
    #[error("{have} usable satellites, {need} needed")]
    TooFewSatellites {
        /// Usable measurements.
        have: usize,
        /// Unknowns (3 + one clock per constellation).
        need: usize,
    },
    /// The normal equations are singular (degenerate geometry).
    #[error("degenerate satellite geometry")]
    Singular,
    /// The solution's geometry is too weak ([`SppConfig::max_pdop`]).
    #[error("PDOP too high: {pdop:.1} > {max:.1} with {satellites} satellites")]
    PdopTooHigh {
        /// The solution's PDOP.
        pdop: f64,
        /// The threshold.
        max: f64,
        /// Satellites in the solution.
        satellites: usize,
    },
    /// The post-fit residuals are too large ([`SppConfig::max_residual_rms_m`]).
    #[error("post-fit residuals too large: RMS {rms_m:.2} m > {max_m:.2} m with {satellites} satellites")]
    ResidualsTooLarge {
        /// The residual RMS, m.
        rms_m: f64,
        /// The threshold, m.
        max_m: f64,
        /// Satellites in the solution.
        satellites: usize,
    },
    /// Gauss–Newton did not converge.
    #[error("no convergence after {iterations} iterations (last step {step_m:.3} m)")]
    NotConverged {
        /// Iterations run.
        iterations: usize,
        /// The last position step, m.
        step_m: f64,
    },
}

/// One epoch's single-point solution.
#[derive(Debug, Clone, PartialEq)]
pub struct SppSolution {
    /// Receiver time of the epoch.
    pub time: GpsTime,
    /// ECEF position, m.
    pub position_ecef: Vector3<f64>,
    /// Receiver clock bias against the first constellation used (GPS where present), m.
    pub clock_bias_m: f64,
    /// The clock bias per constellation, m.
    pub system_clock_bias_m: Vec<(System, f64)>,
    /// Satellites in the solution.
    pub satellites: Vec<SatId>,
    /// Position dilution of precision.
    pub pdop: f64,
    /// Post-fit residuals, m, in the order of `satellites`.
    pub residuals_m: Vec<f64>,
    /// ECEF velocity from Doppler, m/s (where at least 4 Dopplers were usable).
    pub velocity_ecef: Option<Vector3<f64>>,
    /// Receiver clock drift from Doppler, m/s.
    pub clock_drift_mps: Option<f64>,
    /// Measurements dropped as outliers.
    pub rejected: Vec<SatId>,
    /// Satellites with a usable pseudorange but no valid healthy ephemeris (skipped).
    pub missing_ephemeris: Vec<SatId>,
}

/// The band used for single-frequency positioning on each constellation.
fn primary_band(system: System) -> u8 {
    match system {
        // B1I is band 2 in RINEX 3.02+ notation.
        System::BeiDou => 2,
        _ => 1,
    }
}

/// Second bands for the ionosphere-free combination, in order of preference.
fn second_bands(system: System) -> &'static [u8] {
    match system {
        System::Gps | System::Qzss => &[5, 2],
        System::Galileo => &[5, 7],
        _ => &[],
    }
}

struct Candidate<'a> {
    obs: &'a SatObservation,
    sv: SatelliteAtTransmission,
    freq_hz: f64,
    system_index: usize,
    /// The pseudorange used: the first band's, or the ionosphere-free combination.
    pseudorange_m: f64,
    iono_free: bool,
}

/// The ionosphere-free pseudorange of `sat` from its first-band value and the epoch's
/// measurements on a second band.
fn iono_free_pseudorange(
    epoch: &ObservationEpoch,
    first: &SatObservation,
    f1_hz: f64,
    p1_m: f64,
    config: &SppConfig,
) -> Option<f64> {
    let sys = first.sat.system;
    for band in second_bands(sys) {
        let second = epoch.observations.iter().find(|o| {
            o.sat == first.sat
                && o.signal.band == *band
                && o.pseudorange_m.is_some()
                && !o.cn0_dbhz.is_some_and(|c| c < config.cn0_mask_dbhz)
        });
        if let Some(o) = second
            && let (Some(p2), Some(f2)) = (o.pseudorange_m, o.signal.frequency_hz(sys))
        {
            let (g1, g2) = (f1_hz * f1_hz, f2 * f2);
            return Some((g1 * p1_m - g2 * p2) / (g1 - g2));
        }
    }
    None
}

/// Geometric range with the Sagnac (earth rotation during flight) term, and the unit vector.
fn range_with_sagnac(sat: &Vector3<f64>, rx: &Vector3<f64>) -> (f64, Vector3<f64>) {
    let d = sat - rx;
    let r = d.norm();
    let sagnac = EARTH_ROTATION_RATE * (sat.x * rx.y - sat.y * rx.x) / SPEED_OF_LIGHT;
    (r + sagnac, d / r)
}

/// Variance of one pseudorange (m²): elevation-dependent code noise plus the model errors of
/// the broadcast ionosphere (half its value) and the troposphere.
fn pseudorange_variance(el_rad: f64, iono_m: f64, system: System) -> f64 {
    const CODE_A_M: f64 = 0.3;
    const CODE_B_M: f64 = 0.3;
    let s = el_rad.sin().max(0.05);
    let factor = match system {
        System::BeiDou => 1.5,
        _ => 1.0,
    };
    let code = factor * factor * (CODE_A_M * CODE_A_M + CODE_B_M * CODE_B_M / (s * s));
    let iono = (0.5 * iono_m).powi(2);
    let trop = (0.3 / (s + 0.1)).powi(2);
    code + iono + trop
}

/// Solves one epoch. `initial` seeds the iteration (the previous epoch's position, say); the
/// centre of the earth works too, in a few more iterations.
pub fn solve_epoch(
    epoch: &ObservationEpoch,
    store: &EphemerisStore,
    config: &SppConfig,
    initial: Option<Vector3<f64>>,
) -> Result<SppSolution, SppError> {
    let t_rx = epoch.time.ok_or(SppError::NoTime)?;
    // One pseudorange per satellite on its primary band, first signal listed wins.
    let mut candidates: Vec<Candidate<'_>> = Vec::new();
    let mut systems: Vec<System> = Vec::new();
    let mut missing_ephemeris = Vec::new();
    for obs in &epoch.observations {
        let sys = obs.sat.system;
        if !config.systems.contains(&sys) || obs.signal.band != primary_band(sys) {
            continue;
        }
        if candidates.iter().any(|c| c.obs.sat == obs.sat) {
            continue;
        }
        if obs.cn0_dbhz.is_some_and(|c| c < config.cn0_mask_dbhz) {
            continue;
        }
        let (Some(pr), Some(freq_hz)) = (obs.pseudorange_m, obs.signal.frequency_hz(sys)) else { continue };
        let Some(sv) = store.satellite_for_pseudorange(obs.sat, &t_rx, pr) else {
            if !missing_ephemeris.contains(&obs.sat) {
                missing_ephemeris.push(obs.sat);
            }
            continue;
        };
        let iono_free =
            if config.ionosphere_free { iono_free_pseudorange(epoch, obs, freq_hz, pr, config) } else { None };
        let system_index = match systems.iter().position(|s| *s == sys) {
            Some(i) => i,
            None => {
                systems.push(sys);
                systems.len() - 1
            }
        };
        candidates.push(Candidate {
            obs,
            sv,
            freq_hz,
            system_index,
            pseudorange_m: iono_free.unwrap_or(pr),
            iono_free: iono_free.is_some(),
        });
    }
    // GPS first so that `clock_bias_m` is the GPS clock where GPS is present.
    if let Some(g) = systems.iter().position(|s| *s == System::Gps)
        && g != 0
    {
        systems.swap(0, g);
        for c in &mut candidates {
            c.system_index = if c.system_index == g {
                0
            } else if c.system_index == 0 {
                g
            } else {
                c.system_index
            };
        }
    }
    let mut excluded = vec![false; candidates.len()];
    let mut rejected = Vec::new();
    let mut x = initial.unwrap_or_else(Vector3::zeros);
    loop {
        let (sol, worst) = iterate(&candidates, &excluded, &systems, store, config, &t_rx, x)?;
        match worst {
            Some((i, nsig)) if nsig > config.outlier_sigma && sol.satellites.len() > 4 + systems_in(&sol) => {
                excluded[i] = true;
                rejected.push(candidates[i].obs.sat);
                x = sol.position_ecef;
            }
            _ => {
                let satellites = sol.satellites.len();
                if let Some(max) = config.max_pdop
                    && (sol.pdop.is_nan() || sol.pdop > max)
                {
                    return Err(SppError::PdopTooHigh { pdop: sol.pdop, max, satellites });
                }
                if let Some(max_m) = config.max_residual_rms_m
                    && !sol.residuals_m.is_empty()
                {
                    let rms_m = (sol.residuals_m.iter().map(|r| r * r).sum::<f64>() / satellites.max(1) as f64).sqrt();
                    if rms_m.is_nan() || rms_m > max_m {
                        return Err(SppError::ResidualsTooLarge { rms_m, max_m, satellites });
                    }
                }
                let mut sol = sol;
                sol.rejected = rejected;
                sol.missing_ephemeris = missing_ephemeris;
                let used: Vec<bool> = excluded.iter().map(|e| !e).collect();
                doppler_velocity(&candidates, &used, &mut sol, config);
                return Ok(sol);
            }
        }
    }
}

fn systems_in(sol: &SppSolution) -> usize {
    sol.system_clock_bias_m.len()
}

/// Gauss–Newton on the position and the clocks. Returns the solution and the measurement with
/// the largest normalized residual.
fn iterate(
    candidates: &[Candidate<'_>],
    excluded: &[bool],
    systems: &[System],
    store: &EphemerisStore,
    config: &SppConfig,
    t_rx: &GpsTime,
    start: Vector3<f64>,
) -> Result<(SppSolution, Option<(usize, f64)>), SppError> {
    let mask_rad = config.elevation_mask_deg.to_radians();
    let mut pos = start;
    let mut clocks = vec![0.0; systems.len()];
    let mut last_step = f64::INFINITY;
    for iteration in 0..config.max_iterations {
        let geo = Geodetic::from_ecef(&pos).filter(|_| pos.norm() > 6.0e6);
        let rot = geo.as_ref().map(enu_from_ecef_rotation);
        let mut rows: Vec<(usize, Vector3<f64>, usize, f64, f64)> = Vec::with_capacity(candidates.len());
        let mut present = vec![false; systems.len()];
        for (i, c) in candidates.iter().enumerate() {
            if excluded.get(i).copied().unwrap_or(true) {
                continue;
            }
            let (range, los) = range_with_sagnac(&c.sv.position, &pos);
            let (mut iono, mut trop, mut el) = (0.0, 0.0, std::f64::consts::FRAC_PI_2);
            if let (Some(geo), Some(rot)) = (&geo, &rot) {
                let d = rot * (c.sv.position - pos);
                el = d.z.atan2((d.x * d.x + d.y * d.y).sqrt());
                if el < mask_rad {
                    continue;
                }
                let az = d.x.atan2(d.y);
                if config.ionosphere
                    && !c.iono_free
                    && let Some(k) = &store.klobuchar
                {
                    iono = scale_ionosphere_to(klobuchar_delay_m(k, t_rx, geo, az, el), c.freq_hz);
                }
                if config.troposphere {
                    trop = saastamoinen_delay_m(geo, el);
                }
            }
            // The broadcast clock refers to the dual-frequency combination; one frequency alone
            // carries the group delay.
            let sat_clock_s = if c.iono_free { c.sv.clock_bias_s } else { c.sv.clock_bias_s - c.sv.group_delay_s };
            let model = range + clocks[c.system_index] - SPEED_OF_LIGHT * sat_clock_s + iono + trop;
            // The combination amplifies code noise about threefold.
            let noise_factor = if c.iono_free { 9.0 } else { 1.0 };
            let var = noise_factor * pseudorange_variance(el, iono, c.sv.sat.system);
            present[c.system_index] = true;
            rows.push((i, -los, c.system_index, c.pseudorange_m - model, var));
        }
        // Only the clocks of constellations with measurements are unknowns.
        let clock_col: Vec<Option<usize>> = {
            let mut next = 3;
            present
                .iter()
                .map(|p| {
                    p.then(|| {
                        next += 1;
                        next - 1
                    })
                })
                .collect()
        };
        let n = 3 + present.iter().filter(|p| **p).count();
        if rows.len() < n {
            return Err(SppError::TooFewSatellites { have: rows.len(), need: n.max(4) });
        }
        let mut h = DMatrix::<f64>::zeros(rows.len(), n);
        let mut v = DVector::<f64>::zeros(rows.len());
        let mut w = DVector::<f64>::zeros(rows.len());
        for (r, (_, g, s, res, var)) in rows.iter().enumerate() {
            h[(r, 0)] = g.x;
            h[(r, 1)] = g.y;
            h[(r, 2)] = g.z;
            if let Some(Some(col)) = clock_col.get(*s) {
                h[(r, *col)] = 1.0;
            }
            v[r] = *res;
            w[r] = 1.0 / var;
        }
        let hw = DMatrix::from_fn(rows.len(), n, |r, c| h[(r, c)] * w[r]);
        let normal = hw.transpose() * &h;
        let rhs = hw.transpose() * &v;
        let chol = normal.clone().cholesky().ok_or(SppError::Singular)?;
        let dx = chol.solve(&rhs);
        pos += Vector3::new(dx[0], dx[1], dx[2]);
        for (s, col) in clock_col.iter().enumerate() {
            if let Some(col) = col {
                clocks[s] += dx[*col];
            }
        }
        last_step = dx.rows(0, 3).norm();
        // Converged only once the masks and corrections have been applied at a real position.
        if last_step < config.convergence_m && geo.is_some() {
            let unweighted = (h.transpose() * &h).try_inverse().ok_or(SppError::Singular)?;
            let pdop = (unweighted[(0, 0)] + unweighted[(1, 1)] + unweighted[(2, 2)]).sqrt();
            // Post-fit residuals: v − H dx.
            let post = &v - &h * &dx;
            let mut worst: Option<(usize, f64)> = None;
            for (r, (i, ..)) in rows.iter().enumerate() {
                let nsig = post[r].abs() * w[r].sqrt();
                if worst.is_none_or(|(_, b)| nsig > b) {
                    worst = Some((*i, nsig));
                }
            }
            let system_clock_bias_m: Vec<(System, f64)> =
                systems.iter().zip(&clocks).zip(&present).filter(|(_, p)| **p).map(|((s, c), _)| (*s, *c)).collect();
            let sol = SppSolution {
                time: *t_rx,
                position_ecef: pos,
                clock_bias_m: system_clock_bias_m.first().map_or(0.0, |(_, c)| *c),
                system_clock_bias_m,
                satellites: rows.iter().map(|(i, ..)| candidates[*i].obs.sat).collect(),
                pdop,
                residuals_m: post.iter().copied().collect(),
                velocity_ecef: None,
                clock_drift_mps: None,
                rejected: Vec::new(),
                missing_ephemeris: Vec::new(),
            };
            let _ = iteration;
            return Ok((sol, worst));
        }
    }
    Err(SppError::NotConverged { iterations: config.max_iterations, step_m: last_step })
}

/// Doppler velocity and clock drift by least squares on the range rates of the satellites in
/// the position solution (RINEX sign: positive Doppler means approaching).
fn doppler_velocity(candidates: &[Candidate<'_>], used: &[bool], sol: &mut SppSolution, config: &SppConfig) {
    let rx = sol.position_ecef;
    // (line of sight, observed range rate, satellite velocity, satellite position, satellite drift)
    type DopplerRow = (Vector3<f64>, f64, Vector3<f64>, Vector3<f64>, f64);
    let mut rows: Vec<DopplerRow> = Vec::new();
    for (i, c) in candidates.iter().enumerate() {
        if !used.get(i).copied().unwrap_or(false) || !sol.satellites.contains(&c.obs.sat) {
            continue;
        }
        let Some(d) = c.obs.doppler_hz.filter(|d| d.is_finite()) else { continue };
        let (_, los) = range_with_sagnac(&c.sv.position, &rx);
        let wavelength = SPEED_OF_LIGHT / c.freq_hz;
        rows.push((los, -wavelength * d, c.sv.velocity, c.sv.position, c.sv.clock_drift));
    }
    if rows.len() < 4 {
        return;
    }
    let mut vel = Vector3::zeros();
    let mut drift = 0.0;
    for _ in 0..config.max_iterations.min(5) {
        let mut h = DMatrix::<f64>::zeros(rows.len(), 4);
        let mut v = DVector::<f64>::zeros(rows.len());
        for (r, (los, rate_obs, sv_vel, sv_pos, sv_drift)) in rows.iter().enumerate() {
            let rel = sv_vel - vel;
            let sagnac_rate = EARTH_ROTATION_RATE / SPEED_OF_LIGHT
                * (sv_vel.y * rx.x + sv_pos.y * vel.x - sv_vel.x * rx.y - sv_pos.x * vel.y);
            let model = rel.dot(los) + sagnac_rate + drift - SPEED_OF_LIGHT * sv_drift;
            h[(r, 0)] = -los.x;
            h[(r, 1)] = -los.y;
            h[(r, 2)] = -los.z;
            h[(r, 3)] = 1.0;
            v[r] = rate_obs - model;
        }
        let Some(chol) = (h.transpose() * &h).cholesky() else { return };
        let dx = chol.solve(&(h.transpose() * &v));
        vel += Vector3::new(dx[0], dx[1], dx[2]);
        drift += dx[3];
        if dx.norm() < 1e-6 {
            break;
        }
    }
    sol.velocity_ecef = Some(vel);
    sol.clock_drift_mps = Some(drift);
}

/// Solves every epoch in order, each seeded with the last good position. Failures are kept
/// per epoch so that the caller can count and report them.
pub fn solve_all(
    epochs: &[ObservationEpoch],
    store: &EphemerisStore,
    config: &SppConfig,
) -> Vec<Result<SppSolution, SppError>> {
    let mut seed = None;
    epochs
        .iter()
        .map(|e| {
            let r = solve_epoch(e, store, config, seed);
            if let Ok(s) = &r {
                seed = Some(s.position_ecef);
            }
            r
        })
        .collect()
}
