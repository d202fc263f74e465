use clap::{Parser, Subcommand, ValueEnum};
use dyncoop_launcher::{run_in_process, run_processes, RunOptions};
use dyncoop_protocol::scenario::QpBackendKind;
use dyncoop_protocol::Scenario;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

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
        #[arg(default_value = "scenarios/satellites.toml")]
        scenario: PathBuf,
        /// Run all agents as threads of this process with the plant in-process (default: one
        /// process per agent and one for the plant, over shared memory).
        #[arg(long)]
        in_process: bool,
        /// Run only this many steps.
        #[arg(long)]
        steps: Option<u32>,
        /// Run folder (default: runs/<scenario>-<time>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// QP backend, overriding the scenario's `mpc.qp_backend`.
        #[arg(long, value_enum)]
        qp_backend: Option<QpBackendArg>,
        /// Record every message sent and received to traffic.mcap in the run folder
        /// (process runs; opens in Foxglove).
        #[arg(long, conflicts_with = "in_process")]
        record: bool,
        /// What carries the messages between processes: shared memory (one host) or Zenoh
        /// (TCP; agents may run on other hosts).
        #[arg(long, value_enum, default_value_t = Transport::Shm, conflicts_with = "in_process")]
        transport: Transport,
        /// With Zenoh: the launcher's router listens here (default: a free port on
        /// 127.0.0.1; `tcp/0.0.0.0:7447` to let other hosts in).
        #[arg(long, value_name = "ENDPOINT")]
        zenoh_listen: Option<String>,
        /// With Zenoh: agents the launcher does not start; they join from elsewhere with the
        /// command it prints (`agent ... --connect <endpoint>`).
        #[arg(long, value_delimiter = ',', value_name = "IDS")]
        remote_agents: Vec<u32>,
        /// Serve the run live to Foxglove (WebSocket on 127.0.0.1, default port 8765):
        /// every message the launcher hears, and the states, on the channels of
        /// traffic.mcap (process runs).
        #[arg(long, value_name = "PORT", num_args = 0..=1, default_missing_value = "8765", conflicts_with = "in_process")]
        live: Option<u16>,
    },
    /// Remove agents from a live run (they leave at the next step boundary).
    Remove {
        /// The run folder of the live run.
        #[arg(long)]
        run: PathBuf,
        /// Agents to remove.
        #[arg(required = true)]
        agents: Vec<u32>,
    },
    /// Solve one agent of a recorded run (--record) again alone, from the messages it
    /// received, and check that it sends the same ones.
    Replay {
        /// The run folder (with traffic.mcap).
        run: PathBuf,
        /// The agent to replay.
        #[arg(long)]
        agent: u32,
    },
    /// Summarize the message traffic of a finished run (needs RUST_LOG=info,traffic=debug).
    Traffic {
        /// The run folder.
        run: PathBuf,
    },
    /// Run a scenario in-process and as processes, with both QP backends (or one), and
    /// compare their step times and breakdowns.
    Bench {
        /// Scenario file (TOML).
        scenario: PathBuf,
        /// Steps per mode.
        #[arg(long, default_value_t = 5)]
        steps: u32,
        /// Only this QP backend (default: both, side by side).
        #[arg(long, value_enum)]
        qp_backend: Option<QpBackendArg>,
    },
    /// Per-step time of chains of 8 to 64 agents as processes (the scale benchmark).
    Scale {
        /// The scenario whose first two agents make the chain.
        #[arg(default_value = "scenarios/satellites_short.toml")]
        scenario: PathBuf,
        /// Chain lengths.
        #[arg(long, value_delimiter = ',', default_values_t = [8usize, 16, 32, 64])]
        agents: Vec<usize>,
        /// Steps per chain.
        #[arg(long, default_value_t = 3)]
        steps: u32,
    },
    /// Draw the run's figures again from its recorded files.
    Plot {
        /// The run folder.
        run: PathBuf,
        /// Agent whose angle is subtracted in theta_rel.svg.
        #[arg(long, default_value_t = 3)]
        relative_to: u32,
    },
    /// Print the communication graph of every topology epoch.
    Graph {
        /// Scenario file (TOML).
        scenario: PathBuf,
        /// Also write Graphviz DOT here.
        #[arg(long)]
        dot: Option<PathBuf>,
    },
    /// Validate a scenario file and print its resolved form.
    Check {
        /// Scenario file (TOML).
        scenario: PathBuf,
    },
    /// Design the quadrotors' reference-generic terminal ingredients (LMIs, offline) and
    /// write them with their inputs (needs the `terminal-design` feature: BLAS/LAPACK).
    TerminalDesign {
        /// Output file.
        #[arg(default_value = "scenarios/quadrotors.terminal.json")]
        out: PathBuf,
    },
}

/// `--transport`: what carries a process run's messages.
// No doc comments on the variants: clap would turn them into a longer `--help`.
#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Transport {
    Shm,
    Zenoh,
}

/// `--qp-backend`: the scenario's [`QpBackendKind`] as the command line spells it. A
/// wrapper rather than a `ValueEnum` derive on `QpBackendKind`, which would give the
/// protocol crate a clap dependency for one enum; its variants are in the order of the
/// help's `[possible values: clarabel, active-set]`.
#[derive(Clone, Copy, ValueEnum)]
enum QpBackendArg {
    Clarabel,
    ActiveSet,
}

impl From<QpBackendArg> for QpBackendKind {
    fn from(a: QpBackendArg) -> Self {
        match a {
            QpBackendArg::Clarabel => QpBackendKind::Clarabel,
            QpBackendArg::ActiveSet => QpBackendKind::ActiveSet,
        }
    }
}

fn main() {
    dyncoop_protocol::transport::configure_zenoh_runtime();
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
            qp_backend,
            record,
            transport,
            zenoh_listen,
            remote_agents,
            live,
        } => {
            let s = load_with_backend(&scenario, qp_backend.map(Into::into))?;
            let zenoh = transport == Transport::Zenoh;
            if !zenoh && (zenoh_listen.is_some() || !remote_agents.is_empty()) {
                anyhow::bail!("--zenoh-listen and --remote-agents need --transport zenoh");
            }
            let opts = RunOptions {
                steps,
                out,
                progress: true,
                record,
                network: dyncoop_launcher::Network {
                    zenoh,
                    listen: zenoh_listen,
                    remote_agents,
                },
                live,
            };
            let (summary, dir) = if in_process {
                run_in_process(&s, &opts)?
            } else {
                let stop = Arc::new(AtomicBool::new(false));
                let flag = stop.clone();
                ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst))?;
                run_processes(&s, &opts, stop)?
            };
            print!("{}", dyncoop_launcher::report::end_of_run(&summary, &dir));
        }
        Command::Remove { run, agents } => {
            dyncoop_launcher::remote::remove(&run, &agents)?;
            println!("agents {agents:?} leave {} at the next step", run.display());
        }
        Command::Replay { run, agent } => {
            print!("{}", dyncoop_launcher::replay::replay(&run, agent)?);
        }
        Command::Traffic { run } => {
            print!("{}", dyncoop_launcher::traffic::table(&run)?);
        }
        Command::Bench {
            scenario,
            steps,
            qp_backend,
        } => {
            let s = load_with_backend(&scenario, qp_backend.map(Into::into))?;
            let backends = match qp_backend {
                Some(_) => vec![s.mpc.qp_backend],
                None => vec![QpBackendKind::ActiveSet, QpBackendKind::Clarabel],
            };
            print!(
                "{}",
                dyncoop_launcher::bench::compare(&s, steps, &backends)?
            );
        }
        Command::Scale {
            scenario,
            agents,
            steps,
        } => {
            let s = load_with_backend(&scenario, None)?;
            print!("{}", dyncoop_launcher::bench::scale(&s, &agents, steps)?);
        }
        Command::Plot { run, relative_to } => {
            for p in dyncoop_launcher::plot::plot_run(&run, relative_to)? {
                println!("{}", p.display());
            }
        }
        Command::Graph { scenario, dot } => {
            let s = Scenario::load(&scenario)?;
            print!("{}", dyncoop_launcher::report::graph_text(&s));
            if let Some(path) = dot {
                std::fs::write(&path, dyncoop_launcher::report::graph_dot(&s))
                    .map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))?;
            }
        }
        Command::Check { scenario } => {
            let s = Scenario::load(&scenario)?;
            dyncoop_agent::kinds::check(&s).map_err(|e| anyhow::anyhow!(e))?;
            print!("{}", s.to_toml());
        }
        Command::TerminalDesign { out } => terminal_design(&out)?,
    }
    Ok(())
}

#[cfg(feature = "terminal-design")]
fn terminal_design(out: &std::path::Path) -> anyhow::Result<()> {
    use dyncoop_agent::kinds::quadrotors::{design_terminal, TerminalInputs};
    let started = std::time::Instant::now();
    let cached = design_terminal(&TerminalInputs::paper()).map_err(|e| anyhow::anyhow!(e))?;
    std::fs::write(out, serde_json::to_string_pretty(&cached)? + "\n")
        .map_err(|e| anyhow::anyhow!("writing {}: {e}", out.display()))?;
    println!(
        "terminal design written to {} in {:.1} s: alpha = {:e}",
        out.display(),
        started.elapsed().as_secs_f64(),
        cached.terminal.alpha
    );
    Ok(())
}

#[cfg(not(feature = "terminal-design"))]
fn terminal_design(_out: &std::path::Path) -> anyhow::Result<()> {
    anyhow::bail!(
        "this launcher was built without the terminal design; it needs BLAS and LAPACK \
         (Debian: apt-get install libopenblas-dev libgfortran-12-dev), then \
         cargo run --release -p dyncoop-launcher --features terminal-design -- terminal-design"
    )
}

/// Load a scenario and apply `--qp-backend`.
fn load_with_backend(
    path: &std::path::Path,
    backend: Option<QpBackendKind>,
) -> anyhow::Result<Scenario> {
    let mut s = Scenario::load(path)?;
    dyncoop_agent::kinds::check(&s).map_err(|e| anyhow::anyhow!(e))?;
    if let Some(b) = backend {
        s.mpc.qp_backend = b;
    }
    Ok(s)
}
