//! `summary.json`: what a run did, step by step.

pub use dyncoop_plant_sim::record::{CostParts, StepRecord};
use dyncoop_protocol::AgentId;
use serde::Serialize;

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

/// A process that ended without being told to.
#[derive(Debug, Clone, Serialize)]
pub struct FailureRecord {
    /// The agent.
    pub agent: AgentId,
    /// The step under way when its exit was seen (solved again without it).
    pub step: u32,
    /// Its exit status.
    pub status: String,
    /// Topology epoch announced after it.
    pub epoch: u32,
}

/// Everything `summary.json` holds.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// Scenario name.
    pub scenario: String,
    /// `"in-process"` or `"processes"`.
    pub mode: String,
    /// Steps asked for.
    pub steps_requested: u32,
    /// Steps completed.
    pub steps_done: u32,
    /// Total wall time, s.
    pub wall_time_s: f64,
    /// Total QP fallbacks (to the shifted candidate).
    pub qp_fallbacks: u64,
    /// Total QPs the fast backend could not solve and Clarabel solved instead.
    pub qp_backend_fallbacks: u64,
    /// Messages the agents and the plant dropped, per sending service (process runs).
    pub dropped_messages: std::collections::BTreeMap<String, u64>,
    /// Why the run ended early, if it did.
    pub error: Option<String>,
    /// Events.
    pub events: Vec<EventRecord>,
    /// Agent failures (process exits), in order.
    pub failures: Vec<FailureRecord>,
    /// Per step.
    pub per_step: Vec<StepRecord>,
}

impl Summary {
    /// An empty summary of a run of `steps` steps of scenario `name` in `mode`.
    pub fn new(name: &str, mode: &str, steps: u32) -> Self {
        Self {
            scenario: name.into(),
            mode: mode.into(),
            steps_requested: steps,
            steps_done: 0,
            wall_time_s: 0.0,
            qp_fallbacks: 0,
            qp_backend_fallbacks: 0,
            dropped_messages: Default::default(),
            error: None,
            events: Vec::new(),
            failures: Vec::new(),
            per_step: Vec::new(),
        }
    }
}
