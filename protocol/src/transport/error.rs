//! The errors of the transport, one per operation (as iceoryx2 has them), each naming
//! what failed: the process, the service or Zenoh key, the file.
//!
//! The underlying error is part of the message (so that a log line with `error = %e`
//! says everything) and not also the [`source`](std::error::Error::source), which would
//! print it twice in a chain (`{e:#}`). [`SecretError`] is defined with the secret.

pub use super::secret::SecretError;
use crate::ProcessName;
use iceoryx2::node::{NodeCreationFailure, NodeListFailure};
use iceoryx2::port::listener::ListenerCreateError;
use iceoryx2::port::notifier::NotifierCreateError;
use iceoryx2::port::publisher::PublisherCreateError;
use iceoryx2::port::subscriber::SubscriberCreateError;
use iceoryx2::port::LoanError;
use iceoryx2::prelude::SemanticStringError;
use iceoryx2::service::builder::event::EventOpenOrCreateError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;
use std::path::PathBuf;

/// Why a namespace has no iceoryx2 configuration ([`RunNamespace::config`](super::RunNamespace::config)).
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The prefix is not an iceoryx2 file name.
    #[error("the namespace prefix {prefix} is not an iceoryx2 file name: {cause}")]
    Prefix {
        /// The prefix.
        prefix: String,
        /// iceoryx2's objection.
        cause: SemanticStringError,
    },
    /// The root folder is not an iceoryx2 path.
    #[error("the namespace root {root} is not an iceoryx2 path: {cause}")]
    Root {
        /// The root folder.
        root: String,
        /// iceoryx2's objection.
        cause: SemanticStringError,
    },
}

/// A service name iceoryx2 does not take (opening an endpoint or connecting to a peer).
#[derive(Debug, thiserror::Error)]
#[error("{service} is not an iceoryx2 service name: {cause}")]
pub struct InvalidServiceName {
    /// The service (`data/<name>` or `event/<name>`).
    pub service: String,
    /// iceoryx2's objection.
    pub cause: iceoryx2::service::service_name::ServiceNameError,
}

/// A Zenoh configuration entry Zenoh does not take.
#[derive(Debug, thiserror::Error)]
#[error("the Zenoh configuration {key} = {value}: {cause}")]
pub struct ZenohConfigError {
    /// The entry's key.
    pub key: String,
    /// Its value (JSON5).
    pub value: String,
    /// Zenoh's objection.
    pub cause: zenoh::Error,
}

/// Why an endpoint could not be opened ([`Endpoint::new`](super::Endpoint::new)).
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    /// The namespace's folder could not be made, or made owner-only.
    #[error("making the namespace folder {root} owner-only: {cause}")]
    Folder {
        /// The folder.
        root: String,
        /// Why.
        cause: std::io::Error,
    },
    /// The namespace has no iceoryx2 configuration.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The process name is not an iceoryx2 node name.
    #[error("{name} is not an iceoryx2 node name: {cause}")]
    NodeName {
        /// The endpoint's process.
        name: ProcessName,
        /// iceoryx2's objection.
        cause: SemanticStringError,
    },
    /// The iceoryx2 node could not be created.
    #[error("creating the iceoryx2 node {name}: {cause}")]
    Node {
        /// The endpoint's process.
        name: ProcessName,
        /// iceoryx2's error.
        cause: NodeCreationFailure,
    },
    /// A service name iceoryx2 does not take.
    #[error(transparent)]
    ServiceName(#[from] InvalidServiceName),
    /// The endpoint's publish-subscribe service could not be opened or created.
    #[error("opening the service {service}: {cause}")]
    DataService {
        /// The service (`data/<name>`).
        service: String,
        /// iceoryx2's error.
        cause: PublishSubscribeOpenOrCreateError,
    },
    /// The endpoint's publisher could not be created.
    #[error("creating the publisher of {service}: {cause}")]
    Publisher {
        /// The service (`data/<name>`).
        service: String,
        /// iceoryx2's error.
        cause: PublisherCreateError,
    },
    /// The endpoint's event service could not be opened or created.
    #[error("opening the event service {service}: {cause}")]
    EventService {
        /// The service (`event/<name>`).
        service: String,
        /// iceoryx2's error.
        cause: EventOpenOrCreateError,
    },
    /// The endpoint's listener could not be created.
    #[error("creating the listener of {service}: {cause}")]
    Listener {
        /// The service (`event/<name>`).
        service: String,
        /// iceoryx2's error.
        cause: ListenerCreateError,
    },
    /// The Zenoh configuration was refused.
    #[error(transparent)]
    ZenohConfig(#[from] ZenohConfigError),
    /// The Zenoh session could not be opened (no router there, for a client).
    #[error("opening the Zenoh session of {name}: {cause}")]
    ZenohSession {
        /// The endpoint's process.
        name: ProcessName,
        /// Zenoh's error.
        cause: zenoh::Error,
    },
    /// The thread that answers history queries could not be started.
    #[error("starting the Zenoh history thread of {name}: {cause}")]
    HistoryThread {
        /// The endpoint's process.
        name: ProcessName,
        /// Why.
        cause: std::io::Error,
    },
    /// The history queryable could not be declared.
    #[error("declaring the Zenoh queryable {key}: {cause}")]
    Queryable {
        /// Its key (`dyncoop/<run>/history/<name>`).
        key: String,
        /// Zenoh's error.
        cause: zenoh::Error,
    },
    /// The endpoint's liveliness token could not be declared.
    #[error("declaring the Zenoh liveliness token {key}: {cause}")]
    LivelinessToken {
        /// Its key (`dyncoop/<run>/alive/<name>`).
        key: String,
        /// Zenoh's error.
        cause: zenoh::Error,
    },
    /// The run's liveliness tokens could not be subscribed to.
    #[error("subscribing to the Zenoh liveliness tokens {key}: {cause}")]
    LivelinessSubscriber {
        /// The key expression (`dyncoop/<run>/alive/*`).
        key: String,
        /// Zenoh's error.
        cause: zenoh::Error,
    },
    /// The traffic record could not be created (`launcher run --record`).
    #[error("creating the traffic record {}: {cause}", path.display())]
    Record {
        /// The file (`<name>.jsonl`).
        path: PathBuf,
        /// Why.
        cause: std::io::Error,
    },
}

/// Why an endpoint could not hear a peer ([`Endpoint::connect`](super::Endpoint::connect)).
#[derive(Debug, thiserror::Error)]
pub enum ConnectError {
    /// A service name iceoryx2 does not take.
    #[error(transparent)]
    ServiceName(#[from] InvalidServiceName),
    /// The peer's publish-subscribe service could not be opened or created.
    #[error("opening {peer}'s service {service}: {cause}")]
    DataService {
        /// The peer.
        peer: ProcessName,
        /// Its service (`data/<peer>`).
        service: String,
        /// iceoryx2's error.
        cause: PublishSubscribeOpenOrCreateError,
    },
    /// No subscriber to the peer's service could be created.
    #[error("subscribing to {peer}'s service {service}: {cause}")]
    Subscriber {
        /// The peer.
        peer: ProcessName,
        /// Its service (`data/<peer>`).
        service: String,
        /// iceoryx2's error.
        cause: SubscriberCreateError,
    },
    /// The peer's event service could not be opened or created.
    #[error("opening {peer}'s event service {service}: {cause}")]
    EventService {
        /// The peer.
        peer: ProcessName,
        /// Its service (`event/<peer>`).
        service: String,
        /// iceoryx2's error.
        cause: EventOpenOrCreateError,
    },
    /// No notifier on the peer's event service could be created.
    #[error("creating a notifier of {peer}'s event service {service}: {cause}")]
    Notifier {
        /// The peer.
        peer: ProcessName,
        /// Its service (`event/<peer>`).
        service: String,
        /// iceoryx2's error.
        cause: NotifierCreateError,
    },
    /// The peer's Zenoh key could not be subscribed to.
    #[error("subscribing to {peer}'s Zenoh key {key}: {cause}")]
    ZenohSubscriber {
        /// The peer.
        peer: ProcessName,
        /// Its key (`dyncoop/<run>/data/<peer>`).
        key: String,
        /// Zenoh's error.
        cause: zenoh::Error,
    },
    /// The peer's history could not be queried.
    #[error("querying {peer}'s history {key}: {cause}")]
    HistoryQuery {
        /// The peer.
        peer: ProcessName,
        /// Its key (`dyncoop/<run>/history/<peer>`).
        key: String,
        /// Zenoh's error.
        cause: zenoh::Error,
    },
}

/// Why a message could not be published ([`Endpoint::send`](super::Endpoint::send)).
#[derive(Debug, thiserror::Error)]
pub enum SendError {
    /// No shared memory for the message could be loaned.
    #[error("loaning {bytes} bytes on {service}: {cause}")]
    Loan {
        /// The endpoint's service (`data/<name>`).
        service: String,
        /// The message's size.
        bytes: usize,
        /// iceoryx2's error.
        cause: LoanError,
    },
    /// The sample could not be delivered.
    #[error("sending on {service}: {cause}")]
    Deliver {
        /// The endpoint's service (`data/<name>`).
        service: String,
        /// iceoryx2's error.
        cause: iceoryx2::port::SendError,
    },
    /// Zenoh did not take the message.
    #[error("putting on the Zenoh key {key}: {cause}")]
    Put {
        /// The endpoint's key (`dyncoop/<run>/data/<name>`).
        key: String,
        /// Zenoh's error.
        cause: zenoh::Error,
    },
}

/// Why a namespace's dead nodes could not be looked for
/// ([`RunNamespace::clean_dead_nodes`](super::RunNamespace::clean_dead_nodes)).
#[derive(Debug, thiserror::Error)]
pub enum CleanError {
    /// The namespace has no iceoryx2 configuration.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// iceoryx2 could not list the namespace's nodes.
    #[error("listing the iceoryx2 nodes under {root}: {cause}")]
    NodeList {
        /// The namespace's root folder.
        root: String,
        /// iceoryx2's error.
        cause: NodeListFailure,
    },
}

/// Why a namespace's configuration did not become iceoryx2's global one (logged only:
/// [`RunNamespace::install_global_config`](super::RunNamespace::install_global_config)).
#[derive(Debug, thiserror::Error)]
pub(crate) enum GlobalConfigError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("writing the iceoryx2 configuration as TOML: {0}")]
    Toml(#[from] toml::ser::Error),
    #[error("writing {path}: {cause}")]
    Write { path: String, cause: std::io::Error },
    #[error("{path} is not an iceoryx2 file path: {cause}")]
    FilePath {
        path: String,
        cause: SemanticStringError,
    },
    #[error("loading {path} as iceoryx2's global configuration: {cause}")]
    Setup {
        path: String,
        cause: iceoryx2::config::ConfigCreationError,
    },
}
