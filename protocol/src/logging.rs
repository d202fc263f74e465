//! Process logging: `tracing` events as JSON lines in a file of the run folder.

use std::path::Path;

/// Log JSON lines to `path`, filtered by `RUST_LOG` (default `info`, with Zenoh's own
/// messages from `warn` up: it logs every session's opening and closing at `info`).
pub fn init_json(path: &Path) -> std::io::Result<()> {
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)?;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| "info,zenoh=warn".into());
    tracing_subscriber::fmt()
        .json()
        .with_env_filter(filter)
        .with_writer(std::sync::Mutex::new(file))
        .with_ansi(false)
        .init();
    Ok(())
}
