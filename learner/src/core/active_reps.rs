//! The ActiveREPS context step (thesis §4.1, eqs. 4.1–4.7; design §2).
//!
//! ActiveREPS maximises the expected improvement `Σ_s μ(s) (V(s) − V_old(s))`
//! (eq. 4.2), which is REPS with the modified reward
//! `r_mod(s, a) = R(s, a) − V_old(s)` (eqs. 4.4–4.6). One step:
//!
//! 1. `V̂_old`: a Gaussian process fitted to the previous iteration's
//!    `(s_i, R_i)` with LOO-CV hyperparameters ([`crate::core::gp`]).
//! 2. `r_mod_i = R_i − V̂_old(s_i)` over the training set.
//! 3. The REPS dual on `r_mod` with the feature constraint on the fixed part
//!    of the context only (eq. 4.3): `Σ p_i φ(s_fix,i) = mean_i φ(s_fix,i)`.
//!    With no fixed part there is no constraint, no θ, and the dual is
//!    one-dimensional in η.
//! 4. Context weights `w_i ∝ exp((r_mod_i − θᵀφ(s_fix,i)) / η)` (eq. 4.7,
//!    the [`RepsSolution`] weights).
//! 5. The new context distribution: a weighted KDE over the training
//!    contexts ([`crate::core::kde`]), sampled inside the context box with
//!    `s_fix` from the task and `s_free` from the KDE conditioned on it.
//!
//! Whether these weights also fit the policy (mode B) or another learner
//! does (mode A) is the caller's choice; [`ActiveRepsStep::weights`] exposes
//! them. Iteration 0 has no previous iteration and uses
//! [`ContextDistribution::uniform`].

use curio_proto::{FeatureMap, Stream};
use faer::{Mat, MatRef};

use crate::core::context_box::ContextBox;
use crate::core::exec::{Executor, Sequential};
use crate::core::features::{FeatureError, feature_matrix};
use crate::core::gp::{Gp, GpError, GpParams};
use crate::core::kde::{BandwidthRule, Kde, KdeCv, KdeError};
use crate::core::reps::{DualSolver, RepsError, RepsProblem, RepsSolution, Solver};

/// Why an ActiveREPS step failed.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ActiveRepsError {
    /// A setting is out of range.
    #[error("invalid ActiveREPS {name}: {reason}")]
    Param {
        /// Setting.
        name: &'static str,
        /// What is allowed.
        reason: &'static str,
    },
    /// Inputs disagree in size.
    #[error("{what} has {got} entries, expected {expected}")]
    Shape {
        /// Which input.
        what: &'static str,
        /// Expected.
        expected: usize,
        /// Given.
        got: usize,
    },
    /// The fixed part given to a sampler does not fit its distribution.
    #[error(
        "the context distribution has {expected} fixed dimensions but {got} fixed values were given; pass the task's fixed part exactly when the distribution has one"
    )]
    FixedPart {
        /// Fixed dimensions of the distribution.
        expected: usize,
        /// Values given.
        got: usize,
    },
    /// The value-function GP failed.
    #[error(transparent)]
    Gp(#[from] GpError),
    /// The KDE failed.
    #[error(transparent)]
    Kde(#[from] KdeError),
    /// The REPS dual failed.
    #[error(transparent)]
    Reps(#[from] RepsError),
    /// The fixed-part feature map does not fit.
    #[error(transparent)]
    Features(#[from] FeatureError),
}

/// `(contexts, returns)`: contexts one per row (`N × d_s`), oldest first.
#[derive(Clone, Copy, Debug)]
pub struct ContextData<'a> {
    /// Contexts, one per row.
    pub contexts: MatRef<'a, f64>,
    /// Returns, one per context.
    pub returns: &'a [f64],
}

impl<'a> ContextData<'a> {
    /// Pairs contexts and returns.
    #[must_use]
    pub fn new(contexts: MatRef<'a, f64>, returns: &'a [f64]) -> Self {
        Self { contexts, returns }
    }
}

/// Settings of the ActiveREPS context step.
#[derive(Clone, Debug, PartialEq)]
pub struct ActiveRepsParams {
    epsilon: f64,
    fixed_dims: Vec<usize>,
    fixed_features: FeatureMap,
    gp: GpParams,
    bandwidth: BandwidthRule,
    solver: Solver,
}

/// The context distribution ActiveREPS hands to the episode sampler.
#[derive(Clone, Debug, PartialEq)]
pub enum ContextDistribution {
    /// Uniform over the box (iteration 0); fixed dimensions take the task's
    /// values.
    Uniform {
        /// The context box.
        bounds: ContextBox,
        /// Dimensions the task fixes (strictly increasing).
        fixed_dims: Vec<usize>,
    },
    /// The weighted KDE of an ActiveREPS step, truncated to the box.
    Kde {
        /// The density estimate.
        kde: Kde,
        /// The context box.
        bounds: ContextBox,
        /// Dimensions the task fixes (strictly increasing).
        fixed_dims: Vec<usize>,
    },
}

impl ContextDistribution {
    /// The uniform distribution over `bounds` with the given fixed
    /// dimensions (empty when the learner chooses the whole context).
    ///
    /// # Errors
    /// Fixed dimensions that are not strictly increasing or out of range.
    pub fn uniform(bounds: ContextBox, fixed_dims: Vec<usize>) -> Result<Self, ActiveRepsError> {
        check_fixed_dims(&fixed_dims, bounds.dim())?;
        Ok(Self::Uniform { bounds, fixed_dims })
    }

    /// Dimensions the task fixes.
    #[must_use]
    pub fn fixed_dims(&self) -> &[usize] {
        match self {
            Self::Uniform { fixed_dims, .. } | Self::Kde { fixed_dims, .. } => fixed_dims,
        }
    }

    /// The context box.
    #[must_use]
    pub fn bounds(&self) -> &ContextBox {
        match self {
            Self::Uniform { bounds, .. } | Self::Kde { bounds, .. } => bounds,
        }
    }

    /// Draws one context. `fixed` holds the task's values of the fixed
    /// dimensions, in order; it must be given exactly when there are fixed
    /// dimensions (`Some(&[])` is accepted when there are none).
    ///
    /// # Errors
    /// [`ActiveRepsError::FixedPart`] when `fixed` does not match the fixed
    /// dimensions, [`KdeError::NonFinite`] for non-finite fixed values.
    pub fn sample(&self, stream: &mut Stream, fixed: Option<&[f64]>) -> Result<Vec<f64>, ActiveRepsError> {
        let fixed_dims = self.fixed_dims();
        let values = fixed.unwrap_or(&[]);
        if values.len() != fixed_dims.len() {
            return Err(ActiveRepsError::FixedPart { expected: fixed_dims.len(), got: values.len() });
        }
        if values.iter().any(|v| !v.is_finite()) {
            return Err(KdeError::NonFinite("fixed context values").into());
        }
        match self {
            Self::Uniform { bounds, .. } => {
                let mut x = vec![0.0; bounds.dim()];
                let mut next = 0;
                for (j, slot) in x.iter_mut().enumerate() {
                    if fixed_dims.get(next) == Some(&j) {
                        *slot = values[next];
                        next += 1;
                    } else {
                        *slot = stream.uniform_in(bounds.low()[j], bounds.high()[j]);
                    }
                }
                Ok(x)
            }
            Self::Kde { kde, bounds, .. } => Ok(kde.sample_conditional(stream, fixed_dims, values, bounds)?),
        }
    }
}

/// Diagnostics of one step, for metrics.
#[derive(Clone, Debug, PartialEq)]
pub struct ActiveRepsDiagnostics {
    /// The value-function GP (`None` when a baseline was given).
    pub value_model: Option<Gp>,
    /// Its LOO log predictive probability.
    pub gp_loo_log_predictive: Option<f64>,
    /// Temperature η of the context dual.
    pub eta: f64,
    /// Achieved `KL(p‖q)`.
    pub kl: f64,
    /// Bandwidths of the KDE.
    pub bandwidth: Vec<f64>,
    /// KDE cross-validation details (`None` for a fixed bandwidth).
    pub kde_cv: Option<KdeCv>,
}

/// The result of one ActiveREPS context step.
#[derive(Clone, Debug, PartialEq)]
pub struct ActiveRepsStep {
    /// Context weights over the training set (sum 1), the REPS weights of
    /// eq. 4.7; mode B fits the policy with them.
    pub weights: Vec<f64>,
    /// `V̂_old(s_i)` at the training contexts.
    pub baseline: Vec<f64>,
    /// `r_mod_i = R_i − V̂_old(s_i)`.
    pub modified_returns: Vec<f64>,
    /// The REPS solution of the context dual.
    pub reps: RepsSolution,
    /// The new context distribution.
    pub distribution: ContextDistribution,
    /// Diagnostics.
    pub diagnostics: ActiveRepsDiagnostics,
}

fn check_fixed_dims(fixed: &[usize], dim: usize) -> Result<(), ActiveRepsError> {
    if fixed.windows(2).any(|w| w[0] >= w[1]) || fixed.iter().any(|&j| j >= dim) {
        return Err(ActiveRepsError::Param {
            name: "fixed_dims",
            reason: "must be strictly increasing context dimensions",
        });
    }
    Ok(())
}

impl ActiveRepsParams {
    /// A step with bound `ε` on `KL(p‖q)` of the context distribution, no
    /// fixed part, LOO-CV GP defaults, 5-fold CV bandwidth and the Newton
    /// solver.
    ///
    /// # Errors
    /// If `ε` is not finite and positive.
    pub fn new(epsilon: f64) -> Result<Self, ActiveRepsError> {
        if !(epsilon.is_finite() && epsilon > 0.0) {
            return Err(ActiveRepsError::Param { name: "epsilon", reason: "must be finite and > 0" });
        }
        Ok(Self {
            epsilon,
            fixed_dims: Vec::new(),
            fixed_features: FeatureMap::Linear,
            gp: GpParams::new(),
            bandwidth: BandwidthRule::cross_validated(),
            solver: Solver::default(),
        })
    }

    /// The context dimensions the task fixes (`s_fix`, strictly increasing)
    /// and the features `φ(s_fix)` of their constraint (eq. 4.3), evaluated
    /// on the sub-vector of the fixed dimensions. An empty list removes the
    /// constraint.
    ///
    /// # Errors
    /// Dimensions that are not strictly increasing.
    pub fn fixed(mut self, dims: Vec<usize>, features: FeatureMap) -> Result<Self, ActiveRepsError> {
        check_fixed_dims(&dims, usize::MAX)?;
        self.fixed_dims = dims;
        self.fixed_features = features;
        Ok(self)
    }

    /// The GP hyperparameter search.
    #[must_use]
    pub fn gp(mut self, gp: GpParams) -> Self {
        self.gp = gp;
        self
    }

    /// The KDE bandwidth rule.
    #[must_use]
    pub fn bandwidth(mut self, rule: BandwidthRule) -> Self {
        self.bandwidth = rule;
        self
    }

    /// The dual solver.
    #[must_use]
    pub fn solver(mut self, solver: Solver) -> Self {
        self.solver = solver;
        self
    }

    /// The fixed dimensions.
    #[must_use]
    pub fn fixed_dims(&self) -> &[usize] {
        &self.fixed_dims
    }

    /// One context step: `V̂_old` fitted on `previous`, the dual on the
    /// training set, and the KDE over its contexts. `stream` deals the KDE
    /// cross-validation folds.
    ///
    /// # Errors
    /// Shapes, the GP fit, the dual, the fixed-part features or the KDE.
    pub fn context_step(
        &self,
        previous: ContextData<'_>,
        training: ContextData<'_>,
        bounds: &ContextBox,
        stream: &mut Stream,
    ) -> Result<ActiveRepsStep, ActiveRepsError> {
        self.context_step_with(previous, training, bounds, stream, &Sequential)
    }

    /// [`context_step`](Self::context_step) with the GP's grid of
    /// hyperparameters, the KDE cross-validation's rows of distances and
    /// its blocks of held-out points run as tasks of `exec`: the same bits
    /// on any executor.
    ///
    /// # Errors
    /// As [`context_step`](Self::context_step).
    pub fn context_step_with(
        &self,
        previous: ContextData<'_>,
        training: ContextData<'_>,
        bounds: &ContextBox,
        stream: &mut Stream,
        exec: &dyn Executor,
    ) -> Result<ActiveRepsStep, ActiveRepsError> {
        let ds = bounds.dim();
        if previous.contexts.ncols() != ds {
            return Err(ActiveRepsError::Shape {
                what: "previous contexts (columns)",
                expected: ds,
                got: previous.contexts.ncols(),
            });
        }
        let fit = self.gp.fit_with(previous.contexts, previous.returns, exec)?;
        check_training(training, ds)?;
        let baseline = fit.gp.predict_means(training.contexts)?;
        let mut step = self.step_on_baseline(&baseline, training, bounds, stream, exec)?;
        step.diagnostics.gp_loo_log_predictive = Some(fit.loo_log_predictive);
        step.diagnostics.value_model = Some(fit.gp);
        Ok(step)
    }

    /// [`context_step`](Self::context_step) with `V̂_old(s_i)` given at the
    /// training contexts instead of fitted.
    ///
    /// # Errors
    /// Shapes, the dual, the fixed-part features or the KDE.
    pub fn context_step_with_baseline(
        &self,
        baseline: &[f64],
        training: ContextData<'_>,
        bounds: &ContextBox,
        stream: &mut Stream,
    ) -> Result<ActiveRepsStep, ActiveRepsError> {
        self.step_on_baseline(baseline, training, bounds, stream, &Sequential)
    }

    fn step_on_baseline(
        &self,
        baseline: &[f64],
        training: ContextData<'_>,
        bounds: &ContextBox,
        stream: &mut Stream,
        exec: &dyn Executor,
    ) -> Result<ActiveRepsStep, ActiveRepsError> {
        let ds = bounds.dim();
        check_training(training, ds)?;
        check_fixed_dims(&self.fixed_dims, ds)?;
        let n = training.returns.len();
        if baseline.len() != n {
            return Err(ActiveRepsError::Shape { what: "baseline", expected: n, got: baseline.len() });
        }
        let modified_returns: Vec<f64> = training.returns.iter().zip(baseline).map(|(r, v)| r - v).collect();
        let phi = if self.fixed_dims.is_empty() {
            Mat::zeros(n, 0)
        } else {
            let fixed =
                Mat::from_fn(n, self.fixed_dims.len(), |i, k| training.contexts[(i, self.fixed_dims[k])]);
            feature_matrix(&self.fixed_features, fixed.as_ref())?
        };
        let problem = RepsProblem::builder(&modified_returns, phi.as_ref()).epsilon(self.epsilon).build()?;
        let reps = self.solver.solve(&problem)?;
        let fit = Kde::fit_with(training.contexts, &reps.weights, &self.bandwidth, stream, exec)?;
        let diagnostics = ActiveRepsDiagnostics {
            value_model: None,
            gp_loo_log_predictive: None,
            eta: reps.eta,
            kl: reps.kl,
            bandwidth: fit.kde.bandwidth().to_vec(),
            kde_cv: fit.cv,
        };
        Ok(ActiveRepsStep {
            weights: reps.weights.clone(),
            baseline: baseline.to_vec(),
            modified_returns,
            reps,
            distribution: ContextDistribution::Kde {
                kde: fit.kde,
                bounds: bounds.clone(),
                fixed_dims: self.fixed_dims.clone(),
            },
            diagnostics,
        })
    }
}

fn check_training(training: ContextData<'_>, ds: usize) -> Result<(), ActiveRepsError> {
    if training.contexts.ncols() != ds {
        return Err(ActiveRepsError::Shape {
            what: "training contexts (columns)",
            expected: ds,
            got: training.contexts.ncols(),
        });
    }
    if training.returns.len() != training.contexts.nrows() {
        return Err(ActiveRepsError::Shape {
            what: "training returns",
            expected: training.contexts.nrows(),
            got: training.returns.len(),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use curio_proto::{Purpose, StreamKey};

    use super::*;

    fn stream(index: u64) -> Stream {
        StreamKey::new(4, 0, 1, Purpose::TEST, index).stream()
    }

    fn unit_box() -> ContextBox {
        ContextBox::new(vec![0.0, -1.0], vec![1.0, 1.0]).unwrap()
    }

    /// Training set: contexts in the box, returns that depend on them.
    fn training(n: usize, index: u64) -> (Mat<f64>, Vec<f64>) {
        let mut s = stream(index);
        let b = unit_box();
        let rows: Vec<Vec<f64>> = (0..n).map(|_| b.sample_uniform(&mut s)).collect();
        let c = Mat::from_fn(n, 2, |i, j| rows[i][j]);
        let r = (0..n)
            .map(|i| -(c[(i, 0)] - 0.3).powi(2) + 0.5 * c[(i, 1)] + 0.1 * s.standard_normal())
            .collect();
        (c, r)
    }

    /// With a constant `V̂_old`, `r_mod` is the return shifted by a constant,
    /// so ActiveREPS is REPS on the contexts with the same features and ε.
    #[test]
    fn constant_value_function_reduces_to_reps_on_contexts() {
        let (c, r) = training(120, 1);
        let bounds = unit_box();
        // A GP on constant previous returns predicts that constant.
        let prev_c = Mat::from_fn(20, 2, |i, j| c[(i, j)]);
        let prev_r = vec![-0.7; 20];
        for fixed in [vec![], vec![1]] {
            let params =
                ActiveRepsParams::new(0.8).unwrap().fixed(fixed.clone(), FeatureMap::Quadratic).unwrap();
            let step = params
                .context_step(
                    ContextData::new(prev_c.as_ref(), &prev_r),
                    ContextData::new(c.as_ref(), &r),
                    &bounds,
                    &mut stream(2),
                )
                .unwrap();
            assert!(step.baseline.iter().all(|v| (v + 0.7).abs() < 1e-12));
            let phi = if fixed.is_empty() {
                Mat::zeros(120, 0)
            } else {
                feature_matrix(&FeatureMap::Quadratic, Mat::from_fn(120, 1, |i, _| c[(i, 1)]).as_ref())
                    .unwrap()
            };
            let reference = Solver::default()
                .solve(&RepsProblem::builder(&r, phi.as_ref()).epsilon(0.8).build().unwrap())
                .unwrap();
            assert!((step.reps.eta - reference.eta).abs() <= 1e-9 * reference.eta, "{fixed:?}");
            for (a, b) in step.weights.iter().zip(&reference.weights) {
                assert!((a - b).abs() <= 1e-10, "{fixed:?}: {a} vs {b}");
            }
            assert!((step.diagnostics.kl - 0.8).abs() < 1e-6);
            assert_eq!(step.reps.theta.len(), if fixed.is_empty() { 0 } else { 3 });
            // An injected constant baseline gives the same step, bit for bit
            // in the weights up to the shift's rounding.
            let injected = params
                .context_step_with_baseline(
                    &[3.0; 120],
                    ContextData::new(c.as_ref(), &r),
                    &bounds,
                    &mut stream(2),
                )
                .unwrap();
            for (a, b) in injected.weights.iter().zip(&reference.weights) {
                assert!((a - b).abs() <= 1e-10);
            }
        }
    }

    /// Without a fixed part the dual has only η, and the weights are the
    /// exponential tilt `w_i ∝ exp(r_mod_i / η)` with KL = ε.
    #[test]
    fn without_a_fixed_part_the_dual_is_one_dimensional() {
        let (c, r) = training(60, 3);
        let baseline: Vec<f64> = (0..60).map(|i| 0.2 * c[(i, 0)]).collect();
        let step = ActiveRepsParams::new(0.5)
            .unwrap()
            .bandwidth(BandwidthRule::Fixed(vec![0.1]))
            .context_step_with_baseline(
                &baseline,
                ContextData::new(c.as_ref(), &r),
                &unit_box(),
                &mut stream(4),
            )
            .unwrap();
        assert!(step.reps.theta.is_empty());
        assert!(step.reps.kl_bound_active && (step.reps.kl - 0.5).abs() < 1e-6);
        let eta = step.reps.eta;
        let logits: Vec<f64> = step.modified_returns.iter().map(|m| m / eta).collect();
        let max = logits.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let z: f64 = logits.iter().map(|l| (l - max).exp()).sum();
        for (w, l) in step.weights.iter().zip(&logits) {
            assert!((w - (l - max).exp() / z).abs() < 1e-12);
        }
        for (m, (ri, b)) in step.modified_returns.iter().zip(r.iter().zip(&baseline)) {
            assert_eq!(*m, ri - b);
        }
        assert_eq!(step.diagnostics.bandwidth, vec![0.1, 0.1]);
        assert!(step.diagnostics.kde_cv.is_none());
    }

    /// The KDE puts its mass where the modified return is high, and samples
    /// respect the box and the fixed part.
    #[test]
    fn distribution_concentrates_on_high_improvement_and_respects_the_fixed_part() {
        let (c, r) = training(200, 5);
        let bounds = unit_box();
        // Improvement only for s₀ > 0.7.
        let baseline: Vec<f64> = (0..200).map(|i| if c[(i, 0)] > 0.7 { r[i] - 1.0 } else { r[i] }).collect();
        let params = ActiveRepsParams::new(1.0).unwrap();
        let step = params
            .context_step_with_baseline(&baseline, ContextData::new(c.as_ref(), &r), &bounds, &mut stream(6))
            .unwrap();
        let mut s = stream(7);
        let n = 2_000;
        let high = (0..n).filter(|_| step.distribution.sample(&mut s, None).unwrap()[0] > 0.7).count();
        // Uniform would give 30 %.
        assert!(high as f64 / n as f64 > 0.6, "{high} of {n}");
        assert!(step.diagnostics.kde_cv.is_some());

        let fixed = params.fixed(vec![1], FeatureMap::Linear).unwrap();
        let step = fixed
            .context_step_with_baseline(&baseline, ContextData::new(c.as_ref(), &r), &bounds, &mut stream(6))
            .unwrap();
        for _ in 0..200 {
            let x = step.distribution.sample(&mut s, Some(&[0.25])).unwrap();
            assert_eq!(x[1], 0.25);
            assert!(bounds.contains_in(0, x[0]));
        }
        assert!(matches!(step.distribution.sample(&mut s, None), Err(ActiveRepsError::FixedPart { .. })));
        assert!(step.reps.feature_error < 1e-8);
    }

    #[test]
    fn uniform_distribution_and_errors() {
        let bounds = unit_box();
        let d = ContextDistribution::uniform(bounds.clone(), vec![0]).unwrap();
        let mut s = stream(8);
        for _ in 0..100 {
            let x = d.sample(&mut s, Some(&[2.0])).unwrap();
            assert_eq!(x[0], 2.0);
            assert!(bounds.contains_in(1, x[1]));
        }
        assert!(matches!(
            d.sample(&mut s, Some(&[])),
            Err(ActiveRepsError::FixedPart { expected: 1, got: 0 })
        ));
        let free = ContextDistribution::uniform(bounds.clone(), vec![]).unwrap();
        assert!(bounds.contains(&free.sample(&mut s, None).unwrap()));
        assert!(free.sample(&mut s, Some(&[1.0])).is_err());
        assert!(ContextDistribution::uniform(bounds.clone(), vec![1, 1]).is_err());
        assert!(ContextDistribution::uniform(bounds.clone(), vec![2]).is_err());
        assert!(ActiveRepsParams::new(0.0).is_err());
        assert!(ActiveRepsParams::new(1.0).unwrap().fixed(vec![1, 0], FeatureMap::Linear).is_err());

        let (c, r) = training(30, 9);
        let p = ActiveRepsParams::new(1.0).unwrap();
        let e = p
            .context_step_with_baseline(&[0.0; 3], ContextData::new(c.as_ref(), &r), &bounds, &mut s)
            .unwrap_err();
        assert!(matches!(e, ActiveRepsError::Shape { what: "baseline", .. }));
        let e = p
            .context_step(
                ContextData::new(c.as_ref(), &r[..5]),
                ContextData::new(c.as_ref(), &r),
                &bounds,
                &mut s,
            )
            .unwrap_err();
        assert!(matches!(e, ActiveRepsError::Gp(GpError::Shape { .. })));
        let out_of_range = p.clone().fixed(vec![2], FeatureMap::Linear).unwrap();
        let e = out_of_range
            .context_step_with_baseline(&[0.0; 30], ContextData::new(c.as_ref(), &r), &bounds, &mut s)
            .unwrap_err();
        assert!(matches!(e, ActiveRepsError::Param { name: "fixed_dims", .. }));
    }
}
