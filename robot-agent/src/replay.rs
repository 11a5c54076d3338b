//! Replaying a server recording (`fusion-server --record`, format in `docs/recording.md`)
//! instead of simulating: the agent publishes its robot's recorded radar frames and poses, byte
//! for byte, with their recorded spacing, and answers clock sync with a clock under which the
//! recorded timestamps look current — so a server fuses the replay as it fused the original.

use std::path::Path;

use prost::Message;

use cpml_proto::keys::Keys;
use cpml_proto::v1::{Pose, RadarFrame};
use cpml_recording::{Direction, RecordingError, RecordingReader};
use cpml_sim::ClockModel;

/// One message to publish again.
#[derive(Debug, Clone)]
pub struct ReplayMessage {
    /// When the server received it, ns since the first replayed message.
    pub after_ns: i64,
    /// Radar frame (else pose).
    pub radar: bool,
    /// The bytes as recorded.
    pub bytes: Vec<u8>,
    /// Radar points in it.
    pub points: u32,
    /// Where the robot was (poses).
    pub position_m: Option<[f64; 2]>,
}

/// A robot's messages from a recording, in order.
#[derive(Debug, Clone)]
pub struct Replay {
    /// The messages.
    pub messages: Vec<ReplayMessage>,
    /// Robot clock minus server clock during the recording (median over the messages).
    pub recorded_offset_ns: i64,
    first_received_ns: i64,
    /// A torn tail the recording ended with (bytes), if its writer was killed.
    pub torn_tail_bytes: u64,
    /// The run the recorded messages were sent under (the replay answers clock sync under it).
    pub run_id: u64,
}

/// Why a recording cannot be replayed.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The file is unreadable or corrupt.
    #[error(transparent)]
    Recording(#[from] RecordingError),
    /// A recorded message of this robot does not decode.
    #[error("{path}: record {index} on {key} is not a valid message: {why}")]
    BadMessage {
        /// The file.
        path: String,
        /// Record number.
        index: usize,
        /// Its key.
        key: String,
        /// Decoder's message.
        why: String,
    },
    /// Nothing of this robot in the file.
    #[error("{path} holds no radar frame or pose of robot {robot}")]
    Empty {
        /// The file.
        path: String,
        /// The robot.
        robot: u32,
    },
}

impl Replay {
    /// Reads `robot`'s received radar frames and poses from the recording at `path`.
    pub fn load(path: &Path, keys: &Keys, robot: u32) -> Result<Replay, ReplayError> {
        let (radar_key, pose_key) = (keys.radar(robot), keys.pose(robot));
        let mut reader = RecordingReader::open(path)?;
        let mut messages = Vec::new();
        let mut offsets = Vec::new();
        let mut first = None;
        let mut run_id = None;
        for (index, record) in reader.by_ref().enumerate() {
            let record = record?;
            let radar = record.key == radar_key;
            if record.direction != Direction::Received || !(radar || record.key == pose_key) {
                continue;
            }
            let bad = |why: String| ReplayError::BadMessage {
                path: path.display().to_string(),
                index,
                key: record.key.clone(),
                why,
            };
            let (header, points, position_m) = if radar {
                let f = RadarFrame::decode(&*record.payload).map_err(|e| bad(e.to_string()))?;
                (f.header, f.point_count, None)
            } else {
                let p = Pose::decode(&*record.payload).map_err(|e| bad(e.to_string()))?;
                (p.header, 0, Some([p.x_m, p.y_m]))
            };
            let header = header.ok_or_else(|| bad("no header".into()))?;
            run_id.get_or_insert(header.run_id);
            offsets.push(header.source_timestamp_ns - record.time_ns);
            let first_ns = *first.get_or_insert(record.time_ns);
            messages.push(ReplayMessage {
                after_ns: record.time_ns - first_ns,
                radar,
                bytes: record.payload,
                points,
                position_m,
            });
        }
        let torn_tail_bytes = reader.torn_tail().map_or(0, |t| t.bytes);
        let Some(first_received_ns) = first else {
            return Err(ReplayError::Empty { path: path.display().to_string(), robot });
        };
        offsets.sort_unstable();
        // the order messages were received in is the order they go out again
        messages.sort_by_key(|m| m.after_ns);
        Ok(Replay {
            messages,
            recorded_offset_ns: offsets[offsets.len() / 2],
            first_received_ns,
            torn_tail_bytes,
            run_id: run_id.unwrap_or(0),
        })
    }

    /// The clock to answer clock sync with when the replay starts at true time `start_ns`:
    /// it reads at each message's publication what the robot's clock read when it was sent.
    pub fn clock(&self, start_ns: i64) -> ClockModel {
        ClockModel {
            offset_ns: self.first_received_ns + self.recorded_offset_ns - start_ns,
            epoch_ns: start_ns,
            ..ClockModel::default()
        }
    }
}
