//! Explicit one-step discretizations of continuous-time dynamics.

use crate::{Dynamics, Scalar};
use nalgebra::SVector;
use serde::{Deserialize, Serialize};

/// Which explicit scheme integrates one sampling period.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Integrator {
    /// Classic fourth-order Runge–Kutta.
    #[default]
    Rk4,
    /// Forward Euler.
    Euler,
}

impl Integrator {
    /// Integrate `f` over `h` seconds in `substeps` equal sub-steps with zero-order-hold `u`.
    pub fn step<M, T, const NX: usize, const NU: usize>(
        self,
        model: &M,
        x: &SVector<T, NX>,
        u: &SVector<T, NU>,
        h: f64,
        substeps: usize,
    ) -> SVector<T, NX>
    where
        M: Dynamics<NX, NU>,
        T: Scalar,
    {
        match self {
            Integrator::Rk4 => rk4_step(model, x, u, h, substeps),
            Integrator::Euler => euler_step(model, x, u, h, substeps),
        }
    }
}

/// RK4 over `h` in `substeps` sub-steps (at least one).
pub fn rk4_step<M, T, const NX: usize, const NU: usize>(
    model: &M,
    x: &SVector<T, NX>,
    u: &SVector<T, NU>,
    h: f64,
    substeps: usize,
) -> SVector<T, NX>
where
    M: Dynamics<NX, NU>,
    T: Scalar,
{
    let n = substeps.max(1);
    let dt = h / n as f64;
    let mut x = *x;
    for _ in 0..n {
        let k1 = model.rhs(&x, u);
        let k2 = model.rhs(&(x + k1 * T::from(0.5 * dt)), u);
        let k3 = model.rhs(&(x + k2 * T::from(0.5 * dt)), u);
        let k4 = model.rhs(&(x + k3 * T::from(dt)), u);
        x += (k1 + (k2 + k3) * T::from(2.0) + k4) * T::from(dt / 6.0);
    }
    x
}

/// Forward Euler over `h` in `substeps` sub-steps (at least one).
pub fn euler_step<M, T, const NX: usize, const NU: usize>(
    model: &M,
    x: &SVector<T, NX>,
    u: &SVector<T, NU>,
    h: f64,
    substeps: usize,
) -> SVector<T, NX>
where
    M: Dynamics<NX, NU>,
    T: Scalar,
{
    let n = substeps.max(1);
    let dt = h / n as f64;
    let mut x = *x;
    for _ in 0..n {
        x += model.rhs(&x, u) * T::from(dt);
    }
    x
}
