//! Two agents and the fusion server over real Zenoh sessions on loopback: frames arrive, pair,
//! clocks are estimated, latency stays low, the shipped model's occupancy frames go out, and
//! the stats queryable tells it all.

use std::time::Duration;

use cpml_proto::keys::Keys;
use cpml_proto::v1;
use cpml_tests::{free_tcp_endpoint, join, open};
use fusion_server::config::FusionServerConfig;
use prost::Message;
use robot_agent::agent::{self, unix_now_ns};
use robot_agent::config::AgentConfig;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn agents_to_server_fuse_pair_and_report() {
    let keys = Keys::default();
    let endpoint = free_tcp_endpoint();
    let hub = open(&cpml_endpoint::EndpointArgs::peer(std::slice::from_ref(&endpoint), &[])).await;
    let server_session = join(&endpoint, &hub).await;
    let agents = [join(&endpoint, &hub).await, join(&endpoint, &hub).await];
    let summaries = hub.declare_subscriber(keys.server_graph()).await.unwrap();
    let occupancy = hub.declare_subscriber(keys.occupancy_frame()).await.unwrap();

    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server_config = FusionServerConfig::default();
    let server = tokio::spawn(async move {
        let r = fusion_server::shell::run(&server_config, &server_session, async {
            let _ = stop_rx.await;
        })
        .await;
        (r, server_session)
    });
    tokio::time::sleep(Duration::from_millis(500)).await; // subscriptions and first clock syncs

    let epoch = unix_now_ns();
    let configs: Vec<AgentConfig> = [(1u32, 300_000_000i64, 50.0), (2, -300_000_000, -50.0)]
        .into_iter()
        .map(|(id, offset_ns, drift_ppm)| {
            let mut c = AgentConfig { id, duration_s: Some(6.0), session_epoch_unix_ns: epoch, ..Default::default() };
            c.clock.offset_ns = offset_ns;
            c.clock.drift_ppm = drift_ppm;
            c.clock.epoch_ns = epoch;
            c
        })
        .collect();
    let (a, b) = tokio::join!(
        agent::run(&configs[0], &agents[0], std::future::pending()),
        agent::run(&configs[1], &agents[1], std::future::pending())
    );
    let sent = a.unwrap().radar_frames + b.unwrap().radar_frames;
    tokio::time::sleep(Duration::from_millis(300)).await;

    // the stats queryable, decoded like any client would
    let stats = fusion_server::client::query_stats(&hub, &keys, Duration::from_secs(2)).await.expect("stats reply");
    let _ = stop_tx.send(());
    let (report, _s) = server.await.unwrap();
    let report = report.unwrap();

    let received = stats.counters["radar_frames"];
    let paired = stats.counters["paired_frames"];
    println!("sent {sent}, received {received}, paired {paired}, rejected {:?}", stats.rejected);
    assert!(stats.rejected.is_empty(), "{:?}", stats.rejected);
    assert!(received as f64 >= 0.99 * sent as f64, "received {received} of {sent}");
    assert!(paired as f64 >= 0.99 * received as f64, "paired {paired} of {received}");
    for clock in &stats.clocks {
        let truth = &configs[clock.robot_id as usize - 1].clock;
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
    // the budget is 2 ms at p99; the test allows for a loaded CI machine
    assert!(a2s.p99_ns < 10_000_000, "agent → server p99 {} µs", a2s.p99_ns / 1000);
    let mut n = 0;
    while let Ok(Some(s)) = summaries.try_recv() {
        let g = v1::GraphSummary::decode(&*s.payload().to_bytes()).unwrap();
        assert!(g.features == 16 && u64::from(g.nodes) * u64::from(g.nodes.saturating_sub(1)) == g.edges);
        n += 1;
    }
    assert!(n as u64 >= report.published.saturating_sub(5) && n > 100, "{n} summaries received");

    // occupancy: one frame per cycle, every current-frame voxel with a probability
    let mut frames = 0;
    while let Ok(Some(s)) = occupancy.try_recv() {
        let f = v1::OccupancyFrame::decode(&*s.payload().to_bytes()).unwrap();
        assert!(f.model.contains("shipped") && f.decision_threshold > 0.0 && f.decision_threshold < 1.0);
        assert!((f.voxel_size_m - 0.1).abs() < 1e-6);
        assert!(!f.voxels.is_empty());
        for v in &f.voxels {
            assert!((0.0..=1.0).contains(&v.probability), "probability {}", v.probability);
            assert!(!v.robot_ids.is_empty() && v.robot_ids.iter().all(|r| *r == 1 || *r == 2), "{:?}", v.robot_ids);
            assert!(v.class_id <= 4);
        }
        let l = f.latency.unwrap();
        assert!(l.inference_ns > 0 && l.published_ns >= l.received_ns && l.received_ns > 0);
        frames += 1;
    }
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
