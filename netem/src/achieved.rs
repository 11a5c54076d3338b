//! What a profile delivers, not only what it configures: one direction driven in virtual time
//! with steady traffic, its one-way delays summarised twice — as drawn (packets free to
//! overtake) and as delivered (the profile's own ordering). With in-order delivery a late
//! packet holds back the ones behind it, so the delivered mean rises and the spread shrinks
//! (N(2, 0.5) ms at 1 kHz is delivered with a larger mean and a smaller sd); the two side by
//! side show by how much.

use serde::Serialize;

use crate::link::{Link, Packet};
use crate::profile::{DirectionProfile, ProfileError};

/// Steady traffic to measure with.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Traffic {
    /// Datagrams per second.
    pub rate_hz: f64,
    /// Bytes per datagram.
    pub bytes: usize,
    /// Datagrams sent.
    pub packets: usize,
}

impl Default for Traffic {
    /// 1 kHz of 200-byte datagrams, 100 000 of them.
    fn default() -> Self {
        Traffic { rate_hz: 1000.0, bytes: 200, packets: 100_000 }
    }
}

/// A delay distribution's summary, ms.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct DelaySummary {
    /// Mean.
    pub mean_ms: f64,
    /// Standard deviation.
    pub sd_ms: f64,
    /// Median.
    pub p50_ms: f64,
    /// 99th percentile.
    pub p99_ms: f64,
    /// 99.9th percentile.
    pub p999_ms: f64,
    /// Fraction of datagrams that never arrived.
    pub loss: f64,
}

/// One direction's drawn and delivered delays under the same traffic and seed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Achieved {
    /// Packets free to overtake: the delays the profile draws.
    pub drawn: DelaySummary,
    /// With the profile's ordering: what a receiver sees.
    pub delivered: DelaySummary,
}

/// Measures `profile` under `traffic` (seeded, deterministic).
pub fn achieved(profile: &DirectionProfile, traffic: Traffic, seed: u64) -> Result<Achieved, ProfileError> {
    let free = DirectionProfile { reorder: true, ..profile.clone() };
    Ok(Achieved { drawn: summarise(free, traffic, seed)?, delivered: summarise(profile.clone(), traffic, seed)? })
}

fn summarise(profile: DirectionProfile, traffic: Traffic, seed: u64) -> Result<DelaySummary, ProfileError> {
    let mut link = Link::new(profile, seed)?;
    let gap_ns = (1e9 / traffic.rate_hz.max(1e-3)).round().max(1.0) as i64;
    let mut first_arrival_ns: Vec<Option<i64>> = vec![None; traffic.packets];
    let deliver_until = |link: &mut Link, t: i64, arrivals: &mut Vec<Option<i64>>| {
        while let Some(due) = link.poll_timeout().filter(|&d| d <= t) {
            while let Some(p) = link.poll_transmit(due) {
                // the packet's index rides in its flow id; a duplicate's second copy is ignored
                arrivals[p.flow as usize].get_or_insert(due);
            }
        }
    };
    for i in 0..traffic.packets {
        let now = i as i64 * gap_ns;
        deliver_until(&mut link, now, &mut first_arrival_ns);
        link.send(now, Packet { bytes: vec![0; traffic.bytes], flow: i as u32 });
    }
    deliver_until(&mut link, i64::MAX, &mut first_arrival_ns);
    let mut delays_ms: Vec<f64> = first_arrival_ns
        .iter()
        .enumerate()
        .filter_map(|(i, at)| at.map(|at| (at - i as i64 * gap_ns) as f64 / 1e6))
        .collect();
    let loss = 1.0 - delays_ms.len() as f64 / traffic.packets.max(1) as f64;
    if delays_ms.is_empty() {
        return Ok(DelaySummary { loss, ..Default::default() });
    }
    delays_ms.sort_by(f64::total_cmp);
    let n = delays_ms.len() as f64;
    let mean_ms = delays_ms.iter().sum::<f64>() / n;
    let sd_ms = (delays_ms.iter().map(|d| (d - mean_ms).powi(2)).sum::<f64>() / n).sqrt();
    let q = |p: f64| delays_ms[((p * n).ceil() as usize).clamp(1, delays_ms.len()) - 1];
    Ok(DelaySummary { mean_ms, sd_ms, p50_ms: q(0.5), p99_ms: q(0.99), p999_ms: q(0.999), loss })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::profile::{Jitter, JitterDistribution};

    #[test]
    fn in_order_delivery_raises_the_mean_and_narrows_the_spread() {
        let p = DirectionProfile {
            delay_ms: 2.0,
            jitter: Jitter { distribution: JitterDistribution::Normal, jitter_ms: 0.5, ..Default::default() },
            ..Default::default()
        };
        let a = achieved(&p, Traffic::default(), 1).unwrap();
        assert!((a.drawn.mean_ms - 2.0).abs() < 0.01 && (a.drawn.sd_ms - 0.5).abs() < 0.01, "{:?}", a.drawn);
        // measured: 2.026 ± 0.473 ms delivered at 1 kHz
        assert!(a.delivered.mean_ms > a.drawn.mean_ms + 0.015, "{a:?}");
        assert!(a.delivered.sd_ms < a.drawn.sd_ms - 0.015, "{a:?}");
        assert_eq!(a.delivered.loss, 0.0);
        // at a rate far below the jitter's reach, order costs nothing
        let slow = achieved(&p, Traffic { rate_hz: 50.0, packets: 20_000, ..Traffic::default() }, 1).unwrap();
        assert_eq!(slow.drawn, slow.delivered);
    }

    #[test]
    fn losses_are_counted_and_a_bad_profile_is_refused() {
        let lossy = DirectionProfile { loss: crate::profile::Loss::Bernoulli { p: 0.1 }, ..Default::default() };
        let a = achieved(&lossy, Traffic::default(), 2).unwrap();
        assert!((a.delivered.loss - 0.1).abs() < 0.005, "{a:?}");
        let all = DirectionProfile { loss: crate::profile::Loss::Bernoulli { p: 1.0 }, ..Default::default() };
        assert_eq!(achieved(&all, Traffic::default(), 2).unwrap().delivered.loss, 1.0);
        let bad = DirectionProfile { delay_ms: f64::NAN, ..Default::default() };
        assert_eq!(achieved(&bad, Traffic::default(), 2).unwrap_err().field, "delay_ms");
    }
}
