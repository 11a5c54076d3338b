//! The `cpml` binary as a user runs it.

use std::process::Command;

fn cpml() -> Command {
    Command::new(env!("CARGO_BIN_EXE_cpml"))
}

/// One live system at a time in this binary: the tests below run whole systems (agents,
/// server, model, links) and assert on their delivery and latency. Eight of them side by side
/// on two cores measured the machine instead (delivery 0.97 on an ideal link, an ideal
/// uplink p50 of 8 ms), so each holds this while its system runs.
fn live_system() -> std::sync::MutexGuard<'static, ()> {
    static LIVE: std::sync::Mutex<()> = std::sync::Mutex::new(());
    // a test that failed while holding it says nothing about the next one
    LIVE.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

#[test]
fn demo_runs_and_writes_a_complete_summary() {
    let _live = live_system();
    let dir = std::env::temp_dir().join(format!("cpml-demo-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (json, png) = (dir.join("summary.json"), dir.join("frame.png"));
    let listen = cpml_tests::free_tcp_endpoint();
    let out = cpml()
        .args(["demo", "--seconds", "3", "--listen", &listen, "--json"])
        .arg(&json)
        .arg("--png")
        .arg(&png)
        .output()
        .unwrap();
    assert!(out.status.success(), "demo failed: {}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("frames received") && stdout.contains("preprocessing"), "{stdout}");
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(s["robots"].as_array().unwrap().len(), 2);
    let sent = s["radar_sent"].as_u64().unwrap();
    assert!((175..=185).contains(&sent), "{s}");
    // radar publishers drop rather than queue under congestion (freshness first): allow a
    // frame or two on a loaded machine; the server counts any gap
    assert!(s["radar_received"].as_u64().unwrap() as f64 >= 0.99 * sent as f64, "{s}");
    // a 3 s run pays the start-up whole: each robot's first frames wait for its clock estimate
    // and come late, and the radars move onto the announced phase (measured: 176 of 179 paired
    // alone, 170 of 179 beside the other CLI tests)
    assert!(s["paired_frames"].as_u64().unwrap() as f64 >= 0.92 * sent as f64, "{s}");
    assert!(s["complete_set_share"].as_f64().unwrap() >= 0.85, "{s}");
    assert!(s["rejected"].as_object().unwrap().is_empty(), "{s}");
    assert!(s["graph_summaries_seen_over_zenoh"].as_u64().unwrap() >= s["cycles"].as_u64().unwrap() - 2, "{s}");
    // the shipped model ran on every cycle and is scored against the geometric ground truth
    let occ = &s["occupancy"];
    assert!(occ["model"].as_str().unwrap().contains("shipped"), "{s}");
    // every cycle's occupancy went out, or was dropped and counted (the worker never delays the
    // core: beside the other CLI tests inference took 36 ms p50 instead of 5)
    let seen = occ["frames_seen_over_zenoh"].as_u64().unwrap() + occ["inference_dropped"].as_u64().unwrap();
    assert!(seen >= s["cycles"].as_u64().unwrap() - 2, "{s}");
    assert!(occ["inference_dropped"].as_u64().unwrap() * 4 <= s["cycles"].as_u64().unwrap(), "{s}");
    assert!(occ["f1"].as_f64().unwrap() > 0.6 && occ["precision"].as_f64().unwrap() > 0.5, "{s}");
    assert!(stdout.contains("online vs geometric ground truth") && stdout.contains("end-to-end"), "{stdout}");
    for stage in
        ["agent_to_server", "transform", "filters", "labels", "graph", "preprocessing", "inference", "end_to_end"]
    {
        assert!(s["latency_us"][stage]["p50"].as_f64().unwrap() > 0.0, "{stage}: {s}");
    }
    for r in s["robots"].as_array().unwrap() {
        assert!(r["clock_estimate_error_us"].as_f64().unwrap().abs() < 1000.0, "{r}");
    }
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[1..4], b"PNG", "a PNG file");
    assert!(bytes.len() > 10_000, "a real picture, {} bytes", bytes.len());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn sim_report_prints_shares_and_json() {
    let json = std::env::temp_dir().join(format!("cpml-report-{}.json", std::process::id()));
    let out = cpml()
        .args(["sim-report", "--layout", "layout2", "--scenario", "random", "--seconds", "2", "--json"])
        .arg(&json)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("real objects") && stdout.contains("ghost"), "{stdout}");
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(report["frames"].as_u64().unwrap(), 2 * 60);
    std::fs::remove_file(&json).unwrap();
}

#[test]
fn bad_arguments_fail_with_a_clear_message() {
    let out = cpml().args(["sim-report", "--layout", "nowhere", "--seconds", "1"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown layout \"nowhere\""));
    // the demo's own check, not a flag-parsing error: negative numbers reach it
    let out = cpml().args(["demo", "--seconds", "-1"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--seconds must be a positive number"), "{err}");
    let out = cpml().args(["demo", "--seconds", "1", "--linger", "-2"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--linger must be"));
    let out = cpml().args(["demo", "--seconds", "1", "--listen", "bogus"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("listen = bogus"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn demo_memory_stays_flat_over_a_minute() {
    let _live = live_system();
    let json = std::env::temp_dir().join(format!("cpml-soak-{}.json", std::process::id()));
    let listen = cpml_tests::free_tcp_endpoint();
    let out = cpml()
        .args(["demo", "--seconds", "60", "--no-png", "--listen", &listen, "--json"])
        .arg(&json)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rss = |k: &str| s[k].as_f64().unwrap();
    let (early, half, end) = (rss("rss_mib_after_2s"), rss("rss_mib_at_half"), rss("rss_mib_at_end"));
    println!("resident memory {early:.1} MiB after 2 s, {half:.1} MiB after 30 s, {end:.1} MiB after 60 s");
    // the first ~25 s raise the allocator's high-water mark: freed memory stays in the process
    // (gnn::tune_process) and the model's working set grows with the largest graph seen so far,
    // up to the 500-node cap (alone: 28.7 → 32.0 MiB, flat from 24 s on; without the model
    // 1.2 MiB). A leak keeps growing after that: 3 MiB over the last 30 s is ~1.7 KB per radar
    // frame (measured 0.1 MiB alone, 1.6 MiB with the other CLI tests beside it)
    assert!(end - half < 3.0, "memory grew from {half:.1} MiB at 30 s to {end:.1} MiB at 60 s");
    assert!(end - early < 10.0, "memory grew from {early:.1} to {end:.1} MiB");
    let (sent, received) = (s["radar_sent"].as_u64().unwrap(), s["radar_received"].as_u64().unwrap());
    // a leak or a stall shows as lost frames; a saturated machine alone loses a few (99.2 %
    // received in a full CLI run on a VM running 1.7× slow)
    assert!(received as f64 >= 0.98 * sent as f64, "received {received} of {sent}");
    std::fs::remove_file(&json).unwrap();
}

#[test]
fn stats_without_a_server_fails_clearly() {
    let hub = cpml_tests::free_tcp_endpoint();
    // a peer that listens but serves no stats: the query times out with a clear message
    let out =
        cpml().args(["stats", "--listen", &hub, "--no-multicast-scouting", "--timeout-ms", "300"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("fusion server") && err.contains("nobody answered on cpml/server/stats"), "{err}");
}

/// A one-point in-process sweep of two robots on the ideal UDP link with `extra` flags;
/// its sweep.json.
fn two_robot_sweep(dir: &std::path::Path, extra: &[&str]) -> serde_json::Value {
    let out = cpml()
        .args(["sweep", "--profiles", "ideal", "--transports", "udp", "--robots", "2"])
        .args(["--warmup-s", "0.5", "--model-messages", "20000", "--out"])
        .arg(dir)
        .args(extra)
        .output()
        .unwrap();
    assert!(out.status.success(), "sweep failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_str(&std::fs::read_to_string(dir.join("sweep.json")).unwrap()).unwrap()
}

/// The sweep in virtual time from the command line: a protocol file's two sessions, a delay
/// grid, the fleet model; the report says what it played, and misuse names the flag.
#[test]
fn a_virtual_sweep_plays_a_protocol_and_reports_what_it_played() {
    let _live = live_system(); // it takes both cores while it runs
    let dir = std::env::temp_dir().join(format!("cpml-sweep-virtual-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let protocol = dir.join("two.toml");
    std::fs::write(
        &protocol,
        "name = \"two\"\nseconds = 3.0\n[[session]]\nid = \"a\"\nlayout = \"layout1\"\nscenario = \"horizontal\"\nseed = 1\nsplit = \"test\"\n[[session]]\nid = \"b\"\nlayout = \"layout2\"\nscenario = \"diagonal\"\nseed = 2\nsplit = \"test\"\n",
    )
    .unwrap();
    let slow = dir.join("both-50.toml");
    std::fs::write(&slow, "name = \"both-50ms\"\n[uplink]\ndelay_ms = 50.0\n[downlink]\ndelay_ms = 50.0\n").unwrap();
    let out = cpml()
        .args(["sweep", "--virtual", "--features", "fleet", "--model-messages", "20000", "--compute-ms", "1"])
        .arg("--profiles")
        .arg(format!("ideal,{}", slow.display()))
        .arg("--protocol")
        .arg(&protocol)
        .arg("--out")
        .arg(&dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("sweep.json")).unwrap()).unwrap();
    assert_eq!(report["features"], "fleet");
    let points = report["points"].as_array().unwrap();
    assert_eq!(points.len(), 2);
    for p in points {
        let v = &p["virtual_time"];
        assert_eq!((v["sessions"].as_u64(), v["session_seconds"].as_f64()), (Some(2), Some(6.0)), "{v}");
        assert!(p["occupancy_f1"].as_f64().unwrap() > 0.8, "{}", p["occupancy_f1"]);
    }
    // 50 ms each way: 50 ms more from sensor to fusion, and a picture a round trip older held
    let e2e = |i: usize| points[i]["live"]["end_to_end_newest"]["p50"].as_f64().unwrap();
    assert!((e2e(1) - e2e(0) - 50.0).abs() < 5.0, "{} → {}", e2e(0), e2e(1));
    let age = |i: usize| points[i]["live"]["per_robot"]["1"]["downlink"]["age_p50_ms"].as_f64().unwrap();
    assert!(age(1) > age(0) + 90.0, "{} → {}", age(0), age(1));
    let md = std::fs::read_to_string(dir.join("sweep.md")).unwrap();
    assert!(md.contains("| virtual |") && md.contains("Virtual time: every point played 2 sessions"), "{md}");
    // virtual time models datagram links only; --protocol belongs to --virtual
    let out = cpml().args(["sweep", "--virtual", "--transports", "tcp", "--out"]).arg(&dir).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--transports"), "{err}");
    let out = cpml().args(["sweep", "--protocol", "thesis", "--out"]).arg(&dir).output().unwrap();
    assert_eq!(out.status.code(), Some(2), "{}", String::from_utf8_lossy(&out.stderr));
    let out = cpml().args(["sweep", "--virtual", "--fusion-policy", "hurry", "--out"]).arg(&dir).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.code() == Some(2) && err.contains("--fusion-policy") && err.contains("at-once"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Robot 1 pinned to a lossy link while robot 2's is the swept ideal one: robot 1's own
/// figures show the loss, robot 2's do not.
#[test]
fn a_lossy_robot1_link_leaves_robot2_unchanged() {
    let _live = live_system();
    let dir = std::env::temp_dir().join(format!("cpml-sweep-pin-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let lossy = dir.join("lossy.toml");
    std::fs::write(&lossy, "name = \"lossy30\"\n[uplink]\nloss = { model = \"bernoulli\", p = 0.3 }\n[downlink]\n")
        .unwrap();
    let pin = format!("robot1={}", lossy.display());
    let report = two_robot_sweep(&dir, &["--link", &pin, "--seconds", "3"]);
    let point = &report["points"][0];
    assert_eq!(point["condition"]["pinned"]["1"], "lossy30", "{}", point["condition"]);
    let robot =
        |r: &str, field: &str| point["live"]["per_robot"][r]["radar_delivery"][field].as_f64().unwrap_or(f64::NAN);
    assert!((0.6..0.8).contains(&robot("1", "ratio")), "robot 1 behind 30 % loss: {}", robot("1", "ratio"));
    assert!(robot("2", "ratio") > 0.98, "robot 2 on the ideal link: {}", robot("2", "ratio"));
    let p50 = point["live"]["per_robot"]["2"]["uplink_radar"]["p50"].as_f64().unwrap();
    assert!(p50 < 5.0, "robot 2's uplink p50 {p50} ms");
    // the occupancy comes back to both robots (robot 2's downlink is ideal)
    let downlink = &point["live"]["per_robot"]["2"]["downlink"];
    assert!(downlink["frames"].as_u64().unwrap() > 30 && downlink["p50_ms"].as_f64().unwrap() > 0.0, "{downlink}");
    // what robot 2 held nearby at its radar instants: about one cycle old (33 ms; a few hundred
    // when inference queues on a slow machine), mostly right now
    let (age, precision) = (downlink["age_p50_ms"].as_f64().unwrap(), downlink["held_precision_now"].as_f64().unwrap());
    assert!((1.0..1000.0).contains(&age) && precision > 0.5, "{downlink}");
    assert!(downlink["held_precision_at_capture"].as_f64().unwrap() >= precision - 0.05, "{downlink}");
    let md = std::fs::read_to_string(dir.join("sweep.md")).unwrap();
    assert!(md.contains("ideal [robot1=lossy30]") && md.contains("Per robot"), "{md}");
    // a pin on a robot the sweep does not run is refused before anything starts
    let out = cpml()
        .args(["sweep", "--profiles", "ideal", "--robots", "2", "--link", "robot9=lte", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--link") && err.contains("robot9"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A scheduled outage of robot 1's link: its frames captured during it are lost, it is
/// fused again soon after, and robot 2 does not notice.
#[test]
fn a_scheduled_outage_costs_its_robot_the_outage_and_nothing_more() {
    let _live = live_system();
    let dir = std::env::temp_dir().join(format!("cpml-sweep-outage-{}", std::process::id()));
    let report = two_robot_sweep(&dir, &["--schedule", "robot1=outage@1-2", "--seconds", "3.5"]);
    let point = &report["points"][0];
    let event = &point["events"][0];
    assert_eq!(event["event"]["profile"], "outage", "{point}");
    let during = event["delivery_during"].as_f64().unwrap();
    assert!(during < 0.1, "frames captured during the outage got through: {during}");
    let back = event["back_after_ms"].as_f64().unwrap();
    assert!((0.0..500.0).contains(&back), "robot 1 fused again {back} ms after the outage");
    let delivery = |r: &str| point["live"]["per_robot"][r]["radar_delivery"]["ratio"].as_f64().unwrap();
    // 1 s of 3.5 lost
    assert!((0.6..0.8).contains(&delivery("1")), "robot 1: {}", delivery("1"));
    assert!(delivery("2") > 0.98, "robot 2: {}", delivery("2"));
    let md = std::fs::read_to_string(dir.join("sweep.md")).unwrap();
    assert!(md.contains("Link events") && md.contains("robot1=outage@1-2"), "{md}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A small real sweep: a lossy UDP grid point and a TCP one, with every output file written
/// and the loss visible where it should be (UDP loses frames; TCP delivers them late).
#[test]
fn sweep_writes_csv_json_and_plots_that_show_the_loss() {
    let _live = live_system();
    let dir = std::env::temp_dir().join(format!("cpml-sweep-{}", std::process::id()));
    let out = cpml()
        .args(["sweep", "--profiles", "ideal", "--transports", "udp,tcp", "--loss", "0.2", "--robots", "3"])
        .args(["--seconds", "3", "--warmup-s", "0.5", "--model-messages", "20000", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "sweep failed: {}", String::from_utf8_lossy(&out.stderr));
    let csv = std::fs::read_to_string(dir.join("sweep.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3, "{csv}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("sweep.json")).unwrap()).unwrap();
    let points = report["points"].as_array().unwrap();
    let delivery = |i: usize| points[i]["live"]["radar_delivery"]["ratio"].as_f64().unwrap();
    assert_eq!(points[0]["condition"]["transport"], "udp");
    assert!((0.7..0.9).contains(&delivery(0)), "udp delivery {} under 20 % loss", delivery(0));
    assert!(delivery(1) > 0.99, "tcp re-sends: delivery {}", delivery(1));
    // three robots, each behind its own lossy link: over UDP a set misses a robot whenever
    // one of the three frames is lost (about 1 − 0.8³ ≈ 49 % of the sets); TCP re-sends
    assert_eq!(report["robots"], 3);
    let complete = |i: usize| points[i]["live"]["complete_set_share"].as_f64().unwrap();
    assert!((0.2..0.85).contains(&complete(0)), "udp complete sets {}", complete(0));
    assert!(complete(1) > complete(0), "tcp complete sets {} vs udp {}", complete(1), complete(0));
    // the server's online F1 over each point's window (the shipped fleet model for 3 robots)
    for p in points {
        let f1 = p["occupancy_f1"].as_f64().unwrap_or(f64::NAN);
        assert!(f1 > 0.5 && f1 <= 1.0, "occupancy_f1 {f1}");
    }
    // the occupancy (after inference) is published after the cycle's summary it came from
    for p in points {
        let live = &p["live"];
        let (occupancy, fused) =
            (live["occupancy_e2e_newest"]["p50"].as_f64().unwrap(), live["end_to_end_newest"]["p50"].as_f64().unwrap());
        assert!(occupancy >= fused && live["occupancy_e2e"]["n"].as_u64().unwrap() > 50, "{live}");
    }
    let model_loss = points[0]["model"]["loss"].as_f64().unwrap();
    assert!((model_loss - 0.2).abs() < 0.02, "{model_loss}");
    let pngs = ["uplink-latency-ccdf.png", "end-to-end-latency.png", "deadline-miss.png"];
    for png in pngs {
        let bytes = std::fs::read(dir.join(png)).unwrap();
        assert!(bytes.starts_with(b"\x89PNG") && bytes.len() > 10_000, "{png}");
    }
    // the plots and tables come back from sweep.json alone
    for f in pngs.iter().chain(&["sweep.csv", "sweep.md"]) {
        std::fs::remove_file(dir.join(f)).unwrap();
    }
    let out = cpml().args(["sweep", "--replot"]).arg(&dir).output().unwrap();
    assert!(out.status.success(), "replot failed: {}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(std::fs::read_to_string(dir.join("sweep.csv")).unwrap(), csv, "the same CSV from the JSON");
    for png in pngs {
        assert!(std::fs::read(dir.join(png)).unwrap().starts_with(b"\x89PNG"), "{png} redrawn");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn netem_commands_fail_clearly() {
    let out = cpml().args(["netem", "set", "--link", "robot1", "7g"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown profile \"7g\""));
    let hub = cpml_tests::free_tcp_endpoint();
    let out = cpml()
        .args([
            "netem",
            "status",
            "--link",
            "robot1",
            "--listen",
            &hub,
            "--no-multicast-scouting",
            "--timeout-ms",
            "300",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("nobody answered on cpml/netem/robot1/stats"));
    let out = cpml().args(["sweep", "--seconds", "0"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--seconds: must be a positive number"));
    let out = cpml().args(["sweep", "--loss", "1.5"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("uplink.loss.p"), "{}", String::from_utf8_lossy(&out.stderr));
    let out = cpml().args(["sweep", "--replot", "/nonexistent-sweep-dir"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent-sweep-dir/sweep.json"));
}

#[test]
fn demo_through_emulated_links_reports_them() {
    let _live = live_system();
    let dir = std::env::temp_dir().join(format!("cpml-demo-links-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let json = dir.join("summary.json");
    let listen = cpml_tests::free_tcp_endpoint();
    let out = cpml()
        .args(["demo", "--seconds", "3", "--no-png", "--listen", &listen, "--link-profile", "lte", "--link-transport"])
        .args(["tcp", "--json"])
        .arg(&json)
        .output()
        .unwrap();
    assert!(out.status.success(), "demo failed: {}", String::from_utf8_lossy(&out.stderr));
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let links = s["links"].as_array().unwrap();
    assert_eq!(links.len(), 2);
    for l in links {
        assert_eq!((l["profile"].as_str(), l["transport"].as_str()), (Some("lte"), Some("tcp")));
        assert!(l["stats"]["uplink"]["stream"]["segments"].as_u64().unwrap() > 500, "{l}");
    }
    // LTE's 10 ms uplink shows in the server's measurement
    let p50 = s["latency_us"]["agent_to_server"]["p50"].as_f64().unwrap();
    assert!(p50 > 9_000.0, "agent → server p50 {p50} µs over lte");
    let out = cpml().args(["demo", "--seconds", "1", "--link-profile", "7g"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--link-profile"));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `cpml sweep --deployed` against a running system it did not start (server, netem links and
/// agents with offset clocks, here in this test's process), over Zenoh alone.
#[test]
fn sweep_drives_a_deployed_system_over_zenoh() {
    let _live = live_system();
    use std::time::Duration;

    use cpml_system::{LinkSpec, System, SystemSpec};

    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    rt.block_on(async {
        let agent = |id: u32, offset_ms: i64| {
            let mut c = robot_agent::config::AgentConfig { id, ..Default::default() };
            c.clock.offset_ns = offset_ms * 1_000_000;
            c
        };
        let spec = SystemSpec {
            agents: vec![agent(1, 250), agent(2, -150)],
            links: Some(LinkSpec {
                robots: Vec::new(),
                transport: netem::proxy::Transport::Udp,
                profile: netem::profiles::LinkProfile::shipped("ideal").unwrap(),
                seed: 1,
                scheduling: Default::default(),
            }),
            ..Default::default()
        };
        let system = System::start(spec).await.expect("the system starts");
        let tcp = system.endpoint().to_owned();
        tokio::time::sleep(Duration::from_secs(2)).await; // clocks estimated

        let dir = std::env::temp_dir().join(format!("cpml-sweep-deployed-{}", std::process::id()));
        let (tcp2, dir2) = (tcp.clone(), dir.clone());
        let out = tokio::task::spawn_blocking(move || {
            cpml()
                .args(["sweep", "--deployed", "--connect", &tcp2, "--no-multicast-scouting", "--profiles", "ideal,lte"])
                .args(["--seconds", "2", "--warmup-s", "0.5", "--model-messages", "20000", "--out"])
                .arg(&dir2)
                .args(["--schedule", "robot2=outage@1-1.2"])
                .output()
        })
        .await
        .unwrap()
        .unwrap();
        system.stop().await.expect("the system stops cleanly");
        assert!(out.status.success(), "sweep failed: {}", String::from_utf8_lossy(&out.stderr));
        let report: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("sweep.json")).unwrap()).unwrap();
        let points = report["points"].as_array().unwrap();
        assert_eq!(points.len(), 2);
        let uplink_p50 = |i: usize| points[i]["live"]["uplink_radar"]["p50"].as_f64().unwrap();
        // the robots' clocks are 250 ms and −150 ms off: the server's estimates correct them.
        // The profile took effect: LTE's 10 ms one-way delay shows on top of what ideal takes
        // (ideal measured ≈ 5 ms in a debug build, 8.1 ms in a full CLI run on a VM running
        // 1.7× slow: an absolute bound on it measures the machine, the difference the link)
        let (ideal, lte) = (uplink_p50(0), uplink_p50(1));
        assert!(ideal < 20.0, "ideal uplink p50 {ideal} ms");
        assert!(lte - ideal > 5.0 && lte < 60.0, "lte uplink p50 {lte} ms against ideal {ideal} ms (10 ms profile)");
        // LTE's HARQ leaves ≈ 1e-4 of packets lost; the rest is this machine: the CLI tests
        // share two cores (it read ≤ 0.95 once in a full run, 0.99+ alone)
        assert!(points[1]["live"]["radar_delivery"]["ratio"].as_f64().unwrap() > 0.9, "{}", points[1]["live"]);
        assert_eq!(points[1]["links"][0]["profile"], "lte");
        assert_eq!(points[1]["condition"]["transport"], "udp");
        // robot 2's link was cut for 0.2 s of each window, over the deployment's control
        for p in points {
            let e = &p["events"][0];
            assert!(e["delivery_during"].as_f64().unwrap() < 0.5, "{e}");
            assert!((0.0..500.0).contains(&e["back_after_ms"].as_f64().unwrap()), "{e}");
        }
        // the deployment's fleet is the robots whose clocks the server knows
        assert_eq!(report["robots"], 2);
        assert!(points[0]["live"]["complete_set_share"].as_f64().unwrap() > 0.8, "{}", points[0]["live"]);
        std::fs::remove_dir_all(&dir).unwrap();
    });
}

/// `cpml infer` on a model file saved with PyG's names: the logits the library computes, and
/// clear errors for bad graphs and bad model files.
#[test]
fn infer_prints_logits_and_refuses_bad_input() {
    use candle_core::{Device, Tensor};
    use gnn::gatv2::{Gatv2Config, Gatv2Net};
    use gnn::Pass;

    let dir = std::env::temp_dir().join(format!("cpml-infer-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let model = dir.join("standard-t3.safetensors");
    let varmap = candle_nn::VarMap::new();
    let net = Gatv2Net::fresh(Gatv2Config::standard(17), &varmap, &Device::Cpu).unwrap();
    varmap.save(&model).unwrap();
    let rows: Vec<Vec<f32>> = (0..12).map(|i| (0..17).map(|k| ((i * 17 + k) % 7) as f32 / 7.0).collect()).collect();
    let graph = dir.join("graph.json");
    std::fs::write(&graph, serde_json::json!({ "x": rows }).to_string()).unwrap();
    let infer = |arch: &str, window: &str, model: &std::path::Path, graph: &std::path::Path| {
        cpml()
            .args(["infer", "--arch", arch, "--window", window, "--model"])
            .arg(model)
            .arg("--graph")
            .arg(graph)
            .output()
            .unwrap()
    };
    let out = infer("standard-gatv2", "3", &model, &graph);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let printed: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let logits: Vec<f64> = printed["logits"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    let x = Tensor::from_vec(rows.concat(), (12, 17), &Device::Cpu).unwrap();
    let expected = net.forward(&x, Pass::Eval).unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(logits.len(), 12);
    for (a, b) in logits.iter().zip(&expected) {
        assert!((a - f64::from(*b)).abs() < 1e-6, "{a} vs {b}");
    }
    let err = |out: std::process::Output| {
        assert_eq!(out.status.code(), Some(2));
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    assert!(err(infer("standard-gatv2", "1", &model, &graph)).contains("16 features"), "T1 takes 16 features");
    assert!(
        err(infer("complex-gatv2", "3", &model, &graph)).contains("convs.0"),
        "architecture mismatch names a tensor"
    );
    assert!(err(infer("ecc", "3", &model, &graph)).contains("convs.0.nn.0.weight"));
    for (text, why) in [
        (r#"{"x": []}"#, "no nodes"),
        (r#"{"x": [[1, 2], [1]]}"#, "node 1 has 1 features"),
        (r#"{"x": [[null]]}"#, "expected"),
        (r#"{"nodes": 3}"#, "expected"),
    ] {
        std::fs::write(&graph, text).unwrap();
        let e = err(infer("standard-gatv2", "3", &model, &graph));
        assert!(e.contains(why), "{text}: {e}");
    }
    std::fs::write(&graph, serde_json::json!({ "x": rows }).to_string()).unwrap();
    let e = err(infer("standard-gatv2", "3", &dir.join("missing.safetensors"), &graph));
    assert!(e.contains("missing.safetensors"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `cpml dataset build` → `cpml train` → `cpml eval` → `cpml infer` on what they wrote.
#[test]
fn train_and_eval_write_reports_plots_and_a_loadable_model() {
    let _live = live_system();
    let dir = std::env::temp_dir().join(format!("cpml-train-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let protocol = dir.join("mini.toml");
    std::fs::write(
        &protocol,
        "name = 'mini'\nseconds = 2.0\n\
         [[session]]\nid = 'a'\nlayout = 'layout1'\nscenario = 'horizontal'\nseed = 1\nsplit = 'train'\n\
         [[session]]\nid = 'b'\nlayout = 'layout2'\nscenario = 'random'\nseed = 2\nsplit = 'validation'\n\
         [[session]]\nid = 'c'\nlayout = 'layout1'\nscenario = 'random'\nseed = 3\nsplit = 'test'\n",
    )
    .unwrap();
    let data = dir.join("data");
    let ok = |out: std::process::Output| {
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    ok(cpml()
        .args(["dataset", "build", "--window", "1", "--protocol"])
        .arg(&protocol)
        .arg("--out")
        .arg(&data)
        .output()
        .unwrap());
    let run = dir.join("run");
    let stdout = ok(cpml()
        .args(["train", "--arch", "voxel-mlp", "--window", "1", "--epochs", "3", "--batch-graphs", "8", "--data"])
        .arg(&data)
        .arg("--out")
        .arg(&run)
        .output()
        .unwrap());
    assert!(stdout.contains("best epoch"), "{stdout}");
    for file in ["model.safetensors", "report.json", "loss.png", "confusion.png", "pr.png"] {
        assert!(run.join(file).is_file(), "{file} missing");
    }
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["history"].as_array().unwrap().len(), 3);
    assert_eq!(report["config"]["spec"]["arch"], "voxel-mlp");
    let eval = dir.join("eval");
    let stdout =
        ok(cpml().args(["eval", "--latency-graphs", "5", "--run"]).arg(&run).arg("--out").arg(&eval).output().unwrap());
    assert!(stdout.contains("all occupied") && stdout.contains("voxel-mlp T1"), "{stdout}");
    let e: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(eval.join("eval.json")).unwrap()).unwrap();
    let rows = e["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 4, "three baselines and the model: {rows:?}");
    assert_eq!(rows[0]["recall"], 1.0, "all occupied finds every occupied voxel");
    assert_eq!(rows[0]["halo_false_alarm_rate"], 1.0, "and calls every empty voxel occupied");
    assert!(rows[2]["name"].as_str().unwrap().contains("within 0.3 m"), "the density baseline: {rows:?}");
    assert!(rows[3]["class_recall"]["boundary"].as_f64().is_some(), "{:?}", rows[3]);
    let table = std::fs::read_to_string(eval.join("eval.md")).unwrap();
    assert!(table.contains("recall boundary") && table.contains("F1 layout"), "{table}");
    assert!(eval.join("eval-f1.png").is_file() && eval.join("eval.md").is_file());
    // the model file says what it is: infer needs no --arch / --window, and refuses a wrong claim
    let graph = dir.join("graph.json");
    std::fs::write(&graph, serde_json::json!({ "x": [vec![0.5f32; 16], vec![0.1f32; 16]] }).to_string()).unwrap();
    let infer = |flags: &[&str]| {
        cpml()
            .arg("infer")
            .args(flags)
            .arg("--model")
            .arg(run.join("model.safetensors"))
            .arg("--graph")
            .arg(&graph)
            .output()
            .unwrap()
    };
    let printed: serde_json::Value = serde_json::from_str(&ok(infer(&[]))).unwrap();
    assert_eq!(printed["logits"].as_array().unwrap().len(), 2);
    ok(infer(&["--arch", "voxel-mlp", "--window", "1"]));
    let out = infer(&["--arch", "ecc", "--window", "1"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("the file is voxel-mlp T1"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = infer(&["--arch", "ecc"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("together"));
    // without its weights a run's earlier result is reused, if it was measured on this split
    let eval_again = |run: &std::path::Path| {
        cpml()
            .args(["eval", "--latency-graphs", "5", "--run"])
            .arg(run)
            .arg("--data")
            .arg(&data)
            .arg("--out")
            .arg(dir.join("eval2"))
            .output()
            .unwrap()
    };
    std::fs::remove_file(run.join("model.safetensors")).unwrap();
    let stdout = ok(eval_again(&run));
    assert!(stdout.contains("1 of 1 runs come from their `test.json`"), "{stdout}");
    let again: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("eval2/eval.json")).unwrap()).unwrap();
    assert_eq!(again["runs"][0]["reused"], true);
    assert_eq!(again["rows"][2]["f1"], e["rows"][2]["f1"]);
    let test_json = run.join("test.json");
    let stored = std::fs::read_to_string(&test_json).unwrap();
    let mut tampered: serde_json::Value = serde_json::from_str(&stored).unwrap();
    tampered["split"]["graphs"] = (tampered["split"]["graphs"].as_u64().unwrap() + 1).into();
    std::fs::write(&test_json, tampered.to_string()).unwrap();
    let out = eval_again(&run);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("measured on a test split"), "{stderr}");
    std::fs::remove_file(&test_json).unwrap();
    let out = eval_again(&run);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("no model.safetensors to evaluate"), "{stderr}");
    // a T1 model refuses T3 training data, naming the flag
    let out = cpml()
        .args(["train", "--arch", "voxel-mlp", "--window", "3", "--epochs", "1", "--data"])
        .arg(&data)
        .arg("--out")
        .arg(dir.join("bad"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--window 3"), "{}", String::from_utf8_lossy(&out.stderr));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `cpml deploy init` writes a router config Zenoh accepts, private credentials and the
/// Compose file for its robots (lists and ranges), and keeps existing passwords when a robot
/// is added.
#[test]
fn deploy_init_writes_config_and_keeps_passwords_when_a_robot_is_added() {
    use std::os::unix::fs::PermissionsExt;
    let dir = std::env::temp_dir().join(format!("cpml-deploy-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let init = |robots: &str| {
        let out = cpml().args(["deploy", "init", "--robots", robots, "--out"]).arg(&dir).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        cpml_endpoint::access::Credentials::parse(&std::fs::read_to_string(dir.join("credentials.txt")).unwrap())
            .unwrap()
    };
    let first = init("1,2");
    assert_eq!(first.0.keys().cloned().collect::<Vec<_>>(), ["netem", "operator", "robot1", "robot2", "server"]);
    let mode = std::fs::metadata(dir.join("credentials.txt")).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o600);
    let second = init("1,2,3");
    assert_eq!(second.0["robot1"], first.0["robot1"], "existing passwords are kept");
    assert!(second.0.contains_key("robot3"));
    let router = std::fs::read_to_string(dir.join("router.json5")).unwrap();
    assert!(zenoh::Config::from_json5(&router).is_ok());
    assert!(router.contains("cpml/robot/3/radar"));
    let env = std::fs::read_to_string(dir.join("credentials.env")).unwrap();
    assert!(env.contains(&format!("CPML_PASSWORD_ROBOT3={}", second.0["robot3"])), "{env}");
    // the Compose file for the robots, beside the credentials: a link and an agent each
    let compose = std::fs::read_to_string(dir.join("docker-compose.yml")).unwrap();
    assert!(compose.contains("\n  agent3:\n") && compose.contains("\n  netem3:\n"), "{compose}");
    assert!(compose.contains("CPML_ROBOT_IDS: \"1,2,3\"") && compose.contains("CPML_GRAPH_FEATURES: fleet"));
    let ten = init("1..10");
    assert!(ten.0.contains_key("robot10") && ten.0["robot3"] == second.0["robot3"]);
    assert_eq!(std::fs::read_to_string(dir.join("docker-compose.yml")).unwrap().matches("\n  agent").count(), 10);
    for bad in ["0", "1,1", "3..1", "1..65", "a"] {
        let out = cpml().args(["deploy", "init", "--robots", bad, "--out"]).arg(&dir).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.code() == Some(2) && err.contains("--robots"), "{bad}: {err}");
    }
    // a hall split into regions: a mesh password, a server file per region the server accepts
    let out = cpml().args(["deploy", "init", "--robots", "1..4", "--regions", "west,east", "--out"]).arg(&dir).output();
    let out = out.unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let meshed =
        cpml_endpoint::access::Credentials::parse(&std::fs::read_to_string(dir.join("credentials.txt")).unwrap());
    assert!(meshed.unwrap().0.contains_key("mesh"));
    let env = std::fs::read_to_string(dir.join("credentials.env")).unwrap();
    assert!(env.contains("CPML_ROUTER_PORT_WEST=7447\nCPML_ROUTER_PORT_EAST=7448\n"), "{env}");
    for region in ["west", "east"] {
        let file = dir.join(format!("regions/server-{region}.toml"));
        let mut config = fusion_server::config::FusionServerConfig::from_file(&file).unwrap();
        config.robots = vec![1, 2, 3, 4];
        let core = config.core_config().unwrap_or_else(|e| panic!("{}: {e}", file.display()));
        assert_eq!(core.regions.expect("regions").owned_names(), vec![region.to_owned()]);
    }
    let out = cpml().args(["deploy", "init", "--regions", "west", "--out"]).arg(&dir).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.code() == Some(2) && err.contains("--regions") && err.contains("2 to 8"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `cpml deploy init` makes a deployment whose router speaks only TLS: `cpml router`
/// runs its config, a client with the CA and a login gets in, a plaintext client and a client
/// without the CA do not, and a wrong password says what to check.
#[test]
fn a_tls_deployment_lets_in_only_its_own_clients() {
    let _live = live_system();
    let dir = std::env::temp_dir().join(format!("cpml-deploy-tls-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let out = cpml()
        .args(["deploy", "init", "--listen", &format!("tcp/127.0.0.1:{port}"), "--dictionary-path"])
        .arg(dir.join("credentials.txt"))
        .arg("--out")
        .arg(&dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for f in ["ca/ca.pem", "ca-key.pem", "router.pem", "router-key.pem"] {
        assert!(dir.join(f).exists(), "{f} missing");
    }
    let router_config = std::fs::read_to_string(dir.join("router.json5")).unwrap();
    assert!(router_config.contains("listen_certificate"), "{router_config}");
    let router = cpml().args(["router", "--zenoh-config"]).arg(dir.join("router.json5")).spawn().unwrap();
    let router = cpml_tests::KillOnDrop(router);
    let password =
        cpml_endpoint::access::Credentials::parse(&std::fs::read_to_string(dir.join("credentials.txt")).unwrap())
            .unwrap()
            .0["operator"]
            .clone();
    let ping = |endpoint: &str, ca: bool, password: &str| {
        let mut c = cpml();
        c.args(["ping", "--mode", "client", "--no-multicast-scouting", "--connect", endpoint]).args([
            "--zenoh-user",
            "operator",
            "--zenoh-password",
            password,
        ]);
        if ca {
            c.arg("--tls-ca").arg(dir.join("ca/ca.pem"));
        }
        c.output().unwrap()
    };
    let tls = format!("tls/127.0.0.1:{port}");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
    while !ping(&tls, true, &password).status.success() {
        assert!(std::time::Instant::now() < deadline, "no TLS session with the router within 10 s");
        std::thread::sleep(std::time::Duration::from_millis(200));
    }
    assert!(!ping(&format!("tcp/127.0.0.1:{port}"), false, &password).status.success(), "plaintext got in");
    let no_ca = ping(&tls, false, &password);
    assert!(String::from_utf8_lossy(&no_ca.stderr).contains("--tls-ca"), "{}", String::from_utf8_lossy(&no_ca.stderr));
    let wrong = ping(&tls, true, "not-the-password");
    let err = String::from_utf8_lossy(&wrong.stderr);
    assert!(!wrong.status.success() && err.contains("operator") && err.contains("password"), "{err}");
    drop(router);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A closed standard output (`cpml netem profiles | head -0`) ends the program quietly with
/// exit code 0, like any Unix tool, not with a panic report and exit code 101.
#[test]
fn a_closed_pipe_ends_quietly() {
    let dir = std::env::temp_dir().join(format!("cpml-pipe-{}", std::process::id()));
    let dir_arg = dir.to_str().expect("a UTF-8 temp dir");
    for args in [&["netem", "profiles"][..], &["deploy", "init", "--out", dir_arg][..]] {
        let (reader, writer) = std::io::pipe().unwrap();
        drop(reader); // closed before the program writes: its first write fails
        let out = cpml().args(args).stdout(writer).stderr(std::process::Stdio::piped()).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(0), "{args:?}: {stderr}");
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `cpml netem profiles` shows what a profile delivers beside what it draws: in-order
/// delivery of N(2, 0.5) ms at 1 kHz raises the mean; a measured histogram's range shows; a
/// bad file and a bad flag are named.
#[test]
fn netem_profiles_show_the_delay_drawn_and_delivered() {
    let dir = std::env::temp_dir().join(format!("cpml-profiles-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("jittery.toml");
    std::fs::write(
        &file,
        "name = 'jittery'\n[uplink]\ndelay_ms = 2.0\njitter = { distribution = 'normal', jitter_ms = 0.5 }\n",
    )
    .unwrap();
    let out =
        cpml().args(["netem", "profiles", "5g-urllc-mmw-measured", "--packets", "20000"]).arg(&file).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let row = |name: &str, dir: &str| -> Vec<String> {
        let line =
            stdout.lines().find(|l| l.starts_with(name) && l.contains(dir)).unwrap_or_else(|| panic!("{stdout}"));
        line.split_whitespace().map(str::to_owned).collect()
    };
    let mean = |cell: &str| cell.split('±').next().unwrap().parse::<f64>().unwrap();
    let jittery = row("jittery", "uplink");
    let (drawn, delivered) = (mean(&jittery[2]), mean(&jittery[3]));
    assert!((drawn - 2.0).abs() < 0.02 && delivered > drawn + 0.01, "{stdout}");
    let measured = row("5g-urllc-mmw-measured", "uplink");
    let p50: f64 = measured[4].parse().unwrap();
    assert!((0.5..1.0).contains(&p50), "{stdout}");
    assert!(stdout.contains("DETERMINISTIC6G"), "{stdout}");

    std::fs::write(&file, "name = 'bad'\n[uplink]\ndelay_histogram = { file = 'missing.csv' }\n").unwrap();
    let out = cpml().args(["netem", "profiles"]).arg(&file).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("uplink.delay_histogram.file") && stderr.contains("missing.csv"),
        "{stderr}"
    );
    let out = cpml().args(["netem", "profiles", "ideal", "--rate-hz", "0"]).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--rate-hz"));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `cpml layout`: a generated layout's TOML reads back as a layout file, byte for byte, and a
/// bad name or seed is refused naming it.
#[test]
fn layout_prints_generated_layouts_that_load_as_files() {
    let dir = std::env::temp_dir().join(format!("cpml-layout-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = cpml().args(["layout", "generated:7"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("name = \"generated:7\"") && text.contains("[[workstation]]"), "{text}");
    let file = dir.join("hall.toml");
    std::fs::write(&file, &text).unwrap();
    let again = cpml().arg("layout").arg(&file).output().unwrap();
    assert!(again.status.success(), "{}", String::from_utf8_lossy(&again.stderr));
    assert_eq!(String::from_utf8(again.stdout).unwrap(), text);
    for (bad, named) in [("generated:-1", "seed"), ("no-such-hall", "no-such-hall")] {
        let out = cpml().args(["layout", bad]).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && stderr.contains(named), "{bad}: {stderr}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
