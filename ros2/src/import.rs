//! A ROS 2 MCAP file (rosbag2's MCAP storage, or [`crate::export`]'s output) as a CPML
//! recording that `robot-agent --replay` plays into the live system: per robot, a radar
//! topic (`sensor_msgs/msg/PointCloud2`, fields mapped by name, see [`crate::cloud`]) and a
//! pose topic (`geometry_msgs/msg/PoseStamped` or `TransformStamped`, the robot's base in
//! the world frame, REP 105's `map`/`world`). The bag's header stamps become the robot's
//! clock (`source_timestamp_ns`), its log times the server's receive times.
//!
//! The radar's mount on the robot comes from the `/tf_static` transform whose child is the
//! point cloud's frame (its translation and yaw; the pipeline models a level radar), unless
//! one is given.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use cpml_proto::codec::RadarPoint;
use cpml_proto::keys::Keys;
use cpml_proto::v1::{self, PointCodec, PoseSource};
use cpml_proto::{wire, MAX_POINTS};
use cpml_recording::{Direction, Record, Recorder, RecordingError};

use crate::cdr::CdrError;
use crate::cloud::FieldMap;
use crate::msgs::{PointCloud2, PoseStamped, RosMessage, TfMessage, TransformStamped};

/// Where one robot's data is in the bag.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotTopics {
    /// The robot's id in CPML.
    pub robot: u32,
    /// Its point clouds.
    pub radar_topic: String,
    /// Its poses.
    pub pose_topic: String,
    /// Its radar's mount, if not from `/tf_static`.
    pub mount: Option<v1::RadarMount>,
}

/// How to import.
#[derive(Debug, Clone)]
pub struct ImportOptions {
    /// The robots.
    pub robots: Vec<RobotTopics>,
    /// Key prefix of the recording.
    pub keys: Keys,
    /// Point codec of the radar frames written (raw keeps every value exactly).
    pub codec: PointCodec,
}

/// What an import did, per robot.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RobotImport {
    /// Radar frames written.
    pub radar_frames: u64,
    /// Poses written.
    pub poses: u64,
    /// Detections written.
    pub points: u64,
    /// Points left out: a non-finite coordinate.
    pub nonfinite_points: u64,
    /// Points left out: beyond the radar's limit of [`MAX_POINTS`] a frame.
    pub excess_points: u64,
    /// First and last stamp, ns.
    pub stamps_ns: Option<(i64, i64)>,
}

/// What an import did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ImportSummary {
    /// Per robot.
    pub robots: BTreeMap<u32, RobotImport>,
    /// Messages on other topics (ignored).
    pub other_messages: u64,
}

/// Why an import failed; every message names the topic and, for data, the message.
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    /// The input file.
    #[error("{path}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// Not an MCAP file, or a damaged one.
    #[error("{path}")]
    Mcap {
        /// The file.
        path: PathBuf,
        /// Why.
        source: mcap::McapError,
    },
    /// The recording written.
    #[error(transparent)]
    Recording(#[from] RecordingError),
    /// A topic that is not in the bag.
    #[error("robot {robot}: topic {topic} is not in the bag (its topics: {available})")]
    NoTopic {
        /// The robot.
        robot: u32,
        /// The topic.
        topic: String,
        /// What the bag has.
        available: String,
    },
    /// A topic of the wrong type or encoding.
    #[error("robot {robot}: topic {topic} carries {found}; expected {expected}")]
    WrongType {
        /// The robot.
        robot: u32,
        /// The topic.
        topic: String,
        /// Its schema and encoding.
        found: String,
        /// What would do.
        expected: &'static str,
    },
    /// A message that does not decode.
    #[error("robot {robot}: message {index} on {topic}: {why}")]
    BadMessage {
        /// The robot.
        robot: u32,
        /// The topic.
        topic: String,
        /// Its position on the topic (from 0).
        index: u64,
        /// Why.
        why: String,
    },
    /// No mount for a radar.
    #[error(
        "robot {robot}: no /tf_static transform has the point clouds' frame {frame:?} as its child; give the radar's mount (--mount)"
    )]
    NoMount {
        /// The robot.
        robot: u32,
        /// The clouds' frame.
        frame: String,
    },
    /// A tilted radar.
    #[error("robot {robot}: the radar mount {frame:?} is tilted (roll {roll_deg:.1}°, pitch {pitch_deg:.1}°); the pipeline models a level radar")]
    TiltedMount {
        /// The robot.
        robot: u32,
        /// The radar frame.
        frame: String,
        /// Roll.
        roll_deg: f64,
        /// Pitch.
        pitch_deg: f64,
    },
    /// A file without MCAP's magic at its start.
    #[error("{0} is not an MCAP file (no MCAP magic at its start)")]
    NotMcap(PathBuf),
    /// Two robots on one topic, no robot, or an output that exists.
    #[error("{0}")]
    Options(String),
}

fn mcap_err(path: &Path) -> impl Fn(mcap::McapError) -> ImportError + '_ {
    move |source| ImportError::Mcap { path: path.to_owned(), source }
}

/// Roll, pitch and yaw (radians) of a unit quaternion (x, y, z, w).
fn euler(q: [f64; 4]) -> [f64; 3] {
    let [x, y, z, w] = q;
    let roll = (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y));
    let pitch = (2.0 * (w * y - z * x)).clamp(-1.0, 1.0).asin();
    let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
    [roll, pitch, yaw]
}

fn mount_of(robot: u32, t: &TransformStamped) -> Result<v1::RadarMount, ImportError> {
    let [roll, pitch, _] = euler(t.rotation);
    // a level mount's quaternion is (0, 0, sin(yaw/2), cos(yaw/2)): the half angle gives yaw
    // back as exported (the general formula turns an exported π into −π + 9e-8, which moves
    // points by a few ulps and can flip a voxel)
    let mut yaw = 2.0 * t.rotation[2].atan2(t.rotation[3]);
    if yaw > std::f64::consts::PI + 1e-6 {
        yaw -= std::f64::consts::TAU;
    } else if yaw < -std::f64::consts::PI - 1e-6 {
        yaw += std::f64::consts::TAU;
    }
    let limit = 0.5f64.to_radians();
    if roll.abs() > limit || pitch.abs() > limit {
        return Err(ImportError::TiltedMount {
            robot,
            frame: t.child_frame_id.clone(),
            roll_deg: roll.to_degrees(),
            pitch_deg: pitch.to_degrees(),
        });
    }
    let [x, y, z] = t.translation.map(|v| v as f32);
    Ok(v1::RadarMount { x_m: x, y_m: y, z_m: z, yaw_rad: yaw as f32 })
}

/// A robot's message in the recording being written.
struct Pending {
    log_ns: i64,
    robot: u32,
    radar: bool,
    bytes: Vec<u8>,
}

/// Imports the robots' topics of the MCAP file (or rosbag2 directory) at `input` into a new
/// recording at `output`. The files are read into memory whole.
pub fn import(input: &Path, output: &Path, options: &ImportOptions) -> Result<ImportSummary, ImportError> {
    if options.robots.is_empty() {
        return Err(ImportError::Options("name at least one robot and its topics".into()));
    }
    let mut by_topic: BTreeMap<&str, (u32, bool)> = BTreeMap::new();
    for r in &options.robots {
        for (topic, radar) in [(r.radar_topic.as_str(), true), (r.pose_topic.as_str(), false)] {
            if by_topic.insert(topic, (r.robot, radar)).is_some() {
                return Err(ImportError::Options(format!("topic {topic} is named twice")));
            }
        }
    }
    if output.exists() {
        return Err(ImportError::Options(format!("{} exists: remove it or choose another name", output.display())));
    }
    let files = mcap_files(input)?;
    let mut channels = Vec::new();
    let mut complete_summaries = true;
    for (path, bytes) in &files {
        match mcap::Summary::read(bytes).map_err(mcap_err(path))? {
            Some(s) => channels.extend(s.channels.values().map(|c| c.topic.clone())),
            None => complete_summaries = false,
        }
    }
    let available = || {
        let mut c = channels.clone();
        c.sort();
        c.dedup();
        c.join(", ")
    };
    // a file without a summary lists its channels only as it is read: checked at the end
    if complete_summaries {
        for (topic, (robot, _)) in &by_topic {
            if !channels.iter().any(|c| c == topic) {
                return Err(ImportError::NoTopic { robot: *robot, topic: (*topic).into(), available: available() });
            }
        }
    }

    // the mounts, from /tf_static (first pass)
    let mut static_tf: BTreeMap<String, TransformStamped> = BTreeMap::new();
    for (path, bytes) in &files {
        for m in mcap::MessageStream::new(bytes).map_err(mcap_err(path))? {
            let m = m.map_err(mcap_err(path))?;
            if m.channel.topic == "/tf_static" && m.channel.message_encoding == "cdr" {
                if let Ok(tf) = TfMessage::from_cdr(&m.data) {
                    for t in tf.transforms {
                        static_tf.insert(t.child_frame_id.clone(), t);
                    }
                }
            }
        }
    }

    let mut out: BTreeMap<u32, RobotImport> =
        options.robots.iter().map(|r| (r.robot, RobotImport::default())).collect();
    let mut mounts: BTreeMap<u32, v1::RadarMount> =
        options.robots.iter().filter_map(|r| r.mount.map(|m| (r.robot, m))).collect();
    let mut field_maps: BTreeMap<u16, FieldMap> = BTreeMap::new();
    // messages seen per topic, for errors that name one
    let mut index: BTreeMap<String, u64> = BTreeMap::new();
    let mut pending = Vec::new();
    let mut other_messages = 0;
    // a run id per input file and robot, so a replay of another bag is another run
    let first = files.first().map_or(&[][..], |(_, b)| &b[..b.len().min(1 << 20)]);
    let run_base = u64::from(fnv1a(first)) << 16;
    let messages =
        files.iter().map(|(path, bytes)| mcap::MessageStream::new(bytes).map_err(mcap_err(path)).map(|s| (path, s)));
    for stream in messages {
        let (path, stream) = stream?;
        for m in stream {
            let m = m.map_err(mcap_err(path))?;
            let topic = m.channel.topic.as_str();
            let Some(&(robot, radar)) = by_topic.get(topic) else {
                other_messages += 1;
                continue;
            };
            let schema = m.channel.schema.as_ref().map_or("no schema", |s| s.name.as_str());
            let counter = index.entry(topic.to_owned()).or_default();
            let this_index = *counter;
            *counter += 1;
            let bad = |why: String| ImportError::BadMessage { robot, topic: topic.into(), index: this_index, why };
            let wrong = |expected| ImportError::WrongType {
                robot,
                topic: topic.into(),
                found: format!("{schema} ({})", m.channel.message_encoding),
                expected,
            };
            let stats = out.entry(robot).or_default();
            let seq = stats.radar_frames + stats.poses + 1;
            let run_id = run_base | u64::from(robot);
            let (stamp_ns, message) = if radar {
                if schema != PointCloud2::TYPE || m.channel.message_encoding != "cdr" {
                    return Err(wrong("sensor_msgs/msg/PointCloud2 (cdr)"));
                }
                let cloud = PointCloud2::from_cdr(&m.data).map_err(|e: CdrError| bad(e.to_string()))?;
                let map = match field_maps.entry(m.channel.id) {
                    std::collections::btree_map::Entry::Occupied(e) => e.into_mut(),
                    std::collections::btree_map::Entry::Vacant(e) => {
                        e.insert(FieldMap::new(&cloud).map_err(|e| bad(e.to_string()))?)
                    }
                };
                let (mut points, nonfinite): (Vec<RadarPoint>, u64) =
                    map.points(&cloud).map_err(|e| bad(e.to_string()))?;
                let excess = points.len().saturating_sub(MAX_POINTS) as u64;
                points.truncate(MAX_POINTS);
                let mount = match mounts.get(&robot) {
                    Some(m) => *m,
                    None => {
                        let frame = cloud.header.frame_id.clone();
                        let t = static_tf.get(&frame).ok_or(ImportError::NoMount { robot, frame })?;
                        let mount = mount_of(robot, t)?;
                        mounts.insert(robot, mount);
                        mount
                    }
                };
                let stamp = cloud.header.stamp.to_ns();
                let header = wire::run_header(robot, run_id, seq, stamp);
                let frame = wire::radar_frame(header, Some(mount), stats.radar_frames as u32, &points, options.codec)
                    .map_err(|e| bad(e.to_string()))?;
                stats.radar_frames += 1;
                stats.points += points.len() as u64;
                stats.nonfinite_points += nonfinite;
                stats.excess_points += excess;
                (stamp, wire::encode(&frame))
            } else {
                let (stamp, position, q) = match schema {
                    PoseStamped::TYPE if m.channel.message_encoding == "cdr" => {
                        let p = PoseStamped::from_cdr(&m.data).map_err(|e| bad(e.to_string()))?;
                        (p.header.stamp.to_ns(), p.pose.position, p.pose.orientation)
                    }
                    TransformStamped::TYPE if m.channel.message_encoding == "cdr" => {
                        let t = TransformStamped::from_cdr(&m.data).map_err(|e| bad(e.to_string()))?;
                        (t.header.stamp.to_ns(), t.translation, t.rotation)
                    }
                    _ => return Err(wrong("geometry_msgs/msg/PoseStamped or TransformStamped (cdr)")),
                };
                if position.iter().chain(q.iter()).any(|v| !v.is_finite()) {
                    return Err(bad("a non-finite pose".into()));
                }
                let [x_m, y_m, z_m] = position;
                let [qx, qy, qz, qw] = q;
                let pose = v1::Pose {
                    header: Some(wire::run_header(robot, run_id, seq, stamp)),
                    x_m,
                    y_m,
                    z_m,
                    qw,
                    qx,
                    qy,
                    qz,
                    source: PoseSource::Mocap as i32,
                };
                stats.poses += 1;
                (stamp, wire::encode(&pose))
            };
            let (first, last) = stats.stamps_ns.get_or_insert((stamp_ns, stamp_ns));
            *first = (*first).min(stamp_ns);
            *last = (*last).max(stamp_ns);
            pending.push(Pending { log_ns: m.log_time.min(i64::MAX as u64) as i64, robot, radar, bytes: message });
        }
    }
    for (topic, (robot, _)) in &by_topic {
        if !index.contains_key(*topic) {
            return Err(ImportError::NoTopic { robot: *robot, topic: (*topic).into(), available: available() });
        }
    }
    // the order the server would have received them in
    pending.sort_by_key(|p| p.log_ns);
    let mut recorder = Recorder::open(output)?;
    for p in pending {
        let key = if p.radar { options.keys.radar(p.robot) } else { options.keys.pose(p.robot) };
        recorder.append(&Record { direction: Direction::Received, time_ns: p.log_ns, key, payload: p.bytes })?;
    }
    recorder.sync()?;
    Ok(ImportSummary { robots: out, other_messages })
}

/// The MCAP files of `input`: the file itself, or a rosbag2 directory's `.mcap` files in name
/// order (its splits).
fn mcap_files(input: &Path) -> Result<Vec<(PathBuf, Vec<u8>)>, ImportError> {
    let paths = if input.is_dir() {
        let mut paths: Vec<PathBuf> = std::fs::read_dir(input)
            .map_err(|source| ImportError::Io { path: input.to_owned(), source })?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
            .collect();
        paths.sort();
        if paths.is_empty() {
            return Err(ImportError::Options(format!("{} holds no .mcap file", input.display())));
        }
        paths
    } else {
        vec![input.to_owned()]
    };
    paths
        .into_iter()
        .map(|p| match std::fs::read(&p) {
            Ok(b) if b.starts_with(mcap::MAGIC) => Ok((p, b)),
            Ok(_) => Err(ImportError::NotMcap(p)),
            Err(source) => Err(ImportError::Io { path: p, source }),
        })
        .collect()
}

/// FNV-1a: any stable digest of the input will do for a run id.
fn fnv1a(bytes: &[u8]) -> u32 {
    let mut h: u32 = 0x811c_9dc5;
    for b in bytes {
        h = (h ^ u32::from(*b)).wrapping_mul(0x0100_0193);
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgs::{Header, Pose};
    use cpml_proto::codec::RadarPoint;

    /// An MCAP file with robot 1's clouds and poses (and optionally a /tf_static mount), and
    /// extra raw messages on the cloud topic.
    fn bag(path: &Path, with_mount: bool, extra_cloud: Option<&[u8]>) {
        let mut w = mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(path).unwrap())).unwrap();
        let mut channel = |topic: &str, ty: &str| {
            let schema = w.add_schema(ty, "ros2msg", crate::types::ros2msg_schema(ty).unwrap().as_bytes()).unwrap();
            w.add_channel(schema, topic, "cdr", &Default::default()).unwrap()
        };
        let (cloud, pose, tf) = (
            channel("/r1/points", PointCloud2::TYPE),
            channel("/r1/pose", PoseStamped::TYPE),
            channel("/tf_static", TfMessage::TYPE),
        );
        let mut put = |channel_id, t: u64, data: &[u8]| {
            let header = mcap::records::MessageHeader { channel_id, sequence: 0, log_time: t, publish_time: t };
            w.write_to_known_channel(&header, data).unwrap();
        };
        if with_mount {
            let m = v1::RadarMount { x_m: 0.2, y_m: 0.0, z_m: 0.3, yaw_rad: 0.5 };
            put(tf, 0, &TfMessage { transforms: vec![crate::convert::mount_transform(1, &m, 0)] }.to_cdr());
        }
        let point = RadarPoint { x_m: 1.0, y_m: 0.5, z_m: 0.2, doppler_mps: 0.1, snr_db: 20.0, noise_db: 1.0 };
        for k in 0..3u64 {
            let t = 1_000_000_000 + k * 33_000_000;
            put(cloud, t, &crate::cloud::to_cloud(Header::new(t as i64, "robot1/radar"), &[point; 4]).to_cdr());
            let p = PoseStamped {
                header: Header::new(t as i64, "world"),
                pose: Pose { orientation: [0.0, 0.0, 0.0, 1.0], ..Default::default() },
            };
            put(pose, t + 1, &p.to_cdr());
        }
        if let Some(bytes) = extra_cloud {
            put(cloud, 2_000_000_000, bytes);
        }
        w.finish().unwrap();
    }

    fn options() -> ImportOptions {
        let robot =
            RobotTopics { robot: 1, radar_topic: "/r1/points".into(), pose_topic: "/r1/pose".into(), mount: None };
        ImportOptions { robots: vec![robot], keys: Keys::default(), codec: PointCodec::RawF32 }
    }

    #[test]
    fn a_bag_imports_and_hostile_bags_are_refused_with_where_and_why() {
        let dir = std::env::temp_dir().join(format!("cpml-import-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let (input, output) = (dir.join("in.mcap"), dir.join("out.cpmlrec"));
        bag(&input, true, None);
        let s = import(&input, &output, &options()).unwrap();
        assert_eq!((s.robots[&1].radar_frames, s.robots[&1].poses, s.robots[&1].points), (3, 3, 12));
        let replay = robot_replay(&output);
        assert_eq!(replay.len(), 6);
        let (frame, points) = wire::decode_radar_frame(&replay[0]).unwrap();
        assert_eq!(frame.mount.unwrap().yaw_rad, 0.5);
        assert_eq!(points[0].snr_db, 20.0);
        // the output exists now: never overwritten
        assert!(import(&input, &output, &options()).unwrap_err().to_string().contains("exists"));
        std::fs::remove_file(&output).unwrap();

        // no mount anywhere; then one given
        bag(&input, false, None);
        assert!(matches!(import(&input, &output, &options()), Err(ImportError::NoMount { .. })));
        let mut given = options();
        given.robots[0].mount = Some(v1::RadarMount { x_m: 0.1, y_m: 0.0, z_m: 0.2, yaw_rad: 0.0 });
        import(&input, &output, &given).unwrap();
        std::fs::remove_file(&output).unwrap();

        // a broken cloud is named by topic and number; nothing is written
        bag(&input, true, Some(&[0, 1, 0, 0, 9]));
        let e = import(&input, &output, &options()).unwrap_err().to_string();
        assert!(e.contains("message 3 on /r1/points"), "{e}");
        assert!(!output.exists());
        // topics swapped: the types are wrong
        let mut swapped = options();
        swapped.robots[0].radar_topic = "/r1/pose".into();
        swapped.robots[0].pose_topic = "/r1/points".into();
        assert!(matches!(import(&input, &output, &swapped), Err(ImportError::WrongType { .. })));

        // every truncation of the file is an error or a shorter import, never a panic
        bag(&input, true, None);
        let full = std::fs::read(&input).unwrap();
        for cut in (0..full.len()).step_by(7) {
            std::fs::write(&input, &full[..cut]).unwrap();
            if import(&input, &output, &options()).is_ok() {
                std::fs::remove_file(&output).unwrap();
            }
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_mount_survives_export_and_import_bit_for_bit() {
        for yaw_rad in [0.0, 0.5, -1.5707964, std::f32::consts::PI, -std::f32::consts::PI, 3.0, -3.1] {
            let m = v1::RadarMount { x_m: 0.215, y_m: -0.03, z_m: 0.31, yaw_rad };
            assert_eq!(mount_of(1, &crate::convert::mount_transform(1, &m, 0)).unwrap(), m, "yaw {yaw_rad}");
        }
        let mut tilted = crate::convert::mount_transform(1, &v1::RadarMount::default(), 0);
        tilted.rotation = [0.0087, 0.0, 0.0, 0.99996]; // 1° of roll
        assert!(matches!(mount_of(1, &tilted), Err(ImportError::TiltedMount { .. })));
    }

    fn robot_replay(path: &Path) -> Vec<Vec<u8>> {
        cpml_recording::RecordingReader::open(path).unwrap().map(|r| r.unwrap().payload).collect()
    }
}
