//! `cpml stats`: asks a running fusion server for its statistics over Zenoh and prints them.

use anyhow::Context;

use crate::client_args::{close, ClientArgs};

/// Arguments of `cpml stats`.
#[derive(Debug, clap::Args)]
pub struct StatsArgs {
    /// Print the reply as JSON instead of tables.
    #[arg(long)]
    json: bool,
    /// Ask every server of a hall split into regions (docs/regions.md), not the first to
    /// answer: one table each, or a JSON array.
    #[arg(long)]
    all: bool,
    #[command(flatten)]
    client: ClientArgs,
}

pub async fn run(args: StatsArgs) -> anyhow::Result<()> {
    let (keys, zenoh, timeout) = args.client.open().await?;
    let stats = match args.all {
        true => fusion_server::client::query_all_stats(&zenoh, &keys, timeout).await,
        false => fusion_server::client::query_stats(&zenoh, &keys, timeout).await.map(|s| vec![s]),
    };
    close(zenoh).await?;
    let stats = stats.context("asking the fusion server for its statistics")?;
    match (args.json, args.all) {
        (true, true) => println!("{}", serde_json::to_string_pretty(&stats.iter().map(json).collect::<Vec<_>>())?),
        (true, false) => println!("{}", serde_json::to_string_pretty(&json(&stats[0]))?),
        (false, _) => {
            for (i, s) in stats.iter().enumerate() {
                if i > 0 {
                    println!();
                }
                print_tables(s, args.all);
            }
        }
    }
    Ok(())
}

fn json(stats: &cpml_proto::v1::ServerStats) -> serde_json::Value {
    serde_json::json!({
            "uptime_s": stats.uptime_ns as f64 / 1e9,
            "regions": stats.regions,
            "counters": stats.counters,
            "rejected": stats.rejected,
            "latency": stats.latency.iter().map(|l| serde_json::json!({
                "stage": l.stage, "count": l.count, "p50_ns": l.p50_ns, "p90_ns": l.p90_ns,
                "p99_ns": l.p99_ns, "p999_ns": l.p999_ns, "max_ns": l.max_ns,
            })).collect::<Vec<_>>(),
            "clocks": stats.clocks.iter().map(|c| serde_json::json!({
                "robot_id": c.robot_id, "offset_ns": c.offset_ns, "drift_ppm": c.drift_ppm,
                "residual_ns": c.residual_ns, "min_rtt_ns": c.min_rtt_ns, "samples": c.samples,
            })).collect::<Vec<_>>(),
    })
}

fn print_tables(stats: &cpml_proto::v1::ServerStats, all: bool) {
    println!("fusion server up {:.1} s", stats.uptime_ns as f64 / 1e9);
    if !stats.regions.is_empty() {
        // a server of a hall split into regions (docs/regions.md)
        let which = if all { "" } else { " (the first server to answer; --all for every one)" };
        println!("answering for regions {}{which}", stats.regions.join(", "));
    }
    let mut counters: Vec<_> = stats.counters.iter().collect();
    counters.sort();
    for (k, v) in counters {
        println!("  {k:<24} {v}");
    }
    let mut rejected: Vec<_> = stats.rejected.iter().collect();
    rejected.sort();
    println!("rejected: {}", if rejected.is_empty() { "none".to_owned() } else { format!("{rejected:?}") });
    println!("{:<16} {:>9} {:>10} {:>10} {:>10} {:>10}", "latency µs", "count", "p50", "p99", "p99.9", "max");
    for l in &stats.latency {
        let us = |ns: u64| ns as f64 / 1e3;
        println!(
            "{:<16} {:>9} {:>10.1} {:>10.1} {:>10.1} {:>10.1}",
            l.stage,
            l.count,
            us(l.p50_ns),
            us(l.p99_ns),
            us(l.p999_ns),
            us(l.max_ns)
        );
    }
    for c in &stats.clocks {
        println!(
            "robot {} clock: offset {:+.3} ms, drift {:+.2} ppm, residual {:.1} µs, min rtt {:.1} µs ({} exchanges)",
            c.robot_id,
            c.offset_ns / 1e6,
            c.drift_ppm,
            c.residual_ns / 1e3,
            c.min_rtt_ns as f64 / 1e3,
            c.samples
        );
    }
}
