//! Scenario files: what a run computes. Parsed with `deny_unknown_fields`, then checked by
//! [`Scenario::validate`], whose errors name the offending field. All quantities are SI.

use crate::AgentId;
use serde::{Deserialize, Serialize};
use std::collections::BTreeSet;
use std::path::Path;

/// A bad scenario: which file, which field, what is wrong.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// The file could not be read.
    #[error("{file}: cannot read: {error}")]
    Io {
        /// Path of the scenario file.
        file: String,
        /// Underlying error (in the message, not a `source`: an error chain printed in
        /// full would repeat it).
        error: std::io::Error,
    },
    /// Not valid TOML, or a field of the wrong type, unknown or missing.
    #[error("{file}: {message}")]
    Parse {
        /// Path of the scenario file.
        file: String,
        /// The parser's message (names the field and line).
        message: String,
    },
    /// Parsed, but a value is not acceptable.
    #[error("{file}: field `{field}`: {message}")]
    Invalid {
        /// Path of the scenario file.
        file: String,
        /// Dotted path of the field, e.g. `mpc.horizon` or `agents[2].x0`.
        field: String,
        /// What is wrong with it.
        message: String,
    },
}

/// One-step integration scheme (mirrors `dyncoop_dynamics::Integrator`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum IntegratorKind {
    /// Classic fourth-order Runge–Kutta.
    #[default]
    Rk4,
    /// Forward Euler.
    Euler,
}

/// A complete scenario.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Name used for the run folder.
    pub name: String,
    /// Number of closed-loop MPC steps.
    pub steps: u32,
    /// Sampling period `h`, s.
    pub sampling_time: f64,
    /// The vehicle model the agents predict with.
    pub model: ModelSpec,
    /// The true plant's integrator.
    #[serde(default)]
    pub plant: PlantSpec,
    /// Horizon, period and the d-SQP/ADMM iteration scheme.
    pub mpc: MpcSpec,
    /// Stage-cost and change-penalty weights.
    pub cost: CostSpec,
    /// State and input bounds.
    pub constraints: ConstraintSpec,
    /// The cooperative task.
    pub task: TaskSpec,
    /// The vehicles.
    pub agents: Vec<AgentSpec>,
    /// Undirected communication graph, as pairs of agent ids.
    pub edges: Vec<[AgentId; 2]>,
    /// Scripted events.
    #[serde(default)]
    pub events: Vec<EventSpec>,
    /// Process runtime settings.
    #[serde(default)]
    pub runtime: RuntimeSpec,
}

/// Vehicle model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ModelSpec {
    /// Planar satellite in polar coordinates, state `[r, θ, v_r, ω]`, input `[F_r, F_θ]`.
    Satellite {
        /// Gravitational parameter μ, m³/s².
        mu: f64,
        /// Mass, kg.
        mass: f64,
        /// Prediction integrator.
        #[serde(default)]
        integrator: IntegratorKind,
        /// Integrator sub-steps per sampling period in the prediction model.
        #[serde(default = "one")]
        substeps: u32,
    },
    /// Planar double integrator, state `[p_x, p_y, v_x, v_y]`, input `[a_x, a_y]`. With
    /// forward Euler over `h` (the authors' model) `p⁺ = p + h v`, `v⁺ = v + h u`.
    DoubleIntegrator {
        /// Prediction integrator.
        #[serde(default = "euler")]
        integrator: IntegratorKind,
        /// Integrator sub-steps per sampling period in the prediction model.
        #[serde(default = "one")]
        substeps: u32,
    },
    /// The paper's 10-state quadrotor with inner attitude loops (the authors' constants),
    /// state `[z₁, z₂, z₃, θ, φ, v₁, v₂, v₃, ω_θ, ω_φ]`, input `[u_θ, u_φ, u_T]`.
    Quadrotor {
        /// Prediction integrator.
        #[serde(default = "euler")]
        integrator: IntegratorKind,
        /// Integrator sub-steps per sampling period in the prediction model.
        #[serde(default = "one")]
        substeps: u32,
    },
}

fn euler() -> IntegratorKind {
    IntegratorKind::Euler
}

fn one() -> u32 {
    1
}

/// The true plant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantSpec {
    /// Integrator of the true dynamics.
    #[serde(default)]
    pub integrator: IntegratorKind,
    /// Sub-steps per sampling period; more than the model's makes the plant finer.
    #[serde(default = "default_plant_substeps")]
    pub substeps: u32,
}

fn default_plant_substeps() -> u32 {
    10
}

impl Default for PlantSpec {
    fn default() -> Self {
        Self {
            integrator: IntegratorKind::Rk4,
            substeps: default_plant_substeps(),
        }
    }
}

/// Horizon and iteration scheme.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MpcSpec {
    /// Prediction horizon `N`, steps.
    pub horizon: u32,
    /// Period `T` of the artificial reference, steps.
    pub period: u32,
    /// Outer (SQP) iterations `L` per step.
    pub sqp_iterations: u32,
    /// Inner (ADMM) iterations `K` per outer iteration.
    pub admm_iterations: u32,
    /// ADMM penalty `ρ` (in the solver's internal units).
    pub admm_penalty: f64,
    /// QP backend of the local problems: `"active-set"` (default; warm-started, falls back
    /// to Clarabel when it fails) or `"clarabel"` (interior point, the reference).
    #[serde(default)]
    pub qp_backend: QpBackendKind,
}

/// Which QP backend solves the local problems.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum QpBackendKind {
    /// Warm-started active-set method, Clarabel as its fallback.
    #[default]
    ActiveSet,
    /// Clarabel's interior-point method for every QP.
    Clarabel,
}

/// Weights, SI units (the solver rescales them to its internal units).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CostSpec {
    /// Diagonal of `Q` on `x − x_T`, per squared state unit.
    pub state_weights: Vec<f64>,
    /// Diagonal of `R` on `u − u_T`, per squared input unit.
    pub input_weights: Vec<f64>,
    /// `δ` of the change penalty `δ Σ_τ ‖y_T(τ) − y_T^pr(τ)‖²`, per squared output unit.
    pub change_weight: f64,
}

/// Bounds on predicted states and inputs, SI; `inf`/`-inf` for none.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConstraintSpec {
    /// Lower state bounds.
    pub state_min: Vec<f64>,
    /// Upper state bounds.
    pub state_max: Vec<f64>,
    /// Lower input bounds.
    pub input_min: Vec<f64>,
    /// Upper input bounds.
    pub input_max: Vec<f64>,
}

/// Cooperative task; it also names the scenario kind (and the model it needs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum TaskSpec {
    /// Satellite constellation: neighbours `i < j` keep `θ_j − θ_i = spacing`.
    /// The reference is the zero-thrust circular orbit of period `T·h`.
    Constellation {
        /// Desired angular spacing between graph neighbours, degrees.
        spacing_deg: f64,
        /// Weight of `W_i = weight · |N_i| Σ_j Σ_τ Δθ_ij(τ)²` (the paper's ½).
        #[serde(default = "half")]
        weight: f64,
    },
    /// Narrow path (Section VI-A): agents swap places through a pathway between two walls
    /// `(x/a)^e + (y ∓ b)^e ≥ 1`, avoiding each other. Every agent needs a `goal`.
    NarrowPath(NarrowPathSpec),
    /// Quadrotors (Section VI-B): fly a common circle with phase offsets, then, after a
    /// `switch_task` event, follow the leader.
    Quadrotors(QuadrotorSpec),
}

/// Parameters of the quadrotor task (the authors' values in `scenarios/quadrotors.toml`).
///
/// Phase 1 (circle): agent `i` (in file order, from 0) tracks
/// `y_T(τ) ≈ c + r·(cos φ_i(t+τ), sin φ_i(t+τ))` with `φ_i(k) = 2π (k mod T)/T + i·Δφ`;
/// radius `r` and centre `c` are its own decision variables, pushed up by
/// `radius_weight·(radius_max − r)` and agreed on along the edges of the leader's star.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QuadrotorSpec {
    /// Hub of the cooperation star: cooperation terms couple it with every other agent
    /// (collision avoidance couples all communication neighbours).
    pub leader: AgentId,
    /// Phase offset `Δφ` between consecutive agents on the circle, degrees.
    pub phase_shift_deg: f64,
    /// Bounds on the circle's radius, m.
    pub radius_min: f64,
    /// Upper radius bound, m (also the reference of the radius reward).
    pub radius_max: f64,
    /// Weight of the radius reward `radius_weight·(radius_max − r)`.
    pub radius_weight: f64,
    /// Weight of the altitude agreement relative to the circle terms.
    pub altitude_weight: f64,
    /// Least distance between predicted positions, m.
    pub collision_distance: f64,
    /// Least distance between reference outputs, m.
    pub reference_collision_distance: f64,
    /// Bounds of the reference states, inputs and outputs (`[task.reference]`).
    pub reference: ReferenceBounds,
    /// The second phase, entered by a `switch_task` event.
    pub flocking: FlockingSpec,
}

/// The quadrotors' second phase: the leader follows a straight path, the others reach
/// consensus with the leader.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlockingSpec {
    /// Prediction horizon `N`.
    pub horizon: u32,
    /// Period `T` of the reference (1: a set point).
    pub period: u32,
    /// Outer (SQP) iterations.
    pub sqp_iterations: u32,
    /// Inner (ADMM) iterations.
    pub admm_iterations: u32,
    /// ADMM penalty.
    pub admm_penalty: f64,
    /// Where the leader's path starts (at the switch), m.
    pub path_start: Vec<f64>,
    /// Where it ends, m.
    pub path_end: Vec<f64>,
    /// Steps from start to end (then the path turns back).
    pub path_steps: u32,
    /// Weights of the followers' agreement with the leader per output component.
    pub consensus_weights: Vec<f64>,
    /// Exponent `e` of the agreement terms `w_c |y_c − y_c,leader|^e` (even; the paper
    /// writes 2, the authors' code uses 4).
    pub consensus_exponent: u32,
}

/// Bounds of an admissible reference: states `x_T`, inputs `u_T`, outputs `y_T`, SI.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReferenceBounds {
    /// Lower bounds of the reference states `x_T` (tighter than the states').
    pub state_min: Vec<f64>,
    /// Upper bounds of the reference states.
    pub state_max: Vec<f64>,
    /// Lower bounds of the reference inputs `u_T`.
    pub input_min: Vec<f64>,
    /// Upper bounds of the reference inputs.
    pub input_max: Vec<f64>,
    /// Lower bounds of the reference output `y_T` (the position).
    pub output_min: Vec<f64>,
    /// Upper bounds of the reference output.
    pub output_max: Vec<f64>,
}

/// Parameters of the narrow-path task (the authors' values in `scenarios/narrow_path.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NarrowPathSpec {
    /// Half-length `a` of the walls along x, m.
    pub wall_half_length: f64,
    /// Offset `b` of the walls' centres from the x-axis on the predicted states, m.
    pub wall_offset: f64,
    /// The (smaller) offset on the reference output: its pathway is narrower, m.
    pub reference_wall_offset: f64,
    /// Even exponent `e` of the walls' superellipses.
    pub wall_exponent: u32,
    /// Least distance between two agents' predicted positions, m.
    pub collision_distance: f64,
    /// Least distance between two agents' reference outputs, m.
    pub reference_collision_distance: f64,
    /// `δ` of the Pseudo-Huber cost `a·δ²(√(1 + ‖y_T − goal‖²/δ²) − 1)`, m.
    pub huber_delta: f64,
    /// Its weight `a`, multiplied by each agent's `weight`.
    pub weight: f64,
    /// Lower bounds of the reference states `x_T` (tighter than the states').
    pub reference_state_min: Vec<f64>,
    /// Upper bounds of the reference states.
    pub reference_state_max: Vec<f64>,
    /// Lower bounds of the reference inputs `u_T`.
    pub reference_input_min: Vec<f64>,
    /// Upper bounds of the reference inputs.
    pub reference_input_max: Vec<f64>,
    /// Lower bounds of the reference output `y_T` (the position).
    pub reference_output_min: Vec<f64>,
    /// Upper bounds of the reference output.
    pub reference_output_max: Vec<f64>,
}

fn half() -> f64 {
    0.5
}

/// One vehicle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentSpec {
    /// Agent id (≥ 1, unique).
    pub id: AgentId,
    /// Initial state, SI.
    pub x0: Vec<f64>,
    /// Where the agent's task takes it (narrow path: the position it must reach), SI.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal: Option<Vec<f64>>,
    /// Factor on the task's cooperation weight for this agent (narrow path; default 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weight: Option<f64>,
}

/// A scripted event at a step boundary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EventSpec {
    /// The step from which the event is in effect.
    pub step: u32,
    /// What happens (`remove` by default).
    #[serde(default)]
    pub kind: EventKind,
    /// Agents leaving the system (e.g. deorbited); `remove` events only.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub remove: Vec<AgentId>,
}

/// What a scripted event does.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EventKind {
    /// Agents leave (`remove` lists them).
    #[default]
    Remove,
    /// Every agent switches to the task's next phase (the quadrotors' flocking).
    SwitchTask,
}

/// Process runtime.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RuntimeSpec {
    /// Longest a process waits for a peer's message before declaring it gone, s.
    #[serde(default = "default_deadline")]
    pub deadline_s: f64,
    /// Longest the plant waits for all inputs of one step (a whole d-SQP/ADMM solve), s.
    #[serde(default = "default_step_timeout")]
    pub step_timeout_s: f64,
}

fn default_step_timeout() -> f64 {
    600.0
}

fn default_deadline() -> f64 {
    30.0
}

impl Default for RuntimeSpec {
    fn default() -> Self {
        Self {
            deadline_s: default_deadline(),
            step_timeout_s: default_step_timeout(),
        }
    }
}

impl ModelSpec {
    /// Number of states.
    pub fn nx(&self) -> usize {
        match self {
            ModelSpec::Satellite { .. } | ModelSpec::DoubleIntegrator { .. } => 4,
            ModelSpec::Quadrotor { .. } => 10,
        }
    }
    /// Number of inputs.
    pub fn nu(&self) -> usize {
        match self {
            ModelSpec::Satellite { .. } | ModelSpec::DoubleIntegrator { .. } => 2,
            ModelSpec::Quadrotor { .. } => 3,
        }
    }
    /// The model's name in scenario files.
    pub fn name(&self) -> &'static str {
        match self {
            ModelSpec::Satellite { .. } => "satellite",
            ModelSpec::DoubleIntegrator { .. } => "double_integrator",
            ModelSpec::Quadrotor { .. } => "quadrotor",
        }
    }
}

impl TaskSpec {
    /// The task's name in scenario files.
    pub fn name(&self) -> &'static str {
        match self {
            TaskSpec::Constellation { .. } => "constellation",
            TaskSpec::NarrowPath(_) => "narrow_path",
            TaskSpec::Quadrotors(_) => "quadrotors",
        }
    }
    /// Number of phases the task goes through (`switch_task` events move to the next).
    pub fn phases(&self) -> usize {
        match self {
            TaskSpec::Quadrotors(_) => 2,
            _ => 1,
        }
    }
    /// The model the task is defined for.
    pub fn model_name(&self) -> &'static str {
        match self {
            TaskSpec::Constellation { .. } => "satellite",
            TaskSpec::NarrowPath(_) => "double_integrator",
            TaskSpec::Quadrotors(_) => "quadrotor",
        }
    }
}

impl Scenario {
    /// Read, parse and validate a scenario file.
    pub fn load(path: &Path) -> Result<Self, ScenarioError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|error| ScenarioError::Io {
            file: file.clone(),
            error,
        })?;
        Self::parse(&text, &file)
    }

    /// Parse and validate scenario text; `file` is used in error messages.
    pub fn parse(text: &str, file: &str) -> Result<Self, ScenarioError> {
        let s: Scenario = toml::from_str(text).map_err(|e| ScenarioError::Parse {
            file: file.to_string(),
            message: shorten(&e.to_string()),
        })?;
        s.validate(file)?;
        Ok(s)
    }

    /// Serialize (for the run folder's resolved copy).
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("scenario serializes")
    }

    /// Check values the types cannot: dimensions, ranges, graph consistency.
    pub fn validate(&self, file: &str) -> Result<(), ScenarioError> {
        let bad = |field: &str, message: String| ScenarioError::Invalid {
            file: file.to_string(),
            field: field.to_string(),
            message,
        };
        self.validate_basics(&bad)?;
        self.validate_model(&bad)?;
        self.validate_mpc_and_cost(&bad)?;
        self.validate_constraints(&bad)?;
        self.validate_task(&bad)?;
        let ids = self.validate_agents(&bad)?;
        self.validate_edges(&ids, &bad)?;
        self.validate_events(&ids, &bad)?;
        seconds(self.runtime.deadline_s, "runtime.deadline_s", &bad)?;
        seconds(self.runtime.step_timeout_s, "runtime.step_timeout_s", &bad)?;
        Ok(())
    }

    /// Name, steps, sampling time.
    fn validate_basics<E>(&self, bad: &impl Fn(&str, String) -> E) -> Result<(), E> {
        // The name becomes a folder name under runs/: no separators, no hidden or
        // parent folders.
        if self.name.trim().is_empty()
            || self.name.contains(['/', '\\'])
            || self.name.starts_with('.')
        {
            return Err(bad(
                "name",
                format!(
                    "{:?} must be non-empty, contain no path separator and not start with '.'",
                    self.name
                ),
            ));
        }
        count(self.steps.into(), MAX_STEPS, "steps", &bad)?;
        positive(self.sampling_time, "sampling_time", &bad)?;
        Ok(())
    }

    /// The model, that it is the task's, and the plant.
    fn validate_model<E>(&self, bad: &impl Fn(&str, String) -> E) -> Result<(), E> {
        match &self.model {
            ModelSpec::Satellite {
                mu, mass, substeps, ..
            } => {
                positive(*mu, "model.mu", &bad)?;
                positive(*mass, "model.mass", &bad)?;
                count((*substeps).into(), MAX_SUBSTEPS, "model.substeps", &bad)?;
            }
            ModelSpec::DoubleIntegrator { substeps, .. }
            | ModelSpec::Quadrotor { substeps, .. } => {
                count((*substeps).into(), MAX_SUBSTEPS, "model.substeps", &bad)?;
            }
        }
        if self.model.name() != self.task.model_name() {
            return Err(bad(
                "model.kind",
                format!(
                    "the {} task needs model kind \"{}\", got \"{}\"",
                    self.task.name(),
                    self.task.model_name(),
                    self.model.name()
                ),
            ));
        }
        count(
            self.plant.substeps.into(),
            MAX_SUBSTEPS,
            "plant.substeps",
            &bad,
        )?;
        Ok(())
    }

    /// Horizon, period, iterations, penalty, weights.
    fn validate_mpc_and_cost<E>(&self, bad: &impl Fn(&str, String) -> E) -> Result<(), E> {
        let (nx, nu) = (self.model.nx(), self.model.nu());
        let m = &self.mpc;
        count(m.horizon.into(), MAX_HORIZON, "mpc.horizon", &bad)?;
        count(m.period.into(), MAX_HORIZON, "mpc.period", &bad)?;
        count(
            m.sqp_iterations.into(),
            MAX_ITERATIONS,
            "mpc.sqp_iterations",
            &bad,
        )?;
        count(
            m.admm_iterations.into(),
            MAX_ITERATIONS,
            "mpc.admm_iterations",
            &bad,
        )?;
        positive(m.admm_penalty, "mpc.admm_penalty", &bad)?;
        dim(&self.cost.state_weights, nx, "cost.state_weights", &bad)?;
        dim(&self.cost.input_weights, nu, "cost.input_weights", &bad)?;
        for (k, w) in self
            .cost
            .state_weights
            .iter()
            .chain(&self.cost.input_weights)
            .enumerate()
        {
            if !(w.is_finite() && *w >= 0.0) {
                let field = if k < nx {
                    "cost.state_weights"
                } else {
                    "cost.input_weights"
                };
                return Err(bad(
                    field,
                    format!("weights must be finite and ≥ 0, got {w}"),
                ));
            }
        }
        if !(self.cost.change_weight.is_finite() && self.cost.change_weight >= 0.0) {
            return Err(bad(
                "cost.change_weight",
                format!("must be finite and ≥ 0, got {}", self.cost.change_weight),
            ));
        }
        Ok(())
    }

    /// State and input bounds.
    fn validate_constraints<E>(&self, bad: &impl Fn(&str, String) -> E) -> Result<(), E> {
        let (nx, nu) = (self.model.nx(), self.model.nu());
        let c = &self.constraints;
        dim(&c.state_min, nx, "constraints.state_min", &bad)?;
        dim(&c.state_max, nx, "constraints.state_max", &bad)?;
        dim(&c.input_min, nu, "constraints.input_min", &bad)?;
        dim(&c.input_max, nu, "constraints.input_max", &bad)?;
        for (lo, hi, name) in [
            (&c.state_min, &c.state_max, "constraints.state_max"),
            (&c.input_min, &c.input_max, "constraints.input_max"),
        ] {
            for k in 0..lo.len() {
                if lo[k].is_nan() || hi[k].is_nan() || lo[k] > hi[k] {
                    return Err(bad(
                        name,
                        format!("entry {k}: bound interval [{}, {}] is empty", lo[k], hi[k]),
                    ));
                }
            }
        }
        Ok(())
    }

    /// The task's own fields.
    fn validate_task<E>(&self, bad: &impl Fn(&str, String) -> E) -> Result<(), E> {
        let (nx, nu) = (self.model.nx(), self.model.nu());
        let m = &self.mpc;
        match &self.task {
            TaskSpec::Constellation {
                spacing_deg,
                weight,
            } => {
                if !spacing_deg.is_finite() {
                    return Err(bad("task.spacing_deg", "must be finite".into()));
                }
                if !(weight.is_finite() && *weight >= 0.0) {
                    return Err(bad(
                        "task.weight",
                        format!("must be finite and ≥ 0, got {weight}"),
                    ));
                }
                if m.period > m.horizon {
                    return Err(bad("mpc.period", format!("T = {} exceeds the horizon N = {}: the constellation needs N ≥ T so that the prediction tracks every point of the periodic reference", m.period, m.horizon)));
                }
            }
            TaskSpec::NarrowPath(np) => np.validate(nx, nu, &bad)?,
            TaskSpec::Quadrotors(q) => {
                q.validate(nx, nu, &bad)?;
                if !self.agent_ids().contains(&q.leader) {
                    return Err(bad(
                        "task.leader",
                        format!("agent {} is not in the scenario", q.leader),
                    ));
                }
            }
        }
        Ok(())
    }

    /// Ids, initial states inside the bounds, task parameters; returns the ids.
    fn validate_agents<E>(&self, bad: &impl Fn(&str, String) -> E) -> Result<BTreeSet<AgentId>, E> {
        let nx = self.model.nx();
        let c = &self.constraints;
        if self.agents.is_empty() {
            return Err(bad("agents", "at least one agent is needed".into()));
        }
        let mut ids = BTreeSet::new();
        for (k, a) in self.agents.iter().enumerate() {
            if a.id == 0 {
                return Err(bad(
                    &format!("agents[{k}].id"),
                    "ids start at 1 (0 is the launcher's)".into(),
                ));
            }
            if !ids.insert(a.id) {
                return Err(bad(
                    &format!("agents[{k}].id"),
                    format!("duplicate agent id {}", a.id),
                ));
            }
            dim(&a.x0, nx, &format!("agents[{k}].x0"), &bad)?;
            if a.x0.iter().any(|v| !v.is_finite()) {
                return Err(bad(&format!("agents[{k}].x0"), "must be finite".into()));
            }
            self.validate_agent_task(k, a, &bad)?;
            for i in 0..nx {
                if a.x0[i] < c.state_min[i] || a.x0[i] > c.state_max[i] {
                    return Err(bad(
                        &format!("agents[{k}].x0"),
                        format!(
                            "entry {i} = {} outside [{}, {}] of constraints",
                            a.x0[i], c.state_min[i], c.state_max[i]
                        ),
                    ));
                }
            }
        }
        Ok(ids)
    }

    /// Edges between known agents, no self-loops or duplicates.
    fn validate_edges<E>(
        &self,
        ids: &BTreeSet<AgentId>,
        bad: &impl Fn(&str, String) -> E,
    ) -> Result<(), E> {
        let mut seen = BTreeSet::new();
        for (k, e) in self.edges.iter().enumerate() {
            for end in e {
                if !ids.contains(end) {
                    return Err(bad(&format!("edges[{k}]"), format!("unknown agent {end}")));
                }
            }
            if e[0] == e[1] {
                return Err(bad(
                    &format!("edges[{k}]"),
                    format!("self-loop at agent {}", e[0]),
                ));
            }
            if !seen.insert((e[0].min(e[1]), e[0].max(e[1]))) {
                return Err(bad(
                    &format!("edges[{k}]"),
                    format!("duplicate edge {}-{}", e[0], e[1]),
                ));
            }
        }
        Ok(())
    }

    /// Events inside the run, in order, removing known agents once, not all of them.
    fn validate_events<E>(
        &self,
        ids: &BTreeSet<AgentId>,
        bad: &impl Fn(&str, String) -> E,
    ) -> Result<(), E> {
        let mut last = 0;
        let mut removed = BTreeSet::new();
        let mut switches = 0;
        for (k, ev) in self.events.iter().enumerate() {
            if ev.step == 0 || ev.step >= self.steps {
                return Err(bad(
                    &format!("events[{k}].step"),
                    format!("{} is not inside the run (1..{})", ev.step, self.steps),
                ));
            }
            // One event per step: the plant holds a step for its scripted event, and one
            // `remove` lists every agent leaving then.
            if ev.step <= last {
                return Err(bad(
                    &format!("events[{k}].step"),
                    format!(
                        "events must be in increasing step order, one per step (step {} follows step {last}; one event can remove several agents)",
                        ev.step
                    ),
                ));
            }
            last = ev.step;
            if ev.kind == EventKind::SwitchTask {
                self.validate_switch(k, ev, &mut switches, &bad)?;
                continue;
            }
            if ev.remove.is_empty() {
                return Err(bad(&format!("events[{k}].remove"), "names no agent".into()));
            }
            for a in &ev.remove {
                if !ids.contains(a) {
                    return Err(bad(
                        &format!("events[{k}].remove"),
                        format!("unknown agent {a}"),
                    ));
                }
                if !removed.insert(*a) {
                    return Err(bad(
                        &format!("events[{k}].remove"),
                        format!("agent {a} is already removed"),
                    ));
                }
            }
        }
        if removed.len() == ids.len() {
            return Err(bad("events", "the events remove every agent".into()));
        }
        Ok(())
    }

    /// A `switch_task` event: the task has one more phase, and it lists no agents.
    fn validate_switch<E>(
        &self,
        k: usize,
        ev: &EventSpec,
        switches: &mut usize,
        bad: &impl Fn(&str, String) -> E,
    ) -> Result<(), E> {
        if !ev.remove.is_empty() {
            return Err(bad(
                &format!("events[{k}].remove"),
                "a switch_task event removes no agents".into(),
            ));
        }
        *switches += 1;
        if *switches > self.task.phases() - 1 {
            return Err(bad(
                &format!("events[{k}].kind"),
                format!(
                    "the {} task has {} phase(s): no phase to switch to",
                    self.task.name(),
                    self.task.phases()
                ),
            ));
        }
        Ok(())
    }

    /// An agent's task parameters (`goal`, `weight`): required by the narrow path,
    /// meaningless (so rejected) elsewhere.
    fn validate_agent_task<E>(
        &self,
        k: usize,
        a: &AgentSpec,
        bad: &impl Fn(&str, String) -> E,
    ) -> Result<(), E> {
        match &self.task {
            TaskSpec::NarrowPath(_) => {
                let Some(goal) = &a.goal else {
                    return Err(bad(
                        &format!("agents[{k}].goal"),
                        "the narrow path needs every agent's goal position [x, y]".into(),
                    ));
                };
                dim(goal, 2, &format!("agents[{k}].goal"), bad)?;
                if goal.iter().any(|v| !v.is_finite()) {
                    return Err(bad(&format!("agents[{k}].goal"), "must be finite".into()));
                }
                if let Some(w) = a.weight {
                    if !(w.is_finite() && w >= 0.0) {
                        return Err(bad(
                            &format!("agents[{k}].weight"),
                            format!("must be finite and ≥ 0, got {w}"),
                        ));
                    }
                }
            }
            TaskSpec::Constellation { .. } | TaskSpec::Quadrotors(_) => {
                for (field, set) in [("goal", a.goal.is_some()), ("weight", a.weight.is_some())] {
                    if set {
                        return Err(bad(
                            &format!("agents[{k}].{field}"),
                            format!(
                                "the {} task has no per-agent goal or weight",
                                self.task.name()
                            ),
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    /// The phase a `switch_task` event at step `t` switches to (the events' order numbers
    /// the phases from 1).
    pub fn phase_switch_at(&self, t: u32) -> Option<u32> {
        self.events
            .iter()
            .filter(|e| e.kind == EventKind::SwitchTask)
            .position(|e| e.step == t)
            .map(|k| k as u32 + 1)
    }

    /// The most neighbours an agent has in any topology the scripted events produce.
    pub fn max_degree(&self) -> usize {
        let mut alive: BTreeSet<AgentId> = self.agent_ids().into_iter().collect();
        let degree = |alive: &BTreeSet<AgentId>| {
            self.topology(alive)
                .iter()
                .map(|(_, n)| n.len())
                .max()
                .unwrap_or(0)
        };
        let mut most = degree(&alive);
        for ev in &self.events {
            for a in &ev.remove {
                alive.remove(a);
            }
            most = most.max(degree(&alive));
        }
        most
    }

    /// Agent ids in file order.
    pub fn agent_ids(&self) -> Vec<AgentId> {
        self.agents.iter().map(|a| a.id).collect()
    }

    /// The graph among `alive` agents. Removing an agent from a chain reconnects its two
    /// chain neighbours (the paper's deorbit: 1-2-3-4-5 becomes 1-3-5); in general an edge
    /// `(a, b)` is present when `a` and `b` are alive and connected in the original graph by a
    /// path whose inner vertices are all removed.
    pub fn topology(&self, alive: &BTreeSet<AgentId>) -> Vec<(AgentId, Vec<AgentId>)> {
        let mut out = Vec::new();
        for &a in alive {
            // Breadth-first search from `a` through removed vertices only.
            let mut nbrs = BTreeSet::new();
            let mut stack = vec![a];
            let mut visited = BTreeSet::from([a]);
            while let Some(v) = stack.pop() {
                for e in &self.edges {
                    let w = if e[0] == v {
                        e[1]
                    } else if e[1] == v {
                        e[0]
                    } else {
                        continue;
                    };
                    if !visited.insert(w) {
                        continue;
                    }
                    if alive.contains(&w) {
                        nbrs.insert(w);
                    } else {
                        stack.push(w);
                    }
                }
            }
            out.push((a, nbrs.into_iter().collect()));
        }
        out
    }
}

impl NarrowPathSpec {
    fn validate<E>(&self, nx: usize, nu: usize, bad: &impl Fn(&str, String) -> E) -> Result<(), E> {
        positive(self.wall_half_length, "task.wall_half_length", bad)?;
        positive(self.wall_offset, "task.wall_offset", bad)?;
        positive(
            self.reference_wall_offset,
            "task.reference_wall_offset",
            bad,
        )?;
        if self.wall_exponent < 2
            || !self.wall_exponent.is_multiple_of(2)
            || self.wall_exponent > 64
        {
            return Err(bad(
                "task.wall_exponent",
                format!(
                    "must be an even number from 2 to 64, got {}",
                    self.wall_exponent
                ),
            ));
        }
        positive(self.collision_distance, "task.collision_distance", bad)?;
        positive(
            self.reference_collision_distance,
            "task.reference_collision_distance",
            bad,
        )?;
        positive(self.huber_delta, "task.huber_delta", bad)?;
        if !(self.weight.is_finite() && self.weight >= 0.0) {
            return Err(bad(
                "task.weight",
                format!("must be finite and ≥ 0, got {}", self.weight),
            ));
        }
        bounds(
            [
                (&self.reference_state_min, &self.reference_state_max, nx),
                (&self.reference_input_min, &self.reference_input_max, nu),
                (&self.reference_output_min, &self.reference_output_max, 2),
            ],
            "task.reference_",
            bad,
        )?;
        Ok(())
    }
}

impl ReferenceBounds {
    fn validate<E>(
        &self,
        nx: usize,
        nu: usize,
        p: usize,
        bad: &impl Fn(&str, String) -> E,
    ) -> Result<(), E> {
        bounds(
            [
                (&self.state_min, &self.state_max, nx),
                (&self.input_min, &self.input_max, nu),
                (&self.output_min, &self.output_max, p),
            ],
            "task.reference.",
            bad,
        )
    }
}

impl QuadrotorSpec {
    fn validate<E>(&self, nx: usize, nu: usize, bad: &impl Fn(&str, String) -> E) -> Result<(), E> {
        if !self.phase_shift_deg.is_finite() {
            return Err(bad("task.phase_shift_deg", "must be finite".into()));
        }
        positive(self.radius_min, "task.radius_min", bad)?;
        positive(self.radius_max, "task.radius_max", bad)?;
        if self.radius_min > self.radius_max {
            return Err(bad(
                "task.radius_max",
                format!("below radius_min = {}", self.radius_min),
            ));
        }
        for (v, name) in [
            (self.radius_weight, "task.radius_weight"),
            (self.altitude_weight, "task.altitude_weight"),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(name, format!("must be finite and ≥ 0, got {v}")));
            }
        }
        positive(self.collision_distance, "task.collision_distance", bad)?;
        positive(
            self.reference_collision_distance,
            "task.reference_collision_distance",
            bad,
        )?;
        self.reference.validate(nx, nu, 3, bad)?;
        let f = &self.flocking;
        count(f.horizon.into(), MAX_HORIZON, "task.flocking.horizon", &bad)?;
        count(f.period.into(), MAX_HORIZON, "task.flocking.period", &bad)?;
        count(
            f.sqp_iterations.into(),
            MAX_ITERATIONS,
            "task.flocking.sqp_iterations",
            &bad,
        )?;
        count(
            f.admm_iterations.into(),
            MAX_ITERATIONS,
            "task.flocking.admm_iterations",
            &bad,
        )?;
        positive(f.admm_penalty, "task.flocking.admm_penalty", bad)?;
        count(
            f.path_steps.into(),
            MAX_STEPS,
            "task.flocking.path_steps",
            &bad,
        )?;
        for (v, name) in [
            (&f.path_start, "task.flocking.path_start"),
            (&f.path_end, "task.flocking.path_end"),
            (&f.consensus_weights, "task.flocking.consensus_weights"),
        ] {
            dim(v, 3, name, bad)?;
            if v.iter().any(|x| !x.is_finite()) {
                return Err(bad(name, "must be finite".into()));
            }
        }
        if f.consensus_weights.iter().any(|w| *w < 0.0) {
            return Err(bad("task.flocking.consensus_weights", "must be ≥ 0".into()));
        }
        let e = f.consensus_exponent;
        if e < 2 || !e.is_multiple_of(2) || e > 8 {
            return Err(bad(
                "task.flocking.consensus_exponent",
                format!("must be 2, 4, 6 or 8, got {e}"),
            ));
        }
        Ok(())
    }
}

/// Pairs of lower and upper bounds of the given lengths, named `{prefix}state_min` and so
/// on, with non-empty intervals.
fn bounds<E>(
    pairs: [(&Vec<f64>, &Vec<f64>, usize); 3],
    prefix: &str,
    bad: &impl Fn(&str, String) -> E,
) -> Result<(), E> {
    for ((lo, hi, n), what) in pairs.into_iter().zip(["state", "input", "output"]) {
        dim(lo, n, &format!("{prefix}{what}_min"), bad)?;
        dim(hi, n, &format!("{prefix}{what}_max"), bad)?;
        for k in 0..n {
            if lo[k].is_nan() || hi[k].is_nan() || lo[k] > hi[k] {
                return Err(bad(
                    &format!("{prefix}{what}_max"),
                    format!("entry {k}: bound interval [{}, {}] is empty", lo[k], hi[k]),
                ));
            }
        }
    }
    Ok(())
}

/// The parser quotes the offending line; a line of megabytes (a huge string value) must
/// not be echoed whole. Each line of the message is cut to [`MAX_MESSAGE_LINE`] characters.
fn shorten(message: &str) -> String {
    message
        .lines()
        .map(|l| {
            let n = l.chars().count();
            if n <= MAX_MESSAGE_LINE {
                l.to_string()
            } else {
                let head: String = l.chars().take(MAX_MESSAGE_LINE).collect();
                format!("{head}… ({} more characters)", n - MAX_MESSAGE_LINE)
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// Longest line of a parse error message, characters.
const MAX_MESSAGE_LINE: usize = 200;

/// Limits on sizes that pass as numbers but cannot run: a horizon of 1e9 aborts on
/// allocation, 4e9 substeps never finish a step.
pub const MAX_STEPS: u64 = 10_000_000;
/// Largest `model.substeps` and `plant.substeps`.
pub const MAX_SUBSTEPS: u64 = 10_000;
/// Largest `mpc.horizon` and `mpc.period`.
pub const MAX_HORIZON: u64 = 10_000;
/// Largest `mpc.sqp_iterations` and `mpc.admm_iterations`.
pub const MAX_ITERATIONS: u64 = 100_000;
/// Longest timeout, s (about 11.6 days; far longer ones overflow a `Duration`).
pub const MAX_SECONDS: f64 = 1e6;

/// A count from 1 to `hi`.
fn count<E>(v: u64, hi: u64, field: &str, bad: &impl Fn(&str, String) -> E) -> Result<(), E> {
    if v < 1 {
        Err(bad(field, format!("must be at least 1, got {v}")))
    } else if v > hi {
        Err(bad(field, format!("must be at most {hi}, got {v}")))
    } else {
        Ok(())
    }
}

fn seconds<E>(v: f64, field: &str, bad: &impl Fn(&str, String) -> E) -> Result<(), E> {
    positive(v, field, bad)?;
    if v > MAX_SECONDS {
        return Err(bad(
            field,
            format!("must be at most {MAX_SECONDS:e} s, got {v:e}"),
        ));
    }
    Ok(())
}

fn positive<E>(v: f64, field: &str, bad: &impl Fn(&str, String) -> E) -> Result<(), E> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(bad(field, format!("must be a positive number, got {v}")))
    }
}

fn dim<E>(v: &[f64], n: usize, field: &str, bad: &impl Fn(&str, String) -> E) -> Result<(), E> {
    if v.len() == n {
        Ok(())
    } else {
        Err(bad(
            field,
            format!("has {} entries, the model needs {n}", v.len()),
        ))
    }
}
