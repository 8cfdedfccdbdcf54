//! Worker processes on the learner's host, over iceoryx2 shared memory.
//!
//! [`ShmDispatch`] is the learner's end of the shared-memory transport: it
//! owns the run's inbox (`Route::ToLearner`), one outbox per worker, the
//! [`LeasePool`], and optionally the worker processes it started itself.
//! Each [`Dispatch::run`] is one round of the pool: the loop below feeds the
//! pool what workers send and sends workers what the pool grants, until every
//! episode of the round has its result.
//!
//! # Decisions
//!
//! **Who a frame is from.** Every frame carries its sender's mailbox (the
//! transport's, not the message's, idea of the sender). A worker is known by
//! the mailbox its hello came from, and the pool judges every later message
//! by that. Any process of the host's user can write the run's shared memory
//! (that is how same-host IPC works), so this transport trusts the host;
//! malformed, oversized and unexpected frames are dropped and counted, never
//! acted on.
//!
//! **How much a worker gets.** A work request states the worker's free
//! capacity; the learner remembers it and grants from it whenever episodes
//! are queued (at the start of a round, after a re-queue), so a worker that
//! asked while the queue was empty is served without asking again. Each
//! grant is also capped at the worker's fair share of the queue (queued
//! episodes over active workers, rounded up), so that the first worker to
//! ask does not take a whole round while the others idle.
//!
//! **Dead workers.** Every [`LIVENESS_EVERY`] the learner lists the host's
//! live iceoryx2 nodes; a welcomed worker whose node is not among them is
//! dead, and its leases go back to the queue at once. (So a worker must
//! name its node `worker_node_name(run, mailbox)`, as `curio-worker` does.) Dead nodes are then
//! cleaned up, so their stale ports neither count as connected nor hold
//! memory. A worker that lives but stalls is caught by its lease deadline,
//! which adapts to how long leases take, and is then a suspect that gets
//! no work until it sends something again (see `LeasePool`'s "Stalled
//! workers"); the log names it.
//!
//! **One learner per run id.** A learner claims its run id with an
//! exclusive lock on `learner-<run>.lock` in the user's state directory
//! (`curio_proto::shm::user_state_dir`) before it opens anything, and holds
//! it for its life; a second learner with the same run id, started at the
//! same moment or later, refuses with the holder's pid. (Looking for a live
//! learner node first was a race both could pass.)
//! And the learner's random token (`Welcome::learner_token`), echoed in
//! every later message of a worker, makes a worker's messages count only
//! for the learner instance that welcomed it: others are dropped and
//! counted.
//!
//! **Never blocked by a worker.** Frames to a worker are dropped when its
//! buffer is full (see `curio_proto::shm`): the learner never waits for a
//! worker, and a lost lease comes back at its deadline.

use std::collections::{BTreeMap, HashMap};
use std::ffi::OsString;
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use curio_proto::codec::{self, DatagramError};
use curio_proto::shm::{
    Mailbox, Receiver, Route, RunId, Sender, ShmError, ShmNode, learner_node_name, worker_node_name,
};
use curio_proto::{
    EpisodeBatch, EpisodeResult, Hello, Message, Results, Shutdown, ShutdownReason, WorkRequest, WorkerId,
};
use curio_worker::make_env;

use super::dispatch::{Dispatch, DispatchError, ordered};
use super::lease::{LeasePool, LeaseSettings, TaskShape};

/// How often the learner checks which workers live.
pub const LIVENESS_EVERY: Duration = Duration::from_millis(100);
/// Longest wait for a frame before the learner looks at deadlines and
/// liveness again.
const TICK: Duration = Duration::from_millis(50);
/// How long a worker process may take to exit after the run's end before it
/// is killed.
const EXIT_GRACE: Duration = Duration::from_secs(5);
/// How long a refused worker's outbox stays open for the refusal to arrive.
const REFUSAL_LINGER: Duration = Duration::from_secs(5);
/// How often a round without workers says so.
const WAITING_EVERY: Duration = Duration::from_secs(10);

/// How to start a worker process: a program and the arguments before the
/// worker's own (`curio` itself with `worker`, or a `curio-worker` binary
/// with none).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct WorkerCommand {
    /// The program.
    pub program: PathBuf,
    /// Arguments before `--shm --run …`.
    pub args: Vec<OsString>,
}

/// How the shared-memory transport runs.
#[derive(Clone, Debug)]
pub struct ShmSettings {
    /// The run's id: the namespace of its services, which external workers
    /// pass as `--run`.
    pub run_id: String,
    /// The task every worker must run.
    pub task_id: String,
    /// Worker processes to start, 0 for none (external workers only).
    pub workers: usize,
    /// Threads of each started worker.
    pub worker_threads: u32,
    /// How to start a worker.
    pub command: Option<WorkerCommand>,
    /// Extra arguments for every started worker (e.g. `--sleep-us 500`).
    pub worker_args: Vec<OsString>,
    /// Lease deadlines, sizes and quarantine; `run_id` is set from above.
    pub lease: LeaseSettings,
}

impl ShmSettings {
    /// Settings for `task_id` in run `run_id`, starting no workers.
    #[must_use]
    pub fn new(run_id: &str, task_id: &str) -> Self {
        Self {
            run_id: run_id.to_owned(),
            task_id: task_id.to_owned(),
            workers: 0,
            worker_threads: 1,
            command: None,
            worker_args: Vec::new(),
            lease: LeaseSettings::default(),
        }
    }
}

struct Link {
    mailbox: Mailbox,
    outbox: Sender,
    node: String,
    /// Free capacity the worker last announced, minus what was granted since.
    free: u32,
    welcome: Message,
}

/// The learner's end of the shared-memory transport (module docs).
pub struct ShmDispatch {
    /// The locked claim on the run id, held for the dispatch's life.
    _claim: std::fs::File,
    run: RunId,
    node: ShmNode,
    inbox: Receiver,
    shape: TaskShape,
    pool: LeasePool,
    links: BTreeMap<WorkerId, Link>,
    by_mailbox: HashMap<Mailbox, WorkerId>,
    refused: HashMap<Mailbox, (Sender, Instant)>,
    /// Worker processes this dispatch started and that have not been reaped,
    /// with their names.
    children: Vec<(Child, String)>,
    /// How each reaped worker process ended, for the error when none is
    /// left.
    exits: Vec<String>,
    /// Workers were started and none may be left.
    started_workers: bool,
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

impl std::fmt::Debug for ShmDispatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ShmDispatch")
            .field("run", &self.run)
            .field("workers", &self.links.len())
            .field("children", &self.children.len())
            .field("bad_frames", &self.bad_frames)
            .finish_non_exhaustive()
    }
}

fn shm(e: ShmError) -> DispatchError {
    DispatchError::Transport(e.to_string())
}

/// Claims `run` for this process: an exclusive advisory lock on
/// `learner-<run>.lock` in the user's state directory, with this process's
/// id inside, held as long as the returned file is open (the kernel drops
/// it when the process dies, however it dies). Two learners started at the
/// same moment cannot both get it.
///
/// # Errors
/// [`DispatchError::Start`] naming the holder's pid if another learner
/// holds the run id, or the file if it cannot be locked.
fn claim_run_id(run: &RunId) -> Result<std::fs::File, DispatchError> {
    use std::fs::{OpenOptions, TryLockError};
    use std::io::{Read, Seek, Write};
    let dir = curio_proto::shm::user_state_dir()
        .map_err(|e| DispatchError::Start(format!("cannot use the directory for run-id locks: {e}")))?;
    let path = dir.join(format!("learner-{}.lock", run.as_str()));
    let failed = |e: std::io::Error| DispatchError::Start(format!("cannot lock {}: {e}", path.display()));
    let mut file =
        OpenOptions::new().read(true).write(true).create(true).truncate(false).open(&path).map_err(failed)?;
    match file.try_lock() {
        Ok(()) => {
            file.set_len(0).map_err(failed)?;
            file.write_all(format!("{}\n", std::process::id()).as_bytes()).map_err(failed)?;
            Ok(file)
        }
        Err(TryLockError::WouldBlock) => {
            // The holder writes its pid right after it got the lock.
            let give_up = Instant::now() + Duration::from_secs(1);
            let holder = loop {
                let mut text = String::new();
                let _ = file.rewind();
                let _ = file.read_to_string(&mut text);
                match text.trim().parse::<u32>() {
                    Ok(pid) => break pid.to_string(),
                    Err(_) if Instant::now() < give_up => std::thread::sleep(Duration::from_millis(10)),
                    Err(_) => break "unknown".to_owned(),
                }
            };
            Err(DispatchError::Start(format!(
                "another learner (pid {holder}) is running with run id {:?}; choose another run id or \
                 stop it",
                run.as_str()
            )))
        }
        Err(TryLockError::Error(e)) => Err(failed(e)),
    }
}

impl ShmDispatch {
    /// Opens the run's services and starts `settings.workers` worker
    /// processes.
    ///
    /// # Errors
    /// [`DispatchError::Start`] for an unknown task, a bad run id, a run id
    /// another live learner uses, or a worker that cannot be started;
    /// [`DispatchError::Transport`] if shared memory fails.
    pub fn open(settings: ShmSettings) -> Result<Self, DispatchError> {
        let run = RunId::new(&settings.run_id).map_err(|e| DispatchError::Start(e.to_string()))?;
        let env = make_env(&settings.task_id).map_err(|e| DispatchError::Start(e.to_string()))?;
        let mut lease = settings.lease.clone();
        lease.run_id = settings.run_id.clone();
        // Any number this learner instance is unlikely to share with another.
        lease.learner_token = Mailbox::random().0;
        let pool =
            LeasePool::new(EpisodeBatch { seed: 0, policies: Vec::new(), episodes: Vec::new() }, lease)
                .map_err(|e| DispatchError::Start(e.to_string()))?;
        let name = learner_node_name(&run);
        // Node names are not unique in iceoryx2, and looking for a live
        // learner first is a race: claim the run id with a lock instead.
        let claim = claim_run_id(&run)?;
        let node = ShmNode::open(&run, &name).map_err(shm)?;
        node.cleanup_dead_nodes();
        let inbox = node.receiver(Route::ToLearner).map_err(shm)?;
        let now = Instant::now();
        let mut dispatch = Self {
            _claim: claim,
            run,
            node,
            inbox,
            shape: TaskShape::of(env.as_ref()),
            pool,
            links: BTreeMap::new(),
            by_mailbox: HashMap::new(),
            refused: HashMap::new(),
            children: Vec::new(),
            exits: Vec::new(),
            started_workers: settings.workers > 0,
            clock: now,
            last_liveness: now,
            bad_frames: 0,
            foreign_frames: 0,
            rotate: 0,
            ran: BTreeMap::new(),
            finished: false,
        };
        if settings.workers > 0 {
            let command = match &settings.command {
                Some(c) => c.clone(),
                None => WorkerCommand {
                    program: std::env::current_exe().map_err(|e| DispatchError::Start(e.to_string()))?,
                    args: vec!["worker".into()],
                },
            };
            for i in 0..settings.workers {
                let name = format!("local-{i}");
                let child = Command::new(&command.program)
                    .args(&command.args)
                    .args(["--shm", "--quiet", "--run", &settings.run_id, "--task", &settings.task_id])
                    .arg("--threads")
                    .arg(settings.worker_threads.to_string())
                    .arg("--name")
                    .arg(&name)
                    .args(["--join-timeout", "60"])
                    .args(&settings.worker_args)
                    .stdin(Stdio::null())
                    .stdout(Stdio::null())
                    // Its own process group: a Ctrl-C meant for the learner
                    // does not reach the workers, which the learner stops
                    // after the iteration.
                    .process_group(0)
                    .spawn()
                    .map_err(|e| {
                        DispatchError::Start(format!("cannot start {}: {e}", command.program.display()))
                    })?;
                dispatch.children.push((child, name));
            }
        }
        Ok(dispatch)
    }

    /// Workers that may be leased episodes now.
    #[must_use]
    pub fn active_workers(&self) -> usize {
        self.links.keys().filter(|w| self.pool.is_active(**w)).count()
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

    /// Handles one frame.
    fn handle(&mut self, from: Mailbox, msg: Result<Message, DatagramError>) {
        let msg = match msg {
            Ok(m) => m,
            Err(e) => {
                self.bad_frames += 1;
                if self.bad_frames <= 10 || self.bad_frames.is_power_of_two() {
                    tracing::warn!(
                        "dropped a bad frame from mailbox {from} ({} so far): {e}",
                        self.bad_frames
                    );
                }
                return;
            }
        };
        // Nobody but the learner sends as the learner.
        if from == Mailbox::LEARNER {
            return;
        }
        let known = self.by_mailbox.get(&from).copied();
        let token = match &msg {
            Message::WorkRequest(r) => Some(r.learner_token),
            Message::Results(r) => Some(r.learner_token),
            Message::Heartbeat(h) => Some(h.learner_token),
            _ => None,
        };
        if token.is_some_and(|t| t != self.token()) {
            // Meant for another learner instance: not a sign of life.
            self.foreign_frames += 1;
            if self.foreign_frames <= 10 || self.foreign_frames.is_power_of_two() {
                tracing::warn!(
                    "dropped a {} from mailbox {from} with another learner's token ({} so far)",
                    msg.kind(),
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
                if let Some(link) = self.links.get(&w) {
                    let _ = send(&link.outbox, &link.welcome);
                }
            }
            (Message::WorkRequest(WorkRequest { worker_id, max_episodes, learner_token }), Some(w))
                if worker_id == w && learner_token == self.token() =>
            {
                if let Some(link) = self.links.get_mut(&w) {
                    link.free = max_episodes;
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

    fn hello(&mut self, from: Mailbox, hello: &Hello) {
        match self.pool.hello(hello, &self.shape) {
            Ok(welcome) => {
                let outbox = match self.node.sender(Route::ToWorker(from), Mailbox::LEARNER) {
                    Ok(o) => o,
                    Err(e) => {
                        tracing::warn!("cannot answer worker {:?}: {e}", hello.worker_name);
                        let _ = self.pool.leave(welcome.worker_id);
                        return;
                    }
                };
                let id = welcome.worker_id;
                let capacity = welcome.accepted_capacity;
                let welcome = Message::Welcome(welcome);
                let _ = send(&outbox, &welcome);
                tracing::info!("worker {} ({}) joined with capacity {capacity}", id.0, hello.worker_name);
                self.ran.insert(id, (hello.worker_name.clone(), 0));
                self.by_mailbox.insert(from, id);
                self.links.insert(
                    id,
                    Link { mailbox: from, outbox, node: worker_node_name(&self.run, from), free: 0, welcome },
                );
            }
            Err(refusal) => {
                let first = !self.refused.contains_key(&from);
                if first {
                    let reasons: Vec<String> = refusal.reasons.iter().map(ToString::to_string).collect();
                    tracing::warn!("refused worker {:?}: {}", hello.worker_name, reasons.join("; "));
                    match self.node.sender(Route::ToWorker(from), Mailbox::LEARNER) {
                        Ok(o) => {
                            self.refused.insert(from, (o, Instant::now()));
                        }
                        Err(e) => tracing::warn!("cannot answer worker {:?}: {e}", hello.worker_name),
                    }
                }
                if let Some((outbox, _)) = self.refused.get(&from) {
                    let _ = send(outbox, &Message::Refusal(refusal));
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
            if let Some(link) = self.links.remove(&worker) {
                let _ = send(
                    &link.outbox,
                    &Message::Shutdown(Shutdown { reason: ShutdownReason::Quarantined(why) }),
                );
                // Keep the outbox open a little, for the message to arrive.
                self.refused.insert(link.mailbox, (link.outbox, Instant::now()));
            }
        }
    }

    /// Grants queued episodes to workers with free capacity.
    fn grant(&mut self) {
        let ids: Vec<WorkerId> = self.links.iter().filter(|(_, l)| l.free > 0).map(|(w, _)| *w).collect();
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
            let Some(link) = self.links.get_mut(&w) else { continue };
            let name = self.ran.get(&w).map_or("?", |(name, _)| name.as_str());
            let want = (link.free as usize).min(queued.div_ceil(active));
            let held = self.pool.held(w);
            let max = u32::try_from(held + want).unwrap_or(u32::MAX);
            for lease in self.pool.request(w, max, now) {
                link.free = link.free.saturating_sub(lease.episodes.len() as u32);
                let id = lease.lease_id;
                if let Ok(0) = send(&link.outbox, &Message::Lease(lease)) {
                    tracing::warn!(
                        "worker {} ({name}) does not read its inbox; lease {} comes back at its deadline",
                        w.0,
                        id.0
                    );
                }
            }
        }
    }

    /// Takes `w` out of the run because it left or (`dead`) its node died;
    /// its leases go back to the queue.
    fn retire(&mut self, w: WorkerId, dead: bool) {
        let revoked = if dead { self.pool.dead(w) } else { self.pool.leave(w) };
        if self.links.remove(&w).is_some() {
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
        }
    }

    /// Finds dead workers (module docs) and finished worker processes.
    fn check_liveness(&mut self) -> Result<(), DispatchError> {
        self.last_liveness = Instant::now();
        let alive = self.node.alive_node_names().map_err(shm)?;
        let dead: Vec<WorkerId> =
            self.links.iter().filter(|(_, l)| !alive.contains(&l.node)).map(|(w, _)| *w).collect();
        for w in dead {
            self.retire(w, true);
        }
        self.refused.retain(|mailbox, (_, since)| {
            since.elapsed() < REFUSAL_LINGER && alive.contains(&worker_node_name(&self.run, *mailbox))
        });
        self.node.cleanup_dead_nodes();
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
        Ok(())
    }

    fn stop_workers(&mut self, reason: ShutdownReason) {
        for (w, (name, n)) in &self.ran {
            tracing::info!("worker {} ({name}) ran {n} episodes", w.0);
        }
        for link in self.links.values() {
            let _ = send(&link.outbox, &Message::Shutdown(Shutdown { reason: reason.clone() }));
        }
        let deadline = Instant::now() + EXIT_GRACE;
        while !self.children.is_empty() && Instant::now() < deadline {
            self.children.retain_mut(|(c, _)| !matches!(c.try_wait(), Ok(Some(_))));
            // Answer what arrives meanwhile (a late hello gets the same news).
            let mut frames = Vec::new();
            let _ = self.inbox.recv_with(Duration::from_millis(20), |from, frame| {
                frames.push((from, codec::decode_datagram(frame)));
            });
            for (from, msg) in frames {
                if let Ok(Message::Hello(_)) = msg
                    && let Ok(outbox) = self.node.sender(Route::ToWorker(from), Mailbox::LEARNER)
                {
                    let _ = send(&outbox, &Message::Shutdown(Shutdown { reason: reason.clone() }));
                    self.refused.insert(from, (outbox, Instant::now()));
                }
            }
        }
        for (mut child, _) in self.children.drain(..) {
            let _ = child.kill();
            let _ = child.wait();
        }
        self.links.clear();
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

fn send(outbox: &Sender, msg: &Message) -> Result<usize, DispatchError> {
    let frame = codec::try_encode(msg).map_err(|e| DispatchError::Transport(e.to_string()))?;
    outbox.send(&frame).map_err(shm)
}

impl Dispatch for ShmDispatch {
    fn run(&mut self, batch: EpisodeBatch) -> Result<Vec<EpisodeResult>, DispatchError> {
        let n = batch.episodes.len();
        self.pool.start_round(batch).map_err(|e| DispatchError::Transport(e.to_string()))?;
        let mut waiting_since = Instant::now();
        while !self.pool.is_complete() {
            self.grant();
            let mut frames = Vec::new();
            self.inbox
                .recv_with(TICK, |from, frame| frames.push((from, codec::decode_datagram(frame))))
                .map_err(shm)?;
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
            } else if self.started_workers && self.children.is_empty() {
                return Err(DispatchError::Transport(format!(
                    "every worker process this run started has exited: {}; fix the cause and continue \
                     with `curio resume`",
                    self.exits.join("; ")
                )));
            } else if waiting_since.elapsed() >= WAITING_EVERY {
                waiting_since = Instant::now();
                tracing::warn!(
                    "no workers: start one with `curio-worker --shm --run {} --task {}`",
                    self.run.as_str(),
                    self.shape.task_id
                );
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

impl Drop for ShmDispatch {
    fn drop(&mut self) {
        self.finish(false);
    }
}
