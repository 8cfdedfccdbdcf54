//! Episodes as the learner hands them out and workers hand them back.
//!
//! A batch carries the policy snapshots of one or more trials and the specs
//! of its episodes; each spec names its snapshot by position. What a worker
//! computes for a spec depends only on the spec, its snapshot and the run's
//! seed: the action's stream is `(seed, trial, iteration, ACTION, episode)`.

use serde::{Deserialize, Serialize};

use crate::policy::PolicySnapshot;

/// How the action of an episode is chosen.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum ActionMode {
    /// Drawn from the policy with the episode's stream (training).
    Sample,
    /// The policy mean (evaluation).
    Mean,
}

/// One episode to run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSpec {
    /// Trial within the run.
    pub trial: u32,
    /// Learner iteration.
    pub iteration: u32,
    /// Episode index within the trial's iteration (evaluation episodes
    /// have their own index space, see [`ActionMode`]).
    pub episode: u64,
    /// The context.
    pub context: Vec<f64>,
    /// Index of the policy snapshot in the batch.
    pub policy: u32,
    /// Sample or mean.
    pub mode: ActionMode,
}

/// Episodes with the snapshots they refer to.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeBatch {
    /// The run's seed.
    pub seed: u64,
    /// Policy snapshots, referred to by [`EpisodeSpec::policy`].
    pub policies: Vec<PolicySnapshot>,
    /// The episodes.
    pub episodes: Vec<EpisodeSpec>,
}

/// What came of one episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    /// Trial.
    pub trial: u32,
    /// Iteration.
    pub iteration: u32,
    /// Episode index.
    pub episode: u64,
    /// The action that was run (empty if none could be drawn).
    pub action: Vec<f64>,
    /// Reward and diagnostics, or why the episode failed.
    pub outcome: Result<EpisodeOutcome, EpisodeFailure>,
}

/// A finished episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeOutcome {
    /// The return.
    pub reward: f64,
    /// Task diagnostics, in the task's declared order.
    pub diagnostics: Vec<f64>,
}

/// Why an episode produced no reward.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize, thiserror::Error)]
#[non_exhaustive]
pub enum EpisodeFailure {
    /// The spec names a snapshot that is not in the batch.
    #[error("episode refers to policy {0}, which the batch does not have")]
    UnknownPolicy(u32),
    /// The snapshot could not be sampled at the context.
    #[error("could not draw the action: {0}")]
    Sampling(String),
    /// The environment refused or failed.
    #[error("environment failed: {0}")]
    Environment(String),
    /// The task returned a NaN or infinite reward or diagnostic: an outcome
    /// of the episode (the same inputs give it again), kept out of the
    /// update like any failure. The text says which number, e.g.
    /// `"reward is NaN"`.
    #[error("the task returned a non-finite number: {0}")]
    NonFinite(String),
}

impl EpisodeResult {
    /// The reward, if the episode finished with a finite one.
    #[must_use]
    pub fn finite_reward(&self) -> Option<f64> {
        self.outcome.as_ref().ok().map(|o| o.reward).filter(|r| r.is_finite())
    }
}
