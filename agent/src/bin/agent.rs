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
}

fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    dyncoop_protocol::logging::init_json(&a.log)
        .map_err(|e| anyhow::anyhow!("cannot open log {}: {e}", a.log.display()))?;
    let s = Scenario::load(&a.scenario)?;
    if let Err(e) = dyncoop_agent::process::run_agent(&s, a.id, a.run) {
        tracing::error!(agent = a.id, error = %e, "agent failed");
        return Err(e.into());
    }
    Ok(())
}
