//! How the processes of a run reach each other: one [`Endpoint`] per process, in the
//! run's [`RunNamespace`], over iceoryx2's shared memory or over Zenoh.
//!
//! The two links (`shm`, `zenoh_link`) know nothing of each other: what they share — the
//! namespace and its history length (`namespace`), the process names, the errors
//! ([`error`]) — lives in modules both use, and only the [`Endpoint`] chooses between
//! them. Around them: the run's secret (`secret`), the recorder hook (`record`), the
//! clean-up of dead runs' shared memory (`cleanup`), the count of dropped messages
//! (`drops`) and the watch on the launcher (`parent`).

mod cleanup;
mod drops;
pub mod error;
mod namespace;
mod parent;
mod record;
mod secret;
mod shm;
mod zenoh_link;

pub use cleanup::STALE_AFTER;
pub use drops::DropCounter;
pub use error::{
    CleanError, ConfigError, ConnectError, InvalidServiceName, OpenError, SecretError, SendError,
    ZenohConfigError,
};
pub use namespace::{
    buffer_for, RunNamespace, ZenohSpec, HISTORY, MAX_AGENTS, RECORD_ENV, ZENOH_ENV,
};
pub use parent::ParentWatch;
pub use record::Direction;
pub use secret::{new_secret, parse_secret, secret_from_env, secret_hex, Secret, SECRET_ENV};
pub use zenoh_link::configure_runtime as configure_zenoh_runtime;

use crate::{decode, encode, DecodeError, Message, ProcessName};
use record::Recorder;
use shm::ShmLink;
use std::time::{Duration, Instant};
use zenoh_link::ZenohLink;

/// One process's endpoint: the run's secret on every message, the recording, and a link
/// that carries the bytes — iceoryx2's shared memory, or Zenoh when the run's namespace
/// says so.
pub struct Endpoint {
    name: ProcessName,
    link: Link,
    /// Prefixed to every message sent, required of every message received.
    secret: Secret,
    /// Records the traffic, if the run does.
    recorder: Option<Recorder>,
    /// Bytes sent and received, for the traffic log.
    pub bytes_sent: u64,
}

// One per process: the variants' sizes do not matter.
#[allow(clippy::large_enum_variant)]
enum Link {
    Shm(ShmLink),
    Zenoh(ZenohLink),
}

impl Endpoint {
    /// Create the endpoint of process `name` in `ns`.
    pub fn new(ns: &RunNamespace, name: ProcessName) -> Result<Self, OpenError> {
        let link = match &ns.zenoh {
            Some(z) => Link::Zenoh(ZenohLink::new(ns.run_key(), z, name)?),
            None => Link::Shm(ShmLink::new(ns, name)?),
        };
        Ok(Self {
            name,
            link,
            secret: ns.secret,
            recorder: match &ns.record_dir {
                Some(d) => Some(Recorder::create(d, name)?),
                None => None,
            },
            bytes_sent: 0,
        })
    }

    /// This endpoint's process.
    pub fn name(&self) -> ProcessName {
        self.name
    }

    /// Subscribe to `peer`'s messages and be able to wake it.
    pub fn connect(&mut self, peer: ProcessName) -> Result<(), ConnectError> {
        match &mut self.link {
            Link::Shm(l) => l.connect(peer),
            Link::Zenoh(l) => l.connect(peer),
        }
    }

    /// Publish `msg` once and wake the endpoints in `wake`. Returns the encoded size.
    pub fn send(&mut self, msg: &Message, wake: &[ProcessName]) -> Result<usize, SendError> {
        let mut bytes = self.secret.to_vec();
        bytes.extend_from_slice(&encode(msg));
        let len = bytes.len();
        match &mut self.link {
            Link::Shm(l) => l.send(&bytes, wake)?,
            Link::Zenoh(l) => l.send(bytes)?,
        }
        if let Some(r) = self.recorder.as_mut() {
            r.record(Direction::Send, wake, msg);
        }
        self.bytes_sent += len as u64;
        Ok(len)
    }

    /// Stop hearing `peer` (a neighbour no longer).
    pub fn disconnect(&mut self, peer: ProcessName) {
        match &mut self.link {
            Link::Shm(l) => l.disconnect(peer),
            Link::Zenoh(l) => l.disconnect(peer),
        }
    }

    /// Whether `peer` is heard.
    pub fn is_connected(&self, peer: ProcessName) -> bool {
        match &self.link {
            Link::Shm(l) => l.is_connected(peer),
            Link::Zenoh(l) => l.is_connected(peer),
        }
    }

    /// Wake `peer` without a message (so that it hands a new subscriber its history).
    /// Over Zenoh nothing needs waking: every message wakes its receivers through their
    /// subscriptions, and a new subscriber fetches the history itself.
    pub fn wake(&self, peer: ProcessName) {
        match &self.link {
            Link::Shm(l) => l.wake(peer),
            Link::Zenoh(_) => {}
        }
    }

    /// Everything received so far, without waiting: `(peer, bytes, message or decode error)`.
    pub fn drain(&mut self) -> Vec<(ProcessName, usize, Result<Message, DecodeError>)> {
        let mut out = Vec::new();
        let secret = self.secret;
        let recorder = &mut self.recorder;
        let mut take = |peer: ProcessName, p: &[u8]| {
            let m = match p.split_at_checked(secret.len()) {
                Some((s, body)) if s == secret => decode(body),
                _ => Err(DecodeError::Unauthenticated),
            };
            if let (Some(r), Ok(m)) = (recorder.as_mut(), &m) {
                r.record(Direction::Recv, &[peer], m);
            }
            out.push((peer, p.len(), m));
        };
        match &mut self.link {
            Link::Shm(l) => l.drain(&mut take),
            Link::Zenoh(l) => l.drain(&mut take),
        }
        out
    }

    /// Endpoints of the run that went away since the last call, as far as the link can
    /// tell: Zenoh's liveliness tokens vanish with their process, also on another host.
    /// (Shared memory reports none: its processes are the launcher's children, which it
    /// reaps.)
    pub fn departed(&mut self) -> Vec<ProcessName> {
        match &mut self.link {
            Link::Shm(_) => Vec::new(),
            Link::Zenoh(l) => l.departed(),
        }
    }

    /// Block until woken or `timeout` passes (no busy waiting). Returns whether woken.
    pub fn wait(&self, timeout: Duration) -> bool {
        match &self.link {
            Link::Shm(l) => l.wait(timeout),
            Link::Zenoh(l) => l.wait(timeout),
        }
    }

    /// Wait until `until`, woken early by a notification. Returns false if the time is up.
    pub fn wait_until(&self, until: Instant) -> bool {
        let left = until.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return false;
        }
        self.wait(left);
        Instant::now() < until
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use iceoryx2::prelude::*;

    /// After the first endpoint of a process, iceoryx2's global configuration is a
    /// dyncoop namespace's (so its internal fall-backs never look for a config file).
    #[test]
    fn an_endpoint_installs_its_namespace_config_as_the_global_one_works() {
        let ns = RunNamespace::for_run(0x00c0_f1f0 ^ u64::from(std::process::id()), 5);
        let ep = Endpoint::new(&ns, ProcessName::Remote).unwrap();
        let global = Config::global_config();
        let prefix = String::from_utf8_lossy(global.global.prefix.as_bytes()).to_string();
        assert!(prefix.starts_with("dc"), "global prefix {prefix:?}");
        assert_eq!(
            global.defaults.publish_subscribe.max_subscribers,
            ns.max_subscribers()
        );
        drop(ep);
        ns.remove_all();
    }
}
