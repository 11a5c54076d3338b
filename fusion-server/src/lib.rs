//! The CPML fusion server: the Zenoh shell around [`fusion_core::server::FusionServer`].
//!
//! - [`config`]: settings (TOML file, flags, environment).
//! - [`client`]: asking a running server for its statistics.
//! - [`shell`]: declares the server (subscribes to every robot's radar and pose, the
//!   liveliness tokens and `<prefix>/server/stats`, holds `<prefix>/alive/server`), feeds the
//!   core from one task, publishes a `GraphSummary` per fusion cycle on
//!   `<prefix>/server/graph`, and drains on shutdown. Beside it: `clock_sync` (the NTP-style
//!   exchanges with each agent), `worker` (the occupancy model of every cycle), `messages`
//!   (summaries, stats answers, stage timing), `shared` (counters and latency figures).
//! - [`occupancy`]: the model of every cycle and the `OccupancyFrame` it becomes.
//! - [`map_service`]: the persistent occupancy map behind `<prefix>/occupancy/map`.
//! - [`ros2_bridge`]: ROS 2 topics on rmw_zenoh's key expressions (optional).
//! - [`regions`]: a hall split between servers: the `[regions]` table, the region claims
//!   (liveliness tokens) and the failover between servers.
#![deny(missing_docs)]

pub mod client;
mod clock_sync;
pub mod config;
pub mod map_service;
mod messages;
pub mod occupancy;
pub mod regions;
pub mod ros2_bridge;
mod shared;
pub mod shell;
mod worker;
