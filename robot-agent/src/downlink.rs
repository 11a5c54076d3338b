//! The downlink: an agent subscribes to `<prefix>/occupancy/frame`, keeps the voxels within
//! `downlink_radius_m` of itself, and records when each frame arrives, so end-to-end latency is
//! measured at the robot — from the capture of the newest radar frame that went into the
//! occupancy (at whichever robot) to its arrival here. Behind an emulated link the frames come
//! back through the link's downlink direction.
//!
//! Arrival is stamped with the wall clock, like the server's clocks: agent and server must
//! share one (one host, or hosts synchronised by PTP/NTP), not the agent's simulated clock.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

use prost::Message;

use cpml_proto::v1::OccupancyFrame;
use cpml_proto::SCHEMA_VERSION;
use cpml_stats::{LatencyStats, Percentiles};

/// What the downlink saw, returned in the agent's report.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DownlinkReport {
    /// Occupancy frames received and decoded.
    pub frames: u64,
    /// Messages on the key that were not valid occupancy frames.
    pub rejected: u64,
    /// Voxels within the radius, summed over frames.
    pub nearby_voxels: u64,
    /// Occupied voxels (above the frame's threshold) within the radius, summed over frames.
    pub nearby_occupied: u64,
    /// Sensor capture (newest contributing frame) → arrival here, all frames of the run.
    pub latency: Percentiles,
    /// The same, by the robot whose radar frame was the newest in the occupancy.
    pub latency_by_source: BTreeMap<u32, Percentiles>,
}

#[derive(Debug)]
struct State {
    radius_m: f64,
    position_m: Option<[f64; 2]>,
    frames: u64,
    rejected: u64,
    nearby_voxels: u64,
    nearby_occupied: u64,
    latency: LatencyStats,
    by_source: BTreeMap<u32, LatencyStats>,
}

/// Shared between the subscriber callback and the publishing loop (which moves the robot).
#[derive(Debug, Clone)]
pub struct Downlink(Arc<Mutex<State>>);

impl Downlink {
    /// Keeps voxels within `radius_m` (2-D distance of voxel centres).
    pub fn new(radius_m: f64) -> Self {
        Downlink(Arc::new(Mutex::new(State {
            radius_m,
            position_m: None,
            frames: 0,
            rejected: 0,
            nearby_voxels: 0,
            nearby_occupied: 0,
            latency: LatencyStats::default(),
            by_source: BTreeMap::new(),
        })))
    }

    fn state(&self) -> std::sync::MutexGuard<'_, State> {
        self.0.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Where the robot is now (from its own pose stream).
    pub fn set_position(&self, x_m: f64, y_m: f64) {
        self.state().position_m = Some([x_m, y_m]);
    }

    /// One message on the occupancy key, received at `received_ns` (wall clock).
    pub fn receive(&self, bytes: &[u8], received_ns: i64) {
        // decode outside the lock: the publishing loop takes it for every pose
        let decoded = OccupancyFrame::decode(bytes)
            .ok()
            .filter(|f| f.header.as_ref().is_some_and(|h| h.schema_version == SCHEMA_VERSION) && f.latency.is_some());
        let mut s = self.state();
        let Some(frame) = decoded else {
            s.rejected += 1;
            return;
        };
        s.frames += 1;
        if let Some(latency) = &frame.latency {
            let ns = received_ns - latency.sensor_timestamp_ns;
            s.latency.record(received_ns, ns);
            s.by_source.entry(latency.sensor_robot_id).or_default().record(received_ns, ns);
        }
        if let Some([x, y]) = s.position_m {
            let (v, r2) = (f64::from(frame.voxel_size_m), s.radius_m * s.radius_m);
            let near = frame.voxels.iter().filter(|vx| {
                let (cx, cy) = ((f64::from(vx.ix) + 0.5) * v, (f64::from(vx.iy) + 0.5) * v);
                (cx - x).powi(2) + (cy - y).powi(2) <= r2
            });
            let (mut all, mut occupied) = (0, 0);
            for vx in near {
                all += 1;
                occupied += u64::from(vx.probability > frame.decision_threshold);
            }
            s.nearby_voxels += all;
            s.nearby_occupied += occupied;
        }
    }

    /// What was seen so far.
    pub fn report(&self) -> DownlinkReport {
        let s = self.state();
        DownlinkReport {
            frames: s.frames,
            rejected: s.rejected,
            nearby_voxels: s.nearby_voxels,
            nearby_occupied: s.nearby_occupied,
            latency: s.latency.all_time(),
            latency_by_source: s.by_source.iter().map(|(r, l)| (*r, l.all_time())).collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cpml_proto::v1::{LatencyBreakdown, OccupiedVoxel};

    #[test]
    fn frames_are_timed_by_source_and_filtered_by_distance() {
        let d = Downlink::new(1.0);
        let voxel = |ix, probability| OccupiedVoxel { ix, iy: 0, iz: 0, probability, ..Default::default() };
        let frame = |sensor_ns, robot| OccupancyFrame {
            header: Some(cpml_proto::wire::header(0, 0, sensor_ns + 5)),
            voxel_size_m: 0.1,
            decision_threshold: 0.5,
            // centres 0.05, 0.95, 1.05 and 5.05 m from the origin
            voxels: vec![voxel(0, 0.9), voxel(9, 0.2), voxel(10, 0.9), voxel(50, 0.9)],
            latency: Some(LatencyBreakdown {
                sensor_timestamp_ns: sensor_ns,
                sensor_robot_id: robot,
                ..Default::default()
            }),
            ..Default::default()
        };
        d.receive(&prost::Message::encode_to_vec(&frame(1_000, 1)), 4_000); // no position yet
        d.set_position(0.0, 0.0);
        d.receive(&prost::Message::encode_to_vec(&frame(2_000, 2)), 9_000);
        d.receive(b"\xff\xffnot protobuf", 9_500);
        let r = d.report();
        assert_eq!((r.frames, r.rejected, r.nearby_voxels, r.nearby_occupied), (2, 1, 2, 1));
        assert_eq!((r.latency.count, r.latency.max_ns), (2, 7_000));
        assert_eq!(r.latency_by_source[&1].p50_ns, 3_000);
        assert_eq!(r.latency_by_source[&2].p50_ns, 7_000);
    }
}
