//! The narrow path's local problems: distributed ≡ centralized with the coupling
//! constraints active, and the rows' multipliers in the Lagrangian.

use dyncoop_agent::convexify::Convexifier;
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
    let nlps: Vec<_> = solvers.iter().zip(&x0).map(|(sv, x)| sv.nlp(x)).collect();
    let cands = synced_candidates(&solvers, &x0);
    let mut oracle: Vec<OracleAgent<'_, DoubleIntegrator, 4, 2>> = solvers
        .iter()
        .enumerate()
        .map(|(i, sv)| OracleAgent {
            id: sv.id(),
            nlp: &nlps[i],
            layout: sv.layout(),
            w: cands[i].clone(),
            lambda: vec![0.0; nlps[i].m_eq()],
            nu: vec![0.0; nlps[i].m_in()],
            convexifier: Convexifier::default(),
        })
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
