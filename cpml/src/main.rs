//! `cpml`: the user-facing command line.
//!
//! - `cpml demo`: the embedded demo: two robot agents and an observer in one process over
//!   real Zenoh sessions on loopback, with live progress and a summary.
//! - `cpml sim-report`: how realistic the simulated radar is (points per frame, sources).
//! - `cpml dataset build`: graph datasets from a protocol, through the fusion core.
//! - `cpml stats`: a running server's statistics, over Zenoh.

mod dataset_cmd;
mod demo;
mod plot;
mod sim_report;
mod stats_cmd;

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
    /// Ask a running fusion server for its statistics (counters, rejections, latency, clocks).
    Stats(stats_cmd::StatsArgs),
    /// Build graph datasets from a protocol through the fusion core, in virtual time.
    #[command(subcommand)]
    Dataset(dataset_cmd::DatasetCommand),
}

#[tokio::main]
async fn main() -> ExitCode {
    cpml_endpoint::init_tracing();
    let result = match Cli::parse().command {
        Command::Demo(args) => demo::run(args).await,
        Command::SimReport(args) => sim_report::run(args),
        Command::Dataset(cmd) => dataset_cmd::run(cmd),
        Command::Stats(args) => stats_cmd::run(args).await,
    };
    cpml_endpoint::exit_code("cpml", result)
}
