//! Signal-path models for single-frequency positioning: the broadcast Klobuchar ionosphere
//! (IS-GPS-200 §20.3.3.5.2.5) and the Saastamoinen troposphere with a standard atmosphere.

use std::f64::consts::PI;

use chiro_types::GpsTime;
use chiro_types::geo::Geodetic;
use chiro_types::gnss::{FREQ_L1, KlobucharParams, SPEED_OF_LIGHT};

/// Relative humidity of the standard atmosphere used with Saastamoinen (RTKLIB's value).
pub const STANDARD_RELATIVE_HUMIDITY: f64 = 0.7;
/// Sea-level temperature of the standard atmosphere, °C.
pub const STANDARD_TEMPERATURE_C: f64 = 15.0;
/// Sea-level pressure of the standard atmosphere, hPa.
pub const STANDARD_PRESSURE_HPA: f64 = 1013.25;

/// Klobuchar coefficients to fall back on when a log carries none (RTKLIB's `ion_default`, a
/// GPS broadcast of 2004-01-01): a rough climatology that removes about half the delay.
pub const FALLBACK_KLOBUCHAR: KlobucharParams = KlobucharParams {
    alpha: [0.1118e-07, -0.7451e-08, -0.5961e-07, 0.1192e-06],
    beta: [0.1167e+06, -0.2294e+06, -0.1311e+06, 0.1049e+07],
};

/// Klobuchar's minimum (night-time) vertical delay, s.
const KLOBUCHAR_NIGHT_DELAY_S: f64 = 5e-9;

/// Ionospheric group delay on GPS L1 (m) for a receiver at `rx` looking at azimuth `az_rad`
/// and elevation `el_rad` at GPS time `t`. Scale by `(f_L1 / f)²` for another frequency.
pub fn klobuchar_delay_m(params: &KlobucharParams, t: &GpsTime, rx: &Geodetic, az_rad: f64, el_rad: f64) -> f64 {
    if rx.height_m < -1e3 || el_rad <= 0.0 {
        return 0.0;
    }
    // Earth-centred angle and ionospheric pierce point, in semicircles.
    let el_sc = el_rad / PI;
    let psi = 0.0137 / (el_sc + 0.11) - 0.022;
    let phi_i = (rx.lat / PI + psi * az_rad.cos()).clamp(-0.416, 0.416);
    let lambda_i = rx.lon / PI + psi * az_rad.sin() / (phi_i * PI).cos();
    let phi_m = phi_i + 0.064 * ((lambda_i - 1.617) * PI).cos();
    let local_time_s = (43_200.0 * lambda_i + t.tow_s).rem_euclid(86_400.0);
    let slant = 1.0 + 16.0 * (0.53 - el_sc).powi(3);
    let a = &params.alpha;
    let b = &params.beta;
    let amp = (a[0] + phi_m * (a[1] + phi_m * (a[2] + phi_m * a[3]))).max(0.0);
    let per = (b[0] + phi_m * (b[1] + phi_m * (b[2] + phi_m * b[3]))).max(72_000.0);
    let x = 2.0 * PI * (local_time_s - 50_400.0) / per;
    let delay_s = if x.abs() < 1.57 {
        KLOBUCHAR_NIGHT_DELAY_S + amp * (1.0 + x * x * (-0.5 + x * x / 24.0))
    } else {
        KLOBUCHAR_NIGHT_DELAY_S
    };
    SPEED_OF_LIGHT * slant * delay_s
}

/// The L1 ionosphere delay scaled to a carrier of `freq_hz`.
pub fn scale_ionosphere_to(delay_l1_m: f64, freq_hz: f64) -> f64 {
    let r = FREQ_L1 / freq_hz;
    delay_l1_m * r * r
}

/// Saastamoinen slant tropospheric delay (m), standard atmosphere at the receiver height,
/// mapped by 1/cos(zenith). Zero below the horizon or outside −100 m … 10 km.
pub fn saastamoinen_delay_m(rx: &Geodetic, el_rad: f64) -> f64 {
    if rx.height_m < -100.0 || rx.height_m > 1e4 || el_rad <= 0.0 {
        return 0.0;
    }
    let h = rx.height_m.max(0.0);
    let pressure_hpa = STANDARD_PRESSURE_HPA * (1.0 - 2.2557e-5 * h).powf(5.2568);
    let temp_k = STANDARD_TEMPERATURE_C - 6.5e-3 * h + 273.16;
    let e_hpa = 6.108 * STANDARD_RELATIVE_HUMIDITY * ((17.15 * temp_k - 4684.0) / (temp_k - 38.45)).exp();
    let cos_z = (PI / 2.0 - el_rad).cos();
    let hydrostatic = 0.002_276_8 * pressure_hpa / (1.0 - 0.002_66 * (2.0 * rx.lat).cos() - 0.000_28 * h / 1e3) / cos_z;
    let wet = 0.002_277 * (1255.0 / temp_k + 0.05) * e_hpa / cos_z;
    hydrostatic + wet
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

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
