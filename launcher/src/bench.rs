//! `launcher bench`: the same scenario in-process and as processes, back to back on this
//! machine, so the two per-step wall times can be compared as a ratio.

use crate::summary::Summary;
use crate::{run_in_process, run_processes, RunOptions};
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

fn figures(s: &Summary) -> (f64, f64) {
    (
        median(s.per_step.iter().map(|r| r.wall_time_s).collect()),
        s.per_step.iter().map(|r| r.wait_share).sum::<f64>() / s.per_step.len().max(1) as f64,
    )
}

/// Run both modes for `steps` steps; returns a report.
pub fn compare_modes(s: &Scenario, steps: u32) -> anyhow::Result<String> {
    let base =
        std::env::temp_dir().join(format!("dyncoop-bench-{}-{}", s.name, std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let opts = |sub: &str| RunOptions {
        steps: Some(steps),
        out: Some(base.join(sub)),
        progress: false,
    };
    let (ip, _) = run_in_process(s, &opts("in-process"))?;
    let (mp, _) = run_processes(s, &opts("processes"), Arc::new(AtomicBool::new(false)))?;
    let same = std::fs::read(base.join("in-process/trajectories.csv"))?
        == std::fs::read(base.join("processes/trajectories.csv"))?;
    let (ti, wi) = figures(&ip);
    let (tp, wp) = figures(&mp);
    let mut out = String::new();
    writeln!(
        out,
        "scenario {} , {steps} steps, median wall time per step:",
        s.name
    )?;
    writeln!(
        out,
        "  in-process   {ti:.3} s   (agents waiting for neighbours: {:.0} % of their step)",
        100.0 * wi
    )?;
    writeln!(
        out,
        "  processes    {tp:.3} s   (agents waiting for neighbours: {:.0} % of their step)",
        100.0 * wp
    )?;
    writeln!(out, "  ratio processes / in-process: {:.2}", tp / ti)?;
    writeln!(out, "  trajectories bit-identical: {same}")?;
    let _ = std::fs::remove_dir_all(&base);
    Ok(out)
}
