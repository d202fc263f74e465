//! The agent process: the core solver over iceoryx2, driven by the plant's measurements and
//! the launcher's control messages.

use crate::kinds::{with_kind, Model, Setup, WithKind};
use crate::solver::{AgentSolver, SolverState};
use crate::transport::{Transport, TransportError};
use dyncoop_protocol::transport::{
    ConnectError, DropCounter, Endpoint, OpenError, ParentWatch, RunNamespace, SecretError,
    SendError,
};
use dyncoop_protocol::{
    now_us, Actuation, AgentId, Control, Header, Key, Kind, Measurement, Message, Payload,
    ProcessName, Scenario,
};
use nalgebra::SVector;
use std::collections::{HashMap, VecDeque};
use std::time::{Duration, Instant};

/// [`Transport`] over an [`Endpoint`] (iceoryx2 or Zenoh). Control and measurement messages that arrive
/// while the solver waits are queued for the process loop; a control message interrupts the
/// wait so a step under an old topology is abandoned promptly.
pub struct IpcTransport {
    ep: Endpoint,
    me: AgentId,
    run: u64,
    deadline: Duration,
    pending: HashMap<Key, Message>,
    /// Control messages not yet handled.
    pub controls: VecDeque<Control>,
    /// Measurements not yet handled: `(header, measurement)`.
    pub measurements: VecDeque<(Header, Measurement)>,
    last_broadcast: Option<Key>,
    /// The step being solved; a topology change for a later step does not interrupt it.
    pub in_progress: Option<u32>,
    /// Current epoch and neighbours, to keep only the messages meant for this agent.
    pub epoch: u32,
    /// Neighbours in [`epoch`](Self::epoch).
    pub neighbours: std::collections::BTreeSet<AgentId>,
    /// When this agent last published anything: the launcher hears every message on the
    /// agent's service and takes half a deadline of silence for a hang.
    last_sent: Instant,
    /// Messages dropped, per sender (reported with the next actuation).
    pub dropped: DropCounter,
    /// Until when waits are short: a neighbour just subscribed to hands over what it sent
    /// before (its history) when it next wakes, without waking us.
    fresh_until: Instant,
    /// The launcher's Zenoh session ended (a remote agent then stops).
    pub launcher_gone: bool,
}

/// Wait slice while a new neighbour's history may be on its way.
const FRESH_SLICE: Duration = Duration::from_millis(5);
/// How long after subscribing to a new neighbour waits use [`FRESH_SLICE`].
const FRESH_FOR: Duration = Duration::from_secs(2);

/// Whether `c` must interrupt the solve of step `in_progress` in epoch `epoch`.
///
/// Only a shutdown or a newer epoch in force by that step does. The start signal (epoch
/// 0) may come after the first measurement (over Zenoh the plant's and the launcher's
/// messages take their own ways), and a stale topology can come again from a history:
/// both used to interrupt the step, which nothing then solved again, and the run stood
/// still with every process alive.
fn interrupts(c: &Control, in_progress: Option<u32>, epoch: u32) -> bool {
    match c.opens() {
        None => true,
        Some((e, from)) => e > epoch && in_progress.is_none_or(|s| from <= s),
    }
}

/// The first step a new epoch (a topology or a task switch) is in force; `None` for
/// a shutdown.
fn from_step(c: &Control) -> Option<u32> {
    c.opens().map(|(_, from)| from)
}

impl IpcTransport {
    /// Wrap `ep` for agent `me`.
    pub fn new(ep: Endpoint, me: AgentId, run: u64, deadline: Duration) -> Self {
        Self {
            ep,
            me,
            run,
            deadline,
            pending: HashMap::new(),
            controls: VecDeque::new(),
            measurements: VecDeque::new(),
            last_broadcast: None,
            in_progress: None,
            epoch: 0,
            neighbours: Default::default(),
            last_sent: Instant::now(),
            fresh_until: Instant::now(),
            launcher_gone: false,
            dropped: Default::default(),
        }
    }

    /// Interval of [`Payload::Alive`] while the agent has nothing else to send: well
    /// inside the half deadline after which the launcher declares it hung.
    fn alive_every(&self) -> Duration {
        self.deadline / 8
    }

    /// Publish [`Payload::Alive`] if nothing was sent for [`alive_every`](Self::alive_every).
    fn keep_alive(&mut self) {
        if self.last_sent.elapsed() >= self.alive_every() {
            let m = Message::control(
                self.run,
                self.me,
                self.epoch,
                self.in_progress.unwrap_or(0),
                Payload::Alive,
            );
            if let Err(e) = self.ep.send(&m, &[]) {
                tracing::warn!(error = %e, "could not send a keep-alive");
            }
            self.last_sent = Instant::now();
        }
    }

    /// Move everything received into the queues.
    pub fn pump(&mut self) {
        // Over Zenoh a launcher on another host cannot be watched as a parent.
        if self.ep.departed().contains(&ProcessName::Launcher) {
            self.launcher_gone = true;
        }
        for (peer, bytes, m) in self.ep.drain() {
            let m = match m {
                Ok(m) => m,
                Err(e) => {
                    self.dropped.drop(peer, &e.to_string());
                    continue;
                }
            };
            if m.header.run != self.run {
                self.dropped
                    .drop(peer, &format!("of another run ({})", m.header.run));
                continue;
            }
            let kind = m.payload.kind();
            // Each kind is heard only from its rightful sender: control from the launcher,
            // measurements from the plant, the data plane from the agent the header names.
            let rightful = match kind {
                Kind::Control => peer == ProcessName::Launcher,
                Kind::Measurement => peer == ProcessName::Plant,
                Kind::Proposal | Kind::Consensus | Kind::Plan => {
                    peer == ProcessName::Agent(m.header.sender)
                }
                _ => true,
            };
            if !rightful {
                let why = format!(
                    "a {kind:?} naming agent {}, which this service may not send",
                    m.header.sender
                );
                self.dropped.drop(peer, &why);
                continue;
            }
            if let Payload::Proposal(p) = &m.payload {
                if p.to != self.me {
                    continue;
                }
            }
            if matches!(kind, Kind::Actuation | Kind::Lifecycle) {
                continue;
            }
            // A neighbour's messages to its other neighbours reach us too, and after a
            // topology change its history holds messages of the old epoch. Keep what is
            // for us: from a neighbour, or from a later epoch we have not adopted yet.
            let h = &m.header;
            let data_plane = matches!(kind, Kind::Proposal | Kind::Consensus | Kind::Plan);
            if data_plane {
                let stale = h.epoch < self.epoch || self.in_progress.is_some_and(|s| h.step < s);
                let foreign = h.epoch == self.epoch && !self.neighbours.contains(&h.sender);
                if stale || foreign {
                    continue;
                }
            }
            tracing::debug!(
                target: "traffic",
                run = self.run, sender = %peer, receiver = %self.ep.name(), kind = ?kind,
                step = m.header.step, outer = m.header.outer, inner = m.header.inner, bytes,
                latency_us = now_us().saturating_sub(m.header.sent_at_us), "recv"
            );
            match m.payload {
                Payload::Control(c) => self.controls.push_back(c),
                Payload::Measurement(x) => self.measurements.push_back((m.header, x)),
                _ => {
                    self.pending.insert(m.key(), m);
                }
            }
        }
    }

    /// Block until something arrives or `timeout` passes.
    pub fn wait(&mut self, timeout: Duration) {
        self.keep_alive();
        self.ep.wait(timeout.min(self.alive_every()));
        self.pump();
    }

    /// Send `msg` to the named processes (plant, launcher), counting as a sign of life.
    pub fn send_to(&mut self, msg: &Message, to: &[ProcessName]) -> Result<usize, SendError> {
        self.last_sent = Instant::now();
        self.ep.send(msg, to)
    }

    /// Forget buffered data-plane messages (after a topology change: they belong to the old
    /// epoch) and adopt the new epoch's neighbours: hear the new ones (and wake them, so
    /// that they hand over what they already sent), stop hearing the departed.
    pub fn set_topology(&mut self, epoch: u32, neighbours: &[AgentId]) -> Result<(), ConnectError> {
        let new: std::collections::BTreeSet<AgentId> = neighbours.iter().copied().collect();
        for &gone in self.neighbours.difference(&new) {
            self.ep.disconnect(ProcessName::Agent(gone));
        }
        for &j in &new {
            let name = ProcessName::Agent(j);
            if !self.ep.is_connected(name) {
                self.ep.connect(name)?;
                self.ep.wake(name);
                self.fresh_until = Instant::now() + FRESH_FOR;
            }
        }
        self.epoch = epoch;
        self.neighbours = new;
        self.pending.retain(|k, _| k.epoch >= epoch);
        self.last_broadcast = None;
        Ok(())
    }

    /// Forget buffered data-plane messages of finished steps.
    pub fn clear_pending(&mut self) {
        let from = self.in_progress.unwrap_or(0);
        self.pending.retain(|k, _| k.step >= from);
    }
}

impl Transport for IpcTransport {
    fn send(&mut self, to: AgentId, msg: &Message) -> Result<(), TransportError> {
        let receiver = ProcessName::Agent(to);
        // Plans and consensus replies are the same for every neighbour: publish once and
        // wake each receiver; proposals differ per owner.
        let key = msg.key();
        let fresh = matches!(msg.payload, Payload::Proposal(_)) || self.last_broadcast != Some(key);
        let bytes = if fresh {
            self.last_broadcast = Some(key);
            self.last_sent = Instant::now();
            self.ep
                .send(msg, &[receiver])
                .map_err(|e| TransportError::Failed(e.to_string()))?
        } else {
            self.ep.wake(receiver);
            0
        };
        tracing::debug!(
            target: "traffic",
            run = self.run, sender = %self.ep.name(), receiver = %receiver, kind = ?msg.payload.kind(),
            step = msg.header.step, outer = msg.header.outer, inner = msg.header.inner, bytes, "send"
        );
        Ok(())
    }

    fn recv(&mut self, key: Key) -> Result<Message, TransportError> {
        let until = Instant::now() + self.deadline;
        loop {
            self.pump();
            if self
                .controls
                .iter()
                .any(|c| interrupts(c, self.in_progress, self.epoch))
            {
                return Err(TransportError::Interrupted);
            }
            if let Some(m) = self.pending.remove(&key) {
                return Ok(m);
            }
            self.keep_alive();
            let every = if Instant::now() < self.fresh_until {
                FRESH_SLICE
            } else {
                self.alive_every()
            };
            let slice = (Instant::now() + every).min(until);
            if !self.ep.wait_until(slice) && Instant::now() >= until {
                self.pump();
                if let Some(m) = self.pending.remove(&key) {
                    return Ok(m);
                }
                return Err(TransportError::timeout(&key, self.deadline));
            }
        }
    }
}

/// Errors that end an agent process.
#[derive(Debug, thiserror::Error)]
pub enum AgentProcessError {
    /// The scenario in the run folder is unreadable.
    #[error(transparent)]
    Scenario(#[from] dyncoop_protocol::ScenarioError),
    /// The run's secret is not in the environment.
    #[error(transparent)]
    Secret(#[from] SecretError),
    /// The agent's endpoint could not be opened.
    #[error(transparent)]
    Open(#[from] OpenError),
    /// A peer (the plant, the launcher, a neighbour) could not be heard.
    #[error(transparent)]
    Connect(#[from] ConnectError),
    /// A message could not be sent.
    #[error(transparent)]
    Send(#[from] SendError),
    /// The agent is not in the scenario.
    #[error("agent {0} is not in the scenario")]
    UnknownAgent(AgentId),
    /// A task switch names a phase the scenario's task does not have.
    #[error("a task switch to phase {0}, which the task does not have")]
    UnknownPhase(u32),
}

/// Run agent `id` of the run whose resolved scenario is `scenario`, until removed or shut down.
pub fn run_agent(scenario: &Scenario, id: AgentId, run: u64) -> Result<(), AgentProcessError> {
    if !scenario.agent_ids().contains(&id) {
        return Err(AgentProcessError::UnknownAgent(id));
    }
    struct Agent<'a> {
        scenario: &'a Scenario,
        id: AgentId,
        run: u64,
    }
    impl WithKind for Agent<'_> {
        type Output = Result<(), AgentProcessError>;
        fn run<M: Model<NX, NU>, const NX: usize, const NU: usize>(
            self,
            setup: Setup<M, NX, NU>,
        ) -> Self::Output {
            run_agent_with(self.scenario, &setup, self.id, self.run)
        }
    }
    with_kind(scenario, Agent { scenario, id, run })
}

fn run_agent_with<M: Model<NX, NU>, const NX: usize, const NU: usize>(
    scenario: &Scenario,
    setup: &Setup<M, NX, NU>,
    id: AgentId,
    run: u64,
) -> Result<(), AgentProcessError> {
    let ns = RunNamespace::for_scenario(run, scenario).with_env()?;
    let mut ep = Endpoint::new(&ns, ProcessName::Agent(id))?;
    ep.connect(ProcessName::Plant)?;
    ep.connect(ProcessName::Launcher)?;
    // The neighbours are heard from `set_topology` on (and new ones after topology
    // changes): an agent hears only its neighbours, so its traffic does not grow with
    // the team.
    let alive = scenario.agent_ids().into_iter().collect();
    let mut solver = setup.solver(id, run, &scenario.topology(&alive));
    let deadline = Duration::from_secs_f64(scenario.runtime.deadline_s);
    let mut tr = IpcTransport::new(ep, id, run, deadline);
    tr.set_topology(0, &solver.layout().neighbours())?;
    let hello =
        |step: u32, epoch: u32, payload: Payload| Message::control(run, id, epoch, step, payload);
    tr.send_to(&hello(0, 0, Payload::Ready), &[ProcessName::Launcher])?;
    // The step being solved: its measurement and the solver state at its start.
    let mut current: Option<(u32, SVector<f64, NX>, SolverState)> = None;
    let mut deferred: Vec<Control> = Vec::new();
    // The step of a measurement put back until its epoch's control arrives: controls for
    // later steps wait for it, as they wait for a step under way.
    let mut awaiting: Option<u32> = None;
    let parent = ParentWatch::new();
    loop {
        tr.pump();
        if let Some(c) = tr.controls.pop_front() {
            match &c {
                Control::Shutdown => return Ok(()),
                // The start signal (epoch 0) is the agent's own epoch: `adopt` ignores it.
                Control::Topology { from_step, .. } | Control::SwitchTask { from_step, .. } => {
                    let step = current.as_ref().map(|(s, _, _)| *s).or(awaiting);
                    if step.is_some_and(|s| *from_step > s) {
                        deferred.push(c);
                    } else if !adopt(setup, &mut solver, &mut tr, c, &mut current, &hello)? {
                        return Ok(());
                    }
                }
            }
            continue;
        }
        if let Some((h, m)) = tr.measurements.pop_front() {
            // Topologies announced for this step take effect before it is solved.
            let is_due = |c: &Control| from_step(c).is_some_and(|f| f <= h.step);
            let due: Vec<Control> = deferred.iter().filter(|c| is_due(c)).cloned().collect();
            deferred.retain(|c| !is_due(c));
            current = None;
            for c in due {
                if !adopt(setup, &mut solver, &mut tr, c, &mut current, &hello)? {
                    return Ok(());
                }
            }
            if h.epoch > solver.epoch() {
                // The topology message was sent before this measurement; it is on its way.
                awaiting = Some(h.step);
                tr.measurements.push_front((h, m));
                tr.wait(Duration::from_millis(100));
                continue;
            }
            awaiting = None;
            let Some((_, xs)) = m.states.iter().find(|(a, _)| *a == id) else {
                continue;
            };
            if xs.len() != NX || xs.iter().any(|v| !v.is_finite()) {
                let why = format!("a measurement of {} states, not {NX} finite ones", xs.len());
                tr.dropped.drop(ProcessName::Plant, &why);
                continue;
            }
            let x = setup
                .model
                .scaling
                .state_from_si(&SVector::from_column_slice(xs));
            current = Some((h.step, x, solver.snapshot()));
            tr.in_progress = Some(h.step);
            tr.clear_pending();
            solve(&mut solver, &mut tr, h.step, &x, &mut current, &hello)?;
            continue;
        }
        if parent.parent_gone() || tr.launcher_gone {
            tracing::error!(agent = id, "the launcher is gone; stopping");
            return Ok(());
        }
        tr.wait(deadline.min(Duration::from_secs(1)));
    }
}

/// Adopt a topology or a task switch now; re-solves the step under way. Returns false if
/// this agent was removed.
fn adopt<M: Model<NX, NU>, const NX: usize, const NU: usize>(
    setup: &Setup<M, NX, NU>,
    solver: &mut AgentSolver<M, NX, NU>,
    tr: &mut IpcTransport,
    c: Control,
    current: &mut Option<(u32, SVector<f64, NX>, SolverState)>,
    hello: &impl Fn(u32, u32, Payload) -> Message,
) -> Result<bool, AgentProcessError> {
    let id = solver.id();
    let epoch = match &c {
        Control::Topology {
            epoch,
            neighbours,
            cause,
            ..
        } => {
            if !neighbours.iter().any(|(a, _)| *a == id) {
                tracing::info!(agent = id, epoch, cause = %cause, "removed from the run");
                return Ok(false);
            }
            *epoch
        }
        Control::SwitchTask { epoch, .. } => *epoch,
        Control::Shutdown => return Ok(true),
    };
    if epoch <= solver.epoch() {
        return Ok(true);
    }
    // Roll back a step that was under way (or already answered): it is solved again in the
    // new epoch.
    if let Some((_, _, state)) = current.as_ref() {
        solver.restore(state.clone());
    }
    match c {
        Control::Topology {
            neighbours, cause, ..
        } => {
            solver.set_topology(epoch, &neighbours);
            tracing::info!(agent = id, epoch, cause = %cause, "new topology");
        }
        Control::SwitchTask { phase, .. } => {
            if !setup.switch(solver, epoch, phase) {
                return Err(AgentProcessError::UnknownPhase(phase));
            }
            tracing::info!(agent = id, epoch, phase, "switched task");
        }
        Control::Shutdown => {}
    }
    tr.set_topology(epoch, &solver.layout().neighbours())?;
    if let Some((step, x, _)) = current.clone() {
        *current = Some((step, x, solver.snapshot()));
        solve(solver, tr, step, &x, current, hello)?;
    }
    Ok(true)
}

fn solve<M: Model<NX, NU>, const NX: usize, const NU: usize>(
    solver: &mut AgentSolver<M, NX, NU>,
    tr: &mut IpcTransport,
    step: u32,
    x: &SVector<f64, NX>,
    current: &mut Option<(u32, SVector<f64, NX>, SolverState)>,
    hello: &impl Fn(u32, u32, Payload) -> Message,
) -> Result<(), AgentProcessError> {
    match solver.step(step, x, tr) {
        Ok(r) => {
            let mut stats = r.stats();
            stats.dropped = tr.dropped.take();
            let act = Actuation {
                input: solver.input_to_si(&r.u0),
                stats,
            };
            tr.send_to(
                &hello(step, solver.epoch(), Payload::Actuation(act)),
                &[ProcessName::Plant],
            )?;
        }
        Err(TransportError::Interrupted) => {
            // Handled by the loop: the control message is queued.
        }
        Err(e) => {
            // A neighbour is late or gone: wait for the launcher's verdict (a new topology)
            // rather than guess; the step is re-solved then.
            tracing::warn!(agent = solver.id(), step, error = %e, "step abandoned; waiting for the launcher");
            if let Some((_, _, state)) = current {
                solver.restore(state.clone());
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use dyncoop_protocol::TopologyCause;

    fn topology(epoch: u32, from_step: u32) -> Control {
        Control::Topology {
            epoch,
            from_step,
            neighbours: vec![(1, vec![2]), (2, vec![1])],
            cause: TopologyCause::Start,
        }
    }

    /// Seen over Zenoh: step 0's measurement came before the start signal, and the
    /// signal interrupted the step, which nothing solved again.
    #[test]
    fn only_a_shutdown_or_a_newer_epoch_interrupts_a_step_works() {
        // The start signal (epoch 0) during step 0 of epoch 0, and a stale topology.
        assert!(!interrupts(&topology(0, 0), Some(0), 0));
        assert!(!interrupts(&topology(1, 3), Some(5), 1));
        // A new epoch in force by the step under way, or later; and a shutdown.
        assert!(interrupts(&topology(1, 0), Some(0), 0));
        assert!(!interrupts(&topology(2, 6), Some(5), 1));
        assert!(interrupts(&topology(2, 6), None, 1));
        assert!(interrupts(&Control::Shutdown, Some(5), 1));
    }
}
