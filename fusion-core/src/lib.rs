//! The CPML perception core: everything between decoded messages and a labelled voxel graph.
//!
//! Pure synchronous code — no I/O, no async, no clock: time is always an argument — so the live
//! server, the offline dataset builder, benchmarks and tests run exactly this code.
//!
//! - [`clock_sync`]: robot clock offset and drift from NTP-style exchanges.
//! - [`pose_history`]: poses at any time (lerp + slerp).
//! - [`pairing`]: which frames of different robots fuse together, online, with a deadline.
//! - [`transform`]: sensor → body → global.
//! - [`filters`]: arena box, SNR, height, FoV, statistical outliers (k-d tree), temporal.
//! - [`labels`]: geometric ground truth, classes 0–4.
//! - [`graph`]: voxel graphs with collaborative features and temporal windows.
//! - [`region`]: a hall split between servers: which robots a server fuses, which voxels it answers for.
//! - [`server`]: all of the above as one sans-IO state machine fed with wire messages.
//!
//! ```
//! use fusion_core::graph::{GraphBuilder, GraphConfig, LabelledPoint};
//! use fusion_core::labels::Class;
//! let mut builder = GraphBuilder::new(GraphConfig::default(), 2);
//! let p = LabelledPoint { global: nalgebra::Point3::new(1.0, 2.0, 0.5), robot_slot: 0, class: Class::Workstation };
//! let graph = builder.push_frame(&[p]);
//! assert_eq!((graph.nodes(), graph.num_features), (1, 16));
//! ```
#![deny(missing_docs)]

pub mod clock_sync;
pub mod filters;
pub mod graph;
mod kdtree;
pub mod labels;
pub mod pairing;
pub mod point;
pub mod pose_history;
pub mod region;
pub mod server;
pub mod transform;
