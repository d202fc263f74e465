//! Record one agent's QP calls over the first steps of a satellite scenario's closed loop,
//! and replay them single-threaded through a fresh default backend: a deterministic
//! workload for instruction-count profiling (`valgrind --tool=callgrind`), which shared
//! machines cannot time reliably.
//!
//! `cargo run --release -p dyncoop-launcher --example qp_replay -- record scenarios/satellites.toml 6 1 /tmp/qps.bin`
//! then `target/release/examples/qp_replay replay /tmp/qps.bin`.

use dyncoop_agent::active_set::ActiveSetWithFallback;
use dyncoop_agent::kinds::satellites;
use dyncoop_agent::qp::{RecordedSetup, Recording};
use dyncoop_agent::team::Team;
use dyncoop_protocol::Scenario;
use nalgebra::SVector;
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

fn record(scenario: &str, steps: u32, agent: usize, out: &str) -> anyhow::Result<()> {
    let s = Scenario::load(std::path::Path::new(scenario))?;
    let setup = satellites::setup(&s);
    let logs: Vec<Arc<Mutex<Vec<RecordedSetup>>>> =
        (0..s.agents.len()).map(|_| Arc::default()).collect();
    let solvers = setup
        .solvers(&s, 0)
        .into_iter()
        .zip(&logs)
        .map(|(v, l)| {
            let fast = Box::new(ActiveSetWithFallback::new());
            v.with_backend(Box::new(Recording::new(fast, l.clone())))
        })
        .collect();
    let mut team = Team::new(solvers, Duration::from_secs(600));
    let dir = std::env::temp_dir().join(format!("dyncoop-qp-record-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let (mut plant, _csv) = dyncoop_plant_sim::plant_of(setup.model.model, &s, &dir)?;
    let scaling = setup.model.scaling;
    for t in 0..steps {
        let states = plant.states().clone();
        let x0: Vec<SVector<f64, 4>> = team
            .ids()
            .iter()
            .map(|id| scaling.state_from_si(&states[id]))
            .collect();
        let reports = team.step(t, &x0)?;
        let inputs: BTreeMap<_, _> = team
            .ids()
            .into_iter()
            .zip(&reports)
            .map(|(id, r)| {
                let u = SVector::<f64, 2>::from_column_slice(&r.u0);
                (id, scaling.input_to_si(&u))
            })
            .collect();
        plant.step(t, &inputs)?;
    }
    let _ = std::fs::remove_dir_all(&dir);
    let log = logs[agent - 1].lock().expect("log lock").clone();
    std::fs::write(
        out,
        bincode::serde::encode_to_vec(&log, bincode::config::standard())?,
    )?;
    println!("{} setups of agent {agent} written to {out}", log.len());
    Ok(())
}

fn replay(file: &str) -> anyhow::Result<()> {
    let (log, _): (Vec<RecordedSetup>, usize) =
        bincode::serde::decode_from_slice(&std::fs::read(file)?, bincode::config::standard())?;
    // Step 0 starts cold and costs as much as many later steps; it is replayed first, so
    // that the backend's state is the run's, and the rest is measured (and is what
    // `callgrind --toggle-collect='*replay_steps*'` counts).
    let start = log
        .iter()
        .position(|r| r.active_set.is_some())
        .unwrap_or(log.len());
    let mut qp = ActiveSetWithFallback::new();
    for rec in &log[..start] {
        rec.replay(&mut qp, |_| {});
    }
    let t = Instant::now();
    let (solves, failed) = replay_steps(&log[start..], &mut qp);
    println!(
        "{} setups, {solves} solves ({failed} unusable) after step 0 in {:.3} s",
        log.len() - start,
        t.elapsed().as_secs_f64()
    );
    Ok(())
}

#[inline(never)]
fn replay_steps(log: &[RecordedSetup], qp: &mut ActiveSetWithFallback) -> (usize, usize) {
    let (mut solves, mut failed) = (0usize, 0usize);
    for rec in log {
        rec.replay(qp, |sol| {
            solves += 1;
            failed += usize::from(!sol.status.usable());
        });
    }
    (solves, failed)
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    match args.get(1).map(String::as_str) {
        Some("record") if args.len() == 6 => {
            record(&args[2], args[3].parse()?, args[4].parse()?, &args[5])
        }
        Some("replay") if args.len() == 3 => replay(&args[2]),
        _ => anyhow::bail!("usage: qp_replay record SCENARIO STEPS AGENT FILE | replay FILE"),
    }
}
