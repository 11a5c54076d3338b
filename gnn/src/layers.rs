//! What every architecture shares: PyG's linear-layer initialisation and the training /
//! inference switch with its seeded randomness.

use candle_core::{ModuleT, Tensor, Var};
use candle_nn::{BatchNorm, Init, Linear, VarBuilder};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Glorot-uniform weights `[out, in]` and zero bias, as PyG initialises its linear layers.
pub(crate) fn glorot_linear(inputs: usize, outputs: usize, vb: VarBuilder) -> candle_core::Result<Linear> {
    let bound = (6.0 / (inputs + outputs) as f64).sqrt();
    let w = vb.get_with_hints((outputs, inputs), "weight", Init::Uniform { lo: -bound, up: bound })?;
    let b = vb.get_with_hints(outputs, "bias", Init::Const(0.0))?;
    Ok(Linear::new(w, Some(b)))
}

/// Training or inference, and where training's randomness comes from (candle's CPU RNG cannot
/// be seeded, so dropout masks are drawn from this one).
pub enum Pass<'a> {
    /// Inference: no dropout, BatchNorm with running statistics.
    Eval,
    /// Training: dropout from `rng`, BatchNorm with batch statistics (updating the running ones).
    Train(&'a mut ChaCha8Rng),
    /// Training on one shard of a batch, the shards side by side: as `Train`, but BatchNorm
    /// leaves the running statistics alone (shards updating them at once would race) and
    /// records its layers' statistics in `norms`, for [`update_running_statistics`].
    Shard {
        /// Dropout masks.
        rng: &'a mut ChaCha8Rng,
        /// Each BatchNorm layer's statistics over this shard, in layer order.
        norms: &'a mut Vec<NormStatistics>,
    },
}

impl Pass<'_> {
    pub(crate) fn rng(&mut self) -> Option<&mut ChaCha8Rng> {
        match self {
            Pass::Eval => None,
            Pass::Train(rng) | Pass::Shard { rng, .. } => Some(rng),
        }
    }

    /// Inverted dropout with probability `p` (identity in inference).
    pub(crate) fn dropout(&mut self, x: &Tensor, p: f64) -> candle_core::Result<Tensor> {
        match self.rng() {
            Some(rng) if p > 0.0 => {
                let scale = 1.0 / (1.0 - p);
                let mask: Vec<f32> =
                    (0..x.elem_count()).map(|_| if rng.random::<f64>() < p { 0.0 } else { scale as f32 }).collect();
                x.mul(&Tensor::from_vec(mask, x.shape(), x.device())?.to_dtype(x.dtype())?)
            }
            _ => Ok(x.clone()),
        }
    }

    /// BatchNorm of the nodes `x` `[N, C]` as this pass wants it.
    pub(crate) fn batch_norm(&mut self, norm: &BatchNorm, x: &Tensor) -> candle_core::Result<Tensor> {
        let norms = match self {
            Pass::Eval => return norm.forward_t(x, false),
            Pass::Train(_) => return norm.forward_t(x, true),
            Pass::Shard { norms, .. } => norms,
        };
        // candle's training formula (biased variance in the normalisation), without the update
        let mean = x.mean_keepdim(0)?;
        let centred = x.broadcast_sub(&mean)?;
        let var = centred.sqr()?.mean_keepdim(0)?;
        let mut y = centred.broadcast_div(&(&var + norm.eps())?.sqrt()?)?;
        if let Some((weight, bias)) = norm.weight_and_bias() {
            y = y.broadcast_mul(weight)?.broadcast_add(bias)?;
        }
        norms.push(NormStatistics {
            // the layer's own variables: `running_mean()` is the variable's tensor
            running_mean: Var::from_tensor(norm.running_mean())?,
            running_var: Var::from_tensor(norm.running_var())?,
            momentum: norm.momentum(),
            nodes: x.dim(0)?,
            mean: mean.flatten_all()?.detach(),
            var: var.flatten_all()?.detach(),
        });
        Ok(y)
    }
}

/// One BatchNorm layer's batch statistics over one shard's nodes.
pub struct NormStatistics {
    running_mean: Var,
    running_var: Var,
    momentum: f64,
    nodes: usize,
    /// Per channel: the mean, and the mean squared deviation from it.
    mean: Tensor,
    var: Tensor,
}

/// Moves every BatchNorm layer's running statistics as one training pass over all the shards'
/// nodes would have: the shards' statistics pooled (weighted by their node counts) are the
/// whole batch's, and one update with them is what [`Pass::Train`] does on the whole batch.
pub fn update_running_statistics(shards: &[Vec<NormStatistics>]) -> candle_core::Result<()> {
    let Some(first) = shards.first() else { return Ok(()) };
    if shards.iter().any(|s| s.len() != first.len()) {
        candle_core::bail!("the shards passed through different numbers of BatchNorm layers");
    }
    for layer in 0..first.len() {
        let parts: Vec<&NormStatistics> = shards.iter().map(|s| &s[layer]).collect();
        let nodes: usize = parts.iter().map(|p| p.nodes).sum();
        let share = |p: &NormStatistics| p.nodes as f64 / nodes as f64;
        let mut mean = parts[0].mean.zeros_like()?;
        for p in &parts {
            mean = (mean + (&p.mean * share(p))?)?;
        }
        // within-shard spread plus the spread of the shard means around the pooled one
        let mut var = parts[0].var.zeros_like()?;
        for p in &parts {
            var = (var + ((&p.var + (&p.mean - &mean)?.sqr()?)? * share(p))?)?;
        }
        let NormStatistics { running_mean, running_var, momentum: m, .. } = parts[0];
        let unbiased = nodes as f64 / (nodes as f64 - 1.0).max(1.0);
        running_mean.set(&((running_mean.as_tensor() * (1.0 - m))? + (mean * *m)?)?)?;
        running_var.set(&((running_var.as_tensor() * (1.0 - m))? + (var * (m * unbiased))?)?)?;
    }
    Ok(())
}

/// A seeded RNG for training passes.
pub fn training_rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// Redraws every variable of `varmap` from `seed`, with the initialisers the builders use
/// (Glorot-uniform over the last two dimensions of every matrix, zero biases and running
/// means, unit norm scales and running variances): candle's CPU RNG cannot be seeded, so this
/// is what makes a training run's start reproducible.
pub fn reseed(varmap: &candle_nn::VarMap, seed: u64) -> candle_core::Result<()> {
    let data = varmap.data().lock().map_err(|_| candle_core::Error::Msg("variable map poisoned".into()))?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for name in names {
        let var = &data[name];
        let t = var.as_tensor();
        let dims = t.dims().to_vec();
        let values: Vec<f32> = if dims.len() >= 2 {
            let (a, b) = (dims[dims.len() - 2], dims[dims.len() - 1]);
            let bound = (6.0 / (a + b) as f64).sqrt() as f32;
            (0..t.elem_count()).map(|_| rng.random_range(-bound..bound)).collect()
        } else {
            let one = name.ends_with("running_var") || name.ends_with("module.weight") || name == "layer_norm.weight";
            vec![if one { 1.0 } else { 0.0 }; t.elem_count()]
        };
        var.set(&Tensor::from_vec(values, t.shape(), t.device())?.to_dtype(t.dtype())?)?;
    }
    Ok(())
}

/// Trainable parameters in a variable map (BatchNorm running statistics excluded).
pub fn parameter_count(varmap: &candle_nn::VarMap) -> usize {
    let data = varmap
        .data()
        .lock()
        .map(|d| d.iter().filter(|(n, _)| !n.contains("running_")).map(|(_, v)| v.as_tensor().elem_count()).sum());
    data.unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::test_util::{max_abs_diff, random};
    use candle_core::{DType, Device};
    use candle_nn::{BatchNormConfig, VarMap};

    /// A BatchNorm of 8 channels with a non-trivial affine part and running mean.
    fn norm() -> BatchNorm {
        let mut map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
        let norm = candle_nn::batch_norm(8, BatchNormConfig::default(), vb).unwrap();
        for (name, seed) in [("weight", 3), ("bias", 4), ("running_mean", 5)] {
            map.set_one(name, random(&[8], seed, DType::F32)).unwrap();
        }
        norm
    }

    #[test]
    fn shards_normalise_alone_and_move_the_running_statistics_as_the_whole_batch() {
        let x = (random(&[30, 8], 1, DType::F32) * 3.0).unwrap();
        let mut rng = training_rng(1);
        let whole = norm();
        let y_whole = Pass::Train(&mut rng).batch_norm(&whole, &x).unwrap();
        // one shard of every node normalises as a training pass does, and moves nothing
        let (one, mut norms) = (norm(), Vec::new());
        let y_one = Pass::Shard { rng: &mut rng, norms: &mut norms }.batch_norm(&one, &x).unwrap();
        assert!(max_abs_diff(&y_whole, &y_one) < 1e-5);
        assert_eq!(max_abs_diff(one.running_mean(), norm().running_mean()), 0.0);
        // two shards: each by its own nodes alone; the running statistics move once, as the whole's
        let sharded = norm();
        let (a, b) = (x.narrow(0, 0, 12).unwrap(), x.narrow(0, 12, 18).unwrap());
        let (mut norms_a, mut norms_b, mut alone) = (Vec::new(), Vec::new(), Vec::new());
        let y_a = Pass::Shard { rng: &mut rng, norms: &mut norms_a }.batch_norm(&sharded, &a).unwrap();
        Pass::Shard { rng: &mut rng, norms: &mut norms_b }.batch_norm(&sharded, &b).unwrap();
        let y_a_alone = Pass::Shard { rng: &mut rng, norms: &mut alone }.batch_norm(&norm(), &a).unwrap();
        assert_eq!(max_abs_diff(&y_a, &y_a_alone), 0.0);
        update_running_statistics(&[norms_a, norms_b]).unwrap();
        assert!(max_abs_diff(sharded.running_mean(), norm().running_mean()) > 1e-3, "the update moved them");
        for (w, s) in [(whole.running_mean(), sharded.running_mean()), (whole.running_var(), sharded.running_var())] {
            assert!(max_abs_diff(w, s) < 1e-5, "running statistics differ by {}", max_abs_diff(w, s));
        }
        let e = update_running_statistics(&[norms, Vec::new()]).unwrap_err().to_string();
        assert!(e.contains("different numbers"), "{e}");
    }
}
