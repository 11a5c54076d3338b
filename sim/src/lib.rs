//! Robot-side simulation for CPML: an IWR6843-class radar model, a mocap- or odometry-grade pose
//! stream and a drifting agent clock, all stepped in virtual time.
//!
//! A [`Session`] is defined by (layout, scenario, seed) and a few settings. Every radar frame and
//! pose sample is a pure function of (session, robot, index): any frame can be produced alone,
//! in any order, on any thread, and is bit-identical every time. Nothing here reads the clock or
//! does I/O; the robot agent maps wall time to session time and publishes.
//!
//! ```
//! use cpml_sim::{Session, SessionSpec};
//! use cpml_world::{Layout, Scenario};
//! let session = Session::new(SessionSpec::new(Layout::load("layout1").unwrap(), Scenario::Horizontal, 1)).unwrap();
//! let frame = session.radar_frame(1, 30); // robot 1, frame 30 (≈ 1 s in)
//! assert_eq!(frame.detections.points.len(), frame.detections.truth.len());
//! for (t, event) in session.timeline(2, 0.0, 0.1) {
//!     assert!(t < 0.1);
//! }
//! ```
#![deny(missing_docs)]

pub mod clock;
pub mod messages;
pub mod pose;
pub mod radar;
pub mod realism;
mod rng;
pub mod session;

pub use clock::ClockModel;
pub use messages::MessageBuilder;
pub use pose::{PoseConfig, PoseSourceKind};
pub use radar::{PointTruth, RadarConfig, SourceKind};
pub use realism::RealismReport;
pub use session::{Event, PoseSample, Session, SessionSpec, SimulatedFrame, Timeline};
