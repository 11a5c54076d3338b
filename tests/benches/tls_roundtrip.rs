//! What TLS costs a Zenoh round trip through a router: a query from one client to a
//! queryable on another, through a plain TCP router and through a TLS router (the
//! deployment's own certificates), interleaved in one run so both see the same machine.
//! `cargo bench -p cpml-tests --bench tls_roundtrip` (release); prints p50 / p99 per transport.

use std::time::{Duration, Instant};

use cpml_endpoint::tls::{new_ca, router_certificate};
use cpml_endpoint::{EndpointArgs, Mode};

const ROUNDS: usize = 5_000;

async fn open(args: &EndpointArgs) -> zenoh::Session {
    zenoh::open(args.to_zenoh_config().expect("a valid config")).await.expect("a session")
}

/// A router on `endpoint` and two clients of it: one answering `bench/echo`, one asking.
async fn path(router: EndpointArgs, client: EndpointArgs) -> [zenoh::Session; 3] {
    let router = open(&router).await;
    let answering = open(&client).await;
    answering
        .declare_queryable("bench/echo")
        .callback(|q| {
            use zenoh::Wait;
            let _ = q.reply("bench/echo", [0u8; 64]).wait();
        })
        .background()
        .await
        .expect("a queryable");
    let asking = open(&client).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    [router, answering, asking]
}

async fn round_trip(asking: &zenoh::Session) -> Duration {
    let start = Instant::now();
    let replies = asking.get("bench/echo").timeout(Duration::from_secs(2)).await.expect("a query");
    replies.recv_async().await.expect("an answer");
    start.elapsed()
}

/// `cpml_stats::quantile` of the round trips, µs.
fn quantile(sorted: &[Duration], q: f64) -> f64 {
    cpml_stats::quantile(sorted, q).map_or(f64::NAN, |d| d.as_secs_f64() * 1e6)
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let dir = std::env::temp_dir().join(format!("cpml-tls-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let ca = new_ca().unwrap();
    let cert = router_certificate(&ca, &["127.0.0.1".into()]).unwrap();
    let file = |name: &str, text: &str| {
        std::fs::write(dir.join(name), text).unwrap();
        Some(dir.join(name))
    };
    let free = || std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let router = |endpoint: String| EndpointArgs {
        mode: Some(Mode::Router),
        listen: vec![endpoint],
        no_multicast_scouting: true,
        ..Default::default()
    };
    let (tcp, tls) = (format!("tcp/127.0.0.1:{}", free()), format!("tls/127.0.0.1:{}", free()));
    let plain = path(router(tcp.clone()), EndpointArgs::client(std::slice::from_ref(&tcp))).await;
    let secure = path(
        EndpointArgs {
            tls_cert: file("router.pem", &cert.certificate),
            tls_key: file("router-key.pem", &cert.private_key),
            ..router(tls.clone())
        },
        EndpointArgs { tls_ca: file("ca.pem", &ca.certificate), ..EndpointArgs::client(std::slice::from_ref(&tls)) },
    )
    .await;
    let (mut over_tcp, mut over_tls) = (Vec::with_capacity(ROUNDS), Vec::with_capacity(ROUNDS));
    for _ in 0..200 {
        round_trip(&plain[2]).await;
        round_trip(&secure[2]).await;
    }
    for _ in 0..ROUNDS {
        over_tcp.push(round_trip(&plain[2]).await);
        over_tls.push(round_trip(&secure[2]).await);
    }
    over_tcp.sort_unstable();
    over_tls.sort_unstable();
    let load = cpml_stats::load_average();
    println!("query round trip through a router, {ROUNDS} each, interleaved (load {load})");
    for (name, d) in [("tcp", &over_tcp), ("tls", &over_tls)] {
        println!("  {name}: p50 {:7.1} µs   p99 {:7.1} µs", quantile(d, 0.5), quantile(d, 0.99));
    }
    println!("  tls / tcp at p50: {:.2}", quantile(&over_tls, 0.5) / quantile(&over_tcp, 0.5));
    for s in plain.into_iter().chain(secure) {
        s.close().await.unwrap();
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
