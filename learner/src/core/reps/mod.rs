//! Relative Entropy Policy Search: the dual of thesis eqs. 3.4–3.8 and its
//! solvers.
//!
//! Given samples `i = 1..N` with returns `R_i`, context features `φ_i`, a base
//! distribution `q` (uniform for REPS, kernel weights for LocalREPS) and a
//! feature target `φ̂`, REPS finds the distribution `p` over the samples that
//! maximises `Σ p_i R_i` subject to `KL(p‖q) ≤ ε`, `Σ p_i φ_i = φ̂` and
//! `Σ p_i = 1`. Its Lagrangian dual, minimised over `η > 0` and `θ`, is
//!
//! ```text
//! g(η, θ) = η ε + θᵀφ̂ + η log Σ_i q_i exp(δ_i / η),   δ_i = R_i − θᵀφ_i,
//! ```
//!
//! and the solution is `p_i ∝ q_i exp(δ_i / η)` (eq. 3.8). [`RepsDual`]
//! evaluates `g` with its gradient and Hessian (design §2); [`newton`] solves
//! it by a damped Newton method and `conic` (the `conic` feature) solves the primal as an
//! exponential-cone program with clarabel, as an independent reference.
//!
//! Both solvers work on a normalised copy of the problem: returns are shifted
//! by their `q`-mean `c` and divided by their `q`-standard deviation `s`, which
//! leaves `p` unchanged and maps the solution back by `η = s η'`, `θ = s θ'`,
//! `g = s g' + c`. Returns from 1e-6 to 1e6 therefore look alike to them.
//! The features are reduced to a whitened basis of their span over the
//! samples (see [`normalise`]): columns that are constant (the bias) or
//! collinear carry no constraint that the others do not, so they vanish, and
//! the remaining directions all have unit variance under `q`. When the
//! features leave `p = q` as the only feasible distribution, that is the
//! solution.

#[cfg(feature = "conic")]
pub mod conic;
mod dual;
pub mod newton;

pub use dual::{DualEvaluation, RepsDual, sample_blocks};

use crate::core::exec::Executor;

use faer::prelude::*;

/// Why a REPS problem could not be solved.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum RepsError {
    /// There are no samples.
    #[error("the REPS problem has no samples; run at least one episode first")]
    NoSamples,
    /// Inputs disagree in size.
    #[error("{what} has {got} entries, expected {expected}")]
    Shape {
        /// Which input.
        what: &'static str,
        /// Expected size.
        expected: usize,
        /// Given size.
        got: usize,
    },
    /// A return is NaN or infinite.
    #[error("return of sample {index} is not finite ({value}); drop the episode before solving")]
    NonFiniteReturn {
        /// Sample index.
        index: usize,
        /// The value.
        value: f64,
    },
    /// A feature value is NaN or infinite.
    #[error("feature {feature} of sample {index} is not finite; check the context and the feature map")]
    NonFiniteFeature {
        /// Sample index.
        index: usize,
        /// Feature index.
        feature: usize,
    },
    /// The relative-entropy bound is not a positive finite number.
    #[error("epsilon must be finite and > 0, got {0}")]
    Epsilon(f64),
    /// The base distribution is unusable.
    #[error("base distribution must be finite, non-negative and have a positive sum: {0}")]
    Base(&'static str),
    /// The feature target is not finite.
    #[error("feature target must be finite")]
    Target,
    /// A feature is constant over the samples but its target differs, so no
    /// distribution over the samples can match it.
    #[error(
        "feature {feature} is {value} on every sample but its target is {target}: the target cannot be matched"
    )]
    InfeasibleTarget {
        /// Feature index.
        feature: usize,
        /// The constant value.
        value: f64,
        /// The requested target.
        target: f64,
    },
    /// The solver stopped before meeting its tolerances.
    #[error(
        "REPS solver did not converge in {iterations} iterations (|KL - epsilon| = {kl_error:e}, feature error {feature_error:e}); loosen the tolerances or raise max_iterations"
    )]
    NotConverged {
        /// Iterations run.
        iterations: usize,
        /// Remaining `|KL − ε|` (0 when the bound is inactive).
        kl_error: f64,
        /// Remaining max feature-match error.
        feature_error: f64,
    },
    /// The conic solver failed.
    #[error("conic REPS solver ended with status {0}")]
    Conic(String),
    /// The features' covariance over the samples has no eigendecomposition
    /// (faer's iteration failed to converge), so their span cannot be found.
    #[error(
        "the features' covariance over the samples could not be eigendecomposed; check the features for huge or nearly equal values (their scale, the RBF widths)"
    )]
    Eigendecomposition,
}

/// A REPS problem: samples, base distribution, feature target and bound.
///
/// Built with [`RepsProblem::builder`], which validates every input.
#[derive(Clone, Debug)]
pub struct RepsProblem {
    pub(crate) returns: Vec<f64>,
    pub(crate) features: Mat<f64>,
    pub(crate) base: Vec<f64>,
    pub(crate) target: Vec<f64>,
    pub(crate) epsilon: f64,
}

/// Builder of a [`RepsProblem`]; see [`RepsProblem::builder`].
#[derive(Clone, Debug)]
pub struct RepsProblemBuilder<'a> {
    returns: &'a [f64],
    features: MatRef<'a, f64>,
    epsilon: f64,
    base: Option<&'a [f64]>,
    target: Option<&'a [f64]>,
}

impl RepsProblem {
    /// Starts a problem from returns `R` (length `N`) and the feature matrix
    /// `Φ` (`N × d`, `d` may be 0), with `ε = 1`, uniform base distribution
    /// and target `φ̂ = Σ q_i φ_i`.
    #[must_use]
    pub fn builder<'a>(returns: &'a [f64], features: MatRef<'a, f64>) -> RepsProblemBuilder<'a> {
        RepsProblemBuilder { returns, features, epsilon: 1.0, base: None, target: None }
    }

    /// Number of samples.
    #[must_use]
    pub fn n_samples(&self) -> usize {
        self.returns.len()
    }

    /// Number of features.
    #[must_use]
    pub fn n_features(&self) -> usize {
        self.features.ncols()
    }

    /// The relative-entropy bound ε.
    #[must_use]
    pub fn epsilon(&self) -> f64 {
        self.epsilon
    }

    /// The returns.
    #[must_use]
    pub fn returns(&self) -> &[f64] {
        &self.returns
    }

    /// The feature matrix.
    #[must_use]
    pub fn features(&self) -> MatRef<'_, f64> {
        self.features.as_ref()
    }

    /// The normalised base distribution `q`.
    #[must_use]
    pub fn base(&self) -> &[f64] {
        &self.base
    }

    /// The feature target `φ̂`.
    #[must_use]
    pub fn target(&self) -> &[f64] {
        &self.target
    }

    /// KL divergence `Σ p_i log(p_i / q_i)` of weights from the base.
    #[must_use]
    pub fn kl(&self, weights: &[f64]) -> f64 {
        kl_divergence(weights, &self.base)
    }

    /// `max_j |Σ_i p_i φ_ij − φ̂_j|` for weights `p`.
    #[must_use]
    pub fn feature_error(&self, weights: &[f64]) -> f64 {
        (0..self.n_features())
            .map(|j| {
                let col = self.features.col(j);
                let m: f64 = weights.iter().zip(col.iter()).map(|(p, f)| p * f).sum();
                (m - self.target[j]).abs()
            })
            .fold(0.0, f64::max)
    }
}

/// `Σ p_i log(p_i / q_i)` over `p_i > 0`.
pub(crate) fn kl_divergence(p: &[f64], q: &[f64]) -> f64 {
    p.iter().zip(q).filter(|(p, _)| **p > 0.0).map(|(p, q)| p * libm::log(p / q)).sum::<f64>().max(0.0)
}

impl<'a> RepsProblemBuilder<'a> {
    /// The relative-entropy bound ε (> 0).
    #[must_use]
    pub fn epsilon(mut self, epsilon: f64) -> Self {
        self.epsilon = epsilon;
        self
    }

    /// A base distribution `q` (normalised here); the default is uniform.
    /// Unless a target is given, it also defines `φ̂ = Σ q_i φ_i`.
    #[must_use]
    pub fn base(mut self, q: &'a [f64]) -> Self {
        self.base = Some(q);
        self
    }

    /// An explicit feature target `φ̂` (length `d`).
    #[must_use]
    pub fn target(mut self, target: &'a [f64]) -> Self {
        self.target = Some(target);
        self
    }

    /// Validates the inputs.
    ///
    /// # Errors
    /// Every [`RepsError`] about inputs: no samples, shapes, non-finite
    /// returns or features, ε, the base distribution or the target.
    pub fn build(self) -> Result<RepsProblem, RepsError> {
        let n = self.returns.len();
        if n == 0 {
            return Err(RepsError::NoSamples);
        }
        if self.features.nrows() != n {
            return Err(RepsError::Shape {
                what: "feature matrix rows",
                expected: n,
                got: self.features.nrows(),
            });
        }
        if let Some((index, &value)) = self.returns.iter().enumerate().find(|(_, r)| !r.is_finite()) {
            return Err(RepsError::NonFiniteReturn { index, value });
        }
        let d = self.features.ncols();
        for j in 0..d {
            if let Some(index) = self.features.col(j).iter().position(|x| !x.is_finite()) {
                return Err(RepsError::NonFiniteFeature { index, feature: j });
            }
        }
        if !(self.epsilon.is_finite() && self.epsilon > 0.0) {
            return Err(RepsError::Epsilon(self.epsilon));
        }
        let base = match self.base {
            None => vec![1.0 / n as f64; n],
            Some(q) => {
                if q.len() != n {
                    return Err(RepsError::Shape { what: "base distribution", expected: n, got: q.len() });
                }
                if q.iter().any(|x| !(x.is_finite() && *x >= 0.0)) {
                    return Err(RepsError::Base("an entry is negative or not finite"));
                }
                let total: f64 = q.iter().sum();
                if !(total > 0.0 && total.is_finite()) {
                    return Err(RepsError::Base("the entries sum to zero"));
                }
                q.iter().map(|x| x / total).collect()
            }
        };
        let target = match self.target {
            None => {
                (0..d).map(|j| self.features.col(j).iter().zip(&base).map(|(f, q)| f * q).sum()).collect()
            }
            Some(t) => {
                if t.len() != d {
                    return Err(RepsError::Shape { what: "feature target", expected: d, got: t.len() });
                }
                if t.iter().any(|x| !x.is_finite()) {
                    return Err(RepsError::Target);
                }
                t.to_vec()
            }
        };
        Ok(RepsProblem {
            returns: self.returns.to_vec(),
            features: self.features.to_owned(),
            base,
            target,
            epsilon: self.epsilon,
        })
    }
}

/// How many times each derivative order of the dual was evaluated.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Evaluations {
    /// Dual values.
    pub cost: usize,
    /// Gradients.
    pub gradient: usize,
    /// Hessians.
    pub hessian: usize,
}

/// The solution of a REPS problem, in the units of the original returns.
#[derive(Clone, Debug, PartialEq)]
pub struct RepsSolution {
    /// Temperature η of the relative-entropy constraint; 0 when the bound is
    /// inactive (every admissible `p` is within ε and the weights are those
    /// of the limit η → 0, or `q` itself when all returns are equal).
    pub eta: f64,
    /// Multipliers θ of the feature constraint (`θᵀφ(s)` approximates the
    /// value function up to a constant); 0 for constant feature columns.
    pub theta: Vec<f64>,
    /// Normalised sample weights `p_i ∝ q_i exp((R_i − θᵀφ_i)/η)`, summing to 1.
    pub weights: Vec<f64>,
    /// Achieved `KL(p‖q)`.
    pub kl: f64,
    /// Achieved `max_j |E_p[φ_j] − φ̂_j|`.
    pub feature_error: f64,
    /// Whether the KL bound is active (`KL = ε`).
    pub kl_bound_active: bool,
    /// The dual value `g(η, θ)` (equals the primal `E_p[R]` at the optimum).
    pub dual_value: f64,
    /// Solver iterations.
    pub iterations: usize,
    /// Dual evaluations by order (zero for the conic solver).
    pub evaluations: Evaluations,
}

/// A REPS solver.
pub trait DualSolver {
    /// Solves the problem.
    ///
    /// # Errors
    /// [`RepsError::NotConverged`] or [`RepsError::Conic`] when the solver
    /// fails; [`RepsError::InfeasibleTarget`] when a constant feature's target
    /// cannot be met.
    fn solve(&self, problem: &RepsProblem) -> Result<RepsSolution, RepsError>;

    /// [`solve`](Self::solve) with the independent work of the solve run
    /// by `exec`, in a split fixed by the problem: the same bits as
    /// [`solve`](Self::solve) whatever the executor. By default it ignores
    /// `exec`.
    ///
    /// # Errors
    /// As [`solve`](Self::solve).
    fn solve_with(&self, problem: &RepsProblem, exec: &dyn Executor) -> Result<RepsSolution, RepsError> {
        let _ = exec;
        self.solve(problem)
    }

    /// [`solve_with`](Self::solve_with) from `start`, a guess of the
    /// solution such as the last iteration's, if any: the solution meets
    /// the same tolerances, but its last bits depend on where the solver
    /// started. By default it ignores `start`.
    ///
    /// # Errors
    /// As [`solve`](Self::solve).
    fn solve_from(
        &self,
        problem: &RepsProblem,
        start: Option<&DualStart>,
        exec: &dyn Executor,
    ) -> Result<RepsSolution, RepsError> {
        let _ = start;
        self.solve_with(problem, exec)
    }
}

/// A guess of a dual's solution, in the units of the original returns, to
/// start a solver at: the last iteration's solution, whose samples are
/// mostly the next one's, is within a few Newton steps of the next.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DualStart {
    /// Temperature η (> 0).
    pub eta: f64,
    /// Multipliers θ, one per feature.
    pub theta: Vec<f64>,
}

impl DualStart {
    /// The start a solution gives: `None` when its bound was inactive (η
    /// is then 0, and the next solution's η is at its floor or far from
    /// it) or a value is not finite.
    #[must_use]
    pub fn of(solution: &RepsSolution) -> Option<Self> {
        let finite = solution.eta.is_finite() && solution.theta.iter().all(|t| t.is_finite());
        (solution.kl_bound_active && solution.eta > 0.0 && finite)
            .then(|| Self { eta: solution.eta, theta: solution.theta.clone() })
    }
}

/// Which solver to use, selectable from configuration.
#[derive(Clone, Debug, PartialEq)]
#[non_exhaustive]
pub enum Solver {
    /// Damped Newton on the dual (fast; the default).
    Newton(newton::NewtonSettings),
    /// Clarabel on the primal exponential-cone program (reference; with
    /// the `conic` feature).
    #[cfg(feature = "conic")]
    Conic(conic::ConicSettings),
}

impl Default for Solver {
    fn default() -> Self {
        Self::Newton(newton::NewtonSettings::default())
    }
}

impl DualSolver for Solver {
    fn solve(&self, problem: &RepsProblem) -> Result<RepsSolution, RepsError> {
        self.solve_with(problem, &crate::core::exec::Sequential)
    }

    fn solve_with(&self, problem: &RepsProblem, exec: &dyn Executor) -> Result<RepsSolution, RepsError> {
        match self {
            Self::Newton(s) => s.solve_with(problem, exec),
            #[cfg(feature = "conic")]
            Self::Conic(s) => s.solve_with(problem, exec),
        }
    }

    fn solve_from(
        &self,
        problem: &RepsProblem,
        start: Option<&DualStart>,
        exec: &dyn Executor,
    ) -> Result<RepsSolution, RepsError> {
        match self {
            Self::Newton(s) => s.solve_from(problem, start, exec),
            #[cfg(feature = "conic")]
            Self::Conic(s) => s.solve_from(problem, start, exec),
        }
    }
}

/// The normalised, reduced problem both solvers work on (see module docs).
#[derive(Debug)]
pub(crate) struct Normalised {
    /// `q`-mean of the returns.
    pub offset: f64,
    /// `q`-standard deviation of the returns (> 0).
    pub scale: f64,
    /// Whitener `W` (`d × r`): reduced features are `Wᵀ(φ − μ)`.
    pub whitener: Mat<f64>,
    /// `C = Cov_q(φ)` (`d × d`), which `W` whitens: `WᵀCW = I`.
    pub cov: Mat<f64>,
    /// The dual on normalised returns and reduced features.
    pub dual: RepsDual,
}

/// What [`normalise`] found.
#[derive(Debug)]
pub(crate) enum Prepared {
    /// `p = q` is optimal: all returns with `q_i > 0` are equal, or the
    /// features pin `p` to `q`.
    Degenerate,
    /// A proper problem.
    Proper(Box<Normalised>),
}

/// Normalises the returns and reduces the features to a whitened basis of
/// their span over the samples.
///
/// With `μ = E_q[φ]` and `C = Cov_q(φ) = V Λ Vᵀ`, the reduced features are
/// `φ̃ = Wᵀ(φ − μ)` with `W = V_r Λ_r^{-1/2}` over the eigenvalues above
/// `1e-10 λ_max`. The constraint `E_p[φ] = φ̂` is then `E_p[φ̃] = Wᵀ(φ̂ − μ)`
/// (any part of `φ̂ − μ` outside the span of the sample features cannot be
/// matched by any `p`), constant and collinear columns disappear, and
/// `Cov_q(φ̃) = I`, which makes the Hessian well conditioned near `θ = 0`.
/// Since the dual value does not change when a constant is added to `θᵀφ`,
/// `θ = W θ̃` maps the solution back.
pub(crate) fn normalise(problem: &RepsProblem, exec: &dyn Executor) -> Result<Prepared, RepsError> {
    let n = problem.n_samples();
    let d = problem.n_features();
    let q = &problem.base;
    let offset: f64 = problem.returns.iter().zip(q).map(|(r, q)| r * q).sum();
    let var: f64 = problem.returns.iter().zip(q).map(|(r, q)| q * (r - offset) * (r - offset)).sum();
    let scale = var.sqrt();
    let max_abs =
        problem.returns.iter().zip(q).filter(|(_, q)| **q > 0.0).fold(0.0f64, |m, (r, _)| m.max(r.abs()));
    let returns_equal = !(scale > 1e-14 * max_abs) || scale == 0.0;

    let mean: Vec<f64> =
        (0..d).map(|j| problem.features.col(j).iter().zip(q).map(|(f, q)| f * q).sum()).collect();
    // The centred, √q-scaled features a sample per padded row, whose Gram
    // matrix is `C`.
    let stride = d.next_multiple_of(crate::core::kernels::LANES);
    let mut centred = vec![0.0; n * stride];
    let sqrt_q: Vec<f64> = q.iter().map(|q| q.sqrt()).collect();
    for (j, (col, m)) in problem.features.col_iter().zip(&mean).enumerate() {
        for ((row, f), sq) in centred.chunks_exact_mut(stride).zip(col.iter()).zip(&sqrt_q) {
            row[j] = sq * (f - m);
        }
    }
    let cov = crate::core::linalg::gram_of_rows(&centred, stride, d);
    let (whitener, target) = whiten(cov.as_ref(), &mean, &problem.target)?;
    let r = whitener.ncols();
    let target_is_mean = target.iter().all(|t| t.abs() <= 1e-12);
    let support = q.iter().filter(|q| **q > 0.0).count();
    if target_is_mean && (returns_equal || r + 1 >= support) {
        return Ok(Prepared::Degenerate);
    }
    // Equal returns but a target away from the base mean: every p that
    // meets the features has the same value, and the dual on unit returns
    // scale picks the one closest to q, the bound inactive (η at its floor)
    // when that one lies within ε; a target no p within ε meets makes the
    // solver report that it did not converge.
    let scale = if returns_equal { 1.0 } else { scale };
    // Reduced features (Φ − 1μᵀ) W; the centred matrix is √q-scaled, so
    // undo that row scale where q > 0 (rows with q = 0 carry no weight but
    // still need their features for the weights they get: recompute them).
    let mut shifted = problem.features.clone();
    for j in 0..d {
        for x in shifted.col_mut(j).iter_mut() {
            *x -= mean[j];
        }
    }
    let mut reduced = Mat::<f64>::zeros(n, r);
    reduce(&shifted, &whitener, &mut reduced, exec);
    let returns: Vec<f64> = problem.returns.iter().map(|x| (x - offset) / scale).collect();
    let dual = RepsDual::new(returns, reduced, q, target, problem.epsilon);
    Ok(Prepared::Proper(Box::new(Normalised { offset, scale, whitener, cov, dual })))
}

/// The reduced features `(Φ − 1μᵀ) W` into `reduced` (`N × r`), `shifted`
/// the centred features `Φ − 1μᵀ` and `W` the whitener (`d × r`).
///
/// Each entry is summed from zero in order of the features, a product and
/// then a sum per term, the samples in the lanes: the same bits at any
/// vector width, for any blocks of samples or columns. A block of
/// [`PRODUCT_ROWS`] samples and [`PRODUCT_COLUMNS`] columns of `W` keeps
/// its sums in registers. Terms past a block's last nonzero row of `W` are
/// left out: `W` from a Cholesky factor is triangular, and a zero term
/// leaves a sum as it is (a sum that starts at `+0` is never `−0`, and the
/// features are finite). The samples split into tasks of `exec` that each
/// write their rows of `reduced`, which changes no bits either.
fn reduce(shifted: &Mat<f64>, whitener: &Mat<f64>, reduced: &mut Mat<f64>, exec: &dyn Executor) {
    const C: usize = PRODUCT_COLUMNS;
    let (n, d, r) = (shifted.nrows(), whitener.nrows(), whitener.ncols());
    if n == 0 || r == 0 {
        return;
    }
    // Per block of columns of `W`: its rows, zero past the block, and how
    // many lead to its last nonzero one.
    let blocks: Vec<(Vec<[f64; C]>, usize)> = (0..r)
        .step_by(C)
        .map(|c0| {
            let width = (r - c0).min(C);
            let w: Vec<[f64; C]> = (0..d)
                .map(|j| std::array::from_fn(|c| if c < width { whitener[(j, c0 + c)] } else { 0.0 }))
                .collect();
            let used = w.iter().rposition(|row| row.iter().any(|x| *x != 0.0)).map_or(0, |j| j + 1);
            (w, used)
        })
        .collect();
    let columns: Vec<&[f64]> = (0..d).map(|j| shifted.col_as_slice(j)).collect();
    // Rows per task: a multiple of the block, about `PRODUCT_WORK` terms each.
    let count = (n * d * r).div_ceil(PRODUCT_WORK).clamp(1, n.div_ceil(PRODUCT_ROWS));
    let per = n.div_ceil(count).next_multiple_of(PRODUCT_ROWS);
    // Each task's rows of every column of `reduced`.
    let mut parts: Vec<(usize, Vec<&mut [f64]>)> =
        (0..n).step_by(per).map(|lo| (lo, Vec::with_capacity(r))).collect();
    for col in reduced.col_iter_mut() {
        let mut rest = col.try_as_col_major_mut().expect("an owned matrix is column-major").as_slice_mut();
        for (lo, out) in &mut parts {
            let (head, tail) = rest.split_at_mut(per.min(n - *lo));
            out.push(head);
            rest = tail;
        }
    }
    struct Kernel<'a, 'b> {
        blocks: &'a [(Vec<[f64; C]>, usize)],
        columns: &'a [&'a [f64]],
        lo: usize,
        out: &'a mut [&'b mut [f64]],
    }
    impl pulp::WithSimd for Kernel<'_, '_> {
        type Output = ();
        #[inline(always)]
        fn with_simd<S: pulp::Simd>(self, _: S) {
            const R: usize = PRODUCT_ROWS;
            let Self { blocks, columns, lo, out } = self;
            let len = out.first().map_or(0, |c| c.len());
            for (b, (w, used)) in blocks.iter().enumerate() {
                let c0 = b * C;
                let width = (out.len() - c0).min(C);
                for i0 in (0..len).step_by(R) {
                    let rows = (len - i0).min(R);
                    let mut acc = [[0.0; R]; C];
                    for (col, w) in columns.iter().zip(&w[..*used]) {
                        let col = &col[lo + i0..lo + i0 + rows];
                        let x: [f64; R] = match <&[f64; R]>::try_from(col) {
                            Ok(x) => *x,
                            Err(_) => std::array::from_fn(|l| col.get(l).copied().unwrap_or(0.0)),
                        };
                        for (a, &w) in acc.iter_mut().zip(w) {
                            for (o, x) in a.iter_mut().zip(&x) {
                                *o += x * w;
                            }
                        }
                    }
                    for (a, o) in acc.iter().zip(out[c0..c0 + width].iter_mut()) {
                        o[i0..i0 + rows].copy_from_slice(&a[..rows]);
                    }
                }
            }
        }
    }
    let (blocks, columns) = (&blocks[..], &columns[..]);
    let tasks: Vec<Box<dyn FnOnce() + Send + '_>> = parts
        .into_iter()
        .map(|(lo, mut out)| {
            Box::new(move || {
                crate::core::kernels::vectorised(
                    pulp::Arch::new(),
                    Kernel { blocks, columns, lo, out: &mut out },
                )
            }) as Box<dyn FnOnce() + Send + '_>
        })
        .collect();
    exec.run(tasks);
}

/// Samples of a block of the reduced features' product (a vector of
/// eight; wider blocks spill their sums out of the registers).
const PRODUCT_ROWS: usize = 8;

/// Columns of the whitener of a block of the reduced features' product.
const PRODUCT_COLUMNS: usize = 4;

/// Terms (samples × features × columns) per task of the reduced features'
/// product, about 8 µs of work: the README preset's 400 samples make two.
const PRODUCT_WORK: usize = 1 << 17;

/// The whitener `W` (`d × r`) of a feature covariance `C` and the reduced
/// target `Wᵀ(φ̂ − μ)`; see [`normalise`].
///
/// Fast path: drop columns of zero variance, and if the rest has a Cholesky
/// factor `L` with `min L_jj² > 1e-10 max C_jj`, take `W = L⁻ᵀ` on those
/// columns. Otherwise (collinear columns) the eigendecomposition keeps the
/// directions with eigenvalues above `1e-10 λ_max`. Either way the target
/// must lie in `μ + span`, else [`RepsError::InfeasibleTarget`].
fn whiten(cov: MatRef<'_, f64>, mean: &[f64], target: &[f64]) -> Result<(Mat<f64>, Vec<f64>), RepsError> {
    use crate::core::linalg::{cholesky, lower_inverse};
    let d = cov.nrows();
    let diff: Vec<f64> = target.iter().zip(mean).map(|(t, m)| t - m).collect();
    let tolerance = |j: usize| 1e-8 * (1.0 + target[j].abs().max(mean[j].abs()));
    let max_var = (0..d).map(|j| cov[(j, j)]).fold(0.0f64, f64::max);
    let varying: Vec<usize> =
        (0..d).filter(|&j| cov[(j, j)] > 1e-20 * max_var && cov[(j, j)] > 0.0).collect();
    let sub = Mat::from_fn(varying.len(), varying.len(), |a, b| cov[(varying[a], varying[b])]);
    if let Some(l) = cholesky(sub.as_ref()) {
        let min_pivot = (0..varying.len()).map(|a| l[(a, a)] * l[(a, a)]).fold(f64::INFINITY, f64::min);
        if varying.is_empty() || min_pivot > 1e-10 * max_var {
            if let Some(j) = (0..d).find(|j| !varying.contains(j) && diff[*j].abs() > tolerance(*j)) {
                return Err(RepsError::InfeasibleTarget { feature: j, value: mean[j], target: target[j] });
            }
            let li = lower_inverse(l.as_ref());
            let r = varying.len();
            let mut whitener = Mat::zeros(d, r);
            for (a, &j) in varying.iter().enumerate() {
                for c in 0..r {
                    whitener[(j, c)] = li[(c, a)];
                }
            }
            let reduced = (0..r).map(|c| (0..=c).map(|a| li[(c, a)] * diff[varying[a]]).sum()).collect();
            return Ok((whitener, reduced));
        }
    }
    let (values, basis) = crate::core::linalg::symmetric_eigen(cov).ok_or(RepsError::Eigendecomposition)?;
    let lambda_max = values.iter().copied().fold(0.0f64, f64::max);
    let kept: Vec<usize> = (0..d).filter(|&k| values[k] > 1e-10 * lambda_max && values[k] > 0.0).collect();
    let coords: Vec<f64> =
        kept.iter().map(|&k| (0..d).map(|j| basis[(j, k)] * diff[j]).sum::<f64>()).collect();
    let mut worst = (0, 0.0f64);
    for j in 0..d {
        let projected: f64 = kept.iter().zip(&coords).map(|(&k, c)| basis[(j, k)] * c).sum();
        let excess = (diff[j] - projected).abs() / tolerance(j);
        if excess > 1.0 && excess > worst.1 {
            worst = (j, excess);
        }
    }
    if worst.1 > 0.0 {
        let j = worst.0;
        return Err(RepsError::InfeasibleTarget { feature: j, value: mean[j], target: target[j] });
    }
    let whitener = Mat::from_fn(d, kept.len(), |j, c| basis[(j, kept[c])] / values[kept[c]].sqrt());
    let reduced = kept.iter().zip(&coords).map(|(&k, c)| c / values[k].sqrt()).collect();
    Ok((whitener, reduced))
}

/// The solution when all returns are equal: `p = q`, θ = 0, η = 0.
pub(crate) fn degenerate_solution(problem: &RepsProblem) -> RepsSolution {
    let weights = problem.base.clone();
    RepsSolution {
        eta: 0.0,
        theta: vec![0.0; problem.n_features()],
        kl: 0.0,
        feature_error: problem.feature_error(&weights),
        weights,
        kl_bound_active: false,
        dual_value: problem.returns.iter().zip(&problem.base).map(|(r, q)| r * q).sum(),
        iterations: 0,
        evaluations: Evaluations::default(),
    }
}

impl Normalised {
    /// `start` in these coordinates: `η/σ` (at least `eta_min`) and the
    /// reduced `θ̃ = Wᵀ C θ / σ`, the one whose `σ W θ̃` is nearest θ in
    /// the metric of `C` (exactly θ when θ is in the span `W` maps to, as
    /// a solution's is); `None` when `start` has another number of
    /// features or maps to a value that is not finite.
    pub(crate) fn start(&self, start: &DualStart, eta_min: f64) -> Option<Vec<f64>> {
        let (d, r) = (self.whitener.nrows(), self.whitener.ncols());
        if start.theta.len() != d {
            return None;
        }
        let c_theta: Vec<f64> =
            (0..d).map(|i| (0..d).map(|j| self.cov[(i, j)] * start.theta[j]).sum::<f64>()).collect();
        let mut x = Vec::with_capacity(1 + r);
        x.push((start.eta / self.scale).max(eta_min));
        x.extend(
            (0..r).map(|c| (0..d).map(|j| self.whitener[(j, c)] * c_theta[j]).sum::<f64>() / self.scale),
        );
        x.iter().all(|v| v.is_finite()).then_some(x)
    }

    /// Maps a normalised `(η', θ')` back and computes weights and diagnostics
    /// in the original problem.
    pub(crate) fn finish(
        &self,
        problem: &RepsProblem,
        eta_n: f64,
        theta_n: &[f64],
        active: bool,
        iterations: usize,
        evaluations: Evaluations,
    ) -> RepsSolution {
        let mut x = Vec::with_capacity(1 + theta_n.len());
        x.push(eta_n);
        x.extend_from_slice(theta_n);
        let eval = self.dual.evaluate(&x, 0);
        let weights = eval.weights;
        let theta = (0..problem.n_features())
            .map(|j| self.scale * (0..theta_n.len()).map(|c| self.whitener[(j, c)] * theta_n[c]).sum::<f64>())
            .collect();
        RepsSolution {
            eta: if active { self.scale * eta_n } else { 0.0 },
            theta,
            // KL(p‖q) does not change with the normalisation of the returns.
            kl: eval.kl,
            feature_error: problem.feature_error(&weights),
            weights,
            kl_bound_active: active,
            dual_value: self.scale * eval.value + self.offset,
            iterations,
            evaluations,
        }
    }
}

#[cfg(test)]
mod tests;
