//! What the server's tasks share: the inputs of the core task, counters behind a mutex, and
//! its latency figures.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

use tokio::sync::mpsc;

use cpml_stats::LatencyStats;
use fusion_core::clock_sync::Exchange;

/// What reaches the core task.
pub(crate) enum Input {
    Radar { now_ns: i64, key_robot: Option<u32>, bytes: Vec<u8> },
    Pose { now_ns: i64, key_robot: Option<u32>, bytes: Vec<u8> },
    Clock { robot: u32, run_id: u64, exchange: Exchange },
    Alive { robot: u32, alive: bool },
    Stats(zenoh::query::Query),
}

/// Sends an input to the core task, or counts it as overload when the channel is full.
pub(crate) fn send_or_count(tx: &mpsc::Sender<Input>, overload: &AtomicU64, input: Input) {
    if tx.try_send(input).is_err() {
        overload.fetch_add(1, Ordering::Relaxed);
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
}

/// The server's latencies by name (stages, agent_to_server, sync_wait, inference, end_to_end).
pub(crate) type Latencies = BTreeMap<&'static str, LatencyStats>;

/// Records `ns` under `name`, observed at `at_ns` (server clock).
pub(crate) fn record(latency: &mut Latencies, name: &'static str, at_ns: i64, ns: i64) {
    latency.entry(name).or_default().record(at_ns, ns);
}
