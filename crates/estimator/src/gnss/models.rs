//! Signal-path models for single-frequency positioning: the broadcast Klobuchar ionosphere
//! (IS-GPS-200 §20.3.3.5.2.5) and the Saastamoinen troposphere with a standard atmosphere.

use chiro_types::gnss::{FREQ_L1, KlobucharParams};

// The models themselves live once in chiro-types (shared with chiro-sim).
pub use chiro_types::gnss::{
    STANDARD_PRESSURE_HPA, STANDARD_RELATIVE_HUMIDITY, STANDARD_TEMPERATURE_C, klobuchar_delay_m, saastamoinen_delay_m,
};

/// Klobuchar coefficients to fall back on when a log carries none (RTKLIB's `ion_default`, a
/// GPS broadcast of 2004-01-01): a rough climatology that removes about half the delay.
pub const FALLBACK_KLOBUCHAR: KlobucharParams = KlobucharParams {
    alpha: [0.1118e-07, -0.7451e-08, -0.5961e-07, 0.1192e-06],
    beta: [0.1167e+06, -0.2294e+06, -0.1311e+06, 0.1049e+07],
};

/// The L1 ionosphere delay scaled to a carrier of `freq_hz`.
pub fn scale_ionosphere_to(delay_l1_m: f64, freq_hz: f64) -> f64 {
    let r = FREQ_L1 / freq_hz;
    delay_l1_m * r * r
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use chiro_types::GpsTime;
    use chiro_types::geo::Geodetic;
    use chiro_types::gnss::SPEED_OF_LIGHT;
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
    }

    #[test]
    fn klobuchar_against_icd_worked_value() {
        // The gnss-rinex data set's coefficients (2005-04-02).
        let p = KlobucharParams {
            alpha: [1.1180e-08, 1.4900e-08, -5.9600e-08, -5.9600e-08],
            beta: [8.8060e+04, 1.6380e+04, -1.9660e+05, -1.3110e+05],
        };
        let rx = Geodetic::from_deg(35.2, 139.4, 100.0);
        // Local night (tow 518400 s is 00:00 GPST = 09:16 local at 139° E; 15:00 UTC is night).
        let night_t = GpsTime { week: 1316, tow_s: 518_400.0 - 9.0 * 3600.0 };
        let night = klobuchar_delay_m(&p, &night_t, &rx, 0.0, PI / 2.0);
        assert_relative_eq!(night, SPEED_OF_LIGHT * 5e-9 * (1.0 + 16.0 * (0.53f64 - 0.5).powi(3)), max_relative = 1e-9);
        let day_t = GpsTime { week: 1316, tow_s: 518_400.0 + 5.0 * 3600.0 };
        let day = klobuchar_delay_m(&p, &day_t, &rx, 0.0, PI / 2.0);
        assert!(day > night && day < 30.0, "{day}");
        // Lower elevation gives a longer slant path.
        let low = klobuchar_delay_m(&p, &day_t, &rx, 0.0, 15f64.to_radians());
        assert!(low > 1.5 * day, "{low} vs {day}");
        assert_relative_eq!(scale_ionosphere_to(1.0, chiro_types::gnss::FREQ_L2), (1575.42f64 / 1227.6).powi(2));
    }
}
