//! The fusion server as a state machine: decoded, validated messages in; fusion cycles out.
//!
//! Inputs are `handle_*(now, …)` with the server's own clock reading `now` (ns); outputs are
//! [`FusionServer::poll_cycle`] and [`FusionServer::poll_timeout`]. It never reads a clock and
//! never does I/O, so the Zenoh shell, the offline dataset builder and virtual-time tests drive
//! the same code. Every rejected input is counted by kind and changes no state.
//!
//! **Robot lifecycle.** Every robot message names its run (`Header.run_id`, drawn at each
//! start). The server accepts a run once the robot's clock queryable answers under it: then a
//! restarted robot's new run replaces the old one at once — its sequence numbers, clock
//! estimate and poses start over, and messages of the old run are `stale_run` from then on —
//! while a message claiming a run nobody answered for is only held, never trusted. Messages
//! wait (bounded) until their run has a clock estimate. A clock step shows in the exchanges
//! ([`crate::clock_sync`]); the robot's timestamp marks restart with the new estimate. A
//! message stamped more than `future_tolerance_ns` ahead of the server's present is
//! `future_timestamp` and moves no mark.

use std::collections::{BTreeMap, BTreeSet, VecDeque};

use nalgebra::{Isometry3, Point3};
use serde::Serialize;

use cpml_proto::codec::RadarPoint;
use cpml_proto::wire::{self, WireError};
use cpml_world::{Layout, RobotSpec};

use crate::clock_sync::{ClockEstimate, ClockSync, ClockSyncConfig, Exchange, ExchangeOutcome};
use crate::filters::{thesis_filters, Filter, FilterChain};
use crate::graph::{Graph, GraphBuilder, GraphConfig, LabelledPoint};
use crate::labels::{Class, Labeller, LabellerConfig, PointLabel};
use crate::pairing::{FusionSet, Pairer, PairingConfig, PairingStats};
use crate::point::FusedPoint;
use crate::pose_history::{PoseHistory, PoseLookup};
use crate::region::Ownership;
use crate::transform::{self, AxisMap};

/// Everything the server needs to know.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// Robots the server accepts; others are rejected as `unknown_robot`.
    pub robots: Vec<u32>,
    /// The layout (labelling, arena origin).
    pub layout: Layout,
    /// Robot geometry (labelling; mount when a frame carries none).
    pub robot: RobotSpec,
    /// Pairing.
    pub pairing: PairingConfig,
    /// Filters in order.
    pub filters: Vec<Filter>,
    /// Labeller margins.
    pub labeller: LabellerConfig,
    /// Graph settings.
    pub graph: GraphConfig,
    /// Poses kept per robot.
    pub pose_history: usize,
    /// Pose lookup (exact or grid).
    pub pose_lookup: PoseLookup,
    /// Per-robot axis maps of the pose source.
    pub axis_maps: BTreeMap<u32, AxisMap>,
    /// Clock estimation.
    pub clock_sync: ClockSyncConfig,
    /// How far ahead of the server's present a message's (mapped) timestamp may be, ns.
    pub future_tolerance_ns: i64,
    /// The regions this server owns at the start, out of the hall's plan (None: the whole
    /// arena, one server).
    pub regions: Option<Ownership>,
}

impl ServerConfig {
    /// Thesis defaults for `robots` on `layout`.
    pub fn new(layout: Layout, robots: Vec<u32>) -> Self {
        let a = layout.arena;
        ServerConfig {
            robots,
            layout,
            robot: RobotSpec::default(),
            pairing: PairingConfig::default(),
            filters: thesis_filters(),
            labeller: LabellerConfig::default(),
            graph: GraphConfig { origin_xy_m: Some([a.x_min_m, a.y_min_m]), ..GraphConfig::default() },
            pose_history: 2000,
            pose_lookup: PoseLookup::Exact,
            axis_maps: BTreeMap::new(),
            clock_sync: ClockSyncConfig::default(),
            future_tolerance_ns: 100_000_000,
            regions: None,
        }
    }
}

/// Why an input was rejected. [`Rejection::kind`] names the counter.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Rejection {
    /// Not a valid message.
    #[error(transparent)]
    Wire(#[from] WireError),
    /// A robot the server does not serve.
    #[error("robot {0} is not served here")]
    UnknownRobot(u32),
    /// The key names no robot (its id part is not a robot id written canonically).
    #[error("the key names no robot")]
    BadKey,
    /// The header's robot id differs from the key's.
    #[error("header says robot {header} but the key says robot {key}")]
    KeyMismatch {
        /// From the header.
        header: u32,
        /// From the key.
        key: u32,
    },
    /// A sequence number this stream already sent.
    #[error("duplicate sequence number {0}")]
    DuplicateSeq(u64),
    /// A timestamp not after the stream's previous one.
    #[error("timestamp {now_ns} ns is not after the previous {prev_ns} ns")]
    TimestampBackwards {
        /// This message's.
        now_ns: i64,
        /// The previous message's.
        prev_ns: i64,
    },
    /// No clock estimate for the robot yet, so its timestamps cannot be mapped.
    #[error("robot {0}'s clock is not synchronised yet")]
    Unsynchronised(u32),
    /// A run of the robot that a newer run has replaced.
    #[error("run {run_id:#x} of robot {robot} has ended")]
    StaleRun {
        /// The robot.
        robot: u32,
        /// The message's run.
        run_id: u64,
    },
    /// Stamped further ahead of the server's present than the tolerance allows.
    #[error("timestamp is {ahead_ns} ns ahead of the server's present")]
    FutureTimestamp {
        /// How far ahead, ns.
        ahead_ns: i64,
    },
}

impl Rejection {
    /// Counter name.
    pub fn kind(&self) -> &'static str {
        match self {
            Rejection::Wire(e) => e.kind(),
            Rejection::UnknownRobot(_) => "unknown_robot",
            Rejection::BadKey => "bad_key",
            Rejection::KeyMismatch { .. } => "key_mismatch",
            Rejection::DuplicateSeq(_) => "duplicate_seq",
            Rejection::TimestampBackwards { .. } => "timestamp_backwards",
            Rejection::Unsynchronised(_) => "unsynchronised",
            Rejection::StaleRun { .. } => "stale_run",
            Rejection::FutureTimestamp { .. } => "future_timestamp",
        }
    }
}

/// Pipeline stages timed by a [`Stopwatch`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// Pose lookup and sensor → global.
    Transform,
    /// The filter chain.
    Filters,
    /// Ground-truth labels.
    Labels,
    /// Voxel graph.
    Graph,
}

/// Receives the end of each stage; the shell passes a real clock, tests pass `()`.
pub trait Stopwatch {
    /// `stage` just finished.
    fn lap(&mut self, stage: Stage);
}

impl Stopwatch for () {
    fn lap(&mut self, _: Stage) {}
}

/// A decoded radar frame waiting for its partners.
#[derive(Debug, Clone, PartialEq)]
pub struct PendingFrame {
    /// Sequence number.
    pub seq: u64,
    /// Capture time in the robot's clock.
    pub source_timestamp_ns: i64,
    /// Sensor → body.
    pub mount: Isometry3<f64>,
    /// Points, sensor frame.
    pub points: Vec<RadarPoint>,
}

/// One source frame of a cycle.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CycleSource {
    /// Robot.
    pub robot_id: u32,
    /// Its sequence number.
    pub seq: u64,
    /// Capture time, robot clock.
    pub source_timestamp_ns: i64,
    /// Capture time, server clock.
    pub server_timestamp_ns: i64,
    /// When it arrived, server clock.
    pub received_ns: i64,
    /// Points in the frame.
    pub points: usize,
    /// Fused before, here as context for another robot's fresh frame (fuse at once): its
    /// latency and pairing were counted where it was fresh.
    pub reused: bool,
}

/// What one fusion cycle produced.
#[derive(Debug, Clone, PartialEq)]
pub struct Cycle {
    /// Cycle counter.
    pub index: u64,
    /// Contributing frames (those with a pose).
    pub sources: Vec<CycleSource>,
    /// Only one robot contributed.
    pub single_robot: bool,
    /// The anchor frame arrived late.
    pub late: bool,
    /// From the set's first frame's arrival to its emission, ns.
    pub sync_wait_ns: i64,
    /// Robots live when the set went out (a set is complete when its sources number as many).
    pub live_robots: usize,
    /// Points after filtering, global frame, with their labels.
    pub points: Vec<FusedPoint>,
    /// Class of each kept point.
    pub labels: Vec<Class>,
    /// Points each filter removed, in order.
    pub removed: Vec<(&'static str, usize)>,
    /// Points removed as self-detections.
    pub self_detections: usize,
    /// The voxel graph.
    pub graph: Graph,
    /// Per current-frame node, whether its voxel's centre lies in a region this server owns
    /// (None: the server owns the whole arena). Frames and scores keep only owned voxels.
    pub owned: Option<Vec<bool>>,
    /// The regions owned when the cycle was processed (empty: the whole arena).
    pub regions: Vec<String>,
}

impl Cycle {
    /// Whether current-frame node `i` is answered for by this server.
    pub fn owns_node(&self, i: usize) -> bool {
        self.owned.as_ref().is_none_or(|o| o.get(i).copied().unwrap_or(false))
    }
}

/// Counters, for the stats queryable and reports.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ServerCounters {
    /// Radar frames accepted.
    pub radar_frames: u64,
    /// Poses accepted.
    pub poses: u64,
    /// Clock-sync exchanges used.
    pub clock_exchanges: u64,
    /// Clock steps recognised (all robots).
    pub clock_steps: u64,
    /// Robots that came back under a new run (restarts).
    pub restarts: u64,
    /// Rejected inputs by kind.
    pub rejected: BTreeMap<&'static str, u64>,
    /// Sequence numbers skipped (messages lost upstream), by stream.
    pub seq_gaps: BTreeMap<&'static str, u64>,
    /// Frames without a pose at their time (not fused).
    pub out_of_span: u64,
    /// Frames not fused because their robot was outside this server's regions and margin.
    pub outside_regions: u64,
    /// Fusion cycles produced.
    pub cycles: u64,
    /// Points removed per filter.
    pub filter_removed: BTreeMap<&'static str, u64>,
    /// Points removed as self-detections.
    pub self_detections: u64,
    /// Kept points per class id.
    pub class_points: [u64; 5],
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum StreamKind {
    Radar,
    Pose,
}

/// Messages kept per robot while its clock is not yet estimated (≈ 1 s of radar and poses).
const UNSYNCED_CAPACITY: usize = 256;

/// Longest a message waits for its run's clock estimate, ns.
const HOLD_NS: i64 = 2_000_000_000;

/// Ended runs remembered per robot, to recognise their messages as stale.
const RETIRED_RUNS: usize = 16;

/// A message held until its run's clock is known.
#[derive(Debug, Clone)]
struct Held {
    arrived_ns: i64,
    key_robot: u32,
    kind: StreamKind,
    run_id: u64,
    bytes: Vec<u8>,
}

#[derive(Debug, Default, Clone, Copy)]
struct StreamState {
    last_seq: Option<u64>,
    last_stamp_ns: Option<i64>,
}

/// What the server knows of one robot, all of it under the robot's current run.
#[derive(Debug)]
struct RobotState {
    /// The run the robot's clock queryable last answered under.
    run_id: Option<u64>,
    /// Runs it answered under before, oldest first.
    retired: VecDeque<u64>,
    clock: ClockSync,
    poses: PoseHistory,
    /// Radar and pose streams, indexed by [`StreamKind`].
    streams: [StreamState; 2],
    /// Messages waiting for their run's clock estimate (≤ [`UNSYNCED_CAPACITY`]).
    held: VecDeque<Held>,
}

impl RobotState {
    fn new(config: &ServerConfig) -> Self {
        RobotState {
            run_id: None,
            retired: VecDeque::new(),
            clock: ClockSync::new(config.clock_sync),
            poses: PoseHistory::new(config.pose_history, config.pose_lookup),
            streams: [StreamState::default(); 2],
            held: VecDeque::new(),
        }
    }

    /// Drops the held messages `keep` refuses, counting them as `unconfirmed_run` rejections.
    fn drop_held(&mut self, keep: impl Fn(&Held) -> bool, rejected: &mut BTreeMap<&'static str, u64>) {
        let before = self.held.len();
        self.held.retain(keep);
        let dropped = (before - self.held.len()) as u64;
        if dropped > 0 {
            *rejected.entry("unconfirmed_run").or_default() += dropped;
        }
    }

    /// The clock estimate for messages of `run_id`.
    fn estimate_for(&self, run_id: u64) -> Option<&ClockEstimate> {
        self.clock.estimate().filter(|_| self.run_id == Some(run_id))
    }
}

/// The server state machine.
#[derive(Debug)]
pub struct FusionServer {
    config: ServerConfig,
    robots: BTreeMap<u32, RobotState>,
    pairer: Pairer<PendingFrame>,
    filters: FilterChain,
    labeller: Labeller,
    graphs: GraphBuilder,
    counters: ServerCounters,
    cycles: u64,
    ready: VecDeque<FusionSet<PendingFrame>>,
}

/// A core configuration the server cannot run with.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ServerConfigError {
    /// A filter parameter.
    #[error(transparent)]
    Filter(#[from] crate::filters::FilterError),
    /// Another setting.
    #[error("{field}: {message}")]
    Invalid {
        /// The field (`robots`, `graph.voxel_m`, …).
        field: &'static str,
        /// What is wrong.
        message: String,
    },
}

impl FusionServer {
    /// A server for `config`; fails when a setting is invalid (the error names it).
    pub fn new(config: ServerConfig) -> Result<Self, ServerConfigError> {
        let invalid = |field: &'static str, message: String| ServerConfigError::Invalid { field, message };
        if config.robots.is_empty() {
            return Err(invalid("robots", "at least one robot is needed".into()));
        }
        let filters = FilterChain::new(config.filters.clone())?;
        let labeller = Labeller::new(config.layout.clone(), config.robot, config.labeller);
        let a = config.layout.arena;
        let graph =
            GraphConfig { origin_xy_m: config.graph.origin_xy_m.or(Some([a.x_min_m, a.y_min_m])), ..config.graph };
        if !(graph.voxel_m.is_finite() && graph.voxel_m > 0.0) {
            return Err(invalid("graph.voxel_m", format!("{} must be positive", graph.voxel_m)));
        }
        if graph.max_nodes == 0 {
            return Err(invalid("graph.max_nodes", "must be ≥ 1".into()));
        }
        if !(1..=16).contains(&graph.window) {
            return Err(invalid("graph.window", format!("{} must be in 1..=16", graph.window)));
        }
        let graphs = GraphBuilder::new(graph, config.robots.len());
        let mut pairer = Pairer::new(config.pairing);
        for &r in &config.robots {
            pairer.add_robot(r);
        }
        if config.future_tolerance_ns < 0 {
            return Err(invalid("future_tolerance_ms", "must not be negative".into()));
        }
        Ok(FusionServer {
            robots: config.robots.iter().map(|&r| (r, RobotState::new(&config))).collect(),
            pairer,
            filters,
            labeller,
            graphs,
            counters: ServerCounters::default(),
            cycles: 0,
            ready: VecDeque::new(),
            config,
        })
    }

    /// Counters so far.
    pub fn counters(&self) -> &ServerCounters {
        &self.counters
    }

    /// Pairing counters.
    pub fn pairing(&self) -> PairingStats {
        self.pairer.stats()
    }

    /// The fusion cycles' phase and period (server clock, ns), for the robots to align their
    /// radars to; None before the first frame.
    pub fn cycle_phase(&self) -> Option<(i64, i64)> {
        Some((self.pairer.cycle_phase_ns()?, self.pairer.period_ns()))
    }

    /// The clock estimate of `robot`.
    pub fn clock_estimate(&self, robot: u32) -> Option<&ClockEstimate> {
        self.robots.get(&robot)?.clock.estimate()
    }

    /// The run `robot` is in, once its clock queryable has answered.
    pub fn run_id(&self, robot: u32) -> Option<u64> {
        self.robots.get(&robot)?.run_id
    }

    /// The regions owned now (None: the whole arena).
    pub fn owned_regions(&self) -> Option<Vec<String>> {
        self.config.regions.as_ref().map(Ownership::owned_names)
    }

    /// Owns exactly the regions named (a takeover or a release); returns whether anything
    /// changed. Without a region plan, nothing changes.
    pub fn set_owned_regions(&mut self, names: &[String]) -> bool {
        self.config.regions.as_mut().is_some_and(|o| o.set_owned(names))
    }

    /// Robots served.
    pub fn robots(&self) -> &[u32] {
        &self.config.robots
    }

    /// Features per graph node.
    pub fn num_features(&self) -> usize {
        self.graphs.num_features()
    }

    fn reject(&mut self, r: Rejection) -> Rejection {
        *self.counters.rejected.entry(r.kind()).or_default() += 1;
        r
    }

    /// A completed clock-sync exchange with `robot` (t4 = the server's receive time), answered
    /// under the robot's run `run_id`. An answer under a new run starts the robot over (a
    /// restart); a step in its clock restarts its timestamp marks. Once the run has an
    /// estimate, the messages held for it are processed.
    pub fn handle_clock_exchange(&mut self, robot: u32, run_id: u64, exchange: Exchange) {
        self.expire_held(robot, exchange.t4);
        let config = &self.config;
        let Some(state) = self.robots.get_mut(&robot) else {
            return;
        };
        if state.retired.contains(&run_id) {
            *self.counters.rejected.entry("stale_run").or_default() += 1;
            return;
        }
        if state.run_id != Some(run_id) {
            if let Some(old) = state.run_id {
                if state.retired.len() == RETIRED_RUNS {
                    state.retired.pop_front();
                }
                state.retired.push_back(old);
                self.counters.restarts += 1;
            }
            // what waits for another run can no longer be trusted: only this run has answered
            let (retired, held) = (std::mem::take(&mut state.retired), std::mem::take(&mut state.held));
            *state = RobotState { run_id: Some(run_id), retired, held, ..RobotState::new(config) };
            state.drop_held(|h| h.run_id == run_id, &mut self.counters.rejected);
        }
        match state.clock.handle_exchange(exchange) {
            ExchangeOutcome::Used => self.counters.clock_exchanges += 1,
            ExchangeOutcome::Stepped { .. } => {
                self.counters.clock_exchanges += 2;
                self.counters.clock_steps += 1;
                for stream in &mut state.streams {
                    stream.last_stamp_ns = None;
                }
            }
            ExchangeOutcome::Suspect | ExchangeOutcome::Ignored => {}
        }
        if state.clock.estimate().is_none() {
            return;
        }
        for h in std::mem::take(&mut state.held) {
            // their rejections are counted inside; nothing more to do with them here
            let _ = match h.kind {
                StreamKind::Radar => self.handle_radar(h.arrived_ns, Some(h.key_robot), &h.bytes),
                StreamKind::Pose => self.handle_pose(h.arrived_ns, Some(h.key_robot), &h.bytes),
            };
        }
    }

    /// Forgets (and counts as `unconfirmed_run`) what `robot` holds for longer than the hold
    /// time: a run that has not answered by then never will.
    fn expire_held(&mut self, robot: u32, now_ns: i64) {
        if let Some(state) = self.robots.get_mut(&robot) {
            state.drop_held(|h| now_ns - h.arrived_ns <= HOLD_NS, &mut self.counters.rejected);
        }
    }

    /// Holds a message whose run has no clock estimate yet; counts it when the hold is full.
    fn hold(&mut self, robot: u32, held: Held) -> Result<(), Rejection> {
        self.expire_held(robot, held.arrived_ns);
        let Some(state) = self.robots.get_mut(&robot) else {
            return Err(self.reject(Rejection::UnknownRobot(robot)));
        };
        if state.held.len() >= UNSYNCED_CAPACITY {
            return Err(self.reject(Rejection::Unsynchronised(robot)));
        }
        state.held.push_back(held);
        Ok(())
    }

    /// Checks header, robot, key, run, sequence and timestamp; returns the message's robot,
    /// sequence number, robot-clock stamp and server time. Rejections change no state.
    fn admit(
        &self,
        now_ns: i64,
        key_robot: u32,
        header: Option<&cpml_proto::v1::Header>,
        kind: StreamKind,
    ) -> Result<(u32, u64, i64, i64), Rejection> {
        let h = header.ok_or(Rejection::Wire(WireError::MissingHeader))?;
        let robot = h.robot_id;
        let state = self.robots.get(&robot).ok_or(Rejection::UnknownRobot(robot))?;
        if key_robot != robot {
            return Err(Rejection::KeyMismatch { header: robot, key: key_robot });
        }
        if state.retired.contains(&h.run_id) {
            return Err(Rejection::StaleRun { robot, run_id: h.run_id });
        }
        let clock = state.estimate_for(h.run_id).ok_or(Rejection::Unsynchronised(robot))?;
        let stream = state.streams[kind as usize];
        if stream.last_seq.is_some_and(|s| h.seq <= s) {
            return Err(Rejection::DuplicateSeq(h.seq));
        }
        if let Some(prev) = stream.last_stamp_ns.filter(|p| h.source_timestamp_ns <= *p) {
            return Err(Rejection::TimestampBackwards { now_ns: h.source_timestamp_ns, prev_ns: prev });
        }
        let server_ns = clock.to_server_ns(h.source_timestamp_ns);
        let ahead_ns = server_ns.saturating_sub(now_ns);
        if ahead_ns > self.config.future_tolerance_ns {
            return Err(Rejection::FutureTimestamp { ahead_ns });
        }
        Ok((robot, h.seq, h.source_timestamp_ns, server_ns))
    }

    /// Admits a message or holds it for its run's clock; `Ok(None)` when held.
    fn admit_or_hold(
        &mut self,
        now_ns: i64,
        key_robot: u32,
        header: Option<&cpml_proto::v1::Header>,
        kind: StreamKind,
        bytes: &[u8],
    ) -> Result<Option<(u32, u64, i64, i64)>, Rejection> {
        match self.admit(now_ns, key_robot, header, kind) {
            Ok(a) => Ok(Some(a)),
            Err(Rejection::Unsynchronised(robot)) => {
                let run_id = header.map_or(0, |h| h.run_id);
                let held = Held { arrived_ns: now_ns, key_robot, kind, run_id, bytes: bytes.to_vec() };
                self.hold(robot, held).map(|()| None)
            }
            Err(e) => Err(self.reject(e)),
        }
    }

    fn commit(&mut self, robot: u32, kind: StreamKind, seq: u64, stamp_ns: i64) {
        let Some(s) = self.robots.get_mut(&robot).map(|r| &mut r.streams[kind as usize]) else {
            return;
        };
        if let Some(last) = s.last_seq {
            let gap = seq - last - 1;
            if gap > 0 {
                let name = if kind == StreamKind::Radar { "radar" } else { "pose" };
                *self.counters.seq_gaps.entry(name).or_default() += gap;
            }
        }
        s.last_seq = Some(seq);
        s.last_stamp_ns = Some(stamp_ns);
    }

    /// Checks the robot a message's key names before its bytes are looked at: a key that
    /// names no robot is `bad_key`, one naming a robot not served here `unknown_robot`.
    fn check_key(&mut self, key_robot: Option<u32>) -> Result<u32, Rejection> {
        match key_robot {
            None => Err(self.reject(Rejection::BadKey)),
            Some(robot) if !self.serves(robot) => Err(self.reject(Rejection::UnknownRobot(robot))),
            Some(robot) => Ok(robot),
        }
    }

    /// A pose message that arrived at `now_ns` on a key naming `key_robot` (`None`: a key
    /// whose id part names no robot, rejected as `bad_key`).
    pub fn handle_pose(&mut self, now_ns: i64, key_robot: Option<u32>, bytes: &[u8]) -> Result<(), Rejection> {
        let key_robot = self.check_key(key_robot)?;
        let pose = wire::decode_pose(bytes).map_err(|e| self.reject(e.into()))?;
        let Some((robot, seq, stamp, server_ns)) =
            self.admit_or_hold(now_ns, key_robot, pose.header.as_ref(), StreamKind::Pose, bytes)?
        else {
            return Ok(());
        };
        let mut body = transform::body_pose(pose.x_m, pose.y_m, pose.z_m, pose.qw, pose.qx, pose.qy, pose.qz);
        if let Some(map) = self.config.axis_maps.get(&robot) {
            body = map.apply(&body);
        }
        self.commit(robot, StreamKind::Pose, seq, stamp);
        if let Some(r) = self.robots.get_mut(&robot) {
            r.poses.insert(server_ns, body);
        }
        self.counters.poses += 1;
        Ok(())
    }

    /// A radar frame that arrived at `now_ns` on a key naming `key_robot` (`None`: a key
    /// whose id part names no robot, rejected as `bad_key`).
    pub fn handle_radar(&mut self, now_ns: i64, key_robot: Option<u32>, bytes: &[u8]) -> Result<(), Rejection> {
        let key_robot = self.check_key(key_robot)?;
        let (frame, points) = wire::decode_radar_frame(bytes).map_err(|e| self.reject(e.into()))?;
        let Some((robot, seq, stamp, server_ns)) =
            self.admit_or_hold(now_ns, key_robot, frame.header.as_ref(), StreamKind::Radar, bytes)?
        else {
            return Ok(());
        };
        self.commit(robot, StreamKind::Radar, seq, stamp);
        let mount = match frame.mount {
            Some(m) => cpml_world::RadarMount {
                x_m: m.x_m.into(),
                y_m: m.y_m.into(),
                z_m: m.z_m.into(),
                yaw_rad: m.yaw_rad.into(),
            },
            None => self.config.robot.radar_mount,
        }
        .isometry();
        self.counters.radar_frames += 1;
        self.pairer.handle_frame(
            now_ns,
            robot,
            server_ns,
            PendingFrame { seq, source_timestamp_ns: stamp, mount, points },
        );
        self.collect();
        Ok(())
    }

    /// Lets waiting frames pass their pairing deadline.
    pub fn handle_timeout(&mut self, now_ns: i64) {
        self.pairer.handle_timeout(now_ns);
        self.collect();
    }

    /// Stops waiting for `robot` (its liveliness token vanished).
    pub fn handle_robot_gone(&mut self, now_ns: i64, robot: u32) {
        self.pairer.remove_robot(now_ns, robot);
        self.collect();
    }

    /// A robot (back) in service: partners wait for it again.
    pub fn handle_robot_alive(&mut self, robot: u32) {
        if self.serves(robot) {
            self.pairer.add_robot(robot);
        }
    }

    /// Whether this server's cycle phase is for `robot` to align its radar to: always without
    /// regions; with regions only while the robot's newest pose lies in a region owned here.
    /// Every server of a hall exchanges clocks with every robot, and their cycle grids differ:
    /// a robot told both phases in turn moved each frame onto the other grid, and when the
    /// grids were more than a quarter period apart every move went forward, so it captured at
    /// 20 Hz instead of 30.
    pub fn phase_is_for(&self, robot: u32) -> bool {
        let Some(regions) = &self.config.regions else { return true };
        let Some(state) = self.robots.get(&robot) else { return false };
        let newest = state.poses.span().and_then(|(_, t_ns)| state.poses.pose_at(t_ns).ok());
        newest.is_some_and(|p| regions.owns(p.translation.vector.x, p.translation.vector.y))
    }

    /// Whether `robot` is one this server serves.
    pub fn serves(&self, robot: u32) -> bool {
        self.robots.contains_key(&robot)
    }

    /// When [`FusionServer::handle_timeout`] must be called next.
    pub fn poll_timeout(&self) -> Option<i64> {
        self.pairer.poll_timeout()
    }

    fn collect(&mut self) {
        while let Some(set) = self.pairer.poll_fused() {
            self.ready.push_back(set);
        }
    }

    /// Processes the next ready fusion set into a cycle.
    pub fn poll_cycle(&mut self, watch: &mut impl Stopwatch) -> Option<Cycle> {
        loop {
            let set = self.ready.pop_front()?;
            if let Some(cycle) = self.process(set, watch) {
                return Some(cycle);
            }
        }
    }

    fn slot(&self, robot: u32) -> usize {
        self.config.robots.iter().position(|r| *r == robot).unwrap_or(0)
    }

    fn process(&mut self, set: FusionSet<PendingFrame>, watch: &mut impl Stopwatch) -> Option<Cycle> {
        let mut sources = Vec::new();
        let mut points: Vec<FusedPoint> = Vec::new();
        let mut frame_of_point: Vec<(u32, i64)> = Vec::new();
        // a reused frame is labelled at the fresh frame's time: where the others are *now*
        // decides whether its points are still right
        let fresh_t_ns = set.members.iter().filter(|m| !m.reused).map(|m| m.t_ns).max();
        let mut label_times = BTreeSet::new();
        for m in &set.members {
            let Ok(body) = self.robots.get(&m.robot_id).map_or(Err(()), |r| r.poses.pose_at(m.t_ns).map_err(|_| ()))
            else {
                self.counters.out_of_span += 1;
                continue;
            };
            if let Some(regions) = &self.config.regions {
                let at = body.translation.vector;
                if !regions.fuses_robot_at(at.x, at.y) {
                    self.counters.outside_regions += 1;
                    continue;
                }
            }
            let frame = &m.item;
            let label_t_ns = if m.reused { fresh_t_ns.unwrap_or(m.t_ns) } else { m.t_ns };
            label_times.insert(label_t_ns);
            for p in &frame.points {
                let local = Point3::new(f64::from(p.x_m), f64::from(p.y_m), f64::from(p.z_m));
                let g = transform::to_global(local, &frame.mount, &body);
                points.push(FusedPoint {
                    global: g.cast::<f32>(),
                    robot_id: m.robot_id,
                    azimuth_rad: p.y_m.atan2(p.x_m),
                    snr_db: p.snr_db,
                    doppler_mps: p.doppler_mps,
                });
                frame_of_point.push((m.robot_id, label_t_ns));
            }
            sources.push(CycleSource {
                robot_id: m.robot_id,
                seq: frame.seq,
                source_timestamp_ns: frame.source_timestamp_ns,
                server_timestamp_ns: m.t_ns,
                received_ns: m.arrived_ns,
                points: frame.points.len(),
                reused: m.reused,
            });
        }
        if sources.is_empty() {
            return None;
        }
        watch.lap(Stage::Transform);

        let (kept, removed) = self.filters.select(&points);
        for (name, n) in &removed {
            *self.counters.filter_removed.entry(name).or_default() += *n as u64;
        }
        watch.lap(Stage::Filters);

        // every robot's body at each time a frame's points are labelled at
        let bodies: BTreeMap<i64, Vec<(u32, Isometry3<f64>)>> = label_times
            .into_iter()
            .map(|t| (t, self.robots.iter().filter_map(|(&r, s)| s.poses.pose_at(t).ok().map(|b| (r, b))).collect()))
            .collect();
        let mut out_points = Vec::with_capacity(kept.len());
        let mut labels = Vec::with_capacity(kept.len());
        let mut self_detections = 0;
        for &i in &kept {
            let p = points[i as usize];
            let (robot, t) = frame_of_point[i as usize];
            match self.labeller.label(&p.global.cast::<f64>(), robot, &bodies[&t]) {
                PointLabel::SelfDetection => self_detections += 1,
                PointLabel::Class(c) => {
                    out_points.push(p);
                    labels.push(c);
                    self.counters.class_points[c as usize] += 1;
                }
            }
        }
        self.counters.self_detections += self_detections as u64;
        watch.lap(Stage::Labels);

        let labelled: Vec<LabelledPoint> = out_points
            .iter()
            .zip(&labels)
            .map(|(p, c)| LabelledPoint { global: p.global, robot_slot: self.slot(p.robot_id), class: *c })
            .collect();
        let graph = self.graphs.push_frame(&labelled);
        watch.lap(Stage::Graph);
        let voxel_m = self.config.graph.voxel_m;
        let owned = self.config.regions.as_ref().map(|o| {
            graph.voxel[..graph.current_nodes].iter().map(|[ix, iy, _]| o.owns_voxel(*ix, *iy, voxel_m)).collect()
        });
        let regions = self.owned_regions().unwrap_or_default();

        self.cycles += 1;
        self.counters.cycles += 1;
        Some(Cycle {
            index: self.cycles - 1,
            single_robot: sources.len() == 1,
            sources,
            late: set.late,
            sync_wait_ns: set.sync_wait_ns,
            live_robots: set.live_robots,
            points: out_points,
            labels,
            removed,
            self_detections,
            graph,
            owned,
            regions,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cpml_proto::v1::{PointCodec, Pose};

    fn server() -> FusionServer {
        FusionServer::new(ServerConfig::new(Layout::load("layout1").unwrap(), vec![1, 2])).unwrap()
    }

    fn pose(robot: u32, seq: u64, stamp_ns: i64) -> Vec<u8> {
        run_pose(robot, 0, seq, stamp_ns)
    }

    fn run_pose(robot: u32, run: u64, seq: u64, stamp_ns: i64) -> Vec<u8> {
        let p = Pose { header: Some(wire::run_header(robot, run, seq, stamp_ns)), qw: 1.0, ..Default::default() };
        wire::encode(&p)
    }

    fn radar(robot: u32, seq: u64, stamp_ns: i64) -> Vec<u8> {
        let pts = [RadarPoint { x_m: 3.0, y_m: 0.2, z_m: 0.4, doppler_mps: 0.0, snr_db: 20.0, noise_db: 50.0 }];
        wire::encode(
            &wire::radar_frame(wire::header(robot, seq, stamp_ns), None, 0, &pts, PointCodec::QuantDeltaRice).unwrap(),
        )
    }

    /// An exchange at server time `t_ns` with a robot whose clock reads `offset_ns` ahead.
    fn exchange_at(t_ns: i64, offset_ns: i64) -> Exchange {
        Exchange { t1: t_ns, t2: t_ns + 50_000 + offset_ns, t3: t_ns + 60_000 + offset_ns, t4: t_ns + 110_000 }
    }

    const MS: i64 = 1_000_000;

    /// A one-robot server on layout 1 split at x = 5 m (margin 1 m), owning `owned`.
    fn region_server(owned: &[&str]) -> FusionServer {
        use crate::region::{Region, RegionPlan};
        let layout = Layout::load("layout1").unwrap();
        let plan = RegionPlan::new(
            vec![Region::x_band("west", -100.0, 5.0), Region::x_band("east", 5.0, 100.0)],
            1.0,
            &layout.arena,
        )
        .unwrap();
        let mut config = ServerConfig::new(layout, vec![1]);
        let owned: Vec<String> = owned.iter().map(|s| s.to_string()).collect();
        config.regions = Some(Ownership::new(plan, &owned));
        FusionServer::new(config).unwrap()
    }

    /// Robot 1 standing at the origin sends poses and one radar frame; the cycle, if any.
    fn robot_at_origin(s: &mut FusionServer) -> Option<Cycle> {
        s.handle_clock_exchange(1, 0, exchange_at(0, 0));
        for k in 0..5 {
            s.handle_pose(k * 10 * MS, Some(1), &pose(1, k as u64, k * 10 * MS)).unwrap();
        }
        s.handle_radar(45 * MS, Some(1), &radar(1, 0, 20 * MS)).unwrap();
        s.handle_timeout(1_000 * MS);
        s.poll_cycle(&mut ())
    }

    #[test]
    fn a_server_fuses_only_robots_in_or_near_its_regions() {
        let mut west = region_server(&["west"]);
        let cycle = robot_at_origin(&mut west).expect("the robot is in the west region");
        assert_eq!(cycle.regions, vec!["west".to_owned()]);
        assert!((0..cycle.graph.current_nodes).all(|i| cycle.owns_node(i)), "its voxels lie west of 5 m");
        let mut east = region_server(&["east"]);
        assert!(robot_at_origin(&mut east).is_none(), "5 m from the boundary, beyond the 1 m margin");
        assert_eq!((east.counters().outside_regions, east.counters().cycles), (1, 0));
        // the robot aligns to the cycles of the server whose region it is in, only
        assert!(west.phase_is_for(1) && !east.phase_is_for(1));
        assert!(east.set_owned_regions(&["east".into(), "west".into()]), "a takeover");
        assert_eq!(east.owned_regions(), Some(vec!["west".to_owned(), "east".to_owned()]));
        assert!(east.phase_is_for(1), "once it holds the robot's region");
        let mut standby = region_server(&[]);
        assert!(robot_at_origin(&mut standby).is_none(), "a standby owning nothing fuses nothing");
        assert!(!standby.phase_is_for(1), "nor gives it a phase");
        assert!(standby.set_owned_regions(&["west".into()]));
        let next = radar(1, 1, 40 * MS);
        standby.handle_radar(50 * MS, Some(1), &next).unwrap();
        standby.handle_timeout(1_000 * MS);
        assert!(standby.poll_cycle(&mut ()).is_some(), "after the takeover it fuses the robot");
    }

    #[test]
    fn a_restarted_robot_is_accepted_under_its_new_run_and_its_old_run_is_stale() {
        let mut s = server();
        s.handle_clock_exchange(1, 0xa, exchange_at(0, 0));
        for k in 0..100 {
            s.handle_pose(k * 10 * MS, Some(1), &run_pose(1, 0xa, k as u64, k * 10 * MS)).unwrap();
        }
        // the robot restarts: sequence numbers from 0, a new run; held until its clock answers
        s.handle_pose(1_000 * MS, Some(1), &run_pose(1, 0xb, 0, 1_000 * MS)).unwrap();
        assert_eq!(s.counters().poses, 100, "held, not trusted before the run's clock answer");
        s.handle_clock_exchange(1, 0xb, exchange_at(1_001 * MS, 0));
        assert_eq!((s.counters().poses, s.counters().restarts, s.run_id(1)), (101, 1, Some(0xb)));
        s.handle_pose(1_010 * MS, Some(1), &run_pose(1, 0xb, 1, 1_010 * MS)).unwrap();
        assert_eq!(
            s.handle_pose(1_020 * MS, Some(1), &run_pose(1, 0xa, 100, 1_020 * MS)).unwrap_err().kind(),
            "stale_run"
        );
        s.handle_clock_exchange(1, 0xa, exchange_at(1_030 * MS, 0));
        assert_eq!(s.run_id(1), Some(0xb), "a late answer of the old run changes nothing");
        assert_eq!(s.counters().rejected.get("stale_run"), Some(&2));
        assert!(s.counters().seq_gaps.is_empty(), "the new run's numbers start over: {:?}", s.counters().seq_gaps);
    }

    #[test]
    fn a_run_nobody_answered_for_is_never_trusted() {
        let mut s = server();
        s.handle_clock_exchange(1, 0xa, exchange_at(0, 0));
        s.handle_pose(MS, Some(1), &run_pose(1, 0xa, 0, MS)).unwrap();
        for k in 0..(UNSYNCED_CAPACITY as u64 + 3) {
            // a forged run with sequence numbers far ahead: held, then counted
            s.handle_pose(2 * MS, Some(1), &run_pose(1, 0xf, 1_000 + k, 2 * MS)).ok();
        }
        assert_eq!(s.counters().rejected.get("unsynchronised"), Some(&3));
        s.handle_pose(3 * MS, Some(1), &run_pose(1, 0xa, 1, 3 * MS)).unwrap();
        assert_eq!((s.counters().poses, s.run_id(1)), (2, Some(0xa)), "the genuine run goes on");
        assert!(s.counters().seq_gaps.is_empty());
    }

    #[test]
    fn a_future_stamp_is_rejected_and_moves_no_mark() {
        let mut s = server();
        s.handle_clock_exchange(1, 0, exchange_at(0, 0));
        s.handle_pose(10 * MS, Some(1), &pose(1, 0, 10 * MS)).unwrap();
        let day_ns = 86_400_000 * MS;
        assert_eq!(s.handle_pose(20 * MS, Some(1), &pose(1, 1, day_ns)).unwrap_err().kind(), "future_timestamp");
        assert_eq!(s.handle_radar(20 * MS, Some(1), &radar(1, 0, day_ns)).unwrap_err().kind(), "future_timestamp");
        // the genuine stream goes on: the next sequence number and stamp are accepted, no gap
        s.handle_pose(30 * MS, Some(1), &pose(1, 1, 30 * MS)).unwrap();
        s.handle_radar(30 * MS, Some(1), &radar(1, 0, 25 * MS)).unwrap();
        assert_eq!((s.counters().poses, s.counters().radar_frames), (2, 1));
        assert!(s.counters().seq_gaps.is_empty());
    }

    #[test]
    fn a_clock_step_is_recovered_after_two_exchanges() {
        let mut s = server();
        let mut t = 0;
        for _ in 0..10 {
            s.handle_clock_exchange(1, 0, exchange_at(t, 0));
            t += 100 * MS;
        }
        s.handle_pose(t, Some(1), &pose(1, 0, t)).unwrap();
        // the robot's clock steps back 5 s: its stamps look old until the estimate follows
        let step = -5_000 * MS;
        assert_eq!(
            s.handle_pose(t + 10 * MS, Some(1), &pose(1, 1, t + 10 * MS + step)).unwrap_err().kind(),
            "timestamp_backwards"
        );
        s.handle_clock_exchange(1, 0, exchange_at(t + 20 * MS, step));
        s.handle_clock_exchange(1, 0, exchange_at(t + 120 * MS, step));
        assert_eq!(s.counters().clock_steps, 1);
        s.handle_pose(t + 130 * MS, Some(1), &pose(1, 2, t + 130 * MS + step)).unwrap();
        let e = s.clock_estimate(1).unwrap();
        assert!((e.offset_at(t) - step as f64).abs() < 100_000.0, "{e:?}");
    }

    #[test]
    fn messages_before_the_first_clock_estimate_are_held_then_replayed() {
        let mut s = server();
        for k in 0..3 {
            s.handle_pose(1_000 + k, Some(1), &pose(1, k as u64, 10_000_000 * k)).unwrap();
        }
        s.handle_radar(2_000, Some(1), &radar(1, 0, 5_000_000)).unwrap();
        assert_eq!((s.counters().poses, s.counters().radar_frames), (0, 0), "held, not yet accepted");
        assert!(s.counters().rejected.is_empty());
        // robot clock = server clock: the estimate releases everything, in arrival order
        s.handle_clock_exchange(1, 0, Exchange { t1: 0, t2: 100, t3: 200, t4: 300 });
        assert_eq!((s.counters().poses, s.counters().radar_frames), (3, 1));
        assert!(s.counters().rejected.is_empty(), "{:?}", s.counters().rejected);
    }

    #[test]
    fn the_hold_is_bounded_and_counts_what_it_cannot_keep() {
        let mut s = server();
        for k in 0..(UNSYNCED_CAPACITY as u64 + 10) {
            s.handle_pose(k as i64, Some(2), &pose(2, k, k as i64 * 5_000_000)).ok();
        }
        assert_eq!(s.counters().rejected.get("unsynchronised"), Some(&10));
    }

    #[test]
    fn rejections_change_no_state() {
        let mut s = server();
        s.handle_clock_exchange(1, 0, Exchange { t1: 0, t2: 100, t3: 200, t4: 300 });
        s.handle_pose(0, Some(1), &pose(1, 5, 1_000_000)).unwrap();
        // an older stamp with a newer seq is rejected; the stream's state stays at seq 5
        assert_eq!(s.handle_pose(0, Some(1), &pose(1, 9, 10)).unwrap_err().kind(), "timestamp_backwards");
        s.handle_pose(0, Some(1), &pose(1, 6, 2_000_000)).unwrap();
        assert!(s.counters().seq_gaps.is_empty(), "seq 6 follows 5: the rejected 9 left no trace");
        assert_eq!(s.handle_pose(0, Some(2), &pose(1, 7, 3_000_000)).unwrap_err().kind(), "key_mismatch");
        assert_eq!(s.handle_radar(0, Some(3), &radar(3, 0, 0)).unwrap_err().kind(), "unknown_robot");
        // a key that names no robot, carrying robot 1's next message: refused before decoding
        assert_eq!(s.handle_pose(0, None, &pose(1, 100, 9_000_000)).unwrap_err().kind(), "bad_key");
        // an unknown robot's key is refused before its bytes are looked at
        assert_eq!(s.handle_radar(0, Some(3), b"garbage").unwrap_err().kind(), "unknown_robot");
        s.handle_pose(0, Some(1), &pose(1, 7, 4_000_000)).unwrap();
        assert!(s.counters().seq_gaps.is_empty(), "the refused seq 100 moved no mark");
        assert_eq!(s.counters().poses, 3);
        assert!(!s.counters().rejected.contains_key("decode"));
    }
}
