//! Online cross-robot pairing: which radar frames of different robots fuse together.
//!
//! Frames are taken oldest first. The oldest pending frame F (robot r) is fused with, for each
//! other robot s, s's frame c nearest in time — if c is within `window_ns` and F is also the r
//! frame nearest to c (mutual nearest: otherwise c belongs with r's next frame). Whether F is
//! nearest to c is decided against r's next frame, or its predicted time (r's last frame plus
//! r's frame period) when it has not arrived yet, so a pair is emitted as soon as its second
//! frame arrives. When s has sent no candidate yet, F waits, at most `deadline_ns` after it
//! arrived; then it is fused without s (single-robot when no partner is left) or dropped,
//! as configured. A frame older than what was already emitted is late: counted and fused
//! alone. Nothing is lost silently: every frame ends in exactly one emitted set or a counter.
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

/// Pairing settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairingConfig {
    /// Largest time difference of paired frames, ns (δt; thesis 0.5 s).
    pub window_ns: i64,
    /// Longest a frame waits for partners after it arrived, ns.
    pub deadline_ns: i64,
    /// What happens to frames without partner.
    pub unpaired: UnpairedPolicy,
}

impl Default for PairingConfig {
    fn default() -> Self {
        PairingConfig { window_ns: 500_000_000, deadline_ns: 50_000_000, unpaired: UnpairedPolicy::FuseAlone }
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
    /// Frames with a timestamp their robot had already sent.
    pub duplicates: u64,
    /// Unpaired frames dropped by policy.
    pub dropped: u64,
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
}

/// Frames that fuse together.
#[derive(Debug, Clone, PartialEq)]
pub struct FusionSet<T> {
    /// Members, by robot id.
    pub members: Vec<Member<T>>,
    /// Robot of the oldest member (the one the set was formed around).
    pub anchor_robot: u32,
    /// How long the anchor waited for its partners, ns.
    pub sync_wait_ns: i64,
    /// The set is a late frame fused alone.
    pub late: bool,
}

impl<T> FusionSet<T> {
    /// Whether only one robot contributes.
    pub fn is_single(&self) -> bool {
        self.members.len() == 1
    }
}

#[derive(Debug, Default)]
struct RobotQueue<T> {
    pending: VecDeque<Member<T>>,
    last_t_ns: Option<i64>,
    period_ns: Option<f64>,
    /// Capture times of this robot's most recent frames, to recognise duplicates.
    recent_t_ns: VecDeque<i64>,
}

/// How many capture times per robot duplicate detection remembers.
const RECENT_FRAMES: usize = 64;

impl<T> RobotQueue<T> {
    fn predicted_next(&self) -> Option<i64> {
        Some(self.last_t_ns? + self.period_ns?.round() as i64)
    }
    fn observe(&mut self, t_ns: i64) {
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
        if self.last_t_ns.is_none_or(|l| t_ns > l) {
            self.last_t_ns = Some(t_ns);
        }
    }
}

/// The online pairer.
#[derive(Debug)]
pub struct Pairer<T> {
    config: PairingConfig,
    robots: BTreeMap<u32, RobotQueue<T>>,
    /// Anchor time of the newest emitted set: frames older than this are late.
    frontier_ns: Option<i64>,
    out: VecDeque<FusionSet<T>>,
    stats: PairingStats,
}

impl<T> Pairer<T> {
    /// A pairer that knows no robots yet (they join with their first frame, or [`Pairer::add_robot`]).
    pub fn new(config: PairingConfig) -> Self {
        Pairer {
            config,
            robots: BTreeMap::new(),
            frontier_ns: None,
            out: VecDeque::new(),
            stats: PairingStats::default(),
        }
    }

    /// Expects frames from `robot_id` (its partners then wait for it).
    pub fn add_robot(&mut self, robot_id: u32) {
        self.robots.entry(robot_id).or_insert_with(|| RobotQueue {
            pending: VecDeque::new(),
            last_t_ns: None,
            period_ns: None,
            recent_t_ns: VecDeque::with_capacity(RECENT_FRAMES),
        });
    }

    /// Stops waiting for `robot_id` (e.g. its liveliness token vanished); its pending frames
    /// are still fused.
    pub fn remove_robot(&mut self, now_ns: i64, robot_id: u32) {
        if let Some(q) = self.robots.remove(&robot_id) {
            for m in q.pending {
                self.emit(vec![m], now_ns, false);
            }
        }
        self.process(now_ns);
    }

    /// Counters so far.
    pub fn stats(&self) -> PairingStats {
        self.stats
    }

    /// Hands in a frame captured at `t_ns` (server clock) that arrived at `now_ns`.
    pub fn handle_frame(&mut self, now_ns: i64, robot_id: u32, t_ns: i64, item: T) {
        self.stats.frames += 1;
        self.add_robot(robot_id);
        let member = Member { robot_id, t_ns, arrived_ns: now_ns, item };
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
        q.observe(t_ns);
        if self.frontier_ns.is_some_and(|f| t_ns < f) {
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

    /// The next fusion set, in anchor-time order.
    pub fn poll_fused(&mut self) -> Option<FusionSet<T>> {
        self.out.pop_front()
    }

    /// When [`Pairer::handle_timeout`] must be called next, if a frame is waiting.
    pub fn poll_timeout(&self) -> Option<i64> {
        self.oldest().map(|(_, m)| m.arrived_ns + self.config.deadline_ns)
    }

    fn oldest(&self) -> Option<(u32, &Member<T>)> {
        self.robots.iter().filter_map(|(&id, q)| q.pending.front().map(|m| (id, m))).min_by_key(|(id, m)| (m.t_ns, *id))
    }

    fn process(&mut self, now_ns: i64) {
        while let Some((r, anchor)) = self.oldest() {
            let (t, waited_out) = (anchor.t_ns, now_ns >= anchor.arrived_ns + self.config.deadline_ns);
            let rq = &self.robots[&r];
            let next_r = rq.pending.get(1).map(|m| m.t_ns).or_else(|| rq.predicted_next());
            let mut partners = Vec::new();
            let mut wait = false;
            for (&s, q) in self.robots.iter().filter(|(&s, _)| s != r) {
                match q.pending.front() {
                    Some(c) if c.t_ns - t > self.config.window_ns => {}
                    Some(c) => match next_r {
                        Some(tn) if (tn - c.t_ns).abs() < (c.t_ns - t).abs() => {} // c belongs with r's next frame
                        Some(_) => partners.push(s),
                        None if waited_out => partners.push(s),
                        None => wait = true,
                    },
                    None => {
                        let hopeless = q.predicted_next().is_some_and(|p| p - t > self.config.window_ns);
                        if !hopeless && !waited_out {
                            wait = true;
                        }
                    }
                }
            }
            if wait {
                break;
            }
            let mut members = Vec::with_capacity(partners.len() + 1);
            for s in std::iter::once(r).chain(partners) {
                if let Some(m) = self.robots.get_mut(&s).and_then(|q| q.pending.pop_front()) {
                    members.push(m);
                }
            }
            self.frontier_ns = Some(self.frontier_ns.map_or(t, |f| f.max(t)));
            self.emit(members, now_ns, false);
        }
    }

    fn emit(&mut self, mut members: Vec<Member<T>>, now_ns: i64, late: bool) {
        members.sort_by_key(|m| m.robot_id);
        let Some(anchor) = members.iter().min_by_key(|m| (m.t_ns, m.robot_id)) else {
            return;
        };
        let (anchor_robot, sync_wait_ns) = (anchor.robot_id, now_ns - anchor.arrived_ns);
        if members.len() > 1 {
            self.stats.paired_sets += 1;
            self.stats.paired_frames += members.len() as u64;
        } else if self.config.unpaired == UnpairedPolicy::Drop && !late {
            self.stats.dropped += 1;
            return;
        } else {
            self.stats.single_sets += 1;
        }
        self.out.push_back(FusionSet { members, anchor_robot, sync_wait_ns, late });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: i64 = 1_000_000;

    /// Feeds frames (robot, capture ms, arrival ms) in arrival order, ticking timeouts, and
    /// returns the sets as (robot, capture ms) lists.
    fn run(config: PairingConfig, frames: &[(u32, i64, i64)], until_ms: i64) -> (Vec<Vec<(u32, i64)>>, PairingStats) {
        let mut p = Pairer::new(config);
        p.add_robot(1);
        p.add_robot(2);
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
            while let Some(s) = p.poll_fused() {
                out.push(s.members.iter().map(|m| (m.robot_id, m.t_ns / MS)).collect());
            }
            now += MS;
        }
        (out, p.stats())
    }

    fn two_robots(phase_ms: i64, n: i64) -> Vec<(u32, i64, i64)> {
        (0..n).flat_map(|k| [(1, 33 * k, 33 * k + 1), (2, 33 * k + phase_ms, 33 * k + phase_ms + 1)]).collect()
    }

    #[test]
    fn in_phase_streams_pair_frame_for_frame() {
        let (sets, stats) = run(PairingConfig::default(), &two_robots(10, 20), 1_000);
        assert_eq!(sets.len(), 20);
        for (k, s) in sets.iter().enumerate() {
            assert_eq!(s, &vec![(1, 33 * k as i64), (2, 33 * k as i64 + 10)]);
        }
        assert_eq!(stats.paired_frames, 40);
    }

    #[test]
    fn more_than_half_a_period_out_of_phase_pairs_with_the_next_frame() {
        // robot 2 trails by 25 ms: its frame is nearer robot 1's *next* frame (8 ms) than this one
        let (sets, stats) = run(PairingConfig::default(), &two_robots(25, 20), 1_000);
        assert_eq!(sets[0], vec![(1, 0)], "the very first frame has no partner");
        for s in &sets[1..sets.len() - 1] {
            assert_eq!(s.len(), 2, "{s:?}");
            assert_eq!(s[0].1 - s[1].1, 8, "robot 1's frame 8 ms after robot 2's: {s:?}");
        }
        assert_eq!(stats.frames, 40);
        assert_eq!(stats.paired_frames + stats.single_sets, 40, "every frame accounted for");
    }

    #[test]
    fn jitter_and_reordering_keep_true_partners() {
        let mut frames = two_robots(12, 30);
        // arrival jitter of up to 9 ms that reorders robot 2's frames among robot 1's
        for (i, f) in frames.iter_mut().enumerate() {
            f.2 += [0, 9, 3, 7, 1, 5][i % 6];
        }
        let (sets, _) = run(PairingConfig::default(), &frames, 2_000);
        let pairs: Vec<_> = sets.iter().filter(|s| s.len() == 2).collect();
        assert_eq!(pairs.len(), 30);
        assert!(pairs.iter().all(|s| s[1].1 - s[0].1 == 12));
    }

    #[test]
    fn a_gap_fuses_the_orphan_alone_without_waiting() {
        let mut frames = two_robots(10, 10);
        frames.retain(|f| !(f.0 == 2 && f.1 == 33 * 4 + 10)); // robot 2 loses frame 4
        let (sets, stats) = run(PairingConfig::default(), &frames, 1_000);
        assert!(sets.contains(&vec![(1, 132)]), "{sets:?}");
        assert_eq!(stats.single_sets, 1);
        assert_eq!(stats.paired_sets, 9);
    }

    #[test]
    fn a_silent_robot_costs_one_deadline_then_frames_pass_alone() {
        let mut p: Pairer<()> = Pairer::new(PairingConfig { deadline_ns: 40 * MS, ..Default::default() });
        p.add_robot(2); // expected but silent
        p.handle_frame(MS, 1, 0, ());
        assert!(p.poll_fused().is_none(), "waits for robot 2");
        assert_eq!(p.poll_timeout(), Some(41 * MS));
        p.handle_timeout(41 * MS);
        let s = p.poll_fused().unwrap();
        assert!(s.is_single());
        assert_eq!(s.sync_wait_ns, 40 * MS);
        p.remove_robot(42 * MS, 2);
        p.handle_frame(60 * MS, 1, 33 * MS, ());
        assert!(p.poll_fused().is_some(), "no waiting once robot 2 is known gone");
    }

    #[test]
    fn late_and_duplicate_frames_are_counted() {
        let mut frames = two_robots(10, 5);
        frames.push((2, 10, 400)); // robot 2's first frame again, much later
        frames.push((1, 5, 401)); // older than everything emitted
        let (sets, stats) = run(PairingConfig::default(), &frames, 1_000);
        assert_eq!(stats.duplicates, 1);
        assert_eq!(stats.late, 1);
        assert!(sets.contains(&vec![(1, 5)]));
    }

    #[test]
    fn drop_policy_counts_unpaired_frames() {
        let frames: Vec<_> = (0..5).map(|k| (1u32, 33 * k, 33 * k + 1)).collect();
        let config = PairingConfig { unpaired: UnpairedPolicy::Drop, deadline_ns: 10 * MS, ..Default::default() };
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
