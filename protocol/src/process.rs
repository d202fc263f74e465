//! The names of a run's processes, spelled as their endpoints, services, logs and records
//! spell them.

use crate::AgentId;
use std::cmp::Ordering;
use std::fmt::{self, Write};

/// A process of a run, by the name its endpoint has: `launcher`, `plant`, `agent-<i>` or
/// `remote` (`launcher remove`). The name is part of the protocol: it names the iceoryx2
/// services and Zenoh keys (`data/<name>`, `event/<name>`), the traffic records and
/// the keys of `dropped_messages` and `pids.json`.
///
/// Ordered as the names sort as text (`agent-10` before `agent-2`), so that maps keyed
/// by it go through the processes in the order they did when keyed by the names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ProcessName {
    /// The launcher, which supervises the run.
    Launcher,
    /// The plant, which simulates the vehicles.
    Plant,
    /// Agent `i`.
    Agent(AgentId),
    /// `launcher remove`, reaching a live launcher.
    Remote,
}

impl fmt::Display for ProcessName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ProcessName::Launcher => f.write_str("launcher"),
            ProcessName::Plant => f.write_str("plant"),
            ProcessName::Agent(id) => write!(f, "agent-{id}"),
            ProcessName::Remote => f.write_str("remote"),
        }
    }
}

/// A name that is not a process's of a run.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0} is not a process of a run (launcher, plant, agent-<id> or remote)")]
pub struct ParseProcessNameError(pub String);

impl std::str::FromStr for ProcessName {
    type Err = ParseProcessNameError;

    /// The inverse of `Display`: only the exact spellings, so that a parsed name prints
    /// as it was given (no `agent-07` or `agent-+7`).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let agent = |id: &str| {
            let canonical =
                id.bytes().all(|b| b.is_ascii_digit()) && (id == "0" || !id.starts_with('0'));
            if canonical {
                id.parse().ok()
            } else {
                None
            }
        };
        match s {
            "launcher" => Ok(ProcessName::Launcher),
            "plant" => Ok(ProcessName::Plant),
            "remote" => Ok(ProcessName::Remote),
            _ => s
                .strip_prefix("agent-")
                .and_then(agent)
                .map(ProcessName::Agent)
                .ok_or_else(|| ParseProcessNameError(s.to_string())),
        }
    }
}

impl ProcessName {
    /// The agent this names, if it names one.
    pub fn agent(self) -> Option<AgentId> {
        match self {
            ProcessName::Agent(id) => Some(id),
            _ => None,
        }
    }
}

/// A name spelled out on the stack, for comparing names without allocating.
struct Spelled {
    buf: [u8; 24],
    len: usize,
}

impl Spelled {
    fn of(name: ProcessName) -> Self {
        let mut s = Spelled {
            buf: [0; 24],
            len: 0,
        };
        // The longest name, `agent-4294967295`, has 16 bytes.
        write!(s, "{name}").expect("a process name fits");
        s
    }

    fn bytes(&self) -> &[u8] {
        &self.buf[..self.len]
    }
}

impl Write for Spelled {
    fn write_str(&mut self, s: &str) -> fmt::Result {
        let end = self.len + s.len();
        self.buf
            .get_mut(self.len..end)
            .ok_or(fmt::Error)?
            .copy_from_slice(s.as_bytes());
        self.len = end;
        Ok(())
    }
}

impl Ord for ProcessName {
    fn cmp(&self, other: &Self) -> Ordering {
        Spelled::of(*self).bytes().cmp(Spelled::of(*other).bytes())
    }
}

impl PartialOrd for ProcessName {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

/// As its name (a string), e.g. the keys of `pids.json`.
impl serde::Serialize for ProcessName {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for ProcessName {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = <std::borrow::Cow<'de, str>>::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_print_and_parse_as_before_works() {
        let all = [
            (ProcessName::Launcher, "launcher"),
            (ProcessName::Plant, "plant"),
            (ProcessName::Agent(3), "agent-3"),
            (ProcessName::Agent(u32::MAX), "agent-4294967295"),
            (ProcessName::Remote, "remote"),
        ];
        for (name, text) in all {
            assert_eq!(name.to_string(), text);
            assert_eq!(text.parse::<ProcessName>(), Ok(name));
        }
        for bad in [
            "agent-",
            "agent-07",
            "agent-+7",
            "agent-x",
            "Plant",
            "config-check",
        ] {
            assert!(bad.parse::<ProcessName>().is_err(), "{bad}");
        }
    }

    #[test]
    fn names_sort_as_their_text_works() {
        let mut names = [
            ProcessName::Remote,
            ProcessName::Agent(2),
            ProcessName::Plant,
            ProcessName::Agent(10),
            ProcessName::Launcher,
            ProcessName::Agent(1),
        ];
        names.sort();
        let text: Vec<String> = names.iter().map(ToString::to_string).collect();
        let mut sorted = text.clone();
        sorted.sort();
        assert_eq!(text, sorted);
        assert_eq!(
            serde_json::to_string(&ProcessName::Agent(4)).unwrap(),
            "\"agent-4\""
        );
    }
}
