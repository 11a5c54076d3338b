//! The messages the server builds from its state: a cycle's `GraphSummary`, the answer to a
//! stats query, and the stage timer that fills the latency figures.

use std::sync::atomic::Ordering;

use cpml_endpoint::unix_now_ns;
use cpml_proto::v1;
use cpml_proto::wire;
use fusion_core::server::{Cycle, FusionServer, Stage, Stopwatch};

use crate::map_service::MapCounts;
use crate::occupancy::{latency_breakdown, source_frames, FrameTiming};
use crate::shared::{record, Intake, Latencies, INPUT_KINDS};
use crate::worker::OccupancyCounts;

/// Times the core's stages with the real clock.
pub(crate) struct StageTimer<'a> {
    pub(crate) last: std::time::Instant,
    /// The cycle's wall-clock time, stamped on every stage's sample (one clock read a cycle).
    pub(crate) at_ns: i64,
    pub(crate) latency: &'a mut Latencies,
    pub(crate) total_ns: i64,
}

impl Stopwatch for StageTimer<'_> {
    fn lap(&mut self, stage: Stage) {
        let now = std::time::Instant::now();
        let ns = (now - self.last).as_nanos() as i64;
        self.last = now;
        self.total_ns += ns;
        let name = match stage {
            Stage::Transform => "transform",
            Stage::Filters => "filters",
            Stage::Labels => "labels",
            Stage::Graph => "graph",
        };
        record(self.latency, name, self.at_ns, ns);
    }
}

/// The `GraphSummary` of a cycle.
pub(crate) fn summary_message(cycle: &Cycle, preprocessing_ns: i64) -> v1::GraphSummary {
    let mut class_points = vec![0u32; 5];
    for c in &cycle.labels {
        class_points[*c as usize] += 1;
    }
    let published_ns = unix_now_ns();
    let timing = FrameTiming { preprocessing_ns, inference_ns: 0, published_ns };
    v1::GraphSummary {
        header: Some(wire::header(0, cycle.index, published_ns)),
        fusion_cycle: cycle.index,
        sources: source_frames(cycle),
        single_robot: cycle.single_robot,
        nodes: cycle.graph.nodes() as u32,
        current_nodes: cycle.graph.current_nodes as u32,
        edges: cycle.graph.edges() as u64,
        features: cycle.graph.num_features as u32,
        points: cycle.points.len() as u32,
        class_points,
        latency: Some(latency_breakdown(cycle, &timing)),
    }
}

/// The answer to a stats query: counters, rejections, the live latency window, clocks.
pub(crate) fn stats_message(
    core: &FusionServer,
    latency: &Latencies,
    occupancy: &OccupancyCounts,
    map: &MapCounts,
    recording: Option<&cpml_recording::RecordingCounts>,
    started: i64,
    intake: &Intake,
) -> v1::ServerStats {
    let c = core.counters();
    let p = core.pairing();
    let mut counters: std::collections::HashMap<String, u64> = [
        ("radar_frames", c.radar_frames),
        ("poses", c.poses),
        ("clock_exchanges", c.clock_exchanges),
        ("clock_steps", c.clock_steps),
        ("restarts", c.restarts),
        ("cycles", c.cycles),
        ("paired_sets", p.paired_sets),
        ("paired_frames", p.paired_frames),
        ("single_sets", p.single_sets),
        ("late", p.late),
        ("stale", p.stale),
        ("pairing_duplicates", p.duplicates),
        ("superseded", p.superseded),
        ("cycle_sets", p.cycle_sets),
        ("complete_sets", p.complete_sets),
        ("set_members", p.set_members),
        ("set_live", p.set_live),
        ("dropped_unpaired", p.dropped),
        ("out_of_span", c.out_of_span),
        ("outside_regions", c.outside_regions),
        ("self_detections", c.self_detections),
        ("overload", intake.overload_total()),
        ("alive_ignored", intake.alive_ignored.load(Ordering::Relaxed)),
        ("occupancy_frames", occupancy.published),
        ("occupancy_empty", occupancy.empty),
        ("inference_failures", occupancy.failures),
        ("inference_dropped", occupancy.dropped),
        ("online_tp", occupancy.online.tp),
        ("online_fp", occupancy.online.fp),
        ("online_fn", occupancy.online.fn_),
        ("online_tn", occupancy.online.tn),
        ("map_frames", map.frames),
        ("map_rejected_frames", map.rejected_frames),
        ("map_voxels", map.voxels),
        ("map_refused_voxels", map.refused_voxels),
        ("map_queries", map.queries),
        ("map_query_errors", map.query_errors),
        ("map_dropped", map.dropped),
        ("map_restored_voxels", map.restored_voxels),
        ("map_snapshots", map.snapshots),
        ("map_snapshot_failures", map.snapshot_failures),
        ("map_snapshot_refused", map.snapshot_refused),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_owned(), v))
    .collect();
    if let Some(r) = recording {
        for (name, n) in
            [("recording_written", &r.written), ("recording_dropped", &r.dropped), ("recording_failed", &r.failed)]
        {
            counters.insert(name.to_owned(), n.load(Ordering::Relaxed));
        }
    }
    for (input, n) in INPUT_KINDS.iter().zip(&intake.overload) {
        counters.insert(format!("overload_{input}"), n.load(Ordering::Relaxed));
    }
    for (stream, gaps) in &c.seq_gaps {
        counters.insert(format!("seq_gaps_{stream}"), *gaps);
    }
    for (filter, n) in &c.filter_removed {
        counters.insert(format!("removed_{filter}"), *n);
    }
    for (class, n) in fusion_core::labels::Class::ALL.iter().zip(c.class_points) {
        counters.insert(format!("points_{}", class.name()), n);
    }
    let now = unix_now_ns();
    v1::ServerStats {
        header: Some(wire::header(0, 0, now)),
        uptime_ns: (now - started).max(0) as u64,
        counters,
        rejected: intake.rejected(&c.rejected).into_iter().map(|(k, v)| (k.to_owned(), v)).collect(),
        latency: latency
            .iter()
            .map(|(stage, s)| {
                let p = s.window(now);
                v1::LatencySummary {
                    stage: (*stage).to_owned(),
                    count: p.count,
                    p50_ns: p.p50_ns,
                    p90_ns: p.p90_ns,
                    p99_ns: p.p99_ns,
                    p999_ns: p.p999_ns,
                    max_ns: p.max_ns,
                }
            })
            .collect(),
        clocks: core
            .robots()
            .iter()
            .filter_map(|&r| {
                core.clock_estimate(r).map(|e| v1::ClockStatus {
                    robot_id: r,
                    offset_ns: e.offset_at(now),
                    drift_ppm: e.drift_ppm,
                    residual_ns: e.residual_ns,
                    min_rtt_ns: e.min_rtt_ns,
                    samples: e.samples as u32,
                })
            })
            .collect(),
        regions: core.owned_regions().unwrap_or_default(),
    }
}
