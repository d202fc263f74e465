//! Messages between the processes of a run. Field order is part of the protocol (the
//! encoding is positional), so new fields go at the end and bump [`PROTOCOL_VERSION`].

use crate::AgentId;
use serde::{Deserialize, Serialize};

/// Version of the message layout; a peer with another version is rejected on decode.
pub const PROTOCOL_VERSION: u16 = 5;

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
    /// When it was sent, µs since the Unix epoch (for latency in the traffic log).
    pub sent_at_us: u64,
}

/// Microseconds since the Unix epoch, for [`Header::sent_at_us`].
pub fn now_us() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_micros() as u64)
        .unwrap_or(0)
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
    /// The task's own decision variables (the quadrotors' circle radius and centre).
    pub parameters: Vec<f64>,
}

/// Plant → agents: the true states at the start of a step (SI), of every live agent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Measurement {
    /// `(agent, state)` in ascending agent order.
    pub states: Vec<(AgentId, Vec<f64>)>,
}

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
/// neighbours as a [`Plan`]; the plant needs only the input.)
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Actuation {
    /// Input `u_i(0)`, SI.
    pub input: Vec<f64>,
    /// Solver figures of the step.
    pub stats: StepStats,
}

/// Why a topology was announced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum TopologyCause {
    /// The initial topology (epoch 0): everyone is connected, start.
    Start,
    /// A scripted event of the scenario.
    Scripted,
    /// `launcher remove` on a live run.
    Command,
    /// An agent died or hung.
    Failure,
}

impl std::fmt::Display for TopologyCause {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            TopologyCause::Start => "start",
            TopologyCause::Scripted => "scripted",
            TopologyCause::Command => "command",
            TopologyCause::Failure => "failure",
        })
    }
}

/// Launcher → everyone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Control {
    /// A new topology, in effect from `from_step` on (re-solving that step if it was under
    /// way). `neighbours` lists every live agent with its neighbours; an agent not listed
    /// has been removed and stops.
    Topology {
        /// New epoch.
        epoch: u32,
        /// First step of the new epoch.
        from_step: u32,
        /// Live agents and their neighbours, ascending.
        neighbours: Vec<(AgentId, Vec<AgentId>)>,
        /// Why the topology changed.
        cause: TopologyCause,
    },
    /// Every agent switches to phase `phase` of its task from `from_step` on (a scripted
    /// `switch_task` event). It opens a new epoch like a topology change (the problems'
    /// variables change, so messages of the old epoch are void), with the same agents.
    SwitchTask {
        /// New epoch.
        epoch: u32,
        /// First step of the new phase.
        from_step: u32,
        /// Phase index (0 is the task's first).
        phase: u32,
    },
    /// Stop after the current step.
    Shutdown,
}

impl Control {
    /// The epoch this control opens and the first step it is in force (a topology or a
    /// task switch); `None` for a shutdown.
    pub fn opens(&self) -> Option<(u32, u32)> {
        match self {
            Control::Topology {
                epoch, from_step, ..
            }
            | Control::SwitchTask {
                epoch, from_step, ..
            } => Some((*epoch, *from_step)),
            Control::Shutdown => None,
        }
    }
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

/// Largest encoded message accepted, bytes. The biggest real message (a plan of the full
/// satellite problem) is ~5 KiB; anything near this limit is a corrupt or hostile peer.
pub const MAX_MESSAGE_BYTES: usize = 16 << 20;
const MAGIC: [u8; 2] = *b"DC";

/// Why bytes are not a message.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    /// Longer than [`MAX_MESSAGE_BYTES`].
    #[error("message of {0} bytes exceeds the limit of {MAX_MESSAGE_BYTES}")]
    TooLarge(usize),
    /// Does not start with the protocol magic.
    #[error("not a dyncoop message (bad magic)")]
    BadMagic,
    /// Sent by a peer speaking another protocol version.
    #[error("protocol version {got}, this build speaks {PROTOCOL_VERSION}")]
    Version {
        /// The peer's version.
        got: u16,
    },
    /// The body does not decode.
    #[error("malformed message: {0}")]
    Malformed(String),
    /// Bytes left after the message.
    #[error("{0} trailing bytes after the message")]
    Trailing(usize),
    /// Without the run's secret (sent by a process the launcher did not start).
    #[error("without the run's secret")]
    Unauthenticated,
}

fn config() -> impl bincode::config::Config {
    bincode::config::standard().with_limit::<MAX_MESSAGE_BYTES>()
}

/// Encode a message: magic, version (little endian), then the bincode body.
pub fn encode(msg: &Message) -> Vec<u8> {
    let mut out = Vec::with_capacity(64);
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&PROTOCOL_VERSION.to_le_bytes());
    out.extend(bincode::serde::encode_to_vec(msg, config()).expect("messages always encode"));
    out
}

/// Decode bytes produced by [`encode`], rejecting oversize input, another version and
/// trailing bytes.
pub fn decode(bytes: &[u8]) -> Result<Message, DecodeError> {
    if bytes.len() > MAX_MESSAGE_BYTES {
        return Err(DecodeError::TooLarge(bytes.len()));
    }
    if bytes.len() < 4 || bytes[..2] != MAGIC {
        return Err(DecodeError::BadMagic);
    }
    let got = u16::from_le_bytes([bytes[2], bytes[3]]);
    if got != PROTOCOL_VERSION {
        return Err(DecodeError::Version { got });
    }
    let (msg, used): (Message, usize) = bincode::serde::decode_from_slice(&bytes[4..], config())
        .map_err(|e| DecodeError::Malformed(e.to_string()))?;
    if used != bytes.len() - 4 {
        return Err(DecodeError::Trailing(bytes.len() - 4 - used));
    }
    if msg.header.version != PROTOCOL_VERSION {
        return Err(DecodeError::Version {
            got: msg.header.version,
        });
    }
    Ok(msg)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Message {
        Message {
            header: Header {
                version: PROTOCOL_VERSION,
                run: 7,
                sender: 3,
                epoch: 1,
                step: 12,
                outer: 2,
                inner: 39,
                sent_at_us: 5,
            },
            payload: Payload::Proposal(Proposal {
                to: 2,
                values: vec![0.1, -2.5e-7, f64::MAX],
            }),
        }
    }

    #[test]
    fn encode_decode_roundtrip_works() {
        let m = sample();
        assert_eq!(decode(&encode(&m)).unwrap(), m);
    }

    #[test]
    fn decode_rejects_trailing_version_and_garbage_works() {
        let mut b = encode(&sample());
        b.push(0);
        assert_eq!(decode(&b), Err(DecodeError::Trailing(1)));
        let mut b = encode(&sample());
        b[2] = 99;
        assert!(matches!(decode(&b), Err(DecodeError::Version { got: 99 })));
        assert_eq!(decode(b"xx"), Err(DecodeError::BadMagic));
        let b = encode(&sample());
        assert!(matches!(
            decode(&b[..b.len() - 3]),
            Err(DecodeError::Malformed(_))
        ));
        assert!(matches!(
            decode(&vec![0u8; MAX_MESSAGE_BYTES + 1]),
            Err(DecodeError::TooLarge(_))
        ));
    }
}
