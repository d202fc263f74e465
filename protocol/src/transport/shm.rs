//! The shared-memory link of an [`Endpoint`](super::Endpoint) over iceoryx2, and the
//! namespace's iceoryx2 configuration.
//!
//! Every process `P` publishes on the publish-subscribe service `data/P` and is woken
//! through the event service `event/P`. A sender publishes once and notifies each intended
//! receiver; receivers drain all their subscriptions when woken and filter by header. Each
//! run has its own iceoryx2 prefix and root folder, configured in code (no config file),
//! so runs and parallel tests never see each other's services.

use super::error::{
    ConfigError, ConnectError, GlobalConfigError, InvalidServiceName, OpenError, SendError,
};
use super::namespace::{RunNamespace, HISTORY};
use crate::ProcessName;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use std::collections::BTreeMap;
use std::time::Duration;

/// Size of the publisher's first shared-memory slice; it grows (power of two) on demand.
const INITIAL_SLICE: usize = 16 << 10;

impl RunNamespace {
    /// The iceoryx2 configuration for this namespace.
    pub fn config(&self) -> Result<Config, ConfigError> {
        let mut c = Config::default();
        c.global.prefix =
            FileName::new(self.prefix.as_bytes()).map_err(|cause| ConfigError::Prefix {
                prefix: self.prefix.clone(),
                cause,
            })?;
        let root = Path::new(self.root.as_bytes()).map_err(|cause| ConfigError::Root {
            root: self.root.clone(),
            cause,
        })?;
        c.global.set_root_path(&root);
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
            if let Err(e) = self.write_global_config() {
                tracing::debug!(error = %e, "iceoryx2's global configuration was not installed");
            }
        });
    }

    fn write_global_config(&self) -> Result<(), GlobalConfigError> {
        let path = format!("{}iceoryx2.toml", self.root);
        let text = toml::to_string(&self.config()?)?;
        // Written whole and renamed into place: every process of the run writes it, and
        // none may read another's half-written file.
        let tmp = format!("{path}.{}", std::process::id());
        self.private_root()
            .and_then(|()| std::fs::write(&tmp, text))
            .and_then(|()| std::fs::rename(&tmp, &path))
            .map_err(|cause| GlobalConfigError::Write {
                path: path.clone(),
                cause,
            })?;
        let file = FilePath::new(path.as_bytes()).map_err(|cause| GlobalConfigError::FilePath {
            path: path.clone(),
            cause,
        })?;
        Config::setup_global_config_from_file(&file)
            .map_err(|cause| GlobalConfigError::Setup { path, cause })?;
        Ok(())
    }
}

/// The shared-memory link: the publish-subscribe service `data/<name>` and the event
/// service `event/<name>` per endpoint.
pub(super) struct ShmLink {
    node: Node<ipc::Service>,
    /// This endpoint's service, for errors.
    data: String,
    publisher: Publisher<ipc::Service, [u8], ()>,
    listener: Listener<ipc::Service>,
    subscribers: BTreeMap<ProcessName, Subscriber<ipc::Service, [u8], ()>>,
    notifiers: BTreeMap<ProcessName, Notifier<ipc::Service>>,
    /// Subscriber buffer size.
    buffer: usize,
}

impl ShmLink {
    pub(super) fn new(ns: &RunNamespace, name: ProcessName) -> Result<Self, OpenError> {
        ns.install_global_config();
        // Also after a clean-up removed the folder that the configuration went into.
        ns.private_root().map_err(|cause| OpenError::Folder {
            root: ns.root.clone(),
            cause,
        })?;
        let c = ns.config()?;
        let node_name = NodeName::new(&name.to_string())
            .map_err(|cause| OpenError::NodeName { name, cause })?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(&c)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|cause| OpenError::Node { name, cause })?;
        let data = format!("data/{name}");
        let data_service = node
            .service_builder(&service(&data)?)
            .publish_subscribe::<[u8]>()
            .open_or_create()
            .map_err(|cause| OpenError::DataService {
                service: data.clone(),
                cause,
            })?;
        let publisher = data_service
            .publisher_builder()
            .initial_max_slice_len(INITIAL_SLICE)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|cause| OpenError::Publisher {
                service: data.clone(),
                cause,
            })?;
        let event = format!("event/{name}");
        let event_service = node
            .service_builder(&service(&event)?)
            .event()
            .open_or_create()
            .map_err(|cause| OpenError::EventService {
                service: event.clone(),
                cause,
            })?;
        let listener =
            event_service
                .listener_builder()
                .create()
                .map_err(|cause| OpenError::Listener {
                    service: event,
                    cause,
                })?;
        Ok(Self {
            node,
            data,
            publisher,
            listener,
            subscribers: BTreeMap::new(),
            notifiers: BTreeMap::new(),
            buffer: ns.buffer,
        })
    }

    pub(super) fn connect(&mut self, peer: ProcessName) -> Result<(), ConnectError> {
        if self.subscribers.contains_key(&peer) {
            return Ok(());
        }
        let data = format!("data/{peer}");
        let data_service = self
            .node
            .service_builder(&service(&data)?)
            .publish_subscribe::<[u8]>()
            .open_or_create()
            .map_err(|cause| ConnectError::DataService {
                peer,
                service: data.clone(),
                cause,
            })?;
        let sub = data_service
            .subscriber_builder()
            .buffer_size(self.buffer)
            .create()
            .map_err(|cause| ConnectError::Subscriber {
                peer,
                service: data,
                cause,
            })?;
        let event = format!("event/{peer}");
        let event_service = self
            .node
            .service_builder(&service(&event)?)
            .event()
            .open_or_create()
            .map_err(|cause| ConnectError::EventService {
                peer,
                service: event.clone(),
                cause,
            })?;
        let notifier =
            event_service
                .notifier_builder()
                .create()
                .map_err(|cause| ConnectError::Notifier {
                    peer,
                    service: event,
                    cause,
                })?;
        self.subscribers.insert(peer, sub);
        self.notifiers.insert(peer, notifier);
        Ok(())
    }

    pub(super) fn send(&mut self, bytes: &[u8], wake: &[ProcessName]) -> Result<(), SendError> {
        let sample = self
            .publisher
            .loan_slice_uninit(bytes.len())
            .map_err(|cause| SendError::Loan {
                service: self.data.clone(),
                bytes: bytes.len(),
                cause,
            })?;
        let sample = sample.write_from_slice(bytes);
        sample.send().map_err(|cause| SendError::Deliver {
            service: self.data.clone(),
            cause,
        })?;
        for &w in wake {
            self.wake(w);
        }
        Ok(())
    }

    pub(super) fn disconnect(&mut self, peer: ProcessName) {
        self.subscribers.remove(&peer);
        self.notifiers.remove(&peer);
    }

    pub(super) fn is_connected(&self, peer: ProcessName) -> bool {
        self.subscribers.contains_key(&peer)
    }

    pub(super) fn wake(&self, peer: ProcessName) {
        if let Some(n) = self.notifiers.get(&peer) {
            // A peer that is gone cannot be woken; its departure is handled elsewhere.
            let _ = n.notify();
        }
    }

    /// Hand everything received so far to `take`, peer by peer in name order.
    pub(super) fn drain(&mut self, take: &mut dyn FnMut(ProcessName, &[u8])) {
        for (&peer, sub) in &self.subscribers {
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

    pub(super) fn wait(&self, timeout: Duration) -> bool {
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

fn service(name: &str) -> Result<ServiceName, InvalidServiceName> {
    ServiceName::new(name).map_err(|cause| InvalidServiceName {
        service: name.to_string(),
        cause,
    })
}
