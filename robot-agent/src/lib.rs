//! The CPML robot agent: one robot's simulated radar, pose and clock, published over Zenoh.
//!
//! - [`config`]: the agent's settings (TOML file, flags, environment).
//! - [`agent`]: the async shell that publishes in real time, answers clock-sync requests and
//!   holds the liveliness token.
//! - [`alignment`]: radar frames moved onto the server's announced cycle grid (pure).
//! - [`downlink`]: the occupancy frames coming back to the robot, timed on arrival, and the
//!   held picture judged against the simulated world's truth.
//! - [`replay`]: a server recording played back instead of the simulation.
//!
//! ```no_run
//! # async fn demo() -> anyhow::Result<()> {
//! use robot_agent::{agent, config::AgentConfig};
//! let config = AgentConfig { id: 1, duration_s: Some(5.0), ..Default::default() };
//! let zenoh = zenoh::open(config.zenoh.to_zenoh_config()?).await.map_err(|e| anyhow::anyhow!(e))?;
//! let report = agent::run(&config, &zenoh, std::future::pending()).await?;
//! println!("{} radar frames", report.radar_frames);
//! # Ok(()) }
//! ```
#![deny(missing_docs)]

pub mod agent;
pub mod alignment;
pub mod config;
pub mod downlink;
pub mod replay;
