//! The UDP proxy on loopback: delays both ways, loss, and a profile change at run time.

use std::net::UdpSocket;
use std::time::{Duration, Instant};

use netem::profile::{DirectionProfile, Loss};
use netem::udp::{UdpOptions, UdpProxy};

fn echo_server() -> (std::net::SocketAddr, std::thread::JoinHandle<()>) {
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(3))).unwrap();
    let addr = sock.local_addr().unwrap();
    let h = std::thread::spawn(move || {
        let mut buf = [0u8; 2048];
        while let Ok((n, from)) = sock.recv_from(&mut buf) {
            if &buf[..n] == b"quit" {
                return;
            }
            let _ = sock.send_to(&buf[..n], from);
        }
    });
    (addr, h)
}

/// Round trips of `n` pings, ms (lost ones left out).
fn pings(client: &UdpSocket, n: u32, timeout_ms: u64) -> Vec<f64> {
    client.set_read_timeout(Some(Duration::from_millis(timeout_ms))).unwrap();
    let mut rtts = Vec::new();
    let mut buf = [0u8; 64];
    for i in 0..n {
        let start = Instant::now();
        client.send(&i.to_le_bytes()).unwrap();
        while let Ok(k) = client.recv(&mut buf) {
            if k == 4 && buf[..4] == i.to_le_bytes() {
                rtts.push(start.elapsed().as_secs_f64() * 1e3);
                break;
            }
        }
    }
    rtts
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

#[test]
fn proxy_delays_drops_and_reconfigures() {
    let (upstream, echo) = echo_server();
    let up = DirectionProfile { delay_ms: 2.0, ..Default::default() };
    let down = DirectionProfile { delay_ms: 3.0, ..Default::default() };
    let proxy = UdpProxy::start("127.0.0.1:0".parse().unwrap(), upstream, up, down, 1).unwrap();
    let client = UdpSocket::bind("127.0.0.1:0").unwrap();
    client.connect(proxy.local_addr()).unwrap();

    let rtts = pings(&client, 100, 50);
    assert_eq!(rtts.len(), 100);
    let m = median(rtts);
    // never faster than the profile; the upper bound only catches a broken path (the timing
    // accuracy itself is the proxy_timing benchmark's, not a test's on a shared machine)
    assert!((5.0..25.0).contains(&m), "median round trip {m} ms for 2 + 3 ms");

    let lossy = DirectionProfile { loss: Loss::Bernoulli { p: 0.5 }, ..Default::default() };
    proxy.set_profiles(lossy, DirectionProfile::default()).unwrap();
    std::thread::sleep(Duration::from_millis(20));
    let got = pings(&client, 400, 5).len();
    assert!((140..=260).contains(&got), "{got} of 400 through a 50 % loss");

    let bad = DirectionProfile { delay_ms: -1.0, ..Default::default() };
    assert!(proxy.set_profiles(bad, DirectionProfile::default()).is_err());
    proxy.set_profiles(DirectionProfile::default(), DirectionProfile::default()).unwrap();
    std::thread::sleep(Duration::from_millis(20));
    let fast = median(pings(&client, 100, 50));
    assert!(fast < 4.0, "ideal round trip {fast} ms: the 5 ms of delay are gone");
    let (up_stats, _) = proxy.stats();
    assert!(up_stats.lost >= 140 && up_stats.sent >= 600, "{up_stats:?}");

    proxy.stop();
    let quit = UdpSocket::bind("127.0.0.1:0").unwrap();
    quit.send_to(b"quit", upstream).unwrap();
    echo.join().unwrap();
}

/// Every datagram is accounted for: what the upstream received plus what the emulated link
/// lost plus what the instrument itself lost (kernel receive-buffer overflows, failed sends)
/// is what was sent. A tiny receive buffer and a burst faster than the proxy reads make the
/// kernel drop some, and the proxy must count exactly those.
#[test]
fn the_instrument_counts_every_datagram_the_kernel_dropped() {
    let upstream = UdpSocket::bind("127.0.0.1:0").unwrap();
    netem::sched::size_receive_buffer(std::os::fd::AsRawFd::as_raw_fd(&upstream), 64 << 20);
    upstream.set_read_timeout(Some(Duration::from_millis(500))).unwrap();
    let ideal = DirectionProfile::default();
    let options = UdpOptions { receive_buffer_bytes: 4096, ..Default::default() };
    let proxy = UdpProxy::start_with(
        "127.0.0.1:0".parse().unwrap(),
        upstream.local_addr().unwrap(),
        ideal.clone(),
        ideal,
        3,
        options,
    )
    .unwrap();
    let counting = std::thread::spawn(move || {
        let (mut buf, mut n) = ([0u8; 2048], 0u64);
        while upstream.recv(&mut buf).is_ok() {
            n += 1;
        }
        n
    });
    let client = UdpSocket::bind("127.0.0.1:0").unwrap();
    client.connect(proxy.local_addr()).unwrap();
    const SENT: u64 = 20_000;
    for i in 0..SENT {
        client.send(&[i as u8; 200]).unwrap();
    }
    std::thread::sleep(Duration::from_millis(200));
    let received = counting.join().unwrap();
    let (up, _) = proxy.stop();
    println!("sent {SENT}, upstream received {received}, instrument drops {}, link {up:?}", up.instrument_drops);
    assert!(up.instrument_drops > 0, "a 4 KiB buffer and a burst of {SENT} should overflow");
    assert_eq!(up.lost + up.queue_drops + up.outage_drops, 0, "the ideal link loses nothing");
    assert_eq!(received + up.instrument_drops, SENT, "{received} received + {} dropped", up.instrument_drops);
    assert!(up.sent + up.instrument_drops >= SENT, "the link saw what the kernel did not drop");
}

/// A per-packet delay/loss trace played through the proxy comes back out: exactly its lost
/// packets are missing, and every other packet's one-way delay is the trace's, give or take
/// the proxy's timing error (the `proxy_timing` benchmark's figure; the bounds here are loose
/// enough for a loaded machine).
#[test]
fn a_trace_replayed_through_the_proxy_gives_back_its_delays_and_losses() {
    use netem::trace::{DelayTrace, TraceIndex, TraceRow};
    const N: usize = 400;
    // delays 1 to 6 ms in quarter-ms steps from a fixed LCG, every 13th packet lost
    let mut x = 12_345u64;
    let rows: Vec<TraceRow> = (0..N)
        .map(|i| {
            x = x.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
            let delay_ms = 1.0 + ((x >> 33) % 21) as f64 * 0.25;
            TraceRow { t_ms: i as f64, delay_ms: (i % 13 != 5).then_some(delay_ms) }
        })
        .collect();
    let up = DirectionProfile {
        reorder: true,
        delay_trace: Some(DelayTrace { file: None, index: TraceIndex::Packet, rows: rows.clone() }),
        ..Default::default()
    };
    let sink = UdpSocket::bind("127.0.0.1:0").unwrap();
    sink.set_read_timeout(Some(Duration::from_millis(500))).unwrap();
    let proxy =
        UdpProxy::start("127.0.0.1:0".parse().unwrap(), sink.local_addr().unwrap(), up, DirectionProfile::default(), 5)
            .unwrap();
    let epoch = Instant::now();
    let target = proxy.local_addr();
    let sender = std::thread::spawn(move || {
        let s = UdpSocket::bind("127.0.0.1:0").unwrap();
        for k in 0..N as u32 {
            let due = epoch + Duration::from_millis(u64::from(k));
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
            let mut msg = [0u8; 16];
            msg[..4].copy_from_slice(&k.to_le_bytes());
            msg[4..12].copy_from_slice(&(epoch.elapsed().as_nanos() as u64).to_le_bytes());
            s.send_to(&msg, target).unwrap();
        }
    });
    let mut delay_of: Vec<Option<f64>> = vec![None; N];
    let mut buf = [0u8; 64];
    while let Ok(n) = sink.recv(&mut buf) {
        let now = epoch.elapsed().as_nanos() as u64;
        assert_eq!(n, 16);
        let k = u32::from_le_bytes(buf[..4].try_into().unwrap()) as usize;
        let sent = u64::from_le_bytes(buf[4..12].try_into().unwrap());
        assert!(delay_of[k].replace((now - sent) as f64 / 1e6).is_none(), "packet {k} twice");
    }
    sender.join().unwrap();
    let (link, _) = proxy.stop();
    assert_eq!(link.instrument_drops, 0, "the instrument lost datagrams: {link:?}");
    let mut errors_ms = Vec::new();
    for (k, (row, got)) in rows.iter().zip(&delay_of).enumerate() {
        match (row.delay_ms, got) {
            (None, None) => {}
            (Some(want), Some(got)) => errors_ms.push(got - want),
            (want, got) => panic!("packet {k}: the trace says {want:?}, the proxy delivered {got:?}"),
        }
    }
    errors_ms.sort_by(f64::total_cmp);
    let (p50, p95) = (errors_ms[errors_ms.len() / 2], errors_ms[errors_ms.len() * 95 / 100]);
    println!("{} delivered, timing error p50 {:.3} ms, p95 {p95:.3} ms", errors_ms.len(), p50);
    assert!(errors_ms[0] > -0.01, "a packet came {:.3} ms before its traced delay", -errors_ms[0]);
    assert!(p50 < 0.5 && p95 < 2.0, "timing error p50 {p50:.3} ms, p95 {p95:.3} ms");
}
