//! The mixture `Σ_k π_k N(x; μ_k, Σ_k)`: its parameters and densities.

use faer::Mat;

use super::super::{PolicyError, check_finite, gaussian_log_density, normalised_weights};
use crate::core::linalg::cholesky;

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
        let k = weights.len();
        let w = normalised_weights(&weights, k)?;
        if means.len() != k || covs.len() != k {
            return Err(PolicyError::Shape {
                what: "components",
                expected: k,
                got: means.len().min(covs.len()),
            });
        }
        let dim = means.first().map_or(0, Vec::len);
        let mut chols = Vec::with_capacity(k);
        for (m, c) in means.iter().zip(&covs) {
            if m.len() != dim || c.nrows() != dim || c.ncols() != dim {
                return Err(PolicyError::Shape { what: "component dimension", expected: dim, got: m.len() });
            }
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
