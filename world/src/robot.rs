//! The robots: footprint, height and radar mount.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// Body and sensor geometry of a robot (RoboMaster-class by default [T]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotSpec {
    /// Footprint length along body X, metres [T: 0.32].
    pub length_m: f64,
    /// Footprint width along body Y [T: 0.24].
    pub width_m: f64,
    /// Body height (our choice).
    pub height_m: f64,
    /// Radar mount in the body frame (X forward, Y left, Z up, origin on the floor).
    pub radar_mount: RadarMount,
}

/// Where the radar sits on the body, its axes aligned with the body's unless yawed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RadarMount {
    /// Forward offset, metres (default 0.12).
    pub x_m: f64,
    /// Left offset (default 0).
    pub y_m: f64,
    /// Height above the floor (default 0.20).
    pub z_m: f64,
    /// Yaw of the boresight from body X, radians (default 0).
    pub yaw_rad: f64,
}

impl Default for RadarMount {
    fn default() -> Self {
        RadarMount { x_m: 0.12, y_m: 0.0, z_m: 0.20, yaw_rad: 0.0 }
    }
}

impl RadarMount {
    /// Sensor → body transform.
    pub fn isometry(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(self.x_m, self.y_m, self.z_m),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw_rad),
        )
    }
}

impl Default for RobotSpec {
    fn default() -> Self {
        RobotSpec { length_m: 0.32, width_m: 0.24, height_m: 0.27, radar_mount: RadarMount::default() }
    }
}

impl RobotSpec {
    /// Radius of the circle that holds the footprint, metres.
    pub fn bounding_radius_m(&self) -> f64 {
        (self.length_m / 2.0).hypot(self.width_m / 2.0)
    }
}
