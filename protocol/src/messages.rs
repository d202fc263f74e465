//! Messages between the processes of a run. Field order is part of the protocol (the
//! encoding is positional), so new fields go at the end and bump [`PROTOCOL_VERSION`].

use crate::AgentId;
use serde::{Deserialize, Serialize};

/// Version of the message layout; a peer with another version is rejected on decode.
pub const PROTOCOL_VERSION: u16 = 1;

/// Carried by every message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Header {
    /// [`PROTOCOL_VERSION`] of the sender.
    pub version: u16,
    /// Run identifier (hash of the run folder name), so stray peers of another run are caught.
    pub run: u64,
    /// Sending agent, or 0 for the launcher and plant.
    pub sender: AgentId,
    /// Topology epoch the sender believes in.
    pub epoch: u32,
    /// MPC time step.
    pub step: u32,
    /// Outer (SQP) iteration.
    pub outer: u16,
    /// Inner (ADMM) iteration.
    pub inner: u16,
}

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
}

/// Payload of a message on the agents' data plane.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Payload {
    /// See [`Proposal`].
    Proposal(Proposal),
    /// See [`Consensus`].
    Consensus(Consensus),
    /// See [`Plan`].
    Plan(Plan),
}

/// The kind of a payload, as a key for matching messages to the wait that expects them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Kind {
    /// [`Payload::Proposal`].
    Proposal,
    /// [`Payload::Consensus`].
    Consensus,
    /// [`Payload::Plan`].
    Plan,
}

/// A message: header and payload.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Message {
    /// Who, when, in which iteration.
    pub header: Header,
    /// What.
    pub payload: Payload,
}

impl Payload {
    /// The payload's kind.
    pub fn kind(&self) -> Kind {
        match self {
            Payload::Proposal(_) => Kind::Proposal,
            Payload::Consensus(_) => Kind::Consensus,
            Payload::Plan(_) => Kind::Plan,
        }
    }
}

/// What a receiver waits for: a kind of message from one sender at one iteration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Key {
    /// Expected sender.
    pub sender: AgentId,
    /// Expected kind.
    pub kind: Kind,
    /// Topology epoch.
    pub epoch: u32,
    /// Step.
    pub step: u32,
    /// Outer iteration.
    pub outer: u16,
    /// Inner iteration.
    pub inner: u16,
}

impl Message {
    /// The key this message answers.
    pub fn key(&self) -> Key {
        let h = &self.header;
        Key {
            sender: h.sender,
            kind: self.payload.kind(),
            epoch: h.epoch,
            step: h.step,
            outer: h.outer,
            inner: h.inner,
        }
    }
}
