//! `cpml demo`: the embedded demo. One process, real Zenoh sessions on loopback: the fusion
//! server (its session listens on `--listen`, so other programs can join the running system)
//! and two robot agents with drifting clocks, each on its own session, optionally each behind
//! an emulated link — a `cpml_system::System`. Live progress comes from the server's stats
//! queryable, over Zenoh like any client would ask; the summary adds the server's final
//! report; `--json` writes it, `--png` draws the biggest fused frame.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};

use cpml_proto::keys::Keys;
use cpml_sim::ClockModel;
use cpml_system::summary::{resident_mib, summarise, DemoRun, DemoSummary};
use cpml_system::sweep::metrics::ClockWatch;
use cpml_system::{LinkSpec, Network, RunningSystem, System, SystemSpec};
use cpml_world::Layout;
use fusion_core::graph::FeatureSet;
use fusion_server::config::FusionServerConfig;
use robot_agent::config::{AgentConfig, CodecName};

/// Arguments of `cpml demo`.
#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// How long the agents run, seconds.
    #[arg(long, default_value_t = 20.0, allow_negative_numbers = true)]
    seconds: f64,
    #[command(flatten)]
    session: crate::session_args::SessionArgs,
    /// Point codec the agents use.
    #[arg(long, value_enum, default_value = "quant-delta-rice")]
    codec: CodecName,
    /// Endpoints the server's session listens on, so other Zenoh programs can join (comma-separated).
    #[arg(short = 'l', long, default_value = "tcp/127.0.0.1:7447", value_delimiter = ',')]
    listen: Vec<String>,
    /// Also write the summary as JSON (fields documented in README.md).
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
    /// Draw the fused frame with the most voxels (points by label and its voxel graph).
    #[arg(long, value_name = "FILE", default_value = "cpml-demo-frame.png")]
    png: PathBuf,
    /// Do not draw the PNG.
    #[arg(long)]
    no_png: bool,
    /// Put each robot behind an emulated link with this profile (a shipped name such as
    /// 5g-urllc, or a profile file); controllable while the demo runs (`cpml netem`).
    #[arg(long, value_name = "PROFILE")]
    link_profile: Option<String>,
    /// Transport of the emulated links.
    #[arg(long, default_value = "udp")]
    link_transport: netem::proxy::Transport,
    /// Occupancy model file (.safetensors) instead of the shipped one.
    #[arg(long, value_name = "FILE")]
    model: Option<PathBuf>,
    /// What --model is (with --model-window): a check on what the file says it is, or, for a
    /// file that does not say (older builds, PyG), its architecture.
    #[arg(long, requires = "model", value_parser = clap::builder::ValueParser::new(|s: &str| s.parse::<gnn::Arch>()))]
    model_arch: Option<gnn::Arch>,
    /// Window of --model (with --model-arch); the server builds graphs of the model's window.
    #[arg(long, requires = "model")]
    model_window: Option<usize>,
    /// --model has residual GATv2 convolutions (with --model-arch and --model-window).
    #[arg(long, requires = "model")]
    model_residual: bool,
    /// Graph edges of --model, complete, knn:K or radius:R[:K] (with --model-arch and --model-window).
    #[arg(long, requires = "model", value_parser = clap::builder::ValueParser::new(|s: &str| s.parse::<gnn::Edges>()))]
    model_edges: Option<gnn::Edges>,
    /// --model takes edge offsets (with --model-edges knn:K or radius:R).
    #[arg(long, requires = "model")]
    model_edge_offsets: bool,
    /// Run no model (graph summaries only).
    #[arg(long, conflicts_with = "model")]
    no_model: bool,
    /// After the agents stop, keep the server answering map queries for this many seconds
    /// (Ctrl-C ends it early), e.g. to query the final map with `cpml query`.
    #[arg(long, value_name = "SECONDS", default_value_t = 0.0, allow_negative_numbers = true)]
    linger: f64,
}

/// The server's configuration for the demo's flags. A fleet of other than two robots gets the
/// robot-count-free features and the model shipped for them (or `--model`, trained on them);
/// a `--model` trained on those features gets them for two robots too.
fn server_config(args: &DemoArgs) -> anyhow::Result<FusionServerConfig> {
    let robots = args.session.robots;
    let mut config = FusionServerConfig {
        layout: args.session.layout.clone(),
        robots: (1..=robots).collect(),
        ..Default::default()
    };
    config.graph.features = FeatureSet::shipped_for(robots as usize);
    if let Some(file) = &args.model {
        let m = &mut config.model;
        m.file = file.display().to_string();
        m.arch = args.model_arch.map(|a| a.name().to_owned());
        m.window = args.model_window;
        m.residual = args.model_residual.then_some(true);
        m.edges = args.model_edges.map(|e| e.to_string());
        m.edge_offsets = args.model_edge_offsets.then_some(true);
    }
    config.model.enabled &= !args.no_model;
    // the graphs are of the model's window, and of its features when the file was trained on
    // the fleet ones (the demo has no graph.features to set)
    if let Some((spec, stored)) = config.model.spec(config.graph.features).context("--model")? {
        config.graph.window = spec.window;
        let fleet = FeatureSet::Fleet.model_name(robots as usize);
        if stored.is_some_and(|s| s.features == fleet) {
            config.graph.features = FeatureSet::Fleet;
        }
    }
    let core = config.core_config()?;
    config.model.load(&core.graph, core.robots.len())?; // a bad model file fails before anything starts
    Ok(config)
}

pub async fn run(args: DemoArgs) -> anyhow::Result<()> {
    // checked here, not by clap: `--seconds -1` must reach this message, not a flag error
    anyhow::ensure!(args.seconds.is_finite() && args.seconds > 0.0, "--seconds must be a positive number");
    anyhow::ensure!(args.linger.is_finite() && args.linger >= 0.0, "--linger must be a number of seconds ≥ 0");
    let layout = Layout::load(&args.session.layout)?;
    let server = server_config(&args)?;
    let links = match &args.link_profile {
        Some(name) => Some(LinkSpec {
            robots: Vec::new(),
            transport: args.link_transport,
            profile: netem::profiles::LinkProfile::load(name).map_err(|e| anyhow::anyhow!("--link-profile: {e}"))?,
            seed: args.session.seed,
            scheduling: Default::default(),
        }),
        None => None,
    };
    let clocks: BTreeMap<u32, ClockModel> =
        (1..=args.session.robots).map(|id| (id, ClockModel::of_robot(id))).collect();
    let agents: Vec<AgentConfig> = clocks
        .iter()
        .map(|(&id, &clock)| AgentConfig { codec: args.codec, clock, ..args.session.agent(id, 0, args.seconds) })
        .collect();
    let spec = SystemSpec {
        server,
        agents,
        network: Network::Hub { listen: args.listen.clone() },
        links,
        record_arrivals: false,
        more_servers: Vec::new(),
    };
    let mut system = System::start(spec).await.with_context(|| format!("starting on {}", args.listen.join(",")))?;
    system.shutdown().trigger_on_signals();
    let clock_watch = ClockWatch::start();
    print_banner(&args, &system);

    let bar = ProgressBar::new((args.seconds * 10.0) as u64)
        .with_style(ProgressStyle::with_template("{bar:30} {elapsed:>4} {msg}").context("progress style")?);
    // resident memory 2 s in and halfway through the run
    let mut rss = [None, None];
    let (hub, keys) = (system.hub().clone(), system.keys().clone());
    let agents_done = tokio::select! {
        r = system.wait_agents() => r.map(|_| ()),
        _ = progress(&hub, &keys, &bar, args.seconds, &mut rss) => unreachable!("the progress loop never ends"),
    };
    if let Err(e) = agents_done {
        let _ = system.stop().await;
        return Err(e.into());
    }
    tokio::time::sleep(Duration::from_millis(200)).await; // the last frames' deadlines
    let clock_slew_ppm = clock_watch.slew_ppm();
    if args.linger > 0.0 && !system.shutdown().is_triggered() {
        bar.suspend(|| {
            println!(
                "agents done; the occupancy map stays up for {} s at {} (e.g. cpml query --connect {} --no-multicast-scouting), Ctrl-C ends it",
                args.linger,
                system.endpoint(),
                system.endpoint()
            )
        });
        tokio::select! {
            _ = tokio::time::sleep(Duration::from_secs_f64(args.linger)) => {}
            _ = system.shutdown().signal() => {}
        }
    }
    let listen = system.listen().to_vec();
    let report = system.stop().await?;
    bar.finish_and_clear();
    let rss_end = resident_mib();
    let png = match (&report.server.snapshot, args.no_png) {
        (Some(cycle), false) => {
            cpml_plots::fused_frame_png(&args.png, &layout, cycle)?;
            Some(args.png.clone())
        }
        _ => None,
    };
    let run = DemoRun {
        seconds: args.seconds,
        layout: args.session.layout.clone(),
        scenario: args.session.scenario.to_string(),
        seed: args.session.seed,
        codec: args.codec,
        listen,
        clock_slew_ppm,
    };
    // the system started the clocks' drift at its start
    let clocks = clocks.into_iter().map(|(id, c)| (id, ClockModel { epoch_ns: report.epoch_ns, ..c })).collect();
    let summary = summarise(run, &clocks, &report, [rss[0], rss[1], rss_end], png);
    print_summary(&summary);
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&summary)?)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("summary written to {}", path.display());
    }
    Ok(())
}

fn print_banner(args: &DemoArgs, system: &RunningSystem) {
    println!(
        "cpml demo: fusion server + {} robots on {} / {} (seed {}), {} s; other programs can join at {}",
        args.session.robots,
        args.session.layout,
        args.session.scenario,
        args.session.seed,
        args.seconds,
        system.listen().join(",")
    );
    for l in system.links() {
        println!(
            "  robot link {}: {} over {} at {} (change it: cpml netem set --link {} PROFILE --connect {})",
            l.name(),
            l.profile().name,
            args.link_transport,
            l.local_addr(),
            l.name(),
            system.endpoint()
        );
    }
}

/// Shows the server's counters on the bar every half second, from its stats queryable.
async fn progress(hub: &zenoh::Session, keys: &Keys, bar: &ProgressBar, seconds: f64, rss: &mut [Option<f64>; 2]) {
    let started = Instant::now();
    loop {
        tokio::time::sleep(Duration::from_millis(500)).await;
        bar.set_position((started.elapsed().as_secs_f64() * 10.0) as u64);
        for (sample, after_s) in rss.iter_mut().zip([2.0, seconds / 2.0]) {
            if sample.is_none() && started.elapsed().as_secs_f64() > after_s {
                *sample = resident_mib();
            }
        }
        let Ok(s) = fusion_server::client::query_stats(hub, keys, Duration::from_millis(500)).await else {
            continue;
        };
        let c = |k: &str| s.counters.get(k).copied().unwrap_or(0);
        let e2e = s.latency.iter().find(|l| l.stage == "end_to_end").map_or(0, |l| l.p50_ns / 1000);
        bar.set_message(format!(
            "frames {} · paired {} · cycles {} · rejected {} · end-to-end p50 {e2e} µs",
            c("radar_frames"),
            c("paired_frames"),
            c("cycles"),
            s.rejected.values().sum::<u64>()
        ));
    }
}

fn print_summary(s: &DemoSummary) {
    if s.run.clock_slew_ppm.abs() > ClockWatch::FLAG_PPM {
        println!(
            "warning: the wall clock ran {:+.0} ppm against the monotonic clock during the run (a time daemon slewing it): the latency figures below drift by that rate",
            s.run.clock_slew_ppm
        );
    }
    println!(
        "{:<6} {:>11} {:>10} {:>8} {:>10} {:>12} {:>22}",
        "robot", "radar sent", "poses sent", "pts/fr", "bytes/fr", "lateness ms", "clock est. error µs"
    );
    for r in &s.robots {
        println!(
            "{:<6} {:>11} {:>10} {:>8.1} {:>10.0} {:>12.3} {:>22}",
            r.id,
            r.radar_sent,
            r.pose_sent,
            r.points_per_frame,
            r.bytes_per_frame,
            r.max_publish_lateness_ms,
            r.clock_estimate_error_us.map_or("-".into(), |e| format!("{e:.1}"))
        );
    }
    println!(
        "server: {} of {} frames received, {} paired ({:.2} %), {} cycles ({} single-robot, {} late, {} without pose), rejected {:?}",
        s.radar_received,
        s.radar_sent,
        s.paired_frames,
        100.0 * s.paired_frames as f64 / s.radar_received.max(1) as f64,
        s.cycles,
        s.single_robot_cycles,
        s.late_frames,
        s.out_of_span,
        s.rejected
    );
    println!(
        "sets: {:.1} % held every live robot, {:.1} % of the live robots per set on average",
        100.0 * s.complete_set_share,
        100.0 * s.set_completeness
    );
    println!("{:<16} {:>10} {:>10} {:>10}", "latency µs", "p50", "p99", "max");
    for (stage, l) in &s.latency_us {
        println!("{stage:<16} {:>10.1} {:>10.1} {:>10.1}", l.p50, l.p99, l.max);
    }
    let removed: Vec<String> = s.points_removed.iter().map(|(k, v)| format!("{k} {v}")).collect();
    println!("points removed: {}", removed.join(", "));
    let shares: Vec<String> = s.class_share.iter().map(|(k, v)| format!("{k} {:.1} %", v * 100.0)).collect();
    println!("kept points by class: {}", shares.join(", "));
    let [p50, p95, max] = s.graph_nodes_p50_p95_max;
    println!(
        "graph nodes per cycle: p50 {p50}, p95 {p95}, max {max}; graph summaries seen over Zenoh: {}",
        s.graph_summaries_seen_over_zenoh
    );
    if let Some(o) = &s.occupancy {
        let l =
            |k: &str| s.latency_us.get(k).map_or("-".into(), |l| format!("{:.2} / {:.2} ms", l.p50 / 1e3, l.p99 / 1e3));
        println!(
            "occupancy: {}: {} frames published, {} seen over Zenoh; online vs geometric ground truth: precision {:.3}, recall {:.3}, F1 {:.3}",
            o.model, o.frames_published, o.frames_seen_over_zenoh, o.precision, o.recall, o.f1
        );
        println!(
            "  inference p50 / p99 {}; end-to-end (sensor timestamp → occupancy published) p50 / p99 {}",
            l("inference"),
            l("end_to_end")
        );
    }
    for r in &s.robots {
        let l = &r.downlink_latency_us;
        println!(
            "  downlink to robot {}: {} frames; sensor capture → occupancy received at the robot p50 / p99 {:.2} / {:.2} ms; {:.1} occupied voxels nearby per frame",
            r.id,
            r.occupancy_received,
            l.p50 / 1e3,
            l.p99 / 1e3,
            r.nearby_occupied_per_frame
        );
        if let (Some(now), Some(then)) = (r.held_precision_now, r.held_precision_at_capture) {
            println!(
                "    what robot {} held nearby at its radar instants: age p50 / p99 {:.1} / {:.1} ms; occupied now {:.3}, at capture {:.3}",
                r.id,
                r.held_age_us.p50 / 1e3,
                r.held_age_us.p99 / 1e3,
                now,
                then
            );
        }
    }
    let m = &s.map;
    println!(
        "occupancy map: {} frames integrated ({} refused), {} voxels, {} queries answered, {} refused",
        m.frames, m.rejected_frames, m.voxels, m.queries, m.query_errors
    );
    if let (Some(a), Some(h), Some(b)) = (s.rss_mib_after_2s, s.rss_mib_at_half, s.rss_mib_at_end) {
        println!("resident memory: {a:.1} MiB after 2 s, {h:.1} MiB halfway, {b:.1} MiB at the end");
    }
    for l in &s.links {
        let (up, down) = (&l.stats.uplink.link, &l.stats.downlink.link);
        println!(
            "link {} ({}, {}): uplink {} sent / {} delivered / {} lost, downlink {} / {} / {}",
            l.link,
            l.transport,
            l.profile,
            up.sent,
            up.delivered,
            up.lost + up.harq_losses,
            down.sent,
            down.delivered,
            down.lost + down.harq_losses
        );
    }
    if let Some(p) = &s.png {
        println!("fused frame drawn to {}", p.display());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        demo: DemoArgs,
    }

    fn config(flags: &[&str]) -> anyhow::Result<FusionServerConfig> {
        server_config(&Cli::try_parse_from(std::iter::once("demo").chain(flags.iter().copied()))?.demo)
    }

    #[test]
    fn a_model_trained_on_fleet_features_gets_them_for_two_robots_too() {
        let dir = std::env::temp_dir().join(format!("cpml-demo-features-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (fleet, two_robot) = (dir.join("fleet.safetensors"), dir.join("two-robot.safetensors"));
        std::fs::write(&fleet, fusion_server::occupancy::SHIPPED_FLEET_MODEL).unwrap();
        std::fs::write(&two_robot, fusion_server::occupancy::SHIPPED_MODEL).unwrap();
        let path = |p: &std::path::Path| p.display().to_string();
        assert_eq!(config(&["--robots", "2"]).unwrap().graph.features, FeatureSet::PerRobot);
        let c = config(&["--robots", "2", "--model", &path(&fleet)]).unwrap();
        assert_eq!(c.graph.features, FeatureSet::Fleet);
        assert_eq!(
            config(&["--robots", "2", "--model", &path(&two_robot)]).unwrap().graph.features,
            FeatureSet::PerRobot
        );
        // a per-robot file cannot serve four robots: refused before anything starts
        let e = format!("{:#}", config(&["--robots", "4", "--model", &path(&two_robot)]).unwrap_err());
        assert!(e.contains("spec-5.5-two-robot"), "{e}");
        let e = format!("{:#}", config(&["--robots", "2", "--model", &path(&dir.join("missing"))]).unwrap_err());
        assert!(e.contains("missing"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
