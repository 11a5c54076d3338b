//! A running link with its Zenoh control: [`LinkService`] owns the proxy and the control
//! state (pure, testable without Zenoh); [`serve`] puts it on Zenoh; [`set_profile`] and
//! [`status`] are the client side the CLI and the sweep use.

use std::future::Future;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use serde::{Deserialize, Serialize};

use cpml_endpoint::query::{first_reply, QueryError};
use cpml_proto::keys::Keys;
use netem::profiles::LinkProfile;
use netem::proxy::{Proxy, ProxyStats, Transport};
use netem::sched::SchedulingReport;

use crate::config::ResolvedLink;

/// Largest control message accepted.
pub const MAX_CONTROL_BYTES: usize = 64 * 1024;

/// What a link reports on `netem/<name>/stats`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NetemStatus {
    /// Link name.
    pub link: String,
    /// `udp` or `tcp`.
    pub transport: Transport,
    /// Where clients connect.
    pub listen: SocketAddr,
    /// Where traffic goes.
    pub upstream: SocketAddr,
    /// Name of the profile in force.
    pub profile: String,
    /// Profile changes applied so far (0: the starting profile).
    pub generation: u64,
    /// Control messages accepted.
    pub control_accepted: u64,
    /// Control messages refused.
    pub control_rejected: u64,
    /// Why the last refused message was refused.
    pub last_rejection: Option<String>,
    /// The proxy's counters.
    pub stats: ProxyStats,
    /// What the delivery threads got of the scheduling asked for.
    #[serde(default)]
    pub scheduling: SchedulingReport,
}

/// Why a control message was refused (the link keeps its profile).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ControlError {
    /// Over [`MAX_CONTROL_BYTES`].
    #[error("control message of {0} bytes; at most {MAX_CONTROL_BYTES}")]
    TooLarge(usize),
    /// Not text.
    #[error("control message is not UTF-8 text")]
    NotUtf8,
    /// Nothing in it.
    #[error("empty control message: send a profile name or a profile in TOML")]
    Empty,
    /// A name that is no shipped profile.
    #[error("unknown profile {name:?}; shipped: {shipped}")]
    UnknownProfile {
        /// The name sent.
        name: String,
        /// The shipped names.
        shipped: String,
    },
    /// A profile that does not parse or validate.
    #[error(transparent)]
    Profile(#[from] netem::profile::LoadError),
    /// The proxy refused the profile.
    #[error("the link refused the profile: {0}")]
    Proxy(netem::profile::ProfileError),
}

/// Parses a control message: a shipped profile's name, or a link profile as TOML. Files are
/// not read on a remote's behalf: a table or trace must come with its values inline (`cpml
/// netem set FILE` loads the file and sends them).
pub fn parse_control(payload: &[u8]) -> Result<LinkProfile, ControlError> {
    if payload.len() > MAX_CONTROL_BYTES {
        return Err(ControlError::TooLarge(payload.len()));
    }
    let text = std::str::from_utf8(payload).map_err(|_| ControlError::NotUtf8)?;
    let word = text.trim();
    if word.is_empty() {
        return Err(ControlError::Empty);
    }
    if !word.contains(['=', '\n', '[']) {
        return LinkProfile::shipped(word).ok_or_else(|| ControlError::UnknownProfile {
            name: word.to_owned(),
            shipped: LinkProfile::builtin_names().collect::<Vec<_>>().join(", "),
        });
    }
    Ok(LinkProfile::from_toml_inline(text, "control message")?)
}

struct ControlState {
    profile: LinkProfile,
    generation: u64,
    accepted: u64,
    rejected: u64,
    last_rejection: Option<String>,
}

/// One running link and its control state.
pub struct LinkService {
    link: ResolvedLink,
    proxy: Proxy,
    state: Mutex<ControlState>,
}

impl LinkService {
    /// Starts the link's proxy.
    pub fn start(link: ResolvedLink) -> std::io::Result<LinkService> {
        let c = &link.config;
        let proxy = Proxy::start(c.transport, link.listen, link.upstream, &link.profile, c.seed, link.options)?;
        let state = ControlState {
            profile: link.profile.clone(),
            generation: 0,
            accepted: 0,
            rejected: 0,
            last_rejection: None,
        };
        Ok(LinkService { link, proxy, state: Mutex::new(state) })
    }

    fn state(&self) -> MutexGuard<'_, ControlState> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The link's name.
    pub fn name(&self) -> &str {
        &self.link.config.name
    }

    /// Where clients connect (the bound address, so port 0 in the config is resolved).
    pub fn local_addr(&self) -> SocketAddr {
        self.proxy.local_addr()
    }

    /// Applies a control message, or refuses and counts it (the link keeps its profile).
    pub fn apply(&self, payload: &[u8]) -> Result<NetemStatus, ControlError> {
        let result = parse_control(payload).and_then(|p| {
            self.proxy.set_profile(&p).map_err(ControlError::Proxy)?;
            Ok(p)
        });
        {
            let mut s = self.state();
            match &result {
                Ok(p) => {
                    s.profile = p.clone();
                    s.generation += 1;
                    s.accepted += 1;
                }
                Err(e) => {
                    s.rejected += 1;
                    s.last_rejection = Some(e.to_string());
                }
            }
        }
        match result {
            Ok(p) => {
                tracing::info!(link = self.name(), profile = p.name, "profile changed");
                Ok(self.status())
            }
            Err(e) => {
                tracing::warn!(link = self.name(), "control message refused: {e}");
                Err(e)
            }
        }
    }

    /// The profile in force.
    pub fn profile(&self) -> LinkProfile {
        self.state().profile.clone()
    }

    /// The status report.
    pub fn status(&self) -> NetemStatus {
        let s = self.state();
        NetemStatus {
            link: self.name().to_owned(),
            transport: self.proxy.transport(),
            listen: self.local_addr(),
            upstream: self.link.upstream,
            profile: s.profile.name.clone(),
            generation: s.generation,
            control_accepted: s.accepted,
            control_rejected: s.rejected,
            last_rejection: s.last_rejection.clone(),
            stats: self.proxy.stats(),
            scheduling: self.proxy.scheduling(),
        }
    }
}

/// Zenoh refused a declaration.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct DeclareError(String);

fn zenoh_error(what: &str, e: impl std::fmt::Display) -> DeclareError {
    DeclareError(format!("{what}: {e}"))
}

/// Serves every link's control and statistics on `session` until `shutdown` completes.
pub async fn serve(
    session: &zenoh::Session,
    keys: &Keys,
    links: &[Arc<LinkService>],
    shutdown: impl Future<Output = ()>,
) -> Result<(), DeclareError> {
    let mut tasks = tokio::task::JoinSet::new();
    let mut subscribers = Vec::new();
    for link in links {
        let config_key = keys.netem_config(link.name());
        let l = link.clone();
        subscribers.push(
            session
                .declare_subscriber(&config_key)
                .callback(move |s| {
                    let _ = l.apply(&s.payload().to_bytes());
                })
                .await
                .map_err(|e| zenoh_error(&format!("subscribing to {config_key}"), e))?,
        );
        let config_q = session
            .declare_queryable(&config_key)
            .await
            .map_err(|e| zenoh_error(&format!("declaring {config_key}"), e))?;
        let stats_key = keys.netem_stats(link.name());
        let stats_q = session
            .declare_queryable(&stats_key)
            .await
            .map_err(|e| zenoh_error(&format!("declaring {stats_key}"), e))?;
        let l = link.clone();
        tasks.spawn(async move {
            while let Ok(q) = config_q.recv_async().await {
                let answer = match q.payload() {
                    Some(p) => l.apply(&p.to_bytes()).map(|status| json(&status)).map_err(|e| e.to_string()),
                    None => toml::to_string_pretty(&l.profile()).map_err(|e| e.to_string()),
                };
                let _ = match answer {
                    Ok(text) => q.reply(q.key_expr().clone(), text).await,
                    Err(e) => q.reply_err(e).await,
                };
            }
        });
        let l = link.clone();
        tasks.spawn(async move {
            while let Ok(q) = stats_q.recv_async().await {
                let _ = q.reply(q.key_expr().clone(), json(&l.status())).await;
            }
        });
    }
    shutdown.await;
    tasks.abort_all();
    drop(subscribers);
    Ok(())
}

fn json(status: &NetemStatus) -> String {
    serde_json::to_string(status).unwrap_or_default()
}

fn decode_status(key: String, bytes: &[u8]) -> Result<NetemStatus, QueryError> {
    serde_json::from_slice(bytes).map_err(|e| QueryError::BadReply { key, message: e.to_string() })
}

/// Changes link `link`'s profile (a shipped name or profile TOML) and returns its new status.
pub async fn set_profile(
    session: &zenoh::Session,
    keys: &Keys,
    link: &str,
    message: &str,
    timeout: Duration,
) -> Result<NetemStatus, QueryError> {
    let key = keys.netem_config(link);
    let bytes = first_reply(session, &key, Some(message.as_bytes().to_vec()), timeout).await?;
    decode_status(key, &bytes)
}

/// Link `link`'s status.
pub async fn status(
    session: &zenoh::Session,
    keys: &Keys,
    link: &str,
    timeout: Duration,
) -> Result<NetemStatus, QueryError> {
    let key = keys.netem_stats(link);
    let bytes = first_reply(session, &key, None, timeout).await?;
    decode_status(key, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_messages_parse_or_say_why_not() {
        assert_eq!(parse_control(b" lte\n").unwrap().name, "lte");
        let toml = "name = 'mine'\n[uplink]\ndelay_ms = 3.0\n";
        assert_eq!(parse_control(toml.as_bytes()).unwrap().uplink.delay_ms, 3.0);
        for (msg, why) in [
            (&b"7g"[..], "unknown profile"),
            (b"", "empty"),
            (b"\xff\xfe", "UTF-8"),
            (b"name = 'x'\n[uplink]\ndelay_ms = -1.0\n", "uplink.delay_ms"),
            (b"name = 'x'\n[uplink.loss]\nmodel = 'bernoulli'\np = 2.0\n", "uplink.loss.p"),
            (b"name = 'x'\n[uplink.jitter]\ndistribution = 'lognormal'\n", "lognormal"),
            (b"name = 'x'\n[uplink.jitter]\ndistribution = 'table'\ntable_file = '/etc/passwd'\n", "table_file"),
            (b"name = 'x'\n[downlink]\ndelay_trace = { file = '/etc/passwd' }\n", "downlink.delay_trace.file"),
            (b"name = 'x'\n[uplink]\ndelivery_trace = { file = '/etc/shadow' }\n", "files are not read"),
            (b"name = [", "control message"),
        ] {
            let e = parse_control(msg).unwrap_err().to_string();
            assert!(e.contains(why), "{:?}: {e}", String::from_utf8_lossy(msg));
        }
        // a loaded profile travels whole: its histogram's values are in the message
        let measured = LinkProfile::shipped("5g-urllc-mmw-measured").unwrap();
        let sent = toml::to_string(&LinkProfile { name: "copy".into(), ..measured.clone() }).unwrap();
        assert_eq!(parse_control(sent.as_bytes()).unwrap().uplink, measured.uplink);
        let e = parse_control(&vec![b'#'; MAX_CONTROL_BYTES + 1]).unwrap_err();
        assert_eq!(e, ControlError::TooLarge(MAX_CONTROL_BYTES + 1));
    }
}
