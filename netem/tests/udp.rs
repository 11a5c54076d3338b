//! The UDP proxy on loopback: delays both ways, loss, and a profile change at run time.

use std::net::UdpSocket;
use std::time::{Duration, Instant};

use netem::profile::{DirectionProfile, Loss};
use netem::udp::UdpProxy;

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
    let proxy = UdpProxy::start_with_receive_buffer(
        "127.0.0.1:0".parse().unwrap(),
        upstream.local_addr().unwrap(),
        ideal.clone(),
        ideal,
        3,
        4096,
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
