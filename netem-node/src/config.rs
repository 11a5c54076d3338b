//! The `netem` binary's configuration: the links it runs and its Zenoh endpoint.

use std::net::{SocketAddr, ToSocketAddrs};

use serde::{Deserialize, Serialize};

use cpml_endpoint::EndpointArgs;
use netem::profiles::LinkProfile;
use netem::proxy::Transport;
use netem::sched::{Scheduling, RECEIVE_BUFFER_BYTES};
use netem::udp::UdpOptions;

/// A configuration value the service cannot run with; names the field.
#[derive(Debug, thiserror::Error)]
#[error("{field}: {message}")]
pub struct NetemConfigError {
    /// The field, e.g. `link[0].upstream`.
    pub field: String,
    /// What is wrong.
    pub message: String,
}

/// One emulated link.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkConfig {
    /// Name in the control keys (`netem/<name>/...`): letters, digits, `-` and `_`.
    pub name: String,
    /// `udp` or `tcp`: which Zenoh transport the link carries.
    pub transport: Transport,
    /// Where clients (the robot's Zenoh session) connect, `HOST:PORT`.
    pub listen: String,
    /// Where traffic goes (the server's or router's Zenoh listener), `HOST:PORT`.
    pub upstream: String,
    /// A shipped profile's name or a profile file.
    #[serde(default = "ideal")]
    pub profile: String,
    /// Seed of the link's randomness.
    #[serde(default)]
    pub seed: u64,
}

fn ideal() -> String {
    "ideal".into()
}

fn default_receive_buffer() -> usize {
    RECEIVE_BUFFER_BYTES
}

fn default_prefix() -> String {
    "cpml".into()
}

/// The service's configuration file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetemConfig {
    /// Key expression prefix.
    #[serde(default = "default_prefix")]
    pub key_prefix: String,
    /// The control session's endpoint.
    #[serde(default)]
    pub zenoh: EndpointArgs,
    /// How the UDP links' delivery threads are scheduled (`realtime`, `priority`, `cpu`).
    #[serde(default)]
    pub scheduling: Scheduling,
    /// Receive buffer of each UDP link's input sockets, bytes: what waits there while a
    /// delivery thread is late (the default holds 250 ms of 10 K datagrams/s of 1.5 kB).
    #[serde(default = "default_receive_buffer")]
    pub receive_buffer_bytes: usize,
    /// The links.
    #[serde(default, rename = "link")]
    pub links: Vec<LinkConfig>,
}

impl Default for NetemConfig {
    fn default() -> Self {
        NetemConfig {
            key_prefix: default_prefix(),
            zenoh: EndpointArgs::default(),
            scheduling: Scheduling::default(),
            receive_buffer_bytes: RECEIVE_BUFFER_BYTES,
            links: Vec::new(),
        }
    }
}

/// A link ready to start: addresses resolved, profile loaded.
#[derive(Debug, Clone)]
pub struct ResolvedLink {
    /// The configuration it came from.
    pub config: LinkConfig,
    /// Listen address.
    pub listen: SocketAddr,
    /// Upstream address.
    pub upstream: SocketAddr,
    /// The starting profile.
    pub profile: LinkProfile,
    /// How a UDP link runs: receive buffers, its threads' scheduling.
    pub options: UdpOptions,
}

fn resolve(field: &str, addr: &str) -> Result<SocketAddr, NetemConfigError> {
    let bad = |message: String| NetemConfigError { field: field.to_owned(), message };
    addr.to_socket_addrs()
        .map_err(|e| bad(format!("{addr:?}: {e} (expected HOST:PORT)")))?
        .next()
        .ok_or_else(|| bad(format!("{addr:?} resolves to no address")))
}

impl LinkConfig {
    /// Checks the name, resolves the addresses and loads the profile.
    pub fn resolve(&self, index: usize) -> Result<ResolvedLink, NetemConfigError> {
        let field = |f: &str| format!("link[{index}].{f}");
        let name_ok = !self.name.is_empty()
            && self.name.len() <= 64
            && self.name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
        if !name_ok {
            return Err(NetemConfigError {
                field: field("name"),
                message: format!("{:?}: 1–64 letters, digits, '-' or '_'", self.name),
            });
        }
        Ok(ResolvedLink {
            config: self.clone(),
            listen: resolve(&field("listen"), &self.listen)?,
            upstream: resolve(&field("upstream"), &self.upstream)?,
            profile: LinkProfile::load(&self.profile)
                .map_err(|e| NetemConfigError { field: field("profile"), message: e.to_string() })?,
            options: UdpOptions::default(),
        })
    }
}

impl NetemConfig {
    /// Resolves every link; the error names the first bad field.
    pub fn resolve(&self) -> Result<Vec<ResolvedLink>, NetemConfigError> {
        cpml_proto::keys::Keys::new(&self.key_prefix)
            .map_err(|e| NetemConfigError { field: "key_prefix".into(), message: e.to_string() })?;
        if self.links.is_empty() {
            return Err(NetemConfigError { field: "link".into(), message: "no links configured".into() });
        }
        let options = UdpOptions { receive_buffer_bytes: self.receive_buffer_bytes, scheduling: self.scheduling };
        options
            .validate()
            .map_err(|e| NetemConfigError { field: e.field.clone(), message: format!("{}: {}", e.value, e.reason) })?;
        let links: Vec<ResolvedLink> = self
            .links
            .iter()
            .enumerate()
            .map(|(i, l)| Ok(ResolvedLink { options, ..l.resolve(i)? }))
            .collect::<Result<_, NetemConfigError>>()?;
        for (i, l) in self.links.iter().enumerate() {
            if self.links[..i].iter().any(|o| o.name == l.name) {
                return Err(NetemConfigError {
                    field: format!("link[{i}].name"),
                    message: format!("{:?} is used twice", l.name),
                });
            }
        }
        Ok(links)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Vec<ResolvedLink>, String> {
        let c: NetemConfig = toml::from_str(text).map_err(|e| e.to_string())?;
        c.resolve().map_err(|e| e.to_string())
    }

    #[test]
    fn a_good_file_resolves_and_bad_fields_are_named() {
        let ok = "[[link]]\nname = 'robot1'\ntransport = 'udp'\nlisten = '127.0.0.1:7451'\nupstream = '127.0.0.1:7447'\nprofile = '5g-urllc'\n";
        let links = parse(ok).unwrap();
        assert_eq!(links[0].profile.name, "5g-urllc");
        for (text, field) in [
            (ok.replace("'udp'", "'sctp'"), "sctp"),
            (ok.replace("robot1", "robot 1"), "link[0].name"),
            (ok.replace("127.0.0.1:7447", "nowhere"), "link[0].upstream"),
            (ok.replace("5g-urllc", "7g"), "link[0].profile"),
            (format!("{ok}{ok}"), "link[1].name"),
            (ok.replace("profile", "profil"), "profil"),
            (String::new(), "link"),
            (format!("[scheduling]\nrealtime = true\npriority = 0\n{ok}"), "scheduling.priority"),
            (format!("[scheduling]\ncpu = 100000\n{ok}"), "scheduling.cpu"),
            (format!("[scheduling]\nrealtim = true\n{ok}"), "realtim"),
            (format!("receive_buffer_bytes = 10\n{ok}"), "receive_buffer_bytes"),
        ] {
            let e = parse(&text).unwrap_err();
            assert!(e.contains(field), "{text}: {e}");
        }
    }
}
