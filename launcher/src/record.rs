//! `launcher run --record`: every message a run's processes sent or received, merged from
//! their per-process records (`traffic/<process>.jsonl`, [`dyncoop_protocol::transport`]) into
//! `traffic.mcap`, which Foxglove opens (docs/outputs.md).
//!
//! One channel per message kind (`/plan`, `/proposal`, `/consensus`, `/measurement`,
//! `/actuation`, `/control`, `/lifecycle`), JSON-encoded with a JSON schema: each message
//! has the direction (`send` or `recv`), the recording process, its peers (receivers of a
//! send, the sender's service of a receive), the kind and the decoded message (header and
//! payload). The plant's measurements also become `/states`: one message per agent and
//! step with its named state, so that Foxglove plots trajectories. Log time is when the
//! process sent or received it (ns since the Unix epoch), publish time the sender's
//! header time.

use anyhow::Context;
use dyncoop_dynamics::{DoubleIntegrator, Dynamics, Quadrotor, Satellite};
use dyncoop_protocol::scenario::ModelSpec;
use dyncoop_protocol::transport::Direction;
use dyncoop_protocol::{Kind, ProcessName, Scenario};
use std::collections::BTreeMap;
use std::path::Path;

/// The JSON schema of the traffic channels.
pub(crate) const MESSAGE_SCHEMA: &str = r#"{
  "title": "dyncoop message",
  "type": "object",
  "properties": {
    "t": {"type": "integer", "description": "log time, ns since the Unix epoch"},
    "direction": {"type": "string", "enum": ["send", "recv"]},
    "process": {"type": "string"},
    "peers": {"type": "array", "items": {"type": "string"}},
    "kind": {"type": "string"},
    "message": {
      "type": "object",
      "properties": {
        "header": {"type": "object"},
        "payload": {"type": "object"}
      }
    }
  }
}"#;

/// The JSON schema of `/states`.
pub(crate) const STATE_SCHEMA: &str = r#"{
  "title": "dyncoop state",
  "type": "object",
  "properties": {
    "agent": {"type": "integer"},
    "step": {"type": "integer"},
    "state": {"type": "object", "additionalProperties": {"type": "number"}}
  }
}"#;

pub(crate) fn state_names(s: &Scenario) -> Vec<&'static str> {
    match s.model {
        ModelSpec::Satellite { .. } => Satellite::STATE_NAMES.to_vec(),
        ModelSpec::DoubleIntegrator { .. } => DoubleIntegrator::STATE_NAMES.to_vec(),
        ModelSpec::Quadrotor { .. } => Quadrotor::STATE_NAMES.to_vec(),
    }
}

/// Merge the records in `dir` into the MCAP file `out`; returns the messages written.
/// A line that does not parse (the last one of a process killed while writing it) is
/// skipped and counted in the log.
pub fn merge(s: &Scenario, dir: &Path, out: &Path) -> anyhow::Result<usize> {
    let mut records: Vec<(u64, serde_json::Value)> = Vec::new();
    let mut skipped = 0;
    let mut files: Vec<_> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "jsonl"))
        .collect();
    files.sort();
    for f in &files {
        let text =
            std::fs::read_to_string(f).with_context(|| format!("reading {}", f.display()))?;
        for line in text.lines() {
            match serde_json::from_str::<serde_json::Value>(line) {
                Ok(v) => records.push((v["t"].as_u64().unwrap_or(0), v)),
                Err(_) => skipped += 1,
            }
        }
    }
    if skipped > 0 {
        tracing::warn!(skipped, "skipped incomplete traffic records");
    }
    // Stable: a process's own records keep their order at equal times.
    records.sort_by_key(|(t, _)| *t);
    let file = std::fs::File::create(out).with_context(|| format!("creating {}", out.display()))?;
    let mut w = mcap::Writer::with_options(
        std::io::BufWriter::new(file),
        mcap::WriteOptions::new()
            .compression(None)
            .profile("")
            .library("dyncoop"),
    )?;
    let msg_schema = w.add_schema("dyncoop.Message", "jsonschema", MESSAGE_SCHEMA.as_bytes())?;
    let state_schema = w.add_schema("dyncoop.State", "jsonschema", STATE_SCHEMA.as_bytes())?;
    let none = BTreeMap::new();
    let mut channels: BTreeMap<String, (u16, u32)> = BTreeMap::new();
    let states = w.add_channel(state_schema, "/states", "json", &none)?;
    let mut state_seq = 0u32;
    let names = state_names(s);
    let mut written = 0;
    for (t, v) in &records {
        let kind = v["kind"].as_str().unwrap_or("unknown").to_string();
        let topic = format!("/{kind}");
        let (id, seq) = match channels.get_mut(&topic) {
            Some(c) => c,
            None => {
                let id = w.add_channel(msg_schema, &topic, "json", &none)?;
                channels.entry(topic.clone()).or_insert((id, 0))
            }
        };
        let publish = v["message"]["header"]["sent_at_us"]
            .as_u64()
            .map_or(*t, |us| us * 1000);
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: *id,
                sequence: *seq,
                log_time: *t,
                publish_time: publish,
            },
            serde_json::to_vec(v)?.as_slice(),
        )?;
        *seq += 1;
        written += 1;
        let process: Option<ProcessName> = v["process"].as_str().and_then(|p| p.parse().ok());
        let plant_sent =
            process == Some(ProcessName::Plant) && v["direction"] == Direction::Send.as_str();
        if kind == Kind::Measurement.name() && plant_sent {
            let step = &v["message"]["header"]["step"];
            let per_agent = v["message"]["payload"]["Measurement"]["states"].as_array();
            for entry in per_agent.into_iter().flatten() {
                let (Some(agent), Some(x)) = (entry[0].as_u64(), entry[1].as_array()) else {
                    continue;
                };
                let state: serde_json::Map<String, serde_json::Value> = names
                    .iter()
                    .zip(x)
                    .map(|(n, v)| (n.to_string(), v.clone()))
                    .collect();
                let body = serde_json::json!({ "agent": agent, "step": step, "state": state });
                w.write_to_known_channel(
                    &mcap::records::MessageHeader {
                        channel_id: states,
                        sequence: state_seq,
                        log_time: *t,
                        publish_time: publish,
                    },
                    serde_json::to_vec(&body)?.as_slice(),
                )?;
                state_seq += 1;
                written += 1;
            }
        }
    }
    w.finish()?;
    Ok(written)
}
