//! The header every message carries, and the protocol version it names.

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
