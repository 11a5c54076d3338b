//! Two agents and the fusion server over real Zenoh sessions on loopback: frames arrive, pair,
//! clocks are estimated, latency stays low, the shipped model's occupancy frames go out, and
//! the stats queryable tells it all; the frames come back to the agents (downlink) and the
//! occupancy map answers every kind of query, and refuses malformed ones with a clear message
//! while it keeps serving; a cycle with no voxels still gets its (empty) occupancy frame.

use std::time::Duration;

use cpml_endpoint::unix_now_ns;
use cpml_proto::keys::Keys;
use cpml_proto::v1;
use cpml_system::{RunningSystem, System, SystemSpec};
use cpml_tests::{received_messages, Subscriber};
use robot_agent::agent::AgentReport;
use robot_agent::config::AgentConfig;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn agents_to_server_fuse_pair_and_report() {
    let agent = |id: u32, offset_ns: i64, drift_ppm: f64| {
        let mut c = AgentConfig { id, duration_s: Some(6.0), ..Default::default() };
        c.clock.offset_ns = offset_ns;
        c.clock.drift_ppm = drift_ppm;
        c
    };
    let spec =
        SystemSpec { agents: vec![agent(1, 300_000_000, 50.0), agent(2, -300_000_000, -50.0)], ..Default::default() };
    let Watched { system, keys, hub, summaries, occupancy, agents } = run_watched(spec).await;
    let (a, b) = (&agents[0], &agents[1]);
    let sent = a.radar_frames + b.radar_frames;
    tokio::time::sleep(Duration::from_millis(300)).await;
    for agent in [a, b] {
        let d = &agent.downlink;
        println!(
            "robot {}: {} occupancy frames back, sensor → robot p50 {} µs p99 {} µs, {} occupied voxels nearby",
            agent.robot_id,
            d.frames,
            d.latency.p50_ns / 1000,
            d.latency.p99_ns / 1000,
            d.nearby_occupied
        );
        assert!(d.frames > 100 && d.rejected == 0, "robot {}: {d:?}", agent.robot_id);
        assert!(d.latency_by_source.keys().all(|r| *r == 1 || *r == 2), "{:?}", d.latency_by_source.keys());
        assert!(d.latency.p50_ns > 0 && d.latency.p50_ns < 100_000_000, "{:?}", d.latency);
        assert!(d.nearby_voxels > 0);
    }
    map_queries(&hub, &keys).await;

    // the stats queryable, decoded like any client would
    let stats = fusion_server::client::query_stats(&hub, &keys, Duration::from_secs(2)).await.expect("stats reply");
    let epoch_ns = system.epoch_ns();
    let report = system.stop().await.expect("the system stops cleanly").server;

    let received = stats.counters["radar_frames"];
    let paired = stats.counters["paired_frames"];
    println!("sent {sent}, received {received}, paired {paired}, rejected {:?}", stats.rejected);
    assert!(stats.rejected.is_empty(), "{:?}", stats.rejected);
    assert!(received as f64 >= 0.99 * sent as f64, "received {received} of {sent}");
    // a few frames at the start and the end have no partner running yet / any more (8 of 360
    // once, under the full suite's load)
    assert!(paired as f64 >= 0.97 * received as f64, "paired {paired} of {received}");
    for clock in &stats.clocks {
        let (offset_ns, drift_ppm) = [(300_000_000, 50.0), (-300_000_000, -50.0)][clock.robot_id as usize - 1];
        let truth = cpml_sim::ClockModel { offset_ns, drift_ppm, epoch_ns, ..Default::default() };
        let now = unix_now_ns();
        let true_offset = (truth.local_ns(now) - now) as f64;
        assert!(
            (clock.offset_ns - true_offset).abs() < 1_000_000.0,
            "robot {}: offset error {} ns",
            clock.robot_id,
            clock.offset_ns - true_offset
        );
    }
    let lat =
        |stage: &str| stats.latency.iter().find(|l| l.stage == stage).unwrap_or_else(|| panic!("no {stage} latency"));
    let a2s = lat("agent_to_server");
    println!(
        "agent_to_server p50 {} µs p99 {} µs; end_to_end p99 {} µs; preprocessing p50 {} µs",
        a2s.p50_ns / 1000,
        a2s.p99_ns / 1000,
        lat("end_to_end").p99_ns / 1000,
        lat("preprocessing").p50_ns / 1000
    );
    // the latency goals are the benchmarks' and the demo's: on a shared 2-core CI machine
    // only a generous sanity bound holds (a loopback hop is ~0.1 ms; 100 ms is a broken path)
    assert!(a2s.p50_ns < 100_000_000, "agent → server p50 {} µs", a2s.p50_ns / 1000);
    let graphs: Vec<v1::GraphSummary> = received_messages(&summaries);
    for g in &graphs {
        assert!(g.features == 16 && u64::from(g.nodes) * u64::from(g.nodes.saturating_sub(1)) == g.edges);
    }
    let n = graphs.len();
    assert!(n as u64 >= report.published.saturating_sub(5) && n > 100, "{n} summaries received");

    // occupancy: one frame per cycle, every current-frame voxel with a probability
    let frames: Vec<v1::OccupancyFrame> = received_messages(&occupancy);
    for f in &frames {
        assert!(f.model.contains("shipped") && f.decision_threshold > 0.0 && f.decision_threshold < 1.0);
        assert!((f.voxel_size_m - 0.1).abs() < 1e-6);
        assert!(!f.voxels.is_empty());
        for v in &f.voxels {
            assert!((0.0..=1.0).contains(&v.probability), "probability {}", v.probability);
            assert!(!v.robot_ids.is_empty() && v.robot_ids.iter().all(|r| *r == 1 || *r == 2), "{:?}", v.robot_ids);
            assert!(v.class_id <= 4);
        }
        let l = f.latency.as_ref().unwrap();
        assert!(l.inference_ns > 0 && l.published_ns >= l.received_ns && l.received_ns > 0);
    }
    let frames = frames.len();
    assert!(frames as u64 >= report.occupancy_published.saturating_sub(5) && frames > 100, "{frames} occupancy frames");
    assert_eq!(report.inference_failures, 0);
    assert!(report.inference_dropped <= 5, "{} cycles dropped by the model", report.inference_dropped);
    // the shipped model against the labeller's ground truth: far from chance on this scene
    let online = report.online;
    println!("online precision {:.3} recall {:.3} F1 {:.3}", online.precision(), online.recall(), online.f1());
    assert!(online.f1() > 0.7, "online F1 {}", online.f1());
    assert!(stats.counters["online_tp"] + stats.counters["online_fn"] > 0);
    println!("inference p50 {} µs", lat("inference").p50_ns / 1000);
}

/// A cycle whose points the filters all remove (a lone robot that sees only what lies beyond
/// the arena box, say) has a graph without nodes. It still gets its occupancy frame, empty, and the model is not asked:
/// an empty frame is an answer ("nothing seen"), not a failure, and the robots go on
/// receiving one frame per cycle.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cycle_with_no_voxels_gets_an_empty_occupancy_frame() {
    use fusion_core::filters::Filter;
    let mut spec = SystemSpec {
        agents: [1, 2].map(|id| AgentConfig { id, duration_s: Some(3.0), ..Default::default() }).to_vec(),
        ..Default::default()
    };
    // nothing the radars see lies 10–11 m above the floor
    spec.server.filters = vec![Filter::Height { min_m: 10.0, max_m: 11.0 }];
    let Watched { system, keys, hub, summaries, occupancy, agents } = run_watched(spec).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let stats = fusion_server::client::query_stats(&hub, &keys, Duration::from_secs(2)).await.expect("stats reply");
    let report = system.stop().await.expect("the system stops cleanly").server;

    let graphs: Vec<v1::GraphSummary> = received_messages(&summaries);
    let frames: Vec<v1::OccupancyFrame> = received_messages(&occupancy);
    println!(
        "{} cycles, {} occupancy frames published, {} received, failures {}, dropped {}",
        report.counters.cycles,
        report.occupancy_published,
        frames.len(),
        report.inference_failures,
        report.inference_dropped
    );
    assert!(graphs.len() > 50 && graphs.iter().all(|g| g.nodes == 0), "{} summaries", graphs.len());
    assert_eq!(report.inference_failures, 0, "an empty graph is not a model failure");
    assert_eq!(report.occupancy_published + report.inference_dropped, report.counters.cycles);
    let counter = |name: &str| stats.counters[name];
    assert!(counter("occupancy_frames") > 50 && counter("occupancy_empty") == counter("occupancy_frames"));
    assert!(stats.rejected.is_empty(), "{:?}", stats.rejected);
    assert!(frames.len() as u64 + 5 >= report.occupancy_published && frames.len() > 50, "{} frames", frames.len());
    for f in &frames {
        assert!(f.voxels.is_empty() && !f.sources.is_empty() && f.latency.is_some(), "{f:?}");
    }
    for a in &agents {
        assert!(a.downlink.frames > 50 && a.downlink.rejected == 0, "robot {}: {:?}", a.robot_id, a.downlink);
    }
}

/// A system whose agents have run to their end, and a client of its own (so what it saw
/// crossed Zenoh from the server's session) subscribed to cycle summaries and occupancy frames.
struct Watched {
    system: RunningSystem,
    keys: Keys,
    hub: zenoh::Session,
    summaries: Subscriber,
    occupancy: Subscriber,
    agents: Vec<AgentReport>,
}

async fn run_watched(spec: SystemSpec) -> Watched {
    let mut system = System::start(spec).await.expect("the system starts");
    let keys = system.keys().clone();
    let hub = system.join().await.expect("a client joins");
    let summaries = hub.declare_subscriber(keys.server_graph()).await.unwrap();
    let occupancy = hub.declare_subscriber(keys.occupancy_frame()).await.unwrap();
    let agents = system.wait_agents().await.expect("the agents run").to_vec();
    Watched { system, keys, hub, summaries, occupancy, agents }
}

/// Every kind of map query against the live map, and malformed ones.
async fn map_queries(client: &zenoh::Session, keys: &Keys) {
    use v1::occupancy_map_reply::Answer;
    let ask = |params: &'static str| fusion_server::client::query_map(client, keys, params, Duration::from_secs(2));
    let whole = ask("min_p=0").await.expect("the whole map");
    assert!(whole.frames > 100 && whole.map_voxels > 0, "{} frames, {} voxels", whole.frames, whole.map_voxels);
    assert!(whole.map_timestamp_ns >= whole.newest_frame_ns && whole.newest_frame_age_ns > 0);
    let Some(Answer::Voxels(all)) = whole.answer else { panic!("not a voxel list") };
    assert_eq!(all.total as usize, all.voxels.len());
    let occupied = match ask("").await.unwrap().answer {
        Some(Answer::Voxels(v)) => v,
        other => panic!("{other:?}"),
    };
    assert!(occupied.total > 0 && occupied.total <= all.total);
    assert!(occupied.voxels.iter().all(|v| v.probability > 0.5 && !v.robot_ids.is_empty()));
    // the voxel of the first occupied one, asked as a point and as a box around its centre
    let v = &occupied.voxels[0];
    let c = |i: i32| (f64::from(i) + 0.5) * 0.1;
    let point = format!("point={},{},{}", c(v.ix), c(v.iy), c(v.iz));
    let reply = fusion_server::client::query_map(client, keys, &point, Duration::from_secs(2)).await.unwrap();
    let Some(Answer::Point(p)) = reply.answer else { panic!("not a point") };
    assert!(p.known && p.occupied && (p.ix, p.iy, p.iz) == (v.ix, v.iy, v.iz), "{p:?}");
    let boxed =
        format!("box={},{},{},{},{},{}", c(v.ix) - 0.01, c(v.iy) - 0.01, c(v.iz) - 0.01, c(v.ix), c(v.iy), c(v.iz));
    let reply = fusion_server::client::query_map(client, keys, &boxed, Duration::from_secs(2)).await.unwrap();
    let Some(Answer::Voxels(b)) = reply.answer else { panic!("not a voxel list") };
    assert_eq!(b.voxels.iter().map(|x| (x.ix, x.iy, x.iz)).collect::<Vec<_>>(), vec![(v.ix, v.iy, v.iz)]);
    let Some(Answer::Grid(g)) = ask("grid=0.5").await.unwrap().answer else { panic!("not a grid") };
    assert_eq!(g.cells.len(), (g.width * g.height) as usize);
    assert!(g.cells.iter().any(|c| *c as i8 > 50), "no occupied cell in the grid");
    // malformed selectors: an error reply that says what is wrong, and the map keeps serving
    for (params, expect) in [
        ("box=0,0,zero,1,1,1", "'zero' is not a number"),
        ("box=5,0,0,1,1,1", "inverted along x"),
        ("grid=0.001", "between the voxel size"),
        ("box=-1e5,-1e5,0,1e5,1e5,2", "max_extent_m"),
        ("grid=0.1;box=-90,-90,0,90,90,2", "max_grid_cells"),
        ("colour=red", "unknown selector parameter"),
    ] {
        let e = ask(params).await.expect_err(params).to_string();
        assert!(e.contains(expect), "{params}: {e}");
    }
    assert!(ask("limit=1").await.is_ok(), "the map stopped serving after bad queries");
    let stats = fusion_server::client::query_stats(client, keys, Duration::from_secs(2)).await.unwrap();
    assert_eq!(stats.counters["map_query_errors"], 6);
    assert!(stats.counters["map_queries"] >= 6 && stats.counters["map_frames"] > 100);
}
