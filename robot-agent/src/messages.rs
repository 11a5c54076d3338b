//! Pure builders of the agent's wire messages from the simulation: no I/O, no clock. The live
//! agent and any offline user (dataset builder, tests) produce the same bytes from the same
//! (session, robot, index, sequence number, clock).

use cpml_proto::codec::CodecError;
use cpml_proto::v1::{self, PointCodec, PoseSource};
use cpml_proto::wire;
use cpml_sim::{ClockModel, PoseSourceKind, Session};

/// Radar frame `index` of `robot_id`, stamped in the agent's clock, as a protobuf message.
///
/// `epoch_unix_ns` is the wall time of session time 0.
pub fn radar_message(
    session: &Session,
    clock: &ClockModel,
    epoch_unix_ns: i64,
    robot_id: u32,
    index: u64,
    seq: u64,
    codec: PointCodec,
) -> Result<v1::RadarFrame, CodecError> {
    let frame = session.radar_frame(robot_id, index);
    let stamp = clock.local_ns(epoch_unix_ns + seconds_to_ns(frame.time_s));
    let mount = session.spec().robot.radar_mount;
    let mount = v1::RadarMount {
        x_m: mount.x_m as f32,
        y_m: mount.y_m as f32,
        z_m: mount.z_m as f32,
        yaw_rad: mount.yaw_rad as f32,
    };
    // the sensor's frame counter is 32 bits wide and wraps
    wire::radar_frame(
        wire::header(robot_id, seq, stamp),
        Some(mount),
        index as u32,
        &frame.detections.points,
        codec,
    )
}

/// Pose sample `index` of `robot_id`, stamped in the agent's clock.
pub fn pose_message(
    session: &Session,
    clock: &ClockModel,
    epoch_unix_ns: i64,
    robot_id: u32,
    index: u64,
    seq: u64,
) -> v1::Pose {
    let p = session.pose_sample(robot_id, index);
    let q = p.orientation.quaternion();
    v1::Pose {
        header: Some(wire::header(
            robot_id,
            seq,
            clock.local_ns(epoch_unix_ns + seconds_to_ns(p.time_s)),
        )),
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

/// Session seconds to nanoseconds.
pub fn seconds_to_ns(t_s: f64) -> i64 {
    (t_s * 1e9).round() as i64
}

#[cfg(test)]
mod tests {
    use super::*;
    use cpml_sim::SessionSpec;
    use cpml_world::{Layout, Scenario};

    #[test]
    fn messages_are_deterministic_and_stamped_in_the_agent_clock() {
        let session = Session::new(SessionSpec::new(
            Layout::load("layout1").unwrap(),
            Scenario::Vertical,
            9,
        ))
        .unwrap();
        let clock = ClockModel {
            offset_ns: 200_000_000,
            drift_ppm: 0.0,
            epoch_ns: 0,
        };
        let a = radar_message(&session, &clock, 0, 2, 30, 5, PointCodec::QuantDeltaRice).unwrap();
        let b = radar_message(&session, &clock, 0, 2, 30, 5, PointCodec::QuantDeltaRice).unwrap();
        assert_eq!(wire::encode(&a), wire::encode(&b), "byte-identical");
        let h = a.header.unwrap();
        assert_eq!((h.robot_id, h.seq), (2, 5));
        assert_eq!(
            h.source_timestamp_ns,
            200_000_000 + seconds_to_ns(session.frame_time_s(2, 30))
        );
        let p = pose_message(&session, &clock, 1_000, 1, 200, 0);
        assert_eq!(
            p.header.unwrap().source_timestamp_ns,
            1_000 + 200_000_000 + 1_000_000_000
        );
        wire::decode_pose(&wire::encode(&p)).unwrap();
    }
}
