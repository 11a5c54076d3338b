//! What a sweep point measured, turned into the study's figures. Pure: the observation is what
//! a Zenoh client on the server's side saw (radar frames and poses with their arrival times,
//! fusion-cycle summaries), so the same code serves an in-process system and a deployed one.

use std::collections::{BTreeMap, HashMap};

use serde::{Deserialize, Serialize};

use netem::link::{Link, Packet};
use netem::profile::DirectionProfile;
use netem::stream::StreamLink;

pub use crate::observer::{Arrival, CycleSeen};

/// Everything one point observed.
#[derive(Debug, Default)]
pub struct Observation {
    /// Frames whose sensor time (server clock) falls in [start, end) count.
    pub window_ns: (i64, i64),
    /// Robots in the fleet: a set with a frame of each is complete.
    pub robots: usize,
    /// Robot clock minus observer/server clock, ns (0 for the in-process sweep's ideal clocks).
    pub clock_offset_ns: BTreeMap<u32, i64>,
    /// Radar frames.
    pub radar: Vec<Arrival>,
    /// Poses.
    pub poses: Vec<Arrival>,
    /// Cycle summaries.
    pub cycles: Vec<CycleSeen>,
    /// Occupancy frames (the cycles after inference).
    pub occupancy: Vec<CycleSeen>,
}

impl Observation {
    /// An arrival's sensor time on the server's clock.
    fn server_stamp(&self, a: &Arrival) -> i64 {
        a.stamp_ns - self.clock_offset_ns.get(&a.robot).copied().unwrap_or(0)
    }

    /// The uplink latencies (sensor time → arrival, ns) of the `arrivals` in the window.
    pub fn uplink_ns(&self, arrivals: &[Arrival]) -> Vec<i64> {
        let (start, end) = self.window_ns;
        arrivals
            .iter()
            .map(|a| (a.received_ns, self.server_stamp(a)))
            .filter(|(_, s)| (start..end).contains(s))
            .map(|(r, s)| r - s)
            .collect()
    }
}

/// The wall clock against the monotonic clock over a point: agents schedule their messages on
/// the monotonic clock (mapped from the wall clock once, at their start) while sensor stamps
/// and arrivals are wall-clock times, so a wall clock being slewed (NTP, chrony) during a point
/// shows up as latency that grows through the run. Measured, a point can say so.
#[derive(Debug, Clone, Copy)]
pub struct ClockWatch {
    monotonic: std::time::Instant,
    wall_ns: i64,
}

impl ClockWatch {
    /// Beyond this many ppm a point's latencies are flagged (1 ms over 10 s).
    pub const FLAG_PPM: f64 = 100.0;

    /// Starts watching now.
    pub fn start() -> Self {
        ClockWatch { monotonic: std::time::Instant::now(), wall_ns: cpml_endpoint::unix_now_ns() }
    }

    /// How fast the wall clock ran against the monotonic clock since the start, ppm.
    pub fn slew_ppm(&self) -> f64 {
        let mono_ns = self.monotonic.elapsed().as_nanos() as f64;
        slew_ppm(mono_ns, (cpml_endpoint::unix_now_ns() - self.wall_ns) as f64)
    }
}

/// Wall-clock rate against the monotonic clock, ppm, from the two clocks' elapsed ns (0 for a
/// span too short to tell).
pub fn slew_ppm(monotonic_ns: f64, wall_ns: f64) -> f64 {
    if monotonic_ns < 1e8 {
        return 0.0;
    }
    (wall_ns - monotonic_ns) / monotonic_ns * 1e6
}

/// Latency percentiles, ms; a tail quantile q is given only when the sample has at least one
/// value beyond it (n·(1 − q) ≥ 1).
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct LatencyMs {
    /// Samples.
    pub n: usize,
    /// Median.
    pub p50: Option<f64>,
    /// 90th percentile.
    pub p90: Option<f64>,
    /// 99th.
    pub p99: Option<f64>,
    /// 99.9th.
    pub p99_9: Option<f64>,
    /// 99.99th.
    pub p99_99: Option<f64>,
    /// 99.999th.
    pub p99_999: Option<f64>,
    /// Largest.
    pub max: Option<f64>,
}

impl LatencyMs {
    /// From samples in ns (sorted in place).
    pub fn of(samples_ns: &mut [i64]) -> LatencyMs {
        samples_ns.sort_unstable();
        let n = samples_ns.len();
        let q = |q: f64| {
            (n > 0 && n as f64 * (1.0 - q) >= 1.0 - 1e-9)
                .then(|| cpml_stats::quantile(samples_ns, q).map(|v| v as f64 / 1e6))
                .flatten()
        };
        LatencyMs {
            n,
            p50: q(0.5),
            p90: q(0.9),
            p99: q(0.99),
            p99_9: q(0.999),
            p99_99: q(0.9999),
            p99_999: q(0.99999),
            max: samples_ns.last().map(|v| *v as f64 / 1e6),
        }
    }
}

/// Delivery of one stream in the window.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq)]
pub struct Delivery {
    /// Messages the robots sent (from their sequence numbers).
    pub sent: u64,
    /// Messages that arrived.
    pub received: u64,
    /// received / sent.
    pub ratio: f64,
}

/// The study's figures for one point.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PointMetrics {
    /// Radar frame delivery.
    pub radar_delivery: Delivery,
    /// Pose delivery.
    pub pose_delivery: Delivery,
    /// Fraction of sent radar frames that took part in a multi-robot fusion cycle.
    pub pairing_success: f64,
    /// Robots in the fleet.
    #[serde(default)]
    pub robots: usize,
    /// Share of the window's fusion sets holding a frame of every robot (with two robots,
    /// the share of pairs).
    #[serde(default)]
    pub complete_set_share: f64,
    /// Radar frame uplink latency: sensor time → arrival at the server side.
    pub uplink_radar: LatencyMs,
    /// Pose uplink latency.
    pub uplink_pose: LatencyMs,
    /// Per fused frame: its sensor time → fused output published. For the older frame of a
    /// pair this includes waiting for the partner (the robots' radars are not in phase).
    pub end_to_end: LatencyMs,
    /// Per cycle: the newest contributing frame's sensor time → published (the network and
    /// processing part; the server's own `end_to_end`).
    pub end_to_end_newest: LatencyMs,
    /// Per fused frame: its sensor time → the occupancy frame holding it published (after
    /// inference): what a robot acting on the shared picture waits, less the downlink.
    #[serde(default)]
    pub occupancy_e2e: LatencyMs,
    /// Per occupancy frame: its newest contributing frame's sensor time → published.
    #[serde(default)]
    pub occupancy_e2e_newest: LatencyMs,
    /// Per budget (ms): fraction of sent frames not fused within it (lost ones count).
    pub deadline_miss: BTreeMap<String, f64>,
    /// Age of the newest fused sensor data at the observer, sampled every ms: mean.
    pub aoi_mean_ms: Option<f64>,
    /// ... and 99th percentile.
    pub aoi_p99_ms: Option<f64>,
    /// Mean radar message size, bytes.
    pub radar_bytes_mean: f64,
    /// Each robot's own figures (a robot on a worse link shows here, not in the others').
    #[serde(default)]
    pub per_robot: BTreeMap<u32, RobotMetrics>,
}

/// One robot's figures at a point.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct RobotMetrics {
    /// Its radar frames' delivery.
    pub radar_delivery: Delivery,
    /// Fraction of its sent radar frames that took part in a multi-robot fusion cycle.
    pub pairing_success: f64,
    /// Its radar frames' uplink latency.
    pub uplink_radar: LatencyMs,
    /// Its fused frames' sensor time → fused output published.
    pub end_to_end: LatencyMs,
    /// The occupancy that came back to it (in process; a deployed sweep cannot ask agents).
    #[serde(default)]
    pub downlink: Option<RobotDownlink>,
}

/// What came back to a robot: occupancy frames, and their latency from the capture of the
/// newest radar frame in them (at whichever robot) to their arrival at this robot — the
/// round trip a robot acting on the shared picture waits. Over the agent's whole run
/// (warm-up included), from its histogram.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct RobotDownlink {
    /// Occupancy frames received.
    pub frames: u64,
    /// Median, ms.
    pub p50_ms: Option<f64>,
    /// 99th percentile, ms.
    pub p99_ms: Option<f64>,
    /// Largest, ms.
    pub max_ms: Option<f64>,
    /// At the robot's radar instants, the share of the occupied voxels it held within its
    /// downlink radius that were occupied then, at its present (ground truth at the instant:
    /// other robots have moved since the capture).
    #[serde(default)]
    pub held_precision_now: Option<f64>,
    /// The same against the ground truth at the held picture's capture: the model's part; the
    /// gap to `held_precision_now` is what the picture's age cost.
    #[serde(default)]
    pub held_precision_at_capture: Option<f64>,
    /// Of the held voxels that were another robot's body at the capture, the share still
    /// occupied at the robot's present: robots move, the hall does not, so this is where a
    /// picture's age shows first.
    #[serde(default)]
    pub held_robot_precision_now: Option<f64>,
    /// Occupied voxels held within the radius, mean over the instants.
    #[serde(default)]
    pub held_voxels_mean: Option<f64>,
    /// Age of the held picture at the robot's radar instants (instant − its newest capture),
    /// median and 99th percentile, ms.
    #[serde(default)]
    pub age_p50_ms: Option<f64>,
    /// ... 99th percentile.
    #[serde(default)]
    pub age_p99_ms: Option<f64>,
}

impl RobotDownlink {
    /// From an agent's downlink report.
    pub fn of(d: &robot_agent::downlink::DownlinkReport) -> RobotDownlink {
        let ms = |p: &cpml_stats::Percentiles, ns: u64| (p.count > 0).then(|| ns as f64 / 1e6);
        let (latency, n) = (&d.latency, &d.neighbourhood);
        RobotDownlink {
            frames: d.frames,
            p50_ms: ms(latency, latency.p50_ns),
            p99_ms: ms(latency, latency.p99_ns),
            max_ms: ms(latency, latency.max_ns),
            held_precision_now: n.precision_now(),
            held_precision_at_capture: n.precision_at_capture(),
            held_robot_precision_now: n.robot_precision_now(),
            held_voxels_mean: (n.instants > 0).then(|| n.held_occupied as f64 / n.instants as f64),
            age_p50_ms: ms(&n.age, n.age.p50_ns),
            age_p99_ms: ms(&n.age, n.age.p99_ns),
        }
    }
}

/// Sent and received of one stream: per robot, the sequence range of arrivals in the window.
fn delivery(arrivals: &[&Arrival]) -> Delivery {
    let mut range: HashMap<u32, (u64, u64, u64)> = HashMap::new();
    for a in arrivals {
        let e = range.entry(a.robot).or_insert((a.seq, a.seq, 0));
        e.0 = e.0.min(a.seq);
        e.1 = e.1.max(a.seq);
        e.2 += 1;
    }
    let sent: u64 = range.values().map(|(lo, hi, _)| hi - lo + 1).sum();
    let received: u64 = range.values().map(|(_, _, n)| n).sum();
    Delivery { sent, received, ratio: if sent == 0 { 0.0 } else { received as f64 / sent as f64 } }
}

/// The server's online F1 between two stats answers: the model's per-voxel predictions
/// against the labeller's geometric ground truth (`online_tp/fp/fn`) of the cycles in
/// between. None when no cycle was classified (no model, or none in the window).
pub fn online_f1(before: &cpml_proto::v1::ServerStats, after: &cpml_proto::v1::ServerStats) -> Option<f64> {
    let delta = |k: &str| {
        after.counters.get(k).copied().unwrap_or(0).saturating_sub(before.counters.get(k).copied().unwrap_or(0))
    };
    let confusion =
        cpml_stats::Confusion { tp: delta("online_tp"), fp: delta("online_fp"), fn_: delta("online_fn"), tn: 0 };
    (confusion.tp + confusion.fp + confusion.fn_ > 0).then(|| confusion.f1())
}

/// The figures of `obs` for deadlines `budgets_ms`.
pub fn measure(obs: &Observation, budgets_ms: &[f64]) -> PointMetrics {
    let offset = |robot: u32| obs.clock_offset_ns.get(&robot).copied().unwrap_or(0);
    let (start, end) = obs.window_ns;
    let in_window = |t: i64| (start..end).contains(&t);
    let radar: Vec<&Arrival> = obs.radar.iter().filter(|a| in_window(obs.server_stamp(a))).collect();
    let poses: Vec<&Arrival> = obs.poses.iter().filter(|a| in_window(obs.server_stamp(a))).collect();
    let uplink = |v: &[Arrival]| LatencyMs::of(&mut obs.uplink_ns(v));
    let radar_delivery = delivery(&radar);

    // each frame's first fusion (a frame is fused once; the earliest publication counts)
    let first_publication = |cycles: &[CycleSeen]| {
        let mut fused: HashMap<(u32, u64), (i64, bool)> = HashMap::new();
        for c in cycles {
            for &(robot, seq, stamp) in &c.sources {
                if !in_window(stamp - offset(robot)) {
                    continue;
                }
                let latency = c.published_ns - (stamp - offset(robot));
                let e = fused.entry((robot, seq)).or_insert((latency, !c.single_robot));
                if latency < e.0 {
                    *e = (latency, !c.single_robot);
                }
            }
        }
        fused
    };
    let newest_latencies = |cycles: &[CycleSeen]| -> Vec<i64> {
        cycles
            .iter()
            .filter_map(|c| c.sources.iter().map(|(r, _, s)| s - offset(*r)).max().map(|g| (c.published_ns, g)))
            .filter(|(_, g)| in_window(*g))
            .map(|(p, g)| p - g)
            .collect()
    };
    let fused = first_publication(&obs.cycles);
    let mut e2e: Vec<i64> = fused.values().map(|(l, _)| *l).collect();
    let mut newest_e2e = newest_latencies(&obs.cycles);
    let mut occupancy_e2e: Vec<i64> = first_publication(&obs.occupancy).values().map(|(l, _)| *l).collect();
    let mut occupancy_newest = newest_latencies(&obs.occupancy);
    let paired = fused.values().filter(|(_, p)| *p).count() as f64;
    // a set counts in the window of its newest frame, as the end-to-end figures do
    let sets: Vec<usize> = obs
        .cycles
        .iter()
        .filter(|c| c.sources.iter().map(|(r, _, s)| s - offset(*r)).max().is_some_and(in_window))
        .map(|c| c.sources.len())
        .collect();
    let complete = sets.iter().filter(|&&n| n >= obs.robots.max(1)).count();
    let sent = radar_delivery.sent.max(fused.len() as u64) as f64;
    let deadline_miss = budgets_ms
        .iter()
        .map(|b| {
            let within = e2e.iter().filter(|l| (**l as f64) <= b * 1e6).count() as f64;
            (format!("{b}ms"), if sent > 0.0 { 1.0 - within / sent } else { 1.0 })
        })
        .collect();

    // age of information: the observer's view of the newest fused sensor time
    let mut updates: Vec<(i64, i64)> = obs
        .cycles
        .iter()
        .filter_map(|c| c.sources.iter().map(|(r, _, s)| s - offset(*r)).max().map(|g| (c.received_ns, g)))
        .collect();
    updates.sort_unstable();
    let mut ages = Vec::new();
    let (mut newest, mut next) = (None::<i64>, 0);
    let mut t = start;
    while t < end {
        while next < updates.len() && updates[next].0 <= t {
            newest = Some(newest.map_or(updates[next].1, |n: i64| n.max(updates[next].1)));
            next += 1;
        }
        if let Some(g) = newest {
            ages.push(t - g);
        }
        t += 1_000_000;
    }
    let aoi = LatencyMs::of(&mut ages);
    let mut robots: Vec<u32> = radar.iter().map(|a| a.robot).collect();
    robots.sort_unstable();
    robots.dedup();
    let per_robot = robots
        .into_iter()
        .map(|r| {
            let own: Vec<&Arrival> = radar.iter().copied().filter(|a| a.robot == r).collect();
            let radar_delivery = delivery(&own);
            let fused_own: Vec<&(i64, bool)> = fused.iter().filter(|((fr, _), _)| *fr == r).map(|(_, v)| v).collect();
            let sent = radar_delivery.sent.max(fused_own.len() as u64) as f64;
            let paired = fused_own.iter().filter(|(_, p)| *p).count() as f64;
            let mut uplink: Vec<i64> = own.iter().map(|a| a.received_ns - obs.server_stamp(a)).collect();
            let mut e2e: Vec<i64> = fused_own.iter().map(|(l, _)| *l).collect();
            let m = RobotMetrics {
                radar_delivery,
                pairing_success: if sent > 0.0 { paired / sent } else { 0.0 },
                uplink_radar: LatencyMs::of(&mut uplink),
                end_to_end: LatencyMs::of(&mut e2e),
                downlink: None,
            };
            (r, m)
        })
        .collect();
    let aoi_mean_ms = (!ages.is_empty()).then(|| ages.iter().map(|a| *a as f64).sum::<f64>() / ages.len() as f64 / 1e6);
    PointMetrics {
        radar_delivery,
        pose_delivery: delivery(&poses),
        pairing_success: if sent > 0.0 { paired / sent } else { 0.0 },
        robots: obs.robots,
        complete_set_share: if sets.is_empty() { 0.0 } else { complete as f64 / sets.len() as f64 },
        uplink_radar: uplink(&obs.radar),
        uplink_pose: uplink(&obs.poses),
        end_to_end: LatencyMs::of(&mut e2e),
        end_to_end_newest: LatencyMs::of(&mut newest_e2e),
        occupancy_e2e: LatencyMs::of(&mut occupancy_e2e),
        occupancy_e2e_newest: LatencyMs::of(&mut occupancy_newest),
        deadline_miss,
        aoi_mean_ms,
        aoi_p99_ms: aoi.p99,
        radar_bytes_mean: radar.iter().map(|a| a.bytes as f64).sum::<f64>() / radar.len().max(1) as f64,
        per_robot,
    }
}

/// What a link event from `start_ns` to `end_ns` (server clock) did to `robot`: the delivery
/// of its radar frames captured during it (sent counted from the sequence numbers around it), and the ms from its end to the first fused cycle
/// holding a frame the robot captured after it.
pub fn event_outcome(obs: &Observation, robot: u32, start_ns: i64, end_ns: i64) -> (Option<f64>, Option<f64>) {
    let offset = obs.clock_offset_ns.get(&robot).copied().unwrap_or(0);
    let during: Vec<&Arrival> =
        obs.radar.iter().filter(|a| a.robot == robot && (start_ns..end_ns).contains(&obs.server_stamp(a))).collect();
    // sent during the event: the frame period from the robot's frames around it
    let seqs: Vec<(u64, i64)> =
        obs.radar.iter().filter(|a| a.robot == robot).map(|a| (a.seq, obs.server_stamp(a))).collect();
    let before = seqs.iter().filter(|(_, t)| *t < start_ns).map(|(s, _)| *s).max();
    let after = seqs.iter().filter(|(_, t)| *t >= end_ns).map(|(s, _)| *s).min();
    // none when no frame arrived after the event (the count sent during it is unknown)
    let delivery = match (before, after) {
        (Some(b), Some(a)) => Some(if a > b + 1 { during.len() as f64 / (a - b - 1) as f64 } else { 1.0 }),
        _ => None,
    };
    let back = obs
        .cycles
        .iter()
        .filter(|c| c.sources.iter().any(|(r, _, s)| *r == robot && s - offset >= end_ns))
        .map(|c| c.published_ns - end_ns)
        .min()
        .map(|ns| ns as f64 / 1e6);
    (delivery, back)
}

/// The link model's own one-way latency for `n` messages of `bytes` every `period_ns`, in
/// simulated time: the tail (p99.999) a short live run cannot sample. TCP through a
/// [`StreamLink`] (lost segments re-sent); UDP loses them. Returns (latency, loss ratio).
pub fn model_latency(
    profile: &DirectionProfile,
    tcp_retransmit_ms: Option<f64>,
    bytes: usize,
    period_ns: i64,
    n: usize,
    seed: u64,
) -> Result<(LatencyMs, f64), netem::profile::ProfileError> {
    let mut delays = Vec::with_capacity(n);
    let mut lost = 0usize;
    match tcp_retransmit_ms {
        Some(rto) => {
            let mut s = StreamLink::new(profile.clone(), seed, rto)?;
            for i in 0..n {
                let now = i as i64 * period_ns;
                let segments = bytes.div_ceil(netem::tcp::SEGMENT_BYTES).max(1);
                let mut last = now;
                for k in 0..segments {
                    let size = (bytes - k * netem::tcp::SEGMENT_BYTES).min(netem::tcp::SEGMENT_BYTES);
                    last = s.send(now, vec![0; size.max(1)]);
                }
                delays.push(last - now);
                while s.poll_transmit(now).is_some() {}
            }
        }
        None => {
            let mut link = Link::new(profile.clone(), seed)?;
            for i in 0..n {
                let now = i as i64 * period_ns;
                match link.send(now, Packet { bytes: vec![0; bytes.max(1)], flow: 0 }) {
                    netem::link::Fate::Scheduled(at) => delays.push(at - now),
                    _ => lost += 1,
                }
                while link.poll_transmit(now).is_some() {}
            }
        }
    }
    Ok((LatencyMs::of(&mut delays), lost as f64 / n.max(1) as f64))
}

#[cfg(test)]
mod tests {

    #[test]
    fn online_f1_is_the_confusion_of_the_cycles_between_two_answers() {
        let stats = |tp: u64, fp: u64, fn_: u64| cpml_proto::v1::ServerStats {
            counters: [("online_tp", tp), ("online_fp", fp), ("online_fn", fn_), ("online_tn", 999)]
                .into_iter()
                .map(|(k, v)| (k.to_owned(), v))
                .collect(),
            ..Default::default()
        };
        // 80 tp, 10 fp, 30 fn in the window: F1 = 160 / (160 + 40)
        let f1 = super::online_f1(&stats(100, 20, 50), &stats(180, 30, 80)).unwrap();
        assert!((f1 - 0.8).abs() < 1e-12, "{f1}");
        assert_eq!(super::online_f1(&stats(5, 5, 5), &stats(5, 5, 5)), None, "no cycle classified");
        assert_eq!(super::online_f1(&Default::default(), &Default::default()), None, "no model");
    }
    use super::*;

    fn arrival(robot: u32, seq: u64, stamp_ms: i64, latency_ms: i64) -> Arrival {
        Arrival {
            robot,
            seq,
            stamp_ns: stamp_ms * 1_000_000,
            received_ns: (stamp_ms + latency_ms) * 1_000_000,
            bytes: 100,
        }
    }

    #[test]
    fn percentiles_only_where_the_sample_allows() {
        let mut v: Vec<i64> = (1..=1000).map(|i| i * 1_000_000).collect();
        let l = LatencyMs::of(&mut v);
        assert_eq!((l.p50, l.p99, l.p99_9, l.p99_99), (Some(500.0), Some(990.0), Some(999.0), None));
        assert_eq!(LatencyMs::of(&mut []).max, None);
    }

    /// Hand-built: robot 1 sends seq 0..=9 every 10 ms, seq 3 is lost; each frame arrives
    /// 2 ms later; frames are fused in pairs with robot 2's, published 5 ms after the newer
    /// sensor time; seq 9 of robot 1 is fused alone 30 ms late. Occupancy follows each summary
    /// by 4 ms, except seq 5's.
    #[test]
    fn delivery_pairing_deadlines_and_age_of_information() {
        let mut obs = Observation { window_ns: (0, 100_000_000), robots: 2, ..Default::default() };
        for seq in 0..10u64 {
            let t = seq as i64 * 10;
            if seq != 3 {
                obs.radar.push(arrival(1, seq, t, 2));
            }
            obs.radar.push(arrival(2, seq, t, 2));
            let sources = if seq == 3 {
                vec![(2, seq, t * 1_000_000)]
            } else {
                vec![(1, seq, t * 1_000_000), (2, seq, t * 1_000_000)]
            };
            let (published, single) =
                if seq == 9 { ((t + 30) * 1_000_000, false) } else { ((t + 5) * 1_000_000, seq == 3) };
            // the model's occupancy for the cycle comes 4 ms after its summary (seq 5's is dropped)
            if seq != 5 {
                let occupied = published + 4_000_000;
                obs.occupancy.push(CycleSeen {
                    published_ns: occupied,
                    received_ns: occupied,
                    single_robot: single,
                    sources: sources.clone(),
                });
            }
            obs.cycles.push(CycleSeen {
                published_ns: published,
                received_ns: published,
                single_robot: single,
                sources,
            });
        }
        let m = measure(&obs, &[1.0, 10.0, 50.0]);
        // the occupancy figures: 9 frames, 17 frame memberships (seq 5's two left out)
        assert_eq!((m.occupancy_e2e_newest.n, m.occupancy_e2e_newest.p50), (9, Some(9.0)));
        assert_eq!((m.occupancy_e2e.n, m.occupancy_e2e.max), (17, Some(34.0)));
        assert_eq!(m.radar_delivery, Delivery { sent: 20, received: 19, ratio: 0.95 });
        assert_eq!(m.uplink_radar.p50, Some(2.0));
        // 18 paired frames (seq 3 of robot 2 went alone, seq 3 of robot 1 never arrived)
        assert!((m.pairing_success - 18.0 / 20.0).abs() < 1e-12);
        // 9 of the 10 sets hold both robots (seq 3's held robot 2's frame alone)
        assert!((m.complete_set_share - 0.9).abs() < 1e-12, "{}", m.complete_set_share);
        assert_eq!(m.deadline_miss["1ms"], 1.0);
        // within 10 ms: 19 fused minus the two frames of seq 9 (30 ms)
        assert!((m.deadline_miss["10ms"] - (1.0 - 17.0 / 20.0)).abs() < 1e-12);
        assert!((m.deadline_miss["50ms"] - 1.0 / 20.0).abs() < 1e-12);
        // the age runs 5 → 15 ms between updates every 10 ms: mean ≈ 10 ms
        let aoi = m.aoi_mean_ms.unwrap();
        assert!((9.0..12.0).contains(&aoi), "{aoi}");
        // per robot: robot 1 lost seq 3, robot 2 lost nothing; each has 9 of 10 frames paired
        let (r1, r2) = (&m.per_robot[&1], &m.per_robot[&2]);
        assert_eq!(r1.radar_delivery, Delivery { sent: 10, received: 9, ratio: 0.9 });
        assert_eq!(r2.radar_delivery, Delivery { sent: 10, received: 10, ratio: 1.0 });
        assert!((r1.pairing_success - 0.9).abs() < 1e-12 && (r2.pairing_success - 0.9).abs() < 1e-12);
        assert_eq!((r1.uplink_radar.p50, r1.end_to_end.p50, r1.end_to_end.max), (Some(2.0), Some(5.0), Some(30.0)));
    }

    #[test]
    fn a_slewed_wall_clock_is_measured_in_ppm() {
        assert_eq!(slew_ppm(10e9, 10e9), 0.0);
        assert!((slew_ppm(10e9, 10.05e9) - 5000.0).abs() < 1e-6);
        assert!((slew_ppm(2e9, 1.9998e9) + 100.0).abs() < 1e-6);
        assert_eq!(slew_ppm(1e6, 2e6), 0.0, "too short to tell");
        let watch = ClockWatch::start();
        assert!(watch.slew_ppm().abs() < ClockWatch::FLAG_PPM);
    }

    #[test]
    fn the_model_tail_follows_the_profile() {
        let p = DirectionProfile { delay_ms: 1.0, ..Default::default() };
        let (l, loss) = model_latency(&p, None, 2000, 33_000_000, 1000, 1).unwrap();
        assert_eq!((l.p50, l.max, loss), (Some(1.0), Some(1.0), 0.0));
        let lossy = DirectionProfile { loss: netem::profile::Loss::Bernoulli { p: 0.1 }, ..p };
        let (_, loss) = model_latency(&lossy, None, 2000, 33_000_000, 10_000, 1).unwrap();
        assert!((loss - 0.1).abs() < 0.02);
        let (l, loss) = model_latency(&lossy, Some(4.0), 2000, 33_000_000, 10_000, 1).unwrap();
        assert_eq!(loss, 0.0, "TCP turns loss into delay");
        assert!(l.p99.unwrap() >= 5.0);
    }
}
