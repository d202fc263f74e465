//! The paper's quadrotor (Section VI-B), a 10-state model of a quadrotor flying at low
//! tilt with attitude loops closed (the authors' parameters).

use crate::{Dynamics, Scalar};
use nalgebra::SVector;
use serde::{Deserialize, Serialize};

/// A quadrotor with inner attitude loops.
///
/// State `[z₁, z₂, z₃, θ, φ, v₁, v₂, v₃, ω_θ, ω_φ]` (m, rad, m/s, rad/s), input
/// `[u_θ, u_φ, u_T]` (rad, rad, m/s² per unit thrust command):
/// `ż = v`, `θ̇ = −d_φ θ + ω_θ`, `φ̇ = −d_φ φ + ω_φ`, `v̇₁ = g tan θ`, `v̇₂ = g tan φ`,
/// `v̇₃ = −g + k_T u_T`, `ω̇_θ = −d_ω θ + k_m u_θ`, `ω̇_φ = −d_ω φ + k_m u_φ`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quadrotor {
    /// Gravitational acceleration `g`, m/s².
    pub g: f64,
    /// Angle damping `d_φ`, 1/s.
    pub d_phi: f64,
    /// Angle-to-rate feedback `d_ω`, 1/s².
    pub d_omega: f64,
    /// Motor gain `k_m`, 1/s².
    pub k_motor: f64,
    /// Thrust gain `k_T`.
    pub k_thrust: f64,
}

impl Default for Quadrotor {
    /// The authors' values: g = 9.81, d_φ = 8, d_ω = 10, k_m = 10, k_T = 0.91.
    fn default() -> Self {
        Self {
            g: 9.81,
            d_phi: 8.0,
            d_omega: 10.0,
            k_motor: 10.0,
            k_thrust: 0.91,
        }
    }
}

impl Quadrotor {
    /// The thrust command that hovers: `g / k_T`.
    pub fn hover_thrust(&self) -> f64 {
        self.g / self.k_thrust
    }
}

impl Dynamics<10, 3> for Quadrotor {
    const STATE_NAMES: [&'static str; 10] = [
        "z_1",
        "z_2",
        "z_3",
        "theta",
        "phi",
        "v_1",
        "v_2",
        "v_3",
        "omega_theta",
        "omega_phi",
    ];
    const INPUT_NAMES: [&'static str; 3] = ["u_theta", "u_phi", "u_thrust"];
    // Only the attitude loop (angles, their rates and commands) is nonlinear: position
    // and velocity integrate, and the thrust enters the vertical acceleration linearly.
    const NONLINEAR_STATES: [bool; 10] = [
        false, false, false, true, true, false, false, false, true, true,
    ];
    const NONLINEAR_INPUTS: [bool; 3] = [true, true, false];

    fn rhs<T: Scalar>(&self, x: &SVector<T, 10>, u: &SVector<T, 3>) -> SVector<T, 10> {
        let (th, ph) = (x[3], x[4]);
        SVector::from([
            x[5],
            x[6],
            x[7],
            th * (-self.d_phi) + x[8],
            ph * (-self.d_phi) + x[9],
            th.tan() * self.g,
            ph.tan() * self.g,
            u[2] * self.k_thrust - self.g,
            th * (-self.d_omega) + u[0] * self.k_motor,
            ph * (-self.d_omega) + u[1] * self.k_motor,
        ])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Integrator;

    #[test]
    fn hover_is_an_equilibrium_and_tilt_accelerates_works() {
        let q = Quadrotor::default();
        let x = SVector::<f64, 10>::from_fn(|i, _| if i == 0 { 1.5 } else { 0.0 });
        let hover = SVector::from([0.0, 0.0, q.hover_thrust()]);
        let next = Integrator::Euler.step(&q, &x, &hover, 0.1, 1);
        assert!((next - x).norm() < 1e-15);
        // Tilted by θ: v₁ grows by h·g·tan θ in one Euler step.
        let mut tilted = x;
        tilted[3] = 0.1;
        let next = Integrator::Euler.step(&q, &tilted, &hover, 0.1, 1);
        assert!((next[5] - 0.1 * 9.81 * 0.1f64.tan()).abs() < 1e-15);
        assert!((next[3] - (0.1 - 0.1 * 8.0 * 0.1)).abs() < 1e-15);
    }
}
