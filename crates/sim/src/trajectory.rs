//! The flight: a uniform cubic B-spline through densified, smoothed waypoints, with a heading
//! spline on the same knots and a small analytic roll/pitch sway. Position, velocity,
//! acceleration, attitude and body angular rate are exact derivatives of the same curve.
//!
//! Bounds hold by construction: the derivative of a uniform cubic B-spline is a B-spline whose
//! control points are the control-point differences over the knot interval, so (convex hull)
//! `|v| ≤ max|ΔP| / T`, `|a| ≤ max|Δ²P| / T²` and `|ψ̇| ≤ max|Δψ| / T`; the knot interval `T` is
//! chosen as the smallest that meets all three limits.

use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::SimError;
use crate::scene::Waypoint;

/// Limits of the flight.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FlightLimits {
    /// Maximum speed, m/s (default 1.2).
    pub max_speed_mps: f64,
    /// Maximum acceleration, m/s² (default 2).
    pub max_accel_mps2: f64,
    /// Maximum heading rate, rad/s (default 0.8).
    pub max_yaw_rate_rad_s: f64,
    /// Amplitude of the roll/pitch sway, rad (default 0.04, about 2.3°).
    pub sway_amplitude_rad: f64,
    /// Control-point spacing along the plan, m (default 0.4).
    pub spacing_m: f64,
}

impl Default for FlightLimits {
    fn default() -> Self {
        FlightLimits {
            max_speed_mps: 1.2,
            max_accel_mps2: 2.0,
            max_yaw_rate_rad_s: 0.8,
            sway_amplitude_rad: 0.04,
            spacing_m: 0.4,
        }
    }
}

impl FlightLimits {
    /// Positive range checks.
    pub fn validate(&self) -> Result<(), SimError> {
        let checks: [(&'static str, f64, bool, &'static str); 5] = [
            (
                "flight.max_speed_mps",
                self.max_speed_mps,
                self.max_speed_mps > 0.05 && self.max_speed_mps <= 20.0,
                "in (0.05, 20]",
            ),
            (
                "flight.max_accel_mps2",
                self.max_accel_mps2,
                self.max_accel_mps2 > 0.05 && self.max_accel_mps2 <= 20.0,
                "in (0.05, 20]",
            ),
            (
                "flight.max_yaw_rate_rad_s",
                self.max_yaw_rate_rad_s,
                self.max_yaw_rate_rad_s > 0.05 && self.max_yaw_rate_rad_s <= 10.0,
                "in (0.05, 10]",
            ),
            (
                "flight.sway_amplitude_rad",
                self.sway_amplitude_rad,
                self.sway_amplitude_rad >= 0.0 && self.sway_amplitude_rad <= 0.3,
                "in [0, 0.3]",
            ),
            ("flight.spacing_m", self.spacing_m, self.spacing_m >= 0.1 && self.spacing_m <= 2.0, "in [0.1, 2]"),
        ];
        for (field, value, ok, why) in checks {
            if !ok {
                return Err(SimError::Invalid { field, value, why });
            }
        }
        Ok(())
    }
}

/// The true state of the body at one instant (world ENU, body FLU: x forward, y left, z up).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BodyState {
    /// Seconds since the start of the flight.
    pub t_s: f64,
    /// Position of the body (IMU) origin in world, m.
    pub position: Vector3<f64>,
    /// Velocity in world, m/s.
    pub velocity: Vector3<f64>,
    /// Acceleration in world, m/s².
    pub acceleration: Vector3<f64>,
    /// `world_from_body` rotation.
    pub world_from_body: UnitQuaternion<f64>,
    /// Angular velocity of body relative to world, in body axes, rad/s.
    pub angular_velocity_body: Vector3<f64>,
    /// Roll, pitch, yaw (ZYX: R = Rz(yaw)·Ry(pitch)·Rx(roll)), rad.
    pub roll_pitch_yaw: [f64; 3],
}

/// The flight trajectory.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    ctrl: Vec<Vector3<f64>>,
    yaw_ctrl: Vec<f64>,
    knot_s: f64,
    sway_amplitude_rad: f64,
}

const SWAY_FREQ_HZ: [f64; 2] = [0.17, 0.11];
const SWAY_PHASE: [f64; 2] = [0.3, 1.9];

fn basis(u: f64) -> [f64; 4] {
    let v = 1.0 - u;
    [
        v * v * v / 6.0,
        (3.0 * u * u * u - 6.0 * u * u + 4.0) / 6.0,
        (-3.0 * u * u * u + 3.0 * u * u + 3.0 * u + 1.0) / 6.0,
        u * u * u / 6.0,
    ]
}
fn basis_d1(u: f64) -> [f64; 4] {
    let v = 1.0 - u;
    [-0.5 * v * v, 0.5 * (3.0 * u * u - 4.0 * u), 0.5 * (-3.0 * u * u + 2.0 * u + 1.0), 0.5 * u * u]
}
fn basis_d2(u: f64) -> [f64; 4] {
    [1.0 - u, 3.0 * u - 2.0, -3.0 * u + 1.0, u]
}

impl Trajectory {
    /// Builds the flight through `plan`, flown forwards then backwards as often as needed to
    /// last at least `duration_s`.
    pub fn from_plan(plan: &[Waypoint], limits: &FlightLimits, duration_s: f64) -> Result<Trajectory, SimError> {
        limits.validate()?;
        if plan.len() < 2 {
            return Err(SimError::Invalid {
                field: "flight plan",
                value: plan.len() as f64,
                why: "needs two waypoints",
            });
        }
        // Densify: points every `spacing_m` along each leg; pinned near pinned waypoints.
        let mut pts: Vec<(Vector3<f64>, bool)> = Vec::new();
        for w in plan.windows(2) {
            let (a, b) = (w[0].position, w[1].position);
            let n = ((b - a).norm() / limits.spacing_m).ceil().max(1.0) as usize;
            for i in 0..n {
                let t = i as f64 / n as f64;
                let near_a = w[0].pinned && (b - a).norm() * t < 0.6;
                let near_b = w[1].pinned && (b - a).norm() * (1.0 - t) < 0.6;
                pts.push((a + (b - a) * t, near_a || near_b || (w[0].pinned && w[1].pinned)));
            }
        }
        if let Some(last) = plan.last() {
            pts.push((last.position, true));
        }
        // Smooth the corners of free legs (Laplacian; pinned points stay).
        for _ in 0..12 {
            let prev = pts.clone();
            for i in 1..pts.len().saturating_sub(1) {
                if !pts[i].1 {
                    pts[i].0 = prev[i].0 * 0.5 + (prev[i - 1].0 + prev[i + 1].0) * 0.25;
                }
            }
        }
        let forward: Vec<Vector3<f64>> = pts.iter().map(|p| p.0).collect();
        // Heading of each control point: the direction over ±3 points (spreads turns over
        // several knots); vertical legs keep the previous heading; unwrapped.
        let heading_of = |p: &[Vector3<f64>]| -> Vec<f64> {
            let n = p.len();
            let raw: Vec<Option<f64>> = (0..n)
                .map(|i| {
                    let d = p[(i + 3).min(n - 1)] - p[i.saturating_sub(3)];
                    (d.x.hypot(d.y) > 0.05).then(|| d.y.atan2(d.x))
                })
                .collect();
            let first = raw.iter().flatten().next().copied().unwrap_or(0.0);
            let mut out = Vec::with_capacity(n);
            let mut last = first;
            for r in raw {
                let mut h = r.unwrap_or(last);
                while h - last > std::f64::consts::PI {
                    h -= std::f64::consts::TAU;
                }
                while h - last < -std::f64::consts::PI {
                    h += std::f64::consts::TAU;
                }
                out.push(h);
                last = h;
            }
            out
        };
        // Out and back until long enough: estimate with the nominal speed.
        let leg_len: f64 = forward.windows(2).map(|w| (w[1] - w[0]).norm()).sum();
        let mut ctrl = forward.clone();
        let mut reversed = false;
        let mut total_len = leg_len;
        while total_len / limits.max_speed_mps < duration_s * 1.05 + 5.0 && total_len > 0.0 {
            let mut next = forward.clone();
            if !reversed {
                next.reverse();
            }
            reversed = !reversed;
            ctrl.extend(next.into_iter().skip(1));
            total_len += leg_len;
            if ctrl.len() > 2_000_000 {
                break;
            }
        }
        // Hold the ends (triple points: zero velocity and acceleration at start and end).
        let (first, last) = match (ctrl.first().copied(), ctrl.last().copied()) {
            (Some(f), Some(l)) => (f, l),
            _ => return Err(SimError::Invalid { field: "flight plan", value: 0.0, why: "empty" }),
        };
        ctrl.splice(0..0, [first, first]);
        ctrl.extend([last, last]);
        let raw_yaw = heading_of(&ctrl);
        // Sharp turns (U-turns at the end of a leg, at a room's centre) would need a long knot
        // interval everywhere: instead hover there (repeat the point) while the heading turns
        // in steps the nominal knot interval allows.
        let pos_bound = |c: &[Vector3<f64>]| {
            let d1 = c.windows(2).map(|w| (w[1] - w[0]).norm()).fold(0.0, f64::max);
            let d2 = c.windows(3).map(|w| (w[2] - 2.0 * w[1] + w[0]).norm()).fold(0.0, f64::max);
            (d1 / limits.max_speed_mps).max((d1.max(d2) / limits.max_accel_mps2).sqrt())
        };
        let step = limits.max_yaw_rate_rad_s * pos_bound(&ctrl) * 0.95;
        let mut hovering = Vec::with_capacity(ctrl.len());
        let mut yaw_ctrl = Vec::with_capacity(ctrl.len());
        for (i, (p, y)) in ctrl.iter().zip(&raw_yaw).enumerate() {
            if let (Some(prev_p), Some(prev_y)) =
                (i.checked_sub(1).map(|j| ctrl[j]), i.checked_sub(1).map(|j| raw_yaw[j]))
            {
                let dy = y - prev_y;
                if dy.abs() > step && step > 0.0 {
                    let k = (dy.abs() / step).ceil() as usize;
                    for j in 1..k {
                        hovering.push(prev_p);
                        yaw_ctrl.push(prev_y + dy * j as f64 / k as f64);
                    }
                }
            }
            hovering.push(*p);
            yaw_ctrl.push(*y);
        }
        let ctrl = hovering;
        let max_d1 = ctrl.windows(2).map(|w| (w[1] - w[0]).norm()).fold(0.0, f64::max);
        let max_d2 = ctrl.windows(3).map(|w| (w[2] - 2.0 * w[1] + w[0]).norm()).fold(0.0, f64::max);
        let max_dyaw = yaw_ctrl.windows(2).map(|w| (w[1] - w[0]).abs()).fold(0.0, f64::max);
        let knot_s = (max_d1 / limits.max_speed_mps)
            .max((max_d2 / limits.max_accel_mps2).sqrt())
            .max(max_dyaw / limits.max_yaw_rate_rad_s)
            .max(1e-3);
        Ok(Trajectory { ctrl, yaw_ctrl, knot_s, sway_amplitude_rad: limits.sway_amplitude_rad })
    }

    /// Knot interval, s.
    pub fn knot_s(&self) -> f64 {
        self.knot_s
    }

    /// Duration of the whole spline, s.
    pub fn duration_s(&self) -> f64 {
        (self.ctrl.len().saturating_sub(3)) as f64 * self.knot_s
    }

    fn segment(&self, t_s: f64) -> (usize, f64) {
        let n_seg = self.ctrl.len().saturating_sub(3).max(1);
        let s = (t_s / self.knot_s).clamp(0.0, n_seg as f64);
        let i = (s.floor() as usize).min(n_seg - 1);
        (i, s - i as f64)
    }

    /// Position, velocity, acceleration (world) and heading with its two derivatives.
    fn spline(&self, t_s: f64) -> ([Vector3<f64>; 3], [f64; 3]) {
        let (i, u) = self.segment(t_s);
        let (b0, b1, b2) = (basis(u), basis_d1(u), basis_d2(u));
        let mut p = [Vector3::zeros(); 3];
        let mut y = [0.0; 3];
        for k in 0..4 {
            let (c, yc) = match (self.ctrl.get(i + k), self.yaw_ctrl.get(i + k)) {
                (Some(c), Some(yc)) => (*c, *yc),
                _ => continue,
            };
            p[0] += c * b0[k];
            p[1] += c * b1[k];
            p[2] += c * b2[k];
            y[0] += yc * b0[k];
            y[1] += yc * b1[k];
            y[2] += yc * b2[k];
        }
        let t = self.knot_s;
        ([p[0], p[1] / t, p[2] / (t * t)], [y[0], y[1] / t, y[2] / (t * t)])
    }

    /// The body state at `t_s` seconds (clamped to the flight).
    pub fn state(&self, t_s: f64) -> BodyState {
        let t_s = t_s.clamp(0.0, self.duration_s());
        let ([position, velocity, acceleration], [yaw, yaw_rate, _]) = self.spline(t_s);
        let a = self.sway_amplitude_rad;
        let w = SWAY_FREQ_HZ.map(|f| std::f64::consts::TAU * f);
        let roll = a * (w[0] * t_s + SWAY_PHASE[0]).sin();
        let roll_rate = a * w[0] * (w[0] * t_s + SWAY_PHASE[0]).cos();
        let pitch = a * (w[1] * t_s + SWAY_PHASE[1]).sin();
        let pitch_rate = a * w[1] * (w[1] * t_s + SWAY_PHASE[1]).cos();
        let world_from_body = UnitQuaternion::from_euler_angles(roll, pitch, yaw);
        let (sr, cr) = roll.sin_cos();
        let (sp, cp) = pitch.sin_cos();
        let angular_velocity_body = Vector3::new(
            roll_rate - yaw_rate * sp,
            pitch_rate * cr + yaw_rate * cp * sr,
            -pitch_rate * sr + yaw_rate * cp * cr,
        );
        BodyState {
            t_s,
            position,
            velocity,
            acceleration,
            world_from_body,
            angular_velocity_body,
            roll_pitch_yaw: [roll, pitch, yaw],
        }
    }

    /// Maximum speed, acceleration and heading rate sampled every `step_s` (for checks).
    pub fn sampled_maxima(&self, step_s: f64) -> (f64, f64, f64) {
        let mut m = (0.0f64, 0.0f64, 0.0f64);
        let n = (self.duration_s() / step_s).ceil() as usize;
        for k in 0..=n {
            let ([_, v, a], [_, yr, _]) = self.spline(k as f64 * step_s);
            m = (m.0.max(v.norm()), m.1.max(a.norm()), m.2.max(yr.abs()));
        }
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan() -> Vec<Waypoint> {
        let w = |x, y, z, pinned| Waypoint { position: Vector3::new(x, y, z), pinned };
        vec![w(0.0, 0.0, 1.0, true), w(5.0, 0.0, 1.0, true), w(5.0, 4.0, 1.5, false), w(9.0, 4.0, 4.0, false)]
    }

    #[test]
    fn limits_hold_and_ends_are_at_rest() {
        let limits = FlightLimits::default();
        let t = Trajectory::from_plan(&plan(), &limits, 30.0).unwrap();
        assert!(t.duration_s() >= 30.0, "{}", t.duration_s());
        let (v, a, yr) = t.sampled_maxima(0.01);
        assert!(v <= limits.max_speed_mps + 1e-9, "{v}");
        assert!(a <= limits.max_accel_mps2 + 1e-9, "{a}");
        assert!(yr <= limits.max_yaw_rate_rad_s + 1e-9, "{yr}");
        assert!(v > 0.3 * limits.max_speed_mps, "the flight must actually move: {v}");
        let s0 = t.state(0.0);
        assert!(s0.velocity.norm() < 1e-12 && s0.acceleration.norm() < 1e-12);
        assert!((s0.position - Vector3::new(0.0, 0.0, 1.0)).norm() < 1e-12);
    }

    #[test]
    fn derivatives_are_exact() {
        let t = Trajectory::from_plan(&plan(), &FlightLimits::default(), 10.0).unwrap();
        let h = 1e-5;
        let mut checked = 0;
        for k in 1..40 {
            let ts = k as f64 * 0.37;
            let (s, sp, sm) = (t.state(ts), t.state(ts + h), t.state(ts - h));
            let v_fd = (sp.position - sm.position) / (2.0 * h);
            let a_fd = (sp.velocity - sm.velocity) / (2.0 * h);
            assert!((v_fd - s.velocity).norm() < 1e-6, "v at {ts}");
            assert!((a_fd - s.acceleration).norm() < 1e-4, "a at {ts}");
            // Body rate from the attitude difference: R(t)ᵀ R(t+h) ≈ exp(ω h).
            let d = (s.world_from_body.inverse() * sp.world_from_body).scaled_axis() / h;
            let dm = (sm.world_from_body.inverse() * s.world_from_body).scaled_axis() / h;
            assert!(((d + dm) / 2.0 - s.angular_velocity_body).norm() < 1e-6, "ω at {ts}");
            checked += 1;
        }
        assert_eq!(checked, 39);
    }

    #[test]
    fn rejects_bad_plans_and_limits() {
        assert!(Trajectory::from_plan(&plan()[..1], &FlightLimits::default(), 1.0).is_err());
        let bad = FlightLimits { max_speed_mps: f64::NAN, ..FlightLimits::default() };
        assert!(Trajectory::from_plan(&plan(), &bad, 1.0).is_err());
    }
}
