//! Timing accuracy of the UDP proxy on loopback, idle and beside a defined CPU load (one
//! busy-looping process per core), with the delivery threads in the normal and in the
//! real-time scheduling class: delivered one-way delay minus the configured delay at 0.1, 1
//! and 10 ms and 10 K datagrams/s (p50 / p99 / p99.9, from kernel receive timestamps at the
//! sink), every datagram accounted for (sent = received + the link's losses + the
//! instrument's counted drops; "uncounted" must be 0), and the instrument's own overhead (the
//! ideal profile against direct loopback) in the same run. Then sustained throughput and the
//! TCP proxy's one-way delay. Prints tables; run with `cargo bench -p netem --bench
//! proxy_timing` (`-- quick` for a tenth of the datagrams).

use std::net::UdpSocket;
use std::os::fd::AsRawFd;
use std::process::{Child, Command};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};

use netem::profile::{DirectionProfile, Loss};
use netem::sched::{self, Scheduling};
use netem::tcp::TcpProxy;
use netem::udp::{UdpOptions, UdpProxy};

/// What one timing run measured.
struct Run {
    /// Delivered one-way delay minus the configured delay, µs.
    errors_us: Vec<f64>,
    sent: u64,
    /// Sent − received − link losses − counted instrument drops (proxy and sink sockets).
    uncounted: i64,
    realtime: bool,
}

/// Sends `count` 200-byte datagrams at `rate` per second through a proxy with `delay_ms` and
/// measures each at the sink with kernel receive timestamps. The sender runs in the real-time
/// class where permitted, so a loaded machine delays the proxy, not the measurement.
fn timing_run(delay_ms: f64, rate: f64, count: usize, scheduling: Scheduling) -> Run {
    let sink = UdpSocket::bind("127.0.0.1:0").unwrap();
    sched::enable_receive_timestamps(sink.as_raw_fd());
    sched::size_receive_buffer(sink.as_raw_fd(), 16 << 20);
    let up = DirectionProfile { delay_ms, ..Default::default() };
    let options = UdpOptions { scheduling, ..Default::default() };
    let proxy = UdpProxy::start_with(
        "127.0.0.1:0".parse().unwrap(),
        sink.local_addr().unwrap(),
        up,
        DirectionProfile::default(),
        1,
        options,
    )
    .unwrap();
    let epoch = Instant::now();
    let sender = {
        let target = proxy.local_addr();
        std::thread::spawn(move || {
            sched::precise_timers_for_this_thread();
            Scheduling { priority: 20, ..Scheduling::realtime() }.apply_to_this_thread();
            let s = UdpSocket::bind("127.0.0.1:0").unwrap();
            let gap = Duration::from_secs_f64(1.0 / rate);
            let mut sent = 0u64;
            for i in 0..count {
                let due = epoch + gap * i as u32;
                if let Some(wait) = due.checked_duration_since(Instant::now()) {
                    std::thread::sleep(wait);
                }
                let mut msg = [0u8; 200];
                msg[..8].copy_from_slice(&sched::realtime_ns().to_le_bytes());
                sent += u64::from(s.send_to(&msg, target).is_ok());
            }
            sent
        })
    };
    let mut errors_us = Vec::with_capacity(count);
    let mut buf = [0u8; 2048];
    let fd = sink.as_raw_fd();
    let mut idle_since = Instant::now();
    while idle_since.elapsed() < Duration::from_millis(300) && errors_us.len() < count {
        if !sched::wait_readable(&[fd], 10_000_000)[0] {
            continue;
        }
        while let Ok((n, _, stamp)) = sched::recv_stamped(fd, &mut buf) {
            idle_since = Instant::now();
            if let (true, Some(at)) = (n >= 8, stamp) {
                let sent = i64::from_le_bytes(buf[..8].try_into().unwrap());
                errors_us.push((at - sent) as f64 / 1e3 - delay_ms * 1e3);
            }
        }
    }
    let sent = sender.join().unwrap();
    let realtime = proxy.scheduling().realtime;
    let (link, _) = proxy.stop();
    let sink_drops = sched::socket_drops(fd).unwrap_or(0);
    let accounted = errors_us.len() as u64 + link.lost + link.queue_drops + link.instrument_drops + sink_drops;
    Run { errors_us, sent, uncounted: sent as i64 - accounted as i64, realtime }
}

/// One busy-looping process per core, killed on drop.
struct CpuLoad(Vec<Child>);

impl CpuLoad {
    fn start() -> CpuLoad {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        CpuLoad((0..cores).map(|_| Command::new("sh").args(["-c", "while :; do :; done"]).spawn().unwrap()).collect())
    }
}

impl Drop for CpuLoad {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Sends `count` 200-byte messages at `rate` per second over one TCP connection through a
/// proxy with `uplink`; the one-way delays (µs) at the sink.
fn tcp_one_way_us(uplink: DirectionProfile, rate: f64, count: usize) -> Vec<f64> {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let upstream = listener.local_addr().unwrap();
    let proxy = TcpProxy::start("127.0.0.1:0".parse().unwrap(), upstream, uplink, DirectionProfile::default(), None, 1)
        .unwrap();
    let epoch = Instant::now();
    let target = proxy.local_addr();
    let sender = std::thread::spawn(move || {
        netem::sched::precise_timers_for_this_thread();
        let mut s = TcpStream::connect(target).unwrap();
        s.set_nodelay(true).unwrap();
        let gap = Duration::from_secs_f64(1.0 / rate);
        for i in 0..count {
            let due = epoch + gap * i as u32;
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
            let mut msg = [0u8; 200];
            msg[..8].copy_from_slice(&(epoch.elapsed().as_nanos() as u64).to_le_bytes());
            s.write_all(&msg).unwrap();
        }
        s
    });
    let (mut sink, _) = listener.accept().unwrap();
    let mut delays = Vec::with_capacity(count);
    let mut msg = [0u8; 200];
    for _ in 0..count {
        sink.read_exact(&mut msg).unwrap();
        let sent = u64::from_le_bytes(msg[..8].try_into().unwrap());
        delays.push((epoch.elapsed().as_nanos() as u64 - sent) as f64 / 1e3);
    }
    drop(sender.join().unwrap());
    proxy.stop();
    delays
}

/// One-way p50 and p99 (µs) of 200-byte datagrams straight from socket to socket, measured
/// as the proxied ones are (sender's clock to the sink's kernel stamp).
fn direct_loopback_us(count: usize) -> [f64; 2] {
    let sink = UdpSocket::bind("127.0.0.1:0").unwrap();
    sched::enable_receive_timestamps(sink.as_raw_fd());
    let target = sink.local_addr().unwrap();
    let s = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut v = Vec::new();
    let mut buf = [0u8; 2048];
    for _ in 0..count {
        let sent = sched::realtime_ns();
        let _ = s.send_to(&[0u8; 200], target);
        if sched::wait_readable(&[sink.as_raw_fd()], 100_000_000)[0] {
            if let Ok((_, _, Some(at))) = sched::recv_stamped(sink.as_raw_fd(), &mut buf) {
                v.push((at - sent) as f64 / 1e3);
            }
        }
    }
    [pct(&mut v, 0.5), pct(&mut v, 0.99)]
}

fn pct(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((q * v.len() as f64) as usize).min(v.len() - 1)]
}

fn main() {
    let quick = std::env::args().any(|a| a == "quick");
    let count = if quick { 2_000 } else { 20_000 };
    let direct = direct_loopback_us(if quick { 1_000 } else { 10_000 });
    println!("direct loopback, no proxy: one-way p50 {:.1} µs, p99 {:.1} µs", direct[0], direct[1]);
    println!(
        "{:<9} {:<7} {:>6} {:>9} {:>10} {:>10} {:>11} {:>10} {:>9}",
        "class", "load", "delay", "delivered", "err p50 µs", "err p99 µs", "err p99.9 µs", "uncounted", "loadavg"
    );
    for (class, scheduling) in [("normal", Scheduling::default()), ("realtime", Scheduling::realtime())] {
        for loaded in [false, true] {
            let load = loaded.then(CpuLoad::start);
            if loaded {
                std::thread::sleep(Duration::from_millis(500));
            }
            for &delay_ms in &[0.0, 0.1, 1.0, 10.0] {
                let mut r = timing_run(delay_ms, 10_000.0, count, scheduling);
                let class = if scheduling.realtime && !r.realtime { "refused" } else { class };
                let label = if delay_ms == 0.0 { "ideal".to_owned() } else { format!("{delay_ms} ms") };
                println!(
                    "{:<9} {:<7} {:>6} {:>9} {:>10.1} {:>10.1} {:>11.1} {:>10} {:>9}",
                    class,
                    if loaded { "loaded" } else { "idle" },
                    label,
                    format!("{}/{}", r.errors_us.len(), r.sent),
                    pct(&mut r.errors_us, 0.5),
                    pct(&mut r.errors_us, 0.99),
                    pct(&mut r.errors_us, 0.999),
                    r.uncounted,
                    cpml_stats::load_average()
                );
            }
            drop(load);
        }
    }
    println!("(ideal: the one-way delay through the proxy itself; its p50 minus direct loopback's is the instrument's overhead)");

    // throughput: blast datagrams for 2 s, count what arrives
    let sink = UdpSocket::bind("127.0.0.1:0").unwrap();
    sink.set_read_timeout(Some(Duration::from_millis(300))).unwrap();
    let proxy = UdpProxy::start(
        "127.0.0.1:0".parse().unwrap(),
        sink.local_addr().unwrap(),
        DirectionProfile::default(),
        DirectionProfile::default(),
        1,
    )
    .unwrap();
    let done = Arc::new(AtomicBool::new(false));
    let target = proxy.local_addr();
    let stop = done.clone();
    let sender = std::thread::spawn(move || {
        let s = UdpSocket::bind("127.0.0.1:0").unwrap();
        let msg = [0u8; 200];
        let mut sent = 0u64;
        while !stop.load(Ordering::Relaxed) {
            let _ = s.send_to(&msg, target);
            sent += 1;
        }
        sent
    });
    let start = Instant::now();
    let mut got = 0u64;
    let mut buf = [0u8; 2048];
    while start.elapsed() < Duration::from_secs(2) {
        if sink.recv(&mut buf).is_ok() {
            got += 1;
        }
    }
    done.store(true, Ordering::Relaxed);
    let sent = sender.join().unwrap();
    proxy.stop();
    println!("throughput: {:.0} datagrams/s delivered ({sent} offered in 2 s)", got as f64 / 2.0);

    println!();
    println!("{:<34} {:>10} {:>10} {:>10}", "TCP proxy, 200-byte messages, 1 K/s", "p50 µs", "p99 µs", "max µs");
    let lossy = DirectionProfile { delay_ms: 1.0, loss: Loss::Bernoulli { p: 0.01 }, ..Default::default() };
    for (name, profile) in [
        ("ideal", DirectionProfile::default()),
        ("1 ms delay", DirectionProfile { delay_ms: 1.0, ..Default::default() }),
        ("1 ms delay, 1 % loss (re-sent)", lossy),
    ] {
        let mut d = tcp_one_way_us(profile, 1_000.0, 5_000);
        println!("{name:<34} {:>10.1} {:>10.1} {:>10.1}", pct(&mut d, 0.5), pct(&mut d, 0.99), pct(&mut d, 1.0));
    }
}
