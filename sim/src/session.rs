//! A simulated session: a layout, a scenario, robots on their trajectories, and every radar
//! frame and pose sample as a pure function of (robot, index).

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector2, Vector3};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use cpml_world::geometry::Prism;
use cpml_world::planner::PlanError;
use cpml_world::{scenario, BodyPose, Layout, RobotSpec, Scenario, Trajectory};

use crate::pose::{PoseConfig, PoseSourceKind, Wander};
use crate::radar::{self, Detections, MovingObstacle, PointTruth, RadarConfig, RadarConfigError, SensorState};
use crate::rng::{rng_for, Stream};

/// Why a session could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// Trajectory planning failed.
    #[error(transparent)]
    Plan(#[from] PlanError),
    /// A radar setting is out of range.
    #[error(transparent)]
    Radar(#[from] RadarConfigError),
    /// A pose setting is out of range.
    #[error(transparent)]
    Pose(#[from] crate::pose::PoseConfigError),
    /// No robots, or too many.
    #[error("robots = {0}: must be in 1..=64")]
    Robots(usize),
}

/// What defines a session: the same spec gives the same session, bit for bit.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionSpec {
    /// The layout.
    pub layout: Layout,
    /// The motion scenario.
    pub scenario: Scenario,
    /// Master seed.
    pub seed: u64,
    /// Number of robots (ids 1..=robots).
    pub robots: usize,
    /// Robot geometry (shared by all robots).
    pub robot: RobotSpec,
    /// Radar model.
    pub radar: RadarConfig,
    /// Pose stream.
    pub pose: PoseConfig,
}

impl SessionSpec {
    /// Two robots with default geometry, radar and pose settings.
    pub fn new(layout: Layout, scenario: Scenario, seed: u64) -> Self {
        SessionSpec {
            layout,
            scenario,
            seed,
            robots: 2,
            robot: RobotSpec::default(),
            radar: RadarConfig::default(),
            pose: PoseConfig::default(),
        }
    }
}

/// One radar frame as simulated, with its truth.
#[derive(Debug, Clone, PartialEq)]
pub struct SimulatedFrame {
    /// Robot id (1-based).
    pub robot_id: u32,
    /// Frame index since session time 0.
    pub index: u64,
    /// True capture time, seconds of session time.
    pub time_s: f64,
    /// Sensor → global transform at capture (true, noise-free).
    pub sensor_pose: Isometry3<f64>,
    /// Points (sensor frame) and their truth.
    pub detections: Detections,
}

/// One pose sample as the robot would report it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseSample {
    /// Robot id.
    pub robot_id: u32,
    /// Sample index since session time 0.
    pub index: u64,
    /// True sample time, seconds of session time.
    pub time_s: f64,
    /// Measured body position (with noise).
    pub position: Point3<f64>,
    /// Measured body orientation (with noise).
    pub orientation: UnitQuaternion<f64>,
    /// Which source produced it.
    pub source: PoseSourceKind,
}

/// A set-up session. Cheap to query from many threads (`&self` everywhere).
#[derive(Debug, Clone)]
pub struct Session {
    spec: SessionSpec,
    trajectories: Vec<Trajectory>,
    /// Per-robot radar frame phase within one frame period, seconds.
    radar_phase_s: Vec<f64>,
    /// Per-robot odometry wander in x, y, yaw.
    odometry: Vec<[Wander; 3]>,
}

/// Step for velocity by central differences, seconds.
const VELOCITY_DT_S: f64 = 0.005;

impl Session {
    /// Validates the spec and plans the trajectories.
    pub fn new(spec: SessionSpec) -> Result<Self, SimError> {
        if spec.robots == 0 || spec.robots > 64 {
            return Err(SimError::Robots(spec.robots));
        }
        spec.radar.validate()?;
        spec.pose.validate().map_err(SimError::Pose)?;
        let trajectories = scenario::plan(&spec.layout, spec.scenario, spec.robots, spec.seed, &spec.robot)?;
        let ids = 1..=spec.robots as u32;
        let period = spec.radar.frame_period_s();
        let radar_phase_s =
            ids.clone().map(|id| rng_for(spec.seed, id, Stream::Phase, 0).random_range(0.0..period)).collect();
        let odometry = ids
            .map(|id| {
                let mut rng = rng_for(spec.seed, id, Stream::Odometry, 0);
                [Wander::new(&mut rng), Wander::new(&mut rng), Wander::new(&mut rng)]
            })
            .collect();
        Ok(Session { spec, trajectories, radar_phase_s, odometry })
    }

    /// The spec this session was made from.
    pub fn spec(&self) -> &SessionSpec {
        &self.spec
    }

    /// Robot ids, 1..=robots.
    pub fn robot_ids(&self) -> impl Iterator<Item = u32> + Clone {
        1..=self.spec.robots as u32
    }

    /// A robot's planned trajectory.
    pub fn trajectory(&self, robot_id: u32) -> &Trajectory {
        &self.trajectories[self.slot(robot_id)]
    }

    fn slot(&self, robot_id: u32) -> usize {
        assert!(
            (1..=self.spec.robots as u32).contains(&robot_id),
            "robot id {robot_id} is not in this session (1..={})",
            self.spec.robots
        );
        robot_id as usize - 1
    }

    /// True body pose at session time `t_s`.
    pub fn body_pose(&self, robot_id: u32, t_s: f64) -> BodyPose {
        self.trajectory(robot_id).pose_at(t_s)
    }

    /// True body velocity, m/s.
    pub fn body_velocity(&self, robot_id: u32, t_s: f64) -> Vector2<f64> {
        let t = self.trajectory(robot_id);
        (t.pose_at(t_s + VELOCITY_DT_S).position - t.pose_at(t_s - VELOCITY_DT_S).position) / (2.0 * VELOCITY_DT_S)
    }

    /// True sensor → global transform at `t_s`.
    pub fn sensor_pose(&self, robot_id: u32, t_s: f64) -> Isometry3<f64> {
        self.body_pose(robot_id, t_s).isometry() * self.spec.robot.radar_mount.isometry()
    }

    /// Capture time of radar frame `index`.
    pub fn frame_time_s(&self, robot_id: u32, index: u64) -> f64 {
        self.radar_phase_s[self.slot(robot_id)] + index as f64 * self.spec.radar.frame_period_s()
    }

    /// Index of the first radar frame captured at or after `t_s` (0 for t ≤ 0).
    pub fn first_frame_at_or_after(&self, robot_id: u32, t_s: f64) -> u64 {
        let k = ((t_s - self.radar_phase_s[self.slot(robot_id)]) * self.spec.radar.frame_rate_hz).ceil();
        if k > 0.0 {
            k as u64
        } else {
            0
        }
    }

    /// Time of pose sample `index`.
    pub fn pose_time_s(&self, index: u64) -> f64 {
        index as f64 / self.spec.pose.rate_hz
    }

    /// Index of the first pose sample at or after `t_s`.
    pub fn first_pose_at_or_after(&self, t_s: f64) -> u64 {
        let k = (t_s * self.spec.pose.rate_hz).ceil();
        if k > 0.0 {
            k as u64
        } else {
            0
        }
    }

    /// Simulates radar frame `index` of `robot_id`.
    pub fn radar_frame(&self, robot_id: u32, index: u64) -> SimulatedFrame {
        self.radar_frame_at(robot_id, index, self.frame_time_s(robot_id, index))
    }

    /// Simulates radar frame `index` of `robot_id` captured at `time_s` instead of its own
    /// instant (a radar triggered on another schedule; the randomness is still the index's).
    pub fn radar_frame_at(&self, robot_id: u32, index: u64, time_s: f64) -> SimulatedFrame {
        let sensor_pose = self.sensor_pose(robot_id, time_s);
        let ahead = self.sensor_pose(robot_id, time_s + VELOCITY_DT_S).translation.vector;
        let behind = self.sensor_pose(robot_id, time_s - VELOCITY_DT_S).translation.vector;
        let velocity: Vector3<f64> = (ahead - behind) / (2.0 * VELOCITY_DT_S);
        let (_, _, yaw_rad) = sensor_pose.rotation.euler_angles();
        let sensor = SensorState { pose: sensor_pose, yaw_rad, velocity };
        let spec = &self.spec.robot;
        let others: Vec<MovingObstacle> = self
            .robot_ids()
            .filter(|&id| id != robot_id)
            .map(|id| {
                let p = self.body_pose(id, time_s);
                MovingObstacle {
                    robot_id: id,
                    prism: Prism::new(p.position, spec.length_m, spec.width_m, p.yaw_rad, spec.height_m),
                    velocity: self.body_velocity(id, time_s),
                }
            })
            .collect();
        let mut rng = rng_for(self.spec.seed, robot_id, Stream::Radar, index);
        let detections = radar::simulate(&self.spec.radar, &self.spec.layout, &sensor, &others, &mut rng);
        SimulatedFrame { robot_id, index, time_s, sensor_pose, detections }
    }

    /// Pose sample `index` of `robot_id`, with the configured noise.
    pub fn pose_sample(&self, robot_id: u32, index: u64) -> PoseSample {
        let cfg = &self.spec.pose;
        let time_s = self.pose_time_s(index);
        let truth = self.body_pose(robot_id, time_s);
        let mut rng = rng_for(self.spec.seed, robot_id, Stream::Pose, index);
        let mut n = || -> f64 { StandardNormal.sample(&mut rng) };
        let (mut dx, mut dy, mut dyaw) = (n() * cfg.sigma_m, n() * cfg.sigma_m, n() * cfg.sigma_yaw_deg.to_radians());
        let dz = n() * cfg.sigma_m;
        if cfg.source == PoseSourceKind::Odometry {
            let w = &self.odometry[self.slot(robot_id)];
            dx += cfg.drift_m * w[0].at(time_s);
            dy += cfg.drift_m * w[1].at(time_s);
            dyaw += cfg.drift_yaw_deg.to_radians() * w[2].at(time_s);
        }
        let iso = Isometry3::from_parts(
            Translation3::new(truth.position.x + dx, truth.position.y + dy, dz),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), truth.yaw_rad + dyaw),
        );
        PoseSample {
            robot_id,
            index,
            time_s,
            position: Point3::from(iso.translation.vector),
            orientation: iso.rotation,
            source: cfg.source,
        }
    }

    /// The robot's outputs in time order between `from_s` (inclusive) and `to_s` (exclusive).
    pub fn timeline(&self, robot_id: u32, from_s: f64, to_s: f64) -> Timeline<'_> {
        Timeline {
            session: self,
            robot_id,
            next_radar: self.first_frame_at_or_after(robot_id, from_s),
            next_pose: self.first_pose_at_or_after(from_s),
            to_s,
            radar_shift_s: 0.0,
        }
    }

    /// How many points of each truth a frame holds; convenience for reports and tests.
    pub fn truth_counts(frame: &SimulatedFrame) -> std::collections::BTreeMap<crate::radar::SourceKind, usize> {
        let mut m = std::collections::BTreeMap::new();
        for t in &frame.detections.truth {
            *m.entry(PointTruth::kind(*t)).or_insert(0) += 1;
        }
        m
    }
}

/// What a robot emits next.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Event {
    /// Radar frame with this index is captured.
    Radar(u64),
    /// Pose sample with this index is taken.
    Pose(u64),
}

/// A robot's radar and pose events in time order (ties: pose first, so a server that sees
/// both has the pose it needs). Generates nothing itself: ask the session for the content.
#[derive(Debug, Clone)]
pub struct Timeline<'a> {
    session: &'a Session,
    robot_id: u32,
    next_radar: u64,
    next_pose: u64,
    to_s: f64,
    /// Added to every radar frame's own instant (a radar triggered on another schedule).
    radar_shift_s: f64,
}

impl Timeline<'_> {
    /// Session time of the next event, if any before the end.
    pub fn poll_timeout(&self) -> Option<f64> {
        self.peek().map(|(t, _)| t)
    }

    /// Session time of the next radar frame (shifted), whether or not it is the next event.
    pub fn next_radar_s(&self) -> f64 {
        self.session.frame_time_s(self.robot_id, self.next_radar) + self.radar_shift_s
    }

    /// Moves this and every later radar frame by `by_s` (cumulative).
    pub fn shift_radar(&mut self, by_s: f64) {
        self.radar_shift_s += by_s;
    }

    fn peek(&self) -> Option<(f64, Event)> {
        let tr = self.next_radar_s();
        let tp = self.session.pose_time_s(self.next_pose);
        let (t, e) = if tp <= tr { (tp, Event::Pose(self.next_pose)) } else { (tr, Event::Radar(self.next_radar)) };
        (t < self.to_s).then_some((t, e))
    }
}

impl Iterator for Timeline<'_> {
    type Item = (f64, Event);
    fn next(&mut self) -> Option<Self::Item> {
        let (t, e) = self.peek()?;
        match e {
            Event::Radar(_) => self.next_radar += 1,
            Event::Pose(_) => self.next_pose += 1,
        }
        Some((t, e))
    }
}
