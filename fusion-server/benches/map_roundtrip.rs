//! End-to-end map query round trips from a client on loopback: the real server (shipped model,
//! map filled by two agents for a few seconds), a client session over TCP, `get` → reply →
//! decoded `OccupancyMapReply`. Prints the median, p90 and p99 per query kind.
//!
//! `cargo bench -p fusion-server --bench map_roundtrip`

use std::time::{Duration, Instant};

use cpml_endpoint::EndpointArgs;
use cpml_system::{System, SystemSpec};
use fusion_server::client::query_map;
use robot_agent::config::AgentConfig;

const QUERIES: usize = 1000;

fn main() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().expect("runtime");
    rt.block_on(async {
        let agents = (1..=2).map(|id| AgentConfig { id, duration_s: Some(5.0), downlink: false, ..Default::default() });
        let spec = SystemSpec { agents: agents.collect(), ..Default::default() };
        let mut system = System::start(spec).await.expect("the system starts");
        system.wait_agents().await.expect("the agents ran");
        let keys = system.keys().clone();
        let client = zenoh::open(EndpointArgs::client(&[system.endpoint().to_owned()]).to_zenoh_config().unwrap())
            .await
            .expect("a client session");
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
            let q = |p: f64| cpml_stats::quantile(&us, p).unwrap_or(f64::NAN);
            println!("{name:<34} {:>9.1} {:>9.1} {:>9.1} {bytes:>11}", q(0.5), q(0.9), q(0.99));
        }
        client.close().await.expect("closing the client");
        system.stop().await.expect("the system stops cleanly");
    });
}
