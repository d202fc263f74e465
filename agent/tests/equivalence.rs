//! Distributed ≡ centralized: with enough ADMM iterations, the decentralized SQP iterate
//! equals the centralized SQP of the same stacked problem (same warm start, same
//! convexification rule per agent, one QP per outer iteration).

use dyncoop_agent::kinds::{satellites, synced_candidates, Setup};
use dyncoop_agent::nlp::{CostPart, ObjectiveTerm, Quadratic, SumTerm};
use dyncoop_agent::oracle::{centralized_sqp, OracleAgent};
use dyncoop_agent::problem::{BlockKind, CooperationObjective, Layout};
use dyncoop_agent::team::Team;
use dyncoop_dynamics::Satellite;
use dyncoop_protocol::scenario::TaskSpec;
use dyncoop_protocol::Scenario;
use std::time::Duration;

/// The paper's scenario with `agents` satellites, horizon = period = `period` (sampling
/// time chosen so the reference orbit stays the paper's 5640 s orbit), `L`, `K`.
fn scenario(agents: usize, period: u32, l: u32, k: u32) -> Scenario {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../scenarios/satellites.toml"
    ))
    .unwrap();
    let mut s = Scenario::parse(&text, "satellites.toml").unwrap();
    s.agents.truncate(agents);
    s.edges.retain(|e| e.iter().all(|&a| a as usize <= agents));
    s.events.clear();
    s.sampling_time = 5640.0 / period as f64;
    s.mpc.horizon = period;
    s.mpc.period = period;
    s.mpc.sqp_iterations = l;
    s.mpc.admm_iterations = k;
    s.validate("test").unwrap();
    s
}

struct Outcome {
    /// max_i ‖w_admm,i − w_central,i‖∞ / max_i ‖w_central,i‖∞ over all variables.
    rel_err: f64,
    /// The same over the cooperation outputs (own and copies) only.
    rel_err_y: f64,
    /// Consensus residual after the first and the last inner iteration (max over agents).
    residual_first: f64,
    residual_last: f64,
    fallbacks: u32,
}

fn compare(s: &Scenario) -> Outcome {
    compare_with(s, satellites::setup(s))
}

fn compare_with(s: &Scenario, setup: Setup<Satellite, 4, 2>) -> Outcome {
    let x0 = setup.initial_states(s);

    // Centralized: the same candidates with copies synchronized to the owners' outputs.
    let solvers = setup.solvers(s, 1);
    let nlps: Vec<_> = solvers
        .iter()
        .zip(&x0)
        .map(|(sv, x)| sv.nlp(0, x))
        .collect();
    let cands = synced_candidates(&solvers, &x0);
    let mut oracle: Vec<OracleAgent<'_, Satellite, 4, 2>> = solvers
        .iter()
        .enumerate()
        .map(|(i, sv)| OracleAgent::start(sv.id(), &nlps[i], sv.layout(), cands[i].clone()))
        .collect();
    let statuses = centralized_sqp(&mut oracle, setup.settings.sqp_iterations, true);
    assert!(
        statuses.iter().all(|s| s.usable()),
        "centralized QPs: {statuses:?}"
    );

    let mut team = Team::new(setup.solvers(s, 1), Duration::from_secs(120));
    let reports = team.step(0, &x0).unwrap();
    // Per block: (max abs difference, max magnitude).
    let mut blocks = std::collections::BTreeMap::<&str, (f64, f64)>::new();
    for (r, o) in reports.iter().zip(&oracle) {
        let l = o.layout;
        for (i, (a, b)) in r.w.iter().zip(&o.w).enumerate() {
            let name = if i < l.x(1) {
                "u"
            } else if i < l.ut(0) {
                ["x.r", "x.theta", "x.v", "x.omega"][(i - l.x(1)) % 4]
            } else if i < l.yt() {
                "reference"
            } else {
                "y"
            };
            let e = blocks.entry(name).or_insert((0.0, 0.0));
            e.0 = e.0.max((a - b).abs());
            e.1 = e.1.max(b.abs());
        }
    }
    for (k, (d, m)) in &blocks {
        eprintln!("  {k:10} max |diff| {d:.3e}  max |w| {m:.3e}");
    }
    let (num, den) = blocks
        .values()
        .fold((0.0f64, 0.0f64), |(a, b), (d, m)| (a.max(*d), b.max(*m)));
    let (dy, my) = blocks["y"];
    Outcome {
        rel_err: num / den,
        rel_err_y: dy / my,
        residual_first: reports
            .iter()
            .map(|r| r.consensus_residual[0])
            .fold(0.0, f64::max),
        residual_last: reports
            .iter()
            .map(|r| *r.consensus_residual.last().unwrap())
            .fold(0.0, f64::max),
        fallbacks: reports.iter().map(|r| r.qp_fallbacks).sum(),
    }
}

/// The small problems' bounds: no fallback, the consensus residual down by three orders
/// of magnitude, every variable within 1e-6 of the centralized solve.
fn check_small(s: &Scenario, label: &str) {
    let o = compare(s);
    eprintln!(
        "{label}: rel err {:e}, residual {:e} -> {:e}, fallbacks {}",
        o.rel_err, o.residual_first, o.residual_last, o.fallbacks
    );
    assert_eq!(o.fallbacks, 0);
    assert!(
        o.residual_last < 1e-3 * o.residual_first,
        "{label}: consensus residual did not decrease enough"
    );
    assert!(
        o.rel_err < 1e-6,
        "{label}: decentralized vs centralized: {:e}",
        o.rel_err
    );
}

/// Three satellites, N = T = 10: the small test problem.
#[test]
fn admm_matches_centralized_small_problem_works() {
    check_small(&scenario(3, 10, 2, 300), "small");
}

/// A triangle with a pendant (edges 1–2, 1–3, 2–3, 3–4): agents 1 and 2 hear all holders
/// of each other's outputs (and exchange their copies of them), but not agent 4, which
/// holds 3's; so 3 owes its average to 1, 2 and 4 and sends it inside its proposals, and
/// every other block is averaged by each of its holders. The result matches the
/// centralized solve as the chain does.
#[test]
fn triangle_with_pendant_matches_centralized_works() {
    let mut s = scenario(4, 10, 2, 300);
    s.edges = vec![[1, 2], [1, 3], [2, 3], [3, 4]];
    s.validate("test").unwrap();
    check_small(&s, "triangle with pendant");
}

/// The paper's five satellites at t = 0 with the paper's sampling time and N = T = 47,
/// one outer iteration, K = 200: every variable within 1e-6 of the centralized solve
/// (relative to the largest entry, an angle of ~8 rad), the consensus residual down by
/// nine orders of magnitude.
#[test]
fn admm_matches_centralized_satellites_t0_works() {
    check(&scenario(5, 47, 1, 200), "satellites N=T=47");
}

/// The paper's full problem (N = 141, T = 47) at t = 0, two outer iterations, K = 200.
/// Observed: 3.9e-6 overall, 3e-7 on the outputs, residual 1e-12. ADMM has converged; the
/// remaining difference is the interior-point accuracy (1e-9 gap) carried through the
/// second linearization, so the bound is 1e-5 here.
#[test]
#[ignore = "long: five full-size agents, ~2000 QPs"]
fn admm_matches_centralized_satellites_full_t0_works() {
    let mut s = scenario(5, 47, 2, 200);
    s.mpc.horizon = 141;
    check_with(&s, "satellites N=141", 1e-5);
}

fn check(s: &Scenario, label: &str) {
    check_with(s, label, 1e-6)
}

fn check_with(s: &Scenario, label: &str, tol: f64) {
    let o = compare(s);
    eprintln!(
        "{label}: rel err {:e} (outputs {:e}), residual {:e} -> {:e}, fallbacks {}",
        o.rel_err, o.rel_err_y, o.residual_first, o.residual_last, o.fallbacks
    );
    assert_eq!(o.fallbacks, 0);
    assert!(
        o.residual_last < 1e-6 * o.residual_first,
        "consensus residual did not decrease enough"
    );
    assert!(
        o.rel_err < tol,
        "decentralized vs centralized: {:e}",
        o.rel_err
    );
}

/// The same two checks with the active-set backend inside ADMM (the oracle keeps Clarabel).
#[test]
fn admm_with_active_set_backend_matches_centralized_works() {
    use dyncoop_protocol::scenario::QpBackendKind;
    let mut small = scenario(3, 10, 2, 300);
    small.mpc.qp_backend = QpBackendKind::ActiveSet;
    let o = compare(&small);
    eprintln!("small, active set: rel err {:e}", o.rel_err);
    assert_eq!(o.fallbacks, 0);
    assert!(o.rel_err < 1e-6, "small, active set: {:e}", o.rel_err);
    let mut sat = scenario(5, 47, 1, 200);
    sat.mpc.qp_backend = QpBackendKind::ActiveSet;
    check(&sat, "satellites N=T=47, active set");
}

/// The constellation's task, except that satellites 1 and 2 also copy each other's
/// predicted states and satellite 1 prices its angle's distance to the copy of 2's at
/// every predicted step: neighbours holding different kinds of blocks, with a term on the
/// extra copy so that its consensus matters.
struct StatesBetweenOneAndTwo(satellites::Constellation);

impl CooperationObjective for StatesBetweenOneAndTwo {
    fn term(&self, me: u32, layout: &Layout, t: u32) -> Box<dyn ObjectiveTerm> {
        let mut terms = vec![self.0.term(me, layout, t)];
        if me == 1 {
            let mut q = Quadratic::new(CostPart::Cooperation, layout.n);
            for k in 1..=layout.horizon {
                let theirs = layout.copy_state(2, k).expect("1 copies 2's states") + 1;
                // (θ̂₂(k) − θ₁(k) − 45°)², small next to the constellation's weight.
                let coeffs = [(theirs, 1.0), (layout.x(k) + 1, -1.0)];
                q.add_squared_residual(&coeffs, std::f64::consts::FRAC_PI_4, 0.01);
            }
            terms.push(Box::new(q));
        }
        Box::new(SumTerm {
            part: CostPart::Cooperation,
            terms,
        })
    }
    fn copied_blocks(&self, me: u32, of: u32) -> Vec<BlockKind> {
        if me.min(of) == 1 && me.max(of) == 2 {
            vec![BlockKind::Output, BlockKind::States]
        } else {
            vec![BlockKind::Output]
        }
    }
}

/// Shared blocks that differ per neighbour: satellite 2 copies the states of 1 but not of
/// 3, so its own states have holders {1, 2} while its output has {1, 2, 3}, and 1 prices
/// its copy of 2's states. The result matches the centralized solve (which identifies
/// every copy with its owner) as the plain task does; averaging the states wrongly, or not
/// sending them back, moves the copy away from the owner's value and fails it.
#[test]
fn per_neighbour_blocks_match_centralized_works() {
    let s = scenario(3, 10, 2, 300);
    let mut setup = satellites::setup(&s);
    let TaskSpec::Constellation {
        spacing_deg,
        weight,
    } = s.task
    else {
        unreachable!()
    };
    setup.task = std::sync::Arc::new(StatesBetweenOneAndTwo(satellites::Constellation {
        spacing: spacing_deg.to_radians(),
        weight,
    }));
    let lay = setup.solvers(&s, 1)[1].layout().clone();
    assert_eq!(
        lay.copies[0].kinds,
        vec![BlockKind::Output, BlockKind::States]
    );
    assert_eq!(lay.copies[1].kinds, vec![BlockKind::Output]);
    let o = compare_with(&s, setup);
    eprintln!("per-neighbour blocks: rel err {:e}", o.rel_err);
    assert_eq!(o.fallbacks, 0);
    assert!(
        o.rel_err < 1e-6,
        "decentralized vs centralized: {:e}",
        o.rel_err
    );
}
