//! One interface over the three architectures: which one (`Arch`), for which temporal window
//! (`ModelSpec`), and the network itself (`Model`).

use candle_core::{Device, Tensor};
use candle_nn::VarMap;

use crate::ecc::{EccConfig, EccNet};
use crate::gatv2::{Gatv2Config, Gatv2Net};
use crate::layers::Pass;
use crate::neighbourhood::{Edges, Graphs, CENTROID_COLUMN};
use crate::GnnError;

/// The architectures of SPEC §6.1.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Arch {
    /// Standard GATv2 (≈ 35 K parameters).
    StandardGatv2,
    /// Complex GATv2 (≈ 170 K parameters).
    ComplexGatv2,
    /// Edge-conditioned convolution (≈ 440 K parameters).
    Ecc,
    /// Baseline: the Standard model's input layer and head per voxel, without message passing.
    VoxelMlp,
}

impl Arch {
    /// The graph networks of SPEC §6.1, in the order reports list them.
    pub const GNNS: [Arch; 3] = [Arch::StandardGatv2, Arch::ComplexGatv2, Arch::Ecc];
    /// Every architecture, the baseline last.
    pub const ALL: [Arch; 4] = [Arch::StandardGatv2, Arch::ComplexGatv2, Arch::Ecc, Arch::VoxelMlp];

    /// The name used on the command line and in files.
    pub fn name(self) -> &'static str {
        match self {
            Arch::StandardGatv2 => "standard-gatv2",
            Arch::ComplexGatv2 => "complex-gatv2",
            Arch::Ecc => "ecc",
            Arch::VoxelMlp => "voxel-mlp",
        }
    }
}

impl std::fmt::Display for Arch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A name that is no architecture.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown architecture {0:?}; expected one of standard-gatv2, complex-gatv2, ecc, voxel-mlp")]
pub struct UnknownArch(pub String);

impl std::str::FromStr for Arch {
    type Err = UnknownArch;
    fn from_str(s: &str) -> Result<Self, UnknownArch> {
        Arch::ALL.into_iter().find(|a| a.name() == s).ok_or_else(|| UnknownArch(s.to_owned()))
    }
}

/// An architecture for a temporal window (T1 → 16 features, T3 / T5 → 17).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub struct ModelSpec {
    /// The architecture.
    pub arch: Arch,
    /// Frames per graph: 1, 3 or 5.
    pub window: usize,
    /// GATv2 only: residual convolutions (PyG `GATv2Conv(residual=True)`, tensors
    /// `convs.k.res.weight`), off in SPEC §6.1's definition.
    #[serde(default)]
    pub residual: bool,
    /// The graphs it was trained on: complete (the thesis's) or k-nearest neighbourhoods,
    /// which the model builds from the nodes' centroids. Not for the voxel MLP.
    #[serde(default)]
    pub edges: Edges,
    /// Neighbourhood GATv2 and ECC only: the source's offset from the target (`p_j − p_i`,
    /// metres, the centroid features before standardisation) as edge attributes (PyG
    /// `GATv2Conv(edge_dim=3, fill_value=0.0)`, tensors `convs.k.lin_edge.weight`; ECC's edge
    /// network takes it after `[h_i ‖ h_j]`, `convs.k.nn.0.weight` `[32, 131]`).
    #[serde(default)]
    pub edge_offsets: bool,
}

impl ModelSpec {
    /// Checks the window.
    pub fn new(arch: Arch, window: usize) -> Result<Self, GnnError> {
        if ![1, 3, 5].contains(&window) {
            return Err(GnnError::Spec(format!("window {window}: models exist for windows 1, 3 and 5")));
        }
        Ok(ModelSpec { arch, window, residual: false, edges: Edges::Complete, edge_offsets: false })
    }

    /// The same spec on `edges` (refused for the voxel MLP, which passes no messages).
    pub fn with_edges(self, edges: Edges) -> Result<Self, GnnError> {
        if edges != Edges::Complete && self.arch == Arch::VoxelMlp {
            return Err(GnnError::Spec(format!("{}: complete graphs only, not {edges}", self.arch)));
        }
        Ok(ModelSpec { edges, ..self })
    }

    /// The same spec with relative offsets as edge attributes (GATv2 and ECC on
    /// neighbourhoods only: the complete-graph kernels take none).
    pub fn with_edge_offsets(self, edge_offsets: bool) -> Result<Self, GnnError> {
        if edge_offsets && (self.arch == Arch::VoxelMlp || self.edges == Edges::Complete) {
            return Err(GnnError::Spec(format!(
                "{}: edge offsets need a GATv2 or ECC model on neighbourhood graphs (knn:K or radius:R)",
                self
            )));
        }
        Ok(ModelSpec { edge_offsets, ..self })
    }

    /// The same spec with residual GATv2 convolutions (refused for the other architectures).
    pub fn with_residual(self, residual: bool) -> Result<Self, GnnError> {
        if residual && !matches!(self.arch, Arch::StandardGatv2 | Arch::ComplexGatv2) {
            return Err(GnnError::Spec(format!("{}: only the GATv2 models have a residual variant", self.arch)));
        }
        Ok(ModelSpec { residual, ..self })
    }

    /// What flags or settings say a model is: `None` when they say nothing (the file's own
    /// spec decides); architecture and window must come together, and the graph options
    /// (`edges`, `edge_offsets`) need them.
    pub fn expected(
        arch: Option<Arch>,
        window: Option<usize>,
        residual: Option<bool>,
        edges: Option<Edges>,
        edge_offsets: bool,
    ) -> Result<Option<Self>, GnnError> {
        match (arch, window) {
            (Some(arch), Some(window)) => Ok(Some(
                ModelSpec::new(arch, window)?
                    .with_residual(residual.unwrap_or(false))?
                    .with_edges(edges.unwrap_or(Edges::Complete))?
                    .with_edge_offsets(edge_offsets)?,
            )),
            (None, None) if edges.is_some() || edge_offsets => {
                Err(GnnError::Spec("give the architecture and the window with the edges".into()))
            }
            (None, None) => Ok(None),
            _ => Err(GnnError::Spec("give the architecture and the window together, or neither".into())),
        }
    }

    /// Node features the model takes.
    pub fn in_features(self) -> usize {
        if self.window == 1 {
            16
        } else {
            17
        }
    }
}

impl std::fmt::Display for ModelSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}{} T{}", self.arch, if self.residual { " (residual)" } else { "" }, self.window)?;
        match self.edges {
            Edges::Complete => Ok(()),
            e => write!(f, " {e}{}", if self.edge_offsets { " +offsets" } else { "" }),
        }
    }
}

/// The node features of a model file that does not say (PyG, older builds): SPEC §5.5's
/// two-robot features (16 for a single frame, 17 with a temporal window). A file says which
/// features it takes by name; the graph builder (`fusion_core::graph::FeatureSet`) defines the
/// names, and a server runs a model only on graphs of the same name.
pub const FEATURE_SET: &str = "spec-5.5-two-robot";
/// The safetensors metadata key holding a file's [`ModelFileSpec`] (JSON).
pub const METADATA_KEY: &str = "cpml.model";
/// The version of [`ModelFileSpec`] this build writes and reads.
pub const FILE_FORMAT: u32 = 1;

/// What a model file says it is, in its safetensors metadata under [`METADATA_KEY`]: enough
/// to load and run it without being told (architecture, window, residual, graph
/// construction: `edges` in the flattened spec), and what it expects of its input (feature
/// set, features per node, whether it standardises its input) and its decision threshold.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ModelFileSpec {
    /// [`FILE_FORMAT`] when written.
    pub format: u32,
    /// Architecture, window, residual, edges.
    #[serde(flatten)]
    pub spec: ModelSpec,
    /// [`FEATURE_SET`].
    pub features: String,
    /// Node features per node.
    pub in_features: usize,
    /// Probability above which a node is called occupied.
    pub threshold: f64,
    /// Whether the file standardises its input (`input_norm.*` tensors).
    pub input_norm: bool,
}

impl ModelFileSpec {
    /// Reads the spec from a `.safetensors` file's bytes: `None` for a file without one (an
    /// older file, or one from PyG).
    pub fn read(bytes: &[u8], origin: &str) -> Result<Option<ModelFileSpec>, GnnError> {
        let bad = |message: String| GnnError::Model { path: origin.to_owned(), message };
        let (_, metadata) =
            safetensors::SafeTensors::read_metadata(bytes).map_err(|e| bad(format!("not a safetensors file: {e}")))?;
        let Some(text) = metadata.metadata().as_ref().and_then(|m| m.get(METADATA_KEY)) else { return Ok(None) };
        let spec: ModelFileSpec =
            serde_json::from_str(text).map_err(|e| bad(format!("metadata {METADATA_KEY} is not a model spec: {e}")))?;
        if spec.format != FILE_FORMAT {
            return Err(bad(format!("model file format {} (this build reads {FILE_FORMAT})", spec.format)));
        }
        if spec.in_features != spec.spec.in_features() {
            return Err(bad(format!(
                "it takes {} features ({:?}); this build runs {} features per node for {}",
                spec.in_features,
                spec.features,
                spec.spec.in_features(),
                spec.spec
            )));
        }
        ModelSpec::new(spec.spec.arch, spec.spec.window)
            .and_then(|s| s.with_residual(spec.spec.residual))
            .and_then(|s| s.with_edges(spec.spec.edges))
            .and_then(|s| s.with_edge_offsets(spec.spec.edge_offsets))
            .map_err(|e| bad(e.to_string()))?;
        Ok(Some(spec))
    }

    /// The spec to load a file with: the file's own, checked against `expected` (from flags or
    /// a config) when both exist; `expected` for a file without one. The check covers the
    /// graph options only when `expected` names neighbourhoods: otherwise the file says its
    /// edges.
    pub fn resolve(
        stored: Option<&ModelFileSpec>,
        expected: Option<ModelSpec>,
        origin: &str,
    ) -> Result<ModelSpec, GnnError> {
        let asked = |s: &ModelFileSpec, e: ModelSpec| match e.edges {
            Edges::Complete if !e.edge_offsets => {
                ModelSpec { edges: s.spec.edges, edge_offsets: s.spec.edge_offsets, ..e }
            }
            _ => e,
        };
        match (stored, expected) {
            (Some(s), Some(e)) if s.spec != asked(s, e) => Err(GnnError::Model {
                path: origin.to_owned(),
                message: format!("the file is {}, not {} as asked (leave the architecture, window, residual and edges out to take the file's)", s.spec, asked(s, e)),
            }),
            (Some(s), _) => Ok(s.spec),
            (None, Some(e)) => Ok(e),
            (None, None) => Err(GnnError::Model {
                path: origin.to_owned(),
                message: format!("the file does not say what it is (no {METADATA_KEY} metadata: saved by an older build or by PyG); give its architecture, window, residual and edges"),
            }),
        }
    }
}

/// Per-feature standardisation `(x − mean) / std` applied before the network, fitted on the
/// training split. It is stored beside the weights as `input_norm.mean` / `input_norm.std`
/// (`[F]`); a file without them (e.g. from PyG) takes raw features.
#[derive(Debug, Clone)]
pub struct InputNorm {
    /// Mean per feature.
    pub mean: Vec<f32>,
    /// Standard deviation per feature (features with none get 1).
    pub std: Vec<f32>,
}

impl InputNorm {
    /// Fits mean and standard deviation per feature over rows of `width` values.
    pub fn fit<'a>(rows: impl IntoIterator<Item = &'a [f32]>, width: usize) -> InputNorm {
        let (mut sum, mut sq, mut n) = (vec![0f64; width], vec![0f64; width], 0usize);
        for row in rows {
            for (k, v) in row.iter().enumerate().take(width) {
                sum[k] += f64::from(*v);
                sq[k] += f64::from(*v) * f64::from(*v);
            }
            n += 1;
        }
        let n = n.max(1) as f64;
        let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
        let std = sq
            .iter()
            .zip(&mean)
            .map(|(q, m)| {
                let sd = (q / n - m * m).max(0.0).sqrt();
                if sd > 1e-6 {
                    sd as f32
                } else {
                    1.0
                }
            })
            .collect();
        InputNorm { mean: mean.iter().map(|m| *m as f32).collect(), std }
    }

    fn tensors(&self, device: &Device) -> candle_core::Result<(Tensor, Tensor)> {
        let f = self.mean.len();
        Ok((Tensor::from_vec(self.mean.clone(), f, device)?, Tensor::from_vec(self.std.clone(), f, device)?))
    }
}

/// The networks behind [`Model`].
#[derive(Debug, Clone)]
enum Net {
    Gatv2(Gatv2Net),
    Ecc(EccNet),
    Mlp(VoxelMlp),
}

/// A network of any architecture, with its input standardisation and decision threshold.
#[derive(Debug, Clone)]
pub struct Model {
    spec: ModelSpec,
    net: Net,
    /// (mean, std) tensors `[F]`.
    input_norm: Option<(Tensor, Tensor)>,
    /// Probability above which a node is called occupied.
    threshold: f64,
    /// The name of the node features it takes ([`FEATURE_SET`] unless told otherwise).
    features: String,
    /// Where the weights live, for saving.
    weights: Weights,
}

/// The tensors behind a model: trainable variables, or what a file held.
#[derive(Clone)]
enum Weights {
    Vars(VarMap),
    Loaded(std::collections::HashMap<String, Tensor>),
}

/// Names of the optional tensors beside the network's own.
impl std::fmt::Debug for Weights {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Weights::Vars(_) => "Weights::Vars",
            Weights::Loaded(_) => "Weights::Loaded",
        })
    }
}

const NORM_MEAN: &str = "input_norm.mean";
const NORM_STD: &str = "input_norm.std";
const THRESHOLD: &str = "decision.threshold";

impl Model {
    fn build(spec: ModelSpec, vb: candle_nn::VarBuilder) -> candle_core::Result<Net> {
        let f = spec.in_features();
        Ok(match spec.arch {
            Arch::StandardGatv2 | Arch::ComplexGatv2 => {
                let config =
                    if spec.arch == Arch::StandardGatv2 { Gatv2Config::standard(f) } else { Gatv2Config::complex(f) };
                let config = config.with_residual(spec.residual).with_edge_offsets(spec.edge_offsets);
                Net::Gatv2(Gatv2Net::new(config, vb)?)
            }
            Arch::Ecc => {
                Net::Ecc(EccNet::new(EccConfig { edge_offsets: spec.edge_offsets, ..EccConfig::standard(f) }, vb)?)
            }
            Arch::VoxelMlp => Net::Mlp(VoxelMlp::new(f, vb)?),
        })
    }

    /// A fresh network with its variables in `varmap`, taking inputs through `input_norm`.
    pub fn fresh(
        spec: ModelSpec,
        varmap: &VarMap,
        input_norm: Option<&InputNorm>,
        device: &Device,
    ) -> Result<Model, GnnError> {
        if let Some(n) = input_norm {
            if n.mean.len() != spec.in_features() || n.std.len() != spec.in_features() {
                return Err(GnnError::Spec(format!(
                    "input normalisation for {} features; {spec} takes {}",
                    n.mean.len(),
                    spec.in_features()
                )));
            }
        }
        let vb = candle_nn::VarBuilder::from_varmap(varmap, candle_core::DType::F32, device);
        let run = || -> candle_core::Result<Model> {
            Ok(Model {
                spec,
                net: Model::build(spec, vb)?,
                input_norm: input_norm.map(|n| n.tensors(device)).transpose()?,
                threshold: 0.5,
                features: FEATURE_SET.to_owned(),
                weights: Weights::Vars(varmap.clone()),
            })
        };
        run().map_err(GnnError::candle)
    }

    /// Loads a network from `.safetensors` (names in `docs/models.md`; PyG's
    /// `num_batches_tracked` are ignored; a missing, misshaped, unplaceable or non-float32
    /// tensor is an error naming it). The file's own spec decides what it is; `expected` checks it, and is needed for a
    /// file without one ([`ModelFileSpec::resolve`]).
    pub fn load(path: &std::path::Path, expected: Option<ModelSpec>, device: &Device) -> Result<Model, GnnError> {
        let origin = path.display().to_string();
        let bytes =
            std::fs::read(path).map_err(|e| GnnError::Model { path: origin.clone(), message: e.to_string() })?;
        Model::from_bytes(&bytes, expected, &origin, device)
    }

    /// Loads a network from the bytes of a `.safetensors` file (`origin` names it in errors).
    pub fn from_bytes(
        bytes: &[u8],
        expected: Option<ModelSpec>,
        origin: &str,
        device: &Device,
    ) -> Result<Model, GnnError> {
        let stored = ModelFileSpec::read(bytes, origin)?;
        let spec = ModelFileSpec::resolve(stored.as_ref(), expected, origin)?;
        let tensors = candle_core::safetensors::load_buffer(bytes, device)
            .map_err(|e| GnnError::Model { path: origin.to_owned(), message: e.to_string() })?;
        let model = Model::from_tensors(spec, tensors, origin, device)?;
        match stored {
            // the metadata and the tensor agree, or the file is inconsistent
            Some(s) if (s.threshold - model.threshold).abs() > 1e-6 || s.input_norm != model.input_norm.is_some() => {
                Err(GnnError::Model {
                    path: origin.to_owned(),
                    message: format!("its metadata ({s:?}) disagrees with its tensors"),
                })
            }
            Some(s) => Ok(model.with_features(&s.features)),
            None => Ok(model),
        }
    }

    /// What [`Model::save`] writes into the file's metadata.
    pub fn file_spec(&self) -> ModelFileSpec {
        ModelFileSpec {
            format: FILE_FORMAT,
            spec: self.spec,
            features: self.features.clone(),
            in_features: self.spec.in_features(),
            threshold: f64::from(self.threshold as f32),
            input_norm: self.input_norm.is_some(),
        }
    }

    fn from_tensors(
        spec: ModelSpec,
        tensors: std::collections::HashMap<String, Tensor>,
        origin: &str,
        device: &Device,
    ) -> Result<Model, GnnError> {
        let bad = |e: candle_core::Error| GnnError::Model { path: origin.to_owned(), message: e.to_string() };
        let run = || -> candle_core::Result<Model> {
            let f = spec.in_features();
            let vb = candle_nn::VarBuilder::from_tensors(tensors.clone(), candle_core::DType::F32, device);
            let input_norm = if vb.contains_tensor(NORM_MEAN) {
                let (mean, std) = (vb.get(f, NORM_MEAN)?, vb.get(f, NORM_STD)?);
                if std.to_vec1::<f32>()?.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
                    candle_core::bail!("{NORM_STD} must be finite and positive");
                }
                Some((mean, std))
            } else {
                None
            };
            let threshold = if vb.contains_tensor(THRESHOLD) {
                let t = f64::from(vb.get(1, THRESHOLD)?.to_vec1::<f32>()?[0]);
                if !(t > 0.0 && t < 1.0) {
                    candle_core::bail!("{THRESHOLD} is {t}; it must lie strictly between 0 and 1");
                }
                t
            } else {
                0.5
            };
            if !spec.residual && vb.contains_tensor("convs.0.res.weight") {
                candle_core::bail!("the file has residual convolutions (convs.0.res.weight): load it as residual");
            }
            // a missing tensor says more about a mismatch than an extra one: build first
            let net = Model::build(spec, vb)?;
            check_tensor_names_and_types(spec, &tensors)?;
            Ok(Model {
                spec,
                net,
                input_norm,
                threshold,
                features: FEATURE_SET.to_owned(),
                weights: Weights::Loaded(tensors),
            })
        };
        run().map_err(bad)
    }

    /// The same model calling nodes occupied above probability `p`.
    pub fn with_decision_threshold(mut self, p: f64) -> Model {
        self.threshold = p;
        self
    }

    /// The probability above which a node is called occupied (0.5 unless the file says).
    pub fn decision_threshold(&self) -> f64 {
        self.threshold
    }

    /// The threshold as a logit: a node is occupied when its logit exceeds this.
    pub fn decision_logit(&self) -> f32 {
        (self.threshold / (1.0 - self.threshold)).ln() as f32
    }

    /// Saves weights, input standardisation and decision threshold as one `.safetensors` file,
    /// with its [`ModelFileSpec`] in the metadata.
    pub fn save(&self, path: &std::path::Path) -> Result<(), GnnError> {
        let mut tensors: std::collections::HashMap<String, Tensor> = match &self.weights {
            Weights::Vars(v) => v
                .data()
                .lock()
                .map_err(|_| GnnError::Tensor("variable map poisoned".into()))?
                .iter()
                .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
                .collect(),
            Weights::Loaded(t) => t.clone(),
        };
        if let Some((mean, std)) = &self.input_norm {
            tensors.insert(NORM_MEAN.into(), mean.clone());
            tensors.insert(NORM_STD.into(), std.clone());
        }
        let threshold = Tensor::new(&[self.threshold as f32], mean_device(&tensors)).map_err(GnnError::candle)?;
        tensors.insert(THRESHOLD.into(), threshold);
        let spec = serde_json::to_string(&self.file_spec()).map_err(|e| GnnError::Tensor(e.to_string()))?;
        let metadata = std::collections::HashMap::from([(METADATA_KEY.to_owned(), spec)]);
        safetensors::serialize_to_file(&tensors, Some(metadata), path)
            .map_err(|e| GnnError::Model { path: path.display().to_string(), message: e.to_string() })
    }

    /// What the model is.
    pub fn spec(&self) -> ModelSpec {
        self.spec
    }

    /// The name of the node features it takes.
    pub fn features(&self) -> &str {
        &self.features
    }

    /// The same model, recorded as taking the features named `features` (what it was trained
    /// on; saved in the file).
    pub fn with_features(self, features: &str) -> Model {
        Model { features: features.to_owned(), ..self }
    }

    /// Node features per node.
    pub fn in_features(&self) -> usize {
        self.spec.in_features()
    }

    /// One graph `[N, F]` → one logit per node.
    pub fn forward(&self, x: &Tensor, pass: Pass<'_>) -> Result<Tensor, GnnError> {
        let n = x.dims().first().copied().unwrap_or(0);
        self.forward_batch(x, &[0, n], pass)
    }

    /// A batch of graphs stacked along the node axis (graph g is nodes
    /// `offsets[g]..offsets[g + 1]`) → one logit per node. Each graph is complete on its own,
    /// or, for a neighbourhood model, split into the neighbourhoods of its nodes' centroids
    /// (features 3–5, before standardisation).
    pub fn forward_batch(&self, x: &Tensor, offsets: &[usize], pass: Pass<'_>) -> Result<Tensor, GnnError> {
        crate::check_features(x, self.in_features())?;
        let neighbours = match self.spec.edges {
            Edges::Complete => None,
            edges => {
                let n = x.dim(0).map_err(GnnError::candle)?;
                crate::kernels::check_offsets("neighbourhoods", offsets, n)
                    .map_err(|e| GnnError::Input(e.to_string()))?;
                let centroids = x
                    .narrow(1, CENTROID_COLUMN, 3)
                    .and_then(|c| c.to_dtype(candle_core::DType::F32)?.to_vec2::<f32>())
                    .map_err(GnnError::candle)?;
                let centroids: Vec<[f32; 3]> = centroids.iter().map(|r| [r[0], r[1], r[2]]).collect();
                edges.neighbours(&centroids, offsets).map(std::sync::Arc::new)
            }
        };
        // offsets are metres between centroids: taken before standardisation, like the kNN
        let positions = match self.spec.edge_offsets {
            true => Some(x.narrow(1, CENTROID_COLUMN, 3).map_err(GnnError::candle)?),
            false => None,
        };
        let graphs = match (&neighbours, &positions) {
            (Some(g), Some(p)) => Graphs::NeighboursWithOffsets(g, p),
            (Some(g), None) => Graphs::Neighbours(g),
            (None, _) => Graphs::Complete(offsets),
        };
        let x = match &self.input_norm {
            Some((mean, std)) => x.broadcast_sub(mean).and_then(|t| t.broadcast_div(std)).map_err(GnnError::candle)?,
            None => x.clone(),
        };
        match &self.net {
            Net::Gatv2(n) => n.forward_checked(&x, graphs, pass),
            Net::Ecc(n) => n.forward_checked(&x, graphs, pass),
            Net::Mlp(n) => n.forward(&x, pass),
        }
        .map_err(GnnError::candle)
    }
}

fn mean_device(tensors: &std::collections::HashMap<String, Tensor>) -> &Device {
    tensors.values().next().map_or(&Device::Cpu, |t| t.device())
}

/// The per-voxel baseline: `input_proj` Linear(in → 64) → ReLU → `head.0` Linear(64 → 128) →
/// ReLU → Dropout(0.5) → `head.3` Linear(128 → 1): the Standard model without its convolutions.
#[derive(Debug, Clone)]
struct VoxelMlp {
    input_proj: candle_nn::Linear,
    head_hidden: candle_nn::Linear,
    head_out: candle_nn::Linear,
}

impl VoxelMlp {
    fn new(in_features: usize, vb: candle_nn::VarBuilder) -> candle_core::Result<Self> {
        use crate::layers::glorot_linear;
        Ok(VoxelMlp {
            input_proj: glorot_linear(in_features, 64, vb.pp("input_proj"))?,
            head_hidden: glorot_linear(64, 128, vb.pp("head").pp(0))?,
            head_out: glorot_linear(128, 1, vb.pp("head").pp(3))?,
        })
    }

    fn forward(&self, x: &Tensor, mut pass: Pass<'_>) -> candle_core::Result<Tensor> {
        use candle_core::Module;
        let h = self.input_proj.forward(x)?.relu()?;
        let h = self.head_hidden.forward(&h)?.relu()?;
        self.head_out.forward(&pass.dropout(&h, 0.5)?)?.squeeze(1)
    }
}

/// Refuses a file with tensors the network has no place for (another architecture, other
/// options, a typo in an exporter) or weights in another type than float32, naming them;
/// PyG's BatchNorm step counters (`*.num_batches_tracked`) are the one thing let through.
fn check_tensor_names_and_types(
    spec: ModelSpec,
    tensors: &std::collections::HashMap<String, Tensor>,
) -> candle_core::Result<()> {
    // the names this network reads, from a throw-away one built on the CPU
    let probe = VarMap::new();
    Model::build(spec, candle_nn::VarBuilder::from_varmap(&probe, candle_core::DType::F32, &Device::Cpu))?;
    let known = probe.data().lock().map_err(|_| candle_core::Error::Msg("variable map poisoned".into()))?;
    let ignored = |name: &str| name.ends_with(".num_batches_tracked");
    let unknown: Vec<String> = tensors
        .keys()
        .filter(|k| !known.contains_key(*k) && ![NORM_MEAN, NORM_STD, THRESHOLD].contains(&k.as_str()) && !ignored(k))
        .cloned()
        .collect();
    if let Some(named) = some_named(unknown) {
        candle_core::bail!("{named} a {spec} has no place for: a file for another architecture or options?");
    }
    let wide: Vec<String> = tensors
        .iter()
        .filter(|(k, t)| !ignored(k) && t.dtype() != candle_core::DType::F32)
        .map(|(k, t)| format!("{k} ({:?})", t.dtype()))
        .collect();
    if let Some(named) = some_named(wide) {
        candle_core::bail!("{named} not float32: save the weights as float32 (e.g. model.float() in PyTorch)");
    }
    Ok(())
}

/// "N tensor(s) (first, …)" for a non-empty list, sorted so the message is stable.
fn some_named(mut names: Vec<String>) -> Option<String> {
    names.sort_unstable();
    let more = if names.len() > 1 { ", …" } else { "" };
    names.first().map(|first| format!("{} tensor(s) ({first}{more})", names.len()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layers::training_rng;

    /// candle drops gradients silently through ops without backward: every parameter of every
    /// architecture (and the residual variants) must get a finite, non-zero one, in batches.
    #[test]
    fn every_parameter_gets_a_gradient() {
        let specs = Arch::ALL.iter().map(|a| ModelSpec::new(*a, 3).unwrap()).chain([
            ModelSpec::new(Arch::StandardGatv2, 3).unwrap().with_residual(true).unwrap(),
            ModelSpec::new(Arch::ComplexGatv2, 1).unwrap().with_residual(true).unwrap(),
            ModelSpec::new(Arch::StandardGatv2, 1)
                .unwrap()
                .with_residual(true)
                .unwrap()
                .with_edges(Edges::Knn(4))
                .unwrap(),
            ModelSpec::new(Arch::StandardGatv2, 1)
                .unwrap()
                .with_residual(true)
                .unwrap()
                .with_edges(Edges::Knn(4))
                .unwrap()
                .with_edge_offsets(true)
                .unwrap(),
            ModelSpec::new(Arch::Ecc, 1).unwrap().with_edges(Edges::Knn(4)).unwrap().with_edge_offsets(true).unwrap(),
        ]);
        for spec in specs {
            let varmap = VarMap::new();
            let f = spec.in_features();
            let norm = InputNorm { mean: vec![0.1; f], std: vec![2.0; f] };
            let model = Model::fresh(spec, &varmap, Some(&norm), &Device::Cpu).unwrap();
            let x = Tensor::randn(0f32, 1.0, (30, f), &Device::Cpu).unwrap();
            let logits = model.forward_batch(&x, &[0, 12, 30], Pass::Train(&mut training_rng(1))).unwrap();
            let grads = logits.sqr().unwrap().sum_all().unwrap().backward().unwrap();
            for (name, var) in varmap.data().lock().unwrap().iter() {
                if name.contains("running_") {
                    continue;
                }
                let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("{spec} {name}: no gradient"));
                let n = g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
                assert!(n > 0.0 && n.is_finite(), "{spec} {name}: gradient norm {n}");
            }
        }
    }

    /// Edge offsets are a neighbourhood setting (GATv2, ECC), recorded in the file and taken from it.
    #[test]
    fn edge_offsets_travel_with_the_file() {
        let plain = ModelSpec::new(Arch::StandardGatv2, 1).unwrap();
        assert!(plain.with_edge_offsets(true).unwrap_err().to_string().contains("knn:K"));
        let ecc = ModelSpec::new(Arch::Ecc, 1).unwrap();
        assert!(ecc.with_edge_offsets(true).is_err());
        let spec = plain.with_edges(Edges::Knn(6)).unwrap().with_edge_offsets(true).unwrap();
        assert_eq!(spec.to_string(), "standard-gatv2 T1 knn:6 +offsets");
        let path = std::env::temp_dir().join(format!("gnn-model-offsets-{}.safetensors", std::process::id()));
        let model = Model::fresh(spec, &VarMap::new(), None, &Device::Cpu).unwrap();
        model.save(&path).unwrap();
        let loaded = Model::load(&path, Some(plain), &Device::Cpu).unwrap();
        assert_eq!(loaded.spec(), spec, "the file says its edges and offsets");
        let x = Tensor::randn(0f32, 1.0, (20, 16), &Device::Cpu).unwrap();
        let a = loaded.forward(&x, Pass::Eval).unwrap();
        assert_eq!(a.to_vec1::<f32>().unwrap(), model.forward(&x, Pass::Eval).unwrap().to_vec1::<f32>().unwrap());
        // asking for other neighbourhoods than the file's is refused, naming both
        let other = plain.with_edges(Edges::Knn(16)).unwrap();
        let e = Model::load(&path, Some(other), &Device::Cpu).unwrap_err().to_string();
        assert!(e.contains("the file is standard-gatv2 T1 knn:6 +offsets, not standard-gatv2 T1 knn:16"), "{e}");
        // the same tensors without metadata (as PyG writes them): the flags must name the
        // edges and offsets, and only the right ones load
        let tensors = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
        candle_core::safetensors::save(&tensors, &path).unwrap();
        let expected = |edges, offsets| ModelSpec::expected(Some(Arch::StandardGatv2), Some(1), None, edges, offsets);
        let e = Model::load(&path, expected(None, false).unwrap(), &Device::Cpu).unwrap_err().to_string();
        assert!(e.contains("lin_edge") && e.contains("no place for"), "{e}");
        let pyg = Model::load(&path, expected(Some(Edges::Knn(6)), true).unwrap(), &Device::Cpu).unwrap();
        assert_eq!(pyg.spec(), spec);
        assert_eq!(pyg.forward(&x, Pass::Eval).unwrap().to_vec1::<f32>().unwrap(), a.to_vec1::<f32>().unwrap());
        assert!(expected(None, true).unwrap_err().to_string().contains("knn:K"), "offsets without neighbourhoods");
        let e = ModelSpec::expected(None, None, None, Some(Edges::Knn(6)), false).unwrap_err().to_string();
        assert!(e.contains("with the edges"), "{e}");
        std::fs::remove_file(&path).unwrap();
    }

    /// A tensor the network has no place for, or one in float64, is refused by name; PyG's
    /// BatchNorm step counter is let through.
    #[test]
    fn unknown_and_float64_tensors_are_refused_by_name() {
        let spec = ModelSpec::new(Arch::StandardGatv2, 1).unwrap();
        let path = std::env::temp_dir().join(format!("gnn-model-extra-{}.safetensors", std::process::id()));
        Model::fresh(spec, &VarMap::new(), None, &Device::Cpu).unwrap().save(&path).unwrap();
        let tensors = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
        let with = |name: &str, t: Tensor| {
            let mut more = tensors.clone();
            more.insert(name.to_owned(), t);
            candle_core::safetensors::save(&more, &path).unwrap();
            Model::load(&path, Some(spec), &Device::Cpu).map(|_| ()).map_err(|e| e.to_string())
        };
        let counter = Tensor::new(&[7i64], &Device::Cpu).unwrap();
        assert_eq!(with("norms.0.num_batches_tracked", counter), Ok(()));
        let stray = Tensor::zeros(4, candle_core::DType::F32, &Device::Cpu).unwrap();
        let e = with("convs.9.lin_l.weight", stray).unwrap_err();
        assert!(e.contains("convs.9.lin_l.weight") && e.contains("no place for"), "{e}");
        let (name, weight) = tensors.iter().find(|(k, _)| k.ends_with("lin_l.weight")).unwrap();
        let e = with(name, weight.to_dtype(candle_core::DType::F64).unwrap()).unwrap_err();
        assert!(e.contains(name.as_str()) && e.contains("F64") && e.contains("float32"), "{e}");
        std::fs::remove_file(&path).unwrap();
    }

    /// Standardisation, threshold and spec travel with the weights (the file says what it is);
    /// a claim that contradicts the file, a residual file taken for a plain one, a bad
    /// threshold or window are refused.
    #[test]
    fn extras_round_trip_and_mismatches_are_refused() {
        let spec = ModelSpec::new(Arch::StandardGatv2, 1).unwrap().with_residual(true).unwrap();
        let varmap = VarMap::new();
        let norm = InputNorm { mean: (0..16).map(|i| i as f32).collect(), std: vec![3.0; 16] };
        let model = Model::fresh(spec, &varmap, Some(&norm), &Device::Cpu).unwrap().with_decision_threshold(0.3);
        let path = std::env::temp_dir().join(format!("gnn-model-{}.safetensors", std::process::id()));
        model.save(&path).unwrap();
        let x = Tensor::randn(0f32, 5.0, (20, 16), &Device::Cpu).unwrap();
        let back = Model::load(&path, None, &Device::Cpu).unwrap();
        assert_eq!((back.spec(), back.decision_threshold() as f32), (spec, 0.3));
        assert_eq!(back.file_spec(), model.file_spec());
        assert!(back.file_spec().input_norm && back.file_spec().in_features == 16);
        let (a, b) = (model.forward(&x, Pass::Eval).unwrap(), back.forward(&x, Pass::Eval).unwrap());
        assert_eq!(a.to_vec1::<f32>().unwrap(), b.to_vec1::<f32>().unwrap());
        let plain = ModelSpec::new(Arch::StandardGatv2, 1).unwrap();
        let e = Model::load(&path, Some(plain), &Device::Cpu).unwrap_err().to_string();
        assert!(e.contains("the file is standard-gatv2 (residual) T1"), "{e}");
        let bytes = std::fs::read(&path).unwrap();
        assert!(Model::from_bytes(&bytes, Some(spec), "bytes", &Device::Cpu).is_ok());
        // the same tensors without the metadata: only a claim loads them, and a wrong one fails
        let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).unwrap();
        candle_core::safetensors::save(&tensors, &path).unwrap();
        let e = Model::load(&path, None, &Device::Cpu).unwrap_err().to_string();
        assert!(e.contains("does not say what it is"), "{e}");
        assert_eq!(Model::load(&path, Some(spec), &Device::Cpu).unwrap().decision_threshold() as f32, 0.3);
        let e = Model::load(&path, Some(plain), &Device::Cpu).unwrap_err().to_string();
        assert!(e.contains("residual"), "{e}");
        // another feature set loads and says so (whoever builds graphs checks the name); a
        // later format or another width is refused, not guessed at
        let write = |spec: &ModelFileSpec, from: &str, to: &str| {
            let text = serde_json::to_string(spec).unwrap().replace(from, to);
            let metadata = std::collections::HashMap::from([(METADATA_KEY.to_owned(), text)]);
            safetensors::serialize_to_file(&tensors, Some(metadata), &path).unwrap();
        };
        write(&model.file_spec(), FEATURE_SET, "fleet-1");
        assert_eq!(Model::load(&path, None, &Device::Cpu).unwrap().features(), "fleet-1");
        for (from, to) in [("\"format\":1", "\"format\":9"), ("\"in_features\":16", "\"in_features\":18")] {
            write(&model.file_spec(), from, to);
            assert!(Model::load(&path, None, &Device::Cpu).is_err(), "{to}");
        }
        assert!(Model::from_bytes(&bytes[..100], Some(spec), "bytes", &Device::Cpu)
            .unwrap_err()
            .to_string()
            .contains("bytes"));
        // a neighbourhood model says so in its file, and its logits come back the same; the
        // flags name the network, the file its edges
        let knn = spec.with_edges(Edges::Knn(8)).unwrap();
        let model = Model::fresh(knn, &VarMap::new(), Some(&norm), &Device::Cpu).unwrap();
        model.save(&path).unwrap();
        let back = Model::load(&path, Some(spec), &Device::Cpu).unwrap();
        assert_eq!((back.spec(), back.spec().to_string().as_str()), (knn, "standard-gatv2 (residual) T1 knn:8"));
        let (a, b) = (model.forward(&x, Pass::Eval).unwrap(), back.forward(&x, Pass::Eval).unwrap());
        assert_eq!(a.to_vec1::<f32>().unwrap(), b.to_vec1::<f32>().unwrap());
        let complete = Model::fresh(spec, &varmap, Some(&norm), &Device::Cpu).unwrap();
        assert_ne!(complete.forward(&x, Pass::Eval).unwrap().to_vec1::<f32>().unwrap(), b.to_vec1::<f32>().unwrap());
        for bad in [("\"edges\":\"knn:8\"", "\"edges\":\"knn:0\""), ("\"arch\":\"standard-gatv2\"", "\"arch\":\"ecc\"")]
        {
            write(&model.file_spec(), bad.0, bad.1);
            assert!(Model::load(&path, None, &Device::Cpu).is_err(), "{}", bad.1);
        }
        // a radius model likewise, its cap written out; a radius the file cannot mean is refused
        let radius = spec.with_edges("radius:0.5".parse().unwrap()).unwrap().with_edge_offsets(true).unwrap();
        let model = Model::fresh(radius, &VarMap::new(), Some(&norm), &Device::Cpu).unwrap();
        model.save(&path).unwrap();
        let back = Model::load(&path, None, &Device::Cpu).unwrap();
        assert_eq!(back.spec().to_string(), "standard-gatv2 (residual) T1 radius:0.5:32 +offsets");
        let (a, b) = (model.forward(&x, Pass::Eval).unwrap(), back.forward(&x, Pass::Eval).unwrap());
        assert_eq!(a.to_vec1::<f32>().unwrap(), b.to_vec1::<f32>().unwrap());
        write(&model.file_spec(), "\"edges\":\"radius:0.5:32\"", "\"edges\":\"radius:-1\"");
        assert!(Model::load(&path, None, &Device::Cpu).is_err(), "a negative radius");
        assert!(ModelSpec::new(Arch::VoxelMlp, 1).unwrap().with_edges(Edges::Knn(16)).is_err());
        let ecc = ModelSpec::new(Arch::Ecc, 1).unwrap().with_edges(Edges::Knn(16)).unwrap();
        assert!(ecc.with_edge_offsets(true).is_ok());
        assert!(ModelSpec::new(Arch::Ecc, 1).unwrap().with_edge_offsets(true).is_err(), "offsets need neighbourhoods");
        assert!(ModelSpec::new(Arch::Ecc, 2).is_err());
        assert!(ModelSpec::new(Arch::Ecc, 1).unwrap().with_residual(true).is_err());
        let wrong = InputNorm { mean: vec![0.0; 17], std: vec![1.0; 17] };
        assert!(Model::fresh(spec, &VarMap::new(), Some(&wrong), &Device::Cpu).is_err());
        std::fs::remove_file(&path).unwrap();
    }
}
