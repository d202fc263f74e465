//! Making the local Lagrangian Hessian positive definite, as the authors' d-SQP does:
//!
//! 1. if `λ_min(∇²L) < −1`, take the Hessian with zero equality multipliers instead
//!    (for quadratic objectives: the cost Hessian);
//! 2. then, if `λ_min < 1e−8`, add `(1e−8 − λ_min)·I`.
//!
//! The authors decide this with a dense eigen-decomposition, which for a ~1100-variable
//! agent costs more than its QPs. Both questions are inertia questions, so we answer them
//! with sparse `LDLᵀ` factorizations (Sylvester's law of inertia): `λ_min ≥ σ` iff `H − σI`
//! factors with all pivots positive. Only the exact `λ_min` needed for the shift takes a
//! search on `σ`: inertia tests bracket it, and inverse iteration with the positive
//! definite factorizations aims the next test just below a Rayleigh quotient (an upper
//! bound), so a few factorizations do what ~40 bisection steps did. For a quadratic
//! objective it is cached because the cost Hessian does not change between iterations.
//! The outcome equals the eigenvalue rule up to the search tolerance ([`LAMBDA_TOL`]).

use crate::sparse::{CscCache, Triplets};
use clarabel::algebra::CscMatrix;
use clarabel::qdldl::{QDLDLFactorisation, QDLDLSettingsBuilder};

/// Threshold below which the constraint curvature is dropped.
pub const DROP_CURVATURE_BELOW: f64 = -1.0;
/// Smallest eigenvalue the convexified Hessian is given.
pub const MIN_EIGENVALUE: f64 = 1e-8;
/// Absolute tolerance of the `λ_min` search (relative to `max(1, ‖H‖∞)`).
pub const LAMBDA_TOL: f64 = 1e-12;

/// Which Hessian an outer iteration used.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ConvexifyInfo {
    /// True when the constraint curvature was dropped (`λ_min(∇²L) < −1`).
    pub dropped_curvature: bool,
    /// The diagonal shift that was added.
    pub shift: f64,
}

/// Stateful convexifier: caches `λ_min` of the last cost-only Hessian it saw, and the
/// ordering and symbolic factorization of the Lagrangian Hessian's pattern, which is the
/// same in every outer iteration.
#[derive(Debug, Default)]
pub struct Convexifier {
    cache: Option<(u64, f64)>,
    inertia: ShiftedInertia,
}

impl Convexifier {
    /// Apply the rule to `h_cost + h_constraints`; returns the upper triangle of the
    /// convexified Hessian (pattern: union of both, plus the full diagonal). Without
    /// `allow_drop` the constraint curvature is always kept (only the shift applies).
    ///
    /// `h_constraints` may be incomplete, its diagonal exact and other entries still to be
    /// computed ([`crate::nlp::Nlp::linearize_deferred`]): `complete` fills them into its
    /// values, and is called only when the rule needs them: always without `allow_drop`,
    /// otherwise unless a diagonal entry of the Lagrangian Hessian is at most −1 (or NaN),
    /// which decides the drop by itself.
    pub fn convexify(
        &mut self,
        n: usize,
        h_cost: &Triplets,
        h_constraints: &Triplets,
        constraints_zero: bool,
        allow_drop: bool,
        complete: impl FnOnce(&mut [f64]),
    ) -> (Triplets, ConvexifyInfo) {
        // The result's layout: the cost Hessian, the constraint curvature (kept as zeros
        // when dropped, so the QP's pattern never changes), then the diagonal the shift
        // goes on. The inertia tests read the same triplets, the diagonal standing for
        // their shift.
        let mut h = Triplets::new(n, n);
        h.extend_shifted(h_cost, 0, 0);
        let n_cost = h.v.len();
        if !constraints_zero {
            h.extend_shifted(h_constraints, 0, 0);
        }
        let n_lag = h.v.len();
        for k in 0..n {
            h.push(k, k, 0.0);
        }
        // Both inertia questions about the Lagrangian (curvature below −1? λ_min below
        // 1e−8?) are asked of one factorization pattern, loaded once. But `λ_min ≤ H_kk`:
        // a diagonal entry at most −1 decides the first question without the off-diagonal
        // curvature and without loading the factorization. It is the test the inertia
        // check starts with ([`ShiftedInertia::is_pd`]), on the same sums.
        let dropped_by_diagonal =
            !constraints_zero && allow_drop && diagonal_rules_out_pd(&h, n, -DROP_CURVATURE_BELOW);
        let keep_curvature = !constraints_zero && !dropped_by_diagonal && {
            complete(&mut h.v[n_cost..n_lag]);
            self.inertia.load_with_diagonal(&h);
            !allow_drop || self.inertia.is_pd(-DROP_CURVATURE_BELOW)
        };
        let (lam_min, dropped) = if !keep_curvature {
            h.v[n_cost..n_lag].fill(0.0);
            let key = fingerprint(h_cost);
            let lam = match self.cache {
                Some((k, l)) if k == key => l,
                _ => {
                    let l = lambda_min(h_cost, n);
                    self.cache = Some((key, l));
                    l
                }
            };
            (lam, !constraints_zero)
        } else if self.inertia.is_pd(-MIN_EIGENVALUE) {
            (MIN_EIGENVALUE, false)
        } else {
            // The tests above bracket it: above −1 when the curvature test ran, at most
            // 1e−8.
            let lo = if allow_drop {
                DROP_CURVATURE_BELOW
            } else {
                f64::NEG_INFINITY
            };
            let known = Some((lo, MIN_EIGENVALUE));
            (lambda_min_with(&mut self.inertia, &h, n, known), false)
        };
        let shift = if lam_min < MIN_EIGENVALUE {
            MIN_EIGENVALUE - lam_min
        } else {
            0.0
        };
        h.v[n_lag..].fill(shift);
        (
            h,
            ConvexifyInfo {
                dropped_curvature: dropped,
                shift,
            },
        )
    }
}

/// Whether a diagonal entry of `H + σI` is not positive (or NaN), `H`'s duplicates summed
/// in triplet order, as [`CscCache::values_into`] sums them: then `H + σI` is not positive
/// definite, and [`ShiftedInertia::is_pd`] says so on the same sums. (That conversion
/// assigns an entry's first term where this adds it to zero; the two differ at most in
/// the sign of a zero sum, which the test cannot see.)
fn diagonal_rules_out_pd(h: &Triplets, n: usize, sigma: f64) -> bool {
    let mut d = vec![0.0; n];
    for k in 0..h.v.len() {
        if h.i[k] == h.j[k] {
            d[h.i[k]] += h.v[k];
        }
    }
    d.iter().any(|&v| {
        let shifted = v + sigma;
        shifted <= 0.0 || shifted.is_nan()
    })
}

fn fingerprint(t: &Triplets) -> u64 {
    // FNV-1a over the entries: a changed cost Hessian must not reuse a stale eigenvalue.
    let mut hash: u64 = 0xcbf29ce484222325;
    let mut eat = |x: u64| {
        hash ^= x;
        hash = hash.wrapping_mul(0x100000001b3);
    };
    eat(t.rows as u64);
    for k in 0..t.v.len() {
        eat(t.i[k] as u64);
        eat(t.j[k] as u64);
        eat(t.v[k].to_bits());
    }
    hash
}

/// Whether `H + σI` (H given by its upper triangle) is positive definite.
pub fn is_pd_shifted(h_upper: &Triplets, sigma: f64) -> bool {
    let mut inertia = ShiftedInertia::default();
    inertia.load(h_upper);
    inertia.is_pd(sigma)
}

/// Inertia tests of `H + σI` for many `σ`: the ordering and symbolic factorization of the
/// pattern are made when it changes, and each `σ` only refactors (a `λ_min` search needs a
/// of them).
#[derive(Debug, Default)]
struct ShiftedInertia {
    csc: CscCache,
    f: Option<QDLDLFactorisation<f64>>,
    /// Position of each diagonal entry in the compressed values.
    diag: Vec<usize>,
    /// `H`'s diagonal as stored (duplicates summed).
    base: Vec<f64>,
    /// The compressed values, unshifted.
    values: Vec<f64>,
    /// The diagonal of the last test, `base + σ`.
    shifted: Vec<f64>,
    all: Vec<usize>,
    /// Whether the factorization held is of the loaded `H` and positive definite (only
    /// then does [`ShiftedInertia::solve`] apply).
    holds_pd: bool,
}

impl ShiftedInertia {
    /// Take `H`'s values (and, when it is new, its pattern).
    fn load(&mut self, h_upper: &Triplets) {
        let n = h_upper.rows;
        let mut t = Triplets::new(n, n);
        t.extend_shifted(h_upper, 0, 0);
        for k in 0..n {
            t.push(k, k, 0.0);
        }
        self.load_with_diagonal(&t);
    }

    /// [`ShiftedInertia::load`] for triplets whose last `n` entries are the diagonal,
    /// `(k, k)` in order, with value 0 (the shift stands for them, so sums round the same
    /// way).
    fn load_with_diagonal(&mut self, t: &Triplets) {
        let n = t.rows;
        debug_assert!((0..n).all(|k| {
            let e = t.v.len() - n + k;
            t.i[e] == k && t.j[e] == k && t.v[e] == 0.0
        }));
        if self.csc.pattern_changed(t) {
            let nnz = self.csc.structure().1.len();
            let m: CscMatrix<f64> = self.csc.to_csc(t);
            // Upper triangle with sorted rows: a column's diagonal entry is its last.
            self.diag = (0..n).map(|k| m.colptr[k + 1] - 1).collect();
            let settings = QDLDLSettingsBuilder::default()
                .regularize_enable(false)
                .logical(true)
                .build()
                .expect("static QDLDL settings are valid");
            self.f = QDLDLFactorisation::new(&m, Some(settings)).ok();
            self.all = (0..nnz).collect();
            self.values = vec![0.0; nnz];
            self.shifted = vec![0.0; n];
        }
        self.csc.values_into(t, &mut self.values);
        self.holds_pd = false;
        self.base.clear();
        self.base.extend(self.diag.iter().map(|&p| self.values[p]));
        // The off-diagonal values once; each shift then updates the diagonal only.
        if let Some(f) = self.f.as_mut() {
            f.update_values(&self.all, &self.values);
        }
    }

    fn is_pd(&mut self, sigma: f64) -> bool {
        let Some(f) = self.f.as_mut() else {
            return false;
        };
        for (v, b) in self.shifted.iter_mut().zip(&self.base) {
            *v = b + sigma;
        }
        // A positive definite matrix has a positive diagonal. The factorization agrees:
        // a pivot is its diagonal entry minus non-negative terms while the pivots before
        // it are positive, and rounding keeps that order, so the answer is the same
        // without the factorization. ([`Convexifier::convexify`] asks the same of the
        // curvature test's diagonal before loading, with the same sums.)
        if self.shifted.iter().any(|&v| v <= 0.0 || v.is_nan()) {
            return false;
        }
        f.update_values(&self.diag, &self.shifted);
        let n = self.diag.len();
        let pd = match f.refactor() {
            Ok(()) => f.positive_inertia() == n && f.D.iter().all(|d| *d > 0.0 && d.is_finite()),
            Err(_) => false,
        };
        self.holds_pd = pd;
        pd
    }

    /// `b ← (H + σI)⁻¹ b` with the factorization of the last test, which must have been
    /// positive definite.
    fn solve(&mut self, b: &mut [f64]) {
        debug_assert!(self.holds_pd, "no positive definite factorization held");
        if let Some(f) = self.f.as_mut() {
            f.solve(b);
        }
    }

    /// `y = H x` from the stored upper triangle, column by column. Not
    /// [`Triplets::sym_upper_mul_add`]: that sums in triplet order, and the search's
    /// shots, and so the shift's last bits, follow these sums.
    fn mul(&self, x: &[f64], y: &mut [f64]) {
        let (colptr, rowval) = self.csc.structure();
        y.fill(0.0);
        for c in 0..x.len() {
            let (mut acc, xc) = (0.0, x[c]);
            for p in colptr[c]..colptr[c + 1] {
                let (r, v) = (rowval[p], self.values[p]);
                acc += v * x[r];
                if r != c {
                    y[r] += v * xc;
                }
            }
            y[c] += acc;
        }
    }
}

fn inf_norm(h_upper: &Triplets, n: usize) -> f64 {
    let mut rows = vec![0.0f64; n];
    for k in 0..h_upper.v.len() {
        rows[h_upper.i[k]] += h_upper.v[k].abs();
        if h_upper.i[k] != h_upper.j[k] {
            rows[h_upper.j[k]] += h_upper.v[k].abs();
        }
    }
    rows.into_iter().fold(0.0, f64::max)
}

/// Smallest eigenvalue, by inertia tests on the Gershgorin interval.
pub fn lambda_min(h_upper: &Triplets, n: usize) -> f64 {
    let mut inertia = ShiftedInertia::default();
    inertia.load(h_upper);
    lambda_min_with(&mut inertia, h_upper, n, None)
}

/// `λ_min` of the loaded matrix. `known` is a bracket the caller's inertia tests have
/// already established (`lo ≤ λ_min ≤ hi`, within the search tolerance), if any. When
/// `λ_min` lies just above `lo`, every test fails and the search is plain bisection.
fn lambda_min_with(
    inertia: &mut ShiftedInertia,
    h_upper: &Triplets,
    n: usize,
    known: Option<(f64, f64)>,
) -> f64 {
    let r = inf_norm(h_upper, n);
    let tol = LAMBDA_TOL * r.max(1.0);
    // λ_min ∈ [−r, r]; invariant: lo ≤ λ_min ≤ hi (to rounding). Plain bisection would need
    // ~40 factorizations. Each positive definite test at σ ≤ λ_min, though, also gives
    // (H − σI)⁻¹: a few inverse-iteration solves with it give a Rayleigh quotient θ,
    // and λ_min ≤ θ. The next test is then a shot just below θ instead of the midpoint,
    // and it usually ends the search within two or three factorizations. Only inertia
    // tests move `lo`, so the result is certified to the same tolerance as bisection.
    let (mut lo, mut hi) = (-r - tol, r + tol);
    if let Some((a, b)) = known {
        (lo, hi) = (lo.max(a), hi.min(b));
    }
    if n == 0 {
        return 0.0;
    }
    let mut x = start_vector(n);
    let (mut hx, mut y) = (vec![0.0; n], vec![0.0; n]);
    let mut shot: Option<f64> = None;
    // A shot that does not halve the bracket is followed by a bisection step, so the
    // search is never slower than bisection by more than a factor of two.
    let mut last_width = hi - lo;
    let mut force_mid = false;
    while hi - lo > tol {
        let mid = 0.5 * (lo + hi);
        let sigma = match shot.take() {
            Some(s) if !force_mid && s > lo && s < hi => s,
            _ => mid,
        };
        if inertia.is_pd(-sigma) {
            lo = sigma;
            let (theta, res) = inverse_iteration(inertia, sigma, tol, &mut x, &mut hx, &mut y);
            // λ_min ≤ θ; the margin covers θ's rounding (≲ √n·ε·‖H‖ ≪ tol/4).
            hi = hi.min(theta + 0.25 * tol);
            shot = Some(theta - (0.5 * tol).max(res));
        } else {
            hi = sigma;
        }
        let width = hi - lo;
        force_mid = !force_mid && width > 0.5 * last_width;
        last_width = width;
    }
    0.5 * (lo + hi)
}

/// A fixed start for inverse iteration with a component along every eigenvector in
/// general position: a deterministic pseudo-random unit vector (the same for every call,
/// so a step solved again takes the same path).
fn start_vector(n: usize) -> Vec<f64> {
    let mut s: u64 = 0x9e3779b97f4a7c15;
    let mut x: Vec<f64> = (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            0.5 + (s >> 11) as f64 / (1u64 << 53) as f64
        })
        .collect();
    let norm = x.iter().map(|v| v * v).sum::<f64>().sqrt();
    x.iter_mut().for_each(|v| *v /= norm);
    x
}

/// Inverse iteration with the held factorization of `H − σI` (positive definite, so it
/// converges to λ_min's eigenvector). Returns the Rayleigh quotient θ of the last iterate
/// and its residual ‖Hx − θx‖ (x of unit length): some eigenvalue lies within it of θ.
fn inverse_iteration(
    inertia: &mut ShiftedInertia,
    sigma: f64,
    tol: f64,
    x: &mut [f64],
    hx: &mut [f64],
    y: &mut [f64],
) -> (f64, f64) {
    const SOLVES: usize = 6;
    let (mut theta, mut res) = (f64::INFINITY, f64::INFINITY);
    for _ in 0..SOLVES {
        y.copy_from_slice(x);
        inertia.solve(y);
        let norm = y.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !(norm.is_finite() && norm > 0.0) {
            break;
        }
        x.iter_mut().zip(y.iter()).for_each(|(a, b)| *a = b / norm);
        inertia.mul(x, hx);
        theta = x.iter().zip(hx.iter()).map(|(a, b)| a * b).sum::<f64>();
        res = x
            .iter()
            .zip(hx.iter())
            .map(|(a, b)| (b - theta * a).powi(2))
            .sum::<f64>()
            .sqrt();
        // Converged, or close enough that the next shot's factorization does the rest.
        if res <= 0.25 * tol || res <= 1e-3 * (theta - sigma) {
            break;
        }
    }
    (theta, res)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, SymmetricEigen};

    fn dense(t: &Triplets) -> DMatrix<f64> {
        let mut m = DMatrix::zeros(t.rows, t.cols);
        for k in 0..t.v.len() {
            m[(t.i[k], t.j[k])] += t.v[k];
            if t.i[k] != t.j[k] {
                m[(t.j[k], t.i[k])] += t.v[k];
            }
        }
        m
    }

    fn random_sym(n: usize, seed: u64, diag: f64) -> Triplets {
        let mut s = seed;
        let mut rnd = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        };
        let mut t = Triplets::new(n, n);
        for i in 0..n {
            t.push(i, i, diag + rnd());
            for j in i + 1..(i + 4).min(n) {
                t.push(i, j, rnd());
            }
        }
        t
    }

    /// The search is within its tolerance of a dense eigen-decomposition's `λ_min`.
    fn assert_lambda_min(t: &Triplets, what: &str) {
        let n = t.rows;
        let eig = SymmetricEigen::new(dense(t)).eigenvalues.min();
        let l = lambda_min(t, n);
        // Half the search tolerance, plus the dense solver's own rounding.
        let tol = 0.5 * LAMBDA_TOL * inf_norm(t, n).max(1.0) + 1e-13;
        assert!(
            (l - eig).abs() <= tol,
            "{what}: search {l:e} vs eigen {eig:e}"
        );
    }

    #[test]
    fn lambda_min_matches_dense_eigen_works() {
        for (seed, diag) in [(1, 0.0), (2, 3.0), (3, -2.0)] {
            assert_lambda_min(&random_sym(30, seed, diag), "banded random");
        }
        assert_lambda_min(&random_sym(200, 4, 0.5), "banded random, n = 200");
    }

    /// Where inverse iteration converges slowly or not at all to one vector — a multiple
    /// smallest eigenvalue, a cluster narrower than the gap, an exactly singular matrix —
    /// the tests still bracket `λ_min`.
    #[test]
    fn lambda_min_hard_spectra_works() {
        let diagonal = |d: &[f64]| {
            let mut t = Triplets::new(d.len(), d.len());
            d.iter().enumerate().for_each(|(i, &v)| t.push(i, i, v));
            t
        };
        let mut d = vec![1.0; 12];
        d[3] = -0.25;
        d[7] = -0.25;
        d[10] = -0.25;
        assert_lambda_min(&diagonal(&d), "triple eigenvalue");
        let mut d: Vec<f64> = (0..12).map(|i| 0.3 + 0.1 * i as f64).collect();
        d[2] = -0.5;
        d[9] = -0.5 + 3e-12;
        assert_lambda_min(&diagonal(&d), "cluster below the tolerance");
        d[9] = -0.5 + 1e-7;
        assert_lambda_min(&diagonal(&d), "cluster above the tolerance");
        // A path graph's Laplacian: positive semidefinite with λ_min = 0 exactly.
        let n = 40;
        let mut t = Triplets::new(n, n);
        for i in 0..n {
            let deg = if i == 0 || i == n - 1 { 1.0 } else { 2.0 };
            t.push(i, i, deg);
            if i + 1 < n {
                t.push(i, i + 1, -1.0);
            }
        }
        assert_lambda_min(&t, "singular Laplacian");
        assert_lambda_min(&diagonal(&[-3.0]), "one variable");
    }

    /// The rule's outcome equals the dense-eigenvalue rule.
    #[test]
    fn convexify_matches_eigenvalue_rule_works() {
        let n = 20;
        let cost = {
            let mut t = Triplets::new(n, n);
            for i in 0..n - 1 {
                t.push(i, i, 1.0 + i as f64 * 0.1);
            }
            t // last row empty: λ_min = 0 exactly
        };
        for (seed, diag, expect_drop) in [(5, -4.0, true), (6, 2.0, false), (7, 0.3, false)] {
            let cons = random_sym(n, seed, diag);
            let lag = dense(&cost) + dense(&cons);
            let lag_min = SymmetricEigen::new(lag.clone()).eigenvalues.min();
            let (base, drop) = if lag_min < -1.0 {
                (dense(&cost), true)
            } else {
                (lag, false)
            };
            assert_eq!(drop, expect_drop, "test case setup");
            let bmin = SymmetricEigen::new(base.clone()).eigenvalues.min();
            let expected = if bmin < 1e-8 {
                base + DMatrix::identity(n, n) * (1e-8 - bmin)
            } else {
                base
            };
            let (h, info) = Convexifier::default().convexify(n, &cost, &cons, false, true, |_| {});
            assert_eq!(info.dropped_curvature, drop);
            assert!((dense(&h) - expected).abs().max() < 1e-9);
        }
    }

    /// With the off-diagonal curvature left out (NaN here, so a value read before it is
    /// filled would show), the result is the complete curvature's bit for bit, the drop
    /// decision is the inertia test's on the complete Lagrangian, and the curvature is
    /// completed exactly when no diagonal entry decides the drop, also where a diagonal
    /// entry is a sum of several terms and where it is −1 exactly.
    #[test]
    fn deferred_curvature_is_completed_only_when_needed_works() {
        let n = 12;
        let mut cost = Triplets::new(n, n);
        (0..n).for_each(|i| cost.push(i, i, 1.0));
        // A band with diagonal `diag`, plus extra diagonal terms `(index, value)`.
        let band = |diag: f64, off: f64, extra: &[(usize, f64)]| {
            let mut t = Triplets::new(n, n);
            for i in 0..n {
                t.push(i, i, diag);
                if i + 1 < n {
                    t.push(i, i + 1, off);
                }
            }
            extra.iter().for_each(|&(i, v)| t.push(i, i, v));
            t
        };
        // (curvature, whether the diagonal decides, whether the curvature is dropped)
        for (cons, by_diagonal, drop) in [
            (band(0.5, 0.2, &[(4, -3.5)]), true, true),
            // 1 + 0.5 − 2.5 = −1: H + I has a zero pivot there.
            (band(0.5, 0.2, &[(4, -2.5)]), true, true),
            // 1 + 0.5 − 1.5 − 1.1 = −1.1, from three curvature terms.
            (band(0.5, 0.2, &[(7, -1.5), (7, -1.1)]), true, true),
            (band(0.5, 0.2, &[(7, -1.5), (7, -0.9)]), false, false),
            (band(0.5, 2.0, &[]), false, true),
            (band(0.5, 0.2, &[]), false, false),
        ] {
            let mut lagrangian = cost.clone();
            lagrangian.extend_shifted(&cons, 0, 0);
            assert_eq!(
                !is_pd_shifted(&lagrangian, -DROP_CURVATURE_BELOW),
                drop,
                "test case setup"
            );
            let off: Vec<usize> = (0..cons.v.len())
                .filter(|&k| cons.i[k] != cons.j[k])
                .collect();
            let mut incomplete = cons.clone();
            off.iter().for_each(|&k| incomplete.v[k] = f64::NAN);
            let mut called = false;
            let (h, info) =
                Convexifier::default().convexify(n, &cost, &incomplete, false, true, |v| {
                    called = true;
                    off.iter().for_each(|&k| v[k] = cons.v[k]);
                });
            let (want, want_info) =
                Convexifier::default().convexify(n, &cost, &cons, false, true, |_| {});
            assert_eq!(called, !by_diagonal);
            assert_eq!((info, want_info.dropped_curvature), (want_info, drop));
            let bits = |t: &Triplets| t.v.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!((&h.i, &h.j, bits(&h)), (&want.i, &want.j, bits(&want)));
        }
    }
}
