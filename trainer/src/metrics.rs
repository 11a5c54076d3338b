//! The thesis's metrics (SPEC §6.4) over current-frame nodes: confusion matrix, accuracy,
//! precision, recall, F1, distance accuracy, and latency summaries.

use crate::data::Sample;

/// Distance thresholds of the distance accuracy, m.
pub const DISTANCE_TAUS_M: [f32; 3] = [0.15, 0.25, 0.35];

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
}

/// Accumulates [`Metrics`] graph by graph.
#[derive(Debug, Default)]
pub struct MetricsAccumulator {
    confusion: Confusion,
    within: [u64; 3],
    distances: u64,
    distance_sum_m: f64,
}

impl MetricsAccumulator {
    /// Adds one graph's predictions (one per current-frame node).
    pub fn add(&mut self, sample: &Sample, predicted: &[bool]) {
        let truth: Vec<&[f32; 3]> =
            sample.centre_m.iter().zip(&sample.y).filter(|(_, y)| **y).map(|(c, _)| c).collect();
        for (k, (&t, &p)) in sample.y.iter().zip(predicted).enumerate() {
            self.confusion.add(t, p);
            if !p || truth.is_empty() {
                continue;
            }
            let c = &sample.centre_m[k];
            let nearest = truth
                .iter()
                .map(|g| ((g[0] - c[0]).powi(2) + (g[1] - c[1]).powi(2) + (g[2] - c[2]).powi(2)).sqrt())
                .fold(f32::INFINITY, f32::min);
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
        Metrics {
            confusion: c,
            accuracy: c.accuracy(),
            precision: c.precision(),
            recall: c.recall(),
            f1: c.f1(),
            distance_accuracy: self.within.map(share),
            mean_distance_m: if self.distances == 0 { 0.0 } else { self.distance_sum_m / self.distances as f64 },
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
            centre_m: centres.to_vec(),
            points: vec![1.0; y.len()],
        }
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
