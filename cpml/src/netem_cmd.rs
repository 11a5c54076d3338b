//! `cpml netem`: the links of a running system, over Zenoh: status, profile changes, the
//! shipped profiles.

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
    /// List the shipped profiles.
    Profiles,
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
        NetemCommand::Profiles => print!("{}", LinkProfile::shipped_summary()),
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
