//! Same-host channels for codec frames over iceoryx2 shared memory.
//!
//! A frame is the byte string that [`codec::encode`](crate::codec::encode)
//! produces; this module moves frames and never looks inside them.
//!
//! # Routes and service names
//!
//! Every run has its own namespace, so concurrent runs (and concurrent tests)
//! never see each other's frames. A [`Route`] names one direction:
//!
//! | route | data service | wake-up service | writers → readers |
//! |---|---|---|---|
//! | [`Route::ToLearner`] | `curio/<run>/to-learner` | `curio/<run>/to-learner/wake` | every worker → the learner |
//! | [`Route::ToWorker`] | `curio/<run>/to-worker/<mailbox>` | `curio/<run>/to-worker/<mailbox>/wake` | the learner → one worker |
//!
//! One service per worker (rather than one broadcast service) keeps leases
//! private to their worker: a worker never wakes up for, or copies, another
//! worker's lease. A worker's service is named by its [`Mailbox`], a random
//! number the worker draws before it has a learner-assigned id, and every
//! frame carries its sender's mailbox in the sample's user header, so the
//! learner knows where a frame came from and where to answer.
//!
//! # Delivery
//!
//! Frames are delivered in order. Towards the learner they are not dropped
//! while the learner reads: the data service disables safe overflow and
//! the writer retries until the frame fits the reader's buffer, so a learner
//! that stops reading blocks [`Sender::send`], but only for
//! [`limits::SEND_PATIENCE`]; then the frame is dropped and `send` returns 0
//! (a lost result comes back at its lease's deadline). Every route has one
//! reader only, its owner: a process that subscribes to a run's inbox
//! before the learner makes the learner fail at start with
//! [`ShmError::ReaderTaken`], one that tries later fails itself, so no
//! stranger can hold back the workers by never reading. Towards a worker a
//! frame that does not fit the worker's buffer is dropped instead
//! ([`Sender::send`] then returns 0): a worker whose buffer is full is stuck
//! or dead, and the learner must never wait for it; the lease deadline takes
//! care of what was lost. A frame sent while no reader is connected is not
//! kept (iceoryx2 history is off); [`Sender::receivers`] tells whether one is
//! connected.
//!
//! A reader connects to a new writer lazily, on its next receive. Frames of a
//! writer that is closed before then are lost with it, so keep a [`Sender`]
//! open until the peer has answered its last frame (for a worker: until the
//! learner's `Shutdown` or the end of the run), not just until `send` returns.
//!
//! # Threads and signals
//!
//! Ports use [`ipc_threadsafe::Service`], so a [`Sender`] or [`Receiver`] may
//! move between threads or live inside an async task. iceoryx2's own signal
//! handling is disabled: the host program owns SIGINT and SIGTERM.
//!
//! # Dead peers
//!
//! A process that dies without closing its node leaves stale ports that still
//! count as connected. iceoryx2 does not detect this by itself; the learner
//! calls [`ShmNode::cleanup_dead_nodes`] periodically (and creating a node or
//! opening a service also cleans up). Peers find out whether the other side
//! lives by its node: [`ShmNode::alive_node_names`] lists the nodes whose
//! processes live, and [`learner_node_name`] and [`worker_node_name`] are the
//! names the two sides use. A node that is missing from the list is as gone
//! as a dead one: any process that creates a node may clean up dead nodes
//! before anyone else sees them.
//!
//! A process killed while it created a service can leave an empty
//! shared-memory object that iceoryx2 would wait for without end, in every
//! later process of the user that cleans up dead nodes or opens that
//! service, or a static configuration it never finished, which makes
//! every later open of the service fail; both are removed first
//! ([`abandoned`]).
//!
//! # Users
//!
//! Each user's iceoryx2 state lives apart: `/tmp/iceoryx2-<uid>/` and
//! `/dev/shm/iox2_<uid>_*` (the uid appended to iceoryx2's configured root
//! and prefix), so several users can run on one host, and a learner and its
//! workers must run as the same user. Containers must share both.

use core::time::Duration;
use std::time::Instant;

use iceoryx2::node::NodeCreationFailure;
use iceoryx2::port::listener::{Listener, ListenerCreateError, ListenerWaitError};
use iceoryx2::port::notifier::{Notifier, NotifierCreateError, NotifierNotifyError};
use iceoryx2::port::publisher::{Publisher, PublisherCreateError};
use iceoryx2::port::subscriber::{Subscriber, SubscriberCreateError};
use iceoryx2::port::{BackpressureAction, BackpressureInfo, LoanError, ReceiveError, SendError};
use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::EventOpenOrCreateError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use std::collections::BTreeSet;

use iceoryx2::node::{NodeListFailure, NodeState, NodeView};

use crate::link::{Delivery, FrameSender, LearnerLink, LinkError, WorkerLink};

mod abandoned;
use abandoned::Abandoned;

/// The iceoryx2 service flavour of every port here: inter-process and
/// `Send + Sync`.
type Flavour = ipc_threadsafe::Service;
type DataFactory = PubSubFactory<Flavour, [u8], u64>;
type WakeFactory = EventFactory<Flavour>;

pub use crate::run_id::{MAX_RUN_ID_LEN, RunId};

/// Tuning shared by both ends of a route. Both ends must use the same values:
/// iceoryx2 refuses to open a service whose settings differ from its creator's.
pub mod limits {
    /// Frames a reader may hold unread before writers wait.
    pub const READER_BUFFER: usize = 64;
    /// Writers per route (workers on one host, plus slack for restarts).
    pub const MAX_WRITERS: usize = 256;
    /// Readers per route: one, its owner (the learner for the run's inbox,
    /// the worker for its mailbox), so that no other process can subscribe
    /// and, by never reading, hold back every writer.
    pub const MAX_READERS: usize = 1;
    /// Nodes per service.
    pub const MAX_NODES: usize = MAX_WRITERS + MAX_READERS;
    /// Bytes a writer reserves up front; larger frames grow its segment.
    pub const INITIAL_FRAME_BYTES: usize = 64 * 1024;
    /// How long a frame towards the learner waits for room in the learner's
    /// buffer before it is dropped.
    pub const SEND_PATIENCE: core::time::Duration = core::time::Duration::from_secs(10);
    /// How long opening a service or a reader retries what a dead process
    /// left behind (a service it was creating, its reader port) before
    /// giving up.
    pub const OPEN_PATIENCE: core::time::Duration = core::time::Duration::from_secs(5);
}

/// Errors of the shared-memory channels.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ShmError {
    /// The run id is empty, too long or has characters other than ASCII
    /// letters, digits, `-` and `_`.
    #[error("run id {0:?} is invalid: use 1 to 64 ASCII letters, digits, '-' or '_'")]
    InvalidRunId(String),
    /// iceoryx2 rejected a node or service name.
    #[error("iceoryx2 rejected the name {name:?}; use a shorter run id of ASCII letters, digits, '-' or '_'")]
    InvalidName {
        /// The rejected name.
        name: String,
    },
    /// The iceoryx2 node could not be created.
    #[error(
        "cannot create the iceoryx2 node ({0:?}): check that /tmp and /dev/shm are writable by this user and not \
         full (`df -h /dev/shm`)"
    )]
    Node(NodeCreationFailure),
    /// The data service could not be opened or created (transient states
    /// such as `HangsInCreation` are retried for [`limits::OPEN_PATIENCE`]
    /// first).
    #[error(
        "cannot open the data service {service:?} ({cause:?}): if a process of this run died just now, \
         retry in a few seconds; if it persists, a process of another version uses the same run id: stop it \
         or choose another run id"
    )]
    DataService {
        /// The service name.
        service: String,
        /// What iceoryx2 reported.
        cause: PublishSubscribeOpenOrCreateError,
    },
    /// The wake-up service could not be opened or created (transient states
    /// are retried first, as for the data service).
    #[error(
        "cannot open the wake-up service {service:?} ({cause:?}): if a process of this run died just now, \
         retry in a few seconds; if it persists, a process of another version uses the same run id: stop it \
         or choose another run id"
    )]
    WakeService {
        /// The service name.
        service: String,
        /// What iceoryx2 reported.
        cause: EventOpenOrCreateError,
    },
    /// A writer port could not be created (too many writers on the route?).
    #[error(
        "cannot create a writer port ({0:?}): the route takes at most {max} writers; stop workers that are \
         not needed, or wait a few seconds if many just died",
        max = limits::MAX_WRITERS
    )]
    Publisher(PublisherCreateError),
    /// A reader port could not be created.
    #[error(
        "cannot create a reader port ({0:?}): another process may already read this route; check for a \
         second learner or worker with the same run id"
    )]
    Subscriber(SubscriberCreateError),
    /// Another process reads the route, which allows only one reader.
    #[error(
        "another process reads {service:?} (a learner with the same run id, or a stranger): stop it or \
         choose another run id"
    )]
    ReaderTaken {
        /// The data service.
        service: String,
    },
    /// The wake-up notifier could not be created.
    #[error(
        "cannot create a wake-up notifier ({0:?}): the route takes at most {max} writers; stop workers that \
         are not needed",
        max = limits::MAX_WRITERS
    )]
    Notifier(NotifierCreateError),
    /// The wake-up listener could not be created.
    #[error(
        "cannot create a wake-up listener ({0:?}): another process may already listen on this route; check \
         for a second learner or worker with the same run id"
    )]
    Listener(ListenerCreateError),
    /// No shared-memory slot for the frame.
    #[error(
        "cannot loan {len} bytes of shared memory ({cause:?}): /dev/shm may be full (`df -h /dev/shm`); free \
         it or give the container a larger one"
    )]
    Loan {
        /// The frame length.
        len: usize,
        /// What iceoryx2 reported.
        cause: LoanError,
    },
    /// The frame could not be delivered.
    #[error(
        "cannot send the frame ({0:?}): the reader's side of the route is gone or broken; restart the run's processes"
    )]
    Send(SendError),
    /// The readers could not be woken up.
    #[error(
        "cannot wake up the reader ({0:?}): the reader's side of the route is gone or broken; restart the run's processes"
    )]
    Notify(NotifierNotifyError),
    /// A frame could not be taken from shared memory.
    #[error(
        "cannot receive a frame ({0:?}): a writer's shared memory is gone; the writer probably died, restart it"
    )]
    Receive(ReceiveError),
    /// Waiting for a wake-up failed.
    #[error("cannot wait for a wake-up ({0:?}): the wake-up service is broken; restart the run's processes")]
    Wait(ListenerWaitError),
    /// This user's iceoryx2 directories could not be worked out.
    #[error("cannot set up this user's iceoryx2 state: {0}")]
    UserState(String),
    /// The host's nodes could not be listed.
    #[error(
        "cannot list the iceoryx2 nodes ({0:?}): check that this user can read /tmp/iceoryx2-<uid> and that \
         the learner and its workers run as the same user"
    )]
    List(NodeListFailure),
}

impl From<crate::run_id::InvalidRunId> for ShmError {
    fn from(e: crate::run_id::InvalidRunId) -> Self {
        ShmError::InvalidRunId(e.0)
    }
}

impl From<ShmError> for LinkError {
    fn from(e: ShmError) -> Self {
        LinkError::transport(e)
    }
}

/// Where a worker receives its frames, and the sender tag of every frame
/// (see the module docs). Workers draw theirs at random
/// ([`Mailbox::random`]); the learner's is [`Mailbox::LEARNER`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Mailbox(pub u64);

impl Mailbox {
    /// The learner's tag.
    pub const LEARNER: Mailbox = Mailbox(0);

    /// A random mailbox other than [`LEARNER`](Self::LEARNER), from the
    /// standard library's per-process random hash keys, the process id and
    /// the clock. It identifies a worker session and never enters a result.
    pub fn random() -> Self {
        use std::hash::{BuildHasher, Hasher};
        let mut h = std::collections::hash_map::RandomState::new().build_hasher();
        h.write_u32(std::process::id());
        if let Ok(t) = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH) {
            h.write_u128(t.as_nanos());
        }
        Mailbox(h.finish().max(1))
    }
}

impl std::fmt::Display for Mailbox {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:016x}", self.0)
    }
}

/// This process's user id (the owner of `/proc/self`), without unsafe code
/// or a C library call.
pub fn user_id() -> std::io::Result<u32> {
    use std::os::unix::fs::MetadataExt;
    Ok(std::fs::metadata("/proc/self")?.uid())
}

/// A directory of this user's own for curio's host-local state (run-id
/// locks): `<temp dir>/curio-<uid>`, created with mode 0700 if missing, and
/// refused if another user owns it or others may write it.
pub fn user_state_dir() -> std::io::Result<std::path::PathBuf> {
    use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
    let uid = user_id()?;
    let dir = std::env::temp_dir().join(format!("curio-{uid}"));
    match std::fs::DirBuilder::new().mode(0o700).create(&dir) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(e) => return Err(e),
    }
    let meta = std::fs::symlink_metadata(&dir)?;
    if !meta.is_dir() || meta.uid() != uid || meta.permissions().mode() & 0o022 != 0 {
        return Err(std::io::Error::new(
            std::io::ErrorKind::PermissionDenied,
            format!("{} is not a directory of user {uid} that only it may write; remove it", dir.display()),
        ));
    }
    Ok(dir)
}

/// The iceoryx2 configuration of this user: iceoryx2's (its defaults, or
/// an `iceoryx2.toml` it finds) with the user id appended to the root
/// directory (`/tmp/iceoryx2-<uid>/`) and to the shared-memory file prefix
/// (`/dev/shm/iox2_<uid>_*`), so that each user's nodes and services live
/// apart. iceoryx2 creates its root directory for its first user only
/// (mode 0750), so a shared root would lock every other user out.
fn user_config() -> Result<(Config, Abandoned), ShmError> {
    let uid = user_id().map_err(|e| ShmError::UserState(e.to_string()))?;
    let mut config = Config::global_config().clone();
    let root = config.global.root_path().to_string();
    let root = format!("{}-{uid}/", root.trim_end_matches('/'));
    let root =
        Path::new(root.as_bytes()).map_err(|e| ShmError::UserState(format!("root {root:?}: {e:?}")))?;
    config.global.set_root_path(&root);
    let prefix = format!("{}{uid}_", config.global.prefix);
    config.global.prefix = FileName::new(prefix.as_bytes())
        .map_err(|e| ShmError::UserState(format!("prefix {prefix:?}: {e:?}")))?;
    let statics = std::path::PathBuf::from(config.global.service_dir().to_string());
    Ok((config, Abandoned::new(statics, &prefix, uid)))
}

/// The node name of the learner of `run`.
pub fn learner_node_name(run: &RunId) -> String {
    format!("curio-learner-{}", run.as_str())
}

/// The node name of the worker with `mailbox` in `run`.
pub fn worker_node_name(run: &RunId, mailbox: Mailbox) -> String {
    format!("curio-worker-{}-{mailbox}", run.as_str())
}

/// One direction of a run's traffic.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Route {
    /// From any worker to the learner.
    ToLearner,
    /// From the learner to the worker with this mailbox.
    ToWorker(Mailbox),
}

impl Route {
    /// The data service's name within `run` (see the module docs).
    pub fn service_name(self, run: &RunId) -> String {
        match self {
            Route::ToLearner => format!("curio/{}/to-learner", run.as_str()),
            Route::ToWorker(mailbox) => format!("curio/{}/to-worker/{mailbox}", run.as_str()),
        }
    }

    /// The wake-up (event) service's name within `run`.
    pub fn wake_service_name(self, run: &RunId) -> String {
        format!("{}/wake", self.service_name(run))
    }
}

/// One process's (or thread's) attachment to a run: an iceoryx2 node from
/// which [`Sender`]s and [`Receiver`]s are opened.
#[derive(Debug)]
pub struct ShmNode {
    node: Node<Flavour>,
    run: RunId,
    /// This user's half-created objects, removed before every call that
    /// could wait for one (see [`abandoned`]).
    abandoned: Abandoned,
}

impl ShmNode {
    /// Creates a node named `name` (for `iox2 node list`) attached to `run`,
    /// with iceoryx2's signal handling disabled.
    ///
    /// The first call lowers iceoryx2's log level to `Error` unless
    /// `IOX2_LOG_LEVEL` says otherwise, which silences the warning about a
    /// missing `iceoryx2.toml`.
    pub fn open(run: &RunId, name: &str) -> Result<Self, ShmError> {
        static QUIET: std::sync::Once = std::sync::Once::new();
        QUIET.call_once(|| set_log_level_from_env_or(LogLevel::Error));
        let node_name = NodeName::new(name).map_err(|_| ShmError::InvalidName { name: name.to_owned() })?;
        let (config, abandoned) = user_config()?;
        abandoned.start_janitor();
        // Creating a node cleans up dead nodes.
        abandoned.settle();
        let node = NodeBuilder::new()
            .config(&config)
            .name(&node_name)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Flavour>()
            .map_err(ShmError::Node)?;
        Ok(Self { node, run: run.clone(), abandoned })
    }

    /// The run this node belongs to.
    pub fn run(&self) -> &RunId {
        &self.run
    }

    /// Opens a writer on `route` whose frames carry `from` as their sender.
    pub fn sender(&self, route: Route, from: Mailbox) -> Result<Sender, ShmError> {
        self.sender_with_patience(route, from, limits::SEND_PATIENCE)
    }

    /// [`sender`](Self::sender) whose frames towards the learner wait at most
    /// `patience` for room.
    fn sender_with_patience(
        &self,
        route: Route,
        from: Mailbox,
        patience: Duration,
    ) -> Result<Sender, ShmError> {
        let (data, wake) = self.services(route)?;
        let backpressure = match route {
            Route::ToLearner => BackpressureStrategy::RetryUntilDelivered,
            Route::ToWorker(_) => BackpressureStrategy::DiscardData,
        };
        let publisher = data
            .publisher_builder()
            .initial_max_slice_len(limits::INITIAL_FRAME_BYTES)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(backpressure);
        let publisher = match route {
            Route::ToLearner => publisher.set_backpressure_handler(give_up_after(patience)),
            Route::ToWorker(_) => publisher,
        }
        .create()
        .map_err(ShmError::Publisher)?;
        let notifier = wake.notifier_builder().create().map_err(ShmError::Notifier)?;
        Ok(Sender { publisher, notifier, data, from })
    }

    /// Opens the reader of `route`, its only one: if another process holds
    /// it, dead nodes are cleaned up (a killed reader's port counts until
    /// then) and the reader retried for [`limits::OPEN_PATIENCE`], then
    /// [`ShmError::ReaderTaken`].
    pub fn receiver(&self, route: Route) -> Result<Receiver, ShmError> {
        let (data, wake) = self.services(route)?;
        let taken = |e: &ShmError| {
            matches!(
                e,
                ShmError::Subscriber(SubscriberCreateError::ExceedsMaxSupportedSubscribers)
                    | ShmError::Listener(ListenerCreateError::ExceedsMaxSupportedListeners)
            )
        };
        let open = || {
            let subscriber = data
                .subscriber_builder()
                .buffer_size(limits::READER_BUFFER)
                .create()
                .map_err(ShmError::Subscriber)?;
            let listener = wake.listener_builder().create().map_err(ShmError::Listener)?;
            Ok((subscriber, listener))
        };
        let (subscriber, listener) = retry(limits::OPEN_PATIENCE, taken, || {
            let attempt = open();
            if attempt.as_ref().is_err_and(taken) {
                self.cleanup_dead_nodes();
            }
            attempt
        })
        .map_err(|e| {
            if taken(&e) { ShmError::ReaderTaken { service: route.service_name(&self.run) } } else { e }
        })?;
        Ok(Receiver { subscriber, listener, data })
    }

    /// Removes what dead processes left behind (their nodes' ports, locks and
    /// shared memory) and returns how many dead nodes were cleaned up.
    ///
    /// Dead nodes that could not be cleaned up (another process is cleaning
    /// them, or permissions) are left for a later call.
    pub fn cleanup_dead_nodes(&self) -> u64 {
        self.abandoned.settle();
        self.node.try_cleanup_dead_nodes().cleanups
    }

    /// The names of the host's nodes whose processes are alive, this one's
    /// included. Dead nodes and nodes without a name are left out.
    pub fn alive_node_names(&self) -> Result<BTreeSet<String>, ShmError> {
        let mut names = BTreeSet::new();
        Node::<Flavour>::list(self.node.config(), |state| {
            if let NodeState::Alive(view) = &state
                && let Some(details) = view.details()
            {
                names.insert(details.name().as_str().to_owned());
            }
            CallbackProgression::Continue
        })
        .map_err(ShmError::List)?;
        Ok(names)
    }

    /// Opens or creates the route's two services, retrying for
    /// [`limits::OPEN_PATIENCE`] while one is in a state a dead or busy
    /// process leaves for a moment (iceoryx2 cleaning up a killed learner's
    /// service reports `HangsInCreation`).
    fn services(&self, route: Route) -> Result<(DataFactory, WakeFactory), ShmError> {
        // Opening a service cleans up dead nodes, and opens its dynamic
        // configuration.
        self.abandoned.settle();
        let name = route.service_name(&self.run);
        let data_name = service_name(&name)?;
        let data = retry(limits::OPEN_PATIENCE, transient_data, || {
            self.node
                .service_builder(&data_name)
                .publish_subscribe::<[u8]>()
                .user_header::<u64>()
                .max_publishers(limits::MAX_WRITERS)
                .max_subscribers(limits::MAX_READERS)
                .max_nodes(limits::MAX_NODES)
                .subscriber_max_buffer_size(limits::READER_BUFFER)
                .history_size(0)
                .enable_safe_overflow(false)
                .open_or_create()
        })
        .map_err(|cause| ShmError::DataService { service: name, cause })?;
        let name = route.wake_service_name(&self.run);
        let wake_name = service_name(&name)?;
        let wake = retry(limits::OPEN_PATIENCE, transient_wake, || {
            self.node
                .service_builder(&wake_name)
                .event()
                .max_notifiers(limits::MAX_WRITERS)
                .max_listeners(limits::MAX_READERS)
                .max_nodes(limits::MAX_NODES)
                .open_or_create()
        })
        .map_err(|cause| ShmError::WakeService { service: name, cause })?;
        Ok((data, wake))
    }
}

impl Drop for ShmNode {
    /// Dropping the node cleans up dead nodes.
    fn drop(&mut self) {
        self.abandoned.settle();
    }
}

/// Errors of opening a data service that pass by themselves.
fn transient_data(e: &PublishSubscribeOpenOrCreateError) -> bool {
    use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError as Open;
    matches!(
        e,
        PublishSubscribeOpenOrCreateError::SystemInFlux
            | PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
                Open::HangsInCreation | Open::IsMarkedForDestruction | Open::ServiceInCorruptedState
            )
    )
}

/// Errors of opening a wake-up service that pass by themselves.
fn transient_wake(e: &EventOpenOrCreateError) -> bool {
    use iceoryx2::service::builder::event::EventOpenError as Open;
    matches!(
        e,
        EventOpenOrCreateError::SystemInFlux
            | EventOpenOrCreateError::EventOpenError(
                Open::HangsInCreation | Open::IsMarkedForDestruction | Open::ServiceInCorruptedState
            )
    )
}

/// Calls `attempt` until it succeeds, fails with an error `transient` does
/// not accept, or `patience` has passed since the first call; returns the
/// last outcome. Waits 20 ms between attempts: what it waits for is another
/// process's cleanup, which nothing here can be woken up by.
fn retry<T, E>(
    patience: Duration,
    transient: impl Fn(&E) -> bool,
    mut attempt: impl FnMut() -> Result<T, E>,
) -> Result<T, E> {
    let give_up = Instant::now() + patience;
    loop {
        match attempt() {
            Err(e) if transient(&e) && Instant::now() < give_up => {
                std::thread::sleep(Duration::from_millis(20));
            }
            outcome => return outcome,
        }
    }
}

/// A backpressure handler that waits for room in a reader's buffer for
/// `patience`, then drops the frame for that reader.
fn give_up_after(patience: Duration) -> impl Fn(&BackpressureInfo) -> BackpressureAction + Send + 'static {
    move |info: &BackpressureInfo| {
        if info.elapsed_time >= patience {
            BackpressureAction::DiscardData
        } else {
            BackpressureAction::Retry
        }
    }
}

fn service_name(name: &str) -> Result<ServiceName, ShmError> {
    ServiceName::new(name).map_err(|_| ShmError::InvalidName { name: name.to_owned() })
}

/// Writes frames into one route.
#[derive(Debug)]
pub struct Sender {
    publisher: Publisher<Flavour, [u8], u64>,
    notifier: Notifier<Flavour>,
    data: DataFactory,
    from: Mailbox,
}

impl Sender {
    /// Copies `frame` into a shared-memory slot of exactly its length, tags
    /// it with the sender's mailbox, hands the slot to the route's reader and
    /// wakes the reader up. Returns how many readers received it (0 when none
    /// is connected, or when a worker's buffer is full).
    ///
    /// Towards the learner, waits while its buffer is full, at most
    /// [`limits::SEND_PATIENCE`], and then drops the frame and returns 0
    /// (see the module docs).
    pub fn send(&self, frame: &[u8]) -> Result<usize, ShmError> {
        let mut slot = self
            .publisher
            .loan_slice_uninit(frame.len())
            .map_err(|cause| ShmError::Loan { len: frame.len(), cause })?;
        *slot.user_header_mut() = self.from.0;
        let delivered = slot.write_from_slice(frame).send().map_err(ShmError::Send)?;
        self.notifier.notify().map_err(ShmError::Notify)?;
        Ok(delivered)
    }

    /// How many readers are connected to the route, dead ones included until
    /// [`ShmNode::cleanup_dead_nodes`] removes them.
    pub fn receivers(&self) -> usize {
        self.data.dynamic_config().number_of_subscribers()
    }
}

/// Reads frames from one route.
#[derive(Debug)]
pub struct Receiver {
    subscriber: Subscriber<Flavour, [u8], u64>,
    listener: Listener<Flavour>,
    data: DataFactory,
}

impl Receiver {
    /// How many writers are connected to the route, dead ones included until
    /// [`ShmNode::cleanup_dead_nodes`] removes them.
    pub fn senders(&self) -> usize {
        self.data.dynamic_config().number_of_publishers()
    }

    /// Calls `f` on every frame available now, in order, with its sender's
    /// mailbox, borrowing the frame from shared memory; returns how many
    /// there were. Never blocks.
    pub fn drain_with(&self, mut f: impl FnMut(Mailbox, &[u8])) -> Result<usize, ShmError> {
        let mut n = 0;
        while let Some(sample) = self.subscriber.receive().map_err(ShmError::Receive)? {
            f(Mailbox(*sample.user_header()), sample.payload());
            n += 1;
        }
        Ok(n)
    }

    /// Waits up to `timeout` for frames, then calls `f` on every available
    /// one and returns how many there were: 0 means the timeout passed with
    /// nothing sent, or a signal interrupted the wait.
    ///
    /// Sleeps on the wake-up service between checks; wake-ups coalesce, so
    /// each one drains everything that arrived.
    pub fn recv_with(&self, timeout: Duration, mut f: impl FnMut(Mailbox, &[u8])) -> Result<usize, ShmError> {
        let deadline = Instant::now() + timeout;
        loop {
            // Drain first: a frame may have arrived with a wake-up consumed
            // by an earlier call.
            let n = self.drain_with(&mut f)?;
            if n > 0 {
                return Ok(n);
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(0);
            }
            match self.listener.timed_wait(|_| {}, left) {
                Ok(_) => {}
                // A signal woke the process: return to the caller, which
                // decides whether it means to stop.
                Err(ListenerWaitError::InterruptSignal) => return self.drain_with(&mut f),
                Err(e) => return Err(ShmError::Wait(e)),
            }
        }
    }

    /// Like [`recv_with`](Self::recv_with), but copies the frames out of
    /// shared memory; an empty vector means the timeout passed.
    pub fn recv_timeout(&self, timeout: Duration) -> Result<Vec<(Mailbox, Vec<u8>)>, ShmError> {
        let mut frames = Vec::new();
        self.recv_with(timeout, |from, frame| frames.push((from, frame.to_vec())))?;
        Ok(frames)
    }
}

/// The learner's end of a run as a [`LearnerLink`]: the run's inbox, and one
/// outbox per worker, opened on the first frame to it.
///
/// A peer is a worker's [`Mailbox`]; frames tagged with
/// [`Mailbox::LEARNER`] are dropped (only a forger sends them). A peer has
/// departed when its node (`worker_node_name(run, mailbox)`) is missing
/// from the host's live nodes; every check then cleans up dead nodes, so
/// their stale ports neither count as connected nor hold memory.
#[derive(Debug)]
pub struct ShmLearnerLink {
    node: ShmNode,
    inbox: Receiver,
    outboxes: std::collections::HashMap<Mailbox, Sender>,
}

impl ShmLearnerLink {
    /// Opens the learner's node `learner_node_name(run)`, cleans up dead
    /// nodes and opens the run's inbox.
    ///
    /// # Errors
    /// [`ShmError`] if shared memory fails or another process reads the
    /// inbox ([`ShmError::ReaderTaken`]).
    pub fn open(run: &RunId) -> Result<Self, ShmError> {
        let node = ShmNode::open(run, &learner_node_name(run))?;
        node.cleanup_dead_nodes();
        let inbox = node.receiver(Route::ToLearner)?;
        Ok(Self { node, inbox, outboxes: std::collections::HashMap::new() })
    }

    /// The run.
    pub fn run(&self) -> &RunId {
        self.node.run()
    }
}

impl LearnerLink for ShmLearnerLink {
    type Peer = Mailbox;
    const PEER_KIND: &'static str = "mailbox";

    fn recv(
        &mut self,
        timeout: Duration,
        on_frame: &mut dyn FnMut(Mailbox, &[u8]),
    ) -> Result<usize, LinkError> {
        let mut n = 0;
        self.inbox.recv_with(timeout, |from, frame| {
            // Nobody but the learner sends as the learner.
            if from != Mailbox::LEARNER {
                n += 1;
                on_frame(from, frame);
            }
        })?;
        Ok(n)
    }

    fn send(&mut self, peer: Mailbox, frame: &[u8]) -> Result<Delivery, LinkError> {
        let outbox = match self.outboxes.entry(peer) {
            std::collections::hash_map::Entry::Occupied(o) => o.into_mut(),
            std::collections::hash_map::Entry::Vacant(v) => {
                v.insert(self.node.sender(Route::ToWorker(peer), Mailbox::LEARNER)?)
            }
        };
        Ok(if outbox.send(frame)? > 0 { Delivery::Delivered } else { Delivery::Dropped })
    }

    fn departed(&mut self, peers: &[Mailbox]) -> Result<Vec<Mailbox>, LinkError> {
        let alive = self.node.alive_node_names()?;
        let run = self.node.run();
        let gone = peers.iter().copied().filter(|p| !alive.contains(&worker_node_name(run, *p))).collect();
        self.node.cleanup_dead_nodes();
        Ok(gone)
    }

    fn release(&mut self, peer: Mailbox) {
        self.outboxes.remove(&peer);
    }
}

/// A worker's end of a run as a [`WorkerLink`]: its node
/// `worker_node_name(run, mailbox)` for a fresh random mailbox, its inbox
/// `Route::ToWorker(mailbox)` and its outbox to the learner.
///
/// Only frames tagged [`Mailbox::LEARNER`] are handed over; the learner
/// lives while its node `learner_node_name(run)` does.
#[derive(Debug)]
pub struct ShmWorkerLink {
    node: ShmNode,
    inbox: Receiver,
    outbox: ShmFrameSender,
    learner: String,
}

/// A cloneable sender to the learner (see [`WorkerLink::sender`]); the
/// ports are `Send + Sync`, so episode threads share one.
#[derive(Clone, Debug)]
pub struct ShmFrameSender(std::sync::Arc<Sender>);

impl FrameSender for ShmFrameSender {
    fn send(&self, frame: &[u8]) -> Result<Delivery, LinkError> {
        Ok(if self.0.send(frame)? > 0 { Delivery::Delivered } else { Delivery::Dropped })
    }
}

impl ShmWorkerLink {
    /// Draws a random mailbox and opens the worker's node, inbox and outbox.
    ///
    /// # Errors
    /// [`ShmError`] if shared memory fails.
    pub fn open(run: &RunId) -> Result<Self, ShmError> {
        let mailbox = Mailbox::random();
        let node = ShmNode::open(run, &worker_node_name(run, mailbox))?;
        let inbox = node.receiver(Route::ToWorker(mailbox))?;
        let outbox = ShmFrameSender(std::sync::Arc::new(node.sender(Route::ToLearner, mailbox)?));
        Ok(Self { node, inbox, outbox, learner: learner_node_name(run) })
    }
}

impl WorkerLink for ShmWorkerLink {
    type Sender = ShmFrameSender;

    fn recv(&mut self, timeout: Duration, on_frame: &mut dyn FnMut(&[u8])) -> Result<usize, LinkError> {
        let mut n = 0;
        self.inbox.recv_with(timeout, |from, frame| {
            if from == Mailbox::LEARNER {
                n += 1;
                on_frame(frame);
            }
        })?;
        Ok(n)
    }

    fn sender(&self) -> ShmFrameSender {
        self.outbox.clone()
    }

    fn learner_alive(&mut self) -> Result<bool, LinkError> {
        Ok(self.node.alive_node_names()?.contains(&self.learner))
    }
}

#[cfg(all(test, feature = "shm"))]
mod tests {
    use super::*;
    use crate::codec;
    use crate::wire::{Heartbeat, Hello, Message, WorkerId};

    /// A run id unique to this process and call, so tests never share services.
    fn unique_run(tag: &str) -> RunId {
        use std::sync::atomic::{AtomicU32, Ordering};
        static NEXT: AtomicU32 = AtomicU32::new(0);
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        RunId::new(&format!("test-{tag}-{}-{n}", std::process::id())).unwrap()
    }

    use std::sync::RwLock;
    use std::thread;

    /// Creating or dropping a node cleans up every dead node on the host, so
    /// the dead-node test holds this exclusively between killing its child
    /// and cleaning up; every other test holds it shared.
    static NODES: RwLock<()> = RwLock::new(());

    const WAIT: Duration = Duration::from_secs(30);

    /// A frame of about `len` bytes (a `Hello` with a long worker name).
    fn frame(len: usize, tag: u8) -> (Message, Vec<u8>) {
        let msg = Message::Hello(Hello {
            protocol_version: 1,
            worker_name: char::from(b'a' + tag % 26).to_string().repeat(len.saturating_sub(32)),
            host: "h".into(),
            task_id: "reaching".into(),
            context_dim: 2,
            action_dim: 3,
            capacity: u32::from(tag),
            hardware: false,
            context_box: crate::bounds::BoxBounds::new(vec![0.0; 2], vec![1.0; 2]).unwrap(),
            action_bounds: None,
            episode_ms: 0,
            facts: Vec::new(),
        });
        let bytes = codec::encode(&msg);
        (msg, bytes)
    }

    fn decode_all(frames: &[(Mailbox, Vec<u8>)]) -> Vec<Message> {
        frames
            .iter()
            .map(|(_, f)| {
                let (msg, used) = codec::decode(f).unwrap();
                assert_eq!(used, f.len(), "one message per frame");
                msg
            })
            .collect()
    }

    /// Receives until `n` frames arrived, or fails after [`WAIT`].
    fn recv_n(rx: &Receiver, n: usize) -> Vec<(Mailbox, Vec<u8>)> {
        let deadline = Instant::now() + WAIT;
        let mut frames = Vec::new();
        while frames.len() < n {
            let left = deadline.saturating_duration_since(Instant::now());
            assert!(!left.is_zero(), "only {} of {n} frames arrived", frames.len());
            frames.extend(rx.recv_timeout(left).unwrap());
        }
        frames
    }

    #[test]
    fn frames_of_many_sizes_round_trip_between_threads() {
        let _shared = NODES.read().unwrap();
        let run = unique_run("sizes");
        let sizes = [64, 1000, 4096, 64 * 1024, 64 * 1024 + 1, 300_000, 1 << 20, 100, 1 << 20, 64];
        let sent: Vec<(Message, Vec<u8>)> =
            sizes.iter().enumerate().map(|(i, &len)| frame(len, i as u8)).collect();
        assert!(sent.iter().any(|(_, b)| b.len() >= 1 << 20), "a frame of at least 1 MiB");

        let node = ShmNode::open(&run, "learner").unwrap();
        let rx = node.receiver(Route::ToLearner).unwrap();
        let frames: Vec<Vec<u8>> = sent.iter().map(|(_, b)| b.clone()).collect();
        let writer_run = run.clone();
        let writer = thread::spawn(move || {
            let node = ShmNode::open(&writer_run, "worker").unwrap();
            let tx = node.sender(Route::ToLearner, Mailbox(0xfeed)).unwrap();
            assert_eq!(tx.receivers(), 1);
            for f in &frames {
                assert_eq!(tx.send(f).unwrap(), 1, "delivered to the one reader");
            }
            // Hand the ports back rather than closing them: frames of a
            // writer that closes before the reader connected are lost.
            (node, tx)
        });
        let got = recv_n(&rx, sent.len());
        let _writer_ports = writer.join().unwrap();

        assert!(got.iter().all(|(from, _)| *from == Mailbox(0xfeed)), "every frame names its sender");
        let got_lens: Vec<usize> = got.iter().map(|(_, f)| f.len()).collect();
        let sent_lens: Vec<usize> = sent.iter().map(|(_, b)| b.len()).collect();
        assert_eq!(got_lens, sent_lens, "exact lengths, in order");
        let sent_msgs: Vec<Message> = sent.into_iter().map(|(m, _)| m).collect();
        assert_eq!(decode_all(&got), sent_msgs);
        assert!(rx.recv_timeout(Duration::from_millis(20)).unwrap().is_empty(), "nothing extra");
    }

    #[test]
    fn a_writer_opened_before_its_reader_delivers_its_first_frame() {
        let _shared = NODES.read().unwrap();
        for round in 0..20 {
            let run = unique_run("early");
            let worker = ShmNode::open(&run, "worker").unwrap();
            let tx = worker.sender(Route::ToLearner, Mailbox(round + 1)).unwrap();
            assert_eq!(tx.receivers(), 0);
            let learner = ShmNode::open(&run, "learner").unwrap();
            let rx = learner.receiver(Route::ToLearner).unwrap();
            assert_eq!(tx.receivers(), 1);
            let (msg, bytes) = frame(100, 3);
            assert_eq!(tx.send(&bytes).unwrap(), 1, "round {round}");
            let got = recv_n(&rx, 1);
            assert_eq!(decode_all(&got), [msg]);
            assert_eq!(got[0].0, Mailbox(round + 1));
        }
    }

    #[test]
    fn timeout_without_frames_is_empty() {
        let _shared = NODES.read().unwrap();
        let run = unique_run("timeout");
        let node = ShmNode::open(&run, "learner").unwrap();
        let rx = node.receiver(Route::ToWorker(Mailbox(3))).unwrap();
        let _tx = node.sender(Route::ToWorker(Mailbox(3)), Mailbox::LEARNER).unwrap();
        let timeout = Duration::from_millis(100);
        let start = Instant::now();
        assert!(rx.recv_timeout(timeout).unwrap().is_empty());
        assert!(start.elapsed() >= timeout, "returned after {:?}", start.elapsed());
        assert_eq!(rx.recv_with(Duration::ZERO, |_, _| panic!("no frame expected")).unwrap(), 0);
    }

    #[test]
    fn a_full_worker_buffer_drops_frames_instead_of_blocking_the_learner() {
        let _shared = NODES.read().unwrap();
        let run = unique_run("full");
        let node = ShmNode::open(&run, "learner").unwrap();
        let route = Route::ToWorker(Mailbox(5));
        let rx = node.receiver(route).unwrap();
        let tx = node.sender(route, Mailbox::LEARNER).unwrap();
        let (_, bytes) = frame(100, 1);
        let delivered: Vec<usize> =
            (0..limits::READER_BUFFER + 10).map(|_| tx.send(&bytes).unwrap()).collect();
        assert!(delivered[..limits::READER_BUFFER].iter().all(|&d| d == 1));
        assert!(delivered[limits::READER_BUFFER..].iter().all(|&d| d == 0), "{delivered:?}");
        let got = recv_n(&rx, limits::READER_BUFFER);
        assert!(got.iter().all(|(from, _)| *from == Mailbox::LEARNER));
        assert!(rx.recv_timeout(Duration::from_millis(20)).unwrap().is_empty(), "the overflow was dropped");
        assert_eq!(tx.send(&bytes).unwrap(), 1, "room again once read");
    }

    #[test]
    fn concurrent_runs_do_not_see_each_other() {
        let _shared = NODES.read().unwrap();
        let runs = [unique_run("iso"), unique_run("iso")];
        let handles: Vec<_> = runs
            .iter()
            .enumerate()
            .map(|(k, run)| {
                let run = run.clone();
                thread::spawn(move || {
                    let node = ShmNode::open(&run, "node").unwrap();
                    let route = Route::ToWorker(Mailbox(1));
                    let rx = node.receiver(route).unwrap();
                    let tx = node.sender(route, Mailbox::LEARNER).unwrap();
                    let sent: Vec<(Message, Vec<u8>)> = (0..20).map(|i| frame(64 + i, k as u8)).collect();
                    for (_, b) in &sent {
                        assert_eq!(tx.send(b).unwrap(), 1);
                    }
                    let got = recv_n(&rx, sent.len());
                    let sent_msgs: Vec<Message> = sent.into_iter().map(|(m, _)| m).collect();
                    assert_eq!(decode_all(&got), sent_msgs, "run {k} got only its own frames");
                    assert!(rx.recv_timeout(Duration::from_millis(50)).unwrap().is_empty());
                    assert_eq!(rx.senders(), 1);
                })
            })
            .collect();
        for h in handles {
            h.join().unwrap();
        }
    }

    /// A child process's end: parked until the test kills it, or exits
    /// should the test process die first (or after twice [`WAIT`]).
    fn wait_to_be_killed() -> ! {
        let parent = std::os::unix::process::parent_id();
        let give_up = Instant::now() + 2 * WAIT;
        while std::os::unix::process::parent_id() == parent && Instant::now() < give_up {
            thread::park_timeout(Duration::from_millis(200));
        }
        std::process::exit(1);
    }

    /// Set in the child process of [`killed_sender_is_cleaned_up`] to the run
    /// id it joins.
    const CHILD_RUN_ENV: &str = "CURIO_SHM_TEST_CHILD_RUN";

    #[test]
    fn killed_sender_is_cleaned_up() {
        if let Ok(run) = std::env::var(CHILD_RUN_ENV) {
            // Child: announce a live sender, then wait to be killed.
            let run = RunId::new(&run).unwrap();
            let node = ShmNode::open(&run, &worker_node_name(&run, Mailbox(9))).unwrap();
            let tx = node.sender(Route::ToLearner, Mailbox(9)).unwrap();
            tx.send(&codec::encode(&Message::Heartbeat(Heartbeat {
                worker_id: WorkerId(9),
                sequence: 1,
                learner_token: 2,
                paused: None,
            })))
            .unwrap();
            wait_to_be_killed();
        }

        let shared = NODES.read().unwrap();
        let run = unique_run("dead");
        let node = ShmNode::open(&run, &learner_node_name(&run)).unwrap();
        let rx = node.receiver(Route::ToLearner).unwrap();
        let mut child = std::process::Command::new(std::env::current_exe().unwrap())
            .args(["--exact", "shm::tests::killed_sender_is_cleaned_up", "--nocapture", "--test-threads=1"])
            .env(CHILD_RUN_ENV, run.as_str())
            .stdout(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let got = recv_n(&rx, 1);
        assert_eq!(
            decode_all(&got),
            [Message::Heartbeat(Heartbeat {
                worker_id: WorkerId(9),
                sequence: 1,
                learner_token: 2,
                paused: None
            })]
        );
        assert_eq!(rx.senders(), 1);
        let doomed = worker_node_name(&run, Mailbox(9));
        assert!(node.alive_node_names().unwrap().contains(&doomed), "the child's node is alive");
        assert!(node.alive_node_names().unwrap().contains(&learner_node_name(&run)), "and so is ours");

        drop(shared);
        let _exclusive = NODES.write().unwrap();
        child.kill().unwrap(); // SIGKILL: the child's node is never closed
        child.wait().unwrap();
        assert!(!node.alive_node_names().unwrap().contains(&doomed), "a killed node is not alive");
        assert_eq!(rx.senders(), 1, "a dead sender still counts until cleanup");
        let cleaned = node.cleanup_dead_nodes();
        assert!(cleaned >= 1, "cleaned up {cleaned} dead nodes");
        assert_eq!(rx.senders(), 0);
    }

    /// Set in the child process of [`a_service_half_created`] to the run id
    /// it creates a service in.
    const CHILD_HALF_RUN_ENV: &str = "CURIO_SHM_TEST_CHILD_HALF_RUN";

    /// The names of this user's iceoryx2 files in `dir` (or `/dev/shm`)
    /// that end in `suffix`.
    fn iceoryx2_files(dir: Option<std::path::PathBuf>, suffix: &str) -> BTreeSet<String> {
        let (config, _) = user_config().unwrap();
        let prefix = config.global.prefix.to_string();
        let dir = dir.unwrap_or_else(|| "/dev/shm".into());
        std::fs::read_dir(&dir)
            .unwrap()
            .filter_map(|e| e.unwrap().file_name().into_string().ok())
            .filter(|n| n.starts_with(prefix.as_str()) && n.ends_with(suffix))
            .collect()
    }

    /// Services' dynamic configurations (shared memory).
    fn dynamic_configs() -> BTreeSet<String> {
        iceoryx2_files(None, ".dynamic")
    }

    /// Services' static configurations (files) and their directory.
    fn static_configs() -> (std::path::PathBuf, BTreeSet<String>) {
        let (config, _) = user_config().unwrap();
        let dir = std::path::PathBuf::from(config.global.service_dir().to_string());
        (dir.clone(), iceoryx2_files(Some(dir), ".service"))
    }

    /// What a process killed while it created a service leaves behind.
    #[derive(Clone, Copy, Debug)]
    enum Half {
        /// Killed between creating the dynamic configuration and sizing it:
        /// an empty, write-only object.
        EmptyDynamic,
        /// Killed before it finished the static configuration and tagged
        /// its node with the service: the file written but still writable,
        /// and no dead node to clean it up with.
        UnfinishedStatic,
    }

    /// A child (this test binary, running `test`) creates a worker's mailbox
    /// services, they are left as `half` describes and the child is
    /// killed; then a new node, a cleanup and the same services again must
    /// work, within [`WAIT`].
    fn a_service_half_created(test: &str, half: Half) {
        use std::io::BufRead;
        use std::os::unix::fs::PermissionsExt;
        if let Ok(run) = std::env::var(CHILD_HALF_RUN_ENV) {
            // Child: create the mailbox's services (as their writer: a
            // reader's port would outlive a corrupted service), say so, wait
            // to be killed.
            let run = RunId::new(&run).unwrap();
            let node = ShmNode::open(&run, &worker_node_name(&run, Mailbox(5))).unwrap();
            let _tx = node.sender(Route::ToWorker(Mailbox(5)), Mailbox(5)).unwrap();
            println!("child ready");
            wait_to_be_killed();
        }
        // Alone: the services the child creates are the only new ones.
        let _exclusive = NODES.write().unwrap();
        let run = unique_run("half");
        let (statics, statics_before) = static_configs();
        let dynamics_before = dynamic_configs();
        let mut child = std::process::Command::new(std::env::current_exe().unwrap())
            .args(["--exact", &format!("shm::tests::{test}"), "--nocapture", "--test-threads=1"])
            .env(CHILD_HALF_RUN_ENV, run.as_str())
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let mut lines = std::io::BufReader::new(child.stdout.take().unwrap()).lines();
        assert!(lines.any(|l| l.unwrap().contains("child ready")), "the child never got ready");
        let made: Vec<std::path::PathBuf> = match half {
            Half::EmptyDynamic => dynamic_configs()
                .difference(&dynamics_before)
                .map(|n| std::path::Path::new("/dev/shm").join(n))
                .collect(),
            Half::UnfinishedStatic => {
                static_configs().1.difference(&statics_before).map(|n| statics.join(n)).collect()
            }
        };
        assert_eq!(made.len(), 2, "the mailbox's data and wake-up services: {made:?}");
        match half {
            Half::EmptyDynamic => {
                for path in &made {
                    std::fs::OpenOptions::new().write(true).open(path).unwrap().set_len(0).unwrap();
                    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o200)).unwrap();
                }
                child.kill().unwrap();
                child.wait().unwrap();
            }
            Half::UnfinishedStatic => {
                // A dead node tagged with the service gets it removed with
                // it; a creator killed before its tag leaves no such node.
                // So: the child's node is cleaned up first, then the files
                // are made as such a creator leaves them.
                let contents: Vec<Vec<u8>> = made.iter().map(|p| std::fs::read(p).unwrap()).collect();
                child.kill().unwrap();
                child.wait().unwrap();
                ShmNode::open(&run, "cleaner").unwrap().cleanup_dead_nodes();
                for (path, content) in made.iter().zip(&contents) {
                    assert!(!path.exists(), "{} outlived its dead node", path.display());
                    std::fs::write(path, content).unwrap();
                    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600)).unwrap();
                }
            }
        }
        // A new node (which cleans up dead nodes), an explicit cleanup and
        // the same services again, in a thread: they must neither wait for
        // ever nor fail.
        let (tx, rx) = std::sync::mpsc::channel();
        let start = Instant::now();
        let worker_run = run.clone();
        thread::spawn(move || {
            let outcome = (|| {
                let node = ShmNode::open(&worker_run, "after-the-kill")?;
                node.cleanup_dead_nodes();
                let reader = node.receiver(Route::ToWorker(Mailbox(5)))?;
                let writer = node.sender(Route::ToWorker(Mailbox(5)), Mailbox::LEARNER)?;
                Ok::<_, ShmError>((reader, writer))
            })();
            let _ = tx.send(outcome.map(|(reader, writer)| {
                let _ = writer.send(b"again");
                reader.recv_timeout(WAIT).map(|frames| frames.len())
            }));
        });
        let outcome = rx.recv_timeout(WAIT).expect("a new node waited for the half-created service");
        assert_eq!(outcome.unwrap().unwrap(), 1, "the service works again");
        assert!(start.elapsed() < WAIT);
        for path in &made {
            // Removed, or made anew (and finished) by the new creator.
            if let Ok(meta) = std::fs::metadata(path) {
                match half {
                    Half::EmptyDynamic => assert!(meta.len() > 0, "{} is still empty", path.display()),
                    Half::UnfinishedStatic => {
                        assert_eq!(meta.permissions().mode() & 0o777, 0o400, "{}", path.display());
                    }
                }
            }
        }
    }

    #[test]
    fn a_service_half_created_by_a_killed_process_blocks_no_one() {
        a_service_half_created(
            "a_service_half_created_by_a_killed_process_blocks_no_one",
            Half::EmptyDynamic,
        );
    }

    #[test]
    fn a_service_a_killed_process_left_unfinished_can_be_opened_again() {
        a_service_half_created(
            "a_service_a_killed_process_left_unfinished_can_be_opened_again",
            Half::UnfinishedStatic,
        );
    }

    #[test]
    fn a_route_has_one_reader_and_a_stranger_cannot_take_the_inbox() {
        let _shared = NODES.read().unwrap();
        let run = unique_run("one-reader");
        let learner = ShmNode::open(&run, "learner").unwrap();
        let rx = learner.receiver(Route::ToLearner).unwrap();
        let stranger = ShmNode::open(&run, "stranger").unwrap();
        let start = Instant::now();
        let e = stranger.receiver(Route::ToLearner).unwrap_err();
        assert!(matches!(&e, ShmError::ReaderTaken { service } if service.ends_with("to-learner")), "{e}");
        assert!(start.elapsed() >= limits::OPEN_PATIENCE, "retried for the patience");
        assert!(e.to_string().contains("choose another run id"), "{e}");
        // The learner's reader still works.
        let tx = stranger.sender(Route::ToLearner, Mailbox(4)).unwrap();
        let (msg, bytes) = frame(100, 4);
        assert_eq!(tx.send(&bytes).unwrap(), 1);
        assert_eq!(decode_all(&recv_n(&rx, 1)), [msg]);
    }

    #[test]
    fn a_send_to_a_learner_that_does_not_read_gives_up_after_its_patience() {
        let _shared = NODES.read().unwrap();
        let run = unique_run("patience");
        let learner = ShmNode::open(&run, "learner").unwrap();
        let rx = learner.receiver(Route::ToLearner).unwrap();
        let worker = ShmNode::open(&run, "worker").unwrap();
        let patience = Duration::from_millis(200);
        let tx = worker.sender_with_patience(Route::ToLearner, Mailbox(6), patience).unwrap();
        // The reader connects to the new writer on its next receive.
        assert!(rx.recv_timeout(Duration::from_millis(1)).unwrap().is_empty());
        let (_, bytes) = frame(100, 6);
        for _ in 0..limits::READER_BUFFER {
            assert_eq!(tx.send(&bytes).unwrap(), 1);
        }
        let start = Instant::now();
        assert_eq!(tx.send(&bytes).unwrap(), 0, "dropped once the patience ran out");
        let waited = start.elapsed();
        assert!(waited >= patience && waited < WAIT, "waited {waited:?}");
        assert_eq!(recv_n(&rx, limits::READER_BUFFER).len(), limits::READER_BUFFER);
        assert_eq!(tx.send(&bytes).unwrap(), 1, "room again once read");
    }

    #[test]
    fn retry_retries_transient_errors_until_its_patience_runs_out() {
        let mut calls = 0;
        let got: Result<u32, &str> = retry(
            WAIT,
            |e| *e == "busy",
            || {
                calls += 1;
                if calls < 4 { Err("busy") } else { Ok(7) }
            },
        );
        assert_eq!((got, calls), (Ok(7), 4));
        let mut calls = 0;
        let got: Result<u32, &str> = retry(
            WAIT,
            |e| *e == "busy",
            || {
                calls += 1;
                Err("broken")
            },
        );
        assert_eq!((got, calls), (Err("broken"), 1), "a lasting error at once");
        let start = Instant::now();
        let got: Result<u32, &str> = retry(Duration::from_millis(100), |_| true, || Err("busy"));
        assert_eq!(got, Err("busy"));
        assert!(start.elapsed() >= Duration::from_millis(100));
    }

    #[test]
    fn the_shm_links_carry_frames_both_ways_and_tell_who_departed() {
        let _shared = NODES.read().unwrap();
        let run = unique_run("links");
        let mut learner = ShmLearnerLink::open(&run).unwrap();
        let mut worker = ShmWorkerLink::open(&run).unwrap();
        let (msg, bytes) = frame(200, 7);
        // A hello sent before the learner connected to the writer may be
        // lost: repeat it until one arrives, as workers do.
        let deadline = Instant::now() + WAIT;
        let mut got = Vec::new();
        while got.is_empty() {
            assert!(Instant::now() < deadline, "the learner never heard the worker");
            worker.sender().send(&bytes).unwrap();
            learner.recv(Duration::from_millis(50), &mut |peer, f| got.push((peer, f.to_vec()))).unwrap();
        }
        let peer = got[0].0;
        assert_eq!(decode_all(&got)[0], msg);
        // A forged learner frame never reaches the learner's driver.
        let node = ShmNode::open(&run, "forger").unwrap();
        let forged = node.sender(Route::ToLearner, Mailbox::LEARNER).unwrap();
        forged.send(&bytes).unwrap();
        assert_eq!(learner.recv(Duration::from_millis(50), &mut |_, _| panic!("a forged frame")).unwrap(), 0);
        // The learner answers; the worker gets only the learner's frames.
        assert_eq!(learner.send(peer, &bytes).unwrap(), Delivery::Delivered);
        let stranger = node.sender(Route::ToWorker(peer), Mailbox(77)).unwrap();
        stranger.send(&bytes).unwrap();
        let mut at_worker = Vec::new();
        let deadline = Instant::now() + WAIT;
        while at_worker.is_empty() {
            assert!(Instant::now() < deadline, "the worker never heard the learner");
            worker.recv(Duration::from_millis(50), &mut |f| at_worker.push(f.to_vec())).unwrap();
        }
        assert_eq!(at_worker, [bytes]);
        assert!(worker.learner_alive().unwrap());
        assert_eq!(learner.departed(&[peer]).unwrap(), Vec::<Mailbox>::new());
        drop(worker);
        assert_eq!(learner.departed(&[peer]).unwrap(), [peer], "a closed worker has departed");
        learner.release(peer);
        drop(learner);
        let mut other = ShmWorkerLink::open(&run).unwrap();
        assert!(!other.learner_alive().unwrap(), "the learner's node is gone");
    }

    #[test]
    fn run_ids_are_validated() {
        assert!(RunId::new("r-1_a").is_ok());
        for bad in ["", "a/b", "a b", &"x".repeat(MAX_RUN_ID_LEN + 1)] {
            assert!(RunId::new(bad).is_err(), "{bad:?}");
        }
        let run = RunId::new("r").unwrap();
        assert_eq!(Route::ToLearner.service_name(&run), "curio/r/to-learner");
        assert_eq!(
            Route::ToWorker(Mailbox(7)).wake_service_name(&run),
            "curio/r/to-worker/0000000000000007/wake"
        );
        assert_eq!(worker_node_name(&run, Mailbox(0xab)), "curio-worker-r-00000000000000ab");
        let longest = RunId::new(&"x".repeat(MAX_RUN_ID_LEN)).unwrap();
        assert!(NodeName::new(&worker_node_name(&longest, Mailbox(u64::MAX))).is_ok());
        assert!(NodeName::new(&learner_node_name(&longest)).is_ok());
        assert_ne!(Mailbox::random(), Mailbox::LEARNER);
        assert_ne!(Mailbox::random(), Mailbox::random());
    }
}
