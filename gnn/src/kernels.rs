//! What the fused kernels share: the float types they run on, lane-split dot and axpy loops
//! the compiler vectorises, run-time choice of AVX2, and graph spans of a batch.

use candle_core::{CpuStorage, DType, Layout, Result, Shape, Tensor, WithDType};

/// What the kernels need of a float type.
pub(crate) trait Real:
    WithDType
    + Copy
    + Send
    + Sync
    + PartialOrd
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::Div<Output = Self>
    + std::ops::AddAssign
    + std::ops::MulAssign
{
    const ZERO: Self;
    fn of(v: f64) -> Self;
    fn exp(self) -> Self;
    /// No NaN handling: a plain compare lets the compiler emit `maxps`.
    #[inline(always)]
    fn fast_max(self, other: Self) -> Self {
        if self > other {
            self
        } else {
            other
        }
    }
}

impl Real for f32 {
    const ZERO: Self = 0.0;
    #[inline(always)]
    fn of(v: f64) -> Self {
        v as f32
    }
    #[inline(always)]
    /// Cephes-style `expf`: range reduction to [−ln2/2, ln2/2] and a degree-6 polynomial
    /// (relative error ≈ 1e-7), branch-free so the softmax loop vectorises; libm's `expf` is
    /// a call per element and was a third of the forward time at N = 500.
    fn exp(self) -> Self {
        // softmax arguments are ≤ 0; below −87.3 the result is 0 to within f32 anyway
        #[allow(clippy::manual_clamp)] // clamp's NaN checks would stop vectorisation
        let x = if self < -87.3 {
            -87.3
        } else if self > 88.3 {
            88.3
        } else {
            self
        };
        let v = x * std::f32::consts::LOG2_E + 0.5;
        let t = v as i32;
        let fx = (t - i32::from((t as f32) > v)) as f32; // floor without SSE4.1
        let r = x - fx * 0.693_359_4 - fx * -2.121_944_4e-4;
        let z = r * r;
        let y = (((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
            + 0.166_666_65)
            * r
            + 0.5)
            * z
            + r
            + 1.0;
        y * f32::from_bits(((fx as i32 + 127) as u32) << 23)
    }
}

impl Real for f64 {
    const ZERO: Self = 0.0;
    #[inline(always)]
    fn of(v: f64) -> Self {
        v
    }
    #[inline(always)]
    fn exp(self) -> Self {
        f64::exp(self)
    }
}

/// Lanes of the partial results: independent accumulators let the compiler use SIMD for a
/// reduction it may not reorder (one AVX vector of f32; 16 measured the same, 32 slower).
pub(crate) const LANES: usize = 8;

/// A reduction over `a[k]`, `b[k]` pairs in [`LANES`] partial results: `step(acc, a, b)` folds
/// one pair in, `join` merges two partials.
#[inline(always)]
fn reduce<T: Real>(a: &[T], b: &[T], init: T, step: impl Fn(T, T, T) -> T, join: impl Fn(T, T) -> T) -> T {
    let b = &b[..a.len()];
    let mut acc = [init; LANES];
    let (main_a, tail_a) = a.split_at(a.len() / LANES * LANES);
    let (main_b, tail_b) = b.split_at(main_a.len());
    for (ca, cb) in main_a.chunks_exact(LANES).zip(main_b.chunks_exact(LANES)) {
        for l in 0..LANES {
            acc[l] = step(acc[l], ca[l], cb[l]);
        }
    }
    let tail = tail_a.iter().zip(tail_b).fold(init, |t, (x, y)| step(t, *x, *y));
    acc.iter().fold(tail, |x, y| join(x, *y))
}

/// `Σ_k a[k] · b[k]`, in lanes.
#[inline(always)]
pub(crate) fn dot<T: Real>(a: &[T], b: &[T]) -> T {
    reduce(a, b, T::ZERO, |s, x, y| s + x * y, |x, y| x + y)
}

/// `Σ_k a[k]`, in lanes.
#[inline(always)]
pub(crate) fn sum<T: Real>(a: &[T]) -> T {
    reduce(a, a, T::ZERO, |s, x, _| s + x, |x, y| x + y)
}

/// `max_k a[k]` of a non-empty slice, in lanes: a running maximum does not vectorise.
#[inline(always)]
pub(crate) fn max<T: Real>(a: &[T]) -> T {
    reduce(a, a, a[0], |m, x, _| m.fast_max(x), |x, y| x.fast_max(y))
}

/// `out[k] += w · x[k]`.
#[inline(always)]
pub(crate) fn axpy<T: Real>(out: &mut [T], w: T, x: &[T]) {
    for (o, v) in out.iter_mut().zip(x) {
        *o += w * *v;
    }
}

/// Which instruction set the kernels run with: the portable baseline, or AVX2 + FMA when the
/// CPU has them (chosen at run time, so one binary serves every x86-64 machine).
#[derive(Clone, Copy)]
pub(crate) enum Simd {
    Baseline,
    #[cfg(target_arch = "x86_64")]
    Avx2,
}

impl Simd {
    pub(crate) fn detect() -> Simd {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            return Simd::Avx2;
        }
        Simd::Baseline
    }

    /// Runs `f` compiled for this instruction set. That holds only for code inlined into
    /// `with_avx2`: a closure the compiler keeps as a function of its own is built for the
    /// baseline, and its AVX2 path is one jump to SSE code. Call it through [`simd_run!`],
    /// which marks the closure `#[inline(always)]`.
    #[inline(always)]
    pub(crate) fn run<R>(self, f: impl FnOnce() -> R) -> R {
        match self {
            Simd::Baseline => f(),
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `detect` found AVX2 and FMA on this CPU.
            Simd::Avx2 => unsafe { with_avx2(f) },
        }
    }
}

/// `simd.run` of `body` as a closure marked `#[inline(always)]`, so the body is compiled into
/// the instruction set's function. Without the mark, the large kernels (the neighbourhood
/// attention, the kNN rows, the ECC messages) stayed baseline code on the AVX2 path, which
/// only the disassembly showed: results were right, and slower.
macro_rules! simd_run {
    ($simd:expr, $body:expr) => {
        $simd.run(
            #[inline(always)]
            || $body,
        )
    };
}
pub(crate) use simd_run;

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn with_avx2<R>(f: impl FnOnce() -> R) -> R {
    f()
}

/// Checks the graph offsets of a batch of `n` nodes: they start at 0, rise strictly and end
/// at `n`.
pub(crate) fn check_offsets(op: &str, offsets: &[usize], n: usize) -> Result<()> {
    let valid = offsets.first() == Some(&0) && offsets.last() == Some(&n) && offsets.windows(2).all(|w| w[0] < w[1]);
    if !valid {
        candle_core::bail!("{op}: graph offsets {offsets:?} must start at 0, rise strictly and end at {n}");
    }
    Ok(())
}

/// Per node, the `[lo, hi)` node span of its graph in a batch stacked along the node axis
/// (offsets as [`check_offsets`] wants them).
pub(crate) fn graph_spans(op: &str, offsets: &[usize], n: usize) -> Result<Vec<(usize, usize)>> {
    check_offsets(op, offsets, n)?;
    Ok(offsets.windows(2).flat_map(|w| std::iter::repeat_n((w[0], w[1]), w[1] - w[0])).collect())
}

/// A fused kernel on three inputs of one float type. Implementors give the arithmetic;
/// [`FusedOp`] does what every candle `CustomOp3` needs around it (dtype dispatch,
/// offsets into shared buffers, gradient tensors of the inputs' shapes).
pub(crate) trait Fused3 {
    /// The op's name, in errors.
    const NAME: &'static str;
    /// The output and its shape from contiguous inputs (`x[i]` starts at its layout's offset).
    fn forward<T: Real>(&self, x: [&[T]; 3], layouts: [&Layout; 3]) -> Result<(Vec<T>, Shape)>;
    /// Gradients of the three inputs from the output gradient `g`.
    fn backward<T: Real>(&self, x: [&[T]; 3], shapes: [&Shape; 3], g: &[T]) -> Result<[Vec<T>; 3]>;
}

/// A [`Fused3`] kernel as the candle op `apply_op3` takes.
pub(crate) struct FusedOp<K>(pub(crate) K);

impl<K: Fused3 + Send + Sync> candle_core::CustomOp3 for FusedOp<K> {
    fn name(&self) -> &'static str {
        K::NAME
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        cpu_fwd3(&self.0, [s1, s2, s3], [l1, l2, l3])
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        c: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        bwd3(&self.0, [a, b, c], grad)
    }
}

fn cpu_fwd3<K: Fused3>(k: &K, s: [&CpuStorage; 3], l: [&Layout; 3]) -> Result<(CpuStorage, Shape)> {
    for layout in l {
        if !layout.is_contiguous() {
            candle_core::bail!("{}: inputs must be contiguous (call .contiguous())", K::NAME);
        }
    }
    let o = l.map(|l| l.start_offset());
    Ok(match s {
        [CpuStorage::F32(a), CpuStorage::F32(b), CpuStorage::F32(c)] => {
            let (out, shape) = k.forward([&a[o[0]..], &b[o[1]..], &c[o[2]..]], l)?;
            (CpuStorage::F32(out), shape)
        }
        [CpuStorage::F64(a), CpuStorage::F64(b), CpuStorage::F64(c)] => {
            let (out, shape) = k.forward([&a[o[0]..], &b[o[1]..], &c[o[2]..]], l)?;
            (CpuStorage::F64(out), shape)
        }
        _ => candle_core::bail!("{}: f32 or f64 inputs of one type", K::NAME),
    })
}

fn bwd3<K: Fused3>(k: &K, x: [&Tensor; 3], grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    fn run<K: Fused3, T: Real>(k: &K, x: [&Tensor; 3], grad: &Tensor) -> Result<[Tensor; 3]> {
        let v = [
            x[0].flatten_all()?.to_vec1::<T>()?,
            x[1].flatten_all()?.to_vec1::<T>()?,
            x[2].flatten_all()?.to_vec1::<T>()?,
        ];
        let g = grad.flatten_all()?.to_vec1::<T>()?;
        let [a, b, c] = k.backward([&v[0], &v[1], &v[2]], [x[0].shape(), x[1].shape(), x[2].shape()], &g)?;
        let dev = x[0].device();
        Ok([
            Tensor::from_vec(a, x[0].shape(), dev)?,
            Tensor::from_vec(b, x[1].shape(), dev)?,
            Tensor::from_vec(c, x[2].shape(), dev)?,
        ])
    }
    let [a, b, c] = match x[0].dtype() {
        DType::F32 => run::<K, f32>(k, x, grad)?,
        DType::F64 => run::<K, f64>(k, x, grad)?,
        other => candle_core::bail!("{}: no backward for {other:?}", K::NAME),
    };
    Ok((Some(a), Some(b), Some(c)))
}

/// What the kernel tests share.
#[cfg(test)]
pub(crate) mod test_util {
    use candle_core::{DType, Device, Tensor};
    use rand::{Rng, SeedableRng};

    /// Uniform values in [−1, 1) from `seed`.
    pub(crate) fn random(shape: &[usize], seed: u64, dtype: DType) -> Tensor {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap().to_dtype(dtype).unwrap()
    }

    /// max |a − b| over all elements.
    pub(crate) fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
        let d = (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap();
        d.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
    }
}
