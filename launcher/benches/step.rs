//! Benchmarks of the solver core on the paper's constellation:
//! - `local_qp/*`: one agent's QP (agent 3, two neighbours) at t = 0 — Clarabel and the
//!   active-set backend, setup plus
//!   solve (once per outer iteration), and `update_q` plus solve (every ADMM iteration);
//! - `mpc_step/*`: one closed-loop step of all five agents in-process (threads), for the
//!   short (N = T = 47) and the paper's (N = 141) horizon.
//!
//! - `qp_replay/*`: every QP call one agent made in steps 1–10 of the paper's closed loop
//!   (recorded first, including the working-set shift at each step start), replayed
//!   single-threaded through a fresh default backend: the QP path's cost per agent and MPC
//!   step, free of the scheduling of five agents on two cores. Step 0 (cold) is replayed
//!   untimed first, so the penalty and working set are those of the run.
//!
//! - `outer_iteration/*`: what each outer (SQP) iteration does before its QPs, for the
//!   same agent with non-zero equality multipliers: the complete linearization (with all
//!   of the constraint curvature), and the whole QP construction (the linearization
//!   without the off-diagonal curvature the convexification does not ask for,
//!   convexification, assembly).
//!
//! `cargo bench -p dyncoop-launcher`; the full step takes ~10 s a sample, so it runs ten.

use criterion::{criterion_group, criterion_main, BatchSize, Criterion};
use dyncoop_agent::active_set::{ActiveSetQp, ActiveSetWithFallback};
use dyncoop_agent::convexify::Convexifier;
use dyncoop_agent::kinds::{satellites, synced_candidates};
use dyncoop_agent::qp::{ClarabelQp, QpBackend};
use dyncoop_agent::solver::outer_qp;
use dyncoop_agent::team::Team;
use dyncoop_dynamics::Satellite;
use dyncoop_protocol::Scenario;
use nalgebra::SVector;
use std::path::Path;
use std::time::{Duration, Instant};

fn scenario(name: &str) -> Scenario {
    Scenario::load(
        &Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../scenarios")
            .join(name),
    )
    .unwrap()
}

fn team(s: &Scenario) -> (Team<Satellite, 4, 2>, Vec<SVector<f64, 4>>) {
    let setup = satellites::setup(s);
    (
        Team::new(setup.solvers(s, 0), Duration::from_secs(300)),
        setup.initial_states(s),
    )
}

fn local_qp(c: &mut Criterion) {
    let s = scenario("satellites.toml");
    let (team, x0) = team(&s);
    let agent = &team.solvers[2];
    let x = x0[2];
    let nlp = agent.nlp(0, &x);
    // Copies at the neighbours' candidate outputs, as after the plan exchange.
    let w = synced_candidates(&team.solvers, &x0).swap_remove(2);
    let lambda = vec![0.0; nlp.m_eq()];
    let (data, _) = outer_qp(
        &nlp,
        &w,
        &lambda,
        &[],
        &mut Convexifier::default(),
        s.mpc.admm_penalty,
        true,
    );
    let mut g = c.benchmark_group("local_qp");
    g.bench_function("clarabel_setup_and_solve", |b| {
        b.iter(|| {
            let mut qp = ClarabelQp::default();
            qp.setup(&data).unwrap();
            qp.solve()
        })
    });
    let mut qp = ClarabelQp::default();
    qp.setup(&data).unwrap();
    let mut q = data.q.clone();
    let mut k = 0usize;
    g.bench_function("clarabel_update_q_and_solve", |b| {
        b.iter(|| {
            k += 1;
            perturb(&mut q, &data.q, k);
            qp.update_q(&q);
            qp.solve()
        })
    });
    // The same two figures for the active-set backend; its setup solve starts cold here
    // (no working set carried in), its re-solves start from the previous working set.
    g.bench_function("active_set_setup_and_solve_cold", |b| {
        b.iter(|| {
            let mut qp = ActiveSetQp::new();
            qp.setup(&data).unwrap();
            qp.solve()
        })
    });
    let mut fast = ActiveSetQp::new();
    fast.setup(&data).unwrap();
    let _ = fast.solve();
    g.bench_function("active_set_update_q_and_solve", |b| {
        b.iter(|| {
            k += 1;
            perturb(&mut q, &data.q, k);
            fast.update_q(&q);
            fast.solve()
        })
    });
    g.finish();
}

fn outer_iteration(c: &mut Criterion) {
    let s = scenario("satellites.toml");
    let (team, x0) = team(&s);
    let agent = &team.solvers[2];
    let nlp = agent.nlp(0, &x0[2]);
    let w = synced_candidates(&team.solvers, &x0).swap_remove(2);
    // Multipliers of the size the run's QPs return (internal units), none of them zero.
    let lambda: Vec<f64> = (0..nlp.m_eq())
        .map(|k| 0.1 * ((k * 7919 % 13) as f64 - 6.5))
        .collect();
    let mut g = c.benchmark_group("outer_iteration");
    g.bench_function("linearize", |b| b.iter(|| nlp.linearize(&w, &lambda, &[])));
    let mut convexifier = Convexifier::default();
    g.bench_function("outer_qp", |b| {
        b.iter(|| {
            outer_qp(
                &nlp,
                &w,
                &lambda,
                &[],
                &mut convexifier,
                s.mpc.admm_penalty,
                true,
            )
        })
    });
    g.finish();
}

/// A different linear term for each iteration, as ADMM's multipliers move.
fn perturb(q: &mut [f64], base: &[f64], k: usize) {
    for (i, v) in q.iter_mut().enumerate() {
        *v = base[i] + 1e-3 * (((i + k) % 7) as f64 - 3.0);
    }
}

fn mpc_step(c: &mut Criterion) {
    let mut g = c.benchmark_group("mpc_step");
    g.sample_size(10).measurement_time(Duration::from_secs(20));
    for name in ["satellites_short.toml", "satellites.toml"] {
        let s = scenario(name);
        g.bench_function(format!("five_agents_in_process/{}", s.name), |b| {
            b.iter_batched(
                || team(&s),
                |(mut t, x0)| t.step(0, &x0).unwrap(),
                BatchSize::LargeInput,
            )
        });
    }
    g.finish();
}

fn qp_replay(c: &mut Criterion) {
    const STEPS: u32 = 11;
    let s = scenario("satellites.toml");
    let logs = dyncoop_launcher::bench::record_satellite_qps(&s, 0, STEPS).unwrap();
    let mut g = c.benchmark_group("qp_replay");
    g.sample_size(10).measurement_time(Duration::from_secs(15));
    for (a, name) in [(0, "end_agent_1"), (2, "middle_agent_3")] {
        let log = &logs[a];
        // Step 1 starts at the first setup after a working-set shift.
        let start = log.iter().position(|r| r.active_set.is_some()).unwrap();
        g.bench_function(format!("{name}_per_step"), |b| {
            b.iter_custom(|iters| {
                let mut total = Duration::ZERO;
                for _ in 0..iters {
                    let mut qp = ActiveSetWithFallback::new();
                    for rec in &log[..start] {
                        rec.replay(&mut qp, |_, _| {});
                    }
                    let t = Instant::now();
                    for rec in &log[start..] {
                        rec.replay(&mut qp, |sol, _| assert!(sol.status.usable()));
                    }
                    total += t.elapsed() / (STEPS - 1);
                }
                total
            })
        });
    }
    g.finish();
}

criterion_group!(benches, local_qp, outer_iteration, mpc_step, qp_replay);
criterion_main!(benches);
