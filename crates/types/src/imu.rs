//! IMU samples. Angular rate and specific force are distinct newtypes so that a gyro reading
//! cannot be passed where an accelerometer reading is expected.

use nalgebra::Vector3;

use crate::Stamp;

/// Standard gravity in m/s² (the unit "g" of many IMU logs).
pub const STANDARD_GRAVITY: f64 = 9.806_65;

/// Angular rate in the body frame, rad/s.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(transparent)]
pub struct Gyro(pub Vector3<f64>);

/// Specific force (acceleration minus gravity, as an accelerometer measures it) in the body
/// frame, m/s².
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(transparent)]
pub struct Accel(pub Vector3<f64>);

impl Gyro {
    /// From degrees per second.
    pub fn from_deg_per_s(x: f64, y: f64, z: f64) -> Self {
        Gyro(Vector3::new(x, y, z) * std::f64::consts::PI / 180.0)
    }
    /// In degrees per second.
    pub fn to_deg_per_s(&self) -> Vector3<f64> {
        self.0 * 180.0 / std::f64::consts::PI
    }
}

impl Accel {
    /// From multiples of standard gravity.
    pub fn from_g(x: f64, y: f64, z: f64) -> Self {
        Accel(Vector3::new(x, y, z) * STANDARD_GRAVITY)
    }
    /// In multiples of standard gravity.
    pub fn to_g(&self) -> Vector3<f64> {
        self.0 / STANDARD_GRAVITY
    }
}

/// One IMU sample.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ImuSample {
    /// Sample time.
    pub stamp: Stamp,
    /// Angular rate.
    pub gyro: Gyro,
    /// Specific force.
    pub accel: Accel,
}

impl ImuSample {
    /// `true` when every component is finite. Samples that are not must be dropped (and
    /// counted) before they reach an integrator.
    pub fn is_finite(&self) -> bool {
        self.gyro.0.iter().chain(self.accel.0.iter()).all(|v| v.is_finite())
    }

    /// Linear interpolation of the readings between two samples at `stamp` (clamped to the
    /// segment), as used to split a sample at a keyframe boundary.
    pub fn interpolate(a: &ImuSample, b: &ImuSample, stamp: Stamp) -> ImuSample {
        let span = b.stamp.secs_since(a.stamp);
        let s = if span > 0.0 { (stamp.secs_since(a.stamp) / span).clamp(0.0, 1.0) } else { 0.0 };
        ImuSample { stamp, gyro: Gyro(a.gyro.0.lerp(&b.gyro.0, s)), accel: Accel(a.accel.0.lerp(&b.accel.0, s)) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn unit_conversions() {
        let g = Gyro::from_deg_per_s(180.0, -90.0, 0.0);
        assert_relative_eq!(g.0, Vector3::new(std::f64::consts::PI, -std::f64::consts::FRAC_PI_2, 0.0));
        assert_relative_eq!(g.to_deg_per_s(), Vector3::new(180.0, -90.0, 0.0), epsilon = 1e-12);
        let a = Accel::from_g(0.0, 0.0, -1.0);
        assert_relative_eq!(a.0.z, -9.80665);
        assert_relative_eq!(a.to_g(), Vector3::new(0.0, 0.0, -1.0));
    }

    #[test]
    fn finiteness_and_interpolation() {
        let a = ImuSample {
            stamp: Stamp::from_nanos(0),
            gyro: Gyro(Vector3::zeros()),
            accel: Accel(Vector3::new(0.0, 0.0, 9.0)),
        };
        let b = ImuSample {
            stamp: Stamp::from_nanos(10_000_000),
            gyro: Gyro(Vector3::new(1.0, 0.0, 0.0)),
            accel: Accel(Vector3::new(0.0, 0.0, 11.0)),
        };
        let m = ImuSample::interpolate(&a, &b, Stamp::from_nanos(2_500_000));
        assert_relative_eq!(m.gyro.0.x, 0.25);
        assert_relative_eq!(m.accel.0.z, 9.5);
        let clamped = ImuSample::interpolate(&a, &b, Stamp::from_nanos(20_000_000));
        assert_relative_eq!(clamped.accel.0.z, 11.0);
        assert!(a.is_finite());
        let nan = ImuSample { accel: Accel(Vector3::new(f64::NAN, 0.0, 0.0)), ..a };
        assert!(!nan.is_finite());
        let inf = ImuSample { gyro: Gyro(Vector3::new(0.0, f64::INFINITY, 0.0)), ..a };
        assert!(!inf.is_finite());
    }
}
