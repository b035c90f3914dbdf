//! Camera models: pinhole intrinsics with optional lens distortion, in the optical frame
//! (x right, y down, z forward).

use nalgebra::{Point2, Point3, Vector3};

/// Lens distortion.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(tag = "model", rename_all = "snake_case")]
pub enum Distortion {
    /// An ideal pinhole.
    #[default]
    None,
    /// Brown–Conrady radial-tangential (OpenCV / ROS `plumb_bob`: k1, k2, p1, p2, k3).
    RadTan {
        /// Radial coefficients.
        k1: f64,
        /// Radial coefficients.
        k2: f64,
        /// Tangential coefficients.
        p1: f64,
        /// Tangential coefficients.
        p2: f64,
        /// Radial coefficients.
        k3: f64,
    },
    /// Kannala–Brandt equidistant fisheye (OpenCV fisheye / ROS `equidistant`: k1..k4).
    Equidistant {
        /// Coefficients of θ³, θ⁵, θ⁷, θ⁹.
        k: [f64; 4],
    },
}

impl Distortion {
    /// From a ROS `CameraInfo` distortion model name and coefficient list. `None` for an
    /// unknown model or too few coefficients.
    pub fn from_ros(model: &str, d: &[f64]) -> Option<Self> {
        if d.iter().all(|v| *v == 0.0) {
            return Some(Distortion::None);
        }
        match model {
            "plumb_bob" | "rational_polynomial" if d.len() >= 4 => Some(Distortion::RadTan {
                k1: d[0],
                k2: d[1],
                p1: d[2],
                p2: d[3],
                k3: d.get(4).copied().unwrap_or(0.0),
            }),
            "equidistant" | "fisheye" if d.len() >= 4 => Some(Distortion::Equidistant { k: [d[0], d[1], d[2], d[3]] }),
            "" | "none" => Some(Distortion::None),
            _ => None,
        }
    }

    /// Distorts a normalised image point (x/z, y/z).
    pub fn distort(&self, p: Point2<f64>) -> Point2<f64> {
        match *self {
            Distortion::None => p,
            Distortion::RadTan { k1, k2, p1, p2, k3 } => {
                let (x, y) = (p.x, p.y);
                let r2 = x * x + y * y;
                let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
                Point2::new(
                    x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
                    y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
                )
            }
            Distortion::Equidistant { k } => {
                let r = p.coords.norm();
                if r < 1e-12 {
                    return p;
                }
                let theta = r.atan();
                let t2 = theta * theta;
                let theta_d = theta * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))));
                Point2::from(p.coords * (theta_d / r))
            }
        }
    }

    /// Inverts [`Distortion::distort`] by fixed-point/Newton iteration; `None` when it does not
    /// converge to 1e-10 within 20 iterations (a point outside the model's valid field).
    pub fn undistort(&self, distorted: Point2<f64>) -> Option<Point2<f64>> {
        if matches!(self, Distortion::None) {
            return Some(distorted);
        }
        let mut p = distorted;
        for _ in 0..20 {
            // Newton step with a numerical 2×2 Jacobian of `distort`.
            let f = self.distort(p) - distorted;
            if f.norm() < 1e-10 {
                return Some(p);
            }
            let h = 1e-7;
            let jx = (self.distort(Point2::new(p.x + h, p.y)) - self.distort(p)) / h;
            let jy = (self.distort(Point2::new(p.x, p.y + h)) - self.distort(p)) / h;
            let j = nalgebra::Matrix2::from_columns(&[jx, jy]);
            let step = j.try_inverse()? * f;
            p -= step;
        }
        (self.distort(p) - distorted).norm().lt(&1e-10).then_some(p)
    }
}

/// A pinhole camera of a given image size with optional distortion.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PinholeCamera {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Focal length in pixels along x.
    pub fx: f64,
    /// Focal length in pixels along y.
    pub fy: f64,
    /// Principal point x in pixels (pixel centres at integer + 0.5 is not assumed: OpenCV
    /// convention, the centre of the top-left pixel is (0, 0)).
    pub cx: f64,
    /// Principal point y in pixels.
    pub cy: f64,
    /// Lens distortion.
    #[serde(default)]
    pub distortion: Distortion,
}

/// Why camera parameters are unusable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CameraError {
    /// A parameter is zero, negative or not finite.
    #[error("camera parameter `{name}` = {value} is invalid (must be finite and positive)")]
    Invalid {
        /// Parameter name.
        name: &'static str,
        /// Its value.
        value: f64,
    },
    /// The ROS intrinsic matrix K does not have 9 entries or has a non-pinhole layout.
    #[error("camera matrix K is not a pinhole matrix: {0}")]
    BadK(String),
}

impl PinholeCamera {
    /// An undistorted pinhole camera, validated.
    pub fn new(width: u32, height: u32, fx: f64, fy: f64, cx: f64, cy: f64) -> Result<Self, CameraError> {
        let cam = PinholeCamera { width, height, fx, fy, cx, cy, distortion: Distortion::None };
        cam.validate()?;
        Ok(cam)
    }

    /// Checks that every parameter is finite and in range (positive checks, so NaN fails).
    pub fn validate(&self) -> Result<(), CameraError> {
        let checks =
            [("width", f64::from(self.width)), ("height", f64::from(self.height)), ("fx", self.fx), ("fy", self.fy)];
        for (name, value) in checks {
            if !(value > 0.0 && value.is_finite()) {
                return Err(CameraError::Invalid { name, value });
            }
        }
        for (name, value) in [("cx", self.cx), ("cy", self.cy)] {
            if !value.is_finite() {
                return Err(CameraError::Invalid { name, value });
            }
        }
        Ok(())
    }

    /// From a ROS `CameraInfo`: size, row-major K (3×3), distortion model and D.
    pub fn from_ros(width: u32, height: u32, k: &[f64], model: &str, d: &[f64]) -> Result<Self, CameraError> {
        if k.len() != 9 {
            return Err(CameraError::BadK(format!("{} entries, expected 9", k.len())));
        }
        if k[1] != 0.0 || k[3] != 0.0 || k[6] != 0.0 || k[7] != 0.0 || k[8] != 1.0 {
            return Err(CameraError::BadK(format!("{k:?}")));
        }
        let distortion = Distortion::from_ros(model, d).ok_or_else(|| {
            CameraError::BadK(format!("unsupported distortion model `{model}` with {} coefficients", d.len()))
        })?;
        let cam = PinholeCamera { width, height, fx: k[0], fy: k[4], cx: k[2], cy: k[5], distortion };
        cam.validate()?;
        Ok(cam)
    }

    /// The row-major 3×3 K of a ROS `CameraInfo`.
    pub fn k_row_major(&self) -> [f64; 9] {
        [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0]
    }

    /// The same camera for an image scaled by `sx`, `sy` (resizing for a network).
    pub fn scaled(&self, new_width: u32, new_height: u32) -> Self {
        let sx = f64::from(new_width) / f64::from(self.width);
        let sy = f64::from(new_height) / f64::from(self.height);
        PinholeCamera {
            width: new_width,
            height: new_height,
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: self.cx * sx,
            cy: self.cy * sy,
            distortion: self.distortion,
        }
    }

    /// Projects a point in the camera frame to pixel coordinates; `None` behind the camera.
    pub fn project(&self, point_in_camera: &Point3<f64>) -> Option<Point2<f64>> {
        if point_in_camera.z <= 0.0 || !point_in_camera.z.is_finite() {
            return None;
        }
        let n = Point2::new(point_in_camera.x / point_in_camera.z, point_in_camera.y / point_in_camera.z);
        let d = self.distortion.distort(n);
        Some(Point2::new(self.fx * d.x + self.cx, self.fy * d.y + self.cy))
    }

    /// The ray through a pixel as a direction with z = 1 in the camera frame.
    pub fn unproject(&self, pixel: &Point2<f64>) -> Option<Vector3<f64>> {
        let d = Point2::new((pixel.x - self.cx) / self.fx, (pixel.y - self.cy) / self.fy);
        let n = self.distortion.undistort(d)?;
        Some(Vector3::new(n.x, n.y, 1.0))
    }

    /// `true` when a pixel coordinate lies inside the image.
    pub fn contains(&self, pixel: &Point2<f64>) -> bool {
        pixel.x >= 0.0 && pixel.y >= 0.0 && pixel.x < f64::from(self.width) && pixel.y < f64::from(self.height)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn seven_scenes() -> PinholeCamera {
        PinholeCamera::new(640, 480, 585.0, 585.0, 320.0, 240.0).unwrap()
    }

    #[test]
    fn project_unproject_round_trip() {
        let cam = seven_scenes();
        let p = Point3::new(0.3, -0.2, 2.0);
        let px = cam.project(&p).unwrap();
        assert_relative_eq!(px, Point2::new(320.0 + 585.0 * 0.15, 240.0 - 585.0 * 0.1), epsilon = 1e-9);
        let ray = cam.unproject(&px).unwrap();
        assert_relative_eq!(ray * 2.0, p.coords, epsilon = 1e-9);
        assert!(cam.project(&Point3::new(0.0, 0.0, -1.0)).is_none());
        assert!(cam.contains(&px));
        assert!(!cam.contains(&Point2::new(640.0, 0.0)));
    }

    #[test]
    fn distortion_models_invert() {
        let models = [
            Distortion::RadTan { k1: -0.28, k2: 0.07, p1: 0.0002, p2: -0.0001, k3: 0.0 },
            Distortion::Equidistant { k: [0.01, -0.005, 0.001, 0.0] },
        ];
        let mut checked = 0;
        for d in models {
            for &(x, y) in &[(0.0, 0.0), (0.2, -0.1), (-0.4, 0.3), (0.5, 0.5)] {
                let p = Point2::new(x, y);
                let back = d.undistort(d.distort(p)).unwrap();
                assert_relative_eq!(back, p, epsilon = 1e-8);
                checked += 1;
            }
        }
        assert_eq!(checked, 8);
    }

    #[test]
    fn ros_camera_info() {
        let k = [585.0, 0.0, 320.0, 0.0, 585.0, 240.0, 0.0, 0.0, 1.0];
        let cam = PinholeCamera::from_ros(640, 480, &k, "plumb_bob", &[0.0; 5]).unwrap();
        assert_eq!(cam, seven_scenes());
        assert_eq!(cam.k_row_major(), k);
        let d = [-0.1, 0.01, 0.0, 0.0, 0.0];
        assert!(matches!(
            PinholeCamera::from_ros(640, 480, &k, "plumb_bob", &d).unwrap().distortion,
            Distortion::RadTan { .. }
        ));
        assert!(PinholeCamera::from_ros(640, 480, &k[..8], "plumb_bob", &[]).is_err());
        assert!(PinholeCamera::from_ros(640, 480, &k, "mystery", &d).is_err());
        let mut nan_k = k;
        nan_k[0] = f64::NAN;
        assert!(matches!(
            PinholeCamera::from_ros(640, 480, &nan_k, "", &[]),
            Err(CameraError::Invalid { name: "fx", .. })
        ));
        assert!(PinholeCamera::new(0, 480, 585.0, 585.0, 320.0, 240.0).is_err());
    }

    #[test]
    fn scaling_keeps_rays() {
        let cam = seven_scenes();
        let half = cam.scaled(320, 240);
        let p = Point3::new(0.5, 0.25, 3.0);
        let a = cam.project(&p).unwrap();
        let b = half.project(&p).unwrap();
        assert_relative_eq!(a.coords * 0.5, b.coords, epsilon = 1e-9);
    }
}
