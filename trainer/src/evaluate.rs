//! Evaluation on a split (SPEC §6.4): a trained model's metrics and inference latency, and the
//! baselines that need no training (all occupied; a point-count threshold and a density
//! threshold, each tuned on validation).

use std::time::Instant;

use candle_core::Device;
use gnn::{Model, Pass};

use crate::data::{Batch, Sample};
use crate::fit::predict;
use crate::metrics::{LatencySummary, Metrics, MetricsAccumulator};
use crate::TrainError;

/// Metrics of per-node predictions produced by `decide(sample)`.
pub fn metrics_of(samples: &[Sample], mut decide: impl FnMut(usize, &Sample) -> Vec<bool>) -> Metrics {
    let mut acc = MetricsAccumulator::default();
    for (i, s) in samples.iter().enumerate() {
        acc.add(s, &decide(i, s));
    }
    acc.finish()
}

/// The "all occupied" baseline.
pub fn all_occupied(samples: &[Sample]) -> Metrics {
    metrics_of(samples, |_, s| vec![true; s.current])
}

/// The point-count threshold baseline: occupied when a voxel holds at least `threshold`
/// points (of all robots). Every radar point already passed the SNR filter (≥ 5 dB), and the
/// graphs keep no per-voxel SNR, so the count is the evidence left to threshold.
pub fn point_threshold(samples: &[Sample], threshold: f32) -> Metrics {
    metrics_of(samples, |_, s| s.points.iter().map(|p| *p >= threshold).collect())
}

/// The whole-number threshold in `candidates` whose F1 (`f1_at`) is best.
fn best_threshold(candidates: std::ops::RangeInclusive<u16>, f1_at: impl Fn(f32) -> f64) -> f32 {
    candidates.map(|t| (f32::from(t), f1_at(f32::from(t)))).max_by(|a, b| a.1.total_cmp(&b.1)).map_or(1.0, |(t, _)| t)
}

/// The threshold (1 … 30 points) with the best F1 on `validation`.
pub fn tune_point_threshold(validation: &[Sample]) -> f32 {
    best_threshold(1..=30, |t| point_threshold(validation, t).f1)
}

/// Radius of the density baseline's neighbourhood, m.
pub const DENSITY_RADIUS_M: f32 = 0.3;

/// Points within [`DENSITY_RADIUS_M`] of each current-frame voxel's centre (its own and its
/// current-frame neighbours'): the evidence a density filter thresholds, which unlike one
/// voxel's count does not call every voxel with a single point occupied.
pub fn neighbourhood_points(sample: &Sample) -> Vec<f32> {
    let r2 = DENSITY_RADIUS_M * DENSITY_RADIUS_M;
    let c = &sample.centre_m;
    (0..sample.current)
        .map(|i| {
            (0..sample.current)
                .filter(|j| (0..3).map(|a| (c[i][a] - c[*j][a]).powi(2)).sum::<f32>() <= r2)
                .map(|j| sample.points[j])
                .sum()
        })
        .collect()
}

/// The density baseline: occupied when at least `threshold` points lie within
/// [`DENSITY_RADIUS_M`]; `density` holds [`neighbourhood_points`] of every sample.
pub fn density_threshold(samples: &[Sample], density: &[Vec<f32>], threshold: f32) -> Metrics {
    metrics_of(samples, |i, _| density[i].iter().map(|p| *p >= threshold).collect())
}

/// The density threshold (1 … 60 points) with the best F1 on `validation`.
pub fn tune_density_threshold(validation: &[Sample]) -> f32 {
    let density: Vec<Vec<f32>> = validation.iter().map(neighbourhood_points).collect();
    best_threshold(1..=60, |t| density_threshold(validation, &density, t).f1)
}

/// A model's test metrics (at the model's decision threshold) and its single-graph inference latency over the
/// first `latency_graphs` graphs (one warm-up first).
pub fn evaluate_model(
    model: &Model,
    samples: &[Sample],
    latency_graphs: usize,
) -> Result<(Metrics, LatencySummary), TrainError> {
    let device = Device::Cpu;
    let logits = predict(model, samples, 32, &device)?;
    let cut = model.decision_logit();
    let metrics = metrics_of(samples, |i, _| logits[i].iter().map(|z| *z > cut).collect());
    let mut ms = Vec::new();
    for (k, s) in samples.iter().take(latency_graphs + 1).enumerate() {
        let b = Batch::of(&[s], model.in_features(), &device)?;
        let t = Instant::now();
        let out = model.forward_batch(&b.x, &b.offsets, Pass::Eval)?;
        out.to_vec1::<f32>()?; // the work is done once the values are on the host
        if k > 0 {
            ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok((metrics, LatencySummary::of(ms)))
}
