//! What a person reads: the end-of-run summary and the communication graph per epoch.

use crate::summary::Summary;
use dyncoop_protocol::{AgentId, Scenario};
use std::collections::BTreeSet;
use std::fmt::Write;
use std::path::Path;

fn quantile(v: &[f64], q: f64) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// The end-of-run summary.
pub fn end_of_run(s: &Summary, dir: &Path) -> String {
    let times: Vec<f64> = s.per_step.iter().map(|r| r.wall_time_s).collect();
    let last = s.per_step.last();
    let viol_u = s
        .per_step
        .iter()
        .map(|r| r.max_input_violation)
        .fold(0.0, f64::max);
    let viol_x = s
        .per_step
        .iter()
        .map(|r| r.max_state_violation)
        .fold(0.0, f64::max);
    let mut o = String::new();
    let _ = writeln!(
        o,
        "{} ({}): {} of {} steps in {:.1} s",
        s.scenario, s.mode, s.steps_done, s.steps_requested, s.wall_time_s
    );
    let _ = writeln!(
        o,
        "  step time     median {:.3} s, p95 {:.3} s",
        quantile(&times, 0.5),
        quantile(&times, 0.95)
    );
    if let Some(r) = last {
        let _ = writeln!(
            o,
            "  final cost    cooperation {:.6e}, tracking {:.3e}, change {:.3e}",
            r.cost.cooperation, r.cost.tracking, r.cost.change
        );
    }
    let _ = writeln!(
        o,
        "  violations    input {viol_u:.2e}, state {viol_x:.2e} (SI units)"
    );
    let _ = writeln!(o, "  QP fallbacks  {}", s.qp_fallbacks);
    if s.qp_backend_fallbacks > 0 {
        let _ = writeln!(
            o,
            "  Clarabel for  {} QPs the active-set backend could not solve",
            s.qp_backend_fallbacks
        );
    }
    for e in &s.events {
        let _ = writeln!(
            o,
            "  event         step {}: {} {:?} (epoch {})",
            e.step, e.kind, e.agents, e.epoch
        );
    }
    for f in &s.failures {
        let _ = writeln!(
            o,
            "  failure       agent {} at step {}: {}",
            f.agent, f.step, f.status
        );
    }
    if let Some(e) = &s.error {
        let _ = writeln!(o, "  ended early   {e}");
    }
    let _ = writeln!(o, "  results       {}", dir.display());
    o
}

/// The communication graph of every topology epoch the scenario's events produce.
pub fn epochs(s: &Scenario) -> Vec<(u32, Vec<(AgentId, AgentId)>)> {
    let mut alive: BTreeSet<AgentId> = s.agent_ids().into_iter().collect();
    let edges = |alive: &BTreeSet<AgentId>| -> Vec<(AgentId, AgentId)> {
        s.topology(alive)
            .into_iter()
            .flat_map(|(a, n)| n.into_iter().filter(move |b| *b > a).map(move |b| (a, b)))
            .collect()
    };
    let mut out = vec![(0, edges(&alive))];
    for ev in &s.events {
        for a in &ev.remove {
            alive.remove(a);
        }
        out.push((ev.step, edges(&alive)));
    }
    out
}

/// Text listing of [`epochs`].
pub fn graph_text(s: &Scenario) -> String {
    let mut o = String::new();
    for (k, (step, edges)) in epochs(s).iter().enumerate() {
        let e: Vec<String> = edges.iter().map(|(a, b)| format!("{a}-{b}")).collect();
        let _ = writeln!(o, "epoch {k} (from step {step}): {}", e.join(" "));
    }
    o
}

/// Graphviz DOT of [`epochs`], one cluster per epoch.
pub fn graph_dot(s: &Scenario) -> String {
    let mut o = String::from("graph dyncoop {\n");
    for (k, (step, edges)) in epochs(s).iter().enumerate() {
        let _ = writeln!(
            o,
            "  subgraph cluster_{k} {{\n    label=\"epoch {k} (from step {step})\";"
        );
        for (a, b) in edges {
            let _ = writeln!(
                o,
                "    e{k}_{a} [label=\"{a}\"]; e{k}_{b} [label=\"{b}\"]; e{k}_{a} -- e{k}_{b};"
            );
        }
        o.push_str("  }\n");
    }
    o.push_str("}\n");
    o
}
