//! The `cpml/occupancy/map` queries: selector parameters → [`MapQuery`] → `OccupancyMapReply`.
//!
//! Parameters (Zenoh selector syntax, `;`-separated; coordinates in metres, global frame):
//!
//! | parameter | meaning |
//! | --- | --- |
//! | *(none)* | the whole map's occupied voxels |
//! | `box=x0,y0,z0,x1,y1,z1` | voxels overlapping the box (lower corner first) |
//! | `point=x,y,z` | the voxel containing the point: known? occupied? probability, age |
//! | `grid=RES` | 2-D projection at RES m per cell (over `box` if given, else the map's extent) |
//! | `min_p=P` | voxel lists: voxels with probability ≥ P (default: occupied, p > 0.5) |
//! | `page=K`, `limit=N` | voxel lists: page K (from 0) of N voxels (default and most: `max_page_voxels`) |
//!
//! Anything else — an unknown or repeated parameter, a non-numeric or non-finite value, an
//! inverted box, a resolution finer than a voxel, a region or grid beyond the configured
//! limits, a page past the end — is a [`QueryError`] whose message says what to change.

use cpml_proto::v1;
use cpml_proto::wire;

use crate::map::{OccupancyMap, VoxelKey, VoxelState};

/// The parameters a query may carry.
pub const PARAMETERS: [&str; 6] = ["box", "point", "grid", "min_p", "page", "limit"];

/// Largest coordinate magnitude accepted, metres (far beyond any arena; keeps indices in i32).
const MAX_COORDINATE_M: f64 = 1e6;

/// An axis-aligned box, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    /// Lower corner.
    pub min_m: [f64; 3],
    /// Upper corner.
    pub max_m: [f64; 3],
}

/// Which voxels a list keeps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ProbabilityFilter {
    /// Occupied ones (probability above the map's `occupied`).
    Occupied,
    /// Probability at least this.
    AtLeast(f32),
}

/// A parsed query.
#[derive(Debug, Clone, PartialEq)]
pub enum MapQuery {
    /// Voxels of the whole map (`region` None) or of a box.
    Voxels {
        /// The box, if any.
        region: Option<Aabb>,
        /// The probability filter.
        filter: ProbabilityFilter,
        /// Page, from 0.
        page: u32,
        /// Voxels per page.
        limit: u32,
    },
    /// One point.
    Point([f64; 3]),
    /// A 2-D grid.
    Grid {
        /// The region (None: the map's extent).
        region: Option<Aabb>,
        /// Cell side, metres.
        resolution_m: f64,
    },
}

/// Why a query was refused. The message is what the client sees.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum QueryError {
    /// A parameter this queryable does not know.
    #[error("unknown selector parameter '{0}' (known: box, point, grid, min_p, page, limit)")]
    UnknownParameter(String),
    /// A parameter given twice.
    #[error("selector parameter '{0}' is given more than once")]
    Repeated(String),
    /// A value that does not parse or is out of range.
    #[error("{param}={value}: {why}")]
    Invalid {
        /// The parameter.
        param: &'static str,
        /// Its value as sent.
        value: String,
        /// What is wrong.
        why: String,
    },
    /// Parameters that do not go together.
    #[error("{0}")]
    Conflict(String),
    /// An answer beyond the configured bounds.
    #[error("{0}")]
    TooLarge(String),
}

impl QueryError {
    /// A stable short name for counting refusals by kind.
    pub fn kind(&self) -> &'static str {
        match self {
            QueryError::UnknownParameter(_) => "unknown_parameter",
            QueryError::Repeated(_) => "repeated_parameter",
            QueryError::Invalid { .. } => "invalid_value",
            QueryError::Conflict(_) => "conflict",
            QueryError::TooLarge(_) => "too_large",
        }
    }
}

fn numbers<const N: usize>(param: &'static str, value: &str) -> Result<[f64; N], QueryError> {
    let invalid = |why: String| QueryError::Invalid { param, value: value.to_owned(), why };
    let parts: Vec<&str> = value.split(',').map(str::trim).collect();
    if parts.len() != N {
        return Err(invalid(format!("expected {N} comma-separated numbers, got {}", parts.len())));
    }
    let mut out = [0.0; N];
    for (o, p) in out.iter_mut().zip(&parts) {
        let v: f64 = p.parse().map_err(|_| invalid(format!("'{p}' is not a number")))?;
        if !v.is_finite() || v.abs() > MAX_COORDINATE_M {
            return Err(invalid(format!("{p} is not a finite number within ±{MAX_COORDINATE_M} m")));
        }
        *o = v;
    }
    Ok(out)
}

fn parse_box(value: &str, max_extent_m: f64) -> Result<Aabb, QueryError> {
    let v = numbers::<6>("box", value)?;
    let (min_m, max_m) = ([v[0], v[1], v[2]], [v[3], v[4], v[5]]);
    for (axis, name) in ["x", "y", "z"].iter().enumerate() {
        if min_m[axis] > max_m[axis] {
            return Err(QueryError::Invalid {
                param: "box",
                value: value.to_owned(),
                why: format!(
                    "inverted along {name} ({} > {}): give the lower corner x0,y0,z0 first",
                    min_m[axis], max_m[axis]
                ),
            });
        }
        let extent = max_m[axis] - min_m[axis];
        if extent > max_extent_m {
            return Err(QueryError::TooLarge(format!(
                "box spans {extent} m along {name}; at most {max_extent_m} m (map.max_extent_m): query smaller boxes"
            )));
        }
    }
    Ok(Aabb { min_m, max_m })
}

impl MapQuery {
    /// Parses selector parameters (name, value) against `map`'s limits.
    pub fn parse<'a>(
        parameters: impl IntoIterator<Item = (&'a str, &'a str)>,
        map: &OccupancyMap,
    ) -> Result<MapQuery, QueryError> {
        let limits = map.config();
        let mut given: [Option<&str>; 6] = [None; 6];
        // names starting with '_' are Zenoh's own (e.g. `_time`)
        for (name, value) in parameters.into_iter().filter(|(name, _)| !name.starts_with('_')) {
            let slot = PARAMETERS
                .iter()
                .position(|p| *p == name)
                .ok_or_else(|| QueryError::UnknownParameter(name.chars().take(64).collect()))?;
            if given[slot].replace(value).is_some() {
                return Err(QueryError::Repeated(name.to_owned()));
            }
        }
        let [region, point, grid, min_p, page, limit] = given;
        let region = region.map(|v| parse_box(v, limits.max_extent_m)).transpose()?;
        let list_only = [("min_p", min_p), ("page", page), ("limit", limit)];
        let refuse_list_params = |kind: &str| match list_only.iter().find(|(_, v)| v.is_some()) {
            Some((name, _)) => Err(QueryError::Conflict(format!(
                "{name} applies to voxel lists (the whole map or a box), not to a {kind} query"
            ))),
            None => Ok(()),
        };
        if let Some(value) = point {
            if region.is_some() || grid.is_some() {
                return Err(QueryError::Conflict("point cannot be combined with box or grid".into()));
            }
            refuse_list_params("point")?;
            return Ok(MapQuery::Point(numbers::<3>("point", value)?));
        }
        if let Some(value) = grid {
            refuse_list_params("grid")?;
            let [resolution_m] = numbers::<1>("grid", value)?;
            let voxel_m = map.voxel_m();
            if resolution_m < voxel_m * (1.0 - 1e-9) || resolution_m > limits.max_extent_m {
                return Err(QueryError::Invalid {
                    param: "grid",
                    value: value.to_owned(),
                    why: format!(
                        "the resolution must lie between the voxel size {voxel_m} m and {} m",
                        limits.max_extent_m
                    ),
                });
            }
            if let Some(b) = region {
                grid_shape(&b, resolution_m, limits.max_grid_cells)?;
            }
            return Ok(MapQuery::Grid { region, resolution_m });
        }
        let filter = match min_p {
            None => ProbabilityFilter::Occupied,
            Some(value) => {
                let [p] = numbers::<1>("min_p", value)?;
                if !(0.0..=1.0).contains(&p) {
                    return Err(QueryError::Invalid {
                        param: "min_p",
                        value: value.to_owned(),
                        why: "a probability must lie in [0, 1]".into(),
                    });
                }
                ProbabilityFilter::AtLeast(p as f32)
            }
        };
        let count = |param: &'static str, value: &str| {
            value.trim().parse::<u32>().map_err(|_| QueryError::Invalid {
                param,
                value: value.to_owned(),
                why: "expected a whole number ≥ 0".into(),
            })
        };
        let page = page.map(|v| count("page", v)).transpose()?.unwrap_or(0);
        let limit = limit.map(|v| count("limit", v)).transpose()?.unwrap_or(limits.max_page_voxels);
        if limit == 0 || limit > limits.max_page_voxels {
            return Err(QueryError::Invalid {
                param: "limit",
                value: limit.to_string(),
                why: format!("voxels per page must lie in 1..={} (map.max_page_voxels)", limits.max_page_voxels),
            });
        }
        Ok(MapQuery::Voxels { region, filter, page, limit })
    }
}

/// Columns and rows of a grid over `b`, refused beyond `max_cells`.
fn grid_shape(b: &Aabb, resolution_m: f64, max_cells: u64) -> Result<(u32, u32), QueryError> {
    // the epsilon keeps 0.2 / 0.2 (= 1.000…1 in floating point) one cell, not two
    let side = |axis: usize| ((((b.max_m[axis] - b.min_m[axis]) / resolution_m) - 1e-9).ceil() as u64).max(1);
    let (w, h) = (side(0), side(1));
    if w.saturating_mul(h) > max_cells {
        return Err(QueryError::TooLarge(format!(
            "a {w} × {h} grid has more than {max_cells} cells (map.max_grid_cells): use a coarser grid or a smaller box"
        )));
    }
    Ok((w as u32, h as u32))
}

fn voxel_message(map: &OccupancyMap, key: VoxelKey, s: VoxelState) -> v1::MapVoxel {
    v1::MapVoxel {
        ix: key[0],
        iy: key[1],
        iz: key[2],
        probability: s.probability,
        robot_ids: map.robot_ids(&s),
        observed_ns: s.observed_ns,
    }
}

/// The key range of the voxels overlapping a box.
fn key_range(map: &OccupancyMap, b: &Aabb) -> (VoxelKey, VoxelKey) {
    (map.key_of(b.min_m), map.key_of(b.max_m))
}

/// Answers `query` from `map` at `reply_ns` (server clock).
pub fn answer(map: &OccupancyMap, query: &MapQuery, reply_ns: i64) -> Result<v1::OccupancyMapReply, QueryError> {
    let answer = match query {
        MapQuery::Voxels { region, filter, page, limit } => {
            let keep = |s: &VoxelState| match filter {
                ProbabilityFilter::Occupied => map.is_occupied(s.log_odds),
                ProbabilityFilter::AtLeast(p) => s.probability >= *p,
            };
            let (lo, hi) = region.as_ref().map_or(([i32::MIN; 3], [i32::MAX; 3]), |b| key_range(map, b));
            let matched = map.voxels_in(lo, hi).filter(|(_, s)| keep(s));
            let (page, limit) = (*page as usize, *limit as usize);
            let mut total = 0usize;
            let mut voxels = Vec::new();
            for (i, (k, s)) in matched.enumerate() {
                total += 1;
                if i / limit == page {
                    voxels.push(voxel_message(map, k, s));
                }
            }
            let pages = total.div_ceil(limit).max(1);
            if page >= pages {
                return Err(QueryError::Invalid {
                    param: "page",
                    value: page.to_string(),
                    why: format!("there are {pages} page(s) of {limit} voxels ({total} voxels)"),
                });
            }
            let (min_probability, occupied_only) = match filter {
                ProbabilityFilter::Occupied => (map.config().occupied as f32, true),
                ProbabilityFilter::AtLeast(p) => (*p, false),
            };
            v1::occupancy_map_reply::Answer::Voxels(v1::MapVoxels {
                voxels,
                total: total as u64,
                page: page as u32,
                pages: pages as u32,
                min_probability,
                occupied_only,
            })
        }
        MapQuery::Point(p) => {
            let key = map.key_of(*p);
            let state = map.voxel(key);
            let [x_m, y_m, z_m] = *p;
            let [ix, iy, iz] = key;
            v1::occupancy_map_reply::Answer::Point(match state {
                Some(s) => v1::MapPoint {
                    x_m,
                    y_m,
                    z_m,
                    ix,
                    iy,
                    iz,
                    known: true,
                    occupied: map.is_occupied(s.log_odds),
                    probability: s.probability,
                    age_ns: (reply_ns - s.observed_ns).max(0),
                    robot_ids: map.robot_ids(&s),
                    observed_ns: s.observed_ns,
                },
                None => v1::MapPoint { x_m, y_m, z_m, ix, iy, iz, probability: 0.5, ..Default::default() },
            })
        }
        MapQuery::Grid { region, resolution_m } => {
            let v = map.voxel_m();
            let region = region.or_else(|| {
                map.bounds().map(|(lo, hi)| Aabb {
                    min_m: lo.map(|i| f64::from(i) * v),
                    max_m: hi.map(|i| (f64::from(i) + 1.0) * v),
                })
            });
            let region = region.unwrap_or(Aabb { min_m: [0.0; 3], max_m: [0.0; 3] });
            let (width, height) = grid_shape(&region, *resolution_m, map.config().max_grid_cells)?;
            let mut best = vec![-1i8; width as usize * height as usize];
            let (lo, hi) = key_range(map, &region);
            for (k, s) in map.voxels_in(lo, hi) {
                let centre = |axis: usize| (f64::from(k[axis]) + 0.5) * v - region.min_m[axis];
                let (col, row) = ((centre(0) / resolution_m).floor(), (centre(1) / resolution_m).floor());
                if col < 0.0 || row < 0.0 || col >= f64::from(width) || row >= f64::from(height) {
                    continue;
                }
                let cell = &mut best[row as usize * width as usize + col as usize];
                *cell = (*cell).max((s.probability * 100.0).round() as i8);
            }
            v1::occupancy_map_reply::Answer::Grid(v1::MapGrid {
                origin_x_m: region.min_m[0],
                origin_y_m: region.min_m[1],
                resolution_m: *resolution_m as f32,
                width,
                height,
                cells: best.into_iter().map(|c| c as u8).collect(),
                z_min_m: region.min_m[2],
                z_max_m: region.max_m[2],
            })
        }
    };
    Ok(v1::OccupancyMapReply {
        header: Some(wire::header(0, map.frames(), reply_ns)),
        map_timestamp_ns: map.time_ns(),
        newest_frame_ns: map.newest_frame_ns(),
        newest_frame_age_ns: if map.frames() == 0 { 0 } else { (reply_ns - map.newest_frame_ns()).max(0) },
        voxel_size_m: map.voxel_m() as f32,
        frames: map.frames(),
        map_voxels: map.len() as u64,
        regions: Vec::new(), // the server names its regions and the hall's
        hall_regions: Vec::new(),
        answer: Some(answer),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::testing::frame;
    use crate::map::MapConfig;
    use v1::occupancy_map_reply::Answer;

    /// A known map (no decay): a 3 × 2 occupied block at z index 2, one free voxel, one
    /// voxel at p = 0.7 seen by robot 2 only.
    fn known_map(config: MapConfig) -> OccupancyMap {
        let mut map = OccupancyMap::new(MapConfig { decay_s: 0.0, ..config }, 0.1).unwrap();
        let mut block: Vec<(VoxelKey, f32, &[u32])> = Vec::new();
        for ix in 10..13 {
            for iy in 20..22 {
                block.push(([ix, iy, 2], 0.9, &[1, 2]));
            }
        }
        block.push(([0, 0, 0], 0.1, &[1]));
        map.integrate(&frame(1.0, &block)).unwrap();
        block.pop();
        map.integrate(&frame(2.0, &block)).unwrap(); // the block: two hits → p = 0.8448
        map.integrate(&frame(3.0, &[([50, 50, 5], 0.9, &[2])])).unwrap(); // one hit → 0.7
        map
    }

    fn ask(map: &OccupancyMap, params: &str) -> Result<v1::OccupancyMapReply, QueryError> {
        let pairs = params.split(';').filter(|s| !s.is_empty()).map(|kv| kv.split_once('=').unwrap_or((kv, "")));
        answer(map, &MapQuery::parse(pairs, map)?, 4_000_000_000)
    }

    fn voxels(r: &v1::OccupancyMapReply) -> &v1::MapVoxels {
        match &r.answer {
            Some(Answer::Voxels(v)) => v,
            other => panic!("not a voxel list: {other:?}"),
        }
    }

    #[test]
    fn the_whole_map_lists_occupied_voxels_in_key_order_with_the_map_times() {
        let map = known_map(MapConfig::default());
        let r = ask(&map, "").unwrap();
        assert_eq!(
            (r.map_timestamp_ns, r.newest_frame_ns, r.newest_frame_age_ns),
            (3_000_000_000, 2_990_000_000, 1_010_000_000)
        );
        assert_eq!((r.frames, r.map_voxels), (3, 8));
        let v = voxels(&r);
        assert_eq!((v.total, v.page, v.pages, v.occupied_only), (7, 0, 1, true));
        assert_eq!([v.voxels[0].ix, v.voxels[0].iy, v.voxels[0].iz], [10, 20, 2]);
        assert!((v.voxels[0].probability - 0.844_8).abs() < 1e-4, "{}", v.voxels[0].probability);
        assert_eq!(v.voxels[0].robot_ids, vec![1, 2]);
        assert_eq!(v.voxels[0].observed_ns, 1_990_000_000);
        assert_eq!(v.voxels.last().map(|v| (v.ix, v.robot_ids.clone())), Some((50, vec![2])));
        // min_p: the free voxel (0.4) joins at 0.3, the 0.7 voxel leaves at 0.8
        assert_eq!(voxels(&ask(&map, "min_p=0.3").unwrap()).total, 8);
        assert_eq!(voxels(&ask(&map, "min_p=0.8").unwrap()).total, 6);
    }

    #[test]
    fn a_box_returns_the_voxels_that_overlap_it() {
        let map = known_map(MapConfig::default());
        // x 1.05..1.15 → ix 10..11, y 2.0..2.05 → iy 20, z 0.2..0.3 → iz 2..3
        let r = ask(&map, "box=1.05,2.0,0.2,1.15,2.05,0.3").unwrap();
        let keys: Vec<_> = voxels(&r).voxels.iter().map(|v| (v.ix, v.iy, v.iz)).collect();
        assert_eq!(keys, vec![(10, 20, 2), (11, 20, 2)]);
        assert_eq!(voxels(&ask(&map, "box=-1,-1,-1,0.05,0.05,0.05").unwrap()).total, 0);
        assert_eq!(voxels(&ask(&map, "box=-1,-1,-1,0.05,0.05,0.05;min_p=0").unwrap()).total, 1);
    }

    #[test]
    fn a_point_says_known_occupied_probability_and_age() {
        let map = known_map(MapConfig::default());
        let Some(Answer::Point(p)) = ask(&map, "point=5.05,5.01,0.55").unwrap().answer else { panic!() };
        assert_eq!((p.ix, p.iy, p.iz, p.known, p.occupied), (50, 50, 5, true, true));
        assert!((p.probability - 0.7).abs() < 1e-6);
        assert_eq!((p.robot_ids.clone(), p.observed_ns, p.age_ns), (vec![2], 2_990_000_000, 1_010_000_000));
        let Some(Answer::Point(p)) = ask(&map, "point=0.05,0.05,0.05").unwrap().answer else { panic!() };
        assert!(p.known && !p.occupied && (p.probability - 0.4).abs() < 1e-6);
        let Some(Answer::Point(p)) = ask(&map, "point=-3,-3,1").unwrap().answer else { panic!() };
        assert_eq!((p.ix, p.iy, p.iz, p.known, p.occupied, p.probability), (-30, -30, 10, false, false, 0.5));
    }

    #[test]
    fn a_grid_projects_the_highest_probability_per_column() {
        let map = known_map(MapConfig::default());
        // 0.2 m cells over x 1.0..1.4, y 2.0..2.2: columns ix 10,11 → col 0; 12 → col 1
        let Some(Answer::Grid(g)) = ask(&map, "grid=0.2;box=1.0,2.0,0,1.4,2.2,1").unwrap().answer else { panic!() };
        assert_eq!((g.width, g.height, g.origin_x_m, g.origin_y_m), (2, 1, 1.0, 2.0));
        assert_eq!(g.cells, vec![84, 84]);
        // the whole map's extent: 0.0..5.1 × 0.0..5.1 at 1 m → 6 × 6; unknown cells are -1
        let Some(Answer::Grid(g)) = ask(&map, "grid=1").unwrap().answer else { panic!() };
        assert_eq!((g.width, g.height), (6, 6));
        let cell = |col: usize, row: usize| g.cells[row * 6 + col] as i8;
        assert_eq!((cell(0, 0), cell(1, 2), cell(5, 5), cell(3, 3)), (40, 84, 70, -1));
    }

    #[test]
    fn large_answers_are_paged_and_large_grids_refused() {
        let map = known_map(MapConfig { max_page_voxels: 4, max_grid_cells: 100, ..Default::default() });
        let r = ask(&map, "").unwrap();
        let v = voxels(&r);
        assert_eq!((v.voxels.len(), v.total, v.pages), (4, 7, 2));
        let second = ask(&map, "page=1").unwrap();
        assert_eq!(voxels(&second).voxels.len(), 3);
        assert_eq!(voxels(&ask(&map, "limit=3;page=2").unwrap()).voxels.len(), 1);
        let e = ask(&map, "page=2").unwrap_err().to_string();
        assert!(e.contains("2 page(s)"), "{e}");
        let e = ask(&map, "limit=5").unwrap_err().to_string();
        assert!(e.contains("max_page_voxels"), "{e}");
        let e = ask(&map, "grid=0.1;box=0,0,0,5,5,1").unwrap_err();
        assert!(matches!(e, QueryError::TooLarge(_)) && e.to_string().contains("max_grid_cells"), "{e}");
        // the whole map at 0.1 m is 51 × 51 > 100 cells
        assert!(matches!(ask(&map, "grid=0.1"), Err(QueryError::TooLarge(_))));
    }

    #[test]
    fn malformed_selectors_get_clear_messages() {
        let map = known_map(MapConfig::default());
        let cases = [
            ("box=0,0,zero,1,1,1", "'zero' is not a number"),
            ("box=0,0,0,1,1", "expected 6 comma-separated numbers, got 5"),
            ("box=5,0,0,1,1,1", "inverted along x"),
            ("box=0,0,0,1,1,inf", "not a finite number"),
            ("box=0,0,0,1,NaN,1", "not a finite number"),
            ("box=0,0,0,1e5,1,1", "max_extent_m"),
            ("point=1,2", "expected 3"),
            ("grid=0", "between the voxel size"),
            ("grid=0.01", "between the voxel size"),
            ("grid=1e9", "not a finite number"),
            ("grid=-1", "between the voxel size"),
            ("min_p=1.5", "[0, 1]"),
            ("page=-1", "whole number"),
            ("limit=0", "1..=10000"),
            ("bx=0,0,0,1,1,1", "unknown selector parameter 'bx'"),
            ("box=0,0,0,1,1,1;box=0,0,0,1,1,1", "more than once"),
            ("point=1,1,1;box=0,0,0,1,1,1", "cannot be combined"),
            ("grid=0.5;min_p=0.2", "min_p applies to voxel lists"),
            ("point=1,1,1;page=1", "page applies to voxel lists"),
        ];
        for (params, expect) in cases {
            let e = ask(&map, params).unwrap_err().to_string();
            assert!(e.contains(expect), "{params}: {e}");
        }
    }
}
