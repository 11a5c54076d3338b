//! Virtual-time replay: simulator → wire bytes → a simulated network → the fusion core,
//! without sleeping. The same bytes and the same core as the live system, so offline datasets,
//! tests and benchmarks see exactly what a live server would.
//!
//! The server clock is true time; robots stamp with their own [`ClockModel`]; one-way delays
//! are drawn uniformly from `delay_ns` (seeded); clock sync runs every 100 ms from 0.3 s before
//! session time 0, so the first frames find an estimate.

use std::cmp::Reverse;
use std::collections::{BTreeMap, BinaryHeap};

use rand::{Rng, SeedableRng};

use cpml_proto::v1::PointCodec;
use cpml_proto::wire;
use cpml_sim::{ClockModel, Event, MessageBuilder, Session};
use fusion_core::clock_sync::Exchange;
use fusion_core::server::{Cycle, FusionServer, ServerConfig};

/// Server time of session time 0, ns (far from 0 so that nothing is near the origin).
pub const BASE_NS: i64 = 1_000_000_000_000;

/// How a replay runs.
#[derive(Debug, Clone)]
pub struct ReplayConfig {
    /// Session seconds replayed, from session time 0.
    pub seconds: f64,
    /// Each robot's clock (robots without an entry have a perfect clock).
    pub clocks: BTreeMap<u32, ClockModel>,
    /// One-way network delay range, ns.
    pub delay_ns: (i64, i64),
    /// Network seed.
    pub seed: u64,
    /// Point codec on the wire.
    pub codec: PointCodec,
    /// Interval of clock-sync exchanges, ns.
    pub clock_sync_interval_ns: i64,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        ReplayConfig {
            seconds: 10.0,
            clocks: BTreeMap::new(),
            delay_ns: (200_000, 800_000),
            seed: 1,
            codec: PointCodec::QuantDeltaRice,
            clock_sync_interval_ns: 100_000_000,
        }
    }
}

enum Delivery {
    Radar(u32, Vec<u8>),
    Pose(u32, Vec<u8>),
    Clock(u32, Exchange),
}

/// What a replay leaves behind besides the cycles.
#[derive(Debug)]
pub struct ReplayOutcome {
    /// The core, for its counters and estimates.
    pub server: FusionServer,
    /// Clock error after the last exchange: estimated minus true server time of a robot stamp, ns.
    pub clock_error_ns: BTreeMap<u32, f64>,
}

/// Why a replay could not run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReplayError {
    /// The core refused its configuration.
    #[error(transparent)]
    Core(#[from] fusion_core::server::ServerConfigError),
    /// A simulated frame could not be encoded.
    #[error("encoding a radar frame: {0}")]
    Codec(#[from] cpml_proto::codec::CodecError),
}

/// Replays `session` through a core built from `server_config`, calling `on_cycle` for every
/// fusion cycle in order.
pub fn replay(
    session: &Session,
    server_config: ServerConfig,
    config: &ReplayConfig,
    mut on_cycle: impl FnMut(Cycle),
) -> Result<ReplayOutcome, ReplayError> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(config.seed);
    let (lo, hi) = config.delay_ns;
    let mut delay = move || if hi > lo { rng.random_range(lo..hi) } else { lo };
    let mut server = FusionServer::new(server_config)?;
    let mut queue: BinaryHeap<Reverse<(i64, u64)>> = BinaryHeap::new();
    let mut payloads: BTreeMap<u64, Delivery> = BTreeMap::new();
    let mut next_id = 0u64;
    let mut push = |queue: &mut BinaryHeap<Reverse<(i64, u64)>>, at: i64, d: Delivery| {
        payloads.insert(next_id, d);
        queue.push(Reverse((at, next_id)));
        next_id += 1;
    };
    let end_ns = BASE_NS + (config.seconds * 1e9) as i64;
    for id in session.robot_ids() {
        let clock =
            config.clocks.get(&id).copied().unwrap_or(ClockModel { epoch_ns: BASE_NS, ..ClockModel::default() });
        let build = MessageBuilder { session, clock, epoch_unix_ns: BASE_NS, run_id: 0 };
        let (mut radar_seq, mut pose_seq) = (0u64, 0u64);
        for (t_s, event) in session.timeline(id, 0.0, config.seconds) {
            let t = BASE_NS + (t_s * 1e9).round() as i64;
            let d = match event {
                Event::Radar(k) => {
                    let frame = build.radar(id, k, radar_seq, config.codec)?;
                    radar_seq += 1;
                    Delivery::Radar(id, wire::encode(&frame))
                }
                Event::Pose(k) => {
                    pose_seq += 1;
                    Delivery::Pose(id, wire::encode(&build.pose(id, k, pose_seq - 1)))
                }
            };
            push(&mut queue, t + delay(), d);
        }
        let mut t1 = BASE_NS - 300_000_000;
        while t1 < end_ns {
            let (up, down) = (delay(), delay());
            let t2 = clock.local_ns(t1 + up);
            let t3 = t2 + 30_000;
            let t4 = t1 + up + 30_000 + down;
            push(&mut queue, t4, Delivery::Clock(id, Exchange { t1, t2, t3, t4 }));
            t1 += config.clock_sync_interval_ns;
        }
    }
    let mut clock_error_ns = BTreeMap::new();
    loop {
        let next = queue.peek().map(|Reverse((t, _))| *t);
        let deliver_at = match (next, server.poll_timeout()) {
            (None, None) => break,
            (None, Some(t)) => {
                server.handle_timeout(t);
                None
            }
            (Some(at), Some(t)) if t < at => {
                server.handle_timeout(t);
                None
            }
            (Some(at), _) => Some(at),
        };
        if let Some(at) = deliver_at {
            if let Some(Reverse((_, i))) = queue.pop() {
                match payloads.remove(&i) {
                    Some(Delivery::Radar(id, bytes)) => {
                        let _ = server.handle_radar(at, Some(id), &bytes);
                    }
                    Some(Delivery::Pose(id, bytes)) => {
                        let _ = server.handle_pose(at, Some(id), &bytes);
                    }
                    Some(Delivery::Clock(id, exchange)) => {
                        server.handle_clock_exchange(id, 0, exchange);
                        if let (Some(e), Some(c)) = (server.clock_estimate(id), config.clocks.get(&id)) {
                            clock_error_ns.insert(id, (e.to_server_ns(c.local_ns(at)) - at) as f64);
                        }
                    }
                    None => {}
                }
            }
        }
        while let Some(cycle) = server.poll_cycle(&mut ()) {
            on_cycle(cycle);
        }
    }
    Ok(ReplayOutcome { server, clock_error_ns })
}
