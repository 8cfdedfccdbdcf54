//! The mixture `Σ_k π_k N(x; μ_k, Σ_k)`: its parameters and densities.

use faer::Mat;

use super::super::{PolicyError, check_finite, gaussian_log_density, normalised_weights};
use crate::core::linalg::cholesky;

/// The normalised `weights` and the dimension of a mixture's parts, once
/// their shapes are checked: `n_covs` covariances and as many means as
/// weights, every mean as long as the first, every covariance `c` fitting
/// that dimension (`cov_fits(c, dim)`).
pub(super) fn checked_parts(
    weights: &[f64],
    means: &[Vec<f64>],
    n_covs: usize,
    cov_fits: impl Fn(usize, usize) -> bool,
) -> Result<(Vec<f64>, usize), PolicyError> {
    let k = weights.len();
    let w = normalised_weights(weights, k)?;
    if means.len() != k || n_covs != k {
        return Err(PolicyError::Shape { what: "components", expected: k, got: means.len().min(n_covs) });
    }
    let dim = means.first().map_or(0, Vec::len);
    for (c, m) in means.iter().enumerate() {
        if m.len() != dim || !cov_fits(c, dim) {
            return Err(PolicyError::Shape { what: "component dimension", expected: dim, got: m.len() });
        }
    }
    Ok((w, dim))
}

/// A Gaussian mixture `Σ_k π_k N(x; μ_k, Σ_k)`.
#[derive(Clone, Debug, PartialEq)]
pub struct Gmm {
    pub(super) weights: Vec<f64>,
    pub(super) means: Vec<Vec<f64>>,
    pub(super) covs: Vec<Mat<f64>>,
    pub(super) chols: Vec<Mat<f64>>,
}

impl Gmm {
    /// A mixture from its parts.
    ///
    /// # Errors
    /// Shapes, weights, non-finite values or a covariance that is not
    /// positive definite.
    pub fn new(weights: Vec<f64>, means: Vec<Vec<f64>>, covs: Vec<Mat<f64>>) -> Result<Self, PolicyError> {
        let (w, _) = checked_parts(&weights, &means, covs.len(), |c, dim| {
            covs[c].nrows() == dim && covs[c].ncols() == dim
        })?;
        let mut chols = Vec::with_capacity(weights.len());
        for (m, c) in means.iter().zip(&covs) {
            if m.iter().any(|x| !x.is_finite()) {
                return Err(PolicyError::NonFinite("mean"));
            }
            check_finite("covariance", c.as_ref())?;
            chols.push(cholesky(c.as_ref()).ok_or(PolicyError::NotPositiveDefinite("mixture component"))?);
        }
        Ok(Self { weights: w, means, covs, chols })
    }

    /// Number of components.
    #[must_use]
    pub fn n_components(&self) -> usize {
        self.weights.len()
    }

    /// Dimension of `x`.
    #[must_use]
    pub fn dim(&self) -> usize {
        self.means[0].len()
    }

    /// Mixing weights.
    #[must_use]
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }

    /// Component means.
    #[must_use]
    pub fn means(&self) -> &[Vec<f64>] {
        &self.means
    }

    /// Component covariances.
    #[must_use]
    pub fn covariances(&self) -> &[Mat<f64>] {
        &self.covs
    }

    /// `log p(x)`.
    #[must_use]
    pub fn log_density(&self, x: &[f64]) -> f64 {
        let terms: Vec<f64> = (0..self.n_components())
            .map(|c| {
                libm::log(self.weights[c]) + gaussian_log_density(x, &self.means[c], self.chols[c].as_ref())
            })
            .collect();
        crate::core::linalg::log_sum_exp(&terms)
    }
}
