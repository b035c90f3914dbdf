//! RINEX 2.10/2.11 and 3.0x observation and navigation readers.
//!
//! Tolerant by design: a record that does not parse becomes a [`RinexIssue`] naming the file
//! and line, and reading resumes at the next record. Only a file whose header cannot be read
//! at all is a hard error.

use std::path::Path;

use chiro_types::gnss::{GlonassEphemeris, KeplerEphemeris, KlobucharParams, SatId, SatObservation, Signal, System};
use chiro_types::{GpsTime, time::days_from_civil};
use nalgebra::Vector3;

/// BeiDou time (BDT) runs 14 s behind GPS time; BDT week 0 began at GPS week 1356.
pub const BDT_TO_GPST_S: f64 = 14.0;
/// The GPS week in which BeiDou week 0 starts.
pub const BDT_WEEK_OFFSET: u32 = 1356;

/// A problem at one place of a RINEX file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{source_name}:{line}: {what}")]
pub struct RinexIssue {
    /// The file (or whatever name the caller gave the text).
    pub source_name: String,
    /// 1-based line number.
    pub line: usize,
    /// What was wrong.
    pub what: String,
}

/// Why a RINEX file could not be read at all.
#[derive(Debug, thiserror::Error)]
pub enum RinexError {
    /// The file could not be opened or read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The header is unusable (no version line, unsupported version, no observation types).
    #[error(transparent)]
    Header(#[from] RinexIssue),
}

/// Seconds since the GPS epoch of a civil date and time given on the GPS time scale.
pub fn gps_time_from_civil(year: i32, month: u32, day: u32, hour: u32, minute: u32, second: f64) -> Option<GpsTime> {
    if !(1..=12).contains(&month)
        || !(1..=31).contains(&day)
        || hour > 24
        || minute > 60
        || !(0.0..=61.0).contains(&second)
    {
        return None;
    }
    let days = days_from_civil(year, month, day) - days_from_civil(1980, 1, 6);
    let s = days as f64 * 86_400.0 + f64::from(hour) * 3600.0 + f64::from(minute) * 60.0 + second;
    GpsTime::from_secs_since_epoch(s)
}

/// A column slice of a line, `""` where the line is shorter (RINEX lines may lose their
/// trailing blanks) or the range is not on character boundaries.
fn col(line: &str, start: usize, end: usize) -> &str {
    let end = end.min(line.len());
    if start >= end {
        return "";
    }
    line.get(start..end).unwrap_or("")
}

/// A Fortran real (`1.23D+04`, `1.23E+04`, `.5`), `None` when the field is blank.
fn fortran_f64(field: &str) -> Result<Option<f64>, String> {
    let t = field.trim();
    if t.is_empty() {
        return Ok(None);
    }
    let fixed: String = t.chars().map(|c| if c == 'D' || c == 'd' { 'E' } else { c }).collect();
    match fixed.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(Some(v)),
        _ => Err(format!("`{t}` is not a number")),
    }
}

fn int_field<T: std::str::FromStr>(line: &str, start: usize, end: usize, name: &str) -> Result<T, String> {
    let f = col(line, start, end).trim();
    f.parse::<T>().map_err(|_| format!("{name} `{f}` (columns {}-{}) is not an integer", start + 1, end))
}

fn four_digit_year(y: i32) -> i32 {
    match y {
        0..=79 => 2000 + y,
        80..=99 => 1900 + y,
        _ => y,
    }
}

/// What an observation code measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ObsKind {
    Pseudorange,
    Phase,
    Doppler,
    Cn0,
}

/// One column of an observation record.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct ObsColumn {
    kind: ObsKind,
    signal: Signal,
}

fn kind_of(c: char) -> Option<ObsKind> {
    Some(match c {
        'C' | 'P' => ObsKind::Pseudorange,
        'L' => ObsKind::Phase,
        'D' => ObsKind::Doppler,
        'S' => ObsKind::Cn0,
        _ => return None,
    })
}

/// RINEX 2 two-character types mapped to RINEX 3 signals (the RTKLIB convention: `C1`/`L1`
/// are L1 C/A, `P1` is 1W, `P2`/`L2` are 2W, `C2` is L2C, bands 5–8 are `X`).
fn rinex2_column(code: &str) -> Option<ObsColumn> {
    let mut ch = code.chars();
    let k = ch.next()?;
    let band = ch.next()?.to_digit(10)? as u8;
    let kind = kind_of(k)?;
    let attr = match (k, band) {
        ('P', 1) => 'W',
        (_, 1) => 'C',
        ('C', 2) => 'X',
        (_, 2) => 'W',
        _ => 'X',
    };
    Some(ObsColumn { kind, signal: Signal { band, code: attr } })
}

fn rinex3_column(code: &str) -> Option<ObsColumn> {
    let mut ch = code.chars();
    let kind = kind_of(ch.next()?)?;
    let band = ch.next()?.to_digit(10)? as u8;
    let attr = ch.next()?;
    Some(ObsColumn { kind, signal: Signal { band, code: attr } })
}

/// The parts of an observation header the readers use.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ObsHeader {
    /// Format version (2.10, 3.04, …).
    pub version: f64,
    /// `MARKER NAME`.
    pub marker_name: String,
    /// `APPROX POSITION XYZ` (ECEF, m), `None` where absent or all zero.
    pub approx_position: Option<Vector3<f64>>,
    /// `INTERVAL`, s.
    pub interval_s: Option<f64>,
    /// Observation codes per system as written (RINEX 2 lists one set for all systems).
    pub obs_codes: Vec<(System, Vec<String>)>,
}

/// A parsed observation file.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ObsFile {
    /// The header.
    pub header: ObsHeader,
    /// Epochs in file order (flag 0 and 1 epochs; event records are skipped).
    pub epochs: Vec<chiro_types::gnss::ObservationEpoch>,
    /// Records that were skipped, with where and why.
    pub issues: Vec<RinexIssue>,
}

struct Lines<'a> {
    lines: Vec<&'a str>,
    pos: usize,
    source: &'a str,
}

impl<'a> Lines<'a> {
    fn new(text: &'a str, source: &'a str) -> Self {
        Lines { lines: text.lines().collect(), pos: 0, source }
    }
    fn next(&mut self) -> Option<&'a str> {
        let l = self.lines.get(self.pos).copied();
        if l.is_some() {
            self.pos += 1;
        }
        l
    }
    fn peek(&self) -> Option<&'a str> {
        self.lines.get(self.pos).copied()
    }
    /// 1-based number of the line last returned by `next`.
    fn line_no(&self) -> usize {
        self.pos
    }
    fn issue(&self, line: usize, what: impl Into<String>) -> RinexIssue {
        RinexIssue { source_name: self.source.to_owned(), line, what: what.into() }
    }
}

fn label(line: &str) -> &str {
    col(line, 60, 80).trim()
}

/// Reads an observation file from disk.
pub fn read_observation_file(path: &Path) -> Result<ObsFile, RinexError> {
    let bytes = std::fs::read(path).map_err(|source| RinexError::Io { path: path.display().to_string(), source })?;
    let text = String::from_utf8_lossy(&bytes);
    parse_observation(&text, &path.display().to_string())
}

/// Parses RINEX 2.1x or 3.0x observation text; `source_name` names it in issues.
pub fn parse_observation(text: &str, source_name: &str) -> Result<ObsFile, RinexError> {
    let mut lines = Lines::new(text, source_name);
    let mut header = ObsHeader::default();
    let mut issues = Vec::new();
    let mut saw_version = false;
    let mut rinex2_codes: Vec<String> = Vec::new();
    let mut rinex2_count = 0usize;
    let mut last_sys3: Option<(System, usize)> = None;
    let mut ended = false;
    while let Some(line) = lines.next() {
        let n = lines.line_no();
        match label(line) {
            "RINEX VERSION / TYPE" => {
                let v = fortran_f64(col(line, 0, 9)).ok().flatten();
                match v {
                    Some(v) if (2.0..4.0).contains(&v) => header.version = v,
                    _ => return Err(lines.issue(n, "unsupported or unreadable RINEX version").into()),
                }
                if col(line, 20, 21) != "O" {
                    return Err(lines.issue(n, "not an observation file (type is not `O`)").into());
                }
                saw_version = true;
            }
            "MARKER NAME" => header.marker_name = col(line, 0, 60).trim().to_owned(),
            "APPROX POSITION XYZ" => {
                let xyz: Vec<Option<f64>> =
                    (0..3).map(|i| fortran_f64(col(line, i * 14, i * 14 + 14)).ok().flatten()).collect();
                match xyz.as_slice() {
                    [Some(x), Some(y), Some(z)] if x * x + y * y + z * z > 1.0 => {
                        header.approx_position = Some(Vector3::new(*x, *y, *z))
                    }
                    _ => issues.push(lines.issue(n, "APPROX POSITION XYZ is missing or zero; ignored")),
                }
            }
            "INTERVAL" => header.interval_s = fortran_f64(col(line, 0, 10)).ok().flatten(),
            "# / TYPES OF OBSERV" => {
                if let Ok(c) = col(line, 0, 6).trim().parse::<usize>() {
                    rinex2_count = c;
                }
                for i in 0..9 {
                    let code = col(line, 6 + i * 6, 12 + i * 6).trim();
                    if !code.is_empty() && rinex2_codes.len() < rinex2_count {
                        rinex2_codes.push(code.to_owned());
                    }
                }
            }
            "SYS / # / OBS TYPES" => {
                let sys_char = col(line, 0, 1).chars().next().unwrap_or(' ');
                let (sys, count) = if sys_char != ' ' {
                    let Some(sys) = System::from_letter(sys_char) else {
                        issues.push(lines.issue(n, format!("unknown system `{sys_char}` in SYS / # / OBS TYPES")));
                        last_sys3 = None;
                        continue;
                    };
                    let count = col(line, 3, 6).trim().parse::<usize>().unwrap_or(0);
                    header.obs_codes.push((sys, Vec::new()));
                    (sys, count)
                } else if let Some(prev) = last_sys3 {
                    prev
                } else {
                    continue;
                };
                last_sys3 = Some((sys, count));
                if let Some((_, codes)) = header.obs_codes.iter_mut().rev().find(|(s, _)| *s == sys) {
                    for i in 0..13 {
                        let code = col(line, 7 + i * 4, 10 + i * 4).trim();
                        if !code.is_empty() && codes.len() < count {
                            codes.push(code.to_owned());
                        }
                    }
                }
            }
            "END OF HEADER" => {
                ended = true;
                break;
            }
            _ => {}
        }
    }
    if !saw_version {
        return Err(lines.issue(1, "no RINEX VERSION / TYPE line").into());
    }
    if !ended {
        return Err(lines.issue(lines.line_no(), "no END OF HEADER").into());
    }
    let mut file = ObsFile { header, epochs: Vec::new(), issues };
    if file.header.version < 3.0 {
        if rinex2_codes.is_empty() {
            return Err(lines.issue(lines.line_no(), "no # / TYPES OF OBSERV in the header").into());
        }
        file.header.obs_codes.push((System::Gps, rinex2_codes.clone()));
        let columns: Vec<Option<ObsColumn>> = rinex2_codes.iter().map(|c| rinex2_column(c)).collect();
        read_epochs_v2(&mut lines, &columns, &mut file);
    } else {
        if file.header.obs_codes.is_empty() {
            return Err(lines.issue(lines.line_no(), "no SYS / # / OBS TYPES in the header").into());
        }
        let columns: Vec<(System, Vec<Option<ObsColumn>>)> = file
            .header
            .obs_codes
            .iter()
            .map(|(s, codes)| (*s, codes.iter().map(|c| rinex3_column(c)).collect()))
            .collect();
        read_epochs_v3(&mut lines, &columns, &mut file);
    }
    Ok(file)
}

/// Stores one 16-column field (F14.3 + LLI + SSI) into the observation of its signal.
fn store_field(obs: &mut Vec<SatObservation>, sat: SatId, column: &ObsColumn, field: &str) -> Result<(), String> {
    let Some(value) = fortran_f64(col(field, 0, 14))? else {
        return Ok(());
    };
    let entry = match obs.iter_mut().position(|o| o.sat == sat && o.signal == column.signal) {
        Some(i) => &mut obs[i],
        None => {
            obs.push(SatObservation::new(sat, column.signal));
            let last = obs.len() - 1;
            &mut obs[last]
        }
    };
    match column.kind {
        ObsKind::Pseudorange => entry.pseudorange_m = Some(value),
        ObsKind::Phase => entry.carrier_phase_cycles = Some(value),
        ObsKind::Doppler => entry.doppler_hz = Some(value),
        ObsKind::Cn0 => entry.cn0_dbhz = Some(value),
    }
    Ok(())
}

fn epoch_time_v2(line: &str) -> Result<GpsTime, String> {
    let y: i32 = int_field(line, 1, 3, "year")?;
    let mo: u32 = int_field(line, 4, 6, "month")?;
    let d: u32 = int_field(line, 7, 9, "day")?;
    let h: u32 = int_field(line, 10, 12, "hour")?;
    let mi: u32 = int_field(line, 13, 15, "minute")?;
    let s = fortran_f64(col(line, 15, 26))?.ok_or("missing seconds")?;
    gps_time_from_civil(four_digit_year(y), mo, d, h, mi, s).ok_or_else(|| "epoch date out of range".to_owned())
}

fn read_epochs_v2(lines: &mut Lines<'_>, columns: &[Option<ObsColumn>], file: &mut ObsFile) {
    let lines_per_sat = columns.len().div_ceil(5).max(1);
    while let Some(line) = lines.next() {
        let n = lines.line_no();
        if line.trim().is_empty() {
            continue;
        }
        let flag: u32 = int_field(line, 28, 29, "epoch flag").unwrap_or(0);
        let Ok(num_sats) = int_field::<usize>(line, 29, 32, "number of satellites") else {
            file.issues.push(lines.issue(n, "not an epoch header line; skipped"));
            continue;
        };
        if (2..=5).contains(&flag) {
            // Event: `num_sats` header records follow.
            for _ in 0..num_sats {
                lines.next();
            }
            continue;
        }
        let time = epoch_time_v2(line);
        // Satellite list: 12 per line from column 33, continuation lines for more.
        let mut sats = Vec::with_capacity(num_sats);
        let mut sat_line = line;
        let mut bad_sat = None;
        for i in 0..num_sats {
            if i > 0 && i % 12 == 0 {
                match lines.next() {
                    Some(l) => sat_line = l,
                    None => break,
                }
            }
            let k = i % 12;
            let text = col(sat_line, 32 + k * 3, 35 + k * 3);
            match text.trim().parse::<SatId>() {
                Ok(s) => sats.push(Some(s)),
                Err(_) => {
                    bad_sat.get_or_insert_with(|| format!("satellite `{text}` in the epoch list"));
                    sats.push(None);
                }
            }
        }
        let mut observations = Vec::with_capacity(num_sats * 2);
        let mut record_error = bad_sat;
        for sat in &sats {
            for l in 0..lines_per_sat {
                // A line that looks like the next epoch header means this record is short.
                let Some(obs_line) = lines.next() else {
                    record_error.get_or_insert_with(|| "file ends inside an epoch".to_owned());
                    break;
                };
                let Some(sat) = sat else { continue };
                for k in 0..5 {
                    let idx = l * 5 + k;
                    let Some(Some(column)) = columns.get(idx) else { continue };
                    let field = col(obs_line, k * 16, k * 16 + 16);
                    if let Err(e) = store_field(&mut observations, *sat, column, field) {
                        record_error.get_or_insert_with(|| format!("{sat}: {e}"));
                    }
                }
            }
        }
        if flag == 6 {
            continue;
        }
        match time {
            Ok(t) => {
                if let Some(e) = record_error {
                    file.issues.push(lines.issue(n, format!("epoch partly unreadable ({e}); kept the rest")));
                }
                file.epochs.push(chiro_types::gnss::ObservationEpoch { time: Some(t), observations });
            }
            Err(e) => file.issues.push(lines.issue(n, format!("epoch skipped: {e}"))),
        }
    }
}

fn epoch_time_v3(line: &str) -> Result<GpsTime, String> {
    let y: i32 = int_field(line, 2, 6, "year")?;
    let mo: u32 = int_field(line, 7, 9, "month")?;
    let d: u32 = int_field(line, 10, 12, "day")?;
    let h: u32 = int_field(line, 13, 15, "hour")?;
    let mi: u32 = int_field(line, 16, 18, "minute")?;
    let s = fortran_f64(col(line, 18, 29))?.ok_or("missing seconds")?;
    gps_time_from_civil(y, mo, d, h, mi, s).ok_or_else(|| "epoch date out of range".to_owned())
}

fn read_epochs_v3(lines: &mut Lines<'_>, columns: &[(System, Vec<Option<ObsColumn>>)], file: &mut ObsFile) {
    while let Some(line) = lines.next() {
        let n = lines.line_no();
        if !line.starts_with('>') {
            if !line.trim().is_empty() {
                file.issues.push(lines.issue(n, "expected an epoch line starting with `>`; skipped"));
            }
            continue;
        }
        let flag: u32 = int_field(line, 31, 32, "epoch flag").unwrap_or(0);
        let num_sats = int_field::<usize>(line, 32, 35, "number of satellites").unwrap_or(0);
        if flag >= 2 {
            for _ in 0..num_sats {
                if lines.peek().is_some_and(|l| l.starts_with('>')) {
                    break;
                }
                lines.next();
            }
            continue;
        }
        let time = epoch_time_v3(line);
        let mut observations = Vec::with_capacity(num_sats * 2);
        let mut record_error: Option<String> = None;
        for _ in 0..num_sats {
            if lines.peek().is_some_and(|l| l.starts_with('>')) {
                record_error.get_or_insert_with(|| "fewer satellite records than announced".to_owned());
                break;
            }
            let Some(sat_line) = lines.next() else { break };
            let Ok(sat) = col(sat_line, 0, 3).parse::<SatId>() else {
                record_error.get_or_insert_with(|| format!("satellite `{}`", col(sat_line, 0, 3)));
                continue;
            };
            let Some((_, cols)) = columns.iter().find(|(s, _)| *s == sat.system) else { continue };
            for (k, column) in cols.iter().enumerate() {
                let Some(column) = column else { continue };
                let field = col(sat_line, 3 + k * 16, 19 + k * 16);
                if let Err(e) = store_field(&mut observations, sat, column, field) {
                    record_error.get_or_insert_with(|| format!("{sat}: {e}"));
                }
            }
        }
        match time {
            Ok(t) => {
                if let Some(e) = record_error {
                    file.issues.push(lines.issue(n, format!("epoch partly unreadable ({e}); kept the rest")));
                }
                file.epochs.push(chiro_types::gnss::ObservationEpoch { time: Some(t), observations });
            }
            Err(e) => file.issues.push(lines.issue(n, format!("epoch skipped: {e}"))),
        }
    }
}

/// A parsed navigation file.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct NavFile {
    /// Format version.
    pub version: f64,
    /// Keplerian ephemerides (GPS, Galileo, BeiDou, QZSS), times on the GPS scale.
    pub kepler: Vec<KeplerEphemeris>,
    /// GLONASS ephemerides.
    pub glonass: Vec<GlonassEphemeris>,
    /// GPS Klobuchar coefficients from the header, where given.
    pub klobuchar: Option<KlobucharParams>,
    /// Records that were skipped, with where and why.
    pub issues: Vec<RinexIssue>,
}

/// Reads a navigation file from disk.
pub fn read_navigation_file(path: &Path) -> Result<NavFile, RinexError> {
    let bytes = std::fs::read(path).map_err(|source| RinexError::Io { path: path.display().to_string(), source })?;
    let text = String::from_utf8_lossy(&bytes);
    parse_navigation(&text, &path.display().to_string())
}

fn four_values(line: &str, first: usize) -> Result<[f64; 4], String> {
    let mut v = [0.0; 4];
    for (i, slot) in v.iter_mut().enumerate() {
        *slot = fortran_f64(col(line, first + i * 19, first + 19 + i * 19))?.unwrap_or(0.0);
    }
    Ok(v)
}

/// Parses RINEX 2.1x (GPS `N`, GLONASS `G`) or 3.0x (any system) navigation text.
pub fn parse_navigation(text: &str, source_name: &str) -> Result<NavFile, RinexError> {
    let mut lines = Lines::new(text, source_name);
    let mut nav = NavFile::default();
    let mut file_system = System::Gps;
    let mut alpha = None;
    let mut beta = None;
    let mut saw_version = false;
    let mut ended = false;
    while let Some(line) = lines.next() {
        let n = lines.line_no();
        let lab = label(line);
        match lab {
            "RINEX VERSION / TYPE" => {
                match fortran_f64(col(line, 0, 9)).ok().flatten() {
                    Some(v) if (2.0..4.0).contains(&v) => nav.version = v,
                    _ => return Err(lines.issue(n, "unsupported or unreadable RINEX version").into()),
                }
                let t = col(line, 20, 21);
                file_system = match (nav.version < 3.0, t) {
                    (true, "N") => System::Gps,
                    (true, "G") => System::Glonass,
                    (false, "N") => {
                        System::from_letter(col(line, 40, 41).chars().next().unwrap_or('G')).unwrap_or(System::Gps)
                    }
                    _ => return Err(lines.issue(n, format!("not a navigation file (type `{t}`)")).into()),
                };
                saw_version = true;
            }
            "ION ALPHA" | "ION BETA" => {
                let mut v = [0.0; 4];
                for (i, slot) in v.iter_mut().enumerate() {
                    *slot = fortran_f64(col(line, 2 + i * 12, 14 + i * 12)).ok().flatten().unwrap_or(0.0);
                }
                if lab == "ION ALPHA" { alpha = Some(v) } else { beta = Some(v) }
            }
            "IONOSPHERIC CORR" => {
                let mut v = [0.0; 4];
                for (i, slot) in v.iter_mut().enumerate() {
                    *slot = fortran_f64(col(line, 5 + i * 12, 17 + i * 12)).ok().flatten().unwrap_or(0.0);
                }
                match col(line, 0, 4) {
                    "GPSA" => alpha = Some(v),
                    "GPSB" => beta = Some(v),
                    _ => {}
                }
            }
            "END OF HEADER" => {
                ended = true;
                break;
            }
            _ => {}
        }
    }
    if !saw_version {
        return Err(lines.issue(1, "no RINEX VERSION / TYPE line").into());
    }
    if !ended {
        return Err(lines.issue(lines.line_no(), "no END OF HEADER").into());
    }
    if let (Some(alpha), Some(beta)) = (alpha, beta) {
        nav.klobuchar = Some(KlobucharParams { alpha, beta });
    }
    let v3 = nav.version >= 3.0;
    let orbit_start = if v3 { 4 } else { 3 };
    while let Some(first) = lines.next() {
        let n = lines.line_no();
        if first.trim().is_empty() {
            continue;
        }
        let sat = if v3 {
            col(first, 0, 3).parse::<SatId>().ok()
        } else {
            col(first, 0, 2).trim().parse::<u8>().ok().filter(|p| *p > 0).map(|p| SatId::new(file_system, p))
        };
        let Some(sat) = sat else {
            nav.issues
                .push(lines.issue(n, format!("`{}` does not start a navigation record; skipped", col(first, 0, 3))));
            continue;
        };
        let orbit_lines = match sat.system {
            System::Glonass | System::Sbas => 3,
            _ => 7,
        };
        let mut orbits = Vec::with_capacity(orbit_lines);
        let mut error = None;
        for _ in 0..orbit_lines {
            // A continuation line starts with blanks; anything else is the next record.
            match lines.peek() {
                Some(l) if col(l, 0, orbit_start).trim().is_empty() && !l.trim().is_empty() => {
                    lines.next();
                    match four_values(l, orbit_start) {
                        Ok(v) => orbits.push(v),
                        Err(e) => {
                            error.get_or_insert(format!("line {}: {e}", lines.line_no()));
                            orbits.push([0.0; 4]);
                        }
                    }
                }
                _ => {
                    error.get_or_insert_with(|| format!("record has {} of {orbit_lines} orbit lines", orbits.len()));
                    break;
                }
            }
        }
        let record = error.map_or_else(|| nav_record(first, v3, sat, &orbits), Err);
        match record {
            Ok(NavRecord::Kepler(k)) => nav.kepler.push(k),
            Ok(NavRecord::Glonass(g)) => nav.glonass.push(g),
            Ok(NavRecord::Ignored) => {}
            Err(e) => nav.issues.push(lines.issue(n, format!("{sat} record skipped: {e}"))),
        }
    }
    Ok(nav)
}

enum NavRecord {
    Kepler(KeplerEphemeris),
    Glonass(GlonassEphemeris),
    Ignored,
}

fn nav_record(first: &str, v3: bool, sat: SatId, orbits: &[[f64; 4]]) -> Result<NavRecord, String> {
    let (epoch, clock_start) = if v3 {
        let y: i32 = int_field(first, 4, 8, "year")?;
        let mo: u32 = int_field(first, 9, 11, "month")?;
        let d: u32 = int_field(first, 12, 14, "day")?;
        let h: u32 = int_field(first, 15, 17, "hour")?;
        let mi: u32 = int_field(first, 18, 20, "minute")?;
        let s: u32 = int_field(first, 21, 23, "second")?;
        (gps_time_from_civil(y, mo, d, h, mi, f64::from(s)), 23)
    } else {
        let y: i32 = int_field(first, 3, 5, "year")?;
        let mo: u32 = int_field(first, 6, 8, "month")?;
        let d: u32 = int_field(first, 9, 11, "day")?;
        let h: u32 = int_field(first, 12, 14, "hour")?;
        let mi: u32 = int_field(first, 15, 17, "minute")?;
        let s = fortran_f64(col(first, 17, 22))?.unwrap_or(0.0);
        (gps_time_from_civil(four_digit_year(y), mo, d, h, mi, s), 22)
    };
    let epoch = epoch.ok_or("epoch out of range")?;
    let mut clock = [0.0; 3];
    for (i, slot) in clock.iter_mut().enumerate() {
        *slot = fortran_f64(col(first, clock_start + i * 19, clock_start + 19 + i * 19))?.unwrap_or(0.0);
    }
    let o = |line: usize, field: usize| orbits.get(line).and_then(|l| l.get(field)).copied().unwrap_or(0.0);
    match sat.system {
        System::Gps | System::Galileo | System::BeiDou | System::Qzss => {
            let is_bds = sat.system == System::BeiDou;
            let shift = if is_bds { BDT_TO_GPST_S } else { 0.0 };
            let week_raw = o(4, 2);
            if !(0.0..10_000.0).contains(&week_raw) {
                return Err(format!("week {week_raw} out of range"));
            }
            let week = week_raw as u32 + if is_bds { BDT_WEEK_OFFSET } else { 0 };
            let toe_sow = o(2, 0);
            let toe = GpsTime::from_secs_since_epoch(f64::from(week) * 604_800.0 + toe_sow + shift)
                .ok_or("toe out of range")?;
            let toc = GpsTime::from_secs_since_epoch(epoch.secs_since_epoch() + shift).ok_or("toc out of range")?;
            let mut omega0 = o(2, 2);
            if is_bds {
                // chiro-types evaluates Ω = Ω0 + … − ωe·toe with toe's GPS seconds of week;
                // BeiDou's Ω0 is referenced to the BDT week start, 14 s later.
                omega0 += chiro_types::gnss::EARTH_ROTATION_RATE * BDT_TO_GPST_S;
            }
            let sqrt_a = o(1, 3);
            if !(sqrt_a > 1000.0 && sqrt_a < 10_000.0) {
                return Err(format!("sqrt(A) {sqrt_a} is not a navigation orbit"));
            }
            let tgd = match sat.system {
                System::Galileo => o(5, 3),
                _ => o(5, 2),
            };
            Ok(NavRecord::Kepler(KeplerEphemeris {
                sat,
                toe,
                toc,
                af0: clock[0],
                af1: clock[1],
                af2: clock[2],
                sqrt_a,
                e: o(1, 1),
                i0: o(3, 0),
                omega0,
                omega: o(3, 2),
                m0: o(0, 3),
                delta_n: o(0, 2),
                idot: o(4, 0),
                omega_dot: o(3, 3),
                cuc: o(1, 0),
                cus: o(1, 2),
                crc: o(3, 1),
                crs: o(0, 1),
                cic: o(2, 1),
                cis: o(2, 3),
                tgd,
                iode: o(0, 0) as u32,
                health: o(5, 1) as u32,
                ura_m: o(5, 0),
            }))
        }
        System::Glonass => {
            // Epoch in UTC(SU) = UTC: the caller's GPS time needs the leap seconds added.
            let utc = chiro_types::Stamp::from_nanos(
                ((epoch.secs_since_epoch() + chiro_types::time::GPS_EPOCH_UNIX_S as f64) * 1e9).round() as i64,
            );
            let leap = chiro_types::time::gps_minus_utc_s(utc.as_nanos() / 1_000_000_000) as f64;
            let toe = GpsTime::from_secs_since_epoch(epoch.secs_since_epoch() + leap).ok_or("toe out of range")?;
            let km = 1000.0;
            Ok(NavRecord::Glonass(GlonassEphemeris {
                sat,
                frequency_channel: o(1, 3) as i8,
                toe,
                position: Vector3::new(o(0, 0), o(1, 0), o(2, 0)) * km,
                velocity: Vector3::new(o(0, 1), o(1, 1), o(2, 1)) * km,
                acceleration: Vector3::new(o(0, 2), o(1, 2), o(2, 2)) * km,
                tau_n: -clock[0],
                gamma_n: clock[1],
                health: o(0, 3) as u32,
            }))
        }
        System::Sbas => Ok(NavRecord::Ignored),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const OBS2: &str = "     2.10           OBSERVATION DATA    G (GPS)             RINEX VERSION / TYPE
 -3976219.5082  3382372.5671  3652512.9849                  APPROX POSITION XYZ
     4    L1    C1    L2    P2                              # / TYPES OF OBSERV
                                                            END OF HEADER
 05  4  2  0  0  0.0000000  0  2G 3G 7
  55923622.160    24767686.375    43647388.2424   24767684.8224
   -691177.898    24361933.475     -537007.1404   24361930.5994
 05  4  2  0  0 30.0000000  0  2G 3G 7
  56072048.441    24795930.6X1    43763044.9694   24795930.1344
   -701908.445    24359892.126     -545368.5974   24359888.4314
";

    #[test]
    fn rinex2_observations() {
        let f = parse_observation(OBS2, "t.05o").unwrap();
        assert_eq!(f.epochs.len(), 2);
        let e = &f.epochs[0];
        assert_eq!(e.time, Some(GpsTime { week: 1316, tow_s: 6.0 * 86_400.0 }));
        let g3 =
            e.observations.iter().find(|o| o.sat == SatId::new(System::Gps, 3) && o.signal == Signal::L1C).unwrap();
        assert_eq!(g3.pseudorange_m, Some(24_767_686.375));
        assert_eq!(g3.carrier_phase_cycles, Some(55_923_622.160));
        let g7w = e
            .observations
            .iter()
            .find(|o| o.sat == SatId::new(System::Gps, 7) && o.signal == Signal { band: 2, code: 'W' })
            .unwrap();
        assert_eq!(g7w.pseudorange_m, Some(24_361_930.599));
        // The corrupt field on the second epoch is reported with its line; the rest is kept.
        assert_eq!(f.issues.len(), 1, "{:?}", f.issues);
        assert_eq!(f.issues[0].line, 8);
        assert!(f.issues[0].to_string().starts_with("t.05o:8:"));
        assert_eq!(f.epochs[1].observations.len(), 4);
    }

    #[test]
    fn header_without_position_is_reported_not_fatal() {
        let text =
            OBS2.replace(" -3976219.5082  3382372.5671  3652512.9849", "                                          ");
        let f = parse_observation(&text, "t").unwrap();
        assert!(f.header.approx_position.is_none());
        assert!(f.issues.iter().any(|i| i.what.contains("APPROX")));
        assert_eq!(f.epochs.len(), 2);
    }

    /// A RINEX observation field: F14.3, LLI, SSI.
    fn f14(v: f64) -> String {
        format!("{v:14.3} 7")
    }

    /// A RINEX navigation field, Fortran `D19.12`.
    fn d19(v: f64) -> String {
        if v == 0.0 {
            return format!("{:>19}", "0.000000000000D+00");
        }
        let exp = v.abs().log10().floor() as i32 + 1;
        let mantissa = v / 10f64.powi(exp);
        let (mantissa, exp) = if mantissa.abs() >= 1.0 { (mantissa / 10.0, exp + 1) } else { (mantissa, exp) };
        let sign = if exp < 0 { '-' } else { '+' };
        format!("{:>15.12}D{sign}{:02}", mantissa, exp.abs())
    }

    #[test]
    fn fortran_numbers() {
        for v in [1.234e-4, -5.2e10, 0.0, 3.0, -0.001] {
            let t = d19(v);
            assert_eq!(t.len(), 19, "{t}");
            let back = fortran_f64(&t).unwrap().unwrap();
            assert!((back - v).abs() <= 1e-12 * v.abs(), "{t} -> {back}");
        }
        assert_eq!(fortran_f64("  ").unwrap(), None);
        assert!(fortran_f64("1.0X+01").is_err());
        assert!(fortran_f64("NaN").is_err());
    }

    #[test]
    fn rinex3_observations() {
        let hdr = |text: &str, label: &str| format!("{text:<60}{label}\n");
        let mut text = hdr("     3.04           OBSERVATION DATA    M", "RINEX VERSION / TYPE");
        text += &hdr("G    2 C1C L1C", "SYS / # / OBS TYPES");
        text += &hdr("E    3 C1C L1C S1C", "SYS / # / OBS TYPES");
        text += &hdr("", "END OF HEADER");
        text += "> 2020 01 05 12 00 30.0000000  0  3\n";
        text += &format!("G05{}{}\n", f14(20_000_000.123), f14(105_000_000.25));
        text += &format!("E11{}{}{:14.3}\n", f14(23_000_000.5), f14(120_000_000.75), 45.25);
        text += "X99  1.0\n";
        let f = parse_observation(&text, "m.rnx").unwrap();
        assert_eq!(f.epochs.len(), 1);
        let e = &f.epochs[0];
        assert_eq!(e.observations.len(), 2);
        let e11 = e.observations.iter().find(|o| o.sat.system == System::Galileo).unwrap();
        assert_eq!(e11.cn0_dbhz, Some(45.25));
        assert_eq!(e11.pseudorange_m, Some(23_000_000.5));
        assert_eq!(e11.carrier_phase_cycles, Some(120_000_000.75));
        assert_eq!(f.issues.len(), 1, "{:?}", f.issues);
        assert_eq!(f.issues[0].line, 5);
    }

    fn nav_record_text(head: &str, clock: [f64; 3], orbits: &[[f64; 4]]) -> String {
        let mut t = format!("{head}{}{}{}\n", d19(clock[0]), d19(clock[1]), d19(clock[2]));
        for o in orbits {
            t += &format!("    {}{}{}{}\n", d19(o[0]), d19(o[1]), d19(o[2]), d19(o[3]));
        }
        t
    }

    #[test]
    fn rinex3_navigation_and_bad_record() {
        let hdr = |text: &str, label: &str| format!("{text:<60}{label}\n");
        let mut text = hdr("     3.04           N: GNSS NAV DATA    M: Mixed", "RINEX VERSION / TYPE");
        text += &hdr("GPSA   1.1176D-08  1.4901D-08 -5.9605D-08 -5.9605D-08", "IONOSPHERIC CORR");
        text += &hdr("GPSB   8.8064D+04  1.6384D+04 -1.9661D+05 -1.3107D+05", "IONOSPHERIC CORR");
        text += &hdr("", "END OF HEADER");
        let orbits = |sqrt_a: f64, week: f64| {
            [
                [10.0, 20.0, 3e-9, 1.0],
                [1e-6, 1e-3, 2e-6, sqrt_a],
                [475_200.0, 1e-8, 2.0, 3e-8],
                [0.96, 150.0, 1.0, -5e-9],
                [1e-10, 517.0, week, 0.0],
                [3.12, 0.0, 1e-9, 2e-9],
                [475_000.0, 0.0, 0.0, 0.0],
            ]
        };
        text += &nav_record_text("E11 2020 01 05 12 00 00", [1.2345e-4, 1e-12, 0.0], &orbits(5440.6, 2087.0));
        // A record cut short: two orbit lines, then the next record starts.
        text += &nav_record_text("G05 2020 01 05 12 00 00", [1e-4, 1e-12, 0.0], &orbits(5153.6, 2087.0)[..2]);
        text += &nav_record_text("C01 2020 01 05 12 00 00", [1e-4, 1e-12, 0.0], &orbits(6493.4, 731.0));
        let nav = parse_navigation(&text, "b.rnx").unwrap();
        assert!(nav.klobuchar.is_some());
        assert_eq!(nav.kepler.len(), 2, "{:?}", nav.issues);
        assert_eq!(nav.issues.len(), 1);
        assert!(nav.issues[0].what.contains("G05"), "{:?}", nav.issues);
        assert_eq!(nav.issues[0].line, 13);
        let e = &nav.kepler[0];
        assert_eq!(e.sat, SatId::new(System::Galileo, 11));
        assert_eq!(e.toe, GpsTime { week: 2087, tow_s: 475_200.0 });
        assert_eq!(e.tgd, 2.0e-9);
        assert_eq!(e.af0, 1.2345e-4);
        let c = &nav.kepler[1];
        // BDT week 731 is GPS week 2087; BDT is 14 s behind.
        assert_eq!(c.toe, GpsTime { week: 2087, tow_s: 475_214.0 });
        assert_eq!(c.toc.tow_s, e.toc.tow_s + 14.0);
        assert_eq!(c.tgd, 1e-9);
    }

    #[test]
    fn truncated_and_garbage_input_never_panics() {
        for cut in (0..OBS2.len()).step_by(7) {
            let _ = parse_observation(&OBS2[..cut], "cut");
        }
        assert!(parse_observation("", "empty").is_err());
        assert!(parse_navigation("garbage\n\u{1F600}\n", "g").is_err());
    }
}
