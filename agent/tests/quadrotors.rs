//! The quadrotors' local problems: distributed ≡ centralized with the circle's radius and
//! centre as shared blocks on the leader's star and the terminal set and cost; and the
//! task switch's rebuilt problems.

use dyncoop_agent::active_set::ActiveSetWithFallback;
use dyncoop_agent::kinds::{quadrotors, synced_candidates};
use dyncoop_agent::oracle::{centralized_sqp_with, OracleAgent};
use dyncoop_agent::problem::BlockKind;
use dyncoop_agent::qp::InequalityRows;
use dyncoop_agent::team::Team;
use dyncoop_dynamics::Quadrotor;
use dyncoop_protocol::Scenario;
use nalgebra::SVector;
use std::time::Duration;

fn short() -> Scenario {
    Scenario::load(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../scenarios/quadrotors_short.toml"
    )))
    .unwrap()
}

/// One outer iteration from the standard warm start, where the agents' circle centres
/// start 3 m apart (each at its own position): only the consensus on the shared radius
/// and centre blocks makes the two agree.
///
/// ADMM's proximal iterations converge slowly along the problem's flat directions (at the
/// paper's weights, T = 50 and ρ = 25 the iterates still differ by 2e-1 after K = 800), and
/// the equivalence is a property of the scheme, not of the weights: this variant has
/// T = N = 10, unit weights, ρ = 0.1 and K = 2000. The centralized QPs go to the exact
/// active-set solver: Clarabel's reference thrust is accurate to 9e-4 on them (and it
/// reports a numerical error at the paper's weights). Measured: 4e-14 relative to the
/// largest entry (a hover thrust of 10.8); bound 1e-6.
#[test]
fn admm_matches_centralized_with_shared_parameters_works() {
    let mut s = short();
    s.mpc.sqp_iterations = 1;
    s.mpc.admm_iterations = 2000;
    s.mpc.admm_penalty = 0.1;
    s.mpc.period = 10;
    s.cost.state_weights = vec![1.0; 10];
    s.cost.input_weights = vec![1.0; 3];
    let setup = quadrotors::setup(&s);
    let x0 = setup.initial_states(&s);
    let solvers = setup.solvers(&s, 1);
    let nlps: Vec<_> = solvers
        .iter()
        .zip(&x0)
        .map(|(sv, x)| sv.nlp(0, x))
        .collect();
    let cands = synced_candidates(&solvers, &x0);
    let centres: Vec<f64> = cands
        .iter()
        .zip(&solvers)
        .map(|(c, sv)| c[sv.layout().own_range(BlockKind::Params)][1])
        .collect();
    assert_eq!(centres, vec![-1.5, -0.5, 0.5, 1.5], "centres start apart");
    let mut oracle: Vec<OracleAgent<'_, Quadrotor, 10, 3>> = solvers
        .iter()
        .enumerate()
        .map(|(i, sv)| OracleAgent::start(sv.id(), &nlps[i], sv.layout(), cands[i].clone()))
        .collect();
    let mut exact = InequalityRows::new(ActiveSetWithFallback::new());
    let statuses = centralized_sqp_with(&mut oracle, 1, setup.spec.drop_curvature, &mut exact);
    assert!(statuses.iter().all(|s| s.usable()), "{statuses:?}");
    let mut team = Team::new(setup.solvers(&s, 1), Duration::from_secs(120));
    let reports = team.step(0, &x0).unwrap();
    assert_eq!(reports.iter().map(|r| r.qp_fallbacks).sum::<u32>(), 0);
    let (mut diff, mut size, mut moved) = (0.0f64, 0.0f64, 0.0f64);
    for (r, o) in reports.iter().zip(&oracle) {
        for (a, b) in r.w.iter().zip(&o.w) {
            diff = diff.max((a - b).abs());
            size = size.max(b.abs());
        }
        let p = o.layout.own_range(BlockKind::Params);
        moved = moved.max((o.w[p.start + 1] - centres[(o.id - 1) as usize]).abs());
    }
    eprintln!("rel err {:e}, centres moved up to {moved} m", diff / size);
    assert!(
        moved > 0.1,
        "the centres must move for the test to mean anything"
    );
    assert!(
        diff / size < 1e-6,
        "decentralized vs centralized {:e}",
        diff / size
    );
}

/// The task switch of the short scenario, in process: after it every agent's problem has
/// the second phase's horizon and period and no circle parameters, its first candidate
/// follows the model exactly along the part the terminal controller appended, every QP
/// is solved, and the quadrotors keep 0.4 m apart in closed loop.
#[test]
fn task_switch_rebuilds_the_problems_works() {
    let s = short();
    let setup = quadrotors::setup(&s);
    let mut team = Team::new(setup.solvers(&s, 1), Duration::from_secs(120));
    let mut x = setup.initial_states(&s);
    let switch = s
        .phase_switch_at(4)
        .map(|_| 4)
        .expect("the short file switches at 4");
    let mut min_dist = f64::INFINITY;
    for t in 0..s.steps {
        if let Some(phase) = s.phase_switch_at(t) {
            for solver in &mut team.solvers {
                assert!(setup.switch(solver, 1, phase));
            }
            let dyncoop_protocol::scenario::TaskSpec::Quadrotors(q) = &s.task else {
                unreachable!()
            };
            let (n_new, n_old) = (q.flocking.horizon as usize, s.mpc.horizon as usize);
            for sv in &team.solvers {
                let lay = sv.layout();
                assert_eq!((lay.horizon, lay.period, lay.params), (n_new, 1, 0));
                let c = sv.candidate(&x[0]);
                // x(k+1) = F(x(k), u(k)) on the extension (k ≥ N_old − 1).
                for k in n_old - 1..n_new {
                    let xk = SVector::<f64, 10>::from_column_slice(&c[lay.x(k)..lay.x(k) + 10]);
                    let uk = SVector::<f64, 3>::from_column_slice(&c[lay.u(k)..lay.u(k) + 3]);
                    let next = setup.model.step(&xk, &uk);
                    for a in 0..10 {
                        assert!((next[a] - c[lay.x(k + 1) + a]).abs() < 1e-12);
                    }
                }
            }
        }
        let reports = team.step(t, &x).unwrap();
        assert_eq!(
            reports.iter().map(|r| r.qp_fallbacks).sum::<u32>(),
            0,
            "step {t}"
        );
        for (xi, r) in x.iter_mut().zip(&reports) {
            *xi = setup.model.step(xi, &SVector::from_column_slice(&r.u0));
        }
        for i in 0..x.len() {
            for j in i + 1..x.len() {
                let d = (0..3)
                    .map(|c| (x[i][c] - x[j][c]).powi(2))
                    .sum::<f64>()
                    .sqrt();
                min_dist = min_dist.min(d);
            }
        }
        assert_eq!(
            reports[0].task_parameters.len(),
            if t < switch { 4 } else { 0 },
            "circle parameters in phase 1 only"
        );
    }
    assert!(min_dist >= 0.4, "quadrotors {min_dist} m apart");
}

/// The cached terminal design serves exactly the scenarios it was computed for: the
/// shipped files pass, and a scenario that changes what the design depends on (weights,
/// the integrator, an asymmetric bound) is refused with a message naming the cause.
#[test]
fn cached_terminal_design_is_checked_against_the_scenario_works() {
    let full = Scenario::load(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../scenarios/quadrotors.toml"
    )))
    .unwrap();
    for s in [&full, &short()] {
        assert_eq!(quadrotors::check(s), Ok(()), "{}", s.name);
    }
    let mut weights = short();
    weights.cost.state_weights[0] = 1.0;
    let mut rk4 = short();
    rk4.model = dyncoop_protocol::scenario::ModelSpec::Quadrotor {
        integrator: dyncoop_protocol::scenario::IntegratorKind::Rk4,
        substeps: 1,
    };
    let mut asymmetric = short();
    if let dyncoop_protocol::scenario::TaskSpec::Quadrotors(q) = &mut asymmetric.task {
        q.reference.state_min[3] = -1.0;
    }
    for (s, says) in [
        (weights, "other weights"),
        (rk4, "Euler"),
        (asymmetric, "task.reference.state_min"),
    ] {
        let e = quadrotors::check(&s).unwrap_err();
        assert!(e.contains(says), "{e}");
    }
}
