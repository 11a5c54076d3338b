//! One answer from several servers' replies: a hall split into regions has one map per
//! server, each answering for its own regions (`docs/regions.md`); a client asks them all with
//! one query and merges what comes back here.
//!
//! - voxel lists: the union; a voxel two servers both answer for (only during a hand-back,
//!   before the releasing server has pruned) is kept once, its newest observation; `total`
//!   is the sum less those, `pages` the largest (page K is every server's page K);
//! - a point: the answer of a server that knows the voxel (the newest, if several);
//! - a grid: each cell the highest of the servers' cells over it (servers' grids over the same
//!   `box` line up cell for cell; without a box each server's grid covers its own part and
//!   its cells are placed by their centres on a grid over the union);
//! - frames and voxels held are summed, times are the newest, `regions` and `hall_regions`
//!   the unions (in name order, also for a single reply); [`missing_regions`] is what the
//!   replies did not cover.

use std::collections::BTreeMap;

use cpml_proto::v1;
use v1::occupancy_map_reply::Answer;

/// Replies that cannot be one answer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MergeError {
    /// Nothing to merge.
    #[error("no reply to merge")]
    Empty,
    /// Servers with different voxel sizes (their maps cannot be one map).
    #[error("the servers' voxel sizes differ ({0} m and {1} m)")]
    VoxelSize(f32, f32),
    /// Replies of different kinds (or without an answer) to one query.
    #[error("the servers answered differently: {0}")]
    Mismatch(String),
}

fn kind(a: &Option<Answer>) -> &'static str {
    match a {
        Some(Answer::Voxels(_)) => "voxels",
        Some(Answer::Point(_)) => "point",
        Some(Answer::Grid(_)) => "grid",
        None => "no answer",
    }
}

/// The hall's regions no reply answered for: a partial map (a server down, or its reply lost).
pub fn missing_regions(merged: &v1::OccupancyMapReply) -> Vec<String> {
    merged.hall_regions.iter().filter(|r| !merged.regions.contains(r)).cloned().collect()
}

/// Merges the replies of every server to one map query.
pub fn merge_replies(mut replies: Vec<v1::OccupancyMapReply>) -> Result<v1::OccupancyMapReply, MergeError> {
    if replies.len() <= 1 {
        // its regions in name order, as a merge of several names them
        let mut reply = replies.pop().ok_or(MergeError::Empty)?;
        reply.regions.sort();
        reply.hall_regions.sort();
        return Ok(reply);
    }
    let first = &replies[0];
    let (voxel_m, answer_kind) = (first.voxel_size_m, kind(&first.answer));
    for r in &replies[1..] {
        if r.voxel_size_m != voxel_m {
            return Err(MergeError::VoxelSize(voxel_m, r.voxel_size_m));
        }
        if kind(&r.answer) != answer_kind {
            return Err(MergeError::Mismatch(format!("{answer_kind} and {}", kind(&r.answer))));
        }
    }
    let header = replies.iter().filter_map(|r| r.header).max_by_key(|h| h.source_timestamp_ns);
    let names = |of: fn(&v1::OccupancyMapReply) -> &Vec<String>| {
        let mut names: Vec<String> = replies.iter().flat_map(|r| of(r).iter().cloned()).collect();
        names.sort();
        names.dedup();
        names
    };
    let (regions, hall_regions) = (names(|r| &r.regions), names(|r| &r.hall_regions));
    let with_frames = || replies.iter().filter(|r| r.frames > 0);
    let mut merged = v1::OccupancyMapReply {
        header,
        map_timestamp_ns: replies.iter().map(|r| r.map_timestamp_ns).max().unwrap_or(0),
        newest_frame_ns: replies.iter().map(|r| r.newest_frame_ns).max().unwrap_or(0),
        newest_frame_age_ns: with_frames().map(|r| r.newest_frame_age_ns).min().unwrap_or(0),
        voxel_size_m: voxel_m,
        frames: replies.iter().map(|r| r.frames).sum(),
        map_voxels: replies.iter().map(|r| r.map_voxels).sum(),
        regions,
        hall_regions,
        answer: None,
    };
    let answers: Vec<Answer> = replies.into_iter().filter_map(|r| r.answer).collect();
    merged.answer = match answers.first() {
        Some(Answer::Voxels(_)) => Some(Answer::Voxels(merge_voxels(answers)?)),
        Some(Answer::Point(_)) => {
            let points = answers.into_iter().filter_map(|a| if let Answer::Point(p) = a { Some(p) } else { None });
            points.max_by_key(|p| (p.known, p.observed_ns)).map(Answer::Point)
        }
        Some(Answer::Grid(_)) => Some(Answer::Grid(merge_grids(answers)?)),
        None => None,
    };
    Ok(merged)
}

fn merge_voxels(answers: Vec<Answer>) -> Result<v1::MapVoxels, MergeError> {
    let lists: Vec<v1::MapVoxels> =
        answers.into_iter().filter_map(|a| if let Answer::Voxels(v) = a { Some(v) } else { None }).collect();
    let first = &lists[0];
    if lists.iter().any(|l| l.occupied_only != first.occupied_only || l.page != first.page) {
        return Err(MergeError::Mismatch("voxel lists of different filters or pages".into()));
    }
    let (page, min_probability, occupied_only) = (first.page, first.min_probability, first.occupied_only);
    let total: u64 = lists.iter().map(|l| l.total).sum();
    let pages = lists.iter().map(|l| l.pages).max().unwrap_or(1);
    let mut by_key: BTreeMap<(i32, i32, i32), v1::MapVoxel> = BTreeMap::new();
    let mut twice = 0u64;
    for v in lists.into_iter().flat_map(|l| l.voxels) {
        match by_key.entry((v.ix, v.iy, v.iz)) {
            std::collections::btree_map::Entry::Vacant(e) => _ = e.insert(v),
            std::collections::btree_map::Entry::Occupied(mut e) => {
                twice += 1;
                if v.observed_ns > e.get().observed_ns {
                    e.insert(v);
                }
            }
        }
    }
    Ok(v1::MapVoxels {
        voxels: by_key.into_values().collect(),
        total: total - twice,
        page,
        pages,
        min_probability,
        occupied_only,
    })
}

fn merge_grids(answers: Vec<Answer>) -> Result<v1::MapGrid, MergeError> {
    let grids: Vec<v1::MapGrid> =
        answers.into_iter().filter_map(|a| if let Answer::Grid(g) = a { Some(g) } else { None }).collect();
    let first = &grids[0];
    let res = first.resolution_m;
    if grids.iter().any(|g| g.resolution_m != res) {
        return Err(MergeError::Mismatch("grids of different resolutions".into()));
    }
    let same_frame = grids.iter().all(|g| {
        (g.origin_x_m, g.origin_y_m, g.width, g.height)
            == (first.origin_x_m, first.origin_y_m, first.width, first.height)
    });
    // an empty map's grid (no extent) adds nothing
    let grids: Vec<&v1::MapGrid> = grids.iter().filter(|g| same_frame || g.width * g.height > 0).collect();
    let Some(&base) = grids.first() else { return Ok(first.clone()) };
    let (x0, y0) = grids.iter().fold((f64::MAX, f64::MAX), |(x, y), g| (x.min(g.origin_x_m), y.min(g.origin_y_m)));
    let r = f64::from(res);
    let right = grids.iter().map(|g| g.origin_x_m + f64::from(g.width) * r).fold(f64::MIN, f64::max);
    let top = grids.iter().map(|g| g.origin_y_m + f64::from(g.height) * r).fold(f64::MIN, f64::max);
    let (width, height) = if same_frame {
        (base.width, base.height)
    } else {
        (((right - x0) / r).round() as u32, ((top - y0) / r).round() as u32)
    };
    let mut cells = vec![-1i8; width as usize * height as usize];
    for g in &grids {
        for (i, c) in g.cells.iter().enumerate() {
            let c = *c as i8;
            if c < 0 || g.width == 0 {
                continue;
            }
            let (col, row) = ((i % g.width as usize) as f64, (i / g.width as usize) as f64);
            let x = g.origin_x_m + (col + 0.5) * r - x0;
            let y = g.origin_y_m + (row + 0.5) * r - y0;
            let (tc, tr) = ((x / r).floor(), (y / r).floor());
            if tc < 0.0 || tr < 0.0 || tc >= f64::from(width) || tr >= f64::from(height) {
                continue;
            }
            let cell = &mut cells[tr as usize * width as usize + tc as usize];
            *cell = (*cell).max(c);
        }
    }
    Ok(v1::MapGrid {
        origin_x_m: x0,
        origin_y_m: y0,
        resolution_m: res,
        width,
        height,
        cells: cells.into_iter().map(|c| c as u8).collect(),
        z_min_m: grids.iter().map(|g| g.z_min_m).fold(f64::MAX, f64::min),
        z_max_m: grids.iter().map(|g| g.z_max_m).fold(f64::MIN, f64::max),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::testing::frame;
    use crate::map::{MapConfig, OccupancyMap, VoxelKey};
    use crate::query::{answer, MapQuery};

    /// Two servers' maps of a hall split at x = 0: voxels on either side, and one voxel
    /// both hold (a hand-back not yet pruned), newer in the east map.
    fn split_maps() -> (OccupancyMap, OccupancyMap, OccupancyMap) {
        let config = MapConfig { decay_s: 0.0, ..MapConfig::default() };
        let (mut west, mut east, mut whole) = (
            OccupancyMap::new(config, 0.1).unwrap(),
            OccupancyMap::new(config, 0.1).unwrap(),
            OccupancyMap::new(config, 0.1).unwrap(),
        );
        let w: Vec<(VoxelKey, f32, &[u32])> = vec![([-20, 5, 2], 0.9, &[1]), ([-3, 5, 2], 0.9, &[1])];
        let e: Vec<(VoxelKey, f32, &[u32])> = vec![([4, 7, 2], 0.9, &[2]), ([30, -2, 3], 0.9, &[2])];
        west.integrate(&frame(1.5, &w)).unwrap();
        east.integrate(&frame(1.5, &e)).unwrap();
        let all: Vec<(VoxelKey, f32, &[u32])> = w.iter().chain(&e).cloned().collect();
        whole.integrate(&frame(1.5, &all)).unwrap();
        (west, east, whole)
    }

    fn reply(map: &OccupancyMap, q: &MapQuery) -> v1::OccupancyMapReply {
        answer(map, q, 2_000_000_000).unwrap()
    }

    #[test]
    fn the_merged_answer_is_the_one_map_s_answer() {
        let (west, east, whole) = split_maps();
        let parse = |s: &str, m: &OccupancyMap| {
            MapQuery::parse(s.split(';').filter(|p| !p.is_empty()).map(|p| p.split_once('=').unwrap()), m).unwrap()
        };
        for selector in ["", "grid=0.2;box=-3,-1,0,4,2,1", "point=0.45,0.75,0.25", "point=-9,9,0"] {
            let q = parse(selector, &whole);
            let merged = merge_replies(vec![reply(&west, &q), reply(&east, &q)]).unwrap();
            assert_eq!(merged.answer, reply(&whole, &q).answer, "{selector:?}");
            assert_eq!((merged.frames, merged.map_voxels), (2, 4), "{selector:?}");
        }
        // grids without a box: each server's covers its own part; merged, every occupied
        // cell of the one map is occupied
        let q = parse("grid=0.1", &whole);
        let Some(Answer::Grid(g)) = merge_replies(vec![reply(&west, &q), reply(&east, &q)]).unwrap().answer else {
            panic!("a grid")
        };
        let Some(Answer::Grid(one)) = reply(&whole, &q).answer else { panic!("a grid") };
        assert_eq!(
            (g.origin_x_m, g.origin_y_m, g.width, g.height),
            (one.origin_x_m, one.origin_y_m, one.width, one.height)
        );
        assert_eq!(g.cells, one.cells);
    }

    #[test]
    fn a_voxel_both_servers_hold_is_kept_once_and_mismatches_are_refused() {
        let (west, mut east, _) = split_maps();
        east.integrate(&frame(3.0, &[([-3, 5, 2], 0.9, &[2])])).unwrap();
        let q = MapQuery::parse(std::iter::empty(), &west).unwrap();
        let Some(Answer::Voxels(v)) = merge_replies(vec![reply(&west, &q), reply(&east, &q)]).unwrap().answer else {
            panic!("voxels")
        };
        let keys: Vec<_> = v.voxels.iter().map(|x| (x.ix, x.iy, x.iz)).collect();
        assert_eq!((keys.len(), v.total), (4, 4), "{keys:?}");
        let shared = v.voxels.iter().find(|x| (x.ix, x.iy) == (-3, 5)).unwrap();
        assert_eq!(shared.robot_ids, vec![2], "the newest observation: east's");
        let point = MapQuery::Point([0.0; 3]);
        let e = merge_replies(vec![reply(&west, &q), reply(&east, &point)]).unwrap_err();
        assert!(matches!(e, MergeError::Mismatch(_)), "{e}");
        let coarse = OccupancyMap::new(MapConfig::default(), 0.2).unwrap();
        let e = merge_replies(vec![reply(&west, &q), reply(&coarse, &q)]).unwrap_err();
        assert_eq!(e, MergeError::VoxelSize(0.1, 0.2));
        assert_eq!(merge_replies(vec![]).unwrap_err(), MergeError::Empty);
    }
}
