//! One agent's decentralized SQP with inner ADMM (Stomberg et al., as in the authors' code).
//!
//! Per step: warm start, exchange plans (neighbours' copies start at the owners' candidate
//! blocks), then `L` outer iterations, each linearizing at `w^l`, convexifying the
//! Hessian and running `K` ADMM iterations of
//! `min ½dᵀ(H+ρI)d + (∇f + γ + ρ(w^l − z̄))ᵀd  s.t.  J d = −c,  lo − g ≤ ∇g d ≤ hi − g,
//! lb ≤ w^l + d ≤ ub` (`g` the inequality rows at `w^l`)
//! followed by averaging of shared variables over their holders (`AgentSolver::consensus_plan`)
//! and `γ += ρ(w − z̄)`.
//! Every variable takes part in the consensus (unshared ones have `z̄ = w`), so the ρ-term
//! is a proximal term on them, as in the authors' scheme.

use crate::active_set::ActiveSetWithFallback;
use crate::convexify::{Convexifier, ConvexifyInfo};
use crate::nlp::Nlp;
use crate::problem::{
    build_nlp, equality_count, inequality_rows, shift_output, shift_status, warm_start_initial,
    warm_start_shifted, warm_start_switched, BlockKind, CooperationObjective, Instance, Layout,
    MpcSpec,
};
use crate::qp::{ClarabelQp, InequalityRows, QpBackend, QpData};
use crate::transport::{Transport, TransportError};
use dyncoop_dynamics::{Dynamics, Sampled};
use dyncoop_protocol::scenario::QpBackendKind;
use dyncoop_protocol::{
    AgentId, Consensus, Header, Key, Kind, Message, Payload, Plan, Proposal, PROTOCOL_VERSION,
};
use nalgebra::SVector;
use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;
use std::time::Instant;

/// Iteration scheme.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolverSettings {
    /// Outer (SQP) iterations `L`.
    pub sqp_iterations: usize,
    /// Inner (ADMM) iterations `K`.
    pub admm_iterations: usize,
    /// ADMM penalty `ρ`.
    pub rho: f64,
    /// QP backend.
    pub backend: QpBackendKind,
}

/// What one step produced, for the plant and the run's records.
#[derive(Debug, Clone)]
pub struct StepReport {
    /// Input to apply now (internal units).
    pub u0: Vec<f64>,
    /// The local solution of the last QP (the authors' `MPC_sol`).
    pub w: Vec<f64>,
    /// Cost parts at `w`: tracking, cooperation, change.
    pub cost: [f64; 3],
    /// QPs that failed and fell back to the candidate.
    pub qp_fallbacks: u32,
    /// QPs the fast backend could not solve and Clarabel solved instead.
    pub qp_backend_fallbacks: u32,
    /// QP solves.
    pub qp_solves: u32,
    /// Backend iterations summed over the step's QPs.
    pub qp_iterations: u64,
    /// The backend's linear-algebra work in the step ([`crate::qp::QpBackend::work`]).
    pub qp_work: crate::qp::QpWork,
    /// Outer iterations in which the constraint curvature was dropped.
    pub dropped_curvature: u32,
    /// Largest `|w − z̄|` over shared variables after each inner iteration (`L·K` values).
    pub consensus_residual: Vec<f64>,
    /// Wall time of the agent's step, s.
    pub wall_time: f64,
    /// Part of it in QP setups and solves, s.
    pub qp_time: f64,
    /// Part of it in linearization and convexification, s.
    pub linearize_time: f64,
    /// Time spent waiting for neighbours' messages (transport plus their compute), s.
    pub wait_time: f64,
    /// The task's own decision variables at the solution.
    pub task_parameters: Vec<f64>,
}

/// What a step changes in an [`AgentSolver`] (see [`AgentSolver::snapshot`]).
#[derive(Debug, Clone)]
pub struct SolverState {
    prev: Option<Vec<f64>>,
    lambda: Vec<f64>,
    nu: Vec<f64>,
    gamma: Vec<f64>,
    y_pr: Option<Vec<f64>>,
    omit_change_once: bool,
    active_set: Option<Vec<i8>>,
    qp_tuning: Option<f64>,
    switched: bool,
}

impl StepReport {
    /// The figures an agent reports with its actuation.
    pub fn stats(&self) -> dyncoop_protocol::StepStats {
        dyncoop_protocol::StepStats {
            cost: self.cost,
            qp_solves: self.qp_solves,
            qp_fallbacks: self.qp_fallbacks,
            qp_backend_fallbacks: self.qp_backend_fallbacks,
            qp_iterations: self.qp_iterations,
            kkt_factorizations: self.qp_work.factorizations,
            kkt_solves: self.qp_work.solves,
            dropped_curvature: self.dropped_curvature,
            wall_time: self.wall_time,
            wait_time: self.wait_time,
            qp_time: self.qp_time,
            linearize_time: self.linearize_time,
            task_parameters: self.task_parameters.clone(),
            dropped: Default::default(),
        }
    }
}

/// The solver state one agent keeps across steps.
pub struct AgentSolver<M, const NX: usize, const NU: usize> {
    id: AgentId,
    run: u64,
    model: Sampled<M, NX, NU>,
    spec: MpcSpec<NX, NU>,
    coop: Arc<dyn CooperationObjective>,
    settings: SolverSettings,
    layout: Layout,
    epoch: u32,
    /// Every live agent's neighbours.
    topology: Vec<(AgentId, Vec<AgentId>)>,
    /// Holder sets of every owner's blocks, per kind, in the current topology (owner
    /// included).
    holders: Holders,
    /// `prev` is already the coming step's candidate (a task switch made it), not a
    /// solution to shift.
    switched: bool,
    /// The task's phase in force (0 until a switch).
    phase: u32,
    prev: Option<Vec<f64>>,
    /// Multipliers of the equality rows (the local QP's last).
    lambda: Vec<f64>,
    /// Multipliers of the inequality rows (the local QP's last).
    nu: Vec<f64>,
    gamma: Vec<f64>,
    y_pr: Option<Vec<f64>>,
    omit_change_once: bool,
    convexifier: Convexifier,
    qp: Box<dyn QpBackend>,
}

impl<M: Dynamics<NX, NU> + Clone + Send + Sync, const NX: usize, const NU: usize>
    AgentSolver<M, NX, NU>
{
    /// A solver for agent `id` with neighbours `neighbours` in a topology given by all
    /// agents' neighbour sets (`topology`, which must contain `id`).
    pub fn new(
        id: AgentId,
        run: u64,
        model: Sampled<M, NX, NU>,
        spec: MpcSpec<NX, NU>,
        coop: Arc<dyn CooperationObjective>,
        settings: SolverSettings,
        topology: &[(AgentId, Vec<AgentId>)],
    ) -> Self {
        let layout = layout_for(coop.as_ref(), id, &spec, topology);
        let holders = holders_of(coop.as_ref(), topology);
        let n = layout.n;
        let m_eq = equality_count(&spec);
        let m_in = inequality_rows(&spec, coop.as_ref(), id, &layout).len();
        Self {
            id,
            run,
            model,
            spec,
            coop,
            settings,
            layout,
            epoch: 0,
            topology: topology.to_vec(),
            holders,
            switched: false,
            phase: 0,
            prev: None,
            lambda: vec![0.0; m_eq],
            nu: vec![0.0; m_in],
            gamma: vec![0.0; n],
            y_pr: None,
            omit_change_once: false,
            convexifier: Convexifier::default(),
            qp: match settings.backend {
                QpBackendKind::ActiveSet => {
                    Box::new(InequalityRows::new(ActiveSetWithFallback::new()))
                }
                QpBackendKind::Clarabel => Box::new(InequalityRows::new(ClarabelQp::default())),
            },
        }
    }

    /// The state a step mutates, to roll back a step that a topology change interrupted.
    pub fn snapshot(&self) -> SolverState {
        SolverState {
            prev: self.prev.clone(),
            lambda: self.lambda.clone(),
            nu: self.nu.clone(),
            gamma: self.gamma.clone(),
            y_pr: self.y_pr.clone(),
            omit_change_once: self.omit_change_once,
            active_set: self.qp.active_set(),
            qp_tuning: self.qp.tuning(),
            switched: self.switched,
        }
    }

    /// Return to a [`snapshot`](Self::snapshot) taken in the same topology.
    pub fn restore(&mut self, s: SolverState) {
        self.prev = s.prev;
        self.lambda = s.lambda;
        self.nu = s.nu;
        self.gamma = s.gamma;
        self.y_pr = s.y_pr;
        self.omit_change_once = s.omit_change_once;
        self.qp.set_active_set(s.active_set.unwrap_or_default());
        if let Some(t) = s.qp_tuning {
            self.qp.set_tuning(t);
        }
        self.switched = s.switched;
    }

    /// An input in internal units as SI.
    pub fn input_to_si(&self, u: &[f64]) -> Vec<f64> {
        self.model
            .scaling
            .input_to_si(&SVector::<f64, NU>::from_column_slice(u))
            .as_slice()
            .to_vec()
    }

    /// Current topology epoch.
    pub fn epoch(&self) -> u32 {
        self.epoch
    }

    /// Replace the QP backend (e.g. to compare backends).
    pub fn with_backend(mut self, qp: Box<dyn QpBackend>) -> Self {
        self.qp = qp;
        self
    }

    /// Agent id.
    pub fn id(&self) -> AgentId {
        self.id
    }

    /// Current variable layout.
    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// Adopt a new topology from the next step on (a step boundary).
    ///
    /// Copies of departed neighbours are dropped, the cooperation objective is re-formed on
    /// the new neighbour set, the change penalty is omitted in the next step, and the ADMM
    /// multipliers of every shared variable whose holder set changed restart from zero: the
    /// old ones belong to a consensus constraint that no longer exists. (The authors' code
    /// keeps the penalty and reuses multipliers that then belong to other variables.)
    pub fn set_topology(&mut self, epoch: u32, topology: &[(AgentId, Vec<AgentId>)]) {
        let new_holders = holders_of(self.coop.as_ref(), topology);
        let layout = layout_for(self.coop.as_ref(), self.id, &self.spec, topology);
        // The agent's own variables keep their place; only the neighbour copies after
        // them are re-laid out.
        let own_end = self.layout.own_end();
        let mut gamma = vec![0.0; layout.n];
        let mut prev = self.prev.as_ref().map(|_| vec![0.0; layout.n]);
        gamma[..own_end].copy_from_slice(&self.gamma[..own_end]);
        if let (Some(p), Some(old)) = (prev.as_mut(), self.prev.as_ref()) {
            p[..own_end].copy_from_slice(&old[..own_end]);
        }
        let same = |owner: AgentId, k: BlockKind| {
            let kind_of = |h: &Holders| h.get(&owner).and_then(|m| m.get(&k)).cloned();
            kind_of(&self.holders) == kind_of(&new_holders)
        };
        // Own blocks whose holders changed, or that are no longer (or newly) shared, start
        // from zero multipliers.
        let mut kinds = own_kinds(&self.holders, self.id);
        kinds.extend(own_kinds(&new_holders, self.id));
        kinds.sort_unstable();
        kinds.dedup();
        for k in kinds {
            if !same(self.id, k) {
                gamma[layout.own_range(k)].iter_mut().for_each(|g| *g = 0.0);
            }
        }
        for c in &layout.copies {
            for &k in &c.kinds {
                let (Some(new), Some(old)) = (
                    layout.copy_range(c.owner, k),
                    self.layout.copy_range(c.owner, k),
                ) else {
                    continue;
                };
                if same(c.owner, k) {
                    gamma[new.clone()].copy_from_slice(&self.gamma[old.clone()]);
                }
                if let (Some(p), Some(o)) = (prev.as_mut(), self.prev.as_ref()) {
                    p[new].copy_from_slice(&o[old]);
                }
            }
        }
        // Coupling rows come and go with the neighbours: their multipliers start again.
        let old_len = self.layout.n + self.nu.len();
        self.nu =
            vec![0.0; inequality_rows(&self.spec, self.coop.as_ref(), self.id, &layout).len()];
        // The working set follows the same re-layout: the own variables keep their
        // statuses, copies and inequality rows (whose set changed) start free.
        if let Some(old) = self.qp.active_set().filter(|a| a.len() == old_len) {
            let mut st = vec![0; layout.n + self.nu.len()];
            st[..own_end].copy_from_slice(&old[..own_end]);
            self.qp.set_active_set(st);
        }
        self.layout = layout;
        self.gamma = gamma;
        self.prev = prev;
        self.holders = new_holders;
        self.topology = topology.to_vec();
        self.epoch = epoch;
        self.omit_change_once = true;
    }

    /// Switch to phase `phase` of the scenario's task from the next step on, in epoch
    /// `epoch`, keeping the topology. A switch to the phase in force (announced again after
    /// a topology change) only adopts the epoch.
    ///
    /// The variables change, so every multiplier and the working set start again (the
    /// authors drop them too). The next candidate is the old solution shifted and
    /// extended by the terminal controller ([`warm_start_switched`]). The change penalty
    /// stays: its target is the old shifted output, cut to the new period.
    pub fn switch_task(
        &mut self,
        epoch: u32,
        phase: u32,
        spec: MpcSpec<NX, NU>,
        coop: Arc<dyn CooperationObjective>,
        settings: SolverSettings,
    ) {
        if phase == self.phase {
            self.epoch = epoch;
            return;
        }
        self.phase = phase;
        let layout = layout_for(coop.as_ref(), self.id, &spec, &self.topology);
        // The task's own variables carry over if the new task has as many.
        let params = match &self.prev {
            Some(p) if layout.params == self.layout.params => {
                p[self.layout.own_range(BlockKind::Params)].to_vec()
            }
            _ => vec![0.0; layout.params],
        };
        let candidate = self.prev.as_ref().map(|prev| {
            warm_start_switched(
                &self.model,
                &self.spec,
                &self.layout,
                &spec,
                &layout,
                prev,
                &params,
            )
        });
        let y_len = layout.y_len();
        self.y_pr = self.y_pr.take().filter(|y| y.len() >= y_len).map(|mut y| {
            y.truncate(y_len);
            y
        });
        self.lambda = vec![0.0; equality_count(&spec)];
        self.nu = vec![0.0; inequality_rows(&spec, coop.as_ref(), self.id, &layout).len()];
        self.gamma = vec![0.0; layout.n];
        self.holders = holders_of(coop.as_ref(), &self.topology);
        self.switched = candidate.is_some();
        self.prev = candidate;
        self.qp.set_active_set(Vec::new());
        self.layout = layout;
        self.spec = spec;
        self.coop = coop;
        self.settings = settings;
        self.epoch = epoch;
    }

    fn header(&self, step: u32, outer: usize, inner: usize) -> Header {
        Header {
            version: PROTOCOL_VERSION,
            run: self.run,
            sender: self.id,
            epoch: self.epoch,
            step,
            outer: outer as u16,
            inner: inner as u16,
            sent_at_us: dyncoop_protocol::now_us(),
        }
    }

    fn key(&self, from: AgentId, kind: Kind, step: u32, outer: usize, inner: usize) -> Key {
        Key {
            sender: from,
            kind,
            epoch: self.epoch,
            step,
            outer: outer as u16,
            inner: inner as u16,
        }
    }

    /// The NLP this agent would solve at step `t` for measurement `x0`. Exposed for the
    /// centralized oracle.
    pub fn nlp(&self, t: u32, x0: &SVector<f64, NX>) -> Nlp<M, NX, NU> {
        let omit = self.omit_change_once || self.prev.is_none();
        let y_pr = if omit { None } else { self.y_pr.as_deref() };
        build_nlp(
            self.model.clone(),
            &self.spec,
            &self.layout,
            Instance {
                me: self.id,
                t,
                x0,
                y_pr,
            },
            self.coop.as_ref(),
        )
    }

    /// The candidate (warm start) for the coming step, before plans are exchanged.
    pub fn candidate(&self, x0: &SVector<f64, NX>) -> Vec<f64> {
        match &self.prev {
            Some(p) if self.switched => p.clone(),
            Some(p) => warm_start_shifted(&self.model, &self.spec, &self.layout, p),
            None => {
                let y0: Vec<f64> = self.spec.outputs.iter().map(|&o| x0[o]).collect();
                let params = self.coop.initial_parameters(self.id, &y0);
                warm_start_initial(&self.model, &self.spec, &self.layout, x0, &params)
            }
        }
    }

    /// Solve step `t` together with the neighbours reachable through `tr`.
    pub fn step(
        &mut self,
        t: u32,
        x0: &SVector<f64, NX>,
        tr: &mut dyn Transport,
    ) -> Result<StepReport, TransportError> {
        let started = Instant::now();
        let work = self.qp.work();
        let lay = self.layout.clone();
        let n = lay.n;
        let mut w = self.candidate(x0);
        let mut wait = 0.0;
        self.exchange_plans(t, &lay, &mut w, tr, &mut wait)?;
        self.shift_working_set(&lay);
        let nlp = self.nlp(t, x0);
        let candidate = w.clone();
        let mut w_local = w.clone();
        let mut report = StepReport {
            u0: Vec::new(),
            w: Vec::new(),
            cost: [0.0; 3],
            qp_fallbacks: 0,
            qp_backend_fallbacks: 0,
            qp_solves: 0,
            qp_iterations: 0,
            qp_work: Default::default(),
            dropped_curvature: 0,
            consensus_residual: Vec::with_capacity(
                self.settings.sqp_iterations * self.settings.admm_iterations,
            ),
            wall_time: 0.0,
            wait_time: 0.0,
            qp_time: 0.0,
            linearize_time: 0.0,
            task_parameters: Vec::new(),
        };
        let rho = self.settings.rho;
        let plan = self.consensus_plan(&lay);
        let mut q = vec![0.0; n];
        let mut y_guess = Vec::with_capacity(self.lambda.len() + self.nu.len());
        for l in 0..self.settings.sqp_iterations {
            let (data, info) = timed(&mut report.linearize_time, || {
                outer_qp(
                    &nlp,
                    &w,
                    &self.lambda,
                    &self.nu,
                    &mut self.convexifier,
                    rho,
                    self.spec.drop_curvature,
                )
            });
            report.dropped_curvature += info.dropped_curvature as u32;
            let grad = data.q.clone();
            let qp = &mut self.qp;
            y_guess.clear();
            y_guess.extend_from_slice(&self.lambda);
            y_guess.extend_from_slice(&self.nu);
            qp.set_multipliers(&y_guess);
            let ready = match timed(&mut report.qp_time, || qp.setup(&data)) {
                Ok(()) => true,
                Err(e) => {
                    tracing::warn!(agent = self.id, step = t, outer = l, error = %e, "QP setup failed; using the candidate");
                    false
                }
            };
            let mut zbar = w.clone();
            for k in 0..self.settings.admm_iterations {
                report.qp_solves += 1;
                let mut ok = false;
                if ready {
                    let (g, gamma, wv, zb) = (&grad[..n], &self.gamma[..n], &w[..n], &zbar[..n]);
                    for (i, qi) in q[..n].iter_mut().enumerate() {
                        *qi = g[i] + gamma[i] + rho * (wv[i] - zb[i]);
                    }
                    let qp = &mut self.qp;
                    let sol = timed(&mut report.qp_time, || {
                        qp.update_q(&q);
                        qp.solve()
                    });
                    report.qp_iterations += sol.iterations as u64;
                    report.qp_backend_fallbacks += sol.reference_fallback as u32;
                    if sol.status.usable() {
                        for ((wl, &wi), &xi) in
                            w_local[..n].iter_mut().zip(&w[..n]).zip(&sol.x[..n])
                        {
                            *wl = wi + xi;
                        }
                        self.lambda.copy_from_slice(&sol.y_eq);
                        self.nu.copy_from_slice(&sol.y_in);
                        ok = true;
                    } else {
                        tracing::warn!(agent = self.id, step = t, outer = l, inner = k, status = ?sol.status, "local QP failed; falling back to the shifted candidate");
                    }
                }
                if !ok {
                    report.qp_fallbacks += 1;
                    w_local.copy_from_slice(&candidate);
                }
                self.consensus(t, l, k, &plan, &w_local, &mut zbar, tr, &mut wait)?;
                let mut residual = 0.0f64;
                for range in &plan.shared {
                    for i in range.clone() {
                        let r = w_local[i] - zbar[i];
                        self.gamma[i] += rho * r;
                        residual = residual.max(r.abs());
                    }
                }
                report.consensus_residual.push(residual);
            }
            w.copy_from_slice(&zbar);
        }
        report.cost = nlp.cost_parts(&w_local);
        // The QP holds the bounds to round-off (1e-16 N seen); the actuator cannot exceed
        // them, so the applied input is clamped exactly.
        report.u0 = (0..NU)
            .map(|a| w_local[lay.u(0) + a].clamp(self.spec.u_lb[a], self.spec.u_ub[a]))
            .collect();
        let (yt, ylen) = (lay.yt(), lay.y_len());
        self.y_pr = Some(shift_output(&self.spec, &w_local[yt..yt + ylen]));
        self.prev = Some(w_local.clone());
        self.switched = false;
        self.omit_change_once = false;
        report.task_parameters = w_local[lay.own_range(BlockKind::Params)].to_vec();
        report.w = w_local;
        report.qp_work = self.qp.work() - work;
        report.wall_time = started.elapsed().as_secs_f64();
        report.wait_time = wait;
        Ok(report)
    }

    /// Plans: every neighbour's copy of my shared blocks starts at my candidate's.
    fn exchange_plans(
        &self,
        t: u32,
        lay: &Layout,
        w: &mut [f64],
        tr: &mut dyn Transport,
        wait: &mut f64,
    ) -> Result<(), TransportError> {
        let plan = Message {
            header: self.header(t, 0, 0),
            payload: Payload::Plan(Plan {
                cooperation_output: w[lay.own_range(BlockKind::Output)].to_vec(),
                predicted_states: w[lay.own_range(BlockKind::States)].to_vec(),
                parameters: w[lay.own_range(BlockKind::Params)].to_vec(),
            }),
        };
        for j in lay.neighbours() {
            tr.send(j, &plan)?;
        }
        for c in &lay.copies {
            let j = c.owner;
            let m = timed(wait, || tr.recv(self.key(j, Kind::Plan, t, 0, 0)))?;
            let Payload::Plan(p) = m.payload else {
                unreachable!("key matched a plan")
            };
            for &k in &c.kinds {
                let r = lay.copy_range(j, k).expect("a kind of this copy");
                let src = match k {
                    BlockKind::Output => &p.cooperation_output,
                    BlockKind::States => &p.predicted_states,
                    BlockKind::Params => &p.parameters,
                };
                check_len(j, "plan block", src.len(), r.len())?;
                w[r].copy_from_slice(src);
            }
        }
        Ok(())
    }

    /// The working set moves with the warm start: one stage earlier. It is always set
    /// (also to nothing), so the backend starts the step from this working set alone and
    /// a step solved again after a rollback takes the same path. Statuses past the
    /// variables (inequality rows' slacks) are kept as they are.
    fn shift_working_set(&mut self, lay: &Layout) {
        if self.prev.is_none() {
            return;
        }
        let n = lay.n;
        // Variables, then one status per inequality row (its slack). The rows' statuses
        // are kept as they are rather than shifted by a stage: the kind does not say which
        // stage a row belongs to, and a stale status only costs working-set changes.
        let st = self
            .qp
            .active_set()
            .filter(|a| a.len() == n + self.nu.len())
            .map(|st| {
                let mut s = shift_status(&self.spec, lay, &st[..n]);
                s.extend_from_slice(&st[n..]);
                s
            })
            .unwrap_or_default();
        self.qp.set_active_set(st);
    }

    /// Where every value of the consensus exchange comes from and goes to, for this
    /// step's layout and holders (they change only between steps).
    ///
    /// A shared block's average is formed by every holder that hears all the block's
    /// other holders directly (`local`), from their values sent in the first round; the
    /// owner always can. Only a holder that cannot (a holder of `j`'s block that is not a
    /// neighbour of all of `j`'s other holders) needs the owner's average in a second
    /// round. An agent that owes no second-round message to anyone (`terminal`, as the
    /// chain's ends) gets the first-round values and the averages from an owner in one
    /// message, sent when the owner has averaged. Every holder sums the same values in the
    /// same order (ascending holder id) as the owner, so the averages are the owner's, bit
    /// for bit.
    fn consensus_plan(&self, lay: &Layout) -> ConsensusPlan {
        let me = self.id;
        let neighbours = lay.neighbours();
        let nbs = |a: AgentId| -> BTreeSet<AgentId> {
            neighbours_of(a, &self.topology).into_iter().collect()
        };
        let holders = |o: AgentId, k: BlockKind| -> BTreeSet<AgentId> {
            self.holders
                .get(&o)
                .and_then(|m| m.get(&k))
                .cloned()
                .unwrap_or_else(|| [o].into())
        };
        // Whether `a` hears all other holders of (o, k).
        let local = |a: AgentId, o: AgentId, k: BlockKind| -> bool {
            let n = nbs(a);
            holders(o, k).iter().all(|&h| h == a || n.contains(&h))
        };
        let terminal = |a: AgentId| -> bool {
            own_kinds(&self.holders, a)
                .into_iter()
                .all(|k| holders(a, k).iter().all(|&h| h == a || local(h, a, k)))
        };
        // Blocks `a` holds: its own shared kinds, then what it copies of each neighbour.
        let held = |a: AgentId| -> Vec<(AgentId, BlockKind)> {
            let mut v: Vec<(AgentId, BlockKind)> = own_kinds(&self.holders, a)
                .into_iter()
                .map(|k| (a, k))
                .collect();
            for j in nbs(a) {
                v.extend(self.coop.copied_blocks(a, j).into_iter().map(|k| (j, k)));
            }
            v
        };
        // The first round from `a` to `b`: the blocks both hold that `b` averages itself,
        // in (owner, kind) order.
        let first_round = |a: AgentId, b: AgentId| -> Vec<(AgentId, BlockKind)> {
            let theirs = held(b);
            let mut v: Vec<(AgentId, BlockKind)> = held(a)
                .into_iter()
                .filter(|&(o, k)| theirs.contains(&(o, k)) && local(b, o, k))
                .collect();
            v.sort();
            v
        };
        // The kinds of `o`'s own blocks whose average holder `h` takes from `o` (it does not
        // hear all their holders), in `o`'s order.
        let owes = |o: AgentId, h: AgentId| -> Vec<BlockKind> {
            own_kinds(&self.holders, o)
                .into_iter()
                .filter(|&k| h != o && holders(o, k).contains(&h) && !local(h, o, k))
                .collect()
        };
        let range_of = |o: AgentId, k: BlockKind| -> std::ops::Range<usize> {
            if o == me {
                lay.own_range(k)
            } else {
                lay.copy_range(o, k)
                    .expect("a held block of a neighbour is one of its copies")
            }
        };
        let me_terminal = terminal(me);
        let mut out = Vec::with_capacity(neighbours.len());
        let mut inc = Vec::with_capacity(neighbours.len());
        let mut consensus_to = Vec::new();
        let mut replies = Vec::new();
        // Offset of each block in the first-round message from each neighbour.
        let mut offsets: BTreeMap<(AgentId, AgentId, BlockKind), usize> = BTreeMap::new();
        for &j in &neighbours {
            // What I send j: its first round, and my averages it takes from me, appended
            // when j owes nothing (else in my consensus reply).
            let first = first_round(me, j)
                .into_iter()
                .map(|(o, k)| range_of(o, k))
                .collect();
            let mut averages: Vec<std::ops::Range<usize>> =
                owes(me, j).into_iter().map(|k| lay.own_range(k)).collect();
            if !averages.is_empty() && !terminal(j) {
                consensus_to.push(j);
                averages.clear();
            }
            out.push(Outgoing {
                to: j,
                first,
                averages,
            });
            // What j sends me: its first round, then (I owe nothing) the averages I take
            // from it; else those come in its reply, which holds all its shared kinds.
            let mut at = 0;
            for (o, k) in first_round(j, me) {
                offsets.insert((j, o, k), at);
                at += lay.block_len(k);
            }
            let taken = owes(j, me);
            let mut pieces = Vec::new();
            if me_terminal {
                for &k in &taken {
                    pieces.push((at, range_of(j, k)));
                    at += lay.block_len(k);
                }
            } else if !taken.is_empty() {
                let mut reply_at = 0;
                let mut reply = Vec::new();
                for k in own_kinds(&self.holders, j) {
                    if taken.contains(&k) {
                        reply.push((reply_at, range_of(j, k)));
                    }
                    reply_at += lay.block_len(k);
                }
                replies.push(Reply {
                    from: j,
                    len: reply_at,
                    pieces: reply,
                });
            }
            inc.push(Incoming {
                from: j,
                len: at,
                pieces,
            });
        }
        // The blocks I average, with their holders' values in ascending holder id (an
        // agent without a holder set, not in the topology, holds its output alone).
        let mut averaged = Vec::new();
        for (o, k) in held(me) {
            if !local(me, o, k) {
                continue;
            }
            let sources = holders(o, k)
                .into_iter()
                .map(|h| {
                    if h == me {
                        Source::Own
                    } else {
                        let from = neighbours.iter().position(|&j| j == h);
                        let offset = offsets.get(&(h, o, k)).copied();
                        let (Some(from), Some(offset)) = (from, offset) else {
                            unreachable!("a holder I hear sends me its value of the block")
                        };
                        Source::Neighbour { from, offset }
                    }
                })
                .collect();
            averaged.push(Averaged {
                range: range_of(o, k),
                sources,
            });
        }
        let own_ranges: Vec<std::ops::Range<usize>> = own_kinds(&self.holders, me)
            .into_iter()
            .map(|k| lay.own_range(k))
            .collect();
        let shared = own_ranges.iter().cloned().chain(copy_ranges(lay)).collect();
        ConsensusPlan {
            out,
            inc,
            averaged,
            consensus_to,
            own_ranges,
            replies,
            shared,
        }
    }

    /// The consensus exchange of one ADMM iteration ([`AgentSolver::consensus_plan`]):
    /// `zbar` becomes the local solution with every shared block replaced by its average.
    #[allow(clippy::too_many_arguments)]
    fn consensus(
        &self,
        t: u32,
        l: usize,
        k: usize,
        plan: &ConsensusPlan,
        w_local: &[f64],
        zbar: &mut [f64],
        tr: &mut dyn Transport,
        wait: &mut f64,
    ) -> Result<(), TransportError> {
        let proposal = |to: AgentId, values: Vec<f64>| Message {
            header: self.header(t, l, k),
            payload: Payload::Proposal(Proposal { to, values }),
        };
        zbar.copy_from_slice(w_local);
        // First round, to every neighbour that does not wait for my averages with it.
        for o in plan.out.iter().filter(|o| o.averages.is_empty()) {
            if !o.first.is_empty() {
                let values = o.first.iter().flat_map(|r| &w_local[r.clone()]).copied();
                tr.send(o.to, &proposal(o.to, values.collect()))?;
            }
        }
        let mut received: Vec<Vec<f64>> = vec![Vec::new(); plan.inc.len()];
        for (got, i) in received.iter_mut().zip(&plan.inc) {
            if i.len > 0 && i.pieces.is_empty() {
                *got = self.recv_proposal(i.from, i.len, t, l, k, tr, wait)?;
            }
        }
        let terminal = plan.owes_nothing();
        if !terminal {
            average(&plan.averaged, w_local, &received, zbar);
            for o in plan.out.iter().filter(|o| !o.averages.is_empty()) {
                let first = o.first.iter().flat_map(|r| &w_local[r.clone()]);
                let averages = o.averages.iter().flat_map(|r| &zbar[r.clone()]);
                let values = first.chain(averages).copied().collect();
                tr.send(o.to, &proposal(o.to, values))?;
            }
            if !plan.consensus_to.is_empty() {
                let values = plan.own_ranges.iter().flat_map(|r| &zbar[r.clone()]);
                let reply = Message {
                    header: self.header(t, l, k),
                    payload: Payload::Consensus(Consensus {
                        values: values.copied().collect(),
                    }),
                };
                for &j in &plan.consensus_to {
                    tr.send(j, &reply)?;
                }
            }
        }
        for (got, i) in received.iter_mut().zip(&plan.inc) {
            if !i.pieces.is_empty() {
                *got = self.recv_proposal(i.from, i.len, t, l, k, tr, wait)?;
                take_pieces(&i.pieces, got, zbar);
            }
        }
        for reply in &plan.replies {
            let j = reply.from;
            let m = timed(wait, || tr.recv(self.key(j, Kind::Consensus, t, l, k)))?;
            let Payload::Consensus(cv) = m.payload else {
                unreachable!("key matched a consensus")
            };
            check_len(j, "consensus", cv.values.len(), reply.len)?;
            take_pieces(&reply.pieces, &cv.values, zbar);
        }
        if terminal {
            average(&plan.averaged, w_local, &received, zbar);
        }
        Ok(())
    }

    #[allow(clippy::too_many_arguments)]
    fn recv_proposal(
        &self,
        j: AgentId,
        want: usize,
        t: u32,
        l: usize,
        k: usize,
        tr: &mut dyn Transport,
        wait: &mut f64,
    ) -> Result<Vec<f64>, TransportError> {
        let m = timed(wait, || tr.recv(self.key(j, Kind::Proposal, t, l, k)))?;
        let Payload::Proposal(p) = m.payload else {
            unreachable!("key matched a proposal")
        };
        check_len(j, "proposal", p.values.len(), want)?;
        Ok(p.values)
    }
}

/// Each block of `blocks` in `zbar` becomes the mean of its holders' values: mine from
/// `w_local`, the others from the neighbours' first-round messages.
fn average(blocks: &[Averaged], w_local: &[f64], received: &[Vec<f64>], zbar: &mut [f64]) {
    for b in blocks {
        let avg = &mut zbar[b.range.clone()];
        avg.iter_mut().for_each(|a| *a = 0.0);
        for src in &b.sources {
            let src: &[f64] = match *src {
                Source::Own => &w_local[b.range.clone()],
                Source::Neighbour { from, offset } => {
                    &received[from][offset..offset + b.range.len()]
                }
            };
            for (a, v) in avg.iter_mut().zip(src) {
                *a += v;
            }
        }
        let count = b.sources.len() as f64;
        avg.iter_mut().for_each(|a| *a /= count);
    }
}

/// `zbar[r] = values[at..]` for every `(at, r)` of `pieces`.
fn take_pieces(pieces: &[(usize, std::ops::Range<usize>)], values: &[f64], zbar: &mut [f64]) {
    for (at, r) in pieces {
        zbar[r.clone()].copy_from_slice(&values[*at..*at + r.len()]);
    }
}

/// The consensus exchange of one step, worked out once (see [`AgentSolver::step`]).
struct ConsensusPlan {
    /// Per neighbour, in the layout's order: what I send it.
    out: Vec<Outgoing>,
    /// Per neighbour, in the same order: what it sends me in a proposal.
    inc: Vec<Incoming>,
    /// The blocks I average myself.
    averaged: Vec<Averaged>,
    /// Neighbours that take my averages from a consensus reply.
    consensus_to: Vec<AgentId>,
    /// My shared blocks, in order: a consensus reply's layout.
    own_ranges: Vec<std::ops::Range<usize>>,
    /// Owners whose consensus reply I await.
    replies: Vec<Reply>,
    /// Every shared entry's range: my blocks, then the copies (the dual update's).
    shared: Vec<std::ops::Range<usize>>,
}

impl ConsensusPlan {
    /// I owe no second-round message (no neighbour takes an average from me), so averages
    /// reach me with the first-round values and I average last.
    fn owes_nothing(&self) -> bool {
        self.consensus_to.is_empty() && self.out.iter().all(|o| o.averages.is_empty())
    }
}

/// My proposal to one neighbour.
struct Outgoing {
    to: AgentId,
    /// First-round values: ranges of my local solution.
    first: Vec<std::ops::Range<usize>>,
    /// My averages it needs, appended to the first round (then it is sent after I
    /// averaged); empty for a plain first-round proposal.
    averages: Vec<std::ops::Range<usize>>,
}

/// A neighbour's proposal to me.
struct Incoming {
    from: AgentId,
    /// Its length; 0: it sends me none.
    len: usize,
    /// (offset in it, my copy's range) of each of its averages it carries (I owe nothing);
    /// when there are some, it is sent after its owner averaged.
    pieces: Vec<(usize, std::ops::Range<usize>)>,
}

/// A neighbour's consensus reply as I read it.
struct Reply {
    from: AgentId,
    /// Its length (all the owner's shared blocks).
    len: usize,
    /// (offset in it, my copy's range) of each block I take from it.
    pieces: Vec<(usize, std::ops::Range<usize>)>,
}

/// A block I average.
struct Averaged {
    range: std::ops::Range<usize>,
    /// Its holders' values, in ascending holder id.
    sources: Vec<Source>,
}

/// Where a holder's value of a block is.
enum Source {
    Own,
    /// In the first-round message of neighbour number `from`, at `offset`.
    Neighbour {
        from: usize,
        offset: usize,
    },
}

/// Agent `me`'s layout in `topology`: its neighbours with the blocks the task copies.
fn layout_for<const NX: usize, const NU: usize>(
    task: &dyn CooperationObjective,
    me: AgentId,
    spec: &MpcSpec<NX, NU>,
    topology: &[(AgentId, Vec<AgentId>)],
) -> Layout {
    let neighbours: Vec<(AgentId, Vec<BlockKind>)> = neighbours_of(me, topology)
        .into_iter()
        .map(|j| (j, task.copied_blocks(me, j)))
        .collect();
    let (nn, tt, p) = (spec.horizon, spec.period, spec.p());
    let params = task.parameter_bounds().len();
    Layout::new(nn, tt, NX, NU, p, params, &neighbours)
}

/// The copies' index ranges, in layout order.
fn copy_ranges(lay: &Layout) -> impl Iterator<Item = std::ops::Range<usize>> + '_ {
    lay.copies
        .iter()
        .map(|c| c.start..c.start + lay.copy_len(c))
}

/// The QP of one outer iteration at `w` with multipliers `lambda` (equalities) and `nu`
/// (inequality rows), in the step `d = z − w`: `min ½dᵀ(H+ρI)d + ∇fᵀd  s.t.  J d = −c,
/// lo − g ≤ ∇g d ≤ hi − g,  lb − w ≤ d ≤ ub − w`, with `H` convexified.
/// The ADMM terms enter through the linear term only, so this is set up once per outer
/// iteration. Returns the data (its `q` is the bare gradient) and what convexification did.
pub fn outer_qp<M: Dynamics<NX, NU>, const NX: usize, const NU: usize>(
    nlp: &Nlp<M, NX, NU>,
    w: &[f64],
    lambda: &[f64],
    nu: &[f64],
    convexifier: &mut Convexifier,
    rho: f64,
    drop_curvature: bool,
) -> (QpData, ConvexifyInfo) {
    let n = nlp.n;
    let (lin, mut p, info) = nlp.linearize_convexified(w, lambda, nu, convexifier, drop_curvature);
    for k in 0..n {
        p.push(k, k, rho);
    }
    let data = QpData {
        p_upper: p,
        q: lin.grad,
        b_eq: lin.c.iter().map(|c| -c).collect(),
        a_eq: lin.jac,
        lb: (0..n).map(|k| nlp.lb[k] - w[k]).collect(),
        ub: (0..n).map(|k| nlp.ub[k] - w[k]).collect(),
        l_in: nlp
            .ineq_rows
            .iter()
            .zip(&lin.g)
            .map(|(r, g)| r.lo - g)
            .collect(),
        u_in: nlp
            .ineq_rows
            .iter()
            .zip(&lin.g)
            .map(|(r, g)| r.hi - g)
            .collect(),
        a_in: lin.jac_in,
    };
    (data, info)
}

fn timed<T>(acc: &mut f64, f: impl FnOnce() -> T) -> T {
    let t = Instant::now();
    let r = f();
    *acc += t.elapsed().as_secs_f64();
    r
}

fn check_len(from: AgentId, what: &str, got: usize, want: usize) -> Result<(), TransportError> {
    if got == want {
        Ok(())
    } else {
        Err(TransportError::Failed(format!(
            "agent {from} sent a {what} with {got} values, expected {want}"
        )))
    }
}

/// Neighbours of `id` in `topology` (empty if absent).
pub fn neighbours_of(id: AgentId, topology: &[(AgentId, Vec<AgentId>)]) -> Vec<AgentId> {
    topology
        .iter()
        .find(|(a, _)| *a == id)
        .map(|(_, n)| n.clone())
        .unwrap_or_default()
}

/// Per owner and block kind, the agents holding it: the owner, and the neighbours whose
/// task copies that kind of the owner's.
type Holders = BTreeMap<AgentId, BTreeMap<BlockKind, BTreeSet<AgentId>>>;

/// The kinds of `owner`'s blocks that are shared (the output always), in order.
fn own_kinds(holders: &Holders, owner: AgentId) -> Vec<BlockKind> {
    holders
        .get(&owner)
        .map(|m| m.keys().copied().collect())
        .unwrap_or_else(|| vec![BlockKind::Output])
}

fn holders_of(task: &dyn CooperationObjective, topology: &[(AgentId, Vec<AgentId>)]) -> Holders {
    topology
        .iter()
        .map(|(a, n)| {
            let mut by_kind: BTreeMap<BlockKind, BTreeSet<AgentId>> = BTreeMap::new();
            by_kind.entry(BlockKind::Output).or_default().insert(*a);
            for &j in n {
                for k in task.copied_blocks(j, *a) {
                    let set = by_kind.entry(k).or_default();
                    set.insert(*a);
                    set.insert(j);
                }
            }
            (*a, by_kind)
        })
        .collect()
}
