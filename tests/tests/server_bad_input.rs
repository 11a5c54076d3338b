//! The hostile-input suite: two live agents fuse with the shipped model while an attacker on
//! the same Zenoh network sends every kind of bad input it can think of. Each kind must be
//! counted exactly, under its own name; none may move a genuine robot's marks (sequence
//! numbers, timestamps, runs); and the genuine robots' pairing rate and online F1 in the
//! window of the attack must match the windows before and after it. The attacks that need a
//! trusted run (sequence numbers, timestamps) use the genuine agents' run ids, read off their
//! own frames.

use std::collections::HashMap;
use std::time::Duration;

use zenoh::qos::CongestionControl;

use cpml_endpoint::unix_now_ns;
use cpml_proto::codec::RadarPoint;
use cpml_proto::keys::Keys;
use cpml_proto::v1::{self, PointCodec};
use cpml_proto::wire;
use cpml_system::{System, SystemSpec};
use robot_agent::config::AgentConfig;

async fn stats(session: &zenoh::Session, keys: &Keys) -> v1::ServerStats {
    fusion_server::client::query_stats(session, keys, Duration::from_secs(2)).await.expect("stats reply")
}

fn run_frame(robot: u32, run: u64, seq: u64, stamp: i64, points: &[RadarPoint], codec: PointCodec) -> v1::RadarFrame {
    wire::radar_frame(wire::run_header(robot, run, seq, stamp), None, 0, points, codec).unwrap()
}

/// Robot `robot`'s next radar frame as published, and its run id.
async fn genuine_frame(session: &zenoh::Session, keys: &Keys, robot: u32) -> (Vec<u8>, u64) {
    let sub = session.declare_subscriber(keys.radar(robot)).await.unwrap();
    let sample = tokio::time::timeout(Duration::from_secs(5), sub.recv_async()).await.expect("a frame").unwrap();
    let bytes = sample.payload().to_bytes().into_owned();
    let (frame, _) = wire::decode_radar_frame(&bytes).unwrap();
    (bytes, frame.header.unwrap().run_id)
}

/// What the genuine robots got in a window between two stats answers.
#[derive(Debug)]
struct Window {
    radar_frames: u64,
    pairing: f64,
    f1: f64,
    cycles: u64,
}

fn window(a: &v1::ServerStats, b: &v1::ServerStats) -> Window {
    let d = |k: &str| b.counters.get(k).copied().unwrap_or(0) - a.counters.get(k).copied().unwrap_or(0);
    let (tp, fp, fn_) = (d("online_tp") as f64, d("online_fp") as f64, d("online_fn") as f64);
    Window {
        radar_frames: d("radar_frames"),
        pairing: d("paired_frames") as f64 / d("radar_frames").max(1) as f64,
        f1: 2.0 * tp / (2.0 * tp + fp + fn_).max(1.0),
        cycles: d("cycles"),
    }
}

/// One kind of attack: what is sent where, how often, and the counter it must land in.
struct Attack {
    what: &'static str,
    key: String,
    bytes: Vec<u8>,
    times: usize,
    counted_as: &'static str,
}

impl Attack {
    /// Sent three times.
    fn three(what: &'static str, key: String, bytes: Vec<u8>, counted_as: &'static str) -> Attack {
        Attack { what, key, bytes, times: 3, counted_as }
    }
}

const DAY_NS: i64 = 86_400_000_000_000;
const FLOOD: usize = 5_000;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_kind_of_hostile_input_is_counted_and_the_genuine_robots_are_unaffected() {
    let agents = [1u32, 2].map(|id| AgentConfig { id, duration_s: Some(12.0), ..Default::default() }).into();
    let mut system = System::start(SystemSpec { agents, ..Default::default() }).await.expect("the system starts");
    let keys = system.keys().clone();
    let hub = system.join().await.expect("a client joins");
    let attacker = system.join().await.expect("the attacker joins");

    tokio::time::sleep(Duration::from_millis(2500)).await;
    let s0 = stats(&hub, &keys).await;
    let ((replayed, run1), (_, run2)) = (genuine_frame(&hub, &keys, 1).await, genuine_frame(&hub, &keys, 2).await);
    assert!(run1 != 0 && run2 != 0 && run1 != run2, "each start draws its own run id");
    tokio::time::sleep(Duration::from_millis(2500)).await;
    let s1 = stats(&hub, &keys).await;

    let now = unix_now_ns();
    let good = [RadarPoint { x_m: 2.0, y_m: 0.0, z_m: 0.3, doppler_mps: 0.0, snr_db: 12.0, noise_db: 50.0 }];
    let frame = |robot: u32, seq: u64, stamp: i64| {
        run_frame(robot, if robot == 2 { run2 } else { run1 }, seq, stamp, &good, PointCodec::QuantDeltaRice)
    };
    let pose = |robot: u32, seq: u64, stamp: i64| v1::Pose {
        header: Some(wire::run_header(robot, if robot == 2 { run2 } else { run1 }, seq, stamp)),
        qw: 1.0,
        ..Default::default()
    };
    // far-ahead sequence numbers with a current stamp: accepted, any of these would move a mark
    let next = |k: u64| (1u64 << 40) + k;
    let raw_nan = {
        let mut f = run_frame(1, run1, next(1), now, &good, PointCodec::RawF32);
        let mut bytes = f.points.to_vec();
        bytes[4..8].copy_from_slice(&f32::NAN.to_le_bytes());
        f.points = bytes.into();
        f
    };
    let infinite_mount = {
        let mut f = frame(1, next(2), now);
        f.mount = Some(v1::RadarMount { x_m: f32::INFINITY, ..Default::default() });
        f
    };
    let huge_count = {
        let mut f = frame(1, next(3), now);
        f.point_count = 1_000_000;
        f
    };
    let old_schema = {
        let mut f = frame(1, next(4), now);
        f.header.as_mut().unwrap().schema_version = 99;
        f
    };
    let server_id = {
        let mut f = frame(1, next(5), now);
        f.header.as_mut().unwrap().robot_id = 0;
        f
    };
    let headerless = v1::Pose { header: None, qw: 1.0, ..pose(2, next(6), now) };
    let whole = wire::encode(&frame(1, next(7), now));
    let attacks = vec![
        Attack::three("garbage radar", keys.radar(1), vec![0xde, 0xad, 0xbe, 0xef, 0x01], "decode"),
        Attack::three("garbage pose", keys.pose(2), b"not a pose at all".to_vec(), "decode"),
        Attack::three("truncated frame", keys.radar(1), whole[..whole.len() / 2].to_vec(), "decode"),
        Attack::three("empty payload", keys.radar(2), Vec::new(), "missing_header"),
        Attack::three("pose without header", keys.pose(2), wire::encode(&headerless), "missing_header"),
        Attack::three("schema 99", keys.radar(1), wire::encode(&old_schema), "schema_version"),
        Attack::three("robot id 0", keys.radar(1), wire::encode(&server_id), "robot_id"),
        Attack::three("NaN point", keys.radar(1), wire::encode(&raw_nan), "non_finite"),
        Attack::three("infinite mount", keys.radar(1), wire::encode(&infinite_mount), "non_finite"),
        Attack::three(
            "NaN pose",
            keys.pose(2),
            wire::encode(&v1::Pose { x_m: f64::NAN, ..pose(2, next(8), now) }),
            "non_finite",
        ),
        Attack::three(
            "non-unit quaternion",
            keys.pose(2),
            wire::encode(&v1::Pose { qw: 2.0, ..pose(2, next(9), now) }),
            "quaternion",
        ),
        Attack::three("a million points", keys.radar(1), wire::encode(&huge_count), "too_many_points"),
        Attack::three("200 kB radar payload", keys.radar(1), vec![0x0a; 200_000], "oversize"),
        Attack::three("2 kB pose payload", keys.pose(2), vec![0x0a; 2_000], "oversize"),
        Attack::three(
            "non-numeric key",
            format!("{}/robot/x/radar", keys.prefix()),
            wire::encode(&frame(1, next(10), now)),
            "bad_key",
        ),
        Attack::three(
            "leading-zero key",
            format!("{}/robot/01/pose", keys.prefix()),
            wire::encode(&pose(1, next(11), now)),
            "bad_key",
        ),
        Attack::three(
            "robot not served",
            keys.radar(9),
            wire::encode(&run_frame(9, 1, 0, now, &good, PointCodec::QuantDeltaRice)),
            "unknown_robot",
        ),
        Attack::three(
            "robot 1's frame on robot 2's key",
            keys.radar(2),
            wire::encode(&frame(1, next(12), now)),
            "key_mismatch",
        ),
        // a huge sequence number with a stamp from 1970
        Attack::three(
            "stamp from 1970",
            keys.radar(1),
            wire::encode(&frame(1, next(13), 1_000)),
            "timestamp_backwards",
        ),
        Attack::three("replayed genuine frame", keys.radar(1), replayed, "duplicate_seq"),
        Attack::three("sequence 0 again", keys.radar(1), wire::encode(&frame(1, 0, now)), "duplicate_seq"),
        // a stepped clock, a buggy driver: must move no mark
        Attack::three(
            "stamped a day ahead (radar)",
            keys.radar(1),
            wire::encode(&frame(1, next(14), now + DAY_NS)),
            "future_timestamp",
        ),
        Attack::three(
            "stamped a day ahead (pose)",
            keys.pose(2),
            wire::encode(&pose(2, next(15), now + DAY_NS)),
            "future_timestamp",
        ),
        // a run nobody answered for, far ahead in sequence: held, never trusted, then counted
        Attack::three(
            "unanswered run",
            keys.radar(2),
            wire::encode(&run_frame(2, 0x5eed, next(16), now, &good, PointCodec::QuantDeltaRice)),
            "unconfirmed_run",
        ),
        Attack {
            what: "flood on a robot not served",
            key: keys.radar(7),
            bytes: wire::encode(&run_frame(7, 1, 0, now, &good, PointCodec::QuantDeltaRice)),
            times: FLOOD,
            counted_as: "unknown_robot",
        },
    ];
    let started = std::time::Instant::now();
    for a in &attacks {
        let publisher =
            attacker.declare_publisher(a.key.clone()).congestion_control(CongestionControl::Block).await.unwrap();
        for _ in 0..a.times {
            publisher.put(a.bytes.clone()).await.unwrap();
        }
    }
    // a liveliness token for a robot nobody serves, and map queries no map can answer
    let token = attacker.liveliness().declare_token(format!("{}/alive/robot/9", keys.prefix())).await.unwrap();
    for selector in ["?box=1,2", "?grid=banana", "?nonsense=1", "?min_p=NaN"] {
        let replies = attacker.get(format!("{}{selector}", keys.occupancy_map())).await.unwrap();
        let reply = replies.recv_async().await.expect("an answer");
        assert!(reply.result().is_err(), "{selector} was answered with a map");
    }
    let attack_s = started.elapsed().as_secs_f64();
    tokio::time::sleep(Duration::from_millis(2500)).await;
    let s2 = stats(&hub, &keys).await;
    tokio::time::sleep(Duration::from_millis(2500)).await;
    let s3 = stats(&hub, &keys).await;
    token.undeclare().await.unwrap();
    attacker.close().await.unwrap();
    system.wait_agents().await.expect("the agents ran to the end");
    tokio::time::sleep(Duration::from_millis(300)).await;
    let end = stats(&hub, &keys).await;
    hub.close().await.unwrap();
    system.stop().await.expect("the server ran to the end");

    let mut expected: HashMap<&str, u64> = HashMap::new();
    for a in &attacks {
        *expected.entry(a.counted_as).or_default() += a.times as u64;
    }
    let overload = end.counters["overload_radar"] + end.counters["overload_pose"];
    let rejected_since =
        |kind: &str| end.rejected.get(kind).copied().unwrap_or(0) - s1.rejected.get(kind).copied().unwrap_or(0);
    println!("attack took {attack_s:.2} s; overload {overload}; rejected: {:?}", end.rejected);
    for (kind, n) in &expected {
        let counted = rejected_since(kind) + if *kind == "unknown_robot" { overload } else { 0 };
        assert_eq!(counted, *n, "{kind}: {:?}", end.rejected);
    }
    assert_eq!(overload, 0, "the flood of rejected keys filled the core's queue: {:?}", end.counters);
    let kinds = attacks.iter().map(|a| a.what).collect::<std::collections::BTreeSet<_>>().len();
    assert!(kinds >= 20 && expected.len() >= 15, "{kinds} kinds of attack, {} counters", expected.len());
    assert_eq!(end.counters["alive_ignored"], 2, "the token's appearance and its end: {:?}", end.counters);
    assert!(end.counters["map_query_errors"] >= 4, "{:?}", end.counters);

    // no rejected message moved a mark: every forged number is 2^40 or more ahead, so one
    // accepted would show as a gap that large. The agents publish with CongestionControl::Drop,
    // so on a loaded machine a few genuine messages are lost at their publisher (measured: up
    // to 6 poses and 3 frames of ≈ 5 500 with a release build running beside the test); those
    // show as small gaps, at most 1 % of the stream.
    assert_eq!(end.counters["restarts"], 0);
    for (stream, sent) in [("seq_gaps_radar", "radar_frames"), ("seq_gaps_pose", "poses")] {
        let gaps = end.counters.get(stream).copied().unwrap_or(0);
        assert!(gaps * 100 <= end.counters[sent], "{stream}: a forged number moved a mark: {:?}", end.counters);
    }
    // and the genuine robots saw no difference
    let (before, during, after) = (window(&s0, &s1), window(&s1, &s2), window(&s2, &s3));
    println!("before {before:?}\nduring {during:?}\nafter  {after:?}");
    for w in [&before, &during, &after] {
        assert!(w.radar_frames >= 100 && w.cycles >= 50, "fusion went on: {w:?}");
        assert!(w.pairing >= 0.97, "pairing: {w:?}");
    }
    assert!((during.f1 - before.f1).abs() <= 0.06 && (after.f1 - before.f1).abs() <= 0.06, "F1 moved");
    assert!(during.pairing >= before.pairing - 0.02, "pairing dropped during the attack");
}
