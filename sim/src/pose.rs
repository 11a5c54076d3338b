//! The pose stream: a motion-capture-like body pose with sub-millimetre noise, or an
//! odometry-grade pose with bounded drift.

use serde::{Deserialize, Serialize};

/// Which pose source the agent imitates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PoseSourceKind {
    /// Motion capture [T: Vicon 200 Hz]: white noise well below a millimetre.
    Mocap,
    /// Wheel odometry: slowly wandering error of a few centimetres and about a degree.
    Odometry,
}

/// Pose stream settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PoseConfig {
    /// Samples per second (SPEC: 100–200).
    pub rate_hz: f64,
    /// Noise model.
    pub source: PoseSourceKind,
    /// White position noise per axis, metres (mocap default 0.3 mm).
    pub sigma_m: f64,
    /// White yaw noise, degrees.
    pub sigma_yaw_deg: f64,
    /// Odometry only: amplitude of the wandering position error, metres.
    pub drift_m: f64,
    /// Odometry only: amplitude of the wandering yaw error, degrees.
    pub drift_yaw_deg: f64,
}

impl Default for PoseConfig {
    fn default() -> Self {
        PoseConfig {
            rate_hz: 200.0,
            source: PoseSourceKind::Mocap,
            sigma_m: 3e-4,
            sigma_yaw_deg: 0.05,
            drift_m: 0.05,
            drift_yaw_deg: 1.0,
        }
    }
}

/// A pose setting out of range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("pose.{field} = {value}: {why}")]
pub struct PoseConfigError {
    /// The field of `[pose]`.
    pub field: &'static str,
    /// Its value.
    pub value: f64,
    /// What it must be.
    pub why: &'static str,
}

impl PoseConfig {
    /// Odometry-grade defaults: 2 mm white noise on top of the drift.
    pub fn odometry() -> Self {
        PoseConfig { source: PoseSourceKind::Odometry, sigma_m: 2e-3, sigma_yaw_deg: 0.2, ..PoseConfig::default() }
    }

    /// Checks ranges; the error names the field.
    pub fn validate(&self) -> Result<(), PoseConfigError> {
        if !(self.rate_hz.is_finite() && (1.0..=1000.0).contains(&self.rate_hz)) {
            return Err(PoseConfigError { field: "rate_hz", value: self.rate_hz, why: "must be in [1, 1000]" });
        }
        for (field, v) in [
            ("sigma_m", self.sigma_m),
            ("sigma_yaw_deg", self.sigma_yaw_deg),
            ("drift_m", self.drift_m),
            ("drift_yaw_deg", self.drift_yaw_deg),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(PoseConfigError { field, value: v, why: "must be a non-negative number" });
            }
        }
        Ok(())
    }
}

/// A seeded, bounded, smooth error signal: two incommensurate sinusoids (odometry drift
/// that wanders but never runs away, so arbitrarily long sessions stay plausible).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Wander {
    omega: [f64; 2],
    phase: [f64; 2],
}

impl Wander {
    pub(crate) fn new(rng: &mut impl rand::Rng) -> Self {
        Wander {
            omega: [rng.random_range(0.02..0.08), rng.random_range(0.09..0.2)],
            phase: [rng.random_range(0.0..std::f64::consts::TAU), rng.random_range(0.0..std::f64::consts::TAU)],
        }
    }

    /// Value in [-1, 1] at time `t_s`.
    pub(crate) fn at(&self, t_s: f64) -> f64 {
        0.6 * (self.omega[0] * t_s + self.phase[0]).sin() + 0.4 * (self.omega[1] * t_s + self.phase[1]).sin()
    }
}
