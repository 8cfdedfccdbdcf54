//! The conditional policy `p(a|s)` of a joint mixture by Gaussian mixture
//! regression.

use curio_proto::{ConditionalGmmSnapshot, GmrComponent};
use faer::{Mat, MatRef};

use super::super::{LOG_TAU, PolicyError, check_finite};
use super::Gmm;
use super::mixture::checked_parts;
use crate::core::exec::{Executor, Sequential, map};
use crate::core::linalg::{
    cholesky, cholesky_jittered, cholesky_log_det, cholesky_solve, lower_inverse, to_row_major,
};

impl Gmm {
    /// The conditional `p(a|s)` where `s` is the first `context_dim`
    /// coordinates of `x` (Gaussian mixture regression):
    ///
    /// ```text
    /// p(a|s) = Σ_k β_k(s) N(a; μ_a,k + A_k (s − μ_s,k), Σ_aa,k − A_k Σ_sa,k),
    /// A_k = Σ_as,k Σ_ss,k⁻¹,   β_k(s) ∝ π_k N(s; μ_s,k, Σ_ss,k)
    /// ```
    ///
    /// # Errors
    /// If `context_dim` is not between 1 and `dim − 1`.
    pub fn conditional(&self, context_dim: usize) -> Result<ConditionalGmm, PolicyError> {
        self.conditional_with(context_dim, &Sequential)
    }

    /// [`conditional`](Self::conditional) with its components, which are
    /// independent, run as tasks of `exec` and collected in component
    /// order: the same bits whatever executor runs them.
    ///
    /// # Errors
    /// As [`conditional`](Self::conditional); the first failing component's
    /// error.
    pub fn conditional_with(
        &self,
        context_dim: usize,
        exec: &dyn Executor,
    ) -> Result<ConditionalGmm, PolicyError> {
        let dim = self.dim();
        if context_dim == 0 || context_dim >= dim {
            return Err(PolicyError::Param { name: "context_dim", reason: "must be in 1..dim" });
        }
        let parts = map(exec, self.n_components(), &|c| {
            gmr_part(self.weights[c], &self.means[c], self.covs[c].as_ref(), context_dim)
                .map(|(part, _)| part)
        });
        let parts = parts.into_iter().collect::<Result<Vec<_>, _>>()?;
        Ok(ConditionalGmm { context_dim, action_dim: dim - context_dim, parts })
    }
}

/// One component's term of the conditional (see [`Gmm::conditional`]) from
/// its weight (normalised), mean and joint covariance, and the jitter its
/// conditional covariance needed to factor (0 when none).
fn gmr_part(
    weight: f64,
    mean: &[f64],
    cov: MatRef<'_, f64>,
    ds: usize,
) -> Result<(GmrPart, f64), PolicyError> {
    let dim = mean.len();
    let da = dim - ds;
    // The covariance's columns side by side (`column(j)[i] = Σ_ij`), read
    // as slices below.
    let mut columns = vec![0.0; dim * dim];
    for (j, out) in columns.chunks_exact_mut(dim).enumerate() {
        out.iter_mut().zip(cov.col(j).iter()).for_each(|(o, x)| *o = *x);
    }
    let column = |j: usize| &columns[j * dim..(j + 1) * dim];
    let sss = Mat::from_fn(ds, ds, |i, j| column(j)[i]);
    let lss = cholesky(sss.as_ref()).ok_or(PolicyError::NotPositiveDefinite("context block"))?;
    // Aᵀ = Σ_ss⁻¹ Σ_sa, column by column; `a`'s row of A at `a · ds`.
    let mut by_rows = vec![0.0; da * ds];
    for (a, row) in by_rows.chunks_exact_mut(ds).enumerate() {
        row.copy_from_slice(&column(ds + a)[..ds]);
        cholesky_solve(lss.as_ref(), row);
    }
    let regression = Mat::from_fn(da, ds, |a, i| by_rows[a * ds + i]);
    // `Σ_aa − A Σ_sa`, each entry's sum in order of the context
    // coordinates, then every pair `(a, b)` and `(b, a)` off the diagonal
    // replaced by their mean, column `b` at `b · da`.
    let mut schur = vec![0.0; da * da];
    for (b, out) in schur.chunks_exact_mut(da).enumerate() {
        let col = column(ds + b);
        for (a, (o, row)) in out.iter_mut().zip(by_rows.chunks_exact(ds)).enumerate() {
            *o = col[ds + a] - (0..ds).map(|i| row[i] * col[i]).sum::<f64>();
        }
    }
    for a in 0..da {
        for b in 0..a {
            let avg = 0.5 * (schur[b * da + a] + schur[a * da + b]);
            schur[b * da + a] = avg;
            schur[a * da + b] = avg;
        }
    }
    let cond = MatRef::from_column_major_slice(&schur, da, da).to_owned();
    let (chol, jitter) =
        cholesky_jittered(cond.as_ref(), 1e-12).ok_or(PolicyError::NotPositiveDefinite("conditional"))?;
    let offset: Vec<f64> = by_rows
        .chunks_exact(ds)
        .enumerate()
        .map(|(a, row)| mean[ds + a] - (0..ds).map(|i| row[i] * mean[i]).sum::<f64>())
        .collect();
    let part = GmrPart {
        log_norm: libm::log(weight) - 0.5 * cholesky_log_det(lss.as_ref()) - 0.5 * ds as f64 * LOG_TAU,
        context_mean: mean[..ds].to_vec(),
        whitener: lower_inverse(lss.as_ref()),
        regression,
        offset,
        cov: cond,
        chol,
    };
    Ok((part, jitter))
}

impl ConditionalGmm {
    /// The conditional `p(a|s)` of the joint mixture with these weights,
    /// means and row-major covariances, as
    /// `Gmm::new(…)?.conditional_with(context_dim, exec)` gives it, bit for
    /// bit, without building the mixture: the joint Cholesky factors that
    /// [`Gmm::new`] computes only to check each covariance are not needed,
    /// as a covariance is positive definite when its context block and the
    /// conditional covariance (its Schur complement) are, and those are
    /// factored here anyway. Only where one of them does not factor without
    /// a jitter is the joint covariance factored, to decide as `Gmm::new`
    /// would: refused, or the jittered conditional of before. Each
    /// component is a task of `exec`.
    ///
    /// # Errors
    /// What [`Gmm::new`] reports for the parts (the error of the first
    /// failing component), or a `context_dim` outside `1..dim`.
    pub fn from_joint(
        weights: &[f64],
        means: &[Vec<f64>],
        covs: &[Vec<f64>],
        context_dim: usize,
        exec: &dyn Executor,
    ) -> Result<Self, PolicyError> {
        let k = weights.len();
        let (w, dim) = checked_parts(weights, means, covs.len(), |c, dim| covs[c].len() == dim * dim)?;
        if context_dim == 0 || context_dim >= dim {
            return Err(PolicyError::Param { name: "context_dim", reason: "must be in 1..dim" });
        }
        let parts = map(exec, k, &|c| {
            if means[c].iter().any(|x| !x.is_finite()) {
                return Err(PolicyError::NonFinite("mean"));
            }
            let cov = MatRef::from_row_major_slice(&covs[c], dim, dim);
            check_finite("covariance", cov)?;
            match gmr_part(w[c], &means[c], cov, context_dim) {
                Ok((part, 0.0)) => Ok(part),
                other => {
                    // Where the blocks do not factor plainly, the joint
                    // covariance decides, as `Gmm::new` checks it: not
                    // positive definite, or the jittered conditional.
                    cholesky(cov).ok_or(PolicyError::NotPositiveDefinite("mixture component"))?;
                    other.map(|(part, _)| part)
                }
            }
        });
        let parts = parts.into_iter().collect::<Result<Vec<_>, _>>()?;
        Ok(Self { context_dim, action_dim: dim - context_dim, parts })
    }
}

impl Gmm {
    /// The same conditional as [`conditional`](Self::conditional), read off
    /// each component's joint Cholesky factor
    /// `L = [[L_ss, 0], [L_as, L_aa]]`: `Σ_ss = L_ss L_ssᵀ`, the regression
    /// `A = Σ_as Σ_ss⁻¹ = L_as L_ss⁻¹` and the conditional covariance
    /// `Σ_aa − A Σ_sa = L_aa L_aaᵀ`, whose factor is `L_aa` itself. No
    /// factorisation is needed, so it is much cheaper; it rounds differently
    /// from `conditional`, which the thesis' fit keeps.
    ///
    /// # Errors
    /// If `context_dim` is not between 1 and `dim − 1`.
    pub fn conditional_from_factors(&self, context_dim: usize) -> Result<ConditionalGmm, PolicyError> {
        let dim = self.dim();
        if context_dim == 0 || context_dim >= dim {
            return Err(PolicyError::Param { name: "context_dim", reason: "must be in 1..dim" });
        }
        let (ds, da) = (context_dim, dim - context_dim);
        let parts = (0..self.n_components())
            .map(|c| {
                let (l, mean) = (&self.chols[c], &self.means[c]);
                let lss = Mat::from_fn(ds, ds, |i, j| l[(i, j)]);
                let whitener = lower_inverse(lss.as_ref());
                let regression = Mat::from_fn(da, ds, |a, i| {
                    (i..ds).map(|j| l[(ds + a, j)] * whitener[(j, i)]).sum::<f64>()
                });
                let chol = Mat::from_fn(da, da, |a, b| l[(ds + a, ds + b)]);
                let cov = &chol * chol.transpose();
                let offset: Vec<f64> = (0..da)
                    .map(|a| mean[ds + a] - (0..ds).map(|i| regression[(a, i)] * mean[i]).sum::<f64>())
                    .collect();
                GmrPart {
                    log_norm: libm::log(self.weights[c])
                        - 0.5 * cholesky_log_det(lss.as_ref())
                        - 0.5 * ds as f64 * LOG_TAU,
                    context_mean: mean[..ds].to_vec(),
                    whitener,
                    regression,
                    offset,
                    cov,
                    chol,
                }
            })
            .collect();
        Ok(ConditionalGmm { context_dim: ds, action_dim: da, parts })
    }
}

#[derive(Clone, Debug, PartialEq)]
struct GmrPart {
    log_norm: f64,
    context_mean: Vec<f64>,
    whitener: Mat<f64>,
    regression: Mat<f64>,
    offset: Vec<f64>,
    cov: Mat<f64>,
    chol: Mat<f64>,
}

/// The conditional mixture `p(a|s)` of a joint [`Gmm`].
#[derive(Clone, Debug, PartialEq)]
pub struct ConditionalGmm {
    context_dim: usize,
    action_dim: usize,
    parts: Vec<GmrPart>,
}

/// The mixture `p(a|s)` at one context.
#[derive(Clone, Debug, PartialEq)]
pub struct MixtureAt {
    /// `β_k(s)`, summing to 1.
    pub weights: Vec<f64>,
    /// Conditional means.
    pub means: Vec<Vec<f64>>,
    /// Conditional covariances.
    pub covariances: Vec<Mat<f64>>,
}

impl ConditionalGmm {
    /// Context dimension.
    #[must_use]
    pub fn context_dim(&self) -> usize {
        self.context_dim
    }

    /// Action dimension.
    #[must_use]
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// `p(a|s)` at context `s`.
    ///
    /// # Errors
    /// If `s` has the wrong length or is not finite.
    pub fn at(&self, s: &[f64]) -> Result<MixtureAt, PolicyError> {
        if s.len() != self.context_dim {
            return Err(PolicyError::Shape { what: "context", expected: self.context_dim, got: s.len() });
        }
        if s.iter().any(|x| !x.is_finite()) {
            return Err(PolicyError::NonFinite("context"));
        }
        let ds = self.context_dim;
        let logs: Vec<f64> = self
            .parts
            .iter()
            .map(|p| {
                let mut q = 0.0;
                for i in 0..ds {
                    let z: f64 = (0..=i).map(|j| p.whitener[(i, j)] * (s[j] - p.context_mean[j])).sum();
                    q += z * z;
                }
                p.log_norm - 0.5 * q
            })
            .collect();
        let lse = crate::core::linalg::log_sum_exp(&logs);
        Ok(MixtureAt {
            weights: logs.iter().map(|l| libm::exp(l - lse)).collect(),
            means: self
                .parts
                .iter()
                .map(|p| {
                    (0..self.action_dim)
                        .map(|a| p.offset[a] + (0..ds).map(|i| p.regression[(a, i)] * s[i]).sum::<f64>())
                        .collect()
                })
                .collect(),
            covariances: self.parts.iter().map(|p| p.cov.clone()).collect(),
        })
    }

    /// Drops the components whose weight `β_k(s)` at context `s` is below
    /// `cutoff` times the largest (`0 ≤ cutoff < 1`). At `s` the mixture is
    /// unchanged but for weights below `K · cutoff` relative; elsewhere it
    /// is not the same policy, so this is for a policy used at `s` only.
    ///
    /// # Errors
    /// As [`at`](Self::at), or a cutoff outside `[0, 1)`.
    pub fn retain_near(&mut self, s: &[f64], cutoff: f64) -> Result<(), PolicyError> {
        if !(0.0..1.0).contains(&cutoff) {
            return Err(PolicyError::Param { name: "cutoff", reason: "must be in [0, 1)" });
        }
        let beta = self.at(s)?.weights;
        let largest = beta.iter().copied().fold(0.0, f64::max);
        let mut keep = beta.iter().map(|b| *b >= cutoff * largest);
        self.parts.retain(|_| keep.next().unwrap_or(false));
        Ok(())
    }

    /// Number of components.
    #[must_use]
    pub fn n_components(&self) -> usize {
        self.parts.len()
    }

    /// The conditional mean `Σ_k β_k(s) (A_k s + b_k)`.
    ///
    /// # Errors
    /// As [`at`](Self::at).
    pub fn mean(&self, s: &[f64]) -> Result<Vec<f64>, PolicyError> {
        let m = self.at(s)?;
        Ok((0..self.action_dim)
            .map(|a| m.weights.iter().zip(&m.means).map(|(w, mu)| w * mu[a]).sum())
            .collect())
    }

    /// The snapshot workers sample from.
    #[must_use]
    pub fn snapshot(&self) -> ConditionalGmmSnapshot {
        ConditionalGmmSnapshot {
            context_dim: self.context_dim,
            action_dim: self.action_dim,
            components: self
                .parts
                .iter()
                .map(|p| GmrComponent {
                    log_norm: p.log_norm,
                    context_mean: p.context_mean.clone(),
                    context_whitener: to_row_major(p.whitener.as_ref()),
                    regression: to_row_major(p.regression.as_ref()),
                    offset: p.offset.clone(),
                    chol: to_row_major(p.chol.as_ref()),
                })
                .collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::stream;
    use super::*;

    /// GMR with one component against the closed-form Gaussian conditional
    /// computed through the precision matrix `Λ = Σ⁻¹`:
    /// `Cov(a|s) = Λ_aa⁻¹`, `E[a|s] = μ_a − Λ_aa⁻¹ Λ_as (s − μ_s)`.
    #[test]
    fn one_component_conditional_is_the_gaussian_conditional() {
        let cov = faer::mat![
            [2.0, 0.3, 0.5, -0.2],
            [0.3, 1.0, 0.1, 0.4],
            [0.5, 0.1, 1.5, 0.3],
            [-0.2, 0.4, 0.3, 0.8],
        ];
        let mean = vec![1.0, -1.0, 0.5, 2.0];
        let g = Gmm::new(vec![1.0], vec![mean.clone()], vec![cov.clone()]).unwrap();
        let cond = g.conditional(2).unwrap();
        let s = [0.3, 0.7];
        let at = cond.at(&s).unwrap();
        assert_eq!(at.weights, vec![1.0]);
        // Λ by inverting through the Cholesky factor.
        let l = cholesky(cov.as_ref()).unwrap();
        let li = lower_inverse(l.as_ref());
        let lambda = li.transpose() * &li;
        let laa = faer::mat![[lambda[(2, 2)], lambda[(2, 3)]], [lambda[(3, 2)], lambda[(3, 3)]]];
        let laa_l = cholesky(laa.as_ref()).unwrap();
        let laa_inv = {
            let i = lower_inverse(laa_l.as_ref());
            i.transpose() * &i
        };
        let ds = [s[0] - mean[0], s[1] - mean[1]];
        for a in 0..2 {
            let las_ds: Vec<f64> = (0..2).map(|b| (0..2).map(|i| lambda[(2 + b, i)] * ds[i]).sum()).collect();
            let expected = mean[2 + a] - (0..2).map(|b| laa_inv[(a, b)] * las_ds[b]).sum::<f64>();
            assert!((at.means[0][a] - expected).abs() < 1e-12);
            for b in 0..2 {
                assert!((at.covariances[0][(a, b)] - laa_inv[(a, b)]).abs() < 1e-12);
            }
        }
        curio_proto::PolicySnapshot::ConditionalGmm(cond.snapshot()).validate(2, 2).unwrap();
    }

    /// The factor-based conditional against the reference one on a random
    /// mixture: the same policy up to rounding.
    #[test]
    fn the_conditional_from_factors_is_the_conditional() {
        let mut s = stream(30);
        let (k, dim, ds) = (4, 6, 2);
        let covs: Vec<Mat<f64>> = (0..k)
            .map(|_| {
                let b = Mat::from_fn(dim, dim, |_, _| s.standard_normal());
                &b * b.transpose() + Mat::<f64>::identity(dim, dim) * 0.1
            })
            .collect();
        let means = (0..k).map(|_| (0..dim).map(|_| s.standard_normal()).collect()).collect();
        let g = Gmm::new(vec![0.1, 0.2, 0.3, 0.4], means, covs).unwrap();
        let (a, b) = (g.conditional(ds).unwrap(), g.conditional_from_factors(ds).unwrap());
        for query in [[0.0, 0.0], [1.5, -0.7], [-2.0, 3.0]] {
            let (x, y) = (a.at(&query).unwrap(), b.at(&query).unwrap());
            for c in 0..k {
                assert!((x.weights[c] - y.weights[c]).abs() < 1e-12);
                for i in 0..dim - ds {
                    assert!((x.means[c][i] - y.means[c][i]).abs() < 1e-10);
                    for j in 0..dim - ds {
                        assert!((x.covariances[c][(i, j)] - y.covariances[c][(i, j)]).abs() < 1e-10);
                    }
                }
            }
        }
        let (x, y) = (a.snapshot(), b.snapshot());
        for (p, q) in x.components.iter().zip(&y.components) {
            for (u, v) in p.chol.iter().zip(&q.chol) {
                assert!((u - v).abs() < 1e-10);
            }
        }
    }

    /// The conditional from the joint parts is the mixture's conditional,
    /// bit for bit, and the parts a mixture rejects are rejected.
    #[test]
    fn the_conditional_from_the_joint_parts_is_the_mixtures() {
        let mut s = stream(31);
        let (k, dim, ds) = (3, 5, 2);
        let covs: Vec<Mat<f64>> = (0..k)
            .map(|_| {
                let b = Mat::from_fn(dim, dim, |_, _| s.standard_normal());
                &b * b.transpose() + Mat::<f64>::identity(dim, dim) * 0.1
            })
            .collect();
        let means: Vec<Vec<f64>> = (0..k).map(|_| (0..dim).map(|_| s.standard_normal()).collect()).collect();
        let weights = vec![2.0, 1.0, 1.0];
        let rows: Vec<Vec<f64>> = covs.iter().map(|c| to_row_major(c.as_ref())).collect();
        let g = Gmm::new(weights.clone(), means.clone(), covs).unwrap();
        let direct = ConditionalGmm::from_joint(&weights, &means, &rows, ds, &Sequential).unwrap();
        assert_eq!(direct, g.conditional(ds).unwrap());
        assert!(ConditionalGmm::from_joint(&weights, &means, &rows, 0, &Sequential).is_err());
        assert!(ConditionalGmm::from_joint(&weights, &means, &rows[..2], ds, &Sequential).is_err());
        let mut bad = rows.clone();
        bad[1][dim * dim - 1] = -1.0;
        assert_eq!(
            ConditionalGmm::from_joint(&weights, &means, &bad, ds, &Sequential),
            Err(PolicyError::NotPositiveDefinite("mixture component"))
        );
        bad[1][0] = f64::NAN;
        assert!(ConditionalGmm::from_joint(&weights, &means, &bad, ds, &Sequential).is_err());
        assert!(ConditionalGmm::from_joint(&[0.0; 3], &means, &rows, ds, &Sequential).is_err());
    }

    #[test]
    fn retaining_the_components_near_a_context_keeps_the_policy_there() {
        let g = Gmm::new(
            vec![0.5, 0.3, 0.2],
            vec![vec![-2.0, 10.0], vec![2.0, -10.0], vec![40.0, 0.0]],
            vec![faer::mat![[1.0, 0.0], [0.0, 1.0]]; 3],
        )
        .unwrap();
        let mut c = g.conditional(1).unwrap();
        let before = c.at(&[0.5]).unwrap();
        c.retain_near(&[0.5], 1e-12).unwrap();
        assert_eq!(c.n_components(), 2);
        let after = c.at(&[0.5]).unwrap();
        for k in 0..2 {
            assert!((before.weights[k] - after.weights[k]).abs() < 1e-12);
            assert_eq!(before.means[k], after.means[k]);
        }
        assert!(c.retain_near(&[0.5], 1.0).is_err());
    }

    #[test]
    fn gmr_weights_follow_the_context_density() {
        let g = Gmm::new(
            vec![0.5, 0.5],
            vec![vec![-2.0, 10.0], vec![2.0, -10.0]],
            vec![faer::mat![[1.0, 0.0], [0.0, 1.0]], faer::mat![[1.0, 0.0], [0.0, 1.0]]],
        )
        .unwrap();
        let c = g.conditional(1).unwrap();
        assert!((c.mean(&[0.0]).unwrap()[0]).abs() < 1e-12);
        assert!((c.mean(&[-4.0]).unwrap()[0] - 10.0).abs() < 1e-5);
        assert!(c.at(&[f64::NAN]).is_err());
        assert!(g.conditional(2).is_err());
    }
}
