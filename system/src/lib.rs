//! CPML's running system as a library, so the demo, the sweep, the tests and the benchmarks
//! start the same thing the same way.
//!
//! - [`System::start`]`(`[`SystemSpec`]`)` → [`RunningSystem`]: the server's session (the
//!   hub), the fusion server on it, optionally one netem link per robot with its Zenoh
//!   control, the agents on their own sessions (every connection checked), an [`Observer`] on
//!   the hub. [`RunningSystem::stop`] → [`SystemReport`]: one shutdown signal, every part
//!   drained, every join checked.
//! - [`ports`]: the one loopback port allocator.
//! - [`sweep`]: the sweep engine (grid, in-process and deployed points, metrics, report).
//! - [`summary`]: the demo's summary of a stopped system.
#![deny(missing_docs)]

mod error;
pub mod observer;
pub mod ports;
pub mod summary;
pub mod sweep;
mod system;

pub use error::SystemError;
pub use observer::{Observed, ObservedCounts, Observer};
pub use system::{LinkSpec, Network, RunningSystem, System, SystemReport, SystemSpec};
