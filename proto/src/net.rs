//! Links to workers on other hosts, over zenoh.
//!
//! The learner opens a zenoh **router** session listening on explicit
//! endpoints (it embeds the router: nothing else needs installing), and
//! each worker a **client** session connected to one of them. This module
//! moves codec frames between them and never looks inside, exactly like
//! [`shm`](crate) does on one host; the protocol above lives once in the
//! learner's pool driver and the worker's session.
//!
//! # Key expressions
//!
//! Every run has its own namespace `curio/<run>/…`, so runs that share a
//! router never see each other's frames:
//!
//! | key | kind | from → to |
//! |---|---|---|
//! | `curio/<run>/learner` | liveliness token | the learner, while it lives |
//! | `curio/<run>/worker/<node>` | liveliness token | a worker's session, while it lives |
//! | `curio/<run>/up/<node>` | put | a worker → the learner |
//! | `curio/<run>/down/<node>` | put | the learner → one worker |
//! | `curio/<run>/policy` | put | the learner → every worker (fan-out) |
//! | `curio/<run>/beat` | put, empty | the learner → every worker, twice a second |
//! | `curio/<run>/status` | queryable | the learner's status for `curio status` |
//!
//! `<node>` is a random number a worker draws for each session it opens,
//! written in hex: the learner's idea of who sent a frame (a [`NetPeer`]).
//!
//! # Delivery
//!
//! zenoh's `put` never reports a loss: without a session it drops silently,
//! and under congestion a `Drop` message is given up after a bounded wait.
//! So nothing here is an acknowledgement: [`Delivery::Delivered`] means
//! "handed to zenoh", and the lease pool's deadlines and re-leases are what
//! make every episode count exactly once. Every put uses
//! `CongestionControl::Drop`, on both sides: a `Block` put of a large frame
//! during a cut longer than the transport lease can leave a client session
//! broken for good (it blocks the caller for `wait_before_close`, and the
//! reconnect that follows is closed by the old connection's failure). The
//! worker's session re-sends its work request with every heartbeat, so a
//! lost one costs at most a heartbeat period; a lost lease comes back at
//! its deadline; a lost policy publication is asked for again
//! ([`PolicyRequest`](crate::wire::PolicyRequest)).
//!
//! Frames are bounded twice: zenoh's `transport/link/rx/max_message_size`
//! ([`MAX_MESSAGE_BYTES`]) refuses larger messages before they are
//! reassembled, and the learner's inbox holds at most [`INBOX_BYTES`] of
//! undelivered frames (more are dropped and counted), so a flood from a
//! hostile peer costs bounded memory.
//!
//! # Membership and liveness
//!
//! A worker is a member while its liveliness token lives: zenoh removes it
//! when the worker's process dies (within milliseconds: the kernel closes
//! the socket) or when the worker is silent for the transport lease
//! ([`NetSettings::lease_ms`], 3 s by default: a hung or partitioned
//! worker). A peer that sent frames but never declared a token is treated
//! as departed after [`TOKEN_GRACE`].
//!
//! A worker knows its learner by the learner's token and its beat. The
//! client reconnects by itself after a cut or a learner restart (retry
//! period [`RETRY_MS`]); when the learner's token comes back, the link's
//! [`WorkerLink::epoch`] increases, for the session to say hello again.
//! When neither a router is connected nor a beat has arrived for two
//! leases, the session is assumed broken and is closed and opened again,
//! with a new node number (see the pitfall above; zenoh logs none of this
//! at its info level, so the link logs it in curio's words).

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::thread;
use std::time::{Duration, Instant};

use zenoh::Wait;
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;

use crate::codec::{HEADER_LEN, MAX_PAYLOAD};
use crate::link::{Delivery, FrameSender, LearnerLink, LinkError, WorkerLink};
use crate::run_id::RunId;

/// The largest zenoh message either side accepts: the largest frame and
/// some room for zenoh's own headers.
pub const MAX_MESSAGE_BYTES: usize = HEADER_LEN + MAX_PAYLOAD + 64 * 1024;
/// The most bytes of received frames the learner's inbox holds before it
/// drops new ones.
pub const INBOX_BYTES: usize = 256 * 1024 * 1024;
/// How long a peer may send frames without a liveliness token before it
/// counts as departed.
pub const TOKEN_GRACE: Duration = Duration::from_secs(5);
/// The client's reconnection period, in milliseconds.
pub const RETRY_MS: u64 = 250;
/// How often the learner beats.
pub const BEAT_EVERY: Duration = Duration::from_millis(500);
/// The default transport lease, in milliseconds.
pub const DEFAULT_LEASE_MS: u64 = 3000;
/// The port of the endpoints in examples and the deploy files.
pub const DEFAULT_PORT: u16 = 7447;

/// The run's key expressions (module docs).
pub mod keys {
    use crate::run_id::RunId;

    /// The learner's liveliness token.
    #[must_use]
    pub fn learner(run: &RunId) -> String {
        format!("curio/{}/learner", run.as_str())
    }

    /// Every run's learner token, for finding the runs behind an endpoint.
    pub const ANY_LEARNER: &str = "curio/*/learner";

    /// Every run's status, for `curio status` without a run id.
    pub const ANY_STATUS: &str = "curio/*/status";

    /// A worker session's liveliness token.
    #[must_use]
    pub fn worker(run: &RunId, node: &str) -> String {
        format!("curio/{}/worker/{node}", run.as_str())
    }

    /// Every worker token of the run.
    #[must_use]
    pub fn workers(run: &RunId) -> String {
        format!("curio/{}/worker/*", run.as_str())
    }

    /// Frames of one worker to the learner.
    #[must_use]
    pub fn up(run: &RunId, node: &str) -> String {
        format!("curio/{}/up/{node}", run.as_str())
    }

    /// Frames of every worker to the learner.
    #[must_use]
    pub fn ups(run: &RunId) -> String {
        format!("curio/{}/up/*", run.as_str())
    }

    /// Frames of the learner to one worker.
    #[must_use]
    pub fn down(run: &RunId, node: &str) -> String {
        format!("curio/{}/down/{node}", run.as_str())
    }

    /// The learner's fan-out to every worker.
    #[must_use]
    pub fn policy(run: &RunId) -> String {
        format!("curio/{}/policy", run.as_str())
    }

    /// The learner's beat.
    #[must_use]
    pub fn beat(run: &RunId) -> String {
        format!("curio/{}/beat", run.as_str())
    }

    /// The learner's status.
    #[must_use]
    pub fn status(run: &RunId) -> String {
        format!("curio/{}/status", run.as_str())
    }

    /// The run id of a key `curio/<run>/…`.
    #[must_use]
    pub fn run_of(key: &str) -> Option<&str> {
        key.strip_prefix("curio/")?.split('/').next()
    }

    /// The last chunk of `key` if it is `prefix/<chunk>` with a chunk of
    /// 1 to 32 hex digits.
    #[must_use]
    pub fn node_of<'a>(key: &'a str, prefix: &str) -> Option<&'a str> {
        let node = key.strip_prefix(prefix)?.strip_prefix('/')?;
        (1..=32).contains(&node.len()).then_some(node).filter(|n| n.bytes().all(|b| b.is_ascii_hexdigit()))
    }
}

/// Why the network link failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum NetError {
    /// The zenoh configuration file or an endpoint is unusable.
    #[error("zenoh configuration: {0}")]
    Config(String),
    /// The session could not be opened.
    #[error(
        "cannot open the zenoh session: {0}; check the endpoint (e.g. tcp/HOST:{DEFAULT_PORT}) and that the port is free and reachable"
    )]
    Open(String),
    /// A declaration on an open session failed.
    #[error("zenoh: cannot declare {what}: {why}")]
    Declare {
        /// What.
        what: &'static str,
        /// zenoh's message.
        why: String,
    },
    /// A query failed.
    #[error("zenoh query {key}: {why}")]
    Query {
        /// The key expression.
        key: String,
        /// zenoh's message.
        why: String,
    },
}

impl From<NetError> for LinkError {
    fn from(e: NetError) -> Self {
        LinkError::transport(e)
    }
}

/// How a network link is set up.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NetSettings {
    /// The learner's listen endpoints, or the endpoints a worker connects
    /// to (tried in order), e.g. `tcp/0.0.0.0:7447`. Empty: those of the
    /// configuration file.
    pub endpoints: Vec<String>,
    /// A zenoh JSON5 configuration file (TLS, user/password, ACL, queue
    /// sizes…). Its mode is replaced (the learner is a router, a worker a
    /// client), its endpoints by [`NetSettings::endpoints`] when those are
    /// given, and multicast scouting is turned off unless the file
    /// mentions it.
    pub config_file: Option<PathBuf>,
    /// The transport lease in milliseconds (when the file does not set
    /// one): how long a silent peer lives on.
    pub lease_ms: u64,
}

impl Default for NetSettings {
    fn default() -> Self {
        Self { endpoints: Vec::new(), config_file: None, lease_ms: DEFAULT_LEASE_MS }
    }
}

impl NetSettings {
    /// Settings with `endpoints` and defaults for the rest.
    #[must_use]
    pub fn with_endpoints(endpoints: &[&str]) -> Self {
        Self { endpoints: endpoints.iter().map(|e| (*e).to_owned()).collect(), ..Self::default() }
    }
}

/// Which side of a link a session is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Side {
    Learner,
    Worker,
}

fn insert(config: &mut zenoh::Config, key: &str, value: &str) -> Result<(), NetError> {
    config.insert_json5(key, value).map_err(|e| NetError::Config(format!("{key} = {value}: {e}")))
}

/// Whether a configuration file's `text` says anything of `word`
/// outside comments (a plain scan: a key named so, anywhere).
fn mentions(text: &str, word: &str) -> bool {
    text.lines().map(|l| l.split("//").next().unwrap_or("")).any(|l| l.contains(word))
}

/// The zenoh configuration of `side` (see [`NetSettings`]).
fn config(side: Side, settings: &NetSettings) -> Result<zenoh::Config, NetError> {
    let (mut config, text) = match &settings.config_file {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .map_err(|e| NetError::Config(format!("cannot read {}: {e}", path.display())))?;
            let config = zenoh::Config::from_file(path)
                .map_err(|e| NetError::Config(format!("{}: {e}", path.display())))?;
            (config, Some(text))
        }
        None => (zenoh::Config::default(), None),
    };
    let has = |word: &str| text.as_deref().is_some_and(|t| mentions(t, word));
    insert(&mut config, "mode", if side == Side::Learner { "\"router\"" } else { "\"client\"" })?;
    if !settings.endpoints.is_empty() {
        for e in &settings.endpoints {
            e.parse::<zenoh::config::EndPoint>().map_err(|why| {
                NetError::Config(format!("bad endpoint {e:?}: {why}; write e.g. tcp/HOST:7447"))
            })?;
        }
        let list = serde_json_list(&settings.endpoints);
        let key = if side == Side::Learner { "listen/endpoints" } else { "connect/endpoints" };
        insert(&mut config, key, &list)?;
        if side == Side::Learner {
            // The learner listens only; it connects to nobody.
            insert(&mut config, "connect/endpoints", "[]")?;
        }
    }
    if !has("multicast") {
        insert(&mut config, "scouting/multicast/enabled", "false")?;
    }
    if !has("gossip") {
        insert(&mut config, "scouting/gossip/enabled", "false")?;
    }
    if !has("lease") {
        insert(&mut config, "transport/link/tx/lease", &settings.lease_ms.to_string())?;
        insert(&mut config, "transport/link/tx/keep_alive", "4")?;
    }
    if !has("max_message_size") {
        insert(&mut config, "transport/link/rx/max_message_size", &MAX_MESSAGE_BYTES.to_string())?;
    }
    if !has("queue") {
        // Room for a few large frames per link before a put must wait.
        insert(&mut config, "transport/link/tx/queue/size/data", "16")?;
    }
    if side == Side::Worker && !has("retry") {
        let retry =
            format!("{{period_init_ms: {RETRY_MS}, period_max_ms: {RETRY_MS}, period_increase_factor: 1.0}}");
        insert(&mut config, "connect/retry", &retry)?;
    }
    Ok(config)
}

/// Checks that `settings` (its configuration file above all) make a usable
/// zenoh configuration for the learner (`learner`) or a worker, without
/// opening anything.
///
/// # Errors
/// [`NetError::Config`] naming what is wrong.
pub fn check_config(settings: &NetSettings, learner: bool) -> Result<(), NetError> {
    config(if learner { Side::Learner } else { Side::Worker }, settings).map(drop)
}

/// `["a","b"]` with JSON string escapes.
fn serde_json_list(items: &[String]) -> String {
    let quoted: Vec<String> = items
        .iter()
        .map(|s| {
            let mut q = String::from("\"");
            for c in s.chars() {
                match c {
                    '"' => q.push_str("\\\""),
                    '\\' => q.push_str("\\\\"),
                    c => q.push(c),
                }
            }
            q.push('"');
            q
        })
        .collect();
    format!("[{}]", quoted.join(","))
}

fn open(side: Side, settings: &NetSettings) -> Result<zenoh::Session, NetError> {
    let config = config(side, settings)?;
    zenoh::open(config).wait().map_err(|e| NetError::Open(e.to_string()))
}

fn declare(what: &'static str) -> impl FnOnce(zenoh::Error) -> NetError {
    move |e| NetError::Declare { what, why: e.to_string() }
}

/// A worker as the learner's link knows it: a number for the node a worker
/// session announced in its keys.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct NetPeer(pub u64);

impl std::fmt::Display for NetPeer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.0)
    }
}

/// What zenoh's callbacks hand the learner's thread.
enum Event {
    Frame { node: String, frame: Vec<u8> },
    Token { node: String, alive: bool },
}

/// What the learner's link knows of a node.
#[derive(Debug)]
struct Node {
    peer: NetPeer,
    first_seen: Instant,
}

/// The most nodes the learner keeps track of (tokens and peers); more are
/// ignored until some leave.
const MAX_NODES: usize = 65_536;

/// The learner's end of the network link (module docs).
pub struct NetLearnerLink {
    run: RunId,
    session: zenoh::Session,
    events: mpsc::Receiver<Event>,
    queued: Arc<AtomicUsize>,
    dropped: Arc<AtomicU64>,
    /// Bytes of frames received and handed over, and sent (puts and
    /// publications).
    bytes_in: u64,
    bytes_out: u64,
    nodes: HashMap<String, Node>,
    names: BTreeMap<NetPeer, String>,
    /// Nodes whose token lives, and nodes whose token was seen to end.
    tokens: HashMap<String, bool>,
    next_peer: u64,
    status: Arc<Mutex<Vec<u8>>>,
    beat_stop: Arc<AtomicBool>,
    beat: Option<thread::JoinHandle<()>>,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    _queryable: zenoh::query::Queryable<()>,
    _token: zenoh::liveliness::LivelinessToken,
}

impl std::fmt::Debug for NetLearnerLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NetLearnerLink")
            .field("run", &self.run)
            .field("nodes", &self.nodes.len())
            .finish_non_exhaustive()
    }
}

impl NetLearnerLink {
    /// Opens the learner's router session for `run` and declares its keys.
    ///
    /// # Errors
    /// [`NetError`] for an unusable configuration, an endpoint that cannot
    /// be listened on, or a failed declaration.
    pub fn open(run: &RunId, settings: &NetSettings) -> Result<Self, NetError> {
        let session = open(Side::Learner, settings)?;
        let (tx, events) = mpsc::channel();
        let queued = Arc::new(AtomicUsize::new(0));
        let dropped = Arc::new(AtomicU64::new(0));
        let up_prefix = format!("curio/{}/up", run.as_str());
        let frames = {
            let (tx, queued, dropped) = (tx.clone(), Arc::clone(&queued), Arc::clone(&dropped));
            session
                .declare_subscriber(keys::ups(run))
                .callback(move |sample| {
                    let Some(node) = keys::node_of(sample.key_expr().as_str(), &up_prefix) else { return };
                    let frame = sample.payload().to_bytes().into_owned();
                    let len = frame.len();
                    if queued.fetch_add(len, Ordering::AcqRel) + len > INBOX_BYTES {
                        queued.fetch_sub(len, Ordering::AcqRel);
                        dropped.fetch_add(1, Ordering::Relaxed);
                        return;
                    }
                    if tx.send(Event::Frame { node: node.to_owned(), frame }).is_err() {
                        queued.fetch_sub(len, Ordering::AcqRel);
                    }
                })
                .wait()
                .map_err(declare("the inbox subscriber"))?
        };
        let worker_prefix = format!("curio/{}/worker", run.as_str());
        let tokens = session
            .liveliness()
            .declare_subscriber(keys::workers(run))
            .history(true)
            .callback(move |sample| {
                let Some(node) = keys::node_of(sample.key_expr().as_str(), &worker_prefix) else { return };
                let alive = sample.kind() == SampleKind::Put;
                let _ = tx.send(Event::Token { node: node.to_owned(), alive });
            })
            .wait()
            .map_err(declare("the worker liveliness subscriber"))?;
        let status = Arc::new(Mutex::new(b"{}".to_vec()));
        let queryable = {
            let status = Arc::clone(&status);
            session
                .declare_queryable(keys::status(run))
                .callback(move |query| {
                    let body = status.lock().unwrap_or_else(std::sync::PoisonError::into_inner).clone();
                    let _ = query.reply(query.key_expr().clone(), body).wait();
                })
                .wait()
                .map_err(declare("the status queryable"))?
        };
        let token = session
            .liveliness()
            .declare_token(keys::learner(run))
            .wait()
            .map_err(declare("the learner token"))?;
        let beat_stop = Arc::new(AtomicBool::new(false));
        let beat = {
            let (session, stop, key) = (session.clone(), Arc::clone(&beat_stop), keys::beat(run));
            thread::Builder::new()
                .name("curio-beat".into())
                .spawn(move || {
                    while !stop.load(Ordering::Relaxed) {
                        let _ = session
                            .put(&key, Vec::<u8>::new())
                            .congestion_control(CongestionControl::Drop)
                            .wait();
                        thread::park_timeout(BEAT_EVERY);
                    }
                })
                .map_err(|e| NetError::Open(format!("cannot start the beat thread: {e}")))?
        };
        Ok(Self {
            run: run.clone(),
            session,
            events,
            queued,
            dropped,
            bytes_in: 0,
            bytes_out: 0,
            nodes: HashMap::new(),
            names: BTreeMap::new(),
            tokens: HashMap::new(),
            next_peer: 1,
            status,
            beat_stop,
            beat: Some(beat),
            _subscribers: vec![frames, tokens],
            _queryable: queryable,
            _token: token,
        })
    }

    /// The run.
    #[must_use]
    pub fn run(&self) -> &RunId {
        &self.run
    }

    /// Frames dropped because the inbox was full.
    #[must_use]
    pub fn dropped_frames(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// Bytes of frames received from workers so far.
    #[must_use]
    pub fn bytes_received(&self) -> u64 {
        self.bytes_in
    }

    /// Bytes of frames sent so far (to single workers and published);
    /// a publication counts once, however many workers zenoh fans it out to.
    #[must_use]
    pub fn bytes_sent(&self) -> u64 {
        self.bytes_out
    }

    /// The node of `peer`, as its keys spell it.
    #[must_use]
    pub fn node(&self, peer: NetPeer) -> Option<&str> {
        self.names.get(&peer).map(String::as_str)
    }

    fn peer_of(&mut self, node: &str) -> Option<NetPeer> {
        if let Some(n) = self.nodes.get(node) {
            return Some(n.peer);
        }
        if self.nodes.len() >= MAX_NODES {
            return None;
        }
        let peer = NetPeer(self.next_peer);
        self.next_peer += 1;
        self.nodes.insert(node.to_owned(), Node { peer, first_seen: Instant::now() });
        self.names.insert(peer, node.to_owned());
        Some(peer)
    }

    fn apply(&mut self, event: Event, on_frame: &mut dyn FnMut(NetPeer, &[u8])) -> usize {
        match event {
            Event::Frame { node, frame } => {
                self.queued.fetch_sub(frame.len(), Ordering::AcqRel);
                match self.peer_of(&node) {
                    Some(peer) => {
                        self.bytes_in += frame.len() as u64;
                        on_frame(peer, &frame);
                        1
                    }
                    None => 0,
                }
            }
            Event::Token { node, alive } => {
                let known = self.tokens.contains_key(&node);
                if (alive || known || self.nodes.contains_key(&node))
                    && (known || self.tokens.len() < MAX_NODES)
                {
                    self.tokens.insert(node, alive);
                }
                0
            }
        }
    }
}

impl LearnerLink for NetLearnerLink {
    type Peer = NetPeer;
    const PEER_KIND: &'static str = "zenoh node";

    fn recv(
        &mut self,
        timeout: Duration,
        on_frame: &mut dyn FnMut(NetPeer, &[u8]),
    ) -> Result<usize, LinkError> {
        let mut n = 0;
        match self.events.recv_timeout(timeout) {
            Ok(event) => n += self.apply(event, on_frame),
            Err(mpsc::RecvTimeoutError::Timeout) => return Ok(0),
            Err(mpsc::RecvTimeoutError::Disconnected) => {
                return Err(NetError::Declare {
                    what: "the inbox",
                    why: "zenoh closed the subscribers".into(),
                }
                .into());
            }
        }
        // Whatever else is there, without waiting (bounded, so a flood does
        // not keep the loop from its deadlines).
        for _ in 0..4096 {
            match self.events.try_recv() {
                Ok(event) => n += self.apply(event, on_frame),
                Err(_) => break,
            }
        }
        Ok(n)
    }

    fn send(&mut self, peer: NetPeer, frame: &[u8]) -> Result<Delivery, LinkError> {
        let Some(node) = self.names.get(&peer) else { return Ok(Delivery::Dropped) };
        if self.tokens.get(node) == Some(&false) {
            return Ok(Delivery::Dropped);
        }
        let key = keys::down(&self.run, node);
        self.bytes_out += frame.len() as u64;
        match self.session.put(key, frame.to_vec()).congestion_control(CongestionControl::Drop).wait() {
            Ok(()) => Ok(Delivery::Delivered),
            Err(_) => Ok(Delivery::Dropped),
        }
    }

    fn departed(&mut self, peers: &[NetPeer]) -> Result<Vec<NetPeer>, LinkError> {
        Ok(peers
            .iter()
            .copied()
            .filter(|peer| {
                let Some(node) = self.names.get(peer) else { return true };
                match self.tokens.get(node) {
                    Some(alive) => !alive,
                    None => self.nodes.get(node).is_none_or(|n| n.first_seen.elapsed() >= TOKEN_GRACE),
                }
            })
            .collect())
    }

    fn release(&mut self, peer: NetPeer) {
        if let Some(node) = self.names.remove(&peer) {
            self.nodes.remove(&node);
            if self.tokens.get(&node) == Some(&false) {
                self.tokens.remove(&node);
            }
        }
    }

    fn fans_out(&self) -> bool {
        true
    }

    fn publish(&mut self, frame: &[u8]) -> Result<Delivery, LinkError> {
        let key = keys::policy(&self.run);
        self.bytes_out += frame.len() as u64;
        match self.session.put(key, frame.to_vec()).congestion_control(CongestionControl::Drop).wait() {
            Ok(()) => Ok(Delivery::Delivered),
            Err(_) => Ok(Delivery::Dropped),
        }
    }

    fn publish_status(&mut self, status: &[u8]) {
        let mut s = self.status.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        s.clear();
        s.extend_from_slice(status);
    }
}

impl Drop for NetLearnerLink {
    fn drop(&mut self) {
        self.beat_stop.store(true, Ordering::Relaxed);
        if let Some(beat) = self.beat.take() {
            beat.thread().unpark();
            let _ = beat.join();
        }
        // Undeclare at once, so workers see the learner go now.
        let _ = self.session.close().wait();
    }
}

/// A random node number in hex, from the standard library's random hash
/// keys, the process id and the clock.
fn random_node() -> String {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u32(std::process::id());
    if let Ok(t) = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH) {
        h.write_u128(t.as_nanos());
    }
    format!("{:016x}", h.finish())
}

/// The part of a worker's link that its episode threads share.
struct Shared {
    /// The current session and its node; replaced when the session is
    /// opened anew.
    current: Mutex<(zenoh::Session, String)>,
    run: RunId,
}

/// Sends frames to the learner from any thread (see [`WorkerLink::Sender`]).
#[derive(Clone)]
pub struct NetFrameSender(Arc<Shared>);

impl std::fmt::Debug for NetFrameSender {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NetFrameSender").field("run", &self.0.run).finish_non_exhaustive()
    }
}

impl FrameSender for NetFrameSender {
    fn send(&self, frame: &[u8]) -> Result<Delivery, LinkError> {
        let (session, node) = {
            let current = self.0.current.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            (current.0.clone(), current.1.clone())
        };
        let key = keys::up(&self.0.run, &node);
        match session.put(key, frame.to_vec()).congestion_control(CongestionControl::Drop).wait() {
            Ok(()) => Ok(Delivery::Delivered),
            Err(_) => Ok(Delivery::Dropped),
        }
    }
}

/// What zenoh's callbacks hand a worker's thread.
#[derive(Default)]
struct WorkerState {
    /// Whether the learner's token lives.
    learner: AtomicBool,
    /// Times the learner's token appeared.
    appearances: AtomicU64,
    /// Milliseconds since the link opened at the last beat, 0 for none.
    last_beat_ms: AtomicU64,
}

/// One open session of a worker and what it declared.
struct WorkerSession {
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    _token: zenoh::liveliness::LivelinessToken,
    opened: Instant,
}

/// A worker's end of the network link (module docs).
pub struct NetWorkerLink {
    shared: Arc<Shared>,
    settings: NetSettings,
    frames: mpsc::Receiver<Vec<u8>>,
    frames_tx: mpsc::SyncSender<Vec<u8>>,
    state: Arc<WorkerState>,
    declared: Option<WorkerSession>,
    started: Instant,
    /// Reopened sessions plus appearances of the learner.
    reopened: u64,
    next_reopen_after: Duration,
}

impl std::fmt::Debug for NetWorkerLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NetWorkerLink")
            .field("run", &self.shared.run)
            .field("endpoints", &self.settings.endpoints)
            .finish_non_exhaustive()
    }
}

/// Frames from the learner a worker holds before it drops new ones.
const WORKER_INBOX: usize = 1024;

impl NetWorkerLink {
    /// Opens a client session towards the learner of `run` and declares
    /// the worker's keys. Once open, zenoh reconnects by itself after cuts
    /// and learner restarts.
    ///
    /// # Errors
    /// [`NetError`] for an unusable configuration, a failed declaration, or
    /// [`NetError::Open`] when no learner answers at the endpoints now (a
    /// worker that starts before its learner tries again:
    /// [`NetWorkerLink::open_patiently`]).
    pub fn open(run: &RunId, settings: &NetSettings) -> Result<Self, NetError> {
        let session = open(Side::Worker, settings)?;
        let (frames_tx, frames) = mpsc::sync_channel(WORKER_INBOX);
        let shared = Arc::new(Shared { current: Mutex::new((session, random_node())), run: run.clone() });
        let mut link = Self {
            shared,
            settings: settings.clone(),
            frames,
            frames_tx,
            state: Arc::new(WorkerState::default()),
            declared: None,
            started: Instant::now(),
            reopened: 0,
            next_reopen_after: Duration::ZERO,
        };
        link.declare()?;
        Ok(link)
    }

    /// [`NetWorkerLink::open`], tried again with a growing pause (0.25 s to
    /// 5 s, each attempt logged) while no learner answers, until it opens,
    /// `give_up` passes, or `stop` is set (then `Ok(None)`).
    ///
    /// # Errors
    /// As [`NetWorkerLink::open`], except that an unanswered endpoint is
    /// only an error once `give_up` has passed.
    pub fn open_patiently(
        run: &RunId,
        settings: &NetSettings,
        give_up: Option<Duration>,
        stop: &AtomicBool,
    ) -> Result<Option<Self>, NetError> {
        let started = Instant::now();
        let mut pause = Duration::from_millis(250);
        let mut attempts = 0u32;
        loop {
            match Self::open(run, settings) {
                Ok(link) => {
                    if attempts > 0 {
                        log_line(&format!("reached the learner at {}", settings.endpoints.join(", ")));
                    }
                    return Ok(Some(link));
                }
                Err(NetError::Open(why)) => {
                    if give_up.is_some_and(|t| started.elapsed() >= t) {
                        return Err(NetError::Open(why));
                    }
                    attempts += 1;
                    if attempts == 1 || attempts.is_power_of_two() {
                        log_line(&format!(
                            "no learner answers at {} yet (attempt {attempts}); trying again",
                            settings.endpoints.join(", ")
                        ));
                    }
                }
                Err(e) => return Err(e),
            }
            if !pause_unless_stopped(pause, stop) {
                return Ok(None);
            }
            pause = (pause * 2).min(Duration::from_secs(5));
        }
    }

    /// Declares the worker's keys on the current session.
    fn declare(&mut self) -> Result<(), NetError> {
        let (session, node) = {
            let c = self.shared.current.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            (c.0.clone(), c.1.clone())
        };
        let run = &self.shared.run;
        let mut subscribers = Vec::new();
        for key in [keys::down(run, &node), keys::policy(run)] {
            let tx = self.frames_tx.clone();
            subscribers.push(
                session
                    .declare_subscriber(key)
                    .callback(move |sample| {
                        // A full inbox drops: the session is stuck, and the
                        // learner re-leases at the deadline.
                        let _ = tx.try_send(sample.payload().to_bytes().into_owned());
                    })
                    .wait()
                    .map_err(declare("the worker's inbox"))?,
            );
        }
        let started = self.started;
        let state = Arc::clone(&self.state);
        subscribers.push(
            session
                .declare_subscriber(keys::beat(run))
                .callback(move |_| {
                    let ms = started.elapsed().as_millis() as u64;
                    state.last_beat_ms.store(ms.max(1), Ordering::Relaxed);
                })
                .wait()
                .map_err(declare("the beat subscriber"))?,
        );
        let state = Arc::clone(&self.state);
        state.learner.store(false, Ordering::Relaxed);
        subscribers.push(
            session
                .liveliness()
                .declare_subscriber(keys::learner(run))
                .history(true)
                .callback(move |sample| {
                    let alive = sample.kind() == SampleKind::Put;
                    if alive && !state.learner.swap(true, Ordering::AcqRel) {
                        state.appearances.fetch_add(1, Ordering::AcqRel);
                    } else if !alive {
                        state.learner.store(false, Ordering::Release);
                    }
                })
                .wait()
                .map_err(declare("the learner liveliness subscriber"))?,
        );
        let token = session
            .liveliness()
            .declare_token(keys::worker(run, &node))
            .wait()
            .map_err(declare("the worker token"))?;
        self.declared =
            Some(WorkerSession { _subscribers: subscribers, _token: token, opened: Instant::now() });
        Ok(())
    }

    /// Whether the session looks broken: no router and no beat for two
    /// leases (module docs).
    fn broken(&self) -> bool {
        let Some(declared) = &self.declared else { return true };
        let two_leases = Duration::from_millis(self.settings.lease_ms.saturating_mul(2));
        let quiet_for = |since: Duration| since >= two_leases.max(self.next_reopen_after);
        let session_age = declared.opened.elapsed();
        let beat = self.state.last_beat_ms.load(Ordering::Relaxed);
        let since_beat = if beat == 0 {
            session_age
        } else {
            self.started.elapsed().saturating_sub(Duration::from_millis(beat)).min(session_age)
        };
        if !quiet_for(since_beat) {
            return false;
        }
        let session = self.shared.current.lock().unwrap_or_else(std::sync::PoisonError::into_inner).0.clone();
        session.info().routers_zid().wait().next().is_none()
    }

    /// Closes the session and opens a new one with a new node number.
    fn reopen(&mut self) -> Result<(), NetError> {
        // Back off: a learner that is simply down is not reopened for.
        self.next_reopen_after = (self.next_reopen_after * 2)
            .clamp(Duration::from_millis(self.settings.lease_ms.saturating_mul(2)), Duration::from_secs(60));
        let session = match open(Side::Worker, &self.settings) {
            Ok(s) => s,
            Err(e) => {
                // Keep the old session (zenoh may yet reconnect it) and try
                // again after the back-off.
                log_line(&format!("{e}; trying again in {} s", self.next_reopen_after.as_secs()));
                if let Some(d) = &mut self.declared {
                    d.opened = Instant::now();
                }
                return Ok(());
            }
        };
        self.declared = None;
        let old = {
            let mut c = self.shared.current.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            std::mem::replace(&mut *c, (session, random_node())).0
        };
        let _ = old.close().wait();
        self.reopened += 1;
        self.declare()
    }

    /// The node number of the current session.
    #[must_use]
    pub fn node(&self) -> String {
        self.shared.current.lock().unwrap_or_else(std::sync::PoisonError::into_inner).1.clone()
    }
}

impl Drop for NetWorkerLink {
    fn drop(&mut self) {
        // Undeclare at once, so the learner sees the worker go now.
        self.declared = None;
        let session = self.shared.current.lock().unwrap_or_else(std::sync::PoisonError::into_inner).0.clone();
        let _ = session.close().wait();
    }
}

impl WorkerLink for NetWorkerLink {
    type Sender = NetFrameSender;

    fn recv(&mut self, timeout: Duration, on_frame: &mut dyn FnMut(&[u8])) -> Result<usize, LinkError> {
        let mut n = 0;
        match self.frames.recv_timeout(timeout) {
            Ok(frame) => {
                on_frame(&frame);
                n += 1;
            }
            Err(_) => return Ok(0),
        }
        while let Ok(frame) = self.frames.try_recv() {
            on_frame(&frame);
            n += 1;
        }
        Ok(n)
    }

    fn sender(&self) -> NetFrameSender {
        NetFrameSender(Arc::clone(&self.shared))
    }

    fn learner_alive(&mut self) -> Result<bool, LinkError> {
        if self.broken() {
            log_line(&format!(
                "no learner beat and no router for {} ms; opening the session to {} anew",
                self.settings.lease_ms * 2,
                self.settings.endpoints.join(", ")
            ));
            self.reopen()?;
            return Ok(false);
        }
        let beat = self.state.last_beat_ms.load(Ordering::Relaxed);
        if beat != 0
            && self.started.elapsed().saturating_sub(Duration::from_millis(beat)) < Duration::from_secs(1)
        {
            self.next_reopen_after = Duration::ZERO;
        }
        Ok(self.state.learner.load(Ordering::Acquire))
    }

    fn epoch(&self) -> u64 {
        self.reopened + self.state.appearances.load(Ordering::Acquire)
    }
}

/// Sleeps `pause` unless `stop` is set meanwhile (looked at every 50 ms);
/// says whether it slept the whole pause.
pub fn pause_unless_stopped(pause: Duration, stop: &AtomicBool) -> bool {
    let until = Instant::now() + pause;
    while Instant::now() < until {
        if stop.load(Ordering::Relaxed) {
            return false;
        }
        thread::sleep(Duration::from_millis(50).min(until.saturating_duration_since(Instant::now())));
    }
    !stop.load(Ordering::Relaxed)
}

/// A line on stderr (proto has no logging framework).
fn log_line(line: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr().lock(), "curio-worker: {line}");
}

/// Runs behind `settings.endpoints`: the run ids whose learner token a
/// short-lived client session sees within `timeout`.
///
/// # Errors
/// [`NetError`] if no session can be opened or the query fails.
pub fn list_runs(settings: &NetSettings, timeout: Duration) -> Result<Vec<String>, NetError> {
    let session = open_probe(settings, timeout)?;
    let replies = session
        .liveliness()
        .get(keys::ANY_LEARNER)
        .timeout(timeout)
        .wait()
        .map_err(|e| NetError::Query { key: keys::ANY_LEARNER.into(), why: e.to_string() })?;
    let mut runs = Vec::new();
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result()
            && let Some(run) = keys::run_of(sample.key_expr().as_str())
            && !runs.iter().any(|r| r == run)
        {
            runs.push(run.to_owned());
        }
    }
    runs.sort();
    let _ = session.close().wait();
    Ok(runs)
}

/// The status documents (`curio/<run>/status`) of `run`, or of every run
/// when `None`, as `(run id, bytes)`.
///
/// # Errors
/// [`NetError`] if no session can be opened or the query fails.
pub fn query_status(
    settings: &NetSettings,
    run: Option<&RunId>,
    timeout: Duration,
) -> Result<Vec<(String, Vec<u8>)>, NetError> {
    let session = open_probe(settings, timeout)?;
    let key = run.map_or_else(|| keys::ANY_STATUS.to_owned(), keys::status);
    let replies = session
        .get(&key)
        .timeout(timeout)
        .wait()
        .map_err(|e| NetError::Query { key: key.clone(), why: e.to_string() })?;
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result()
            && let Some(run) = keys::run_of(sample.key_expr().as_str())
        {
            out.push((run.to_owned(), sample.payload().to_bytes().into_owned()));
        }
    }
    out.sort();
    let _ = session.close().wait();
    Ok(out)
}

/// A client session that must reach a router within `timeout`.
fn open_probe(settings: &NetSettings, timeout: Duration) -> Result<zenoh::Session, NetError> {
    let mut config = config(Side::Worker, settings)?;
    insert(&mut config, "connect/exit_on_failure", "true")?;
    insert(&mut config, "connect/timeout_ms", &timeout.as_millis().max(1).to_string())?;
    zenoh::open(config).wait().map_err(|e| NetError::Open(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_namespaced_by_run_and_nodes_are_hex() {
        let run = RunId::new("r1").unwrap();
        assert_eq!(keys::up(&run, "00ff"), "curio/r1/up/00ff");
        assert_eq!(keys::run_of("curio/r1/learner"), Some("r1"));
        assert_eq!(keys::node_of("curio/r1/up/00ff", "curio/r1/up"), Some("00ff"));
        assert_eq!(keys::node_of("curio/r1/up/zz", "curio/r1/up"), None);
        assert_eq!(keys::node_of("curio/r1/up/", "curio/r1/up"), None);
        assert_eq!(keys::node_of("curio/r2/up/00", "curio/r1/up"), None);
        assert_eq!(random_node().len(), 16);
    }

    #[test]
    fn a_configuration_turns_scouting_off_and_bounds_messages() {
        let c = config(Side::Learner, &NetSettings::with_endpoints(&["tcp/127.0.0.1:0"])).unwrap();
        assert_eq!(c.get_json("mode").unwrap(), "\"router\"");
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        assert_eq!(c.get_json("transport/link/tx/lease").unwrap(), "3000");
        assert_eq!(c.get_json("transport/link/rx/max_message_size").unwrap(), MAX_MESSAGE_BYTES.to_string());
        let e = config(Side::Worker, &NetSettings::with_endpoints(&["nonsense"])).unwrap_err();
        assert!(e.to_string().contains("tcp/HOST:7447"), "{e}");
    }
}
