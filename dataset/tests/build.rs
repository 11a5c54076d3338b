//! Building a small dataset and reading it back.

use dataset::builder::{build, read_manifest, read_session, BuildOptions, Progress};
use dataset::protocol::{Protocol, Split};

#[test]
fn a_small_dataset_builds_and_reads_back() {
    let protocol = Protocol::from_toml(
        "name = 'mini'\nseconds = 2.0\n\
         [[session]]\nid = 'a'\nlayout = 'layout1'\nscenario = 'horizontal'\nseed = 1\nsplit = 'train'\n\
         [[session]]\nid = 'b'\nlayout = 'layout3'\nscenario = 'random'\nseed = 2\nsplit = 'test'\nseconds = 1.0\n",
        "mini",
    )
    .unwrap();
    let out = std::env::temp_dir().join(format!("cpml-dataset-{}", std::process::id()));
    let mut sessions_seen = 0;
    let manifest = build(
        &BuildOptions {
            protocol,
            window: 3,
            seconds: None,
            out: out.clone(),
            features: Default::default(),
            robots: None,
        },
        |p| {
            if let Progress::Session(..) = p {
                sessions_seen += 1;
            }
        },
    )
    .unwrap();
    assert_eq!(sessions_seen, 2);
    assert_eq!((manifest.window, manifest.num_features, manifest.feature_names.len()), (3, 17, 17));
    let back = read_manifest(&out).unwrap();
    assert_eq!(back, manifest);
    let a = read_session(&out, &back.sessions[0]).unwrap();
    // 2 s at 30 Hz ≈ 60 cycles, the first window − 1 trimmed
    assert!((55..=60).contains(&a.graphs.len()), "{} graphs", a.graphs.len());
    assert_eq!(back.sessions[1].seconds, 1.0);
    assert!(a.graphs.iter().all(|g| g.num_features == 17 && g.current_nodes <= g.nodes() && g.nodes() <= 500));
    assert!(a.graphs.iter().any(|g| g.frame_offset.contains(&-2)), "older frames are in the window");
    let train = &back.splits[&Split::Train];
    assert_eq!(train.nodes_p5_p50_p95_max, back.sessions[0].stats.nodes_p5_p50_p95_max, "one training session");
    assert!(train.occupied_share() > 0.3 && train.occupied_share() < 0.95, "{}", train.occupied_share());
    // the voxels seen by both robots, counted from the graphs' collaboration scores
    let shared: usize = a
        .graphs
        .iter()
        .map(|g| (0..g.current_nodes).filter(|i| g.features(*i)[13] > 0.0 && g.features(*i)[14] > 0.0).count())
        .sum();
    assert_eq!(back.sessions[0].stats.shared, shared);
    assert!(train.shared <= train.nodes && train.shared_occupied <= train.shared.min(train.occupied));
    assert!(back.pos_weight > 0.0);
    assert!(out.join("protocol.toml").exists());
    // a damaged file is an error, not a panic
    let f = out.join(&back.sessions[1].file);
    std::fs::write(&f, b"\x01\x02").unwrap();
    let e = read_session(&out, &back.sessions[1]).unwrap_err().to_string();
    assert!(e.contains("rebuild the dataset"), "{e}");
    // a dataset of an older format (bincode graphs) is refused with what to do
    let text = std::fs::read_to_string(out.join("manifest.json")).unwrap();
    let old =
        text.replace(&format!("\"format_version\": {}", dataset::builder::FORMAT_VERSION), "\"format_version\": 1");
    assert_ne!(old, text);
    std::fs::write(out.join("manifest.json"), old).unwrap();
    let e = read_manifest(&out).unwrap_err().to_string();
    assert!(e.contains("format version 1") && e.contains("cpml dataset build"), "{e}");
    std::fs::remove_dir_all(&out).unwrap();
}

/// A fleet dataset: a session of four robots with the robot-count-free features has the same
/// width as two robots', and per-robot features for four are refused before any simulation.
#[test]
fn fleet_sessions_build_with_fleet_features_only() {
    let protocol = Protocol::from_toml(
        "name = 'fleet'\nseconds = 1.0\n\
         [[session]]\nid = 'f'\nlayout = 'layout1'\nscenario = 'horizontal'\nseed = 3\nsplit = 'train'\nrobots = 4\n",
        "fleet",
    )
    .unwrap();
    let out = std::env::temp_dir().join(format!("cpml-dataset-fleet-{}", std::process::id()));
    let options = |features| BuildOptions {
        protocol: protocol.clone(),
        window: 1,
        seconds: None,
        out: out.clone(),
        features,
        robots: None,
    };
    let e = build(&options(fusion_core::graph::FeatureSet::PerRobot), |_| {}).unwrap_err().to_string();
    assert!(e.contains("4 robots") && e.contains("--features fleet"), "{e}");
    let manifest = build(&options(fusion_core::graph::FeatureSet::Fleet), |_| {}).unwrap();
    assert_eq!((manifest.num_features, manifest.sessions[0].robots), (16, 4));
    let s = read_session(&out, &manifest.sessions[0]).unwrap();
    // feature 14: how many robots saw the voxel — some voxels were seen by more than two
    let most = s.graphs.iter().flat_map(|g| (0..g.current_nodes).map(|i| g.features(i)[14])).fold(0.0f32, f32::max);
    assert!((2.0..=4.0).contains(&most), "at most {most} robots saw a voxel");
    let bad = Protocol::from_toml(
        "name = 'x'\nseconds = 1.0\n[[session]]\nid = 'a'\nlayout = 'layout1'\nscenario = 'random'\nseed = 1\nsplit = 'train'\nrobots = 65\n",
        "x",
    )
    .unwrap_err()
    .to_string();
    assert!(bad.contains("session[0].robots = 65"), "{bad}");
    std::fs::remove_dir_all(&out).unwrap();
}
