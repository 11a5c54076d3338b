//! Sensor → body → global (SPEC §5.2): `P_global = R_robot · (R_sensor · P_local + T_sensor) + T_robot`.

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// A signed permutation of the global axes, applied to a pose source's poses: some motion
/// capture setups report x = −y, y = −x relative to the arena [T]. Configuration, not code.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AxisMap {
    /// Row-major matrix taking source coordinates to arena coordinates.
    pub matrix: [[f64; 3]; 3],
}

impl Default for AxisMap {
    fn default() -> Self {
        AxisMap { matrix: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]] }
    }
}

impl AxisMap {
    /// The thesis's swap for two of its layouts: x = −y, y = −x.
    pub fn swap_negate_xy() -> Self {
        AxisMap { matrix: [[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]] }
    }

    fn m(&self) -> Matrix3<f64> {
        Matrix3::from_row_slice(&self.matrix.concat())
    }

    /// Whether the matrix is a signed permutation (orthogonal, entries 0 / ±1).
    pub fn is_signed_permutation(&self) -> bool {
        let m = self.m();
        m.iter().all(|v| *v == 0.0 || v.abs() == 1.0) && (m * m.transpose() - Matrix3::identity()).norm() < 1e-12
    }

    /// The source pose in arena coordinates. The position maps by `M`; the body's forward
    /// (X) and up (Z) axes map by `M` too and the rotation is rebuilt from them, so the result
    /// stays a proper rotation even for a mirroring map (det M = −1, like x = −y, y = −x):
    /// the robot keeps its handedness, only the world's axes change.
    pub fn apply(&self, pose: &Isometry3<f64>) -> Isometry3<f64> {
        let m = self.m();
        let t = m * pose.translation.vector;
        let forward = m * (pose.rotation * Vector3::x());
        let up = m * (pose.rotation * Vector3::z());
        let r = Matrix3::from_columns(&[forward, up.cross(&forward), up]);
        let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
        Isometry3::from_parts(t.into(), rotation)
    }
}

/// Body pose from a protobuf-style position and (w, x, y, z) quaternion; normalises the
/// quaternion (receivers validated it to within 1e-3 of unit length).
pub fn body_pose(x: f64, y: f64, z: f64, qw: f64, qx: f64, qy: f64, qz: f64) -> Isometry3<f64> {
    let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(qw, qx, qy, qz));
    Isometry3::from_parts(nalgebra::Translation3::new(x, y, z), q)
}

/// Sensor-frame points to the global frame through the mount and the body pose.
pub fn to_global(local: Point3<f64>, sensor_to_body: &Isometry3<f64>, body_to_global: &Isometry3<f64>) -> Point3<f64> {
    body_to_global * (sensor_to_body * local)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Translation3;
    use std::f64::consts::FRAC_PI_2;

    #[test]
    fn hand_computed_transform_with_yaw() {
        // sensor 0.12 m ahead of the body, 0.2 m up; robot at (2, 1) facing +y (yaw 90°)
        let mount = Isometry3::from_parts(Translation3::new(0.12, 0.0, 0.2), UnitQuaternion::identity());
        let body = Isometry3::from_parts(
            Translation3::new(2.0, 1.0, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), FRAC_PI_2),
        );
        // a point 3 m straight ahead of the sensor, 0.1 m above it
        let g = to_global(Point3::new(3.0, 0.0, 0.1), &mount, &body);
        // ahead = +y: y = 1 + 0.12 + 3, x stays 2, z = 0.2 + 0.1
        assert!((g - Point3::new(2.0, 4.12, 0.3)).norm() < 1e-12, "{g}");
        // a point 1 m to the sensor's left goes to −x
        let l = to_global(Point3::new(0.0, 1.0, 0.0), &mount, &body);
        assert!((l - Point3::new(1.0, 1.12, 0.2)).norm() < 1e-12, "{l}");
    }

    #[test]
    fn quaternion_convention_is_w_first_hamilton() {
        // yaw +90° about z: w = cos 45°, z = sin 45°
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let p = body_pose(0.0, 0.0, 0.0, h, 0.0, 0.0, h);
        let v = p * Point3::new(1.0, 0.0, 0.0);
        assert!((v - Point3::new(0.0, 1.0, 0.0)).norm() < 1e-12);
        // an unnormalised quaternion is normalised
        let p2 = body_pose(0.0, 0.0, 0.0, 2.0 * h, 0.0, 0.0, 2.0 * h);
        assert!((p2 * Point3::new(1.0, 0.0, 0.0) - v).norm() < 1e-12);
    }

    #[test]
    fn axis_swap_maps_source_poses_into_the_arena() {
        let swap = AxisMap::swap_negate_xy();
        assert!(swap.is_signed_permutation());
        assert!(!AxisMap { matrix: [[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]] }.is_signed_permutation());
        // a source pose at (1, 2) facing source +x
        let src = Isometry3::from_parts(Translation3::new(1.0, 2.0, 0.0), UnitQuaternion::identity());
        let a = swap.apply(&src);
        assert!((a.translation.vector - Vector3::new(-2.0, -1.0, 0.0)).norm() < 1e-12);
        // the robot faces source +x, which is arena −y; its left (source +y = arena −x)
        // becomes arena +x for a right-handed robot facing −y
        let fwd = a.rotation * Vector3::x();
        assert!((fwd - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-9, "{fwd}");
        assert!((a.rotation * Vector3::z() - Vector3::z()).norm() < 1e-9);
        // a yawed source pose: facing source +y (arena −x)
        let yawed = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), FRAC_PI_2),
        );
        let f = swap.apply(&yawed).rotation * Vector3::x();
        assert!((f - Vector3::new(-1.0, 0.0, 0.0)).norm() < 1e-9, "{f}");
    }
}
