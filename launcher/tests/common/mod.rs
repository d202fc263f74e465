//! What the launcher's integration tests share.

use std::path::{Path, PathBuf};

/// A test's own run folder under the system's temporary directory, made empty on
/// creation. It is removed when the test passes and kept when it fails (a panic is
/// unwinding), so a failure leaves its logs, records and figures to look at while
/// passing runs leave nothing behind.
pub struct RunDir(PathBuf);

impl RunDir {
    /// `dyncoop-<name>-<pid>`: the process id keeps concurrent test binaries apart.
    pub fn new(name: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("dyncoop-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Self(dir)
    }
}

impl std::ops::Deref for RunDir {
    type Target = Path;

    fn deref(&self) -> &Path {
        &self.0
    }
}

impl Drop for RunDir {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("kept the failed test's run folder {}", self.0.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}
