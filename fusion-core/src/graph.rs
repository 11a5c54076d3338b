//! Collaborative voxel graphs (SPEC §5.5).
//!
//! A frame's points (all robots, global frame, labelled) fall into δ = 0.1 m voxels; every
//! occupied voxel is a node. Node features, in order:
//!
//! | index | feature |
//! | --- | --- |
//! | 0–2 | voxel centroid normalised to the frame's bounding box of centroids, [0, 1] (0.5 on a flat axis) |
//! | 3–5 | voxel centroid, global frame (mean of its points) |
//! | 6–8 | centroid minus the frame centroid (mean of the node centroids) |
//! | 9–11 | centroid minus the arena origin (x_min, y_min, 0) |
//! | 12 | distance to the frame centroid |
//! | 13 … 13+R−1 | point count per robot (R robots; robot order = sorted ids) |
//! | 13+R | collaboration score min(c)/Σc over all R robots, 0 when Σc ≤ 1 |
//! | 14+R | temporal offset (windows > 1 only): 0 current frame, −1, −2, … older |
//!
//! With R = 2 that is the thesis's 16 features (T1) / 17 (T3, T5): [`FeatureSet::PerRobot`].
//! A model trained on them takes exactly two robots. [`FeatureSet::Fleet`] replaces features
//! 13 … 13+R by three that mean the same for any fleet, so one model serves any N:
//!
//! | index | fleet feature |
//! | --- | --- |
//! | 13 | points in the voxel, all robots |
//! | 14 | robots whose points fell in the voxel (k) |
//! | 15 | balance k·min(c)/Σc over those k robots, 0 when k < 2 (1: every robot saw it equally) |
//! | 16 | temporal offset (windows > 1 only) |
//!
//! Labels are the majority
//! of the points' binary labels (ties → occupied); the class is the most common non-zero class
//! of an occupied voxel. Edges are the complete directed graph without self-loops, held
//! implicitly ([`Graph::edge_index`] materialises them). More than `max_nodes` nodes are cut
//! deterministically: current frame first, then by point count, then by voxel index.

use std::collections::{BTreeMap, HashMap, VecDeque};

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::labels::Class;

/// Which node features a graph carries (see the module documentation).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FeatureSet {
    /// SPEC §5.5: a point count per robot and the collaboration score (14 + R features).
    #[default]
    PerRobot,
    /// Robot-count-free: total count, robots that saw the voxel, their balance (16 features).
    Fleet,
}

impl std::str::FromStr for FeatureSet {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "per-robot" => Ok(FeatureSet::PerRobot),
            "fleet" => Ok(FeatureSet::Fleet),
            other => Err(format!("{other:?}: expected per-robot or fleet")),
        }
    }
}

impl FeatureSet {
    /// The features a shipped model serves `robots` robots with: SPEC §5.5's (the thesis's)
    /// for two, the robot-count-free ones for any other number.
    pub fn shipped_for(robots: usize) -> FeatureSet {
        if robots == 2 {
            FeatureSet::PerRobot
        } else {
            FeatureSet::Fleet
        }
    }

    /// The name model files record for these features on graphs of `robots` robots: a model
    /// runs only on graphs whose name equals the one it was trained on.
    pub fn model_name(self, robots: usize) -> String {
        match (self, robots) {
            (FeatureSet::PerRobot, 2) => "spec-5.5-two-robot".to_owned(),
            (FeatureSet::PerRobot, r) => format!("spec-5.5-{r}-robot"),
            (FeatureSet::Fleet, _) => "fleet-1".to_owned(),
        }
    }

    /// Features per node for `robots` robots, without the temporal offset.
    fn per_frame(self, robots: usize) -> usize {
        match self {
            FeatureSet::PerRobot => 14 + robots,
            FeatureSet::Fleet => 16,
        }
    }
}

/// Graph settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GraphConfig {
    /// Voxel edge length, m (δ = 0.1).
    pub voxel_m: f64,
    /// Node cap per graph (500).
    pub max_nodes: usize,
    /// Frames per graph: 1 (T1), 3 (T3) or 5 (T5).
    pub window: usize,
    /// Arena origin subtracted for features 9–11 (x_min, y_min); unset: the layout's (the
    /// server fills it in), or the thesis arena's (−11.1, −4.42) for a bare builder.
    pub origin_xy_m: Option<[f64; 2]>,
    /// The node features: `per-robot` (SPEC §5.5, the thesis's with two robots) or `fleet`.
    pub features: FeatureSet,
}

impl Default for GraphConfig {
    fn default() -> Self {
        GraphConfig { voxel_m: 0.1, max_nodes: 500, window: 1, origin_xy_m: None, features: FeatureSet::PerRobot }
    }
}

/// A labelled point of one frame, ready for voxelisation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LabelledPoint {
    /// Global position.
    pub global: Point3<f32>,
    /// Index of its robot among the session's robots (0-based, sorted by id).
    pub robot_slot: usize,
    /// Its class.
    pub class: Class,
}

/// One graph: node features, labels and voxels. Serialisable for datasets.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Graph {
    /// Features per node.
    pub num_features: usize,
    /// Node features, row-major `nodes × num_features`.
    pub x: Vec<f32>,
    /// Binary occupancy label per node.
    pub y: Vec<u8>,
    /// Class id per node (0–4).
    pub class: Vec<u8>,
    /// Voxel index per node.
    pub voxel: Vec<[i32; 3]>,
    /// Frame offset per node (0 current, −1, …).
    pub frame_offset: Vec<i8>,
    /// Nodes of the current frame (they come first; loss and metrics use only these).
    pub current_nodes: usize,
    /// Per node, the robots (bit = robot slot, sorted ids) whose points fell in it, whatever
    /// the feature set. Built live; not stored in datasets.
    #[serde(skip)]
    pub robot_slots: Vec<u64>,
}

impl Graph {
    /// Number of nodes.
    pub fn nodes(&self) -> usize {
        self.y.len()
    }

    /// Number of directed edges of the complete graph, |V|(|V|−1).
    pub fn edges(&self) -> usize {
        self.nodes() * self.nodes().saturating_sub(1)
    }

    /// Node `i`'s features.
    pub fn features(&self, i: usize) -> &[f32] {
        &self.x[i * self.num_features..(i + 1) * self.num_features]
    }

    /// The complete directed edge list (source, target), without self-loops.
    pub fn edge_index(&self) -> Vec<[u32; 2]> {
        let n = self.nodes() as u32;
        let mut e = Vec::with_capacity(self.edges());
        for s in 0..n {
            for t in 0..n {
                if s != t {
                    e.push([s, t]);
                }
            }
        }
        e
    }
}

/// A voxel of one frame with its per-robot counts and label.
#[derive(Debug, Clone, PartialEq)]
struct Node {
    voxel: [i32; 3],
    centroid: Vector3<f64>,
    counts: Vec<u32>,
    occupied: bool,
    class: Class,
    /// Features 0–12 and per-robot counts / collaboration (everything but the offset).
    features: Vec<f32>,
}

/// Builds graphs frame by frame, keeping the previous `window − 1` frames' nodes.
#[derive(Debug, Clone)]
pub struct GraphBuilder {
    config: GraphConfig,
    robots: usize,
    history: VecDeque<Vec<Node>>,
}

impl GraphBuilder {
    /// A builder for sessions of `robots` robots.
    pub fn new(config: GraphConfig, robots: usize) -> Self {
        GraphBuilder { config, robots: robots.max(1), history: VecDeque::new() }
    }

    /// Features per node for this configuration.
    pub fn num_features(&self) -> usize {
        self.config.features.per_frame(self.robots) + usize::from(self.config.window > 1)
    }

    /// The features' names, in order.
    pub fn feature_names(&self) -> Vec<String> {
        let mut n: Vec<String> = [
            "x_norm",
            "y_norm",
            "z_norm",
            "x",
            "y",
            "z",
            "dx_frame",
            "dy_frame",
            "dz_frame",
            "x_arena",
            "y_arena",
            "z_arena",
            "dist_frame",
        ]
        .iter()
        .map(|s| (*s).to_owned())
        .collect();
        match self.config.features {
            FeatureSet::PerRobot => {
                n.extend((1..=self.robots).map(|r| format!("count_robot{r}")));
                n.push("collaboration".into());
            }
            FeatureSet::Fleet => n.extend(["count_total", "robots_seen", "balance"].map(String::from)),
        }
        if self.config.window > 1 {
            n.push("temporal_offset".into());
        }
        n
    }

    /// Whether a full window of frames is available (the first w − 1 frames are trimmed).
    pub fn window_full(&self) -> bool {
        self.history.len() + 1 >= self.config.window
    }

    /// Adds the next frame and returns its graph (including the previous frames of the window).
    pub fn push_frame(&mut self, points: &[LabelledPoint]) -> Graph {
        let nodes = self.frame_nodes(points);
        let graph = self.assemble(&nodes);
        self.history.push_front(nodes);
        self.history.truncate(self.config.window.saturating_sub(1));
        graph
    }

    /// Forgets previous frames (a new session).
    pub fn reset(&mut self) {
        self.history.clear();
    }

    fn frame_nodes(&self, points: &[LabelledPoint]) -> Vec<Node> {
        struct Acc {
            sum: Vector3<f64>,
            n: u32,
            counts: Vec<u32>,
            occupied_votes: u32,
            classes: [u32; 5],
        }
        let inv = 1.0 / self.config.voxel_m;
        let mut voxels: HashMap<[i32; 3], Acc> = HashMap::with_capacity(points.len());
        for p in points {
            let g = p.global.cast::<f64>();
            let key = [(g.x * inv).floor() as i32, (g.y * inv).floor() as i32, (g.z * inv).floor() as i32];
            let acc = voxels.entry(key).or_insert_with(|| Acc {
                sum: Vector3::zeros(),
                n: 0,
                counts: vec![0; self.robots],
                occupied_votes: 0,
                classes: [0; 5],
            });
            acc.sum += g.coords;
            acc.n += 1;
            if let Some(c) = acc.counts.get_mut(p.robot_slot) {
                *c += 1;
            }
            acc.classes[p.class as usize] += 1;
            acc.occupied_votes += u32::from(p.class != Class::Unknown);
        }
        let mut nodes: Vec<Node> = voxels
            .into_iter()
            .map(|(voxel, a)| {
                let occupied = 2 * a.occupied_votes >= a.n; // ties → occupied
                let class = if occupied {
                    // most common non-zero class; ties → lower id
                    (1..5)
                        .max_by_key(|&c| (a.classes[c], std::cmp::Reverse(c)))
                        .map_or(Class::Unknown, |c| Class::ALL[c])
                } else {
                    Class::Unknown
                };
                Node {
                    voxel,
                    centroid: a.sum / f64::from(a.n),
                    counts: a.counts,
                    occupied,
                    class,
                    features: Vec::new(),
                }
            })
            .collect();
        nodes.sort_by_key(|n| n.voxel);
        self.fill_features(&mut nodes);
        nodes
    }

    fn fill_features(&self, nodes: &mut [Node]) {
        if nodes.is_empty() {
            return;
        }
        let mut lo = Vector3::repeat(f64::INFINITY);
        let mut hi = Vector3::repeat(f64::NEG_INFINITY);
        let mut mean = Vector3::zeros();
        for n in nodes.iter() {
            lo = lo.inf(&n.centroid);
            hi = hi.sup(&n.centroid);
            mean += n.centroid;
        }
        mean /= nodes.len() as f64;
        let [ox, oy] = self.config.origin_xy_m.unwrap_or([-11.1, -4.42]);
        let origin = Vector3::new(ox, oy, 0.0);
        for n in nodes.iter_mut() {
            let c = n.centroid;
            let mut f = Vec::with_capacity(self.num_features());
            for k in 0..3 {
                let span = hi[k] - lo[k];
                f.push(if span > 1e-9 { ((c[k] - lo[k]) / span) as f32 } else { 0.5 });
            }
            f.extend(c.iter().map(|v| *v as f32));
            f.extend((c - mean).iter().map(|v| *v as f32));
            f.extend((c - origin).iter().map(|v| *v as f32));
            f.push((c - mean).norm() as f32);
            let total: u32 = n.counts.iter().sum();
            match self.config.features {
                FeatureSet::PerRobot => {
                    f.extend(n.counts.iter().map(|v| *v as f32));
                    let min = n.counts.iter().copied().min().unwrap_or(0);
                    f.push(if total > 1 { min as f32 / total as f32 } else { 0.0 });
                }
                FeatureSet::Fleet => {
                    let seen: Vec<u32> = n.counts.iter().copied().filter(|c| *c > 0).collect();
                    let k = seen.len();
                    let min = seen.iter().copied().min().unwrap_or(0);
                    f.push(total as f32);
                    f.push(k as f32);
                    f.push(if k >= 2 { (k as u32 * min) as f32 / total as f32 } else { 0.0 });
                }
            }
            n.features = f;
        }
    }

    fn assemble(&self, current: &[Node]) -> Graph {
        let temporal = self.config.window > 1;
        let frames = std::iter::once(current).chain(self.history.iter().map(Vec::as_slice));
        let mut chosen: Vec<(i8, &Node)> = Vec::new();
        for (offset, nodes) in frames.enumerate() {
            let room = self.config.max_nodes.saturating_sub(chosen.len());
            if room == 0 {
                break;
            }
            let mut frame: Vec<&Node> = nodes.iter().collect();
            if frame.len() > room {
                frame.sort_by(|a, b| {
                    let (ca, cb): (u32, u32) = (a.counts.iter().sum(), b.counts.iter().sum());
                    cb.cmp(&ca).then(a.voxel.cmp(&b.voxel))
                });
                frame.truncate(room);
                frame.sort_by_key(|n| n.voxel);
            }
            chosen.extend(frame.into_iter().map(|n| (-(offset as i8), n)));
        }
        let current_nodes = chosen.iter().filter(|(o, _)| *o == 0).count();
        let num_features = self.num_features();
        let mut x = Vec::with_capacity(chosen.len() * num_features);
        for (offset, n) in &chosen {
            x.extend_from_slice(&n.features);
            if temporal {
                x.push(f32::from(*offset));
            }
        }
        Graph {
            num_features,
            x,
            y: chosen.iter().map(|(_, n)| u8::from(n.occupied)).collect(),
            class: chosen.iter().map(|(_, n)| n.class as u8).collect(),
            voxel: chosen.iter().map(|(_, n)| n.voxel).collect(),
            frame_offset: chosen.iter().map(|(o, _)| *o).collect(),
            current_nodes,
            robot_slots: chosen
                .iter()
                .map(|(_, n)| {
                    n.counts.iter().enumerate().filter(|(_, c)| **c > 0).fold(0, |m, (s, _)| m | 1u64 << s.min(63))
                })
                .collect(),
        }
    }
}

/// Class shares of a graph's current-frame nodes, for reports.
pub fn class_counts(graph: &Graph) -> BTreeMap<u8, usize> {
    let mut m = BTreeMap::new();
    for c in &graph.class[..graph.current_nodes] {
        *m.entry(*c).or_insert(0) += 1;
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lp(x: f32, y: f32, z: f32, slot: usize, class: Class) -> LabelledPoint {
        LabelledPoint { global: Point3::new(x, y, z), robot_slot: slot, class }
    }

    #[test]
    fn features_of_a_two_voxel_frame_by_hand() {
        let mut b = GraphBuilder::new(GraphConfig::default(), 2);
        let pts = [
            lp(0.01, 0.01, 0.01, 0, Class::Workstation),
            lp(0.03, 0.05, 0.01, 1, Class::Workstation),
            lp(1.05, 0.05, 0.05, 0, Class::Unknown),
        ];
        let g = b.push_frame(&pts);
        assert_eq!((g.nodes(), g.edges(), g.num_features), (2, 2, 16));
        assert_eq!(g.voxel, vec![[0, 0, 0], [10, 0, 0]]);
        let f0 = g.features(0);
        // centroid (0.02, 0.03, 0.01); frame centroid (0.535, 0.04, 0.03)
        let expect = [
            0.0, 0.0, 0.0, // normalised: it is the low corner on every axis
            0.02, 0.03, 0.01, // centroid
            -0.515, -0.01, -0.02, // minus frame centroid
            11.12, 4.45, 0.01, // minus arena origin
        ];
        for (k, e) in expect.iter().enumerate() {
            assert!((f0[k] - e).abs() < 1e-5, "feature {k}: {} vs {e}", f0[k]);
        }
        assert!((f0[12] - (0.515f32.powi(2) + 0.01f32.powi(2) + 0.02f32.powi(2)).sqrt()).abs() < 1e-5);
        assert_eq!(&f0[13..16], &[1.0, 1.0, 0.5], "counts and collaboration score");
        let f1 = g.features(1);
        assert_eq!(&f1[0..3], &[1.0, 1.0, 1.0]);
        assert_eq!(&f1[13..16], &[1.0, 0.0, 0.0], "one robot, one point: score 0");
        assert_eq!(g.y, vec![1, 0]);
        assert_eq!(g.class, vec![Class::Workstation as u8, 0]);
        assert_eq!(g.edge_index(), vec![[0, 1], [1, 0]]);
    }

    #[test]
    fn majority_vote_ties_are_occupied() {
        let mut b = GraphBuilder::new(GraphConfig::default(), 2);
        let g = b.push_frame(&[lp(0.01, 0.01, 0.5, 0, Class::Boundary), lp(0.02, 0.02, 0.5, 1, Class::Unknown)]);
        assert_eq!((g.y[0], g.class[0]), (1, Class::Boundary as u8));
        let g = b.push_frame(&[
            lp(0.01, 0.01, 0.5, 0, Class::Boundary),
            lp(0.02, 0.02, 0.5, 1, Class::Unknown),
            lp(0.03, 0.03, 0.5, 1, Class::Unknown),
        ]);
        assert_eq!((g.y[0], g.class[0]), (0, 0));
    }

    #[test]
    fn temporal_window_carries_offsets_and_current_nodes_first() {
        let mut b = GraphBuilder::new(GraphConfig { window: 3, ..Default::default() }, 2);
        assert!(!b.window_full());
        b.push_frame(&[lp(0.0, 0.0, 0.5, 0, Class::Unknown)]);
        b.push_frame(&[lp(1.0, 0.0, 0.5, 0, Class::Unknown)]);
        assert!(b.window_full());
        let g = b.push_frame(&[lp(2.0, 0.0, 0.5, 1, Class::Robot), lp(2.5, 0.0, 0.5, 1, Class::Robot)]);
        assert_eq!(g.num_features, 17);
        assert_eq!(g.frame_offset, vec![0, 0, -1, -2]);
        assert_eq!(g.current_nodes, 2);
        assert_eq!(g.features(2)[16], -1.0);
        assert_eq!(g.features(3)[3], 0.0, "the oldest frame's voxel at x = 0");
    }

    #[test]
    fn node_cap_keeps_the_densest_voxels_deterministically() {
        let mut b = GraphBuilder::new(GraphConfig { max_nodes: 3, ..Default::default() }, 2);
        let mut pts = Vec::new();
        for (i, n) in [1usize, 4, 2, 3, 1].iter().enumerate() {
            for _ in 0..*n {
                pts.push(lp(i as f32 + 0.05, 0.05, 0.05, 0, Class::Unknown));
            }
        }
        let g = b.push_frame(&pts);
        assert_eq!(g.voxel.iter().map(|v| v[0]).collect::<Vec<_>>(), vec![10, 20, 30]);
    }

    #[test]
    fn more_robots_generalise_counts() {
        let mut b = GraphBuilder::new(GraphConfig::default(), 3);
        let g = b.push_frame(&[
            lp(0.0, 0.0, 0.5, 0, Class::Unknown),
            lp(0.0, 0.0, 0.5, 1, Class::Unknown),
            lp(0.0, 0.0, 0.5, 2, Class::Unknown),
            lp(0.0, 0.0, 0.5, 2, Class::Unknown),
        ]);
        assert_eq!(g.num_features, 17);
        assert_eq!(&g.features(0)[13..17], &[1.0, 1.0, 2.0, 0.25]);
        let empty = b.push_frame(&[]);
        assert_eq!((empty.nodes(), empty.edges()), (0, 0));
    }

    #[test]
    fn fleet_features_do_not_depend_on_the_fleet_size() {
        let voxel = |slots: &[usize]| -> Vec<LabelledPoint> {
            slots.iter().map(|&s| lp(0.05, 0.05, 0.5, s, Class::Unknown)).collect()
        };
        let fleet = GraphConfig { features: FeatureSet::Fleet, ..Default::default() };
        for robots in [1, 2, 4, 10] {
            let mut b = GraphBuilder::new(fleet, robots);
            assert_eq!(b.num_features(), 16);
            assert_eq!(b.feature_names().len(), 16);
            let g = b.push_frame(&voxel(&[0, 0, 0]));
            assert_eq!(&g.features(0)[13..16], &[3.0, 1.0, 0.0], "one robot: no balance");
        }
        let mut b = GraphBuilder::new(fleet, 10);
        let g = b.push_frame(&voxel(&[0, 3, 3, 7, 7, 7]));
        assert_eq!(&g.features(0)[13..16], &[6.0, 3.0, 0.5], "3 robots, min 1 of 6: 3·1/6");
        assert_eq!(g.robot_slots, vec![1 | 1 << 3 | 1 << 7], "which robots saw it, for any feature set");
        // two robots: the balance is twice the thesis's collaboration score
        let mut thesis = GraphBuilder::new(GraphConfig::default(), 2);
        let mut two = GraphBuilder::new(fleet, 2);
        let pts = voxel(&[0, 1, 1]);
        assert_eq!(2.0 * thesis.push_frame(&pts).features(0)[15], two.push_frame(&pts).features(0)[15]);
        assert_eq!(FeatureSet::PerRobot.model_name(2), "spec-5.5-two-robot");
        assert_eq!(FeatureSet::Fleet.model_name(7), FeatureSet::Fleet.model_name(2));
    }
}
