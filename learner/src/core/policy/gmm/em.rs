//! The thesis' weighted EM: its hyperparameters, the fit (run by the
//! kernels of [`batched`](super::batched)) and the plain E- and M-steps,
//! sample by sample, that the kernels are tested against.

use curio_proto::Stream;
use faer::MatRef;
#[cfg(test)]
use faer::linalg::matmul::matmul;
#[cfg(test)]
use faer::linalg::triangular_solve::solve_lower_triangular_in_place;
#[cfg(test)]
use faer::{Accum, Mat, Par};

#[cfg(test)]
use super::super::LOG_TAU;
use super::super::PolicyError;
use super::Gmm;
use crate::core::exec::Sequential;
#[cfg(test)]
use crate::core::linalg::{cholesky, cholesky_log_det, lower_inverse};

/// Hyperparameters of the weighted EM fit.
#[derive(Clone, Debug, PartialEq)]
pub struct GmmParams {
    pub(super) n_components: usize,
    pub(super) n_iterations: usize,
    pub(super) covariance_regulariser: f64,
}

impl GmmParams {
    /// `k` components, 10 EM iterations (the thesis' setting) and
    /// covariance regulariser `1e-6`.
    ///
    /// # Errors
    /// If `k == 0`.
    pub fn new(n_components: usize) -> Result<Self, PolicyError> {
        if n_components == 0 {
            return Err(PolicyError::Param { name: "components", reason: "must be at least 1" });
        }
        Ok(Self { n_components, n_iterations: 10, covariance_regulariser: 1e-6 })
    }

    /// Number of EM iterations (at least 1).
    ///
    /// # Errors
    /// If `n == 0`.
    pub fn iterations(mut self, n: usize) -> Result<Self, PolicyError> {
        if n == 0 {
            return Err(PolicyError::Param { name: "em_iterations", reason: "must be at least 1" });
        }
        self.n_iterations = n;
        Ok(self)
    }

    /// The regulariser `λ > 0` of every component covariance (see [`fit`](Self::fit)).
    ///
    /// # Errors
    /// If `λ` is not finite and positive.
    pub fn covariance_regulariser(mut self, lambda: f64) -> Result<Self, PolicyError> {
        if !(lambda.is_finite() && lambda > 0.0) {
            return Err(PolicyError::Param {
                name: "covariance_regulariser",
                reason: "must be finite and > 0",
            });
        }
        self.covariance_regulariser = lambda;
        Ok(self)
    }

    /// Weighted EM on the rows of `data` (`N × D`) with sample weights `w`
    /// (normalised to sum 1 here).
    ///
    /// Initialisation: `k` centres by weighted k-means++ seeding drawn from
    /// `stream`, every covariance the weighted data covariance, equal mixing
    /// weights. Each iteration is an E-step (responsibilities `r_ik` in the
    /// log domain) and an M-step with `N_k = Σ_i w_i r_ik`:
    ///
    /// ```text
    /// π_k = N_k,  μ_k = Σ_i w_i r_ik x_i / N_k,
    /// Σ_k = (Σ_i w_i r_ik (x_i − μ_k)(x_i − μ_k)ᵀ + λ I) / N_k
    /// ```
    ///
    /// This is EM for the penalised objective
    /// `Σ_i w_i log p(x_i) − (λ/2) Σ_k tr(Σ_k⁻¹)` (a MAP estimate), which
    /// therefore never decreases; it is reported after the initialisation and
    /// after every iteration in [`GmmFit::objective`]. A component whose
    /// weight `N_k` falls below `1e-12` is removed.
    ///
    /// The updates run as [`batched`](super::batched) describes: a few large
    /// matrix products per component. A sample–component pair whose weight
    /// `w_i r_ik` is below `10⁻¹² N_k` is left out of the M-step (it moves
    /// no moment by more than `N · 10⁻¹²` relative), and a log-domain term
    /// more than 40 below a sample's largest is not exponentiated (it is
    /// below a fiftieth of the rounding of their sum).
    ///
    /// # Errors
    /// Shapes, weights, non-finite data, or a covariance that is not
    /// positive definite (increase the regulariser).
    pub fn fit(
        &self,
        data: MatRef<'_, f64>,
        weights: &[f64],
        stream: &mut Stream,
    ) -> Result<GmmFit, PolicyError> {
        self.fit_with(data, weights, stream, &Sequential)
    }

    /// The model of [`fit`](Self::fit), bit for bit, without the objective:
    /// what a learner step needs (see [`fit_model_with`](Self::fit_model_with)).
    ///
    /// # Errors
    /// As [`fit`](Self::fit).
    pub fn fit_model(
        &self,
        data: MatRef<'_, f64>,
        weights: &[f64],
        stream: &mut Stream,
    ) -> Result<Gmm, PolicyError> {
        self.fit_model_with(data, weights, stream, &Sequential)
    }
}

#[cfg(test)]
fn weighted_scatter(xt: MatRef<'_, f64>, w: &[f64], mean: &[f64], lambda: f64) -> Mat<f64> {
    let (dim, n) = (xt.nrows(), xt.ncols());
    let b = Mat::from_fn(dim, n, |j, i| w[i].sqrt() * (xt[(j, i)] - mean[j]));
    let mut s = Mat::zeros(dim, dim);
    matmul(&mut s, Accum::Replace, b.as_ref(), b.transpose(), 1.0, Par::Seq);
    for j in 0..dim {
        s[(j, j)] += lambda;
    }
    s
}

/// The plain E-step, a reference for the kernels: responsibilities
/// (`k × N`) and the penalised objective of `model`, sample by sample.
#[cfg(test)]
pub(super) fn e_step(model: &Gmm, xt: MatRef<'_, f64>, w: &[f64], lambda: f64) -> (f64, Mat<f64>) {
    let (dim, n) = (xt.nrows(), xt.ncols());
    let k = model.weights.len();
    let mut logr = Mat::zeros(k, n);
    let mut penalty = 0.0;
    for c in 0..k {
        let l = &model.chols[c];
        let mut z = Mat::from_fn(dim, n, |j, i| xt[(j, i)] - model.means[c][j]);
        solve_lower_triangular_in_place(l.as_ref(), z.as_mut(), Par::Seq);
        let base =
            libm::log(model.weights[c]) - 0.5 * cholesky_log_det(l.as_ref()) - 0.5 * dim as f64 * LOG_TAU;
        for i in 0..n {
            let q: f64 = z.col(i).iter().map(|v| v * v).sum();
            logr[(c, i)] = base - 0.5 * q;
        }
        let li = lower_inverse(l.as_ref());
        penalty += li.col_iter().map(|col| col.iter().map(|v| v * v).sum::<f64>()).sum::<f64>();
    }
    let mut loglik = 0.0;
    for i in 0..n {
        let m = (0..k).map(|c| logr[(c, i)]).fold(f64::NEG_INFINITY, f64::max);
        let s: f64 = (0..k).map(|c| libm::exp(logr[(c, i)] - m)).sum();
        let lse = m + libm::log(s);
        if w[i] > 0.0 {
            loglik += w[i] * lse;
        }
        for c in 0..k {
            logr[(c, i)] = libm::exp(logr[(c, i)] - lse);
        }
    }
    (loglik - 0.5 * lambda * penalty, logr)
}

/// The plain M-step, a reference for the kernels.
#[cfg(test)]
pub(super) fn m_step(
    xt: MatRef<'_, f64>,
    w: &[f64],
    resp: &Mat<f64>,
    lambda: f64,
) -> Result<Gmm, PolicyError> {
    let (dim, n) = (xt.nrows(), xt.ncols());
    let mut model = Gmm { weights: Vec::new(), means: Vec::new(), covs: Vec::new(), chols: Vec::new() };
    for c in 0..resp.nrows() {
        let wr: Vec<f64> = (0..n).map(|i| w[i] * resp[(c, i)]).collect();
        let nk: f64 = wr.iter().sum();
        if !(nk > 1e-12) {
            continue;
        }
        let mean: Vec<f64> = (0..dim).map(|j| (0..n).map(|i| wr[i] * xt[(j, i)]).sum::<f64>() / nk).collect();
        let mut cov = weighted_scatter(xt, &wr, &mean, lambda);
        for a in 0..dim {
            for b in 0..dim {
                cov[(a, b)] /= nk;
            }
        }
        let chol = cholesky(cov.as_ref()).ok_or(PolicyError::NotPositiveDefinite("mixture component"))?;
        model.weights.push(nk);
        model.means.push(mean);
        model.covs.push(cov);
        model.chols.push(chol);
    }
    let total: f64 = model.weights.iter().sum();
    model.weights.iter_mut().for_each(|p| *p /= total);
    Ok(model)
}

/// The result of [`GmmParams::fit`].
#[derive(Clone, Debug)]
pub struct GmmFit {
    /// The fitted mixture.
    pub model: Gmm,
    /// The penalised weighted log-likelihood after the initialisation and
    /// after each iteration (non-decreasing).
    pub objective: Vec<f64>,
}

#[cfg(test)]
mod tests {
    use curio_proto::Stream;
    use faer::Mat;

    use super::super::stream;
    use super::*;

    /// Samples from a 2-D two-component mixture with weights 0.3 / 0.7.
    fn two_blobs(n: usize, s: &mut Stream) -> Mat<f64> {
        let mut m = Mat::zeros(n, 2);
        for i in 0..n {
            let (cx, cy, sd) = if s.uniform() < 0.3 { (-3.0, 0.0, 0.5) } else { (2.0, 1.0, 0.8) };
            m[(i, 0)] = cx + sd * s.standard_normal();
            m[(i, 1)] = cy + sd * s.standard_normal();
        }
        m
    }

    #[test]
    fn recovers_a_known_two_component_mixture() {
        let mut s = stream(0);
        let data = two_blobs(4000, &mut s);
        let fit = GmmParams::new(2)
            .unwrap()
            .iterations(30)
            .unwrap()
            .fit(data.as_ref(), &vec![1.0; 4000], &mut stream(1))
            .unwrap();
        let m = &fit.model;
        let (a, b) = if m.means()[0][0] < m.means()[1][0] { (0, 1) } else { (1, 0) };
        // Standard errors: weight sqrt(.21/4000) = 0.007, means sd/sqrt(n_k) < 0.02.
        assert!((m.weights()[a] - 0.3).abs() < 0.03, "{:?}", m.weights());
        assert!((m.means()[a][0] + 3.0).abs() < 0.06 && m.means()[a][1].abs() < 0.06);
        assert!((m.means()[b][0] - 2.0).abs() < 0.06 && (m.means()[b][1] - 1.0).abs() < 0.06);
        assert!((m.covariances()[a][(0, 0)] - 0.25).abs() < 0.03);
        assert!((m.covariances()[b][(1, 1)] - 0.64).abs() < 0.06);
    }

    #[test]
    fn em_objective_never_decreases() {
        for seed in 0..8 {
            let mut s = stream(100 + seed);
            let n = 300;
            let data = Mat::from_fn(n, 4, |i, j| {
                let x = s.standard_normal();
                if i % 3 == 0 { x + j as f64 } else { 0.3 * x - j as f64 }
            });
            let weights: Vec<f64> = (0..n).map(|_| s.uniform()).collect();
            let fit = GmmParams::new(5)
                .unwrap()
                .iterations(25)
                .unwrap()
                .fit(data.as_ref(), &weights, &mut s)
                .unwrap();
            for pair in fit.objective.windows(2) {
                assert!(pair[1] >= pair[0] - 1e-10 * pair[0].abs(), "seed {seed}: {:?}", fit.objective);
            }
            assert!(fit.objective.last().unwrap() > fit.objective.first().unwrap());
        }
    }

    #[test]
    fn same_stream_same_fit_and_weights_matter() {
        let data = two_blobs(500, &mut stream(7));
        let w: Vec<f64> = (0..500).map(|i| if data[(i, 0)] < 0.0 { 1.0 } else { 1e-3 }).collect();
        let p = GmmParams::new(3).unwrap();
        let a = p.fit(data.as_ref(), &w, &mut stream(8)).unwrap();
        let b = p.fit(data.as_ref(), &w, &mut stream(8)).unwrap();
        assert_eq!(a.model, b.model);
        // Nearly all weight on the left blob.
        let mass_left: f64 =
            a.model.weights().iter().zip(a.model.means()).filter(|(_, m)| m[0] < 0.0).map(|(w, _)| w).sum();
        assert!(mass_left > 0.95);
    }
}
