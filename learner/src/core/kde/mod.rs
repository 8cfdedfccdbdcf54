//! Weighted kernel density estimation over contexts: the non-parametric
//! context distribution of ActiveREPS (thesis §4.1 and §5.1.2, design §2).
//!
//! ```text
//! p(s) = Σ_i w_i N(s; s_i, diag(h_1², …, h_d²)),   Σ_i w_i = 1,
//! ```
//!
//! a mixture of axis-aligned Gaussians with one bandwidth (kernel standard
//! deviation) `h_j` per dimension shared by all points. The thesis' "fixed
//! bandwidth of 0.5" (§5.2.1) is `h_j = 0.5` here. The bandwidth by
//! cross-validation ([`BandwidthRule::CrossValidated`]) is in `kde/cv.rs`.
//!
//! **Sampling** inside the context box: pick `i ∝ w_i`, add kernel noise
//! `h ⊙ z`, and start again (new component, new noise) until the draw lies in
//! the box, which samples the KDE truncated to the box. After
//! [`MAX_BOX_TRIES`] rejected draws the last one is clipped to the box.
//! **Conditional sampling** with fixed dimensions `F` and values `s_F`: the
//! component weights become `π_i ∝ w_i N(s_F; s_{i,F}, diag(h_F²))` (computed
//! in the log domain) and the free dimensions are drawn from the chosen
//! component, with the same rejection on the free dimensions only; the fixed
//! dimensions are returned as given.

mod cv;

use cv::cross_validate;
pub use cv::{KdeCv, silverman_bandwidth};

use curio_proto::Stream;
use faer::{Mat, MatRef};

use crate::core::context_box::ContextBox;
use crate::core::exec::{Executor, Sequential};
use crate::core::linalg::log_sum_exp;
use crate::core::policy::LOG_TAU;

/// Draws rejected (outside the box) before the last one is clipped.
pub const MAX_BOX_TRIES: usize = 100;

/// Why a KDE could not be built, fitted or sampled.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum KdeError {
    /// No points.
    #[error("a KDE needs at least one point")]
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
    /// A point or query is NaN or infinite.
    #[error("{0} contains a non-finite value")]
    NonFinite(&'static str),
    /// The weights are unusable.
    #[error("KDE weights must be finite, non-negative and have a positive sum")]
    Weights,
    /// A bandwidth is not positive and finite.
    #[error("KDE bandwidths must be finite and > 0 (one value, or one per dimension)")]
    Bandwidth,
    /// Too few points for the requested number of folds.
    #[error(
        "{points} points cannot fill {folds} cross-validation folds; use a fixed bandwidth or fewer folds"
    )]
    TooFewForCv {
        /// Points given.
        points: usize,
        /// Folds requested.
        folds: usize,
    },
    /// Fixed dimensions are out of range, repeated or unordered.
    #[error("fixed dimensions must be strictly increasing and below the context dimension {0}")]
    FixedDims(usize),
}

/// How the bandwidth is chosen.
#[derive(Clone, Debug, PartialEq)]
pub enum BandwidthRule {
    /// Fixed kernel standard deviations: one value for every dimension, or
    /// one per dimension.
    Fixed(Vec<f64>),
    /// A multiple of the weighted Silverman rule chosen by `folds`-fold
    /// cross-validation of the weighted held-out log-likelihood (module docs).
    CrossValidated {
        /// Number of folds (≥ 2); the thesis uses 5.
        folds: usize,
    },
}

/// The folds of [`BandwidthRule::cross_validated`].
pub const CV_FOLDS: usize = 5;

impl BandwidthRule {
    /// Five-fold cross-validation, as in the thesis (§5.1.2).
    #[must_use]
    pub fn cross_validated() -> Self {
        Self::CrossValidated { folds: CV_FOLDS }
    }
}

/// A weighted Gaussian KDE. See the module docs.
#[derive(Clone, Debug, PartialEq)]
pub struct Kde {
    points: Mat<f64>,
    weights: Vec<f64>,
    log_weights: Vec<f64>,
    bandwidth: Vec<f64>,
}

/// A KDE with the bandwidth chosen by a [`BandwidthRule`].
#[derive(Clone, Debug, PartialEq)]
pub struct KdeFit {
    /// The estimate.
    pub kde: Kde,
    /// Cross-validation details (`None` for a fixed bandwidth).
    pub cv: Option<KdeCv>,
}

fn check_points(points: MatRef<'_, f64>, weights: &[f64]) -> Result<Vec<f64>, KdeError> {
    let n = points.nrows();
    if n == 0 {
        return Err(KdeError::Empty);
    }
    if points.ncols() == 0 {
        return Err(KdeError::Shape { what: "context dimension", expected: 1, got: 0 });
    }
    if weights.len() != n {
        return Err(KdeError::Shape { what: "weights", expected: n, got: weights.len() });
    }
    if points.col_iter().any(|c| c.iter().any(|x| !x.is_finite())) {
        return Err(KdeError::NonFinite("KDE points"));
    }
    if weights.iter().any(|w| !(w.is_finite() && *w >= 0.0)) {
        return Err(KdeError::Weights);
    }
    let total: f64 = weights.iter().sum();
    if !(total > 0.0 && total.is_finite()) {
        return Err(KdeError::Weights);
    }
    Ok(weights.iter().map(|w| w / total).collect())
}

fn check_fixed_dims(fixed: &[usize], dim: usize) -> Result<(), KdeError> {
    if fixed.windows(2).any(|w| w[0] >= w[1]) || fixed.iter().any(|&j| j >= dim) {
        return Err(KdeError::FixedDims(dim));
    }
    Ok(())
}

fn ln(x: f64) -> f64 {
    if x > 0.0 { libm::log(x) } else { f64::NEG_INFINITY }
}

impl Kde {
    /// A KDE over the rows of `points` (`n × d`) with weights `w` (any
    /// positive scale, normalised here) and bandwidths `h` (one value, or
    /// one per dimension).
    ///
    /// # Errors
    /// Empty, mismatched or non-finite inputs, bad weights or bandwidths.
    pub fn new(points: MatRef<'_, f64>, weights: &[f64], bandwidth: &[f64]) -> Result<Self, KdeError> {
        let weights = check_points(points, weights)?;
        Self::from_checked(points, weights, bandwidth)
    }

    fn from_checked(points: MatRef<'_, f64>, weights: Vec<f64>, bandwidth: &[f64]) -> Result<Self, KdeError> {
        let d = points.ncols();
        let bandwidth = match bandwidth.len() {
            1 => vec![bandwidth[0]; d],
            l if l == d => bandwidth.to_vec(),
            l => return Err(KdeError::Shape { what: "bandwidth", expected: d, got: l }),
        };
        if bandwidth.iter().any(|h| !(h.is_finite() && *h > 0.0)) {
            return Err(KdeError::Bandwidth);
        }
        let log_weights = weights.iter().map(|w| ln(*w)).collect();
        Ok(Self { points: points.to_owned(), weights, log_weights, bandwidth })
    }

    /// Builds the KDE with the bandwidth from `rule`; `stream` deals the
    /// cross-validation folds (unused for a fixed bandwidth).
    ///
    /// # Errors
    /// As [`new`](Self::new), and [`KdeError::TooFewForCv`] when there are
    /// fewer points than folds (or fewer than 2 folds).
    pub fn fit(
        points: MatRef<'_, f64>,
        weights: &[f64],
        rule: &BandwidthRule,
        stream: &mut Stream,
    ) -> Result<KdeFit, KdeError> {
        Self::fit_with(points, weights, rule, stream, &Sequential)
    }

    /// [`fit`](Self::fit) with the cross-validation's blocks of held-out
    /// points run as tasks of `exec`: the same bits on any executor.
    ///
    /// # Errors
    /// As [`fit`](Self::fit).
    pub fn fit_with(
        points: MatRef<'_, f64>,
        weights: &[f64],
        rule: &BandwidthRule,
        stream: &mut Stream,
        exec: &dyn Executor,
    ) -> Result<KdeFit, KdeError> {
        let w = check_points(points, weights)?;
        match rule {
            BandwidthRule::Fixed(h) => Ok(KdeFit { kde: Self::from_checked(points, w, h)?, cv: None }),
            BandwidthRule::CrossValidated { folds } => {
                let cv = cross_validate(points, &w, *folds, stream, exec)?;
                let h: Vec<f64> = cv.silverman.iter().map(|h| h * cv.multiplier).collect();
                Ok(KdeFit { kde: Self::from_checked(points, w, &h)?, cv: Some(cv) })
            }
        }
    }

    /// Context dimension.
    #[must_use]
    pub fn dim(&self) -> usize {
        self.points.ncols()
    }

    /// The normalised weights.
    #[must_use]
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }

    /// The bandwidths `h_j`.
    #[must_use]
    pub fn bandwidth(&self) -> &[f64] {
        &self.bandwidth
    }

    /// The points, one per row.
    #[must_use]
    pub fn points(&self) -> MatRef<'_, f64> {
        self.points.as_ref()
    }

    /// `log p(x)` (log-sum-exp over the components).
    ///
    /// # Errors
    /// A query of the wrong length or with non-finite entries.
    pub fn log_density(&self, x: &[f64]) -> Result<f64, KdeError> {
        let d = self.dim();
        if x.len() != d {
            return Err(KdeError::Shape { what: "query", expected: d, got: x.len() });
        }
        if x.iter().any(|v| !v.is_finite()) {
            return Err(KdeError::NonFinite("KDE query"));
        }
        let terms: Vec<f64> = (0..self.points.nrows())
            .map(|i| self.log_weights[i] - 0.5 * self.scaled_distance(i, x, 0..d))
            .collect();
        let norm: f64 = self.bandwidth.iter().map(|h| libm::log(*h)).sum::<f64>() + 0.5 * d as f64 * LOG_TAU;
        Ok(log_sum_exp(&terms) - norm)
    }

    /// `Σ_{j∈dims} ((x_j − s_ij)/h_j)²`, with `x` indexed like the context.
    fn scaled_distance(&self, i: usize, x: &[f64], dims: impl IntoIterator<Item = usize>) -> f64 {
        dims.into_iter().map(|j| ((x[j] - self.points[(i, j)]) / self.bandwidth[j]).powi(2)).sum()
    }

    /// A draw from the KDE truncated to `bounds` (module docs).
    ///
    /// # Errors
    /// A box of another dimension.
    pub fn sample_in_box(&self, stream: &mut Stream, bounds: &ContextBox) -> Result<Vec<f64>, KdeError> {
        self.sample_conditional(stream, &[], &[], bounds)
    }

    /// A draw of the free dimensions given `s_F = fixed_values` for the
    /// dimensions `fixed_dims` (strictly increasing), truncated to `bounds`
    /// on the free dimensions (module docs). With no fixed dimensions this is
    /// [`sample_in_box`](Self::sample_in_box).
    ///
    /// # Errors
    /// A box of another dimension, bad fixed dimensions, or fixed values of
    /// the wrong length or not finite.
    pub fn sample_conditional(
        &self,
        stream: &mut Stream,
        fixed_dims: &[usize],
        fixed_values: &[f64],
        bounds: &ContextBox,
    ) -> Result<Vec<f64>, KdeError> {
        let d = self.dim();
        if bounds.dim() != d {
            return Err(KdeError::Shape { what: "context box", expected: d, got: bounds.dim() });
        }
        check_fixed_dims(fixed_dims, d)?;
        if fixed_values.len() != fixed_dims.len() {
            return Err(KdeError::Shape {
                what: "fixed context values",
                expected: fixed_dims.len(),
                got: fixed_values.len(),
            });
        }
        if fixed_values.iter().any(|v| !v.is_finite()) {
            return Err(KdeError::NonFinite("fixed context values"));
        }
        let mut x = vec![0.0; d];
        for (&j, &v) in fixed_dims.iter().zip(fixed_values) {
            x[j] = v;
        }
        let free: Vec<usize> = (0..d).filter(|j| !fixed_dims.contains(j)).collect();
        let conditional;
        let component_weights = if fixed_dims.is_empty() {
            &self.weights
        } else {
            let log_pi: Vec<f64> = (0..self.points.nrows())
                .map(|i| self.log_weights[i] - 0.5 * self.scaled_distance(i, &x, fixed_dims.iter().copied()))
                .collect();
            let total = log_sum_exp(&log_pi);
            conditional = log_pi.iter().map(|l| libm::exp(l - total)).collect::<Vec<f64>>();
            &conditional
        };
        for _ in 0..MAX_BOX_TRIES {
            // The weights are normalised and finite, so a component exists.
            let i = stream.categorical(component_weights).unwrap_or(0);
            for &j in &free {
                x[j] = self.points[(i, j)] + self.bandwidth[j] * stream.standard_normal();
            }
            if free.iter().all(|&j| bounds.contains_in(j, x[j])) {
                return Ok(x);
            }
        }
        for &j in &free {
            x[j] = bounds.clamp_in(j, x[j]);
        }
        Ok(x)
    }
}

#[cfg(test)]
mod tests {
    use curio_proto::{Purpose, StreamKey};
    use proptest::prelude::*;

    use super::*;

    pub(super) fn stream(index: u64) -> Stream {
        StreamKey::new(11, 0, 0, Purpose::TEST, index).stream()
    }

    /// Trapezoid rule on [min − 12h, max + 12h] with 40 001 nodes: the tails
    /// outside hold < 1e-30 of the mass, and the trapezoid error for these
    /// smooth integrands is far below the 1e-9 tolerance.
    #[test]
    fn density_integrates_to_one() {
        let mut s = stream(1);
        let pts = Mat::from_fn(30, 1, |_, _| 2.0 * s.standard_normal());
        let w: Vec<f64> = (0..30).map(|_| s.uniform()).collect();
        for h in [0.05, 0.4, 3.0] {
            let kde = Kde::new(pts.as_ref(), &w, &[h]).unwrap();
            let lo = pts.col(0).iter().copied().fold(f64::INFINITY, f64::min) - 12.0 * h;
            let hi = pts.col(0).iter().copied().fold(f64::NEG_INFINITY, f64::max) + 12.0 * h;
            let m = 40_000;
            let dx = (hi - lo) / m as f64;
            let mut integral = 0.0;
            for k in 0..=m {
                let x = lo + dx * k as f64;
                let f = kde.log_density(&[x]).unwrap().exp();
                integral += if k == 0 || k == m { 0.5 * f } else { f };
            }
            integral *= dx;
            assert!((integral - 1.0).abs() < 1e-9, "h = {h}: {integral}");
        }
    }

    #[test]
    fn log_density_matches_a_direct_sum() {
        let pts = faer::mat![[0.0, 1.0], [2.0, -1.0]];
        let kde = Kde::new(pts.as_ref(), &[1.0, 3.0], &[0.5, 2.0]).unwrap();
        let x = [0.7, 0.2];
        let n = |x: f64, m: f64, h: f64| {
            (-0.5 * ((x - m) / h).powi(2)).exp() / (h * (2.0 * std::f64::consts::PI).sqrt())
        };
        let p = 0.25 * n(0.7, 0.0, 0.5) * n(0.2, 1.0, 2.0) + 0.75 * n(0.7, 2.0, 0.5) * n(0.2, -1.0, 2.0);
        assert!((kde.log_density(&x).unwrap() - p.ln()).abs() < 1e-13);
    }

    /// Two points in 2-D, dimension 0 fixed: the free dimension is the
    /// mixture of the two components' dimension-1 kernels with weights
    /// `π_i ∝ w_i N(s₀; s_{i0}, h₀²)`.
    #[test]
    fn conditional_sampling_follows_the_closed_form() {
        let pts = faer::mat![[0.0, -1.0], [1.0, 2.0]];
        let kde = Kde::new(pts.as_ref(), &[0.3, 0.7], &[0.5, 0.2]).unwrap();
        let bounds = ContextBox::new(vec![-100.0, -100.0], vec![100.0, 100.0]).unwrap();
        let g = |x: f64, m: f64| (-0.5 * ((x - m) / 0.5).powi(2)).exp();
        let pi2 = 0.7 * g(0.4, 1.0) / (0.3 * g(0.4, 0.0) + 0.7 * g(0.4, 1.0));
        let mut s = stream(6);
        let n = 20_000;
        let (mut upper, mut sum_lower, mut sum2_lower) = (0usize, 0.0, 0.0);
        for _ in 0..n {
            let x = kde.sample_conditional(&mut s, &[0], &[0.4], &bounds).unwrap();
            assert_eq!(x[0], 0.4);
            if x[1] > 0.5 {
                upper += 1;
            } else {
                sum_lower += x[1];
                sum2_lower += x[1] * x[1];
            }
        }
        // Binomial: sd of the fraction is sqrt(π(1−π)/n) ≤ 0.0036; 5 sd.
        let frac = upper as f64 / n as f64;
        assert!((frac - pi2).abs() < 0.018, "{frac} vs {pi2}");
        let lower = (n - upper) as f64;
        let mean = sum_lower / lower;
        let sd = (sum2_lower / lower - mean * mean).sqrt();
        // Mean −1 with sd 0.2: its standard error is < 0.003.
        assert!((mean + 1.0).abs() < 0.015, "mean {mean}");
        assert!((sd - 0.2).abs() < 0.01, "sd {sd}");
    }

    #[test]
    fn samples_stay_in_the_box_even_when_the_mass_is_outside() {
        let pts = faer::mat![[0.5, 0.5], [50.0, 50.0]];
        let kde = Kde::new(pts.as_ref(), &[1.0, 1.0], &[0.4]).unwrap();
        let bounds = ContextBox::new(vec![0.0, 0.0], vec![1.0, 1.0]).unwrap();
        let mut s = stream(7);
        for _ in 0..2_000 {
            assert!(bounds.contains(&kde.sample_in_box(&mut s, &bounds).unwrap()));
        }
        // All mass far outside: the fallback clips.
        let far = Kde::new(faer::mat![[50.0, -50.0]].as_ref(), &[1.0], &[0.1]).unwrap();
        let x = far.sample_in_box(&mut s, &bounds).unwrap();
        assert_eq!(x, vec![1.0, 0.0]);
    }

    #[test]
    fn bad_input_is_an_error() {
        let pts = faer::mat![[0.0, 1.0], [2.0, -1.0]];
        let e = |r: Result<Kde, KdeError>| r.unwrap_err();
        assert_eq!(e(Kde::new(Mat::<f64>::zeros(0, 2).as_ref(), &[], &[1.0])), KdeError::Empty);
        assert_eq!(e(Kde::new(pts.as_ref(), &[1.0, -1.0], &[1.0])), KdeError::Weights);
        assert_eq!(e(Kde::new(pts.as_ref(), &[0.0, 0.0], &[1.0])), KdeError::Weights);
        assert_eq!(e(Kde::new(pts.as_ref(), &[1.0, 1.0], &[0.0])), KdeError::Bandwidth);
        assert!(matches!(e(Kde::new(pts.as_ref(), &[1.0, 1.0], &[1.0, 1.0, 1.0])), KdeError::Shape { .. }));
        let kde = Kde::new(pts.as_ref(), &[1.0, 1.0], &[1.0]).unwrap();
        let bounds = ContextBox::new(vec![0.0, 0.0], vec![1.0, 1.0]).unwrap();
        let mut s = stream(8);
        assert_eq!(
            kde.sample_conditional(&mut s, &[1, 0], &[0.0, 0.0], &bounds),
            Err(KdeError::FixedDims(2))
        );
        assert_eq!(kde.sample_conditional(&mut s, &[2], &[0.0], &bounds), Err(KdeError::FixedDims(2)));
        assert!(matches!(kde.sample_conditional(&mut s, &[0], &[], &bounds), Err(KdeError::Shape { .. })));
        let b1 = ContextBox::new(vec![0.0], vec![1.0]).unwrap();
        assert!(matches!(kde.sample_in_box(&mut s, &b1), Err(KdeError::Shape { .. })));
        assert!(matches!(kde.log_density(&[f64::NAN, 0.0]), Err(KdeError::NonFinite(_))));
        let r = Kde::fit(pts.as_ref(), &[1.0, 1.0], &BandwidthRule::cross_validated(), &mut s);
        assert_eq!(r.unwrap_err(), KdeError::TooFewForCv { points: 2, folds: 5 });
    }

    proptest! {
        #[test]
        fn samples_are_inside_the_box(
            seed in 0u64..10_000,
            n in 1usize..20,
            h in 0.01f64..5.0,
            fix in proptest::bool::ANY,
        ) {
            let mut s = stream(1_000 + seed);
            let pts = Mat::from_fn(n, 2, |_, _| s.uniform_in(-2.0, 3.0));
            let w: Vec<f64> = (0..n).map(|_| s.uniform() + 1e-3).collect();
            let kde = Kde::new(pts.as_ref(), &w, &[h]).unwrap();
            let bounds = ContextBox::new(vec![0.0, -1.0], vec![1.0, 2.0]).unwrap();
            for _ in 0..20 {
                let x = if fix {
                    kde.sample_conditional(&mut s, &[1], &[5.0], &bounds).unwrap()
                } else {
                    kde.sample_in_box(&mut s, &bounds).unwrap()
                };
                prop_assert!(bounds.contains_in(0, x[0]));
                if fix { prop_assert_eq!(x[1], 5.0) } else { prop_assert!(bounds.contains_in(1, x[1])) }
            }
        }
    }
}
