//! Helpers shared by the integration tests in `tests/tests/`: loopback Zenoh sessions that find
//! each other only through explicit endpoints (no multicast), on free ports. Whole systems
//! (server, links, agents) come from `cpml_system::System`.
#![deny(missing_docs)]

use cpml_endpoint::EndpointArgs;

/// The workspace's root directory (where `docker-compose.yml`, `examples/` and `docker/` are).
pub fn workspace_root() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("the tests crate is in the workspace").to_owned()
}

/// A TCP endpoint on a free loopback port (the system's port allocator).
pub fn free_tcp_endpoint() -> String {
    cpml_system::ports::free_tcp_endpoint().expect("a free loopback port")
}

/// Opens a peer session connected to `hub` and waits until it is connected.
pub async fn join(hub_endpoint: &str, hub: &zenoh::Session) -> zenoh::Session {
    open_joined(&EndpointArgs::peer(&[], &[hub_endpoint.to_owned()]), hub).await
}

/// Opens a session from `args` and waits (up to 5 s) until it is connected to `hub`; panics
/// if it does not connect.
pub async fn open_joined(args: &EndpointArgs, hub: &zenoh::Session) -> zenoh::Session {
    let s = open(args).await;
    let connected = cpml_endpoint::wait_connected(&s, hub.zid(), std::time::Duration::from_secs(5)).await;
    assert!(connected, "a session did not connect to the hub {} within 5 s", hub.zid());
    s
}

/// A subscriber that queues what it receives.
pub type Subscriber = zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;

/// Every message `sub` has queued so far, decoded; panics on one that is not an `M`.
pub fn received_messages<M: prost::Message + Default>(sub: &Subscriber) -> Vec<M> {
    std::iter::from_fn(|| sub.try_recv().ok().flatten())
        .map(|s| M::decode(&*s.payload().to_bytes()).expect("a message of the key's type"))
        .collect()
}

/// Opens a Zenoh session from endpoint args.
pub async fn open(args: &EndpointArgs) -> zenoh::Session {
    let config = args.to_zenoh_config().expect("valid endpoint config");
    zenoh::open(config).await.expect("open zenoh session")
}

/// A Python interpreter with `examples/python/requirements.txt`: `CPML_PYTHON`, or a virtual
/// environment under `target_tmp` made on first use (PyPI must be reachable). A failed
/// installation fails the test, it never skips.
pub fn python(target_tmp: &str) -> std::path::PathBuf {
    use std::process::{Command, Stdio};
    if let Ok(p) = std::env::var("CPML_PYTHON") {
        return p.into();
    }
    let venv = std::path::Path::new(target_tmp).join("py-venv");
    let py = venv.join("bin").join("python");
    let ready = |py: &std::path::Path| {
        Command::new(py)
            .args(["-c", "import zenoh, google.protobuf, grpc_tools, mcap, mcap_ros2, rosbags, numpy"])
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
    };
    if !ready(&py) {
        let host = std::env::var("CPML_HOST_PYTHON").unwrap_or_else(|_| "python3".into());
        let made = Command::new(&host).args(["-m", "venv"]).arg(&venv).status();
        assert!(made.is_ok_and(|s| s.success()), "`{host} -m venv {}` failed", venv.display());
        let out = Command::new(&py)
            .args(["-m", "pip", "install", "-q", "-r"])
            .arg(workspace_root().join("examples/python/requirements.txt"))
            .output()
            .expect("run pip");
        assert!(out.status.success(), "pip install failed: {}", String::from_utf8_lossy(&out.stderr));
        assert!(ready(&py), "the virtual environment lacks the examples' packages");
    }
    py
}

/// A child process that is killed (SIGKILL) and reaped when dropped, so a test that fails
/// half-way leaves no process behind.
pub struct KillOnDrop(pub std::process::Child);

impl KillOnDrop {
    /// Kills the process now (SIGKILL, no shutdown) and reaps it.
    pub fn kill(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        self.kill();
    }
}
