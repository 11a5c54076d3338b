//! Two robot agents publish over real Zenoh sessions on loopback for a few seconds; a
//! subscriber in the test decodes every message and checks sequence numbers, timestamps,
//! liveliness and the clock-sync queryable.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use cpml_endpoint::unix_now_ns;
use cpml_proto::keys::Keys;
use cpml_proto::v1::ClockSyncRequest;
use cpml_proto::{wire, SCHEMA_VERSION};
use cpml_tests::{free_tcp_endpoint, join, open};
use robot_agent::agent;
use robot_agent::config::AgentConfig;
use zenoh::sample::SampleKind;

#[derive(Default)]
struct Stream {
    seqs: Vec<u64>,
    stamps: Vec<i64>,
    /// Wall-clock arrival times, ns.
    arrivals: Vec<i64>,
    errors: Vec<String>,
}

type Streams = Arc<Mutex<BTreeMap<(u32, &'static str), Stream>>>;

fn record(streams: &Streams, keys: &Keys, key: &str, payload: &[u8], kind: &'static str) {
    let arrival_ns = unix_now_ns();
    let id = keys.robot_id_of(key).unwrap_or(0);
    let decoded = if kind == "radar" {
        wire::decode_radar_frame(payload).map(|(f, pts)| {
            assert_eq!(pts.len(), f.point_count as usize);
            f.header.unwrap()
        })
    } else {
        wire::decode_pose(payload).map(|p| p.header.unwrap())
    };
    let mut streams = streams.lock().unwrap();
    let s = streams.entry((id, kind)).or_default();
    match decoded {
        Ok(h) if h.robot_id == id && h.schema_version == SCHEMA_VERSION => {
            s.seqs.push(h.seq);
            s.stamps.push(h.source_timestamp_ns);
            s.arrivals.push(arrival_ns);
        }
        Ok(h) => s.errors.push(format!("header {h:?} on {key}")),
        Err(e) => s.errors.push(format!("{key}: {e}")),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_agents_publish_decodable_ordered_streams() {
    let keys = Keys::default();
    let hub = free_tcp_endpoint();
    let observer = open(&cpml_endpoint::EndpointArgs::peer(std::slice::from_ref(&hub), &[])).await;

    let streams: Streams = Arc::default();
    let mut subscribers = Vec::new();
    for kind in ["radar", "pose"] {
        let streams = streams.clone();
        let k = keys.clone();
        subscribers.push(
            observer
                .declare_subscriber(keys.all_robots(kind))
                .callback(move |s| record(&streams, &k, s.key_expr().as_str(), &s.payload().to_bytes(), kind))
                .await
                .unwrap(),
        );
    }
    let alive = observer.liveliness().declare_subscriber(keys.alive_robots()).history(true).await.unwrap();

    // agents join through the observer's endpoint; wait until both sessions see it
    let mut sessions = Vec::new();
    for _ in 0..2 {
        sessions.push(join(&hub, &observer).await);
    }
    tokio::time::sleep(Duration::from_millis(300)).await; // let declarations propagate

    let epoch = unix_now_ns();
    let configs: Vec<AgentConfig> = [(1u32, 300_000_000i64, 50.0), (2, -300_000_000, -50.0)]
        .into_iter()
        .map(|(id, offset_ns, drift_ppm)| {
            let mut c = AgentConfig { id, duration_s: Some(3.0), session_epoch_unix_ns: epoch, ..Default::default() };
            c.clock.offset_ns = offset_ns;
            c.clock.drift_ppm = drift_ppm;
            c
        })
        .collect();

    // while they run: clock-sync through the queryable, and a malformed request
    let probe = async {
        tokio::time::sleep(Duration::from_millis(500)).await;
        let t1 = unix_now_ns();
        let req = ClockSyncRequest { schema_version: SCHEMA_VERSION, seq: 1, server_send_ns: t1, ..Default::default() };
        let replies =
            observer.get(keys.clock(1)).payload(wire::encode(&req)).timeout(Duration::from_secs(2)).await.unwrap();
        let reply = replies.recv_async().await.expect("a clock-sync reply");
        let t4 = unix_now_ns();
        let resp = wire::decode_clock_response(&reply.result().expect("ok reply").payload().to_bytes()).unwrap();
        assert_eq!(resp.server_send_ns, t1);
        let offset = ((resp.robot_receive_ns - t1) + (resp.robot_transmit_ns - t4)) / 2;
        let rtt = (t4 - t1) - (resp.robot_transmit_ns - resp.robot_receive_ns);
        assert!((offset - 300_000_000).abs() < 5_000_000 + rtt, "offset estimate {offset} ns (rtt {rtt} ns)");
        let bad =
            observer.get(keys.clock(2)).payload(vec![0xffu8, 0x01]).timeout(Duration::from_secs(2)).await.unwrap();
        let bad = bad.recv_async().await.expect("an error reply");
        assert!(bad.result().is_err(), "malformed request must get an error reply");
    };
    let (first, second, ()) = tokio::join!(
        agent::run(&configs[0], &sessions[0], std::future::pending()),
        agent::run(&configs[1], &sessions[1], std::future::pending()),
        probe
    );
    let reports = [first.expect("agent 1 ran"), second.expect("agent 2 ran")];
    tokio::time::sleep(Duration::from_millis(300)).await; // last samples and token deletions arrive

    let streams = streams.lock().unwrap();
    for report in &reports {
        let id = report.robot_id;
        assert_eq!(report.publish_errors, 0);
        assert_eq!(report.clock_replies, u64::from(id == 1));
        assert_eq!(report.clock_rejected, u64::from(id == 2));
        assert!((85..=95).contains(&report.radar_frames), "robot {id}: {} radar frames in 3 s", report.radar_frames);
        assert!((580..=620).contains(&report.poses), "robot {id}: {} poses in 3 s", report.poses);
        for (kind, sent) in [("radar", report.radar_frames), ("pose", report.poses)] {
            let s = &streams[&(id, kind)];
            assert!(s.errors.is_empty(), "robot {id} {kind}: {:?}", s.errors);
            // the agent numbers every message it sends without a gap: nothing received is
            // numbered at or past what it sent, and numbers only go up. Its publishers drop
            // rather than queue under congestion (freshness first; Zenoh waits 1 ms for room),
            // so a CPU-starved CI machine may lose one: allow 1 %, never a reordering.
            assert!(s.seqs.windows(2).all(|w| w[1] > w[0]), "robot {id} {kind}: sequence numbers out of order");
            assert!(s.seqs.iter().all(|&seq| seq < sent), "robot {id} {kind}: numbered past the {sent} sent");
            let lost = sent - s.seqs.len() as u64;
            assert!(lost * 100 <= sent, "robot {id} {kind}: {lost} of {sent} lost: {:?}", s.seqs);
            assert!(s.stamps.windows(2).all(|w| w[1] > w[0]), "robot {id} {kind}: timestamps must increase");
        }
        // stamps are in the agent's clock: ±0.3 s away from the wall clock at arrival (a
        // loopback hop later; measured against arrival, not the start, so a slow start on a
        // loaded machine is not taken for a wrong clock)
        let radar = &streams[&(id, "radar")];
        let ahead_ns = radar.stamps[0] - radar.arrivals[0];
        let expected = if id == 1 { 300_000_000 } else { -300_000_000 };
        assert!((ahead_ns - expected).abs() < 50_000_000, "robot {id} clock offset not applied: {ahead_ns} ns");
    }

    let mut events = Vec::new();
    while let Ok(Some(s)) = alive.try_recv() {
        events.push((keys.robot_id_of(s.key_expr().as_str()).unwrap(), s.kind()));
    }
    for id in [1, 2] {
        assert!(events.contains(&(id, SampleKind::Put)), "token of robot {id} appeared: {events:?}");
        assert!(events.contains(&(id, SampleKind::Delete)), "token of robot {id} disappeared: {events:?}");
    }
    drop(subscribers);
}
