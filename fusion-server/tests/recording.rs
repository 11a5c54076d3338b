//! Recording and replay with the real binary: `fusion-server --record` is killed with SIGKILL
//! while two agents publish, the file reads back up to its last complete record (every
//! message decodes), and agents replaying it make a fresh server fuse the same frames again.

use std::process::{Command, Stdio};
use std::time::Duration;

use cpml_endpoint::EndpointArgs;
use cpml_proto::keys::Keys;
use cpml_proto::v1;
use cpml_recording::{Direction, RecordingReader};
use cpml_system::{System, SystemSpec};
use cpml_tests::{free_tcp_endpoint, open};
use prost::Message;
use robot_agent::config::AgentConfig;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_recorder_leaves_a_readable_file_that_replays() {
    let keys = Keys::default();
    let dir = std::env::temp_dir().join(format!("cpml-recording-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("server.cpmlrec");
    let endpoint = free_tcp_endpoint();
    let mut server = Command::new(env!("CARGO_BIN_EXE_fusion-server"))
        .args(["--listen", &endpoint, "--no-multicast-scouting", "--record"])
        .arg(&file)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("start fusion-server");
    // agents and a stats client join the server's session, once it listens
    let client_config = EndpointArgs::client(std::slice::from_ref(&endpoint));
    let mut client = None;
    for _ in 0..100 {
        if let Ok(s) = zenoh::open(client_config.to_zenoh_config().unwrap()).await {
            client = Some(s);
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let client = client.expect("the server never listened");
    let mut up = false;
    for _ in 0..100 {
        if fusion_server::client::query_stats(&client, &keys, Duration::from_millis(200)).await.is_ok() {
            up = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(up, "the server never answered");
    let agents: Vec<_> = (1..=2)
        .map(|id| {
            let endpoint = endpoint.clone();
            tokio::spawn(async move {
                let session = open(&EndpointArgs::peer(&[], &[endpoint])).await;
                let c = AgentConfig { id, duration_s: Some(6.0), ..Default::default() };
                robot_agent::agent::run(&c, &session, std::future::pending()).await
            })
        })
        .collect();
    // kill -9 while records are being written
    let mut written = 0;
    while written < 1200 {
        tokio::time::sleep(Duration::from_millis(200)).await;
        if let Ok(s) = fusion_server::client::query_stats(&client, &keys, Duration::from_millis(500)).await {
            written = s.counters.get("recording_written").copied().unwrap_or(0);
        }
    }
    server.kill().expect("SIGKILL the server");
    server.wait().unwrap();
    for a in agents {
        a.await.unwrap().unwrap();
    }

    // everything up to the last complete record is there and decodes
    let mut reader = RecordingReader::open(&file).unwrap();
    let records: Vec<_> = reader.by_ref().collect::<Result<_, _>>().expect("no corruption, only a torn tail at most");
    println!("{} records, torn tail {:?}", records.len(), reader.torn_tail());
    assert!(records.len() as u64 >= written, "{} records, the server had written {written}", records.len());
    let (mut radar, mut occupancy) = ([0u64; 3], 0);
    for r in &records {
        match (r.direction, r.key.as_str()) {
            (Direction::Received, k) if k.ends_with("/radar") => {
                let (f, _points) =
                    cpml_proto::wire::decode_radar_frame(&r.payload).expect("a recorded radar frame decodes");
                radar[f.header.unwrap().robot_id as usize] += 1;
            }
            (Direction::Received, k) if k.ends_with("/pose") => {
                cpml_proto::wire::decode_pose(&r.payload).expect("a recorded pose decodes");
            }
            (Direction::Published, k) if k == keys.occupancy_frame() => {
                v1::OccupancyFrame::decode(&*r.payload).expect("a recorded occupancy frame decodes");
                occupancy += 1;
            }
            (Direction::Published, k) if k == keys.server_graph() => {
                v1::GraphSummary::decode(&*r.payload).expect("a recorded graph summary decodes");
            }
            (d, k) => panic!("unexpected record {d:?} on {k}"),
        }
    }
    assert!(radar[1] > 30 && radar[2] > 30 && occupancy > 10, "radar {radar:?}, occupancy {occupancy}");
    assert!(records.windows(2).all(|w| w[0].time_ns <= w[1].time_ns + 50_000_000), "records in time order");

    // replay: agents publish the recorded frames to a fresh in-process server
    let replay = |id: u32| AgentConfig { id, replay: Some(file.clone()), ..Default::default() };
    let mut system = System::start(SystemSpec { agents: vec![replay(1), replay(2)], ..Default::default() })
        .await
        .expect("the replaying system starts");
    let replayed = system.wait_agents().await.expect("the replays ran").to_vec();
    let (a, b) = (&replayed[0], &replayed[1]);
    assert_eq!((a.radar_frames, b.radar_frames), (radar[1], radar[2]), "every recorded frame went out again");
    tokio::time::sleep(Duration::from_millis(300)).await;
    let report = system.stop().await.expect("the system stops cleanly").server;
    let received = report.counters.radar_frames;
    println!(
        "replayed {} frames: received {received}, paired {}, cycles {}, occupancy {}",
        a.radar_frames + b.radar_frames,
        report.pairing.paired_frames,
        report.counters.cycles,
        report.occupancy_published
    );
    assert!(report.counters.rejected.is_empty(), "{:?}", report.counters.rejected);
    assert!(received as f64 >= 0.95 * (a.radar_frames + b.radar_frames) as f64, "received {received}");
    assert!(report.pairing.paired_frames as f64 >= 0.8 * received as f64, "paired {}", report.pairing.paired_frames);
    assert!(report.occupancy_published > 10);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_file_that_is_not_a_recording_is_refused_by_the_server() {
    let dir = std::env::temp_dir().join(format!("cpml-recording-refuse-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("notes.txt");
    std::fs::write(&file, "my notes, not a recording").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_fusion-server"))
        .args(["--listen", &free_tcp_endpoint(), "--no-multicast-scouting", "--record"])
        .arg(&file)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("not a CPML recording"), "{err}");
    assert_eq!(std::fs::read_to_string(&file).unwrap(), "my notes, not a recording", "the file was left alone");
    std::fs::remove_dir_all(&dir).unwrap();
}
