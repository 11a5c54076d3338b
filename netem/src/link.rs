//! One direction of an emulated link, sans-IO: `send(now, packet)` in, `poll_transmit(now)`
//! out, `poll_timeout()` for the next delivery. It never reads a clock; all randomness comes
//! from its seed, so the same packets at the same times give the same outcome.
//!
//! Order of effects for a sent packet: outage → random (channel) loss and a delay trace's loss →
//! queue (tail drop) → rate limiter (serialisation) or a delivery trace's opportunities → HARQ
//! per transport block (retransmission delay, or loss when a block fails every attempt) →
//! delay + jitter (or + the delay trace's value, or + a histogram draw) → optional order
//! preservation → delivery; a duplicate takes its own delay draw.

use std::cmp::Reverse;
use std::collections::{BinaryHeap, VecDeque};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::Serialize;

use crate::profile::{DirectionProfile, JitterDistribution, Loss, ProfileError};
use crate::trace::OpportunityCursor;

/// A packet in flight: opaque bytes and the flow it belongs to (front-ends use it to route).
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Default)]
pub struct Packet {
    /// The datagram.
    pub bytes: Vec<u8>,
    /// Flow id (e.g. which client a UDP proxy forwards for).
    pub flow: u32,
}

/// What happened to a sent packet.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fate {
    /// Scheduled for delivery at this time (ns).
    Scheduled(i64),
    /// Lost to the random loss model.
    Lost,
    /// Dropped because the queue was full.
    QueueFull,
    /// Dropped during an outage.
    Outage,
}

/// Counters of one link direction.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct LinkStats {
    /// Packets sent into the link.
    pub sent: u64,
    /// Packets handed out by `poll_transmit` (duplicates included).
    pub delivered: u64,
    /// Random losses.
    pub lost: u64,
    /// Tail drops.
    pub queue_drops: u64,
    /// Outage drops.
    pub outage_drops: u64,
    /// Extra copies scheduled.
    pub duplicated: u64,
    /// Datagrams lost because a block failed every HARQ attempt.
    pub harq_losses: u64,
    /// HARQ retransmissions made.
    pub harq_retransmissions: u64,
    /// Bytes sent in.
    pub bytes_sent: u64,
    /// Datagrams the instrument lost, not the emulated link: those the kernel dropped before
    /// the proxy could read them (a full receive buffer) and those the proxy could not send
    /// on. The link never sees them; the UDP front-end fills this field from the sockets'
    /// kernel drop counters and its own failed sends.
    #[serde(default)]
    pub instrument_drops: u64,
}

impl std::ops::AddAssign for LinkStats {
    fn add_assign(&mut self, o: LinkStats) {
        self.sent += o.sent;
        self.delivered += o.delivered;
        self.lost += o.lost;
        self.queue_drops += o.queue_drops;
        self.outage_drops += o.outage_drops;
        self.duplicated += o.duplicated;
        self.harq_losses += o.harq_losses;
        self.harq_retransmissions += o.harq_retransmissions;
        self.bytes_sent += o.bytes_sent;
        self.instrument_drops += o.instrument_drops;
    }
}

/// Standardised Pareto draw, α = 3: mean 0, sd 1.
fn pareto_std(rng: &mut ChaCha8Rng) -> f64 {
    // Pareto(α = 3, x_m = 1): mean 1.5, sd √3 / 2
    let u: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
    let x = u.powf(-1.0 / 3.0);
    (x - 1.5) / (3f64.sqrt() / 2.0)
}

/// One direction of a link.
#[derive(Debug)]
pub struct Link {
    profile: DirectionProfile,
    rng: ChaCha8Rng,
    start_ns: Option<i64>,
    jitter_state: f64,
    ge_bad: bool,
    ge_slot: i64,
    /// Serialisation finish times and sizes of packets still in the queue.
    backlog: VecDeque<(i64, usize)>,
    busy_until_ns: i64,
    opportunities: OpportunityCursor,
    last_delivery_ns: i64,
    /// Scheduled packets by (due time, send order): the order decides ties, never the packet.
    out: BinaryHeap<Reverse<(i64, u64, Packet)>>,
    next_id: u64,
    stats: LinkStats,
}

impl Link {
    /// A link with a validated `profile` and `seed`.
    pub fn new(profile: DirectionProfile, seed: u64) -> Result<Self, ProfileError> {
        profile.validate()?;
        Ok(Link {
            profile,
            rng: ChaCha8Rng::seed_from_u64(seed),
            start_ns: None,
            jitter_state: 0.0,
            ge_bad: false,
            ge_slot: 0,
            backlog: VecDeque::new(),
            busy_until_ns: i64::MIN,
            opportunities: OpportunityCursor::default(),
            last_delivery_ns: i64::MIN,
            out: BinaryHeap::new(),
            next_id: 0,
            stats: LinkStats::default(),
        })
    }

    /// Replaces the profile at run time (packets in flight keep their schedule).
    pub fn set_profile(&mut self, profile: DirectionProfile) -> Result<(), ProfileError> {
        profile.validate()?;
        // a cursor into one trace means nothing in another
        if profile.delivery_trace != self.profile.delivery_trace {
            self.opportunities = OpportunityCursor::default();
        }
        self.profile = profile;
        Ok(())
    }

    /// The profile in force.
    pub fn profile(&self) -> &DirectionProfile {
        &self.profile
    }

    /// Counters so far.
    pub fn stats(&self) -> LinkStats {
        self.stats
    }

    fn in_outage(&self, now_ns: i64) -> bool {
        let since_ms = (now_ns - self.start_ns.unwrap_or(now_ns)) as f64 / 1e6;
        self.profile.outages.iter().any(|o| {
            let t = since_ms - o.start_ms;
            let t = match o.period_ms {
                Some(p) if t >= 0.0 => t % p,
                _ => t,
            };
            (0.0..o.duration_ms).contains(&t)
        })
    }

    /// Advances the Gilbert–Elliott chain to the slot containing `now` and draws a loss.
    fn random_loss(&mut self, now_ns: i64) -> bool {
        match self.profile.loss {
            Loss::None => false,
            Loss::Bernoulli { p } => self.rng.random::<f64>() < p,
            Loss::GilbertElliott { p, r, one_minus_h, one_minus_k, slot_ms } => {
                let slot = ((now_ns - self.start_ns.unwrap_or(now_ns)) as f64 / (slot_ms * 1e6)).floor() as i64;
                let steps = (slot - self.ge_slot).max(0);
                self.ge_slot = self.ge_slot.max(slot);
                if steps > 0 {
                    // n steps of the two-state chain in closed form
                    let pi_bad = if p + r > 0.0 { p / (p + r) } else { 0.0 };
                    let start = if self.ge_bad { 1.0 } else { 0.0 };
                    let p_bad = pi_bad + (start - pi_bad) * (1.0 - p - r).powi(steps.min(i64::from(i32::MAX)) as i32);
                    self.ge_bad = self.rng.random::<f64>() < p_bad;
                }
                let loss = if self.ge_bad { one_minus_h } else { one_minus_k };
                self.rng.random::<f64>() < loss
            }
        }
    }

    fn jitter_ns(&mut self) -> f64 {
        let j = &self.profile.jitter;
        let x = match j.distribution {
            JitterDistribution::None => return 0.0,
            JitterDistribution::Uniform => return self.rng.random_range(-1.0..=1.0) * j.jitter_ms * 1e6,
            JitterDistribution::Normal => StandardNormal.sample(&mut self.rng),
            JitterDistribution::Pareto => pareto_std(&mut self.rng),
            JitterDistribution::Table => {
                let t = &self.profile.jitter.table;
                f64::from(t[self.rng.random_range(0..t.len())]) / 8192.0
            }
            JitterDistribution::ParetoNormal => {
                let n: f64 = StandardNormal.sample(&mut self.rng);
                (0.25 * n + 0.75 * pareto_std(&mut self.rng)) / (0.25f64.powi(2) + 0.75f64.powi(2)).sqrt()
            }
        };
        let rho = j.correlation;
        self.jitter_state = rho * self.jitter_state + (1.0 - rho * rho).sqrt() * x;
        self.jitter_state * j.jitter_ms * 1e6
    }

    fn schedule(&mut self, at_ns: i64, packet: Packet) {
        self.out.push(Reverse((at_ns, self.next_id, packet)));
        self.next_id += 1;
    }

    /// The delay beyond the base: a delay trace's value (ms) if the packet has one, else a
    /// histogram draw, else jitter; ns.
    fn spread_ns(&mut self, traced_ms: Option<f64>) -> f64 {
        if let Some(ms) = traced_ms {
            return ms * 1e6;
        }
        if let Some(h) = &self.profile.delay_histogram {
            return h.sample_ms(&mut self.rng) * 1e6;
        }
        self.jitter_ns()
    }

    fn delivery_time(&mut self, departed_ns: i64, traced_ms: Option<f64>) -> i64 {
        let delay = (self.profile.delay_ms * 1e6 + self.spread_ns(traced_ms)).max(0.0);
        let mut at = departed_ns + delay.round() as i64;
        if !self.profile.reorder {
            at = at.max(self.last_delivery_ns);
        }
        self.last_delivery_ns = self.last_delivery_ns.max(at);
        at
    }

    /// Sends `packet` into the link at `now_ns`.
    pub fn send(&mut self, now_ns: i64, packet: Packet) -> Fate {
        self.start_ns.get_or_insert(now_ns);
        self.stats.sent += 1;
        self.stats.bytes_sent += packet.bytes.len() as u64;
        if self.in_outage(now_ns) {
            self.stats.outage_drops += 1;
            return Fate::Outage;
        }
        let since_start_ns = now_ns - self.start_ns.unwrap_or(now_ns);
        let traced = self.profile.delay_trace.as_ref().map(|t| t.row(since_start_ns, self.stats.sent - 1));
        if self.random_loss(now_ns) || traced.is_some_and(|r| r.delay_ms.is_none()) {
            self.stats.lost += 1;
            return Fate::Lost;
        }
        let traced_ms = traced.and_then(|r| r.delay_ms);
        let size = packet.bytes.len().max(1);
        let shaped = self.profile.rate_mbps.is_some() || self.profile.delivery_trace.is_some();
        let departed = if shaped {
            while self.backlog.front().is_some_and(|(done, _)| *done <= now_ns) {
                self.backlog.pop_front();
            }
            let queued: usize = self.backlog.iter().map(|(_, b)| b).sum();
            if queued + size > self.profile.queue_bytes {
                self.stats.queue_drops += 1;
                return Fate::QueueFull;
            }
            let done = match (&self.profile.delivery_trace, self.profile.rate_mbps) {
                (Some(t), _) => {
                    let start = self.start_ns.unwrap_or(now_ns);
                    start + self.opportunities.depart(&t.opportunities_ms, since_start_ns, size)
                }
                (None, rate) => {
                    let counted = self.profile.rate_accounting.counted_bytes(size, self.profile.rate_overhead_bytes);
                    let tx_ns = rate.map_or(0, |rate| (counted as f64 * 8.0 / (rate * 1e6) * 1e9).round() as i64);
                    let done = self.busy_until_ns.max(now_ns) + tx_ns;
                    self.busy_until_ns = done;
                    done
                }
            };
            self.backlog.push_back((done, size));
            done
        } else {
            now_ns
        };
        // the radio: every transport block must get through, HARQ retrying failed attempts
        let mut harq_extra_ns = 0i64;
        if let Some(h) = self.profile.harq {
            let blocks = self.profile.mtu_bytes.map_or(1, |m| size.div_ceil(m));
            for _ in 0..blocks {
                let mut attempt = 0;
                while self.rng.random::<f64>() < h.bler {
                    attempt += 1;
                    if attempt > h.max_retransmissions {
                        self.stats.harq_losses += 1;
                        return Fate::Lost;
                    }
                }
                harq_extra_ns = harq_extra_ns.max((f64::from(attempt) * h.retransmission_rtt_ms * 1e6).round() as i64);
                self.stats.harq_retransmissions += u64::from(attempt);
            }
        }
        let departed = departed + harq_extra_ns;
        let at = self.delivery_time(departed, traced_ms);
        if self.profile.duplicate > 0.0 && self.rng.random::<f64>() < self.profile.duplicate {
            self.stats.duplicated += 1;
            let again = self.delivery_time(departed, traced_ms);
            self.schedule(again, packet.clone());
        }
        self.schedule(at, packet);
        Fate::Scheduled(at)
    }

    /// When the next packet is due, if any.
    pub fn poll_timeout(&self) -> Option<i64> {
        self.out.peek().map(|Reverse((t, _, _))| *t)
    }

    /// The next packet due at or before `now_ns`.
    pub fn poll_transmit(&mut self, now_ns: i64) -> Option<Packet> {
        if self.out.peek()?.0 .0 > now_ns {
            return None;
        }
        let Reverse((_, _, packet)) = self.out.pop()?;
        self.stats.delivered += 1;
        Some(packet)
    }
}
