//! User-space link emulation for CPML (the kernel here has no `sch_netem`, and it must work
//! unprivileged anyway).
//!
//! [`link::Link`] is one direction of a link as a sans-IO state machine: `send(now, packet)`,
//! `poll_transmit(now)`, `poll_timeout()`. It never reads a clock and draws all randomness from
//! its seed, so statistical tests run millions of packets in simulated time. [`profile`] holds
//! the settings as data (TOML) with field-naming validation, [`profiles`] the shipped links.
//! [`stream::StreamLink`] turns a link into a TCP-like byte stream (loss becomes retransmission
//! delay). The front-ends put links on real traffic: `udp::UdpProxy` (datagrams),
//! `tcp::TcpProxy` (streams), `proxy::Proxy` (either), with a high-resolution scheduler
//! (`sched`).
//!
//! ```
//! use netem::link::{Fate, Link, Packet};
//! use netem::profile::DirectionProfile;
//! let mut link = Link::new(DirectionProfile { delay_ms: 0.5, ..Default::default() }, 7).unwrap();
//! assert_eq!(link.send(0, Packet { bytes: vec![1, 2, 3], flow: 0 }), Fate::Scheduled(500_000));
//! assert!(link.poll_transmit(499_999).is_none());
//! assert_eq!(link.poll_transmit(500_000).unwrap().bytes, vec![1, 2, 3]);
//! ```
#![deny(missing_docs)]

pub mod achieved;
pub mod link;
pub mod profile;
pub mod profiles;
#[cfg(target_os = "linux")]
pub mod proxy;
#[cfg(target_os = "linux")]
pub mod sched;
pub mod stream;
#[cfg(target_os = "linux")]
pub mod tcp;
pub mod trace;
#[cfg(target_os = "linux")]
pub mod udp;
