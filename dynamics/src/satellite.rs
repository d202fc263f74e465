//! Satellite in a planar orbit, in polar coordinates (paper, Section IV-B).

use crate::{Dynamics, Scalar};
use nalgebra::SVector;
use serde::{Deserialize, Serialize};

/// Earth's standard gravitational parameter used by the paper, m³/s².
pub const MU_EARTH: f64 = 3.986e14;

/// A satellite of mass `mass` around a body with gravitational parameter `mu`.
///
/// State `[r, θ, v_r, ω]` (m, rad, m/s, rad/s), input `[F_r, F_θ]` (N):
/// `ṙ = v_r`, `θ̇ = ω`, `v̇_r = r ω² − μ/r² + F_r/m`, `ω̇ = −2 v_r ω / r + F_θ/(m r)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Satellite {
    /// Gravitational parameter μ, m³/s².
    pub mu: f64,
    /// Mass, kg.
    pub mass: f64,
}

impl Default for Satellite {
    fn default() -> Self {
        Self {
            mu: MU_EARTH,
            mass: 200.0,
        }
    }
}

impl Satellite {
    /// Radius of the circular orbit whose period is `period` seconds (Kepler's third law).
    pub fn circular_radius(&self, period: f64) -> f64 {
        (self.mu * (period / (2.0 * std::f64::consts::PI)).powi(2)).cbrt()
    }

    /// Angular rate of the circular orbit of radius `r`.
    pub fn circular_rate(&self, r: f64) -> f64 {
        (self.mu / (r * r * r)).sqrt()
    }
}

impl Dynamics<4, 2> for Satellite {
    const STATE_NAMES: [&'static str; 4] = ["r", "theta", "v_r", "omega"];
    const INPUT_NAMES: [&'static str; 2] = ["F_r", "F_theta"];
    // The orbit is rotation invariant: nothing depends on θ, whose rate is ω.
    const NONLINEAR_STATES: [bool; 4] = [true, false, true, true];

    fn rhs<T: Scalar>(&self, x: &SVector<T, 4>, u: &SVector<T, 2>) -> SVector<T, 4> {
        let (r, v, w) = (x[0], x[2], x[3]);
        let inv_m = 1.0 / self.mass;
        SVector::from([
            v,
            w,
            r * w * w - (r * r).recip() * self.mu + u[0] * inv_m,
            -(v * w * 2.0) / r + u[1] * inv_m / r,
        ])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rk4_step;
    use approx::assert_relative_eq;

    #[test]
    fn reference_orbit_radius_matches_paper_works() {
        let sat = Satellite::default();
        // T = 47 steps of h = 120 s; the paper prints 6848.234 km.
        let r = sat.circular_radius(47.0 * 120.0);
        assert_relative_eq!(r / 1e3, 6848.23395327399, max_relative = 1e-12);
    }

    /// The zero-thrust reference orbit must close after T RK4 steps: θ advances by 2π and
    /// r, v_r, ω return. RK4's local error at h = 120 s on a 5640 s orbit is O((ωh)^5) ≈ 1e-5
    /// relative per step in the worst case; circular orbits are far better behaved (only
    /// the phase drifts), so we state 1e-6 rad for θ and 1e-3 m for r.
    #[test]
    fn reference_orbit_closes_after_period_works() {
        let sat = Satellite::default();
        let (t_steps, h) = (47, 120.0);
        let r = sat.circular_radius(t_steps as f64 * h);
        let x0 = SVector::from([r, 0.3, 0.0, sat.circular_rate(r)]);
        let u = SVector::from([0.0, 0.0]);
        let mut x = x0;
        for _ in 0..t_steps {
            x = rk4_step(&sat, &x, &u, h, 1);
        }
        assert!(
            (x[1] - x0[1] - 2.0 * std::f64::consts::PI).abs() < 1e-6,
            "θ drift {}",
            x[1] - x0[1] - 2.0 * std::f64::consts::PI
        );
        assert!((x[0] - x0[0]).abs() < 1e-3, "r drift {} m", x[0] - x0[0]);
        assert!(x[2].abs() < 1e-6);
        assert_relative_eq!(x[3], x0[3], max_relative = 1e-9);
    }
}
