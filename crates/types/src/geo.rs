//! WGS-84 geodesy: ECEF ↔ geodetic (latitude, longitude, height) ↔ local ENU, and satellite
//! azimuth/elevation. Angles in radians unless the name says `_deg`.

use nalgebra::{Matrix3, Vector3};

/// WGS-84 semi-major axis, m.
pub const WGS84_A: f64 = 6_378_137.0;
/// WGS-84 flattening.
pub const WGS84_F: f64 = 1.0 / 298.257_223_563;
/// First eccentricity squared.
pub const WGS84_E2: f64 = WGS84_F * (2.0 - WGS84_F);

/// A geodetic position on the WGS-84 ellipsoid.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Geodetic {
    /// Latitude, rad.
    pub lat: f64,
    /// Longitude, rad.
    pub lon: f64,
    /// Height above the ellipsoid, m.
    pub height_m: f64,
}

impl Geodetic {
    /// From degrees and metres.
    pub fn from_deg(lat_deg: f64, lon_deg: f64, height_m: f64) -> Self {
        Geodetic { lat: lat_deg.to_radians(), lon: lon_deg.to_radians(), height_m }
    }

    /// ECEF position, m.
    pub fn to_ecef(&self) -> Vector3<f64> {
        let (sl, cl) = self.lat.sin_cos();
        let (so, co) = self.lon.sin_cos();
        let n = WGS84_A / (1.0 - WGS84_E2 * sl * sl).sqrt();
        Vector3::new(
            (n + self.height_m) * cl * co,
            (n + self.height_m) * cl * so,
            (n * (1.0 - WGS84_E2) + self.height_m) * sl,
        )
    }

    /// From an ECEF position (iterative; converges to sub-millimetre in a few steps). `None` for
    /// a non-finite input or one at the centre of the earth.
    pub fn from_ecef(ecef: &Vector3<f64>) -> Option<Self> {
        if !ecef.iter().all(|v| v.is_finite()) || ecef.norm() < 1.0 {
            return None;
        }
        let p = (ecef.x * ecef.x + ecef.y * ecef.y).sqrt();
        let lon = ecef.y.atan2(ecef.x);
        let mut lat = ecef.z.atan2(p * (1.0 - WGS84_E2));
        let mut height_m = 0.0;
        for _ in 0..10 {
            let sl = lat.sin();
            let n = WGS84_A / (1.0 - WGS84_E2 * sl * sl).sqrt();
            // Well conditioned at every latitude, unlike p / cos(lat) − N near the poles.
            height_m = p * lat.cos() + ecef.z * sl - WGS84_A * (1.0 - WGS84_E2 * sl * sl).sqrt();
            let next = ecef.z.atan2(p * (1.0 - WGS84_E2 * n / (n + height_m)));
            let done = (next - lat).abs() < 1e-14;
            lat = next;
            if done {
                break;
            }
        }
        Some(Geodetic { lat, lon, height_m })
    }

    /// Latitude in degrees.
    pub fn lat_deg(&self) -> f64 {
        self.lat.to_degrees()
    }
    /// Longitude in degrees.
    pub fn lon_deg(&self) -> f64 {
        self.lon.to_degrees()
    }
}

/// Rotation `enu_from_ecef` at a geodetic origin (rows: east, north, up).
pub fn enu_from_ecef_rotation(origin: &Geodetic) -> Matrix3<f64> {
    let (sl, cl) = origin.lat.sin_cos();
    let (so, co) = origin.lon.sin_cos();
    Matrix3::new(-so, co, 0.0, -sl * co, -sl * so, cl, cl * co, cl * so, sl)
}

/// A local east-north-up tangent frame: chiro's `world`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnuFrame {
    origin: Geodetic,
    origin_ecef: Vector3<f64>,
    enu_from_ecef: Matrix3<f64>,
}

impl EnuFrame {
    /// The ENU frame anchored at `origin`.
    pub fn new(origin: Geodetic) -> Self {
        EnuFrame { origin, origin_ecef: origin.to_ecef(), enu_from_ecef: enu_from_ecef_rotation(&origin) }
    }
    /// The anchor.
    pub fn origin(&self) -> &Geodetic {
        &self.origin
    }
    /// ECEF of the anchor.
    pub fn origin_ecef(&self) -> Vector3<f64> {
        self.origin_ecef
    }
    /// The rotation from ECEF axes to ENU axes.
    pub fn enu_from_ecef(&self) -> &Matrix3<f64> {
        &self.enu_from_ecef
    }
    /// An ECEF position in this frame.
    pub fn to_enu(&self, ecef: &Vector3<f64>) -> Vector3<f64> {
        self.enu_from_ecef * (ecef - self.origin_ecef)
    }
    /// A position in this frame in ECEF.
    pub fn to_ecef(&self, enu: &Vector3<f64>) -> Vector3<f64> {
        self.enu_from_ecef.transpose() * enu + self.origin_ecef
    }
}

/// Azimuth (from north, clockwise) and elevation of `target` seen from `receiver`, both ECEF;
/// radians. `None` when the receiver position is not usable.
pub fn azimuth_elevation(receiver: &Vector3<f64>, target: &Vector3<f64>) -> Option<(f64, f64)> {
    let origin = Geodetic::from_ecef(receiver)?;
    let d = enu_from_ecef_rotation(&origin) * (target - receiver);
    let horizontal = (d.x * d.x + d.y * d.y).sqrt();
    Some((d.x.atan2(d.y).rem_euclid(std::f64::consts::TAU), d.z.atan2(horizontal)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn known_points() {
        let eq = Geodetic::from_deg(0.0, 0.0, 0.0).to_ecef();
        assert_relative_eq!(eq, Vector3::new(WGS84_A, 0.0, 0.0), epsilon = 1e-6);
        let pole = Geodetic::from_ecef(&Vector3::new(0.0, 0.0, 6_356_752.314_245)).unwrap();
        assert_relative_eq!(pole.lat_deg(), 90.0, epsilon = 1e-9);
        assert_relative_eq!(pole.height_m, 0.0, epsilon = 1e-3);
        assert!(Geodetic::from_ecef(&Vector3::new(f64::NAN, 0.0, 0.0)).is_none());
    }

    #[test]
    fn ecef_geodetic_round_trip() {
        // GEONET 0759's surveyed position (the gnss-rinex data set).
        let station = Vector3::new(-3_976_219.508_2, 3_382_372.567_1, 3_652_512.984_9);
        let g = Geodetic::from_ecef(&station).unwrap();
        assert!((35.0..36.0).contains(&g.lat_deg()) && (139.0..140.0).contains(&g.lon_deg()), "{g:?}");
        assert_relative_eq!(g.to_ecef(), station, epsilon = 1e-6);
        let mut checked = 0;
        for lat in [-89.9, -45.0, 0.0, 30.0, 89.9] {
            for lon in [-179.0, 0.0, 90.0] {
                for h in [-100.0, 0.0, 20_200_000.0] {
                    let p = Geodetic::from_deg(lat, lon, h);
                    let back = Geodetic::from_ecef(&p.to_ecef()).unwrap();
                    assert_relative_eq!(back.lat, p.lat, epsilon = 1e-11);
                    assert_relative_eq!(back.height_m, p.height_m, epsilon = 1e-5);
                    checked += 1;
                }
            }
        }
        assert_eq!(checked, 45);
    }

    #[test]
    fn enu_frame() {
        let origin = Geodetic::from_deg(35.0, 139.0, 50.0);
        let f = EnuFrame::new(origin);
        let up = Geodetic { height_m: 60.0, ..origin }.to_ecef();
        assert_relative_eq!(f.to_enu(&up), Vector3::new(0.0, 0.0, 10.0), epsilon = 1e-6);
        let north = Geodetic { lat: origin.lat + 1e-6, ..origin }.to_ecef();
        let n = f.to_enu(&north);
        assert!(n.y > 6.0 && n.x.abs() < 1e-6, "{n:?}");
        let p = Vector3::new(12.0, -3.0, 4.0);
        assert_relative_eq!(f.to_enu(&f.to_ecef(&p)), p, epsilon = 1e-6);
        let r = f.enu_from_ecef();
        assert_relative_eq!(r * r.transpose(), Matrix3::identity(), epsilon = 1e-12);
    }

    #[test]
    fn azimuth_and_elevation() {
        let rx = Geodetic::from_deg(0.0, 0.0, 0.0).to_ecef();
        let zenith = Geodetic::from_deg(0.0, 0.0, 20_000_000.0).to_ecef();
        let (_, el) = azimuth_elevation(&rx, &zenith).unwrap();
        assert_relative_eq!(el, std::f64::consts::FRAC_PI_2, epsilon = 1e-9);
        let east = rx + Vector3::new(0.0, 1000.0, 0.0);
        let (az, el) = azimuth_elevation(&rx, &east).unwrap();
        assert_relative_eq!(az, std::f64::consts::FRAC_PI_2, epsilon = 1e-9);
        assert_relative_eq!(el, 0.0, epsilon = 1e-9);
    }
}
