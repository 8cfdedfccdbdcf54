//! Policy snapshots: what a worker needs to draw an episode's action.
//!
//! The learner fits policies with its own core types and converts them into
//! these plain, serialisable snapshots at its edge; the worker samples from
//! them with the episode's own random stream. Matrices are row-major `Vec<f64>`
//! and covariances travel as their lower Cholesky factor, so that sampling is
//! a matrix–vector product and needs no factorisation on the worker.
//!
//! # Canonical encoding
//!
//! [`PolicySnapshot::canonical_bytes`] gives every snapshot one byte string
//! that depends on its parameters alone, not on any codec (the wire codec
//! may change its layout; this encoding does not). The run's
//! `policy_digest` hashes it. Its parts, in this order:
//!
//! - a *count* or *dimension* (`usize`) is its value as a `u64`, 8 bytes
//!   little-endian;
//! - a *float* is its IEEE-754 bits (`f64::to_bits`) as a `u64`, 8 bytes
//!   little-endian, so `0.0` and `-0.0` differ and every bit counts;
//! - a *vector* of floats is its length (a count) followed by its entries
//!   in order (matrices are their row-major vectors);
//! - a *tag* is one byte.
//!
//! | snapshot | bytes, in order |
//! | --- | --- |
//! | `LinearGaussian` | tag `0x01`, `context_dim`, `action_dim`, feature map, `gain`, `chol` |
//! | `ConditionalGmm` | tag `0x02`, `context_dim`, `action_dim`, number of components, then per component: `log_norm` (a float), `context_mean`, `context_whitener`, `regression`, `offset`, `chol` |
//! | `Gaussian` | tag `0x03`, `mean`, `chol` |
//!
//! | feature map | bytes, in order |
//! | --- | --- |
//! | `Linear` | tag `0x01` |
//! | `Quadratic` | tag `0x02` |
//! | `Rbf` | tag `0x03`, `dim`, `centres`, `widths` |
//!
//! Every vector carries its length, so the encoding is injective even for
//! snapshots that do not validate. Changing it changes every recorded
//! digest: it is versioned only by this table.

use serde::{Deserialize, Serialize};

use crate::features::{FeatureError, FeatureMap};

/// A multivariate Gaussian `N(mean, L Lᵀ)`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GaussianSnapshot {
    /// Mean, length `d`.
    pub mean: Vec<f64>,
    /// Lower Cholesky factor of the covariance, row-major `d × d`; entries
    /// above the diagonal are zero and the diagonal is positive.
    pub chol: Vec<f64>,
}

/// Linear-Gaussian policy `a ~ N(K φ(s), L Lᵀ)` (thesis §3.2, eq. 3.13).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LinearGaussianSnapshot {
    /// Context dimension.
    pub context_dim: usize,
    /// Action dimension.
    pub action_dim: usize,
    /// The feature map `φ` of the mean (it includes the bias).
    pub features: FeatureMap,
    /// Gain `K`, row-major `action_dim × n_features`.
    pub gain: Vec<f64>,
    /// Lower Cholesky factor of `Σ`, row-major `action_dim × action_dim`.
    pub chol: Vec<f64>,
}

/// One component of a conditional Gaussian mixture `p(a|s)`, precomputed
/// from a joint component `N((s, a); μ, Σ)` with weight `π`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GmrComponent {
    /// `log π − ½ log det Σ_ss − (d_s/2) log 2π`: the log of the component's
    /// context density at its own mean, times its weight.
    pub log_norm: f64,
    /// `μ_s`, length `context_dim`.
    pub context_mean: Vec<f64>,
    /// `W = L_ss⁻¹` (lower, row-major `context_dim²`), so that
    /// `(s − μ_s)ᵀ Σ_ss⁻¹ (s − μ_s) = ‖W (s − μ_s)‖²`.
    pub context_whitener: Vec<f64>,
    /// `A = Σ_as Σ_ss⁻¹`, row-major `action_dim × context_dim`.
    pub regression: Vec<f64>,
    /// `b = μ_a − A μ_s`: the conditional mean is `A s + b`.
    pub offset: Vec<f64>,
    /// Lower Cholesky factor of `Σ_aa − A Σ_sa`, row-major `action_dim²`.
    pub chol: Vec<f64>,
}

/// Conditional Gaussian mixture policy obtained by Gaussian mixture
/// regression from a joint GMM over `(s, a)`.
///
/// `p(a|s) = Σ_k β_k(s) N(a; A_k s + b_k, L_k L_kᵀ)` with
/// `β_k(s) ∝ exp(log_norm_k − ½ ‖W_k (s − μ_s,k)‖²)`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ConditionalGmmSnapshot {
    /// Context dimension.
    pub context_dim: usize,
    /// Action dimension.
    pub action_dim: usize,
    /// The components, at least one.
    pub components: Vec<GmrComponent>,
}

/// A policy as the worker sees it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum PolicySnapshot {
    /// Linear-Gaussian in context features.
    LinearGaussian(LinearGaussianSnapshot),
    /// Conditional Gaussian mixture.
    ConditionalGmm(ConditionalGmmSnapshot),
    /// A context-free Gaussian, as LocalREPS ships for one episode.
    Gaussian(GaussianSnapshot),
}

/// Why a snapshot cannot be used.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SnapshotError {
    /// A field has the wrong length.
    #[error("{field} has {got} entries, expected {expected}")]
    Shape {
        /// Which field.
        field: &'static str,
        /// Expected length.
        expected: usize,
        /// Actual length.
        got: usize,
    },
    /// A number is NaN or infinite.
    #[error("{0} contains a non-finite number")]
    NonFinite(&'static str),
    /// A Cholesky factor is not lower-triangular with a positive diagonal.
    #[error("{0} is not a lower Cholesky factor with a positive diagonal")]
    NotCholesky(&'static str),
    /// The mixture has no component.
    #[error("the mixture has no component")]
    Empty,
    /// The feature map is unusable.
    #[error(transparent)]
    Features(#[from] FeatureError),
    /// The snapshot's dimensions differ from the task's.
    #[error(
        "policy is for context dim {policy_context} and action dim {policy_action}, the task has {task_context} and {task_action}"
    )]
    Dims {
        /// Policy's context dimension.
        policy_context: usize,
        /// Policy's action dimension.
        policy_action: usize,
        /// Task's context dimension.
        task_context: usize,
        /// Task's action dimension.
        task_action: usize,
    },
}

fn check_len(field: &'static str, v: &[f64], expected: usize) -> Result<(), SnapshotError> {
    if v.len() != expected {
        return Err(SnapshotError::Shape { field, expected, got: v.len() });
    }
    if v.iter().any(|x| !x.is_finite()) {
        return Err(SnapshotError::NonFinite(field));
    }
    Ok(())
}

fn check_lower(field: &'static str, m: &[f64], d: usize) -> Result<(), SnapshotError> {
    check_len(field, m, d * d)?;
    for i in 0..d {
        if !(m[i * d + i] > 0.0) || (i + 1..d).any(|j| m[i * d + j] != 0.0) {
            return Err(SnapshotError::NotCholesky(field));
        }
    }
    Ok(())
}

impl GaussianSnapshot {
    /// Dimension of the Gaussian.
    #[must_use]
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Checks shapes, finiteness and the Cholesky factor.
    pub fn validate(&self) -> Result<(), SnapshotError> {
        let d = self.dim();
        check_len("mean", &self.mean, d)?;
        check_lower("chol", &self.chol, d)
    }
}

/// Appends the parts of the canonical encoding (see the module docs).
struct Canonical(Vec<u8>);

impl Canonical {
    fn tag(&mut self, t: u8) {
        self.0.push(t);
    }

    fn count(&mut self, n: usize) {
        self.0.extend_from_slice(&(n as u64).to_le_bytes());
    }

    fn float(&mut self, x: f64) {
        self.0.extend_from_slice(&x.to_bits().to_le_bytes());
    }

    fn floats(&mut self, v: &[f64]) {
        self.count(v.len());
        v.iter().for_each(|&x| self.float(x));
    }

    fn features(&mut self, f: &FeatureMap) {
        match f {
            FeatureMap::Linear => self.tag(0x01),
            FeatureMap::Quadratic => self.tag(0x02),
            FeatureMap::Rbf { dim, centres, widths } => {
                self.tag(0x03);
                self.count(*dim);
                self.floats(centres);
                self.floats(widths);
            }
        }
    }
}

impl PolicySnapshot {
    /// The snapshot's canonical encoding: a fixed-order little-endian byte
    /// string of its tag, dimensions and the IEEE bits of every parameter,
    /// independent of any codec (the layout is in the module docs).
    #[must_use]
    pub fn canonical_bytes(&self) -> Vec<u8> {
        let mut out = Canonical(Vec::new());
        match self {
            Self::LinearGaussian(p) => {
                out.tag(0x01);
                out.count(p.context_dim);
                out.count(p.action_dim);
                out.features(&p.features);
                out.floats(&p.gain);
                out.floats(&p.chol);
            }
            Self::ConditionalGmm(p) => {
                out.tag(0x02);
                out.count(p.context_dim);
                out.count(p.action_dim);
                out.count(p.components.len());
                for c in &p.components {
                    out.float(c.log_norm);
                    out.floats(&c.context_mean);
                    out.floats(&c.context_whitener);
                    out.floats(&c.regression);
                    out.floats(&c.offset);
                    out.floats(&c.chol);
                }
            }
            Self::Gaussian(g) => {
                out.tag(0x03);
                out.floats(&g.mean);
                out.floats(&g.chol);
            }
        }
        out.0
    }

    /// `(context_dim, action_dim)`; a [`Gaussian`](Self::Gaussian) has no
    /// context and reports `None` for it.
    #[must_use]
    pub fn dims(&self) -> (Option<usize>, usize) {
        match self {
            Self::LinearGaussian(p) => (Some(p.context_dim), p.action_dim),
            Self::ConditionalGmm(p) => (Some(p.context_dim), p.action_dim),
            Self::Gaussian(g) => (None, g.dim()),
        }
    }

    /// Checks that the snapshot is internally consistent and fits a task with
    /// the given dimensions. Every snapshot from the outside goes through this
    /// before it is sampled.
    pub fn validate(&self, context_dim: usize, action_dim: usize) -> Result<(), SnapshotError> {
        let (pc, pa) = self.dims();
        if pa != action_dim || pc.is_some_and(|c| c != context_dim) {
            return Err(SnapshotError::Dims {
                policy_context: pc.unwrap_or(context_dim),
                policy_action: pa,
                task_context: context_dim,
                task_action: action_dim,
            });
        }
        match self {
            Self::LinearGaussian(p) => {
                p.features.validate(p.context_dim)?;
                let nf = p.features.n_features(p.context_dim);
                check_len("gain", &p.gain, p.action_dim * nf)?;
                check_lower("chol", &p.chol, p.action_dim)
            }
            Self::ConditionalGmm(p) => {
                if p.components.is_empty() {
                    return Err(SnapshotError::Empty);
                }
                let (ds, da) = (p.context_dim, p.action_dim);
                for c in &p.components {
                    if !c.log_norm.is_finite() {
                        return Err(SnapshotError::NonFinite("log_norm"));
                    }
                    check_len("context_mean", &c.context_mean, ds)?;
                    check_lower("context_whitener", &c.context_whitener, ds)?;
                    check_len("regression", &c.regression, da * ds)?;
                    check_len("offset", &c.offset, da)?;
                    check_lower("chol", &c.chol, da)?;
                }
                Ok(())
            }
            Self::Gaussian(g) => g.validate(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lg() -> PolicySnapshot {
        PolicySnapshot::LinearGaussian(LinearGaussianSnapshot {
            context_dim: 2,
            action_dim: 2,
            features: FeatureMap::Linear,
            gain: vec![0.0; 6],
            chol: vec![1.0, 0.0, 0.5, 2.0],
        })
    }

    fn hex(bytes: &[u8]) -> String {
        bytes.iter().map(|b| format!("{b:02x}")).collect()
    }

    /// The canonical encoding of one snapshot of each kind, written out by
    /// hand from the table in the module docs (`u64` and `f64` bits little
    /// endian); `0x3ff0000000000000` is 1.0, `0xbff0…` −1.0, `0x4000…` 2.0,
    /// `0x3fe0…` 0.5, `0x3fd0…` 0.25 and `0x8000…` −0.0.
    #[test]
    fn the_canonical_encoding_is_the_documented_byte_string() {
        const ONE: &str = "0100000000000000";
        const TWO: &str = "0200000000000000";
        let gaussian = PolicySnapshot::Gaussian(GaussianSnapshot { mean: vec![1.0], chol: vec![2.0] });
        let expected = ["03", ONE, "000000000000f03f", ONE, "0000000000000040"].concat();
        assert_eq!(hex(&gaussian.canonical_bytes()), expected);

        let linear = PolicySnapshot::LinearGaussian(LinearGaussianSnapshot {
            context_dim: 1,
            action_dim: 1,
            features: FeatureMap::Rbf { dim: 1, centres: vec![0.5], widths: vec![0.25] },
            gain: vec![-1.0, 0.0],
            chol: vec![1.0],
        });
        let expected = [
            "01",
            ONE,
            ONE,
            "03",
            ONE,
            ONE,
            "000000000000e03f",
            ONE,
            "000000000000d03f",
            TWO,
            "000000000000f0bf",
            "0000000000000000",
            ONE,
            "000000000000f03f",
        ]
        .concat();
        assert_eq!(hex(&linear.canonical_bytes()), expected);

        let gmm = PolicySnapshot::ConditionalGmm(ConditionalGmmSnapshot {
            context_dim: 1,
            action_dim: 1,
            components: vec![GmrComponent {
                log_norm: -0.0,
                context_mean: vec![0.5],
                context_whitener: vec![2.0],
                regression: vec![0.25],
                offset: vec![1.0],
                chol: vec![0.5],
            }],
        });
        let expected = [
            "02",
            ONE,
            ONE,
            ONE,
            "0000000000000080",
            ONE,
            "000000000000e03f",
            ONE,
            "0000000000000040",
            ONE,
            "000000000000d03f",
            ONE,
            "000000000000f03f",
            ONE,
            "000000000000e03f",
        ]
        .concat();
        assert_eq!(hex(&gmm.canonical_bytes()), expected);
    }

    #[test]
    fn the_canonical_encoding_tells_apart_what_differs() {
        let PolicySnapshot::LinearGaussian(p) = lg() else { unreachable!() };
        let quadratic = LinearGaussianSnapshot { features: FeatureMap::Quadratic, ..p.clone() };
        let mut negative_zero = p.clone();
        negative_zero.gain[0] = -0.0;
        let encodings: Vec<Vec<u8>> = [p, quadratic, negative_zero]
            .into_iter()
            .map(|p| PolicySnapshot::LinearGaussian(p).canonical_bytes())
            .collect();
        assert_ne!(encodings[0], encodings[1]);
        assert_ne!(encodings[0], encodings[2]);
        // A vector's length is part of it: moving an entry from one vector
        // to the next changes the bytes.
        let a = GaussianSnapshot { mean: vec![1.0, 2.0], chol: vec![3.0] };
        let b = GaussianSnapshot { mean: vec![1.0], chol: vec![2.0, 3.0] };
        assert_ne!(
            PolicySnapshot::Gaussian(a).canonical_bytes(),
            PolicySnapshot::Gaussian(b).canonical_bytes()
        );
    }

    #[test]
    fn validate_accepts_good_and_names_the_bad_field() {
        lg().validate(2, 2).unwrap();
        assert!(matches!(lg().validate(3, 2), Err(SnapshotError::Dims { .. })));
        let PolicySnapshot::LinearGaussian(mut p) = lg() else { unreachable!() };
        p.chol[1] = 0.1;
        let e = PolicySnapshot::LinearGaussian(p.clone()).validate(2, 2).unwrap_err();
        assert_eq!(e, SnapshotError::NotCholesky("chol"));
        p.chol = vec![1.0, 0.0, 0.5, 2.0];
        p.gain[3] = f64::NAN;
        let e = PolicySnapshot::LinearGaussian(p.clone()).validate(2, 2).unwrap_err();
        assert_eq!(e, SnapshotError::NonFinite("gain"));
        p.gain.pop();
        let e = PolicySnapshot::LinearGaussian(p).validate(2, 2).unwrap_err();
        assert!(matches!(e, SnapshotError::Shape { field: "gain", expected: 6, got: 5 }));
        let empty = PolicySnapshot::ConditionalGmm(ConditionalGmmSnapshot {
            context_dim: 1,
            action_dim: 1,
            components: vec![],
        });
        assert_eq!(empty.validate(1, 1), Err(SnapshotError::Empty));
    }
}
