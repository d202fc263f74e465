//! Agent → plant: the input to apply, with the solver figures of the step.

use serde::{Deserialize, Serialize};

/// Per-step solver figures an agent reports with its actuation.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct StepStats {
    /// Tracking, cooperation and change cost at the agent's local solution.
    pub cost: [f64; 3],
    /// Local QP solves.
    pub qp_solves: u32,
    /// QPs that fell back to the candidate.
    pub qp_fallbacks: u32,
    /// QPs the fast backend could not solve and Clarabel solved instead.
    pub qp_backend_fallbacks: u32,
    /// QP backend iterations (working-set changes plus multiplier updates, or
    /// interior-point iterations).
    pub qp_iterations: u64,
    /// Outer iterations whose constraint curvature was dropped.
    pub dropped_curvature: u32,
    /// Wall time of the agent's step, s.
    pub wall_time: f64,
    /// Part of it spent waiting for neighbours' messages, s.
    pub wait_time: f64,
    /// Part of it in QP setups and solves, s.
    pub qp_time: f64,
    /// Part of it in linearization and convexification, s.
    pub linearize_time: f64,
    /// The task's own decision variables at the solution (the quadrotors' radius and
    /// centre; empty for tasks without them).
    pub task_parameters: Vec<f64>,
    /// Messages the agent dropped since its previous actuation, per sending service.
    pub dropped: std::collections::BTreeMap<String, u64>,
    /// KKT factorizations of the QP backend in the step's final solve (0 for backends
    /// that do not count them). Defaulted so that recordings made before it still read.
    #[serde(default)]
    pub kkt_factorizations: u64,
    /// Back-substitutions with the KKT factors in the step's final solve (0 for backends
    /// that do not count them).
    #[serde(default)]
    pub kkt_solves: u64,
}

/// Agent → plant: the input to apply now (SI). (The plan it belongs to travels to the
/// neighbours as a [`Plan`](crate::Plan); the plant needs only the input.)
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Actuation {
    /// Input `u_i(0)`, SI.
    pub input: Vec<f64>,
    /// Solver figures of the step.
    pub stats: StepStats,
}
