//! `cpml netem`: the links of a running system, over Zenoh: status, profile changes, the
//! shipped profiles.

use netem::achieved::Traffic;
use netem::profiles::LinkProfile;
use netem_node::control::{self, NetemStatus};

use crate::client_args::{close, ClientArgs};

/// `cpml netem` subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum NetemCommand {
    /// Show a link's profile and counters.
    Status {
        /// Link name (as in the netem service's config).
        #[arg(long)]
        link: String,
        /// Print the reply as JSON.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        client: ClientArgs,
    },
    /// Change a link's profile at run time.
    Set {
        /// Link name.
        #[arg(long)]
        link: String,
        /// A shipped profile's name, or a profile file (read here, sent as TOML).
        profile: String,
        #[command(flatten)]
        client: ClientArgs,
    },
    /// List the shipped profiles, or the given ones, with the delay each direction draws and
    /// the delay it delivers (after in-order delivery), measured in virtual time.
    Profiles {
        /// Shipped profile names or profile files (default: every shipped profile).
        profiles: Vec<String>,
        /// Datagrams per second for the delay figures.
        #[arg(long, default_value_t = Traffic::default().rate_hz)]
        rate_hz: f64,
        /// Bytes per datagram.
        #[arg(long, default_value_t = Traffic::default().bytes)]
        bytes: usize,
        /// Datagrams per direction.
        #[arg(long, default_value_t = Traffic::default().packets)]
        packets: usize,
    },
}

/// Prints each profile's description and its directions' drawn and delivered delays.
fn print_profiles(names: &[String], traffic: Traffic) -> anyhow::Result<()> {
    anyhow::ensure!(
        traffic.rate_hz.is_finite() && traffic.rate_hz > 0.0,
        "--rate-hz {} must be a positive number",
        traffic.rate_hz
    );
    anyhow::ensure!(
        (1..=65_507).contains(&traffic.bytes),
        "--bytes {} must be a UDP payload size (1..=65507)",
        traffic.bytes
    );
    anyhow::ensure!(
        (1..=10_000_000).contains(&traffic.packets),
        "--packets {} must be in 1..=10000000",
        traffic.packets
    );
    let names: Vec<String> =
        if names.is_empty() { LinkProfile::builtin_names().map(str::to_owned).collect() } else { names.to_vec() };
    println!(
        "one-way delay, ms, of {} datagrams of {} B at {} Hz: drawn (free to overtake) → delivered (as configured)",
        traffic.packets, traffic.bytes, traffic.rate_hz
    );
    println!(
        "{:<24} {:<9} {:>14} {:>14} {:>8} {:>8} {:>8} {:>8}",
        "profile", "direction", "drawn mean±sd", "deliv. mean±sd", "p50", "p99", "p99.9", "loss %"
    );
    for name in &names {
        let p = LinkProfile::load(name)?;
        for (dir, d) in [("uplink", &p.uplink), ("downlink", &p.downlink)] {
            let a = netem::achieved::achieved(d, traffic, 1)?;
            let (drawn, got) = (a.drawn, a.delivered);
            println!(
                "{:<24} {:<9} {:>14} {:>14} {:>8.3} {:>8.3} {:>8.3} {:>8.3}",
                p.name,
                dir,
                format!("{:.3}±{:.3}", drawn.mean_ms, drawn.sd_ms),
                format!("{:.3}±{:.3}", got.mean_ms, got.sd_ms),
                got.p50_ms,
                got.p99_ms,
                got.p999_ms,
                got.loss * 100.0
            );
        }
        println!("{:<24} {}", "", p.description);
    }
    Ok(())
}

fn print_status(s: &NetemStatus) {
    println!(
        "link {} ({}, {} → {}): profile {} (generation {}), control {} accepted / {} refused",
        s.link, s.transport, s.listen, s.upstream, s.profile, s.generation, s.control_accepted, s.control_rejected
    );
    if let Some(r) = &s.last_rejection {
        println!("  last refusal: {r}");
    }
    println!("  clients {}", s.stats.clients);
    let class = if s.scheduling.realtime { "real-time (SCHED_FIFO)" } else { "normal" };
    let cpu = s.scheduling.cpu.map_or(String::new(), |c| format!(", pinned to CPU {c}"));
    println!("  delivery threads: {class}{cpu}");
    for why in &s.scheduling.refused {
        println!("  scheduling not granted: {why}");
    }
    for (name, d) in [("uplink", &s.stats.uplink), ("downlink", &s.stats.downlink)] {
        let l = &d.link;
        print!(
            "  {name:<9} sent {} delivered {} lost {} queue drops {} outage drops {} HARQ re-tx {} HARQ losses {} instrument drops {}",
            l.sent, l.delivered, l.lost, l.queue_drops, l.outage_drops, l.harq_retransmissions, l.harq_losses, l.instrument_drops
        );
        match &d.stream {
            Some(st) => println!(
                " | TCP segments {} re-sends {} head-of-line blocked {}",
                st.segments, st.retransmissions, st.head_of_line_blocked
            ),
            None => println!(),
        }
    }
}

pub async fn run(cmd: NetemCommand) -> anyhow::Result<()> {
    match cmd {
        NetemCommand::Profiles { profiles, rate_hz, bytes, packets } => {
            print_profiles(&profiles, Traffic { rate_hz, bytes, packets })?
        }
        NetemCommand::Status { link, json, client } => {
            let (keys, zenoh, timeout) = client.open().await?;
            let status = control::status(&zenoh, &keys, &link, timeout).await;
            close(zenoh).await?;
            let status = status?;
            if json {
                println!("{}", serde_json::to_string_pretty(&status)?);
            } else {
                print_status(&status);
            }
        }
        NetemCommand::Set { link, profile, client } => {
            let message = if LinkProfile::shipped(&profile).is_some() {
                profile
            } else {
                let p = LinkProfile::load(&profile)?; // checked here first
                toml::to_string(&p)?
            };
            let (keys, zenoh, timeout) = client.open().await?;
            let status = control::set_profile(&zenoh, &keys, &link, &message, timeout).await;
            close(zenoh).await?;
            print_status(&status?);
        }
    }
    Ok(())
}
