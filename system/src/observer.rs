//! The observer: a set of subscribers on one session that records every radar frame, pose and
//! fusion-cycle summary with its arrival time (for the sweep's figures) and counts them and
//! the occupancy frames (for the demo's summary). On the server's session it sees what the
//! server sees; on a client's session, what arrives there.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use prost::Message;

use cpml_endpoint::unix_now_ns;
use cpml_proto::keys::Keys;
use cpml_proto::v1;

use crate::error::SystemError;

/// A message seen arriving.
#[derive(Debug, Clone, Copy)]
pub struct Arrival {
    /// Robot id.
    pub robot: u32,
    /// Sequence number.
    pub seq: u64,
    /// Sensor time, robot clock, ns.
    pub stamp_ns: i64,
    /// Arrival time, observer clock, ns.
    pub received_ns: i64,
    /// Payload size.
    pub bytes: usize,
}

/// A fusion cycle's summary, or the occupancy frame a model made of it, as seen by the
/// observer.
#[derive(Debug, Clone)]
pub struct CycleSeen {
    /// When the server published it (server clock).
    pub published_ns: i64,
    /// When the observer got it.
    pub received_ns: i64,
    /// Whether it fused a single robot's frame.
    pub single_robot: bool,
    /// Its frames: (robot, seq, sensor time in the robot's clock).
    pub sources: Vec<(u32, u64, i64)>,
}

impl CycleSeen {
    /// From a published message's latency breakdown, flag and sources.
    fn of(
        latency: Option<v1::LatencyBreakdown>,
        received_ns: i64,
        single_robot: bool,
        sources: &[v1::SourceFrame],
    ) -> Self {
        CycleSeen {
            published_ns: latency.map_or(received_ns, |l| l.published_ns),
            received_ns,
            single_robot,
            sources: sources.iter().map(|f| (f.robot_id, f.seq, f.source_timestamp_ns)).collect(),
        }
    }
}

/// Where an observer callback files what it sees.
type Sink<T> = Arc<Mutex<Vec<T>>>;

fn push<T>(sink: &Sink<T>, v: T) {
    sink.lock().unwrap_or_else(|p| p.into_inner()).push(v);
}

fn take<T>(sink: &Sink<T>) -> Vec<T> {
    std::mem::take(&mut *sink.lock().unwrap_or_else(|p| p.into_inner()))
}

/// Valid messages the observer has seen, by kind.
#[derive(Debug, Default)]
struct Counters {
    radar: AtomicU64,
    poses: AtomicU64,
    graph_summaries: AtomicU64,
    occupancy_frames: AtomicU64,
}

/// What an observer counted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct ObservedCounts {
    /// Radar frames that decoded with a header.
    pub radar: u64,
    /// Poses that decoded with a header.
    pub poses: u64,
    /// Fusion-cycle summaries.
    pub graph_summaries: u64,
    /// Occupancy frames.
    pub occupancy_frames: u64,
}

/// What an observer recorded (when recording) since it last handed it over.
#[derive(Debug, Default)]
pub struct Observed {
    /// Radar frames with their arrival times.
    pub radar: Vec<Arrival>,
    /// Poses with their arrival times.
    pub poses: Vec<Arrival>,
    /// Cycle summaries.
    pub cycles: Vec<CycleSeen>,
    /// Occupancy frames (published after inference).
    pub occupancy: Vec<CycleSeen>,
    /// The counts since the observer was declared.
    pub counts: ObservedCounts,
}

/// Subscribers that count, and optionally record, what a session sees.
pub struct Observer {
    record: bool,
    radar: Sink<Arrival>,
    poses: Sink<Arrival>,
    cycles: Sink<CycleSeen>,
    occupancy: Sink<CycleSeen>,
    counters: Arc<Counters>,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
}

fn subscribing(e: zenoh::Error) -> SystemError {
    SystemError::Zenoh { what: "subscribing", message: e.to_string() }
}

impl Observer {
    /// Declares the subscribers on `session`; with `record`, every arrival is kept until
    /// [`Observer::take`] (memory grows with the run: for sweeps, not for long demos).
    pub async fn declare(session: &zenoh::Session, keys: &Keys, record: bool) -> Result<Observer, SystemError> {
        let (radar, poses, cycles): (Sink<Arrival>, Sink<Arrival>, Sink<CycleSeen>) = Default::default();
        let counters = Arc::new(Counters::default());
        let mut subscribers = Vec::new();
        for (is_radar, sink) in [(true, radar.clone()), (false, poses.clone())] {
            let counters = counters.clone();
            let sub = session
                .declare_subscriber(keys.all_robots(if is_radar { "radar" } else { "pose" }))
                .callback(move |s| {
                    let received_ns = unix_now_ns();
                    let bytes = s.payload().to_bytes();
                    let header = if is_radar {
                        v1::RadarFrame::decode(&*bytes).ok().and_then(|f| f.header)
                    } else {
                        v1::Pose::decode(&*bytes).ok().and_then(|p| p.header)
                    };
                    let Some(h) = header else { return };
                    let counter = if is_radar { &counters.radar } else { &counters.poses };
                    counter.fetch_add(1, Ordering::Relaxed);
                    if record {
                        let (robot, seq, stamp_ns) = (h.robot_id, h.seq, h.source_timestamp_ns);
                        push(&sink, Arrival { robot, seq, stamp_ns, received_ns, bytes: bytes.len() });
                    }
                })
                .await
                .map_err(subscribing)?;
            subscribers.push(sub);
        }
        let (sink, c) = (cycles.clone(), counters.clone());
        let sub = session
            .declare_subscriber(keys.server_graph())
            .callback(move |s| {
                let received_ns = unix_now_ns();
                let Ok(g) = v1::GraphSummary::decode(&*s.payload().to_bytes()) else { return };
                c.graph_summaries.fetch_add(1, Ordering::Relaxed);
                if record {
                    push(&sink, CycleSeen::of(g.latency, received_ns, g.single_robot, &g.sources));
                }
            })
            .await
            .map_err(subscribing)?;
        subscribers.push(sub);
        let occupancy: Sink<CycleSeen> = Arc::default();
        let (sink, c) = (occupancy.clone(), counters.clone());
        let sub = session
            .declare_subscriber(keys.occupancy_frame())
            .callback(move |s| {
                let received_ns = unix_now_ns();
                let Ok(f) = v1::OccupancyFrame::decode(&*s.payload().to_bytes()) else { return };
                c.occupancy_frames.fetch_add(1, Ordering::Relaxed);
                if record {
                    push(&sink, CycleSeen::of(f.latency, received_ns, f.single_robot, &f.sources));
                }
            })
            .await
            .map_err(subscribing)?;
        subscribers.push(sub);
        Ok(Observer { record, radar, poses, cycles, occupancy, counters, _subscribers: subscribers })
    }

    /// Whether arrivals are recorded.
    pub fn records(&self) -> bool {
        self.record
    }

    /// The counts so far.
    pub fn counts(&self) -> ObservedCounts {
        let c = &self.counters;
        let n = |a: &AtomicU64| a.load(Ordering::Relaxed);
        ObservedCounts {
            radar: n(&c.radar),
            poses: n(&c.poses),
            graph_summaries: n(&c.graph_summaries),
            occupancy_frames: n(&c.occupancy_frames),
        }
    }

    /// Forgets what was recorded so far (the counts go on).
    pub fn clear(&self) {
        drop(self.take());
    }

    /// Hands over what was recorded so far, and the counts.
    pub fn take(&self) -> Observed {
        Observed {
            radar: take(&self.radar),
            poses: take(&self.poses),
            cycles: take(&self.cycles),
            occupancy: take(&self.occupancy),
            counts: self.counts(),
        }
    }
}
