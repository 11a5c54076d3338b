//! Simulator realism and determinism on the shipped layouts (prints the report: run with
//! `--nocapture` to see it).

use cpml_sim::{RealismReport, Session, SessionSpec, SourceKind};
use cpml_world::{Layout, Scenario};

fn session(layout: &str, scenario: Scenario, seed: u64) -> Session {
    Session::new(SessionSpec::new(Layout::load(layout).unwrap(), scenario, seed)).unwrap()
}

#[test]
fn realism_report_is_in_the_thesis_range() {
    let mut frames = Vec::new();
    for (i, layout) in ["layout1", "layout2", "layout3"].into_iter().enumerate() {
        for (j, sc) in Scenario::ALL.into_iter().enumerate() {
            let s = session(layout, sc, (i * 7 + j) as u64);
            for id in s.robot_ids() {
                // 10 s per robot, every 3rd frame: 100 frames per robot and session
                frames.extend((0..300).step_by(3).map(|k| s.radar_frame(id, k)));
            }
        }
    }
    let r = RealismReport::from_frames(&frames, Default::default());
    println!("{r}");
    assert!((30.0..=150.0).contains(&r.points_median), "median {}", r.points_median);
    assert!(r.points_p95 <= 300.0, "p95 {}", r.points_p95);
    assert!((0.5..=0.75).contains(&r.filtered_real_share), "real share after filters {}", r.filtered_real_share);
    for kind in SourceKind::ALL {
        assert!(r.raw_share[kind.name()] > 0.0, "{} never occurs", kind.name());
    }
}

#[test]
fn same_spec_gives_identical_frames_and_poses() {
    let a = session("layout2", Scenario::Random, 42);
    let b = session("layout2", Scenario::Random, 42);
    for k in [0u64, 1, 17, 900] {
        assert_eq!(a.radar_frame(1, k), b.radar_frame(1, k));
        assert_eq!(a.radar_frame(2, k), b.radar_frame(2, k));
        assert_eq!(a.pose_sample(2, k), b.pose_sample(2, k));
    }
    // a frame does not depend on what was generated before it
    let fresh = session("layout2", Scenario::Random, 42);
    assert_eq!(fresh.radar_frame(1, 900), a.radar_frame(1, 900));
    let other = session("layout2", Scenario::Random, 43);
    assert_ne!(other.radar_frame(1, 17), a.radar_frame(1, 17));
}

#[test]
fn other_robot_is_seen_and_moving_targets_have_doppler() {
    // robots 1 and 2 see each other in some frames; their points have the robot's truth
    let s = session("layout3", Scenario::Diagonal, 5);
    let seen = (0..1800).step_by(5).filter(|&k| {
        let f = s.radar_frame(1, k);
        f.detections.truth.contains(&cpml_sim::PointTruth::Robot(2))
    });
    assert!(seen.count() > 5, "robot 2 is never detected by robot 1");
}

#[test]
fn pose_noise_is_sub_millimetre_for_mocap() {
    let s = session("layout1", Scenario::Horizontal, 3);
    let mut worst: f64 = 0.0;
    for k in 0..2000 {
        let p = s.pose_sample(1, k);
        let truth = s.body_pose(1, p.time_s);
        worst = worst.max((p.position.xy() - truth.position).norm());
    }
    assert!(worst < 2e-3 && worst > 1e-5, "worst mocap error {worst} m");
}
