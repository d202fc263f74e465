//! Assembly of agent i's local problem at time t (docs/architecture.md).
//!
//! Variable layout (the authors' order): `u(0..N−1) | x(1..N) | u_T(0..T−1) | x_T(0..T−1) |
//! y_T(0..T−1) | copies`, with one copy block per neighbour j in ascending id: `ŷ_j(0..T−1)`,
//! and where the kind's coupling constraints need them, `x̂_j(1..N)`. `x(0)` is the
//! measurement, not a variable. The output is a selection of state components, so
//! `y_T(τ) = x_T(τ)[outputs]` is a linear equality.
//!
//! The shared variables are blocks (owner, kind, range): an agent's own `y_T` (and `x(1..N)`
//! where its task has neighbours copy them) and its copies of its neighbours' ones; which
//! kinds an agent copies of which neighbour is the task's choice
//! ([`CooperationObjective::copied_blocks`]). Messages carry blocks concatenated in
//! [`BlockKind`] order.
//!
//! Quantities that grow by a fixed amount per period (the satellites' angle θ, by 2π) carry
//! that amount, `period_offset`, in periodicity, terminal equality, stage cost and shifts.

use crate::nlp::{
    CostPart, DynBlock, IneqRow, LinRow, Nlp, ObjectiveTerm, Quadratic, RowFn, SmoothTerm,
    StateSource,
};
use crate::terminal::TerminalSet;
use dyncoop_dynamics::{Dynamics, Sampled};
use dyncoop_protocol::AgentId;
use nalgebra::SVector;
use num_dual::HyperDual64;
use std::sync::Arc;

/// Everything that defines the local problems of a scenario, in internal units.
#[derive(Debug, Clone)]
pub struct MpcSpec<const NX: usize, const NU: usize> {
    /// Horizon `N`.
    pub horizon: usize,
    /// Period `T`.
    pub period: usize,
    /// Diagonal stage weights on `x − x_T`.
    pub q: [f64; NX],
    /// Diagonal stage weights on `u − u_T`.
    pub r: [f64; NU],
    /// Change-penalty weight `δ`.
    pub change_weight: f64,
    /// Bounds on predicted states `x(1..N)`.
    pub x_lb: [f64; NX],
    /// Upper bounds on predicted states.
    pub x_ub: [f64; NX],
    /// Bounds on predicted inputs.
    pub u_lb: [f64; NU],
    /// Upper bounds on predicted inputs.
    pub u_ub: [f64; NU],
    /// Bounds on the reference states `x_T` (the task's admissible references).
    pub xt_lb: [f64; NX],
    /// Upper bounds on the reference states.
    pub xt_ub: [f64; NX],
    /// Bounds on the reference inputs `u_T`.
    pub ut_lb: [f64; NU],
    /// Upper bounds on the reference inputs.
    pub ut_ub: [f64; NU],
    /// Bounds on the reference outputs `y_T` (length `p`; infinite for none).
    pub yt_lb: Vec<f64>,
    /// Upper bounds on the reference outputs.
    pub yt_ub: Vec<f64>,
    /// What a periodic trajectory gains per period (satellites: 2π in θ).
    pub period_offset: [f64; NX],
    /// State components that form the cooperation output.
    pub outputs: Vec<usize>,
    /// Whether the authors' Hessian rule applies: drop the constraint curvature when
    /// `λ_min(∇²L) < −1` (satellites, quadrotors; not the double integrator).
    pub drop_curvature: bool,
    /// How the prediction ends on the reference.
    pub terminal: TerminalKind,
    /// The input the t = 0 warm start holds (zero, or the quadrotors' hover thrust).
    pub u_rest: [f64; NU],
}

/// The terminal ingredients of the local problems.
#[derive(Debug, Clone)]
pub enum TerminalKind {
    /// `x(N) = x_T(N mod T)` (satellites, narrow path).
    Equality,
    /// Terminal cost `V_f(x(N), x_T(N mod T))` and set `V_f ≤ α` (quadrotors); the warm
    /// start appends the terminal controller.
    Set(Arc<TerminalSet>),
}

impl<const NX: usize, const NU: usize> MpcSpec<NX, NU> {
    /// Output dimension `p`.
    pub fn p(&self) -> usize {
        self.outputs.len()
    }

    /// Offset of `x_T(k mod T)` to compare with `x(k)`: `⌊k/T⌋ · period_offset`.
    pub fn wrap(&self, k: usize) -> [f64; NX] {
        let w = (k / self.period) as f64;
        self.period_offset.map(|o| o * w)
    }
}

/// Index map of one agent's variable vector.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    /// Horizon `N`.
    pub horizon: usize,
    /// Period `T`.
    pub period: usize,
    /// States per step.
    pub nx: usize,
    /// Inputs per step.
    pub nu: usize,
    /// Outputs per step.
    pub p: usize,
    /// The task's own decision variables (after the output block).
    pub params: usize,
    /// The neighbours' copied blocks, ascending by neighbour.
    pub copies: Vec<CopyBlock>,
    /// Total number of variables.
    pub n: usize,
}

/// What a shared block holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum BlockKind {
    /// The cooperation output `y_T(0..T−1)`.
    Output,
    /// The predicted states `x(1..N)`.
    States,
    /// The task's own decision variables (the quadrotors' radius and centre).
    Params,
}

/// One neighbour's blocks as this agent holds them: `kinds` (in [`BlockKind`] order) one
/// after the other from `start`.
#[derive(Debug, Clone, PartialEq)]
pub struct CopyBlock {
    /// The neighbour that owns the blocks.
    pub owner: AgentId,
    /// First index of the copy.
    pub start: usize,
    /// The kinds copied, in order.
    pub kinds: Vec<BlockKind>,
}

impl Layout {
    /// The layout for the given sizes and neighbours, each with the kinds of its blocks
    /// this agent copies.
    pub fn new(
        horizon: usize,
        period: usize,
        nx: usize,
        nu: usize,
        p: usize,
        params: usize,
        neighbours: &[(AgentId, Vec<BlockKind>)],
    ) -> Self {
        let mut nb = neighbours.to_vec();
        nb.sort_by_key(|(j, _)| *j);
        nb.dedup_by_key(|(j, _)| *j);
        let own_end = horizon * (nu + nx) + period * (nu + nx + p) + params;
        let mut layout = Self {
            horizon,
            period,
            nx,
            nu,
            p,
            params,
            n: own_end,
            copies: Vec::with_capacity(nb.len()),
        };
        for (owner, mut kinds) in nb {
            kinds.sort_unstable();
            kinds.dedup();
            let start = layout.n;
            layout.n += kinds.iter().map(|&k| layout.block_len(k)).sum::<usize>();
            layout.copies.push(CopyBlock {
                owner,
                start,
                kinds,
            });
        }
        layout
    }

    /// Length of a block of `kind`.
    pub fn block_len(&self, kind: BlockKind) -> usize {
        match kind {
            BlockKind::Output => self.y_len(),
            BlockKind::States => self.horizon * self.nx,
            BlockKind::Params => self.params,
        }
    }

    /// The agent's own block of `kind`.
    pub fn own_range(&self, kind: BlockKind) -> std::ops::Range<usize> {
        match kind {
            BlockKind::Output => self.yt()..self.yt() + self.y_len(),
            BlockKind::States => self.x(1)..self.x(1) + self.horizon * self.nx,
            BlockKind::Params => self.params_at()..self.own_end(),
        }
    }

    /// First index of the task's own decision variables.
    pub fn params_at(&self) -> usize {
        self.yt() + self.y_len()
    }

    /// End of the agent's own variables (the copies follow).
    pub fn own_end(&self) -> usize {
        self.params_at() + self.params
    }

    /// The copy of neighbour `j`'s blocks.
    pub fn copy_of(&self, j: AgentId) -> Option<&CopyBlock> {
        self.copies.iter().find(|c| c.owner == j)
    }

    /// Length of a copy (all its blocks).
    pub fn copy_len(&self, c: &CopyBlock) -> usize {
        c.kinds.iter().map(|&k| self.block_len(k)).sum()
    }

    /// The range of the copy of neighbour `j`'s block of `kind`, if this agent holds one.
    pub fn copy_range(&self, j: AgentId, kind: BlockKind) -> Option<std::ops::Range<usize>> {
        let c = self.copy_of(j)?;
        let mut at = c.start;
        for &k in &c.kinds {
            if k == kind {
                return Some(at..at + self.block_len(k));
            }
            at += self.block_len(k);
        }
        None
    }

    /// First index of the copy of neighbour `j`'s predicted state `x̂_j(k)`, `k ∈ 1..=N`.
    pub fn copy_state(&self, j: AgentId, k: usize) -> Option<usize> {
        debug_assert!(k >= 1 && k <= self.horizon);
        self.copy_range(j, BlockKind::States)
            .map(|r| r.start + (k - 1) * self.nx)
    }
    /// First index of `u(k)`, `k ∈ 0..N`.
    pub fn u(&self, k: usize) -> usize {
        k * self.nu
    }
    /// First index of `x(k)`, `k ∈ 1..=N`.
    pub fn x(&self, k: usize) -> usize {
        debug_assert!(k >= 1 && k <= self.horizon);
        self.horizon * self.nu + (k - 1) * self.nx
    }
    /// First index of `u_T(τ)`.
    pub fn ut(&self, tau: usize) -> usize {
        self.horizon * (self.nu + self.nx) + tau * self.nu
    }
    /// First index of `x_T(τ)`.
    pub fn xt(&self, tau: usize) -> usize {
        self.horizon * (self.nu + self.nx) + self.period * self.nu + tau * self.nx
    }
    /// First index of the own output block `y_T(0..T)` (length `T·p`).
    pub fn yt(&self) -> usize {
        self.horizon * (self.nu + self.nx) + self.period * (self.nu + self.nx)
    }
    /// First index of the copy of neighbour `j`'s outputs.
    pub fn copy(&self, j: AgentId) -> Option<usize> {
        self.copy_range(j, BlockKind::Output).map(|r| r.start)
    }
    /// Length of one output trajectory, `T·p`.
    pub fn y_len(&self) -> usize {
        self.period * self.p
    }
    /// Neighbour ids (ascending).
    pub fn neighbours(&self) -> Vec<AgentId> {
        self.copies.iter().map(|c| c.owner).collect()
    }
}

/// A scenario kind's cooperation task: the objective `W_i(y_T,i, y_T,N_i)` over the own
/// outputs and the copies, and the constraints that are not common MPC structure
/// (reference constraints, obstacles, coupling constraints with the neighbours' copies).
pub trait CooperationObjective: Send + Sync {
    /// The objective at step `t` as a term over agent `me`'s variables laid out by `layout`.
    fn term(&self, me: AgentId, layout: &Layout, t: u32) -> Box<dyn ObjectiveTerm>;
    /// Bounds of the task's own decision variables (none by default), laid out after the
    /// output block.
    fn parameter_bounds(&self) -> Vec<(f64, f64)> {
        Vec::new()
    }
    /// Their warm start at t = 0, from the agent's initial output `y0`.
    fn initial_parameters(&self, _me: AgentId, _y0: &[f64]) -> Vec<f64> {
        Vec::new()
    }
    /// Smooth inequality rows of agent `me`'s problem.
    fn constraints(&self, _me: AgentId, _layout: &Layout) -> Vec<IneqRow> {
        Vec::new()
    }
    /// The blocks of neighbour `of` that agent `me` copies (the output by default). The
    /// owner's shared blocks are what any neighbour copies; nothing requires `me` to
    /// copy of `of` what `of` copies of `me`.
    fn copied_blocks(&self, _me: AgentId, _of: AgentId) -> Vec<BlockKind> {
        vec![BlockKind::Output]
    }
}

/// Which agent's problem at which step: what varies between the NLPs of one layout.
pub struct Instance<'a, const NX: usize> {
    /// The agent.
    pub me: AgentId,
    /// The time step (time-varying tasks need it).
    pub t: u32,
    /// The measured state (internal units).
    pub x0: &'a SVector<f64, NX>,
    /// The previous cooperation output shifted by one step; `None` omits the change
    /// penalty (t = 0 and the first step after a topology change, as the paper prescribes).
    pub y_pr: Option<&'a [f64]>,
}

/// Build agent `at.me`'s NLP at time step `at.t`.
pub fn build_nlp<M, const NX: usize, const NU: usize>(
    model: Sampled<M, NX, NU>,
    spec: &MpcSpec<NX, NU>,
    layout: &Layout,
    at: Instance<'_, NX>,
    coop: &dyn CooperationObjective,
) -> Nlp<M, NX, NU>
where
    M: Dynamics<NX, NU>,
{
    let Instance { me, t, x0, y_pr } = at;
    let (n, nn, tt) = (layout.n, spec.horizon, spec.period);
    let mut lb = vec![f64::NEG_INFINITY; n];
    let mut ub = vec![f64::INFINITY; n];
    for (k, (lo, hi)) in coop.parameter_bounds().into_iter().enumerate() {
        lb[layout.params_at() + k] = lo;
        ub[layout.params_at() + k] = hi;
    }
    for k in 0..nn {
        for a in 0..NU {
            lb[layout.u(k) + a] = spec.u_lb[a];
            ub[layout.u(k) + a] = spec.u_ub[a];
        }
        for a in 0..NX {
            lb[layout.x(k + 1) + a] = spec.x_lb[a];
            ub[layout.x(k + 1) + a] = spec.x_ub[a];
        }
    }
    for tau in 0..tt {
        for a in 0..NU {
            lb[layout.ut(tau) + a] = spec.ut_lb[a];
            ub[layout.ut(tau) + a] = spec.ut_ub[a];
        }
        for a in 0..NX {
            lb[layout.xt(tau) + a] = spec.xt_lb[a];
            ub[layout.xt(tau) + a] = spec.xt_ub[a];
        }
        for c in 0..spec.p() {
            lb[layout.yt() + tau * spec.p() + c] = spec.yt_lb[c];
            ub[layout.yt() + tau * spec.p() + c] = spec.yt_ub[c];
        }
    }

    let mut dyn_blocks = Vec::with_capacity(nn + tt);
    for k in 0..nn {
        let x_in = if k == 0 {
            StateSource::Fixed(*x0)
        } else {
            StateSource::Var(layout.x(k))
        };
        dyn_blocks.push(DynBlock {
            x_in,
            u: layout.u(k),
            x_out: layout.x(k + 1),
            offset: [0.0; NX],
        });
    }
    for tau in 0..tt {
        // x_T(τ+1) = F(x_T(τ), u_T(τ)); closing the period, x_T(0) = F(x_T(T−1), u_T(T−1)) − offset.
        let (x_out, offset) = if tau + 1 < tt {
            (layout.xt(tau + 1), [0.0; NX])
        } else {
            (layout.xt(0), spec.period_offset.map(|o| -o))
        };
        dyn_blocks.push(DynBlock {
            x_in: StateSource::Var(layout.xt(tau)),
            u: layout.ut(tau),
            x_out,
            offset,
        });
    }

    let mut lin_rows = Vec::new();
    // Output map y_T(τ) = x_T(τ)[outputs].
    for tau in 0..tt {
        for (c, &o) in spec.outputs.iter().enumerate() {
            lin_rows.push(LinRow {
                coeffs: vec![
                    (layout.xt(tau) + o, 1.0),
                    (layout.yt() + tau * spec.p() + c, -1.0),
                ],
                rhs: 0.0,
            });
        }
    }
    // Terminal equality x(N) = x_T(N mod T) + ⌊N/T⌋·offset.
    let wrap_n = spec.wrap(nn);
    if let TerminalKind::Equality = spec.terminal {
        for a in 0..NX {
            lin_rows.push(LinRow {
                coeffs: vec![(layout.x(nn) + a, 1.0), (layout.xt(nn % tt) + a, -1.0)],
                rhs: wrap_n[a],
            });
        }
    }

    // Tracking: Σ_k ‖x(k) − x_T(k mod T) − wrap(k)‖²_Q + ‖u(k) − u_T(k mod T)‖²_R.
    let mut tracking = Quadratic::new(CostPart::Tracking, n);
    for k in 0..nn {
        let tau = k % tt;
        let wrap = spec.wrap(k);
        for a in 0..NX {
            if spec.q[a] == 0.0 {
                continue;
            }
            if k == 0 {
                // x(0) is fixed: the residual is x0 − x_T(0).
                tracking.add_squared_residual(&[(layout.xt(0) + a, -1.0)], -x0[a], spec.q[a]);
            } else {
                tracking.add_squared_residual(
                    &[(layout.x(k) + a, 1.0), (layout.xt(tau) + a, -1.0)],
                    wrap[a],
                    spec.q[a],
                );
            }
        }
        for a in 0..NU {
            if spec.r[a] != 0.0 {
                tracking.add_squared_residual(
                    &[(layout.u(k) + a, 1.0), (layout.ut(tau) + a, -1.0)],
                    0.0,
                    spec.r[a],
                );
            }
        }
    }
    let mut terms: Vec<Box<dyn ObjectiveTerm>> = vec![Box::new(tracking)];
    if let Some((vars, f)) = terminal_function(spec, layout) {
        terms.push(Box::new(SmoothTerm {
            part: CostPart::Tracking,
            vars,
            f,
        }));
    }
    terms.push(coop.term(me, layout, t));
    if let Some(y_pr) = y_pr {
        assert_eq!(y_pr.len(), layout.y_len(), "y_pr has the wrong length");
        let mut change = Quadratic::new(CostPart::Change, n);
        for (k, &target) in y_pr.iter().enumerate() {
            change.add_squared_residual(&[(layout.yt() + k, 1.0)], target, spec.change_weight);
        }
        terms.push(Box::new(change));
    }
    Nlp {
        n,
        model,
        dyn_blocks,
        lin_rows,
        ineq_rows: inequality_rows(spec, coop, me, layout),
        lb,
        ub,
        terms,
    }
}

/// The rows of the NLP's equality constraints: dynamics of prediction and reference,
/// output map and, with a terminal equality, its rows.
pub fn equality_count<const NX: usize, const NU: usize>(spec: &MpcSpec<NX, NU>) -> usize {
    let terminal = match spec.terminal {
        TerminalKind::Equality => NX,
        TerminalKind::Set(_) => 0,
    };
    NX * (spec.horizon + spec.period) + spec.period * spec.p() + terminal
}

/// The NLP's inequality rows: the task's, then the terminal set's.
pub fn inequality_rows<const NX: usize, const NU: usize>(
    spec: &MpcSpec<NX, NU>,
    coop: &dyn CooperationObjective,
    me: AgentId,
    layout: &Layout,
) -> Vec<IneqRow> {
    let mut rows = coop.constraints(me, layout);
    if let (Some((vars, f)), TerminalKind::Set(ts)) =
        (terminal_function(spec, layout), &spec.terminal)
    {
        rows.push(IneqRow {
            vars,
            f,
            lo: f64::NEG_INFINITY,
            hi: ts.design.alpha,
        });
    }
    rows
}

/// `V_f(x(N) − wrap, x_T(N mod T))` over `x(N)` and `x_T(N mod T)`, with a terminal set.
fn terminal_function<const NX: usize, const NU: usize>(
    spec: &MpcSpec<NX, NU>,
    layout: &Layout,
) -> Option<(Vec<usize>, RowFn)> {
    let TerminalKind::Set(ts) = &spec.terminal else {
        return None;
    };
    let (nn, tt) = (spec.horizon, spec.period);
    let wrap = spec.wrap(nn);
    let vars = (0..NX)
        .map(|a| layout.x(nn) + a)
        .chain((0..NX).map(|a| layout.xt(nn % tt) + a))
        .collect();
    let ts = ts.clone();
    let f: RowFn = Arc::new(move |v: &[HyperDual64]| {
        let dx: [HyperDual64; NX] = std::array::from_fn(|a| v[a] - v[NX + a] - wrap[a]);
        ts.cost(&dx, &v[NX..])
    });
    Some((vars, f))
}

/// The standard warm start at t = 0: the resting input `u_rest` (zero, or hover), coasting
/// from the measurement; the reference is the first period of that trajectory (the
/// authors' choice); the task's own variables start at `params`. Copies are left at zero;
/// the neighbours' plans overwrite them.
pub fn warm_start_initial<M, const NX: usize, const NU: usize>(
    model: &Sampled<M, NX, NU>,
    spec: &MpcSpec<NX, NU>,
    layout: &Layout,
    x0: &SVector<f64, NX>,
    params: &[f64],
) -> Vec<f64>
where
    M: Dynamics<NX, NU>,
{
    let mut w = vec![0.0; layout.n];
    let u0 = SVector::<f64, NU>::from(spec.u_rest);
    put(&mut w, layout.params_at(), params);
    let mut x = *x0;
    for k in 0..spec.horizon.max(spec.period) {
        if k < spec.horizon {
            put(&mut w, layout.u(k), u0.as_slice());
        }
        if k < spec.period {
            put(&mut w, layout.ut(k), u0.as_slice());
            put(&mut w, layout.xt(k), x.as_slice());
            for (c, &o) in spec.outputs.iter().enumerate() {
                w[layout.yt() + k * spec.p() + c] = x[o];
            }
        }
        x = model.step(&x, &u0);
        if k < spec.horizon {
            put(&mut w, layout.x(k + 1), x.as_slice());
        }
    }
    w
}

/// The shifted candidate for t > 0 from the previous local solution `prev`: inputs and
/// states shifted by one step with the reference appended (with a terminal set, the
/// terminal controller's step from `x(N)`), and the periodic reference shifted cyclically
/// (the block that wraps around gains `period_offset`).
pub fn warm_start_shifted<M, const NX: usize, const NU: usize>(
    model: &Sampled<M, NX, NU>,
    spec: &MpcSpec<NX, NU>,
    layout: &Layout,
    prev: &[f64],
) -> Vec<f64>
where
    M: Dynamics<NX, NU>,
{
    let (nn, tt) = (spec.horizon, spec.period);
    let mut w = prev.to_vec();
    for k in 0..nn {
        let src = if k + 1 < nn {
            layout.u(k + 1)
        } else {
            layout.ut(nn % tt)
        };
        w[layout.u(k)..layout.u(k) + NU].copy_from_slice(&prev[src..src + NU]);
    }
    for tau in 0..tt {
        let src = (tau + 1) % tt;
        let gain = if tau + 1 == tt { 1.0 } else { 0.0 };
        for a in 0..NU {
            w[layout.ut(tau) + a] = prev[layout.ut(src) + a];
        }
        for a in 0..NX {
            w[layout.xt(tau) + a] = prev[layout.xt(src) + a] + gain * spec.period_offset[a];
        }
    }
    for k in 1..nn {
        let s = layout.x(k + 1);
        w[layout.x(k)..layout.x(k) + NX].copy_from_slice(&prev[s..s + NX]);
    }
    let wrap = spec.wrap(nn);
    match &spec.terminal {
        // The appended terminal state sits on the (shifted) reference, so the terminal
        // equality x(N) = x_T(N mod T) + ⌊N/T⌋·offset holds for the candidate.
        TerminalKind::Equality => {
            for a in 0..NX {
                w[layout.x(nn) + a] = w[layout.xt(nn % tt) + a] + wrap[a];
            }
        }
        // The terminal controller keeps the candidate in the terminal set (the design's
        // decrease condition), so the candidate stays feasible.
        TerminalKind::Set(ts) => {
            let (x, xr, ur) = terminal_point(spec, layout, prev);
            let u = ts.control(&x, &xr, &ur);
            let next = model.step(
                &SVector::from_column_slice(&x),
                &SVector::from_column_slice(&u),
            );
            put(&mut w, layout.u(nn - 1), &u);
            put(&mut w, layout.x(nn), next.as_slice());
        }
    }
    let own_y = shift_output(spec, &prev[layout.yt()..layout.yt() + layout.y_len()]);
    w[layout.yt()..layout.yt() + layout.y_len()].copy_from_slice(&own_y);
    w
}

/// `x(N)`, and the reference it is compared with, `x_T(N mod T) + wrap` and `u_T(N mod T)`,
/// in a solution `w`.
fn terminal_point<const NX: usize, const NU: usize>(
    spec: &MpcSpec<NX, NU>,
    layout: &Layout,
    w: &[f64],
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let (nn, tt) = (spec.horizon, spec.period);
    let wrap = spec.wrap(nn);
    let x = w[layout.x(nn)..layout.x(nn) + NX].to_vec();
    let xr = (0..NX)
        .map(|a| w[layout.xt(nn % tt) + a] + wrap[a])
        .collect();
    let ur = w[layout.ut(nn % tt)..layout.ut(nn % tt) + NU].to_vec();
    (x, xr, ur)
}

/// The warm start after a task switch from the previous solution `prev` (laid out by
/// `old` for `old_spec`), as the authors build it: inputs and states shifted by one step
/// and extended to the new horizon by the terminal controller (the reference's input with
/// a terminal equality) along the old reference from `τ₀ = N_old mod T_old` on; the new
/// reference is the old one from `τ₀` on, cyclically, for the new period. The task's own
/// variables start at `params`; copies at zero (the plans overwrite them).
#[allow(clippy::too_many_arguments)]
pub fn warm_start_switched<M, const NX: usize, const NU: usize>(
    model: &Sampled<M, NX, NU>,
    old_spec: &MpcSpec<NX, NU>,
    old: &Layout,
    spec: &MpcSpec<NX, NU>,
    layout: &Layout,
    prev: &[f64],
    params: &[f64],
) -> Vec<f64>
where
    M: Dynamics<NX, NU>,
{
    let mut w = vec![0.0; layout.n];
    let (n_old, t_old) = (old_spec.horizon, old_spec.period);
    let tau0 = n_old % t_old;
    for tau in 0..spec.period {
        let src = (tau0 + tau) % t_old;
        put(&mut w, layout.ut(tau), &prev[old.ut(src)..old.ut(src) + NU]);
        put(&mut w, layout.xt(tau), &prev[old.xt(src)..old.xt(src) + NX]);
        let y = old.yt() + src * old.p;
        put(&mut w, layout.yt() + tau * layout.p, &prev[y..y + old.p]);
    }
    let mut us: Vec<Vec<f64>> = (1..n_old)
        .map(|k| prev[old.u(k)..old.u(k) + NU].to_vec())
        .collect();
    let mut xs: Vec<Vec<f64>> = (2..=n_old)
        .map(|k| prev[old.x(k)..old.x(k) + NX].to_vec())
        .collect();
    let mut x = SVector::<f64, NX>::from_column_slice(&prev[old.x(n_old)..old.x(n_old) + NX]);
    let mut tau = tau0;
    while us.len() < spec.horizon {
        let xr = &prev[old.xt(tau)..old.xt(tau) + NX];
        let ur = &prev[old.ut(tau)..old.ut(tau) + NU];
        let u = match &spec.terminal {
            TerminalKind::Set(ts) => ts.control(x.as_slice(), xr, ur),
            TerminalKind::Equality => ur.to_vec(),
        };
        x = model.step(&x, &SVector::from_column_slice(&u));
        us.push(u);
        xs.push(x.as_slice().to_vec());
        tau = (tau + 1) % t_old;
    }
    for k in 0..spec.horizon {
        put(&mut w, layout.u(k), &us[k]);
        put(&mut w, layout.x(k + 1), &xs[k]);
    }
    put(&mut w, layout.params_at(), params);
    w
}

/// A working set (per variable: −1 lower, 0 free, +1 upper bound) moved like
/// [`warm_start_shifted`] moves the values: every stage one step earlier, the appended
/// stage taken from the reference, the periodic parts rotated.
pub fn shift_status<const NX: usize, const NU: usize>(
    spec: &MpcSpec<NX, NU>,
    layout: &Layout,
    prev: &[i8],
) -> Vec<i8> {
    let (nn, tt) = (spec.horizon, spec.period);
    let mut st = prev.to_vec();
    let mut copy = |dst: usize, src: usize, len: usize| {
        st[dst..dst + len].copy_from_slice(&prev[src..src + len]);
    };
    for k in 0..nn {
        let src = if k + 1 < nn {
            layout.u(k + 1)
        } else {
            layout.ut(nn % tt)
        };
        copy(layout.u(k), src, NU);
    }
    for k in 1..=nn {
        let src = if k < nn {
            layout.x(k + 1)
        } else {
            layout.xt(nn % tt)
        };
        copy(layout.x(k), src, NX);
    }
    for tau in 0..tt {
        let src = (tau + 1) % tt;
        copy(layout.ut(tau), layout.ut(src), NU);
        copy(layout.xt(tau), layout.xt(src), NX);
        let p = layout.p;
        copy(layout.yt() + tau * p, layout.yt() + src * p, p);
        for c in &layout.copies {
            if let Some(r) = layout.copy_range(c.owner, BlockKind::Output) {
                copy(r.start + tau * p, r.start + src * p, p);
            }
        }
    }
    st
}

/// `y^pr(τ) = y(τ+1)` cyclically, with the period's gain on the element that wraps around.
///
/// Departure from the authors' code: it adds the 2π to element `T−2` instead of `T−1`
/// (visible as a constant change cost of ≈ 8.4e-4 from t = 1 on); we follow the paper.
pub fn shift_output<const NX: usize, const NU: usize>(
    spec: &MpcSpec<NX, NU>,
    y: &[f64],
) -> Vec<f64> {
    let p = spec.p();
    let tt = spec.period;
    let mut out = vec![0.0; y.len()];
    for tau in 0..tt {
        let src = (tau + 1) % tt;
        for (c, &o) in spec.outputs.iter().enumerate() {
            let gain = if tau + 1 == tt {
                spec.period_offset[o]
            } else {
                0.0
            };
            out[tau * p + c] = y[src * p + c] + gain;
        }
    }
    out
}

fn put(w: &mut [f64], at: usize, v: &[f64]) {
    w[at..at + v.len()].copy_from_slice(v);
}
