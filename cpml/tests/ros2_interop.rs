//! ROS 2 interop with readers, writers and decoders the project did not write (PyPI's `mcap`,
//! `mcap-ros2-support`, `rosbags`, `protobuf`, `eclipse-zenoh`):
//!
//! - a 20 s simulated run, recorded, exported with `cpml export` and read back in Python
//!   (every message decoded twice), then imported again with `cpml import`: the same radar
//!   points, poses and stamps, and through the fusion core and the model the same fused
//!   frames and the same online F1 as the native recording;
//! - a bag written by `rosbags` (two robots, PointCloud2 at 30 Hz, PoseStamped at 200 Hz) is
//!   imported and fused by the live system, whose rmw_zenoh-keyed topics a Python Zenoh
//!   subscriber decodes with rosbags' CDR deserializer.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::Instant;

use cpml_proto::keys::Keys;
use cpml_proto::wire;
use cpml_recording::{Direction, RecordingReader};
use cpml_stats::Confusion;
use cpml_system::{Network, System, SystemSpec};
use fusion_core::clock_sync::Exchange;
use fusion_core::server::FusionServer;
use fusion_server::config::FusionServerConfig;
use robot_agent::config::AgentConfig;
use robot_agent::replay::Replay;
use serde_json::Value;

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("cpml-ros2-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn run(program: &Path, args: &[&str]) -> Output {
    let out = Command::new(program).args(args).output().unwrap_or_else(|e| panic!("run {}: {e}", program.display()));
    assert!(
        out.status.success(),
        "{} {args:?} failed:\n{}\n{}",
        program.display(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn cpml(args: &[&str]) -> Output {
    run(Path::new(env!("CARGO_BIN_EXE_cpml")), args)
}

fn example(name: &str) -> String {
    cpml_tests::workspace_root().join("examples/python").join(name).display().to_string()
}

const ROBOTS: [&str; 4] =
    ["--robot", "1=/robot1/radar/points,/robot1/pose", "--robot", "2=/robot2/radar/points,/robot2/pose"];

/// A robot's radar frames (stamp, mount, points) and poses (stamp, position, orientation).
type Streams = (Vec<(i64, [f32; 4], Vec<[f32; 6]>)>, Vec<(i64, [f64; 7])>);

fn streams(path: &Path, keys: &Keys, robot: u32) -> Streams {
    let (mut radar, mut poses) = (Vec::new(), Vec::new());
    for r in RecordingReader::open(path).unwrap() {
        let r = r.unwrap();
        if r.direction != Direction::Received {
            continue;
        }
        if r.key == keys.radar(robot) {
            let (f, points) = wire::decode_radar_frame(&r.payload).unwrap();
            let p = points.iter().map(|p| [p.x_m, p.y_m, p.z_m, p.doppler_mps, p.snr_db, p.noise_db]).collect();
            let m = f.mount.unwrap();
            radar.push((f.header.unwrap().source_timestamp_ns, [m.x_m, m.y_m, m.z_m, m.yaw_rad], p));
        } else if r.key == keys.pose(robot) {
            let p = wire::decode_pose(&r.payload).unwrap();
            poses.push((p.header.unwrap().source_timestamp_ns, [p.x_m, p.y_m, p.z_m, p.qw, p.qx, p.qy, p.qz]));
        }
    }
    (radar, poses)
}

/// The recording through the fusion core and the shipped model in virtual time (each
/// message at its recorded arrival, clocks synchronised with the recording's offsets): each
/// cycle's sources (robot, capture stamp) and the online confusion.
fn fuse_offline(path: &Path) -> (Vec<Vec<(u32, i64)>>, Confusion) {
    let config = FusionServerConfig::default();
    let core_config = config.core_config().unwrap();
    let model = config.model.load(&core_config.graph, 2).unwrap().expect("the shipped model");
    let keys = Keys::default();
    let mut core = FusionServer::new(core_config).unwrap();
    let mut records: Vec<_> = RecordingReader::open(path).unwrap().map(Result::unwrap).collect();
    // in arrival order, as the server met them: a recording's file order is the subscriber
    // threads' and can run a few ms behind (an import writes sorted)
    let behind = records.windows(2).filter(|w| w[1].time_ns < w[0].time_ns).count();
    println!("{}: {behind} records behind their predecessor in the file", path.display());
    records.sort_by_key(|r| r.time_ns);
    let first_ns = records.iter().map(|r| r.time_ns).min().unwrap();
    for robot in [1, 2] {
        let replay = Replay::load(path, &keys, robot).unwrap();
        for k in 0..20 {
            let t1 = first_ns - 2_000_000_000 + k * 100_000_000;
            let t2 = t1 + replay.recorded_offset_ns;
            core.handle_clock_exchange(robot, replay.run_id, Exchange { t1, t2, t3: t2, t4: t1 });
        }
    }
    let (mut cycles, mut online) = (Vec::new(), Confusion::default());
    let mut take = |core: &mut FusionServer| {
        while let Some(cycle) = core.poll_cycle(&mut ()) {
            let probabilities = model.probabilities(&cycle).unwrap();
            fusion_server::occupancy::score(&mut online, &cycle, &probabilities, model.threshold());
            cycles.push(cycle.sources.iter().map(|s| (s.robot_id, s.source_timestamp_ns)).collect());
        }
    };
    for r in records.iter().filter(|r| r.direction == Direction::Received) {
        while let Some(t) = core.poll_timeout().filter(|t| *t < r.time_ns) {
            core.handle_timeout(t);
            take(&mut core);
        }
        let robot = keys.robot_id_of(&r.key);
        let _ = if r.key.ends_with("/radar") {
            core.handle_radar(r.time_ns, robot, &r.payload)
        } else {
            core.handle_pose(r.time_ns, robot, &r.payload)
        };
        take(&mut core);
    }
    while let Some(t) = core.poll_timeout() {
        core.handle_timeout(t);
        take(&mut core);
    }
    (cycles, online)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recording_exports_to_mcap_that_python_reads_and_imports_back_to_the_same_fusion() {
    let py = cpml_tests::python(env!("CARGO_TARGET_TMPDIR"));
    let dir = temp_dir("round-trip");
    let (native, mcap, imported) = (dir.join("run.cpmlrec"), dir.join("run.mcap"), dir.join("imported.cpmlrec"));
    let server = FusionServerConfig { record: Some(native.clone()), ..Default::default() };
    let agent = |id| AgentConfig { id, duration_s: Some(20.0), ..Default::default() };
    let mut system =
        System::start(SystemSpec { server, agents: vec![agent(1), agent(2)], ..Default::default() }).await.unwrap();
    system.wait_agents().await.unwrap();
    let live = system.stop().await.unwrap().server;

    let started = Instant::now();
    let out = cpml(&["export", native.to_str().unwrap(), "--mcap", mcap.to_str().unwrap()]);
    let export_s = started.elapsed().as_secs_f64();
    println!("{}", String::from_utf8_lossy(&out.stdout));
    let (native_bytes, mcap_bytes) =
        (std::fs::metadata(&native).unwrap().len(), std::fs::metadata(&mcap).unwrap().len());

    // read with the Python readers: every message of every topic decodes
    let out = run(&py, &[&example("check_mcap.py"), mcap.to_str().unwrap()]);
    let report: Value = serde_json::from_slice(&out.stdout).expect("check_mcap.py prints JSON");
    assert_eq!(report["errors"], serde_json::json!([]), "{report}");
    assert_eq!(report["profile"], "ros2");
    let topics = &report["topics"];
    let keys = Keys::default();
    for robot in [1u32, 2] {
        let (radar, poses) = streams(&native, &keys, robot);
        let count = |topic: &str| topics[topic]["messages"].as_u64().unwrap_or(0) as usize;
        assert_eq!(count(&format!("/robot{robot}/radar/points")), radar.len(), "{topics}");
        assert_eq!(count(&format!("/robot{robot}/pose")), poses.len(), "{topics}");
        assert_eq!(count(&keys.radar(robot)), radar.len(), "native radar frames, {topics}");
        let points: usize = radar.iter().map(|(_, _, p)| p.len()).sum();
        assert_eq!(topics[format!("/robot{robot}/radar/points")]["points"].as_u64(), Some(points as u64));
    }
    for (topic, schema) in [
        ("/tf", "tf2_msgs/msg/TFMessage"),
        ("/tf_static", "tf2_msgs/msg/TFMessage"),
        ("/map", "nav_msgs/msg/OccupancyGrid"),
        ("/cpml/occupancy/voxels", "visualization_msgs/msg/MarkerArray"),
        ("cpml/occupancy/frame", "cpml.v1.OccupancyFrame"),
    ] {
        assert_eq!(topics[topic]["schema"], schema, "{topic}: {topics}");
        assert!(topics[topic]["messages"].as_u64().unwrap() > 0, "{topic}: {topics}");
    }
    // the type hashes rosbags computes are the ones rmw_zenoh keys are made of here
    for (topic, t) in topics.as_object().unwrap() {
        if t["encoding"] == "cdr" {
            let schema = t["schema"].as_str().unwrap();
            assert_eq!(t["rihs01"].as_str().unwrap(), cpml_ros2::types::rihs01(schema).unwrap(), "{topic}");
        }
    }

    // and back: the same points, poses and stamps ...
    let started = Instant::now();
    cpml(&[&["import", mcap.to_str().unwrap(), "--out", imported.to_str().unwrap()][..], &ROBOTS[..]].concat());
    let import_s = started.elapsed().as_secs_f64();
    for robot in [1, 2] {
        assert!(streams(&native, &keys, robot) == streams(&imported, &keys, robot), "robot {robot}'s messages differ");
    }
    // ... so the same fused frames and the same F1
    let (native_cycles, native_f1) = fuse_offline(&native);
    let (imported_cycles, imported_f1) = fuse_offline(&imported);
    let paired = native_cycles.iter().filter(|c| c.len() == 2).count();
    println!(
        "round trip: recording {native_bytes} B → MCAP {mcap_bytes} B in {export_s:.2} s, imported in {import_s:.2} s; \
         {} cycles ({paired} with both robots), F1 {:.4} (native) vs {:.4} (imported); live run F1 {:.4}",
        native_cycles.len(),
        native_f1.f1(),
        imported_f1.f1(),
        live.online.f1()
    );
    assert!(native_cycles.len() > 400 && paired as f64 > 0.9 * native_cycles.len() as f64, "{}", native_cycles.len());
    assert!(native_cycles == imported_cycles, "the fused frames differ");
    assert_eq!(native_f1, imported_f1);
    assert!(native_f1.f1() > 0.8, "{native_f1:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}

fn spawn_subscriber(py: &Path, endpoint: &str, topic: &str, msgtype: &str, count: u32) -> std::process::Child {
    Command::new(py)
        .arg(example("ros2_subscribe.py"))
        .args(["--connect", endpoint, "--topic", topic, "--type", msgtype, "--count", &count.to_string()])
        .args(["--timeout", "40"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start ros2_subscribe.py")
}

fn lines_of(child: std::process::Child) -> Vec<Value> {
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "ros2_subscribe.py failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).lines().map(|l| serde_json::from_str(l).expect("a JSON line")).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rosbags_bag_is_fused_live_and_served_on_rmw_zenoh_keys() {
    let py = cpml_tests::python(env!("CARGO_TARGET_TMPDIR"));
    let dir = temp_dir("bag");
    let (bag, recording) = (dir.join("bag"), dir.join("bag.cpmlrec"));
    run(&py, &[&example("make_synthetic_bag.py"), bag.to_str().unwrap(), "--seconds", "12"]);
    let out =
        cpml(&[&["import", bag.to_str().unwrap(), "--out", recording.to_str().unwrap()][..], &ROBOTS[..]].concat());
    let printed = String::from_utf8_lossy(&out.stdout);
    assert!(printed.contains("robot 1: 360 radar frames") && printed.contains("2400 poses"), "{printed}");

    // a field the import needs is missing: the error says which, and what the cloud has
    let wrong = Command::new(env!("CARGO_BIN_EXE_cpml"))
        .args(["import", bag.to_str().unwrap(), "--out", dir.join("x.cpmlrec").to_str().unwrap()])
        .args(["--robot", "1=/robot1/pose,/robot1/radar/points"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&wrong.stderr);
    assert!(!wrong.status.success() && err.contains("carries geometry_msgs/msg/PoseStamped"), "{err}");

    let endpoint = cpml_tests::free_tcp_endpoint();
    let mut server = FusionServerConfig::default();
    server.ros2.enabled = true;
    let replay = |id| AgentConfig { id, replay: Some(recording.clone()), ..Default::default() };
    let spec = SystemSpec {
        server,
        agents: vec![replay(1), replay(2)],
        network: Network::Hub { listen: vec![endpoint.clone()] },
        ..Default::default()
    };
    let mut system = System::start(spec).await.unwrap();
    let subscribers = [
        spawn_subscriber(&py, &endpoint, "/map", "nav_msgs/msg/OccupancyGrid", 3),
        spawn_subscriber(&py, &endpoint, "/robot1/pose", "geometry_msgs/msg/PoseStamped", 20),
        spawn_subscriber(&py, &endpoint, "/cpml/occupied_voxels", "sensor_msgs/msg/PointCloud2", 5),
    ];
    let [grids, poses, voxels] = subscribers.map(lines_of);
    system.wait_agents().await.unwrap();
    let report = system.stop().await.unwrap().server;
    println!(
        "bag: {} frames received, {} cycles ({} paired frames), {} occupancy frames",
        report.counters.radar_frames, report.counters.cycles, report.pairing.paired_frames, report.occupancy_published
    );
    assert!(report.counters.rejected.is_empty(), "{:?}", report.counters.rejected);
    assert!(report.counters.radar_frames >= 700, "{}", report.counters.radar_frames);
    assert!(report.pairing.paired_frames as f64 >= 0.9 * report.counters.radar_frames as f64);
    assert!(report.occupancy_published > 300);

    for g in &grids {
        assert_eq!(g["valid"], true, "{g}");
        assert!(g["known"].as_u64().unwrap() > 0 && g["frame_id"] == "world", "{g}");
    }
    for p in &poses {
        assert_eq!(p["frame_id"], "world");
        let (x, y) = (p["x"].as_f64().unwrap(), p["y"].as_f64().unwrap());
        assert!((1.0..=4.7).contains(&x) && (y - 2.5).abs() < 1e-9, "robot 1 drives along y = 2.5 from x = 1: {p}");
    }
    for v in &voxels {
        assert_eq!(v["fields"], serde_json::json!(["x", "y", "z", "probability"]), "{v}");
    }
    for lines in [&grids, &poses, &voxels] {
        let seqs: Vec<i64> = lines.iter().map(|l| l["seq"].as_i64().unwrap()).collect();
        assert!(seqs.windows(2).all(|w| w[1] > w[0]), "sequence numbers rise: {seqs:?}");
        let first = &lines[0];
        assert_eq!(first["publisher_tokens"].as_array().unwrap().len(), 1, "one MP token for the topic: {first}");
        assert!(first["node_tokens"]
            .as_array()
            .unwrap()
            .iter()
            .any(|t| t.as_str().unwrap().ends_with("/NN/%/%/cpml_fusion_server")));
        assert!(lines.iter().all(|l| l["gid"] == first["gid"]), "one publisher GID");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
