//! The GATv2 networks of SPEC §6.1 (Standard and Complex), with PyTorch Geometric's parameter
//! names and layouts so a state dict trained in PyG loads here and gives the same logits.
//!
//! Structure: `input_proj` Linear(in → hidden) · `layers` × [`convs.k` GATv2Conv(hidden, C,
//! heads H, concat) → `norms.k` BatchNorm(hidden) → ELU → dropout] · (`layer_norm`, Complex
//! only) · `head.0` Linear(hidden → head) → ReLU → Dropout(0.5) → `head.3` Linear(head → 1).
//! A graph is complete with self-loops (the fused [`crate::attention`] kernel) or a
//! neighbourhood graph ([`crate::neighbourhood`]), as the model was trained.

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{BatchNorm, BatchNormConfig, Init, Linear, VarBuilder, VarMap};
use rand::Rng;

use crate::attention::{batched_complete_gatv2, CompleteGatv2};
use crate::layers::{glorot_linear, Pass};
use crate::neighbourhood::{neighbour_gatv2, neighbour_gatv2_offsets, Graphs};
use crate::GnnError;

/// Sizes and regularisation of a GATv2 network.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gatv2Config {
    /// Input features per node (16 for T1, 17 for T3/T5).
    pub in_features: usize,
    /// Hidden width (= heads × channels).
    pub hidden: usize,
    /// Attention heads.
    pub heads: usize,
    /// GATv2 layers.
    pub layers: usize,
    /// Dropout on the attention coefficients.
    pub attention_dropout: f64,
    /// Dropout after each layer's activation.
    pub layer_dropout: f64,
    /// A per-node LayerNorm before the head.
    pub layer_norm: bool,
    /// Width of the head's hidden layer.
    pub head_hidden: usize,
    /// Dropout in the head.
    pub head_dropout: f64,
    /// PyG's `GATv2Conv(..., residual=True)`: each conv adds `res(x)` (Linear without bias),
    /// so a node keeps its own features through attention over a complete graph.
    pub residual: bool,
    /// PyG's `GATv2Conv(edge_dim=3, fill_value=0.0)` with the sources' relative offsets as
    /// edge attributes (`lin_edge`, no bias); neighbourhood graphs only.
    pub edge_offsets: bool,
}

impl Gatv2Config {
    /// Standard GATv2: 64 wide, 4 heads × 16, 3 layers, attention dropout 0.2, head 128.
    pub fn standard(in_features: usize) -> Self {
        Gatv2Config {
            in_features,
            hidden: 64,
            heads: 4,
            layers: 3,
            attention_dropout: 0.2,
            layer_dropout: 0.0,
            layer_norm: false,
            head_hidden: 128,
            head_dropout: 0.5,
            residual: false,
            edge_offsets: false,
        }
    }

    /// Complex GATv2: 128 wide, 8 heads × 16, 4 layers, dropout 0.3, LayerNorm, head 256.
    pub fn complex(in_features: usize) -> Self {
        Gatv2Config {
            in_features,
            hidden: 128,
            heads: 8,
            layers: 4,
            attention_dropout: 0.0,
            layer_dropout: 0.3,
            layer_norm: true,
            head_hidden: 256,
            head_dropout: 0.5,
            residual: false,
            edge_offsets: false,
        }
    }

    /// The same network with residual convolutions.
    pub fn with_residual(self, residual: bool) -> Self {
        Gatv2Config { residual, ..self }
    }

    /// The same network with relative offsets as edge attributes.
    pub fn with_edge_offsets(self, edge_offsets: bool) -> Self {
        Gatv2Config { edge_offsets, ..self }
    }

    fn channels(&self) -> usize {
        self.hidden / self.heads
    }
}

/// PyG `GATv2Conv(hidden, C, heads=H, concat=True, add_self_loops=True, share_weights=False)`:
/// `lin_l`, `lin_r` (weight `[H·C, in]`, bias `[H·C]`), `att` `[1, H, C]`, `bias` `[H·C]`,
/// with `residual=True` `res` (weight `[H·C, in]`, no bias), and with `edge_dim=3` `lin_edge`
/// (weight `[H·C, 3]`, no bias).
#[derive(Debug, Clone)]
pub struct Gatv2Conv {
    lin_l: Linear,
    lin_r: Linear,
    res: Option<Linear>,
    lin_edge: Option<Linear>,
    att: Tensor,
    bias: Tensor,
    heads: usize,
    channels: usize,
}

impl Gatv2Conv {
    fn new(config: &Gatv2Config, inputs: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        let (heads, channels, residual) = (config.heads, config.channels(), config.residual);
        let hc = heads * channels;
        let lin_edge = if config.edge_offsets {
            // PyG: Linear(edge_dim, H·C, bias=False, weight_initializer='glorot')
            let bound = (6.0 / (3 + hc) as f64).sqrt();
            let w = vb.get_with_hints((hc, 3), "lin_edge.weight", Init::Uniform { lo: -bound, up: bound })?;
            Some(Linear::new(w, None))
        } else {
            None
        };
        let bound = (6.0 / (heads + channels) as f64).sqrt();
        let res = if residual {
            let bound = (6.0 / (inputs + hc) as f64).sqrt();
            let w = vb.get_with_hints((hc, inputs), "res.weight", Init::Uniform { lo: -bound, up: bound })?;
            Some(Linear::new(w, None))
        } else {
            None
        };
        Ok(Gatv2Conv {
            res,
            lin_edge,
            lin_l: glorot_linear(inputs, hc, vb.pp("lin_l"))?,
            lin_r: glorot_linear(inputs, hc, vb.pp("lin_r"))?,
            att: vb.get_with_hints((1, heads, channels), "att", Init::Uniform { lo: -bound, up: bound })?,
            bias: vb.get_with_hints(hc, "bias", Init::Const(0.0))?,
            heads,
            channels,
        })
    }

    /// `x [N, in]` → `[N, H·C]` over `graphs`; `attention` carries the dropout settings.
    fn forward(&self, x: &Tensor, graphs: Graphs<'_>, attention: CompleteGatv2) -> candle_core::Result<Tensor> {
        let n = x.dim(0)?;
        let xl = self.lin_l.forward(x)?.reshape((n, self.heads, self.channels))?;
        let xr = self.lin_r.forward(x)?.reshape((n, self.heads, self.channels))?;
        let att = self.att.reshape((self.heads, self.channels))?;
        let out = match (graphs, &self.lin_edge) {
            (Graphs::Complete(offsets), None) => batched_complete_gatv2(&xl, &xr, &att, attention, offsets)?,
            (Graphs::Neighbours(g) | Graphs::NeighboursWithOffsets(g, _), None) => {
                neighbour_gatv2(&xl, &xr, &att, attention, g)?
            }
            (Graphs::NeighboursWithOffsets(g, positions), Some(lin_edge)) => {
                let q = lin_edge.forward(positions)?.reshape((n, self.heads, self.channels))?;
                neighbour_gatv2_offsets(&xl, &xr, &q, &att, attention, g)?
            }
            (_, Some(_)) => candle_core::bail!("a GATv2 layer with edge offsets needs neighbourhoods and positions"),
        };
        let out = out.reshape((n, self.heads * self.channels))?.broadcast_add(&self.bias)?;
        match &self.res {
            Some(res) => out + res.forward(x)?,
            None => Ok(out),
        }
    }
}

/// A per-node LayerNorm composed from differentiable ops (candle's fused one has no backward).
#[derive(Debug, Clone)]
struct NodeLayerNorm {
    weight: Tensor,
    bias: Tensor,
}

impl NodeLayerNorm {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mean = x.mean_keepdim(1)?;
        let centred = x.broadcast_sub(&mean)?;
        let var = centred.sqr()?.mean_keepdim(1)?;
        centred.broadcast_div(&(var + 1e-5)?.sqrt()?)?.broadcast_mul(&self.weight)?.broadcast_add(&self.bias)
    }
}

/// A GATv2 network (Standard or Complex, by its config).
#[derive(Debug, Clone)]
pub struct Gatv2Net {
    config: Gatv2Config,
    input_proj: Linear,
    convs: Vec<Gatv2Conv>,
    norms: Vec<BatchNorm>,
    layer_norm: Option<NodeLayerNorm>,
    head_hidden: Linear,
    head_out: Linear,
}

impl Gatv2Net {
    /// Builds the network on `vb` (fresh variables in a `VarMap`, or tensors from a file).
    pub fn new(config: Gatv2Config, vb: VarBuilder) -> candle_core::Result<Self> {
        let hidden = config.hidden;
        let mut convs = Vec::new();
        let mut norms = Vec::new();
        for k in 0..config.layers {
            convs.push(Gatv2Conv::new(&config, hidden, vb.pp("convs").pp(k))?);
            norms.push(candle_nn::batch_norm(hidden, BatchNormConfig::default(), vb.pp("norms").pp(k).pp("module"))?);
        }
        let layer_norm = if config.layer_norm {
            let vb = vb.pp("layer_norm");
            Some(NodeLayerNorm {
                weight: vb.get_with_hints(hidden, "weight", Init::Const(1.0))?,
                bias: vb.get_with_hints(hidden, "bias", Init::Const(0.0))?,
            })
        } else {
            None
        };
        Ok(Gatv2Net {
            config,
            input_proj: glorot_linear(config.in_features, hidden, vb.pp("input_proj"))?,
            convs,
            norms,
            layer_norm,
            head_hidden: glorot_linear(hidden, config.head_hidden, vb.pp("head").pp(0))?,
            head_out: glorot_linear(config.head_hidden, 1, vb.pp("head").pp(3))?,
        })
    }

    /// A fresh network with its variables in `varmap`.
    pub fn fresh(config: Gatv2Config, varmap: &VarMap, device: &Device) -> Result<Self, GnnError> {
        Gatv2Net::new(config, VarBuilder::from_varmap(varmap, DType::F32, device)).map_err(GnnError::candle)
    }

    /// The configuration.
    pub fn config(&self) -> &Gatv2Config {
        &self.config
    }

    /// Node features `x [N, in]` of one graph (N ≥ 1, finite) → one logit per node `[N]`.
    pub fn forward(&self, x: &Tensor, pass: Pass<'_>) -> Result<Tensor, GnnError> {
        let n = x.dims().first().copied().unwrap_or(0);
        self.forward_batch(x, &[0, n], pass)
    }

    /// A batch of graphs stacked along the node axis, graph g being nodes
    /// `offsets[g]..offsets[g + 1]`: each graph is complete on its own, BatchNorm's statistics
    /// are over the whole batch (as in PyG) → one logit per node.
    pub fn forward_batch(&self, x: &Tensor, offsets: &[usize], pass: Pass<'_>) -> Result<Tensor, GnnError> {
        crate::check_features(x, self.config.in_features)?;
        self.forward_checked(x, Graphs::Complete(offsets), pass).map_err(GnnError::candle)
    }

    /// The network over `graphs`, on features already checked (the `Model` checks once).
    pub(crate) fn forward_checked(
        &self,
        x: &Tensor,
        graphs: Graphs<'_>,
        mut pass: Pass<'_>,
    ) -> candle_core::Result<Tensor> {
        {
            let mut h = self.input_proj.forward(x)?;
            for (conv, norm) in self.convs.iter().zip(&self.norms) {
                let attention = attention_settings(&mut pass, self.config.attention_dropout);
                h = conv.forward(&h, graphs, attention)?;
                h = pass.batch_norm(norm, &h)?.elu(1.0)?;
                h = pass.dropout(&h, self.config.layer_dropout)?;
            }
            if let Some(ln) = &self.layer_norm {
                h = ln.forward(&h)?;
            }
            let h = self.head_hidden.forward(&h)?.relu()?;
            let h = pass.dropout(&h, self.config.head_dropout)?;
            self.head_out.forward(&h)?.squeeze(1)
        }
    }
}

/// The fused attention's settings for this pass: seeded dropout in training.
fn attention_settings(pass: &mut Pass<'_>, p: f64) -> CompleteGatv2 {
    match pass.rng() {
        Some(rng) if p > 0.0 => CompleteGatv2 { negative_slope: 0.2, dropout: p, seed: Some(rng.random()) },
        _ => CompleteGatv2::eval(0.2),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layers::training_rng;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn features(n: usize, f: usize, seed: u64) -> Tensor {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let v: Vec<f32> = (0..n * f).map(|_| rng.random_range(-1.0..1.0)).collect();
        Tensor::from_vec(v, (n, f), &Device::Cpu).unwrap()
    }

    #[test]
    fn parameter_counts_match_the_spec() {
        for (config, expected) in [
            (Gatv2Config::standard(16), 35_265),
            (Gatv2Config::standard(17), 35_329),
            (Gatv2Config::complex(17), 169_985),
        ] {
            let varmap = VarMap::new();
            Gatv2Net::fresh(config, &varmap, &Device::Cpu).unwrap();
            assert_eq!(crate::layers::parameter_count(&varmap), expected, "{config:?}");
        }
    }

    #[test]
    fn saved_models_reload_with_the_same_logits_and_pyg_names() {
        let dir = std::env::temp_dir().join(format!("gnn-gatv2-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("m.safetensors");
        let varmap = VarMap::new();
        let config = Gatv2Config::standard(17);
        let net = Gatv2Net::fresh(config, &varmap, &Device::Cpu).unwrap();
        let x = features(40, 17, 1);
        // one training pass moves the BatchNorm running statistics off their defaults
        let mut rng = training_rng(3);
        net.forward(&x, Pass::Train(&mut rng)).unwrap();
        let before = net.forward(&x, Pass::Eval).unwrap();
        varmap.save(&path).unwrap();
        let names: Vec<String> = candle_core::safetensors::load(&path, &Device::Cpu).unwrap().into_keys().collect();
        for name in
            ["convs.2.att", "convs.0.lin_l.weight", "norms.1.module.running_var", "input_proj.bias", "head.3.weight"]
        {
            assert!(names.iter().any(|n| n == name), "{name} missing from {names:?}");
        }
        let spec = crate::ModelSpec::new(crate::Arch::StandardGatv2, 3).unwrap();
        // a file without a spec in its metadata (as PyG writes them): loads when told what it is
        let e = crate::Model::load(&path, None, &Device::Cpu).unwrap_err().to_string();
        assert!(e.contains("does not say what it is") && e.contains("architecture, window, residual and edges"), "{e}");
        let loaded = crate::Model::load(&path, Some(spec), &Device::Cpu).unwrap();
        let after = loaded.forward(&x, Pass::Eval).unwrap();
        let diff = (before - after).unwrap().abs().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(diff, 0.0);
        // the wrong architecture for the file: a clear error naming the tensor
        let complex = crate::ModelSpec::new(crate::Arch::ComplexGatv2, 3).unwrap();
        let e = crate::Model::load(&path, Some(complex), &Device::Cpu).unwrap_err().to_string();
        assert!(e.contains("m.safetensors") && e.contains("convs.0"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A few Adam steps on a toy task in batches of four graphs cut the loss in training and
    /// in evaluation, end to end through the fused backward. The task is one these models can
    /// learn: every node of a graph is positive when the graph's first feature is shifted up.
    /// (They cannot learn "my feature exceeds my graph's mean": on a complete graph without
    /// residual connections attention averages the node's own features away; and with one
    /// graph per step BatchNorm's per-graph statistics do that subtraction for them in training
    /// but not in evaluation.)
    #[test]
    fn a_few_training_steps_learn_a_toy_task() {
        use candle_nn::Optimizer;
        let varmap = VarMap::new();
        let net = Gatv2Net::fresh(Gatv2Config::standard(16), &varmap, &Device::Cpu).unwrap();
        let graphs: Vec<(Tensor, Tensor)> = (0..8)
            .map(|g| {
                let n = 30 + 5 * g as usize;
                let up = g % 2 == 0;
                let shift: Vec<f32> = (0..n * 16)
                    .map(|k| {
                        if k % 16 == 0 {
                            if up {
                                0.5
                            } else {
                                -0.5
                            }
                        } else {
                            0.0
                        }
                    })
                    .collect();
                let x = (features(n, 16, 100 + g) + Tensor::from_vec(shift, (n, 16), &Device::Cpu).unwrap()).unwrap();
                (x, Tensor::full(if up { 1f32 } else { 0.0 }, n, &Device::Cpu).unwrap())
            })
            .collect();
        let batches: Vec<(Tensor, Tensor, Vec<usize>)> = graphs
            .chunks(4)
            .map(|chunk| {
                let mut offsets = vec![0];
                for (x, _) in chunk {
                    offsets.push(offsets.last().unwrap() + x.dim(0).unwrap());
                }
                let xs: Vec<&Tensor> = chunk.iter().map(|(x, _)| x).collect();
                let ys: Vec<&Tensor> = chunk.iter().map(|(_, y)| y).collect();
                (Tensor::cat(&xs, 0).unwrap(), Tensor::cat(&ys, 0).unwrap(), offsets)
            })
            .collect();
        let params = candle_nn::ParamsAdamW { lr: 5e-3, weight_decay: 0.0, ..Default::default() };
        let mut opt = candle_nn::AdamW::new(varmap.all_vars(), params).unwrap();
        let mut rng = training_rng(11);
        let eval_loss = |net: &Gatv2Net| -> f32 {
            let losses: Vec<f32> = graphs
                .iter()
                .map(|(x, y)| {
                    let l = net.forward(x, Pass::Eval).unwrap();
                    crate::loss::bce_with_logits(&l, y, 1.0).unwrap().to_scalar::<f32>().unwrap()
                })
                .collect();
            losses.iter().sum::<f32>() / losses.len() as f32
        };
        let before = eval_loss(&net);
        let mut epoch_loss = Vec::new();
        for _ in 0..40 {
            let mut total = 0.0;
            for (x, y, offsets) in &batches {
                let logits = net.forward_batch(x, offsets, Pass::Train(&mut rng)).unwrap();
                let loss = crate::loss::bce_with_logits(&logits, y, 1.0).unwrap();
                total += loss.to_scalar::<f32>().unwrap();
                opt.backward_step(&loss).unwrap();
            }
            epoch_loss.push(total / batches.len() as f32);
        }
        let (first, last) = (epoch_loss[0], epoch_loss[epoch_loss.len() - 1]);
        assert!(last < 0.5 * first, "training loss by epoch {epoch_loss:?}");
        let after = eval_loss(&net);
        assert!(after < 0.7 * before, "evaluation loss {before} → {after}");
    }

    #[test]
    fn training_passes_are_seeded_and_bad_inputs_refused() {
        let varmap = VarMap::new();
        let net = Gatv2Net::fresh(Gatv2Config::standard(16), &varmap, &Device::Cpu).unwrap();
        let x = features(25, 16, 2);
        let a = net.forward(&x, Pass::Train(&mut training_rng(7))).unwrap().to_vec1::<f32>().unwrap();
        let b = net.forward(&x, Pass::Train(&mut training_rng(7))).unwrap().to_vec1::<f32>().unwrap();
        let c = net.forward(&x, Pass::Eval).unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(a, b, "same seed, same dropout");
        assert_ne!(a, c);
        assert_eq!(c.len(), 25);
        assert!(net.forward(&features(5, 17, 1), Pass::Eval).unwrap_err().to_string().contains("17 features"));
        let empty = Tensor::zeros((0, 16), DType::F32, &Device::Cpu).unwrap();
        assert!(net.forward(&empty, Pass::Eval).unwrap_err().to_string().contains("no nodes"));
        let mut v = vec![0f32; 3 * 16];
        v[20] = f32::NAN;
        let nan = Tensor::from_vec(v, (3, 16), &Device::Cpu).unwrap();
        assert!(net.forward(&nan, Pass::Eval).unwrap_err().to_string().contains("node 1"));
    }
}
