//! The wire contract of dyncoop: what processes say to each other and how a run is described.
//!
//! - [`process`]: the names of a run's processes.
//! - [`scenario`]: the scenario file schema (`deny_unknown_fields`) and its validation pass.
//! - [`messages`]: the messages exchanged between launcher, plant and agents, grouped by
//!   direction, with their header and encoding.
//!
//! No solver code lives here, so every process can depend on it cheaply.
#![deny(missing_docs)]

pub mod ipc;
pub mod logging;
pub mod messages;
pub mod process;
pub mod scenario;
pub mod zenoh_link;

pub use messages::*;
pub use process::ProcessName;
pub use scenario::{Scenario, ScenarioError};

/// Identifier of an agent (vehicle), starting from 1 as in the paper.
pub type AgentId = u32;

/// Endpoint (process) name of agent `id`.
pub fn agent_name(id: AgentId) -> String {
    ProcessName::Agent(id).to_string()
}
