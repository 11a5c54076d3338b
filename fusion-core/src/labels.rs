//! Geometric ground-truth labelling (SPEC §5.4), for training and online evaluation only.

use nalgebra::{Isometry3, Point2, Point3};
use serde::{Deserialize, Serialize};

use cpml_world::geometry::Prism;
use cpml_world::{Layout, RobotSpec};

/// Point and voxel classes. Binary occupancy is `class != Unknown`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[repr(u8)]
pub enum Class {
    /// Unknown / unoccupied (every artefact).
    Unknown = 0,
    /// Near a workstation.
    Workstation = 1,
    /// Near another robot.
    Robot = 2,
    /// Near the arena boundary.
    Boundary = 3,
    /// Near a KLT stack.
    Klt = 4,
}

impl Class {
    /// All classes by id.
    pub const ALL: [Class; 5] = [Class::Unknown, Class::Workstation, Class::Robot, Class::Boundary, Class::Klt];

    /// Snake-case name.
    pub fn name(self) -> &'static str {
        match self {
            Class::Unknown => "unknown",
            Class::Workstation => "workstation",
            Class::Robot => "robot",
            Class::Boundary => "boundary",
            Class::Klt => "klt",
        }
    }
}

/// Labeller margins. Defaults are the thesis's [T 4.1.5], except where noted.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LabellerConfig {
    /// Distance to a workstation footprint, m [T: 0.20].
    pub workstation_margin_m: f64,
    /// Distance to another robot's footprint, m [T: 0.12].
    pub robot_margin_m: f64,
    /// Distance to the sensing robot's own footprint that makes a self-detection, m.
    pub self_margin_m: f64,
    /// Distance to a boundary edge, m [T: 0.25].
    pub edge_margin_m: f64,
    /// Distance to a boundary corner, m [T: 0.35].
    pub corner_margin_m: f64,
    /// Distance to a KLT stack footprint, m (not given by the thesis; ours).
    pub klt_margin_m: f64,
    /// How far above an object's top a point may be and still belong to it, m (ours: the
    /// thesis labels in 2-D, which calls ghosts above a workstation "workstation").
    pub height_margin_m: f64,
    /// The boundary rectangle (x_min, x_max, y_min, y_max); `None` = the layout's walls. The
    /// thesis used x ∈ [−9.1, 10.2], y ∈ [−4.42, 5.5] for its hall.
    pub boundary: Option<[f64; 4]>,
}

impl Default for LabellerConfig {
    fn default() -> Self {
        LabellerConfig {
            workstation_margin_m: 0.20,
            robot_margin_m: 0.12,
            self_margin_m: 0.12,
            edge_margin_m: 0.25,
            corner_margin_m: 0.35,
            klt_margin_m: 0.20,
            height_margin_m: 0.20,
            boundary: None,
        }
    }
}

/// The result of labelling one point.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PointLabel {
    /// A class.
    Class(Class),
    /// On the sensing robot itself: remove.
    SelfDetection,
}

/// The labeller of one layout.
#[derive(Debug, Clone)]
pub struct Labeller {
    layout: Layout,
    robot: RobotSpec,
    config: LabellerConfig,
    boundary: [f64; 4],
}

impl Labeller {
    /// A labeller for `layout` and robots of shape `robot`.
    pub fn new(layout: Layout, robot: RobotSpec, config: LabellerConfig) -> Self {
        let a = &layout.arena;
        let boundary = config.boundary.unwrap_or([a.x_min_m, a.x_max_m, a.y_min_m, a.y_max_m]);
        Labeller { layout, robot, config, boundary }
    }

    fn robot_prism(&self, body: &Isometry3<f64>) -> Prism {
        let (_, _, yaw) = body.rotation.euler_angles();
        let c = body.translation.vector;
        Prism::new(Point2::new(c.x, c.y), self.robot.length_m, self.robot.width_m, yaw, self.robot.height_m)
    }

    fn near(&self, prism: &Prism, p: &Point3<f64>, margin: f64) -> bool {
        p.z <= prism.height_m + self.config.height_margin_m && prism.distance(p.xy()) <= margin
    }

    fn near_boundary(&self, p: Point2<f64>) -> bool {
        let [x0, x1, y0, y1] = self.boundary;
        let dx = (p.x - x0).abs().min((p.x - x1).abs());
        let dy = (p.y - y0).abs().min((p.y - y1).abs());
        let within_y = p.y >= y0 - self.config.edge_margin_m && p.y <= y1 + self.config.edge_margin_m;
        let within_x = p.x >= x0 - self.config.edge_margin_m && p.x <= x1 + self.config.edge_margin_m;
        (dx <= self.config.edge_margin_m && within_y)
            || (dy <= self.config.edge_margin_m && within_x)
            || dx.hypot(dy) <= self.config.corner_margin_m
    }

    /// Labels global point `p` measured by `sensing_robot`; `bodies` are every robot's body
    /// poses at the frame's time (the sensing robot's included). First match wins:
    /// self-detection, workstation, robot, boundary, KLT.
    pub fn label(&self, p: &Point3<f64>, sensing_robot: u32, bodies: &[(u32, Isometry3<f64>)]) -> PointLabel {
        for (id, body) in bodies {
            if *id == sensing_robot && self.near(&self.robot_prism(body), p, self.config.self_margin_m) {
                return PointLabel::SelfDetection;
            }
        }
        if self.layout.workstations.iter().any(|w| self.near(w, p, self.config.workstation_margin_m)) {
            return PointLabel::Class(Class::Workstation);
        }
        for (id, body) in bodies {
            if *id != sensing_robot && self.near(&self.robot_prism(body), p, self.config.robot_margin_m) {
                return PointLabel::Class(Class::Robot);
            }
        }
        if self.near_boundary(p.xy()) {
            return PointLabel::Class(Class::Boundary);
        }
        if self.layout.klt_stacks.iter().any(|k| self.near(k, p, self.config.klt_margin_m)) {
            return PointLabel::Class(Class::Klt);
        }
        PointLabel::Class(Class::Unknown)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    fn labeller() -> Labeller {
        let layout =
            Layout::from_toml("name='t'\n[[workstation]]\nx_m=0.0\ny_m=0.0\n[[klt]]\nx_m=5.0\ny_m=0.0\n", "t").unwrap();
        Labeller::new(layout, RobotSpec::default(), LabellerConfig::default())
    }

    fn body(x: f64, y: f64) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::new(x, y, 0.0), UnitQuaternion::identity())
    }

    #[test]
    fn classes_on_constructed_points() {
        let l = labeller();
        let bodies = [(1, body(-3.0, 0.0)), (2, body(3.0, 2.0))];
        let at = |x, y, z| l.label(&Point3::new(x, y, z), 1, &bodies);
        assert_eq!(at(0.69, 0.0, 0.5), PointLabel::Class(Class::Workstation), "0.19 m from the 1.0 m side's end");
        assert_eq!(at(0.71, 0.0, 0.5), PointLabel::Class(Class::Unknown));
        assert_eq!(at(0.0, 0.0, 1.5), PointLabel::Class(Class::Unknown), "well above the top");
        assert_eq!(at(3.27, 2.0, 0.2), PointLabel::Class(Class::Robot), "0.11 m from robot 2");
        assert_eq!(at(-2.9, 0.0, 0.2), PointLabel::SelfDetection);
        assert_eq!(at(9.4, 0.0, 1.0), PointLabel::Class(Class::Boundary), "0.2 m from the east wall");
        assert_eq!(at(9.7, 0.0, 1.0), PointLabel::Class(Class::Boundary), "just beyond the wall");
        assert_eq!(at(9.8, 5.77, 1.0), PointLabel::Class(Class::Boundary), "beyond the corner, 0.34 m from it");
        assert_eq!(at(9.9, 5.8, 1.0), PointLabel::Class(Class::Unknown), "0.42 m from the corner");
        assert_eq!(at(5.3, 0.0, 0.2), PointLabel::Class(Class::Klt));
        assert_eq!(at(2.0, 2.0, 1.0), PointLabel::Class(Class::Unknown));
    }

    #[test]
    fn first_match_wins() {
        // a robot parked beside the workstation: points in both margins are "workstation"
        let l = labeller();
        let bodies = [(1, body(-3.0, 0.0)), (2, body(0.0, 0.55))];
        assert_eq!(l.label(&Point3::new(0.0, 0.4, 0.2), 1, &bodies), PointLabel::Class(Class::Workstation));
    }

    #[test]
    fn thesis_boundary_is_a_setting() {
        let layout = Layout::from_toml("name='t'\n", "t").unwrap();
        let thesis = LabellerConfig { boundary: Some([-9.1, 10.2, -4.42, 5.5]), ..Default::default() };
        let l = Labeller::new(layout, RobotSpec::default(), thesis);
        assert_eq!(l.label(&Point3::new(10.0, 0.0, 1.0), 1, &[]), PointLabel::Class(Class::Boundary));
        assert_eq!(l.label(&Point3::new(9.5, 0.0, 1.0), 1, &[]), PointLabel::Class(Class::Unknown));
    }
}
