//! Phase alignment, pure: what the server's clock-sync requests announce (its estimate of the
//! robot's clock offset and its fusion cycles' grid) and how far a radar frame moves onto that
//! grid. The live agent and the virtual-time sweep apply the same rule.

use cpml_proto::v1::ClockSyncRequest;

/// A radar frame closer than this to the server's cycle grid is left where it is, ns.
pub const ALIGN_DEADBAND_NS: i64 = 200_000;

/// What the server's clock-sync requests announce: its estimate of this robot's clock offset
/// and its fusion cycles' grid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Alignment {
    /// Robot clock minus server clock, ns.
    pub robot_offset_ns: i64,
    /// A cycle instant, server clock, ns.
    pub phase_ns: i64,
    /// The cycle period, ns.
    pub period_ns: i64,
}

impl Alignment {
    /// What a request announces, if it announces both the offset and the phase.
    pub fn announced(req: &ClockSyncRequest) -> Option<Alignment> {
        match (req.robot_offset_ns, req.frame_phase_ns) {
            (Some(robot_offset_ns), Some(phase_ns)) => {
                Some(Alignment { robot_offset_ns, phase_ns, period_ns: req.frame_period_ns as i64 })
            }
            _ => None,
        }
    }

    /// Whether the server's cycles have this radar's period (within 1 %).
    pub fn fits(&self, radar_period_ns: i64) -> bool {
        (self.period_ns - radar_period_ns).abs() * 100 < radar_period_ns
    }

    /// How far to move a capture stamped `stamp_ns` (robot clock) onto a cycle instant, ns:
    /// back only within the first quarter period after an instant (so the frame stays in its
    /// cycle, which may be about to go out), otherwise forward — a frame moved back into a
    /// cycle the server already emitted would be late.
    pub fn shift_ns(&self, stamp_ns: i64) -> i64 {
        let p = self.period_ns;
        let past = (stamp_ns - self.robot_offset_ns - self.phase_ns).rem_euclid(p);
        if past > p / 4 {
            p - past
        } else {
            -past
        }
    }

    /// The shift, s, for the next radar frame due at session time `next_s` (stamped
    /// `stamp_ns`) of a radar with period `radar_period_ns`, whose last event was at `last_s`:
    /// none when the grid does not fit the radar or the frame is already on it; never into
    /// the past (a later instant of the grid instead).
    pub fn radar_shift_s(&self, next_s: f64, stamp_ns: i64, last_s: f64, radar_period_ns: i64) -> Option<f64> {
        if !self.fits(radar_period_ns) {
            return None;
        }
        let mut shift_ns = self.shift_ns(stamp_ns);
        if next_s + shift_ns as f64 / 1e9 < last_s {
            shift_ns += radar_period_ns;
        }
        (shift_ns.abs() > ALIGN_DEADBAND_NS).then(|| shift_ns as f64 / 1e9)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_capture_moves_to_the_nearest_cycle_instant_of_the_server() {
        let ms = 1_000_000;
        // the robot's clock reads 40 ms ahead; the server's cycles fall on 10 ms + k · 33 ms
        let a = Alignment { robot_offset_ns: 40 * ms, phase_ns: 10 * ms, period_ns: 33 * ms };
        assert_eq!(a.shift_ns(50 * ms), 0, "server time 10 ms: on the grid");
        assert_eq!(a.shift_ns(55 * ms), -5 * ms, "5 ms late: earlier");
        assert_eq!(a.shift_ns(80 * ms), 3 * ms, "30 ms past: 3 ms to the next instant");
        assert_eq!(a.shift_ns(60 * ms), 23 * ms, "10 ms past: forward, never back into an emitted cycle");
        assert_eq!(a.shift_ns(50 * ms + 330 * ms), 0, "any cycle");
        assert!(a.fits(33 * ms) && !a.fits(50 * ms));
    }

    #[test]
    fn a_shift_never_goes_into_the_past_and_small_ones_are_left() {
        let ms = 1_000_000;
        let a = Alignment { robot_offset_ns: 0, phase_ns: 0, period_ns: 33 * ms };
        // 5 ms past an instant: back 5 ms, unless that is before the last event
        assert_eq!(a.radar_shift_s(1.0, 5 * ms, 0.9, 33 * ms), Some(-0.005));
        assert_eq!(a.radar_shift_s(1.0, 5 * ms, 0.999, 33 * ms), Some(0.028));
        assert_eq!(a.radar_shift_s(1.0, 100_000, 0.9, 33 * ms), None, "within the dead band");
        assert_eq!(a.radar_shift_s(1.0, 5 * ms, 0.9, 50 * ms), None, "another period");
    }
}
