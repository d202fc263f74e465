//! The active-set backend on the QPs the satellites really solve: every QP of the first
//! steps is solved by Clarabel (which drives the iteration) and, in the shadow, by the
//! active-set backend; the latter's solutions must satisfy the KKT conditions and reach
//! Clarabel's objective.

use dyncoop_agent::active_set::ActiveSetQp;
use dyncoop_agent::kinds::satellites;
use dyncoop_agent::qp::{kkt_errors, ClarabelQp, QpBackend, QpData, QpSolution, QpWork};
use dyncoop_agent::team::Team;
use dyncoop_protocol::Scenario;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

#[derive(Default, Debug, Clone)]
struct Stats {
    solves: usize,
    failed: usize,
    worst_eq: f64,
    worst_bound: f64,
    worst_stat: f64,
    worst_obj: f64,
    max_obj_excess: f64,
    changes: u64,
    t_fast: f64,
    counters: QpWork,
    t_fast_setup: f64,
    t_ref: f64,
}

struct Shadow {
    reference: ClarabelQp,
    fast: ActiveSetQp,
    data: QpData,
    stats: Arc<Mutex<Stats>>,
}

impl QpBackend for Shadow {
    fn setup(&mut self, data: &QpData) -> Result<(), dyncoop_agent::qp::QpSetupError> {
        self.data = data.clone();
        let t = Instant::now();
        self.fast.setup(data)?;
        self.stats.lock().unwrap().t_fast_setup += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let r = self.reference.setup(data);
        self.stats.lock().unwrap().t_ref += t.elapsed().as_secs_f64();
        r
    }
    fn update_q(&mut self, q: &[f64]) {
        self.data.q.copy_from_slice(q);
        self.fast.update_q(q);
        self.reference.update_q(q);
    }
    fn solve(&mut self) -> QpSolution {
        let t = Instant::now();
        let r = self.reference.solve();
        let t_ref = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let f = self.fast.solve();
        let t_fast = t.elapsed().as_secs_f64();
        let ef = kkt_errors(&self.data, &f.x, &f.y_eq, 1e-12);
        let er = kkt_errors(&self.data, &r.x, &r.y_eq, 1e-6);
        let mut s = self.stats.lock().unwrap();
        s.solves += 1;
        s.counters = self.fast.work();
        s.t_fast += t_fast;
        s.t_ref += t_ref;
        s.changes += f.iterations as u64;
        if !f.status.usable() {
            s.failed += 1;
        } else {
            s.worst_eq = s.worst_eq.max(ef.equality);
            s.worst_bound = s.worst_bound.max(ef.bound_rel);
            s.worst_stat = s.worst_stat.max(ef.stationarity_rel);
            // Clarabel's point violates the equalities by ~1e-10 and so can undercut the true
            // optimum; the Lagrangian with the exact multipliers removes that (weak duality:
            // f(x) + y*ᵀ(Ax − b) ≥ f* for every x within the bounds). Both points are
            // priced by it: the multipliers reach 1e5 at step 0, where the active-set
            // point's round-off residual (1e-14) alone moves its bare objective by 1e-9.
            let priced = |x: &[f64], objective: f64| {
                let mut l = objective;
                for k in 0..self.data.a_eq.v.len() {
                    let (i, j, v) = (
                        self.data.a_eq.i[k],
                        self.data.a_eq.j[k],
                        self.data.a_eq.v[k],
                    );
                    l += f.y_eq[i] * v * x[j];
                }
                for i in 0..self.data.b_eq.len() {
                    l -= f.y_eq[i] * self.data.b_eq[i];
                }
                l
            };
            let d = priced(&f.x, ef.objective) - priced(&r.x, er.objective);
            s.worst_obj = s.worst_obj.max(d.abs());
            s.max_obj_excess = s.max_obj_excess.max(d);
        }
        r
    }
}

fn tight_clarabel() -> ClarabelQp {
    ClarabelQp::new(
        clarabel::solver::DefaultSettingsBuilder::default()
            .verbose(false)
            .presolve_enable(false)
            .input_sparse_dropzeros(false)
            .tol_gap_abs(1e-12)
            .tol_gap_rel(1e-12)
            .tol_feas(1e-12)
            .static_regularization_constant(1e-10)
            .max_iter(400)
            .build()
            .unwrap(),
    )
}

/// Step 0 of `satellites_short.toml` (1000 QPs: 5 agents, L = 5, K = 40), every QP solved
/// by both backends. Tolerances are the issue's: equality residual ≤ 1e-9, bound violation
/// ≤ 1e-12 of the width, stationarity ≤ 1e-9 relative, objective within 1e-9 of Clarabel's
/// (tight tolerance) once Clarabel's ~1e-10 equality residual is priced by the exact
/// multipliers. `SCEN=satellites.toml` runs the paper's horizon: there Clarabel's priced
/// objective is up to 1.9e-7 *above* the active-set one (a KKT point of residuals 1e-14
/// and 3e-11; by weak duality no point within the bounds prices lower than the optimum),
/// so for other scenarios only the excess over Clarabel's is bounded.
/// The scenario of both tests unless `SCEN` names another.
const DEFAULT_SCEN: &str = "satellites_short.toml";

#[test]
fn active_set_matches_clarabel_on_satellite_qps_works() {
    let name = std::env::var("SCEN").unwrap_or(DEFAULT_SCEN.into());
    let path = format!("{}/../scenarios/{name}", env!("CARGO_MANIFEST_DIR"));
    let s = Scenario::load(std::path::Path::new(&path)).unwrap();
    let setup = satellites::setup(&s);
    let stats = Arc::new(Mutex::new(Stats::default()));
    let solvers = setup
        .solvers(&s, 0)
        .into_iter()
        .map(|v| {
            v.with_backend(Box::new(Shadow {
                reference: tight_clarabel(),
                fast: ActiveSetQp::new(),
                data: QpData::default(),
                stats: stats.clone(),
            }))
        })
        .collect();
    let mut team = Team::new(solvers, Duration::from_secs(600));
    let x0 = setup.initial_states(&s);
    team.step(0, &x0).unwrap();
    let st = stats.lock().unwrap().clone();
    println!("{st:?}");
    assert_eq!(st.solves, 1000);
    assert_eq!(st.failed, 0, "{st:?}");
    assert!(st.worst_eq <= 1e-9, "{st:?}");
    assert!(st.worst_bound <= 1e-12, "{st:?}");
    assert!(st.worst_stat <= 1e-9, "{st:?}");
    assert!(st.max_obj_excess <= 1e-9, "{st:?}");
    if name == DEFAULT_SCEN {
        assert!(st.worst_obj <= 1e-9, "{st:?}");
    }
}

/// Records the QPs of real steps (active-set backend driving) and replays each agent's
/// sequence single-threaded: per-setup and per-solve times and active-set changes.
/// `SCEN=<file> STEPS=<k>`; prints figures.
#[test]
#[ignore = "timing figures, not a check"]
fn replay_timing() {
    use dyncoop_agent::qp::{RecordedSetup, Recording};
    let name = std::env::var("SCEN").unwrap_or(DEFAULT_SCEN.into());
    let path = format!("{}/../scenarios/{name}", env!("CARGO_MANIFEST_DIR"));
    let s = Scenario::load(std::path::Path::new(&path)).unwrap();
    let setup = satellites::setup(&s);
    let logs: Vec<Arc<Mutex<Vec<RecordedSetup>>>> =
        (0..s.agents.len()).map(|_| Arc::default()).collect();
    let solvers = setup
        .solvers(&s, 0)
        .into_iter()
        .zip(&logs)
        .map(|(v, l)| {
            v.with_backend(Box::new(Recording::new(
                Box::new(ActiveSetQp::new()),
                l.clone(),
            )))
        })
        .collect();
    let mut team = Team::new(solvers, Duration::from_secs(600));
    let x0 = setup.initial_states(&s);
    let steps: u32 = std::env::var("STEPS")
        .map(|v| v.parse().unwrap())
        .unwrap_or(1);
    let t = Instant::now();
    for k in 0..steps {
        let r = team.step(k, &x0).unwrap();
        let fb: u32 = r.iter().map(|r| r.qp_fallbacks).sum();
        println!("step {k}: {:.3}s fallbacks {fb}", t.elapsed().as_secs_f64());
    }
    for (a, log) in logs.iter().enumerate() {
        let log = log.lock().unwrap();
        let mut fast = ActiveSetQp::new();
        let (mut ts, mut tq, mut nq, mut ch, mut nf) = (0.0, 0.0, 0usize, 0u64, 0usize);
        for rec in log.iter() {
            let t = Instant::now();
            fast.setup(&rec.data).unwrap();
            ts += t.elapsed().as_secs_f64();
            for q in &rec.solves {
                let t = Instant::now();
                fast.update_q(q);
                let sol = fast.solve();
                tq += t.elapsed().as_secs_f64();
                nq += 1;
                ch += sol.iterations as u64;
                nf += usize::from(!sol.status.usable());
            }
        }
        println!(
            "agent {}: {} setups {:.3} ms each, {} solves {:.1} us each, {} failed, {:.2} changes/solve, counters {:?}",
            a + 1,
            log.len(),
            ts / log.len() as f64 * 1e3,
            nq,
            tq / nq as f64 * 1e6,
            nf,
            ch as f64 / nq as f64,
            fast.work()
        );
    }
}
