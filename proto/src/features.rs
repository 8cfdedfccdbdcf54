//! Context feature maps φ(s), shared by the learner (REPS feature constraint,
//! policy regression) and the worker (the mean of a linear-Gaussian policy).
//!
//! They live here because both sides must evaluate them to the same bits:
//! the worker computes `K φ(s)` for every episode, the learner fitted `K` on
//! the same `φ(s)`. Every map starts with a constant 1 (the bias), so a
//! linear-Gaussian mean `K φ(s)` contains the offset `k` of the thesis'
//! `μ = K s + k` as `K`'s first column.

use serde::{Deserialize, Serialize};

/// A context feature map. See the module docs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum FeatureMap {
    /// `φ(s) = (1, s_1, …, s_d)`.
    Linear,
    /// Moment matching, `φ(s) = (1, s_1, …, s_d, s_1², …, s_d²)`: matches the
    /// mean and variance of every context dimension (thesis §3.2).
    Quadratic,
    /// Radial basis functions with a bias,
    /// `φ(s) = (1, exp(−½ Σ_j ((s_j − c_kj) / w_j)²) for each centre k)`.
    Rbf {
        /// Context dimension `d`.
        dim: usize,
        /// Centres, row-major, `n_centres × dim`.
        centres: Vec<f64>,
        /// Bandwidth per context dimension (all > 0).
        widths: Vec<f64>,
    },
}

/// Why a feature map or its input is unusable.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum FeatureError {
    /// The context has the wrong number of entries.
    #[error("context has {got} entries, the feature map expects {expected}")]
    ContextDim {
        /// Expected.
        expected: usize,
        /// Given.
        got: usize,
    },
    /// An RBF map is malformed.
    #[error("invalid RBF feature map: {0}")]
    Rbf(&'static str),
}

impl FeatureMap {
    /// An RBF map on a regular grid over the box `[low, high]` with
    /// `per_dim[j]` centres along dimension `j` and bandwidth
    /// `width_scale × grid spacing` (the whole side for a single centre).
    ///
    /// 26 features on a 2-D context are `rbf_grid(.., &[5, 5], ..)`.
    pub fn rbf_grid(
        low: &[f64],
        high: &[f64],
        per_dim: &[usize],
        width_scale: f64,
    ) -> Result<Self, FeatureError> {
        let dim = low.len();
        if high.len() != dim || per_dim.len() != dim || dim == 0 {
            return Err(FeatureError::Rbf("low, high and per_dim need one entry per context dimension"));
        }
        if per_dim.contains(&0) {
            return Err(FeatureError::Rbf("every dimension needs at least one centre"));
        }
        if !(width_scale.is_finite() && width_scale > 0.0) {
            return Err(FeatureError::Rbf("width_scale must be finite and > 0"));
        }
        if low.iter().zip(high).any(|(l, h)| !(l.is_finite() && h.is_finite() && l < h)) {
            return Err(FeatureError::Rbf("every bound needs finite low < high"));
        }
        let axes: Vec<Vec<f64>> = (0..dim)
            .map(|j| {
                let n = per_dim[j];
                if n == 1 {
                    vec![0.5 * (low[j] + high[j])]
                } else {
                    (0..n).map(|i| low[j] + (high[j] - low[j]) * i as f64 / (n - 1) as f64).collect()
                }
            })
            .collect();
        let widths = (0..dim)
            .map(|j| {
                let n = per_dim[j];
                let spacing = if n == 1 { high[j] - low[j] } else { (high[j] - low[j]) / (n - 1) as f64 };
                width_scale * spacing
            })
            .collect();
        let n_centres: usize = per_dim.iter().product();
        let mut centres = Vec::with_capacity(n_centres * dim);
        for flat in 0..n_centres {
            // Last dimension varies fastest.
            let mut rest = flat;
            let mut idx = vec![0; dim];
            for j in (0..dim).rev() {
                idx[j] = rest % per_dim[j];
                rest /= per_dim[j];
            }
            centres.extend((0..dim).map(|j| axes[j][idx[j]]));
        }
        let map = Self::Rbf { dim, centres, widths };
        map.validate(dim)?;
        Ok(map)
    }

    /// Checks the map against a context dimension.
    pub fn validate(&self, context_dim: usize) -> Result<(), FeatureError> {
        if let Self::Rbf { dim, centres, widths } = self {
            if *dim != context_dim {
                return Err(FeatureError::ContextDim { expected: *dim, got: context_dim });
            }
            if *dim == 0 || centres.is_empty() || centres.len() % dim != 0 {
                return Err(FeatureError::Rbf("centres must be a non-empty n_centres × dim array"));
            }
            if widths.len() != *dim || widths.iter().any(|w| !(w.is_finite() && *w > 0.0)) {
                return Err(FeatureError::Rbf("widths need one finite value > 0 per dimension"));
            }
            if centres.iter().any(|c| !c.is_finite()) {
                return Err(FeatureError::Rbf("centres must be finite"));
            }
        }
        Ok(())
    }

    /// Number of features for a context of dimension `context_dim`.
    #[must_use]
    pub fn n_features(&self, context_dim: usize) -> usize {
        match self {
            Self::Linear => 1 + context_dim,
            Self::Quadratic => 1 + 2 * context_dim,
            Self::Rbf { dim, centres, .. } => 1 + centres.len() / (*dim).max(1),
        }
    }

    /// Writes `φ(s)` into `out` (length [`n_features`](Self::n_features)).
    ///
    /// # Errors
    /// [`FeatureError::ContextDim`] if `s` or `out` have the wrong length.
    pub fn eval_into(&self, s: &[f64], out: &mut [f64]) -> Result<(), FeatureError> {
        let n = self.n_features(s.len());
        if out.len() != n {
            return Err(FeatureError::ContextDim { expected: n, got: out.len() });
        }
        out[0] = 1.0;
        match self {
            Self::Linear => out[1..].copy_from_slice(s),
            Self::Quadratic => {
                let d = s.len();
                out[1..=d].copy_from_slice(s);
                for (o, x) in out[1 + d..].iter_mut().zip(s) {
                    *o = x * x;
                }
            }
            Self::Rbf { dim, centres, widths } => {
                if s.len() != *dim {
                    return Err(FeatureError::ContextDim { expected: *dim, got: s.len() });
                }
                for (o, c) in out[1..].iter_mut().zip(centres.chunks_exact(*dim)) {
                    let mut q = 0.0;
                    for j in 0..*dim {
                        let z = (s[j] - c[j]) / widths[j];
                        q += z * z;
                    }
                    *o = libm::exp(-0.5 * q);
                }
            }
        }
        Ok(())
    }

    /// `φ(s)` as a new vector.
    pub fn eval(&self, s: &[f64]) -> Result<Vec<f64>, FeatureError> {
        let mut out = vec![0.0; self.n_features(s.len())];
        self.eval_into(s, &mut out)?;
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linear_and_quadratic() {
        assert_eq!(FeatureMap::Linear.eval(&[2.0, -3.0]).unwrap(), vec![1.0, 2.0, -3.0]);
        assert_eq!(FeatureMap::Quadratic.eval(&[2.0, -3.0]).unwrap(), vec![1.0, 2.0, -3.0, 4.0, 9.0]);
    }

    #[test]
    fn rbf_grid_has_26_features_on_2d_and_peaks_at_centres() {
        let m = FeatureMap::rbf_grid(&[0.0, -3.0], &[3.0, 3.0], &[5, 5], 1.0).unwrap();
        assert_eq!(m.n_features(2), 26);
        let FeatureMap::Rbf { centres, widths, .. } = &m else { unreachable!() };
        assert_eq!(&centres[..4], &[0.0, -3.0, 0.0, -1.5]);
        assert_eq!(widths, &vec![0.75, 1.5]);
        let phi = m.eval(&[0.75, 0.0]).unwrap();
        // Centre (0.75, 0) is index 1 + 1*5 + 2.
        assert_eq!(phi[0], 1.0);
        assert_eq!(phi[1 + 5 + 2], 1.0);
        // One spacing away along dimension 0: exp(-1/2).
        assert!((phi[1 + 2] - libm::exp(-0.5)).abs() < 1e-15);
    }

    #[test]
    fn bad_input_is_an_error() {
        let m = FeatureMap::rbf_grid(&[0.0], &[1.0], &[3], 1.0).unwrap();
        assert!(m.eval(&[0.0, 1.0]).is_err());
        assert!(FeatureMap::rbf_grid(&[1.0], &[0.0], &[3], 1.0).is_err());
        assert!(FeatureMap::rbf_grid(&[0.0], &[1.0], &[0], 1.0).is_err());
        assert!(FeatureMap::rbf_grid(&[0.0], &[1.0], &[2], 0.0).is_err());
        let bad = FeatureMap::Rbf { dim: 1, centres: vec![0.0], widths: vec![-1.0] };
        assert!(bad.validate(1).is_err());
    }
}
