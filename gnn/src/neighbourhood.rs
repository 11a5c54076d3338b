//! Neighbourhood graphs: each node attends to its k nearest nodes, or to the nodes within a
//! radius (and itself), instead of to every node of its graph, so a layer costs O(N·k) instead
//! of O(N²).
//!
//! - [`Edges`]: the graph construction a model was trained with (`complete`, the thesis's,
//!   `knn:K` or `radius:R[:K]`), recorded in its file.
//! - [`Neighbours`]: the sources of every target node in CSR form, built from the nodes'
//!   centroids (SPEC §5.5 features 3–5, metres in the global frame) within each graph of a
//!   batch, so the same graphs serve complete and neighbourhood models.
//! - [`neighbour_gatv2`]: GATv2 attention over those sources as one fused candle op with its
//!   own backward (the complete-graph kernel's arithmetic and dropout mask, gathered per
//!   target); [`neighbour_gatv2_composed`] is the op-by-op reference it is tested against.

use std::any::Any;
use std::sync::{Arc, Mutex};

use candle_core::{Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::attention::CompleteGatv2;
use crate::kernels::{axpy, dot, simd_run, Fused3, FusedOp, Real, Simd};

/// Which nodes a node's messages come from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(into = "String", try_from = "String")]
pub enum Edges {
    /// Every node of its graph (the thesis's complete graph, with self-loops).
    #[default]
    Complete,
    /// Its `k` nearest nodes by centroid distance, and itself.
    Knn(u16),
    /// The nodes whose centroid lies within `radius_mm` of its own (boundary included), at
    /// most `max` of them, nearest first, and itself. The cap bounds a node's cost where
    /// voxels crowd (a workstation can put a hundred within half a metre); PyG's
    /// `radius_graph(max_num_neighbors)` keeps an arbitrary subset instead.
    Radius {
        /// Radius, millimetres (whole, so a spec compares and hashes exactly).
        radius_mm: u32,
        /// Most neighbours kept besides itself.
        max: u16,
    },
}

/// Largest k a neighbourhood takes (nearest or within a radius).
pub const MAX_K: u16 = 256;
/// Largest radius, millimetres: beyond a hall's size every graph is complete.
pub const MAX_RADIUS_MM: u32 = 50_000;
/// Neighbours a radius keeps when `radius:R` does not say (PyG's `max_num_neighbors`).
pub const DEFAULT_RADIUS_MAX: u16 = 32;

impl Edges {
    /// Most sources a node gets besides itself (`None`: the complete graph, no bound).
    pub fn max_sources(self) -> Option<usize> {
        match self {
            Edges::Complete => None,
            Edges::Knn(k) | Edges::Radius { max: k, .. } => Some(usize::from(k)),
        }
    }

    /// The neighbourhoods of a batch's graphs (graph g = nodes `offsets[g]..offsets[g+1]`)
    /// from the nodes' centroids; `None` for complete graphs.
    pub fn neighbours(self, centroids: &[[f32; 3]], offsets: &[usize]) -> Option<Neighbours> {
        match self {
            Edges::Complete => None,
            Edges::Knn(k) => Some(Neighbours::knn(centroids, offsets, usize::from(k))),
            Edges::Radius { radius_mm, max } => {
                Some(Neighbours::radius(centroids, offsets, radius_mm as f32 / 1000.0, usize::from(max)))
            }
        }
    }
}

impl std::fmt::Display for Edges {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Edges::Complete => f.write_str("complete"),
            Edges::Knn(k) => write!(f, "knn:{k}"),
            // the cap is always written, so a file keeps its meaning if the default changes
            Edges::Radius { radius_mm, max } => write!(f, "radius:{}:{max}", f64::from(*radius_mm) / 1000.0),
        }
    }
}

impl std::str::FromStr for Edges {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let bad = || {
            format!(
                "{s:?}: expected complete, knn:K or radius:R[:K] (1 ≤ K ≤ {MAX_K}; R in metres, \
                 0 < R ≤ {}, whole millimetres)",
                MAX_RADIUS_MM / 1000
            )
        };
        let k = |k: &str| k.parse::<u16>().ok().filter(|k| (1..=MAX_K).contains(k)).ok_or_else(bad);
        match s.split_once(':') {
            None if s == "complete" => Ok(Edges::Complete),
            Some(("knn", n)) => Ok(Edges::Knn(k(n)?)),
            Some(("radius", rest)) => {
                let (r, max) = match rest.split_once(':') {
                    Some((r, n)) => (r, k(n)?),
                    None => (rest, DEFAULT_RADIUS_MAX),
                };
                let r_m: f64 = r.parse().map_err(|_| bad())?;
                let radius_mm = (r_m * 1000.0).round();
                // whole millimetres, so the text and the stored value say the same
                if !(radius_mm >= 1.0 && radius_mm <= f64::from(MAX_RADIUS_MM))
                    || (r_m * 1000.0 - radius_mm).abs() > 1e-6
                {
                    return Err(bad());
                }
                Ok(Edges::Radius { radius_mm: radius_mm as u32, max })
            }
            _ => Err(bad()),
        }
    }
}

impl From<Edges> for String {
    fn from(e: Edges) -> String {
        e.to_string()
    }
}

impl TryFrom<String> for Edges {
    type Error = String;
    fn try_from(s: String) -> std::result::Result<Self, String> {
        s.parse()
    }
}

/// Column of the first centroid coordinate among the node features (SPEC §5.5: 3–5).
pub const CENTROID_COLUMN: usize = 3;

/// The sources of every target node, CSR: target i reads `sources[starts[i]..starts[i + 1]]`
/// (node indices of the batch, its own graph only, itself included).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Neighbours {
    starts: Vec<usize>,
    sources: Vec<u32>,
}

impl Neighbours {
    /// Each node's `k` nearest nodes of its graph (graph g = nodes `offsets[g]..offsets[g+1]`)
    /// by Euclidean distance between `centroids`, plus itself; ties go to the lower index, so
    /// the result depends on the graphs alone. A graph of at most k + 1 nodes is complete.
    pub fn knn(centroids: &[[f32; 3]], offsets: &[usize], k: usize) -> Neighbours {
        Self::nearest(centroids, offsets, k, None)
    }

    /// Each node's nodes of its graph within `radius_m` (boundary included), at most `max`
    /// of them, nearest first with ties to the lower index, plus itself.
    pub fn radius(centroids: &[[f32; 3]], offsets: &[usize], radius_m: f32, max: usize) -> Neighbours {
        Self::nearest(centroids, offsets, max, Some((radius_m * radius_m).to_bits()))
    }

    /// The `k` nearest candidates, of those whose squared distance's bits are at most
    /// `limit_bits` when given (a radius).
    fn nearest(centroids: &[[f32; 3]], offsets: &[usize], k: usize, limit_bits: Option<u32>) -> Neighbours {
        let n = centroids.len();
        // coordinates apart, so a row of distances is one vectorised loop
        let axis = |a: usize| centroids.iter().map(|c| c[a]).collect::<Vec<f32>>();
        let (xs, ys, zs) = (axis(0), axis(1), axis(2));
        let simd = Simd::detect();
        let row = |keys: &mut Vec<u64>, lo: usize, hi: usize, i: usize| {
            simd_run!(simd, {
                let (x, y, z) = (xs[i], ys[i], zs[i]);
                // a candidate's key is its squared distance's bits over its index: a
                // non-negative f32 orders as its bits, so integer order is nearest first with
                // ties to the lower index (the result depends on the graphs alone), and NaN
                // (rejected upstream) sorts after every number
                keys.clear();
                keys.extend(xs[lo..hi].iter().zip(&ys[lo..hi]).zip(&zs[lo..hi]).enumerate().map(
                    |(off, ((a, b), c))| {
                        let d = (a - x) * (a - x) + (b - y) * (b - y) + (c - z) * (c - z);
                        u64::from(d.to_bits()) << 32 | (lo + off) as u64
                    },
                ));
                keys.swap_remove(i - lo);
                if let Some(limit) = limit_bits {
                    keys.retain(|&key| (key >> 32) as u32 <= limit);
                }
                // selecting the k smallest, then sorting those, is linear in the graph; a
                // sorted insertion per candidate was 3.6-4x slower at 100-500 nodes
                let m = k.min(keys.len());
                if m > 0 && keys.len() > m {
                    keys.select_nth_unstable(m - 1);
                }
                keys[..m].sort_unstable();
                std::iter::once(i as u32).chain(keys[..m].iter().map(|&key| key as u32)).collect::<Vec<u32>>()
            })
        };
        let rows: Vec<Vec<u32>> = offsets
            .windows(2)
            .flat_map(|w| {
                let (lo, hi) = (w[0], w[1].min(n));
                (lo..hi).into_par_iter().map_init(Vec::new, move |keys, i| row(keys, lo, hi, i)).collect::<Vec<_>>()
            })
            .collect();
        let mut starts = Vec::with_capacity(n + 1);
        starts.push(0);
        let mut sources = Vec::with_capacity(rows.iter().map(Vec::len).sum());
        for r in rows {
            sources.extend(r);
            starts.push(sources.len());
        }
        Neighbours { starts, sources }
    }

    /// Target nodes.
    pub fn nodes(&self) -> usize {
        self.starts.len() - 1
    }

    /// Directed edges (self-loops included).
    pub fn edges(&self) -> usize {
        self.sources.len()
    }

    /// Sources of target `i`.
    pub fn of(&self, i: usize) -> &[u32] {
        &self.sources[self.starts[i]..self.starts[i + 1]]
    }

    /// The same edges reversed: node j lists, in increasing order, the targets that read it
    /// (a backward gathers a source's gradient from them instead of scattering to it).
    pub fn transpose(&self) -> Neighbours {
        let n = self.nodes();
        let mut starts = vec![0usize; n + 1];
        for &j in &self.sources {
            starts[j as usize + 1] += 1;
        }
        for i in 0..n {
            starts[i + 1] += starts[i];
        }
        let mut next = starts.clone();
        let mut sources = vec![0u32; self.sources.len()];
        for i in 0..n {
            for &j in self.of(i) {
                sources[next[j as usize]] = i as u32;
                next[j as usize] += 1;
            }
        }
        Neighbours { starts, sources }
    }
}

/// The graphs of a batch as a convolution sees them.
#[derive(Debug, Clone, Copy)]
pub enum Graphs<'a> {
    /// Complete graphs: graph g is nodes `offsets[g]..offsets[g + 1]`.
    Complete(&'a [usize]),
    /// Neighbourhoods within the graphs.
    Neighbours(&'a Arc<Neighbours>),
    /// Neighbourhoods, with the nodes' positions `[N, 3]` (metres) whose differences are the
    /// edge attributes.
    NeighboursWithOffsets(&'a Arc<Neighbours>, &'a Tensor),
}

/// The attention of every edge and head, `[edge, H]` in the CSR edge order: the softmax
/// `alpha` and the dropout factors `keep` (all 1 without dropout).
struct Attention<T> {
    alpha: Vec<T>,
    keep: Vec<T>,
}

/// Per-thread scratch of one target row.
struct Buffers<T> {
    /// LeakyReLU of one source's score terms `[H·C]`.
    lrelu: Vec<T>,
    /// Per head: the running maximum, then the softmax total.
    per_head: Vec<T>,
}

impl<T: Real> Buffers<T> {
    fn new() -> Self {
        Buffers { lrelu: Vec::new(), per_head: Vec::new() }
    }
}

/// The fused op: settings and the neighbourhoods, and the attention of the forward pass when
/// an input tracks gradients, so the backward reads it instead of computing it again (the
/// type-erased `Attention<T>`: the op serves f32 and f64).
struct NeighbourOp {
    settings: CompleteGatv2,
    graph: Arc<Neighbours>,
    keep_for_backward: bool,
    kept: Mutex<Option<Box<dyn Any + Send>>>,
}

#[derive(Clone, Copy)]
struct Dims {
    n: usize,
    h: usize,
    c: usize,
    /// The second input holds a source term `q` after the target term (edge attributes).
    edge: bool,
}

fn dims(shapes: [&Shape; 3], graph: &Neighbours) -> Result<Dims> {
    let (n, h, c) = shapes[0].dims3()?;
    let edge = shapes[1].dims() == [2, n, h, c];
    if !(edge || shapes[1].dims() == [n, h, c]) || shapes[2].dims() != [h, c] {
        candle_core::bail!(
            "neighbour-gatv2: shapes xl {:?}, xr {:?}, att {:?}; expected [N,H,C], [N,H,C] or [2,N,H,C], [H,C]",
            shapes[0],
            shapes[1],
            shapes[2]
        );
    }
    // sources lie within the nodes [`Neighbours::knn`] was given: the node count suffices
    if graph.nodes() != n {
        candle_core::bail!("neighbour-gatv2: {n} nodes but neighbourhoods for {}", graph.nodes());
    }
    Ok(Dims { n, h, c, edge })
}

/// `slices` cut into consecutive pieces of `width ×` each target's source count.
fn per_target<'a, T>(mut slices: &'a mut [T], graph: &Neighbours, width: usize) -> Vec<&'a mut [T]> {
    (0..graph.nodes())
        .map(|i| {
            let (row, rest) = std::mem::take(&mut slices).split_at_mut(graph.of(i).len() * width);
            slices = rest;
            row
        })
        .collect()
}

impl NeighbourOp {
    /// Attention of target `i` over its sources, all heads at once (a source's `[H·C]` row is
    /// contiguous): `alpha` and `keep` `[source, H]`.
    #[inline(always)]
    fn attention<T: Real>(
        &self,
        x: [&[T]; 3],
        d: Dims,
        i: usize,
        alpha: &mut [T],
        keep: &mut [T],
        buf: &mut Buffers<T>,
    ) {
        let (hc, c) = (d.h * d.c, d.c);
        let (xl, xr, att) = (x[0], x[1], x[2]);
        let slope = T::of(self.settings.negative_slope);
        let xr_i = &xr[i * hc..][..hc];
        let q = d.edge.then(|| &xr[d.n * hc..]);
        let Buffers { lrelu, per_head, .. } = buf;
        lrelu.resize(hc, T::ZERO);
        for ((a, k), &j) in alpha.chunks_exact_mut(d.h).zip(keep.chunks_exact_mut(d.h)).zip(self.graph.of(i)) {
            let xl_j = &xl[j as usize * hc..][..hc];
            // element-wise, then lane-split dots: a running sum here would stay scalar
            match q {
                Some(q) => {
                    for (((l, v), e), r) in lrelu.iter_mut().zip(xl_j).zip(&q[j as usize * hc..][..hc]).zip(xr_i) {
                        let z = *v + *e + *r;
                        *l = z.fast_max(slope * z);
                    }
                }
                None => {
                    for ((l, v), r) in lrelu.iter_mut().zip(xl_j).zip(xr_i) {
                        let z = *v + *r;
                        *l = z.fast_max(slope * z);
                    }
                }
            }
            for h in 0..d.h {
                a[h] = dot(&att[h * c..][..c], &lrelu[h * c..][..c]);
                k[h] = T::of(self.settings.keep_scale(d.h, i, j as usize, h));
            }
        }
        // softmax over the sources, per head (stride H)
        per_head.clear();
        per_head.extend_from_slice(&alpha[..d.h]);
        for a in alpha.chunks_exact(d.h) {
            per_head.iter_mut().zip(a).for_each(|(m, v)| *m = m.fast_max(*v));
        }
        for a in alpha.chunks_exact_mut(d.h) {
            a.iter_mut().zip(per_head.iter()).for_each(|(v, m)| *v = (*v - *m).exp());
        }
        per_head.iter_mut().for_each(|t| *t = T::ZERO);
        for a in alpha.chunks_exact(d.h) {
            per_head.iter_mut().zip(a).for_each(|(t, v)| *t += *v);
        }
        per_head.iter_mut().for_each(|t| *t = T::of(1.0) / *t);
        for a in alpha.chunks_exact_mut(d.h) {
            a.iter_mut().zip(per_head.iter()).for_each(|(v, inv)| *v *= *inv);
        }
    }

    /// Output row of target `i` from its attention.
    #[inline(always)]
    fn aggregate<T: Real>(&self, xl: &[T], d: Dims, i: usize, alpha: &[T], keep: &[T], row: &mut [T]) {
        let (hc, c) = (d.h * d.c, d.c);
        for ((a, k), &j) in alpha.chunks_exact(d.h).zip(keep.chunks_exact(d.h)).zip(self.graph.of(i)) {
            let xl_j = &xl[j as usize * hc..][..hc];
            for h in 0..d.h {
                axpy(&mut row[h * c..][..c], a[h] * k[h], &xl_j[h * c..][..c]);
            }
        }
    }

    fn forward_rows<T: Real>(&self, x: [&[T]; 3], d: Dims) -> Vec<T> {
        let hc = d.h * d.c;
        let mut out = vec![T::ZERO; d.n * hc];
        let simd = Simd::detect();
        // the whole graph's attention in one allocation (a few hundred KB at 500 nodes), kept
        // only when a backward will read it
        let edges = self.graph.edges() * d.h;
        let mut attention = Attention { alpha: vec![T::ZERO; edges], keep: vec![T::ZERO; edges] };
        let (alpha, keep) =
            (per_target(&mut attention.alpha, &self.graph, d.h), per_target(&mut attention.keep, &self.graph, d.h));
        out.par_chunks_mut(hc).zip(alpha).zip(keep).enumerate().for_each_init(
            Buffers::new,
            |buf, (i, ((row, alpha), keep))| {
                simd_run!(simd, {
                    self.attention(x, d, i, alpha, keep, buf);
                    self.aggregate(x[0], d, i, alpha, keep, row);
                })
            },
        );
        if self.keep_for_backward {
            *self.kept() = Some(Box::new(attention));
        }
        out
    }

    fn kept(&self) -> std::sync::MutexGuard<'_, Option<Box<dyn Any + Send>>> {
        self.kept.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Gradients of xl, xr (and q after it), att from the output gradient `g`: targets in
    /// one chunk per thread, each with its own [`Part`].
    fn backward_rows<T: Real>(&self, x: [&[T]; 3], d: Dims, g: &[T]) -> Result<[Vec<T>; 3]> {
        let chunk = d.n.div_ceil(rayon::current_num_threads().max(1)).max(1);
        let simd = Simd::detect();
        let kept = self.kept();
        // candle runs a backward only for a forward that had an input tracking gradients,
        // and that forward kept its attention
        let Some(kept) = kept.as_ref().and_then(|k| k.downcast_ref::<Attention<T>>()) else {
            candle_core::bail!("neighbour-gatv2: a backward without its forward's attention");
        };
        let mut parts: Vec<Part<T>> = (0..d.n.div_ceil(chunk))
            .into_par_iter()
            .map(|p| {
                simd_run!(simd, {
                    let targets = p * chunk..((p + 1) * chunk).min(d.n);
                    let mut part = Part::new(d, targets.clone());
                    for i in targets {
                        let (at, edges) = (self.graph.starts[i] * d.h, self.graph.of(i).len() * d.h);
                        let attention = [&kept.alpha[at..][..edges], &kept.keep[at..][..edges]];
                        self.row_gradient(x, d, g, i, attention, &mut part);
                    }
                    part
                })
            })
            .collect();
        // the parts summed into the first; their d xr rows are consecutive, in target order
        let one = T::of(1.0);
        let rest = parts.split_off(1);
        let Part { mut dxl, mut dxr, mut datt, mut dsource, .. } = parts.pop().expect("at least one part");
        for other in rest {
            axpy(&mut dxl, one, &other.dxl);
            dxr.extend(other.dxr);
            axpy(&mut datt, one, &other.datt);
            axpy(&mut dsource, one, &other.dsource);
        }
        if d.edge {
            axpy(&mut dxl, one, &dsource);
            dxr.extend(dsource);
        }
        Ok([dxl, dxr, datt])
    }

    /// Adds target `i`'s share of the gradients to `part`, from its attention `[alpha, keep]`.
    #[inline(always)]
    fn row_gradient<T: Real>(
        &self,
        x: [&[T]; 3],
        d: Dims,
        g: &[T],
        i: usize,
        attention: [&[T]; 2],
        part: &mut Part<T>,
    ) {
        let (hc, c) = (d.h * d.c, d.c);
        let (xl, xr, att) = (x[0], x[1], x[2]);
        let [alpha, keep] = attention;
        let sources = self.graph.of(i);
        let g_i = &g[i * hc..][..hc];
        let Part { dxl, dxr, datt, dsource, dalpha, weighted, z, targets_start } = part;
        // out_i = Σ_e alpha_e · keep_e · xl_j: the message path, and the attention's gradient
        dalpha.resize(alpha.len(), T::ZERO);
        weighted.clear();
        weighted.resize(d.h, T::ZERO);
        for (e, &j) in sources.iter().enumerate() {
            let (xl_j, dxl_j) = (&xl[j as usize * hc..][..hc], &mut dxl[j as usize * hc..][..hc]);
            for h in 0..d.h {
                let eh = e * d.h + h;
                dalpha[eh] = dot(&g_i[h * c..][..c], &xl_j[h * c..][..c]) * keep[eh];
                weighted[h] += alpha[eh] * dalpha[eh];
                axpy(&mut dxl_j[h * c..][..c], alpha[eh] * keep[eh], &g_i[h * c..][..c]);
            }
        }
        // through the softmax to the scores, and the scores' inputs
        let slope = T::of(self.settings.negative_slope);
        let xr_i = &xr[i * hc..][..hc];
        let dxr_i = &mut dxr[(i - *targets_start) * hc..][..hc];
        let q = d.edge.then(|| &xr[d.n * hc..]);
        // without edge attributes the score path's source gradient is d xl's
        let dsrc = if d.edge { dsource } else { dxl };
        z.resize(hc, T::ZERO);
        for (e, &j) in sources.iter().enumerate() {
            let j = j as usize;
            match q {
                Some(q) => z
                    .iter_mut()
                    .zip(&xl[j * hc..][..hc])
                    .zip(&q[j * hc..][..hc])
                    .zip(xr_i)
                    .for_each(|(((z, l), q), r)| *z = *l + *q + *r),
                None => z.iter_mut().zip(&xl[j * hc..][..hc]).zip(xr_i).for_each(|((z, l), r)| *z = *l + *r),
            }
            for (h, w) in weighted.iter().enumerate() {
                let eh = e * d.h + h;
                let ds = alpha[eh] * (dalpha[eh] - *w);
                let span = h * c..(h + 1) * c;
                score_grad(
                    ds,
                    slope,
                    &z[span.clone()],
                    &att[span.clone()],
                    &mut datt[span.clone()],
                    &mut dsrc[j * hc..][span.clone()],
                    &mut dxr_i[span],
                );
            }
        }
    }
}

/// One thread's share of the backward: d xl, the d xr rows of its targets, d att, the score
/// path's gradient of the sources' terms (with edge attributes: added to d xl at the end,
/// and d q), and scratch.
struct Part<T> {
    dxl: Vec<T>,
    dxr: Vec<T>,
    datt: Vec<T>,
    dsource: Vec<T>,
    dalpha: Vec<T>,
    weighted: Vec<T>,
    z: Vec<T>,
    targets_start: usize,
}

impl<T: Real> Part<T> {
    fn new(d: Dims, targets: std::ops::Range<usize>) -> Self {
        let hc = d.h * d.c;
        Part {
            dxl: vec![T::ZERO; d.n * hc],
            dxr: vec![T::ZERO; targets.len() * hc],
            datt: vec![T::ZERO; hc],
            dsource: vec![T::ZERO; if d.edge { d.n * hc } else { 0 }],
            dalpha: Vec::new(),
            weighted: Vec::new(),
            z: Vec::new(),
            targets_start: targets.start,
        }
    }
}

/// One edge and head's score gradient `ds` through `s = Σ_c att_c · LeakyReLU(z_c)`: into
/// d att, and d z, which is both the source's and the target's. One select per channel, no
/// branch, so the loop vectorises.
#[inline(always)]
fn score_grad<T: Real>(ds: T, slope: T, z: &[T], att: &[T], datt: &mut [T], dsource: &mut [T], dtarget: &mut [T]) {
    let one = T::of(1.0);
    for ((((z, a), da), dsrc), dtgt) in z.iter().zip(att).zip(datt).zip(dsource).zip(dtarget) {
        *da += ds * z.fast_max(slope * *z);
        let dz = ds * *a * if *z > T::ZERO { one } else { slope };
        *dsrc += dz;
        *dtgt += dz;
    }
}

impl Fused3 for NeighbourOp {
    const NAME: &'static str = "neighbour-gatv2";

    fn forward<T: Real>(&self, x: [&[T]; 3], layouts: [&Layout; 3]) -> Result<(Vec<T>, Shape)> {
        let d = dims(layouts.map(|l| l.shape()), &self.graph)?;
        Ok((self.forward_rows(x, d), layouts[0].shape().clone()))
    }

    fn backward<T: Real>(&self, x: [&[T]; 3], shapes: [&Shape; 3], g: &[T]) -> Result<[Vec<T>; 3]> {
        let d = dims(shapes, &self.graph)?;
        self.backward_rows(x, d, g)
    }
}

/// GATv2 attention of every node over its sources in `graph`: `xl`, `xr` `[N,H,C]`, `att`
/// `[H,C]` → `[N,H,C]`. For target i, head h: `s_ij = Σ_c att[h,c] · LeakyReLU(xl[j,h,c] +
/// xr[i,h,c])` over its sources j, `α = softmax_j(s)`, `out[i,h,:] = Σ_j dropout(α_ij) xl[j,h,:]`
/// (PyG `GATv2Conv` on the same edges).
pub fn neighbour_gatv2(
    xl: &Tensor,
    xr: &Tensor,
    att: &Tensor,
    op: CompleteGatv2,
    graph: &Arc<Neighbours>,
) -> Result<Tensor> {
    // candle records the op for a backward only when an input tracks gradients: otherwise
    // (inference) the attention is not kept
    let keep_for_backward = xl.track_op() || xr.track_op() || att.track_op();
    let op = NeighbourOp { settings: op, graph: graph.clone(), keep_for_backward, kept: Mutex::new(None) };
    xl.contiguous()?.apply_op3(&xr.contiguous()?, &att.contiguous()?, FusedOp(op))
}

/// The same with edge attributes that are differences of a node quantity, as relative
/// offsets are (`p_j − p_i`): PyG's `lin_edge(p_j − p_i)` is `q_j − q_i` with `q = lin_edge(p)`
/// `[N,H,C]`, so the score becomes `Σ_c att · LeakyReLU(xl_j + xr_i + q_j − q_i)` with no
/// per-edge tensor; messages stay `xl_j` (PyG `GATv2Conv(edge_dim=3, fill_value=0.0)`, whose
/// self-loops get a zero offset).
pub fn neighbour_gatv2_offsets(
    xl: &Tensor,
    xr: &Tensor,
    q: &Tensor,
    att: &Tensor,
    op: CompleteGatv2,
    graph: &Arc<Neighbours>,
) -> Result<Tensor> {
    let target_and_source = Tensor::stack(&[&(xr - q)?, q], 0)?;
    neighbour_gatv2(xl, &target_and_source, att, op, graph)
}

/// The same from candle ops over a dense `[N, N, H]` score tensor with the non-edges masked
/// out: the reference the fused op is tested against (small graphs only). `edge_term`, if
/// given, is the `[N(i),N(j),H,C]` edge attributes' term added to every score input (PyG's
/// `lin_edge(e_ij)`); `mask`, if given, is the `[N,N,H]` dropout factor.
pub fn neighbour_gatv2_composed(
    xl: &Tensor,
    xr: &Tensor,
    att: &Tensor,
    negative_slope: f64,
    graph: &Neighbours,
    edge_term: Option<&Tensor>,
    mask: Option<&Tensor>,
) -> Result<Tensor> {
    let (n, h, _) = xl.dims3()?;
    let mut bias = vec![-1e30f32; n * n * h];
    for i in 0..n {
        for &j in graph.of(i) {
            for k in 0..h {
                bias[(i * n + j as usize) * h + k] = 0.0;
            }
        }
    }
    let bias = Tensor::from_vec(bias, (n, n, h), xl.device())?.to_dtype(xl.dtype())?;
    crate::attention::gatv2_composed(xl, xr, att, negative_slope, Some(&bias), edge_term, mask)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::attention::tests::mask;
    use crate::kernels::test_util::{max_abs_diff, random};
    use candle_core::{DType, Var};

    fn centroids(n: usize, seed: u64) -> Vec<[f32; 3]> {
        let v = random(&[n, 3], seed, DType::F32).to_vec2::<f32>().unwrap();
        v.into_iter().map(|r| [r[0] * 5.0, r[1] * 5.0, r[2]]).collect()
    }

    fn inputs(n: usize, h: usize, c: usize, dtype: DType) -> [Tensor; 3] {
        [random(&[n, h, c], 1, dtype), random(&[n, h, c], 2, dtype), random(&[h, c], 3, dtype)]
    }

    #[test]
    fn transpose_reverses_every_edge() {
        let graph = Neighbours::knn(&centroids(40, 9), &[0, 15, 40], 4);
        let reversed = graph.transpose();
        assert_eq!((reversed.nodes(), reversed.edges()), (graph.nodes(), graph.edges()));
        for i in 0..graph.nodes() {
            for &j in graph.of(i) {
                assert!(reversed.of(j as usize).contains(&(i as u32)), "{i} reads {j}");
            }
            assert!(reversed.of(i).windows(2).all(|w| w[0] < w[1]), "targets in increasing order");
        }
    }

    #[test]
    fn knn_takes_the_nearest_within_each_graph_and_itself() {
        // on a line: 0, 1, 2, 10 (graph one), 20, 21 (graph two)
        let c: Vec<[f32; 3]> = [0.0, 1.0, 2.0, 10.0, 20.0, 21.0].iter().map(|&x| [x, 0.0, 0.0]).collect();
        let g = Neighbours::knn(&c, &[0, 4, 6], 2);
        assert_eq!(g.of(0), [0, 1, 2]);
        assert_eq!(g.of(1), [1, 0, 2], "ties go to the lower index");
        assert_eq!(g.of(3), [3, 2, 1]);
        assert_eq!(g.of(4), [4, 5], "a small graph is complete, never another graph's nodes");
        assert_eq!((g.nodes(), g.edges()), (6, 4 * 3 + 2 * 2));
        assert_eq!(Neighbours::knn(&c, &[0, 6], 0).edges(), 6, "k = 0: self-loops only");
        // against sorting every candidate, on random centroids with repeated positions
        let mut c = centroids(60, 5);
        c[7] = c[3];
        c[8] = c[3];
        let g = Neighbours::knn(&c, &[0, 25, 60], 5);
        for i in 0..60 {
            let (lo, hi) = if i < 25 { (0, 25) } else { (25, 60) };
            let d = |j: usize| (0..3).map(|a| (c[j][a] - c[i][a]).powi(2)).sum::<f32>();
            let mut all: Vec<usize> = (lo..hi).filter(|&j| j != i).collect();
            all.sort_by(|&a, &b| d(a).total_cmp(&d(b)).then(a.cmp(&b)));
            let expected: Vec<u32> = std::iter::once(i).chain(all.into_iter().take(5)).map(|j| j as u32).collect();
            assert_eq!(g.of(i), expected, "node {i}");
        }
    }

    #[test]
    fn radius_takes_the_nearest_within_the_radius_up_to_the_cap() {
        // on a line: 0, 0.3, 0.5, 0.9 (graph one), 5 (graph two, alone)
        let c: Vec<[f32; 3]> = [0.0, 0.3, 0.5, 0.9, 5.0].iter().map(|&x| [x, 0.0, 0.0]).collect();
        let g = Neighbours::radius(&c, &[0, 4, 5], 0.5, 8);
        assert_eq!(g.of(0), [0, 1, 2], "the boundary is inside");
        assert_eq!(g.of(1), [1, 2, 0]);
        assert_eq!(g.of(3), [3, 2]);
        assert_eq!(g.of(4), [4], "a node with nobody near has itself only");
        assert_eq!(Neighbours::radius(&c, &[0, 4, 5], 0.5, 1).of(1), [1, 2], "the cap keeps the nearest");
        // against filtering and sorting every candidate, with repeated positions and a cap
        // that binds for some nodes only
        let mut c = centroids(80, 12);
        c[9] = c[2];
        c[10] = c[2];
        for (r, cap) in [(1.5f32, 2usize), (2.5, 6), (30.0, 200)] {
            let g = Neighbours::radius(&c, &[0, 30, 80], r, cap);
            let mut capped = 0;
            for i in 0..80 {
                let (lo, hi) = if i < 30 { (0, 30) } else { (30, 80) };
                let d = |j: usize| {
                    let [a, b, z] = [0, 1, 2].map(|k| c[j][k] - c[i][k]);
                    a * a + b * b + z * z
                };
                let mut near: Vec<usize> = (lo..hi).filter(|&j| j != i && d(j) <= r * r).collect();
                near.sort_by(|&a, &b| d(a).total_cmp(&d(b)).then(a.cmp(&b)));
                capped += usize::from(near.len() > cap);
                let expected: Vec<u32> =
                    std::iter::once(i).chain(near.into_iter().take(cap)).map(|j| j as u32).collect();
                assert_eq!(g.of(i), expected, "node {i}, radius {r}");
            }
            if r < 3.0 {
                assert!(capped > 0 && capped < 80, "the cap binds for some nodes: {capped}");
            }
        }
        // a radius beyond the graphs with a cap beyond their size: the kNN graph of every node
        assert_eq!(Neighbours::radius(&c, &[0, 30, 80], 100.0, 200), Neighbours::knn(&c, &[0, 30, 80], 200));
    }

    #[test]
    fn edges_parse_and_print() {
        assert_eq!("knn:16".parse::<Edges>(), Ok(Edges::Knn(16)));
        assert_eq!("complete".parse::<Edges>(), Ok(Edges::Complete));
        assert_eq!(Edges::Knn(8).to_string(), "knn:8");
        let half_metre = Edges::Radius { radius_mm: 500, max: DEFAULT_RADIUS_MAX };
        assert_eq!("radius:0.5".parse::<Edges>(), Ok(half_metre));
        assert_eq!(half_metre.to_string(), "radius:0.5:32", "the cap is written out");
        assert_eq!("radius:0.5:32".parse::<Edges>(), Ok(half_metre));
        assert_eq!("radius:1.25:64".parse::<Edges>(), Ok(Edges::Radius { radius_mm: 1250, max: 64 }));
        assert_eq!(
            Edges::Radius { radius_mm: 1, max: 1 }.to_string().parse::<Edges>(),
            Ok(Edges::Radius { radius_mm: 1, max: 1 })
        );
        for bad in [
            "knn:0",
            "knn:",
            "knn:999",
            "full",
            "radius:",
            "radius:0",
            "radius:-0.5",
            "radius:NaN",
            "radius:inf",
            "radius:0.0005",
            "radius:0.5:0",
            "radius:0.5:300",
            "radius:51",
            "radius:0.5:16:1",
        ] {
            let e = bad.parse::<Edges>().unwrap_err();
            assert!(e.contains("expected complete, knn:K or radius:R[:K]"), "{bad}: {e}");
        }
        assert_eq!(serde_json::to_string(&Edges::Knn(16)).unwrap(), "\"knn:16\"");
        assert_eq!(
            serde_json::from_str::<Edges>("\"radius:0.3:16\"").unwrap(),
            Edges::Radius { radius_mm: 300, max: 16 }
        );
    }

    /// The fused op against the dense reference on `graph`, forward (both forwards) and the
    /// gradients of all three inputs, in f64.
    fn check_against_composed(graph: &Arc<Neighbours>, h: usize, c: usize, op: CompleteGatv2) {
        let n = graph.nodes();
        let vars = inputs(n, h, c, DType::F64).map(|t| Var::from_tensor(&t).unwrap());
        let mask = op.seed.map(|_| mask(&op, n, h, DType::F64));
        let t = vars.each_ref().map(|v| v.as_tensor().clone());
        let fused = neighbour_gatv2(&t[0], &t[1], &t[2], op, graph).unwrap();
        let composed = neighbour_gatv2_composed(&t[0], &t[1], &t[2], 0.2, graph, None, mask.as_ref()).unwrap();
        assert!(max_abs_diff(&fused, &composed) < 1e-10, "forward differs");
        // inputs without gradients take the forward that keeps no attention
        let plain = t.each_ref().map(|t| t.detach());
        let inference = neighbour_gatv2(&plain[0], &plain[1], &plain[2], op, graph).unwrap();
        assert!(!inference.track_op() && fused.track_op());
        assert_eq!(max_abs_diff(&fused, &inference), 0.0, "the two forwards differ");
        // a weighted sum so every output element has its own gradient
        let w = random(&[n, h, c], 9, DType::F64);
        let gf = (fused * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let gc = (composed * &w).unwrap().sum_all().unwrap().backward().unwrap();
        for (k, v) in vars.iter().enumerate() {
            let (a, b) = (gf.get(v).unwrap(), gc.get(v).unwrap());
            assert!(max_abs_diff(a, b) < 1e-9, "gradient {k} differs by {}", max_abs_diff(a, b));
        }
    }

    #[test]
    fn the_fused_op_matches_the_composed_reference_forward_and_backward() {
        let graph = Arc::new(Neighbours::knn(&centroids(23, 7), &[0, 15, 23], 4));
        let train = CompleteGatv2 { negative_slope: 0.2, dropout: 0.3, seed: Some(11) };
        for op in [CompleteGatv2::eval(0.2), train] {
            check_against_composed(&graph, 2, 5, op);
        }
    }

    #[test]
    fn offsets_as_edge_attributes_match_a_per_edge_reference() {
        // PyG's lin_edge(p_j − p_i) on every edge, densely, against the fused op's q_j − q_i
        let (n, h, c) = (19, 2, 3);
        let p = centroids(n, 4);
        let graph = Arc::new(Neighbours::knn(&p, &[0, 11, n], 5));
        let pos =
            Tensor::from_vec(p.concat(), (n, 3), &candle_core::Device::Cpu).unwrap().to_dtype(DType::F64).unwrap();
        let train = CompleteGatv2 { negative_slope: 0.2, dropout: 0.3, seed: Some(5) };
        for op in [CompleteGatv2::eval(0.2), train] {
            let w_edge = Var::from_tensor(&random(&[h * c, 3], 8, DType::F64)).unwrap();
            let vars = inputs(n, h, c, DType::F64).map(|t| Var::from_tensor(&t).unwrap());
            let t = vars.each_ref().map(|v| v.as_tensor().clone());
            let q = pos.matmul(&w_edge.as_tensor().t().unwrap()).unwrap().reshape((n, h, c)).unwrap();
            let fused = neighbour_gatv2_offsets(&t[0], &t[1], &q, &t[2], op, &graph).unwrap();
            let offsets = pos.unsqueeze(0).unwrap().broadcast_sub(&pos.unsqueeze(1).unwrap()).unwrap(); // [i, j, 3]
            let edge_term = offsets
                .reshape((n * n, 3))
                .unwrap()
                .matmul(&w_edge.as_tensor().t().unwrap())
                .unwrap()
                .reshape((n, n, h, c))
                .unwrap();
            let mask = op.seed.map(|_| mask(&op, n, h, DType::F64));
            let composed =
                neighbour_gatv2_composed(&t[0], &t[1], &t[2], 0.2, &graph, Some(&edge_term), mask.as_ref()).unwrap();
            assert!(max_abs_diff(&fused, &composed) < 1e-10, "forward differs");
            let w = random(&[n, h, c], 9, DType::F64);
            let gf = (fused * &w).unwrap().sum_all().unwrap().backward().unwrap();
            let gc = (composed * &w).unwrap().sum_all().unwrap().backward().unwrap();
            for (k, v) in vars.iter().chain([&w_edge]).enumerate() {
                let (a, b) = (gf.get(v).unwrap(), gc.get(v).unwrap());
                assert!(max_abs_diff(a, b) < 1e-9, "gradient {k} differs by {}", max_abs_diff(a, b));
            }
        }
    }

    #[test]
    fn the_fused_op_matches_the_reference_on_radius_graphs_with_lone_nodes() {
        let (n, h, c) = (30, 2, 3);
        // a tight cluster of eight in a sparse hall
        let mut p = centroids(n, 21);
        for i in 1..8 {
            p[i] = [p[0][0] + 0.01 * i as f32, p[0][1], p[0][2]];
        }
        let graph = Arc::new(Neighbours::radius(&p, &[0, 12, n], 1.2, 5));
        let degrees: Vec<usize> = (0..n).map(|i| graph.of(i).len()).collect();
        assert!(degrees.contains(&1) && degrees.contains(&6), "lone and capped nodes: {degrees:?}");
        check_against_composed(&graph, h, c, CompleteGatv2 { negative_slope: 0.2, dropout: 0.3, seed: Some(4) });
    }

    #[test]
    fn with_k_at_least_the_graph_it_is_the_complete_graph() {
        let (n, h, c) = (12, 2, 4);
        let [xl, xr, att] = inputs(n, h, c, DType::F32);
        let graph = Arc::new(Neighbours::knn(&centroids(n, 3), &[0, n], 64));
        let op = CompleteGatv2::eval(0.2);
        let knn = neighbour_gatv2(&xl, &xr, &att, op, &graph).unwrap();
        let complete = crate::attention::complete_gatv2(&xl, &xr, &att, op).unwrap();
        assert!(max_abs_diff(&knn, &complete) < 1e-5);
    }

    #[test]
    fn mismatched_neighbourhoods_are_refused() {
        let [xl, xr, att] = inputs(5, 1, 2, DType::F32);
        let graph = Arc::new(Neighbours::knn(&centroids(4, 1), &[0, 4], 2));
        let e = neighbour_gatv2(&xl, &xr, &att, CompleteGatv2::eval(0.2), &graph).unwrap_err();
        assert!(e.to_string().contains("neighbourhoods for 4"), "{e}");
    }
}
