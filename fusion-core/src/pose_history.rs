//! Per-robot pose history in the server clock, evaluated at any time by linear interpolation
//! of position and spherical interpolation (slerp) of orientation.

use std::collections::VecDeque;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

/// How poses are looked up.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PoseLookup {
    /// Interpolate at the exact query time (default).
    Exact,
    /// Snap the query time to a fixed grid first (the thesis resampled at 25 ms).
    Grid {
        /// Grid step, ns.
        step_ns: i64,
    },
}

/// Why no pose could be given.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PoseError {
    /// No pose yet.
    #[error("no pose received yet")]
    Empty,
    /// The time lies before the oldest or after the newest pose (by more than the tolerance).
    #[error("time {t_ns} ns is outside the pose history [{first_ns}, {last_ns}]")]
    OutOfSpan {
        /// Query time.
        t_ns: i64,
        /// Oldest pose.
        first_ns: i64,
        /// Newest pose.
        last_ns: i64,
    },
}

/// A time-ordered pose history with bounded length.
#[derive(Debug, Clone)]
pub struct PoseHistory {
    samples: VecDeque<(i64, Isometry3<f64>)>,
    capacity: usize,
    lookup: PoseLookup,
    max_extrapolation_ns: i64,
}

/// How far past the newest pose a query may extrapolate by default: a radar frame usually
/// arrives before the pose that follows its capture time, and waiting for it would add up to
/// a pose period of latency; over 25 ms a robot at 0.8 m/s is extrapolated to millimetres.
pub const DEFAULT_MAX_EXTRAPOLATION_NS: i64 = 25_000_000;

impl PoseHistory {
    /// Keeps up to `capacity` poses (e.g. 10 s at 200 Hz = 2000).
    pub fn new(capacity: usize, lookup: PoseLookup) -> Self {
        PoseHistory {
            samples: VecDeque::with_capacity(capacity.min(4096)),
            capacity: capacity.max(2),
            lookup,
            max_extrapolation_ns: DEFAULT_MAX_EXTRAPOLATION_NS,
        }
    }

    /// Sets how far past the newest pose queries may extrapolate (0: never).
    pub fn with_max_extrapolation_ns(mut self, ns: i64) -> Self {
        self.max_extrapolation_ns = ns.max(0);
        self
    }

    /// Inserts a pose at server time `t_ns`, keeping time order; a pose at an existing time
    /// replaces nothing and returns false (a duplicate).
    pub fn insert(&mut self, t_ns: i64, pose: Isometry3<f64>) -> bool {
        let at = self.samples.partition_point(|(t, _)| *t < t_ns);
        if self.samples.get(at).is_some_and(|(t, _)| *t == t_ns) {
            return false;
        }
        self.samples.insert(at, (t_ns, pose));
        while self.samples.len() > self.capacity {
            self.samples.pop_front();
        }
        true
    }

    /// Time span covered, if any.
    pub fn span(&self) -> Option<(i64, i64)> {
        Some((self.samples.front()?.0, self.samples.back()?.0))
    }

    /// Number of poses held.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// Whether the history is empty.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// The pose at `t_ns`.
    pub fn pose_at(&self, t_ns: i64) -> Result<Isometry3<f64>, PoseError> {
        let t = match self.lookup {
            PoseLookup::Exact => t_ns,
            PoseLookup::Grid { step_ns } => (t_ns as f64 / step_ns as f64).round() as i64 * step_ns,
        };
        let (first, last) = self.span().ok_or(PoseError::Empty)?;
        if t < first || t > last + self.max_extrapolation_ns {
            return Err(PoseError::OutOfSpan { t_ns, first_ns: first, last_ns: last });
        }
        if t > last {
            // constant velocity from the last two poses
            let n = self.samples.len();
            if n < 2 {
                return Ok(self.samples[n - 1].1);
            }
            let ((ta, a), (tb, b)) = (self.samples[n - 2], self.samples[n - 1]);
            return Ok(interpolate(&a, &b, (t - ta) as f64 / (tb - ta) as f64));
        }
        let i = self.samples.partition_point(|(ts, _)| *ts <= t);
        let (ta, a) = self.samples[i - 1];
        let Some(&(tb, b)) = self.samples.get(i) else {
            return Ok(a);
        };
        Ok(interpolate(&a, &b, (t - ta) as f64 / (tb - ta) as f64))
    }
}

/// Pose between `a` (s = 0) and `b` (s = 1): lerp of position, slerp of orientation.
pub fn interpolate(a: &Isometry3<f64>, b: &Isometry3<f64>, s: f64) -> Isometry3<f64> {
    let p: Vector3<f64> = a.translation.vector.lerp(&b.translation.vector, s);
    let q: UnitQuaternion<f64> = a.rotation.try_slerp(&b.rotation, s, 1e-9).unwrap_or(a.rotation);
    Isometry3::from_parts(Translation3::from(p), q)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    fn pose(x: f64, yaw: f64) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::new(x, 2.0 * x, 0.0), UnitQuaternion::from_euler_angles(0.0, 0.0, yaw))
    }

    #[test]
    fn interpolates_position_and_yaw_at_the_exact_time() {
        let mut h = PoseHistory::new(100, PoseLookup::Exact).with_max_extrapolation_ns(0);
        h.insert(0, pose(0.0, 0.0));
        h.insert(1_000, pose(1.0, FRAC_PI_2));
        let p = h.pose_at(250).unwrap();
        assert!((p.translation.vector - Vector3::new(0.25, 0.5, 0.0)).norm() < 1e-12);
        assert!((p.rotation.euler_angles().2 - FRAC_PI_2 / 4.0).abs() < 1e-9);
        assert_eq!(h.pose_at(1_000).unwrap(), pose(1.0, FRAC_PI_2));
        assert_eq!(h.pose_at(1_001), Err(PoseError::OutOfSpan { t_ns: 1_001, first_ns: 0, last_ns: 1_000 }));
    }

    #[test]
    fn out_of_order_and_duplicate_inserts() {
        let mut h = PoseHistory::new(3, PoseLookup::Exact);
        assert!(h.insert(20, pose(2.0, 0.0)));
        assert!(h.insert(10, pose(1.0, 0.0)));
        assert!(!h.insert(10, pose(9.0, 0.0)));
        h.insert(30, pose(3.0, 0.0));
        h.insert(40, pose(4.0, 0.0));
        assert_eq!(h.span(), Some((20, 40)), "capacity drops the oldest");
        assert!((h.pose_at(35).unwrap().translation.x - 3.5).abs() < 1e-12);
    }

    #[test]
    fn extrapolates_a_little_past_the_newest_pose() {
        let mut h = PoseHistory::new(10, PoseLookup::Exact).with_max_extrapolation_ns(500);
        h.insert(0, pose(0.0, 0.0));
        h.insert(1_000, pose(1.0, 0.2));
        let p = h.pose_at(1_400).unwrap();
        assert!((p.translation.x - 1.4).abs() < 1e-12);
        assert!((p.rotation.euler_angles().2 - 0.28).abs() < 1e-9);
        assert!(matches!(h.pose_at(1_501), Err(PoseError::OutOfSpan { .. })));
        assert!(matches!(h.pose_at(-1), Err(PoseError::OutOfSpan { .. })), "never before the first");
    }

    #[test]
    fn grid_lookup_snaps_to_the_step() {
        let mut h = PoseHistory::new(10, PoseLookup::Grid { step_ns: 25 });
        h.insert(0, pose(0.0, 0.0));
        h.insert(100, pose(1.0, 0.0));
        assert!((h.pose_at(37).unwrap().translation.x - 0.25).abs() < 1e-12, "37 → 25");
        assert!((h.pose_at(38).unwrap().translation.x - 0.5).abs() < 1e-12, "38 → 50");
    }

    #[test]
    fn slerp_takes_the_short_way_round() {
        let a = pose(0.0, 3.0);
        let b = pose(0.0, -3.0); // 0.28 rad apart across ±π
        let mid = interpolate(&a, &b, 0.5).rotation.euler_angles().2;
        assert!((mid.abs() - std::f64::consts::PI).abs() < 1e-9, "{mid}");
    }
}
