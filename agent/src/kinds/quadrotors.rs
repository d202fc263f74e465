//! The paper's quadrotors (Section VI-B). So far: the offline design of their
//! reference-generic terminal ingredients ([`crate::terminal`]); the scenario kind itself
//! (circle task, task switch) is not built yet.
//!
//! About a reference, the Euler-sampled quadrotor's Jacobian depends on the reference only
//! through `1/cos²` of its tilt angles (the `tan` in `v̇₁ = g tan θ`, `v̇₂ = g tan φ`), so
//! `θ = (1/cos² θ_r, 1/cos² φ_r)` in `[1, 1/cos²(0.75)]²` for the references' tilt bound
//! 0.75 rad.

use crate::terminal::{Lpv, Terminal};
use dyncoop_dynamics::{Integrator, Quadrotor};
use nalgebra::{DMatrix, DVector, SVector};
use num_dual::Dual64;
use serde::{Deserialize, Serialize};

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
