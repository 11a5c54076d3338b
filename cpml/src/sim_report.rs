//! `cpml sim-report`: simulates sessions without the network and summarises the radar output.

use std::path::PathBuf;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};

use cpml_sim::{RealismReport, Session, SessionSpec, SimulatedFrame};
use cpml_world::{Layout, Scenario};

/// Arguments of `cpml sim-report`.
#[derive(Debug, clap::Args)]
pub struct SimReportArgs {
    /// Layouts to simulate (repeatable; default: the three shipped ones).
    #[arg(long)]
    layout: Vec<String>,
    /// Scenarios to simulate (repeatable; default: all seven).
    #[arg(long)]
    scenario: Vec<Scenario>,
    /// Base seed; session i uses seed + i.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Seconds simulated per session and robot.
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Also write the report as JSON.
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
}

pub fn run(args: SimReportArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.seconds.is_finite() && args.seconds > 0.0, "--seconds must be a positive number");
    let layouts: Vec<String> =
        if args.layout.is_empty() { Layout::builtin_names().map(str::to_owned).collect() } else { args.layout.clone() };
    let scenarios = if args.scenario.is_empty() { Scenario::ALL.to_vec() } else { args.scenario.clone() };
    let sessions = layouts.len() * scenarios.len();
    let bar = ProgressBar::new(sessions as u64).with_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} sessions {msg} [{elapsed}]").context("progress style")?,
    );
    let mut frames: Vec<SimulatedFrame> = Vec::new();
    let mut i = 0u64;
    for name in &layouts {
        let layout = Layout::load(name)?;
        for &scenario in &scenarios {
            bar.set_message(format!("{name}/{scenario}"));
            let session = Session::new(SessionSpec::new(layout.clone(), scenario, args.seed + i))
                .with_context(|| format!("setting up {name}/{scenario}"))?;
            for id in session.robot_ids() {
                let n = session.first_frame_at_or_after(id, args.seconds);
                frames.extend((0..n).map(|k| session.radar_frame(id, k)));
            }
            i += 1;
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    let report = RealismReport::from_frames(&frames, Default::default());
    println!(
        "simulated radar, {} layout(s) × {} scenario(s), {} s per robot",
        layouts.len(),
        scenarios.len(),
        args.seconds
    );
    print!("{report}");
    println!(
        "(threshold filters of SPEC §5.3: arena box, SNR ≥ 5 dB, height 0.05–2.5 m, FoV ±60°; no outlier removal)"
    );
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&report)?;
        std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
