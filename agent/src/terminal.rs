//! Reference-generic terminal ingredients (J. Köhler, M. A. Müller, F. Allgöwer, "A
//! nonlinear model predictive control framework using reference generic terminal
//! ingredients", IEEE TAC 2020), as the paper's quadrotors use them.
//!
//! About a reference `r = (x_r, u_r)` the sampled model's Jacobians are written as a
//! quasi-LPV family `A(θ) = A₀ + Σ_k θ_k A_k`, `B` constant, with `θ = θ(r)` in a box (the
//! quadrotor: `θ_k = 1/cos²` of the reference's tilt angles). The design finds
//! `X(θ) = X₀ + Σ θ_k X_k ≻ 0` and `Y(θ) = Y₀ + Σ θ_k Y_k` such that, for every pair
//! `(θ, θ⁺)` of a grid over the box,
//!
//! `[[X, (AX+BY)ᵀ, X Q_ε^½, Yᵀ R^½], [AX+BY, X(θ⁺), 0, 0], [Q_ε^½ X, 0, I, 0], [R^½ Y, 0, 0, I]] ⪰ 0`,
//!
//! which is `(A+BK)ᵀ P(θ⁺) (A+BK) − P(θ) ⪯ −(Q_ε + KᵀRK)` for `P = X⁻¹` and `K = Y X⁻¹`:
//! the terminal cost `V_f = (x − x_r)ᵀ P(θ) (x − x_r)` decreases along the terminal
//! controller `κ = u_r + K(θ)(x − x_r)` by at least the stage cost (with `Q_ε = Q + εI` to
//! spare for the nonlinearity). The terminal set is `V_f ≤ α`, with `α` such that the
//! controller keeps the state and input constraints inside it for every admissible
//! reference.
//!
//! The LMIs are solved with Clarabel's semidefinite cones, which need BLAS and LAPACK: the
//! design is behind the `terminal-design` feature, and its result is kept in a file. What
//! every build needs (evaluating and checking a design) is here without it.

use nalgebra::{DMatrix, DVector};
use num_dual::{DualNum, HyperDual64};
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// The LPV parameters `θ(x_r)` of a reference state, in hyper-dual numbers so that the
/// terminal cost, which depends on the reference through `P(θ(x_r))`, is differentiated
/// exactly.
pub type ThetaFn = Arc<dyn Fn(&[HyperDual64]) -> Vec<HyperDual64> + Send + Sync>;

/// A designed terminal set and cost, ready for the local problems: `V_f(x, x_r) =
/// (x − x_r)ᵀ P(θ(x_r)) (x − x_r) ≤ α` with the controller `κ = u_r + K(θ(x_r))(x − x_r)`.
#[derive(Clone)]
pub struct TerminalSet {
    /// The design.
    pub design: Terminal,
    /// `θ` of a reference state.
    pub theta: ThetaFn,
}

impl std::fmt::Debug for TerminalSet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TerminalSet")
            .field("alpha", &self.design.alpha)
            .finish_non_exhaustive()
    }
}

impl TerminalSet {
    /// `V_f = dxᵀ X(θ(x_r))⁻¹ dx`, as `‖L⁻¹ dx‖²` with `X = LLᵀ` (Cholesky), so no inverse
    /// is formed.
    pub fn cost(&self, dx: &[HyperDual64], xr: &[HyperDual64]) -> HyperDual64 {
        let n = self.design.nx;
        let theta = (self.theta)(xr);
        let mut x = vec![HyperDual64::from_re(0.0); n * n];
        for (k, m) in self.design.x.iter().enumerate() {
            for (e, v) in x.iter_mut().zip(m) {
                *e += if k == 0 {
                    HyperDual64::from_re(*v)
                } else {
                    theta[k - 1] * *v
                };
            }
        }
        // Column-major lower Cholesky factor in place, then forward substitution.
        for j in 0..n {
            let mut d = x[j + j * n];
            for k in 0..j {
                d -= x[j + k * n] * x[j + k * n];
            }
            let d = d.sqrt();
            x[j + j * n] = d;
            for i in j + 1..n {
                let mut v = x[i + j * n];
                for k in 0..j {
                    v -= x[i + k * n] * x[j + k * n];
                }
                x[i + j * n] = v / d;
            }
        }
        let mut w = dx.to_vec();
        let mut v = HyperDual64::from_re(0.0);
        for i in 0..n {
            for k in 0..i {
                let t = x[i + k * n] * w[k];
                w[i] -= t;
            }
            w[i] /= x[i + i * n];
            v += w[i] * w[i];
        }
        v
    }

    /// `θ(x_r)` in plain numbers.
    pub fn theta_of(&self, xr: &[f64]) -> Vec<f64> {
        let xr: Vec<HyperDual64> = xr.iter().map(|&v| HyperDual64::from_re(v)).collect();
        (self.theta)(&xr).iter().map(|t| t.re).collect()
    }

    /// The terminal controller `κ(x) = u_r + K(θ(x_r))(x − x_r)`.
    pub fn control(&self, x: &[f64], xr: &[f64], ur: &[f64]) -> Vec<f64> {
        let k = self.design.k_of(&self.theta_of(xr));
        let dx = DVector::from_iterator(x.len(), x.iter().zip(xr).map(|(a, b)| a - b));
        let du = k * dx;
        ur.iter().zip(du.iter()).map(|(u, d)| u + d).collect()
    }
}

/// `A(θ) = A₀ + Σ_k θ_k A_k`, `B` constant.
#[derive(Debug, Clone)]
pub struct Lpv {
    /// `A₀`.
    pub a0: DMatrix<f64>,
    /// `A_k`, one per parameter.
    pub a: Vec<DMatrix<f64>>,
    /// `B`.
    pub b: DMatrix<f64>,
}

impl Lpv {
    /// `A(θ)`.
    pub fn a_of(&self, theta: &[f64]) -> DMatrix<f64> {
        let mut a = self.a0.clone();
        for (ak, t) in self.a.iter().zip(theta) {
            a += ak * *t;
        }
        a
    }
}

/// A reference-generic terminal design: `X(θ)`, `Y(θ)` and the terminal set size.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Terminal {
    /// States.
    pub nx: usize,
    /// Inputs.
    pub nu: usize,
    /// `X₀, X₁, …` (column-major `nx × nx`).
    pub x: Vec<Vec<f64>>,
    /// `Y₀, Y₁, …` (column-major `nu × nx`).
    pub y: Vec<Vec<f64>>,
    /// Terminal set size `α` of `V_f ≤ α`.
    pub alpha: f64,
}

impl Terminal {
    /// `X(θ)`.
    pub fn x_of(&self, theta: &[f64]) -> DMatrix<f64> {
        combine(&self.x, self.nx, self.nx, theta)
    }
    /// `Y(θ)`.
    pub fn y_of(&self, theta: &[f64]) -> DMatrix<f64> {
        combine(&self.y, self.nu, self.nx, theta)
    }
    /// `P(θ) = X(θ)⁻¹`.
    pub fn p_of(&self, theta: &[f64]) -> DMatrix<f64> {
        self.x_of(theta)
            .try_inverse()
            .expect("X(θ) is positive definite on the parameter box")
    }
    /// `K(θ) = Y(θ) X(θ)⁻¹`.
    pub fn k_of(&self, theta: &[f64]) -> DMatrix<f64> {
        self.y_of(theta) * self.p_of(theta)
    }

    /// The smallest eigenvalue of the design LMI at `(θ, θ⁺)`: ≥ 0 (to the solver's
    /// accuracy) where the decrease condition holds for the linearization.
    pub fn lmi_min_eigenvalue(
        &self,
        lpv: &Lpv,
        q_eps: &DMatrix<f64>,
        r: &DMatrix<f64>,
        theta: &[f64],
        theta_next: &[f64],
    ) -> f64 {
        let m = lmi(
            &self.x_of(theta),
            &self.y_of(theta),
            &self.x_of(theta_next),
            &lpv.a_of(theta),
            &lpv.b,
            &sqrt_psd(q_eps),
            &sqrt_psd(r),
        );
        m.symmetric_eigenvalues().min()
    }

    /// The largest `α` such that, for every constraint row `c_xᵀ x + c_uᵀ u ≤ l` with margin
    /// `m ≥ 0` at the references (the gap between the row's bound and its tightened bound
    /// on the references), the controller keeps the row inside `V_f ≤ α` at every `θ` of
    /// `grid`: `√(α · cᵀX(θ)c) ≤ m` with `c = c_x + K(θ)ᵀ c_u`.
    pub fn set_size(&self, rows: &[(DVector<f64>, DVector<f64>, f64)], grid: &[Vec<f64>]) -> f64 {
        let mut alpha = f64::INFINITY;
        for theta in grid {
            let (x, k) = (self.x_of(theta), self.k_of(theta));
            for (cx, cu, margin) in rows {
                let c = cx + k.transpose() * cu;
                let w = c.dot(&(&x * &c));
                if w > 0.0 {
                    alpha = alpha.min(margin * margin / w);
                }
            }
        }
        alpha
    }
}

fn combine(ms: &[Vec<f64>], rows: usize, cols: usize, theta: &[f64]) -> DMatrix<f64> {
    let mut out = DMatrix::from_column_slice(rows, cols, &ms[0]);
    for (m, t) in ms[1..].iter().zip(theta) {
        out += DMatrix::from_column_slice(rows, cols, m) * *t;
    }
    out
}

/// The symmetric square root of a positive semidefinite matrix.
pub fn sqrt_psd(m: &DMatrix<f64>) -> DMatrix<f64> {
    let e = m.clone().symmetric_eigen();
    let d = DMatrix::from_diagonal(&e.eigenvalues.map(|v| v.max(0.0).sqrt()));
    &e.eigenvectors * d * e.eigenvectors.transpose()
}

/// The design LMI's matrix for `X = X(θ)`, `Y = Y(θ)`, `X⁺ = X(θ⁺)`, `A = A(θ)`.
fn lmi(
    x: &DMatrix<f64>,
    y: &DMatrix<f64>,
    x_next: &DMatrix<f64>,
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q_half: &DMatrix<f64>,
    r_half: &DMatrix<f64>,
) -> DMatrix<f64> {
    let (n, m) = (x.nrows(), y.nrows());
    let size = 3 * n + m;
    let mut out = DMatrix::zeros(size, size);
    let axby = a * x + b * y;
    let xq = x * q_half;
    let yr = y.transpose() * r_half;
    out.view_mut((0, 0), (n, n)).copy_from(x);
    out.view_mut((n, 0), (n, n)).copy_from(&axby);
    out.view_mut((0, n), (n, n)).copy_from(&axby.transpose());
    out.view_mut((n, n), (n, n)).copy_from(x_next);
    out.view_mut((0, 2 * n), (n, n)).copy_from(&xq);
    out.view_mut((2 * n, 0), (n, n)).copy_from(&xq.transpose());
    out.view_mut((0, 3 * n), (n, m)).copy_from(&yr);
    out.view_mut((3 * n, 0), (m, n)).copy_from(&yr.transpose());
    for k in 2 * n..size {
        out[(k, k)] = 1.0;
    }
    out
}

/// Solve the design LMIs over `grid` (every pair of grid points as `(θ, θ⁺)`), maximizing
/// the smallest eigenvalue of `X(θ)` over the grid. The set size is left at zero (see
/// [`Terminal::set_size`]).
#[cfg(feature = "terminal-design")]
pub fn design(
    lpv: &Lpv,
    q_eps: &DMatrix<f64>,
    r: &DMatrix<f64>,
    grid: &[Vec<f64>],
) -> Result<Terminal, String> {
    use clarabel::algebra::CscMatrix;
    use clarabel::solver::{
        DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
    };
    let (n, m, p) = (lpv.a0.nrows(), lpv.b.ncols(), lpv.a.len());
    let nsym = n * (n + 1) / 2;
    let nv = (p + 1) * (nsym + m * n) + 1;
    // Variable layout: svec(X_0..X_p), vec(Y_0..Y_p) (column-major), t.
    let x_at = |v: &[f64], k: usize| -> DMatrix<f64> {
        let mut x = DMatrix::zeros(n, n);
        let mut idx = k * nsym;
        for j in 0..n {
            for i in 0..=j {
                x[(i, j)] = v[idx];
                x[(j, i)] = v[idx];
                idx += 1;
            }
        }
        x
    };
    let y_at = |v: &[f64], k: usize| -> DMatrix<f64> {
        let s = (p + 1) * nsym + k * m * n;
        DMatrix::from_column_slice(m, n, &v[s..s + m * n])
    };
    let x_of = |v: &[f64], th: &[f64]| -> DMatrix<f64> {
        let mut x = x_at(v, 0);
        for k in 0..p {
            x += x_at(v, k + 1) * th[k];
        }
        x
    };
    let y_of = |v: &[f64], th: &[f64]| -> DMatrix<f64> {
        let mut y = y_at(v, 0);
        for k in 0..p {
            y += y_at(v, k + 1) * th[k];
        }
        y
    };
    let (q_half, r_half) = (sqrt_psd(q_eps), sqrt_psd(r));
    // Each cone is an affine matrix function F(v); Clarabel takes s = b − A v ∈ PSD with
    // s = svec(F(v)): b = svec(F(0)), column i of A = −svec(F(e_i) − F(0)).
    let mut cones = Vec::new();
    let (mut rows, mut cols, mut vals) = (Vec::new(), Vec::new(), Vec::new());
    let mut b = Vec::new();
    let mut add_cone = |f: &dyn Fn(&[f64]) -> DMatrix<f64>| {
        let zero = vec![0.0; nv];
        let f0 = f(&zero);
        let size = f0.nrows();
        let r0 = b.len();
        b.extend(svec(&f0));
        let mut e = zero.clone();
        for i in 0..nv {
            e[i] = 1.0;
            let fi = f(&e) - &f0;
            e[i] = 0.0;
            for (k, v) in svec(&fi).into_iter().enumerate() {
                if v != 0.0 {
                    rows.push(r0 + k);
                    cols.push(i);
                    vals.push(-v);
                }
            }
        }
        cones.push(SupportedConeT::PSDTriangleConeT(size));
    };
    for th in grid {
        // X(θ) − t I ⪰ 0.
        add_cone(&|v: &[f64]| x_of(v, th) - DMatrix::identity(n, n) * v[nv - 1]);
    }
    for th in grid {
        for th_next in grid {
            let a = lpv.a_of(th);
            add_cone(&|v: &[f64]| {
                lmi(
                    &x_of(v, th),
                    &y_of(v, th),
                    &x_of(v, th_next),
                    &a,
                    &lpv.b,
                    &q_half,
                    &r_half,
                )
            });
        }
    }
    let nrows = b.len();
    let mut t = crate::sparse::Triplets::new(nrows, nv);
    for k in 0..vals.len() {
        t.push(rows[k], cols[k], vals[k]);
    }
    let a_mat = t.to_csc();
    let p_mat = CscMatrix::<f64>::zeros((nv, nv));
    let mut q = vec![0.0; nv];
    q[nv - 1] = -1.0;
    let settings = DefaultSettingsBuilder::default()
        .verbose(false)
        .max_iter(500)
        .build()
        .map_err(|e| e.to_string())?;
    let mut solver =
        DefaultSolver::new(&p_mat, &q, &a_mat, &b, &cones, settings).map_err(|e| e.to_string())?;
    solver.solve();
    let sol = &solver.solution;
    if !matches!(
        sol.status,
        SolverStatus::Solved | SolverStatus::AlmostSolved
    ) {
        return Err(format!(
            "the terminal LMIs were not solved: {:?}",
            sol.status
        ));
    }
    let v = &sol.x;
    Ok(Terminal {
        nx: n,
        nu: m,
        x: (0..=p).map(|k| x_at(v, k).as_slice().to_vec()).collect(),
        y: (0..=p).map(|k| y_at(v, k).as_slice().to_vec()).collect(),
        alpha: 0.0,
    })
}

/// Clarabel's vectorization of a symmetric matrix: the upper triangle column by column,
/// off-diagonal entries times √2.
#[cfg(feature = "terminal-design")]
fn svec(m: &DMatrix<f64>) -> Vec<f64> {
    let n = m.nrows();
    let mut out = Vec::with_capacity(n * (n + 1) / 2);
    for j in 0..n {
        for i in 0..=j {
            let v = if i == j {
                m[(i, j)]
            } else {
                std::f64::consts::SQRT_2 * 0.5 * (m[(i, j)] + m[(j, i)])
            };
            out.push(v);
        }
    }
    out
}
