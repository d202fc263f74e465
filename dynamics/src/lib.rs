//! Vehicle models for dyncoop.
//!
//! Every model is written once, generic over the scalar type ([`Scalar`]), so the same code
//! yields `f64` values for the plant and exact derivatives (forward-mode dual numbers from
//! `num-dual`) for the solver. Nothing here knows about optimisation or transport.
#![deny(missing_docs)]

pub mod discretize;
pub mod double_integrator;
pub mod quadrotor;
pub mod satellite;
pub mod scaling;

pub use discretize::{euler_step, rk4_step, Integrator};
pub use double_integrator::DoubleIntegrator;
pub use quadrotor::Quadrotor;
pub use satellite::Satellite;
pub use scaling::{Sampled, Scaling};

use nalgebra::SVector;
use num_dual::DualNum;

/// A scalar the models can be evaluated with: `f64` or any `num-dual` number over `f64`.
pub trait Scalar: DualNum<Primitive = f64> + Copy {}
impl<T: DualNum<Primitive = f64> + Copy> Scalar for T {}

/// Continuous-time dynamics `ẋ = f(x, u)` with `NX` states and `NU` inputs, in SI units.
pub trait Dynamics<const NX: usize, const NU: usize> {
    /// Names of the state components, in order, as they appear in recorded files.
    const STATE_NAMES: [&'static str; NX];
    /// Names of the input components, in order.
    const INPUT_NAMES: [&'static str; NU];

    /// The right-hand side `f(x, u)`.
    fn rhs<T: Scalar>(&self, x: &SVector<T, NX>, u: &SVector<T, NU>) -> SVector<T, NX>;
}
