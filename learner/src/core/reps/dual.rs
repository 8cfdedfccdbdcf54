//! The REPS dual `g(η, θ)` with its gradient and Hessian (design §2).

use std::cell::Cell;

use faer::Mat;

use crate::core::exec::{Executor, Sequential, map, map_mut};
use crate::core::kernels::{LANES, vectorised, weighted_rows};
use crate::core::linalg::gram_of_rows;

/// The REPS dual over `x = (η, θ_1, …, θ_d)`:
///
/// ```text
/// g(η, θ) = η ε + θᵀφ̂ + η log Σ_i q_i exp(δ_i/η),   δ_i = R_i − θᵀφ_i   (eqs. 3.4–3.8)
/// ∂g/∂θ   = φ̂ − E_p[φ]
/// ∂g/∂η   = ε + log Σ_i q_i exp(δ_i/η) − E_p[δ]/η  = ε − KL(p‖q)
/// ∂²g/∂θ² = Cov_p(φ)/η,  ∂²g/∂η² = Var_p(δ)/η³,  ∂²g/∂η∂θ = Cov_p(φ, δ)/η²
/// ```
///
/// with `p_i = q_i exp(δ_i/η) / Σ_j q_j exp(δ_j/η)`. The log-sum-exp is taken
/// with the max shift, so no exponential overflows for any `η > 0`; `q_i = 0`
/// is allowed (that sample gets weight 0). `g` is convex on `η > 0`; for
/// `η ≤ 0` the cost is `+∞` and the derivatives are zero.
#[derive(Debug)]
pub struct RepsDual {
    returns: Vec<f64>,
    /// `N × d`, column-major, and the same row-major (a sample's
    /// features side by side, padded with zeros to a multiple of
    /// [`LANES`], for `Φᵀp`).
    features: Mat<f64>,
    rows: Vec<f64>,
    log_base: Vec<f64>,
    target: Vec<f64>,
    epsilon: f64,
    counters: [Cell<usize>; 3],
}

/// Everything one evaluation of the dual yields.
#[derive(Clone, Debug)]
pub struct DualEvaluation {
    /// `g(x)`.
    pub value: f64,
    /// `∇g(x)` (empty if not requested).
    pub gradient: Vec<f64>,
    /// `∇²g(x)` (`0 × 0` if not requested).
    pub hessian: Mat<f64>,
    /// The weights `p` at `x`.
    pub weights: Vec<f64>,
    /// `KL(p‖q)`.
    pub kl: f64,
    eta: f64,
    delta: Vec<f64>,
    mean_delta: f64,
    mean_phi: Vec<f64>,
}

impl RepsDual {
    /// A dual from returns, features (`N × d`), base distribution (normalised,
    /// non-negative), feature target and bound. Inputs are taken as valid:
    /// [`RepsProblem`](super::RepsProblem) validates what users pass.
    #[must_use]
    pub fn new(returns: Vec<f64>, features: Mat<f64>, base: &[f64], target: Vec<f64>, epsilon: f64) -> Self {
        let log_base =
            base.iter().map(|q| if *q > 0.0 { libm::log(*q) } else { f64::NEG_INFINITY }).collect();
        let stride = features.ncols().next_multiple_of(LANES);
        let mut rows = vec![0.0; features.nrows() * stride];
        // (No features, no rows.)
        for (i, row) in rows.chunks_exact_mut(stride.max(1)).enumerate() {
            row.iter_mut().zip(features.row(i).iter()).for_each(|(r, f)| *r = *f);
        }
        Self { returns, features, rows, log_base, target, epsilon, counters: Default::default() }
    }

    /// Number of parameters, `1 + d`.
    #[must_use]
    pub fn n_params(&self) -> usize {
        1 + self.features.ncols()
    }

    /// The returns `R`.
    #[must_use]
    pub fn returns(&self) -> &[f64] {
        &self.returns
    }

    /// The feature matrix `Φ` (`N × d`).
    #[must_use]
    pub fn features(&self) -> faer::MatRef<'_, f64> {
        self.features.as_ref()
    }

    /// The feature target `φ̂`.
    #[must_use]
    pub fn target(&self) -> &[f64] {
        &self.target
    }

    /// The bound ε.
    #[must_use]
    pub fn epsilon(&self) -> f64 {
        self.epsilon
    }

    /// Evaluations so far, by derivative order.
    #[must_use]
    pub fn evaluations(&self) -> super::Evaluations {
        super::Evaluations {
            cost: self.counters[0].get(),
            gradient: self.counters[1].get(),
            hessian: self.counters[2].get(),
        }
    }

    fn bump(&self, order: usize) {
        for c in &self.counters[..=order] {
            c.set(c.get() + 1);
        }
    }

    /// Evaluates the dual at `x` up to derivative `order` (0, 1 or 2) in one
    /// pass over the samples.
    #[must_use]
    pub fn evaluate(&self, x: &[f64], order: usize) -> DualEvaluation {
        self.evaluate_with(x, order, &Sequential)
    }

    /// [`evaluate`](Self::evaluate) with the sample blocks (see
    /// [`sample_blocks`]) run as tasks of `exec`: the same bits whatever
    /// executor runs them.
    ///
    /// Each block `b` shifts its log-sum-exp by its own maximum `m_b` and
    /// returns `s_b = Σ_i exp(a_i − m_b)`, `Σ_i exp(a_i − m_b) δ_i` and
    /// `Σ_i exp(a_i − m_b) φ_i` over its samples, `a_i = log q_i + δ_i/η`;
    /// they are combined in block order with the factors `exp(m_b − m)`,
    /// `m = max_b m_b`, which are at most 1, so nothing overflows.
    #[must_use]
    pub fn evaluate_with(&self, x: &[f64], order: usize, exec: &dyn Executor) -> DualEvaluation {
        let n = self.returns.len();
        let d = self.features.ncols();
        let eta = x[0];
        let theta = &x[1..];
        self.bump(order.min(1));
        if !(eta > 0.0) {
            return DualEvaluation {
                value: f64::INFINITY,
                gradient: vec![0.0; if order >= 1 { 1 + d } else { 0 }],
                hessian: Mat::zeros(if order >= 2 { 1 + d } else { 0 }, if order >= 2 { 1 + d } else { 0 }),
                weights: vec![0.0; n],
                kl: 0.0,
                eta,
                delta: Vec::new(),
                mean_delta: 0.0,
                mean_phi: Vec::new(),
            };
        }
        let inv_eta = 1.0 / eta;
        let bounds = sample_blocks(n, d);
        let mut delta = vec![0.0; n];
        let mut w = vec![0.0; n];
        let mut items = split_blocks(&bounds, &mut delta, &mut w);
        let (returns, features, rows, log_base) =
            (&self.returns[..], &self.features, &self.rows[..], &self.log_base[..]);
        let partials = map_mut(exec, &mut items, &|item| item.delta.len(), &|_, item| {
            block_partial(returns, (features, rows), log_base, item, theta, inv_eta, order >= 1)
        });
        drop(items);
        // Combine in block order.
        let m = partials.iter().map(|p| p.max).fold(f64::NEG_INFINITY, f64::max);
        let scales: Vec<f64> = partials
            .iter()
            .map(|p| if p.max == f64::NEG_INFINITY { 0.0 } else { libm::exp(p.max - m) })
            .collect();
        let mut sum = 0.0;
        let mut sum_delta = 0.0;
        let mut sum_phi = vec![0.0; if order >= 1 { d } else { 0 }];
        for (p, &c) in partials.iter().zip(&scales) {
            sum += c * p.sum;
            sum_delta += c * p.sum_delta;
            for (acc, v) in sum_phi.iter_mut().zip(&p.sum_phi) {
                *acc += c * v;
            }
        }
        let log_z = m + libm::log(sum);
        let theta_phi: f64 = theta.iter().zip(&self.target).map(|(t, f)| t * f).sum();
        let value = eta * self.epsilon + theta_phi + eta * log_z;
        let inv_sum = 1.0 / sum;
        for (&(lo, hi), &c) in bounds.iter().zip(&scales) {
            let f = c * inv_sum;
            w[lo..hi].iter_mut().for_each(|wi| *wi *= f);
        }
        let p = w;
        let mean_delta = sum_delta * inv_sum;
        let kl = (mean_delta * inv_eta - log_z).max(0.0);
        let mut gradient = Vec::new();
        let mut mean_phi = Vec::new();
        if order >= 1 {
            mean_phi = sum_phi.iter().map(|v| v * inv_sum).collect();
            gradient.reserve(1 + d);
            gradient.push(self.epsilon + log_z - mean_delta * inv_eta);
            gradient.extend(self.target.iter().zip(&mean_phi).map(|(t, m)| t - m));
        }
        let mut eval = DualEvaluation {
            value,
            gradient,
            hessian: Mat::zeros(0, 0),
            weights: p,
            kl,
            eta,
            delta,
            mean_delta,
            mean_phi,
        };
        if order >= 2 {
            self.fill_hessian_with(&mut eval, exec);
        }
        eval
    }
    /// `∂²g/∂η² = Var_p(δ)/η³` from an evaluation of order 0 or more, in
    /// `O(N)`: what a one-dimensional Newton step on η needs.
    #[must_use]
    pub fn eta_curvature(&self, eval: &DualEvaluation) -> f64 {
        let var: f64 = eval
            .weights
            .iter()
            .zip(&eval.delta)
            .map(|(p, d)| p * (d - eval.mean_delta) * (d - eval.mean_delta))
            .sum();
        var / (eval.eta * eval.eta * eval.eta)
    }

    /// Adds the Hessian to an evaluation of order 1 (without recomputing
    /// what it already holds), so a solver can ask for it only when it needs
    /// a Newton step.
    ///
    /// # Panics
    /// If `eval` is of order 0.
    pub fn fill_hessian(&self, eval: &mut DualEvaluation) {
        self.fill_hessian_with(eval, &Sequential);
    }

    /// [`fill_hessian`](Self::fill_hessian) with the sample blocks run as
    /// tasks of `exec`: each block's Gram matrix of its centred,
    /// `√p`-scaled columns, summed in block order.
    ///
    /// # Panics
    /// If `eval` is of order 0.
    pub fn fill_hessian_with(&self, eval: &mut DualEvaluation, exec: &dyn Executor) {
        let d = self.features.ncols();
        if eval.hessian.nrows() == 1 + d || !(eval.eta > 0.0) {
            if eval.hessian.nrows() != 1 + d {
                eval.hessian = Mat::zeros(1 + d, 1 + d);
            }
            return;
        }
        assert_eq!(eval.mean_phi.len(), d, "fill_hessian needs an evaluation of order 1");
        self.counters[2].set(self.counters[2].get() + 1);
        let n = self.returns.len();
        let inv_eta = 1.0 / eval.eta;
        let bounds = sample_blocks(n, d);
        let ev = &*eval;
        let rows = &self.rows;
        let (fstride, stride) = (d.next_multiple_of(LANES), (1 + d).next_multiple_of(LANES));
        let grams = map(exec, bounds.len(), &|b| {
            let (lo, hi) = bounds[b];
            // Centred, √p-scaled rows [δ, φ_1..φ_d], padded; BᵀB = Cov_p.
            let mut m = vec![0.0; (hi - lo) * stride];
            for (i, out) in (lo..hi).zip(m.chunks_exact_mut(stride)) {
                let sp = ev.weights[i].sqrt();
                out[0] = sp * (ev.delta[i] - ev.mean_delta);
                let phi = &rows[i * fstride..][..d];
                for ((o, f), mj) in out[1..=d].iter_mut().zip(phi).zip(&ev.mean_phi) {
                    *o = sp * (f - mj);
                }
            }
            gram_of_rows(&m, stride, 1 + d)
        });
        let mut c = Mat::<f64>::zeros(1 + d, 1 + d);
        for g in &grams {
            for j in 0..=d {
                for (acc, v) in c.col_as_slice_mut(j).iter_mut().zip(g.col_as_slice(j)) {
                    *acc += v;
                }
            }
        }
        let s0 = inv_eta * inv_eta * inv_eta;
        let s1 = inv_eta * inv_eta;
        for j in 0..=d {
            for (i, v) in c.col_as_slice_mut(j).iter_mut().enumerate() {
                *v *= match (i == 0, j == 0) {
                    (true, true) => s0,
                    (true, false) | (false, true) => s1,
                    (false, false) => inv_eta,
                };
            }
        }
        eval.hessian = c;
    }
}

/// Work (samples × `(1 + d)` columns) below which splitting the samples
/// does not pay for handing a block to another thread: a block of a dual
/// evaluation costs about 1 ns per unit, a task a few microseconds.
const BLOCK_WORK: usize = 4096;

/// The sample blocks `[lo, hi)` of an evaluation on `n` samples and `d`
/// features: `⌊n (1 + d) / BLOCK_WORK⌋` blocks (at least one) of nearly
/// equal size, fixed by the problem's size alone so that the partial sums,
/// combined in block order, are the same bits on any executor. The README
/// preset (400 samples, 25 features) has two.
#[must_use]
pub fn sample_blocks(n: usize, d: usize) -> Vec<(usize, usize)> {
    let count = (n.saturating_mul(1 + d) / BLOCK_WORK).clamp(1, n.max(1));
    (0..count).map(|b| (b * n / count, (b + 1) * n / count)).collect()
}

/// One block's share of an evaluation: its `δ` and unnormalised weights
/// `exp(a_i − m_b)` written in place, and its partial sums. Its loops are
/// compiled for the processor's vector instructions: each is elementwise,
/// a maximum, or sums whose lanes are fixed by the sample's index (the
/// exponential gives the scalar code's bits in every lane), so the bits
/// are the same on any.
fn block_partial(
    returns: &[f64],
    features: (&Mat<f64>, &[f64]),
    log_base: &[f64],
    item: &mut Block<'_>,
    theta: &[f64],
    inv_eta: f64,
    with_phi: bool,
) -> Partial {
    struct Kernel<'a, 'b, 'c> {
        returns: &'a [f64],
        features: (&'a Mat<f64>, &'a [f64]),
        log_base: &'a [f64],
        item: &'b mut Block<'c>,
        theta: &'a [f64],
        inv_eta: f64,
        with_phi: bool,
    }
    impl pulp::WithSimd for Kernel<'_, '_, '_> {
        type Output = Partial;
        #[inline(always)]
        fn with_simd<S: pulp::Simd>(self, _: S) -> Partial {
            block_partial_here(
                self.returns,
                self.features,
                self.log_base,
                self.item,
                self.theta,
                self.inv_eta,
                self.with_phi,
            )
        }
    }
    vectorised(pulp::Arch::new(), Kernel { returns, features, log_base, item, theta, inv_eta, with_phi })
}

#[inline(always)]
fn block_partial_here(
    returns: &[f64],
    (features, rows): (&Mat<f64>, &[f64]),
    log_base: &[f64],
    item: &mut Block<'_>,
    theta: &[f64],
    inv_eta: f64,
    with_phi: bool,
) -> Partial {
    let (lo, len) = (item.lo, item.delta.len());
    let delta = &mut *item.delta;
    let w = &mut *item.weights;
    // δ = R − Φθ, column by column (contiguous, vectorises; elementwise,
    // so the blocks do not change its bits).
    delta.copy_from_slice(&returns[lo..lo + len]);
    for (j, &t) in theta.iter().enumerate() {
        if t != 0.0 {
            let col = &features.col_as_slice(j)[lo..lo + len];
            for (di, f) in delta.iter_mut().zip(col) {
                *di -= t * f;
            }
        }
    }
    let mut max = f64::NEG_INFINITY;
    for ((wi, di), lq) in w.iter_mut().zip(delta.iter()).zip(&log_base[lo..lo + len]) {
        *wi = lq + di * inv_eta;
        max = max.max(*wi);
    }
    if max == f64::NEG_INFINITY {
        // Every sample of the block has q_i = 0: weight 0.
        w.iter_mut().for_each(|wi| *wi = 0.0);
        return Partial {
            max,
            sum: 0.0,
            sum_delta: 0.0,
            sum_phi: vec![0.0; if with_phi { theta.len() } else { 0 }],
        };
    }
    for wi in w.iter_mut() {
        *wi -= max;
    }
    crate::core::exp::exp_in_place(w);
    let sum = sum4(w.iter().copied());
    let sum_delta = sum4(w.iter().zip(delta.iter()).map(|(w, d)| w * d));
    let mut sum_phi = Vec::new();
    if with_phi {
        // Φ_bᵀ w, each entry summed in order of the samples, the features
        // side by side in the lanes (the same bits at any vector width),
        // up to four vectors of them in registers at a time.
        struct Kernel<'a> {
            rows: &'a [f64],
            w: &'a [f64],
            out: &'a mut [f64],
        }
        impl pulp::WithSimd for Kernel<'_> {
            type Output = ();
            #[inline(always)]
            fn with_simd<S: pulp::Simd>(self, _: S) {
                let stride = self.out.len();
                weighted_rows(self.rows.chunks_exact(stride), self.w, self.out);
            }
        }
        let d = theta.len();
        let stride = d.next_multiple_of(LANES);
        let mut out = vec![0.0; stride];
        if d > 0 {
            let rows = &rows[lo * stride..(lo + len) * stride];
            vectorised(pulp::Arch::new(), Kernel { rows, w, out: &mut out });
        }
        out.truncate(d);
        sum_phi = out;
    }
    Partial { max, sum, sum_delta, sum_phi }
}

/// A block's slices of the per-sample outputs.
struct Block<'a> {
    lo: usize,
    delta: &'a mut [f64],
    weights: &'a mut [f64],
}

/// Splits `delta` and `weights` at `bounds`.
fn split_blocks<'a>(
    bounds: &[(usize, usize)],
    delta: &'a mut [f64],
    weights: &'a mut [f64],
) -> Vec<Block<'a>> {
    let mut out = Vec::with_capacity(bounds.len());
    let (mut delta, mut weights) = (delta, weights);
    for &(lo, hi) in bounds {
        let (a, rest) = std::mem::take(&mut delta).split_at_mut(hi - lo);
        let (b, rest_w) = std::mem::take(&mut weights).split_at_mut(hi - lo);
        delta = rest;
        weights = rest_w;
        out.push(Block { lo, delta: a, weights: b });
    }
    out
}

/// A block's partial sums (see [`RepsDual::evaluate_with`]).
struct Partial {
    max: f64,
    sum: f64,
    sum_delta: f64,
    sum_phi: Vec<f64>,
}

/// `Σ x_i` with four interleaved accumulators (lanes `i mod 4`), added
/// `(s_0 + s_1) + (s_2 + s_3)` at the end: a fixed order that does not wait
/// on one addition per term.
#[inline(always)]
fn sum4(x: impl Iterator<Item = f64>) -> f64 {
    let mut s = [0.0; 4];
    for (i, v) in x.enumerate() {
        s[i & 3] += v;
    }
    (s[0] + s[1]) + (s[2] + s[3])
}
