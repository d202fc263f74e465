//! The reference pages cannot drift from the code: every scenario field and every
//! `summary.json` field must have an entry.

use dyncoop_launcher::summary::{CostParts, EventRecord, FailureRecord, StepRecord, Summary};
use dyncoop_protocol::Scenario;
use std::path::Path;

fn root() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
}

fn toml_paths(prefix: &str, v: &toml::Value, out: &mut Vec<String>) {
    match v {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let p = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                match v {
                    toml::Value::Table(_) => toml_paths(&p, v, out),
                    toml::Value::Array(a) if a.first().is_some_and(|x| x.is_table()) => {
                        for x in a {
                            toml_paths(&p, x, out);
                        }
                    }
                    _ => out.push(p),
                }
            }
        }
        _ => out.push(prefix.to_string()),
    }
}

#[test]
fn scenario_reference_documents_every_field_works() {
    let doc = std::fs::read_to_string(root().join("docs/scenario.md")).unwrap();
    // Every kind's fields: walk each scenario of scenarios/ (one per kind at least).
    let mut paths = Vec::new();
    for e in std::fs::read_dir(root().join("scenarios")).unwrap() {
        let f = e.unwrap().path();
        if f.extension().is_some_and(|x| x == "toml") {
            let s = Scenario::load(&f).unwrap();
            let v: toml::Value = toml::from_str(&s.to_toml()).unwrap();
            toml_paths("", &v, &mut paths);
        }
    }
    paths.sort();
    paths.dedup();
    assert!(paths.len() > 40, "walked {paths:?}");
    let missing: Vec<_> = paths
        .iter()
        .filter(|p| !doc.contains(&format!("`{p}`")))
        .collect();
    assert!(missing.is_empty(), "docs/scenario.md lacks {missing:?}");
}

#[test]
fn summary_reference_documents_every_field_works() {
    let doc = std::fs::read_to_string(root().join("docs/outputs.md")).unwrap();
    let rec = StepRecord {
        step: 0,
        wall_time_s: 0.0,
        cost: CostParts::default(),
        qp_solves: 0,
        qp_fallbacks: 0,
        dropped_curvature: 0,
        max_input_violation: 0.0,
        max_state_violation: 0.0,
        agents: vec![1],
        wait_share: 0.0,
        qp_backend_fallbacks: 0,
        qp_iterations: 0,
        kkt_factorizations: 0,
        kkt_solves: 0,
        qp_time_s: 0.0,
        linearize_time_s: 0.0,
        wait_time_s: 0.0,
        task_parameters: [(1, vec![2.0, 0.0, 0.0, 0.0])].into(),
        dropped_messages: [("agent-2".to_string(), 3)].into(),
    };
    let s = Summary {
        scenario: "x".into(),
        mode: "processes".into(),
        steps_requested: 1,
        steps_done: 1,
        wall_time_s: 0.0,
        qp_fallbacks: 0,
        qp_backend_fallbacks: 0,
        dropped_messages: [("agent-2".to_string(), 3)].into(),
        error: None,
        events: vec![EventRecord {
            step: 1,
            kind: "remove".into(),
            agents: vec![1],
            epoch: 1,
        }],
        failures: vec![FailureRecord {
            agent: 1,
            step: 1,
            status: "signal: 9".into(),
            epoch: 1,
        }],
        per_step: vec![rec],
    };
    let v = serde_json::to_value(&s).unwrap();
    let mut missing = Vec::new();
    for (k, val) in v.as_object().unwrap() {
        if !doc.contains(&format!("`{k}`")) {
            missing.push(k.clone());
        }
        if let Some(first) = val
            .as_array()
            .and_then(|a| a.first())
            .and_then(|x| x.as_object())
        {
            for sub in first.keys() {
                let documented = if k == "per_step" {
                    doc.contains(&format!("`per_step.{sub}`"))
                } else {
                    doc.contains(&format!("`{sub}`"))
                };
                if !documented {
                    missing.push(format!("{k}.{sub}"));
                }
            }
        }
    }
    assert!(missing.is_empty(), "docs/outputs.md lacks {missing:?}");
}
