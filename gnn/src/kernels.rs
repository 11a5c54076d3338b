//! What the fused kernels share: the float types they run on, lane-split dot and axpy loops
//! the compiler vectorises, run-time choice of AVX2, and graph spans of a batch.

use candle_core::Result;

/// What the kernels need of a float type.
pub(crate) trait Real:
    Copy
    + Send
    + Sync
    + PartialOrd
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::Div<Output = Self>
    + std::ops::AddAssign
{
    const ZERO: Self;
    fn of(v: f64) -> Self;
    fn exp(self) -> Self;
    fn max(self, other: Self) -> Self;
}

impl Real for f32 {
    const ZERO: Self = 0.0;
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
    fn max(self, other: Self) -> Self {
        // no NaN handling: a plain compare lets the compiler emit `maxps`
        if self > other {
            self
        } else {
            other
        }
    }
}

impl Real for f64 {
    const ZERO: Self = 0.0;
    fn of(v: f64) -> Self {
        v
    }
    fn exp(self) -> Self {
        f64::exp(self)
    }
    fn max(self, other: Self) -> Self {
        if self > other {
            self
        } else {
            other
        }
    }
}

/// Lanes of the partial sums: independent accumulators let the compiler use SIMD for a
/// reduction it may not reorder.
pub(crate) const LANES: usize = 8;

/// `Σ_k a[k] · b[k]`, in lanes.
#[inline(always)]
pub(crate) fn dot<T: Real>(a: &[T], b: &[T]) -> T {
    let mut acc = [T::ZERO; LANES];
    let chunks = a.len() / LANES * LANES;
    for (ca, cb) in a[..chunks].chunks_exact(LANES).zip(b[..chunks].chunks_exact(LANES)) {
        for l in 0..LANES {
            acc[l] += ca[l] * cb[l];
        }
    }
    let mut s = T::ZERO;
    for k in chunks..a.len() {
        s += a[k] * b[k];
    }
    acc.iter().fold(s, |x, y| x + *y)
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

    /// Runs `f` (whose body is inlined) compiled for this instruction set.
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

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn with_avx2<R>(f: impl FnOnce() -> R) -> R {
    f()
}

/// Per node, the `[lo, hi)` node span of its graph in a batch stacked along the node axis
/// (`offsets` must start at 0, rise strictly and end at `n`).
pub(crate) fn graph_spans(op: &str, offsets: &[usize], n: usize) -> Result<Vec<(usize, usize)>> {
    let valid = offsets.first() == Some(&0) && offsets.last() == Some(&n) && offsets.windows(2).all(|w| w[0] < w[1]);
    if !valid {
        candle_core::bail!("{op}: graph offsets {offsets:?} must start at 0, rise strictly and end at {n}");
    }
    Ok(offsets.windows(2).flat_map(|w| std::iter::repeat_n((w[0], w[1]), w[1] - w[0])).collect())
}
