//! Graphs of a dataset split in memory, in the form training and evaluation use, and their
//! batching into one node-stacked tensor.

use std::path::Path;
use std::sync::Arc;

use candle_core::{Device, Tensor};
use dataset::builder::{read_manifest, read_session, Manifest};
use dataset::protocol::Split;

use crate::TrainError;

/// Which node features the model sees.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FeatureView {
    /// All SPEC §5.5 features.
    Full,
    /// The single-robot ablation: the per-robot point counts are merged into the first count
    /// (their sum), the other counts and the collaboration score are zeroed — the features a
    /// server would have without knowing which robot saw what.
    SingleRobot,
}

/// One graph: features of all nodes, labels and geometry of its current-frame nodes.
#[derive(Debug, Clone)]
pub struct Sample {
    /// Row-major `nodes × features`.
    pub x: Vec<f32>,
    /// Nodes (all frames of the window).
    pub nodes: usize,
    /// Current-frame nodes (the first ones); labels and metrics are about these.
    pub current: usize,
    /// Binary label per current node.
    pub y: Vec<bool>,
    /// Ground-truth class id per current node (`fusion_core::labels::Class`).
    pub class: Vec<u8>,
    /// Voxel centre per current node, m.
    pub centre_m: Vec<[f32; 3]>,
    /// Total point count per current node (the threshold baseline's input).
    pub points: Vec<f32>,
    /// The session's layout, every generated one as `generated` (metrics are also kept per
    /// layout: a split can mix layouts a model trained on with ones it never saw).
    pub layout: Arc<str>,
    /// Robots in the session (metrics are also kept per fleet size).
    pub robots: usize,
}

/// The layout a session's metrics are filed under: its name, or `generated` for every
/// generated layout.
pub fn layout_group(layout: &str) -> &str {
    if cpml_world::generate::generated_seed(layout).is_some() {
        "generated"
    } else {
        layout
    }
}

/// A split loaded into memory.
#[derive(Debug, Clone)]
pub struct SplitData {
    /// The dataset's manifest.
    pub manifest: Manifest,
    /// The graphs, in session then cycle order.
    pub samples: Vec<Sample>,
    /// The name of their node features (what a model trained on them records).
    pub features: String,
}

impl SplitData {
    /// Current-frame nodes in all.
    pub fn current_nodes(&self) -> usize {
        self.samples.iter().map(|s| s.current).sum()
    }
}

/// Where a manifest's features hold the point counts and what the robots share.
struct CountFeatures {
    /// Per-robot counts (`count_robot*`), or the one total (`count_total`, fleet features).
    counts: Vec<usize>,
    /// The collaboration score or the fleet balance.
    collab: usize,
    /// Robots that saw the voxel (fleet features).
    seen: Option<usize>,
}

fn count_features(manifest: &Manifest) -> Result<CountFeatures, TrainError> {
    let names = &manifest.feature_names;
    let counts: Vec<usize> = names
        .iter()
        .enumerate()
        .filter(|(_, n)| n.starts_with("count_robot") || *n == "count_total")
        .map(|(i, _)| i)
        .collect();
    let collab = names.iter().position(|n| n == "collaboration" || n == "balance");
    match collab {
        Some(collab) if !counts.is_empty() => {
            Ok(CountFeatures { counts, collab, seen: names.iter().position(|n| n == "robots_seen") })
        }
        _ => Err(TrainError::Data(format!(
            "the dataset's features {names:?} lack count_robot* / count_total or collaboration / balance"
        ))),
    }
}

/// Loads the graphs of `split` from the dataset in `dir`, seen through `view`.
pub fn load_split(dir: &Path, split: Split, view: FeatureView) -> Result<SplitData, TrainError> {
    let manifest = read_manifest(dir)?;
    let CountFeatures { counts, collab, seen } = count_features(&manifest)?;
    // per-robot features name their robot count (one count each); fleet features do not
    let features = manifest.graph.features.model_name(counts.len());
    let f = manifest.num_features;
    let voxel_m = manifest.graph.voxel_m as f32;
    let mut samples = Vec::new();
    for session in manifest.sessions.iter().filter(|s| s.split == split) {
        let graphs = read_session(dir, session)?;
        let layout: Arc<str> = layout_group(&session.layout).into();
        if graphs.num_features != f {
            return Err(TrainError::Data(format!(
                "{}: {} features, the manifest says {f}",
                session.file, graphs.num_features
            )));
        }
        for g in graphs.graphs {
            let labelled = [g.class.len(), g.voxel.len()].into_iter().all(|n| n >= g.current_nodes);
            if g.x.len() != g.nodes() * f || g.current_nodes > g.nodes() || g.current_nodes == 0 || !labelled {
                return Err(TrainError::Data(format!("{}: a graph with inconsistent sizes", session.file)));
            }
            let nodes = g.nodes();
            let mut x = g.x;
            let points: Vec<f32> = (0..g.current_nodes).map(|i| counts.iter().map(|c| x[i * f + c]).sum()).collect();
            if view == FeatureView::SingleRobot {
                for row in x.chunks_exact_mut(f) {
                    let total: f32 = counts.iter().map(|c| row[*c]).sum();
                    row[counts[0]] = total;
                    for c in &counts[1..] {
                        row[*c] = 0.0;
                    }
                    row[collab] = 0.0;
                    if let Some(s) = seen {
                        row[s] = row[s].min(1.0);
                    }
                }
            }
            let centre_m =
                g.voxel[..g.current_nodes].iter().map(|v| [0, 1, 2].map(|a| (v[a] as f32 + 0.5) * voxel_m)).collect();
            samples.push(Sample {
                nodes,
                current: g.current_nodes,
                y: g.y[..g.current_nodes].iter().map(|y| *y != 0).collect(),
                class: g.class[..g.current_nodes].to_vec(),
                centre_m,
                points,
                x,
                layout: layout.clone(),
                robots: session.robots,
            });
        }
    }
    if samples.is_empty() {
        return Err(TrainError::Data(format!("{}: no graphs in the {split:?} split", dir.display())));
    }
    Ok(SplitData { manifest, samples, features })
}

/// Graphs stacked along the node axis, with the positions of their current-frame nodes.
pub struct Batch {
    /// `[Σ nodes, F]`.
    pub x: Tensor,
    /// Graph g is nodes `offsets[g]..offsets[g + 1]`.
    pub offsets: Vec<usize>,
    /// Row of each current-frame node in `x`.
    pub current: Tensor,
    /// Their labels (0 / 1).
    pub y: Tensor,
}

impl Batch {
    /// Stacks `samples` (`features` wide).
    pub fn of(samples: &[&Sample], features: usize, device: &Device) -> candle_core::Result<Batch> {
        let total: usize = samples.iter().map(|s| s.nodes).sum();
        let mut x = Vec::with_capacity(total * features);
        let (mut offsets, mut current, mut y) = (vec![0], Vec::new(), Vec::new());
        for s in samples {
            let base = *offsets.last().unwrap_or(&0);
            x.extend_from_slice(&s.x);
            current.extend((base..base + s.current).map(|i| i as u32));
            y.extend(s.y.iter().map(|v| f32::from(u8::from(*v))));
            offsets.push(base + s.nodes);
        }
        let n_current = current.len();
        Ok(Batch {
            x: Tensor::from_vec(x, (total, features), device)?,
            offsets,
            current: Tensor::from_vec(current, n_current, device)?,
            y: Tensor::from_vec(y, n_current, device)?,
        })
    }
}
