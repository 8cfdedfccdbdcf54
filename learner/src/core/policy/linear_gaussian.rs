//! Linear-Gaussian policy `a ~ N(K φ(s), Σ)` (thesis §3.2).

use curio_proto::{FeatureMap, LinearGaussianSnapshot};
use faer::{Mat, MatRef};

use super::{PolicyError, check_finite, gaussian_log_density, normalised_weights};
use crate::core::features::feature_matrix;
use crate::core::linalg::{cholesky, cholesky_jittered, cholesky_solve, to_row_major};

/// Hyperparameters of the weighted maximum-likelihood fit.
#[derive(Clone, Debug, PartialEq)]
pub struct LinearGaussianParams {
    features: FeatureMap,
    ridge: f64,
    covariance_regulariser: f64,
}

impl LinearGaussianParams {
    /// A fit with feature map `features` for the mean, ridge `1e-6` and
    /// covariance regulariser `1e-8`.
    #[must_use]
    pub fn new(features: FeatureMap) -> Self {
        Self { features, ridge: 1e-6, covariance_regulariser: 1e-8 }
    }

    /// The feature map of the mean.
    #[must_use]
    pub fn features(&self) -> &FeatureMap {
        &self.features
    }

    /// Ridge penalty `λ` on the gain (not on the bias column).
    ///
    /// # Errors
    /// If `λ` is negative or not finite.
    pub fn ridge(mut self, lambda: f64) -> Result<Self, PolicyError> {
        if !(lambda.is_finite() && lambda >= 0.0) {
            return Err(PolicyError::Param { name: "ridge", reason: "must be finite and >= 0" });
        }
        self.ridge = lambda;
        Ok(self)
    }

    /// Variance `σ²` added to every diagonal entry of the fitted covariance.
    ///
    /// # Errors
    /// If `σ²` is negative or not finite.
    pub fn covariance_regulariser(mut self, sigma2: f64) -> Result<Self, PolicyError> {
        if !(sigma2.is_finite() && sigma2 >= 0.0) {
            return Err(PolicyError::Param {
                name: "covariance_regulariser",
                reason: "must be finite and >= 0",
            });
        }
        self.covariance_regulariser = sigma2;
        Ok(self)
    }

    /// Weighted maximum likelihood (eq. 3.13) on contexts `S` (`N × d_s`),
    /// actions `A` (`N × d_a`) and weights `w` (any positive scale):
    ///
    /// ```text
    /// K = argmin Σ_i w_i ‖a_i − K φ(s_i)‖² + λ ‖K_{:,1:}‖²
    ///   ⇔ (Φᵀ W Φ + λ D) Kᵀ = Φᵀ W A,   D = diag(0, 1, …, 1)
    /// Σ = Σ_i w_i (a_i − K φ_i)(a_i − K φ_i)ᵀ / Σ_i w_i + σ² I
    /// ```
    ///
    /// The covariance is taken around the new mean (as in the thesis). The
    /// bias column is not penalised so that the fit is shift-equivariant.
    ///
    /// # Errors
    /// Shapes, weights, non-finite inputs, or a covariance that is not
    /// positive definite (increase the regulariser).
    pub fn fit(
        &self,
        contexts: MatRef<'_, f64>,
        actions: MatRef<'_, f64>,
        weights: &[f64],
    ) -> Result<LinearGaussian, PolicyError> {
        let n = contexts.nrows();
        if actions.nrows() != n {
            return Err(PolicyError::Shape { what: "actions", expected: n, got: actions.nrows() });
        }
        check_finite("contexts", contexts)?;
        check_finite("actions", actions)?;
        let w = normalised_weights(weights, n)?;
        let phi = feature_matrix(&self.features, contexts)?;
        let (m, da) = (phi.ncols(), actions.ncols());
        // Normal equations with √w-scaled rows.
        let sw: Vec<f64> = w.iter().map(|w| w.sqrt()).collect();
        let phi_w = Mat::from_fn(n, m, |i, j| sw[i] * phi[(i, j)]);
        let mut gram = crate::core::linalg::gram(phi_w.as_ref());
        for j in 1..m {
            gram[(j, j)] += self.ridge;
        }
        let Some((l, _)) = cholesky_jittered(gram.as_ref(), 1e-12) else {
            return Err(PolicyError::NotPositiveDefinite("feature"));
        };
        let mut gain = Mat::zeros(da, m);
        for a in 0..da {
            let mut rhs: Vec<f64> =
                (0..m).map(|j| (0..n).map(|i| phi_w[(i, j)] * sw[i] * actions[(i, a)]).sum()).collect();
            cholesky_solve(l.as_ref(), &mut rhs);
            for j in 0..m {
                gain[(a, j)] = rhs[j];
            }
        }
        let mut cov = Mat::zeros(da, da);
        for i in 0..n {
            if w[i] == 0.0 {
                continue;
            }
            let r: Vec<f64> = (0..da)
                .map(|a| actions[(i, a)] - (0..m).map(|j| gain[(a, j)] * phi[(i, j)]).sum::<f64>())
                .collect();
            for a in 0..da {
                for b in 0..=a {
                    cov[(a, b)] += w[i] * r[a] * r[b];
                }
            }
        }
        for a in 0..da {
            cov[(a, a)] += self.covariance_regulariser;
            for b in 0..a {
                cov[(b, a)] = cov[(a, b)];
            }
        }
        LinearGaussian::new(self.features.clone(), contexts.ncols(), gain, cov)
    }
}

/// A linear-Gaussian policy `a ~ N(K φ(s), Σ)`.
#[derive(Clone, Debug, PartialEq)]
pub struct LinearGaussian {
    features: FeatureMap,
    context_dim: usize,
    gain: Mat<f64>,
    cov: Mat<f64>,
    chol: Mat<f64>,
}

impl LinearGaussian {
    /// A policy from its parts: gain `K` (`d_a × n_features`) and covariance
    /// `Σ` (`d_a × d_a`, positive definite).
    ///
    /// # Errors
    /// Shapes, non-finite values, or `Σ` not positive definite.
    pub fn new(
        features: FeatureMap,
        context_dim: usize,
        gain: Mat<f64>,
        cov: Mat<f64>,
    ) -> Result<Self, PolicyError> {
        features.validate(context_dim)?;
        let m = features.n_features(context_dim);
        if gain.ncols() != m {
            return Err(PolicyError::Shape { what: "gain columns", expected: m, got: gain.ncols() });
        }
        if cov.nrows() != gain.nrows() || cov.ncols() != gain.nrows() {
            return Err(PolicyError::Shape { what: "covariance", expected: gain.nrows(), got: cov.nrows() });
        }
        check_finite("gain", gain.as_ref())?;
        check_finite("covariance", cov.as_ref())?;
        let chol = cholesky(cov.as_ref()).ok_or(PolicyError::NotPositiveDefinite("action"))?;
        Ok(Self { features, context_dim, gain, cov, chol })
    }

    /// A context-independent start policy `N(mean, diag(std²))`.
    ///
    /// # Errors
    /// If a standard deviation is not finite and positive.
    pub fn isotropic(
        features: FeatureMap,
        context_dim: usize,
        mean: &[f64],
        std: &[f64],
    ) -> Result<Self, PolicyError> {
        let m = features.n_features(context_dim);
        let da = mean.len();
        if std.len() != da {
            return Err(PolicyError::Shape { what: "std", expected: da, got: std.len() });
        }
        let gain = Mat::from_fn(da, m, |a, j| if j == 0 { mean[a] } else { 0.0 });
        let cov = Mat::from_fn(da, da, |a, b| if a == b { std[a] * std[a] } else { 0.0 });
        Self::new(features, context_dim, gain, cov)
    }

    /// Context dimension.
    #[must_use]
    pub fn context_dim(&self) -> usize {
        self.context_dim
    }

    /// Action dimension.
    #[must_use]
    pub fn action_dim(&self) -> usize {
        self.gain.nrows()
    }

    /// The gain `K`.
    #[must_use]
    pub fn gain(&self) -> MatRef<'_, f64> {
        self.gain.as_ref()
    }

    /// The covariance `Σ`.
    #[must_use]
    pub fn covariance(&self) -> MatRef<'_, f64> {
        self.cov.as_ref()
    }

    /// The mean `K φ(s)`.
    ///
    /// # Errors
    /// If `s` has the wrong dimension.
    pub fn mean(&self, s: &[f64]) -> Result<Vec<f64>, PolicyError> {
        let phi = self.features.eval(s)?;
        Ok((0..self.action_dim()).map(|a| (0..phi.len()).map(|j| self.gain[(a, j)] * phi[j]).sum()).collect())
    }

    /// `log π(a|s)`.
    ///
    /// # Errors
    /// If `s` has the wrong dimension.
    pub fn log_density(&self, s: &[f64], a: &[f64]) -> Result<f64, PolicyError> {
        Ok(gaussian_log_density(a, &self.mean(s)?, self.chol.as_ref()))
    }

    /// The snapshot workers sample from.
    #[must_use]
    pub fn snapshot(&self) -> LinearGaussianSnapshot {
        LinearGaussianSnapshot {
            context_dim: self.context_dim,
            action_dim: self.action_dim(),
            features: self.features.clone(),
            gain: to_row_major(self.gain.as_ref()),
            chol: to_row_major(self.chol.as_ref()),
        }
    }
}

#[cfg(test)]
mod tests {
    use curio_proto::{Purpose, StreamKey};

    use super::*;

    /// Synthetic data from a known policy, with weights that favour half of
    /// the samples: weighted ML must still recover the parameters, since the
    /// weights do not depend on the action noise.
    #[test]
    fn weighted_ml_recovers_known_parameters() {
        let n = 20_000;
        let mut s = StreamKey::new(3, 0, 0, Purpose::TEST, 0).stream();
        let true_gain = faer::mat![[0.5, 2.0, -1.0], [-0.3, 0.0, 0.7]];
        let true_cov = faer::mat![[0.09, 0.03], [0.03, 0.04]];
        let l = cholesky(true_cov.as_ref()).unwrap();
        let mut contexts = Mat::zeros(n, 2);
        let mut actions = Mat::zeros(n, 2);
        let mut weights = vec![0.0; n];
        for i in 0..n {
            let c = [s.uniform_in(-1.0, 1.0), s.uniform_in(-2.0, 2.0)];
            let z = [s.standard_normal(), s.standard_normal()];
            for a in 0..2 {
                let mean = true_gain[(a, 0)] + true_gain[(a, 1)] * c[0] + true_gain[(a, 2)] * c[1];
                actions[(i, a)] = mean + l[(a, 0)] * z[0] + l[(a, 1)] * z[1];
            }
            contexts[(i, 0)] = c[0];
            contexts[(i, 1)] = c[1];
            weights[i] = if c[0] > 0.0 { 3.0 } else { 1.0 };
        }
        let fit = LinearGaussianParams::new(FeatureMap::Linear)
            .fit(contexts.as_ref(), actions.as_ref(), &weights)
            .unwrap();
        // Standard errors at n = 20000 are about σ/√n·(context spread) ≈ 0.003;
        // 0.02 is over 5 of them.
        for a in 0..2 {
            for j in 0..3 {
                assert!(
                    (fit.gain()[(a, j)] - true_gain[(a, j)]).abs() < 0.02,
                    "K[{a},{j}] = {}",
                    fit.gain()[(a, j)]
                );
            }
            for b in 0..2 {
                assert!((fit.covariance()[(a, b)] - true_cov[(a, b)]).abs() < 0.005);
            }
        }
    }

    #[test]
    fn exact_data_is_fitted_exactly_and_zero_weights_are_ignored() {
        // a = 1 + 2 s on three points, plus an outlier with weight 0.
        let contexts = faer::mat![[0.0], [1.0], [2.0], [5.0]];
        let actions = faer::mat![[1.0], [3.0], [5.0], [100.0]];
        let fit = LinearGaussianParams::new(FeatureMap::Linear)
            .ridge(0.0)
            .unwrap()
            .fit(contexts.as_ref(), actions.as_ref(), &[1.0, 1.0, 1.0, 0.0])
            .unwrap();
        assert!((fit.mean(&[4.0]).unwrap()[0] - 9.0).abs() < 1e-9);
        assert!((fit.covariance()[(0, 0)] - 1e-8).abs() < 1e-12);
        let snap = fit.snapshot();
        assert_eq!(snap.gain.len(), 2);
        curio_proto::PolicySnapshot::LinearGaussian(snap).validate(1, 1).unwrap();
    }

    #[test]
    fn bad_inputs_are_errors() {
        let c = faer::mat![[0.0], [1.0]];
        let a = faer::mat![[0.0], [f64::NAN]];
        let p = LinearGaussianParams::new(FeatureMap::Linear);
        assert_eq!(p.fit(c.as_ref(), a.as_ref(), &[1.0, 1.0]), Err(PolicyError::NonFinite("actions")));
        let a = faer::mat![[0.0], [1.0]];
        assert_eq!(p.fit(c.as_ref(), a.as_ref(), &[0.0, 0.0]), Err(PolicyError::NoWeight));
        assert_eq!(p.fit(c.as_ref(), a.as_ref(), &[1.0, -1.0]), Err(PolicyError::BadWeight(1)));
        assert!(matches!(p.fit(c.as_ref(), a.as_ref(), &[1.0]), Err(PolicyError::Shape { .. })));
        assert!(LinearGaussianParams::new(FeatureMap::Linear).ridge(-1.0).is_err());
        // A single sample with no regulariser has a singular covariance.
        let p0 = LinearGaussianParams::new(FeatureMap::Linear).covariance_regulariser(0.0).unwrap();
        assert_eq!(
            p0.fit(c.as_ref(), a.as_ref(), &[1.0, 0.0]),
            Err(PolicyError::NotPositiveDefinite("action"))
        );
    }
}
