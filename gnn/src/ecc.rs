//! The edge-conditioned convolution network of SPEC §6.1 (ECC), with PyTorch Geometric's
//! parameter names (`NNConv(64, 64, nn, aggr='mean')`, root weight and bias).
//!
//! Structure: `input_proj` Linear(in → 64) · 3 × [`convs.k` NNConv → `norms.k` BatchNorm(64) →
//! ReLU → dropout 0.2] · `head.0` Linear(64 → 128) → ReLU → `head.2` Linear(128 → 1).
//! A conv's edge network is `convs.k.nn.0` Linear(128 → 32) → ReLU → `convs.k.nn.2`
//! Linear(32 → 64·64) on the edge attribute `[h_i ‖ h_j]` (target ‖ source); its output is the
//! `[in, out]` matrix of the edge. Messages run through the fused [`crate::edge_conv`] step,
//! which never builds those matrices.
//!
//! On neighbourhood graphs a node averages over its k nearest nodes instead of its whole
//! graph, and with edge offsets the edge attribute is `[h_i ‖ h_j ‖ p_j − p_i]` (the centroids'
//! offset in metres; `nn.0` takes 2C + 3 inputs). The offset's term splits like the rest:
//! `A_e (p_j − p_i)` is a source term `A_e p_j` and a target term `−A_e p_i`.

use candle_core::{Module, Tensor};
use candle_nn::{BatchNorm, BatchNormConfig, Init, Linear, VarBuilder};

use crate::edge_conv::{batched_edge_conv, neighbour_edge_conv};
use crate::layers::{glorot_linear, Pass};
use crate::neighbourhood::{Graphs, Neighbours};
use crate::GnnError;

/// Sizes and regularisation of an ECC network.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EccConfig {
    /// Input features per node (16 for T1, 17 for T3/T5).
    pub in_features: usize,
    /// Hidden width (the conv's in and out channels).
    pub hidden: usize,
    /// Hidden units of the edge network.
    pub edge_hidden: usize,
    /// Convolution layers.
    pub layers: usize,
    /// Dropout after each layer's activation.
    pub layer_dropout: f64,
    /// Width of the head's hidden layer.
    pub head_hidden: usize,
    /// The edge attribute also holds the relative offset of the centroids (neighbourhood
    /// graphs only).
    pub edge_offsets: bool,
}

impl EccConfig {
    /// SPEC §6.1: 64 wide, edge network 128 → 32 → 64·64, 3 layers, dropout 0.2, head 128.
    pub fn standard(in_features: usize) -> Self {
        EccConfig {
            in_features,
            hidden: 64,
            edge_hidden: 32,
            layers: 3,
            layer_dropout: 0.2,
            head_hidden: 128,
            edge_offsets: false,
        }
    }
}

/// PyG `NNConv(C, C, nn, aggr='mean', root_weight=True, bias=True)` on a complete graph or
/// neighbourhoods, without self-loops, edge attribute `[h_i ‖ h_j]` (`‖ p_j − p_i` with offsets).
#[derive(Debug, Clone)]
pub struct EccConv {
    /// `nn.0`: weight `[K, 2C]` (`[K, 2C + 3]` with offsets), bias `[K]`.
    edge_in: Linear,
    /// `nn.2.weight` `[C·C, K]` and `nn.2.bias` `[C·C]`.
    edge_out_weight: Tensor,
    edge_out_bias: Tensor,
    /// `lin.weight` `[C, C]` (the root weight, no bias of its own).
    root: Tensor,
    bias: Tensor,
    channels: usize,
}

impl EccConv {
    fn new(channels: usize, edge_hidden: usize, edge_offsets: bool, vb: VarBuilder) -> candle_core::Result<Self> {
        let out = channels * channels;
        let bound = (6.0 / (edge_hidden + out) as f64).sqrt();
        let root_bound = (3.0 / channels as f64).sqrt(); // Glorot, as `layers::reseed` draws it
        Ok(EccConv {
            edge_in: glorot_linear(2 * channels + if edge_offsets { 3 } else { 0 }, edge_hidden, vb.pp("nn").pp(0))?,
            edge_out_weight: vb.get_with_hints(
                (out, edge_hidden),
                "nn.2.weight",
                Init::Uniform { lo: -bound, up: bound },
            )?,
            edge_out_bias: vb.get_with_hints(out, "nn.2.bias", Init::Const(0.0))?,
            root: vb.get_with_hints(
                (channels, channels),
                "lin.weight",
                Init::Uniform { lo: -root_bound, up: root_bound },
            )?,
            bias: vb.get_with_hints(channels, "bias", Init::Const(0.0))?,
            channels,
        })
    }

    /// Whether the edge attribute holds the offsets.
    fn edge_offsets(&self) -> bool {
        self.edge_in.weight().dims().get(1) == Some(&(2 * self.channels + 3))
    }

    /// `h [N, C]` → `[N, C]` over `graphs`.
    pub fn forward(&self, h: &Tensor, graphs: Graphs<'_>) -> candle_core::Result<Tensor> {
        let (n, c) = (h.dim(0)?, self.channels);
        let k = self.edge_out_weight.dim(1)?;
        let a = self.edge_in.weight(); // [K, 2C (+3)]: target half, source half (, offset)
        let u = h.matmul(&a.narrow(1, 0, c)?.t()?)?.broadcast_add(self.edge_in.bias().expect("built with a bias"))?;
        let v = h.matmul(&a.narrow(1, c, c)?.t()?)?;
        let (u, v) = match (graphs, self.edge_offsets()) {
            (Graphs::NeighboursWithOffsets(_, positions), true) => {
                let e = positions.to_dtype(h.dtype())?.matmul(&a.narrow(1, 2 * c, 3)?.t()?)?;
                ((u - &e)?, (v + e)?)
            }
            (_, true) => candle_core::bail!("an ECC layer with edge offsets needs neighbourhoods and positions"),
            (_, false) => (u, v),
        };
        // the edge network's output bias is one more hidden unit, constant 1 (u = 1, v = 0)
        let u = Tensor::cat(&[&u, &Tensor::ones((n, 1), h.dtype(), h.device())?], 1)?;
        let v = Tensor::cat(&[&v, &Tensor::zeros((n, 1), h.dtype(), h.device())?], 1)?;
        // P_j[k, o] = Σ_c h_j[c] · nn.2.weight[c·C + o, k], bias as row K
        let b = self.edge_out_weight.reshape((c, c, k))?.permute((0, 2, 1))?;
        let b = Tensor::cat(&[&b, &self.edge_out_bias.reshape((c, 1, c))?], 1)?; // [C, K+1, C]
        let p = h.matmul(&b.reshape((c, (k + 1) * c))?)?.reshape((n, k + 1, c))?;
        let messages = match graphs {
            Graphs::Complete(offsets) => batched_edge_conv(&u, &v, &p, offsets)?,
            Graphs::Neighbours(g) | Graphs::NeighboursWithOffsets(g, _) => neighbour_edge_conv(&u, &v, &p, g)?,
        };
        (messages + h.matmul(&self.root.t()?)?)?.broadcast_add(&self.bias)
    }

    /// The same layer as PyG computes it, one `[C, C]` matrix per edge, on one complete
    /// graph (`edges` `None`) or on neighbourhoods, with the nodes' `positions` `[N, 3]` when
    /// the layer takes offsets: the reference the fused form is tested against (small graphs).
    pub fn forward_composed(
        &self,
        h: &Tensor,
        edges: Option<&Neighbours>,
        positions: Option<&Tensor>,
    ) -> candle_core::Result<Tensor> {
        let (n, c) = h.dims2()?;
        let target = h.unsqueeze(1)?.broadcast_as((n, n, c))?; // [i, j, :] = h_i
        let source = h.unsqueeze(0)?.broadcast_as((n, n, c))?; // [i, j, :] = h_j
        let mut attributes = vec![target, source.clone()];
        if let Some(p) = positions {
            attributes.push(p.unsqueeze(0)?.broadcast_sub(&p.unsqueeze(1)?)?); // [i, j, :] = p_j − p_i
        }
        let edge_attr = Tensor::cat(&attributes, 2)?;
        let edge_attr = edge_attr.reshape((n * n, edge_attr.dim(2)?))?;
        let hidden = self.edge_in.forward(&edge_attr)?.relu()?;
        let w = hidden.matmul(&self.edge_out_weight.t()?)?.broadcast_add(&self.edge_out_bias)?;
        let w = w.reshape((n * n, c, c))?;
        let messages = source.reshape((n * n, 1, c))?.matmul(&w)?.reshape((n, n, c))?;
        // which j each i averages over: every other node, or its other sources
        let mut mask = vec![0f32; n * n];
        for i in 0..n {
            for j in 0..n {
                let edge = edges.is_none_or(|g| g.of(i).contains(&(j as u32)));
                mask[i * n + j] = f32::from(u8::from(edge && i != j));
            }
        }
        let mask = Tensor::from_vec(mask, (n, n, 1), h.device())?.to_dtype(h.dtype())?;
        let count = mask.sum(1)?.clamp(1.0, f64::INFINITY)?; // [N, 1]: a mean over nothing is 0
        let mean = messages.broadcast_mul(&mask)?.sum(1)?.broadcast_div(&count)?;
        (mean + h.matmul(&self.root.t()?)?)?.broadcast_add(&self.bias)
    }
}

/// An ECC network.
#[derive(Debug, Clone)]
pub struct EccNet {
    config: EccConfig,
    input_proj: Linear,
    convs: Vec<EccConv>,
    norms: Vec<BatchNorm>,
    head_hidden: Linear,
    head_out: Linear,
}

impl EccNet {
    /// Builds the network on `vb` (fresh variables in a `VarMap`, or tensors from a file).
    pub fn new(config: EccConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let mut convs = Vec::new();
        let mut norms = Vec::new();
        for k in 0..config.layers {
            convs.push(EccConv::new(config.hidden, config.edge_hidden, config.edge_offsets, vb.pp("convs").pp(k))?);
            norms.push(candle_nn::batch_norm(
                config.hidden,
                BatchNormConfig::default(),
                vb.pp("norms").pp(k).pp("module"),
            )?);
        }
        Ok(EccNet {
            config,
            input_proj: glorot_linear(config.in_features, config.hidden, vb.pp("input_proj"))?,
            convs,
            norms,
            head_hidden: glorot_linear(config.hidden, config.head_hidden, vb.pp("head").pp(0))?,
            head_out: glorot_linear(config.head_hidden, 1, vb.pp("head").pp(2))?,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &EccConfig {
        &self.config
    }

    /// The layers, for tests against the composed reference.
    pub fn convs(&self) -> &[EccConv] {
        &self.convs
    }

    /// A batch of complete graphs stacked along the node axis (graph g is nodes
    /// `offsets[g]..offsets[g + 1]`) → one logit per node.
    pub fn forward_batch(&self, x: &Tensor, offsets: &[usize], pass: Pass<'_>) -> Result<Tensor, GnnError> {
        crate::check_features(x, self.config.in_features)?;
        self.forward_checked(x, Graphs::Complete(offsets), pass).map_err(GnnError::candle)
    }

    /// [`Self::forward_batch`] on features already checked (the `Model` checks once).
    pub(crate) fn forward_checked(
        &self,
        x: &Tensor,
        graphs: Graphs<'_>,
        mut pass: Pass<'_>,
    ) -> candle_core::Result<Tensor> {
        {
            let mut h = self.input_proj.forward(x)?;
            for (conv, norm) in self.convs.iter().zip(&self.norms) {
                h = conv.forward(&h, graphs)?;
                h = pass.batch_norm(norm, &h)?.relu()?;
                h = pass.dropout(&h, self.config.layer_dropout)?;
            }
            self.head_out.forward(&self.head_hidden.forward(&h)?.relu()?)?.squeeze(1)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layers::training_rng;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
    }

    #[test]
    fn parameter_count_matches_the_spec() {
        let varmap = VarMap::new();
        EccNet::new(EccConfig::standard(17), VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu)).unwrap();
        assert_eq!(crate::layers::parameter_count(&varmap), 440_353);
    }

    /// The fused layer equals PyG's per-edge-matrix formulation, forward and in every
    /// parameter's gradient.
    #[test]
    fn fused_layer_matches_the_per_edge_matrix_form() {
        let varmap = VarMap::new();
        let net =
            EccNet::new(EccConfig::standard(16), VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu)).unwrap();
        let conv = &net.convs()[0];
        let h = Tensor::randn(0f32, 1.0, (23, 64), &Device::Cpu).unwrap();
        let fused = conv.forward(&h, Graphs::Complete(&[0, 23])).unwrap();
        let composed = conv.forward_composed(&h, None, None).unwrap();
        assert!(max_abs_diff(&fused, &composed) < 1e-5, "{}", max_abs_diff(&fused, &composed));
        let w = Tensor::randn(0f32, 1.0, (23, 64), &Device::Cpu).unwrap();
        let g_fused = (fused * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let g_composed = (composed * &w).unwrap().sum_all().unwrap().backward().unwrap();
        for (name, var) in varmap.data().lock().unwrap().iter() {
            if !name.starts_with("convs.0.") || name.contains("running_") {
                continue;
            }
            let (a, b) = (g_fused.get(var.as_tensor()).unwrap(), g_composed.get(var.as_tensor()).unwrap());
            let scale = b.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
            assert!(max_abs_diff(a, b) <= 1e-4 * scale.max(1.0), "{name}: {} (scale {scale})", max_abs_diff(a, b));
        }
    }

    /// On neighbourhoods with offsets too: the fused layer is PyG's per-edge-matrix form
    /// restricted to the kNN edges, with `p_j − p_i` appended to each edge attribute.
    #[test]
    fn neighbourhood_layer_with_offsets_matches_the_per_edge_matrix_form() {
        let varmap = VarMap::new();
        let config = EccConfig { edge_offsets: true, ..EccConfig::standard(16) };
        let net = EccNet::new(config, VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu)).unwrap();
        let conv = &net.convs()[1];
        let n = 31;
        let positions = Tensor::randn(0f32, 2.0, (n, 3), &Device::Cpu).unwrap();
        let xyz: Vec<[f32; 3]> = positions.to_vec2::<f32>().unwrap().iter().map(|r| [r[0], r[1], r[2]]).collect();
        let graph = std::sync::Arc::new(Neighbours::knn(&xyz, &[0, n], 7));
        let h = Tensor::randn(0f32, 1.0, (n, 64), &Device::Cpu).unwrap();
        let fused = conv.forward(&h, Graphs::NeighboursWithOffsets(&graph, &positions)).unwrap();
        let composed = conv.forward_composed(&h, Some(&graph), Some(&positions)).unwrap();
        assert!(max_abs_diff(&fused, &composed) < 1e-4, "{}", max_abs_diff(&fused, &composed));
        // the offsets count: without them the layer's output differs
        assert!(
            max_abs_diff(
                &fused,
                &conv.forward_composed(&h, Some(&graph), Some(&positions.zeros_like().unwrap())).unwrap()
            ) > 1e-3
        );
        let w = Tensor::randn(0f32, 1.0, (n, 64), &Device::Cpu).unwrap();
        let g_fused = (fused * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let g_composed = (composed * &w).unwrap().sum_all().unwrap().backward().unwrap();
        for (name, var) in varmap.data().lock().unwrap().iter() {
            if !name.starts_with("convs.1.") {
                continue;
            }
            let (a, b) = (g_fused.get(var.as_tensor()).unwrap(), g_composed.get(var.as_tensor()).unwrap());
            let scale = b.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
            assert!(max_abs_diff(a, b) <= 1e-4 * scale.max(1.0), "{name}: {} (scale {scale})", max_abs_diff(a, b));
        }
        // a layer with offsets refuses graphs without positions
        assert!(conv.forward(&h, Graphs::Neighbours(&graph)).is_err());
    }

    #[test]
    fn models_reload_with_the_same_logits_and_pyg_names() {
        let varmap = VarMap::new();
        let config = EccConfig::standard(17);
        let net = EccNet::new(config, VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu)).unwrap();
        let x = Tensor::randn(0f32, 1.0, (30, 17), &Device::Cpu).unwrap();
        // one training pass moves the BatchNorm running statistics off their defaults
        net.forward_batch(&x, &[0, 12, 30], Pass::Train(&mut training_rng(2))).unwrap();
        let dir = std::env::temp_dir().join(format!("gnn-ecc-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("ecc.safetensors");
        varmap.save(&path).unwrap();
        let before = net.forward_batch(&x, &[0, 30], Pass::Eval).unwrap();
        let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[&path], DType::F32, &Device::Cpu) }.unwrap();
        let after = EccNet::new(config, vb).unwrap().forward_batch(&x, &[0, 30], Pass::Eval).unwrap();
        assert_eq!(max_abs_diff(&before, &after), 0.0);
        let names: Vec<String> = candle_core::safetensors::load(&path, &Device::Cpu).unwrap().into_keys().collect();
        for name in ["convs.0.nn.0.weight", "convs.2.nn.2.bias", "convs.1.lin.weight", "convs.1.bias", "head.2.weight"]
        {
            assert!(names.iter().any(|n| n == name), "{name} missing from {names:?}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
