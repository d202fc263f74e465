use clap::{Parser, Subcommand};
use dyncoop_launcher::{run_in_process, RunOptions};
use dyncoop_protocol::Scenario;
use std::path::PathBuf;

/// Distributed MPC for dynamic cooperation, one agent per vehicle.
#[derive(Parser)]
#[command(name = "launcher", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a scenario and record it in a run folder.
    Run {
        /// Scenario file (TOML).
        scenario: PathBuf,
        /// Run all agents as threads of this process with the plant in-process.
        #[arg(long)]
        in_process: bool,
        /// Run only this many steps.
        #[arg(long)]
        steps: Option<u32>,
        /// Run folder (default: runs/<scenario>-<time>).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Validate a scenario file and print its resolved form.
    Check {
        /// Scenario file (TOML).
        scenario: PathBuf,
    },
}

fn main() {
    if let Err(e) = run() {
        // One readable line per cause; no backtrace for a user's mistake.
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Run {
            scenario,
            in_process,
            steps,
            out,
        } => {
            let s = Scenario::load(&scenario)?;
            if !in_process {
                anyhow::bail!("the multi-process runtime is not part of this build yet; run with --in-process");
            }
            let (summary, dir) = run_in_process(
                &s,
                &RunOptions {
                    steps,
                    out,
                    progress: true,
                },
            )?;
            let times: Vec<f64> = summary.per_step.iter().map(|r| r.wall_time_s).collect();
            let mean = times.iter().sum::<f64>() / times.len().max(1) as f64;
            let last = summary.per_step.last();
            println!(
                "{} steps in {:.1} s ({mean:.2} s/step); final cooperation cost {:.6e}; QP fallbacks {}; results in {}",
                summary.steps_done,
                summary.wall_time_s,
                last.map_or(f64::NAN, |r| r.cost.cooperation),
                summary.qp_fallbacks,
                dir.display()
            );
        }
        Command::Check { scenario } => {
            let s = Scenario::load(&scenario)?;
            print!("{}", s.to_toml());
        }
    }
    Ok(())
}
