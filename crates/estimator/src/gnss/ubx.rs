//! u-blox UBX binary protocol: framing (sync, length, Fletcher checksum) that survives partial
//! and corrupt packets, RXM-RAWX raw measurements, RXM-SFRBX navigation subframes decoded to
//! broadcast ephemerides (GPS LNAV, Galileo I/NAV), and NAV-PVT fixes for comparison.
//!
//! Field layouts follow the u-blox F9/X20 interface descriptions; subframe bit layouts follow
//! IS-GPS-200 §20.3.3 and the Galileo OS SIS ICD §4.3 (the same offsets RTKLIB uses).

use std::collections::HashMap;
use std::path::Path;

use chiro_types::GpsTime;
use chiro_types::gnss::{KeplerEphemeris, KlobucharParams, ObservationEpoch, SatId, SatObservation, Signal, System};

/// The two sync characters that start every UBX frame.
pub const SYNC: [u8; 2] = [0xB5, 0x62];
/// Payloads longer than this are taken as a corrupt length field (RXM-RAWX with 255
/// measurements is 8176 bytes, the largest message these readers use).
pub const MAX_PAYLOAD_LEN: usize = 8192;
/// Semicircles to radians.
const SC2RAD: f64 = std::f64::consts::PI;
/// Galileo week 0 is GPS week 1024.
const GST_WEEK_OFFSET: u32 = 1024;

/// A problem at a byte offset of a UBX stream.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{source_name} byte {offset}: {what}")]
pub struct UbxIssue {
    /// The file or stream name.
    pub source_name: String,
    /// Byte offset of the frame (or of the damage).
    pub offset: usize,
    /// What was wrong.
    pub what: String,
}

/// Why a UBX file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum UbxError {
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
}

/// One checksum-valid frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Frame<'a> {
    /// Message class.
    pub class: u8,
    /// Message id.
    pub id: u8,
    /// The payload.
    pub payload: &'a [u8],
    /// Byte offset of the first sync character.
    pub offset: usize,
}

/// The 8-bit Fletcher checksum over class, id, length and payload.
pub fn checksum(bytes: &[u8]) -> (u8, u8) {
    let (mut a, mut b) = (0u8, 0u8);
    for &x in bytes {
        a = a.wrapping_add(x);
        b = b.wrapping_add(a);
    }
    (a, b)
}

/// Encodes a frame (for tests and tools that write UBX).
pub fn encode_frame(class: u8, id: u8, payload: &[u8]) -> Vec<u8> {
    let len = u16::try_from(payload.len()).unwrap_or(u16::MAX);
    let mut out = Vec::with_capacity(payload.len() + 8);
    out.extend_from_slice(&SYNC);
    out.extend_from_slice(&[class, id]);
    out.extend_from_slice(&len.to_le_bytes());
    out.extend_from_slice(payload.get(..usize::from(len)).unwrap_or(payload));
    let (a, b) = checksum(out.get(2..).unwrap_or(&[]));
    out.extend_from_slice(&[a, b]);
    out
}

/// Iterates over the frames of a byte stream. A frame with a bad checksum, an absurd length
/// or cut off by the end of the stream is reported as an `Err` and scanning resumes one byte
/// after its sync characters, so that good frames after the damage are still found.
#[derive(Debug, Clone)]
pub struct Frames<'a> {
    bytes: &'a [u8],
    pos: usize,
}

/// The frames of `bytes`.
pub fn frames(bytes: &[u8]) -> Frames<'_> {
    Frames { bytes, pos: 0 }
}

/// Why a frame was rejected (offset is that of its sync characters).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameError {
    /// The checksum does not match.
    Checksum {
        /// Offset.
        offset: usize,
    },
    /// The length field exceeds [`MAX_PAYLOAD_LEN`].
    Length {
        /// Offset.
        offset: usize,
        /// The length read.
        len: usize,
    },
    /// The stream ends inside the frame.
    Truncated {
        /// Offset.
        offset: usize,
    },
}

impl FrameError {
    /// Byte offset of the rejected frame.
    pub fn offset(&self) -> usize {
        match self {
            FrameError::Checksum { offset } | FrameError::Length { offset, .. } | FrameError::Truncated { offset } => {
                *offset
            }
        }
    }
}

impl std::fmt::Display for FrameError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FrameError::Checksum { .. } => write!(f, "bad checksum; frame skipped"),
            FrameError::Length { len, .. } => write!(f, "length {len} exceeds {MAX_PAYLOAD_LEN}; resynchronising"),
            FrameError::Truncated { .. } => write!(f, "stream ends inside a frame"),
        }
    }
}

impl<'a> Iterator for Frames<'a> {
    type Item = Result<Frame<'a>, FrameError>;

    fn next(&mut self) -> Option<Self::Item> {
        let rest = self.bytes.get(self.pos..)?;
        let start = self.pos + rest.windows(2).position(|w| w == SYNC)?;
        let Some(header) = self.bytes.get(start..start + 6) else {
            self.pos = self.bytes.len();
            return Some(Err(FrameError::Truncated { offset: start }));
        };
        let (class, id) = (header[2], header[3]);
        let len = usize::from(u16::from_le_bytes([header[4], header[5]]));
        if len > MAX_PAYLOAD_LEN {
            self.pos = start + 1;
            return Some(Err(FrameError::Length { offset: start, len }));
        }
        let end = start + 8 + len;
        let Some(frame) = self.bytes.get(start..end) else {
            self.pos = start + 1;
            return Some(Err(FrameError::Truncated { offset: start }));
        };
        let (a, b) = checksum(&frame[2..6 + len]);
        if (a, b) != (frame[6 + len], frame[7 + len]) {
            self.pos = start + 1;
            return Some(Err(FrameError::Checksum { offset: start }));
        }
        self.pos = end;
        Some(Ok(Frame { class, id, payload: &frame[6..6 + len], offset: start }))
    }
}

fn u16_at(p: &[u8], i: usize) -> Option<u16> {
    Some(u16::from_le_bytes(p.get(i..i + 2)?.try_into().ok()?))
}
fn u32_at(p: &[u8], i: usize) -> Option<u32> {
    Some(u32::from_le_bytes(p.get(i..i + 4)?.try_into().ok()?))
}
fn i32_at(p: &[u8], i: usize) -> Option<i32> {
    Some(i32::from_le_bytes(p.get(i..i + 4)?.try_into().ok()?))
}
fn f32_at(p: &[u8], i: usize) -> Option<f32> {
    Some(f32::from_le_bytes(p.get(i..i + 4)?.try_into().ok()?))
}
fn f64_at(p: &[u8], i: usize) -> Option<f64> {
    Some(f64::from_le_bytes(p.get(i..i + 8)?.try_into().ok()?))
}

/// The RINEX 3 signal of a u-blox (gnssId, sigId) pair (u-blox F9/X20 interface, table
/// "GNSS signal identifiers").
pub fn ublox_signal(system: System, sig_id: u8) -> Option<Signal> {
    let s = |band: u8, code: char| Some(Signal { band, code });
    match (system, sig_id) {
        (System::Gps, 0) | (System::Sbas, 0) | (System::Qzss, 0) | (System::Glonass, 0) | (System::Galileo, 0) => {
            s(1, 'C')
        }
        (System::Gps, 3) | (System::Qzss, 5) => s(2, 'L'),
        (System::Gps, 4) | (System::Qzss, 4) => s(2, 'S'),
        (System::Gps, 6) | (System::Qzss, 8) => s(5, 'I'),
        (System::Gps, 7) | (System::Qzss, 9) => s(5, 'Q'),
        (System::Qzss, 1) => s(1, 'Z'),
        (System::Glonass, 2) => s(2, 'C'),
        (System::Galileo, 1) => s(1, 'B'),
        (System::Galileo, 3) => s(5, 'I'),
        (System::Galileo, 4) => s(5, 'Q'),
        (System::Galileo, 5) => s(7, 'I'),
        (System::Galileo, 6) => s(7, 'Q'),
        (System::Galileo, 8) => s(6, 'B'),
        (System::Galileo, 9) => s(6, 'C'),
        (System::BeiDou, 0) | (System::BeiDou, 1) => s(2, 'I'),
        (System::BeiDou, 2) | (System::BeiDou, 3) => s(7, 'I'),
        (System::BeiDou, 4) | (System::BeiDou, 10) => s(6, 'I'),
        (System::BeiDou, 5) => s(1, 'P'),
        (System::BeiDou, 6) => s(1, 'D'),
        (System::BeiDou, 7) => s(5, 'P'),
        (System::BeiDou, 8) => s(5, 'D'),
        _ => None,
    }
}

/// One decoded RXM-RAWX message.
#[derive(Debug, Clone, PartialEq)]
pub struct RawxEpoch {
    /// The measurements, with the receiver time.
    pub epoch: ObservationEpoch,
    /// GPS week of the receiver time.
    pub week: u16,
    /// GPS − UTC leap seconds as the receiver knows them.
    pub leap_s: i8,
    /// Measurements skipped (unknown satellite or signal).
    pub skipped: usize,
}

/// Decodes an RXM-RAWX payload.
pub fn decode_rawx(p: &[u8]) -> Result<RawxEpoch, String> {
    const MEAS_LEN: usize = 32;
    let rcv_tow = f64_at(p, 0).ok_or("payload shorter than 16 bytes")?;
    let week = u16_at(p, 8).ok_or("payload shorter than 16 bytes")?;
    let leap_s = *p.get(10).ok_or("payload shorter than 16 bytes")? as i8;
    let num = usize::from(*p.get(11).ok_or("payload shorter than 16 bytes")?);
    if p.len() != 16 + num * MEAS_LEN {
        return Err(format!("length {} does not match {num} measurements", p.len()));
    }
    if !(rcv_tow.is_finite() && (0.0..604_800.0).contains(&rcv_tow)) {
        return Err(format!("receiver time of week {rcv_tow} out of range"));
    }
    let time = GpsTime { week: u32::from(week), tow_s: rcv_tow };
    let mut observations = Vec::with_capacity(num);
    let mut skipped = 0;
    for k in 0..num {
        let m = &p[16 + k * MEAS_LEN..16 + (k + 1) * MEAS_LEN];
        let (gnss_id, sv_id, sig_id) = (m[20], m[21], m[22]);
        let Some(system) = System::from_ublox_gnss_id(gnss_id) else {
            skipped += 1;
            continue;
        };
        let sig = ublox_signal(system, sig_id);
        if sv_id == 0 || sv_id == 255 || sig.is_none() {
            skipped += 1;
            continue;
        }
        let Some(signal) = sig else { continue };
        let mut obs = SatObservation::new(SatId::new(system, sv_id), signal);
        let trk = m[30];
        let pr = f64_at(m, 0).unwrap_or(f64::NAN);
        let cp = f64_at(m, 8).unwrap_or(f64::NAN);
        let dop = f32_at(m, 16).map_or(f64::NAN, f64::from);
        if trk & 0x01 != 0 && pr.is_finite() {
            obs.pseudorange_m = Some(pr);
            obs.pseudorange_std_m = Some(0.01 * f64::from(1u32 << (m[27] & 0x0F)));
        }
        if trk & 0x02 != 0 && cp.is_finite() && cp != 0.0 {
            obs.carrier_phase_cycles = Some(cp);
        }
        if dop.is_finite() {
            obs.doppler_hz = Some(dop);
        }
        obs.cn0_dbhz = Some(f64::from(m[26]));
        obs.lock_time_s = u16_at(m, 24).map(|ms| f64::from(ms) * 1e-3);
        observations.push(obs);
    }
    Ok(RawxEpoch { epoch: ObservationEpoch { time: Some(time), observations }, week, leap_s, skipped })
}

/// The receiver's own fix (NAV-PVT), for comparison.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavPvt {
    /// GPS time of week of the navigation epoch, ms.
    pub itow_ms: u32,
    /// Fix type (0 none, 2 2-D, 3 3-D, 4 GNSS + dead reckoning).
    pub fix_type: u8,
    /// Satellites used.
    pub num_sv: u8,
    /// Latitude, degrees.
    pub lat_deg: f64,
    /// Longitude, degrees.
    pub lon_deg: f64,
    /// Height above the ellipsoid, m.
    pub height_m: f64,
    /// Height above mean sea level (the receiver's geoid), m.
    pub height_msl_m: f64,
    /// Horizontal accuracy estimate, m.
    pub h_acc_m: f64,
}

/// Decodes a NAV-PVT payload (92 bytes).
pub fn decode_nav_pvt(p: &[u8]) -> Result<NavPvt, String> {
    if p.len() < 92 {
        return Err(format!("NAV-PVT of {} bytes (92 expected)", p.len()));
    }
    let short = || "NAV-PVT too short".to_owned();
    Ok(NavPvt {
        itow_ms: u32_at(p, 0).ok_or_else(short)?,
        fix_type: p[20],
        num_sv: p[23],
        lon_deg: f64::from(i32_at(p, 24).ok_or_else(short)?) * 1e-7,
        lat_deg: f64::from(i32_at(p, 28).ok_or_else(short)?) * 1e-7,
        height_m: f64::from(i32_at(p, 32).ok_or_else(short)?) * 1e-3,
        height_msl_m: f64::from(i32_at(p, 36).ok_or_else(short)?) * 1e-3,
        h_acc_m: f64::from(u32_at(p, 40).ok_or_else(short)?) * 1e-3,
    })
}

/// Unsigned bits `[pos, pos+len)` of a big-endian bit string (len ≤ 32); 0 past the end.
fn bits_u(buf: &[u8], pos: usize, len: usize) -> u32 {
    let mut v: u32 = 0;
    for i in pos..pos + len {
        let bit = buf.get(i / 8).map_or(0, |b| (b >> (7 - i % 8)) & 1);
        v = (v << 1) | u32::from(bit);
    }
    v
}

/// Two's-complement signed bits.
fn bits_s(buf: &[u8], pos: usize, len: usize) -> i64 {
    let u = i64::from(bits_u(buf, pos, len));
    if len > 0 && u & (1 << (len - 1)) != 0 { u - (1 << len) } else { u }
}

fn set_bits(buf: &mut [u8], pos: usize, len: usize, value: u32) {
    for i in 0..len {
        let bit = (value >> (len - 1 - i)) & 1;
        let p = pos + i;
        if let Some(b) = buf.get_mut(p / 8) {
            let mask = 1 << (7 - p % 8);
            if bit == 1 { *b |= mask } else { *b &= !mask }
        }
    }
}

/// CRC-24Q (polynomial 0x1864CFB), as Galileo I/NAV and RTCM 3 use.
pub fn crc24q(bytes: &[u8]) -> u32 {
    let mut crc: u32 = 0;
    for &b in bytes {
        crc ^= u32::from(b) << 16;
        for _ in 0..8 {
            crc <<= 1;
            if crc & 0x100_0000 != 0 {
                crc ^= 0x186_4CFB;
            }
        }
    }
    crc & 0xFF_FFFF
}

/// GPS URA index to metres (IS-GPS-200 §20.3.3.3.1.3).
fn gps_ura_m(index: u32) -> f64 {
    const TABLE: [f64; 15] =
        [2.4, 3.4, 4.85, 6.85, 9.65, 13.65, 24.0, 48.0, 96.0, 192.0, 384.0, 768.0, 1536.0, 3072.0, 6144.0];
    TABLE.get(index as usize).copied().unwrap_or(6144.0)
}

/// Galileo SISA index to metres (OS SIS ICD §5.1.12).
fn galileo_sisa_m(i: u32) -> f64 {
    let i = f64::from(i);
    match i {
        _ if i < 50.0 => i * 0.01,
        _ if i < 75.0 => 0.5 + (i - 50.0) * 0.02,
        _ if i < 100.0 => 1.0 + (i - 75.0) * 0.04,
        _ if i < 126.0 => 2.0 + (i - 100.0) * 0.16,
        _ => 6144.0,
    }
}

/// The full week nearest to `hint` whose value modulo `modulus` is `truncated`.
fn resolve_week(truncated: u32, modulus: u32, hint: u32) -> u32 {
    let base = hint - hint % modulus + truncated;
    [base.saturating_sub(modulus), base, base + modulus].into_iter().min_by_key(|w| w.abs_diff(hint)).unwrap_or(base)
}

/// A time of week placed within ±half a week of the transmission time.
fn time_near(week: u32, sow: f64, transmit_sow: f64) -> Option<GpsTime> {
    let mut w = i64::from(week);
    if sow < transmit_sow - 302_400.0 {
        w += 1;
    } else if sow > transmit_sow + 302_400.0 {
        w -= 1;
    }
    GpsTime::from_secs_since_epoch(w as f64 * 604_800.0 + sow)
}

/// What an SFRBX message yielded.
#[derive(Debug, Clone, PartialEq)]
pub enum NavEvent {
    /// A complete, consistent ephemeris.
    Ephemeris(KeplerEphemeris),
    /// GPS Klobuchar coefficients (LNAV subframe 4 page 18).
    Klobuchar(KlobucharParams),
}

/// Assembles navigation subframes per satellite into ephemerides.
#[derive(Debug, Default, Clone)]
pub struct NavDecoder {
    gps: HashMap<u8, [Option<[u8; 30]>; 3]>,
    galileo: HashMap<u8, [Option<[u8; 16]>; 6]>,
    /// Subframes rejected (preamble, parity-free consistency, CRC), with reasons.
    pub rejected: usize,
}

impl NavDecoder {
    /// A decoder with no subframes.
    pub fn new() -> Self {
        Self::default()
    }

    /// Feeds one RXM-SFRBX payload; `week_hint` is the current GPS week (from RXM-RAWX) to
    /// resolve the broadcast's truncated week numbers.
    pub fn feed(&mut self, p: &[u8], week_hint: u32) -> Result<Option<NavEvent>, String> {
        let (gnss_id, sv_id, sig_id, num_words) = (
            *p.first().ok_or("empty")?,
            *p.get(1).ok_or("short")?,
            *p.get(2).ok_or("short")?,
            *p.get(4).ok_or("short")?,
        );
        let num_words = usize::from(num_words);
        if p.len() != 8 + 4 * num_words {
            return Err(format!("length {} does not match {num_words} words", p.len()));
        }
        let words: Vec<u32> = (0..num_words).filter_map(|i| u32_at(p, 8 + 4 * i)).collect();
        match (System::from_ublox_gnss_id(gnss_id), sig_id) {
            (Some(System::Gps), 0) if num_words == 10 => self.gps_lnav(sv_id, &words, week_hint),
            (Some(System::Galileo), 1 | 5) if num_words == 8 => self.galileo_inav(sv_id, &words, week_hint),
            _ => Ok(None),
        }
    }

    fn gps_lnav(&mut self, prn: u8, words: &[u32], week_hint: u32) -> Result<Option<NavEvent>, String> {
        const PREAMBLE: u32 = 0x8B;
        let mut buf = [0u8; 30];
        for (i, w) in words.iter().enumerate() {
            set_bits(&mut buf, i * 24, 24, (w >> 6) & 0xFF_FFFF);
        }
        if bits_u(&buf, 0, 8) != PREAMBLE {
            self.rejected += 1;
            return Err(format!("G{prn:02}: subframe preamble {:#x}", bits_u(&buf, 0, 8)));
        }
        let id = bits_u(&buf, 43, 3);
        match id {
            1..=3 => {
                let slot = self.gps.entry(prn).or_default();
                slot[id as usize - 1] = Some(buf);
                let [Some(s1), Some(s2), Some(s3)] = *slot else { return Ok(None) };
                let iodc = bits_u(&s1, 70, 2) << 8 | bits_u(&s1, 168, 8);
                let (iode2, iode3) = (bits_u(&s2, 48, 8), bits_u(&s3, 216, 8));
                if iode2 != iode3 || iode2 != iodc & 0xFF {
                    return Ok(None);
                }
                let eph = decode_gps_ephemeris(prn, &s1, &s2, &s3, week_hint).inspect_err(|_| self.rejected += 1)?;
                self.gps.remove(&prn);
                Ok(Some(NavEvent::Ephemeris(eph)))
            }
            4 => {
                // Page 18 (SV id 56) carries the ionosphere.
                if bits_u(&buf, 50, 6) != 56 {
                    return Ok(None);
                }
                let s = |pos, len, scale: f64| bits_s(&buf, pos, len) as f64 * scale;
                let alpha = [
                    s(56, 8, 2f64.powi(-30)),
                    s(64, 8, 2f64.powi(-27)),
                    s(72, 8, 2f64.powi(-24)),
                    s(80, 8, 2f64.powi(-24)),
                ];
                let beta = [
                    s(88, 8, 2f64.powi(11)),
                    s(96, 8, 2f64.powi(14)),
                    s(104, 8, 2f64.powi(16)),
                    s(112, 8, 2f64.powi(16)),
                ];
                Ok(Some(NavEvent::Klobuchar(KlobucharParams { alpha, beta })))
            }
            5 => Ok(None),
            _ => {
                self.rejected += 1;
                Err(format!("G{prn:02}: subframe id {id}"))
            }
        }
    }

    fn galileo_inav(&mut self, prn: u8, words: &[u32], week_hint: u32) -> Result<Option<NavEvent>, String> {
        let mut buf = [0u8; 32];
        for (i, w) in words.iter().enumerate() {
            set_bits(&mut buf, i * 32, 32, *w);
        }
        let (even, odd) = buf.split_at(16);
        let (part1, page1, part2, page2) =
            (bits_u(even, 0, 1), bits_u(even, 1, 1), bits_u(odd, 0, 1), bits_u(odd, 1, 1));
        if page1 == 1 || page2 == 1 {
            return Ok(None); // alert page
        }
        if part1 != 0 || part2 != 1 {
            self.rejected += 1;
            return Err(format!("E{prn:02}: page parts out of order"));
        }
        // CRC over 4 zero bits, the even part's 114 bits and the odd part's 82 bits.
        let mut crc_buf = [0u8; 25];
        for i in 0..15 {
            set_bits(&mut crc_buf, 4 + i * 8, 8, bits_u(even, i * 8, 8));
        }
        for i in 0..11 {
            set_bits(&mut crc_buf, 118 + i * 8, 8, bits_u(odd, i * 8, 8));
        }
        if crc24q(&crc_buf) != bits_u(odd, 82, 24) {
            self.rejected += 1;
            return Err(format!("E{prn:02}: I/NAV CRC mismatch"));
        }
        let word_type = bits_u(even, 2, 6) as usize;
        if word_type > 5 {
            return Ok(None);
        }
        // The 128-bit word: 112 bits of the even part then 16 of the odd part.
        let mut word = [0u8; 16];
        for (i, byte) in word.iter_mut().enumerate() {
            *byte = if i < 14 { bits_u(even, 2 + i * 8, 8) } else { bits_u(odd, 2 + (i - 14) * 8, 8) } as u8;
        }
        let slot = self.galileo.entry(prn).or_default();
        slot[word_type] = Some(word);
        if word_type != 5 {
            return Ok(None);
        }
        let [_, Some(w1), Some(w2), Some(w3), Some(w4), Some(w5)] = *slot else { return Ok(None) };
        let iods = [bits_u(&w1, 6, 10), bits_u(&w2, 6, 10), bits_u(&w3, 6, 10), bits_u(&w4, 6, 10)];
        if iods.iter().any(|i| *i != iods[0]) {
            return Ok(None);
        }
        let eph =
            decode_galileo_ephemeris(prn, &w1, &w2, &w3, &w4, &w5, week_hint).inspect_err(|_| self.rejected += 1)?;
        Ok(Some(NavEvent::Ephemeris(eph)))
    }
}

fn decode_gps_ephemeris(prn: u8, s1: &[u8], s2: &[u8], s3: &[u8], week_hint: u32) -> Result<KeplerEphemeris, String> {
    let p2 = |e: i32| 2f64.powi(e);
    let su = |b: &[u8], pos, len, scale: f64| f64::from(bits_u(b, pos, len)) * scale;
    let ss = |b: &[u8], pos, len, scale: f64| bits_s(b, pos, len) as f64 * scale;
    let transmit_sow = f64::from(bits_u(s1, 24, 17)) * 6.0;
    let week = resolve_week(bits_u(s1, 48, 10), 1024, week_hint);
    let tgd_raw = bits_s(s1, 160, 8);
    let toc_sow = su(s1, 176, 16, 16.0);
    let toe_sow = su(s2, 216, 16, 16.0);
    let toe = time_near(week, toe_sow, transmit_sow).ok_or("toe out of range")?;
    let toc = time_near(week, toc_sow, transmit_sow).ok_or("toc out of range")?;
    let sqrt_a = su(s2, 184, 32, p2(-19));
    let e = su(s2, 136, 32, p2(-33));
    if !(4000.0..6000.0).contains(&sqrt_a) || e > 0.1 {
        return Err(format!("G{prn:02}: implausible orbit (sqrt A {sqrt_a}, e {e})"));
    }
    Ok(KeplerEphemeris {
        sat: SatId::new(System::Gps, prn),
        toe,
        toc,
        af0: ss(s1, 216, 22, p2(-31)),
        af1: ss(s1, 200, 16, p2(-43)),
        af2: ss(s1, 192, 8, p2(-55)),
        sqrt_a,
        e,
        i0: ss(s3, 112, 32, p2(-31) * SC2RAD),
        omega0: ss(s3, 64, 32, p2(-31) * SC2RAD),
        omega: ss(s3, 160, 32, p2(-31) * SC2RAD),
        m0: ss(s2, 88, 32, p2(-31) * SC2RAD),
        delta_n: ss(s2, 72, 16, p2(-43) * SC2RAD),
        idot: ss(s3, 224, 14, p2(-43) * SC2RAD),
        omega_dot: ss(s3, 192, 24, p2(-43) * SC2RAD),
        cuc: ss(s2, 120, 16, p2(-29)),
        cus: ss(s2, 168, 16, p2(-29)),
        crc: ss(s3, 144, 16, p2(-5)),
        crs: ss(s2, 56, 16, p2(-5)),
        cic: ss(s3, 48, 16, p2(-29)),
        cis: ss(s3, 96, 16, p2(-29)),
        tgd: if tgd_raw == -128 { 0.0 } else { tgd_raw as f64 * p2(-31) },
        iode: bits_u(s2, 48, 8),
        health: bits_u(s1, 64, 6),
        ura_m: gps_ura_m(bits_u(s1, 60, 4)),
    })
}

fn decode_galileo_ephemeris(
    prn: u8,
    w1: &[u8],
    w2: &[u8],
    w3: &[u8],
    w4: &[u8],
    w5: &[u8],
    week_hint: u32,
) -> Result<KeplerEphemeris, String> {
    let p2 = |e: i32| 2f64.powi(e);
    let su = |b: &[u8], pos, len, scale: f64| f64::from(bits_u(b, pos, len)) * scale;
    let ss = |b: &[u8], pos, len, scale: f64| bits_s(b, pos, len) as f64 * scale;
    // Word 5: type 6, ai 36, region flags 5, BGD 10 + 10, health 2 + 2 + 1 + 1, WN 12, TOW 20.
    let bgd_e5b = ss(w5, 57, 10, p2(-32));
    let (e5b_hs, e1b_hs, e5b_dvs, e1b_dvs) =
        (bits_u(w5, 67, 2), bits_u(w5, 69, 2), bits_u(w5, 71, 1), bits_u(w5, 72, 1));
    let week_gst = bits_u(w5, 73, 12);
    let tow = f64::from(bits_u(w5, 85, 20));
    let week = resolve_week(week_gst + GST_WEEK_OFFSET, 4096, week_hint);
    let toe_sow = su(w1, 16, 14, 60.0);
    let toc_sow = su(w4, 54, 14, 60.0);
    let toe = time_near(week, toe_sow, tow).ok_or("toe out of range")?;
    let toc = time_near(week, toc_sow, tow).ok_or("toc out of range")?;
    let sqrt_a = su(w1, 94, 32, p2(-19));
    let e = su(w1, 62, 32, p2(-33));
    // E14 and E18 fly the eccentric orbit of their launch anomaly (e ≈ 0.16).
    if !(5000.0..6000.0).contains(&sqrt_a) || e > 0.2 {
        return Err(format!("E{prn:02}: implausible orbit (sqrt A {sqrt_a}, e {e})"));
    }
    let _ = (e5b_hs, e5b_dvs);
    Ok(KeplerEphemeris {
        sat: SatId::new(System::Galileo, prn),
        toe,
        toc,
        af0: ss(w4, 68, 31, p2(-34)),
        af1: ss(w4, 99, 21, p2(-46)),
        af2: ss(w4, 120, 6, p2(-59)),
        sqrt_a,
        e,
        i0: ss(w2, 48, 32, p2(-31) * SC2RAD),
        omega0: ss(w2, 16, 32, p2(-31) * SC2RAD),
        omega: ss(w2, 80, 32, p2(-31) * SC2RAD),
        m0: ss(w1, 30, 32, p2(-31) * SC2RAD),
        delta_n: ss(w3, 40, 16, p2(-43) * SC2RAD),
        idot: ss(w2, 112, 14, p2(-43) * SC2RAD),
        omega_dot: ss(w3, 16, 24, p2(-43) * SC2RAD),
        cuc: ss(w3, 56, 16, p2(-29)),
        cus: ss(w3, 72, 16, p2(-29)),
        crc: ss(w3, 88, 16, p2(-5)),
        crs: ss(w3, 104, 16, p2(-5)),
        cic: ss(w4, 22, 16, p2(-29)),
        cis: ss(w4, 38, 16, p2(-29)),
        tgd: bgd_e5b,
        iode: bits_u(w1, 6, 10),
        // E1-B signal health and data validity: any non-zero bit makes the E1 user skip it.
        health: (e1b_hs << 1) | e1b_dvs,
        ura_m: galileo_sisa_m(bits_u(w3, 120, 8)),
    })
}

/// Everything read from a UBX log.
#[derive(Debug, Clone, Default)]
pub struct UbxLog {
    /// RXM-RAWX epochs in stream order.
    pub epochs: Vec<ObservationEpoch>,
    /// Ephemerides decoded from RXM-SFRBX, in the order they completed.
    pub ephemerides: Vec<KeplerEphemeris>,
    /// The last GPS Klobuchar coefficients broadcast.
    pub klobuchar: Option<KlobucharParams>,
    /// NAV-PVT fixes.
    pub pvt: Vec<NavPvt>,
    /// Valid frames by (class, id).
    pub frame_counts: Vec<((u8, u8), usize)>,
    /// Damaged frames and undecodable messages, with where and why.
    pub issues: Vec<UbxIssue>,
}

/// Reads a UBX file.
pub fn read_file(path: &Path) -> Result<UbxLog, UbxError> {
    let bytes = std::fs::read(path).map_err(|source| UbxError::Io { path: path.display().to_string(), source })?;
    Ok(parse(&bytes, &path.display().to_string()))
}

/// Message ids this reader decodes.
const RXM: u8 = 0x02;
const RXM_RAWX: u8 = 0x15;
const RXM_SFRBX: u8 = 0x13;
const NAV: u8 = 0x01;
const NAV_PVT: u8 = 0x07;

/// Parses a UBX byte stream; `source_name` names it in issues.
pub fn parse(bytes: &[u8], source_name: &str) -> UbxLog {
    let mut log = UbxLog::default();
    let issue = |offset, what: String| UbxIssue { source_name: source_name.to_owned(), offset, what };
    // The first receiver week resolves the broadcast weeks of subframes that precede any RAWX.
    let mut week_hint = frames(bytes)
        .filter_map(Result::ok)
        .find(|f| (f.class, f.id) == (RXM, RXM_RAWX))
        .and_then(|f| u16_at(f.payload, 8))
        .map(u32::from);
    let mut decoder = NavDecoder::new();
    let mut counts: HashMap<(u8, u8), usize> = HashMap::new();
    for frame in frames(bytes) {
        let f = match frame {
            Ok(f) => f,
            Err(e) => {
                log.issues.push(issue(e.offset(), e.to_string()));
                continue;
            }
        };
        *counts.entry((f.class, f.id)).or_default() += 1;
        match (f.class, f.id) {
            (RXM, RXM_RAWX) => match decode_rawx(f.payload) {
                Ok(r) => {
                    week_hint = Some(u32::from(r.week));
                    log.epochs.push(r.epoch);
                }
                Err(e) => log.issues.push(issue(f.offset, format!("RXM-RAWX: {e}"))),
            },
            (RXM, RXM_SFRBX) => {
                let Some(week) = week_hint else { continue };
                match decoder.feed(f.payload, week) {
                    Ok(Some(NavEvent::Ephemeris(e))) => log.ephemerides.push(e),
                    Ok(Some(NavEvent::Klobuchar(k))) => log.klobuchar = Some(k),
                    Ok(None) => {}
                    Err(e) => log.issues.push(issue(f.offset, format!("RXM-SFRBX: {e}"))),
                }
            }
            (NAV, NAV_PVT) => match decode_nav_pvt(f.payload) {
                Ok(p) => log.pvt.push(p),
                Err(e) => log.issues.push(issue(f.offset, e)),
            },
            _ => {}
        }
    }
    let mut counts: Vec<_> = counts.into_iter().collect();
    counts.sort();
    log.frame_counts = counts;
    log
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn stream(payloads: &[Vec<u8>]) -> (Vec<u8>, Vec<(usize, usize)>) {
        let mut bytes = Vec::new();
        let mut spans = Vec::new();
        for (i, p) in payloads.iter().enumerate() {
            let start = bytes.len();
            bytes.extend(encode_frame(0x02, i as u8, p));
            spans.push((start, bytes.len()));
        }
        (bytes, spans)
    }

    fn good(bytes: &[u8]) -> Vec<(usize, u8, Vec<u8>)> {
        frames(bytes).filter_map(Result::ok).map(|f| (f.offset, f.id, f.payload.to_vec())).collect()
    }

    #[test]
    fn frames_round_trip_and_checksum() {
        let (bytes, spans) = stream(&[vec![1, 2, 3], vec![], vec![0xB5, 0x62, 0x02, 0x15, 9]]);
        let g = good(&bytes);
        assert_eq!(g.len(), 3);
        assert_eq!(g[2].2, vec![0xB5, 0x62, 0x02, 0x15, 9]);
        assert_eq!(g[1].0, spans[1].0);
        // A checksum of a known frame (UBX-ACK-ACK for CFG-PRT: B5 62 05 01 02 00 06 00 0E 37).
        let ack = encode_frame(0x05, 0x01, &[0x06, 0x00]);
        assert_eq!(&ack[ack.len() - 2..], &[0x0E, 0x37]);
    }

    #[test]
    fn garbage_between_frames_is_skipped() {
        let (a, _) = stream(&[vec![7; 10]]);
        let mut bytes = vec![0xB5, 0x62, 0xFF];
        bytes.extend_from_slice(&a);
        bytes.extend_from_slice(&[0xB5, 0x62, 0x01, 0x07, 0xFF, 0xFF]);
        bytes.extend_from_slice(&a);
        let results: Vec<_> = frames(&bytes).collect();
        assert_eq!(results.iter().filter(|r| r.is_ok()).count(), 2);
        assert!(results.iter().any(|r| matches!(r, Err(FrameError::Length { .. }))));
    }

    proptest! {
        #[test]
        fn truncation_never_loses_earlier_frames(
            payloads in proptest::collection::vec(proptest::collection::vec(any::<u8>(), 0..300), 1..12),
            cut_frac in 0.0f64..1.0,
        ) {
            let (bytes, spans) = stream(&payloads);
            let cut = (bytes.len() as f64 * cut_frac) as usize;
            let got = good(&bytes[..cut]);
            let expected = spans.iter().filter(|(_, end)| *end <= cut).count();
            prop_assert!(got.len() >= expected);
            prop_assert_eq!(&got[..expected], &good(&bytes)[..expected]);
        }

        #[test]
        fn corruption_never_loses_frames_before_it(
            payloads in proptest::collection::vec(proptest::collection::vec(any::<u8>(), 0..300), 1..12),
            at_frac in 0.0f64..1.0,
            value in any::<u8>(),
            extra in proptest::collection::vec(any::<u8>(), 0..40),
        ) {
            let (mut bytes, spans) = stream(&payloads);
            let at = ((bytes.len() as f64 * at_frac) as usize).min(bytes.len() - 1);
            bytes[at] = value;
            // And random junk spliced in after the damaged byte.
            let tail = bytes.split_off(at + 1);
            bytes.extend_from_slice(&extra);
            bytes.extend_from_slice(&tail);
            let got = good(&bytes);
            let before = spans.iter().filter(|(_, end)| *end <= at).count();
            let clean = stream(&payloads).0;
            prop_assert_eq!(&got[..before], &good(&clean)[..before]);
            // Frames that start after the damage (and the junk) are found again.
            let after = spans.iter().filter(|(start, _)| *start > at).count();
            prop_assert!(got.len() >= before + after.saturating_sub(1), "{} < {} + {}", got.len(), before, after);
            // Decoding a damaged stream never panics.
            let _ = parse(&bytes, "damaged");
        }

        #[test]
        fn message_decoders_never_panic(p in proptest::collection::vec(any::<u8>(), 0..400), week in 0u32..4000) {
            let _ = decode_rawx(&p);
            let _ = decode_nav_pvt(&p);
            let mut d = NavDecoder::new();
            let _ = d.feed(&p, week);
        }
    }

    #[test]
    fn rawx_layout() {
        let mut p = vec![0u8; 16 + 32];
        p[0..8].copy_from_slice(&408_639.748f64.to_le_bytes());
        p[8..10].copy_from_slice(&2381u16.to_le_bytes());
        p[10] = 18;
        p[11] = 1;
        let m = &mut p[16..];
        m[0..8].copy_from_slice(&21_000_000.5f64.to_le_bytes());
        m[8..16].copy_from_slice(&110_000_000.25f64.to_le_bytes());
        m[16..20].copy_from_slice(&(-1234.5f32).to_le_bytes());
        m[20] = 2; // Galileo
        m[21] = 26;
        m[22] = 0; // E1C
        m[24..26].copy_from_slice(&5000u16.to_le_bytes());
        m[26] = 45;
        m[27] = 3;
        m[30] = 0x03;
        let r = decode_rawx(&p).unwrap();
        assert_eq!(r.week, 2381);
        let o = r.epoch.observations[0];
        assert_eq!(o.sat, SatId::new(System::Galileo, 26));
        assert_eq!(o.signal, Signal::L1C);
        assert_eq!(o.pseudorange_m, Some(21_000_000.5));
        assert_eq!(o.carrier_phase_cycles, Some(110_000_000.25));
        assert_eq!(o.doppler_hz, Some(-1234.5));
        assert_eq!(o.cn0_dbhz, Some(45.0));
        assert_eq!(o.lock_time_s, Some(5.0));
        assert_eq!(o.pseudorange_std_m, Some(0.08));
        assert!(decode_rawx(&p[..40]).is_err());
    }

    #[test]
    fn bit_helpers_and_crc() {
        let mut b = [0u8; 8];
        set_bits(&mut b, 3, 13, 0x1ABC);
        assert_eq!(bits_u(&b, 3, 13), 0x1ABC);
        set_bits(&mut b, 20, 8, 0x80);
        assert_eq!(bits_s(&b, 20, 8), -128);
        assert_eq!(bits_u(&b, 60, 10), 0, "past the end reads zero");
        // CRC-24Q check value of "123456789".
        assert_eq!(crc24q(b"123456789"), 0xCD_E703);
        assert_eq!(resolve_week(333, 1024, 2381), 2381);
        assert_eq!(resolve_week(1023, 1024, 2049), 2047);
        assert_eq!(resolve_week(0, 1024, 2047), 2048);
    }
}
