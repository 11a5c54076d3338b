//! A UDP datagram proxy that puts a [`Link`] on each direction of the path between clients
//! and an upstream address (Zenoh's `udp/` transport runs through it unchanged).
//!
//! Threads, no async runtime: a receiver per socket timestamps every datagram and hands it to
//! its direction's scheduler; each scheduler owns its `Link` and delivers with a
//! high-resolution wait (`recv_timeout` until 200 µs before the due time, then spinning),
//! because an async timer wheel's 1 ms ticks cannot emulate 0.1 ms links. Each client address
//! gets its own upstream socket, so the upstream's replies find their way back.

use std::collections::HashMap;
use std::io;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender, TryRecvError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::link::{Link, LinkStats, Packet};
use crate::profile::{DirectionProfile, ProfileError};

/// Below this, the scheduler spins instead of sleeping (with 1 ns timer slack the kernel wakes
/// a sleeper within a few µs, so the spin covers only the wake-up latency).
const SPIN_NS: i64 = 20_000;

/// Asks the kernel to wake this thread's timed sleeps as exactly as it can (the default
/// 50 µs timer slack would be half a 6G link's delay).
pub fn precise_timers_for_this_thread() {
    #[cfg(target_os = "linux")]
    // SAFETY: PR_SET_TIMERSLACK takes one integer argument and affects only the calling thread.
    unsafe {
        libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong, 0, 0, 0);
    }
}
/// Largest datagram carried.
const MAX_DATAGRAM: usize = 65_536;

enum Input {
    Datagram { at_ns: i64, flow: u32, bytes: Vec<u8> },
    Profile(Box<DirectionProfile>),
    Stop,
}

/// Where a direction's scheduler sends what its link delivers.
type Deliver = Box<dyn FnMut(Packet) + Send>;

fn scheduler(mut link: Link, epoch: Instant, rx: Receiver<Input>, mut deliver: Deliver, stats: Arc<Mutex<LinkStats>>) {
    precise_timers_for_this_thread();
    let now = || epoch.elapsed().as_nanos() as i64;
    loop {
        let t = now();
        while let Some(p) = link.poll_transmit(t) {
            deliver(p);
        }
        if let Ok(mut s) = stats.lock() {
            *s = link.stats();
        }
        let wait = link.poll_timeout().map(|due| due - now());
        let input = match wait {
            Some(w) if w <= SPIN_NS => match rx.try_recv() {
                Ok(i) => i,
                Err(TryRecvError::Empty) => {
                    std::hint::spin_loop();
                    continue;
                }
                Err(TryRecvError::Disconnected) => return,
            },
            w => {
                let sleep = w.map_or(Duration::from_millis(50), |w| Duration::from_nanos((w - SPIN_NS) as u64));
                match rx.recv_timeout(sleep) {
                    Ok(i) => i,
                    Err(RecvTimeoutError::Timeout) => continue,
                    Err(RecvTimeoutError::Disconnected) => return,
                }
            }
        };
        match input {
            Input::Datagram { at_ns, flow, bytes } => {
                link.send(at_ns, Packet { bytes, flow });
            }
            Input::Profile(p) => {
                // validated by the caller; a refusal here keeps the last good profile
                let _ = link.set_profile(*p);
            }
            Input::Stop => return,
        }
    }
}

/// A running proxy.
pub struct UdpProxy {
    local: SocketAddr,
    up_tx: Sender<Input>,
    down_tx: Sender<Input>,
    stats: [Arc<Mutex<LinkStats>>; 2],
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
}

impl UdpProxy {
    /// Listens on `listen` for clients and forwards to `upstream` through `uplink`; replies come
    /// back through `downlink`. Seeds: `seed` (uplink) and `seed + 1` (downlink).
    pub fn start(
        listen: SocketAddr,
        upstream: SocketAddr,
        uplink: DirectionProfile,
        downlink: DirectionProfile,
        seed: u64,
    ) -> io::Result<UdpProxy> {
        let invalid = |e: ProfileError| io::Error::new(io::ErrorKind::InvalidInput, e.to_string());
        let up_link = Link::new(uplink, seed).map_err(invalid)?;
        let down_link = Link::new(downlink, seed.wrapping_add(1)).map_err(invalid)?;
        let client_sock = Arc::new(UdpSocket::bind(listen)?);
        client_sock.set_read_timeout(Some(Duration::from_millis(100)))?;
        let local = client_sock.local_addr()?;
        let epoch = Instant::now();
        let stop = Arc::new(AtomicBool::new(false));
        let (up_tx, up_rx) = mpsc::channel::<Input>();
        let (down_tx, down_rx) = mpsc::channel::<Input>();
        let flows: Arc<Mutex<Vec<SocketAddr>>> = Arc::default();
        let stats = [Arc::new(Mutex::new(LinkStats::default())), Arc::new(Mutex::new(LinkStats::default()))];
        let mut threads = Vec::new();

        // clients → uplink scheduler
        {
            let (sock, tx, flows, stop) = (client_sock.clone(), up_tx.clone(), flows.clone(), stop.clone());
            threads.push(std::thread::Builder::new().name("netem-udp-rx-client".into()).spawn(move || {
                let mut buf = vec![0u8; MAX_DATAGRAM];
                let mut index: HashMap<SocketAddr, u32> = HashMap::new();
                while !stop.load(Ordering::Relaxed) {
                    let Ok((n, from)) = sock.recv_from(&mut buf) else { continue };
                    let at_ns = epoch.elapsed().as_nanos() as i64;
                    let flow = *index.entry(from).or_insert_with(|| {
                        let mut f = flows.lock().unwrap_or_else(|p| p.into_inner());
                        f.push(from);
                        (f.len() - 1) as u32
                    });
                    if tx.send(Input::Datagram { at_ns, flow, bytes: buf[..n].to_vec() }).is_err() {
                        return;
                    }
                }
            })?);
        }

        // uplink scheduler → one upstream socket per flow (each with a receiver feeding the downlink)
        {
            let (down_tx, stop, stats) = (down_tx.clone(), stop.clone(), stats[0].clone());
            let mut upstream_socks: HashMap<u32, Arc<UdpSocket>> = HashMap::new();
            let mut spawned: Vec<JoinHandle<()>> = Vec::new();
            let deliver: Deliver = Box::new(move |p: Packet| {
                let sock = match upstream_socks.get(&p.flow) {
                    Some(s) => s.clone(),
                    None => {
                        let Ok(s) = UdpSocket::bind(("127.0.0.1", 0)).or_else(|_| UdpSocket::bind(("0.0.0.0", 0)))
                        else {
                            return;
                        };
                        if s.connect(upstream).is_err() || s.set_read_timeout(Some(Duration::from_millis(100))).is_err()
                        {
                            return;
                        }
                        let s = Arc::new(s);
                        let (rs, tx, stop, flow) = (s.clone(), down_tx.clone(), stop.clone(), p.flow);
                        if let Ok(h) =
                            std::thread::Builder::new().name("netem-udp-rx-upstream".into()).spawn(move || {
                                let mut buf = vec![0u8; MAX_DATAGRAM];
                                while !stop.load(Ordering::Relaxed) {
                                    let Ok(n) = rs.recv(&mut buf) else { continue };
                                    let at_ns = epoch.elapsed().as_nanos() as i64;
                                    if tx.send(Input::Datagram { at_ns, flow, bytes: buf[..n].to_vec() }).is_err() {
                                        return;
                                    }
                                }
                            })
                        {
                            spawned.push(h);
                        }
                        upstream_socks.insert(p.flow, s.clone());
                        s
                    }
                };
                let _ = sock.send(&p.bytes);
            });
            threads.push(
                std::thread::Builder::new()
                    .name("netem-udp-uplink".into())
                    .spawn(move || scheduler(up_link, epoch, up_rx, deliver, stats))?,
            );
        }

        // downlink scheduler → the client socket
        {
            let (sock, flows, stats) = (client_sock, flows, stats[1].clone());
            let deliver: Deliver = Box::new(move |p: Packet| {
                let to = flows.lock().unwrap_or_else(|p| p.into_inner()).get(p.flow as usize).copied();
                if let Some(to) = to {
                    let _ = sock.send_to(&p.bytes, to);
                }
            });
            threads.push(
                std::thread::Builder::new()
                    .name("netem-udp-downlink".into())
                    .spawn(move || scheduler(down_link, epoch, down_rx, deliver, stats))?,
            );
        }
        Ok(UdpProxy { local, up_tx, down_tx, stats, stop, threads })
    }

    /// The address clients send to.
    pub fn local_addr(&self) -> SocketAddr {
        self.local
    }

    /// Replaces both directions' profiles; an invalid one is refused and nothing changes.
    pub fn set_profiles(&self, uplink: DirectionProfile, downlink: DirectionProfile) -> Result<(), ProfileError> {
        uplink.validate()?;
        downlink.validate()?;
        let _ = self.up_tx.send(Input::Profile(Box::new(uplink)));
        let _ = self.down_tx.send(Input::Profile(Box::new(downlink)));
        Ok(())
    }

    /// Counters of (uplink, downlink).
    pub fn stats(&self) -> (LinkStats, LinkStats) {
        let get = |s: &Arc<Mutex<LinkStats>>| *s.lock().unwrap_or_else(|p| p.into_inner());
        (get(&self.stats[0]), get(&self.stats[1]))
    }

    /// Stops every thread and waits for them.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        let _ = self.up_tx.send(Input::Stop);
        let _ = self.down_tx.send(Input::Stop);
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
