//! How agents exchange ADMM and plan messages. The solver is written against
//! [`Transport`]; [`InProcess`] connects agents that run as threads of one process.

use dyncoop_protocol::{AgentId, Key, Message};
use std::collections::HashMap;
use std::sync::mpsc::{channel, Receiver, RecvTimeoutError, Sender};
use std::time::{Duration, Instant};

/// A failed exchange. A peer that is gone or late is an error the caller must handle; a
/// transport never blocks past its deadline.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum TransportError {
    /// The awaited message did not arrive within the deadline.
    #[error("no {kind:?} from agent {from} (step {step}, outer {outer}, inner {inner}) within {deadline:?}")]
    Timeout {
        /// Expected sender.
        from: AgentId,
        /// Expected kind.
        kind: dyncoop_protocol::Kind,
        /// Step.
        step: u32,
        /// Outer iteration.
        outer: u16,
        /// Inner iteration.
        inner: u16,
        /// The deadline that passed.
        deadline: Duration,
    },
    /// The peer's end of the connection is closed (its process or thread ended).
    #[error("agent {0} is gone")]
    PeerGone(AgentId),
    /// A control message (new topology, shutdown) arrived: the step must be abandoned.
    #[error("interrupted by a control message")]
    Interrupted,
    /// The transport itself failed.
    #[error("transport failure: {0}")]
    Failed(String),
}

impl TransportError {
    /// The wait for `key` passed `deadline`.
    pub fn timeout(key: &Key, deadline: Duration) -> Self {
        TransportError::Timeout {
            from: key.sender,
            kind: key.kind,
            step: key.step,
            outer: key.outer,
            inner: key.inner,
            deadline,
        }
    }
}

/// Point-to-point messages between graph neighbours.
pub trait Transport {
    /// Send `msg` to agent `to`.
    fn send(&mut self, to: AgentId, msg: &Message) -> Result<(), TransportError>;
    /// Wait for the message matching `key`, buffering others that arrive meanwhile.
    fn recv(&mut self, key: Key) -> Result<Message, TransportError>;
}

/// In-process transport: one channel per receiving agent.
pub struct InProcess {
    rx: Receiver<Message>,
    peers: HashMap<AgentId, Sender<Message>>,
    pending: HashMap<Key, Message>,
    deadline: Duration,
}

impl InProcess {
    /// Connect all `ids` with each other; returns one transport per id, in order.
    pub fn network(ids: &[AgentId], deadline: Duration) -> Vec<InProcess> {
        let (txs, rxs): (Vec<_>, Vec<_>) = ids.iter().map(|_| channel()).unzip();
        let peers: HashMap<AgentId, Sender<Message>> = ids.iter().copied().zip(txs).collect();
        rxs.into_iter()
            .map(|rx| InProcess {
                rx,
                peers: peers.clone(),
                pending: HashMap::new(),
                deadline,
            })
            .collect()
    }
}

impl Transport for InProcess {
    fn send(&mut self, to: AgentId, msg: &Message) -> Result<(), TransportError> {
        let tx = self.peers.get(&to).ok_or(TransportError::PeerGone(to))?;
        tx.send(msg.clone())
            .map_err(|_| TransportError::PeerGone(to))
    }

    fn recv(&mut self, key: Key) -> Result<Message, TransportError> {
        if let Some(m) = self.pending.remove(&key) {
            return Ok(m);
        }
        let until = Instant::now() + self.deadline;
        loop {
            let left = until.saturating_duration_since(Instant::now());
            match self.rx.recv_timeout(left) {
                Ok(m) if m.key() == key => return Ok(m),
                Ok(m) => {
                    self.pending.insert(m.key(), m);
                }
                Err(RecvTimeoutError::Timeout) => {
                    return Err(TransportError::timeout(&key, self.deadline))
                }
                Err(RecvTimeoutError::Disconnected) => {
                    return Err(TransportError::PeerGone(key.sender))
                }
            }
        }
    }
}
