use std::collections::VecDeque;

use crate::Histogram;

/// Percentiles of one latency, ns, all over the same samples (a window, or all time).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Percentiles {
    /// Samples these figures are over.
    pub count: u64,
    /// Median.
    pub p50_ns: u64,
    /// 90th percentile.
    pub p90_ns: u64,
    /// 99th percentile.
    pub p99_ns: u64,
    /// 99.9th percentile.
    pub p999_ns: u64,
    /// Largest.
    pub max_ns: u64,
}

/// One latency: the samples of the last `window_ns` (by observation time, at most
/// `max_samples` of them) and an all-time histogram.
#[derive(Debug, Clone)]
pub struct LatencyStats {
    /// (observed at, ns), oldest first.
    window: VecDeque<(i64, u64)>,
    window_ns: i64,
    max_samples: usize,
    all_time: Histogram,
}

impl LatencyStats {
    /// The window the live figures of the server and the agents are over.
    pub const DEFAULT_WINDOW_NS: i64 = 10_000_000_000;
    /// Samples a default window keeps at the most (memory stays flat under a flood).
    pub const DEFAULT_MAX_SAMPLES: usize = 65_536;

    /// A window of `window_ns` holding at most `max_samples`.
    pub fn new(window_ns: i64, max_samples: usize) -> Self {
        LatencyStats {
            window: VecDeque::new(),
            window_ns: window_ns.max(1),
            max_samples: max_samples.max(1),
            all_time: Histogram::default(),
        }
    }

    /// Records `ns` observed at `at_ns` (negative values, from clock estimation noise, count
    /// as 0).
    pub fn record(&mut self, at_ns: i64, ns: i64) {
        let v = ns.max(0) as u64;
        if self.window.len() == self.max_samples {
            self.window.pop_front();
        }
        self.window.push_back((at_ns, v));
        self.all_time.record(v);
        self.expire(at_ns);
    }

    /// Adds `other`'s samples: all of them to the all-time figures; to the window those its
    /// time span keeps (the newest, up to its sample limit, within its span of the newest).
    pub fn merge(&mut self, other: &LatencyStats) {
        self.all_time.merge(&other.all_time);
        let mut window: Vec<(i64, u64)> = self.window.iter().chain(&other.window).copied().collect();
        window.sort_by_key(|(at, _)| *at);
        let keep = window.len().saturating_sub(self.max_samples);
        self.window = window.into_iter().skip(keep).collect();
        if let Some(&(newest, _)) = self.window.back() {
            self.expire(newest);
        }
    }

    fn expire(&mut self, now_ns: i64) {
        while self.window.front().is_some_and(|(at, _)| *at < now_ns - self.window_ns) {
            self.window.pop_front();
        }
    }

    /// Percentiles of the samples observed in the window ending at `now_ns`.
    pub fn window(&self, now_ns: i64) -> Percentiles {
        let mut v: Vec<u64> =
            self.window.iter().filter(|(at, _)| *at >= now_ns - self.window_ns).map(|(_, v)| *v).collect();
        v.sort_unstable();
        let at = |q: f64| crate::quantile(&v, q).unwrap_or(0);
        Percentiles {
            count: v.len() as u64,
            p50_ns: at(0.5),
            p90_ns: at(0.9),
            p99_ns: at(0.99),
            p999_ns: at(0.999),
            max_ns: at(1.0),
        }
    }

    /// Percentiles of every sample ever recorded (within the histogram's bucket error; count
    /// and maximum exact).
    pub fn all_time(&self) -> Percentiles {
        let h = &self.all_time;
        let at = |q: f64| h.quantile(q).unwrap_or(0);
        Percentiles {
            count: h.count(),
            p50_ns: at(0.5),
            p90_ns: at(0.9),
            p99_ns: at(0.99),
            p999_ns: at(0.999),
            max_ns: h.max(),
        }
    }
}

impl Default for LatencyStats {
    fn default() -> Self {
        LatencyStats::new(LatencyStats::DEFAULT_WINDOW_NS, LatencyStats::DEFAULT_MAX_SAMPLES)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merged_stats_are_the_stats_of_all_samples() {
        let (mut a, mut b, mut all) = (LatencyStats::default(), LatencyStats::default(), LatencyStats::default());
        for i in 0..1000i64 {
            let (at, v) = (i * 1_000_000, (i * 7919) % 5000);
            if i % 3 == 0 {
                a.record(at, v)
            } else {
                b.record(at, v)
            }
            all.record(at, v);
        }
        a.merge(&b);
        assert_eq!(a.all_time(), all.all_time());
        assert_eq!(a.window(999_000_000), all.window(999_000_000));
    }

    const S: i64 = 1_000_000_000;

    #[test]
    fn the_window_is_by_time_and_all_time_keeps_everything() {
        let mut s = LatencyStats::new(10 * S, 1000);
        for i in 1..=100 {
            s.record(i * S / 100, i); // 100 samples within the first second
        }
        let w = s.window(S);
        assert_eq!((w.count, w.p50_ns, w.p90_ns, w.p99_ns, w.max_ns), (100, 50, 90, 99, 100));
        // an outage: 5 s samples, then normal again; 11 s later the window has forgotten it
        s.record(2 * S, 5 * S);
        assert_eq!(s.window(2 * S).max_ns, (5 * S) as u64);
        for i in 0..10 {
            s.record(13 * S + i, 7);
        }
        let w = s.window(13 * S + 10);
        assert_eq!((w.count, w.p99_ns, w.max_ns), (10, 7, 7), "the window forgets");
        let all = s.all_time();
        assert_eq!((all.count, all.max_ns), (111, (5 * S) as u64), "all time does not");
        // the median of all 111: 1..=100, ten 7s and the outage's 5 s
        assert_eq!(all.p50_ns, 46);
        s.record(14 * S, -5);
        assert_eq!(s.window(14 * S).p50_ns, 7);
        assert_eq!(LatencyStats::default().window(0), Percentiles::default());
    }

    #[test]
    fn a_flood_keeps_at_most_max_samples() {
        let mut s = LatencyStats::new(10 * S, 64);
        for i in 0..10_000 {
            s.record(i, i);
        }
        assert_eq!(s.window(10_000).count, 64);
        assert_eq!(s.all_time().count, 10_000);
    }
}
