//! A local nonlinear program with the structure MPC gives it, and its linearization.
//!
//! Variables are one flat vector `z` (internal units). Equality constraints come in two
//! kinds: sampled-dynamics blocks `z[x_out] − F(x_in, z[u]) − offset = 0` (`x_in` is a
//! variable block or a fixed measurement) and sparse linear rows. Inequalities are bounds
//! on `z` and smooth rows `lo ≤ f(z_S) ≤ hi` over a few variables `S` (pathway walls,
//! collision avoidance). The objective is a sum of [`ObjectiveTerm`]s, each tagged with the cost part it
//! belongs to so runs can report tracking, cooperation and change costs separately.

use crate::convexify::{Convexifier, ConvexifyInfo};
use crate::sparse::Triplets;
use dyncoop_dynamics::{Dynamics, Sampled};
use nalgebra::SVector;
use num_dual::{Dual64, HyperDual64};
use std::sync::Arc;

/// Which part of the paper's objective a term belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
pub enum CostPart {
    /// `J_tr`: stage (and terminal) cost of tracking the artificial reference.
    Tracking,
    /// `W_i`: the cooperation objective.
    Cooperation,
    /// `V_Δ`: penalty on changing the cooperation output.
    Change,
}

/// A smooth objective term over the flat variable vector.
pub trait ObjectiveTerm: Send + Sync {
    /// The cost part this term is reported under.
    fn part(&self) -> CostPart;
    /// Value at `z`.
    fn value(&self, z: &[f64]) -> f64;
    /// `g += ∇ value(z)`.
    fn add_gradient(&self, z: &[f64], g: &mut [f64]);
    /// `H += ∇² value(z)`, upper triangle. The pattern must not depend on `z`.
    fn add_hessian(&self, z: &[f64], h: &mut Triplets);
}

/// `½ zᵀPz + qᵀz + c` with sparse `P` (upper triangle) and sparse `q`.
#[derive(Debug, Clone)]
pub struct Quadratic {
    part: CostPart,
    p_upper: Triplets,
    q: Vec<(usize, f64)>,
    c: f64,
}

impl Quadratic {
    /// An empty (zero) quadratic over `n` variables.
    pub fn new(part: CostPart, n: usize) -> Self {
        Self {
            part,
            p_upper: Triplets::new(n, n),
            q: Vec::new(),
            c: 0.0,
        }
    }

    /// Add `w · (Σ_k a_k z_{i_k} − b)²`.
    pub fn add_squared_residual(&mut self, coeffs: &[(usize, f64)], b: f64, w: f64) {
        for (ka, &(ia, va)) in coeffs.iter().enumerate() {
            for (kb, &(ib, vb)) in coeffs.iter().enumerate().skip(ka) {
                // P = 2w·aaᵀ stored as its upper triangle: each unordered pair once, except
                // that a repeated index (ka ≠ kb, ia = ib) lands twice on one diagonal entry.
                let f = if ka != kb && ia == ib { 2.0 } else { 1.0 };
                self.p_upper.push_sym_upper(ia, ib, f * 2.0 * w * va * vb);
            }
            self.q.push((ia, -2.0 * w * b * va));
        }
        self.c += w * b * b;
    }
}

impl ObjectiveTerm for Quadratic {
    fn part(&self) -> CostPart {
        self.part
    }
    fn value(&self, z: &[f64]) -> f64 {
        let mut v = self.c;
        let t = &self.p_upper;
        for k in 0..t.v.len() {
            let (i, j) = (t.i[k], t.j[k]);
            let f = if i == j { 0.5 } else { 1.0 };
            v += f * t.v[k] * z[i] * z[j];
        }
        v + self.q.iter().map(|&(i, a)| a * z[i]).sum::<f64>()
    }
    fn add_gradient(&self, z: &[f64], g: &mut [f64]) {
        self.p_upper.sym_upper_mul_add(z, g);
        for &(i, a) in &self.q {
            g[i] += a;
        }
    }
    fn add_hessian(&self, _z: &[f64], h: &mut Triplets) {
        h.extend_shifted(&self.p_upper, 0, 0);
    }
}

/// Where the state entering a dynamics block comes from.
#[derive(Debug, Clone, Copy)]
pub enum StateSource<const NX: usize> {
    /// A measured, fixed state (internal units).
    Fixed(SVector<f64, NX>),
    /// The variable block starting at this index.
    Var(usize),
}

/// `z[x_out..x_out+NX] − F(x_in, z[u..u+NU]) − offset = 0`.
#[derive(Debug, Clone, Copy)]
pub struct DynBlock<const NX: usize> {
    /// State entering the step.
    pub x_in: StateSource<NX>,
    /// First index of the input block.
    pub u: usize,
    /// First index of the successor state block.
    pub x_out: usize,
    /// Constant offset (e.g. the 2π of a completed orbit in a periodicity constraint).
    pub offset: [f64; NX],
}

/// `Σ_k a_k z_{i_k} − rhs = 0`.
#[derive(Debug, Clone)]
pub struct LinRow {
    /// Sparse coefficients.
    pub coeffs: Vec<(usize, f64)>,
    /// Right-hand side.
    pub rhs: f64,
}

/// A smooth scalar function of a row's variables, evaluated in hyper-dual numbers so that
/// one evaluation per pair of arguments gives its exact first and second derivatives.
pub type RowFn = Arc<dyn Fn(&[HyperDual64]) -> HyperDual64 + Send + Sync>;

/// `lo ≤ f(z[vars]) ≤ hi` (either side may be infinite).
#[derive(Clone)]
pub struct IneqRow {
    /// The variables `f` takes, in its argument order.
    pub vars: Vec<usize>,
    /// The function.
    pub f: RowFn,
    /// Lower side.
    pub lo: f64,
    /// Upper side.
    pub hi: f64,
}

impl std::fmt::Debug for IneqRow {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IneqRow")
            .field("vars", &self.vars)
            .field("lo", &self.lo)
            .field("hi", &self.hi)
            .finish_non_exhaustive()
    }
}

impl IneqRow {
    /// `f` at `z`.
    pub fn value(&self, z: &[f64]) -> f64 {
        value(&self.vars, &self.f, z)
    }

    /// Value, gradient (per argument) and, if wanted, the upper triangle of the Hessian
    /// (pairs `a ≤ b` in row-major order) at `z`.
    pub fn derivatives(&self, z: &[f64], want_hessian: bool) -> (f64, Vec<f64>, Vec<f64>) {
        derivatives(&self.vars, &self.f, z, want_hessian)
    }
}

/// Several terms reported as one cost part.
pub struct SumTerm {
    /// The cost part.
    pub part: CostPart,
    /// The terms.
    pub terms: Vec<Box<dyn ObjectiveTerm>>,
}

impl ObjectiveTerm for SumTerm {
    fn part(&self) -> CostPart {
        self.part
    }
    fn value(&self, z: &[f64]) -> f64 {
        self.terms.iter().map(|t| t.value(z)).sum()
    }
    fn add_gradient(&self, z: &[f64], g: &mut [f64]) {
        self.terms.iter().for_each(|t| t.add_gradient(z, g))
    }
    fn add_hessian(&self, z: &[f64], h: &mut Triplets) {
        self.terms.iter().for_each(|t| t.add_hessian(z, h))
    }
}

/// A smooth, non-quadratic objective term `f(z[vars])` (e.g. a Pseudo-Huber cost).
#[derive(Clone)]
pub struct SmoothTerm {
    /// The cost part it is reported under.
    pub part: CostPart,
    /// The variables `f` takes, in its argument order.
    pub vars: Vec<usize>,
    /// The function.
    pub f: RowFn,
}

impl ObjectiveTerm for SmoothTerm {
    fn part(&self) -> CostPart {
        self.part
    }
    fn value(&self, z: &[f64]) -> f64 {
        value(&self.vars, &self.f, z)
    }
    fn add_gradient(&self, z: &[f64], g: &mut [f64]) {
        let (_, grad, _) = derivatives(&self.vars, &self.f, z, false);
        for (&i, d) in self.vars.iter().zip(grad) {
            g[i] += d;
        }
    }
    fn add_hessian(&self, z: &[f64], h: &mut Triplets) {
        let (_, _, hess) = derivatives(&self.vars, &self.f, z, true);
        let mut it = hess.into_iter();
        for a in 0..self.vars.len() {
            for b in a..self.vars.len() {
                h.push_sym_upper(self.vars[a], self.vars[b], it.next().unwrap_or(0.0));
            }
        }
    }
}

/// `f(z[vars])`.
fn value(vars: &[usize], f: &RowFn, z: &[f64]) -> f64 {
    let args: Vec<HyperDual64> = vars.iter().map(|&i| HyperDual64::from_re(z[i])).collect();
    f(&args).re
}

/// Value, gradient (per argument) and the upper triangle of the Hessian (pairs `a ≤ b` in
/// row-major order) of `f(z[vars])`: one hyper-dual evaluation per pair, or per argument
/// without the Hessian.
fn derivatives(
    vars: &[usize],
    f: &RowFn,
    z: &[f64],
    want_hessian: bool,
) -> (f64, Vec<f64>, Vec<f64>) {
    let k = vars.len();
    let mut args: Vec<HyperDual64> = vars.iter().map(|&i| HyperDual64::from_re(z[i])).collect();
    if k == 0 {
        return (f(&args).re, Vec::new(), Vec::new());
    }
    let mut value = 0.0;
    let mut grad = vec![0.0; k];
    let mut hess = Vec::with_capacity(if want_hessian { k * (k + 1) / 2 } else { 0 });
    for a in 0..k {
        let last = if want_hessian { k } else { a + 1 };
        for b in a..last {
            // Seed ε₁ on argument a and ε₂ on b; the rest are plain values.
            args[a].eps1 = 1.0;
            args[b].eps2 = 1.0;
            let d = f(&args);
            args[a].eps1 = 0.0;
            args[b].eps2 = 0.0;
            value = d.re;
            if a == b {
                grad[a] = d.eps1;
            }
            if want_hessian {
                hess.push(d.eps1eps2);
            }
        }
    }
    (value, grad, hess)
}

/// One agent's local NLP.
pub struct Nlp<M, const NX: usize, const NU: usize> {
    /// Number of variables.
    pub n: usize,
    /// The sampled model in internal units.
    pub model: Sampled<M, NX, NU>,
    /// Nonlinear dynamics constraints (rows `NX·b .. NX·(b+1)`).
    pub dyn_blocks: Vec<DynBlock<NX>>,
    /// Linear equality rows (after the dynamics rows).
    pub lin_rows: Vec<LinRow>,
    /// Smooth inequality rows.
    pub ineq_rows: Vec<IneqRow>,
    /// Variable lower bounds.
    pub lb: Vec<f64>,
    /// Variable upper bounds.
    pub ub: Vec<f64>,
    /// Objective terms.
    pub terms: Vec<Box<dyn ObjectiveTerm>>,
}

/// Everything one outer (SQP) iteration needs at the current iterate.
#[derive(Debug, Clone)]
pub struct Linearization {
    /// Equality residuals `c(z)`.
    pub c: Vec<f64>,
    /// Jacobian `∂c/∂z`.
    pub jac: Triplets,
    /// Inequality row values `g(z)`.
    pub g: Vec<f64>,
    /// Their Jacobian `∂g/∂z`.
    pub jac_in: Triplets,
    /// Objective gradient.
    pub grad: Vec<f64>,
    /// Objective Hessian (upper triangle); constant for quadratic objectives.
    pub h_cost: Triplets,
    /// `Σ_r λ_r ∇² c_r(z) + Σ_r ν_r ∇² g_r(z)` (upper triangle): curvature of the
    /// constraints.
    pub h_constraints: Triplets,
    /// Whether all multipliers were zero (then `h_constraints` is zero).
    pub multipliers_zero: bool,
    /// Entries of `h_constraints` left at zero by [`Nlp::linearize_deferred`], for
    /// [`Nlp::fill_curvature`]; empty after [`Nlp::linearize`].
    pub pending: Vec<PendingPair>,
}

/// An off-diagonal entry of one dynamics block's curvature that has not been computed:
/// which triplet of `h_constraints` it is, and for which block and argument pair.
#[derive(Debug, Clone, Copy)]
pub struct PendingPair {
    entry: usize,
    block: usize,
    a: usize,
    b: usize,
}

impl<M: Dynamics<NX, NU>, const NX: usize, const NU: usize> Nlp<M, NX, NU> {
    /// Number of equality rows.
    pub fn m_eq(&self) -> usize {
        NX * self.dyn_blocks.len() + self.lin_rows.len()
    }

    fn block_input(&self, b: &DynBlock<NX>, z: &[f64]) -> (SVector<f64, NX>, SVector<f64, NU>) {
        let x = match b.x_in {
            StateSource::Fixed(x) => x,
            StateSource::Var(i) => SVector::from_fn(|k, _| z[i + k]),
        };
        (x, SVector::from_fn(|k, _| z[b.u + k]))
    }

    /// Objective value by cost part: (tracking, cooperation, change).
    pub fn cost_parts(&self, z: &[f64]) -> [f64; 3] {
        let mut out = [0.0; 3];
        for t in &self.terms {
            let k = match t.part() {
                CostPart::Tracking => 0,
                CostPart::Cooperation => 1,
                CostPart::Change => 2,
            };
            out[k] += t.value(z);
        }
        out
    }

    /// Number of inequality rows.
    pub fn m_in(&self) -> usize {
        self.ineq_rows.len()
    }

    /// Linearize at `z` with equality multipliers `lambda` and inequality multipliers `nu`
    /// (convention: Lagrangian `f + λᵀc + νᵀg`, the QP backends' sign).
    pub fn linearize(&self, z: &[f64], lambda: &[f64], nu: &[f64]) -> Linearization {
        self.linearize_with(z, lambda, nu, false)
    }

    /// [`Nlp::linearize`] without the off-diagonal curvature of the dynamics blocks: those
    /// entries are zero and listed in `pending`. They are most of the linearization's
    /// work (a hyper-dual pass per pair of curved arguments), and the convexification
    /// usually drops the curvature on its diagonal alone (every outer iteration of the
    /// satellites but a few), so they are computed only when it asks
    /// ([`Nlp::fill_curvature`]). The rest is [`Nlp::linearize`]'s, bit for bit.
    pub fn linearize_deferred(&self, z: &[f64], lambda: &[f64], nu: &[f64]) -> Linearization {
        self.linearize_with(z, lambda, nu, true)
    }

    /// The linearization at `z` and the convexified Lagrangian Hessian of
    /// [`Convexifier::convexify`], the off-diagonal curvature computed only if the rule
    /// asks for it: what the agents' outer iterations and the centralized oracle both use.
    pub fn linearize_convexified(
        &self,
        z: &[f64],
        lambda: &[f64],
        nu: &[f64],
        convexifier: &mut Convexifier,
        allow_drop: bool,
    ) -> (Linearization, Triplets, ConvexifyInfo) {
        let lin = self.linearize_deferred(z, lambda, nu);
        let (h, info) = convexifier.convexify(
            self.n,
            &lin.h_cost,
            &lin.h_constraints,
            lin.multipliers_zero,
            allow_drop,
            |v| self.fill_curvature(z, lambda, &lin.pending, v),
        );
        (lin, h, info)
    }

    /// Write the curvature entries `pending` (of a [`Nlp::linearize_deferred`] at the same
    /// `z` and `lambda`) into `values`, the values of its `h_constraints`: then they are
    /// what [`Nlp::linearize`] computes, bit for bit.
    pub fn fill_curvature(
        &self,
        z: &[f64],
        lambda: &[f64],
        pending: &[PendingPair],
        values: &mut [f64],
    ) {
        for p in pending {
            let b = &self.dyn_blocks[p.block];
            let (x, u) = self.block_input(b, z);
            let lam = &lambda[NX * p.block..][..NX];
            values[p.entry] = self.curvature_pass(&x, &u, lam, p.a, p.b).0;
        }
    }

    /// `∂²(−λ_bᵀF)/∂a∂b` of one block, and the pass's first-order part in `a`.
    fn curvature_pass(
        &self,
        x: &SVector<f64, NX>,
        u: &SVector<f64, NU>,
        lam: &[f64],
        a: usize,
        b: usize,
    ) -> (f64, [f64; NX]) {
        let (xh, uh) = seeded_hyper(x, u, a, b);
        let d = self.model.step(&xh, &uh);
        let val = -(0..NX).map(|k| lam[k] * d[k].eps1eps2).sum::<f64>();
        (val, std::array::from_fn(|k| d[k].eps1))
    }

    fn linearize_with(&self, z: &[f64], lambda: &[f64], nu: &[f64], defer: bool) -> Linearization {
        let n = self.n;
        let m = self.m_eq();
        let mut c = Vec::with_capacity(m);
        let mut jac = Triplets::new(m, n);
        let mut h_constraints = Triplets::new(n, n);
        let mut pending = Vec::new();
        let multipliers_zero = lambda.iter().chain(nu).all(|&l| l == 0.0);
        let nz = NX + NU;
        // Per block: its free arguments with their columns, and ∂F/∂(argument a).
        let mut cols: Vec<(usize, usize)> = Vec::with_capacity(nz);
        let mut dcol = vec![[0.0; NX]; nz];
        for (bi, b) in self.dyn_blocks.iter().enumerate() {
            let (x, u) = self.block_input(b, z);
            let row0 = NX * bi;
            // Columns of the block's free arguments: the state (if a variable), then u.
            cols.clear();
            cols.extend((0..nz).filter_map(|a| match (a < NX, b.x_in) {
                (true, StateSource::Var(i)) => Some((a, i + a)),
                (true, StateSource::Fixed(_)) => None,
                (false, _) => Some((a, b.u + a - NX)),
            }));
            // Second directional derivatives of φ = −λ_bᵀF (the block's residual curvature),
            // with zero multipliers (t = 0) zero, and so outside the model's nonlinear
            // arguments (most of the quadrotors' pairs, all of the double integrator's).
            // A pass seeded on (a, a) also carries ∂F/∂a, so only the other arguments need
            // a dual pass of their own. F itself comes from a plain pass: the dual numbers'
            // real part divides as a·(1/b), and the residual must be the model's own value,
            // the one the plant integrates.
            let lam = &lambda[row0..row0 + NX];
            let curved = |a: usize| !multipliers_zero && M::nonlinear_arg(a);
            for (ia, &(a, ca)) in cols.iter().enumerate() {
                for &(bb, cb) in &cols[ia..] {
                    let mut val = 0.0;
                    if curved(a) && curved(bb) {
                        if a == bb {
                            (val, dcol[a]) = self.curvature_pass(&x, &u, lam, a, a);
                        } else if defer {
                            pending.push(PendingPair {
                                entry: h_constraints.v.len(),
                                block: bi,
                                a,
                                b: bb,
                            });
                        } else {
                            val = self.curvature_pass(&x, &u, lam, a, bb).0;
                        }
                    }
                    // Pattern is kept even when zero so the QP structure stays fixed.
                    h_constraints.push_sym_upper(ca, cb, val);
                }
            }
            // Forward-mode AD, one direction per remaining argument: exact Jacobian of F.
            for &(a, _) in cols.iter().filter(|&&(a, _)| !curved(a)) {
                let (xd, ud) = seeded_dual(&x, &u, a);
                let d = self.model.step(&xd, &ud);
                dcol[a] = std::array::from_fn(|k| d[k].eps);
            }
            let next = self.model.step(&x, &u);
            for k in 0..NX {
                c.push(z[b.x_out + k] - next[k] - b.offset[k]);
                jac.push(row0 + k, b.x_out + k, 1.0);
            }
            for &(a, col) in &cols {
                for k in 0..NX {
                    jac.push(row0 + k, col, -dcol[a][k]);
                }
            }
        }
        let row0 = NX * self.dyn_blocks.len();
        for (r, row) in self.lin_rows.iter().enumerate() {
            c.push(row.coeffs.iter().map(|&(i, a)| a * z[i]).sum::<f64>() - row.rhs);
            for &(i, a) in &row.coeffs {
                jac.push(row0 + r, i, a);
            }
        }
        let mut g = Vec::with_capacity(self.m_in());
        let mut jac_in = Triplets::new(self.m_in(), n);
        for (r, row) in self.ineq_rows.iter().enumerate() {
            let (value, grad, hess) = row.derivatives(z, !multipliers_zero);
            g.push(value);
            for (&i, &d) in row.vars.iter().zip(&grad) {
                jac_in.push(r, i, d);
            }
            let mut h = hess.iter();
            for a in 0..row.vars.len() {
                for b in a..row.vars.len() {
                    let v = h.next().map_or(0.0, |d| nu[r] * d);
                    h_constraints.push_sym_upper(row.vars[a], row.vars[b], v);
                }
            }
        }
        let mut grad = vec![0.0; n];
        let mut h_cost = Triplets::new(n, n);
        for t in &self.terms {
            t.add_gradient(z, &mut grad);
            t.add_hessian(z, &mut h_cost);
        }
        Linearization {
            c,
            jac,
            g,
            jac_in,
            grad,
            h_cost,
            h_constraints,
            multipliers_zero,
            pending,
        }
    }
}

fn seeded_dual<const NX: usize, const NU: usize>(
    x: &SVector<f64, NX>,
    u: &SVector<f64, NU>,
    a: usize,
) -> (SVector<Dual64, NX>, SVector<Dual64, NU>) {
    let xd = SVector::from_fn(|k, _| Dual64::new(x[k], if k == a { 1.0 } else { 0.0 }));
    let ud = SVector::from_fn(|k, _| Dual64::new(u[k], if k + NX == a { 1.0 } else { 0.0 }));
    (xd, ud)
}

fn seeded_hyper<const NX: usize, const NU: usize>(
    x: &SVector<f64, NX>,
    u: &SVector<f64, NU>,
    a: usize,
    b: usize,
) -> (SVector<HyperDual64, NX>, SVector<HyperDual64, NU>) {
    let seed = |idx: usize, v: f64| {
        HyperDual64::new(
            v,
            if idx == a { 1.0 } else { 0.0 },
            if idx == b { 1.0 } else { 0.0 },
            0.0,
        )
    };
    (
        SVector::from_fn(|k, _| seed(k, x[k])),
        SVector::from_fn(|k, _| seed(k + NX, u[k])),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use dyncoop_dynamics::{Integrator, Satellite, Scaling};
    use nalgebra::SMatrix;
    use num_dual::{hessian, jacobian, Dual2SVec64, DualSVec64};

    /// Two satellite blocks: `x1 = F(x0, u0)` from a fixed state, `x2 = F(x1, u1)`, with
    /// `z = [x1, u0, x2, u1]` in internal units.
    fn two_blocks() -> (Nlp<Satellite, 4, 2>, Vec<f64>) {
        let sat = Satellite::default();
        let r0 = sat.circular_radius(47.0 * 120.0);
        let scaling = Scaling {
            x_offset: [r0, 0.0, 0.0, 0.0],
            x_scale: [1e3, 1.0, 1.0, 1e-6],
            u_scale: [0.1, 0.1],
        };
        let model = Sampled {
            model: sat,
            h: 120.0,
            integrator: Integrator::Rk4,
            substeps: 1,
            scaling,
        };
        let x0 = scaling.state_from_si(&SVector::from([r0 + 500.0, 0.3, 0.1, 1.1141e-3]));
        let z = vec![
            0.6, 0.43, -0.2, 1114.3, 0.5, -1.2, 0.9, 0.56, 0.3, 1113.8, -0.7, 2.0,
        ];
        let n = z.len();
        let block = |x_in, u, x_out| DynBlock {
            x_in,
            u,
            x_out,
            offset: [0.0; 4],
        };
        let nlp = Nlp {
            n,
            model,
            dyn_blocks: vec![
                block(StateSource::Fixed(x0), 4, 0),
                block(StateSource::Var(0), 10, 6),
            ],
            lin_rows: Vec::new(),
            ineq_rows: Vec::new(),
            lb: vec![f64::NEG_INFINITY; n],
            ub: vec![f64::INFINITY; n],
            terms: Vec::new(),
        };
        (nlp, z)
    }

    fn dense(t: &Triplets, symmetric: bool) -> Vec<Vec<f64>> {
        let mut d = vec![vec![0.0; t.cols]; t.rows];
        for k in 0..t.v.len() {
            d[t.i[k]][t.j[k]] += t.v[k];
            if symmetric && t.i[k] != t.j[k] {
                d[t.j[k]][t.i[k]] += t.v[k];
            }
        }
        d
    }

    fn max_abs(m: &[Vec<f64>]) -> f64 {
        m.iter().flatten().fold(0.0, |a, v| a.max(v.abs()))
    }

    /// The equality Jacobian and the multiplier-weighted curvature of the dynamics, against
    /// num-dual's own `jacobian` and `hessian` of one sampling step (other seeding, other
    /// number types), with multipliers and without. Both compute the same derivatives in
    /// a different order of operations, so they agree to rounding: each entry to 1e-10 of
    /// itself plus 1e-14 of the largest (the curvature's entries span many orders of
    /// magnitude in these units, so a wrong seed among the small ones must not hide under
    /// the large ones). The residual is the model's own f64 value, bit for bit, and the
    /// triplet pattern is the same with and without multipliers (the QP caches it).
    #[test]
    fn linearization_matches_independent_derivatives_works() {
        let (nlp, z) = two_blocks();
        let lambda = [0.3, -1.1, 0.7, 2.5e-3, -0.4, 0.9, 1.3, -2.0e-3];
        // (argument-vector builder, columns of the block's arguments in z).
        let args = |b: usize| -> (SVector<f64, 6>, Vec<Option<usize>>) {
            let blk = &nlp.dyn_blocks[b];
            let (x, u) = nlp.block_input(blk, &z);
            let cols = (0..6)
                .map(|a| match (a < 4, blk.x_in) {
                    (true, StateSource::Var(i)) => Some(i + a),
                    (true, StateSource::Fixed(_)) => None,
                    (false, _) => Some(blk.u + a - 4),
                })
                .collect();
            (
                SVector::from_fn(|a, _| if a < 4 { x[a] } else { u[a - 4] }),
                cols,
            )
        };
        let step_of = |v: &SVector<DualSVec64<6>, 6>| {
            let x = SVector::from_fn(|k, _| v[k]);
            let u = SVector::from_fn(|k, _| v[4 + k]);
            nlp.model.step(&x, &u)
        };
        let mut patterns = Vec::new();
        for lam in [&lambda[..], &[0.0; 8][..]] {
            let lin = nlp.linearize(&z, lam, &[]);
            patterns.push((
                (lin.jac.i.clone(), lin.jac.j.clone()),
                (lin.h_constraints.i.clone(), lin.h_constraints.j.clone()),
            ));
            assert_eq!(lin.multipliers_zero, lam.iter().all(|&l| l == 0.0));
            let jac = dense(&lin.jac, false);
            let hc = dense(&lin.h_constraints, true);
            let mut want_jac = vec![vec![0.0; nlp.n]; 8];
            let mut want_h = vec![vec![0.0; nlp.n]; nlp.n];
            for b in 0..2 {
                let (v, cols) = args(b);
                let (_, j): (SVector<f64, 4>, SMatrix<f64, 4, 6>) = jacobian(|v| step_of(&v), &v);
                let blk = &nlp.dyn_blocks[b];
                let (x, u) = nlp.block_input(blk, &z);
                let f = nlp.model.step(&x, &u);
                for k in 0..4 {
                    assert_eq!(lin.c[4 * b + k], z[blk.x_out + k] - f[k]);
                    want_jac[4 * b + k][blk.x_out + k] = 1.0;
                    for (a, c) in cols.iter().enumerate() {
                        if let Some(c) = c {
                            want_jac[4 * b + k][*c] -= j[(k, a)];
                        }
                    }
                }
                let l = SVector::<f64, 4>::from_fn(|k, _| lam[4 * b + k]);
                let (_, _, h) = hessian(
                    |v: SVector<Dual2SVec64<6>, 6>| {
                        let x = SVector::from_fn(|k, _| v[k]);
                        let u = SVector::from_fn(|k, _| v[4 + k]);
                        let f = nlp.model.step(&x, &u);
                        -(0..4).fold(Dual2SVec64::from_re(0.0), |s, k| s + f[k] * l[k])
                    },
                    &v,
                );
                for (a, ca) in cols.iter().enumerate() {
                    for (bb, cb) in cols.iter().enumerate() {
                        if let (Some(ca), Some(cb)) = (ca, cb) {
                            want_h[*ca][*cb] += h[(a, bb)];
                        }
                    }
                }
            }
            for (got, want, what) in [(&jac, &want_jac, "Jacobian"), (&hc, &want_h, "curvature")] {
                let floor = 1e-14 * max_abs(want);
                for (i, (g, w)) in got.iter().zip(want.iter()).enumerate() {
                    for (k, (g, w)) in g.iter().zip(w).enumerate() {
                        let tol = 1e-10 * w.abs() + floor;
                        assert!(
                            (g - w).abs() <= tol,
                            "{what} ({i},{k}): {g} vs {w} (λ = {lam:?})"
                        );
                    }
                }
            }
            if lin.multipliers_zero {
                assert_eq!(max_abs(&hc), 0.0);
            }
        }
        assert!(
            patterns[0] == patterns[1],
            "the pattern depends on the multipliers"
        );
    }

    /// The deferred linearization is the complete one with exactly the off-diagonal
    /// curvature of the blocks left at zero, and filling it in gives the complete one bit
    /// for bit; with zero multipliers nothing is deferred.
    #[test]
    fn deferred_curvature_fills_to_the_complete_linearization_works() {
        let (nlp, z) = two_blocks();
        let lambda = [0.3, -1.1, 0.7, 2.5e-3, -0.4, 0.9, 1.3, -2.0e-3];
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let full = nlp.linearize(&z, &lambda, &[]);
        let mut lazy = nlp.linearize_deferred(&z, &lambda, &[]);
        assert!(full.pending.is_empty());
        assert_eq!(bits(&lazy.c), bits(&full.c));
        assert_eq!((&lazy.jac.i, &lazy.jac.j), (&full.jac.i, &full.jac.j));
        assert_eq!(bits(&lazy.jac.v), bits(&full.jac.v));
        let h = &lazy.h_constraints;
        assert_eq!((&h.i, &h.j), (&full.h_constraints.i, &full.h_constraints.j));
        let off: Vec<usize> = (0..h.v.len()).filter(|&k| h.i[k] != h.j[k]).collect();
        // Block 0 has the two thrusts as curved arguments, block 1 also three of its state.
        let mut entries: Vec<usize> = lazy.pending.iter().map(|p| p.entry).collect();
        entries.sort_unstable();
        assert_eq!(entries.len(), 1 + 10);
        for k in 0..h.v.len() {
            if entries.binary_search(&k).is_ok() {
                assert_eq!(h.v[k], 0.0);
                assert!(off.contains(&k), "entry {k} is on the diagonal");
            } else {
                assert_eq!(h.v[k].to_bits(), full.h_constraints.v[k].to_bits());
            }
        }
        assert!(off.iter().any(|&k| full.h_constraints.v[k] != 0.0));
        nlp.fill_curvature(&z, &lambda, &lazy.pending, &mut lazy.h_constraints.v);
        assert_eq!(bits(&lazy.h_constraints.v), bits(&full.h_constraints.v));
        assert!(nlp
            .linearize_deferred(&z, &[0.0; 8], &[])
            .pending
            .is_empty());
    }
}
