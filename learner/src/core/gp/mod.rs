//! Gaussian-process regression for the old value function `V̂_old` of
//! ActiveREPS (thesis §4.1, after eq. 4.7), with hyperparameters chosen by
//! leave-one-out cross-validation (Rasmussen & Williams 2006, §5.4.2).
//!
//! Model: `y = m + f(x) + ε` with the squared-exponential kernel
//!
//! ```text
//! k(x, x') = σ_f² exp(−½ Σ_j (x_j − x'_j)² / ℓ_j²),   ε ~ N(0, σ_n²),
//! ```
//!
//! and a constant mean `m` equal to the sample mean of the targets, fixed
//! before anything else (also during cross-validation, where it is treated
//! as known). With `K_y = K + σ_n² I = L Lᵀ` and `α = K_y⁻¹ (y − m)`:
//!
//! ```text
//! mean(x*)     = m + k*ᵀ α
//! variance(x*) = σ_f² − ‖L⁻¹ k*‖²          (of f, without the noise σ_n²)
//! ```
//!
//! The variance is clamped at 0, as rounding can make it slightly negative
//! next to a training input with little noise.
//!
//! Leave-one-out in closed form (R&W eqs. 5.10–5.12): the predictive of
//! `y_i` from all other points has mean `μ_i = y_i − α_i / [K_y⁻¹]_ii` and
//! variance `σ_i² = 1 / [K_y⁻¹]_ii`, and the LOO log predictive probability
//! is `Σ_i −½ log σ_i² − (y_i − μ_i)² / (2 σ_i²) − ½ log 2π`. The diagonal of
//! `K_y⁻¹` is the column sums of squares of `L⁻¹`.
//!
//! The hyperparameter search ([`GpParams::fit`]) is in `gp/search.rs`.

mod search;

pub use search::{GpFit, GpParams, LengthScales};

use faer::{Mat, MatRef};

use crate::core::policy::LOG_TAU;

/// Why a Gaussian process could not be fitted or evaluated.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum GpError {
    /// No training points.
    #[error("a Gaussian process needs at least one training point")]
    Empty,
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
    /// An input or target is NaN or infinite.
    #[error("{0} contains a non-finite value; drop the sample before fitting")]
    NonFinite(&'static str),
    /// A hyperparameter is out of range.
    #[error("invalid GP {name}: {reason}")]
    Param {
        /// Which hyperparameter.
        name: &'static str,
        /// What is allowed.
        reason: &'static str,
    },
    /// The kernel matrix is not positive definite (duplicate inputs without
    /// noise).
    #[error("the GP kernel matrix is not positive definite; increase the noise variance")]
    NotPositiveDefinite,
}

/// Hyperparameters of the squared-exponential GP.
#[derive(Clone, Debug, PartialEq)]
pub struct GpHyperparameters {
    /// Length scale `ℓ_j` per input dimension (all > 0).
    pub length_scales: Vec<f64>,
    /// Signal variance `σ_f²` (> 0).
    pub signal_variance: f64,
    /// Noise variance `σ_n²` (≥ 0).
    pub noise_variance: f64,
}

impl GpHyperparameters {
    fn check(&self, dim: usize) -> Result<(), GpError> {
        if self.length_scales.len() != dim {
            return Err(GpError::Shape {
                what: "length scales",
                expected: dim,
                got: self.length_scales.len(),
            });
        }
        if self.length_scales.iter().any(|l| !(l.is_finite() && *l > 0.0)) {
            return Err(GpError::Param { name: "length scale", reason: "must be finite and > 0" });
        }
        if !(self.signal_variance.is_finite() && self.signal_variance > 0.0) {
            return Err(GpError::Param { name: "signal variance", reason: "must be finite and > 0" });
        }
        if !(self.noise_variance.is_finite() && self.noise_variance >= 0.0) {
            return Err(GpError::Param { name: "noise variance", reason: "must be finite and >= 0" });
        }
        Ok(())
    }
}

/// A prediction of the latent function at one input.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GpPrediction {
    /// Posterior mean.
    pub mean: f64,
    /// Posterior variance of `f` (≥ 0; add the noise variance for `y`).
    pub variance: f64,
}

/// Leave-one-out predictives of the training targets.
#[derive(Clone, Debug, PartialEq)]
pub struct LooPredictions {
    /// `μ_i`: mean of `y_i` given all other points.
    pub means: Vec<f64>,
    /// `σ_i²`: variance of `y_i` given all other points (includes noise).
    pub variances: Vec<f64>,
    /// `Σ_i log N(y_i; μ_i, σ_i²)`.
    pub log_predictive: f64,
}

/// A fitted Gaussian process. See the module docs.
#[derive(Clone, Debug, PartialEq)]
pub struct Gp {
    inputs: Mat<f64>,
    targets: Vec<f64>,
    mean: f64,
    alpha: Vec<f64>,
    /// Lower Cholesky factor of `K + σ_n² I`, row-major.
    chol: Vec<f64>,
    hyper: GpHyperparameters,
}

fn check_data(inputs: MatRef<'_, f64>, targets: &[f64]) -> Result<(), GpError> {
    if inputs.nrows() == 0 {
        return Err(GpError::Empty);
    }
    if targets.len() != inputs.nrows() {
        return Err(GpError::Shape { what: "targets", expected: inputs.nrows(), got: targets.len() });
    }
    if inputs.ncols() == 0 {
        return Err(GpError::Shape { what: "input dimension", expected: 1, got: 0 });
    }
    if inputs.col_iter().any(|c| c.iter().any(|x| !x.is_finite())) {
        return Err(GpError::NonFinite("GP inputs"));
    }
    if targets.iter().any(|y| !y.is_finite()) {
        return Err(GpError::NonFinite("GP targets"));
    }
    Ok(())
}

/// The sample mean; exactly the common value when all entries are equal, so
/// that constant targets leave exactly zero residuals.
fn sample_mean(y: &[f64]) -> f64 {
    if y.iter().all(|v| *v == y[0]) {
        return y[0];
    }
    y.iter().sum::<f64>() / y.len() as f64
}

/// Squared differences `(x_ij − x_kj)²` for every pair `k < i` (row-major
/// lower triangle, pair index `i(i−1)/2 + k`) and dimension `j`.
fn pair_differences(inputs: MatRef<'_, f64>) -> Vec<Vec<f64>> {
    let n = inputs.nrows();
    (0..inputs.ncols())
        .map(|j| {
            let mut out = Vec::with_capacity(n * n.saturating_sub(1) / 2);
            for i in 0..n {
                for k in 0..i {
                    out.push((inputs[(i, j)] - inputs[(k, j)]).powi(2));
                }
            }
            out
        })
        .collect()
}

/// The lower Cholesky factor of `σ_f² (C + r I)`, row-major `n × n`, with
/// `C` the unit-variance kernel matrix of the pairs in `diffs` scaled by
/// `inv_l2_j = 1/ℓ_j²`; `None` if the matrix is not positive definite.
///
/// A plain row-oriented Cholesky: the matrices here are small (tens of
/// points), where it is several times faster than a general routine.
fn kernel_cholesky(n: usize, diffs: &[Vec<f64>], inv_l2: &[f64], sf2: f64, ratio: f64) -> Option<Vec<f64>> {
    let mut a = vec![0.0; n * n];
    let mut p = 0;
    for i in 0..n {
        for k in 0..i {
            let q: f64 = inv_l2.iter().zip(diffs).map(|(w, d)| w * d[p]).sum();
            a[i * n + k] = sf2 * libm::exp(-0.5 * q);
            p += 1;
        }
        a[i * n + i] = sf2 * (1.0 + ratio);
    }
    for j in 0..n {
        let s = a[j * n + j] - a[j * n..j * n + j].iter().map(|x| x * x).sum::<f64>();
        if !(s > 0.0 && s.is_finite()) {
            return None;
        }
        a[j * n + j] = s.sqrt();
        for i in j + 1..n {
            let (upper, lower) = a.split_at_mut(i * n);
            let row_j = &upper[j * n..j * n + j + 1];
            let row_i = &mut lower[..n];
            let dot: f64 = row_i[..j].iter().zip(&row_j[..j]).map(|(x, y)| x * y).sum();
            row_i[j] = (row_i[j] - dot) / row_j[j];
        }
    }
    Some(a)
}

/// Solves `L Lᵀ x = b` in place for a row-major lower factor.
fn factor_solve(l: &[f64], n: usize, b: &mut [f64]) {
    for i in 0..n {
        let dot: f64 = l[i * n..i * n + i].iter().zip(&b[..i]).map(|(x, y)| x * y).sum();
        b[i] = (b[i] - dot) / l[i * n + i];
    }
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in i + 1..n {
            s -= l[k * n + i] * b[k];
        }
        b[i] = s / l[i * n + i];
    }
}

/// `diag((L Lᵀ)⁻¹)`: `[K⁻¹]_jj = ‖L⁻¹ e_j‖²`, column by column of `L⁻¹`.
fn inverse_diagonal(l: &[f64], n: usize) -> Vec<f64> {
    let mut x = vec![0.0; n];
    (0..n)
        .map(|j| {
            x[j] = 1.0 / l[j * n + j];
            let mut sum = x[j] * x[j];
            for i in j + 1..n {
                let dot: f64 = l[i * n + j..i * n + i].iter().zip(&x[j..i]).map(|(a, b)| a * b).sum();
                x[i] = -dot / l[i * n + i];
                sum += x[i] * x[i];
            }
            sum
        })
        .collect()
}

impl Gp {
    /// Fits the GP with the given hyperparameters on inputs `X` (`n × d`) and
    /// targets `y`.
    ///
    /// # Errors
    /// Empty or non-finite data, shapes, hyperparameters out of range, or a
    /// kernel matrix that is not positive definite.
    pub fn fit(inputs: MatRef<'_, f64>, targets: &[f64], hyper: &GpHyperparameters) -> Result<Self, GpError> {
        check_data(inputs, targets)?;
        Self::fit_with_mean(inputs, targets, hyper, sample_mean(targets))
    }

    /// [`fit`](Self::fit) with a given prior mean (checked data).
    fn fit_with_mean(
        inputs: MatRef<'_, f64>,
        targets: &[f64],
        hyper: &GpHyperparameters,
        mean: f64,
    ) -> Result<Self, GpError> {
        hyper.check(inputs.ncols())?;
        let inv_l2: Vec<f64> = hyper.length_scales.iter().map(|l| 1.0 / (l * l)).collect();
        let sf2 = hyper.signal_variance;
        let n = inputs.nrows();
        let chol = kernel_cholesky(n, &pair_differences(inputs), &inv_l2, sf2, hyper.noise_variance / sf2)
            .ok_or(GpError::NotPositiveDefinite)?;
        let mut alpha: Vec<f64> = targets.iter().map(|y| y - mean).collect();
        factor_solve(&chol, n, &mut alpha);
        Ok(Self {
            inputs: inputs.to_owned(),
            targets: targets.to_vec(),
            mean,
            alpha,
            chol,
            hyper: hyper.clone(),
        })
    }

    /// The hyperparameters.
    #[must_use]
    pub fn hyperparameters(&self) -> &GpHyperparameters {
        &self.hyper
    }

    /// The constant prior mean `m` (the sample mean of the targets).
    #[must_use]
    pub fn prior_mean(&self) -> f64 {
        self.mean
    }

    /// Input dimension.
    #[must_use]
    pub fn dim(&self) -> usize {
        self.inputs.ncols()
    }

    fn check_query(&self, x: &[f64]) -> Result<(), GpError> {
        if x.len() != self.dim() {
            return Err(GpError::Shape { what: "query", expected: self.dim(), got: x.len() });
        }
        if x.iter().any(|v| !v.is_finite()) {
            return Err(GpError::NonFinite("GP query"));
        }
        Ok(())
    }

    fn k_star(&self, x: &[f64]) -> Vec<f64> {
        let sf2 = self.hyper.signal_variance;
        (0..self.inputs.nrows())
            .map(|i| {
                let q: f64 = self
                    .hyper
                    .length_scales
                    .iter()
                    .enumerate()
                    .map(|(j, l)| ((x[j] - self.inputs[(i, j)]) / l).powi(2))
                    .sum();
                sf2 * libm::exp(-0.5 * q)
            })
            .collect()
    }

    /// Posterior mean of `f` at `x` plus the prior mean: `m + k*ᵀ α`.
    ///
    /// # Errors
    /// A query of the wrong length or with non-finite entries.
    pub fn predict_mean(&self, x: &[f64]) -> Result<f64, GpError> {
        self.check_query(x)?;
        let ks = self.k_star(x);
        Ok(self.mean + ks.iter().zip(&self.alpha).map(|(k, a)| k * a).sum::<f64>())
    }

    /// Posterior mean and variance (of `f`, clamped at 0) at `x`.
    ///
    /// # Errors
    /// A query of the wrong length or with non-finite entries.
    pub fn predict(&self, x: &[f64]) -> Result<GpPrediction, GpError> {
        self.check_query(x)?;
        let mut v = self.k_star(x);
        let mean = self.mean + v.iter().zip(&self.alpha).map(|(k, a)| k * a).sum::<f64>();
        // v ← L⁻¹ k*.
        let n = v.len();
        for i in 0..n {
            let dot: f64 = self.chol[i * n..i * n + i].iter().zip(&v[..i]).map(|(x, y)| x * y).sum();
            v[i] = (v[i] - dot) / self.chol[i * n + i];
        }
        let explained: f64 = v.iter().map(|x| x * x).sum();
        Ok(GpPrediction { mean, variance: (self.hyper.signal_variance - explained).max(0.0) })
    }

    /// Posterior means at the rows of `X` (`m × d`).
    ///
    /// # Errors
    /// Rows of the wrong length or with non-finite entries.
    pub fn predict_means(&self, queries: MatRef<'_, f64>) -> Result<Vec<f64>, GpError> {
        let mut x = vec![0.0; queries.ncols()];
        (0..queries.nrows())
            .map(|i| {
                for (j, v) in x.iter_mut().enumerate() {
                    *v = queries[(i, j)];
                }
                self.predict_mean(&x)
            })
            .collect()
    }

    /// Leave-one-out predictives in closed form (module docs).
    #[must_use]
    pub fn loo(&self) -> LooPredictions {
        let d = inverse_diagonal(&self.chol, self.targets.len());
        let means: Vec<f64> = (0..d.len()).map(|i| self.targets[i] - self.alpha[i] / d[i]).collect();
        let variances: Vec<f64> = d.iter().map(|d| 1.0 / d).collect();
        let log_predictive = (0..d.len())
            .map(|i| {
                let e = self.targets[i] - means[i];
                -0.5 * libm::log(variances[i]) - e * e / (2.0 * variances[i]) - 0.5 * LOG_TAU
            })
            .sum();
        LooPredictions { means, variances, log_predictive }
    }
}

#[cfg(test)]
mod tests {
    use curio_proto::{Purpose, Stream, StreamKey};
    use proptest::prelude::*;

    use super::*;

    pub(super) fn stream(index: u64) -> Stream {
        StreamKey::new(7, 0, 0, Purpose::TEST, index).stream()
    }

    pub(super) fn data_2d(n: usize, index: u64) -> (Mat<f64>, Vec<f64>) {
        let mut s = stream(index);
        let x =
            Mat::from_fn(n, 2, |_, j| if j == 0 { s.uniform_in(0.0, 3.0) } else { s.uniform_in(-3.0, 3.0) });
        let y = (0..n)
            .map(|i| libm::sin(x[(i, 0)]) * libm::cos(0.5 * x[(i, 1)]) + 0.05 * s.standard_normal())
            .collect();
        (x, y)
    }

    fn hyper() -> GpHyperparameters {
        GpHyperparameters { length_scales: vec![0.8, 1.7], signal_variance: 1.3, noise_variance: 0.02 }
    }

    /// The closed-form LOO predictive equals refitting without point `i`
    /// (with the same hyperparameters and the same prior mean) and
    /// predicting `y_i` (variance of `f` plus the noise).
    #[test]
    fn closed_form_loo_equals_a_naive_refit_loop() {
        let (x, y) = data_2d(25, 1);
        let h = hyper();
        let gp = Gp::fit(x.as_ref(), &y, &h).unwrap();
        let loo = gp.loo();
        let m = gp.prior_mean();
        let mut naive_lp = 0.0;
        for i in 0..25 {
            let rows: Vec<usize> = (0..25).filter(|&k| k != i).collect();
            let xi = Mat::from_fn(24, 2, |r, j| x[(rows[r], j)]);
            let yi: Vec<f64> = rows.iter().map(|&k| y[k]).collect();
            // The refit keeps the full-data prior mean, as the closed form does.
            let sub = Gp::fit_with_mean(xi.as_ref(), &yi, &h, m).unwrap();
            let p = sub.predict(&[x[(i, 0)], x[(i, 1)]]).unwrap();
            let var = p.variance + h.noise_variance;
            assert!((p.mean - loo.means[i]).abs() < 1e-9, "{i}: {} vs {}", p.mean, loo.means[i]);
            assert!((var - loo.variances[i]).abs() < 1e-9, "{i}: {var} vs {}", loo.variances[i]);
            naive_lp += -0.5 * var.ln() - (y[i] - p.mean).powi(2) / (2.0 * var) - 0.5 * LOG_TAU;
        }
        assert!((naive_lp - loo.log_predictive).abs() < 1e-9);
    }

    /// Two points by hand: with `a = σ_f² + σ_n²`, `b = k(x₁, x₂)` and
    /// `y − m = (δ, −δ)`, `α = δ/(a − b) (1, −1)`, so the mean at `x*` is
    /// `m + δ (k₁ − k₂)/(a − b)` and the variance
    /// `σ_f² − (a (k₁² + k₂²) − 2 b k₁ k₂)/(a² − b²)`.
    #[test]
    fn two_point_predictions_match_the_hand_formula() {
        let x = faer::mat![[0.0], [1.0]];
        let y = [1.0, 3.0];
        let h = GpHyperparameters { length_scales: vec![0.7], signal_variance: 2.0, noise_variance: 0.1 };
        let gp = Gp::fit(x.as_ref(), &y, &h).unwrap();
        let k = |u: f64, v: f64| 2.0 * (-0.5 * ((u - v) / 0.7).powi(2)).exp();
        let (a, b, m, delta) = (2.1, k(0.0, 1.0), 2.0, -1.0);
        for xs in [-0.5, 0.0, 0.3, 1.0, 2.5] {
            let (k1, k2) = (k(xs, 0.0), k(xs, 1.0));
            let mean = m + delta * (k1 - k2) / (a - b);
            let var = 2.0 - (a * (k1 * k1 + k2 * k2) - 2.0 * b * k1 * k2) / (a * a - b * b);
            let p = gp.predict(&[xs]).unwrap();
            assert!((p.mean - mean).abs() < 1e-13, "{xs}: {} vs {mean}", p.mean);
            assert!((p.variance - var).abs() < 1e-13, "{xs}: {} vs {var}", p.variance);
            assert_eq!(gp.predict_mean(&[xs]).unwrap(), p.mean);
        }
    }

    #[test]
    fn bad_input_is_an_error() {
        let x = faer::mat![[0.0], [1.0]];
        assert_eq!(GpParams::new().fit(Mat::<f64>::zeros(0, 1).as_ref(), &[]).unwrap_err(), GpError::Empty);
        assert!(matches!(GpParams::new().fit(x.as_ref(), &[1.0]), Err(GpError::Shape { .. })));
        assert!(matches!(GpParams::new().fit(x.as_ref(), &[1.0, f64::NAN]), Err(GpError::NonFinite(_))));
        let bad = faer::mat![[0.0], [f64::INFINITY]];
        assert!(matches!(GpParams::new().fit(bad.as_ref(), &[1.0, 2.0]), Err(GpError::NonFinite(_))));
        let mut h = GpHyperparameters { length_scales: vec![1.0], signal_variance: 1.0, noise_variance: 0.0 };
        let gp = Gp::fit(x.as_ref(), &[1.0, 2.0], &h).unwrap();
        assert!(matches!(gp.predict(&[0.0, 1.0]), Err(GpError::Shape { .. })));
        assert!(matches!(gp.predict(&[f64::NAN]), Err(GpError::NonFinite(_))));
        // Duplicate inputs without noise.
        let dup = faer::mat![[0.5], [0.5]];
        assert_eq!(Gp::fit(dup.as_ref(), &[1.0, 2.0], &h).unwrap_err(), GpError::NotPositiveDefinite);
        h.length_scales = vec![0.0];
        assert!(matches!(Gp::fit(x.as_ref(), &[1.0, 2.0], &h), Err(GpError::Param { .. })));
    }

    proptest! {
        #[test]
        fn variance_is_never_negative(
            seed in 0u64..1_000,
            n in 1usize..15,
            log_l in -3.0f64..2.0,
            log_sf2 in -4.0f64..4.0,
            log_noise in -14.0f64..0.0,
        ) {
            let mut s = stream(100 + seed);
            let x = Mat::from_fn(n, 2, |_, _| s.uniform_in(-1.0, 1.0));
            let y: Vec<f64> = (0..n).map(|_| s.standard_normal()).collect();
            let h = GpHyperparameters {
                length_scales: vec![log_l.exp(), (log_l + 0.5).exp()],
                signal_variance: log_sf2.exp(),
                noise_variance: log_noise.exp() * log_sf2.exp(),
            };
            if let Ok(gp) = Gp::fit(x.as_ref(), &y, &h) {
                for i in 0..n {
                    // At the training inputs and next to them.
                    let p = gp.predict(&[x[(i, 0)], x[(i, 1)]]).unwrap();
                    prop_assert!(p.variance >= 0.0 && p.variance.is_finite());
                    let q = gp.predict(&[x[(i, 0)] + 1e-7, x[(i, 1)]]).unwrap();
                    prop_assert!(q.variance >= 0.0 && q.variance <= h.signal_variance);
                }
                let far = gp.predict(&[50.0, 50.0]).unwrap();
                prop_assert!((far.variance - h.signal_variance).abs() <= 1e-12 * h.signal_variance);
                prop_assert!(gp.loo().variances.iter().all(|v| *v > 0.0));
            }
        }
    }
}
