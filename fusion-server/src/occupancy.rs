//! Live occupancy: the model runs on every fusion cycle's graph and the result becomes an
//! `OccupancyFrame` (SPEC §7), scored online against the geometric ground truth.

use std::path::Path;

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use cpml_endpoint::ConfigError;
use cpml_proto::v1;
use cpml_proto::wire;
use cpml_stats::Confusion;
use fusion_core::graph::{FeatureSet, GraphConfig};
use fusion_core::server::Cycle;
use gnn::{Arch, Model, ModelFileSpec, ModelSpec, Pass};

/// The model compiled into the binaries (`models/shipped.safetensors`, card in
/// `models/README.md`), so the server and the demo predict occupancy out of the box. Like
/// every model file this build writes, it says what it is in its metadata.
pub static SHIPPED_MODEL: &[u8] = include_bytes!("../../models/shipped.safetensors");
/// The model for fleet features (`models/fleet.safetensors`): any number of robots.
pub static SHIPPED_FLEET_MODEL: &[u8] = include_bytes!("../../models/fleet.safetensors");

/// The shipped model for graphs of `features`, and how errors name it.
fn shipped_model(features: FeatureSet) -> (&'static [u8], &'static str) {
    match features {
        FeatureSet::PerRobot => (SHIPPED_MODEL, "the shipped model"),
        FeatureSet::Fleet => (SHIPPED_FLEET_MODEL, "the shipped fleet model"),
    }
}

/// The `[model]` table of the server's config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// Run a model on every cycle (off: only graph summaries are published).
    pub enabled: bool,
    /// `shipped` (the model compiled in for `graph.features`: two-robot or fleet) or a
    /// `.safetensors` file.
    pub file: String,
    /// Architecture (standard-gatv2, complex-gatv2, ecc or voxel-mlp): a check on what the
    /// file says it is, or, for a file that does not say (older builds, PyG), what it is.
    pub arch: Option<String>,
    /// Its temporal window (must equal `graph.window`); a check, or for a file that does not
    /// say, what it is.
    pub window: Option<usize>,
    /// GATv2 with residual convolutions; a check, or for a file that does not say, what it is
    /// (default false).
    pub residual: Option<bool>,
    /// Graph edges, `complete`, `knn:K` or `radius:R[:K]`; a check when it names neighbourhoods, or for a file
    /// that does not say, what it is (default complete).
    pub edges: Option<String>,
    /// Relative offsets as edge attributes (with `edges = "knn:K"` or `"radius:R"`), likewise.
    pub edge_offsets: Option<bool>,
    /// Decision threshold on the probability (default: the file's, else 0.5).
    pub threshold: Option<f64>,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            enabled: true,
            file: "shipped".into(),
            arch: None,
            window: None,
            residual: None,
            edges: None,
            edge_offsets: None,
            threshold: None,
        }
    }
}

impl ModelConfig {
    /// What the settings say the model is, if they say it (`arch` and `window` both given).
    fn expected(&self) -> Result<Option<ModelSpec>, ConfigError> {
        let invalid = |field, message: String| ConfigError::Invalid { field, message };
        let arch = self
            .arch
            .as_deref()
            .map(str::parse::<Arch>)
            .transpose()
            .map_err(|e| invalid("model.arch", e.to_string()))?;
        let edges =
            self.edges.as_deref().map(str::parse::<gnn::Edges>).transpose().map_err(|e| invalid("model.edges", e))?;
        let field = match (arch.is_some() && self.window.is_some(), self.edge_offsets == Some(true)) {
            (false, _) => "model.arch",
            (true, true) => "model.edge_offsets",
            (true, false) if edges.is_some() => "model.edges",
            (true, false) => "model.window",
        };
        ModelSpec::expected(arch, self.window, self.residual, edges, self.edge_offsets == Some(true))
            .map_err(|e| invalid(field, e.to_string()))
    }

    /// What the model is (the file's spec, checked against the settings) without building
    /// it, with what the file itself records (`None` for a file without metadata), or `None`
    /// when disabled: e.g. to build graphs of its window and features; `features` chooses the
    /// shipped model.
    pub fn spec(&self, features: FeatureSet) -> Result<Option<(ModelSpec, Option<ModelFileSpec>)>, ConfigError> {
        if !self.enabled {
            return Ok(None);
        }
        let invalid = |message: String| ConfigError::Invalid { field: "model.file", message };
        let (bytes, origin) = match self.file.as_str() {
            "shipped" => {
                let (bytes, origin) = shipped_model(features);
                (std::borrow::Cow::Borrowed(bytes), origin)
            }
            file => (std::fs::read(file).map_err(|e| invalid(format!("{file}: {e}")))?.into(), file),
        };
        let stored = ModelFileSpec::read(&bytes, origin).map_err(|e| invalid(e.to_string()))?;
        let spec =
            ModelFileSpec::resolve(stored.as_ref(), self.expected()?, origin).map_err(|e| invalid(e.to_string()))?;
        Ok(Some((spec, stored)))
    }

    /// Loads the model, or `None` when disabled; errors name the field. The file's own spec
    /// decides what it is; `arch`, `window` and `residual` check it (or name it, for a file
    /// without one); its window must be `graph.window` and its features those `graph` builds
    /// for `robots` robots, so a mismatch fails here and never on every cycle.
    pub fn load(&self, graph: &GraphConfig, robots: usize) -> Result<Option<OccupancyModel>, ConfigError> {
        let graph_window = graph.window;
        if !self.enabled {
            return Ok(None);
        }
        let invalid = |field, message: String| ConfigError::Invalid { field, message };
        let expected = self.expected()?;
        let shipped = self.file == "shipped";
        let model = if shipped {
            let (bytes, origin) = shipped_model(graph.features);
            Model::from_bytes(bytes, expected, origin, &Device::Cpu)
        } else {
            Model::load(Path::new(&self.file), expected, &Device::Cpu)
        }
        .map_err(|e| invalid("model.file", e.to_string()))?;
        let spec = model.spec();
        if let Some(residual) = self.residual.filter(|r| *r != spec.residual) {
            return Err(invalid("model.residual", format!("{residual}, but the file is {spec}")));
        }
        if spec.window != graph_window {
            return Err(invalid(
                "model.window",
                format!(
                    "the model takes T{} graphs but graph.window is {graph_window}: set graph.window = {}",
                    spec.window, spec.window
                ),
            ));
        }
        let builds = graph.features.model_name(robots);
        if model.features() != builds {
            let advice = match (model.features(), graph.features) {
                (_, FeatureSet::PerRobot) if robots != 2 && model.features() == FeatureSet::PerRobot.model_name(2) => format!(
                    "it takes the two-robot features of SPEC §5.5 and this server serves {robots} robots: set graph.features = \"fleet\" (fusion-server --features fleet; file = \"shipped\" then loads the shipped fleet model), serve two robots, or set [model] enabled = false"
                ),
                (m, _) if m == FeatureSet::Fleet.model_name(robots) => "it takes fleet features: set graph.features = \"fleet\"".to_owned(),
                _ => format!("use a model trained on {builds:?} graphs"),
            };
            return Err(invalid(
                "model.file",
                format!(
                    "the model takes {:?} node features but this server builds {builds:?}: {advice}",
                    model.features()
                ),
            ));
        }
        let model = match self.threshold {
            Some(t) if t > 0.0 && t < 1.0 => model.with_decision_threshold(t),
            Some(t) => return Err(invalid("model.threshold", format!("{t} must lie strictly between 0 and 1"))),
            None => model,
        };
        let name = format!("{spec} ({})", if shipped { "shipped" } else { &self.file });
        Ok(Some(OccupancyModel { model, name }))
    }
}

/// A loaded model and the name frames carry.
#[derive(Debug, Clone)]
pub struct OccupancyModel {
    model: Model,
    name: String,
}

impl OccupancyModel {
    /// The model's name in frames and logs.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The probability of each current-frame node of `cycle`'s graph. A current frame without
    /// nodes (every point filtered out, as when a lone robot's points all lie beyond the arena
    /// box) gets none without running the model: an empty frame is an answer, not a failure.
    pub fn probabilities(&self, cycle: &Cycle) -> Result<Vec<f32>, gnn::GnnError> {
        let g = &cycle.graph;
        if g.current_nodes == 0 {
            return Ok(Vec::new());
        }
        let x = Tensor::from_slice(&g.x, (g.nodes(), g.num_features), &Device::Cpu)
            .map_err(|e| gnn::GnnError::Tensor(e.to_string()))?;
        let logits = self.model.forward(&x, Pass::Eval)?;
        let logits = logits.to_vec1::<f32>().map_err(|e| gnn::GnnError::Tensor(e.to_string()))?;
        Ok(logits[..g.current_nodes].iter().map(|z| 1.0 / (1.0 + (-z).exp())).collect())
    }

    /// The decision threshold.
    pub fn threshold(&self) -> f64 {
        self.model.decision_threshold()
    }
}

/// Adds a cycle's predictions to the online score against the labeller's ground truth.
/// Only the voxels this server answers for count (all of them without regions).
pub fn score(confusion: &mut Confusion, cycle: &Cycle, probabilities: &[f32], threshold: f64) {
    for (i, (y, p)) in cycle.graph.y.iter().zip(probabilities).enumerate() {
        if cycle.owns_node(i) {
            confusion.add(*y != 0, f64::from(*p) > threshold);
        }
    }
}

/// The frames a cycle fused, as the wire names them.
pub(crate) fn source_frames(cycle: &Cycle) -> Vec<v1::SourceFrame> {
    cycle
        .sources
        .iter()
        .map(|s| v1::SourceFrame { robot_id: s.robot_id, seq: s.seq, source_timestamp_ns: s.source_timestamp_ns })
        .collect()
}

/// Where a cycle's time went, measured from its newest frame.
pub(crate) fn latency_breakdown(cycle: &Cycle, timing: &FrameTiming) -> v1::LatencyBreakdown {
    let newest = cycle.sources.iter().max_by_key(|s| s.server_timestamp_ns);
    v1::LatencyBreakdown {
        sensor_timestamp_ns: newest.map_or(0, |s| s.server_timestamp_ns),
        sensor_robot_id: newest.map_or(0, |s| s.robot_id),
        received_ns: newest.map_or(0, |s| s.received_ns),
        sync_wait_ns: cycle.sync_wait_ns.max(0) as u64,
        preprocessing_ns: timing.preprocessing_ns.max(0) as u64,
        inference_ns: timing.inference_ns.max(0) as u64,
        published_ns: timing.published_ns,
    }
}

/// Timings of a cycle, ns (absolute ones in the server clock).
pub struct FrameTiming {
    /// Transform, filters, labels, graph.
    pub preprocessing_ns: i64,
    /// The model.
    pub inference_ns: i64,
    /// When the frame is published.
    pub published_ns: i64,
}

/// The `OccupancyFrame` of a cycle: every current-frame voxel with its probability, its
/// labeller class (ground truth from the layout, for evaluation) and the robots whose points
/// fell in it (`robots` in slot order, as the graph's per-robot counts). With regions, only
/// the voxels whose centres lie in this server's owned regions.
pub fn frame_message(
    cycle: &Cycle,
    probabilities: &[f32],
    robots: &[u32],
    voxel_m: f64,
    model: &OccupancyModel,
    timing: &FrameTiming,
) -> v1::OccupancyFrame {
    let g = &cycle.graph;
    let voxels = (0..g.current_nodes)
        .filter(|i| cycle.owns_node(*i))
        .map(|i| {
            let [ix, iy, iz] = g.voxel[i];
            let seen = g.robot_slots.get(i).copied().unwrap_or(0);
            let robot_ids =
                robots.iter().enumerate().filter(|(slot, _)| seen >> slot & 1 == 1).map(|(_, r)| *r).collect();
            v1::OccupiedVoxel { ix, iy, iz, probability: probabilities[i], class_id: u32::from(g.class[i]), robot_ids }
        })
        .collect();
    v1::OccupancyFrame {
        header: Some(wire::header(0, cycle.index, timing.published_ns)),
        fusion_cycle: cycle.index,
        voxel_size_m: voxel_m as f32,
        voxels,
        sources: source_frames(cycle),
        single_robot: cycle.single_robot,
        latency: Some(latency_breakdown(cycle, timing)),
        model: model.name.clone(),
        decision_threshold: model.threshold() as f32,
        regions: cycle.regions.clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_model_loads_and_bad_settings_name_the_field() {
        let t = |window| GraphConfig { window, ..GraphConfig::default() };
        let shipped = ModelConfig::default().load(&t(1), 2).unwrap().unwrap();
        assert!(shipped.name().contains("shipped") && shipped.name().contains("complex-gatv2"), "{}", shipped.name());
        assert!(ModelConfig { enabled: false, ..Default::default() }.load(&t(1), 2).unwrap().is_none());
        let err = |c: ModelConfig, window: usize| c.load(&t(window), 2).unwrap_err().to_string();
        let e = err(ModelConfig { file: "/nonexistent/m.safetensors".into(), ..Default::default() }, 1);
        assert!(e.starts_with("model.file") && e.contains("/nonexistent/m.safetensors"), "{e}");
        let e = err(ModelConfig::default(), 3);
        assert!(e.starts_with("model.window") && e.contains("set graph.window = 1"), "{e}");
        let e = err(ModelConfig { arch: Some("resnet".into()), window: Some(1), ..Default::default() }, 1);
        assert!(e.starts_with("model.arch") && e.contains("resnet"), "{e}");
        let e = err(ModelConfig { arch: Some("ecc".into()), ..Default::default() }, 1);
        assert!(e.starts_with("model.arch") && e.contains("together"), "{e}");
        // settings that contradict the file name what the file is
        let e = err(ModelConfig { arch: Some("ecc".into()), window: Some(1), ..Default::default() }, 1);
        assert!(e.starts_with("model.file") && e.contains("the file is complex-gatv2"), "{e}");
        let e = err(ModelConfig { residual: Some(false), ..Default::default() }, 1);
        assert!(e.starts_with("model.residual"), "{e}");
        let named = ModelConfig { arch: Some("standard-gatv2".into()), window: Some(1), ..Default::default() };
        let e = err(ModelConfig { edges: Some("knn:x".into()), ..named.clone() }, 1);
        assert!(e.starts_with("model.edges") && e.contains("knn:K"), "{e}");
        let e = err(ModelConfig { edge_offsets: Some(true), ..named }, 1);
        assert!(e.starts_with("model.edge_offsets") && e.contains("knn:K"), "{e}");
        let e = err(ModelConfig { edges: Some("knn:16".into()), ..Default::default() }, 1);
        assert!(e.starts_with("model.arch") && e.contains("with the edges"), "{e}");
        let e = err(ModelConfig { threshold: Some(1.5), ..Default::default() }, 1);
        assert!(e.starts_with("model.threshold"), "{e}");
        // settings that agree load
        let agree = ModelConfig {
            arch: Some("complex-gatv2".into()),
            window: Some(1),
            residual: Some(true),
            ..Default::default()
        };
        assert!(agree.load(&t(1), 2).unwrap().is_some());
        // a fleet of four with the two-robot model: refused at once, saying what to change
        let e = ModelConfig::default().load(&t(1), 4).unwrap_err().to_string();
        assert!(e.starts_with("model.file") && e.contains("graph.features = \"fleet\""), "{e}");
        let fleet = GraphConfig { features: FeatureSet::Fleet, ..t(1) };
        let e = ModelConfig { file: "/tmp/none".into(), ..Default::default() }.load(&fleet, 2).unwrap_err();
        assert!(e.to_string().starts_with("model.file"), "{e}");
        // the shipped model for fleet features runs for any number of robots
        for robots in [1, 2, 10] {
            let m = ModelConfig::default().load(&fleet, robots).unwrap().unwrap();
            assert!(m.name().contains("shipped"), "{}", m.name());
        }
        let fleet_file = std::env::temp_dir().join(format!("cpml-fleet-{}.safetensors", std::process::id()));
        std::fs::write(&fleet_file, SHIPPED_FLEET_MODEL).unwrap();
        let e =
            ModelConfig { file: fleet_file.display().to_string(), ..Default::default() }.load(&t(1), 2).unwrap_err();
        assert!(e.to_string().contains("set graph.features = \"fleet\""), "{e}");
        std::fs::remove_file(&fleet_file).unwrap();
        // a truncated file
        let path = std::env::temp_dir().join(format!("cpml-truncated-{}.safetensors", std::process::id()));
        std::fs::write(&path, &SHIPPED_MODEL[..SHIPPED_MODEL.len() / 2]).unwrap();
        let e = err(ModelConfig { file: path.display().to_string(), ..Default::default() }, 1);
        assert!(e.starts_with("model.file"), "{e}");
        std::fs::remove_file(&path).unwrap();
    }
}
