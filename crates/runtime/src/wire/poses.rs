//! The pose types a user's bag gives a pose source (`runtime.pose_source`), read into one
//! [`PoseStampedMsg`]: `geometry_msgs/PoseStamped`, `geometry_msgs/PoseWithCovarianceStamped`
//! (AMCL, robot_localization) and `nav_msgs/Odometry` (a base's wheel or visual odometry). Any
//! other type on the topic is refused with the topic, the type found and the types read.

use super::{CdrReader, CdrWriter, Header, PoseStampedMsg, Quaternion, RosMessage, Vector3, WireError};

/// The ROS 2 types [`pose_from`] reads.
pub const POSE_INPUT_TYPES: [&str; 3] =
    ["geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped", "nav_msgs/msg/Odometry"];

/// `geometry_msgs/PoseWithCovarianceStamped`.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseWithCovarianceStampedMsg {
    /// `header`.
    pub header: Header,
    /// `pose.pose.position`, metres.
    pub position: Vector3,
    /// `pose.pose.orientation`.
    pub orientation: Quaternion,
    /// `pose.covariance`, row-major 6×6 (x, y, z, rotation about x, y, z).
    pub covariance: [f64; 36],
}

impl RosMessage<'_> for PoseWithCovarianceStampedMsg {
    const TYPE_NAME: &'static str = "geometry_msgs/msg/PoseWithCovarianceStamped";
    const SCHEMA: &'static str = schema!(
        "std_msgs/Header header\ngeometry_msgs/PoseWithCovariance pose\n",
        "std_msgs/Header" => "builtin_interfaces/Time stamp\nstring frame_id\n",
        "builtin_interfaces/Time" => "int32 sec\nuint32 nanosec\n",
        "geometry_msgs/PoseWithCovariance" => "geometry_msgs/Pose pose\nfloat64[36] covariance\n",
        "geometry_msgs/Pose" => "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
        "geometry_msgs/Point" => "float64 x\nfloat64 y\nfloat64 z\n",
        "geometry_msgs/Quaternion" => "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n",
    );
    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        self.position.write(w);
        self.orientation.write(w);
        w.f64_array(&self.covariance);
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, WireError> {
        Ok(PoseWithCovarianceStampedMsg {
            header: Header::read(r)?,
            position: Vector3::read(r, "pose.pose.position")?,
            orientation: Quaternion::read(r, "pose.pose.orientation")?,
            covariance: r.f64_array::<36>("pose.covariance")?,
        })
    }
}

/// `nav_msgs/Odometry`: the pose of `child_frame_id` in `header.frame_id`, and its twist.
#[derive(Debug, Clone, PartialEq)]
pub struct OdometryMsg {
    /// `header` (the pose's frame, `odom`).
    pub header: Header,
    /// The body (`base_link`).
    pub child_frame_id: String,
    /// `pose.pose.position`, metres.
    pub position: Vector3,
    /// `pose.pose.orientation`.
    pub orientation: Quaternion,
    /// `pose.covariance`, row-major 6×6.
    pub pose_covariance: [f64; 36],
    /// `twist.twist.linear`, m/s in `child_frame_id`.
    pub linear: Vector3,
    /// `twist.twist.angular`, rad/s.
    pub angular: Vector3,
    /// `twist.covariance`, row-major 6×6.
    pub twist_covariance: [f64; 36],
}

impl RosMessage<'_> for OdometryMsg {
    const TYPE_NAME: &'static str = "nav_msgs/msg/Odometry";
    const SCHEMA: &'static str = schema!(
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n",
        "std_msgs/Header" => "builtin_interfaces/Time stamp\nstring frame_id\n",
        "builtin_interfaces/Time" => "int32 sec\nuint32 nanosec\n",
        "geometry_msgs/PoseWithCovariance" => "geometry_msgs/Pose pose\nfloat64[36] covariance\n",
        "geometry_msgs/Pose" => "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
        "geometry_msgs/Point" => "float64 x\nfloat64 y\nfloat64 z\n",
        "geometry_msgs/Quaternion" => "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n",
        "geometry_msgs/TwistWithCovariance" => "geometry_msgs/Twist twist\nfloat64[36] covariance\n",
        "geometry_msgs/Twist" => "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n",
        "geometry_msgs/Vector3" => "float64 x\nfloat64 y\nfloat64 z\n",
    );
    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.string(&self.child_frame_id);
        self.position.write(w);
        self.orientation.write(w);
        w.f64_array(&self.pose_covariance);
        self.linear.write(w);
        self.angular.write(w);
        w.f64_array(&self.twist_covariance);
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, WireError> {
        Ok(OdometryMsg {
            header: Header::read(r)?,
            child_frame_id: r.string("child_frame_id")?,
            position: Vector3::read(r, "pose.pose.position")?,
            orientation: Quaternion::read(r, "pose.pose.orientation")?,
            pose_covariance: r.f64_array::<36>("pose.covariance")?,
            linear: Vector3::read(r, "twist.twist.linear")?,
            angular: Vector3::read(r, "twist.twist.angular")?,
            twist_covariance: r.f64_array::<36>("twist.covariance")?,
        })
    }
}

/// Why a pose-source message is not read.
#[derive(Debug, thiserror::Error)]
pub enum PoseInputError {
    /// The channel's type is not one of [`POSE_INPUT_TYPES`].
    #[error("{topic} is {found}, not a pose type chiro reads ({})", POSE_INPUT_TYPES.join(", "))]
    WrongType {
        /// The topic.
        topic: String,
        /// Its schema name (`(no schema)` without one).
        found: String,
    },
    /// The bytes do not decode as the type.
    #[error("{topic}: {cause}")]
    Decode {
        /// The topic.
        topic: String,
        /// The decoder's error.
        cause: WireError,
    },
}

/// The pose in a message of a pose source: `schema_name` (the channel's, `None` for a channel
/// without a schema: read as `PoseStamped`, what chiro's own logs carry) picks the type. An
/// odometry message's pose is `header.frame_id ← child_frame_id`.
pub fn pose_from(topic: &str, schema_name: Option<&str>, bytes: &[u8]) -> Result<PoseStampedMsg, PoseInputError> {
    let decode = |cause| PoseInputError::Decode { topic: topic.to_owned(), cause };
    match schema_name {
        None | Some("geometry_msgs/msg/PoseStamped") => super::decode::<PoseStampedMsg>(bytes).map_err(decode),
        Some("geometry_msgs/msg/PoseWithCovarianceStamped") => {
            let m: PoseWithCovarianceStampedMsg = super::decode(bytes).map_err(decode)?;
            Ok(PoseStampedMsg { header: m.header, position: m.position, orientation: m.orientation })
        }
        Some("nav_msgs/msg/Odometry") => {
            let m: OdometryMsg = super::decode(bytes).map_err(decode)?;
            Ok(PoseStampedMsg { header: m.header, position: m.position, orientation: m.orientation })
        }
        Some(other) => Err(PoseInputError::WrongType { topic: topic.to_owned(), found: other.to_owned() }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::{decode, encode};

    fn header() -> Header {
        Header { sec: 12, nanosec: 5, frame_id: "odom".into() }
    }

    #[test]
    fn every_pose_type_gives_its_pose() {
        let (p, q) = (Vector3 { x: 1.0, y: -2.0, z: 0.5 }, Quaternion { x: 0.0, y: 0.0, z: 0.6, w: 0.8 });
        let odom = OdometryMsg {
            header: header(),
            child_frame_id: "base_link".into(),
            position: p,
            orientation: q,
            pose_covariance: [0.1; 36],
            linear: Vector3 { x: 0.3, y: 0.0, z: 0.0 },
            angular: Vector3 { x: 0.0, y: 0.0, z: 0.2 },
            twist_covariance: [0.2; 36],
        };
        let bytes = encode(&odom);
        assert_eq!(decode::<OdometryMsg>(&bytes).unwrap(), odom);
        let cov = PoseWithCovarianceStampedMsg { header: header(), position: p, orientation: q, covariance: [0.5; 36] };
        let stamped = PoseStampedMsg { header: header(), position: p, orientation: q };
        for (name, bytes) in [
            (Some(OdometryMsg::TYPE_NAME), bytes),
            (Some(PoseWithCovarianceStampedMsg::TYPE_NAME), encode(&cov)),
            (Some(PoseStampedMsg::TYPE_NAME), encode(&stamped)),
            (None, encode(&stamped)),
        ] {
            assert_eq!(pose_from("/p", name, &bytes).unwrap(), stamped, "{name:?}");
        }
        // An odometry message read as a PoseStamped decodes to garbage: the type decides.
        let wrong = decode::<PoseStampedMsg>(&encode(&odom)).map(|m| m.orientation);
        assert_ne!(wrong.ok(), Some(q));
    }

    #[test]
    fn another_type_is_refused_naming_topic_and_types() {
        let e = pose_from("/imu/data", Some("sensor_msgs/msg/Imu"), &[0, 1, 0, 0]).unwrap_err().to_string();
        assert!(
            e.contains("/imu/data") && e.contains("sensor_msgs/msg/Imu") && e.contains("nav_msgs/msg/Odometry"),
            "{e}"
        );
        let e = pose_from("/odom", Some("nav_msgs/msg/Odometry"), &[0, 1, 0, 0, 1]).unwrap_err().to_string();
        assert!(e.starts_with("/odom: "), "{e}");
    }
}
