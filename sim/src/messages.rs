//! Pure builders of a simulated robot's wire messages: no I/O, no clock. The live agent and
//! offline users (dataset builder, virtual-time tests) produce the same bytes from the same
//! (session, clock, robot, index, sequence number).

use crate::{ClockModel, PoseSourceKind, Session};
use cpml_proto::codec::CodecError;
use cpml_proto::v1::{self, PointCodec, PoseSource};
use cpml_proto::wire;

/// Builds one session's messages as an agent with `clock` would stamp them.
#[derive(Debug, Clone, Copy)]
pub struct MessageBuilder<'a> {
    /// The simulated session.
    pub session: &'a Session,
    /// The agent's clock.
    pub clock: ClockModel,
    /// Wall time (Unix ns) of session time 0.
    pub epoch_unix_ns: i64,
    /// The agent's run id, written in every header (0: none).
    pub run_id: u64,
}

impl MessageBuilder<'_> {
    /// Session time `t_s` in the agent's clock, ns.
    pub fn stamp(&self, t_s: f64) -> i64 {
        self.clock.local_ns(self.epoch_unix_ns + seconds_to_ns(t_s))
    }

    /// The header of `robot_id`'s message number `seq` captured at session time `time_s`.
    pub fn header(&self, robot_id: u32, seq: u64, time_s: f64) -> v1::Header {
        wire::run_header(robot_id, self.run_id, seq, self.stamp(time_s))
    }

    /// Radar frame `index` of `robot_id` as a protobuf message.
    pub fn radar(&self, robot_id: u32, index: u64, seq: u64, codec: PointCodec) -> Result<v1::RadarFrame, CodecError> {
        self.radar_at(robot_id, index, self.session.frame_time_s(robot_id, index), seq, codec)
    }

    /// Radar frame `index` of `robot_id` captured at session time `time_s`.
    pub fn radar_at(
        &self,
        robot_id: u32,
        index: u64,
        time_s: f64,
        seq: u64,
        codec: PointCodec,
    ) -> Result<v1::RadarFrame, CodecError> {
        let frame = self.session.radar_frame_at(robot_id, index, time_s);
        let m = self.session.spec().robot.radar_mount;
        let mount =
            v1::RadarMount { x_m: m.x_m as f32, y_m: m.y_m as f32, z_m: m.z_m as f32, yaw_rad: m.yaw_rad as f32 };
        let header = self.header(robot_id, seq, frame.time_s);
        // the sensor's frame counter is 32 bits wide and wraps
        wire::radar_frame(header, Some(mount), index as u32, &frame.detections.points, codec)
    }

    /// Pose sample `index` of `robot_id` as a protobuf message.
    pub fn pose(&self, robot_id: u32, index: u64, seq: u64) -> v1::Pose {
        let p = self.session.pose_sample(robot_id, index);
        let q = p.orientation.quaternion();
        v1::Pose {
            header: Some(self.header(robot_id, seq, p.time_s)),
            x_m: p.position.x,
            y_m: p.position.y,
            z_m: p.position.z,
            qw: q.w,
            qx: q.i,
            qy: q.j,
            qz: q.k,
            source: match p.source {
                PoseSourceKind::Mocap => PoseSource::Mocap,
                PoseSourceKind::Odometry => PoseSource::Odometry,
            } as i32,
        }
    }
}

/// Session seconds to nanoseconds.
pub fn seconds_to_ns(t_s: f64) -> i64 {
    (t_s * 1e9).round() as i64
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::SessionSpec;
    use cpml_world::{Layout, Scenario};

    #[test]
    fn messages_are_deterministic_and_stamped_in_the_agent_clock() {
        let session = Session::new(SessionSpec::new(Layout::load("layout1").unwrap(), Scenario::Vertical, 9)).unwrap();
        let clock = ClockModel { offset_ns: 200_000_000, ..Default::default() };
        let build = MessageBuilder { session: &session, clock, epoch_unix_ns: 0, run_id: 7 };
        let a = build.radar(2, 30, 5, PointCodec::QuantDeltaRice).unwrap();
        let b = build.radar(2, 30, 5, PointCodec::QuantDeltaRice).unwrap();
        assert_eq!(wire::encode(&a), wire::encode(&b), "byte-identical");
        let h = a.header.unwrap();
        assert_eq!((h.robot_id, h.seq, h.run_id), (2, 5, 7));
        assert_eq!(h.source_timestamp_ns, 200_000_000 + seconds_to_ns(session.frame_time_s(2, 30)));
        let later = MessageBuilder { epoch_unix_ns: 1_000, ..build };
        let p = later.pose(1, 200, 0);
        assert_eq!(p.header.unwrap().source_timestamp_ns, 1_000 + 200_000_000 + 1_000_000_000);
        wire::decode_pose(&wire::encode(&p)).unwrap();
    }
}
