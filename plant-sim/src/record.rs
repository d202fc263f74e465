//! Per-step records of the closed loop (`steps.jsonl`, and `summary.json`'s `per_step`).

use dyncoop_protocol::AgentId;
use serde::{Deserialize, Serialize};

/// JSON has no NaN or infinity: serde_json writes them as `null`. Reading `null` back as
/// NaN keeps such a step in the record (a failed solve's NaN cost must not make the
/// step disappear from the summary).
fn null_is_nan<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// Cost parts summed over the live agents, each evaluated at the agent's local solution.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq)]
pub struct CostParts {
    /// Σ_i J_tr,i: tracking of the artificial references.
    #[serde(deserialize_with = "null_is_nan")]
    pub tracking: f64,
    /// Σ_i W_i: the cooperation objective.
    #[serde(deserialize_with = "null_is_nan")]
    pub cooperation: f64,
    /// Σ_i V_Δ,i: the change penalty (0 when omitted).
    #[serde(deserialize_with = "null_is_nan")]
    pub change: f64,
}

/// One closed-loop step.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct StepRecord {
    /// Step index.
    pub step: u32,
    /// Wall time of the whole step (all agents' d-SQP/ADMM), s.
    #[serde(deserialize_with = "null_is_nan")]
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
    #[serde(deserialize_with = "null_is_nan")]
    pub max_input_violation: f64,
    /// Largest violation of a state bound by a plant state at this step, SI (0 if none).
    #[serde(deserialize_with = "null_is_nan")]
    pub max_state_violation: f64,
    /// Live agents.
    pub agents: Vec<AgentId>,
    /// Mean over agents of the share of their step spent waiting for neighbours' messages.
    #[serde(default, deserialize_with = "null_is_nan")]
    pub wait_share: f64,
    /// Local QPs the fast backend could not solve and Clarabel solved, summed over agents.
    #[serde(default)]
    pub qp_backend_fallbacks: u32,
    /// QP backend iterations (working-set changes plus multiplier updates, or
    /// interior-point iterations), summed.
    #[serde(default)]
    pub qp_iterations: u64,
    /// KKT factorizations of the QP backend, summed over agents (0 with Clarabel).
    #[serde(default)]
    pub kkt_factorizations: u64,
    /// Back-substitutions with the KKT factors, summed over agents (0 with Clarabel).
    #[serde(default)]
    pub kkt_solves: u64,
    /// Mean over agents of the time in QP setups and solves, s.
    #[serde(default, deserialize_with = "null_is_nan")]
    pub qp_time_s: f64,
    /// Mean over agents of the time in linearization and convexification, s.
    #[serde(default, deserialize_with = "null_is_nan")]
    pub linearize_time_s: f64,
    /// Mean over agents of the time spent waiting for neighbours' messages, s.
    #[serde(default, deserialize_with = "null_is_nan")]
    pub wait_time_s: f64,
    /// Each agent's task parameters at its solution (tasks that have them).
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub task_parameters: std::collections::BTreeMap<AgentId, Vec<f64>>,
    /// Messages the agents and the plant dropped during the step, per sending service.
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub dropped_messages: std::collections::BTreeMap<String, u64>,
}

/// What one agent contributed to a step: state and applied input (SI) and its solver figures.
pub struct AgentStep {
    /// State at the step.
    pub x: Vec<f64>,
    /// Input applied during the step.
    pub u: Vec<f64>,
    /// Solver figures.
    pub stats: dyncoop_protocol::StepStats,
}

/// Assemble the record of step `step` from the live agents' contributions (ascending id).
pub fn record_step(
    step: u32,
    wall_time_s: f64,
    agents: &std::collections::BTreeMap<AgentId, AgentStep>,
    c: &dyncoop_protocol::scenario::ConstraintSpec,
) -> StepRecord {
    let mut rec = StepRecord {
        step,
        wall_time_s,
        agents: agents.keys().copied().collect(),
        ..Default::default()
    };
    for (id, a) in agents {
        for (sender, n) in &a.stats.dropped {
            *rec.dropped_messages.entry(sender.clone()).or_default() += n;
        }
        if !a.stats.task_parameters.is_empty() {
            rec.task_parameters
                .insert(*id, a.stats.task_parameters.clone());
        }
        for k in 0..a.u.len() {
            rec.max_input_violation = rec
                .max_input_violation
                .max(c.input_min[k] - a.u[k])
                .max(a.u[k] - c.input_max[k]);
        }
        for k in 0..a.x.len() {
            rec.max_state_violation = rec
                .max_state_violation
                .max(c.state_min[k] - a.x[k])
                .max(a.x[k] - c.state_max[k]);
        }
        rec.cost.tracking += a.stats.cost[0];
        rec.cost.cooperation += a.stats.cost[1];
        rec.cost.change += a.stats.cost[2];
        rec.qp_solves += a.stats.qp_solves;
        rec.qp_fallbacks += a.stats.qp_fallbacks;
        rec.dropped_curvature += a.stats.dropped_curvature;
        let share = 1.0 / agents.len() as f64;
        rec.wait_share += a.stats.wait_time / a.stats.wall_time.max(1e-12) * share;
        rec.qp_backend_fallbacks += a.stats.qp_backend_fallbacks;
        rec.qp_iterations += a.stats.qp_iterations;
        rec.kkt_factorizations += a.stats.kkt_factorizations;
        rec.kkt_solves += a.stats.kkt_solves;
        rec.qp_time_s += a.stats.qp_time * share;
        rec.linearize_time_s += a.stats.linearize_time * share;
        rec.wait_time_s += a.stats.wait_time * share;
    }
    rec
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_finite_figures_survive_a_round_trip_works() {
        let rec = StepRecord {
            step: 3,
            wall_time_s: 0.5,
            cost: CostParts {
                tracking: f64::NAN,
                cooperation: f64::INFINITY,
                change: 1.0,
            },
            qp_fallbacks: 100,
            ..Default::default()
        };
        let line = serde_json::to_string(&rec).unwrap();
        assert!(line.contains("null"), "{line}");
        let back: StepRecord = serde_json::from_str(&line).unwrap();
        assert_eq!(back.step, 3);
        assert_eq!(back.qp_fallbacks, 100);
        assert!(back.cost.tracking.is_nan() && back.cost.cooperation.is_nan());
        assert_eq!(back.cost.change, 1.0);
    }
}
