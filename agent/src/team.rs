//! All agents of a run as threads of one process, talking through [`InProcess`] channels.

use crate::solver::{AgentSolver, StepReport};
use crate::transport::{InProcess, TransportError};
use dyncoop_dynamics::Dynamics;
use nalgebra::SVector;
use std::time::Duration;

/// A set of agents that solve each step together, one thread each.
pub struct Team<M, const NX: usize, const NU: usize> {
    /// The agents' solvers, in id order.
    pub solvers: Vec<AgentSolver<M, NX, NU>>,
    transports: Vec<InProcess>,
}

impl<M: Dynamics<NX, NU> + Clone + Send + Sync, const NX: usize, const NU: usize> Team<M, NX, NU> {
    /// Connect `solvers` with in-process channels; a wait longer than `deadline` fails.
    pub fn new(solvers: Vec<AgentSolver<M, NX, NU>>, deadline: Duration) -> Self {
        let ids: Vec<_> = solvers.iter().map(|s| s.id()).collect();
        let transports = InProcess::network(&ids, deadline);
        Self {
            solvers,
            transports,
        }
    }

    /// Ids of the agents in the team, ascending.
    pub fn ids(&self) -> Vec<dyncoop_protocol::AgentId> {
        self.solvers.iter().map(|s| s.id()).collect()
    }

    /// Remove agents at a step boundary and announce the new topology (epoch) to the rest.
    pub fn remove(
        &mut self,
        gone: &[dyncoop_protocol::AgentId],
        epoch: u32,
        topology: &[(dyncoop_protocol::AgentId, Vec<dyncoop_protocol::AgentId>)],
        deadline: Duration,
    ) {
        self.solvers.retain(|s| !gone.contains(&s.id()));
        for s in &mut self.solvers {
            s.set_topology(epoch, topology);
        }
        self.transports = InProcess::network(&self.ids(), deadline);
    }

    /// Solve step `t` with one measurement per agent (internal units, same order).
    pub fn step(
        &mut self,
        t: u32,
        x0: &[SVector<f64, NX>],
    ) -> Result<Vec<StepReport>, TransportError> {
        assert_eq!(x0.len(), self.solvers.len());
        std::thread::scope(|s| {
            let handles: Vec<_> = self
                .solvers
                .iter_mut()
                .zip(self.transports.iter_mut())
                .zip(x0)
                .map(|((solver, tr), x)| s.spawn(move || solver.step(t, x, tr)))
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("agent thread panicked"))
                .collect()
        })
    }
}
