//! `summary.json`: what a run did, step by step.

use dyncoop_protocol::AgentId;
use serde::Serialize;

/// Cost parts summed over the live agents, each evaluated at the agent's local solution.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct CostParts {
    /// Σ_i J_tr,i: tracking of the artificial references.
    pub tracking: f64,
    /// Σ_i W_i: the cooperation objective.
    pub cooperation: f64,
    /// Σ_i V_Δ,i: the change penalty (0 when omitted).
    pub change: f64,
}

/// One closed-loop step.
#[derive(Debug, Clone, Serialize)]
pub struct StepRecord {
    /// Step index.
    pub step: u32,
    /// Wall time of the whole step (all agents' d-SQP/ADMM), s.
    pub wall_time_s: f64,
    /// Cost parts.
    pub cost: CostParts,
    /// Local QP solves, summed over agents.
    pub qp_solves: u32,
    /// Local QPs that failed and fell back to the shifted candidate.
    pub qp_fallbacks: u32,
    /// Outer iterations (summed over agents) in which the constraint curvature was dropped.
    pub dropped_curvature: u32,
    /// Largest violation of an input bound by an applied input, SI (0 if none).
    pub max_input_violation: f64,
    /// Largest violation of a state bound by a plant state at this step, SI (0 if none).
    pub max_state_violation: f64,
    /// Live agents.
    pub agents: Vec<AgentId>,
}

/// A topology event that took effect.
#[derive(Debug, Clone, Serialize)]
pub struct EventRecord {
    /// First step in which it was in effect.
    pub step: u32,
    /// What happened: `"remove"` (scripted).
    pub kind: String,
    /// Agents concerned.
    pub agents: Vec<AgentId>,
    /// Topology epoch from this step on.
    pub epoch: u32,
}

/// Everything `summary.json` holds.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// Scenario name.
    pub scenario: String,
    /// `"in-process"`.
    pub mode: String,
    /// Steps asked for.
    pub steps_requested: u32,
    /// Steps completed.
    pub steps_done: u32,
    /// Total wall time, s.
    pub wall_time_s: f64,
    /// Total QP fallbacks.
    pub qp_fallbacks: u64,
    /// Why the run ended early, if it did.
    pub error: Option<String>,
    /// Events.
    pub events: Vec<EventRecord>,
    /// Per step.
    pub per_step: Vec<StepRecord>,
}
