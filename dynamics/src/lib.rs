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

    /// Which states and inputs `f` may be nonlinear in. Unmarked arguments must enter `f`
    /// affinely with constant coefficients, and the rates of the marked states must not
    /// depend on them. Then every Runge–Kutta or Euler step (also scaled) is affine in the
    /// unmarked arguments plus a function of the marked ones, so its second derivatives
    /// vanish outside the marked pairs and the solver takes curvature only there. By
    /// default everything is marked.
    const NONLINEAR_STATES: [bool; NX] = [true; NX];
    /// The inputs' half of [`Dynamics::NONLINEAR_STATES`].
    const NONLINEAR_INPUTS: [bool; NU] = [true; NU];

    /// Whether argument `a` (states `0..NX`, then inputs) is marked nonlinear.
    fn nonlinear_arg(a: usize) -> bool {
        if a < NX {
            Self::NONLINEAR_STATES[a]
        } else {
            Self::NONLINEAR_INPUTS[a - NX]
        }
    }

    /// The right-hand side `f(x, u)`.
    fn rhs<T: Scalar>(&self, x: &SVector<T, NX>, u: &SVector<T, NU>) -> SVector<T, NX>;
}

#[cfg(test)]
mod tests {
    use super::*;
    use num_dual::HyperDual64;

    /// The declared curvature structure holds for the sampled map: at pseudo-random points
    /// every second derivative with an unmarked argument is exactly zero, under RK4 and
    /// Euler, with sub-steps and an affine scaling.
    fn assert_curvature_structure<M: Dynamics<NX, NU> + Copy, const NX: usize, const NU: usize>(
        model: M,
        h: f64,
        centre: [f64; NX],
        spread: [f64; NX],
        u_spread: [f64; NU],
    ) {
        let mut s: u64 = 7;
        let mut rnd = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        };
        for (integrator, substeps) in [
            (Integrator::Rk4, 1),
            (Integrator::Rk4, 3),
            (Integrator::Euler, 2),
        ] {
            let sampled = Sampled {
                model,
                h,
                integrator,
                substeps,
                scaling: Scaling {
                    x_offset: centre,
                    x_scale: spread,
                    u_scale: u_spread,
                },
            };
            for _ in 0..5 {
                let x: [f64; NX] = std::array::from_fn(|_| 0.5 * rnd());
                let u: [f64; NU] = std::array::from_fn(|_| rnd());
                for a in 0..NX + NU {
                    for b in a..NX + NU {
                        let seed = |i: usize, v: f64| {
                            HyperDual64::new(v, (i == a) as u8 as f64, (i == b) as u8 as f64, 0.0)
                        };
                        let xs = SVector::from_fn(|k, _| seed(k, x[k]));
                        let us = SVector::from_fn(|k, _| seed(k + NX, u[k]));
                        let next = sampled.step(&xs, &us);
                        if !(M::nonlinear_arg(a) && M::nonlinear_arg(b)) {
                            for k in 0..NX {
                                assert_eq!(
                                    next[k].eps1eps2, 0.0,
                                    "{integrator:?}: d²F_{k}/d{a}d{b} is not zero"
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn declared_curvature_structure_holds_works() {
        let sat = Satellite::default();
        let r = sat.circular_radius(5640.0);
        assert_curvature_structure(
            sat,
            120.0,
            [r, 0.0, 0.0, sat.circular_rate(r)],
            [1e5, 1.0, 50.0, 1e-4],
            [0.237, 0.237],
        );
        assert_curvature_structure(
            Quadrotor::default(),
            0.1,
            [0.0; 10],
            [1.0, 1.0, 1.0, 0.3, 0.3, 1.0, 1.0, 1.0, 1.0, 1.0],
            [1.0, 1.0, 11.0],
        );
        assert_curvature_structure(DoubleIntegrator, 0.5, [0.0; 4], [10.0; 4], [1.0; 2]);
    }
}
