//! Drawing an episode's action from a policy snapshot.
//!
//! A [`Sampler`] validates a [`PolicySnapshot`] once against the task's
//! dimensions, then draws actions with the episode's own [`Stream`] (keyed by
//! the episode index, so a re-dispatched episode gets the same action), or
//! evaluates the policy's mean for evaluation episodes. Both clip to the
//! task's action bounds when it declares them.
//!
//! **Stream order** (part of the determinism contract; changing it changes
//! every run):
//!
//! | snapshot          | draws, in order                                   | action                    |
//! |-------------------|---------------------------------------------------|---------------------------|
//! | `LinearGaussian`  | `d` standard normals `z`                          | `K φ(s) + L z`            |
//! | `ConditionalGmm`  | one `categorical` (one word) for `k`, then `d` normals | `A_k s + b_k + L_k z` |
//! | `Gaussian`        | `d` standard normals `z`                          | `μ + L z`                 |
//!
//! with `d` the action dimension and each normal from
//! [`Stream::standard_normal`]. The categorical draw happens even for a
//! one-component mixture, so the stream position never depends on the number
//! of components.
//!
//! **Mixture responsibilities.** `β_k(s) ∝ exp(ℓ_k)` with
//! `ℓ_k = log_norm_k − ½ ‖W_k (s − μ_k)‖²` (the component's weighted context
//! density), computed in the log domain and shifted by `max_k ℓ_k` before
//! exponentiating, so contexts far from every component do not underflow
//! all weights to zero.
//!
//! **The deterministic action** ([`Sampler::mean`]) is the mean for the
//! Gaussian policies and, for a mixture, the conditional mean
//! `A_k s + b_k` of its most responsible component (the lowest `k` on a
//! tie). The mixture's overall mean `Σ_k β_k(s) (A_k s + b_k)` would average
//! distinct solutions — the arm reaching left and reaching right — into an
//! action that is neither, which is what evaluating "the policy mean" must
//! not do.

use curio_proto::{PolicySnapshot, SnapshotError, Stream};

use crate::env::{BoxBounds, Env};

/// Why an action could not be drawn.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SampleError {
    /// The snapshot is malformed or does not fit the task.
    #[error("policy snapshot unusable: {0}")]
    Snapshot(SnapshotError),
    /// The action bounds have the wrong dimension.
    #[error("action bounds have {got} dimensions, the task's action has {expected}")]
    BoundsDim {
        /// The action dimension.
        expected: usize,
        /// The bounds' dimension.
        got: usize,
    },
    /// The context has the wrong length.
    #[error("context has {got} entries, the policy expects {expected}")]
    ContextDim {
        /// The policy's context dimension.
        expected: usize,
        /// Given.
        got: usize,
    },
    /// The output buffer has the wrong length.
    #[error("action buffer has {got} entries, the policy draws {expected}")]
    ActionDim {
        /// The action dimension.
        expected: usize,
        /// Given.
        got: usize,
    },
    /// A context entry is NaN or infinite.
    #[error("context entry {index} is {value}, pass finite numbers only")]
    NonFiniteContext {
        /// Position of the entry.
        index: usize,
        /// The value.
        value: f64,
    },
    /// Every mixture component's density underflows at this context.
    #[error("context is too far from every mixture component, check the context against the policy's")]
    Degenerate,
}

// Not `#[from]`: that would make the snapshot error the `source()` too,
// and a printed chain would say it twice.
impl From<SnapshotError> for SampleError {
    fn from(e: SnapshotError) -> Self {
        Self::Snapshot(e)
    }
}

/// A validated policy plus scratch space; see the module docs.
#[derive(Clone, Debug)]
pub struct Sampler {
    policy: PolicySnapshot,
    context_dim: usize,
    action_dim: usize,
    bounds: Option<BoxBounds>,
    features: Vec<f64>,
    normals: Vec<f64>,
    log_weights: Vec<f64>,
}

impl Sampler {
    /// Validates `policy` for a task with these dimensions and bounds.
    ///
    /// # Errors
    /// [`SampleError::Snapshot`] if the snapshot is malformed or its
    /// dimensions differ; [`SampleError::BoundsDim`] for mismatched bounds.
    pub fn new(
        policy: PolicySnapshot,
        context_dim: usize,
        action_dim: usize,
        action_bounds: Option<BoxBounds>,
    ) -> Result<Self, SampleError> {
        policy.validate(context_dim, action_dim)?;
        if let Some(b) = &action_bounds
            && b.dim() != action_dim
        {
            return Err(SampleError::BoundsDim { expected: action_dim, got: b.dim() });
        }
        let n_features = match &policy {
            PolicySnapshot::LinearGaussian(p) => p.features.n_features(context_dim),
            _ => 0,
        };
        let n_components = match &policy {
            PolicySnapshot::ConditionalGmm(p) => p.components.len(),
            _ => 0,
        };
        Ok(Self {
            policy,
            context_dim,
            action_dim,
            bounds: action_bounds,
            features: vec![0.0; n_features],
            normals: vec![0.0; action_dim],
            log_weights: vec![0.0; n_components],
        })
    }

    /// Validates `policy` against `env`'s dimensions and takes its bounds.
    ///
    /// # Errors
    /// As [`Sampler::new`].
    pub fn for_env(policy: PolicySnapshot, env: &dyn Env) -> Result<Self, SampleError> {
        Self::new(policy, env.context_dim(), env.action_dim(), env.action_bounds().cloned())
    }

    /// The snapshot being sampled.
    #[must_use]
    pub fn policy(&self) -> &PolicySnapshot {
        &self.policy
    }

    fn check(&self, context: &[f64], out: &[f64]) -> Result<(), SampleError> {
        if context.len() != self.context_dim {
            return Err(SampleError::ContextDim { expected: self.context_dim, got: context.len() });
        }
        if let Some((index, &value)) = context.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(SampleError::NonFiniteContext { index, value });
        }
        if out.len() != self.action_dim {
            return Err(SampleError::ActionDim { expected: self.action_dim, got: out.len() });
        }
        Ok(())
    }

    /// Normalised responsibilities `β_k(s)` into `self.log_weights`
    /// (overwritten with the weights, max-shifted so the largest is 1).
    fn responsibilities(&mut self, context: &[f64]) -> Result<(), SampleError> {
        let PolicySnapshot::ConditionalGmm(p) = &self.policy else { unreachable!("mixture only") };
        let ds = self.context_dim;
        let mut max = f64::NEG_INFINITY;
        for (lw, c) in self.log_weights.iter_mut().zip(&p.components) {
            let mut q = 0.0;
            for i in 0..ds {
                let row = &c.context_whitener[i * ds..=i * ds + i];
                let mut wi = 0.0;
                for ((w, x), m) in row.iter().zip(context).zip(&c.context_mean) {
                    wi += w * (x - m);
                }
                q += wi * wi;
            }
            *lw = c.log_norm - 0.5 * q;
            max = max.max(*lw);
        }
        if !max.is_finite() {
            return Err(SampleError::Degenerate);
        }
        for lw in &mut self.log_weights {
            *lw = libm::exp(*lw - max);
        }
        Ok(())
    }

    /// Writes the policy's deterministic action at `context` into `out` (the
    /// mean; for a mixture, the mean of its most responsible component, see
    /// the module docs), clipped to the action bounds.
    ///
    /// # Errors
    /// On a wrong context or buffer length, a non-finite context, or a
    /// context where every mixture component underflows.
    pub fn mean_into(&mut self, context: &[f64], out: &mut [f64]) -> Result<(), SampleError> {
        self.check(context, out)?;
        match &self.policy {
            PolicySnapshot::LinearGaussian(p) => {
                p.features.eval_into(context, &mut self.features).map_err(SnapshotError::from)?;
                gain_times(&p.gain, &self.features, out);
            }
            PolicySnapshot::Gaussian(g) => out.copy_from_slice(&g.mean),
            PolicySnapshot::ConditionalGmm(_) => {
                self.responsibilities(context)?;
                let PolicySnapshot::ConditionalGmm(p) = &self.policy else { unreachable!() };
                // Responsibilities are max-shifted: the first weight of 1 is
                // the most responsible component.
                let k = self.log_weights.iter().position(|&w| w == 1.0).unwrap_or(0);
                let c = &p.components[k];
                for (i, o) in out.iter_mut().enumerate() {
                    *o = affine_row(&c.regression, &c.offset, context, i);
                }
            }
        }
        if let Some(b) = &self.bounds {
            b.clip(out);
        }
        Ok(())
    }

    /// Draws an action at `context` from `stream` into `out` (stream order in
    /// the module docs), clipped to the action bounds.
    ///
    /// # Errors
    /// As [`mean_into`](Self::mean_into).
    pub fn sample_into(
        &mut self,
        context: &[f64],
        stream: &mut Stream,
        out: &mut [f64],
    ) -> Result<(), SampleError> {
        self.check(context, out)?;
        match &self.policy {
            PolicySnapshot::LinearGaussian(p) => {
                p.features.eval_into(context, &mut self.features).map_err(SnapshotError::from)?;
                stream.fill_standard_normal(&mut self.normals);
                gain_times(&p.gain, &self.features, out);
                add_lower_times(&p.chol, &self.normals, out);
            }
            PolicySnapshot::Gaussian(g) => {
                stream.fill_standard_normal(&mut self.normals);
                out.copy_from_slice(&g.mean);
                add_lower_times(&g.chol, &self.normals, out);
            }
            PolicySnapshot::ConditionalGmm(_) => {
                self.responsibilities(context)?;
                let k = stream.categorical(&self.log_weights).ok_or(SampleError::Degenerate)?;
                stream.fill_standard_normal(&mut self.normals);
                let PolicySnapshot::ConditionalGmm(p) = &self.policy else { unreachable!() };
                let c = &p.components[k];
                for (i, o) in out.iter_mut().enumerate() {
                    *o = affine_row(&c.regression, &c.offset, context, i);
                }
                add_lower_times(&c.chol, &self.normals, out);
            }
        }
        if let Some(b) = &self.bounds {
            b.clip(out);
        }
        Ok(())
    }

    /// [`sample_into`](Self::sample_into) into a new vector.
    ///
    /// # Errors
    /// As [`sample_into`](Self::sample_into).
    pub fn sample(&mut self, context: &[f64], stream: &mut Stream) -> Result<Vec<f64>, SampleError> {
        let mut out = vec![0.0; self.action_dim];
        self.sample_into(context, stream, &mut out)?;
        Ok(out)
    }

    /// [`mean_into`](Self::mean_into) into a new vector.
    ///
    /// # Errors
    /// As [`mean_into`](Self::mean_into).
    pub fn mean(&mut self, context: &[f64]) -> Result<Vec<f64>, SampleError> {
        let mut out = vec![0.0; self.action_dim];
        self.mean_into(context, &mut out)?;
        Ok(out)
    }
}

/// `out = K φ` for row-major `K` (`out.len() × φ.len()`).
fn gain_times(gain: &[f64], phi: &[f64], out: &mut [f64]) {
    for (o, row) in out.iter_mut().zip(gain.chunks_exact(phi.len())) {
        let mut s = 0.0;
        for (k, f) in row.iter().zip(phi) {
            s += k * f;
        }
        *o = s;
    }
}

/// `out += L z` for row-major lower-triangular `L`.
fn add_lower_times(chol: &[f64], z: &[f64], out: &mut [f64]) {
    let d = z.len();
    for (i, o) in out.iter_mut().enumerate() {
        let mut s = 0.0;
        for j in 0..=i {
            s += chol[i * d + j] * z[j];
        }
        *o += s;
    }
}

/// Entry `i` of `A s + b` for row-major `A` (`b.len() × s.len()`).
fn affine_row(a: &[f64], b: &[f64], s: &[f64], i: usize) -> f64 {
    let ds = s.len();
    let mut v = 0.0;
    for j in 0..ds {
        v += a[i * ds + j] * s[j];
    }
    v + b[i]
}

#[cfg(test)]
#[allow(clippy::needless_range_loop, reason = "index loops mirror the vector and matrix formulas")]
mod tests {
    use curio_proto::{
        ConditionalGmmSnapshot, FeatureMap, GaussianSnapshot, GmrComponent, LinearGaussianSnapshot, Purpose,
        StreamKey,
    };
    use proptest::prelude::*;

    use super::*;

    fn key(i: u64) -> StreamKey {
        StreamKey::new(7, 0, 3, Purpose::ACTION, i)
    }

    /// `L Lᵀ` of a row-major lower factor.
    fn cov_of(chol: &[f64], d: usize) -> Vec<f64> {
        let mut c = vec![0.0; d * d];
        for i in 0..d {
            for j in 0..d {
                c[i * d + j] = (0..d).map(|k| chol[i * d + k] * chol[j * d + k]).sum();
            }
        }
        c
    }

    fn linear_gaussian() -> PolicySnapshot {
        PolicySnapshot::LinearGaussian(LinearGaussianSnapshot {
            context_dim: 2,
            action_dim: 3,
            features: FeatureMap::Linear,
            gain: vec![0.5, 1.0, -2.0, -1.0, 0.0, 0.5, 2.0, 0.3, 0.3],
            chol: vec![0.6, 0.0, 0.0, 0.3, 0.4, 0.0, -0.2, 0.1, 0.9],
        })
    }

    /// Empirical mean and covariance of `n` draws (episode `i` uses key `i`)
    /// against `mean` and `L Lᵀ`. Standard errors: `√(Σ_ii/n)` for the mean
    /// and `√((Σ_ii Σ_jj + Σ_ij²)/n)` for covariance entries (Gaussian
    /// fourth moments); the bounds are 5 of them, so a correct sampler fails
    /// with probability below 1e-5 per entry while a wrong factor (e.g. `Lᵀ`
    /// for `L`) is off by many.
    fn check_moments(sampler: &mut Sampler, context: &[f64], mean: &[f64], chol: &[f64]) {
        let d = mean.len();
        let n = 40_000;
        let mut sum = vec![0.0; d];
        let mut draws = Vec::with_capacity(n);
        for i in 0..n {
            let a = sampler.sample(context, &mut key(i as u64).stream()).unwrap();
            for (s, x) in sum.iter_mut().zip(&a) {
                *s += x;
            }
            draws.push(a);
        }
        let m: Vec<f64> = sum.iter().map(|s| s / n as f64).collect();
        let cov = cov_of(chol, d);
        for i in 0..d {
            let se = (cov[i * d + i] / n as f64).sqrt();
            assert!((m[i] - mean[i]).abs() < 5.0 * se, "mean {i}: {} vs {}", m[i], mean[i]);
            for j in 0..d {
                let c: f64 =
                    draws.iter().map(|a| (a[i] - m[i]) * (a[j] - m[j])).sum::<f64>() / (n - 1) as f64;
                let se =
                    ((cov[i * d + i] * cov[j * d + j] + cov[i * d + j] * cov[i * d + j]) / n as f64).sqrt();
                assert!((c - cov[i * d + j]).abs() < 5.0 * se, "cov {i}{j}: {c} vs {}", cov[i * d + j]);
            }
        }
    }

    #[test]
    fn linear_gaussian_draws_match_mean_and_covariance() {
        let mut s = Sampler::new(linear_gaussian(), 2, 3, None).unwrap();
        let ctx = [0.4, -1.0];
        // K φ(s) with φ = (1, 0.4, −1), by hand.
        let mean = [0.5 + 0.4 + 2.0, -1.0 - 0.5, 2.0 + 0.12 - 0.3];
        let got = s.mean(&ctx).unwrap();
        for i in 0..3 {
            assert!((got[i] - mean[i]).abs() < 1e-15);
        }
        let PolicySnapshot::LinearGaussian(p) = linear_gaussian() else { unreachable!() };
        check_moments(&mut s, &ctx, &mean, &p.chol);
    }

    #[test]
    fn per_episode_gaussian_draws_match_mean_and_covariance() {
        let g = GaussianSnapshot { mean: vec![1.0, -2.0], chol: vec![0.5, 0.0, -0.4, 0.2] };
        let mut s = Sampler::new(PolicySnapshot::Gaussian(g.clone()), 1, 2, None).unwrap();
        assert_eq!(s.mean(&[0.3]).unwrap(), g.mean);
        check_moments(&mut s, &[0.3], &g.mean, &g.chol);
    }

    #[test]
    fn same_key_same_bits_other_key_other_action() {
        let mut s = Sampler::new(linear_gaussian(), 2, 3, None).unwrap();
        let bits = |a: Vec<f64>| a.into_iter().map(f64::to_bits).collect::<Vec<_>>();
        let a = bits(s.sample(&[0.1, 0.2], &mut key(5).stream()).unwrap());
        // Another sampler, other draws in between: the key alone decides.
        let mut t = Sampler::new(linear_gaussian(), 2, 3, None).unwrap();
        let _ = t.sample(&[0.9, 0.9], &mut key(6).stream()).unwrap();
        assert_eq!(a, bits(t.sample(&[0.1, 0.2], &mut key(5).stream()).unwrap()));
        assert_ne!(a, bits(t.sample(&[0.1, 0.2], &mut key(4).stream()).unwrap()));
    }

    /// Joint Gaussian over `(s, a)`, `s, a ∈ R²`, and its conditional worked
    /// out independently with the 2×2 inverse: `A = Σ_as Σ_ss⁻¹`,
    /// `b = μ_a − A μ_s`, `Σ_a|s = Σ_aa − A Σ_sa`.
    struct Joint {
        mu_s: [f64; 2],
        mu_a: [f64; 2],
        ss: [[f64; 2]; 2],
        as_: [[f64; 2]; 2],
        aa: [[f64; 2]; 2],
    }

    fn joint() -> Joint {
        Joint {
            mu_s: [0.5, -1.0],
            mu_a: [2.0, 0.0],
            ss: [[1.0, 0.3], [0.3, 0.5]],
            as_: [[0.4, -0.1], [0.2, 0.2]],
            aa: [[0.8, 0.1], [0.1, 0.6]],
        }
    }

    fn conditional(j: &Joint) -> ([[f64; 2]; 2], [f64; 2], [[f64; 2]; 2]) {
        let det = j.ss[0][0] * j.ss[1][1] - j.ss[0][1] * j.ss[1][0];
        let inv = [[j.ss[1][1] / det, -j.ss[0][1] / det], [-j.ss[1][0] / det, j.ss[0][0] / det]];
        let mut a = [[0.0; 2]; 2];
        for r in 0..2 {
            for c in 0..2 {
                a[r][c] = j.as_[r][0] * inv[0][c] + j.as_[r][1] * inv[1][c];
            }
        }
        let b = [0, 1].map(|r| j.mu_a[r] - a[r][0] * j.mu_s[0] - a[r][1] * j.mu_s[1]);
        let mut cov = j.aa;
        for r in 0..2 {
            for c in 0..2 {
                cov[r][c] -= a[r][0] * j.as_[c][0] + a[r][1] * j.as_[c][1];
            }
        }
        (a, b, cov)
    }

    fn chol2(m: [[f64; 2]; 2]) -> [f64; 4] {
        let l00 = m[0][0].sqrt();
        let l10 = m[1][0] / l00;
        [l00, 0.0, l10, (m[1][1] - l10 * l10).sqrt()]
    }

    fn component(j: &Joint, log_norm: f64) -> GmrComponent {
        let (a, b, cov) = conditional(j);
        let l = chol2(j.ss);
        // W = L⁻¹ of a 2×2 lower factor.
        let w = [1.0 / l[0], 0.0, -l[2] / (l[0] * l[3]), 1.0 / l[3]];
        GmrComponent {
            log_norm,
            context_mean: j.mu_s.to_vec(),
            context_whitener: w.to_vec(),
            regression: vec![a[0][0], a[0][1], a[1][0], a[1][1]],
            offset: b.to_vec(),
            chol: chol2(cov).to_vec(),
        }
    }

    #[test]
    fn one_component_mixture_is_the_gaussian_conditional() {
        let j = joint();
        let (a, b, cov) = conditional(&j);
        let gmm = PolicySnapshot::ConditionalGmm(ConditionalGmmSnapshot {
            context_dim: 2,
            action_dim: 2,
            components: vec![component(&j, -3.0)],
        });
        let mut s = Sampler::new(gmm, 2, 2, None).unwrap();
        let ctx = [1.5, -0.2];
        // μ_a + Σ_as Σ_ss⁻¹ (s − μ_s): the textbook conditional mean.
        let mean = s.mean(&ctx).unwrap();
        for r in 0..2 {
            let want = a[r][0] * ctx[0] + a[r][1] * ctx[1] + b[r];
            assert!((mean[r] - want).abs() < 1e-14, "{mean:?}");
        }
        assert!((b[0] - 2.0 + a[0][0] * 0.5 - a[0][1]).abs() < 1e-14);
        // A draw equals the linear-Gaussian N([b | A] φ(s), Σ_a|s) draw from
        // the same stream once the categorical word is skipped.
        let lg = PolicySnapshot::LinearGaussian(LinearGaussianSnapshot {
            context_dim: 2,
            action_dim: 2,
            features: FeatureMap::Linear,
            gain: vec![b[0], a[0][0], a[0][1], b[1], a[1][0], a[1][1]],
            chol: chol2(cov).to_vec(),
        });
        let mut t = Sampler::new(lg, 2, 2, None).unwrap();
        for i in 0..50 {
            let x = s.sample(&ctx, &mut key(i).stream()).unwrap();
            let mut skipped = key(i).stream();
            skipped.next_u64();
            let y = t.sample(&ctx, &mut skipped).unwrap();
            assert!((x[0] - y[0]).abs() < 1e-13 && (x[1] - y[1]).abs() < 1e-13, "{x:?} vs {y:?}");
        }
    }

    #[test]
    fn mixture_picks_components_by_responsibility_even_far_out() {
        // Two components with the same context density shape but log weights
        // 1 apart and very negative (−1000: exp underflows without the shift),
        // offsets 0 and 10 and tiny noise: the draw reveals the component.
        let j = joint();
        let mut c0 = component(&j, -1000.0);
        let mut c1 = component(&j, -1001.0);
        for c in [&mut c0, &mut c1] {
            c.regression = vec![0.0; 4];
            c.chol = vec![1e-6, 0.0, 0.0, 1e-6];
        }
        c0.offset = vec![0.0, 0.0];
        c1.offset = vec![10.0, 10.0];
        let gmm = PolicySnapshot::ConditionalGmm(ConditionalGmmSnapshot {
            context_dim: 2,
            action_dim: 2,
            components: vec![c0, c1],
        });
        let mut s = Sampler::new(gmm, 2, 2, None).unwrap();
        let ctx = [0.0, 0.0];
        let p1 = 1.0 / (1.0 + std::f64::consts::E);
        // The deterministic action is the more responsible component's mean,
        // not the average 10·p1 of the two.
        assert_eq!(s.mean(&ctx).unwrap(), vec![0.0, 0.0]);
        let n = 20_000;
        let ones = (0..n).filter(|&i| s.sample(&ctx, &mut key(i).stream()).unwrap()[0] > 5.0).count();
        // Binomial standard error √(p(1−p)/n) = 0.0031; 5 of them.
        let frac = ones as f64 / n as f64;
        assert!((frac - p1).abs() < 5.0 * (p1 * (1.0 - p1) / n as f64).sqrt(), "{frac} vs {p1}");
    }

    #[test]
    fn draws_and_means_are_clipped_to_the_action_bounds() {
        let bounds = BoxBounds::new(vec![-0.5, -0.5, -0.5], vec![0.5, 0.5, 3.0]).unwrap();
        let mut s = Sampler::new(linear_gaussian(), 2, 3, Some(bounds.clone())).unwrap();
        // Mean (2.9, −1.5, 1.82): the first two clip, the third does not.
        assert_eq!(&s.mean(&[0.4, -1.0]).unwrap()[..2], &[0.5, -0.5]);
        let mut inside = 0;
        for i in 0..1000 {
            let a = s.sample(&[0.4, -1.0], &mut key(i).stream()).unwrap();
            assert!(bounds.contains(&a), "{a:?}");
            inside += usize::from(a[2] > -0.5 && a[2] < 3.0);
        }
        // a₃ ~ N(1.82, 0.93²) lies inside (−0.5, 3) with probability 0.89.
        assert!(inside > 830 && inside < 950, "the third entry is mostly unclipped: {inside}");
    }

    #[test]
    fn bad_snapshots_and_inputs_are_typed_errors() {
        let reaching = crate::env::make_env("reaching").unwrap();
        assert!(matches!(
            Sampler::for_env(linear_gaussian(), reaching.as_ref()),
            Err(SampleError::Snapshot(SnapshotError::Dims { .. }))
        ));
        let env = crate::env::make_env("toy").unwrap();
        let PolicySnapshot::LinearGaussian(mut p) = linear_gaussian() else { unreachable!() };
        p.chol[4] = -1.0;
        assert_eq!(
            Sampler::for_env(PolicySnapshot::LinearGaussian(p), env.as_ref()).unwrap_err(),
            SampleError::Snapshot(SnapshotError::NotCholesky("chol"))
        );
        let bounds = BoxBounds::new(vec![0.0], vec![1.0]).unwrap();
        assert_eq!(
            Sampler::new(linear_gaussian(), 2, 3, Some(bounds)).unwrap_err(),
            SampleError::BoundsDim { expected: 3, got: 1 }
        );
        let mut s = Sampler::for_env(linear_gaussian(), env.as_ref()).unwrap();
        let mut st = key(0).stream();
        assert_eq!(s.sample(&[0.0], &mut st), Err(SampleError::ContextDim { expected: 2, got: 1 }));
        assert!(matches!(s.mean(&[0.0, f64::NAN]), Err(SampleError::NonFiniteContext { index: 1, .. })));
        let mut short = [0.0; 2];
        assert_eq!(s.mean_into(&[0.0, 0.0], &mut short), Err(SampleError::ActionDim { expected: 3, got: 2 }));
        // Far beyond every component the densities underflow: an error, not NaN.
        let gmm = PolicySnapshot::ConditionalGmm(ConditionalGmmSnapshot {
            context_dim: 2,
            action_dim: 2,
            components: vec![component(&joint(), 0.0)],
        });
        let mut s = Sampler::new(gmm, 2, 2, None).unwrap();
        assert_eq!(s.mean(&[1e200, 0.0]), Err(SampleError::Degenerate));
    }

    proptest! {
        #[test]
        fn table_tennis_draws_stay_in_the_box(
            sx in -7.0f64..=-5.5, sy in -0.8f64..=0.8, idx in 0u64..1_000_000,
        ) {
            let env = crate::env::make_env("table-tennis").unwrap();
            let lg = PolicySnapshot::LinearGaussian(LinearGaussianSnapshot {
                context_dim: 2,
                action_dim: 3,
                features: FeatureMap::Linear,
                gain: vec![-1.25, 0.0, 0.0, 0.4, 0.0, 0.5, 0.4, 0.0, 0.0],
                chol: vec![0.3, 0.0, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.3],
            });
            let mut s = Sampler::for_env(lg, env.as_ref()).unwrap();
            let a = s.sample(&[sx, sy], &mut key(idx).stream()).unwrap();
            prop_assert!(env.action_bounds().unwrap().contains(&a));
            prop_assert!(env.rollout(&[sx, sy], &a).unwrap().reward.is_finite());
        }
    }
}
