//! Chaos with the real binaries: a router (`cpml router`), the fusion server and two robot
//! agents as processes of their own, a Zenoh client in the test watching. The server is
//! killed with SIGKILL mid-run and started again: occupancy must be back within 2 s of the
//! start and the map restored from its snapshot. Then the router is killed and started again:
//! every session must find it again and occupancy flow within 5 s.

use std::time::{Duration, Instant};

use cpml_endpoint::EndpointArgs;
use cpml_proto::keys::Keys;
use cpml_proto::v1;

mod support;
use support::{agent, router, server};

/// Waits for the next occupancy frame on `sub` for at most `limit`; how long it took.
async fn next_frame(
    sub: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    limit: Duration,
) -> Option<Duration> {
    let start = Instant::now();
    while sub.try_recv().ok().flatten().is_some() {} // frames from before
    tokio::time::timeout(limit, sub.recv_async()).await.ok()?.ok()?;
    Some(start.elapsed())
}

async fn map_voxels(session: &zenoh::Session, keys: &Keys) -> Option<u64> {
    // every voxel the map holds, occupied or not
    let reply = fusion_server::client::query_map(session, keys, "min_p=0", Duration::from_secs(2)).await.ok()?;
    match reply.answer? {
        v1::occupancy_map_reply::Answer::Voxels(v) => Some(v.total),
        _ => None,
    }
}

async fn stats(session: &zenoh::Session, keys: &Keys) -> Option<v1::ServerStats> {
    fusion_server::client::query_stats(session, keys, Duration::from_secs(2)).await.ok()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_server_and_the_router_come_back_from_sigkill() {
    let dir = std::env::temp_dir().join(format!("cpml-chaos-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let snapshot = dir.join("map.snapshot");
    let config = dir.join("server.toml");
    // no decay: what the map held before the crash is still there to compare after it
    std::fs::write(
        &config,
        format!(
            "[map]\ndecay_s = 0.0\n[map_snapshot]\nfile = {:?}\ninterval_s = 0.5\n",
            snapshot.display().to_string()
        ),
    )
    .unwrap();
    let endpoint = cpml_tests::free_tcp_endpoint();
    let keys = Keys::default();

    let mut router_process = router(&endpoint, &[]);
    let mut server_process = server(&endpoint, &config);
    let _agents = [agent(&endpoint, 1, &[]), agent(&endpoint, 2, &[])];
    let mut watcher_args = EndpointArgs::client(std::slice::from_ref(&endpoint));
    watcher_args.connect_retry_s = Some(10.0);
    let watcher = watcher_args.open_session(watcher_args.to_zenoh_config().unwrap(), Duration::ZERO).await.unwrap();
    let frames = watcher.declare_subscriber(keys.occupancy_frame()).await.unwrap();
    next_frame(&frames, Duration::from_secs(30)).await.expect("occupancy flows within 30 s of the start");
    tokio::time::sleep(Duration::from_secs(3)).await;

    // SIGKILL the server: no drain, no final snapshot; the last periodic one must do
    let before = map_voxels(&watcher, &keys).await.expect("a map answer");
    tokio::time::sleep(Duration::from_millis(1200)).await; // at least two snapshots since
    let killed = Instant::now();
    server_process.kill();
    assert!(before > 100, "the map holds {before} voxels");
    assert!(snapshot.exists(), "no snapshot at {}", snapshot.display());
    server_process = server(&endpoint, &config);
    let restored_at = {
        let start = Instant::now();
        loop {
            if let Some(s) = stats(&watcher, &keys).await {
                break (start.elapsed(), s);
            }
            assert!(start.elapsed() < Duration::from_secs(10), "the restarted server never answered");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    };
    let (answered, first_stats) = restored_at;
    let restored = first_stats.counters["map_restored_voxels"];
    let resumed = next_frame(&frames, Duration::from_secs(5)).await.map(|d| d + answered);
    println!(
        "server: {before} voxels before SIGKILL, {restored} restored; stats answered {:.2} s and occupancy back {:.2?} s after the restart ({:.2} s after the kill)",
        answered.as_secs_f64(),
        resumed.map(|d| d.as_secs_f64()),
        killed.elapsed().as_secs_f64()
    );
    assert!(restored >= before, "the snapshot lost voxels: {before} before, {restored} restored");
    assert!(first_stats.uptime_ns < 10_000_000_000, "a fresh process says it restarted");
    let resumed = resumed.expect("occupancy after the restart");
    assert!(resumed <= Duration::from_secs(2), "occupancy back only {resumed:?} after the restart");

    // SIGKILL the router: every session is a client of it and must find it again
    router_process.kill();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let restarted = Instant::now();
    router_process = router(&endpoint, &[]);
    let back = next_frame(&frames, Duration::from_secs(15)).await.map(|d| d.as_secs_f64());
    println!("router: occupancy back {back:?} s after its restart");
    let back = back.expect("occupancy after the router's restart");
    assert!(restarted.elapsed() <= Duration::from_secs(15) && back <= 5.0, "occupancy back only {back} s after");
    let after = stats(&watcher, &keys).await.expect("stats after both restarts");
    assert_eq!(after.counters["restarts"], 0, "the robots never restarted: {:?}", after.counters);

    watcher.close().await.unwrap();
    drop((server_process, router_process));
    std::fs::remove_dir_all(&dir).unwrap();
}
