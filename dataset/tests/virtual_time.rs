//! Simulator → wire bytes → simulated network → fusion core, in virtual time (no sleeping).
//! Checks clock estimation, true-partner pairing and the labeller against simulator truth.

use std::collections::BTreeMap;

use cpml_sim::{ClockModel, Session, SessionSpec};
use cpml_world::{Layout, Scenario};
use dataset::replay::{replay, ReplayConfig, BASE_NS};
use fusion_core::filters::{thesis_filters, FilterChain};
use fusion_core::labels::{Class, Labeller, LabellerConfig, PointLabel};
use fusion_core::point::FusedPoint;
use fusion_core::server::ServerConfig;
use nalgebra::Point3;

fn clocks() -> BTreeMap<u32, ClockModel> {
    BTreeMap::from([
        (1, ClockModel { offset_ns: 300_000_000, drift_ppm: 50.0, epoch_ns: BASE_NS, ..Default::default() }),
        (2, ClockModel { offset_ns: -300_000_000, drift_ppm: -50.0, epoch_ns: BASE_NS, ..Default::default() }),
    ])
}

#[test]
fn clocks_converge_and_pairing_finds_true_partners() {
    let session =
        Session::new(SessionSpec::new(Layout::load("layout1").unwrap(), Scenario::HorizontalDiagonal, 4)).unwrap();
    let config = ReplayConfig { seconds: 5.0, clocks: clocks(), ..ReplayConfig::default() };
    let mut cycles = Vec::new();
    let server_config = ServerConfig::new(session.spec().layout.clone(), vec![1, 2]);
    let outcome = replay(&session, server_config, &config, |c| cycles.push(c)).unwrap();
    for (robot, err) in &outcome.clock_error_ns {
        assert!(err.abs() <= 1_000_000.0, "robot {robot}: clock error {err} ns after 5 s");
    }
    let c = outcome.server.counters();
    assert!(c.rejected.is_empty(), "{:?}", c.rejected);
    assert_eq!(c.radar_frames, 2 * 150);

    // the true partner of a frame: the other robot's frame nearest in true capture time
    let true_time = |robot: u32, seq: u64| session.frame_time_s(robot, seq);
    let (mut paired, mut correct, mut frames) = (0, 0, 0);
    for cycle in &cycles {
        frames += cycle.sources.len();
        if cycle.sources.len() != 2 {
            continue;
        }
        paired += 2;
        let (a, b) = (&cycle.sources[0], &cycle.sources[1]);
        let ta = true_time(a.robot_id, a.seq);
        let nearest = (0..150u64)
            .min_by(|&x, &y| (true_time(b.robot_id, x) - ta).abs().total_cmp(&(true_time(b.robot_id, y) - ta).abs()));
        correct += usize::from(nearest == Some(b.seq));
    }
    assert_eq!(frames, 300, "every frame fused exactly once");
    let paired_share = paired as f64 / frames as f64;
    let correct_share = correct as f64 / (paired / 2) as f64;
    println!("paired {paired_share:.4}, true partner {correct_share:.4}, cycles {}", cycles.len());
    assert!(paired_share >= 0.99, "paired share {paired_share}");
    assert!(correct_share >= 0.99, "true-partner share {correct_share}");
    let g = &cycles[100].graph;
    assert!(g.nodes() > 10 && g.num_features == 16, "{} nodes", g.nodes());
}

#[test]
fn labeller_agrees_with_simulator_truth() {
    let mut agree = 0usize;
    let mut total = 0usize;
    let mut confusion = [[0usize; 2]; 2]; // [truth real][label occupied]
    let mut by_kind: BTreeMap<&str, (usize, usize)> = BTreeMap::new();
    for (layout, scenario, seed) in [
        ("layout1", Scenario::HorizontalDiagonal, 1u64),
        ("layout2", Scenario::Random, 2),
        ("layout3", Scenario::Diagonal, 3),
        ("layout1", Scenario::Vertical, 4),
    ] {
        let layout = Layout::load(layout).unwrap();
        let session = Session::new(SessionSpec::new(layout.clone(), scenario, seed)).unwrap();
        let labeller = Labeller::new(layout, session.spec().robot, LabellerConfig::default());
        let mut filters = FilterChain::new(thesis_filters()).unwrap();
        for k in (0..900).step_by(3) {
            let frames: Vec<_> = session.robot_ids().map(|id| session.radar_frame(id, k)).collect();
            let t = frames[0].time_s;
            let bodies: Vec<_> = session.robot_ids().map(|id| (id, session.body_pose(id, t).isometry())).collect();
            let mut points = Vec::new();
            let mut truth = Vec::new();
            for f in &frames {
                for (p, tr) in f.detections.points.iter().zip(&f.detections.truth) {
                    let g = f.sensor_pose * Point3::new(f64::from(p.x_m), f64::from(p.y_m), f64::from(p.z_m));
                    points.push(FusedPoint {
                        global: g.cast(),
                        robot_id: f.robot_id,
                        azimuth_rad: p.y_m.atan2(p.x_m),
                        snr_db: p.snr_db,
                        doppler_mps: p.doppler_mps,
                    });
                    truth.push(tr.kind());
                }
            }
            let (kept, _) = filters.select(&points);
            for i in kept {
                let p = &points[i as usize];
                let label = labeller.label(&p.global.cast(), p.robot_id, &bodies);
                let kind = truth[i as usize];
                let PointLabel::Class(c) = label else {
                    continue;
                };
                let occupied = c != Class::Unknown;
                let real = kind.is_real_object();
                confusion[usize::from(real)][usize::from(occupied)] += 1;
                total += 1;
                agree += usize::from(occupied == real);
                let e = by_kind.entry(kind.name()).or_default();
                e.0 += usize::from(occupied == real);
                e.1 += 1;
            }
        }
    }
    let share = agree as f64 / total as f64;
    println!("labeller vs truth over {total} filtered points: agreement {share:.4}");
    println!("confusion (rows truth artefact/real, cols label unknown/occupied): {confusion:?}");
    for (k, (a, n)) in &by_kind {
        println!("  {k:<16} {n:>7} points, agreement {:.3}", *a as f64 / *n as f64);
    }
    assert!(share >= 0.95, "agreement {share}");
}
