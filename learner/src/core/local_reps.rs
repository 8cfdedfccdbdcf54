//! LocalREPS (thesis §3.3, eqs. 3.14–3.18): REPS solved around one query
//! context.
//!
//! For a query `s₀` every sample gets the kernel activation
//! `k_i = exp(−‖s_i − s₀‖² / (2σ))` (eq. 3.14; σ is the bandwidth as the
//! thesis writes it, a squared length). The base distribution becomes
//! `q_i ∝ k_i` (eq. 3.15), the feature target the kernel-weighted mean
//! `φ̂_{s₀} = Σ k_i φ_i / Σ k_i` (eq. 3.16), and the dual is the REPS dual with
//! these; its weights `w_i ∝ k_i exp(δ_i/η)` (eqs. 3.17–3.18) fit the policy
//! locally, which is then evaluated at `s₀`. One dual solve per query, so the
//! learner computes each episode's action distribution and ships it with the
//! episode.

use curio_proto::{FeatureMap, GaussianSnapshot, PolicySnapshot, Stream};
use faer::{Mat, MatRef};

use crate::core::exec::{Executor, Sequential, map};
use crate::core::features::feature_matrix;
use crate::core::linalg::{cholesky_jittered, to_row_major};
use crate::core::policy::{ConditionalGmm, GmmParams, LinearGaussianParams, PolicyError};
use crate::core::reps::{DualSolver, RepsError, RepsProblem, RepsSolution, Solver};

/// The local policy model.
#[derive(Clone, Debug, PartialEq)]
pub enum LocalModel {
    /// A linear-Gaussian fit, evaluated at the query: one Gaussian.
    LinearGaussian(LinearGaussianParams),
    /// A joint GMM fit, conditioned on the query.
    Gmm {
        /// EM settings.
        params: GmmParams,
        /// How each query's mixture is fitted.
        fit: LocalFit,
    },
}

/// A warm-started query's policy keeps the components whose weight at the
/// query is at least this fraction of the largest.
const NEGLIGIBLE_COMPONENT: f64 = 1e-12;

/// How LocalREPS fits the mixture at each query.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LocalFit {
    /// The thesis: a fresh EM fit at every query (k-means++ start from the
    /// query's own stream, every EM iteration on the query's weights).
    Independent,
    /// One EM fit over all samples per batch of queries, weighted by the
    /// mean of the queries' local weights ([`GmmParams::fit_shared`]), then `iterations` EM iterations on each
    /// query's weights started from it ([`GmmParams::refit`]). The first of
    /// them reuses the shared E-step, so one iteration costs one M-step.
    /// The conditional is read off the components' factors
    /// ([`Gmm::conditional_from_factors`](crate::core::policy::Gmm::conditional_from_factors)),
    /// and components whose weight at the query is below `1e-12` of the
    /// largest are left out of its snapshot.
    WarmStart {
        /// EM iterations per query (≥ 1).
        iterations: usize,
    },
}

/// Settings of LocalREPS.
#[derive(Clone, Debug, PartialEq)]
pub struct LocalReps {
    /// Kernel bandwidth σ of eq. 3.14 (> 0).
    pub bandwidth: f64,
    /// Relative-entropy bound ε.
    pub epsilon: f64,
    /// Features of the local feature constraint.
    pub features: FeatureMap,
    /// The local policy model.
    pub model: LocalModel,
    /// Samples whose kernel activation is below `kernel_cutoff · max_i k_i`
    /// are left out of the local problem (0 keeps all).
    pub kernel_cutoff: f64,
    /// The dual solver.
    pub solver: Solver,
}

/// Why LocalREPS failed at a query.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum LocalRepsError {
    /// A setting is out of range.
    #[error("invalid LocalREPS {name}: {reason}")]
    Param {
        /// Setting.
        name: &'static str,
        /// What is allowed.
        reason: &'static str,
    },
    /// The query has the wrong dimension or is not finite.
    #[error("query context has {got} finite entries, expected {expected}")]
    Query {
        /// Expected dimension.
        expected: usize,
        /// Given.
        got: usize,
    },
    /// No sample is near enough to the query to carry weight.
    #[error("no sample has kernel weight at the query; increase the LocalREPS bandwidth")]
    NoSupport,
    /// The local dual failed.
    #[error(transparent)]
    Reps(#[from] RepsError),
    /// The local policy fit failed.
    #[error(transparent)]
    Policy(#[from] PolicyError),
}

/// The action distribution LocalREPS found for one query.
#[derive(Clone, Debug, PartialEq)]
pub enum LocalPolicy {
    /// A Gaussian over the action.
    Gaussian {
        /// Mean.
        mean: Vec<f64>,
        /// Covariance.
        covariance: Mat<f64>,
    },
    /// A conditional mixture; sample it at the query context.
    Mixture(ConditionalGmm),
}

impl LocalPolicy {
    /// The snapshot a worker samples the episode's action from.
    ///
    /// # Errors
    /// If the covariance is not positive definite.
    pub fn snapshot(&self) -> Result<PolicySnapshot, PolicyError> {
        match self {
            Self::Gaussian { mean, covariance } => {
                let (l, _) = cholesky_jittered(covariance.as_ref(), 1e-12)
                    .ok_or(PolicyError::NotPositiveDefinite("local action"))?;
                Ok(PolicySnapshot::Gaussian(GaussianSnapshot {
                    mean: mean.clone(),
                    chol: to_row_major(l.as_ref()),
                }))
            }
            Self::Mixture(m) => Ok(PolicySnapshot::ConditionalGmm(m.snapshot())),
        }
    }
}

/// The result at one query.
#[derive(Clone, Debug, PartialEq)]
pub struct LocalSolution {
    /// The local dual's solution; `weights` are over the samples that were
    /// kept, listed in `support`.
    pub reps: RepsSolution,
    /// Indices of the samples in the local problem.
    pub support: Vec<usize>,
    /// The policy at the query.
    pub policy: LocalPolicy,
}

impl LocalReps {
    fn check(&self) -> Result<(), LocalRepsError> {
        if !(self.bandwidth.is_finite() && self.bandwidth > 0.0) {
            return Err(LocalRepsError::Param { name: "bandwidth", reason: "must be finite and > 0" });
        }
        if !(self.kernel_cutoff.is_finite() && (0.0..1.0).contains(&self.kernel_cutoff)) {
            return Err(LocalRepsError::Param { name: "kernel_cutoff", reason: "must be in [0, 1)" });
        }
        if let LocalModel::Gmm { fit: LocalFit::WarmStart { iterations: 0 }, .. } = self.model {
            return Err(LocalRepsError::Param { name: "local_em_iterations", reason: "must be at least 1" });
        }
        Ok(())
    }

    /// Solves LocalREPS at `query` over samples with contexts `S` (`N × d_s`),
    /// actions `A` (`N × d_a`) and returns `R`. `stream` initialises a GMM
    /// model (unused for the linear-Gaussian one); see
    /// [`solve_batch`](Self::solve_batch) for many queries on the same
    /// samples.
    ///
    /// # Errors
    /// Settings, the query, no support, the dual or the fit.
    pub fn solve_at(
        &self,
        contexts: MatRef<'_, f64>,
        actions: MatRef<'_, f64>,
        returns: &[f64],
        query: &[f64],
        stream: &mut Stream,
    ) -> Result<LocalSolution, LocalRepsError> {
        if let LocalModel::Gmm { fit: LocalFit::WarmStart { .. }, .. } = self.model {
            let queries = [query.to_vec()];
            return Ok(self
                .solve_batch(contexts, actions, returns, &queries, stream, |_| unreachable!())?
                .remove(0));
        }
        self.check()?;
        let (reps, support) = self.local_dual(contexts, returns, query)?;
        let policy = self.independent_fit(contexts, actions, &reps, &support, query, stream)?;
        Ok(LocalSolution { reps, support, policy })
    }

    /// Solves LocalREPS at every query of `queries` over the same samples.
    /// Query `k`'s independent GMM fit draws from `stream_of(k)`; with
    /// [`LocalFit::WarmStart`] the shared fit draws from `shared_stream`
    /// instead and uses as its sample weights the mean over the queries of
    /// their normalised local weights (after all local duals are solved), so
    /// that its components sit where the queries' weights are.
    ///
    /// # Errors
    /// Settings, a query, no support, a dual or a fit.
    pub fn solve_batch(
        &self,
        contexts: MatRef<'_, f64>,
        actions: MatRef<'_, f64>,
        returns: &[f64],
        queries: &[Vec<f64>],
        shared_stream: &mut Stream,
        stream_of: impl Fn(usize) -> Stream + Sync,
    ) -> Result<Vec<LocalSolution>, LocalRepsError> {
        self.solve_batch_with(contexts, actions, returns, queries, shared_stream, stream_of, &Sequential)
    }

    /// [`solve_batch`](Self::solve_batch) with the independent work run by
    /// `exec`: each query's dual, each query's local fit (warm-started or
    /// independent) and the shared fit's components are tasks, reduced in
    /// query (component) order, so the result is the same bits whatever
    /// `exec` is.
    ///
    /// # Errors
    /// As [`solve_batch`](Self::solve_batch); the error of the first query
    /// that fails.
    #[allow(clippy::too_many_arguments)]
    pub fn solve_batch_with(
        &self,
        contexts: MatRef<'_, f64>,
        actions: MatRef<'_, f64>,
        returns: &[f64],
        queries: &[Vec<f64>],
        shared_stream: &mut Stream,
        stream_of: impl Fn(usize) -> Stream + Sync,
        exec: &dyn Executor,
    ) -> Result<Vec<LocalSolution>, LocalRepsError> {
        self.check()?;
        let n = contexts.nrows();
        if actions.nrows() != n {
            return Err(PolicyError::Shape { what: "actions", expected: n, got: actions.nrows() }.into());
        }
        let ds = contexts.ncols();
        match &self.model {
            LocalModel::Gmm { params, fit: LocalFit::WarmStart { iterations } } => {
                let duals: Vec<(RepsSolution, Vec<usize>)> =
                    map(exec, queries.len(), &|k| self.local_dual(contexts, returns, &queries[k]))
                        .into_iter()
                        .collect::<Result<_, _>>()?;
                let mut mean_weight = vec![0.0; n];
                for (reps, support) in &duals {
                    let total: f64 = reps.weights.iter().sum();
                    for (&i, w) in support.iter().zip(&reps.weights) {
                        mean_weight[i] += w / total;
                    }
                }
                let joint = joint_rows(contexts, actions, &(0..n).collect::<Vec<_>>());
                let shared = params.fit_shared_with(joint.as_ref(), &mean_weight, shared_stream, exec)?;
                let policies = map(exec, queries.len(), &|k| -> Result<ConditionalGmm, LocalRepsError> {
                    let (reps, support) = &duals[k];
                    let model = params.refit(&shared, support, &reps.weights, *iterations)?;
                    let mut policy = model.conditional_from_factors(ds)?;
                    // The snapshot is sampled at the query only.
                    policy.retain_near(&queries[k], NEGLIGIBLE_COMPONENT)?;
                    Ok(policy)
                });
                duals
                    .into_iter()
                    .zip(policies)
                    .map(|((reps, support), policy)| {
                        Ok(LocalSolution { reps, support, policy: LocalPolicy::Mixture(policy?) })
                    })
                    .collect()
            }
            _ => map(exec, queries.len(), &|k| {
                let query = &queries[k];
                let (reps, support) = self.local_dual(contexts, returns, query)?;
                let policy =
                    self.independent_fit(contexts, actions, &reps, &support, query, &mut stream_of(k))?;
                Ok(LocalSolution { reps, support, policy })
            })
            .into_iter()
            .collect(),
        }
    }

    /// The local dual at `query` and the samples it is over.
    fn local_dual(
        &self,
        contexts: MatRef<'_, f64>,
        returns: &[f64],
        query: &[f64],
    ) -> Result<(RepsSolution, Vec<usize>), LocalRepsError> {
        let ds = contexts.ncols();
        if query.len() != ds || query.iter().any(|x| !x.is_finite()) {
            return Err(LocalRepsError::Query {
                expected: ds,
                got: query.iter().filter(|x| x.is_finite()).count(),
            });
        }
        // Kernel activations in the log domain, scaled so that the largest
        // is 1: a query far from every sample still has a defined support.
        let log_k: Vec<f64> = (0..contexts.nrows())
            .map(|i| {
                let d2: f64 = (0..ds).map(|j| (contexts[(i, j)] - query[j]).powi(2)).sum();
                -d2 / (2.0 * self.bandwidth)
            })
            .collect();
        let max_log = log_k.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        if !max_log.is_finite() {
            return Err(LocalRepsError::NoSupport);
        }
        let k: Vec<f64> = log_k.iter().map(|l| libm::exp(l - max_log)).collect();
        let support: Vec<usize> =
            (0..k.len()).filter(|&i| k[i] > 0.0 && k[i] >= self.kernel_cutoff).collect();
        if support.is_empty() {
            return Err(LocalRepsError::NoSupport);
        }
        let sub_contexts = Mat::from_fn(support.len(), ds, |i, j| contexts[(support[i], j)]);
        let sub_returns: Vec<f64> = support.iter().map(|&i| returns[i]).collect();
        let sub_k: Vec<f64> = support.iter().map(|&i| k[i]).collect();
        let phi = feature_matrix(&self.features, sub_contexts.as_ref()).map_err(PolicyError::from)?;
        let problem =
            RepsProblem::builder(&sub_returns, phi.as_ref()).base(&sub_k).epsilon(self.epsilon).build()?;
        Ok((self.solver.solve(&problem)?, support))
    }

    /// The thesis' local fit: the model fitted afresh on the support with
    /// the dual's weights, evaluated at the query.
    fn independent_fit(
        &self,
        contexts: MatRef<'_, f64>,
        actions: MatRef<'_, f64>,
        reps: &RepsSolution,
        support: &[usize],
        query: &[f64],
        stream: &mut Stream,
    ) -> Result<LocalPolicy, LocalRepsError> {
        let ds = contexts.ncols();
        Ok(match &self.model {
            LocalModel::LinearGaussian(params) => {
                let sub_contexts = Mat::from_fn(support.len(), ds, |i, j| contexts[(support[i], j)]);
                let sub_actions =
                    Mat::from_fn(support.len(), actions.ncols(), |i, j| actions[(support[i], j)]);
                let fit = params.fit(sub_contexts.as_ref(), sub_actions.as_ref(), &reps.weights)?;
                LocalPolicy::Gaussian { mean: fit.mean(query)?, covariance: fit.covariance().to_owned() }
            }
            LocalModel::Gmm { params, .. } => {
                let joint = joint_rows(contexts, actions, support);
                let model = params.fit_model(joint.as_ref(), &reps.weights, stream)?;
                LocalPolicy::Mixture(model.conditional(ds)?)
            }
        })
    }
}

/// The rows `rows` of `(S, A)` side by side.
fn joint_rows(contexts: MatRef<'_, f64>, actions: MatRef<'_, f64>, rows: &[usize]) -> Mat<f64> {
    let ds = contexts.ncols();
    Mat::from_fn(rows.len(), ds + actions.ncols(), |i, j| {
        if j < ds { contexts[(rows[i], j)] } else { actions[(rows[i], j - ds)] }
    })
}

#[cfg(test)]
mod tests {
    use curio_proto::{Purpose, StreamKey};

    use super::*;

    fn data(n: usize) -> (Mat<f64>, Mat<f64>, Vec<f64>) {
        let mut s = StreamKey::new(21, 0, 0, Purpose::TEST, 0).stream();
        let contexts =
            Mat::from_fn(n, 2, |_, j| if j == 0 { s.uniform_in(0.0, 3.0) } else { s.uniform_in(-3.0, 3.0) });
        let actions = Mat::from_fn(n, 3, |_, _| s.standard_normal());
        let returns = (0..n)
            .map(|i| {
                -(actions[(i, 0)] - contexts[(i, 0)]).powi(2)
                    - (actions[(i, 1)] * contexts[(i, 1)]).powi(2)
                    - actions[(i, 2)].powi(2)
            })
            .collect();
        (contexts, actions, returns)
    }

    fn local(bandwidth: f64) -> LocalReps {
        LocalReps {
            bandwidth,
            epsilon: 0.8,
            features: FeatureMap::Quadratic,
            model: LocalModel::LinearGaussian(LinearGaussianParams::new(FeatureMap::Linear)),
            kernel_cutoff: 0.0,
            solver: Solver::default(),
        }
    }

    /// With a very wide kernel every `k_i` is 1 to rounding: LocalREPS is
    /// global REPS, and its action distribution is the global fit at `s₀`.
    #[test]
    fn a_very_wide_kernel_is_global_reps() {
        let (c, a, r) = data(200);
        let query = [1.2, -0.4];
        let mut stream = StreamKey::new(0, 0, 0, Purpose::TEST, 1).stream();
        let loc = local(1e12).solve_at(c.as_ref(), a.as_ref(), &r, &query, &mut stream).unwrap();
        let phi = feature_matrix(&FeatureMap::Quadratic, c.as_ref()).unwrap();
        let global = Solver::default()
            .solve(&RepsProblem::builder(&r, phi.as_ref()).epsilon(0.8).build().unwrap())
            .unwrap();
        assert!((loc.reps.eta - global.eta).abs() <= 1e-9 * global.eta);
        for (x, y) in loc.reps.weights.iter().zip(&global.weights) {
            assert!((x - y).abs() <= 1e-10);
        }
        let fit = LinearGaussianParams::new(FeatureMap::Linear)
            .fit(c.as_ref(), a.as_ref(), &global.weights)
            .unwrap();
        let LocalPolicy::Gaussian { mean, covariance } = &loc.policy else { panic!("expected a Gaussian") };
        let m = fit.mean(&query).unwrap();
        for j in 0..3 {
            assert!((mean[j] - m[j]).abs() < 1e-9);
            for l in 0..3 {
                assert!((covariance[(j, l)] - fit.covariance()[(j, l)]).abs() < 1e-9);
            }
        }
        loc.policy.snapshot().unwrap().validate(2, 3).unwrap();
    }

    #[test]
    fn a_narrow_kernel_weights_only_the_neighbourhood_and_meets_the_local_target() {
        let (c, a, r) = data(300);
        let query = [2.5, 2.0];
        let mut stream = StreamKey::new(0, 0, 0, Purpose::TEST, 2).stream();
        let mut lr = local(0.05);
        lr.kernel_cutoff = 1e-6;
        let loc = lr.solve_at(c.as_ref(), a.as_ref(), &r, &query, &mut stream).unwrap();
        assert!(loc.support.len() < 100, "{} samples in the support", loc.support.len());
        // Exactly the samples with k_i ≥ 1e-6 max_j k_j are in the support.
        let d2: Vec<f64> =
            (0..300).map(|i| (c[(i, 0)] - query[0]).powi(2) + (c[(i, 1)] - query[1]).powi(2)).collect();
        let d2_min = d2.iter().copied().fold(f64::INFINITY, f64::min);
        let expected: Vec<usize> = (0..300).filter(|&i| (-(d2[i] - d2_min) / 0.1).exp() >= 1e-6).collect();
        assert_eq!(loc.support, expected);
        assert!((loc.reps.kl - 0.8).abs() < 1e-6 || !loc.reps.kl_bound_active);
        assert!(loc.reps.feature_error < 1e-8);
    }

    #[test]
    fn gmm_model_gives_a_conditional_mixture() {
        let (c, a, r) = data(150);
        let mut lr = local(1.5);
        lr.model = LocalModel::Gmm { params: GmmParams::new(3).unwrap(), fit: LocalFit::Independent };
        let mut stream = StreamKey::new(0, 0, 0, Purpose::GMM_INIT, 0).stream();
        let loc = lr.solve_at(c.as_ref(), a.as_ref(), &r, &[1.0, 0.0], &mut stream).unwrap();
        let LocalPolicy::Mixture(m) = &loc.policy else { panic!("expected a mixture") };
        assert_eq!(m.mean(&[1.0, 0.0]).unwrap().len(), 3);
        loc.policy.snapshot().unwrap().validate(2, 3).unwrap();
    }

    #[test]
    fn warm_started_queries_give_mixtures_at_the_query_and_one_query_is_a_batch_of_one() {
        let (c, a, r) = data(150);
        let mut lr = local(1.5);
        lr.model = LocalModel::Gmm {
            params: GmmParams::new(4).unwrap(),
            fit: LocalFit::WarmStart { iterations: 2 },
        };
        let stream = |i| StreamKey::new(0, 0, 0, Purpose::GMM_INIT, i).stream();
        let queries = vec![vec![1.0, 0.0], vec![2.5, -2.0], vec![0.2, 2.8]];
        let batch = lr
            .solve_batch(c.as_ref(), a.as_ref(), &r, &queries, &mut stream(99), |_| {
                panic!("no per-query stream")
            })
            .unwrap();
        assert_eq!(batch.len(), 3);
        for (sol, q) in batch.iter().zip(&queries) {
            let LocalPolicy::Mixture(m) = &sol.policy else { panic!("expected a mixture") };
            assert!(m.n_components() >= 1);
            assert!(m.mean(q).unwrap().iter().all(|x| x.is_finite()));
            sol.policy.snapshot().unwrap().validate(2, 3).unwrap();
        }
        let one = lr.solve_at(c.as_ref(), a.as_ref(), &r, &queries[0], &mut stream(99)).unwrap();
        let again = lr
            .solve_batch(c.as_ref(), a.as_ref(), &r, &queries[..1], &mut stream(99), |_| unreachable!())
            .unwrap();
        assert_eq!(one, again[0]);
        lr.model = LocalModel::Gmm {
            params: GmmParams::new(4).unwrap(),
            fit: LocalFit::WarmStart { iterations: 0 },
        };
        let e = lr.solve_at(c.as_ref(), a.as_ref(), &r, &queries[0], &mut stream(0)).unwrap_err();
        assert!(matches!(e, LocalRepsError::Param { name: "local_em_iterations", .. }));
    }

    #[test]
    fn bad_settings_and_queries_are_errors() {
        let (c, a, r) = data(20);
        let mut stream = StreamKey::new(0, 0, 0, Purpose::TEST, 3).stream();
        let e = local(0.0).solve_at(c.as_ref(), a.as_ref(), &r, &[1.0, 0.0], &mut stream).unwrap_err();
        assert!(matches!(e, LocalRepsError::Param { name: "bandwidth", .. }));
        let e = local(1.0).solve_at(c.as_ref(), a.as_ref(), &r, &[1.0], &mut stream).unwrap_err();
        assert!(matches!(e, LocalRepsError::Query { expected: 2, .. }));
        let e = local(1.0).solve_at(c.as_ref(), a.as_ref(), &r, &[f64::NAN, 0.0], &mut stream).unwrap_err();
        assert!(matches!(e, LocalRepsError::Query { .. }));
        // Far from every sample the kernel is rescaled, not empty.
        local(0.01).solve_at(c.as_ref(), a.as_ref(), &r, &[100.0, 100.0], &mut stream).unwrap();
    }
}
