//! The training set: the samples the learner fits on, oldest first.
//!
//! REPS keeps the newest `M` samples (thesis §4.3; table tennis keeps 400).

use std::collections::VecDeque;

use faer::Mat;
use serde::{Deserialize, Serialize};

use crate::core::linalg::from_rows;

/// One episode as the learner sees it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    /// Context `s`.
    pub context: Vec<f64>,
    /// Action (policy parameters) `a`.
    pub action: Vec<f64>,
    /// Return `R`.
    pub reward: f64,
    /// Iteration the episode ran in.
    pub iteration: u32,
    /// Episode index within that iteration.
    pub episode: u64,
}

/// Why a sample was refused.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SampleError {
    /// The sample's dimensions differ from the set's.
    #[error(
        "sample has context dim {context} and action dim {action}, the training set holds {expected_context} and {expected_action}"
    )]
    Dims {
        /// Sample's context dimension.
        context: usize,
        /// Sample's action dimension.
        action: usize,
        /// Set's context dimension.
        expected_context: usize,
        /// Set's action dimension.
        expected_action: usize,
    },
    /// A value is NaN or infinite.
    #[error("sample of iteration {iteration}, episode {episode} has a non-finite value")]
    NonFinite {
        /// Iteration.
        iteration: u32,
        /// Episode.
        episode: u64,
    },
    /// The bound `M` is zero.
    #[error("the training set must keep at least one sample")]
    ZeroCapacity,
}

/// Samples in arrival order with the global bound "keep the newest `M`".
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainingSet {
    context_dim: usize,
    action_dim: usize,
    capacity: usize,
    samples: VecDeque<Sample>,
}

impl TrainingSet {
    /// An empty set that keeps at most `capacity` samples.
    ///
    /// # Errors
    /// If `capacity == 0`.
    pub fn new(context_dim: usize, action_dim: usize, capacity: usize) -> Result<Self, SampleError> {
        if capacity == 0 {
            return Err(SampleError::ZeroCapacity);
        }
        // The bound may be large; the set grows as samples arrive.
        Ok(Self { context_dim, action_dim, capacity, samples: VecDeque::with_capacity(capacity.min(4096)) })
    }

    /// Appends samples (in the order given, which the caller makes the
    /// episode order) and drops the oldest beyond the bound. Returns how many
    /// were dropped. Nothing is added if any sample is invalid.
    ///
    /// # Errors
    /// A sample with other dimensions or a non-finite value.
    pub fn extend(&mut self, batch: impl IntoIterator<Item = Sample>) -> Result<usize, SampleError> {
        let batch: Vec<Sample> = batch.into_iter().collect();
        for s in &batch {
            if s.context.len() != self.context_dim || s.action.len() != self.action_dim {
                return Err(SampleError::Dims {
                    context: s.context.len(),
                    action: s.action.len(),
                    expected_context: self.context_dim,
                    expected_action: self.action_dim,
                });
            }
            if !s.reward.is_finite() || s.context.iter().chain(&s.action).any(|x| !x.is_finite()) {
                return Err(SampleError::NonFinite { iteration: s.iteration, episode: s.episode });
            }
        }
        self.samples.extend(batch);
        let excess = self.samples.len().saturating_sub(self.capacity);
        self.samples.drain(..excess);
        Ok(excess)
    }

    /// Removes the samples at the given positions (oldest = 0).
    pub fn remove_positions(&mut self, positions: &[usize]) {
        let mut keep = vec![true; self.samples.len()];
        for &p in positions {
            if p < keep.len() {
                keep[p] = false;
            }
        }
        let mut i = 0;
        self.samples.retain(|_| {
            let k = keep[i];
            i += 1;
            k
        });
    }

    /// Number of samples.
    #[must_use]
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// Whether the set is empty.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// The context dimension.
    #[must_use]
    pub fn context_dim(&self) -> usize {
        self.context_dim
    }

    /// The action dimension.
    #[must_use]
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// The bound `M`.
    #[must_use]
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Samples, oldest first.
    pub fn iter(&self) -> impl ExactSizeIterator<Item = &Sample> {
        self.samples.iter()
    }

    /// Contexts as an `N × d_s` matrix.
    #[must_use]
    pub fn contexts(&self) -> Mat<f64> {
        from_rows(self.len(), self.context_dim, self.samples.iter().map(|s| s.context.iter().copied()))
    }

    /// Actions as an `N × d_a` matrix.
    #[must_use]
    pub fn actions(&self) -> Mat<f64> {
        from_rows(self.len(), self.action_dim, self.samples.iter().map(|s| s.action.iter().copied()))
    }

    /// Each sample's context and action side by side, an `N × (d_s + d_a)`
    /// matrix: the joint data of a mixture policy.
    #[must_use]
    pub fn joint(&self) -> Mat<f64> {
        from_rows(
            self.len(),
            self.context_dim + self.action_dim,
            self.samples.iter().map(|s| s.context.iter().chain(&s.action).copied()),
        )
    }

    /// Returns, oldest first.
    #[must_use]
    pub fn rewards(&self) -> Vec<f64> {
        self.samples.iter().map(|s| s.reward).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(iteration: u32, episode: u64) -> Sample {
        Sample {
            context: vec![episode as f64],
            action: vec![0.0, 1.0],
            reward: -(episode as f64),
            iteration,
            episode,
        }
    }

    #[test]
    fn keeps_the_newest_m_in_order() {
        let mut set = TrainingSet::new(1, 2, 5).unwrap();
        assert_eq!(set.extend((0..3).map(|e| sample(0, e))).unwrap(), 0);
        assert_eq!(set.extend((0..4).map(|e| sample(1, e))).unwrap(), 2);
        let kept: Vec<(u32, u64)> = set.iter().map(|s| (s.iteration, s.episode)).collect();
        assert_eq!(kept, vec![(0, 2), (1, 0), (1, 1), (1, 2), (1, 3)]);
        assert_eq!(set.rewards(), vec![-2.0, 0.0, -1.0, -2.0, -3.0]);
        assert_eq!(set.contexts()[(0, 0)], 2.0);
        set.remove_positions(&[0, 3]);
        let kept: Vec<(u32, u64)> = set.iter().map(|s| (s.iteration, s.episode)).collect();
        assert_eq!(kept, vec![(1, 0), (1, 1), (1, 3)]);
    }

    #[test]
    fn the_joint_matrix_is_each_samples_context_then_its_action() {
        let mut set = TrainingSet::new(1, 2, 5).unwrap();
        set.extend((0..3).map(|e| sample(0, e))).unwrap();
        let (joint, s, a) = (set.joint(), set.contexts(), set.actions());
        assert_eq!((joint.nrows(), joint.ncols()), (3, 3));
        for i in 0..3 {
            assert_eq!(joint[(i, 0)], s[(i, 0)]);
            assert_eq!((joint[(i, 1)], joint[(i, 2)]), (a[(i, 0)], a[(i, 1)]));
        }
        assert_eq!((joint[(2, 0)], joint[(2, 2)]), (2.0, 1.0));
    }

    #[test]
    fn invalid_samples_leave_the_set_unchanged() {
        let mut set = TrainingSet::new(1, 2, 5).unwrap();
        let mut bad = sample(0, 1);
        bad.reward = f64::NAN;
        assert!(matches!(set.extend([sample(0, 0), bad]), Err(SampleError::NonFinite { episode: 1, .. })));
        let mut wrong = sample(0, 2);
        wrong.action.pop();
        assert!(matches!(set.extend([wrong]), Err(SampleError::Dims { .. })));
        assert!(set.is_empty());
        assert_eq!(TrainingSet::new(1, 1, 0), Err(SampleError::ZeroCapacity));
    }
}
