//! GNSS–VI alignment: the yaw ψ and the ENU anchor that take a VIO trajectory (gravity-aligned
//! odometry frame, z up, yaw and origin arbitrary) into the world ENU frame of the GNSS fixes.
//!
//! With gravity known, odometry and world differ by a rotation about z and a translation (4
//! degrees of freedom): `p_world = Rz(ψ)·p_odom + t`. Given pairs of VIO positions and SPP
//! positions at the same times (and optionally VIO velocities and Doppler velocities), the
//! weighted least-squares ψ is closed-form (the 2-D Procrustes problem on the horizontal
//! components, the velocity pairs adding to the same sums without centring), and `t` follows
//! from the weighted centroids.
//!
//! [`GnssViAligner`] keeps the pairs of a run: it fits once enough horizontal motion has been
//! seen, refits with every new pair while satellites are there (rejecting fixes that disagree
//! with the current fit by more than a gate), and keeps the last fit when they are gone (indoors),
//! so the world trajectory does not jump at the door: VIO carries it.
//!
//! ```
//! use chiro_estimator::vio::gnss_align::{GnssAlignConfig, GnssViAligner};
//! use nalgebra::{Rotation3, Vector3};
//! let (psi, t) = (0.7, Vector3::new(10.0, -4.0, 2.0));
//! let r = Rotation3::from_axis_angle(&Vector3::z_axis(), psi);
//! let mut a = GnssViAligner::new(GnssAlignConfig::default()).unwrap();
//! for k in 0..10 {
//!     let odom = Vector3::new(k as f64, (k as f64 * 0.5).sin() * 3.0, 0.1 * k as f64);
//!     a.push_position(odom, r * odom + t, 1.0).unwrap();
//! }
//! let fit = a.alignment().unwrap();
//! assert!((fit.yaw_rad - psi).abs() < 1e-9 && (fit.translation_m - t).norm() < 1e-9);
//! ```

use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// Settings of [`GnssViAligner`].
#[derive(Debug, Clone, PartialEq)]
pub struct GnssAlignConfig {
    /// Position pairs before the first fit (5).
    pub min_pairs: usize,
    /// RMS horizontal distance of the VIO positions from their centroid before the first fit,
    /// m (3): below it ψ is poorly observed from positions alone.
    pub min_horizontal_spread_m: f64,
    /// Once fitted, a fix farther than this many sigmas from the fit's prediction is rejected
    /// (5).
    pub gate_sigmas: f64,
    /// A Doppler velocity pair weighs as a position pair times `(σ_p/σ_v)²`·this (1).
    pub velocity_weight: f64,
}

impl Default for GnssAlignConfig {
    fn default() -> Self {
        GnssAlignConfig { min_pairs: 5, min_horizontal_spread_m: 3.0, gate_sigmas: 5.0, velocity_weight: 1.0 }
    }
}

impl GnssAlignConfig {
    /// Checks ranges (NaN fails).
    pub fn validate(&self) -> Result<(), String> {
        if self.min_pairs < 2 {
            return Err(format!("min_pairs {} must be at least 2", self.min_pairs));
        }
        for (name, v) in [("gate_sigmas", self.gate_sigmas), ("min_horizontal_spread_m", self.min_horizontal_spread_m)]
        {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{name} {v} must be positive"));
            }
        }
        if !(self.velocity_weight.is_finite() && self.velocity_weight >= 0.0) {
            return Err(format!("velocity_weight {} must be non-negative", self.velocity_weight));
        }
        Ok(())
    }
}

/// A fitted `world_from_odom` (rotation about z by ψ, then translation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GnssViAlignment {
    /// ψ, rad.
    pub yaw_rad: f64,
    /// `t`, m.
    pub translation_m: Vector3<f64>,
    /// First-order σ of ψ from the position sigmas and the spread, rad.
    pub yaw_sigma_rad: f64,
    /// RMS of the position residuals after the fit, m.
    pub rms_m: f64,
    /// Position and velocity pairs used.
    pub positions: usize,
    /// Velocity pairs used.
    pub velocities: usize,
}

impl GnssViAlignment {
    /// `world_from_odom`.
    pub fn world_from_odom(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::from(self.translation_m),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw_rad),
        )
    }
    /// A VIO position in the world frame.
    pub fn to_world(&self, p_odom: &Vector3<f64>) -> Vector3<f64> {
        rz(self.yaw_rad) * p_odom + self.translation_m
    }
}

/// Why a pair or a fit was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GnssAlignError {
    /// A non-finite value or a non-positive sigma.
    #[error("GNSS-VI alignment: invalid {what} (pair {index})")]
    Invalid {
        /// Which input.
        what: &'static str,
        /// Index of the pair in the aligner.
        index: usize,
    },
    /// Too few pairs or too little horizontal motion for ψ.
    #[error(
        "GNSS-VI alignment: {pairs} pairs with {spread_m:.2} m horizontal spread (need {min_pairs} and {min_spread_m} m)"
    )]
    NotObservable {
        /// Pairs held.
        pairs: usize,
        /// Their horizontal spread, m.
        spread_m: f64,
        /// Needed pairs.
        min_pairs: usize,
        /// Needed spread, m.
        min_spread_m: f64,
    },
}

fn rz(yaw: f64) -> Rotation3<f64> {
    Rotation3::from_axis_angle(&Vector3::z_axis(), yaw)
}

/// One weighted pair (odometry, world) of positions or velocities.
#[derive(Debug, Clone, Copy)]
struct Pair {
    odom: Vector3<f64>,
    world: Vector3<f64>,
    weight: f64,
}

/// Weighted 4-DOF fit of `world ≈ Rz(ψ)·odom + t` to `positions`, with `velocities` adding to
/// ψ only (`world ≈ Rz(ψ)·odom`). Returns `None` when ψ is unobservable (no spread and no
/// velocity).
fn fit(positions: &[Pair], velocities: &[Pair]) -> Option<GnssViAlignment> {
    let wsum: f64 = positions.iter().map(|p| p.weight).sum();
    if wsum.is_nan() || wsum <= 0.0 {
        return None;
    }
    let mo = positions.iter().map(|p| p.odom * p.weight).sum::<Vector3<f64>>() / wsum;
    let mw = positions.iter().map(|p| p.world * p.weight).sum::<Vector3<f64>>() / wsum;
    // Σ w (a·b) and Σ w (a×b)_z on the horizontal components: ψ = atan2(cross, dot).
    let (mut dot, mut cross, mut spread2) = (0.0, 0.0, 0.0);
    let mut add = |a: Vector3<f64>, b: Vector3<f64>, w: f64| {
        dot += w * (a.x * b.x + a.y * b.y);
        cross += w * (a.x * b.y - a.y * b.x);
        spread2 += w * (a.x * a.x + a.y * a.y);
    };
    for p in positions {
        add(p.odom - mo, p.world - mw, p.weight);
    }
    for v in velocities {
        add(v.odom, v.world, v.weight);
    }
    if spread2.is_nan() || spread2 <= 0.0 || (dot == 0.0 && cross == 0.0) {
        return None;
    }
    let yaw = cross.atan2(dot);
    let r = rz(yaw);
    let t = mw - r * mo;
    let n = positions.len() as f64;
    let rms = (positions.iter().map(|p| (r * p.odom + t - p.world).norm_squared()).sum::<f64>() / n).sqrt();
    // Weights are 1/σ²: the yaw information is Σ w |a_h|².
    Some(GnssViAlignment {
        yaw_rad: yaw,
        translation_m: t,
        yaw_sigma_rad: 1.0 / spread2.sqrt(),
        rms_m: rms,
        positions: positions.len(),
        velocities: velocities.len(),
    })
}

/// The pairs of a run and the current fit. See the [module documentation](self).
#[derive(Debug, Clone)]
pub struct GnssViAligner {
    cfg: GnssAlignConfig,
    positions: Vec<Pair>,
    velocities: Vec<Pair>,
    fit: Option<GnssViAlignment>,
    rejected: usize,
}

impl GnssViAligner {
    /// An empty aligner.
    pub fn new(cfg: GnssAlignConfig) -> Result<Self, String> {
        cfg.validate()?;
        Ok(GnssViAligner { cfg, positions: Vec::new(), velocities: Vec::new(), fit: None, rejected: 0 })
    }

    /// The current fit.
    pub fn alignment(&self) -> Option<&GnssViAlignment> {
        self.fit.as_ref()
    }

    /// Fixes rejected by the gate.
    pub fn rejected(&self) -> usize {
        self.rejected
    }

    /// The horizontal spread of the VIO positions held, m (RMS distance from their centroid).
    pub fn horizontal_spread_m(&self) -> f64 {
        let n = self.positions.len();
        if n == 0 {
            return 0.0;
        }
        let m = self.positions.iter().map(|p| p.odom).sum::<Vector3<f64>>() / n as f64;
        (self.positions.iter().map(|p| (p.odom - m).xy().norm_squared()).sum::<f64>() / n as f64).sqrt()
    }

    /// A VIO position (odometry frame) and a GNSS position (world ENU, σ per axis `sigma_m`) at
    /// the same time. Returns whether it was used (`false`: rejected by the gate) and refits.
    pub fn push_position(
        &mut self,
        odom: Vector3<f64>,
        world: Vector3<f64>,
        sigma_m: f64,
    ) -> Result<bool, GnssAlignError> {
        self.push_with_velocity(odom, world, sigma_m, None)
    }

    /// As [`Self::push_position`], with a VIO velocity and a Doppler velocity (σ per axis
    /// `sigma_mps`) at that time: they constrain ψ too (and alone where positions barely move).
    pub fn push_with_velocity(
        &mut self,
        odom: Vector3<f64>,
        world: Vector3<f64>,
        sigma_m: f64,
        velocity: Option<(Vector3<f64>, Vector3<f64>, f64)>,
    ) -> Result<bool, GnssAlignError> {
        let index = self.positions.len();
        let finite = |v: &Vector3<f64>| v.iter().all(|x| x.is_finite());
        if !(finite(&odom) && finite(&world) && sigma_m.is_finite() && sigma_m > 0.0) {
            return Err(GnssAlignError::Invalid { what: "position pair", index });
        }
        if let Some((vo, vw, s)) = &velocity
            && !(finite(vo) && finite(vw) && s.is_finite() && *s > 0.0)
        {
            return Err(GnssAlignError::Invalid { what: "velocity pair", index });
        }
        if let Some(f) = &self.fit
            && (f.to_world(&odom) - world).norm() > self.cfg.gate_sigmas * sigma_m * 3f64.sqrt()
        {
            self.rejected += 1;
            return Ok(false);
        }
        self.positions.push(Pair { odom, world, weight: 1.0 / (sigma_m * sigma_m) });
        if let Some((vo, vw, s)) = velocity
            && self.cfg.velocity_weight > 0.0
        {
            self.velocities.push(Pair { odom: vo, world: vw, weight: self.cfg.velocity_weight / (s * s) });
        }
        if self.fit.is_some() || self.observable().is_ok() {
            self.fit = fit(&self.positions, &self.velocities).or(self.fit);
        }
        Ok(true)
    }

    /// Whether the pairs held are enough for a first fit.
    pub fn observable(&self) -> Result<(), GnssAlignError> {
        let spread_m = self.horizontal_spread_m();
        if self.positions.len() < self.cfg.min_pairs || spread_m < self.cfg.min_horizontal_spread_m {
            return Err(GnssAlignError::NotObservable {
                pairs: self.positions.len(),
                spread_m,
                min_pairs: self.cfg.min_pairs,
                min_spread_m: self.cfg.min_horizontal_spread_m,
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_fit_velocities_and_bad_input() {
        let (psi, t) = (-2.5, Vector3::new(-3.0, 7.0, 0.5));
        let r = rz(psi);
        let mut a = GnssViAligner::new(GnssAlignConfig::default()).unwrap();
        // A straight line along x: positions fix ψ; a point off the line does too.
        for k in 0..3 {
            let o = Vector3::new(2.0 * k as f64, 0.0, 0.0);
            assert!(a.push_position(o, r * o + t, 1.0).unwrap());
            assert!(a.alignment().is_none(), "too few pairs");
        }
        assert!(matches!(a.observable(), Err(GnssAlignError::NotObservable { pairs: 3, .. })));
        for k in 3..6 {
            let o = Vector3::new(2.0 * k as f64, 0.3 * k as f64, 0.0);
            a.push_position(o, r * o + t, 1.0).unwrap();
        }
        let f = *a.alignment().unwrap();
        assert!((f.yaw_rad - psi).abs() < 1e-12 && (f.translation_m - t).norm() < 1e-12 && f.rms_m < 1e-12);
        // A fix 100 m off is gated out; the fit stays.
        let o = Vector3::new(12.0, 2.0, 0.0);
        assert!(!a.push_position(o, r * o + t + Vector3::new(100.0, 0.0, 0.0), 1.0).unwrap());
        assert_eq!(a.rejected(), 1);
        assert_eq!(a.alignment(), Some(&f));
        // Velocities alone (hovering in place, moving velocity vectors) give ψ.
        let mut b =
            GnssViAligner::new(GnssAlignConfig { min_horizontal_spread_m: 1e-9, ..Default::default() }).unwrap();
        for k in 0..5 {
            let v = Vector3::new((k as f64).cos(), (k as f64).sin(), 0.0);
            b.push_with_velocity(Vector3::zeros(), t, 1.0, Some((v, r * v, 0.1))).unwrap();
        }
        assert!(b.alignment().is_none(), "no position spread");
        let p = fit(&b.positions, &b.velocities).unwrap();
        assert!((p.yaw_rad - psi).abs() < 1e-12, "{}", p.yaw_rad);
        // Bad input.
        assert!(matches!(
            a.push_position(Vector3::new(f64::NAN, 0.0, 0.0), t, 1.0),
            Err(GnssAlignError::Invalid { what: "position pair", .. })
        ));
        assert!(a.push_position(Vector3::zeros(), t, 0.0).is_err());
        assert!(a.push_with_velocity(Vector3::zeros(), t, 1.0, Some((Vector3::zeros(), t, f64::NAN))).is_err());
        assert!(GnssAlignConfig { min_pairs: 1, ..Default::default() }.validate().is_err());
        assert!(GnssAlignConfig { gate_sigmas: f64::NAN, ..Default::default() }.validate().is_err());
    }
}
