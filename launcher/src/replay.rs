//! `launcher replay <run-dir> --agent i`: agent i of a recorded run (`--record`) solved
//! again alone, fed the measurements, neighbours' plans, proposals and consensus replies
//! and the control messages it received, and every message it sends compared with the
//! one it sent in the run. The run is deterministic, so they are bit-identical (header
//! times aside); the first difference is reported.

use anyhow::{bail, Context};
use dyncoop_agent::kinds::{with_kind, Model, Setup, WithKind};
use dyncoop_agent::transport::{Transport, TransportError};
use dyncoop_protocol::{
    encode, AgentId, Control, Key, Kind, Message, Payload, ProcessName, Scenario,
};
use nalgebra::SVector;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// What agent `id` received and sent in the run, from `traffic.mcap`.
struct Recording {
    /// Everything it received, in order.
    received: Vec<Message>,
    /// What it sent, by what identifies a message: kind, epoch, step, iterations, and the
    /// addressee of a proposal.
    sent: HashMap<(Kind, u32, u32, u16, u16, AgentId), Message>,
}

fn read(dir: &Path, id: AgentId) -> anyhow::Result<Recording> {
    let path = dir.join("traffic.mcap");
    let bytes = std::fs::read(&path)
        .with_context(|| format!("reading {} (record the run with --record)", path.display()))?;
    let me = ProcessName::Agent(id);
    let mut rec = Recording {
        received: Vec::new(),
        sent: HashMap::new(),
    };
    for m in mcap::MessageStream::new(&bytes)? {
        let m = m?;
        if m.channel.topic == "/states" {
            continue;
        }
        let v: serde_json::Value = serde_json::from_slice(&m.data)?;
        let process = v["process"].as_str().and_then(|p| p.parse().ok());
        if process != Some(me) {
            continue;
        }
        let msg: Message = serde_json::from_value(v["message"].clone())
            .with_context(|| format!("a recorded message of {me} does not decode"))?;
        match v["direction"].as_str() {
            Some("recv") => rec.received.push(msg),
            Some("send") => {
                rec.sent.insert(identity(&msg), msg);
            }
            _ => {}
        }
    }
    if rec.received.is_empty() {
        bail!("{} has no messages received by {me}", path.display());
    }
    Ok(rec)
}

fn identity(m: &Message) -> (Kind, u32, u32, u16, u16, AgentId) {
    let h = &m.header;
    let to = match &m.payload {
        Payload::Proposal(p) => p.to,
        _ => 0,
    };
    (m.payload.kind(), h.epoch, h.step, h.outer, h.inner, to)
}

/// The message's bytes with the send time cleared: what must be identical.
fn content(m: &Message) -> Vec<u8> {
    let mut m = m.clone();
    m.header.sent_at_us = 0;
    encode(&m)
}

/// Feeds the recorded messages and checks the sent ones.
struct ReplayTransport<'a> {
    received: HashMap<Key, Message>,
    sent: &'a HashMap<(Kind, u32, u32, u16, u16, AgentId), Message>,
    /// A plan or reply goes to all neighbours in one publication, as in the run.
    last_broadcast: Option<Key>,
    compared: usize,
    identical: usize,
    first_difference: Option<String>,
}

impl Transport for ReplayTransport<'_> {
    fn send(&mut self, _to: AgentId, msg: &Message) -> Result<(), TransportError> {
        let key = msg.key();
        if !matches!(msg.payload, Payload::Proposal(_)) && self.last_broadcast == Some(key) {
            return Ok(());
        }
        self.last_broadcast = Some(key);
        self.compared += 1;
        let ok = self
            .sent
            .get(&identity(msg))
            .is_some_and(|r| content(r) == content(msg));
        self.identical += ok as usize;
        if !ok && self.first_difference.is_none() {
            self.first_difference = Some(format!(
                "{:?} of step {} (epoch {}, outer {}, inner {}) differs from the recorded one{}",
                msg.payload.kind(),
                msg.header.step,
                msg.header.epoch,
                msg.header.outer,
                msg.header.inner,
                if self.sent.contains_key(&identity(msg)) {
                    ""
                } else {
                    " (none was recorded)"
                }
            ));
        }
        Ok(())
    }

    fn recv(&mut self, key: Key) -> Result<Message, TransportError> {
        self.received.remove(&key).ok_or_else(|| {
            TransportError::Failed(format!(
                "the recording has no {key:?} for the replayed agent"
            ))
        })
    }
}

/// Replay agent `id` of the recorded run in `dir`; returns a report, or an error naming
/// the first difference.
pub fn replay(dir: &Path, id: AgentId) -> anyhow::Result<String> {
    let s = Scenario::load(&dir.join("scenario.toml"))?;
    anyhow::ensure!(
        s.agent_ids().contains(&id),
        "{} has no agent {id} (its agents are {:?})",
        dir.display(),
        s.agent_ids()
    );
    let run = crate::multi::read_run_id(dir)?;
    let rec = read(dir, id)?;
    struct Replay<'a> {
        s: &'a Scenario,
        id: AgentId,
        run: u64,
        rec: &'a Recording,
    }
    impl WithKind for Replay<'_> {
        type Output = anyhow::Result<String>;
        fn run<M: Model<NX, NU>, const NX: usize, const NU: usize>(
            self,
            setup: Setup<M, NX, NU>,
        ) -> Self::Output {
            replay_with(&setup, self.s, self.id, self.run, self.rec)
        }
    }
    with_kind(
        &s,
        Replay {
            s: &s,
            id,
            run,
            rec: &rec,
        },
    )
}

fn replay_with<M: Model<NX, NU>, const NX: usize, const NU: usize>(
    setup: &Setup<M, NX, NU>,
    s: &Scenario,
    id: AgentId,
    run: u64,
    rec: &Recording,
) -> anyhow::Result<String> {
    let alive = s.agent_ids().into_iter().collect();
    let mut solver = setup.solver(id, run, &s.topology(&alive));
    let mut tr = ReplayTransport {
        received: HashMap::new(),
        sent: &rec.sent,
        last_broadcast: None,
        compared: 0,
        identical: 0,
        first_difference: None,
    };
    // Controls in force from a step on, and the first measurement of each step.
    let mut controls: Vec<Control> = Vec::new();
    let mut measurements: BTreeMap<u32, Message> = BTreeMap::new();
    for m in &rec.received {
        match &m.payload {
            Payload::Control(
                c @ (Control::Topology { epoch, .. } | Control::SwitchTask { epoch, .. }),
            ) if *epoch > 0 => controls.push(c.clone()),
            Payload::Measurement(_) => {
                measurements
                    .entry(m.header.step)
                    .or_insert_with(|| m.clone());
            }
            // A neighbour's proposals to its other neighbours reach this agent too (and
            // share the key); the live transport drops them, so does the replay.
            Payload::Proposal(p) if p.to != id => {}
            Payload::Proposal(_) | Payload::Consensus(_) | Payload::Plan(_) => {
                tr.received.insert(m.key(), m.clone());
            }
            _ => {}
        }
    }
    controls.sort_by_key(|c| match c {
        Control::Topology { epoch, .. } | Control::SwitchTask { epoch, .. } => *epoch,
        Control::Shutdown => u32::MAX,
    });
    let (mut steps, mut inputs_compared) = (0, 0);
    let recorded_inputs: HashMap<u32, &Message> = rec
        .sent
        .values()
        .filter(|m| matches!(m.payload, Payload::Actuation(_)))
        .map(|m| (m.header.step, m))
        .collect();
    'steps: for (step, m) in &measurements {
        for c in &controls {
            let Some((epoch, from)) = c.opens() else {
                continue;
            };
            if from > *step || epoch <= solver.epoch() {
                continue;
            }
            match c {
                Control::Topology { neighbours, .. } => {
                    if !neighbours.iter().any(|(a, _)| *a == id) {
                        break 'steps;
                    }
                    solver.set_topology(epoch, neighbours);
                }
                Control::SwitchTask { phase, .. } => {
                    setup.switch(&mut solver, epoch, *phase);
                }
                Control::Shutdown => {}
            }
            tr.last_broadcast = None;
        }
        let Payload::Measurement(x) = &m.payload else {
            continue;
        };
        let Some((_, xs)) = x.states.iter().find(|(a, _)| *a == id) else {
            break;
        };
        let x0 = setup
            .model
            .scaling
            .state_from_si(&SVector::from_column_slice(xs));
        let report = solver
            .step(*step, &x0, &mut tr)
            .with_context(|| format!("replaying step {step}"))?;
        steps += 1;
        let input = solver.input_to_si(&report.u0);
        if let Some(r) = recorded_inputs.get(step) {
            if let Payload::Actuation(a) = &r.payload {
                inputs_compared += 1;
                let same = a
                    .input
                    .iter()
                    .zip(&input)
                    .all(|(p, q)| p.to_bits() == q.to_bits());
                if !same && tr.first_difference.is_none() {
                    tr.first_difference = Some(format!(
                        "the input of step {step}: {input:?}, recorded {:?}",
                        a.input
                    ));
                }
            }
        }
    }
    if let Some(d) = tr.first_difference {
        bail!(
            "agent {id}: {d}; {} of {} messages identical",
            tr.identical,
            tr.compared
        );
    }
    Ok(format!(
        "agent {id}: {steps} steps replayed; {} messages and {inputs_compared} inputs bit-identical to the recording\n",
        tr.compared
    ))
}
