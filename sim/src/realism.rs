//! How realistic the simulated radar is: points per frame and where points come from, before
//! and after the server's threshold filters (SPEC §5.3: arena box, SNR, height, field of view).
//!
//! The statistical outlier filter is not applied here (it needs neighbourhoods, which belong to
//! the fusion core), so the "after filters" shares are an upper bound on what reaches the graph.

use std::collections::BTreeMap;

use nalgebra::Point3;
use serde::Serialize;

use crate::radar::SourceKind;
use crate::session::{Session, SimulatedFrame};

/// The threshold filters of SPEC §5.3 with their default parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ThresholdFilters {
    /// Arena box x range, metres (global).
    pub x_m: (f64, f64),
    /// Arena box y range.
    pub y_m: (f64, f64),
    /// Minimum SNR, dB.
    pub min_snr_db: f64,
    /// Height range (global z), metres.
    pub z_m: (f64, f64),
    /// Azimuth half field of view in the sensor frame, degrees.
    pub fov_deg: f64,
}

impl Default for ThresholdFilters {
    fn default() -> Self {
        ThresholdFilters { x_m: (-10.0, 10.5), y_m: (-5.0, 6.0), min_snr_db: 5.0, z_m: (0.05, 2.5), fov_deg: 60.0 }
    }
}

impl ThresholdFilters {
    /// Whether point `i` of `frame` passes every filter.
    pub fn keeps(&self, frame: &SimulatedFrame, i: usize) -> bool {
        let p = &frame.detections.points[i];
        let g = frame.sensor_pose * Point3::new(f64::from(p.x_m), f64::from(p.y_m), f64::from(p.z_m));
        let az = f64::from(p.y_m).atan2(f64::from(p.x_m)).to_degrees();
        f64::from(p.snr_db) >= self.min_snr_db
            && (self.x_m.0..=self.x_m.1).contains(&g.x)
            && (self.y_m.0..=self.y_m.1).contains(&g.y)
            && (self.z_m.0..=self.z_m.1).contains(&g.z)
            && az.abs() <= self.fov_deg
    }
}

/// Summary of a set of simulated frames.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RealismReport {
    /// Frames summarised.
    pub frames: usize,
    /// Points per frame (raw): median.
    pub points_median: f64,
    /// Points per frame (raw): 95th percentile.
    pub points_p95: f64,
    /// Points per frame (raw): mean.
    pub points_mean: f64,
    /// Points per frame after the threshold filters: median.
    pub filtered_points_median: f64,
    /// Share of raw points by true source.
    pub raw_share: BTreeMap<&'static str, f64>,
    /// Share of filtered points by true source.
    pub filtered_share: BTreeMap<&'static str, f64>,
    /// Share of raw points from real objects.
    pub raw_real_share: f64,
    /// Share of filtered points from real objects (the thesis measured 61.8 % occupied).
    pub filtered_real_share: f64,
    /// Filters applied.
    pub filters: ThresholdFilters,
}

/// The nearest-rank quantile `q` of an ascending slice (0 when empty).
fn percentile(sorted: &[f64], q: f64) -> f64 {
    cpml_stats::quantile(sorted, q).unwrap_or(0.0)
}

impl RealismReport {
    /// Summarises `frames` with `filters`.
    pub fn from_frames<'a>(frames: impl IntoIterator<Item = &'a SimulatedFrame>, filters: ThresholdFilters) -> Self {
        let mut counts = Vec::new();
        let mut filtered_counts = Vec::new();
        let mut raw: BTreeMap<SourceKind, usize> = BTreeMap::new();
        let mut kept: BTreeMap<SourceKind, usize> = BTreeMap::new();
        for f in frames {
            counts.push(f.detections.points.len() as f64);
            let mut n = 0;
            for (i, t) in f.detections.truth.iter().enumerate() {
                *raw.entry(t.kind()).or_default() += 1;
                if filters.keeps(f, i) {
                    *kept.entry(t.kind()).or_default() += 1;
                    n += 1;
                }
            }
            filtered_counts.push(n as f64);
        }
        let frames = counts.len();
        counts.sort_by(f64::total_cmp);
        filtered_counts.sort_by(f64::total_cmp);
        let shares = |m: &BTreeMap<SourceKind, usize>| {
            let total = m.values().sum::<usize>().max(1) as f64;
            let share = SourceKind::ALL.iter().map(|k| (k.name(), *m.get(k).unwrap_or(&0) as f64 / total)).collect();
            let real = m.iter().filter(|(k, _)| k.is_real_object()).map(|(_, v)| *v).sum::<usize>() as f64 / total;
            (share, real)
        };
        let (raw_share, raw_real_share) = shares(&raw);
        let (filtered_share, filtered_real_share) = shares(&kept);
        RealismReport {
            frames,
            points_median: percentile(&counts, 0.5),
            points_p95: percentile(&counts, 0.95),
            points_mean: counts.iter().sum::<f64>() / frames.max(1) as f64,
            filtered_points_median: percentile(&filtered_counts, 0.5),
            raw_share,
            filtered_share,
            raw_real_share,
            filtered_real_share,
            filters,
        }
    }

    /// Simulates every robot's frames in `[0, seconds)` of `session` and summarises them.
    pub fn from_session(session: &Session, seconds: f64) -> Self {
        let frames: Vec<SimulatedFrame> = session
            .robot_ids()
            .flat_map(|id| {
                let n = session.first_frame_at_or_after(id, seconds);
                (0..n).map(move |k| session.radar_frame(id, k))
            })
            .collect();
        RealismReport::from_frames(&frames, ThresholdFilters::default())
    }
}

impl std::fmt::Display for RealismReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "frames: {}", self.frames)?;
        writeln!(
            f,
            "points per frame: median {:.0}, p95 {:.0}, mean {:.1}; after threshold filters: median {:.0}",
            self.points_median, self.points_p95, self.points_mean, self.filtered_points_median
        )?;
        writeln!(f, "{:<16} {:>8} {:>15}", "source", "raw", "after filters")?;
        for (name, raw) in &self.raw_share {
            writeln!(f, "{:<16} {:>7.1}% {:>14.1}%", name, raw * 100.0, self.filtered_share[name] * 100.0)?;
        }
        writeln!(
            f,
            "{:<16} {:>7.1}% {:>14.1}%",
            "real objects",
            self.raw_real_share * 100.0,
            self.filtered_real_share * 100.0
        )
    }
}
