//! The downlink: an agent subscribes to `<prefix>/occupancy/frame`, keeps the voxels within
//! `downlink_radius_m` of itself, and records when each frame arrives, so end-to-end latency is
//! measured at the robot — from the capture of the newest radar frame that went into the
//! occupancy (at whichever robot) to its arrival here. Behind an emulated link the frames come
//! back through the link's downlink direction.
//!
//! Arrival is stamped with the wall clock, like the server's clocks: agent and server must
//! share one (one host, or hosts synchronised by PTP/NTP), not the agent's simulated clock.
//!
//! It also keeps the newest occupancy it holds, so the picture can be judged at the robot's
//! own present ([`Downlink::judge`]): at each of its radar instants, the occupied voxels it
//! holds within the radius are checked against the ground truth at that instant — other
//! robots have moved since the capture, so a stale picture puts them in the wrong place — and
//! against the ground truth at the capture, which separates what delay costs from what the
//! model got wrong.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

use prost::Message;

use cpml_proto::v1::OccupancyFrame;
use cpml_proto::SCHEMA_VERSION;
use cpml_sim::messages::seconds_to_ns;
use cpml_sim::Session;
use cpml_stats::{LatencyStats, Percentiles};
use fusion_core::labels::{Class, Labeller, LabellerConfig, PointLabel};
use nalgebra::{Isometry3, Point3};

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
    /// The held picture judged at the robot's radar instants.
    pub neighbourhood: NeighbourhoodReport,
}

/// The occupancy a robot holds about its surroundings, judged at its own present: at each of
/// its radar instants, the occupied voxels of the newest occupancy frame it holds, within the
/// downlink radius of where it is.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct NeighbourhoodReport {
    /// Instants judged (a picture was held).
    pub instants: u64,
    /// Instants before any occupancy had come back.
    pub instants_without: u64,
    /// Occupied voxels held within the radius, summed over the instants.
    pub held_occupied: u64,
    /// ... of them occupied in the ground truth at the instant.
    pub correct_now: u64,
    /// ... of them occupied in the ground truth at the held frame's capture.
    pub correct_at_capture: u64,
    /// ... of them another robot's body at the capture: what moves while the picture ages.
    pub held_robot: u64,
    /// ... of those occupied in the ground truth at the instant.
    pub robot_correct_now: u64,
    /// The held picture's age at each instant: the instant − its newest sensor capture.
    pub age: Percentiles,
}

impl NeighbourhoodReport {
    /// Share of the held occupied voxels that are occupied now (None: none held).
    pub fn precision_now(&self) -> Option<f64> {
        (self.held_occupied > 0).then(|| self.correct_now as f64 / self.held_occupied as f64)
    }

    /// Share that were occupied when captured: the model's part of the error.
    pub fn precision_at_capture(&self) -> Option<f64> {
        (self.held_occupied > 0).then(|| self.correct_at_capture as f64 / self.held_occupied as f64)
    }

    /// Of the held voxels that were another robot at the capture, the share still occupied
    /// now (None: none held): where the picture's age shows, since robots move and the hall
    /// does not.
    pub fn robot_precision_now(&self) -> Option<f64> {
        (self.held_robot > 0).then(|| self.robot_correct_now as f64 / self.held_robot as f64)
    }
}

/// The newest occupancy frame received: its capture and its occupied voxels' centres.
#[derive(Debug, Clone)]
struct Held {
    capture_ns: i64,
    occupied_m: Vec<[f64; 3]>,
}

/// The judged counts, with the age kept as a distribution until reported.
#[derive(Debug, Default)]
struct Judged {
    counts: NeighbourhoodReport,
    age: LatencyStats,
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
    held: Option<Held>,
    judged: Judged,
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
            held: None,
            judged: Judged::default(),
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
            // the newest picture is kept: a frame overtaken on the way replaces nothing
            let capture_ns = latency.sensor_timestamp_ns;
            if s.held.as_ref().is_none_or(|h| capture_ns > h.capture_ns) {
                let v = f64::from(frame.voxel_size_m);
                let centre = |i: i32| (f64::from(i) + 0.5) * v;
                let occupied_m = frame
                    .voxels
                    .iter()
                    .filter(|vx| vx.probability > frame.decision_threshold)
                    .map(|vx| [centre(vx.ix), centre(vx.iy), centre(vx.iz)])
                    .collect();
                s.held = Some(Held { capture_ns, occupied_m });
            }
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

    /// Adds what `other` saw (another run of the same robot, e.g. another session of a
    /// virtual sweep): its counts, latencies and judged instants. The held picture stays.
    pub fn absorb(&self, other: &Downlink) {
        if Arc::ptr_eq(&self.0, &other.0) {
            return;
        }
        let o = other.state();
        let mut s = self.state();
        s.frames += o.frames;
        s.rejected += o.rejected;
        s.nearby_voxels += o.nearby_voxels;
        s.nearby_occupied += o.nearby_occupied;
        s.latency.merge(&o.latency);
        for (robot, l) in &o.by_source {
            s.by_source.entry(*robot).or_default().merge(l);
        }
        let (j, oj) = (&mut s.judged, &o.judged);
        j.counts.instants += oj.counts.instants;
        j.counts.instants_without += oj.counts.instants_without;
        j.counts.held_occupied += oj.counts.held_occupied;
        j.counts.correct_now += oj.counts.correct_now;
        j.counts.correct_at_capture += oj.counts.correct_at_capture;
        j.counts.held_robot += oj.counts.held_robot;
        j.counts.robot_correct_now += oj.counts.robot_correct_now;
        j.age.merge(&oj.age);
    }

    /// When the held picture was captured (its newest sensor time, server clock), if one is.
    pub fn held_capture_ns(&self) -> Option<i64> {
        self.state().held.as_ref().map(|h| h.capture_ns)
    }

    /// Judges the held picture at instant `now_ns` (wall clock) with the robot at
    /// `position_m`: each occupied voxel within the radius against `occupied_now` (the ground
    /// truth at the instant) and `class_at_capture` (its class at `capture_ns`, the capture
    /// [`Downlink::held_capture_ns`] gave, None where unoccupied; a newer picture that came in
    /// between is judged at the next instant).
    pub fn judge(
        &self,
        now_ns: i64,
        position_m: [f64; 2],
        capture_ns: Option<i64>,
        occupied_now: impl Fn(&[f64; 3]) -> bool,
        class_at_capture: impl Fn(&[f64; 3]) -> Option<Class>,
    ) {
        let Some(capture_ns) = capture_ns else {
            self.state().judged.counts.instants_without += 1;
            return;
        };
        // copied out: the truth is evaluated outside the lock (the subscriber callback takes it)
        let near: Vec<[f64; 3]> = {
            let s = self.state();
            let Some(h) = s.held.as_ref().filter(|h| h.capture_ns == capture_ns) else { return };
            let (r2, [x, y]) = (s.radius_m * s.radius_m, position_m);
            h.occupied_m.iter().filter(|c| (c[0] - x).powi(2) + (c[1] - y).powi(2) <= r2).copied().collect()
        };
        let (mut now, mut then, mut robot, mut robot_now) = (0, 0, 0, 0);
        for c in &near {
            let (is_now, class) = (occupied_now(c), class_at_capture(c));
            now += u64::from(is_now);
            then += u64::from(class.is_some());
            if class == Some(Class::Robot) {
                robot += 1;
                robot_now += u64::from(is_now);
            }
        }
        let mut s = self.state();
        let j = &mut s.judged;
        j.counts.instants += 1;
        j.counts.held_occupied += near.len() as u64;
        j.counts.correct_now += now;
        j.counts.correct_at_capture += then;
        j.counts.held_robot += robot;
        j.counts.robot_correct_now += robot_now;
        j.age.record(now_ns, now_ns - capture_ns);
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
            neighbourhood: NeighbourhoodReport { age: s.judged.age.all_time(), ..s.judged.counts.clone() },
        }
    }
}

/// The simulated world's ground truth, to judge what the robot holds at its own present: a
/// voxel centre is occupied when the server's labeller (SPEC §5.4) would call a point there
/// an object — another robot's body where that robot is at the time asked.
pub struct GroundTruth<'a> {
    session: &'a Session,
    labeller: Labeller,
    robot_id: u32,
    epoch_unix_ns: i64,
}

impl<'a> GroundTruth<'a> {
    /// The truth of `session` for robot `robot_id`, whose session time 0 is `epoch_unix_ns`
    /// on the clock the server's sensor times use.
    pub fn new(session: &'a Session, robot_id: u32, epoch_unix_ns: i64) -> Self {
        let labeller = Labeller::new(session.spec().layout.clone(), session.spec().robot, LabellerConfig::default());
        GroundTruth { session, labeller, robot_id, epoch_unix_ns }
    }

    /// Every robot's body at `unix_ns` (wall clock, which the server's sensor times use).
    fn bodies_at(&self, unix_ns: i64) -> Vec<(u32, Isometry3<f64>)> {
        let t_s = (unix_ns - self.epoch_unix_ns) as f64 / 1e9;
        self.session.robot_ids().map(|r| (r, self.session.body_pose(r, t_s).isometry())).collect()
    }

    /// The class a point at voxel centre `c` would get (None: unoccupied).
    fn class(&self, c: &[f64; 3], bodies: &[(u32, Isometry3<f64>)]) -> Option<Class> {
        match self.labeller.label(&Point3::new(c[0], c[1], c[2]), self.robot_id, bodies) {
            PointLabel::Class(class) if class != Class::Unknown => Some(class),
            _ => None,
        }
    }

    /// Judges what `downlink` holds at the radar instant `t_s`.
    pub fn judge(&self, downlink: &Downlink, t_s: f64) {
        let now_ns = self.epoch_unix_ns + seconds_to_ns(t_s);
        let capture_ns = downlink.held_capture_ns();
        let here = self.session.body_pose(self.robot_id, t_s).position;
        let (now, then) = (self.bodies_at(now_ns), capture_ns.map(|c| self.bodies_at(c)).unwrap_or_default());
        downlink.judge(
            now_ns,
            [here.x, here.y],
            capture_ns,
            |c| self.class(c, &now).is_some(),
            |c| self.class(c, &then),
        );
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

    /// The held picture is judged where the robot is at the instant, against the truth then
    /// and at the capture; an older frame arriving late does not replace a newer one.
    #[test]
    fn the_held_picture_is_judged_at_the_robots_present() {
        let d = Downlink::new(1.0);
        let wall = |_: &[f64; 3]| Some(Class::Boundary);
        d.judge(10, [0.0, 0.0], d.held_capture_ns(), |_| true, wall);
        assert_eq!((d.report().neighbourhood.instants, d.report().neighbourhood.instants_without), (0, 1));
        let voxel = |ix, probability| OccupiedVoxel { ix, iy: 0, iz: 0, probability, ..Default::default() };
        let frame = |sensor_ns| OccupancyFrame {
            header: Some(cpml_proto::wire::header(0, 0, sensor_ns + 5)),
            voxel_size_m: 0.1,
            decision_threshold: 0.5,
            // centres at x = 0.05, 0.55 (below the threshold), 0.95 and 2.05 m
            voxels: vec![voxel(0, 0.9), voxel(5, 0.1), voxel(9, 0.8), voxel(20, 0.9)],
            latency: Some(LatencyBreakdown { sensor_timestamp_ns: sensor_ns, ..Default::default() }),
            ..Default::default()
        };
        d.receive(&prost::Message::encode_to_vec(&frame(1_000)), 2_000);
        d.receive(&prost::Message::encode_to_vec(&frame(500)), 2_500); // overtaken: ignored
        assert_eq!(d.held_capture_ns(), Some(1_000));
        // at x = 0: the voxels at 0.05 and 0.95 m are within 1 m; "now" only the first is
        // occupied (the second was another robot, gone since), at the capture both were
        let capture = d.held_capture_ns();
        let robot_beyond_half_a_metre = |c: &[f64; 3]| Some(if c[0] > 0.5 { Class::Robot } else { Class::Boundary });
        d.judge(31_000, [0.0, 0.0], capture, |c| c[0] < 0.5, robot_beyond_half_a_metre);
        // at x = 2: only the voxel at 2.05 m, still occupied
        d.judge(41_000, [2.0, 0.0], capture, |_| true, wall);
        // a capture that is no longer the held one is not judged
        d.judge(51_000, [2.0, 0.0], Some(7), |_| true, wall);
        let n = d.report().neighbourhood;
        assert_eq!((n.instants, n.held_occupied, n.correct_now, n.correct_at_capture), (2, 3, 2, 3));
        assert_eq!((n.precision_now(), n.precision_at_capture()), (Some(2.0 / 3.0), Some(1.0)));
        assert_eq!((n.held_robot, n.robot_correct_now, n.robot_precision_now()), (1, 0, Some(0.0)));
        assert_eq!((n.age.count, n.age.max_ns), (2, 40_000));
    }
}
