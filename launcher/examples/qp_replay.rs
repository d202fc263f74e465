//! Record one agent's QP calls over the first steps of a satellite scenario's closed loop,
//! and replay them single-threaded through a fresh default backend: a deterministic
//! workload for instruction-count profiling (`valgrind --tool=callgrind`), which shared
//! machines cannot time reliably.
//!
//! `cargo run --release -p dyncoop-launcher --example qp_replay -- record scenarios/satellites.toml 6 1 /tmp/qps.bin`
//! then `target/release/examples/qp_replay replay /tmp/qps.bin`. A fifth argument `FROM`
//! records steps `FROM..STEPS` only (the run still starts at step 0).

use dyncoop_agent::active_set::ActiveSetWithFallback;
use dyncoop_agent::qp::{QpBackend, RecordedSetup};
use dyncoop_protocol::Scenario;
use std::time::Instant;

fn record(scenario: &str, from: u32, steps: u32, agent: usize, out: &str) -> anyhow::Result<()> {
    let s = Scenario::load(std::path::Path::new(scenario))?;
    let logs = dyncoop_launcher::bench::record_satellite_qps(&s, from, steps)?;
    let Some(log) = agent.checked_sub(1).and_then(|a| logs.get(a)) else {
        anyhow::bail!("agent {agent}: the scenario has agents 1..={}", logs.len());
    };
    let bytes = bincode::serde::encode_to_vec(log, bincode::config::standard())?;
    std::fs::write(out, bytes)?;
    println!("{} setups of agent {agent} written to {out}", log.len());
    Ok(())
}

fn replay(file: &str) -> anyhow::Result<()> {
    let (log, _): (Vec<RecordedSetup>, usize) =
        bincode::serde::decode_from_slice(&std::fs::read(file)?, bincode::config::standard())?;
    // The first recorded step starts cold and costs as much as many later steps; it is
    // replayed first, so that the backend's state is the run's, and the rest is measured
    // (and is what `callgrind --toggle-collect='*replay_steps*'` counts). Every step after
    // the run's first opens with a working set, so the next one marks the second step.
    let start = log
        .iter()
        .skip(1)
        .position(|r| r.active_set.is_some())
        .map_or(log.len(), |p| p + 1);
    let mut qp = ActiveSetWithFallback::new();
    for rec in &log[..start] {
        rec.replay(&mut qp, |_, _| {});
    }
    let work = qp.work();
    let t = Instant::now();
    let (solves, failed) = replay_steps(&log[start..], &mut qp);
    let secs = t.elapsed().as_secs_f64();
    let work = qp.work() - work;
    println!(
        "{} setups, {solves} solves ({failed} unusable) after the first step in {secs:.3} s: \
         {} factorizations, {} back-substitutions",
        log.len() - start,
        work.factorizations,
        work.solves,
    );
    // Where the back-substitutions go: solves by their iteration count (1 is the same
    // working set, refined; more went through the multiplier loop).
    let mut by_iters: std::collections::BTreeMap<u32, (usize, u64, u64)> = Default::default();
    // Again from the same state, solve by solve.
    let mut qp = ActiveSetWithFallback::new();
    for rec in &log[..start] {
        rec.replay(&mut qp, |_, _| {});
    }
    let mut last = qp.work();
    for rec in &log[start..] {
        rec.replay(&mut qp, |sol, now| {
            let e = by_iters.entry(sol.iterations).or_default();
            let w = now - last;
            e.0 += 1;
            e.1 += w.factorizations;
            e.2 += w.solves;
            last = now;
        });
    }
    println!("iterations  solves  factorizations/solve  back-substitutions/solve");
    for (it, (count, f, s)) in by_iters {
        println!(
            "{it:>10}  {count:>6}  {:>20.2}  {:>24.2}",
            f as f64 / count as f64,
            s as f64 / count as f64
        );
    }
    Ok(())
}

#[inline(never)]
fn replay_steps(log: &[RecordedSetup], qp: &mut ActiveSetWithFallback) -> (usize, usize) {
    let (mut solves, mut failed) = (0usize, 0usize);
    for rec in log {
        rec.replay(qp, |sol, _| {
            solves += 1;
            failed += usize::from(!sol.status.usable());
        });
    }
    (solves, failed)
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    match args.get(1).map(String::as_str) {
        Some("record") if args.len() == 6 || args.len() == 7 => {
            let from = args.get(6).map_or(Ok(0), |f| f.parse())?;
            record(&args[2], from, args[3].parse()?, args[4].parse()?, &args[5])
        }
        Some("replay") if args.len() == 3 => replay(&args[2]),
        _ => {
            anyhow::bail!("usage: qp_replay record SCENARIO STEPS AGENT FILE [FROM] | replay FILE")
        }
    }
}
