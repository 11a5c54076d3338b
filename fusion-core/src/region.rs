//! Regions: a hall split between fusion servers (`docs/regions.md`).
//!
//! A region is an axis-aligned rectangle of the arena, half-open (`[x_min, x_max) ×
//! [y_min, y_max)`), so every point of the floor belongs to exactly one region of a plan that
//! tiles the arena — the plan is refused unless it does. A server owns some regions at a time
//! (its primaries, plus any it has taken over as a standby). It fuses the robots whose pose
//! lies in an owned region or within the hand-over margin of one, so a robot crossing a
//! boundary is fused by both servers while it is near it, and it publishes only the voxels
//! whose centres lie in its owned regions: the map keeps one answer per voxel.

use serde::{Deserialize, Serialize};

use cpml_world::Arena;

/// One region of a plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Region {
    /// Its name: letters, digits, `-` and `_` (it becomes a key chunk).
    pub name: String,
    /// West edge (inclusive), metres, arena frame.
    pub x_min_m: f64,
    /// East edge (exclusive).
    pub x_max_m: f64,
    /// South edge (inclusive).
    pub y_min_m: f64,
    /// North edge (exclusive).
    pub y_max_m: f64,
}

impl Region {
    /// The band `[x_min, x_max)` across the whole hall (any y within ±1 km): two of them
    /// split a hall into west and east.
    pub fn x_band(name: &str, x_min_m: f64, x_max_m: f64) -> Region {
        Region { name: name.to_owned(), x_min_m, x_max_m, y_min_m: -1e3, y_max_m: 1e3 }
    }

    /// Whether `(x, y)` lies in the region (half-open).
    pub fn contains(&self, x_m: f64, y_m: f64) -> bool {
        (self.x_min_m..self.x_max_m).contains(&x_m) && (self.y_min_m..self.y_max_m).contains(&y_m)
    }

    /// Whether `(x, y)` lies in the region grown by `margin_m` on every side.
    pub fn contains_within(&self, x_m: f64, y_m: f64, margin_m: f64) -> bool {
        x_m >= self.x_min_m - margin_m
            && x_m <= self.x_max_m + margin_m
            && y_m >= self.y_min_m - margin_m
            && y_m <= self.y_max_m + margin_m
    }
}

/// A plan that cannot be used; the message names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct RegionError {
    /// The field (`regions.area[1].x_max_m`, `regions.primary`, …).
    pub field: String,
    /// What is wrong.
    pub message: String,
}

/// A checked plan: regions tiling the arena, and the hand-over margin.
#[derive(Debug, Clone, PartialEq)]
pub struct RegionPlan {
    areas: Vec<Region>,
    handover_margin_m: f64,
}

/// Whether `name` can be a key chunk and a config name.
pub fn valid_name(name: &str) -> bool {
    !name.is_empty() && name.len() <= 64 && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
}

impl RegionPlan {
    /// Checks `areas` against `arena`: valid names, unique, finite non-empty rectangles that
    /// together cover the arena's floor exactly once (no gap, no overlap); a margin in
    /// [0, 10] m.
    pub fn new(areas: Vec<Region>, handover_margin_m: f64, arena: &Arena) -> Result<Self, RegionError> {
        let err = |field: String, message: String| RegionError { field, message };
        if areas.is_empty() {
            return Err(err("regions.area".into(), "name at least one region".into()));
        }
        if !(handover_margin_m.is_finite() && (0.0..=10.0).contains(&handover_margin_m)) {
            return Err(err("regions.handover_margin_m".into(), format!("{handover_margin_m} must be in [0, 10] m")));
        }
        for (i, r) in areas.iter().enumerate() {
            let field = |f: &str| format!("regions.area[{i}].{f}");
            if !valid_name(&r.name) {
                return Err(err(field("name"), format!("{:?}: use 1–64 letters, digits, '-' or '_'", r.name)));
            }
            if areas[..i].iter().any(|o| o.name == r.name) {
                return Err(err(field("name"), format!("{:?} is named twice", r.name)));
            }
            for (f, v) in
                [("x_min_m", r.x_min_m), ("x_max_m", r.x_max_m), ("y_min_m", r.y_min_m), ("y_max_m", r.y_max_m)]
            {
                if !v.is_finite() {
                    return Err(err(field(f), format!("{v} is not a finite number")));
                }
            }
            if r.x_min_m >= r.x_max_m {
                return Err(err(field("x_max_m"), format!("{} must exceed x_min_m {}", r.x_max_m, r.x_min_m)));
            }
            if r.y_min_m >= r.y_max_m {
                return Err(err(field("y_max_m"), format!("{} must exceed y_min_m {}", r.y_max_m, r.y_min_m)));
            }
        }
        // Every edge splits the floor into cells no region edge crosses: each cell's centre
        // must lie in exactly one region, which is exact for rectangles.
        let cuts = |lo: f64, hi: f64, edges: &mut dyn Iterator<Item = f64>| {
            let mut v: Vec<f64> = std::iter::once(lo).chain(edges.filter(|e| *e > lo && *e < hi)).chain([hi]).collect();
            v.sort_by(f64::total_cmp);
            v.dedup();
            v
        };
        let xs = cuts(arena.x_min_m, arena.x_max_m, &mut areas.iter().flat_map(|r| [r.x_min_m, r.x_max_m]));
        let ys = cuts(arena.y_min_m, arena.y_max_m, &mut areas.iter().flat_map(|r| [r.y_min_m, r.y_max_m]));
        for x in xs.windows(2) {
            for y in ys.windows(2) {
                let (cx, cy) = ((x[0] + x[1]) / 2.0, (y[0] + y[1]) / 2.0);
                let holders: Vec<&str> = areas.iter().filter(|r| r.contains(cx, cy)).map(|r| r.name.as_str()).collect();
                match holders.as_slice() {
                    [_] => {}
                    [] => {
                        return Err(err(
                            "regions.area".into(),
                            format!("no region covers ({cx:.2}, {cy:.2}) m: the regions must tile the arena"),
                        ))
                    }
                    many => {
                        return Err(err(
                            "regions.area".into(),
                            format!("regions {} overlap at ({cx:.2}, {cy:.2}) m", many.join(" and ")),
                        ))
                    }
                }
            }
        }
        Ok(RegionPlan { areas, handover_margin_m })
    }

    /// The regions.
    pub fn areas(&self) -> &[Region] {
        &self.areas
    }

    /// The hand-over margin, metres.
    pub fn handover_margin_m(&self) -> f64 {
        self.handover_margin_m
    }

    /// The region named `name`.
    pub fn area(&self, name: &str) -> Option<&Region> {
        self.areas.iter().find(|r| r.name == name)
    }

    /// Checks that every name in `names` is a region of the plan; `field` names the list.
    pub fn check_names(&self, names: &[String], field: &str) -> Result<(), RegionError> {
        match names.iter().find(|n| self.area(n).is_none()) {
            Some(n) => Err(RegionError {
                field: field.to_owned(),
                message: format!(
                    "{n:?} is not a region (regions: {})",
                    self.areas.iter().map(|r| r.name.as_str()).collect::<Vec<_>>().join(", ")
                ),
            }),
            None => Ok(()),
        }
    }
}

/// The regions a server owns now, out of its plan.
#[derive(Debug, Clone, PartialEq)]
pub struct Ownership {
    plan: RegionPlan,
    owned: Vec<bool>,
}

impl Ownership {
    /// Owning the regions named in `owned` (names not in the plan are ignored: check them
    /// with [`RegionPlan::check_names`]).
    pub fn new(plan: RegionPlan, owned: &[String]) -> Self {
        let owned = plan.areas.iter().map(|r| owned.contains(&r.name)).collect();
        Ownership { plan, owned }
    }

    /// The plan.
    pub fn plan(&self) -> &RegionPlan {
        &self.plan
    }

    /// Sets the owned regions; returns whether anything changed.
    pub fn set_owned(&mut self, owned: &[String]) -> bool {
        let next: Vec<bool> = self.plan.areas.iter().map(|r| owned.contains(&r.name)).collect();
        std::mem::replace(&mut self.owned, next) != self.owned
    }

    fn owned_areas(&self) -> impl Iterator<Item = &Region> {
        self.plan.areas.iter().zip(&self.owned).filter(|(_, o)| **o).map(|(r, _)| r)
    }

    /// Names of the owned regions, in plan order.
    pub fn owned_names(&self) -> Vec<String> {
        self.owned_areas().map(|r| r.name.clone()).collect()
    }

    /// Whether a robot at `(x, y)` is fused here: in an owned region or within the margin.
    pub fn fuses_robot_at(&self, x_m: f64, y_m: f64) -> bool {
        self.owned_areas().any(|r| r.contains_within(x_m, y_m, self.plan.handover_margin_m))
    }

    /// Whether the point `(x, y)` is answered for here: it lies in an owned region.
    pub fn owns(&self, x_m: f64, y_m: f64) -> bool {
        self.owned_areas().any(|r| r.contains(x_m, y_m))
    }

    /// Whether the voxel `(ix, iy, ·)` of side `voxel_m` is answered for here: its centre
    /// lies in an owned region (the one rule the cycles, the map and its prunes share).
    pub fn owns_voxel(&self, ix: i32, iy: i32, voxel_m: f64) -> bool {
        let centre = |i: i32| (f64::from(i) + 0.5) * voxel_m;
        self.owns(centre(ix), centre(iy))
    }

    /// Whether the region named `name` is owned now.
    pub fn owns_region(&self, name: &str) -> bool {
        self.owned_areas().any(|r| r.name == name)
    }
}

/// A server's claim on a region, as its liveliness token says.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// The region's own server: it owns the region whenever it is alive.
    Primary,
    /// Takes the region while no primary is alive (the lowest-named live standby does).
    Standby,
}

impl Role {
    /// The key chunk.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Primary => "primary",
            Role::Standby => "standby",
        }
    }

    /// From a key chunk.
    pub fn parse(s: &str) -> Option<Role> {
        match s {
            "primary" => Some(Role::Primary),
            "standby" => Some(Role::Standby),
            _ => None,
        }
    }
}

/// Who owns which region, from the other servers' liveliness tokens — no coordinator: every
/// server applies the same rule to the same tokens. A server always owns its primaries. It
/// owns a standby region once no primary of it has been alive for `takeover_after_ns` and it
/// is the live standby with the lowest id; it gives the region back as soon as a primary is
/// alive again. Sans-IO: tokens in with `now`, owned regions out, [`Failover::poll_timeout`]
/// says when to look again.
#[derive(Debug, Clone)]
pub struct Failover {
    me: String,
    primary: Vec<String>,
    standby: Vec<String>,
    takeover_after_ns: i64,
    /// Live tokens of other servers: (region, role, server id).
    live: std::collections::BTreeSet<(String, Role, String)>,
    /// Per standby region, since when no primary has been alive.
    orphaned_since: std::collections::BTreeMap<String, i64>,
}

impl Failover {
    /// A server `me` (a unique id, e.g. its Zenoh session id) with its primary and standby
    /// regions, starting at `now_ns`: a standby region counts as orphaned from the start, so
    /// a primary's token has `takeover_after_ns` to arrive before it is taken.
    pub fn new(me: String, primary: Vec<String>, standby: Vec<String>, takeover_after_ns: i64, now_ns: i64) -> Self {
        let orphaned_since = standby.iter().map(|r| (r.clone(), now_ns)).collect();
        Failover { me, primary, standby, takeover_after_ns, live: Default::default(), orphaned_since }
    }

    /// A token of `server` for `region` appeared (`alive`) or vanished.
    pub fn handle_token(&mut self, now_ns: i64, region: &str, role: Role, server: &str, alive: bool) {
        if server == self.me {
            return;
        }
        let token = (region.to_owned(), role, server.to_owned());
        if alive {
            self.live.insert(token);
        } else {
            self.live.remove(&token);
        }
        if role == Role::Primary && self.standby.iter().any(|r| r == region) {
            let orphaned = !self.primary_alive(region);
            match (orphaned, self.orphaned_since.contains_key(region)) {
                (true, false) => _ = self.orphaned_since.insert(region.to_owned(), now_ns),
                (false, true) => _ = self.orphaned_since.remove(region),
                _ => {}
            }
        }
    }

    fn primary_alive(&self, region: &str) -> bool {
        self.live.iter().any(|(r, role, _)| r == region && *role == Role::Primary)
    }

    /// The regions this server owns at `now_ns`, primaries first, then standby regions in
    /// the order configured.
    pub fn owned(&self, now_ns: i64) -> Vec<String> {
        let takes = |region: &String| {
            let orphaned = self.orphaned_since.get(region).is_some_and(|t| now_ns - t >= self.takeover_after_ns);
            let lowest = !self
                .live
                .iter()
                .any(|(r, role, id)| r == region && *role == Role::Standby && id.as_str() < self.me.as_str());
            orphaned && lowest
        };
        self.primary.iter().cloned().chain(self.standby.iter().filter(|r| takes(r)).cloned()).collect()
    }

    /// When [`Failover::owned`] may next change without a token changing: the earliest
    /// pending takeover.
    pub fn poll_timeout(&self, now_ns: i64) -> Option<i64> {
        self.orphaned_since.values().map(|t| t + self.takeover_after_ns).filter(|t| *t > now_ns).min()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arena() -> Arena {
        cpml_world::Layout::load("layout1").unwrap().arena
    }

    fn halves(at_m: f64) -> Vec<Region> {
        vec![Region::x_band("west", -100.0, at_m), Region::x_band("east", at_m, 100.0)]
    }

    #[test]
    fn two_halves_tile_the_arena_and_every_point_has_one_owner() {
        let plan = RegionPlan::new(halves(0.0), 1.0, &arena()).unwrap();
        let west = Ownership::new(plan.clone(), &["west".into()]);
        let east = Ownership::new(plan, &["east".into()]);
        for x in [-5.0, -0.05, 0.0, 0.05, 5.0] {
            assert!(west.owns(x, 0.0) ^ east.owns(x, 0.0), "x = {x}");
        }
        // near the boundary both fuse the robot; far from it only its own region's server
        assert!(west.fuses_robot_at(0.9, 0.0) && east.fuses_robot_at(0.9, 0.0));
        assert!(!west.fuses_robot_at(1.1, 0.0) && east.fuses_robot_at(1.1, 0.0));
        assert_eq!(west.owned_names(), vec!["west".to_owned()]);
    }

    #[test]
    fn gaps_overlaps_and_bad_fields_are_refused_by_name() {
        let a = arena();
        let e = RegionPlan::new(vec![Region::x_band("west", -100.0, 0.0)], 1.0, &a).unwrap_err();
        assert!(e.field == "regions.area" && e.message.contains("no region covers"), "{e}");
        let mut overlap = halves(0.0);
        overlap[0].x_max_m = 1.0;
        let e = RegionPlan::new(overlap, 1.0, &a).unwrap_err();
        assert!(e.message.contains("west and east overlap"), "{e}");
        let mut bad = halves(0.0);
        bad[1].x_max_m = f64::NAN;
        assert_eq!(RegionPlan::new(bad, 1.0, &a).unwrap_err().field, "regions.area[1].x_max_m");
        let mut bad = halves(0.0);
        bad[1].name = "east/1".into();
        assert_eq!(RegionPlan::new(bad, 1.0, &a).unwrap_err().field, "regions.area[1].name");
        let mut bad = halves(0.0);
        bad[1].name = "west".into();
        assert!(RegionPlan::new(bad, 1.0, &a).unwrap_err().message.contains("named twice"));
        assert_eq!(RegionPlan::new(halves(0.0), -1.0, &a).unwrap_err().field, "regions.handover_margin_m");
        let plan = RegionPlan::new(halves(0.0), 1.0, &a).unwrap();
        let e = plan.check_names(&["north".into()], "regions.primary").unwrap_err();
        assert!(e.field == "regions.primary" && e.message.contains("west, east"), "{e}");
    }

    const MS: i64 = 1_000_000;

    #[test]
    fn a_standby_takes_an_orphaned_region_after_the_delay_and_gives_it_back() {
        let mut b = Failover::new("b".into(), vec!["east".into()], vec!["west".into()], 1_000 * MS, 0);
        assert_eq!(b.owned(0), vec!["east"]);
        b.handle_token(10 * MS, "west", Role::Primary, "a", true);
        assert_eq!((b.owned(5_000 * MS), b.poll_timeout(5_000 * MS)), (vec!["east".to_owned()], None));
        // a's token vanishes (killed): west is taken once the delay has passed, not before
        b.handle_token(6_000 * MS, "west", Role::Primary, "a", false);
        assert_eq!(b.poll_timeout(6_000 * MS), Some(7_000 * MS));
        assert_eq!(b.owned(6_999 * MS), vec!["east"]);
        assert_eq!(b.owned(7_000 * MS), vec!["east", "west"]);
        // a is back: b releases west at once
        b.handle_token(9_000 * MS, "west", Role::Primary, "a2", true);
        assert_eq!(b.owned(9_000 * MS), vec!["east"]);
        // its own tokens never count
        b.handle_token(9_000 * MS, "east", Role::Primary, "b", false);
        assert_eq!(b.owned(20_000 * MS), vec!["east"]);
    }

    #[test]
    fn of_two_standbys_the_lowest_id_takes_the_region() {
        let standby = |me: &str| {
            let mut f = Failover::new(me.into(), vec![], vec!["west".into()], 500 * MS, 0);
            f.handle_token(0, "west", Role::Standby, if me == "b" { "c" } else { "b" }, true);
            f
        };
        let (b, mut c) = (standby("b"), standby("c"));
        assert_eq!((b.owned(500 * MS), c.owned(500 * MS)), (vec!["west".to_owned()], vec![]));
        // b goes: c takes over at once (the region has been orphaned long enough)
        c.handle_token(600 * MS, "west", Role::Standby, "b", false);
        assert_eq!(c.owned(600 * MS), vec!["west"]);
    }

    #[test]
    fn ownership_changes_are_reported_once() {
        let plan = RegionPlan::new(halves(0.0), 0.5, &arena()).unwrap();
        let mut o = Ownership::new(plan, &["west".into()]);
        assert!(o.set_owned(&["west".into(), "east".into()]));
        assert!(!o.set_owned(&["east".into(), "west".into()]));
        assert!(o.owns(5.0, 0.0) && o.owns(-5.0, 0.0));
        assert!(o.set_owned(&[]));
        assert!(!o.fuses_robot_at(0.0, 0.0) && o.owned_names().is_empty());
    }
}
