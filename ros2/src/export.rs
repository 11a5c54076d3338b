//! A recording (`docs/recording.md`) as an MCAP file in the ROS 2 profile, for Foxglove,
//! rosbag2 and any MCAP reader. Every received radar frame and pose and every published
//! occupancy frame becomes ROS 2 messages (CDR):
//!
//! | topic | type | frame | stamp |
//! | --- | --- | --- | --- |
//! | `/robot<N>/radar/points` | `sensor_msgs/msg/PointCloud2` | `robot<N>/radar` | the robot's |
//! | `/robot<N>/pose` | `geometry_msgs/msg/PoseStamped` | `world` | the robot's |
//! | `/tf` | `tf2_msgs/msg/TFMessage` (`world` → `robot<N>`) | | the robot's |
//! | `/tf_static` | `tf2_msgs/msg/TFMessage` (`robot<N>` → `robot<N>/radar`) | | first frame's |
//! | `/cpml/occupancy/voxels` | `visualization_msgs/msg/MarkerArray` (a cube list) | `world` | the server's |
//! | `/map` | `nav_msgs/msg/OccupancyGrid` (at most one per `grid_interval_ns`) | `world` | the server's |
//!
//! and, unless left out, the native protobuf messages on their Zenoh keys (MCAP's protobuf
//! profile: the schema is the `FileDescriptorSet`). Log times are the server's receive or
//! publish times; header stamps keep the clock the message was stamped with, so a robot's
//! points and its poses line up in `tf` even when its clock is off.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use prost::Message as _;

use cpml_proto::keys::Keys;
use cpml_proto::v1;
use cpml_proto::wire;
use cpml_recording::{Direction, RecordingError, RecordingReader};
use occupancy_map::{MapConfig, OccupancyMap};

pub use mcap::Compression;

use crate::cloud;
use crate::convert::{mount_transform, occupancy_grid, pose_stamped, pose_transform, robot_frames, voxel_markers};
use crate::msgs::{Header, RosMessage, TfMessage};
use crate::types::ros2msg_schema;

/// How to export.
#[derive(Debug, Clone)]
pub struct ExportOptions {
    /// Key prefix the recording was made under.
    pub keys: Keys,
    /// At most one `/map` grid per this many ns of log time (0: none).
    pub grid_interval_ns: i64,
    /// Also write the native protobuf messages.
    pub native: bool,
    /// Chunk compression.
    pub compression: Option<Compression>,
}

impl Default for ExportOptions {
    fn default() -> Self {
        ExportOptions {
            keys: Keys::default(),
            grid_interval_ns: 1_000_000_000,
            native: true,
            compression: Some(Compression::Zstd),
        }
    }
}

/// What an export wrote.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ExportSummary {
    /// Messages per topic.
    pub messages: BTreeMap<String, u64>,
    /// Records read.
    pub records: u64,
    /// Records left out (keys and message kinds with no ROS 2 form), by key.
    pub skipped: BTreeMap<String, u64>,
    /// Records whose bytes did not decode (left out, counted).
    pub undecodable: u64,
    /// Bytes written.
    pub bytes: u64,
}

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The recording.
    #[error(transparent)]
    Recording(#[from] RecordingError),
    /// The MCAP writer.
    #[error("{path}")]
    Mcap {
        /// The output.
        path: PathBuf,
        /// Why.
        source: mcap::McapError,
    },
    /// A message type without a definition here (a bug: every exported type has one).
    #[error(transparent)]
    Schema(#[from] crate::types::UnknownType),
    /// The output file.
    #[error("{path}")]
    Io {
        /// The output.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
}

/// The recorded messages that have a form in the export.
enum Kind {
    Radar,
    Pose,
    Occupancy,
    Graph,
}

/// The MCAP writer and the channels made so far.
struct Out {
    writer: mcap::Writer<BufWriter<File>>,
    path: PathBuf,
    schemas: HashMap<String, u16>,
    channels: HashMap<String, u16>,
    sequence: u32,
    summary: ExportSummary,
}

impl Out {
    fn err(&self) -> impl Fn(mcap::McapError) -> ExportError + '_ {
        |source| ExportError::Mcap { path: self.path.clone(), source }
    }

    fn channel(&mut self, topic: &str, schema: (&str, &str), message_encoding: &str) -> Result<u16, ExportError> {
        if let Some(id) = self.channels.get(topic) {
            return Ok(*id);
        }
        let (name, encoding) = schema;
        let schema_id = match self.schemas.get(name) {
            Some(id) => *id,
            None => {
                let data = if encoding == "protobuf" {
                    cpml_proto::FILE_DESCRIPTOR_SET.to_vec()
                } else {
                    ros2msg_schema(name)?.into_bytes()
                };
                let id = self.writer.add_schema(name, encoding, &data).map_err(self.err())?;
                self.schemas.insert(name.to_owned(), id);
                id
            }
        };
        let id = self.writer.add_channel(schema_id, topic, message_encoding, &BTreeMap::new()).map_err(self.err())?;
        self.channels.insert(topic.to_owned(), id);
        Ok(id)
    }

    fn write(&mut self, channel_id: u16, log_ns: i64, publish_ns: i64, data: &[u8]) -> Result<(), ExportError> {
        self.sequence += 1;
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: self.sequence,
            log_time: log_ns.max(0) as u64,
            publish_time: publish_ns.max(0) as u64,
        };
        self.writer.write_to_known_channel(&header, data).map_err(self.err())
    }

    fn ros<M: RosMessage>(&mut self, topic: &str, log_ns: i64, stamp_ns: i64, m: &M) -> Result<(), ExportError> {
        let id = self.channel(topic, (M::TYPE, "ros2msg"), "cdr")?;
        self.write(id, log_ns, stamp_ns, &m.to_cdr())?;
        *self.summary.messages.entry(topic.to_owned()).or_default() += 1;
        Ok(())
    }

    fn native(
        &mut self,
        topic: &str,
        message: &str,
        log_ns: i64,
        stamp_ns: i64,
        bytes: &[u8],
    ) -> Result<(), ExportError> {
        let id = self.channel(topic, (message, "protobuf"), "protobuf")?;
        self.write(id, log_ns, stamp_ns, bytes)?;
        *self.summary.messages.entry(topic.to_owned()).or_default() += 1;
        Ok(())
    }
}

/// Exports the recording at `input` to a new MCAP file at `output`; `progress` is told the
/// bytes of the recording read so far.
pub fn export(
    input: &Path,
    output: &Path,
    options: &ExportOptions,
    mut progress: impl FnMut(u64),
) -> Result<ExportSummary, ExportError> {
    let keys = &options.keys;
    let mut reader = RecordingReader::open(input)?;
    let file = File::create(output).map_err(|source| ExportError::Io { path: output.to_owned(), source })?;
    let writer = mcap::WriteOptions::new()
        .profile("ros2")
        .library(format!("cpml {}", env!("CARGO_PKG_VERSION")))
        .compression(options.compression)
        .create(BufWriter::new(file))
        .map_err(|source| ExportError::Mcap { path: output.to_owned(), source })?;
    let mut out = Out {
        writer,
        path: output.to_owned(),
        schemas: HashMap::new(),
        channels: HashMap::new(),
        sequence: 0,
        summary: ExportSummary::default(),
    };
    let mut mounts: BTreeMap<u32, v1::RadarMount> = BTreeMap::new();
    let mut map: Option<OccupancyMap> = None;
    let mut last_grid_ns = i64::MIN;
    while let Some(record) = reader.next() {
        let record = record?;
        out.summary.records += 1;
        if out.summary.records.is_multiple_of(1024) {
            progress(reader.valid_len());
        }
        let (t, key) = (record.time_ns, record.key.as_str());
        let robot = keys.robot_id_of(key);
        let kind = match (record.direction, robot) {
            (Direction::Received, Some(r)) if key == keys.radar(r) => Kind::Radar,
            (Direction::Received, Some(r)) if key == keys.pose(r) => Kind::Pose,
            (Direction::Published, None) if key == keys.occupancy_frame() => Kind::Occupancy,
            (Direction::Published, None) if key == keys.server_graph() => Kind::Graph,
            _ => {
                *out.summary.skipped.entry(record.key.clone()).or_default() += 1;
                continue;
            }
        };
        let robot = robot.unwrap_or(0);
        let (robot_frame, radar_frame) = robot_frames(robot);
        match kind {
            Kind::Radar => {
                let Ok((frame, points)) = wire::decode_radar_frame(&record.payload) else {
                    out.summary.undecodable += 1;
                    continue;
                };
                let stamp = frame.header.as_ref().map_or(t, |h| h.source_timestamp_ns);
                if let Some(m) = frame.mount.filter(|m| mounts.get(&robot) != Some(m)) {
                    mounts.insert(robot, m);
                    let transforms = vec![mount_transform(robot, &m, stamp)];
                    out.ros("/tf_static", t, stamp, &TfMessage { transforms })?;
                }
                let cloud = cloud::to_cloud(Header::new(stamp, radar_frame), &points);
                out.ros(&format!("/{robot_frame}/radar/points"), t, stamp, &cloud)?;
                if options.native {
                    out.native(key, "cpml.v1.RadarFrame", t, stamp, &record.payload)?;
                }
            }
            Kind::Pose => {
                let Ok(p) = wire::decode_pose(&record.payload) else {
                    out.summary.undecodable += 1;
                    continue;
                };
                let stamp = p.header.as_ref().map_or(t, |h| h.source_timestamp_ns);
                let pose = pose_stamped(&p, stamp);
                out.ros(&format!("/{robot_frame}/pose"), t, stamp, &pose)?;
                out.ros("/tf", t, stamp, &TfMessage { transforms: vec![pose_transform(robot, &pose)] })?;
                if options.native {
                    out.native(key, "cpml.v1.Pose", t, stamp, &record.payload)?;
                }
            }
            Kind::Occupancy => {
                let Ok(frame) = v1::OccupancyFrame::decode(&*record.payload) else {
                    out.summary.undecodable += 1;
                    continue;
                };
                out.ros("/cpml/occupancy/voxels", t, t, &voxel_markers(&frame, t))?;
                if map.is_none() {
                    map = OccupancyMap::new(MapConfig::default(), f64::from(frame.voxel_size_m)).ok();
                }
                if let Some(map) = map.as_mut() {
                    if map.integrate(&frame).is_ok()
                        && options.grid_interval_ns > 0
                        && t.saturating_sub(last_grid_ns) >= options.grid_interval_ns
                    {
                        if let Some(grid) = occupancy_grid(map, t) {
                            out.ros("/map", t, t, &grid)?;
                            last_grid_ns = t;
                        }
                    }
                }
                if options.native {
                    out.native(key, "cpml.v1.OccupancyFrame", t, t, &record.payload)?;
                }
            }
            Kind::Graph => {
                if options.native {
                    out.native(key, "cpml.v1.GraphSummary", t, t, &record.payload)?;
                } else {
                    *out.summary.skipped.entry(record.key.clone()).or_default() += 1;
                }
            }
        }
    }
    progress(reader.valid_len());
    out.writer.finish().map_err(|source| ExportError::Mcap { path: output.to_owned(), source })?;
    drop(out.writer);
    out.summary.bytes = std::fs::metadata(output).map(|m| m.len()).unwrap_or(0);
    Ok(out.summary)
}
