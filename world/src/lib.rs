//! The world CPML's robots live in: the arena, layouts of workstations and KLT stacks, the
//! robots' geometry, and the seven motion scenarios as collision-free trajectories.
//!
//! Plain data and pure functions; everything random takes an explicit seed, so the same
//! (layout, scenario, seed) always gives the same trajectories. The radar simulator and the
//! server's ground-truth labeller both read this crate, so they agree on where things are.
//!
//! ```
//! use cpml_world::{Layout, RobotSpec, Scenario, scenario};
//! let layout = Layout::load("layout1").unwrap();
//! let robots = scenario::plan(&layout, Scenario::Diagonal, 2, 7, &RobotSpec::default()).unwrap();
//! let pose = robots[0].pose_at(12.5);
//! assert!(layout.arena.contains(pose.position, 0.0));
//! ```
#![deny(missing_docs)]

pub mod generate;
pub mod geometry;
pub mod layout;
pub mod planner;
pub mod robot;
pub mod scenario;
pub mod trajectory;

pub use layout::{Arena, Layout, StaticObject};
pub use robot::{RadarMount, RobotSpec};
pub use scenario::Scenario;
pub use trajectory::{BodyPose, Trajectory};
