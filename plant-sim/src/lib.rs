//! The plant: the true state of every vehicle, integrated with its own (finer) integrator,
//! and the closed-loop record written to disk step by step so that nothing recorded is lost
//! when a run stops early.
#![deny(missing_docs)]

pub mod process;
pub mod record;

use dyncoop_dynamics::{Dynamics, Integrator, Sampled, Scaling};
use dyncoop_protocol::AgentId;
use nalgebra::SVector;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

/// Errors of the plant's recorder.
#[derive(Debug, thiserror::Error)]
pub enum PlantError {
    /// Writing the trajectory file failed.
    #[error("writing {path}: {source}")]
    Io {
        /// File path.
        path: String,
        /// Underlying error.
        source: std::io::Error,
    },
    /// An input for an agent the plant does not simulate (or no longer does).
    #[error("input for unknown or removed agent {0}")]
    UnknownAgent(AgentId),
    /// A live agent's input is missing at the end of a step.
    #[error("no input from agent {0} for step {1}")]
    MissingInput(AgentId, u32),
}

/// True states of all live vehicles, SI.
pub struct Plant<M, const NX: usize, const NU: usize> {
    model: Sampled<M, NX, NU>,
    states: BTreeMap<AgentId, SVector<f64, NX>>,
}

impl<M: Dynamics<NX, NU>, const NX: usize, const NU: usize> Plant<M, NX, NU> {
    /// A plant of `model` integrated over `h` seconds with `integrator` in `substeps`.
    pub fn new(
        model: M,
        h: f64,
        integrator: Integrator,
        substeps: usize,
        initial: impl IntoIterator<Item = (AgentId, SVector<f64, NX>)>,
    ) -> Self {
        Self {
            model: Sampled {
                model,
                h,
                integrator,
                substeps,
                scaling: Scaling::identity(),
            },
            states: initial.into_iter().collect(),
        }
    }

    /// Current states of the live vehicles, by id.
    pub fn states(&self) -> &BTreeMap<AgentId, SVector<f64, NX>> {
        &self.states
    }

    /// Stop simulating `id` (removed or deorbited).
    pub fn remove(&mut self, id: AgentId) {
        self.states.remove(&id);
    }

    /// Write step `t` to `csv` (each vehicle's state at the step and the input it gets)
    /// and return the step's record; the plant is not advanced (see [`Plant::step`]).
    pub fn record(
        &self,
        t: u32,
        wall_time_s: f64,
        inputs: &BTreeMap<AgentId, (SVector<f64, NU>, dyncoop_protocol::StepStats)>,
        csv: &mut TrajectoryWriter,
        c: &dyncoop_protocol::scenario::ConstraintSpec,
    ) -> Result<record::StepRecord, PlantError> {
        let mut rows = BTreeMap::new();
        let mut steps = BTreeMap::new();
        for (&id, (u, stats)) in inputs {
            let x = *self.states.get(&id).ok_or(PlantError::UnknownAgent(id))?;
            rows.insert(id, (x, *u));
            let (x, u) = (x.as_slice().to_vec(), u.as_slice().to_vec());
            steps.insert(
                id,
                record::AgentStep {
                    x,
                    u,
                    stats: stats.clone(),
                },
            );
        }
        csv.write_step(t, &rows)?;
        Ok(record::record_step(t, wall_time_s, &steps, c))
    }

    /// Advance every live vehicle by one sampling period with its input held constant.
    pub fn step(
        &mut self,
        step: u32,
        inputs: &BTreeMap<AgentId, SVector<f64, NU>>,
    ) -> Result<(), PlantError> {
        if let Some(id) = inputs.keys().find(|id| !self.states.contains_key(id)) {
            return Err(PlantError::UnknownAgent(*id));
        }
        if let Some(id) = self.states.keys().find(|id| !inputs.contains_key(id)) {
            return Err(PlantError::MissingInput(*id, step));
        }
        for (id, x) in self.states.iter_mut() {
            *x = self.model.step(x, &inputs[id]);
        }
        Ok(())
    }
}

/// The plant of `model` for a scenario at its initial states (the scenario's plant
/// integrator, SI), and its `trajectories.csv`.
pub fn plant_of<M: Dynamics<NX, NU>, const NX: usize, const NU: usize>(
    model: M,
    scenario: &dyncoop_protocol::Scenario,
    dir: &Path,
) -> Result<(Plant<M, NX, NU>, TrajectoryWriter), PlantError> {
    let integrator = match scenario.plant.integrator {
        dyncoop_protocol::scenario::IntegratorKind::Rk4 => Integrator::Rk4,
        dyncoop_protocol::scenario::IntegratorKind::Euler => Integrator::Euler,
    };
    let plant = Plant::new(
        model,
        scenario.sampling_time,
        integrator,
        scenario.plant.substeps as usize,
        scenario
            .agents
            .iter()
            .map(|a| (a.id, SVector::<f64, NX>::from_column_slice(&a.x0))),
    );
    let csv = TrajectoryWriter::create(
        &dir.join("trajectories.csv"),
        &M::STATE_NAMES,
        &M::INPUT_NAMES,
    )?;
    Ok((plant, csv))
}

/// `trajectories.csv`: `step,agent,<states>,<inputs>`, one row per live agent per step,
/// the state at the step and the input applied during it. Flushed after every step.
pub struct TrajectoryWriter {
    out: BufWriter<File>,
    path: String,
}

impl TrajectoryWriter {
    /// Create the file and write the header.
    pub fn create(
        path: &Path,
        state_names: &[&str],
        input_names: &[&str],
    ) -> Result<Self, PlantError> {
        let p = path.display().to_string();
        let io = |source| PlantError::Io {
            path: p.clone(),
            source,
        };
        let mut out = BufWriter::new(File::create(path).map_err(io)?);
        let mut header = vec!["step", "agent"];
        header.extend_from_slice(state_names);
        header.extend_from_slice(input_names);
        writeln!(out, "{}", header.join(",")).map_err(io)?;
        Ok(Self { out, path: p })
    }

    /// Append one step's rows (ascending agent id) and flush them to disk.
    pub fn write_step<const NX: usize, const NU: usize>(
        &mut self,
        step: u32,
        rows: &BTreeMap<AgentId, (SVector<f64, NX>, SVector<f64, NU>)>,
    ) -> Result<(), PlantError> {
        let io = |source| PlantError::Io {
            path: self.path.clone(),
            source,
        };
        for (id, (x, u)) in rows {
            // `{:e}`-free shortest round-trip formatting keeps the file exact (bit-identical
            // comparisons between runs read back the same f64s).
            write!(self.out, "{step},{id}").map_err(io)?;
            for v in x.iter().chain(u.iter()) {
                write!(self.out, ",{v:?}").map_err(io)?;
            }
            writeln!(self.out).map_err(io)?;
        }
        self.out.flush().map_err(io)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dyncoop_dynamics::Satellite;

    #[test]
    fn plant_requires_every_live_input_works() {
        let sat = Satellite::default();
        let r = sat.circular_radius(5640.0);
        let x = SVector::from([r, 0.0, 0.0, sat.circular_rate(r)]);
        let mut p = Plant::new(sat, 120.0, Integrator::Rk4, 10, [(1, x), (2, x)]);
        let mut u = BTreeMap::new();
        u.insert(1, SVector::from([0.0, 0.0]));
        assert!(matches!(p.step(0, &u), Err(PlantError::MissingInput(2, 0))));
        p.remove(2);
        p.step(0, &u).unwrap();
        // Coasting on the circular orbit: θ advances by h·ω.
        assert!((p.states()[&1][1] - 120.0 * sat.circular_rate(r)).abs() < 1e-12);
    }
}
