//! Messages between the learner and its workers.
//!
//! These are plain serialisable types; how they become bytes is the business
//! of [`codec`](crate::codec) alone. A session goes:
//!
//! 1. worker → learner [`Hello`]: what it is and what it can run;
//! 2. learner → worker [`Welcome`] (with a worker id) or [`Refusal`] (saying
//!    what did not match);
//! 3. worker → learner [`WorkRequest`] whenever it has free capacity, and
//!    [`Heartbeat`]s while it lives;
//! 4. learner → worker [`PolicyUpdate`] once per iteration and [`Lease`]s of
//!    many episodes each; a worker that misses an update a lease names asks
//!    for it with a [`PolicyRequest`];
//! 5. worker → learner [`Results`] of many episodes at a time;
//! 6. either side [`Shutdown`].
//!
//! A worker that lost its learner (a network cut, a learner restart) says
//! [`Hello`] again; the learner answers a worker it still knows with the
//! same [`Welcome`] and one it forgot with a new one.
//!
//! A lease carries its own seed, trial and iteration, so that a worker needs
//! no other state to run it and a re-leased episode gives the same result
//! (design §4). Snapshots travel inline in the lease or are named by a
//! [`PolicyId`] of an earlier [`PolicyUpdate`], so that twenty episodes of one
//! iteration do not carry the same policy twenty times.
//!
//! Adding a variant or a field changes the wire format: bump
//! [`version::PROTOCOL_VERSION`] and regenerate the codec's fixtures.

use serde::{Deserialize, Serialize};

use crate::bounds::BoxBounds;
use crate::episode::{ActionMode, EpisodeResult};
use crate::policy::PolicySnapshot;

/// Protocol versions.
pub mod version {
    /// The protocol this build speaks: written into every frame header and
    /// announced in [`Hello`](super::Hello).
    ///
    /// Version 2 added [`EpisodeFailure::NonFinite`](crate::EpisodeFailure)
    /// and the learner token of [`Welcome`](super::Welcome), which later
    /// messages echo, and allows a [`WorkRequest`](super::WorkRequest) for
    /// 0 episodes.
    ///
    /// Version 3 added [`PolicyRequest`](super::PolicyRequest) (a worker
    /// asks for a [`PolicyUpdate`](super::PolicyUpdate) it missed) and the
    /// worker's [`Hello::host`](super::Hello::host).
    ///
    /// Version 4 added the task's boxes, the longest episode and the
    /// worker's facts to [`Hello`](super::Hello) (workers that run a program
    /// of their own declare them), and [`Heartbeat::paused`](super::Heartbeat::paused).
    pub const PROTOCOL_VERSION: u32 = 4;
    /// The oldest protocol version whose frames this build still decodes.
    /// Version 1 workers report a task's NaN reward as a result with a NaN
    /// in it, which no learner can accept; a version 2 hello has no host
    /// and a version 2 worker cannot ask for a missed policy update; a
    /// version 3 hello does not say the task's boxes, which a learner must
    /// compare before it trusts a worker's actions. None is supported.
    pub const MIN_SUPPORTED: u32 = 4;
}

/// A worker's id, assigned by the learner in [`Welcome`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct WorkerId(pub u64);

/// A lease's id, unique within a run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct LeaseId(pub u64);

/// Names snapshot `index` of the [`PolicyUpdate`] of `(trial, iteration)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct PolicyId {
    /// Trial of the update.
    pub trial: u32,
    /// Iteration of the update.
    pub iteration: u32,
    /// Position in [`PolicyUpdate::snapshots`].
    pub index: u32,
    /// [`PolicyUpdate::publication`] of the update: two updates of one
    /// `(trial, iteration)` (the training and the evaluation round, or
    /// those of two learner instances) never share it, so a snapshot kept
    /// from another update is never taken for this one.
    pub publication: u64,
}

/// Every message of the protocol.
///
/// Deliberately exhaustive: a new message must be handled by every `match`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Message {
    /// Worker → learner: the worker introduces itself.
    Hello(Hello),
    /// Learner → worker: the worker may take part.
    Welcome(Welcome),
    /// Learner → worker: the worker may not take part, and why.
    Refusal(Refusal),
    /// Worker → learner: the worker wants episodes.
    WorkRequest(WorkRequest),
    /// Learner → worker: episodes to run.
    Lease(Lease),
    /// Learner → worker: the policies of an iteration.
    PolicyUpdate(PolicyUpdate),
    /// Worker → learner: finished episodes.
    Results(Results),
    /// Worker → learner: the worker is alive.
    Heartbeat(Heartbeat),
    /// Either direction: the session ends.
    Shutdown(Shutdown),
    /// Worker → learner: send me the policies of an iteration.
    PolicyRequest(PolicyRequest),
}

impl Message {
    /// A short lower-case name of the variant, for logs and fixture names.
    #[must_use]
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Hello(_) => "hello",
            Self::Welcome(_) => "welcome",
            Self::Refusal(_) => "refusal",
            Self::WorkRequest(_) => "work_request",
            Self::Lease(_) => "lease",
            Self::PolicyUpdate(_) => "policy_update",
            Self::Results(_) => "results",
            Self::Heartbeat(_) => "heartbeat",
            Self::Shutdown(_) => "shutdown",
            Self::PolicyRequest(_) => "policy_request",
        }
    }
}

/// A worker's capabilities.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Hello {
    /// The protocol version the worker speaks
    /// ([`version::PROTOCOL_VERSION`] of its build).
    pub protocol_version: u32,
    /// Human-readable worker name (host, robot), for logs; not unique.
    pub worker_name: String,
    /// The host the worker runs on (its system host name), for logs and
    /// the run's status; not unique.
    pub host: String,
    /// The task the worker runs, e.g. `"reaching"`.
    pub task_id: String,
    /// Context dimension of the worker's task.
    pub context_dim: u32,
    /// Action dimension of the worker's task.
    pub action_dim: u32,
    /// How many episodes the worker can run at once.
    pub capacity: u32,
    /// Whether episodes run on hardware (slow, not to be re-run lightly).
    pub hardware: bool,
    /// The box the worker's task takes contexts from; the learner compares
    /// it with the run's, bit for bit.
    pub context_box: BoxBounds,
    /// The box the worker keeps actions in, if its task has one; compared
    /// like [`context_box`](Self::context_box).
    pub action_bounds: Option<BoxBounds>,
    /// The longest one episode may take on this worker, in milliseconds, as
    /// its task declares it; 0 when the task does not say (the built-in
    /// simulators take microseconds). A learner sizes a hardware worker's
    /// lease deadlines from it.
    pub episode_ms: u64,
    /// Facts about the worker as `(name, value)` pairs (a robot's name, its
    /// firmware), for logs and the run's status; at most
    /// [`MAX_FACTS`](crate::codec::limits::MAX_FACTS).
    pub facts: Vec<(String, String)>,
}

/// The learner accepts a worker.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Welcome {
    /// The run the worker now belongs to.
    pub run_id: String,
    /// The id the worker puts into its later messages.
    pub worker_id: WorkerId,
    /// How many episodes the learner will lease to the worker at once: at
    /// most the [`Hello::capacity`] it announced.
    pub accepted_capacity: u32,
    /// A random number of this learner instance, which the worker puts
    /// into every later message; a learner drops messages that carry
    /// another, so a worker's results count only for the learner that
    /// welcomed it.
    pub learner_token: u64,
}

/// The learner turns a worker away.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Refusal {
    /// The run that refused.
    pub run_id: String,
    /// Everything that did not match, at least one reason.
    pub reasons: Vec<RefusalReason>,
}

/// Why a worker was refused: what the learner expected and what the worker
/// announced.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize, thiserror::Error)]
#[non_exhaustive]
pub enum RefusalReason {
    /// The protocol versions differ.
    #[error("the learner speaks protocol version {expected}, the worker {actual}; upgrade the older side")]
    ProtocolVersion {
        /// The learner's version.
        expected: u32,
        /// The worker's version.
        actual: u32,
    },
    /// The worker runs another task.
    #[error("the run's task is {expected:?}, the worker runs {actual:?}")]
    TaskId {
        /// The run's task.
        expected: String,
        /// The worker's task.
        actual: String,
    },
    /// The context dimensions differ.
    #[error("the run's context dimension is {expected}, the worker's {actual}")]
    ContextDim {
        /// The run's.
        expected: u32,
        /// The worker's.
        actual: u32,
    },
    /// The action dimensions differ.
    #[error("the run's action dimension is {expected}, the worker's {actual}")]
    ActionDim {
        /// The run's.
        expected: u32,
        /// The worker's.
        actual: u32,
    },
    /// The context boxes differ.
    #[error("the run's context box is {expected}, the worker's {actual}")]
    ContextBox {
        /// The run's, as text.
        expected: String,
        /// The worker's, as text.
        actual: String,
    },
    /// The action bounds differ (or one side has none).
    #[error("the run's action bounds are {expected}, the worker's {actual}")]
    ActionBounds {
        /// The run's, as text.
        expected: String,
        /// The worker's, as text.
        actual: String,
    },
    /// Anything else (the run is full, hardware is not allowed, …).
    #[error("{0}")]
    Other(String),
}

/// A worker asks for episodes.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct WorkRequest {
    /// Who asks.
    pub worker_id: WorkerId,
    /// At most this many episodes (the worker's free capacity); the learner
    /// may answer with several leases that add up to no more. 0 says the
    /// worker is busy: the learner grants it nothing until it asks again.
    pub max_episodes: u32,
    /// [`Welcome::learner_token`] of the learner that welcomed the worker.
    pub learner_token: u64,
}

/// Where a lease's policy comes from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum LeasePolicy {
    /// The snapshot itself (LocalREPS ships one per episode).
    Inline(PolicySnapshot),
    /// A snapshot the learner already sent in a [`PolicyUpdate`].
    Published(PolicyId),
}

/// One episode of a lease.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LeasedEpisode {
    /// Episode index within the lease's trial and iteration.
    pub episode: u64,
    /// The context, of the task's context dimension.
    pub context: Vec<f64>,
    /// Position of the episode's policy in [`Lease::policies`].
    pub policy: u32,
    /// Sample the action (training) or take the mean (evaluation).
    pub mode: ActionMode,
}

/// Episodes leased to one worker until a deadline.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Lease {
    /// The lease's id, echoed in [`Results::lease_id`].
    pub lease_id: LeaseId,
    /// The run.
    pub run_id: String,
    /// The run's seed, keying every episode's action stream.
    pub seed: u64,
    /// Trial of every episode of the lease.
    pub trial: u32,
    /// Iteration of every episode of the lease.
    pub iteration: u32,
    /// The policies the episodes refer to, at least one.
    pub policies: Vec<LeasePolicy>,
    /// The episodes, at least one.
    pub episodes: Vec<LeasedEpisode>,
    /// Milliseconds after the grant at which the learner gives the lease's
    /// unfinished episodes to another worker.
    pub deadline_ms: u64,
}

/// The policies of one trial's iteration, for leases to name by
/// [`PolicyId`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyUpdate {
    /// The run.
    pub run_id: String,
    /// Trial.
    pub trial: u32,
    /// Iteration.
    pub iteration: u32,
    /// A number no other update of this learner instance has, and that
    /// another instance's updates have only by a 1 in 2⁶⁴ chance (it
    /// starts from the instance's random token).
    pub publication: u64,
    /// The snapshots, at least one; snapshot `i` is
    /// `PolicyId { trial, iteration, index: i, publication }`.
    pub snapshots: Vec<PolicySnapshot>,
}

/// A worker asks for the [`PolicyUpdate`] of `(trial, iteration)`: a lease
/// names its snapshots and the worker does not have them (it joined after
/// the update was published, or the update was lost). A learner that no
/// longer has that update ignores the request; the lease then expires and
/// its episodes are leased again.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct PolicyRequest {
    /// Who asks.
    pub worker_id: WorkerId,
    /// [`Welcome::learner_token`] of the learner that welcomed the worker.
    pub learner_token: u64,
    /// Trial of the update.
    pub trial: u32,
    /// Iteration of the update.
    pub iteration: u32,
    /// [`PolicyUpdate::publication`] of the update.
    pub publication: u64,
}

/// Finished episodes of one lease.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Results {
    /// Who ran them.
    pub worker_id: WorkerId,
    /// The lease they belong to.
    pub lease_id: LeaseId,
    /// [`Welcome::learner_token`] of the learner that welcomed the worker.
    pub learner_token: u64,
    /// The results, at least one; a worker may report a lease in parts.
    pub results: Vec<EpisodeResult>,
}

/// A worker is alive.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Heartbeat {
    /// Who.
    pub worker_id: WorkerId,
    /// Increases by one per heartbeat, so that the learner sees lost ones.
    pub sequence: u64,
    /// [`Welcome::learner_token`] of the learner that welcomed the worker.
    pub learner_token: u64,
    /// Why the worker takes no new episodes now (an operator's pause, its
    /// program asks for the operator), or `None` while it runs. The learner
    /// grants a paused worker nothing and shows the reason in the run's
    /// status; the worker keeps its leases and runs none of them until it
    /// resumes. A worker sends a heartbeat at once when this changes.
    pub paused: Option<String>,
}

/// The session ends.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shutdown {
    /// Why.
    pub reason: ShutdownReason,
}

/// Why a session ends.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum ShutdownReason {
    /// Learner: the run has finished.
    RunFinished,
    /// Learner: the learner stops (killed or paused; the run may resume).
    LearnerStopping,
    /// Learner: the worker misbehaved and is no longer leased episodes.
    Quarantined(String),
    /// Worker: the worker leaves (operator, shutdown signal); its open leases
    /// may be re-leased at once.
    WorkerLeaving,
}
