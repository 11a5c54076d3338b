//! The `netem` binary as a user runs it: configuration errors name the field; a running
//! service forwards traffic and answers its stats query over Zenoh.

use std::process::{Command, Stdio};
use std::time::Duration;

fn netem() -> Command {
    Command::new(env!("CARGO_BIN_EXE_netem"))
}

#[test]
fn bad_configuration_names_the_field() {
    for (args, field) in [
        (vec!["--link", "r1", "--listen-addr", "127.0.0.1:0", "--upstream", "nowhere"], "link[0].upstream"),
        (
            vec!["--link", "r1", "--listen-addr", "127.0.0.1:0", "--upstream", "127.0.0.1:1", "--profile", "7g"],
            "link[0].profile",
        ),
        (vec!["--link", "r 1", "--listen-addr", "127.0.0.1:0", "--upstream", "127.0.0.1:1"], "link[0].name"),
        (vec!["--link", "r1", "--upstream", "127.0.0.1:1"], "--listen-addr"),
        (vec![], "no links configured"),
    ] {
        let out = netem().args(&args).arg("--no-multicast-scouting").output().unwrap();
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(field), "{args:?}: {err}");
    }
    let dir = std::env::temp_dir().join(format!("netem-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.toml");
    std::fs::write(
        &bad,
        "[[link]]\nname = 'r1'\ntransport = 'sctp'\nlisten = '127.0.0.1:0'\nupstream = '127.0.0.1:1'\n",
    )
    .unwrap();
    let out = netem().arg("--config").arg(&bad).output().unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("sctp"));
    let out = netem().arg("--list-profiles").output().unwrap();
    let listed = String::from_utf8_lossy(&out.stdout).into_owned();
    assert_eq!(listed.lines().count(), netem::profiles::LinkProfile::builtin_names().count(), "{listed}");
    assert!(listed.lines().any(|l| l.starts_with("outage ")), "{listed}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_running_service_forwards_and_reports_over_zenoh() {
    let echo = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let listen_port = std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let zenoh_port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let mut child = netem()
        .args(["--link", "r1", "--profile", "5g-urllc", "--listen-addr", &format!("127.0.0.1:{listen_port}")])
        .args([
            "--upstream",
            &echo.local_addr().unwrap().to_string(),
            "--listen",
            &format!("tcp/127.0.0.1:{zenoh_port}"),
        ])
        .arg("--no-multicast-scouting")
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let client = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    echo.set_read_timeout(Some(Duration::from_millis(200))).unwrap();
    let mut got = 0;
    for _ in 0..50 {
        client.send_to(b"ping", ("127.0.0.1", listen_port)).unwrap();
        let mut buf = [0u8; 16];
        if echo.recv(&mut buf).is_ok() {
            got += 1;
            if got == 5 {
                break;
            }
        }
    }
    let rt = tokio::runtime::Runtime::new().unwrap();
    let status = rt.block_on(async {
        let args = cpml_endpoint::EndpointArgs::peer(&[], &[format!("tcp/127.0.0.1:{zenoh_port}")]);
        let s = zenoh::open(args.to_zenoh_config().unwrap()).await.unwrap();
        let keys = cpml_proto::keys::Keys::default();
        let mut status = None;
        for _ in 0..50 {
            if let Ok(st) = netem_node::control::status(&s, &keys, "r1", Duration::from_millis(300)).await {
                status = Some(st);
                break;
            }
        }
        s.close().await.unwrap();
        status
    });
    let _ = child.kill();
    let _ = child.wait();
    assert_eq!(got, 5, "datagrams forwarded");
    let status = status.expect("stats over zenoh");
    assert_eq!(status.profile, "5g-urllc");
    assert!(status.stats.uplink.link.delivered >= 5, "{status:?}");
}
