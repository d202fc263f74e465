//! Plant → agents: the measured states at the start of a step.

use crate::AgentId;
use serde::{Deserialize, Serialize};

/// Plant → agents: the true states at the start of a step (SI), of every live agent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Measurement {
    /// `(agent, state)` in ascending agent order.
    pub states: Vec<(AgentId, Vec<f64>)>,
}
