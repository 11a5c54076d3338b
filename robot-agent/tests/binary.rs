//! The `robot-agent` binary: configuration layering and errors.

use std::process::Command;

fn agent() -> Command {
    Command::new(env!("CARGO_BIN_EXE_robot-agent"))
}

#[test]
fn flags_and_env_override_the_file() {
    let path = std::env::temp_dir().join(format!("agent-{}.toml", std::process::id()));
    std::fs::write(&path, "id = 2\nseed = 7\nscenario = 'vertical'\n[zenoh]\nconnect = ['tcp/127.0.0.1:7447']\n")
        .unwrap();
    let out = agent()
        .arg("--config")
        .arg(&path)
        .args(["--seed", "9", "--clock-offset-ms", "-250", "--print-config"])
        .env("CPML_LAYOUT", "layout3")
        .env("CPML_ZENOH_PASSWORD", "s3cret-never-printed")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let printed = String::from_utf8_lossy(&out.stdout);
    assert!(!printed.contains("s3cret") && printed.contains("password = \"<redacted>\""), "{printed}");
    for line in [
        "id = 2",
        "seed = 9",
        "scenario = \"vertical\"",
        "layout = \"layout3\"",
        "offset_ns = -250000000",
        "tcp/127.0.0.1:7447",
    ] {
        assert!(printed.contains(line), "missing {line:?} in\n{printed}");
    }
    std::fs::remove_file(&path).unwrap();
}

#[test]
fn invalid_settings_exit_2_naming_the_field() {
    let path = std::env::temp_dir().join(format!("agent-bad-{}.toml", std::process::id()));
    std::fs::write(&path, "[radar]\nframe_rate_hz = 0.0\n").unwrap();
    let out = agent().arg("--config").arg(&path).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("radar.frame_rate_hz"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    std::fs::write(&path, "robot_id = 1\n").unwrap();
    let out = agent().arg("--config").arg(&path).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("robot_id"));
    let out = agent().args(["--id", "1", "--connect", "localhost"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("connect = localhost"));
    std::fs::remove_file(&path).unwrap();
}
