//! Progress of a run: a bar on a terminal, plain periodic lines otherwise (logs, CI).

use indicatif::{ProgressBar, ProgressStyle};
use std::io::IsTerminal;
use std::time::Instant;

/// Reports step completions.
pub struct Progress {
    enabled: bool,
    bar: Option<ProgressBar>,
    total: u32,
    every: u32,
    started: Instant,
}

impl Progress {
    /// Progress over `total` steps; silent when `enabled` is false.
    pub fn new(total: u32, enabled: bool) -> Self {
        let bar = (enabled && std::io::stdout().is_terminal()).then(|| {
            let b = ProgressBar::new(total as u64);
            b.set_style(
                ProgressStyle::with_template(
                    "{bar:40} {pos}/{len} steps  {per_sec}  ETA {eta}  {msg}",
                )
                .expect("static template"),
            );
            b
        });
        Self {
            enabled,
            bar,
            total,
            every: if enabled {
                (total / 20).max(1)
            } else {
                u32::MAX
            },
            started: Instant::now(),
        }
    }

    /// Step `done` (1-based count) finished; its solve took `step_s` seconds.
    pub fn step(&self, done: u32, step_s: f64, cooperation: f64) {
        if let Some(b) = &self.bar {
            b.set_position(done as u64);
            b.set_message(format!(
                "last step {step_s:.2} s, cooperation {cooperation:.4e}"
            ));
        } else if self.enabled && (done.is_multiple_of(self.every) || done == self.total) {
            let rate = done as f64 / self.started.elapsed().as_secs_f64().max(1e-9);
            let eta = (self.total - done) as f64 / rate.max(1e-12);
            println!("step {done}/{}  {rate:.3} steps/s  ETA {eta:.0} s  last step {step_s:.2} s  cooperation {cooperation:.4e}", self.total);
        }
    }

    /// Remove the bar.
    pub fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}
