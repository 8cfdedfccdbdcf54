//! The REPS dual `g(η, θ)` with its gradient and Hessian (design §2).

use std::cell::Cell;

use faer::Mat;

use crate::core::linalg::gram;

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
    /// `N × d`, column-major.
    features: Mat<f64>,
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
        Self { returns, features, log_base, target, epsilon, counters: Default::default() }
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
        // δ = R − Φθ, column by column (contiguous, vectorises).
        let mut delta = self.returns.clone();
        for (j, &t) in theta.iter().enumerate() {
            if t != 0.0 {
                for (di, f) in delta.iter_mut().zip(self.features.col(j).iter()) {
                    *di -= t * f;
                }
            }
        }
        // a_i = log q_i + δ_i/η; log Z = m + log Σ exp(a_i − m).
        let inv_eta = 1.0 / eta;
        let mut w: Vec<f64> = delta.iter().zip(&self.log_base).map(|(d, lq)| lq + d * inv_eta).collect();
        let m = w.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let mut sum = 0.0;
        for wi in &mut w {
            *wi = libm::exp(*wi - m);
            sum += *wi;
        }
        let log_z = m + libm::log(sum);
        let theta_phi: f64 = theta.iter().zip(&self.target).map(|(t, f)| t * f).sum();
        let value = eta * self.epsilon + theta_phi + eta * log_z;
        let inv_sum = 1.0 / sum;
        for wi in &mut w {
            *wi *= inv_sum;
        }
        let p = w;
        let mean_delta: f64 = p.iter().zip(&delta).map(|(p, d)| p * d).sum();
        let kl = (mean_delta * inv_eta - log_z).max(0.0);
        let mut gradient = Vec::new();
        let mut mean_phi = Vec::new();
        if order >= 1 {
            mean_phi =
                (0..d).map(|j| p.iter().zip(self.features.col(j).iter()).map(|(p, f)| p * f).sum()).collect();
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
            self.fill_hessian(&mut eval);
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
        // Centred, √p-scaled columns [δ, φ_1..φ_d]; BᵀB = Cov_p.
        let sqrt_p: Vec<f64> = eval.weights.iter().map(|p| p.sqrt()).collect();
        let mut b = Mat::zeros(n, 1 + d);
        for ((o, sp), dl) in b.col_mut(0).iter_mut().zip(&sqrt_p).zip(&eval.delta) {
            *o = sp * (dl - eval.mean_delta);
        }
        for j in 0..d {
            let mj = eval.mean_phi[j];
            for ((o, sp), f) in b.col_mut(1 + j).iter_mut().zip(&sqrt_p).zip(self.features.col(j).iter()) {
                *o = sp * (f - mj);
            }
        }
        let c = gram(b.as_ref());
        eval.hessian = Mat::from_fn(1 + d, 1 + d, |i, j| {
            let s = match (i == 0, j == 0) {
                (true, true) => inv_eta * inv_eta * inv_eta,
                (true, false) | (false, true) => inv_eta * inv_eta,
                (false, false) => inv_eta,
            };
            s * c[(i, j)]
        });
    }
}
