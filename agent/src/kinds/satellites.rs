//! The satellite constellation (paper, Section IV-B): planar satellites on a chain keep a
//! fixed angular spacing on a common circular reference orbit.

use super::{integrator, settings, Setup};
use crate::nlp::{CostPart, ObjectiveTerm, Quadratic};
use crate::problem::{CooperationObjective, Layout, MpcSpec, TerminalKind};
use dyncoop_dynamics::{Sampled, Satellite, Scaling};
use dyncoop_protocol::scenario::{ModelSpec, Scenario, TaskSpec};
use dyncoop_protocol::AgentId;
use std::f64::consts::PI;
use std::sync::Arc;

/// Internal unit of orbital radius offset and radial speed: the authors' megametre.
pub const MEGA: f64 = 1e6;

/// The satellite model of a scenario (SI).
pub fn model(s: &Scenario) -> Satellite {
    let ModelSpec::Satellite { mu, mass, .. } = s.model else {
        panic!("the satellites kind needs the satellite model (validated scenarios only)")
    };
    Satellite { mu, mass }
}

/// Radius of the reference orbit, m: the circular orbit of period `T·h`. A circular orbit
/// is an exact fixed point of RK4 (f does not depend on θ), so the closed form is exact
/// for the sampled model.
pub fn reference_radius(s: &Scenario) -> f64 {
    model(s).circular_radius(s.mpc.period as f64 * s.sampling_time)
}

/// The solver's pieces for a constellation scenario.
pub fn setup(s: &Scenario) -> Setup<Satellite, 4, 2> {
    let ModelSpec::Satellite {
        integrator: integ,
        substeps,
        ..
    } = s.model
    else {
        panic!("the satellites kind needs the satellite model (validated scenarios only)")
    };
    let TaskSpec::Constellation {
        spacing_deg,
        weight,
    } = s.task
    else {
        panic!("the satellites kind needs the constellation task (validated scenarios only)")
    };
    let sat = model(s);
    let (nn, tt) = (s.mpc.horizon as usize, s.mpc.period as usize);
    let r_ref = reference_radius(s);
    let scaling = Scaling {
        x_offset: [r_ref, 0.0, 0.0, 0.0],
        x_scale: [MEGA, 1.0, MEGA, 1.0],
        u_scale: [MEGA, MEGA],
    };
    let model = Sampled {
        model: sat,
        h: s.sampling_time,
        integrator: integrator(integ),
        substeps: substeps as usize,
        scaling,
    };
    let xs = |v: &[f64]| -> [f64; 4] {
        std::array::from_fn(|i| (v[i] - scaling.x_offset[i]) / scaling.x_scale[i])
    };
    let us = |v: &[f64]| -> [f64; 2] { std::array::from_fn(|i| v[i] / scaling.u_scale[i]) };
    let c = &s.constraints;
    let spec = MpcSpec {
        horizon: nn,
        period: tt,
        q: std::array::from_fn(|i| s.cost.state_weights[i] * scaling.x_scale[i].powi(2)),
        r: std::array::from_fn(|i| s.cost.input_weights[i] * scaling.u_scale[i].powi(2)),
        change_weight: s.cost.change_weight,
        x_lb: xs(&c.state_min),
        x_ub: xs(&c.state_max),
        u_lb: us(&c.input_min),
        u_ub: us(&c.input_max),
        // Admissible references: the zero-thrust circular orbit of period T·h, with r_T,
        // v_T and u_T pinned. The reference dynamics then force ω_T = ω_ref. The
        // authors also box ω_T by ±ω_ref; that bound is implied, and because the forced
        // value sits exactly on it, it leaves an interior-point QP solver no strictly
        // feasible point (Clarabel stalls at its iteration limit), so it is left out.
        xt_lb: [0.0, f64::NEG_INFINITY, 0.0, f64::NEG_INFINITY],
        xt_ub: [0.0, f64::INFINITY, 0.0, f64::INFINITY],
        ut_lb: [0.0; 2],
        ut_ub: [0.0; 2],
        yt_lb: vec![f64::NEG_INFINITY],
        yt_ub: vec![f64::INFINITY],
        period_offset: [0.0, 2.0 * PI, 0.0, 0.0],
        outputs: vec![1],
        drop_curvature: true,
        terminal: TerminalKind::Equality,
        u_rest: [0.0; 2],
    };
    Setup {
        kind: "satellites",
        model,
        spec,
        task: Arc::new(Constellation {
            spacing: spacing_deg.to_radians(),
            weight,
        }),
        settings: settings(s),
        phases: Vec::new(),
    }
}

/// The constellation objective: `W_i = w·|N_i| Σ_{j∈N_i} Σ_τ Δθ_ij(τ)²` with
/// `Δθ_ij = ŷ_j − y_i − spacing` for `i < j` and `y_i − ŷ_j − spacing` for `i > j`.
#[derive(Debug, Clone, Copy)]
pub struct Constellation {
    /// Desired spacing, rad.
    pub spacing: f64,
    /// The weight `w` (the paper's ½).
    pub weight: f64,
}

impl CooperationObjective for Constellation {
    fn term(&self, me: AgentId, layout: &Layout, _t: u32) -> Box<dyn ObjectiveTerm> {
        let mut quad = Quadratic::new(CostPart::Cooperation, layout.n);
        let w = self.weight * layout.copies.len() as f64;
        for c in &layout.copies {
            let (j, start) = (c.owner, layout.copy(c.owner).expect("the output is copied"));
            for k in 0..layout.y_len() {
                let (yi, yj) = (layout.yt() + k, start + k);
                let coeffs = if me < j {
                    [(yj, 1.0), (yi, -1.0)]
                } else {
                    [(yi, 1.0), (yj, -1.0)]
                };
                quad.add_squared_residual(&coeffs, self.spacing, w);
            }
        }
        Box::new(quad)
    }
}
