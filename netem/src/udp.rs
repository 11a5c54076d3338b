//! A UDP datagram proxy that puts a [`Link`] on each direction of the path between clients
//! and an upstream address (Zenoh's `udp/` transport runs through it unchanged).
//!
//! One thread per direction, no async runtime: it owns its `Link` and its input sockets and
//! sleeps in `ppoll` ([`crate::sched`]) until the next delivery or arrival, so a datagram
//! crosses no thread hand-off and a 0.1 ms link is emulated to microseconds. Each client
//! address gets its own upstream socket, so the upstream's replies find their way back.

use std::collections::HashMap;
use std::io;
use std::net::{SocketAddr, UdpSocket};
use std::os::fd::AsRawFd;
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Instant;

use crate::link::{Link, LinkStats, Packet};
use crate::profile::{DirectionProfile, ProfileError};
use crate::sched::{
    enable_receive_timestamps, precise_timers_for_this_thread, recv_stamped, size_receive_buffer, socket_drops,
    wait_ns, wait_readable, ArrivalClock, Scheduling, SchedulingReport, RECEIVE_BUFFER_BYTES,
};

/// How a proxy runs: its sockets' receive buffers and its threads' scheduling.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UdpOptions {
    /// Receive buffer per input socket, bytes.
    pub receive_buffer_bytes: usize,
    /// The delivery threads' scheduling class and CPU.
    pub scheduling: Scheduling,
}

impl UdpOptions {
    /// Largest receive buffer one may ask for, bytes.
    pub const MAX_RECEIVE_BUFFER_BYTES: usize = 1 << 30;

    /// Checks the fields; the error names the bad one.
    pub fn validate(&self) -> Result<(), ProfileError> {
        if !(4096..=Self::MAX_RECEIVE_BUFFER_BYTES).contains(&self.receive_buffer_bytes) {
            return Err(ProfileError {
                field: "receive_buffer_bytes".into(),
                value: self.receive_buffer_bytes.to_string(),
                reason: "must be in 4096..=1073741824",
            });
        }
        self.scheduling.validate()
    }
}

impl Default for UdpOptions {
    fn default() -> Self {
        UdpOptions { receive_buffer_bytes: RECEIVE_BUFFER_BYTES, scheduling: Scheduling::default() }
    }
}

/// How often a direction reads its input sockets' kernel drop counters, ns.
const DROP_CHECK_NS: i64 = 20_000_000;

/// Prepares an input socket: kernel receive stamps and a receive buffer of `bytes`.
fn prepare_input(sock: &UdpSocket, bytes: usize) {
    enable_receive_timestamps(sock.as_raw_fd());
    size_receive_buffer(sock.as_raw_fd(), bytes);
}

/// Largest datagram carried.
const MAX_DATAGRAM: usize = 65_536;

enum Control {
    Profile(Box<DirectionProfile>),
    Flow(u32, Arc<UdpSocket>),
    Stop,
}

/// Where a direction's scheduler sends what its link delivers; false when the datagram could
/// not be sent (counted with the instrument's drops).
type Deliver = Box<dyn FnMut(Packet) -> bool + Send>;

/// Reads each input socket's kernel drop counter into `drops`. The sockets are the proxy's
/// own, made for it, so their counters start at 0 with the proxy.
fn read_drops(inputs: &[(u32, Arc<UdpSocket>)], drops: &mut [u64]) {
    for ((_, s), seen) in inputs.iter().zip(drops.iter_mut()) {
        *seen = socket_drops(s.as_raw_fd()).unwrap_or(*seen);
    }
}

/// Shares the link's counters with `instrument_drops` datagrams lost by the proxy itself.
fn publish(stats: &Mutex<LinkStats>, link: &Link, instrument_drops: u64) {
    if let Ok(mut s) = stats.lock() {
        *s = LinkStats { instrument_drops, ..link.stats() };
    }
}

/// One direction: a single thread owns the link and its input sockets, sleeping in `ppoll`
/// until the next delivery or arrival, so a datagram passes no thread hand-off.
#[allow(clippy::too_many_arguments)]
fn direction(
    options: UdpOptions,
    scheduled: Arc<Mutex<SchedulingReport>>,
    mut link: Link,
    epoch: Instant,
    inbox: Inbox,
    mut inputs: Vec<(u32, Arc<UdpSocket>)>,
    mut deliver: Deliver,
    stats: Arc<Mutex<LinkStats>>,
    flow_of: impl Fn(SocketAddr) -> u32,
) {
    precise_timers_for_this_thread();
    let receive_buffer_bytes = options.receive_buffer_bytes;
    let report = options.scheduling.apply_to_this_thread();
    for why in &report.refused {
        tracing::warn!("netem UDP proxy thread: {why}; timing under load will suffer");
    }
    *scheduled.lock().unwrap_or_else(|p| p.into_inner()) = report;
    let now = || epoch.elapsed().as_nanos() as i64;
    let clock = ArrivalClock::new(now());
    for (_, s) in &inputs {
        prepare_input(s, receive_buffer_bytes);
    }
    let mut buf = vec![0u8; MAX_DATAGRAM];
    let mut drops = vec![0u64; inputs.len()];
    let mut drops_checked = now() - DROP_CHECK_NS;
    let mut failed_sends = 0u64;
    loop {
        let t = now();
        while let Some(p) = link.poll_transmit(t) {
            failed_sends += u64::from(!deliver(p));
        }
        if t - drops_checked >= DROP_CHECK_NS {
            drops_checked = t;
            read_drops(&inputs, &mut drops);
        }
        publish(&stats, &link, drops.iter().sum::<u64>() + failed_sends);
        let mut fds: Vec<_> = inputs.iter().map(|(_, s)| s.as_raw_fd()).collect();
        fds.push(inbox.wake.as_raw_fd());
        let ready = wait_readable(&fds, wait_ns(link.poll_timeout(), now()));
        for (i, (flow, sock)) in inputs.iter().enumerate() {
            if !ready[i] {
                continue;
            }
            while let Ok((n, from, stamp)) = recv_stamped(sock.as_raw_fd(), &mut buf) {
                let flow = if *flow == u32::MAX { flow_of(from) } else { *flow };
                link.send(clock.arrival(stamp, now()), Packet { bytes: buf[..n].to_vec(), flow });
            }
        }
        if ready[ready.len() - 1] {
            while inbox.wake.recv(&mut buf).is_ok() {}
            while let Ok(c) = inbox.control.try_recv() {
                match c {
                    Control::Profile(p) => {
                        // validated by the caller; a refusal here keeps the last good profile
                        let _ = link.set_profile(*p);
                    }
                    Control::Flow(flow, sock) => {
                        prepare_input(&sock, receive_buffer_bytes);
                        drops.push(0);
                        inputs.push((flow, sock));
                    }
                    Control::Stop => {
                        // the last drops, so a stopped proxy's counters are complete
                        read_drops(&inputs, &mut drops);
                        publish(&stats, &link, drops.iter().sum::<u64>() + failed_sends);
                        return;
                    }
                }
            }
        }
    }
}

/// A socket pair to wake a direction's `ppoll` (the receiving end is non-blocking).
fn wake_pair() -> io::Result<(UdpSocket, UdpSocket)> {
    let rx = UdpSocket::bind(("127.0.0.1", 0))?;
    rx.set_nonblocking(true)?;
    let tx = UdpSocket::bind(("127.0.0.1", 0))?;
    tx.connect(rx.local_addr()?)?;
    Ok((tx, rx))
}

/// The receiving side of a direction's control: messages, and the socket that wakes `ppoll`.
struct Inbox {
    wake: UdpSocket,
    control: Receiver<Control>,
}

struct Waker {
    tx: Sender<Control>,
    wake: UdpSocket,
}

impl Waker {
    fn send(&self, c: Control) {
        if self.tx.send(c).is_ok() {
            let _ = self.wake.send(&[1]);
        }
    }
}

/// A running proxy.
pub struct UdpProxy {
    local: SocketAddr,
    flows: Arc<Mutex<Vec<SocketAddr>>>,
    up: Arc<Waker>,
    down: Arc<Waker>,
    stats: [Arc<Mutex<LinkStats>>; 2],
    scheduled: Arc<Mutex<SchedulingReport>>,
    threads: Vec<JoinHandle<()>>,
}

impl UdpProxy {
    /// Listens on `listen` for clients and forwards to `upstream` through `uplink`; replies come
    /// back through `downlink`. Seeds: `seed` (uplink) and `seed + 1` (downlink). Default
    /// [`UdpOptions`]: [`RECEIVE_BUFFER_BYTES`] per input socket, normal scheduling.
    pub fn start(
        listen: SocketAddr,
        upstream: SocketAddr,
        uplink: DirectionProfile,
        downlink: DirectionProfile,
        seed: u64,
    ) -> io::Result<UdpProxy> {
        UdpProxy::start_with(listen, upstream, uplink, downlink, seed, UdpOptions::default())
    }

    /// [`UdpProxy::start`] with `options`.
    pub fn start_with(
        listen: SocketAddr,
        upstream: SocketAddr,
        uplink: DirectionProfile,
        downlink: DirectionProfile,
        seed: u64,
        options: UdpOptions,
    ) -> io::Result<UdpProxy> {
        options.validate().map_err(|e| io::Error::new(io::ErrorKind::InvalidInput, e.to_string()))?;
        let scheduled: Arc<Mutex<SchedulingReport>> = Arc::default();
        let invalid = |e: ProfileError| io::Error::new(io::ErrorKind::InvalidInput, e.to_string());
        let up_link = Link::new(uplink, seed).map_err(invalid)?;
        let down_link = Link::new(downlink, seed.wrapping_add(1)).map_err(invalid)?;
        let client_sock = Arc::new(UdpSocket::bind(listen)?);
        client_sock.set_nonblocking(true)?;
        let local = client_sock.local_addr()?;
        let epoch = Instant::now();
        let flows: Arc<Mutex<Vec<SocketAddr>>> = Arc::default();
        let stats = [Arc::new(Mutex::new(LinkStats::default())), Arc::new(Mutex::new(LinkStats::default()))];
        let (up_wake_tx, up_wake_rx) = wake_pair()?;
        let (down_wake_tx, down_wake_rx) = wake_pair()?;
        let (up_ctl_tx, up_ctl_rx) = mpsc::channel();
        let (down_ctl_tx, down_ctl_rx) = mpsc::channel();
        let up = Arc::new(Waker { tx: up_ctl_tx, wake: up_wake_tx });
        let down = Arc::new(Waker { tx: down_ctl_tx, wake: down_wake_tx });
        let mut threads = Vec::new();

        // uplink: client socket in, one upstream socket per client flow out
        {
            let (down, stats, flows) = (down.clone(), stats[0].clone(), flows.clone());
            let mut upstream_socks: HashMap<u32, Arc<UdpSocket>> = HashMap::new();
            let deliver: Deliver = Box::new(move |p: Packet| {
                let sock = match upstream_socks.get(&p.flow) {
                    Some(s) => s.clone(),
                    None => {
                        let Ok(s) = UdpSocket::bind(("127.0.0.1", 0)).or_else(|_| UdpSocket::bind(("0.0.0.0", 0)))
                        else {
                            return false;
                        };
                        if s.connect(upstream).is_err() || s.set_nonblocking(true).is_err() {
                            return false;
                        }
                        let s = Arc::new(s);
                        // the downlink reads the upstream's replies from this socket
                        down.send(Control::Flow(p.flow, s.clone()));
                        upstream_socks.insert(p.flow, s.clone());
                        s
                    }
                };
                sock.send(&p.bytes).is_ok()
            });
            let flow_of = move |from: SocketAddr| {
                let mut f = flows.lock().unwrap_or_else(|p| p.into_inner());
                match f.iter().position(|a| *a == from) {
                    Some(i) => i as u32,
                    None => {
                        f.push(from);
                        (f.len() - 1) as u32
                    }
                }
            };
            let inputs = vec![(u32::MAX, client_sock.clone())];
            let scheduled = scheduled.clone();
            threads.push(std::thread::Builder::new().name("netem-udp-uplink".into()).spawn(move || {
                direction(
                    options,
                    scheduled,
                    up_link,
                    epoch,
                    Inbox { wake: up_wake_rx, control: up_ctl_rx },
                    inputs,
                    deliver,
                    stats,
                    flow_of,
                )
            })?);
        }

        // downlink: upstream sockets in (added as flows appear), the client socket out
        {
            let (sock, flows, stats) = (client_sock, flows.clone(), stats[1].clone());
            let deliver: Deliver = Box::new(move |p: Packet| {
                let to = flows.lock().unwrap_or_else(|p| p.into_inner()).get(p.flow as usize).copied();
                to.is_some_and(|to| sock.send_to(&p.bytes, to).is_ok())
            });
            let scheduled = scheduled.clone();
            threads.push(std::thread::Builder::new().name("netem-udp-downlink".into()).spawn(move || {
                direction(
                    options,
                    scheduled,
                    down_link,
                    epoch,
                    Inbox { wake: down_wake_rx, control: down_ctl_rx },
                    Vec::new(),
                    deliver,
                    stats,
                    |_| 0,
                )
            })?);
        }
        Ok(UdpProxy { local, flows, up, down, stats, scheduled, threads })
    }

    /// The address clients send to.
    pub fn local_addr(&self) -> SocketAddr {
        self.local
    }

    /// What the delivery threads got of the scheduling asked for (once they have started).
    pub fn scheduling(&self) -> SchedulingReport {
        self.scheduled.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// Client addresses seen.
    pub fn clients(&self) -> usize {
        self.flows.lock().unwrap_or_else(|p| p.into_inner()).len()
    }

    /// Replaces both directions' profiles; an invalid one is refused and nothing changes.
    pub fn set_profiles(&self, uplink: DirectionProfile, downlink: DirectionProfile) -> Result<(), ProfileError> {
        uplink.validate()?;
        downlink.validate()?;
        self.up.send(Control::Profile(Box::new(uplink)));
        self.down.send(Control::Profile(Box::new(downlink)));
        Ok(())
    }

    /// Counters of (uplink, downlink).
    pub fn stats(&self) -> (LinkStats, LinkStats) {
        let get = |s: &Arc<Mutex<LinkStats>>| *s.lock().unwrap_or_else(|p| p.into_inner());
        (get(&self.stats[0]), get(&self.stats[1]))
    }

    /// Stops every thread, waits for them and returns the final counters of (uplink,
    /// downlink), the instrument's last drops included.
    pub fn stop(mut self) -> (LinkStats, LinkStats) {
        self.shutdown();
        self.stats()
    }

    fn shutdown(&mut self) {
        self.up.send(Control::Stop);
        self.down.send(Control::Stop);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

impl Drop for UdpProxy {
    fn drop(&mut self) {
        self.shutdown();
    }
}
