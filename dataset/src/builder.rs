//! Builds a graph dataset from a protocol through the same core the live server runs.
//!
//! Output directory:
//! - `manifest.json`: [`Manifest`] — format version, window, feature names, per-session and
//!   per-split statistics, the clocks used, generation time;
//! - `protocol.toml`: the protocol that was built (the split is this file);
//! - `graphs/<session id>.bin`: postcard of [`SessionGraphs`] (graphs in cycle order; the
//!   first `window − 1` cycles of every session are trimmed).

use std::collections::BTreeMap;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use cpml_sim::{ClockModel, Session, SessionSpec};
use cpml_stats::quantile;
use cpml_world::Layout;
use fusion_core::graph::{FeatureSet, Graph, GraphBuilder, GraphConfig};
use fusion_core::server::ServerConfig;

use crate::protocol::{Protocol, Split};
use crate::replay::{replay, ReplayConfig, BASE_NS};

/// Version of the on-disk format; readers refuse others. 1: graphs in bincode 1 (unmaintained,
/// RUSTSEC-2025-0141, which covers bincode 2 as well); 2: graphs in postcard.
pub const FORMAT_VERSION: u32 = 2;

/// One session's graphs on disk.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionGraphs {
    /// [`FORMAT_VERSION`].
    pub format_version: u32,
    /// Session id.
    pub session_id: String,
    /// Its split.
    pub split: Split,
    /// Frames per graph.
    pub window: usize,
    /// Features per node.
    pub num_features: usize,
    /// The graphs.
    pub graphs: Vec<Graph>,
}

/// Statistics of a set of graphs.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct GraphStats {
    /// Graphs.
    pub graphs: usize,
    /// Current-frame nodes in all.
    pub nodes: usize,
    /// Occupied current-frame nodes.
    pub occupied: usize,
    /// Current-frame nodes per class id 0..4.
    pub class_nodes: [usize; 5],
    /// Current-frame nodes per graph: 5th, 50th, 95th percentile and maximum.
    pub nodes_p5_p50_p95_max: [usize; 4],
    /// Graphs that hit the node cap.
    pub capped: usize,
    /// Current-frame nodes with points from every robot (collaboration score > 0): what the
    /// collaborative features can tell apart from single-robot voxels.
    #[serde(default)]
    pub shared: usize,
    /// Occupied ones among `shared`.
    #[serde(default)]
    pub shared_occupied: usize,
}

impl GraphStats {
    fn of<'a>(graphs: impl IntoIterator<Item = &'a Graph>, max_nodes: usize, robots: usize) -> GraphStats {
        let mut s = GraphStats::default();
        let mut sizes = Vec::new();
        for g in graphs {
            sizes.push(g.current_nodes);
            s.graphs += 1;
            s.nodes += g.current_nodes;
            s.occupied += g.y[..g.current_nodes].iter().filter(|y| **y == 1).count();
            for c in &g.class[..g.current_nodes] {
                s.class_nodes[usize::from(*c).min(4)] += 1;
            }
            for i in 0..g.current_nodes {
                let seen_by = g.robot_slots.get(i).map_or(0, |m| m.count_ones() as usize);
                if robots > 1 && seen_by == robots {
                    s.shared += 1;
                    s.shared_occupied += usize::from(g.y[i] == 1);
                }
            }
            s.capped += usize::from(g.nodes() >= max_nodes);
        }
        s.nodes_p5_p50_p95_max = size_percentiles(sizes);
        s
    }

    /// Adds `o`'s counts; size percentiles are set by the caller from the pooled sizes.
    fn add_counts(&mut self, o: &GraphStats) {
        self.graphs += o.graphs;
        self.nodes += o.nodes;
        self.occupied += o.occupied;
        for k in 0..5 {
            self.class_nodes[k] += o.class_nodes[k];
        }
        self.capped += o.capped;
        self.shared += o.shared;
        self.shared_occupied += o.shared_occupied;
    }

    /// Share of occupied current-frame nodes.
    pub fn occupied_share(&self) -> f64 {
        self.occupied as f64 / self.nodes.max(1) as f64
    }

    /// Share of current-frame nodes seen by every robot.
    pub fn shared_share(&self) -> f64 {
        self.shared as f64 / self.nodes.max(1) as f64
    }

    /// Occupied share among the nodes seen by every robot, and among the others.
    pub fn occupied_share_shared_and_single(&self) -> (f64, f64) {
        let single = self.nodes.saturating_sub(self.shared);
        (
            self.shared_occupied as f64 / self.shared.max(1) as f64,
            self.occupied.saturating_sub(self.shared_occupied) as f64 / single.max(1) as f64,
        )
    }
}

fn size_percentiles(mut sizes: Vec<usize>) -> [usize; 4] {
    sizes.sort_unstable();
    let at = |q| quantile(&sizes, q).unwrap_or(0);
    [at(0.05), at(0.5), at(0.95), at(1.0)]
}

/// One session's entry in the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionManifest {
    /// Id.
    pub id: String,
    /// Layout.
    pub layout: String,
    /// Scenario.
    pub scenario: String,
    /// Seed.
    pub seed: u64,
    /// Split.
    pub split: Split,
    /// Seconds simulated.
    pub seconds: f64,
    /// File under the dataset directory.
    pub file: String,
    /// Each robot's clock: (offset ns, drift ppm).
    pub clocks: BTreeMap<u32, (i64, f64)>,
    /// Fusion cycles, before window trimming.
    pub cycles: u64,
    /// Cycles fused from a single robot.
    pub single_robot_cycles: u64,
    /// Graph statistics.
    pub stats: GraphStats,
    /// Robots in the session (datasets from before fleets: two).
    #[serde(default = "two_robots")]
    pub robots: usize,
}

fn two_robots() -> usize {
    2
}

/// The dataset's manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// [`FORMAT_VERSION`].
    pub format_version: u32,
    /// Protocol name.
    pub protocol: String,
    /// Frames per graph.
    pub window: usize,
    /// Features per node.
    pub num_features: usize,
    /// Feature names in order.
    pub feature_names: Vec<String>,
    /// Graph settings used.
    pub graph: GraphConfig,
    /// Sessions.
    pub sessions: Vec<SessionManifest>,
    /// Statistics per split.
    pub splits: BTreeMap<Split, GraphStats>,
    /// N_unoccupied / N_occupied over the training split's current-frame nodes (SPEC §6.2).
    pub pos_weight: f64,
    /// Wall-clock seconds the build took.
    pub build_seconds: f64,
}

/// Why a dataset could not be built or read.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A file operation failed.
    #[error("{path}: {source}")]
    Io {
        /// Path.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// Encoding or decoding a file failed.
    #[error("{path}: {message}")]
    Format {
        /// Path.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// A session could not be set up or replayed.
    #[error("session {id}: {message}")]
    Session {
        /// Session id.
        id: String,
        /// What went wrong.
        message: String,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io { path: path.to_owned(), source }
}

/// How to build.
#[derive(Debug, Clone)]
pub struct BuildOptions {
    /// The protocol.
    pub protocol: Protocol,
    /// Frames per graph (1, 3, 5).
    pub window: usize,
    /// Seconds per session, overriding the protocol.
    pub seconds: Option<f64>,
    /// Output directory (created).
    pub out: PathBuf,
    /// Node features.
    pub features: FeatureSet,
    /// Robots in every session, overriding the protocol's.
    pub robots: Option<usize>,
}

/// Progress reports for the caller's progress bar.
#[derive(Debug, Clone)]
pub enum Progress {
    /// A session starts: (index, total, id).
    Session(usize, usize, String),
    /// Cycles done within the current session.
    Cycles(u64),
}

/// Builds the dataset; `progress` sees every session and cycle count.
pub fn build(options: &BuildOptions, mut progress: impl FnMut(Progress)) -> Result<Manifest, DatasetError> {
    let started = Instant::now();
    let graphs_dir = options.out.join("graphs");
    std::fs::create_dir_all(&graphs_dir).map_err(io(&graphs_dir))?;
    let protocol_path = options.out.join("protocol.toml");
    let text = toml::to_string_pretty(&options.protocol)
        .map_err(|e| DatasetError::Format { path: protocol_path.clone(), message: e.to_string() })?;
    std::fs::write(&protocol_path, text).map_err(io(&protocol_path))?;
    let graph_config = GraphConfig { window: options.window, features: options.features, ..GraphConfig::default() };
    let mut sessions = Vec::new();
    let mut splits: BTreeMap<Split, GraphStats> = BTreeMap::new();
    let mut split_sizes: BTreeMap<Split, Vec<usize>> = BTreeMap::new();
    let mut num_features = 0;
    let total = options.protocol.sessions.len();
    for (i, entry) in options.protocol.sessions.iter().enumerate() {
        progress(Progress::Session(i, total, entry.id.clone()));
        let fail = |message: String| DatasetError::Session { id: entry.id.clone(), message };
        let layout = Layout::load(&entry.layout).map_err(|e| fail(e.to_string()))?;
        let robots = options.robots.or(entry.robots).unwrap_or(2);
        if options.features == FeatureSet::PerRobot && robots != 2 {
            // SPEC §5.5's per-robot counts make a graph's width depend on its robots
            return Err(fail(format!("{robots} robots with per-robot features: build fleets with --features fleet")));
        }
        let spec = SessionSpec { robots, ..SessionSpec::new(layout.clone(), entry.scenario, entry.seed) };
        let session = Session::new(spec).map_err(|e| fail(e.to_string()))?;
        // clock errors drawn per session within SPEC's ranges, recorded in the manifest
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(entry.seed ^ 0xc10c);
        let clocks: BTreeMap<u32, ClockModel> = session
            .robot_ids()
            .map(|id| {
                (
                    id,
                    ClockModel {
                        offset_ns: rng.random_range(-300_000_000..300_000_000),
                        drift_ppm: rng.random_range(-50.0..50.0),
                        epoch_ns: BASE_NS,
                        ..ClockModel::default()
                    },
                )
            })
            .collect();
        let seconds = options.seconds.or(entry.seconds).unwrap_or(options.protocol.seconds);
        let replay_config =
            ReplayConfig { seconds, clocks: clocks.clone(), seed: entry.seed, ..ReplayConfig::default() };
        let mut server_config = ServerConfig::new(layout, session.robot_ids().collect());
        server_config.graph = graph_config;
        let mut graphs = Vec::new();
        let (mut cycles, mut single) = (0u64, 0u64);
        let outcome = replay(&session, server_config, &replay_config, |cycle| {
            cycles += 1;
            single += u64::from(cycle.single_robot);
            if cycles as usize >= options.window {
                graphs.push(cycle.graph);
            }
            if cycles % 100 == 0 {
                progress(Progress::Cycles(cycles));
            }
        })
        .map_err(|e| fail(e.to_string()))?;
        num_features = outcome.server.num_features();
        let stats = GraphStats::of(&graphs, graph_config.max_nodes, session.robot_ids().count());
        splits.entry(entry.split).or_default().add_counts(&stats);
        split_sizes.entry(entry.split).or_default().extend(graphs.iter().map(|g| g.current_nodes));
        let file = format!("graphs/{}.bin", entry.id);
        let path = options.out.join(&file);
        let data = SessionGraphs {
            format_version: FORMAT_VERSION,
            session_id: entry.id.clone(),
            split: entry.split,
            window: options.window,
            num_features,
            graphs,
        };
        let w = BufWriter::new(std::fs::File::create(&path).map_err(io(&path))?);
        let mut w = postcard::to_io(&data, w)
            .map_err(|e| DatasetError::Format { path: path.clone(), message: e.to_string() })?;
        w.flush().map_err(io(&path))?;
        sessions.push(SessionManifest {
            id: entry.id.clone(),
            layout: entry.layout.clone(),
            scenario: entry.scenario.to_string(),
            seed: entry.seed,
            split: entry.split,
            seconds,
            file,
            clocks: clocks.iter().map(|(id, c)| (*id, (c.offset_ns, c.drift_ppm))).collect(),
            cycles,
            single_robot_cycles: single,
            stats,
            robots,
        });
    }
    for (split, sizes) in split_sizes {
        if let Some(s) = splits.get_mut(&split) {
            s.nodes_p5_p50_p95_max = size_percentiles(sizes);
        }
    }
    let train = splits.get(&Split::Train).cloned().unwrap_or_default();
    let manifest = Manifest {
        format_version: FORMAT_VERSION,
        protocol: options.protocol.name.clone(),
        window: options.window,
        num_features,
        feature_names: GraphBuilder::new(graph_config, 2).feature_names(),
        graph: graph_config,
        sessions,
        splits,
        pos_weight: (train.nodes - train.occupied) as f64 / train.occupied.max(1) as f64,
        build_seconds: started.elapsed().as_secs_f64(),
    };
    let path = options.out.join("manifest.json");
    let text = serde_json::to_string_pretty(&manifest)
        .map_err(|e| DatasetError::Format { path: path.clone(), message: e.to_string() })?;
    std::fs::write(&path, text).map_err(io(&path))?;
    Ok(manifest)
}

/// Reads a dataset's manifest.
pub fn read_manifest(dir: &Path) -> Result<Manifest, DatasetError> {
    let path = dir.join("manifest.json");
    let text = std::fs::read_to_string(&path).map_err(io(&path))?;
    let m: Manifest =
        serde_json::from_str(&text).map_err(|e| DatasetError::Format { path: path.clone(), message: e.to_string() })?;
    if m.format_version != FORMAT_VERSION {
        return Err(DatasetError::Format {
            path,
            message: format!(
                "format version {} (this build reads {FORMAT_VERSION}); rebuild the dataset with `cpml dataset build`",
                m.format_version
            ),
        });
    }
    Ok(m)
}

/// Reads one session's graphs.
pub fn read_session(dir: &Path, session: &SessionManifest) -> Result<SessionGraphs, DatasetError> {
    let path = dir.join(&session.file);
    let bytes = std::fs::read(&path).map_err(io(&path))?;
    let g: SessionGraphs = postcard::from_bytes(&bytes).map_err(|e| DatasetError::Format {
        path: path.clone(),
        message: format!("{e}; rebuild the dataset with `cpml dataset build`"),
    })?;
    if g.format_version != FORMAT_VERSION {
        return Err(DatasetError::Format { path, message: format!("format version {}", g.format_version) });
    }
    Ok(g)
}
