//! The message step of an edge-conditioned convolution (PyG `NNConv`, mean aggregation) over a
//! complete graph without self-loops, fused so no per-edge weight matrix is ever built.
//!
//! `NNConv` gives edge j → i the matrix `W_ij = reshape(B · relu(A [h_i ‖ h_j] + a) + b, [C, O])`
//! and the message `h_jᵀ W_ij`. Splitting `A = [A_t | A_s]` into its target and source halves,
//! `z_ij = relu(u_i + v_j)` with `u_i = A_t h_i + a`, `v_j = A_s h_j`, and the message becomes
//! `Σ_k z_ij[k] · P_j[k, :] + q_j` with the per-node `P_j[k, o] = Σ_c h_j[c] B[c·O + o, k]`
//! and `q_j = h_jᵀ reshape(b, [C, O])`. The `q_j` term is the message of a constant hidden unit
//! (`u = 1`, `v = 0`), so callers append it as one more k. What remains is this op:
//!
//! `out_i = 1/(n − 1) · Σ_{j ≠ i in i's graph} Σ_k relu(u_i[k] + v_j[k]) · P_j[k, :]`
//!
//! — N² · K · O multiply-adds and O(N · K · O) memory, where the composed form holds N² · C · O
//! weights (N = 500, C = O = 64: 1 G floats). Work is split over blocks of target nodes (forward)
//! and of source nodes (backward); backward recomputes `z`.
//!
//! [`neighbour_edge_conv`] is the same step over neighbourhoods ([`Neighbours`], CSR): the mean
//! runs over a node's sources other than itself (PyG `NNConv` on a `knn_graph` without loops),
//! N · k · K · O multiply-adds.

use std::sync::Arc;

use candle_core::{Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::kernels::{axpy, dot, graph_spans, simd_run, Fused3, FusedOp, Real, Simd};
use crate::neighbourhood::Neighbours;

/// Targets (forward) or sources (backward) per work item: `P_j` rows are reused across the
/// block while they are in L1.
const BLOCK: usize = 8;

#[derive(Clone, Copy)]
struct Dims {
    n: usize,
    k: usize,
    o: usize,
}

/// Work items: runs `a..b` of at most [`BLOCK`] consecutive nodes of one graph, with the
/// graph's span `(lo, hi)`.
fn blocks(offsets: &[usize]) -> Vec<(usize, usize, (usize, usize))> {
    let mut items = Vec::new();
    for w in offsets.windows(2) {
        let (lo, hi) = (w[0], w[1]);
        let mut a = lo;
        while a < hi {
            let b = (a + BLOCK).min(hi);
            items.push((a, b, (lo, hi)));
            a = b;
        }
    }
    items
}

/// `1/(n − 1)` for a graph of n nodes (0 for a single node, which has no neighbours: PyG's
/// mean over nothing is 0).
fn mean_scale<T: Real>(lo: usize, hi: usize) -> T {
    if hi - lo > 1 {
        T::of(1.0 / (hi - lo - 1) as f64)
    } else {
        T::ZERO
    }
}

/// The message of edge j → i into `message` (`O` wide): `Σ_k relu(u_i[k] + v_j[k]) · P_j[k, :]`,
/// relu's zeros skipped.
#[inline(always)]
fn message<T: Real>(ui: &[T], vj: &[T], pj: &[T], message: &mut [T]) {
    let o = message.len();
    message.fill(T::ZERO);
    for (kk, (a, b)) in ui.iter().zip(vj).enumerate() {
        let z = *a + *b;
        if z > T::ZERO {
            axpy(message, z, &pj[kk * o..][..o]);
        }
    }
}

/// Edge j → i's share of the gradients, from target i's output gradient `gi` (the mean's
/// scale folded in): into `du_i`, `dv_j` (`K` wide) and `dp_j` (`K · O`).
#[inline(always)]
fn message_gradient<T: Real>(ui: &[T], vj: &[T], pj: &[T], gi: &[T], du_i: &mut [T], dv_j: &mut [T], dp_j: &mut [T]) {
    let o = gi.len();
    for (kk, (a, b)) in ui.iter().zip(vj).enumerate() {
        let z = *a + *b;
        if z > T::ZERO {
            let dz = dot(&pj[kk * o..][..o], gi);
            du_i[kk] += dz;
            dv_j[kk] += dz;
            axpy(&mut dp_j[kk * o..][..o], z, gi);
        }
    }
}

fn forward<T: Real>(offsets: &[usize], u: &[T], v: &[T], p: &[T], d: Dims) -> Vec<T> {
    let simd = Simd::detect();
    let (k, o) = (d.k, d.o);
    let parts: Vec<(usize, Vec<T>)> = blocks(offsets)
        .into_par_iter()
        .map(|(a, b, (lo, hi))| {
            // one message (K terms) in T, the sum over a graph's N sources in f64: in f32 the
            // N·K-term running sum drifted 3–7× further from a float64 reference than PyG's
            // float32 (per-edge messages, then a scatter over sources)
            let mut acc = vec![0f64; (b - a) * o];
            let mut message = vec![T::ZERO; o];
            simd_run!(simd, {
                for j in lo..hi {
                    let (vj, pj) = (&v[j * k..][..k], &p[j * k * o..][..k * o]);
                    for i in a..b {
                        if i == j {
                            continue;
                        }
                        self::message(&u[i * k..][..k], vj, pj, &mut message);
                        for (x, m) in acc[(i - a) * o..][..o].iter_mut().zip(&message) {
                            *x += m.to_f64();
                        }
                    }
                }
            });
            let s = mean_scale::<f64>(lo, hi);
            (a, acc.into_iter().map(|x| T::of(x * s)).collect::<Vec<T>>())
        })
        .collect();
    let mut out = vec![T::ZERO; d.n * o];
    for (a, acc) in parts {
        out[a * o..][..acc.len()].copy_from_slice(&acc);
    }
    out
}

/// Gradients (u, v, P) from the output gradient `g`. Per source block: `dv_j` and `dP_j` are
/// the block's own; `du` is summed over blocks.
fn backward<T: Real>(offsets: &[usize], u: &[T], v: &[T], p: &[T], g: &[T], d: Dims) -> (Vec<T>, Vec<T>, Vec<T>) {
    let o = d.o;
    // the output gradient with the mean's 1/(n − 1) folded in
    let mut gs = g.to_vec();
    for w in offsets.windows(2) {
        let s = mean_scale::<T>(w[0], w[1]);
        for x in gs[w[0] * o..w[1] * o].iter_mut() {
            *x *= s;
        }
    }
    // every node of a source's graph reads it
    gather_backward(blocks(offsets), |&(lo, hi), _| lo..hi, [u, v, p], &gs, d)
}

/// The backward over blocks of sources `(a, b, what the block's targets come from)`: for each
/// source j of a block, each target i ≠ j of `targets(from, j)` adds edge j → i's gradient
/// (`gs`: the output gradient, mean scale folded in). `dv_j` and `dP_j` are the block's own;
/// `du` is summed over blocks.
fn gather_backward<T: Real, F: Send + Sync, I: Iterator<Item = usize>>(
    items: Vec<(usize, usize, F)>,
    targets: impl Fn(&F, usize) -> I + Sync,
    [u, v, p]: [&[T]; 3],
    gs: &[T],
    d: Dims,
) -> (Vec<T>, Vec<T>, Vec<T>) {
    let simd = Simd::detect();
    let (k, o) = (d.k, d.o);
    let zeros = || (vec![T::ZERO; d.n * k], Vec::new());
    let (du, parts) = items
        .into_par_iter()
        .fold(zeros, |(mut du, mut parts), (a, b, from)| {
            let mut dv = vec![T::ZERO; (b - a) * k];
            let mut dp = vec![T::ZERO; (b - a) * k * o];
            simd_run!(simd, {
                for j in a..b {
                    let (vj, pj) = (&v[j * k..][..k], &p[j * k * o..][..k * o]);
                    for i in targets(&from, j) {
                        if i == j {
                            continue;
                        }
                        message_gradient(
                            &u[i * k..][..k],
                            vj,
                            pj,
                            &gs[i * o..][..o],
                            &mut du[i * k..][..k],
                            &mut dv[(j - a) * k..][..k],
                            &mut dp[(j - a) * k * o..][..k * o],
                        );
                    }
                }
            });
            parts.push((a, dv, dp));
            (du, parts)
        })
        .reduce(zeros, |(mut du, mut parts), (du2, parts2)| {
            axpy(&mut du, T::of(1.0), &du2);
            parts.extend(parts2);
            (du, parts)
        });
    let mut dv = vec![T::ZERO; d.n * k];
    let mut dp = vec![T::ZERO; d.n * k * o];
    for (a, v_part, p_part) in parts {
        dv[a * k..][..v_part.len()].copy_from_slice(&v_part);
        dp[a * k * o..][..p_part.len()].copy_from_slice(&p_part);
    }
    (du, dv, dp)
}

/// `1/m` for a target of m sources other than itself (0 for none: PyG's mean over nothing).
fn neighbour_scale<T: Real>(graph: &Neighbours, i: usize) -> T {
    let m = graph.of(i).iter().filter(|&&j| j as usize != i).count();
    if m > 0 {
        T::of(1.0 / m as f64)
    } else {
        T::ZERO
    }
}

/// Sources per work item of the neighbourhood backward.
const SOURCE_CHUNK: usize = 64;

fn neighbour_forward<T: Real>(graph: &Neighbours, u: &[T], v: &[T], p: &[T], d: Dims) -> Vec<T> {
    let simd = Simd::detect();
    let (k, o) = (d.k, d.o);
    let mut out = vec![T::ZERO; d.n * o];
    // each message in T, their sum in f64, as over complete graphs
    out.par_chunks_mut(o).enumerate().for_each_init(
        || (vec![0f64; o], vec![T::ZERO; o]),
        |(acc, msg), (i, row)| {
            simd_run!(simd, {
                acc.fill(0.0);
                let ui = &u[i * k..][..k];
                for &j in graph.of(i) {
                    let j = j as usize;
                    if j == i {
                        continue;
                    }
                    message(ui, &v[j * k..][..k], &p[j * k * o..][..k * o], msg);
                    for (x, m) in acc.iter_mut().zip(msg.iter()) {
                        *x += m.to_f64();
                    }
                }
                let s = neighbour_scale::<f64>(graph, i);
                for (r, x) in row.iter_mut().zip(acc.iter()) {
                    *r = T::of(*x * s);
                }
            })
        },
    );
    out
}

/// Gradients (u, v, P) over neighbourhoods: per chunk of sources, gathered from the targets
/// that read them (the reversed edges), so `dv_j` and `dP_j` are the chunk's own; `du` is
/// summed over chunks.
fn neighbour_backward<T: Real>(
    graph: &Neighbours,
    u: &[T],
    v: &[T],
    p: &[T],
    g: &[T],
    d: Dims,
) -> (Vec<T>, Vec<T>, Vec<T>) {
    let mut gs = g.to_vec();
    for (i, row) in gs.chunks_exact_mut(d.o).enumerate() {
        let s = neighbour_scale::<T>(graph, i);
        row.iter_mut().for_each(|x| *x *= s);
    }
    let readers = graph.transpose();
    let items: Vec<(usize, usize, ())> =
        (0..d.n).step_by(SOURCE_CHUNK).map(|a| (a, (a + SOURCE_CHUNK).min(d.n), ())).collect();
    gather_backward(items, |_, j| readers.of(j).iter().map(|&i| i as usize), [u, v, p], &gs, d)
}

fn dims(shapes: [&Shape; 3]) -> Result<Dims> {
    let (n, k) = shapes[0].dims2()?;
    let (pn, pk, o) = shapes[2].dims3()?;
    if shapes[1].dims() != [n, k] || (pn, pk) != (n, k) {
        candle_core::bail!(
            "edge-conv: shapes u {:?}, v {:?}, P {:?}; expected [N,K], [N,K], [N,K,O]",
            shapes[0],
            shapes[1],
            shapes[2]
        );
    }
    Ok(Dims { n, k, o })
}

struct EdgeConvOp {
    offsets: Vec<usize>,
}

impl Fused3 for EdgeConvOp {
    const NAME: &'static str = "edge-conv";

    fn forward<T: Real>(&self, x: [&[T]; 3], layouts: [&Layout; 3]) -> Result<(Vec<T>, Shape)> {
        let d = dims(layouts.map(|l| l.shape()))?;
        Ok((forward(&self.offsets, x[0], x[1], x[2], d), Shape::from((d.n, d.o))))
    }

    fn backward<T: Real>(&self, x: [&[T]; 3], shapes: [&Shape; 3], g: &[T]) -> Result<[Vec<T>; 3]> {
        let (du, dv, dp) = backward(&self.offsets, x[0], x[1], x[2], g, dims(shapes)?);
        Ok([du, dv, dp])
    }
}

struct NeighbourEdgeConvOp {
    graph: Arc<Neighbours>,
}

impl Fused3 for NeighbourEdgeConvOp {
    const NAME: &'static str = "neighbour-edge-conv";

    fn forward<T: Real>(&self, x: [&[T]; 3], layouts: [&Layout; 3]) -> Result<(Vec<T>, Shape)> {
        let d = neighbour_dims(layouts.map(|l| l.shape()), &self.graph)?;
        Ok((neighbour_forward(&self.graph, x[0], x[1], x[2], d), Shape::from((d.n, d.o))))
    }

    fn backward<T: Real>(&self, x: [&[T]; 3], shapes: [&Shape; 3], g: &[T]) -> Result<[Vec<T>; 3]> {
        let (du, dv, dp) = neighbour_backward(&self.graph, x[0], x[1], x[2], g, neighbour_dims(shapes, &self.graph)?);
        Ok([du, dv, dp])
    }
}

fn neighbour_dims(shapes: [&Shape; 3], graph: &Neighbours) -> Result<Dims> {
    let d = dims(shapes)?;
    if graph.nodes() != d.n {
        candle_core::bail!("neighbour-edge-conv: {} nodes but neighbourhoods for {}", d.n, graph.nodes());
    }
    Ok(d)
}

/// The fused message step over neighbourhoods: `out_i` is the mean over i's sources j ≠ i of
/// `Σ_k relu(u_i[k] + v_j[k]) · P_j[k, :]`; `u`, `v` `[N,K]`, `p` `[N,K,O]` → `[N,O]`.
pub fn neighbour_edge_conv(u: &Tensor, v: &Tensor, p: &Tensor, graph: &Arc<Neighbours>) -> Result<Tensor> {
    let op = NeighbourEdgeConvOp { graph: graph.clone() };
    u.contiguous()?.apply_op3(&v.contiguous()?, &p.contiguous()?, FusedOp(op))
}

/// The same from candle ops over dense `[N, N, K]` intermediates with the non-edges masked
/// out: the reference the fused op is tested against (small graphs only).
pub fn neighbour_edge_conv_composed(u: &Tensor, v: &Tensor, p: &Tensor, graph: &Neighbours) -> Result<Tensor> {
    let (n, k, o) = p.dims3()?;
    let mut mask = vec![0f64; n * n];
    let mut scale = vec![0f64; n];
    for (i, s) in scale.iter_mut().enumerate() {
        for &j in graph.of(i).iter().filter(|&&j| j as usize != i) {
            mask[i * n + j as usize] = 1.0;
        }
        *s = neighbour_scale::<f64>(graph, i);
    }
    let mask = Tensor::from_vec(mask, (n, n, 1), u.device())?.to_dtype(u.dtype())?;
    let scale = Tensor::from_vec(scale, (n, 1), u.device())?.to_dtype(u.dtype())?;
    let z = u.unsqueeze(1)?.broadcast_add(&v.unsqueeze(0)?)?.relu()?.broadcast_mul(&mask)?;
    z.reshape((n, n * k))?.matmul(&p.reshape((n * k, o))?)?.broadcast_mul(&scale)
}

/// The fused message step over a batch of complete graphs stacked along the node axis (graph
/// g is nodes `offsets[g]..offsets[g + 1]`): `u`, `v` `[N,K]`, `p` `[N,K,O]` → `[N,O]`.
pub fn batched_edge_conv(u: &Tensor, v: &Tensor, p: &Tensor, offsets: &[usize]) -> Result<Tensor> {
    graph_spans("edge-conv", offsets, u.dim(0)?)?;
    let op = EdgeConvOp { offsets: offsets.to_vec() };
    u.contiguous()?.apply_op3(&v.contiguous()?, &p.contiguous()?, FusedOp(op))
}

/// The same step for one graph composed from candle ops (`[N,N,K]` intermediates), the
/// reference the fused op is tested against.
pub fn edge_conv_composed(u: &Tensor, v: &Tensor, p: &Tensor) -> Result<Tensor> {
    let (n, k, o) = p.dims3()?;
    let z = u.unsqueeze(1)?.broadcast_add(&v.unsqueeze(0)?)?.relu()?; // [i, j, k]
    let off_diagonal = (Tensor::ones((n, n), u.dtype(), u.device())? - Tensor::eye(n, u.dtype(), u.device())?)?;
    let z = z.broadcast_mul(&off_diagonal.unsqueeze(2)?)?;
    // out[i, :] = Σ_j Σ_k z[i, j, k] P[j, k, :]
    let out = z.reshape((n, n * k))?.matmul(&p.reshape((n * k, o))?)?;
    if n > 1 {
        out / (n - 1) as f64
    } else {
        out.zeros_like()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::test_util::{max_abs_diff, random};
    use candle_core::{DType, Device, Var};

    #[test]
    fn forward_matches_the_composed_reference() {
        let (n, k, o) = (29, 33, 64);
        let (u, v, p) =
            (random(&[n, k], 1, DType::F32), random(&[n, k], 2, DType::F32), random(&[n, k, o], 3, DType::F32));
        let fused = batched_edge_conv(&u, &v, &p, &[0, n]).unwrap();
        let composed = edge_conv_composed(&u, &v, &p).unwrap();
        assert!(max_abs_diff(&fused, &composed) < 1e-5, "{}", max_abs_diff(&fused, &composed));
    }

    /// The fused forward in float32 is no further from its float64 result than candle's
    /// composed float32 form (one matrix product per graph, as PyG's per-edge messages and
    /// scatter are) is from the same reference, on a graph of the size a fleet cycle makes.
    #[test]
    fn float32_error_is_no_larger_than_the_composed_forms() {
        let (n, k, o) = (300, 33, 64);
        let inputs =
            [random(&[n, k], 51, DType::F64), random(&[n, k], 52, DType::F64), random(&[n, k, o], 53, DType::F64)];
        let reference = batched_edge_conv(&inputs[0], &inputs[1], &inputs[2], &[0, n]).unwrap();
        let f32s = inputs.each_ref().map(|t| t.to_dtype(DType::F32).unwrap());
        let error = |out: Tensor| max_abs_diff(&out.to_dtype(DType::F64).unwrap(), &reference);
        let fused = error(batched_edge_conv(&f32s[0], &f32s[1], &f32s[2], &[0, n]).unwrap());
        let composed = error(edge_conv_composed(&f32s[0], &f32s[1], &f32s[2]).unwrap());
        assert!(fused <= composed, "fused f32 {fused:.2e} from f64, composed f32 {composed:.2e}");
    }

    #[test]
    fn gradients_match_the_composed_reference() {
        let (n, k, o) = (21, 9, 16);
        let vars: Vec<Var> = [vec![n, k], vec![n, k], vec![n, k, o]]
            .iter()
            .enumerate()
            .map(|(s, shape)| Var::from_tensor(&random(shape, 10 + s as u64, DType::F64)).unwrap())
            .collect();
        let w = random(&[n, o], 20, DType::F64);
        let loss = |out: Tensor| (out * &w).unwrap().sum_all().unwrap();
        let (u, v, p) = (vars[0].as_tensor(), vars[1].as_tensor(), vars[2].as_tensor());
        let g_fused = loss(batched_edge_conv(u, v, p, &[0, n]).unwrap()).backward().unwrap();
        let g_composed = loss(edge_conv_composed(u, v, p).unwrap()).backward().unwrap();
        for var in &vars {
            let (a, b) = (g_fused.get(var.as_tensor()).unwrap(), g_composed.get(var.as_tensor()).unwrap());
            assert!(max_abs_diff(a, b) < 1e-10, "{}", max_abs_diff(a, b));
        }
    }

    #[test]
    fn gradients_match_finite_differences() {
        let (n, k, o) = (7, 5, 4);
        let inputs =
            [random(&[n, k], 31, DType::F64), random(&[n, k], 32, DType::F64), random(&[n, k, o], 33, DType::F64)];
        let w = random(&[n, o], 34, DType::F64);
        let loss = |x: &[Tensor]| {
            (batched_edge_conv(&x[0], &x[1], &x[2], &[0, 3, n]).unwrap() * &w).unwrap().sum_all().unwrap()
        };
        let vars: Vec<Var> = inputs.iter().map(|t| Var::from_tensor(t).unwrap()).collect();
        let tensors: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let grads = loss(&tensors).backward().unwrap();
        let eps = 1e-6;
        for (which, var) in vars.iter().enumerate() {
            let analytic = grads.get(var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
            let base = inputs[which].flatten_all().unwrap().to_vec1::<f64>().unwrap();
            for idx in 0..base.len() {
                let at = |delta: f64| {
                    let mut moved = base.clone();
                    moved[idx] += delta;
                    let mut x = inputs.to_vec();
                    x[which] = Tensor::from_vec(moved, inputs[which].shape(), &Device::Cpu).unwrap();
                    loss(&x).to_scalar::<f64>().unwrap()
                };
                let numeric = (at(eps) - at(-eps)) / (2.0 * eps);
                // relu kinks make a difference quotient straddling one unreliable; inputs are
                // random, so a kink within eps of an input is vanishingly rare
                assert!((numeric - analytic[idx]).abs() < 1e-6, "input {which}[{idx}]: {numeric} vs {}", analytic[idx]);
            }
        }
    }

    #[test]
    fn batches_equal_their_graphs_run_alone() {
        let (k, o) = (6, 8);
        let sizes = [1, 5, 12, 2];
        let n: usize = sizes.iter().sum();
        let (u, v, p) =
            (random(&[n, k], 41, DType::F32), random(&[n, k], 42, DType::F32), random(&[n, k, o], 43, DType::F32));
        let mut offsets = vec![0];
        for s in sizes {
            offsets.push(offsets.last().unwrap() + s);
        }
        let batched = batched_edge_conv(&u, &v, &p, &offsets).unwrap();
        for w in offsets.windows(2) {
            let (lo, len) = (w[0], w[1] - w[0]);
            let alone = edge_conv_composed(
                &u.narrow(0, lo, len).unwrap(),
                &v.narrow(0, lo, len).unwrap(),
                &p.narrow(0, lo, len).unwrap(),
            )
            .unwrap();
            assert!(max_abs_diff(&batched.narrow(0, lo, len).unwrap(), &alone) < 1e-5);
        }
        // a graph of one node has no neighbours: its messages are 0
        assert_eq!(batched.narrow(0, 0, 1).unwrap().abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap(), 0.0);
    }

    /// kNN neighbourhoods of random centroids within the graphs of `offsets`.
    fn knn_graph(offsets: &[usize], k: usize, seed: u64) -> Arc<Neighbours> {
        let n = *offsets.last().unwrap();
        let xyz = random(&[n, 3], seed, DType::F32).to_vec2::<f32>().unwrap();
        Arc::new(Neighbours::knn(&xyz.iter().map(|r| [r[0], r[1], r[2]]).collect::<Vec<_>>(), offsets, k))
    }

    #[test]
    fn neighbourhood_forward_matches_the_composed_reference() {
        let (k, o, offsets) = (33, 64, [0, 1, 4, 40]);
        let n = offsets[3];
        let graph = knn_graph(&offsets, 6, 60);
        let (u, v, p) =
            (random(&[n, k], 61, DType::F32), random(&[n, k], 62, DType::F32), random(&[n, k, o], 63, DType::F32));
        let fused = neighbour_edge_conv(&u, &v, &p, &graph).unwrap();
        let composed = neighbour_edge_conv_composed(&u, &v, &p, &graph).unwrap();
        assert!(max_abs_diff(&fused, &composed) < 1e-5, "{}", max_abs_diff(&fused, &composed));
        // the one-node graph has no source but itself: its messages are 0
        assert_eq!(fused.narrow(0, 0, 1).unwrap().abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap(), 0.0);
        // a graph of at most k + 1 nodes is complete: the complete-graph step gives the same
        let small = batched_edge_conv(
            &u.narrow(0, 1, 3).unwrap(),
            &v.narrow(0, 1, 3).unwrap(),
            &p.narrow(0, 1, 3).unwrap(),
            &[0, 3],
        );
        assert!(max_abs_diff(&fused.narrow(0, 1, 3).unwrap(), &small.unwrap()) < 1e-6);
    }

    #[test]
    fn neighbourhood_float32_error_is_no_larger_than_the_composed_forms() {
        let (n, k, o) = (300, 33, 64);
        let graph = knn_graph(&[0, n], 16, 70);
        let inputs =
            [random(&[n, k], 71, DType::F64), random(&[n, k], 72, DType::F64), random(&[n, k, o], 73, DType::F64)];
        let reference = neighbour_edge_conv(&inputs[0], &inputs[1], &inputs[2], &graph).unwrap();
        let f32s = inputs.each_ref().map(|t| t.to_dtype(DType::F32).unwrap());
        let error = |out: Tensor| max_abs_diff(&out.to_dtype(DType::F64).unwrap(), &reference);
        let fused = error(neighbour_edge_conv(&f32s[0], &f32s[1], &f32s[2], &graph).unwrap());
        let composed = error(neighbour_edge_conv_composed(&f32s[0], &f32s[1], &f32s[2], &graph).unwrap());
        assert!(fused <= composed, "fused f32 {fused:.2e} from f64, composed f32 {composed:.2e}");
    }

    #[test]
    fn neighbourhood_gradients_match_the_composed_reference_and_finite_differences() {
        let (k, o, offsets) = (9, 16, [0, 2, 25]);
        let n = offsets[2];
        let graph = knn_graph(&offsets, 5, 80);
        let inputs =
            [random(&[n, k], 81, DType::F64), random(&[n, k], 82, DType::F64), random(&[n, k, o], 83, DType::F64)];
        let w = random(&[n, o], 84, DType::F64);
        let vars: Vec<Var> = inputs.iter().map(|t| Var::from_tensor(t).unwrap()).collect();
        let (u, v, p) = (vars[0].as_tensor(), vars[1].as_tensor(), vars[2].as_tensor());
        let loss = |out: Tensor| (out * &w).unwrap().sum_all().unwrap();
        let g_fused = loss(neighbour_edge_conv(u, v, p, &graph).unwrap()).backward().unwrap();
        let g_composed = loss(neighbour_edge_conv_composed(u, v, p, &graph).unwrap()).backward().unwrap();
        for var in &vars {
            let (a, b) = (g_fused.get(var.as_tensor()).unwrap(), g_composed.get(var.as_tensor()).unwrap());
            assert!(max_abs_diff(a, b) < 1e-10, "{}", max_abs_diff(a, b));
        }
        let eps = 1e-6;
        for (which, var) in vars.iter().enumerate() {
            let analytic = g_fused.get(var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
            let base = inputs[which].flatten_all().unwrap().to_vec1::<f64>().unwrap();
            // every 7th entry: the full sweep of P is 3 600 forwards
            for idx in (0..base.len()).step_by(7) {
                let at = |delta: f64| {
                    let mut moved = base.clone();
                    moved[idx] += delta;
                    let mut x = inputs.to_vec();
                    x[which] = Tensor::from_vec(moved, inputs[which].shape(), &Device::Cpu).unwrap();
                    loss(neighbour_edge_conv(&x[0], &x[1], &x[2], &graph).unwrap()).to_scalar::<f64>().unwrap()
                };
                let numeric = (at(eps) - at(-eps)) / (2.0 * eps);
                assert!((numeric - analytic[idx]).abs() < 1e-6, "input {which}[{idx}]: {numeric} vs {}", analytic[idx]);
            }
        }
    }

    #[test]
    fn bad_shapes_and_offsets_are_refused() {
        let u = random(&[4, 3], 1, DType::F32);
        let p = random(&[4, 3, 2], 2, DType::F32);
        assert!(batched_edge_conv(&u, &random(&[4, 2], 3, DType::F32), &p, &[0, 4]).is_err());
        assert!(batched_edge_conv(&u, &u, &p, &[0, 3]).unwrap_err().to_string().contains("offsets"));
        let other = knn_graph(&[0, 5], 2, 4);
        let err = neighbour_edge_conv(&u, &u, &p, &other).unwrap_err().to_string();
        assert!(err.contains("4 nodes but neighbourhoods for 5"), "{err}");
    }
}
