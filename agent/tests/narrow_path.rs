//! The narrow path's local problems: distributed ≡ centralized with the coupling
//! constraints active, and the rows' multipliers in the Lagrangian.

use dyncoop_agent::kinds::{narrow_path, synced_candidates};
use dyncoop_agent::oracle::{centralized_sqp, OracleAgent};
use dyncoop_agent::team::Team;
use dyncoop_dynamics::DoubleIntegrator;
use dyncoop_protocol::scenario::QpBackendKind;
use dyncoop_protocol::Scenario;
use std::time::Duration;

/// The paper's narrow path with the agents at rest 3 m apart in the pathway, slightly off
/// the axis: each wants to pass the other, so the collision constraint and the walls bind.
/// (Closing in at speed, the coasting warm start puts them side by side in the pathway,
/// where the linearized collision row asks for more width than the walls leave: the
/// joint linearized problem is infeasible, although each local one is not.)
fn scenario(l: u32, k: u32, rho: f64, backend: QpBackendKind) -> Scenario {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../scenarios/narrow_path.toml"
    ))
    .unwrap();
    let mut s = Scenario::parse(&text, "narrow_path.toml").unwrap();
    s.agents[0].x0 = vec![-1.5, 0.02, 0.0, 0.0];
    s.agents[1].x0 = vec![1.5, -0.02, 0.0, 0.0];
    s.mpc.sqp_iterations = l;
    s.mpc.admm_iterations = k;
    s.mpc.qp_backend = backend;
    s.mpc.admm_penalty = rho;
    s.validate("test").unwrap();
    s
}

/// Largest difference between the distributed and the centralized iterate, relative to
/// the largest entry; the number of active coupling rows (collision avoidance with the
/// neighbour's copied blocks) at the centralized solution; the QP fallbacks.
fn compare(s: &Scenario) -> (f64, usize, u32) {
    let setup = narrow_path::setup(s);
    let x0 = setup.initial_states(s);
    let solvers = setup.solvers(s, 1);
    let nlps: Vec<_> = solvers
        .iter()
        .zip(&x0)
        .map(|(sv, x)| sv.nlp(0, x))
        .collect();
    let cands = synced_candidates(&solvers, &x0);
    let mut oracle: Vec<OracleAgent<'_, DoubleIntegrator, 4, 2>> = solvers
        .iter()
        .enumerate()
        .map(|(i, sv)| OracleAgent::start(sv.id(), &nlps[i], sv.layout(), cands[i].clone()))
        .collect();
    let statuses = centralized_sqp(&mut oracle, setup.settings.sqp_iterations, false);
    assert!(statuses.iter().all(|s| s.usable()), "{statuses:?}");
    // Rows per agent: walls on x(1..N) (2N), walls on y_T (2T), then per neighbour the
    // reference collision (T) and the predicted collisions (N): coupling rows.
    let (nn, tt) = (s.mpc.horizon as usize, s.mpc.period as usize);
    let coupling = oracle
        .iter()
        .map(|o| {
            o.nu[2 * (nn + tt)..]
                .iter()
                .filter(|v| v.abs() > 1e-6)
                .count()
        })
        .sum();
    let mut team = Team::new(setup.solvers(s, 1), Duration::from_secs(120));
    let reports = team.step(0, &x0).unwrap();
    let (mut diff, mut size) = (0.0f64, 0.0f64);
    for (r, o) in reports.iter().zip(&oracle) {
        for (a, b) in r.w.iter().zip(&o.w) {
            diff = diff.max((a - b).abs());
            size = size.max(b.abs());
        }
    }
    let fallbacks = reports.iter().map(|r| r.qp_fallbacks).sum();

    (diff / size, coupling, fallbacks)
}

/// One outer iteration from the standard warm start, both backends. The collision rows
/// against the neighbour's copied prediction are active, so only the consensus on the
/// copied predicted states makes the two agree.
///
/// ADMM converges slowly at the paper's ρ = 200 (the objective's curvature is ~1, the
/// Pseudo-Huber cost's nearly none: at K = 3000 the iterates still differ by 6e-2), and the
/// equivalence is a property of the scheme, not of ρ: at ρ = 10 and K = 1500 they differ by
/// 2.6e-7 (Clarabel, whose 1e-9 gap limits it) and 7e-9 (active set), relative to the
/// largest entry (a position of ~20 m). Bound: 1e-6.
#[test]
fn admm_matches_centralized_with_coupling_constraints_works() {
    for backend in [QpBackendKind::Clarabel, QpBackendKind::ActiveSet] {
        let (rel, coupling, fallbacks) = compare(&scenario(1, 1500, 10.0, backend));
        eprintln!("{backend:?}: rel err {rel:e}, active coupling rows {coupling}");
        assert_eq!(fallbacks, 0);
        assert!(coupling >= 1, "no active coupling row: the test needs one");
        assert!(
            rel < 1e-6,
            "{backend:?}: decentralized vs centralized {rel:e}"
        );
    }
}

/// The wall function `(x/a)^e + (y − c)^e`, at least 1 outside the wall centred at `(0, c)`.
fn wall(p: &[f64], c: f64) -> f64 {
    (p[0] / 12.0).powi(8) + (p[1] - c).powi(8)
}

/// The short variant (the agents meet in the pathway and push each other sideways): every agent's
/// predicted positions x(1..N) stay out of both walls and at least the collision distance
/// from the other agent's own prediction. The rows hold on the linearizations; what the
/// SQP leaves on the nonlinear rows after its L = 30 iterations is below 1e-6 (wall
/// function, of order one) and 1e-6 m (distance), the bounds used.
#[test]
fn predictions_respect_walls_and_distance_works() {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../scenarios/narrow_path_short.toml"
    ))
    .unwrap();
    let s = Scenario::parse(&text, "narrow_path_short.toml").unwrap();
    let setup = narrow_path::setup(&s);
    let mut team = Team::new(setup.solvers(&s, 1), Duration::from_secs(120));
    let mut x: Vec<_> = setup.initial_states(&s);
    let (mut min_wall, mut min_dist) = (f64::INFINITY, f64::INFINITY);
    for t in 0..s.steps {
        let reports = team.step(t, &x).unwrap();
        let lay = team_layout_x(&setup, &s);
        let preds: Vec<Vec<[f64; 2]>> = reports
            .iter()
            .map(|r| {
                (1..=lay.0)
                    .map(|k| {
                        let i = lay.1 + (k - 1) * 4;
                        [r.w[i], r.w[i + 1]]
                    })
                    .collect()
            })
            .collect();
        for p in preds.iter().flatten() {
            min_wall = min_wall.min(wall(p, 1.2)).min(wall(p, -1.2));
        }
        for (a, b) in preds[0].iter().zip(&preds[1]) {
            min_dist = min_dist.min((a[0] - b[0]).hypot(a[1] - b[1]));
        }
        for (xi, r) in x.iter_mut().zip(&reports) {
            *xi = setup
                .model
                .step(xi, &nalgebra::SVector::from_column_slice(&r.u0));
        }
    }
    eprintln!("predictions: smallest wall function {min_wall}, smallest distance {min_dist}");
    assert!(
        min_wall >= 1.0 - 1e-6,
        "a prediction enters a wall: {min_wall}"
    );
    assert!(
        min_dist >= 0.5 - 1e-6,
        "predictions closer than 0.5 m: {min_dist}"
    );
    // The constraints bind: the agents really are in contact.
    assert!(
        min_dist < 0.51,
        "the test must reach the collision distance: {min_dist}"
    );
}

/// Horizon and first index of x(1) of an agent's layout.
fn team_layout_x(
    setup: &dyncoop_agent::kinds::Setup<DoubleIntegrator, 4, 2>,
    s: &Scenario,
) -> (usize, usize) {
    let sv = setup.solver(
        s.agents[0].id,
        1,
        &s.topology(&s.agent_ids().into_iter().collect()),
    );
    (sv.layout().horizon, sv.layout().x(1))
}
