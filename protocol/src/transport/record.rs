//! The recorder hook of an endpoint: its traffic as JSON lines (`launcher run --record`).

use super::error::OpenError;
use crate::{Message, ProcessName};

/// One process's record of its traffic: a JSON line per message sent or received, with
/// the time (ns since the Unix epoch), the direction, this process, its peers and the
/// decoded message. Written through at once, so a killed process loses nothing it handled.
pub(super) struct Recorder {
    out: std::fs::File,
    name: ProcessName,
}

/// Which way a recorded message went, from the recording process.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    /// It sent the message.
    Send,
    /// It received the message.
    Recv,
}

impl Direction {
    /// As the records spell it: `send`, `recv`.
    pub fn as_str(self) -> &'static str {
        match self {
            Direction::Send => "send",
            Direction::Recv => "recv",
        }
    }
}

impl Recorder {
    /// Record into `<dir>/<name>.jsonl`.
    pub(super) fn create(dir: &std::path::Path, name: ProcessName) -> Result<Self, OpenError> {
        let path = dir.join(format!("{name}.jsonl"));
        let out =
            std::fs::File::create(&path).map_err(|cause| OpenError::Record { path, cause })?;
        Ok(Self { out, name })
    }

    pub(super) fn record(&mut self, direction: Direction, peers: &[ProcessName], m: &Message) {
        use std::io::Write;
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        let line = serde_json::json!({
            "t": t,
            "direction": direction.as_str(),
            "process": self.name,
            "peers": peers,
            "kind": m.payload.kind().name(),
            "message": m,
        });
        let mut text = line.to_string();
        text.push('\n');
        if let Err(e) = self.out.write_all(text.as_bytes()) {
            tracing::warn!(error = %e, "could not record a message");
        }
    }
}
