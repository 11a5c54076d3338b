//! Latency statistics over a bounded window: memory stays flat however long the server runs.

use std::collections::VecDeque;

/// The element at rank ⌊q·n⌋ of an ascending slice (the last for q = 1), or `None` when empty.
pub fn quantile_floor<T: Copy>(sorted: &[T], q: f64) -> Option<T> {
    sorted.get(((q * sorted.len() as f64) as usize).min(sorted.len().checked_sub(1)?)).copied()
}

/// Percentiles of one latency, ns.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Percentiles {
    /// Samples ever recorded.
    pub count: u64,
    /// Median of the window.
    pub p50_ns: u64,
    /// 90th percentile.
    pub p90_ns: u64,
    /// 99th percentile.
    pub p99_ns: u64,
    /// 99.9th percentile.
    pub p999_ns: u64,
    /// Largest ever.
    pub max_ns: u64,
}

/// The last `capacity` samples of a latency plus all-time count and maximum.
#[derive(Debug, Clone)]
pub struct LatencyStats {
    window: VecDeque<u64>,
    capacity: usize,
    count: u64,
    max_ns: u64,
}

impl LatencyStats {
    /// Keeps the newest `capacity` samples.
    pub fn new(capacity: usize) -> Self {
        LatencyStats {
            window: VecDeque::with_capacity(capacity.min(1 << 16)),
            capacity: capacity.max(1),
            count: 0,
            max_ns: 0,
        }
    }

    /// Records one sample (negative values, from clock estimation noise, count as 0).
    pub fn record(&mut self, ns: i64) {
        let v = ns.max(0) as u64;
        if self.window.len() == self.capacity {
            self.window.pop_front();
        }
        self.window.push_back(v);
        self.count += 1;
        self.max_ns = self.max_ns.max(v);
    }

    /// Percentiles of the window (nearest rank).
    pub fn percentiles(&self) -> Percentiles {
        let mut v: Vec<u64> = self.window.iter().copied().collect();
        v.sort_unstable();
        let at =
            |q: f64| if v.is_empty() { 0 } else { v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1] };
        Percentiles {
            count: self.count,
            p50_ns: at(0.5),
            p90_ns: at(0.9),
            p99_ns: at(0.99),
            p999_ns: at(0.999),
            max_ns: self.max_ns,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_by_nearest_rank_over_the_window() {
        let mut s = LatencyStats::new(100);
        for v in 1..=100 {
            s.record(v);
        }
        let p = s.percentiles();
        assert_eq!((p.p50_ns, p.p90_ns, p.p99_ns, p.max_ns, p.count), (50, 90, 99, 100, 100));
        for _ in 0..100 {
            s.record(7);
        }
        let p = s.percentiles();
        assert_eq!((p.p99_ns, p.max_ns, p.count), (7, 100, 200), "window forgets, max and count do not");
        s.record(-5);
        assert_eq!(s.percentiles().p50_ns, 7);
    }
}

/// Confusion counts, occupied = positive.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Confusion {
    /// Unoccupied, predicted unoccupied.
    pub tn: u64,
    /// Unoccupied, predicted occupied.
    pub fp: u64,
    /// Occupied, predicted unoccupied.
    pub fn_: u64,
    /// Occupied, predicted occupied.
    pub tp: u64,
}

impl Confusion {
    /// Counts one prediction.
    pub fn add(&mut self, truth: bool, predicted: bool) {
        match (truth, predicted) {
            (false, false) => self.tn += 1,
            (false, true) => self.fp += 1,
            (true, false) => self.fn_ += 1,
            (true, true) => self.tp += 1,
        }
    }

    fn ratio(a: u64, b: u64) -> f64 {
        if b == 0 {
            0.0
        } else {
            a as f64 / b as f64
        }
    }

    /// (TP + TN) / all.
    pub fn accuracy(&self) -> f64 {
        Confusion::ratio(self.tp + self.tn, self.tp + self.tn + self.fp + self.fn_)
    }

    /// TP / (TP + FP) (0 when nothing is predicted occupied).
    pub fn precision(&self) -> f64 {
        Confusion::ratio(self.tp, self.tp + self.fp)
    }

    /// TP / (TP + FN).
    pub fn recall(&self) -> f64 {
        Confusion::ratio(self.tp, self.tp + self.fn_)
    }

    /// Harmonic mean of precision and recall.
    pub fn f1(&self) -> f64 {
        Confusion::ratio(2 * self.tp, 2 * self.tp + self.fp + self.fn_)
    }
}
