//! The plant process: publishes measurements, collects the live agents' inputs, integrates,
//! and records every step to disk as it goes (`trajectories.csv`, `steps.jsonl`).

use crate::{Plant, PlantError};
use dyncoop_dynamics::{DoubleIntegrator, Dynamics, Quadrotor, Satellite};
use dyncoop_protocol::scenario::ModelSpec;
use dyncoop_protocol::transport::{
    ConnectError, DropCounter, Endpoint, OpenError, ParentWatch, RunNamespace, SecretError,
    SendError,
};
use dyncoop_protocol::{
    Actuation, AgentId, Control, Measurement, Message, Payload, ProcessName, Scenario,
    TopologyCause,
};
use nalgebra::SVector;
use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::io::Write;
use std::path::Path;
use std::time::{Duration, Instant};

/// Why the plant stopped early.
#[derive(Debug, thiserror::Error)]
pub enum PlantProcessError {
    /// The run's secret is not in the environment.
    #[error(transparent)]
    Secret(#[from] SecretError),
    /// The plant's endpoint could not be opened.
    #[error(transparent)]
    Open(#[from] OpenError),
    /// The launcher or an agent could not be heard.
    #[error(transparent)]
    Connect(#[from] ConnectError),
    /// A message could not be sent.
    #[error(transparent)]
    Send(#[from] SendError),
    /// Recording failed.
    #[error(transparent)]
    Plant(#[from] PlantError),
    /// Writing `steps.jsonl` failed.
    #[error("writing steps.jsonl: {0}")]
    Io(#[from] std::io::Error),
    /// Live agents did not answer a step in time.
    #[error("no input from agents {agents:?} for step {step} within {timeout:?}")]
    Stalled {
        /// The step.
        step: u32,
        /// Agents that did not answer.
        agents: Vec<AgentId>,
        /// The timeout.
        timeout: Duration,
    },
    /// The launcher that started the plant is gone.
    #[error("the launcher is gone")]
    LauncherGone,
    /// The launcher asked to stop.
    #[error("shut down by the launcher at step {0}")]
    Shutdown(u32),
}

struct State {
    epoch: u32,
    live: BTreeSet<AgentId>,
    pending: VecDeque<Control>,
    /// Steps whose scripted topology change has been applied.
    scripted_done: BTreeSet<u32>,
    /// Messages the plant dropped, per sender.
    dropped: DropCounter,
}

/// Run the plant of `scenario` for `steps` steps, recording into `dir`. Returns the steps done.
pub fn run_plant(
    scenario: &Scenario,
    run: u64,
    dir: &Path,
    steps: u32,
) -> Result<u32, PlantProcessError> {
    match scenario.model {
        ModelSpec::Satellite { mu, mass, .. } => {
            run_plant_of(Satellite { mu, mass }, scenario, run, dir, steps)
        }
        ModelSpec::DoubleIntegrator { .. } => {
            run_plant_of(DoubleIntegrator, scenario, run, dir, steps)
        }
        ModelSpec::Quadrotor { .. } => {
            run_plant_of(Quadrotor::default(), scenario, run, dir, steps)
        }
    }
}

fn run_plant_of<M: Dynamics<NX, NU>, const NX: usize, const NU: usize>(
    model: M,
    scenario: &Scenario,
    run: u64,
    dir: &Path,
    steps: u32,
) -> Result<u32, PlantProcessError> {
    let ns = RunNamespace::for_scenario(run, scenario).with_env()?;
    let mut ep = Endpoint::new(&ns, ProcessName::Plant)?;
    ep.connect(ProcessName::Launcher)?;
    let ids = scenario.agent_ids();
    for &a in &ids {
        ep.connect(ProcessName::Agent(a))?;
    }
    let (plant, csv) = crate::plant_of(model, scenario, dir)?;
    let jsonl = std::io::BufWriter::new(std::fs::File::create(dir.join("steps.jsonl"))?);
    let mut p = PlantRun {
        scenario,
        run,
        ep,
        st: State {
            epoch: 0,
            live: ids.iter().copied().collect(),
            pending: VecDeque::new(),
            scripted_done: BTreeSet::new(),
            dropped: Default::default(),
        },
        plant,
        csv,
        jsonl,
        parent: ParentWatch::new(),
        step_timeout: Duration::from_secs_f64(scenario.runtime.step_timeout_s),
    };
    p.ep.send(&p.msg(0, Payload::Ready), &[ProcessName::Launcher])?;
    p.await_start()?;
    for t in 0..steps {
        p.await_scripted_topology(t)?;
        p.publish_measurement(t)?;
        let started = Instant::now();
        let got = p.collect_actuations(t)?;
        p.record_and_integrate(t, started.elapsed().as_secs_f64(), &got)?;
    }
    p.ep.send(
        &p.msg(steps, Payload::Finished { error: None }),
        &[ProcessName::Launcher],
    )?;
    Ok(steps)
}

/// The plant process's state over a run.
struct PlantRun<'a, M, const NX: usize, const NU: usize> {
    scenario: &'a Scenario,
    run: u64,
    ep: Endpoint,
    st: State,
    plant: Plant<M, NX, NU>,
    csv: crate::TrajectoryWriter,
    jsonl: std::io::BufWriter<std::fs::File>,
    parent: ParentWatch,
    step_timeout: Duration,
}

impl<M: Dynamics<NX, NU>, const NX: usize, const NU: usize> PlantRun<'_, M, NX, NU> {
    fn msg(&self, step: u32, payload: Payload) -> Message {
        Message::control(self.run, 0, self.st.epoch, step, payload)
    }

    fn check_parent(&self) -> Result<(), PlantProcessError> {
        if self.parent.parent_gone() {
            return Err(PlantProcessError::LauncherGone);
        }
        Ok(())
    }

    /// Wait for the start signal (the topology of epoch 0).
    fn await_start(&mut self) -> Result<(), PlantProcessError> {
        loop {
            let mut go = false;
            for (_, _, m) in self.ep.drain() {
                if let Ok(Message {
                    payload: Payload::Control(Control::Topology { epoch: 0, .. }),
                    ..
                }) = m
                {
                    go = true;
                }
            }
            if go {
                return Ok(());
            }
            self.check_parent()?;
            self.ep.wait(Duration::from_secs(1));
        }
    }

    /// A scripted event at `t`: its topology must be in force before the step starts.
    fn await_scripted_topology(&mut self, t: u32) -> Result<(), PlantProcessError> {
        let scripted = self.scenario.events.iter().any(|e| e.step == t);
        let started = Instant::now();
        loop {
            collect(
                &mut self.ep,
                &mut self.st,
                None,
                t,
                &mut BTreeMap::new(),
                &mut self.plant,
            )?;
            if !scripted || self.st.scripted_done.contains(&t) {
                return Ok(());
            }
            if started.elapsed() > self.step_timeout {
                return Err(PlantProcessError::Stalled {
                    step: t,
                    agents: vec![],
                    timeout: self.step_timeout,
                });
            }
            self.check_parent()?;
            self.ep.wait(Duration::from_millis(200));
        }
    }

    /// The live vehicles' states to the agents (and the launcher, for progress).
    fn publish_measurement(&mut self, t: u32) -> Result<(), PlantProcessError> {
        let m = Measurement {
            states: self
                .plant
                .states()
                .iter()
                .map(|(a, x)| (*a, x.as_slice().to_vec()))
                .collect(),
        };
        let wake: Vec<ProcessName> = self
            .st
            .live
            .iter()
            .map(|&a| ProcessName::Agent(a))
            .chain([ProcessName::Launcher])
            .collect();
        let msg = self.msg(t, Payload::Measurement(m));
        self.ep.send(&msg, &wake)?;
        Ok(())
    }

    /// Every live agent's actuation for step `t` in the current epoch.
    fn collect_actuations(
        &mut self,
        t: u32,
    ) -> Result<BTreeMap<AgentId, (u32, Actuation)>, PlantProcessError> {
        let started = Instant::now();
        let mut got: BTreeMap<AgentId, (u32, Actuation)> = BTreeMap::new();
        loop {
            collect(
                &mut self.ep,
                &mut self.st,
                Some(t),
                t,
                &mut got,
                &mut self.plant,
            )?;
            let epoch = self.st.epoch;
            let answered = |a: &AgentId| got.get(a).is_some_and(|(e, _)| *e == epoch);
            if self.st.live.iter().all(answered) {
                return Ok(got);
            }
            if started.elapsed() > self.step_timeout {
                // Missing: no answer in the current epoch (an answer for an older
                // topology does not count, as in the loop's condition).
                let missing = self
                    .st
                    .live
                    .iter()
                    .copied()
                    .filter(|a| !answered(a))
                    .collect();
                return Err(PlantProcessError::Stalled {
                    step: t,
                    agents: missing,
                    timeout: self.step_timeout,
                });
            }
            self.check_parent()?;
            self.ep.wait(Duration::from_millis(500));
        }
    }

    /// Record the step (trajectories, step record, both flushed) and integrate it.
    fn record_and_integrate(
        &mut self,
        t: u32,
        wall: f64,
        got: &BTreeMap<AgentId, (u32, Actuation)>,
    ) -> Result<(), PlantProcessError> {
        let inputs: BTreeMap<AgentId, _> = self
            .st
            .live
            .iter()
            .map(|a| {
                let act = &got[a].1;
                (
                    *a,
                    (SVector::from_column_slice(&act.input), act.stats.clone()),
                )
            })
            .collect();
        let mut rec =
            self.plant
                .record(t, wall, &inputs, &mut self.csv, &self.scenario.constraints)?;
        for (sender, n) in self.st.dropped.take() {
            *rec.dropped_messages.entry(sender).or_default() += n;
        }
        writeln!(
            self.jsonl,
            "{}",
            serde_json::to_string(&rec).expect("record serializes")
        )?;
        self.jsonl.flush()?;
        let inputs = inputs.into_iter().map(|(a, (u, _))| (a, u)).collect();
        self.plant.step(t, &inputs)?;
        Ok(())
    }
}

/// Drain messages: actuations for `step` into `got`, topology changes applied when due.
fn collect<M: Dynamics<NX, NU>, const NX: usize, const NU: usize>(
    ep: &mut Endpoint,
    st: &mut State,
    in_progress: Option<u32>,
    step: u32,
    got: &mut BTreeMap<AgentId, (u32, Actuation)>,
    plant: &mut Plant<M, NX, NU>,
) -> Result<(), PlantProcessError> {
    for (peer, _, m) in ep.drain() {
        let m = match m {
            Ok(m) => m,
            Err(e) => {
                st.dropped.drop(peer, &e.to_string());
                continue;
            }
        };
        match m.payload {
            // An actuation counts only from the agent it names, on that agent's own
            // service, with one finite value per input.
            Payload::Actuation(a)
                if m.header.step == step
                    && in_progress == Some(step)
                    && st.live.contains(&m.header.sender) =>
            {
                if peer != ProcessName::Agent(m.header.sender) {
                    let why = format!("an actuation in agent {}'s name", m.header.sender);
                    st.dropped.drop(peer, &why);
                } else if a.input.len() != NU || a.input.iter().any(|v| !v.is_finite()) {
                    let why = format!(
                        "an actuation of {} inputs, not {NU} finite ones",
                        a.input.len()
                    );
                    st.dropped.drop(peer, &why);
                } else {
                    got.insert(m.header.sender, (m.header.epoch, a));
                }
            }
            // Control only from the launcher.
            Payload::Control(_) if peer != ProcessName::Launcher => {
                st.dropped
                    .drop(peer, "a control message not from the launcher");
            }
            Payload::Control(Control::Shutdown) => return Err(PlantProcessError::Shutdown(step)),
            Payload::Control(c @ (Control::Topology { .. } | Control::SwitchTask { .. })) => {
                st.pending.push_back(c)
            }
            _ => {}
        }
    }
    // Apply topologies that are due: from_step at or before the step under way (or about to start).
    let mut keep = VecDeque::new();
    while let Some(c) = st.pending.pop_front() {
        let Some((epoch, from_step)) = c.opens() else {
            continue;
        };
        if from_step > step || epoch <= st.epoch {
            if epoch > st.epoch {
                keep.push_back(c);
            }
            continue;
        }
        st.epoch = epoch;
        // Inputs computed in the old epoch are void: the step is solved again.
        got.clear();
        match c {
            Control::Topology {
                ref neighbours,
                cause,
                ..
            } => {
                if cause == TopologyCause::Scripted {
                    st.scripted_done.insert(from_step);
                }
                let live: BTreeSet<AgentId> = neighbours.iter().map(|(a, _)| *a).collect();
                for gone in st.live.difference(&live) {
                    plant.remove(*gone);
                }
                st.live = live;
                tracing::info!(epoch, step, live = ?st.live, "plant adopted a new topology");
            }
            // The same agents go on with another task: only the epoch changes.
            Control::SwitchTask { .. } => {
                st.scripted_done.insert(from_step);
                tracing::info!(epoch, step, "plant adopted a task switch");
            }
            Control::Shutdown => {}
        }
    }
    st.pending = keep;
    Ok(())
}
