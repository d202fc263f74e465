//! The in-process closed loop on the short satellite scenario: files, bounds, cost.

use dyncoop_launcher::{run_in_process, RunOptions};
use dyncoop_protocol::Scenario;
use std::path::Path;

fn scenario(name: &str) -> Scenario {
    Scenario::load(
        &Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../scenarios")
            .join(name),
    )
    .unwrap()
}

fn rows(dir: &Path) -> Vec<Vec<f64>> {
    let text = std::fs::read_to_string(dir.join("trajectories.csv")).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next().unwrap(),
        "step,agent,r,theta,v_r,omega,F_r,F_theta"
    );
    lines
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect()
}

/// Checks shared by the short and the full run: a row per agent per step, thrust within
/// ±0.237 N (to 1e-9 N: the QP's bound tolerance in internal units is ~1e-16 MN), and the
/// cooperation cost falling over the run.
fn check_run(s: &Scenario, steps: u32) {
    let dir = tempdir(&s.name);
    let (summary, _) = run_in_process(
        s,
        &RunOptions {
            steps: Some(steps),
            out: Some(dir.clone()),
            progress: false,
        },
    )
    .unwrap();
    assert_eq!(summary.steps_done, steps);
    let rows = rows(&dir);
    assert_eq!(rows.len(), steps as usize * s.agents.len());
    for r in &rows {
        assert!(
            r[6].abs() <= 0.237 + 1e-9 && r[7].abs() <= 0.237 + 1e-9,
            "thrust out of bounds: {r:?}"
        );
    }
    let coop: Vec<f64> = summary
        .per_step
        .iter()
        .map(|r| r.cost.cooperation)
        .collect();
    assert!(
        coop.windows(2).all(|w| w[1] < w[0]),
        "cooperation cost must decrease: {coop:?}"
    );
    assert_eq!(summary.qp_fallbacks, 0);
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    assert_eq!(json["per_step"].as_array().unwrap().len(), steps as usize);
    assert!(dir.join("scenario.toml").exists());
    check_figures(&dir, s);
}

/// The figures are in the run folder, and `plot_run` redraws them from the CSV, the
/// summary and the resolved scenario alone, one series per agent.
fn check_figures(dir: &Path, s: &Scenario) {
    let only = dir.join("replot");
    std::fs::create_dir_all(&only).unwrap();
    for f in ["trajectories.csv", "summary.json", "scenario.toml"] {
        std::fs::copy(dir.join(f), only.join(f)).unwrap();
    }
    let files = dyncoop_launcher::plot::plot_run(&only, 3).unwrap();
    assert_eq!(files.len(), 3);
    for name in ["theta_rel.svg", "radius.svg", "cost.svg"] {
        assert!(
            dir.join(name).exists(),
            "{name} missing from the run folder"
        );
        assert!(only.join(name).exists());
    }
    let theta = std::fs::read_to_string(only.join("theta_rel.svg")).unwrap();
    let radius = std::fs::read_to_string(only.join("radius.svg")).unwrap();
    for a in s.agent_ids() {
        assert!(
            theta.contains(&format!("θ{a} − θ3")),
            "theta_rel.svg has no series for agent {a}"
        );
        assert!(
            radius.contains(&format!("agent {a}")),
            "radius.svg has no series for agent {a}"
        );
    }
}

fn tempdir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("dyncoop-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn short_run_in_process_works() {
    check_run(&scenario("satellites_short.toml"), 3);
}

/// The acceptance run: the paper's scenario, 20 steps (about 3 minutes).
#[test]
#[ignore = "long: the full N = 141 problem, ~10 s per step"]
fn satellites_20_steps_in_process_works() {
    check_run(&scenario("satellites.toml"), 20);
}
