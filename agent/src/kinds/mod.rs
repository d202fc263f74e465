//! Scenario kinds. A kind is one module: how its scenario maps onto the model, the local
//! problem's specification and the cooperation task (objective and constraints). The
//! runtimes are generic over the model; [`with_kind`] is the one place that picks the kind
//! of a scenario, and every binary calls it once.

pub mod narrow_path;
pub mod quadrotors;
pub mod satellites;

use crate::problem::{CooperationObjective, MpcSpec};
use crate::solver::{AgentSolver, SolverSettings};
use dyncoop_dynamics::{Dynamics, Integrator, Sampled};
use dyncoop_protocol::scenario::{IntegratorKind, Scenario, TaskSpec};
use nalgebra::SVector;
use std::collections::BTreeSet;
use std::sync::Arc;

/// A model the runtimes can run: dynamics that can be shared between threads.
pub trait Model<const NX: usize, const NU: usize>:
    Dynamics<NX, NU> + Clone + Send + Sync + 'static
{
}
impl<M, const NX: usize, const NU: usize> Model<NX, NU> for M where
    M: Dynamics<NX, NU> + Clone + Send + Sync + 'static
{
}

/// What a scenario kind gives the solver, in the solver's internal units.
#[derive(Clone)]
pub struct Setup<M, const NX: usize, const NU: usize> {
    /// The kind's name (`satellites`, `narrow_path`).
    pub kind: &'static str,
    /// The agents' prediction model (internal units).
    pub model: Sampled<M, NX, NU>,
    /// Local problem specification (internal units).
    pub spec: MpcSpec<NX, NU>,
    /// The cooperation task.
    pub task: Arc<dyn CooperationObjective>,
    /// Iteration scheme.
    pub settings: SolverSettings,
    /// The task's later phases, entered by `switch_task` events in order (phase `k ≥ 1`
    /// is `phases[k − 1]`; phase 0 is the fields above).
    pub phases: Vec<Phase<NX, NU>>,
}

/// A phase of a task: what its local problems are.
#[derive(Clone)]
pub struct Phase<const NX: usize, const NU: usize> {
    /// Local problem specification (internal units).
    pub spec: MpcSpec<NX, NU>,
    /// The cooperation task.
    pub task: Arc<dyn CooperationObjective>,
    /// Iteration scheme.
    pub settings: SolverSettings,
}

/// Code to run with a scenario's kind, compiled once per kind.
pub trait WithKind {
    /// What the code returns.
    type Output;
    /// Run with the kind's setup.
    fn run<M: Model<NX, NU>, const NX: usize, const NU: usize>(
        self,
        setup: Setup<M, NX, NU>,
    ) -> Self::Output;
}

/// Run `w` with the setup of `s`'s kind (validated scenarios only).
pub fn with_kind<W: WithKind>(s: &Scenario, w: W) -> W::Output {
    match &s.task {
        TaskSpec::Constellation { .. } => w.run(satellites::setup(s)),
        TaskSpec::NarrowPath(_) => w.run(narrow_path::setup(s)),
        TaskSpec::Quadrotors(_) => w.run(quadrotors::setup(s)),
    }
}

/// What a valid scenario file cannot show by itself: whether its kind can run it (the
/// quadrotors' cached terminal design must match the scenario).
pub fn check(s: &Scenario) -> Result<(), String> {
    match &s.task {
        TaskSpec::Quadrotors(_) => quadrotors::check(s),
        _ => Ok(()),
    }
}

/// A vector of a validated scenario as the fixed-size array the solver takes.
fn array<const K: usize>(v: &[f64]) -> [f64; K] {
    std::array::from_fn(|i| v[i])
}

/// The local problem of a kind whose solver works in SI units (no scaling): the
/// scenario's horizon, period, weights and bounds, with the reference bounds `reference`
/// (states, inputs, outputs: lower and upper each) and the output components `outputs`.
/// The rest is the plain case, which a kind overrides where it differs: no gain per
/// period, a terminal equality, zero input at rest, no drop-curvature rule.
pub fn si_spec<const NX: usize, const NU: usize>(
    s: &Scenario,
    reference: [&[f64]; 6],
    outputs: Vec<usize>,
) -> MpcSpec<NX, NU> {
    let c = &s.constraints;
    let [xt_lb, xt_ub, ut_lb, ut_ub, yt_lb, yt_ub] = reference;
    MpcSpec {
        horizon: s.mpc.horizon as usize,
        period: s.mpc.period as usize,
        q: array(&s.cost.state_weights),
        r: array(&s.cost.input_weights),
        change_weight: s.cost.change_weight,
        x_lb: array(&c.state_min),
        x_ub: array(&c.state_max),
        u_lb: array(&c.input_min),
        u_ub: array(&c.input_max),
        xt_lb: array(xt_lb),
        xt_ub: array(xt_ub),
        ut_lb: array(ut_lb),
        ut_ub: array(ut_ub),
        yt_lb: yt_lb.to_vec(),
        yt_ub: yt_ub.to_vec(),
        period_offset: [0.0; NX],
        outputs,
        drop_curvature: false,
        terminal: crate::problem::TerminalKind::Equality,
        u_rest: [0.0; NU],
    }
}

/// Map the scenario's integrator onto the dynamics crate's.
pub fn integrator(k: IntegratorKind) -> Integrator {
    match k {
        IntegratorKind::Rk4 => Integrator::Rk4,
        IntegratorKind::Euler => Integrator::Euler,
    }
}

/// The iteration scheme of a scenario.
pub fn settings(s: &Scenario) -> SolverSettings {
    SolverSettings {
        sqp_iterations: s.mpc.sqp_iterations as usize,
        admm_iterations: s.mpc.admm_iterations as usize,
        rho: s.mpc.admm_penalty,
        backend: s.mpc.qp_backend,
    }
}

impl<M: Model<NX, NU>, const NX: usize, const NU: usize> Setup<M, NX, NU> {
    /// One solver per agent of the scenario (file order), in its initial topology.
    pub fn solvers(&self, s: &Scenario, run: u64) -> Vec<AgentSolver<M, NX, NU>> {
        let alive: BTreeSet<_> = s.agent_ids().into_iter().collect();
        let topo = s.topology(&alive);
        s.agents
            .iter()
            .map(|a| self.solver(a.id, run, &topo))
            .collect()
    }

    /// The solver of agent `id` in topology `topo`.
    pub fn solver(
        &self,
        id: dyncoop_protocol::AgentId,
        run: u64,
        topo: &[(dyncoop_protocol::AgentId, Vec<dyncoop_protocol::AgentId>)],
    ) -> AgentSolver<M, NX, NU> {
        AgentSolver::new(
            id,
            run,
            self.model.clone(),
            self.spec.clone(),
            self.task.clone(),
            self.settings,
            topo,
        )
    }

    /// Switch `solver` to phase `phase` (≥ 1) in epoch `epoch`; false if there is no such
    /// phase.
    pub fn switch(&self, solver: &mut AgentSolver<M, NX, NU>, epoch: u32, phase: u32) -> bool {
        let Some(p) = (phase as usize)
            .checked_sub(1)
            .and_then(|k| self.phases.get(k))
        else {
            return false;
        };
        solver.switch_task(epoch, phase, p.spec.clone(), p.task.clone(), p.settings);
        true
    }

    /// The agents' initial states in the solver's units (file order).
    pub fn initial_states(&self, s: &Scenario) -> Vec<SVector<f64, NX>> {
        s.agents
            .iter()
            .map(|a| {
                self.model
                    .scaling
                    .state_from_si(&SVector::from_column_slice(&a.x0))
            })
            .collect()
    }
}

/// Every agent's candidate for the coming step with its copies set to the owners'
/// candidate blocks — what the plan exchange produces (for the oracle, tests, benchmarks).
pub fn synced_candidates<M: Model<NX, NU>, const NX: usize, const NU: usize>(
    solvers: &[AgentSolver<M, NX, NU>],
    x0: &[SVector<f64, NX>],
) -> Vec<Vec<f64>> {
    let mut cands: Vec<Vec<f64>> = solvers
        .iter()
        .zip(x0)
        .map(|(v, x)| v.candidate(x))
        .collect();
    for i in 0..solvers.len() {
        let lay = solvers[i].layout().clone();
        for c in &lay.copies {
            let o = solvers
                .iter()
                .position(|v| v.id() == c.owner)
                .expect("neighbour in the team");
            let src: Vec<f64> = c
                .kinds
                .iter()
                .flat_map(|&k| cands[o][solvers[o].layout().own_range(k)].to_vec())
                .collect();
            cands[i][c.start..c.start + lay.copy_len(c)].copy_from_slice(&src);
        }
    }
    cands
}
