//! The in-process closed loop on the short satellite scenario: files, bounds, cost.

use dyncoop_launcher::summary::Summary;
use dyncoop_launcher::{run_in_process, RunOptions};
use dyncoop_protocol::Scenario;
use std::path::Path;

mod common;
use common::RunDir;

fn scenario(name: &str) -> Scenario {
    Scenario::load(
        &Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../scenarios")
            .join(name),
    )
    .unwrap()
}

/// `trajectories.csv` of run folder `dir`, whose header must be `header`, as numbers.
fn rows(dir: &Path, header: &str) -> Vec<Vec<f64>> {
    let text = std::fs::read_to_string(dir.join("trajectories.csv")).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next().unwrap(), header);
    lines
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect()
}

const SATELLITE_COLUMNS: &str = "step,agent,r,theta,v_r,omega,F_r,F_theta";
const DOUBLE_INTEGRATOR_COLUMNS: &str = "step,agent,p_x,p_y,v_x,v_y,a_x,a_y";
const QUADROTOR_COLUMNS: &str =
    "step,agent,z_1,z_2,z_3,theta,phi,v_1,v_2,v_3,omega_theta,omega_phi,u_theta,u_phi,u_thrust";

/// Run `s` in-process, quietly, for `steps` (all without), into a fresh folder named
/// after `tag`.
fn run(s: &Scenario, steps: Option<u32>, tag: &str) -> (Summary, RunDir) {
    let dir = RunDir::new(&format!("test-{tag}"));
    let (summary, _) = run_in_process(
        s,
        &RunOptions {
            steps,
            out: Some(dir.to_path_buf()),
            progress: false,
            record: false,
            ..Default::default()
        },
    )
    .unwrap();
    (summary, dir)
}

/// Checks shared by the short and the full run: a row per agent per step, thrust within
/// ±0.237 N (to 1e-9 N: the QP's bound tolerance in internal units is ~1e-16 MN), and the
/// cooperation cost falling over the run.
fn check_run(s: &Scenario, steps: u32) {
    let (summary, dir) = run(s, Some(steps), &s.name);
    assert_eq!(summary.steps_done, steps);
    let rows = rows(&dir, SATELLITE_COLUMNS);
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

/// The narrow path's short variant: a row per agent per step, inputs and speeds within
/// their bounds, the agents never closer than the collision distance (to 1e-6 m: what the
/// SQP leaves on the nonlinear row after L = 30 iterations is ~1e-8 m), and its figures.
#[test]
fn narrow_path_short_in_process_works() {
    let s = scenario("narrow_path_short.toml");
    let (summary, dir) = run(&s, None, &s.name);
    assert_eq!(summary.steps_done, s.steps);
    assert_eq!(summary.qp_fallbacks, 0);
    let rows = rows(&dir, DOUBLE_INTEGRATOR_COLUMNS);
    assert_eq!(rows.len(), 2 * s.steps as usize);
    let mut min_dist = f64::INFINITY;
    for pair in rows.chunks(2) {
        assert_eq!(pair[0][0], pair[1][0], "rows of one step are adjacent");
        min_dist = min_dist.min((pair[0][2] - pair[1][2]).hypot(pair[0][3] - pair[1][3]));
        for r in pair {
            assert!(
                r[6].abs() <= 0.25 && r[7].abs() <= 0.25,
                "input out of bounds: {r:?}"
            );
            assert!(
                r[4].abs() <= 1.0 + 1e-9 && r[5].abs() <= 1.0 + 1e-9,
                "speed: {r:?}"
            );
        }
    }
    assert!(min_dist >= 0.5 - 1e-6, "agents {min_dist} m apart");
    assert!(
        min_dist < 0.51,
        "the agents must meet in this test: {min_dist}"
    );
    for name in ["paths.svg", "distance.svg", "cost.svg"] {
        assert!(dir.join(name).exists(), "{name} missing");
    }
    let paths = std::fs::read_to_string(dir.join("paths.svg")).unwrap();
    for label in ["agent 1", "agent 2", "wall"] {
        assert!(paths.contains(label), "paths.svg has no {label}");
    }
}

/// The paper's narrow path to just past the agents' meeting: they step aside to opposite
/// sides of the axis instead of staying on it (where the symmetric problem would keep an
/// exact solver, and they could never pass; `docs/scenario.md`, symmetry). In the full run
/// they are 0.30 m apart in y from step 27 on until they pass at step 116.
#[test]
fn narrow_path_agents_step_aside_when_they_meet_works() {
    let s = scenario("narrow_path.toml");
    let (summary, dir) = run(&s, Some(30), "narrow_path_meet");
    assert_eq!(summary.steps_done, 30);
    let rows = rows(&dir, DOUBLE_INTEGRATOR_COLUMNS);
    let last = &rows[rows.len() - 2..];
    assert_eq!((last[0][0], last[0][1], last[1][1]), (29.0, 1.0, 2.0));
    // Agent 1 (started 1 µm above the axis) above, agent 2 below, both well off it.
    assert!(
        last[0][3] > 0.1 && last[1][3] < -0.1,
        "the agents did not step aside: y = {} and {}",
        last[0][3],
        last[1][3]
    );
    for pair in rows.chunks(2) {
        let d = (pair[0][2] - pair[1][2]).hypot(pair[0][3] - pair[1][3]);
        assert!(d >= 0.5 - 1e-6, "agents {d} m apart at step {}", pair[0][0]);
    }
}

/// The quadrotors' short variant, with its task switch: closed-loop positions 0.4 m apart
/// (the collision rows hold on the predictions, so on the plant, which is the same model),
/// inputs within bounds, the switch recorded, and every figure drawn.
#[test]
fn quadrotors_short_in_process_works() {
    let s = scenario("quadrotors_short.toml");
    let (summary, dir) = run(&s, None, &s.name);
    assert_eq!(summary.steps_done, s.steps);
    assert_eq!(summary.qp_fallbacks, 0);
    assert_eq!(summary.events.len(), 1);
    assert_eq!(summary.events[0].kind, "switch_task");
    assert_eq!((summary.events[0].step, summary.events[0].epoch), (4, 1));
    let rows = rows(&dir, QUADROTOR_COLUMNS);
    assert_eq!(rows.len(), 4 * s.steps as usize);
    let mut min_dist = f64::INFINITY;
    for step in rows.chunks(4) {
        for r in step {
            for (k, u) in r[12..15].iter().enumerate() {
                let (lo, hi) = (s.constraints.input_min[k], s.constraints.input_max[k]);
                assert!(*u >= lo && *u <= hi, "input out of bounds: {r:?}");
            }
        }
        for i in 0..4 {
            for j in i + 1..4 {
                let d: f64 = (2..5).map(|c| (step[i][c] - step[j][c]).powi(2)).sum();
                min_dist = min_dist.min(d.sqrt());
            }
        }
    }
    assert!(min_dist >= 0.4, "quadrotors {min_dist} m apart");
    let params: Vec<usize> = summary
        .per_step
        .iter()
        .map(|r| r.task_parameters.len())
        .collect();
    assert_eq!(
        params,
        [4, 4, 4, 4, 0, 0, 0, 0],
        "circle parameters in phase 1"
    );
    for name in [
        "position_1.svg",
        "position_2.svg",
        "position_3.svg",
        "paths.svg",
        "radius.svg",
        "agreement.svg",
        "distance.svg",
        "cost.svg",
    ] {
        assert!(dir.join(name).exists(), "{name} missing");
    }
}

/// Restructuring must not change a number: the first five in-process steps of the short
/// scenarios are byte-identical to the recorded trajectories in `launcher/tests/golden/`
/// (last regenerated when the active-set method's steps between working-set changes were
/// no longer refined, each solved from one back-substitution per multiplier estimate
/// kept up to date through the changes, and a same-set solve took a round-off floor up
/// to 1e-12: the same optima to round-off, reached by other operations. That moved the
/// middle satellite's thrust, where its cost is flat, by up to 1.2e-3 N of its ±0.237 N
/// and its radius by 1.5 mm; the narrow path by ≤ 1.1e-12, the quadrotors by ≤ 6e-15.
/// Before that, when the linearization took each curved argument's Jacobian column
/// from its hyper-dual pass instead of a dual pass of its own: the same derivative,
/// rounded differently in divisions, 1e-16 relative; the residuals are unchanged. That
/// moved the middle satellites' thrust by up to 1.3e-4 N of its ±0.237 N, where their
/// cost is flat; the quadrotors and the narrow path are unchanged. Before that, when
/// the convexifier's `λ_min` search moved from bisection to inertia-certified inverse
/// iteration, the middle satellite's thrust moved by up to 9.3e-4 N.) A change meant to
/// alter the numbers regenerates them with
/// `launcher run scenarios/<name>.toml --in-process --steps 5` and says why.
#[test]
fn short_scenarios_match_their_golden_trajectories_works() {
    for name in ["satellites_short", "narrow_path_short", "quadrotors_short"] {
        let s = scenario(&format!("{name}.toml"));
        let (_, dir) = run(&s, Some(5), &format!("golden-{name}"));
        let got = std::fs::read(dir.join("trajectories.csv")).unwrap();
        let want = std::fs::read(
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("tests/golden")
                .join(format!("{name}_5_steps.csv")),
        )
        .unwrap();
        assert!(
            got == want,
            "{name}: trajectories differ from the golden file"
        );
    }
}
