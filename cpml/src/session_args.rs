//! The simulated session every live subcommand runs: layout, scenario, seed.

use cpml_world::Scenario;
use robot_agent::config::AgentConfig;

/// Which simulated session the agents run.
#[derive(Debug, Clone, clap::Args)]
pub struct SessionArgs {
    /// Layout: layout1, layout2, layout3, generated:SEED (a seeded random hall) or a layout TOML file.
    #[arg(long, default_value = "layout1")]
    pub layout: String,
    /// Motion scenario.
    #[arg(long, default_value = "horizontal-diagonal")]
    pub scenario: Scenario,
    /// Session seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Robots in the session, 1..=64 (ids 1..=N; what each scenario does with N:
    /// docs/fleets.md).
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=64))]
    pub robots: u32,
}

impl SessionArgs {
    /// Robot `id`'s agent in this session, starting at `epoch_unix_ns`, for `duration_s`.
    pub fn agent(&self, id: u32, epoch_unix_ns: i64, duration_s: f64) -> AgentConfig {
        AgentConfig {
            id,
            layout: self.layout.clone(),
            scenario: self.scenario,
            seed: self.seed,
            robots: self.robots as usize,
            session_epoch_unix_ns: epoch_unix_ns,
            duration_s: Some(duration_s),
            ..AgentConfig::default()
        }
    }
}
