//! What the server's tasks share: the inputs of the core task, counters behind a mutex, and
//! its latency figures.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

use tokio::sync::mpsc;

use cpml_stats::LatencyStats;
use fusion_core::clock_sync::Exchange;

/// What reaches the core task through its bounded channel. Liveliness changes take another
/// path ([`AliveChanges`]): they are never dropped.
pub(crate) enum Input {
    Radar { now_ns: i64, key_robot: Option<u32>, bytes: Vec<u8> },
    Pose { now_ns: i64, key_robot: Option<u32>, bytes: Vec<u8> },
    Clock { robot: u32, run_id: u64, exchange: Exchange },
    Stats(zenoh::query::Query),
}

impl Input {
    /// The input's name in the `overload_*` counters.
    fn kind(&self) -> usize {
        match self {
            Input::Radar { .. } => 0,
            Input::Pose { .. } => 1,
            Input::Clock { .. } => 2,
            Input::Stats(_) => 3,
        }
    }
}

/// Names of the inputs, by [`Input::kind`].
pub(crate) const INPUT_KINDS: [&str; 4] = ["radar", "pose", "clock", "stats"];

/// What the Zenoh callbacks refuse before the core sees it.
#[derive(Debug, Default)]
pub(crate) struct Intake {
    /// Radar and pose payloads larger than any valid message of their type: neither copied
    /// nor queued (counted with the core's own rejections as `oversize`).
    pub oversize: AtomicU64,
    /// Inputs that found the core's channel full, by [`INPUT_KINDS`].
    pub overload: [AtomicU64; 4],
    /// Liveliness tokens of robots not served here, or on keys that name no robot.
    pub alive_ignored: AtomicU64,
}

impl Intake {
    /// The core's rejections by kind with the oversize payloads refused here added (one count
    /// per kind, whoever refused).
    pub fn rejected(&self, core: &BTreeMap<&'static str, u64>) -> BTreeMap<&'static str, u64> {
        let mut all = core.clone();
        match self.oversize.load(Ordering::Relaxed) {
            0 => {}
            n => *all.entry("oversize").or_default() += n,
        }
        all
    }

    /// Every overloaded input, whatever its kind.
    pub fn overload_total(&self) -> u64 {
        self.overload.iter().map(|n| n.load(Ordering::Relaxed)).sum()
    }
}

/// Sends an input to the core task, or counts it as overload (by kind) when the channel is
/// full: a flood cannot grow memory.
pub(crate) fn send_or_count(tx: &mpsc::Sender<Input>, intake: &Intake, input: Input) {
    let kind = input.kind();
    if tx.try_send(input).is_err() {
        intake.overload[kind].fetch_add(1, Ordering::Relaxed);
    }
}

/// Liveliness changes for the core task, coalesced per robot: the newest state of each
/// robot waits in a map (bounded by the robots served), so a change is never dropped however
/// full the input channel is, and a flapping token costs one entry.
#[derive(Debug, Default)]
pub(crate) struct AliveChanges {
    pending: Mutex<BTreeMap<u32, bool>>,
    ready: tokio::sync::Notify,
}

impl AliveChanges {
    /// Robot `robot` appeared (`true`) or vanished.
    pub fn push(&self, robot: u32, alive: bool) {
        lock(&self.pending).insert(robot, alive);
        self.ready.notify_one();
    }

    /// Waits until a change is pending (returns at once when one already is).
    pub async fn ready(&self) {
        self.ready.notified().await
    }

    /// Takes every pending change, robots in id order.
    pub fn take(&self) -> BTreeMap<u32, bool> {
        std::mem::take(&mut *lock(&self.pending))
    }
}

/// State several tasks update (counters, latency figures).
pub(crate) type Shared<T> = Arc<Mutex<T>>;

/// Locks, ignoring poisoning: the data are counters, valid after any panic elsewhere.
pub(crate) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// What the clock-sync requests tell each robot: the server's estimate of its clock offset
/// and, when the server announces it, the fusion cycles' phase and period. The core task
/// writes it, the clock-sync task reads it.
#[derive(Debug, Default, Clone)]
pub(crate) struct Announcement {
    /// Robot clock minus server clock, ns, per robot with an estimate.
    pub offsets_ns: BTreeMap<u32, i64>,
    /// (phase, period) of the fusion cycles, server clock, ns.
    pub cycle: Option<(i64, i64)>,
    /// The robots told the phase ([`fusion_core::server::FusionServer::phase_is_for`]).
    pub phase_for: BTreeSet<u32>,
}

/// The server's latencies by name (stages, agent_to_server, sync_wait, inference, end_to_end).
pub(crate) type Latencies = BTreeMap<&'static str, LatencyStats>;

/// Records `ns` under `name`, observed at `at_ns` (server clock).
pub(crate) fn record(latency: &mut Latencies, name: &'static str, at_ns: i64, ns: i64) {
    latency.entry(name).or_default().record(at_ns, ns);
}
