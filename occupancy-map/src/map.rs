//! Log-odds fusion of occupancy frames, OctoMap-style, with decay.
//!
//! Each voxel keeps a log-odds `L` (0 = unknown, p = 0.5). A frame that contains the voxel is
//! an observation: a *hit* when the model called it occupied (probability above the frame's
//! decision threshold) adds `logit(hit)`, otherwise a *miss* adds `logit(miss)`; the sum is
//! clamped to `[logit(clamp_min), logit(clamp_max)]` so the map stays able to change its mind.
//! Between observations `L` relaxes linearly toward 0 at `logit(clamp_max) / decay_s` per
//! second: a voxel at full confidence that nobody sees any more is unknown again after
//! `decay_s`, and is then dropped. Decay is applied lazily from the voxel's last update to the
//! map's time, which is the publication time of the newest integrated frame; the map is
//! therefore a pure function of the frames it was given, whatever the wall clock says.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use cpml_proto::v1;

/// A voxel index: `floor(p / voxel_m)` per axis, global frame.
pub type VoxelKey = [i32; 3];

/// The `[map]` table of the server's configuration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MapConfig {
    /// Keep a map and serve queries.
    pub enabled: bool,
    /// Probability of an observation that calls the voxel occupied (OctoMap: 0.7).
    pub hit: f64,
    /// Probability of an observation that calls it free (OctoMap: 0.4).
    pub miss: f64,
    /// Lowest and highest probability a voxel can hold (OctoMap: 0.12, 0.97).
    pub clamp_min: f64,
    /// See `clamp_min`.
    pub clamp_max: f64,
    /// A voxel is occupied above this probability.
    pub occupied: f64,
    /// Seconds for a voxel at `clamp_max` that nobody observes to become unknown; 0 = no decay.
    pub decay_s: f64,
    /// Most voxels the map holds; new ones beyond it are refused (counted).
    pub max_voxels: usize,
    /// Most voxels in one reply page (larger answers are paged).
    pub max_page_voxels: u32,
    /// Most cells in one 2-D grid reply (larger grids are refused).
    pub max_grid_cells: u64,
    /// Largest side of a queried box or grid, metres.
    pub max_extent_m: f64,
}

impl Default for MapConfig {
    fn default() -> Self {
        MapConfig {
            enabled: true,
            hit: 0.7,
            miss: 0.4,
            clamp_min: 0.12,
            clamp_max: 0.97,
            occupied: 0.5,
            decay_s: 2.0,
            max_voxels: 1_000_000,
            max_page_voxels: 10_000,
            max_grid_cells: 1_000_000,
            max_extent_m: 200.0,
        }
    }
}

/// A `[map]` setting out of range; `field` is its name.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct MapConfigError {
    /// The field, e.g. `map.hit`.
    pub field: &'static str,
    /// What is wrong.
    pub message: String,
}

impl MapConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), MapConfigError> {
        let err = |field, message: String| Err(MapConfigError { field, message });
        for (field, p) in [("map.hit", self.hit), ("map.miss", self.miss), ("map.clamp_min", self.clamp_min)] {
            if !(p > 0.0 && p < 1.0) {
                return err(field, format!("{p} must lie strictly between 0 and 1"));
            }
        }
        if !(self.clamp_max > 0.0 && self.clamp_max < 1.0) {
            return err("map.clamp_max", format!("{} must lie strictly between 0 and 1", self.clamp_max));
        }
        if self.hit <= 0.5 || self.miss >= 0.5 {
            return err("map.hit", format!("hit ({}) must be above 0.5 and miss ({}) below it", self.hit, self.miss));
        }
        if !(self.clamp_min < 0.5 && self.clamp_max > 0.5) {
            return err("map.clamp_min", "clamp_min must be below 0.5 and clamp_max above it".into());
        }
        if !(self.occupied > 0.0 && self.occupied < 1.0) {
            return err("map.occupied", format!("{} must lie strictly between 0 and 1", self.occupied));
        }
        if !(self.decay_s.is_finite() && self.decay_s >= 0.0) {
            return err("map.decay_s", format!("{} must be a finite number of seconds ≥ 0", self.decay_s));
        }
        if self.max_voxels == 0 {
            return err("map.max_voxels", "must be at least 1".into());
        }
        if self.max_page_voxels == 0 {
            return err("map.max_page_voxels", "must be at least 1".into());
        }
        if self.max_grid_cells == 0 {
            return err("map.max_grid_cells", "must be at least 1".into());
        }
        if !(self.max_extent_m.is_finite() && self.max_extent_m > 0.0) {
            return err("map.max_extent_m", format!("{} must be a positive number of metres", self.max_extent_m));
        }
        Ok(())
    }
}

/// Why a frame was not integrated (the map is unchanged).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MapError {
    /// The frame's voxels are not the map's.
    #[error("frame voxel size {frame_m} m differs from the map's {map_m} m")]
    VoxelSize {
        /// In the frame.
        frame_m: f64,
        /// The map's.
        map_m: f64,
    },
    /// A probability outside [0, 1] or not finite.
    #[error("voxel {index}: probability {probability} is not in [0, 1]")]
    Probability {
        /// Position in the frame.
        index: usize,
        /// The value.
        probability: f32,
    },
    /// The frame has no header (so no time).
    #[error("frame has no header")]
    MissingHeader,
}

/// One voxel as of the map's time. Its robots are a bit set over the map's registry, named
/// by [`OccupancyMap::robot_ids`] only for voxels that make it into an answer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoxelState {
    /// Log-odds after decay.
    pub log_odds: f32,
    /// Its probability.
    pub probability: f32,
    /// Capture time (server clock) of the newest frame that observed it.
    pub observed_ns: i64,
    robots: u64,
}

#[derive(Debug, Clone, Copy)]
pub(crate) struct Cell {
    pub(crate) log_odds: f32,
    /// Map time of the last update (decay runs from here).
    pub(crate) updated_ns: i64,
    pub(crate) observed_ns: i64,
    /// Bit i = `robots[i]` contributed.
    pub(crate) robots: u64,
}

/// The cells and robot registry of a map, for its snapshot.
pub(crate) struct Parts<'a> {
    pub(crate) cells: &'a BTreeMap<VoxelKey, Cell>,
    pub(crate) robots: &'a [u32],
}

/// Robots a map can name per voxel (bits of a `u64`).
pub const MAX_ROBOTS: usize = 64;

/// What integrating a frame did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Integrated {
    /// Voxels updated.
    pub updated: usize,
    /// Voxels new to the map.
    pub added: usize,
    /// New voxels refused because the map is full.
    pub refused: usize,
}

/// The persistent map.
#[derive(Debug, Clone)]
pub struct OccupancyMap {
    config: MapConfig,
    voxel_m: f64,
    cells: BTreeMap<VoxelKey, Cell>,
    l_hit: f32,
    l_miss: f32,
    l_min: f32,
    l_max: f32,
    l_occupied: f32,
    /// Log-odds lost per ns without observation (0: no decay).
    decay_per_ns: f64,
    robots: Vec<u32>,
    map_time_ns: i64,
    newest_frame_ns: i64,
    frames: u64,
    refused_voxels: u64,
    unnamed_robots: u64,
}

fn logit(p: f64) -> f32 {
    (p / (1.0 - p)).ln() as f32
}

/// Probability of a log-odds.
pub fn probability(log_odds: f32) -> f32 {
    1.0 / (1.0 + (-log_odds).exp())
}

/// Frames between sweeps that drop voxels decayed to unknown.
const PRUNE_EVERY: u64 = 32;

impl OccupancyMap {
    /// An empty map of `voxel_m` voxels (the graph's).
    pub fn new(config: MapConfig, voxel_m: f64) -> Result<Self, MapConfigError> {
        config.validate()?;
        if !(voxel_m.is_finite() && voxel_m > 0.0) {
            return Err(MapConfigError { field: "graph.voxel_m", message: format!("{voxel_m} must be positive") });
        }
        let l_max = logit(config.clamp_max);
        let decay_per_ns = if config.decay_s > 0.0 { f64::from(l_max) / (config.decay_s * 1e9) } else { 0.0 };
        Ok(OccupancyMap {
            config,
            voxel_m,
            cells: BTreeMap::new(),
            l_hit: logit(config.hit),
            l_miss: logit(config.miss),
            l_min: logit(config.clamp_min),
            l_max,
            l_occupied: logit(config.occupied),
            decay_per_ns,
            robots: Vec::new(),
            map_time_ns: 0,
            newest_frame_ns: 0,
            frames: 0,
            refused_voxels: 0,
            unnamed_robots: 0,
        })
    }

    /// The settings.
    pub fn config(&self) -> &MapConfig {
        &self.config
    }

    /// Voxel side, metres.
    pub fn voxel_m(&self) -> f64 {
        self.voxel_m
    }

    /// The map's time: publication time of the newest integrated frame (server clock, ns).
    pub fn time_ns(&self) -> i64 {
        self.map_time_ns
    }

    /// Keeps the voxels whose keys `keep` accepts (e.g. after a region went to another
    /// server); how many were removed.
    pub fn retain(&mut self, mut keep: impl FnMut(VoxelKey) -> bool) -> usize {
        let before = self.cells.len();
        self.cells.retain(|k, _| keep(*k));
        before - self.cells.len()
    }

    /// Capture time of the newest contributing radar frame.
    pub fn newest_frame_ns(&self) -> i64 {
        self.newest_frame_ns
    }

    /// Frames integrated.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Voxels held (some may have decayed to unknown since the last sweep).
    pub fn len(&self) -> usize {
        self.cells.len()
    }

    /// True when no voxel is held.
    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }

    /// New voxels refused because the map was full.
    pub fn refused_voxels(&self) -> u64 {
        self.refused_voxels
    }

    /// Contributions not recorded per voxel because more than [`MAX_ROBOTS`] robots were seen.
    pub fn unnamed_robots(&self) -> u64 {
        self.unnamed_robots
    }

    /// The voxel containing a point.
    pub fn key_of(&self, p: [f64; 3]) -> VoxelKey {
        p.map(|v| (v / self.voxel_m).floor().clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32)
    }

    /// Whether a probability counts as occupied.
    pub fn is_occupied(&self, log_odds: f32) -> bool {
        log_odds > self.l_occupied
    }

    fn decayed(&self, cell: &Cell) -> f32 {
        let dt = (self.map_time_ns - cell.updated_ns).max(0) as f64;
        let loss = (dt * self.decay_per_ns) as f32;
        let l = cell.log_odds;
        if l > 0.0 {
            (l - loss).max(0.0)
        } else {
            (l + loss).min(0.0)
        }
    }

    fn robot_bit(&mut self, robot: u32) -> Option<u64> {
        let slot = match self.robots.iter().position(|r| *r == robot) {
            Some(slot) => slot,
            None if self.robots.len() < MAX_ROBOTS => {
                self.robots.push(robot);
                self.robots.len() - 1
            }
            None => return None,
        };
        Some(1 << slot)
    }

    fn state(&self, cell: &Cell) -> VoxelState {
        let log_odds = self.decayed(cell);
        VoxelState { log_odds, probability: probability(log_odds), observed_ns: cell.observed_ns, robots: cell.robots }
    }

    /// The robots that contributed to a voxel, ascending.
    pub fn robot_ids(&self, state: &VoxelState) -> Vec<u32> {
        let mut ids: Vec<u32> =
            self.robots.iter().enumerate().filter(|(i, _)| state.robots & (1 << i) != 0).map(|(_, r)| *r).collect();
        ids.sort_unstable();
        ids
    }

    /// Fuses one occupancy frame. A frame that fails validation changes nothing.
    pub fn integrate(&mut self, frame: &v1::OccupancyFrame) -> Result<Integrated, MapError> {
        let header = frame.header.as_ref().ok_or(MapError::MissingHeader)?;
        if (f64::from(frame.voxel_size_m) - self.voxel_m).abs() > 1e-6 {
            return Err(MapError::VoxelSize { frame_m: f64::from(frame.voxel_size_m), map_m: self.voxel_m });
        }
        if let Some((index, v)) = frame.voxels.iter().enumerate().find(|(_, v)| !(0.0..=1.0).contains(&v.probability)) {
            return Err(MapError::Probability { index, probability: v.probability });
        }
        // an older frame (e.g. reordered in a recording) still counts, but never moves time back
        self.map_time_ns = self.map_time_ns.max(header.source_timestamp_ns);
        let observed_ns = frame.latency.as_ref().map_or(header.source_timestamp_ns, |l| l.sensor_timestamp_ns);
        self.newest_frame_ns = self.newest_frame_ns.max(observed_ns);
        self.frames += 1;
        if self.frames.is_multiple_of(PRUNE_EVERY) || self.cells.len() >= self.config.max_voxels {
            self.prune();
        }
        let threshold = f64::from(frame.decision_threshold);
        let threshold = if threshold > 0.0 && threshold < 1.0 { threshold } else { self.config.occupied };
        let mut done = Integrated::default();
        for v in &frame.voxels {
            let mut robots = 0u64;
            for r in &v.robot_ids {
                match self.robot_bit(*r) {
                    Some(bit) => robots |= bit,
                    None => self.unnamed_robots += 1,
                }
            }
            let key = [v.ix, v.iy, v.iz];
            let step = if f64::from(v.probability) > threshold { self.l_hit } else { self.l_miss };
            let now = self.map_time_ns;
            let before = match self.cells.get(&key) {
                Some(cell) => Some(self.decayed(cell)),
                None if self.cells.len() >= self.config.max_voxels => {
                    done.refused += 1;
                    self.refused_voxels += 1;
                    continue;
                }
                None => None,
            };
            let log_odds = (before.unwrap_or(0.0) + step).clamp(self.l_min, self.l_max);
            let cell = self.cells.entry(key).or_insert(Cell { log_odds: 0.0, updated_ns: now, observed_ns, robots: 0 });
            cell.log_odds = log_odds;
            cell.updated_ns = now;
            cell.observed_ns = cell.observed_ns.max(observed_ns);
            cell.robots |= robots;
            done.updated += 1;
            done.added += usize::from(before.is_none());
        }
        Ok(done)
    }

    pub(crate) fn parts(&self) -> Parts<'_> {
        Parts { cells: &self.cells, robots: &self.robots }
    }

    /// The lowest and highest log-odds a voxel can hold.
    pub(crate) fn clamp_bounds(&self) -> (f32, f32) {
        (self.l_min, self.l_max)
    }

    /// Replaces the whole state with a checked snapshot's: cells, robot registry,
    /// `[map time, newest frame]` and `[frames, refused voxels, unnamed robots]`.
    pub(crate) fn restore_parts(
        &mut self,
        cells: BTreeMap<VoxelKey, Cell>,
        robots: Vec<u32>,
        [map_time_ns, newest_frame_ns]: [i64; 2],
        [frames, refused_voxels, unnamed_robots]: [u64; 3],
    ) {
        self.cells = cells;
        self.robots = robots;
        (self.map_time_ns, self.newest_frame_ns) = (map_time_ns, newest_frame_ns);
        (self.frames, self.refused_voxels, self.unnamed_robots) = (frames, refused_voxels, unnamed_robots);
    }

    /// Drops the voxels whose evidence has decayed away.
    pub fn prune(&mut self) {
        let (now, rate) = (self.map_time_ns, self.decay_per_ns);
        if rate == 0.0 {
            return;
        }
        self.cells.retain(|_, c| f64::from(c.log_odds.abs()) > (now - c.updated_ns).max(0) as f64 * rate);
    }

    /// The voxel at `key`, if it is known (observed and not decayed to unknown).
    pub fn voxel(&self, key: VoxelKey) -> Option<VoxelState> {
        self.cells.get(&key).map(|c| self.state(c)).filter(|s| s.log_odds != 0.0)
    }

    /// Every known voxel with `lo <= key <= hi` on each axis, in key order.
    pub fn voxels_in(&self, lo: VoxelKey, hi: VoxelKey) -> impl Iterator<Item = (VoxelKey, VoxelState)> + '_ {
        // the key order is x-major: one range covers the x slab, y and z are filtered
        let range = if lo[0] <= hi[0] {
            self.cells.range([lo[0], i32::MIN, i32::MIN]..=[hi[0], i32::MAX, i32::MAX])
        } else {
            self.cells.range([0, 0, 0]..[0, 0, 0])
        };
        range
            .filter(move |(k, _)| (lo[1]..=hi[1]).contains(&k[1]) && (lo[2]..=hi[2]).contains(&k[2]))
            .map(|(k, c)| (*k, self.state(c)))
            .filter(|(_, s)| s.log_odds != 0.0)
    }

    /// Every known voxel, in key order.
    pub fn voxels(&self) -> impl Iterator<Item = (VoxelKey, VoxelState)> + '_ {
        self.cells.iter().map(|(k, c)| (*k, self.state(c))).filter(|(_, s)| s.log_odds != 0.0)
    }

    /// Lowest and highest voxel key held, per axis (None when empty).
    pub fn bounds(&self) -> Option<(VoxelKey, VoxelKey)> {
        let mut keys = self.cells.keys();
        let first = *keys.next()?;
        Some(keys.fold((first, first), |(lo, hi), k| {
            ([0, 1, 2].map(|i| lo[i].min(k[i])), [0, 1, 2].map(|i| hi[i].max(k[i])))
        }))
    }
}

/// Frames for tests and benchmarks.
#[doc(hidden)]
pub mod testing {
    use cpml_proto::v1;

    use super::VoxelKey;

    /// A frame published at `t_s` (sensor time 10 ms earlier), threshold 0.5, 0.1 m voxels,
    /// with `(key, probability, robots)`.
    pub fn frame(t_s: f64, voxels: &[(VoxelKey, f32, &[u32])]) -> v1::OccupancyFrame {
        let t_ns = (t_s * 1e9) as i64;
        v1::OccupancyFrame {
            header: Some(cpml_proto::wire::header(0, 0, t_ns)),
            voxel_size_m: 0.1,
            decision_threshold: 0.5,
            latency: Some(v1::LatencyBreakdown { sensor_timestamp_ns: t_ns - 10_000_000, ..Default::default() }),
            voxels: voxels
                .iter()
                .map(|(k, p, r)| v1::OccupiedVoxel {
                    ix: k[0],
                    iy: k[1],
                    iz: k[2],
                    probability: *p,
                    robot_ids: r.to_vec(),
                    ..Default::default()
                })
                .collect(),
            ..Default::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::testing::frame;
    use super::*;

    fn no_decay() -> MapConfig {
        MapConfig { decay_s: 0.0, ..Default::default() }
    }

    const L_HIT: f32 = 0.847_297_9; // ln(0.7 / 0.3)
    const L_MISS: f32 = -0.405_465_1; // ln(0.4 / 0.6)
    const L_MAX: f32 = 3.476_099_6; // ln(0.97 / 0.03)
    const L_MIN: f32 = -1.992_430_1; // ln(0.12 / 0.88)

    #[test]
    fn hits_and_misses_add_octomap_log_odds() {
        let mut map = OccupancyMap::new(no_decay(), 0.1).unwrap();
        let k = [3, -4, 5];
        map.integrate(&frame(1.0, &[(k, 0.9, &[1])])).unwrap();
        let v = map.voxel(k).unwrap();
        assert!((v.log_odds - L_HIT).abs() < 1e-6, "{}", v.log_odds);
        assert!((v.probability - 0.7).abs() < 1e-6);
        // hit, hit, miss: 2 * 0.8473 - 0.4055 = 1.2891 → p = 0.7840
        map.integrate(&frame(1.1, &[(k, 0.6, &[2])])).unwrap();
        map.integrate(&frame(1.2, &[(k, 0.2, &[1])])).unwrap();
        let v = map.voxel(k).unwrap();
        assert!((v.log_odds - (2.0 * L_HIT + L_MISS)).abs() < 1e-5, "{}", v.log_odds);
        assert!((v.probability - 0.784_0).abs() < 1e-4, "{}", v.probability);
        assert_eq!(map.robot_ids(&v), vec![1, 2]);
        assert_eq!(v.observed_ns, 1_190_000_000);
        assert!(map.is_occupied(v.log_odds));
        // a voxel only ever missed is known and free: p = 0.4
        map.integrate(&frame(1.3, &[([0, 0, 0], 0.1, &[1])])).unwrap();
        let free = map.voxel([0, 0, 0]).unwrap();
        assert!((free.probability - 0.4).abs() < 1e-6 && !map.is_occupied(free.log_odds));
        assert_eq!(map.frames(), 4);
    }

    #[test]
    fn the_frame_threshold_decides_hit_or_miss() {
        let mut map = OccupancyMap::new(no_decay(), 0.1).unwrap();
        let mut f = frame(1.0, &[([0, 0, 0], 0.35, &[1])]);
        f.decision_threshold = 0.3;
        map.integrate(&f).unwrap();
        assert!((map.voxel([0, 0, 0]).unwrap().log_odds - L_HIT).abs() < 1e-6);
    }

    #[test]
    fn log_odds_clamp_at_both_ends() {
        let mut map = OccupancyMap::new(no_decay(), 0.1).unwrap();
        for i in 0..10 {
            map.integrate(&frame(f64::from(i), &[([1, 1, 1], 1.0, &[1]), ([2, 2, 2], 0.0, &[1])])).unwrap();
        }
        let hot = map.voxel([1, 1, 1]).unwrap();
        let cold = map.voxel([2, 2, 2]).unwrap();
        assert!((hot.log_odds - L_MAX).abs() < 1e-6 && (hot.probability - 0.97).abs() < 1e-6);
        assert!((cold.log_odds - L_MIN).abs() < 1e-6 && (cold.probability - 0.12).abs() < 1e-6);
        // from the clamp, one miss moves it at once (OctoMap's point of clamping)
        map.integrate(&frame(11.0, &[([1, 1, 1], 0.0, &[1])])).unwrap();
        assert!((map.voxel([1, 1, 1]).unwrap().log_odds - (L_MAX + L_MISS)).abs() < 1e-5);
    }

    #[test]
    fn unobserved_voxels_decay_linearly_to_unknown_and_are_dropped() {
        // decay_s = 2: 3.4761 log-odds per 2 s = 1.7380 per s
        let mut map = OccupancyMap::new(MapConfig { decay_s: 2.0, ..Default::default() }, 0.1).unwrap();
        map.integrate(&frame(0.0, &[([0, 0, 0], 0.9, &[1]), ([5, 0, 0], 0.1, &[2])])).unwrap();
        // 0.25 s later, another voxel is seen: the map's time moves, the first decays
        map.integrate(&frame(0.25, &[([9, 9, 0], 0.9, &[1])])).unwrap();
        let v = map.voxel([0, 0, 0]).unwrap();
        let expect = L_HIT - 0.25 * L_MAX / 2.0; // 0.8473 - 0.4345 = 0.4128
        assert!((v.log_odds - expect).abs() < 1e-5, "{} vs {expect}", v.log_odds);
        // the free voxel relaxes toward 0 from below: -0.4055 + 0.4345 → 0 (unknown)
        assert!(map.voxel([5, 0, 0]).is_none());
        // an observation adds to the decayed value
        map.integrate(&frame(0.5, &[([0, 0, 0], 0.9, &[1])])).unwrap();
        // (0.8473 - 0.5 s · 1.7380 = -0.0217 → stops at 0), then + 0.8473
        assert!((map.voxel([0, 0, 0]).unwrap().log_odds - L_HIT).abs() < 1e-6);
        // past its decay, a voxel is unknown: queries skip it and a sweep removes it
        map.integrate(&frame(10.0, &[([1, 1, 1], 0.9, &[1])])).unwrap();
        assert!(map.voxel([0, 0, 0]).is_none() && map.voxel([9, 9, 0]).is_none());
        assert_eq!(map.voxels().count(), 1);
        map.prune();
        assert_eq!(map.len(), 1);
    }

    #[test]
    fn a_full_confidence_voxel_clears_after_decay_s() {
        let mut map = OccupancyMap::new(MapConfig { decay_s: 1.0, ..Default::default() }, 0.1).unwrap();
        for i in 0..8 {
            map.integrate(&frame(f64::from(i) * 0.01, &[([0, 0, 0], 1.0, &[1])])).unwrap();
        }
        map.integrate(&frame(0.07 + 0.9, &[([1, 0, 0], 1.0, &[1])])).unwrap();
        let v = map.voxel([0, 0, 0]).unwrap();
        assert!((v.log_odds - 0.1 * L_MAX).abs() < 1e-4, "{}", v.log_odds);
        map.integrate(&frame(0.07 + 1.0001, &[([1, 0, 0], 1.0, &[1])])).unwrap();
        assert!(map.voxel([0, 0, 0]).is_none());
    }

    #[test]
    fn bad_frames_change_nothing() {
        let mut map = OccupancyMap::new(no_decay(), 0.1).unwrap();
        map.integrate(&frame(1.0, &[([0, 0, 0], 0.9, &[1])])).unwrap();
        let mut f = frame(2.0, &[([0, 0, 0], 0.9, &[1]), ([1, 0, 0], f32::NAN, &[1])]);
        assert!(matches!(map.integrate(&f), Err(MapError::Probability { index: 1, .. })));
        f.voxels[1].probability = 1.5;
        assert!(map.integrate(&f).is_err());
        let mut f = frame(2.0, &[([0, 0, 0], 0.9, &[1])]);
        f.voxel_size_m = 0.2;
        assert!(matches!(map.integrate(&f), Err(MapError::VoxelSize { .. })));
        f.header = None;
        assert_eq!(map.integrate(&f), Err(MapError::MissingHeader));
        assert_eq!((map.frames(), map.time_ns(), map.len()), (1, 1_000_000_000, 1));
        assert!((map.voxel([0, 0, 0]).unwrap().log_odds - L_HIT).abs() < 1e-6);
    }

    #[test]
    fn a_full_map_refuses_new_voxels_and_keeps_updating_old_ones() {
        let mut map = OccupancyMap::new(MapConfig { max_voxels: 2, decay_s: 0.0, ..Default::default() }, 0.1).unwrap();
        let done =
            map.integrate(&frame(1.0, &[([0, 0, 0], 0.9, &[1]), ([1, 0, 0], 0.9, &[1]), ([2, 0, 0], 0.9, &[1])]));
        assert_eq!(done.unwrap(), Integrated { updated: 2, added: 2, refused: 1 });
        let done = map.integrate(&frame(2.0, &[([1, 0, 0], 0.9, &[1])])).unwrap();
        assert_eq!(done, Integrated { updated: 1, added: 0, refused: 0 });
        assert_eq!((map.len(), map.refused_voxels()), (2, 1));
    }

    #[test]
    fn bad_settings_name_the_field() {
        let e = |c: MapConfig| OccupancyMap::new(c, 0.1).unwrap_err().to_string();
        assert!(e(MapConfig { hit: 1.2, ..Default::default() }).starts_with("map.hit"));
        assert!(e(MapConfig { hit: 0.3, ..Default::default() }).starts_with("map.hit"));
        assert!(e(MapConfig { clamp_max: 0.4, ..Default::default() }).starts_with("map.clamp_min"));
        assert!(e(MapConfig { decay_s: -1.0, ..Default::default() }).starts_with("map.decay_s"));
        assert!(e(MapConfig { max_page_voxels: 0, ..Default::default() }).starts_with("map.max_page_voxels"));
        let t: Result<MapConfig, _> = toml::from_str("hits = 0.7");
        assert!(t.unwrap_err().to_string().contains("hits"));
    }
}
