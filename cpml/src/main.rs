//! `cpml`: the user-facing command line.
//!
//! - `cpml demo`: the embedded demo: two robot agents and an observer in one process over
//!   real Zenoh sessions on loopback, with live progress and a summary.
//! - `cpml sim-report`: how realistic the simulated radar is (points per frame, sources).
//! - `cpml layout`: a layout's TOML, checked (shipped, generated:SEED, or a file).
//! - `cpml dataset build`: graph datasets from a protocol, through the fusion core.
//! - `cpml stats`: a running server's statistics, over Zenoh.
//! - `cpml query`: a running server's occupancy map (whole, box, point, 2-D grid), over Zenoh.
//! - `cpml train`: train a model on a dataset (report, plots, `.safetensors`).
//! - `cpml eval`: trained runs and baselines on the test split (table, JSON, figure).
//! - `cpml infer`: one graph through a model file, logits as JSON.
//! - `cpml netem`: a running system's emulated links (status, profile changes), over Zenoh.
//! - `cpml sweep`: the live system under each network condition of a grid, with a report.
//! - `cpml export`, `cpml import`: recordings to and from MCAP (ROS 2, Foxglove).
//! - `cpml router`, `cpml deploy init`: a Zenoh router and a secured deployment's config.

mod client_args;
mod dataset_cmd;
mod demo;
mod infer_cmd;
mod layout_cmd;
mod netem_cmd;
mod ping_cmd;
mod query_cmd;
mod ros2_cmd;
mod router_cmd;
mod session_args;
mod sim_report;
mod stats_cmd;
mod sweep;
mod train_cmd;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// CPML: collaborative perception among warehouse robots over Zenoh.
#[derive(Debug, Parser)]
#[command(version, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the embedded demo: two agents and an observer in one process over Zenoh on loopback.
    Demo(demo::DemoArgs),
    /// Report simulator realism: points per frame and where points come from.
    SimReport(sim_report::SimReportArgs),
    /// Print a layout's TOML, checked: a shipped one, `generated:SEED` (to save and edit) or a file.
    Layout(layout_cmd::LayoutArgs),
    /// Ask a running fusion server for its statistics (counters, rejections, latency, clocks).
    Stats(stats_cmd::StatsArgs),
    /// Query a running server's occupancy map: the whole map, a box, a point or a 2-D grid.
    Query(query_cmd::QueryArgs),
    /// Build graph datasets from a protocol through the fusion core, in virtual time.
    #[command(subcommand)]
    Dataset(dataset_cmd::DatasetCommand),
    /// Train a model on a dataset: progress, report.json, plots and model.safetensors.
    Train(train_cmd::TrainArgs),
    /// Evaluate training runs and the baselines on the test split (Markdown, JSON, figure).
    Eval(train_cmd::EvalArgs),
    /// Redraw a training run's plots from its report.json (a sweep's: `cpml sweep --replot DIR`).
    Replot(train_cmd::ReplotArgs),
    /// Run one graph through a model file and print its logits as JSON.
    Infer(infer_cmd::InferArgs),
    /// Inspect and reconfigure a running system's emulated links.
    #[command(subcommand)]
    Netem(netem_cmd::NetemCommand),
    /// Run the live system (or, --virtual, the same in simulated time) under each network
    /// condition of a grid and report latency, delivery, pairing, deadline misses, age of
    /// information, F1 and what each robot holds (CSV, JSON, plots).
    Sweep(Box<sweep::SweepArgs>),
    /// Export a recording to MCAP (ROS 2 messages in CDR, and the native protobuf ones) for
    /// Foxglove, rosbag2 and ROS 2 tools.
    Export(ros2_cmd::ExportArgs),
    /// Import a ROS 2 MCAP bag (point clouds and poses per robot) as a recording that
    /// `robot-agent --replay` plays into the live system.
    Import(ros2_cmd::ImportArgs),
    /// Check that a Zenoh session opens (and a token exists or a queryable answers): health checks.
    Ping(ping_cmd::PingArgs),
    /// Run a Zenoh router (for deployments across hosts or containers).
    Router(router_cmd::RouterArgs),
    /// Prepare a secured deployment: router config with access control, credentials.
    #[command(subcommand)]
    Deploy(router_cmd::DeployCommand),
}

/// The router's default log filter: info, and the transport's session establishment at debug,
/// where Zenoh says which login it refused and why.
const ROUTER_LOG: &str = "info,zenoh_transport::unicast::establishment::accept=debug";

fn main() -> ExitCode {
    cpml_endpoint::quiet_broken_pipe();
    let cli = Cli::parse(); // starts no thread
                            // before any thread exists: these set environment variables
    gnn::tune_process();
    if matches!(&cli.command, Command::Train(args) if args.shards() > 1) {
        gnn::tune_process_for_shards();
    }
    let runtime = match tokio::runtime::Builder::new_multi_thread().enable_all().build() {
        Ok(rt) => rt,
        Err(e) => return cpml_endpoint::exit_code("cpml", Err(anyhow::anyhow!("starting the async runtime: {e}"))),
    };
    runtime.block_on(run(cli))
}

async fn run(cli: Cli) -> ExitCode {
    match cli.command {
        // many components log in one process: keep the progress readable
        Command::Sweep(_) => cpml_endpoint::init_tracing_with_default("warn,zenoh=error,zenoh_transport=error"),
        // Zenoh reports a refused login ("Invalid password", "Invalid user") only at debug
        Command::Router(_) => cpml_endpoint::init_tracing_with_default(ROUTER_LOG),
        _ => cpml_endpoint::init_tracing(),
    }
    let result = match cli.command {
        Command::Demo(args) => demo::run(args).await,
        Command::SimReport(args) => sim_report::run(args),
        Command::Layout(args) => layout_cmd::run(args),
        Command::Dataset(cmd) => dataset_cmd::run(cmd),
        Command::Stats(args) => stats_cmd::run(args).await,
        Command::Query(args) => query_cmd::run(args).await,
        Command::Netem(cmd) => netem_cmd::run(cmd).await,
        Command::Infer(args) => infer_cmd::run(args),
        Command::Train(args) => train_cmd::run_train(args),
        Command::Eval(args) => train_cmd::run_eval(args),
        Command::Replot(args) => train_cmd::run_replot(args),
        Command::Sweep(args) => sweep::run(*args).await,
        Command::Router(args) => router_cmd::run(args).await,
        Command::Ping(args) => ping_cmd::run(args).await,
        Command::Deploy(cmd) => router_cmd::run_deploy(cmd),
        Command::Export(args) => ros2_cmd::run_export(args),
        Command::Import(args) => ros2_cmd::run_import(args),
    };
    cpml_endpoint::exit_code("cpml", result)
}
