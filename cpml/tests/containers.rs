//! The container deployment as a user runs it, on this machine's Docker with no registry:
//! images from this build's binaries (`docker/build-local.sh`), a secured deployment
//! (`cpml deploy init`, which writes the Compose file too), the stack up; from the host through the router: health,
//! statistics, occupancy; one link's profile changed at run time and seen in the server's
//! latency; one agent stopped and the server fusing the other alone; then everything down,
//! leaving no container, network or volume of the project behind. And a hall split into two
//! regions (`deploy init --regions west,east`): two routers in a mesh, two servers, four
//! robots on two networks; the whole map from either router; one server killed, its region
//! served by the other within 5 s, and given back with its snapshot when it returns.
//!
//! It needs `docker` and `docker-compose` (the machine's 1.29) and the workspace's binaries of
//! this build (`cargo test --workspace` builds them); without them it fails, it never skips.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use serde_json::Value;

const TAG: &str = "test";

/// One stack at a time: both tests build and remove the same images, and two stacks would
/// share this machine's two cores.
static DOCKER: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn run(cmd: &mut Command) -> Output {
    let out = cmd.output().unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
    assert!(
        out.status.success(),
        "{cmd:?} failed: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// The compose project; `down -v` however the test ends.
struct Stack {
    project: String,
    secrets: PathBuf,
    /// The routers' host ports, by the variable that sets them (`CPML_ROUTER_PORT`, or one
    /// per region); the first is where `cpml` connects.
    ports: Vec<(String, u16)>,
}

impl Stack {
    fn compose(&self) -> Command {
        let mut c = Command::new("docker-compose");
        // the Compose file `cpml deploy init` wrote beside the credentials (the repository's
        // docker-compose.yml is the same file for robots 1 and 2: a unit test keeps them equal)
        c.args(["-p", &self.project, "-f"])
            .arg(self.secrets.join("docker-compose.yml"))
            .arg("--env-file")
            .arg(self.secrets.join("credentials.env"))
            .env_remove("CPML_SECRETS_DIR")
            .envs(self.ports.iter().map(|(var, port)| (var, port.to_string())))
            .env("CPML_IMAGE_TAG", TAG);
        c
    }

    fn port(&self) -> u16 {
        self.ports[0].1
    }

    fn down(&self) -> Output {
        self.compose()
            .args(["down", "-v", "--remove-orphans", "--timeout", "10"])
            .output()
            .expect("docker-compose down")
    }

    /// Waits until every one of `services` is healthy.
    fn wait_healthy(&self, services: &[String], within: Duration) {
        let up = Instant::now();
        while !services.iter().all(|v| self.health(v) == "healthy") {
            assert!(up.elapsed() < within, "the stack was not healthy within {within:?}");
            std::thread::sleep(Duration::from_millis(500));
        }
        println!("stack healthy {:.1} s after `up`", up.elapsed().as_secs_f64());
    }

    /// `down`, then nothing of the project may be left.
    fn down_and_check(&self) {
        let down = self.down();
        assert!(down.status.success(), "down: {}", String::from_utf8_lossy(&down.stderr));
        let label = format!("label=com.docker.compose.project={}", self.project);
        for what in [&["ps", "-aq"][..], &["network", "ls", "-q"], &["volume", "ls", "-q"]] {
            let out = run(Command::new("docker").args(what).args(["--filter", &label]));
            assert!(
                out.stdout.is_empty(),
                "left behind after down: docker {what:?}: {}",
                String::from_utf8_lossy(&out.stdout)
            );
        }
    }

    fn health(&self, service: &str) -> String {
        let id = String::from_utf8_lossy(&run(self.compose().args(["ps", "-q", service])).stdout).trim().to_owned();
        let out = run(Command::new("docker").args(["inspect", "--format", "{{.State.Health.Status}}", &id]));
        String::from_utf8_lossy(&out.stdout).trim().to_owned()
    }

    /// `cpml` from the host, through the (first) router, as the operator.
    fn cpml(&self, args: &[&str]) -> Output {
        self.cpml_via(self.port(), args)
    }

    /// `cpml` from the host, through the router on `port`, as the operator.
    fn cpml_via(&self, port: u16, args: &[&str]) -> Output {
        let password = std::fs::read_to_string(self.secrets.join("credentials.txt"))
            .ok()
            .and_then(|t| t.lines().find_map(|l| l.strip_prefix("operator:").map(str::to_owned)))
            .expect("the operator's password");
        Command::new(env!("CARGO_BIN_EXE_cpml"))
            .args(args)
            .args(["--connect", &format!("tls/127.0.0.1:{port}"), "--mode", "client", "--no-multicast-scouting"])
            .arg("--tls-ca")
            .arg(self.secrets.join("ca/ca.pem"))
            .args(["--zenoh-user", "operator"])
            .env("CPML_ZENOH_PASSWORD", password)
            .output()
            .expect("run cpml")
    }

    /// The server's stats. One unanswered query (seen once, in a clean-clone CI run, 4 s
    /// after an agent was stopped) is reported with the server's and router's last log lines
    /// and asked again; a second one fails the test.
    fn stats(&self) -> Value {
        self.stats_of(&["stats", "--json"], &["server", "router"])
    }

    /// `cpml` with `args`, asked once more (and `logged` services' logs printed) when
    /// unanswered once.
    fn stats_of(&self, args: &[&str], logged: &[&str]) -> Value {
        let mut out = self.cpml(args);
        if !out.status.success() {
            let logs = self.compose().args(["logs", "--no-color", "--tail", "40"]).args(logged).output();
            let logs = logs.map(|l| String::from_utf8_lossy(&l.stdout).into_owned()).unwrap_or_default();
            println!(
                "stats unanswered once ({}); the servers' and routers' logs:\n{logs}",
                String::from_utf8_lossy(&out.stderr).trim()
            );
            out = self.cpml(args);
        }
        assert!(out.status.success(), "stats: {}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_slice(&out.stdout).expect("stats JSON")
    }
}

impl Drop for Stack {
    fn drop(&mut self) {
        let _ = self.down();
    }
}

fn counter(stats: &Value, name: &str) -> u64 {
    stats["counters"][name].as_u64().unwrap_or(0)
}

fn latency_us(stats: &Value, stage: &str, q: &str) -> f64 {
    let l = stats["latency"].as_array().and_then(|a| a.iter().find(|l| l["stage"] == stage)).expect(stage);
    l[q].as_f64().unwrap_or(0.0) / 1e3
}

/// The images of this build's binaries, removed when dropped.
struct Images;

impl Images {
    fn build() -> Images {
        let bin_dir = Path::new(env!("CARGO_BIN_EXE_cpml")).parent().expect("the binaries' directory").to_owned();
        for b in ["fusion-server", "robot-agent", "netem"] {
            assert!(
                bin_dir.join(b).exists(),
                "{} is missing: run `cargo test --workspace` (it builds every binary)",
                bin_dir.join(b).display()
            );
        }
        let started = Instant::now();
        let built = run(Command::new(cpml_tests::workspace_root().join("docker/build-local.sh"))
            .arg(&bin_dir)
            .env("CPML_IMAGE_TAG", TAG));
        println!("{}images built in {:.1} s", String::from_utf8_lossy(&built.stdout), started.elapsed().as_secs_f64());
        Images
    }
}

impl Drop for Images {
    fn drop(&mut self) {
        let images: Vec<String> =
            ["router", "fusion-server", "robot-agent", "netem"].iter().map(|t| format!("cpml/{t}:{TAG}")).collect();
        let _ = Command::new("docker").arg("rmi").args(&images).output();
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// `cpml deploy init` with `args` into a fresh directory named `name`; the stack up.
fn deploy(name: &str, args: &[&str], port_vars: &[String]) -> (PathBuf, Stack) {
    let dir = std::env::temp_dir().join(format!("cpml-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let secrets = dir.join("secrets");
    run(Command::new(env!("CARGO_BIN_EXE_cpml")).args(["deploy", "init"]).args(args).arg("--out").arg(&secrets));
    let ports = port_vars.iter().map(|v| (v.clone(), free_port())).collect();
    let stack = Stack { project: format!("cpml{name}{}", std::process::id()), secrets, ports };
    run(stack.compose().args(["up", "-d"]));
    (dir, stack)
}

fn services(names: &[&str], robots: &[u32]) -> Vec<String> {
    let mut all: Vec<String> = names.iter().map(|s| s.to_string()).collect();
    all.extend(robots.iter().flat_map(|id| [format!("netem{id}"), format!("agent{id}")]));
    all
}

#[test]
fn the_compose_stack_builds_starts_serves_and_leaves_nothing_behind() {
    let _one_at_a_time = DOCKER.lock().unwrap_or_else(|e| e.into_inner());
    let _images = Images::build();
    let (dir, stack) = deploy("compose", &[], &["CPML_ROUTER_PORT".into()]);
    stack.wait_healthy(&services(&["router", "server"], &[1, 2]), Duration::from_secs(90));
    // every link is TLS: a plaintext session on the router's port gets nowhere
    let plaintext = Command::new(env!("CARGO_BIN_EXE_cpml"))
        .args(["ping", "--mode", "client", "--no-multicast-scouting", "--connect"])
        .arg(format!("tcp/127.0.0.1:{}", stack.port()))
        .output()
        .expect("run cpml");
    assert!(!plaintext.status.success(), "a plaintext session reached the router");

    // the system works, seen from the host through the router
    let mut stats = stack.stats();
    let deadline = Instant::now() + Duration::from_secs(30);
    while counter(&stats, "paired_frames") < 200 || stats["clocks"].as_array().map_or(0, Vec::len) < 2 {
        assert!(Instant::now() < deadline, "no fusion within 30 s: {stats}");
        std::thread::sleep(Duration::from_millis(500));
        stats = stack.stats();
    }
    let query = stack.cpml(&["query", "--format", "json", "--limit", "5"]);
    assert!(query.status.success(), "query: {}", String::from_utf8_lossy(&query.stderr));
    let map: Value = serde_json::from_slice(&query.stdout).unwrap();
    assert!(map["frames"].as_u64().unwrap() > 10 && map["voxels"]["total"].as_u64().unwrap() > 0, "{map}");
    let before_p50 = latency_us(&stats, "agent_to_server", "p50_ns");
    println!("before: {} frames paired; agent → server p50 {before_p50:.0} µs", counter(&stats, "paired_frames"));

    // both links become LTE (10 ms one-way): the robots' frames arrive later at the server.
    // The stats' latency is over the last 10 s, so after 8 s most of it is LTE; the check is
    // the change (four containers on two cores put several ms of their own into any absolute
    // figure: p90 read 15–20 ms on the ideal links here)
    for link in ["robot1", "robot2"] {
        let set = stack.cpml(&["netem", "set", "--link", link, "lte"]);
        assert!(set.status.success(), "netem set: {}", String::from_utf8_lossy(&set.stderr));
    }
    let status = stack.cpml(&["netem", "status", "--link", "robot1", "--json"]);
    let status: Value = serde_json::from_slice(&status.stdout).expect("netem status JSON");
    assert_eq!(status["profile"], "lte", "{status}");
    std::thread::sleep(Duration::from_secs(8));
    let stats = stack.stats();
    let after_p50 = latency_us(&stats, "agent_to_server", "p50_ns");
    println!("after lte on both links: agent → server p50 {after_p50:.0} µs");
    assert!(after_p50 > before_p50 + 7_000.0, "p50 {before_p50:.0} → {after_p50:.0} µs");

    // the sweep drives the deployment through Zenoh alone and writes the in-process report;
    // its queries get 5 s, not 2 (a link's status query once took longer while the full suite
    // loaded this 2-core machine; this checks that the sweep drives, not how fast it is answered)
    let out_dir = dir.join("sweep");
    let sweep = stack.cpml(&[
        "sweep",
        "--deployed",
        "--timeout-ms",
        "5000",
        "--profiles",
        "lte,ideal",
        "--seconds",
        "2",
        "--warmup-s",
        "1",
        "--model-messages",
        "20000",
        "--out",
        out_dir.to_str().expect("a UTF-8 path"),
    ]);
    assert!(sweep.status.success(), "sweep: {}", String::from_utf8_lossy(&sweep.stderr));
    let report: Value = serde_json::from_str(&std::fs::read_to_string(out_dir.join("sweep.json")).unwrap()).unwrap();
    let uplink_p50 = |i: usize| report["points"][i]["live"]["uplink_radar"]["p50"].as_f64().unwrap();
    println!("sweep over the containers: uplink p50 lte {:.2} ms, ideal {:.2} ms", uplink_p50(0), uplink_p50(1));
    // the change again, not absolute figures: right after the split-hall test's twelve
    // containers, ideal read 17 ms here in one CI run (3.6 ms on a quiet machine)
    assert!(uplink_p50(0) > uplink_p50(1) + 7.0, "{report}");
    for p in report["points"].as_array().unwrap() {
        let f1 = p["occupancy_f1"].as_f64().unwrap_or(f64::NAN);
        assert!(f1 > 0.5 && f1 <= 1.0, "the server's online F1 over the point's window: {p}");
    }
    // the sweep ended on ideal; the links are back on the lte they had before it
    for link in ["robot1", "robot2"] {
        let status = stack.cpml(&["netem", "status", "--link", link, "--json"]);
        let status: Value = serde_json::from_slice(&status.stdout).expect("netem status JSON");
        assert_eq!(status["profile"], "lte", "{link} not restored: {status}");
    }
    for f in ["sweep.csv", "sweep.md", "uplink-latency-ccdf.png"] {
        assert!(out_dir.join(f).exists(), "{f}");
    }

    // one robot leaves: the server goes on with the other alone
    let single_before = counter(&stats, "single_sets");
    run(stack.compose().args(["stop", "agent2"]));
    std::thread::sleep(Duration::from_secs(4));
    let stats = stack.stats();
    let single = counter(&stats, "single_sets") - single_before;
    println!("agent 2 stopped: {single} single-robot cycles in 4 s");
    assert!(single > 40, "{single} single-robot cycles after agent 2 stopped");

    // down: nothing of the project is left
    stack.down_and_check();
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The regions of a map reply and its voxel total.
fn map_parts(map: &Value) -> (Vec<String>, u64) {
    let regions = map["regions"].as_array().map(|a| a.iter().filter_map(|r| r.as_str().map(str::to_owned)).collect());
    (regions.unwrap_or_default(), map["voxels"]["total"].as_u64().unwrap_or(0))
}

#[test]
fn a_split_hall_in_containers_serves_one_map_from_either_router_and_fails_over() {
    let _one_at_a_time = DOCKER.lock().unwrap_or_else(|e| e.into_inner());
    let _images = Images::build();
    let regions = ["west", "east"];
    let port_vars: Vec<String> = regions.iter().map(|r| cpml_system::compose::region_env("ROUTER_PORT", r)).collect();
    let (dir, stack) = deploy("regions", &["--robots", "1..4", "--regions", "west,east"], &port_vars);
    let names = ["router-west", "router-east", "server-west", "server-east"];
    stack.wait_healthy(&services(&names, &[1, 2, 3, 4]), Duration::from_secs(150));
    let (west_port, east_port) = (stack.ports[0].1, stack.ports[1].1);

    // both servers answer, each for its region, with every robot's clock known and a map
    // snapshot on disk (written every 5 s once the map changed: a kill before the first one
    // leaves nothing to restore)
    let all_stats = || stack.stats_of(&["stats", "--all", "--json"], &names);
    let deadline = Instant::now() + Duration::from_secs(60);
    let mut stats = all_stats();
    let fused = |s: &Value| {
        s.as_array().is_some_and(|a| {
            a.len() == 2
                && a.iter().all(|s| {
                    counter(s, "paired_frames") >= 100
                        && s["clocks"].as_array().map_or(0, Vec::len) == 4
                        && counter(s, "map_snapshots") >= 1
                })
        })
    };
    while !fused(&stats) {
        assert!(Instant::now() < deadline, "two servers did not fuse four robots and snapshot within 60 s: {stats}");
        std::thread::sleep(Duration::from_millis(500));
        stats = all_stats();
    }
    let owned: Vec<&Value> = stats.as_array().unwrap().iter().map(|s| &s["regions"]).collect();
    assert_eq!(owned, [&serde_json::json!(["east"]), &serde_json::json!(["west"])], "{stats}");

    // one map from either router: both regions, the same voxels give or take a cycle
    let query = |port: u16| {
        let out = stack.cpml_via(port, &["query", "--format", "json", "--limit", "1"]);
        assert!(out.status.success(), "query: {}", String::from_utf8_lossy(&out.stderr));
        map_parts(&serde_json::from_slice(&out.stdout).expect("map JSON"))
    };
    let (from_west, from_east) = (query(west_port), query(east_port));
    println!("map from router-west: {from_west:?}; from router-east: {from_east:?}");
    for (regions, voxels) in [&from_west, &from_east] {
        assert_eq!(regions, &["east", "west"], "both servers' parts");
        assert!(*voxels > 0);
    }

    // the west server is killed: the east one serves west within 5 s
    run(stack.compose().args(["kill", "server-west"]));
    let killed = Instant::now();
    let taken = loop {
        let out = stack.cpml_via(east_port, &["stats", "--all", "--json"]);
        let stats: Value = serde_json::from_slice(&out.stdout).unwrap_or(Value::Null);
        let served: Vec<&Value> =
            stats.as_array().map(|a| a.iter().map(|s| &s["regions"]).collect()).unwrap_or_default();
        if served.len() == 1 && served[0].as_array().is_some_and(|r| r.len() == 2) {
            break killed.elapsed();
        }
        assert!(killed.elapsed() < Duration::from_secs(15), "the east server never took west: {stats}");
        std::thread::sleep(Duration::from_millis(100));
    };
    println!("west served by the east server {:.2} s after the kill", taken.as_secs_f64());
    assert!(taken <= Duration::from_secs(5), "west served again only {taken:?} after the kill");
    let (regions, voxels) = query(west_port);
    assert!(regions.len() == 2 && voxels > 0, "the whole hall from the dead server's router: {regions:?}");

    // it returns with its snapshot; the east server gives west back
    run(stack.compose().args(["start", "server-west"]));
    let started = Instant::now();
    let back = loop {
        let stats = all_stats();
        let parts: Vec<&Value> = stats.as_array().map(|a| a.iter().collect()).unwrap_or_default();
        if parts.len() == 2
            && parts.iter().map(|s| &s["regions"]).eq([&serde_json::json!(["east"]), &serde_json::json!(["west"])])
        {
            break parts[1].clone();
        }
        assert!(started.elapsed() < Duration::from_secs(60), "west was not given back within 60 s: {stats}");
        std::thread::sleep(Duration::from_millis(500));
    };
    println!(
        "west back {:.1} s after its start, {} voxels restored from its snapshot",
        started.elapsed().as_secs_f64(),
        counter(&back, "map_restored_voxels")
    );
    assert!(counter(&back, "map_restored_voxels") > 0, "the restarted server restored its map: {back}");
    stack.down_and_check();
    std::fs::remove_dir_all(&dir).unwrap();
}
