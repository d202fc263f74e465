//! The per-run namespace: everything a run's endpoints share (prefix and folder, limits,
//! secret, recording, Zenoh router), and what the launcher hands its children of it.

use super::secret::{secret_from_env, secret_hex, Secret, SecretError, SECRET_ENV};

/// The per-run namespace.
#[derive(Debug, Clone)]
pub struct RunNamespace {
    /// Prefix of every shared-memory object and file.
    pub prefix: String,
    /// Root folder of iceoryx2's files for this run.
    pub root: String,
    /// Agents of the run: iceoryx2's per-service limits are derived from it.
    pub agents: usize,
    /// The run's secret: every message carries it, and a message without it is dropped.
    pub secret: Secret,
    /// Messages a subscriber holds per publisher ([`buffer_for`]).
    pub buffer: usize,
    /// Where each endpoint records what it sends and receives (`launcher run --record`).
    pub record_dir: Option<std::path::PathBuf>,
    /// The run's messages go over Zenoh instead of shared memory (`--transport zenoh`).
    pub zenoh: Option<ZenohSpec>,
}

/// How an endpoint reaches the run's Zenoh network.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ZenohSpec {
    /// The launcher: a router listening on these Zenoh endpoints (`tcp/<ip>:<port>`).
    Router {
        /// Listen endpoints.
        listen: Vec<String>,
    },
    /// Every other process: a client of the router at these endpoints.
    Client {
        /// Router endpoints.
        connect: Vec<String>,
    },
}

impl ZenohSpec {
    /// The endpoints a process on the launcher's host connects to, for a router spec:
    /// an unspecified listen address (`0.0.0.0`) is reached on loopback.
    pub fn local_connect(&self) -> Vec<String> {
        match self {
            ZenohSpec::Router { listen } => listen
                .iter()
                .map(|l| l.replace("/0.0.0.0:", "/127.0.0.1:"))
                .collect(),
            ZenohSpec::Client { connect } => connect.clone(),
        }
    }
}

/// The environment variable that tells a run's processes to use Zenoh, and the router's
/// endpoints (comma-separated, e.g. `tcp/127.0.0.1:7447`).
pub const ZENOH_ENV: &str = "DYNCOOP_ZENOH_CONNECT";

/// The environment variable that tells a run's processes to record their traffic, and
/// where (a folder; each process writes `<name>.jsonl` there).
pub const RECORD_ENV: &str = "DYNCOOP_RECORD";

/// The subscriber buffer for agents with up to `degree` neighbours: a neighbour that is an
/// iteration ahead has sent a proposal to each of its neighbours and a reply (all of them
/// reach every subscriber), twice over for slack, plus the history; at least [`BUFFER`].
pub fn buffer_for(degree: usize) -> usize {
    BUFFER.max(2 * (degree + 1) + HISTORY)
}

/// Most agents of a process run. Every service may have a subscriber per agent (the limits
/// are static), so the shared memory a run reserves grows with the square of its agents;
/// `launcher scale` measures runs of up to 64.
pub const MAX_AGENTS: usize = 128;

/// Messages a subscriber may hold per publisher before the oldest is overwritten. A
/// neighbour is at most an ADMM iteration or two ahead of a receiver (each iteration needs
/// the receiver's reply), so a few of its messages are in flight (a proposal per
/// neighbour and a reply per iteration); 32 leaves an order of magnitude of slack. Agents
/// farther away in the graph may run further ahead, and their messages may be overwritten:
/// the receiver drops them unread anyway. The run's shared memory grows with it (each
/// publisher holds `subscribers × BUFFER` samples): 256 made a chain of 16 satellites use
/// 409 MB.
pub(super) const BUFFER: usize = 32;

/// Messages an endpoint keeps for subscribers that connect later: iceoryx2's publisher
/// history, and the Zenoh endpoint's answer to a history query. An agent subscribes to
/// a new neighbour only when the topology makes it one, and that neighbour may have sent
/// its first messages of the new epoch (its plan) before: they arrive from this history.
/// A neighbour sends at most its plan and a few keep-alives before it needs the newcomer's
/// plan, so a few messages suffice.
pub const HISTORY: usize = 8;

impl RunNamespace {
    /// The namespace of run `run` (a hash of the run folder) with `agents` agents. Every
    /// process of the run must give the same count: the services' limits follow from it.
    ///
    /// Kept short on purpose: iceoryx2's listener sockets live at `root + prefix + id`, and
    /// a Unix socket path has 108 bytes.
    pub fn for_run(run: u64, agents: usize) -> Self {
        let prefix = format!("dc{:012x}_", run & 0xffff_ffff_ffff);
        Self {
            root: format!("/tmp/dyncoop/{prefix}/"),
            prefix,
            agents,
            secret: [0; 16],
            buffer: BUFFER,
            record_dir: None,
            zenoh: None,
        }
    }

    /// The same namespace with what the launcher hands its children in the environment:
    /// the run's secret (required), whether to record traffic ([`RECORD_ENV`]) and
    /// whether to use Zenoh, through which router ([`ZENOH_ENV`]).
    pub fn with_env(mut self) -> Result<Self, SecretError> {
        self.secret = secret_from_env()?;
        self.record_dir = std::env::var_os(RECORD_ENV).map(std::path::PathBuf::from);
        if let Ok(v) = std::env::var(ZENOH_ENV) {
            self.zenoh = Some(ZenohSpec::Client {
                connect: v.split(',').map(|e| e.trim().to_string()).collect(),
            });
        }
        Ok(self)
    }

    /// The environment that hands this namespace's secret, recording and Zenoh router to
    /// a child process, which takes it up with [`with_env`](Self::with_env).
    pub fn child_env(&self) -> Vec<(&'static str, String)> {
        let mut env = vec![(SECRET_ENV, secret_hex(&self.secret))];
        if let Some(d) = &self.record_dir {
            env.push((RECORD_ENV, d.display().to_string()));
        }
        if let Some(z) = &self.zenoh {
            env.push((ZENOH_ENV, z.local_connect().join(",")));
        }
        env
    }

    /// The same namespace over Zenoh.
    pub fn with_zenoh(mut self, spec: ZenohSpec) -> Self {
        self.zenoh = Some(spec);
        self
    }

    /// The run's Zenoh key prefix.
    pub fn run_key(&self) -> String {
        format!("dyncoop/{}", self.prefix.trim_end_matches('_'))
    }

    /// The same namespace, recording every endpoint's traffic into `dir`.
    pub fn with_recording(mut self, dir: std::path::PathBuf) -> Self {
        self.record_dir = Some(dir);
        self
    }

    /// The namespace of run `run` of scenario `s` (its agent count and the buffer for its
    /// largest degree), as every process of the run makes it.
    pub fn for_scenario(run: u64, s: &crate::Scenario) -> Self {
        let mut ns = Self::for_run(run, s.agents.len());
        ns.buffer = buffer_for(s.max_degree());
        ns
    }

    /// The same namespace with the run's secret.
    pub fn with_secret(mut self, secret: Secret) -> Self {
        self.secret = secret;
        self
    }

    /// Subscribers of one service: every agent's is heard by the other agents, the plant
    /// and the launcher; the launcher's also by `launcher remove`; and spares for tools
    /// and tests that open further endpoints (the hostile-message test opens three).
    pub fn max_subscribers(&self) -> usize {
        self.agents + 5
    }

    /// Create the namespace's root folder owner-only (iceoryx2 would make it readable by
    /// others), or make it so.
    pub fn private_root(&self) -> std::io::Result<()> {
        use std::os::unix::fs::PermissionsExt;
        std::fs::create_dir_all(&self.root)?;
        std::fs::set_permissions(&self.root, std::fs::Permissions::from_mode(0o700))
    }
}
