//! Noticing that the launcher which started this process is gone.

/// Notices when the launcher that started this process is gone (the process was
/// re-parented), so children of a killed launcher end instead of waiting forever.
#[derive(Debug, Clone, Copy)]
pub struct ParentWatch {
    parent: u32,
}

impl ParentWatch {
    /// Remember the current parent.
    pub fn new() -> Self {
        Self {
            parent: std::os::unix::process::parent_id(),
        }
    }

    /// Whether the parent has exited.
    pub fn parent_gone(&self) -> bool {
        std::os::unix::process::parent_id() != self.parent
    }
}

impl Default for ParentWatch {
    fn default() -> Self {
        Self::new()
    }
}
