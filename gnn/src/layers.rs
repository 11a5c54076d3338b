//! What every architecture shares: PyG's linear-layer initialisation and the training /
//! inference switch with its seeded randomness.

use candle_core::Tensor;
use candle_nn::{Init, Linear, VarBuilder};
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
}

impl Pass<'_> {
    pub(crate) fn train(&self) -> bool {
        matches!(self, Pass::Train(_))
    }

    /// Inverted dropout with probability `p` (identity in inference).
    pub(crate) fn dropout(&mut self, x: &Tensor, p: f64) -> candle_core::Result<Tensor> {
        match self {
            Pass::Train(rng) if p > 0.0 => {
                let scale = 1.0 / (1.0 - p);
                let mask: Vec<f32> =
                    (0..x.elem_count()).map(|_| if rng.random::<f64>() < p { 0.0 } else { scale as f32 }).collect();
                x.mul(&Tensor::from_vec(mask, x.shape(), x.device())?.to_dtype(x.dtype())?)
            }
            _ => Ok(x.clone()),
        }
    }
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
