//! The one port allocator: a loopback port free for both TCP and UDP (a hub listens on both
//! at one port when its robots' links are UDP), never handed out twice by this process.
//!
//! Another process can still take the port between the check and the bind; tests and
//! in-process systems on one machine do not race each other for it, since each call of this
//! process gets a port no earlier call got.

use std::collections::BTreeSet;
use std::net::{TcpListener, UdpSocket};
use std::sync::Mutex;

static HANDED_OUT: Mutex<BTreeSet<u16>> = Mutex::new(BTreeSet::new());

/// A loopback port that is free now for TCP and UDP.
pub fn free_loopback_port() -> std::io::Result<u16> {
    for _ in 0..64 {
        let tcp = TcpListener::bind("127.0.0.1:0")?;
        let port = tcp.local_addr()?.port();
        if UdpSocket::bind(("127.0.0.1", port)).is_err() {
            continue;
        }
        let mut handed = HANDED_OUT.lock().unwrap_or_else(|e| e.into_inner());
        if handed.insert(port) {
            return Ok(port);
        }
    }
    Err(std::io::Error::new(std::io::ErrorKind::AddrInUse, "no loopback port free for both TCP and UDP"))
}

/// A TCP endpoint (`tcp/127.0.0.1:PORT`) on a port from [`free_loopback_port`].
pub fn free_tcp_endpoint() -> std::io::Result<String> {
    Ok(format!("tcp/127.0.0.1:{}", free_loopback_port()?))
}

#[cfg(test)]
mod tests {
    #[test]
    fn ports_are_not_handed_out_twice() {
        let ports: Vec<u16> = (0..20).map(|_| super::free_loopback_port().unwrap()).collect();
        let unique: std::collections::BTreeSet<_> = ports.iter().collect();
        assert_eq!(unique.len(), ports.len());
    }
}
