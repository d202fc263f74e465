//! The dyncoop launcher: validates a scenario, runs it, and records the results in a run
//! folder. `main.rs` is argument parsing over [`run_in_process`].
#![deny(missing_docs)]

pub mod bench;
pub mod live;
pub mod multi;
pub mod plot;
pub mod progress;
pub mod record;
pub mod remote;
pub mod replay;
pub mod report;
pub mod summary;
pub mod traffic;

use anyhow::Context;
use dyncoop_agent::kinds::{with_kind, Model, Setup, WithKind};
use dyncoop_agent::team::Team;
use dyncoop_protocol::{AgentId, Scenario};
use nalgebra::SVector;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use summary::{EventRecord, Summary};

/// Options of one run.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Run only this many steps (default: the scenario's).
    pub steps: Option<u32>,
    /// Run folder (default: `runs/<scenario>-<UTC time>`).
    pub out: Option<PathBuf>,
    /// Print a progress line per step to stderr.
    pub progress: bool,
    /// Record every message to `traffic.mcap` (process runs).
    pub record: bool,
    /// Over what a process run's messages go, and which agents join from elsewhere.
    pub network: Network,
    /// Serve the run live over the Foxglove WebSocket protocol on 127.0.0.1:PORT (0: a
    /// free port; `live.json` in the run folder names it).
    pub live: Option<u16>,
}

/// The transport of a process run.
#[derive(Debug, Clone, Default)]
pub struct Network {
    /// Zenoh instead of shared memory: the launcher is a Zenoh router listening on this
    /// endpoint (`tcp/<ip>:<port>`; `None` with `zenoh`: a free port on loopback).
    pub zenoh: bool,
    /// The router's listen endpoint.
    pub listen: Option<String>,
    /// Agents the launcher does not start: they join from another host (or shell) with
    /// `agent --connect <endpoint>` (Zenoh only).
    pub remote_agents: Vec<u32>,
}

pub use multi::run_processes;

/// A run folder held by this run: the lock on its `run.lock` lasts as long as the value,
/// so that a second run into the same folder fails at once instead of tearing its files.
pub(crate) struct RunFolder {
    pub dir: PathBuf,
    pub steps: u32,
    _lock: std::fs::File,
}

/// Create and lock the run folder and write the resolved scenario into it.
pub(crate) fn prepare_run(s: &Scenario, opts: &RunOptions) -> anyhow::Result<RunFolder> {
    let dir = opts.out.clone().unwrap_or_else(|| default_run_dir(s));
    std::fs::create_dir_all(&dir)
        .with_context(|| format!("creating run folder {}", dir.display()))?;
    let lock = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(dir.join("run.lock"))
        .with_context(|| format!("creating {}", dir.join("run.lock").display()))?;
    if lock.try_lock().is_err() {
        anyhow::bail!(
            "run folder {} is in use by another run; give this one another --out",
            dir.display()
        );
    }
    std::fs::write(dir.join("scenario.toml"), s.to_toml())
        .context("writing the resolved scenario")?;
    Ok(RunFolder {
        dir,
        steps: opts.steps.unwrap_or(s.steps).min(s.steps),
        _lock: lock,
    })
}

/// Record how the run ended, write `summary.json` and draw the figures. The summary is
/// written whatever happened: what was recorded is never lost.
pub(crate) fn finish_run(
    s: &Scenario,
    dir: &Path,
    summary: &mut Summary,
    outcome: &anyhow::Result<()>,
) -> anyhow::Result<()> {
    if let Err(e) = outcome {
        summary.error = Some(format!("{e:#}"));
    }
    let json = serde_json::to_string_pretty(summary).expect("summary serializes");
    std::fs::write(dir.join("summary.json"), json).context("writing summary.json")?;
    draw_figures(s, dir);
    Ok(())
}

/// Draw the run's figures; a plotting failure is reported, never fatal to the run.
pub fn draw_figures(s: &Scenario, dir: &Path) {
    let ids = s.agent_ids();
    let reference = if ids.contains(&3) { 3 } else { ids[0] };
    if let Err(e) = plot::plot_run(dir, reference) {
        tracing::warn!(error = %format!("{e:#}"), "could not draw the figures");
    }
}

/// The default run folder for a scenario: `runs/<name>-<YYYYmmdd-HHMMSS>` (UTC).
pub fn default_run_dir(s: &Scenario) -> PathBuf {
    let now = chrono::Utc::now().format("%Y%m%d-%H%M%S");
    PathBuf::from("runs").join(format!("{}-{now}", s.name))
}

/// Run a scenario with all agents as threads of this process and the plant in its main
/// thread. Writes `scenario.toml`, `trajectories.csv` (step by step) and `summary.json`
/// into the run folder, and returns the summary and the folder.
pub fn run_in_process(s: &Scenario, opts: &RunOptions) -> anyhow::Result<(Summary, PathBuf)> {
    let folder = prepare_run(s, opts)?;
    let (dir, steps) = (folder.dir.clone(), folder.steps);
    let mut summary = Summary::new(&s.name, "in-process", steps);
    let started = Instant::now();
    let result = closed_loop(s, steps, &dir, opts, &mut summary);
    summary.wall_time_s = started.elapsed().as_secs_f64();
    finish_run(s, &dir, &mut summary, &result)?;
    result.map(|()| (summary, dir))
}

fn closed_loop(
    s: &Scenario,
    steps: u32,
    dir: &Path,
    opts: &RunOptions,
    summary: &mut Summary,
) -> anyhow::Result<()> {
    struct ClosedLoop<'a> {
        s: &'a Scenario,
        steps: u32,
        dir: &'a Path,
        opts: &'a RunOptions,
        summary: &'a mut Summary,
    }
    impl WithKind for ClosedLoop<'_> {
        type Output = anyhow::Result<()>;
        fn run<M: Model<NX, NU>, const NX: usize, const NU: usize>(
            self,
            setup: Setup<M, NX, NU>,
        ) -> Self::Output {
            closed_loop_with(
                &setup,
                self.s,
                self.steps,
                self.dir,
                self.opts,
                self.summary,
            )
        }
    }
    with_kind(
        s,
        ClosedLoop {
            s,
            steps,
            dir,
            opts,
            summary,
        },
    )
}

/// The scenario's removals at step `t`, applied to an in-process team and its plant: the
/// agents leave `alive`, the plant and the team, and the rest get the next topology
/// epoch. Returns the removed agents (none: nothing changed).
pub(crate) fn apply_removals<M, const NX: usize, const NU: usize>(
    s: &Scenario,
    t: u32,
    alive: &mut BTreeSet<AgentId>,
    epoch: &mut u32,
    plant: &mut dyncoop_plant_sim::Plant<M, NX, NU>,
    team: &mut Team<M, NX, NU>,
    deadline: Duration,
) -> Vec<AgentId>
where
    M: dyncoop_dynamics::Dynamics<NX, NU> + Clone + Send + Sync,
{
    let gone: Vec<AgentId> = s
        .events
        .iter()
        .filter(|e| e.step == t)
        .flat_map(|e| e.remove.iter().copied())
        .collect();
    if !gone.is_empty() {
        *epoch += 1;
        for id in &gone {
            alive.remove(id);
            plant.remove(*id);
        }
        team.remove(&gone, *epoch, &s.topology(alive), deadline);
    }
    gone
}

fn closed_loop_with<M: Model<NX, NU>, const NX: usize, const NU: usize>(
    setup: &Setup<M, NX, NU>,
    s: &Scenario,
    steps: u32,
    dir: &Path,
    opts: &RunOptions,
    summary: &mut Summary,
) -> anyhow::Result<()> {
    let deadline = Duration::from_secs_f64(s.runtime.deadline_s);
    let mut alive: BTreeSet<AgentId> = s.agent_ids().into_iter().collect();
    let solvers = setup.solvers(s, 0);
    let mut team = Team::new(solvers, deadline);
    // The plant is the same model in SI with the scenario's plant integrator.
    let (mut plant, mut csv) = dyncoop_plant_sim::plant_of(setup.model.model.clone(), s, dir)?;
    let scaling = setup.model.scaling;
    let (c, mut epoch) = (&s.constraints, 0u32);
    let progress = progress::Progress::new(steps, opts.progress);
    for t in 0..steps {
        let gone = apply_removals(
            s, t, &mut alive, &mut epoch, &mut plant, &mut team, deadline,
        );
        if !gone.is_empty() {
            summary.events.push(EventRecord {
                step: t,
                kind: "remove".into(),
                agents: gone.clone(),
                epoch,
            });
            tracing::info!(step = t, agents = ?gone, epoch, "agents removed");
        }
        if let Some(phase) = s.phase_switch_at(t) {
            epoch += 1;
            for solver in &mut team.solvers {
                let known = setup.switch(solver, epoch, phase);
                debug_assert!(known, "validated: the task has phase {phase}");
            }
            summary.events.push(EventRecord {
                step: t,
                kind: "switch_task".into(),
                agents: Vec::new(),
                epoch,
            });
            tracing::info!(step = t, phase, epoch, "task switched");
        }
        let states = plant.states().clone();
        let x0: Vec<SVector<f64, NX>> = team
            .ids()
            .iter()
            .map(|id| scaling.state_from_si(&states[id]))
            .collect();
        let t0 = Instant::now();
        let reports = team.step(t, &x0).with_context(|| format!("step {t}"))?;
        let wall = t0.elapsed().as_secs_f64();
        let inputs: BTreeMap<AgentId, _> = team
            .ids()
            .into_iter()
            .zip(&reports)
            .map(|(id, r)| {
                let u = scaling.input_to_si(&SVector::<f64, NU>::from_column_slice(&r.u0));
                (id, (u, r.stats()))
            })
            .collect();
        let rec = plant.record(t, wall, &inputs, &mut csv, c)?;
        let inputs = inputs.into_iter().map(|(id, (u, _))| (id, u)).collect();
        plant.step(t, &inputs)?;
        summary.qp_fallbacks += rec.qp_fallbacks as u64;
        summary.qp_backend_fallbacks += rec.qp_backend_fallbacks as u64;
        progress.step(t + 1, wall, rec.cost.cooperation);
        summary.per_step.push(rec);
        summary.steps_done = t + 1;
    }
    progress.finish();
    Ok(())
}
