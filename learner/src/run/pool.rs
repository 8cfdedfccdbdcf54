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
//! counted, never acted on.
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
//! **Worker processes of this run.** Workers the learner started itself
//! ([`LocalWorkers`]) are reaped at every liveness check; when every one of
//! them has exited and no worker is active, the round fails with how each
//! ended rather than waiting for ever. At the end of the run they get
//! [`EXIT_GRACE`] to exit and are then killed.

use std::collections::{BTreeMap, HashMap};
use std::process::Child;
use std::time::{Duration, Instant};

use curio_proto::codec::{self, DatagramError};
use curio_proto::{
    Delivery, EpisodeBatch, EpisodeResult, Hello, LearnerLink, LinkError, Message, Results, Shutdown,
    ShutdownReason, WorkRequest, WorkerId,
};

use super::dispatch::{Dispatch, DispatchError, ordered};
use super::lease::{LeasePool, LeaseSettings, TaskShape};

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
/// How often a round without workers says so.
const WAITING_EVERY: Duration = Duration::from_secs(10);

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
    /// workers (how to start one).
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
                        L::PEER_KIND,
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
                    L::PEER_KIND,
                    self.foreign_frames
                );
            }
            return;
        }
        if let Some(w) = known
            && self.pool.heard_from(w)
        {
            tracing::info!("worker {} ({}) answered again; it gets work again", w.0, self.name(w));
        }
        match (msg, known) {
            (Message::Hello(h), None) => self.hello(from, &h),
            (Message::Hello(_), Some(w)) => {
                // The welcome crossed a repeated hello: answer it again.
                if let Some(j) = self.joined.get(&w) {
                    let (peer, welcome) = (j.peer, j.welcome.clone());
                    let _ = self.send(peer, &welcome);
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
            (Message::Heartbeat(h), Some(w)) if h.worker_id == w && h.learner_token == self.token() => {}
            (Message::Shutdown(Shutdown { reason: ShutdownReason::WorkerLeaving }), Some(w)) => {
                self.retire(w, false);
            }
            // Nobody expects this message from its sender.
            _ => {}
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
                tracing::info!("worker {} ({}) joined with capacity {capacity}", id.0, hello.worker_name);
                self.ran.insert(id, (hello.worker_name.clone(), 0));
                self.by_peer.insert(from, id);
                self.joined.insert(id, Joined { peer: from, free: 0, welcome });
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

    fn results(&mut self, worker: WorkerId, msg: &Results) {
        let now = self.now_ms();
        let outcome = self.pool.results(worker, msg, now);
        if let Some((_, n)) = self.ran.get_mut(&worker) {
            *n += outcome.accepted as u64;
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
        self.pool.start_round(batch).map_err(|e| DispatchError::Transport(e.to_string()))?;
        let mut waiting_since = Instant::now();
        while !self.pool.is_complete() {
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
                        "worker {} ({name}) let lease {} pass its deadline of {} ms: it is suspected of \
                         hanging and gets no work until it answers; its episodes go to other workers",
                        e.worker.0,
                        e.lease.0,
                        e.deadline_ms
                    );
                } else {
                    tracing::warn!(
                        "lease {} of worker {} ({name}) passed its deadline of {} ms; its episodes go to \
                         other workers",
                        e.lease.0,
                        e.worker.0,
                        e.deadline_ms
                    );
                }
            }
            if self.last_liveness.elapsed() >= LIVENESS_EVERY {
                self.check_liveness()?;
            }
            if self.active_workers() > 0 {
                waiting_since = Instant::now();
            } else if self.local.all_exited() {
                return Err(DispatchError::Transport(format!(
                    "every worker process this run started has exited: {}; fix the cause and continue \
                     with `curio resume`",
                    self.local.exits.join("; ")
                )));
            } else if waiting_since.elapsed() >= WAITING_EVERY {
                waiting_since = Instant::now();
                tracing::warn!("no workers: {}", self.waiting_hint);
            }
        }
        let results = self.pool.take_results().map_err(|e| DispatchError::Transport(e.to_string()))?;
        ordered(results, n)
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

    use curio_proto::{ActionMode, EpisodeSpec, GaussianSnapshot, PolicySnapshot};
    use curio_worker::{EpisodeRunner, make_env};

    use super::*;

    /// A link whose peers are simulated workers inside it: each answers a
    /// welcome with a work request and a lease with its results, as the
    /// worker session does, with no transport at all.
    struct MemoryLink {
        /// Frames towards the learner.
        inbox: VecDeque<(u32, Vec<u8>)>,
        runner: EpisodeRunner,
        /// Peers that are gone.
        gone: Vec<u32>,
        /// Every message the learner sent, with its peer.
        sent: Vec<(u32, Message)>,
        released: Vec<u32>,
    }

    impl MemoryLink {
        fn answer(&mut self, peer: u32, msg: &Message) {
            let reply = match msg {
                Message::Welcome(w) => Message::WorkRequest(WorkRequest {
                    worker_id: w.worker_id,
                    max_episodes: 4,
                    learner_token: w.learner_token,
                }),
                Message::Lease(lease) => {
                    let token = self
                        .sent
                        .iter()
                        .find_map(|(_, m)| match m {
                            Message::Welcome(w) => Some((w.worker_id, w.learner_token)),
                            _ => None,
                        })
                        .unwrap();
                    let results = self.runner.run_lease_part(lease, 0..lease.episodes.len(), &|_| None);
                    self.inbox.push_back((
                        peer,
                        codec::encode(&Message::Results(Results {
                            worker_id: token.0,
                            lease_id: lease.lease_id,
                            learner_token: token.1,
                            results,
                        })),
                    ));
                    Message::WorkRequest(WorkRequest {
                        worker_id: token.0,
                        max_episodes: 4,
                        learner_token: token.1,
                    })
                }
                _ => return,
            };
            self.inbox.push_back((peer, codec::encode(&reply)));
        }
    }

    impl LearnerLink for MemoryLink {
        type Peer = u32;
        const PEER_KIND: &'static str = "peer";

        fn recv(&mut self, _: Duration, on_frame: &mut dyn FnMut(u32, &[u8])) -> Result<usize, LinkError> {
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
            self.answer(peer, &msg);
            self.sent.push((peer, msg));
            Ok(Delivery::Delivered)
        }

        fn departed(&mut self, peers: &[u32]) -> Result<Vec<u32>, LinkError> {
            Ok(peers.iter().copied().filter(|p| self.gone.contains(p)).collect())
        }

        fn release(&mut self, peer: u32) {
            self.released.push(peer);
        }
    }

    fn batch(episodes: u64) -> EpisodeBatch {
        EpisodeBatch {
            seed: 5,
            policies: vec![PolicySnapshot::Gaussian(GaussianSnapshot {
                mean: vec![0.1, -0.2, 0.3],
                chol: vec![0.4, 0.0, 0.0, 0.1, 0.3, 0.0, 0.0, 0.0, 0.2],
            })],
            episodes: (0..episodes)
                .map(|episode| EpisodeSpec {
                    trial: 0,
                    iteration: 0,
                    episode,
                    context: vec![0.1 * episode as f64 - 0.5, 0.2],
                    policy: 0,
                    mode: ActionMode::Sample,
                })
                .collect(),
        }
    }

    #[test]
    fn the_driver_runs_a_round_over_any_link_and_forgets_departed_peers() {
        let env = make_env("toy").unwrap();
        let hello = curio_worker::runtime::hello(env.as_ref(), "memory", 4, false);
        let link = MemoryLink {
            inbox: VecDeque::from([(7, codec::encode(&Message::Hello(hello))), (9, b"garbage".to_vec())]),
            runner: EpisodeRunner::new(make_env("toy").unwrap()),
            gone: Vec::new(),
            sent: Vec::new(),
            released: Vec::new(),
        };
        let lease = LeaseSettings { run_id: "memory".into(), ..LeaseSettings::default() };
        let mut driver = PoolDispatch::new(link, TaskShape::of(env.as_ref()), lease, "none".into()).unwrap();
        let b = batch(10);
        let want = EpisodeRunner::new(make_env("toy").unwrap()).run(&b, &b.episodes);
        let got = driver.run(b).unwrap();
        assert_eq!(got, want, "the same results as in process");
        assert_eq!(driver.active_workers(), 1);
        assert_eq!(driver.bad_frames, 1, "the garbage was counted");
        assert!(driver.link.sent.iter().all(|(peer, _)| *peer == 7), "only the worker was answered");
        let leases = driver.link.sent.iter().filter(|(_, m)| matches!(m, Message::Lease(_))).count();
        assert!(leases >= 3, "at most 4 episodes a lease: {leases} leases");

        // The worker departs: the next liveness check retires it and
        // releases its outbox.
        driver.link.gone.push(7);
        driver.check_liveness().unwrap();
        assert_eq!(driver.active_workers(), 0);
        assert_eq!(driver.link.released, [7]);
        driver.finish(true);
    }
}
