//! Online fusion sets: which radar frames of different robots fuse together.
//!
//! Time is cut into **cycles** of one frame period P (the radars' period): cycle k holds the
//! frames captured in `[b_k, b_k + P)`, with the boundaries `b_k = φ − P/2 + k·P` around the
//! cycle phase φ. A set is the newest frame of every live robot in its cycle; a robot with two
//! frames in one cycle (a faster radar) has the older counted as `superseded`.
//!
//! A cycle goes out as soon as every live robot is accounted for — it has a frame in the cycle,
//! or a later one, or its next frame is predicted (last capture + its period) after the cycle —
//! or when a robot that should have a frame in it is overdue: later than its predicted capture
//! plus 1.5 × the longest transit among its last 32 frames plus 1 ms (a tail bound: a mean
//! plus a few deviations gave up on 5 % of the frames of a loaded machine, which then came
//! late). At the latest it goes out
//! `deadline_ns` after its first frame arrived. So a robot that loses a frame costs the others
//! about its jitter, not the deadline. A robot expected but silent is waited for (up to the
//! deadline per cycle) during its first second — a starting robot's first frames wait for its
//! clock estimate — and not after; nor is one that has been silent for a second.
//!
//! φ is chosen so that the sets' capture times are as close as the robots' phases allow: the
//! middle of the shortest arc of the period that holds every robot's phase (capture time mod
//! P). It moves only when a robot's phase nears a cycle boundary (within P/8) and the middle
//! is clearly better, and a change never skips or repeats time: the next cycle starts where the last ended. Robots that trigger
//! their radars at the announced φ ([`Pairer::cycle_phase_ns`]) make every set's frames
//! simultaneous, so a set is complete one transit after its frames were captured.
//!
//! Why not pairing by mutual nearest timestamps (what this replaced): with random radar phases
//! and more than two robots, a frame's nearest partners disagree among themselves, so sets
//! held on average 2.7 of 4 or 6 of 10 robots. A cycle has exactly one slot per robot and P is
//! the robots' own period, so every robot falls in every cycle once.
//!
//! A frame older than the cycle already emitted is late: counted and fused alone. A frame
//! farther than `window_ns` from its cycle's middle is fused alone (thesis δt; with the default
//! 0.5 s it never is). Nothing is lost silently: every frame ends in exactly one emitted set or
//! a counter.
//!
//! **Fuse at once** ([`FusionPolicy::AtOnce`]) replaces the cycles: every frame goes out the
//! moment it arrives, joined by every other live robot's newest frame (marked
//! [`Member::reused`]), so nothing waits for a partner and a frame may be fused several times.
//! What that costs is age: the others' frames are up to a period old (or a link's delay), and
//! the server runs a graph per frame instead of per cycle. The counters then count each fresh
//! frame once: it is paired when some other robot's frame joined it.
//!
//! Sans-IO: `handle_frame(now, …)`, `handle_timeout(now)`, `poll_fused()`, `poll_timeout()`.

use std::collections::{BTreeMap, VecDeque};

use serde::Serialize;

/// What to do with a frame no partner joined.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum UnpairedPolicy {
    /// Fuse it alone (flagged single-robot).
    FuseAlone,
    /// Drop it (counted).
    Drop,
}

/// When a frame is fused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FusionPolicy {
    /// Wait for the other robots' frames of the same cycle, up to the deadline.
    #[default]
    Wait,
    /// Fuse each frame on arrival with the other robots' newest frames.
    AtOnce,
}

impl std::str::FromStr for FusionPolicy {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "wait" => Ok(FusionPolicy::Wait),
            "at-once" => Ok(FusionPolicy::AtOnce),
            other => Err(format!("{other:?} is not a fusion policy: wait or at-once")),
        }
    }
}

/// Pairing settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairingConfig {
    /// Largest distance of a fused frame from its cycle's middle, ns (δt; thesis 0.5 s).
    pub window_ns: i64,
    /// Longest a cycle waits after its first frame arrived, ns.
    pub deadline_ns: i64,
    /// What happens to frames without partner.
    pub unpaired: UnpairedPolicy,
    /// The cycle period: the radars' frame period, ns (30 Hz).
    pub period_ns: i64,
    /// Wait for partners, or fuse at once.
    pub policy: FusionPolicy,
}

impl Default for PairingConfig {
    fn default() -> Self {
        PairingConfig {
            window_ns: 500_000_000,
            deadline_ns: 50_000_000,
            unpaired: UnpairedPolicy::FuseAlone,
            period_ns: 33_333_333,
            policy: FusionPolicy::Wait,
        }
    }
}

/// Counters of the pairer.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct PairingStats {
    /// Frames handed in.
    pub frames: u64,
    /// Sets emitted with more than one robot.
    pub paired_sets: u64,
    /// Frames that ended in a multi-robot set.
    pub paired_frames: u64,
    /// Sets emitted with one robot (no partner in time).
    pub single_sets: u64,
    /// Frames older than what had already been emitted.
    pub late: u64,
    /// Frames that arrived more than the pairing window after their capture (e.g. the
    /// backlog a reliable link delivers after an outage): too old to fuse with anything
    /// current, dropped without a cycle.
    pub stale: u64,
    /// Frames with a timestamp their robot had already sent.
    pub duplicates: u64,
    /// Unpaired frames dropped by policy.
    pub dropped: u64,
    /// Frames replaced by a newer frame of the same robot in the same cycle.
    pub superseded: u64,
    /// Cycle sets emitted (late frames fused alone not included).
    pub cycle_sets: u64,
    /// Cycle sets that held a frame of every live robot.
    pub complete_sets: u64,
    /// Robots in the cycle sets, summed.
    pub set_members: u64,
    /// Live robots at each cycle set's emission, summed (`set_members / set_live` is the
    /// mean completeness).
    pub set_live: u64,
}

/// One frame in a fusion set.
#[derive(Debug, Clone, PartialEq)]
pub struct Member<T> {
    /// Robot id.
    pub robot_id: u32,
    /// Capture time in the server clock, ns.
    pub t_ns: i64,
    /// When the frame arrived, ns (server clock).
    pub arrived_ns: i64,
    /// The frame itself.
    pub item: T,
    /// Fused before and joined to another robot's fresh frame ([`FusionPolicy::AtOnce`]).
    pub reused: bool,
}

/// Frames that fuse together.
#[derive(Debug, Clone, PartialEq)]
pub struct FusionSet<T> {
    /// Members, by robot id.
    pub members: Vec<Member<T>>,
    /// Robot of the oldest fresh member.
    pub anchor_robot: u32,
    /// From the first fresh member's arrival to the set's emission, ns.
    pub sync_wait_ns: i64,
    /// The set is a late frame fused alone.
    pub late: bool,
    /// Robots live when the set went out (its members included).
    pub live_robots: usize,
}

impl<T> FusionSet<T> {
    /// Whether only one robot contributes.
    pub fn is_single(&self) -> bool {
        self.members.len() == 1
    }
}

/// A robot is live while it sent a frame within this long, ns.
const LIVE_NS: i64 = 1_000_000_000;
/// Wait past a robot's longest recent transit before it counts as overdue, ns.
const SLACK_NS: i64 = 1_000_000;
/// Transits (arrival − capture) remembered per robot for its overdue bound.
const RECENT_TRANSITS: usize = 32;
/// How many capture times per robot duplicate detection remembers.
const RECENT_FRAMES: usize = 64;

#[derive(Debug)]
struct RobotQueue<T> {
    pending: VecDeque<Member<T>>,
    last_t_ns: Option<i64>,
    last_arrival_ns: Option<i64>,
    period_ns: Option<f64>,
    /// Its latest transits (arrival − capture), ns.
    transits_ns: VecDeque<i64>,
    /// Capture times of this robot's most recent frames, to recognise duplicates.
    recent_t_ns: VecDeque<i64>,
    /// Its liveliness token is gone: no waiting for it; the queue goes once empty.
    gone: bool,
    /// Until when a robot that has sent nothing yet is waited for (a deadline per cycle, for
    /// [`LIVE_NS`] after it became expected: a robot starting up, whose first frames wait for
    /// its clock estimate).
    expected_until_ns: Option<i64>,
    /// Its newest frame, for the others' sets ([`FusionPolicy::AtOnce`] only).
    newest: Option<Member<T>>,
}

impl<T> RobotQueue<T> {
    fn new() -> Self {
        RobotQueue {
            pending: VecDeque::new(),
            last_t_ns: None,
            last_arrival_ns: None,
            period_ns: None,
            transits_ns: VecDeque::with_capacity(RECENT_TRANSITS),
            recent_t_ns: VecDeque::with_capacity(RECENT_FRAMES),
            gone: false,
            expected_until_ns: None,
            newest: None,
        }
    }

    fn observe(&mut self, t_ns: i64, arrived_ns: i64) {
        if let Some(last) = self.last_t_ns {
            let dt = (t_ns - last) as f64;
            if dt > 0.0 {
                self.period_ns = Some(match self.period_ns {
                    // a gap (lost frames) must not stretch the period estimate
                    Some(p) if dt > 1.5 * p => p,
                    Some(p) => 0.8 * p + 0.2 * dt,
                    None => dt,
                });
            }
        }
        if self.transits_ns.len() == RECENT_TRANSITS {
            self.transits_ns.pop_front();
        }
        self.transits_ns.push_back(arrived_ns - t_ns);
        if self.last_t_ns.is_none_or(|l| t_ns > l) {
            self.last_t_ns = Some(t_ns);
        }
        self.last_arrival_ns = Some(self.last_arrival_ns.map_or(arrived_ns, |a| a.max(arrived_ns)));
    }

    fn live(&self, now_ns: i64) -> bool {
        !self.gone && self.last_arrival_ns.is_some_and(|a| now_ns - a <= LIVE_NS)
    }

    /// Its first predicted capture at or after `from_ns`; `period_ns` stands in for its own
    /// period until two frames have measured it.
    fn predicted_from(&self, from_ns: i64, period_ns: i64) -> Option<i64> {
        let (last, p) = (self.last_t_ns?, self.period_ns.unwrap_or(period_ns as f64));
        let steps = if last >= from_ns { 1.0 } else { ((from_ns - last) as f64 / p).ceil().max(1.0) };
        Some(last + (steps * p).round() as i64)
    }

    /// When a frame captured at `t_ns` is overdue.
    fn overdue_at(&self, t_ns: i64) -> Option<i64> {
        Some(t_ns + self.transits_ns.iter().max()? * 3 / 2 + SLACK_NS)
    }
}

/// One cycle under evaluation: `[start, end)` of capture times.
#[derive(Debug, Clone, Copy)]
struct Cycle {
    start_ns: i64,
    end_ns: i64,
}

/// The online pairer.
#[derive(Debug)]
pub struct Pairer<T> {
    config: PairingConfig,
    robots: BTreeMap<u32, RobotQueue<T>>,
    /// Middle of some cycle (server clock), once a frame was seen.
    phase_ns: Option<i64>,
    /// Start of the next cycle to emit: frames before it are late.
    next_start_ns: Option<i64>,
    out: VecDeque<FusionSet<T>>,
    stats: PairingStats,
}

impl<T: Clone> Pairer<T> {
    /// A pairer that knows no robots yet (they join with their first frame, or [`Pairer::add_robot`]).
    pub fn new(config: PairingConfig) -> Self {
        Pairer {
            config: PairingConfig { period_ns: config.period_ns.max(1), ..config },
            robots: BTreeMap::new(),
            phase_ns: None,
            next_start_ns: None,
            out: VecDeque::new(),
            stats: PairingStats::default(),
        }
    }

    /// Expects frames from `robot_id` (again, if it had gone).
    pub fn add_robot(&mut self, robot_id: u32) {
        self.robots.entry(robot_id).or_insert_with(RobotQueue::new).gone = false;
    }

    /// Stops waiting for `robot_id` (e.g. its liveliness token vanished); its pending frames
    /// are still fused.
    pub fn remove_robot(&mut self, now_ns: i64, robot_id: u32) {
        if let Some(q) = self.robots.get_mut(&robot_id) {
            q.gone = true;
        }
        self.process(now_ns);
    }

    /// Counters so far.
    pub fn stats(&self) -> PairingStats {
        self.stats
    }

    /// The middle of a cycle (server clock; every `period_ns` after it is another), for robots
    /// that can align their radars to it. None before the first frame.
    pub fn cycle_phase_ns(&self) -> Option<i64> {
        self.phase_ns
    }

    /// The cycle period, ns.
    pub fn period_ns(&self) -> i64 {
        self.config.period_ns
    }

    /// Hands in a frame captured at `t_ns` (server clock) that arrived at `now_ns`.
    pub fn handle_frame(&mut self, now_ns: i64, robot_id: u32, t_ns: i64, item: T) {
        self.stats.frames += 1;
        self.add_robot(robot_id);
        if now_ns - t_ns > self.config.window_ns {
            self.stats.stale += 1;
            return;
        }
        let member = Member { robot_id, t_ns, arrived_ns: now_ns, item, reused: false };
        let Some(q) = self.robots.get_mut(&robot_id) else {
            return;
        };
        if q.recent_t_ns.contains(&t_ns) {
            self.stats.duplicates += 1;
            return;
        }
        if q.recent_t_ns.len() == RECENT_FRAMES {
            q.recent_t_ns.pop_front();
        }
        q.recent_t_ns.push_back(t_ns);
        q.observe(t_ns, now_ns);
        // (a late frame comes after an emission, so the phase is set by then)
        self.phase_ns.get_or_insert(t_ns);
        if self.config.policy == FusionPolicy::AtOnce {
            return self.fuse_at_once(now_ns, member);
        }
        if self.next_start_ns.is_some_and(|s| t_ns < s) {
            self.stats.late += 1;
            self.emit(vec![member], now_ns, true);
            return;
        }
        let at = q.pending.partition_point(|m| m.t_ns < t_ns);
        q.pending.insert(at, member);
        self.process(now_ns);
    }

    /// Lets waiting frames pass their deadline.
    pub fn handle_timeout(&mut self, now_ns: i64) {
        self.process(now_ns);
    }

    /// The next fusion set, in cycle order.
    pub fn poll_fused(&mut self) -> Option<FusionSet<T>> {
        self.out.pop_front()
    }

    /// When [`Pairer::handle_timeout`] must be called next, if a frame is waiting.
    pub fn poll_timeout(&self) -> Option<i64> {
        let cycle = self.open_cycle()?;
        self.wait_until(cycle)
    }

    fn oldest_pending(&self) -> Option<i64> {
        self.robots.values().filter_map(|q| q.pending.front().map(|m| m.t_ns)).min()
    }

    /// The largest cycle boundary at or before `t_ns`.
    fn boundary_at_or_before(&self, t_ns: i64) -> i64 {
        let p = self.config.period_ns;
        let origin = self.phase_ns.unwrap_or(t_ns) - p / 2;
        origin + (t_ns - origin).div_euclid(p) * p
    }

    /// The cycle the oldest pending frame falls in.
    fn open_cycle(&self) -> Option<Cycle> {
        let t0 = self.oldest_pending()?;
        let p = self.config.period_ns;
        let start_ns = match self.next_start_ns {
            Some(s) if s > t0 - p => s.min(t0),
            _ => self.boundary_at_or_before(t0),
        };
        // the first boundary at least half a period after the start (cycles after a phase
        // change are between P/2 and 3P/2 long; all others P)
        let half = start_ns + p / 2;
        let b = self.boundary_at_or_before(half);
        let end_ns = if b >= half { b } else { b + p };
        Some(Cycle { start_ns, end_ns: end_ns.max(t0 + 1) })
    }

    /// When the open cycle may go out: `None` when it may now.
    fn wait_until(&self, cycle: Cycle) -> Option<i64> {
        let first_arrival = self
            .robots
            .values()
            .flat_map(|q| q.pending.iter().take_while(|m| m.t_ns < cycle.end_ns))
            .map(|m| m.arrived_ns)
            .min()?;
        let mut until = first_arrival + self.config.deadline_ns;
        let mut waiting = false;
        for q in self.robots.values() {
            if q.pending.front().is_some() || q.gone {
                continue; // accounted for (a frame in or after the cycle), or not waited for
            }
            if q.last_arrival_ns.is_none() {
                // starting up: its frames may come late, but come; a deadline at most
                if q.expected_until_ns.is_some_and(|u| u > first_arrival) {
                    waiting = true;
                }
                continue;
            }
            let Some(t) = q.predicted_from(cycle.start_ns, self.config.period_ns).filter(|t| *t < cycle.end_ns) else {
                continue; // its next frame falls in a later cycle
            };
            if let Some(overdue) = q.overdue_at(t) {
                waiting = true;
                until = until.min(overdue);
            }
        }
        waiting.then_some(until)
    }

    fn process(&mut self, now_ns: i64) {
        for q in self.robots.values_mut().filter(|q| q.last_arrival_ns.is_none()) {
            q.expected_until_ns.get_or_insert(now_ns + LIVE_NS);
        }
        while let Some(cycle) = self.open_cycle() {
            if self.wait_until(cycle).is_some_and(|t| now_ns < t) {
                break;
            }
            self.emit_cycle(cycle, now_ns);
        }
        self.robots.retain(|_, q| !(q.gone && q.pending.is_empty()));
    }

    fn emit_cycle(&mut self, cycle: Cycle, now_ns: i64) {
        let middle = cycle.start_ns + (cycle.end_ns - cycle.start_ns) / 2;
        let live = self.robots.values().filter(|q| q.live(now_ns)).count();
        let mut members = Vec::new();
        let mut outliers = Vec::new();
        for q in self.robots.values_mut() {
            let mut newest = None;
            while q.pending.front().is_some_and(|m| m.t_ns < cycle.end_ns) {
                if newest.replace(q.pending.pop_front()).flatten().is_some() {
                    self.stats.superseded += 1;
                }
            }
            if let Some(m) = newest.flatten() {
                if (m.t_ns - middle).abs() > self.config.window_ns {
                    outliers.push(m);
                } else {
                    members.push(m);
                }
            }
        }
        self.next_start_ns = Some(cycle.end_ns);
        if !members.is_empty() {
            self.count_set(members.len(), live);
            self.emit_with_live(members, now_ns, false, live);
        }
        for m in outliers {
            self.emit(vec![m], now_ns, false);
        }
        self.follow_phases();
    }

    /// Emits `member` with every other live robot's newest frame within the window, and keeps
    /// it as its robot's newest (unless that robot has sent a newer one: then it is late).
    fn fuse_at_once(&mut self, now_ns: i64, member: Member<T>) {
        let live = self.robots.values().filter(|q| q.live(now_ns)).count();
        let window_ns = self.config.window_ns;
        let mut members = vec![member.clone()];
        members.extend(self.robots.iter().filter(|(id, q)| **id != member.robot_id && q.live(now_ns)).filter_map(
            |(_, q)| {
                let newest = q.newest.as_ref().filter(|n| (n.t_ns - member.t_ns).abs() <= window_ns)?;
                Some(Member { reused: true, ..newest.clone() })
            },
        ));
        let late = match self.robots.get_mut(&member.robot_id) {
            Some(q) if q.newest.as_ref().is_some_and(|n| n.t_ns > member.t_ns) => true,
            Some(q) => {
                q.newest = Some(member);
                false
            }
            None => false,
        };
        if late {
            self.stats.late += 1;
        } else {
            self.count_set(members.len(), live);
        }
        self.emit_with_live(members, now_ns, late, live);
        self.follow_phases();
    }

    /// Counts a set of `members` frames going out while `live` robots are live.
    fn count_set(&mut self, members: usize, live: usize) {
        self.stats.cycle_sets += 1;
        self.stats.set_members += members as u64;
        self.stats.set_live += live.max(members) as u64;
        if members >= live {
            self.stats.complete_sets += 1;
        }
    }

    /// Moves φ to the middle of the shortest arc holding every robot's phase when a robot's
    /// phase has come within P/8 of a cycle boundary and the middle keeps every robot at least
    /// P/8 further from one. Robots that align to the announced φ stay near it, so φ stays put
    /// (following them closely made φ and the robots chase each other, one clock-sync interval
    /// apart).
    fn follow_phases(&mut self) {
        let p = self.config.period_ns;
        let mut phases: Vec<i64> = self
            .robots
            .values()
            .filter(|q| !q.gone && q.period_ns.is_some_and(|rp| (rp - p as f64).abs() < 0.05 * p as f64))
            .filter_map(|q| q.last_t_ns.map(|t| t.rem_euclid(p)))
            .collect();
        if phases.is_empty() {
            return;
        }
        phases.sort_unstable();
        // the largest gap between neighbours on the circle; the arc starts after it
        let (mut gap, mut after) = (phases[0] + p - phases[phases.len() - 1], phases[0]);
        for w in phases.windows(2) {
            if w[1] - w[0] > gap {
                (gap, after) = (w[1] - w[0], w[1]);
            }
        }
        let middle = (after + (p - gap) / 2).rem_euclid(p);
        let current = self.phase_ns.unwrap_or(middle).rem_euclid(p);
        let distance = |a: i64, b: i64| {
            let d = (a - b).rem_euclid(p);
            d.min(p - d)
        };
        let farthest = phases.iter().map(|&ph| distance(ph, current)).max().unwrap_or(0);
        let farthest_from_middle = (p - gap) / 2;
        if farthest > 3 * p / 8 && farthest_from_middle < farthest - p / 8 {
            let base = self.phase_ns.unwrap_or(0);
            self.phase_ns = Some(base - base.rem_euclid(p) + middle);
        }
    }

    fn emit(&mut self, members: Vec<Member<T>>, now_ns: i64, late: bool) {
        let live = self.robots.values().filter(|q| q.live(now_ns)).count();
        self.emit_with_live(members, now_ns, late, live);
    }

    fn emit_with_live(&mut self, mut members: Vec<Member<T>>, now_ns: i64, late: bool, live: usize) {
        members.sort_by_key(|m| m.robot_id);
        let fresh = || members.iter().filter(|m| !m.reused);
        let Some(anchor) = fresh().min_by_key(|m| (m.t_ns, m.robot_id)) else {
            return;
        };
        let anchor_robot = anchor.robot_id;
        let sync_wait_ns = now_ns - fresh().map(|m| m.arrived_ns).min().unwrap_or(now_ns);
        if members.len() > 1 {
            self.stats.paired_sets += 1;
            self.stats.paired_frames += fresh().count() as u64;
        } else if self.config.unpaired == UnpairedPolicy::Drop && !late {
            self.stats.dropped += 1;
            return;
        } else {
            self.stats.single_sets += 1;
        }
        self.out.push_back(FusionSet { members, anchor_robot, sync_wait_ns, late, live_robots: live });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: i64 = 1_000_000;

    fn config() -> PairingConfig {
        PairingConfig { period_ns: 33 * MS, ..Default::default() }
    }

    /// Feeds frames (robot, capture ms, arrival ms) in arrival order, ticking timeouts every
    /// millisecond, and returns the sets.
    fn run_sets(
        config: PairingConfig,
        frames: &[(u32, i64, i64)],
        until_ms: i64,
    ) -> (Vec<FusionSet<()>>, PairingStats) {
        let mut p = Pairer::new(config);
        let mut frames = frames.to_vec();
        frames.sort_by_key(|f| f.2);
        let mut out = Vec::new();
        let mut now = 0;
        let mut i = 0;
        while now <= until_ms * MS {
            while i < frames.len() && frames[i].2 * MS <= now {
                let (r, t, a) = frames[i];
                p.handle_frame(a * MS, r, t * MS, ());
                i += 1;
            }
            p.handle_timeout(now);
            out.extend(std::iter::from_fn(|| p.poll_fused()));
            now += MS;
        }
        (out, p.stats())
    }

    /// [`run_sets`] with each set as its (robot, capture ms) list.
    fn run(config: PairingConfig, frames: &[(u32, i64, i64)], until_ms: i64) -> (Vec<Vec<(u32, i64)>>, PairingStats) {
        let (sets, stats) = run_sets(config, frames, until_ms);
        (sets.iter().map(|s| s.members.iter().map(|m| (m.robot_id, m.t_ns / MS)).collect()).collect(), stats)
    }

    fn two_robots(phase_ms: i64, n: i64) -> Vec<(u32, i64, i64)> {
        (0..n).flat_map(|k| [(1, 33 * k, 33 * k + 1), (2, 33 * k + phase_ms, 33 * k + phase_ms + 1)]).collect()
    }

    #[test]
    fn in_phase_streams_pair_frame_for_frame() {
        let (sets, stats) = run(config(), &two_robots(10, 20), 1_000);
        assert_eq!(sets[0], vec![(1, 0)], "robot 2 had sent nothing yet: not waited for");
        assert_eq!(sets[1], vec![(2, 10)], "so its first frame came late");
        for (k, s) in sets[2..].iter().enumerate() {
            let k = k as i64 + 1;
            assert_eq!(s, &vec![(1, 33 * k), (2, 33 * k + 10)]);
        }
        assert_eq!(stats.paired_frames + stats.single_sets, 40, "every frame accounted for");
    }

    #[test]
    fn more_than_half_a_period_out_of_phase_pairs_with_the_next_frame() {
        // robot 2 trails by 25 ms: its frame is nearer robot 1's *next* frame (8 ms) than this one
        let (sets, stats) = run(config(), &two_robots(25, 20), 1_000);
        assert_eq!(sets[0], vec![(1, 0)], "the very first frame has no partner");
        for s in &sets[2..sets.len() - 1] {
            assert_eq!(s.len(), 2, "{s:?}");
            assert_eq!(s[0].1 - s[1].1, 8, "robot 1's frame 8 ms after robot 2's: {s:?}");
        }
        assert_eq!(stats.frames, 40);
        assert_eq!(stats.paired_frames + stats.single_sets + stats.superseded, 40, "every frame accounted for");
    }

    #[test]
    fn jitter_and_reordering_keep_true_partners() {
        let mut frames = two_robots(12, 30);
        // arrival jitter of up to 9 ms that reorders robot 2's frames among robot 1's
        for (i, f) in frames.iter_mut().enumerate() {
            f.2 += [0, 9, 3, 7, 1, 5][i % 6];
        }
        let (sets, _) = run(config(), &frames, 2_000);
        let pairs: Vec<_> = sets.iter().filter(|s| s.len() == 2).collect();
        assert!(pairs.len() >= 28, "{sets:?}");
        assert!(pairs.iter().all(|s| s[1].1 - s[0].1 == 12));
    }

    #[test]
    fn a_lost_frame_costs_the_partner_its_jitter_not_the_deadline() {
        let mut frames = two_robots(10, 10);
        frames.retain(|f| !(f.0 == 2 && f.1 == 33 * 4 + 10)); // robot 2 loses frame 4
        let (sets, stats) = run_sets(config(), &frames, 1_000);
        let alone: Vec<_> = sets.iter().filter(|s| s.is_single() && !s.late).collect();
        assert_eq!(alone.len(), 2, "the very first frame and robot 1's frame 4: {sets:?}");
        // robot 1's frame waits for robot 2's (10 ms later) and then its 1 ms transit + 1 ms slack
        assert!(alone[1].sync_wait_ns <= 12 * MS, "{:?}", alone[1]);
        assert!(sets.iter().all(|s| s.sync_wait_ns < 20 * MS), "nobody waits a deadline (50 ms)");
        assert_eq!(stats.paired_sets, 8);
    }

    #[test]
    fn ten_robots_with_random_phases_fill_every_set() {
        let phases = [0, 31, 7, 22, 15, 3, 27, 11, 19, 25];
        let frames: Vec<_> = (0..60)
            .flat_map(|k| phases.iter().enumerate().map(move |(r, ph)| (r as u32 + 1, 33 * k + ph, 33 * k + ph + 1)))
            .collect();
        let (sets, stats) = run(config(), &frames, 3_000);
        // once every robot has been heard from twice, every set holds all ten
        let settled: Vec<_> = sets.iter().filter(|s| s.iter().all(|m| m.1 >= 150)).collect();
        let full = settled.iter().filter(|s| s.len() == 10).count();
        assert!(full + 1 >= settled.len(), "{full} of {} sets full: {settled:?}", settled.len());
        assert_eq!(stats.paired_frames + stats.single_sets + stats.superseded, 600);
        for s in settled.iter().filter(|s| s.len() == 10) {
            let (lo, hi) = (s.iter().map(|m| m.1).min().unwrap(), s.iter().map(|m| m.1).max().unwrap());
            assert!(hi - lo < 33, "one frame per robot per period: {s:?}");
        }
        assert!(stats.complete_sets as f64 >= 0.9 * stats.cycle_sets as f64, "{stats:?}");
    }

    #[test]
    fn the_phase_follows_the_robots_to_the_middle_of_their_arc() {
        let mut p: Pairer<()> = Pairer::new(config());
        for k in 0..5 {
            p.handle_frame((33 * k + 11) * MS, 1, (33 * k + 10) * MS, ());
            p.handle_frame((33 * k + 25) * MS, 2, (33 * k + 24) * MS, ());
            p.handle_timeout((33 * k + 30) * MS);
        }
        // phases 10 and 24 of 33: the shortest arc holding both is 10..24, its middle 17
        assert_eq!(p.cycle_phase_ns().map(|t| t.rem_euclid(33 * MS)), Some(17 * MS));
    }

    #[test]
    fn a_gone_robot_is_not_waited_for_and_its_frames_still_fuse() {
        let mut p: Pairer<()> = Pairer::new(config());
        let feed = |p: &mut Pairer<()>, now: i64, robot: u32, t: i64| -> Vec<usize> {
            p.handle_frame(now * MS, robot, t * MS, ());
            std::iter::from_fn(|| p.poll_fused()).map(|s| s.members.len()).collect()
        };
        let first: Vec<usize> = [(2, 1, 0), (3, 2, 1), (36, 1, 33), (37, 2, 34)]
            .into_iter()
            .flat_map(|(now, r, t)| feed(&mut p, now, r, t))
            .collect();
        assert_eq!(first, vec![1, 1, 2], "a first frame alone, the newcomer's late, then a pair");
        assert!(feed(&mut p, 68, 2, 67).is_empty());
        p.remove_robot(68 * MS + 500_000, 2);
        assert_eq!(feed(&mut p, 69, 1, 66), vec![2], "robot 2's last frame still fuses");
        assert_eq!(feed(&mut p, 100, 1, 99), vec![1], "no waiting once robot 2 is gone");
    }

    #[test]
    fn late_and_duplicate_frames_are_counted() {
        let mut frames = two_robots(10, 5);
        frames.push((2, 10, 400)); // robot 2's first frame again, much later
        frames.push((1, 5, 401)); // older than everything emitted
        let (sets, stats) = run(config(), &frames, 1_000);
        assert_eq!(stats.duplicates, 1);
        assert_eq!(stats.late, 2, "robot 2's first frame (nobody waited for it) and the old frame");
        assert!(sets.contains(&vec![(1, 5)]));
    }

    #[test]
    fn frames_older_than_the_window_at_arrival_are_stale_and_make_no_cycle() {
        // robot 1's backlog after an outage: captured at 100..400 ms, all delivered at 1 s
        let mut frames = two_robots(10, 40);
        frames.retain(|f| f.0 == 2 || !(100..=400).contains(&f.1));
        frames.extend((0..10).map(|k| (1u32, 99 + 33 * k, 1_000)));
        let window_ns = 500 * MS;
        let (sets, stats) = run(PairingConfig { window_ns, ..config() }, &frames, 2_000);
        assert_eq!(stats.stale, 10, "every backlog frame is 604..901 ms old at arrival");
        let fused = sets.iter().flatten().filter(|(r, t)| *r == 1 && (100..=400).contains(t)).count();
        assert_eq!(fused, 0, "no stale frame was fused");
        assert!(sets.iter().flatten().any(|(r, t)| *r == 1 && *t > 1_000), "robot 1's fresh frames fuse again");
    }

    #[test]
    fn at_once_fuses_every_frame_on_arrival_with_the_others_newest() {
        // robot 2's frames come 20 ms after robot 1's (a slow link); nothing waits for them
        let frames: Vec<_> = (0..5).flat_map(|k| [(1u32, 33 * k, 33 * k + 1), (2, 33 * k, 33 * k + 20)]).collect();
        let config = PairingConfig { policy: FusionPolicy::AtOnce, ..config() };
        let (sets, stats) = run_sets(config, &frames, 1_000);
        assert_eq!(sets.len(), 10, "one set per frame");
        assert!(sets.iter().all(|s| s.sync_wait_ns <= MS), "no set waited: {sets:?}");
        let members = |s: &FusionSet<()>| -> Vec<(u32, i64, bool)> {
            s.members.iter().map(|m| (m.robot_id, m.t_ns / MS, m.reused)).collect()
        };
        assert_eq!(members(&sets[0]), vec![(1, 0, false)], "robot 2 had sent nothing yet");
        assert_eq!(members(&sets[1]), vec![(1, 0, true), (2, 0, false)]);
        assert_eq!(members(&sets[2]), vec![(1, 33, false), (2, 0, true)], "robot 2's newest is a period old");
        assert_eq!(sets[2].anchor_robot, 1, "the anchor is the fresh frame");
        assert_eq!(stats.frames, 10);
        assert_eq!(stats.paired_frames + stats.single_sets, 10, "each fresh frame counted once");
        assert_eq!(stats.cycle_sets, 10);
        assert_eq!(stats.late, 0);
        // an older frame of robot 1 after its newer one is late, and does not replace it
        let mut p: Pairer<()> = Pairer::new(config);
        p.handle_frame(MS, 1, 0, ());
        p.handle_frame(34 * MS, 1, 33 * MS, ());
        p.handle_frame(35 * MS, 1, 10 * MS, ());
        p.handle_frame(36 * MS, 2, 35 * MS, ());
        let sets: Vec<_> = std::iter::from_fn(|| p.poll_fused()).collect();
        assert!(sets[2].late);
        assert_eq!(members(&sets[3]), vec![(1, 33, true), (2, 35, false)]);
        assert_eq!(p.stats().late, 1);
    }

    #[test]
    fn drop_policy_counts_unpaired_frames() {
        let frames: Vec<_> = (0..5).map(|k| (1u32, 33 * k, 33 * k + 1)).collect();
        let config = PairingConfig { unpaired: UnpairedPolicy::Drop, deadline_ns: 10 * MS, ..config() };
        let mut p: Pairer<()> = Pairer::new(config);
        p.add_robot(2);
        for (r, t, a) in frames {
            p.handle_frame(a * MS, r, t * MS, ());
            p.handle_timeout((a + 20) * MS);
        }
        assert!(p.poll_fused().is_none());
        assert_eq!(p.stats().dropped, 5);
    }
}
