//! Per-robot clock estimation from NTP-style exchanges.
//!
//! Each exchange gives t1 (server send), t2 (robot receive), t3 (robot send), t4 (server
//! receive). Its offset sample `((t2 − t1) + (t3 − t4)) / 2` is exact when the two directions
//! take equally long, and wrong by at most half the round trip `(t4 − t1) − (t3 − t2)`
//! otherwise; so the estimator keeps the exchanges with the smallest round trips (min-RTT
//! selection) and fits `offset(t) = a + b·(t − t_ref)` through them by least squares, `b`
//! being the drift.
//!
//! A clock that steps (an NTP correction, a reset RTC) makes every later exchange disagree
//! with the fit by far more than its round trip allows. One such exchange is set aside as a
//! suspect (a single delayed or corrupted answer must not throw the estimate away); a second
//! consecutive one that agrees with the first is a step: the window restarts from the two, so
//! the estimate follows the step one exchange interval after it is seen.

use std::collections::VecDeque;

use serde::Serialize;

/// One NTP-style exchange, ns. t1 and t4 in the server clock, t2 and t3 in the robot's.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Exchange {
    /// Server send.
    pub t1: i64,
    /// Robot receive.
    pub t2: i64,
    /// Robot send.
    pub t3: i64,
    /// Server receive.
    pub t4: i64,
}

impl Exchange {
    /// Robot clock minus server clock, assuming a symmetric path.
    pub fn offset_ns(&self) -> f64 {
        ((self.t2 - self.t1) as f64 + (self.t3 - self.t4) as f64) / 2.0
    }
    /// Network round trip excluding the robot's turnaround.
    pub fn rtt_ns(&self) -> i64 {
        (self.t4 - self.t1) - (self.t3 - self.t2)
    }
    fn midpoint_ns(&self) -> i64 {
        self.t1 + (self.t4 - self.t1) / 2
    }
}

/// Estimator settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClockSyncConfig {
    /// Exchanges remembered (the fit window).
    pub window: usize,
    /// Share of the window with the smallest round trips that the fit uses.
    pub keep_fraction: f64,
    /// Smallest disagreement with the fit, beyond half the exchange's round trip, that counts
    /// as a clock step, ns.
    pub step_threshold_ns: i64,
}

impl Default for ClockSyncConfig {
    fn default() -> Self {
        ClockSyncConfig { window: 64, keep_fraction: 0.5, step_threshold_ns: 2_000_000 }
    }
}

/// What one exchange did to the estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ExchangeOutcome {
    /// Added to the fit.
    Used,
    /// Impossible timestamps (negative round trip): ignored.
    Ignored,
    /// Disagrees with the fit: held back until the next exchange confirms or refutes it.
    Suspect,
    /// The second disagreeing exchange in a row: the clock stepped by about `by_ns`, and the
    /// estimate now starts over from the two.
    Stepped {
        /// Offset after minus offset before, ns.
        by_ns: f64,
    },
}

/// The current estimate of one robot's clock.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ClockEstimate {
    /// Offset (robot − server) at `reference_ns`, ns.
    pub offset_ns: f64,
    /// Drift, ppm (robot clock rate minus 1, × 10⁶).
    pub drift_ppm: f64,
    /// Server time the offset refers to.
    pub reference_ns: i64,
    /// RMS residual of the selected exchanges around the fit, ns.
    pub residual_ns: f64,
    /// Smallest round trip seen in the window, ns.
    pub min_rtt_ns: i64,
    /// Exchanges the fit used.
    pub samples: usize,
}

impl ClockEstimate {
    /// Offset at server time `server_ns`.
    pub fn offset_at(&self, server_ns: i64) -> f64 {
        self.offset_ns + self.drift_ppm * 1e-6 * (server_ns - self.reference_ns) as f64
    }

    /// Server time at which the robot clock reads `robot_ns`.
    pub fn to_server_ns(&self, robot_ns: i64) -> i64 {
        // robot = server + offset + drift·(server − ref)  ⇒  solve for server
        let b = self.drift_ppm * 1e-6;
        let server = (robot_ns as f64 - self.offset_ns + b * self.reference_ns as f64) / (1.0 + b);
        server.round() as i64
    }
}

/// Clock estimator of one robot.
#[derive(Debug, Clone)]
pub struct ClockSync {
    config: ClockSyncConfig,
    exchanges: VecDeque<Exchange>,
    estimate: Option<ClockEstimate>,
    /// An exchange that disagreed with the fit, waiting for the next one.
    suspect: Option<Exchange>,
}

impl ClockSync {
    /// An estimator with no exchanges yet.
    pub fn new(config: ClockSyncConfig) -> Self {
        ClockSync { config, exchanges: VecDeque::with_capacity(config.window), estimate: None, suspect: None }
    }

    /// Adds an exchange and refits, or recognises a step (see the module documentation).
    /// Exchanges with a negative round trip (impossible unless a clock jumped mid-exchange)
    /// are ignored.
    pub fn handle_exchange(&mut self, e: Exchange) -> ExchangeOutcome {
        if e.rtt_ns() < 0 || e.t4 < e.t1 || e.t3 < e.t2 {
            return ExchangeOutcome::Ignored;
        }
        let disagreement = |offset_ns: f64, reference: f64| (offset_ns - reference).abs();
        if let Some(est) = self.estimate {
            let bound = e.rtt_ns() as f64 / 2.0 + (self.config.step_threshold_ns as f64).max(4.0 * est.residual_ns);
            let off = disagreement(e.offset_ns(), est.offset_at(e.midpoint_ns()));
            if off > bound {
                let confirmed = self.suspect.is_some_and(|s| {
                    let both = (s.rtt_ns() + e.rtt_ns()) as f64 / 2.0 + self.config.step_threshold_ns as f64;
                    disagreement(s.offset_ns(), e.offset_ns()) <= both
                });
                return match self.suspect.replace(e) {
                    Some(first) if confirmed => {
                        let by_ns = e.offset_ns() - est.offset_at(e.midpoint_ns());
                        self.exchanges.clear();
                        self.exchanges.extend([first, e]);
                        self.suspect = None;
                        self.estimate = self.fit();
                        ExchangeOutcome::Stepped { by_ns }
                    }
                    _ => ExchangeOutcome::Suspect,
                };
            }
        }
        self.suspect = None;
        if self.exchanges.len() == self.config.window {
            self.exchanges.pop_front();
        }
        self.exchanges.push_back(e);
        self.estimate = self.fit();
        ExchangeOutcome::Used
    }

    /// The current estimate, once there is at least one exchange.
    pub fn estimate(&self) -> Option<&ClockEstimate> {
        self.estimate.as_ref()
    }

    fn fit(&self) -> Option<ClockEstimate> {
        let mut by_rtt: Vec<&Exchange> = self.exchanges.iter().collect();
        by_rtt.sort_by_key(|e| e.rtt_ns());
        let keep = ((by_rtt.len() as f64 * self.config.keep_fraction).ceil() as usize).clamp(1, by_rtt.len());
        let chosen = &by_rtt[..keep];
        let min_rtt_ns = chosen.first()?.rtt_ns();
        let reference_ns = self.exchanges.back()?.midpoint_ns();
        let xs: Vec<f64> = chosen.iter().map(|e| (e.midpoint_ns() - reference_ns) as f64).collect();
        let ys: Vec<f64> = chosen.iter().map(|e| e.offset_ns()).collect();
        let n = xs.len() as f64;
        let (mx, my) = (xs.iter().sum::<f64>() / n, ys.iter().sum::<f64>() / n);
        let sxx: f64 = xs.iter().map(|x| (x - mx) * (x - mx)).sum();
        let sxy: f64 = xs.iter().zip(&ys).map(|(x, y)| (x - mx) * (y - my)).sum();
        // a drift needs time spread: below 1 s of spread, fit the offset alone
        let spread_s = sxx.sqrt() / 1e9 / n.sqrt();
        let slope = if chosen.len() >= 3 && spread_s > 0.2 { sxy / sxx } else { 0.0 };
        let offset_ns = my - slope * mx;
        let residual_ns =
            (xs.iter().zip(&ys).map(|(x, y)| (y - (offset_ns + slope * x)).powi(2)).sum::<f64>() / n).sqrt();
        Some(ClockEstimate {
            offset_ns,
            drift_ppm: slope * 1e6,
            reference_ns,
            residual_ns,
            min_rtt_ns,
            samples: chosen.len(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A robot clock with offset and drift, and a network with the given one-way delays.
    fn exchange(t1: i64, offset_ns: f64, drift_ppm: f64, up_ns: i64, down_ns: i64) -> Exchange {
        let robot = |server: i64| server + (offset_ns + drift_ppm * 1e-6 * server as f64) as i64;
        let t2 = robot(t1 + up_ns);
        let t3 = t2 + 20_000; // 20 µs turnaround
        let server_t3 = t1 + up_ns + 20_000;
        Exchange { t1, t2, t3, t4: server_t3 + down_ns }
    }

    #[test]
    fn symmetric_exchanges_recover_offset_and_drift() {
        let mut c = ClockSync::new(ClockSyncConfig::default());
        for k in 0..50 {
            let t1 = 1_000_000_000 + k * 100_000_000;
            assert_eq!(c.handle_exchange(exchange(t1, 300e6, 50.0, 100_000, 100_000)), ExchangeOutcome::Used);
        }
        let e = c.estimate().unwrap();
        let truth_at = |s: i64| 300e6 + 50e-6 * s as f64;
        assert!((e.offset_at(5_000_000_000) - truth_at(5_000_000_000)).abs() < 2_000.0, "{e:?}");
        assert!((e.drift_ppm - 50.0).abs() < 1.0, "{e:?}");
        let robot = (5_000_000_000.0 + truth_at(5_000_000_000)) as i64;
        assert!((e.to_server_ns(robot) - 5_000_000_000).abs() < 2_000);
    }

    #[test]
    fn min_rtt_selection_ignores_delayed_exchanges() {
        let mut c = ClockSync::new(ClockSyncConfig::default());
        for k in 0..40 {
            // every other exchange is delayed 5 ms on the way back: a 2.5 ms error if used
            let down = if k % 2 == 0 { 100_000 } else { 5_000_000 };
            c.handle_exchange(exchange(k * 50_000_000, -120e6, 0.0, 100_000, down));
        }
        let e = c.estimate().unwrap();
        assert!((e.offset_at(0) + 120e6).abs() < 10_000.0, "{e:?}");
        assert_eq!(e.min_rtt_ns, 200_000);
    }

    #[test]
    fn impossible_exchanges_are_ignored() {
        let mut c = ClockSync::new(ClockSyncConfig::default());
        assert_eq!(c.handle_exchange(Exchange { t1: 10, t2: 0, t3: 100, t4: 20 }), ExchangeOutcome::Ignored);
        assert!(c.estimate().is_none());
    }

    #[test]
    fn a_step_is_followed_after_two_exchanges_and_one_outlier_is_not() {
        let mut c = ClockSync::new(ClockSyncConfig::default());
        let interval = 100_000_000;
        for k in 0..20 {
            c.handle_exchange(exchange(k * interval, 40e6, 20.0, 100_000, 100_000));
        }
        // one answer delayed 30 ms on the way back: an outlier, set aside, the fit untouched
        assert_eq!(
            c.handle_exchange(exchange(20 * interval, 40e6, 20.0, 100_000, 30_000_000)),
            ExchangeOutcome::Used,
            "its round trip explains the disagreement"
        );
        let before = *c.estimate().unwrap();
        let corrupt = Exchange {
            t2: exchange(21 * interval, 40e6, 20.0, 100_000, 100_000).t2 + 1_000_000_000,
            ..exchange(21 * interval, 40e6, 20.0, 100_000, 100_000)
        };
        let corrupt = Exchange { t3: corrupt.t2 + 20_000, ..corrupt };
        assert_eq!(c.handle_exchange(corrupt), ExchangeOutcome::Suspect);
        assert_eq!(c.handle_exchange(exchange(22 * interval, 40e6, 20.0, 100_000, 100_000)), ExchangeOutcome::Used);
        assert!((c.estimate().unwrap().offset_at(0) - before.offset_at(0)).abs() < 1_000.0);
        // the clock steps back 5 s: the second exchange after the step confirms it
        let stepped = |k: i64| exchange(k * interval, 40e6 - 5e9, 20.0, 100_000, 100_000);
        assert_eq!(c.handle_exchange(stepped(23)), ExchangeOutcome::Suspect);
        match c.handle_exchange(stepped(24)) {
            ExchangeOutcome::Stepped { by_ns } => assert!((by_ns + 5e9).abs() < 1e6, "{by_ns}"),
            other => panic!("{other:?}"),
        }
        let e = c.estimate().unwrap();
        let truth = 40e6 - 5e9 + 20e-6 * (24 * interval) as f64;
        assert!((e.offset_at(24 * interval) - truth).abs() < 10_000.0, "{e:?}");
        assert_eq!(c.handle_exchange(stepped(25)), ExchangeOutcome::Used);
    }
}
