//! The TCP proxy on loopback: delay both ways, loss turned into delay with every byte kept in
//! order, and a profile change at run time.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::time::{Duration, Instant};

use netem::profile::{DirectionProfile, Loss};
use netem::tcp::TcpProxy;

fn echo_server() -> std::net::SocketAddr {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    std::thread::spawn(move || {
        for s in listener.incoming() {
            let Ok(mut s) = s else { return };
            std::thread::spawn(move || {
                let mut buf = [0u8; 8192];
                while let Ok(n) = s.read(&mut buf) {
                    if n == 0 || s.write_all(&buf[..n]).is_err() {
                        return;
                    }
                }
            });
        }
    });
    addr
}

fn delay(ms: f64) -> DirectionProfile {
    DirectionProfile { delay_ms: ms, ..Default::default() }
}

/// Median round trip of small echoes, ms.
fn median_rtt(s: &mut TcpStream, n: usize) -> f64 {
    let mut rtts = Vec::new();
    let mut buf = [0u8; 8];
    for i in 0..n as u64 {
        let start = Instant::now();
        s.write_all(&i.to_le_bytes()).unwrap();
        s.read_exact(&mut buf).unwrap();
        assert_eq!(buf, i.to_le_bytes());
        rtts.push(start.elapsed().as_secs_f64() * 1e3);
    }
    rtts.sort_by(f64::total_cmp);
    rtts[n / 2]
}

#[test]
fn delays_both_ways_and_changes_at_run_time() {
    let proxy =
        TcpProxy::start("127.0.0.1:0".parse().unwrap(), echo_server(), delay(2.0), delay(3.0), None, 1).unwrap();
    let mut s = TcpStream::connect(proxy.local_addr()).unwrap();
    s.set_nodelay(true).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let rtt = median_rtt(&mut s, 40);
    // never faster than the profile; upper bounds only catch a broken path (timing accuracy
    // is the proxy_timing benchmark's)
    assert!((5.0..20.0).contains(&rtt), "rtt {rtt} ms, expected 5 ms plus loopback");
    proxy.set_profiles(delay(10.0), delay(10.0), None).unwrap();
    std::thread::sleep(Duration::from_millis(50)); // the threads pick the change up within 20 ms
    let rtt = median_rtt(&mut s, 20);
    assert!((20.0..40.0).contains(&rtt), "rtt {rtt} ms after the change to 10 + 10 ms");
    assert!(proxy.set_profiles(delay(-1.0), delay(1.0), None).is_err(), "invalid profile refused");
    let (stats, connections) = proxy.stats();
    assert_eq!(connections, 1);
    assert_eq!(stats[0].1.segments, 60);
    proxy.stop();
}

#[test]
fn loss_delays_but_never_loses_or_reorders_bytes() {
    let lossy = DirectionProfile { delay_ms: 0.5, loss: Loss::Bernoulli { p: 0.2 }, ..Default::default() };
    let proxy =
        TcpProxy::start("127.0.0.1:0".parse().unwrap(), echo_server(), lossy, delay(0.5), Some(2.0), 9).unwrap();
    let mut s = TcpStream::connect(proxy.local_addr()).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let data: Vec<u8> = (0..400_000u32).map(|i| (i.wrapping_mul(2_654_435_761) >> 24) as u8).collect();
    let mut writer = s.try_clone().unwrap();
    let sent = data.clone();
    let w = std::thread::spawn(move || writer.write_all(&sent).unwrap());
    let mut back = vec![0u8; data.len()];
    s.read_exact(&mut back).unwrap();
    w.join().unwrap();
    assert!(back == data, "bytes changed or reordered");
    let (stats, _) = proxy.stats();
    let up = stats[0].1;
    let ratio = up.retransmissions as f64 / up.segments as f64;
    // E[re-sends per segment] = p / (1 − p) = 0.25
    assert!((0.2..0.3).contains(&ratio), "{up:?}");
    assert_eq!(stats[1].1.retransmissions, 0);
}
