//! `netem`: runs emulated links between robots and the server (or router), with their control
//! and statistics on Zenoh (`<prefix>/netem/<link>/config|stats`).

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::Context;
use clap::Parser;

use cpml_endpoint::EndpointArgs;
use cpml_proto::keys::Keys;
use netem::profiles::LinkProfile;
use netem::proxy::Transport;
use netem_node::config::{LinkConfig, NetemConfig};
use netem_node::control::{self, LinkService};

/// User-space link emulation for CPML: UDP and TCP proxies with 6G / 5G / Wi-Fi link models.
///
/// Links come from --config (TOML, `[[link]]` tables) and/or one link given by flags
/// (--link, --transport, --listen-addr, --upstream, --profile, --seed) or their environment
/// variables. The Zenoh flags are for the control session.
#[derive(Debug, Parser)]
#[command(version)]
struct Cli {
    /// Config file (TOML); see netem-node/netem.example.toml.
    #[arg(long, env = "CPML_NETEM_CONFIG", value_name = "FILE")]
    config: Option<PathBuf>,
    /// Name of a link given by flags (replaces a configured link of that name).
    #[arg(long, env = "CPML_NETEM_LINK")]
    link: Option<String>,
    /// Its transport.
    #[arg(long, env = "CPML_NETEM_TRANSPORT", default_value = "udp")]
    transport: Transport,
    /// Where its clients connect, HOST:PORT.
    #[arg(long, env = "CPML_NETEM_LISTEN_ADDR")]
    listen_addr: Option<String>,
    /// Where its traffic goes, HOST:PORT.
    #[arg(long, env = "CPML_NETEM_UPSTREAM")]
    upstream: Option<String>,
    /// Its profile: a shipped name or a profile file.
    #[arg(long, env = "CPML_NETEM_PROFILE", default_value = "ideal")]
    profile: String,
    /// Its seed.
    #[arg(long, env = "CPML_NETEM_SEED", default_value_t = 0)]
    seed: u64,
    /// Run the UDP links' delivery threads in the real-time class (SCHED_FIFO; needs
    /// CAP_SYS_NICE, e.g. `cap_add: [SYS_NICE]` in Compose): overrides `[scheduling] realtime`.
    /// Refused, the links run in the normal class and their status says why.
    #[arg(long, env = "CPML_NETEM_REALTIME")]
    realtime: Option<bool>,
    /// Key expression prefix.
    #[arg(long, env = "CPML_KEY_PREFIX")]
    key_prefix: Option<String>,
    /// List the shipped profiles and exit.
    #[arg(long)]
    list_profiles: bool,
    /// Print the effective configuration as TOML and exit.
    #[arg(long)]
    print_config: bool,
    #[command(flatten)]
    endpoint: EndpointArgs,
}

impl Cli {
    fn into_config(self) -> anyhow::Result<NetemConfig> {
        let mut c: NetemConfig = match &self.config {
            Some(path) => cpml_endpoint::config_from_file(path)?,
            None => NetemConfig::default(),
        };
        if let Some(p) = self.key_prefix {
            c.key_prefix = p;
        }
        if let Some(realtime) = self.realtime {
            c.scheduling.realtime = realtime;
        }
        if let Some(name) = self.link {
            let field = |f: &str| {
                format!("--{f} (or CPML_NETEM_{}) is required with --link", f.to_uppercase().replace('-', "_"))
            };
            let link = LinkConfig {
                name,
                transport: self.transport,
                listen: self.listen_addr.with_context(|| field("listen-addr"))?,
                upstream: self.upstream.with_context(|| field("upstream"))?,
                profile: self.profile,
                seed: self.seed,
            };
            c.links.retain(|l| l.name != link.name);
            c.links.push(link);
        }
        c.zenoh = c.zenoh.overridden_by(self.endpoint);
        Ok(c)
    }
}

async fn run() -> anyhow::Result<()> {
    let cli = Cli::parse();
    if cli.list_profiles {
        print!("{}", LinkProfile::shipped_summary());
        return Ok(());
    }
    let print = cli.print_config;
    let config = cli.into_config()?;
    if print {
        let shown = NetemConfig { zenoh: config.zenoh.redacted(), ..config };
        print!("{}", toml::to_string_pretty(&shown).context("serialising the configuration")?);
        return Ok(());
    }
    let keys = Keys::new(&config.key_prefix).context("key_prefix")?;
    let links = config.resolve()?;
    let zenoh =
        config.zenoh.open_session(config.zenoh.to_zenoh_config()?, cpml_endpoint::DEFAULT_CONNECT_RETRY).await?;
    let mut services = Vec::new();
    for link in links {
        let (name, transport, upstream) = (link.config.name.clone(), link.config.transport, link.upstream);
        let service = LinkService::start(link).with_context(|| format!("starting link {name}"))?;
        tracing::info!(
            link = name,
            %transport,
            listen = %service.local_addr(),
            %upstream,
            profile = service.profile().name,
            "link up"
        );
        services.push(Arc::new(service));
    }
    control::serve(&zenoh, &keys, &services, cpml_endpoint::shutdown_signal()).await?;
    for s in &services {
        tracing::info!(link = s.name(), stats = ?s.status().stats, "link down");
    }
    zenoh.close().await.map_err(|e| anyhow::anyhow!("closing the zenoh session: {e}"))?;
    Ok(())
}

#[tokio::main]
async fn main() -> ExitCode {
    cpml_endpoint::quiet_broken_pipe();
    cpml_endpoint::init_tracing();
    cpml_endpoint::exit_code("netem", run().await)
}
