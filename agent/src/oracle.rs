//! The centralized oracle: the same problem of all agents stacked and solved by SQP with one
//! QP per outer iteration. Copies of a neighbour's variables are identified with the owner's,
//! so the stacked QP is exactly the one ADMM solves in a distributed way; with enough inner
//! iterations the two must agree. Each agent's Hessian is convexified by its own rule, as
//! in the distributed scheme.

use crate::convexify::Convexifier;
use crate::nlp::Nlp;
use crate::problem::Layout;
use crate::qp::{ClarabelQp, InequalityRows, QpBackend, QpData, QpStatus};
use crate::sparse::Triplets;
use dyncoop_dynamics::Dynamics;
use dyncoop_protocol::AgentId;
use std::collections::BTreeMap;

/// One agent's share of the stacked problem.
pub struct OracleAgent<'a, M, const NX: usize, const NU: usize> {
    /// Agent id.
    pub id: AgentId,
    /// Its NLP at this step.
    pub nlp: &'a Nlp<M, NX, NU>,
    /// Its layout.
    pub layout: &'a Layout,
    /// Its current iterate (copies equal to the owners' values).
    pub w: Vec<f64>,
    /// Its equality multipliers.
    pub lambda: Vec<f64>,
    /// Its inequality multipliers.
    pub nu: Vec<f64>,
    /// Its convexifier.
    pub convexifier: Convexifier,
}

impl<'a, M: Dynamics<NX, NU>, const NX: usize, const NU: usize> OracleAgent<'a, M, NX, NU> {
    /// Agent `id` at the start of a step: iterate `w`, zero multipliers.
    pub fn start(id: AgentId, nlp: &'a Nlp<M, NX, NU>, layout: &'a Layout, w: Vec<f64>) -> Self {
        Self {
            id,
            nlp,
            layout,
            w,
            lambda: vec![0.0; nlp.m_eq()],
            nu: vec![0.0; nlp.m_in()],
            convexifier: Convexifier::default(),
        }
    }
}

/// Run `iterations` SQP iterations of the stacked problem; updates every agent's `w`,
/// `lambda` and `nu`. Returns the QP status of each iteration.
///
/// `allow_drop`: whether the agents' Hessian rule may drop the constraint curvature
/// ([`crate::problem::MpcSpec::drop_curvature`]). The stacked QPs go to Clarabel.
pub fn centralized_sqp<M: Dynamics<NX, NU>, const NX: usize, const NU: usize>(
    agents: &mut [OracleAgent<'_, M, NX, NU>],
    iterations: usize,
    allow_drop: bool,
) -> Vec<QpStatus> {
    let mut qp = InequalityRows::new(ClarabelQp::default());
    centralized_sqp_with(agents, iterations, allow_drop, &mut qp)
}

/// [`centralized_sqp`] with the stacked QPs solved by `qp` (which must take inequality
/// rows). Problems whose QPs are nearly flat in some directions (the quadrotors' thrust)
/// need an exact solver: Clarabel's answer there is accurate to ~1e-4 only.
pub fn centralized_sqp_with<M: Dynamics<NX, NU>, const NX: usize, const NU: usize>(
    agents: &mut [OracleAgent<'_, M, NX, NU>],
    iterations: usize,
    allow_drop: bool,
    qp: &mut dyn QpBackend,
) -> Vec<QpStatus> {
    // Global index of every local index: own variables get their own range, copies map to
    // the owner's blocks.
    let mut offset = BTreeMap::new();
    let mut n = 0;
    for a in agents.iter() {
        offset.insert(a.id, n);
        n += a.layout.own_end();
    }
    let maps: Vec<Vec<usize>> = agents
        .iter()
        .map(|a| {
            let own = a.layout.own_end();
            let mut m: Vec<usize> = (0..own).map(|i| offset[&a.id] + i).collect();
            for c in &a.layout.copies {
                let owner = agents
                    .iter()
                    .find(|b| b.id == c.owner)
                    .expect("copy of an agent in the stack");
                for &k in &c.kinds {
                    let start = offset[&c.owner] + owner.layout.own_range(k).start;
                    m.extend((0..a.layout.block_len(k)).map(|i| start + i));
                }
            }
            m
        })
        .collect();
    let mut statuses = Vec::with_capacity(iterations);
    for _ in 0..iterations {
        let mut p = Triplets::new(n, n);
        let mut q = vec![0.0; n];
        let mut a_eq = Triplets::new(0, n);
        let mut b_eq = Vec::new();
        let mut lb = vec![f64::NEG_INFINITY; n];
        let mut ub = vec![f64::INFINITY; n];
        let mut a_in = Triplets::new(0, n);
        let (mut l_in, mut u_in) = (Vec::new(), Vec::new());
        let mut row_start = Vec::with_capacity(agents.len());
        let mut in_start = Vec::with_capacity(agents.len());
        for (ai, a) in agents.iter_mut().enumerate() {
            let map = &maps[ai];
            let (lin, h, _) =
                a.nlp
                    .linearize_convexified(&a.w, &a.lambda, &a.nu, &mut a.convexifier, allow_drop);
            for k in 0..h.v.len() {
                p.push_sym_upper(map[h.i[k]], map[h.j[k]], h.v[k]);
            }
            for (i, g) in lin.grad.iter().enumerate() {
                q[map[i]] += g;
            }
            let r0 = b_eq.len();
            row_start.push(r0);
            for k in 0..lin.jac.v.len() {
                a_eq.push_unchecked(r0 + lin.jac.i[k], map[lin.jac.j[k]], lin.jac.v[k]);
            }
            b_eq.extend(lin.c.iter().map(|c| -c));
            let r0 = l_in.len();
            in_start.push(r0);
            for k in 0..lin.jac_in.v.len() {
                a_in.push_unchecked(r0 + lin.jac_in.i[k], map[lin.jac_in.j[k]], lin.jac_in.v[k]);
            }
            for (row, g) in a.nlp.ineq_rows.iter().zip(&lin.g) {
                l_in.push(row.lo - g);
                u_in.push(row.hi - g);
            }
            for i in 0..a.layout.own_end() {
                lb[map[i]] = a.nlp.lb[i] - a.w[i];
                ub[map[i]] = a.nlp.ub[i] - a.w[i];
            }
        }
        a_eq.rows = b_eq.len();
        a_in.rows = l_in.len();
        let data = QpData {
            p_upper: p,
            q,
            a_eq,
            b_eq,
            lb,
            ub,
            a_in,
            l_in,
            u_in,
        };
        qp.setup(&data).expect("stacked QP data is consistent");
        let sol = qp.solve();
        statuses.push(sol.status);
        for (ai, a) in agents.iter_mut().enumerate() {
            for (i, &g) in maps[ai].iter().enumerate() {
                a.w[i] += sol.x[g];
            }
            let r0 = row_start[ai];
            let m = a.lambda.len();
            a.lambda.copy_from_slice(&sol.y_eq[r0..r0 + m]);
            let r0 = in_start[ai];
            let m = a.nu.len();
            a.nu.copy_from_slice(&sol.y_in[r0..r0 + m]);
        }
    }
    statuses
}
