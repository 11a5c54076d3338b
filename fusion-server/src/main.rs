//! `fusion-server`: fuses the robots' radar frames into voxel graphs and serves statistics.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;

use cpml_endpoint::EndpointArgs;
use fusion_server::config::FusionServerConfig;

/// CPML fusion server: subscribes to <prefix>/robot/*/radar and /pose, estimates each robot's
/// clock, pairs, filters, labels and builds voxel graphs, runs the occupancy model; publishes
/// <prefix>/server/graph and <prefix>/occupancy/frame and answers <prefix>/server/stats.
///
/// Settings: the --config file (TOML), overridden by environment variables (CPML_*),
/// overridden by flags on the command line.
#[derive(Debug, Parser)]
#[command(version)]
struct Cli {
    /// Server config file (TOML); see fusion-server/server.example.toml.
    #[arg(long, env = "CPML_SERVER_CONFIG", value_name = "FILE")]
    config: Option<PathBuf>,
    /// Robot ids served (comma-separated).
    #[arg(long, env = "CPML_ROBOT_IDS", value_delimiter = ',')]
    robots: Vec<u32>,
    /// Layout: layout1, layout2, layout3, generated:SEED (a seeded random hall) or a layout TOML file.
    #[arg(long, env = "CPML_LAYOUT")]
    layout: Option<String>,
    /// Key expression prefix.
    #[arg(long, env = "CPML_KEY_PREFIX")]
    key_prefix: Option<String>,
    /// Pairing window δt, ms.
    #[arg(long, env = "CPML_PAIRING_WINDOW_MS")]
    pairing_window_ms: Option<f64>,
    /// Fusion deadline, ms.
    #[arg(long, env = "CPML_FUSION_DEADLINE_MS")]
    fusion_deadline_ms: Option<f64>,
    /// Fusion policy: wait (for the other robots' frames of each cycle, up to the deadline) or
    /// at-once (every frame on arrival, with the others' newest frames).
    #[arg(long, env = "CPML_FUSION_POLICY", value_parser = clap::builder::ValueParser::new(|s: &str| s.parse::<fusion_core::pairing::FusionPolicy>()))]
    fusion_policy: Option<fusion_core::pairing::FusionPolicy>,
    /// Graph node features: per-robot (SPEC §5.5; two robots for the shipped model) or fleet
    /// (any number of robots; the shipped fleet model).
    #[arg(long, env = "CPML_GRAPH_FEATURES", value_parser = clap::builder::ValueParser::new(|s: &str| s.parse::<fusion_core::graph::FeatureSet>()))]
    features: Option<fusion_core::graph::FeatureSet>,
    /// Occupancy model file (.safetensors), or `shipped`; the file says what it is (the
    /// config's [model] table may check it, and must name it for a file that does not say).
    #[arg(long, env = "CPML_MODEL", value_name = "FILE")]
    model: Option<String>,
    /// Run no model: publish graph summaries only.
    #[arg(long, env = "CPML_NO_MODEL")]
    no_model: bool,
    /// Record every message received and published to this file (appended if it exists).
    #[arg(long, env = "CPML_SERVER_RECORD", value_name = "FILE")]
    record: Option<PathBuf>,
    /// Keep the occupancy map in this file across restarts: restored at start, written every
    /// `[map_snapshot] interval_s` (5 s) and at shutdown.
    #[arg(long, env = "CPML_MAP_SNAPSHOT", value_name = "FILE")]
    map_snapshot: Option<PathBuf>,
    /// Publish occupancy grid, occupied voxels and robot poses as ROS 2 topics on rmw_zenoh's
    /// key expressions (`[ros2]` in the config; docs/ros2.md).
    #[arg(long, env = "CPML_ROS2")]
    ros2: bool,
    /// ROS domain id of those topics.
    #[arg(long, env = "ROS_DOMAIN_ID")]
    ros_domain_id: Option<u32>,
    /// Print the effective configuration as TOML and exit.
    #[arg(long)]
    print_config: bool,
    #[command(flatten)]
    endpoint: EndpointArgs,
}

async fn run() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let mut config = match &cli.config {
        Some(path) => FusionServerConfig::from_file(path)?,
        None => FusionServerConfig::default(),
    };
    if !cli.robots.is_empty() {
        config.robots = cli.robots;
    }
    if let Some(v) = cli.layout {
        config.layout = v;
    }
    if let Some(v) = cli.key_prefix {
        config.key_prefix = v;
    }
    if let Some(v) = cli.pairing_window_ms {
        config.pairing_window_ms = v;
    }
    if let Some(v) = cli.fusion_deadline_ms {
        config.fusion_deadline_ms = v;
    }
    if let Some(v) = cli.fusion_policy {
        config.fusion_policy = v;
    }
    if let Some(v) = cli.features {
        config.graph.features = v;
    }
    if let Some(v) = cli.model {
        config.model.file = v;
    }
    if cli.no_model {
        config.model.enabled = false;
    }
    if cli.record.is_some() {
        config.record = cli.record;
    }
    if cli.map_snapshot.is_some() {
        config.map_snapshot.file = cli.map_snapshot;
    }
    if cli.ros2 {
        config.ros2.enabled = true;
    }
    if let Some(v) = cli.ros_domain_id {
        config.ros2.domain_id = v;
    }
    config.zenoh = config.zenoh.overridden_by(cli.endpoint);
    if cli.print_config {
        let shown = FusionServerConfig { zenoh: config.zenoh.redacted(), ..config };
        print!("{}", toml::to_string_pretty(&shown).context("serialising the configuration")?);
        return Ok(());
    }
    let core = config.core_config()?;
    config.model.load(&core.graph, core.robots.len())?; // a bad model file fails before Zenoh starts
    let zenoh = config
        .zenoh
        .open_session(config.zenoh.to_receiving_zenoh_config()?, cpml_endpoint::DEFAULT_CONNECT_RETRY)
        .await?;
    let report = fusion_server::shell::run(&config, &zenoh, cpml_endpoint::shutdown_signal()).await?;
    zenoh.close().await.map_err(|e| anyhow::anyhow!("closing the zenoh session: {e}"))?;
    tracing::info!(cycles = report.counters.cycles, rejected = ?report.counters.rejected, "done");
    Ok(())
}

fn main() -> ExitCode {
    gnn::tune_process(); // before any thread exists: it sets an environment variable
    cpml_endpoint::quiet_broken_pipe();
    cpml_endpoint::init_tracing();
    let runtime = match tokio::runtime::Builder::new_multi_thread().enable_all().build() {
        Ok(rt) => rt,
        Err(e) => {
            return cpml_endpoint::exit_code("fusion-server", Err(anyhow::anyhow!("starting the async runtime: {e}")))
        }
    };
    cpml_endpoint::exit_code("fusion-server", runtime.block_on(run()))
}
