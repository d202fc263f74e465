//! Planar double integrator (paper, Section VI-A, the narrow path).

use crate::{Dynamics, Scalar};
use nalgebra::SVector;
use serde::{Deserialize, Serialize};

/// A point mass in the plane driven by its acceleration.
///
/// State `[p_x, p_y, v_x, v_y]` (m, m/s), input `[a_x, a_y]` (m/s²): `ṗ = v`, `v̇ = u`.
/// Forward Euler over one sampling period `h` gives the authors' discrete model
/// `p⁺ = p + h v`, `v⁺ = v + h u` (not the zero-order-hold one, which adds `½h²u` to `p`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct DoubleIntegrator;

impl Dynamics<4, 2> for DoubleIntegrator {
    const STATE_NAMES: [&'static str; 4] = ["p_x", "p_y", "v_x", "v_y"];
    const INPUT_NAMES: [&'static str; 2] = ["a_x", "a_y"];
    // Linear: no curvature anywhere.
    const NONLINEAR_STATES: [bool; 4] = [false; 4];
    const NONLINEAR_INPUTS: [bool; 2] = [false; 2];

    fn rhs<T: Scalar>(&self, x: &SVector<T, 4>, u: &SVector<T, 2>) -> SVector<T, 4> {
        SVector::from([x[2], x[3], u[0], u[1]])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Integrator;

    #[test]
    fn euler_step_is_the_authors_discrete_model_works() {
        let x = SVector::from([-20.0, 0.5, 0.3, -0.2]);
        let u = SVector::from([0.25, -0.1]);
        let next = Integrator::Euler.step(&DoubleIntegrator, &x, &u, 1.0, 1);
        assert_eq!(
            next,
            SVector::from([-19.7, 0.3, 0.55, -0.30000000000000004])
        );
    }
}
