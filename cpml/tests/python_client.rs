//! The Python example (`examples/python/query_map.py`, official `eclipse-zenoh` from PyPI and
//! classes generated from the project's `.proto`) against a live demo: it receives occupancy
//! frames, and its decoded map answers agree with `cpml query --format json` field by field.
//!
//! The Python packages come from `CPML_PYTHON` (an interpreter that has them) or are installed
//! into a virtual environment under the target directory on first use (PyPI must be reachable);
//! a failed installation fails the test, it never skips.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

use serde_json::Value;

fn python() -> PathBuf {
    cpml_tests::python(env!("CARGO_TARGET_TMPDIR"))
}

fn example(py: &Path, endpoint: &str, args: &[&str]) -> std::process::Output {
    Command::new(py)
        .arg(cpml_tests::workspace_root().join("examples/python/query_map.py"))
        .args(["--connect", endpoint])
        .args(args)
        .output()
        .expect("run the Python example")
}

fn cli(endpoint: &str, args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_cpml"))
        .arg("query")
        .args(args)
        .args(["--connect", endpoint, "--no-multicast-scouting"])
        .output()
        .expect("run cpml query")
}

fn json_of(out: &std::process::Output, who: &str) -> Value {
    assert!(out.status.success(), "{who} failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{who} printed no JSON ({e})"))
}

/// Equal documents, floats within 1e-6; fields that depend on when the reply was made
/// (`*age_ns`) are left out.
fn assert_same(a: &Value, b: &Value, path: &str) {
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let keys = |o: &serde_json::Map<String, Value>| {
                o.keys().filter(|k| !k.ends_with("age_ns")).cloned().collect::<Vec<_>>()
            };
            assert_eq!(keys(x), keys(y), "{path}: fields differ");
            for k in keys(x) {
                assert_same(&x[&k], &y[&k], &format!("{path}.{k}"));
            }
        }
        (Value::Array(x), Value::Array(y)) => {
            assert_eq!(x.len(), y.len(), "{path}: lengths differ");
            for (i, (u, v)) in x.iter().zip(y).enumerate() {
                assert_same(u, v, &format!("{path}[{i}]"));
            }
        }
        (Value::Number(x), Value::Number(y)) if x.is_f64() || y.is_f64() => {
            let (u, v) = (x.as_f64().unwrap_or(f64::NAN), y.as_f64().unwrap_or(f64::NAN));
            assert!((u - v).abs() <= 1e-6 * u.abs().max(1.0), "{path}: {u} vs {v}");
        }
        _ => assert_eq!(a, b, "{path}"),
    }
}

#[test]
fn the_python_example_agrees_with_the_cli_on_a_live_map() {
    let py = python();
    let endpoint = cpml_tests::free_tcp_endpoint();
    let mut child = Command::new(env!("CARGO_BIN_EXE_cpml"))
        .args(["demo", "--seconds", "6", "--linger", "120", "--no-png", "--listen", &endpoint])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("start the demo");
    let stdout = child.stdout.take().expect("the demo's stdout");
    let _demo = cpml_tests::KillOnDrop(child); // however the test ends
    let (tx, lines) = mpsc::channel::<String>();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let wait_for = |prefix: &str| loop {
        match lines.recv_timeout(Duration::from_secs(90)) {
            Ok(line) if line.starts_with(prefix) => return,
            Ok(_) => {}
            Err(e) => panic!("the demo never printed {prefix:?}: {e}"),
        }
    };
    wait_for("cpml demo:");

    // while the robots run: occupancy frames over Zenoh, decoded with the generated classes
    let out = example(&py, &endpoint, &["--frames", "5", "--timeout", "20"]);
    assert!(out.status.success(), "subscribing failed: {}", String::from_utf8_lossy(&out.stderr));
    let frames: Vec<Value> =
        String::from_utf8_lossy(&out.stdout).lines().map(|l| serde_json::from_str(l).expect("a JSON line")).collect();
    assert_eq!(frames.len(), 5);
    for f in &frames {
        assert!(f["voxels"].as_u64().unwrap() > 0 && f["model"].as_str().unwrap().contains("shipped"), "{f}");
        assert!(f["sensor_to_here_ms"].as_f64().unwrap() > 0.0, "{f}");
    }

    // once they stop the map holds still: both clients must decode the same answers
    wait_for("agents done");
    let whole = json_of(&cli(&endpoint, &["--format", "json"]), "cpml query");
    assert!(whole["frames"].as_u64().unwrap() > 100, "{whole}");
    assert_same(&json_of(&example(&py, &endpoint, &[]), "query_map.py"), &whole, "whole map");
    let first = &whole["voxels"]["voxels"][0];
    let centre = |axis: &str| (first[axis].as_f64().unwrap() + 0.5) * 0.1;
    let point = format!("{},{},{}", centre("ix"), centre("iy"), centre("iz"));
    let cases: [&[&str]; 5] = [
        &["--box=-2,-2,0,2,2,1"], // `=`: Python's argparse takes "-2,…" for an option
        &["--min-p", "0.3", "--limit", "50", "--page", "1"],
        &[&format!("--point={point}")],
        &["--grid", "0.5"],
        &["--grid", "0.2", "--box=-3,-3,0,3,3,2"],
    ];
    for args in cases {
        let rust = json_of(&cli(&endpoint, &[&["--format", "json"], args].concat()), "cpml query");
        let python = json_of(&example(&py, &endpoint, args), "query_map.py");
        assert_same(&python, &rust, &args.join(" "));
    }
    let p = json_of(&cli(&endpoint, &["--format", "json", "--point", &point]), "cpml query");
    assert_eq!(p["point"]["known"], true, "{p}");

    // a malformed selector: both report the server's message
    let (rust, python) =
        (cli(&endpoint, &["--box", "0,0,0,1,one,1"]), example(&py, &endpoint, &["--box", "0,0,0,1,one,1"]));
    for (who, out) in [("cpml query", &rust), ("query_map.py", &python)] {
        assert!(!out.status.success(), "{who} accepted a bad box");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("'one' is not a number"), "{who}: {err}");
    }
}
