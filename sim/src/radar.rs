//! An IWR6843-class FMCW radar in a 2.5-D world.
//!
//! Per frame the model casts `rays_per_frame` rays in random directions inside the field of
//! view (each ray stands for one resolvable scatterer), finds the nearest surface along each
//! (walls, workstations, KLT stacks, other robots, floor, ceiling — with occlusion, since the
//! nearest hit wins), and turns it into a detection:
//!
//! - mean SNR from the radar equation: `snr_1m + 10·log10(RCS · cos²(incidence)) − 40·log10(R)`
//!   plus the antenna pattern;
//! - Swerling-1 detection, `Pd = Pfa^(1/(1+SNR))`; the reported SNR is the fluctuated one;
//! - measurement noise that shrinks with SNR: `σ_R = ΔR/√(2·SNR)`,
//!   `σ_θ = θ_3dB/(1.6·√(2·SNR))` in azimuth and elevation;
//! - Doppler from the relative motion of sensor and target, binned at the Doppler resolution.
//!
//! Artefacts, all labelled as such in the simulator-side truth: thermal false alarms (Poisson,
//! near the CFAR threshold), first-order multipath ghosts (mirror images across walls and the
//! long workstation faces, and range-extended copies behind objects), floor and ceiling clutter
//! (rays that hit them), side-lobe copies of strong returns, and short-range self-reflections.
//! The model never cleans up after itself: filtering is the server's job.

use std::f64::consts::PI;

use nalgebra::{Isometry3, Point2, Point3, Vector2, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Exp1, Poisson, StandardNormal};
use serde::{Deserialize, Serialize};

use cpml_proto::codec::RadarPoint;
use cpml_world::geometry::{mirror, Prism};
use cpml_world::{Layout, StaticObject};

/// Radar cross-sections per scatterer of each surface kind, m².
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RcsTable {
    /// Metal workstation faces.
    pub workstation_m2: f64,
    /// Arena walls.
    pub wall_m2: f64,
    /// Other robots.
    pub robot_m2: f64,
    /// Plastic KLT boxes.
    pub klt_m2: f64,
    /// Floor (diffuse backscatter at grazing angles).
    pub floor_m2: f64,
    /// Ceiling.
    pub ceiling_m2: f64,
}

impl Default for RcsTable {
    fn default() -> Self {
        RcsTable { workstation_m2: 1.0, wall_m2: 0.3, robot_m2: 0.5, klt_m2: 0.15, floor_m2: 1.5e-3, ceiling_m2: 0.05 }
    }
}

/// Radar parameters (SPEC §3). Angles are half-angles of the field of view.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RadarConfig {
    /// Frames per second [T: 30].
    pub frame_rate_hz: f64,
    /// Azimuth half field of view, degrees [T: 60].
    pub azimuth_fov_deg: f64,
    /// Elevation half field of view, degrees.
    pub elevation_fov_deg: f64,
    /// Farthest reported detection, metres.
    pub max_range_m: f64,
    /// Nearest reported detection, metres.
    pub min_range_m: f64,
    /// Range resolution, metres.
    pub range_resolution_m: f64,
    /// Azimuth 3 dB beam width (resolution), degrees.
    pub azimuth_resolution_deg: f64,
    /// Elevation 3 dB beam width, degrees (coarse on a 3 TX / 4 RX array).
    pub elevation_resolution_deg: f64,
    /// Doppler resolution, m/s.
    pub doppler_resolution_mps: f64,
    /// Scatterer rays cast per frame.
    pub rays_per_frame: u32,
    /// Mean SNR of a 1 m² target at 1 m on boresight, dB.
    pub snr_at_1m_db: f64,
    /// Effective false-alarm probability of the CFAR detector (sets the threshold).
    pub pfa: f64,
    /// Mean thermal false alarms per frame.
    pub false_alarms_per_frame: f64,
    /// Chance that a detection also shows as a mirror ghost (walls, workstation faces).
    pub mirror_ghost_probability: f64,
    /// Chance that a detection also shows as a range-extended multipath copy behind it.
    pub range_ghost_probability: f64,
    /// Extra loss of a multipath return, dB.
    pub multipath_loss_db: f64,
    /// Chance that a strong detection also shows in a side lobe.
    pub sidelobe_probability: f64,
    /// SNR a detection needs for side lobes to show, dB.
    pub sidelobe_min_snr_db: f64,
    /// Side-lobe level relative to the main lobe, dB.
    pub sidelobe_level_db: f64,
    /// Chance per frame of a short-range self-reflection.
    pub self_reflection_probability: f64,
    /// Reported noise level, dB.
    pub noise_floor_db: f64,
    /// Detection cap per frame (the chip's object limit).
    pub max_points: usize,
    /// Backscatter of vertical faces falls as cos^n of the incidence angle (flat walls and
    /// metal faces are specular: n = 4); floor and ceiling are diffuse (n = 2).
    pub incidence_exponent: f64,
    /// Radar cross-sections.
    pub rcs: RcsTable,
}

impl Default for RadarConfig {
    fn default() -> Self {
        RadarConfig {
            frame_rate_hz: 30.0,
            azimuth_fov_deg: 60.0,
            elevation_fov_deg: 20.0,
            max_range_m: 12.0,
            min_range_m: 0.05,
            range_resolution_m: 0.044,
            azimuth_resolution_deg: 15.0,
            elevation_resolution_deg: 30.0,
            doppler_resolution_mps: 0.13,
            rays_per_frame: 180,
            snr_at_1m_db: 50.0,
            pfa: 0.1,
            false_alarms_per_frame: 30.0,
            mirror_ghost_probability: 0.6,
            range_ghost_probability: 0.5,
            multipath_loss_db: 4.0,
            sidelobe_probability: 0.1,
            sidelobe_min_snr_db: 15.0,
            sidelobe_level_db: -13.0,
            self_reflection_probability: 0.3,
            noise_floor_db: 50.0,
            max_points: cpml_proto::MAX_POINTS,
            incidence_exponent: 4.0,
            rcs: RcsTable::default(),
        }
    }
}

/// A radar setting outside its valid range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("radar.{field} = {value}: {reason}")]
pub struct RadarConfigError {
    /// The field, e.g. `frame_rate_hz`.
    pub field: &'static str,
    /// Its value.
    pub value: f64,
    /// The valid range.
    pub reason: &'static str,
}

impl RadarConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), RadarConfigError> {
        let err = |field, value: f64, reason| Err(RadarConfigError { field, value, reason });
        let positive = [
            ("frame_rate_hz", self.frame_rate_hz),
            ("max_range_m", self.max_range_m),
            ("range_resolution_m", self.range_resolution_m),
            ("azimuth_resolution_deg", self.azimuth_resolution_deg),
            ("elevation_resolution_deg", self.elevation_resolution_deg),
            ("doppler_resolution_mps", self.doppler_resolution_mps),
            ("rcs.workstation_m2", self.rcs.workstation_m2),
            ("rcs.wall_m2", self.rcs.wall_m2),
            ("rcs.robot_m2", self.rcs.robot_m2),
            ("rcs.klt_m2", self.rcs.klt_m2),
            ("rcs.floor_m2", self.rcs.floor_m2),
            ("rcs.ceiling_m2", self.rcs.ceiling_m2),
            ("incidence_exponent", self.incidence_exponent),
        ];
        for (field, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return err(field, v, "must be a positive number");
            }
        }
        if self.frame_rate_hz > 1000.0 {
            return err("frame_rate_hz", self.frame_rate_hz, "must be at most 1000");
        }
        for (field, v, max) in
            [("azimuth_fov_deg", self.azimuth_fov_deg, 90.0), ("elevation_fov_deg", self.elevation_fov_deg, 45.0)]
        {
            if !(v > 0.0 && v <= max) {
                return err(field, v, "must be in (0, 90] (azimuth) or (0, 45] (elevation)");
            }
        }
        if !(self.min_range_m >= 0.0 && self.min_range_m < self.max_range_m) {
            return err("min_range_m", self.min_range_m, "must be in [0, max_range_m)");
        }
        for (field, v) in [
            ("pfa", self.pfa),
            ("mirror_ghost_probability", self.mirror_ghost_probability),
            ("range_ghost_probability", self.range_ghost_probability),
            ("sidelobe_probability", self.sidelobe_probability),
            ("self_reflection_probability", self.self_reflection_probability),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return err(field, v, "must be a probability in [0, 1]");
            }
        }
        if !(self.pfa > 0.0 && self.pfa < 1.0) {
            return err("pfa", self.pfa, "must be in (0, 1)");
        }
        if !(self.false_alarms_per_frame >= 0.0 && self.false_alarms_per_frame <= 500.0) {
            return err("false_alarms_per_frame", self.false_alarms_per_frame, "must be in [0, 500]");
        }
        for (field, v) in [
            ("snr_at_1m_db", self.snr_at_1m_db),
            ("multipath_loss_db", self.multipath_loss_db),
            ("sidelobe_min_snr_db", self.sidelobe_min_snr_db),
            ("sidelobe_level_db", self.sidelobe_level_db),
            ("noise_floor_db", self.noise_floor_db),
        ] {
            if !v.is_finite() {
                return err(field, v, "must be finite");
            }
        }
        if self.rays_per_frame > 20_000 {
            return err("rays_per_frame", f64::from(self.rays_per_frame), "must be at most 20000");
        }
        if self.max_points == 0 || self.max_points > cpml_proto::MAX_POINTS {
            return err("max_points", self.max_points as f64, "must be in 1..=500");
        }
        Ok(())
    }

    /// Time between frames, seconds.
    pub fn frame_period_s(&self) -> f64 {
        1.0 / self.frame_rate_hz
    }
}

/// What really produced a simulated point. Simulator-side truth: never sent on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum PointTruth {
    /// A wall, workstation or KLT stack.
    Static(StaticObjectId),
    /// Another robot, by id.
    Robot(u32),
    /// A multipath ghost (mirror image or range-extended copy).
    Ghost,
    /// A thermal false alarm.
    FalseAlarm,
    /// Floor or ceiling clutter.
    Clutter,
    /// A side-lobe copy of a strong return.
    SideLobe,
    /// A reflection off the sensing robot itself.
    SelfReflection,
}

/// Serialisable mirror of [`StaticObject`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum StaticObjectId {
    /// Wall 0..4 (west, east, south, north).
    Wall(u8),
    /// Workstation index.
    Workstation(u16),
    /// KLT stack index.
    Klt(u16),
}

impl From<StaticObject> for StaticObjectId {
    fn from(o: StaticObject) -> Self {
        match o {
            StaticObject::Wall(i) => StaticObjectId::Wall(i),
            StaticObject::Workstation(i) => StaticObjectId::Workstation(i),
            StaticObject::Klt(i) => StaticObjectId::Klt(i),
        }
    }
}

/// Coarse source kinds for reporting.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SourceKind {
    /// Workstation faces.
    Workstation,
    /// Other robots.
    Robot,
    /// Walls.
    Wall,
    /// KLT stacks.
    Klt,
    /// Multipath ghosts.
    Ghost,
    /// Thermal false alarms.
    FalseAlarm,
    /// Floor and ceiling.
    Clutter,
    /// Side lobes.
    SideLobe,
    /// Self-reflections.
    SelfReflection,
}

impl SourceKind {
    /// All kinds, real objects first.
    pub const ALL: [SourceKind; 9] = [
        SourceKind::Workstation,
        SourceKind::Robot,
        SourceKind::Wall,
        SourceKind::Klt,
        SourceKind::Ghost,
        SourceKind::FalseAlarm,
        SourceKind::Clutter,
        SourceKind::SideLobe,
        SourceKind::SelfReflection,
    ];

    /// Snake-case name.
    pub fn name(self) -> &'static str {
        match self {
            SourceKind::Workstation => "workstation",
            SourceKind::Robot => "robot",
            SourceKind::Wall => "wall",
            SourceKind::Klt => "klt",
            SourceKind::Ghost => "ghost",
            SourceKind::FalseAlarm => "false_alarm",
            SourceKind::Clutter => "clutter",
            SourceKind::SideLobe => "side_lobe",
            SourceKind::SelfReflection => "self_reflection",
        }
    }

    /// Whether points of this kind come from a real object (the labeller should call them occupied).
    pub fn is_real_object(self) -> bool {
        matches!(self, SourceKind::Workstation | SourceKind::Robot | SourceKind::Wall | SourceKind::Klt)
    }
}

impl PointTruth {
    /// The coarse kind.
    pub fn kind(self) -> SourceKind {
        match self {
            PointTruth::Static(StaticObjectId::Wall(_)) => SourceKind::Wall,
            PointTruth::Static(StaticObjectId::Workstation(_)) => SourceKind::Workstation,
            PointTruth::Static(StaticObjectId::Klt(_)) => SourceKind::Klt,
            PointTruth::Robot(_) => SourceKind::Robot,
            PointTruth::Ghost => SourceKind::Ghost,
            PointTruth::FalseAlarm => SourceKind::FalseAlarm,
            PointTruth::Clutter => SourceKind::Clutter,
            PointTruth::SideLobe => SourceKind::SideLobe,
            PointTruth::SelfReflection => SourceKind::SelfReflection,
        }
    }
}

/// Another robot as an obstacle and a moving target.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MovingObstacle {
    /// Robot id.
    pub robot_id: u32,
    /// Its body box.
    pub prism: Prism,
    /// Its velocity, m/s, global frame.
    pub velocity: Vector2<f64>,
}

/// Where the sensor is and how it moves at capture time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorState {
    /// Sensor → global transform.
    pub pose: Isometry3<f64>,
    /// Boresight heading in the global frame, radians.
    pub yaw_rad: f64,
    /// Sensor velocity, m/s, global frame.
    pub velocity: Vector3<f64>,
}

#[derive(Debug, Clone, Copy)]
enum Surface {
    Static(StaticObject),
    Robot(usize),
    Floor,
    Ceiling,
}

/// A detection before measurement noise: its true scatterer and why it exists.
struct Return {
    range_m: f64,
    az: f64,
    el: f64,
    snr_db: f64,
    radial_mps: f64,
    truth: PointTruth,
}

/// One frame's points and their truth, index-aligned.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Detections {
    /// Points in the sensor frame.
    pub points: Vec<RadarPoint>,
    /// What produced each point.
    pub truth: Vec<PointTruth>,
}

/// Simulates one frame. Pure: the result depends only on the arguments (and `rng`'s state).
pub fn simulate(
    cfg: &RadarConfig,
    layout: &Layout,
    sensor: &SensorState,
    others: &[MovingObstacle],
    rng: &mut ChaCha8Rng,
) -> Detections {
    let scene = Scene { cfg, layout, sensor, others, threshold: -cfg.pfa.ln() };
    let mut returns: Vec<Return> = Vec::with_capacity(cfg.rays_per_frame as usize + 32);
    let az_max = cfg.azimuth_fov_deg.to_radians();
    let el_max = cfg.elevation_fov_deg.to_radians();
    for _ in 0..cfg.rays_per_frame {
        let az = rng.random_range(-az_max..=az_max);
        let el = rng.random_range(-el_max..=el_max);
        if let Some(ret) = scene.cast(az, el, rng) {
            let real = !matches!(ret.truth, PointTruth::Clutter);
            if real {
                scene.multipath(&ret, rng, &mut returns);
            }
            scene.side_lobe(&ret, rng, &mut returns);
            returns.push(ret);
        }
    }
    scene.false_alarms(rng, &mut returns);
    scene.self_reflection(rng, &mut returns);

    if returns.len() > cfg.max_points {
        // the chip keeps its strongest objects
        returns.sort_by(|a, b| b.snr_db.total_cmp(&a.snr_db));
        returns.truncate(cfg.max_points);
    }
    let mut measured: Vec<(f64, RadarPoint, PointTruth)> = returns.iter().map(|r| scene.measure(r, rng)).collect();
    // the sensor reports objects in range order
    measured.sort_by(|a, b| a.0.total_cmp(&b.0));
    Detections { points: measured.iter().map(|m| m.1).collect(), truth: measured.iter().map(|m| m.2).collect() }
}

struct Scene<'a> {
    cfg: &'a RadarConfig,
    layout: &'a Layout,
    sensor: &'a SensorState,
    others: &'a [MovingObstacle],
    /// CFAR threshold in noise-power units: Pfa = exp(−threshold).
    threshold: f64,
}

fn to_db(x: f64) -> f64 {
    10.0 * x.log10()
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    StandardNormal.sample(rng)
}

impl Scene<'_> {
    fn origin(&self) -> Point3<f64> {
        Point3::from(self.sensor.pose.translation.vector)
    }

    /// Global direction of a sensor-frame (az, el) ray.
    fn direction(&self, az: f64, el: f64) -> Vector3<f64> {
        let (se, ce) = el.sin_cos();
        let (sa, ca) = (self.sensor.yaw_rad + az).sin_cos();
        Vector3::new(ce * ca, ce * sa, se)
    }

    /// Nearest surface along the ray, with the range and the cosine of the incidence angle.
    fn nearest(&self, az: f64, el: f64) -> Option<(f64, f64, Surface)> {
        let o = self.origin();
        let d = self.direction(az, el);
        let h = o.z;
        let ce = el.cos();
        let o2 = Point2::new(o.x, o.y);
        let d2 = Vector2::new(d.x, d.y) / ce;
        let mut best: Option<(f64, f64, Surface)> = None;
        let mut offer = |r: f64, cos_inc: f64, s: Surface| {
            if best.is_none_or(|(b, _, _)| r < b) {
                best = Some((r, cos_inc, s));
            }
        };
        if d.z < 0.0 {
            offer(-h / d.z, -d.z, Surface::Floor);
        } else if d.z > 0.0 {
            offer((self.layout.arena.ceiling_height_m - h) / d.z, d.z, Surface::Ceiling);
        }
        let mut prism_hit = |p: &Prism, s: Surface| {
            if let Some(hit) = p.ray_hit(o2, d2) {
                let r = hit.range_m / ce;
                let z = h + r * d.z;
                if (0.0..=p.height_m).contains(&z) {
                    offer(r, (ce * d2.dot(&hit.normal)).abs(), s);
                }
            }
        };
        for (id, prism) in self.layout.obstacles() {
            prism_hit(prism, Surface::Static(id));
        }
        for (i, other) in self.others.iter().enumerate() {
            prism_hit(&other.prism, Surface::Robot(i));
        }
        if let Some((wall, hit)) = self.layout.arena.ray_exit(o2, d2) {
            let r = hit.range_m / ce;
            let z = h + r * d.z;
            if (0.0..=self.layout.arena.wall_height_m).contains(&z) {
                offer(r, (ce * d2.dot(&hit.normal)).abs(), Surface::Static(StaticObject::Wall(wall)));
            }
        }
        best
    }

    /// Antenna gain relative to boresight, dB.
    fn pattern_db(&self, az: f64, el: f64) -> f64 {
        let a = az / self.cfg.azimuth_fov_deg.to_radians();
        let e = el / self.cfg.elevation_fov_deg.to_radians();
        -6.0 * a * a - 3.0 * e * e
    }

    /// Swerling-1: detected with Pd = Pfa^(1/(1+snr)); the reported SNR is the fluctuated one.
    fn detect(&self, mean_snr_db: f64, rng: &mut ChaCha8Rng) -> Option<f64> {
        let snr = 10f64.powf(mean_snr_db / 10.0);
        let pd = (-self.threshold / (1.0 + snr)).exp();
        if rng.random::<f64>() >= pd {
            return None;
        }
        // given a detection, the power exceeds the threshold by an exponential excess
        let e: f64 = Exp1.sample(rng);
        Some(to_db(self.threshold + (1.0 + snr) * e))
    }

    fn cast(&self, az: f64, el: f64, rng: &mut ChaCha8Rng) -> Option<Return> {
        let (range_m, cos_inc, surface) = self.nearest(az, el)?;
        if range_m < self.cfg.min_range_m || range_m > self.cfg.max_range_m {
            return None;
        }
        let rcs = &self.cfg.rcs;
        let (sigma, truth, target_velocity) = match surface {
            Surface::Static(s @ StaticObject::Wall(_)) => (rcs.wall_m2, PointTruth::Static(s.into()), Vector3::zeros()),
            Surface::Static(s @ StaticObject::Workstation(_)) => {
                (rcs.workstation_m2, PointTruth::Static(s.into()), Vector3::zeros())
            }
            Surface::Static(s @ StaticObject::Klt(_)) => (rcs.klt_m2, PointTruth::Static(s.into()), Vector3::zeros()),
            Surface::Robot(i) => {
                let o = &self.others[i];
                (rcs.robot_m2, PointTruth::Robot(o.robot_id), Vector3::new(o.velocity.x, o.velocity.y, 0.0))
            }
            Surface::Floor => (rcs.floor_m2, PointTruth::Clutter, Vector3::zeros()),
            Surface::Ceiling => (rcs.ceiling_m2, PointTruth::Clutter, Vector3::zeros()),
        };
        // vertical faces are specular; floor and ceiling scatter diffusely (cos²)
        let exponent = match surface {
            Surface::Floor | Surface::Ceiling => 2.0,
            _ => self.cfg.incidence_exponent,
        };
        let gain = cos_inc.powf(exponent).max(1e-3);
        let mean_snr_db =
            self.cfg.snr_at_1m_db + to_db(sigma * gain) - 40.0 * range_m.log10() + self.pattern_db(az, el);
        let snr_db = self.detect(mean_snr_db, rng)?;
        let u = self.direction(az, el);
        let radial_mps = (target_velocity - self.sensor.velocity).dot(&u);
        Some(Return { range_m, az, el, snr_db, radial_mps, truth })
    }

    fn within_fov(&self, az: f64, el: f64) -> bool {
        az.abs() <= self.cfg.azimuth_fov_deg.to_radians() && el.abs() <= self.cfg.elevation_fov_deg.to_radians()
    }

    /// Mirror ghosts across a wall or a long workstation face, and range-extended copies.
    fn multipath(&self, real: &Return, rng: &mut ChaCha8Rng, out: &mut Vec<Return>) {
        if rng.random::<f64>() < self.cfg.range_ghost_probability {
            let extra = rng.random_range(0.8..3.0);
            let range_m = real.range_m + extra;
            let loss = self.cfg.multipath_loss_db + 40.0 * (range_m / real.range_m).log10();
            if range_m <= self.cfg.max_range_m {
                if let Some(snr_db) = self.detect(real.snr_db - loss, rng) {
                    out.push(Return { range_m, snr_db, truth: PointTruth::Ghost, ..*real });
                }
            }
        }
        if rng.random::<f64>() >= self.cfg.mirror_ghost_probability {
            return;
        }
        let o = self.origin();
        let d = self.direction(real.az, real.el);
        let p = o + d * real.range_m;
        // reflectors: the four walls and the two long faces of every workstation
        let walls = self.layout.arena.walls().map(|(_, a, n)| (a, n, None));
        let faces = self.layout.workstations.iter().flat_map(|w| {
            let f = w.faces();
            [(f[2].0, f[2].2, Some((f[2].0, f[2].1, w.height_m))), (f[3].0, f[3].2, Some((f[3].0, f[3].1, w.height_m)))]
        });
        let count = 4 + 2 * self.layout.workstations.len();
        let pick = rng.random_range(0..count);
        let Some((a, n, face)) = walls.into_iter().chain(faces).nth(pick) else {
            return;
        };
        let o2 = Point2::new(o.x, o.y);
        let p2 = Point2::new(p.x, p.y);
        // both the sensor and the scatterer must be in front of the reflector
        if (o2 - a).dot(&n) <= 0.0 || (p2 - a).dot(&n) <= 0.0 {
            return;
        }
        let g2 = mirror(p2, a, n);
        let ghost = Point3::new(g2.x, g2.y, p.z);
        if let Some((fa, fb, height)) = face {
            // the specular point must lie on the face, below its top
            let (so, sg) = ((o2 - a).dot(&n), (g2 - a).dot(&n));
            let t = so / (so - sg);
            let q = o2 + (g2 - o2) * t;
            let along = (q - fa).dot(&(fb - fa)) / (fb - fa).norm_squared();
            let zq = o.z + (ghost.z - o.z) * t;
            if !(0.0..=1.0).contains(&along) || zq > height || zq < 0.0 {
                return;
            }
        }
        let local = self.sensor.pose.inverse_transform_point(&ghost);
        let range_m = local.coords.norm();
        let az = local.y.atan2(local.x);
        let el = (local.z / range_m).asin();
        if !self.within_fov(az, el) || range_m > self.cfg.max_range_m {
            return;
        }
        let loss = self.cfg.multipath_loss_db + 40.0 * (range_m / real.range_m).log10();
        if let Some(snr_db) = self.detect(real.snr_db - loss, rng) {
            out.push(Return { range_m, az, el, snr_db, radial_mps: real.radial_mps, truth: PointTruth::Ghost });
        }
    }

    fn side_lobe(&self, ret: &Return, rng: &mut ChaCha8Rng, out: &mut Vec<Return>) {
        if ret.snr_db < self.cfg.sidelobe_min_snr_db || rng.random::<f64>() >= self.cfg.sidelobe_probability {
            return;
        }
        let offset = rng.random_range(1.5..3.0) * self.cfg.azimuth_resolution_deg.to_radians();
        let az = if rng.random::<bool>() { ret.az + offset } else { ret.az - offset };
        // a side lobe beyond the field of view still shows at the edge of the angle spectrum
        let az_max = self.cfg.azimuth_fov_deg.to_radians() * 1.1;
        if az.abs() > az_max {
            return;
        }
        if let Some(snr_db) = self.detect(ret.snr_db + self.cfg.sidelobe_level_db + 2.0 * normal(rng), rng) {
            out.push(Return { az, snr_db, truth: PointTruth::SideLobe, ..*ret });
        }
    }

    fn false_alarms(&self, rng: &mut ChaCha8Rng, out: &mut Vec<Return>) {
        if self.cfg.false_alarms_per_frame <= 0.0 {
            return;
        }
        let Ok(poisson) = Poisson::new(self.cfg.false_alarms_per_frame) else {
            return;
        };
        let n = poisson.sample(rng) as usize;
        let az_max = self.cfg.azimuth_fov_deg.to_radians();
        let el_max = self.cfg.elevation_fov_deg.to_radians();
        for _ in 0..n {
            let e: f64 = Exp1.sample(rng);
            out.push(Return {
                range_m: rng.random_range(self.cfg.min_range_m.max(0.3)..self.cfg.max_range_m),
                az: rng.random_range(-az_max..=az_max),
                el: rng.random_range(-el_max..=el_max),
                // noise alone crossing the threshold: power = threshold + Exp(1)
                snr_db: to_db(self.threshold + e),
                radial_mps: rng.random_range(-2.0..2.0),
                truth: PointTruth::FalseAlarm,
            });
        }
    }

    fn self_reflection(&self, rng: &mut ChaCha8Rng, out: &mut Vec<Return>) {
        if rng.random::<f64>() >= self.cfg.self_reflection_probability {
            return;
        }
        out.push(Return {
            range_m: rng.random_range(self.cfg.min_range_m..0.25f64.max(self.cfg.min_range_m + 0.01)),
            az: rng.random_range(-0.5..0.5),
            el: rng.random_range(-0.3..0.0),
            snr_db: 20.0 + 5.0 * normal(rng),
            radial_mps: 0.0,
            truth: PointTruth::SelfReflection,
        });
    }

    /// Applies SNR-dependent measurement noise and Doppler binning; returns (range, point, truth).
    fn measure(&self, r: &Return, rng: &mut ChaCha8Rng) -> (f64, RadarPoint, PointTruth) {
        let cfg = self.cfg;
        let snr = 10f64.powf(r.snr_db / 10.0).max(1.0);
        let root = (2.0 * snr).sqrt();
        let range = (r.range_m + normal(rng) * cfg.range_resolution_m / root).max(0.0);
        let az = r.az + normal(rng) * cfg.azimuth_resolution_deg.to_radians() / (1.6 * root);
        let el =
            (r.el + normal(rng) * cfg.elevation_resolution_deg.to_radians() / (1.6 * root)).clamp(-PI / 2.0, PI / 2.0);
        let doppler = r.radial_mps + normal(rng) * cfg.doppler_resolution_mps / root;
        let doppler = (doppler / cfg.doppler_resolution_mps).round() * cfg.doppler_resolution_mps;
        let (se, ce) = el.sin_cos();
        let (sa, ca) = az.sin_cos();
        let point = RadarPoint {
            x_m: (range * ce * ca) as f32,
            y_m: (range * ce * sa) as f32,
            z_m: (range * se) as f32,
            doppler_mps: doppler as f32,
            snr_db: r.snr_db as f32,
            noise_db: (cfg.noise_floor_db + normal(rng)) as f32,
        };
        (range, point, r.truth)
    }
}
