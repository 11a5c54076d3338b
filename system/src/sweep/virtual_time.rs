//! The virtual-time sweep: the system's whole message flow in simulated time, without
//! sleeping or sockets. Every radar frame and pose goes up through its robot's seeded sans-IO
//! [`netem::link::Link`]; every clock-sync request goes down and its answer up; every
//! occupancy frame goes down to every robot. The server is the fusion core fed with the wire
//! bytes, the model is the server's, the robots judge what they hold exactly as the live
//! agents do ([`robot_agent::downlink`]), and they align their radars to the announced cycle
//! phase with the agents' rule ([`robot_agent::alignment`]). What the server side saw becomes
//! an [`Observation`], so [`measure`] gives the figures the live sweep gives, defined once.
//!
//! What is modelled rather than measured: the server's compute (a fixed time per cycle from
//! emission to publication, one cycle at a time, `compute_ms`), Zenoh (each message is one
//! datagram; no batching, no transport-level retransmission — the live sweep's UDP case), and
//! the robots' clocks (exact, as in the in-process live sweep).
//!
//! Sessions play one after another on one time axis (each a fresh core and fresh links, the
//! robots' sequence numbers carried on), so a point's figures cover all of them; `repeats`
//! plays the sessions again with other link seeds. The link seeds depend on the session and
//! repeat only, not on the point, so every profile meets the same random draws where it can
//! (common random numbers: differences between points are the links', not the dice's).
//! Simulated radar frames are cached across points and repeats (their points, not their
//! headers: a repeat stamps them on its own time axis).

use std::collections::hash_map::DefaultHasher;
use std::collections::{BTreeMap, BTreeSet, HashMap, VecDeque};
use std::hash::{Hash, Hasher};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use serde::{Deserialize, Serialize};

use cpml_proto::v1::{self, ClockSyncRequest, ClockSyncResponse, PointCodec};
use cpml_proto::{wire, SCHEMA_VERSION};
use cpml_sim::messages::{seconds_to_ns, MessageBuilder};
use cpml_sim::{ClockModel, Event, Session, SessionSpec, Timeline};
use cpml_stats::Confusion;
use cpml_world::{Layout, Scenario};
use fusion_core::clock_sync::Exchange;
use fusion_core::server::{Cycle, FusionServer};
use fusion_server::config::{clock_answer_timeout_ms, FusionServerConfig};
use fusion_server::occupancy::{frame_message, score, FrameTiming, OccupancyModel};
use netem::link::{Link, LinkStats, Packet};
use netem::profiles::LinkProfile;
use robot_agent::alignment::Alignment;
use robot_agent::downlink::{Downlink, GroundTruth};

use super::metrics::{measure, Arrival, CycleSeen, Observation, RobotDownlink};
use super::report::{Condition, EventOutcome, PointResult};
use super::{invalid, LinkPlan, SweepError, SweepProgress, SweepSpec};

/// One session a virtual sweep plays.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VirtualSession {
    /// Layout (shipped name, `generated:SEED` or file).
    pub layout: String,
    /// Scenario.
    pub scenario: Scenario,
    /// Session seed.
    pub seed: u64,
    /// Session seconds.
    pub seconds: f64,
    /// Robots (ids 1..=robots).
    pub robots: usize,
}

/// How a virtual sweep plays its sessions.
#[derive(Debug, Clone)]
pub struct VirtualSpec {
    /// The sessions, played one after another at every point.
    pub sessions: Vec<VirtualSession>,
    /// Times the sessions are played, each with other link seeds.
    pub repeats: u32,
    /// The server's time per cycle from emission to the occupancy frame's publication (the
    /// live server's preprocessing and inference), ms.
    pub compute_ms: f64,
    /// Points run side by side on this many threads.
    pub threads: usize,
}

/// What a virtual point played, beside its figures.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct VirtualRun {
    /// Sessions played (repeats included).
    pub sessions: usize,
    /// Session seconds played.
    pub session_seconds: f64,
    /// Radar frames the robots sent.
    pub radar_frames: u64,
    /// Each robot's link counters, both directions, summed over the sessions: uplink, downlink.
    pub links: BTreeMap<u32, (LinkStats, LinkStats)>,
    /// The fixed compute time per cycle, ms.
    pub compute_ms: f64,
    /// Cycles the model ran on.
    pub model_runs: u64,
    /// Wall seconds spent in the model (of `wall_s`, summed over the threads).
    pub model_s: f64,
    /// Wall seconds the point took.
    pub wall_s: f64,
    /// The online confusion counts behind `occupancy_f1` (every cycle of every session).
    pub confusion: Confusion,
}

/// Flows of a virtual link: which message a packet is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Radar,
    Pose,
    ClockRequest,
    ClockAnswer,
    Occupancy,
}

/// What was sent, indexed by a packet's flow.
#[derive(Debug, Clone, Copy)]
struct Sent {
    kind: Kind,
    seq: u64,
    stamp_ns: i64,
}

/// Radar frames by (robot, frame index, capture instant in session time ns), headers to be
/// replaced: a repeat plays the same instants on a later stretch of the time axis.
type FrameCache = Mutex<HashMap<(u32, u64, i64), Arc<v1::RadarFrame>>>;

/// A session simulated once and shared by every point, with its radar frames' bytes.
struct Prepared {
    entry: VirtualSession,
    session: Session,
    frames: FrameCache,
}

/// How much a session used the model.
#[derive(Debug, Clone, Copy, Default)]
struct ModelUse {
    runs: u64,
    ns: u64,
}

/// The server's model on one cycle, timed.
fn probabilities(model: &OccupancyModel, cycle: &Cycle, used: &mut ModelUse) -> Result<Vec<f32>, SweepError> {
    let started = std::time::Instant::now();
    let p = model.probabilities(cycle).map_err(|e| invalid("--model", e.to_string()))?;
    used.ns += started.elapsed().as_nanos() as u64;
    used.runs += 1;
    Ok(p)
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Server time of the first session's time 0, ns (far from 0, like the dataset replay).
const BASE_NS: i64 = 1_000_000_000_000;
/// Clock sync starts this long before a session's time 0, so its first frames find an estimate.
const SYNC_LEAD_NS: i64 = 300_000_000;
/// A robot's turnaround between receiving a clock-sync request and answering, ns.
const TURNAROUND_NS: i64 = 30_000;
/// The agents' downlink radius (their default), m.
const DOWNLINK_RADIUS_M: f64 = 3.0;

/// What was played: one session at one point (in its own sequence numbers), or a point's
/// sessions folded one after another onto one time axis.
#[derive(Default)]
struct Played {
    radar: Vec<Arrival>,
    poses: Vec<Arrival>,
    cycles: Vec<CycleSeen>,
    occupancy: Vec<CycleSeen>,
    confusion: Confusion,
    downlinks: BTreeMap<u32, Downlink>,
    /// Per robot: radar and pose sequence numbers used (a fold's next session continues them).
    seqs: BTreeMap<u32, (u64, u64)>,
    links: BTreeMap<u32, (LinkStats, LinkStats)>,
    radar_frames: u64,
    model: ModelUse,
}

impl Played {
    /// Appends session `r`, its robots' sequence numbers after those already in.
    fn fold(&mut self, r: Played) {
        let offsets = self.seqs.clone();
        let off = |robot: u32| offsets.get(&robot).copied().unwrap_or((0, 0));
        let shift = |v: Vec<Arrival>, pose: bool| {
            v.into_iter().map(move |a| {
                let (radar, poses) = off(a.robot);
                Arrival { seq: a.seq + if pose { poses } else { radar }, ..a }
            })
        };
        self.radar.extend(shift(r.radar, false));
        self.poses.extend(shift(r.poses, true));
        let sources = |v: Vec<CycleSeen>| {
            v.into_iter().map(|c| CycleSeen {
                sources: c.sources.iter().map(|(robot, seq, stamp)| (*robot, seq + off(*robot).0, *stamp)).collect(),
                ..c
            })
        };
        self.cycles.extend(sources(r.cycles));
        self.occupancy.extend(sources(r.occupancy));
        self.confusion = self.confusion.merged(r.confusion);
        for (robot, d) in r.downlinks {
            self.downlinks.entry(robot).or_insert_with(|| Downlink::new(DOWNLINK_RADIUS_M)).absorb(&d);
        }
        for (robot, (radar, poses)) in r.seqs {
            let o = self.seqs.entry(robot).or_default();
            o.0 += radar;
            o.1 += poses;
        }
        for (robot, (up, down)) in r.links {
            let e = self.links.entry(robot).or_default();
            e.0 += up;
            e.1 += down;
        }
        self.radar_frames += r.radar_frames;
        self.model.runs += r.model.runs;
        self.model.ns += r.model.ns;
    }
}

/// One robot during one session.
struct Robot<'a> {
    id: u32,
    timeline: Timeline<'a>,
    build: MessageBuilder<'a>,
    truth: GroundTruth<'a>,
    up: Link,
    down: Link,
    next: Option<(f64, Event)>,
    last_s: f64,
    alignment: Option<Alignment>,
    radar_seq: u64,
    pose_seq: u64,
}

impl Robot<'_> {
    /// Takes the next event off the timeline, first moving the coming radar frame onto the
    /// announced grid, as the agent does when it builds its next message.
    fn advance(&mut self, align: bool, period_ns: i64) {
        if align {
            let next_s = self.timeline.next_radar_s();
            if let Some(shift_s) =
                self.alignment.and_then(|a| a.radar_shift_s(next_s, self.build.stamp(next_s), self.last_s, period_ns))
            {
                self.timeline.shift_radar(shift_s);
            }
        }
        self.next = self.timeline.next();
        if let Some((t_s, _)) = self.next {
            self.last_s = t_s;
        }
    }
}

/// What one occurrence of a link event did: delivery during it, ms until the robot is back.
type Outcome = (Option<f64>, Option<f64>);

/// What happens next in a session.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Next {
    /// A link change of the schedule.
    Schedule,
    /// A packet reaches the server.
    Uplink(usize),
    /// The core's own deadline.
    Core,
    /// An occupancy frame is published.
    Publish,
    /// A packet reaches a robot.
    Downlink(usize),
    /// A robot captures a radar frame or a pose.
    Sensor(usize),
    /// The server's clock-sync round.
    Sync,
}

impl SweepSpec {
    /// Runs every point of the grid in virtual time over `v`'s sessions; `progress` hears
    /// of each point. Every (point, session) is a task of its own, on `v.threads` threads;
    /// a point is folded and reported when its last session is in.
    pub fn run_virtual(
        &self,
        v: &VirtualSpec,
        progress: &dyn SweepProgress,
    ) -> Result<super::report::SweepReport, SweepError> {
        let points = self.plan_virtual(v)?;
        let links = self.link_plan()?;
        let prepared: Vec<Prepared> = v
            .sessions
            .iter()
            .map(|s| {
                let layout = Layout::load(&s.layout).map_err(|e| invalid("--protocol", e.to_string()))?;
                let spec = SessionSpec { robots: s.robots, ..SessionSpec::new(layout, s.scenario, s.seed) };
                let session = Session::new(spec).map_err(|e| invalid("--protocol", e.to_string()))?;
                Ok(Prepared { entry: s.clone(), session, frames: Mutex::new(HashMap::new()) })
            })
            .collect::<Result<_, SweepError>>()?;
        let robots = v.sessions.iter().map(|s| s.robots).max().unwrap_or(2);
        let features = self.features_for(robots);
        let mut server = FusionServerConfig::default();
        server.graph.features = features;
        let model = server
            .model
            .load(&server.graph, robots)
            .map_err(|e| invalid("--model", e.to_string()))?
            .ok_or_else(|| invalid("--model", "the server's model is disabled"))?;
        // each played session: (repeat, session index, its time 0 on the point's axis)
        let mut plays = Vec::new();
        let mut base_ns = BASE_NS;
        for repeat in 0..v.repeats {
            for (j, p) in prepared.iter().enumerate() {
                plays.push((repeat, j, base_ns));
                base_ns += seconds_to_ns(p.entry.seconds);
            }
        }
        let end_ns = base_ns;
        let tasks = points.len() * plays.len();
        let next_task = AtomicUsize::new(0);
        let started: Vec<Mutex<Option<std::time::Instant>>> = points.iter().map(|_| Mutex::new(None)).collect();
        let records: Vec<Mutex<Vec<Option<Played>>>> =
            points.iter().map(|_| Mutex::new((0..plays.len()).map(|_| None).collect())).collect();
        let remaining: Vec<AtomicUsize> = points.iter().map(|_| AtomicUsize::new(plays.len())).collect();
        let results: Mutex<Vec<Option<Result<PointResult, SweepError>>>> =
            Mutex::new((0..points.len()).map(|_| None).collect());
        let failed = |e: SweepError, i: usize| {
            lock(&results)[i] = Some(Err(e));
            next_task.store(tasks, Ordering::Relaxed); // stop taking tasks
        };
        // the workers are the pool's threads, so the model's own parallel loops run on the
        // calling worker instead of queueing for a second pool that every worker shares
        let threads = v.threads.clamp(1, tasks.max(1));
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .map_err(|e| invalid("--threads", e.to_string()))?;
        pool.scope(|scope| {
            for _ in 0..threads {
                scope.spawn(|_| loop {
                    let task = next_task.fetch_add(1, Ordering::Relaxed);
                    if task >= tasks {
                        return;
                    }
                    let (i, k) = (task / plays.len(), task % plays.len());
                    let (condition, profile) = &points[i];
                    let first = {
                        let mut t = lock(&started[i]);
                        let first = t.is_none();
                        t.get_or_insert_with(std::time::Instant::now);
                        first
                    };
                    if first {
                        progress.point_started(i, points.len(), condition);
                    }
                    let (repeat, j, base_ns) = plays[k];
                    let seed = mix(&[self.seed, u64::from(repeat), j as u64]);
                    let compute_ns = (v.compute_ms * 1e6).round() as i64;
                    match self.play_session(&prepared[j], &model, compute_ns, profile, &links, base_ns, seed) {
                        Ok(r) => lock(&records[i])[k] = Some(r),
                        Err(e) => return failed(e, i),
                    }
                    let left = remaining[i].fetch_sub(1, Ordering::AcqRel) - 1;
                    progress.point_fraction(i, (plays.len() - left) as f64 / plays.len() as f64);
                    if left > 0 {
                        continue;
                    }
                    // the point's last session: fold them in play order and measure
                    let mut sink = Played::default();
                    for r in std::mem::take(&mut *lock(&records[i])).into_iter().flatten() {
                        sink.fold(r);
                    }
                    let wall_s = lock(&started[i]).map_or(0.0, |t| t.elapsed().as_secs_f64());
                    let windows: Vec<i64> = plays.iter().map(|(_, _, b)| *b).collect();
                    match self.point_of(condition, profile, sink, (BASE_NS, end_ns), &windows, v, wall_s) {
                        Ok(r) => {
                            progress.point_done(i, &r);
                            lock(&results)[i] = Some(Ok(r));
                        }
                        Err(e) => failed(e, i),
                    }
                });
            }
        });
        let mut done = Vec::new();
        for r in results.into_inner().unwrap_or_else(|e| e.into_inner()).into_iter().flatten() {
            done.push(r?);
        }
        let first = &v.sessions[0];
        Ok(super::report::SweepReport {
            unix_time_s: cpml_endpoint::unix_now_ns() / 1_000_000_000,
            seconds: (end_ns - BASE_NS) as f64 / 1e9,
            budgets_ms: self.budgets_ms.clone(),
            layout: if v.sessions.len() == 1 { first.layout.clone() } else { format!("{} sessions", v.sessions.len()) },
            scenario: if v.sessions.len() == 1 { first.scenario.to_string() } else { "protocol".into() },
            robots: robots as u32,
            features: Some(features),
            fusion_deadline_ms: self.fusion_deadline_ms,
            fusion_policy: Some(self.fusion_policy),
            align_phase: Some(self.align_phase),
            points: done,
        })
    }

    /// The grid of a virtual sweep: datagram links only, each condition once.
    fn plan_virtual(&self, v: &VirtualSpec) -> Result<Vec<super::PlannedPoint>, SweepError> {
        if v.sessions.is_empty() {
            return Err(invalid("--protocol", "no sessions to play"));
        }
        if v.repeats == 0 {
            return Err(invalid("--repeats", "must be at least 1"));
        }
        if !(v.compute_ms.is_finite() && (0.0..=1000.0).contains(&v.compute_ms)) {
            return Err(invalid("--compute-ms", "must be in [0, 1000] ms"));
        }
        for s in &v.sessions {
            if !(s.seconds.is_finite() && s.seconds > 0.0 && (1..=64).contains(&s.robots)) {
                return Err(invalid(
                    "--protocol",
                    format!("session {} {}: seconds > 0 and 1..=64 robots", s.layout, s.seed),
                ));
            }
        }
        if self.transports.iter().any(|t| *t != netem::proxy::Transport::Udp) {
            return Err(invalid("--transports", "virtual time models datagram links: udp only"));
        }
        let shortest = v.sessions.iter().map(|s| s.seconds).fold(f64::INFINITY, f64::min);
        let check = SweepSpec { seconds: shortest, warmup_s: 0.0, robots: v.sessions[0].robots as u32, ..self.clone() };
        check.plan(false)
    }

    /// A point's figures from its folded sessions; `starts` are the sessions' time 0s.
    #[allow(clippy::too_many_arguments)]
    fn point_of(
        &self,
        condition: &Condition,
        profile: &LinkProfile,
        mut sink: Played,
        window_ns: (i64, i64),
        starts: &[i64],
        v: &VirtualSpec,
        wall_s: f64,
    ) -> Result<PointResult, SweepError> {
        let robots = v.sessions.iter().map(|s| s.robots).max().unwrap_or(2);
        let obs = Observation {
            window_ns,
            robots,
            clock_offset_ns: BTreeMap::new(),
            radar: std::mem::take(&mut sink.radar),
            poses: std::mem::take(&mut sink.poses),
            cycles: std::mem::take(&mut sink.cycles),
            occupancy: std::mem::take(&mut sink.occupancy),
        };
        let mut live = measure(&obs, &self.budgets_ms);
        for (robot, d) in &sink.downlinks {
            live.per_robot.entry(*robot).or_default().downlink = Some(RobotDownlink::of(&d.report()));
        }
        // an event's times are per session: its outcome is over every session's occurrence
        let events = condition
            .events
            .iter()
            .map(|e| {
                let outcomes: Vec<Outcome> = starts
                    .iter()
                    .map(|start| {
                        let at = |t_s: f64| start + seconds_to_ns(t_s);
                        super::metrics::event_outcome(&obs, e.robot, at(e.from_s), at(e.to_s))
                    })
                    .collect();
                let mean = |f: fn(&Outcome) -> Option<f64>| {
                    let v: Vec<f64> = outcomes.iter().filter_map(f).collect();
                    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
                };
                EventOutcome { event: e.clone(), delivery_during: mean(|o| o.0), back_after_ms: mean(|o| o.1) }
            })
            .collect();
        let mut uplink: Vec<f64> = obs.uplink_ns(&obs.radar).into_iter().map(|ns| ns as f64 / 1e6).collect();
        uplink.sort_by(f64::total_cmp);
        let bytes = live.radar_bytes_mean.round().max(1.0) as usize;
        let (latency, loss) =
            super::metrics::model_latency(&profile.uplink, None, bytes, 33_333_333, self.model_messages, self.seed)
                .map_err(|e| invalid("--profiles", format!("uplink.{e}")))?;
        let confusion = sink.confusion;
        let virtual_time = VirtualRun {
            sessions: starts.len(),
            session_seconds: (window_ns.1 - window_ns.0) as f64 / 1e9,
            radar_frames: sink.radar_frames,
            links: sink.links,
            compute_ms: v.compute_ms,
            model_runs: sink.model.runs,
            model_s: sink.model.ns as f64 / 1e9,
            wall_s,
            confusion,
        };
        Ok(PointResult {
            condition: condition.clone(),
            live,
            model: super::report::ModelTail { messages: self.model_messages, latency, loss },
            links: Vec::new(),
            occupancy_f1: (confusion.tp + confusion.fp + confusion.fn_ > 0).then(|| confusion.f1()),
            uplink_cdf_ms: super::thin(&uplink, 400),
            events,
            clock_slew_ppm: 0.0,
            virtual_time: Some(virtual_time),
        })
    }

    /// One session from `base_ns` on: fresh core and links, robots as the agents.
    #[allow(clippy::too_many_arguments)]
    fn play_session(
        &self,
        p: &Prepared,
        model: &OccupancyModel,
        compute_ns: i64,
        profile: &LinkProfile,
        links: &LinkPlan,
        base_ns: i64,
        seed: u64,
    ) -> Result<Played, SweepError> {
        let session = &p.session;
        let spec = session.spec();
        let end_s = p.entry.seconds;
        let end_ns = base_ns + seconds_to_ns(end_s);
        let ids: Vec<u32> = session.robot_ids().collect();
        // the live server's configuration, so both run the same core
        let mut config =
            FusionServerConfig { layout: p.entry.layout.clone(), robots: ids.clone(), ..Default::default() };
        config.graph.features = self.features_for(ids.len());
        self.apply_policy(&mut config);
        let core_config = config.core_config().map_err(|e| invalid("--protocol", e.to_string()))?;
        let mut server = FusionServer::new(core_config).map_err(|e| invalid("--protocol", e.to_string()))?;
        let sync_interval_ns = (config.clock_sync_interval_ms * 1e6).round() as i64;
        // the exchanges in flight, (robot, send time): as live, one starts every interval and
        // each is answered within the answer timeout or given up
        let mut in_flight: BTreeSet<(u32, i64)> = BTreeSet::new();
        let answer_timeout_ns = (clock_answer_timeout_ms(config.clock_sync_interval_ms) * 1e6).round() as i64;
        let period_ns = seconds_to_ns(spec.radar.frame_period_s());
        let out = Publisher { model, compute_ns, voxel_m: config.graph.voxel_m, ids: &ids };
        let mut sink = Played {
            downlinks: ids.iter().map(|id| (*id, Downlink::new(DOWNLINK_RADIUS_M))).collect(),
            ..Played::default()
        };
        let mut robots: Vec<Robot> = Vec::new();
        for &id in &ids {
            let chosen = links.profile_of(id, profile);
            let link_seed = mix(&[seed, u64::from(id)]);
            let up = Link::new(chosen.uplink.clone(), link_seed)
                .map_err(|e| invalid("--profiles", format!("uplink.{e}")))?;
            let down = Link::new(chosen.downlink.clone(), link_seed ^ 0xd0_d0)
                .map_err(|e| invalid("--profiles", format!("downlink.{e}")))?;
            let clock = ClockModel { epoch_ns: base_ns, ..ClockModel::default() };
            let mut r = Robot {
                id,
                timeline: session.timeline(id, 0.0, end_s),
                build: MessageBuilder { session, clock, epoch_unix_ns: base_ns, run_id: 0 },
                truth: GroundTruth::new(session, id, base_ns),
                up,
                down,
                next: None,
                last_s: 0.0,
                alignment: None,
                radar_seq: 0,
                pose_seq: 0,
            };
            r.advance(self.align_phase, period_ns);
            robots.push(r);
        }
        // the schedule's link changes, in time order
        let mut steps: VecDeque<(i64, u32, LinkProfile)> = links
            .steps(profile)
            .into_iter()
            .filter_map(|(after_ns, link, prof)| {
                let robot: u32 = link.strip_prefix("robot")?.parse().ok()?;
                Some((base_ns + after_ns, robot, prof))
            })
            .collect();
        let mut sent: Vec<Sent> = Vec::new();
        let mut publications: VecDeque<(i64, Vec<u8>, CycleSeen)> = VecDeque::new();
        let mut worker_free_ns = i64::MIN;
        let mut offsets: BTreeMap<u32, i64> = BTreeMap::new();
        let mut sync_ns = base_ns - SYNC_LEAD_NS;
        let mut sync_seq = 0u64;
        let to_ns = |t_s: f64| base_ns + seconds_to_ns(t_s);
        let align = self.align_phase;
        loop {
            // the earliest thing to happen; ties go in `Next`'s order
            let mut best: Option<(i64, Next)> = None;
            let mut consider = |t: Option<i64>, n: Next| {
                if let Some(t) = t {
                    if best.is_none_or(|(bt, bn)| (t, n) < (bt, bn)) {
                        best = Some((t, n));
                    }
                }
            };
            consider(steps.front().map(|s| s.0), Next::Schedule);
            for (i, r) in robots.iter().enumerate() {
                consider(r.up.poll_timeout(), Next::Uplink(i));
                consider(r.down.poll_timeout(), Next::Downlink(i));
                consider(r.next.map(|(t_s, _)| to_ns(t_s)), Next::Sensor(i));
            }
            consider(server.poll_timeout(), Next::Core);
            consider(publications.front().map(|p| p.0), Next::Publish);
            consider((sync_ns < end_ns).then_some(sync_ns), Next::Sync);
            let Some((now, next)) = best else { break };
            match next {
                Next::Schedule => {
                    if let Some((_, robot, prof)) = steps.pop_front() {
                        if let Some(r) = robots.iter_mut().find(|r| r.id == robot) {
                            r.up.set_profile(prof.uplink.clone()).map_err(|e| invalid("--schedule", e.to_string()))?;
                            r.down
                                .set_profile(prof.downlink.clone())
                                .map_err(|e| invalid("--schedule", e.to_string()))?;
                        }
                    }
                }
                Next::Sensor(i) => {
                    let r = &mut robots[i];
                    let Some((t_s, event)) = r.next else { continue };
                    let packet = match event {
                        Event::Radar(k) => {
                            let seq = r.radar_seq;
                            r.radar_seq += 1;
                            let key = (r.id, k, seconds_to_ns(t_s));
                            let cached = lock(&p.frames).get(&key).cloned();
                            let frame = match cached {
                                Some(f) => f,
                                None => {
                                    let frame = r
                                        .build
                                        .radar_at(r.id, k, t_s, seq, PointCodec::QuantDeltaRice)
                                        .map_err(|e| invalid("--protocol", e.to_string()))?;
                                    let f = Arc::new(frame);
                                    lock(&p.frames).insert(key, f.clone());
                                    f
                                }
                            };
                            let mut frame = frame.as_ref().clone();
                            frame.header = Some(r.build.header(r.id, seq, t_s));
                            sink.radar_frames += 1;
                            let downlink = &sink.downlinks[&r.id];
                            r.truth.judge(downlink, t_s);
                            sent.push(Sent { kind: Kind::Radar, seq, stamp_ns: r.build.stamp(t_s) });
                            wire::encode(&frame)
                        }
                        Event::Pose(k) => {
                            let seq = r.pose_seq;
                            r.pose_seq += 1;
                            let pose = r.build.pose(r.id, k, seq);
                            sink.downlinks[&r.id].set_position(pose.x_m, pose.y_m);
                            let stamp_ns = pose.header.as_ref().map_or(0, |h| h.source_timestamp_ns);
                            sent.push(Sent { kind: Kind::Pose, seq, stamp_ns });
                            wire::encode(&pose)
                        }
                    };
                    r.up.send(now, Packet { bytes: packet, flow: (sent.len() - 1) as u32 });
                    r.advance(align, period_ns);
                }
                Next::Uplink(i) => {
                    let id = robots[i].id;
                    while let Some(packet) = robots[i].up.poll_transmit(now) {
                        let Some(s) = sent.get(packet.flow as usize).copied() else { continue };
                        let bytes = packet.bytes.len();
                        let arrival = Arrival { robot: id, seq: s.seq, stamp_ns: s.stamp_ns, received_ns: now, bytes };
                        match s.kind {
                            Kind::Radar => {
                                let _ = server.handle_radar(now, Some(id), &packet.bytes);
                                sink.radar.push(arrival);
                            }
                            Kind::Pose => {
                                let _ = server.handle_pose(now, Some(id), &packet.bytes);
                                sink.poses.push(arrival);
                            }
                            Kind::ClockAnswer => {
                                // only the answer the server still waits for counts
                                let Ok(resp) = wire::decode_clock_response(&packet.bytes) else { continue };
                                let asked = (id, resp.server_send_ns);
                                if !in_flight.remove(&asked) || now - asked.1 > answer_timeout_ns {
                                    continue; // given up on (or a duplicate)
                                }
                                let exchange = Exchange {
                                    t1: resp.server_send_ns,
                                    t2: resp.robot_receive_ns,
                                    t3: resp.robot_transmit_ns,
                                    t4: now,
                                };
                                server.handle_clock_exchange(id, 0, exchange);
                                match server.clock_estimate(id) {
                                    Some(e) => offsets.insert(id, e.offset_at(now).round() as i64),
                                    None => offsets.remove(&id),
                                };
                            }
                            Kind::ClockRequest | Kind::Occupancy => {}
                        }
                    }
                    out.drain(&mut server, now, &mut worker_free_ns, &mut publications, &mut sink)?;
                }
                Next::Core => {
                    server.handle_timeout(now);
                    out.drain(&mut server, now, &mut worker_free_ns, &mut publications, &mut sink)?;
                }
                Next::Publish => {
                    if let Some((_, bytes, seen)) = publications.pop_front() {
                        sink.occupancy.push(seen);
                        for r in &mut robots {
                            sent.push(Sent { kind: Kind::Occupancy, seq: 0, stamp_ns: now });
                            r.down.send(now, Packet { bytes: bytes.clone(), flow: (sent.len() - 1) as u32 });
                        }
                    }
                }
                Next::Downlink(i) => {
                    let r = &mut robots[i];
                    while let Some(packet) = r.down.poll_transmit(now) {
                        let Some(s) = sent.get(packet.flow as usize).copied() else { continue };
                        match s.kind {
                            Kind::Occupancy => sink.downlinks[&r.id].receive(&packet.bytes, now),
                            Kind::ClockRequest => {
                                let Ok(req) = wire::decode_clock_request(&packet.bytes) else { continue };
                                if let Some(a) = Alignment::announced(&req) {
                                    r.alignment = Some(a);
                                }
                                let t2 = r.build.clock.local_ns(now);
                                let t3 = t2 + TURNAROUND_NS;
                                let answer = ClockSyncResponse {
                                    header: Some(wire::run_header(r.id, 0, req.seq, t3)),
                                    server_send_ns: req.server_send_ns,
                                    robot_receive_ns: t2,
                                    robot_transmit_ns: t3,
                                };
                                sent.push(Sent { kind: Kind::ClockAnswer, seq: req.seq, stamp_ns: t3 });
                                let flow = (sent.len() - 1) as u32;
                                r.up.send(now + TURNAROUND_NS, Packet { bytes: wire::encode(&answer), flow });
                            }
                            Kind::Radar | Kind::Pose | Kind::ClockAnswer => {}
                        }
                    }
                }
                Next::Sync => {
                    let cycle = server.cycle_phase().filter(|_| align);
                    in_flight.retain(|(_, sent)| now - sent <= answer_timeout_ns);
                    for r in &mut robots {
                        in_flight.insert((r.id, now));
                        sync_seq += 1;
                        let request = ClockSyncRequest {
                            schema_version: SCHEMA_VERSION,
                            seq: sync_seq,
                            server_send_ns: now,
                            robot_offset_ns: offsets.get(&r.id).copied(),
                            frame_phase_ns: cycle.map(|c| c.0),
                            frame_period_ns: cycle.map_or(0, |c| c.1 as u64),
                        };
                        sent.push(Sent { kind: Kind::ClockRequest, seq: sync_seq, stamp_ns: now });
                        r.down.send(now, Packet { bytes: wire::encode(&request), flow: (sent.len() - 1) as u32 });
                    }
                    sync_ns += sync_interval_ns;
                }
            }
        }
        for r in &robots {
            sink.links.insert(r.id, (r.up.stats(), r.down.stats()));
            sink.seqs.insert(r.id, (r.radar_seq, r.pose_seq));
        }
        Ok(sink)
    }
}

/// A seed from several numbers (SipHash of them).
fn mix(parts: &[u64]) -> u64 {
    let mut h = DefaultHasher::new();
    parts.hash(&mut h);
    h.finish()
}

/// The server's side after the core: the model on each cycle, the online score, and the
/// occupancy frame published `compute_ns` after the worker is free.
struct Publisher<'a> {
    model: &'a OccupancyModel,
    compute_ns: i64,
    voxel_m: f64,
    ids: &'a [u32],
}

impl Publisher<'_> {
    /// Takes every cycle the core has ready at `now`.
    fn drain(
        &self,
        server: &mut FusionServer,
        now: i64,
        worker_free_ns: &mut i64,
        publications: &mut VecDeque<(i64, Vec<u8>, CycleSeen)>,
        sink: &mut Played,
    ) -> Result<(), SweepError> {
        while let Some(cycle) = server.poll_cycle(&mut ()) {
            let sources: Vec<(u32, u64, i64)> =
                cycle.sources.iter().map(|s| (s.robot_id, s.seq, s.source_timestamp_ns)).collect();
            let single_robot = cycle.single_robot;
            sink.cycles.push(CycleSeen { published_ns: now, received_ns: now, single_robot, sources: sources.clone() });
            let probabilities = probabilities(self.model, &cycle, &mut sink.model)?;
            let model = self.model;
            score(&mut sink.confusion, &cycle, &probabilities, model.threshold());
            // one cycle at a time, as the server's inference worker
            let published_ns = now.max(*worker_free_ns) + self.compute_ns;
            *worker_free_ns = published_ns;
            let timing = FrameTiming { preprocessing_ns: 0, inference_ns: self.compute_ns, published_ns };
            let frame = frame_message(&cycle, &probabilities, self.ids, self.voxel_m, model, &timing);
            let seen = CycleSeen { published_ns, received_ns: published_ns, single_robot, sources };
            publications.push_back((published_ns, wire::encode(&frame), seen));
        }
        Ok(())
    }
}
