//! The statistics every CPML component reports with, defined once.
//!
//! - [`quantile`]: the one quantile definition, nearest rank: the smallest sample such that at
//!   least a fraction `q` of all samples are ≤ it (rank ⌈q·n⌉, the first sample for q = 0).
//!   Every percentile the project prints — server stages, downlink, sweeps, training latency,
//!   dataset sizes, simulator realism — is this one.
//! - [`LatencyStats`]: one latency, recorded with the time it was observed; percentiles over a
//!   time window (what is going on now: an outage ages out of the window after its length)
//!   and over all time (a log-linear histogram: bounded memory, ≤ 1.6 % relative error,
//!   exact count and maximum).
//! - [`Confusion`]: occupied-is-positive confusion counts with precision, recall and F1.
//! - [`load_average`]: the machine's load, which every benchmark prints beside its figures.
#![deny(missing_docs)]

mod confusion;
mod histogram;
mod latency;

pub use confusion::Confusion;
pub use histogram::Histogram;
pub use latency::{LatencyStats, Percentiles};

/// The 1-, 5- and 15-minute load averages ("1.35 2.78 3.93"), or "?" where the system does
/// not say (no `/proc/loadavg`).
pub fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map_or_else(|_| "?".into(), |l| l.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
}

/// The nearest-rank quantile `q` ∈ [0, 1] of an ascending slice, or `None` when it is empty.
///
/// Rank ⌈q·n⌉ (1-based), clamped to [1, n]: the median of 1..=100 is 50, its p99 is 99, its
/// p100 is 100, and a slice of one sample answers that sample for every q.
pub fn quantile<T: Copy>(sorted: &[T], q: f64) -> Option<T> {
    let n = sorted.len();
    if n == 0 {
        return None;
    }
    let rank = (q.clamp(0.0, 1.0) * n as f64).ceil() as usize;
    Some(sorted[rank.clamp(1, n) - 1])
}

#[cfg(test)]
mod tests {
    use super::quantile;

    #[test]
    fn nearest_rank() {
        let v: Vec<u32> = (1..=100).collect();
        assert_eq!(quantile(&v, 0.5), Some(50));
        assert_eq!(quantile(&v, 0.99), Some(99));
        assert_eq!(quantile(&v, 0.995), Some(100));
        assert_eq!(quantile(&v, 1.0), Some(100));
        assert_eq!(quantile(&v, 0.0), Some(1));
        assert_eq!(quantile(&[7], 0.3), Some(7));
        assert_eq!(quantile::<u32>(&[], 0.5), None);
        // four samples: the median is the second (rank ⌈2⌉), not an interpolation
        assert_eq!(quantile(&[1.0, 2.0, 3.0, 4.0], 0.5), Some(2.0));
        assert_eq!(quantile(&[1.0, 2.0, 3.0, 4.0], 0.51), Some(3.0));
    }
}
