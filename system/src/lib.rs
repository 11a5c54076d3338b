//! CPML's running system as a library, so the demo, the sweep, the tests and the benchmarks
//! start the same thing the same way.
//!
//! - [`System::start`]`(`[`SystemSpec`]`)` → [`RunningSystem`]: the server's session (the
//!   hub), the fusion server on it, optionally one netem link per robot with its Zenoh
//!   control, the agents on their own sessions (every connection checked), an [`Observer`] on
//!   the hub. [`RunningSystem::stop`] → [`SystemReport`]: one shutdown signal, every part
//!   drained, every join checked.
//! - [`compose`]: the container deployment (Compose file) for any set of robots.
//! - [`ports`]: the one loopback port allocator.
//! - [`sweep`]: the sweep engine (grid, in-process and deployed points, metrics, report).
//! - [`summary`]: the demo's summary of a stopped system.
//!
//! ```no_run
//! # async fn example() -> Result<(), cpml_system::SystemError> {
//! use cpml_system::{LinkSpec, System, SystemSpec};
//! use netem::profiles::LinkProfile;
//! use robot_agent::config::AgentConfig;
//!
//! let agent = |id| AgentConfig { id, duration_s: Some(10.0), ..Default::default() };
//! let spec = SystemSpec {
//!     agents: vec![agent(1), agent(2)],
//!     links: Some(LinkSpec {
//!         robots: vec![1], // robot 1 behind an emulated 5G link, robot 2 direct
//!         transport: netem::proxy::Transport::Udp,
//!         profile: LinkProfile::shipped("5g-urllc").expect("a shipped profile"),
//!         seed: 1,
//!         scheduling: Default::default(), // or netem::sched::Scheduling::realtime()
//!     }),
//!     ..Default::default()
//! };
//! let mut system = System::start(spec).await?;
//! let client = system.join().await?; // any Zenoh client: queries, subscriptions
//! system.wait_agents().await?;
//! let report = system.stop().await?;
//! println!("{} cycles, robot 1's link lost {}", report.server.counters.cycles, report.links[0].stats.uplink.link.lost);
//! # drop(client);
//! # Ok(())
//! # }
//! ```
#![deny(missing_docs)]

pub mod compose;
mod error;
pub mod observer;
pub mod ports;
pub mod summary;
pub mod sweep;
mod system;

pub use error::SystemError;
pub use observer::{Observed, ObservedCounts, Observer};
pub use system::{LinkSpec, Network, RunningSystem, System, SystemReport, SystemSpec};
