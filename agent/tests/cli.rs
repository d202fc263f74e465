//! The agent binary as the launcher starts it.

use std::process::Command;

#[test]
fn agent_names_a_missing_scenario_works() {
    let log = std::env::temp_dir().join(format!("dyncoop-agent-cli-{}.log", std::process::id()));
    let o = Command::new(env!("CARGO_BIN_EXE_agent"))
        .args([
            "--scenario",
            "/nonexistent/scenario.toml",
            "--id",
            "1",
            "--run",
            "1",
            "--log",
            log.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("/nonexistent/scenario.toml"),
        "error should name the file: {err}"
    );
    let _ = std::fs::remove_file(&log);
}
