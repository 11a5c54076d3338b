//! The CPML fusion server: the Zenoh shell around [`fusion_core::server::FusionServer`].
//!
//! - [`config`]: settings (TOML file, flags, environment).
//! - [`client`]: asking a running server for its statistics.
//! - [`shell`]: subscribes to every robot's radar and pose, runs clock sync against each
//!   agent's queryable, feeds the core, publishes a `GraphSummary` per fusion cycle on
//!   `<prefix>/server/graph`, answers `<prefix>/server/stats` and holds `<prefix>/alive/server`.
//! - [`occupancy`]: the model of every cycle and the `OccupancyFrame` it becomes.
//! - [`map_service`]: the persistent occupancy map behind `<prefix>/occupancy/map`.
#![deny(missing_docs)]

pub mod client;
pub mod config;
pub mod map_service;
pub mod occupancy;
pub mod shell;
