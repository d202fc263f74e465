//! The plant process (spawned by `launcher run`).
use clap::Parser;
use dyncoop_protocol::Scenario;
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "plant-sim",
    about = "The dyncoop plant process (started by the launcher)"
)]
struct Args {
    /// Run folder (holds scenario.toml; receives trajectories.csv and steps.jsonl).
    #[arg(long)]
    run_dir: PathBuf,
    /// Run id (selects the run's shared-memory namespace).
    #[arg(long)]
    run: u64,
    /// Steps to run.
    #[arg(long)]
    steps: u32,
}

fn main() -> anyhow::Result<()> {
    dyncoop_protocol::transport::configure_zenoh_runtime();
    let a = Args::parse();
    let log = a.run_dir.join("plant.log");
    dyncoop_protocol::logging::init_json(&log)
        .map_err(|e| anyhow::anyhow!("cannot open log {}: {e}", log.display()))?;
    let s = Scenario::load(&a.run_dir.join("scenario.toml"))?;
    match dyncoop_plant_sim::process::run_plant(&s, a.run, &a.run_dir, a.steps) {
        Ok(n) => {
            tracing::info!(steps = n, "plant finished");
            Ok(())
        }
        Err(e) => {
            tracing::error!(error = %e, "plant stopped");
            Err(e.into())
        }
    }
}
