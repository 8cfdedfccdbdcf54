//! One trial of an experiment: its state between iterations and the steps
//! of an iteration. Computation only (the clock is read for the step
//! profile, around calls into the math core); the runner does the I/O.

use std::time::Instant;

use curio_proto::{
    ActionMode, EpisodeResult, EpisodeSpec, FeatureError, FeatureMap, PolicySnapshot, Purpose, StreamKey,
};
use faer::Mat;
use serde::{Deserialize, Serialize};

use crate::core::active_reps::{ActiveRepsError, ActiveRepsParams, ContextData, ContextDistribution};
use crate::core::context_box::{ContextBox, ContextBoxError};
use crate::core::exec::{Executor, Sequential};
use crate::core::kde::{BandwidthRule, Kde, KdeError};
use crate::core::linalg::to_row_major;
use crate::core::local_reps::LocalRepsError;
use crate::core::policy::{ConditionalGmm, Gmm, LinearGaussian, PolicyError};
use crate::core::reps::{DualSolver, DualStart, RepsError, RepsProblem, RepsSolution};
use crate::core::retention::{LocalActivation, RetentionError};
use crate::core::sagg_riac::{SaggRiac, SaggRiacError, SaggRiacParams};
use crate::core::samples::{Sample, SampleError, TrainingSet};
use crate::core::stats::{self, mean_std};
use crate::experiment::{ActiveMode, ContextSampler, Experiment, PolicyLearner, PolicyModel};

/// How a learner step runs: the executor of its independent work (mixture
/// components, LocalREPS queries) and where its time goes. The executor
/// decides only which thread runs which task, never what is computed.
pub struct Step<'a> {
    /// Runs the step's independent tasks.
    pub exec: &'a dyn Executor,
    /// Accumulates the step's wall time by stage.
    pub profile: &'a mut StepProfile,
}

impl std::fmt::Debug for Step<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Step").field("width", &self.exec.width()).field("profile", &self.profile).finish()
    }
}

impl<'a> Step<'a> {
    /// Every task on the caller's thread.
    pub fn sequential(profile: &'a mut StepProfile) -> Self {
        Self { exec: &Sequential, profile }
    }
}

/// Wall time of a trial's learner steps by stage, in seconds. The clock is
/// read here, around the calls into the math core, never inside it.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepProfile {
    /// The REPS dual (features, problem, solve).
    pub dual: f64,
    /// The policy fit (the weighted EM of a mixture).
    pub fit: f64,
    /// LocalREPS: every query's dual and local fit.
    pub local: f64,
    /// The ActiveREPS context step.
    pub context_step: f64,
    /// Policy snapshots for the workers.
    pub snapshot: f64,
    /// Drawing the training contexts.
    pub sampling: f64,
}

impl StepProfile {
    /// Adds `other` stage by stage.
    pub fn add(&mut self, other: &Self) {
        self.dual += other.dual;
        self.fit += other.fit;
        self.local += other.local;
        self.context_step += other.context_step;
        self.snapshot += other.snapshot;
        self.sampling += other.sampling;
    }

    /// The total.
    #[must_use]
    pub fn total(&self) -> f64 {
        self.dual + self.fit + self.local + self.context_step + self.snapshot + self.sampling
    }
}

/// Evaluation episodes get indices from here on, apart from training ones.
pub(crate) const EVAL_INDEX_BASE: u64 = 1 << 40;

/// The `GMM_INIT` index of a warm-started LocalREPS batch's shared fit is
/// this plus the batch's first episode index (0 or [`EVAL_INDEX_BASE`]).
pub(crate) const SHARED_FIT_INDEX: u64 = 1 << 41;

/// The experiment keys of an ActiveREPS context draw.
const ACTIVE_SAMPLER_KEYS: &str =
    "contexts.sampler, contexts.fixed_dims, contexts.kde_bandwidth, contexts.exploration";

/// The experiment keys of the SAGG-RIAC sampler.
const SAGG_RIAC_KEYS: &str = "contexts.region_max_points, contexts.window";

/// Why an iteration failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TrialError {
    /// The policy update failed.
    #[error(
        "trial {trial}, iteration {iteration}: REPS failed: {cause} (experiment keys: policy.epsilon, policy.features, policy.solver)"
    )]
    Reps {
        /// Trial.
        trial: u32,
        /// Iteration.
        iteration: u32,
        /// Cause.
        cause: RepsError,
    },
    /// LocalREPS failed at a context.
    #[error(
        "trial {trial}, iteration {iteration}: LocalREPS failed: {cause} (experiment keys: policy.epsilon, policy.bandwidth, policy.features, policy.model)"
    )]
    LocalReps {
        /// Trial.
        trial: u32,
        /// Iteration.
        iteration: u32,
        /// Cause.
        cause: LocalRepsError,
    },
    /// The policy fit failed.
    #[error(
        "trial {trial}, iteration {iteration}: policy fit failed: {cause} (experiment keys: policy.model, policy.components, policy.covariance_regulariser, policy.ridge, policy.init_std)"
    )]
    Policy {
        /// Trial.
        trial: u32,
        /// Iteration.
        iteration: u32,
        /// Cause.
        cause: PolicyError,
    },
    /// Samples could not be stored.
    #[error("trial {trial}: {cause} (experiment keys: training_set)")]
    Samples {
        /// Trial.
        trial: u32,
        /// Cause.
        cause: SampleError,
    },
    /// A step of the trial panicked (a defect of curio: please report it
    /// with the experiment file).
    #[error("trial {trial}, iteration {iteration}: the learner panicked: {message}")]
    Panicked {
        /// Trial.
        trial: u32,
        /// Iteration.
        iteration: u32,
        /// The panic's message.
        message: String,
    },
    /// The context sampler or the retention rule failed.
    #[error("trial {trial}, iteration {iteration}: {cause} (experiment keys: {keys})")]
    Contexts {
        /// Trial.
        trial: u32,
        /// Iteration.
        iteration: u32,
        /// What failed.
        cause: ContextError,
        /// The experiment keys that shape the failed step.
        keys: &'static str,
    },
}

/// Which part of a trial's context handling failed, with its own error.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ContextError {
    /// The task's context box is unusable.
    #[error("the task's context box: {0}")]
    Box(#[from] ContextBoxError),
    /// The ActiveREPS context distribution or its context step.
    #[error("context sampler failed: {0}")]
    ActiveReps(#[from] ActiveRepsError),
    /// The weighted KDE of the ActiveREPS contexts.
    #[error("context sampler failed: {0}")]
    Kde(#[from] KdeError),
    /// The SAGG-RIAC regions.
    #[error("context sampler failed: {0}")]
    SaggRiac(#[from] SaggRiacError),
    /// The local-activation retention rule.
    #[error("retention rule failed: {0}")]
    Retention(#[from] RetentionError),
}

/// A global policy in serialisable form (exact parameters, row-major).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum PolicyState {
    /// `N(K φ(s), Σ)`.
    LinearGaussian {
        /// Mean features.
        features: FeatureMap,
        /// Context dimension.
        context_dim: usize,
        /// Action dimension.
        action_dim: usize,
        /// `K`, row-major.
        gain: Vec<f64>,
        /// `Σ`, row-major.
        cov: Vec<f64>,
    },
    /// A joint mixture over `(s, a)`.
    Gmm {
        /// Context dimension.
        context_dim: usize,
        /// Mixing weights.
        weights: Vec<f64>,
        /// Means.
        means: Vec<Vec<f64>>,
        /// Covariances, row-major.
        covs: Vec<Vec<f64>>,
    },
}

/// The rows of the training set's samples, kept from one iteration to
/// the next in one column-major matrix: a sample's row is written once,
/// when its sample enters the set, and copied after that, a run of kept
/// samples a slice of each column at a time (the set keeps its samples in
/// the order they came, so the kept rows and the samples are walked side
/// by side). What the matrix holds is what writing every row again would
/// give, bit for bit.
#[derive(Debug)]
struct KeptRows {
    /// `(iteration, episode)` of each row's sample, in the set's order
    /// (which is that of the keys).
    keys: Vec<SampleKey>,
    /// One row per key.
    values: Mat<f64>,
    /// Rows written so far.
    #[cfg(test)]
    written: usize,
}

impl Default for KeptRows {
    fn default() -> Self {
        Self {
            keys: Vec::new(),
            values: Mat::new(),
            #[cfg(test)]
            written: 0,
        }
    }
}

/// Where a run of a new matrix's rows comes from.
#[derive(Clone, Copy)]
enum RowsFrom {
    /// The last matrix's, from this row on.
    Kept(usize),
    /// The rows written in this update, from this one on.
    Written(usize),
}

impl KeptRows {
    /// Forgets every row.
    fn clear(&mut self) {
        self.keys.clear();
        self.values = Mat::new();
    }

    /// Makes the matrix that of `training`'s samples, `width` values a
    /// sample, oldest first: a kept sample's row is copied, a new one is
    /// what `write` puts in a row of zeros. Every row is written again when
    /// `width` is not the last matrix's.
    fn update<E>(
        &mut self,
        training: &TrainingSet,
        width: usize,
        mut write: impl FnMut(&Sample, &mut [f64]) -> Result<(), E>,
    ) -> Result<(), E> {
        if self.values.ncols() != width {
            self.clear();
        }
        let mut runs: Vec<(RowsFrom, usize)> = Vec::new();
        let mut written = Vec::new();
        let mut n_written = 0;
        let mut keys = Vec::with_capacity(training.len());
        let mut old = 0;
        for sample in training.iter() {
            let key = (sample.iteration, sample.episode);
            while self.keys.get(old).is_some_and(|k| *k < key) {
                old += 1;
            }
            let from = if self.keys.get(old) == Some(&key) {
                old += 1;
                RowsFrom::Kept(old - 1)
            } else {
                written.resize((n_written + 1) * width, 0.0);
                write(sample, &mut written[n_written * width..])?;
                n_written += 1;
                #[cfg(test)]
                {
                    self.written += 1;
                }
                RowsFrom::Written(n_written - 1)
            };
            match (runs.last_mut(), from) {
                (Some((RowsFrom::Kept(first), len)), RowsFrom::Kept(k)) if *first + *len == k => *len += 1,
                (Some((RowsFrom::Written(first), len)), RowsFrom::Written(w)) if *first + *len == w => {
                    *len += 1
                }
                _ => runs.push((from, 1)),
            }
            keys.push(key);
        }
        let mut values = Mat::<f64>::zeros(keys.len(), width);
        for j in 0..width {
            let col = values.col_as_slice_mut(j);
            let mut row = 0;
            for &(from, len) in &runs {
                let out = &mut col[row..row + len];
                match from {
                    RowsFrom::Kept(k) => out.copy_from_slice(&self.values.col_as_slice(j)[k..k + len]),
                    RowsFrom::Written(w) => {
                        for (i, x) in out.iter_mut().enumerate() {
                            *x = written[(w + i) * width + j];
                        }
                    }
                }
                row += len;
            }
        }
        self.keys = keys;
        self.values = values;
        Ok(())
    }

    /// The matrix of the last update.
    fn matrix(&self) -> &Mat<f64> {
        &self.values
    }
}

/// The feature rows `φ(s_i)` of the REPS dual for the training set's
/// samples, kept from one iteration to the next: a sample's row depends
/// only on its context and the experiment's feature map, so it is computed
/// once, when its sample enters the set, by [`FeatureMap::eval_into`] as
/// [`feature_matrix`](crate::core::features::feature_matrix) computes it
/// (the same bits).
///
/// A cache and nothing more: it is not saved with a checkpoint (a resumed
/// trial computes its rows again), a clone starts empty (a checkpoint's
/// copy of a trial carries none), and two trials compare equal whatever
/// their caches hold.
#[derive(Default)]
pub struct FeatureRows {
    /// The map the rows are of.
    map: Option<FeatureMap>,
    rows: KeptRows,
}

/// A sample's `(iteration, episode)`.
type SampleKey = (u32, u64);

impl FeatureRows {
    /// `Φ` (`N × d`) of the samples of `training`, oldest first, under
    /// `map`; a row not kept is computed, and every row when the map is
    /// not the one the kept rows are of.
    fn matrix(&mut self, map: &FeatureMap, training: &TrainingSet) -> Result<&Mat<f64>, FeatureError> {
        let ds = training.context_dim();
        map.validate(ds)?;
        if self.map.as_ref() != Some(map) {
            self.rows.clear();
            self.map = Some(map.clone());
        }
        self.rows.update(training, map.n_features(ds), |sample, row| map.eval_into(&sample.context, row))?;
        Ok(self.rows.matrix())
    }
}

/// The joint data `[s, a]` of the training set's samples (what
/// [`TrainingSet::joint`] gives), kept from one iteration to the next for
/// a mixture policy's fit: a cache as [`FeatureRows`] is.
#[derive(Default)]
pub struct JointRows(KeptRows);

impl JointRows {
    /// The joint matrix of `training`, oldest first.
    fn matrix(&mut self, training: &TrainingSet) -> &Mat<f64> {
        let width = training.context_dim() + training.action_dim();
        let copy = |sample: &Sample, row: &mut [f64]| {
            for (x, v) in row.iter_mut().zip(sample.context.iter().chain(&sample.action)) {
                *x = *v;
            }
            Ok::<(), std::convert::Infallible>(())
        };
        match self.0.update(training, width, copy) {
            Ok(()) => self.0.matrix(),
            Err(never) => match never {},
        }
    }
}

impl Clone for JointRows {
    fn clone(&self) -> Self {
        Self::default()
    }
}

impl PartialEq for JointRows {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

impl std::fmt::Debug for JointRows {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("JointRows").field("rows", &self.0.keys.len()).finish()
    }
}

impl Clone for FeatureRows {
    fn clone(&self) -> Self {
        Self::default()
    }
}

impl PartialEq for FeatureRows {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

impl std::fmt::Debug for FeatureRows {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FeatureRows").field("rows", &self.rows.keys.len()).finish()
    }
}

/// The last snapshot of a mixture policy and the policy it was made from.
/// An iteration's evaluation and the next iteration's training sample the
/// same policy, and a mixture's snapshot (its conditional, every
/// component's blocks factored) costs a tenth of its fit: the second asks
/// for the snapshot of a policy with the same bits as the first's and gets
/// a copy. Keyed by every bit of the policy, not by when it changed, so a
/// policy set in any way gets its own snapshot, and whether the cache
/// holds one never changes a result (a `-0.0` is not a `0.0` here). A
/// linear-Gaussian snapshot costs little and is made each time.
///
/// A cache as [`FeatureRows`] is: not saved with a checkpoint, empty in a
/// clone, equal to any other.
#[derive(Default)]
pub struct SnapshotMemo(std::sync::Mutex<Option<(PolicyState, PolicySnapshot)>>);

impl SnapshotMemo {
    /// The snapshot of `policy`: the kept one if it was made from a policy
    /// with the same bits, else `make`'s, kept in its place.
    fn get(
        &self,
        policy: &PolicyState,
        make: impl FnOnce() -> Result<PolicySnapshot, PolicyError>,
    ) -> Result<PolicySnapshot, PolicyError> {
        if !matches!(policy, PolicyState::Gmm { .. }) {
            return make();
        }
        let mut kept = self.0.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some((from, snapshot)) = kept.as_ref()
            && same_bits(from, policy)
        {
            return Ok(snapshot.clone());
        }
        let snapshot = make()?;
        *kept = Some((policy.clone(), snapshot.clone()));
        Ok(snapshot)
    }
}

/// Whether two mixture policies have the same shape and every number the
/// same bits.
fn same_bits(a: &PolicyState, b: &PolicyState) -> bool {
    fn bits(x: &[f64], y: &[f64]) -> bool {
        x.len() == y.len() && x.iter().zip(y).all(|(u, v)| u.to_bits() == v.to_bits())
    }
    fn all(x: &[Vec<f64>], y: &[Vec<f64>]) -> bool {
        x.len() == y.len() && x.iter().zip(y).all(|(u, v)| bits(u, v))
    }
    match (a, b) {
        (
            PolicyState::Gmm { context_dim: c, weights: w, means: m, covs: s },
            PolicyState::Gmm { context_dim: d, weights: v, means: n, covs: t },
        ) => c == d && bits(w, v) && all(m, n) && all(s, t),
        _ => false,
    }
}

impl Clone for SnapshotMemo {
    fn clone(&self) -> Self {
        Self::default()
    }
}

impl PartialEq for SnapshotMemo {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

impl std::fmt::Debug for SnapshotMemo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let kept = self.0.lock().map(|k| k.is_some()).unwrap_or(false);
        f.debug_struct("SnapshotMemo").field("kept", &kept).finish()
    }
}

fn from_row_major(v: &[f64], rows: usize, cols: usize) -> Mat<f64> {
    Mat::from_fn(rows, cols, |i, j| v[i * cols + j])
}

impl PolicyState {
    fn from_linear(p: &LinearGaussian, features: FeatureMap) -> Self {
        Self::LinearGaussian {
            features,
            context_dim: p.context_dim(),
            action_dim: p.action_dim(),
            gain: to_row_major(p.gain()),
            cov: to_row_major(p.covariance()),
        }
    }

    fn from_gmm(g: &Gmm, context_dim: usize) -> Self {
        Self::Gmm {
            context_dim,
            weights: g.weights().to_vec(),
            means: g.means().to_vec(),
            covs: g.covariances().iter().map(|c| to_row_major(c.as_ref())).collect(),
        }
    }

    /// The snapshot workers sample from.
    ///
    /// # Errors
    /// If the parameters do not form a valid policy.
    pub fn snapshot(&self) -> Result<PolicySnapshot, PolicyError> {
        self.snapshot_with(&Sequential)
    }

    /// [`snapshot`](Self::snapshot) with a mixture's conditional components
    /// run as tasks of `exec`: the same bits.
    ///
    /// # Errors
    /// As [`snapshot`](Self::snapshot).
    pub fn snapshot_with(&self, exec: &dyn Executor) -> Result<PolicySnapshot, PolicyError> {
        match self {
            Self::LinearGaussian { features, context_dim, action_dim, gain, cov } => {
                let m = features.n_features(*context_dim);
                let p = LinearGaussian::new(
                    features.clone(),
                    *context_dim,
                    from_row_major(gain, *action_dim, m),
                    from_row_major(cov, *action_dim, *action_dim),
                )?;
                Ok(PolicySnapshot::LinearGaussian(p.snapshot()))
            }
            Self::Gmm { context_dim, weights, means, covs } => Ok(PolicySnapshot::ConditionalGmm(
                ConditionalGmm::from_joint(weights, means, covs, *context_dim, exec)?.snapshot(),
            )),
        }
    }
}

/// Everything a trial carries from one iteration to the next.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrialState {
    /// Trial number.
    pub trial: u32,
    /// The next iteration to run.
    pub next_iteration: u32,
    /// The training set.
    pub training: TrainingSet,
    /// The current global policy (REPS), or the initial one (LocalREPS).
    pub policy: PolicyState,
    /// Every training reward so far, in iteration and episode order.
    pub rewards: Vec<f64>,
    /// Training episodes run so far (including excluded ones).
    pub episodes: u64,
    /// The policies of the last evaluation (for the digest).
    pub last_eval_policies: Vec<PolicySnapshot>,
    /// Mean reward of the last evaluation.
    pub last_eval_reward: f64,
    /// What the context sampler carries between iterations.
    pub contexts: ContextState,
    /// The policy dual's last solution, where the next one starts (REPS
    /// with the global policy; `None` before the first, or after one whose
    /// bound was inactive).
    pub dual_start: Option<DualStart>,
    /// The REPS dual's feature rows of the training set (a cache).
    #[serde(skip)]
    pub feature_rows: FeatureRows,
    /// A mixture policy's joint data of the training set (a cache).
    #[serde(skip)]
    pub joint_rows: JointRows,
    /// The global policy's last snapshot (a cache).
    #[serde(skip)]
    pub snapshots: SnapshotMemo,
}

/// The context sampler's state, in serialisable form.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum ContextState {
    /// Uniform sampling: nothing to remember.
    Uniform,
    /// ActiveREPS: uniform until the first context step, then the weighted
    /// KDE it produced (points, weights, bandwidth rebuild it exactly).
    Active {
        /// KDE points (empty while uniform).
        points: Vec<Vec<f64>>,
        /// KDE weights.
        weights: Vec<f64>,
        /// KDE bandwidth per dimension.
        bandwidth: Vec<f64>,
        /// `(η, KL)` of the last context step.
        last: Option<(f64, f64)>,
    },
    /// SAGG-RIAC: every `(context, reward)` so far, in order; the regions
    /// are rebuilt from them.
    SaggRiac {
        /// The history.
        history: Vec<(Vec<f64>, f64)>,
    },
}

/// The work of an iteration's REPS duals: the policy's, the context
/// step's and every LocalREPS query's, summed (the same on every host and
/// thread count).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DualCount {
    /// Solver iterations (Newton steps, or the conic solver's).
    pub iterations: usize,
    /// Evaluations of the dual: values, gradients and Hessians (0 for the
    /// conic solver, which never evaluates the dual function itself).
    pub evaluations: usize,
}

impl DualCount {
    /// Adds the work behind `sol`.
    pub fn add(&mut self, sol: &RepsSolution) {
        let e = sol.evaluations;
        self.iterations += sol.iterations;
        self.evaluations += e.cost + e.gradient + e.hessian;
    }
}

/// What one iteration of a trial reports.
#[derive(Clone, Debug, PartialEq)]
pub struct IterationReport {
    /// Iteration.
    pub iteration: u32,
    /// Mean training reward over the finite episodes.
    pub train_reward_mean: f64,
    /// Mean eval reward.
    pub eval_reward_mean: f64,
    /// Standard deviation of the eval rewards.
    pub eval_reward_std: f64,
    /// η of the policy update (mean over queries for LocalREPS).
    pub eta: f64,
    /// KL of the policy update's weights (mean over queries for LocalREPS).
    pub kl: f64,
    /// Samples in the training set after the update.
    pub samples: usize,
    /// The work of this iteration's duals.
    pub dual: DualCount,
    /// `(episode, context, reward)` of the training episodes (reward NaN if
    /// excluded).
    pub contexts: Vec<(u64, Vec<f64>, f64)>,
    /// Episodes excluded because their reward was not finite or they failed.
    pub excluded: Vec<(u64, String)>,
}

/// A prepared batch of one trial: snapshots and episode specs (with policy
/// indices local to this list).
#[derive(Clone, Debug, Default)]
pub struct Prepared {
    /// Snapshots.
    pub policies: Vec<PolicySnapshot>,
    /// Episodes.
    pub episodes: Vec<EpisodeSpec>,
    /// `(η, KL)` of the LocalREPS solves behind the policies.
    pub local_stats: Vec<(f64, f64)>,
    /// The work of those solves.
    pub local_dual: DualCount,
}

/// The trial's fixed evaluation contexts: seeded, uniform, the same every
/// iteration.
///
/// # Errors
/// If the task's context box is not valid.
pub(crate) fn eval_contexts(exp: &Experiment, trial: u32) -> Result<Vec<Vec<f64>>, TrialError> {
    let bounds = context_box(exp, trial, 0)?;
    Ok((0..u64::from(exp.file.evaluation.contexts))
        .map(|i| {
            bounds.sample_uniform(
                &mut StreamKey::new(exp.file.seed, trial, 0, Purpose::EVAL_CONTEXT, i).stream(),
            )
        })
        .collect())
}

fn context_box(exp: &Experiment, trial: u32, iteration: u32) -> Result<ContextBox, TrialError> {
    ContextBox::new(exp.context_low.clone(), exp.context_high.clone()).map_err(|e| TrialError::Contexts {
        trial,
        iteration,
        cause: e.into(),
        keys: "task.id",
    })
}

impl TrialState {
    /// A fresh trial with the initial policy.
    ///
    /// # Errors
    /// If the initial policy or the training set cannot be built.
    pub fn new(exp: &Experiment, trial: u32) -> Result<Self, TrialError> {
        let ds = exp.context_dim();
        let policy = LinearGaussian::isotropic(FeatureMap::Linear, ds, &exp.init_mean, &exp.init_std)
            .map_err(|cause| TrialError::Policy { trial, iteration: 0, cause })?;
        Ok(Self {
            trial,
            next_iteration: 0,
            training: TrainingSet::new(ds, exp.action_dim, exp.retention.max_samples)
                .map_err(|cause| TrialError::Samples { trial, cause })?,
            policy: PolicyState::from_linear(&policy, FeatureMap::Linear),
            rewards: Vec::new(),
            episodes: 0,
            last_eval_policies: Vec::new(),
            last_eval_reward: f64::NAN,
            contexts: match exp.contexts {
                ContextSampler::Uniform => ContextState::Uniform,
                ContextSampler::ActiveReps { .. } => ContextState::Active {
                    points: Vec::new(),
                    weights: Vec::new(),
                    bandwidth: Vec::new(),
                    last: None,
                },
                ContextSampler::SaggRiac { .. } => ContextState::SaggRiac { history: Vec::new() },
            },
            dual_start: None,
            feature_rows: FeatureRows::default(),
            joint_rows: JointRows::default(),
            snapshots: SnapshotMemo::default(),
        })
    }

    fn policy_error(&self, cause: PolicyError) -> TrialError {
        TrialError::Policy { trial: self.trial, iteration: self.next_iteration, cause }
    }

    /// Policies at `queries` (LocalREPS) or the global one, as snapshots with
    /// one episode spec per query.
    fn policies_at(
        &self,
        exp: &Experiment,
        queries: &[Vec<f64>],
        first_index: u64,
        mode: ActionMode,
        step: &mut Step<'_>,
    ) -> Result<Prepared, TrialError> {
        let (trial, iteration) = (self.trial, self.next_iteration);
        let spec = |k: usize, context: Vec<f64>, policy: u32| EpisodeSpec {
            trial,
            iteration,
            episode: first_index + k as u64,
            context,
            policy,
            mode,
        };
        match &exp.learner {
            PolicyLearner::LocalReps(local) if !self.training.is_empty() => {
                let contexts = self.training.contexts();
                let actions = self.training.actions();
                let rewards = self.training.rewards();
                let init = |index| {
                    StreamKey::new(exp.file.seed, trial, iteration, Purpose::GMM_INIT, index).stream()
                };
                let started = Instant::now();
                let solutions = local
                    .solve_batch_with(
                        contexts.as_ref(),
                        actions.as_ref(),
                        &rewards,
                        queries,
                        &mut init(SHARED_FIT_INDEX + first_index),
                        |k| init(first_index + k as u64),
                        step.exec,
                    )
                    .map_err(|cause| TrialError::LocalReps { trial, iteration, cause })?;
                step.profile.local += started.elapsed().as_secs_f64();
                let started = Instant::now();
                let mut out = Prepared::default();
                for (k, (q, sol)) in queries.iter().zip(solutions).enumerate() {
                    out.policies.push(sol.policy.snapshot().map_err(|e| self.policy_error(e))?);
                    out.local_stats.push((sol.reps.eta, sol.reps.kl));
                    out.local_dual.add(&sol.reps);
                    out.episodes.push(spec(k, q.clone(), k as u32));
                }
                step.profile.snapshot += started.elapsed().as_secs_f64();
                Ok(out)
            }
            _ => {
                let started = Instant::now();
                let snapshot = self
                    .snapshots
                    .get(&self.policy, || self.policy.snapshot_with(step.exec))
                    .map_err(|e| self.policy_error(e))?;
                step.profile.snapshot += started.elapsed().as_secs_f64();
                Ok(Prepared {
                    policies: vec![snapshot],
                    episodes: queries.iter().enumerate().map(|(k, q)| spec(k, q.clone(), 0)).collect(),
                    local_stats: Vec::new(),
                    local_dual: DualCount::default(),
                })
            }
        }
    }

    /// Step 1: the contexts and policies of this iteration's training
    /// episodes.
    ///
    /// # Errors
    /// LocalREPS or policy failures.
    pub fn prepare_training(&self, exp: &Experiment) -> Result<Prepared, TrialError> {
        self.prepare_training_with(exp, &mut Step::sequential(&mut StepProfile::default()))
    }

    /// [`prepare_training`](Self::prepare_training) with the independent
    /// work of `step`'s executor and its time recorded in its profile.
    ///
    /// # Errors
    /// LocalREPS or policy failures.
    pub fn prepare_training_with(
        &self,
        exp: &Experiment,
        step: &mut Step<'_>,
    ) -> Result<Prepared, TrialError> {
        let started = Instant::now();
        let contexts = self.training_contexts(exp)?;
        step.profile.sampling += started.elapsed().as_secs_f64();
        self.policies_at(exp, &contexts, 0, ActionMode::Sample, step)
    }

    /// A failure of the context sampler (`keys` are the experiment keys
    /// that shape it).
    fn context_error(&self, keys: &'static str, cause: impl Into<ContextError>) -> TrialError {
        TrialError::Contexts { trial: self.trial, iteration: self.next_iteration, cause: cause.into(), keys }
    }

    fn context_box(&self, exp: &Experiment) -> Result<ContextBox, TrialError> {
        context_box(exp, self.trial, self.next_iteration)
    }

    /// The contexts of this iteration's training episodes. Episode `e` draws
    /// from the stream `(seed, trial, iteration, CONTEXT, e)` (SAGG-RIAC:
    /// `SAGG_RIAC`); fixed dimensions of ActiveREPS, which the task would
    /// choose, come uniformly from `(…, CONTEXT, e + 2⁴⁰)`.
    fn training_contexts(&self, exp: &Experiment) -> Result<Vec<Vec<f64>>, TrialError> {
        let (seed, trial, iteration) = (exp.file.seed, self.trial, self.next_iteration);
        let key = |purpose, e| StreamKey::new(seed, trial, iteration, purpose, e);
        let episodes = 0..u64::from(exp.file.episodes);
        match (&exp.contexts, &self.contexts) {
            (
                ContextSampler::ActiveReps { fixed_dims, exploration, .. },
                ContextState::Active { points, weights, bandwidth, .. },
            ) => {
                let bounds = self.context_box(exp)?;
                let uniform = ContextDistribution::uniform(bounds.clone(), fixed_dims.clone())
                    .map_err(|e| self.context_error(ACTIVE_SAMPLER_KEYS, e))?;
                let distribution = if points.is_empty() {
                    ContextDistribution::uniform(bounds, fixed_dims.clone())
                        .map_err(|e| self.context_error(ACTIVE_SAMPLER_KEYS, e))?
                } else {
                    let pts = Mat::from_fn(points.len(), exp.context_dim(), |i, j| points[i][j]);
                    let kde = Kde::new(pts.as_ref(), weights, bandwidth)
                        .map_err(|e| self.context_error(ACTIVE_SAMPLER_KEYS, e))?;
                    ContextDistribution::Kde { kde, bounds, fixed_dims: fixed_dims.clone() }
                };
                episodes
                    .map(|e| {
                        let mut task = key(Purpose::CONTEXT, e + EVAL_INDEX_BASE).stream();
                        let fixed: Vec<f64> = fixed_dims
                            .iter()
                            .map(|&j| task.uniform_in(exp.context_low[j], exp.context_high[j]))
                            .collect();
                        // The exploration coin has a stream of its own, so that
                        // without exploration the draws are the thesis' exactly.
                        let explore = *exploration > 0.0
                            && key(Purpose::CONTEXT, e + 2 * EVAL_INDEX_BASE).stream().uniform()
                                < *exploration;
                        let source = if explore { &uniform } else { &distribution };
                        source
                            .sample(&mut key(Purpose::CONTEXT, e).stream(), Some(&fixed))
                            .map_err(|e| self.context_error(ACTIVE_SAMPLER_KEYS, e))
                    })
                    .collect()
            }
            (ContextSampler::SaggRiac { .. }, ContextState::SaggRiac { history }) => {
                let sampler = self.sagg_riac(exp, history)?;
                Ok(episodes
                    .map(|e| sampler.sample(&mut key(Purpose::SAGG_RIAC, e).stream()).context)
                    .collect())
            }
            _ => {
                let bounds = self.context_box(exp)?;
                Ok(episodes.map(|e| bounds.sample_uniform(&mut key(Purpose::CONTEXT, e).stream())).collect())
            }
        }
    }

    /// The SAGG-RIAC regions, rebuilt from the history.
    fn sagg_riac(&self, exp: &Experiment, history: &[(Vec<f64>, f64)]) -> Result<SaggRiac, TrialError> {
        let ContextSampler::SaggRiac { region_max_points, window } = exp.contexts else {
            unreachable!("only called for SAGG-RIAC")
        };
        let params = SaggRiacParams::new()
            .max_points(region_max_points)
            .and_then(|p| p.window(window))
            .map_err(|e| self.context_error(SAGG_RIAC_KEYS, e))?;
        let mut sampler = SaggRiac::new(params, self.context_box(exp)?);
        for (c, r) in history {
            sampler.record(c, *r).map_err(|e| self.context_error(SAGG_RIAC_KEYS, e))?;
        }
        Ok(sampler)
    }

    /// The ActiveREPS context step at the end of an iteration: `V̂_old` from
    /// the previous iteration's samples, the dual over the training set, the
    /// weighted KDE for the next iteration. Returns the weights over the
    /// training set (mode B fits the policy with them) with `(η, KL)`.
    /// ActiveREPS' context step: `(weights, η, KL)` and adds the dual's
    /// work to `dual`; `None` without one.
    fn context_step(
        &mut self,
        exp: &Experiment,
        dual: &mut DualCount,
        exec: &dyn Executor,
    ) -> Result<Option<(Vec<f64>, f64, f64)>, TrialError> {
        let ContextSampler::ActiveReps { epsilon, kde_bandwidth, fixed_dims, features, .. } = &exp.contexts
        else {
            return Ok(None);
        };
        let iteration = self.next_iteration;
        let previous: Vec<&Sample> =
            self.training.iter().filter(|s| iteration >= 1 && s.iteration == iteration - 1).collect();
        if previous.len() < 2 {
            return Ok(None);
        }
        let ds = exp.context_dim();
        let prev_contexts = Mat::from_fn(previous.len(), ds, |i, j| previous[i].context[j]);
        let prev_returns: Vec<f64> = previous.iter().map(|s| s.reward).collect();
        let contexts = self.training.contexts();
        let rewards = self.training.rewards();
        let mut params =
            ActiveRepsParams::new(*epsilon).map_err(|e| self.context_error("contexts.epsilon", e))?;
        if let Some(f) = features {
            params = params
                .fixed(fixed_dims.clone(), f.clone())
                .map_err(|e| self.context_error("contexts.fixed_dims, contexts.features", e))?;
        }
        params = params.bandwidth(match kde_bandwidth {
            Some(h) => BandwidthRule::Fixed(vec![*h]),
            None => BandwidthRule::cross_validated(),
        });
        let bounds = self.context_box(exp)?;
        let mut folds =
            StreamKey::new(exp.file.seed, self.trial, iteration, Purpose::CROSS_VALIDATION, 0).stream();
        let step = params
            .context_step_with(
                ContextData::new(prev_contexts.as_ref(), &prev_returns),
                ContextData::new(contexts.as_ref(), &rewards),
                &bounds,
                &mut folds,
                exec,
            )
            .map_err(|e: ActiveRepsError| {
                let keys = match &e {
                    ActiveRepsError::Kde(KdeError::TooFewForCv { .. }) => {
                        "contexts.kde_bandwidth, episodes, training_set"
                    }
                    ActiveRepsError::Kde(_) => "contexts.kde_bandwidth",
                    ActiveRepsError::Gp(_) => {
                        "episodes (the value model is fitted to the previous iteration's)"
                    }
                    ActiveRepsError::Reps(_) => "contexts.epsilon, contexts.features",
                    _ => "contexts",
                };
                self.context_error(keys, e)
            })?;
        let (eta, kl) = (step.reps.eta, step.reps.kl);
        dual.add(&step.reps);
        if let ContextDistribution::Kde { kde, .. } = &step.distribution {
            let pts = kde.points();
            self.contexts = ContextState::Active {
                points: (0..pts.nrows()).map(|i| (0..pts.ncols()).map(|j| pts[(i, j)]).collect()).collect(),
                weights: kde.weights().to_vec(),
                bandwidth: kde.bandwidth().to_vec(),
                last: Some((eta, kl)),
            };
        }
        Ok(Some((step.weights, eta, kl)))
    }

    /// Step 2: takes the training results (ordered by episode), updates the
    /// training set and the policy. Returns `(η, KL)`, the train reward mean
    /// and the per-episode context records.
    ///
    /// # Errors
    /// REPS or fit failures.
    pub fn absorb_training(
        &mut self,
        exp: &Experiment,
        prepared: &Prepared,
        results: &[EpisodeResult],
    ) -> Result<IterationReport, TrialError> {
        self.absorb_training_with(exp, prepared, results, &mut Step::sequential(&mut StepProfile::default()))
    }

    /// [`absorb_training`](Self::absorb_training) with the independent work
    /// of `step`'s executor and its time recorded in its profile.
    ///
    /// # Errors
    /// REPS or fit failures.
    pub fn absorb_training_with(
        &mut self,
        exp: &Experiment,
        prepared: &Prepared,
        results: &[EpisodeResult],
        step: &mut Step<'_>,
    ) -> Result<IterationReport, TrialError> {
        let iteration = self.next_iteration;
        let mut batch = Vec::with_capacity(results.len());
        let mut contexts = Vec::with_capacity(results.len());
        let mut excluded = Vec::new();
        for (spec, r) in prepared.episodes.iter().zip(results) {
            debug_assert_eq!(spec.episode, r.episode);
            self.episodes += 1;
            match (&r.outcome, r.finite_reward()) {
                (Ok(_), Some(reward)) => {
                    self.rewards.push(reward);
                    contexts.push((r.episode, spec.context.clone(), reward));
                    batch.push(Sample {
                        context: spec.context.clone(),
                        action: r.action.clone(),
                        reward,
                        iteration,
                        episode: r.episode,
                    });
                }
                (Ok(o), None) => {
                    contexts.push((r.episode, spec.context.clone(), f64::NAN));
                    excluded.push((r.episode, format!("reward {} is not finite", o.reward)));
                }
                (Err(e), _) => {
                    contexts.push((r.episode, spec.context.clone(), f64::NAN));
                    excluded.push((r.episode, e.to_string()));
                }
            }
        }
        let train_reward_mean = stats::mean(&batch.iter().map(|s| s.reward).collect::<Vec<_>>());
        if let ContextState::SaggRiac { history } = &mut self.contexts {
            history.extend(batch.iter().map(|s| (s.context.clone(), s.reward)));
        }
        self.training.extend(batch).map_err(|cause| TrialError::Samples { trial: self.trial, cause })?;
        if let Some((bandwidth, bound)) = exp.retention.local_activation {
            let keys = "training_set.activation_bandwidth, training_set.activation_bound";
            let retention_error = |e: RetentionError| TrialError::Contexts {
                trial: self.trial,
                iteration,
                cause: e.into(),
                keys,
            };
            let rule = LocalActivation::new(bandwidth, bound).map_err(retention_error)?;
            let delete = rule.deletions(self.training.contexts().as_ref()).map_err(retention_error)?;
            self.training.remove_positions(&delete);
        }
        let started = Instant::now();
        let mut dual = prepared.local_dual;
        let context_step = self.context_step(exp, &mut dual, step.exec)?;
        step.profile.context_step += started.elapsed().as_secs_f64();
        let mode_b = matches!(exp.contexts, ContextSampler::ActiveReps { mode: ActiveMode::B, .. });
        let (eta, kl) = match &exp.learner {
            PolicyLearner::Reps { .. } if mode_b && context_step.is_some() => {
                let (weights, eta, kl) = context_step.expect("checked");
                self.fit_policy(exp, &weights, step)?;
                (eta, kl)
            }
            PolicyLearner::Reps { epsilon, features, solver } if !self.training.is_empty() => {
                let started = Instant::now();
                let phi = match self.feature_rows.matrix(features, &self.training) {
                    Ok(phi) => phi,
                    Err(e) => return Err(self.policy_error(e.into())),
                };
                let rewards = self.training.rewards();
                let reps_error = |cause| TrialError::Reps { trial: self.trial, iteration, cause };
                let problem = RepsProblem::builder(&rewards, phi.as_ref())
                    .epsilon(*epsilon)
                    .build()
                    .map_err(reps_error)?;
                // Each evaluation's sample blocks are tasks of the step's
                // executor (the same bits on any): about 4 µs each, but on
                // two threads the Hessian's halve, and the helper thread
                // stays awake for the fit's first batch. The dual starts at
                // the last one's solution, whose samples are mostly this
                // one's.
                let sol =
                    solver.solve_from(&problem, self.dual_start.as_ref(), step.exec).map_err(reps_error)?;
                self.dual_start = DualStart::of(&sol);
                dual.add(&sol);
                step.profile.dual += started.elapsed().as_secs_f64();
                self.fit_policy(exp, &sol.weights, step)?;
                (sol.eta, sol.kl)
            }
            _ if !prepared.local_stats.is_empty() => {
                let n = prepared.local_stats.len() as f64;
                (
                    prepared.local_stats.iter().map(|s| s.0).sum::<f64>() / n,
                    prepared.local_stats.iter().map(|s| s.1).sum::<f64>() / n,
                )
            }
            _ => (f64::NAN, f64::NAN),
        };
        Ok(IterationReport {
            iteration,
            train_reward_mean,
            eval_reward_mean: f64::NAN,
            eval_reward_std: f64::NAN,
            eta,
            kl,
            samples: self.training.len(),
            dual,
            contexts,
            excluded,
        })
    }

    /// Refits the global policy on the training set with `weights`.
    fn fit_policy(
        &mut self,
        exp: &Experiment,
        weights: &[f64],
        step: &mut Step<'_>,
    ) -> Result<(), TrialError> {
        let started = Instant::now();
        let iteration = self.next_iteration;
        self.policy = match &exp.model {
            PolicyModel::LinearGaussian(params) => {
                let (s, a) = (self.training.contexts(), self.training.actions());
                let p = params.fit(s.as_ref(), a.as_ref(), weights).map_err(|e| self.policy_error(e))?;
                PolicyState::from_linear(&p, params.features().clone())
            }
            PolicyModel::Gmm(params) => {
                let joint = self.joint_rows.matrix(&self.training);
                let mut stream =
                    StreamKey::new(exp.file.seed, self.trial, iteration, Purpose::GMM_INIT, u64::MAX)
                        .stream();
                let model = params
                    .fit_model_with(joint.as_ref(), weights, &mut stream, step.exec)
                    .map_err(|e| self.policy_error(e))?;
                PolicyState::from_gmm(&model, self.training.context_dim())
            }
        };
        step.profile.fit += started.elapsed().as_secs_f64();
        Ok(())
    }

    /// Step 3: the evaluation episodes (policy mean at the fixed contexts).
    ///
    /// # Errors
    /// LocalREPS or policy failures.
    pub fn prepare_evaluation(&self, exp: &Experiment) -> Result<Prepared, TrialError> {
        self.prepare_evaluation_with(exp, &mut Step::sequential(&mut StepProfile::default()))
    }

    /// [`prepare_evaluation`](Self::prepare_evaluation) with the independent
    /// work of `step`'s executor and its time recorded in its profile.
    ///
    /// # Errors
    /// LocalREPS or policy failures.
    pub fn prepare_evaluation_with(
        &self,
        exp: &Experiment,
        step: &mut Step<'_>,
    ) -> Result<Prepared, TrialError> {
        self.policies_at(exp, &eval_contexts(exp, self.trial)?, EVAL_INDEX_BASE, ActionMode::Mean, step)
    }

    /// Step 4: records the evaluation and ends the iteration.
    pub fn absorb_evaluation(
        &mut self,
        prepared: Prepared,
        results: &[EpisodeResult],
        report: &mut IterationReport,
    ) {
        let rewards: Vec<f64> = results.iter().map(|r| r.finite_reward().unwrap_or(f64::NAN)).collect();
        // Finite rewards give a finite mean and std however large they are;
        // a failed evaluation episode makes both NaN.
        let (mean, std) = mean_std(&rewards);
        report.eval_reward_mean = mean;
        report.eval_reward_std = std;
        self.last_eval_policies = prepared.policies;
        self.last_eval_reward = mean;
        self.next_iteration += 1;
    }
}

#[cfg(test)]
mod tests {
    use curio_proto::{EpisodeBatch, EpisodeFailure, EpisodeOutcome};
    use curio_worker::{EpisodeRunner, make_env};

    use super::*;
    use crate::experiment::ExperimentFile;

    const TOY: &str = r#"
        iterations = 3
        episodes = 20
        [task]
        id = "toy"
        [policy]
        learner = "reps"
        epsilon = 1.0
        features = { kind = "quadratic" }
    "#;

    /// A mixture's kept snapshot serves only a policy with its every bit
    /// (a `-0.0` where it had `0.0` gets a snapshot of its own), is the
    /// snapshot made afresh, and a clone keeps none.
    #[test]
    fn a_kept_snapshot_serves_only_a_policy_with_the_same_bits() {
        let policy = PolicyState::Gmm {
            context_dim: 1,
            weights: vec![0.4, 0.6],
            means: vec![vec![0.0, 1.0], vec![1.0, -1.0]],
            covs: vec![vec![1.0, 0.3, 0.3, 2.0], vec![0.5, 0.0, 0.0, 0.5]],
        };
        let memo = SnapshotMemo::default();
        let made = std::cell::Cell::new(0);
        let make = |p: &PolicyState| {
            made.set(made.get() + 1);
            p.snapshot()
        };
        let first = memo.get(&policy, || make(&policy)).unwrap();
        assert_eq!(first, policy.snapshot().unwrap());
        assert_eq!(memo.get(&policy, || make(&policy)).unwrap(), first);
        assert_eq!(made.get(), 1);
        let mut signed = policy.clone();
        if let PolicyState::Gmm { covs, .. } = &mut signed {
            (covs[1][1], covs[1][2]) = (-0.0, -0.0);
        }
        assert_eq!(signed, policy, "equal as numbers");
        let other = memo.get(&signed, || make(&signed)).unwrap();
        assert_eq!(made.get(), 2);
        assert_eq!(other, signed.snapshot().unwrap());
        memo.get(&policy, || make(&policy)).unwrap();
        assert_eq!(made.get(), 3);
        memo.clone().get(&policy, || make(&policy)).unwrap();
        assert_eq!(made.get(), 4, "a clone keeps none");
        let linear = PolicyState::from_linear(
            &LinearGaussian::isotropic(FeatureMap::Linear, 1, &[0.0], &[1.0]).unwrap(),
            FeatureMap::Linear,
        );
        for _ in 0..2 {
            memo.get(&linear, || make(&linear)).unwrap();
        }
        assert_eq!(made.get(), 6, "a linear-Gaussian snapshot is made each time");
    }

    /// The kept feature rows give the bits of `feature_matrix` over the
    /// set's contexts, and the kept joint rows those of the set's joint
    /// matrix, while samples enter, leave by the bound and are removed
    /// from the middle; each row is computed once while its sample stays;
    /// and a clone or another map starts again.
    #[test]
    fn the_kept_rows_are_the_matrices_bit_for_bit() {
        use crate::core::features::feature_matrix;
        let map = FeatureMap::rbf_grid(&[0.0, -3.0], &[3.0, 3.0], &[5, 5], 0.7).unwrap();
        let mut training = TrainingSet::new(2, 2, 30).unwrap();
        let mut rows = FeatureRows::default();
        let mut joint = JointRows::default();
        let mut s = StreamKey::new(5, 0, 0, Purpose::TEST, 0).stream();
        let bits = |m: &Mat<f64>| {
            m.col_iter().flat_map(|c| c.iter().map(|x| x.to_bits()).collect::<Vec<_>>()).collect::<Vec<_>>()
        };
        for iteration in 0..6u32 {
            let batch: Vec<Sample> = (0..12u64)
                .map(|episode| Sample {
                    context: vec![3.0 * s.uniform(), 6.0 * s.uniform() - 3.0],
                    action: vec![s.standard_normal(), -0.0],
                    reward: 0.0,
                    iteration,
                    episode,
                })
                .collect();
            training.extend(batch).unwrap();
            if iteration == 3 {
                training.remove_positions(&[0, 7, 8, 20]);
            }
            if iteration == 4 {
                // Every sample but the newest: runs of kept rows that
                // start mid-matrix.
                training.remove_positions(&[1, 3, 4, 10, 17, 26]);
            }
            let (computed, copied) = (rows.rows.written, joint.0.written);
            let phi = rows.matrix(&map, &training).unwrap();
            assert_eq!(bits(phi), bits(&feature_matrix(&map, training.contexts().as_ref()).unwrap()));
            assert_eq!(bits(joint.matrix(&training)), bits(&training.joint()), "iteration {iteration}");
            assert_eq!(rows.rows.keys.len(), training.len());
            // Only the rows of the samples that came are computed.
            let fresh = training.iter().filter(|x| x.iteration == iteration).count();
            assert_eq!(rows.rows.written - computed, fresh, "iteration {iteration}");
            assert_eq!(joint.0.written - copied, fresh, "iteration {iteration}");
        }
        assert!(rows.clone().rows.keys.is_empty());
        assert!(joint.clone().0.keys.is_empty());
        // Another grid of as many features: every row again.
        let other = FeatureMap::rbf_grid(&[0.0, -3.0], &[3.0, 3.0], &[5, 5], 0.9).unwrap();
        let computed = rows.rows.written;
        let phi = rows.matrix(&other, &training).unwrap();
        assert_eq!(bits(phi), bits(&feature_matrix(&other, training.contexts().as_ref()).unwrap()));
        assert_eq!(rows.rows.written - computed, training.len());
        let quadratic = rows.matrix(&FeatureMap::Quadratic, &training).unwrap();
        assert_eq!(
            bits(quadratic),
            bits(&feature_matrix(&FeatureMap::Quadratic, training.contexts().as_ref()).unwrap())
        );
    }

    /// A new trial of `exp` (a toy experiment), its first training episodes
    /// and their results.
    fn first_training_batch(exp: &Experiment) -> (TrialState, Prepared, Vec<EpisodeResult>) {
        let t = TrialState::new(exp, 0).unwrap();
        let prepared = t.prepare_training(exp).unwrap();
        let batch = EpisodeBatch {
            seed: 1,
            policies: prepared.policies.clone(),
            episodes: prepared.episodes.clone(),
        };
        let results = EpisodeRunner::new(make_env("toy").unwrap()).run(&batch, &batch.episodes);
        (t, prepared, results)
    }

    #[test]
    fn non_finite_and_failed_episodes_are_reported_and_kept_out_of_the_dual() {
        let exp = ExperimentFile::from_toml(TOY).unwrap().resolve().unwrap();
        let (mut t, prepared, mut results) = first_training_batch(&exp);
        results[3].outcome = Ok(EpisodeOutcome { reward: f64::NAN, diagnostics: Vec::new() });
        results[7].outcome = Ok(EpisodeOutcome { reward: f64::INFINITY, diagnostics: Vec::new() });
        results[9].outcome = Err(EpisodeFailure::Environment("arm stalled".into()));
        let report = t.absorb_training(&exp, &prepared, &results).unwrap();
        let excluded: Vec<u64> = report.excluded.iter().map(|e| e.0).collect();
        assert_eq!(excluded, vec![3, 7, 9]);
        assert!(report.excluded[2].1.contains("arm stalled"));
        assert_eq!(t.training.len(), 17);
        assert!(t.training.iter().all(|s| s.reward.is_finite()));
        assert!(report.train_reward_mean.is_finite() && report.eta.is_finite());
        assert_eq!(t.episodes, 20);
        assert_eq!(report.contexts.len(), 20);
        assert!(report.contexts[3].2.is_nan());
    }

    #[test]
    fn huge_finite_rewards_give_a_finite_mean_and_std() {
        let exp = ExperimentFile::from_toml(TOY).unwrap().resolve().unwrap();
        let (mut t, prepared, mut results) = first_training_batch(&exp);
        for (k, r) in results.iter_mut().enumerate() {
            let reward = if k % 2 == 0 { 1e300 } else { -1e300 };
            r.outcome = Ok(EpisodeOutcome { reward, diagnostics: Vec::new() });
        }
        let mut report = t.absorb_training(&exp, &prepared, &results).unwrap();
        assert_eq!(report.train_reward_mean, 0.0);
        let evaluation = t.prepare_evaluation(&exp).unwrap();
        let mut results: Vec<EpisodeResult> =
            results.into_iter().take(exp.file.evaluation.contexts as usize).collect();
        for (r, s) in results.iter_mut().zip(&evaluation.episodes) {
            r.episode = s.episode;
        }
        t.absorb_evaluation(evaluation, &results, &mut report);
        // The naive sums overflow here: Σ(x − m)² = 20 · 1e600.
        assert_eq!(report.eval_reward_mean, 0.0);
        assert_eq!(report.eval_reward_std, 1e300);
    }

    #[test]
    fn a_context_step_with_too_few_samples_for_cross_validation_names_the_keys() {
        // Three episodes pass the up-front check (six samples at the first
        // context step), but two failed episodes leave four.
        let text = TOY.replace("episodes = 20", "episodes = 3") + "\n[contexts]\nsampler = \"active-reps\"\n";
        let exp = ExperimentFile::from_toml(&text).unwrap().resolve().unwrap();
        let mut t = TrialState::new(&exp, 0).unwrap();
        let mut runner = EpisodeRunner::new(make_env("toy").unwrap());
        let mut run = |prepared: &Prepared| {
            let batch = EpisodeBatch {
                seed: 1,
                policies: prepared.policies.clone(),
                episodes: prepared.episodes.clone(),
            };
            runner.run(&batch, &batch.episodes)
        };
        let prepared = t.prepare_training(&exp).unwrap();
        let mut report = t.absorb_training(&exp, &prepared, &run(&prepared)).unwrap();
        let evaluation = t.prepare_evaluation(&exp).unwrap();
        let results = run(&evaluation);
        t.absorb_evaluation(evaluation, &results, &mut report);
        let prepared = t.prepare_training(&exp).unwrap();
        let mut results = run(&prepared);
        for r in &mut results[1..] {
            r.outcome = Err(EpisodeFailure::Environment("arm stalled".into()));
        }
        let e = t.absorb_training(&exp, &prepared, &results).unwrap_err().to_string();
        assert!(e.contains("cross-validation folds") && e.contains("contexts.kde_bandwidth"), "{e}");
    }
}
