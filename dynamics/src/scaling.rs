//! Affine scaling between SI quantities and the solver's internal coordinates.
//!
//! Orbital radii are ~7e6 m while the manoeuvres are metres to kilometres; solving in SI
//! would put ten orders of magnitude between the entries of one Jacobian. The solver works
//! in `x_s = (x − offset) / scale`, `u_s = u / u_scale`; files and messages stay SI.

use crate::{Dynamics, Integrator, Scalar};
use nalgebra::SVector;

/// Per-component affine map `x = offset + scale · x_s`, `u = u_scale · u_s`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scaling<const NX: usize, const NU: usize> {
    /// State offset in SI units.
    pub x_offset: [f64; NX],
    /// State scale (SI units per internal unit).
    pub x_scale: [f64; NX],
    /// Input scale (SI units per internal unit).
    pub u_scale: [f64; NU],
}

impl<const NX: usize, const NU: usize> Scaling<NX, NU> {
    /// No scaling.
    pub fn identity() -> Self {
        Self {
            x_offset: [0.0; NX],
            x_scale: [1.0; NX],
            u_scale: [1.0; NU],
        }
    }

    /// SI state from internal state.
    pub fn state_to_si<T: Scalar>(&self, xs: &SVector<T, NX>) -> SVector<T, NX> {
        SVector::from_fn(|i, _| xs[i] * self.x_scale[i] + self.x_offset[i])
    }

    /// Internal state from SI state.
    pub fn state_from_si<T: Scalar>(&self, x: &SVector<T, NX>) -> SVector<T, NX> {
        SVector::from_fn(|i, _| (x[i] - self.x_offset[i]) * (1.0 / self.x_scale[i]))
    }

    /// SI input from internal input.
    pub fn input_to_si<T: Scalar>(&self, us: &SVector<T, NU>) -> SVector<T, NU> {
        SVector::from_fn(|i, _| us[i] * self.u_scale[i])
    }
}

/// A sampled model in internal coordinates: `x_s⁺ = F_s(x_s, u_s)`.
#[derive(Debug, Clone, Copy)]
pub struct Sampled<M, const NX: usize, const NU: usize> {
    /// The continuous-time model (SI).
    pub model: M,
    /// Sampling period, s.
    pub h: f64,
    /// Integration scheme.
    pub integrator: Integrator,
    /// Sub-steps per sampling period.
    pub substeps: usize,
    /// Internal coordinates.
    pub scaling: Scaling<NX, NU>,
}

impl<M: Dynamics<NX, NU>, const NX: usize, const NU: usize> Sampled<M, NX, NU> {
    /// One sampling period in internal coordinates.
    pub fn step<T: Scalar>(&self, xs: &SVector<T, NX>, us: &SVector<T, NU>) -> SVector<T, NX> {
        let x = self.scaling.state_to_si(xs);
        let u = self.scaling.input_to_si(us);
        let next = self
            .integrator
            .step(&self.model, &x, &u, self.h, self.substeps);
        self.scaling.state_from_si(&next)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Satellite;
    use nalgebra::{SMatrix, SVector};
    use num_dual::{jacobian, DualSVec64};

    fn sampled() -> Sampled<Satellite, 4, 2> {
        let sat = Satellite::default();
        let r_ref = sat.circular_radius(47.0 * 120.0);
        Sampled {
            model: sat,
            h: 120.0,
            integrator: Integrator::Rk4,
            substeps: 1,
            scaling: Scaling {
                x_offset: [r_ref, 0.0, 0.0, 0.0],
                x_scale: [1e6, 1.0, 1e6, 1.0],
                u_scale: [1e6, 1e6],
            },
        }
    }

    /// Forward-mode AD of the sampled map agrees with central differences. Step 1e-6 in
    /// internal units balances truncation (O(ε²)·f''') and round-off (O(1e-16/ε)); the
    /// agreement to expect is ~1e-7 relative to the entry's magnitude.
    #[test]
    fn ad_jacobian_matches_finite_differences_works() {
        let m = sampled();
        let z0 = SVector::<f64, 6>::from([0.01, 0.4, 1e-5, 1.1e-3, 2e-7, -1e-7]);
        let (_, jac) = jacobian(
            |z: SVector<DualSVec64<6>, 6>| {
                let x = SVector::from([z[0], z[1], z[2], z[3]]);
                let u = SVector::from([z[4], z[5]]);
                m.step(&x, &u)
            },
            &z0,
        );
        let f = |z: &SVector<f64, 6>| {
            m.step(
                &SVector::from([z[0], z[1], z[2], z[3]]),
                &SVector::from([z[4], z[5]]),
            )
        };
        let mut fd = SMatrix::<f64, 4, 6>::zeros();
        for j in 0..6 {
            let eps = 1e-6 * z0[j].abs().max(1e-3);
            let mut zp = z0;
            let mut zm = z0;
            zp[j] += eps;
            zm[j] -= eps;
            fd.set_column(j, &((f(&zp) - f(&zm)) / (2.0 * eps)));
        }
        for i in 0..4 {
            for j in 0..6 {
                let scale = jac.row(i).abs().max().max(1e-12);
                assert!(
                    (jac[(i, j)] - fd[(i, j)]).abs() <= 1e-6 * scale,
                    "entry ({i},{j}): AD {} vs FD {}",
                    jac[(i, j)],
                    fd[(i, j)]
                );
            }
        }
    }

    #[test]
    fn scaling_roundtrip_works() {
        let m = sampled();
        let x = SVector::from([6.9e6, 1.0, 3.0, 1e-3]);
        let back = m.scaling.state_to_si(&m.scaling.state_from_si(&x));
        assert!((back - x).abs().max() < 1e-8);
    }
}
