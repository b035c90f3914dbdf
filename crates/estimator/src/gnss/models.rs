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
    // The Klobuchar and Saastamoinen models are tested where they live (chiro-types::gnss).
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn ionosphere_scales_with_the_inverse_square_of_the_frequency() {
        assert_relative_eq!(scale_ionosphere_to(1.0, chiro_types::gnss::FREQ_L2), (1575.42f64 / 1227.6).powi(2));
        assert_relative_eq!(scale_ionosphere_to(2.5, FREQ_L1), 2.5);
    }
}
