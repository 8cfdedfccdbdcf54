//! Local-activation retention of the ActiveREPS training set (thesis §4.3,
//! design §2 "Training set").
//!
//! With the samples in chronological order `s_1, …, s_N`, sample `i` is
//! deleted when the kernel activation of the newer samples around it
//! exceeds the bound `K`:
//!
//! ```text
//! Σ_{k > i, k kept} exp(−‖s_i − s_k‖² / (2 σ_d²)) > K.
//! ```
//!
//! (The printed eq. 4.8 has the inequality reversed and drops the square;
//! the text's meaning, "the oldest sample in a region where the activation
//! exceeds the threshold is deleted", is the one above.)
//!
//! **Cascade rule.** Only samples that are themselves kept count towards the
//! activation of older ones. The decision is therefore made from the newest
//! sample to the oldest: the newest is always kept (its sum is empty), and
//! each older sample is judged against the kept samples newer than it. The
//! kept set then satisfies the rule exactly (every kept sample has
//! activation ≤ K from the kept newer ones, every deleted one had > K), and
//! applying the rule again deletes nothing. In a cluster of identical
//! contexts this keeps the newest `⌊K⌋ + 1` samples: a local "keep the
//! newest K" in place of the global bound of REPS.

use faer::MatRef;

/// Why the retention rule cannot be applied.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum RetentionError {
    /// A parameter is out of range.
    #[error("invalid retention {name}: {reason}")]
    Param {
        /// Which parameter.
        name: &'static str,
        /// What is allowed.
        reason: &'static str,
    },
    /// A context is not finite.
    #[error("context of training sample {0} is not finite")]
    NonFinite(usize),
}

/// The local-activation rule with bandwidth `σ_d` and bound `K`.
#[derive(Clone, Debug, PartialEq)]
pub struct LocalActivation {
    bandwidth: f64,
    bound: f64,
}

impl LocalActivation {
    /// The rule with kernel bandwidth `σ_d > 0` (a length, in context units;
    /// the thesis uses 0.5 on reaching) and activation bound `K > 0`.
    ///
    /// # Errors
    /// If either is not finite and positive.
    pub fn new(bandwidth: f64, bound: f64) -> Result<Self, RetentionError> {
        if !(bandwidth.is_finite() && bandwidth > 0.0) {
            return Err(RetentionError::Param { name: "bandwidth", reason: "must be finite and > 0" });
        }
        if !(bound.is_finite() && bound > 0.0) {
            return Err(RetentionError::Param { name: "activation bound", reason: "must be finite and > 0" });
        }
        Ok(Self { bandwidth, bound })
    }

    /// Positions (oldest = 0, ascending) of the samples to delete, for
    /// contexts given one per row, oldest first. Pass them to
    /// `TrainingSet::remove_positions`.
    ///
    /// # Errors
    /// A non-finite context.
    pub fn deletions(&self, contexts: MatRef<'_, f64>) -> Result<Vec<usize>, RetentionError> {
        let (n, d) = (contexts.nrows(), contexts.ncols());
        if let Some(i) = (0..n).find(|&i| (0..d).any(|j| !contexts[(i, j)].is_finite())) {
            return Err(RetentionError::NonFinite(i));
        }
        let scale = 1.0 / (2.0 * self.bandwidth * self.bandwidth);
        let mut kept: Vec<usize> = Vec::with_capacity(n);
        let mut deleted = Vec::new();
        for i in (0..n).rev() {
            let activation: f64 = kept
                .iter()
                .map(|&k| {
                    let d2: f64 = (0..d).map(|j| (contexts[(i, j)] - contexts[(k, j)]).powi(2)).sum();
                    libm::exp(-d2 * scale)
                })
                .sum();
            if activation > self.bound {
                deleted.push(i);
            } else {
                kept.push(i);
            }
        }
        deleted.reverse();
        Ok(deleted)
    }
}

#[cfg(test)]
mod tests {
    use faer::Mat;
    use proptest::prelude::*;

    use super::*;

    fn contexts(rows: &[[f64; 2]]) -> Mat<f64> {
        Mat::from_fn(rows.len(), 2, |i, j| rows[i][j])
    }

    /// Hand-made set with σ_d = 0.5 (a neighbour at distance δ adds
    /// exp(−2δ²)) and K = 1.5, decided newest first:
    ///
    /// - 6 (origin) has no newer neighbour: kept. 5 (at (10, 0)): kept.
    /// - 4 (origin) sees 6: 1 ≤ 1.5, kept.
    /// - 3 (at (0.5, 0)) sees 6 and 4: 2·exp(−0.5) = 1.213 ≤ 1.5, kept.
    /// - 2 (origin) sees 6, 4 and 3: 2.607 > 1.5, deleted.
    /// - 1 (at (10, 0)) sees 5: 1, kept.
    /// - 0 (origin) sees 6, 4 and 3 (not the deleted 2): 2.607, deleted.
    #[test]
    fn deletes_exactly_the_expected_samples() {
        let c =
            contexts(&[[0.0, 0.0], [10.0, 0.0], [0.0, 0.0], [0.5, 0.0], [0.0, 0.0], [10.0, 0.0], [0.0, 0.0]]);
        let rule = LocalActivation::new(0.5, 1.5).unwrap();
        assert_eq!(rule.deletions(c.as_ref()).unwrap(), vec![0, 2]);
        // A bound just below 1.213 also deletes 3.
        let tight = LocalActivation::new(0.5, 1.2).unwrap();
        assert_eq!(tight.deletions(c.as_ref()).unwrap(), vec![0, 2, 3]);
    }

    /// With σ_d = 1/√2 (a neighbour at distance δ adds exp(−δ²)) and
    /// K = 1.5: 3 and 2 at the origin are kept, 1 at the origin sees 2 and
    /// is deleted, and 0 at 0.6 sees only the kept 2 and 3,
    /// 2·exp(−0.36) = 1.395 ≤ 1.5, so it stays. Counting the deleted 1 as
    /// well would give 2.093 and delete it.
    #[test]
    fn deleted_samples_do_not_count_for_older_ones() {
        let c = Mat::from_fn(4, 1, |i, _| if i == 0 { 0.6 } else { 0.0 });
        let rule = LocalActivation::new(std::f64::consts::FRAC_1_SQRT_2, 1.5).unwrap();
        assert_eq!(rule.deletions(c.as_ref()).unwrap(), vec![1]);
    }

    #[test]
    fn a_cluster_keeps_its_newest_floor_k_plus_one() {
        let c = Mat::from_fn(10, 1, |_, _| 3.0);
        let rule = LocalActivation::new(1.0, 3.0).unwrap();
        assert_eq!(rule.deletions(c.as_ref()).unwrap(), (0..6).collect::<Vec<_>>());
        assert_eq!(LocalActivation::new(1.0, 3.5).unwrap().deletions(c.as_ref()).unwrap().len(), 6);
    }

    #[test]
    fn bad_parameters_and_contexts_are_errors() {
        assert!(LocalActivation::new(0.0, 1.0).is_err());
        assert!(LocalActivation::new(1.0, f64::NAN).is_err());
        let c = contexts(&[[0.0, 0.0], [f64::NAN, 0.0]]);
        assert_eq!(
            LocalActivation::new(1.0, 1.0).unwrap().deletions(c.as_ref()),
            Err(RetentionError::NonFinite(1))
        );
    }

    proptest! {
        /// The kept set satisfies the rule and the rule is idempotent.
        #[test]
        fn kept_set_is_stable(
            xs in proptest::collection::vec((-2.0f64..2.0, -2.0f64..2.0), 1..60),
            bandwidth in 0.1f64..2.0,
            bound in 0.2f64..6.0,
        ) {
            let c = Mat::from_fn(xs.len(), 2, |i, j| if j == 0 { xs[i].0 } else { xs[i].1 });
            let rule = LocalActivation::new(bandwidth, bound).unwrap();
            let del = rule.deletions(c.as_ref()).unwrap();
            prop_assert!(del.windows(2).all(|w| w[0] < w[1]));
            prop_assert!(!del.contains(&(xs.len() - 1)));
            let kept: Vec<usize> = (0..xs.len()).filter(|i| !del.contains(i)).collect();
            let sub = Mat::from_fn(kept.len(), 2, |i, j| c[(kept[i], j)]);
            prop_assert!(rule.deletions(sub.as_ref()).unwrap().is_empty());
        }
    }
}
