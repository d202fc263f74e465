//! The plant binary as the launcher starts it. (Having an integration test also makes
//! `cargo test --workspace` build this binary, which the launcher's process tests spawn.)

use std::process::Command;

#[test]
fn plant_sim_names_a_missing_run_folder_works() {
    let o = Command::new(env!("CARGO_BIN_EXE_plant-sim"))
        .args([
            "--run-dir",
            "/nonexistent/dyncoop-run",
            "--run",
            "1",
            "--steps",
            "1",
        ])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("/nonexistent/dyncoop-run"),
        "error should name the folder: {err}"
    );
}
