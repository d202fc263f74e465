//! `launcher bench`: the same scenario in-process and as processes, and with each QP
//! backend, back to back on this machine, so that per-step times can be compared as ratios
//! measured in one run.

use crate::summary::Summary;
use crate::{run_in_process, run_processes, RunOptions};
use dyncoop_protocol::scenario::QpBackendKind;
use dyncoop_protocol::Scenario;
use std::fmt::Write;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

/// Medians over the steps of one run.
struct Figures {
    step: f64,
    qp: f64,
    linearize: f64,
    wait: f64,
    /// Per QP solve (an agent's QP time over its solves).
    per_qp: f64,
    iterations_per_qp: f64,
    /// Back-substitutions per QP solve (the active-set backend's; 0 with Clarabel).
    solves_per_qp: f64,
    fallbacks: u64,
}

fn figures(s: &Summary) -> Figures {
    let m =
        |f: &dyn Fn(&crate::summary::StepRecord) -> f64| median(s.per_step.iter().map(f).collect());
    Figures {
        step: m(&|r| r.wall_time_s),
        qp: m(&|r| r.qp_time_s),
        linearize: m(&|r| r.linearize_time_s),
        wait: m(&|r| r.wait_time_s),
        per_qp: m(&|r| r.qp_time_s * r.agents.len() as f64 / r.qp_solves.max(1) as f64),
        iterations_per_qp: m(&|r| r.qp_iterations as f64 / r.qp_solves.max(1) as f64),
        solves_per_qp: m(&|r| r.kkt_solves as f64 / r.qp_solves.max(1) as f64),
        fallbacks: s.qp_backend_fallbacks,
    }
}

fn backend_name(b: QpBackendKind) -> &'static str {
    match b {
        QpBackendKind::ActiveSet => "active-set",
        QpBackendKind::Clarabel => "clarabel",
    }
}

/// Run `steps` steps in both modes with each of `backends`; returns a report with the
/// per-step breakdown, the ratios, and whether each backend's two modes gave bit-identical
/// trajectories and did the same linear-algebra work in every step.
pub fn compare(s: &Scenario, steps: u32, backends: &[QpBackendKind]) -> anyhow::Result<String> {
    let base =
        std::env::temp_dir().join(format!("dyncoop-bench-{}-{}", s.name, std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let mut out = String::new();
    writeln!(
        out,
        "scenario {}, {steps} steps; medians over steps; qp/linearize/wait are per agent",
        s.name
    )?;
    writeln!(
        out,
        "  {:<11} {:<11} {:>8} {:>8} {:>10} {:>8} {:>9} {:>8} {:>8} {:>9}",
        "backend",
        "mode",
        "step s",
        "qp s",
        "linearize",
        "wait s",
        "per QP",
        "it/QP",
        "LDL/QP",
        "fallbacks"
    )?;
    let mut steps_by: Vec<(QpBackendKind, f64, f64)> = Vec::new();
    let mut identical = Vec::new();
    for &b in backends {
        let mut sb = s.clone();
        sb.mpc.qp_backend = b;
        let dir = base.join(backend_name(b));
        let opts = |sub: &str| RunOptions {
            steps: Some(steps),
            out: Some(dir.join(sub)),
            progress: false,
            record: false,
            ..Default::default()
        };
        let (ip, _) = run_in_process(&sb, &opts("in-process"))?;
        let (mp, _) = run_processes(&sb, &opts("processes"), Arc::new(AtomicBool::new(false)))?;
        // The linear-algebra work is as deterministic as the trajectories.
        let work = |s: &Summary| -> Vec<(u64, u64)> {
            s.per_step
                .iter()
                .map(|r| (r.kkt_factorizations, r.kkt_solves))
                .collect()
        };
        let same = std::fs::read(dir.join("in-process/trajectories.csv"))?
            == std::fs::read(dir.join("processes/trajectories.csv"))?;
        identical.push((b, same, work(&ip) == work(&mp)));
        let (fi, fp) = (figures(&ip), figures(&mp));
        for (mode, f) in [("in-process", &fi), ("processes", &fp)] {
            writeln!(
                out,
                "  {:<11} {:<11} {:>8.3} {:>8.3} {:>10.3} {:>8.3} {:>6.0} us {:>8.1} {:>8} {:>9}",
                backend_name(b),
                mode,
                f.step,
                f.qp,
                f.linearize,
                f.wait,
                f.per_qp * 1e6,
                f.iterations_per_qp,
                match b {
                    QpBackendKind::ActiveSet => format!("{:.2}", f.solves_per_qp),
                    QpBackendKind::Clarabel => "-".into(),
                },
                f.fallbacks
            )?;
        }
        steps_by.push((b, fi.step, fp.step));
    }
    for &(b, ti, tp) in &steps_by {
        writeln!(
            out,
            "  {}: processes / in-process {:.2}",
            backend_name(b),
            tp / ti
        )?;
    }
    if let [(b0, i0, p0), (b1, i1, p1)] = steps_by[..] {
        writeln!(
            out,
            "  {} / {} per step: in-process {:.3}, processes {:.3}",
            backend_name(b0),
            backend_name(b1),
            i0 / i1,
            p0 / p1
        )?;
    }
    for (b, same, same_work) in identical {
        writeln!(
            out,
            "  {}: trajectories bit-identical in both modes: {same}; the same linear-algebra work: {same_work}",
            backend_name(b)
        )?;
    }
    let _ = std::fs::remove_dir_all(&base);
    Ok(out)
}

/// A chain of `n` copies of `base`'s first agent, each `base`'s second agent's angle
/// further on (the satellites: 25° apart), without events.
pub fn chain(base: &Scenario, n: usize) -> anyhow::Result<Scenario> {
    anyhow::ensure!(
        base.agents.len() >= 2 && base.agents[0].x0.len() >= 2,
        "{}: a chain needs a scenario with two agents to take the spacing from",
        base.name
    );
    let (x0, dx) = (
        &base.agents[0].x0,
        base.agents[1].x0[1] - base.agents[0].x0[1],
    );
    let mut s = base.clone();
    s.name = format!("{}_chain_{n}", base.name);
    s.events.clear();
    s.agents = (0..n)
        .map(|i| {
            let mut a = base.agents[0].clone();
            a.id = i as u32 + 1;
            a.x0 = x0.clone();
            a.x0[1] = x0[1] + dx * i as f64;
            a
        })
        .collect();
    s.edges = (1..n as u32).map(|i| [i, i + 1]).collect();
    s.validate(&s.name.clone())?;
    Ok(s)
}

/// `launcher scale`: chains of each size in `sizes` as processes, `steps` steps each: the
/// median step, the same per agent and core (constant if the time grows linearly in
/// agents per core), and the share of it spent waiting.
pub fn scale(base: &Scenario, sizes: &[usize], steps: u32) -> anyhow::Result<String> {
    let cores = std::thread::available_parallelism().map_or(1, |c| c.get()) as f64;
    let dir = std::env::temp_dir().join(format!("dyncoop-scale-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut out = String::new();
    writeln!(
        out,
        "chains of {} ({steps} steps each, as processes, {cores} cores); medians over steps",
        base.name
    )?;
    writeln!(
        out,
        "  {:>6} {:>9} {:>16} {:>11} {:>9}",
        "agents", "step s", "s per agent-core", "wait share", "shm MB"
    )?;
    for &n in sizes {
        let s = chain(base, n)?;
        let opts = RunOptions {
            steps: Some(steps),
            out: Some(dir.join(format!("{n}"))),
            progress: false,
            record: false,
            ..Default::default()
        };
        let shm = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
        let watch = {
            let (shm, stop) = (shm.clone(), Arc::new(AtomicBool::new(false)));
            let s2 = stop.clone();
            let h = std::thread::spawn(move || {
                while !s2.load(std::sync::atomic::Ordering::Relaxed) {
                    shm.fetch_max(dev_shm_bytes(), std::sync::atomic::Ordering::Relaxed);
                    std::thread::sleep(std::time::Duration::from_millis(200));
                }
            });
            (stop, h)
        };
        let result = run_processes(&s, &opts, Arc::new(AtomicBool::new(false)));
        watch.0.store(true, std::sync::atomic::Ordering::Relaxed);
        let _ = watch.1.join();
        let (mp, _) = result?;
        let f = figures(&mp);
        let wait_share = median(mp.per_step.iter().map(|r| r.wait_share).collect());
        writeln!(
            out,
            "  {:>6} {:>9.3} {:>16.4} {:>11.2} {:>9.0}",
            n,
            f.step,
            f.step * cores / n as f64,
            wait_share,
            shm.load(std::sync::atomic::Ordering::Relaxed) as f64 / 1e6
        )?;
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(out)
}

/// Bytes in `/dev/shm` (iceoryx2's shared memory), as its blocks in use.
fn dev_shm_bytes() -> u64 {
    use std::os::unix::fs::MetadataExt;
    std::fs::read_dir("/dev/shm")
        .map(|d| {
            d.flatten()
                .filter_map(|e| e.metadata().ok())
                .map(|m| m.blocks() * 512)
                .sum()
        })
        .unwrap_or(0)
}

/// Every agent's QP calls over closed-loop steps `from..steps` of satellite scenario `s`
/// (the plant in the loop, as `launcher run --in-process`, from step 0), recorded through
/// the default backend ([`dyncoop_agent::qp::Recording`]), in the scenario's agent order,
/// with its removal events applied (a removed agent's log stops at its removal).
/// The `qp_replay` benchmark and example replay them. Only the recorded steps are kept, so
/// a late phase of a long run fits in memory.
pub fn record_satellite_qps(
    s: &Scenario,
    from: u32,
    steps: u32,
) -> anyhow::Result<Vec<Vec<dyncoop_agent::qp::RecordedSetup>>> {
    use dyncoop_agent::active_set::ActiveSetWithFallback;
    use dyncoop_agent::qp::{RecordedSetup, Recording};
    use nalgebra::SVector;
    use std::sync::Mutex;
    let setup = dyncoop_agent::kinds::satellites::setup(s);
    // Recorded per agent of the scenario, in its order; a removed agent's log stops.
    let logs: Vec<Arc<Mutex<Vec<RecordedSetup>>>> =
        (0..s.agents.len()).map(|_| Arc::default()).collect();
    let solvers = setup
        .solvers(s, 0)
        .into_iter()
        .zip(&logs)
        .map(|(v, l)| {
            let fast = Box::new(ActiveSetWithFallback::new());
            v.with_backend(Box::new(Recording::new(fast, l.clone())))
        })
        .collect();
    let deadline = std::time::Duration::from_secs(600);
    let mut team = dyncoop_agent::team::Team::new(solvers, deadline);
    let dir = std::env::temp_dir().join(format!("dyncoop-qp-record-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let (mut plant, _csv) = dyncoop_plant_sim::plant_of(setup.model.model, s, &dir)?;
    let scaling = setup.model.scaling;
    let mut alive: std::collections::BTreeSet<_> = s.agent_ids().into_iter().collect();
    let mut epoch = 0u32;
    for t in 0..steps {
        if t <= from {
            for l in &logs {
                l.lock().expect("recording lock").clear();
            }
        }
        // The scenario's removals, as the in-process run applies them (the deorbit).
        crate::apply_removals(
            s, t, &mut alive, &mut epoch, &mut plant, &mut team, deadline,
        );
        let states = plant.states().clone();
        let x0: Vec<SVector<f64, 4>> = team
            .ids()
            .iter()
            .map(|id| scaling.state_from_si(&states[id]))
            .collect();
        let reports = team.step(t, &x0)?;
        let inputs: std::collections::BTreeMap<_, _> = team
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
    Ok(logs
        .iter()
        .map(|l| l.lock().expect("log lock").clone())
        .collect())
}
