//! Messages between the processes of a run, grouped by direction (as dora-rs's message
//! crate does), with the [`Header`] every one carries and their encoding ([`encode`],
//! [`decode`]).
//!
//! Field order is part of the protocol (the encoding is positional, and a [`Payload`] is
//! encoded by its variant's index), so new fields and variants go at the end and bump
//! [`PROTOCOL_VERSION`]. Where a type lives in this module tree is not: every one is
//! re-exported here and at the crate root.

pub mod agent_to_agent;
pub mod agent_to_plant;
mod codec;
mod header;
pub mod launcher_to_all;
pub mod plant_to_agent;

pub use agent_to_agent::{Consensus, Plan, Proposal};
pub use agent_to_plant::{Actuation, StepStats};
pub use codec::{decode, encode, DecodeError, MAX_MESSAGE_BYTES};
pub use header::{now_us, Header, PROTOCOL_VERSION};
pub use launcher_to_all::{Control, TopologyCause};
pub use plant_to_agent::Measurement;

use crate::AgentId;
use serde::{Deserialize, Serialize};

/// Payload of a message on the agents' data plane.
///
/// The variants without a type of their own go to the launcher: its children's start-up
/// and liveness ([`Ready`](Payload::Ready), [`Alive`](Payload::Alive)), the plant's end
/// ([`Finished`](Payload::Finished)) and `launcher remove`'s request
/// ([`RemoveRequest`](Payload::RemoveRequest)).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Payload {
    /// See [`Proposal`].
    Proposal(Proposal),
    /// See [`Consensus`].
    Consensus(Consensus),
    /// See [`Plan`].
    Plan(Plan),
    /// See [`Measurement`].
    Measurement(Measurement),
    /// See [`Actuation`].
    Actuation(Actuation),
    /// See [`Control`].
    Control(Control),
    /// A process is connected and ready (to the launcher).
    Ready,
    /// The plant finished the run (to the launcher); the steps are in its records.
    Finished {
        /// Why it ended early, if it did.
        error: Option<String>,
    },
    /// A request to remove agents from a live run (`launcher remove`, to the launcher).
    RemoveRequest {
        /// The agents.
        agents: Vec<AgentId>,
    },
    /// An agent is alive while it has nothing else to send (to the launcher, which kills
    /// an agent that stays silent for half the deadline).
    Alive,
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
    /// [`Payload::Measurement`].
    Measurement,
    /// [`Payload::Actuation`].
    Actuation,
    /// [`Payload::Control`].
    Control,
    /// [`Payload::Ready`], [`Payload::Finished`], [`Payload::RemoveRequest`],
    /// [`Payload::Alive`].
    Lifecycle,
}

impl Kind {
    /// Every kind, in declaration order (the order of the live view's channel ids).
    pub const ALL: [Kind; 7] = [
        Kind::Proposal,
        Kind::Consensus,
        Kind::Plan,
        Kind::Measurement,
        Kind::Actuation,
        Kind::Control,
        Kind::Lifecycle,
    ];

    /// The kind's name in the traffic records, `traffic.mcap` (channel `/<name>`) and the
    /// live view: `proposal`, `consensus`, `plan`, `measurement`, `actuation`, `control`,
    /// `lifecycle`. Recordings depend on these spellings.
    pub fn name(self) -> &'static str {
        match self {
            Kind::Proposal => "proposal",
            Kind::Consensus => "consensus",
            Kind::Plan => "plan",
            Kind::Measurement => "measurement",
            Kind::Actuation => "actuation",
            Kind::Control => "control",
            Kind::Lifecycle => "lifecycle",
        }
    }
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
            Payload::Measurement(_) => Kind::Measurement,
            Payload::Actuation(_) => Kind::Actuation,
            Payload::Control(_) => Kind::Control,
            Payload::Ready
            | Payload::Finished { .. }
            | Payload::RemoveRequest { .. }
            | Payload::Alive => Kind::Lifecycle,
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
    /// A control-plane message (outside the ADMM iterations, so outer = inner = 0),
    /// stamped with the current time.
    pub fn control(run: u64, sender: AgentId, epoch: u32, step: u32, payload: Payload) -> Self {
        Message {
            header: Header {
                version: PROTOCOL_VERSION,
                run,
                sender,
                epoch,
                step,
                outer: 0,
                inner: 0,
                sent_at_us: now_us(),
            },
            payload,
        }
    }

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

#[cfg(test)]
mod tests {
    use super::*;

    /// The names of the recordings' and the live view's channels (`/proposal`, …), in
    /// the live view's channel order: recordings made before depend on them.
    #[test]
    fn kind_names_are_the_recorded_channel_names_works() {
        let names: Vec<&str> = Kind::ALL.iter().map(|k| k.name()).collect();
        assert_eq!(
            names,
            [
                "proposal",
                "consensus",
                "plan",
                "measurement",
                "actuation",
                "control",
                "lifecycle"
            ]
        );
    }
}
