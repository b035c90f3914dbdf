//! Every wire type of chiro and the only encode/decode functions for them.
//!
//! Two kinds of wire:
//! - ROS 2 messages in CDR (XCDR1, the encoding `ros2 bag record` writes through
//!   rmw_fastrtps/cyclonedds): a 4-byte encapsulation header (`00 01 00 00` little endian,
//!   `00 00 00 00` big endian), then the fields, each primitive aligned to its own size counted
//!   from the end of that header; strings are a `u32` length that includes the NUL, the bytes
//!   and the NUL; sequences a `u32` count then the elements; fixed arrays the elements alone.
//!   Decoding never panics: a short or inconsistent buffer is a [`WireError`] naming the field
//!   and byte offset. [`ImageMsg`] borrows its pixel bytes from the input (no copy).
//! - The `#[repr(C)]` headers of the iceoryx2 services live in the `ipc` module and carry
//!   [`WIRE_VERSION`] too.
//!
//! The `ros2msg` schema texts ([`RosMessage::SCHEMA`]) are the message definitions with their
//! dependencies, in the layout rosbag2 writes into MCAP, so that Foxglove and the Python `mcap`
//! readers decode what chiro writes.

use chiro_types::Stamp;

/// Version of chiro's wire types (CDR message set and iceoryx2 headers). Bumped on any change
/// of layout; a reader refuses a header of another version.
pub const WIRE_VERSION: u32 = 1;

/// The MCAP message encoding of CDR messages.
pub const CDR_ENCODING: &str = "cdr";
/// The MCAP schema encoding of ROS 2 message definitions.
pub const ROS2MSG_SCHEMA_ENCODING: &str = "ros2msg";

const ENCAPSULATION_BE: [u8; 2] = [0x00, 0x00];
const ENCAPSULATION_LE: [u8; 2] = [0x00, 0x01];
const ENCAPSULATION_LEN: usize = 4;

/// Why bytes are not a valid message.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    /// The buffer ends before a field does.
    #[error("{message}: truncated at byte {offset} reading {field} (needs {needed} bytes, {available} left)")]
    Truncated {
        /// The message type.
        message: &'static str,
        /// The field being read.
        field: &'static str,
        /// Byte offset in the buffer (encapsulation header included).
        offset: usize,
        /// Bytes the field needs.
        needed: usize,
        /// Bytes left.
        available: usize,
    },
    /// The first bytes are no CDR encapsulation this decoder knows.
    #[error("{message}: unsupported CDR encapsulation {found:02x?} (expected 00 00 or 00 01)")]
    Encapsulation {
        /// The message type.
        message: &'static str,
        /// The first two bytes.
        found: [u8; 2],
    },
    /// A string without its NUL, or not UTF-8.
    #[error("{message}: bad string {field} at byte {offset}")]
    BadString {
        /// The message type.
        message: &'static str,
        /// The field.
        field: &'static str,
        /// Byte offset of the string's length.
        offset: usize,
    },
    /// A value the message type does not allow.
    #[error("{message}: invalid {field} at byte {offset}: {reason}")]
    Invalid {
        /// The message type.
        message: &'static str,
        /// The field.
        field: &'static str,
        /// Byte offset.
        offset: usize,
        /// What is wrong.
        reason: String,
    },
}

/// Appends CDR fields after a little-endian encapsulation header.
#[derive(Debug)]
pub struct CdrWriter {
    buf: Vec<u8>,
}

impl Default for CdrWriter {
    fn default() -> Self {
        Self::new()
    }
}

impl CdrWriter {
    /// An empty message (the encapsulation header only).
    pub fn new() -> Self {
        Self::with_capacity(64)
    }

    /// With room for `bytes` of payload.
    pub fn with_capacity(bytes: usize) -> Self {
        let mut buf = Vec::with_capacity(bytes + ENCAPSULATION_LEN);
        buf.extend_from_slice(&ENCAPSULATION_LE);
        buf.extend_from_slice(&[0, 0]);
        CdrWriter { buf }
    }

    fn align(&mut self, n: usize) {
        let pos = self.buf.len() - ENCAPSULATION_LEN;
        let pad = (n - pos % n) % n;
        self.buf.resize(self.buf.len() + pad, 0);
    }

    /// A `uint8`/`bool`/`byte`.
    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }
    /// An `int8`.
    pub fn i8(&mut self, v: i8) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    /// A `uint16`.
    pub fn u16(&mut self, v: u16) {
        self.align(2);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    /// A `uint32`.
    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    /// An `int32`.
    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    /// A `float64`.
    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    /// A `string`.
    pub fn string(&mut self, s: &str) {
        self.u32(len_u32(s.len() + 1));
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }
    /// A `uint8[]`.
    pub fn bytes(&mut self, b: &[u8]) {
        self.u32(len_u32(b.len()));
        self.buf.extend_from_slice(b);
    }
    /// A `float64[N]`.
    pub fn f64_array(&mut self, v: &[f64]) {
        for x in v {
            self.f64(*x);
        }
    }
    /// A `float64[]`.
    pub fn f64_seq(&mut self, v: &[f64]) {
        self.u32(len_u32(v.len()));
        self.f64_array(v);
    }
    /// A sequence count.
    pub fn seq_len(&mut self, n: usize) {
        self.u32(len_u32(n));
    }
    /// The finished message.
    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

/// CDR lengths are `u32`; a longer field cannot be expressed (4 GiB images do not occur).
fn len_u32(n: usize) -> u32 {
    u32::try_from(n).unwrap_or(u32::MAX)
}

/// Reads CDR fields; every read checks the remaining length.
#[derive(Debug)]
pub struct CdrReader<'a> {
    data: &'a [u8],
    pos: usize,
    little_endian: bool,
    message: &'static str,
}

impl<'a> CdrReader<'a> {
    /// Checks the encapsulation header of a `message` (its type name, for errors).
    pub fn new(data: &'a [u8], message: &'static str) -> Result<Self, WireError> {
        let head = data.get(..ENCAPSULATION_LEN).ok_or(WireError::Truncated {
            message,
            field: "encapsulation",
            offset: 0,
            needed: ENCAPSULATION_LEN,
            available: data.len(),
        })?;
        let kind = [head[0], head[1]];
        let little_endian = match kind {
            ENCAPSULATION_LE => true,
            ENCAPSULATION_BE => false,
            found => return Err(WireError::Encapsulation { message, found }),
        };
        Ok(CdrReader { data, pos: ENCAPSULATION_LEN, little_endian, message })
    }

    /// Bytes not read yet.
    pub fn remaining(&self) -> usize {
        self.data.len().saturating_sub(self.pos)
    }

    fn align(&mut self, n: usize) {
        let rel = self.pos - ENCAPSULATION_LEN;
        self.pos += (n - rel % n) % n;
    }

    fn take(&mut self, n: usize, field: &'static str) -> Result<&'a [u8], WireError> {
        let end = self.pos.checked_add(n);
        match end.and_then(|end| self.data.get(self.pos..end)) {
            Some(s) => {
                self.pos += n;
                Ok(s)
            }
            None => Err(WireError::Truncated {
                message: self.message,
                field,
                offset: self.pos,
                needed: n,
                available: self.remaining(),
            }),
        }
    }

    fn array<const N: usize>(&mut self, field: &'static str) -> Result<[u8; N], WireError> {
        self.align(N);
        let s = self.take(N, field)?;
        let mut out = [0u8; N];
        out.copy_from_slice(s);
        if !self.little_endian {
            out.reverse();
        }
        Ok(out)
    }

    /// A `uint8`.
    pub fn u8(&mut self, field: &'static str) -> Result<u8, WireError> {
        Ok(self.array::<1>(field)?[0])
    }
    /// An `int8`.
    pub fn i8(&mut self, field: &'static str) -> Result<i8, WireError> {
        Ok(i8::from_le_bytes(self.array::<1>(field)?))
    }
    /// A `bool` (anything but 0 or 1 is an error).
    pub fn bool(&mut self, field: &'static str) -> Result<bool, WireError> {
        let offset = self.pos;
        match self.u8(field)? {
            0 => Ok(false),
            1 => Ok(true),
            v => Err(WireError::Invalid { message: self.message, field, offset, reason: format!("bool {v}") }),
        }
    }
    /// A `uint16`.
    pub fn u16(&mut self, field: &'static str) -> Result<u16, WireError> {
        Ok(u16::from_le_bytes(self.array::<2>(field)?))
    }
    /// A `uint32`.
    pub fn u32(&mut self, field: &'static str) -> Result<u32, WireError> {
        Ok(u32::from_le_bytes(self.array::<4>(field)?))
    }
    /// An `int32`.
    pub fn i32(&mut self, field: &'static str) -> Result<i32, WireError> {
        Ok(i32::from_le_bytes(self.array::<4>(field)?))
    }
    /// A `float64`.
    pub fn f64(&mut self, field: &'static str) -> Result<f64, WireError> {
        Ok(f64::from_le_bytes(self.array::<8>(field)?))
    }
    /// A `string`.
    pub fn string(&mut self, field: &'static str) -> Result<String, WireError> {
        self.align(4);
        let offset = self.pos;
        let len = self.u32(field)? as usize;
        let bad = WireError::BadString { message: self.message, field, offset };
        if len == 0 {
            // Some writers send an empty string as length 0 with no NUL.
            return Ok(String::new());
        }
        let raw = self.take(len, field)?;
        let (nul, text) = raw.split_last().ok_or_else(|| bad.clone())?;
        if *nul != 0 {
            return Err(bad);
        }
        String::from_utf8(text.to_vec()).map_err(|_| bad)
    }
    /// A sequence count, checked against the bytes left (`min_elem_bytes` each) so that a
    /// corrupt count cannot make the decoder allocate.
    pub fn seq_len(&mut self, field: &'static str, min_elem_bytes: usize) -> Result<usize, WireError> {
        let offset = self.pos;
        let n = self.u32(field)? as usize;
        if n.saturating_mul(min_elem_bytes) > self.remaining() {
            return Err(WireError::Truncated {
                message: self.message,
                field,
                offset,
                needed: n.saturating_mul(min_elem_bytes),
                available: self.remaining(),
            });
        }
        Ok(n)
    }
    /// A `uint8[]`, borrowed.
    pub fn bytes(&mut self, field: &'static str) -> Result<&'a [u8], WireError> {
        let n = self.seq_len(field, 1)?;
        self.take(n, field)
    }
    /// A `float64[N]`.
    pub fn f64_array<const N: usize>(&mut self, field: &'static str) -> Result<[f64; N], WireError> {
        let mut out = [0.0; N];
        for x in &mut out {
            *x = self.f64(field)?;
        }
        Ok(out)
    }
    /// A `float64[]`.
    pub fn f64_seq(&mut self, field: &'static str) -> Result<Vec<f64>, WireError> {
        let n = self.seq_len(field, 8)?;
        (0..n).map(|_| self.f64(field)).collect()
    }
}

/// A ROS 2 message type with its CDR codec and its `ros2msg` definition.
pub trait RosMessage<'a>: Sized {
    /// The ROS 2 type name as rosbag2 writes it in MCAP (`sensor_msgs/msg/Image`).
    const TYPE_NAME: &'static str;
    /// The `ros2msg` schema text: this definition, then each dependency after a separator.
    const SCHEMA: &'static str;
    /// Appends the fields.
    fn write(&self, w: &mut CdrWriter);
    /// Reads the fields.
    fn read(r: &mut CdrReader<'a>) -> Result<Self, WireError>;
}

/// Encodes a message as CDR (little endian).
pub fn encode<'a, M: RosMessage<'a>>(msg: &M) -> Vec<u8> {
    let mut w = CdrWriter::new();
    msg.write(&mut w);
    w.finish()
}

/// Decodes a CDR message. Trailing bytes are allowed (CDR writers pad to 4 bytes).
pub fn decode<'a, M: RosMessage<'a>>(bytes: &'a [u8]) -> Result<M, WireError> {
    let mut r = CdrReader::new(bytes, M::TYPE_NAME)?;
    M::read(&mut r)
}

/// `std_msgs/Header`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Header {
    /// `stamp.sec`.
    pub sec: i32,
    /// `stamp.nanosec`.
    pub nanosec: u32,
    /// `frame_id`.
    pub frame_id: String,
}

impl Header {
    /// A header at `stamp` (clamped to the `int32` seconds range ROS 2 allows).
    pub fn new(stamp: Stamp, frame_id: &str) -> Self {
        let (sec, nanosec) = stamp.to_sec_nanosec().unwrap_or(if stamp.as_nanos() < 0 {
            (i32::MIN, 0)
        } else {
            (i32::MAX, 999_999_999)
        });
        Header { sec, nanosec, frame_id: frame_id.to_owned() }
    }

    /// The stamp.
    pub fn stamp(&self) -> Stamp {
        Stamp::from_sec_nanosec(self.sec, self.nanosec)
    }

    fn write(&self, w: &mut CdrWriter) {
        w.i32(self.sec);
        w.u32(self.nanosec);
        w.string(&self.frame_id);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, WireError> {
        Ok(Header {
            sec: r.i32("header.stamp.sec")?,
            nanosec: r.u32("header.stamp.nanosec")?,
            frame_id: r.string("header.frame_id")?,
        })
    }
}

#[cfg(test)]
const SEP: &str = "================================================================================\n";

macro_rules! schema {
    ($top:expr $(, $name:literal => $def:expr)* $(,)?) => {
        concat!($top $(, "================================================================================\nMSG: ", $name, "\n", $def)*)
    };
}

mod poses;
pub use poses::{OdometryMsg, POSE_INPUT_TYPES, PoseInputError, PoseWithCovarianceStampedMsg, pose_from};

#[cfg(test)]
const HEADER_DEF: &str = "builtin_interfaces/Time stamp\nstring frame_id\n";
#[cfg(test)]
const TIME_DEF: &str = "int32 sec\nuint32 nanosec\n";
#[cfg(test)]
const QUATERNION_DEF: &str = "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n";
#[cfg(test)]
const VECTOR3_DEF: &str = "float64 x\nfloat64 y\nfloat64 z\n";

/// `sensor_msgs/Image`. `data` borrows from the decoded buffer.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ImageMsg<'a> {
    /// `header`.
    pub header: Header,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// `rgb8`, `16UC1`, `mono8`, ...
    pub encoding: String,
    /// 1 when multi-byte pixels are big endian.
    pub is_bigendian: u8,
    /// Bytes per row.
    pub step: u32,
    /// The pixels, `step * height` bytes.
    pub data: &'a [u8],
}

impl<'a> RosMessage<'a> for ImageMsg<'a> {
    const TYPE_NAME: &'static str = "sensor_msgs/msg/Image";
    const SCHEMA: &'static str = schema!(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n",
        "std_msgs/Header" => "builtin_interfaces/Time stamp\nstring frame_id\n",
        "builtin_interfaces/Time" => "int32 sec\nuint32 nanosec\n",
    );
    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.u32(self.height);
        w.u32(self.width);
        w.string(&self.encoding);
        w.u8(self.is_bigendian);
        w.u32(self.step);
        w.bytes(self.data);
    }
    fn read(r: &mut CdrReader<'a>) -> Result<Self, WireError> {
        Ok(ImageMsg {
            header: Header::read(r)?,
            height: r.u32("height")?,
            width: r.u32("width")?,
            encoding: r.string("encoding")?,
            is_bigendian: r.u8("is_bigendian")?,
            step: r.u32("step")?,
            data: r.bytes("data")?,
        })
    }
}

/// `sensor_msgs/RegionOfInterest`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RegionOfInterest {
    /// Left column.
    pub x_offset: u32,
    /// Top row.
    pub y_offset: u32,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// Whether to rectify.
    pub do_rectify: bool,
}

/// `sensor_msgs/CameraInfo`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CameraInfoMsg {
    /// `header`.
    pub header: Header,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// `plumb_bob`, `equidistant`, ...
    pub distortion_model: String,
    /// Distortion coefficients.
    pub d: Vec<f64>,
    /// Intrinsic matrix, row major.
    pub k: [f64; 9],
    /// Rectification rotation, row major.
    pub r: [f64; 9],
    /// Projection matrix 3×4, row major.
    pub p: [f64; 12],
    /// Horizontal binning.
    pub binning_x: u32,
    /// Vertical binning.
    pub binning_y: u32,
    /// Region of interest.
    pub roi: RegionOfInterest,
}

impl RosMessage<'_> for CameraInfoMsg {
    const TYPE_NAME: &'static str = "sensor_msgs/msg/CameraInfo";
    const SCHEMA: &'static str = schema!(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nsensor_msgs/RegionOfInterest roi\n",
        "std_msgs/Header" => "builtin_interfaces/Time stamp\nstring frame_id\n",
        "builtin_interfaces/Time" => "int32 sec\nuint32 nanosec\n",
        "sensor_msgs/RegionOfInterest" => "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n",
    );
    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.u32(self.height);
        w.u32(self.width);
        w.string(&self.distortion_model);
        w.f64_seq(&self.d);
        w.f64_array(&self.k);
        w.f64_array(&self.r);
        w.f64_array(&self.p);
        w.u32(self.binning_x);
        w.u32(self.binning_y);
        w.u32(self.roi.x_offset);
        w.u32(self.roi.y_offset);
        w.u32(self.roi.height);
        w.u32(self.roi.width);
        w.u8(u8::from(self.roi.do_rectify));
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, WireError> {
        Ok(CameraInfoMsg {
            header: Header::read(r)?,
            height: r.u32("height")?,
            width: r.u32("width")?,
            distortion_model: r.string("distortion_model")?,
            d: r.f64_seq("d")?,
            k: r.f64_array("k")?,
            r: r.f64_array("r")?,
            p: r.f64_array("p")?,
            binning_x: r.u32("binning_x")?,
            binning_y: r.u32("binning_y")?,
            roi: RegionOfInterest {
                x_offset: r.u32("roi.x_offset")?,
                y_offset: r.u32("roi.y_offset")?,
                height: r.u32("roi.height")?,
                width: r.u32("roi.width")?,
                do_rectify: r.bool("roi.do_rectify")?,
            },
        })
    }
}

/// `geometry_msgs/Vector3` / `Point` (same layout).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Vector3 {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
}

impl Vector3 {
    fn write(&self, w: &mut CdrWriter) {
        w.f64_array(&[self.x, self.y, self.z]);
    }
    fn read(r: &mut CdrReader<'_>, field: &'static str) -> Result<Self, WireError> {
        let [x, y, z] = r.f64_array::<3>(field)?;
        Ok(Vector3 { x, y, z })
    }
}

/// `geometry_msgs/Quaternion`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Quaternion {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
    /// w.
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 }
    }
}

impl Quaternion {
    fn write(&self, w: &mut CdrWriter) {
        w.f64_array(&[self.x, self.y, self.z, self.w]);
    }
    fn read(r: &mut CdrReader<'_>, field: &'static str) -> Result<Self, WireError> {
        let [x, y, z, w] = r.f64_array::<4>(field)?;
        Ok(Quaternion { x, y, z, w })
    }
}

/// `sensor_msgs/Imu`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ImuMsg {
    /// `header`.
    pub header: Header,
    /// Orientation (`orientation_covariance[0] = -1` when unknown).
    pub orientation: Quaternion,
    /// Row-major 3×3.
    pub orientation_covariance: [f64; 9],
    /// rad/s.
    pub angular_velocity: Vector3,
    /// Row-major 3×3.
    pub angular_velocity_covariance: [f64; 9],
    /// m/s².
    pub linear_acceleration: Vector3,
    /// Row-major 3×3.
    pub linear_acceleration_covariance: [f64; 9],
}

impl RosMessage<'_> for ImuMsg {
    const TYPE_NAME: &'static str = "sensor_msgs/msg/Imu";
    const SCHEMA: &'static str = schema!(
        "std_msgs/Header header\ngeometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance\ngeometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\ngeometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance\n",
        "std_msgs/Header" => "builtin_interfaces/Time stamp\nstring frame_id\n",
        "builtin_interfaces/Time" => "int32 sec\nuint32 nanosec\n",
        "geometry_msgs/Quaternion" => "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n",
        "geometry_msgs/Vector3" => "float64 x\nfloat64 y\nfloat64 z\n",
    );
    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        self.orientation.write(w);
        w.f64_array(&self.orientation_covariance);
        self.angular_velocity.write(w);
        w.f64_array(&self.angular_velocity_covariance);
        self.linear_acceleration.write(w);
        w.f64_array(&self.linear_acceleration_covariance);
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, WireError> {
        Ok(ImuMsg {
            header: Header::read(r)?,
            orientation: Quaternion::read(r, "orientation")?,
            orientation_covariance: r.f64_array("orientation_covariance")?,
            angular_velocity: Vector3::read(r, "angular_velocity")?,
            angular_velocity_covariance: r.f64_array("angular_velocity_covariance")?,
            linear_acceleration: Vector3::read(r, "linear_acceleration")?,
            linear_acceleration_covariance: r.f64_array("linear_acceleration_covariance")?,
        })
    }
}

/// `sensor_msgs/NavSatFix`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct NavSatFixMsg {
    /// `header`.
    pub header: Header,
    /// `status.status`: -1 no fix, 0 fix, 1 SBAS, 2 GBAS.
    pub status: i8,
    /// `status.service` bit mask: 1 GPS, 2 GLONASS, 4 COMPASS, 8 GALILEO.
    pub service: u16,
    /// Degrees.
    pub latitude_deg: f64,
    /// Degrees.
    pub longitude_deg: f64,
    /// Metres above the WGS-84 ellipsoid.
    pub altitude_m: f64,
    /// ENU, m², row major.
    pub position_covariance: [f64; 9],
    /// 0 unknown, 1 approximated, 2 diagonal known, 3 known.
    pub position_covariance_type: u8,
}

impl RosMessage<'_> for NavSatFixMsg {
    const TYPE_NAME: &'static str = "sensor_msgs/msg/NavSatFix";
    const SCHEMA: &'static str = schema!(
        "std_msgs/Header header\nsensor_msgs/NavSatStatus status\nfloat64 latitude\nfloat64 longitude\nfloat64 altitude\nfloat64[9] position_covariance\nuint8 position_covariance_type\n",
        "std_msgs/Header" => "builtin_interfaces/Time stamp\nstring frame_id\n",
        "builtin_interfaces/Time" => "int32 sec\nuint32 nanosec\n",
        "sensor_msgs/NavSatStatus" => "int8 status\nuint16 service\n",
    );
    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.i8(self.status);
        w.u16(self.service);
        w.f64(self.latitude_deg);
        w.f64(self.longitude_deg);
        w.f64(self.altitude_m);
        w.f64_array(&self.position_covariance);
        w.u8(self.position_covariance_type);
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, WireError> {
        Ok(NavSatFixMsg {
            header: Header::read(r)?,
            status: r.i8("status.status")?,
            service: r.u16("status.service")?,
            latitude_deg: r.f64("latitude")?,
            longitude_deg: r.f64("longitude")?,
            altitude_m: r.f64("altitude")?,
            position_covariance: r.f64_array("position_covariance")?,
            position_covariance_type: r.u8("position_covariance_type")?,
        })
    }
}

/// `geometry_msgs/PointStamped` (used for positions in a local metric frame, e.g. KITTI GPS).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PointStampedMsg {
    /// `header`.
    pub header: Header,
    /// Metres.
    pub point: Vector3,
}

impl RosMessage<'_> for PointStampedMsg {
    const TYPE_NAME: &'static str = "geometry_msgs/msg/PointStamped";
    const SCHEMA: &'static str = schema!(
        "std_msgs/Header header\ngeometry_msgs/Point point\n",
        "std_msgs/Header" => "builtin_interfaces/Time stamp\nstring frame_id\n",
        "builtin_interfaces/Time" => "int32 sec\nuint32 nanosec\n",
        "geometry_msgs/Point" => "float64 x\nfloat64 y\nfloat64 z\n",
    );
    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        self.point.write(w);
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, WireError> {
        Ok(PointStampedMsg { header: Header::read(r)?, point: Vector3::read(r, "point")? })
    }
}

/// `geometry_msgs/PoseStamped`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PoseStampedMsg {
    /// `header` (frame: the parent, e.g. `world`).
    pub header: Header,
    /// `pose.position`, metres.
    pub position: Vector3,
    /// `pose.orientation`.
    pub orientation: Quaternion,
}

/// `p` and `q` as a nalgebra isometry (`q` normalized; a non-finite or zero one gives
/// non-finite values, for the caller's finiteness check).
pub fn isometry(p: &Vector3, q: &Quaternion) -> nalgebra::Isometry3<f64> {
    nalgebra::Isometry3::from_parts(
        nalgebra::Translation3::new(p.x, p.y, p.z),
        nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z)),
    )
}

impl PoseStampedMsg {
    /// The pose (`header.frame_id` ← the body) as a nalgebra isometry ([`isometry`]).
    pub fn isometry(&self) -> nalgebra::Isometry3<f64> {
        isometry(&self.position, &self.orientation)
    }
}

impl RosMessage<'_> for PoseStampedMsg {
    const TYPE_NAME: &'static str = "geometry_msgs/msg/PoseStamped";
    const SCHEMA: &'static str = schema!(
        "std_msgs/Header header\ngeometry_msgs/Pose pose\n",
        "std_msgs/Header" => "builtin_interfaces/Time stamp\nstring frame_id\n",
        "builtin_interfaces/Time" => "int32 sec\nuint32 nanosec\n",
        "geometry_msgs/Pose" => "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
        "geometry_msgs/Point" => "float64 x\nfloat64 y\nfloat64 z\n",
        "geometry_msgs/Quaternion" => "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n",
    );
    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        self.position.write(w);
        self.orientation.write(w);
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, WireError> {
        Ok(PoseStampedMsg {
            header: Header::read(r)?,
            position: Vector3::read(r, "pose.position")?,
            orientation: Quaternion::read(r, "pose.orientation")?,
        })
    }
}

/// `geometry_msgs/TransformStamped`: `header.frame_id` from `child_frame_id`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TransformStampedMsg {
    /// `header` (frame: the parent).
    pub header: Header,
    /// The child frame.
    pub child_frame_id: String,
    /// `transform.translation`, metres.
    pub translation: Vector3,
    /// `transform.rotation`.
    pub rotation: Quaternion,
}

impl TransformStampedMsg {
    /// The transform (parent ← child) as a nalgebra isometry ([`isometry`]).
    pub fn isometry(&self) -> nalgebra::Isometry3<f64> {
        isometry(&self.translation, &self.rotation)
    }
}

impl TransformStampedMsg {
    fn write_fields(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.string(&self.child_frame_id);
        self.translation.write(w);
        self.rotation.write(w);
    }
    fn read_fields(r: &mut CdrReader<'_>) -> Result<Self, WireError> {
        Ok(TransformStampedMsg {
            header: Header::read(r)?,
            child_frame_id: r.string("child_frame_id")?,
            translation: Vector3::read(r, "transform.translation")?,
            rotation: Quaternion::read(r, "transform.rotation")?,
        })
    }

    /// From a chiro-types stamped transform.
    pub fn from_stamped(t: &chiro_types::frame::StampedTransform) -> Self {
        let iso = &t.parent_from_child;
        let q = iso.rotation.quaternion();
        TransformStampedMsg {
            header: Header::new(t.stamp, &t.parent),
            child_frame_id: t.child.clone(),
            translation: Vector3 { x: iso.translation.x, y: iso.translation.y, z: iso.translation.z },
            rotation: Quaternion { x: q.i, y: q.j, z: q.k, w: q.w },
        }
    }
}

impl RosMessage<'_> for TransformStampedMsg {
    const TYPE_NAME: &'static str = "geometry_msgs/msg/TransformStamped";
    const SCHEMA: &'static str = schema!(
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform\n",
        "std_msgs/Header" => "builtin_interfaces/Time stamp\nstring frame_id\n",
        "builtin_interfaces/Time" => "int32 sec\nuint32 nanosec\n",
        "geometry_msgs/Transform" => "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n",
        "geometry_msgs/Vector3" => "float64 x\nfloat64 y\nfloat64 z\n",
        "geometry_msgs/Quaternion" => "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n",
    );
    fn write(&self, w: &mut CdrWriter) {
        self.write_fields(w);
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, WireError> {
        Self::read_fields(r)
    }
}

/// `tf2_msgs/TFMessage`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TfMessage {
    /// The transforms.
    pub transforms: Vec<TransformStampedMsg>,
}

/// Smallest CDR size of a TransformStamped (header 4+4+4+1, child 4+1, 7 f64 after padding).
const MIN_TRANSFORM_STAMPED_BYTES: usize = 4 + 4 + 5 + 5 + 7 * 8;

impl RosMessage<'_> for TfMessage {
    const TYPE_NAME: &'static str = "tf2_msgs/msg/TFMessage";
    const SCHEMA: &'static str = schema!(
        "geometry_msgs/TransformStamped[] transforms\n",
        "geometry_msgs/TransformStamped" => "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform\n",
        "std_msgs/Header" => "builtin_interfaces/Time stamp\nstring frame_id\n",
        "builtin_interfaces/Time" => "int32 sec\nuint32 nanosec\n",
        "geometry_msgs/Transform" => "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n",
        "geometry_msgs/Vector3" => "float64 x\nfloat64 y\nfloat64 z\n",
        "geometry_msgs/Quaternion" => "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n",
    );
    fn write(&self, w: &mut CdrWriter) {
        w.seq_len(self.transforms.len());
        for t in &self.transforms {
            t.write_fields(w);
        }
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, WireError> {
        let n = r.seq_len("transforms", MIN_TRANSFORM_STAMPED_BYTES)?;
        let transforms = (0..n).map(|_| TransformStampedMsg::read_fields(r)).collect::<Result<_, _>>()?;
        Ok(TfMessage { transforms })
    }
}

// The named definitions above are spelled out inside `schema!` (concat! needs literals); these
// constants keep one reference copy so a test can check every schema embeds the same text.
#[cfg(test)]
const DEPENDENCY_DEFS: &[(&str, &str)] = &[
    ("std_msgs/Header", HEADER_DEF),
    ("builtin_interfaces/Time", TIME_DEF),
    ("geometry_msgs/Quaternion", QUATERNION_DEF),
    ("geometry_msgs/Vector3", VECTOR3_DEF),
    ("geometry_msgs/Point", VECTOR3_DEF),
];

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn header() -> impl Strategy<Value = Header> {
        (any::<i32>(), 0u32..1_000_000_000, "[a-z_/]{0,12}").prop_map(|(sec, nanosec, frame_id)| Header {
            sec,
            nanosec,
            frame_id,
        })
    }
    fn f() -> impl Strategy<Value = f64> {
        -1e9f64..1e9
    }
    fn v3() -> impl Strategy<Value = Vector3> {
        (f(), f(), f()).prop_map(|(x, y, z)| Vector3 { x, y, z })
    }
    fn quat() -> impl Strategy<Value = Quaternion> {
        (f(), f(), f(), f()).prop_map(|(x, y, z, w)| Quaternion { x, y, z, w })
    }
    fn a9() -> impl Strategy<Value = [f64; 9]> {
        proptest::array::uniform9(f())
    }
    fn tf() -> impl Strategy<Value = TransformStampedMsg> {
        (header(), "[a-z_]{0,10}", v3(), quat()).prop_map(|(header, child_frame_id, translation, rotation)| {
            TransformStampedMsg { header, child_frame_id, translation, rotation }
        })
    }

    /// Round trip plus every strict prefix fails cleanly (no panic, an error).
    fn check<'a, M: RosMessage<'a> + PartialEq + std::fmt::Debug>(msg: &M, bytes: &'a [u8]) {
        let back: M = decode(bytes).unwrap();
        assert_eq!(&back, msg);
        for cut in 0..bytes.len() {
            // A prefix may still decode only if the cut removed trailing padding alone.
            if let Ok(m) = decode::<M>(&bytes[..cut]) {
                assert_eq!(&m, msg, "prefix {cut} decoded to something else");
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        #[test]
        fn image_round_trip(header in header(), h in 0u32..8, w in 0u32..8, enc in "[a-z0-9]{0,8}",
                            big in 0u8..2, data in proptest::collection::vec(any::<u8>(), 0..200)) {
            let msg = ImageMsg { header, height: h, width: w, encoding: enc, is_bigendian: big, step: w * 3, data: &data };
            let bytes = encode(&msg);
            check(&msg, &bytes);
        }

        #[test]
        fn camera_info_round_trip(header in header(), d in proptest::collection::vec(f(), 0..8), k in a9(), r in a9(),
                                  p in proptest::array::uniform12(f()), roi in (any::<u32>(), any::<u32>(), any::<bool>())) {
            let msg = CameraInfoMsg { header, height: 480, width: 640, distortion_model: "plumb_bob".into(), d, k, r, p,
                binning_x: 1, binning_y: 2,
                roi: RegionOfInterest { x_offset: roi.0, y_offset: roi.1, height: 3, width: 4, do_rectify: roi.2 } };
            check(&msg, &encode(&msg));
        }

        #[test]
        fn imu_round_trip(header in header(), q in quat(), g in v3(), a in v3(), c1 in a9(), c2 in a9(), c3 in a9()) {
            let msg = ImuMsg { header, orientation: q, orientation_covariance: c1, angular_velocity: g,
                angular_velocity_covariance: c2, linear_acceleration: a, linear_acceleration_covariance: c3 };
            check(&msg, &encode(&msg));
        }

        #[test]
        fn navsatfix_round_trip(header in header(), status in any::<i8>(), service in any::<u16>(),
                                lat in f(), lon in f(), alt in f(), c in a9(), ct in any::<u8>()) {
            let msg = NavSatFixMsg { header, status, service, latitude_deg: lat, longitude_deg: lon, altitude_m: alt,
                position_covariance: c, position_covariance_type: ct };
            check(&msg, &encode(&msg));
        }

        #[test]
        fn pose_and_point_round_trip(header in header(), p in v3(), q in quat()) {
            let msg = PoseStampedMsg { header: header.clone(), position: p, orientation: q };
            check(&msg, &encode(&msg));
            let msg = PointStampedMsg { header, point: p };
            check(&msg, &encode(&msg));
        }

        #[test]
        fn tf_round_trip(ts in proptest::collection::vec(tf(), 0..4)) {
            let one = ts.first().cloned().unwrap_or_default();
            check(&one, &encode(&one));
            let msg = TfMessage { transforms: ts };
            check(&msg, &encode(&msg));
        }

        #[test]
        fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..300)) {
            let _ = decode::<ImageMsg>(&bytes);
            let _ = decode::<CameraInfoMsg>(&bytes);
            let _ = decode::<ImuMsg>(&bytes);
            let _ = decode::<NavSatFixMsg>(&bytes);
            let _ = decode::<PoseStampedMsg>(&bytes);
            let _ = decode::<TransformStampedMsg>(&bytes);
            let _ = decode::<TfMessage>(&bytes);
        }
    }

    /// A `sensor_msgs/Imu` as Fast-DDS serialises it, laid out by hand from the XCDR1 rules:
    /// header sec=1 nanosec=2 frame "imu" (len 4 incl. NUL), then padding to 8 before the f64s.
    #[test]
    fn imu_layout_matches_hand_made_bytes() {
        let msg = ImuMsg { header: Header { sec: 1, nanosec: 2, frame_id: "imu".into() }, ..Default::default() };
        let bytes = encode(&msg);
        let mut expect = vec![0, 1, 0, 0, 1, 0, 0, 0, 2, 0, 0, 0, 4, 0, 0, 0, b'i', b'm', b'u', 0];
        // offset 16 relative to the payload: already 8-aligned, orientation x y z w follows.
        expect.extend_from_slice(&0.0f64.to_le_bytes());
        assert_eq!(&bytes[..28], &expect[..]);
        assert_eq!(bytes.len(), 4 + 16 + 8 * (4 + 9 + 3 + 9 + 3 + 9));
    }

    #[test]
    fn big_endian_decodes() {
        // PointStamped, BE: sec=0x01020304, nanosec=5, frame "" (length 1, NUL), pad to 16, x y z.
        let mut b = vec![0, 0, 0, 0, 1, 2, 3, 4, 0, 0, 0, 5, 0, 0, 0, 1, 0, 0, 0, 0];
        for v in [1.5f64, -2.0, 3.25] {
            b.extend_from_slice(&v.to_be_bytes());
        }
        let m: PointStampedMsg = decode(&b).unwrap();
        assert_eq!(m.header.sec, 0x0102_0304);
        assert_eq!(m.header.nanosec, 5);
        assert_eq!(m.point, Vector3 { x: 1.5, y: -2.0, z: 3.25 });
    }

    #[test]
    fn corrupt_sequence_count_is_an_error_not_an_allocation() {
        let mut b = encode(&TfMessage::default());
        b[4..8].copy_from_slice(&u32::MAX.to_le_bytes());
        let e = decode::<TfMessage>(&b).unwrap_err();
        assert!(matches!(e, WireError::Truncated { field: "transforms", .. }), "{e}");
        let e = decode::<ImuMsg>(&[7, 7, 0, 0]).unwrap_err();
        assert!(e.to_string().contains("encapsulation"), "{e}");
    }

    #[test]
    fn schemas_embed_the_shared_definitions() {
        for schema in [
            ImageMsg::SCHEMA,
            CameraInfoMsg::SCHEMA,
            ImuMsg::SCHEMA,
            NavSatFixMsg::SCHEMA,
            PoseStampedMsg::SCHEMA,
            PointStampedMsg::SCHEMA,
            TransformStampedMsg::SCHEMA,
            TfMessage::SCHEMA,
        ] {
            for (name, def) in DEPENDENCY_DEFS {
                let marker = format!("{SEP}MSG: {name}\n{def}");
                if schema.contains(&format!("MSG: {name}\n")) {
                    assert!(schema.contains(&marker), "{name} differs in\n{schema}");
                }
            }
        }
    }
}

// ---- simulator and raw GNSS messages (chiro_msgs) ----
//
// Message types that ROS 2 has no standard for: raw GNSS observations per receiver epoch, and
// the simulator's ground truth (body state with IMU biases, GNSS geometry with the receiver
// clock). Their `ros2msg` definitions live in the package `chiro_msgs`; a quantity that was not
// measured is NaN (as in `sensor_msgs/NavSatFix`), satellites are RINEX 3 ids (`G05`) and
// signals RINEX 3 code suffixes (`1C`).

/// `std_msgs/String`: a text document (chiro writes JSON this way on latched topics).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct StringMsg {
    /// The text.
    pub data: String,
}

impl RosMessage<'_> for StringMsg {
    const TYPE_NAME: &'static str = "std_msgs/msg/String";
    const SCHEMA: &'static str = "string data\n";
    fn write(&self, w: &mut CdrWriter) {
        w.string(&self.data);
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, WireError> {
        Ok(StringMsg { data: r.string("data")? })
    }
}

/// `chiro_msgs/ClassProbabilities`: a segmentation network's per-pixel class probabilities,
/// quantized to one byte per class and pixel (`p ≈ data / 255`), class-major planes as the
/// network emits them (`data[(c·height + y)·width + x]`), the image's header.
///
/// Why u8: the TSDF floors probabilities at 1e-3 before the log (chiro-tsdf's
/// `PROBABILITY_FLOOR`), so a step of 1/255 changes a fused log-probability by at most a few
/// hundredths of a nat, at a quarter of f32's bytes (a 12-class 160×120 frame: 230 kB, not
/// 922 kB) and with no half-float dependency. `label_map_id` names the label map the class
/// ids refer to ([`label_map_id`] of the map's JSON, as sent on `/chiro/label_map`): a consumer
/// refuses probabilities of another map.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ClassProbabilitiesMsg<'a> {
    /// `header` (the segmented image's stamp and frame).
    pub header: Header,
    /// [`label_map_id`] of the label map.
    pub label_map_id: String,
    /// Classes (planes).
    pub classes: u32,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// `classes × height × width` bytes, class-major.
    pub data: &'a [u8],
}

impl<'a> RosMessage<'a> for ClassProbabilitiesMsg<'a> {
    const TYPE_NAME: &'static str = "chiro_msgs/msg/ClassProbabilities";
    const SCHEMA: &'static str = schema!(
        "# Per-pixel class probabilities, p = data / 255, class-major planes:\n# data[(c * height + y) * width + x].\nstd_msgs/Header header\nstring label_map_id\nuint32 classes\nuint32 height\nuint32 width\nuint8[] data\n",
        "std_msgs/Header" => "builtin_interfaces/Time stamp\nstring frame_id\n",
        "builtin_interfaces/Time" => "int32 sec\nuint32 nanosec\n",
    );
    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.string(&self.label_map_id);
        w.u32(self.classes);
        w.u32(self.height);
        w.u32(self.width);
        w.bytes(self.data);
    }
    fn read(r: &mut CdrReader<'a>) -> Result<Self, WireError> {
        Ok(ClassProbabilitiesMsg {
            header: Header::read(r)?,
            label_map_id: r.string("label_map_id")?,
            classes: r.u32("classes")?,
            height: r.u32("height")?,
            width: r.u32("width")?,
            data: r.bytes("data")?,
        })
    }
}

impl ClassProbabilitiesMsg<'_> {
    /// The planes as f32 probabilities (`data / 255`) into `out` (cleared first), after
    /// checking the sizes; the format change the TSDF's planar f32 view needs.
    pub fn dequantize_into(&self, out: &mut Vec<f32>) -> Result<(), WireError> {
        let needed = (self.classes as usize)
            .checked_mul(self.height as usize)
            .and_then(|n| n.checked_mul(self.width as usize))
            .ok_or(WireError::Invalid {
                message: Self::TYPE_NAME,
                field: "data",
                offset: 0,
                reason: "classes × height × width overflows".into(),
            })?;
        if needed == 0 || self.data.len() != needed {
            return Err(WireError::Invalid {
                message: Self::TYPE_NAME,
                field: "data",
                offset: 0,
                reason: format!(
                    "{} bytes of data for {} classes of {}x{}, {needed} expected",
                    self.data.len(),
                    self.classes,
                    self.width,
                    self.height
                ),
            });
        }
        out.clear();
        out.extend(self.data.iter().map(|&q| f32::from(q) * (1.0 / 255.0)));
        Ok(())
    }
}

/// Quantizes planar f32 probabilities to bytes (`round(p · 255)`, clamped; NaN → 0) into `out`.
pub fn quantize_probabilities(probabilities: &[f32], out: &mut Vec<u8>) {
    out.clear();
    out.extend(probabilities.iter().map(|&p| if p.is_nan() { 0 } else { (p.clamp(0.0, 1.0) * 255.0).round() as u8 }));
}

/// The id of a label map: FNV-1a (64 bit) of its JSON text, as 16 hex digits. Stable across
/// runs and machines; any change of a class name, id, colour or role changes it.
pub fn label_map_id(label_map_json: &str) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in label_map_json.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    format!("{h:016x}")
}

/// One tracked signal of a receiver epoch (`chiro_msgs/GnssObservation`); NaN = not measured.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct GnssObservationMsg {
    /// RINEX 3 satellite id (`G05`).
    pub sat_id: String,
    /// RINEX 3 signal code suffix (`1C`).
    pub signal: String,
    /// Pseudorange, m.
    pub pseudorange_m: f64,
    /// Carrier phase, cycles.
    pub carrier_phase_cycles: f64,
    /// Doppler, Hz (positive when approaching).
    pub doppler_hz: f64,
    /// Carrier-to-noise density, dB-Hz.
    pub cn0_dbhz: f64,
    /// Time tracked without a slip, s.
    pub lock_time_s: f64,
    /// Pseudorange standard deviation the receiver reports, m.
    pub pseudorange_std_m: f64,
}

const GNSS_OBSERVATION_FIELDS: usize = 6;
/// Smallest CDR size of a `GnssObservation`: two empty strings, six float64.
const MIN_GNSS_OBSERVATION_BYTES: usize = 4 + 4 + GNSS_OBSERVATION_FIELDS * 8;

impl GnssObservationMsg {
    fn write_fields(&self, w: &mut CdrWriter) {
        w.string(&self.sat_id);
        w.string(&self.signal);
        w.f64_array(&[
            self.pseudorange_m,
            self.carrier_phase_cycles,
            self.doppler_hz,
            self.cn0_dbhz,
            self.lock_time_s,
            self.pseudorange_std_m,
        ]);
    }
    fn read_fields(r: &mut CdrReader<'_>) -> Result<Self, WireError> {
        Ok(GnssObservationMsg {
            sat_id: r.string("observations.sat_id")?,
            signal: r.string("observations.signal")?,
            pseudorange_m: r.f64("observations.pseudorange_m")?,
            carrier_phase_cycles: r.f64("observations.carrier_phase_cycles")?,
            doppler_hz: r.f64("observations.doppler_hz")?,
            cn0_dbhz: r.f64("observations.cn0_dbhz")?,
            lock_time_s: r.f64("observations.lock_time_s")?,
            pseudorange_std_m: r.f64("observations.pseudorange_std_m")?,
        })
    }
}

/// `chiro_msgs/msg/GnssEpoch`: the raw observations of one receiver epoch. `header.stamp` is
/// the epoch in UTC; `gps_week` / `gps_tow_s` the receiver's time tag on the GPS scale.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct GnssEpochMsg {
    /// `header` (frame: the antenna, `gnss`).
    pub header: Header,
    /// GPS week of the receiver time.
    pub gps_week: u32,
    /// GPS seconds of week of the receiver time.
    pub gps_tow_s: f64,
    /// The observations, one per satellite and signal.
    pub observations: Vec<GnssObservationMsg>,
}

impl RosMessage<'_> for GnssEpochMsg {
    const TYPE_NAME: &'static str = "chiro_msgs/msg/GnssEpoch";
    const SCHEMA: &'static str = schema!(
        "std_msgs/Header header\nuint32 gps_week\nfloat64 gps_tow_s\nchiro_msgs/GnssObservation[] observations\n",
        "std_msgs/Header" => "builtin_interfaces/Time stamp\nstring frame_id\n",
        "builtin_interfaces/Time" => "int32 sec\nuint32 nanosec\n",
        "chiro_msgs/GnssObservation" => "string sat_id\nstring signal\nfloat64 pseudorange_m\nfloat64 carrier_phase_cycles\nfloat64 doppler_hz\nfloat64 cn0_dbhz\nfloat64 lock_time_s\nfloat64 pseudorange_std_m\n",
    );
    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.u32(self.gps_week);
        w.f64(self.gps_tow_s);
        w.seq_len(self.observations.len());
        for o in &self.observations {
            o.write_fields(w);
        }
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, WireError> {
        let header = Header::read(r)?;
        let gps_week = r.u32("gps_week")?;
        let gps_tow_s = r.f64("gps_tow_s")?;
        let n = r.seq_len("observations", MIN_GNSS_OBSERVATION_BYTES)?;
        let observations = (0..n).map(|_| GnssObservationMsg::read_fields(r)).collect::<Result<_, _>>()?;
        Ok(GnssEpochMsg { header, gps_week, gps_tow_s, observations })
    }
}

/// The truth of one tracked observation (`chiro_msgs/GnssSatelliteTruth`).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct GnssSatelliteTruthMsg {
    /// RINEX 3 satellite id.
    pub sat_id: String,
    /// Satellite position at transmission in the earth-fixed frame at reception, m.
    pub sat_position_ecef: Vector3,
    /// Geometric range (Sagnac included), m.
    pub geometric_range_m: f64,
    /// Range rate, m/s.
    pub range_rate_mps: f64,
    /// Satellite clock offset (relativistic term included), s.
    pub sat_clock_bias_s: f64,
    /// Satellite clock drift, s/s.
    pub sat_clock_drift: f64,
    /// Broadcast group delay, s.
    pub tgd_s: f64,
    /// Ionospheric delay, m.
    pub iono_m: f64,
    /// Tropospheric delay, m.
    pub tropo_m: f64,
    /// Multipath / NLOS error, m.
    pub multipath_m: f64,
    /// White pseudorange noise, m.
    pub noise_m: f64,
    /// Azimuth, rad.
    pub azimuth_rad: f64,
    /// Elevation, rad.
    pub elevation_rad: f64,
    /// Attenuation by obstacles, dB.
    pub attenuation_db: f64,
}

const GNSS_SATELLITE_TRUTH_SCALARS: usize = 12;
/// Smallest CDR size of a `GnssSatelliteTruth`: an empty string, 3 + 12 float64.
const MIN_GNSS_SATELLITE_TRUTH_BYTES: usize = 4 + (3 + GNSS_SATELLITE_TRUTH_SCALARS) * 8;
/// Smallest CDR size of a string (a zero length).
const MIN_STRING_BYTES: usize = 4;

impl GnssSatelliteTruthMsg {
    fn write_fields(&self, w: &mut CdrWriter) {
        w.string(&self.sat_id);
        self.sat_position_ecef.write(w);
        w.f64_array(&[
            self.geometric_range_m,
            self.range_rate_mps,
            self.sat_clock_bias_s,
            self.sat_clock_drift,
            self.tgd_s,
            self.iono_m,
            self.tropo_m,
            self.multipath_m,
            self.noise_m,
            self.azimuth_rad,
            self.elevation_rad,
            self.attenuation_db,
        ]);
    }
    fn read_fields(r: &mut CdrReader<'_>) -> Result<Self, WireError> {
        Ok(GnssSatelliteTruthMsg {
            sat_id: r.string("satellites.sat_id")?,
            sat_position_ecef: Vector3::read(r, "satellites.sat_position_ecef")?,
            geometric_range_m: r.f64("satellites.geometric_range_m")?,
            range_rate_mps: r.f64("satellites.range_rate_mps")?,
            sat_clock_bias_s: r.f64("satellites.sat_clock_bias_s")?,
            sat_clock_drift: r.f64("satellites.sat_clock_drift")?,
            tgd_s: r.f64("satellites.tgd_s")?,
            iono_m: r.f64("satellites.iono_m")?,
            tropo_m: r.f64("satellites.tropo_m")?,
            multipath_m: r.f64("satellites.multipath_m")?,
            noise_m: r.f64("satellites.noise_m")?,
            azimuth_rad: r.f64("satellites.azimuth_rad")?,
            elevation_rad: r.f64("satellites.elevation_rad")?,
            attenuation_db: r.f64("satellites.attenuation_db")?,
        })
    }
}

/// `chiro_msgs/msg/SimGnssTruth`: the truth behind one simulated receiver epoch (antenna
/// position, receiver clock, per-satellite geometry and error terms, blocked satellites).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SimGnssTruthMsg {
    /// `header` (frame: `ecef`).
    pub header: Header,
    /// True antenna position, ECEF, m.
    pub receiver_ecef: Vector3,
    /// Receiver clock bias, s.
    pub rx_clock_bias_s: f64,
    /// Receiver clock drift, s/s.
    pub rx_clock_drift: f64,
    /// Per tracked observation, in the order of the epoch's observations.
    pub satellites: Vec<GnssSatelliteTruthMsg>,
    /// Satellites above the elevation mask that were not tracked (blocked).
    pub blocked: Vec<String>,
}

impl RosMessage<'_> for SimGnssTruthMsg {
    const TYPE_NAME: &'static str = "chiro_msgs/msg/SimGnssTruth";
    const SCHEMA: &'static str = schema!(
        "std_msgs/Header header\ngeometry_msgs/Point receiver_ecef\nfloat64 rx_clock_bias_s\nfloat64 rx_clock_drift\nchiro_msgs/GnssSatelliteTruth[] satellites\nstring[] blocked\n",
        "std_msgs/Header" => "builtin_interfaces/Time stamp\nstring frame_id\n",
        "builtin_interfaces/Time" => "int32 sec\nuint32 nanosec\n",
        "geometry_msgs/Point" => "float64 x\nfloat64 y\nfloat64 z\n",
        "chiro_msgs/GnssSatelliteTruth" => "string sat_id\ngeometry_msgs/Point sat_position_ecef\nfloat64 geometric_range_m\nfloat64 range_rate_mps\nfloat64 sat_clock_bias_s\nfloat64 sat_clock_drift\nfloat64 tgd_s\nfloat64 iono_m\nfloat64 tropo_m\nfloat64 multipath_m\nfloat64 noise_m\nfloat64 azimuth_rad\nfloat64 elevation_rad\nfloat64 attenuation_db\n",
    );
    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        self.receiver_ecef.write(w);
        w.f64(self.rx_clock_bias_s);
        w.f64(self.rx_clock_drift);
        w.seq_len(self.satellites.len());
        for s in &self.satellites {
            s.write_fields(w);
        }
        w.seq_len(self.blocked.len());
        for b in &self.blocked {
            w.string(b);
        }
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, WireError> {
        let header = Header::read(r)?;
        let receiver_ecef = Vector3::read(r, "receiver_ecef")?;
        let rx_clock_bias_s = r.f64("rx_clock_bias_s")?;
        let rx_clock_drift = r.f64("rx_clock_drift")?;
        let n = r.seq_len("satellites", MIN_GNSS_SATELLITE_TRUTH_BYTES)?;
        let satellites = (0..n).map(|_| GnssSatelliteTruthMsg::read_fields(r)).collect::<Result<_, _>>()?;
        let n = r.seq_len("blocked", MIN_STRING_BYTES)?;
        let blocked = (0..n).map(|_| r.string("blocked")).collect::<Result<_, _>>()?;
        Ok(SimGnssTruthMsg { header, receiver_ecef, rx_clock_bias_s, rx_clock_drift, satellites, blocked })
    }
}

/// `chiro_msgs/msg/SimState`: the simulator's true body (IMU) state at an IMU tick, with the
/// IMU biases in effect in that tick's sample.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SimStateMsg {
    /// `header` (frame: the parent, `world`).
    pub header: Header,
    /// The body frame (`body`).
    pub child_frame_id: String,
    /// `world_from_body` translation, m.
    pub position: Vector3,
    /// `world_from_body` rotation.
    pub orientation: Quaternion,
    /// Velocity in the world frame, m/s.
    pub velocity: Vector3,
    /// Acceleration in the world frame (gravity excluded), m/s².
    pub acceleration: Vector3,
    /// Angular rate in the body frame, rad/s.
    pub angular_velocity_body: Vector3,
    /// Gyro bias, rad/s.
    pub gyro_bias: Vector3,
    /// Accelerometer bias, m/s².
    pub accel_bias: Vector3,
}

impl RosMessage<'_> for SimStateMsg {
    const TYPE_NAME: &'static str = "chiro_msgs/msg/SimState";
    const SCHEMA: &'static str = schema!(
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Pose pose\ngeometry_msgs/Vector3 velocity\ngeometry_msgs/Vector3 acceleration\ngeometry_msgs/Vector3 angular_velocity_body\ngeometry_msgs/Vector3 gyro_bias\ngeometry_msgs/Vector3 accel_bias\n",
        "std_msgs/Header" => "builtin_interfaces/Time stamp\nstring frame_id\n",
        "builtin_interfaces/Time" => "int32 sec\nuint32 nanosec\n",
        "geometry_msgs/Pose" => "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
        "geometry_msgs/Point" => "float64 x\nfloat64 y\nfloat64 z\n",
        "geometry_msgs/Quaternion" => "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n",
        "geometry_msgs/Vector3" => "float64 x\nfloat64 y\nfloat64 z\n",
    );
    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.string(&self.child_frame_id);
        self.position.write(w);
        self.orientation.write(w);
        for v in [&self.velocity, &self.acceleration, &self.angular_velocity_body, &self.gyro_bias, &self.accel_bias] {
            v.write(w);
        }
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, WireError> {
        Ok(SimStateMsg {
            header: Header::read(r)?,
            child_frame_id: r.string("child_frame_id")?,
            position: Vector3::read(r, "pose.position")?,
            orientation: Quaternion::read(r, "pose.orientation")?,
            velocity: Vector3::read(r, "velocity")?,
            acceleration: Vector3::read(r, "acceleration")?,
            angular_velocity_body: Vector3::read(r, "angular_velocity_body")?,
            gyro_bias: Vector3::read(r, "gyro_bias")?,
            accel_bias: Vector3::read(r, "accel_bias")?,
        })
    }
}

#[cfg(test)]
mod chiro_msgs_tests {
    use super::*;
    use proptest::prelude::*;

    fn header() -> impl Strategy<Value = Header> {
        (any::<i32>(), 0u32..1_000_000_000, "[a-z_]{0,8}").prop_map(|(sec, nanosec, frame_id)| Header {
            sec,
            nanosec,
            frame_id,
        })
    }
    fn f() -> impl Strategy<Value = f64> {
        -1e9f64..1e9
    }
    fn v3() -> impl Strategy<Value = Vector3> {
        (f(), f(), f()).prop_map(|(x, y, z)| Vector3 { x, y, z })
    }
    fn observation() -> impl Strategy<Value = GnssObservationMsg> {
        ("[A-Z][0-9]{2}", "[0-9][A-Z]", proptest::array::uniform6(f())).prop_map(|(sat_id, signal, v)| {
            GnssObservationMsg {
                sat_id,
                signal,
                pseudorange_m: v[0],
                carrier_phase_cycles: v[1],
                doppler_hz: v[2],
                cn0_dbhz: v[3],
                lock_time_s: v[4],
                pseudorange_std_m: v[5],
            }
        })
    }
    fn sat_truth() -> impl Strategy<Value = GnssSatelliteTruthMsg> {
        ("[A-Z][0-9]{2}", v3(), proptest::array::uniform12(f())).prop_map(|(sat_id, p, v)| GnssSatelliteTruthMsg {
            sat_id,
            sat_position_ecef: p,
            geometric_range_m: v[0],
            range_rate_mps: v[1],
            sat_clock_bias_s: v[2],
            sat_clock_drift: v[3],
            tgd_s: v[4],
            iono_m: v[5],
            tropo_m: v[6],
            multipath_m: v[7],
            noise_m: v[8],
            azimuth_rad: v[9],
            elevation_rad: v[10],
            attenuation_db: v[11],
        })
    }

    /// Round trip, and every strict prefix either fails cleanly or (trailing padding cut only)
    /// decodes to the same message.
    fn check<'a, M: RosMessage<'a> + PartialEq + std::fmt::Debug>(msg: &M, bytes: &'a [u8]) {
        let back: M = decode(bytes).unwrap();
        assert_eq!(&back, msg);
        for cut in 0..bytes.len() {
            if let Ok(m) = decode::<M>(&bytes[..cut]) {
                assert_eq!(&m, msg, "prefix {cut} decoded to something else");
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]

        #[test]
        fn string_round_trip(data in "\\PC{0,40}") {
            let msg = StringMsg { data };
            check(&msg, &encode(&msg));
        }

        #[test]
        fn gnss_epoch_round_trip(header in header(), week in any::<u32>(), tow in f(),
                                 obs in proptest::collection::vec(observation(), 0..5)) {
            let msg = GnssEpochMsg { header, gps_week: week, gps_tow_s: tow, observations: obs };
            check(&msg, &encode(&msg));
        }

        #[test]
        fn sim_gnss_truth_round_trip(header in header(), p in v3(), b in f(), d in f(),
                                     sats in proptest::collection::vec(sat_truth(), 0..4),
                                     blocked in proptest::collection::vec("[A-Z][0-9]{2}", 0..4)) {
            let msg = SimGnssTruthMsg { header, receiver_ecef: p, rx_clock_bias_s: b, rx_clock_drift: d,
                satellites: sats, blocked };
            check(&msg, &encode(&msg));
        }

        #[test]
        fn sim_state_round_trip(header in header(), child in "[a-z]{0,6}", v in proptest::array::uniform7(v3()),
                                q in proptest::array::uniform4(f())) {
            let msg = SimStateMsg { header, child_frame_id: child, position: v[0],
                orientation: Quaternion { x: q[0], y: q[1], z: q[2], w: q[3] }, velocity: v[1], acceleration: v[2],
                angular_velocity_body: v[3], gyro_bias: v[4], accel_bias: v[5] };
            check(&msg, &encode(&msg));
        }

        #[test]
        fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
            let _ = decode::<StringMsg>(&bytes);
            let _ = decode::<GnssEpochMsg>(&bytes);
            let _ = decode::<SimGnssTruthMsg>(&bytes);
            let _ = decode::<SimStateMsg>(&bytes);
        }
    }

    #[test]
    fn unmeasured_is_nan_and_survives_the_round_trip() {
        let obs = GnssObservationMsg {
            sat_id: "G05".into(),
            signal: "1C".into(),
            pseudorange_m: 2.1e7,
            carrier_phase_cycles: f64::NAN,
            doppler_hz: -1234.5,
            cn0_dbhz: 41.0,
            lock_time_s: f64::NAN,
            pseudorange_std_m: f64::NAN,
        };
        let msg = GnssEpochMsg { observations: vec![obs.clone()], ..Default::default() };
        let back: GnssEpochMsg = decode(&encode(&msg)).unwrap();
        let o = &back.observations[0];
        assert_eq!((o.sat_id.as_str(), o.signal.as_str(), o.pseudorange_m), ("G05", "1C", 2.1e7));
        assert!(o.carrier_phase_cycles.is_nan() && o.lock_time_s.is_nan() && o.pseudorange_std_m.is_nan());
    }

    #[test]
    fn corrupt_counts_are_errors_not_allocations() {
        let mut b = encode(&GnssEpochMsg::default());
        // header: sec, nanosec, frame "" (len 1 + NUL) → 13 bytes; week at 16, tow at 24, count at 32.
        let at = b.len() - 4;
        b[at..].copy_from_slice(&u32::MAX.to_le_bytes());
        let e = decode::<GnssEpochMsg>(&b).unwrap_err();
        assert!(matches!(e, WireError::Truncated { field: "observations", .. }), "{e}");
        let mut b = encode(&SimGnssTruthMsg::default());
        let at = b.len() - 4;
        b[at..].copy_from_slice(&u32::MAX.to_le_bytes());
        let e = decode::<SimGnssTruthMsg>(&b).unwrap_err();
        assert!(matches!(e, WireError::Truncated { field: "blocked", .. }), "{e}");
    }

    #[test]
    fn schemas_name_their_nested_types() {
        for (schema, nested) in [
            (GnssEpochMsg::SCHEMA, "chiro_msgs/GnssObservation"),
            (SimGnssTruthMsg::SCHEMA, "chiro_msgs/GnssSatelliteTruth"),
            (SimStateMsg::SCHEMA, "geometry_msgs/Pose"),
        ] {
            assert!(schema.contains(&format!("{SEP}MSG: {nested}\n")), "{schema}");
        }
    }
}
