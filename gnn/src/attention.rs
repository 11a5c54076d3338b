//! GATv2 attention over a complete graph with self-loops, fused: scores, softmax over the
//! sources, attention dropout and aggregation in one pass per target node, never materialising
//! the N × N × H × C tensor a composed implementation builds (N = 500, H = 4, C = 16: 64 M
//! values per layer). The backward pass recomputes the scores instead of storing them.
//!
//! For target i, head h (PyG `GATv2Conv`, every j including i):
//! `s_ij = Σ_c att[h,c] · LeakyReLU(xl[j,h,c] + xr[i,h,c])`, `α_ij = softmax_j(s_ij)`,
//! `out[i,h,:] = Σ_j dropout(α_ij) · xl[j,h,:]`.
//! Work is split over target nodes (rayon); the dropout mask is a hash of (seed, i, j, h), so it
//! needs no storage and backward sees the same mask.

use candle_core::{Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::kernels::{dot, graph_spans, max, simd_run, sum, Fused3, FusedOp, Real, Simd};

/// The fused attention step (a candle `CustomOp3` on `xl [N,H,C]`, `xr [N,H,C]`, `att [H,C]`).
#[derive(Debug, Clone, Copy)]
pub struct CompleteGatv2 {
    /// LeakyReLU slope for negative inputs (PyG default 0.2).
    pub negative_slope: f64,
    /// Attention dropout probability (training only).
    pub dropout: f64,
    /// Seed of the dropout mask; `None` disables dropout (inference).
    pub seed: Option<u64>,
}

/// splitmix64: a well-mixed 64-bit hash, so masks look random whatever the indices.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// murmur3's 32-bit finaliser of `key ^ j·φ`: a bijection in `j` for each key, and 32-bit
/// multiplies and shifts only, so a row of the mask vectorises (splitmix64 per element needs
/// 64-bit multiplies, which AVX2 lacks).
#[inline(always)]
fn mix32(key: u32, j: u32) -> u32 {
    let mut x = key ^ j.wrapping_mul(0x9e37_79b9);
    x ^= x >> 16;
    x = x.wrapping_mul(0x85eb_ca6b);
    x ^= x >> 13;
    x = x.wrapping_mul(0xc2b2_ae35);
    x ^ (x >> 16)
}

impl CompleteGatv2 {
    /// Inference: no dropout.
    pub fn eval(negative_slope: f64) -> Self {
        CompleteGatv2 { negative_slope, dropout: 0.0, seed: None }
    }

    /// The mask of row (target i, head h): its hash key and the threshold below which an
    /// edge is dropped, or `None` without dropout.
    #[inline(always)]
    fn row_mask(&self, heads: usize, i: usize, h: usize) -> Option<(u32, u32)> {
        let seed = self.seed.filter(|_| self.dropout > 0.0)?;
        let threshold = (self.dropout * 4_294_967_296.0).min(f64::from(u32::MAX)) as u32;
        Some(((mix(seed ^ mix((i * heads + h) as u64)) >> 32) as u32, threshold))
    }

    /// The dropout factor of edge j → i at head h: 0 (dropped) or 1/(1 − p) (kept).
    pub fn keep_scale(&self, heads: usize, i: usize, j: usize, h: usize) -> f64 {
        match self.row_mask(heads, i, h) {
            Some((key, threshold)) if mix32(key, j as u32) < threshold => 0.0,
            Some(_) => 1.0 / (1.0 - self.dropout),
            None => 1.0,
        }
    }
}

/// Shapes and settings shared by forward and backward.
#[derive(Clone, Copy)]
struct Dims {
    n: usize,
    h: usize,
    c: usize,
}

/// `xl [N,H,C]` → `[H,C,N]`: for a head and channel, all sources are contiguous, so the
/// loops over sources vectorise without horizontal sums.
fn transpose<T: Real>(xl: &[T], d: Dims) -> Vec<T> {
    let mut t = vec![T::ZERO; xl.len()];
    for j in 0..d.n {
        for h in 0..d.h {
            for k in 0..d.c {
                t[(h * d.c + k) * d.n + j] = xl[(j * d.h + h) * d.c + k];
            }
        }
    }
    t
}

/// `alpha ← softmax(alpha)` in place.
#[inline(always)]
fn softmax<T: Real>(alpha: &mut [T]) {
    let max = max(alpha);
    // separate passes: an element-wise loop vectorises, a running sum would not
    for a in alpha.iter_mut() {
        *a = (*a - max).exp();
    }
    let inv = T::of(1.0) / sum(alpha);
    for a in alpha.iter_mut() {
        *a *= inv;
    }
}

/// What every row of the kernel reads: the settings, each node's graph span, and the inputs
/// with `xl` transposed to `[H,C,N]`, so for one head and channel all sources are contiguous.
struct Kernel<'a, T> {
    op: &'a CompleteGatv2,
    spans: &'a [(usize, usize)],
    xt: Vec<T>,
    xr: &'a [T],
    att: &'a [T],
    d: Dims,
    slope: T,
}

impl<'a, T: Real> Kernel<'a, T> {
    fn new(op: &'a CompleteGatv2, spans: &'a [(usize, usize)], xl: &[T], xr: &'a [T], att: &'a [T], d: Dims) -> Self {
        Kernel { op, spans, xt: transpose(xl, d), xr, att, d, slope: T::of(op.negative_slope) }
    }

    /// Sources `lo..lo + len` of channel `k` of head `h` in `xt`.
    #[inline(always)]
    fn column(&self, h: usize, k: usize, lo: usize, len: usize) -> &[T] {
        &self.xt[(h * self.d.c + k) * self.d.n + lo..][..len]
    }

    /// (xr, att) of target `i`, head `h`, channel `k`: the score's offset and weight.
    #[inline(always)]
    fn score_terms(&self, i: usize, h: usize, k: usize) -> (T, T) {
        (self.xr[(i * self.d.h + h) * self.d.c + k], self.att[h * self.d.c + k])
    }

    /// The dropout factors of row (i, h) over sources `lo..lo + keep.len()` into `keep`;
    /// false (and `keep` untouched) without dropout.
    #[inline(always)]
    fn keep_row(&self, i: usize, h: usize, lo: usize, keep: &mut [T]) -> bool {
        let Some((key, threshold)) = self.op.row_mask(self.d.h, i, h) else { return false };
        let scale = T::of(1.0 / (1.0 - self.op.dropout));
        for (j, k) in keep.iter_mut().enumerate() {
            *k = if mix32(key, (lo + j) as u32) < threshold { T::ZERO } else { scale };
        }
        true
    }

    /// Softmax-normalised attention of target `i`, head `h` over the sources of its graph
    /// (`lo..lo + alpha.len()`), into `alpha` (no dropout).
    #[inline(always)]
    fn attention_row(&self, i: usize, h: usize, lo: usize, alpha: &mut [T]) {
        alpha.iter_mut().for_each(|a| *a = T::ZERO);
        let len = alpha.len();
        for k in 0..self.d.c {
            let (b, w) = self.score_terms(i, h, k);
            for (a, x) in alpha.iter_mut().zip(self.column(h, k, lo, len)) {
                let z = *x + b;
                *a += w * z.fast_max(self.slope * z);
            }
        }
        softmax(alpha);
    }

    /// Target node `i`'s output row; `buf` has room for 2N coefficients.
    #[inline(always)]
    fn forward_row(&self, i: usize, buf: &mut [T], row: &mut [T]) {
        let (lo, hi) = self.spans[i];
        let (alpha, keep) = buf.split_at_mut(self.d.n);
        let (alpha, keep) = (&mut alpha[..hi - lo], &mut keep[..hi - lo]);
        for h in 0..self.d.h {
            self.attention_row(i, h, lo, alpha);
            if self.keep_row(i, h, lo, keep) {
                alpha.iter_mut().zip(keep.iter()).for_each(|(a, k)| *a *= *k);
            }
            for k in 0..self.d.c {
                row[h * self.d.c + k] = dot(alpha, self.column(h, k, lo, hi - lo));
            }
        }
    }

    /// Target node `i`'s contributions to the gradients from the output gradient `g`, into
    /// `part` (d xl of its graph, transposed; this target's d xr row; d att). Two passes over
    /// the sources per head: scores with the gradient through the aggregation, then every
    /// source gradient at once.
    #[inline(always)]
    fn backward_row(&self, i: usize, g: &[T], part: &mut Part<T>) {
        let d = self.d;
        let dxr_row = &mut part.dxr[(i - part.targets.start) * d.h * d.c..][..d.h * d.c];
        let (lo, hi) = self.spans[i];
        let len = hi - lo;
        let (alpha, dalpha, keep) = (&mut part.alpha[..len], &mut part.dalpha[..len], &mut part.keep[..len]);
        for h in 0..d.h {
            let g_ih = &g[(i * d.h + h) * d.c..][..d.c];
            // pass 1: scores, and d a' = Σ_c g_c · xl_j,c (out = Σ_j a'_j xl_j, a' = alpha · keep)
            alpha.iter_mut().for_each(|v| *v = T::ZERO);
            dalpha.iter_mut().for_each(|v| *v = T::ZERO);
            for (k, gk) in g_ih.iter().enumerate() {
                let (b, w) = self.score_terms(i, h, k);
                for ((a, da), x) in alpha.iter_mut().zip(dalpha.iter_mut()).zip(self.column(h, k, lo, len)) {
                    let z = *x + b;
                    *a += w * z.fast_max(self.slope * z);
                    *da += *gk * *x;
                }
            }
            softmax(alpha);
            let dropout = self.keep_row(i, h, lo, keep);
            if dropout {
                // d alpha = d a' · keep; keep becomes a' itself
                for ((da, k), a) in dalpha.iter_mut().zip(keep.iter_mut()).zip(alpha.iter()) {
                    *da *= *k;
                    *k *= *a;
                }
            }
            let weighted = dot(alpha, dalpha);
            // through the softmax: ds = alpha (d alpha − Σ alpha d alpha), kept in dalpha
            for (da, a) in dalpha.iter_mut().zip(alpha.iter()) {
                *da = *a * (*da - weighted);
            }
            let kept: &[T] = if dropout { keep } else { alpha };
            // pass 2: d xl_j += g · a'_j (aggregation) + ds_j · w · LeakyReLU'(z) (scores)
            for (k, gk) in g_ih.iter().enumerate() {
                let (b, w) = self.score_terms(i, h, k);
                let dx = &mut part.dxt[(h * d.c + k) * part.len..][..len];
                let u = &mut part.u[..len];
                let (datt, dxr) = score_grad(dx, self.column(h, k, lo, len), dalpha, kept, u, *gk, b, w, self.slope);
                part.datt[h * d.c + k] += datt;
                dxr_row[h * d.c + k] += dxr;
            }
        }
    }
}

fn forward<T: Real>(op: &CompleteGatv2, spans: &[(usize, usize)], xl: &[T], xr: &[T], att: &[T], d: Dims) -> Vec<T> {
    let kernel = Kernel::new(op, spans, xl, xr, att, d);
    let mut out = vec![T::ZERO; d.n * d.h * d.c];
    let simd = Simd::detect();
    out.par_chunks_mut(d.h * d.c)
        .enumerate()
        .for_each_init(|| vec![T::ZERO; 2 * d.n], |buf, (i, row)| simd_run!(simd, kernel.forward_row(i, buf, row)));
    out
}

/// For one channel of one row: `dx_j += g · a'_j + w · u_j` with `u_j = ds_j · LeakyReLU'(z_j)`,
/// `z_j = x_j + b`; returns the gradients of `att` and `xr`, `Σ u_j z_j = Σ u_j x_j + b Σ u_j`
/// and `w Σ u_j`. The `u_j` go through `u` and are summed afterwards in lanes: with the sums
/// in the loop the compiler left it scalar (two thirds of a training step's attention time).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn score_grad<T: Real>(dx: &mut [T], x: &[T], ds: &[T], kept: &[T], u: &mut [T], g: T, b: T, w: T, slope: T) -> (T, T) {
    let one = T::of(1.0);
    for ((((dx, x), ds), kept), u) in dx.iter_mut().zip(x).zip(ds).zip(kept).zip(u.iter_mut()) {
        *u = *ds * if *x + b > T::ZERO { one } else { slope };
        *dx += g * *kept + w * *u;
    }
    let sum_u = sum(u);
    (dot(u, x) + b * sum_u, w * sum_u)
}

/// One backward task: targets `targets` of the graph of nodes `lo..lo + len`, with its own
/// d xl for that graph only (transposed, `[H,C,len]`) and its share of d att.
struct Part<T> {
    lo: usize,
    len: usize,
    targets: std::ops::Range<usize>,
    dxt: Vec<T>,
    dxr: Vec<T>,
    datt: Vec<T>,
    alpha: Vec<T>,
    dalpha: Vec<T>,
    keep: Vec<T>,
    /// `ds_j · LeakyReLU'(z_j)` of one channel ([`score_grad`]).
    u: Vec<T>,
}

/// The backward tasks: each graph's targets in runs of at most `N / (4 · threads)` (and at
/// least 8), so a batch of many graphs gives a task per graph and one big graph still
/// spreads over the threads; accumulators are the size of a graph, not of the batch.
fn backward_tasks(spans: &[(usize, usize)], threads: usize) -> Vec<(usize, usize, std::ops::Range<usize>)> {
    let chunk = spans.len().div_ceil(4 * threads.max(1)).max(8);
    let mut tasks = Vec::new();
    let mut start = 0;
    while start < spans.len() {
        let (lo, hi) = spans[start];
        let mut t = lo;
        while t < hi {
            let end = (t + chunk).min(hi);
            tasks.push((lo, hi - lo, t..end));
            t = end;
        }
        start = hi;
    }
    tasks
}

/// Gradients (xl, xr, att) from the output gradient `g`, recomputing the attention.
fn backward<T: Real>(
    op: &CompleteGatv2,
    spans: &[(usize, usize)],
    xl: &[T],
    xr: &[T],
    att: &[T],
    g: &[T],
    d: Dims,
) -> (Vec<T>, Vec<T>, Vec<T>) {
    let hc = d.h * d.c;
    let kernel = Kernel::new(op, spans, xl, xr, att, d);
    let simd = Simd::detect();
    let parts: Vec<Part<T>> = backward_tasks(spans, rayon::current_num_threads())
        .into_par_iter()
        .map(|(lo, len, targets)| {
            let mut part = Part {
                lo,
                len,
                dxt: vec![T::ZERO; len * hc],
                dxr: vec![T::ZERO; targets.len() * hc],
                datt: vec![T::ZERO; hc],
                alpha: vec![T::ZERO; len],
                dalpha: vec![T::ZERO; len],
                keep: vec![T::ZERO; len],
                u: vec![T::ZERO; len],
                targets,
            };
            for i in part.targets.clone() {
                simd_run!(simd, kernel.backward_row(i, g, &mut part));
            }
            part
        })
        .collect();
    // d xl back from each graph's [H,C,len] to [N,H,C]
    let (mut dxl, mut dxr, mut datt) = (vec![T::ZERO; d.n * hc], vec![T::ZERO; d.n * hc], vec![T::ZERO; hc]);
    for p in &parts {
        for hk in 0..hc {
            for (j, v) in p.dxt[hk * p.len..][..p.len].iter().enumerate() {
                dxl[(p.lo + j) * hc + hk] += *v;
            }
        }
        dxr[p.targets.start * hc..p.targets.end * hc].copy_from_slice(&p.dxr);
        datt.iter_mut().zip(&p.datt).for_each(|(a, b)| *a += *b);
    }
    (dxl, dxr, datt)
}

fn dims(shapes: [&Shape; 3]) -> Result<Dims> {
    let (n, h, c) = shapes[0].dims3()?;
    if shapes[1].dims() != [n, h, c] || shapes[2].dims() != [h, c] {
        candle_core::bail!(
            "complete-gatv2: shapes xl {:?}, xr {:?}, att {:?}; expected [N,H,C], [N,H,C], [H,C]",
            shapes[0],
            shapes[1],
            shapes[2]
        );
    }
    Ok(Dims { n, h, c })
}

/// The op candle runs: the settings and, per node, the span of its graph in the batch.
struct AttentionOp {
    settings: CompleteGatv2,
    spans: std::sync::Arc<Vec<(usize, usize)>>,
}

impl Fused3 for AttentionOp {
    const NAME: &'static str = "complete-gatv2";

    fn forward<T: Real>(&self, x: [&[T]; 3], layouts: [&Layout; 3]) -> Result<(Vec<T>, Shape)> {
        let d = dims(layouts.map(|l| l.shape()))?;
        if self.spans.len() != d.n {
            candle_core::bail!("complete-gatv2: {} nodes but graph spans for {}", d.n, self.spans.len());
        }
        Ok((forward(&self.settings, &self.spans, x[0], x[1], x[2], d), layouts[0].shape().clone()))
    }

    fn backward<T: Real>(&self, x: [&[T]; 3], shapes: [&Shape; 3], g: &[T]) -> Result<[Vec<T>; 3]> {
        let (dxl, dxr, datt) = backward(&self.settings, &self.spans, x[0], x[1], x[2], g, dims(shapes)?);
        Ok([dxl, dxr, datt])
    }
}

/// The fused attention over one complete graph: `xl`, `xr` `[N,H,C]`, `att` `[H,C]` →
/// `[N,H,C]` (made contiguous here).
pub fn complete_gatv2(xl: &Tensor, xr: &Tensor, att: &Tensor, op: CompleteGatv2) -> Result<Tensor> {
    let n = xl.dim(0)?;
    batched_complete_gatv2(xl, xr, att, op, &[0, n])
}

/// The fused attention over a batch of complete graphs stacked along the node axis: graph g
/// holds nodes `offsets[g]..offsets[g + 1]` and attends only within itself (`offsets` starts
/// at 0, rises strictly and ends at N).
pub fn batched_complete_gatv2(
    xl: &Tensor,
    xr: &Tensor,
    att: &Tensor,
    op: CompleteGatv2,
    offsets: &[usize],
) -> Result<Tensor> {
    let spans = graph_spans("complete-gatv2", offsets, xl.dim(0)?)?;
    let op = AttentionOp { settings: op, spans: std::sync::Arc::new(spans) };
    xl.contiguous()?.apply_op3(&xr.contiguous()?, &att.contiguous()?, FusedOp(op))
}

/// The same computation composed from candle ops (N × N × H × C intermediates): the reference
/// the fused kernel is tested against. `mask`, if given, is the `[N,N,H]` dropout factor.
pub fn complete_gatv2_composed(
    xl: &Tensor,
    xr: &Tensor,
    att: &Tensor,
    negative_slope: f64,
    mask: Option<&Tensor>,
) -> Result<Tensor> {
    gatv2_composed(xl, xr, att, negative_slope, None, None, mask)
}

/// The composed attention with an optional `[N,N,H]` bias added to the scores before the
/// softmax (a large negative value removes an edge) and an optional dropout factor.
pub(crate) fn gatv2_composed(
    xl: &Tensor,
    xr: &Tensor,
    att: &Tensor,
    negative_slope: f64,
    score_bias: Option<&Tensor>,
    edge_term: Option<&Tensor>,
    mask: Option<&Tensor>,
) -> Result<Tensor> {
    let (n, h, c) = xl.dims3()?;
    let mut z = xl.unsqueeze(0)?.broadcast_add(&xr.unsqueeze(1)?)?; // [i, j, h, c]
    if let Some(e) = edge_term {
        z = (z + e)?;
    }
    let lrelu = candle_nn::ops::leaky_relu(&z, negative_slope)?;
    let mut scores = lrelu.broadcast_mul(&att.reshape((1, 1, h, c))?)?.sum(3)?; // [i, j, h]
    if let Some(b) = score_bias {
        scores = (scores + b)?;
    }
    let mut alpha = candle_nn::ops::softmax(&scores, 1)?;
    if let Some(m) = mask {
        alpha = (alpha * m)?;
    }
    // out[i,h,:] = Σ_j alpha[i,j,h] xl[j,h,:]
    let a = alpha.permute((2, 0, 1))?.contiguous()?; // [h, i, j]
    let x = xl.permute((1, 0, 2))?.contiguous()?; // [h, j, c]
    a.matmul(&x)?.permute((1, 0, 2))?.contiguous()?.reshape((n, h, c))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::kernels::test_util::{max_abs_diff, random};
    use candle_core::{DType, Device, Var};

    /// The `[N,N,H]` dropout factors of `op` (for the composed references).
    pub(crate) fn mask(op: &CompleteGatv2, n: usize, h: usize, dtype: DType) -> Tensor {
        let mut v = Vec::with_capacity(n * n * h);
        for i in 0..n {
            for j in 0..n {
                for hh in 0..h {
                    v.push(op.keep_scale(h, i, j, hh));
                }
            }
        }
        Tensor::from_vec(v, (n, n, h), &Device::Cpu).unwrap().to_dtype(dtype).unwrap()
    }

    #[test]
    fn forward_matches_the_composed_reference() {
        let (n, h, c) = (37, 4, 16);
        let (xl, xr, att) =
            (random(&[n, h, c], 1, DType::F32), random(&[n, h, c], 2, DType::F32), random(&[h, c], 3, DType::F32));
        let fused = complete_gatv2(&xl, &xr, &att, CompleteGatv2::eval(0.2)).unwrap();
        let composed = complete_gatv2_composed(&xl, &xr, &att, 0.2, None).unwrap();
        assert!(max_abs_diff(&fused, &composed) < 1e-5, "{}", max_abs_diff(&fused, &composed));
        // with dropout: the same as the reference given the same mask
        let op = CompleteGatv2 { negative_slope: 0.2, dropout: 0.2, seed: Some(9) };
        let fused = complete_gatv2(&xl, &xr, &att, op).unwrap();
        let composed = complete_gatv2_composed(&xl, &xr, &att, 0.2, Some(&mask(&op, n, h, DType::F32))).unwrap();
        assert!(max_abs_diff(&fused, &composed) < 1e-5);
    }

    #[test]
    fn dropout_masks_are_seeded_and_drop_the_right_share() {
        let op = CompleteGatv2 { negative_slope: 0.2, dropout: 0.2, seed: Some(5) };
        let m = mask(&op, 100, 4, DType::F64).flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let dropped = m.iter().filter(|v| **v == 0.0).count() as f64 / m.len() as f64;
        assert!((dropped - 0.2).abs() < 0.01, "{dropped}");
        assert!(m.iter().all(|v| *v == 0.0 || (*v - 1.25).abs() < 1e-12));
        let again = mask(&op, 100, 4, DType::F64).flatten_all().unwrap().to_vec1::<f64>().unwrap();
        assert_eq!(m, again);
        let other = mask(&CompleteGatv2 { seed: Some(6), ..op }, 100, 4, DType::F64)
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        assert_ne!(m, other);
    }

    /// Gradients of a weighted sum of the output, fused vs composed (f64, with dropout).
    #[test]
    fn gradients_match_the_composed_reference() {
        let (n, h, c) = (23, 3, 5);
        let vars: Vec<Var> = [&[n, h, c][..], &[n, h, c], &[h, c]]
            .iter()
            .enumerate()
            .map(|(k, s)| Var::from_tensor(&random(s, 10 + k as u64, DType::F64)).unwrap())
            .collect();
        let w = random(&[n, h, c], 20, DType::F64);
        let op = CompleteGatv2 { negative_slope: 0.2, dropout: 0.3, seed: Some(4) };
        let fused = complete_gatv2(vars[0].as_tensor(), vars[1].as_tensor(), vars[2].as_tensor(), op).unwrap();
        let g1 = (fused * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let m = mask(&op, n, h, DType::F64);
        let composed =
            complete_gatv2_composed(vars[0].as_tensor(), vars[1].as_tensor(), vars[2].as_tensor(), 0.2, Some(&m))
                .unwrap();
        let g2 = (composed * &w).unwrap().sum_all().unwrap().backward().unwrap();
        for v in &vars {
            let (a, b) = (g1.get(v.as_tensor()).unwrap(), g2.get(v.as_tensor()).unwrap());
            assert!(max_abs_diff(a, b) < 1e-10, "{}", max_abs_diff(a, b));
        }
    }

    /// Analytic gradients against central differences (f64).
    #[test]
    fn gradients_match_finite_differences() {
        let (n, h, c) = (6, 2, 3);
        let inputs =
            [random(&[n, h, c], 30, DType::F64), random(&[n, h, c], 31, DType::F64), random(&[h, c], 32, DType::F64)];
        let w = random(&[n, h, c], 33, DType::F64);
        let op = CompleteGatv2 { negative_slope: 0.2, dropout: 0.25, seed: Some(1) };
        let loss = |t: &[Tensor]| -> f64 {
            (complete_gatv2(&t[0], &t[1], &t[2], op).unwrap() * &w)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        let vars: Vec<Var> = inputs.iter().map(|t| Var::from_tensor(t).unwrap()).collect();
        let out = complete_gatv2(vars[0].as_tensor(), vars[1].as_tensor(), vars[2].as_tensor(), op).unwrap();
        let grads = (out * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let eps = 1e-6;
        let mut worst = 0f64;
        for (k, v) in vars.iter().enumerate() {
            let analytic = grads.get(v.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
            let base = inputs[k].flatten_all().unwrap().to_vec1::<f64>().unwrap();
            for (e, a) in analytic.iter().enumerate() {
                let at = |delta: f64| {
                    let mut x = base.clone();
                    x[e] += delta;
                    let mut t = inputs.clone();
                    t[k] = Tensor::from_vec(x, inputs[k].shape(), &Device::Cpu).unwrap();
                    loss(&t)
                };
                let numeric = (at(eps) - at(-eps)) / (2.0 * eps);
                worst = worst.max((numeric - a).abs());
            }
        }
        assert!(worst < 1e-6, "largest gradient error {worst}");
    }

    /// A batch attends within each graph only: the same as running the graphs one by one,
    /// forward and backward.
    #[test]
    fn batches_equal_their_graphs_run_alone() {
        let (sizes, h, c) = ([7usize, 12, 5], 2, 4);
        let n: usize = sizes.iter().sum();
        let vars: Vec<Var> = [&[n, h, c][..], &[n, h, c], &[h, c]]
            .iter()
            .enumerate()
            .map(|(k, s)| Var::from_tensor(&random(s, 40 + k as u64, DType::F64)).unwrap())
            .collect();
        let w = random(&[n, h, c], 50, DType::F64);
        let op = CompleteGatv2::eval(0.2);
        let (xl, xr, att) = (vars[0].as_tensor(), vars[1].as_tensor(), vars[2].as_tensor());
        let batched = batched_complete_gatv2(xl, xr, att, op, &[0, 7, 19, 24]).unwrap();
        let mut start = 0;
        let mut alone = Vec::new();
        for s in sizes {
            let part = |t: &Tensor| t.narrow(0, start, s).unwrap();
            alone.push(complete_gatv2(&part(xl), &part(xr), att, op).unwrap());
            start += s;
        }
        let alone = Tensor::cat(&alone, 0).unwrap();
        assert!(max_abs_diff(&batched, &alone) < 1e-12);
        let g1 = (batched * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (alone * &w).unwrap().sum_all().unwrap().backward().unwrap();
        for v in &vars {
            assert!(max_abs_diff(g1.get(v.as_tensor()).unwrap(), g2.get(v.as_tensor()).unwrap()) < 1e-12);
        }
        for bad in [&[0, 7, 7, 24][..], &[0, 30], &[1, 24], &[]] {
            assert!(batched_complete_gatv2(xl, xr, att, op, bad).unwrap_err().to_string().contains("offsets"));
        }
    }

    #[test]
    fn bad_shapes_are_refused() {
        let (xl, xr, att) =
            (random(&[5, 2, 3], 1, DType::F32), random(&[5, 2, 4], 2, DType::F32), random(&[2, 3], 3, DType::F32));
        assert!(complete_gatv2(&xl, &xr, &att, CompleteGatv2::eval(0.2)).unwrap_err().to_string().contains("shapes"));
    }
}

#[cfg(test)]
mod exp_tests {
    use super::Real;

    #[test]
    fn fast_exp_is_accurate_over_the_softmax_range() {
        let mut worst = 0f64;
        for k in 0..=200_000 {
            let x = -87.0 + 87.0 * f64::from(k) / 200_000.0 + if k % 2 == 0 { 0.0 } else { 1.0 };
            let (fast, exact) = (f64::from(Real::exp(x as f32)), (x as f32 as f64).exp());
            worst = worst.max(((fast - exact) / exact).abs());
        }
        assert!(worst < 3e-7, "relative error {worst}");
    }
}
