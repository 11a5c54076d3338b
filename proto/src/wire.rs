//! Building, encoding and validating whole messages.
//!
//! `decode_*` functions do all the checks a receiver needs before it trusts a message: valid
//! protobuf, a header, a schema version it speaks, a robot id, finite numbers and a point payload
//! that matches its declared count. Each failure is a [`WireError`] whose [`WireError::kind`] is
//! a stable short name, so servers can count rejections by kind.

use prost::Message;

use crate::codec::{self, CodecError, RadarPoint};
use crate::v1::{ClockSyncRequest, ClockSyncResponse, Header, PointCodec, Pose, RadarFrame, RadarMount};
use crate::{MAX_POINTS, SCHEMA_VERSION};

/// Why a received message was rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WireError {
    /// The bytes are not a protobuf message of the expected type.
    #[error("not a valid protobuf message: {0}")]
    Protobuf(#[from] prost::DecodeError),
    /// The message has no header.
    #[error("message has no header")]
    MissingHeader,
    /// The sender speaks another schema version.
    #[error("schema version {found} is not supported (this build speaks {supported})")]
    SchemaVersion {
        /// Version in the message.
        found: u32,
        /// [`SCHEMA_VERSION`].
        supported: u32,
    },
    /// Robot id 0 belongs to the server.
    #[error("robot id 0 is reserved for the server")]
    ReservedRobotId,
    /// The point payload is invalid.
    #[error("radar points: {0}")]
    Points(#[from] CodecError),
    /// A number that must be finite is NaN or infinite.
    #[error("{0} is not finite")]
    NonFinite(&'static str),
    /// The orientation is not a unit quaternion.
    #[error("orientation quaternion has norm {0}, expected 1")]
    NotUnitQuaternion(f64),
    /// A field outside the range it may take.
    #[error("{0} is out of range")]
    OutOfRange(&'static str),
    /// Larger than any valid message of its type; refused before it is decoded.
    #[error("{len} bytes is more than the {max} a valid message of this type can take")]
    Oversize {
        /// The payload's size, bytes.
        len: usize,
        /// The limit ([`MAX_RADAR_FRAME_BYTES`], [`MAX_POSE_BYTES`]).
        max: usize,
    },
}

impl WireError {
    /// A stable short name for counting rejections by kind.
    pub fn kind(&self) -> &'static str {
        match self {
            WireError::Protobuf(_) => "decode",
            WireError::MissingHeader => "missing_header",
            WireError::SchemaVersion { .. } => "schema_version",
            WireError::ReservedRobotId => "robot_id",
            WireError::Points(CodecError::TooManyPoints { .. }) => "too_many_points",
            WireError::Points(CodecError::NonFinite { .. }) | WireError::NonFinite(_) => "non_finite",
            WireError::Points(_) => "points",
            WireError::NotUnitQuaternion(_) => "quaternion",
            WireError::OutOfRange(_) => "out_of_range",
            WireError::Oversize { .. } => "oversize",
        }
    }
}

/// The largest radar frame a receiver accepts, bytes: [`MAX_POINTS`] points in the widest codec
/// (raw `f32`, 24 bytes a point) plus room for the header, the mount and fields a newer schema
/// may add. Anything larger cannot be a valid frame and is refused before decoding.
pub const MAX_RADAR_FRAME_BYTES: usize = MAX_POINTS * 24 + 4096;

/// The largest pose a receiver accepts, bytes (a valid pose takes about 130).
pub const MAX_POSE_BYTES: usize = 1024;

/// The largest clock-sync request or response a receiver accepts, bytes.
pub const MAX_CLOCK_MESSAGE_BYTES: usize = 1024;

fn check_size(bytes: &[u8], max: usize) -> Result<(), WireError> {
    match bytes.len() > max {
        true => Err(WireError::Oversize { len: bytes.len(), max }),
        false => Ok(()),
    }
}

/// A header for this schema version, without a run id (the server's messages, tests).
pub fn header(robot_id: u32, seq: u64, source_timestamp_ns: i64) -> Header {
    run_header(robot_id, 0, seq, source_timestamp_ns)
}

/// A robot's header in its run `run_id`.
pub fn run_header(robot_id: u32, run_id: u64, seq: u64, source_timestamp_ns: i64) -> Header {
    Header { schema_version: SCHEMA_VERSION, robot_id, seq, source_timestamp_ns, run_id }
}

/// Encodes any message to protobuf bytes.
pub fn encode<M: Message>(message: &M) -> Vec<u8> {
    message.encode_to_vec()
}

/// Builds a radar frame, encoding `points` with `codec`.
pub fn radar_frame(
    header: Header,
    mount: Option<RadarMount>,
    frame_number: u32,
    points: &[RadarPoint],
    codec: PointCodec,
) -> Result<RadarFrame, CodecError> {
    Ok(RadarFrame {
        header: Some(header),
        codec: codec as i32,
        point_count: points.len() as u32,
        points: codec::encode(points, codec)?.into(),
        mount,
        frame_number,
    })
}

fn check_header(header: Option<&Header>) -> Result<&Header, WireError> {
    let h = header.ok_or(WireError::MissingHeader)?;
    if h.schema_version != SCHEMA_VERSION {
        return Err(WireError::SchemaVersion { found: h.schema_version, supported: SCHEMA_VERSION });
    }
    Ok(h)
}

fn check_robot_header(header: Option<&Header>) -> Result<&Header, WireError> {
    let h = check_header(header)?;
    if h.robot_id == 0 {
        return Err(WireError::ReservedRobotId);
    }
    Ok(h)
}

fn finite(field: &'static str, v: f64) -> Result<(), WireError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(WireError::NonFinite(field))
    }
}

/// Decodes and validates a radar frame and its points (at most [`MAX_RADAR_FRAME_BYTES`]).
pub fn decode_radar_frame(bytes: &[u8]) -> Result<(RadarFrame, Vec<RadarPoint>), WireError> {
    check_size(bytes, MAX_RADAR_FRAME_BYTES)?;
    let frame = RadarFrame::decode(bytes)?;
    check_robot_header(frame.header.as_ref())?;
    if let Some(m) = &frame.mount {
        for (field, v) in
            [("mount.x_m", m.x_m), ("mount.y_m", m.y_m), ("mount.z_m", m.z_m), ("mount.yaw_rad", m.yaw_rad)]
        {
            finite(field, f64::from(v))?;
        }
    }
    let points = codec::decode(&frame.points, frame.codec, frame.point_count as usize)?;
    Ok((frame, points))
}

/// Decodes and validates a pose (at most [`MAX_POSE_BYTES`]): finite position, unit quaternion (within 1e-3).
pub fn decode_pose(bytes: &[u8]) -> Result<Pose, WireError> {
    check_size(bytes, MAX_POSE_BYTES)?;
    let pose = Pose::decode(bytes)?;
    check_robot_header(pose.header.as_ref())?;
    for (field, v) in [
        ("x_m", pose.x_m),
        ("y_m", pose.y_m),
        ("z_m", pose.z_m),
        ("qw", pose.qw),
        ("qx", pose.qx),
        ("qy", pose.qy),
        ("qz", pose.qz),
    ] {
        finite(field, v)?;
    }
    let norm = (pose.qw * pose.qw + pose.qx * pose.qx + pose.qy * pose.qy + pose.qz * pose.qz).sqrt();
    if (norm - 1.0).abs() > 1e-3 {
        return Err(WireError::NotUnitQuaternion(norm));
    }
    Ok(pose)
}

/// Decodes a clock-sync request (sent by the server; no robot header).
pub fn decode_clock_request(bytes: &[u8]) -> Result<ClockSyncRequest, WireError> {
    check_size(bytes, MAX_CLOCK_MESSAGE_BYTES)?;
    let req = ClockSyncRequest::decode(bytes)?;
    if req.schema_version != SCHEMA_VERSION {
        return Err(WireError::SchemaVersion { found: req.schema_version, supported: SCHEMA_VERSION });
    }
    // a phase needs a period a radar can keep: 1 ms .. 10 s
    if req.frame_phase_ns.is_some() && !(1_000_000..=10_000_000_000).contains(&req.frame_period_ns) {
        return Err(WireError::OutOfRange("frame_period_ns"));
    }
    Ok(req)
}

/// Decodes a clock-sync response from a robot.
pub fn decode_clock_response(bytes: &[u8]) -> Result<ClockSyncResponse, WireError> {
    check_size(bytes, MAX_CLOCK_MESSAGE_BYTES)?;
    let resp = ClockSyncResponse::decode(bytes)?;
    check_robot_header(resp.header.as_ref())?;
    Ok(resp)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::v1::PoseSource;

    fn pose(qw: f64) -> Pose {
        Pose {
            header: Some(header(2, 5, 99)),
            x_m: 1.0,
            y_m: -2.0,
            z_m: 0.0,
            qw,
            qx: 0.0,
            qy: 0.0,
            qz: 0.0,
            source: PoseSource::Mocap as i32,
        }
    }

    #[test]
    fn pose_round_trips() {
        let p = pose(1.0);
        assert_eq!(decode_pose(&encode(&p)).unwrap(), p);
    }

    #[test]
    fn rejections_have_stable_kinds() {
        assert_eq!(decode_pose(&[0xff, 0xff, 0xff]).unwrap_err().kind(), "decode");
        assert_eq!(decode_pose(&encode(&pose(0.5))).unwrap_err().kind(), "quaternion");
        assert_eq!(decode_pose(&encode(&pose(f64::NAN))).unwrap_err(), WireError::NonFinite("qw"));
        let mut old = pose(1.0);
        old.header.as_mut().unwrap().schema_version = 0;
        assert_eq!(decode_pose(&encode(&old)).unwrap_err().kind(), "schema_version");
        let mut server = pose(1.0);
        server.header.as_mut().unwrap().robot_id = 0;
        assert_eq!(decode_pose(&encode(&server)).unwrap_err(), WireError::ReservedRobotId);
        let mut bare = pose(1.0);
        bare.header = None;
        assert_eq!(decode_pose(&encode(&bare)).unwrap_err(), WireError::MissingHeader);
    }

    #[test]
    fn a_frame_claiming_a_million_points_is_rejected_by_kind() {
        let mut f = radar_frame(header(1, 0, 0), None, 0, &[], PointCodec::QuantDeltaLz4).unwrap();
        f.point_count = 1_000_000;
        assert_eq!(decode_radar_frame(&encode(&f)).unwrap_err().kind(), "too_many_points");
    }

    #[test]
    fn the_largest_valid_messages_fit_their_limits_and_larger_ones_are_oversize() {
        let extreme = RadarPoint { x_m: -1e30, y_m: 1e30, z_m: -1e30, doppler_mps: 1e30, snr_db: 1e30, noise_db: 1e30 };
        let mount = RadarMount { x_m: 1e30, y_m: -1e30, z_m: 1e30, yaw_rad: 3.0 };
        let widest = radar_frame(
            run_header(u32::MAX, u64::MAX, u64::MAX, i64::MIN),
            Some(mount),
            u32::MAX,
            &vec![extreme; MAX_POINTS],
            PointCodec::RawF32,
        )
        .unwrap();
        let bytes = encode(&widest);
        assert!(bytes.len() <= MAX_RADAR_FRAME_BYTES, "{} bytes", bytes.len());
        assert!(decode_radar_frame(&bytes).is_ok());
        let mut padded = bytes.clone();
        padded.resize(MAX_RADAR_FRAME_BYTES + 1, 0);
        assert_eq!(decode_radar_frame(&padded).unwrap_err().kind(), "oversize");
        let mut p = pose(1.0);
        p.header = Some(run_header(u32::MAX, u64::MAX, u64::MAX, i64::MIN));
        assert!(encode(&p).len() <= MAX_POSE_BYTES / 4);
        assert_eq!(decode_pose(&vec![0; MAX_POSE_BYTES + 1]).unwrap_err().kind(), "oversize");
        assert_eq!(decode_clock_response(&vec![0; MAX_CLOCK_MESSAGE_BYTES + 1]).unwrap_err().kind(), "oversize");
    }

    #[test]
    fn clock_messages_round_trip() {
        let req = ClockSyncRequest { schema_version: SCHEMA_VERSION, seq: 3, server_send_ns: -5, ..Default::default() };
        assert_eq!(decode_clock_request(&encode(&req)).unwrap(), req);
        let aligned = ClockSyncRequest { frame_phase_ns: Some(7), frame_period_ns: 33_333_333, ..req };
        assert_eq!(decode_clock_request(&encode(&aligned)).unwrap(), aligned);
        let no_period = ClockSyncRequest { frame_period_ns: 0, ..aligned };
        assert_eq!(decode_clock_request(&encode(&no_period)).unwrap_err().kind(), "out_of_range");
        let resp = ClockSyncResponse {
            header: Some(header(4, 3, 10)),
            server_send_ns: -5,
            robot_receive_ns: 8,
            robot_transmit_ns: 9,
        };
        assert_eq!(decode_clock_response(&encode(&resp)).unwrap(), resp);
    }
}
