//! The core's point: a radar detection in the global frame with what the filters need.

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

/// A radar point after transformation to the global frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FusedPoint {
    /// Global position, metres.
    pub global: Point3<f32>,
    /// Robot that measured it.
    pub robot_id: u32,
    /// Azimuth in the sensor frame, radians (for the field-of-view filter).
    pub azimuth_rad: f32,
    /// SNR, dB.
    pub snr_db: f32,
    /// Radial velocity, m/s.
    pub doppler_mps: f32,
}
