//! Zenoh over TLS with the deployment's own certificates: a router listening on `tls/`, two
//! clients that trust the deployment's CA talk through it; a plaintext client and a client
//! that trusts another CA are refused.

use std::time::Duration;

use cpml_endpoint::tls::{new_ca, router_certificate};
use cpml_endpoint::{EndpointArgs, Mode};

fn write(dir: &std::path::Path, name: &str, text: &str) -> std::path::PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

async fn open(args: &EndpointArgs) -> Result<zenoh::Session, String> {
    let config = args.to_zenoh_config().map_err(|e| e.to_string())?;
    zenoh::open(config).await.map_err(|e| e.to_string())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_clients_of_the_deployment_talk_and_others_are_refused() {
    let dir = std::env::temp_dir().join(format!("cpml-tls-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let ca = new_ca().unwrap();
    let router_pem = router_certificate(&ca, &["localhost".into(), "127.0.0.1".into()]).unwrap();
    let ca_file = write(&dir, "ca.pem", &ca.certificate);
    let endpoint = cpml_tests::free_tcp_endpoint().replacen("tcp/", "tls/", 1);
    let router_args = EndpointArgs {
        mode: Some(Mode::Router),
        listen: vec![endpoint.clone()],
        no_multicast_scouting: true,
        tls_cert: Some(write(&dir, "router.pem", &router_pem.certificate)),
        tls_key: Some(write(&dir, "router-key.pem", &router_pem.private_key)),
        ..Default::default()
    };
    let router = open(&router_args).await.expect("the TLS router starts");
    let client = |ca: Option<std::path::PathBuf>| EndpointArgs {
        tls_ca: ca,
        ..EndpointArgs::client(std::slice::from_ref(&endpoint))
    };

    // two trusting clients: a queryable on one answers a query from the other, through the router
    let answering = open(&client(Some(ca_file.clone()))).await.expect("a client that trusts the CA connects");
    let _echo = answering
        .declare_queryable("tls/echo")
        .callback(|q| {
            use zenoh::Wait;
            let _ = q.reply("tls/echo", "secret").wait();
        })
        .await
        .unwrap();
    let asking = open(&client(Some(ca_file.clone()))).await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let replies = asking.get("tls/echo").timeout(Duration::from_secs(2)).await.unwrap();
    let reply = replies.recv_async().await.expect("an answer through the TLS router");
    assert_eq!(reply.result().unwrap().payload().try_to_string().unwrap(), "secret");

    // a plaintext client on the same port: the TLS handshake fails, no session
    let plaintext = EndpointArgs::client(&[endpoint.replacen("tls/", "tcp/", 1)]);
    assert!(open(&plaintext).await.is_err(), "a plaintext client connected to the TLS router");
    // a client that trusts another CA does not accept the router
    let other_ca = write(&dir, "other-ca.pem", &new_ca().unwrap().certificate);
    assert!(open(&client(Some(other_ca))).await.is_err(), "a client trusting another CA connected");
    // a tls/ endpoint without a CA is a configuration error that names the flag
    let e = client(None).to_zenoh_config().unwrap_err().to_string();
    assert!(e.contains("--tls-ca"), "{e}");

    for s in [asking, answering, router] {
        s.close().await.unwrap();
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
