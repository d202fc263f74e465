//! From a scenario file to the solver's pieces, in the solver's internal units.

use crate::problem::{Constellation, MpcSpec};
use crate::solver::{AgentSolver, SolverSettings};
use dyncoop_dynamics::{Integrator, Sampled, Satellite, Scaling};
use dyncoop_protocol::scenario::{IntegratorKind, ModelSpec, Scenario, TaskSpec};
use nalgebra::SVector;
use std::collections::BTreeSet;
use std::f64::consts::PI;
use std::sync::Arc;

/// Internal unit of orbital radius offset and radial speed: the authors' megametre.
pub const MEGA: f64 = 1e6;

/// Map the scenario's integrator onto the dynamics crate's.
pub fn integrator(k: IntegratorKind) -> Integrator {
    match k {
        IntegratorKind::Rk4 => Integrator::Rk4,
        IntegratorKind::Euler => Integrator::Euler,
    }
}

/// The satellite constellation's solver pieces.
#[derive(Debug, Clone)]
pub struct SatelliteSetup {
    /// The agents' prediction model (internal units).
    pub model: Sampled<Satellite, 4, 2>,
    /// The true plant (SI, its own integrator).
    pub plant: Sampled<Satellite, 4, 2>,
    /// Local problem specification (internal units).
    pub spec: MpcSpec<4, 2>,
    /// The cooperation objective.
    pub coop: Constellation,
    /// Iteration scheme.
    pub settings: SolverSettings,
    /// Radius of the reference orbit, m.
    pub r_ref: f64,
}

impl SatelliteSetup {
    /// Build from a validated scenario.
    pub fn from_scenario(s: &Scenario) -> Self {
        let ModelSpec::Satellite {
            mu,
            mass,
            integrator: integ,
            substeps,
        } = s.model.clone();
        let TaskSpec::Constellation {
            spacing_deg,
            weight,
        } = s.task.clone();
        let sat = Satellite { mu, mass };
        let (nn, tt) = (s.mpc.horizon as usize, s.mpc.period as usize);
        let h = s.sampling_time;
        // The reference orbit's period is T·h. A circular orbit is an exact fixed point of
        // RK4 (f does not depend on θ), so the closed form is exact for the sampled model.
        let r_ref = sat.circular_radius(tt as f64 * h);
        let scaling = Scaling {
            x_offset: [r_ref, 0.0, 0.0, 0.0],
            x_scale: [MEGA, 1.0, MEGA, 1.0],
            u_scale: [MEGA, MEGA],
        };
        let model = Sampled {
            model: sat,
            h,
            integrator: integrator(integ),
            substeps: substeps as usize,
            scaling,
        };
        let plant = Sampled {
            model: sat,
            h,
            integrator: integrator(s.plant.integrator),
            substeps: s.plant.substeps as usize,
            scaling: Scaling::identity(),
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
            period_offset: [0.0, 2.0 * PI, 0.0, 0.0],
            outputs: vec![1],
            share_states: false,
            drop_curvature: true,
        };
        Self {
            model,
            plant,
            spec,
            coop: Constellation {
                spacing: spacing_deg.to_radians(),
                weight,
            },
            settings: SolverSettings {
                sqp_iterations: s.mpc.sqp_iterations as usize,
                admm_iterations: s.mpc.admm_iterations as usize,
                rho: s.mpc.admm_penalty,
                backend: s.mpc.qp_backend,
            },
            r_ref,
        }
    }
}

impl SatelliteSetup {
    /// One solver per agent of the scenario (file order), in its initial topology.
    pub fn solvers(&self, s: &Scenario, run: u64) -> Vec<AgentSolver<Satellite, 4, 2>> {
        let alive: BTreeSet<_> = s.agent_ids().into_iter().collect();
        let topo = s.topology(&alive);
        s.agents
            .iter()
            .map(|a| {
                AgentSolver::new(
                    a.id,
                    run,
                    self.model,
                    self.spec.clone(),
                    Arc::new(self.coop),
                    self.settings,
                    &topo,
                )
            })
            .collect()
    }

    /// The agents' initial states in the solver's units (file order).
    pub fn initial_states(&self, s: &Scenario) -> Vec<SVector<f64, 4>> {
        s.agents
            .iter()
            .map(|a| {
                self.model
                    .scaling
                    .state_from_si(&SVector::from_column_slice(&a.x0))
            })
            .collect()
    }
}

/// Every agent's candidate for the coming step with its copies set to the owners'
/// candidate outputs — what the plan exchange produces (for the oracle, tests, benchmarks).
pub fn synced_candidates(
    solvers: &[AgentSolver<Satellite, 4, 2>],
    x0: &[SVector<f64, 4>],
) -> Vec<Vec<f64>> {
    let mut cands: Vec<Vec<f64>> = solvers
        .iter()
        .zip(x0)
        .map(|(v, x)| v.candidate(x))
        .collect();
    for i in 0..solvers.len() {
        let lay = solvers[i].layout().clone();
        for &(j, start) in &lay.copies {
            let o = solvers
                .iter()
                .position(|v| v.id() == j)
                .expect("neighbour in the team");
            let ol = solvers[o].layout();
            let src = cands[o][ol.yt()..ol.yt() + ol.y_len()].to_vec();
            cands[i][start..start + lay.y_len()].copy_from_slice(&src);
        }
    }
    cands
}
