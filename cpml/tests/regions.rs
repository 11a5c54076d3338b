//! A hall split between two fusion servers over a mesh of two Zenoh routers, with the real
//! binaries: robots 1 and 2 are clients of router A, robots 3 and 4 of router B, the west
//! server of A and the east server of B, each the other's standby. Checked: every frame a
//! robot publishes is fused by a server — crossings included —, a whole-map query from either
//! router gets both servers' parts, disjoint, merged into one answer; when the west server is
//! killed the east one takes its region within 5 s, and gives it back when it returns.

use std::collections::BTreeSet;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use prost::Message;

use cpml_endpoint::{query::all_replies, unix_now_ns, EndpointArgs};
use cpml_proto::keys::Keys;
use cpml_proto::{v1, wire};
use robot_agent::config::AgentConfig;

mod support;
use support::{agent, router, server};

const ROBOTS: u32 = 4;
/// The session times whose frames are checked, s (the agents start and sync before).
const WINDOW_S: (f64, f64) = (6.0, 15.0);
const MARGIN_M: f64 = 1.0;

/// The x of a north–south boundary that the most robots cross during the window (nearest the
/// middle of the arena among equals), and those robots with their crossing times.
fn boundary(session: &cpml_sim::Session) -> (f64, Vec<(u32, f64)>) {
    let arena = session.spec().layout.arena;
    let times: Vec<f64> =
        (0..=((WINDOW_S.1 - WINDOW_S.0) * 20.0) as usize).map(|k| WINDOW_S.0 + k as f64 / 20.0).collect();
    let crossings = |x_b: f64| -> Vec<(u32, f64)> {
        session
            .robot_ids()
            .filter_map(|r| {
                let side = |t: f64| session.body_pose(r, t).position.x < x_b;
                times.windows(2).find(|w| side(w[0]) != side(w[1])).map(|w| (r, w[1]))
            })
            .collect()
    };
    let mid = (arena.x_min_m + arena.x_max_m) / 2.0;
    let candidates = (0..=40).map(|k| arena.x_min_m + 2.0 + k as f64 * (arena.x_max_m - arena.x_min_m - 4.0) / 40.0);
    let best = candidates
        .max_by(|a, b| crossings(*a).len().cmp(&crossings(*b).len()).then((b - mid).abs().total_cmp(&(a - mid).abs())))
        .expect("candidates");
    (best, crossings(best))
}

fn server_config(dir: &Path, name: &str, primary: &str, standby: &str, x_b: f64) -> std::path::PathBuf {
    let path = dir.join(format!("{name}.toml"));
    let text = format!(
        "robots = [1, 2, 3, 4]\n[graph]\nfeatures = \"fleet\"\n[map]\ndecay_s = 0.0\n[regions]\nprimary = [\"{primary}\"]\nstandby = [\"{standby}\"]\nhandover_margin_m = {MARGIN_M}\ntakeover_after_ms = 1000\n\
         [[regions.area]]\nname = \"west\"\nx_min_m = -100.0\nx_max_m = {x_b}\ny_min_m = -100.0\ny_max_m = 100.0\n\
         [[regions.area]]\nname = \"east\"\nx_min_m = {x_b}\nx_max_m = 100.0\ny_min_m = -100.0\ny_max_m = 100.0\n"
    );
    std::fs::write(&path, text).unwrap();
    path
}

/// What the watcher saw, each with its arrival time (Unix ns).
#[derive(Default)]
struct Seen {
    /// (robot, seq, capture time in the robot's clock = true time here).
    radar: Vec<(u32, u64, i64)>,
    /// Frames every graph summary fused: (robot, seq, capture time).
    fused: BTreeSet<(u32, u64, i64)>,

    /// Occupancy frames: (arrival, regions).
    frames: Vec<(i64, Vec<String>)>,
}

/// A subscriber on `key` that hands each payload and the record to `note`.
async fn subscribe(
    session: &zenoh::Session,
    key: String,
    seen: &Arc<Mutex<Seen>>,
    note: impl Fn(&[u8], &mut Seen) + Send + Sync + 'static,
) -> zenoh::pubsub::Subscriber<()> {
    let seen = seen.clone();
    let callback = move |sample: zenoh::sample::Sample| note(&sample.payload().to_bytes(), &mut seen.lock().unwrap());
    session.declare_subscriber(key).callback(callback).await.unwrap()
}

async fn watch(session: &zenoh::Session, keys: &Keys, seen: &Arc<Mutex<Seen>>) -> Vec<zenoh::pubsub::Subscriber<()>> {
    vec![
        subscribe(session, keys.all_robots("radar"), seen, |bytes, seen| {
            if let Ok((frame, _)) = wire::decode_radar_frame(bytes) {
                let h = frame.header.unwrap_or_default();
                seen.radar.push((h.robot_id, h.seq, h.source_timestamp_ns));
            }
        })
        .await,
        subscribe(session, keys.server_graph(), seen, |bytes, seen| {
            if let Ok(g) = v1::GraphSummary::decode(bytes) {
                seen.fused.extend(g.sources.iter().map(|f| (f.robot_id, f.seq, f.source_timestamp_ns)));
            }
        })
        .await,
        subscribe(session, keys.occupancy_frame(), seen, |bytes, seen| {
            if let Ok(f) = v1::OccupancyFrame::decode(bytes) {
                seen.frames.push((unix_now_ns(), f.regions));
            }
        })
        .await,
    ]
}

/// Every server's own map reply to a whole-map query (`min_p=0`: every voxel held).
async fn map_parts(session: &zenoh::Session, keys: &Keys) -> Vec<v1::OccupancyMapReply> {
    let key = format!("{}?min_p=0", keys.occupancy_map());
    let replies = all_replies(session, &key, Duration::from_secs(3)).await.expect("map replies");
    replies.iter().map(|b| v1::OccupancyMapReply::decode(&**b).expect("a map reply")).collect()
}

fn voxels(reply: &v1::OccupancyMapReply) -> Vec<(i32, i32, i32)> {
    match &reply.answer {
        Some(v1::occupancy_map_reply::Answer::Voxels(v)) => v.voxels.iter().map(|x| (x.ix, x.iy, x.iz)).collect(),
        _ => panic!("a voxel list"),
    }
}

/// The two servers' parts: one per region, disjoint, each inside its region.
fn assert_split(parts: &[v1::OccupancyMapReply], x_b: f64, when: &str) {
    let regions: BTreeSet<Vec<String>> = parts.iter().map(|p| p.regions.clone()).collect();
    let expected: BTreeSet<Vec<String>> = [vec!["west".to_owned()], vec!["east".to_owned()]].into();
    assert_eq!(regions, expected, "{when}: one reply per region");
    let mut all = BTreeSet::new();
    for p in parts {
        let west = p.regions == ["west"];
        for (ix, iy, iz) in voxels(p) {
            let x = (f64::from(ix) + 0.5) * f64::from(p.voxel_size_m);
            assert_eq!(x < x_b, west, "{when}: voxel at x = {x:.2} m answered by the {:?} server", p.regions);
            assert!(all.insert((ix, iy, iz)), "{when}: voxel {ix},{iy},{iz} answered twice");
        }
    }
    assert!(parts.iter().all(|p| !voxels(p).is_empty()), "{when}: both maps hold voxels");
}

/// Waits (up to `limit`) for an occupancy frame after `since_ns` whose regions satisfy `ok`;
/// its delay after `since_ns`.
async fn frame_with(
    seen: &Arc<Mutex<Seen>>,
    since_ns: i64,
    limit: Duration,
    ok: impl Fn(&[String]) -> bool,
) -> Option<f64> {
    let deadline = tokio::time::Instant::now() + limit;
    loop {
        if let Some((t, _)) = seen.lock().unwrap().frames.iter().find(|(t, r)| *t > since_ns && ok(r)) {
            return Some((t - since_ns) as f64 / 1e9);
        }
        if tokio::time::Instant::now() > deadline {
            return None;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_servers_share_a_hall_hand_robots_over_and_fail_over() {
    let epoch_ns = unix_now_ns();
    let spec = AgentConfig { robots: ROBOTS as usize, session_epoch_unix_ns: epoch_ns, ..Default::default() }
        .session_spec()
        .unwrap();
    let session = cpml_sim::Session::new(spec).unwrap();
    let (x_b, crossing) = boundary(&session);
    println!("boundary at x = {x_b:.2} m; crossings (robot, session s): {crossing:?}");
    assert!(crossing.len() >= 2, "fewer than two robots cross any boundary in the window: {crossing:?}");

    let dir = std::env::temp_dir().join(format!("cpml-regions-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let west_toml = server_config(&dir, "west", "west", "east", x_b);
    let east_toml = server_config(&dir, "east", "east", "west", x_b);
    let (a, b) = (cpml_tests::free_tcp_endpoint(), cpml_tests::free_tcp_endpoint());
    let _routers = [router(&a, &[]), router(&b, &["--connect", &a])];
    let mut west = server(&a, &west_toml);
    let _east = server(&b, &east_toml);
    let epoch = epoch_ns.to_string();
    let flags = ["--robots", "4", "--session-epoch-unix-ns", &epoch];
    let _agents: Vec<_> = (1..=ROBOTS).map(|id| agent(if id <= 2 { &a } else { &b }, id, &flags)).collect();
    let open = |endpoint: &str| {
        let mut args = EndpointArgs::client(&[endpoint.to_owned()]);
        args.connect_retry_s = Some(10.0);
        async move { args.open_session(args.to_zenoh_config().unwrap(), Duration::ZERO).await.unwrap() }
    };
    let (watcher_a, watcher_b) = (open(&a).await, open(&b).await);
    let keys = Keys::default();
    let seen = Arc::new(Mutex::new(Seen::default()));
    let _subs = watch(&watcher_a, &keys, &seen).await;

    // the window, plus a second for its last frames to be fused. An agent never skips a
    // frame but can run late on a loaded machine, so the wait lasts until every robot has
    // published past the window, and the second counts from then. (A robot with a third of
    // its frames missing was not late: it was told two servers' cycle phases and captured at
    // 20 Hz; `FusionServer::phase_is_for`)
    let at_session_s = |s: f64| epoch_ns + (s * 1e9) as i64;
    let wait_until = |t_ns: i64| tokio::time::sleep(Duration::from_nanos((t_ns - unix_now_ns()).max(0) as u64));
    wait_until(at_session_s(WINDOW_S.1)).await;
    let all_past_window = || {
        let seen = seen.lock().unwrap();
        (1..=ROBOTS).all(|robot| seen.radar.iter().any(|(r, _, t)| *r == robot && *t >= at_session_s(WINDOW_S.1)))
    };
    let lagging = tokio::time::Instant::now() + Duration::from_secs(30);
    while !all_past_window() && tokio::time::Instant::now() < lagging {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(all_past_window(), "some robot published nothing past the window within 30 s");
    println!(
        "every robot past the window {:.2} s after its end",
        (unix_now_ns() - at_session_s(WINDOW_S.1)) as f64 / 1e9
    );
    tokio::time::sleep(Duration::from_secs(1)).await;
    let stats = all_replies(&watcher_b, &keys.server_stats(), Duration::from_secs(3)).await.unwrap();
    for s in stats.iter().map(|b| v1::ServerStats::decode(&**b).unwrap()) {
        let c = |name: &str| s.counters.get(name).copied().unwrap_or(0);
        println!(
            "server {:?}: cycles {}, frames of robots outside its regions {}, radar frames lost in transport {}, \
             superseded {}, stale {}, out of span {}",
            s.regions,
            c("cycles"),
            c("outside_regions"),
            c("seq_gaps_radar"),
            c("superseded"),
            c("stale"),
            c("out_of_span"),
        );
        println!("  rejected {:?}", s.rejected);
        assert!(c("cycles") > 100 && c("outside_regions") > 0, "{:?}", s.counters);
    }
    {
        // no robot is ever without a server for long: between two of its captures fused by
        // some server, at most 250 ms. Exactness (every frame fused, by both servers in the
        // margin) is checked in virtual time (dataset/tests/virtual_time.rs); here frames
        // also get lost on their way (on this 2-core VM each server missed 1–7 % of the radar
        // frames, their seq_gaps_radar, sometimes a few in a row), while a robot fused by
        // neither server would leave a gap as long as its crossing, seconds
        let seen = seen.lock().unwrap();
        for robot in 1..=ROBOTS {
            // an agent starts publishing at the session time it starts: on a loaded machine
            // that can be after the window's planned start
            let first_ns = seen.radar.iter().filter(|(r, _, _)| *r == robot).map(|f| f.2).min().unwrap_or(i64::MAX);
            let window = at_session_s(WINDOW_S.0).max(first_ns)..at_session_s(WINDOW_S.1);
            let span_s = (window.end - window.start) as f64 / 1e9;
            assert!(span_s >= 5.0, "robot {robot} started publishing only {span_s:.2} s before the window's end");
            let sent = seen.radar.iter().filter(|(r, _, t)| *r == robot && window.contains(t)).count();
            let fused: Vec<i64> =
                seen.fused.iter().filter(|(r, _, t)| *r == robot && window.contains(t)).map(|f| f.2).collect();
            let mut stamps = fused.clone();
            stamps.sort_unstable();
            let gap_ms = stamps.windows(2).map(|w| (w[1] - w[0]) as f64 / 1e6).fold(0.0, f64::max);
            let edges_ms = [stamps.first().map(|t| t - window.start), stamps.last().map(|t| window.end - t)]
                .map(|d| d.map_or(f64::INFINITY, |d| d as f64 / 1e6));
            println!(
                "robot {robot}: {sent} frames in the {span_s:.2} s of the window, {} fused, longest gap {gap_ms:.1} ms, edges {edges_ms:?} ms",
                fused.len()
            );
            let missed: Vec<String> = seen
                .radar
                .iter()
                .filter(|(r, s, t)| {
                    *r == robot && window.contains(t) && !seen.fused.iter().any(|f| f.0 == robot && f.1 == *s)
                })
                .map(|(_, s, t)| format!("{s}@{:.2}", (t - epoch_ns) as f64 / 1e9))
                .collect();
            println!("  missed {missed:?}");
            assert!(sent as f64 > 0.8 * 30.0 * span_s, "robot {robot} sent {sent} in {span_s:.2} s");
            assert!(gap_ms <= 250.0 && edges_ms.iter().all(|e| *e <= 250.0), "robot {robot}: no server fused it");
            assert!(fused.len() as f64 >= 0.95 * sent as f64, "robot {robot}: {} of {sent} fused", fused.len());
        }
    }

    // the map: from either router, one reply per server, disjoint, merged into one answer
    for (watcher, name) in [(&watcher_a, "router A"), (&watcher_b, "router B")] {
        let parts = map_parts(watcher, &keys).await;
        assert_split(&parts, x_b, name);
        let merged = fusion_server::client::query_map(watcher, &keys, "min_p=0", Duration::from_secs(3)).await.unwrap();
        let total: usize = parts.iter().map(|p| voxels(p).len()).sum();
        assert_eq!(voxels(&merged).len(), total, "{name}: the merged answer is the union");
        assert_eq!(merged.regions, vec!["east".to_owned(), "west".to_owned()]);
        println!(
            "{name}: map parts of {:?} voxels, merged {total}",
            parts.iter().map(|p| voxels(p).len()).collect::<Vec<_>>()
        );
    }
    // failover: SIGKILL the west server; the east one takes west
    let killed_ns = unix_now_ns();
    west.kill();
    let taken = frame_with(&seen, killed_ns, Duration::from_secs(10), |r| r.len() == 2).await;
    println!("west served again by the east server {taken:?} s after the kill");
    let taken = taken.expect("the east server takes the west region");
    assert!(taken <= 5.0, "west served again only {taken:.2} s after the kill");
    let parts = map_parts(&watcher_a, &keys).await;
    assert_eq!(parts.len(), 1, "only the east server is left");
    assert_eq!(
        parts[0].regions.iter().collect::<BTreeSet<_>>(),
        ["east", "west"].iter().map(|s| s.to_string()).collect::<BTreeSet<_>>().iter().collect()
    );

    // the west server returns: the east one gives the region back and prunes it from its map
    let restarted_ns = unix_now_ns();
    west = server(&a, &west_toml);
    let back = frame_with(&seen, restarted_ns, Duration::from_secs(15), |r| r == ["west"]).await;
    let back = back.expect("the restarted west server publishes its region's occupancy");
    let released_ns = restarted_ns + (back * 1e9) as i64;
    let released = frame_with(&seen, released_ns + 200_000_000, Duration::from_secs(5), |r| r == ["east"]).await;
    println!("west server back {back:.2} s after its restart; the east one publishes east alone {released:?} s later");
    assert!(released.is_some(), "the east server never gave the west region back");
    // a restarted server's map fills from its own cycles: it may answer empty for a moment
    // after it came back (each robot's clock is estimated at once since the exchanges run side
    // by side, so "back" can be within 50 ms of the restart)
    let mut parts = map_parts(&watcher_b, &keys).await;
    let filling = tokio::time::Instant::now() + Duration::from_secs(15);
    while parts.iter().any(|p| voxels(p).is_empty()) && tokio::time::Instant::now() < filling {
        tokio::time::sleep(Duration::from_millis(200)).await;
        parts = map_parts(&watcher_b, &keys).await;
    }
    assert_split(&parts, x_b, "after the hand-back");
    drop(west);
    std::fs::remove_dir_all(&dir).unwrap();
}
