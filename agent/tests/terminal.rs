//! The quadrotors' terminal ingredients, as cached in `scenarios/quadrotors.terminal.json`
//! by `launcher terminal-design`: still designed from the current inputs, and valid for
//! the nonlinear model on sampled references (decrease along the terminal controller by
//! at least the stage cost, constraints held in the terminal set).

// Index loops mirror the stage-wise math of the checks.
#![allow(clippy::needless_range_loop)]

use dyncoop_agent::kinds::quadrotors::{CachedTerminal, TerminalInputs};
use dyncoop_dynamics::Integrator;
use nalgebra::{DVector, SVector};

fn cached() -> CachedTerminal {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../scenarios/quadrotors.terminal.json"
    );
    let text = std::fs::read_to_string(path).unwrap();
    serde_json::from_str(&text).unwrap()
}

/// A deterministic generator, so the samples are the same on every run.
struct Lcg(u64);
impl Lcg {
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        lo + (hi - lo) * ((self.0 >> 11) as f64 / (1u64 << 53) as f64)
    }
}

fn close(a: &serde_json::Value, b: &serde_json::Value) -> bool {
    use serde_json::Value::*;
    match (a, b) {
        (Number(x), Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            (x - y).abs() <= 1e-14 * x.abs().max(y.abs())
        }
        (Array(x), Array(y)) => x.len() == y.len() && x.iter().zip(y).all(|(a, b)| close(a, b)),
        (Object(x), Object(y)) => {
            x.len() == y.len() && x.iter().all(|(k, v)| y.get(k).is_some_and(|w| close(v, w)))
        }
        _ => a == b,
    }
}

/// The cache was computed from what the code defines now; otherwise run
/// `launcher terminal-design` again (see docs/terminal.md).
#[test]
fn cached_terminal_design_is_current_works() {
    let now = serde_json::to_value(TerminalInputs::paper()).unwrap();
    let cached = serde_json::to_value(cached().inputs).unwrap();
    assert!(
        close(&now, &cached),
        "scenarios/quadrotors.terminal.json is stale: its inputs {cached} differ from {now}"
    );
}

/// The Jacobian of the sampled model about any reference is `A(θ(r))`, `B`: the LPV
/// family the design covers (exact up to round-off).
#[test]
fn quadrotor_jacobians_are_the_lpv_family_works() {
    let inputs = TerminalInputs::paper();
    let lpv = inputs.lpv();
    let mut g = Lcg(7);
    for _ in 0..50 {
        let x: Vec<f64> = (0..10)
            .map(|k| match k {
                3 | 4 => g.uniform(-0.75, 0.75),
                _ => g.uniform(-1.0, 1.0),
            })
            .collect();
        let u = [
            g.uniform(-0.3, 0.3),
            g.uniform(-0.3, 0.3),
            g.uniform(0.05, 19.5),
        ];
        let (a, b) = inputs.jacobians(&x, &u);
        let theta = TerminalInputs::theta_of(&x);
        assert!((a - lpv.a_of(&theta)).amax() < 1e-12);
        assert!((b - &lpv.b).amax() < 1e-15);
    }
}

/// On 2000 sampled references (tilt within the references' 0.75 rad, the rest within the
/// tightened boxes, the next reference state admissible too) and states on the terminal
/// set's boundary and halfway inside: `V_f(x⁺ − r⁺) − V_f(x − r) ≤ −ℓ(x − r, κ − u_r)` for
/// the nonlinear model, and the state and input constraints hold.
#[test]
fn terminal_cost_decreases_and_set_respects_constraints_works() {
    let c = cached();
    let (inputs, term) = (&c.inputs, &c.terminal);
    assert!(term.alpha > 0.0, "empty terminal set");
    let model = inputs.model;
    let mut g = Lcg(42);
    let (mut worst_margin, mut worst_violation, mut checked) = (f64::INFINITY, 0.0f64, 0);
    while checked < 2000 {
        let xr: Vec<f64> = (0..10)
            .map(|k| g.uniform(-inputs.xt_max[k], inputs.xt_max[k]))
            .collect();
        let ur: Vec<f64> = (0..3)
            .map(|k| g.uniform(inputs.ut_min[k], inputs.ut_max[k]))
            .collect();
        let step = |x: &[f64], u: &[f64]| -> Vec<f64> {
            let next = Integrator::Euler.step(
                &model,
                &SVector::<f64, 10>::from_column_slice(x),
                &SVector::<f64, 3>::from_column_slice(u),
                inputs.h,
                1,
            );
            next.as_slice().to_vec()
        };
        let xr_next = step(&xr, &ur);
        if (0..10).any(|k| xr_next[k].abs() > inputs.xt_max[k]) {
            continue; // not a reference: its successor leaves the admissible set
        }
        let (theta, theta_next) = (
            TerminalInputs::theta_of(&xr),
            TerminalInputs::theta_of(&xr_next),
        );
        let (p, k) = (term.p_of(&theta), term.k_of(&theta));
        let p_next = term.p_of(&theta_next);
        let x_half = term.x_of(&theta).cholesky().unwrap().l();
        let w = DVector::from_fn(10, |_, _| g.uniform(-1.0, 1.0));
        for scale in [1.0, 0.5] {
            // δᵀPδ = scale²·α.
            let delta = &x_half * &w * (scale * term.alpha.sqrt() / w.norm());
            let du = &k * &delta;
            let x: Vec<f64> = (0..10).map(|i| xr[i] + delta[i]).collect();
            let u: Vec<f64> = (0..3).map(|i| ur[i] + du[i]).collect();
            for i in 0..10 {
                worst_violation = worst_violation.max(x[i].abs() - inputs.x_max[i]);
            }
            for i in 0..3 {
                worst_violation = worst_violation
                    .max(u[i] - inputs.u_max[i])
                    .max(inputs.u_min[i] - u[i]);
            }
            let e_next = DVector::from_fn(10, |i, _| step(&x, &u)[i] - xr_next[i]);
            let vf = delta.dot(&(&p * &delta));
            let vf_next = e_next.dot(&(&p_next * &e_next));
            let stage: f64 = (0..10)
                .map(|i| inputs.q[i] * delta[i] * delta[i])
                .sum::<f64>()
                + (0..3).map(|i| inputs.r[i] * du[i] * du[i]).sum::<f64>();
            // Relative margin of the decrease condition: ≥ 0 where it holds.
            worst_margin = worst_margin.min((vf - vf_next - stage) / vf);
        }
        checked += 1;
    }
    eprintln!(
        "alpha {:e}: decrease margin (relative to V_f) {worst_margin:e}, worst constraint {worst_violation:e}",
        term.alpha
    );
    assert!(
        worst_margin >= 0.0,
        "V_f does not decrease by the stage cost: {worst_margin:e}"
    );
    assert!(
        worst_violation <= 1e-12,
        "a constraint is violated by {worst_violation:e}"
    );
}

/// The design LMI holds at every pair of grid points (to the interior-point solver's
/// accuracy, 1e-7 on matrices whose entries are of order one).
#[test]
fn design_lmis_hold_on_the_grid_works() {
    let c = cached();
    let (q_eps, r) = c.inputs.weights();
    let lpv = c.inputs.lpv();
    let grid = c.inputs.grid_points();
    let mut worst = f64::INFINITY;
    for th in &grid {
        for th_next in &grid {
            worst = worst.min(c.terminal.lmi_min_eigenvalue(&lpv, &q_eps, &r, th, th_next));
        }
    }
    eprintln!("smallest LMI eigenvalue on the grid: {worst:e}");
    assert!(worst >= -1e-7, "an LMI is violated: {worst:e}");
}
