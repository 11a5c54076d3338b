//! Robots that restart and clocks that step, over real Zenoh sessions: a restarted agent is
//! accepted within a second under its new run, and a ±5 s clock step is recognised and
//! re-estimated within a second, costing its robot under a second of frames.

use std::time::Duration;

use cpml_endpoint::{unix_now_ns, Shutdown};
use cpml_proto::keys::Keys;
use cpml_proto::v1;
use cpml_system::{System, SystemSpec};
use cpml_tests::{received_messages, Subscriber};
use robot_agent::config::AgentConfig;

/// Every cycle summary the hub received, with its publication time (the server's clock, the
/// same as this process's).
fn collect(sub: &Subscriber) -> Vec<(i64, v1::GraphSummary)> {
    received_messages::<v1::GraphSummary>(sub)
        .into_iter()
        .map(|g| (g.header.as_ref().map_or(0, |h| h.source_timestamp_ns), g))
        .collect()
}

async fn stats(session: &zenoh::Session, keys: &Keys) -> v1::ServerStats {
    fusion_server::client::query_stats(session, keys, Duration::from_secs(2)).await.expect("stats reply")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restarted_robot_is_accepted_within_a_second() {
    let spec = SystemSpec {
        agents: vec![AgentConfig { id: 1, duration_s: Some(8.0), ..Default::default() }],
        ..Default::default()
    };
    let mut system = System::start(spec).await.expect("the system starts");
    let keys = system.keys().clone();
    let hub = system.join().await.expect("a client joins");
    let summaries = hub.declare_subscriber(keys.server_graph()).await.unwrap();
    // robot 2 runs in this test, twice, on a session of its own, in the system's session
    let robot2 = system.join().await.expect("robot 2 joins");
    let config = |seconds| AgentConfig {
        id: 2,
        duration_s: Some(seconds),
        session_epoch_unix_ns: system.epoch_ns(),
        ..Default::default()
    };
    let first = robot_agent::agent::run(&config(2.5), &robot2, Shutdown::new().signal()).await.expect("first run");
    let restarted_ns = unix_now_ns();
    let second = robot_agent::agent::run(&config(3.0), &robot2, Shutdown::new().signal()).await.expect("second run");
    assert!(first.radar_frames > 60 && second.radar_frames > 60, "{} / {}", first.radar_frames, second.radar_frames);
    tokio::time::sleep(Duration::from_millis(300)).await;
    let after = stats(&hub, &keys).await;
    let seen = collect(&summaries);
    system.wait_agents().await.expect("robot 1 ran to the end");
    system.stop().await.expect("the system stops");

    // the new run's numbers start at 0 again: its first fused frame has a small number
    let accepted = seen
        .iter()
        .find(|(at, g)| *at > restarted_ns && g.sources.iter().any(|s| s.robot_id == 2 && s.seq < 30))
        .map(|(at, _)| at - restarted_ns)
        .expect("the restarted robot's frames are fused");
    println!("restart accepted after {} ms; rejected {:?}", accepted / 1_000_000, after.rejected);
    assert!(accepted < 1_000_000_000, "accepted {} ms after the restart", accepted / 1_000_000);
    assert_eq!(after.counters["restarts"], 1);
    assert!(!after.rejected.contains_key("duplicate_seq"), "{:?}", after.rejected);
    let fused_second: usize = seen
        .iter()
        .filter(|(at, _)| *at > restarted_ns)
        .map(|(_, g)| g.sources.iter().filter(|s| s.robot_id == 2).count())
        .sum();
    assert!(fused_second as u64 + 30 >= second.radar_frames, "{fused_second} of {} fused", second.radar_frames);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stepped_clock_is_re_estimated_within_a_second() {
    const STEP_NS: i64 = 5_000_000_000;
    let agent = |id: u32, step_ns: i64| {
        let mut c = AgentConfig { id, duration_s: Some(6.0), ..Default::default() };
        c.clock.step_at_s = Some(2.5);
        c.clock.step_ns = step_ns;
        c
    };
    let spec = SystemSpec { agents: vec![agent(1, STEP_NS), agent(2, -STEP_NS)], ..Default::default() };
    let mut system = System::start(spec).await.expect("the system starts");
    let keys = system.keys().clone();
    let hub = system.join().await.expect("a client joins");
    let summaries = hub.declare_subscriber(keys.server_graph()).await.unwrap();
    let agents = system.wait_agents().await.expect("the agents run").to_vec();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let after = stats(&hub, &keys).await;
    let seen = collect(&summaries);
    system.stop().await.expect("the system stops");

    println!("counters {:?}\nrejected {:?}", after.counters, after.rejected);
    assert_eq!(after.counters["clock_steps"], 2, "one step per robot");
    for (robot, step) in [(1u32, STEP_NS), (2, -STEP_NS)] {
        let clock = after.clocks.iter().find(|c| c.robot_id == robot).expect("a clock estimate");
        assert!((clock.offset_ns - step as f64).abs() < 5e6, "robot {robot}: offset {} ns", clock.offset_ns);
        // the frames it lost to the step: the largest jump in its fused sequence numbers
        let mut seqs: Vec<u64> =
            seen.iter().flat_map(|(_, g)| g.sources.iter().filter(|s| s.robot_id == robot).map(|s| s.seq)).collect();
        seqs.sort_unstable();
        let lost = seqs.windows(2).map(|w| w[1] - w[0] - 1).max().unwrap_or(u64::MAX);
        let sent = agents.iter().find(|a| a.robot_id == robot).unwrap().radar_frames;
        println!("robot {robot}: {} of {sent} frames fused, longest run lost {lost} frames", seqs.len());
        assert!(lost < 30, "robot {robot} lost {lost} frames in a row (30 = 1 s)");
        assert!(seqs.len() as u64 + 60 >= sent, "robot {robot}: {} of {sent} fused", seqs.len());
    }
}
