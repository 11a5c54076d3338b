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

/// A hall split at `x_b` between two cores (docs/regions.md), each fed every robot's
/// messages: every frame is fused by the server owning the robot's position, by both while
/// the robot is within the hand-over margin of the boundary, and the published voxels of the
/// two never overlap.
#[test]
fn two_region_servers_fuse_every_frame_and_share_the_margin() {
    use fusion_core::region::{Ownership, Region, RegionPlan};
    let mut spec = SessionSpec::new(Layout::load("layout1").unwrap(), Scenario::HorizontalDiagonal, 4);
    spec.robots = 4;
    let session = Session::new(spec).unwrap();
    let seconds = 20.0;
    // the boundary most crossed: every robot's mean x splits the fleet
    let xs: Vec<f64> = session.robot_ids().map(|r| session.body_pose(r, 0.0).position.x).collect();
    let x_b = xs.iter().sum::<f64>() / xs.len() as f64;
    let margin_m = 1.0;
    let layout = session.spec().layout.clone();
    let plan = RegionPlan::new(
        vec![Region::x_band("west", -100.0, x_b), Region::x_band("east", x_b, 100.0)],
        margin_m,
        &layout.arena,
    )
    .unwrap();
    let mut fused: BTreeMap<(u32, u64), Vec<&str>> = BTreeMap::new();
    let mut voxels: BTreeMap<&str, std::collections::BTreeSet<[i32; 3]>> = BTreeMap::new();
    for name in ["west", "east"] {
        let mut config = ServerConfig::new(layout.clone(), vec![1, 2, 3, 4]);
        config.regions = Some(Ownership::new(plan.clone(), &[name.to_owned()]));
        let replay_config = ReplayConfig { seconds, ..ReplayConfig::default() };
        let outcome = replay(&session, config, &replay_config, |cycle| {
            for s in &cycle.sources {
                fused.entry((s.robot_id, s.seq)).or_default().push(name);
            }
            let owned = (0..cycle.graph.current_nodes).filter(|i| cycle.owns_node(*i));
            voxels.entry(name).or_default().extend(owned.map(|i| cycle.graph.voxel[i]));
        })
        .unwrap();
        assert!(outcome.server.counters().outside_regions > 0, "{name}: some robot was beyond its margin");
    }
    let (mut crossings, mut both) = (0, 0);
    for robot in session.robot_ids() {
        let mut side = None;
        // frames after the first second (clock sync) and before the last (still pairing)
        let frames = (0u64..).map(|k| (k, session.frame_time_s(robot, k))).take_while(|(_, t)| *t < seconds - 1.0);
        for (seq, t) in frames.filter(|(_, t)| *t >= 1.0) {
            let x = session.body_pose(robot, t).position.x;
            let by = fused.get(&(robot, seq)).map_or(&[][..], Vec::as_slice);
            let near = (x - x_b).abs() < margin_m - 0.05;
            let far = (x - x_b).abs() > margin_m + 0.05;
            assert!(!by.is_empty(), "robot {robot} frame {seq} at x = {x:.2} m (boundary {x_b:.2}) fused by nobody");
            if near {
                assert_eq!(by.len(), 2, "robot {robot} frame {seq} at x = {x:.2} m is in the margin: {by:?}");
                both += 1;
            }
            if far {
                let owner = if x < x_b { "west" } else { "east" };
                assert_eq!(by, [owner], "robot {robot} frame {seq} at x = {x:.2} m");
            }
            let now = x < x_b;
            crossings += usize::from(side.is_some_and(|s| s != now));
            side = Some(now);
        }
    }
    println!("boundary x = {x_b:.2} m: {crossings} crossings, {both} frames in the margin fused by both");
    assert!(
        crossings >= 2 && both > 30,
        "the session must cross the boundary: {crossings} crossings, {both} frames in the margin"
    );
    let overlap = voxels["west"].intersection(&voxels["east"]).count();
    assert_eq!(overlap, 0, "voxels published by both servers");
    assert!(voxels.values().all(|v| v.len() > 100), "both servers publish voxels");
}
