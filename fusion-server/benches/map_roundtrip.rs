//! End-to-end map query round trips from a client on loopback: the real server (shipped model,
//! map filled by two agents for a few seconds), a client session over TCP, `get` → reply →
//! decoded `OccupancyMapReply`. Prints the median, p90 and p99 per query kind.
//!
//! `cargo bench -p fusion-server --bench map_roundtrip`

use std::time::{Duration, Instant};

use cpml_endpoint::EndpointArgs;
use cpml_proto::keys::Keys;
use cpml_tests::{free_tcp_endpoint, join, open};
use fusion_server::client::query_map;
use fusion_server::config::FusionServerConfig;
use robot_agent::config::AgentConfig;

const QUERIES: usize = 1000;

fn main() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().expect("runtime");
    rt.block_on(async {
        let keys = Keys::default();
        let endpoint = free_tcp_endpoint();
        let hub = open(&EndpointArgs::peer(std::slice::from_ref(&endpoint), &[])).await;
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let server = {
            let hub = hub.clone();
            tokio::spawn(async move {
                fusion_server::shell::run(&FusionServerConfig::default(), &hub, async {
                    let _ = stop_rx.await;
                })
                .await
            })
        };
        let agents = [join(&endpoint, &hub).await, join(&endpoint, &hub).await];
        let configs: Vec<AgentConfig> = (1..=2)
            .map(|id| AgentConfig { id, duration_s: Some(5.0), downlink: false, ..Default::default() })
            .collect();
        let (a, b) = tokio::join!(
            robot_agent::agent::run(&configs[0], &agents[0], std::future::pending()),
            robot_agent::agent::run(&configs[1], &agents[1], std::future::pending())
        );
        a.expect("agent 1");
        b.expect("agent 2");
        let client = open(&EndpointArgs::client(std::slice::from_ref(&endpoint))).await;
        tokio::time::sleep(Duration::from_millis(300)).await;
        let whole = query_map(&client, &keys, "min_p=0", Duration::from_secs(2)).await.expect("the map answers");
        println!(
            "map: {} frames, {} voxels; {QUERIES} queries per kind, one at a time",
            whole.frames, whole.map_voxels
        );
        println!("{:<34} {:>9} {:>9} {:>9} {:>11}", "query", "p50 µs", "p90 µs", "p99 µs", "reply bytes");
        for (name, params) in [
            ("point", "point=1.0,0.5,0.3"),
            ("box 2 m × 2 m", "box=-1,-1,0,1,1,2;min_p=0"),
            ("box 10 m × 10 m", "box=-5,-5,0,5,5,2;min_p=0"),
            ("grid 0.2 m, whole map", "grid=0.2"),
            ("whole map (occupied)", ""),
        ] {
            let mut us = Vec::with_capacity(QUERIES);
            let mut bytes = 0;
            for _ in 0..QUERIES {
                let t = Instant::now();
                let r = query_map(&client, &keys, params, Duration::from_secs(2)).await.expect("a reply");
                us.push(t.elapsed().as_secs_f64() * 1e6);
                bytes = prost::Message::encoded_len(&r);
            }
            us.sort_by(f64::total_cmp);
            let q = |p: f64| us[((p * us.len() as f64) as usize).min(us.len() - 1)];
            println!("{name:<34} {:>9.1} {:>9.1} {:>9.1} {bytes:>11}", q(0.5), q(0.9), q(0.99));
        }
        let _ = stop_tx.send(());
        server.await.expect("server task").expect("server");
    });
}
