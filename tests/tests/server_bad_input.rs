//! Hostile inputs on the real keys while the server fuses two live agents: each is rejected
//! and counted by kind, and fusion goes on. The attacks that need a trusted run (sequence
//! numbers, timestamps) use the genuine agents' run ids, read off their own frames.

use std::time::Duration;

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

/// The run id robot `robot` publishes under, from its next radar frame.
async fn run_id_of(session: &zenoh::Session, keys: &Keys, robot: u32) -> u64 {
    let sub = session.declare_subscriber(keys.radar(robot)).await.unwrap();
    let sample = tokio::time::timeout(Duration::from_secs(5), sub.recv_async()).await.expect("a frame").unwrap();
    let (frame, _) = wire::decode_radar_frame(&sample.payload().to_bytes()).unwrap();
    frame.header.unwrap().run_id
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hostile_messages_are_counted_and_fusion_continues() {
    let agents = [1u32, 2].map(|id| AgentConfig { id, duration_s: Some(6.0), ..Default::default() }).into();
    let mut system = System::start(SystemSpec { agents, ..Default::default() }).await.expect("the system starts");
    let keys = system.keys().clone();
    let hub = system.join().await.expect("a client joins");
    let attack = async {
        tokio::time::sleep(Duration::from_secs(2)).await;
        let before = stats(&hub, &keys).await;
        let (run1, run2) = (run_id_of(&hub, &keys, 1).await, run_id_of(&hub, &keys, 2).await);
        assert!(run1 != 0 && run2 != 0 && run1 != run2, "each start draws its own run id");
        let frame = |robot, seq, stamp, points: &[RadarPoint], codec| {
            run_frame(robot, if robot == 2 { run2 } else { run1 }, seq, stamp, points, codec)
        };
        let good = [RadarPoint { x_m: 2.0, y_m: 0.0, z_m: 0.3, doppler_mps: 0.0, snr_db: 12.0, noise_db: 50.0 }];
        let nan_pose = v1::Pose {
            header: Some(wire::run_header(2, run2, 1 << 40, unix_now_ns())),
            x_m: f64::NAN,
            qw: 1.0,
            ..Default::default()
        };
        let raw_nan = {
            let mut f = frame(1, 1 << 40, unix_now_ns(), &good, PointCodec::RawF32);
            let mut bytes = f.points.to_vec();
            bytes[4..8].copy_from_slice(&f32::NAN.to_le_bytes());
            f.points = bytes.into();
            f
        };
        let mut huge = frame(1, 1 << 41, unix_now_ns(), &good, PointCodec::QuantDeltaRice);
        huge.point_count = 1_000_000;
        let mut old_schema = frame(1, 1 << 42, unix_now_ns(), &good, PointCodec::QuantDeltaRice);
        old_schema.header.as_mut().unwrap().schema_version = 99;
        let attacks: Vec<(String, Vec<u8>)> = vec![
            (keys.radar(1), vec![0xde, 0xad, 0xbe, 0xef, 0x01]),
            (keys.pose(2), b"not a pose at all".to_vec()),
            (keys.radar(1), wire::encode(&old_schema)),
            (keys.radar(1), wire::encode(&raw_nan)),
            (keys.pose(2), wire::encode(&nan_pose)),
            (keys.radar(1), wire::encode(&huge)),
            (keys.radar(9), wire::encode(&frame(9, 0, unix_now_ns(), &good, PointCodec::QuantDeltaRice))),
            (keys.radar(2), wire::encode(&frame(1, 1 << 43, unix_now_ns(), &good, PointCodec::QuantDeltaRice))),
            // a huge sequence number with a stamp from 1970: timestamps going backwards
            (keys.radar(1), wire::encode(&frame(1, 1 << 44, 1_000, &good, PointCodec::QuantDeltaRice))),
            // robot 1's first sequence number again
            (keys.radar(1), wire::encode(&frame(1, 0, unix_now_ns(), &good, PointCodec::QuantDeltaRice))),
            // stamped a day ahead (a stepped clock, a buggy driver): must move no mark
            (
                keys.radar(1),
                wire::encode(&frame(1, 1 << 45, unix_now_ns() + DAY_NS, &good, PointCodec::QuantDeltaRice)),
            ),
            (
                keys.pose(2),
                wire::encode(&v1::Pose {
                    header: Some(wire::run_header(2, run2, 1 << 45, unix_now_ns() + DAY_NS)),
                    qw: 1.0,
                    ..Default::default()
                }),
            ),
            // a run nobody answered for, far ahead in sequence: held, never trusted, then counted
            (
                keys.radar(2),
                wire::encode(&run_frame(2, 0x5eed, 1 << 46, unix_now_ns(), &good, PointCodec::QuantDeltaRice)),
            ),
        ];
        let publisher = system.join().await.expect("the attacker joins");
        tokio::time::sleep(Duration::from_millis(300)).await;
        for _ in 0..3 {
            for (key, bytes) in &attacks {
                publisher.put(key.as_str(), bytes.clone()).await.unwrap();
            }
        }
        tokio::time::sleep(Duration::from_millis(300)).await;
        publisher.close().await.unwrap();
        before
    };
    let before = attack.await;
    system.wait_agents().await.expect("the agents ran to the end");
    tokio::time::sleep(Duration::from_millis(300)).await;
    let after = stats(&hub, &keys).await;
    hub.close().await.unwrap();
    system.stop().await.expect("the server ran to the end");

    println!("rejected: {:?}", after.rejected);
    for kind in [
        "decode",
        "schema_version",
        "non_finite",
        "too_many_points",
        "unknown_robot",
        "key_mismatch",
        "timestamp_backwards",
        "duplicate_seq",
        "unconfirmed_run",
    ] {
        let n = after.rejected.get(kind).copied().unwrap_or(0);
        let expected = if kind == "decode" || kind == "non_finite" { 6 } else { 3 };
        assert_eq!(n, expected, "{kind}: {:?}", after.rejected);
    }
    let cycles_before = before.counters["cycles"];
    let cycles_after = after.counters["cycles"];
    assert!(cycles_after > cycles_before + 80, "fusion went on: {cycles_before} → {cycles_after}");
    assert_eq!(after.rejected.get("future_timestamp"), Some(&6), "{:?}", after.rejected);
    assert!(after.counters["paired_frames"] as f64 >= 0.98 * after.counters["radar_frames"] as f64);
    // no rejected message moved a mark: both streams went on without a gap or a restart
    assert_eq!(after.counters["restarts"], 0);
    for stream in ["seq_gaps_radar", "seq_gaps_pose"] {
        assert!(!after.counters.contains_key(stream), "a forged number moved a mark: {:?}", after.counters);
    }
}

const DAY_NS: i64 = 86_400_000_000_000;
