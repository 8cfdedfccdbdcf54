//! A worker's session with its learner, over any [`WorkerLink`].
//!
//! The protocol of a worker lives here once; a transport opens a link and
//! hands it to [`Session::run`] (shared memory: `serve::serve_shm`). Unlike
//! the rest of the crate, this reads the clock, for deadlines and liveness
//! only; results depend on the leases alone, never on when or where they
//! ran.
//!
//! # Session
//!
//! 1. Send [`Hello`] once a second until the learner answers (often, while
//!    the link drops it: no learner reads yet): a learner that starts after
//!    its workers is fine.
//! 2. On [`Welcome`](curio_proto::Welcome), ask for as many episodes as the
//!    worker's capacity ([`WorkRequest`]). A [`Refusal`] ends the worker
//!    with the learner's reasons.
//! 3. Each [`Lease`] is split over the worker's threads; every thread sends
//!    the [`Results`] of its part and then asks for as many episodes as are
//!    free again. Threads send with a clone of the link's
//!    [`WorkerLink::Sender`], so a result leaves the moment it is ready.
//!    A lease that names published policies the worker does not have
//!    ([`LeasePolicy::Published`]) is parked, never run without them: the
//!    worker asks for the missing update with a [`PolicyRequest`] (again
//!    every 500 ms while it is missing) and runs the lease as soon as the
//!    [`PolicyUpdate`](curio_proto::PolicyUpdate) arrives. A parked lease
//!    older than its `deadline_ms` is dropped (the learner leases its
//!    episodes again); its episodes are never reported as failures.
//! 4. A heartbeat every two seconds, with a work request for the free room
//!    if there is any (a network link may have lost the last one without
//!    saying so) or if the link dropped the last one.
//! 5. [`Shutdown`] from the learner ends the worker; so do the stop flag (the
//!    binary sets it on SIGINT and SIGTERM: the worker says it is leaving, and
//!    its unfinished leases go back to the learner's queue) and the death of
//!    the learner ([`WorkerLink::learner_alive`]).
//!
//! With [`Options::rejoin`] (network workers), losing the learner (its
//! death, or its [`ShutdownReason::LearnerStopping`]) does not end the
//! worker: it logs that it waits, forgets its welcome and says hello until
//! a learner welcomes it again; the end of the run, a refusal, a quarantine
//! and the stop flag still end it. Whenever the link's
//! [`epoch`](WorkerLink::epoch) changes (it regained its learner or
//! reopened its session), a welcomed worker says hello again: the learner
//! answers with the same welcome if it still knows the worker, else with a
//! new one, which the worker takes. Results of episodes that started before
//! go out with the id and token they were leased under; the learner drops
//! what it no longer wants.
//!
//! Frames that do not decode, that fail validation or that claim to come
//! from anyone but the learner are dropped: one bad frame must not end a
//! worker. A frame towards a learner that does not read waits a bounded
//! time and is then dropped (a dropped work request is sent again with the
//! next heartbeat), so a stalled learner never wedges its workers.

#![allow(clippy::disallowed_methods)] // the clock, for deadlines only (module docs)

use std::collections::HashMap;
use std::ops::Range;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::{Arc, Mutex, RwLock, mpsc};
use std::thread;
use std::time::{Duration, Instant};

use curio_proto::codec::{self, limits::MAX_EPISODES};
#[cfg(feature = "shm")]
use curio_proto::shm::ShmError;
use curio_proto::{
    Delivery, FrameSender, Heartbeat, Hello, Lease, LeasePolicy, LinkError, Message, PolicyId, PolicyRequest,
    PolicySnapshot, Refusal, Results, Shutdown, ShutdownReason, WorkRequest, WorkerId, WorkerLink,
};

use crate::env::{BoxBounds, Env, EnvError, Outcome, make_env};
use crate::exec::Control;
use crate::runtime::{EpisodeRunner, hello, split_evenly};

/// What an episode costs on top of its simulation: for benchmarks, and for
/// tests that need episodes to take time.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum EpisodeCost {
    /// Nothing extra.
    #[default]
    None,
    /// Keep a core busy this long, like a heavier simulator.
    Spin(Duration),
    /// Sleep this long, like a robot or a remote simulator.
    Sleep(Duration),
}

/// How a worker runs.
#[derive(Clone, Debug)]
pub struct Options {
    /// The run to join.
    pub run_id: String,
    /// The task to run, e.g. `"reaching"`.
    pub task_id: String,
    /// Threads running episodes, at least 1.
    pub threads: usize,
    /// Episodes each thread is given at once; the worker's capacity is
    /// `threads × episodes_per_thread`.
    pub episodes_per_thread: u32,
    /// The name the learner logs.
    pub name: String,
    /// Give up if no learner welcomes the worker this soon; `None` waits for
    /// ever.
    pub join_timeout: Option<Duration>,
    /// Extra cost of every episode.
    pub cost: EpisodeCost,
    /// Print a line on stderr when the worker joins and leaves.
    pub log: bool,
    /// Outlive the learner: when it is lost (its process is gone, or it
    /// says it stops), wait for it, or its successor, to come back and
    /// join it again, instead of ending (network workers). The end of the
    /// run, a refusal, a quarantine and the stop flag still end the
    /// session; [`join_timeout`](Self::join_timeout) applies to each wait.
    /// Default false.
    pub rejoin: bool,
    /// Declare the worker's episodes precious, as a robot's are
    /// ([`Hello::hardware`]): the learner journals their results and does
    /// not lease them to another worker while this one lives. Default
    /// false.
    pub hardware: bool,
    /// The longest one episode may take, in milliseconds
    /// ([`Hello::episode_ms`]); 0 (the default) says nothing.
    pub episode_ms: u64,
    /// Facts about the worker for its hello (robot name, firmware).
    pub facts: Vec<(String, String)>,
    /// The worker's pause state: read into every heartbeat
    /// ([`Heartbeat::paused`]), a heartbeat is sent at once when it changes,
    /// and while it says paused no episode starts. Its
    /// [`failure`](Control::failure) ends the session with
    /// [`Exit::ProgramFailed`]. `None`: never paused.
    pub control: Option<Arc<Control>>,
    /// Environments built already, one per thread (external programs,
    /// started before the session); `None`: built from
    /// [`task_id`](Self::task_id). [`Session::new`] takes them out.
    pub envs: Option<PrebuiltEnvs>,
}

/// Environments handed to [`Session::new`] through [`Options::envs`].
#[derive(Clone, Default)]
pub struct PrebuiltEnvs(pub Arc<Mutex<Vec<Box<dyn Env>>>>);

impl std::fmt::Debug for PrebuiltEnvs {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let n = self.0.lock().map_or(0, |v| v.len());
        write!(f, "PrebuiltEnvs({n})")
    }
}

impl Options {
    /// Options for `task_id` in `run_id` with one thread and defaults for the
    /// rest.
    #[must_use]
    pub fn new(run_id: &str, task_id: &str) -> Self {
        Self {
            run_id: run_id.to_owned(),
            task_id: task_id.to_owned(),
            threads: 1,
            episodes_per_thread: 32,
            name: format!("curio-worker-{}", std::process::id()),
            join_timeout: None,
            cost: EpisodeCost::None,
            log: true,
            rejoin: false,
            hardware: false,
            episode_ms: 0,
            facts: Vec::new(),
            control: None,
            envs: None,
        }
    }

    /// `threads × episodes_per_thread`; a hardware worker takes one episode
    /// per thread, whatever `episodes_per_thread` says, so that each result
    /// leaves the moment the episode ends: the learner journals it before
    /// anything else can happen to the robot, and a stop or a crash loses at
    /// most the episodes under way, never finished ones waiting for the rest
    /// of their lease.
    fn capacity(&self) -> u32 {
        let per_thread = if self.hardware { 1 } else { self.episodes_per_thread };
        let c = (self.threads as u64).saturating_mul(u64::from(per_thread));
        c.clamp(1, MAX_EPISODES as u64) as u32
    }
}

/// How a worker's session ended.
#[derive(Clone, Debug, PartialEq)]
#[non_exhaustive]
pub enum Exit {
    /// The learner finished its run.
    RunFinished,
    /// The learner stopped (the run may be resumed later).
    LearnerStopping,
    /// The stop flag was set.
    Interrupted,
    /// The learner refused the worker.
    Refused(Refusal),
    /// The learner stopped leasing to the worker.
    Quarantined(String),
    /// The learner's process died.
    LearnerGone,
    /// No learner welcomed the worker within the join timeout.
    NoLearner(Duration),
    /// The learner serves several runs and the worker was not told which
    /// to join.
    ChooseRun(Vec<String>),
    /// The worker gave up on its environment program (it failed too often,
    /// or a restart said another hello).
    ProgramFailed(String),
}

impl Exit {
    /// The process exit code: 0 for a normal end, 1 when the learner was
    /// lost or never came, 2 for a usage error (of the command line, or no
    /// run chosen among several), 3 for a refusal, 4 for a quarantine and 5
    /// when the environment program failed for good.
    #[must_use]
    pub fn code(&self) -> u8 {
        match self {
            Exit::RunFinished | Exit::LearnerStopping | Exit::Interrupted => 0,
            Exit::LearnerGone | Exit::NoLearner(_) => 1,
            Exit::ChooseRun(_) => 2,
            Exit::Refused(_) => 3,
            Exit::Quarantined(_) => 4,
            Exit::ProgramFailed(_) => 5,
        }
    }
}

impl std::fmt::Display for Exit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Exit::RunFinished => write!(f, "the run has finished"),
            Exit::LearnerStopping => write!(f, "the learner stopped; the run can be resumed"),
            Exit::Interrupted => write!(f, "stopped by a signal; unfinished episodes go back to the learner"),
            Exit::Refused(r) => {
                write!(f, "the learner of run {:?} refused this worker: ", r.run_id)?;
                for (i, reason) in r.reasons.iter().enumerate() {
                    if i > 0 {
                        write!(f, "; ")?;
                    }
                    write!(f, "{reason}")?;
                }
                Ok(())
            }
            Exit::Quarantined(why) => write!(f, "the learner stopped leasing to this worker: {why}"),
            Exit::LearnerGone => write!(f, "the learner's process is gone"),
            Exit::ChooseRun(runs) => {
                write!(f, "the learner serves several runs ({}); choose one with --run", runs.join(", "))
            }
            Exit::ProgramFailed(why) => write!(f, "{why}"),
            Exit::NoLearner(t) => {
                write!(f, "no learner welcomed this worker within {} s; is the run id right?", t.as_secs())
            }
        }
    }
}

/// Why a worker could not run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ServeError {
    /// The task is unknown.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// Shared memory failed.
    #[cfg(feature = "shm")]
    #[error(transparent)]
    Shm(#[from] ShmError),
    /// The network link failed.
    #[cfg(feature = "zenoh")]
    #[error(transparent)]
    Net(#[from] curio_proto::net::NetError),
    /// The link to the learner failed.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// A setting is unusable.
    #[error("{0}")]
    Options(String),
    /// A thread could not be started.
    #[error("cannot start a thread: {0}")]
    Thread(std::io::Error),
}

/// How often the worker looks at the stop flag and the learner's health.
const TICK: Duration = Duration::from_millis(100);
/// How often a worker that has not been welcomed repeats its hello.
const HELLO_EVERY: Duration = Duration::from_secs(1);
/// The same while no learner reads the run's inbox.
const HELLO_UNHEARD_EVERY: Duration = Duration::from_millis(50);
/// How often a welcomed worker checks that the learner's node lives.
const LIVENESS_EVERY: Duration = Duration::from_millis(250);
/// How often a welcomed worker sends a heartbeat.
const HEARTBEAT_EVERY: Duration = Duration::from_secs(2);
/// How often a worker asks again for a policy update a parked lease needs.
const REQUEST_EVERY: Duration = Duration::from_millis(500);

/// Snapshots the learner published, by id, for leases that name them.
type Published = Arc<RwLock<HashMap<PolicyId, PolicySnapshot>>>;

struct Job {
    worker: WorkerId,
    /// The welcoming learner's token.
    token: u64,
    lease: Arc<Lease>,
    range: Range<usize>,
}

/// A worker session before it has a link: checked options, one
/// environment per thread and the hello it introduces itself with.
pub struct Session {
    options: Options,
    envs: Vec<Box<dyn Env>>,
    hello: Hello,
}

impl std::fmt::Debug for Session {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Session").field("options", &self.options).field("hello", &self.hello).finish()
    }
}

impl Session {
    /// Checks `options` and builds the task's environments.
    ///
    /// # Errors
    /// [`ServeError::Options`] for zero threads or episodes per thread,
    /// [`ServeError::Env`] for an unknown task.
    pub fn new(options: &Options) -> Result<Self, ServeError> {
        if options.threads == 0 || options.episodes_per_thread == 0 {
            return Err(ServeError::Options("threads and episodes per thread must be at least 1".into()));
        }
        let envs = match &options.envs {
            Some(prebuilt) => {
                let envs = std::mem::take(
                    &mut *prebuilt.0.lock().unwrap_or_else(std::sync::PoisonError::into_inner),
                );
                if envs.len() != options.threads {
                    return Err(ServeError::Options(format!(
                        "{} environments were built for {} threads (a session takes them once)",
                        envs.len(),
                        options.threads
                    )));
                }
                envs
            }
            None => (0..options.threads)
                .map(|_| {
                    make_env(&options.task_id).map(|env| gated(env, options.control.clone(), options.cost))
                })
                .collect::<Result<Vec<_>, _>>()?,
        };
        let mut hello = hello(envs[0].as_ref(), &options.name, options.capacity(), options.hardware);
        hello.episode_ms = options.episode_ms;
        hello.facts.clone_from(&options.facts);
        let mut options = options.clone();
        options.envs = None;
        Ok(Self { options, envs, hello })
    }

    /// Sets the run to join (a network worker learns it from the learner).
    pub fn set_run_id(&mut self, run_id: &str) {
        run_id.clone_into(&mut self.options.run_id);
    }

    /// Runs the session over `link` until it ends (see the module docs);
    /// `stop` ends it from outside.
    ///
    /// # Errors
    /// [`ServeError`] if the link fails or a thread cannot be started.
    pub fn run<L: WorkerLink>(self, link: L, stop: &AtomicBool) -> Result<Exit, ServeError> {
        let Session { options, envs, hello } = self;
        let options = &options;
        let mut link = link;
        let outbox = link.sender();
        let capacity = options.capacity();
        let published: Published = Arc::default();
        let outstanding = Arc::new(AtomicU32::new(0));
        let unheard_request = Arc::new(AtomicBool::new(false));
        let (jobs, job_rx) = mpsc::channel::<Job>();
        let job_rx = Arc::new(Mutex::new(job_rx));
        let (failed_tx, failed) = mpsc::channel::<LinkError>();
        for (i, env) in envs.into_iter().enumerate() {
            let ctx = Runner {
                runner: EpisodeRunner::new(env),
                jobs: Arc::clone(&job_rx),
                outbox: outbox.clone(),
                published: Arc::clone(&published),
                outstanding: Arc::clone(&outstanding),
                unheard_request: Arc::clone(&unheard_request),
                capacity,
                failed: failed_tx.clone(),
                control: options.control.clone(),
            };
            thread::Builder::new()
                .name(format!("episodes-{i}"))
                .spawn(move || ctx.serve())
                .map_err(ServeError::Thread)?;
        }

        let mut started = Instant::now();
        let mut worker: Option<WorkerId> = None;
        let mut token = 0u64;
        let mut last_hello: Option<Instant> = None;
        let mut hello_delivered = false;
        // A welcomed worker whose link changed epoch said hello again and
        // waits for the learner's answer.
        let mut rehello = false;
        let mut epoch = link.epoch();
        let mut parked: Vec<Parked> = Vec::new();
        let mut last_liveness = Instant::now();
        let mut last_heartbeat = Instant::now();
        let mut heartbeats = 0u64;
        let mut pause_version = options.control.as_ref().map_or(0, |c| c.version());
        let mut was_paused: Option<String> = None;
        // A lease goes to the threads with its published snapshots put in
        // (it has them all): a later update that replaces them cannot take
        // them from under a queued part.
        let dispatch = |mut lease: Lease, worker: WorkerId, token: u64| -> Result<(), ServeError> {
            resolve(&mut lease, &published);
            let lease = Arc::new(lease);
            for range in split_evenly(lease.episodes.len(), options.threads) {
                let job = Job { worker, token, lease: Arc::clone(&lease), range };
                if jobs.send(job).is_err() {
                    return Err(ServeError::Options("the episode threads stopped".into()));
                }
            }
            Ok(())
        };
        loop {
            if stop.load(Ordering::Relaxed) {
                if let Some(id) = worker {
                    let _ =
                        send(&outbox, &Message::Shutdown(Shutdown { reason: ShutdownReason::WorkerLeaving }));
                    log_info(options, &format!("worker {} leaves", id.0));
                }
                return Ok(Exit::Interrupted);
            }
            if let Ok(e) = failed.try_recv() {
                return Err(e.into());
            }
            let mut beat_now = false;
            if let Some(control) = &options.control {
                if let Some(why) = control.failure() {
                    if worker.is_some() {
                        let _ = send(
                            &outbox,
                            &Message::Shutdown(Shutdown { reason: ShutdownReason::WorkerLeaving }),
                        );
                    }
                    return Ok(Exit::ProgramFailed(why));
                }
                let v = control.version();
                if v != pause_version {
                    pause_version = v;
                    let paused = control.paused();
                    if paused != was_paused {
                        match &paused {
                            Some(why) => log_warn(options, &format!("paused: {why}; no new episode starts")),
                            None => log_info(options, "resumed"),
                        }
                        was_paused = paused;
                        beat_now = true;
                    }
                }
            }
            let now = Instant::now();
            let current = link.epoch();
            if current != epoch {
                // The link regained its learner or reopened its session: the
                // learner may have forgotten this worker. Say hello at once.
                epoch = current;
                last_hello = None;
                hello_delivered = false;
                rehello = worker.is_some();
            }
            let mut lost = false;
            match worker {
                None => {
                    if let Some(limit) = options.join_timeout
                        && now.duration_since(started) >= limit
                    {
                        return Ok(Exit::NoLearner(limit));
                    }
                    // A hello sent before the learner reads the run's inbox
                    // reaches nobody: repeat it often until one is delivered, and
                    // once a second after that until the learner answers.
                    let every = if hello_delivered { HELLO_EVERY } else { HELLO_UNHEARD_EVERY };
                    if last_hello.is_none_or(|t| now.duration_since(t) >= every) {
                        hello_delivered = send(&outbox, &Message::Hello(hello.clone()))?.delivered();
                        last_hello = Some(now);
                    }
                }
                Some(id) => {
                    if rehello && last_hello.is_none_or(|t| now.duration_since(t) >= HELLO_EVERY) {
                        send(&outbox, &Message::Hello(hello.clone()))?;
                        last_hello = Some(now);
                    }
                    if now.duration_since(last_liveness) >= LIVENESS_EVERY {
                        last_liveness = now;
                        if !link.learner_alive()? {
                            if !options.rejoin {
                                return Ok(Exit::LearnerGone);
                            }
                            lost = true;
                        }
                    }
                    if !lost && (beat_now || now.duration_since(last_heartbeat) >= HEARTBEAT_EVERY) {
                        last_heartbeat = now;
                        heartbeats += 1;
                        let beat = Heartbeat {
                            worker_id: id,
                            sequence: heartbeats,
                            learner_token: token,
                            paused: options.control.as_ref().and_then(|c| c.paused()),
                        };
                        send(&outbox, &Message::Heartbeat(beat))?;
                        // Free room is offered again with every heartbeat: a
                        // work request the learner's full buffer dropped, or
                        // one a network link lost without a word (zenoh never
                        // says), would otherwise leave the worker idle for good.
                        let free = capacity.saturating_sub(outstanding.load(Ordering::Relaxed));
                        if (unheard_request.swap(false, Ordering::Relaxed) || free > 0)
                            && !send(&outbox, &work_request(id, token, free))?.delivered()
                        {
                            unheard_request.store(true, Ordering::Relaxed);
                        }
                    }
                }
            }

            // Parked leases: drop those past their deadline (the learner
            // leases their episodes again), ask again for what is missing.
            let before = parked.len();
            parked.retain(|p| {
                let keep = now.duration_since(p.since) < Duration::from_millis(p.lease.deadline_ms);
                if !keep {
                    outstanding.fetch_sub(p.lease.episodes.len() as u32, Ordering::Relaxed);
                    log_warn(
                        options,
                        &format!(
                            "dropped lease {}: the policies it names did not arrive within its deadline",
                            p.lease.lease_id.0
                        ),
                    );
                }
                keep
            });
            if parked.len() < before
                && let Some(id) = worker
            {
                let free = capacity.saturating_sub(outstanding.load(Ordering::Relaxed));
                send(&outbox, &work_request(id, token, free))?;
            }
            for p in &mut parked {
                if now.duration_since(p.last_request) >= REQUEST_EVERY {
                    p.last_request = now;
                    request_missing(&outbox, &p.lease, &published, p.worker, p.token)?;
                }
            }

            let mut inbound = Vec::new();
            let tick = if worker.is_none() && !hello_delivered { HELLO_UNHEARD_EVERY } else { TICK };
            if !lost {
                link.recv(tick, &mut |frame| {
                    if let Ok(msg) = codec::decode_datagram(frame) {
                        inbound.push(msg);
                    }
                })?;
            }
            for msg in inbound {
                match msg {
                    Message::Welcome(w) if (worker.is_none() || rehello) && w.run_id == options.run_id => {
                        let again = worker.is_some();
                        let changed = worker != Some(w.worker_id) || token != w.learner_token;
                        worker = Some(w.worker_id);
                        token = w.learner_token;
                        rehello = false;
                        last_liveness = Instant::now();
                        if !again {
                            log_info(
                                options,
                                &format!(
                                    "joined run {} as worker {} ({} × {} episodes at once)",
                                    w.run_id, w.worker_id.0, options.threads, options.episodes_per_thread
                                ),
                            );
                        } else if changed {
                            log_info(
                                options,
                                &format!("rejoined run {} as worker {}", w.run_id, w.worker_id.0),
                            );
                        }
                        let free = capacity.saturating_sub(outstanding.load(Ordering::Relaxed));
                        send(&outbox, &work_request(w.worker_id, token, free))?;
                    }
                    Message::Refusal(r) if worker.is_none() || rehello => {
                        return Ok(Exit::Refused(r));
                    }
                    Message::Lease(lease) => {
                        let Some(id) = worker else { continue };
                        outstanding.fetch_add(lease.episodes.len() as u32, Ordering::Relaxed);
                        if missing(&lease, &published).is_empty() {
                            dispatch(lease, id, token)?;
                        } else {
                            // Never run without its policies: wait for them.
                            request_missing(&outbox, &lease, &published, id, token)?;
                            parked.push(Parked { lease, worker: id, token, since: now, last_request: now });
                        }
                    }
                    Message::PolicyUpdate(update) => {
                        if update.run_id != options.run_id {
                            continue;
                        }
                        {
                            let mut map =
                                published.write().unwrap_or_else(std::sync::PoisonError::into_inner);
                            // Keep the newest update of each trial only.
                            map.retain(|k, _| k.trial != update.trial || k.iteration >= update.iteration);
                            for (index, snapshot) in update.snapshots.into_iter().enumerate() {
                                let id = PolicyId {
                                    trial: update.trial,
                                    iteration: update.iteration,
                                    index: index as u32,
                                    publication: update.publication,
                                };
                                map.insert(id, snapshot);
                            }
                        }
                        let (ready, waiting): (Vec<Parked>, Vec<Parked>) =
                            parked.drain(..).partition(|p| missing(&p.lease, &published).is_empty());
                        parked = waiting;
                        for p in ready {
                            dispatch(p.lease, p.worker, p.token)?;
                        }
                    }
                    Message::Shutdown(s) => match s.reason {
                        ShutdownReason::RunFinished => return Ok(Exit::RunFinished),
                        ShutdownReason::Quarantined(why) => return Ok(Exit::Quarantined(why)),
                        ShutdownReason::LearnerStopping | ShutdownReason::WorkerLeaving => {
                            if !options.rejoin {
                                return Ok(Exit::LearnerStopping);
                            }
                            // A stopping learner also answers a hello so:
                            // only a welcomed worker has something to lose.
                            lost |= worker.is_some();
                        }
                    },
                    // Messages a learner does not send, or repeats of the
                    // session's first answer.
                    Message::Welcome(_)
                    | Message::Refusal(_)
                    | Message::Hello(_)
                    | Message::WorkRequest(_)
                    | Message::Results(_)
                    | Message::Heartbeat(_)
                    | Message::PolicyRequest(_) => {}
                }
                if lost {
                    break;
                }
            }
            if lost {
                // Forget the welcome and what this learner published; say
                // hello until a learner welcomes the worker again. Episodes
                // running now still report to the old learner.
                log_warn(
                    options,
                    &format!("lost the learner of run {}; waiting for it to come back", options.run_id),
                );
                worker = None;
                token = 0;
                rehello = false;
                last_hello = None;
                hello_delivered = false;
                started = Instant::now();
                for p in parked.drain(..) {
                    outstanding.fetch_sub(p.lease.episodes.len() as u32, Ordering::Relaxed);
                }
                published.write().unwrap_or_else(std::sync::PoisonError::into_inner).clear();
            }
        }
    }
}

/// A lease whose published policies have not arrived yet.
struct Parked {
    lease: Lease,
    /// The id and token of the welcome it came under.
    worker: WorkerId,
    token: u64,
    /// When it arrived: it is dropped `deadline_ms` later.
    since: Instant,
    last_request: Instant,
}

/// The `(trial, iteration, publication)`s of the published policies
/// `lease` names that the worker does not have, ascending.
fn missing(lease: &Lease, published: &Published) -> Vec<(u32, u32, u64)> {
    let map = published.read().unwrap_or_else(std::sync::PoisonError::into_inner);
    let mut out: Vec<(u32, u32, u64)> = lease
        .policies
        .iter()
        .filter_map(|p| match p {
            LeasePolicy::Published(id) if !map.contains_key(id) => {
                Some((id.trial, id.iteration, id.publication))
            }
            _ => None,
        })
        .collect();
    out.sort_unstable();
    out.dedup();
    out
}

/// Puts the published snapshots `lease` names and the worker has into it.
fn resolve(lease: &mut Lease, published: &Published) {
    let map = published.read().unwrap_or_else(std::sync::PoisonError::into_inner);
    for p in &mut lease.policies {
        if let LeasePolicy::Published(id) = p
            && let Some(snapshot) = map.get(id)
        {
            *p = LeasePolicy::Inline(snapshot.clone());
        }
    }
}

/// Asks the learner for every update `lease` names and the worker lacks.
fn request_missing(
    outbox: &impl FrameSender,
    lease: &Lease,
    published: &Published,
    worker: WorkerId,
    learner_token: u64,
) -> Result<(), LinkError> {
    for (trial, iteration, publication) in missing(lease, published) {
        send(
            outbox,
            &Message::PolicyRequest(PolicyRequest {
                worker_id: worker,
                learner_token,
                trial,
                iteration,
                publication,
            }),
        )?;
    }
    Ok(())
}

fn work_request(worker: WorkerId, learner_token: u64, free: u32) -> Message {
    Message::WorkRequest(WorkRequest { worker_id: worker, max_episodes: free, learner_token })
}

/// Sends `msg`; says whether the learner got it.
fn send(outbox: &impl FrameSender, msg: &Message) -> Result<Delivery, LinkError> {
    match codec::try_encode(msg) {
        Ok(frame) => outbox.send(&frame),
        // Only an absurdly large results message could fail; its episodes
        // come back to the learner's queue when the lease expires.
        Err(_) => Ok(Delivery::Dropped),
    }
}

/// An event of the worker's log (`tracing`, target `curio_worker`), unless
/// `options.log` is off.
pub(crate) fn log_info(options: &Options, line: &str) {
    if options.log {
        tracing::info!(target: "curio_worker", "{line}");
    }
}

/// A warning in the worker's log: something an operator should look at.
pub(crate) fn log_warn(options: &Options, line: &str) {
    if options.log {
        tracing::warn!(target: "curio_worker", "{line}");
    }
}

/// One episode thread. It sends its results itself, with a clone of the
/// link's sender: the session thread waits in the link's receive, so results
/// handed to it would wait up to a tick.
struct Runner<S> {
    runner: EpisodeRunner,
    jobs: Arc<Mutex<mpsc::Receiver<Job>>>,
    outbox: S,
    published: Published,
    outstanding: Arc<AtomicU32>,
    /// Set when a work request was not delivered.
    unheard_request: Arc<AtomicBool>,
    capacity: u32,
    failed: mpsc::Sender<LinkError>,
    /// Results of episodes cut short because the worker is leaving or gave
    /// up on its program are not sent (the learner leases them again).
    control: Option<Arc<Control>>,
}

impl<S: FrameSender> Runner<S> {
    fn serve(mut self) {
        loop {
            let job = {
                let rx = self.jobs.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
                rx.recv()
            };
            let Ok(job) = job else { return };
            let published = Arc::clone(&self.published);
            let lookup = move |id: &PolicyId| {
                published.read().unwrap_or_else(std::sync::PoisonError::into_inner).get(id).cloned()
            };
            let results = self.runner.run_lease_part(&job.lease, job.range, &lookup);
            if self.control.as_ref().is_some_and(|c| c.halted()) {
                return;
            }
            let n = results.len() as u32;
            let msg = Message::Results(Results {
                worker_id: job.worker,
                lease_id: job.lease.lease_id,
                learner_token: job.token,
                results,
            });
            let left = self.outstanding.fetch_sub(n, Ordering::Relaxed).saturating_sub(n);
            // Results the learner does not take within the send patience are
            // lost; their lease comes back to its queue at the deadline.
            let sent = send(&self.outbox, &msg).and_then(|_| {
                send(&self.outbox, &work_request(job.worker, job.token, self.capacity.saturating_sub(left)))
            });
            match sent {
                Ok(Delivery::Dropped) => self.unheard_request.store(true, Ordering::Relaxed),
                Ok(Delivery::Delivered) => {}
                Err(e) => {
                    let _ = self.failed.send(e);
                    return;
                }
            }
        }
    }
}

/// `env`, its episodes first waiting out the worker's pause (`control`)
/// and taking `cost`'s extra time; `env` itself when there is neither.
fn gated(env: Box<dyn Env>, control: Option<Arc<Control>>, cost: EpisodeCost) -> Box<dyn Env> {
    if control.is_none() && cost == EpisodeCost::None {
        return env;
    }
    Box::new(Gated { inner: env, control, cost })
}

/// A built-in task behind the worker's gate: no episode starts while the
/// worker is paused (a drill for a robot run), and each takes the extra
/// time of [`EpisodeCost`]. Everything else is the task's own.
#[derive(Debug)]
struct Gated {
    inner: Box<dyn Env>,
    control: Option<Arc<Control>>,
    cost: EpisodeCost,
}

impl Env for Gated {
    fn task_id(&self) -> &str {
        self.inner.task_id()
    }

    fn context_bounds(&self) -> &BoxBounds {
        self.inner.context_bounds()
    }

    fn action_dim(&self) -> usize {
        self.inner.action_dim()
    }

    fn action_bounds(&self) -> Option<&BoxBounds> {
        self.inner.action_bounds()
    }

    fn diagnostic_names(&self) -> &'static [&'static str] {
        self.inner.diagnostic_names()
    }

    fn initial_exploration(&self) -> (Vec<f64>, Vec<f64>) {
        self.inner.initial_exploration()
    }

    fn rollout(&self, context: &[f64], action: &[f64]) -> Result<Outcome, EnvError> {
        if let Some(control) = &self.control {
            control.wait_running();
        }
        match self.cost {
            EpisodeCost::None => {}
            EpisodeCost::Spin(d) => {
                let start = Instant::now();
                while start.elapsed() < d {
                    std::hint::spin_loop();
                }
            }
            EpisodeCost::Sleep(d) => thread::sleep(d),
        }
        self.inner.rollout(context, action)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_costly_env_gives_the_same_outcomes_and_takes_its_time() {
        let plain = make_env("reaching").unwrap();
        let costly = gated(make_env("reaching").unwrap(), None, EpisodeCost::Spin(Duration::from_millis(2)));
        let (c, a) = ([1.0, 0.5], [0.01; 25]);
        let start = Instant::now();
        let got = costly.rollout(&c, &a).unwrap();
        assert!(start.elapsed() >= Duration::from_millis(2));
        let want = plain.rollout(&c, &a).unwrap();
        assert_eq!(got.reward.to_bits(), want.reward.to_bits());
        assert_eq!(costly.task_id(), "reaching");
        assert_eq!(costly.context_dim(), plain.context_dim());
        assert_eq!(costly.diagnostic_names(), plain.diagnostic_names());
    }

    #[test]
    fn a_hardware_worker_takes_one_episode_per_thread() {
        let mut options = Options::new("run", "toy");
        options.threads = 3;
        options.episodes_per_thread = 32;
        assert_eq!(options.capacity(), 96);
        options.hardware = true;
        assert_eq!(options.capacity(), 3, "each result leaves as soon as its episode ends");
    }

    #[test]
    fn exits_say_what_happened_and_map_to_codes() {
        use curio_proto::RefusalReason;
        let refusal = Exit::Refused(Refusal {
            run_id: "r".into(),
            reasons: vec![RefusalReason::TaskId { expected: "reaching".into(), actual: "toy".into() }],
        });
        assert_eq!(refusal.code(), 3);
        let text = refusal.to_string();
        assert!(
            text.contains("refused") && text.contains("\"reaching\"") && text.contains("\"toy\""),
            "{text}"
        );
        assert_eq!(Exit::RunFinished.code(), 0);
        assert_eq!(Exit::LearnerGone.code(), 1);
        assert_eq!(Exit::Quarantined("bad".into()).code(), 4);
    }

    /// A learner simulated inside a link: it welcomes the worker, leases it
    /// four episodes in two leases, and ends the run once both results came
    /// back, through the threads' own senders.
    struct MemoryLink {
        to_worker: std::collections::VecDeque<Message>,
        from_worker: Arc<Mutex<Vec<Message>>>,
        stage: u32,
    }

    #[derive(Clone)]
    struct MemorySender(Arc<Mutex<Vec<Message>>>);

    impl FrameSender for MemorySender {
        fn send(&self, frame: &[u8]) -> Result<Delivery, LinkError> {
            self.0.lock().unwrap().push(codec::decode_datagram(frame).unwrap());
            Ok(Delivery::Delivered)
        }
    }

    fn lease(id: u64) -> Lease {
        use curio_proto::{ActionMode, GaussianSnapshot, LeaseId, LeasePolicy, LeasedEpisode};
        Lease {
            lease_id: LeaseId(id),
            run_id: "memory".into(),
            seed: 3,
            trial: 0,
            iteration: 0,
            policies: vec![LeasePolicy::Inline(PolicySnapshot::Gaussian(GaussianSnapshot {
                mean: vec![0.1, -0.2, 0.3],
                chol: vec![0.4, 0.0, 0.0, 0.1, 0.3, 0.0, 0.0, 0.0, 0.2],
            }))],
            episodes: (0..2)
                .map(|k| LeasedEpisode {
                    episode: 2 * id + k,
                    context: vec![0.1 * k as f64, 0.2],
                    policy: 0,
                    mode: ActionMode::Sample,
                })
                .collect(),
            deadline_ms: 60_000,
        }
    }

    impl WorkerLink for MemoryLink {
        type Sender = MemorySender;

        fn recv(&mut self, _: Duration, on_frame: &mut dyn FnMut(&[u8])) -> Result<usize, LinkError> {
            let results = {
                let sent = self.from_worker.lock().unwrap();
                sent.iter().filter(|m| matches!(m, Message::Results(_))).count()
            };
            let hellos = self.from_worker.lock().unwrap().iter().any(|m| matches!(m, Message::Hello(_)));
            if self.stage == 0 && hellos {
                self.stage = 1;
                self.to_worker.push_back(Message::Welcome(curio_proto::Welcome {
                    run_id: "memory".into(),
                    worker_id: WorkerId(5),
                    accepted_capacity: 4,
                    learner_token: 99,
                }));
                self.to_worker.push_back(Message::Lease(lease(0)));
                self.to_worker.push_back(Message::Lease(lease(1)));
            } else if self.stage == 1 && results >= 2 {
                self.stage = 2;
                self.to_worker.push_back(Message::Shutdown(Shutdown { reason: ShutdownReason::RunFinished }));
            } else if self.to_worker.is_empty() {
                thread::sleep(Duration::from_millis(1));
            }
            let n = self.to_worker.len();
            for msg in self.to_worker.drain(..) {
                on_frame(&codec::encode(&msg));
            }
            Ok(n)
        }

        fn sender(&self) -> MemorySender {
            MemorySender(Arc::clone(&self.from_worker))
        }

        fn learner_alive(&mut self) -> Result<bool, LinkError> {
            Ok(true)
        }
    }

    #[test]
    fn a_session_runs_over_any_link_and_its_threads_send_their_results() {
        let from_worker = Arc::new(Mutex::new(Vec::new()));
        let link =
            MemoryLink { to_worker: Default::default(), from_worker: Arc::clone(&from_worker), stage: 0 };
        let mut options = Options::new("memory", "toy");
        options.threads = 2;
        options.episodes_per_thread = 2;
        options.join_timeout = Some(Duration::from_secs(30));
        options.log = false;
        let stop = AtomicBool::new(false);
        let exit = Session::new(&options).unwrap().run(link, &stop).unwrap();
        assert_eq!(exit, Exit::RunFinished);
        let sent = from_worker.lock().unwrap();
        let mut episodes: Vec<u64> = sent
            .iter()
            .filter_map(|m| match m {
                Message::Results(r) => {
                    assert_eq!((r.worker_id, r.learner_token), (WorkerId(5), 99));
                    Some(r.results.iter().map(|e| e.episode).collect::<Vec<_>>())
                }
                _ => None,
            })
            .flatten()
            .collect();
        episodes.sort_unstable();
        assert_eq!(episodes, [0, 1, 2, 3], "every leased episode came back once");
        let mut want = EpisodeRunner::new(make_env("toy").unwrap());
        let direct: Vec<_> =
            [lease(0), lease(1)].iter().flat_map(|l| want.run_lease_part(l, 0..2, &|_| None)).collect();
        let mut got: Vec<_> = sent
            .iter()
            .filter_map(|m| if let Message::Results(r) = m { Some(r.results.clone()) } else { None })
            .flatten()
            .collect();
        got.sort_by_key(|r| r.episode);
        assert_eq!(got, direct, "the same results as one runner gives");
    }

    /// A worker link over channels, with a learner played by the test
    /// thread: it can lose its learner and change its epoch at will.
    struct ChannelLink {
        from_learner: mpsc::Receiver<Vec<u8>>,
        to_learner: ChannelSender,
        alive: Arc<AtomicBool>,
        epoch: Arc<std::sync::atomic::AtomicU64>,
    }

    #[derive(Clone)]
    struct ChannelSender(mpsc::Sender<Message>);

    impl FrameSender for ChannelSender {
        fn send(&self, frame: &[u8]) -> Result<Delivery, LinkError> {
            let _ = self.0.send(codec::decode_datagram(frame).unwrap());
            Ok(Delivery::Delivered)
        }
    }

    impl WorkerLink for ChannelLink {
        type Sender = ChannelSender;

        fn recv(&mut self, timeout: Duration, on_frame: &mut dyn FnMut(&[u8])) -> Result<usize, LinkError> {
            let mut n = 0;
            if let Ok(frame) = self.from_learner.recv_timeout(timeout) {
                on_frame(&frame);
                n += 1;
                while let Ok(frame) = self.from_learner.try_recv() {
                    on_frame(&frame);
                    n += 1;
                }
            }
            Ok(n)
        }

        fn sender(&self) -> ChannelSender {
            self.to_learner.clone()
        }

        fn learner_alive(&mut self) -> Result<bool, LinkError> {
            Ok(self.alive.load(Ordering::Relaxed))
        }

        fn epoch(&self) -> u64 {
            self.epoch.load(Ordering::Relaxed)
        }
    }

    /// The learner's side of a [`ChannelLink`], and the worker's thread.
    struct Learner {
        to_worker: mpsc::Sender<Vec<u8>>,
        from_worker: mpsc::Receiver<Message>,
        alive: Arc<AtomicBool>,
        epoch: Arc<std::sync::atomic::AtomicU64>,
        /// Everything the worker sent, in order.
        seen: Vec<Message>,
        session: Option<thread::JoinHandle<Result<Exit, String>>>,
    }

    impl Learner {
        fn start(options: Options) -> Self {
            let (to_worker, from_learner) = mpsc::channel();
            let (tx, from_worker) = mpsc::channel();
            let alive = Arc::new(AtomicBool::new(true));
            let epoch = Arc::new(std::sync::atomic::AtomicU64::new(0));
            let link = ChannelLink {
                from_learner,
                to_learner: ChannelSender(tx),
                alive: Arc::clone(&alive),
                epoch: Arc::clone(&epoch),
            };
            let session = thread::spawn(move || {
                let stop = AtomicBool::new(false);
                Session::new(&options).unwrap().run(link, &stop).map_err(|e| e.to_string())
            });
            Self { to_worker, from_worker, alive, epoch, seen: Vec::new(), session: Some(session) }
        }

        fn send(&self, msg: Message) {
            self.to_worker.send(codec::encode(&msg)).unwrap();
        }

        /// Waits for the first message from now on that `wanted` accepts.
        fn expect(&mut self, what: &str, wanted: impl Fn(&Message) -> bool) -> Message {
            let deadline = Instant::now() + Duration::from_secs(30);
            loop {
                let left = deadline.saturating_duration_since(Instant::now());
                let msg = self
                    .from_worker
                    .recv_timeout(left)
                    .unwrap_or_else(|_| panic!("no {what} within 30 s; the worker sent {:?}", self.seen));
                self.seen.push(msg.clone());
                if wanted(&msg) {
                    return msg;
                }
            }
        }

        fn welcome(&mut self, id: u64, token: u64) {
            self.expect("hello", |m| matches!(m, Message::Hello(_)));
            self.send(Message::Welcome(curio_proto::Welcome {
                run_id: "memory".into(),
                worker_id: WorkerId(id),
                accepted_capacity: 4,
                learner_token: token,
            }));
            self.expect("work request", |m| {
                matches!(m, Message::WorkRequest(r) if (r.worker_id, r.learner_token) == (WorkerId(id), token))
            });
        }

        /// The results of `lease`, seen already or awaited.
        fn results(&mut self, lease: u64) -> Results {
            let of_lease = |m: &Message| matches!(m, Message::Results(r) if r.lease_id.0 == lease);
            let m = match self.seen.iter().find(|m| of_lease(m)) {
                Some(m) => m.clone(),
                None => self.expect("results", of_lease),
            };
            let Message::Results(r) = m else { unreachable!() };
            r
        }

        fn finish(mut self, reason: ShutdownReason) -> Exit {
            self.send(Message::Shutdown(Shutdown { reason }));
            self.session.take().unwrap().join().unwrap().unwrap()
        }
    }

    fn options(rejoin: bool) -> Options {
        let mut options = Options::new("memory", "toy");
        options.episodes_per_thread = 4;
        options.join_timeout = Some(Duration::from_secs(30));
        options.log = false;
        options.rejoin = rejoin;
        options
    }

    /// `lease(id)` with its policy published as `(trial 0, iteration)`.
    fn published_lease(id: u64, iteration: u32, deadline_ms: u64) -> (Lease, curio_proto::PolicyUpdate) {
        published_lease_of(id, iteration, deadline_ms, 1)
    }

    /// The same, published as `publication`.
    fn published_lease_of(
        id: u64,
        iteration: u32,
        deadline_ms: u64,
        publication: u64,
    ) -> (Lease, curio_proto::PolicyUpdate) {
        let mut l = lease(id);
        l.iteration = iteration;
        l.deadline_ms = deadline_ms;
        let LeasePolicy::Inline(snapshot) = l.policies[0].clone() else { unreachable!() };
        l.policies = vec![LeasePolicy::Published(PolicyId { trial: 0, iteration, index: 0, publication })];
        let update = curio_proto::PolicyUpdate {
            run_id: "memory".into(),
            trial: 0,
            iteration,
            publication,
            snapshots: vec![snapshot],
        };
        (l, update)
    }

    fn is_request(m: &Message, iteration: u32) -> bool {
        is_request_of(m, iteration, 1)
    }

    fn is_request_of(m: &Message, iteration: u32, publication: u64) -> bool {
        matches!(m, Message::PolicyRequest(r)
            if (r.worker_id, r.learner_token, r.trial, r.iteration, r.publication)
                == (WorkerId(5), 99, 0, iteration, publication))
    }

    #[test]
    fn a_pause_is_reported_at_once_and_no_episode_runs_until_it_ends() {
        use crate::exec::PauseSource;
        let control = Control::new();
        let mut o = options(false);
        o.control = Some(Arc::clone(&control));
        let mut learner = Learner::start(o);
        learner.welcome(5, 99);
        let asked = Instant::now();
        control.set(PauseSource::Signal, Some("paused by the operator".into()));
        let beat = learner
            .expect("a paused heartbeat", |m| matches!(m, Message::Heartbeat(h) if h.paused.is_some()));
        // At once, not with the next regular heartbeat (every 2 s).
        assert!(asked.elapsed() < Duration::from_secs(1), "{:?}", asked.elapsed());
        let Message::Heartbeat(beat) = beat else { unreachable!() };
        assert_eq!(beat.paused.as_deref(), Some("paused by the operator"));
        // A lease granted while paused waits: nothing comes back for a while
        // (a bounded look: an absence has no event to wait for).
        learner.send(Message::Lease(lease(1)));
        thread::sleep(Duration::from_millis(400));
        while let Ok(m) = learner.from_worker.try_recv() {
            assert!(!matches!(m, Message::Results(_)), "an episode ran while paused: {m:?}");
            learner.seen.push(m);
        }
        control.resume_operator();
        learner.expect("an unpaused heartbeat", |m| matches!(m, Message::Heartbeat(h) if h.paused.is_none()));
        assert_eq!(learner.results(1).results.len(), lease(1).episodes.len());
        assert_eq!(learner.finish(ShutdownReason::RunFinished), Exit::RunFinished);
    }

    #[test]
    fn a_program_given_up_on_ends_the_session_with_exit_code_5() {
        let control = Control::new();
        let mut o = options(false);
        o.control = Some(Arc::clone(&control));
        let mut learner = Learner::start(o);
        learner.welcome(5, 99);
        control.fail("the environment program failed 5 times within 60 s, giving up".into());
        learner.expect(
            "the worker leaving",
            |m| matches!(m, Message::Shutdown(s) if s.reason == ShutdownReason::WorkerLeaving),
        );
        let exit = learner.session.take().unwrap().join().unwrap().unwrap();
        assert_eq!(exit.code(), 5);
        assert!(exit.to_string().contains("failed 5 times"), "{exit}");
    }

    #[test]
    fn a_published_lease_waits_for_its_update_and_gives_the_inline_results() {
        let mut learner = Learner::start(options(false));
        learner.welcome(5, 99);
        let (leased, update) = published_lease(1, 0, 60_000);
        learner.send(Message::Lease(leased.clone()));
        learner.expect("a policy request", |m| is_request(m, 0));
        let asked = Instant::now();
        learner.expect("the request again", |m| is_request(m, 0));
        assert!(asked.elapsed() >= Duration::from_millis(300), "asked again after about 500 ms");
        assert!(
            !learner.seen.iter().any(|m| matches!(m, Message::Results(_))),
            "nothing ran without its policy"
        );
        learner.send(Message::PolicyUpdate(update));
        let got = learner.results(1);
        assert_eq!((got.worker_id, got.learner_token), (WorkerId(5), 99));
        let want = EpisodeRunner::new(make_env("toy").unwrap()).run_lease_part(&lease(1), 0..2, &|_| None);
        assert_eq!(got.results, want, "the results of the inline lease");

        // A later lease of the same update runs at once.
        let (again, _) = published_lease(2, 0, 60_000);
        learner.send(Message::Lease(again));
        learner.results(2);

        // Another update of the same trial and iteration (the evaluation
        // round's, or another learner's) is another publication: a lease
        // naming it never runs on the snapshot kept from the first.
        let (other, mut other_update) = published_lease_of(4, 0, 60_000, 2);
        let PolicySnapshot::Gaussian(g) = &mut other_update.snapshots[0] else { unreachable!() };
        g.mean.iter_mut().for_each(|m| *m += 0.25);
        learner.send(Message::Lease(other.clone()));
        learner.expect("a request for the other publication", |m| is_request_of(m, 0, 2));
        assert!(!learner.seen.iter().any(|m| matches!(m, Message::Results(r) if r.lease_id.0 == 4)));
        let mut inline = other.clone();
        inline.policies = vec![LeasePolicy::Inline(other_update.snapshots[0].clone())];
        learner.send(Message::PolicyUpdate(other_update));
        let got = learner.results(4);
        let want = EpisodeRunner::new(make_env("toy").unwrap()).run_lease_part(&inline, 0..2, &|_| None);
        assert_eq!(got.results, want, "the results of the other publication's snapshot");

        // A lease whose update never comes is dropped at its deadline, its
        // room offered again, and nothing reported for it.
        let (doomed, _) = published_lease(3, 1, 300);
        let sent = Instant::now();
        learner.send(Message::Lease(doomed));
        learner.expect("a policy request", |m| is_request(m, 1));
        learner.expect("the room offered again", |m| {
            matches!(m, Message::WorkRequest(r) if r.max_episodes == 4)
                && sent.elapsed() >= Duration::from_millis(300)
        });
        assert!(!learner.seen.iter().any(|m| matches!(m, Message::Results(r) if r.lease_id.0 == 3)));
        // Its update arriving late runs nothing.
        let (_, late) = published_lease(3, 1, 300);
        learner.send(Message::PolicyUpdate(late));
        assert_eq!(learner.finish(ShutdownReason::RunFinished), Exit::RunFinished);
    }

    #[test]
    fn with_rejoin_a_lost_learner_is_waited_for_and_its_successor_joined() {
        let mut learner = Learner::start(options(true));
        learner.welcome(5, 99);
        // The learner's process is gone: the worker says hello again.
        learner.alive.store(false, Ordering::Relaxed);
        learner.expect("a new hello", |m| matches!(m, Message::Hello(_)));
        learner.alive.store(true, Ordering::Relaxed);
        learner.send(Message::Welcome(curio_proto::Welcome {
            run_id: "memory".into(),
            worker_id: WorkerId(6),
            accepted_capacity: 4,
            learner_token: 100,
        }));
        learner.expect(
            "a work request to the new learner",
            |m| matches!(m, Message::WorkRequest(r) if (r.worker_id, r.learner_token) == (WorkerId(6), 100)),
        );
        learner.send(Message::Lease(lease(1)));
        let got = learner.results(1);
        assert_eq!((got.worker_id, got.learner_token), (WorkerId(6), 100));
        // A learner that stops is waited for too.
        learner.send(Message::Shutdown(Shutdown { reason: ShutdownReason::LearnerStopping }));
        learner.welcome(7, 101);
        let (published, _) = published_lease(2, 0, 60_000);
        learner.send(Message::Lease(published));
        learner.expect("a request of the new worker", |m| {
            matches!(m, Message::PolicyRequest(r) if (r.worker_id, r.learner_token) == (WorkerId(7), 101))
        });
        assert_eq!(learner.finish(ShutdownReason::RunFinished), Exit::RunFinished);

        // Without rejoin, either ends the session.
        let mut learner = Learner::start(options(false));
        learner.welcome(5, 99);
        assert_eq!(learner.finish(ShutdownReason::LearnerStopping), Exit::LearnerStopping);
        let mut learner = Learner::start(options(false));
        learner.welcome(5, 99);
        learner.alive.store(false, Ordering::Relaxed);
        assert_eq!(learner.session.take().unwrap().join().unwrap().unwrap(), Exit::LearnerGone);
    }

    #[test]
    fn an_epoch_change_makes_a_welcomed_worker_say_hello_again() {
        let mut options = options(false);
        options.cost = EpisodeCost::Sleep(Duration::from_millis(200));
        let mut learner = Learner::start(options);
        learner.welcome(5, 99);
        learner.send(Message::Lease(lease(1)));
        // While the lease runs, the link reopens its session.
        learner.epoch.store(1, Ordering::Relaxed);
        learner.welcome(8, 123);
        // The episodes leased before report with the old welcome.
        let got = learner.results(1);
        assert_eq!((got.worker_id, got.learner_token), (WorkerId(5), 99));
        // The same welcome again (a learner that still knew the worker)
        // changes nothing.
        learner.epoch.store(2, Ordering::Relaxed);
        learner.welcome(8, 123);
        // A learner that now refuses the worker ends it.
        learner.epoch.store(3, Ordering::Relaxed);
        learner.expect("a hello", |m| matches!(m, Message::Hello(_)));
        let reasons = vec![curio_proto::RefusalReason::Other("the run is full".into())];
        learner.send(Message::Refusal(Refusal { run_id: "memory".into(), reasons }));
        let exit = learner.session.take().unwrap().join().unwrap().unwrap();
        assert!(matches!(exit, Exit::Refused(_)), "{exit:?}");
    }
}
