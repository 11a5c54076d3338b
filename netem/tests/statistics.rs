//! The link model against analytic values: ≥ 10⁶ packets in simulated time, fixed seeds.

use netem::link::{Fate, Link, Packet};
use netem::profile::{DirectionProfile, Jitter, JitterDistribution, Loss, Outage, RateAccounting};

const MS: i64 = 1_000_000;

fn packet(bytes: usize) -> Packet {
    Packet { bytes: vec![0; bytes], flow: 0 }
}

/// Sends `n` packets every `spacing_ns`, draining as it goes; returns each packet's fate.
fn run(profile: DirectionProfile, n: usize, spacing_ns: i64, bytes: usize, seed: u64) -> (Vec<Fate>, Link) {
    let mut link = Link::new(profile, seed).unwrap();
    let mut fates = Vec::with_capacity(n);
    for i in 0..n {
        let now = i as i64 * spacing_ns;
        fates.push(link.send(now, packet(bytes)));
        while link.poll_transmit(now).is_some() {}
    }
    (fates, link)
}

fn loss_and_mean_burst(fates: &[Fate]) -> (f64, f64) {
    let lost: Vec<bool> = fates.iter().map(|f| *f == Fate::Lost).collect();
    let n_lost = lost.iter().filter(|l| **l).count();
    let bursts = lost.windows(2).filter(|w| w[1] && !w[0]).count() + usize::from(lost[0]);
    (n_lost as f64 / fates.len() as f64, n_lost as f64 / bursts.max(1) as f64)
}

fn within(measured: f64, expected: f64, rel: f64) -> bool {
    ((measured - expected) / expected).abs() <= rel
}

#[test]
fn bernoulli_loss_rate_and_burst_length() {
    let p = 0.01;
    let profile = DirectionProfile { loss: Loss::Bernoulli { p }, ..Default::default() };
    let (fates, _) = run(profile, 1_000_000, 100_000, 100, 1);
    let (rate, burst) = loss_and_mean_burst(&fates);
    assert!(within(rate, p, 0.05), "loss {rate}");
    assert!(within(burst, 1.0 / (1.0 - p), 0.05), "burst {burst}");
}

#[test]
fn gilbert_elliott_matches_the_chain_and_ignores_the_traffic_rate() {
    let (p, r) = (0.01, 0.25);
    let loss = Loss::GilbertElliott { p, r, one_minus_h: 1.0, one_minus_k: 0.0, slot_ms: 1.0 };
    let profile = DirectionProfile { loss, ..Default::default() };
    // one packet per slot: the per-packet chain exactly
    let (fates, _) = run(profile.clone(), 1_000_000, MS, 100, 2);
    let (rate, burst) = loss_and_mean_burst(&fates);
    assert!(within(rate, p / (p + r), 0.05), "loss {rate} vs {}", p / (p + r));
    assert!(within(burst, 1.0 / r, 0.05), "burst {burst} vs {}", 1.0 / r);
    // twice the traffic: same loss rate, bursts twice as many packets (they last as long)
    let (fates, _) = run(profile, 1_000_000, MS / 2, 100, 3);
    let (rate, burst) = loss_and_mean_burst(&fates);
    assert!(within(rate, p / (p + r), 0.05), "loss at 2 kpkt/s {rate}");
    assert!(within(burst, 2.0 / r, 0.05), "burst at 2 kpkt/s {burst}");
}

#[test]
fn gilbert_elliott_with_partial_losses() {
    let (p, r, h1, k1) = (0.05, 0.2, 0.6, 0.02);
    let profile = DirectionProfile {
        loss: Loss::GilbertElliott { p, r, one_minus_h: h1, one_minus_k: k1, slot_ms: 1.0 },
        ..Default::default()
    };
    let (fates, _) = run(profile, 1_000_000, MS, 100, 4);
    let (rate, _) = loss_and_mean_burst(&fates);
    let pi_bad = p / (p + r);
    let expected = pi_bad * h1 + (1.0 - pi_bad) * k1;
    assert!(within(rate, expected, 0.05), "loss {rate} vs {expected}");
}

/// Delay of every delivered packet, ms (order not preserved, so no queueing effect).
fn delays_ms(jitter: Jitter) -> Vec<f64> {
    let profile = DirectionProfile { delay_ms: 1.0, jitter, reorder: true, ..Default::default() };
    let (fates, _) = run(profile, 1_000_000, 100_000, 100, 5);
    fates
        .iter()
        .enumerate()
        .filter_map(|(i, f)| match f {
            Fate::Scheduled(at) => Some((at - i as i64 * 100_000) as f64 / 1e6),
            _ => None,
        })
        .collect()
}

fn mean_sd(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    (m, (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt())
}

#[test]
fn delay_mean_and_spread_per_distribution() {
    for (distribution, sd) in [
        (JitterDistribution::Normal, 0.2),
        (JitterDistribution::Uniform, 0.2 / 3f64.sqrt()),
        (JitterDistribution::Pareto, 0.2),
        (JitterDistribution::ParetoNormal, 0.2),
    ] {
        let d = delays_ms(Jitter { distribution, jitter_ms: 0.2, correlation: 0.0, ..Default::default() });
        let (m, s) = mean_sd(&d);
        assert!(within(m, 1.0, 0.05), "{distribution:?}: mean {m}");
        assert!(within(s, sd, 0.05), "{distribution:?}: sd {s} vs {sd}");
    }
    let d = delays_ms(Jitter::default());
    assert!(d.iter().all(|x| (x - 1.0).abs() < 1e-9), "no jitter: exactly the base delay");
}

#[test]
fn correlated_jitter_keeps_its_spread() {
    let d = delays_ms(Jitter {
        distribution: JitterDistribution::Normal,
        jitter_ms: 0.2,
        correlation: 0.9,
        ..Default::default()
    });
    let (m, s) = mean_sd(&d);
    assert!(within(m, 1.0, 0.05) && within(s, 0.2, 0.05), "mean {m}, sd {s}");
    let lag1 = d.windows(2).map(|w| (w[0] - m) * (w[1] - m)).sum::<f64>() / (d.len() as f64 * s * s);
    assert!((lag1 - 0.9).abs() < 0.02, "lag-1 correlation {lag1}");
}

#[test]
fn rate_limit_throughput_and_tail_drop() {
    // 10 Mbit/s, 1250-byte packets (1 ms each), offered at twice the rate
    let profile = DirectionProfile { rate_mbps: Some(10.0), queue_bytes: 50 * 1250, ..Default::default() };
    let mut link = Link::new(profile, 6).unwrap();
    let (mut delivered_bytes, mut first, mut last) = (0usize, None, 0i64);
    let n = 1_000_000;
    for i in 0..n {
        let now = i as i64 * MS / 2;
        link.send(now, packet(1250));
        while let Some(p) = link.poll_transmit(now) {
            delivered_bytes += p.bytes.len();
            first.get_or_insert(now);
            last = now;
        }
    }
    let seconds = (last - first.unwrap()) as f64 / 1e9;
    let mbps = delivered_bytes as f64 * 8.0 / seconds / 1e6;
    assert!(within(mbps, 10.0, 0.02), "throughput {mbps} Mbit/s");
    let s = link.stats();
    assert!(within(s.queue_drops as f64, n as f64 / 2.0, 0.02), "about half tail-dropped: {}", s.queue_drops);
}

#[test]
fn queueing_delay_is_bounded_by_the_queue() {
    let profile =
        DirectionProfile { rate_mbps: Some(10.0), queue_bytes: 10 * 1250, delay_ms: 2.0, ..Default::default() };
    let (fates, _) = run(profile, 10_000, MS / 4, 1250, 7);
    let worst = fates
        .iter()
        .enumerate()
        .filter_map(|(i, f)| match f {
            Fate::Scheduled(at) => Some(at - i as i64 * MS / 4),
            _ => None,
        })
        .max()
        .unwrap();
    // ≤ 10 packets ahead, 1 ms each, plus 2 ms base delay
    assert!(worst <= 12 * MS + 1, "worst delay {} ms", worst as f64 / 1e6);
}

#[test]
fn outages_duplicates_and_ordering() {
    let outage = Outage { start_ms: 100.0, duration_ms: 100.0, period_ms: Some(1000.0) };
    let profile = DirectionProfile { outages: vec![outage], duplicate: 0.01, ..Default::default() };
    let (_, link) = run(profile, 1_000_000, MS / 10, 100, 8);
    let s = link.stats();
    assert!(within(s.outage_drops as f64, 100_000.0, 0.01), "10 % of the time dark: {}", s.outage_drops);
    assert!(within(s.duplicated as f64, 0.01 * 900_000.0, 0.05), "duplicates {}", s.duplicated);
    assert_eq!(s.delivered, s.sent - s.outage_drops + s.duplicated);

    // jitter larger than the spacing: order kept unless reordering is allowed
    for reorder in [false, true] {
        let jitter = Jitter {
            distribution: JitterDistribution::Uniform,
            jitter_ms: 1.0,
            correlation: 0.0,
            ..Default::default()
        };
        let profile = DirectionProfile { delay_ms: 2.0, jitter, reorder, ..Default::default() };
        let mut link = Link::new(profile, 9).unwrap();
        let mut got = Vec::new();
        for i in 0..20_000u32 {
            let now = i64::from(i) * MS / 10;
            link.send(now, Packet { bytes: i.to_le_bytes().to_vec(), flow: 0 });
            while let Some(p) = link.poll_transmit(now) {
                got.push(u32::from_le_bytes([p.bytes[0], p.bytes[1], p.bytes[2], p.bytes[3]]));
            }
        }
        let inversions = got.windows(2).filter(|w| w[1] < w[0]).count();
        assert_eq!(inversions == 0, !reorder, "reorder {reorder}: {inversions} inversions");
    }
}

#[test]
fn the_same_seed_gives_the_same_fates() {
    let profile = DirectionProfile {
        delay_ms: 1.0,
        jitter: Jitter {
            distribution: JitterDistribution::Pareto,
            jitter_ms: 0.3,
            correlation: 0.2,
            ..Default::default()
        },
        loss: Loss::GilbertElliott { p: 0.02, r: 0.3, one_minus_h: 0.8, one_minus_k: 0.001, slot_ms: 1.0 },
        ..Default::default()
    };
    let (a, _) = run(profile.clone(), 50_000, 300_000, 200, 11);
    let (b, _) = run(profile.clone(), 50_000, 300_000, 200, 11);
    let (c, _) = run(profile, 50_000, 300_000, 200, 12);
    assert_eq!(a, b);
    assert_ne!(a, c);
}

#[test]
fn runtime_reconfiguration_takes_effect_and_refuses_bad_values() {
    let mut link = Link::new(DirectionProfile { delay_ms: 1.0, ..Default::default() }, 13).unwrap();
    assert_eq!(link.send(0, packet(10)), Fate::Scheduled(MS));
    let bad = DirectionProfile { loss: Loss::Bernoulli { p: 2.0 }, ..Default::default() };
    let e = link.set_profile(bad).unwrap_err();
    assert_eq!(e.field, "loss.p");
    assert_eq!(link.profile().delay_ms, 1.0, "the last good profile stays");
    link.set_profile(DirectionProfile { delay_ms: 5.0, ..Default::default() }).unwrap();
    assert_eq!(link.send(10 * MS, packet(10)), Fate::Scheduled(15 * MS));
}

#[test]
fn harq_residual_loss_and_latency_follow_bler() {
    use netem::profile::Harq;
    let (bler, k, rtt_ms) = (0.1, 2u32, 1.0);
    let profile = DirectionProfile {
        harq: Some(Harq { bler, max_retransmissions: k, retransmission_rtt_ms: rtt_ms }),
        reorder: true,
        ..Default::default()
    };
    let n = 1_000_000;
    let (fates, link) = run(profile, n, 100_000, 100, 14);
    let residual = link.stats().harq_losses as f64 / n as f64;
    assert!(within(residual, bler.powi(k as i32 + 1), 0.05), "residual {residual} vs {}", bler.powi(k as i32 + 1));
    // latency: attempt j succeeds with (1 − bler)·bler^j and costs j round trips
    let extra: Vec<i64> = fates
        .iter()
        .enumerate()
        .filter_map(|(i, f)| match f {
            Fate::Scheduled(at) => Some(at - i as i64 * 100_000),
            _ => None,
        })
        .collect();
    for j in 0..=k as i64 {
        let share = extra.iter().filter(|e| **e == j * MS).count() as f64 / n as f64;
        let expected = (1.0 - bler) * bler.powi(j as i32);
        assert!(within(share, expected, 0.05), "attempt {j}: {share} vs {expected}");
    }
    // four blocks per datagram: all must pass
    let profile = DirectionProfile {
        mtu_bytes: Some(100),
        harq: Some(Harq { bler: 0.2, max_retransmissions: 1, retransmission_rtt_ms: 0.5 }),
        ..Default::default()
    };
    let (_, link) = run(profile, 1_000_000, 100_000, 400, 15);
    let datagram_loss = link.stats().harq_losses as f64 / 1e6;
    let expected = 1.0 - (1.0 - 0.2f64.powi(2)).powi(4);
    assert!(within(datagram_loss, expected, 0.05), "{datagram_loss} vs {expected}");
}

#[test]
fn empirical_tables_shape_the_delay() {
    // a two-point table: ±1 (× 8192) with equal weight → jitter exactly ±σ
    let mut profile = DirectionProfile { delay_ms: 2.0, reorder: true, ..Default::default() };
    profile.jitter.distribution = JitterDistribution::Table;
    profile.jitter.jitter_ms = 0.5;
    profile.jitter.table = netem::profile::parse_dist_table("-8192 8192").unwrap();
    let (fates, _) = run(profile, 1_000_000, 100_000, 100, 16);
    let d: Vec<f64> = fates
        .iter()
        .enumerate()
        .filter_map(|(i, f)| match f {
            Fate::Scheduled(at) => Some((at - i as i64 * 100_000) as f64 / 1e6),
            _ => None,
        })
        .collect();
    assert!(d.iter().all(|x| (x - 1.5).abs() < 1e-9 || (x - 2.5).abs() < 1e-9));
    let high = d.iter().filter(|x| **x > 2.0).count() as f64 / d.len() as f64;
    assert!(within(high, 0.5, 0.01), "{high}");
    let mut missing = DirectionProfile::default();
    missing.jitter.distribution = JitterDistribution::Table;
    assert_eq!(missing.validate().unwrap_err().field, "jitter.table_file");
}

/// tc-netem's `rate 1mbit 10` on an Ethernet interface: 200-byte UDP datagrams occupy 242 bytes
/// of headers and payload, plus the 10-byte overhead, so a saturated link carries
/// 10⁶ / (252 · 8) datagrams a second; counting the payload alone it carries 10⁶ / 1600.
#[test]
fn the_rate_counts_what_tc_netem_counts() {
    let throughput = |accounting, overhead| {
        let profile = DirectionProfile {
            rate_mbps: Some(1.0),
            rate_accounting: accounting,
            rate_overhead_bytes: overhead,
            queue_bytes: 1 << 30,
            ..Default::default()
        };
        let mut link = Link::new(profile, 1).unwrap();
        let n = 10_000usize;
        let mut last = 0;
        for _ in 0..n {
            if let Fate::Scheduled(at) = link.send(0, packet(200)) {
                last = at;
            }
        }
        n as f64 / (last as f64 / 1e9)
    };
    let per_s = |bytes: f64| 1e6 / (bytes * 8.0);
    assert!(within(throughput(RateAccounting::Payload, 0), per_s(200.0), 1e-3));
    assert!(within(throughput(RateAccounting::Packet, 0), per_s(242.0), 1e-3));
    assert!(within(throughput(RateAccounting::Packet, 10), per_s(252.0), 1e-3));
    assert!(within(throughput(RateAccounting::Payload, -100), per_s(100.0), 1e-3));
    let bad = DirectionProfile { rate_overhead_bytes: 1 << 20, ..Default::default() };
    assert!(bad.validate().unwrap_err().to_string().contains("rate_overhead_bytes"));
}
