//! The live agent: a thin async shell that maps wall time to session time, sleeps until each
//! event of the robot's timeline, and publishes what [`cpml_sim::MessageBuilder`]
//! produces. It also answers the server's clock-sync requests and holds the robot's liveliness
//! token while it runs. Every start draws a new run id, written in every header, so the
//! server tells a restart from a replay. When the server announces its fusion cycles' phase
//! (and `align_phase` is on), the radar frames are taken on the server's cycle grid: each
//! frame is moved by the shift that puts its capture, mapped to the server's clock with the
//! offset the server reports, on a cycle instant.

use std::future::Future;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use cpml_endpoint::unix_now_ns;
use tokio::time::Instant;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Wait;

use cpml_proto::keys::Keys;
use cpml_proto::v1::{ClockSyncResponse, PointCodec};
use cpml_proto::wire;
use cpml_sim::{ClockModel, Event, Session};

use crate::alignment::Alignment;
use crate::config::{AgentConfig, ConfigError};
use crate::downlink::{Downlink, DownlinkReport, GroundTruth};
use crate::replay::{Replay, ReplayError};
use cpml_sim::messages::{seconds_to_ns, MessageBuilder};

/// Why the agent stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    /// The configuration is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The simulation could not be set up.
    #[error(transparent)]
    Sim(#[from] cpml_sim::session::SimError),
    /// Zenoh refused a declaration.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The recording cannot be replayed.
    #[error("replay: {0}")]
    Replay(#[from] ReplayError),
    /// The planning task died.
    #[error("trajectory planning task: {0}")]
    Task(String),
}

/// What the agent did, returned when it stops.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct AgentReport {
    /// Robot id.
    pub robot_id: u32,
    /// Radar frames published.
    pub radar_frames: u64,
    /// Pose samples published.
    pub poses: u64,
    /// Radar points published.
    pub radar_points: u64,
    /// Bytes of radar frame messages published.
    pub radar_bytes: u64,
    /// Clock-sync requests answered.
    pub clock_replies: u64,
    /// Malformed clock-sync requests refused.
    pub clock_rejected: u64,
    /// Puts Zenoh failed.
    pub publish_errors: u64,
    /// Radar frames the codec refused (never expected from the simulator).
    pub encode_errors: u64,
    /// Latest an event went out after its capture time.
    pub max_lateness: Duration,
    /// The occupancy that came back (empty when `downlink` is off).
    pub downlink: DownlinkReport,
}

/// What the agent publishes: simulated, or replayed from a recording.
enum Source {
    Sim(Box<Session>),
    Replay(Replay),
}

/// One message, due at an instant.
struct Outgoing {
    due: Instant,
    radar: bool,
    bytes: Vec<u8>,
    points: u32,
    position_m: Option<[f64; 2]>,
    /// A simulated radar instant (session time, s): where the held occupancy is judged.
    judge_at_s: Option<f64>,
}

/// Runs the agent on `zenoh` until the configured duration has passed (or, replaying, the
/// recording ends) or `shutdown` completes.
pub async fn run(
    config: &AgentConfig,
    zenoh: &zenoh::Session,
    shutdown: impl Future<Output = ()>,
) -> Result<AgentReport, AgentError> {
    let spec = config.session_spec()?;
    let keys = Keys::new(&config.key_prefix)
        .map_err(|e| ConfigError::Invalid { field: "key_prefix", message: e.to_string() })?;
    let id = config.id;
    // planning and reading a recording are blocking work: keep them off the runtime's
    // workers, which other agents share
    let source = match config.replay.clone() {
        Some(path) => {
            let k = keys.clone();
            tokio::task::spawn_blocking(move || Replay::load(&path, &k, id).map(Source::Replay))
                .await
                .map_err(|e| AgentError::Task(e.to_string()))??
        }
        None => tokio::task::spawn_blocking(move || Session::new(spec).map(|s| Source::Sim(Box::new(s))))
            .await
            .map_err(|e| AgentError::Task(e.to_string()))??,
    };
    let codec: PointCodec = config.codec.into();
    let epoch = config.session_epoch_unix_ns;
    // one (monotonic, wall) pair maps every time to an Instant to sleep until
    let (base_instant, base_wall_ns) = (Instant::now(), unix_now_ns());
    let clock = match &source {
        Source::Replay(replay) => replay.clock(base_wall_ns),
        Source::Sim(_) if config.clock.epoch_ns == 0 => ClockModel { epoch_ns: base_wall_ns, ..config.clock },
        Source::Sim(_) => config.clock,
    };
    let zerr = |e: zenoh::Error| AgentError::Zenoh(e.to_string());
    // a replay answers under the recorded run, so the server accepts the recorded headers
    let run_id = match &source {
        Source::Replay(replay) => replay.run_id,
        Source::Sim(_) => new_run_id(id),
    };

    let radar_pub = zenoh
        .declare_publisher(keys.radar(id))
        .priority(Priority::DataHigh)
        .congestion_control(CongestionControl::Drop)
        .express(true)
        .await
        .map_err(zerr)?;
    let pose_pub = zenoh
        .declare_publisher(keys.pose(id))
        .priority(Priority::DataHigh)
        .congestion_control(CongestionControl::Drop)
        .express(true)
        .await
        .map_err(zerr)?;
    let replies = Arc::new(AtomicU64::new(0));
    let rejected = Arc::new(AtomicU64::new(0));
    let alignment: Arc<Mutex<Option<Alignment>>> = Arc::default();
    let clock_queryable = {
        let (replies, rejected, alignment) = (replies.clone(), rejected.clone(), alignment.clone());
        zenoh
            .declare_queryable(keys.clock(id))
            .callback(move |query| {
                if let Some(a) = answer_clock_sync(id, run_id, &clock, &query, &replies, &rejected) {
                    *alignment.lock().unwrap_or_else(|e| e.into_inner()) = Some(a);
                }
            })
            .await
            .map_err(zerr)?
    };
    let downlink = Downlink::new(config.downlink_radius_m);
    let occupancy_sub = if config.downlink {
        let d = downlink.clone();
        let sub = zenoh
            .declare_subscriber(keys.occupancy_frame())
            .callback(move |s| d.receive(&s.payload().to_bytes(), unix_now_ns()))
            .await
            .map_err(zerr)?;
        Some(sub)
    } else {
        None
    };
    let token = zenoh.liveliness().declare_token(keys.alive_robot(id)).await.map_err(zerr)?;

    let start_s = (base_wall_ns - epoch) as f64 / 1e9;
    let end_s = config.duration_s.map_or(f64::INFINITY, |d| start_s + d);
    let instant_of = |t_s: f64| {
        let ahead_ns = epoch + seconds_to_ns(t_s) - base_wall_ns;
        base_instant + Duration::from_nanos(ahead_ns.max(0) as u64)
    };
    let mut report = AgentReport { robot_id: id, ..Default::default() };
    let encode_errors = AtomicU64::new(0);
    let outgoing: Box<dyn Iterator<Item = Outgoing> + Send + '_> = match &source {
        Source::Sim(session) => {
            tracing::info!(
                robot = id,
                layout = %session.spec().layout.name,
                scenario = %session.spec().scenario,
                seed = session.spec().seed,
                run_id = format_args!("{run_id:#018x}"),
                radar = %keys.radar(id),
                "agent started at session time {start_s:.3} s"
            );
            let build = MessageBuilder { session, clock, epoch_unix_ns: epoch, run_id };
            let (mut radar_seq, mut pose_seq) = (0u64, 0u64);
            let encode_errors = &encode_errors;
            let period_ns = seconds_to_ns(session.spec().radar.frame_period_s());
            let mut timeline = session.timeline(id, start_s, end_s);
            let (align, alignment) = (config.align_phase, alignment.clone());
            let (mut last_s, mut checked_s) = (start_s, f64::NAN);
            let events = std::iter::from_fn(move || {
                // once per upcoming radar frame (the pose events between frames change nothing)
                let next_s = timeline.next_radar_s();
                let told = if align && next_s != checked_s {
                    checked_s = next_s;
                    *alignment.lock().unwrap_or_else(|e| e.into_inner())
                } else {
                    None
                };
                if let Some(shift_s) =
                    told.and_then(|a| a.radar_shift_s(next_s, build.stamp(next_s), last_s, period_ns))
                {
                    timeline.shift_radar(shift_s);
                }
                let next = timeline.next()?;
                last_s = next.0;
                Some(next)
            });
            Box::new(events.filter_map(move |(t_s, event)| {
                // the message is built before it is due, so the wait absorbs the simulation time
                let due = instant_of(t_s);
                match event {
                    Event::Radar(k) => match build.radar_at(id, k, t_s, radar_seq, codec) {
                        Ok(frame) => {
                            radar_seq += 1;
                            let (points, bytes) = (frame.point_count, wire::encode(&frame));
                            Some(Outgoing { due, radar: true, bytes, points, position_m: None, judge_at_s: Some(t_s) })
                        }
                        Err(e) => {
                            encode_errors.fetch_add(1, Ordering::Relaxed);
                            tracing::warn!(robot = id, frame = k, "radar frame not encodable: {e}");
                            None
                        }
                    },
                    Event::Pose(k) => {
                        let pose = build.pose(id, k, pose_seq);
                        pose_seq += 1;
                        let position_m = Some([pose.x_m, pose.y_m]);
                        let bytes = wire::encode(&pose);
                        Some(Outgoing { due, radar: false, bytes, points: 0, position_m, judge_at_s: None })
                    }
                }
            }))
        }
        Source::Replay(replay) => {
            tracing::info!(
                robot = id,
                messages = replay.messages.len(),
                torn_tail_bytes = replay.torn_tail_bytes,
                radar = %keys.radar(id),
                "agent replaying a recording"
            );
            let end_ns = config.duration_s.map_or(i64::MAX, seconds_to_ns);
            Box::new(replay.messages.iter().take_while(move |m| m.after_ns <= end_ns).map(move |m| Outgoing {
                due: base_instant + Duration::from_nanos(m.after_ns.max(0) as u64),
                radar: m.radar,
                bytes: m.bytes.clone(),
                points: m.points,
                position_m: m.position_m,
                judge_at_s: None,
            }))
        }
    };
    let truth = match &source {
        Source::Sim(session) if config.downlink => Some(GroundTruth::new(session, id, epoch)),
        _ => None,
    };
    tokio::pin!(shutdown);
    for out in outgoing {
        if out.radar {
            report.radar_frames += 1;
            report.radar_points += u64::from(out.points);
            report.radar_bytes += out.bytes.len() as u64;
        } else {
            report.poses += 1;
        }
        if let Some([x, y]) = out.position_m {
            downlink.set_position(x, y);
        }
        tokio::select! {
            _ = wait_until(out.due, out.radar) => {}
            _ = &mut shutdown => break,
        }
        report.max_lateness = report.max_lateness.max(Instant::now().saturating_duration_since(out.due));
        let publisher = if out.radar { &radar_pub } else { &pose_pub };
        if let Err(e) = publisher.put(out.bytes).await {
            report.publish_errors += 1;
            tracing::warn!(robot = id, "publish failed: {e}");
        }
        if let (Some(t_s), Some(truth)) = (out.judge_at_s, &truth) {
            truth.judge(&downlink, t_s);
        }
    }
    report.encode_errors = encode_errors.load(Ordering::Relaxed);

    // leave cleanly: the token's disappearance tells the server this robot is gone
    token.undeclare().await.map_err(zerr)?;
    clock_queryable.undeclare().await.map_err(zerr)?;
    if let Some(sub) = occupancy_sub {
        sub.undeclare().await.map_err(zerr)?;
    }
    report.downlink = downlink.report();
    report.clock_replies = replies.load(Ordering::Relaxed);
    report.clock_rejected = rejected.load(Ordering::Relaxed);
    tracing::info!(
        robot = id,
        radar_frames = report.radar_frames,
        poses = report.poses,
        clock_replies = report.clock_replies,
        occupancy_frames = report.downlink.frames,
        downlink_p99_us = report.downlink.latency.p99_ns / 1000,
        max_lateness_us = report.max_lateness.as_micros() as u64,
        "agent stopped"
    );
    Ok(report)
}

/// How long before a precise deadline the timer hands over to yielding: tokio's timer wheel
/// has 1 ms ticks and rounds up, so a plain sleep is up to a tick late.
const SPIN_MARGIN: Duration = Duration::from_micros(1200);

/// Sleeps until `due`; when `precise`, sleeps to just before it and yields until it passes,
/// so radar frames leave within microseconds of their capture time.
async fn wait_until(due: Instant, precise: bool) {
    if !precise {
        return tokio::time::sleep_until(due).await;
    }
    if let Some(early) = due.checked_sub(SPIN_MARGIN) {
        tokio::time::sleep_until(early).await;
    }
    while Instant::now() < due {
        tokio::task::yield_now().await;
    }
}

/// A run id for an agent starting now: unique per start in practice (time, process, robot
/// and a per-process counter through splitmix64), never 0.
fn new_run_id(robot: u32) -> u64 {
    static STARTS: AtomicU64 = AtomicU64::new(0);
    let mut z = (unix_now_ns() as u64)
        ^ (u64::from(std::process::id()) << 32)
        ^ (u64::from(robot) << 16)
        ^ STARTS.fetch_add(1, Ordering::Relaxed).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    (z ^ (z >> 31)).max(1)
}

/// NTP-style: stamp t2 on arrival and t3 just before replying, both in the agent's clock; the
/// answer names the agent's run. Returns what the request announced, if it did.
fn answer_clock_sync(
    id: u32,
    run_id: u64,
    clock: &ClockModel,
    query: &zenoh::query::Query,
    replies: &AtomicU64,
    rejected: &AtomicU64,
) -> Option<Alignment> {
    let t2 = clock.local_ns(unix_now_ns());
    let request = query.payload().map(|p| p.to_bytes()).ok_or("missing payload").and_then(|b| {
        wire::decode_clock_request(&b).map_err(|e| {
            tracing::debug!(robot = id, "clock-sync request rejected: {e}");
            "malformed ClockSyncRequest"
        })
    });
    let mut announced = None;
    let result = match request {
        Ok(req) => {
            announced = Alignment::announced(&req);
            let t3 = clock.local_ns(unix_now_ns());
            let resp = ClockSyncResponse {
                header: Some(wire::run_header(id, run_id, req.seq, t3)),
                server_send_ns: req.server_send_ns,
                robot_receive_ns: t2,
                robot_transmit_ns: t3,
            };
            replies.fetch_add(1, Ordering::Relaxed);
            query.reply(query.key_expr().clone(), wire::encode(&resp)).wait()
        }
        Err(why) => {
            rejected.fetch_add(1, Ordering::Relaxed);
            query.reply_err(why).wait()
        }
    };
    if let Err(e) = result {
        tracing::debug!(robot = id, "clock-sync reply failed: {e}");
    }
    announced
}
