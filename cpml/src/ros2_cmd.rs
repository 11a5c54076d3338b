//! `cpml export` and `cpml import`: recordings to and from MCAP in the ROS 2 profile
//! (docs/ros2.md).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};

use cpml_proto::keys::Keys;
use cpml_proto::v1::{PointCodec, RadarMount};
use cpml_ros2::export::{export, Compression, ExportOptions};
use cpml_ros2::import::{import, ImportOptions, RobotTopics};

/// Arguments of `cpml export`.
#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// The recording (`fusion-server --record FILE`).
    recording: PathBuf,
    /// The MCAP file to write.
    #[arg(long, value_name = "OUT")]
    mcap: PathBuf,
    /// Leave out the native protobuf messages (only ROS 2 types).
    #[arg(long)]
    ros_only: bool,
    /// Seconds between `/map` occupancy grids (0: none).
    #[arg(long, default_value_t = 1.0)]
    grid_interval_s: f64,
    /// Chunk compression: zstd, lz4 or none.
    #[arg(long, default_value = "zstd", value_parser = ["zstd", "lz4", "none"])]
    compression: String,
    /// Key prefix the recording was made under.
    #[arg(long, default_value = "cpml", env = "CPML_KEY_PREFIX")]
    key_prefix: String,
}

pub fn run_export(args: ExportArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.grid_interval_s.is_finite() && args.grid_interval_s >= 0.0,
        "--grid-interval-s must be 0 or more seconds"
    );
    let options = ExportOptions {
        keys: Keys::new(&args.key_prefix)?,
        grid_interval_ns: (args.grid_interval_s * 1e9) as i64,
        native: !args.ros_only,
        compression: match args.compression.as_str() {
            "zstd" => Some(Compression::Zstd),
            "lz4" => Some(Compression::Lz4),
            _ => None,
        },
    };
    let total = std::fs::metadata(&args.recording).with_context(|| format!("{}", args.recording.display()))?.len();
    let bar = ProgressBar::new(total).with_style(
        ProgressStyle::with_template("{msg} {bar:40} {bytes}/{total_bytes} ({eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_message("exporting");
    let started = Instant::now();
    let summary = export(&args.recording, &args.mcap, &options, |b| bar.set_position(b))?;
    bar.finish_and_clear();
    println!(
        "wrote {} ({} bytes) from {} records in {:.2} s",
        args.mcap.display(),
        summary.bytes,
        summary.records,
        started.elapsed().as_secs_f64()
    );
    for (topic, n) in &summary.messages {
        println!("  {topic:<32} {n:>8}");
    }
    if !summary.skipped.is_empty() || summary.undecodable > 0 {
        let skipped: u64 = summary.skipped.values().sum();
        println!("left out: {skipped} records with no ROS 2 form, {} that did not decode", summary.undecodable);
    }
    Ok(())
}

/// Arguments of `cpml import`.
#[derive(Debug, clap::Args)]
pub struct ImportArgs {
    /// The MCAP file (a rosbag2 MCAP bag, or `cpml export`'s output).
    mcap: PathBuf,
    /// The recording to write (replay it with `robot-agent --replay FILE --id N`).
    #[arg(long, value_name = "FILE")]
    out: PathBuf,
    /// A robot: `ID=RADAR_TOPIC,POSE_TOPIC` (repeat per robot), e.g.
    /// `1=/robot1/radar/points,/robot1/pose`.
    #[arg(long = "robot", value_name = "ID=RADAR,POSE", required = true, value_parser = parse_robot)]
    robots: Vec<RobotTopics>,
    /// The radars' mount when the bag has no `/tf_static` for the clouds' frame:
    /// `X,Y,Z,YAW` (metres, radians), for every robot without one.
    #[arg(long, value_name = "X,Y,Z,YAW", value_parser = parse_mount)]
    mount: Option<RadarMount>,
    /// Key prefix of the recording.
    #[arg(long, default_value = "cpml", env = "CPML_KEY_PREFIX")]
    key_prefix: String,
}

fn parse_robot(s: &str) -> Result<RobotTopics, String> {
    let usage = || format!("{s:?}: expected ID=RADAR_TOPIC,POSE_TOPIC (e.g. 1=/robot1/radar/points,/robot1/pose)");
    let (id, topics) = s.split_once('=').ok_or_else(usage)?;
    let robot: u32 = id.trim().parse().map_err(|_| usage())?;
    if robot == 0 {
        return Err(format!("{s:?}: robot id 0 is reserved for the server"));
    }
    let (radar, pose) = topics.split_once(',').ok_or_else(usage)?;
    if radar.is_empty() || pose.is_empty() {
        return Err(usage());
    }
    Ok(RobotTopics { robot, radar_topic: radar.into(), pose_topic: pose.into(), mount: None })
}

fn parse_mount(s: &str) -> Result<RadarMount, String> {
    let v: Vec<f32> =
        s.split(',').map(|x| x.trim().parse::<f32>()).collect::<Result<_, _>>().map_err(|e| format!("{s:?}: {e}"))?;
    match v[..] {
        [x_m, y_m, z_m, yaw_rad] if v.iter().all(|x| x.is_finite()) => Ok(RadarMount { x_m, y_m, z_m, yaw_rad }),
        _ => Err(format!("{s:?}: expected four finite numbers X,Y,Z,YAW")),
    }
}

pub fn run_import(args: ImportArgs) -> anyhow::Result<()> {
    let robots = args.robots.into_iter().map(|r| RobotTopics { mount: r.mount.or(args.mount), ..r }).collect();
    let options = ImportOptions { robots, keys: Keys::new(&args.key_prefix)?, codec: PointCodec::RawF32 };
    let started = Instant::now();
    let summary = import(&args.mcap, &args.out, &options)?;
    println!("wrote {} in {:.2} s", args.out.display(), started.elapsed().as_secs_f64());
    for (robot, r) in &summary.robots {
        let span = r.stamps_ns.map_or(0.0, |(a, b)| (b - a) as f64 / 1e9);
        println!(
            "  robot {robot}: {} radar frames ({} points), {} poses over {span:.1} s",
            r.radar_frames, r.points, r.poses
        );
        if r.nonfinite_points + r.excess_points > 0 {
            println!(
                "    left out {} points with a non-finite coordinate and {} beyond {} a frame",
                r.nonfinite_points,
                r.excess_points,
                cpml_proto::MAX_POINTS
            );
        }
    }
    println!("  {} messages on other topics ignored", summary.other_messages);
    Ok(())
}
