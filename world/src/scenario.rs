//! The seven motion scenarios [T] and how they become collision-free trajectories.

use std::fmt;
use std::str::FromStr;

use nalgebra::Point2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::layout::Layout;
use crate::planner::{GridPlanner, PlanError};
use crate::robot::RobotSpec;
use crate::trajectory::Trajectory;

/// How the robots move [T]: single patterns, hybrids (robot 1 does the first pattern, robot 2
/// the second, alternating for more robots), and random goals.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Scenario {
    /// Back and forth along x in parallel corridors.
    Horizontal,
    /// Corner to corner along crossing diagonals.
    Diagonal,
    /// One behind the other around the same loop along y.
    Vertical,
    /// Robot 1 horizontal, robot 2 diagonal.
    HorizontalDiagonal,
    /// Robot 1 horizontal, robot 2 vertical.
    HorizontalVertical,
    /// Robot 1 vertical, robot 2 horizontal.
    VerticalHorizontal,
    /// A seeded loop through random free goals per robot.
    Random,
}

/// Single-robot patterns the scenarios are made of.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Pattern {
    Horizontal,
    Diagonal,
    Vertical,
    Random,
}

impl Scenario {
    /// All scenarios, in the thesis's order.
    pub const ALL: [Scenario; 7] = [
        Scenario::Horizontal,
        Scenario::Diagonal,
        Scenario::Vertical,
        Scenario::HorizontalDiagonal,
        Scenario::HorizontalVertical,
        Scenario::VerticalHorizontal,
        Scenario::Random,
    ];

    /// The kebab-case name used in files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Scenario::Horizontal => "horizontal",
            Scenario::Diagonal => "diagonal",
            Scenario::Vertical => "vertical",
            Scenario::HorizontalDiagonal => "horizontal-diagonal",
            Scenario::HorizontalVertical => "horizontal-vertical",
            Scenario::VerticalHorizontal => "vertical-horizontal",
            Scenario::Random => "random",
        }
    }

    fn patterns(self) -> [Pattern; 2] {
        use Pattern as P;
        match self {
            Scenario::Horizontal => [P::Horizontal, P::Horizontal],
            Scenario::Diagonal => [P::Diagonal, P::Diagonal],
            Scenario::Vertical => [P::Vertical, P::Vertical],
            Scenario::HorizontalDiagonal => [P::Horizontal, P::Diagonal],
            Scenario::HorizontalVertical => [P::Horizontal, P::Vertical],
            Scenario::VerticalHorizontal => [P::Vertical, P::Horizontal],
            Scenario::Random => [P::Random, P::Random],
        }
    }
}

impl fmt::Display for Scenario {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An unknown scenario name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown scenario {0:?}; expected one of: horizontal, diagonal, vertical, horizontal-diagonal, horizontal-vertical, vertical-horizontal, random")]
pub struct UnknownScenario(pub String);

impl FromStr for Scenario {
    type Err = UnknownScenario;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Scenario::ALL.into_iter().find(|sc| sc.name() == s).ok_or_else(|| UnknownScenario(s.to_owned()))
    }
}

/// Distance the robots keep from the walls when a pattern places its goals, metres.
const GOAL_INSET_M: f64 = 1.0;
/// Gap between robots that share the vertical loop, metres of path.
const VERTICAL_GAP_M: f64 = 3.0;
/// Closest two robots may come, centre to centre, in the checked horizon.
const MIN_SEPARATION_M: f64 = 0.6;
/// How far ahead robot–robot separation is checked, seconds.
const SEPARATION_HORIZON_S: f64 = 300.0;

/// Plans one closed trajectory per robot for `scenario` on `layout`, seeded. The trajectories
/// keep `robot`'s footprint clear of every obstacle and wall; robots keep
/// [`MIN_SEPARATION_M`] from each other over the first 300 s where a start phase allows it.
pub fn plan(
    layout: &Layout,
    scenario: Scenario,
    robots: usize,
    seed: u64,
    robot: &RobotSpec,
) -> Result<Vec<Trajectory>, PlanError> {
    let planner = GridPlanner::new(layout, robot.bounding_radius_m() + 0.15);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5ce9_a210);
    let a = &layout.arena;
    let (x0, x1) = (a.x_min_m + GOAL_INSET_M, a.x_max_m - GOAL_INSET_M);
    let (y0, y1) = (a.y_min_m + GOAL_INSET_M, a.y_max_m - GOAL_INSET_M);
    let xc = (x0 + x1) / 2.0 + rng.random_range(-2.0..2.0);
    let shared_speed = rng.random_range(0.3..0.6);
    let mut trajectories: Vec<Trajectory> = Vec::with_capacity(robots);
    let mut vertical_riders = 0usize;
    for i in 0..robots {
        let pattern = scenario.patterns()[i % 2];
        let speed = rng.random_range(0.2..0.8);
        let (goals, speed, offset_m) = match pattern {
            Pattern::Horizontal => {
                let lane = y0 + (i as f64 + 0.5) * (y1 - y0) / robots as f64;
                (vec![Point2::new(x0, lane), Point2::new(x1, lane)], speed, 0.0)
            }
            Pattern::Diagonal => {
                let (from, to) = if i % 2 == 0 { ((x0, y0), (x1, y1)) } else { ((x0, y1), (x1, y0)) };
                (vec![Point2::new(from.0, from.1), Point2::new(to.0, to.1)], speed, 0.0)
            }
            Pattern::Vertical => {
                let rider = vertical_riders;
                vertical_riders += 1;
                let loop_goals = vec![
                    Point2::new(xc - 0.6, y0),
                    Point2::new(xc - 0.6, y1),
                    Point2::new(xc + 0.6, y1),
                    Point2::new(xc + 0.6, y0),
                ];
                (loop_goals, shared_speed, -(rider as f64) * VERTICAL_GAP_M)
            }
            Pattern::Random => {
                let goals = (0..10).map(|_| Point2::new(rng.random_range(x0..x1), rng.random_range(y0..y1))).collect();
                (goals, speed, 0.0)
            }
        };
        let path = planner.plan_loop(&goals)?;
        let mut trajectory = Trajectory::new(path, speed, offset_m);
        separate(&mut trajectory, &trajectories);
        trajectories.push(trajectory);
    }
    Ok(trajectories)
}

/// Shifts `t`'s start along its path until it keeps clear of `others` (best effort).
fn separate(t: &mut Trajectory, others: &[Trajectory]) {
    let min_gap = |t: &Trajectory| {
        let mut gap = f64::INFINITY;
        let mut s = 0.0;
        while s < SEPARATION_HORIZON_S {
            let p = t.pose_at(s).position;
            for o in others {
                gap = gap.min((o.pose_at(s).position - p).norm());
            }
            s += 0.1;
        }
        gap
    };
    if others.is_empty() || t.length_m() < 1e-6 {
        return;
    }
    let base = t.offset_m();
    let mut best = (min_gap(t), base);
    for k in 1..40 {
        if best.0 >= MIN_SEPARATION_M {
            break;
        }
        t.set_offset_m(base + k as f64 * 0.9);
        let g = min_gap(t);
        if g > best.0 {
            best = (g, t.offset_m());
        }
    }
    t.set_offset_m(best.1);
}
