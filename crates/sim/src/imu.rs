//! IMU from the trajectory's exact derivatives: specific force `f = Rᵀ(a − g)` with
//! `g = (0, 0, −9.80665)` m/s² in ENU, angular rate `ω` in body axes; plus white noise and
//! bias random walks (the continuous-time model of Kalibr / VINS, discretised at the rate).

use chiro_types::imu::STANDARD_GRAVITY;
use chiro_types::{Accel, Gyro, ImuSample, Stamp};
use nalgebra::Vector3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::SimError;
use crate::trajectory::BodyState;

/// IMU noise, continuous-time densities (the discrete standard deviations at rate `f` are
/// `density · √f` for white noise and `walk / √f` per step for the bias random walks).
/// Defaults: a consumer MEMS IMU (BMI088 / ICM-42688 class).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImuNoise {
    /// Gyro white noise, rad/s/√Hz (default 1.7e-4, 0.01 °/s/√Hz).
    pub gyro_noise_density: f64,
    /// Accelerometer white noise, m/s²/√Hz (default 2.0e-3, 200 µg/√Hz).
    pub accel_noise_density: f64,
    /// Gyro bias random walk, rad/s²/√Hz (default 2.0e-5).
    pub gyro_bias_random_walk: f64,
    /// Accelerometer bias random walk, m/s³/√Hz (default 3.0e-3).
    pub accel_bias_random_walk: f64,
    /// Standard deviation of the initial gyro bias per axis, rad/s (default 0.003).
    pub gyro_bias_initial_std_rad_s: f64,
    /// Standard deviation of the initial accelerometer bias per axis, m/s² (default 0.05).
    pub accel_bias_initial_std_mps2: f64,
}

impl Default for ImuNoise {
    fn default() -> Self {
        ImuNoise {
            gyro_noise_density: 1.7e-4,
            accel_noise_density: 2.0e-3,
            gyro_bias_random_walk: 2.0e-5,
            accel_bias_random_walk: 3.0e-3,
            gyro_bias_initial_std_rad_s: 0.003,
            accel_bias_initial_std_mps2: 0.05,
        }
    }
}

impl ImuNoise {
    /// Range checks (non-negative and finite; NaN fails).
    pub fn validate(&self) -> Result<(), SimError> {
        let fields = [
            ("imu.gyro_noise_density", self.gyro_noise_density),
            ("imu.accel_noise_density", self.accel_noise_density),
            ("imu.gyro_bias_random_walk", self.gyro_bias_random_walk),
            ("imu.accel_bias_random_walk", self.accel_bias_random_walk),
            ("imu.gyro_bias_initial_std_rad_s", self.gyro_bias_initial_std_rad_s),
            ("imu.accel_bias_initial_std_mps2", self.accel_bias_initial_std_mps2),
        ];
        for (field, value) in fields {
            if !(0.0..10.0).contains(&value) {
                return Err(SimError::Invalid { field, value, why: "in [0, 10)" });
            }
        }
        Ok(())
    }
}

/// Gravity in the world (ENU) frame, m/s².
pub fn gravity_world() -> Vector3<f64> {
    Vector3::new(0.0, 0.0, -STANDARD_GRAVITY)
}

/// The true biases behind one IMU sample.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ImuBiases {
    /// Gyro bias, rad/s.
    pub gyro: Vector3<f64>,
    /// Accelerometer bias, m/s².
    pub accel: Vector3<f64>,
}

/// A standard normal draw (Box–Muller on two uniforms from the stream).
pub(crate) fn normal(rng: &mut ChaCha8Rng) -> f64 {
    use rand::Rng;
    let u1: f64 = rng.random::<f64>().max(1e-300);
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

fn normal3(rng: &mut ChaCha8Rng) -> Vector3<f64> {
    Vector3::new(normal(rng), normal(rng), normal(rng))
}

/// Makes IMU samples along a trajectory, one after the other (the noise is a sequential
/// random stream, so samples must be requested in time order).
#[derive(Debug, Clone)]
pub struct ImuSimulator {
    noise: ImuNoise,
    rate_hz: f64,
    noise_free: bool,
    rng: ChaCha8Rng,
    biases: ImuBiases,
}

impl ImuSimulator {
    /// A simulator for `rate_hz`; `noise_free` gives exact readings with zero biases.
    pub fn new(noise: ImuNoise, rate_hz: f64, noise_free: bool, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x1A0_1A0);
        let biases = if noise_free {
            ImuBiases { gyro: Vector3::zeros(), accel: Vector3::zeros() }
        } else {
            ImuBiases {
                gyro: normal3(&mut rng) * noise.gyro_bias_initial_std_rad_s,
                accel: normal3(&mut rng) * noise.accel_bias_initial_std_mps2,
            }
        };
        ImuSimulator { noise, rate_hz, noise_free, rng, biases }
    }

    /// The current biases (those of the next sample).
    pub fn biases(&self) -> ImuBiases {
        self.biases
    }

    /// The exact (noise- and bias-free) reading of a state.
    pub fn ideal(state: &BodyState) -> (Gyro, Accel) {
        let f = state.world_from_body.inverse() * (state.acceleration - gravity_world());
        (Gyro(state.angular_velocity_body), Accel(f))
    }

    /// The next sample at `stamp` for `state`, and the biases it contains.
    pub fn sample(&mut self, stamp: Stamp, state: &BodyState) -> (ImuSample, ImuBiases) {
        let (gyro, accel) = Self::ideal(state);
        let biases = self.biases;
        if self.noise_free {
            return (ImuSample { stamp, gyro, accel }, biases);
        }
        let sqrt_rate = self.rate_hz.sqrt();
        let n = &self.noise;
        let g = gyro.0 + biases.gyro + normal3(&mut self.rng) * (n.gyro_noise_density * sqrt_rate);
        let a = accel.0 + biases.accel + normal3(&mut self.rng) * (n.accel_noise_density * sqrt_rate);
        self.biases.gyro += normal3(&mut self.rng) * (n.gyro_bias_random_walk / sqrt_rate);
        self.biases.accel += normal3(&mut self.rng) * (n.accel_bias_random_walk / sqrt_rate);
        (ImuSample { stamp, gyro: Gyro(g), accel: Accel(a) }, biases)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::Waypoint;
    use crate::trajectory::{FlightLimits, Trajectory};
    use nalgebra::UnitQuaternion;

    fn trajectory() -> Trajectory {
        let w = |x, y, z, pinned| Waypoint { position: Vector3::new(x, y, z), pinned };
        let plan = vec![
            w(0.0, 0.0, 1.0, true),
            w(6.0, 0.0, 1.0, false),
            w(6.0, 5.0, 2.0, false),
            w(1.0, 6.0, 4.0, false),
            w(-3.0, 2.0, 1.0, false),
        ];
        Trajectory::from_plan(&plan, &FlightLimits::default(), 20.0).unwrap()
    }

    /// Strapdown integration of the noise-free IMU (rotation by the midpoint rate, velocity and
    /// position by the trapezoid rule) reproduces the true trajectory.
    #[test]
    fn noise_free_imu_integrates_to_the_trajectory() {
        let traj = trajectory();
        let rate = 400.0;
        let dt = 1.0 / rate;
        let mut sim = ImuSimulator::new(ImuNoise::default(), rate, true, 1);
        let s0 = traj.state(0.0);
        let (mut r, mut v, mut p) = (s0.world_from_body, s0.velocity, s0.position);
        let n = (20.0 * rate) as usize;
        let mut prev = sim.sample(Stamp::ZERO, &s0).0;
        let mut worst = (0.0f64, 0.0f64);
        for k in 1..=n {
            let s = traj.state(k as f64 * dt);
            let (cur, b) = sim.sample(Stamp::from_secs_f64(k as f64 * dt), &s);
            assert_eq!(b.gyro, Vector3::zeros());
            let w_mid = (prev.gyro.0 + cur.gyro.0) * 0.5;
            let r_next = r * UnitQuaternion::from_scaled_axis(w_mid * dt);
            let a0 = r * prev.accel.0 + gravity_world();
            let a1 = r_next * cur.accel.0 + gravity_world();
            p += v * dt + (a0 * 2.0 + a1) * (dt * dt / 6.0);
            v += (a0 + a1) * (dt * 0.5);
            r = r_next;
            prev = cur;
            worst.0 = worst.0.max((p - s.position).norm());
            worst.1 = worst.1.max(r.angle_to(&s.world_from_body));
        }
        assert!(worst.0 < 0.02, "position drift {} m", worst.0);
        assert!(worst.1 < 1e-4, "attitude drift {} rad", worst.1);
    }

    #[test]
    fn noise_has_the_documented_level() {
        let traj = trajectory();
        let rate = 200.0;
        let noise = ImuNoise { gyro_bias_random_walk: 0.0, accel_bias_random_walk: 0.0, ..ImuNoise::default() };
        let mut sim = ImuSimulator::new(noise, rate, false, 5);
        let n = 4000;
        let mut sq = (0.0, 0.0);
        for k in 0..n {
            let s = traj.state(k as f64 / rate);
            let (m, b) = sim.sample(Stamp::from_secs_f64(k as f64 / rate), &s);
            let (g, a) = ImuSimulator::ideal(&s);
            sq.0 += (m.gyro.0 - g.0 - b.gyro).norm_squared();
            sq.1 += (m.accel.0 - a.0 - b.accel).norm_squared();
        }
        let gyro_std = (sq.0 / (3.0 * n as f64)).sqrt();
        let accel_std = (sq.1 / (3.0 * n as f64)).sqrt();
        let expect_g = noise.gyro_noise_density * rate.sqrt();
        let expect_a = noise.accel_noise_density * rate.sqrt();
        assert!((gyro_std / expect_g - 1.0).abs() < 0.05, "{gyro_std} vs {expect_g}");
        assert!((accel_std / expect_a - 1.0).abs() < 0.05, "{accel_std} vs {expect_a}");
        // At rest on the ground the accelerometer reads +g up.
        let rest = traj.state(0.0);
        let (_, a) = ImuSimulator::ideal(&rest);
        assert!((a.0.norm() - STANDARD_GRAVITY).abs() < 1e-9);
        assert!(ImuNoise { gyro_noise_density: f64::NAN, ..ImuNoise::default() }.validate().is_err());
    }
}
