//! `cpml sweep`: the live system (two agents → one netem link each → fusion server) under each
//! network condition of a grid, with a report.
//!
//! Every point gets a fresh system: a server session listening on TCP and UDP, one netem link
//! per robot (started ideal so the sessions connect, then switched to the point's profile over
//! Zenoh, as a deployed system would be), and agents whose clocks are exact, so sensor time is
//! comparable with arrival time without the clock estimator's error. An observer on the
//! server's session records every radar frame, pose and cycle summary with its arrival time;
//! [`crate::sweep_metrics`] turns that into the figures. Points run one after another.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use prost::Message;
use serde::Serialize;

use cpml_endpoint::EndpointArgs;
use cpml_proto::keys::Keys;
use cpml_proto::v1;
use fusion_server::config::FusionServerConfig;
use netem::profile::Loss;
use netem::profiles::LinkProfile;
use netem::proxy::Transport;
use netem::stream::StreamLink;
use netem_node::config::LinkConfig;
use netem_node::control::{self, LinkService, NetemStatus};
use robot_agent::agent::{self, unix_now_ns};

use crate::sweep_metrics::{measure, model_latency, Arrival, CycleSeen, LatencyMs, Observation, PointMetrics};

/// Arguments of `cpml sweep`.
#[derive(Debug, clap::Args)]
pub struct SweepArgs {
    /// Link profiles (shipped names or files), comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "ideal,6g-hrllc,5g-urllc,5g-embb,wifi6,wifi6-congested,lte")]
    profiles: Vec<String>,
    /// Transports, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "udp,tcp")]
    transports: Vec<Transport>,
    /// Grid over the uplink base delay, ms (replaces each profile's), comma-separated.
    #[arg(long, value_delimiter = ',')]
    delay_ms: Vec<f64>,
    /// Grid over uplink Bernoulli loss (replaces each profile's loss model), comma-separated.
    #[arg(long, value_delimiter = ',')]
    loss: Vec<f64>,
    /// Measured seconds per point.
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Seconds at each point's start left out of the figures.
    #[arg(long, default_value_t = 1.0)]
    warmup_s: f64,
    /// Deadline budgets, ms, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,10,25,50")]
    budgets_ms: Vec<f64>,
    /// Layout, scenario and seed (also the links' seed).
    #[command(flatten)]
    session: crate::session_args::SessionArgs,
    /// Simulated messages per point for the link model's own tail (p99.999).
    #[arg(long, default_value_t = 1_000_000)]
    model_messages: usize,
    /// Output directory (sweep.csv, sweep.json, PNG plots).
    #[arg(long, default_value = "sweep-results")]
    out: PathBuf,
    /// Drive a deployed system (netem links, server, agents already running) over Zenoh
    /// instead of starting one per point: set each link's profile, observe, read the stats.
    #[arg(long)]
    deployed: bool,
    /// With --deployed: the links to reconfigure (names in the netem service's config).
    #[arg(long, value_delimiter = ',', default_value = "robot1,robot2")]
    links: Vec<String>,
    /// With --deployed: how to reach the system.
    #[command(flatten)]
    client: crate::client_args::ClientArgs,
}

/// One point of the grid.
#[derive(Debug, Clone, Serialize)]
pub struct Condition {
    /// Profile name.
    pub profile: String,
    /// Transport.
    pub transport: Transport,
    /// Uplink delay override, ms.
    pub delay_ms: Option<f64>,
    /// Uplink loss override.
    pub loss: Option<f64>,
}

impl Condition {
    /// A short label without the transport, e.g. `wifi6` or `wifi6 d5 l0.01`.
    pub fn label(&self) -> String {
        let mut s = self.profile.clone();
        if let Some(d) = self.delay_ms {
            s += &format!(" d{d}");
        }
        if let Some(l) = self.loss {
            s += &format!(" l{l}");
        }
        s
    }
}

/// The link model's own latency for the point's radar frames, simulated.
#[derive(Debug, Clone, Serialize)]
pub struct ModelTail {
    /// Messages simulated.
    pub messages: usize,
    /// One-way latency.
    pub latency: LatencyMs,
    /// Loss ratio (UDP; 0 for TCP, which re-sends).
    pub loss: f64,
}

/// One point's result.
#[derive(Debug, Clone, Serialize)]
pub struct PointResult {
    /// The condition.
    pub condition: Condition,
    /// What the live run measured.
    pub live: PointMetrics,
    /// The link model's tail for this traffic.
    pub model: ModelTail,
    /// The links' own counters at the end (robot 1, robot 2).
    pub links: Vec<NetemStatus>,
    /// Occupancy F1 against ground truth (needs the GNN; not yet measured).
    pub occupancy_f1: Option<f64>,
    /// Sorted uplink radar latencies, ms, thinned to ≤ 400 points, for CDF plots.
    pub uplink_cdf_ms: Vec<f64>,
}

/// The whole sweep (sweep.json).
#[derive(Debug, Serialize)]
pub struct SweepReport {
    /// When it ran (Unix s).
    pub unix_time_s: i64,
    /// Measured seconds per point.
    pub seconds: f64,
    /// Budgets, ms.
    pub budgets_ms: Vec<f64>,
    /// Layout and scenario.
    pub layout: String,
    /// Scenario.
    pub scenario: String,
    /// Points.
    pub points: Vec<PointResult>,
}

fn grid(args: &SweepArgs) -> anyhow::Result<Vec<(Condition, LinkProfile)>> {
    let delays: Vec<Option<f64>> =
        if args.delay_ms.is_empty() { vec![None] } else { args.delay_ms.iter().copied().map(Some).collect() };
    let losses: Vec<Option<f64>> =
        if args.loss.is_empty() { vec![None] } else { args.loss.iter().copied().map(Some).collect() };
    let mut points = Vec::new();
    for name in &args.profiles {
        let base = LinkProfile::load(name).map_err(anyhow::Error::msg).context("--profiles")?;
        for &transport in &args.transports {
            for &delay_ms in &delays {
                for &loss in &losses {
                    let mut p = base.clone();
                    if let Some(d) = delay_ms {
                        p.uplink.delay_ms = d;
                    }
                    if let Some(l) = loss {
                        p.uplink.loss = Loss::Bernoulli { p: l };
                    }
                    p.uplink.validate().map_err(|e| anyhow::anyhow!("--delay-ms / --loss: uplink.{e}"))?;
                    let condition = Condition { profile: base.name.clone(), transport, delay_ms, loss };
                    points.push((condition, p));
                }
            }
        }
    }
    Ok(points)
}

fn thin(sorted: &[f64], max: usize) -> Vec<f64> {
    if sorted.len() <= max {
        return sorted.to_vec();
    }
    (0..max).map(|i| sorted[i * (sorted.len() - 1) / (max - 1)]).collect()
}

pub async fn run(args: SweepArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.seconds.is_finite() && args.seconds > 0.0, "--seconds must be a positive number");
    anyhow::ensure!(args.warmup_s.is_finite() && args.warmup_s >= 0.0, "--warmup-s must be a non-negative number");
    anyhow::ensure!(
        !args.budgets_ms.is_empty() && args.budgets_ms.iter().all(|b| b.is_finite() && *b > 0.0),
        "--budgets-ms must be positive numbers"
    );
    anyhow::ensure!(args.model_messages >= 1000, "--model-messages must be at least 1000");
    cpml_world::Layout::load(&args.session.layout)?;
    let mut points = grid(&args)?;
    if args.deployed {
        // the deployment fixes the transport: one point per profile
        points.dedup_by(|a, b| a.0.label() == b.0.label());
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let per_point_s = args.seconds + args.warmup_s + 3.0;
    println!(
        "cpml sweep: {} points × {:.0} s (about {:.0} min); results in {}",
        points.len(),
        args.seconds + args.warmup_s,
        points.len() as f64 * per_point_s / 60.0,
        args.out.display()
    );
    let bar = ProgressBar::new(points.len() as u64 * 100).with_style(
        ProgressStyle::with_template("{bar:30} {pos:>5}/{len} {elapsed:>4} eta {eta} {msg}")
            .context("progress style")?,
    );
    // a deployed system: one session, the links' transports are what they are
    let deployed = match args.deployed {
        false => None,
        true => {
            let (keys, session, timeout) = args.client.open().await?;
            // a new session learns the system's queryables a moment after it connects: retry
            // for the timeout before calling a link or the server missing
            let deadline = tokio::time::Instant::now() + timeout;
            let retry = Duration::from_millis(250);
            let mut transport = None;
            for l in &args.links {
                let status = loop {
                    match control::status(&session, &keys, l, retry).await {
                        Ok(s) => break s,
                        Err(_) if tokio::time::Instant::now() < deadline => {}
                        Err(e) => return Err(e).context("--links"),
                    }
                };
                transport = Some(status.transport);
            }
            while let Err(e) = fusion_server::client::query_stats(&session, &keys, retry).await {
                anyhow::ensure!(tokio::time::Instant::now() < deadline, "the deployed server: {e}");
            }
            let observer = Observer::declare(&session, &keys).await?;
            Some((session, observer, transport.context("--links is empty")?))
        }
    };
    let mut results = Vec::new();
    for (i, (condition, profile)) in points.iter().enumerate() {
        let mut condition = condition.clone();
        if let Some((_, _, transport)) = &deployed {
            condition.transport = *transport;
        }
        bar.set_message(format!("{} over {}", condition.label(), condition.transport));
        let base = i as u64 * 100;
        let r = match &deployed {
            Some((session, observer, _)) => {
                run_deployed_point(&args, session, observer, &condition, profile, &bar, base).await
            }
            None => run_point(&args, &condition, profile, &bar, base).await,
        }
        .with_context(|| format!("point {} over {}", condition.label(), condition.transport))?;
        if bar.is_hidden() {
            println!("{}", one_line(&r)); // no terminal: plain lines for logs
        } else {
            bar.println(one_line(&r));
        }
        results.push(r);
        bar.set_position((i as u64 + 1) * 100);
    }
    bar.finish_and_clear();
    if let Some((session, observer, _)) = deployed {
        drop(observer);
        crate::client_args::close(session).await?;
    }
    let report = SweepReport {
        unix_time_s: unix_now_ns() / 1_000_000_000,
        seconds: args.seconds,
        budgets_ms: args.budgets_ms.clone(),
        layout: args.session.layout.clone(),
        scenario: args.session.scenario.to_string(),
        points: results,
    };
    let json = args.out.join("sweep.json");
    std::fs::write(&json, serde_json::to_string_pretty(&report)?)
        .with_context(|| format!("writing {}", json.display()))?;
    let csv = args.out.join("sweep.csv");
    std::fs::write(&csv, to_csv(&report)).with_context(|| format!("writing {}", csv.display()))?;
    let md = args.out.join("sweep.md");
    std::fs::write(&md, to_markdown(&report)).with_context(|| format!("writing {}", md.display()))?;
    let pngs = crate::plot::sweep_plots(&args.out, &report)?;
    print_table(&report);
    println!("wrote {}, {}, {} and {}", csv.display(), json.display(), md.display(), pngs.join(", "));
    Ok(())
}

fn ms(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.3}"))
}

fn one_line(r: &PointResult) -> String {
    let m = &r.live;
    format!(
        "{:<24} {:<3} delivery {:.4} paired {:.3} uplink p50/p99 {}/{} ms e2e p99 {} ms",
        r.condition.label(),
        r.condition.transport,
        m.radar_delivery.ratio,
        m.pairing_success,
        ms(m.uplink_radar.p50),
        ms(m.uplink_radar.p99),
        ms(m.end_to_end.p99)
    )
}

/// The CSV columns, one row per point.
fn to_csv(report: &SweepReport) -> String {
    let budgets: Vec<String> = report.budgets_ms.iter().map(|b| format!("{b}ms")).collect();
    let mut header = vec![
        "profile",
        "transport",
        "uplink_delay_ms_override",
        "uplink_loss_override",
        "radar_sent",
        "radar_received",
        "delivery_ratio",
        "pose_delivery_ratio",
        "pairing_success",
        "uplink_p50_ms",
        "uplink_p99_ms",
        "uplink_p99_9_ms",
        "uplink_max_ms",
        "pose_uplink_p99_ms",
        "pose_uplink_p99_9_ms",
        "e2e_p50_ms",
        "e2e_p99_ms",
        "e2e_p99_9_ms",
        "e2e_max_ms",
        "e2e_newest_p50_ms",
        "e2e_newest_p99_ms",
        "aoi_mean_ms",
        "aoi_p99_ms",
        "model_uplink_p99_ms",
        "model_uplink_p99_999_ms",
        "model_loss",
        "occupancy_f1",
    ]
    .into_iter()
    .map(String::from)
    .collect::<Vec<_>>();
    header.extend(budgets.iter().map(|b| format!("deadline_miss_{b}")));
    let mut out = header.join(",") + "\n";
    let o = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v}"));
    for p in &report.points {
        let m = &p.live;
        let mut row = vec![
            p.condition.profile.clone(),
            p.condition.transport.to_string(),
            o(p.condition.delay_ms),
            o(p.condition.loss),
            m.radar_delivery.sent.to_string(),
            m.radar_delivery.received.to_string(),
            format!("{}", m.radar_delivery.ratio),
            format!("{}", m.pose_delivery.ratio),
            format!("{}", m.pairing_success),
            o(m.uplink_radar.p50),
            o(m.uplink_radar.p99),
            o(m.uplink_radar.p99_9),
            o(m.uplink_radar.max),
            o(m.uplink_pose.p99),
            o(m.uplink_pose.p99_9),
            o(m.end_to_end.p50),
            o(m.end_to_end.p99),
            o(m.end_to_end.p99_9),
            o(m.end_to_end.max),
            o(m.end_to_end_newest.p50),
            o(m.end_to_end_newest.p99),
            o(m.aoi_mean_ms),
            o(m.aoi_p99_ms),
            o(p.model.latency.p99),
            o(p.model.latency.p99_999),
            format!("{}", p.model.loss),
            o(p.occupancy_f1),
        ];
        row.extend(budgets.iter().map(|b| format!("{}", m.deadline_miss.get(b).copied().unwrap_or(f64::NAN))));
        out += &(row.join(",") + "\n");
    }
    out
}

/// The headline table as Markdown (sweep.md), for docs and reports.
fn to_markdown(report: &SweepReport) -> String {
    let f = |v: Option<f64>, digits: usize| v.map_or("–".to_owned(), |v| format!("{v:.digits$}"));
    let mut s = String::from(
        "| profile | transport | delivery | paired | uplink p50 ms | uplink p99 ms | e2e newest p99 ms | e2e per frame p99 ms | AoI mean ms | AoI p99 ms | model uplink p99.999 ms | model loss |",
    );
    for b in &report.budgets_ms {
        s += &format!(" miss {b} ms |");
    }
    s += "\n|";
    s += &" --- |".repeat(12 + report.budgets_ms.len());
    s += "\n";
    for p in &report.points {
        let m = &p.live;
        s += &format!(
            "| {} | {} | {:.4} | {:.3} | {} | {} | {} | {} | {} | {} | {} | {:.1e} |",
            p.condition.label(),
            p.condition.transport,
            m.radar_delivery.ratio,
            m.pairing_success,
            f(m.uplink_radar.p50, 2),
            f(m.uplink_radar.p99, 2),
            f(m.end_to_end_newest.p99, 2),
            f(m.end_to_end.p99, 2),
            f(m.aoi_mean_ms, 1),
            f(m.aoi_p99_ms, 1),
            f(p.model.latency.p99_999, 2),
            p.model.loss
        );
        for b in &report.budgets_ms {
            s += &format!(" {:.3} |", m.deadline_miss.get(&format!("{b}ms")).copied().unwrap_or(f64::NAN));
        }
        s += "\n";
    }
    s
}

fn print_table(report: &SweepReport) {
    print!(
        "{:<24} {:<4} {:>9} {:>7} {:>9} {:>9} {:>9} {:>10} {:>9} {:>9} {:>13}",
        "condition",
        "tr",
        "delivery",
        "paired",
        "up p50",
        "up p99",
        "e2e p99",
        "newest p99",
        "AoI mean",
        "AoI p99",
        "model p99.999"
    );
    for b in &report.budgets_ms {
        print!(" {:>9}", format!("miss {b}"));
    }
    println!();
    for p in &report.points {
        let m = &p.live;
        print!(
            "{:<24} {:<4} {:>9.5} {:>7.3} {:>9} {:>9} {:>9} {:>10} {:>9} {:>9} {:>13}",
            p.condition.label(),
            p.condition.transport.as_str(),
            m.radar_delivery.ratio,
            m.pairing_success,
            ms(m.uplink_radar.p50),
            ms(m.uplink_radar.p99),
            ms(m.end_to_end.p99),
            ms(m.end_to_end_newest.p99),
            ms(m.aoi_mean_ms),
            ms(m.aoi_p99_ms),
            ms(p.model.latency.p99_999)
        );
        for b in &report.budgets_ms {
            print!(" {:>9.5}", m.deadline_miss.get(&format!("{b}ms")).copied().unwrap_or(f64::NAN));
        }
        println!();
    }
    println!(
        "(ms; uplink and e2e per radar frame, e2e including the wait for the partner frame; newest = per cycle from \
         its newest frame; model = the link model alone, simulated; miss = frames not fused within the budget)"
    );
}

fn zenoh_err(what: &'static str) -> impl Fn(zenoh::Error) -> anyhow::Error {
    move |e| anyhow::anyhow!("{what}: {e}")
}

/// Where an observer callback files what it sees.
type Sink<T> = Arc<Mutex<Vec<T>>>;

fn push<T>(sink: &Sink<T>, v: T) {
    sink.lock().unwrap_or_else(|p| p.into_inner()).push(v);
}

fn take<T>(sink: &Sink<T>) -> Vec<T> {
    std::mem::take(&mut *sink.lock().unwrap_or_else(|p| p.into_inner()))
}

/// Records every radar frame, pose and cycle summary a session sees, with arrival times.
struct Observer {
    radar: Sink<Arrival>,
    poses: Sink<Arrival>,
    cycles: Sink<CycleSeen>,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
}

impl Observer {
    async fn declare(session: &zenoh::Session, keys: &Keys) -> anyhow::Result<Observer> {
        let (radar, poses, cycles): (Sink<Arrival>, Sink<Arrival>, Sink<CycleSeen>) = Default::default();
        let mut subscribers = Vec::new();
        for (stream, sink) in [("radar", radar.clone()), ("pose", poses.clone())] {
            let sub = session
                .declare_subscriber(keys.all_robots(stream))
                .callback(move |s| {
                    let received_ns = unix_now_ns();
                    let bytes = s.payload().to_bytes();
                    let header = if stream == "radar" {
                        v1::RadarFrame::decode(&*bytes).ok().and_then(|f| f.header)
                    } else {
                        v1::Pose::decode(&*bytes).ok().and_then(|p| p.header)
                    };
                    if let Some(h) = header {
                        let (robot, seq, stamp_ns) = (h.robot_id, h.seq, h.source_timestamp_ns);
                        push(&sink, Arrival { robot, seq, stamp_ns, received_ns, bytes: bytes.len() });
                    }
                })
                .await
                .map_err(zenoh_err("subscribing"))?;
            subscribers.push(sub);
        }
        let sink = cycles.clone();
        let sub = session
            .declare_subscriber(keys.server_graph())
            .callback(move |s| {
                let received_ns = unix_now_ns();
                if let Ok(g) = v1::GraphSummary::decode(&*s.payload().to_bytes()) {
                    push(
                        &sink,
                        CycleSeen {
                            published_ns: g.latency.map_or(received_ns, |l| l.published_ns),
                            received_ns,
                            single_robot: g.single_robot,
                            sources: g.sources.iter().map(|f| (f.robot_id, f.seq, f.source_timestamp_ns)).collect(),
                        },
                    );
                }
            })
            .await
            .map_err(zenoh_err("subscribing"))?;
        subscribers.push(sub);
        Ok(Observer { radar, poses, cycles, _subscribers: subscribers })
    }

    /// Forgets what was seen so far.
    fn clear(&self) {
        drop((take(&self.radar), take(&self.poses), take(&self.cycles)));
    }

    /// What was seen, for frames whose sensor time (server clock) is in `window_ns`.
    fn observation(&self, window_ns: (i64, i64), clock_offset_ns: BTreeMap<u32, i64>) -> Observation {
        Observation {
            window_ns,
            clock_offset_ns,
            radar: take(&self.radar),
            poses: take(&self.poses),
            cycles: take(&self.cycles),
        }
    }
}

/// Sets `profile` on every link in `links` over Zenoh.
async fn apply_profile(
    session: &zenoh::Session,
    keys: &Keys,
    links: &[String],
    profile: &LinkProfile,
) -> anyhow::Result<()> {
    let message = toml::to_string(profile).context("serialising the profile")?;
    for l in links {
        control::set_profile(session, keys, l, &message, Duration::from_secs(2))
            .await
            .with_context(|| format!("setting link {l}'s profile over Zenoh"))?;
    }
    Ok(())
}

/// The figures of one point from what the observer saw.
fn point_result(
    args: &SweepArgs,
    condition: &Condition,
    profile: &LinkProfile,
    obs: &Observation,
    links: Vec<NetemStatus>,
) -> anyhow::Result<PointResult> {
    let live = measure(obs, &args.budgets_ms);
    let mut uplink: Vec<f64> = obs.uplink_ns(&obs.radar).into_iter().map(|ns| ns as f64 / 1e6).collect();
    uplink.sort_by(f64::total_cmp);
    let tcp_rto = (condition.transport == Transport::Tcp).then(|| {
        profile.retransmit_ms.unwrap_or_else(|| StreamLink::default_retransmit_ms(&profile.uplink, &profile.downlink))
    });
    let bytes = live.radar_bytes_mean.round().max(1.0) as usize;
    let (latency, loss) =
        model_latency(&profile.uplink, tcp_rto, bytes, 33_333_333, args.model_messages, args.session.seed)
            .map_err(anyhow::Error::msg)?;
    Ok(PointResult {
        condition: condition.clone(),
        live,
        model: ModelTail { messages: args.model_messages, latency, loss },
        links,
        occupancy_f1: None,
        uplink_cdf_ms: thin(&uplink, 400),
    })
}

/// Shows a point's progress on the bar until cancelled.
async fn tick(bar: &ProgressBar, bar_base: u64, start_ns: i64, total_s: f64) {
    loop {
        tokio::time::sleep(Duration::from_millis(250)).await;
        let f = ((unix_now_ns() - start_ns) as f64 / (total_s * 1e9)).clamp(0.0, 1.0);
        bar.set_position(bar_base + (f * 95.0) as u64);
    }
}

/// One point against a deployed system, over Zenoh alone: set the links' profile, wait the
/// warm-up, observe, read the links' status. The clock offsets come from the server's stats.
async fn run_deployed_point(
    args: &SweepArgs,
    session: &zenoh::Session,
    observer: &Observer,
    condition: &Condition,
    profile: &LinkProfile,
    bar: &ProgressBar,
    bar_base: u64,
) -> anyhow::Result<PointResult> {
    let keys = Keys::new(&args.client.key_prefix)?;
    let timeout = Duration::from_millis(args.client.timeout_ms);
    apply_profile(session, &keys, &args.links, profile).await?;
    let started = unix_now_ns();
    let observe = async {
        tokio::time::sleep(Duration::from_secs_f64(args.warmup_s)).await;
        observer.clear();
        let t0 = unix_now_ns();
        tokio::time::sleep(Duration::from_secs_f64(args.seconds)).await;
        let t1 = unix_now_ns();
        tokio::time::sleep(Duration::from_millis(500)).await; // in-window frames still on their way
        (t0, t1)
    };
    let (t0, t1) = tokio::select! {
        w = observe => w,
        _ = tick(bar, bar_base, started, args.warmup_s + args.seconds + 0.5) => unreachable!("the ticker never ends"),
    };
    let stats = fusion_server::client::query_stats(session, &keys, timeout).await.context("the server's clocks")?;
    let offsets = stats.clocks.iter().map(|c| (c.robot_id, c.offset_ns.round() as i64)).collect();
    let mut links = Vec::new();
    for l in &args.links {
        links.push(control::status(session, &keys, l, timeout).await?);
    }
    // window in server time: what the robots stamped between t0 and t1
    point_result(args, condition, profile, &observer.observation((t0, t1), offsets), links)
}

/// One point in process: a fresh server, links and agents.
async fn run_point(
    args: &SweepArgs,
    condition: &Condition,
    profile: &LinkProfile,
    bar: &ProgressBar,
    bar_base: u64,
) -> anyhow::Result<PointResult> {
    let keys = Keys::default();
    let port = std::net::UdpSocket::bind("127.0.0.1:0")?.local_addr()?.port();
    let (tcp, udp) = (format!("tcp/127.0.0.1:{port}"), format!("udp/127.0.0.1:{port}"));
    let hub = zenoh::open(EndpointArgs::peer(&[tcp.clone(), udp], &[]).to_zenoh_config()?)
        .await
        .map_err(zenoh_err("server session"))?;
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let stopped = |mut rx: tokio::sync::watch::Receiver<bool>| async move {
        let _ = rx.wait_for(|s| *s).await;
    };
    let server = {
        let config = FusionServerConfig { layout: args.session.layout.clone(), ..Default::default() };
        let (hub, rx) = (hub.clone(), stop_rx.clone());
        tokio::spawn(async move { fusion_server::shell::run(&config, &hub, stopped(rx)).await })
    };
    let observer = Observer::declare(&hub, &keys).await?; // on the server's side of the links

    // one link per robot, controlled over Zenoh from the hub like any client would
    let mut links = Vec::new();
    for id in 1..=2u32 {
        let config = LinkConfig {
            name: format!("robot{id}"),
            transport: condition.transport,
            listen: "127.0.0.1:0".into(),
            upstream: format!("127.0.0.1:{port}"),
            profile: "ideal".into(),
            seed: args.session.seed.wrapping_mul(1000).wrapping_add(u64::from(id)),
        };
        links.push(Arc::new(LinkService::start(config.resolve(0)?).context("starting a link")?));
    }
    let link_names: Vec<String> = links.iter().map(|l| l.name().to_owned()).collect();
    let control_session = zenoh::open(EndpointArgs::peer(&[], std::slice::from_ref(&tcp)).to_zenoh_config()?)
        .await
        .map_err(zenoh_err("control session"))?;
    let control = {
        let (links, keys, rx, s) = (links.clone(), keys.clone(), stop_rx.clone(), control_session.clone());
        tokio::spawn(async move { control::serve(&s, &keys, &links, stopped(rx)).await })
    };
    let mut agent_sessions = Vec::new();
    for l in &links {
        let endpoint = format!("{}/{}", condition.transport, l.local_addr());
        let s = zenoh::open(EndpointArgs::client(&[endpoint]).to_zenoh_config()?)
            .await
            .map_err(zenoh_err("agent session"))?;
        agent_sessions.push(s);
    }
    for s in agent_sessions.iter().chain([&control_session]) {
        let connected = cpml_endpoint::wait_connected(s, hub.zid(), Duration::from_secs(5)).await;
        anyhow::ensure!(connected, "a session did not connect to the server");
    }
    tokio::time::sleep(Duration::from_millis(300)).await;

    let epoch = unix_now_ns();
    let run_s = args.warmup_s + args.seconds;
    let agents: Vec<_> = agent_sessions
        .iter()
        .cloned()
        .enumerate()
        .map(|(i, session)| {
            let c = args.session.agent(i as u32 + 1, epoch, run_s);
            tokio::spawn(async move { agent::run(&c, &session, std::future::pending()).await })
        })
        .collect();
    // the server holds a robot's messages until it knows its clock: switch the links once
    // both clocks are estimated (over the ideal links), within the warm-up
    let deadline = tokio::time::Instant::now() + Duration::from_secs(5);
    loop {
        let known = fusion_server::client::query_stats(&hub, &keys, Duration::from_millis(500))
            .await
            .map(|s| s.clocks.len())
            .unwrap_or(0);
        if known >= 2 {
            break;
        }
        anyhow::ensure!(tokio::time::Instant::now() < deadline, "the server did not estimate both clocks in 5 s");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    apply_profile(&hub, &keys, &link_names, profile).await?;
    let switched = unix_now_ns();
    let window_start = (epoch + (args.warmup_s * 1e9) as i64).max(switched + 100_000_000);
    let window_end = epoch + (run_s * 1e9) as i64;
    anyhow::ensure!(window_end > window_start, "no measurement window left: raise --seconds or --warmup-s");
    let wait_agents = async {
        let mut out = Vec::new();
        for a in agents {
            out.push(a.await);
        }
        out
    };
    let reports = tokio::select! {
        r = wait_agents => r,
        _ = tick(bar, bar_base, epoch, run_s) => unreachable!("the ticker never ends"),
    };
    for r in reports {
        r.context("agent task")??;
    }
    tokio::time::sleep(Duration::from_millis(500)).await; // the last frames' deadlines
    let mut statuses = Vec::new();
    for l in &link_names {
        statuses.push(control::status(&hub, &keys, l, Duration::from_secs(2)).await?);
    }
    let _ = stop_tx.send(true);
    server.await.context("server task")??;
    control.await.context("control task")??;
    // the agents' clocks are exact: no offsets
    let obs = observer.observation((window_start, window_end), BTreeMap::new());
    drop(observer);
    for s in agent_sessions.into_iter().chain([control_session, hub]) {
        s.close().await.map_err(zenoh_err("closing a session"))?;
    }
    drop(links); // stops the proxies
    point_result(args, condition, profile, &obs, statuses)
}
