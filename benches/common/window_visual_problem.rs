//! The `window_visual` problem, shared by `benches/window_visual.rs` (criterion, wall time) and
//! `crates/estimator/examples/window_visual_cpu.rs` (CPU time of the solving thread), so that both
//! time exactly the same window. Included with `#[path]`; each harness uses its own part of it.
#![allow(dead_code)]

use chiro_estimator::preintegration::{ImuBias, ImuNoise, NavState, Preintegrated};
use chiro_estimator::window::{FeatureObservation, InitialPrior, SlidingWindow, VisualConfig, WindowConfig};
use chiro_sim::imu::ImuSimulator;
use chiro_sim::{SimConfig, Simulation, body_from_camera};
use chiro_types::Stamp;
use nalgebra::{Point3, Vector2, Vector3};

pub const KEYFRAMES: usize = 10;
pub const T0_S: f64 = 6.0;
pub const DT_S: f64 = 0.3;
pub const POINTS_PER_KEYFRAME: usize = 20;
pub const IMU_RATE_HZ: f64 = 200.0;
pub const NOISE_PX: f64 = 1.0;

pub struct Problem {
    pub sim: Simulation,
    pub points: Vec<(usize, Vector3<f64>)>,
    /// Per keyframe: preintegration from the previous one (at zero bias) and observations.
    pub frames: Vec<(Option<Preintegrated>, Vec<FeatureObservation>)>,
    pub noise: ImuNoise,
}

/// Deterministic pseudo-random numbers in [0, 1) (splitmix64), no dependency.
pub struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn gauss(&mut self) -> f64 {
        let u1 = self.next().max(1e-12);
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * self.next()).cos()
    }
}

pub fn t(k: usize) -> f64 {
    T0_S + k as f64 * DT_S
}

pub fn problem() -> Problem {
    let config = SimConfig { render_images: false, duration_s: t(KEYFRAMES) + 2.0, ..SimConfig::default() };
    let sim = Simulation::new(config).expect("sim");
    let cam = *sim.camera();
    let (hw, hh) = (f64::from(cam.width) / 2.0 / cam.fx, f64::from(cam.height) / 2.0 / cam.fx);
    let mut rng = Rng(7);
    let mut points = Vec::new();
    for k in 0..KEYFRAMES {
        let w_c = sim.world_from_camera(t(k));
        for _ in 0..POINTS_PER_KEYFRAME {
            let (x, y, d) = ((rng.next() * 1.6 - 0.8) * hw, (rng.next() * 1.6 - 0.8) * hh, 2.0 + 6.0 * rng.next());
            points.push((k, (w_c * Point3::new(x * d, y * d, d)).coords));
        }
    }
    let n = sim.config().imu;
    let noise = ImuNoise {
        accel_sigma: n.accel_noise_density,
        gyro_sigma: n.gyro_noise_density,
        integration_sigma: 0.0,
        accel_bias_sigma: n.accel_bias_random_walk,
        gyro_bias_sigma: n.gyro_bias_random_walk,
    };
    let mut imu = ImuSimulator::new(n, IMU_RATE_HZ, false, 7);
    let mut frames = Vec::new();
    for k in 0..KEYFRAMES {
        let pim = (k > 0).then(|| {
            let mut pim = Preintegrated::new(noise, ImuBias::default());
            let steps = (DT_S * IMU_RATE_HZ).round() as usize;
            for s in 0..steps {
                let ts = t(k - 1) + s as f64 / IMU_RATE_HZ;
                let (sample, _) = imu.sample(Stamp::from_nanos((ts * 1e9) as i64), &sim.trajectory().state(ts));
                pim.integrate(&sample.accel.0, &sample.gyro.0, 1.0 / IMU_RATE_HZ).expect("sample");
            }
            pim
        });
        let c_w = sim.world_from_camera(t(k)).inverse();
        let mut obs = Vec::new();
        for (id, (born, p)) in points.iter().enumerate() {
            let pc = c_w * Point3::from(*p);
            if *born > k || pc.z < 0.3 || (pc.x / pc.z).abs() > hw || (pc.y / pc.z).abs() > hh {
                continue;
            }
            let noise = Vector2::new(rng.gauss(), rng.gauss()) * (NOISE_PX / cam.fx);
            obs.push(FeatureObservation::new(id as u64, Vector2::new(pc.x / pc.z, pc.y / pc.z) + noise));
        }
        frames.push((pim, obs));
    }
    Problem { sim, points, frames, noise }
}

/// The window over the first `upto` keyframes, each solved as it came, with its landmarks in
/// the problem.
pub fn window(p: &Problem, upto: usize, solve_each: bool) -> SlidingWindow {
    let s = p.sim.trajectory().state(t(0));
    let prior = InitialPrior {
        stamp_s: t(0),
        nav: NavState { rotation: s.world_from_body.to_rotation_matrix(), velocity: s.velocity, position: s.position },
        nav_sigmas: [0.01, 0.01, 0.01, 0.05, 0.05, 0.05, 0.01, 0.01, 0.01],
        bias: ImuBias::default(),
        bias_sigmas: [0.1, 0.1, 0.1, 0.01, 0.01, 0.01],
        yaw_rad: 0.0,
        yaw_sigma: 1.0,
    };
    let config = WindowConfig { max_keyframes: KEYFRAMES, imu_noise: p.noise, ..WindowConfig::default() };
    let mut w = SlidingWindow::new(config, &prior).expect("window");
    let vc = VisualConfig { focal_length_px: p.sim.camera().fx, ..VisualConfig::default() };
    w.enable_vision(vc, &body_from_camera()).expect("vision");
    for (k, (pim, obs)) in p.frames.iter().enumerate().take(upto) {
        let i = match pim {
            Some(pim) => w.add_keyframe(t(k), pim.clone(), None).expect("keyframe"),
            None => 0,
        };
        w.add_features(i, obs).expect("features");
        if solve_each {
            w.solve().expect("solve");
        }
    }
    w
}
