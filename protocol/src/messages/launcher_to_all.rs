//! Launcher → everyone: topologies, task switches and the shutdown.

use crate::AgentId;
use serde::{Deserialize, Serialize};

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
