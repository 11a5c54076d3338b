//! End-to-end map query round trips from a client on loopback: the real server (shipped model,
//! map filled by two agents for a few seconds), a client session over TCP, `get` → replies →
//! one decoded `OccupancyMapReply`. The same queries then go to a hall split between two
//! servers (west and east of x = 0, docs/regions.md), where every query gets both servers'
//! replies and merges them. Prints the median, p90 and p99 per query kind for each, and the
//! split's medians over the single server's, from one run.
//!
//! `cargo bench -p fusion-server --bench map_roundtrip`

use std::time::{Duration, Instant};

use cpml_endpoint::EndpointArgs;
use cpml_system::{System, SystemSpec};
use fusion_core::region::Region;
use fusion_server::client::query_map;
use fusion_server::config::FusionServerConfig;
use fusion_server::regions::RegionsConfig;
use robot_agent::config::AgentConfig;

const QUERIES: usize = 1000;

const KINDS: [(&str, &str); 5] = [
    ("point", "point=1.0,0.5,0.3"),
    ("box 2 m × 2 m", "box=-1,-1,0,1,1,2;min_p=0"),
    ("box 10 m × 10 m", "box=-5,-5,0,5,5,2;min_p=0"),
    ("grid 0.2 m, whole map", "grid=0.2"),
    ("whole map (occupied)", ""),
];

/// A server owning `primary` of a hall split at x = 0, standing by for `standby`.
fn split_server(primary: &str, standby: &str) -> FusionServerConfig {
    let regions = RegionsConfig {
        area: vec![Region::x_band("west", -100.0, 0.0), Region::x_band("east", 0.0, 100.0)],
        primary: vec![primary.into()],
        standby: vec![standby.into()],
        ..Default::default()
    };
    FusionServerConfig { regions, ..Default::default() }
}

/// Fills the map(s) of `spec`'s system and times every query kind: (p50, p90, p99 µs, bytes).
async fn measure(mut spec: SystemSpec, label: &str) -> Vec<[f64; 4]> {
    spec.agents =
        (1..=2).map(|id| AgentConfig { id, duration_s: Some(5.0), downlink: false, ..Default::default() }).collect();
    let mut system = System::start(spec).await.expect("the system starts");
    system.wait_agents().await.expect("the agents ran");
    let keys = system.keys().clone();
    let client = zenoh::open(EndpointArgs::client(&[system.endpoint().to_owned()]).to_zenoh_config().unwrap())
        .await
        .expect("a client session");
    tokio::time::sleep(Duration::from_millis(300)).await;
    let whole = query_map(&client, &keys, "min_p=0", Duration::from_secs(2)).await.expect("the map answers");
    println!(
        "\n{label}: {} frames, {} voxels, regions {:?}; {QUERIES} queries per kind, one at a time",
        whole.frames, whole.map_voxels, whole.regions
    );
    println!("{:<34} {:>9} {:>9} {:>9} {:>11}", "query", "p50 µs", "p90 µs", "p99 µs", "reply bytes");
    let mut rows = Vec::new();
    for (name, params) in KINDS {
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
        rows.push([q(0.5), q(0.9), q(0.99), bytes as f64]);
    }
    client.close().await.expect("closing the client");
    system.stop().await.expect("the system stops cleanly");
    rows
}

fn main() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().expect("runtime");
    rt.block_on(async {
        let one = measure(SystemSpec::default(), "one server").await;
        let split = SystemSpec {
            server: split_server("west", "east"),
            more_servers: vec![split_server("east", "west")],
            ..Default::default()
        };
        let two = measure(split, "two servers, one region each (every query merges two replies)").await;
        println!("\n{:<34} {:>12} {:>12}", "two servers / one", "p50 ratio", "p99 ratio");
        for ((name, _), (a, b)) in KINDS.iter().zip(one.iter().zip(&two)) {
            println!("{name:<34} {:>12.2} {:>12.2}", b[0] / a[0], b[2] / a[2]);
        }
    });
}
