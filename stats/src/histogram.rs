//! A log-linear histogram of non-negative integers: every power of two is split into
//! [`SUB_BUCKETS`] equal buckets, so a bucket's width is at most 1/64 of its values and memory
//! is fixed (64 × 64 counters) however many samples arrive.

/// Buckets per power of two.
const SUB_BUCKETS: usize = 64;
const SUB_BITS: u32 = SUB_BUCKETS.trailing_zeros();
/// Values below this are their own bucket (exact).
const LINEAR: u64 = SUB_BUCKETS as u64;
const BUCKETS: usize = SUB_BUCKETS * (64 - SUB_BITS as usize + 1);

/// Counts of values by log-linear bucket, with the exact count and maximum.
#[derive(Debug, Clone)]
pub struct Histogram {
    counts: Vec<u64>,
    count: u64,
    max: u64,
}

impl Default for Histogram {
    fn default() -> Self {
        Histogram { counts: vec![0; BUCKETS], count: 0, max: 0 }
    }
}

fn bucket_of(v: u64) -> usize {
    if v < LINEAR {
        return v as usize;
    }
    let exponent = 63 - v.leading_zeros(); // ≥ SUB_BITS
    let shift = exponent - SUB_BITS;
    let mantissa = (v >> shift) as usize - SUB_BUCKETS; // 0..SUB_BUCKETS
    SUB_BUCKETS * (shift as usize + 1) + mantissa
}

/// The largest value of bucket `b`.
fn upper_of(b: usize) -> u64 {
    if b < SUB_BUCKETS {
        return b as u64;
    }
    let shift = (b / SUB_BUCKETS - 1) as u32;
    let mantissa = (b % SUB_BUCKETS + SUB_BUCKETS) as u128;
    u64::try_from(((mantissa + 1) << shift) - 1).unwrap_or(u64::MAX)
}

impl Histogram {
    /// Counts one value.
    pub fn record(&mut self, v: u64) {
        self.counts[bucket_of(v)] += 1;
        self.count += 1;
        self.max = self.max.max(v);
    }

    /// Adds every value `other` recorded (the same bucket layout: the sum is exact).
    pub fn merge(&mut self, other: &Histogram) {
        for (a, b) in self.counts.iter_mut().zip(&other.counts) {
            *a += b;
        }
        self.count += other.count;
        self.max = self.max.max(other.max);
    }

    /// Values recorded.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// The largest value recorded (0 when none).
    pub fn max(&self) -> u64 {
        self.max
    }

    /// The nearest-rank quantile (as [`crate::quantile`] defines it), as the upper edge of its
    /// bucket (never above the maximum), or `None` when empty.
    pub fn quantile(&self, q: f64) -> Option<u64> {
        if self.count == 0 {
            return None;
        }
        let rank = ((q.clamp(0.0, 1.0) * self.count as f64).ceil() as u64).clamp(1, self.count);
        let mut seen = 0;
        for (b, &n) in self.counts.iter().enumerate() {
            seen += n;
            if seen >= rank {
                return Some(upper_of(b).min(self.max));
            }
        }
        Some(self.max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_cover_every_value_in_order() {
        for v in [0u64, 1, 63, 64, 65, 127, 128, 1000, 123_456_789, u64::MAX / 3, u64::MAX] {
            let b = bucket_of(v);
            assert!(b < BUCKETS, "{v}");
            assert!(upper_of(b) >= v, "{v}: bucket {b} ends at {}", upper_of(b));
            if b > 0 {
                assert!(upper_of(b - 1) < v, "{v}");
            }
        }
    }

    #[test]
    fn quantiles_within_the_bucket_error_of_the_exact_answer() {
        let mut h = Histogram::default();
        let values: Vec<u64> = (1..=100_000u64).map(|i| i * 997 % 1_000_003).collect();
        for &v in &values {
            h.record(v);
        }
        let mut sorted = values.clone();
        sorted.sort_unstable();
        for q in [0.0, 0.5, 0.9, 0.99, 0.999, 1.0] {
            let exact = crate::quantile(&sorted, q).unwrap();
            let got = h.quantile(q).unwrap();
            assert!(got >= exact && got as f64 <= exact as f64 * (1.0 + 1.0 / 64.0) + 1.0, "q {q}: {got} vs {exact}");
        }
        assert_eq!((h.count(), h.max()), (100_000, *sorted.last().unwrap()));
        assert_eq!(Histogram::default().quantile(0.5), None);
    }
}
