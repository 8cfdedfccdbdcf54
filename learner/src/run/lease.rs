//! The learner's lease pool: which worker runs which episode of a round.
//!
//! The pool driver of remote transports
//! ([`PoolDispatch`](super::pool::PoolDispatch)) receives messages from
//! workers over a link, calls the pool, and sends back what the pool
//! returns. The pool
//! itself is a synchronous state machine: no I/O, no threads and no clock
//! (the caller passes `now_ms`, any monotonic milliseconds), so that tests
//! drive every interleaving.
//!
//! A round is one [`EpisodeBatch`]. Its episodes wait in a queue ordered by
//! `(trial, episode)`; a worker that asks for work ([`LeasePool::request`])
//! is granted the lowest queued episodes, one [`Lease`] per trial and
//! iteration, up to its free capacity. A lease that passes its deadline
//! ([`LeasePool::expire`]), or whose worker leaves, dies or is quarantined,
//! gives its unfinished episodes back to the queue at once.
//!
//! # Decisions
//!
//! **Why results can come from anywhere.** A worker's result depends only on
//! the episode's spec, its policy and the run's seed (design §4), so two
//! workers that run the same episode send the same bits. Hence:
//! - *Duplicates*: the first acceptable result of an episode wins and later
//!   copies are dropped; which copy wins cannot change the round's results.
//! - *Late results*: a result for a lease that has expired or been revoked
//!   (its worker left or was declared dead) is still accepted from the
//!   worker the lease was granted to, if the episode has no result yet; the
//!   episode is then taken off the queue (or the newer lease's copy becomes a
//!   duplicate). Throwing a correct result away would only cost time.
//! - *Stale results*: results for a lease of an earlier round, for a lease
//!   the pool never granted, for a lease whose episodes all have results,
//!   with another learner's token ([`LeaseSettings::learner_token`]), or
//!   from an unknown or quarantined worker are dropped without penalty.
//!
//! **Which results are rejected (and their episode re-queued).** A result is
//! rejected, counted against its worker, and its episode given back to the
//! queue if the worker still held it, when:
//! - the message's [`Results::worker_id`] is not the sender, or the sender
//!   does not hold the lease;
//! - it names an episode that is not in the lease (other trial, iteration or
//!   index);
//! - it breaks the result's shape: an action of another length than the
//!   task's action dimension (failures may carry no action), a non-finite
//!   action, reward or diagnostic, more than [`MAX_DIAGNOSTICS`] diagnostics
//!   or a failure text over [`MAX_TEXT_LEN`] bytes;
//! - it claims [`EpisodeFailure::UnknownPolicy`]: every lease carries the
//!   policies its episodes name or names a published update, which a
//!   worker that lacks it asks for and waits for, so only a broken worker
//!   says that.
//!
//! **Which failures are results.** [`EpisodeFailure::Sampling`],
//! [`EpisodeFailure::Environment`] and [`EpisodeFailure::NonFinite`] (the
//! task returned a NaN or infinite reward or diagnostic) with a well-formed
//! action are accepted as the episode's result: all are deterministic
//! functions of the spec (the sampler and the simulators are pure),
//! in-process dispatch reports the same failure (the worker's
//! `EpisodeRunner` makes it, whatever the transport), and the loop excludes
//! such episodes from the update. Re-queueing them would fail again on every
//! worker, forever. A non-finite number inside a successful outcome is a
//! malformed result instead: no honest worker sends one. A worker on
//! hardware that sees a transient fault retries on its side before reporting.
//!
//! **Bad workers.** Every rejected result counts against its worker; a
//! worker with more than [`LeaseSettings::bad_results_before_quarantine`]
//! is quarantined: its open leases go back to the queue, it is granted
//! nothing more, its later results are dropped, and
//! [`LeasePool::quarantine_reason`] says why (for the log line and the
//! [`ShutdownReason::Quarantined`](curio_proto::ShutdownReason) message).
//! Results it sent before are kept: each was checked on its own. Expiry is
//! not a fault: a slow worker is only relieved of its episodes.
//!
//! **Stalled workers.** A worker that lets a lease pass its deadline is
//! a *suspect*: its unfinished episodes go back to the queue
//! ([`LeasePool::expire`] says which worker, once per suspicion, for the
//! log) and it is granted nothing until something arrives from it (results,
//! a work request, a heartbeat: the transport calls
//! [`LeasePool::heard_from`] for every message). A worker that hangs (a
//! stopped process, a wedged simulator) so costs one lease deadline per
//! hang, not one per lease it would otherwise keep being granted. Deadlines
//! adapt to what leases take: a lease granted now is due after
//! `deadline_multiple` × the 95th percentile of the last 128 fully reported
//! leases' durations (grant to last result), at least
//! `min_lease_deadline_ms` and at most `lease_deadline_ms`, the configured
//! maximum, which also applies until a first lease has been reported. A
//! lease granted earlier with a longer deadline is due at the shorter one.
//! With the defaults a built-in task's hung worker costs about a second.
//! A slow but live worker loses nothing but time: it is heard from with its
//! late results or its next heartbeat, and those results still count.
//!
//! **Hardware workers.** A worker whose hello says `hardware: true` runs
//! episodes that cost physical work (a robot's seconds, its wear), so its
//! leases are never handed to another worker while it lives. Its lease is
//! due after its declared `episode_ms` × the lease's episodes plus
//! [`LeaseSettings::hardware_margin_ms`]
//! ([`LeaseSettings::hardware_episode_ms`] per episode when it declared
//! none), never after the adaptive deadline, and every message from it
//! ([`LeasePool::alive`], heartbeats included, paused or not) pushes that
//! allowance forward from the moment it arrived. It loses its leases as
//! any worker does when it leaves, when the transport finds it gone, or
//! when it falls silent for a whole allowance. Only leased episodes are
//! protected: episodes still queued go to whichever worker asks, simulator
//! or robot, so a mixed pool is never slowed to the robot's pace for the
//! episodes it has not taken. A hardware lease's duration is not added to
//! those the adaptive deadline is computed from.
//!
//! **Paused workers.** A heartbeat with `paused: Some(reason)` (an operator
//! paused the worker, or its program asks for the operator) pauses the
//! worker ([`LeasePool::heartbeat`]): it is granted nothing, keeps its
//! leases, which its heartbeats keep alive as a hardware worker's (a paused
//! simulator's for [`LeaseSettings::lease_deadline_ms`] or
//! [`LeaseSettings::hardware_margin_ms`] after each, whichever is longer), and is
//! neither gone nor a suspect; the round waits for it. When a paused
//! simulator resumes, its leases start their clocks again.
//!
//! **Where policies travel.** By default a lease carries the snapshots its
//! episodes name, each once ([`LeasePolicy::Inline`]). Leases cover one
//! trial's iteration, so a REPS lease carries one snapshot whatever its
//! size, and a LocalREPS lease one per episode, which is what the episode
//! needs anyway. Inline leases are self-contained: a re-leased episode
//! needs no earlier [`PolicyUpdate`] to reach its new worker. With
//! [`LeaseSettings::publish_policies`] (a link that reaches every worker
//! with one frame), [`LeasePool::start_round`] builds one [`PolicyUpdate`]
//! per `(trial, iteration)` of the batch, holding the distinct batch
//! policies its episodes name in ascending batch index, and leases name
//! them by [`PolicyId`] ([`LeasePolicy::Published`]): the transport
//! publishes each update once and answers a worker's
//! [`PolicyRequest`](curio_proto::PolicyRequest) with it, and leases carry
//! only episode indices and contexts. What a worker computes is the same
//! either way.
//!
//! **Ordering.** The queue hands out the lowest `(trial, episode)` first,
//! and [`LeasePool::take_results`] orders results by `(trial, episode)`,
//! the order the loop reduces them in; which worker ran what never shows.
//!
//! **Rounds.** Workers and their standing outlive a round:
//! [`LeasePool::start_round`] installs the next batch once the current one
//! is complete and its results taken. Lease ids are unique within the pool's
//! life, so a lease of an earlier round can never be mistaken for a current
//! one.
//!
//! **Unknown policies in the batch.** An episode whose spec names a policy
//! the batch does not have cannot be leased; the pool records
//! [`EpisodeFailure::UnknownPolicy`] for it at once, exactly what a worker
//! running the batch in process reports.

use std::collections::{BTreeMap, BTreeSet, VecDeque};

use curio_proto::bounds::BoxBounds;
use curio_proto::codec::limits::{MAX_DIAGNOSTICS, MAX_EPISODES, MAX_NAME_LEN, MAX_TEXT_LEN};
use curio_proto::wire::version::{MIN_SUPPORTED, PROTOCOL_VERSION};
use curio_proto::{
    EpisodeBatch, EpisodeFailure, EpisodeResult, EpisodeSpec, Hello, Lease, LeaseId, LeasePolicy,
    LeasedEpisode, PolicyId, PolicySnapshot, PolicyUpdate, Refusal, RefusalReason, Results, TaskSpec,
    Welcome, WorkerId,
};
use curio_worker::Env;

/// An episode's place in the round's order: `(trial, episode)`.
type Key = (u32, u64);

/// How the pool leases episodes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LeaseSettings {
    /// The run's id, written into welcomes, refusals and leases. Default
    /// `"curio"`; a transport sets the id it publishes the run under.
    pub run_id: String,
    /// The longest a worker has to report a lease before its unfinished
    /// episodes go to another worker, in milliseconds, at least 1. Default
    /// 30 000: a built-in episode takes microseconds (BENCHMARKS.md), so
    /// even a full lease on a loaded host finishes far sooner and is not
    /// mistaken for a lost one; raise it for slow simulators (a hardware
    /// worker's leases follow its declared episode time instead, module
    /// docs, "Hardware workers"). Once leases have been reported, the deadline adapts
    /// to them and is usually far shorter (module docs, "Stalled workers").
    pub lease_deadline_ms: u64,
    /// The shortest adaptive deadline, in milliseconds, at least 1.
    /// Default 1000: far above a built-in task's lease on a busy host, and
    /// what a hung worker costs a round.
    pub min_lease_deadline_ms: u64,
    /// The adaptive deadline is this multiple of the 95th percentile of
    /// recently observed lease durations, from 1 to 1000. Default 4.
    pub deadline_multiple: u32,
    /// Most episodes one worker holds at once, and so in one request or
    /// lease, from 1 to [`MAX_EPISODES`]: the capacity a worker is accepted
    /// with is capped at this. Default 64: large enough that a worker's
    /// announced capacity usually sizes its leases, small enough to bound
    /// the work lost when a worker dies and to keep a LocalREPS lease (a
    /// snapshot per episode) to a few hundred kilobytes.
    pub max_episodes_per_lease: u32,
    /// This learner instance's token, written into every welcome; results
    /// that carry another are stale (they are another learner's). Default
    /// 0; a transport draws a random one.
    pub learner_token: u64,
    /// How many bad results a worker may send; one more quarantines it.
    /// Default 3: a glitch or two is tolerated, a broken worker is cut off
    /// after a handful of wasted episodes. 0 quarantines at the first.
    pub bad_results_before_quarantine: u32,
    /// Publish each round's policies once per trial's iteration
    /// ([`LeasePool::policy_updates`]) and let leases name them
    /// ([`LeasePolicy::Published`]) instead of carrying them. Default
    /// false: leases carry their snapshots inline (module docs, "Where
    /// policies travel"). A transport whose link reaches every worker with
    /// one frame turns it on.
    pub publish_policies: bool,
    /// How many workers must be active before the pool driver starts its
    /// first round. Default 0: start at once (a round waits for workers
    /// anyway). Read by the driver, not the pool.
    pub min_workers: u16,
    /// What a hardware worker's lease allows beyond its episodes' declared
    /// time, in milliseconds, at least 1. Default 10 000: five of a worker's
    /// two-second heartbeats, so a live worker is never cut off by a late
    /// frame (module docs, "Hardware workers").
    pub hardware_margin_ms: u64,
    /// The time a hardware worker's episode is allowed when its hello
    /// declares none (`episode_ms` 0), in milliseconds, at least 1. Default
    /// 60 000: a robot's episode takes seconds; a worker that lives keeps
    /// its lease with its heartbeats anyway.
    pub hardware_episode_ms: u64,
}

impl Default for LeaseSettings {
    fn default() -> Self {
        Self {
            run_id: "curio".to_owned(),
            learner_token: 0,
            lease_deadline_ms: 30_000,
            min_lease_deadline_ms: 1000,
            deadline_multiple: 4,
            max_episodes_per_lease: 64,
            bad_results_before_quarantine: 3,
            publish_policies: false,
            min_workers: 0,
            hardware_margin_ms: 10_000,
            hardware_episode_ms: 60_000,
        }
    }
}

impl LeaseSettings {
    /// Checks every field.
    ///
    /// # Errors
    /// [`LeaseError::Setting`] naming the first bad field.
    pub fn validate(&self) -> Result<(), LeaseError> {
        let within = |field: &'static str, value: u64, min: u64, max: u64| {
            if (min..=max).contains(&value) {
                Ok(())
            } else {
                Err(LeaseError::Setting { field, value, min, max })
            }
        };
        within("run_id length", self.run_id.len() as u64, 1, MAX_NAME_LEN as u64)?;
        within("lease_deadline_ms", self.lease_deadline_ms, 1, u64::MAX)?;
        within("min_lease_deadline_ms", self.min_lease_deadline_ms, 1, u64::MAX)?;
        within("deadline_multiple", self.deadline_multiple.into(), 1, 1000)?;
        within("hardware_margin_ms", self.hardware_margin_ms, 1, u64::MAX)?;
        within("hardware_episode_ms", self.hardware_episode_ms, 1, u64::MAX)?;
        within("max_episodes_per_lease", self.max_episodes_per_lease.into(), 1, MAX_EPISODES as u64)
    }
}

/// What the run's workers must run: checked against every [`Hello`].
#[derive(Clone, Debug, PartialEq)]
pub struct TaskShape {
    /// The task id, e.g. `"reaching"`.
    pub task_id: String,
    /// Context dimension.
    pub context_dim: u32,
    /// Action dimension.
    pub action_dim: u32,
    /// The context box; a worker's must equal it bit for bit.
    pub context_box: BoxBounds,
    /// The action bounds, if any; a worker's must equal them bit for bit.
    pub action_bounds: Option<BoxBounds>,
}

impl From<&TaskSpec> for TaskShape {
    /// The shape of a task described as data: what a transport checks
    /// workers against without running, or linking, the task.
    fn from(spec: &TaskSpec) -> Self {
        Self {
            task_id: spec.task_id.clone(),
            context_dim: spec.context_dim() as u32,
            action_dim: spec.action_dim,
            context_box: spec.context_box.clone(),
            action_bounds: spec.action_bounds.clone(),
        }
    }
}

impl TaskShape {
    /// The shape of `env`.
    #[must_use]
    pub fn of(env: &dyn Env) -> Self {
        Self {
            task_id: env.task_id().to_owned(),
            context_dim: env.context_dim() as u32,
            action_dim: env.action_dim() as u32,
            context_box: env.context_bounds().clone(),
            action_bounds: env.action_bounds().cloned(),
        }
    }
}

/// Whether two boxes are the same, bit for bit.
fn same_box(a: &BoxBounds, b: &BoxBounds) -> bool {
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    bits(a.low()) == bits(b.low()) && bits(a.high()) == bits(b.high())
}

/// A box as text for a refusal, `[l0, h0] × [l1, h1] …` (`none` for no
/// box), cut to what a refusal may carry.
fn describe_box(b: Option<&BoxBounds>) -> String {
    let Some(b) = b else { return "none".to_owned() };
    let text =
        b.low().iter().zip(b.high()).map(|(l, h)| format!("[{l}, {h}]")).collect::<Vec<_>>().join(" × ");
    truncated(&text, MAX_TEXT_LEN)
}

/// Why the pool cannot be built or advanced.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum LeaseError {
    /// A setting is out of range.
    #[error("lease setting {field} is {value}, it must lie in {min}..={max}")]
    Setting {
        /// Which setting.
        field: &'static str,
        /// Its value.
        value: u64,
        /// Smallest accepted.
        min: u64,
        /// Largest accepted.
        max: u64,
    },
    /// Two episodes of the batch share a trial and index.
    #[error(
        "the batch holds episode {episode} of trial {trial} twice; give every episode of a trial its own index"
    )]
    DuplicateEpisode {
        /// Trial.
        trial: u32,
        /// Episode index.
        episode: u64,
    },
    /// The round still has episodes without results.
    #[error(
        "the round is not complete: {complete} of {total} episodes have results; keep serving workers until it is"
    )]
    Incomplete {
        /// Episodes with a result.
        complete: usize,
        /// Episodes of the round.
        total: usize,
    },
}

/// Why one result was rejected.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum RejectReason {
    /// The message claims to come from another worker than its sender.
    #[error("the results claim to come from worker {claimed}, they came from another")]
    WrongSender {
        /// The id in the message.
        claimed: u64,
    },
    /// The sender does not hold the lease.
    #[error("lease is held by worker {holder}, not by the sender")]
    NotHolder {
        /// The lease's worker.
        holder: u64,
    },
    /// The episode is not one of the lease's.
    #[error("the lease has no such episode")]
    NotInLease,
    /// The action has the wrong length.
    #[error("the action has {got} entries, the task's action dimension is {expected}")]
    ActionLength {
        /// The task's action dimension (or 0 for a failure).
        expected: usize,
        /// What the result carries.
        got: usize,
    },
    /// A number is NaN or infinite.
    #[error("the {field} is not finite")]
    NonFinite {
        /// `"action"`, `"reward"` or `"diagnostics"`.
        field: &'static str,
    },
    /// Too many diagnostics.
    #[error("the result has {got} diagnostics, at most {max} are accepted")]
    Diagnostics {
        /// How many.
        got: usize,
        /// [`MAX_DIAGNOSTICS`].
        max: usize,
    },
    /// The failure message is too long.
    #[error("the failure message is {len} bytes long, at most {max} are accepted")]
    FailureText {
        /// Its length.
        len: usize,
        /// [`MAX_TEXT_LEN`].
        max: usize,
    },
    /// The worker claims a policy is missing that the lease carried.
    #[error("the worker reports policy {0} missing, but the lease carried every policy it names")]
    UnknownPolicy(u32),
}

/// One rejected result.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Rejected {
    /// The result's trial.
    pub trial: u32,
    /// The result's iteration.
    pub iteration: u32,
    /// The result's episode index.
    pub episode: u64,
    /// Why.
    pub reason: RejectReason,
}

/// What became of a [`Results`] message.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ResultsOutcome {
    /// Results recorded as their episode's result.
    pub accepted: usize,
    /// Acceptable results of episodes that already had one, dropped.
    pub duplicates: usize,
    /// Results the pool has no use for (see the module docs), dropped
    /// without penalty.
    pub stale: usize,
    /// Results refused, with the reasons; each counts against the worker.
    pub rejected: Vec<Rejected>,
    /// Set when this message got the worker quarantined: the reason.
    pub quarantined: Option<String>,
}

/// Counters for log lines and progress bars. Episode counts are of the
/// current round; the others add up over the pool's life.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PoolProgress {
    /// Episodes of the round.
    pub episodes: usize,
    /// Of which have a result.
    pub complete: usize,
    /// Of which wait in the queue.
    pub queued: usize,
    /// Of which are out in an active lease.
    pub leased: usize,
    /// Active leases.
    pub active_leases: usize,
    /// Workers that may be granted work.
    pub workers: usize,
    /// Quarantined workers.
    pub quarantined: usize,
    /// Workers suspected of hanging: they let a lease pass its deadline
    /// and have not been heard from since.
    pub suspected: usize,
    /// Workers that said they are paused (they keep their leases).
    pub paused: usize,
    /// Leases granted.
    pub leases_granted: u64,
    /// Leases that passed their deadline with unfinished episodes.
    pub leases_expired: u64,
    /// Leases taken back because their worker left, died or was quarantined.
    pub leases_revoked: u64,
    /// Episodes given back to the queue (expiry, revocation, rejection).
    pub requeued: u64,
    /// Results accepted.
    pub accepted: u64,
    /// Duplicate results dropped.
    pub duplicates: u64,
    /// Stale results dropped.
    pub stale: u64,
    /// Results rejected.
    pub rejected: u64,
}

#[derive(Clone, Debug, PartialEq, Eq)]
enum WorkerState {
    Active,
    Left,
    Dead,
    Quarantined(String),
}

#[derive(Debug)]
struct Worker {
    name: String,
    action_dim: usize,
    capacity: u32,
    bad: u32,
    state: WorkerState,
    /// Let a lease pass its deadline and sent nothing since: granted
    /// nothing until it does.
    suspect: bool,
    /// Its episodes are precious: its leases are never taken back while it
    /// lives (module docs, "Hardware workers").
    hardware: bool,
    /// The longest one of its episodes may take, as its hello declared (0:
    /// not declared).
    episode_ms: u64,
    /// Why it is paused and since when, while it is.
    paused: Option<(String, u64)>,
}

impl Worker {
    /// Whether its leases are kept alive by what arrives from it rather than
    /// by the adaptive deadline: it runs hardware or it is paused.
    fn protected(&self) -> bool {
        self.hardware || self.paused.is_some()
    }
}

#[derive(Debug)]
struct LeaseRecord {
    worker: WorkerId,
    trial: u32,
    iteration: u32,
    /// Positions in the batch of every episode granted, ascending.
    members: Vec<usize>,
    /// Of those, the ones this lease still holds (no result yet, not
    /// re-queued). Empty once the lease is closed.
    pending: BTreeSet<usize>,
    /// `Some(deadline)` while the lease is active: the one the lease was
    /// granted with (an adaptive deadline that shrinks later applies too,
    /// unless its worker is protected), or later if its worker was heard
    /// from while protected.
    deadline_at: Option<u64>,
    /// When it was granted (or its worker resumed from a pause).
    granted_at: u64,
    /// The deadline it was granted with, in milliseconds after the grant.
    granted_ms: u64,
    /// Positions its worker has reported (accepted or duplicate).
    reported: BTreeSet<usize>,
    /// Whether its duration has been recorded.
    observed: bool,
}

/// What a heartbeat changed, as [`LeasePool::heartbeat`] reports it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum PauseChange {
    /// The worker paused (or paused for another reason).
    Paused {
        /// Why, as the worker says it.
        reason: String,
    },
    /// The worker resumed.
    Resumed {
        /// Why it was paused.
        reason: String,
        /// How long it was paused, in the pool's milliseconds.
        paused_ms: u64,
    },
}

/// A lease that passed its deadline, as [`LeasePool::expire`] reports it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Expired {
    /// The lease.
    pub lease: LeaseId,
    /// Its worker.
    pub worker: WorkerId,
    /// The deadline it passed, in milliseconds after its grant.
    pub deadline_ms: u64,
    /// Whether this expiry made the worker a suspect (it was not one).
    pub newly_suspected: bool,
}

/// How many lease durations the adaptive deadline looks at.
const DURATION_WINDOW: usize = 128;

#[derive(Debug)]
struct Round {
    batch: EpisodeBatch,
    /// Every episode's position in the batch, in result order.
    index: BTreeMap<Key, usize>,
    results: Vec<Option<EpisodeResult>>,
    complete: usize,
    queue: BTreeSet<Key>,
    /// The active lease that holds each episode, if any.
    holder: Vec<Option<LeaseId>>,
    leases: BTreeMap<LeaseId, LeaseRecord>,
    /// The round's policy updates when policies are published, one per
    /// `(trial, iteration)` in ascending order; empty otherwise.
    updates: Vec<PolicyUpdate>,
    /// For each `(trial, iteration)` of the round (published or not): its
    /// update's position in `updates` (when published) and each batch
    /// policy's position in that update, ascending batch index.
    groups: BTreeMap<(u32, u32), Vec<u32>>,
    publish: bool,
    /// The publication number of this round's updates.
    publication: u64,
}

impl Round {
    fn new(batch: EpisodeBatch, run_id: &str, publish: bool, publication: u64) -> Result<Self, LeaseError> {
        let n = batch.episodes.len();
        let mut index = BTreeMap::new();
        let mut results = vec![None; n];
        let mut complete = 0;
        let mut queue = BTreeSet::new();
        for (pos, spec) in batch.episodes.iter().enumerate() {
            let key = (spec.trial, spec.episode);
            if index.insert(key, pos).is_some() {
                return Err(LeaseError::DuplicateEpisode { trial: spec.trial, episode: spec.episode });
            }
            if (spec.policy as usize) < batch.policies.len() {
                queue.insert(key);
            } else {
                results[pos] = Some(EpisodeResult {
                    trial: spec.trial,
                    iteration: spec.iteration,
                    episode: spec.episode,
                    action: Vec::new(),
                    outcome: Err(EpisodeFailure::UnknownPolicy(spec.policy)),
                });
                complete += 1;
            }
        }
        // The distinct batch policies each (trial, iteration) leases, in
        // ascending batch index (episodes with an unknown policy are never
        // leased).
        let mut groups: BTreeMap<(u32, u32), Vec<u32>> = BTreeMap::new();
        for spec in &batch.episodes {
            let used = groups.entry((spec.trial, spec.iteration)).or_default();
            if (spec.policy as usize) < batch.policies.len() {
                used.push(spec.policy);
            }
        }
        for used in groups.values_mut() {
            used.sort_unstable();
            used.dedup();
        }
        let updates = if publish {
            groups
                .iter()
                .filter(|(_, used)| !used.is_empty())
                .map(|(&(trial, iteration), used)| PolicyUpdate {
                    run_id: run_id.to_owned(),
                    trial,
                    iteration,
                    publication,
                    snapshots: used.iter().map(|&p| batch.policies[p as usize].clone()).collect(),
                })
                .collect()
        } else {
            Vec::new()
        };
        Ok(Self {
            batch,
            index,
            results,
            complete,
            queue,
            holder: vec![None; n],
            leases: BTreeMap::new(),
            updates,
            groups,
            publish,
            publication,
        })
    }

    /// How a lease of `(trial, iteration)` names batch policy `policy`.
    fn lease_policy(&self, trial: u32, iteration: u32, policy: u32) -> LeasePolicy {
        let published = if self.publish {
            self.groups.get(&(trial, iteration)).and_then(|used| used.binary_search(&policy).ok()).map(
                |index| PolicyId { trial, iteration, index: index as u32, publication: self.publication },
            )
        } else {
            None
        };
        match published {
            Some(id) => LeasePolicy::Published(id),
            None => LeasePolicy::Inline(self.batch.policies[policy as usize].clone()),
        }
    }

    fn key(&self, pos: usize) -> Key {
        let spec = &self.batch.episodes[pos];
        (spec.trial, spec.episode)
    }

    /// Gives the lease's pending episodes back to the queue and closes it.
    fn close(&mut self, id: LeaseId, requeued: &mut u64) {
        let Some(lease) = self.leases.get_mut(&id) else { return };
        lease.deadline_at = None;
        let pending = std::mem::take(&mut lease.pending);
        for pos in pending {
            self.holder[pos] = None;
            let spec = &self.batch.episodes[pos];
            self.queue.insert((spec.trial, spec.episode));
            *requeued += 1;
        }
    }

    /// Removes `pos` from the lease that holds it; closes that lease if it
    /// holds nothing more.
    fn release(&mut self, pos: usize) {
        if let Some(id) = self.holder[pos].take()
            && let Some(lease) = self.leases.get_mut(&id)
        {
            lease.pending.remove(&pos);
            if lease.pending.is_empty() {
                lease.deadline_at = None;
            }
        }
    }
}

/// The lease pool of a run: its workers and the current round's episodes.
/// See the module docs for what it decides and why.
#[derive(Debug)]
pub struct LeasePool {
    settings: LeaseSettings,
    workers: BTreeMap<WorkerId, Worker>,
    next_worker: u64,
    next_lease: u64,
    round: Round,
    counters: PoolProgress,
    /// Durations of the most recent fully reported leases, oldest first.
    durations: VecDeque<u64>,
    /// Rounds started after the first: the first round's updates are
    /// publication `learner_token`, the next `learner_token + 1`, and so on.
    rounds_started: u64,
}

impl LeasePool {
    /// A pool whose first round is `batch`.
    ///
    /// # Errors
    /// [`LeaseError::Setting`] for bad settings,
    /// [`LeaseError::DuplicateEpisode`] if two episodes share
    /// `(trial, episode)`.
    pub fn new(batch: EpisodeBatch, settings: LeaseSettings) -> Result<Self, LeaseError> {
        settings.validate()?;
        let round = Round::new(batch, &settings.run_id, settings.publish_policies, settings.learner_token)?;
        let pool = Self {
            settings,
            workers: BTreeMap::new(),
            next_worker: 1,
            next_lease: 1,
            round,
            counters: PoolProgress::default(),
            durations: VecDeque::new(),
            rounds_started: 0,
        };
        pool.debug_check();
        Ok(pool)
    }

    /// The settings.
    #[must_use]
    pub fn settings(&self) -> &LeaseSettings {
        &self.settings
    }

    /// Turns publishing of policies on or off for the rounds started from
    /// now on (see [`LeaseSettings::publish_policies`]).
    pub fn set_publish_policies(&mut self, publish: bool) {
        self.settings.publish_policies = publish;
    }

    /// Replaces the current round, which must be complete (its results
    /// taken or not), by `batch`. Workers keep their ids and standing.
    /// With [`LeaseSettings::publish_policies`], builds the round's
    /// [`policy_updates`](Self::policy_updates).
    ///
    /// # Errors
    /// [`LeaseError::Incomplete`] if the current round is not done (nothing
    /// changes), [`LeaseError::DuplicateEpisode`] as in [`new`](Self::new).
    pub fn start_round(&mut self, batch: EpisodeBatch) -> Result<(), LeaseError> {
        self.incomplete()?;
        self.rounds_started += 1;
        let publication = self.settings.learner_token.wrapping_add(self.rounds_started);
        self.round = Round::new(batch, &self.settings.run_id, self.settings.publish_policies, publication)?;
        self.debug_check();
        Ok(())
    }

    /// The current round's policy updates, one per `(trial, iteration)` of
    /// its episodes in ascending order, each holding the distinct batch
    /// policies those episodes name in ascending batch index; empty unless
    /// [`LeaseSettings::publish_policies`] was on when the round started.
    #[must_use]
    pub fn policy_updates(&self) -> &[PolicyUpdate] {
        &self.round.updates
    }

    /// The current round's policy update of `(trial, iteration)` with
    /// `publication`, if it has one.
    #[must_use]
    pub fn policy_update(&self, trial: u32, iteration: u32, publication: u64) -> Option<&PolicyUpdate> {
        self.round
            .updates
            .binary_search_by_key(&(trial, iteration), |u| (u.trial, u.iteration))
            .ok()
            .map(|i| &self.round.updates[i])
            .filter(|u| u.publication == publication)
    }

    /// The `(trial, iteration)`s of the current round's episodes, ascending.
    #[must_use]
    pub fn round_iterations(&self) -> Vec<(u32, u32)> {
        self.round.groups.keys().copied().collect()
    }

    /// Admits a worker whose [`Hello`] fits `expected`, or refuses it with
    /// every mismatch.
    ///
    /// # Errors
    /// A [`Refusal`] listing each reason: protocol version, task id, context
    /// and action dimension, context box and action bounds (compared bit for
    /// bit where the dimensions agree), and a capacity of zero.
    pub fn hello(&mut self, hello: &Hello, expected: &TaskShape) -> Result<Welcome, Refusal> {
        let mut reasons = Vec::new();
        if !(MIN_SUPPORTED..=PROTOCOL_VERSION).contains(&hello.protocol_version) {
            reasons.push(RefusalReason::ProtocolVersion {
                expected: PROTOCOL_VERSION,
                actual: hello.protocol_version,
            });
        }
        if hello.task_id != expected.task_id {
            reasons.push(RefusalReason::TaskId {
                expected: expected.task_id.clone(),
                actual: truncated(&hello.task_id, MAX_NAME_LEN),
            });
        }
        if hello.context_dim != expected.context_dim {
            reasons.push(RefusalReason::ContextDim {
                expected: expected.context_dim,
                actual: hello.context_dim,
            });
        }
        if hello.action_dim != expected.action_dim {
            reasons
                .push(RefusalReason::ActionDim { expected: expected.action_dim, actual: hello.action_dim });
        }
        if hello.context_dim == expected.context_dim && !same_box(&hello.context_box, &expected.context_box) {
            reasons.push(RefusalReason::ContextBox {
                expected: describe_box(Some(&expected.context_box)),
                actual: describe_box(Some(&hello.context_box)),
            });
        }
        let same_bounds = match (&hello.action_bounds, &expected.action_bounds) {
            (None, None) => true,
            (Some(a), Some(b)) => same_box(a, b),
            _ => false,
        };
        if hello.action_dim == expected.action_dim && !same_bounds {
            reasons.push(RefusalReason::ActionBounds {
                expected: describe_box(expected.action_bounds.as_ref()),
                actual: describe_box(hello.action_bounds.as_ref()),
            });
        }
        if hello.capacity == 0 {
            reasons.push(RefusalReason::Other(
                "the worker announced a capacity of 0 episodes; announce at least 1".to_owned(),
            ));
        }
        if !reasons.is_empty() {
            return Err(Refusal { run_id: self.settings.run_id.clone(), reasons });
        }
        let worker_id = WorkerId(self.next_worker);
        self.next_worker += 1;
        let capacity = hello.capacity.min(self.settings.max_episodes_per_lease);
        self.workers.insert(
            worker_id,
            Worker {
                name: truncated(&hello.worker_name, MAX_NAME_LEN),
                action_dim: expected.action_dim as usize,
                capacity,
                bad: 0,
                state: WorkerState::Active,
                suspect: false,
                hardware: hello.hardware,
                episode_ms: hello.episode_ms,
                paused: None,
            },
        );
        Ok(Welcome {
            run_id: self.settings.run_id.clone(),
            worker_id,
            accepted_capacity: capacity,
            learner_token: self.settings.learner_token,
        })
    }

    /// The worker left (it said so); its active leases go back to the queue
    /// at once. Returns those leases.
    pub fn leave(&mut self, worker: WorkerId) -> Vec<LeaseId> {
        self.retire(worker, WorkerState::Left)
    }

    /// The worker is gone (the transport lost it); its active leases go back
    /// to the queue at once. Returns those leases.
    pub fn dead(&mut self, worker: WorkerId) -> Vec<LeaseId> {
        self.retire(worker, WorkerState::Dead)
    }

    fn retire(&mut self, worker: WorkerId, state: WorkerState) -> Vec<LeaseId> {
        match self.workers.get_mut(&worker) {
            Some(w) if w.state == WorkerState::Active => w.state = state,
            _ => return Vec::new(),
        }
        let revoked = self.revoke_all(worker);
        self.debug_check();
        revoked
    }

    fn revoke_all(&mut self, worker: WorkerId) -> Vec<LeaseId> {
        let ids: Vec<LeaseId> = self
            .round
            .leases
            .iter()
            .filter(|(_, l)| l.worker == worker && l.deadline_at.is_some())
            .map(|(id, _)| *id)
            .collect();
        for id in &ids {
            self.round.close(*id, &mut self.counters.requeued);
            self.counters.leases_revoked += 1;
        }
        ids
    }

    /// A worker asks for up to `max_episodes` episodes at `now_ms`.
    ///
    /// Grants the lowest queued `(trial, episode)`s, at most the worker's
    /// accepted capacity minus what it still holds, as one lease per trial
    /// and iteration, each due `lease_deadline_ms` after `now_ms`. Empty
    /// when the queue is, or the worker is unknown, gone or quarantined.
    pub fn request(&mut self, worker: WorkerId, max_episodes: u32, now_ms: u64) -> Vec<Lease> {
        let Some(w) = self
            .workers
            .get(&worker)
            .filter(|w| w.state == WorkerState::Active && !w.suspect && w.paused.is_none())
        else {
            return Vec::new();
        };
        let held = self.held(worker);
        let n = (max_episodes.min(w.capacity) as usize).saturating_sub(held);
        let mut groups: Vec<((u32, u32), Vec<Key>)> = Vec::new();
        for key in self.round.queue.iter().take(n) {
            let spec = &self.round.batch.episodes[self.round.index[key]];
            let group = (spec.trial, spec.iteration);
            match groups.last_mut() {
                Some((g, keys)) if *g == group => keys.push(*key),
                _ => groups.push((group, vec![*key])),
            }
        }
        let leases: Vec<Lease> = groups
            .into_iter()
            .map(|((trial, iteration), keys)| self.grant(worker, trial, iteration, &keys, now_ms))
            .collect();
        self.debug_check();
        leases
    }

    fn grant(&mut self, worker: WorkerId, trial: u32, iteration: u32, keys: &[Key], now_ms: u64) -> Lease {
        let lease_id = LeaseId(self.next_lease);
        self.next_lease += 1;
        let deadline_ms = match self.workers.get(&worker) {
            Some(w) if w.hardware => self.hardware_budget_ms(w, keys.len()),
            _ => self.lease_deadline_ms(),
        };
        self.counters.leases_granted += 1;
        let round = &mut self.round;
        let mut policy_of: Vec<(u32, u32)> = Vec::new();
        let mut policies = Vec::new();
        let mut episodes = Vec::with_capacity(keys.len());
        let mut members = Vec::with_capacity(keys.len());
        for key in keys {
            let pos = round.index[key];
            round.queue.remove(key);
            round.holder[pos] = Some(lease_id);
            members.push(pos);
            let spec = &round.batch.episodes[pos];
            let policy = match policy_of.iter().find(|(b, _)| *b == spec.policy) {
                Some(&(_, l)) => l,
                None => {
                    let l = policies.len() as u32;
                    policies.push(round.lease_policy(trial, iteration, spec.policy));
                    policy_of.push((spec.policy, l));
                    l
                }
            };
            episodes.push(LeasedEpisode {
                episode: spec.episode,
                context: spec.context.clone(),
                policy,
                mode: spec.mode,
            });
        }
        let pending = members.iter().copied().collect();
        members.sort_unstable();
        round.leases.insert(
            lease_id,
            LeaseRecord {
                worker,
                trial,
                iteration,
                members,
                pending,
                deadline_at: Some(now_ms.saturating_add(deadline_ms)),
                granted_at: now_ms,
                granted_ms: deadline_ms,
                reported: BTreeSet::new(),
                observed: false,
            },
        );
        Lease {
            lease_id,
            run_id: self.settings.run_id.clone(),
            seed: round.batch.seed,
            trial,
            iteration,
            policies,
            episodes,
            deadline_ms,
        }
    }

    /// The deadline a lease granted now gets, in milliseconds:
    /// `deadline_multiple` × the 95th percentile of the recent lease
    /// durations, at least `min_lease_deadline_ms`, at most
    /// `lease_deadline_ms`; `lease_deadline_ms` until a lease has been
    /// reported in full.
    #[must_use]
    pub fn lease_deadline_ms(&self) -> u64 {
        let max = self.settings.lease_deadline_ms;
        if self.durations.is_empty() {
            return max;
        }
        let mut sorted: Vec<u64> = self.durations.iter().copied().collect();
        sorted.sort_unstable();
        let p95 = sorted[(sorted.len() * 95).div_ceil(100).saturating_sub(1)];
        p95.saturating_mul(self.settings.deadline_multiple.into())
            .max(self.settings.min_lease_deadline_ms)
            .min(max)
    }

    /// Takes back every active lease whose deadline is at or before `now_ms`
    /// (the deadline it was granted with, or the current adaptive one if
    /// that is earlier): its unfinished episodes go back to the queue. The
    /// worker is not penalised and its late results are still accepted, but
    /// it becomes a suspect: it is granted nothing until it is heard from
    /// (module docs). Returns the expired leases, in id order.
    pub fn expire(&mut self, now_ms: u64) -> Vec<Expired> {
        let current = self.lease_deadline_ms();
        let workers = &self.workers;
        let due: Vec<(LeaseId, WorkerId, u64)> = self
            .round
            .leases
            .iter()
            .filter_map(|(id, l)| {
                let at = l.deadline_at?;
                if workers.get(&l.worker).is_some_and(Worker::protected) {
                    // Kept alive by what arrives from its worker: due when
                    // the worker has been silent for the lease's allowance.
                    return (at <= now_ms).then_some((*id, l.worker, at.saturating_sub(l.granted_at)));
                }
                let deadline = l.granted_ms.min(current);
                (l.granted_at.saturating_add(deadline) <= now_ms).then_some((*id, l.worker, deadline))
            })
            .collect();
        let mut expired = Vec::with_capacity(due.len());
        for (lease, worker, deadline_ms) in due {
            self.round.close(lease, &mut self.counters.requeued);
            self.counters.leases_expired += 1;
            let newly_suspected = match self.workers.get_mut(&worker) {
                Some(w) if w.state == WorkerState::Active && !w.suspect => {
                    w.suspect = true;
                    true
                }
                _ => false,
            };
            expired.push(Expired { lease, worker, deadline_ms, newly_suspected });
        }
        self.debug_check();
        expired
    }

    /// Something arrived from `worker` (any message): if it was a suspect,
    /// it is no longer one and may be granted work again. Returns whether it
    /// was a suspect.
    pub fn heard_from(&mut self, worker: WorkerId) -> bool {
        match self.workers.get_mut(&worker) {
            Some(w) if w.suspect => {
                w.suspect = false;
                true
            }
            _ => false,
        }
    }

    /// Whether `worker` let a lease pass its deadline and has not been heard
    /// from since.
    #[must_use]
    pub fn is_suspect(&self, worker: WorkerId) -> bool {
        self.workers.get(&worker).is_some_and(|w| w.suspect)
    }

    /// Handles a [`Results`] message that arrived from `worker` (the
    /// transport's idea of the sender, not the message's claim) at `now_ms`.
    /// A lease whose worker has reported all of its episodes adds its
    /// duration to those the adaptive deadline is computed from. Clears a
    /// suspicion as [`heard_from`](Self::heard_from) does.
    pub fn results(&mut self, worker: WorkerId, msg: &Results, now_ms: u64) -> ResultsOutcome {
        let mut out = ResultsOutcome::default();
        if msg.learner_token == self.settings.learner_token {
            self.heard_from(worker);
        }
        self.handle_results(worker, msg, &mut out);
        self.observe(worker, msg.lease_id, now_ms);
        self.counters.accepted += out.accepted as u64;
        self.counters.duplicates += out.duplicates as u64;
        self.counters.stale += out.stale as u64;
        self.counters.rejected += out.rejected.len() as u64;
        self.debug_check();
        out
    }

    fn handle_results(&mut self, worker: WorkerId, msg: &Results, out: &mut ResultsOutcome) {
        let n = msg.results.len();
        let Some(w) = self.workers.get(&worker) else {
            out.stale = n;
            return;
        };
        if msg.learner_token != self.settings.learner_token {
            out.stale = n;
            return;
        }
        if matches!(w.state, WorkerState::Quarantined(_)) {
            out.stale = n;
            return;
        }
        let action_dim = w.action_dim;
        let lease = self.round.leases.get(&msg.lease_id);
        let whole_message = if msg.worker_id != worker {
            Some(RejectReason::WrongSender { claimed: msg.worker_id.0 })
        } else {
            match lease {
                None => {
                    out.stale = n;
                    return;
                }
                Some(l) if l.worker != worker => Some(RejectReason::NotHolder { holder: l.worker.0 }),
                Some(l) if l.members.iter().all(|&p| self.round.results[p].is_some()) => {
                    out.stale = n;
                    return;
                }
                Some(_) => None,
            }
        };
        for (i, r) in msg.results.iter().enumerate() {
            let verdict = match &whole_message {
                Some(reason) => Err((None, reason.clone())),
                None => self.check(msg.lease_id, r, action_dim),
            };
            if let Ok(pos) = verdict
                && let Some(l) = self.round.leases.get_mut(&msg.lease_id)
            {
                l.reported.insert(pos);
            }
            match verdict {
                Ok(pos) if self.round.results[pos].is_some() => out.duplicates += 1,
                Ok(pos) => {
                    self.round.release(pos);
                    self.round.queue.remove(&self.round.key(pos));
                    self.round.results[pos] = Some(r.clone());
                    self.round.complete += 1;
                    out.accepted += 1;
                }
                Err((pos, reason)) => {
                    if let Some(pos) = pos
                        && self.round.holder[pos] == Some(msg.lease_id)
                    {
                        self.round.release(pos);
                        self.round.queue.insert(self.round.key(pos));
                        self.counters.requeued += 1;
                    }
                    out.rejected.push(Rejected {
                        trial: r.trial,
                        iteration: r.iteration,
                        episode: r.episode,
                        reason: reason.clone(),
                    });
                    if let Some(why) = self.penalise(worker, &reason) {
                        out.quarantined = Some(why);
                        out.stale += n - i - 1;
                        return;
                    }
                }
            }
        }
    }

    /// Records the duration of `lease` once `worker`, its holder, has
    /// reported every one of its episodes.
    fn observe(&mut self, worker: WorkerId, lease: LeaseId, now_ms: u64) {
        let hardware = self.workers.get(&worker).is_some_and(|w| w.hardware);
        let Some(l) = self.round.leases.get_mut(&lease) else { return };
        if l.worker != worker || l.observed || l.reported.len() < l.members.len() {
            return;
        }
        l.observed = true;
        if hardware {
            // A robot's seconds say nothing about how long a simulator's
            // lease may take.
            return;
        }
        if self.durations.len() == DURATION_WINDOW {
            self.durations.pop_front();
        }
        self.durations.push_back(now_ms.saturating_sub(l.granted_at));
    }

    /// The result's position in the batch if it is acceptable for `lease`;
    /// else why not (with the position if it is the lease's episode).
    fn check(
        &self,
        lease: LeaseId,
        r: &EpisodeResult,
        action_dim: usize,
    ) -> Result<usize, (Option<usize>, RejectReason)> {
        let l = &self.round.leases[&lease];
        let pos = self
            .round
            .index
            .get(&(r.trial, r.episode))
            .copied()
            .filter(|p| {
                r.trial == l.trial && r.iteration == l.iteration && l.members.binary_search(p).is_ok()
            })
            .ok_or((None, RejectReason::NotInLease))?;
        shape(r, action_dim).map_err(|reason| (Some(pos), reason))?;
        Ok(pos)
    }

    /// Counts a bad result; quarantines the worker past the tolerance and
    /// returns the reason then.
    fn penalise(&mut self, worker: WorkerId, reason: &RejectReason) -> Option<String> {
        let tolerated = self.settings.bad_results_before_quarantine;
        let w = self.workers.get_mut(&worker)?;
        w.bad += 1;
        if w.bad <= tolerated || matches!(w.state, WorkerState::Quarantined(_)) {
            return None;
        }
        let why = format!(
            "worker {} ({}) sent {} bad results, more than the {tolerated} tolerated; the last: {reason}",
            worker.0, w.name, w.bad
        );
        w.state = WorkerState::Quarantined(why.clone());
        self.revoke_all(worker);
        Some(why)
    }

    /// Why the worker was quarantined, if it was.
    #[must_use]
    pub fn quarantine_reason(&self, worker: WorkerId) -> Option<&str> {
        match &self.workers.get(&worker)?.state {
            WorkerState::Quarantined(why) => Some(why),
            _ => None,
        }
    }

    /// The current round's episode `(trial, episode)`: its spec, the batch
    /// policy it names (if the batch has it) and its result, if it has one.
    #[must_use]
    pub fn episode(
        &self,
        trial: u32,
        episode: u64,
    ) -> Option<(&EpisodeSpec, Option<&PolicySnapshot>, Option<&EpisodeResult>)> {
        let pos = *self.round.index.get(&(trial, episode))?;
        let spec = &self.round.batch.episodes[pos];
        Some((spec, self.round.batch.policies.get(spec.policy as usize), self.round.results[pos].as_ref()))
    }

    /// Episodes of the round waiting in the queue.
    #[must_use]
    pub fn queued(&self) -> usize {
        self.round.queue.len()
    }

    /// Episodes of the round that `worker` holds in active leases.
    #[must_use]
    pub fn held(&self, worker: WorkerId) -> usize {
        self.round
            .leases
            .values()
            .filter(|l| l.worker == worker && l.deadline_at.is_some())
            .map(|l| l.pending.len())
            .sum()
    }

    /// Whether `worker` may be granted work: welcomed, neither gone nor
    /// quarantined, not a suspect and not paused.
    #[must_use]
    pub fn is_active(&self, worker: WorkerId) -> bool {
        self.workers
            .get(&worker)
            .is_some_and(|w| w.state == WorkerState::Active && !w.suspect && w.paused.is_none())
    }

    /// Why `worker` is paused, if it is (and neither gone nor quarantined).
    #[must_use]
    pub fn paused_reason(&self, worker: WorkerId) -> Option<&str> {
        let w = self.workers.get(&worker).filter(|w| w.state == WorkerState::Active)?;
        w.paused.as_ref().map(|(why, _)| why.as_str())
    }

    /// Whether `worker` said its episodes run on hardware.
    #[must_use]
    pub fn is_hardware(&self, worker: WorkerId) -> bool {
        self.workers.get(&worker).is_some_and(|w| w.hardware)
    }

    /// What a hardware worker's lease of `episodes` episodes is allowed,
    /// in milliseconds: its declared episode time (or
    /// [`LeaseSettings::hardware_episode_ms`] if it declared none) per
    /// episode plus [`LeaseSettings::hardware_margin_ms`].
    fn hardware_budget_ms(&self, w: &Worker, episodes: usize) -> u64 {
        let per = if w.episode_ms > 0 { w.episode_ms } else { self.settings.hardware_episode_ms };
        per.saturating_mul(episodes as u64).saturating_add(self.settings.hardware_margin_ms)
    }

    /// Something arrived from `worker` at `now_ms` (any message with this
    /// learner's token): if it is protected (hardware or paused), each of
    /// its active leases is due no sooner than its allowance after now: a
    /// hardware worker's [`hardware_budget_ms`](Self::hardware_budget_ms)
    /// of the episodes it still holds, a paused simulator's
    /// [`LeaseSettings::lease_deadline_ms`] or
    /// [`LeaseSettings::hardware_margin_ms`], whichever is longer (a short
    /// deadline must not fall between two heartbeats). A worker that lives so keeps
    /// its leases; one that falls silent loses them after that allowance,
    /// or sooner when the link says it departed.
    pub fn alive(&mut self, worker: WorkerId, now_ms: u64) {
        let Some(w) = self.workers.get(&worker).filter(|w| w.state == WorkerState::Active && w.protected())
        else {
            return;
        };
        let hardware = w.hardware;
        let allowances: Vec<(LeaseId, u64)> = self
            .round
            .leases
            .iter()
            .filter(|(_, l)| l.worker == worker && l.deadline_at.is_some())
            .map(|(id, l)| {
                let allowance = if hardware {
                    self.hardware_budget_ms(w, l.pending.len())
                } else {
                    self.settings.lease_deadline_ms.max(self.settings.hardware_margin_ms)
                };
                (*id, allowance)
            })
            .collect();
        for (id, allowance) in allowances {
            if let Some(l) = self.round.leases.get_mut(&id)
                && let Some(at) = l.deadline_at.as_mut()
            {
                *at = (*at).max(now_ms.saturating_add(allowance));
            }
        }
    }

    /// A heartbeat from `worker` at `now_ms` says it is paused (`Some`
    /// reason) or runs (`None`); returns what changed, for the log.
    ///
    /// A paused worker is granted nothing, keeps its leases (they are kept
    /// alive by its heartbeats, see [`alive`](Self::alive)) and is neither
    /// gone nor a suspect. When a simulator resumes, each of its leases
    /// starts its clock again with the deadline it was granted with, so the
    /// pause is not counted against it. A changed reason while paused is
    /// reported as a new pause.
    pub fn heartbeat(&mut self, worker: WorkerId, paused: Option<&str>, now_ms: u64) -> Option<PauseChange> {
        let w = self.workers.get_mut(&worker).filter(|w| w.state == WorkerState::Active)?;
        let change = match (paused, w.paused.take()) {
            (None, None) => None,
            (Some(why), None) => {
                let why = truncated(why, MAX_TEXT_LEN);
                w.paused = Some((why.clone(), now_ms));
                Some(PauseChange::Paused { reason: why })
            }
            (Some(why), Some((old, since))) => {
                let why = truncated(why, MAX_TEXT_LEN);
                let change = (why != old).then(|| PauseChange::Paused { reason: why.clone() });
                w.paused = Some((why, since));
                change
            }
            (None, Some((reason, since))) => {
                if !w.hardware {
                    for l in self.round.leases.values_mut().filter(|l| l.worker == worker) {
                        if l.deadline_at.is_some() {
                            l.granted_at = now_ms;
                            l.deadline_at = Some(now_ms.saturating_add(l.granted_ms));
                        }
                    }
                }
                Some(PauseChange::Resumed { reason, paused_ms: now_ms.saturating_sub(since) })
            }
        };
        self.alive(worker, now_ms);
        self.debug_check();
        change
    }

    /// Whether every episode of the round has its result.
    #[must_use]
    pub fn is_complete(&self) -> bool {
        self.round.complete == self.round.results.len()
    }

    fn incomplete(&self) -> Result<(), LeaseError> {
        if self.is_complete() {
            Ok(())
        } else {
            Err(LeaseError::Incomplete { complete: self.round.complete, total: self.round.results.len() })
        }
    }

    /// Counters for logs.
    #[must_use]
    pub fn progress(&self) -> PoolProgress {
        let round = &self.round;
        let active = round.leases.values().filter(|l| l.deadline_at.is_some());
        PoolProgress {
            episodes: round.results.len(),
            complete: round.complete,
            queued: round.queue.len(),
            leased: active.clone().map(|l| l.pending.len()).sum(),
            active_leases: active.count(),
            workers: self
                .workers
                .values()
                .filter(|w| w.state == WorkerState::Active && !w.suspect && w.paused.is_none())
                .count(),
            paused: self
                .workers
                .values()
                .filter(|w| w.state == WorkerState::Active && w.paused.is_some())
                .count(),
            suspected: self.workers.values().filter(|w| w.state == WorkerState::Active && w.suspect).count(),
            quarantined: self
                .workers
                .values()
                .filter(|w| matches!(w.state, WorkerState::Quarantined(_)))
                .count(),
            ..self.counters
        }
    }

    /// The round's results, one per episode, ordered by `(trial, episode)`.
    /// The pool is left with an empty, complete round, ready for
    /// [`start_round`](Self::start_round); results for the old round's
    /// leases are stale from now on.
    ///
    /// # Errors
    /// [`LeaseError::Incomplete`] (and nothing changes) if an episode has no
    /// result yet.
    pub fn take_results(&mut self) -> Result<Vec<EpisodeResult>, LeaseError> {
        self.incomplete()?;
        let seed = self.round.batch.seed;
        let round = std::mem::replace(
            &mut self.round,
            Round::new(EpisodeBatch { seed, policies: Vec::new(), episodes: Vec::new() }, "", false, 0)
                .expect("an empty batch is valid"),
        );
        let mut results = round.results;
        Ok(round.index.into_values().map(|pos| results[pos].take().expect("a complete round")).collect())
    }

    /// [`take_results`](Self::take_results), consuming the pool.
    ///
    /// # Errors
    /// [`LeaseError::Incomplete`] if an episode has no result yet.
    pub fn into_results(mut self) -> Result<Vec<EpisodeResult>, LeaseError> {
        self.take_results()
    }

    fn debug_check(&self) {
        if cfg!(debug_assertions)
            && let Err(e) = self.check_invariants()
        {
            panic!("lease pool invariant broken: {e}");
        }
    }

    /// The pool's bookkeeping agrees with itself: every episode without a
    /// result is either queued or held by exactly one active lease, and
    /// nothing else is; counts match. Checked after every change in debug
    /// builds, so that every test checks it.
    fn check_invariants(&self) -> Result<(), String> {
        let r = &self.round;
        let done = r.results.iter().filter(|x| x.is_some()).count();
        if done != r.complete {
            return Err(format!("{done} results recorded, {} counted", r.complete));
        }
        let mut held = vec![0usize; r.results.len()];
        for (id, l) in &r.leases {
            if l.deadline_at.is_none() && !l.pending.is_empty() {
                return Err(format!("closed lease {} holds episodes", id.0));
            }
            if l.deadline_at.is_some() && l.pending.is_empty() {
                return Err(format!("active lease {} holds nothing", id.0));
            }
            for &pos in &l.pending {
                held[pos] += 1;
                if r.holder[pos] != Some(*id) {
                    return Err(format!("lease {} holds position {pos} unrecorded", id.0));
                }
            }
        }
        for (key, &pos) in &r.index {
            let queued = r.queue.contains(key);
            let has_result = r.results[pos].is_some();
            let places = usize::from(queued) + held[pos] + usize::from(has_result);
            if places != 1 || (held[pos] == 0) != r.holder[pos].is_none() {
                return Err(format!(
                    "episode {key:?}: queued {queued}, held {} times, result {has_result}",
                    held[pos]
                ));
            }
        }
        if r.queue.len() > r.index.len() {
            return Err("the queue holds unknown episodes".to_owned());
        }
        Ok(())
    }
}

/// Checks a result's shape on its own (module docs).
fn shape(r: &EpisodeResult, action_dim: usize) -> Result<(), RejectReason> {
    let may_be_empty = r.outcome.is_err();
    if r.action.len() != action_dim && !(may_be_empty && r.action.is_empty()) {
        return Err(RejectReason::ActionLength { expected: action_dim, got: r.action.len() });
    }
    if r.action.iter().any(|x| !x.is_finite()) {
        return Err(RejectReason::NonFinite { field: "action" });
    }
    match &r.outcome {
        Ok(o) => {
            if !o.reward.is_finite() {
                return Err(RejectReason::NonFinite { field: "reward" });
            }
            if o.diagnostics.len() > MAX_DIAGNOSTICS {
                return Err(RejectReason::Diagnostics { got: o.diagnostics.len(), max: MAX_DIAGNOSTICS });
            }
            if o.diagnostics.iter().any(|x| !x.is_finite()) {
                return Err(RejectReason::NonFinite { field: "diagnostics" });
            }
            Ok(())
        }
        Err(EpisodeFailure::Sampling(s) | EpisodeFailure::Environment(s) | EpisodeFailure::NonFinite(s))
            if s.len() > MAX_TEXT_LEN =>
        {
            Err(RejectReason::FailureText { len: s.len(), max: MAX_TEXT_LEN })
        }
        Err(EpisodeFailure::UnknownPolicy(p)) => Err(RejectReason::UnknownPolicy(*p)),
        Err(_) => Ok(()),
    }
}

/// `s` cut to at most `max` bytes at a character boundary.
fn truncated(s: &str, max: usize) -> String {
    let mut end = s.len().min(max);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    s[..end].to_owned()
}

#[cfg(test)]
mod tests;
