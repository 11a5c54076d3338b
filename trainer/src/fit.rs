//! The training loop of SPEC §6.2: stable BCE with pos_weight over current-frame nodes,
//! Adam (GATv2) / AdamW (ECC), cosine annealing with warm restarts, early stopping on
//! validation loss, a checkpoint on every validation improvement, seeded shuffling, dropout
//! and initialisation.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarMap};
use fusion_core::labels::Class;
use gnn::model::InputNorm;
use gnn::{Arch, Model, ModelSpec, NormStatistics, Pass};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::data::{Batch, FeatureView, Sample, SplitData};
use crate::metrics::{Metrics, MetricsAccumulator};
use crate::TrainError;

/// Everything that determines a training run.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainConfig {
    /// Architecture and window.
    pub spec: ModelSpec,
    /// Features the model sees.
    pub view: FeatureView,
    /// Seed of initialisation, shuffling and dropout.
    pub seed: u64,
    /// Epochs at most.
    pub max_epochs: usize,
    /// Epochs without a validation-loss improvement before stopping.
    pub patience: usize,
    /// Graphs per optimiser step.
    pub batch_graphs: usize,
    /// Shards a batch is split into, each run forward and backward on its own thread with its
    /// gradients added (1: the whole batch in one pass). BatchNorm then normalises each shard
    /// by its own statistics; its running statistics still move as the whole batch's would.
    #[serde(default = "one_shard")]
    pub shards: usize,
    /// Extra weight in the loss of the occupied voxels of a class, on top of pos_weight, by
    /// class name (e.g. `robot = 4`: rare classes count for more); a class not named weighs 1.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub class_weights: BTreeMap<String, f64>,
    /// Training graphs drawn (without replacement, fresh each epoch) per epoch; all if unset.
    pub epoch_graphs: Option<usize>,
    /// Peak learning rate.
    pub lr: f64,
    /// Decoupled weight decay (0: Adam).
    pub weight_decay: f64,
    /// Epochs of the first cosine cycle (T_0).
    pub restart_epochs: usize,
    /// Growth of each following cycle (T_mult).
    pub restart_mult: usize,
    /// Learning rate at the bottom of a cycle.
    pub min_lr: f64,
    /// Validation graphs used each epoch (evenly spaced over the split); all if unset. The
    /// kept model's final validation metrics and threshold always use the whole split.
    pub val_graphs: Option<usize>,
}

impl TrainConfig {
    /// SPEC §6.2's settings for `spec`: Adam lr 1e-3 (GATv2 and the MLP), AdamW lr 5e-4 with
    /// weight decay 0.01 (ECC); batches of 16; patience 20; cycles of 10 epochs doubling.
    pub fn defaults(spec: ModelSpec, view: FeatureView, seed: u64) -> TrainConfig {
        let (lr, weight_decay) = if spec.arch == Arch::Ecc { (5e-4, 0.01) } else { (1e-3, 0.0) };
        TrainConfig {
            spec,
            view,
            seed,
            max_epochs: 200,
            patience: 20,
            batch_graphs: 16,
            shards: 1,
            class_weights: BTreeMap::new(),
            epoch_graphs: None,
            lr,
            weight_decay,
            restart_epochs: 10,
            restart_mult: 2,
            min_lr: 1e-5,
            val_graphs: None,
        }
    }

    /// Refuses settings that cannot train, naming the field.
    pub fn validate(&self) -> Result<(), TrainError> {
        let bad = |field: &str, why: &str| Err(TrainError::Config(format!("{field}: {why}")));
        if self.max_epochs == 0 {
            return bad("max_epochs", "must be at least 1");
        }
        if self.batch_graphs == 0 {
            return bad("batch_graphs", "must be at least 1");
        }
        if self.shards == 0 || self.shards > self.batch_graphs {
            return bad("shards", "must be between 1 and batch_graphs");
        }
        for (class, weight) in &self.class_weights {
            let field = format!("class_weights.{class}");
            if !Class::ALL.iter().any(|c| *c != Class::Unknown && c.name() == class) {
                let names: Vec<&str> = Class::ALL[1..].iter().map(|c| c.name()).collect();
                return bad(&field, &format!("not a class of occupied voxels ({})", names.join(", ")));
            }
            if !(weight.is_finite() && *weight > 0.0) {
                return bad(&field, "must be a positive number");
            }
        }
        if self.val_graphs == Some(0) {
            return bad("val_graphs", "must be at least 1");
        }
        if self.epoch_graphs == Some(0) {
            return bad("epoch_graphs", "must be at least 1");
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad("lr", "must be a positive number");
        }
        if !(self.min_lr.is_finite() && self.min_lr >= 0.0 && self.min_lr <= self.lr) {
            return bad("min_lr", "must be between 0 and lr");
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return bad("weight_decay", "must be ≥ 0");
        }
        if self.restart_epochs == 0 || self.restart_mult == 0 {
            return bad("restart_epochs", "cycles must be at least 1 epoch and grow by at least 1×");
        }
        Ok(())
    }

    /// The learning rate of epoch `epoch` (0-based): cosine from `lr` down to `min_lr` over
    /// each cycle, restarting at `lr` (PyTorch's `CosineAnnealingWarmRestarts`, per epoch).
    pub fn lr_at(&self, epoch: usize) -> f64 {
        let (mut start, mut len) = (0, self.restart_epochs);
        while epoch >= start + len {
            start += len;
            len *= self.restart_mult;
        }
        let t = (epoch - start) as f64 / len as f64;
        self.min_lr + 0.5 * (self.lr - self.min_lr) * (1.0 + (std::f64::consts::PI * t).cos())
    }
}

/// The loss's weight of each current-frame node: pos_weight times its class's weight when it
/// is occupied, 1 when it is not.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossWeights {
    /// Per class id, the weight of an occupied voxel of that class.
    occupied: [f64; Class::ALL.len()],
}

impl LossWeights {
    /// pos_weight of a training split, with `config`'s class weights on top.
    pub fn of(pos_weight: f64, config: &TrainConfig) -> LossWeights {
        LossWeights {
            occupied: Class::ALL.map(|c| pos_weight * config.class_weights.get(c.name()).copied().unwrap_or(1.0)),
        }
    }

    /// The weight of a node with label `y` and class id `class`.
    fn node(&self, y: bool, class: u8) -> f64 {
        if y {
            self.occupied[usize::from(class).min(Class::ALL.len() - 1)]
        } else {
            1.0
        }
    }
}

/// `graphs` cut into at most `shards` consecutive runs of about equal node counts, each of one
/// graph at least: a step lasts as long as its largest shard.
fn balanced<'a, 'b>(graphs: &'a [&'b Sample], shards: usize) -> Vec<&'a [&'b Sample]> {
    let total: usize = graphs.iter().map(|s| s.nodes).sum();
    let (mut parts, mut start, mut before) = (Vec::with_capacity(shards), 0, 0);
    for (i, s) in graphs.iter().enumerate() {
        let after = before + s.nodes;
        // cut before or after graph i, whichever lands nearer the next shard's share
        let target = total * (parts.len() + 1) / shards;
        if parts.len() + 1 < shards && after >= target {
            let cut = if target.saturating_sub(before) < after - target && i > start { i } else { i + 1 };
            if cut < graphs.len() {
                parts.push(&graphs[start..cut]);
                start = cut;
            }
        }
        before = after;
    }
    parts.push(&graphs[start..]);
    parts
}

/// `count` one-thread pools, built once per process and shared by every training run.
fn shard_pools(count: usize) -> Result<Vec<Arc<rayon::ThreadPool>>, TrainError> {
    static POOLS: Mutex<Vec<Arc<rayon::ThreadPool>>> = Mutex::new(Vec::new());
    let mut pools = POOLS.lock().unwrap_or_else(|e| e.into_inner());
    while pools.len() < count {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .thread_name(|_| "cpml-shard".to_owned())
            .build()
            .map_err(|e| TrainError::Config(format!("shards: starting a shard's thread: {e}")))?;
        pools.push(Arc::new(pool));
    }
    Ok(pools[..count].to_vec())
}

fn one_shard() -> usize {
    1
}

/// One epoch of a run.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpochRecord {
    /// 1-based.
    pub epoch: usize,
    /// Learning rate used.
    pub lr: f64,
    /// Mean training loss over the epoch's steps.
    pub train_loss: f64,
    /// Validation loss (current-frame nodes, the training loss's weights).
    pub val_loss: f64,
    /// Validation F1 at p = 0.5.
    pub val_f1: f64,
    /// Whether this epoch improved the validation loss (and was checkpointed).
    pub improved: bool,
    /// Wall-clock seconds of the epoch's training steps (validation excluded).
    pub train_seconds: f64,
}

/// What a run produced.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct TrainReport {
    /// The settings.
    pub config: TrainConfig,
    /// The dataset directory.
    pub data: String,
    /// pos_weight = N_unoccupied / N_occupied over the training split.
    pub pos_weight: f64,
    /// Trainable parameters.
    pub parameters: usize,
    /// Training and validation graphs.
    pub train_graphs: usize,
    /// Validation graphs.
    pub val_graphs: usize,
    /// Per epoch.
    pub history: Vec<EpochRecord>,
    /// Epoch of the kept model (1-based).
    pub best_epoch: usize,
    /// Its validation loss.
    pub best_val_loss: f64,
    /// Stopped by patience (not by `max_epochs`).
    pub stopped_early: bool,
    /// The decision threshold on the predicted probability, tuned for F1 on the validation
    /// split (the weighted loss shifts the model's probabilities, so 0.5 is not the best cut);
    /// stored in the model file.
    pub threshold: f64,
    /// The kept model on the validation split, at `threshold`.
    pub validation: Metrics,
    /// Validation precision–recall curve of the kept model: (threshold, precision, recall).
    pub pr_curve: Vec<(f64, f64, f64)>,
    /// Wall-clock seconds in all.
    pub seconds: f64,
}

/// What the loop reports as it goes.
pub enum Progress<'a> {
    /// An epoch begins with this many steps.
    EpochStart {
        /// 1-based.
        epoch: usize,
        /// Optimiser steps.
        steps: usize,
    },
    /// A step finished with this loss.
    Step(f64),
    /// An epoch (with its validation) finished.
    Epoch(&'a EpochRecord),
}

/// Logits of every graph's current-frame nodes, in eval mode, `batch` graphs at a time.
pub fn predict(model: &Model, samples: &[Sample], batch: usize, device: &Device) -> Result<Vec<Vec<f32>>, TrainError> {
    let f = model.in_features();
    let mut out = Vec::with_capacity(samples.len());
    for chunk in samples.chunks(batch.max(1)) {
        let refs: Vec<&Sample> = chunk.iter().collect();
        let b = Batch::of(&refs, f, device)?;
        let logits = model.forward_batch(&b.x, &b.offsets, Pass::Eval)?.index_select(&b.current, 0)?;
        let logits = logits.to_vec1::<f32>()?;
        let mut at = 0;
        for s in chunk {
            out.push(logits[at..at + s.current].to_vec());
            at += s.current;
        }
    }
    Ok(out)
}

/// Metrics of logits above `cut`, and the mean weighted loss.
fn score(samples: &[Sample], logits: &[Vec<f32>], cut: f32, weights: &LossWeights) -> (Metrics, f64) {
    let mut acc = MetricsAccumulator::default();
    let (mut loss, mut n) = (0.0, 0usize);
    for (s, l) in samples.iter().zip(logits) {
        let predicted: Vec<bool> = l.iter().map(|v| *v > cut).collect();
        acc.add(s, &predicted);
        for ((z, y), class) in l.iter().zip(&s.y).zip(&s.class) {
            let z = f64::from(*z);
            // the stable BCE of gnn::loss, in f64 on the host
            let softplus_neg = (-z.abs()).exp().ln_1p() + (-z).max(0.0);
            loss += weights.node(*y, *class) * softplus_neg + if *y { 0.0 } else { z };
            n += 1;
        }
    }
    (acc.finish(), loss / n.max(1) as f64)
}

/// The logit of probability `p`.
pub fn logit(p: f64) -> f32 {
    (p / (1.0 - p)).ln() as f32
}

/// Precision and recall at thresholds 0.02 … 0.98 of the predicted probability.
pub fn pr_curve(samples: &[Sample], logits: &[Vec<f32>]) -> Vec<(f64, f64, f64)> {
    (1..50)
        .map(|k| {
            let p = f64::from(k) * 0.02;
            let cut = logit(p);
            let mut c = crate::metrics::Confusion::default();
            for (s, l) in samples.iter().zip(logits) {
                for (z, y) in l.iter().zip(&s.y) {
                    c.add(*y, *z > cut);
                }
            }
            (p, c.precision(), c.recall())
        })
        .collect()
}

/// One optimiser step on a batch of graphs: the weighted loss over their current-frame nodes,
/// backward, update, with the batch split into `shards` that run side by side, each on a
/// thread of its own, and whose gradients are added. Returns the loss.
pub fn train_step(
    model: &Model,
    opt: &mut AdamW,
    graphs: &[&Sample],
    weights: &LossWeights,
    dropout_rng: &mut ChaCha8Rng,
    shards: usize,
) -> Result<f64, TrainError> {
    if shards <= 1 {
        let loss = batch_loss(model, graphs, weights, Pass::Train(dropout_rng))?;
        opt.backward_step(&loss)?;
        return Ok(f64::from(loss.to_scalar::<f32>()?));
    }
    // each shard's loss is its nodes' mean, weighted by its share of the batch's nodes, so the
    // added gradients are the whole batch's mean loss's; a shard's dropout stream is seeded
    // from the batch's, so the step does not depend on which thread ran which shard
    let parts = balanced(graphs, shards);
    let nodes: usize = graphs.iter().map(|s| s.current).sum();
    let seeds: Vec<u64> = parts.iter().map(|_| dropout_rng.random()).collect();
    let shard = |part: &[&Sample], seed: u64| -> Result<(GradStore, f64, Vec<NormStatistics>), TrainError> {
        let (mut rng, mut norms) = (gnn::training_rng(seed), Vec::new());
        let loss = batch_loss(model, part, weights, Pass::Shard { rng: &mut rng, norms: &mut norms })?;
        let loss = (loss * (part.iter().map(|s| s.current).sum::<usize>() as f64 / nodes as f64))?;
        Ok((loss.backward()?, f64::from(loss.to_scalar::<f32>()?), norms))
    };
    // each shard on a one-thread pool of its own, so the kernels' parallel loops inside a
    // shard stay on its thread instead of queueing in the pool the other shard also uses
    let pools = shard_pools(parts.len())?;
    let done: Vec<_> = std::thread::scope(|scope| {
        let running: Vec<_> = parts
            .iter()
            .zip(seeds)
            .zip(&pools)
            .map(|((part, seed), pool)| scope.spawn(move || pool.install(|| shard(part, seed))))
            .collect();
        running.into_iter().map(|h| h.join().expect("a shard panicked")).collect()
    });
    let (mut grads, mut loss, mut norms) = (None::<GradStore>, 0.0, Vec::with_capacity(done.len()));
    for result in done {
        let (g, l, n) = result?;
        match &mut grads {
            None => grads = Some(g),
            Some(sum) => sum.extend(g)?,
        }
        loss += l;
        norms.push(n);
    }
    gnn::update_running_statistics(&norms)?;
    if let Some(grads) = grads {
        opt.step(&grads)?;
    }
    Ok(loss)
}

/// The weighted loss of `graphs` in a training `pass`: its mean over their current-frame nodes.
fn batch_loss(model: &Model, graphs: &[&Sample], weights: &LossWeights, pass: Pass<'_>) -> Result<Tensor, TrainError> {
    let b = Batch::of(graphs, model.in_features(), &Device::Cpu)?;
    let logits = model.forward_batch(&b.x, &b.offsets, pass)?;
    let node_weights: Vec<f32> =
        graphs.iter().flat_map(|s| s.y.iter().zip(&s.class).map(|(y, c)| weights.node(*y, *c) as f32)).collect();
    let node_weights = Tensor::from_vec(node_weights, b.y.dims1()?, &Device::Cpu)?;
    Ok(gnn::loss::bce_with_logits_per_node(&logits.index_select(&b.current, 0)?, &b.y, &node_weights)?)
}

/// Trains `config` on `train`, validating on `val` every epoch, and writes the best model to
/// `model_path` (`.safetensors`, with the input standardisation fitted on `train`).
pub fn train(
    config: &TrainConfig,
    train: &SplitData,
    val: &SplitData,
    model_path: &Path,
    mut progress: impl FnMut(Progress<'_>),
) -> Result<TrainReport, TrainError> {
    config.validate()?;
    let started = Instant::now();
    let device = Device::Cpu;
    let f = config.spec.in_features();
    if train.manifest.num_features != f || val.manifest.num_features != f {
        return Err(TrainError::Data(format!(
            "{} takes {f} features; the dataset has {} (build it with window {})",
            config.spec, train.manifest.num_features, config.spec.window
        )));
    }
    let pos_weight = train.manifest.pos_weight;
    let weights = LossWeights::of(pos_weight, config);
    let norm = InputNorm::fit(train.samples.iter().flat_map(|s| s.x.chunks_exact(f)), f);
    let varmap = VarMap::new();
    let model = Model::fresh(config.spec, &varmap, Some(&norm), &device)?.with_features(&train.features);
    gnn::layers::reseed(&varmap, config.seed)?;
    let params = ParamsAdamW { lr: config.lr, weight_decay: config.weight_decay, ..Default::default() };
    let mut opt = AdamW::new(varmap.all_vars(), params)?;
    let mut shuffle_rng = ChaCha8Rng::seed_from_u64(config.seed ^ 0x5eed_5eed);
    let mut dropout_rng = gnn::training_rng(config.seed);
    let mut order: Vec<usize> = (0..train.samples.len()).collect();
    let val_subset: Vec<Sample> = match config.val_graphs {
        Some(k) if k < val.samples.len() => (0..k).map(|i| val.samples[i * val.samples.len() / k].clone()).collect(),
        _ => val.samples.clone(),
    };
    let mut history = Vec::new();
    let (mut best_loss, mut best_epoch, mut since_best) = (f64::INFINITY, 0, 0);
    for epoch in 0..config.max_epochs {
        let lr = config.lr_at(epoch);
        opt.set_learning_rate(lr);
        order.shuffle(&mut shuffle_rng);
        let take = config.epoch_graphs.unwrap_or(order.len()).min(order.len());
        let steps = take.div_ceil(config.batch_graphs);
        progress(Progress::EpochStart { epoch: epoch + 1, steps });
        let epoch_started = Instant::now();
        let mut loss_sum = 0.0;
        for chunk in order[..take].chunks(config.batch_graphs) {
            let refs: Vec<&Sample> = chunk.iter().map(|i| &train.samples[*i]).collect();
            let l = train_step(&model, &mut opt, &refs, &weights, &mut dropout_rng, config.shards)?;
            if !l.is_finite() {
                return Err(TrainError::Diverged { epoch: epoch + 1 });
            }
            loss_sum += l;
            progress(Progress::Step(l));
        }
        let train_seconds = epoch_started.elapsed().as_secs_f64();
        let logits = predict(&model, &val_subset, 32, &device)?;
        let (metrics, val_loss) = score(&val_subset, &logits, 0.0, &weights);
        let improved = val_loss < best_loss;
        if improved {
            best_loss = val_loss;
            best_epoch = epoch + 1;
            since_best = 0;
            model.save(model_path)?;
        } else {
            since_best += 1;
        }
        history.push(EpochRecord {
            epoch: epoch + 1,
            lr,
            train_loss: loss_sum / steps.max(1) as f64,
            val_loss,
            val_f1: metrics.f1,
            improved,
            train_seconds,
        });
        progress(Progress::Epoch(history.last().expect("just pushed")));
        if since_best >= config.patience {
            break;
        }
    }
    let best = Model::load(model_path, Some(config.spec), &device)?;
    let logits = predict(&best, &val.samples, 32, &device)?;
    let pr = pr_curve(&val.samples, &logits);
    let threshold = pr
        .iter()
        .map(|(p, precision, recall)| (*p, 2.0 * precision * recall / (precision + recall).max(1e-12)))
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .map_or(0.5, |(p, _)| p);
    best.with_decision_threshold(threshold).save(model_path)?;
    let (validation, _) = score(&val.samples, &logits, logit(threshold), &weights);
    Ok(TrainReport {
        config: config.clone(),
        data: String::new(),
        pos_weight,
        parameters: gnn::layers::parameter_count(&varmap),
        train_graphs: train.samples.len(),
        val_graphs: val.samples.len(),
        stopped_early: history.len() < config.max_epochs,
        history,
        best_epoch,
        best_val_loss: best_loss,
        validation,
        threshold,
        pr_curve: pr,
        seconds: started.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_schedule_restarts_and_grows() {
        let mut c = TrainConfig::defaults(ModelSpec::new(Arch::StandardGatv2, 3).unwrap(), FeatureView::Full, 1);
        c.restart_epochs = 4;
        c.min_lr = 0.0;
        assert_eq!(c.lr_at(0), c.lr);
        assert!((c.lr_at(2) - c.lr / 2.0).abs() < 1e-12);
        assert_eq!(c.lr_at(4), c.lr, "restart after 4 epochs");
        assert!((c.lr_at(8) - c.lr / 2.0).abs() < 1e-12, "second cycle is 8 epochs long");
        assert_eq!(c.lr_at(12), c.lr);
    }

    #[test]
    fn bad_settings_name_the_field() {
        let mut c = TrainConfig::defaults(ModelSpec::new(Arch::Ecc, 1).unwrap(), FeatureView::Full, 1);
        assert_eq!((c.lr, c.weight_decay), (5e-4, 0.01));
        c.batch_graphs = 0;
        assert!(c.validate().unwrap_err().to_string().contains("batch_graphs"));
        c.batch_graphs = 8;
        c.shards = 9;
        assert!(c.validate().unwrap_err().to_string().contains("shards"));
        c.shards = 2;
        c.class_weights.insert("robots".into(), 4.0);
        let err = c.validate().unwrap_err().to_string();
        assert!(err.contains("class_weights.robots") && err.contains("workstation, robot"), "{err}");
        c.class_weights = [("unknown".to_owned(), 2.0)].into();
        assert!(c.validate().unwrap_err().to_string().contains("class_weights.unknown"));
        for weight in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            c.class_weights = [("robot".to_owned(), weight)].into();
            assert!(c.validate().unwrap_err().to_string().contains("class_weights.robot"), "{weight}");
        }
        c.class_weights = [("robot".to_owned(), 4.0)].into();
        c.validate().unwrap();
        c.lr = f64::NAN;
        assert!(c.validate().unwrap_err().to_string().contains("lr"));
    }

    #[test]
    fn class_weights_weigh_the_training_and_the_validation_loss_alike() {
        let spec = ModelSpec::new(Arch::VoxelMlp, 1).unwrap();
        let f = spec.in_features();
        let varmap = VarMap::new();
        let model = Model::fresh(spec, &varmap, None, &Device::Cpu).unwrap();
        let classes = [Class::Unknown, Class::Robot, Class::Workstation, Class::Robot, Class::Klt, Class::Unknown];
        let graph = |seed: f32| Sample {
            x: (0..classes.len() * f).map(|i| ((i as f32 + seed) * 0.37).sin()).collect(),
            nodes: classes.len(),
            current: classes.len(),
            y: classes.iter().map(|c| *c != Class::Unknown).collect(),
            class: classes.iter().map(|c| *c as u8).collect(),
            centre_m: vec![[0.0; 3]; classes.len()],
            points: vec![1.0; classes.len()],
            layout: "t".into(),
            robots: 2,
        };
        let samples = vec![graph(0.0), graph(5.0)];
        let refs: Vec<&Sample> = samples.iter().collect();
        let logits = predict(&model, &samples, 8, &Device::Cpu).unwrap();
        let mut config = TrainConfig::defaults(spec, FeatureView::Full, 1);
        let plain = LossWeights::of(0.8, &config);
        config.class_weights = [("robot".to_owned(), 5.0)].into();
        let weighted = LossWeights::of(0.8, &config);
        let loss_of = |w: &LossWeights| {
            let tensor = batch_loss(&model, &refs, w, Pass::Eval).unwrap().to_scalar::<f32>().unwrap();
            (f64::from(tensor), score(&samples, &logits, 0.0, w).1)
        };
        let ((plain_tensor, plain_host), (weighted_tensor, weighted_host)) = (loss_of(&plain), loss_of(&weighted));
        assert!((plain_tensor - plain_host).abs() < 1e-5, "{plain_tensor} vs {plain_host}");
        assert!((weighted_tensor - weighted_host).abs() < 1e-5, "{weighted_tensor} vs {weighted_host}");
        // only the robot voxels' terms grow, by 5×
        let robot_terms: f64 = samples
            .iter()
            .zip(&logits)
            .flat_map(|(s, l)| l.iter().zip(&s.class).filter(|(_, c)| **c == Class::Robot as u8))
            .map(|(z, _)| 0.8 * (-f64::from(*z)).exp().ln_1p())
            .sum::<f64>()
            / 12.0;
        assert!((weighted_host - plain_host - 4.0 * robot_terms).abs() < 1e-9);
        assert_eq!(weighted.node(false, Class::Robot as u8), 1.0, "empty voxels keep weight 1");
    }

    #[test]
    fn shards_take_about_equal_nodes() {
        let sample = |nodes| Sample {
            x: Vec::new(),
            nodes,
            current: 0,
            y: Vec::new(),
            class: Vec::new(),
            centre_m: Vec::new(),
            points: Vec::new(),
            layout: "t".into(),
            robots: 2,
        };
        let graphs: Vec<Sample> = [100, 100, 100, 300, 50].into_iter().map(sample).collect();
        let refs: Vec<&Sample> = graphs.iter().collect();
        let nodes =
            |parts: Vec<&[&Sample]>| parts.iter().map(|p| p.iter().map(|s| s.nodes).sum()).collect::<Vec<usize>>();
        assert_eq!(nodes(balanced(&refs, 2)), [300, 350]);
        assert_eq!(nodes(balanced(&refs, 3)), [200, 100, 350], "a large graph is one shard's");
        assert_eq!(nodes(balanced(&refs, 1)), [650]);
        assert_eq!(nodes(balanced(&refs[..1], 2)), [100], "never an empty shard");
        assert_eq!(nodes(balanced(&refs, 5)), [100, 200, 300, 50], "fewer shards than asked when graphs are uneven");
    }
}
