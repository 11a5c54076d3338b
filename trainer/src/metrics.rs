//! The thesis's metrics (SPEC §6.4) over current-frame nodes: confusion matrix, accuracy,
//! precision, recall, F1, distance accuracy, and latency summaries; and ours that tell models
//! apart where those do not: recall per class, the false-alarm rate in the halo around real
//! objects, and the confusion counts per layout and per fleet size.

use std::collections::BTreeMap;
use std::sync::Arc;

use fusion_core::labels::Class;

use crate::data::Sample;

/// Distance thresholds of the distance accuracy, m.
pub const DISTANCE_TAUS_M: [f32; 3] = [0.15, 0.25, 0.35];

/// An unoccupied voxel whose centre is within this distance of an occupied voxel's centre (same
/// frame) is in the halo: where radar ghosts and multipath gather, so where a model that has
/// learnt "near an object" rather than "an object" calls empty space occupied.
pub const HALO_M: f32 = 0.6;

pub use cpml_stats::Confusion;

/// Every metric of one model on one split.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Metrics {
    /// Confusion counts.
    pub confusion: Confusion,
    /// Accuracy.
    pub accuracy: f64,
    /// Precision.
    pub precision: f64,
    /// Recall.
    pub recall: f64,
    /// F1.
    pub f1: f64,
    /// Share of predicted-occupied voxel centres within τ of the nearest ground-truth occupied
    /// centre of the same frame, for each τ in [`DISTANCE_TAUS_M`].
    pub distance_accuracy: [f64; 3],
    /// Mean of those nearest distances, m (over predicted-occupied voxels of frames with any
    /// ground-truth occupied voxel).
    pub mean_distance_m: f64,
    /// Recall of the occupied voxels of each class present (`workstation`, `robot`,
    /// `boundary`, `klt`).
    #[serde(default)]
    pub class_recall: BTreeMap<String, f64>,
    /// Share of the unoccupied voxels within [`HALO_M`] of an occupied one that were called
    /// occupied.
    #[serde(default)]
    pub halo_false_alarm_rate: f64,
    /// Share of the other unoccupied voxels (farther from every occupied one) called occupied.
    #[serde(default)]
    pub far_false_alarm_rate: f64,
    /// Confusion counts per layout: the session's layout name, every generated layout as
    /// `generated`.
    #[serde(default)]
    pub by_layout: BTreeMap<String, Confusion>,
    /// Confusion counts per fleet size (robots in the session).
    #[serde(default)]
    pub by_robots: BTreeMap<usize, Confusion>,
}

/// Accumulates [`Metrics`] graph by graph.
#[derive(Debug, Default)]
pub struct MetricsAccumulator {
    confusion: Confusion,
    within: [u64; 3],
    distances: u64,
    distance_sum_m: f64,
    /// Per class id: (occupied voxels, of them called occupied).
    class_hits: [(u64, u64); 5],
    /// (unoccupied voxels, of them called occupied) in the halo and beyond it.
    halo: (u64, u64),
    far: (u64, u64),
    by_layout: BTreeMap<Arc<str>, Confusion>,
    by_robots: BTreeMap<usize, Confusion>,
}

fn distance_m(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

impl MetricsAccumulator {
    /// Adds one graph's predictions (one per current-frame node).
    pub fn add(&mut self, sample: &Sample, predicted: &[bool]) {
        let truth: Vec<&[f32; 3]> =
            sample.centre_m.iter().zip(&sample.y).filter(|(_, y)| **y).map(|(c, _)| c).collect();
        let layout = self.by_layout.entry(sample.layout.clone()).or_default();
        let fleet = self.by_robots.entry(sample.robots).or_default();
        for (k, (&t, &p)) in sample.y.iter().zip(predicted).enumerate() {
            self.confusion.add(t, p);
            layout.add(t, p);
            fleet.add(t, p);
            // an occupied voxel is its own nearest occupied one; an empty one's distance sets
            // its zone and, when called occupied, its distance accuracy
            let nearest = if t {
                let hits = &mut self.class_hits[usize::from(sample.class[k]).min(4)];
                *hits = (hits.0 + 1, hits.1 + u64::from(p));
                0.0
            } else {
                let c = &sample.centre_m[k];
                let d = truth.iter().map(|g| distance_m(g, c)).fold(f32::INFINITY, f32::min);
                let zone = if d <= HALO_M { &mut self.halo } else { &mut self.far };
                *zone = (zone.0 + 1, zone.1 + u64::from(p));
                d
            };
            if !p || truth.is_empty() {
                continue;
            }
            for (w, tau) in self.within.iter_mut().zip(DISTANCE_TAUS_M) {
                *w += u64::from(nearest <= tau);
            }
            self.distances += 1;
            self.distance_sum_m += f64::from(nearest);
        }
    }

    /// The metrics so far.
    pub fn finish(&self) -> Metrics {
        let c = self.confusion;
        let share = |w: u64| if self.distances == 0 { 0.0 } else { w as f64 / self.distances as f64 };
        let rate = |(all, hit): (u64, u64)| if all == 0 { 0.0 } else { hit as f64 / all as f64 };
        let class_recall = Class::ALL
            .iter()
            .filter(|c| **c != Class::Unknown && self.class_hits[**c as usize].0 > 0)
            .map(|c| (c.name().to_owned(), rate(self.class_hits[*c as usize])))
            .collect();
        Metrics {
            confusion: c,
            accuracy: c.accuracy(),
            precision: c.precision(),
            recall: c.recall(),
            f1: c.f1(),
            distance_accuracy: self.within.map(share),
            mean_distance_m: if self.distances == 0 { 0.0 } else { self.distance_sum_m / self.distances as f64 },
            class_recall,
            halo_false_alarm_rate: rate(self.halo),
            far_false_alarm_rate: rate(self.far),
            by_layout: self.by_layout.iter().map(|(l, c)| (l.to_string(), *c)).collect(),
            by_robots: self.by_robots.clone(),
        }
    }
}

/// Mean and percentiles of a set of durations, ms.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LatencySummary {
    /// Samples.
    pub count: usize,
    /// Mean, ms.
    pub mean_ms: f64,
    /// Median, ms.
    pub p50_ms: f64,
    /// 95th percentile, ms.
    pub p95_ms: f64,
    /// 99th percentile, ms.
    pub p99_ms: f64,
}

impl LatencySummary {
    /// Summarises `ms` (nearest-rank percentiles).
    pub fn of(mut ms: Vec<f64>) -> LatencySummary {
        if ms.is_empty() {
            return LatencySummary::default();
        }
        ms.sort_by(f64::total_cmp);
        let at = |q: f64| cpml_stats::quantile(&ms, q).unwrap_or(0.0);
        LatencySummary {
            count: ms.len(),
            mean_ms: ms.iter().sum::<f64>() / ms.len() as f64,
            p50_ms: at(0.5),
            p95_ms: at(0.95),
            p99_ms: at(0.99),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(y: &[bool], centres: &[[f32; 3]]) -> Sample {
        Sample {
            x: vec![0.0; y.len()],
            nodes: y.len(),
            current: y.len(),
            y: y.to_vec(),
            class: y.iter().map(|o| if *o { Class::Workstation as u8 } else { 0 }).collect(),
            centre_m: centres.to_vec(),
            points: vec![1.0; y.len()],
            layout: "layout1".into(),
            robots: 2,
        }
    }

    #[test]
    fn class_recall_halo_layouts_and_fleet_sizes() {
        // a workstation voxel and a robot voxel, found and missed; empty voxels 0.5 m (halo)
        // and 2 m (far) from the workstation, one of each called occupied
        let mut s = sample(
            &[true, true, false, false, false, false],
            &[[0.0; 3], [5.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.5, 0.0], [2.0, 0.0, 0.0], [0.0, 2.5, 0.0]],
        );
        s.class[1] = Class::Robot as u8;
        let mut acc = MetricsAccumulator::default();
        acc.add(&s, &[true, false, true, false, true, false]);
        s.layout = "generated".into();
        s.robots = 8;
        acc.add(&s, &[true, true, false, false, false, false]);
        let m = acc.finish();
        assert_eq!(m.class_recall["workstation"], 1.0);
        assert_eq!(m.class_recall["robot"], 0.5);
        assert!(!m.class_recall.contains_key("klt"), "absent classes are not reported");
        assert_eq!(m.halo_false_alarm_rate, 0.25, "one of the four halo voxels over both frames");
        assert_eq!(m.far_false_alarm_rate, 0.25);
        assert_eq!(m.by_layout["layout1"], Confusion { tn: 2, fp: 2, fn_: 1, tp: 1 });
        assert_eq!(m.by_layout["generated"], Confusion { tn: 4, fp: 0, fn_: 0, tp: 2 });
        assert_eq!(m.by_robots[&2], m.by_layout["layout1"]);
        assert_eq!(m.by_robots[&8], m.by_layout["generated"]);
        // the counts survive test.json (integer keys)
        let back: Metrics = serde_json::from_str(&serde_json::to_string(&m).unwrap()).unwrap();
        assert_eq!(back, m);
    }

    #[test]
    fn confusion_and_scores() {
        let s = sample(&[true, true, false, false, true], &[[0.0; 3]; 5]);
        let mut acc = MetricsAccumulator::default();
        acc.add(&s, &[true, false, true, false, true]);
        let m = acc.finish();
        assert_eq!(m.confusion, Confusion { tn: 1, fp: 1, fn_: 1, tp: 2 });
        assert!((m.accuracy - 0.6).abs() < 1e-12);
        assert!((m.precision - 2.0 / 3.0).abs() < 1e-12);
        assert!((m.recall - 2.0 / 3.0).abs() < 1e-12);
        assert!((m.f1 - 2.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn distance_accuracy_measures_to_the_nearest_true_voxel() {
        // truth at x = 0; predicted occupied at 0 (true), 0.2 and 0.3 (false positives)
        let s = sample(&[true, false, false], &[[0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [0.3, 0.0, 0.0]]);
        let mut acc = MetricsAccumulator::default();
        acc.add(&s, &[true, true, true]);
        let m = acc.finish();
        assert_eq!(m.distance_accuracy, [1.0 / 3.0, 2.0 / 3.0, 1.0]);
        assert!((m.mean_distance_m - 0.5 / 3.0).abs() < 1e-6);
    }

    #[test]
    fn latency_percentiles() {
        let l = LatencySummary::of((1..=100).map(f64::from).collect());
        assert_eq!((l.p50_ms, l.p95_ms, l.p99_ms), (50.0, 95.0, 99.0));
        assert!((l.mean_ms - 50.5).abs() < 1e-12);
    }
}
