//! shm-schema: the contract between the vocam processes. The message types ([`messages`]),
//! the channel (service) names under a per-stack prefix, their 'latest value wins' settings,
//! and a schema-version attribute checked on open, so a process built against another
//! layout is refused with a message naming both versions.
//!
//! Every process opens its channels through [`open_channel`] and its event services through
//! [`open_signal`]; nothing else in vocam names an iceoryx2 service.

pub mod messages;
pub mod raw;
pub mod transfer;

/// What a process's loop uses of the contract to open its ports and move messages through
/// them: `use shm_schema::prelude::*;`.
pub mod prelude {
    pub use crate::transfer::{TRANSFER_GIVE_UP_NS, TransferFaults, receive_newest};
    pub use crate::{
        Channel, ChannelError, Signal, StackNames, TransferError, listener, loan_default_frame,
        notifier, open_channel, open_signal, publisher, recording_subscriber, subscriber,
    };
}

use iceoryx2::node::NodeCreationFailure;
use iceoryx2::port::listener::{Listener, ListenerCreateError, ListenerWaitError};
use iceoryx2::port::notifier::{Notifier, NotifierCreateError, NotifierNotifyError};
use iceoryx2::port::publisher::{Publisher, PublisherCreateError};
use iceoryx2::port::subscriber::{Subscriber, SubscriberCreateError};
use iceoryx2::port::{LoanError, ReceiveError, SendError};
use iceoryx2::prelude::*;
use iceoryx2::sample_mut::SampleMut;
use iceoryx2::service::attribute::{AttributeKey, AttributeValue};
use iceoryx2::service::builder::event::EventOpenOrCreateError;
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use iceoryx2::service::port_factory::PortFactory as _;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use iceoryx2::service::service_name::ServiceNameError;

/// Version of the message layouts in [`messages`]; bump it with every layout change.
pub const SCHEMA_VERSION: &str = "6";
/// Service attribute holding [`SCHEMA_VERSION`].
pub const SCHEMA_VERSION_KEY: &str = "vocam.schema_version";

/// The channels of the stack.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Channel {
    RobotState,
    TorqueCommand,
    Plan,
    PlanRefusal,
    Target,
    Obstacles,
    CameraFrame,
    ImageEmbedding,
    Heartbeat,
}

impl Channel {
    pub const ALL: [Channel; 9] = [
        Channel::RobotState,
        Channel::TorqueCommand,
        Channel::Plan,
        Channel::PlanRefusal,
        Channel::Target,
        Channel::Obstacles,
        Channel::CameraFrame,
        Channel::ImageEmbedding,
        Channel::Heartbeat,
    ];

    /// Name below the stack's root, e.g. `robot_state`.
    pub fn leaf(self) -> &'static str {
        match self {
            Channel::RobotState => "robot_state",
            Channel::TorqueCommand => "torque_command",
            Channel::Plan => "plan",
            Channel::PlanRefusal => "plan_refusal",
            Channel::Target => "target",
            Channel::Obstacles => "obstacles",
            Channel::CameraFrame => "camera_frame",
            Channel::ImageEmbedding => "image_embedding",
            Channel::Heartbeat => "heartbeat",
        }
    }

    /// The event service notified after each message published on this channel, for the
    /// channels a loop wakes on.
    pub fn ready_signal(self) -> Option<Signal> {
        match self {
            Channel::RobotState => Some(Signal::StateReady),
            Channel::Target => Some(Signal::TargetReady),
            Channel::ImageEmbedding => Some(Signal::EmbeddingReady),
            _ => None,
        }
    }

    /// Heartbeats come from every process, so that channel has room for many publishers and
    /// keeps one message per publisher; the others have one publisher and keep only the
    /// latest value.
    fn max_publishers(self) -> usize {
        match self {
            Channel::Heartbeat => 8,
            // A restarted process can publish while its dead predecessor is cleaned up; and
            // in a stack joined to another domain, the Zenoh link's tunnel holds a publisher
            // on every channel it forwards (also on those it only carries away).
            _ => 3,
        }
    }

    /// Messages a recording subscriber ([`ChannelPort::recording_subscriber`]) can hold
    /// between two of its polls: about a second of the channel at its highest rate (1 kHz
    /// states and commands, plans up to 500 Hz, frames and embeddings at 30 Hz), so a
    /// recorder at normal priority that is kept off the CPU for a while loses nothing.
    /// The publisher's shared memory grows with it (it holds every subscriber's buffer);
    /// the loop processes' own subscribers keep buffers of one.
    pub fn record_buffer(self) -> usize {
        match self {
            Channel::RobotState | Channel::TorqueCommand | Channel::Target => 1024,
            Channel::Plan | Channel::PlanRefusal => 512,
            Channel::Obstacles => 64,
            // A frame is 112 KiB: 8 of them (a quarter second) per subscriber.
            Channel::CameraFrame => 8,
            Channel::ImageEmbedding => 32,
            Channel::Heartbeat => 64,
        }
    }
}

/// The stack's event services: a notification without payload that a loop wakes on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Signal {
    /// The plant published a robot state (the controller's cycle starts from it).
    StateReady,
    /// A motion-capture target measurement was published (the planner wakes on it).
    TargetReady,
    /// Perception published an image embedding (the vision planner wakes on it).
    EmbeddingReady,
}

impl Signal {
    /// Name below the stack's root, e.g. `robot_state_ready`.
    pub fn leaf(self) -> &'static str {
        match self {
            Signal::StateReady => "robot_state_ready",
            Signal::TargetReady => "target_ready",
            Signal::EmbeddingReady => "image_embedding_ready",
        }
    }
}

/// Where a stack's channels live: an iceoryx2 prefix (separates the shared-memory files of
/// stacks running side by side, e.g. parallel tests) and a name root.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StackNames {
    pub prefix: String,
    pub root: String,
}

impl Default for StackNames {
    fn default() -> Self {
        Self {
            prefix: "vocam_".to_string(),
            root: "vocam".to_string(),
        }
    }
}

/// Why a channel could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum ChannelError {
    #[error("invalid iceoryx2 prefix '{prefix}': {source}")]
    InvalidPrefix {
        prefix: String,
        #[source]
        source: SemanticStringError,
    },
    #[error("invalid service name '{name}': {source}")]
    InvalidName {
        name: String,
        #[source]
        source: ServiceNameError,
    },
    #[error(
        "service '{service}' uses message schema version {found}, this process was built for version {ours}: rebuild and restart all processes of the stack together"
    )]
    SchemaMismatch {
        service: String,
        ours: &'static str,
        found: String,
    },
    #[error(
        "service '{service}' carries another message type or layout than {type_name} (schema version {ours}): a process was built from other sources"
    )]
    IncompatibleType {
        service: String,
        type_name: &'static str,
        ours: &'static str,
    },
    #[error("cannot open service '{service}': {source}")]
    Open {
        service: String,
        #[source]
        source: PublishSubscribeOpenOrCreateError,
    },
    #[error("cannot create a publisher on service '{service}': {source}")]
    Publisher {
        service: String,
        #[source]
        source: PublisherCreateError,
    },
    #[error("cannot create a subscriber on service '{service}': {source}")]
    Subscriber {
        service: String,
        #[source]
        source: SubscriberCreateError,
    },
    #[error("cannot create the iceoryx2 node: {0}")]
    Node(#[source] NodeCreationFailure),
    #[error("cannot open event service '{service}': {source}")]
    OpenEvent {
        service: String,
        #[source]
        source: EventOpenOrCreateError,
    },
    #[error("cannot create a notifier on event service '{service}': {source}")]
    Notifier {
        service: String,
        #[source]
        source: NotifierCreateError,
    },
    #[error("cannot create a listener on event service '{service}': {source}")]
    Listener {
        service: String,
        #[source]
        source: ListenerCreateError,
    },
}

/// A message could not be moved over an opened channel (one variant per operation, each
/// with iceoryx2's own error). The loops survive these: see [`transfer`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum TransferError {
    #[error("send on '{}' failed: {source}", .channel.leaf())]
    Send {
        channel: Channel,
        #[source]
        source: SendError,
    },
    #[error("loan on '{}' failed: {source}", .channel.leaf())]
    Loan {
        channel: Channel,
        #[source]
        source: LoanError,
    },
    #[error("receive on '{}' failed: {source}", .channel.leaf())]
    Receive {
        channel: Channel,
        #[source]
        source: ReceiveError,
    },
    #[error("notify on '{}' failed: {source}", .signal.leaf())]
    Notify {
        signal: Signal,
        #[source]
        source: NotifierNotifyError,
    },
    #[error("wait on '{}' failed: {source}", .signal.leaf())]
    Wait {
        signal: Signal,
        #[source]
        source: ListenerWaitError,
    },
}

impl TransferError {
    /// `map_err` adapters naming the channel: `.map_err(TransferError::send(Channel::Plan))`.
    pub fn send(channel: Channel) -> impl FnOnce(SendError) -> Self {
        move |source| Self::Send { channel, source }
    }

    pub fn loan(channel: Channel) -> impl FnOnce(LoanError) -> Self {
        move |source| Self::Loan { channel, source }
    }

    pub fn receive(channel: Channel) -> impl FnOnce(ReceiveError) -> Self {
        move |source| Self::Receive { channel, source }
    }

    pub fn notify(signal: Signal) -> impl FnOnce(NotifierNotifyError) -> Self {
        move |source| Self::Notify { signal, source }
    }

    pub fn wait(signal: Signal) -> impl FnOnce(ListenerWaitError) -> Self {
        move |source| Self::Wait { signal, source }
    }
}

impl StackNames {
    pub fn new(prefix: impl Into<String>, root: impl Into<String>) -> Self {
        Self {
            prefix: prefix.into(),
            root: root.into(),
        }
    }

    /// Full service name of a channel, e.g. `vocam/robot_state`.
    pub fn service_name(&self, channel: Channel) -> String {
        format!("{}/{}", self.root, channel.leaf())
    }

    /// Full service name of an event service, e.g. `vocam/robot_state_ready`.
    pub fn signal_name(&self, signal: Signal) -> String {
        format!("{}/{}", self.root, signal.leaf())
    }

    /// iceoryx2 configuration of this stack (built-in defaults plus the prefix; no file is read).
    pub fn config(&self) -> Result<Config, ChannelError> {
        let mut config = Config::default();
        config.global.prefix = FileName::new(self.prefix.as_bytes()).map_err(|source| {
            ChannelError::InvalidPrefix {
                prefix: self.prefix.clone(),
                source,
            }
        })?;
        Ok(config)
    }

    /// Removes the shared-memory files of this stack's prefix (`/dev/shm/<prefix>*`) and
    /// returns how many went. Only for when no process of the stack runs any more (after
    /// tests, or a supervisor's final cleanup): iceoryx2 leaves one management file per
    /// prefix, and the files of processes killed with SIGKILL.
    pub fn remove_shared_memory_files(&self) -> usize {
        self.shared_memory_files()
            .filter(|e| std::fs::remove_file(e.path()).is_ok())
            .count()
    }

    /// Removes the shared-memory objects of this stack whose creation never finished and
    /// returns how many went: the empty ones. iceoryx2 creates an object in two steps
    /// (`shm_open`, then `ftruncate` to its size), and no finished object is empty (an
    /// empty one cannot be mapped); a process killed between the two leaves one. Opened by
    /// root (whom the creation's owner-write-only mode does not stop), such an object makes
    /// iceoryx2 0.10 wait for its size without end, as the clean-up of the dead node that
    /// created it does. A live process's object is empty for the moment between the two
    /// calls: so only objects last changed at least `unchanged_for` ago are removed (zero:
    /// every empty one, for when no process of the stack runs).
    pub fn remove_half_created_shared_memory(&self, unchanged_for: std::time::Duration) -> usize {
        self.shared_memory_files()
            .filter(|e| {
                e.metadata().is_ok_and(|m| {
                    // Zero takes every empty one, even one dated ahead of the clock (a
                    // clock set back since the kill).
                    m.len() == 0
                        && (unchanged_for.is_zero()
                            || m.modified()
                                .ok()
                                .and_then(|t| t.elapsed().ok())
                                .is_some_and(|age| age >= unchanged_for))
                })
            })
            .filter(|e| std::fs::remove_file(e.path()).is_ok())
            .count()
    }

    /// How long the youngest empty object of this stack has been unchanged (`None`: no empty
    /// object). One dated ahead of the clock counts as changed just now. For a clean-up that
    /// waits until every empty object has been unchanged long enough to be a kill's
    /// leftover ([`StackNames::remove_half_created_shared_memory`]).
    pub fn youngest_empty_object_age(&self) -> Option<std::time::Duration> {
        self.shared_memory_files()
            .filter_map(|e| e.metadata().ok())
            .filter(|m| m.len() == 0)
            .map(|m| {
                m.modified()
                    .ok()
                    .and_then(|t| t.elapsed().ok())
                    .unwrap_or_default()
            })
            .min()
    }

    /// What this stack has in `/dev/shm`: each entry's name, size and mode (octal), one per
    /// line, for an error that needs to say what a clean-up faced.
    pub fn describe_shared_memory(&self) -> String {
        use std::os::unix::fs::PermissionsExt as _;
        self.shared_memory_files()
            .map(|e| match e.metadata() {
                Ok(m) => format!(
                    "{} {} bytes {:o}\n",
                    e.file_name().to_string_lossy(),
                    m.len(),
                    m.permissions().mode() & 0o7777
                ),
                Err(err) => format!("{} ({err})\n", e.file_name().to_string_lossy()),
            })
            .collect()
    }

    /// This stack's entries in `/dev/shm` (none if it cannot be read).
    fn shared_memory_files(&self) -> impl Iterator<Item = std::fs::DirEntry> + '_ {
        std::fs::read_dir("/dev/shm")
            .into_iter()
            .flatten()
            .flatten()
            .filter(|e| e.file_name().to_string_lossy().starts_with(&self.prefix))
    }

    /// A node of this stack (one per process).
    pub fn node(&self) -> Result<Node<ipc::Service>, ChannelError> {
        NodeBuilder::new()
            .config(&self.config()?)
            .create::<ipc::Service>()
            .map_err(ChannelError::Node)
    }
}

/// An opened channel carrying `T`.
pub struct ChannelPort<T: std::fmt::Debug + ZeroCopySend + 'static> {
    pub service: PortFactory<ipc::Service, T, ()>,
    pub name: String,
    pub channel: Channel,
}

impl<T: std::fmt::Debug + ZeroCopySend + 'static> ChannelPort<T> {
    pub fn publisher(&self) -> Result<Publisher<ipc::Service, T, ()>, ChannelError> {
        self.service
            .publisher_builder()
            .max_loaned_samples(1)
            .create()
            .map_err(|source| ChannelError::Publisher {
                service: self.name.clone(),
                source,
            })
    }

    /// A 'latest value wins' subscriber: a buffer of one message.
    pub fn subscriber(&self) -> Result<Subscriber<ipc::Service, T, ()>, ChannelError> {
        self.subscriber_with_buffer(1)
    }

    /// A subscriber that keeps every message up to the channel's
    /// [`Channel::record_buffer`] between two receives (the recorder's; when its buffer is
    /// full the oldest message is overwritten: the publisher never waits for it).
    pub fn recording_subscriber(&self) -> Result<Subscriber<ipc::Service, T, ()>, ChannelError> {
        self.subscriber_with_buffer(self.channel.record_buffer())
    }

    fn subscriber_with_buffer(
        &self,
        buffer: usize,
    ) -> Result<Subscriber<ipc::Service, T, ()>, ChannelError> {
        self.service
            .subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map_err(|source| ChannelError::Subscriber {
                service: self.name.clone(),
                source,
            })
    }
}

/// An opened event service.
pub struct SignalPort {
    pub service: iceoryx2::service::port_factory::event::PortFactory<ipc::Service>,
    pub name: String,
}

impl SignalPort {
    pub fn notifier(&self) -> Result<Notifier<ipc::Service>, ChannelError> {
        self.service
            .notifier_builder()
            .create()
            .map_err(|source| ChannelError::Notifier {
                service: self.name.clone(),
                source,
            })
    }

    pub fn listener(&self) -> Result<Listener<ipc::Service>, ChannelError> {
        self.service
            .listener_builder()
            .create()
            .map_err(|source| ChannelError::Listener {
                service: self.name.clone(),
                source,
            })
    }
}

/// Opens (or creates) the stack's event service `signal`: room for a restarted notifier
/// beside its dead predecessor, and for a few listeners.
pub fn open_signal(
    node: &Node<ipc::Service>,
    names: &StackNames,
    signal: Signal,
) -> Result<SignalPort, ChannelError> {
    let name = names.signal_name(signal);
    let service_name = service_name(&name)?;
    node.service_builder(&service_name)
        .event()
        .max_notifiers(2)
        .max_listeners(4)
        .open_or_create()
        .map(|service| SignalPort {
            service,
            name: name.clone(),
        })
        .map_err(|source| ChannelError::OpenEvent {
            service: name,
            source,
        })
}

/// `name` as an iceoryx2 service name, or the error naming it.
fn service_name(name: &str) -> Result<ServiceName, ChannelError> {
    name.try_into().map_err(|source| ChannelError::InvalidName {
        name: name.to_string(),
        source,
    })
}

fn attribute_key() -> AttributeKey {
    SCHEMA_VERSION_KEY
        .try_into()
        .expect("constant key is valid")
}

/// Opens (or creates) `channel` of the stack with 'latest value wins' settings (history 1,
/// safe overflow; subscribers keep one message, a recorder's keep more) and checks its
/// schema version.
pub fn open_channel<T: std::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    names: &StackNames,
    channel: Channel,
) -> Result<ChannelPort<T>, ChannelError> {
    open_with_version(node, names, channel, SCHEMA_VERSION)
}

/// A publisher on `channel` (opened as [`open_channel`] opens it): what a process that
/// only sends on a channel needs of it.
pub fn publisher<T: std::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    names: &StackNames,
    channel: Channel,
) -> Result<Publisher<ipc::Service, T, ()>, ChannelError> {
    open_channel::<T>(node, names, channel)?.publisher()
}

/// A 'latest value wins' subscriber on `channel` (see [`ChannelPort::subscriber`]).
pub fn subscriber<T: std::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    names: &StackNames,
    channel: Channel,
) -> Result<Subscriber<ipc::Service, T, ()>, ChannelError> {
    open_channel::<T>(node, names, channel)?.subscriber()
}

/// A subscriber on `channel` that keeps every message up to its record buffer between two
/// receives (see [`ChannelPort::recording_subscriber`]).
pub fn recording_subscriber<T: std::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    names: &StackNames,
    channel: Channel,
) -> Result<Subscriber<ipc::Service, T, ()>, ChannelError> {
    open_channel::<T>(node, names, channel)?.recording_subscriber()
}

/// A notifier of `signal` (see [`open_signal`]).
pub fn notifier(
    node: &Node<ipc::Service>,
    names: &StackNames,
    signal: Signal,
) -> Result<Notifier<ipc::Service>, ChannelError> {
    open_signal(node, names, signal)?.notifier()
}

/// A listener of `signal` (see [`open_signal`]).
pub fn listener(
    node: &Node<ipc::Service>,
    names: &StackNames,
    signal: Signal,
) -> Result<Listener<ipc::Service>, ChannelError> {
    open_signal(node, names, signal)?.listener()
}

/// A camera frame loaned from `publisher`, every field at its default, built in place (a
/// frame is too large to pass through the stack).
pub fn loan_default_frame(
    publisher: &Publisher<ipc::Service, messages::CameraFrame, ()>,
) -> Result<SampleMut<ipc::Service, messages::CameraFrame, ()>, LoanError> {
    let mut sample = publisher.loan_uninit()?;
    // SAFETY: placement_default initialises every field of the frame in place.
    unsafe { messages::CameraFrame::placement_default(sample.payload_mut().as_mut_ptr()) };
    // SAFETY: initialised just above.
    Ok(unsafe { sample.assume_init() })
}

/// [`open_channel`] with an explicit schema version (tests use it to play an old process).
#[doc(hidden)]
pub fn open_with_version<T: std::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    names: &StackNames,
    channel: Channel,
    version: &'static str,
) -> Result<ChannelPort<T>, ChannelError> {
    let name = names.service_name(channel);
    let service_name = service_name(&name)?;
    let key = attribute_key();
    let value: AttributeValue = version.try_into().expect("version string is valid");
    let verifier = AttributeVerifier::new()
        .require(&key, &value)
        .expect("one attribute fits");
    let builder = || {
        node.service_builder(&service_name)
            .publish_subscribe::<T>()
            .subscriber_max_buffer_size(channel.record_buffer())
            .history_size(1)
            .enable_safe_overflow(true)
            .max_publishers(channel.max_publishers())
            .max_subscribers(8)
    };
    match builder().open_or_create_with_attributes(&verifier) {
        Ok(service) => Ok(ChannelPort {
            service,
            name,
            channel,
        }),
        Err(PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
            PublishSubscribeOpenError::IncompatibleAttributes,
        )) => {
            // Report the version the existing service carries.
            let found = node
                .service_builder(&service_name)
                .publish_subscribe::<T>()
                .open()
                .ok()
                .and_then(|s| s.attributes().key_value(&key, 0).map(|v| v.to_string()))
                .unwrap_or_else(|| "none (or unreadable)".to_string());
            Err(ChannelError::SchemaMismatch {
                service: name,
                ours: version,
                found,
            })
        }
        Err(PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
            PublishSubscribeOpenError::IncompatibleTypes,
        )) => Err(ChannelError::IncompatibleType {
            service: name,
            type_name: std::any::type_name::<T>(),
            ours: version,
        }),
        Err(source) => Err(ChannelError::Open {
            service: name,
            source,
        }),
    }
}
