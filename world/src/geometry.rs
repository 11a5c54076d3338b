//! 2.5-D geometry: floor-standing oriented boxes ("prisms") and rays against them.

use nalgebra::{Point2, Vector2};

/// A floor-standing box: an oriented rectangle footprint extruded from z = 0 to `height_m`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prism {
    /// Footprint centre, global frame, metres.
    pub center: Point2<f64>,
    /// Half length along the box's own x axis and half width along its y axis, metres.
    pub half_extents: Vector2<f64>,
    /// Rotation of the box's x axis from the global x axis, radians.
    pub yaw_rad: f64,
    /// Top of the box, metres above the floor.
    pub height_m: f64,
}

/// Where a ray enters a prism.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RayHit {
    /// Distance along the (unit) ray direction, metres.
    pub range_m: f64,
    /// Outward unit normal of the face that was hit, global frame.
    pub normal: Vector2<f64>,
}

impl Prism {
    /// A prism from footprint size (full length × width) and pose.
    pub fn new(center: Point2<f64>, length_m: f64, width_m: f64, yaw_rad: f64, height_m: f64) -> Self {
        Prism { center, half_extents: Vector2::new(length_m / 2.0, width_m / 2.0), yaw_rad, height_m }
    }

    fn to_local(self, p: Point2<f64>) -> Vector2<f64> {
        let (s, c) = self.yaw_rad.sin_cos();
        let d = p - self.center;
        Vector2::new(c * d.x + s * d.y, -s * d.x + c * d.y)
    }

    fn to_global_dir(self, v: Vector2<f64>) -> Vector2<f64> {
        let (s, c) = self.yaw_rad.sin_cos();
        Vector2::new(c * v.x - s * v.y, s * v.x + c * v.y)
    }

    /// Distance from `p` to the footprint (0 inside).
    pub fn distance(&self, p: Point2<f64>) -> f64 {
        let l = self.to_local(p);
        let dx = (l.x.abs() - self.half_extents.x).max(0.0);
        let dy = (l.y.abs() - self.half_extents.y).max(0.0);
        dx.hypot(dy)
    }

    /// Whether `p` lies inside the footprint.
    pub fn contains(&self, p: Point2<f64>) -> bool {
        let l = self.to_local(p);
        l.x.abs() <= self.half_extents.x && l.y.abs() <= self.half_extents.y
    }

    /// First entry of the ray `origin + t·dir` (`dir` unit length, t ≥ 0) into the footprint,
    /// by the slab method. A ray starting inside the box does not hit it.
    pub fn ray_hit(&self, origin: Point2<f64>, dir: Vector2<f64>) -> Option<RayHit> {
        let o = self.to_local(origin);
        let (s, c) = self.yaw_rad.sin_cos();
        let d = Vector2::new(c * dir.x + s * dir.y, -s * dir.x + c * dir.y);
        let mut t_enter = f64::NEG_INFINITY;
        let mut t_exit = f64::INFINITY;
        let mut normal = Vector2::zeros();
        for axis in 0..2 {
            let (oa, da, h) = (o[axis], d[axis], self.half_extents[axis]);
            if da.abs() < 1e-12 {
                if oa.abs() > h {
                    return None;
                }
                continue;
            }
            let (t0, t1) = ((-h - oa) / da, (h - oa) / da);
            let (near, far) = if t0 < t1 { (t0, t1) } else { (t1, t0) };
            if near > t_enter {
                t_enter = near;
                normal = Vector2::zeros();
                normal[axis] = -da.signum();
            }
            t_exit = t_exit.min(far);
        }
        if t_enter > t_exit || t_enter < 0.0 {
            return None;
        }
        Some(RayHit { range_m: t_enter, normal: self.to_global_dir(normal) })
    }

    /// The four footprint corners, counter-clockwise, global frame.
    pub fn corners(&self) -> [Point2<f64>; 4] {
        let (hx, hy) = (self.half_extents.x, self.half_extents.y);
        [(hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy)].map(|(x, y)| self.center + self.to_global_dir(Vector2::new(x, y)))
    }

    /// The four footprint edges as (start, end, outward normal), global frame.
    pub fn faces(&self) -> [(Point2<f64>, Point2<f64>, Vector2<f64>); 4] {
        let (hx, hy) = (self.half_extents.x, self.half_extents.y);
        let local = [
            ((hx, -hy), (hx, hy), (1.0, 0.0)),
            ((-hx, hy), (-hx, -hy), (-1.0, 0.0)),
            ((hx, hy), (-hx, hy), (0.0, 1.0)),
            ((-hx, -hy), (hx, -hy), (0.0, -1.0)),
        ];
        local.map(|(a, b, n)| {
            let ga = self.center + self.to_global_dir(Vector2::new(a.0, a.1));
            let gb = self.center + self.to_global_dir(Vector2::new(b.0, b.1));
            (ga, gb, self.to_global_dir(Vector2::new(n.0, n.1)))
        })
    }
}

/// Mirror image of `p` across the infinite line through `a` with unit normal `n`.
pub fn mirror(p: Point2<f64>, a: Point2<f64>, n: Vector2<f64>) -> Point2<f64> {
    p - n * (2.0 * (p - a).dot(&n))
}

/// Wraps an angle to (-π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let r = a.rem_euclid(std::f64::consts::TAU);
    if r > std::f64::consts::PI {
        r - std::f64::consts::TAU
    } else {
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    #[test]
    fn ray_enters_the_near_face() {
        let b = Prism::new(Point2::new(5.0, 0.0), 1.0, 0.65, 0.0, 0.9);
        let hit = b.ray_hit(Point2::origin(), Vector2::new(1.0, 0.0)).unwrap();
        assert!((hit.range_m - 4.5).abs() < 1e-12);
        assert!((hit.normal - Vector2::new(-1.0, 0.0)).norm() < 1e-12);
        assert!(b.ray_hit(Point2::origin(), Vector2::new(-1.0, 0.0)).is_none());
        assert!(b.ray_hit(Point2::origin(), Vector2::new(0.0, 1.0)).is_none());
        assert!(b.ray_hit(Point2::new(5.0, 0.0), Vector2::new(1.0, 0.0)).is_none(), "inside");
    }

    #[test]
    fn rotated_box_distance_and_contains() {
        let b = Prism::new(Point2::new(0.0, 0.0), 1.0, 0.65, FRAC_PI_2, 0.9);
        // rotated 90°: the 1.0 m side now runs along global y
        assert!(b.contains(Point2::new(0.0, 0.45)));
        assert!(!b.contains(Point2::new(0.45, 0.0)));
        assert!((b.distance(Point2::new(1.325, 0.0)) - 1.0).abs() < 1e-12);
        let hit = b.ray_hit(Point2::new(0.0, -3.0), Vector2::new(0.0, 1.0)).unwrap();
        assert!((hit.range_m - 2.5).abs() < 1e-12);
        assert!((hit.normal - Vector2::new(0.0, -1.0)).norm() < 1e-9);
    }

    #[test]
    fn mirror_and_wrap() {
        let m = mirror(Point2::new(1.0, 2.0), Point2::new(3.0, 0.0), Vector2::new(1.0, 0.0));
        assert!((m - Point2::new(5.0, 2.0)).norm() < 1e-12);
        assert!((wrap_angle(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        assert!((wrap_angle(-0.5) + 0.5).abs() < 1e-12);
    }
}
