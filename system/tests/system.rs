//! The system library end to end over real Zenoh on loopback: two robots, robot 1 behind a
//! lossy UDP link and robot 2 connected directly, started and stopped as one; the report's
//! agents, server, link and observer figures agree with each other and with the profile.

use std::path::Path;

use cpml_system::{LinkSpec, Network, System, SystemError, SystemSpec};
use netem::profiles::LinkProfile;
use netem::proxy::Transport;
use robot_agent::config::AgentConfig;

const LOSS: f64 = 0.1;

fn agent(id: u32) -> AgentConfig {
    AgentConfig { id, duration_s: Some(4.0), ..Default::default() }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_robots_one_link_start_stop_and_report() {
    let profile = LinkProfile::from_toml(
        &format!("name = 'lossy'\n[uplink]\ndelay_ms = 2.0\n[uplink.loss]\nmodel = 'bernoulli'\np = {LOSS}\n"),
        "test profile",
        Path::new("."),
    )
    .unwrap();
    let spec = SystemSpec {
        agents: vec![agent(2), agent(1)], // any order: the report is in robot order
        links: Some(LinkSpec {
            robots: vec![1],
            transport: Transport::Udp,
            profile,
            seed: 7,
            scheduling: Default::default(),
        }),
        ..Default::default()
    };
    let mut system = System::start(spec).await.expect("the system starts");
    assert_eq!(system.links().len(), 1, "one link: robot 2 has none");
    assert_eq!(system.links()[0].name(), "robot1");
    assert!(system.listen().iter().any(|e| e.starts_with("udp/")), "the hub listens on the links' transport");
    let agents = system.wait_agents().await.expect("the agents ran").to_vec();
    let report = system.stop().await.expect("the system stops cleanly");

    assert_eq!(report.agents.iter().map(|a| a.robot_id).collect::<Vec<_>>(), [1, 2]);
    assert_eq!(report.agents, agents, "stop() keeps the reports of agents that already ended");
    for a in &report.agents {
        // 30 Hz radar for 4 s
        assert!((110..=125).contains(&a.radar_frames), "robot {}: {} frames", a.robot_id, a.radar_frames);
        assert!(a.poses > a.radar_frames, "robot {}: {} poses", a.robot_id, a.poses);
    }
    let sent: u64 = report.agents.iter().map(|a| a.radar_frames).sum();
    let robot2 = report.agents[1].radar_frames;
    let server = &report.server;
    let received = server.counters.radar_frames;
    println!(
        "sent {sent}, received {received}, paired {}, cycles {}, rejected {:?}",
        server.pairing.paired_frames, server.counters.cycles, server.counters.rejected
    );
    assert!(received < sent, "robot 1's link lost frames: {received} of {sent} arrived");
    assert!(received as f64 >= robot2 as f64 + 0.5 * report.agents[0].radar_frames as f64, "{received}");
    assert!(server.counters.rejected.is_empty(), "{:?}", server.counters.rejected);
    assert!(server.pairing.paired_frames > received / 2, "{:?}", server.pairing);
    assert!(server.clocks.contains_key(&1) && server.clocks.contains_key(&2), "both clocks estimated");
    let gaps: u64 = server.counters.seq_gaps.values().sum();
    assert!(gaps > 0, "the server saw robot 1's losses as sequence gaps");

    // the link's own counters: what went in came out or was lost, at about the profile's rate
    assert_eq!(report.links.len(), 1);
    let link = &report.links[0];
    assert_eq!((link.link.as_str(), link.profile.as_str()), ("robot1", "lossy"));
    let up = &link.stats.uplink.link;
    // (a few datagrams may still be on their way when the status is read: 7 once, under a
    // clean-clone CI run's load)
    let accounted = up.delivered + up.lost + up.queue_drops + up.outage_drops + up.harq_losses - up.duplicated;
    assert!(accounted <= up.sent && up.sent - accounted <= 20, "{up:?}");
    let loss = up.lost as f64 / up.sent as f64;
    assert!(up.sent > 300 && (0.04..0.2).contains(&loss), "{} datagrams, loss {loss:.3}", up.sent);
    let down = &link.stats.downlink.link;
    assert!(down.delivered > 50 && down.lost == 0, "occupancy came back through the link: {down:?}");

    // the observer on the hub saw every summary the server published
    let seen = report.observed.counts;
    assert!(seen.graph_summaries + 2 >= server.published && seen.graph_summaries > 50, "{seen:?}");
    // the server stops before the observer does: a frame still on robot 1's 2 ms link when the
    // agents end reaches only the observer (it happened once in a full run: 227 seen, 226)
    assert!(seen.radar > 0 && seen.radar <= received + 2, "{seen:?}");
    assert!(report.observed.radar.is_empty(), "arrivals are recorded only when asked");
    assert!(report.epoch_ns > 0);
}

#[tokio::test]
async fn a_bad_spec_fails_before_anything_starts_and_names_the_field() {
    let bad_agent = AgentConfig { duration_s: Some(-1.0), ..agent(1) };
    let err = System::start(SystemSpec { agents: vec![bad_agent], ..Default::default() }).await.err().unwrap();
    assert!(matches!(err, SystemError::Config(_)) && err.to_string().contains("duration_s"), "{err}");

    let ideal = LinkProfile::shipped("ideal").unwrap();
    let behind_router = SystemSpec {
        agents: vec![agent(1)],
        network: Network::Router { server: Default::default(), robots: Default::default() },
        links: Some(LinkSpec {
            robots: vec![],
            transport: Transport::Udp,
            profile: ideal,
            seed: 1,
            scheduling: Default::default(),
        }),
        ..Default::default()
    };
    let err = System::start(behind_router).await.err().unwrap();
    assert!(err.to_string().starts_with("links:"), "{err}");

    let twice = SystemSpec { agents: vec![agent(1), agent(1)], ..Default::default() };
    let err = System::start(twice).await.err().unwrap();
    assert!(err.to_string().contains("robot 1 appears twice"), "{err}");
    // a robot of a three-robot session that the (two-robot) server does not know
    let stranger = SystemSpec { agents: vec![AgentConfig { robots: 3, ..agent(3) }], ..Default::default() };
    let err = System::start(stranger).await.err().unwrap();
    assert!(err.to_string().contains("server.robots"), "{err}");

    let bad_listen = SystemSpec { network: Network::Hub { listen: vec!["bogus".into()] }, ..Default::default() };
    let err = System::start(bad_listen).await.err().unwrap();
    assert!(err.to_string().contains("bogus"), "{err}");
}

/// Robot 1 behind a 150 ms link each way from the start: a clock-sync round trip of 300 ms,
/// three exchange intervals. The exchanges overlap, so its clock is estimated from the first
/// answers and its frames are fused with robot 2's (under a deadline longer than its transit).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_robot_behind_a_slow_link_from_the_start_is_estimated_and_fused() {
    let profile = LinkProfile::from_toml(
        "name = 'slow'\n[uplink]\ndelay_ms = 150.0\n[downlink]\ndelay_ms = 150.0\n",
        "test profile",
        Path::new("."),
    )
    .unwrap();
    let mut server = fusion_server::config::FusionServerConfig { fusion_deadline_ms: 400.0, ..Default::default() };
    server.model.enabled = false; // the pairing is the question here, not the occupancy
    let spec = SystemSpec {
        server,
        agents: vec![
            AgentConfig { duration_s: Some(5.0), ..agent(1) },
            AgentConfig { duration_s: Some(5.0), ..agent(2) },
        ],
        links: Some(LinkSpec {
            robots: vec![1],
            transport: Transport::Udp,
            profile,
            seed: 3,
            scheduling: Default::default(),
        }),
        ..Default::default()
    };
    let mut system = System::start(spec).await.expect("the system starts");
    system.wait_agents().await.expect("the agents ran");
    let report = system.stop().await.expect("the system stops cleanly");
    let server = &report.server;
    println!("clocks {:?}, pairing {:?}, clock failures {}", server.clocks, server.pairing, server.clock_failures);
    assert!(server.clocks.contains_key(&1), "robot 1's clock was estimated: {:?}", server.clocks);
    let robot1 = report.agents[0].radar_frames;
    // robot 1's first second goes to its session start and first estimate; after it, its
    // frames pair with robot 2's
    assert!(
        server.pairing.paired_sets as f64 > 0.5 * robot1 as f64,
        "{} pairs of {robot1} robot 1 frames: {:?}",
        server.pairing.paired_sets,
        server.pairing
    );
}
