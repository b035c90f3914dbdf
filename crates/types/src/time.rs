//! Time: [`Stamp`] (integer nanoseconds, UTC, Unix epoch) and [`GpsTime`] (week + seconds of
//! week, GPS time scale), converted with the leap-second table.

use std::fmt;
use std::ops::{Add, Sub};

/// Nanoseconds per second.
pub const NANOS_PER_SEC: i64 = 1_000_000_000;
/// Seconds in a GPS week.
pub const SECONDS_PER_WEEK: f64 = 604_800.0;
/// The GPS epoch, 1980-01-06T00:00:00Z, as Unix seconds.
pub const GPS_EPOCH_UNIX_S: i64 = 315_964_800;

/// A point in time: integer nanoseconds since 1970-01-01T00:00:00Z (UTC, leap seconds not
/// counted, like Unix time and ROS `builtin_interfaces/Time`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default, serde::Serialize, serde::Deserialize)]
#[serde(transparent)]
pub struct Stamp(i64);

impl Stamp {
    /// The Unix epoch.
    pub const ZERO: Stamp = Stamp(0);

    /// From integer nanoseconds.
    pub const fn from_nanos(ns: i64) -> Self {
        Stamp(ns)
    }

    /// From seconds and nanoseconds (the ROS 2 `sec`/`nanosec` pair).
    pub const fn from_sec_nanosec(sec: i32, nanosec: u32) -> Self {
        Stamp(sec as i64 * NANOS_PER_SEC + nanosec as i64)
    }

    /// From floating-point seconds, rounded to the nearest nanosecond. Non-finite input
    /// saturates (NaN gives zero); check finiteness first where that matters.
    pub fn from_secs_f64(s: f64) -> Self {
        Stamp((s * NANOS_PER_SEC as f64).round() as i64)
    }

    /// Integer nanoseconds.
    pub const fn as_nanos(self) -> i64 {
        self.0
    }

    /// Floating-point seconds (exact to about 0.2 µs for present-day dates).
    pub fn as_secs_f64(self) -> f64 {
        let s = self.0.div_euclid(NANOS_PER_SEC);
        let ns = self.0.rem_euclid(NANOS_PER_SEC);
        s as f64 + ns as f64 * 1e-9
    }

    /// The ROS 2 `sec`/`nanosec` pair, `None` outside the i32 seconds range.
    pub fn to_sec_nanosec(self) -> Option<(i32, u32)> {
        let sec = i32::try_from(self.0.div_euclid(NANOS_PER_SEC)).ok()?;
        let nanosec = u32::try_from(self.0.rem_euclid(NANOS_PER_SEC)).ok()?;
        Some((sec, nanosec))
    }

    /// Seconds from `earlier` to `self` (negative when `self` is earlier).
    pub fn secs_since(self, earlier: Stamp) -> f64 {
        (self.0 - earlier.0) as f64 * 1e-9
    }

    /// Civil UTC date and time as ISO-8601 with nanoseconds trimmed to what is non-zero at
    /// millisecond resolution, e.g. `2005-04-02T00:00:30.000Z`.
    pub fn to_iso8601(self) -> String {
        let secs = self.0.div_euclid(NANOS_PER_SEC);
        let millis = self.0.rem_euclid(NANOS_PER_SEC) / 1_000_000;
        let days = secs.div_euclid(86_400);
        let sod = secs.rem_euclid(86_400);
        let (y, m, d) = civil_from_days(days);
        format!("{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}.{millis:03}Z", sod / 3600, (sod / 60) % 60, sod % 60)
    }

    /// From a civil UTC date and time.
    pub fn from_utc(year: i32, month: u32, day: u32, hour: u32, minute: u32, second: f64) -> Self {
        let days = days_from_civil(year, month, day);
        let whole = second.floor();
        let ns = ((second - whole) * NANOS_PER_SEC as f64).round() as i64;
        let secs = days * 86_400 + hour as i64 * 3600 + minute as i64 * 60 + whole as i64;
        Stamp(secs * NANOS_PER_SEC + ns)
    }
}

impl fmt::Display for Stamp {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let s = self.0.div_euclid(NANOS_PER_SEC);
        let ns = self.0.rem_euclid(NANOS_PER_SEC);
        write!(f, "{s}.{ns:09}")
    }
}

impl Add<f64> for Stamp {
    type Output = Stamp;
    /// Adds seconds.
    fn add(self, rhs: f64) -> Stamp {
        Stamp(self.0 + (rhs * NANOS_PER_SEC as f64).round() as i64)
    }
}

impl Sub for Stamp {
    type Output = f64;
    /// Seconds between two stamps.
    fn sub(self, rhs: Stamp) -> f64 {
        self.secs_since(rhs)
    }
}

/// Days since 1970-01-01 of a proleptic Gregorian date (Howard Hinnant's algorithm).
pub fn days_from_civil(year: i32, month: u32, day: u32) -> i64 {
    let y = i64::from(year) - i64::from(month <= 2);
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let m = i64::from(month);
    let doy = (153 * (if m > 2 { m - 3 } else { m + 9 }) + 2) / 5 + i64::from(day) - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

/// The proleptic Gregorian date of a day count since 1970-01-01.
pub fn civil_from_days(days: i64) -> (i32, u32, u32) {
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let y = yoe + era * 400 + i64::from(m <= 2);
    (y as i32, m, d)
}

/// GPS − UTC in seconds from each leap second on (Unix time of the UTC instant it took effect).
const LEAP_SECONDS: [(i64, i64); 18] = [
    (362_793_600, 1),    // 1981-07-01
    (394_329_600, 2),    // 1982-07-01
    (425_865_600, 3),    // 1983-07-01
    (489_024_000, 4),    // 1985-07-01
    (567_993_600, 5),    // 1988-01-01
    (631_152_000, 6),    // 1990-01-01
    (662_688_000, 7),    // 1991-01-01
    (709_948_800, 8),    // 1992-07-01
    (741_484_800, 9),    // 1993-07-01
    (773_020_800, 10),   // 1994-07-01
    (820_454_400, 11),   // 1996-01-01
    (867_715_200, 12),   // 1997-07-01
    (915_148_800, 13),   // 1999-01-01
    (1_136_073_600, 14), // 2006-01-01
    (1_230_768_000, 15), // 2009-01-01
    (1_341_100_800, 16), // 2012-07-01
    (1_435_708_800, 17), // 2015-07-01
    (1_483_228_800, 18), // 2017-01-01
];

/// GPS − UTC in whole seconds at a UTC instant given as Unix seconds.
pub fn gps_minus_utc_s(unix_s: i64) -> i64 {
    LEAP_SECONDS.iter().rev().find(|(t, _)| unix_s >= *t).map_or(0, |(_, n)| *n)
}

/// GPS time: week number (continuous, not modulo 1024) and seconds of week.
#[derive(Debug, Clone, Copy, PartialEq, PartialOrd, serde::Serialize, serde::Deserialize)]
pub struct GpsTime {
    /// Continuous GPS week since 1980-01-06.
    pub week: u32,
    /// Seconds of week, `0 <= tow_s < 604800`.
    pub tow_s: f64,
}

impl GpsTime {
    /// Seconds since the GPS epoch.
    pub fn secs_since_epoch(&self) -> f64 {
        f64::from(self.week) * SECONDS_PER_WEEK + self.tow_s
    }

    /// From seconds since the GPS epoch; `None` for negative or non-finite input.
    pub fn from_secs_since_epoch(s: f64) -> Option<Self> {
        if !(s.is_finite() && s >= 0.0) {
            return None;
        }
        let week = (s / SECONDS_PER_WEEK).floor();
        Some(GpsTime { week: week as u32, tow_s: s - week * SECONDS_PER_WEEK })
    }

    /// UTC stamp of this GPS time (leap seconds from the built-in table).
    pub fn to_stamp(&self) -> Stamp {
        let gps_ns = (self.secs_since_epoch() * NANOS_PER_SEC as f64).round() as i64;
        let approx_unix_s = GPS_EPOCH_UNIX_S + gps_ns / NANOS_PER_SEC;
        // The table is indexed by UTC; stepping back by the offset at the GPS instant is exact
        // except within the leap second itself.
        let leap = gps_minus_utc_s(approx_unix_s - gps_minus_utc_s(approx_unix_s));
        Stamp::from_nanos(gps_ns + (GPS_EPOCH_UNIX_S - leap) * NANOS_PER_SEC)
    }

    /// GPS time of a UTC stamp.
    pub fn from_stamp(stamp: Stamp) -> Option<Self> {
        let leap = gps_minus_utc_s(stamp.as_nanos().div_euclid(NANOS_PER_SEC));
        let gps_ns = stamp.as_nanos() - (GPS_EPOCH_UNIX_S - leap) * NANOS_PER_SEC;
        GpsTime::from_secs_since_epoch(gps_ns as f64 * 1e-9)
    }

    /// Seconds from `other` to `self`, handling week crossovers.
    pub fn diff_s(&self, other: &GpsTime) -> f64 {
        (f64::from(self.week) - f64::from(other.week)) * SECONDS_PER_WEEK + (self.tow_s - other.tow_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sec_nanosec_round_trip() {
        let s = Stamp::from_sec_nanosec(1_700_000_000, 123_456_789);
        assert_eq!(s.as_nanos(), 1_700_000_000_123_456_789);
        assert_eq!(s.to_sec_nanosec(), Some((1_700_000_000, 123_456_789)));
        let neg = Stamp::from_nanos(-1);
        assert_eq!(neg.to_sec_nanosec(), Some((-1, 999_999_999)));
        assert_eq!(Stamp::from_nanos(i64::MAX).to_sec_nanosec(), None);
    }

    #[test]
    fn float_seconds() {
        let s = Stamp::from_secs_f64(12.25);
        assert_eq!(s.as_nanos(), 12_250_000_000);
        assert!((s.as_secs_f64() - 12.25).abs() < 1e-12);
        assert!((Stamp::from_secs_f64(3.0) - Stamp::from_secs_f64(1.0) - 2.0).abs() < 1e-12);
        assert_eq!((Stamp::ZERO + 0.5).as_nanos(), 500_000_000);
        assert_eq!(Stamp::from_nanos(1_500_000_000).to_string(), "1.500000000");
    }

    #[test]
    fn civil_dates() {
        assert_eq!(days_from_civil(1970, 1, 1), 0);
        assert_eq!(days_from_civil(2000, 3, 1), 11_017);
        for d in [-800_000, -1, 0, 1, 11_016, 20_000, 60_000] {
            let (y, m, dd) = civil_from_days(d);
            assert_eq!(days_from_civil(y, m, dd), d);
        }
        let s = Stamp::from_utc(2005, 4, 2, 0, 0, 30.0);
        assert_eq!(s.to_iso8601(), "2005-04-02T00:00:30.000Z");
        assert_eq!(Stamp::from_utc(1980, 1, 6, 0, 0, 0.0).as_nanos() / NANOS_PER_SEC, GPS_EPOCH_UNIX_S);
    }

    #[test]
    fn gps_utc_conversion_uses_leap_seconds() {
        // 2005-04-02 00:00:00 GPST is week 1316, tow 518400 s; GPS−UTC was 13 s then.
        let g = GpsTime { week: 1316, tow_s: 518_400.0 };
        let utc = g.to_stamp();
        assert_eq!(utc.to_iso8601(), "2005-04-01T23:59:47.000Z");
        let back = GpsTime::from_stamp(utc).unwrap();
        assert_eq!(back.week, 1316);
        assert!((back.tow_s - 518_400.0).abs() < 1e-6);
        // After 2017 the offset is 18 s.
        let recent = Stamp::from_utc(2026, 12, 13, 0, 0, 0.0);
        let g = GpsTime::from_stamp(recent).unwrap();
        assert!((g.to_stamp() - recent).abs() < 1e-6);
        assert_eq!(gps_minus_utc_s(recent.as_nanos() / NANOS_PER_SEC), 18);
        assert_eq!(gps_minus_utc_s(0), 0);
    }

    #[test]
    fn gps_time_diff_across_week() {
        let a = GpsTime { week: 2000, tow_s: 604_790.0 };
        let b = GpsTime { week: 2001, tow_s: 10.0 };
        assert!((b.diff_s(&a) - 20.0).abs() < 1e-9);
        assert!(GpsTime::from_secs_since_epoch(f64::NAN).is_none());
        assert!(GpsTime::from_secs_since_epoch(-1.0).is_none());
    }
}
