//! Closed waypoint trajectories at constant speed, with yaw following the path.

use nalgebra::{Isometry3, Point2, Point3, Translation3, UnitQuaternion, Vector2, Vector3};

/// Half the window over which the heading is taken, metres: turns at corners are smooth.
const HEADING_WINDOW_M: f64 = 0.15;

/// The robot body's pose on the floor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyPose {
    /// Body origin (floor level), global frame, metres.
    pub position: Point2<f64>,
    /// Heading of body X from global x, radians.
    pub yaw_rad: f64,
}

impl BodyPose {
    /// Body → global transform.
    pub fn isometry(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(self.position.x, self.position.y, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw_rad),
        )
    }

    /// The same pose as a 3-D point.
    pub fn position3(&self) -> Point3<f64> {
        Point3::new(self.position.x, self.position.y, 0.0)
    }
}

/// A closed polyline driven at constant speed, starting `offset_m` along it at t = 0.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    waypoints: Vec<Point2<f64>>,
    /// Arc length at each waypoint; the last entry closes the loop back to waypoint 0.
    cumulative_m: Vec<f64>,
    speed_mps: f64,
    offset_m: f64,
}

impl Trajectory {
    /// A loop through `waypoints` (the last joins the first) at `speed_mps`.
    pub fn new(waypoints: Vec<Point2<f64>>, speed_mps: f64, offset_m: f64) -> Self {
        let n = waypoints.len();
        let mut cumulative_m = Vec::with_capacity(n + 1);
        let mut s = 0.0;
        cumulative_m.push(0.0);
        for k in 0..n {
            s += (waypoints[(k + 1) % n] - waypoints[k]).norm();
            cumulative_m.push(s);
        }
        Trajectory { waypoints, cumulative_m, speed_mps, offset_m }
    }

    /// The waypoints of the loop.
    pub fn waypoints(&self) -> &[Point2<f64>] {
        &self.waypoints
    }

    /// Length of one lap, metres.
    pub fn length_m(&self) -> f64 {
        self.cumulative_m.last().copied().unwrap_or(0.0)
    }

    /// Driving speed, m/s.
    pub fn speed_mps(&self) -> f64 {
        self.speed_mps
    }

    /// Arc length at t = 0, metres.
    pub fn offset_m(&self) -> f64 {
        self.offset_m
    }

    /// Moves the start along the path.
    pub fn set_offset_m(&mut self, offset_m: f64) {
        self.offset_m = offset_m;
    }

    /// Point at arc length `s` (any real; wraps around the loop).
    pub fn point_at_arc(&self, s: f64) -> Point2<f64> {
        let len = self.length_m();
        if len < 1e-9 {
            return self.waypoints[0];
        }
        let s = s.rem_euclid(len);
        let k = self.cumulative_m.partition_point(|&c| c <= s).saturating_sub(1).min(self.waypoints.len() - 1);
        let (a, b) = (self.waypoints[k], self.waypoints[(k + 1) % self.waypoints.len()]);
        let seg = self.cumulative_m[k + 1] - self.cumulative_m[k];
        if seg < 1e-12 {
            return a;
        }
        a + (b - a) * ((s - self.cumulative_m[k]) / seg)
    }

    /// Body pose at session time `t_s` seconds.
    pub fn pose_at(&self, t_s: f64) -> BodyPose {
        let s = self.offset_m + self.speed_mps * t_s;
        let position = self.point_at_arc(s);
        let ahead: Vector2<f64> = self.point_at_arc(s + HEADING_WINDOW_M) - self.point_at_arc(s - HEADING_WINDOW_M);
        let yaw_rad = if ahead.norm() > 1e-9 { ahead.y.atan2(ahead.x) } else { 0.0 };
        BodyPose { position, yaw_rad }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn square_loop_positions_and_heading() {
        let sq = vec![Point2::new(0.0, 0.0), Point2::new(2.0, 0.0), Point2::new(2.0, 2.0), Point2::new(0.0, 2.0)];
        let t = Trajectory::new(sq, 0.5, 0.0);
        assert!((t.length_m() - 8.0).abs() < 1e-12);
        let p = t.pose_at(2.0); // 1 m along the first side
        assert!((p.position - Point2::new(1.0, 0.0)).norm() < 1e-12);
        assert!(p.yaw_rad.abs() < 1e-12);
        let q = t.pose_at(6.0); // 3 m: 1 m up the second side, heading +y
        assert!((q.position - Point2::new(2.0, 1.0)).norm() < 1e-12);
        assert!((q.yaw_rad - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
        let lap = t.pose_at(16.0);
        assert!((lap.position - Point2::new(0.0, 0.0)).norm() < 1e-9, "one lap returns to the start");
        // at a corner the heading is half-way between the sides
        let corner = t.pose_at(4.0);
        assert!((corner.yaw_rad - std::f64::consts::FRAC_PI_4).abs() < 1e-9);
    }
}
