//! Every shipped layout and a range of generated ones × scenario × a few seeds: trajectories
//! stay clear of obstacles and walls, speeds are in range, and planning is deterministic.

use cpml_world::{scenario, Layout, RobotSpec, Scenario};

#[test]
fn trajectories_never_touch_obstacles_and_are_deterministic() {
    let robot = RobotSpec::default();
    // generated layouts: their seeds in the shipped layout-out protocol and a few beyond it
    let generated = (0..28).chain([99, 987_654]).map(|s| format!("generated:{s}"));
    for name in Layout::builtin_names().map(String::from).chain(generated) {
        let layout = Layout::load(&name).unwrap();
        let seeds: &[u64] = if name.starts_with("generated:") { &[1] } else { &[1, 2, 3] };
        for sc in Scenario::ALL {
            for &seed in seeds {
                let plan = scenario::plan(&layout, sc, 2, seed, &robot).unwrap();
                assert_eq!(plan, scenario::plan(&layout, sc, 2, seed, &robot).unwrap(), "{name}/{sc}/{seed}");
                for (r, t) in plan.iter().enumerate() {
                    assert!(t.length_m() > 2.0, "{name}/{sc}/{seed} robot {r} barely moves");
                    assert!((0.2..=0.8).contains(&t.speed_mps()));
                    let mut s = 0.0;
                    while s < t.length_m() {
                        let p = t.point_at_arc(s);
                        let clear = layout.clearance(p);
                        assert!(
                            clear >= robot.bounding_radius_m(),
                            "{name}/{sc}/{seed} robot {r} at ({:.2}, {:.2}) is {clear:.3} m from an obstacle",
                            p.x,
                            p.y
                        );
                        s += 0.02;
                    }
                }
            }
        }
    }
}

#[test]
fn robots_keep_apart_in_most_scenarios() {
    let robot = RobotSpec::default();
    let layout = Layout::load("layout1").unwrap();
    let mut close = 0;
    let mut total = 0;
    for sc in Scenario::ALL {
        for seed in 1..=4u64 {
            let plan = scenario::plan(&layout, sc, 2, seed, &robot).unwrap();
            let mut t = 0.0;
            while t < 120.0 {
                let gap = (plan[0].pose_at(t).position - plan[1].pose_at(t).position).norm();
                total += 1;
                if gap < 2.0 * robot.bounding_radius_m() {
                    close += 1;
                }
                t += 0.1;
            }
        }
    }
    assert!(close * 1000 < total, "robots overlap in {close} of {total} samples");
}

#[test]
fn scenario_names_round_trip() {
    for sc in Scenario::ALL {
        assert_eq!(sc.name().parse::<Scenario>().unwrap(), sc);
    }
    assert!("sideways".parse::<Scenario>().unwrap_err().to_string().contains("horizontal-diagonal"));
}
