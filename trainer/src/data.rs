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

/// How many sources besides itself every node of `samples` gets on `edges`: what a
/// neighbourhood model costs and sees on this data (a radius's count follows the voxels'
/// density). `None` for complete graphs or no nodes.
pub fn neighbourhood_sizes(samples: &[Sample], edges: gnn::Edges) -> Option<NeighbourhoodSizes> {
    let cap = edges.max_sources()?;
    let mut sizes: Vec<usize> = Vec::new();
    for s in samples.iter().filter(|s| s.nodes > 0) {
        let width = s.x.len() / s.nodes;
        let column = gnn::neighbourhood::CENTROID_COLUMN;
        let centroids: Vec<[f32; 3]> =
            s.x.chunks_exact(width).map(|r| [r[column], r[column + 1], r[column + 2]]).collect();
        let graph = edges.neighbours(&centroids, &[0, s.nodes])?;
        sizes.extend((0..s.nodes).map(|i| graph.of(i).len() - 1));
    }
    if sizes.is_empty() {
        return None;
    }
    sizes.sort_unstable();
    let share = |count: usize| count as f64 / sizes.len() as f64;
    let q = |p: f64| cpml_stats::quantile(&sizes, p).unwrap_or(0);
    Some(NeighbourhoodSizes {
        mean: share(sizes.iter().sum()),
        p50: q(0.5),
        p99: q(0.99),
        at_cap: share(sizes.iter().filter(|&&n| n == cap).count()),
        cap,
        alone: share(sizes.iter().take_while(|&&n| n == 0).count()),
    })
}

/// Sources per node (itself not counted) over a split's graphs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NeighbourhoodSizes {
    /// Mean.
    pub mean: f64,
    /// Median.
    pub p50: usize,
    /// 99th percentile.
    pub p99: usize,
    /// Share of nodes that reach the cap (k, or the radius's most).
    pub at_cap: f64,
    /// The cap.
    pub cap: usize,
    /// Share of nodes with no source but themselves (nobody within a radius).
    pub alone: f64,
}

impl std::fmt::Display for NeighbourhoodSizes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "sources per node mean {:.1}, p50 {}, p99 {}; {:.1} % of nodes at the cap of {}, {:.1} % with none",
            self.mean,
            self.p50,
            self.p99,
            100.0 * self.at_cap,
            self.cap,
            100.0 * self.alone
        )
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

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(xs: &[f32]) -> Sample {
        // 16 features, the centroid's x in column 3
        let x = xs.iter().flat_map(|&c| (0..16).map(move |f| if f == 3 { c } else { 0.0 })).collect();
        let n = xs.len();
        Sample {
            x,
            nodes: n,
            current: n,
            y: vec![false; n],
            class: vec![0; n],
            centre_m: vec![[0.0; 3]; n],
            points: vec![0.0; n],
            layout: "layout1".into(),
            robots: 2,
        }
    }

    #[test]
    fn neighbourhood_sizes_count_sources_and_the_cap() {
        // on a line: 0, 0.2, 0.4, 3 and a graph of its own at 0
        let samples = [sample(&[0.0, 0.2, 0.4, 3.0]), sample(&[0.0])];
        let radius = "radius:0.3:1".parse().unwrap();
        let sizes = neighbourhood_sizes(&samples, radius).unwrap();
        // sources: 1, 1 (capped from 2), 1, 0, 0
        assert_eq!((sizes.mean, sizes.p50, sizes.p99, sizes.cap), (0.6, 1, 1, 1));
        assert_eq!((sizes.at_cap, sizes.alone), (0.6, 0.4));
        let knn = neighbourhood_sizes(&samples, gnn::Edges::Knn(2)).unwrap();
        assert_eq!((knn.mean, knn.at_cap, knn.alone), (1.6, 0.8, 0.2), "a graph of one node has no sources");
        assert!(neighbourhood_sizes(&samples, gnn::Edges::Complete).is_none());
        assert!(neighbourhood_sizes(&[], gnn::Edges::Knn(2)).is_none());
        assert!(sizes.to_string().contains("60.0 % of nodes at the cap of 1, 40.0 % with none"), "{sizes}");
    }
}
