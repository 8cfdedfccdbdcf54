//! The protocol of remote workers, once, over any [`LearnerLink`].
//!
//! [`PoolDispatch`] is the learner's end of every transport whose workers
//! are separate processes: it owns the [`LeasePool`] and a link, and each
//! [`Dispatch::run`] is one round of the pool: the loop below feeds the pool
//! what workers send and sends workers what the pool grants, until every
//! episode of the round has its result. A transport implements the link
//! (how frames move, who sent them, who departed) and never this logic.
//!
//! # Decisions
//!
//! **Who a frame is from.** Every frame carries its sender's peer id (the
//! link's, not the message's, idea of the sender). A worker is known by the
//! peer its hello came from, and the pool judges every later message by
//! that. Malformed, oversized and unexpected frames are dropped and
//! counted, never acted on. A hello from a welcomed worker's peer (its
//! welcome crossed the hello, or its link reconnected) gets the same
//! welcome again; one from the peer of a worker that left or was taken for
//! dead joins it anew with a new id; a quarantined worker's is ignored.
//!
//! **How much a worker gets.** A work request states the worker's free
//! capacity; the learner remembers it and grants from it whenever episodes
//! are queued (at the start of a round, after a re-queue), so a worker that
//! asked while the queue was empty is served without asking again. Each
//! grant is also capped at the worker's fair share of the queue (queued
//! episodes over active workers, rounded up), so that the first worker to
//! ask does not take a whole round while the others idle.
//!
//! **Dead workers.** Every [`LIVENESS_EVERY`] the driver asks the link
//! which peers departed; a welcomed worker that did is dead, and its leases
//! go back to the queue at once. A worker that lives but stalls is caught by
//! its lease deadline, which adapts to how long leases take, and is then a
//! suspect that gets no work until it sends something again (see
//! `LeasePool`'s "Stalled workers"); the log names it.
//!
//! **One learner instance per welcome.** The learner's random token
//! (`Welcome::learner_token`), echoed in every later message of a worker,
//! makes a worker's messages count only for the learner instance that
//! welcomed it: others are dropped and counted.
//!
//! **Never blocked by a worker.** The link drops a frame a worker cannot
//! take now: the learner never waits for a worker, and a lost lease comes
//! back at its deadline.
//!
//! **Policies published once.** Over a link that reaches every worker with
//! one frame ([`LearnerLink::fans_out`]), the driver has the pool publish
//! policies (`LeaseSettings::publish_policies`): at the start of a round it
//! publishes each of the round's policy updates once, leases only name
//! them, and a worker that missed one asks with a policy request, which the
//! driver answers with the update (to that worker alone); a request for an
//! update the round does not have is ignored, and the lease expires. Over
//! any other link leases carry their policies, as they always did.
//!
//! **Waiting for workers.** With `LeaseSettings::min_workers` K above 0,
//! the driver waits before its first round until K workers are active,
//! saying so every [`WAITING_EVERY`], and logs `N worker(s) joined;
//! starting` when it starts (it still fails when every worker process it
//! started has exited). K = 0, the default, starts at once: a round waits
//! for workers anyway.
//!
//! **Status.** About once a second ([`STATUS_EVERY`]) the driver hands the
//! link a [`PoolStatus`] as JSON ([`LearnerLink::publish_status`]), for
//! `curio status`.
//!
//! **Worker processes of this run.** Workers the learner started itself
//! ([`LocalWorkers`]) are reaped at every liveness check; when every one of
//! them has exited and no worker is active, the round fails with how each
//! ended rather than waiting for ever. At the end of the run they get
//! [`EXIT_GRACE`] to exit and are then killed.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::process::Child;
use std::time::{Duration, Instant};

use curio_proto::codec::{self, DatagramError};
use curio_proto::wire::version::PROTOCOL_VERSION;
use curio_proto::{
    Delivery, EpisodeBatch, EpisodeResult, Hello, LearnerLink, LinkError, Message, PolicyRequest, Results,
    Shutdown, ShutdownReason, WorkRequest, WorkerId,
};

use super::dispatch::{Dispatch, DispatchError, ordered};
use super::journal::{self, RoundKind};
use super::lease::{LeasePool, LeaseSettings, PauseChange, TaskShape};

pub mod status;

pub use status::{PoolStatus, TrialStatus, WorkerState, WorkerStatus};

/// How often the learner checks which workers live.
pub const LIVENESS_EVERY: Duration = Duration::from_millis(100);
/// Longest wait for a frame before the learner looks at deadlines and
/// liveness again.
const TICK: Duration = Duration::from_millis(50);
/// How long a worker process may take to exit after the run's end before it
/// is killed.
pub const EXIT_GRACE: Duration = Duration::from_secs(5);
/// How long a refused worker's outbox stays open for the refusal to arrive.
const REFUSAL_LINGER: Duration = Duration::from_secs(5);
/// How often a round without workers, or a first round waiting for
/// enough of them, says so.
pub const WAITING_EVERY: Duration = Duration::from_secs(10);
/// How often the driver hands the link its status.
pub const STATUS_EVERY: Duration = Duration::from_secs(1);
/// The window of the status's episode rate.
const RATE_WINDOW: Duration = Duration::from_secs(10);

/// Worker processes the learner started for this run, with their names.
#[derive(Debug, Default)]
pub struct LocalWorkers {
    /// Not yet reaped.
    children: Vec<(Child, String)>,
    /// How each reaped worker process ended, for the error when none is
    /// left.
    exits: Vec<String>,
    /// Workers were started and none may be left.
    started: bool,
}

impl LocalWorkers {
    /// Takes `child`, named `name` in the log, into the run.
    pub fn push(&mut self, child: Child, name: String) {
        self.started = true;
        self.children.push((child, name));
    }

    /// Reaps the worker processes that exited, logging those that failed.
    fn reap(&mut self) {
        let exits = &mut self.exits;
        self.children.retain_mut(|(child, name)| match child.try_wait() {
            Ok(Some(status)) => {
                if !status.success() {
                    tracing::warn!("worker process {} ({name}) exited: {status}", child.id());
                }
                exits.push(format!("{name} (pid {}) {}", child.id(), exit_meaning(status)));
                false
            }
            _ => true,
        });
    }

    /// Workers were started and every one has exited.
    fn all_exited(&self) -> bool {
        self.started && self.children.is_empty()
    }

    /// Reaps, then says whether every worker process has exited.
    #[cfg(all(test, feature = "shm"))]
    pub(crate) fn reap_and_all_exited(&mut self) -> bool {
        self.reap();
        self.all_exited()
    }
}

/// What a worker process's exit status says (the codes of
/// `curio_worker::serve::Exit::code`).
fn exit_meaning(status: std::process::ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    let meaning = match (status.code(), status.signal()) {
        (Some(0), _) => {
            "ended normally, so something on this host told it that the run is over or its learner \
             is stopping (another learner with the same run id, or a forged message)"
        }
        (Some(1), _) => "lost its learner, never reached one, or failed (its message is above)",
        (Some(2), _) => "was started with bad arguments (its message is above)",
        (Some(3), _) => "was refused (its message is above)",
        (Some(4), _) => "was quarantined (its message is above)",
        (Some(_), _) => "failed (its message is above)",
        (None, Some(_)) => "was killed by a signal",
        (None, None) => "ended for an unknown reason",
    };
    format!("exited ({status}): it {meaning}")
}

/// A random token other than 0, from the standard library's per-process
/// random hash keys, the process id and the clock: any number this learner
/// instance is unlikely to share with another.
fn random_token() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u32(std::process::id());
    if let Ok(t) = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH) {
        h.write_u128(t.as_nanos());
    }
    h.finish().max(1)
}

/// A welcomed worker, as the driver knows it.
struct Joined<P> {
    peer: P,
    /// Free capacity the worker last announced, minus what was granted since.
    free: u32,
    welcome: Message,
    /// The host it announced.
    host: String,
    /// The capacity it was accepted with.
    capacity: u32,
    /// When anything last arrived from it.
    last_seen: Instant,
    /// Its results the pool rejected.
    rejected: u64,
}

/// The protocol driver over a link (module docs).
pub struct PoolDispatch<L: LearnerLink> {
    link: L,
    shape: TaskShape,
    pool: LeasePool,
    joined: BTreeMap<WorkerId, Joined<L::Peer>>,
    by_peer: HashMap<L::Peer, WorkerId>,
    /// Peers refused (or quarantined, or told to stop) and since when: their
    /// outbox stays open a little, for the answer to arrive.
    refused: HashMap<L::Peer, Instant>,
    local: LocalWorkers,
    /// What the log says when a round has no workers.
    waiting_hint: String,
    clock: Instant,
    last_liveness: Instant,
    /// Frames dropped because they were not valid messages.
    bad_frames: u64,
    /// Messages dropped because they carried another learner's token.
    foreign_frames: u64,
    /// Where to grant first next time, so no worker is always first.
    rotate: usize,
    /// Every welcomed worker's name and how many of its results were
    /// accepted; kept when the worker is gone, for the closing log.
    ran: BTreeMap<WorkerId, (String, u64)>,
    finished: bool,
    /// Whether a round has started (the wait for `min_workers` is over).
    started: bool,
    /// When results were accepted, and how many, over the last
    /// [`RATE_WINDOW`].
    accepted: VecDeque<(Instant, u64)>,
    last_status: Option<Instant>,
    /// Where hardware workers' results are journaled, if anywhere.
    journal: Option<journal::Writer>,
    /// The kind of the current round, for the journal.
    round_kind: RoundKind,
    /// The episodes of the round journaled so far, `(trial, episode)`.
    journaled: std::collections::BTreeSet<(u32, u64)>,
    /// Why the journal could not be written: the round fails with it.
    journal_error: Option<String>,
}

impl<L: LearnerLink> std::fmt::Debug for PoolDispatch<L> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PoolDispatch")
            .field("run", &self.pool.settings().run_id)
            .field("workers", &self.joined.len())
            .field("children", &self.local.children.len())
            .field("bad_frames", &self.bad_frames)
            .finish_non_exhaustive()
    }
}

fn link_error(e: LinkError) -> DispatchError {
    DispatchError::Transport(e.to_string())
}

impl<L: LearnerLink> PoolDispatch<L> {
    /// A driver over `link` for workers of `shape`, with a fresh learner
    /// token; `waiting_hint` is what the log says while a round has no
    /// workers (how to start one). Over a link that fans out, the pool
    /// publishes policies (module docs).
    ///
    /// # Errors
    /// [`DispatchError::Start`] for unusable lease settings.
    pub fn new(
        link: L,
        shape: TaskShape,
        mut lease: LeaseSettings,
        waiting_hint: String,
    ) -> Result<Self, DispatchError> {
        lease.learner_token = random_token();
        lease.publish_policies |= link.fans_out();
        let pool =
            LeasePool::new(EpisodeBatch { seed: 0, policies: Vec::new(), episodes: Vec::new() }, lease)
                .map_err(|e| DispatchError::Start(e.to_string()))?;
        let now = Instant::now();
        Ok(Self {
            link,
            shape,
            pool,
            joined: BTreeMap::new(),
            by_peer: HashMap::new(),
            refused: HashMap::new(),
            local: LocalWorkers::default(),
            waiting_hint,
            clock: now,
            last_liveness: now,
            bad_frames: 0,
            foreign_frames: 0,
            rotate: 0,
            ran: BTreeMap::new(),
            finished: false,
            started: false,
            accepted: VecDeque::new(),
            last_status: None,
            journal: None,
            round_kind: RoundKind::Train,
            journaled: std::collections::BTreeSet::new(),
            journal_error: None,
        })
    }

    /// The worker processes this run started (to add them).
    pub fn local_workers(&mut self) -> &mut LocalWorkers {
        &mut self.local
    }

    /// The link.
    pub fn link(&self) -> &L {
        &self.link
    }

    /// The task every worker must run.
    #[must_use]
    pub fn shape(&self) -> &TaskShape {
        &self.shape
    }

    /// Workers that may be leased episodes now.
    #[must_use]
    pub fn active_workers(&self) -> usize {
        self.joined.keys().filter(|w| self.pool.is_active(**w)).count()
    }

    /// The run's status now (module docs).
    #[must_use]
    pub fn status(&self) -> PoolStatus {
        let now = Instant::now();
        let workers = self
            .joined
            .iter()
            .map(|(w, j)| WorkerStatus {
                id: w.0,
                name: self.name(*w).to_owned(),
                host: j.host.clone(),
                peer: format!("{} {}", self.link.peer_kind(j.peer), j.peer),
                capacity: j.capacity,
                episodes_done: self.ran.get(w).map_or(0, |(_, n)| *n),
                results_rejected: j.rejected,
                last_seen_ms_ago: now.saturating_duration_since(j.last_seen).as_millis() as u64,
                state: if self.pool.paused_reason(*w).is_some() {
                    WorkerState::Paused
                } else if self.pool.is_suspect(*w) {
                    WorkerState::Suspect
                } else {
                    WorkerState::Active
                },
                paused: self.pool.paused_reason(*w).map(str::to_owned),
                hardware: self.pool.is_hardware(*w),
            })
            .collect();
        let recent: u64 = self
            .accepted
            .iter()
            .filter(|(t, _)| now.saturating_duration_since(*t) <= RATE_WINDOW)
            .map(|(_, n)| n)
            .sum();
        let window = self.clock.elapsed().min(RATE_WINDOW).as_secs_f64().max(1e-3);
        let progress = self.pool.progress();
        PoolStatus {
            run_id: self.pool.settings().run_id.clone(),
            task: self.shape.task_id.clone(),
            protocol_version: PROTOCOL_VERSION,
            workers,
            open_leases: progress.active_leases,
            queued_episodes: progress.queued,
            trials: self
                .pool
                .round_iterations()
                .into_iter()
                .map(|(trial, iteration)| TrialStatus { trial, iteration })
                .collect(),
            episodes_per_s_10s: recent as f64 / window,
        }
    }

    /// Hands the link the status if [`STATUS_EVERY`] has passed since the
    /// last time.
    fn publish_status(&mut self) {
        if self.last_status.is_some_and(|t| t.elapsed() < STATUS_EVERY) {
            return;
        }
        self.last_status = Some(Instant::now());
        while self.accepted.front().is_some_and(|(t, _)| t.elapsed() > RATE_WINDOW) {
            self.accepted.pop_front();
        }
        match serde_json::to_vec(&self.status()) {
            Ok(json) => self.link.publish_status(&json),
            Err(e) => tracing::warn!("cannot encode the run's status: {e}"),
        }
    }

    /// Publishes each of the round's policy updates once (module docs).
    fn publish_policies(&mut self) -> Result<(), DispatchError> {
        if !self.link.fans_out() {
            return Ok(());
        }
        for update in self.pool.policy_updates().to_vec() {
            let (trial, iteration) = (update.trial, update.iteration);
            let frame = codec::try_encode(&Message::PolicyUpdate(update))
                .map_err(|e| DispatchError::Transport(e.to_string()))?;
            if !self.link.publish(&frame).map_err(link_error)?.delivered() {
                tracing::warn!(
                    "the policy update of trial {trial} iteration {iteration} reached no worker; workers ask for it when a lease names it"
                );
            }
        }
        Ok(())
    }

    /// Answers a worker's policy request with the update, if the round has
    /// it; else the request is ignored and the lease expires.
    fn policy_request(&mut self, w: WorkerId, r: &PolicyRequest) {
        let Some(update) = self.pool.policy_update(r.trial, r.iteration, r.publication).cloned() else {
            return;
        };
        let Some(peer) = self.joined.get(&w).map(|j| j.peer) else { return };
        if let Err(e) = self.send(peer, &Message::PolicyUpdate(update)) {
            tracing::warn!("cannot send worker {} ({}) its policy update: {e}", w.0, self.name(w));
        }
    }

    /// Before the first round: waits until `min_workers` workers are
    /// active (module docs).
    fn wait_for_workers(&mut self) -> Result<(), DispatchError> {
        let k = self.pool.settings().min_workers as usize;
        if k == 0 {
            return Ok(());
        }
        let mut since = Instant::now();
        if self.active_workers() < k {
            tracing::info!("waiting for {k} worker(s) to join ({} so far)", self.active_workers());
        }
        while self.active_workers() < k {
            self.serve_once()?;
            self.publish_status();
            if self.active_workers() == 0 && self.local.all_exited() {
                return Err(self.all_exited());
            }
            if since.elapsed() >= WAITING_EVERY {
                since = Instant::now();
                tracing::warn!(
                    "waiting for {k} worker(s) to join ({} so far): {}",
                    self.active_workers(),
                    self.waiting_hint
                );
            }
        }
        tracing::info!("{} worker(s) joined; starting", self.active_workers());
        Ok(())
    }

    fn all_exited(&self) -> DispatchError {
        DispatchError::Transport(format!(
            "every worker process this run started has exited: {}; fix the cause and continue with              `curio resume`",
            self.local.exits.join("; ")
        ))
    }

    /// One turn of the loop: grant, receive and handle frames, expire
    /// leases, check liveness.
    fn serve_once(&mut self) -> Result<(), DispatchError> {
        self.grant();
        let mut frames = Vec::new();
        self.link
            .recv(TICK, &mut |from, frame| frames.push((from, codec::decode_datagram(frame))))
            .map_err(link_error)?;
        for (from, msg) in frames {
            self.handle(from, msg);
        }
        for e in self.pool.expire(self.now_ms()) {
            let name = self.name(e.worker);
            if e.newly_suspected {
                tracing::warn!(
                    "worker {} ({name}) let lease {} pass its deadline of {} ms: it is suspected of hanging and gets no work until it answers; its episodes go to other workers",
                    e.worker.0,
                    e.lease.0,
                    e.deadline_ms
                );
            } else {
                tracing::warn!(
                    "lease {} of worker {} ({name}) passed its deadline of {} ms; its episodes go to other workers",
                    e.lease.0,
                    e.worker.0,
                    e.deadline_ms
                );
            }
        }
        if self.last_liveness.elapsed() >= LIVENESS_EVERY {
            self.check_liveness()?;
        }
        Ok(())
    }

    /// The name a welcomed worker announced.
    fn name(&self, w: WorkerId) -> &str {
        self.ran.get(&w).map_or("?", |(name, _)| name.as_str())
    }

    /// This learner instance's token (see `Welcome::learner_token`).
    fn token(&self) -> u64 {
        self.pool.settings().learner_token
    }

    fn now_ms(&self) -> u64 {
        self.clock.elapsed().as_millis() as u64
    }

    fn send(&mut self, peer: L::Peer, msg: &Message) -> Result<Delivery, DispatchError> {
        let frame = codec::try_encode(msg).map_err(|e| DispatchError::Transport(e.to_string()))?;
        self.link.send(peer, &frame).map_err(link_error)
    }

    /// Lets the link forget `peer` unless a welcomed worker or a lingering
    /// answer still needs its outbox.
    fn forget(&mut self, peer: L::Peer) {
        if !self.refused.contains_key(&peer) && !self.joined.values().any(|j| j.peer == peer) {
            self.link.release(peer);
        }
    }

    /// Handles one frame.
    fn handle(&mut self, from: L::Peer, msg: Result<Message, DatagramError>) {
        let msg = match msg {
            Ok(m) => m,
            Err(e) => {
                self.bad_frames += 1;
                if self.bad_frames <= 10 || self.bad_frames.is_power_of_two() {
                    tracing::warn!(
                        "dropped a bad frame from {} {from} ({} so far): {e}",
                        self.link.peer_kind(from),
                        self.bad_frames
                    );
                }
                return;
            }
        };
        let known = self.by_peer.get(&from).copied();
        let token = match &msg {
            Message::WorkRequest(r) => Some(r.learner_token),
            Message::Results(r) => Some(r.learner_token),
            Message::Heartbeat(h) => Some(h.learner_token),
            Message::PolicyRequest(r) => Some(r.learner_token),
            _ => None,
        };
        if token.is_some_and(|t| t != self.token()) {
            // Meant for another learner instance: not a sign of life.
            self.foreign_frames += 1;
            if self.foreign_frames <= 10 || self.foreign_frames.is_power_of_two() {
                tracing::warn!(
                    "dropped a {} from {} {from} with another learner's token ({} so far)",
                    msg.kind(),
                    self.link.peer_kind(from),
                    self.foreign_frames
                );
            }
            return;
        }
        if let Some(j) = known.and_then(|w| self.joined.get_mut(&w)) {
            j.last_seen = Instant::now();
        }
        if let Some(w) = known {
            let now = self.now_ms();
            self.pool.alive(w, now);
        }
        if let Some(w) = known
            && self.pool.heard_from(w)
        {
            tracing::info!("worker {} ({}) answered again; it gets work again", w.0, self.name(w));
        }
        match (msg, known) {
            (Message::Hello(h), None) => self.hello(from, &h),
            (Message::Hello(h), Some(w)) => {
                if let Some(j) = self.joined.get(&w) {
                    // The welcome crossed a repeated hello, or the worker's
                    // link reconnected: answer with the same welcome.
                    let (peer, welcome) = (j.peer, j.welcome.clone());
                    let _ = self.send(peer, &welcome);
                } else if self.pool.quarantine_reason(w).is_none() {
                    // A worker this learner retired (it left or was taken
                    // for dead) is back: it joins anew. A quarantined one
                    // stays out.
                    self.by_peer.remove(&from);
                    self.hello(from, &h);
                }
            }
            (Message::WorkRequest(WorkRequest { worker_id, max_episodes, learner_token }), Some(w))
                if worker_id == w && learner_token == self.token() =>
            {
                if let Some(j) = self.joined.get_mut(&w) {
                    j.free = max_episodes;
                }
            }
            (Message::Results(r), Some(w)) => self.results(w, &r),
            (Message::Heartbeat(h), Some(w)) if h.worker_id == w && h.learner_token == self.token() => {
                self.heartbeat(w, h.paused.as_deref());
            }
            (Message::PolicyRequest(r), Some(w)) if r.worker_id == w => self.policy_request(w, &r),
            (Message::Shutdown(Shutdown { reason: ShutdownReason::WorkerLeaving }), Some(w)) => {
                self.retire(w, false);
            }
            // Nobody expects this message from its sender.
            _ => {}
        }
    }

    /// Logs a worker's pause and resumption (module docs).
    fn heartbeat(&mut self, w: WorkerId, paused: Option<&str>) {
        let now = self.now_ms();
        let Some(change) = self.pool.heartbeat(w, paused, now) else { return };
        let name = self.name(w).to_owned();
        match change {
            PauseChange::Paused { reason } => tracing::warn!(
                "worker {} ({name}) paused: {reason}; it keeps its {} leased episode(s) and gets no new work until it resumes",
                w.0,
                self.pool.held(w)
            ),
            PauseChange::Resumed { reason, paused_ms } => tracing::info!(
                "worker {} ({name}) resumed after {:.1} s paused ({reason}); it gets work again",
                w.0,
                paused_ms as f64 / 1000.0
            ),
        }
    }

    fn hello(&mut self, from: L::Peer, hello: &Hello) {
        match self.pool.hello(hello, &self.shape) {
            Ok(welcome) => {
                let id = welcome.worker_id;
                let capacity = welcome.accepted_capacity;
                let welcome = Message::Welcome(welcome);
                if let Err(e) = self.send(from, &welcome) {
                    tracing::warn!("cannot answer worker {:?}: {e}", hello.worker_name);
                    let _ = self.pool.leave(id);
                    self.forget(from);
                    return;
                }
                let hardware = if hello.hardware {
                    let per = if hello.episode_ms > 0 {
                        format!("{} ms per episode", hello.episode_ms)
                    } else {
                        "no episode time declared".to_owned()
                    };
                    format!(", hardware ({per}): its leases stay with it while it lives")
                } else {
                    String::new()
                };
                tracing::info!(
                    "worker {} ({}) joined with capacity {capacity} from {} on {} {from}{hardware}",
                    id.0,
                    hello.worker_name,
                    hello.host,
                    self.link.peer_kind(from)
                );
                self.ran.insert(id, (hello.worker_name.clone(), 0));
                self.by_peer.insert(from, id);
                self.joined.insert(
                    id,
                    Joined {
                        peer: from,
                        free: 0,
                        welcome,
                        host: hello.host.clone(),
                        capacity,
                        last_seen: Instant::now(),
                        rejected: 0,
                    },
                );
            }
            Err(refusal) => {
                let first = !self.refused.contains_key(&from);
                if first {
                    let reasons: Vec<String> = refusal.reasons.iter().map(ToString::to_string).collect();
                    tracing::warn!("refused worker {:?}: {}", hello.worker_name, reasons.join("; "));
                }
                match self.send(from, &Message::Refusal(refusal)) {
                    Ok(_) => {
                        if first {
                            self.refused.insert(from, Instant::now());
                        }
                    }
                    Err(e) => {
                        if first {
                            tracing::warn!("cannot answer worker {:?}: {e}", hello.worker_name);
                            self.forget(from);
                        }
                    }
                }
            }
        }
    }

    /// Appends the results of `msg` that the pool just accepted from
    /// hardware worker `worker` to the journal, fsynced.
    fn journal_results(&mut self, worker: WorkerId, msg: &Results) {
        let Some(writer) = self.journal.as_mut() else { return };
        let name = self.ran.get(&worker).map_or("?", |(name, _)| name.as_str());
        let host = self.joined.get(&worker).map_or("?", |j| j.host.as_str());
        let mut entries = Vec::new();
        for r in &msg.results {
            if self.journaled.contains(&(r.trial, r.episode)) {
                continue;
            }
            if let Some((spec, Some(policy), Some(recorded))) = self.pool.episode(r.trial, r.episode)
                && recorded == r
                && spec.iteration == r.iteration
            {
                entries.push(journal::Entry::new(self.round_kind, spec, policy, r, name, host));
            }
        }
        match writer.append(&entries) {
            Ok(()) => self.journaled.extend(entries.iter().map(|e| (e.trial, e.episode))),
            Err(e) => {
                self.journal_error.get_or_insert_with(|| format!("{}: {e}", writer.path().display()));
            }
        }
    }

    fn results(&mut self, worker: WorkerId, msg: &Results) {
        let now = self.now_ms();
        let outcome = self.pool.results(worker, msg, now);
        if outcome.accepted > 0 && self.pool.is_hardware(worker) {
            self.journal_results(worker, msg);
        }
        if let Some((_, n)) = self.ran.get_mut(&worker) {
            *n += outcome.accepted as u64;
        }
        if outcome.accepted > 0 {
            self.accepted.push_back((Instant::now(), outcome.accepted as u64));
        }
        if let Some(j) = self.joined.get_mut(&worker) {
            j.rejected += outcome.rejected.len() as u64;
        }
        let name = self.name(worker).to_owned();
        for r in &outcome.rejected {
            tracing::warn!(
                "rejected the result of trial {} episode {} from worker {} ({name}): {}",
                r.trial,
                r.episode,
                worker.0,
                r.reason
            );
        }
        if let Some(why) = outcome.quarantined {
            tracing::warn!("quarantined worker {} ({name}): {why}", worker.0);
            if let Some(j) = self.joined.remove(&worker) {
                let _ = self
                    .send(j.peer, &Message::Shutdown(Shutdown { reason: ShutdownReason::Quarantined(why) }));
                // Keep the outbox open a little, for the message to arrive.
                self.refused.insert(j.peer, Instant::now());
            }
        }
    }

    /// Grants queued episodes to workers with free capacity.
    fn grant(&mut self) {
        let ids: Vec<WorkerId> = self.joined.iter().filter(|(_, j)| j.free > 0).map(|(w, _)| *w).collect();
        if ids.is_empty() {
            return;
        }
        let active = self.active_workers().max(1);
        let now = self.now_ms();
        self.rotate = self.rotate.wrapping_add(1);
        for k in 0..ids.len() {
            let queued = self.pool.queued();
            if queued == 0 {
                break;
            }
            let w = ids[(k + self.rotate) % ids.len()];
            let Some(j) = self.joined.get(&w) else { continue };
            let (peer, free) = (j.peer, j.free);
            let want = (free as usize).min(queued.div_ceil(active));
            let held = self.pool.held(w);
            let max = u32::try_from(held + want).unwrap_or(u32::MAX);
            for lease in self.pool.request(w, max, now) {
                if let Some(j) = self.joined.get_mut(&w) {
                    j.free = j.free.saturating_sub(lease.episodes.len() as u32);
                }
                let id = lease.lease_id;
                if let Ok(Delivery::Dropped) = self.send(peer, &Message::Lease(lease)) {
                    tracing::warn!(
                        "worker {} ({}) does not read its inbox; lease {} comes back at its deadline",
                        w.0,
                        self.name(w),
                        id.0
                    );
                }
            }
        }
    }

    /// Takes `w` out of the run because it left or (`dead`) departed; its
    /// leases go back to the queue.
    fn retire(&mut self, w: WorkerId, dead: bool) {
        let revoked = if dead { self.pool.dead(w) } else { self.pool.leave(w) };
        if let Some(j) = self.joined.remove(&w) {
            let what = if dead { "is gone" } else { "left" };
            let line = format!(
                "worker {} ({}) {what}; {} lease(s) back to the queue",
                w.0,
                self.name(w),
                revoked.len()
            );
            if dead {
                tracing::warn!("{line}");
            } else {
                tracing::info!("{line}");
            }
            self.forget(j.peer);
        }
    }

    /// Finds departed workers (module docs) and finished worker processes.
    fn check_liveness(&mut self) -> Result<(), DispatchError> {
        self.last_liveness = Instant::now();
        let mut peers: Vec<L::Peer> = self.joined.values().map(|j| j.peer).collect();
        peers.extend(self.refused.keys().copied());
        let gone = self.link.departed(&peers).map_err(link_error)?;
        let dead: Vec<WorkerId> =
            self.joined.iter().filter(|(_, j)| gone.contains(&j.peer)).map(|(w, _)| *w).collect();
        for w in dead {
            self.retire(w, true);
        }
        let ended: Vec<L::Peer> = self
            .refused
            .iter()
            .filter(|(peer, since)| since.elapsed() >= REFUSAL_LINGER || gone.contains(peer))
            .map(|(peer, _)| *peer)
            .collect();
        for peer in ended {
            self.refused.remove(&peer);
            self.forget(peer);
        }
        self.local.reap();
        Ok(())
    }

    fn stop_workers(&mut self, reason: ShutdownReason) {
        for (w, (name, n)) in &self.ran {
            tracing::info!("worker {} ({name}) ran {n} episodes", w.0);
        }
        let peers: Vec<L::Peer> = self.joined.values().map(|j| j.peer).collect();
        let stop = Message::Shutdown(Shutdown { reason });
        for &peer in &peers {
            let _ = self.send(peer, &stop);
        }
        let deadline = Instant::now() + EXIT_GRACE;
        while !self.local.children.is_empty() && Instant::now() < deadline {
            self.local.children.retain_mut(|(c, _)| !matches!(c.try_wait(), Ok(Some(_))));
            // Answer what arrives meanwhile (a late hello gets the same news).
            let mut frames = Vec::new();
            let _ = self.link.recv(Duration::from_millis(20), &mut |from, frame| {
                frames.push((from, codec::decode_datagram(frame)));
            });
            for (from, msg) in frames {
                if let Ok(Message::Hello(_)) = msg
                    && self.send(from, &stop).is_ok()
                {
                    self.refused.insert(from, Instant::now());
                }
            }
        }
        for (mut child, _) in self.local.children.drain(..) {
            let _ = child.kill();
            let _ = child.wait();
        }
        self.joined.clear();
        for peer in peers {
            self.forget(peer);
        }
    }
}

impl<L: LearnerLink> Dispatch for PoolDispatch<L> {
    fn run(&mut self, batch: EpisodeBatch) -> Result<Vec<EpisodeResult>, DispatchError> {
        let n = batch.episodes.len();
        if !self.started {
            self.wait_for_workers()?;
            self.started = true;
        }
        self.pool.start_round(batch).map_err(|e| DispatchError::Transport(e.to_string()))?;
        self.journaled.clear();
        self.publish_policies()?;
        let mut waiting_since = Instant::now();
        loop {
            if let Some(e) = self.journal_error.take() {
                return Err(DispatchError::Transport(format!(
                    "cannot write the episode journal {e}; the run stops so that no hardware episode is                      lost: fix the cause (free space, permissions) and continue with `curio resume`"
                )));
            }
            if self.pool.is_complete() {
                break;
            }
            self.serve_once()?;
            self.publish_status();
            if self.active_workers() > 0 {
                waiting_since = Instant::now();
            } else if self.local.all_exited() {
                return Err(self.all_exited());
            } else if waiting_since.elapsed() >= WAITING_EVERY {
                waiting_since = Instant::now();
                let paused: Vec<String> = self
                    .joined
                    .keys()
                    .filter_map(|w| {
                        self.pool
                            .paused_reason(*w)
                            .map(|why| format!("worker {} ({}): {why}", w.0, self.name(*w)))
                    })
                    .collect();
                if paused.is_empty() {
                    tracing::warn!("no workers: {}", self.waiting_hint);
                } else {
                    tracing::warn!(
                        "the round waits for paused workers ({} episode(s) to go): {}",
                        self.pool.progress().episodes - self.pool.progress().complete,
                        paused.join("; ")
                    );
                }
            }
        }
        let results = self.pool.take_results().map_err(|e| DispatchError::Transport(e.to_string()))?;
        ordered(results, n)
    }

    fn attach_journal(&mut self, journal: journal::Writer) {
        self.journal = Some(journal);
    }

    fn round_kind(&mut self, kind: RoundKind) {
        self.round_kind = kind;
    }

    fn finish(&mut self, finished: bool) {
        if !self.finished {
            self.finished = true;
            let reason = if finished { ShutdownReason::RunFinished } else { ShutdownReason::LearnerStopping };
            self.stop_workers(reason);
        }
    }
}

impl<L: LearnerLink> Drop for PoolDispatch<L> {
    fn drop(&mut self) {
        self.finish(false);
    }
}

#[cfg(test)]
mod tests {
    use std::collections::VecDeque;

    use curio_proto::{
        ActionMode, EpisodeSpec, GaussianSnapshot, Lease, LeasePolicy, Pair, PairPeer, PolicyId,
        PolicySnapshot, PolicyUpdate,
    };
    use curio_worker::{EpisodeRunner, make_env};

    use super::*;

    /// A link whose peers are simulated workers inside it: each answers a
    /// welcome with a work request and a lease with its results, as the
    /// worker session does, with no transport at all. A lease that names
    /// a published update the worker lacks is parked and the worker asks
    /// for the update, as the session does.
    struct MemoryLink {
        /// Frames towards the learner.
        inbox: VecDeque<(u32, Vec<u8>)>,
        /// Frames that arrive later: after so many receives.
        later: Vec<(usize, u32, Vec<u8>)>,
        receives: usize,
        runner: EpisodeRunner,
        /// Peers that are gone.
        gone: Vec<u32>,
        /// Every message the learner sent, with its peer.
        sent: Vec<(u32, Message)>,
        released: Vec<u32>,
        /// Whether the link fans out, and which peers see what is published.
        fans_out: bool,
        subscribers: Vec<u32>,
        /// Every message published.
        published: Vec<Message>,
        /// The updates each peer has.
        updates: Vec<(u32, PolicyUpdate)>,
        parked: Vec<(u32, Lease)>,
        statuses: Vec<Vec<u8>>,
    }

    impl MemoryLink {
        fn new(hellos: &[(u32, &str)]) -> Self {
            let env = make_env("toy").unwrap();
            let inbox = hellos
                .iter()
                .map(|&(peer, name)| {
                    (
                        peer,
                        codec::encode(&Message::Hello(curio_worker::runtime::hello(
                            env.as_ref(),
                            name,
                            4,
                            false,
                        ))),
                    )
                })
                .collect();
            Self {
                inbox,
                later: Vec::new(),
                receives: 0,
                runner: EpisodeRunner::new(make_env("toy").unwrap()),
                gone: Vec::new(),
                sent: Vec::new(),
                released: Vec::new(),
                fans_out: false,
                subscribers: Vec::new(),
                published: Vec::new(),
                updates: Vec::new(),
                parked: Vec::new(),
                statuses: Vec::new(),
            }
        }

        fn welcome_of(&self, peer: u32) -> (WorkerId, u64) {
            self.sent
                .iter()
                .rev()
                .find_map(|(p, m)| match m {
                    Message::Welcome(w) if *p == peer => Some((w.worker_id, w.learner_token)),
                    _ => None,
                })
                .unwrap()
        }

        /// Runs `lease` for `peer` if it has every policy the lease names;
        /// else asks for the missing update and parks the lease.
        fn run_or_park(&mut self, peer: u32, lease: Lease) {
            let (worker_id, learner_token) = self.welcome_of(peer);
            let lookup = |id: &PolicyId| {
                self.updates
                    .iter()
                    .find(|(p, u)| {
                        *p == peer
                            && (u.trial, u.iteration, u.publication)
                                == (id.trial, id.iteration, id.publication)
                    })
                    .and_then(|(_, u)| u.snapshots.get(id.index as usize).cloned())
            };
            let missing = lease.policies.iter().find_map(|p| match p {
                LeasePolicy::Published(id) if lookup(id).is_none() => Some(*id),
                _ => None,
            });
            if let Some(id) = missing {
                let request = PolicyRequest {
                    worker_id,
                    learner_token,
                    trial: id.trial,
                    iteration: id.iteration,
                    publication: id.publication,
                };
                self.inbox.push_back((peer, codec::encode(&Message::PolicyRequest(request))));
                self.parked.push((peer, lease));
                return;
            }
            let results = self.runner.run_lease_part(&lease, 0..lease.episodes.len(), &lookup);
            let results = Results { worker_id, lease_id: lease.lease_id, learner_token, results };
            self.inbox.push_back((peer, codec::encode(&Message::Results(results))));
            let more = WorkRequest { worker_id, max_episodes: 4, learner_token };
            self.inbox.push_back((peer, codec::encode(&Message::WorkRequest(more))));
        }

        fn got_update(&mut self, peer: u32, update: PolicyUpdate) {
            self.updates.push((peer, update));
            let parked: Vec<(u32, Lease)> = std::mem::take(&mut self.parked);
            for (p, lease) in parked {
                if p == peer {
                    self.run_or_park(p, lease);
                } else {
                    self.parked.push((p, lease));
                }
            }
        }

        fn answer(&mut self, peer: u32, msg: &Message) {
            match msg {
                Message::Welcome(w) => {
                    let reply = WorkRequest {
                        worker_id: w.worker_id,
                        max_episodes: 4,
                        learner_token: w.learner_token,
                    };
                    self.inbox.push_back((peer, codec::encode(&Message::WorkRequest(reply))));
                }
                Message::Lease(lease) => self.run_or_park(peer, lease.clone()),
                Message::PolicyUpdate(u) => self.got_update(peer, u.clone()),
                _ => {}
            }
        }

        fn leases(&self) -> Vec<&Lease> {
            self.sent
                .iter()
                .filter_map(|(_, m)| if let Message::Lease(l) = m { Some(l) } else { None })
                .collect()
        }
    }

    impl LearnerLink for MemoryLink {
        type Peer = u32;
        const PEER_KIND: &'static str = "peer";

        fn recv(&mut self, _: Duration, on_frame: &mut dyn FnMut(u32, &[u8])) -> Result<usize, LinkError> {
            self.receives += 1;
            let now = self.receives;
            let (due, later): (Vec<_>, Vec<_>) =
                std::mem::take(&mut self.later).into_iter().partition(|l| l.0 <= now);
            self.later = later;
            self.inbox.extend(due.into_iter().map(|(_, peer, frame)| (peer, frame)));
            let n = self.inbox.len();
            for (peer, frame) in self.inbox.drain(..) {
                on_frame(peer, &frame);
            }
            Ok(n)
        }

        fn send(&mut self, peer: u32, frame: &[u8]) -> Result<Delivery, LinkError> {
            if self.gone.contains(&peer) {
                return Ok(Delivery::Dropped);
            }
            let msg = codec::decode_datagram(frame).unwrap();
            self.sent.push((peer, msg.clone()));
            self.answer(peer, &msg);
            Ok(Delivery::Delivered)
        }

        fn departed(&mut self, peers: &[u32]) -> Result<Vec<u32>, LinkError> {
            Ok(peers.iter().copied().filter(|p| self.gone.contains(p)).collect())
        }

        fn release(&mut self, peer: u32) {
            self.released.push(peer);
        }

        fn fans_out(&self) -> bool {
            self.fans_out
        }

        fn publish(&mut self, frame: &[u8]) -> Result<Delivery, LinkError> {
            let msg = codec::decode_datagram(frame).unwrap();
            self.published.push(msg.clone());
            if let Message::PolicyUpdate(u) = msg {
                for peer in self.subscribers.clone() {
                    self.got_update(peer, u.clone());
                }
            }
            Ok(Delivery::Delivered)
        }

        fn publish_status(&mut self, status: &[u8]) {
            self.statuses.push(status.to_vec());
        }
    }

    fn gaussian(shift: f64) -> PolicySnapshot {
        PolicySnapshot::Gaussian(GaussianSnapshot {
            mean: vec![0.1 + shift, -0.2, 0.3],
            chol: vec![0.4, 0.0, 0.0, 0.1, 0.3, 0.0, 0.0, 0.0, 0.2],
        })
    }

    /// `trials` trials of `episodes` episodes, trial t at iteration t + 1
    /// with policy t.
    fn trials_batch(trials: u32, episodes: u64) -> EpisodeBatch {
        EpisodeBatch {
            seed: 5,
            policies: (0..trials).map(|t| gaussian(0.1 * f64::from(t))).collect(),
            episodes: (0..trials)
                .flat_map(|trial| {
                    (0..episodes).map(move |episode| EpisodeSpec {
                        trial,
                        iteration: trial + 1,
                        episode,
                        context: vec![0.1 * episode as f64 - 0.5, 0.2],
                        policy: trial,
                        mode: ActionMode::Sample,
                    })
                })
                .collect(),
        }
    }

    fn batch(episodes: u64) -> EpisodeBatch {
        trials_batch(1, episodes)
    }

    fn new_driver<L: LearnerLink>(link: L, settings: LeaseSettings) -> PoolDispatch<L> {
        let env = make_env("toy").unwrap();
        let lease = LeaseSettings { run_id: "memory".into(), ..settings };
        PoolDispatch::new(link, TaskShape::of(env.as_ref()), lease, "none".into()).unwrap()
    }

    fn in_process(b: &EpisodeBatch) -> Vec<EpisodeResult> {
        EpisodeRunner::new(make_env("toy").unwrap()).run(b, &b.episodes)
    }

    #[test]
    fn the_driver_runs_a_round_over_any_link_and_forgets_departed_peers() {
        let mut link = MemoryLink::new(&[(7, "memory")]);
        link.inbox.push_back((9, b"garbage".to_vec()));
        let mut driver = new_driver(link, LeaseSettings::default());
        let b = batch(10);
        let want = in_process(&b);
        let got = driver.run(b).unwrap();
        assert_eq!(got, want, "the same results as in process");
        assert_eq!(driver.active_workers(), 1);
        assert_eq!(driver.bad_frames, 1, "the garbage was counted");
        assert!(driver.link.sent.iter().all(|(peer, _)| *peer == 7), "only the worker was answered");
        let leases = driver.link.leases();
        assert!(leases.len() >= 3, "at most 4 episodes a lease: {} leases", leases.len());
        assert!(
            leases.iter().all(|l| l.policies.iter().all(|p| matches!(p, LeasePolicy::Inline(_)))),
            "a link that does not fan out gets its policies inline"
        );
        assert!(driver.link.published.is_empty());

        // The worker departs: the next liveness check retires it and
        // releases its outbox.
        driver.link.gone.push(7);
        driver.check_liveness().unwrap();
        assert_eq!(driver.active_workers(), 0);
        assert_eq!(driver.link.released, [7]);

        // It comes back (its link reconnected) and says hello again: a
        // worker the learner forgot joins anew, with a new id.
        driver.link.gone.clear();
        let env = make_env("toy").unwrap();
        let hello = curio_worker::runtime::hello(env.as_ref(), "memory", 4, false);
        driver.link.inbox.push_back((7, codec::encode(&Message::Hello(hello))));
        let b = batch(6);
        let want = in_process(&b);
        assert_eq!(driver.run(b).unwrap(), want);
        let (id, _) = driver.link.welcome_of(7);
        assert_eq!(id, WorkerId(2), "a new welcome");
        assert_eq!(driver.active_workers(), 1);
        driver.finish(true);
    }

    #[test]
    fn a_link_that_fans_out_gets_each_update_published_once_and_requests_answered() {
        // Worker 7 sees what is published, worker 8 misses it and asks.
        let mut link = MemoryLink::new(&[(7, "seeing"), (8, "asking")]);
        link.fans_out = true;
        link.subscribers = vec![7];
        let mut driver = new_driver(link, LeaseSettings::default());
        for round in 0..2 {
            let b = trials_batch(2, 12);
            let want = in_process(&b);
            assert_eq!(driver.run(b).unwrap(), want, "round {round}: the results of inline policies");
        }
        let link = &driver.link;
        let published: Vec<(u32, u32)> = link
            .published
            .iter()
            .map(|m| match m {
                Message::PolicyUpdate(u) => (u.trial, u.iteration),
                other => panic!("only updates are published, got {}", other.kind()),
            })
            .collect();
        assert_eq!(published, [(0, 1), (1, 2), (0, 1), (1, 2)], "each update once per round");
        assert!(
            link.leases().iter().all(|l| l.policies.iter().all(|p| matches!(p, LeasePolicy::Published(_)))),
            "leases only name their policies"
        );
        let sent_updates: Vec<u32> = link
            .sent
            .iter()
            .filter(|(_, m)| matches!(m, Message::PolicyUpdate(_)))
            .map(|(peer, _)| *peer)
            .collect();
        assert!(!sent_updates.is_empty() && sent_updates.iter().all(|&p| p == 8), "{sent_updates:?}");
        assert!(link.leases().len() > 2 && driver.status().workers.iter().all(|w| w.episodes_done > 0));

        // A request for an update the round does not have is ignored.
        let (worker_id, learner_token) = driver.link.welcome_of(8);
        let before = driver.link.sent.len();
        let request = PolicyRequest { worker_id, learner_token, trial: 5, iteration: 9, publication: 0 };
        driver.handle(8, Ok(Message::PolicyRequest(request)));
        assert_eq!(driver.link.sent.len(), before);
        // One with another learner's token too.
        driver.pool.start_round(trials_batch(1, 1)).unwrap();
        let publication = driver.pool.policy_updates()[0].publication;
        let request = PolicyRequest {
            worker_id,
            learner_token: learner_token ^ 1,
            trial: 0,
            iteration: 1,
            publication,
        };
        driver.handle(8, Ok(Message::PolicyRequest(request.clone())));
        assert_eq!(driver.link.sent.len(), before);
        assert_eq!(driver.foreign_frames, 1);
        driver.handle(8, Ok(Message::PolicyRequest(PolicyRequest { learner_token, ..request })));
        assert!(matches!(driver.link.sent.last(), Some((8, Message::PolicyUpdate(u))) if u.trial == 0));
    }

    #[test]
    fn the_first_round_waits_for_min_workers() {
        let mut link = MemoryLink::new(&[(7, "early")]);
        let env = make_env("toy").unwrap();
        let late = curio_worker::runtime::hello(env.as_ref(), "late", 4, false);
        link.later.push((20, 8, codec::encode(&Message::Hello(late))));
        let mut driver = new_driver(link, LeaseSettings { min_workers: 2, ..LeaseSettings::default() });
        let b = batch(16);
        let want = in_process(&b);
        assert_eq!(driver.run(b).unwrap(), want);
        let sent = &driver.link.sent;
        let second_welcome =
            sent.iter().position(|(p, m)| *p == 8 && matches!(m, Message::Welcome(_))).unwrap();
        let first_lease = sent.iter().position(|(_, m)| matches!(m, Message::Lease(_))).unwrap();
        assert!(first_lease > second_welcome, "no lease before both joined: {first_lease} {second_welcome}");
        // The next round does not wait again.
        driver.link.gone.push(8);
        driver.check_liveness().unwrap();
        let b = batch(4);
        let want = in_process(&b);
        assert_eq!(driver.run(b).unwrap(), want);

        // Without min_workers, the first lease goes out with the first
        // welcome.
        let mut link = MemoryLink::new(&[(7, "early")]);
        link.later.push((
            20,
            8,
            codec::encode(&Message::Hello(curio_worker::runtime::hello(env.as_ref(), "late", 4, false))),
        ));
        let mut eager = new_driver(link, LeaseSettings::default());
        eager.run(batch(16)).unwrap();
        assert!(eager.link.sent.iter().all(|(p, _)| *p == 7), "the round was over before the late one came");
    }

    #[test]
    fn the_status_names_every_worker_and_reaches_the_link_as_json() {
        let link = MemoryLink::new(&[(7, "sim-a"), (8, "sim-b")]);
        let mut driver = new_driver(link, LeaseSettings::default());
        driver.run(trials_batch(2, 10)).unwrap();
        let status = driver.status();
        assert_eq!((status.run_id.as_str(), status.task.as_str()), ("memory", "toy"));
        assert_eq!(status.protocol_version, PROTOCOL_VERSION);
        assert_eq!(status.workers.len(), 2);
        let host = curio_worker::runtime::host_name();
        for (w, (name, peer)) in status.workers.iter().zip([("sim-a", "peer 7"), ("sim-b", "peer 8")]) {
            assert_eq!((w.name.as_str(), w.peer.as_str(), w.host.as_str()), (name, peer, host.as_str()));
            assert_eq!((w.capacity, w.results_rejected, w.state), (4, 0, WorkerState::Active));
            assert!(w.last_seen_ms_ago < 60_000);
        }
        assert_eq!(status.workers.iter().map(|w| w.episodes_done).sum::<u64>(), 20);
        assert_eq!((status.open_leases, status.queued_episodes), (0, 0));
        assert!(status.trials.is_empty(), "the round's results were taken");
        assert!(status.episodes_per_s_10s > 0.0);

        // The link got the status of the round's start, as JSON.
        let first: PoolStatus = serde_json::from_slice(&driver.link.statuses[0]).unwrap();
        assert_eq!(
            first.trials,
            [TrialStatus { trial: 0, iteration: 1 }, TrialStatus { trial: 1, iteration: 2 }]
        );
        assert_eq!(first.queued_episodes, 20);
        let text = status.render_text();
        assert!(text.contains("sim-a") && text.contains("peer 8"), "{text}");
    }

    #[test]
    fn a_paused_worker_gets_no_leases_and_the_status_says_why() {
        let link = MemoryLink::new(&[(7, "arm"), (8, "sim")]);
        let mut driver = new_driver(link, LeaseSettings::default());
        driver.run(batch(4)).unwrap();
        let (worker_id, learner_token) = driver.link.welcome_of(7);
        let beat = |paused: Option<&str>| {
            Ok(Message::Heartbeat(curio_proto::Heartbeat {
                worker_id,
                sequence: 1,
                learner_token,
                paused: paused.map(str::to_owned),
            }))
        };
        driver.handle(7, beat(Some("needs the operator: reset the ball")));
        let status = driver.status();
        let arm = &status.workers[0];
        assert_eq!(arm.state, WorkerState::Paused);
        assert_eq!(arm.paused.as_deref(), Some("needs the operator: reset the ball"));
        assert!(status.render_text().contains("paused: needs the operator: reset the ball"));
        assert_eq!(driver.active_workers(), 1);
        let before = driver.link.sent.len();
        let b = batch(12);
        let want = in_process(&b);
        assert_eq!(driver.run(b).unwrap(), want);
        assert!(
            driver.link.sent[before..].iter().all(|(p, m)| *p == 8 || !matches!(m, Message::Lease(_))),
            "no lease for the paused worker"
        );
        driver.handle(7, beat(None));
        let status = driver.status();
        assert_eq!(
            (status.workers[0].state, status.workers[0].paused.as_deref()),
            (WorkerState::Active, None)
        );
        assert_eq!(driver.active_workers(), 2);
    }

    #[test]
    fn results_of_hardware_workers_are_journaled_once_and_a_journal_that_cannot_be_written_stops_the_round() {
        let env = make_env("toy").unwrap();
        let mut link = MemoryLink::new(&[(8, "sim")]);
        let robot = curio_worker::runtime::hello(env.as_ref(), "robot", 4, true);
        link.inbox.push_back((7, codec::encode(&Message::Hello(robot))));
        let dir = std::env::temp_dir().join(format!("curio-pool-journal-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let mut driver = new_driver(link, LeaseSettings::default());
        driver.attach_journal(journal::Writer::new(&dir));
        driver.round_kind(RoundKind::Eval);
        let b = trials_batch(2, 12);
        let want = in_process(&b);
        assert_eq!(driver.run(b).unwrap(), want);
        let robot_leases: usize = driver
            .link
            .sent
            .iter()
            .filter_map(|(p, m)| match m {
                Message::Lease(l) if *p == 7 => Some(l.episodes.len()),
                _ => None,
            })
            .sum();
        assert!(robot_leases > 0, "the robot ran episodes");
        let text = std::fs::read_to_string(dir.join(journal::JOURNAL)).unwrap();
        let entries: Vec<journal::Entry> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
        assert_eq!(entries.len(), robot_leases, "every episode the robot ran, and only those");
        assert!(entries.iter().all(|e| e.worker == "robot" && e.round == RoundKind::Eval));
        for e in &entries {
            let r = want.iter().find(|r| (r.trial, r.episode) == (e.trial, e.episode)).unwrap();
            assert_eq!(&e.result().unwrap(), r, "the entry holds the result");
        }
        // A journal that cannot be written stops the round.
        driver.attach_journal(journal::Writer::new(&dir.join("gone")));
        let e = driver.run(trials_batch(2, 12)).unwrap_err().to_string();
        assert!(e.contains("cannot write the episode journal") && e.contains("curio resume"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_pair_of_links_serves_workers_of_both_and_routes_by_peer() {
        let mut shm = MemoryLink::new(&[(1, "local")]);
        shm.inbox.push_back((1, b"garbage".to_vec()));
        let mut net = MemoryLink::new(&[(1, "remote")]);
        net.fans_out = true;
        net.subscribers = vec![1];
        let pair = Pair::new(shm, net);
        assert!(pair.fans_out());
        let mut driver = new_driver(pair, LeaseSettings::default());
        let b = trials_batch(2, 12);
        let want = in_process(&b);
        assert_eq!(driver.run(b).unwrap(), want);
        assert_eq!(driver.bad_frames, 1);
        let (shm, net) = (&driver.link.first, &driver.link.second);
        assert!(shm.published.is_empty() && net.published.len() == 2, "published where it fans out");
        assert!(!shm.leases().is_empty() && !net.leases().is_empty(), "both workers ran episodes");
        // The local worker asked for the updates it was not published.
        assert!(shm.sent.iter().any(|(_, m)| matches!(m, Message::PolicyUpdate(_))));
        assert_eq!(shm.statuses.len(), net.statuses.len(), "the status goes to both");
        let peers: Vec<String> = driver.status().workers.iter().map(|w| w.peer.clone()).collect();
        assert_eq!(peers, ["peer 1", "peer 1"]);

        driver.link.second.gone.push(1);
        driver.check_liveness().unwrap();
        assert_eq!(driver.active_workers(), 1);
        assert_eq!((driver.link.first.released.len(), driver.link.second.released.as_slice()), (0, &[1][..]));
        assert_eq!(driver.link.peer_kind(PairPeer::First(1)), "peer");
        assert_eq!(PairPeer::<u32, u32>::Second(4).to_string(), "4");
        driver.finish(true);
    }
}
