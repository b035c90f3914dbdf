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
