//! Timing accuracy of the UDP proxy on loopback: delivered one-way delay minus the configured
//! delay at 0.1, 1 and 10 ms and up to 10 K datagrams/s (goal |p99 error| ≤ 50 µs), the
//! overhead of the ideal profile (goal ≤ 30 µs p50) and sustained throughput (goal ≥ 50 K
//! datagrams/s); and the TCP proxy's one-way delay for a message stream, clean and lossy.
//! Prints tables; run with `cargo bench -p netem --bench proxy_timing`.

use std::net::UdpSocket;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};

use netem::profile::{DirectionProfile, Loss};
use netem::tcp::TcpProxy;
use netem::udp::UdpProxy;

/// Sends `count` datagrams at `rate` per second through a proxy with `delay_ms` and returns
/// the one-way delays (µs) measured at the sink.
fn one_way_us(delay_ms: f64, rate: f64, count: usize) -> Vec<f64> {
    let sink = UdpSocket::bind("127.0.0.1:0").unwrap();
    sink.set_read_timeout(Some(Duration::from_millis(300))).unwrap();
    let up = DirectionProfile { delay_ms, ..Default::default() };
    let proxy =
        UdpProxy::start("127.0.0.1:0".parse().unwrap(), sink.local_addr().unwrap(), up, DirectionProfile::default(), 1)
            .unwrap();
    let epoch = Instant::now();
    let sender = {
        let target = proxy.local_addr();
        std::thread::spawn(move || {
            netem::sched::precise_timers_for_this_thread();
            let s = UdpSocket::bind("127.0.0.1:0").unwrap();
            let gap = Duration::from_secs_f64(1.0 / rate);
            for i in 0..count {
                let due = epoch + gap * i as u32;
                if let Some(wait) = due.checked_duration_since(Instant::now()) {
                    std::thread::sleep(wait);
                }
                let sent = epoch.elapsed().as_nanos() as u64;
                let mut msg = [0u8; 200];
                msg[..8].copy_from_slice(&sent.to_le_bytes());
                let _ = s.send_to(&msg, target);
            }
        })
    };
    let mut delays = Vec::with_capacity(count);
    let mut buf = [0u8; 2048];
    while let Ok(n) = sink.recv(&mut buf) {
        let now = epoch.elapsed().as_nanos() as u64;
        if n >= 8 {
            let sent = u64::from_le_bytes(buf[..8].try_into().unwrap());
            delays.push((now - sent) as f64 / 1e3);
        }
        if delays.len() == count {
            break;
        }
    }
    sender.join().unwrap();
    proxy.stop();
    delays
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

fn pct(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((q * v.len() as f64) as usize).min(v.len() - 1)]
}

fn main() {
    println!(
        "{:>9} {:>12} {:>10} {:>14} {:>14}",
        "delay ms", "datagrams/s", "delivered", "error p50 µs", "error p99 µs"
    );
    for &(delay_ms, rate, count) in
        &[(0.1, 10_000.0, 20_000), (1.0, 10_000.0, 20_000), (10.0, 10_000.0, 20_000), (1.0, 1_000.0, 2_000)]
    {
        let d = one_way_us(delay_ms, rate, count);
        let mut e: Vec<f64> = d.iter().map(|x| x - delay_ms * 1e3).collect();
        println!("{:>9} {:>12} {:>10} {:>14.1} {:>14.1}", delay_ms, rate, d.len(), pct(&mut e, 0.5), pct(&mut e, 0.99));
    }
    let mut raw = one_way_us(0.0, 5_000.0, 10_000);
    println!(
        "ideal profile, one-way through the proxy: p50 {:.1} µs, p99 {:.1} µs",
        pct(&mut raw, 0.5),
        pct(&mut raw, 0.99)
    );
    let mut direct = {
        // the same measurement without the proxy, for the overhead
        let sink = UdpSocket::bind("127.0.0.1:0").unwrap();
        sink.set_read_timeout(Some(Duration::from_millis(300))).unwrap();
        let target = sink.local_addr().unwrap();
        let s = UdpSocket::bind("127.0.0.1:0").unwrap();
        let epoch = Instant::now();
        let mut v = Vec::new();
        let mut buf = [0u8; 2048];
        for _ in 0..10_000 {
            let sent = epoch.elapsed().as_nanos() as u64;
            let _ = s.send_to(&[0u8; 200], target);
            if sink.recv(&mut buf).is_ok() {
                v.push((epoch.elapsed().as_nanos() as u64 - sent) as f64 / 1e3);
            }
        }
        v
    };
    println!(
        "direct loopback, no proxy:                p50 {:.1} µs, p99 {:.1} µs",
        pct(&mut direct, 0.5),
        pct(&mut direct, 0.99)
    );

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
