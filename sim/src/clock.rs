//! An agent's local clock: the true time plus an offset, a linear drift and optionally one
//! step (an NTP correction, a clock reset) at a given time.

use serde::{Deserialize, Serialize};

/// Largest offset the configuration accepts, ns (SPEC §3: ±0.5 s).
pub const MAX_OFFSET_NS: i64 = 500_000_000;
/// Largest drift the configuration accepts, ppm (SPEC §3: ±100 ppm).
pub const MAX_DRIFT_PPM: f64 = 100.0;

/// `local = true + offset + drift · (true − epoch) (+ step_ns once step_at_s has passed)`; at
/// `epoch` the clocks differ by `offset`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClockModel {
    /// Offset at the epoch, ns.
    pub offset_ns: i64,
    /// Rate error, parts per million (positive: the local clock runs fast).
    pub drift_ppm: f64,
    /// True time at which the offset holds exactly, ns. The live agent reads 0 as "my start
    /// time", so drift accumulates from when the agent starts, not from 1970.
    pub epoch_ns: i64,
    /// The clock jumps by `step_ns` this many seconds after the epoch (unset: never).
    pub step_at_s: Option<f64>,
    /// Size of the step, ns (positive: the clock jumps ahead).
    pub step_ns: i64,
}

impl Default for ClockModel {
    fn default() -> Self {
        ClockModel { offset_ns: 0, drift_ppm: 0.0, epoch_ns: 0, step_at_s: None, step_ns: 0 }
    }
}

/// Largest clock step the configuration accepts, ns (one day).
pub const MAX_STEP_NS: i64 = 86_400_000_000_000;

/// A clock setting outside what the model supports.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ClockError {
    /// |offset| > 0.5 s.
    #[error("clock.offset_ns = {0} is outside ±{MAX_OFFSET_NS} ns")]
    Offset(i64),
    /// |drift| > 100 ppm or not finite.
    #[error("clock.drift_ppm = {0} is outside ±{MAX_DRIFT_PPM} ppm")]
    Drift(f64),
    /// A step time that is negative or not finite.
    #[error("clock.step_at_s = {0} must be a time ≥ 0 s after the clock's epoch")]
    StepAt(f64),
    /// A step larger than a day.
    #[error("clock.step_ns = {0} is outside ±{MAX_STEP_NS} ns")]
    Step(i64),
}

impl ClockModel {
    /// A clock of its own for robot `id`, the same every time: the demo's and the container
    /// deployment's robots get these, so every robot's offset and drift differ (within ±0.4 s
    /// and ±60 ppm) and the server has something to estimate.
    pub fn of_robot(id: u32) -> ClockModel {
        let (offset_ns, drift_ppm) = match id {
            1 => (300_000_000, 50.0),
            2 => (-200_000_000, -30.0),
            _ => {
                let k = i64::from(id);
                (((k * 37) % 81 - 40) * 10_000_000, ((k * 23) % 121 - 60) as f64)
            }
        };
        ClockModel { offset_ns, drift_ppm, ..ClockModel::default() }
    }

    /// Checks the configured ranges.
    pub fn validate(&self) -> Result<(), ClockError> {
        if self.offset_ns.abs() > MAX_OFFSET_NS {
            return Err(ClockError::Offset(self.offset_ns));
        }
        if !self.drift_ppm.is_finite() || self.drift_ppm.abs() > MAX_DRIFT_PPM {
            return Err(ClockError::Drift(self.drift_ppm));
        }
        if let Some(at) = self.step_at_s.filter(|s| !(s.is_finite() && *s >= 0.0)) {
            return Err(ClockError::StepAt(at));
        }
        if self.step_ns.abs() > MAX_STEP_NS {
            return Err(ClockError::Step(self.step_ns));
        }
        Ok(())
    }

    /// Local reading at true time `true_ns`.
    pub fn local_ns(&self, true_ns: i64) -> i64 {
        let elapsed = (true_ns - self.epoch_ns) as f64;
        let stepped = self.step_at_s.is_some_and(|s| elapsed >= s * 1e9);
        true_ns
            + self.offset_ns
            + (elapsed * self.drift_ppm * 1e-6).round() as i64
            + if stepped { self.step_ns } else { 0 }
    }

    /// True time at which the local clock reads `local_ns` (inverse of [`ClockModel::local_ns`];
    /// around a backward step two true times read the same, and this gives the later one).
    pub fn true_ns(&self, local_ns: i64) -> i64 {
        let rate = 1.0 + self.drift_ppm * 1e-6;
        let unstepped =
            |local: i64| self.epoch_ns + ((local - self.offset_ns - self.epoch_ns) as f64 / rate).round() as i64;
        match self.step_at_s {
            Some(s) if unstepped(local_ns - self.step_ns) - self.epoch_ns >= (s * 1e9) as i64 => {
                unstepped(local_ns - self.step_ns)
            }
            _ => unstepped(local_ns),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offset_and_drift_accumulate_as_configured() {
        let c = ClockModel { offset_ns: -300_000_000, drift_ppm: 50.0, epoch_ns: 1_000_000_000, ..Default::default() };
        assert_eq!(c.local_ns(1_000_000_000), 700_000_000);
        // 10 s later the clock has gained 50 ppm × 10 s = 0.5 ms
        assert_eq!(c.local_ns(11_000_000_000), 11_000_000_000 - 300_000_000 + 500_000);
        for t in [0i64, 1_000_000_000, 123_456_789_012] {
            assert!((c.true_ns(c.local_ns(t)) - t).abs() <= 1);
        }
    }

    #[test]
    fn out_of_range_settings_name_the_field() {
        let e = ClockModel { offset_ns: 600_000_000, ..Default::default() }.validate().unwrap_err();
        assert!(e.to_string().contains("clock.offset_ns"));
        let e = ClockModel { drift_ppm: f64::NAN, ..Default::default() }.validate().unwrap_err();
        assert!(e.to_string().contains("clock.drift_ppm"));
        let e = ClockModel { step_at_s: Some(f64::NAN), ..Default::default() }.validate().unwrap_err();
        assert!(e.to_string().contains("clock.step_at_s"));
    }

    #[test]
    fn a_step_applies_from_its_time_on() {
        let c = ClockModel { epoch_ns: 1_000, step_at_s: Some(2.0), step_ns: 5_000_000_000, ..Default::default() };
        assert_eq!(c.local_ns(1_000 + 1_999_999_999), 1_000 + 1_999_999_999);
        assert_eq!(c.local_ns(1_000 + 2_000_000_000), 1_000 + 7_000_000_000);
        for t in [0i64, 1_000 + 1_000_000_000, 1_000 + 3_000_000_000] {
            assert_eq!(c.true_ns(c.local_ns(t)), t);
        }
    }
}
