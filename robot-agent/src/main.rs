//! `robot-agent`: runs one simulated robot and publishes its radar frames and poses over Zenoh.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;

use cpml_endpoint::EndpointArgs;
use cpml_world::Scenario;
use robot_agent::config::{AgentConfig, CodecName};

/// Simulated CPML robot: publishes <prefix>/robot/<id>/radar (30 Hz) and <prefix>/robot/<id>/pose,
/// answers clock-sync queries on <prefix>/robot/<id>/clock and holds <prefix>/alive/robot/<id>.
///
/// Settings: the --config file (TOML), overridden by environment variables (CPML_*),
/// overridden by flags on the command line.
#[derive(Debug, Parser)]
#[command(version)]
struct Cli {
    /// Agent config file (TOML); see robot-agent/agent.example.toml.
    #[arg(long, env = "CPML_AGENT_CONFIG", value_name = "FILE")]
    config: Option<PathBuf>,
    /// Robot id (1..=robots).
    #[arg(long, env = "CPML_AGENT_ID")]
    id: Option<u32>,
    /// Layout: layout1, layout2, layout3, generated:SEED (a seeded random hall) or a layout TOML file.
    #[arg(long, env = "CPML_LAYOUT")]
    layout: Option<String>,
    /// Motion scenario: horizontal, diagonal, vertical, horizontal-diagonal, horizontal-vertical, vertical-horizontal, random.
    #[arg(long, env = "CPML_SCENARIO")]
    scenario: Option<Scenario>,
    /// Session seed (all agents of a session use the same).
    #[arg(long, env = "CPML_SEED")]
    seed: Option<u64>,
    /// Robots in the session.
    #[arg(long, env = "CPML_ROBOTS")]
    robots: Option<usize>,
    /// Point codec.
    #[arg(long, env = "CPML_AGENT_CODEC", value_enum)]
    codec: Option<CodecName>,
    /// Key expression prefix.
    #[arg(long, env = "CPML_KEY_PREFIX")]
    key_prefix: Option<String>,
    /// Wall-clock time (Unix ns) of session time 0.
    #[arg(long, env = "CPML_SESSION_EPOCH_UNIX_NS", allow_hyphen_values = true)]
    session_epoch_unix_ns: Option<i64>,
    /// Stop after this many seconds.
    #[arg(long, env = "CPML_AGENT_DURATION_S")]
    duration_s: Option<f64>,
    /// Clock offset of this agent, milliseconds (±500).
    #[arg(long, env = "CPML_AGENT_CLOCK_OFFSET_MS", allow_hyphen_values = true)]
    clock_offset_ms: Option<f64>,
    /// Clock drift of this agent, ppm (±100).
    #[arg(long, env = "CPML_AGENT_CLOCK_DRIFT_PPM", allow_hyphen_values = true)]
    clock_drift_ppm: Option<f64>,
    /// Publish this robot's radar frames and poses from a server recording (fusion-server
    /// --record) instead of simulating them.
    #[arg(long, env = "CPML_AGENT_REPLAY", value_name = "FILE")]
    replay: Option<std::path::PathBuf>,
    /// Keep the occupancy voxels within this distance of the robot, m.
    #[arg(long, env = "CPML_AGENT_DOWNLINK_RADIUS_M")]
    downlink_radius_m: Option<f64>,
    /// Do not subscribe to the occupancy frames.
    #[arg(long, env = "CPML_AGENT_NO_DOWNLINK")]
    no_downlink: bool,
    /// Keep the radar's own frame phase instead of the one the server announces.
    #[arg(long, env = "CPML_AGENT_NO_ALIGN_PHASE")]
    no_align_phase: bool,
    /// Step this agent's clock by --clock-step-ms this many seconds after it starts (a test
    /// of the server's recovery from NTP corrections).
    #[arg(long, env = "CPML_AGENT_CLOCK_STEP_AT_S", requires = "clock_step_ms")]
    clock_step_at_s: Option<f64>,
    /// Size of the clock step, ms.
    #[arg(long, env = "CPML_AGENT_CLOCK_STEP_MS", allow_hyphen_values = true, requires = "clock_step_at_s")]
    clock_step_ms: Option<f64>,
    /// Print the effective configuration as TOML and exit.
    #[arg(long)]
    print_config: bool,
    #[command(flatten)]
    endpoint: EndpointArgs,
}

impl Cli {
    /// The file's settings with every given flag over them.
    fn into_config(self) -> anyhow::Result<(AgentConfig, bool)> {
        let mut c = match &self.config {
            Some(path) => AgentConfig::from_file(path)?,
            None => AgentConfig::default(),
        };
        macro_rules! over {
            ($($field:ident),*) => { $( if let Some(v) = self.$field { c.$field = v; } )* };
        }
        over!(id, layout, scenario, seed, robots, codec, key_prefix, session_epoch_unix_ns, downlink_radius_m);
        if self.replay.is_some() {
            c.replay = self.replay;
        }
        if self.no_downlink {
            c.downlink = false;
        }
        if self.no_align_phase {
            c.align_phase = false;
        }
        if let (Some(at), Some(ms)) = (self.clock_step_at_s, self.clock_step_ms) {
            c.clock.step_at_s = Some(at);
            c.clock.step_ns = (ms * 1e6).round() as i64;
        }
        if self.duration_s.is_some() {
            c.duration_s = self.duration_s;
        }
        if let Some(ms) = self.clock_offset_ms {
            c.clock.offset_ns = (ms * 1e6).round() as i64;
        }
        if let Some(ppm) = self.clock_drift_ppm {
            c.clock.drift_ppm = ppm;
        }
        c.zenoh = c.zenoh.overridden_by(self.endpoint);
        Ok((c, self.print_config))
    }
}

async fn run() -> anyhow::Result<()> {
    let (config, print) = Cli::parse().into_config()?;
    if print {
        let shown = AgentConfig { zenoh: config.zenoh.redacted(), ..config };
        print!("{}", toml::to_string_pretty(&shown).context("serialising the configuration")?);
        return Ok(());
    }
    config.session_spec()?; // fail before opening a session
    let zenoh_config = config.zenoh.to_zenoh_config()?;
    let zenoh = config.zenoh.open_session(zenoh_config, cpml_endpoint::DEFAULT_CONNECT_RETRY).await?;
    let report = robot_agent::agent::run(&config, &zenoh, cpml_endpoint::shutdown_signal()).await?;
    zenoh.close().await.map_err(|e| anyhow::anyhow!("closing the zenoh session: {e}"))?;
    tracing::info!(?report, "done");
    Ok(())
}

#[tokio::main]
async fn main() -> ExitCode {
    cpml_endpoint::quiet_broken_pipe();
    cpml_endpoint::init_tracing();
    cpml_endpoint::exit_code("robot-agent", run().await)
}
