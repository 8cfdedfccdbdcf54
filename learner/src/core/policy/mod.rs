//! Policies and their weighted maximum-likelihood fits (thesis eq. 3.13).
//!
//! - [`LinearGaussian`]: `a ~ N(K φ(s), Σ)`, fitted by weighted ridge
//!   regression and a weighted covariance around the new mean.
//! - [`Gmm`]: a joint Gaussian mixture over `(s, a)` fitted by weighted EM,
//!   with the conditional policy `p(a|s)` by Gaussian mixture regression
//!   ([`ConditionalGmm`]).
//!
//! Each converts into a `curio_proto` snapshot for the workers with
//! `snapshot()`; that is the only place core and wire types meet.

mod gmm;
mod linear_gaussian;

pub use gmm::{ConditionalGmm, Gmm, GmmFit, GmmParams, MixtureAt, SharedFit};
pub use linear_gaussian::{LinearGaussian, LinearGaussianParams};

/// Why a policy could not be fitted.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum PolicyError {
    /// Inputs disagree in size.
    #[error("{what} has {got} rows/entries, expected {expected}")]
    Shape {
        /// Which input.
        what: &'static str,
        /// Expected.
        expected: usize,
        /// Given.
        got: usize,
    },
    /// No samples, or all weights are zero.
    #[error("no sample has a positive weight; a policy needs at least one weighted sample")]
    NoWeight,
    /// A weight is negative or not finite.
    #[error("weights must be finite and non-negative (sample {0})")]
    BadWeight(usize),
    /// An input value is NaN or infinite.
    #[error("{0} contains a non-finite value")]
    NonFinite(&'static str),
    /// A hyperparameter is out of range.
    #[error("invalid {name}: {reason}")]
    Param {
        /// Parameter name as in the experiment file.
        name: &'static str,
        /// What is allowed.
        reason: &'static str,
    },
    /// A covariance lost positive definiteness.
    #[error("the {0} covariance is not positive definite; increase the covariance regulariser")]
    NotPositiveDefinite(&'static str),
    /// The feature map does not fit the contexts.
    #[error(transparent)]
    Features(#[from] curio_proto::FeatureError),
}

/// Checks weights and returns them normalised to sum 1.
pub(crate) fn normalised_weights(weights: &[f64], n: usize) -> Result<Vec<f64>, PolicyError> {
    if weights.len() != n {
        return Err(PolicyError::Shape { what: "weights", expected: n, got: weights.len() });
    }
    if let Some(i) = weights.iter().position(|w| !(w.is_finite() && *w >= 0.0)) {
        return Err(PolicyError::BadWeight(i));
    }
    let total: f64 = weights.iter().sum();
    if !(total > 0.0) {
        return Err(PolicyError::NoWeight);
    }
    Ok(weights.iter().map(|w| w / total).collect())
}

pub(crate) fn check_finite(what: &'static str, m: faer::MatRef<'_, f64>) -> Result<(), PolicyError> {
    if m.col_iter().any(|c| c.iter().any(|x| !x.is_finite())) {
        return Err(PolicyError::NonFinite(what));
    }
    Ok(())
}

/// `log N(x; μ, L Lᵀ)` from the lower Cholesky factor `L`.
pub(crate) fn gaussian_log_density(x: &[f64], mean: &[f64], chol: faer::MatRef<'_, f64>) -> f64 {
    let d = mean.len();
    let mut z: Vec<f64> = x.iter().zip(mean).map(|(x, m)| x - m).collect();
    for i in 0..d {
        let mut s = z[i];
        for k in 0..i {
            s -= chol[(i, k)] * z[k];
        }
        z[i] = s / chol[(i, i)];
    }
    let quad: f64 = z.iter().map(|v| v * v).sum();
    -0.5 * quad - 0.5 * crate::core::linalg::cholesky_log_det(chol) - 0.5 * d as f64 * LOG_TAU
}

/// `log 2π`.
pub(crate) const LOG_TAU: f64 = 1.837_877_066_409_345_3;
