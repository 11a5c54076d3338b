//! Evaluation on a split (SPEC §6.4): a trained model's metrics and inference latency, and the
//! baselines that need no training (all occupied; a point-count threshold tuned on validation).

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

/// The threshold (1 … 30 points) with the best F1 on `validation`.
pub fn tune_point_threshold(validation: &[Sample]) -> f32 {
    (1..=30)
        .map(|t| (t as f32, point_threshold(validation, t as f32).f1))
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .map_or(1.0, |(t, _)| t)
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
