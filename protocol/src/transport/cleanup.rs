//! Stale-resource clean-up: the shared memory and files of dead processes and dead runs.

use super::error::CleanError;
use super::namespace::{RunNamespace, BUFFER};
use iceoryx2::prelude::*;
use std::time::Duration;

/// How long a namespace folder must stay unchanged before [`RunNamespace::clean_stale_runs`]
/// may take it for a dead run's.
pub const STALE_AFTER: Duration = Duration::from_secs(30);

impl RunNamespace {
    /// The namespace with this prefix (as found under `/tmp/dyncoop`), for clean-up: its
    /// agent count is unknown, and clean-up does not depend on it.
    pub fn from_prefix(prefix: &str) -> Self {
        Self {
            root: format!("/tmp/dyncoop/{prefix}/"),
            prefix: prefix.to_string(),
            agents: 0,
            secret: [0; 16],
            buffer: BUFFER,
            record_dir: None,
            zenoh: None,
        }
    }

    /// Remove stale resources of dead processes of this namespace; returns (cleaned, alive).
    pub fn clean_dead_nodes(&self) -> Result<(usize, usize), CleanError> {
        let c = self.config()?;
        let (mut cleaned, mut alive) = (0, 0);
        Node::<ipc::Service>::list(&c, |state| {
            match state {
                NodeState::Dead(dead) => {
                    cleaned += dead.try_remove_stale_resources().is_ok() as usize
                }
                NodeState::Alive(_) => alive += 1,
                _ => {}
            }
            CallbackProgression::Continue
        })
        .map_err(|cause| CleanError::NodeList {
            root: self.root.clone(),
            cause,
        })?;
        Ok((cleaned, alive))
    }

    /// Clean every run namespace under `/tmp/dyncoop` whose processes are all dead
    /// (left behind by crashed or killed runs). Returns how many were removed.
    ///
    /// A namespace changed within the last [`STALE_AFTER`] is left alone: a run that is
    /// starting has its folder before its first node, and removing it then made that
    /// run's service creation fail (`UnableToCreateServiceTag`, seen with tests starting
    /// runs side by side).
    pub fn clean_stale_runs() -> usize {
        let mut removed = 0;
        if let Ok(entries) = std::fs::read_dir("/tmp/dyncoop") {
            for e in entries.flatten() {
                let recent = e
                    .metadata()
                    .and_then(|m| m.modified())
                    // A time in the future counts as recent.
                    .map(|t| t.elapsed().map_or(true, |age| age < STALE_AFTER))
                    .unwrap_or(true);
                if recent {
                    continue;
                }
                let ns = Self::from_prefix(&e.file_name().to_string_lossy());
                if matches!(ns.clean_dead_nodes(), Ok((_, 0))) {
                    ns.remove_all();
                    removed += 1;
                }
            }
        }
        removed
    }

    /// Remove everything of this namespace (after all processes ended).
    pub fn remove_all(&self) {
        let _ = self.clean_dead_nodes();
        if let Ok(entries) = std::fs::read_dir("/dev/shm") {
            for e in entries.flatten() {
                if e.file_name().to_string_lossy().starts_with(&self.prefix) {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
        let _ = std::fs::remove_dir_all(&self.root);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A namespace without live nodes is a dead run's only once it has stayed unchanged
    /// for a while: one that was just made (a run starting) is left alone.
    #[test]
    fn only_namespaces_unchanged_for_a_while_are_taken_for_dead_runs_works() {
        let ns = RunNamespace::for_run(0x5ea1_0000 ^ u64::from(std::process::id()), 1);
        ns.private_root().unwrap();
        let root = std::path::Path::new(&ns.root);
        RunNamespace::clean_stale_runs();
        assert!(root.exists(), "a namespace just made was removed");
        let old = std::time::SystemTime::now() - 2 * STALE_AFTER;
        std::fs::File::open(root)
            .unwrap()
            .set_modified(old)
            .unwrap();
        RunNamespace::clean_stale_runs();
        assert!(!root.exists(), "a dead run's namespace was kept");
    }
}
