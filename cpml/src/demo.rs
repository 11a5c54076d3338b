//! `cpml demo`: the embedded demo. One process: a Zenoh peer that listens on `--listen` (so
//! other programs can join), two robot agents on their own Zenoh sessions, and an observer
//! that decodes every message and measures agent → observer latency.
//!
//! The fusion server joins this demo in a later stage; until then the demo shows the robot
//! side end to end and says so.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use cpml_endpoint::{EndpointArgs, Mode};
use cpml_proto::keys::Keys;
use cpml_proto::wire;
use cpml_sim::realism::percentile;
use cpml_sim::ClockModel;
use cpml_world::Scenario;
use robot_agent::agent::{self, unix_now_ns, AgentReport};
use robot_agent::config::{AgentConfig, CodecName};

/// Arguments of `cpml demo`.
#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// How long to run, seconds.
    #[arg(long, default_value_t = 20.0)]
    seconds: f64,
    /// Layout: layout1, layout2, layout3 or a layout TOML file.
    #[arg(long, default_value = "layout1")]
    layout: String,
    /// Motion scenario.
    #[arg(long, default_value = "horizontal-diagonal")]
    scenario: Scenario,
    /// Session seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Point codec the agents use.
    #[arg(long, value_enum, default_value = "quant-delta-rice")]
    codec: CodecName,
    /// Endpoints the demo listens on, so other Zenoh programs can join (comma-separated).
    #[arg(short = 'l', long, default_value = "tcp/127.0.0.1:7447", value_delimiter = ',')]
    listen: Vec<String>,
    /// Also write the summary as JSON (fields documented in README.md).
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
}

/// Per-robot counters of the observer.
#[derive(Debug, Default)]
struct Observed {
    radar: u64,
    poses: u64,
    points: u64,
    radar_bytes: u64,
    seq_gaps: u64,
    decode_errors: u64,
    next_radar_seq: Option<u64>,
    latency_ms: Vec<f64>,
}

/// Latency percentiles, milliseconds.
#[derive(Debug, Serialize)]
pub struct LatencyMs {
    p50: f64,
    p99: f64,
    max: f64,
}

/// One robot's line of the summary.
#[derive(Debug, Serialize)]
pub struct RobotSummary {
    id: u32,
    radar_sent: u64,
    radar_received: u64,
    pose_sent: u64,
    pose_received: u64,
    seq_gaps: u64,
    decode_errors: u64,
    points_per_frame: f64,
    bytes_per_frame: f64,
    compression_vs_raw_f32: f64,
    agent_to_observer_latency_ms: LatencyMs,
    max_publish_lateness_ms: f64,
    clock_offset_ms: f64,
    clock_drift_ppm: f64,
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
}

fn observe(
    observed: &Mutex<BTreeMap<u32, Observed>>,
    clocks: &BTreeMap<u32, ClockModel>,
    keys: &Keys,
    key: &str,
    payload: &[u8],
    radar: bool,
) {
    let received_ns = unix_now_ns();
    let Some(id) = keys.robot_id_of(key) else {
        return;
    };
    let mut all = observed.lock().unwrap_or_else(|p| p.into_inner());
    let o = all.entry(id).or_default();
    let header = if radar {
        wire::decode_radar_frame(payload).map(|(f, pts)| {
            o.radar += 1;
            o.points += pts.len() as u64;
            o.radar_bytes += payload.len() as u64;
            f.header
        })
    } else {
        wire::decode_pose(payload).map(|p| {
            o.poses += 1;
            p.header
        })
    };
    match header {
        Ok(Some(h)) => {
            if radar {
                if let Some(expected) = o.next_radar_seq {
                    o.seq_gaps += h.seq.saturating_sub(expected);
                }
                o.next_radar_seq = Some(h.seq + 1);
                // the demo knows each agent's clock, so it can measure true latency
                if let Some(clock) = clocks.get(&id) {
                    let captured = clock.true_ns(h.source_timestamp_ns);
                    o.latency_ms.push((received_ns - captured) as f64 / 1e6);
                }
            }
        }
        _ => o.decode_errors += 1,
    }
}

pub async fn run(args: DemoArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.seconds.is_finite() && args.seconds > 0.0, "--seconds must be a positive number");
    let keys = Keys::default();
    let hub_args = EndpointArgs {
        mode: Some(Mode::Peer),
        listen: args.listen.clone(),
        no_multicast_scouting: true,
        ..Default::default()
    };
    let hub = zenoh::open(hub_args.to_zenoh_config()?)
        .await
        .map_err(|e| anyhow::anyhow!("listening on {}: {e}", args.listen.join(",")))?;

    let epoch = unix_now_ns();
    let clocks: BTreeMap<u32, ClockModel> = BTreeMap::from([
        (1, ClockModel { offset_ns: 300_000_000, drift_ppm: 50.0, epoch_ns: epoch }),
        (2, ClockModel { offset_ns: -200_000_000, drift_ppm: -30.0, epoch_ns: epoch }),
    ]);
    let configs: Vec<AgentConfig> = clocks
        .iter()
        .map(|(&id, &clock)| AgentConfig {
            id,
            layout: args.layout.clone(),
            scenario: args.scenario,
            seed: args.seed,
            codec: args.codec,
            session_epoch_unix_ns: epoch,
            duration_s: Some(args.seconds),
            clock,
            ..AgentConfig::default()
        })
        .collect();
    for c in &configs {
        c.session_spec()?;
    }

    let observed: Arc<Mutex<BTreeMap<u32, Observed>>> = Arc::default();
    let mut subscribers = Vec::new();
    for radar in [true, false] {
        let (observed, clocks, k) = (observed.clone(), clocks.clone(), keys.clone());
        let key = keys.all_robots(if radar { "radar" } else { "pose" });
        subscribers.push(
            hub.declare_subscriber(key)
                .callback(move |s| {
                    observe(&observed, &clocks, &k, s.key_expr().as_str(), &s.payload().to_bytes(), radar)
                })
                .await
                .map_err(|e| anyhow::anyhow!("subscribing: {e}"))?,
        );
    }

    let connect = vec![args.listen[0].clone()];
    let mut sessions = Vec::new();
    for _ in &configs {
        let a = EndpointArgs {
            mode: Some(Mode::Peer),
            connect: connect.clone(),
            no_multicast_scouting: true,
            ..Default::default()
        };
        let s = zenoh::open(a.to_zenoh_config()?).await.map_err(|e| anyhow::anyhow!("agent session: {e}"))?;
        let deadline = Instant::now() + Duration::from_secs(5);
        while !s.info().peers_zid().await.any(|z| z == hub.zid()) {
            anyhow::ensure!(Instant::now() < deadline, "agent session did not connect to {}", connect[0]);
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        sessions.push(s);
    }
    tokio::time::sleep(Duration::from_millis(300)).await; // let subscriptions propagate

    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let stop = |mut rx: tokio::sync::watch::Receiver<bool>| async move {
        let _ = rx.wait_for(|&s| s).await;
    };
    tokio::spawn(async move {
        if tokio::signal::ctrl_c().await.is_ok() {
            let _ = stop_tx.send(true);
        }
    });

    println!(
        "cpml demo: 2 robots on {} / {} (seed {}), {} s; listening on {} (robot side only: the fusion server arrives in a later stage)",
        args.layout,
        args.scenario,
        args.seed,
        args.seconds,
        args.listen.join(",")
    );
    let bar = ProgressBar::new((args.seconds * 10.0) as u64)
        .with_style(ProgressStyle::with_template("{bar:30} {elapsed:>4} {msg}").context("progress style")?);
    let started = Instant::now();
    let progress = {
        let (observed, bar) = (observed.clone(), bar.clone());
        async move {
            loop {
                tokio::time::sleep(Duration::from_millis(200)).await;
                bar.set_position((started.elapsed().as_secs_f64() * 10.0) as u64);
                let o = observed.lock().unwrap_or_else(|p| p.into_inner());
                let msg: Vec<String> =
                    o.iter().map(|(id, s)| format!("robot {id}: {} frames {} poses", s.radar, s.poses)).collect();
                bar.set_message(msg.join(" | "));
            }
        }
    };
    let run_agents = async {
        tokio::join!(
            agent::run(&configs[0], &sessions[0], stop(stop_rx.clone())),
            agent::run(&configs[1], &sessions[1], stop(stop_rx.clone())),
        )
    };
    let (r1, r2) = tokio::select! {
        r = run_agents => r,
        _ = progress => unreachable!("the progress loop never ends"),
    };
    let reports: [AgentReport; 2] = [r1?, r2?];
    tokio::time::sleep(Duration::from_millis(200)).await; // in-flight messages
    bar.finish_and_clear();
    drop(subscribers);

    let summary = summarise(&args, &clocks, &reports, &observed.lock().unwrap_or_else(|p| p.into_inner()));
    print_summary(&summary);
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&summary)?)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("summary written to {}", path.display());
    }
    for s in sessions {
        s.close().await.map_err(|e| anyhow::anyhow!("closing: {e}"))?;
    }
    hub.close().await.map_err(|e| anyhow::anyhow!("closing: {e}"))?;
    Ok(())
}

fn summarise(
    args: &DemoArgs,
    clocks: &BTreeMap<u32, ClockModel>,
    reports: &[AgentReport],
    observed: &BTreeMap<u32, Observed>,
) -> DemoSummary {
    let empty = Observed::default();
    let robots = reports
        .iter()
        .map(|r| {
            let o = observed.get(&r.robot_id).unwrap_or(&empty);
            let mut lat = o.latency_ms.clone();
            lat.sort_by(f64::total_cmp);
            let frames = o.radar.max(1) as f64;
            let raw_bytes = o.points as f64 * 24.0;
            let clock = clocks.get(&r.robot_id).copied().unwrap_or_default();
            RobotSummary {
                id: r.robot_id,
                radar_sent: r.radar_frames,
                radar_received: o.radar,
                pose_sent: r.poses,
                pose_received: o.poses,
                seq_gaps: o.seq_gaps,
                decode_errors: o.decode_errors,
                points_per_frame: o.points as f64 / frames,
                bytes_per_frame: o.radar_bytes as f64 / frames,
                compression_vs_raw_f32: if o.radar_bytes > 0 { raw_bytes / o.radar_bytes as f64 } else { 0.0 },
                agent_to_observer_latency_ms: LatencyMs {
                    p50: percentile(&lat, 0.5),
                    p99: percentile(&lat, 0.99),
                    max: lat.last().copied().unwrap_or(0.0),
                },
                max_publish_lateness_ms: r.max_lateness.as_secs_f64() * 1e3,
                clock_offset_ms: clock.offset_ns as f64 / 1e6,
                clock_drift_ppm: clock.drift_ppm,
            }
        })
        .collect();
    DemoSummary {
        seconds: args.seconds,
        layout: args.layout.clone(),
        scenario: args.scenario.to_string(),
        seed: args.seed,
        codec: args.codec,
        listen: args.listen.clone(),
        robots,
    }
}

fn print_summary(s: &DemoSummary) {
    println!(
        "{:<6} {:>16} {:>16} {:>5} {:>7} {:>9} {:>8} {:>22}",
        "robot", "radar sent/recv", "poses sent/recv", "gaps", "pts/fr", "bytes/fr", "ratio", "latency p50/p99/max ms"
    );
    for r in &s.robots {
        println!(
            "{:<6} {:>16} {:>16} {:>5} {:>7.1} {:>9.0} {:>7.2}x {:>22}",
            r.id,
            format!("{}/{}", r.radar_sent, r.radar_received),
            format!("{}/{}", r.pose_sent, r.pose_received),
            r.seq_gaps,
            r.points_per_frame,
            r.bytes_per_frame,
            r.compression_vs_raw_f32,
            format!(
                "{:.3}/{:.3}/{:.3}",
                r.agent_to_observer_latency_ms.p50,
                r.agent_to_observer_latency_ms.p99,
                r.agent_to_observer_latency_ms.max
            ),
        );
    }
}
