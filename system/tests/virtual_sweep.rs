//! The virtual-time sweep: real wire bytes through the sans-IO link models, the fusion core
//! and the shipped model, in simulated time.

use std::collections::BTreeMap;

use cpml_system::sweep::report::{Condition, PointResult, SweepReport};
use cpml_system::sweep::virtual_time::{VirtualSession, VirtualSpec};
use cpml_system::sweep::{SweepProgress, SweepSpec};
use cpml_world::Scenario;
use fusion_core::pairing::FusionPolicy;
use netem::proxy::Transport;

struct Quiet;

impl SweepProgress for Quiet {
    fn point_started(&self, _: usize, _: usize, _: &Condition) {}
    fn point_fraction(&self, _: usize, _: f64) {}
    fn point_done(&self, _: usize, _: &PointResult) {}
}

fn sweep(profiles: &[&str], robot_links: BTreeMap<u32, String>) -> SweepSpec {
    SweepSpec {
        profiles: profiles.iter().map(|p| p.to_string()).collect(),
        transports: vec![Transport::Udp],
        delay_ms: vec![],
        loss: vec![],
        seconds: 4.0,
        warmup_s: 0.0,
        budgets_ms: vec![10.0, 50.0],
        layout: "layout1".into(),
        scenario: Scenario::HorizontalDiagonal,
        seed: 7,
        robots: 2,
        model_messages: 1000,
        robot_links,
        schedule: Vec::new(),
        link_scheduling: Default::default(),
        features: None,
        fusion_deadline_ms: None,
        fusion_policy: FusionPolicy::Wait,
        align_phase: true,
    }
}

fn sessions(threads: usize) -> VirtualSpec {
    VirtualSpec {
        sessions: vec![VirtualSession {
            layout: "layout1".into(),
            scenario: Scenario::HorizontalDiagonal,
            seed: 3,
            seconds: 4.0,
            robots: 2,
        }],
        repeats: 1,
        compute_ms: 2.0,
        threads,
    }
}

/// A report with what may differ between two runs of the same sweep left out: wall times.
fn comparable(r: &SweepReport) -> Vec<serde_json::Value> {
    r.points
        .iter()
        .map(|p| {
            let mut v = serde_json::to_value(p).unwrap();
            for field in ["wall_s", "model_s"] {
                v["virtual_time"].as_object_mut().unwrap().remove(field);
            }
            v
        })
        .collect()
}

#[test]
fn a_virtual_sweep_is_deterministic_and_its_f1_is_its_confusion_counts() {
    let spec = sweep(&["ideal", "lte"], BTreeMap::new());
    let a = spec.run_virtual(&sessions(2), &Quiet).unwrap();
    let b = spec.run_virtual(&sessions(1), &Quiet).unwrap();
    assert_eq!(comparable(&a), comparable(&b), "same sweep, same figures, on one thread or two");
    let (ideal, lte) = (&a.points[0], &a.points[1]);
    for p in [ideal, lte] {
        let run = p.virtual_time.as_ref().unwrap();
        // 4 s of two 30 Hz radars
        assert!((230..=250).contains(&run.radar_frames), "{}", run.radar_frames);
        let c = run.confusion;
        assert_eq!(p.occupancy_f1, Some(c.f1()), "the F1 column is the confusion counts' F1");
        assert_eq!(c.f1(), 2.0 * c.tp as f64 / (2 * c.tp + c.fp + c.fn_) as f64);
        assert!(p.occupancy_f1.unwrap() > 0.8, "{:?}", p.occupancy_f1);
        // the robots hold the picture that came back and judge it at their own present
        for robot in ["1", "2"] {
            let d = p.live.per_robot[&robot.parse::<u32>().unwrap()].downlink.clone().unwrap();
            assert!(d.frames > 50 && d.held_precision_now.unwrap() > 0.6, "robot {robot}: {d:?}");
        }
    }
    assert_eq!(ideal.live.radar_delivery.ratio, 1.0, "the ideal link loses nothing");
    // with the radars on the announced phase the pair is complete one transit after capture,
    // and the fixed compute follows: ideal occupancy latency is the compute time, about (the
    // first frames, before the radars are on the phase, wait for their partner)
    let occupancy = ideal.live.occupancy_e2e.p90.unwrap();
    assert!((2.0..5.0).contains(&occupancy), "ideal occupancy p90 {occupancy} ms");
    let (i, l) = (ideal.live.uplink_radar.p50.unwrap(), lte.live.uplink_radar.p50.unwrap());
    assert!(l > i + 5.0, "LTE's uplink p50 {l} ms against ideal {i} ms");
    assert!(
        lte.live.per_robot[&1].downlink.as_ref().unwrap().age_p50_ms
            > ideal.live.per_robot[&1].downlink.as_ref().unwrap().age_p50_ms
    );
}

/// A repeat plays the sessions again on a later stretch of the time axis: its frames are
/// stamped there and fused like the first play's (cached frames once kept the first play's
/// stamps, so every repeat after the first was stale at the server).
#[test]
fn every_repeat_is_fused_like_the_first() {
    let spec = sweep(&["ideal"], BTreeMap::new());
    let once = &spec.run_virtual(&sessions(1), &Quiet).unwrap().points[0];
    let twice = &spec.run_virtual(&VirtualSpec { repeats: 3, ..sessions(1) }, &Quiet).unwrap().points[0];
    let (a, b) = (once.virtual_time.clone().unwrap(), twice.virtual_time.clone().unwrap());
    assert_eq!(b.radar_frames, 3 * a.radar_frames);
    assert!(b.model_runs + 3 >= 3 * a.model_runs, "model runs {} against {} once", b.model_runs, a.model_runs);
    assert!(twice.live.pairing_success > 0.98, "paired {}", twice.live.pairing_success);
    let e2e = twice.live.end_to_end.p90.unwrap();
    assert!(e2e < 1.0, "ideal sensor → fused p90 {e2e} ms over every repeat");
}

/// Robot 1 behind a lossy link changes nothing about robot 2's own link: with the radars on
/// their own phases robot 2 sends the same frames at the same instants, and its link's draws
/// do not depend on robot 1's.
#[test]
fn a_lossy_robot1_link_leaves_robot2_unchanged_in_virtual_time() {
    let dir = std::env::temp_dir().join(format!("cpml-virtual-pin-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let lossy = dir.join("lossy.toml");
    std::fs::write(&lossy, "name = \"lossy30\"\n[uplink]\ndelay_ms = 1.0\nloss = { model = \"bernoulli\", p = 0.3 }\n[downlink]\ndelay_ms = 1.0\n")
        .unwrap();
    let own_phases = |pins| SweepSpec { align_phase: false, ..sweep(&["5g-urllc"], pins) };
    let plain = own_phases(BTreeMap::new()).run_virtual(&sessions(1), &Quiet).unwrap();
    let pinned = own_phases([(1, lossy.display().to_string())].into()).run_virtual(&sessions(1), &Quiet).unwrap();
    let robot = |r: &SweepReport, id: u32| r.points[0].live.per_robot[&id].clone();
    let (before, after) = (robot(&plain, 2), robot(&pinned, 2));
    assert_eq!(before.radar_delivery, after.radar_delivery);
    assert_eq!(before.uplink_radar, after.uplink_radar, "robot 2's uplink, draw for draw");
    let lossy1 = robot(&pinned, 1).radar_delivery.ratio;
    assert!((0.6..0.8).contains(&lossy1), "robot 1 behind 30 % loss: {lossy1}");
    assert!(robot(&plain, 1).radar_delivery.ratio > 0.99);
    let label = pinned.points[0].condition.label();
    assert!(label.ends_with("[robot1=lossy30]"), "{label}");
    std::fs::remove_dir_all(&dir).ok();
}

/// A robot whose round trip is longer than the clock-sync interval still gets its clock
/// estimated, so its frames are fused (the server used to give up on every answer).
#[test]
fn a_round_trip_beyond_the_clock_sync_interval_still_fuses() {
    let slow = SweepSpec { delay_ms: vec![150.0], ..sweep(&["ideal"], BTreeMap::new()) };
    let p = &slow.run_virtual(&sessions(1), &Quiet).unwrap().points[0];
    assert!(p.live.pairing_success > 0.9, "paired {}", p.live.pairing_success);
    let e2e = p.live.end_to_end_newest.p50.unwrap();
    assert!((150.0..160.0).contains(&e2e), "sensor → fused p50 {e2e} ms behind a 150 ms uplink");
}

/// Behind the wait policy a robot on a slow link holds up every robot's frames of its cycle;
/// fusing at once takes each frame as it comes, with the slow robot's newest, so only the slow
/// robot's own frames are late — and the model sees about the same picture.
#[test]
fn fusing_at_once_keeps_a_slow_robot_from_delaying_the_others() {
    let dir = std::env::temp_dir().join(format!("cpml-virtual-at-once-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // symmetric, so the clock estimate is unbiased (an asymmetric delay D shifts it by D/2)
    let slow = dir.join("slow.toml");
    std::fs::write(&slow, "name = \"slow20\"\n[uplink]\ndelay_ms = 20.0\n[downlink]\ndelay_ms = 20.0\n").unwrap();
    let policy =
        |fusion_policy| SweepSpec { fusion_policy, ..sweep(&["ideal"], [(1, slow.display().to_string())].into()) };
    let wait = &policy(FusionPolicy::Wait).run_virtual(&sessions(1), &Quiet).unwrap().points[0];
    let report = policy(FusionPolicy::AtOnce).run_virtual(&sessions(1), &Quiet).unwrap();
    let at_once = &report.points[0];
    assert_eq!(report.fusion_policy, Some(FusionPolicy::AtOnce), "the report says what it ran");
    let e2e_p99 = |p: &PointResult, robot: u32| p.live.per_robot[&robot].end_to_end.p99.unwrap();
    assert!(e2e_p99(wait, 2) >= 19.0, "waiting for robot 1: robot 2's p99 {} ms", e2e_p99(wait, 2));
    assert!(e2e_p99(at_once, 2) < 1.0, "at once: robot 2's p99 {} ms", e2e_p99(at_once, 2));
    assert!((20.0..22.0).contains(&e2e_p99(at_once, 1)), "robot 1's own link: {} ms", e2e_p99(at_once, 1));
    assert!(at_once.live.pairing_success > 0.95, "the others' newest frames join: {}", at_once.live.pairing_success);
    let run = |p: &PointResult| p.virtual_time.clone().unwrap();
    assert!(run(at_once).model_runs > run(wait).model_runs * 3 / 2, "a graph per frame, not per cycle");
    let (f_wait, f_once) = (wait.occupancy_f1.unwrap(), at_once.occupancy_f1.unwrap());
    assert!((f_wait - f_once).abs() < 0.02, "F1 wait {f_wait}, at once {f_once}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_virtual_settings_name_the_flag() {
    let spec = sweep(&["ideal"], BTreeMap::new());
    let err = |v: VirtualSpec, s: &SweepSpec| s.run_virtual(&v, &Quiet).unwrap_err().to_string();
    assert!(err(VirtualSpec { repeats: 0, ..sessions(1) }, &spec).starts_with("--repeats"));
    assert!(err(VirtualSpec { compute_ms: f64::NAN, ..sessions(1) }, &spec).starts_with("--compute-ms"));
    assert!(err(VirtualSpec { sessions: vec![], ..sessions(1) }, &spec).starts_with("--protocol"));
    let tcp = SweepSpec { transports: vec![Transport::Tcp], ..spec.clone() };
    assert!(err(sessions(1), &tcp).starts_with("--transports"));
    let mut bad_layout = sessions(1);
    bad_layout.sessions[0].layout = "no-such-layout".into();
    assert!(err(bad_layout, &spec).starts_with("--protocol"));
}
