//! The wire contract of dyncoop: what processes say to each other, how they reach each
//! other, and how a run is described.
//!
//! - [`messages`]: the messages exchanged between launcher, plant and agents, grouped by
//!   direction, with their header and encoding.
//! - [`transport`]: one endpoint per process over iceoryx2's shared memory or Zenoh, in
//!   a per-run namespace with the run's secret.
//! - [`process`]: the names of a run's processes.
//! - [`scenario`]: the scenario file schema (`deny_unknown_fields`) and its validation pass.
//! - [`logging`]: the processes' JSON-lines logs.
//!
//! No solver code lives here, so every process can depend on it cheaply.
#![deny(missing_docs)]

pub mod logging;
pub mod messages;
pub mod process;
pub mod scenario;
pub mod transport;

pub use messages::*;
pub use process::ProcessName;
pub use scenario::{Scenario, ScenarioError};

/// Identifier of an agent (vehicle), starting from 1 as in the paper.
pub type AgentId = u32;
