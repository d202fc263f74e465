//! The paper's quadrotors (Section VI-B): four quadrotors fly a common circle with phase
//! offsets, agreeing on its radius and centre (their own decision variables, shared on
//! the leader's star), then, after a `switch_task` event, follow the leader along a line.
//! All of them avoid each other (all-to-all copies of predicted states) and end their
//! predictions in a reference-generic terminal set ([`crate::terminal`]), designed offline
//! and cached beside the scenario (`scenarios/quadrotors.terminal.json`).
//!
//! About a reference, the Euler-sampled quadrotor's Jacobian depends on the reference only
//! through `1/cos²` of its tilt angles (the `tan` in `v̇₁ = g tan θ`, `v̇₂ = g tan φ`), so
//! `θ = (1/cos² θ_r, 1/cos² φ_r)` in `[1, 1/cos²(0.75)]²` for the references' tilt bound
//! 0.75 rad.

use super::{integrator, settings, si_spec, Phase, Setup};
use crate::nlp::{CostPart, IneqRow, ObjectiveTerm, Quadratic, RowFn, SmoothTerm, SumTerm};
use crate::problem::{BlockKind, CooperationObjective, Layout, MpcSpec, TerminalKind};
use crate::solver::SolverSettings;
use crate::terminal::{Lpv, Terminal, TerminalSet};
use dyncoop_dynamics::{Integrator, Quadrotor, Sampled, Scaling};
use dyncoop_protocol::scenario::{EventKind, ModelSpec, QuadrotorSpec, Scenario, TaskSpec};
use dyncoop_protocol::AgentId;
use nalgebra::{DMatrix, DVector, SVector};
use num_dual::{Dual64, DualNum, HyperDual64};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::Arc;

/// The cached terminal design (`launcher terminal-design` writes it).
pub const CACHED_TERMINAL: &str = include_str!("../../../scenarios/quadrotors.terminal.json");

/// The cached design, parsed.
pub fn cached_terminal() -> CachedTerminal {
    serde_json::from_str(CACHED_TERMINAL).expect("the cached terminal design parses")
}

/// Whether `s` can use the cached terminal design: the design depends on the model,
/// weights and bounds, and a scenario that changes them needs a new one.
pub fn check(s: &Scenario) -> Result<(), String> {
    // The design is for the Euler-sampled model and symmetric boxes, which is what the
    // cached inputs record (their maxima).
    if !matches!(
        s.model,
        ModelSpec::Quadrotor {
            integrator: dyncoop_protocol::scenario::IntegratorKind::Euler,
            substeps: 1,
        }
    ) {
        return Err(format!(
            "{}: the cached terminal design is for the Euler-sampled quadrotor with one \
             substep (model.integrator = \"euler\", model.substeps = 1)",
            s.name
        ));
    }
    if let TaskSpec::Quadrotors(q) = &s.task {
        let c = &s.constraints;
        let symmetric = |lo: &[f64], hi: &[f64]| lo.iter().zip(hi).all(|(l, h)| *l == -*h);
        for (lo, hi, field) in [
            (&c.state_min, &c.state_max, "constraints.state_min"),
            (
                &q.reference.state_min,
                &q.reference.state_max,
                "task.reference.state_min",
            ),
        ] {
            if !symmetric(lo, hi) {
                return Err(format!(
                    "{}: field `{field}` must be the negative of its maximum: the terminal \
                     design is for symmetric state bounds",
                    s.name
                ));
            }
        }
    }
    let cached = cached_terminal();
    let want = TerminalInputs::of_scenario(s, cached.inputs.eps, cached.inputs.grid);
    if want != cached.inputs {
        return Err(format!(
            "{}: the terminal design in scenarios/quadrotors.terminal.json was computed for \
             other weights, bounds or sampling time (cached {:?}, scenario {:?}); compute \
             a new one with `launcher terminal-design` (docs/terminal.md)",
            s.name, cached.inputs, want
        ));
    }
    Ok(())
}

/// `‖a − b‖² ≥ d²` between the positions (first three entries) at `a` and `b`.
fn apart(a: usize, b: usize, d: f64) -> IneqRow {
    IneqRow {
        vars: vec![a, a + 1, a + 2, b, b + 1, b + 2],
        f: Arc::new(|v: &[HyperDual64]| {
            (v[0] - v[3]).powi(2) + (v[1] - v[4]).powi(2) + (v[2] - v[5]).powi(2)
        }),
        lo: d * d,
        hi: f64::INFINITY,
    }
}

/// Collision avoidance with every neighbour: on the predicted positions `x(1..N)` and on
/// the reference outputs (both phases).
fn collision_rows(layout: &Layout, spec: &QuadrotorSpec) -> Vec<IneqRow> {
    let (d, d_ref) = (spec.collision_distance, spec.reference_collision_distance);
    let mut rows = Vec::new();
    for c in &layout.copies {
        let j = c.owner;
        let theirs_y = layout.copy(j).expect("the output is always copied");
        for tau in 0..layout.period {
            let own = layout.yt() + tau * layout.p;
            rows.push(apart(own, theirs_y + tau * layout.p, d_ref));
        }
        for k in 1..=layout.horizon {
            let theirs = layout
                .copy_state(j, k)
                .expect("the quadrotors share states");
            rows.push(apart(layout.x(k), theirs, d));
        }
    }
    rows
}

/// The terms of a phase's objective, reported as cooperation cost.
fn cooperation(terms: Vec<Box<dyn ObjectiveTerm>>) -> Box<dyn ObjectiveTerm> {
    Box::new(SumTerm {
        part: CostPart::Cooperation,
        terms,
    })
}

/// Phase 1: the circle.
struct Circle {
    spec: QuadrotorSpec,
    /// Position of each agent in the file (its place on the circle).
    place: BTreeMap<AgentId, usize>,
}

impl CooperationObjective for Circle {
    /// Outputs and states of everyone (collisions); radius and centre on the star.
    fn copied_blocks(&self, me: AgentId, of: AgentId) -> Vec<BlockKind> {
        if me == self.spec.leader || of == self.spec.leader {
            vec![BlockKind::Output, BlockKind::States, BlockKind::Params]
        } else {
            vec![BlockKind::Output, BlockKind::States]
        }
    }

    fn parameter_bounds(&self) -> Vec<(f64, f64)> {
        let r = &self.spec.reference;
        let mut b = vec![(self.spec.radius_min, self.spec.radius_max)];
        b.extend((0..3).map(|k| (r.output_min[k], r.output_max[k])));
        b
    }

    /// The largest radius, centred where the agent starts (the authors' choice).
    fn initial_parameters(&self, _me: AgentId, y0: &[f64]) -> Vec<f64> {
        vec![self.spec.radius_max, y0[0], y0[1], y0[2]]
    }

    /// `Σ_τ (1/T)‖y_T(τ)[0..2] − c[0..2] − r(cos φ, sin φ)‖² + w_r(r_max − r)` and, on the
    /// star, `(r − r_j)² + ‖c − c_j‖² + Σ_τ (w_a/T)(y_T,3(τ) − y_T,3,j(τ))²`, with
    /// `φ = 2π((t+τ) mod T)/T + place·Δφ`.
    fn term(&self, me: AgentId, layout: &Layout, t: u32) -> Box<dyn ObjectiveTerm> {
        let tt = layout.period;
        let offset = self.place[&me] as f64 * self.spec.phase_shift_deg.to_radians();
        let pa = layout.params_at();
        let mut terms: Vec<Box<dyn ObjectiveTerm>> = Vec::new();
        for tau in 0..tt {
            let phi =
                2.0 * std::f64::consts::PI * ((t as usize + tau) % tt) as f64 / tt as f64 + offset;
            let (cos, sin) = (phi.cos(), phi.sin());
            let w = 1.0 / tt as f64;
            let f: RowFn = Arc::new(move |v: &[HyperDual64]| {
                ((v[0] - v[2] * cos - v[3]).powi(2) + (v[1] - v[2] * sin - v[4]).powi(2)) * w
            });
            let at = layout.yt() + tau * layout.p;
            terms.push(Box::new(SmoothTerm {
                part: CostPart::Cooperation,
                vars: vec![at, at + 1, pa, pa + 1, pa + 2],
                f,
            }));
        }
        let (wr, rmax) = (self.spec.radius_weight, self.spec.radius_max);
        terms.push(Box::new(SmoothTerm {
            part: CostPart::Cooperation,
            vars: vec![pa],
            f: Arc::new(move |v: &[HyperDual64]| (-v[0] + rmax) * wr),
        }));
        let mut star = Quadratic::new(CostPart::Cooperation, layout.n);
        for c in &layout.copies {
            let Some(theirs) = layout.copy_range(c.owner, BlockKind::Params) else {
                continue;
            };
            for k in 0..4 {
                star.add_squared_residual(&[(pa + k, 1.0), (theirs.start + k, -1.0)], 0.0, 1.0);
            }
            let ty = layout.copy(c.owner).expect("the output is always copied");
            for tau in 0..tt {
                let (own, other) = (layout.yt() + tau * layout.p + 2, ty + tau * layout.p + 2);
                star.add_squared_residual(
                    &[(own, 1.0), (other, -1.0)],
                    0.0,
                    self.spec.altitude_weight / tt as f64,
                );
            }
        }
        terms.push(Box::new(star));
        cooperation(terms)
    }

    fn constraints(&self, _me: AgentId, layout: &Layout) -> Vec<IneqRow> {
        collision_rows(layout, &self.spec)
    }
}

/// Phase 2: the leader follows a line, the others agree with the leader.
struct Flocking {
    spec: QuadrotorSpec,
    /// The step the phase begins at (the `switch_task` event's).
    start: u32,
}

impl Flocking {
    /// The leader's target at step `t`: from `path_start` to `path_end` in `path_steps`
    /// steps, then back (the authors' path), then resting at the start.
    fn target(&self, t: u32) -> [f64; 3] {
        let f = &self.spec.flocking;
        let n = f.path_steps as f64;
        let k = t.saturating_sub(self.start) as f64;
        let s = if k <= n {
            k / n
        } else if k <= 2.0 * n {
            1.0 - (k - n) / n
        } else {
            0.0
        };
        std::array::from_fn(|c| f.path_start[c] + s * (f.path_end[c] - f.path_start[c]))
    }
}

impl CooperationObjective for Flocking {
    fn copied_blocks(&self, _me: AgentId, _of: AgentId) -> Vec<BlockKind> {
        vec![BlockKind::Output, BlockKind::States]
    }

    /// Leader: `Σ_τ (1/T)‖y_T(τ) − y_r(t)‖²`. Others: `Σ_τ (1/T) Σ_c w_c (y_T,c(τ) −
    /// ŷ_T,c,leader(τ))^e`.
    fn term(&self, me: AgentId, layout: &Layout, t: u32) -> Box<dyn ObjectiveTerm> {
        let tt = layout.period;
        let w = 1.0 / tt as f64;
        let mut q = Quadratic::new(CostPart::Cooperation, layout.n);
        let mut terms: Vec<Box<dyn ObjectiveTerm>> = Vec::new();
        if me == self.spec.leader {
            let target = self.target(t);
            for tau in 0..tt {
                for (c, goal) in target.iter().enumerate() {
                    q.add_squared_residual(&[(layout.yt() + tau * layout.p + c, 1.0)], *goal, w);
                }
            }
        } else if let Some(theirs) = layout.copy(self.spec.leader) {
            let e = self.spec.flocking.consensus_exponent as i32;
            for tau in 0..tt {
                for (c, &wc) in self.spec.flocking.consensus_weights.iter().enumerate() {
                    let k = wc * w;
                    let at = tau * layout.p + c;
                    terms.push(Box::new(SmoothTerm {
                        part: CostPart::Cooperation,
                        vars: vec![layout.yt() + at, theirs + at],
                        f: Arc::new(move |v: &[HyperDual64]| (v[0] - v[1]).powi(e) * k),
                    }));
                }
            }
        }
        terms.push(Box::new(q));
        cooperation(terms)
    }

    fn constraints(&self, _me: AgentId, layout: &Layout) -> Vec<IneqRow> {
        collision_rows(layout, &self.spec)
    }
}

/// The solver's pieces for a quadrotor scenario (SI units: every quantity is of order
/// one to twenty).
pub fn setup(s: &Scenario) -> Setup<Quadrotor, 10, 3> {
    let ModelSpec::Quadrotor {
        integrator: integ,
        substeps,
    } = s.model
    else {
        panic!("the quadrotors need the quadrotor model (validated scenarios only)")
    };
    let TaskSpec::Quadrotors(qs) = &s.task else {
        panic!("the quadrotor kind needs the quadrotors task (validated scenarios only)")
    };
    let model = Sampled {
        model: Quadrotor::default(),
        h: s.sampling_time,
        integrator: integrator(integ),
        substeps: substeps as usize,
        scaling: Scaling::identity(),
    };
    let terminal = TerminalKind::Set(Arc::new(TerminalSet {
        design: cached_terminal().terminal,
        theta: Arc::new(|x: &[HyperDual64]| {
            vec![(x[3].cos().powi(2)).recip(), (x[4].cos().powi(2)).recip()]
        }),
    }));
    let r = &qs.reference;
    let spec = |horizon: u32, period: u32| MpcSpec {
        horizon: horizon as usize,
        period: period as usize,
        drop_curvature: true,
        terminal: terminal.clone(),
        u_rest: [0.0, 0.0, model.model.hover_thrust()],
        ..si_spec(
            s,
            [
                &r.state_min,
                &r.state_max,
                &r.input_min,
                &r.input_max,
                &r.output_min,
                &r.output_max,
            ],
            vec![0, 1, 2],
        )
    };
    let f = &qs.flocking;
    let start = s
        .events
        .iter()
        .find(|e| e.kind == EventKind::SwitchTask)
        .map_or(s.steps, |e| e.step);
    let place = s
        .agents
        .iter()
        .enumerate()
        .map(|(k, a)| (a.id, k))
        .collect();
    Setup {
        kind: "quadrotors",
        model,
        spec: spec(s.mpc.horizon, s.mpc.period),
        task: Arc::new(Circle {
            spec: qs.clone(),
            place,
        }),
        settings: settings(s),
        phases: vec![Phase {
            spec: spec(f.horizon, f.period),
            task: Arc::new(Flocking {
                spec: qs.clone(),
                start,
            }),
            settings: SolverSettings {
                sqp_iterations: f.sqp_iterations as usize,
                admm_iterations: f.admm_iterations as usize,
                rho: f.admm_penalty,
                backend: s.mpc.qp_backend,
            },
        }],
    }
}

/// Everything the terminal design depends on; kept with its result, so that a cached
/// design can be checked against the current inputs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TerminalInputs {
    /// The model.
    pub model: Quadrotor,
    /// Sampling time, s (Euler, one step).
    pub h: f64,
    /// Diagonal of the stage cost's `Q`.
    pub q: Vec<f64>,
    /// Diagonal of `R`.
    pub r: Vec<f64>,
    /// `ε` of `Q_ε = Q + εI` (the decrease condition's spare for the nonlinearity).
    pub eps: f64,
    /// Bound on the references' tilt angles, rad.
    pub tilt_max: f64,
    /// Grid points per parameter.
    pub grid: usize,
    /// State bounds `|x| ≤ x_max` and their tightened values on the references.
    pub x_max: Vec<f64>,
    /// Tightened state bounds of the references.
    pub xt_max: Vec<f64>,
    /// Input bounds `u_min ≤ u ≤ u_max`.
    pub u_min: Vec<f64>,
    /// Upper input bounds.
    pub u_max: Vec<f64>,
    /// Tightened input bounds of the references (lower).
    pub ut_min: Vec<f64>,
    /// Tightened input bounds of the references (upper).
    pub ut_max: Vec<f64>,
}

impl TerminalInputs {
    /// The paper's values. The references' thrust is bounded below by 0.05 as in the
    /// paper: the authors' code has −0.05, and with it the input constraint `u₃ ≥ 0`
    /// cannot hold around a reference with negative thrust for any terminal set (the
    /// authors' set size comes from squaring that negative margin).
    pub fn paper() -> Self {
        let pi = std::f64::consts::PI;
        Self {
            model: Quadrotor::default(),
            h: 0.1,
            q: vec![0.5, 0.5, 0.5, 0.375, 0.375, 0.25, 0.25, 0.25, 0.125, 0.125],
            r: vec![0.25, 0.25, 0.005],
            eps: 1e-2,
            tilt_max: 0.75,
            grid: 3,
            x_max: vec![
                21.0,
                21.0,
                21.0,
                pi / 4.0,
                pi / 4.0,
                2.0,
                2.0,
                2.0,
                3.0,
                3.0,
            ],
            xt_max: vec![20.95, 20.95, 20.95, 0.75, 0.75, 1.95, 1.95, 1.95, 2.9, 2.9],
            u_min: vec![-pi / 9.0, -pi / 9.0, 0.0],
            u_max: vec![pi / 9.0, pi / 9.0, 19.62],
            ut_min: vec![-0.3, -0.3, 0.05],
            ut_max: vec![0.3, 0.3, 19.5],
        }
    }

    /// What a scenario's design depends on, with the design choices `eps` and `grid`.
    pub fn of_scenario(s: &Scenario, eps: f64, grid: usize) -> Self {
        let (c, TaskSpec::Quadrotors(q)) = (&s.constraints, &s.task) else {
            panic!("a quadrotor scenario (validated scenarios only)")
        };
        Self {
            model: Quadrotor::default(),
            h: s.sampling_time,
            q: s.cost.state_weights.clone(),
            r: s.cost.input_weights.clone(),
            eps,
            tilt_max: q.reference.state_max[3].max(q.reference.state_max[4]),
            grid,
            x_max: c.state_max.clone(),
            xt_max: q.reference.state_max.clone(),
            u_min: c.input_min.clone(),
            u_max: c.input_max.clone(),
            ut_min: q.reference.input_min.clone(),
            ut_max: q.reference.input_max.clone(),
        }
    }

    /// `θ` of a reference state.
    pub fn theta_of(x: &[f64]) -> Vec<f64> {
        vec![1.0 / x[3].cos().powi(2), 1.0 / x[4].cos().powi(2)]
    }

    /// The parameter grid (including the box's vertices).
    pub fn grid_points(&self) -> Vec<Vec<f64>> {
        let hi = 1.0 / self.tilt_max.cos().powi(2);
        let g = self.grid.max(2);
        let at = |k: usize| 1.0 + (hi - 1.0) * k as f64 / (g - 1) as f64;
        let mut out = Vec::new();
        for a in 0..g {
            for b in 0..g {
                out.push(vec![at(a), at(b)]);
            }
        }
        out
    }

    /// `Q_ε` and `R`.
    pub fn weights(&self) -> (DMatrix<f64>, DMatrix<f64>) {
        let q = DMatrix::from_diagonal(&DVector::from_iterator(
            10,
            self.q.iter().map(|v| v + self.eps),
        ));
        (
            q,
            DMatrix::from_diagonal(&DVector::from_vec(self.r.clone())),
        )
    }

    /// Jacobians of the sampled model at `(x, u)`.
    pub fn jacobians(&self, x: &[f64], u: &[f64]) -> (DMatrix<f64>, DMatrix<f64>) {
        let f = |xd: SVector<Dual64, 10>, ud: SVector<Dual64, 3>| {
            Integrator::Euler.step(&self.model, &xd, &ud, self.h, 1)
        };
        let mut a = DMatrix::zeros(10, 10);
        let mut b = DMatrix::zeros(10, 3);
        for k in 0..13 {
            let xd = SVector::<Dual64, 10>::from_fn(|i, _| {
                Dual64::new(x[i], if i == k { 1.0 } else { 0.0 })
            });
            let ud = SVector::<Dual64, 3>::from_fn(|i, _| {
                Dual64::new(u[i], if i + 10 == k { 1.0 } else { 0.0 })
            });
            let d = f(xd, ud);
            for i in 0..10 {
                if k < 10 {
                    a[(i, k)] = d[i].eps;
                } else {
                    b[(i, k - 10)] = d[i].eps;
                }
            }
        }
        (a, b)
    }

    /// The quasi-LPV family: Jacobians at hover references with tilt angles chosen so that
    /// `θ` is `(1, 1)`, `(2, 1)` and `(1, 2)`; `A` is affine in `θ` by the model's structure
    /// (checked by the tests).
    pub fn lpv(&self) -> Lpv {
        let at = |theta: [f64; 2]| {
            let mut x = vec![0.0; 10];
            x[3] = (1.0 / theta[0].sqrt()).acos();
            x[4] = (1.0 / theta[1].sqrt()).acos();
            self.jacobians(&x, &[0.0, 0.0, self.model.hover_thrust()])
        };
        let (a11, b) = at([1.0, 1.0]);
        let (a21, _) = at([2.0, 1.0]);
        let (a12, _) = at([1.0, 2.0]);
        let (d1, d2) = (&a21 - &a11, &a12 - &a11);
        Lpv {
            a0: &a11 - &d1 - &d2,
            a: vec![d1, d2],
            b,
        }
    }

    /// Constraint rows `c_xᵀx + c_uᵀu ≤ l` of the boxes, with their margins at the
    /// references (bound minus tightened bound).
    pub fn rows(&self) -> Vec<(DVector<f64>, DVector<f64>, f64)> {
        let mut rows = Vec::new();
        for k in 0..10 {
            for s in [1.0, -1.0] {
                let mut cx = DVector::zeros(10);
                cx[k] = s;
                rows.push((cx, DVector::zeros(3), self.x_max[k] - self.xt_max[k]));
            }
        }
        for k in 0..3 {
            let mut cu = DVector::zeros(3);
            cu[k] = 1.0;
            rows.push((
                DVector::zeros(10),
                cu.clone(),
                self.u_max[k] - self.ut_max[k],
            ));
            rows.push((DVector::zeros(10), -cu, self.ut_min[k] - self.u_min[k]));
        }
        rows
    }
}

/// The terminal design as cached beside the scenario: its inputs and its result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CachedTerminal {
    /// What the design was computed from.
    pub inputs: TerminalInputs,
    /// The design.
    pub terminal: Terminal,
}

/// Solve the terminal design for `inputs` (LMIs over the grid, then the set size).
#[cfg(feature = "terminal-design")]
pub fn design_terminal(inputs: &TerminalInputs) -> Result<CachedTerminal, String> {
    let (q_eps, r) = inputs.weights();
    let grid = inputs.grid_points();
    let mut terminal = crate::terminal::design(&inputs.lpv(), &q_eps, &r, &grid)?;
    terminal.alpha = terminal.set_size(&inputs.rows(), &grid);
    Ok(CachedTerminal {
        inputs: inputs.clone(),
        terminal,
    })
}
