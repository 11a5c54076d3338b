//! What every CPML binary shares at its edge: the Zenoh endpoint arguments (spelled as in
//! Zenoh's own tools), their translation into a [`zenoh::Config`], and logging setup.
//!
//! [`EndpointArgs`] is both a clap `Args` group (flatten it into a binary's CLI) and a serde
//! table (the `[zenoh]` section of a binary's TOML file). [`EndpointArgs::overridden_by`]
//! layers the command line over the file; [`EndpointArgs::to_zenoh_config`] builds the config:
//! the Zenoh JSON5 file first, then mode, endpoints, scouting and `--cfg` overrides.
//!
//! ```
//! use cpml_endpoint::{EndpointArgs, Mode};
//! let args = EndpointArgs { mode: Some(Mode::Peer), listen: vec!["tcp/127.0.0.1:0".into()], no_multicast_scouting: true, ..Default::default() };
//! let config = args.to_zenoh_config().unwrap();
//! ```
#![deny(missing_docs)]

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

pub mod access;
pub mod query;
mod shutdown;
pub mod tls;

pub use shutdown::{unix_now_ns, Shutdown};

/// Zenoh session mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Talks to other peers directly (default).
    Peer,
    /// Connects through a router.
    Client,
    /// Routes for others.
    Router,
}

impl Mode {
    fn as_str(self) -> &'static str {
        match self {
            Mode::Peer => "peer",
            Mode::Client => "client",
            Mode::Router => "router",
        }
    }
}

/// The Zenoh endpoint flags of every CPML binary (the same names as Zenoh's examples).
#[derive(Debug, Clone, Default, PartialEq, clap::Args, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EndpointArgs {
    /// Zenoh configuration file (JSON5), applied before every other endpoint setting.
    #[arg(long = "zenoh-config", env = "CPML_ZENOH_CONFIG", value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Zenoh config override as KEY:VALUE with a JSON5 value, e.g. `transport/shared_memory/enabled:false`.
    #[arg(long = "cfg", value_name = "KEY:VALUE")]
    pub cfg: Vec<String>,
    /// Session mode [default: peer].
    #[arg(short = 'm', long, env = "CPML_MODE", value_enum)]
    pub mode: Option<Mode>,
    /// Endpoint to connect to, e.g. `tcp/127.0.0.1:7447` (repeatable; comma-separated in the env).
    #[arg(short = 'e', long = "connect", env = "CPML_CONNECT", value_delimiter = ',', value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Endpoint to listen on, e.g. `tcp/0.0.0.0:7447` (repeatable; comma-separated in the env).
    #[arg(short = 'l', long = "listen", env = "CPML_LISTEN", value_delimiter = ',', value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Disable multicast scouting (peers then find each other only through --connect/--listen).
    #[arg(long, env = "CPML_NO_MULTICAST_SCOUTING")]
    pub no_multicast_scouting: bool,
    /// User name to authenticate with to a router that requires it (docs/security.md).
    #[arg(long = "zenoh-user", env = "CPML_ZENOH_USER", value_name = "USER")]
    pub user: Option<String>,
    /// Password of `--zenoh-user` (prefer the environment variable or the config file to the
    /// command line, where other users of the machine can read it).
    #[arg(long = "zenoh-password", env = "CPML_ZENOH_PASSWORD", value_name = "PASSWORD", hide_env_values = true)]
    pub password: Option<String>,
    /// Seconds to keep trying when the session cannot connect at start (a client whose
    /// router is not up yet) [default: 30 for the servers, agents and links; 0 for cpml's
    /// commands].
    #[arg(long = "connect-retry-s", env = "CPML_CONNECT_RETRY_S", value_name = "SECONDS")]
    pub connect_retry_s: Option<f64>,
    /// The CA certificate (PEM) that signed the router's: sessions connecting to `tls/…`
    /// endpoints accept only a router it vouches for (`cpml deploy init --tls` writes ca.pem).
    #[arg(long = "tls-ca", env = "CPML_TLS_CA", value_name = "FILE")]
    pub tls_ca: Option<PathBuf>,
    /// This session's certificate (PEM), presented on its `tls/…` listen endpoints.
    #[arg(long = "tls-cert", env = "CPML_TLS_CERT", value_name = "FILE", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// The private key (PEM) of `--tls-cert`.
    #[arg(long = "tls-key", env = "CPML_TLS_KEY", value_name = "FILE", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
}

/// An endpoint setting Zenoh refused.
#[derive(Debug, thiserror::Error)]
pub enum EndpointError {
    /// The Zenoh config file could not be loaded.
    #[error("zenoh config file {path}: {message}")]
    ConfigFile {
        /// File path.
        path: String,
        /// Zenoh's message.
        message: String,
    },
    /// The session did not open (the message says what to check).
    #[error("{0}")]
    Open(String),
    /// A field has an invalid value.
    #[error("{field} = {value}: {message}")]
    Field {
        /// Flag or config key, e.g. `connect` or `cfg scouting/delay`.
        field: String,
        /// The value given.
        value: String,
        /// Why it was refused.
        message: String,
    },
}

fn check_endpoint(field: &str, e: &str) -> Result<(), EndpointError> {
    let bad = |message: &str| EndpointError::Field {
        field: field.to_owned(),
        value: e.to_owned(),
        message: message.to_owned(),
    };
    let (proto, addr) = e.split_once('/').ok_or_else(|| bad("expected PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447"))?;
    if !["tcp", "udp", "tls"].contains(&proto) {
        return Err(bad("this build supports the tcp, udp and tls transports"));
    }
    if addr.is_empty() || !addr.contains(':') {
        return Err(bad("expected HOST:PORT after the protocol"));
    }
    Ok(())
}

/// What `--print-config` shows instead of a password.
pub const REDACTED: &str = "<redacted>";

impl EndpointArgs {
    /// The TLS settings: each file must exist; a `tls/` endpoint needs its side's files.
    fn set_tls(
        &self,
        set: &mut impl FnMut(&str, &str, String) -> Result<(), EndpointError>,
    ) -> Result<(), EndpointError> {
        let uses_tls = |list: &[String]| list.iter().any(|e| e.starts_with("tls/"));
        let missing = |field: &str, value: &str, message: &str| EndpointError::Field {
            field: field.to_owned(),
            value: value.to_owned(),
            message: message.to_owned(),
        };
        if uses_tls(&self.connect) && self.tls_ca.is_none() {
            return Err(missing(
                "connect",
                &self.connect.join(","),
                "a tls/ endpoint needs --tls-ca, the CA that signed the router's certificate",
            ));
        }
        if uses_tls(&self.listen) && self.tls_cert.is_none() {
            return Err(missing("listen", &self.listen.join(","), "a tls/ endpoint needs --tls-cert and --tls-key"));
        }
        if self.tls_cert.is_some() != self.tls_key.is_some() {
            return Err(missing("tls-cert", "", "--tls-cert and --tls-key go together"));
        }
        for (field, key, file) in [
            ("tls-ca", "transport/link/tls/root_ca_certificate", &self.tls_ca),
            ("tls-cert", "transport/link/tls/listen_certificate", &self.tls_cert),
            ("tls-key", "transport/link/tls/listen_private_key", &self.tls_key),
        ] {
            let Some(path) = file else { continue };
            let shown = path.display().to_string();
            if !path.is_file() {
                return Err(missing(field, &shown, "no such file"));
            }
            set(field, key, serde_json::Value::from(shown.as_str()).to_string())?;
        }
        Ok(())
    }

    /// The same settings with the password replaced by [`REDACTED`], for printing: a
    /// configuration shown on a terminal or in a log never carries the secret.
    pub fn redacted(&self) -> EndpointArgs {
        EndpointArgs { password: self.password.as_ref().map(|_| REDACTED.to_owned()), ..self.clone() }
    }

    /// `self` (the command line) over `file` (the config file): every setting given on the
    /// command line wins; lists replace, they do not append.
    pub fn overridden_by(self, cli: EndpointArgs) -> EndpointArgs {
        EndpointArgs {
            zenoh_config: cli.zenoh_config.or(self.zenoh_config),
            cfg: if cli.cfg.is_empty() { self.cfg } else { cli.cfg },
            mode: cli.mode.or(self.mode),
            connect: if cli.connect.is_empty() { self.connect } else { cli.connect },
            listen: if cli.listen.is_empty() { self.listen } else { cli.listen },
            no_multicast_scouting: cli.no_multicast_scouting || self.no_multicast_scouting,
            user: cli.user.or(self.user),
            password: cli.password.or(self.password),
            connect_retry_s: cli.connect_retry_s.or(self.connect_retry_s),
            tls_ca: cli.tls_ca.or(self.tls_ca),
            tls_cert: cli.tls_cert.or(self.tls_cert),
            tls_key: cli.tls_key.or(self.tls_key),
        }
    }

    /// Builds the Zenoh configuration; errors name the offending flag or key.
    pub fn to_zenoh_config(&self) -> Result<zenoh::Config, EndpointError> {
        let mut config = match &self.zenoh_config {
            Some(path) => zenoh::Config::from_file(path)
                .map_err(|e| EndpointError::ConfigFile { path: path.display().to_string(), message: e.to_string() })?,
            None => zenoh::Config::default(),
        };
        let mut set = |field: &str, key: &str, value: String| {
            config.insert_json5(key, &value).map_err(|e| EndpointError::Field {
                field: field.to_owned(),
                value,
                message: e.to_string(),
            })
        };
        if let Some(mode) = self.mode {
            set("mode", "mode", format!("\"{}\"", mode.as_str()))?;
        }
        for (field, list) in [("connect", &self.connect), ("listen", &self.listen)] {
            for e in list {
                check_endpoint(field, e)?;
            }
            if !list.is_empty() {
                let json = serde_json::to_string(list).map_err(|e| EndpointError::Field {
                    field: field.to_owned(),
                    value: list.join(","),
                    message: e.to_string(),
                })?;
                set(field, &format!("{field}/endpoints"), json)?;
            }
        }
        self.set_tls(&mut set)?;
        if self.no_multicast_scouting {
            set("no_multicast_scouting", "scouting/multicast/enabled", "false".to_owned())?;
        }
        match (&self.user, &self.password) {
            (Some(user), Some(password)) => {
                let json = |v: &str| serde_json::Value::from(v).to_string();
                set("zenoh-user", "transport/auth/usrpwd/user", json(user))?;
                set("zenoh-password", "transport/auth/usrpwd/password", json(password))?;
            }
            (None, None) => {}
            _ => {
                return Err(EndpointError::Field {
                    field: "zenoh-user".into(),
                    value: self.user.clone().unwrap_or_default(),
                    message: "a user needs a password and a password a user".into(),
                })
            }
        }
        for kv in &self.cfg {
            let (key, value) = kv.split_once(':').ok_or_else(|| EndpointError::Field {
                field: "cfg".to_owned(),
                value: kv.clone(),
                message: "expected KEY:VALUE".to_owned(),
            })?;
            set(&format!("cfg {key}"), key, value.to_owned())?;
        }
        Ok(config)
    }
}

/// The largest message a CPML server or router reassembles from the network, bytes. Zenoh's
/// own default is 1 GiB; every CPML message is far below this, so a larger one can only be a
/// mistake or an attack, and Zenoh's defragmenter drops it before it takes that memory.
pub const MAX_MESSAGE_BYTES: usize = 1 << 20;

const MAX_MESSAGE_KEY: &str = "transport/link/rx/max_message_size";

/// Lowers Zenoh's receive limit (`transport/link/rx/max_message_size`) to
/// [`MAX_MESSAGE_BYTES`] unless the configuration (a file or `--cfg`) already set its own.
fn limit_message_size(config: &mut zenoh::Config) -> Result<(), EndpointError> {
    let zenoh_default = (1usize << 30).to_string();
    let current = config.get_json(MAX_MESSAGE_KEY).unwrap_or_default();
    if current == zenoh_default {
        config.insert_json5(MAX_MESSAGE_KEY, &MAX_MESSAGE_BYTES.to_string()).map_err(|e| EndpointError::Field {
            field: MAX_MESSAGE_KEY.to_owned(),
            value: MAX_MESSAGE_BYTES.to_string(),
            message: e.to_string(),
        })?;
    }
    Ok(())
}

impl EndpointArgs {
    /// The Zenoh configuration of a session that receives from robots it cannot trust (the
    /// fusion server, a router): [`EndpointArgs::to_zenoh_config`] with Zenoh's receive limit
    /// lowered to [`MAX_MESSAGE_BYTES`] (unless the configuration sets its own).
    pub fn to_receiving_zenoh_config(&self) -> Result<zenoh::Config, EndpointError> {
        let mut config = self.to_zenoh_config()?;
        limit_message_size(&mut config)?;
        Ok(config)
    }
}

impl EndpointArgs {
    /// A peer that finds others only through `listen` / `connect` (no multicast scouting):
    /// what in-process demos and loopback tests use.
    pub fn peer(listen: &[String], connect: &[String]) -> Self {
        EndpointArgs {
            mode: Some(Mode::Peer),
            listen: listen.to_vec(),
            connect: connect.to_vec(),
            no_multicast_scouting: true,
            ..Default::default()
        }
    }
}

impl EndpointArgs {
    /// A client of the session at `connect` (no multicast scouting). A client talks only
    /// through the session it connects to, so a robot behind an emulated link cannot bypass
    /// it by gossiping its way to other peers directly.
    pub fn client(connect: &[String]) -> Self {
        EndpointArgs {
            mode: Some(Mode::Client),
            connect: connect.to_vec(),
            no_multicast_scouting: true,
            ..Default::default()
        }
    }
}

/// How long the long-running binaries keep trying to connect at start unless told otherwise.
pub const DEFAULT_CONNECT_RETRY: std::time::Duration = std::time::Duration::from_secs(30);

impl EndpointArgs {
    /// Opens the session `config` describes (built from these args), trying again with a
    /// growing pause (0.25 s doubling to 4 s) for `connect_retry_s` seconds, or `default_retry`
    /// when unset, while it cannot connect; each failed try is logged with what to check.
    pub async fn open_session(
        &self,
        config: zenoh::Config,
        default_retry: std::time::Duration,
    ) -> Result<zenoh::Session, EndpointError> {
        let retry = match self.connect_retry_s {
            Some(s) if s.is_finite() && (0.0..=86_400.0).contains(&s) => std::time::Duration::from_secs_f64(s),
            Some(s) => {
                return Err(EndpointError::Field {
                    field: "connect-retry-s".into(),
                    value: s.to_string(),
                    message: "must be a number of seconds in [0, 86400]".into(),
                })
            }
            None => default_retry,
        };
        let deadline = tokio::time::Instant::now() + retry;
        let mut pause = std::time::Duration::from_millis(250);
        loop {
            match zenoh::open(config.clone()).await {
                Ok(session) => return Ok(session),
                Err(e) => {
                    let message = self.explain_open_failure(&e.to_string());
                    if tokio::time::Instant::now() + pause > deadline {
                        return Err(EndpointError::Open(message));
                    }
                    tracing::warn!("{message}; trying again in {:.2} s", pause.as_secs_f64());
                    tokio::time::sleep(pause).await;
                    pause = (pause * 2).min(std::time::Duration::from_secs(4));
                }
            }
        }
    }

    /// Zenoh's message for a session that did not open, with what to check: a client that
    /// cannot connect may have the wrong endpoint, a router that is not up, or a login the
    /// router refused (Zenoh reports all three alike).
    fn explain_open_failure(&self, zenoh: &str) -> String {
        let endpoints = self.connect.join(",");
        match (zenoh.contains("Unable to connect"), &self.user) {
            (true, Some(user)) => format!(
                "cannot connect to {endpoints} as user {user:?}: is the router up there, and are the user and \
                 password the router's (a refused login looks like an unreachable router)? Zenoh: {zenoh}"
            ),
            (true, None) => format!(
                "cannot connect to {endpoints}: is a router or peer listening there (a router that requires a \
                 login refuses sessions without --zenoh-user)? Zenoh: {zenoh}"
            ),
            (false, _) => format!("opening the zenoh session: {zenoh}"),
        }
    }
}

/// Waits until `session` is connected to the session `zid` (as a peer or through it as a
/// router), polling for at most `timeout`; whether it is.
pub async fn wait_connected(
    session: &zenoh::Session,
    zid: zenoh::session::ZenohId,
    timeout: std::time::Duration,
) -> bool {
    let deadline = tokio::time::Instant::now() + timeout;
    loop {
        let info = session.info();
        if info.peers_zid().await.any(|z| z == zid) || info.routers_zid().await.any(|z| z == zid) {
            return true;
        }
        if tokio::time::Instant::now() >= deadline {
            return false;
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
}

/// A configuration file or value a binary cannot run with.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("reading {path}: {source}")]
    Io {
        /// Path.
        path: String,
        /// Cause.
        source: std::io::Error,
    },
    /// Invalid TOML, a field of the wrong type or an unknown field.
    #[error("{path}: {message}")]
    Parse {
        /// Path (or another name for the text).
        path: String,
        /// The parser's message (names the field and line).
        message: String,
    },
    /// A value out of range.
    #[error("{field}: {message}")]
    Invalid {
        /// Field name.
        field: &'static str,
        /// What is wrong.
        message: String,
    },
    /// A value out of range in a list or table whose path is built at run time
    /// (`regions.area[1].x_max_m`).
    #[error("{field}: {message}")]
    InvalidAt {
        /// Field path.
        field: String,
        /// What is wrong.
        message: String,
    },
}

/// Parses TOML text into a binary's config; `origin` names it in errors.
pub fn config_from_toml<T: serde::de::DeserializeOwned>(text: &str, origin: &str) -> Result<T, ConfigError> {
    toml::from_str(text).map_err(|e| ConfigError::Parse { path: origin.to_owned(), message: e.to_string() })
}

/// Reads a binary's TOML config file.
pub fn config_from_file<T: serde::de::DeserializeOwned>(path: &std::path::Path) -> Result<T, ConfigError> {
    let text =
        std::fs::read_to_string(path).map_err(|source| ConfigError::Io { path: path.display().to_string(), source })?;
    config_from_toml(&text, &path.display().to_string())
}

/// Completes on SIGINT (Ctrl-C) or SIGTERM: the binaries' shutdown future.
pub async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let Ok(mut term) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) else {
            let _ = ctrl_c.await;
            return;
        };
        tokio::select! { _ = ctrl_c => {}, _ = term.recv() => {} }
    }
    #[cfg(not(unix))]
    let _ = ctrl_c.await;
    tracing::info!("shutting down");
}

/// Makes a closed standard output (`cpml … | head`) end the program quietly with exit code 0,
/// as Unix tools do, instead of a panic report and exit code 101: Rust ignores SIGPIPE, so a
/// write to a closed pipe fails, and `println!` panics on it. Call it first in `main`.
pub fn quiet_broken_pipe() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let message = info
            .payload()
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| info.payload().downcast_ref::<&str>().copied())
            .unwrap_or("");
        if message.starts_with("failed printing to stdout") && message.contains("Broken pipe") {
            std::process::exit(0);
        }
        default(info);
    }));
}

/// A binary's exit: success, or the error with its causes ([`error_chain`]) on stderr and
/// exit code 2.
pub fn exit_code<E>(program: &str, result: Result<(), E>) -> std::process::ExitCode
where
    E: std::ops::Deref<Target = dyn std::error::Error + Send + Sync + 'static>,
{
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{program}: {}", error_chain(&*e));
            std::process::ExitCode::from(2)
        }
    }
}

/// An error and its causes, `: `-separated, like anyhow's `{:#}` but without a cause its error's
/// text already ends with: the library errors quote their source (`reading {path}: {source}`)
/// so that they read whole on their own, and `{:#}` printed the OS error twice.
pub fn error_chain(error: &(dyn std::error::Error + 'static)) -> String {
    let mut text = error.to_string();
    let mut cause = error.source();
    while let Some(c) = cause {
        let c_text = c.to_string();
        if !text.ends_with(&c_text) {
            text.push_str(": ");
            text.push_str(&c_text);
        }
        cause = c.source();
    }
    text
}

/// Logs to stderr through `tracing`, filtered by `RUST_LOG` (default: `info`, zenoh at `warn`).
pub fn init_tracing() {
    init_tracing_with_default("info,zenoh=warn,zenoh_transport=warn");
}

/// Like [`init_tracing`] with another filter when `RUST_LOG` is unset (e.g. `warn` for a
/// command whose progress bar would drown in its components' logs).
pub fn init_tracing_with_default(filter: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(filter));
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).try_init();
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A context layer over a library error, as a binary's `anyhow` context adds one.
    #[derive(Debug, thiserror::Error)]
    #[error("starting the server")]
    struct Starting(#[source] ConfigError);

    #[test]
    fn an_error_chain_names_each_cause_once() {
        let missing = std::env::temp_dir().join(format!("cpml-no-such-config-{}.toml", std::process::id()));
        let e = config_from_file::<EndpointArgs>(&missing).unwrap_err();
        let text = error_chain(&Starting(e));
        assert!(text.starts_with(&format!("starting the server: reading {}: ", missing.display())), "{text}");
        assert_eq!(text.matches("os error 2").count(), 1, "{text}");
    }

    #[test]
    fn a_printed_config_never_carries_the_password() {
        let args = EndpointArgs { user: Some("robot1".into()), password: Some("hunter2".into()), ..Default::default() };
        let shown = toml::to_string(&args.redacted()).unwrap();
        assert!(!shown.contains("hunter2") && shown.contains(REDACTED) && shown.contains("robot1"), "{shown}");
        assert_eq!(EndpointArgs::default().redacted().password, None, "no password, nothing to hide");
    }

    #[test]
    fn cli_overrides_file_and_lists_replace() {
        let file =
            EndpointArgs { mode: Some(Mode::Client), connect: vec!["tcp/10.0.0.1:7447".into()], ..Default::default() };
        let cli = EndpointArgs { connect: vec!["tcp/127.0.0.1:7447".into()], ..Default::default() };
        let merged = file.overridden_by(cli);
        assert_eq!(merged.mode, Some(Mode::Client));
        assert_eq!(merged.connect, vec!["tcp/127.0.0.1:7447".to_owned()]);
    }

    #[test]
    fn bad_endpoints_and_overrides_name_the_field() {
        let e = EndpointArgs { connect: vec!["127.0.0.1:7447".into()], ..Default::default() }
            .to_zenoh_config()
            .unwrap_err();
        assert!(e.to_string().starts_with("connect = 127.0.0.1:7447"), "{e}");
        let e = EndpointArgs { listen: vec!["quic/127.0.0.1:7447".into()], ..Default::default() }
            .to_zenoh_config()
            .unwrap_err();
        assert!(e.to_string().starts_with("listen"), "{e}");
        let e = EndpointArgs { cfg: vec!["no/such/key:1".into()], ..Default::default() }.to_zenoh_config().unwrap_err();
        assert!(e.to_string().starts_with("cfg no/such/key"), "{e}");
        let e = EndpointArgs { cfg: vec!["novalue".into()], ..Default::default() }.to_zenoh_config().unwrap_err();
        assert!(e.to_string().contains("KEY:VALUE"), "{e}");
    }

    #[test]
    fn valid_settings_build_a_config() {
        let args = EndpointArgs {
            mode: Some(Mode::Router),
            listen: vec!["tcp/127.0.0.1:0".into(), "udp/127.0.0.1:0".into()],
            no_multicast_scouting: true,
            cfg: vec!["timestamping/enabled:true".into()],
            ..Default::default()
        };
        let config = args.to_zenoh_config().unwrap();
        let get = |key: &str| config.get_json(key).unwrap().replace(' ', "");
        assert_eq!(get("mode"), "\"router\"");
        assert_eq!(get("listen/endpoints"), "[\"tcp/127.0.0.1:0\",\"udp/127.0.0.1:0\"]");
        assert_eq!(get("scouting/multicast/enabled"), "false");
        assert_eq!(get("timestamping/enabled"), "true");
    }

    #[test]
    fn receiving_sessions_reassemble_at_most_a_mebibyte_unless_told_otherwise() {
        let limit = |args: &EndpointArgs| args.to_receiving_zenoh_config().unwrap().get_json(MAX_MESSAGE_KEY).unwrap();
        assert_eq!(limit(&EndpointArgs::default()), MAX_MESSAGE_BYTES.to_string());
        let own = EndpointArgs { cfg: vec![format!("{MAX_MESSAGE_KEY}:4096")], ..Default::default() };
        assert_eq!(limit(&own), "4096", "the operator's own limit stands");
        let plain = EndpointArgs::default().to_zenoh_config().unwrap().get_json(MAX_MESSAGE_KEY).unwrap();
        assert_eq!(plain, (1u64 << 30).to_string(), "other sessions keep Zenoh's default");
    }
}
