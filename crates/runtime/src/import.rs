//! Data sets into chiro MCAP logs (`chiro import ...`).
//!
//! Each importer writes ROS 2 CDR messages on the [`topics`] chiro reads, in log-time order.
//! GNSS files are stored raw: UBX frames one per message (`ubx` encoding), RINEX observation
//! epochs one per message as their text lines (`rinex` encoding); decoding them is the
//! estimator's business.

use std::path::{Path, PathBuf};

use chiro_types::{GpsTime, Stamp};
use nalgebra::{Matrix3, UnitQuaternion};

use crate::log::{LogError, LogWriter};
use crate::wire::{
    self, CameraInfoMsg, Header, ImageMsg, ImuMsg, PointStampedMsg, PoseStampedMsg, Quaternion, RosMessage, Vector3,
};

/// The topics chiro's importers write and its stages read.
pub mod topics {
    /// `sensor_msgs/Image` rgb8.
    pub const COLOR: &str = "/camera/color/image_raw";
    /// `sensor_msgs/CameraInfo` of the color camera.
    pub const COLOR_INFO: &str = "/camera/color/camera_info";
    /// `sensor_msgs/Image` 16UC1, millimetres, registered to the color camera.
    pub const DEPTH: &str = "/camera/depth/image_raw";
    /// `geometry_msgs/PoseStamped` world_from_camera from the data set (never read by the
    /// estimator; the mapping stages can take it as their pose source).
    pub const GROUND_TRUTH_POSE: &str = "/ground_truth/pose";
    /// `sensor_msgs/Imu`.
    pub const IMU: &str = "/imu";
    /// `geometry_msgs/PointStamped` GPS positions in a local metric frame (KITTI/GTSAM).
    pub const GPS_LOCAL: &str = "/gps/local";
    /// Raw UBX frames.
    pub const UBX: &str = "/gnss/ubx";
    /// RINEX observation header (text).
    pub const RINEX_OBS_HEADER: &str = "/gnss/rinex/obs_header";
    /// RINEX observation epochs (text, one epoch per message).
    pub const RINEX_OBS: &str = "/gnss/rinex/obs";
    /// RINEX navigation file (text, whole).
    pub const RINEX_NAV: &str = "/gnss/rinex/nav";
    /// chiro's estimated pose (`geometry_msgs/PoseStamped`, world_from_body).
    pub const POSE: &str = "/chiro/pose";
    /// `tf2_msgs/TFMessage`.
    pub const TF: &str = "/tf";
    /// Per-stage diagnostics (JSON).
    pub const DIAGNOSTICS: &str = "/chiro/diagnostics";
    /// `sensor_msgs/NavSatFix` GNSS fixes (what `chiro replay` publishes on its `/fix` service).
    pub const FIX: &str = "/fix";
    /// `sensor_msgs/NavSatFix`: the geodetic origin of the `world` frame, which is then east-
    /// north-up there (a GNSS-anchored run writes it once); `export trajectory --format llh`
    /// turns `/chiro/pose` into latitude, longitude and height with it.
    pub const ENU_ORIGIN: &str = "/chiro/enu_origin";
    /// The scene graph as chiro HSG JSON in a `std_msgs/String`, one whole graph per message
    /// (`chiro export hsg` also reads the JSON as a schema-less `json` channel).
    pub const HSG: &str = "/chiro/hsg";
    /// The scene graph's change set since the previous graph (JSON, `chiro-hsg-delta`, see
    /// [`crate::tsdf_stage::HsgDelta`]): applied in order from an empty graph they give the
    /// last [`HSG`] graph.
    pub const HSG_DELTA: &str = "/chiro/hsg/delta";
    /// `std_msgs/String`: the label map (chiro-types JSON) of the [`LABELS`] class ids, written
    /// once before the first label image.
    pub const LABEL_MAP: &str = "/chiro/label_map";
    /// Label images (`sensor_msgs/Image`, `mono8`: one class id per pixel).
    pub const LABELS: &str = "/chiro/labels";
    /// The segmentation's class probabilities (`chiro_msgs/ClassProbabilities`: one byte per
    /// class and pixel, the [`LABEL_MAP`]'s classes), what the TSDF stage fuses.
    pub const PROBABILITIES: &str = "/chiro/probabilities";
}

/// The message encoding of raw UBX frames.
pub const UBX_ENCODING: &str = "ubx";
/// The message encoding of RINEX text.
pub const RINEX_ENCODING: &str = "rinex";

/// Standard gravity, m/s² per g (the u-blox walk's IMU logs accelerations in g).
const STANDARD_GRAVITY_M_S2: f64 = 9.80665;

/// Why an import failed (what was written before stays in the output only if finished).
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    /// A file cannot be read.
    #[error("{path}: {cause}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        cause: std::io::Error,
    },
    /// A line or record that does not parse.
    #[error("{path}:{line}: {reason}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line (or record number for binary files).
        line: usize,
        /// What is wrong.
        reason: String,
    },
    /// An image that cannot be decoded or has the wrong format.
    #[error("{path}: {reason}")]
    Image {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// Nothing to import.
    #[error("{path}: {reason}")]
    Empty {
        /// The file or folder.
        path: PathBuf,
        /// What is missing.
        reason: String,
    },
    /// Writing the log.
    #[error(transparent)]
    Log(#[from] LogError),
}

/// What an import wrote.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ImportReport {
    /// Messages per topic.
    pub messages: std::collections::BTreeMap<String, u64>,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ImportError + '_ {
    move |cause| ImportError::Io { path: path.to_owned(), cause }
}

fn parse_err(path: &Path, line: usize, reason: impl Into<String>) -> ImportError {
    ImportError::Parse { path: path.to_owned(), line, reason: reason.into() }
}

fn stamp_ns(stamp: Stamp) -> u64 {
    u64::try_from(stamp.as_nanos()).unwrap_or(0)
}

/// Finite floats of one whitespace- or comma-separated line.
fn floats(line: &str, path: &Path, line_no: usize) -> Result<Vec<f64>, ImportError> {
    line.split(|c: char| c.is_whitespace() || c == ',')
        .filter(|t| !t.is_empty())
        .map(|t| match t.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(parse_err(path, line_no, format!("not a finite number: {t:?}"))),
        })
        .collect()
}

/// Messages gathered before writing, sorted by log time (stable: file order breaks ties).
#[derive(Default)]
struct Pending {
    items: Vec<(u64, &'static str, Kind, Vec<u8>)>,
}

#[derive(Clone, Copy)]
enum Kind {
    Ros(&'static str, &'static str),
    Raw(&'static str),
}

impl Pending {
    fn ros<'a, M: RosMessage<'a>>(&mut self, topic: &'static str, t_ns: u64, msg: &M) {
        self.items.push((t_ns, topic, Kind::Ros(M::TYPE_NAME, M::SCHEMA), wire::encode(msg)));
    }
    fn raw(&mut self, topic: &'static str, encoding: &'static str, t_ns: u64, data: Vec<u8>) {
        self.items.push((t_ns, topic, Kind::Raw(encoding), data));
    }
    fn write(mut self, out: &Path) -> Result<ImportReport, ImportError> {
        self.items.sort_by_key(|(t, ..)| *t);
        let mut w = LogWriter::create(out)?;
        let mut report = ImportReport::default();
        let bar = indicatif::ProgressBar::new(self.items.len() as u64).with_message("writing");
        for (t, topic, kind, data) in &self.items {
            let id = match kind {
                Kind::Ros(name, schema) => w.channel(
                    topic,
                    wire::CDR_ENCODING,
                    Some((name, wire::ROS2MSG_SCHEMA_ENCODING, schema.as_bytes())),
                )?,
                Kind::Raw(enc) => w.channel(topic, enc, None)?,
            };
            w.write(id, *t, data)?;
            *report.messages.entry((*topic).to_owned()).or_insert(0) += 1;
            bar.inc(1);
        }
        bar.finish_and_clear();
        w.finish()?;
        Ok(report)
    }
}

/// Options of [`rgbd_folder`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RgbdOptions {
    /// Stamp of frame 0, seconds since the Unix epoch.
    pub start_time_s: f64,
    /// Frame rate: frame N is stamped `N / rate_hz` after the start.
    pub rate_hz: f64,
    /// Import only the first frames (all when `None`).
    pub max_frames: Option<usize>,
}

impl Default for RgbdOptions {
    fn default() -> Self {
        RgbdOptions { start_time_s: 0.0, rate_hz: 30.0, max_frames: None }
    }
}

/// Frame numbers of `frame-N.color.*` files, sorted.
fn rgbd_frames(dir: &Path) -> Result<Vec<(u64, PathBuf)>, ImportError> {
    let mut frames = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io(dir))? {
        let path = entry.map_err(io(dir))?.path();
        let Some(name) = path.file_name().and_then(|n| n.to_str()) else { continue };
        let Some(rest) = name.strip_prefix("frame-") else { continue };
        let Some((num, ext)) = rest.split_once(".color.") else { continue };
        if !matches!(ext, "jpg" | "jpeg" | "png") {
            continue;
        }
        if let Ok(n) = num.parse::<u64>() {
            frames.push((n, path));
        }
    }
    frames.sort();
    Ok(frames)
}

/// Reads `camera-intrinsics.txt`: a 3×3 K matrix.
fn read_intrinsics(path: &Path) -> Result<[f64; 9], ImportError> {
    let text = std::fs::read_to_string(path).map_err(io(path))?;
    let v = floats(&text, path, 1)?;
    let k: [f64; 9] =
        v.try_into().map_err(|v: Vec<f64>| parse_err(path, 1, format!("expected 9 numbers, found {}", v.len())))?;
    if !(k[0] > 0.0 && k[4] > 0.0) {
        return Err(parse_err(path, 1, "focal lengths must be positive"));
    }
    Ok(k)
}

/// Reads a `frame-N.pose.txt` 4×4 world_from_camera into position and orientation.
fn read_pose(path: &Path) -> Result<(Vector3, Quaternion), ImportError> {
    let text = std::fs::read_to_string(path).map_err(io(path))?;
    let v = floats(&text, path, 1)?;
    if v.len() != 16 {
        return Err(parse_err(path, 1, format!("expected a 4x4 matrix (16 numbers), found {}", v.len())));
    }
    let r = Matrix3::from_fn(|i, j| v.get(i * 4 + j).copied().unwrap_or(0.0));
    let det = r.determinant();
    if !(det > 0.5 && det < 1.5) {
        return Err(parse_err(path, 1, format!("rotation block has determinant {det}, not a rotation")));
    }
    let q = UnitQuaternion::from_matrix(&r);
    let t = |i: usize| v.get(i).copied().unwrap_or(0.0);
    Ok((Vector3 { x: t(3), y: t(7), z: t(11) }, Quaternion { x: q.i, y: q.j, z: q.k, w: q.w }))
}

/// Imports a 7-Scenes/TUM-style RGB-D folder: `frame-N.color.jpg|png` (RGB),
/// `frame-N.depth.png` (16-bit mm), `frame-N.pose.txt` (4×4 world_from_camera, optional) and
/// `camera-intrinsics.txt`. Writes color, depth, camera info and ground-truth poses.
pub fn rgbd_folder(dir: &Path, out: &Path, opts: RgbdOptions) -> Result<ImportReport, ImportError> {
    if !(opts.rate_hz.is_finite() && opts.rate_hz > 0.0 && opts.start_time_s.is_finite() && opts.start_time_s >= 0.0) {
        return Err(ImportError::Empty {
            path: dir.to_owned(),
            reason: "rate_hz must be > 0 and start_time_s >= 0".into(),
        });
    }
    let k = read_intrinsics(&dir.join("camera-intrinsics.txt"))?;
    let mut frames = rgbd_frames(dir)?;
    if let Some(n) = opts.max_frames {
        frames.truncate(n);
    }
    if frames.is_empty() {
        return Err(ImportError::Empty { path: dir.to_owned(), reason: "no frame-N.color.{jpg,png} files".into() });
    }
    let mut w = LogWriter::create(out)?;
    let mut report = ImportReport::default();
    let mut count = |t: &str| *report.messages.entry(t.to_owned()).or_insert(0) += 1;
    let bar = indicatif::ProgressBar::new(frames.len() as u64).with_message("frames");
    for (n, color_path) in &frames {
        let stamp = Stamp::from_secs_f64(opts.start_time_s + *n as f64 / opts.rate_hz);
        let t_ns = stamp_ns(stamp);
        let color = image::open(color_path)
            .map_err(|e| ImportError::Image { path: color_path.clone(), reason: e.to_string() })?
            .to_rgb8();
        let (width, height) = color.dimensions();
        let header = Header::new(stamp, "camera");
        w.write_ros(
            topics::COLOR,
            t_ns,
            &ImageMsg {
                header: header.clone(),
                height,
                width,
                encoding: "rgb8".into(),
                is_bigendian: 0,
                step: width * 3,
                data: color.as_raw(),
            },
        )?;
        count(topics::COLOR);
        let fx_row = [k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0];
        w.write_ros(
            topics::COLOR_INFO,
            t_ns,
            &CameraInfoMsg {
                header: header.clone(),
                height,
                width,
                distortion_model: "plumb_bob".into(),
                d: vec![0.0; 5],
                k,
                r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                p: fx_row,
                binning_x: 0,
                binning_y: 0,
                roi: Default::default(),
            },
        )?;
        count(topics::COLOR_INFO);
        let depth_path = dir.join(format!("frame-{n:06}.depth.png"));
        if depth_path.is_file() {
            let depth = match image::open(&depth_path) {
                Ok(image::DynamicImage::ImageLuma16(d)) => d,
                Ok(other) => {
                    return Err(ImportError::Image {
                        path: depth_path,
                        reason: format!("depth must be 16-bit single channel, found {:?}", other.color()),
                    });
                }
                Err(e) => return Err(ImportError::Image { path: depth_path, reason: e.to_string() }),
            };
            if depth.dimensions() != (width, height) {
                return Err(ImportError::Image {
                    path: depth_path,
                    reason: format!("depth is {:?}, color is {width}x{height}", depth.dimensions()),
                });
            }
            let bytes: Vec<u8> = depth.as_raw().iter().flat_map(|d| d.to_le_bytes()).collect();
            w.write_ros(
                topics::DEPTH,
                t_ns,
                &ImageMsg {
                    header: header.clone(),
                    height,
                    width,
                    encoding: "16UC1".into(),
                    is_bigendian: 0,
                    step: width * 2,
                    data: &bytes,
                },
            )?;
            count(topics::DEPTH);
        }
        let pose_path = dir.join(format!("frame-{n:06}.pose.txt"));
        if pose_path.is_file() {
            let (position, orientation) = read_pose(&pose_path)?;
            w.write_ros(
                topics::GROUND_TRUTH_POSE,
                t_ns,
                &PoseStampedMsg { header: Header::new(stamp, "world"), position, orientation },
            )?;
            count(topics::GROUND_TRUTH_POSE);
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    w.finish()?;
    Ok(report)
}

fn imu_msg(stamp: Stamp, gyro_rad_s: [f64; 3], accel_m_s2: [f64; 3]) -> ImuMsg {
    let mut unknown = [0.0; 9];
    unknown[0] = -1.0; // ROS convention: orientation not estimated.
    ImuMsg {
        header: Header::new(stamp, "imu"),
        orientation: Quaternion::default(),
        orientation_covariance: unknown,
        angular_velocity: Vector3 { x: gyro_rad_s[0], y: gyro_rad_s[1], z: gyro_rad_s[2] },
        angular_velocity_covariance: [0.0; 9],
        linear_acceleration: Vector3 { x: accel_m_s2[0], y: accel_m_s2[1], z: accel_m_s2[2] },
        linear_acceleration_covariance: [0.0; 9],
    }
}

fn read_lines(path: &Path) -> Result<String, ImportError> {
    std::fs::read_to_string(path).map_err(io(path))
}

/// Imports GTSAM's KITTI example: `KittiEquivBiasedImu.txt` (`Time dt ax ay az wx wy wz`,
/// header line) and `KittiGps_converted.txt` (`Time,X,Y,Z` local metres, header line).
pub fn kitti_gtsam(imu: &Path, gps: &Path, out: &Path) -> Result<ImportReport, ImportError> {
    let mut p = Pending::default();
    for (i, line) in read_lines(imu)?.lines().enumerate().skip(1) {
        if line.trim().is_empty() {
            continue;
        }
        let v = floats(line, imu, i + 1)?;
        let [t, _dt, ax, ay, az, wx, wy, wz] = v[..] else {
            return Err(parse_err(imu, i + 1, format!("expected 8 columns, found {}", v.len())));
        };
        let stamp = Stamp::from_secs_f64(t);
        p.ros(topics::IMU, stamp_ns(stamp), &imu_msg(stamp, [wx, wy, wz], [ax, ay, az]));
    }
    for (i, line) in read_lines(gps)?.lines().enumerate().skip(1) {
        if line.trim().is_empty() {
            continue;
        }
        let v = floats(line, gps, i + 1)?;
        let [t, x, y, z] = v[..] else {
            return Err(parse_err(gps, i + 1, format!("expected 4 columns, found {}", v.len())));
        };
        let stamp = Stamp::from_secs_f64(t);
        p.ros(
            topics::GPS_LOCAL,
            stamp_ns(stamp),
            &PointStampedMsg { header: Header::new(stamp, "local"), point: Vector3 { x, y, z } },
        );
    }
    if p.items.is_empty() {
        return Err(ImportError::Empty { path: imu.to_owned(), reason: "no IMU or GPS rows".into() });
    }
    p.write(out)
}

/// One UBX frame: class, id and the whole frame's bytes (sync to checksum).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UbxFrame<'a> {
    /// Message class.
    pub class: u8,
    /// Message id.
    pub id: u8,
    /// Payload.
    pub payload: &'a [u8],
    /// The frame as in the file.
    pub raw: &'a [u8],
}

const UBX_SYNC: [u8; 2] = [0xB5, 0x62];
const UBX_OVERHEAD: usize = 8;

/// Splits a UBX byte stream into checksum-valid frames. Bytes between frames (NMEA, noise)
/// are skipped and counted; a frame cut by the end of the file is counted as skipped too.
pub fn ubx_frames(bytes: &[u8]) -> (Vec<UbxFrame<'_>>, usize) {
    let mut frames = Vec::new();
    let mut skipped = 0;
    let mut i = 0;
    while i < bytes.len() {
        let Some(head) = bytes.get(i..i + 6) else {
            skipped += bytes.len() - i;
            break;
        };
        if head[..2] != UBX_SYNC {
            i += 1;
            skipped += 1;
            continue;
        }
        let len = usize::from(u16::from_le_bytes([head[4], head[5]]));
        let Some(raw) = bytes.get(i..i + len + UBX_OVERHEAD) else {
            i += 1;
            skipped += 1;
            continue;
        };
        let (mut a, mut b) = (0u8, 0u8);
        for x in &raw[2..6 + len] {
            a = a.wrapping_add(*x);
            b = b.wrapping_add(a);
        }
        if raw[6 + len] != a || raw[7 + len] != b {
            i += 1;
            skipped += 1;
            continue;
        }
        frames.push(UbxFrame { class: raw[2], id: raw[3], payload: &raw[6..6 + len], raw });
        i += len + UBX_OVERHEAD;
    }
    (frames, skipped)
}

/// The receiver time a frame carries, where it carries one: RXM-RAWX (`rcvTow`, `week`) and
/// NAV-PVT (UTC date and time).
fn ubx_time(f: &UbxFrame<'_>) -> Option<Stamp> {
    let p = f.payload;
    match (f.class, f.id) {
        (0x02, 0x15) => {
            let tow = f64::from_le_bytes(p.get(0..8)?.try_into().ok()?);
            let week = u16::from_le_bytes(p.get(8..10)?.try_into().ok()?);
            (tow.is_finite() && (0.0..604_800.0).contains(&tow))
                .then(|| GpsTime { week: u32::from(week), tow_s: tow }.to_stamp())
        }
        (0x01, 0x07) => {
            let year = u16::from_le_bytes(p.get(4..6)?.try_into().ok()?);
            let (month, day, hour, min, sec) = (*p.get(6)?, *p.get(7)?, *p.get(8)?, *p.get(9)?, *p.get(10)?);
            let valid = *p.get(11)?;
            let nano = i32::from_le_bytes(p.get(16..20)?.try_into().ok()?);
            // validDate and validTime bits.
            (valid & 0x03 == 0x03 && (1..=12).contains(&month) && (1..=31).contains(&day)).then(|| {
                Stamp::from_utc(
                    i32::from(year),
                    u32::from(month),
                    u32::from(day),
                    u32::from(hour),
                    u32::from(min),
                    f64::from(sec) + f64::from(nano) * 1e-9,
                )
            })
        }
        _ => None,
    }
}

/// Imports a u-blox log: every UBX frame raw on [`topics::UBX`], stamped by the last receiver
/// time seen (frames before the first time get that first time); and the IMU CSV of the
/// u-blox walk (`imu_1730_sf.csv`: GPST seconds since 1970, accel in g, gyro in rad/s).
pub fn ublox(ubx: &Path, imu: Option<&Path>, out: &Path) -> Result<ImportReport, ImportError> {
    let bytes = std::fs::read(ubx).map_err(io(ubx))?;
    let (frames, skipped) = ubx_frames(&bytes);
    if frames.is_empty() {
        return Err(ImportError::Empty {
            path: ubx.to_owned(),
            reason: format!("no valid UBX frame in {} bytes", bytes.len()),
        });
    }
    if skipped > 0 {
        tracing::warn!("{}: skipped {skipped} bytes outside valid UBX frames", ubx.display());
    }
    let first = frames.iter().find_map(ubx_time).ok_or_else(|| ImportError::Empty {
        path: ubx.to_owned(),
        reason: "no RXM-RAWX or NAV-PVT frame with a valid time".into(),
    })?;
    let mut p = Pending::default();
    let mut now = first;
    for f in &frames {
        if let Some(t) = ubx_time(f) {
            now = t;
        }
        p.raw(topics::UBX, UBX_ENCODING, stamp_ns(now), f.raw.to_vec());
    }
    if let Some(imu) = imu {
        for (i, line) in read_lines(imu)?.lines().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            let v = floats(line, imu, i + 1)?;
            let Some(&[t_gpst_1970, ax, ay, az, wx, wy, wz]) = v.get(..7).and_then(|s| <&[f64; 7]>::try_from(s).ok())
            else {
                return Err(parse_err(imu, i + 1, format!("expected at least 7 columns, found {}", v.len())));
            };
            // GPST counted from 1970 without leap seconds: back to UTC.
            let leap = chiro_types::time::gps_minus_utc_s(t_gpst_1970 as i64);
            let stamp = Stamp::from_secs_f64(t_gpst_1970 - leap as f64);
            let g = STANDARD_GRAVITY_M_S2;
            p.ros(topics::IMU, stamp_ns(stamp), &imu_msg(stamp, [wx, wy, wz], [ax * g, ay * g, az * g]));
        }
    }
    p.write(out)
}

/// The epoch time of a RINEX 2 observation epoch line (`yy mm dd hh mm ss.sssssss flag n`).
fn rinex2_epoch(line: &str) -> Option<(Stamp, usize)> {
    let f: Vec<&str> = line.get(..29)?.split_whitespace().collect();
    let [yy, mo, d, h, mi, s, flag] = f[..] else { return None };
    let yy: i32 = yy.parse().ok()?;
    let year = if yy < 80 { 2000 + yy } else { 1900 + yy };
    let (mo, d, h, mi): (u32, u32, u32, u32) = (mo.parse().ok()?, d.parse().ok()?, h.parse().ok()?, mi.parse().ok()?);
    let s: f64 = s.parse().ok()?;
    let _flag: u8 = flag.parse().ok()?;
    let n: usize = line.get(29..32)?.trim().parse().ok()?;
    if !((1..=12).contains(&mo) && (1..=31).contains(&d) && h < 24 && mi < 60 && (0.0..61.0).contains(&s)) {
        return None;
    }
    // RINEX 2 observation times are GPS time.
    let gps = Stamp::from_utc(year, mo, d, h, mi, s);
    let leap = chiro_types::time::gps_minus_utc_s(gps.as_nanos() / 1_000_000_000);
    let stamp = Stamp::from_nanos(gps.as_nanos() - leap * 1_000_000_000);
    Some((stamp, n))
}

/// Imports RINEX 2 observation and navigation files as text: the observation header, one
/// message per epoch (its lines) stamped at the epoch, and the navigation file whole at the
/// first epoch.
pub fn rinex(obs: &Path, nav: &Path, out: &Path) -> Result<ImportReport, ImportError> {
    let text = read_lines(obs)?;
    let nav_text = read_lines(nav)?;
    let mut lines = text.lines().enumerate();
    let mut header = String::new();
    let mut n_types = None;
    for (_, line) in lines.by_ref() {
        header.push_str(line);
        header.push('\n');
        if line.get(60..).is_some_and(|l| l.starts_with("# / TYPES OF OBSERV")) {
            n_types = line.get(..6).and_then(|s| s.trim().parse::<usize>().ok());
        }
        if line.get(60..).is_some_and(|l| l.starts_with("END OF HEADER")) {
            break;
        }
    }
    let n_types = n_types.ok_or_else(|| parse_err(obs, 1, "no `# / TYPES OF OBSERV` header line (RINEX 2 only)"))?;
    let lines_per_sat = n_types.div_ceil(5).max(1);
    let mut p = Pending::default();
    let mut first = None;
    let mut carry = String::new();
    let lines: Vec<(usize, &str)> = lines.collect();
    let mut i = 0;
    while let Some((no, line)) = lines.get(i) {
        if line.trim().is_empty() {
            i += 1;
            continue;
        }
        let flag = line.get(28..29).unwrap_or("0");
        if matches!(flag, "2" | "3" | "4" | "5") {
            // An event record (new site, header lines, ...; the date may be blank): its lines
            // travel with the next epoch.
            let n: usize = line.get(29..32).and_then(|s| s.trim().parse().ok()).unwrap_or(0);
            let Some(chunk) = lines.get(i..i + 1 + n) else {
                return Err(parse_err(obs, no + 1, format!("event record needs {n} more lines; the file ends first")));
            };
            for (_, l) in chunk {
                carry.push_str(l);
                carry.push('\n');
            }
            i += 1 + n;
            continue;
        }
        let (stamp, n_sats) = rinex2_epoch(line).ok_or_else(|| parse_err(obs, no + 1, "expected an epoch line"))?;
        let body_lines = n_sats.div_ceil(12).saturating_sub(1) + n_sats * lines_per_sat;
        let end = i + 1 + body_lines;
        let Some(chunk) = lines.get(i..end) else {
            return Err(parse_err(obs, no + 1, format!("epoch needs {body_lines} more lines; the file ends first")));
        };
        let mut epoch = std::mem::take(&mut carry);
        for (_, l) in chunk {
            epoch.push_str(l);
            epoch.push('\n');
        }
        first.get_or_insert(stamp);
        p.raw(topics::RINEX_OBS, RINEX_ENCODING, stamp_ns(stamp), epoch.into_bytes());
        i = end;
    }
    let first =
        first.ok_or_else(|| ImportError::Empty { path: obs.to_owned(), reason: "no observation epoch".into() })?;
    // Header and navigation data first at the first epoch (the sort is stable).
    p.items.insert(0, (stamp_ns(first), topics::RINEX_NAV, Kind::Raw(RINEX_ENCODING), nav_text.into_bytes()));
    p.items.insert(0, (stamp_ns(first), topics::RINEX_OBS_HEADER, Kind::Raw(RINEX_ENCODING), header.into_bytes()));
    p.write(out)
}
