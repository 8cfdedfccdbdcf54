//! curio-proto: what the learner and its workers share.
//!
//! - [`bounds`]: axis-aligned boxes (context spaces, action bounds).
//! - [`rng`]: counter-based random streams keyed by
//!   `(seed, trial, iteration, purpose, index)`, the determinism contract's
//!   only source of randomness.
//! - [`features`]: context feature maps, evaluated identically on both sides.
//! - [`policy`]: serialisable policy snapshots that workers sample from.
//! - [`episode`]: episode specs, batches and results.
//! - [`task`]: tasks described as data ([`TaskSpec`]): what the learner
//!   knows of a task without running it.
//! - [`wire`]: the messages between learner and workers (hello, lease,
//!   results, …) and the protocol [`version`](wire::version) constants.
//! - [`codec`]: the only module that knows the byte encoding: framing,
//!   size-limited [`decode`](codec::decode) of untrusted bytes, and
//!   [`validate`](codec::validate) of what they mean.
//! - [`link`]: the link interface every transport implements
//!   ([`LearnerLink`], [`WorkerLink`]); the protocol above it lives once.
//! - [`run_id`]: the validated [`RunId`], the namespace of a run.
//! - `net` (feature `zenoh`): links to workers on other hosts over zenoh.
//! - `shm` (feature `shm`): same-host channels for codec frames over
//!   iceoryx2 shared memory.
//!
//! This crate depends on neither the learner nor the worker.

pub mod bounds;
pub mod codec;
pub mod episode;
pub mod features;
pub mod link;
#[cfg(feature = "zenoh")]
pub mod net;
pub mod policy;
pub mod rng;
pub mod run_id;
#[cfg(feature = "shm")]
pub mod shm;
pub mod task;
pub mod wire;

pub use bounds::{BoundsError, BoxBounds};
pub use codec::{DatagramError, DecodeError, EncodeError, ValidationError};
pub use episode::{ActionMode, EpisodeBatch, EpisodeFailure, EpisodeOutcome, EpisodeResult, EpisodeSpec};
pub use features::{FeatureError, FeatureMap};
pub use link::{Delivery, FrameSender, LearnerLink, LinkError, Pair, PairPeer, WorkerLink};
pub use policy::{
    ConditionalGmmSnapshot, GaussianSnapshot, GmrComponent, LinearGaussianSnapshot, PolicySnapshot,
    SnapshotError,
};
pub use rng::{Purpose, Stream, StreamKey};
pub use run_id::{InvalidRunId, MAX_RUN_ID_LEN, RunId};
pub use task::{TaskSpec, TaskSpecError};
pub use wire::{
    Heartbeat, Hello, Lease, LeaseId, LeasePolicy, LeasedEpisode, Message, PolicyId, PolicyRequest,
    PolicyUpdate, Refusal, RefusalReason, Results, Shutdown, ShutdownReason, Welcome, WorkRequest, WorkerId,
};
