//! Agents → netem (UDP) → fusion server, with the link's profile changed at run time over
//! Zenoh: the server's sequence-gap counters show the loss the profile implies, the server
//! keeps fusing, a return to the ideal profile ends the loss, and malformed control messages
//! are refused and counted while the link keeps its last good profile.

use std::collections::HashMap;
use std::time::Duration;

use cpml_proto::keys::Keys;
use cpml_system::{LinkSpec, System, SystemSpec};
use netem::profiles::LinkProfile;
use netem::proxy::Transport;
use netem_node::control;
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
    let agents = (1..=2).map(|id| AgentConfig { id, duration_s: Some(13.0), ..Default::default() }).collect();
    let ideal = LinkProfile::shipped("ideal").unwrap();
    let spec = SystemSpec {
        agents,
        // one UDP link per robot in front of the server's udp listener, controlled over Zenoh;
        // the robots are clients behind them: their traffic goes through the link, never around it
        links: Some(LinkSpec {
            robots: Vec::new(),
            transport: Transport::Udp,
            profile: ideal,
            seed: 0,
            scheduling: Default::default(),
        }),
        ..Default::default()
    };
    let mut system = System::start(spec).await.expect("the system starts");
    let (keys, links) = (system.keys().clone(), system.links().to_vec());
    let hub = system.hub().clone();
    let user = system.join().await.expect("a client joins"); // drives the links, as the sweep or CLI would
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
    system.wait_agents().await.expect("the agents ran");
    user.close().await.unwrap();
    let report = system.stop().await.expect("the system stops cleanly");
    assert_eq!(report.links.len(), 2);

    let up = report.links[0].stats.uplink.link;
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
    // ideal loses nothing on the link; the machine can (1.5 % of poses once, in a clean-clone
    // CI run; 0 in every run alone): well apart from the 20 % above
    for (p, r, _) in [pose_loss[0], pose_loss[2]] {
        assert!(p < 0.03 && r < 0.03, "ideal: pose loss {p}, radar loss {r}");
    }
}
