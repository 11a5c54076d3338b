//! The demo's summary: what a stopped system did, in the units people read (µs, ms, MiB,
//! shares), as one serialisable value (`cpml demo --json`; fields in README.md).

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::Serialize;

use cpml_endpoint::unix_now_ns;
use cpml_sim::ClockModel;
use cpml_stats::{Confusion, Percentiles};
use fusion_core::labels::Class;
use fusion_server::map_service::MapCounts;
use netem_node::control::NetemStatus;
use robot_agent::config::CodecName;

use crate::system::SystemReport;

/// The demo's occupancy results.
#[derive(Debug, Serialize)]
pub struct OccupancySummary {
    /// The model's name.
    pub model: String,
    /// Occupancy frames the server published.
    pub frames_published: u64,
    /// Occupancy frames the observer's subscriber received.
    pub frames_seen_over_zenoh: u64,
    /// Cycles the model failed on.
    pub inference_failures: u64,
    /// Cycles the model was too busy to take.
    pub inference_dropped: u64,
    /// Against the labeller's geometric ground truth, every current-frame voxel.
    pub online: Confusion,
    /// Precision of `online`.
    pub precision: f64,
    /// Recall of `online`.
    pub recall: f64,
    /// F1 of `online`.
    pub f1: f64,
}

/// Percentiles in microseconds, over the whole run.
#[derive(Debug, Serialize)]
pub struct LatencyUs {
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest.
    pub max: f64,
    /// Samples.
    pub count: u64,
}

impl LatencyUs {
    fn of(p: &Percentiles) -> Self {
        let us = |ns: u64| ns as f64 / 1e3;
        LatencyUs { p50: us(p.p50_ns), p99: us(p.p99_ns), max: us(p.max_ns), count: p.count }
    }
}

/// One robot's line of the summary.
#[derive(Debug, Serialize)]
pub struct RobotSummary {
    /// Robot id.
    pub id: u32,
    /// Radar frames published.
    pub radar_sent: u64,
    /// Poses published.
    pub pose_sent: u64,
    /// Mean points per radar frame.
    pub points_per_frame: f64,
    /// Mean encoded bytes per radar frame.
    pub bytes_per_frame: f64,
    /// Latest a message went out after its capture time, ms.
    pub max_publish_lateness_ms: f64,
    /// The robot clock's simulated offset, ms.
    pub clock_offset_ms: f64,
    /// Its simulated drift, ppm.
    pub clock_drift_ppm: f64,
    /// The server's offset estimate minus the truth at the end, µs.
    pub clock_estimate_error_us: Option<f64>,
    /// Occupancy frames that came back to the robot (downlink).
    pub occupancy_received: u64,
    /// Sensor capture (newest contributing frame, any robot) → occupancy received here.
    pub downlink_latency_us: LatencyUs,
    /// Occupied voxels within the robot's downlink radius, per frame received.
    pub nearby_occupied_per_frame: f64,
    /// At its radar instants: the share of the occupied voxels it held nearby that were
    /// occupied at that instant (ground truth, other robots where they were then).
    pub held_precision_now: Option<f64>,
    /// The same against the truth at the held picture's capture (the model's part).
    pub held_precision_at_capture: Option<f64>,
    /// Age of the held picture at its radar instants, µs.
    pub held_age_us: LatencyUs,
}

/// What the demo ran, for the summary's header.
#[derive(Debug, Clone, Serialize)]
pub struct DemoRun {
    /// How long the agents ran, s.
    pub seconds: f64,
    /// Layout.
    pub layout: String,
    /// Scenario.
    pub scenario: String,
    /// Session seed.
    pub seed: u64,
    /// Point codec.
    pub codec: CodecName,
    /// Where other programs could join.
    pub listen: Vec<String>,
    /// How fast the wall clock ran against the monotonic clock while the agents ran, ppm
    /// (beyond 100 the latency figures drift by that rate: an NTP or chrony slew).
    pub clock_slew_ppm: f64,
}

/// The demo summary (also written by `--json`).
#[derive(Debug, Serialize)]
pub struct DemoSummary {
    /// What ran.
    #[serde(flatten)]
    pub run: DemoRun,
    /// Each robot.
    pub robots: Vec<RobotSummary>,
    /// Radar frames the agents published.
    pub radar_sent: u64,
    /// Radar frames the server accepted.
    pub radar_received: u64,
    /// Frames fused with another robot's.
    pub paired_frames: u64,
    /// Cycles with one robot's frame.
    pub single_robot_cycles: u64,
    /// Share of the cycles' sets that held a frame of every live robot.
    pub complete_set_share: f64,
    /// Robots per set over robots live, averaged over the sets.
    pub set_completeness: f64,
    /// Frames that arrived after their set was emitted.
    pub late_frames: u64,
    /// Cycles without a pose in span.
    pub out_of_span: u64,
    /// Fusion cycles.
    pub cycles: u64,
    /// Graph summaries the observer's subscriber received.
    pub graph_summaries_seen_over_zenoh: u64,
    /// The occupancy model's results (none without a model).
    pub occupancy: Option<OccupancySummary>,
    /// The occupancy map's counters.
    pub map: MapCounts,
    /// Rejected inputs by kind.
    pub rejected: BTreeMap<String, u64>,
    /// Latencies by stage, over the whole run.
    pub latency_us: BTreeMap<String, LatencyUs>,
    /// Points removed by each filter (and self-detections).
    pub points_removed: BTreeMap<String, u64>,
    /// Kept points by class.
    pub class_share: BTreeMap<String, f64>,
    /// Current-frame graph nodes per cycle: p50, p95, max.
    pub graph_nodes_p50_p95_max: [u32; 3],
    /// The links at the end.
    pub links: Vec<NetemStatus>,
    /// Resident memory 2 s into the run, MiB.
    pub rss_mib_after_2s: Option<f64>,
    /// Resident memory halfway through the run, MiB (after the warm-up: the map has seen
    /// the robots' paths, the allocator its working set).
    pub rss_mib_at_half: Option<f64>,
    /// Resident memory at the end, MiB.
    pub rss_mib_at_end: Option<f64>,
    /// The fused frame drawn, if any.
    pub png: Option<PathBuf>,
}

/// The process's resident memory, MiB (Linux: `VmRSS` of `/proc/self/status`).
pub fn resident_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

/// The summary of a stopped demo system; `clocks` are the robots' simulated clocks,
/// `rss_mib` the resident memory 2 s in, halfway and at the end.
pub fn summarise(
    run: DemoRun,
    clocks: &BTreeMap<u32, ClockModel>,
    report: &SystemReport,
    rss_mib: [Option<f64>; 3],
    png: Option<PathBuf>,
) -> DemoSummary {
    let now = unix_now_ns();
    let server = &report.server;
    let robots = report
        .agents
        .iter()
        .map(|r| {
            let clock = clocks.get(&r.robot_id).copied().unwrap_or_default();
            let frames = r.radar_frames.max(1) as f64;
            RobotSummary {
                id: r.robot_id,
                radar_sent: r.radar_frames,
                pose_sent: r.poses,
                points_per_frame: r.radar_points as f64 / frames,
                bytes_per_frame: r.radar_bytes as f64 / frames,
                max_publish_lateness_ms: r.max_lateness.as_secs_f64() * 1e3,
                clock_offset_ms: clock.offset_ns as f64 / 1e6,
                clock_drift_ppm: clock.drift_ppm,
                clock_estimate_error_us: server
                    .clocks
                    .get(&r.robot_id)
                    .map(|(offset, _, _)| (offset - (clock.local_ns(now) - now) as f64) / 1e3),
                occupancy_received: r.downlink.frames,
                downlink_latency_us: LatencyUs::of(&r.downlink.latency),
                nearby_occupied_per_frame: r.downlink.nearby_occupied as f64 / r.downlink.frames.max(1) as f64,
                held_precision_now: r.downlink.neighbourhood.precision_now(),
                held_precision_at_capture: r.downlink.neighbourhood.precision_at_capture(),
                held_age_us: LatencyUs::of(&r.downlink.neighbourhood.age),
            }
        })
        .collect();
    let c = &server.counters;
    let kept: u64 = c.class_points.iter().sum();
    let mut nodes = server.nodes.clone();
    nodes.sort_unstable();
    let at = |q| cpml_stats::quantile(&nodes, q).unwrap_or(0);
    let mut points_removed: BTreeMap<String, u64> =
        c.filter_removed.iter().map(|(k, v)| ((*k).to_owned(), *v)).collect();
    points_removed.insert("self_detection".into(), c.self_detections);
    let observed = report.observed.counts;
    DemoSummary {
        run,
        robots,
        radar_sent: report.agents.iter().map(|a| a.radar_frames).sum(),
        radar_received: c.radar_frames,
        paired_frames: server.pairing.paired_frames,
        single_robot_cycles: server.pairing.single_sets,
        complete_set_share: server.pairing.complete_sets as f64 / server.pairing.cycle_sets.max(1) as f64,
        set_completeness: server.pairing.set_members as f64 / server.pairing.set_live.max(1) as f64,
        late_frames: server.pairing.late,
        out_of_span: c.out_of_span,
        cycles: c.cycles,
        graph_summaries_seen_over_zenoh: observed.graph_summaries,
        occupancy: server.model.as_ref().map(|model| OccupancySummary {
            model: model.clone(),
            frames_published: server.occupancy_published,
            frames_seen_over_zenoh: observed.occupancy_frames,
            inference_failures: server.inference_failures,
            inference_dropped: server.inference_dropped,
            online: server.online,
            precision: server.online.precision(),
            recall: server.online.recall(),
            f1: server.online.f1(),
        }),
        map: server.map,
        rejected: c.rejected.iter().map(|(k, v)| ((*k).to_owned(), *v)).collect(),
        latency_us: server.latency.iter().map(|(k, p)| ((*k).to_owned(), LatencyUs::of(p))).collect(),
        points_removed,
        class_share: Class::ALL
            .iter()
            .map(|cl| (cl.name().to_owned(), c.class_points[*cl as usize] as f64 / kept.max(1) as f64))
            .collect(),
        graph_nodes_p50_p95_max: [at(0.5), at(0.95), at(1.0)],
        links: report.links.clone(),
        rss_mib_after_2s: rss_mib[0],
        rss_mib_at_half: rss_mib[1],
        rss_mib_at_end: rss_mib[2],
        png,
    }
}
