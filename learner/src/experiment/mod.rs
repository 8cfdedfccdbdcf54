//! Experiment files: what the user writes (TOML, every key documented,
//! unknown keys are errors) and the resolved experiment the runner uses.
//!
//! [`ExperimentFile`] is the raw file with every default filled in; it is
//! what a run directory's `config.toml` holds, so a run can be repeated from
//! it alone. [`ExperimentFile::resolve`] validates it against the task and
//! builds the [`Experiment`]: feature maps, estimator settings, bounds. All
//! checks happen there, before any work starts, and every error names the
//! key and what to change. Every key is checked, also those the chosen
//! learner, model, sampler or retention rule does not read; `per_dim` of a
//! feature map other than `rbf` is refused, since it would do nothing.

mod resolve;
mod resources;

use serde::{Deserialize, Serialize};

pub use resolve::{
    ConfigError, ContextSampler, Experiment, MAX_EPSILON, PolicyLearner, PolicyModel, Retention,
};
pub use resources::{FALLBACK_MEMORY_BYTES, MAX_SECONDS, Machine, ResourceEstimate, Term};

/// An experiment file. Keys are `snake_case`; see each field.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentFile {
    /// A name for the run (used in plot legends). Default: the file stem.
    #[serde(default)]
    pub name: String,
    /// The run's seed: every random draw is keyed by it.
    #[serde(default = "defaults::seed")]
    pub seed: u64,
    /// Independent trials (seeds `(seed, trial)`), reported as mean ± std.
    #[serde(default = "defaults::one")]
    pub trials: u32,
    /// Learner iterations per trial.
    pub iterations: u32,
    /// Training episodes per iteration.
    pub episodes: u32,
    /// The task.
    pub task: TaskSection,
    /// How the policy is learned.
    pub policy: PolicySection,
    /// Where training contexts come from.
    #[serde(default)]
    pub contexts: ContextSection,
    /// Which samples are kept for training.
    #[serde(default)]
    pub training_set: TrainingSetSection,
    /// How the policy is evaluated after every iteration.
    #[serde(default)]
    pub evaluation: EvaluationSection,
}

/// `[task]`.
///
/// A built-in task (`toy`, `reaching`, `reaching-1d`, `table-tennis`) is
/// named by its id alone: its description comes with curio, and a file
/// that describes it again is refused (a second description could only
/// drift from the real one). Any other id is an external task, run by a
/// program of its own (`curio-worker --env-exec`), and the file describes
/// it: `context_low`, `context_high`, `action_dim`, `initial_mean` and
/// `initial_std` are required, `action_low` with `action_high`,
/// `diagnostics` and `exec` optional. Workers must announce exactly this
/// description (the boxes bit for bit) or are refused.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskSection {
    /// Task id: `toy`, `reaching`, `reaching-1d`, `table-tennis`, or the id
    /// of an external task (letters, digits, `-`, `_`, `.`).
    pub id: String,
    /// External task: the context box's low corner (its length is the
    /// context dimension).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub context_low: Vec<f64>,
    /// External task: the context box's high corner.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub context_high: Vec<f64>,
    /// External task: the action dimension.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_dim: Option<u32>,
    /// External task: the action bounds' low corner, optional (with
    /// `action_high`); samplers clip actions to the bounds and workers
    /// refuse or clip actions outside them.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub action_low: Vec<f64>,
    /// External task: the action bounds' high corner.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub action_high: Vec<f64>,
    /// External task: the initial policy's mean, one entry per action
    /// dimension (inside the action bounds).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub initial_mean: Vec<f64>,
    /// External task: the initial policy's standard deviation, one value
    /// or one per action dimension, each > 0.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub initial_std: Vec<f64>,
    /// External task: the names of the diagnostics each episode reports,
    /// in order (default none).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub diagnostics: Vec<String>,
    /// The program that runs the task's episodes, with its arguments, e.g.
    /// `["python3", "../../worker/python/examples/toy.py"]`: with
    /// `--transport shm --workers N` the learner starts N workers
    /// `curio-worker --shm --run RUN --task ID --env-exec PROGRAM ARGS…`.
    /// An entry with a `/` that is not absolute and does not start with `-`
    /// is a path relative to the experiment file's directory; `curio run`
    /// writes it into the run's `config.toml` as an absolute path, so that
    /// `curio resume` finds it from anywhere. Other entries (such as
    /// `python3`) are passed as they are and looked up as usual.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub exec: Vec<String>,
}

impl TaskSection {
    /// Whether the section describes a task (any field but `id` and
    /// `exec`).
    #[must_use]
    pub fn describes(&self) -> bool {
        !self.context_low.is_empty()
            || !self.context_high.is_empty()
            || self.action_dim.is_some()
            || !self.action_low.is_empty()
            || !self.action_high.is_empty()
            || !self.initial_mean.is_empty()
            || !self.initial_std.is_empty()
            || !self.diagnostics.is_empty()
    }

    /// Whether the task is built into curio.
    #[must_use]
    pub fn is_built_in(&self) -> bool {
        curio_worker::task_spec(&self.id).is_ok()
    }

    /// `exec` with its relative paths made absolute against `base`, the
    /// directory of the experiment file (see [`exec`](Self::exec)).
    #[must_use]
    pub fn exec_resolved(&self, base: &std::path::Path) -> Vec<String> {
        self.exec
            .iter()
            .enumerate()
            .map(|(i, arg)| {
                let path = std::path::Path::new(arg);
                let is_path = arg.contains('/') && !arg.starts_with('-') && path.is_relative();
                if is_path || (i == 0 && arg.contains('/') && path.is_relative()) {
                    base.join(path).display().to_string()
                } else {
                    arg.clone()
                }
            })
            .collect()
    }
}

/// A feature map as written in a file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FeaturesSection {
    /// `linear` (1, s), `quadratic` (1, s, s²: moment matching) or `rbf`
    /// (1 and a grid of Gaussian bumps over the context box).
    pub kind: FeatureKind,
    /// `rbf`: centres per context dimension (default 5 each).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub per_dim: Vec<usize>,
    /// `rbf`: bandwidth as a multiple of the grid spacing.
    #[serde(default = "defaults::one_f")]
    pub width_scale: f64,
}

/// Feature map kinds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FeatureKind {
    /// `(1, s)`.
    Linear,
    /// `(1, s, s²)`.
    Quadratic,
    /// RBF grid with bias.
    Rbf,
}

/// `[policy]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicySection {
    /// `reps` (one global policy per iteration) or `local-reps` (a dual
    /// solve at every episode's context).
    pub learner: LearnerKind,
    /// Relative-entropy bound ε (> 0, at most 100: no weights over the
    /// training set are further than about 28 from their base, so a larger
    /// bound could never be active).
    pub epsilon: f64,
    /// Context features of the REPS constraint.
    pub features: FeaturesSection,
    /// `linear-gaussian` or `gmm` (a joint mixture, conditioned on s).
    #[serde(default = "defaults::model")]
    pub model: ModelKind,
    /// `gmm`: mixture components.
    #[serde(default = "defaults::components")]
    pub components: usize,
    /// `gmm`: EM iterations per fit.
    #[serde(default = "defaults::components")]
    pub em_iterations: usize,
    /// `local-reps` with `gmm`: how the mixture at each query is fitted.
    /// `independent` (the thesis): a fresh EM fit of `em_iterations`
    /// iterations on every query's weights. `warm-start` (the default, over
    /// ten times faster and no worse in REPRODUCTION.md's comparison): per
    /// batch of queries (an iteration's training or evaluation contexts) one
    /// EM fit of at most `em_iterations` iterations over all samples,
    /// weighted by the mean of the queries' normalised local weights, then
    /// `local_em_iterations` iterations on each query's own weights starting
    /// from it.
    #[serde(default = "defaults::local_fit")]
    pub local_fit: LocalFitKind,
    /// `warm-start`: EM iterations on each query's weights (≥ 1).
    #[serde(default = "defaults::local_em_iterations")]
    pub local_em_iterations: usize,
    /// Variance added to fitted covariances (linear-Gaussian: `σ²I`; GMM:
    /// the prior `λI` of every component).
    #[serde(default = "defaults::covariance_regulariser")]
    pub covariance_regulariser: f64,
    /// `linear-gaussian`: ridge penalty on the gain.
    #[serde(default = "defaults::ridge")]
    pub ridge: f64,
    /// `linear-gaussian`: features of the policy mean `K φ(s)`.
    #[serde(default = "defaults::mean_features")]
    pub mean_features: FeaturesSection,
    /// `local-reps`: kernel bandwidth σ of eq. 3.14.
    #[serde(default = "defaults::local_bandwidth")]
    pub bandwidth: f64,
    /// Initial policy: mean action (default: the task's).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub init_mean: Vec<f64>,
    /// Initial policy: standard deviation, one value or one per action
    /// dimension (default: the task's).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub init_std: Vec<f64>,
    /// Dual solver: `newton` (default) or `conic` (clarabel, slower; only in
    /// a build with `--features conic`, refused otherwise).
    #[serde(default = "defaults::solver")]
    pub solver: SolverKind,
}

/// Policy learners.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LearnerKind {
    /// Contextual REPS.
    Reps,
    /// LocalREPS.
    LocalReps,
}

/// Policy models.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ModelKind {
    /// Linear-Gaussian.
    LinearGaussian,
    /// Gaussian mixture.
    Gmm,
}

/// How LocalREPS fits its mixture at each query.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LocalFitKind {
    /// A fresh fit per query (the thesis).
    Independent,
    /// A shared fit per batch of queries, refined at each.
    WarmStart,
}

/// Dual solvers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SolverKind {
    /// Damped Newton.
    Newton,
    /// clarabel exponential-cone program (the `conic` feature).
    Conic,
}

/// `[contexts]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ContextSection {
    /// `uniform` over the task's box, `active-reps` (learned by ActiveREPS)
    /// or `sagg-riac`.
    #[serde(default = "defaults::sampler")]
    pub sampler: SamplerKind,
    /// `active-reps`: its own relative-entropy bound (> 0, at most 100).
    #[serde(default = "defaults::one_f")]
    pub epsilon: f64,
    /// `active-reps`: `a` (contexts only; the policy learner above learns
    /// the policy) or `b` (the context weights also fit the policy).
    #[serde(default = "defaults::mode")]
    pub mode: ActiveMode,
    /// `active-reps`: KDE bandwidth, a number or `"cv"` (5-fold
    /// cross-validation, which needs at least 5 samples at the first context
    /// step: `2 × episodes`, at most `training_set.max_samples`).
    /// ActiveREPS needs `episodes ≥ 2` either way (its value model is fitted
    /// to the previous iteration's episodes).
    #[serde(default = "defaults::kde_bandwidth")]
    pub kde_bandwidth: Bandwidth,
    /// `active-reps`: context dimensions the learner cannot choose (eq. 4.3).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub fixed_dims: Vec<usize>,
    /// `active-reps`: features of the fixed part.
    #[serde(default = "defaults::mean_features")]
    pub features: FeaturesSection,
    /// `active-reps`: probability in `[0, 1]` that a training context is
    /// drawn uniformly from the box instead of from the learned distribution
    /// (the ε-greedy exploration the thesis suggests as future work; 0, the
    /// default, is the thesis' algorithm).
    #[serde(default)]
    pub exploration: f64,
    /// `sagg-riac`: points a region holds before it splits (thesis: 150).
    #[serde(default = "defaults::region_max_points")]
    pub region_max_points: usize,
    /// `sagg-riac`: the interest window ζ.
    #[serde(default = "defaults::window")]
    pub window: usize,
}

/// Context samplers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SamplerKind {
    /// Uniform over the box.
    Uniform,
    /// ActiveREPS.
    ActiveReps,
    /// SAGG-RIAC.
    SaggRiac,
}

/// ActiveREPS modes (thesis §4.2).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActiveMode {
    /// Contexts only.
    A,
    /// Contexts and policy.
    B,
}

/// A fixed bandwidth or cross-validation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Bandwidth {
    /// A fixed value (> 0).
    Fixed(f64),
    /// `"cv"`.
    Rule(BandwidthRule),
}

/// Bandwidth rules.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BandwidthRule {
    /// 5-fold cross-validation of the weighted held-out log-likelihood.
    Cv,
}

/// `[training_set]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainingSetSection {
    /// `newest` (keep the newest `max_samples`) or `local-activation`
    /// (thesis §4.3: also delete a sample once newer samples around it
    /// activate a kernel of bandwidth `activation_bandwidth` beyond
    /// `activation_bound`).
    #[serde(default = "defaults::rule")]
    pub rule: RetentionKind,
    /// The global bound M.
    #[serde(default = "defaults::max_samples")]
    pub max_samples: usize,
    /// `local-activation`: kernel bandwidth σ_d.
    #[serde(default = "defaults::activation_bandwidth")]
    pub activation_bandwidth: f64,
    /// `local-activation`: the bound K on the activation.
    #[serde(default = "defaults::activation_bound")]
    pub activation_bound: f64,
}

/// Retention rules.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RetentionKind {
    /// Newest M.
    Newest,
    /// Local activation plus the global bound.
    LocalActivation,
}

/// `[evaluation]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvaluationSection {
    /// Fixed, seeded, uniform contexts on which the policy mean is
    /// evaluated after every iteration (thesis: 20).
    #[serde(default = "defaults::eval_contexts")]
    pub contexts: u32,
}

impl Default for ContextSection {
    fn default() -> Self {
        Self {
            sampler: defaults::sampler(),
            epsilon: 1.0,
            mode: defaults::mode(),
            kde_bandwidth: defaults::kde_bandwidth(),
            fixed_dims: Vec::new(),
            features: defaults::mean_features(),
            exploration: 0.0,
            region_max_points: defaults::region_max_points(),
            window: defaults::window(),
        }
    }
}

impl Default for TrainingSetSection {
    fn default() -> Self {
        Self {
            rule: defaults::rule(),
            max_samples: defaults::max_samples(),
            activation_bandwidth: defaults::activation_bandwidth(),
            activation_bound: defaults::activation_bound(),
        }
    }
}

impl Default for EvaluationSection {
    fn default() -> Self {
        Self { contexts: defaults::eval_contexts() }
    }
}

mod defaults {
    use super::*;

    pub fn seed() -> u64 {
        1
    }
    pub fn one() -> u32 {
        1
    }
    pub fn one_f() -> f64 {
        1.0
    }
    pub fn model() -> ModelKind {
        ModelKind::LinearGaussian
    }
    pub fn components() -> usize {
        10
    }
    pub fn local_fit() -> LocalFitKind {
        LocalFitKind::WarmStart
    }
    pub fn local_em_iterations() -> usize {
        1
    }
    pub fn covariance_regulariser() -> f64 {
        1e-6
    }
    pub fn ridge() -> f64 {
        1e-6
    }
    pub fn mean_features() -> FeaturesSection {
        FeaturesSection { kind: FeatureKind::Linear, per_dim: Vec::new(), width_scale: 1.0 }
    }
    pub fn local_bandwidth() -> f64 {
        1.5
    }
    pub fn solver() -> SolverKind {
        SolverKind::Newton
    }
    pub fn sampler() -> SamplerKind {
        SamplerKind::Uniform
    }
    pub fn mode() -> ActiveMode {
        ActiveMode::A
    }
    pub fn kde_bandwidth() -> Bandwidth {
        Bandwidth::Rule(BandwidthRule::Cv)
    }
    pub fn region_max_points() -> usize {
        150
    }
    pub fn window() -> usize {
        15
    }
    pub fn rule() -> RetentionKind {
        RetentionKind::Newest
    }
    pub fn max_samples() -> usize {
        400
    }
    pub fn activation_bandwidth() -> f64 {
        0.5
    }
    pub fn activation_bound() -> f64 {
        10.0
    }
    pub fn eval_contexts() -> u32 {
        20
    }
}

impl ExperimentFile {
    /// Parses a TOML experiment. Unknown keys, missing keys and wrong types
    /// are errors that name the key and its line.
    ///
    /// # Errors
    /// [`ConfigError::Parse`].
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError::Parse(e.to_string()))
    }

    /// The file as TOML, every default written out.
    #[must_use]
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("an experiment always serialises")
    }
}
