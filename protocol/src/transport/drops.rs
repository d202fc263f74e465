//! The count of the messages a process dropped, per sending service.

use crate::ProcessName;
use std::collections::{BTreeMap, BTreeSet};

/// Messages a process dropped (malformed, without the secret, from a sender that may not
/// send them, of the wrong shape), per sender. Each sender is logged once, with the
/// reason of its first dropped message, so that a flood does not flood the log; the counts
/// go to `summary.json` (`per_step.dropped_messages`), keyed by the sender's name.
#[derive(Debug, Default)]
pub struct DropCounter {
    counts: BTreeMap<String, u64>,
    logged: BTreeSet<ProcessName>,
}

impl DropCounter {
    /// Count a message from `sender` dropped for `reason`.
    pub fn drop(&mut self, sender: ProcessName, reason: &str) {
        *self.counts.entry(sender.to_string()).or_default() += 1;
        if self.logged.insert(sender) {
            tracing::warn!(from = %sender, reason, "dropping messages from this sender (logged once per sender; counted in summary.json)");
        }
    }

    /// The counts since the last call, keyed by the senders' names (as
    /// [`StepStats::dropped`](crate::StepStats::dropped) carries them).
    pub fn take(&mut self) -> BTreeMap<String, u64> {
        std::mem::take(&mut self.counts)
    }
}
