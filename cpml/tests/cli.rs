//! The `cpml` binary as a user runs it.

use std::process::Command;

fn cpml() -> Command {
    Command::new(env!("CARGO_BIN_EXE_cpml"))
}

#[test]
fn demo_runs_and_writes_a_complete_summary() {
    let dir = std::env::temp_dir().join(format!("cpml-demo-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let json = dir.join("summary.json");
    let listen = cpml_tests::free_tcp_endpoint();
    let out = cpml().args(["demo", "--seconds", "2", "--listen", &listen, "--json"]).arg(&json).output().unwrap();
    assert!(out.status.success(), "demo failed: {}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("radar sent/recv"), "{stdout}");
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let robots = summary["robots"].as_array().unwrap();
    assert_eq!(robots.len(), 2);
    for r in robots {
        let sent = r["radar_sent"].as_u64().unwrap();
        assert!((55..=65).contains(&sent), "{r}");
        assert_eq!(r["radar_received"], r["radar_sent"], "{r}");
        assert_eq!(r["pose_received"], r["pose_sent"], "{r}");
        assert_eq!(r["seq_gaps"], 0);
        assert_eq!(r["decode_errors"], 0);
        assert!(r["compression_vs_raw_f32"].as_f64().unwrap() > 2.5, "{r}");
        assert!(r["agent_to_observer_latency_ms"]["p50"].as_f64().unwrap() > 0.0);
    }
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
    let out = cpml().args(["demo", "--seconds", "-1"]).output().unwrap();
    assert!(!out.status.success());
    let out = cpml().args(["demo", "--seconds", "1", "--listen", "bogus"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("listen = bogus"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
