//! Validation of an [`ExperimentFile`] into an [`Experiment`].

use curio_proto::bounds::BoxBounds;
use curio_proto::{TaskSpec, TaskSpecError};

use super::{
    ActiveMode, Bandwidth, ExperimentFile, FeatureKind, FeaturesSection, LearnerKind, LocalFitKind,
    ModelKind, RetentionKind, SamplerKind, SolverKind, TaskSection,
};
use crate::core::features::FeatureMap;
use crate::core::kde::CV_FOLDS;
use crate::core::local_reps::{LocalFit, LocalModel, LocalReps};
use crate::core::policy::{GmmParams, LinearGaussianParams};
use crate::core::reps::Solver;
#[cfg(feature = "conic")]
use crate::core::reps::conic::ConicSettings;

/// Why an experiment file cannot be run. Every variant names the key.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// The TOML does not parse or does not fit the schema (unknown key,
    /// missing key, wrong type).
    #[error("{0}")]
    Parse(String),
    /// A value is out of range.
    #[error("`{key}`: {message}")]
    Invalid {
        /// Dotted key, e.g. `policy.epsilon`.
        key: String,
        /// What is wrong and how to fix it.
        message: String,
    },
    /// The experiment needs more memory than the machine has, or more
    /// computing time than is accepted (see [`Experiment::estimate`]).
    #[error("the experiment needs {needed}, but {limit}; most of it is {drivers}: lower these keys")]
    Resources {
        /// The estimate, e.g. `about 3.1 TiB of memory`.
        needed: String,
        /// What the machine offers.
        limit: String,
        /// The largest terms of the estimate with the keys behind them.
        drivers: String,
    },
}

fn invalid(key: &str, message: impl Into<String>) -> ConfigError {
    ConfigError::Invalid { key: key.to_owned(), message: message.into() }
}

/// Upper limits of sizes an experiment may ask for. They keep a typo (one
/// zero too many) from exhausting memory; each is far above what the method
/// is used with.
pub mod limits {
    /// Training episodes per iteration.
    pub const EPISODES: u32 = 100_000;
    /// Trials of one run.
    pub const TRIALS: u32 = 1024;
    /// Evaluation contexts.
    pub const EVAL_CONTEXTS: u32 = 100_000;
    /// The training set bound M.
    pub const MAX_SAMPLES: usize = 1_000_000;
    /// RBF centres (the product of `per_dim`).
    pub const RBF_CENTRES: usize = 4096;
    /// Mixture components.
    pub const COMPONENTS: usize = 256;
    /// EM iterations per fit.
    pub const EM_ITERATIONS: usize = 10_000;
    /// SAGG-RIAC region size and window.
    pub const REGION_POINTS: usize = 1_000_000;
}

fn at_most<T: PartialOrd + std::fmt::Display>(key: &str, value: T, max: T) -> Result<T, ConfigError> {
    if value > max {
        return Err(invalid(key, format!("is {value}, at most {max} is supported")));
    }
    Ok(value)
}

/// `value` as written in a message: plain, or in scientific notation when a
/// plain one would run to hundreds of digits.
fn number(value: f64) -> String {
    if value.is_finite() && value != 0.0 && !(1e-6..1e9).contains(&value.abs()) {
        format!("{value:e}")
    } else {
        value.to_string()
    }
}

fn positive(key: &str, value: f64) -> Result<f64, ConfigError> {
    if value.is_finite() && value > 0.0 {
        Ok(value)
    } else {
        Err(invalid(key, format!("must be a finite number > 0, got {}", number(value))))
    }
}

/// How the policy is learned, resolved.
#[derive(Clone, Debug, PartialEq)]
pub enum PolicyLearner {
    /// Contextual REPS over the training set.
    Reps {
        /// ε.
        epsilon: f64,
        /// Features of the constraint.
        features: FeatureMap,
        /// The dual solver.
        solver: Solver,
    },
    /// LocalREPS at every episode's context.
    LocalReps(LocalReps),
}

/// The policy model, resolved.
#[derive(Clone, Debug, PartialEq)]
pub enum PolicyModel {
    /// Linear-Gaussian.
    LinearGaussian(LinearGaussianParams),
    /// Joint GMM conditioned on the context.
    Gmm(GmmParams),
}

/// Where training contexts come from, resolved.
#[derive(Clone, Debug, PartialEq)]
pub enum ContextSampler {
    /// Uniform over the task's box.
    Uniform,
    /// ActiveREPS (thesis ch. 4).
    ActiveReps {
        /// Its ε.
        epsilon: f64,
        /// Mode A or B.
        mode: ActiveMode,
        /// A fixed KDE bandwidth, or `None` for cross-validation.
        kde_bandwidth: Option<f64>,
        /// Fixed context dimensions.
        fixed_dims: Vec<usize>,
        /// Features of the fixed part (`None` without fixed dimensions).
        features: Option<FeatureMap>,
        /// Probability of a uniform context instead of a learned one.
        exploration: f64,
    },
    /// SAGG-RIAC.
    SaggRiac {
        /// Split threshold `g_max`.
        region_max_points: usize,
        /// Interest window ζ.
        window: usize,
    },
}

/// Which samples are kept, resolved.
#[derive(Clone, Debug, PartialEq)]
pub struct Retention {
    /// The global bound M.
    pub max_samples: usize,
    /// `(σ_d, K)` of the local-activation rule, if used.
    pub local_activation: Option<(f64, f64)>,
}

/// A validated experiment. See [`ExperimentFile::resolve`].
#[derive(Clone, Debug, PartialEq)]
pub struct Experiment {
    /// The file it came from, defaults filled in.
    pub file: ExperimentFile,
    /// The task, as data: what every worker must run.
    pub task: TaskSpec,
    /// Context box, low corner.
    pub context_low: Vec<f64>,
    /// Context box, high corner.
    pub context_high: Vec<f64>,
    /// Action dimension.
    pub action_dim: usize,
    /// The policy learner.
    pub learner: PolicyLearner,
    /// The policy model.
    pub model: PolicyModel,
    /// Initial policy mean.
    pub init_mean: Vec<f64>,
    /// Initial policy standard deviation per action dimension.
    pub init_std: Vec<f64>,
    /// The context sampler.
    pub contexts: ContextSampler,
    /// The retention rule.
    pub retention: Retention,
}

impl Experiment {
    /// Context dimension.
    #[must_use]
    pub fn context_dim(&self) -> usize {
        self.context_low.len()
    }
}

/// `per_dim` and `width_scale` of a feature section, whatever its kind:
/// `per_dim` places RBF centres and means nothing to the other kinds, so it
/// is refused there rather than ignored.
fn check_features_section(key: &str, section: &FeaturesSection) -> Result<(), ConfigError> {
    positive(&format!("{key}.width_scale"), section.width_scale)?;
    if section.kind != FeatureKind::Rbf && !section.per_dim.is_empty() {
        return Err(invalid(
            &format!("{key}.per_dim"),
            format!(
                "places RBF centres and is not used by kind = \"{}\"; remove it or use kind = \"rbf\"",
                match section.kind {
                    FeatureKind::Linear => "linear",
                    FeatureKind::Quadratic => "quadratic",
                    FeatureKind::Rbf => "rbf",
                }
            ),
        ));
    }
    Ok(())
}

fn feature_map(
    key: &str,
    section: &FeaturesSection,
    low: &[f64],
    high: &[f64],
) -> Result<FeatureMap, ConfigError> {
    check_features_section(key, section)?;
    match section.kind {
        FeatureKind::Linear => Ok(FeatureMap::Linear),
        FeatureKind::Quadratic => Ok(FeatureMap::Quadratic),
        FeatureKind::Rbf => {
            let per_dim =
                if section.per_dim.is_empty() { vec![5; low.len()] } else { section.per_dim.clone() };
            if per_dim.len() != low.len() {
                return Err(invalid(
                    &format!("{key}.per_dim"),
                    format!("needs one entry per context dimension ({}), got {}", low.len(), per_dim.len()),
                ));
            }
            let centres = per_dim.iter().try_fold(1usize, |acc, &n| acc.checked_mul(n)).unwrap_or(usize::MAX);
            at_most(&format!("{key}.per_dim (centres in all)"), centres, limits::RBF_CENTRES)?;
            FeatureMap::rbf_grid(low, high, &per_dim, section.width_scale)
                .map_err(|e| invalid(&format!("{key}.per_dim"), e.to_string()))
        }
    }
}

/// The task `[task]` names: a built-in one's own description, or the
/// external task the section describes (see [`TaskSection`]).
fn task_spec(task: &TaskSection) -> Result<TaskSpec, ConfigError> {
    const REQUIRED: &str = "context_low, context_high, action_dim, initial_mean and initial_std (action_low and action_high, \
         diagnostics and exec are optional)";
    if let Ok(spec) = curio_worker::task_spec(&task.id) {
        if task.describes() {
            let key = [
                ("context_low", task.context_low.is_empty()),
                ("context_high", task.context_high.is_empty()),
                ("action_dim", task.action_dim.is_none()),
                ("action_low", task.action_low.is_empty()),
                ("action_high", task.action_high.is_empty()),
                ("initial_mean", task.initial_mean.is_empty()),
                ("initial_std", task.initial_std.is_empty()),
            ]
            .into_iter()
            .find(|(_, absent)| !absent)
            .map_or("diagnostics", |(k, _)| k);
            return Err(invalid(
                &format!("task.{key}"),
                format!(
                    "{:?} is a built-in task, whose description comes with curio; remove the description \
                     from [task] (to change the initial policy use policy.init_mean and policy.init_std), or \
                     give your own task another id",
                    task.id
                ),
            ));
        }
        return Ok(spec);
    }
    if !task.describes() {
        return Err(invalid(
            "task.id",
            format!(
                "{:?} is not a built-in task (toy, reaching, reaching-1d, table-tennis); for a task of your own, \
                 describe it in [task]: {REQUIRED}",
                task.id
            ),
        ));
    }
    let missing = |key: &str| {
        invalid(
            &format!("task.{key}"),
            format!("is required for the external task {:?}; give {REQUIRED}", task.id),
        )
    };
    for (key, absent) in [
        ("context_low", task.context_low.is_empty()),
        ("context_high", task.context_high.is_empty()),
        ("action_dim", task.action_dim.is_none()),
        ("initial_mean", task.initial_mean.is_empty()),
        ("initial_std", task.initial_std.is_empty()),
    ] {
        if absent {
            return Err(missing(key));
        }
    }
    let context_box = BoxBounds::new(task.context_low.clone(), task.context_high.clone())
        .map_err(|e| invalid("task.context_high", format!("with task.context_low: {e}")))?;
    let action_bounds = match (task.action_low.is_empty(), task.action_high.is_empty()) {
        (true, true) => None,
        (false, false) => Some(
            BoxBounds::new(task.action_low.clone(), task.action_high.clone())
                .map_err(|e| invalid("task.action_high", format!("with task.action_low: {e}")))?,
        ),
        (low, _) => {
            let (given, other) =
                if low { ("action_high", "action_low") } else { ("action_low", "action_high") };
            return Err(invalid(
                &format!("task.{other}"),
                format!("is needed with task.{given}; give both or neither"),
            ));
        }
    };
    let action_dim = task.action_dim.unwrap_or(0);
    // One value stands for each entry (of an action dimension that can be
    // valid: a huge one is refused below, not allocated).
    let initial_std = match task.initial_std.as_slice() {
        [one] if (1..=curio_proto::codec::limits::MAX_DIM).contains(&(action_dim as usize)) => {
            vec![*one; action_dim as usize]
        }
        all => all.to_vec(),
    };
    let spec = TaskSpec {
        task_id: task.id.clone(),
        context_box,
        action_dim,
        action_bounds,
        initial_mean: task.initial_mean.clone(),
        initial_std,
        diagnostics: task.diagnostics.clone(),
    };
    spec.validate().map_err(|e| {
        let key = match &e {
            TaskSpecError::TaskId(_) => "task.id",
            TaskSpecError::Dim { field: "context dimension", .. } => "task.context_low",
            TaskSpecError::Dim { .. } => "task.action_dim",
            TaskSpecError::Bounds { field: "context box", .. } => "task.context_high",
            TaskSpecError::Bounds { .. } | TaskSpecError::Length { field: "action bounds", .. } => {
                "task.action_low"
            }
            TaskSpecError::Length { field: "initial mean", .. } => "task.initial_mean",
            TaskSpecError::Length { .. } => "task.initial_std",
            TaskSpecError::InitialPolicy { reason, .. } if reason.contains("mean") => "task.initial_mean",
            TaskSpecError::InitialPolicy { .. } => "task.initial_std",
            TaskSpecError::Diagnostics(_) => "task.diagnostics",
            _ => "task.id",
        };
        invalid(key, e.to_string())
    })?;
    Ok(spec)
}

/// The largest relative-entropy bound accepted for `policy.epsilon` and
/// `contexts.epsilon`. The relative entropy of weights over `N` samples
/// with respect to a base `q` is at most `ln(1 / min q)`: `ln N ≤ ln 10⁶ ≈
/// 13.8` for the uniform base and at most `ln(10⁶ · 10⁶) ≈ 27.6` for
/// LocalREPS' kernel base (cut off at 10⁻⁶ of its largest weight). A larger
/// bound cannot be active and gives the same weights as this one, while
/// bounds near 1e14 and above make the dual's `η ε` term swamp its other
/// terms and the solver fail.
pub const MAX_EPSILON: f64 = 100.0;

fn relative_entropy_bound(key: &str, value: f64) -> Result<f64, ConfigError> {
    positive(key, value)?;
    if value > MAX_EPSILON {
        return Err(invalid(
            key,
            format!(
                "is {}, at most {MAX_EPSILON} is supported: weights over at most {} samples are never further than about 28 from their base, so a larger bound cannot be active and acts as {MAX_EPSILON} does",
                number(value),
                limits::MAX_SAMPLES
            ),
        ));
    }
    Ok(value)
}

impl ExperimentFile {
    /// Validates the file against its task and resolves every setting.
    ///
    /// Every key is checked, also those the chosen learner, model, sampler
    /// or retention rule does not read (a `bandwidth = nan` next to
    /// `learner = "reps"` is a mistake either way, and would bite the day
    /// the learner is switched); `per_dim` of a feature map that is not
    /// `rbf` is refused, since it does nothing.
    ///
    /// # Errors
    /// [`ConfigError::Invalid`] naming the first offending key.
    pub fn resolve(&self) -> Result<Experiment, ConfigError> {
        let spec = task_spec(&self.task)?;
        self.resolve_for(&spec)
    }

    /// [`resolve`](Self::resolve) against a task described as data: its
    /// context box, action dimension and initial exploration come from
    /// `spec`, whose id must be the file's `task.id`.
    ///
    /// # Errors
    /// [`ConfigError::Invalid`] naming the first offending key (`task.id`
    /// for a spec of another task or an invalid spec).
    pub fn resolve_for(&self, spec: &TaskSpec) -> Result<Experiment, ConfigError> {
        if spec.task_id != self.task.id {
            return Err(invalid(
                "task.id",
                format!("is {:?}, but the task described is {:?}", self.task.id, spec.task_id),
            ));
        }
        spec.validate()
            .map_err(|e| invalid("task.id", format!("the task's description is unusable: {e}")))?;
        let low = spec.context_box.low().to_vec();
        let high = spec.context_box.high().to_vec();
        let da = spec.action_dim();
        self.check_counts()?;
        let policy = self.resolve_policy(spec, &low, &high)?;
        let contexts = self.resolve_contexts(&low, &high)?;
        let retention = self.resolve_training_set()?;
        Ok(Experiment {
            file: self.clone(),
            task: spec.clone(),
            context_low: low,
            context_high: high,
            action_dim: da,
            learner: policy.learner,
            model: policy.model,
            init_mean: policy.init_mean,
            init_std: policy.init_std,
            contexts,
            retention,
        })
    }

    /// The counts (at least 1) and the size limits of every section.
    fn check_counts(&self) -> Result<(), ConfigError> {
        for (key, value) in
            [("iterations", self.iterations), ("episodes", self.episodes), ("trials", self.trials)]
        {
            if value == 0 {
                return Err(invalid(key, "must be at least 1"));
            }
        }
        if self.evaluation.contexts == 0 {
            return Err(invalid("evaluation.contexts", "must be at least 1"));
        }
        at_most("episodes", self.episodes, limits::EPISODES)?;
        at_most("trials", self.trials, limits::TRIALS)?;
        at_most("evaluation.contexts", self.evaluation.contexts, limits::EVAL_CONTEXTS)?;
        at_most("training_set.max_samples", self.training_set.max_samples, limits::MAX_SAMPLES)?;
        at_most("policy.components", self.policy.components, limits::COMPONENTS)?;
        at_most("policy.em_iterations", self.policy.em_iterations, limits::EM_ITERATIONS)?;
        at_most("policy.local_em_iterations", self.policy.local_em_iterations, limits::EM_ITERATIONS)?;
        at_most("contexts.region_max_points", self.contexts.region_max_points, limits::REGION_POINTS)?;
        at_most("contexts.window", self.contexts.window, limits::REGION_POINTS)?;
        Ok(())
    }

    /// `[policy]`: every key, whichever learner and model read it.
    fn resolve_policy(
        &self,
        spec: &TaskSpec,
        low: &[f64],
        high: &[f64],
    ) -> Result<ResolvedPolicy, ConfigError> {
        let da = spec.action_dim();
        let p = &self.policy;
        let epsilon = relative_entropy_bound("policy.epsilon", p.epsilon)?;
        let features = feature_map("policy.features", &p.features, low, high)?;
        let solver = match p.solver {
            SolverKind::Newton => Solver::default(),
            #[cfg(feature = "conic")]
            SolverKind::Conic => Solver::Conic(ConicSettings::default()),
            #[cfg(not(feature = "conic"))]
            SolverKind::Conic => {
                return Err(invalid(
                    "policy.solver",
                    "is \"conic\", but this curio is built without the conic solver; rebuild with `--features conic` or use solver = \"newton\"",
                ));
            }
        };
        let mean_features = feature_map("policy.mean_features", &p.mean_features, low, high)?;
        let linear = LinearGaussianParams::new(mean_features)
            .ridge(p.ridge)
            .map_err(|e| invalid("policy.ridge", e.to_string()))?
            .covariance_regulariser(p.covariance_regulariser)
            .map_err(|e| invalid("policy.covariance_regulariser", e.to_string()))?;
        let gmm = GmmParams::new(p.components)
            .map_err(|e| invalid("policy.components", e.to_string()))?
            .iterations(p.em_iterations)
            .map_err(|e| invalid("policy.em_iterations", e.to_string()))?;
        if p.local_em_iterations == 0 {
            return Err(invalid("policy.local_em_iterations", "must be at least 1"));
        }
        let bandwidth = positive("policy.bandwidth", p.bandwidth)?;
        let model = match p.model {
            ModelKind::LinearGaussian => PolicyModel::LinearGaussian(linear),
            // The mixture's prior needs λ > 0; the linear-Gaussian σ² may be 0.
            ModelKind::Gmm => PolicyModel::Gmm(
                gmm.covariance_regulariser(p.covariance_regulariser)
                    .map_err(|e| invalid("policy.covariance_regulariser", e.to_string()))?,
            ),
        };
        let learner = match p.learner {
            LearnerKind::Reps => PolicyLearner::Reps { epsilon, features, solver },
            LearnerKind::LocalReps => PolicyLearner::LocalReps(LocalReps {
                bandwidth,
                epsilon,
                features,
                model: match &model {
                    PolicyModel::LinearGaussian(m) => LocalModel::LinearGaussian(m.clone()),
                    PolicyModel::Gmm(m) => LocalModel::Gmm {
                        params: m.clone(),
                        fit: match p.local_fit {
                            LocalFitKind::Independent => LocalFit::Independent,
                            LocalFitKind::WarmStart => {
                                LocalFit::WarmStart { iterations: p.local_em_iterations }
                            }
                        },
                    },
                },
                kernel_cutoff: 1e-6,
                solver,
            }),
        };
        let init_mean = if p.init_mean.is_empty() { spec.initial_mean.clone() } else { p.init_mean.clone() };
        if init_mean.len() != da || init_mean.iter().any(|x| !x.is_finite()) {
            return Err(invalid(
                "policy.init_mean",
                format!("needs {da} finite values (the action dimension)"),
            ));
        }
        let init_std = match p.init_std.len() {
            0 => spec.initial_std.clone(),
            1 => vec![p.init_std[0]; da],
            n if n == da => p.init_std.clone(),
            n => return Err(invalid("policy.init_std", format!("needs 1 or {da} values, got {n}"))),
        };
        if init_std.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(invalid("policy.init_std", "every value must be finite and > 0"));
        }
        Ok(ResolvedPolicy { learner, model, init_mean, init_std })
    }

    /// `[contexts]`: every key, whichever sampler reads it.
    fn resolve_contexts(&self, low: &[f64], high: &[f64]) -> Result<ContextSampler, ConfigError> {
        let ds = low.len();
        let p = &self.policy;
        let t = &self.training_set;
        let c = &self.contexts;
        let mut fixed = c.fixed_dims.clone();
        fixed.sort_unstable();
        fixed.dedup();
        if fixed.len() != c.fixed_dims.len() || fixed.iter().any(|&j| j >= ds) {
            return Err(invalid(
                "contexts.fixed_dims",
                format!("must list distinct context dimensions below {ds}"),
            ));
        }
        let fixed_features = if fixed.is_empty() {
            check_features_section("contexts.features", &c.features)?;
            if c.features.kind == FeatureKind::Rbf && !c.features.per_dim.is_empty() {
                return Err(invalid(
                    "contexts.features.per_dim",
                    "places RBF centres over contexts.fixed_dims, which is empty; remove it or fix a dimension",
                ));
            }
            None
        } else {
            let lo: Vec<f64> = fixed.iter().map(|&j| low[j]).collect();
            let hi: Vec<f64> = fixed.iter().map(|&j| high[j]).collect();
            Some(feature_map("contexts.features", &c.features, &lo, &hi)?)
        };
        let context_epsilon = relative_entropy_bound("contexts.epsilon", c.epsilon)?;
        let kde_bandwidth = match c.kde_bandwidth {
            Bandwidth::Fixed(h) => Some(positive("contexts.kde_bandwidth", h)?),
            Bandwidth::Rule(_) => None,
        };
        if !(0.0..=1.0).contains(&c.exploration) {
            return Err(invalid(
                "contexts.exploration",
                format!("must be a probability in [0, 1], got {}", number(c.exploration)),
            ));
        }
        if c.window < 2 {
            return Err(invalid("contexts.window", format!("must be at least 2, got {}", c.window)));
        }
        if c.region_max_points + 1 < 2 * c.window {
            return Err(invalid(
                "contexts.region_max_points",
                "must be at least 2 × contexts.window − 1, so that both halves of a split hold a window",
            ));
        }
        Ok(match c.sampler {
            SamplerKind::Uniform => ContextSampler::Uniform,
            SamplerKind::ActiveReps => {
                if fixed.len() == ds {
                    return Err(invalid(
                        "contexts.fixed_dims",
                        "fixes every context dimension, so ActiveREPS has nothing to choose; use sampler = \"uniform\"",
                    ));
                }
                if c.mode == ActiveMode::B && p.learner != LearnerKind::Reps {
                    return Err(invalid(
                        "contexts.mode",
                        "mode \"b\" fits the policy with the context weights and needs policy.learner = \"reps\"",
                    ));
                }
                if self.episodes < 2 {
                    return Err(invalid(
                        "episodes",
                        "must be at least 2 with contexts.sampler = \"active-reps\": its value model is fitted to the previous iteration's episodes",
                    ));
                }
                // The first context step fits the KDE to the training set
                // after two iterations.
                let first_step = (2 * self.episodes as usize).min(t.max_samples);
                if kde_bandwidth.is_none() && first_step < CV_FOLDS {
                    return Err(invalid(
                        "contexts.kde_bandwidth",
                        format!(
                            "\"cv\" splits the training set into {CV_FOLDS} folds, but the first context step has only {first_step} samples (2 × episodes, at most training_set.max_samples); raise episodes to at least {} or set a fixed bandwidth",
                            CV_FOLDS.div_ceil(2)
                        ),
                    ));
                }
                ContextSampler::ActiveReps {
                    exploration: c.exploration,
                    epsilon: context_epsilon,
                    mode: c.mode,
                    kde_bandwidth,
                    fixed_dims: fixed,
                    features: fixed_features,
                }
            }
            SamplerKind::SaggRiac => {
                ContextSampler::SaggRiac { region_max_points: c.region_max_points, window: c.window }
            }
        })
    }

    /// `[training_set]`: the bound and the retention rule.
    fn resolve_training_set(&self) -> Result<Retention, ConfigError> {
        let t = &self.training_set;
        if t.max_samples < self.episodes as usize {
            return Err(invalid(
                "training_set.max_samples",
                format!(
                    "must hold at least one iteration's episodes ({}), got {}",
                    self.episodes, t.max_samples
                ),
            ));
        }
        let activation_bandwidth = positive("training_set.activation_bandwidth", t.activation_bandwidth)?;
        let activation_bound = positive("training_set.activation_bound", t.activation_bound)?;
        let local_activation = match t.rule {
            RetentionKind::Newest => None,
            RetentionKind::LocalActivation => Some((activation_bandwidth, activation_bound)),
        };
        Ok(Retention { max_samples: t.max_samples, local_activation })
    }
}

/// What `[policy]` resolves to.
struct ResolvedPolicy {
    learner: PolicyLearner,
    model: PolicyModel,
    init_mean: Vec<f64>,
    init_std: Vec<f64>,
}

#[cfg(test)]
mod tests {
    use super::*;

    const REACHING: &str = r#"
        iterations = 10
        episodes = 20
        [task]
        id = "reaching"
        [policy]
        learner = "reps"
        epsilon = 0.8
        features = { kind = "rbf", per_dim = [5, 5] }
    "#;

    fn with(extra: &str) -> Result<Experiment, ConfigError> {
        ExperimentFile::from_toml(&format!("{REACHING}\n{extra}"))?.resolve()
    }

    #[test]
    fn a_minimal_file_resolves_with_defaults_and_round_trips() {
        let file = ExperimentFile::from_toml(REACHING).unwrap();
        let exp = file.resolve().unwrap();
        assert_eq!(exp.context_dim(), 2);
        assert_eq!(exp.action_dim, 25);
        assert_eq!(exp.retention.max_samples, 400);
        assert!(matches!(&exp.learner, PolicyLearner::Reps { features, .. } if features.n_features(2) == 26));
        let again = ExperimentFile::from_toml(&file.to_toml()).unwrap();
        assert_eq!(again, file);
    }

    #[test]
    fn the_task_shape_comes_from_its_description() {
        let file = ExperimentFile::from_toml(REACHING).unwrap();
        let builtin = curio_worker::task_spec("reaching").unwrap();
        let exp = file.resolve().unwrap();
        assert_eq!(exp.task, builtin);
        assert_eq!(
            (exp.init_mean.clone(), exp.init_std.clone()),
            (builtin.initial_mean.clone(), builtin.initial_std.clone())
        );
        // A described task, as a program outside curio would declare it:
        // its box, dimension and initial policy are what the run uses.
        let mut spec = builtin.clone();
        spec.context_box = curio_proto::BoxBounds::new(vec![0.5, -1.0], vec![2.5, 1.0]).unwrap();
        spec.initial_std = vec![0.1; 25];
        let exp = file.resolve_for(&spec).unwrap();
        assert_eq!(
            (exp.context_low.as_slice(), exp.context_high.as_slice()),
            (&[0.5, -1.0][..], &[2.5, 1.0][..])
        );
        assert_eq!(exp.init_std, vec![0.1; 25]);
        let mut other = spec.clone();
        other.task_id = "toy".into();
        let e = file.resolve_for(&other).unwrap_err().to_string();
        assert!(e.contains("task.id") && e.contains("toy"), "{e}");
        let mut broken = spec;
        broken.initial_std[3] = 0.0;
        let e = file.resolve_for(&broken).unwrap_err().to_string();
        assert!(e.contains("task.id") && e.contains("entry 3"), "{e}");
    }

    #[test]
    fn unknown_keys_name_the_key() {
        let e = ExperimentFile::from_toml(&REACHING.replace("epsilon = 0.8", "epsilon = 0.8\nepsilonn = 1"))
            .unwrap_err();
        assert!(e.to_string().contains("epsilonn"), "{e}");
        let e =
            ExperimentFile::from_toml(&format!("{REACHING}\n[contexts]\nsampler = \"curious\"")).unwrap_err();
        assert!(e.to_string().contains("curious"), "{e}");
        let e = ExperimentFile::from_toml(
            &REACHING.replace("epsilon = 0.8", "epsilon = 0.8\nlocal_fit = \"joint\""),
        )
        .unwrap_err();
        assert!(e.to_string().contains("joint"), "{e}");
    }

    #[test]
    fn bad_values_name_the_key_and_the_fix() {
        let cases = [
            (REACHING.replace("epsilon = 0.8", "epsilon = -1"), "policy.epsilon"),
            (REACHING.replace("episodes = 20", "episodes = 0"), "episodes"),
            (REACHING.replace("\"reaching\"", "\"juggling\""), "task.id"),
            (REACHING.replace("per_dim = [5, 5]", "per_dim = [5]"), "policy.features.per_dim"),
            (REACHING.replace("per_dim = [5, 5]", "per_dim = [100, 100]"), "policy.features.per_dim"),
            (format!("{REACHING}\n[training_set]\nmax_samples = 1000000000000"), "training_set.max_samples"),
            (REACHING.replace("episodes = 20", "episodes = 4000000000"), "episodes"),
            (format!("{REACHING}\n[training_set]\nmax_samples = 5"), "training_set.max_samples"),
            (
                format!("{REACHING}\n[contexts]\nsampler = \"active-reps\"\nfixed_dims = [0, 1]"),
                "contexts.fixed_dims",
            ),
            (
                format!("{REACHING}\n[contexts]\nsampler = \"active-reps\"\nkde_bandwidth = 0.0"),
                "contexts.kde_bandwidth",
            ),
            (format!("{REACHING}\n[contexts]\nsampler = \"sagg-riac\"\nwindow = 1"), "contexts.window"),
            (
                format!("{REACHING}\n[contexts]\nsampler = \"active-reps\"\nexploration = 1.5"),
                "contexts.exploration",
            ),
            (
                format!("{REACHING}\n[contexts]\nsampler = \"sagg-riac\"\nregion_max_points = 20"),
                "contexts.region_max_points",
            ),
            (
                REACHING.replace(
                    "learner = \"reps\"",
                    "learner = \"local-reps\"\nmodel = \"gmm\"\nlocal_em_iterations = 0",
                ),
                "policy.local_em_iterations",
            ),
        ];
        for (text, key) in cases {
            let e = ExperimentFile::from_toml(&text).and_then(|f| f.resolve()).unwrap_err();
            assert!(e.to_string().contains(key), "expected {key} in: {e}");
        }
        assert!(with("").is_ok());
    }
}

#[cfg(test)]
mod unused_keys {
    use super::*;

    /// Contextual REPS, linear-Gaussian, uniform contexts, newest samples:
    /// none of the keys below is read by this configuration.
    const REPS_UNIFORM: &str = r#"
        iterations = 10
        episodes = 20
        [task]
        id = "reaching"
        [policy]
        learner = "reps"
        epsilon = 0.8
        features = { kind = "rbf", per_dim = [5, 5] }
        @policy@
        [contexts]
        sampler = "uniform"
        @contexts@
        [training_set]
        rule = "newest"
        @training_set@
    "#;

    fn resolve(policy: &str, contexts: &str, training_set: &str) -> Result<Experiment, ConfigError> {
        let text = REPS_UNIFORM
            .replace("@policy@", policy)
            .replace("@contexts@", contexts)
            .replace("@training_set@", training_set);
        ExperimentFile::from_toml(&text)?.resolve()
    }

    #[test]
    fn the_base_resolves() {
        resolve("", "", "").unwrap();
    }

    /// Without the `conic` feature the conic solver is refused at resolve
    /// time, naming the key and the feature.
    #[cfg(not(feature = "conic"))]
    #[test]
    fn the_conic_solver_needs_the_conic_feature() {
        let e = resolve("solver = \"conic\"", "", "").unwrap_err();
        assert!(
            matches!(&e, ConfigError::Invalid { key, message } if key == "policy.solver" && message.contains("--features conic")),
            "{e}"
        );
    }

    #[cfg(feature = "conic")]
    #[test]
    fn the_conic_solver_resolves_with_the_conic_feature() {
        let e = resolve("solver = \"conic\"", "", "").unwrap();
        assert!(matches!(e.learner, PolicyLearner::Reps { solver: Solver::Conic(_), .. }), "{:?}", e.learner);
    }

    #[test]
    fn keys_this_configuration_does_not_read_are_checked_all_the_same() {
        let cases = [
            ("bandwidth = nan", "", "", "policy.bandwidth"),
            ("components = 0", "", "", "policy.components"),
            ("", "exploration = 7", "", "contexts.exploration"),
            ("bandwidth = 0", "", "", "policy.bandwidth"),
            ("em_iterations = 0", "", "", "policy.em_iterations"),
            ("local_em_iterations = 0", "", "", "policy.local_em_iterations"),
            (
                "mean_features = { kind = \"rbf\", per_dim = [0, 3] }\nmodel = \"gmm\"",
                "",
                "",
                "policy.mean_features.per_dim",
            ),
            (
                "mean_features = { kind = \"rbf\", width_scale = -1 }\nmodel = \"gmm\"",
                "",
                "",
                "policy.mean_features.width_scale",
            ),
            ("ridge = nan\nmodel = \"gmm\"", "", "", "policy.ridge"),
            ("", "epsilon = inf", "", "contexts.epsilon"),
            ("", "epsilon = -1", "", "contexts.epsilon"),
            ("", "kde_bandwidth = -0.5", "", "contexts.kde_bandwidth"),
            ("", "kde_bandwidth = nan", "", "contexts.kde_bandwidth"),
            ("", "fixed_dims = [2]", "", "contexts.fixed_dims"),
            ("", "fixed_dims = [0, 0]", "", "contexts.fixed_dims"),
            (
                "",
                "fixed_dims = [0]\nfeatures = { kind = \"rbf\", per_dim = [2, 2] }",
                "",
                "contexts.features.per_dim",
            ),
            ("", "features = { kind = \"rbf\", per_dim = [3] }", "", "contexts.features.per_dim"),
            ("", "window = 1", "", "contexts.window"),
            ("", "window = 20\nregion_max_points = 10", "", "contexts.region_max_points"),
            ("", "", "activation_bandwidth = nan", "training_set.activation_bandwidth"),
            ("", "", "activation_bound = 0", "training_set.activation_bound"),
            // `per_dim` places RBF centres: with another kind it does nothing.
            (
                "mean_features = { kind = \"quadratic\", per_dim = [3, 3] }",
                "",
                "",
                "policy.mean_features.per_dim",
            ),
        ];
        for (policy, contexts, training_set, key) in cases {
            let e = resolve(policy, contexts, training_set).unwrap_err();
            assert!(e.to_string().contains(&format!("`{key}`")), "expected {key} in: {e}");
        }
        // The same keys with valid values are accepted.
        resolve(
            "bandwidth = 0.5\ncomponents = 3\nem_iterations = 5\nlocal_em_iterations = 2",
            "exploration = 0.5\nepsilon = 2.0\nkde_bandwidth = 0.3\nfixed_dims = [1]\nwindow = 4\nregion_max_points = 7",
            "activation_bandwidth = 0.2\nactivation_bound = 3.0",
        )
        .unwrap();
    }

    #[test]
    fn the_policy_features_per_dim_is_refused_for_a_kind_other_than_rbf() {
        let text = REPS_UNIFORM
            .replace("kind = \"rbf\", per_dim = [5, 5]", "kind = \"linear\", per_dim = [5, 5]")
            .replace("@policy@", "")
            .replace("@contexts@", "")
            .replace("@training_set@", "");
        let e = ExperimentFile::from_toml(&text).unwrap().resolve().unwrap_err();
        assert!(e.to_string().contains("`policy.features.per_dim`") && e.to_string().contains("rbf"), "{e}");
    }

    #[test]
    fn a_relative_entropy_bound_that_cannot_be_active_is_refused_up_front() {
        for (policy, contexts, key) in
            [("", "", "policy.epsilon"), ("", "epsilon = 1e300", "contexts.epsilon")]
        {
            let text = REPS_UNIFORM
                .replace(
                    "epsilon = 0.8",
                    if key == "policy.epsilon" { "epsilon = 1e300" } else { "epsilon = 0.8" },
                )
                .replace("@policy@", policy)
                .replace("@contexts@", contexts)
                .replace("@training_set@", "");
            let e = ExperimentFile::from_toml(&text).unwrap().resolve().unwrap_err().to_string();
            assert!(e.contains(&format!("`{key}`")) && e.contains("at most 100"), "{e}");
            assert!(e.contains("1e300"), "the value is written short: {e}");
        }
        let text = REPS_UNIFORM
            .replace("epsilon = 0.8", "epsilon = 100")
            .replace("@policy@", "")
            .replace("@contexts@", "epsilon = 100")
            .replace("@training_set@", "");
        ExperimentFile::from_toml(&text).unwrap().resolve().unwrap();
    }

    #[test]
    fn cross_validated_kde_needs_enough_samples_at_the_first_context_step() {
        let active = |episodes: u32, bandwidth: &str| {
            let text = REPS_UNIFORM
                .replace("episodes = 20", &format!("episodes = {episodes}"))
                .replace("sampler = \"uniform\"", "sampler = \"active-reps\"")
                .replace("@policy@", "")
                .replace("@contexts@", &format!("kde_bandwidth = {bandwidth}"))
                .replace("@training_set@", "");
            ExperimentFile::from_toml(&text).unwrap().resolve()
        };
        let e = active(2, "\"cv\"").unwrap_err().to_string();
        assert!(e.contains("`contexts.kde_bandwidth`") && e.contains("4 samples"), "{e}");
        active(3, "\"cv\"").unwrap();
        active(2, "0.5").unwrap();
        // One episode gives the value model nothing to fit.
        let e = active(1, "0.5").unwrap_err().to_string();
        assert!(e.contains("`episodes`") && e.contains("active-reps"), "{e}");
    }
}

#[cfg(test)]
mod fuzz {
    use proptest::prelude::*;

    use super::super::ExperimentFile;

    const KEYS: &[&str] = &[
        "iterations",
        "episodes",
        "trials",
        "seed",
        "epsilon",
        "components",
        "em_iterations",
        "local_em_iterations",
        "bandwidth",
        "max_samples",
        "window",
        "region_max_points",
        "exploration",
        "kde_bandwidth",
        "per_dim",
        "fixed_dims",
        "init_std",
        "init_mean",
        "activation_bound",
    ];

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(512))]

        /// Arbitrary text never panics the parser or the validation.
        #[test]
        fn arbitrary_text_is_an_error_or_an_experiment(text in ".{0,400}") {
            if let Ok(file) = ExperimentFile::from_toml(&text) {
                let _ = file.resolve();
            }
        }

        /// A valid file with one value replaced by an extreme or odd one is
        /// refused with an error or accepted within the limits, never a
        /// panic, and an accepted one can start its trials.
        #[test]
        fn odd_values_are_errors_not_panics(
            key in proptest::sample::select(KEYS),
            value in proptest::sample::select(&[
                "0", "-1", "1e308", "-1e308", "nan", "inf", "18446744073709551615", "4294967295", "[]",
                "[0, 0, 0]", "[100000, 100000]", "\"cv\"", "\"x\"", "0.5", "1", "[1]", "[0]", "[2, 2]",
            ][..]),
        ) {
            let text = BASE
                .lines()
                .map(|l| match l.split_once(" = ") {
                    Some((k, _)) if k == key => format!("{key} = {value}"),
                    _ => l.replace(&format!("@{key}@"), value),
                })
                .map(|l| l.replace("@per_dim@", "[3, 3]"))
                .collect::<Vec<_>>()
                .join("\n");
            if let Ok(exp) = ExperimentFile::from_toml(&text).and_then(|f| f.resolve()) {
                for t in 0..exp.file.trials.min(2) {
                    let _ = crate::run::trial::TrialState::new(&exp, t);
                }
            }
        }
    }

    /// Every fuzzed key, in its section, with a valid value.
    const BASE: &str = "iterations = 2
episodes = 4
trials = 1
seed = 1
[task]
id = \"toy\"
[policy]
learner = \"local-reps\"
epsilon = 1.0
features = { kind = \"rbf\", per_dim = @per_dim@ }
model = \"gmm\"
components = 2
em_iterations = 2
local_em_iterations = 1
bandwidth = 1.5
init_std = [0.5]
init_mean = [0.0, 0.0, 0.0]
[contexts]
sampler = \"active-reps\"
window = 4
region_max_points = 10
exploration = 0.1
kde_bandwidth = \"cv\"
fixed_dims = [0]
[training_set]
max_samples = 50
activation_bound = 5.0
";

    #[test]
    fn the_fuzz_base_is_valid() {
        let text = BASE.replace("@per_dim@", "[3, 3]");
        ExperimentFile::from_toml(&text).unwrap().resolve().unwrap();
    }
}

#[cfg(test)]
mod external {
    use super::super::ExperimentFile;

    /// An external task described in full.
    const ARM: &str = r#"
iterations = 2
episodes = 6
[task]
id = "mujoco-arm"
context_low = [-0.5, 0.1]
context_high = [0.5, 0.6]
action_dim = 3
action_low = [-1.0, -1.0, -1.0]
action_high = [1.0, 1.0, 1.0]
initial_mean = [0.0, 0.1, 0.0]
initial_std = [0.3]
diagnostics = ["distance", "effort"]
exec = ["python3", "../../worker/python/examples/arm.py", "--model=./arm.xml", "--quick"]
[policy]
learner = "reps"
epsilon = 1.0
features = { kind = "linear" }
"#;

    fn error(text: &str) -> String {
        ExperimentFile::from_toml(text).and_then(|f| f.resolve()).unwrap_err().to_string()
    }

    #[test]
    fn an_external_task_is_described_in_the_file_and_survives_config_toml() {
        let file = ExperimentFile::from_toml(ARM).unwrap();
        let exp = file.resolve().unwrap();
        let spec = &exp.task;
        assert_eq!(spec.task_id, "mujoco-arm");
        assert_eq!((spec.context_box.low(), spec.context_box.high()), (&[-0.5, 0.1][..], &[0.5, 0.6][..]));
        assert_eq!(spec.action_dim, 3);
        assert_eq!(spec.action_bounds.as_ref().unwrap().high(), [1.0; 3]);
        assert_eq!(spec.initial_std, [0.3; 3], "one value stands for every action dimension");
        assert_eq!(spec.diagnostics, ["distance", "effort"]);
        assert_eq!((exp.context_low.len(), exp.action_dim), (2, 3));
        assert!(!file.task.is_built_in() && file.task.describes());
        let again = ExperimentFile::from_toml(&file.to_toml()).unwrap();
        assert_eq!(again, file, "config.toml holds the description");
        // Without bounds and diagnostics.
        let bare = ARM
            .lines()
            .filter(|l| !l.starts_with("action_") || l.starts_with("action_dim") || l.starts_with("diag"))
            .filter(|l| !l.starts_with("diag"))
            .collect::<Vec<_>>()
            .join("\n");
        let exp = ExperimentFile::from_toml(&bare).unwrap().resolve().unwrap();
        assert!(exp.task.action_bounds.is_none() && exp.task.diagnostics.is_empty());
    }

    #[test]
    fn exec_paths_are_resolved_against_the_experiment_s_directory() {
        let file = ExperimentFile::from_toml(ARM).unwrap();
        let exec = file.task.exec_resolved(std::path::Path::new("/lab/deploy/experiments"));
        assert_eq!(
            exec,
            [
                "python3",
                "/lab/deploy/experiments/../../worker/python/examples/arm.py",
                "--model=./arm.xml",
                "--quick"
            ]
        );
        let own = ARM.replace("\"python3\", ", "").replace("../../worker", "./worker");
        let exec = ExperimentFile::from_toml(&own).unwrap().task.exec_resolved(std::path::Path::new("/x"));
        assert_eq!(exec[0], "/x/./worker/python/examples/arm.py", "the program itself too");
    }

    #[test]
    fn a_bad_or_missing_description_names_the_field() {
        let cases = [
            (ARM.replace("action_dim = 3\n", ""), "task.action_dim", "is required"),
            (ARM.replace("context_low = [-0.5, 0.1]\n", ""), "task.context_low", "is required"),
            (ARM.replace("initial_mean = [0.0, 0.1, 0.0]\n", ""), "task.initial_mean", "is required"),
            (ARM.replace("initial_std = [0.3]\n", ""), "task.initial_std", "is required"),
            (ARM.replace("[0.5, 0.6]", "[0.5, 0.0]"), "task.context_high", "context_low"),
            (ARM.replace("[0.5, 0.6]", "[0.5]"), "task.context_high", "length"),
            (ARM.replace("action_dim = 3", "action_dim = 0"), "task.action_dim", "action dimension"),
            (ARM.replace("action_dim = 3", "action_dim = 4"), "task.action_low", "action bounds"),
            (ARM.replace("action_high = [1.0, 1.0, 1.0]\n", ""), "task.action_high", "give both or neither"),
            (
                ARM.replace("[0.0, 0.1, 0.0]", "[0.0, 1.5, 0.0]"),
                "task.initial_mean",
                "outside the action bounds",
            ),
            (ARM.replace("[0.0, 0.1, 0.0]", "[0.0, 0.1]"), "task.initial_mean", "2 entries"),
            (ARM.replace("initial_std = [0.3]", "initial_std = [0.3, 0.0, 0.3]"), "task.initial_std", "> 0"),
            (ARM.replace("initial_std = [0.3]", "initial_std = [0.3, 0.3]"), "task.initial_std", "2 entries"),
            (ARM.replace("\"effort\"", "\"\""), "task.diagnostics", "name 1"),
            (ARM.replace("\"mujoco-arm\"", "\"my arm\""), "task.id", "task id"),
            (ARM.replace("[task]", "[task]\nrobot = \"arm\""), "robot", "unknown field"),
        ];
        for (text, key, what) in cases {
            let e = error(&text);
            assert!(e.contains(key) && e.contains(what), "{key} / {what}: {e}");
        }
        let e = error(
            &ARM.lines()
                .filter(|l| !l.contains(" = [") && !l.contains("action_dim"))
                .collect::<Vec<_>>()
                .join("\n"),
        );
        assert!(
            e.contains("`task.id`") && e.contains("not a built-in task") && e.contains("context_low"),
            "{e}"
        );
    }

    #[test]
    fn a_built_in_task_described_again_is_refused_and_may_have_an_exec() {
        let toy = ARM.replace("\"mujoco-arm\"", "\"toy\"");
        let e = error(&toy);
        assert!(
            e.contains("`task.context_low`") && e.contains("built-in task") && e.contains("another id"),
            "{e}"
        );
        let e =
            error(&toy.replace("context_low = [-0.5, 0.1]\n", "").replace("context_high = [0.5, 0.6]\n", ""));
        assert!(e.contains("`task.action_dim`"), "the first field given is named: {e}");
        let only_exec: String = toy
            .lines()
            .filter(|l| l.starts_with("exec") || !(l.contains(" = [") || l.starts_with("action_dim")))
            .collect::<Vec<_>>()
            .join("\n");
        let exp = ExperimentFile::from_toml(&only_exec).unwrap().resolve().unwrap();
        assert_eq!(
            exp.task,
            curio_worker::task_spec("toy").unwrap(),
            "a port of a built-in task runs with exec"
        );
    }
}
