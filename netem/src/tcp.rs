//! A TCP stream proxy that puts a [`StreamLink`] on each direction of every connection between
//! clients and an upstream address (Zenoh's `tcp/` transport runs through it unchanged).
//!
//! The proxy splits the connection: it terminates the client's TCP and opens its own to the
//! upstream, so loopback TCP never sees a loss; the emulated loss becomes retransmission delay
//! and head-of-line blocking, as TCP over a lossy radio behaves. Bytes are cut into
//! [`SEGMENT_BYTES`] segments. Each direction of each connection is one thread sleeping in
//! `ppoll` ([`crate::sched`]) until its next delivery or arrival. Profile changes reach every
//! connection within [`crate::sched::IDLE_NS`]. Linux.

use std::io::{self, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::os::fd::AsRawFd;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::link::LinkStats;
use crate::profile::{DirectionProfile, ProfileError};
use crate::sched::{precise_timers_for_this_thread, wait_ns, wait_readable};
use crate::stream::{check_retransmit_ms, StreamLink, StreamStats};

/// Segment size: a TCP MSS on a 1500-byte path.
pub const SEGMENT_BYTES: usize = 1448;

/// Profiles of both directions, with a generation so threads notice a change.
struct Profiles {
    directions: [DirectionProfile; 2],
    retransmit_ms: f64,
}

type Counters = Arc<Mutex<(LinkStats, StreamStats)>>;

struct Shared {
    profiles: Mutex<Profiles>,
    generation: AtomicU64,
    stop: AtomicBool,
    epoch: Instant,
    /// Per connection: the two streams (to shut them at stop) and each direction's counters.
    connections: Mutex<Vec<([TcpStream; 2], [Counters; 2])>>,
    threads: Mutex<Vec<JoinHandle<()>>>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Shared {
    fn current(&self, direction: usize) -> (DirectionProfile, f64, u64) {
        let generation = self.generation.load(Ordering::Acquire);
        let p = lock(&self.profiles);
        (p.directions[direction].clone(), p.retransmit_ms, generation)
    }
}

/// A running TCP proxy.
pub struct TcpProxy {
    local: SocketAddr,
    shared: Arc<Shared>,
    acceptor: Option<JoinHandle<()>>,
}

/// Moves one direction of a connection: reads `from`, delays through the link, writes `to`.
fn pump(mut from: TcpStream, mut to: TcpStream, direction: usize, seed: u64, shared: Arc<Shared>, counters: Counters) {
    precise_timers_for_this_thread();
    let now = || shared.epoch.elapsed().as_nanos() as i64;
    let (profile, rto, mut generation) = shared.current(direction);
    let Ok(mut link) = StreamLink::new(profile, seed, rto) else { return };
    let mut buf = vec![0u8; 65_536];
    let mut eof = false;
    'run: while !shared.stop.load(Ordering::Relaxed) {
        if shared.generation.load(Ordering::Acquire) != generation {
            let (profile, rto, g) = shared.current(direction);
            generation = g;
            let _ = link.set_profile(profile, rto); // validated by `set_profiles`
        }
        let t = now();
        while let Some(segment) = link.poll_transmit(t) {
            if to.write_all(&segment).is_err() {
                break 'run;
            }
        }
        *lock(&counters) = link.stats();
        if eof && link.poll_timeout().is_none() {
            break;
        }
        let fds = if eof { vec![] } else { vec![from.as_raw_fd()] };
        let ready = wait_readable(&fds, wait_ns(link.poll_timeout(), now()));
        if ready.first() == Some(&true) {
            match from.read(&mut buf) {
                Ok(0) => eof = true,
                Ok(n) => {
                    let t = now();
                    for segment in buf[..n].chunks(SEGMENT_BYTES) {
                        link.send(t, segment.to_vec());
                    }
                }
                Err(e) if matches!(e.kind(), io::ErrorKind::Interrupted | io::ErrorKind::WouldBlock) => {}
                Err(_) => eof = true,
            }
        }
    }
    *lock(&counters) = link.stats();
    let _ = to.shutdown(Shutdown::Write);
    if !eof {
        let _ = from.shutdown(Shutdown::Both);
    }
}

fn connect(client: TcpStream, upstream: SocketAddr, index: u64, seed: u64, shared: &Arc<Shared>) -> io::Result<()> {
    let server = TcpStream::connect_timeout(&upstream, Duration::from_secs(3))?;
    for s in [&client, &server] {
        s.set_nodelay(true)?;
    }
    let counters: [Counters; 2] = Default::default();
    let streams = [client.try_clone()?, server.try_clone()?];
    let (c2, s2) = (client.try_clone()?, server.try_clone()?);
    let mut threads = Vec::new();
    for (direction, from, to) in [(0, client, server), (1, s2, c2)] {
        let (shared2, counters) = (shared.clone(), counters[direction].clone());
        let seed = seed.wrapping_add(2 * index + direction as u64);
        threads.push(
            std::thread::Builder::new()
                .name(format!("netem-tcp-{}-{index}", ["up", "down"][direction]))
                .spawn(move || pump(from, to, direction, seed, shared2, counters))?,
        );
    }
    lock(&shared.connections).push((streams, counters));
    lock(&shared.threads).extend(threads);
    Ok(())
}

/// Validates both directions and the retransmission timeout (default: [`StreamLink`]'s for
/// these delays); the timeout in force.
fn resolved_retransmit_ms(
    uplink: &DirectionProfile,
    downlink: &DirectionProfile,
    retransmit_ms: Option<f64>,
) -> Result<f64, ProfileError> {
    uplink.validate()?;
    downlink.validate()?;
    let rto = retransmit_ms.unwrap_or_else(|| StreamLink::default_retransmit_ms(uplink, downlink));
    check_retransmit_ms(rto)?;
    Ok(rto)
}

impl TcpProxy {
    /// Listens on `listen` for clients; each connection is forwarded to `upstream` with
    /// `uplink` on client → upstream and `downlink` back. `retransmit_ms`: see [`StreamLink`]
    /// (`None`: its default for these delays).
    pub fn start(
        listen: SocketAddr,
        upstream: SocketAddr,
        uplink: DirectionProfile,
        downlink: DirectionProfile,
        retransmit_ms: Option<f64>,
        seed: u64,
    ) -> io::Result<TcpProxy> {
        let rto = resolved_retransmit_ms(&uplink, &downlink, retransmit_ms)
            .map_err(|e| io::Error::new(io::ErrorKind::InvalidInput, e.to_string()))?;
        let listener = TcpListener::bind(listen)?;
        let local = listener.local_addr()?;
        let shared = Arc::new(Shared {
            profiles: Mutex::new(Profiles { directions: [uplink, downlink], retransmit_ms: rto }),
            generation: AtomicU64::new(0),
            stop: AtomicBool::new(false),
            epoch: Instant::now(),
            connections: Mutex::default(),
            threads: Mutex::default(),
        });
        let acceptor = {
            let shared = shared.clone();
            std::thread::Builder::new().name("netem-tcp-accept".into()).spawn(move || {
                let mut index = 0u64;
                for client in listener.incoming() {
                    if shared.stop.load(Ordering::Relaxed) {
                        return;
                    }
                    let Ok(client) = client else { continue };
                    if let Err(e) = connect(client, upstream, index, seed, &shared) {
                        tracing::warn!("netem tcp: connecting to upstream {upstream}: {e}");
                    }
                    index += 1;
                }
            })?
        };
        Ok(TcpProxy { local, shared, acceptor: Some(acceptor) })
    }

    /// The address clients connect to.
    pub fn local_addr(&self) -> SocketAddr {
        self.local
    }

    /// Replaces both directions' profiles (and the retransmission timeout) on every connection;
    /// an invalid profile is refused and nothing changes.
    pub fn set_profiles(
        &self,
        uplink: DirectionProfile,
        downlink: DirectionProfile,
        retransmit_ms: Option<f64>,
    ) -> Result<(), ProfileError> {
        let rto = resolved_retransmit_ms(&uplink, &downlink, retransmit_ms)?;
        *lock(&self.shared.profiles) = Profiles { directions: [uplink, downlink], retransmit_ms: rto };
        self.shared.generation.fetch_add(1, Ordering::Release);
        Ok(())
    }

    /// Counters of (uplink, downlink), summed over every connection so far, and the number of
    /// connections.
    pub fn stats(&self) -> ([(LinkStats, StreamStats); 2], usize) {
        let connections = lock(&self.shared.connections);
        let mut sum: [(LinkStats, StreamStats); 2] = Default::default();
        for (_, counters) in connections.iter() {
            for (total, c) in sum.iter_mut().zip(counters) {
                let (l, s) = *lock(c);
                total.0 += l;
                total.1 += s;
            }
        }
        (sum, connections.len())
    }

    /// Closes every connection and stops every thread.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        let _ = TcpStream::connect_timeout(&self.local, Duration::from_millis(200)); // wakes accept
        if let Some(a) = self.acceptor.take() {
            let _ = a.join();
        }
        for (streams, _) in lock(&self.shared.connections).iter() {
            for s in streams {
                let _ = s.shutdown(Shutdown::Both);
            }
        }
        let threads: Vec<_> = lock(&self.shared.threads).drain(..).collect();
        for t in threads {
            let _ = t.join();
        }
    }
}

impl Drop for TcpProxy {
    fn drop(&mut self) {
        self.shutdown();
    }
}
