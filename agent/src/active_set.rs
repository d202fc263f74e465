//! A warm-started primal active-set QP backend with a proximal method of multipliers for
//! the equality rows, over a sparse KKT system whose pattern never changes.
//!
//! The problem is [`QpData`]'s `min ½xᵀPx + qᵀx, A x = b, lb ≤ x ≤ ub` with `P ≻ 0` (the
//! ADMM proximal term makes every local QP strongly convex), except on the slack variables
//! of inequality rows ([`crate::qp::InequalityRows`]), which have no cost and appear in
//! one row each; the KKT ordering puts each right after its row (`Core::ordering`). It is first reduced by the same
//! presolve as the Clarabel backend (fixed variables and singleton rows).
//!
//! **Why multipliers for the equalities.** The end satellites' optima are degenerate
//! vertices: nearly all thrust bounds are active and the rest are pinned by the terminal
//! conditions, so a working set of bounds plus equality rows is easily (nearly) linearly
//! dependent, and every exact active-set method then has to detect and repair dependence
//! in finite precision (an earlier Goldfarb–Idnani version of this backend failed exactly
//! there on the paper's horizon). Here the equalities are instead handled by the proximal
//! method of multipliers (as in QPALM and PIQP): for a multiplier estimate `ŷ` the inner
//! problem
//!
//! `min ½xᵀPx + qᵀx + ŷᵀ(Ax − b) + ½‖Ax − b‖²_{M⁻¹}, lb ≤ x ≤ ub`
//!
//! has bounds only and a positive definite Hessian, so *every* working set is admissible
//! and the primal active-set method on it cannot meet dependence. Its solution gives
//! `y = ŷ + M⁻¹(Ax − b)`; the outer loop sets `ŷ ← y` (Anderson-extrapolated while the
//! working set stays the same) and goes on past certification until `Ax − b` is at
//! round-off, because the objective prices it with multipliers of up to ~1e6. With a fixed
//! working set the outer loop is iterative refinement of the regularized KKT system toward
//! the exact one, so on a well-posed set it converges in a few back-substitutions; on a
//! degenerate one it moves the multipliers until a bound is released or added. The penalty
//! adapts: it is divided by 100 when an update gains less than 10×, and multiplied back
//! when a working set's factors cannot be refined at it.
//!
//! **Why it is fast here.** Inside ADMM only `q` changes, and the optimal working set
//! mostly stays the same. So a solve first tries the working set it has: the exact KKT
//! point of that set, by iterative refinement of the *unregularized* system from the
//! previous solution with the regularized factors (`Core::same_set_solve`), is 0.7–0.9
//! back-substitutions on average (a settled consensus needs none), and when its bounds and
//! multiplier signs hold it is the answer (98 % of the paper's satellite QPs). Only
//! otherwise does the method of multipliers above run. Across outer iterations the matrices change but the working set,
//! the multipliers and the penalty are kept; across steps the caller shifts the working
//! set by one stage.
//!
//! **Working-set changes at one back-substitution.** Where the working set does change (the
//! five satellites' middle agents in their opening phase: about 90 changes in the first
//! QP of an outer iteration), the inner method's right-hand side depends on the working
//! set only through the fixed variables' values, and affinely, so `K₀⁻¹ r` is solved once
//! per multiplier estimate and kept up to date through the changes (`Core::step_solve`).
//! A step is then only the border's combination, unrefined: it only has to find its
//! blocking bound. A step that is not blocked is refined before its multipliers decide
//! anything, except a drop of a multiplier that is wrong by far more than an unrefined
//! step's error; steps that run straight back into the bound just freed are refined, and
//! a variable fixed twice in one inner solve makes every later step of that solve refined,
//! so the method keeps the termination of its exact form.
//!
//! **Linear algebra.** `K₀ = [P̃ Ãᵀ; Ã −μI]` is the equilibrated, regularized KKT matrix
//! with the working set `W₀` of the last factorization eliminated (rows and columns of
//! fixed variables replaced by identity rows), factored by QDLDL. `μ` is the penalty `M` in
//! equilibrated units; it also makes `K₀` quasi-definite (so any symmetric ordering
//! factors) as long as every free variable has curvature; a free slack has none, and its
//! zero diagonal is safe only after its row, which the ordering ensures. Its pattern is the same for every working set, so the ordering and symbolic
//! analysis are reused and only the numbers are refactored. Changes of the working set
//! since `W₀` are a border `[K₀ V; Vᵀ D]` solved through a small dense Schur complement;
//! when the border grows past [`MAX_BORDER`] the matrix is refactored.

use crate::ldl_solve::LdlSolve;
use crate::qp::{
    bound_scale, validate, ClarabelQp, PresolveCaches, Presolved, QpBackend, QpData, QpSetupError,
    QpSolution, QpStatus, QpWork,
};
use clarabel::algebra::CscMatrix;
use clarabel::qdldl::{QDLDLFactorisation, QDLDLSettingsBuilder};
use nalgebra::DMatrix;

/// Border size at which `K₀` is refactored with the current working set.
pub const MAX_BORDER: usize = 40;
/// Initial penalty of the equality rows (`μ`, in the equilibrated KKT matrix's units). The
/// multipliers' error shrinks by about `μ/(μ + σ)` per outer iteration for a curvature `σ`
/// of the dual, and at degenerate vertices `σ` can be tiny: a solve whose residual does not
/// fall by [`MIN_PROGRESS`] per outer iteration divides `μ` by [`PENALTY_STEP`], down to
/// [`MIN_PENALTY`]. A working set whose factors cannot be refined at a small `μ` (a
/// (nearly) dependent one) multiplies it by the same step again, up to [`PENALTY`].
const PENALTY: f64 = 1e-8;
const PENALTY_STEP: f64 = 100.0;
const MIN_PENALTY: f64 = 1e-14;
const MIN_PROGRESS: f64 = 0.1;
/// A bound is violated beyond this fraction of its scale (half-width, at most 1).
const TOL_PRIMAL: f64 = 1e-9;
/// A multiplier has the wrong sign beyond this fraction of `1 + ‖q‖∞`.
const TOL_DUAL: f64 = 1e-10;
/// How many times [`TOL_DUAL`] a multiplier of an unrefined inner step must be wrong by
/// to be dropped without refining the step first (the unrefined solves' relative error
/// is 1e-7..1e-5).
const CLEAR_DROP: f64 = 1e4;
/// Refinement stops at this relative residual of the (regularized) KKT system. The
/// multiplier loop's solves only steer the working set (ratio tests, multiplier signs);
/// its answer is certified against the exact KKT conditions, and polished by the outer
/// iterations, separately. (1e-14 cost a quarter more back-substitutions per change.)
const TOL_REFINE: f64 = 1e-10;
/// A solve whose refinement stalls above this relative residual fails (the answer is
/// certified separately against the KKT conditions at the end, see [`TOL_KKT`]).
const TOL_ACCEPT: f64 = 1e-8;
/// Refinement steps before a KKT solve is declared inaccurate.
const MAX_REFINE: usize = 6;
/// A solution is returned only if its equality residual and stationarity error are below
/// this, relative to the size of the terms (the acceptance bound is 1e-9).
pub const TOL_KKT: f64 = 1e-10;
/// Relative equality residual at which the multiplier loop stops: the residual is priced by
/// multipliers of up to ~1e6 in the objective, so it is driven to round-off.
const TOL_EQ: f64 = 1e-16;
/// The same-working-set solve stops refining at these relative stationarity and equality
/// residuals. Stationarity: a few units above the round-off floor seen on the satellites'
/// QPs (3e-15), where a further correction costs a back-substitution and gains nothing;
/// inside ADMM the previous solution often meets it already (a consensus that has
/// settled). Equality: ten ulps of the rows' size. At 1e-16 (the multiplier loop's
/// [`TOL_EQ`]) half of the satellites' same-set QPs paid a second correction for the last
/// digit and a third of those stalled at the floor anyway. An inequality row's slack sees
/// this residual as a bound violation, which is why [`crate::qp::InequalityRows`] scales
/// narrow rows by their width.
const TOL_STAT_DONE: f64 = 1e-14;
const TOL_EQ_DONE: f64 = 1e-15;
/// Below this relative residual a slow outer iteration means round-off, not a small `μ`.
const TOL_EQ_FLOOR: f64 = 1e-13;
/// A same-set residual within this factor of the floor its setup stalled at is at the floor.
const FLOOR_SLACK: f64 = 2.0;
/// The floor remembered is at most this factor above the targets.
const FLOOR_CAP: f64 = 100.0;
/// Multiplier updates at most; a solve still certified there is returned.
const MAX_OUTER: u32 = 60;

/// Variable status: at its lower bound, free, or at its upper bound.
pub type Status = i8;
const LOWER: Status = -1;
const FREE: Status = 0;
const UPPER: Status = 1;

/// Column-compressed sparse matrix (rows sorted within each column).
#[derive(Debug, Clone, Default)]
struct Csc {
    colptr: Vec<usize>,
    rowval: Vec<usize>,
    nzval: Vec<f64>,
}

impl Csc {
    fn from_clarabel(m: CscMatrix<f64>) -> Self {
        Self::new(m.colptr, m.rowval, m.nzval)
    }
    fn new(colptr: Vec<usize>, rowval: Vec<usize>, nzval: Vec<f64>) -> Self {
        Csc {
            colptr,
            rowval,
            nzval,
        }
    }
    fn cols(&self) -> usize {
        self.colptr.len() - 1
    }
    fn col(&self, j: usize) -> impl Iterator<Item = (usize, f64)> + '_ {
        (self.colptr[j]..self.colptr[j + 1]).map(move |p| (self.rowval[p], self.nzval[p]))
    }
    /// `y += M x`.
    fn mul_add(&self, x: &[f64], y: &mut [f64]) {
        for j in 0..self.cols() {
            let xj = x[j];
            if xj != 0.0 {
                for (i, v) in self.col(j) {
                    y[i] += v * xj;
                }
            }
        }
    }
    /// `(Mᵀ y)_j`.
    fn col_dot(&self, j: usize, y: &[f64]) -> f64 {
        self.col(j).map(|(i, v)| v * y[i]).sum()
    }
}

/// One change of the working set since the last factorization.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Item {
    /// Free in `K₀`, fixed now: a constraint row `x̂_j = 0` with a new multiplier.
    Fix(usize),
    /// Fixed in `K₀`, free now: a new unknown `ξ` for the variable's value.
    Release(usize),
}

/// The reduced problem's data and the solver state.
#[derive(Default)]
struct Core {
    n: usize,
    m: usize,
    /// Full symmetric `P` (both triangles).
    p: Csc,
    /// `A` by columns (`m × n`).
    a: Csc,
    b: Vec<f64>,
    lb: Vec<f64>,
    ub: Vec<f64>,
    q: Vec<f64>,
    /// Bound scale per variable (half-width capped at 1).
    scale: Vec<f64>,

    /// KKT pattern (upper triangle, order `n + m`) and the source of each entry.
    kkt: Option<CscMatrix<f64>>,
    /// Per KKT entry: `(row, col)` in the KKT and where its value comes from.
    kkt_src: Vec<KktSrc>,
    kkt_vals: Vec<f64>,
    all_idx: Vec<usize>,
    /// Ruiz equilibration of the KKT matrix: `K₀` is factored as `D K₀ D`.
    equil: Vec<f64>,
    /// The penalty `μ` of the equality rows in equilibrated units, and `M` per row in the
    /// problem's units (`μ / d_r²`).
    pen: f64,
    m_reg: Vec<f64>,
    fact: Option<QDLDLFactorisation<f64>>,
    /// `fact`'s factors with the equilibration folded in, laid out for the solves.
    ldl: LdlSolve,
    /// Working set at the factorization (only free/fixed matters).
    st0: Vec<Status>,

    /// Current working set.
    st: Vec<Status>,
    items: Vec<Item>,
    /// The border column `V` of each item (KKT coordinates), kept so solves need not
    /// rebuild it.
    v: Vec<Vec<(usize, f64)>>,
    /// `K₀⁻¹ V` per item.
    z: Vec<Vec<f64>>,
    /// Schur complement `D − Vᵀ K₀⁻¹ V`.
    s: DMatrix<f64>,
    s_lu: Option<nalgebra::LU<f64, nalgebra::Dyn, nalgebra::Dyn>>,

    x: Vec<f64>,
    y: Vec<f64>,
    /// Signed bound multipliers `z` (not the penalty): `Px + q + Aᵀy + z = 0`; `z ≥ 0` at
    /// upper, `≤ 0` at lower.
    mu: Vec<f64>,
    /// Active-set changes and multiplier updates of the last solve.
    changes: u32,
    outer: u32,
    /// The last point of this solve that passed [`Core::certify`]: point, multipliers,
    /// working set.
    certified: Option<(Vec<f64>, Vec<f64>, Vec<Status>)>,
    factorizations: u32,
    k0_solves: u64,
    work: Vec<f64>,
    /// The border part of [`Core::kkt_solve_once`]'s right-hand side.
    work_border: Vec<f64>,
    scratch: Scratch,
    refine: RefineScratch,
    fresh: FreshScratch,
    /// [`Core::inner`]'s point before each solve.
    x_prev: Vec<f64>,
    /// [`Core::inner_from`]'s flags of the variables it has fixed.
    fixed_in_call: Vec<bool>,
    /// `K₀⁻¹ r` for the right-hand side `r` of [`Core::fresh_rhs`] at the current
    /// working set and `ŷ` (see [`Core::inner_from`]), kept up to date through its
    /// changes; valid while `step_at` is the factorization count.
    step_s: Vec<f64>,
    step_at: Option<u32>,
    /// Pattern of the last setup's `P` upper triangle, and for each entry of the full `P`
    /// its index there.
    p_upper_pattern: (Vec<usize>, Vec<usize>),
    p_src: Vec<usize>,
    /// Whether `equil` may start the next setup's equilibration.
    equil_warm: bool,
    /// The scratch residual is the exact residual of the current point, working set and
    /// `carry_q` (set by a certified same-set solve; any other change of the point, the
    /// working set or the data clears it).
    carry: bool,
    carry_q: Vec<f64>,
    /// Relative stationarity and equality residuals at which the last same-set solve of
    /// this setup stalled above the targets (zero if none did): see
    /// [`Core::same_set_solve`].
    floor: (f64, f64),
}

/// The largest entries of a KKT residual ([`Core::exact_residual`]) and the sizes of
/// the terms they are measured against.
struct Residual {
    /// Stationarity on the free variables, and the largest term of `Px + q` or `Aᵀy`.
    stat: f64,
    scale: f64,
    /// Equality residual, and the largest of `1`, `|b|`, `|Ax|`.
    eq: f64,
    bscale: f64,
}

impl Residual {
    /// Whether the point passes the KKT certificate ([`TOL_KKT`]).
    fn certified(&self) -> bool {
        self.stat <= TOL_KKT * self.scale && self.eq <= TOL_KKT * self.bscale
    }
}

/// Work vectors of [`Core::same_set_solve`] and [`Core::exact_residual`], kept so that a
/// solve allocates nothing.
#[derive(Default)]
struct Scratch {
    x0: Vec<f64>,
    y0: Vec<f64>,
    g: Vec<f64>,
    aty: Vec<f64>,
    rx: Vec<f64>,
    dx: Vec<f64>,
    ax: Vec<f64>,
    ry: Vec<f64>,
    dy: Vec<f64>,
}

impl Scratch {
    fn resize(&mut self, n: usize, m: usize) {
        for v in [
            &mut self.x0,
            &mut self.g,
            &mut self.aty,
            &mut self.rx,
            &mut self.dx,
        ] {
            v.resize(n, 0.0);
        }
        for v in [&mut self.y0, &mut self.ax, &mut self.ry, &mut self.dy] {
            v.resize(m, 0.0);
        }
    }
}

/// Work vectors of [`Core::kkt_solve_refined`], kept (with [`FreshScratch`] and
/// `Core::x_prev`) so that the multiplier loop calls the allocator eleven times fewer per
/// working set it visits. Each is written in full before it is read.
#[derive(Default)]
struct RefineScratch {
    ddx: Vec<f64>,
    dy: Vec<f64>,
    prev_dx: Vec<f64>,
    prev_y: Vec<f64>,
    res_x: Vec<f64>,
    res_y: Vec<f64>,
}

/// The right-hand side [`Core::fresh_rhs`] builds; `x_fix` and `px` are zeroed first,
/// `rx` and `ry` written in full.
#[derive(Default)]
struct FreshScratch {
    x_fix: Vec<f64>,
    px: Vec<f64>,
    rx: Vec<f64>,
    ry: Vec<f64>,
}

#[derive(Debug, Clone, Copy)]
enum KktSrc {
    /// `P` entry at nz index `k` of `p`, between variables `i ≤ j`.
    P { i: usize, j: usize, k: usize },
    /// `A` entry at nz index `k`, column (variable) `c`.
    A { c: usize, k: usize },
    /// `−μ` on the equality block.
    Reg,
}

/// Why a solve could not finish.
#[derive(Debug)]
enum Fail {
    Numerical(&'static str),
    MaxIter,
}

impl Core {
    fn nk(&self) -> usize {
        self.n + self.m
    }

    /// Build the reduced data and the KKT pattern (reusing the symbolic factorization
    /// when the pattern is the one of the previous setup).
    fn load(
        &mut self,
        p_upper: CscMatrix<f64>,
        a: CscMatrix<f64>,
        b: Vec<f64>,
        lb: Vec<f64>,
        ub: Vec<f64>,
    ) {
        let n = lb.len();
        let m = b.len();
        self.carry = false;
        self.floor = (0.0, 0.0);
        // The pattern is the same from setup to setup (it changes when the Lagrangian
        // Hessian first gets constraint curvature, and where presolve eliminates other
        // rows): then only the values are copied. The pattern work was half a setup.
        let same_pattern = n == self.n
            && m == self.m
            && self.kkt.is_some()
            && self.p_upper_pattern.0 == p_upper.colptr
            && self.p_upper_pattern.1 == p_upper.rowval
            && self.a.colptr == a.colptr
            && self.a.rowval == a.rowval;
        if same_pattern {
            for (v, &src) in self.p.nzval.iter_mut().zip(&self.p_src) {
                *v = p_upper.nzval[src];
            }
            self.a.nzval = a.nzval;
        } else {
            self.build_pattern(p_upper, a, n, m);
        }
        self.scale = (0..n).map(|k| bound_scale(lb[k], ub[k])).collect();
        self.n = n;
        self.m = m;
        self.b = b;
        self.lb = lb;
        self.ub = ub;
        // A new linearization's step starts at zero; its multipliers are the last ones.
        self.x = vec![0.0; n];
        if self.y.len() != m {
            self.y = vec![0.0; m];
        }
        self.mu = vec![0.0; n];
        self.work = vec![0.0; n + m];
        self.equilibrate();
        if self.st.len() != n {
            self.st = vec![FREE; n];
        }
        // A warm working set must name bounds that exist.
        for k in 0..n {
            if (self.st[k] == UPPER && !self.ub[k].is_finite())
                || (self.st[k] == LOWER && !self.lb[k].is_finite())
            {
                self.st[k] = FREE;
            }
        }
    }

    /// The full symmetric `P`, `A`, and the KKT pattern with the source of each entry.
    fn build_pattern(&mut self, p_upper: CscMatrix<f64>, a: CscMatrix<f64>, n: usize, m: usize) {
        // Full symmetric P from its upper triangle; each entry remembers its source.
        let mut t: Vec<(usize, usize, usize)> = Vec::with_capacity(2 * p_upper.nzval.len());
        for j in 0..p_upper.n {
            for p in p_upper.colptr[j]..p_upper.colptr[j + 1] {
                let i = p_upper.rowval[p];
                t.push((j, i, p));
                if i != j {
                    t.push((i, j, p));
                }
            }
        }
        t.sort_by_key(|&(c, r, _)| (c, r));
        let mut pcolptr = vec![0usize; n + 1];
        for &(c, _, _) in &t {
            pcolptr[c + 1] += 1;
        }
        for c in 0..n {
            pcolptr[c + 1] += pcolptr[c];
        }
        self.p_src = t.iter().map(|&(_, _, src)| src).collect();
        let p = Csc::new(
            pcolptr,
            t.iter().map(|&(_, r, _)| r).collect(),
            t.iter().map(|&(_, _, src)| p_upper.nzval[src]).collect(),
        );
        self.p_upper_pattern = (p_upper.colptr, p_upper.rowval);
        let a = Csc::from_clarabel(a);
        // KKT upper triangle: P's upper part, Aᵀ in the (x, y) block, −μ on the y diagonal.
        let mut e: Vec<(usize, usize, KktSrc)> =
            Vec::with_capacity(p.nzval.len() + a.nzval.len() + m);
        for j in 0..n {
            for k in p.colptr[j]..p.colptr[j + 1] {
                let i = p.rowval[k];
                if i <= j {
                    e.push((j, i, KktSrc::P { i, j, k }));
                }
            }
        }
        for c in 0..n {
            for k in a.colptr[c]..a.colptr[c + 1] {
                e.push((n + a.rowval[k], c, KktSrc::A { c, k }));
            }
        }
        for r in 0..m {
            e.push((n + r, n + r, KktSrc::Reg));
        }
        e.sort_by_key(|&(col, row, _)| (col, row));
        let nk = n + m;
        let mut colptr = vec![0usize; nk + 1];
        for &(col, _, _) in &e {
            colptr[col + 1] += 1;
        }
        for c in 0..nk {
            colptr[c + 1] += colptr[c];
        }
        let rowval: Vec<usize> = e.iter().map(|&(_, r, _)| r).collect();
        let same = match (&self.kkt, &self.fact) {
            // The pivot signs (variables +, rows −) are fixed at the first factorization.
            (Some(old), Some(_)) => {
                n == self.n && m == self.m && old.colptr == colptr && old.rowval == rowval
            }
            _ => false,
        };
        if !same {
            self.fact = None;
        }
        self.kkt_src = e.iter().map(|&(_, _, s)| s).collect();
        self.kkt_vals = vec![0.0; rowval.len()];
        self.all_idx = (0..rowval.len()).collect();
        self.kkt = Some(CscMatrix::new(nk, nk, colptr, rowval, vec![0.0; e.len()]));
        self.p = p;
        self.a = a;
        // A new pattern (or size) has nothing to warm-start its equilibration from.
        self.equil.clear();
    }

    /// Symmetric Ruiz equilibration of `[P Aᵀ; A 0]`: the variables' units span seven
    /// orders of magnitude (thrust in MN next to angles), and unequilibrated the factors of
    /// the regularized KKT matrix lose most of their digits.
    fn equilibrate(&mut self) {
        let (n, m) = (self.n, self.m);
        // Within a time step the matrices move little between outer iterations, and
        // the last scaling is a start a pass or two from the fixed point (nine from one).
        // A step starts cold (`ActiveSetQp::set_active_set`), so a re-solved step scales
        // the same way.
        let mut d = if self.equil_warm && self.equil.len() == n + m {
            std::mem::take(&mut self.equil)
        } else {
            vec![1.0; n + m]
        };
        let mut rmax = vec![0.0f64; n + m];
        for _ in 0..12 {
            rmax.iter_mut().for_each(|v| *v = 0.0);
            for j in 0..n {
                let dj = d[j];
                let (p0, p1) = (self.p.colptr[j], self.p.colptr[j + 1]);
                for (&i, &v) in self.p.rowval[p0..p1].iter().zip(&self.p.nzval[p0..p1]) {
                    rmax[i] = rmax[i].max((d[i] * v * dj).abs());
                }
                let (a0, a1) = (self.a.colptr[j], self.a.colptr[j + 1]);
                let mut cmax = rmax[j];
                for (&r, &v) in self.a.rowval[a0..a1].iter().zip(&self.a.nzval[a0..a1]) {
                    let e = (d[n + r] * v * dj).abs();
                    rmax[n + r] = rmax[n + r].max(e);
                    cmax = cmax.max(e);
                }
                rmax[j] = cmax;
            }
            let mut done = true;
            for k in 0..n + m {
                if rmax[k] > 0.0 {
                    let c = 1.0 / rmax[k].sqrt();
                    done &= (c - 1.0).abs() < 1e-2;
                    d[k] *= c;
                }
            }
            if done {
                break;
            }
        }
        self.equil_warm = true;
        self.equil = d;
        self.set_penalty(if self.pen > 0.0 { self.pen } else { PENALTY });
    }

    /// Set `μ` (the caller refactors).
    fn set_penalty(&mut self, pen: f64) {
        let n = self.n;
        self.pen = pen;
        self.m_reg = (0..self.m)
            .map(|r| pen / (self.equil[n + r] * self.equil[n + r]))
            .collect();
    }

    /// `r ← K₀⁻¹ r` through the equilibrated factors.
    fn k0_solve(&mut self, r: &mut [f64]) {
        self.ldl.solve(r);
        self.k0_solves += 1;
    }

    /// Factor `K₀` for the current working set; the border becomes empty.
    fn refactor(&mut self) -> Result<(), Fail> {
        let st = &self.st;
        for (v, src) in self.kkt_vals.iter_mut().zip(&self.kkt_src) {
            *v = match *src {
                KktSrc::P { i, j, k } => {
                    if st[i] != FREE || st[j] != FREE {
                        if i == j {
                            1.0
                        } else {
                            0.0
                        }
                    } else {
                        self.equil[i] * self.p.nzval[k] * self.equil[j]
                    }
                }
                KktSrc::A { c, k } => {
                    if st[c] != FREE {
                        0.0
                    } else {
                        let r = self.a.rowval[k];
                        self.equil[self.n + r] * self.a.nzval[k] * self.equil[c]
                    }
                }
                KktSrc::Reg => -self.pen,
            };
        }
        match self.fact.as_mut() {
            Some(f) => {
                f.update_values(&self.all_idx, &self.kkt_vals);
                f.refactor()
                    .map_err(|_| Fail::Numerical("KKT refactorization"))?;
            }
            None => {
                let perm = self.ordering();
                let kkt = self.kkt.as_mut().expect("load before refactor");
                kkt.nzval.copy_from_slice(&self.kkt_vals);
                let signs: Vec<i8> = (0..self.n + self.m)
                    .map(|k| if k < self.n { 1 } else { -1 })
                    .collect();
                let mut settings = QDLDLSettingsBuilder::default();
                if let Some(perm) = perm {
                    settings.perm(perm);
                }
                let settings = settings
                    .Dsigns(signs)
                    // Below every penalty, so QDLDL never replaces a pivot the penalty set.
                    .regularize_eps(1e-20)
                    .regularize_delta(1e-9)
                    .build()
                    .expect("static QDLDL settings are valid");
                self.fact = Some(
                    QDLDLFactorisation::new(kkt, Some(settings))
                        .map_err(|_| Fail::Numerical("KKT factorization"))?,
                );
            }
        }
        self.ldl
            .load(self.fact.as_ref().expect("just factored"), &self.equil);
        self.factorizations += 1;
        self.st0.clone_from(&self.st);
        self.items.clear();
        self.v.clear();
        self.z.clear();
        self.s = DMatrix::zeros(0, 0);
        self.s_lu = None;
        Ok(())
    }

    /// Elimination order of the KKT matrix: AMD, except that a cost-free variable that
    /// appears in a single row (a slack, see [`crate::qp::InequalityRows`]) comes right
    /// after that row. Its diagonal is zero, so eliminated first (AMD would, at degree 1)
    /// it is a zero pivot; after its row it is `1/μ`-sized and of the variables' sign.
    /// `None`: no such variable, QDLDL's own AMD ordering.
    fn ordering(&self) -> Option<Vec<usize>> {
        let (n, nk) = (self.n, self.nk());
        let kkt = self.kkt.as_ref().expect("load before ordering");
        let mut after: Vec<Vec<usize>> = vec![Vec::new(); nk];
        let mut deferred = vec![false; nk];
        for j in 0..n {
            let cost_free = self.p.col(j).all(|(i, v)| i == j && v == 0.0);
            let mut rows = self.a.col(j);
            if let (true, Some((r, _)), None) = (cost_free, rows.next(), rows.next()) {
                after[n + r].push(j);
                deferred[j] = true;
            }
        }
        if !deferred.iter().any(|&d| d) {
            return None;
        }
        {
            // AMD on the pattern without the deferred variables.
            let kept: Vec<usize> = (0..nk).filter(|&k| !deferred[k]).collect();
            let mut pos = vec![usize::MAX; nk];
            for (p, &k) in kept.iter().enumerate() {
                pos[k] = p;
            }
            let mut colptr = vec![0usize];
            let mut rowval = Vec::new();
            for &c in &kept {
                for p in kkt.colptr[c]..kkt.colptr[c + 1] {
                    let r = kkt.rowval[p];
                    if pos[r] != usize::MAX {
                        rowval.push(pos[r]);
                    }
                }
                colptr.push(rowval.len());
            }
            let order = match amd::order(kept.len(), &colptr, &rowval, &amd::Control::default()) {
                Ok((p, _, _)) => p,
                Err(e) => {
                    tracing::warn!(status = ?e, "AMD failed on the KKT pattern; natural order");
                    (0..kept.len()).collect()
                }
            };
            let mut perm = Vec::with_capacity(nk);
            for p in order {
                let k = kept[p];
                perm.push(k);
                perm.extend_from_slice(&after[k]);
            }
            Some(perm)
        }
    }

    /// The border column of an item, in KKT coordinates.
    fn v_col(&self, it: Item) -> Vec<(usize, f64)> {
        match it {
            Item::Fix(j) => vec![(j, 1.0)],
            Item::Release(i) => {
                let mut v: Vec<(usize, f64)> = self
                    .p
                    .col(i)
                    .filter(|&(k, _)| self.st0[k] == FREE)
                    .collect();
                v.extend(self.a.col(i).map(|(r, a)| (self.n + r, a)));
                v
            }
        }
    }

    fn p_entry(&self, i: usize, j: usize) -> f64 {
        let (a, b) = (self.p.colptr[j], self.p.colptr[j + 1]);
        match self.p.rowval[a..b].binary_search(&i) {
            Ok(p) => self.p.nzval[a + p],
            Err(_) => 0.0,
        }
    }

    fn d_entry(&self, a: Item, b: Item) -> f64 {
        match (a, b) {
            (Item::Release(i), Item::Release(j)) => self.p_entry(i, j),
            _ => 0.0,
        }
    }

    /// Variable `k` changed between free and fixed: update the border.
    fn toggle(&mut self, k: usize) -> Result<(), Fail> {
        if let Some(pos) = self
            .items
            .iter()
            .position(|&it| matches!(it, Item::Fix(j) | Item::Release(j) if j == k))
        {
            self.items.remove(pos);
            self.v.remove(pos);
            self.z.remove(pos);
            self.s = std::mem::take(&mut self.s)
                .remove_row(pos)
                .remove_column(pos);
            self.factor_s();
            return Ok(());
        }
        if self.items.len() >= MAX_BORDER {
            return self.refactor();
        }
        let it = if self.st0[k] == FREE {
            Item::Fix(k)
        } else {
            Item::Release(k)
        };
        let v = self.v_col(it);
        let mut zc = vec![0.0; self.nk()];
        for &(r, val) in &v {
            zc[r] = val;
        }
        self.k0_solve(&mut zc);
        let nb = self.items.len();
        let mut s = std::mem::take(&mut self.s).resize(nb + 1, nb + 1, 0.0);
        for (b, (&itb, vb)) in self.items.iter().zip(&self.v).enumerate() {
            // Vᵀ K₀⁻¹ V is symmetric; take the new column against the old items' V.
            let val = self.d_entry(itb, it) - vb.iter().map(|&(r, x)| x * zc[r]).sum::<f64>();
            s[(b, nb)] = val;
            s[(nb, b)] = val;
        }
        s[(nb, nb)] = self.d_entry(it, it) - v.iter().map(|&(r, x)| x * zc[r]).sum::<f64>();
        self.items.push(it);
        self.v.push(v);
        self.z.push(zc);
        self.s = s;
        self.factor_s();
        Ok(())
    }

    fn factor_s(&mut self) {
        self.s_lu = (!self.items.is_empty()).then(|| self.s.clone().lu());
    }

    /// Solve the bordered, regularized system for KKT right-hand side `r` (length `n+m`,
    /// zeros at fixed rows of `K₀`) and border right-hand side `t`; `r` becomes the solution.
    fn bordered_solve(&mut self, r: &mut [f64], t: &mut [f64]) -> Result<(), Fail> {
        self.k0_solve(r);
        self.border_solve(r, t)
    }

    /// [`Core::bordered_solve`] once `r` holds `K₀⁻¹ r`.
    fn border_solve(&self, r: &mut [f64], t: &mut [f64]) -> Result<(), Fail> {
        if self.items.is_empty() {
            return Ok(());
        }
        for (ta, va) in t.iter_mut().zip(&self.v) {
            *ta -= va.iter().map(|&(k, v)| v * r[k]).sum::<f64>();
        }
        let lu = self.s_lu.as_ref().expect("border factored");
        let mut tv = nalgebra::DVector::from_column_slice(t);
        if !lu.solve_mut(&mut tv) {
            return Err(Fail::Numerical("singular Schur complement"));
        }
        for (b, zc) in self.z.iter().enumerate() {
            let xb = tv[b];
            if xb != 0.0 {
                for (rk, zk) in r.iter_mut().zip(zc) {
                    *rk -= zk * xb;
                }
            }
        }
        t.copy_from_slice(tv.as_slice());
        Ok(())
    }

    /// One regularized solve of the working set's KKT system for `(rx, ry)`; the step is
    /// zero on fixed variables.
    fn kkt_solve_once(
        &mut self,
        rx: &[f64],
        ry: &[f64],
        dx: &mut [f64],
        y: &mut [f64],
    ) -> Result<(), Fail> {
        let mut r = std::mem::take(&mut self.work);
        self.masked_rhs(rx, ry, &mut r);
        let mut t = std::mem::take(&mut self.work_border);
        self.border_rhs(|i| rx[i], &mut t);
        let res = self.bordered_solve(&mut r, &mut t);
        if res.is_ok() {
            self.split_solution(&r, &t, dx, y);
        }
        self.work = r;
        self.work_border = t;
        res
    }

    /// `K₀`'s right-hand side for `(rx, ry)`: zero at rows fixed in `K₀`.
    fn masked_rhs(&self, rx: &[f64], ry: &[f64], r: &mut Vec<f64>) {
        let (n, m) = (self.n, self.m);
        r.resize(n + m, 0.0);
        for ((rk, &v), &s0) in r[..n].iter_mut().zip(&rx[..n]).zip(&self.st0[..n]) {
            *rk = if s0 == FREE { v } else { 0.0 };
        }
        r[n..n + m].copy_from_slice(&ry[..m]);
    }

    /// The border's right-hand side: zero for a fixed variable, `rx_i` for a released one.
    fn border_rhs(&self, rx: impl Fn(usize) -> f64, t: &mut Vec<f64>) {
        t.clear();
        t.extend(self.items.iter().map(|&it| match it {
            Item::Fix(_) => 0.0,
            Item::Release(i) => rx(i),
        }));
    }

    /// The step `dx` (zero on fixed variables) and multipliers `y` from a bordered solve's
    /// `(r, t)`.
    fn split_solution(&self, r: &[f64], t: &[f64], dx: &mut [f64], y: &mut [f64]) {
        let (n, m) = (self.n, self.m);
        let (st, st0) = (&self.st[..n], &self.st0[..n]);
        for (k, d) in dx[..n].iter_mut().enumerate() {
            *d = if st[k] == FREE && st0[k] == FREE {
                r[k]
            } else {
                0.0
            };
        }
        for (a, &it) in self.items.iter().enumerate() {
            if let Item::Release(i) = it {
                dx[i] = t[a];
            }
        }
        y[..m].copy_from_slice(&r[n..n + m]);
    }

    /// Solve the regularized KKT system of the working set,
    /// `P_FF dx_F + A_Fᵀ y = rx_F`, `A_F dx_F − M y = ry`, by the bordered solve and
    /// iterative refinement (which recovers the digits the border's Schur complement and
    /// the factors lose).
    fn kkt_solve_refined(&mut self, rx: &[f64], ry: &[f64]) -> Result<(Vec<f64>, Vec<f64>), Fail> {
        let (n, m) = (self.n, self.m);
        let mut dx = vec![0.0; n];
        let mut y = vec![0.0; m];
        self.kkt_solve_once(rx, ry, &mut dx, &mut y)?;
        let mut sc = std::mem::take(&mut self.refine);
        let result = self.refine_from(rx, ry, dx, y, &mut sc);
        self.refine = sc;
        result
    }

    /// The refinement loop of [`Core::kkt_solve_refined`] from its first solve `(dx, y)`.
    fn refine_from(
        &mut self,
        rx: &[f64],
        ry: &[f64],
        mut dx: Vec<f64>,
        mut y: Vec<f64>,
        sc: &mut RefineScratch,
    ) -> Result<(Vec<f64>, Vec<f64>), Fail> {
        let (n, m) = (self.n, self.m);
        for v in [&mut sc.ddx, &mut sc.prev_dx, &mut sc.res_x] {
            v.resize(n, 0.0);
        }
        for v in [&mut sc.dy, &mut sc.prev_y, &mut sc.res_y] {
            v.resize(m, 0.0);
        }
        let (ddx, dy, res_x, res_y) = (&mut sc.ddx, &mut sc.dy, &mut sc.res_x, &mut sc.res_y);
        // The iterate before the last correction, for when that correction did not pay.
        let (prev_dx, prev_y) = (&mut sc.prev_dx, &mut sc.prev_y);
        let mut last = f64::INFINITY;
        for step in 0..=MAX_REFINE {
            let scale = self.residual((rx, ry), (&dx, &y), res_x, res_y);
            let err = res_x
                .iter()
                .chain(res_y.iter())
                .fold(0.0f64, |a, v| a.max(v.abs()));
            if !err.is_finite() {
                return Err(Fail::Numerical("non-finite KKT solution"));
            }
            let err_rel = err / scale;
            // Stop at the target, or when refinement gains less than 10 % a step: that is
            // the round-off floor of this system, and the iterate before is the answer.
            if err_rel > 0.9 * last {
                std::mem::swap(&mut dx, prev_dx);
                std::mem::swap(&mut y, prev_y);
                break;
            }
            last = err_rel;
            if err_rel <= TOL_REFINE || step == MAX_REFINE {
                break;
            }
            self.kkt_solve_once(res_x, res_y, ddx, dy)?;
            prev_dx.copy_from_slice(&dx);
            prev_y.copy_from_slice(&y);
            for (d, dd) in dx.iter_mut().zip(ddx.iter()) {
                *d += dd;
            }
            for (v, dv) in y.iter_mut().zip(dy.iter()) {
                *v += dv;
            }
        }
        if last <= TOL_ACCEPT {
            Ok((dx, y))
        } else {
            tracing::debug!(
                residual = last,
                border = self.items.len(),
                "KKT refinement stalled"
            );
            Err(Fail::Numerical("KKT refinement did not converge"))
        }
    }

    /// Residual of the regularized working-set system (zero at fixed rows) into
    /// `(res_x, res_y)`: `rx − P dx − Aᵀy` on free rows and `ry − A dx + M y`, in one pass
    /// over the columns. Returns the size of the terms that enter it, against which it is
    /// measured.
    fn residual(
        &self,
        (rx, ry): (&[f64], &[f64]),
        (dx, y): (&[f64], &[f64]),
        res_x: &mut [f64],
        res_y: &mut [f64],
    ) -> f64 {
        let (n, m) = (self.n, self.m);
        // Sliced once, as in `exact_residual`.
        let (rx, ry, dx, y) = (&rx[..n], &ry[..m], &dx[..n], &y[..m]);
        let (res_x, res_y) = (&mut res_x[..n], &mut res_y[..m]);
        let (m_reg, st) = (&self.m_reg[..m], &self.st[..n]);
        let (pc, pr, pv) = (&self.p.colptr[..=n], &self.p.rowval[..], &self.p.nzval[..]);
        let (ac, ar, av) = (&self.a.colptr[..=n], &self.a.rowval[..], &self.a.nzval[..]);
        let mut scale = 1.0f64;
        for r in 0..m {
            scale = scale.max(ry[r].abs());
            res_y[r] = ry[r] + m_reg[r] * y[r];
        }
        for k in 0..n {
            let (a0, a1) = (ac[k], ac[k + 1]);
            let (rows, vals) = (&ar[a0..a1], &av[a0..a1]);
            let dxk = dx[k];
            if dxk != 0.0 {
                for (&r, &v) in rows.iter().zip(vals) {
                    res_y[r] -= v * dxk;
                }
            }
            if st[k] != FREE {
                res_x[k] = 0.0;
                continue;
            }
            let (p0, p1) = (pc[k], pc[k + 1]);
            let mut px = 0.0;
            for (&i, &v) in pr[p0..p1].iter().zip(&pv[p0..p1]) {
                px += v * dx[i];
            }
            let mut aty = 0.0;
            for (&r, &v) in rows.iter().zip(vals) {
                aty += v * y[r];
            }
            res_x[k] = rx[k] - px - aty;
            scale = scale.max(rx[k].abs().max(px.abs()).max(aty.abs()));
        }
        scale
    }

    fn bound(&self, k: usize, side: Status) -> f64 {
        if side == UPPER {
            self.ub[k]
        } else {
            self.lb[k]
        }
    }

    /// The right-hand side of the working set's system for multiplier estimate `ŷ`, into
    /// `self.fresh`: the fixed variables' values `x_fix`, `rx = −q − P x_fix` and
    /// `ry = b − M ŷ − A x_fix`.
    fn fresh_rhs(&mut self, yhat: &[f64]) {
        let n = self.n;
        let FreshScratch {
            mut x_fix,
            mut px,
            mut rx,
            mut ry,
        } = std::mem::take(&mut self.fresh);
        x_fix.clear();
        x_fix.resize(n, 0.0);
        for k in 0..n {
            if self.st[k] != FREE {
                x_fix[k] = self.bound(k, self.st[k]);
            }
        }
        rx.clear();
        rx.extend(self.q.iter().map(|v| -v));
        px.clear();
        px.resize(n, 0.0);
        self.p.mul_add(&x_fix, &mut px);
        for k in 0..n {
            rx[k] -= px[k];
        }
        ry.clear();
        ry.extend((0..self.m).map(|r| self.b[r] - self.m_reg[r] * yhat[r]));
        for k in 0..n {
            if x_fix[k] != 0.0 {
                for (r, a) in self.a.col(k) {
                    ry[r] -= a * x_fix[k];
                }
            }
        }
        self.fresh = FreshScratch { x_fix, px, rx, ry };
    }

    /// The value a variable is held at: its bound if fixed, else 0.
    fn fix_value(&self, k: usize) -> f64 {
        match self.st[k] {
            FREE => 0.0,
            side => self.bound(k, side),
        }
    }

    /// The minimizer of the inner problem for multiplier estimate `ŷ` on the working set's
    /// manifold, with its multipliers `y = ŷ + M⁻¹(Ax − b)`, from one bordered solve
    /// without refinement (a step's ratio test needs no more; [`Core::refine_fresh`]
    /// refines an unblocked one).
    ///
    /// The right-hand side `r` of `K₀` depends on the working set only through `x_fix`,
    /// and affinely: fixing a variable free in `K₀` at `β` subtracts `β` times `K₀`'s own
    /// column, so `K₀⁻¹ r` loses `β e_k`; a variable fixed in `K₀` and released adds `β`
    /// times its border column `V`, whose `K₀⁻¹ V` the border keeps ([`Core::shift_rhs`]).
    /// So `K₀⁻¹ r` is one back-substitution per `ŷ` and factorization, not one per step,
    /// and a working-set change costs the border's own back-substitution alone.
    fn step_solve(&mut self, yhat: &[f64]) -> Result<(), Fail> {
        let n = self.n;
        for attempt in 0..2 {
            if self.step_at != Some(self.factorizations) {
                self.fresh_rhs(yhat);
                let mut sv = std::mem::take(&mut self.step_s);
                self.masked_rhs(&self.fresh.rx, &self.fresh.ry, &mut sv);
                self.k0_solve(&mut sv);
                self.step_s = sv;
                self.step_at = Some(self.factorizations);
            }
            let mut r = std::mem::take(&mut self.work);
            r.clear();
            r.extend_from_slice(&self.step_s);
            let mut t = std::mem::take(&mut self.work_border);
            self.border_rhs(|i| self.released_rx(i), &mut t);
            let mut res = self.border_solve(&mut r, &mut t);
            if res.is_ok() && !r.iter().chain(t.iter()).all(|v| v.is_finite()) {
                res = Err(Fail::Numerical("non-finite step"));
            }
            if res.is_ok() {
                let mut dx = std::mem::take(&mut self.fresh.px);
                let mut y = std::mem::take(&mut self.y);
                dx.resize(n, 0.0);
                self.split_solution(&r, &t, &mut dx, &mut y);
                for k in 0..n {
                    self.x[k] = self.fix_value(k) + dx[k];
                }
                self.fresh.px = dx;
                self.y = y;
            }
            self.work = r;
            self.work_border = t;
            match res {
                Err(Fail::Numerical(_)) if attempt == 0 && !self.items.is_empty() => {
                    self.refactor()?
                }
                r => return r,
            }
        }
        unreachable!("the second attempt returns")
    }

    /// `rx_i = −q_i − (P x_fix)_i` of the current working set.
    fn released_rx(&self, i: usize) -> f64 {
        let mut px = 0.0;
        for (j, v) in self.p.col(i) {
            px += v * self.fix_value(j);
        }
        -self.q[i] - px
    }

    /// `x_fix_k` moves by `delta` (variable `k` fixed or freed): keep `K₀⁻¹ r` of
    /// [`Core::step_solve`] up to date. For a variable fixed in `K₀` this needs its
    /// `Release` item, so it is called while the item exists (before the toggle that
    /// removes it, after the one that adds it).
    fn shift_rhs(&mut self, k: usize, delta: f64) {
        if self.step_at != Some(self.factorizations) {
            return;
        }
        if self.st0[k] == FREE {
            self.step_s[k] -= delta;
        } else if let Some(a) = self
            .items
            .iter()
            .position(|&it| matches!(it, Item::Release(i) if i == k))
        {
            for (s, z) in self.step_s.iter_mut().zip(&self.z[a]) {
                *s -= delta * z;
            }
        } else {
            self.step_at = None;
        }
    }

    /// Refine the last [`Core::step_solve`] (same working set) to [`TOL_REFINE`] from
    /// where it stands, and take its bound multipliers.
    fn refine_fresh(&mut self, yhat: &[f64]) -> Result<(), Fail> {
        let n = self.n;
        self.fresh_rhs(yhat);
        let fresh = std::mem::take(&mut self.fresh);
        // Free variables have `x_fix = 0`, so `x` is their step exactly; fixed ones have
        // none.
        let dx: Vec<f64> = (0..n)
            .map(|k| if self.st[k] == FREE { self.x[k] } else { 0.0 })
            .collect();
        let y = self.y.clone();
        let mut sc = std::mem::take(&mut self.refine);
        let mut solved = self.refine_from(&fresh.rx, &fresh.ry, dx, y, &mut sc);
        self.refine = sc;
        if matches!(solved, Err(Fail::Numerical(_))) && !self.items.is_empty() {
            // A border that has made the Schur complement ill-conditioned loses digits that
            // refinement cannot win back; the factorization of the current set has none.
            solved = self
                .refactor()
                .and_then(|()| self.kkt_solve_refined(&fresh.rx, &fresh.ry));
        }
        if let Ok((dx, _)) = &solved {
            for k in 0..n {
                self.x[k] = fresh.x_fix[k] + dx[k];
            }
        }
        self.fresh = fresh;
        self.y = solved?.1;
        self.update_mu();
        Ok(())
    }

    /// Bound multipliers `−(Px + q + Aᵀy)` of the fixed variables (zero for free ones).
    /// `P` is stored in full, so row `k` of `Px` is column `k` against `x`: only the fixed
    /// rows are formed, with the terms added in the order of a column-by-column `y += Px`
    /// (ascending index, zeros of `x` skipped), so the result is that product's, bit for bit.
    fn update_mu(&mut self) {
        let (p, x) = (&self.p, &self.x);
        for k in 0..self.n {
            self.mu[k] = if self.st[k] == FREE {
                0.0
            } else {
                let mut g = self.q[k];
                for (i, v) in p.col(k) {
                    if x[i] != 0.0 {
                        g += v * x[i];
                    }
                }
                -(g + self.a.col_dot(k, &self.y))
            };
        }
    }

    fn tol_dual(&self) -> f64 {
        TOL_DUAL * (1.0 + self.q.iter().fold(0.0f64, |a, v| a.max(v.abs())))
    }

    /// Clip the free variables into their bounds (they may sit outside by up to the primal
    /// tolerance) and put the fixed ones on theirs.
    fn clip(&mut self) {
        for k in 0..self.n {
            self.x[k] = match self.st[k] {
                FREE => self.x[k].clamp(self.lb[k], self.ub[k]),
                side => self.bound(k, side),
            };
        }
    }

    /// Check the KKT conditions of the current point (the multipliers' signs were checked
    /// by the inner solve): whether they hold, and the equality residual, absolute and
    /// relative to the size of its terms.
    fn certify(&mut self) -> (bool, f64, f64) {
        let mut sc = std::mem::take(&mut self.scratch);
        let r = self.exact_residual(&mut sc);
        self.scratch = sc;
        (r.certified(), r.eq, r.eq / r.bscale)
    }

    /// [`Core::exact_residual`] of the current point for the current `q`, from the scratch
    /// residual of the same point for `carry_q`: only `q` moved, so `g` and the
    /// stationarity residual move by `Δq` and the rest stands. An O(n + m) update instead of
    /// a pass over `P` and `A`; it differs from a fresh residual by the round-off of one
    /// addition per entry.
    fn carried_residual(&self, sc: &mut Scratch) -> Residual {
        let n = self.n;
        let (mut scale, mut stat) = (1.0f64, 0.0f64);
        let (q, q0, st) = (&self.q[..n], &self.carry_q[..n], &self.st[..n]);
        let (sg, saty, srx) = (&mut sc.g[..n], &sc.aty[..n], &mut sc.rx[..n]);
        for k in 0..n {
            let g = sg[k] + (q[k] - q0[k]);
            sg[k] = g;
            let aty = saty[k];
            let rx = if st[k] == FREE { -(g + aty) } else { 0.0 };
            srx[k] = rx;
            scale = scale.max(g.abs().max(aty.abs()));
            stat = stat.max(rx.abs());
        }
        self.with_equality_part(sc, stat, scale)
    }

    /// `Residual` from its stationarity part and the equality residual `ry` (with `ax`)
    /// already in `sc`.
    fn with_equality_part(&self, sc: &Scratch, stat: f64, scale: f64) -> Residual {
        let (mut bscale, mut eq) = (1.0f64, 0.0f64);
        let m = self.m;
        for ((ry, ax), b) in sc.ry[..m].iter().zip(&sc.ax[..m]).zip(&self.b[..m]) {
            bscale = bscale.max(b.abs().max(ax.abs()));
            eq = eq.max(ry.abs());
        }
        Residual {
            stat,
            scale,
            eq,
            bscale,
        }
    }

    /// The KKT residual of the current point on the working set, into `sc`: `g = Px + q`,
    /// `aty = Aᵀy`, `rx = −(g + Aᵀy)` on free variables (0 on fixed ones), `ax = Ax` and
    /// `ry = b − Ax`, with the largest entries and the sizes of the terms they are
    /// measured against.
    fn exact_residual(&self, sc: &mut Scratch) -> Residual {
        let (n, m) = (self.n, self.m);
        sc.resize(n, m);
        // One pass over the columns: `Px` by columns of the symmetric `P`, `Aᵀy` by
        // columns of `A`, and `Ax` scattered from the same column. The vectors are sliced
        // before the loop: with their lengths known most index checks go, and the
        // scratch vectors' buffers (behind `&mut`) need not be re-read through `sc`
        // after each store into `ax`.
        let (p, a) = (&self.p, &self.a);
        let (x, y, q, st) = (&self.x[..n], &self.y[..m], &self.q[..n], &self.st[..n]);
        let (pc, pr, pv) = (&p.colptr[..=n], &p.rowval[..], &p.nzval[..]);
        let (ac, ar, av) = (&a.colptr[..=n], &a.rowval[..], &a.nzval[..]);
        let ax = &mut sc.ax[..m];
        ax.iter_mut().for_each(|v| *v = 0.0);
        let (sg, saty, srx) = (&mut sc.g[..n], &mut sc.aty[..n], &mut sc.rx[..n]);
        let (mut scale, mut stat) = (1.0f64, 0.0f64);
        for k in 0..n {
            let (p0, p1) = (pc[k], pc[k + 1]);
            let mut g = q[k];
            for (&i, &v) in pr[p0..p1].iter().zip(&pv[p0..p1]) {
                g += v * x[i];
            }
            let (a0, a1) = (ac[k], ac[k + 1]);
            let xk = x[k];
            let mut aty = 0.0;
            for (&r, &v) in ar[a0..a1].iter().zip(&av[a0..a1]) {
                aty += v * y[r];
                ax[r] += v * xk;
            }
            sg[k] = g;
            saty[k] = aty;
            let rx = if st[k] == FREE { -(g + aty) } else { 0.0 };
            srx[k] = rx;
            scale = scale.max(g.abs().max(aty.abs()));
            stat = stat.max(rx.abs());
        }
        for ((ry, &ax), &b) in sc.ry[..m].iter_mut().zip(&sc.ax[..m]).zip(&self.b[..m]) {
            *ry = b - ax;
        }
        self.with_equality_part(sc, stat, scale)
    }

    /// The exact KKT point of the current working set, by iterative refinement of the
    /// *unregularized* system with the regularized factors, from the current point and
    /// multipliers. Inside ADMM only `q` moves and the optimal working set mostly stays;
    /// then the answer is the previous solution itself or one correction of it, rarely a
    /// second for the factors' digits (0.7–0.9 back-substitutions on average for the
    /// satellites), where the multiplier loop of [`Core::solve_loop`] takes two outer
    /// iterations of a refined solve each (6.5).
    ///
    /// Returns whether it produced a certified optimum: free variables within their
    /// bounds, fixed ones with multipliers of the right sign, stationarity and equality
    /// residual at round-off. If not, the point and multipliers are as they were and the
    /// caller runs the full method. At a (nearly) dependent working set the refinement does
    /// not contract, which the progress test sees after one correction.
    fn same_set_solve(&mut self) -> bool {
        let (n, m) = (self.n, self.m);
        // A carried point is the last certified one, untouched since: free variables
        // within their bounds and fixed ones on theirs, so clipping would not move it.
        let carry = std::mem::take(&mut self.carry);
        if !carry {
            self.clip();
        }
        let mut carried = carry && self.carry_q.len() == n;
        let mut sc = std::mem::take(&mut self.scratch);
        sc.resize(n, m);
        sc.x0.copy_from_slice(&self.x);
        sc.y0.copy_from_slice(&self.y);
        let mut last = f64::INFINITY;
        let mut done = false;
        for it in 0..=MAX_REFINE {
            let r = if std::mem::take(&mut carried) {
                self.carried_residual(&mut sc)
            } else {
                self.exact_residual(&mut sc)
            };
            let (stat, eq) = (r.stat / r.scale, r.eq / r.bscale);
            let rel = stat.max(eq);
            if !rel.is_finite() {
                break;
            }
            // Once corrected, the point has moved as far as it will: a working set it
            // clearly leaves (a multiplier or a bound wrong by far more than the
            // remaining residual can change) is not optimal, and refining on would only
            // confirm it (two back-substitutions of every failed attempt).
            if it > 0 && rel <= TOL_ACCEPT && self.clearly_not_optimal(&sc) {
                break;
            }
            // At the target, or at the round-off floor (a correction gained < 10×). Within
            // one setup the floor hardly moves: once a solve has stalled at it, a residual
            // within twice that is taken at once instead of paying one more correction to
            // find the same floor (in the five satellites' middle phase every same-set
            // solve stalled there, at twice the back-substitutions).
            // A residual at the floor but above what certifies (`TOL_EQ_FLOOR`, which a
            // floor remembered near the cap allows) ends the attempt uncertified: one
            // more correction would not get below the floor, and the multiplier loop
            // runs at once (letting it try cost 1.4 % more back-substitutions over the
            // paper's first 260 steps).
            let at_target = stat <= TOL_STAT_DONE.max(FLOOR_SLACK * self.floor.0)
                && eq <= TOL_EQ_DONE.max(FLOOR_SLACK * self.floor.1);
            if at_target || rel > MIN_PROGRESS * last {
                done = stat <= TOL_KKT && eq <= TOL_EQ_FLOOR;
                if done && !at_target {
                    // Capped: a floor far above the targets is this QP's, not the setup's.
                    self.floor = (
                        stat.min(FLOOR_CAP * TOL_STAT_DONE),
                        eq.min(FLOOR_CAP * TOL_EQ_DONE),
                    );
                }
                break;
            }
            last = rel;
            if it == MAX_REFINE {
                break;
            }
            if self
                .kkt_solve_once(&sc.rx, &sc.ry, &mut sc.dx, &mut sc.dy)
                .is_err()
            {
                break;
            }
            for (x, dx) in self.x[..n].iter_mut().zip(&sc.dx[..n]) {
                *x += dx;
            }
            for (y, dy) in self.y[..m].iter_mut().zip(&sc.dy[..m]) {
                *y += dy;
            }
        }
        // Whether every variable lies within its bounds exactly (not only to tolerance).
        let mut inside = true;
        if done {
            // The bound multipliers from the last residual's terms, and the optimality
            // of the working set, in one pass.
            let tol_d = self.tol_dual();
            let (xs, st, lb, ub) = (&self.x[..n], &self.st[..n], &self.lb[..n], &self.ub[..n]);
            let (scale, mu) = (&self.scale[..n], &mut self.mu[..n]);
            let (g, aty) = (&sc.g[..n], &sc.aty[..n]);
            for k in 0..n {
                let x = xs[k];
                mu[k] = if st[k] == FREE { 0.0 } else { -(g[k] + aty[k]) };
                let tol_p = TOL_PRIMAL * scale[k];
                done &= !breaks(st[k], x, (lb[k], ub[k]), tol_p, mu[k], tol_d);
                inside &= x >= lb[k] && x <= ub[k];
            }
        }
        if done {
            // A free variable outside its bound by round-off moves onto it; only then has
            // the certificate to be taken again.
            if !inside {
                self.clip();
                done = self.exact_residual(&mut sc).certified();
            }
        }
        if done {
            self.outer = 1;
            self.carry = true;
            self.carry_q.clone_from(&self.q);
        } else {
            self.x.copy_from_slice(&sc.x0);
            self.y.copy_from_slice(&sc.y0);
        }
        self.scratch = sc;
        done
    }

    /// Whether the current point, with the bound multipliers of the residual in `sc`,
    /// violates a bound or a multiplier's sign by [`CLEAR_DROP`] times its tolerance.
    fn clearly_not_optimal(&self, sc: &Scratch) -> bool {
        let n = self.n;
        let tol_d = CLEAR_DROP * self.tol_dual();
        let (xs, st, lb, ub) = (&self.x[..n], &self.st[..n], &self.lb[..n], &self.ub[..n]);
        let (scale, g, aty) = (&self.scale[..n], &sc.g[..n], &sc.aty[..n]);
        (0..n).any(|k| {
            let tol_p = CLEAR_DROP * TOL_PRIMAL * scale[k];
            breaks(st[k], xs[k], (lb[k], ub[k]), tol_p, -(g[k] + aty[k]), tol_d)
        })
    }

    /// The proximal method of multipliers from the current point, working set and
    /// multipliers (any of them may be stale: the point is clipped into the bounds first).
    fn solve(&mut self, max_changes: u32) -> Result<(), Fail> {
        self.certified = None;
        if self.same_set_solve() {
            return Ok(());
        }
        match self.solve_loop(max_changes) {
            // Polishing a certified point toward round-off failed: the certified point
            // is the answer.
            Err(e) => match self.certified.take() {
                Some((x, y, st)) => {
                    self.x = x;
                    self.y = y;
                    self.st = st;
                    self.refactor().map_err(|_| e)
                }
                None => Err(e),
            },
            // The border stays: the next solves of this outer iteration mostly keep this
            // working set, and paying its dense columns in each of them costs less than a
            // refactorization (about ten back-substitutions) until it reaches
            // [`MAX_BORDER`]; refactoring here made the five satellites' middle agents'
            // QPs about a tenth slower.
            ok => ok,
        }
    }

    /// The multiplier loop stalled above the equality target at a certified point: plain
    /// refinement of the final working set ([`Core::same_set_solve`]) usually takes the
    /// residual the rest of the way (an inequality row's slack sees the equality residual
    /// as a bound violation); if it does not, the certified point stays.
    fn polish(&mut self) {
        let (outer, mu) = (self.outer, self.mu.clone());
        if !self.same_set_solve() {
            self.mu = mu;
        }
        self.outer = outer;
    }

    /// The multiplier loop's penalty one step up (`up`) or down, within
    /// `[MIN_PENALTY, PENALTY]`, and `K₀` factored for it.
    fn step_penalty(&mut self, up: bool) -> Result<(), Fail> {
        let pen = if up {
            (self.pen * PENALTY_STEP).min(PENALTY)
        } else {
            (self.pen / PENALTY_STEP).max(MIN_PENALTY)
        };
        self.set_penalty(pen);
        self.refactor()
    }

    fn solve_loop(&mut self, max_changes: u32) -> Result<(), Fail> {
        self.clip();
        self.outer = 0;
        let mut last = f64::INFINITY;
        // Once raised, the penalty is not lowered again in this solve.
        let mut raised = false;
        let mut aa = Anderson::new((0..self.m).map(|r| 1.0 / self.equil[self.n + r]).collect());
        loop {
            let yhat = self.y.clone();
            let changes = self.changes;
            match self.inner(&yhat, max_changes) {
                // Too small a penalty for this working set: the factors of K₀ lost the
                // digits that refinement needs. A larger one still converges, slower.
                Err(Fail::Numerical(_)) if self.pen < PENALTY && self.outer < MAX_OUTER => {
                    self.outer += 1;
                    self.step_penalty(true)?;
                    self.y = yhat;
                    self.clip();
                    aa.clear();
                    last = f64::INFINITY;
                    raised = true;
                    continue;
                }
                r => r?,
            }
            self.clip();
            self.outer += 1;
            // Certified is not yet done: the residual is priced by the multipliers in the
            // objective, so it is driven to round-off unless that stops paying.
            let (ok, eq, rel) = self.certify();
            if ok {
                self.certified = Some((self.x.clone(), self.y.clone(), self.st.clone()));
            }
            let slow = eq > MIN_PROGRESS * last;
            match ok {
                true if rel <= TOL_EQ || self.outer >= MAX_OUTER => return Ok(()),
                // Round-off: the next update would not pay.
                true if slow && rel <= TOL_EQ_FLOOR => {
                    self.polish();
                    return Ok(());
                }
                false if self.outer >= MAX_OUTER => return Err(Fail::MaxIter),
                _ => {}
            }
            last = eq;
            // The equalities hold to round-off and the working set stands, but stationarity
            // does not: at this penalty the inner solves lost the digits it needs (the
            // penalty is K₀'s (2,2) block; the narrow path's agents passing each other
            // sat here at 1e-14 until the iteration limit). A larger one gives them back.
            if !ok && slow && rel <= TOL_EQ_FLOOR && self.pen < PENALTY && self.changes == changes {
                self.step_penalty(true)?;
                aa.clear();
                last = f64::INFINITY;
                raised = true;
                continue;
            }
            if slow && rel > TOL_EQ_FLOOR && self.pen > MIN_PENALTY && !raised {
                self.step_penalty(false)?;
                aa.clear();
                continue;
            }
            // With the working set unchanged, the update ŷ → y is an affine map whose slow
            // modes (the degenerate directions) Anderson acceleration removes.
            if self.changes != changes {
                aa.clear();
            }
            aa.push(&yhat, &self.y);
            aa.extrapolate(&mut self.y);
        }
    }

    /// Primal active-set method on the inner (bound-constrained, strictly convex) problem
    /// for `ŷ`, from the current point, which lies within the bounds. Bounds are always
    /// linearly independent and the inner Hessian `P + AᵀM⁻¹A` is positive definite, so
    /// every working set it forms is admissible.
    fn inner(&mut self, yhat: &[f64], max_changes: u32) -> Result<(), Fail> {
        let mut x_prev = std::mem::take(&mut self.x_prev);
        let mut fixed = std::mem::take(&mut self.fixed_in_call);
        fixed.clear();
        fixed.resize(self.n, false);
        let result = self.inner_from(yhat, max_changes, &mut x_prev, &mut fixed);
        self.x_prev = x_prev;
        self.fixed_in_call = fixed;
        result
    }

    /// [`Core::inner`] with the vector that holds the point before each solve, and one
    /// flag per variable for whether this call has fixed it.
    fn inner_from(
        &mut self,
        yhat: &[f64],
        max_changes: u32,
        x_prev: &mut Vec<f64>,
        fixed: &mut [bool],
    ) -> Result<(), Fail> {
        let n = self.n;
        // Each manifold minimizer is first solved without refinement: most of them are
        // cut short by a bound, which that accuracy finds, and only an unblocked one is
        // refined (and tested again) before its multipliers are read.
        self.step_at = None;
        let (mut stale, mut refined) = (true, false);
        // The variable the last change freed: a step that at once runs back into its bound
        // may be the unrefined solve's round-off against a small multiplier, and taking it
        // would undo the change (and cycle).
        let mut freed: Option<usize> = None;
        // A variable fixed twice in one call means the unrefined steps may be going round
        // in circles (they have at the smallest penalty, whose factors lose the most
        // digits): from then on every step is refined, which the method's termination
        // rests on.
        let mut exact = false;
        loop {
            if stale {
                x_prev.clone_from(&self.x);
                self.step_solve(yhat)?;
                (stale, refined) = (false, false);
                if exact {
                    self.refine_fresh(yhat)?;
                    refined = true;
                }
            }
            // Ratio test along x_prev → manifold minimizer; ties go to the lowest index.
            let mut alpha = 1.0;
            let mut block: Option<(usize, Status)> = None;
            for k in 0..n {
                if self.st[k] != FREE {
                    continue;
                }
                // A bound the full step crosses by less than the primal tolerance does not
                // block (the clip at the end puts the variable on it).
                let tol = TOL_PRIMAL * self.scale[k];
                if self.x[k] <= self.ub[k] + tol && self.x[k] >= self.lb[k] - tol {
                    continue;
                }
                let p = self.x[k] - x_prev[k];
                let (room, side) = if p > 0.0 {
                    (self.ub[k] - x_prev[k], UPPER)
                } else if p < 0.0 {
                    (self.lb[k] - x_prev[k], LOWER)
                } else {
                    continue;
                };
                let a = (room / p).max(0.0);
                if a < alpha {
                    alpha = a;
                    block = Some((k, side));
                }
            }
            if let Some((k, side)) = block {
                if !refined && (alpha == 0.0 || freed == Some(k)) {
                    self.refine_fresh(yhat)?;
                    refined = true;
                    continue;
                }
                freed = None;
                exact |= std::mem::replace(&mut fixed[k], true);
                self.count_change(max_changes)?;
                for i in 0..n {
                    self.x[i] = x_prev[i] + alpha * (self.x[i] - x_prev[i]);
                }
                self.x[k] = self.bound(k, side);
                self.st[k] = side;
                self.shift_rhs(k, self.x[k]);
                self.toggle(k)?;
                stale = true;
                continue;
            }
            // At the manifold minimizer: optimal unless a multiplier has the wrong sign.
            // Unrefined multipliers decide a drop only when they are wrong by far more
            // than the unrefined solve's error; termination and close calls are refined.
            if !refined {
                self.update_mu();
            }
            let tol = self.tol_dual();
            let mut worst: Option<(usize, f64)> = None;
            for k in 0..n {
                let v = (self.st[k] as f64) * self.mu[k];
                if self.st[k] != FREE && v < -tol && worst.is_none_or(|w| v < w.1) {
                    worst = Some((k, v));
                }
            }
            if !refined && worst.is_none_or(|(_, v)| v > -CLEAR_DROP * tol) {
                self.refine_fresh(yhat)?;
                refined = true;
                continue;
            }
            let Some((k, _)) = worst else {
                return Ok(());
            };
            self.count_change(max_changes)?;
            let held = self.fix_value(k);
            self.st[k] = FREE;
            self.toggle(k)?;
            self.shift_rhs(k, -held);
            freed = Some(k);
            stale = true;
        }
    }

    fn count_change(&mut self, max_changes: u32) -> Result<(), Fail> {
        self.changes += 1;
        if self.changes > max_changes {
            Err(Fail::MaxIter)
        } else {
            Ok(())
        }
    }
}

/// Whether a variable breaks the optimality of its working set beyond the tolerances: a
/// free one lies outside its bounds by more than `tol_p`, a fixed one's bound multiplier
/// `mu` has the wrong sign by more than `tol_d`.
#[inline(always)]
fn breaks(st: Status, x: f64, (lb, ub): (f64, f64), tol_p: f64, mu: f64, tol_d: f64) -> bool {
    if st == FREE {
        !(x <= ub + tol_p && x >= lb - tol_p)
    } else {
        let signed = (st as f64) * mu;
        signed.is_nan() || signed < -tol_d
    }
}

/// Anderson acceleration (type II) of the multiplier update `ŷ → y = G(ŷ)`, in a
/// weighted norm (the equilibrated units, where the multipliers are comparable).
struct Anderson {
    w: Vec<f64>,
    /// Last inputs' residuals `f = G(ŷ) − ŷ` and outputs `G(ŷ)`, weighted.
    f: Vec<Vec<f64>>,
    g: Vec<Vec<f64>>,
}

/// Anderson history length.
const ANDERSON_DEPTH: usize = 6;

impl Anderson {
    fn new(w: Vec<f64>) -> Self {
        Anderson {
            w,
            f: Vec::new(),
            g: Vec::new(),
        }
    }
    fn clear(&mut self) {
        self.f.clear();
        self.g.clear();
    }
    fn push(&mut self, yhat: &[f64], y: &[f64]) {
        if self.f.len() > ANDERSON_DEPTH {
            self.f.remove(0);
            self.g.remove(0);
        }
        self.f
            .push((0..y.len()).map(|r| (y[r] - yhat[r]) * self.w[r]).collect());
        self.g
            .push((0..y.len()).map(|r| y[r] * self.w[r]).collect());
    }
    /// `y ← G(ŷ_k) − ΔG γ` with `γ` minimizing `‖f_k − ΔF γ‖`; `y` is left alone (plain
    /// update) while the history is too short or the least-squares problem degenerate.
    fn extrapolate(&self, y: &mut [f64]) {
        let k = self.f.len();
        if k < 2 {
            return;
        }
        let m = y.len();
        let fk = &self.f[k - 1];
        let df: Vec<Vec<f64>> = (0..k - 1)
            .map(|i| (0..m).map(|r| self.f[i + 1][r] - self.f[i][r]).collect())
            .collect();
        let n = k - 1;
        let mut h = DMatrix::<f64>::zeros(n, n);
        let mut rhs = nalgebra::DVector::<f64>::zeros(n);
        for i in 0..n {
            for j in 0..=i {
                let v: f64 = (0..m).map(|r| df[i][r] * df[j][r]).sum();
                h[(i, j)] = v;
                h[(j, i)] = v;
            }
            rhs[i] = (0..m).map(|r| df[i][r] * fk[r]).sum();
        }
        let tr: f64 = (0..n).map(|i| h[(i, i)]).sum();
        if tr.is_nan() || tr <= 0.0 {
            return;
        }
        for i in 0..n {
            h[(i, i)] += 1e-13 * tr;
        }
        let Some(gamma) = h.cholesky().map(|c| c.solve(&rhs)) else {
            return;
        };
        if !gamma.iter().all(|v| v.is_finite()) {
            return;
        }
        for r in 0..m {
            let mut v = self.g[k - 1][r];
            for i in 0..n {
                v -= gamma[i] * (self.g[i + 1][r] - self.g[i][r]);
            }
            y[r] = v / self.w[r];
        }
    }
}

/// The active-set backend (see the module documentation).
///
/// Its working set is kept between solves and setups in the original variables' indices;
/// [`QpBackend::active_set`] and [`QpBackend::set_active_set`] let the caller shift it
/// across time steps.
#[derive(Default)]
pub struct ActiveSetQp {
    pre: Presolved,
    core: Core,
    /// Working set in the original (unreduced) variables; empty before the first solve.
    warm: Vec<Status>,
    q_full: Vec<f64>,
    ready: bool,
    /// Multipliers (original rows) for the next setup's first solve.
    y_guess: Vec<f64>,
    caches: PresolveCaches,
}

impl ActiveSetQp {
    /// A backend with no working set yet (the first solve starts cold).
    pub fn new() -> Self {
        Self::default()
    }

    /// Start the next solve from another solver's solution `(x, y)` of the current problem:
    /// its point, its multipliers, and as working set the bounds that `x` touches *with* a
    /// multiplier of the right sign and clear size (an interior-point solution touches no
    /// bound exactly, and at the satellites' degenerate vertices many touch with none).
    pub fn start_from(&mut self, data: &QpData, x: &[f64], y: &[f64]) {
        self.core.carry = false;
        let n = x.len();
        let mut g = data.q.clone();
        data.p_upper.sym_upper_mul_add(x, &mut g);
        for k in 0..data.a_eq.v.len() {
            g[data.a_eq.j[k]] += data.a_eq.v[k] * y[data.a_eq.i[k]];
        }
        let gmax = g.iter().fold(0.0f64, |a, v| a.max(v.abs()));
        let st: Vec<Status> = (0..n)
            .map(|k| {
                let (lb, ub) = (data.lb[k], data.ub[k]);
                let tol = 1e-7 * bound_scale(lb, ub);
                // The bound multiplier z = −g: positive at an upper bound, negative at a
                // lower one.
                let strong = 1e-6 * gmax;
                if ub.is_finite() && ub - x[k] <= tol && -g[k] > strong {
                    UPPER
                } else if lb.is_finite() && x[k] - lb <= tol && g[k] > strong {
                    LOWER
                } else {
                    FREE
                }
            })
            .collect();
        self.core.st = self.pre.free.iter().map(|&c| st[c]).collect();
        self.core.x = self.pre.free.iter().map(|&c| x[c]).collect();
        self.core.y = self.pre.kept.iter().map(|&r| y[r]).collect();
        if self.core.refactor().is_err() {
            self.core.st = vec![FREE; self.core.n];
            let _ = self.core.refactor();
        }
        self.store_warm(n);
    }

    /// Keep the core's working set in the original variables' indices.
    fn store_warm(&mut self, n_full: usize) {
        self.warm.clear();
        self.warm.resize(n_full, FREE);
        for (k, &c) in self.pre.free.iter().enumerate() {
            self.warm[c] = self.core.st[k];
        }
    }

    /// Forget the point, the multipliers and the working set.
    fn reset(&mut self) {
        let c = &mut self.core;
        c.carry = false;
        c.st = vec![FREE; c.n];
        c.x = vec![0.0; c.n];
        c.y = vec![0.0; c.m];
        let _ = c.refactor();
    }
}

impl QpBackend for ActiveSetQp {
    fn setup(&mut self, data: &QpData) -> Result<(), QpSetupError> {
        validate(data)?;
        let pre = Presolved::with_caches(data, &mut self.caches);
        let red = pre.reduced(data);
        let nr = pre.free.len();
        // Carry the working set over in the reduced indices of this setup.
        let st: Vec<Status> = if self.warm.len() == data.q.len() {
            pre.free.iter().map(|&c| self.warm[c]).collect()
        } else {
            vec![FREE; nr]
        };
        self.core.st = st;
        let mut p_csc = self.caches.p.to_csc(&red.p_upper);
        p_csc.m = nr;
        let a_csc = self.caches.a.to_csc(&red.a);
        self.core.load(p_csc, a_csc, red.b, red.lb, red.ub);
        if self.y_guess.len() == data.b_eq.len() {
            self.core.y = pre.kept.iter().map(|&r| self.y_guess[r]).collect();
        }
        self.pre = pre;
        self.q_full = data.q.clone();
        self.ready = self.core.refactor().is_ok();
        if !self.ready {
            // A warm set that does not factor is dropped; a cold one must.
            self.core.st = vec![FREE; nr];
            self.ready = self.core.refactor().is_ok();
        }
        if !self.ready {
            return Err(QpSetupError("the KKT matrix could not be factored".into()));
        }
        Ok(())
    }

    fn update_q(&mut self, q: &[f64]) {
        self.q_full.copy_from_slice(q);
    }

    fn solve(&mut self) -> QpSolution {
        if self.pre.infeasible {
            return self.pre.infeasible_solution();
        }
        if !self.ready {
            let mut sol = self.pre.infeasible_solution();
            sol.status = QpStatus::NumericalError;
            return sol;
        }
        self.pre.reduced_q(&self.q_full, &mut self.core.q);
        self.core.changes = 0;
        let max_changes = (2 * self.core.n + 50) as u32;
        let mut result = self.core.solve(max_changes);
        if matches!(result, Err(Fail::Numerical(_))) {
            // A start whose border went bad: once more from nothing.
            self.reset();
            self.core.changes = 0;
            result = self.core.solve(max_changes);
        }
        if result.is_err() {
            let residual = self.core.certify().1;
            tracing::debug!(
                changes = self.core.changes,
                outer = self.core.outer,
                penalty = self.core.pen,
                residual,
                "active-set solve gave up"
            );
        }
        let status = match &result {
            Ok(()) => QpStatus::Solved,
            Err(Fail::MaxIter) => QpStatus::MaxIterations,
            Err(Fail::Numerical(why)) => {
                tracing::debug!(reason = why, "active-set QP failed numerically");
                QpStatus::NumericalError
            }
        };
        let (x, y_eq) = self.pre.recover(&self.core.x, &self.core.y, &self.q_full);
        if result.is_err() {
            // Do not carry a broken start into the next solve.
            self.reset();
        }
        self.store_warm(self.q_full.len());
        QpSolution {
            status,
            x,
            y_eq,
            y_in: Vec::new(),
            iterations: self.core.changes + self.core.outer,
            reference_fallback: false,
        }
    }

    fn active_set(&self) -> Option<Vec<i8>> {
        (!self.warm.is_empty()).then(|| self.warm.clone())
    }

    /// Also forgets the multipliers, so that a step started from the same working set and
    /// tuning ([`QpBackend::set_tuning`]) takes the same path whatever came before
    /// (rolled-back steps). The penalty is kept
    /// for a working set of the same variables (the next time step's, shifted): it has
    /// adapted to the degeneracy of these problems, and starting it again from
    /// [`PENALTY`] costs each step's first QP several refactorizations. A rolled-back
    /// step sets it back with [`QpBackend::set_tuning`].
    fn set_active_set(&mut self, s: Vec<i8>) {
        self.core.carry = false;
        if s.len() != self.warm.len() {
            self.core.pen = PENALTY;
        }
        self.core.equil_warm = false;
        self.warm = s;
        self.core.y.iter_mut().for_each(|v| *v = 0.0);
    }

    fn set_multipliers(&mut self, y: &[f64]) {
        self.y_guess.clear();
        self.y_guess.extend_from_slice(y);
    }

    fn tuning(&self) -> Option<f64> {
        Some(self.core.pen)
    }

    /// Takes effect with the next setup, which refactors with it (a rolled-back step is
    /// always set up again).
    fn set_tuning(&mut self, t: f64) {
        self.core.set_penalty(t);
    }

    fn work(&self) -> QpWork {
        QpWork {
            factorizations: self.core.factorizations.into(),
            solves: self.core.k0_solves,
        }
    }
}

/// [`ActiveSetQp`], and Clarabel for any QP it cannot solve.
///
/// Clarabel is set up only when needed (then once per outer iteration), so the fast path
/// pays nothing for the fallback but a copy of the data. After a fallback the next QP is
/// tried once more with the active-set method, started from the bounds that Clarabel's
/// solution holds with clear multipliers, its point and its multipliers; if that fails
/// too, Clarabel solves the rest of the outer iteration. Failed attempts so cost at most
/// two per outer iteration.
#[derive(Default)]
pub struct ActiveSetWithFallback {
    fast: ActiveSetQp,
    fast_ready: bool,
    reference: ClarabelQp,
    reference_ready: bool,
    data: QpData,
    mode: Mode,
}

/// Which backend the next solve of this outer iteration uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
enum Mode {
    /// The active-set backend.
    #[default]
    Fast,
    /// The active-set backend, once, from the working set of Clarabel's last solution;
    /// if that fails, Clarabel for the rest of the outer iteration.
    Retry,
    /// Clarabel until the next setup.
    Reference,
}

impl ActiveSetWithFallback {
    /// A backend with no working set yet.
    pub fn new() -> Self {
        Self::default()
    }
}

impl QpBackend for ActiveSetWithFallback {
    fn setup(&mut self, data: &QpData) -> Result<(), QpSetupError> {
        validate(data)?;
        self.data.clone_from(data);
        self.reference_ready = false;
        self.mode = Mode::Fast;
        self.fast_ready = match self.fast.setup(data) {
            Ok(()) => true,
            Err(e) => {
                tracing::warn!(error = %e, "active-set setup failed; using Clarabel");
                false
            }
        };
        Ok(())
    }

    /// A set-up fast backend keeps the linear term, and `data.q` takes it only when
    /// Clarabel is needed: one copy of `q` fewer per solve.
    fn update_q(&mut self, q: &[f64]) {
        if self.fast_ready {
            self.fast.update_q(q);
        } else {
            self.data.q.copy_from_slice(q);
        }
    }

    fn solve(&mut self) -> QpSolution {
        if self.fast_ready && self.mode != Mode::Reference {
            let sol = self.fast.solve();
            if sol.status.usable() {
                self.mode = Mode::Fast;
                return sol;
            }
            tracing::debug!(status = ?sol.status, "active-set QP failed; solving it with Clarabel");
        }
        if self.fast_ready {
            self.data.q.copy_from_slice(&self.fast.q_full);
        }
        let reseed = self.mode == Mode::Fast;
        self.mode = if self.mode == Mode::Fast {
            Mode::Retry
        } else {
            Mode::Reference
        };
        if self.reference_ready {
            self.reference.update_q(&self.data.q);
        } else if let Err(e) = self.reference.setup(&self.data) {
            tracing::warn!(error = %e, "Clarabel setup failed");
            return QpSolution {
                status: QpStatus::NumericalError,
                x: vec![0.0; self.data.q.len()],
                y_eq: vec![0.0; self.data.b_eq.len()],
                y_in: Vec::new(),
                iterations: 0,
                reference_fallback: true,
            };
        } else {
            self.reference_ready = true;
        }
        let mut sol = self.reference.solve();
        sol.reference_fallback = true;
        if reseed && sol.status.usable() {
            self.fast.start_from(&self.data, &sol.x, &sol.y_eq);
        }
        sol
    }

    fn active_set(&self) -> Option<Vec<i8>> {
        self.fast.active_set()
    }

    fn set_active_set(&mut self, status: Vec<i8>) {
        self.mode = Mode::Fast;
        self.fast.set_active_set(status)
    }

    fn set_multipliers(&mut self, y: &[f64]) {
        self.fast.set_multipliers(y)
    }

    fn tuning(&self) -> Option<f64> {
        self.fast.tuning()
    }

    fn set_tuning(&mut self, t: f64) {
        self.fast.set_tuning(t)
    }

    fn work(&self) -> QpWork {
        self.fast.work()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::qp::kkt_errors;
    use crate::sparse::Triplets;

    /// A deterministic generator, so the cases are the same on every run.
    struct Lcg(u64);
    impl Lcg {
        fn next(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((self.0 >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        }
    }

    /// LP-like QPs as the end satellites': `P = 2I` plus a little coupling, boxes that are
    /// tiny against the linear term, so the optimum is a vertex with more active bounds than
    /// free directions; equality rows through a known interior point.
    fn lp_like(seed: u64, n: usize, m: usize) -> QpData {
        let mut g = Lcg(seed);
        let mut p = Triplets::new(n, n);
        for k in 0..n {
            p.push(k, k, 2.0);
            if k + 1 < n {
                p.push(k, k + 1, 0.1 * g.next());
            }
        }
        let mut a = Triplets::new(m, n);
        let x0: Vec<f64> = (0..n).map(|_| 0.5e-3 * g.next()).collect();
        let mut b = vec![0.0; m];
        for r in 0..m {
            for _ in 0..4 {
                let c = ((g.next() + 1.0) * 0.5 * n as f64) as usize % n;
                let v = g.next();
                a.push(r, c, v);
                b[r] += v * x0[c];
            }
            // A chain so the rows stay independent.
            a.push(r, r, 1.0);
            b[r] += x0[r];
        }
        QpData {
            p_upper: p,
            q: (0..n).map(|_| g.next()).collect(),
            a_eq: a,
            b_eq: b,
            lb: vec![-1e-3; n],
            ub: (0..n)
                .map(|k| if k % 7 == 3 { f64::INFINITY } else { 1e-3 })
                .collect(),
            ..Default::default()
        }
    }

    fn check(data: &QpData, sol: &QpSolution, what: &str) {
        assert!(sol.status.usable(), "{what}: {:?}", sol.status);
        let e = kkt_errors(data, &sol.x, &sol.y_eq, 1e-12);
        assert!(e.equality <= 1e-9, "{what}: {e:?}");
        assert!(e.bound_rel <= 1e-12, "{what}: {e:?}");
        assert!(e.stationarity_rel <= 1e-9, "{what}: {e:?}");
        // Weak duality against Clarabel's point: f(x) + y*ᵀ(Ax − b) ≥ f* for x within the
        // bounds, so Clarabel (feasible to ~1e-10) cannot beat the exact optimum by more
        // than its equality residual times the multipliers.
        let mut reference = ClarabelQp::default();
        reference.setup(data).unwrap();
        let r = reference.solve();
        let er = kkt_errors(data, &r.x, &r.y_eq, 1e-6);
        let mut corrected = er.objective;
        for k in 0..data.a_eq.v.len() {
            corrected += sol.y_eq[data.a_eq.i[k]] * data.a_eq.v[k] * r.x[data.a_eq.j[k]];
        }
        for (y, b) in sol.y_eq.iter().zip(&data.b_eq) {
            corrected -= y * b;
        }
        assert!(
            (e.objective - corrected).abs() <= 1e-9,
            "{what}: objective {} vs Clarabel {} (corrected {corrected})",
            e.objective,
            er.objective
        );
    }

    #[test]
    fn lp_like_qps_cold_and_warm_satisfy_kkt_works() {
        let mut degenerate = 0;
        for seed in 0..20 {
            let mut data = lp_like(seed, 40, 12);
            let mut qp = ActiveSetQp::new();
            qp.setup(&data).unwrap();
            let sol = qp.solve();
            check(&data, &sol, &format!("seed {seed} cold"));
            let active = qp.active_set().unwrap();
            let n_active = active.iter().filter(|&&s| s != 0).count();
            // Degenerate vertices: as many active bounds as free directions (n − m) or more.
            if n_active >= 40 - 12 {
                degenerate += 1;
            }
            // ADMM-like: small moves of q, solved from the previous working set.
            let mut g = Lcg(seed + 1000);
            for k in 0..10 {
                for v in data.q.iter_mut() {
                    *v += 0.05 * g.next();
                }
                qp.update_q(&data.q);
                let sol = qp.solve();
                check(&data, &sol, &format!("seed {seed} warm {k}"));
            }
        }
        assert!(
            degenerate >= 5,
            "only {degenerate} of 20 cases are degenerate"
        );
    }

    /// `lp_like` plus inequality rows through an interior point, some one-sided, some
    /// two-sided, so that at the optimum some are active at either side and some not.
    fn with_rows(seed: u64, n: usize, m: usize, m_in: usize) -> QpData {
        let mut data = lp_like(seed, n, m);
        let mut g = Lcg(seed + 77);
        let mut a = Triplets::new(m_in, n);
        for r in 0..m_in {
            for _ in 0..3 {
                let c = ((g.next() + 1.0) * 0.5 * n as f64) as usize % n;
                a.push(r, c, g.next());
            }
        }
        // The rows pass through 0 (inside the boxes) with room 2e-4 on either side.
        data.l_in = (0..m_in)
            .map(|r| if r % 3 == 0 { f64::NEG_INFINITY } else { -2e-4 })
            .collect();
        data.u_in = (0..m_in)
            .map(|r| if r % 3 == 1 { f64::INFINITY } else { 2e-4 })
            .collect();
        data.a_in = a;
        // Equalities through 0 as well, so that x = 0 is feasible.
        data.b_eq.iter_mut().for_each(|b| *b = 0.0);
        data
    }

    /// Inequality rows through slacks: the active-set backend's answer satisfies the slack
    /// form's KKT conditions (so the original problem's, with `y_in` the slack rows'
    /// multipliers) to the same tolerances as without rows, matches Clarabel's objective,
    /// and activates rows at both sides.
    #[test]
    fn inequality_rows_through_slacks_satisfy_kkt_works() {
        use crate::qp::{slack_form, InequalityRows};
        let (mut at_lower, mut at_upper, mut inactive) = (0, 0, 0);
        for seed in 0..12 {
            let mut data = with_rows(seed, 40, 8, 20);
            let mut qp = InequalityRows::new(ActiveSetQp::new());
            qp.setup(&data).unwrap();
            let mut g = Lcg(seed + 500);
            for k in 0..6 {
                let sol = qp.solve();
                let what = format!("seed {seed} solve {k}");
                let slack = slack_form(&data);
                let mut ax = vec![0.0; data.m_in()];
                for e in 0..data.a_in.v.len() {
                    ax[data.a_in.i[e]] += data.a_in.v[e] * sol.x[data.a_in.j[e]];
                }
                let xs: Vec<f64> = sol.x.iter().chain(&ax).copied().collect();
                let ys: Vec<f64> = sol.y_eq.iter().chain(&sol.y_in).copied().collect();
                let full = QpSolution {
                    x: xs,
                    y_eq: ys,
                    ..sol.clone()
                };
                check(&slack, &full, &what);
                for (r, &y) in sol.y_in.iter().enumerate() {
                    let tol = 1e-12;
                    if y > 1e-9 {
                        assert!((ax[r] - data.u_in[r]).abs() <= tol, "{what}: row {r}");
                        at_upper += 1;
                    } else if y < -1e-9 {
                        assert!((ax[r] - data.l_in[r]).abs() <= tol, "{what}: row {r}");
                        at_lower += 1;
                    } else {
                        inactive += 1;
                    }
                }
                for v in data.q.iter_mut() {
                    *v += 0.05 * g.next();
                }
                qp.update_q(&data.q);
            }
        }
        assert!(
            at_lower > 20 && at_upper > 20 && inactive > 20,
            "rows at lower {at_lower}, at upper {at_upper}, inactive {inactive}"
        );
    }

    #[test]
    fn infeasible_box_is_reported_works() {
        let mut data = lp_like(3, 10, 4);
        // Rows that ask for more than the boxes allow.
        for b in data.b_eq.iter_mut() {
            *b = 1.0;
        }
        let mut qp = ActiveSetQp::new();
        qp.setup(&data).unwrap();
        assert!(!qp.solve().status.usable());
        // The wrapper then asks Clarabel, which agrees it is infeasible.
        let mut w = ActiveSetWithFallback::new();
        w.setup(&data).unwrap();
        let s = w.solve();
        assert!(s.reference_fallback && !s.status.usable());
    }

    #[test]
    fn working_set_carries_over_and_can_be_replaced_works() {
        let data = lp_like(7, 30, 8);
        let mut qp = ActiveSetQp::new();
        qp.setup(&data).unwrap();
        let cold = qp.solve();
        let cold_changes = cold.iterations;
        // Same problem again from its own optimal working set: no change at all.
        qp.setup(&data).unwrap();
        let warm = qp.solve();
        assert_eq!(warm.iterations, 1, "one verification pass, no change");
        assert!(cold_changes > 1);
        for (a, b) in cold.x.iter().zip(&warm.x) {
            assert!((a - b).abs() <= 1e-12);
        }
        // A wrong working set is corrected, not trusted.
        qp.set_active_set(vec![1; 30]);
        qp.setup(&data).unwrap();
        check(&data, &qp.solve(), "from an all-upper working set");
    }
}
