//! Trace-driven links in virtual time: a Mahimahi delivery trace, a per-packet delay/loss
//! trace (by time and by packet) and a measured delay histogram, each against what its format
//! says should happen; and the profile checks that name the field.

use netem::link::{Fate, Link, Packet};
use netem::profile::{DirectionProfile, Jitter, JitterDistribution};
use netem::profiles::LinkProfile;
use netem::trace::{DelayHistogram, DelayTrace, DeliveryTrace, TraceIndex, TraceRow};

fn packet(bytes: usize) -> Packet {
    Packet { bytes: vec![0; bytes], flow: 0 }
}

#[test]
fn a_delivery_trace_releases_packets_at_its_opportunities() {
    // 1 opportunity a ms for 10 ms, then 4 a ms for 10 ms: 1500 B/ms, then 6000 B/ms
    let mut ms: Vec<u64> = (1..=10).collect();
    ms.extend((11..=20).flat_map(|t| [t; 4]));
    let profile = DirectionProfile {
        delay_ms: 2.0,
        delivery_trace: Some(DeliveryTrace { file: None, opportunities_ms: ms }),
        ..Default::default()
    };
    let mut link = Link::new(profile, 1).unwrap();
    // 30 MTU-sized packets all at once: one leaves per opportunity, then four per ms
    let due: Vec<i64> = (0..30)
        .map(|_| match link.send(0, packet(1500)) {
            Fate::Scheduled(at) => at,
            f => panic!("{f:?}"),
        })
        .collect();
    let want: Vec<i64> = (1..=10).chain((11..=15).flat_map(|t| [t; 4])).map(|t| (t + 2) * 1_000_000).collect();
    assert_eq!(due, want);
    // the trace repeats with its last time (20 ms) as period: the first opportunity after
    // 25 ms is the second cycle's 6 ms (20 + 6 = 26 ms)
    assert_eq!(link.send(25_000_000, packet(100)), Fate::Scheduled(28_000_000));
    // bytes left over in an opportunity serve packets that were waiting: 15 × 100 B share 27 ms
    let shared: Vec<Fate> = (0..15).map(|_| link.send(26_500_000, packet(100))).collect();
    assert!(shared.iter().all(|f| *f == Fate::Scheduled(29_000_000)), "{shared:?}");
}

#[test]
fn a_new_delivery_trace_starts_from_its_own_opportunities() {
    let dense = DeliveryTrace { file: None, opportunities_ms: (1..=100).flat_map(|t| [t; 8]).collect() };
    let sparse = DeliveryTrace { file: None, opportunities_ms: vec![10, 20] };
    let mut link = Link::new(DirectionProfile { delivery_trace: Some(dense), ..Default::default() }, 1).unwrap();
    for _ in 0..600 {
        link.send(0, packet(1500)); // 600 of the dense trace's 800 opportunities used
    }
    link.set_profile(DirectionProfile { delivery_trace: Some(sparse), ..Default::default() }).unwrap();
    // the sparse trace's first opportunity after 1 s is its own (1 000 + 10 ms), not its 600th
    assert_eq!(link.send(1_000_000_000, packet(100)), Fate::Scheduled(1_010_000_000));
}

#[test]
fn a_delay_trace_replays_each_packets_delay_and_loss() {
    let rows: Vec<TraceRow> = (0..50)
        .map(|i| TraceRow { t_ms: i as f64, delay_ms: (i % 7 != 3).then_some(1.0 + (i * 37 % 11) as f64 * 0.25) })
        .collect();
    let by_packet = DirectionProfile {
        delay_ms: 0.5,
        reorder: true,
        delay_trace: Some(DelayTrace { file: None, index: TraceIndex::Packet, rows: rows.clone() }),
        ..Default::default()
    };
    let mut link = Link::new(by_packet, 9).unwrap();
    // sent at irregular times, packet k still gets row k (and row k − 50 after the end)
    let mut lost = 0;
    for k in 0..120u64 {
        let now = (k * k * 13_000) as i64;
        let want = match rows[(k % 50) as usize].delay_ms {
            Some(d) => Fate::Scheduled(now + ((d + 0.5) * 1e6).round() as i64),
            None => Fate::Lost,
        };
        lost += u64::from(want == Fate::Lost);
        assert_eq!(link.send(now, packet(200)), want, "packet {k}");
    }
    assert_eq!(link.stats().lost, lost);

    let by_time = DirectionProfile {
        reorder: true,
        delay_trace: Some(DelayTrace { file: None, index: TraceIndex::Time, rows: rows.clone() }),
        ..Default::default()
    };
    let mut link = Link::new(by_time, 9).unwrap();
    // ten packets per ms: each gets the row in force at its send time; period 50 ms
    for i in 0..1000i64 {
        let now = i * 100_000 + 7;
        let row = rows[((i / 10) % 50) as usize];
        let fate = link.send(now, packet(200));
        match row.delay_ms {
            Some(d) => assert_eq!(fate, Fate::Scheduled(now + (d * 1e6).round() as i64), "at {now} ns"),
            None => assert_eq!(fate, Fate::Lost, "at {now} ns"),
        }
    }
}

#[test]
fn a_measured_histogram_gives_its_distribution() {
    let shipped = LinkProfile::load("5g-urllc-mmw-measured").unwrap();
    let histogram = shipped.uplink.delay_histogram.clone().unwrap();
    assert_eq!(histogram.bins.len(), 101);
    // unlimited and reordering, so nothing but the histogram shapes the delay
    let profile = DirectionProfile { reorder: true, rate_mbps: None, ..shipped.uplink };
    let mut link = Link::new(profile, 4).unwrap();
    let mut delays: Vec<f64> = (0..200_000i64)
        .map(|i| match link.send(i * 1_000_000, packet(32)) {
            Fate::Scheduled(at) => (at - i * 1_000_000) as f64 / 1e6,
            f => panic!("{f:?}"),
        })
        .collect();
    delays.sort_by(f64::total_cmp);
    // the histogram's own CDF at each draw's quantile: the fraction of weight below a bound
    let total: f64 = histogram.bins.iter().map(|b| b[1]).sum();
    for q in [0.1, 0.5, 0.9, 0.99] {
        let d = delays[(q * delays.len() as f64) as usize];
        let mut below = 0.0;
        for w in histogram.bins.windows(2) {
            if d >= w[1][0] {
                below += w[0][1];
            } else if d >= w[0][0] {
                below += w[0][1] * (d - w[0][0]) / (w[1][0] - w[0][0]);
            }
        }
        let cdf = below / total;
        assert!((cdf - q).abs() < 0.005, "p{}: {d:.4} ms is the histogram's {cdf:.4}", q * 100.0);
    }
    assert!(delays[0] >= 0.51 && delays[delays.len() - 1] < 2.0, "{} .. {}", delays[0], delays[delays.len() - 1]);
}

#[test]
fn trace_settings_that_contradict_each_other_name_the_field() {
    let trace =
        Some(DelayTrace { file: None, index: TraceIndex::Time, rows: vec![TraceRow { t_ms: 0.0, delay_ms: None }] });
    let jittered = DirectionProfile {
        jitter: Jitter { distribution: JitterDistribution::Normal, jitter_ms: 1.0, ..Default::default() },
        delay_trace: trace.clone(),
        ..Default::default()
    };
    assert_eq!(jittered.validate().unwrap_err().field, "jitter.distribution");
    let both = DirectionProfile {
        delay_trace: trace,
        delay_histogram: Some(DelayHistogram { file: None, bins: vec![[1.0, 1.0], [2.0, 0.0]] }),
        ..Default::default()
    };
    assert_eq!(both.validate().unwrap_err().field, "delay_histogram");
    let rated = DirectionProfile {
        rate_mbps: Some(10.0),
        delivery_trace: Some(DeliveryTrace { file: None, opportunities_ms: vec![1, 2] }),
        ..Default::default()
    };
    assert_eq!(rated.validate().unwrap_err().field, "delivery_trace");
    let empty = DirectionProfile { delivery_trace: Some(DeliveryTrace::default()), ..Default::default() };
    let e = empty.validate().unwrap_err();
    assert!(e.field == "delivery_trace" && e.to_string().contains("no delivery opportunities"), "{e}");

    // files: a missing one and a bad one name the direction, the field and the path
    let dir = std::env::temp_dir().join(format!("cpml-netem-traces-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("bad.up"), "1\n2\nfast\n").unwrap();
    let text =
        "name = 't'\n[uplink]\ndelivery_trace = { file = 'bad.up' }\n[downlink]\ndelay_trace = { file = 'none.csv' }\n";
    let e = LinkProfile::from_toml(text, "t.toml", &dir).unwrap_err().to_string();
    assert!(e.contains("uplink.delivery_trace.file") && e.contains("bad.up") && e.contains("line 3"), "{e}");
    std::fs::write(dir.join("good.up"), "1\n2\n").unwrap();
    let text = text.replace("bad.up", "good.up");
    let e = LinkProfile::from_toml(&text, "t.toml", &dir).unwrap_err().to_string();
    assert!(e.contains("downlink.delay_trace.file") && e.contains("none.csv"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_loaded_profile_carries_its_trace_inline() {
    // what `cpml netem set FILE` sends: the values travel, not the file name alone
    let shipped = LinkProfile::load("5g-midband-measured").unwrap();
    let text = toml::to_string(&shipped).unwrap();
    let elsewhere = std::env::temp_dir();
    let back = LinkProfile::from_toml(&text, "control message", &elsewhere).unwrap();
    assert_eq!(back, shipped);
}
