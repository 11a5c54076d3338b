//! A secured deployment over real Zenoh: a router with the generated access control and
//! credentials (`cpml_endpoint::access`); the server and a robot authenticate and fuse; a
//! robot publishing under another robot's id, or anyone but the server publishing occupancy,
//! is refused by the router; a client without credentials or with a wrong password cannot
//! connect. Two such routers in a mesh (TLS, the `mesh` role) carry every role's traffic
//! between them and go on enforcing each role at its own router: only servers claim regions.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use cpml_endpoint::access::{router_config, Credentials, Role};
use cpml_endpoint::EndpointArgs;
use cpml_proto::keys::Keys;
use cpml_system::{Network, System, SystemSpec};
use cpml_tests::{free_tcp_endpoint, open};
use robot_agent::config::AgentConfig;

/// A fresh directory `cpml-<name>-<pid>` with the credentials of robots 1 and 2 (and the
/// routers of a `mesh`) written as the router's dictionary: (directory, credentials,
/// dictionary file).
fn deployment(name: &str, mesh: bool) -> (std::path::PathBuf, Credentials, std::path::PathBuf) {
    let dir = std::env::temp_dir().join(format!("cpml-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let credentials = Credentials::generate(&Role::all(&[1, 2], mesh)).unwrap();
    let dictionary = dir.join("credentials.txt");
    std::fs::write(&dictionary, credentials.dictionary()).unwrap();
    (dir, credentials, dictionary)
}

/// Counts the samples on `key` (and those equal to `marker`).
async fn counter(
    session: &zenoh::Session,
    key: String,
    marker: &'static [u8],
) -> (Arc<AtomicU64>, Arc<AtomicU64>, zenoh::pubsub::Subscriber<()>) {
    let (all, marked) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
    let (a, m) = (all.clone(), marked.clone());
    let sub = session
        .declare_subscriber(key)
        .callback(move |s| {
            a.fetch_add(1, Ordering::Relaxed);
            if &*s.payload().to_bytes() == marker {
                m.fetch_add(1, Ordering::Relaxed);
            }
        })
        .await
        .unwrap();
    (all, marked, sub)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_router_authenticates_and_enforces_each_role() {
    let keys = Keys::default();
    let (dir, credentials, dictionary) = deployment("security", false);
    let endpoint = free_tcp_endpoint();
    let config =
        router_config("cpml", &[1, 2], std::slice::from_ref(&endpoint), &dictionary.display().to_string(), false);
    let router = zenoh::open(zenoh::Config::from_json5(&config.to_string()).unwrap()).await.unwrap();
    let as_role = |role: Role| EndpointArgs {
        user: Some(role.user()),
        password: credentials.password(role).map(str::to_owned),
        ..EndpointArgs::client(std::slice::from_ref(&endpoint))
    };

    // nobody gets in without the right password
    let anonymous = zenoh::open(EndpointArgs::client(std::slice::from_ref(&endpoint)).to_zenoh_config().unwrap()).await;
    assert!(anonymous.is_err(), "a client without credentials connected");
    let wrong = EndpointArgs { password: Some("not-the-password".into()), ..as_role(Role::Robot(1)) };
    assert!(zenoh::open(wrong.to_zenoh_config().unwrap()).await.is_err(), "a wrong password connected");

    // the server and robot 1's agent: a system whose every session is a client of the router
    let spec = SystemSpec {
        agents: vec![AgentConfig { id: 1, duration_s: Some(3.0), ..Default::default() }],
        network: Network::Router {
            server: Box::new(as_role(Role::Server)),
            robots: [(1, as_role(Role::Robot(1)))].into(),
        },
        ..Default::default()
    };
    let mut system = System::start(spec).await.expect("the secured system starts");
    let server_session = system.hub().clone();
    let robot1 = system.agent_session(1).expect("robot 1's session").clone();
    let robot2 = open(&as_role(Role::Robot(2))).await;
    let operator = open(&as_role(Role::Operator)).await;

    // the allowed paths: robot 1 → server (radar, pose, clock sync, liveliness), the server's
    // occupancy to the robots and the operator, the map and stats to the operator.
    // Robot 1 watches occupancy while the operator and robot 2 try to forge it (a session sees
    // its own puts locally, so the watcher must be another session)
    let (frames_at_robot1, forged_at_robot1, _sub_r1) = counter(&robot1, keys.occupancy_frame(), b"forged").await;
    let (frames_at_operator, _, _sub_op) = counter(&operator, keys.occupancy_frame(), b"forged").await;
    // a probe with the server's rights on robot 2's radar key
    let (robot2_radar, impersonated, _probe) = counter(&server_session, keys.radar(2), b"impersonation").await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let report = system.wait_agents().await.expect("robot 1 ran")[0].clone();

    // refused: robot 1 publishing as robot 2; the operator and a robot publishing occupancy
    for _ in 0..20 {
        robot1.put(keys.radar(2), &b"impersonation"[..]).await.unwrap();
        operator.put(keys.occupancy_frame(), &b"forged"[..]).await.unwrap();
        robot2.put(keys.occupancy_frame(), &b"forged"[..]).await.unwrap();
    }
    // positive controls over the same path: robot 2 on its own key reaches the probe, and the
    // same forged bytes reach robot 1 when the server puts them
    for _ in 0..5 {
        robot2.put(keys.radar(2), &b"own key"[..]).await.unwrap();
    }
    server_session.put(keys.occupancy_frame(), &b"forged"[..]).await.unwrap();
    tokio::time::sleep(Duration::from_millis(500)).await;

    let stats = fusion_server::client::query_stats(&operator, &keys, Duration::from_secs(2))
        .await
        .expect("stats for the operator");
    let map = fusion_server::client::query_map(&operator, &keys, "", Duration::from_secs(2))
        .await
        .expect("the map for the operator");
    let robot_map = fusion_server::client::query_map(&robot2, &keys, "limit=1", Duration::from_secs(2)).await;
    let server_report = system.stop().await.expect("the system stops cleanly").server;
    println!(
        "robot 1 sent {} frames, server received {}; occupancy at robot 1 {}, at operator {}; probe {} (impersonated {})",
        report.radar_frames,
        stats.counters["radar_frames"],
        frames_at_robot1.load(Ordering::Relaxed),
        frames_at_operator.load(Ordering::Relaxed),
        robot2_radar.load(Ordering::Relaxed),
        impersonated.load(Ordering::Relaxed)
    );
    assert!(stats.counters["radar_frames"] as f64 >= 0.95 * report.radar_frames as f64, "{:?}", stats.counters);
    assert!(stats.clocks.iter().any(|c| c.robot_id == 1), "robot 1's clock was estimated through the router");
    assert!(server_report.occupancy_published > 20);
    assert!(report.downlink.frames > 20, "robot 1 got its occupancy back: {:?}", report.downlink);
    assert!(frames_at_operator.load(Ordering::Relaxed) > 20);
    assert!(map.frames > 20, "the operator reads the map");
    assert!(robot_map.is_ok(), "a robot may query the map: {:?}", robot_map.err());
    assert_eq!(robot2_radar.load(Ordering::Relaxed), 5, "only robot 2's own messages reached its key");
    assert_eq!(impersonated.load(Ordering::Relaxed), 0, "robot 1 published as robot 2");
    assert_eq!(forged_at_robot1.load(Ordering::Relaxed), 1, "only the server's put of the 41 reached robot 1");
    // the server saw the 5 (undecodable) messages robot 2 put on its own key, not the 20 of robot 1
    assert_eq!(server_report.counters.rejected.values().sum::<u64>(), 5, "{:?}", server_report.counters.rejected);

    for s in [robot2, operator, router] {
        s.close().await.unwrap();
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Liveliness tokens seen under `key`, by key.
async fn tokens_seen(
    session: &zenoh::Session,
    key: &str,
) -> (Arc<std::sync::Mutex<Vec<String>>>, zenoh::pubsub::Subscriber<()>) {
    let seen = Arc::new(std::sync::Mutex::new(Vec::new()));
    let s = seen.clone();
    let sub = session
        .liveliness()
        .declare_subscriber(key)
        .history(true)
        .callback(move |t| s.lock().unwrap().push(t.key_expr().to_string()))
        .await
        .unwrap();
    (seen, sub)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_mesh_of_secured_routers_carries_every_role_and_only_servers_claim_regions() {
    let keys = Keys::default();
    let (dir, credentials, dictionary) = deployment("security-mesh", true);
    let ca = cpml_endpoint::tls::new_ca().unwrap();
    let cert = cpml_endpoint::tls::router_certificate(&ca, &["127.0.0.1".to_owned()]).unwrap();
    for (name, text) in
        [("ca.pem", &ca.certificate), ("router.pem", &cert.certificate), ("router-key.pem", &cert.private_key)]
    {
        std::fs::write(dir.join(name), text).unwrap();
    }
    let tls = |tcp: String| tcp.replacen("tcp/", "tls/", 1);
    let (a, b) = (tls(free_tcp_endpoint()), tls(free_tcp_endpoint()));
    // both routers run the same file; B opens the link to A as `mesh`, as deploy init's
    // Compose file has it
    let router = |listen: &str, connect: Option<&str>| {
        let mut config = router_config("cpml", &[1, 2], &[listen.to_owned()], &dictionary.display().to_string(), true);
        config["transport"]["link"] = serde_json::json!({ "tls": {
            "listen_certificate": dir.join("router.pem"),
            "listen_private_key": dir.join("router-key.pem"),
            "root_ca_certificate": dir.join("ca.pem"),
        }});
        if let Some(connect) = connect {
            config["connect"] = serde_json::json!({ "endpoints": [connect] });
            config["transport"]["auth"]["usrpwd"]["user"] = "mesh".into();
            config["transport"]["auth"]["usrpwd"]["password"] = credentials.password(Role::Mesh).unwrap().into();
        }
        zenoh::Config::from_json5(&config.to_string()).unwrap()
    };
    let router_a = zenoh::open(router(&a, None)).await.unwrap();
    let router_b = zenoh::open(router(&b, Some(&a))).await.unwrap();
    let as_role = |role: Role, endpoint: &str| EndpointArgs {
        user: Some(role.user()),
        password: credentials.password(role).map(str::to_owned),
        tls_ca: Some(dir.join("ca.pem")),
        ..EndpointArgs::client(&[endpoint.to_owned()])
    };
    // the mesh password is no way in for a client that does not have it
    let impostor = EndpointArgs { password: Some("not-the-password".into()), ..as_role(Role::Mesh, &b) };
    assert!(zenoh::open(impostor.to_zenoh_config().unwrap()).await.is_err(), "a wrong mesh password connected");

    let server_a = open(&as_role(Role::Server, &a)).await;
    let server_b = open(&as_role(Role::Server, &b)).await;
    let robot1_b = open(&as_role(Role::Robot(1), &b)).await;
    let robot2_a = open(&as_role(Role::Robot(2), &a)).await;
    let operator_a = open(&as_role(Role::Operator, &a)).await;
    let (radar1_at_a, _, _s1) = counter(&server_a, keys.radar(1), b"").await;
    let (radar2_at_a, _, _s2) = counter(&server_a, keys.radar(2), b"").await;
    let (frames_at_b, forged_at_b, _s3) = counter(&robot1_b, keys.occupancy_frame(), b"forged").await;
    let claims = keys.region_tokens();
    let (claims_at_a, _w1) = tokens_seen(&server_a, &claims).await;
    let (claims_at_b, _w2) = tokens_seen(&server_b, &claims).await;
    // claims on both sides of the mesh: the servers' (allowed), a robot's and the operator's
    let _east = server_b.liveliness().declare_token(keys.region_token("east", "primary", "b")).await.unwrap();
    let _west = server_a.liveliness().declare_token(keys.region_token("west", "primary", "a")).await.unwrap();
    let _forged_b = robot1_b.liveliness().declare_token(keys.region_token("west", "primary", "r1")).await.unwrap();
    let _forged_a = robot2_a.liveliness().declare_token(keys.region_token("east", "primary", "r2")).await.unwrap();
    let _forged_op = operator_a.liveliness().declare_token(keys.region_token("east", "standby", "op")).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    for _ in 0..10 {
        robot1_b.put(keys.radar(1), &b"own key"[..]).await.unwrap();
        robot1_b.put(keys.radar(2), &b"impersonation"[..]).await.unwrap();
        operator_a.put(keys.occupancy_frame(), &b"forged"[..]).await.unwrap();
        robot2_a.put(keys.occupancy_frame(), &b"forged"[..]).await.unwrap();
    }
    server_a.put(keys.occupancy_frame(), &b"from the server"[..]).await.unwrap();
    tokio::time::sleep(Duration::from_millis(700)).await;

    let claims_at_a = claims_at_a.lock().unwrap().clone();
    let claims_at_b = claims_at_b.lock().unwrap().clone();
    println!("claims seen at A: {claims_at_a:?}; at B: {claims_at_b:?}");
    // across the mesh, both ways: B's robot to A's server, A's server to B's robot and server
    assert_eq!(radar1_at_a.load(Ordering::Relaxed), 10, "robot 1 on B reaches the server on A");
    assert_eq!(frames_at_b.load(Ordering::Relaxed), 1, "only the server's frame of the 21 crossed to B");
    assert_eq!(forged_at_b.load(Ordering::Relaxed), 0);
    assert_eq!(radar2_at_a.load(Ordering::Relaxed), 0, "robot 1 published as robot 2 through the mesh");
    let east = keys.region_token("east", "primary", "b");
    let west = keys.region_token("west", "primary", "a");
    assert!(claims_at_a.contains(&east) && claims_at_b.contains(&west), "the servers' claims cross the mesh");
    for seen in [&claims_at_a, &claims_at_b] {
        assert!(seen.iter().all(|k| *k == east || *k == west), "a claim by another role was seen: {seen:?}");
    }
    for s in [server_a, server_b, robot1_b, robot2_a, operator_a, router_b, router_a] {
        s.close().await.unwrap();
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
