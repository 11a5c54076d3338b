//! Point filters (SPEC §5.3). Order and parameters come from configuration; every filter
//! counts what it removed.

use std::collections::{BTreeMap, VecDeque};

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::kdtree::KdTree;
use crate::point::FusedPoint;

/// One filter stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Filter {
    /// Keep points inside an axis-aligned box (global x, y).
    ArenaBox {
        /// Minimum x, m.
        x_min_m: f64,
        /// Maximum x, m.
        x_max_m: f64,
        /// Minimum y, m.
        y_min_m: f64,
        /// Maximum y, m.
        y_max_m: f64,
    },
    /// Keep points with at least this SNR.
    Snr {
        /// dB.
        min_db: f64,
    },
    /// Keep points between two heights (global z).
    Height {
        /// m.
        min_m: f64,
        /// m.
        max_m: f64,
    },
    /// Keep points within ± this azimuth of the boresight (sensor frame).
    FieldOfView {
        /// Degrees.
        half_angle_deg: f64,
    },
    /// Statistical outlier removal: drop points whose mean distance to their `neighbours`
    /// nearest neighbours exceeds μ + `std_ratio`·σ over the cloud.
    Outlier {
        /// k.
        neighbours: usize,
        /// Multiple of σ.
        std_ratio: f64,
    },
    /// Keep a point only if its robot saw something within `radius_m` in one of its previous
    /// `frames` frames (stateful; drops transient artefacts).
    Temporal {
        /// m.
        radius_m: f64,
        /// Frames of history.
        frames: usize,
    },
}

impl Filter {
    /// Short name for counters.
    pub fn name(&self) -> &'static str {
        match self {
            Filter::ArenaBox { .. } => "arena_box",
            Filter::Snr { .. } => "snr",
            Filter::Height { .. } => "height",
            Filter::FieldOfView { .. } => "field_of_view",
            Filter::Outlier { .. } => "outlier",
            Filter::Temporal { .. } => "temporal",
        }
    }

    /// Checks parameters; the error names the filter and field.
    pub fn validate(&self) -> Result<(), FilterError> {
        let bad = |field: &'static str, why: &'static str| Err(FilterError { filter: self.name(), field, why });
        let finite = |v: f64| v.is_finite();
        match *self {
            Filter::ArenaBox { x_min_m, x_max_m, y_min_m, y_max_m } => {
                if !(finite(x_min_m) && finite(x_max_m) && x_min_m < x_max_m) {
                    return bad("x_min_m/x_max_m", "must be finite with min < max");
                }
                if !(finite(y_min_m) && finite(y_max_m) && y_min_m < y_max_m) {
                    return bad("y_min_m/y_max_m", "must be finite with min < max");
                }
            }
            Filter::Snr { min_db } if !finite(min_db) => return bad("min_db", "must be finite"),
            Filter::Height { min_m, max_m } if !(finite(min_m) && finite(max_m) && min_m < max_m) => {
                return bad("min_m/max_m", "must be finite with min < max")
            }
            Filter::FieldOfView { half_angle_deg } if !(half_angle_deg > 0.0 && half_angle_deg <= 180.0) => {
                return bad("half_angle_deg", "must be in (0, 180]")
            }
            Filter::Outlier { neighbours, std_ratio } => {
                if neighbours == 0 || neighbours > 100 {
                    return bad("neighbours", "must be in 1..=100");
                }
                if !(std_ratio.is_finite() && std_ratio >= 0.0) {
                    return bad("std_ratio", "must be a non-negative number");
                }
            }
            Filter::Temporal { radius_m, frames } => {
                if !(radius_m.is_finite() && radius_m > 0.0) {
                    return bad("radius_m", "must be positive");
                }
                if frames == 0 || frames > 30 {
                    return bad("frames", "must be in 1..=30");
                }
            }
            _ => {}
        }
        Ok(())
    }
}

/// A filter parameter out of range.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("filter {filter}: {field} {why}")]
pub struct FilterError {
    /// The filter's name (`arena_box`, `snr`, …).
    pub filter: &'static str,
    /// The field.
    pub field: &'static str,
    /// What it must be.
    pub why: &'static str,
}

/// The thesis's chain [T 4.1.4]: arena box, SNR ≥ 5 dB, height 0.05–2.5 m, FoV ±60°,
/// outlier removal with k = 20 and 3σ.
pub fn thesis_filters() -> Vec<Filter> {
    vec![
        Filter::ArenaBox { x_min_m: -10.0, x_max_m: 10.5, y_min_m: -5.0, y_max_m: 6.0 },
        Filter::Snr { min_db: 5.0 },
        Filter::Height { min_m: 0.05, max_m: 2.5 },
        Filter::FieldOfView { half_angle_deg: 60.0 },
        Filter::Outlier { neighbours: 20, std_ratio: 3.0 },
    ]
}

/// Filters in order, with the state the temporal filter needs.
#[derive(Debug, Clone)]
pub struct FilterChain {
    filters: Vec<Filter>,
    history: BTreeMap<u32, VecDeque<Vec<Point3<f32>>>>,
}

impl FilterChain {
    /// A chain of validated filters.
    pub fn new(filters: Vec<Filter>) -> Result<Self, FilterError> {
        for f in &filters {
            f.validate()?;
        }
        Ok(FilterChain { filters, history: BTreeMap::new() })
    }

    /// The filters.
    pub fn filters(&self) -> &[Filter] {
        &self.filters
    }

    /// Filters one fused cycle's points in place; returns how many each filter removed, in order.
    pub fn apply(&mut self, points: &mut Vec<FusedPoint>) -> Vec<(&'static str, usize)> {
        let (kept, removed) = self.select(points);
        *points = kept.iter().map(|&i| points[i as usize]).collect();
        removed
    }

    /// Runs the chain over `points` and returns the indices that pass (ascending) and how many
    /// each filter removed, in order. Callers keep per-point data aligned by index.
    pub fn select(&mut self, points: &[FusedPoint]) -> (Vec<u32>, Vec<(&'static str, usize)>) {
        let mut kept: Vec<u32> = (0..points.len() as u32).collect();
        let mut removed = Vec::with_capacity(self.filters.len());
        let at = |i: &u32| &points[*i as usize];
        for f in &self.filters {
            let before = kept.len();
            match *f {
                Filter::ArenaBox { x_min_m, x_max_m, y_min_m, y_max_m } => kept.retain(|i| {
                    let p = at(i);
                    let (x, y) = (f64::from(p.global.x), f64::from(p.global.y));
                    (x_min_m..=x_max_m).contains(&x) && (y_min_m..=y_max_m).contains(&y)
                }),
                Filter::Snr { min_db } => kept.retain(|i| f64::from(at(i).snr_db) >= min_db),
                Filter::Height { min_m, max_m } => {
                    kept.retain(|i| (min_m..=max_m).contains(&f64::from(at(i).global.z)))
                }
                Filter::FieldOfView { half_angle_deg } => {
                    let limit = half_angle_deg.to_radians();
                    kept.retain(|i| f64::from(at(i).azimuth_rad).abs() <= limit)
                }
                Filter::Outlier { neighbours, std_ratio } => remove_outliers(points, &mut kept, neighbours, std_ratio),
                Filter::Temporal { radius_m, frames } => {
                    temporal(&mut self.history, points, &mut kept, radius_m as f32, frames)
                }
            }
            removed.push((f.name(), before - kept.len()));
        }
        (kept, removed)
    }
}

fn remove_outliers(points: &[FusedPoint], kept: &mut Vec<u32>, k: usize, std_ratio: f64) {
    if kept.len() <= k {
        return;
    }
    let coords: Vec<Point3<f32>> = kept.iter().map(|i| points[*i as usize].global).collect();
    let tree = KdTree::new(&coords);
    let mean_d: Vec<f64> = (0..coords.len())
        .map(|i| {
            let nn = tree.nearest_excluding(i, k);
            nn.iter().map(|(d2, _)| f64::from(d2.sqrt())).sum::<f64>() / nn.len() as f64
        })
        .collect();
    let n = mean_d.len() as f64;
    let mu = mean_d.iter().sum::<f64>() / n;
    let sigma = (mean_d.iter().map(|d| (d - mu).powi(2)).sum::<f64>() / n).sqrt();
    let limit = mu + std_ratio * sigma;
    let mut j = 0;
    kept.retain(|_| {
        let keep = mean_d[j] <= limit;
        j += 1;
        keep
    });
}

fn temporal(
    history: &mut BTreeMap<u32, VecDeque<Vec<Point3<f32>>>>,
    points: &[FusedPoint],
    kept: &mut Vec<u32>,
    radius: f32,
    frames: usize,
) {
    let r2 = radius * radius;
    let mut current: BTreeMap<u32, Vec<Point3<f32>>> = BTreeMap::new();
    for i in kept.iter() {
        let p = &points[*i as usize];
        current.entry(p.robot_id).or_default().push(p.global);
    }
    kept.retain(|i| {
        let p = &points[*i as usize];
        // a robot without history yet keeps everything: nothing to be consistent with
        history
            .get(&p.robot_id)
            .is_none_or(|h| h.is_empty() || h.iter().flatten().any(|q| (q - p.global).norm_squared() <= r2))
    });
    for (robot, cloud) in current {
        let h = history.entry(robot).or_default();
        h.push_back(cloud);
        while h.len() > frames {
            h.pop_front();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(x: f32, y: f32, z: f32, snr: f32, az_deg: f32) -> FusedPoint {
        FusedPoint {
            global: Point3::new(x, y, z),
            robot_id: 1,
            azimuth_rad: az_deg.to_radians(),
            snr_db: snr,
            doppler_mps: 0.0,
        }
    }

    fn run(filter: Filter, mut pts: Vec<FusedPoint>) -> (Vec<FusedPoint>, usize) {
        let mut chain = FilterChain::new(vec![filter]).unwrap();
        let removed = chain.apply(&mut pts)[0].1;
        (pts, removed)
    }

    #[test]
    fn threshold_filters_keep_their_ranges() {
        let pts = vec![p(0.0, 0.0, 1.0, 10.0, 0.0), p(11.0, 0.0, 1.0, 10.0, 0.0), p(0.0, -5.5, 1.0, 10.0, 0.0)];
        let (kept, removed) = run(thesis_filters()[0].clone(), pts);
        assert_eq!((kept.len(), removed), (1, 2));
        let (kept, removed) =
            run(Filter::Snr { min_db: 5.0 }, vec![p(0.0, 0.0, 1.0, 4.9, 0.0), p(0.0, 0.0, 1.0, 5.0, 0.0)]);
        assert_eq!((kept[0].snr_db, removed), (5.0, 1));
        let (_, removed) = run(
            Filter::Height { min_m: 0.05, max_m: 2.5 },
            vec![p(0.0, 0.0, 0.01, 9.0, 0.0), p(0.0, 0.0, 2.6, 9.0, 0.0), p(0.0, 0.0, 1.0, 9.0, 0.0)],
        );
        assert_eq!(removed, 2);
        let (_, removed) = run(
            Filter::FieldOfView { half_angle_deg: 60.0 },
            vec![p(0.0, 0.0, 1.0, 9.0, 59.0), p(0.0, 0.0, 1.0, 9.0, -61.0)],
        );
        assert_eq!(removed, 1);
    }

    #[test]
    fn outlier_removal_drops_the_isolated_point() {
        let mut pts: Vec<FusedPoint> =
            (0..60).map(|i| p((i % 10) as f32 * 0.05, (i / 10) as f32 * 0.05, 0.5, 9.0, 0.0)).collect();
        pts.push(p(5.0, 5.0, 0.5, 9.0, 0.0));
        let (kept, removed) = run(Filter::Outlier { neighbours: 20, std_ratio: 3.0 }, pts);
        assert_eq!(removed, 1);
        assert!(kept.iter().all(|q| q.global.x < 1.0));
        // too few points to judge: all kept
        let (_, removed) = run(
            Filter::Outlier { neighbours: 20, std_ratio: 3.0 },
            vec![p(0.0, 0.0, 0.5, 9.0, 0.0), p(9.0, 0.0, 0.5, 9.0, 0.0)],
        );
        assert_eq!(removed, 0);
    }

    #[test]
    fn temporal_filter_needs_support_in_earlier_frames() {
        let mut chain = FilterChain::new(vec![Filter::Temporal { radius_m: 0.2, frames: 2 }]).unwrap();
        let mut first = vec![p(1.0, 1.0, 0.5, 9.0, 0.0)];
        assert_eq!(chain.apply(&mut first)[0].1, 0, "no history: kept");
        let mut second = vec![p(1.1, 1.0, 0.5, 9.0, 0.0), p(3.0, 3.0, 0.5, 9.0, 0.0)];
        assert_eq!(chain.apply(&mut second)[0].1, 1, "the transient point goes");
        assert_eq!(second[0].global.x, 1.1);
    }

    #[test]
    fn invalid_parameters_name_the_filter_and_field() {
        let e = FilterChain::new(vec![Filter::Height { min_m: 2.0, max_m: 1.0 }]).unwrap_err();
        assert_eq!((e.filter, e.field), ("height", "min_m/max_m"));
        assert!(e.to_string().contains("height") && e.to_string().contains("min_m"), "{e}");
        let e = FilterChain::new(vec![Filter::Outlier { neighbours: 0, std_ratio: 3.0 }]).unwrap_err();
        assert_eq!(e.field, "neighbours");
    }
}
