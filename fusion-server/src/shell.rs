//! The live server: a thin async shell around [`fusion_core::server::FusionServer`], in the
//! three steps of a server that drains: [`Server::declare`] (subscribers, queryables,
//! publishers, the map, the occupancy worker, clock sync), [`Server::serve`] (one task owns
//! the core until the shutdown signal) and the drain inside it (no new inputs, the queued ones
//! processed, waiting frames passed their deadline, every accepted cycle classified and
//! integrated, tasks ended by closing their queues or by the shutdown signal — none aborted).
//!
//! Zenoh callbacks (radar, pose, stats queries) and the clock-sync task only send [`Input`]s
//! into a bounded channel; the task feeds them to the core with the server clock's `now`,
//! sleeps until the core's `poll_timeout`, publishes a `GraphSummary` per fusion cycle and
//! answers stats queries. A full channel drops the input and counts it by kind
//! (`overload_<input>`), so a flood cannot grow memory; a payload larger than any valid
//! message of its key's type is counted as `oversize` and never copied. Liveliness changes
//! take a path of their own that never drops one ([`AliveChanges`]).

use std::collections::BTreeMap;
use std::future::Future;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::mpsc;
use tokio::task::JoinHandle;
use tokio::time::Instant;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::query::Queryable;
use zenoh::sample::SampleKind;

use cpml_endpoint::{unix_now_ns, Shutdown};
use cpml_proto::keys::Keys;
use cpml_proto::wire;
use cpml_recording::{Direction, RecordingSink};
use cpml_stats::Percentiles;
use fusion_core::server::{Cycle, FusionServer, ServerCounters};

use crate::clock_sync::clock_sync_loop;
use crate::config::{ConfigError, FusionServerConfig};
use crate::map_service::{initial_map, map_task, offer, MapCounts, MapInput, SnapshotFileError, MAP_QUEUE};
use crate::messages;
use crate::regions::RegionTask;
use crate::ros2_bridge::Ros2Bridge;
use crate::shared::{lock, record, send_or_count, AliveChanges, Announcement, Input, Intake, Latencies, Shared};
use crate::worker::{occupancy_worker, OccupancyCounts, WorkerContext, INFERENCE_QUEUE};

/// Inputs buffered between Zenoh and the core.
const CHANNEL_CAPACITY: usize = 4096;

/// Why the server stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// Invalid configuration.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The core refused the configuration.
    #[error(transparent)]
    Core(#[from] fusion_core::server::ServerConfigError),
    /// Zenoh refused a declaration.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The recording file could not be opened.
    #[error("record: {0}")]
    Recording(#[from] cpml_recording::RecordingError),
    /// The map's snapshot file can be neither read nor written.
    #[error(transparent)]
    Snapshot(#[from] SnapshotFileError),
}

pub(crate) fn zenoh_error(e: zenoh::Error) -> ServerError {
    ServerError::Zenoh(e.to_string())
}

/// What the server did, returned when it stops.
#[derive(Debug, Clone, Default)]
pub struct ServerReport {
    /// The core's counters.
    pub counters: ServerCounters,
    /// Pairing counters.
    pub pairing: fusion_core::pairing::PairingStats,
    /// Latency percentiles over the whole run by name (stages, agent_to_server, sync_wait,
    /// inference, end_to_end).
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
    pub online: cpml_stats::Confusion,
    /// What the occupancy map did.
    pub map: MapCounts,
    /// Records written and dropped, when recording.
    pub recording: Option<(u64, u64)>,
}

/// Runs the server on `zenoh` until `shutdown` completes, then drains it.
pub async fn run(
    config: &FusionServerConfig,
    zenoh: &zenoh::Session,
    shutdown: impl Future<Output = ()>,
) -> Result<ServerReport, ServerError> {
    Server::declare(config, zenoh).await?.serve(shutdown).await
}

/// The map task and what feeds it.
struct MapService {
    tx: mpsc::Sender<MapInput>,
    _queryable: Queryable<()>,
    task: JoinHandle<()>,
}

/// A declared server: everything is in place, nothing has been processed yet.
pub struct Server {
    state: State,
    rx: mpsc::Receiver<Input>,
    /// Zenoh's inputs; dropped first at the drain, so no new input arrives.
    inputs: (Vec<Subscriber<()>>, Subscriber<()>, Queryable<()>),
    graph_pub: Publisher<'static>,
    tasks: Tasks,
    fusion_deadline_ns: i64,
    /// The regions owned, as the region task decides (None: no regions).
    owned: Option<tokio::sync::watch::Receiver<Vec<String>>>,
}

/// What runs beside the core task, ended one by one at the drain.
struct Tasks {
    map: Option<MapService>,
    worker: Option<JoinHandle<()>>,
    token: LivelinessToken,
    recorder_thread: Option<std::thread::JoinHandle<()>>,
    clock_sync: JoinHandle<()>,
    regions: Option<RegionTask>,
    /// Ends the server's own tasks (clock sync, regions) at the drain.
    shutdown: Shutdown,
    clock_failures: Arc<AtomicU64>,
}

impl Server {
    /// Validates `config` and declares the server on `zenoh`.
    pub async fn declare(config: &FusionServerConfig, zenoh: &zenoh::Session) -> Result<Server, ServerError> {
        let core_config = config.core_config()?;
        let keys = config.keys()?;
        let robots = core_config.robots.clone();
        let model = config.model.load(&core_config.graph, core_config.robots.len())?;
        let voxel_m = core_config.graph.voxel_m;
        let ownership = core_config.regions.clone();
        let core = FusionServer::new(core_config)?;
        let tasks_shutdown = Shutdown::new();
        let regions = match ownership.is_some() {
            true => {
                let id = zenoh.zid().to_string();
                Some(RegionTask::start(zenoh, &keys, &config.regions, id, tasks_shutdown.clone()).await?)
            }
            false => None,
        };
        let map_regions = ownership.zip(regions.as_ref().map(|r| r.owned.clone()));
        let (recorder, recorder_thread) = match &config.record {
            Some(path) => {
                let (sink, thread) = RecordingSink::spawn(cpml_recording::Recorder::open(path)?)?;
                tracing::info!(file = %path.display(), "recording what the server receives and publishes");
                (Some(sink), Some(thread))
            }
            None => (None, None),
        };
        let (tx, rx) = mpsc::channel::<Input>(CHANNEL_CAPACITY);
        let intake = Arc::new(Intake::default());
        let alive = Arc::new(AliveChanges::default());
        let inputs = declare_inputs(zenoh, &keys, &tx, &intake, &alive, &robots, recorder.as_ref()).await?;
        let publisher = |key: String| {
            zenoh
                .declare_publisher(key)
                .priority(Priority::DataHigh)
                .congestion_control(CongestionControl::Drop)
                .express(true)
        };
        let graph_pub = publisher(keys.server_graph()).await.map_err(zenoh_error)?;
        let occupancy_pub = publisher(keys.occupancy_frame()).await.map_err(zenoh_error)?;
        let ros2 = Ros2Bridge::declare(zenoh, &config.ros2, &robots).await?.map(Arc::new);
        let map_counts: Shared<MapCounts> = Arc::default();
        let map = match config.map.enabled {
            true => {
                let empty = occupancy_map::OccupancyMap::new(config.map, voxel_m)
                    .map_err(|e| ConfigError::Invalid { field: e.field, message: e.message })?;
                let map = initial_map(&config.map_snapshot, empty, &mut lock(&map_counts))?;
                let (tx, rx) = mpsc::channel(MAP_QUEUE);
                let queryable = {
                    let (tx, counts) = (tx.clone(), map_counts.clone());
                    zenoh
                        .declare_queryable(keys.occupancy_map())
                        .callback(move |q| offer(&tx, MapInput::Query(q), &counts))
                        .await
                        .map_err(zenoh_error)?
                };
                let task = tokio::spawn(map_task(
                    map,
                    rx,
                    map_counts.clone(),
                    config.map_snapshot.clone(),
                    ros2.clone(),
                    map_regions,
                ));
                Some(MapService { tx, _queryable: queryable, task })
            }
            false => None,
        };
        let token = zenoh.liveliness().declare_token(keys.alive_server()).await.map_err(zenoh_error)?;

        let clock_failures = Arc::new(AtomicU64::new(0));
        let announcement: Shared<Announcement> = Arc::default();
        let interval = Duration::from_secs_f64(config.clock_sync_interval_ms / 1e3);
        let clock_sync = tokio::spawn(clock_sync_loop(
            zenoh.clone(),
            keys.clone(),
            robots.clone(),
            interval,
            tx.clone(),
            clock_failures.clone(),
            announcement.clone(),
            tasks_shutdown.clone(),
        ));
        drop(tx);
        tracing::info!(
            robots = ?robots,
            stats = %keys.server_stats(),
            graphs = %keys.server_graph(),
            occupancy = %keys.occupancy_frame(),
            map = %if map.is_some() { keys.occupancy_map() } else { "off".into() },
            model = model.as_ref().map_or("none", |m| m.name()),
            regions = %describe_regions(&config.regions),
            "fusion server started"
        );

        let report = ServerReport { model: model.as_ref().map(|m| m.name().to_owned()), ..Default::default() };
        let latency: Shared<Latencies> = Arc::default();
        let occupancy: Shared<OccupancyCounts> = Arc::default();
        let (cycle_tx, worker) = match model {
            Some(model) => {
                let (tx, rx) = mpsc::channel(INFERENCE_QUEUE);
                let context = WorkerContext {
                    model: Arc::new(model),
                    robots: robots.clone(),
                    voxel_m,
                    latency: latency.clone(),
                    counts: occupancy.clone(),
                    map: map.as_ref().map(|m| (m.tx.clone(), map_counts.clone())),
                    recorder: recorder.clone(),
                    key: keys.occupancy_frame(),
                    ros2: ros2.clone(),
                };
                (Some(tx), Some(tokio::spawn(occupancy_worker(context, rx, occupancy_pub))))
            }
            None => (None, None),
        };
        let state = State {
            core,
            robots,
            cycle_tx,
            latency,
            occupancy,
            report,
            started: unix_now_ns(),
            intake,
            alive,
            map: map_counts,
            recorder,
            graph_key: keys.server_graph(),
            announcement,
            announce_phase: config.announce_phase,
            ros2,
        };
        let owned = regions.as_ref().map(|r| r.owned.clone());
        let tasks = Tasks {
            map,
            worker,
            token,
            recorder_thread,
            clock_sync,
            regions,
            shutdown: tasks_shutdown,
            clock_failures,
        };
        let fusion_deadline_ns = (config.fusion_deadline_ms * 1e6) as i64;
        Ok(Server { state, rx, inputs, graph_pub, tasks, fusion_deadline_ns, owned })
    }

    /// Feeds the core until `shutdown` completes (or every input source is gone), then drains.
    pub async fn serve(mut self, shutdown: impl Future<Output = ()>) -> Result<ServerReport, ServerError> {
        let (base_instant, base_ns) = (Instant::now(), unix_now_ns());
        let instant_of = |t_ns: i64| base_instant + Duration::from_nanos((t_ns - base_ns).max(0) as u64);
        tokio::pin!(shutdown);
        loop {
            let deadline = self.state.core.poll_timeout().map(instant_of);
            let alive = self.state.alive.clone();
            tokio::select! {
                input = self.rx.recv() => match input {
                    Some(input) => self.state.handle(input).await,
                    None => break,
                },
                _ = alive.ready() => self.state.apply_alive_changes(),
                changed = async { match self.owned.as_mut() { Some(rx) => rx.changed().await.is_ok(), None => std::future::pending().await } } => {
                    match (changed, self.owned.as_mut()) {
                        (true, Some(rx)) => {
                            let names = rx.borrow_and_update().clone();
                            self.state.core.set_owned_regions(&names);
                        }
                        _ => self.owned = None, // the region task ended: ownership stays as it is
                    }
                }
                _ = async { match deadline { Some(d) => tokio::time::sleep_until(d).await, None => std::future::pending().await } } => {
                    self.state.core.handle_timeout(unix_now_ns());
                }
                _ = &mut shutdown => break,
            }
            self.state.publish_cycles(&self.graph_pub).await;
        }
        self.drain().await
    }

    /// Takes no new inputs, processes what is queued, lets waiting frames pass their deadline,
    /// publishes the last cycles and lets every task finish its queue: nothing accepted is lost.
    async fn drain(self) -> Result<ServerReport, ServerError> {
        let Server { mut state, mut rx, inputs, graph_pub, tasks, fusion_deadline_ns, owned: _ } = self;
        let Tasks { map, worker, token, recorder_thread, clock_sync, regions, shutdown, clock_failures } = tasks;
        drop(inputs);
        shutdown.trigger();
        if clock_sync.await.is_err() {
            tracing::warn!("the clock-sync task failed");
        }
        if let Some(regions) = regions {
            regions.join().await; // its tokens go: a standby may take the regions now
        }
        while let Ok(input) = rx.try_recv() {
            state.handle(input).await;
        }
        state.apply_alive_changes();
        state.core.handle_timeout(unix_now_ns() + fusion_deadline_ns);
        state.publish_cycles(&graph_pub).await;
        let State { core, robots, mut report, cycle_tx, recorder, latency, occupancy, intake, map: map_counts, .. } =
            state;
        drop(cycle_tx); // the worker finishes the queued cycles, then stops
        if let Some(worker) = worker {
            if let Err(e) = worker.await {
                tracing::warn!("the occupancy worker failed: {e}");
            }
        }
        if let Some(MapService { tx, _queryable, task }) = map {
            drop((tx, _queryable)); // the map takes the last frames, then stops
            if let Err(e) = task.await {
                tracing::warn!("the occupancy map task failed: {e}");
            }
        }
        report.map = *lock(&map_counts);
        if let Some(r) = recorder {
            report.recording =
                Some((r.counts().written.load(Ordering::Relaxed), r.counts().dropped.load(Ordering::Relaxed)));
            r.stop(); // the writer thread drains its queue, syncs and ends
        }
        if let Some(thread) = recorder_thread {
            if tokio::task::spawn_blocking(move || thread.join()).await.is_err() {
                tracing::warn!("the recording thread failed");
            }
        }
        token.undeclare().await.map_err(zenoh_error)?;
        let counts = *lock(&occupancy);
        report.occupancy_published = counts.published;
        report.inference_failures = counts.failures;
        report.inference_dropped = counts.dropped;
        report.online = counts.online;
        report.counters = core.counters().clone();
        report.pairing = core.pairing();
        report.latency = lock(&latency).iter().map(|(k, v)| (*k, v.all_time())).collect();
        let now = unix_now_ns();
        report.clocks = robots
            .iter()
            .filter_map(|r| core.clock_estimate(*r).map(|e| (*r, (e.offset_at(now), e.drift_ppm, e.residual_ns))))
            .collect();
        report.overload = intake.overload_total();
        report.counters.rejected = intake.rejected(&report.counters.rejected);
        report.clock_failures = clock_failures.load(Ordering::Relaxed);
        tracing::info!(
            cycles = report.counters.cycles,
            published = report.published,
            occupancy = report.occupancy_published,
            inference_failures = report.inference_failures,
            "fusion server stopped"
        );
        Ok(report)
    }
}

/// The radar and pose subscribers, the liveliness subscriber and the stats queryable: each
/// only forwards to the core task (a full channel counts as overload, by input). A radar or
/// pose payload larger than any valid message is counted as `oversize` here, before it is
/// copied, recorded or queued.
async fn declare_inputs(
    zenoh: &zenoh::Session,
    keys: &Keys,
    tx: &mpsc::Sender<Input>,
    intake: &Arc<Intake>,
    alive_changes: &Arc<AliveChanges>,
    robots: &[u32],
    recorder: Option<&RecordingSink>,
) -> Result<(Vec<Subscriber<()>>, Subscriber<()>, Queryable<()>), ServerError> {
    let mut subscribers = Vec::new();
    for radar in [true, false] {
        let (tx, intake, k, recorder) = (tx.clone(), intake.clone(), keys.clone(), recorder.cloned());
        let key = keys.all_robots(if radar { "radar" } else { "pose" });
        let max_bytes = if radar { wire::MAX_RADAR_FRAME_BYTES } else { wire::MAX_POSE_BYTES };
        subscribers.push(
            zenoh
                .declare_subscriber(key)
                .callback(move |s| {
                    if s.payload().len() > max_bytes {
                        intake.oversize.fetch_add(1, Ordering::Relaxed);
                        return;
                    }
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
                    send_or_count(&tx, &intake, input);
                })
                .await
                .map_err(zenoh_error)?,
        );
    }
    let alive = {
        let (changes, k, intake, robots) = (alive_changes.clone(), keys.clone(), intake.clone(), robots.to_vec());
        zenoh
            .liveliness()
            .declare_subscriber(keys.alive_robots())
            .history(true)
            .callback(move |s| match k.robot_id_of(s.key_expr().as_str()).filter(|r| robots.contains(r)) {
                Some(robot) => changes.push(robot, s.kind() == SampleKind::Put),
                None => _ = intake.alive_ignored.fetch_add(1, Ordering::Relaxed),
            })
            .await
            .map_err(zenoh_error)?
    };
    let stats = {
        let (tx, intake) = (tx.clone(), intake.clone());
        zenoh
            .declare_queryable(keys.server_stats())
            .callback(move |q| send_or_count(&tx, &intake, Input::Stats(q)))
            .await
            .map_err(zenoh_error)?
    };
    Ok((subscribers, alive, stats))
}

/// What the core task owns.
struct State {
    core: FusionServer,
    robots: Vec<u32>,
    /// Cycles to the occupancy worker (none without a model).
    cycle_tx: Option<mpsc::Sender<(Cycle, i64)>>,
    latency: Shared<Latencies>,
    occupancy: Shared<OccupancyCounts>,
    report: ServerReport,
    started: i64,
    intake: Arc<Intake>,
    alive: Arc<AliveChanges>,
    map: Shared<MapCounts>,
    recorder: Option<RecordingSink>,
    graph_key: String,
    /// What the clock-sync requests tell the robots.
    announcement: Shared<Announcement>,
    announce_phase: bool,
    /// ROS 2 publication of accepted poses (when enabled).
    ros2: Option<Arc<Ros2Bridge>>,
}

impl State {
    /// Hands the core every pending liveliness change (of served robots only).
    fn apply_alive_changes(&mut self) {
        for (robot, alive) in self.alive.take() {
            match alive {
                true => self.core.handle_robot_alive(robot),
                false => {
                    tracing::info!(robot, "robot gone: fusing the others without waiting for it");
                    self.core.handle_robot_gone(unix_now_ns(), robot);
                }
            }
        }
    }

    async fn handle(&mut self, input: Input) {
        let core = &mut self.core;
        match input {
            Input::Radar { now_ns, key_robot, bytes } => {
                if let Err(e) = core.handle_radar(now_ns, key_robot, &bytes) {
                    tracing::debug!("radar frame rejected: {e}");
                }
            }
            Input::Pose { now_ns, key_robot, bytes } => match core.handle_pose(now_ns, key_robot, &bytes) {
                Ok(()) => {
                    if let (Some(ros2), Some(robot), Ok(pose)) = (&self.ros2, key_robot, wire::decode_pose(&bytes)) {
                        // in the server's clock, so every topic lines up in ROS 2
                        let stamp = pose.header.as_ref().map_or(now_ns, |h| h.source_timestamp_ns);
                        let stamp = core.clock_estimate(robot).map_or(now_ns, |e| e.to_server_ns(stamp));
                        ros2.publish_pose(robot, &pose, stamp).await;
                    }
                }
                Err(e) => tracing::debug!("pose rejected: {e}"),
            },
            Input::Clock { robot, run_id, exchange } => {
                core.handle_clock_exchange(robot, run_id, exchange);
                let now = unix_now_ns();
                let mut a = lock(&self.announcement);
                match core.clock_estimate(robot).filter(|_| core.run_id(robot) == Some(run_id)) {
                    Some(e) => a.offsets_ns.insert(robot, e.offset_at(now).round() as i64),
                    None => a.offsets_ns.remove(&robot),
                };
                a.cycle = core.cycle_phase().filter(|_| self.announce_phase);
                if core.phase_is_for(robot) {
                    a.phase_for.insert(robot);
                } else {
                    a.phase_for.remove(&robot);
                }
            }
            Input::Stats(q) => {
                let counts = *lock(&self.occupancy);
                let map = *lock(&self.map);
                let recording = self.recorder.as_ref().map(RecordingSink::counts);
                let stats = messages::stats_message(
                    core,
                    &lock(&self.latency),
                    &counts,
                    &map,
                    recording,
                    self.started,
                    &self.intake,
                );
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
                let now = unix_now_ns();
                let last = std::time::Instant::now();
                let mut timer = messages::StageTimer { last, at_ns: now, latency: &mut latency, total_ns: 0 };
                let Some(cycle) = self.core.poll_cycle(&mut timer) else { break };
                let preprocessing_ns = timer.total_ns;
                record(&mut latency, "preprocessing", now, preprocessing_ns);
                for s in cycle.sources.iter().filter(|s| !s.reused) {
                    record(&mut latency, "agent_to_server", now, s.received_ns - s.server_timestamp_ns);
                }
                record(&mut latency, "sync_wait", now, cycle.sync_wait_ns);
                (cycle, preprocessing_ns)
            };
            let summary = messages::summary_message(&cycle, preprocessing_ns);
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
                        record(&mut lock(&self.latency), "end_to_end", published, published - newest);
                    }
                }
            }
        }
    }
}

/// The start line's regions: `whole arena`, or `primary [west] standby [east]`.
fn describe_regions(regions: &crate::regions::RegionsConfig) -> String {
    match regions.area.is_empty() {
        true => "whole arena".into(),
        false => format!("primary {:?} standby {:?}", regions.primary, regions.standby),
    }
}
