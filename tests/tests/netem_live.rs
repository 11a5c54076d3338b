//! Agents → netem (UDP) → fusion server, with the link's profile changed at run time over
//! Zenoh: the server's sequence-gap counters show the loss the profile implies, the server
//! keeps fusing, a return to the ideal profile ends the loss, and malformed control messages
//! are refused and counted while the link keeps its last good profile.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use cpml_endpoint::EndpointArgs;
use cpml_proto::keys::Keys;
use cpml_tests::{join, open, open_joined};
use fusion_server::config::FusionServerConfig;
use netem::proxy::Transport;
use netem_node::config::LinkConfig;
use netem_node::control::{self, LinkService};
use robot_agent::agent::{self, unix_now_ns};
use robot_agent::config::AgentConfig;

const LOSS: f64 = 0.2;

async fn counters(hub: &zenoh::Session, keys: &Keys) -> HashMap<String, u64> {
    fusion_server::client::query_stats(hub, keys, Duration::from_secs(2)).await.expect("server stats").counters
}

/// Messages lost between two counter snapshots, as a fraction of those sent, for one stream.
fn loss(before: &HashMap<String, u64>, after: &HashMap<String, u64>, received: &str, gaps: &str) -> f64 {
    let d = |k: &str| after.get(k).copied().unwrap_or(0) - before.get(k).copied().unwrap_or(0);
    d(gaps) as f64 / (d(gaps) + d(received)).max(1) as f64
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lossy_link_shows_in_server_counters_and_changes_at_run_time() {
    let keys = Keys::default();
    let port = std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let (tcp, udp) = (format!("tcp/127.0.0.1:{port}"), format!("udp/127.0.0.1:{port}"));
    let hub = open(&EndpointArgs::peer(&[tcp.clone(), udp], &[])).await;

    // one UDP link per robot in front of the server's udp listener, controlled over Zenoh
    let links: Vec<Arc<LinkService>> = (1..=2)
        .map(|id| {
            let config = LinkConfig {
                name: format!("robot{id}"),
                transport: Transport::Udp,
                listen: "127.0.0.1:0".into(),
                upstream: format!("127.0.0.1:{port}"),
                profile: "ideal".into(),
                seed: id,
            };
            Arc::new(LinkService::start(config.resolve(0).unwrap()).unwrap())
        })
        .collect();
    let control_session = join(&tcp, &hub).await;
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let stopped = |mut rx: tokio::sync::watch::Receiver<bool>| async move {
        let _ = rx.wait_for(|s| *s).await;
    };
    let control = {
        let (links, keys, rx) = (links.clone(), keys.clone(), stop_rx.clone());
        tokio::spawn(async move { control::serve(&control_session, &keys, &links, stopped(rx)).await })
    };
    let server = {
        let (hub, rx) = (hub.clone(), stop_rx.clone());
        tokio::spawn(async move { fusion_server::shell::run(&FusionServerConfig::default(), &hub, stopped(rx)).await })
    };
    let mut agents = Vec::new();
    for l in &links {
        // clients: a robot's traffic goes through its link, never around it
        agents.push(open_joined(&EndpointArgs::client(&[format!("udp/{}", l.local_addr())]), &hub).await);
    }
    let user = join(&tcp, &hub).await; // a client driving the links, as the sweep or CLI would
    tokio::time::sleep(Duration::from_millis(500)).await;

    let epoch = unix_now_ns();
    let runs: Vec<_> = agents
        .iter()
        .cloned()
        .enumerate()
        .map(|(i, session)| {
            let c = AgentConfig {
                id: i as u32 + 1,
                duration_s: Some(13.0),
                session_epoch_unix_ns: epoch,
                ..Default::default()
            };
            tokio::spawn(async move { agent::run(&c, &session, std::future::pending()).await })
        })
        .collect();

    tokio::time::sleep(Duration::from_secs(3)).await;
    let ideal_start = counters(&hub, &keys).await;
    tokio::time::sleep(Duration::from_secs(2)).await;
    let lossy_start = counters(&hub, &keys).await;
    let lossy = format!("name = 'lossy'\n[uplink.loss]\nmodel = 'bernoulli'\np = {LOSS}\n");
    for l in &links {
        let s = control::set_profile(&user, &keys, l.name(), &lossy, Duration::from_secs(2)).await.unwrap();
        assert_eq!((s.profile.as_str(), s.generation), ("lossy", 1));
    }
    tokio::time::sleep(Duration::from_secs(5)).await;
    let lossy_end = counters(&hub, &keys).await;

    // malformed control: refused with a reason, counted, and the link keeps its profile
    let bad =
        control::set_profile(&user, &keys, "robot1", "name = 'x'\n[uplink]\ndelay_ms = -3\n", Duration::from_secs(2))
            .await
            .unwrap_err();
    assert!(bad.to_string().contains("uplink.delay_ms"), "{bad}");
    user.put(keys.netem_config("robot1"), vec![0xffu8, 0x00, 0x13]).await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let status = control::status(&user, &keys, "robot1", Duration::from_secs(2)).await.unwrap();
    assert_eq!((status.control_rejected, status.control_accepted, status.profile.as_str()), (2, 1, "lossy"));
    assert!(status.last_rejection.as_deref().is_some_and(|r| r.contains("UTF-8")), "{status:?}");

    for l in &links {
        control::set_profile(&user, &keys, l.name(), "ideal", Duration::from_secs(2)).await.unwrap();
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    let ideal2_start = counters(&hub, &keys).await;
    tokio::time::sleep(Duration::from_secs(2)).await;
    let ideal2_end = counters(&hub, &keys).await;
    for r in runs {
        r.await.unwrap().unwrap();
    }
    let _ = stop_tx.send(true);
    server.await.unwrap().unwrap();
    control.await.unwrap().unwrap();

    let up = links[0].status().stats.uplink.link;
    let link_loss = up.lost as f64 / up.sent as f64;
    let phases = [
        ("ideal", &ideal_start, &lossy_start),
        ("lossy", &lossy_start, &lossy_end),
        ("ideal again", &ideal2_start, &ideal2_end),
    ];
    let mut pose_loss = Vec::new();
    for (name, a, b) in phases {
        let (p, r) = (loss(a, b, "poses", "seq_gaps_pose"), loss(a, b, "radar_frames", "seq_gaps_radar"));
        let cycles = b["cycles"] - a["cycles"];
        let paired = b["paired_frames"] - a["paired_frames"];
        println!("{name}: pose loss {:.3}, radar loss {:.3}, {cycles} cycles, {paired} paired frames", p, r);
        assert!(cycles > 30, "{name}: the server kept fusing ({cycles} cycles)");
        pose_loss.push((p, r, paired));
    }
    println!("robot1 uplink datagrams: {} sent, {} lost ({link_loss:.3})", up.sent, up.lost);
    // a pose is one datagram, so its loss is the profile's; a radar frame may span several
    let (p, r, paired) = pose_loss[1];
    assert!((p - LOSS).abs() < 0.05, "pose loss {p} under a {LOSS} profile");
    assert!((LOSS - 0.07..0.8).contains(&r), "radar loss {r}");
    assert!(paired > 0, "frames still pair under loss");
    for (p, r, _) in [pose_loss[0], pose_loss[2]] {
        assert!(p < 0.01 && r < 0.02, "ideal: pose loss {p}, radar loss {r}");
    }
}
