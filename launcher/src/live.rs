//! `launcher run --live [PORT]`: the run's messages, as the launcher hears them, served
//! live over the Foxglove WebSocket protocol (`foxglove.websocket.v1`) on 127.0.0.1, so
//! that Foxglove (*Open connection*, `ws://127.0.0.1:PORT`) shows a run while it goes, as
//! ROS users watch a robot through foxglove_bridge.
//!
//! The channels are those of `traffic.mcap` ([`crate::record`]): one per message kind
//! with the same JSON body (direction, process, peers, kind, decoded message), and
//! `/states` with each agent's named state per step. The launcher hears every agent's and
//! the plant's service, so every message sent in the run appears once, as received by the
//! launcher (its own controls as sent).
//!
//! Each client has a thread: it answers the handshake, advertises the channels, and then
//! alternates between reading the client's (un)subscriptions, with a short read timeout,
//! and writing what the run queued for it. A client that cannot keep up loses messages
//! (its queue is bounded), never the run.

use crate::record::{state_names, MESSAGE_SCHEMA, STATE_SCHEMA};
use dyncoop_protocol::transport::Direction;
use dyncoop_protocol::{Kind, Message, Payload, ProcessName, Scenario};
use std::collections::BTreeMap;
use std::net::{TcpListener, TcpStream};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tungstenite::handshake::server::{Request, Response};
use tungstenite::http::HeaderValue;

/// The protocol Foxglove speaks.
pub const SUBPROTOCOL: &str = "foxglove.websocket.v1";
/// Foxglove's default port.
pub const DEFAULT_PORT: u16 = 8765;
/// Messages queued per client before the oldest new ones are dropped.
const QUEUE: usize = 4096;
/// How often a client's thread looks at its queue while the client is silent.
const POLL: Duration = Duration::from_millis(20);

/// One message for the clients: channel id, log time (ns since the Unix epoch), JSON body.
type Item = (u32, u64, Arc<Vec<u8>>);

/// The live server: the run hands it messages, client threads send them on.
pub struct Live {
    clients: Arc<Mutex<Vec<SyncSender<Item>>>>,
    names: Vec<&'static str>,
    /// The address it listens on.
    pub addr: std::net::SocketAddr,
}

impl Live {
    /// Listen on 127.0.0.1:`port` (0: any free port) for run `s`.
    pub fn start(s: &Scenario, port: u16) -> anyhow::Result<Self> {
        let listener = TcpListener::bind(("127.0.0.1", port)).map_err(|e| {
            anyhow::anyhow!("--live: cannot listen on 127.0.0.1:{port}: {e} (choose another port)")
        })?;
        let addr = listener.local_addr()?;
        let clients: Arc<Mutex<Vec<SyncSender<Item>>>> = Arc::default();
        let list = clients.clone();
        std::thread::Builder::new()
            .name("live-accept".into())
            .spawn(move || {
                for stream in listener.incoming().flatten() {
                    let (tx, rx) = sync_channel(QUEUE);
                    list.lock().unwrap_or_else(|e| e.into_inner()).push(tx);
                    let _ = std::thread::Builder::new()
                        .name("live-client".into())
                        .spawn(move || {
                            if let Err(e) = serve(stream, rx) {
                                tracing::debug!(error = %e, "live client gone");
                            }
                        });
                }
            })?;
        Ok(Self {
            clients,
            names: state_names(s),
            addr,
        })
    }

    /// Hand `m` to the clients: sent or received by `process`, to or from `peers`. A
    /// measurement (the plant's) also goes to `/states`.
    pub fn publish(
        &self,
        direction: Direction,
        process: ProcessName,
        peers: &[ProcessName],
        m: &Message,
    ) {
        let mut list = self.clients.lock().unwrap_or_else(|e| e.into_inner());
        if list.is_empty() {
            return;
        }
        let t = now_ns();
        let kind = m.payload.kind();
        // Channel ids: `/states` is 0, the kinds follow in the order of `Kind::ALL`.
        let Some(k) = Kind::ALL.iter().position(|&c| c == kind) else {
            return;
        };
        let body = serde_json::json!({
            "t": t,
            "direction": direction.as_str(),
            "process": process,
            "peers": peers,
            "kind": kind.name(),
            "message": m,
        });
        let mut items = vec![(k as u32 + 1, t, Arc::new(body.to_string().into_bytes()))];
        // Only the plant's service may send measurements (the launcher drops others).
        if let Payload::Measurement(ms) = &m.payload {
            for (agent, x) in &ms.states {
                let state: serde_json::Map<String, serde_json::Value> = self
                    .names
                    .iter()
                    .zip(x)
                    .map(|(n, v)| (n.to_string(), serde_json::json!(v)))
                    .collect();
                let body =
                    serde_json::json!({ "agent": agent, "step": m.header.step, "state": state });
                items.push((0, t, Arc::new(body.to_string().into_bytes())));
            }
        }
        // A client whose thread ended is dropped; a full queue drops this message for it.
        list.retain(|c| {
            items
                .iter()
                .all(|i| !matches!(c.try_send(i.clone()), Err(TrySendError::Disconnected(_))))
        });
    }
}

fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// The `advertise` message: every channel with its schema.
pub fn advertise() -> serde_json::Value {
    let mut channels = vec![serde_json::json!({
        "id": 0, "topic": "/states", "encoding": "json",
        "schemaName": "dyncoop.State", "schema": STATE_SCHEMA, "schemaEncoding": "jsonschema",
    })];
    for (k, kind) in Kind::ALL.iter().enumerate() {
        channels.push(serde_json::json!({
            "id": k + 1, "topic": format!("/{}", kind.name()), "encoding": "json",
            "schemaName": "dyncoop.Message", "schema": MESSAGE_SCHEMA,
            "schemaEncoding": "jsonschema",
        }));
    }
    serde_json::json!({ "op": "advertise", "channels": channels })
}

/// One client: handshake, server info and channels, then its subscriptions' messages.
fn serve(stream: TcpStream, rx: Receiver<Item>) -> anyhow::Result<()> {
    stream.set_nodelay(true)?;
    let callback = |req: &Request, mut resp: Response| {
        let offered = req
            .headers()
            .get("Sec-WebSocket-Protocol")
            .and_then(|v| v.to_str().ok())
            .is_some_and(|v| v.split(',').any(|p| p.trim() == SUBPROTOCOL));
        if offered {
            resp.headers_mut().insert(
                "Sec-WebSocket-Protocol",
                HeaderValue::from_static(SUBPROTOCOL),
            );
        }
        Ok(resp)
    };
    let mut ws = tungstenite::accept_hdr(stream.try_clone()?, callback)?;
    let info = serde_json::json!({
        "op": "serverInfo", "name": "dyncoop", "capabilities": [],
        "supportedEncodings": [], "metadata": {}, "sessionId": now_ns().to_string(),
    });
    ws.send(tungstenite::Message::text(info.to_string()))?;
    ws.send(tungstenite::Message::text(advertise().to_string()))?;
    stream.set_read_timeout(Some(POLL))?;
    // Channel id → subscription ids on it.
    let mut subs: BTreeMap<u32, Vec<u32>> = BTreeMap::new();
    loop {
        match ws.read() {
            Ok(tungstenite::Message::Text(t)) => handle(&t, &mut subs),
            Ok(tungstenite::Message::Close(_)) => return Ok(()),
            Ok(_) => {}
            Err(tungstenite::Error::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(e) => return Err(e.into()),
        }
        while let Ok((channel, t, body)) = rx.try_recv() {
            for &sub in subs.get(&channel).into_iter().flatten() {
                let mut frame = Vec::with_capacity(13 + body.len());
                frame.push(0x01);
                frame.extend_from_slice(&sub.to_le_bytes());
                frame.extend_from_slice(&t.to_le_bytes());
                frame.extend_from_slice(&body);
                ws.write(tungstenite::Message::binary(frame))?;
            }
        }
        ws.flush()?;
    }
}

/// A client's `subscribe` or `unsubscribe`.
fn handle(text: &str, subs: &mut BTreeMap<u32, Vec<u32>>) {
    let Ok(v) = serde_json::from_str::<serde_json::Value>(text) else {
        return;
    };
    match v["op"].as_str() {
        Some("subscribe") => {
            for s in v["subscriptions"].as_array().into_iter().flatten() {
                if let (Some(id), Some(ch)) = (s["id"].as_u64(), s["channelId"].as_u64()) {
                    subs.entry(ch as u32).or_default().push(id as u32);
                }
            }
        }
        Some("unsubscribe") => {
            for id in v["subscriptionIds"].as_array().into_iter().flatten() {
                if let Some(id) = id.as_u64() {
                    for list in subs.values_mut() {
                        list.retain(|&s| s != id as u32);
                    }
                }
            }
        }
        _ => {}
    }
}
