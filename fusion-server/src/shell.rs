//! The live server: a thin async shell around [`fusion_core::server::FusionServer`].
//!
//! One task owns the core. Zenoh callbacks (radar, pose, liveliness, stats queries) and the
//! clock-sync task only send [`Input`]s into a bounded channel; the task feeds them to the core
//! with the server clock's `now`, sleeps until the core's `poll_timeout`, publishes a
//! `GraphSummary` per fusion cycle and answers stats queries. A full channel drops the input
//! and counts it (`overload`), so a flood cannot grow memory.

use std::collections::BTreeMap;
use std::future::Future;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use tokio::sync::mpsc;
use tokio::time::Instant;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::SampleKind;

use cpml_proto::v1::{self, ClockSyncRequest};
use cpml_proto::{wire, SCHEMA_VERSION};
use fusion_core::clock_sync::Exchange;
use fusion_core::server::{Cycle, FusionServer, ServerCounters, Stage, Stopwatch};
use fusion_core::stats::{LatencyStats, Percentiles};

use crate::config::{ConfigError, FusionServerConfig};
use crate::map_service::{map_task, offer, MapCounts, MapInput, MAP_QUEUE};
use cpml_recording::{Direction, RecordingSink};

/// Samples kept per latency (memory stays flat).
const LATENCY_WINDOW: usize = 8192;
/// Inputs buffered between Zenoh and the core.
const CHANNEL_CAPACITY: usize = 4096;

/// Why the server stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// Invalid configuration.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The core refused the configuration.
    #[error("{0}")]
    Core(String),
    /// Zenoh refused a declaration.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The recording file could not be opened.
    #[error("record: {0}")]
    Recording(#[from] cpml_recording::RecordingError),
}

/// What reaches the core task.
enum Input {
    Radar { now_ns: i64, key_robot: Option<u32>, bytes: Vec<u8> },
    Pose { now_ns: i64, key_robot: Option<u32>, bytes: Vec<u8> },
    Clock { robot: u32, exchange: Exchange },
    Alive { robot: u32, alive: bool },
    Stats(zenoh::query::Query),
}

/// What the server did, returned when it stops.
#[derive(Debug, Clone, Default)]
pub struct ServerReport {
    /// The core's counters.
    pub counters: ServerCounters,
    /// Pairing counters.
    pub pairing: fusion_core::pairing::PairingStats,
    /// Latency percentiles by name (stages, agent_to_server, sync_wait, end_to_end).
    pub latency: BTreeMap<&'static str, Percentiles>,
    /// Final clock estimates: robot → (offset ns at stop, drift ppm, residual ns).
    pub clocks: BTreeMap<u32, (f64, f64, f64)>,
    /// Inputs dropped because the core could not keep up.
    pub overload: u64,
    /// Clock-sync requests that got no valid answer.
    pub clock_failures: u64,
    /// Graph summaries published.
    pub published: u64,
    /// Nodes per cycle (current frame), for reports.
    pub nodes: Vec<u32>,
    /// The multi-robot cycle with the most current-frame nodes, for pictures.
    pub snapshot: Option<Cycle>,
    /// The occupancy model's name, if one ran.
    pub model: Option<String>,
    /// Occupancy frames published.
    pub occupancy_published: u64,
    /// Cycles the model failed on (logged; the graph summary still went out).
    pub inference_failures: u64,
    /// Cycles not given to the model because it was still busy with earlier ones.
    pub inference_dropped: u64,
    /// The model's predictions against the labeller's geometric ground truth, current-frame
    /// voxels of every cycle.
    pub online: fusion_core::stats::Confusion,
    /// What the occupancy map did.
    pub map: MapCounts,
    /// Records written and dropped, when recording.
    pub recording: Option<(u64, u64)>,
}

/// Wall-clock time, ns since the Unix epoch: the server clock.
pub fn unix_now_ns() -> i64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos() as i64).unwrap_or(0)
}

/// Times the core's stages with the real clock.
struct StageTimer<'a> {
    last: std::time::Instant,
    latency: &'a mut BTreeMap<&'static str, LatencyStats>,
    total_ns: i64,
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
        record(self.latency, name, ns);
    }
}

fn record(latency: &mut BTreeMap<&'static str, LatencyStats>, name: &'static str, ns: i64) {
    latency.entry(name).or_insert_with(|| LatencyStats::new(LATENCY_WINDOW)).record(ns);
}

/// Runs the server on `zenoh` until `shutdown` completes.
pub async fn run(
    config: &FusionServerConfig,
    zenoh: &zenoh::Session,
    shutdown: impl Future<Output = ()>,
) -> Result<ServerReport, ServerError> {
    let core_config = config.core_config()?;
    let keys = config.keys()?;
    let robots = core_config.robots.clone();
    let model = config.model.load(core_config.graph.window)?;
    let voxel_m = core_config.graph.voxel_m;
    let core = FusionServer::new(core_config).map_err(ServerError::Core)?;
    let zerr = |e: zenoh::Error| ServerError::Zenoh(e.to_string());
    let (recorder, recorder_thread) = match &config.record {
        Some(path) => {
            let (sink, thread) = RecordingSink::spawn(cpml_recording::Recorder::open(path)?)?;
            tracing::info!(file = %path.display(), "recording what the server receives and publishes");
            (Some(sink), Some(thread))
        }
        None => (None, None),
    };
    let (tx, mut rx) = mpsc::channel::<Input>(CHANNEL_CAPACITY);
    let overload = Arc::new(AtomicU64::new(0));

    let mut subscribers = Vec::new();
    for radar in [true, false] {
        let (tx, overload, k, recorder) = (tx.clone(), overload.clone(), keys.clone(), recorder.clone());
        let key = keys.all_robots(if radar { "radar" } else { "pose" });
        subscribers.push(
            zenoh
                .declare_subscriber(key)
                .callback(move |s| {
                    let (now_ns, key_robot, bytes) =
                        (unix_now_ns(), k.robot_id_of(s.key_expr().as_str()), s.payload().to_bytes().into_owned());
                    if let Some(r) = &recorder {
                        r.record(Direction::Received, now_ns, s.key_expr().as_str(), &bytes);
                    }
                    let input = if radar {
                        Input::Radar { now_ns, key_robot, bytes }
                    } else {
                        Input::Pose { now_ns, key_robot, bytes }
                    };
                    if tx.try_send(input).is_err() {
                        overload.fetch_add(1, Ordering::Relaxed);
                    }
                })
                .await
                .map_err(zerr)?,
        );
    }
    let alive = {
        let (tx, k) = (tx.clone(), keys.clone());
        zenoh
            .liveliness()
            .declare_subscriber(keys.alive_robots())
            .history(true)
            .callback(move |s| {
                if let Some(robot) = k.robot_id_of(s.key_expr().as_str()) {
                    let _ = tx.try_send(Input::Alive { robot, alive: s.kind() == SampleKind::Put });
                }
            })
            .await
            .map_err(zerr)?
    };
    let stats_queryable = {
        let tx = tx.clone();
        zenoh
            .declare_queryable(keys.server_stats())
            .callback(move |q| {
                let _ = tx.try_send(Input::Stats(q));
            })
            .await
            .map_err(zerr)?
    };
    let graph_pub = zenoh
        .declare_publisher(keys.server_graph())
        .priority(Priority::DataHigh)
        .congestion_control(CongestionControl::Drop)
        .express(true)
        .await
        .map_err(zerr)?;
    let occupancy_pub = zenoh
        .declare_publisher(keys.occupancy_frame())
        .priority(Priority::DataHigh)
        .congestion_control(CongestionControl::Drop)
        .express(true)
        .await
        .map_err(zerr)?;
    let map_counts: Shared<MapCounts> = Arc::default();
    let (map_tx, map_queryable, map_worker) = if config.map.enabled {
        let map = occupancy_map::OccupancyMap::new(config.map, voxel_m)
            .map_err(|e| ConfigError::Invalid { field: e.field, message: e.message })?;
        let (tx, rx) = mpsc::channel(MAP_QUEUE);
        let queryable = {
            let (tx, counts) = (tx.clone(), map_counts.clone());
            zenoh
                .declare_queryable(keys.occupancy_map())
                .callback(move |q| offer(&tx, MapInput::Query(q), &counts))
                .await
                .map_err(zerr)?
        };
        (Some(tx), Some(queryable), Some(tokio::spawn(map_task(map, rx, map_counts.clone()))))
    } else {
        (None, None, None)
    };
    let token = zenoh.liveliness().declare_token(keys.alive_server()).await.map_err(zerr)?;

    let clock_failures = Arc::new(AtomicU64::new(0));
    let interval = Duration::from_secs_f64(config.clock_sync_interval_ms / 1e3);
    let sync_task = tokio::spawn(clock_sync_loop(
        zenoh.clone(),
        keys.clone(),
        robots.clone(),
        interval,
        tx.clone(),
        clock_failures.clone(),
    ));
    drop(tx);
    tracing::info!(
        robots = ?robots,
        stats = %keys.server_stats(),
        graphs = %keys.server_graph(),
        occupancy = %keys.occupancy_frame(),
        map = %if map_tx.is_some() { keys.occupancy_map() } else { "off".into() },
        model = model.as_ref().map_or("none", |m| m.name()),
        "fusion server started"
    );

    let started = unix_now_ns();
    let (base_instant, base_ns) = (Instant::now(), unix_now_ns());
    let instant_of = |t_ns: i64| base_instant + Duration::from_nanos((t_ns - base_ns).max(0) as u64);
    tokio::pin!(shutdown);
    let report = ServerReport { model: model.as_ref().map(|m| m.name().to_owned()), ..Default::default() };
    let latency = Arc::new(std::sync::Mutex::new(BTreeMap::new()));
    let occupancy = Arc::new(std::sync::Mutex::new(OccupancyCounts::default()));
    let (cycle_tx, worker) = match model {
        Some(model) => {
            let (tx, rx) = mpsc::channel(INFERENCE_QUEUE);
            let context = WorkerContext {
                model: Arc::new(model),
                robots: robots.clone(),
                voxel_m,
                latency: latency.clone(),
                counts: occupancy.clone(),
                map: map_tx.clone().map(|tx| (tx, map_counts.clone())),
                recorder: recorder.clone(),
                key: keys.occupancy_frame(),
            };
            (Some(tx), Some(tokio::spawn(occupancy_worker(context, rx, occupancy_pub))))
        }
        None => (None, None),
    };
    let mut state = State {
        core,
        cycle_tx,
        latency: latency.clone(),
        occupancy: occupancy.clone(),
        report,
        started,
        overload: overload.clone(),
        map: map_counts.clone(),
        recorder,
        graph_key: keys.server_graph(),
    };
    loop {
        let deadline = state.core.poll_timeout().map(instant_of);
        tokio::select! {
            input = rx.recv() => match input {
                Some(input) => state.handle(input).await,
                None => break,
            },
            _ = async { match deadline { Some(d) => tokio::time::sleep_until(d).await, None => std::future::pending().await } } => {
                state.core.handle_timeout(unix_now_ns());
            }
            _ = &mut shutdown => break,
        }
        state.publish_cycles(&graph_pub).await;
    }

    // shutdown: take no new inputs, process what is queued, let waiting frames pass their
    // deadline, publish the last cycles — nothing accepted is lost
    sync_task.abort();
    drop((subscribers, alive, stats_queryable));
    while let Ok(input) = rx.try_recv() {
        state.handle(input).await;
    }
    state.core.handle_timeout(unix_now_ns() + (config.fusion_deadline_ms * 1e6) as i64);
    state.publish_cycles(&graph_pub).await;
    let State { core, mut report, cycle_tx, recorder, .. } = state;
    drop(cycle_tx); // the worker finishes the queued cycles, then stops
    if let Some(worker) = worker {
        if let Err(e) = worker.await {
            tracing::warn!("the occupancy worker failed: {e}");
        }
    }
    drop((map_tx, map_queryable)); // the map takes the last frames, then stops
    if let Some(map_worker) = map_worker {
        if let Err(e) = map_worker.await {
            tracing::warn!("the occupancy map task failed: {e}");
        }
    }
    report.map = *lock(&map_counts);
    if let Some(r) = &recorder {
        report.recording =
            Some((r.counts().written.load(Ordering::Relaxed), r.counts().dropped.load(Ordering::Relaxed)));
    }
    if let Some(r) = recorder {
        r.stop(); // the writer thread drains its queue, syncs and ends
    }
    if let Some(thread) = recorder_thread {
        if tokio::task::spawn_blocking(move || thread.join()).await.is_err() {
            tracing::warn!("the recording thread failed");
        }
    }
    token.undeclare().await.map_err(zerr)?;
    let counts = *occupancy.lock().unwrap_or_else(|e| e.into_inner());
    report.occupancy_published = counts.published;
    report.inference_failures = counts.failures;
    report.inference_dropped = counts.dropped;
    report.online = counts.online;
    let latency = latency.lock().unwrap_or_else(|e| e.into_inner());
    report.counters = core.counters().clone();
    report.pairing = core.pairing();
    report.latency = latency.iter().map(|(k, v)| (*k, v.percentiles())).collect();
    let now = unix_now_ns();
    report.clocks = robots
        .iter()
        .filter_map(|r| core.clock_estimate(*r).map(|e| (*r, (e.offset_at(now), e.drift_ppm, e.residual_ns))))
        .collect();
    report.overload = overload.load(Ordering::Relaxed);
    report.clock_failures = clock_failures.load(Ordering::Relaxed);
    tracing::info!(cycles = report.counters.cycles, published = report.published, "fusion server stopped");
    Ok(report)
}

/// Cycles waiting for the model; beyond this the core does not wait, it drops (counted).
const INFERENCE_QUEUE: usize = 8;

/// What the occupancy worker counts (read by stats queries and the final report).
#[derive(Debug, Clone, Copy, Default)]
struct OccupancyCounts {
    published: u64,
    failures: u64,
    dropped: u64,
    online: fusion_core::stats::Confusion,
}

pub(crate) type Shared<T> = Arc<std::sync::Mutex<T>>;

/// Locks, ignoring poisoning: the data are counters, valid after any panic elsewhere.
pub(crate) fn lock<T>(m: &std::sync::Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// What the core task owns.
struct State {
    core: FusionServer,
    /// Cycles to the occupancy worker (none without a model).
    cycle_tx: Option<mpsc::Sender<(Cycle, i64)>>,
    latency: Shared<BTreeMap<&'static str, LatencyStats>>,
    occupancy: Shared<OccupancyCounts>,
    report: ServerReport,
    started: i64,
    overload: Arc<AtomicU64>,
    map: Shared<MapCounts>,
    recorder: Option<RecordingSink>,
    graph_key: String,
}

/// What the occupancy worker needs.
struct WorkerContext {
    model: Arc<crate::occupancy::OccupancyModel>,
    /// Robot ids in slot order (sorted), as the graph's per-robot features.
    robots: Vec<u32>,
    voxel_m: f64,
    latency: Shared<BTreeMap<&'static str, LatencyStats>>,
    counts: Shared<OccupancyCounts>,
    /// Where published frames go next: the map task (none when the map is off).
    map: Option<(mpsc::Sender<MapInput>, Shared<MapCounts>)>,
    recorder: Option<RecordingSink>,
    /// The occupancy frame key (for the recording).
    key: String,
}

/// Runs the model on each cycle in order (on tokio's blocking pool, so the core task keeps
/// taking radar frames and pairing them while a graph is being classified) and publishes
/// the `OccupancyFrame`.
async fn occupancy_worker(
    cx: WorkerContext,
    mut cycles: mpsc::Receiver<(Cycle, i64)>,
    publisher: zenoh::pubsub::Publisher<'static>,
) {
    while let Some((cycle, preprocessing_ns)) = cycles.recv().await {
        let model = cx.model.clone();
        let ran = tokio::task::spawn_blocking(move || {
            let started = std::time::Instant::now();
            let probabilities = model.probabilities(&cycle);
            (cycle, probabilities, started.elapsed().as_nanos() as i64)
        })
        .await;
        let Ok((cycle, probabilities, inference_ns)) = ran else {
            lock(&cx.counts).failures += 1;
            continue;
        };
        let probabilities = match probabilities {
            Ok(p) => p,
            Err(e) => {
                lock(&cx.counts).failures += 1;
                tracing::warn!(cycle = cycle.index, "occupancy model failed: {e}");
                continue;
            }
        };
        let timing = crate::occupancy::FrameTiming { preprocessing_ns, inference_ns, published_ns: unix_now_ns() };
        let frame = crate::occupancy::frame_message(&cycle, &probabilities, &cx.robots, cx.voxel_m, &cx.model, &timing);
        let bytes = wire::encode(&frame);
        if let Some(r) = &cx.recorder {
            r.record(Direction::Published, timing.published_ns, &cx.key, &bytes);
        }
        let sent = publisher.put(bytes).await;
        let published = unix_now_ns();
        {
            let mut latency = lock(&cx.latency);
            record(&mut latency, "inference", inference_ns);
            if let Some(newest) = cycle.sources.iter().map(|s| s.server_timestamp_ns).max() {
                record(&mut latency, "end_to_end", published - newest);
            }
        }
        {
            let mut counts = lock(&cx.counts);
            crate::occupancy::score(&mut counts.online, &cycle, &probabilities, cx.model.threshold());
            match sent {
                Ok(()) => counts.published += 1,
                Err(e) => tracing::warn!("publishing an occupancy frame failed: {e}"),
            }
        }
        if let Some((tx, map_counts)) = &cx.map {
            offer(tx, MapInput::Frame(frame), map_counts);
        }
    }
}

impl State {
    async fn handle(&mut self, input: Input) {
        let core = &mut self.core;
        match input {
            Input::Radar { now_ns, key_robot, bytes } => {
                if let Err(e) = core.handle_radar(now_ns, key_robot, &bytes) {
                    tracing::debug!("radar frame rejected: {e}");
                }
            }
            Input::Pose { now_ns, key_robot, bytes } => {
                if let Err(e) = core.handle_pose(now_ns, key_robot, &bytes) {
                    tracing::debug!("pose rejected: {e}");
                }
            }
            Input::Clock { robot, exchange } => core.handle_clock_exchange(robot, exchange),
            Input::Alive { robot, alive: true } => core.handle_robot_alive(robot),
            Input::Alive { robot, alive: false } => {
                tracing::info!(robot, "robot gone: fusing the others without waiting for it");
                core.handle_robot_gone(unix_now_ns(), robot);
            }
            Input::Stats(q) => {
                let overload = self.overload.load(Ordering::Relaxed);
                let counts = *lock(&self.occupancy);
                let map = *lock(&self.map);
                let recording = self.recorder.as_ref().map(RecordingSink::counts);
                let stats = stats_message(core, &lock(&self.latency), &counts, &map, recording, self.started, overload);
                if let Err(e) = q.reply(q.key_expr().clone(), wire::encode(&stats)).await {
                    tracing::debug!("stats reply failed: {e}");
                }
            }
        }
    }

    /// Processes every ready fusion set: publishes its summary and hands the cycle to the
    /// occupancy worker (or, without a model, records its end-to-end latency here).
    async fn publish_cycles(&mut self, graph_pub: &zenoh::pubsub::Publisher<'_>) {
        loop {
            let (cycle, preprocessing_ns) = {
                let mut latency = lock(&self.latency);
                let mut timer = StageTimer { last: std::time::Instant::now(), latency: &mut latency, total_ns: 0 };
                let Some(cycle) = self.core.poll_cycle(&mut timer) else { break };
                let preprocessing_ns = timer.total_ns;
                record(&mut latency, "preprocessing", preprocessing_ns);
                for s in &cycle.sources {
                    record(&mut latency, "agent_to_server", s.received_ns - s.server_timestamp_ns);
                }
                record(&mut latency, "sync_wait", cycle.sync_wait_ns);
                (cycle, preprocessing_ns)
            };
            let summary = summary_message(&cycle, preprocessing_ns);
            let bytes = wire::encode(&summary);
            if let Some(r) = &self.recorder {
                let published_ns = summary.header.as_ref().map_or_else(unix_now_ns, |h| h.source_timestamp_ns);
                r.record(Direction::Published, published_ns, &self.graph_key, &bytes);
            }
            match graph_pub.put(bytes).await {
                Ok(()) => self.report.published += 1,
                Err(e) => tracing::warn!("publishing a graph summary failed: {e}"),
            }
            let report = &mut self.report;
            report.nodes.push(cycle.graph.current_nodes as u32);
            if !cycle.single_robot
                && report.snapshot.as_ref().is_none_or(|s| cycle.graph.current_nodes > s.graph.current_nodes)
            {
                report.snapshot = Some(cycle.clone());
            }
            if report.nodes.len() > 100_000 {
                report.nodes.drain(..50_000);
            }
            match &self.cycle_tx {
                Some(tx) => {
                    if let Err(e) = tx.try_send((cycle, preprocessing_ns)) {
                        lock(&self.occupancy).dropped += 1;
                        if let mpsc::error::TrySendError::Full((cycle, _)) = e {
                            tracing::debug!(cycle = cycle.index, "the model is behind: cycle not classified");
                        }
                    }
                }
                None => {
                    let published = unix_now_ns();
                    if let Some(newest) = cycle.sources.iter().map(|s| s.server_timestamp_ns).max() {
                        record(&mut lock(&self.latency), "end_to_end", published - newest);
                    }
                }
            }
        }
    }
}

/// Every `interval`, one NTP-style exchange with each robot's clock queryable.
async fn clock_sync_loop(
    zenoh: zenoh::Session,
    keys: cpml_proto::keys::Keys,
    robots: Vec<u32>,
    interval: Duration,
    tx: mpsc::Sender<Input>,
    failures: Arc<AtomicU64>,
) {
    let mut seq = 0u64;
    let mut tick = tokio::time::interval(interval);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        for &robot in &robots {
            seq += 1;
            let t1 = unix_now_ns();
            let request = ClockSyncRequest { schema_version: SCHEMA_VERSION, seq, server_send_ns: t1 };
            let exchange = async {
                let replies =
                    zenoh.get(keys.clock(robot)).payload(wire::encode(&request)).timeout(interval).await.ok()?;
                let reply = replies.recv_async().await.ok()?;
                let t4 = unix_now_ns();
                let resp = wire::decode_clock_response(&reply.result().ok()?.payload().to_bytes()).ok()?;
                (resp.server_send_ns == t1 && resp.header.as_ref()?.robot_id == robot).then_some(Exchange {
                    t1,
                    t2: resp.robot_receive_ns,
                    t3: resp.robot_transmit_ns,
                    t4,
                })
            };
            match exchange.await {
                Some(exchange) => {
                    if tx.send(Input::Clock { robot, exchange }).await.is_err() {
                        return;
                    }
                }
                None => {
                    failures.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
    }
}

fn summary_message(cycle: &Cycle, preprocessing_ns: i64) -> v1::GraphSummary {
    let mut class_points = vec![0u32; 5];
    for c in &cycle.labels {
        class_points[*c as usize] += 1;
    }
    let published_ns = unix_now_ns();
    let timing = crate::occupancy::FrameTiming { preprocessing_ns, inference_ns: 0, published_ns };
    v1::GraphSummary {
        header: Some(wire::header(0, cycle.index, published_ns)),
        fusion_cycle: cycle.index,
        sources: crate::occupancy::source_frames(cycle),
        single_robot: cycle.single_robot,
        nodes: cycle.graph.nodes() as u32,
        current_nodes: cycle.graph.current_nodes as u32,
        edges: cycle.graph.edges() as u64,
        features: cycle.graph.num_features as u32,
        points: cycle.points.len() as u32,
        class_points,
        latency: Some(crate::occupancy::latency_breakdown(cycle, &timing)),
    }
}

fn stats_message(
    core: &FusionServer,
    latency: &BTreeMap<&'static str, LatencyStats>,
    occupancy: &OccupancyCounts,
    map: &MapCounts,
    recording: Option<&cpml_recording::RecordingCounts>,
    started: i64,
    overload: u64,
) -> v1::ServerStats {
    let c = core.counters();
    let p = core.pairing();
    let mut counters: std::collections::HashMap<String, u64> = [
        ("radar_frames", c.radar_frames),
        ("poses", c.poses),
        ("clock_exchanges", c.clock_exchanges),
        ("cycles", c.cycles),
        ("paired_sets", p.paired_sets),
        ("paired_frames", p.paired_frames),
        ("single_sets", p.single_sets),
        ("late", p.late),
        ("pairing_duplicates", p.duplicates),
        ("dropped_unpaired", p.dropped),
        ("out_of_span", c.out_of_span),
        ("self_detections", c.self_detections),
        ("overload", overload),
        ("occupancy_frames", occupancy.published),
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
        rejected: c.rejected.iter().map(|(k, v)| ((*k).to_owned(), *v)).collect(),
        latency: latency
            .iter()
            .map(|(stage, s)| {
                let p = s.percentiles();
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
    }
}
