//! Shared-memory endpoints over iceoryx2: one per process.
//!
//! Every process `P` publishes on the publish-subscribe service `data/P` and is woken
//! through the event service `event/P`. A sender publishes once and notifies each intended
//! receiver; receivers drain all their subscriptions when woken and filter by header. Each
//! run has its own iceoryx2 prefix and root folder, configured in code (no config file),
//! so runs and parallel tests never see each other's services.

use crate::{decode, encode, Message};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// Why an endpoint operation failed.
#[derive(Debug, thiserror::Error)]
#[error("iceoryx2 {what}: {detail}")]
pub struct IpcError {
    /// The operation.
    pub what: &'static str,
    /// The underlying error.
    pub detail: String,
}

fn err<E: std::fmt::Debug>(what: &'static str) -> impl Fn(E) -> IpcError {
    move |e| IpcError {
        what,
        detail: format!("{e:?}"),
    }
}

/// The per-run iceoryx2 namespace.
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
    pub zenoh: Option<crate::zenoh_link::ZenohSpec>,
}

/// The environment variable that tells a run's processes to use Zenoh, and the router's
/// endpoints (comma-separated, e.g. `tcp/127.0.0.1:7447`).
pub const ZENOH_ENV: &str = "DYNCOOP_ZENOH_CONNECT";

/// The environment variable that tells a run's processes to record their traffic, and
/// where (a folder; each process writes `<name>.jsonl` there).
pub const RECORD_ENV: &str = "DYNCOOP_RECORD";

/// One process's record of its traffic: a JSON line per message sent or received, with
/// the time (ns since the Unix epoch), the direction, this process, its peers and the
/// decoded message. Written through at once, so a killed process loses nothing it handled.
struct Recorder {
    out: std::fs::File,
    name: String,
}

impl Recorder {
    fn create(dir: &std::path::Path, name: &str) -> Result<Self, IpcError> {
        let out = std::fs::File::create(dir.join(format!("{name}.jsonl")))
            .map_err(err("traffic record"))?;
        Ok(Self {
            out,
            name: name.to_string(),
        })
    }

    fn record(&mut self, direction: &str, peers: &[&str], m: &Message) {
        use std::io::Write;
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        let line = serde_json::json!({
            "t": t,
            "direction": direction,
            "process": self.name,
            "peers": peers,
            "kind": m.payload.kind().name(),
            "message": m,
        });
        let mut text = line.to_string();
        text.push('\n');
        if let Err(e) = self.out.write_all(text.as_bytes()) {
            tracing::warn!(error = %e, "could not record a message");
        }
    }
}

/// The subscriber buffer for agents with up to `degree` neighbours: a neighbour that is an
/// iteration ahead has sent a proposal to each of its neighbours and a reply (all of them
/// reach every subscriber), twice over for slack, plus the history; at least [`BUFFER`].
pub fn buffer_for(degree: usize) -> usize {
    BUFFER.max(2 * (degree + 1) + HISTORY)
}

/// 128 random bits the launcher makes per run and hands to its children in the
/// environment ([`SECRET_ENV`], not the command line, which every local user can read);
/// `launcher remove` reads it from the run folder's owner-only `run.secret`.
pub type Secret = [u8; 16];

/// The environment variable that hands a run's secret to its processes (hex).
pub const SECRET_ENV: &str = "DYNCOOP_RUN_SECRET";

/// A new secret from the operating system's random source.
pub fn new_secret() -> std::io::Result<Secret> {
    use std::io::Read;
    let mut s = [0u8; 16];
    std::fs::File::open("/dev/urandom")?.read_exact(&mut s)?;
    Ok(s)
}

/// The secret as 32 hex digits.
pub fn secret_hex(s: &Secret) -> String {
    s.iter().map(|b| format!("{b:02x}")).collect()
}

/// The secret from 32 hex digits.
pub fn parse_secret(hex: &str) -> Option<Secret> {
    let hex = hex.trim();
    if hex.len() != 32 || !hex.is_ascii() {
        return None;
    }
    let mut s = [0u8; 16];
    for (k, b) in s.iter_mut().enumerate() {
        *b = u8::from_str_radix(&hex[2 * k..2 * k + 2], 16).ok()?;
    }
    Some(s)
}

/// The secret handed over in [`SECRET_ENV`] (the processes the launcher starts).
pub fn secret_from_env() -> Result<Secret, IpcError> {
    let v = std::env::var(SECRET_ENV).map_err(|e| IpcError {
        what: "run secret",
        detail: format!(
            "{SECRET_ENV}: {e} (the launcher hands it to the processes it starts; an agent \
             started by hand takes --secret-file <run folder>/run.secret)"
        ),
    })?;
    parse_secret(&v).ok_or_else(|| IpcError {
        what: "run secret",
        detail: format!("{SECRET_ENV} is not 32 hex digits"),
    })
}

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
    pub fn with_env(mut self) -> Result<Self, IpcError> {
        self.secret = secret_from_env()?;
        self.record_dir = std::env::var_os(RECORD_ENV).map(std::path::PathBuf::from);
        if let Ok(v) = std::env::var(ZENOH_ENV) {
            self.zenoh = Some(crate::zenoh_link::ZenohSpec::Client {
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
    pub fn with_zenoh(mut self, spec: crate::zenoh_link::ZenohSpec) -> Self {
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

    /// The iceoryx2 configuration for this namespace.
    pub fn config(&self) -> Result<Config, IpcError> {
        let mut c = Config::default();
        c.global.prefix = FileName::new(self.prefix.as_bytes()).map_err(err("prefix"))?;
        c.global
            .set_root_path(&Path::new(self.root.as_bytes()).map_err(err("root path"))?);
        // Every process of the run may open every service: the agents, the plant, the
        // launcher, `launcher remove` and spares (as for the subscribers).
        let nodes = self.agents + 8;
        let ps = &mut c.defaults.publish_subscribe;
        ps.max_publishers = 2;
        ps.max_subscribers = self.max_subscribers();
        ps.max_nodes = nodes;
        ps.subscriber_max_buffer_size = self.buffer;
        ps.subscriber_max_borrowed_samples = 4;
        ps.publisher_max_loaned_samples = 4;
        ps.publisher_history_size = HISTORY;
        ps.publisher_allocation_strategy = AllocationStrategy::PowerOfTwo;
        c.defaults.event.max_notifiers = nodes;
        c.defaults.event.max_listeners = 2;
        c.defaults.event.max_nodes = nodes;
        Ok(c)
    }

    /// Make this namespace's configuration iceoryx2's process-wide one (once per process).
    ///
    /// iceoryx2 falls back to its global configuration on a few internal paths (cleaning
    /// up a dead node whose details cannot be read); left unset, it then searches for a
    /// config file and prints "No config file was loaded" on stderr. iceoryx2 takes a global
    /// configuration only from a file, so the one made here in code is written to the
    /// namespace's root folder first. A failure is logged and changes nothing else.
    pub fn install_global_config(&self) {
        static ONCE: std::sync::Once = std::sync::Once::new();
        ONCE.call_once(|| {
            let path = format!("{}iceoryx2.toml", self.root);
            let written = self
                .config()
                .map_err(|e| e.to_string())
                .and_then(|c| toml::to_string(&c).map_err(|e| e.to_string()))
                .and_then(|text| {
                    // Written whole and renamed into place: every process of the run writes
                    // it, and none may read another's half-written file.
                    let tmp = format!("{path}.{}", std::process::id());
                    self.private_root()
                        .and_then(|()| std::fs::write(&tmp, text))
                        .and_then(|()| std::fs::rename(&tmp, &path))
                        .map_err(|e| e.to_string())
                });
            let installed = written.and_then(|()| {
                let file = FilePath::new(path.as_bytes()).map_err(|e| format!("{e:?}"))?;
                Config::setup_global_config_from_file(&file)
                    .map(|_| ())
                    .map_err(|e| format!("{e:?}"))
            });
            if let Err(e) = installed {
                tracing::debug!(error = %e, "iceoryx2's global configuration was not installed");
            }
        });
    }

    /// Create the namespace's root folder owner-only (iceoryx2 would make it readable by
    /// others), or make it so.
    pub fn private_root(&self) -> std::io::Result<()> {
        use std::os::unix::fs::PermissionsExt;
        std::fs::create_dir_all(&self.root)?;
        std::fs::set_permissions(&self.root, std::fs::Permissions::from_mode(0o700))
    }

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
    pub fn clean_dead_nodes(&self) -> Result<(usize, usize), IpcError> {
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
        .map_err(err("node list"))?;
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

/// How long a namespace folder must stay unchanged before [`RunNamespace::clean_stale_runs`]
/// may take it for a dead run's.
pub const STALE_AFTER: Duration = Duration::from_secs(30);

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
const BUFFER: usize = 32;

/// Messages a publisher keeps for subscribers that connect later. An agent subscribes to
/// a new neighbour only when the topology makes it one, and that neighbour may have sent
/// its first messages of the new epoch (its plan) before: they arrive from this history.
/// A neighbour sends at most its plan and a few keep-alives before it needs the newcomer's
/// plan, so a few messages suffice.
const HISTORY: usize = 8;
const INITIAL_SLICE: usize = 16 << 10;

/// Messages a process dropped (malformed, without the secret, from a sender that may not
/// send them, of the wrong shape), per sender. Each sender is logged once, with the
/// reason of its first dropped message, so that a flood does not flood the log; the counts
/// go to `summary.json` (`per_step.dropped_messages`).
#[derive(Debug, Default)]
pub struct DropCounter {
    counts: BTreeMap<String, u64>,
    logged: std::collections::BTreeSet<String>,
}

impl DropCounter {
    /// Count a message from `sender` dropped for `reason`.
    pub fn drop(&mut self, sender: &str, reason: &str) {
        *self.counts.entry(sender.to_string()).or_default() += 1;
        if self.logged.insert(sender.to_string()) {
            tracing::warn!(from = %sender, reason, "dropping messages from this sender (logged once per sender; counted in summary.json)");
        }
    }

    /// The counts since the last call.
    pub fn take(&mut self) -> BTreeMap<String, u64> {
        std::mem::take(&mut self.counts)
    }
}

/// One process's endpoint: the run's secret on every message, the recording, and a link
/// that carries the bytes — iceoryx2's shared memory, or Zenoh
/// ([`crate::zenoh_link`]) when the run's namespace says so.
pub struct Endpoint {
    name: String,
    link: Link,
    /// Prefixed to every message sent, required of every message received.
    secret: Secret,
    /// Records the traffic, if the run does.
    recorder: Option<Recorder>,
    /// Bytes sent and received, for the traffic log.
    pub bytes_sent: u64,
}

// One per process: the variants' sizes do not matter.
#[allow(clippy::large_enum_variant)]
enum Link {
    Shm(ShmLink),
    Zenoh(crate::zenoh_link::ZenohLink),
}

impl Endpoint {
    /// Create the endpoint `name` (e.g. `agent-3`, `plant`, `launcher`) in `ns`.
    pub fn new(ns: &RunNamespace, name: &str) -> Result<Self, IpcError> {
        let link = match &ns.zenoh {
            Some(z) => Link::Zenoh(crate::zenoh_link::ZenohLink::new(ns.run_key(), z, name)?),
            None => Link::Shm(ShmLink::new(ns, name)?),
        };
        Ok(Self {
            name: name.to_string(),
            link,
            secret: ns.secret,
            recorder: match &ns.record_dir {
                Some(d) => Some(Recorder::create(d, name)?),
                None => None,
            },
            bytes_sent: 0,
        })
    }

    /// This endpoint's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Subscribe to `peer`'s messages and be able to wake it.
    pub fn connect(&mut self, peer: &str) -> Result<(), IpcError> {
        match &mut self.link {
            Link::Shm(l) => l.connect(peer),
            Link::Zenoh(l) => l.connect(peer),
        }
    }

    /// Publish `msg` once and wake the endpoints in `wake`. Returns the encoded size.
    pub fn send(&mut self, msg: &Message, wake: &[&str]) -> Result<usize, IpcError> {
        let mut bytes = self.secret.to_vec();
        bytes.extend_from_slice(&encode(msg));
        let len = bytes.len();
        match &mut self.link {
            Link::Shm(l) => l.send(&bytes, wake)?,
            Link::Zenoh(l) => l.send(bytes)?,
        }
        if let Some(r) = self.recorder.as_mut() {
            r.record("send", wake, msg);
        }
        self.bytes_sent += len as u64;
        Ok(len)
    }

    /// Stop hearing `peer` (a neighbour no longer).
    pub fn disconnect(&mut self, peer: &str) {
        match &mut self.link {
            Link::Shm(l) => l.disconnect(peer),
            Link::Zenoh(l) => l.disconnect(peer),
        }
    }

    /// Whether `peer` is heard.
    pub fn is_connected(&self, peer: &str) -> bool {
        match &self.link {
            Link::Shm(l) => l.subscribers.contains_key(peer),
            Link::Zenoh(l) => l.is_connected(peer),
        }
    }

    /// Wake `peer` without a message (so that it hands a new subscriber its history).
    /// Over Zenoh nothing needs waking: every message wakes its receivers through their
    /// subscriptions, and a new subscriber fetches the history itself.
    pub fn wake(&self, peer: &str) {
        match &self.link {
            Link::Shm(l) => l.wake(peer),
            Link::Zenoh(_) => {}
        }
    }

    /// Everything received so far, without waiting: `(peer, bytes, message or decode error)`.
    pub fn drain(&mut self) -> Vec<(String, usize, Result<Message, crate::DecodeError>)> {
        let mut out = Vec::new();
        let secret = self.secret;
        let recorder = &mut self.recorder;
        let mut take = |peer: &str, p: &[u8]| {
            let m = match p.split_at_checked(secret.len()) {
                Some((s, body)) if s == secret => decode(body),
                _ => Err(crate::DecodeError::Unauthenticated),
            };
            if let (Some(r), Ok(m)) = (recorder.as_mut(), &m) {
                r.record("recv", &[peer], m);
            }
            out.push((peer.to_string(), p.len(), m));
        };
        match &mut self.link {
            Link::Shm(l) => l.drain(&mut take),
            Link::Zenoh(l) => l.drain(&mut take),
        }
        out
    }

    /// Endpoints of the run that went away since the last call, as far as the link can
    /// tell: Zenoh's liveliness tokens vanish with their process, also on another host.
    /// (Shared memory reports none: its processes are the launcher's children, which it
    /// reaps.)
    pub fn departed(&mut self) -> Vec<String> {
        match &mut self.link {
            Link::Shm(_) => Vec::new(),
            Link::Zenoh(l) => l.departed(),
        }
    }

    /// Block until woken or `timeout` passes (no busy waiting). Returns whether woken.
    pub fn wait(&self, timeout: Duration) -> bool {
        match &self.link {
            Link::Shm(l) => l.wait(timeout),
            Link::Zenoh(l) => l.wait(timeout),
        }
    }

    /// Wait until `until`, woken early by a notification. Returns false if the time is up.
    pub fn wait_until(&self, until: Instant) -> bool {
        let left = until.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return false;
        }
        self.wait(left);
        Instant::now() < until
    }
}

/// The shared-memory link: the publish-subscribe service `data/<name>` and the event
/// service `event/<name>` per endpoint.
struct ShmLink {
    node: Node<ipc::Service>,
    publisher: Publisher<ipc::Service, [u8], ()>,
    listener: Listener<ipc::Service>,
    subscribers: BTreeMap<String, Subscriber<ipc::Service, [u8], ()>>,
    notifiers: BTreeMap<String, Notifier<ipc::Service>>,
    /// Subscriber buffer size.
    buffer: usize,
}

impl ShmLink {
    fn new(ns: &RunNamespace, name: &str) -> Result<Self, IpcError> {
        ns.install_global_config();
        // Also after a clean-up removed the folder that the configuration went into.
        ns.private_root().map_err(err("namespace folder"))?;
        let c = ns.config()?;
        let node = NodeBuilder::new()
            .name(&NodeName::new(name).map_err(err("node name"))?)
            .config(&c)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(err("node"))?;
        let data = node
            .service_builder(&service(&format!("data/{name}"))?)
            .publish_subscribe::<[u8]>()
            .open_or_create()
            .map_err(err("data service"))?;
        let publisher = data
            .publisher_builder()
            .initial_max_slice_len(INITIAL_SLICE)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(err("publisher"))?;
        let ev = node
            .service_builder(&service(&format!("event/{name}"))?)
            .event()
            .open_or_create()
            .map_err(err("event service"))?;
        let listener = ev.listener_builder().create().map_err(err("listener"))?;
        Ok(Self {
            node,
            publisher,
            listener,
            subscribers: BTreeMap::new(),
            notifiers: BTreeMap::new(),
            buffer: ns.buffer,
        })
    }

    fn connect(&mut self, peer: &str) -> Result<(), IpcError> {
        if self.subscribers.contains_key(peer) {
            return Ok(());
        }
        let data = self
            .node
            .service_builder(&service(&format!("data/{peer}"))?)
            .publish_subscribe::<[u8]>()
            .open_or_create()
            .map_err(err("peer data service"))?;
        let sub = data
            .subscriber_builder()
            .buffer_size(self.buffer)
            .create()
            .map_err(err("subscriber"))?;
        let ev = self
            .node
            .service_builder(&service(&format!("event/{peer}"))?)
            .event()
            .open_or_create()
            .map_err(err("peer event service"))?;
        let notifier = ev.notifier_builder().create().map_err(err("notifier"))?;
        self.subscribers.insert(peer.to_string(), sub);
        self.notifiers.insert(peer.to_string(), notifier);
        Ok(())
    }

    fn send(&mut self, bytes: &[u8], wake: &[&str]) -> Result<(), IpcError> {
        let sample = self
            .publisher
            .loan_slice_uninit(bytes.len())
            .map_err(err("loan"))?;
        let sample = sample.write_from_slice(bytes);
        sample.send().map_err(err("send"))?;
        for w in wake {
            self.wake(w);
        }
        Ok(())
    }

    fn disconnect(&mut self, peer: &str) {
        self.subscribers.remove(peer);
        self.notifiers.remove(peer);
    }

    fn wake(&self, peer: &str) {
        if let Some(n) = self.notifiers.get(peer) {
            // A peer that is gone cannot be woken; its departure is handled elsewhere.
            let _ = n.notify();
        }
    }

    fn drain(&mut self, take: &mut dyn FnMut(&str, &[u8])) {
        for (peer, sub) in &self.subscribers {
            loop {
                match sub.receive() {
                    Ok(Some(sample)) => take(peer, sample.payload()),
                    Ok(None) => break,
                    Err(e) => {
                        tracing::warn!(peer = %peer, error = ?e, "receive failed");
                        break;
                    }
                }
            }
        }
    }

    fn wait(&self, timeout: Duration) -> bool {
        // Hand the history to subscribers that connected since the last message (a new
        // neighbour waiting for our plan wakes us right after it connects).
        let _ = self.publisher.update_connections();
        let mut woken = false;
        match self.listener.timed_wait(|_| woken = true, timeout) {
            Ok(_) => {}
            // A signal (Ctrl-C) interrupts the wait; the caller's loop handles it.
            Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => woken = true,
            Err(e) => tracing::warn!(error = ?e, "event wait failed"),
        }
        woken
    }
}

fn service(name: &str) -> Result<ServiceName, IpcError> {
    ServiceName::new(name).map_err(err("service name"))
}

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

#[cfg(test)]
mod tests {
    use super::*;

    /// After the first endpoint of a process, iceoryx2's global configuration is a
    /// dyncoop namespace's (so its internal fall-backs never look for a config file).
    #[test]
    fn an_endpoint_installs_its_namespace_config_as_the_global_one_works() {
        let ns = RunNamespace::for_run(0x00c0_f1f0 ^ u64::from(std::process::id()), 5);
        let ep = Endpoint::new(&ns, "config-check").unwrap();
        let global = Config::global_config();
        let prefix = String::from_utf8_lossy(global.global.prefix.as_bytes()).to_string();
        assert!(prefix.starts_with("dc"), "global prefix {prefix:?}");
        assert_eq!(
            global.defaults.publish_subscribe.max_subscribers,
            ns.max_subscribers()
        );
        drop(ep);
        ns.remove_all();
    }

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
