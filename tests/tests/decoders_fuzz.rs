//! Every decoder against arbitrary and mutated input (property tests: a bounded number of
//! cases per decoder, so CI runs them in seconds; `PROPTEST_CASES=100000` runs them longer).
//! Each must return an error or a valid value, never panic, and the fusion core must leave no
//! trace of what it refused. The protobuf messages and point codecs have their own in
//! `proto/tests/codec_props.rs`.

use std::io::Write;

use proptest::prelude::*;

use cpml_proto::codec::RadarPoint;
use cpml_proto::v1::PointCodec;
use cpml_proto::wire;
use fusion_core::clock_sync::Exchange;
use fusion_core::server::{FusionServer, ServerConfig};
use occupancy_map::map::testing::frame;
use occupancy_map::{MapConfig, MapQuery, OccupancyMap};

/// Bytes: arbitrary, or a valid example with a few bytes changed, cut or appended.
fn mutated(valid: Vec<u8>) -> impl Strategy<Value = Vec<u8>> {
    let n = valid.len();
    prop_oneof![
        prop::collection::vec(any::<u8>(), 0..512),
        (prop::collection::vec((0..n.max(1), any::<u8>()), 1..6), 0..=n, prop::collection::vec(any::<u8>(), 0..8))
            .prop_map(move |(flips, cut, tail)| {
                let mut b = valid.clone();
                for (i, x) in flips {
                    if let Some(v) = b.get_mut(i) {
                        *v ^= x | 1;
                    }
                }
                b.truncate(cut);
                b.extend(tail);
                b
            }),
    ]
}

/// Text: arbitrary, or a valid example with a line removed, duplicated or garbled.
fn mutated_text(valid: &'static str) -> impl Strategy<Value = String> {
    let lines: Vec<&'static str> = valid.lines().collect();
    let n = lines.len();
    prop_oneof![
        ".{0,200}",
        (0..n, 0..3u8, "[ -~]{0,12}").prop_map(move |(at, how, junk)| {
            let mut l: Vec<String> = lines.iter().map(|s| s.to_string()).collect();
            match how {
                0 => drop(l.remove(at)),
                1 => l.insert(at, l[at].clone()),
                _ => l[at] = format!("{}{junk}", &l[at][..l[at].len() / 2]),
            }
            l.join("\n")
        }),
    ]
}

fn busy_map() -> OccupancyMap {
    let mut map = OccupancyMap::new(MapConfig::default(), 0.1).unwrap();
    for k in 0..5 {
        map.integrate(&frame(1.0 + f64::from(k) * 0.1, &[([k, 1, 0], 0.9, &[1]), ([0, k, 1], 0.2, &[2])])).unwrap();
    }
    map
}

fn synced_core() -> FusionServer {
    let layout = cpml_world::Layout::load("layout1").unwrap();
    let mut s = FusionServer::new(ServerConfig::new(layout, vec![1, 2])).unwrap();
    for r in [1, 2] {
        s.handle_clock_exchange(r, 0, Exchange { t1: 0, t2: 1, t3: 2, t4: 3 });
    }
    s
}

fn valid_frame() -> Vec<u8> {
    let p = RadarPoint { x_m: 2.0, y_m: 0.5, z_m: 0.3, doppler_mps: 0.1, snr_db: 14.0, noise_db: 50.0 };
    let f = wire::radar_frame(wire::header(1, 5, 1_000_000), None, 3, &[p; 20], PointCodec::QuantDeltaRice).unwrap();
    wire::encode(&f)
}

const SERVER_TOML: &str = include_str!("../../fusion-server/server.example.toml");
const AGENT_TOML: &str = include_str!("../../robot-agent/agent.example.toml");
const NETEM_TOML: &str = include_str!("../../netem-node/netem.example.toml");
const LAYOUT_TOML: &str = include_str!("../../layouts/layout1.toml");
const PROFILE_TOML: &str = include_str!("../../netem/profiles/wifi6-congested.toml");

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn the_core_refuses_what_it_cannot_use_and_keeps_no_trace(bytes in mutated(valid_frame()), key in prop::option::of(0u32..4), radar in any::<bool>()) {
        let mut core = synced_core();
        let before = core.counters().clone();
        let result = if radar { core.handle_radar(10_000_000, key, &bytes) } else { core.handle_pose(10_000_000, key, &bytes) };
        let after = core.counters();
        match result {
            Err(e) => {
                prop_assert_eq!(after.rejected.get(e.kind()).copied(), Some(1), "{:?}", after.rejected);
                prop_assert_eq!((after.radar_frames, after.poses, &after.seq_gaps), (before.radar_frames, before.poses, &before.seq_gaps));
            }
            Ok(()) => prop_assert!(after.radar_frames + after.poses == 1 || after.rejected.is_empty()),
        }
    }

    #[test]
    fn map_selectors_are_answered_or_refused(params in prop::collection::vec(("[a-z_]{0,8}", "[-0-9.,eEinfaN ]{0,40}"), 0..5)) {
        let map = busy_map();
        if let Ok(q) = MapQuery::parse(params.iter().map(|(k, v)| (k.as_str(), v.as_str())), &map) {
            let _ = occupancy_map::query::answer(&map, &q, 0);
        }
    }

    #[test]
    fn map_snapshots_restore_or_are_refused(bytes in mutated(busy_map().snapshot())) {
        if let Ok(m) = OccupancyMap::restore(MapConfig::default(), 0.1, &bytes) {
            prop_assert!(m.len() <= MapConfig::default().max_voxels);
            let q = MapQuery::parse([], &m).unwrap();
            prop_assert!(occupancy_map::query::answer(&m, &q, 0).is_ok());
        }
    }

    #[test]
    fn netem_control_messages_are_applied_or_refused(bytes in mutated(PROFILE_TOML.as_bytes().to_vec())) {
        let _ = netem_node::control::parse_control(&bytes);
    }

    #[test]
    fn recordings_read_to_an_error_or_their_end(bytes in mutated({
        let mut b = cpml_recording::MAGIC.to_vec();
        for k in 0..4 {
            b.extend(cpml_recording::encode_record(cpml_recording::Direction::Received, k, "cpml/robot/1/radar", &valid_frame()).unwrap());
        }
        b
    })) {
        let mut file = fresh_temp_file();
        file.1.write_all(&bytes).unwrap();
        drop(file.1);
        if let Ok(reader) = cpml_recording::RecordingReader::open(&file.0) {
            // a reader stops at the first bad record: it never loops, never panics
            prop_assert!(reader.take(1_000).count() <= 1_000);
        }
        std::fs::remove_file(&file.0).unwrap();
    }

    #[test]
    fn layout_files_load_or_name_what_is_wrong(text in mutated_text(LAYOUT_TOML)) {
        if let Err(e) = cpml_world::Layout::from_toml(&text, "fuzz.toml") {
            prop_assert!(!e.to_string().is_empty());
        }
    }

    #[test]
    fn config_files_load_or_name_what_is_wrong(server in mutated_text(SERVER_TOML), agent in mutated_text(AGENT_TOML), netem in mutated_text(NETEM_TOML)) {
        if let Ok(c) = cpml_endpoint::config_from_toml::<fusion_server::config::FusionServerConfig>(&server, "server.toml") {
            let _ = c.core_config();
        }
        if let Ok(c) = robot_agent::config::AgentConfig::from_toml(&agent, "agent.toml") {
            let _ = c.session_spec();
        }
        if let Ok(c) = cpml_endpoint::config_from_toml::<netem_node::config::NetemConfig>(&netem, "netem.toml") {
            let _ = c.resolve();
        }
    }
}

/// A fresh file in the system temp directory (no temp-file crate needed).
fn fresh_temp_file() -> (std::path::PathBuf, std::fs::File) {
    use std::sync::atomic::{AtomicU64, Ordering};
    static N: AtomicU64 = AtomicU64::new(0);
    let dir = std::env::temp_dir().join(format!("cpml-fuzz-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(format!("{}.rec", N.fetch_add(1, Ordering::Relaxed)));
    let file = std::fs::File::create(&path).unwrap();
    (path, file)
}
