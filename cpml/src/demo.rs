//! `cpml demo`: the embedded demo. One process, real Zenoh sessions on loopback: the fusion
//! server (its session listens on `--listen`, so other programs can join the running system)
//! and two robot agents with drifting clocks, each on its own session. Live progress comes
//! from the server's stats queryable, over Zenoh like any client would ask; the summary adds
//! the server's final report; `--json` writes it, `--png` draws the biggest fused frame.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use prost::Message;
use serde::Serialize;

use cpml_endpoint::EndpointArgs;
use cpml_proto::keys::Keys;
use cpml_proto::v1;
use cpml_sim::ClockModel;
use cpml_world::Layout;
use fusion_core::labels::Class;
use fusion_server::config::FusionServerConfig;
use fusion_server::shell::{self, ServerReport};
use robot_agent::agent::{self, unix_now_ns, AgentReport};
use robot_agent::config::{AgentConfig, CodecName};

/// Arguments of `cpml demo`.
#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// How long the agents run, seconds.
    #[arg(long, default_value_t = 20.0)]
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
    /// Architecture of --model.
    #[arg(long, requires = "model", value_parser = clap::builder::ValueParser::new(|s: &str| s.parse::<gnn::Arch>()))]
    model_arch: Option<gnn::Arch>,
    /// Window of --model (the server builds graphs of this window).
    #[arg(long, requires = "model")]
    model_window: Option<usize>,
    /// --model has residual GATv2 convolutions.
    #[arg(long, requires = "model")]
    model_residual: bool,
    /// Run no model (graph summaries only).
    #[arg(long, conflicts_with = "model")]
    no_model: bool,
    /// After the agents stop, keep the server answering map queries for this many seconds
    /// (Ctrl-C ends it early), e.g. to query the final map with `cpml query`.
    #[arg(long, value_name = "SECONDS", default_value_t = 0.0)]
    linger: f64,
}

/// The demo's occupancy results.
#[derive(Debug, Serialize)]
pub struct OccupancySummary {
    model: String,
    frames_published: u64,
    frames_seen_over_zenoh: u64,
    inference_failures: u64,
    /// Cycles the model was too busy to take.
    inference_dropped: u64,
    /// Against the labeller's geometric ground truth, every current-frame voxel.
    online: fusion_core::stats::Confusion,
    precision: f64,
    recall: f64,
    f1: f64,
}

/// Percentiles in microseconds.
#[derive(Debug, Serialize)]
pub struct LatencyUs {
    p50: f64,
    p99: f64,
    max: f64,
    count: u64,
}

impl LatencyUs {
    fn of(p: &fusion_core::stats::Percentiles) -> Self {
        let us = |ns: u64| ns as f64 / 1e3;
        LatencyUs { p50: us(p.p50_ns), p99: us(p.p99_ns), max: us(p.max_ns), count: p.count }
    }
}

/// One robot's line of the summary.
#[derive(Debug, Serialize)]
pub struct RobotSummary {
    id: u32,
    radar_sent: u64,
    pose_sent: u64,
    points_per_frame: f64,
    bytes_per_frame: f64,
    max_publish_lateness_ms: f64,
    clock_offset_ms: f64,
    clock_drift_ppm: f64,
    clock_estimate_error_us: Option<f64>,
    /// Occupancy frames that came back to the robot (downlink).
    occupancy_received: u64,
    /// Sensor capture (newest contributing frame, either robot) → occupancy received here.
    downlink_latency_us: LatencyUs,
    /// Occupied voxels within the robot's downlink radius, per frame received.
    nearby_occupied_per_frame: f64,
}

/// The demo summary (also written by `--json`).
#[derive(Debug, Serialize)]
pub struct DemoSummary {
    seconds: f64,
    layout: String,
    scenario: String,
    seed: u64,
    codec: CodecName,
    listen: Vec<String>,
    robots: Vec<RobotSummary>,
    radar_sent: u64,
    radar_received: u64,
    paired_frames: u64,
    single_robot_cycles: u64,
    late_frames: u64,
    out_of_span: u64,
    cycles: u64,
    graph_summaries_seen_over_zenoh: u64,
    occupancy: Option<OccupancySummary>,
    map: fusion_server::map_service::MapCounts,
    rejected: BTreeMap<String, u64>,
    latency_us: BTreeMap<String, LatencyUs>,
    points_removed: BTreeMap<String, u64>,
    class_share: BTreeMap<String, f64>,
    graph_nodes_p50_p95_max: [u32; 3],
    links: Vec<netem_node::control::NetemStatus>,
    rss_mib_after_2s: Option<f64>,
    rss_mib_at_end: Option<f64>,
    png: Option<PathBuf>,
}

fn rss_mib() -> Option<f64> {
    let statm = std::fs::read_to_string("/proc/self/statm").ok()?;
    let pages: f64 = statm.split_whitespace().nth(1)?.parse().ok()?;
    Some(pages * 4096.0 / (1024.0 * 1024.0))
}

pub async fn run(args: DemoArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.seconds.is_finite() && args.seconds > 0.0, "--seconds must be a positive number");
    anyhow::ensure!(args.linger.is_finite() && args.linger >= 0.0, "--linger must be a number of seconds ≥ 0");
    let keys = Keys::default();
    let layout = Layout::load(&args.session.layout)?;
    let mut server_config = FusionServerConfig { layout: args.session.layout.clone(), ..Default::default() };
    if let Some(file) = &args.model {
        let m = &mut server_config.model;
        m.file = file.display().to_string();
        m.arch = args.model_arch.context("--model needs --model-arch")?.name().to_owned();
        m.window = args.model_window.context("--model needs --model-window")?;
        m.residual = args.model_residual;
        server_config.graph.window = m.window;
    }
    server_config.model.enabled = !args.no_model;
    let core = server_config.core_config()?;
    server_config.model.load(core.graph.window)?;
    let link_profile = args
        .link_profile
        .as_deref()
        .map(netem::profiles::LinkProfile::load)
        .transpose()
        .map_err(|e| anyhow::anyhow!("--link-profile: {e}"))?;
    // with emulated links, the server also listens on the links' transport at the same address
    let mut listen = args.listen.clone();
    let upstream = match &link_profile {
        Some(_) => {
            let host_port = args.listen[0].split_once('/').map(|(_, a)| a.to_owned()).context("--listen")?;
            let endpoint = format!("{}/{host_port}", args.link_transport);
            if !listen.contains(&endpoint) {
                listen.push(endpoint);
            }
            Some(host_port)
        }
        None => None,
    };

    let hub = zenoh::open(EndpointArgs::peer(&listen, &[]).to_zenoh_config()?)
        .await
        .map_err(|e| anyhow::anyhow!("listening on {}: {e}", args.listen.join(",")))?;
    let observer = zenoh::open(EndpointArgs::peer(&[], &args.listen[..1]).to_zenoh_config()?)
        .await
        .map_err(|e| anyhow::anyhow!("observer session: {e}"))?;
    let seen = Arc::new(AtomicU64::new(0));
    let occupancy_seen = Arc::new(AtomicU64::new(0));
    let occupancy_frames = {
        let seen = occupancy_seen.clone();
        observer
            .declare_subscriber(keys.occupancy_frame())
            .callback(move |s| {
                if v1::OccupancyFrame::decode(&*s.payload().to_bytes()).is_ok() {
                    seen.fetch_add(1, Ordering::Relaxed);
                }
            })
            .await
            .map_err(|e| anyhow::anyhow!("subscribing: {e}"))?
    };
    let summaries = {
        let seen = seen.clone();
        observer
            .declare_subscriber(keys.server_graph())
            .callback(move |s| {
                if v1::GraphSummary::decode(&*s.payload().to_bytes()).is_ok() {
                    seen.fetch_add(1, Ordering::Relaxed);
                }
            })
            .await
            .map_err(|e| anyhow::anyhow!("subscribing: {e}"))?
    };
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let stop = |mut rx: tokio::sync::watch::Receiver<bool>| async move {
        let _ = rx.wait_for(|&s| s).await;
    };
    let server = {
        let (hub, config, rx) = (hub.clone(), server_config.clone(), stop_rx.clone());
        tokio::spawn(async move { shell::run(&config, &hub, stop(rx)).await })
    };

    let epoch = unix_now_ns();
    let clocks: BTreeMap<u32, ClockModel> = BTreeMap::from([
        (1, ClockModel { offset_ns: 300_000_000, drift_ppm: 50.0, epoch_ns: epoch }),
        (2, ClockModel { offset_ns: -200_000_000, drift_ppm: -30.0, epoch_ns: epoch }),
    ]);
    let configs: Vec<AgentConfig> = clocks
        .iter()
        .map(|(&id, &clock)| AgentConfig { codec: args.codec, clock, ..args.session.agent(id, epoch, args.seconds) })
        .collect();
    let mut links = Vec::new();
    if let (Some(profile), Some(upstream)) = (&link_profile, &upstream) {
        for c in &configs {
            let config = netem_node::config::LinkConfig {
                name: format!("robot{}", c.id),
                transport: args.link_transport,
                listen: "127.0.0.1:0".into(),
                upstream: upstream.clone(),
                profile: "ideal".into(),
                seed: args.session.seed.wrapping_add(u64::from(c.id)),
            };
            let mut resolved = config.resolve(0)?;
            resolved.profile = profile.clone();
            links.push(Arc::new(netem_node::control::LinkService::start(resolved).context("starting a link")?));
        }
    }
    let link_control = {
        let (links, keys, rx, observer) = (links.clone(), keys.clone(), stop_rx.clone(), observer.clone());
        tokio::spawn(async move { netem_node::control::serve(&observer, &keys, &links, stop(rx)).await })
    };
    let mut sessions = Vec::new();
    for (i, c) in configs.iter().enumerate() {
        c.session_spec()?;
        // behind a link, a client: its traffic cannot go around the link to other peers
        let endpoint = match links.get(i) {
            Some(l) => EndpointArgs::client(&[format!("{}/{}", args.link_transport, l.local_addr())]),
            None => EndpointArgs::peer(&[], &args.listen[..1]),
        };
        let s = zenoh::open(endpoint.to_zenoh_config()?).await.map_err(|e| anyhow::anyhow!("agent session: {e}"))?;
        anyhow::ensure!(
            cpml_endpoint::wait_connected(&s, hub.zid(), Duration::from_secs(5)).await,
            "agent session did not connect to {}",
            args.listen[0]
        );
        sessions.push(s);
    }
    tokio::time::sleep(Duration::from_millis(300)).await; // declarations propagate
    let stop_on_ctrl_c = stop_tx.clone();
    tokio::spawn(async move {
        if tokio::signal::ctrl_c().await.is_ok() {
            let _ = stop_on_ctrl_c.send(true);
        }
    });

    println!(
        "cpml demo: fusion server + 2 robots on {} / {} (seed {}), {} s; other programs can join at {}",
        args.session.layout,
        args.session.scenario,
        args.session.seed,
        args.seconds,
        listen.join(",")
    );
    for l in &links {
        println!(
            "  robot link {}: {} over {} at {} (change it: cpml netem set --link {} PROFILE --connect {})",
            l.name(),
            l.profile().name,
            args.link_transport,
            l.local_addr(),
            l.name(),
            args.listen[0]
        );
    }
    let bar = ProgressBar::new((args.seconds * 10.0) as u64)
        .with_style(ProgressStyle::with_template("{bar:30} {elapsed:>4} {msg}").context("progress style")?);
    let started = Instant::now();
    let mut rss_after_2s = None;
    let progress = async {
        loop {
            tokio::time::sleep(Duration::from_millis(500)).await;
            bar.set_position((started.elapsed().as_secs_f64() * 10.0) as u64);
            if rss_after_2s.is_none() && started.elapsed() > Duration::from_secs(2) {
                rss_after_2s = rss_mib();
            }
            if let Ok(s) = fusion_server::client::query_stats(&observer, &keys, Duration::from_millis(500)).await {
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
    };
    // each agent on its own task, as if it were its own process
    let tasks: Vec<_> = configs
        .iter()
        .cloned()
        .zip(sessions.iter().cloned())
        .map(|(c, s)| {
            let rx = stop_rx.clone();
            tokio::spawn(async move { agent::run(&c, &s, stop(rx)).await })
        })
        .collect();
    let run_agents = async {
        let mut reports = Vec::new();
        for t in tasks {
            reports.push(t.await);
        }
        reports
    };
    let results = tokio::select! {
        r = run_agents => r,
        _ = progress => unreachable!("the progress loop never ends"),
    };
    let mut agents: Vec<AgentReport> = Vec::new();
    for r in results {
        agents.push(r.context("agent task")??);
    }
    tokio::time::sleep(Duration::from_millis(200)).await; // the last frames' deadlines
    if args.linger > 0.0 {
        bar.suspend(|| {
            println!(
                "agents done; the occupancy map stays up for {} s at {} (e.g. cpml query map --connect {}), Ctrl-C ends it",
                args.linger, args.listen[0], args.listen[0]
            )
        });
        let mut stopped = stop_rx.clone();
        tokio::select! {
            _ = tokio::time::sleep(Duration::from_secs_f64(args.linger)) => {}
            _ = stopped.wait_for(|&s| s) => {}
        }
    }
    let _ = stop_tx.send(true);
    let report = server.await.context("server task")??;
    link_control.await.context("link control task")??;
    bar.finish_and_clear();
    let rss_end = rss_mib();
    let seen_over_zenoh = seen.load(Ordering::Relaxed);

    let png = if args.no_png {
        None
    } else if let Some(cycle) = &report.snapshot {
        crate::plot::fused_frame_png(&args.png, &layout, cycle)?;
        Some(args.png.clone())
    } else {
        None
    };
    let mut summary = summarise(&args, &clocks, &agents, &report, seen_over_zenoh, rss_after_2s, rss_end, png);
    summary.occupancy = report.model.as_ref().map(|model| OccupancySummary {
        model: model.clone(),
        frames_published: report.occupancy_published,
        frames_seen_over_zenoh: occupancy_seen.load(Ordering::Relaxed),
        inference_failures: report.inference_failures,
        inference_dropped: report.inference_dropped,
        online: report.online,
        precision: report.online.precision(),
        recall: report.online.recall(),
        f1: report.online.f1(),
    });
    summary.links = links.iter().map(|l| l.status()).collect();
    print_summary(&summary);
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&summary)?)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("summary written to {}", path.display());
    }
    drop((summaries, occupancy_frames));
    for s in sessions {
        s.close().await.map_err(|e| anyhow::anyhow!("closing: {e}"))?;
    }
    observer.close().await.map_err(|e| anyhow::anyhow!("closing: {e}"))?;
    hub.close().await.map_err(|e| anyhow::anyhow!("closing: {e}"))?;
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn summarise(
    args: &DemoArgs,
    clocks: &BTreeMap<u32, ClockModel>,
    agents: &[AgentReport],
    report: &ServerReport,
    seen: u64,
    rss_after_2s: Option<f64>,
    rss_end: Option<f64>,
    png: Option<PathBuf>,
) -> DemoSummary {
    let now = unix_now_ns();
    let robots = agents
        .iter()
        .map(|r| {
            let clock = clocks.get(&r.robot_id).copied().unwrap_or_default();
            let frames = r.radar_frames.max(1) as f64;
            RobotSummary {
                id: r.robot_id,
                radar_sent: r.radar_frames,
                pose_sent: r.poses,
                points_per_frame: r.radar_points as f64 / frames,
                bytes_per_frame: r.radar_bytes as f64 / frames,
                max_publish_lateness_ms: r.max_lateness.as_secs_f64() * 1e3,
                clock_offset_ms: clock.offset_ns as f64 / 1e6,
                clock_drift_ppm: clock.drift_ppm,
                clock_estimate_error_us: report
                    .clocks
                    .get(&r.robot_id)
                    .map(|(offset, _, _)| (offset - (clock.local_ns(now) - now) as f64) / 1e3),
                occupancy_received: r.downlink.frames,
                downlink_latency_us: LatencyUs::of(&r.downlink.latency),
                nearby_occupied_per_frame: r.downlink.nearby_occupied as f64 / r.downlink.frames.max(1) as f64,
            }
        })
        .collect();
    let c = &report.counters;
    let kept: u64 = c.class_points.iter().sum();
    let mut nodes = report.nodes.clone();
    nodes.sort_unstable();
    let at = |q| fusion_core::stats::quantile_floor(&nodes, q).unwrap_or(0);
    let mut points_removed: BTreeMap<String, u64> =
        c.filter_removed.iter().map(|(k, v)| ((*k).to_owned(), *v)).collect();
    points_removed.insert("self_detection".into(), c.self_detections);
    DemoSummary {
        seconds: args.seconds,
        layout: args.session.layout.clone(),
        scenario: args.session.scenario.to_string(),
        seed: args.session.seed,
        codec: args.codec,
        listen: args.listen.clone(),
        robots,
        radar_sent: agents.iter().map(|a| a.radar_frames).sum(),
        radar_received: c.radar_frames,
        paired_frames: report.pairing.paired_frames,
        single_robot_cycles: report.pairing.single_sets,
        late_frames: report.pairing.late,
        out_of_span: c.out_of_span,
        cycles: c.cycles,
        graph_summaries_seen_over_zenoh: seen,
        occupancy: None,
        map: report.map,
        rejected: c.rejected.iter().map(|(k, v)| ((*k).to_owned(), *v)).collect(),
        latency_us: report.latency.iter().map(|(k, p)| ((*k).to_owned(), LatencyUs::of(p))).collect(),
        points_removed,
        class_share: Class::ALL
            .iter()
            .map(|cl| (cl.name().to_owned(), c.class_points[*cl as usize] as f64 / kept.max(1) as f64))
            .collect(),
        graph_nodes_p50_p95_max: [at(0.5), at(0.95), at(1.0)],
        links: Vec::new(),
        rss_mib_after_2s: rss_after_2s,
        rss_mib_at_end: rss_end,
        png,
    }
}

fn print_summary(s: &DemoSummary) {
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
    }
    let m = &s.map;
    println!(
        "occupancy map: {} frames integrated ({} refused), {} voxels, {} queries answered, {} refused",
        m.frames, m.rejected_frames, m.voxels, m.queries, m.query_errors
    );
    if let (Some(a), Some(b)) = (s.rss_mib_after_2s, s.rss_mib_at_end) {
        println!("resident memory: {a:.1} MiB after 2 s, {b:.1} MiB at the end");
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
