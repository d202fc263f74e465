//! `launcher remove`: ask a live launcher to remove agents.

use crate::multi::read_run_id;
use anyhow::{bail, Context};
use dyncoop_protocol::transport::{parse_secret, Endpoint, RunNamespace, ZenohSpec};
use dyncoop_protocol::{AgentId, Control, Message, Payload, ProcessName, TopologyCause};
use std::path::Path;
use std::time::{Duration, Instant};

/// Send the request and wait until the launcher announces the new topology.
pub fn remove(run_dir: &Path, agents: &[AgentId]) -> anyhow::Result<()> {
    let run = read_run_id(run_dir)?;
    // The run's own resolved scenario says who exists; a request for anyone else could
    // never be acknowledged.
    let scenario = dyncoop_protocol::Scenario::load(&run_dir.join("scenario.toml"))?;
    let ids = scenario.agent_ids();
    if let Some(a) = agents.iter().find(|a| !ids.contains(a)) {
        bail!(
            "run {} has no agent {a} (its agents are {ids:?})",
            run_dir.display()
        );
    }
    let secret_file = run_dir.join("run.secret");
    let secret = std::fs::read_to_string(&secret_file)
        .ok()
        .and_then(|t| parse_secret(&t))
        .with_context(|| format!("{} is missing or malformed", secret_file.display()))?;
    let mut ns = RunNamespace::for_scenario(run, &scenario).with_secret(secret);
    if let Some(connect) = zenoh_connect(run_dir)? {
        ns = ns.with_zenoh(ZenohSpec::Client { connect });
    }
    let mut ep = Endpoint::new(&ns, ProcessName::Remote)
        .context("connecting to the run (is it still running?)")?;
    ep.connect(ProcessName::Launcher)?;
    let msg = Message::control(
        run,
        0,
        0,
        0,
        Payload::RemoveRequest {
            agents: agents.to_vec(),
        },
    );
    let until = Instant::now() + Duration::from_secs(30);
    // Re-send until acknowledged: the launcher may not have mapped our publisher yet, and a
    // sample published before that would be lost.
    while Instant::now() < until {
        ep.send(&msg, &[ProcessName::Launcher])?;
        ep.wait(Duration::from_millis(200));
        for (_, _, m) in ep.drain() {
            if let Ok(Message {
                payload:
                    Payload::Control(Control::Topology {
                        cause, neighbours, ..
                    }),
                ..
            }) = m
            {
                if cause == TopologyCause::Command
                    && agents
                        .iter()
                        .all(|a| !neighbours.iter().any(|(b, _)| b == a))
                {
                    return Ok(());
                }
            }
        }
    }
    bail!(
        "the launcher of {} did not acknowledge the removal within 30 s",
        run_dir.display()
    )
}

/// The Zenoh router of a run over Zenoh (its `zenoh.json`), as reached from this host.
pub fn zenoh_connect(run_dir: &Path) -> anyhow::Result<Option<Vec<String>>> {
    let path = run_dir.join("zenoh.json");
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(None);
    };
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{} is malformed", path.display()))?;
    let connect = v["connect"]
        .as_array()
        .with_context(|| format!("{} has no \"connect\" list", path.display()))?
        .iter()
        .filter_map(|e| e.as_str().map(str::to_string))
        .collect();
    Ok(Some(connect))
}
