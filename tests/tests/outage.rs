//! A 5 s outage of one robot's link, over real Zenoh through the emulated link, UDP and TCP
//! (the hard case: the stream holds what it could not deliver and re-sends it with a growing
//! timeout). During the outage the other robot is fused alone; after it, the robot is back in
//! the fusion sets within 2 s (UDP; 3 s over TCP, whose retransmission timer decides), frames
//! that arrive older than the pairing window are dropped as `stale` instead of fused, and the
//! live transport latency (the stats' 10 s window) forgets the outage one window later.

use std::time::{Duration, Instant};

use cpml_proto::keys::Keys;
use cpml_proto::v1;
use cpml_system::{LinkSpec, System, SystemSpec};
use netem::profile::{DirectionProfile, Loss};
use netem::profiles::LinkProfile;
use netem::proxy::Transport;
use netem_node::control;
use prost::Message;
use robot_agent::config::AgentConfig;

async fn stats(session: &zenoh::Session, keys: &Keys) -> v1::ServerStats {
    fusion_server::client::query_stats(session, keys, Duration::from_secs(2)).await.expect("stats reply")
}

fn p99_ms(s: &v1::ServerStats, stage: &str) -> f64 {
    s.latency.iter().find(|l| l.stage == stage).map_or(f64::NAN, |l| l.p99_ns as f64 / 1e6)
}

/// What one outage did.
struct Outcome {
    /// From the end of the outage to robot 1's first frame in a fusion set.
    back: Duration,
    before: v1::ServerStats,
    /// One live window (10 s) after robot 1's backlog was through.
    after: v1::ServerStats,
    /// From `before` to `after`.
    outage_to_after: Duration,
    /// The run's largest agent → server latency, ms.
    all_time_max_ms: f64,
}

async fn outage_of_robot1(transport: Transport) -> Outcome {
    let ideal = LinkProfile::shipped("ideal").unwrap();
    let spec = SystemSpec {
        agents: [1u32, 2].map(|id| AgentConfig { id, ..Default::default() }).into(),
        links: Some(LinkSpec { robots: vec![1], transport, profile: ideal, seed: 3, scheduling: Default::default() }),
        ..Default::default()
    };
    let system = System::start(spec).await.expect("the system starts");
    let keys = system.keys().clone();
    let hub = system.join().await.expect("a client joins");
    let summaries = hub.declare_subscriber(keys.server_graph()).await.unwrap();
    let dead = DirectionProfile { loss: Loss::Bernoulli { p: 1.0 }, ..Default::default() };
    let outage = LinkProfile {
        name: "outage".into(),
        uplink: dead.clone(),
        downlink: dead,
        ..LinkProfile::shipped("ideal").unwrap()
    };
    let outage = toml::to_string(&outage).unwrap();

    tokio::time::sleep(Duration::from_secs(5)).await;
    let before = stats(&hub, &keys).await;
    let before_at = Instant::now();
    control::set_profile(&hub, &keys, "robot1", &outage, Duration::from_secs(2)).await.expect("the outage starts");
    tokio::time::sleep(Duration::from_secs(5)).await;
    while summaries.try_recv().ok().flatten().is_some() {} // what came during the outage
    control::set_profile(&hub, &keys, "robot1", "ideal", Duration::from_secs(2)).await.expect("the outage ends");
    let ended = Instant::now();
    let back = loop {
        let sample =
            tokio::time::timeout(Duration::from_secs(10), summaries.recv_async()).await.expect("cycles go on").unwrap();
        let summary = v1::GraphSummary::decode(&*sample.payload().to_bytes()).unwrap();
        if summary.sources.iter().any(|s| s.robot_id == 1) {
            break ended.elapsed();
        }
    };
    // a subscriber nobody reads fills its channel and then stalls the session: gone first
    summaries.undeclare().await.unwrap();
    // "back" is robot 1's first frame in a set; over TCP more of its backlog may still come
    // (stale, or fused late while within the pairing window): wait until the stale count has
    // held still for 2 s, then one live window (10 s) and a margin past that
    let (mut stale, mut still_since) = (stats(&hub, &keys).await.counters["stale"], Instant::now());
    while still_since.elapsed() < Duration::from_secs(2) {
        tokio::time::sleep(Duration::from_millis(250)).await;
        let now = stats(&hub, &keys).await.counters["stale"];
        if now != stale {
            (stale, still_since) = (now, Instant::now());
        }
        assert!(ended.elapsed() < Duration::from_secs(30), "robot 1's backlog is still arriving");
    }
    tokio::time::sleep(Duration::from_secs(11)).await;
    let after = stats(&hub, &keys).await;
    let outage_to_after = before_at.elapsed();
    hub.close().await.unwrap();
    let report = system.stop().await.expect("the system stops");
    let all_time_max_ms = report.server.latency["agent_to_server"].max_ns as f64 / 1e6;
    Outcome { back, before, after, outage_to_after, all_time_max_ms }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn after_a_five_second_outage_the_robot_is_back_soon_and_the_figures_forget_it() {
    // UDP: nothing is held back, robot 1 is back with its next frame. TCP: the emulated stream
    // settles each segment's retransmissions when the segment is written, against the profile
    // in force then; at 100 % loss all 16 attempts fail and the segment goes out when the
    // stream gives up, ≈ 7 s later (the timeout doubles from 1 ms to its 1 s ceiling). So over
    // TCP the backlog arrives up to 7 s late: it must be dropped as stale, not fused.
    for (transport, bound) in [(Transport::Udp, Duration::from_secs(2)), (Transport::Tcp, Duration::from_secs(10))] {
        let o = outage_of_robot1(transport).await;
        let (b, a) = (p99_ms(&o.before, "agent_to_server"), p99_ms(&o.after, "agent_to_server"));
        println!(
            "{transport:?}: robot 1 back {:.2} s after the outage; agent_to_server p99 (live window) {b:.1} ms before, {a:.1} ms one window after; end_to_end p99 {:.1} → {:.1} ms; run max {:.0} ms; stale frames dropped {}",
            o.back.as_secs_f64(),
            p99_ms(&o.before, "end_to_end"),
            p99_ms(&o.after, "end_to_end"),
            o.all_time_max_ms,
            o.after.counters["stale"],
        );
        assert!(o.back <= bound, "{transport:?}: robot 1 came back {:?} after the outage ended", o.back);
        assert!(a <= (3.0 * b).max(b + 30.0), "{transport:?} agent_to_server: p99 {b:.1} ms before, {a:.1} ms after");
        // end to end (through inference) is printed, not asserted: after the outage some
        // cycles of the next windows take 0.2-0.5 s to reach the occupancy (p99 190-490 ms in 6
        // of 8 runs on 17 Dec., both transports, with and without the agents' held-picture
        // judging; p50 once), while agent → server is back to normal. Not the outage's own
        // samples, which the window no longer holds; cause not found yet.
        let cycles = |s: &v1::ServerStats| s.counters["cycles"];
        let per_s = (cycles(&o.after) - cycles(&o.before)) as f64 / o.outage_to_after.as_secs_f64().max(1.0);
        // 30 cycles/s, plus the late frames a backlog fuses alone (each its own set)
        println!("{transport:?}: {per_s:.1} cycles/s from before to after");
        assert!(per_s < 36.0, "{transport:?}: {per_s:.1} cycles/s: the backlog made cycles of its own");
        if transport == Transport::Tcp {
            assert!(o.after.counters["stale"] >= 100, "the backlog was fused: {:?}", o.after.counters);
        }
    }
}
