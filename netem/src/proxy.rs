//! Either front-end behind one interface: what the `netem` service and the sweep start, drive
//! and read.

use std::io;
use std::net::SocketAddr;

use serde::{Deserialize, Serialize};

use crate::link::LinkStats;
use crate::profile::ProfileError;
use crate::profiles::LinkProfile;
use crate::sched::{Scheduling, SchedulingReport};
use crate::stream::StreamStats;
use crate::tcp::TcpProxy;
use crate::udp::{UdpOptions, UdpProxy};

/// Which transport a link carries (and which Zenoh transport runs through it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Transport {
    /// Datagrams: loss is loss.
    Udp,
    /// A byte stream: loss becomes retransmission delay.
    Tcp,
}

impl Transport {
    /// `udp` or `tcp`, as in a Zenoh endpoint.
    pub fn as_str(self) -> &'static str {
        match self {
            Transport::Udp => "udp",
            Transport::Tcp => "tcp",
        }
    }
}

impl std::fmt::Display for Transport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A name that is no transport.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown transport {0:?}: expected udp or tcp")]
pub struct UnknownTransport(pub String);

impl std::str::FromStr for Transport {
    type Err = UnknownTransport;
    fn from_str(s: &str) -> Result<Self, UnknownTransport> {
        match s {
            "udp" => Ok(Transport::Udp),
            "tcp" => Ok(Transport::Tcp),
            other => Err(UnknownTransport(other.to_owned())),
        }
    }
}

/// Counters of one direction of a proxy.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct DirectionStats {
    /// The link model's counters (for TCP: segments, including re-sends).
    pub link: LinkStats,
    /// The stream's counters (TCP only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stream: Option<StreamStats>,
}

/// Counters of a proxy.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ProxyStats {
    /// Client → upstream.
    pub uplink: DirectionStats,
    /// Upstream → client.
    pub downlink: DirectionStats,
    /// Clients seen (UDP: source addresses; TCP: connections).
    pub clients: u64,
}

/// A running proxy of either transport.
pub enum Proxy {
    /// Datagram proxy.
    Udp(UdpProxy),
    /// Stream proxy, and the scheduling it was asked for (its threads stay in the normal
    /// class, its sockets keep the kernel's buffers).
    Tcp(TcpProxy, Scheduling),
}

impl Proxy {
    /// Starts a `transport` proxy from `listen` to `upstream` with `profile`'s two directions;
    /// a UDP proxy runs with `options` (receive buffers, scheduling).
    pub fn start(
        transport: Transport,
        listen: SocketAddr,
        upstream: SocketAddr,
        profile: &LinkProfile,
        seed: u64,
        options: UdpOptions,
    ) -> io::Result<Proxy> {
        let (up, down) = (profile.uplink.clone(), profile.downlink.clone());
        Ok(match transport {
            Transport::Udp => Proxy::Udp(UdpProxy::start_with(listen, upstream, up, down, seed, options)?),
            Transport::Tcp => Proxy::Tcp(
                TcpProxy::start(listen, upstream, up, down, profile.retransmit_ms, seed)?,
                options.scheduling,
            ),
        })
    }

    /// What the delivery threads got of the scheduling asked for.
    pub fn scheduling(&self) -> SchedulingReport {
        match self {
            Proxy::Udp(p) => p.scheduling(),
            Proxy::Tcp(_, asked) => SchedulingReport {
                refused: (asked.realtime || asked.cpu.is_some())
                    .then(|| "the TCP proxy's threads run in the normal class, unpinned".to_owned())
                    .into_iter()
                    .collect(),
                ..Default::default()
            },
        }
    }

    /// The transport.
    pub fn transport(&self) -> Transport {
        match self {
            Proxy::Udp(_) => Transport::Udp,
            Proxy::Tcp(..) => Transport::Tcp,
        }
    }

    /// Where clients send or connect.
    pub fn local_addr(&self) -> SocketAddr {
        match self {
            Proxy::Udp(p) => p.local_addr(),
            Proxy::Tcp(p, _) => p.local_addr(),
        }
    }

    /// Applies `profile` to both directions; an invalid one is refused and nothing changes.
    pub fn set_profile(&self, profile: &LinkProfile) -> Result<(), ProfileError> {
        let (up, down) = (profile.uplink.clone(), profile.downlink.clone());
        match self {
            Proxy::Udp(p) => p.set_profiles(up, down),
            Proxy::Tcp(p, _) => p.set_profiles(up, down, profile.retransmit_ms),
        }
    }

    /// Counters so far.
    pub fn stats(&self) -> ProxyStats {
        match self {
            Proxy::Udp(p) => {
                let (up, down) = p.stats();
                ProxyStats {
                    uplink: DirectionStats { link: up, stream: None },
                    downlink: DirectionStats { link: down, stream: None },
                    clients: p.clients() as u64,
                }
            }
            Proxy::Tcp(p, _) => {
                let ([(ul, us), (dl, ds)], connections) = p.stats();
                ProxyStats {
                    uplink: DirectionStats { link: ul, stream: Some(us) },
                    downlink: DirectionStats { link: dl, stream: Some(ds) },
                    clients: connections as u64,
                }
            }
        }
    }

    /// Stops it.
    pub fn stop(self) {
        match self {
            Proxy::Udp(p) => drop(p.stop()),
            Proxy::Tcp(p, _) => p.stop(),
        }
    }
}
