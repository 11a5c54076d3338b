//! `cpml dataset build`: simulates a protocol's sessions, replays them through the fusion core
//! in virtual time and writes the graphs (format: docs/dataset.md).

use std::path::PathBuf;

use clap::builder::TypedValueParser;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};

use dataset::builder::{build, BuildOptions, Progress};
use dataset::protocol::Protocol;
use fusion_core::graph::FeatureSet;

/// `cpml dataset …`
#[derive(Debug, clap::Subcommand)]
pub enum DatasetCommand {
    /// Build a dataset.
    Build(BuildArgs),
}

/// Arguments of `cpml dataset build`.
#[derive(Debug, clap::Args)]
pub struct BuildArgs {
    /// Output directory.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Protocol: `thesis` (the shipped 34 sessions), `fleet` (the same with 2, 4 and 8
    /// robots; needs --features fleet), `layout-out` (train on generated layouts and layouts 1
    /// and 2, test on layout 3 and unseen generated ones; needs --features fleet) or a protocol
    /// TOML file.
    #[arg(long, default_value = "thesis")]
    protocol: String,
    /// Frames per graph: 1 (T1), 3 (T3) or 5 (T5), the windows models exist for.
    #[arg(long, default_value = "1", value_parser = clap::builder::PossibleValuesParser::new(["1", "3", "5"]).map(|s| s.parse::<u8>().unwrap_or(1)))]
    window: u8,
    /// Seconds per session (overrides the protocol).
    #[arg(long)]
    seconds: Option<f64>,
    /// Only the first N sessions of the protocol.
    #[arg(long)]
    sessions: Option<usize>,
    /// Node features: per-robot (SPEC §5.5, the thesis's) or fleet (robot-count-free: a
    /// model trained on them serves any number of robots).
    #[arg(long, default_value = "per-robot", value_parser = clap::builder::ValueParser::new(|s: &str| s.parse::<FeatureSet>()))]
    features: FeatureSet,
    /// Robots in every session, 1..=64 (overrides the protocol's; anything but two needs
    /// --features fleet).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=64))]
    robots: Option<u32>,
}

pub fn run(cmd: DatasetCommand) -> anyhow::Result<()> {
    let DatasetCommand::Build(args) = cmd;
    let mut protocol = Protocol::load(&args.protocol)?;
    if let Some(n) = args.sessions {
        protocol.sessions.truncate(n);
    }
    if let Some(s) = args.seconds {
        anyhow::ensure!(s.is_finite() && s > 0.0, "--seconds must be positive");
    }
    let seconds_total: f64 =
        protocol.sessions.iter().map(|s| args.seconds.or(s.seconds).unwrap_or(protocol.seconds)).sum();
    let expected_cycles = (seconds_total * 30.0) as u64;
    let bar = ProgressBar::new(expected_cycles).with_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} cycles {msg} [{elapsed} / {eta}]")
            .context("progress style")?,
    );
    let mut done_before = 0u64;
    let mut in_session = 0u64;
    let options = BuildOptions {
        protocol,
        window: usize::from(args.window),
        seconds: args.seconds,
        out: args.out.clone(),
        features: args.features,
        robots: args.robots.map(|r| r as usize),
    };
    let manifest = build(&options, |p| match p {
        Progress::Session(i, n, id) => {
            done_before += in_session;
            in_session = 0;
            bar.set_message(format!("session {}/{n} {id}", i + 1));
        }
        Progress::Cycles(c) => {
            in_session = c;
            bar.set_position(done_before + c);
        }
    })?;
    bar.finish_and_clear();
    println!(
        "dataset {} (T{}) in {}: {} sessions, built in {:.1} s, {} features, pos_weight {:.3}",
        manifest.protocol,
        manifest.window,
        args.out.display(),
        manifest.sessions.len(),
        manifest.build_seconds,
        manifest.num_features,
        manifest.pos_weight
    );
    println!(
        "{:<11} {:>7} {:>9} {:>9} {:>22} {:>7} {:>13} {:>22}",
        "split",
        "graphs",
        "nodes",
        "occupied",
        "nodes p5/p50/p95/max",
        "capped",
        "seen by all",
        "occupied: all / fewer"
    );
    for (split, s) in &manifest.splits {
        let [p5, p50, p95, max] = s.nodes_p5_p50_p95_max;
        let (shared_occ, single_occ) = s.occupied_share_shared_and_single();
        println!(
            "{:<11} {:>7} {:>9} {:>8.1}% {:>22} {:>7} {:>12.1}% {:>22}",
            format!("{split:?}").to_lowercase(),
            s.graphs,
            s.nodes,
            100.0 * s.occupied_share(),
            format!("{p5}/{p50}/{p95}/{max}"),
            s.capped,
            100.0 * s.shared_share(),
            format!("{:.1}% / {:.1}%", 100.0 * shared_occ, 100.0 * single_occ)
        );
    }
    Ok(())
}
