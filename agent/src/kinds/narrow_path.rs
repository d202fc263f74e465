//! The narrow path (paper, Section VI-A): double integrators swap places through a pathway
//! between two walls that only one of them fits through at a time.
//!
//! Each agent's problem has the walls on its predicted positions `p(1..N)` and, with a
//! narrower pathway, on its reference output; collision avoidance with each neighbour's
//! copied predicted positions and copied reference output; and a Pseudo-Huber cost on the
//! distance of its reference output to its goal. Neighbours copy each other's predicted
//! states (a shared block), which ADMM drives to agreement with the owner's.

use super::{integrator, settings, si_spec, Setup};
use crate::nlp::{CostPart, IneqRow, ObjectiveTerm, RowFn, SmoothTerm, SumTerm};
use crate::problem::{BlockKind, CooperationObjective, Layout};
use dyncoop_dynamics::{DoubleIntegrator, Sampled, Scaling};
use dyncoop_protocol::scenario::{ModelSpec, NarrowPathSpec, Scenario, TaskSpec};
use dyncoop_protocol::AgentId;
use num_dual::{DualNum, HyperDual64};
use std::collections::BTreeMap;
use std::sync::Arc;

/// The narrow-path task of one scenario.
#[derive(Debug, Clone)]
pub struct NarrowPath {
    spec: NarrowPathSpec,
    /// Goal and weight factor per agent.
    goals: BTreeMap<AgentId, ([f64; 2], f64)>,
}

impl NarrowPath {
    /// `(x/a)^e + (y − offset)^e`: at least 1 outside the wall centred at `(0, offset)`.
    fn wall(&self, offset: f64) -> RowFn {
        let (a, e) = (self.spec.wall_half_length, self.spec.wall_exponent as i32);
        Arc::new(move |v: &[HyperDual64]| (v[0] * (1.0 / a)).powi(e) + (v[1] - offset).powi(e))
    }

    /// Both walls (centres at `±offset`) on the position at `at`.
    fn walls(&self, at: usize, offset: f64, rows: &mut Vec<IneqRow>) {
        for side in [-1.0, 1.0] {
            rows.push(IneqRow {
                vars: vec![at, at + 1],
                f: self.wall(side * offset),
                lo: 1.0,
                hi: f64::INFINITY,
            });
        }
    }

    /// `‖p − q‖² ≥ d²` between the positions at `p` and `q` (the authors' squared form).
    fn apart(p: usize, q: usize, d: f64) -> IneqRow {
        IneqRow {
            vars: vec![p, p + 1, q, q + 1],
            f: Arc::new(|v: &[HyperDual64]| (v[0] - v[2]).powi(2) + (v[1] - v[3]).powi(2)),
            lo: d * d,
            hi: f64::INFINITY,
        }
    }
}

impl CooperationObjective for NarrowPath {
    /// The output and, for the collision rows, the predicted states.
    fn copied_blocks(&self, _me: AgentId, _of: AgentId) -> Vec<BlockKind> {
        vec![BlockKind::Output, BlockKind::States]
    }

    /// `W_i = c_i·a·δ² Σ_τ (√(1 + ‖y_T(τ) − goal_i‖²/δ²) − 1)`: quadratic near the goal,
    /// `c_i·a·δ·‖y_T − goal_i‖` far from it.
    fn term(&self, me: AgentId, layout: &Layout, _t: u32) -> Box<dyn ObjectiveTerm> {
        let (goal, factor) = self.goals[&me];
        let d = self.spec.huber_delta;
        let k = factor * self.spec.weight * d * d;
        let f: RowFn = Arc::new(move |v: &[HyperDual64]| {
            let r2 = (v[0] - goal[0]).powi(2) + (v[1] - goal[1]).powi(2);
            ((r2 * (1.0 / (d * d)) + 1.0).sqrt() - 1.0) * k
        });
        let terms = (0..layout.period)
            .map(|tau| {
                let at = layout.yt() + tau * layout.p;
                Box::new(SmoothTerm {
                    part: CostPart::Cooperation,
                    vars: vec![at, at + 1],
                    f: f.clone(),
                }) as Box<dyn ObjectiveTerm>
            })
            .collect();
        Box::new(SumTerm {
            part: CostPart::Cooperation,
            terms,
        })
    }

    fn constraints(&self, _me: AgentId, layout: &Layout) -> Vec<IneqRow> {
        let np = &self.spec;
        let mut rows = Vec::new();
        for k in 1..=layout.horizon {
            self.walls(layout.x(k), np.wall_offset, &mut rows);
        }
        for tau in 0..layout.period {
            self.walls(
                layout.yt() + tau * layout.p,
                np.reference_wall_offset,
                &mut rows,
            );
        }
        for c in &layout.copies {
            let j = c.owner;
            let theirs_y = layout.copy(j).expect("the output is always copied");
            for tau in 0..layout.period {
                let own = layout.yt() + tau * layout.p;
                rows.push(Self::apart(
                    own,
                    theirs_y + tau * layout.p,
                    np.reference_collision_distance,
                ));
            }
            for k in 1..=layout.horizon {
                let theirs = layout
                    .copy_state(j, k)
                    .expect("the narrow path shares states");
                rows.push(Self::apart(layout.x(k), theirs, np.collision_distance));
            }
        }
        rows
    }
}

/// The solver's pieces for a narrow-path scenario (SI units throughout: every quantity is
/// of order one).
pub fn setup(s: &Scenario) -> Setup<DoubleIntegrator, 4, 2> {
    let ModelSpec::DoubleIntegrator {
        integrator: integ,
        substeps,
    } = s.model
    else {
        panic!("the narrow path needs the double-integrator model (validated scenarios only)")
    };
    let TaskSpec::NarrowPath(np) = &s.task else {
        panic!("the narrow-path kind needs the narrow_path task (validated scenarios only)")
    };
    // The plain case throughout: the authors apply the drop-curvature rule to satellites
    // and quadrotors only.
    let spec = si_spec(
        s,
        [
            &np.reference_state_min,
            &np.reference_state_max,
            &np.reference_input_min,
            &np.reference_input_max,
            &np.reference_output_min,
            &np.reference_output_max,
        ],
        vec![0, 1],
    );
    let goals = s
        .agents
        .iter()
        .map(|a| {
            let g = a
                .goal
                .as_deref()
                .expect("validated: every agent has a goal");
            (a.id, ([g[0], g[1]], a.weight.unwrap_or(1.0)))
        })
        .collect();
    Setup {
        kind: "narrow_path",
        model: Sampled {
            model: DoubleIntegrator,
            h: s.sampling_time,
            integrator: integrator(integ),
            substeps: substeps as usize,
            scaling: Scaling::identity(),
        },
        spec,
        task: Arc::new(NarrowPath {
            spec: np.clone(),
            goals,
        }),
        settings: settings(s),
        phases: Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The rows' derivatives (hyper-dual) against central differences.
    #[test]
    fn wall_and_collision_rows_have_exact_derivatives_works() {
        let np = NarrowPath {
            spec: NarrowPathSpec {
                wall_half_length: 12.0,
                wall_offset: 1.2,
                reference_wall_offset: 1.15,
                wall_exponent: 8,
                collision_distance: 0.5,
                reference_collision_distance: 0.51,
                huber_delta: 0.01,
                weight: 1000.0,
                reference_state_min: vec![-25.05, -25.05, -0.95, -0.95],
                reference_state_max: vec![25.05, 25.05, 0.95, 0.95],
                reference_input_min: vec![-0.2; 2],
                reference_input_max: vec![0.2; 2],
                reference_output_min: vec![-25.0; 2],
                reference_output_max: vec![25.0; 2],
            },
            goals: [(1, ([20.0, 0.0], 2.0)), (2, ([-20.0, 0.0], 1.0))].into(),
        };
        let z = [3.0, 0.1, 2.5, -0.2];
        let rows = [
            IneqRow {
                vars: vec![0, 1],
                f: np.wall(1.2),
                lo: 1.0,
                hi: f64::INFINITY,
            },
            NarrowPath::apart(0, 2, 0.5),
        ];
        for row in &rows {
            let (_, grad, _) = row.derivatives(&z, false);
            for (a, &i) in row.vars.iter().enumerate() {
                let h = 1e-6;
                let (mut zp, mut zm) = (z, z);
                zp[i] += h;
                zm[i] -= h;
                let fd = (row.value(&zp) - row.value(&zm)) / (2.0 * h);
                assert!(
                    (grad[a] - fd).abs() <= 1e-7 * (1.0 + fd.abs()),
                    "{a}: {} vs {fd}",
                    grad[a]
                );
            }
        }
        // Outside both walls at the pathway's middle, inside the lower one below it.
        assert!(rows[0].value(&[0.0, 0.1, 0.0, 0.0]) >= 1.0);
        assert!(np.wall(-1.2)(&[HyperDual64::from_re(0.0), HyperDual64::from_re(-0.5)]).re < 1.0);
    }
}
