//! A grid A* planner that keeps a clearance from every obstacle, plus string pulling, so that
//! scenario trajectories never pass through workstations, KLT stacks or walls — whatever the
//! layout file holds.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use nalgebra::Point2;

use crate::layout::Layout;

/// Planning cell size, metres.
const CELL_M: f64 = 0.1;
/// Step along a segment when checking it is free, metres.
const CHECK_STEP_M: f64 = 0.05;

/// Why no trajectory could be planned.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    /// The layout leaves no free space for the robot.
    #[error("no free space in layout {0} for a robot of this size")]
    NoFreeSpace(String),
    /// Two goals are in separate free regions.
    #[error("no collision-free path from ({:.2}, {:.2}) to ({:.2}, {:.2})", from.x, from.y, to.x, to.y)]
    Unreachable {
        /// Start.
        from: Point2<f64>,
        /// Goal.
        to: Point2<f64>,
    },
}

/// Occupancy grid of cells where a robot centre keeps `clearance_m` from everything.
pub struct GridPlanner<'a> {
    layout: &'a Layout,
    clearance_m: f64,
    nx: usize,
    ny: usize,
    free: Vec<bool>,
}

impl<'a> GridPlanner<'a> {
    /// Rasterises `layout` for a robot centre that must keep `clearance_m` from obstacles.
    pub fn new(layout: &'a Layout, clearance_m: f64) -> Self {
        let a = &layout.arena;
        let nx = ((a.x_max_m - a.x_min_m) / CELL_M).floor() as usize;
        let ny = ((a.y_max_m - a.y_min_m) / CELL_M).floor() as usize;
        let mut planner = GridPlanner { layout, clearance_m, nx, ny, free: Vec::new() };
        planner.free = (0..nx * ny).map(|c| planner.is_free(planner.centre(c))).collect();
        planner
    }

    fn centre(&self, cell: usize) -> Point2<f64> {
        let a = &self.layout.arena;
        let (ix, iy) = (cell % self.nx, cell / self.nx);
        Point2::new(a.x_min_m + (ix as f64 + 0.5) * CELL_M, a.y_min_m + (iy as f64 + 0.5) * CELL_M)
    }

    fn cell_of(&self, p: Point2<f64>) -> usize {
        let a = &self.layout.arena;
        let ix = (((p.x - a.x_min_m) / CELL_M).floor().max(0.0) as usize).min(self.nx - 1);
        let iy = (((p.y - a.y_min_m) / CELL_M).floor().max(0.0) as usize).min(self.ny - 1);
        iy * self.nx + ix
    }

    /// Whether a robot centred at `p` keeps its clearance.
    pub fn is_free(&self, p: Point2<f64>) -> bool {
        self.layout.clearance(p) >= self.clearance_m && self.layout.arena.contains(p, self.clearance_m)
    }

    fn segment_free(&self, a: Point2<f64>, b: Point2<f64>) -> bool {
        let steps = ((b - a).norm() / CHECK_STEP_M).ceil().max(1.0) as usize;
        (0..=steps).all(|k| self.is_free(a + (b - a) * (k as f64 / steps as f64)))
    }

    /// The free cell nearest to `p` (breadth-first over the grid).
    fn nearest_free(&self, p: Point2<f64>) -> Option<usize> {
        let start = self.cell_of(p);
        if self.free[start] {
            return Some(start);
        }
        let mut seen = vec![false; self.free.len()];
        let mut queue = std::collections::VecDeque::from([start]);
        seen[start] = true;
        while let Some(c) = queue.pop_front() {
            if self.free[c] {
                return Some(c);
            }
            for n in self.neighbours(c).map(|(n, _)| n) {
                if !seen[n] {
                    seen[n] = true;
                    queue.push_back(n);
                }
            }
        }
        None
    }

    fn neighbours(&self, c: usize) -> impl Iterator<Item = (usize, u32)> + '_ {
        let (x, y) = ((c % self.nx) as i64, (c / self.nx) as i64);
        const STEPS: [(i64, i64, u32); 8] =
            [(1, 0, 10), (-1, 0, 10), (0, 1, 10), (0, -1, 10), (1, 1, 14), (1, -1, 14), (-1, 1, 14), (-1, -1, 14)];
        STEPS.iter().filter_map(move |&(dx, dy, cost)| {
            let (nx, ny) = (x + dx, y + dy);
            (nx >= 0 && ny >= 0 && nx < self.nx as i64 && ny < self.ny as i64)
                .then(|| (ny as usize * self.nx + nx as usize, cost))
        })
    }

    /// A* from cell `from` to cell `to` over free cells; returns cell centres.
    fn astar(&self, from: usize, to: usize) -> Option<Vec<Point2<f64>>> {
        let goal = self.centre(to);
        let h = |c: usize| ((self.centre(c) - goal).norm() / CELL_M * 10.0) as u32;
        let mut cost = vec![u32::MAX; self.free.len()];
        let mut parent = vec![usize::MAX; self.free.len()];
        let mut open = BinaryHeap::from([Reverse((h(from), from))]);
        cost[from] = 0;
        while let Some(Reverse((_, c))) = open.pop() {
            if c == to {
                let mut path = vec![self.centre(c)];
                let mut at = c;
                while parent[at] != usize::MAX {
                    at = parent[at];
                    path.push(self.centre(at));
                }
                path.reverse();
                return Some(path);
            }
            for (n, step) in self.neighbours(c) {
                let next = cost[c] + step;
                if self.free[n] && next < cost[n] {
                    cost[n] = next;
                    parent[n] = c;
                    open.push(Reverse((next + h(n), n)));
                }
            }
        }
        None
    }

    /// Keeps only the corners of a grid path that line of sight cannot skip.
    fn string_pull(&self, path: &[Point2<f64>]) -> Vec<Point2<f64>> {
        let mut out = vec![path[0]];
        let mut i = 0;
        while i + 1 < path.len() {
            let mut j = path.len() - 1;
            while j > i + 1 && !self.segment_free(path[i], path[j]) {
                j -= 1;
            }
            out.push(path[j]);
            i = j;
        }
        out
    }

    /// A closed collision-free polyline visiting `goals` in order and returning to the first.
    /// Goals inside obstacles move to the nearest free cell.
    pub fn plan_loop(&self, goals: &[Point2<f64>]) -> Result<Vec<Point2<f64>>, PlanError> {
        let cells = goals
            .iter()
            .map(|g| self.nearest_free(*g).ok_or_else(|| PlanError::NoFreeSpace(self.layout.name.clone())))
            .collect::<Result<Vec<_>, _>>()?;
        let mut polyline: Vec<Point2<f64>> = Vec::new();
        for k in 0..cells.len() {
            let (a, b) = (cells[k], cells[(k + 1) % cells.len()]);
            if a == b {
                continue;
            }
            let leg = self.astar(a, b).ok_or(PlanError::Unreachable { from: self.centre(a), to: self.centre(b) })?;
            let leg = self.string_pull(&leg);
            let skip = usize::from(!polyline.is_empty());
            polyline.extend_from_slice(&leg[skip..]);
        }
        if polyline.is_empty() {
            polyline.push(self.centre(cells[0]));
        }
        // the loop closes on itself: drop the repeated first point
        if polyline.len() > 1 && (polyline[0] - polyline[polyline.len() - 1]).norm() < 1e-9 {
            polyline.pop();
        }
        Ok(polyline)
    }
}
