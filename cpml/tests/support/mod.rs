//! The real binaries as processes of their own, for the tests that start, kill and restart
//! them (`chaos.rs`, `regions.rs`).
#![allow(dead_code)] // each test binary uses its own part

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use cpml_tests::KillOnDrop;

/// A binary of this workspace, built beside `cpml`.
pub fn binary(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_BIN_EXE_cpml")).parent().expect("the binaries' directory").to_owned();
    let path = dir.join(name);
    assert!(path.exists(), "{} is missing: run `cargo test --workspace` (it builds every binary)", path.display());
    path
}

/// A binary started with its output discarded, killed when dropped.
pub fn spawn(command: &mut Command) -> KillOnDrop {
    KillOnDrop(command.stdout(Stdio::null()).stderr(Stdio::null()).spawn().expect("the binary starts"))
}

/// The flags of a Zenoh client of the router at `endpoint`.
pub fn client_flags(endpoint: &str) -> [&str; 5] {
    ["--mode", "client", "--connect", endpoint, "--no-multicast-scouting"]
}

/// `cpml router` listening on `endpoint`, with `extra` flags (e.g. `--connect` to another
/// router: a mesh).
pub fn router(endpoint: &str, extra: &[&str]) -> KillOnDrop {
    spawn(Command::new(binary("cpml")).args(["router", "--listen", endpoint, "--no-multicast-scouting"]).args(extra))
}

/// `fusion-server` with `config`, a client of the router at `endpoint`.
pub fn server(endpoint: &str, config: &Path) -> KillOnDrop {
    spawn(Command::new(binary("fusion-server")).arg("--config").arg(config).args(client_flags(endpoint)))
}

/// `robot-agent --id id` with `extra` flags, a client of the router at `endpoint`.
pub fn agent(endpoint: &str, id: u32, extra: &[&str]) -> KillOnDrop {
    spawn(Command::new(binary("robot-agent")).args(["--id", &id.to_string()]).args(extra).args(client_flags(endpoint)))
}
