//! Agent → agent: the data plane of the ADMM iterations and the plans of a step.

use crate::AgentId;
use serde::{Deserialize, Serialize};

/// A holder's current values of the receiver's shared variables (ADMM, step 1 of consensus).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Proposal {
    /// The owner of the variables, who forms the average.
    pub to: AgentId,
    /// The values, in the owner's shared-variable order.
    pub values: Vec<f64>,
}

/// The owner's averages of its shared variables (ADMM, step 2 of consensus).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Consensus {
    /// The averaged values, in the owner's shared-variable order.
    pub values: Vec<f64>,
}

/// An agent's plan at the start of a step: its candidate cooperation output (which the
/// neighbours copy) and predicted state trajectory, in SI-free internal units of the solver.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    /// Cooperation output `y_T(0..T)`, flattened `T × p`.
    pub cooperation_output: Vec<f64>,
    /// Predicted states `x(1..N)`, flattened `N × n_x`.
    pub predicted_states: Vec<f64>,
    /// The task's own decision variables (the quadrotors' circle radius and centre).
    pub parameters: Vec<f64>,
}
