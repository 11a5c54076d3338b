//! `cpml router`: a Zenoh router (the project's own, instead of `zenohd`), and `cpml deploy
//! init`: the router configuration and credentials of a secured deployment (docs/security.md).

use std::path::PathBuf;

use anyhow::Context;

use cpml_endpoint::access::{router_config, Credentials, Role};
use cpml_endpoint::{EndpointArgs, Mode};

/// Arguments of `cpml router`.
#[derive(Debug, clap::Args)]
pub struct RouterArgs {
    #[command(flatten)]
    endpoint: EndpointArgs,
}

/// Runs a router until SIGINT/SIGTERM: mode router and `tcp/0.0.0.0:7447` unless the flags or
/// the `--zenoh-config` file say otherwise (e.g. the file `cpml deploy init` writes).
pub async fn run(args: RouterArgs) -> anyhow::Result<()> {
    let mut endpoint = args.endpoint;
    if endpoint.mode.is_none() && endpoint.zenoh_config.is_none() {
        endpoint.mode = Some(Mode::Router);
    }
    if endpoint.listen.is_empty() && endpoint.zenoh_config.is_none() {
        endpoint.listen = vec!["tcp/0.0.0.0:7447".into()];
    }
    let config = endpoint.to_receiving_zenoh_config()?;
    let router = zenoh::open(config).await.map_err(|e| anyhow::anyhow!("starting the router: {e}"))?;
    tracing::info!(zid = %router.zid(), "router up");
    cpml_endpoint::shutdown_signal().await;
    router.close().await.map_err(|e| anyhow::anyhow!("closing the router: {e}"))
}

/// `cpml deploy …`
#[derive(Debug, clap::Subcommand)]
pub enum DeployCommand {
    /// Write a secured deployment: router config, credentials, TLS certificates, env and Compose file.
    Init(InitArgs),
}

/// Where a deployment's router listens unless told otherwise.
const DEFAULT_LISTEN: &str = "tls/0.0.0.0:7447";

/// Arguments of `cpml deploy init`.
#[derive(Debug, clap::Args)]
pub struct InitArgs {
    /// Directory to write router.json5, credentials.txt, credentials.env, the TLS certificates
    /// (ca/ca.pem, ca-key.pem, router.pem, router-key.pem) and the Compose file
    /// (docker-compose.yml) into.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Robot ids: a list (1,2,5), a range (1..10) or both; each gets a user, a link and an
    /// agent.
    #[arg(long, default_value = "1,2", value_parser = |s: &str| cpml_system::compose::parse_robots(s).map_err(|e| e.reason()))]
    robots: std::vec::Vec<u32>,
    /// Split the hall into these regions (e.g. west,east): a router and a fusion server per
    /// region, the routers in a mesh, the robots shared out in id order (docs/regions.md).
    #[arg(long, value_parser = |s: &str| cpml_system::compose::parse_regions(s).map_err(|e| e.reason()))]
    regions: Option<std::vec::Vec<String>>,
    /// The layout whose arena the regions split into equal east–west bands (the servers'
    /// files name the bands; CPML_LAYOUT at `up` chooses the hall they run).
    #[arg(long, default_value = "layout1", requires = "regions")]
    layout: String,
    /// Key expression prefix.
    #[arg(long, default_value = "cpml")]
    key_prefix: String,
    /// Endpoints the router listens on (every link is TLS: tcp/ here means tls/ on that
    /// address).
    #[arg(long, value_delimiter = ',', default_value = DEFAULT_LISTEN)]
    listen: Vec<String>,
    /// Where the router will find credentials.txt (its path inside the router's container).
    #[arg(long, default_value = "/etc/cpml/credentials.txt")]
    dictionary_path: String,
    /// Make new passwords even if credentials.txt exists (every participant needs the new
    /// ones) and a new certificate authority.
    #[arg(long)]
    rotate: bool,
    /// Names and addresses the sessions reach the router by (the router certificate's
    /// subject alternative names) [default: router (router-<region> for each region),
    /// localhost, 127.0.0.1 and netem<i> for each robot's link].
    #[arg(long, value_delimiter = ',')]
    tls_names: Vec<String>,
}

pub fn run_deploy(cmd: DeployCommand) -> anyhow::Result<()> {
    let DeployCommand::Init(args) = cmd;
    let regions = args.regions.clone().unwrap_or_default();
    let mesh = !regions.is_empty();
    let compose = cpml_system::compose::compose_file(&args.robots, &regions, ".")?;
    let region_configs = match mesh {
        true => {
            let layout = cpml_world::Layout::load(&args.layout).context("--layout")?;
            cpml_system::compose::region_server_configs(&regions, &layout.arena)?
        }
        false => Vec::new(),
    };
    cpml_proto::keys::Keys::new(&args.key_prefix).context("--key-prefix")?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let dictionary = args.out.join("credentials.txt");
    let mut credentials = match std::fs::read_to_string(&dictionary) {
        Ok(text) if !args.rotate => {
            Credentials::parse(&text).map_err(|e| anyhow::anyhow!("{}: {e}", dictionary.display()))?
        }
        _ => Credentials(Default::default()),
    };
    // roles new to the deployment (e.g. an added robot) get a password; existing ones keep theirs
    let fresh = Credentials::generate(&Role::all(&args.robots, mesh)).context("reading random bytes")?;
    for (user, password) in fresh.0 {
        credentials.0.entry(user).or_insert(password);
    }
    let listen: Vec<String> = args.listen.iter().map(|e| e.replacen("tcp/", "tls/", 1)).collect();
    let mut config = router_config(&args.key_prefix, &args.robots, &listen, &args.dictionary_path, mesh);
    let write = |name: &str, text: String, private: bool| -> anyhow::Result<()> {
        let path = args.out.join(name);
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
        if private {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600))
                .with_context(|| format!("protecting {}", path.display()))?;
        }
        println!("wrote {}", path.display());
        Ok(())
    };
    {
        // the CA certificate alone in ca/, which every container mounts; its key stays here
        std::fs::create_dir_all(args.out.join("ca")).with_context(|| format!("creating {}/ca", args.out.display()))?;
        let ca_path = args.out.join("ca/ca.pem");
        let ca = match (std::fs::read_to_string(&ca_path), std::fs::read_to_string(args.out.join("ca-key.pem"))) {
            (Ok(certificate), Ok(private_key)) if !args.rotate => cpml_endpoint::tls::Pem { certificate, private_key },
            _ => cpml_endpoint::tls::new_ca()?,
        };
        let names = match args.tls_names.is_empty() {
            true => cpml_system::compose::router_names(&regions)
                .into_iter()
                .chain(["localhost", "127.0.0.1"].map(str::to_owned))
                .chain(args.robots.iter().map(|id| format!("netem{id}")))
                .collect(),
            false => args.tls_names.clone(),
        };
        // a new router certificate every time, so added robots' link names are in it; every
        // router of a mesh has this one (its common name is how routers know each other)
        let router = cpml_endpoint::tls::router_certificate(&ca, &names)?;
        write("ca/ca.pem", ca.certificate, false)?;
        write("ca-key.pem", ca.private_key, true)?;
        write("router.pem", router.certificate, false)?;
        write("router-key.pem", router.private_key, true)?;
        let dir = std::path::Path::new(&args.dictionary_path).parent().unwrap_or(std::path::Path::new("."));
        config["transport"]["link"] = serde_json::json!({ "tls": {
            "listen_certificate": dir.join("router.pem"),
            "listen_private_key": dir.join("router-key.pem"),
        }});
    }
    write("router.json5", serde_json::to_string_pretty(&config)? + "\n", false)?;
    write("credentials.txt", credentials.dictionary(), true)?;
    // what every later compose command needs, so `--env-file credentials.env` is all it takes
    // (the shell's environment still wins over the file)
    let secrets_dir = std::fs::canonicalize(&args.out).with_context(|| format!("resolving {}", args.out.display()))?;
    let mut env = format!(
        "# written by cpml deploy init: pass it to every docker-compose command with --env-file\n\
         CPML_SECRETS_DIR={}\n",
        secrets_dir.display()
    );
    match mesh {
        false => env.push_str("CPML_ROUTER_PORT=7447\n"),
        true => env.extend(
            regions
                .iter()
                .enumerate()
                .map(|(i, r)| format!("{}={}\n", cpml_system::compose::region_env("ROUTER_PORT", r), 7447 + i)),
        ),
    }
    env.extend(Role::all(&args.robots, mesh).into_iter().filter_map(|role| {
        let user = role.user();
        credentials.password(role).map(|p| format!("CPML_PASSWORD_{}={p}\n", user.to_uppercase()))
    }));
    write("credentials.env", env, true)?;
    if mesh {
        std::fs::create_dir_all(args.out.join("regions"))
            .with_context(|| format!("creating {}/regions", args.out.display()))?;
        for (region, text) in region_configs {
            write(&format!("regions/server-{region}.toml"), text, false)?;
        }
    }
    write("docker-compose.yml", compose, false)?;
    Ok(())
}
