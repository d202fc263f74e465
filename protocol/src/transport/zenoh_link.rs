//! The Zenoh link of an [`Endpoint`](super::Endpoint): the same messages (secret,
//! header, encoding) as over shared memory, carried by Zenoh, so that processes of a run
//! may sit on different hosts.
//!
//! The launcher's endpoint is a Zenoh router listening on a TCP endpoint; every other
//! process is a client of it. Under the run's key `dyncoop/<run>`:
//! - `data/<name>`: what endpoint `name` publishes (a subscriber per peer it hears);
//! - `history/<name>`: a queryable with `name`'s last [`HISTORY`] messages, which a new
//!   subscriber fetches (as iceoryx2's publisher history hands them to late subscribers);
//! - `alive/<name>`: `name`'s liveliness token, which vanishes when its process ends,
//!   also when it is killed or its host is cut off ([`ZenohLink::departed`]).
//!
//! Every message carries a sequence number in its Zenoh attachment, so that one that
//! arrives both live and from the history is delivered once.

use super::error::{ConnectError, OpenError, SendError, ZenohConfigError};
use super::namespace::{ZenohSpec, HISTORY};
use crate::ProcessName;
use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;
use zenoh::sample::SampleKind;
use zenoh::Wait;

/// Zenoh's thread pools for a process of a run: one worker each. Zenoh's defaults give
/// each of its five pools several threads, which compete for two cores with the run's own
/// work. Handing all pools over to one worker (fewer threads still) lost messages under
/// load in our tests — a process went silent at a step's start — so each pool keeps a
/// worker of its own. Call first thing in `main`, before any thread exists (it sets the
/// environment variable Zenoh reads); a value the user set is kept.
pub fn configure_runtime() {
    const VAR: &str = "ZENOH_RUNTIME";
    if std::env::var_os(VAR).is_none() {
        std::env::set_var(
            VAR,
            "(app: (worker_threads: 1), acc: (worker_threads: 1), tx: (worker_threads: 1), \
             rx: (worker_threads: 1), net: (worker_threads: 1))",
        );
    }
}

/// What the callbacks hand to the endpoint's thread.
#[derive(Default)]
struct Inbox {
    /// `(peer, sequence number, bytes)` in arrival order.
    items: VecDeque<(ProcessName, u64, Vec<u8>)>,
    /// Sequence numbers delivered per peer (recent ones only), against duplicates.
    seen: BTreeMap<ProcessName, BTreeSet<u64>>,
    /// A wake (or message) arrived since the last wait.
    woken: bool,
    /// Endpoints whose liveliness token vanished, not yet reported.
    departed: Vec<ProcessName>,
}

type Shared = Arc<(Mutex<Inbox>, Condvar)>;

/// The last messages sent, with their sequence numbers (the history queryable's answer);
/// `ZBytes` share the sent buffer, so keeping them copies nothing.
type History = Arc<Mutex<VecDeque<(u64, zenoh::bytes::ZBytes)>>>;

fn push(shared: &Shared, peer: ProcessName, seq: u64, bytes: Vec<u8>) {
    let (m, cv) = &**shared;
    let mut inbox = m.lock().unwrap_or_else(|e| e.into_inner());
    let seen = inbox.seen.entry(peer).or_default();
    // Only the last few are kept: a duplicate comes from the history, which is short, and
    // anything older than the oldest kept was delivered already.
    let full = seen.len() >= 4 * HISTORY;
    if full && seen.first().is_some_and(|&f| seq < f) {
        return;
    }
    if !seen.insert(seq) {
        return;
    }
    while seen.len() > 4 * HISTORY {
        seen.pop_first();
    }
    inbox.items.push_back((peer, seq, bytes));
    inbox.woken = true;
    cv.notify_all();
}

fn seq_of(attachment: Option<&zenoh::bytes::ZBytes>) -> Option<u64> {
    let b = attachment?.to_bytes();
    Some(u64::from_le_bytes(b.as_ref().try_into().ok()?))
}

/// One endpoint's Zenoh session and declarations.
pub(super) struct ZenohLink {
    session: zenoh::Session,
    key: String,
    name: ProcessName,
    publisher: String,
    seq: u64,
    history: History,
    subscribers: BTreeMap<ProcessName, zenoh::pubsub::Subscriber<()>>,
    shared: Shared,
    _queryable: zenoh::query::Queryable<()>,
    _alive: zenoh::liveliness::LivelinessToken,
    _watch: zenoh::pubsub::Subscriber<()>,
}

impl ZenohLink {
    /// Open endpoint `name`'s session in the run under key `key` (`dyncoop/<run>`).
    pub(super) fn new(key: String, spec: &ZenohSpec, name: ProcessName) -> Result<Self, OpenError> {
        let session = zenoh::open(config(spec)?)
            .wait()
            .map_err(|cause| OpenError::ZenohSession { name, cause })?;
        // Puts name their key in full rather than through a declared publisher: with a
        // declared one, the router's numeric key mapping could reach a receiver after the
        // data that uses it ("Received Data for unknown expr_id"), and the message was lost.
        let publisher = format!("{key}/data/{name}");
        let shared: Shared = Arc::default();
        let history: History = Arc::default();
        // Replies are sent from a thread of their own: a callback runs on a Zenoh worker
        // (one per pool, see [`configure_runtime`]), which must not block on a reply.
        let (queries, pending) = std::sync::mpsc::channel::<zenoh::query::Query>();
        let hist = history.clone();
        std::thread::Builder::new()
            .name(format!("history-{name}"))
            .spawn(move || {
                // Ends when the queryable (and with it the sender) is dropped.
                for q in pending {
                    let items: Vec<(u64, zenoh::bytes::ZBytes)> = hist
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .iter()
                        .cloned()
                        .collect();
                    for (seq, b) in items {
                        let _ = q
                            .reply(q.key_expr().clone(), b)
                            .attachment(seq.to_le_bytes().to_vec())
                            .wait();
                    }
                }
            })
            .map_err(|cause| OpenError::HistoryThread { name, cause })?;
        let queries = Mutex::new(queries);
        let history_key = format!("{key}/history/{name}");
        let queryable = session
            .declare_queryable(history_key.clone())
            .callback(move |q| {
                let _ = queries.lock().unwrap_or_else(|e| e.into_inner()).send(q);
            })
            .wait()
            .map_err(|cause| OpenError::Queryable {
                key: history_key,
                cause,
            })?;
        let alive_key = format!("{key}/alive/{name}");
        let alive = session
            .liveliness()
            .declare_token(alive_key.clone())
            .wait()
            .map_err(|cause| OpenError::LivelinessToken {
                key: alive_key,
                cause,
            })?;
        let sh = shared.clone();
        let prefix = format!("{key}/alive/");
        let watch_key = format!("{key}/alive/*");
        let watch = session
            .liveliness()
            .declare_subscriber(watch_key.clone())
            // With the tokens that exist already: only a token this session has learnt of
            // is reported gone when the link to it breaks (the launcher's, for an agent on
            // another host whose launcher is killed).
            .history(true)
            .callback(move |s| {
                if s.kind() == SampleKind::Delete {
                    let who = s.key_expr().as_str().trim_start_matches(&prefix).parse();
                    let (m, cv) = &*sh;
                    let mut inbox = m.lock().unwrap_or_else(|e| e.into_inner());
                    // A token that names no process of a run is no one to report; it still
                    // wakes the endpoint, as every departure does.
                    if let Ok(who) = who {
                        inbox.departed.push(who);
                    }
                    inbox.woken = true;
                    cv.notify_all();
                }
            })
            .wait()
            .map_err(|cause| OpenError::LivelinessSubscriber {
                key: watch_key,
                cause,
            })?;
        Ok(Self {
            session,
            key,
            name,
            publisher,
            // A process that takes the name of one before it (a second `launcher remove`)
            // continues above its sequence numbers, not within them.
            seq: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos() as u64),
            history,
            subscribers: BTreeMap::new(),
            shared,
            _queryable: queryable,
            _alive: alive,
            _watch: watch,
        })
    }

    /// Hear `peer`: subscribe to its messages, then fetch the ones it sent before.
    pub(super) fn connect(&mut self, peer: ProcessName) -> Result<(), ConnectError> {
        if self.subscribers.contains_key(&peer) {
            return Ok(());
        }
        let sh = self.shared.clone();
        let data_key = format!("{}/data/{peer}", self.key);
        let sub = self
            .session
            .declare_subscriber(data_key.clone())
            .callback(move |s| match seq_of(s.attachment()) {
                Some(seq) => push(&sh, peer, seq, s.payload().to_bytes().into_owned()),
                None => tracing::warn!(peer = %peer, "zenoh sample without a sequence number"),
            })
            .wait()
            .map_err(|cause| ConnectError::ZenohSubscriber {
                peer,
                key: data_key,
                cause,
            })?;
        self.subscribers.insert(peer, sub);
        let sh = self.shared.clone();
        let history_key = format!("{}/history/{peer}", self.key);
        self.session
            .get(history_key.clone())
            .callback(move |reply| {
                if let Ok(s) = reply.result() {
                    if let Some(seq) = seq_of(s.attachment()) {
                        push(&sh, peer, seq, s.payload().to_bytes().into_owned());
                    }
                }
            })
            // The replies share one key: consolidated (the default) only the last would come.
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(Duration::from_secs(2))
            .wait()
            .map_err(|cause| ConnectError::HistoryQuery {
                peer,
                key: history_key,
                cause,
            })?;
        Ok(())
    }

    /// Publish `bytes`. Its receivers need no wake: their subscriber's callback wakes
    /// them.
    pub(super) fn send(&mut self, bytes: Vec<u8>) -> Result<(), SendError> {
        self.seq += 1;
        let bytes = zenoh::bytes::ZBytes::from(bytes);
        {
            let mut h = self.history.lock().unwrap_or_else(|e| e.into_inner());
            if h.len() == HISTORY {
                h.pop_front();
            }
            h.push_back((self.seq, bytes.clone()));
        }
        self.session
            .put(&self.publisher, bytes)
            .attachment(self.seq.to_le_bytes().to_vec())
            // Never dropped on a busy link (Zenoh's default for puts): a lost message costs
            // a step's deadline.
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(|cause| SendError::Put {
                key: self.publisher.clone(),
                cause,
            })
    }

    /// Stop hearing `peer`.
    pub(super) fn disconnect(&mut self, peer: ProcessName) {
        if let Some(s) = self.subscribers.remove(&peer) {
            let _ = s.undeclare().wait();
        }
    }

    /// Whether `peer` is heard.
    pub(super) fn is_connected(&self, peer: ProcessName) -> bool {
        self.subscribers.contains_key(&peer)
    }

    /// Hand everything received so far to `take`, in arrival order.
    pub(super) fn drain(&mut self, take: &mut dyn FnMut(ProcessName, &[u8])) {
        let items = {
            let (m, _) = &*self.shared;
            std::mem::take(&mut m.lock().unwrap_or_else(|e| e.into_inner()).items)
        };
        for (peer, _, bytes) in items {
            // A message of a peer no longer heard (it was in flight) is not delivered.
            if self.subscribers.contains_key(&peer) {
                take(peer, &bytes);
            }
        }
    }

    /// Endpoints whose liveliness token vanished since the last call (this one's never).
    pub(super) fn departed(&mut self) -> Vec<ProcessName> {
        let (m, _) = &*self.shared;
        let mut inbox = m.lock().unwrap_or_else(|e| e.into_inner());
        let mut out = std::mem::take(&mut inbox.departed);
        out.retain(|n| *n != self.name);
        out
    }

    /// Block until woken (a message, a wake, a departure) or `timeout` passes.
    pub(super) fn wait(&self, timeout: Duration) -> bool {
        let (m, cv) = &*self.shared;
        let inbox = m.lock().unwrap_or_else(|e| e.into_inner());
        let (mut inbox, _) = cv
            .wait_timeout_while(inbox, timeout, |i| !i.woken && i.items.is_empty())
            .unwrap_or_else(|e| e.into_inner());
        let woken = inbox.woken || !inbox.items.is_empty();
        inbox.woken = false;
        woken
    }
}

impl Drop for ZenohLink {
    fn drop(&mut self) {
        // Closing tells the others at once that this endpoint is gone (its token ends).
        let _ = self.session.close().wait();
    }
}

/// The session configuration, made in code (no file): only the given endpoints, no
/// scouting, so a run never reaches beyond the hosts it names.
fn config(spec: &ZenohSpec) -> Result<zenoh::Config, ZenohConfigError> {
    let mut c = zenoh::Config::default();
    let json = |v: &[String]| serde_json::to_string(v).expect("strings serialize");
    let set = |c: &mut zenoh::Config, k: &str, v: &str| {
        c.insert_json5(k, v).map_err(|cause| ZenohConfigError {
            key: k.to_string(),
            value: v.to_string(),
            cause,
        })
    };
    match spec {
        ZenohSpec::Router { listen } => {
            set(&mut c, "mode", r#""router""#)?;
            set(&mut c, "listen/endpoints", &json(listen))?;
            // A router otherwise waits half a second for peers it will never scout.
            set(&mut c, "scouting/delay", "0")?;
        }
        ZenohSpec::Client { connect } => {
            set(&mut c, "mode", r#""client""#)?;
            set(&mut c, "connect/endpoints", &json(connect))?;
        }
    }
    set(&mut c, "scouting/multicast/enabled", "false")?;
    set(&mut c, "scouting/gossip/enabled", "false")?;
    Ok(c)
}
