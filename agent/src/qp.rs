//! Convex QP backends for the inner (ADMM) subproblems.
//!
//! The problem is
//! `min ½ xᵀPx + qᵀx  s.t.  A_eq x = b_eq,  l_in ≤ A_in x ≤ u_in,  lb ≤ x ≤ ub`
//! with `P` given by its upper triangle. Inside ADMM only `q` changes, so a backend is
//! [`setup`](QpBackend::setup) once per outer iteration and then
//! [`update_q`](QpBackend::update_q)'d: the matrices are never rebuilt in the inner loop.
//!
//! The backends themselves take equality rows and bounds only; [`InequalityRows`] gives
//! any of them general inequality rows through slack variables.

use crate::sparse::{CscCache, Triplets};
use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};

/// One QP's data. Infinite bounds mean "no bound".
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct QpData {
    /// Upper triangle of the (positive definite) Hessian, `n × n`.
    pub p_upper: Triplets,
    /// Linear term, length `n`.
    pub q: Vec<f64>,
    /// Equality constraint matrix, `m_eq × n`.
    pub a_eq: Triplets,
    /// Equality right-hand side, length `m_eq`.
    pub b_eq: Vec<f64>,
    /// Lower bounds, length `n` (`-inf` for none).
    pub lb: Vec<f64>,
    /// Upper bounds, length `n` (`+inf` for none).
    pub ub: Vec<f64>,
    /// General inequality rows `l_in ≤ A_in x ≤ u_in`, `m_in × n` (none: `0 × 0`).
    #[serde(default)]
    pub a_in: Triplets,
    /// Lower sides of the inequality rows, length `m_in` (`-inf` for none).
    #[serde(default)]
    pub l_in: Vec<f64>,
    /// Upper sides of the inequality rows, length `m_in` (`+inf` for none).
    #[serde(default)]
    pub u_in: Vec<f64>,
}

impl QpData {
    /// Number of general inequality rows.
    pub fn m_in(&self) -> usize {
        self.l_in.len()
    }
}

/// How a QP solve ended. Non-convergence is a status, not an error.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum QpStatus {
    /// Solved to the requested accuracy.
    Solved,
    /// Solved to reduced accuracy; the solution is used.
    AlmostSolved,
    /// Iteration or time limit reached.
    MaxIterations,
    /// Certified (or nearly certified) infeasible.
    Infeasible,
    /// The backend failed numerically.
    NumericalError,
}

impl QpStatus {
    /// Whether the returned point may be used as a solution.
    pub fn usable(self) -> bool {
        matches!(self, QpStatus::Solved | QpStatus::AlmostSolved)
    }
}

/// Result of one solve.
#[derive(Debug, Clone)]
pub struct QpSolution {
    /// Status.
    pub status: QpStatus,
    /// Primal solution, length `n`.
    pub x: Vec<f64>,
    /// Multipliers of the equality rows, in the convention `Px + q + A_eqᵀ y = 0` (plus
    /// bound terms), i.e. for the Lagrangian `f + yᵀ(A_eq x − b_eq)`.
    pub y_eq: Vec<f64>,
    /// Multipliers of the inequality rows in the same convention (`Px + q + A_eqᵀy_eq +
    /// A_inᵀy_in + z = 0`): `≥ 0` where a row is at its upper side, `≤ 0` at its lower side.
    pub y_in: Vec<f64>,
    /// Backend iterations (interior-point iterations, or active-set changes).
    pub iterations: u32,
    /// The fast backend failed and the reference (Clarabel) produced this solution.
    pub reference_fallback: bool,
}

/// A QP solver that is set up once and re-solved with new linear terms.
pub trait QpBackend: Send {
    /// Build the solver for `data` (matrices, bounds and the initial `q`).
    fn setup(&mut self, data: &QpData) -> Result<(), QpSetupError>;
    /// Replace the linear term; the matrices stay.
    fn update_q(&mut self, q: &[f64]);
    /// Solve with the current data.
    fn solve(&mut self) -> QpSolution;
    /// The working set of the last solve, per variable (−1 lower, 0 free, +1 upper), for
    /// backends that warm-start from one.
    fn active_set(&self) -> Option<Vec<i8>> {
        None
    }
    /// Start the next solve from this working set (same variable order as the data).
    fn set_active_set(&mut self, _status: Vec<i8>) {}
    /// Multipliers to start the next setup's first solve from, for backends that
    /// warm-start from them: the equality rows', then the inequality rows' (same order as
    /// the data).
    fn set_multipliers(&mut self, _y: &[f64]) {}
    /// The backend's adaptive tuning after the last solve (the active-set backend's
    /// equality penalty), for backends that carry one from solve to solve. Saved with the
    /// working set so that a step solved again after a rollback starts from the same one.
    fn tuning(&self) -> Option<f64> {
        None
    }
    /// Start the next solve from this tuning (from [`QpBackend::tuning`]).
    fn set_tuning(&mut self, _t: f64) {}
    /// Linear algebra done since the backend was made, for backends that count it.
    fn work(&self) -> QpWork {
        QpWork::default()
    }
}

/// A backend's linear-algebra work ([`QpBackend::work`]): deterministic for a given QP
/// sequence, so two versions of the solver can be compared without timing noise.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct QpWork {
    /// Numeric factorizations of the KKT matrix.
    pub factorizations: u64,
    /// Back-substitutions with its factors.
    pub solves: u64,
}

impl std::ops::Sub for QpWork {
    type Output = QpWork;
    /// The work between two readings of the same backend (its counters never go back).
    fn sub(self, o: QpWork) -> QpWork {
        debug_assert!(
            self.factorizations >= o.factorizations && self.solves >= o.solves,
            "work counters went back: {self:?} after {o:?}"
        );
        QpWork {
            factorizations: self.factorizations.saturating_sub(o.factorizations),
            solves: self.solves.saturating_sub(o.solves),
        }
    }
}

/// Setting a backend up failed (malformed data); distinct from a solve that does not converge.
#[derive(Debug, thiserror::Error)]
#[error("QP setup failed: {0}")]
pub struct QpSetupError(pub String);

/// Check dimensions and finiteness of QP data.
pub(crate) fn validate(data: &QpData) -> Result<(), QpSetupError> {
    let n = data.q.len();
    let m_eq = data.b_eq.len();
    if data.p_upper.rows != n || data.p_upper.cols != n {
        return Err(QpSetupError(format!(
            "P is {}x{}, q has {n} entries",
            data.p_upper.rows, data.p_upper.cols
        )));
    }
    if data.a_eq.rows != m_eq || data.a_eq.cols != n || data.lb.len() != n || data.ub.len() != n {
        return Err(QpSetupError("constraint dimensions do not match".into()));
    }
    let m_in = data.m_in();
    if data.u_in.len() != m_in
        || (m_in > 0 || data.a_in.rows > 0) && (data.a_in.rows != m_in || data.a_in.cols != n)
    {
        return Err(QpSetupError(
            "inequality row dimensions do not match".into(),
        ));
    }
    if data.a_in.v.iter().any(|v| !v.is_finite())
        || data.l_in.iter().chain(&data.u_in).any(|v| v.is_nan())
    {
        return Err(QpSetupError(
            "non-finite entry in the inequality rows".into(),
        ));
    }
    if data
        .q
        .iter()
        .chain(&data.b_eq)
        .chain(&data.p_upper.v)
        .chain(&data.a_eq.v)
        .any(|v| !v.is_finite())
    {
        return Err(QpSetupError("non-finite entry in P, q, A or b".into()));
    }
    Ok(())
}

/// A variable's natural size for scaling and tolerances: the half-width of its bound
/// interval, capped at 1 (1 for unbounded or one-sided variables).
pub(crate) fn bound_scale(lb: f64, ub: f64) -> f64 {
    let half = 0.5 * (ub - lb);
    if half.is_finite() && half > 0.0 {
        half.min(1.0)
    } else {
        1.0
    }
}

/// Row `r` of a flat row list ([`Presolved`]'s `row_ptr`, `row_entries`).
fn row_of<'a>(ptr: &[usize], entries: &'a [(usize, f64)], r: usize) -> &'a [(usize, f64)] {
    &entries[ptr[r]..ptr[r + 1]]
}

/// `(group, entry)` pairs as one flat list by group (a stable counting sort, so each
/// group keeps its entries' order), for [`row_of`].
fn group(groups: usize, items: Vec<(usize, (usize, f64))>) -> (Vec<usize>, Vec<(usize, f64)>) {
    let mut ptr = vec![0usize; groups + 1];
    for &(g, _) in &items {
        ptr[g + 1] += 1;
    }
    for g in 0..groups {
        ptr[g + 1] += ptr[g];
    }
    let mut next = ptr.clone();
    let mut out = vec![(0, 0.0); items.len()];
    for (g, e) in items {
        out[next[g]] = e;
        next[g] += 1;
    }
    (ptr, out)
}

/// A presolved QP: fixed variables and singleton rows eliminated (see [`ClarabelQp`]).
#[derive(Default, Clone)]
pub(crate) struct Presolved {
    m_eq: usize,
    /// Original index of each reduced variable.
    pub free: Vec<usize>,
    /// Values of eliminated variables (zero at free positions).
    x_fixed: Vec<f64>,
    /// `P x_fixed` (full length): the fixed variables' contribution to the free gradient.
    p_x_fixed: Vec<f64>,
    /// Equality rows kept, in order (original indices).
    pub kept: Vec<usize>,
    /// Rows that fixed a variable: (row, column, coefficient), in elimination order.
    eliminated: Vec<(usize, usize, f64)>,
    /// Rows as sparse lists (duplicates summed, zeros dropped): row `r` is
    /// `row_entries[row_ptr[r]..row_ptr[r + 1]]`. One flat list rather than a vector per
    /// row: building and dropping 800 small vectors was a tenth of a setup.
    row_ptr: Vec<usize>,
    row_entries: Vec<(usize, f64)>,
    /// Per eliminated row (in `eliminated`'s order), the terms of the stationarity
    /// residual of its variable: `P` entries `(column, value)` and kept rows' `A` entries
    /// `(row, value)`, those of row `e` at `elim_p_ptr[e]..elim_p_ptr[e + 1]` (and the same
    /// for `A`). Recovery needs that residual there only, at every solve.
    elim_p_ptr: Vec<usize>,
    elim_p: Vec<(usize, f64)>,
    elim_a_ptr: Vec<usize>,
    elim_a: Vec<(usize, f64)>,
    /// Position in `eliminated` of each variable fixed by a row (`usize::MAX`: none).
    elim_pos: Vec<usize>,
    /// Presolve proved the constraints inconsistent.
    pub infeasible: bool,
}

/// The patterns of a setup's sparse conversions (rows of `A`, and the reduced `P` and `A`
/// in compressed columns), kept from one setup to the next: in a run they are the same
/// every outer iteration, and sorting them was a fifth of a setup.
#[derive(Debug, Clone, Default)]
pub struct PresolveCaches {
    pub(crate) a_rows: CscCache,
    pub(crate) p: CscCache,
    pub(crate) a: CscCache,
}

/// The reduced problem in the free variables (unscaled).
pub(crate) struct Reduced {
    pub p_upper: Triplets,
    pub a: Triplets,
    pub b: Vec<f64>,
    pub lb: Vec<f64>,
    pub ub: Vec<f64>,
}

impl Presolved {
    /// Eliminate fixed variables, then repeatedly singleton rows (fixing their variable)
    /// and empty rows (checked for consistency).
    pub fn new(data: &QpData) -> Self {
        Self::with_caches(data, &mut PresolveCaches::default())
    }

    /// [`Presolved::new`], with the sparse conversions' patterns kept in `caches` (a
    /// backend set up once per outer iteration sees the same patterns every time).
    pub fn with_caches(data: &QpData, caches: &mut PresolveCaches) -> Self {
        let n = data.q.len();
        let m_eq = data.b_eq.len();
        let mut row_ptr = Vec::with_capacity(m_eq + 1);
        let mut row_entries = Vec::with_capacity(data.a_eq.v.len());
        {
            let mut t = Triplets::new(data.a_eq.cols, data.a_eq.rows);
            for k in 0..data.a_eq.v.len() {
                t.push_unchecked(data.a_eq.j[k], data.a_eq.i[k], data.a_eq.v[k]);
            }
            let csr = caches.a_rows.to_csc(&t); // columns of Aᵀ = rows of A, sorted and summed
            row_ptr.push(0);
            for r in 0..m_eq {
                for p in csr.colptr[r]..csr.colptr[r + 1] {
                    if csr.nzval[p] != 0.0 {
                        row_entries.push((csr.rowval[p], csr.nzval[p]));
                    }
                }
                row_ptr.push(row_entries.len());
            }
        }
        let mut fixed: Vec<bool> = (0..n).map(|k| data.lb[k] == data.ub[k]).collect();
        let mut x_fixed: Vec<f64> = (0..n)
            .map(|k| if fixed[k] { data.lb[k] } else { 0.0 })
            .collect();
        let mut alive = vec![true; m_eq];
        let mut eliminated = Vec::new();
        let mut infeasible = false;
        loop {
            let mut changed = false;
            for r in 0..m_eq {
                if !alive[r] {
                    continue;
                }
                let mut free_entry = None;
                let mut n_free = 0;
                let mut rhs = data.b_eq[r];
                let mut size = data.b_eq[r].abs();
                for &(c, a) in row_of(&row_ptr, &row_entries, r) {
                    if fixed[c] {
                        rhs -= a * x_fixed[c];
                        size = size.max((a * x_fixed[c]).abs());
                    } else {
                        n_free += 1;
                        free_entry = Some((c, a));
                    }
                }
                let tol = 1e-9 * (1.0 + size);
                match (n_free, free_entry) {
                    (0, _) => {
                        infeasible |= rhs.abs() > tol;
                        alive[r] = false;
                        changed = true;
                    }
                    (1, Some((c, a))) => {
                        let v = rhs / a;
                        let slack = tol / a.abs();
                        infeasible |= v < data.lb[c] - slack || v > data.ub[c] + slack;
                        fixed[c] = true;
                        x_fixed[c] = v.clamp(data.lb[c], data.ub[c]);
                        alive[r] = false;
                        eliminated.push((r, c, a));
                        changed = true;
                    }
                    _ => {}
                }
            }
            if !changed {
                break;
            }
        }
        let mut p_x_fixed = vec![0.0; n];
        data.p_upper.sym_upper_mul_add(&x_fixed, &mut p_x_fixed);
        let mut elim_pos = vec![usize::MAX; n];
        for (e, &(_, c, _)) in eliminated.iter().enumerate() {
            elim_pos[c] = e;
        }
        let (mut elim_p, mut elim_a) = (Vec::new(), Vec::new());
        if !eliminated.is_empty() {
            let t = &data.p_upper;
            for k in 0..t.v.len() {
                let (i, j, v) = (t.i[k], t.j[k], t.v[k]);
                if elim_pos[i] != usize::MAX {
                    elim_p.push((elim_pos[i], (j, v)));
                }
                if i != j && elim_pos[j] != usize::MAX {
                    elim_p.push((elim_pos[j], (i, v)));
                }
            }
            for r in (0..m_eq).filter(|&r| alive[r]) {
                for &(c, v) in row_of(&row_ptr, &row_entries, r) {
                    if elim_pos[c] != usize::MAX {
                        elim_a.push((elim_pos[c], (r, v)));
                    }
                }
            }
        }
        let (elim_p_ptr, elim_p) = group(eliminated.len(), elim_p);
        let (elim_a_ptr, elim_a) = group(eliminated.len(), elim_a);
        Presolved {
            m_eq,
            free: (0..n).filter(|&k| !fixed[k]).collect(),
            x_fixed,
            p_x_fixed,
            kept: (0..m_eq).filter(|&r| alive[r]).collect(),
            eliminated,
            row_ptr,
            row_entries,
            elim_p_ptr,
            elim_p,
            elim_a_ptr,
            elim_a,
            elim_pos,
            infeasible,
        }
    }

    fn row(&self, r: usize) -> &[(usize, f64)] {
        row_of(&self.row_ptr, &self.row_entries, r)
    }

    /// The reduced problem (unscaled).
    pub fn reduced(&self, data: &QpData) -> Reduced {
        let n = data.q.len();
        let nr = self.free.len();
        let mut pos = vec![usize::MAX; n];
        for (k, &c) in self.free.iter().enumerate() {
            pos[c] = k;
        }
        let mut a = Triplets::new(self.kept.len(), nr);
        let mut b = Vec::with_capacity(self.kept.len());
        for (row, &r) in self.kept.iter().enumerate() {
            let mut rhs = data.b_eq[r];
            for &(c, v) in self.row(r) {
                if pos[c] == usize::MAX {
                    rhs -= v * self.x_fixed[c];
                } else {
                    a.push(row, pos[c], v);
                }
            }
            b.push(rhs);
        }
        let mut p = Triplets::new(nr, nr);
        for k in 0..data.p_upper.v.len() {
            let (i, j) = (pos[data.p_upper.i[k]], pos[data.p_upper.j[k]]);
            if i != usize::MAX && j != usize::MAX {
                p.push_sym_upper(i, j, data.p_upper.v[k]);
            }
        }
        Reduced {
            p_upper: p,
            a,
            b,
            lb: self.free.iter().map(|&c| data.lb[c]).collect(),
            ub: self.free.iter().map(|&c| data.ub[c]).collect(),
        }
    }

    /// Linear term of the reduced problem for the full `q` (unscaled).
    pub fn reduced_q(&self, q: &[f64], out: &mut Vec<f64>) {
        out.clear();
        out.extend(self.free.iter().map(|&k| q[k] + self.p_x_fixed[k]));
    }

    /// Full primal solution and equality multipliers from the reduced ones.
    pub fn recover(&self, x_reduced: &[f64], y_kept: &[f64], q: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let mut x = self.x_fixed.clone();
        for (k, &c) in self.free.iter().enumerate() {
            x[c] = x_reduced[k];
        }
        let mut y = vec![0.0; self.m_eq];
        for (row, &r) in self.kept.iter().enumerate() {
            y[r] = y_kept[row];
        }
        if self.eliminated.is_empty() {
            return (x, y);
        }
        // Stationarity residual g = Px + q + Aᵀy of the kept rows at the eliminated
        // variables; an eliminated row's multiplier makes its variable's entry vanish.
        // Later eliminations never touch earlier-fixed columns' rows, so reverse order
        // resolves each in one pass.
        let mut g: Vec<f64> = self
            .eliminated
            .iter()
            .enumerate()
            .map(|(e, &(_, c, _))| {
                // Accumulated in the order of a full `q + Px + Aᵀy`, term by term.
                let mut g = q[c];
                for &(j, v) in row_of(&self.elim_p_ptr, &self.elim_p, e) {
                    g += v * x[j];
                }
                for &(r, v) in row_of(&self.elim_a_ptr, &self.elim_a, e) {
                    g += v * y[r];
                }
                g
            })
            .collect();
        for (e, &(r, _, a)) in self.eliminated.iter().enumerate().rev() {
            y[r] = -g[e] / a;
            for &(cc, v) in self.row(r) {
                let pe = self.elim_pos[cc];
                if pe != usize::MAX {
                    g[pe] += v * y[r];
                }
            }
        }
        (x, y)
    }

    /// The solution reported when presolve proved infeasibility.
    pub fn infeasible_solution(&self) -> QpSolution {
        QpSolution {
            status: QpStatus::Infeasible,
            x: self.x_fixed.clone(),
            y_eq: vec![0.0; self.m_eq],
            y_in: Vec::new(),
            iterations: 0,
            reference_fallback: false,
        }
    }
}

/// Clarabel (interior point) backend with a small presolve.
///
/// Two transformations keep the QP the same while making it solvable for an interior-point
/// method (Clarabel's own presolve would forbid `update_q`):
/// - **Elimination** ([`Presolved`]). Variables with `lb = ub` are substituted; then,
///   repeatedly, an equality row with a single free variable fixes that variable, and a
///   row with none is checked and dropped. The constellation's reference (r_T, v_T, u_T
///   pinned) makes the radial rows of the reference dynamics two equations for one unknown
///   ω_T(τ): linearly dependent rows, on which Clarabel stalls at its iteration limit. The
///   multipliers of eliminated rows are recovered from stationarity of the variable they fixed.
/// - **Column scaling** `x = D x̃` with `D_k` the half-width of a finite bound interval
///   (capped at 1): thrusts bounded by ±2.4e-7 (internal units) next to angles of order one,
///   with bound multipliers of order 1e6, otherwise stall it too.
pub struct ClarabelQp {
    settings: DefaultSettings<f64>,
    solver: Option<DefaultSolver<f64>>,
    pre: Presolved,
    scale: Vec<f64>,
    q: Vec<f64>,
    q_reduced: Vec<f64>,
}

impl Default for ClarabelQp {
    fn default() -> Self {
        Self::new(
            DefaultSettingsBuilder::default()
                .verbose(false)
                // Updating q in place is only allowed when Clarabel did not transform the problem.
                .presolve_enable(false)
                .input_sparse_dropzeros(false)
                .tol_gap_abs(1e-9)
                .tol_gap_rel(1e-9)
                .tol_feas(1e-9)
                // Clarabel's default static regularization (1e-8) is large next to this
                // problem's scales (thrust bounds 2.4e-7 in internal units): measured on 66
                // recorded satellite QPs it costs 10× the iterations (111 vs 11 per QP) and
                // leaves errors of 3e-4 against a tight solve; 1e-10 leaves 7e-11. At 1e-14 the
                // factorization fails on some of them.
                .static_regularization_constant(1e-10)
                .max_iter(200)
                .build()
                .expect("static Clarabel settings are valid"),
        )
    }
}

impl ClarabelQp {
    /// A backend with the given Clarabel settings (presolve must be off for updates).
    pub fn new(settings: DefaultSettings<f64>) -> Self {
        Self {
            settings,
            solver: None,
            pre: Presolved::default(),
            scale: Vec::new(),
            q: Vec::new(),
            q_reduced: Vec::new(),
        }
    }

    fn reduce_q(&mut self) {
        self.pre.reduced_q(&self.q, &mut self.q_reduced);
        for (q, d) in self.q_reduced.iter_mut().zip(&self.scale) {
            *q *= d;
        }
    }
}

impl QpBackend for ClarabelQp {
    fn setup(&mut self, data: &QpData) -> Result<(), QpSetupError> {
        validate(data)?;
        let pre = Presolved::new(data);
        let red = pre.reduced(data);
        let nr = pre.free.len();
        let d: Vec<f64> = (0..nr).map(|k| bound_scale(red.lb[k], red.ub[k])).collect();
        // Rows: kept equalities (zero cone), then finite bounds (non-negative cone).
        let mut a = Triplets::new(0, nr);
        for k in 0..red.a.v.len() {
            a.push_unchecked(red.a.i[k], red.a.j[k], red.a.v[k] * d[red.a.j[k]]);
        }
        let mut b = red.b.clone();
        let zero_rows = b.len();
        for k in 0..nr {
            if red.ub[k].is_finite() {
                a.push_unchecked(b.len(), k, 1.0);
                b.push(red.ub[k] / d[k]);
            }
        }
        for k in 0..nr {
            if red.lb[k].is_finite() {
                a.push_unchecked(b.len(), k, -1.0);
                b.push(-red.lb[k] / d[k]);
            }
        }
        a.rows = b.len();
        let mut cones = Vec::with_capacity(2);
        if zero_rows > 0 {
            cones.push(SupportedConeT::ZeroConeT(zero_rows));
        }
        if b.len() > zero_rows {
            cones.push(SupportedConeT::NonnegativeConeT(b.len() - zero_rows));
        }
        let mut p = red.p_upper;
        for k in 0..p.v.len() {
            p.v[k] *= d[p.i[k]] * d[p.j[k]];
        }
        let p: CscMatrix<f64> = p.to_csc();
        let a: CscMatrix<f64> = a.to_csc();
        self.pre = pre;
        self.scale = d;
        self.q = data.q.clone();
        self.reduce_q();
        let solver = DefaultSolver::new(&p, &self.q_reduced, &a, &b, &cones, self.settings.clone())
            .map_err(|e| QpSetupError(e.to_string()))?;
        self.solver = Some(solver);
        Ok(())
    }

    fn update_q(&mut self, q: &[f64]) {
        self.q.copy_from_slice(q);
        self.reduce_q();
        let solver = self.solver.as_mut().expect("update_q before setup");
        // Cannot fail: Clarabel's presolve is off and the length is the one given at setup.
        solver
            .update_q(&self.q_reduced)
            .expect("q update allowed: presolve disabled");
    }

    fn solve(&mut self) -> QpSolution {
        if self.pre.infeasible {
            return self.pre.infeasible_solution();
        }
        let solver = self.solver.as_mut().expect("solve before setup");
        solver.solve();
        let s = &solver.solution;
        let status = match s.status {
            SolverStatus::Solved => QpStatus::Solved,
            SolverStatus::AlmostSolved => QpStatus::AlmostSolved,
            SolverStatus::MaxIterations
            | SolverStatus::MaxTime
            | SolverStatus::InsufficientProgress => QpStatus::MaxIterations,
            SolverStatus::PrimalInfeasible
            | SolverStatus::DualInfeasible
            | SolverStatus::AlmostPrimalInfeasible
            | SolverStatus::AlmostDualInfeasible => QpStatus::Infeasible,
            _ => QpStatus::NumericalError,
        };
        let xr: Vec<f64> = s.x.iter().zip(&self.scale).map(|(x, d)| x * d).collect();
        let nk = self.pre.kept.len();
        let (x, y_eq) = self.pre.recover(&xr, &s.z[..nk], &self.q);
        QpSolution {
            status,
            x,
            y_eq,
            y_in: Vec::new(),
            iterations: s.iterations,
            reference_fallback: false,
        }
    }
}

/// General inequality rows for a backend that takes equalities and bounds only.
///
/// `l ≤ A_in x ≤ u` becomes `A_in x − s = 0` with a slack `s` bounded by `[l, u]`, which
/// keeps the inner backend's structure: an active row is a slack at its bound, an inactive
/// one a free slack, whose row then carries a zero multiplier. The slacks have no cost; the
/// active-set backend orders each one right after its row, so that the zero diagonal is
/// never a pivot. Their multipliers are the equality multipliers of the slack rows. Without
/// rows the data goes through unchanged.
///
/// A slack row is scaled by `1 / min(1, u − l)`: the backend drives equality residuals to
/// round-off relative to their rows' size, and an unscaled narrow row would see that
/// residual as a violation of its bounds large against their width.
pub struct InequalityRows<B> {
    inner: B,
    n: usize,
    m_eq: usize,
    m_in: usize,
    q: Vec<f64>,
    /// Per inequality row, the factor its slack row is multiplied by.
    row_scale: Vec<f64>,
}

impl<B: QpBackend> InequalityRows<B> {
    /// Wrap `inner`.
    pub fn new(inner: B) -> Self {
        Self {
            inner,
            n: 0,
            m_eq: 0,
            m_in: 0,
            q: Vec::new(),
            row_scale: Vec::new(),
        }
    }
}

/// The slack form of `data` (see [`InequalityRows`]).
pub fn slack_form(data: &QpData) -> QpData {
    slack_form_scaled(data, &vec![1.0; data.m_in()])
}

/// The factor of each slack row: `1 / (u − l)` for a two-sided row narrower than 1.
fn slack_row_scale(data: &QpData) -> Vec<f64> {
    (0..data.m_in())
        .map(|r| {
            let w = data.u_in[r] - data.l_in[r];
            if w.is_finite() && w > 0.0 && w < 1.0 {
                1.0 / w
            } else {
                1.0
            }
        })
        .collect()
}

/// The slack form with slack row `r` multiplied by `scale[r]`.
fn slack_form_scaled(data: &QpData, scale: &[f64]) -> QpData {
    let (n, m_eq, m_in) = (data.q.len(), data.b_eq.len(), data.m_in());
    let mut p = data.p_upper.clone();
    p.rows = n + m_in;
    p.cols = n + m_in;
    for r in 0..m_in {
        // Explicit zeros: the pattern must hold the diagonal a fixed slack's identity row uses.
        p.push(n + r, n + r, 0.0);
    }
    let mut a = data.a_eq.clone();
    a.rows = m_eq + m_in;
    a.cols = n + m_in;
    for k in 0..data.a_in.v.len() {
        let r = data.a_in.i[k];
        a.push(m_eq + r, data.a_in.j[k], data.a_in.v[k] * scale[r]);
    }
    for (r, &c) in scale.iter().enumerate() {
        a.push(m_eq + r, n + r, -c);
    }
    let mut q = data.q.clone();
    q.resize(n + m_in, 0.0);
    let mut b = data.b_eq.clone();
    b.resize(m_eq + m_in, 0.0);
    QpData {
        p_upper: p,
        q,
        a_eq: a,
        b_eq: b,
        lb: data.lb.iter().chain(&data.l_in).copied().collect(),
        ub: data.ub.iter().chain(&data.u_in).copied().collect(),
        ..Default::default()
    }
}

impl<B: QpBackend> QpBackend for InequalityRows<B> {
    fn setup(&mut self, data: &QpData) -> Result<(), QpSetupError> {
        (self.n, self.m_eq, self.m_in) = (data.q.len(), data.b_eq.len(), data.m_in());
        let no_rows = self.m_in == 0 && data.u_in.is_empty() && data.a_in.rows == 0;
        if no_rows {
            // The inner backend validates the data itself.
            return self.inner.setup(data);
        }
        validate(data)?;
        self.row_scale = slack_row_scale(data);
        let slack = slack_form_scaled(data, &self.row_scale);
        self.q.clone_from(&slack.q);
        self.inner.setup(&slack)
    }
    fn update_q(&mut self, q: &[f64]) {
        if self.m_in == 0 {
            return self.inner.update_q(q);
        }
        self.q[..self.n].copy_from_slice(q);
        self.inner.update_q(&self.q);
    }
    fn solve(&mut self) -> QpSolution {
        let mut sol = self.inner.solve();
        if self.m_in > 0 {
            sol.x.truncate(self.n);
            sol.y_in = sol.y_eq.split_off(self.m_eq.min(sol.y_eq.len()));
            for (y, c) in sol.y_in.iter_mut().zip(&self.row_scale) {
                *y *= c;
            }
        }
        sol.y_in.resize(self.m_in, 0.0);
        sol
    }
    /// The working set of the variables, then of the slacks (the rows' statuses).
    fn active_set(&self) -> Option<Vec<i8>> {
        self.inner.active_set()
    }
    fn set_active_set(&mut self, status: Vec<i8>) {
        self.inner.set_active_set(status)
    }
    /// `y` holds the equality multipliers, then the inequality rows'.
    fn set_multipliers(&mut self, y: &[f64]) {
        if self.row_scale.is_empty() || y.len() != self.m_eq + self.row_scale.len() {
            return self.inner.set_multipliers(y);
        }
        let mut scaled = y.to_vec();
        for (y, c) in scaled[self.m_eq..].iter_mut().zip(&self.row_scale) {
            *y /= c;
        }
        self.inner.set_multipliers(&scaled)
    }
    fn tuning(&self) -> Option<f64> {
        self.inner.tuning()
    }
    fn set_tuning(&mut self, t: f64) {
        self.inner.set_tuning(t)
    }
    fn work(&self) -> QpWork {
        self.inner.work()
    }
}

/// A backend wrapper that records every QP it is given: the data of each setup and the
/// linear terms of the solves after it. Benchmarks and tests replay real QP sequences
/// with it.
pub struct Recording {
    inner: Box<dyn QpBackend>,
    log: std::sync::Arc<std::sync::Mutex<Vec<RecordedSetup>>>,
    active_set: Option<Vec<i8>>,
    multipliers: Option<Vec<f64>>,
}

/// One setup and the linear terms solved with it, in order.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct RecordedSetup {
    /// The data given to `setup` (its `q` is the one of the first solve only if no
    /// `update_q` preceded it).
    pub data: QpData,
    /// The linear term of each solve.
    pub solves: Vec<Vec<f64>>,
    /// The working set given (`set_active_set`) since the previous setup, if any.
    #[serde(default)]
    pub active_set: Option<Vec<i8>>,
    /// The multiplier guess given (`set_multipliers`) since the previous setup, if any.
    #[serde(default)]
    pub multipliers: Option<Vec<f64>>,
}

impl RecordedSetup {
    /// Give `qp` this setup's calls in their order and solve each recorded linear term;
    /// `each` sees every solution, with the backend's work counters after it.
    pub fn replay(&self, qp: &mut dyn QpBackend, mut each: impl FnMut(&QpSolution, QpWork)) {
        if let Some(s) = &self.active_set {
            qp.set_active_set(s.clone());
        }
        if let Some(y) = &self.multipliers {
            qp.set_multipliers(y);
        }
        if qp.setup(&self.data).is_err() {
            return;
        }
        for q in &self.solves {
            qp.update_q(q);
            let sol = qp.solve();
            each(&sol, qp.work());
        }
    }
}

impl Recording {
    /// Record what `inner` is given into `log`.
    pub fn new(
        inner: Box<dyn QpBackend>,
        log: std::sync::Arc<std::sync::Mutex<Vec<RecordedSetup>>>,
    ) -> Self {
        Self {
            inner,
            log,
            active_set: None,
            multipliers: None,
        }
    }
}

impl QpBackend for Recording {
    fn setup(&mut self, data: &QpData) -> Result<(), QpSetupError> {
        self.log.lock().expect("log lock").push(RecordedSetup {
            data: data.clone(),
            solves: Vec::new(),
            active_set: self.active_set.take(),
            multipliers: self.multipliers.take(),
        });
        self.inner.setup(data)
    }
    fn update_q(&mut self, q: &[f64]) {
        if let Some(last) = self.log.lock().expect("log lock").last_mut() {
            last.data.q.clear();
            last.data.q.extend_from_slice(q);
        }
        self.inner.update_q(q)
    }
    fn solve(&mut self) -> QpSolution {
        if let Some(last) = self.log.lock().expect("log lock").last_mut() {
            let q = last.data.q.clone();
            last.solves.push(q);
        }
        self.inner.solve()
    }
    fn active_set(&self) -> Option<Vec<i8>> {
        self.inner.active_set()
    }
    fn set_active_set(&mut self, status: Vec<i8>) {
        self.active_set = Some(status.clone());
        self.inner.set_active_set(status)
    }
    fn set_multipliers(&mut self, y: &[f64]) {
        self.multipliers = Some(y.to_vec());
        self.inner.set_multipliers(y)
    }
    fn tuning(&self) -> Option<f64> {
        self.inner.tuning()
    }
    fn set_tuning(&mut self, t: f64) {
        self.inner.set_tuning(t)
    }
    fn work(&self) -> QpWork {
        self.inner.work()
    }
}

/// How far a point is from satisfying a QP's KKT conditions (see [`kkt_errors`]).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct KktErrors {
    /// `‖A x − b‖∞`.
    pub equality: f64,
    /// Largest bound violation divided by the bound's width (or by 1 for one-sided bounds).
    pub bound_rel: f64,
    /// Largest part of `g = Px + q + Aᵀy` that no bound multiplier of the right sign
    /// explains, relative to `max(1, ‖q‖∞, ‖Px‖∞, ‖Aᵀy‖∞)`.
    pub stationarity_rel: f64,
    /// The objective `½xᵀPx + qᵀx`.
    pub objective: f64,
}

/// KKT errors of `(x, y)` for `data`. A variable counts as at a bound when it is within
/// `at_bound` times the bound's width of it; only there may `g` have the bound's sign.
pub fn kkt_errors(data: &QpData, x: &[f64], y: &[f64], at_bound: f64) -> KktErrors {
    let n = data.q.len();
    let mut px = vec![0.0; n];
    data.p_upper.sym_upper_mul_add(x, &mut px);
    let mut aty = vec![0.0; n];
    let mut ax = vec![0.0; data.b_eq.len()];
    for k in 0..data.a_eq.v.len() {
        let (i, j, v) = (data.a_eq.i[k], data.a_eq.j[k], data.a_eq.v[k]);
        aty[j] += v * y[i];
        ax[i] += v * x[j];
    }
    let inf = |v: &[f64]| v.iter().fold(0.0f64, |a, b| a.max(b.abs()));
    let scale = 1f64.max(inf(&data.q)).max(inf(&px)).max(inf(&aty));
    let mut e = KktErrors {
        equality: ax
            .iter()
            .zip(&data.b_eq)
            .fold(0.0f64, |a, (l, r)| a.max((l - r).abs())),
        objective: 0.5 * x.iter().zip(&px).map(|(a, b)| a * b).sum::<f64>()
            + x.iter().zip(&data.q).map(|(a, b)| a * b).sum::<f64>(),
        ..Default::default()
    };
    for k in 0..n {
        let (lb, ub) = (data.lb[k], data.ub[k]);
        let width = if (ub - lb).is_finite() { ub - lb } else { 1.0 };
        let viol = (lb - x[k]).max(x[k] - ub).max(0.0);
        e.bound_rel = e.bound_rel.max(viol / width.max(f64::MIN_POSITIVE));
        let g = px[k] + data.q[k] + aty[k];
        let tol = at_bound * width;
        let at_lb = lb.is_finite() && x[k] - lb <= tol;
        let at_ub = ub.is_finite() && ub - x[k] <= tol;
        let unexplained = match (at_lb, at_ub) {
            (true, true) => 0.0,
            (true, false) => (-g).max(0.0),
            (false, true) => g.max(0.0),
            (false, false) => g.abs(),
        };
        e.stationarity_rel = e.stationarity_rel.max(unexplained / scale);
    }
    e
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> QpData {
        // min ½(x0² + 2x1² + x2²) + x0x1 + q·x s.t. x0 + x1 + x2 = 1, -0.2 ≤ x ≤ 0.6
        let mut p = Triplets::new(3, 3);
        p.push(0, 0, 1.0);
        p.push(1, 1, 2.0);
        p.push(2, 2, 1.0);
        p.push(0, 1, 0.5);
        let mut a = Triplets::new(1, 3);
        for k in 0..3 {
            a.push(0, k, 1.0);
        }
        QpData {
            p_upper: p,
            q: vec![0.1, -0.3, 0.2],
            a_eq: a,
            b_eq: vec![1.0],
            lb: vec![-0.2; 3],
            ub: vec![0.6, 0.6, f64::INFINITY],
            ..Default::default()
        }
    }

    /// Reusing a solver through `update_q` must give what a fresh build gives. Both are
    /// interior-point solutions to a 1e-9 gap, but the reused one keeps the cost scaling
    /// Clarabel chose for the first `q`, so they agree to the solver's accuracy, not bitwise:
    /// 1e-7 is two orders above the observed differences.
    #[test]
    fn clarabel_updated_q_matches_fresh_solver_works() {
        let mut data = small();
        let mut reused = ClarabelQp::default();
        reused.setup(&data).unwrap();
        let _ = reused.solve();
        // Non-degenerate cases (active bounds with unique multipliers, an interior point): where
        // more bounds are active than there are free directions the multiplier is not unique.
        for q in [
            [1.3, -1.0, 0.5],
            [-2.0, 0.3, 0.0],
            [0.2, 0.0, 0.4],
            [0.05, 0.05, 0.05],
        ] {
            reused.update_q(&q);
            let a = reused.solve();
            data.q = q.to_vec();
            let mut fresh = ClarabelQp::default();
            fresh.setup(&data).unwrap();
            let b = fresh.solve();
            assert_eq!(a.status, QpStatus::Solved);
            for k in 0..3 {
                assert!((a.x[k] - b.x[k]).abs() < 1e-7, "{:?} vs {:?}", a.x, b.x);
            }
            assert!(
                (a.y_eq[0] - b.y_eq[0]).abs() < 1e-7,
                "q {q:?}: {} vs {} ({:?} {:?}) x {:?} {:?}",
                a.y_eq[0],
                b.y_eq[0],
                a.status,
                b.status,
                a.x,
                b.x
            );
        }
    }

    /// The equality multiplier follows `Px + q + Aᵀy = 0` on the free coordinates.
    #[test]
    fn clarabel_equality_multiplier_sign_works() {
        let mut p = Triplets::new(2, 2);
        p.push(0, 0, 1.0);
        p.push(1, 1, 1.0);
        let mut a = Triplets::new(1, 2);
        a.push(0, 0, 1.0);
        a.push(0, 1, 1.0);
        let data = QpData {
            p_upper: p,
            q: vec![0.0, 0.0],
            a_eq: a,
            b_eq: vec![2.0],
            lb: vec![f64::NEG_INFINITY; 2],
            ub: vec![f64::INFINITY; 2],
            ..Default::default()
        };
        let mut s = ClarabelQp::default();
        s.setup(&data).unwrap();
        let sol = s.solve();
        // x = (1, 1); stationarity 1 + y = 0.
        assert!((sol.x[0] - 1.0).abs() < 1e-8);
        assert!((sol.y_eq[0] + 1.0).abs() < 1e-7, "y = {}", sol.y_eq[0]);
    }

    #[test]
    fn infeasible_qp_is_a_status_works() {
        let mut data = small();
        data.b_eq = vec![10.0];
        data.ub = vec![0.6; 3];
        let mut s = ClarabelQp::default();
        s.setup(&data).unwrap();
        assert!(!s.solve().status.usable());
    }
}
