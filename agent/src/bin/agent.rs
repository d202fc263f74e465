//! One agent process (spawned by `launcher run`).
use clap::Parser;
use dyncoop_protocol::Scenario;
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "agent",
    about = "A dyncoop agent process (started by the launcher)"
)]
struct Args {
    /// Resolved scenario of the run.
    #[arg(long)]
    scenario: PathBuf,
    /// This agent's id.
    #[arg(long)]
    id: u32,
    /// Run id (selects the run's shared-memory namespace).
    #[arg(long)]
    run: u64,
    /// JSON-lines log file (filter with RUST_LOG; `traffic=debug` logs every message).
    #[arg(long)]
    log: PathBuf,
    /// Join a run over Zenoh through the launcher's router at this endpoint
    /// (`tcp/<host>:<port>`; an agent started by hand on another host).
    #[arg(long, value_name = "ENDPOINT")]
    connect: Option<String>,
    /// The run's secret (its `run.secret`), for an agent started by hand; the launcher
    /// hands it to the agents it starts in the environment.
    #[arg(long, value_name = "FILE")]
    secret_file: Option<PathBuf>,
}

fn main() -> anyhow::Result<()> {
    dyncoop_protocol::transport::configure_zenoh_runtime();
    let a = Args::parse();
    // What the launcher would have put into the environment (read once it starts).
    if let Some(c) = &a.connect {
        std::env::set_var(dyncoop_protocol::transport::ZENOH_ENV, c);
    }
    if let Some(f) = &a.secret_file {
        let text = std::fs::read_to_string(f)
            .map_err(|e| anyhow::anyhow!("cannot read the secret {}: {e}", f.display()))?;
        std::env::set_var(dyncoop_protocol::transport::SECRET_ENV, text.trim());
    }
    dyncoop_protocol::logging::init_json(&a.log)
        .map_err(|e| anyhow::anyhow!("cannot open log {}: {e}", a.log.display()))?;
    let s = Scenario::load(&a.scenario)?;
    if let Err(e) = dyncoop_agent::process::run_agent(&s, a.id, a.run) {
        tracing::error!(agent = a.id, error = %e, "agent failed");
        return Err(e.into());
    }
    Ok(())
}
