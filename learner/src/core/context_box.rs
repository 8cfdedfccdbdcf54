//! The context box `[low_1, high_1] × … × [low_d, high_d]`: the space every
//! context sampler (uniform, KDE, SAGG-RIAC) draws from.

use curio_proto::{BoxBounds, Stream};

/// Why a context box is unusable.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ContextBoxError {
    /// The bounds are empty or disagree in length.
    #[error("context box needs one low and one high bound per dimension (got {low} and {high})")]
    Dims {
        /// Length of `low`.
        low: usize,
        /// Length of `high`.
        high: usize,
    },
    /// A bound is not finite or `low ≥ high`.
    #[error("context box dimension {0} needs finite bounds with low < high")]
    Bounds(usize),
}

/// An axis-aligned box of contexts with finite `low < high` in every
/// dimension: a [`BoxBounds`] that is not degenerate anywhere.
#[derive(Clone, Debug, PartialEq)]
pub struct ContextBox {
    bounds: BoxBounds,
}

impl ContextBox {
    /// The box `[low, high]`.
    ///
    /// # Errors
    /// Empty or mismatched bounds, or a dimension without finite `low < high`.
    pub fn new(low: Vec<f64>, high: Vec<f64>) -> Result<Self, ContextBoxError> {
        if low.is_empty() || low.len() != high.len() {
            return Err(ContextBoxError::Dims { low: low.len(), high: high.len() });
        }
        if let Some(j) =
            (0..low.len()).find(|&j| !(low[j].is_finite() && high[j].is_finite() && low[j] < high[j]))
        {
            return Err(ContextBoxError::Bounds(j));
        }
        let bounds = BoxBounds::new(low, high).expect("checked above: equal lengths and finite low < high");
        Ok(Self { bounds })
    }

    /// The box as plain bounds.
    #[must_use]
    pub fn bounds(&self) -> &BoxBounds {
        &self.bounds
    }

    /// Number of dimensions.
    #[must_use]
    pub fn dim(&self) -> usize {
        self.bounds.dim()
    }

    /// Lower bounds.
    #[must_use]
    pub fn low(&self) -> &[f64] {
        self.bounds.low()
    }

    /// Upper bounds.
    #[must_use]
    pub fn high(&self) -> &[f64] {
        self.bounds.high()
    }

    /// `high_j − low_j`.
    #[must_use]
    pub fn width(&self, j: usize) -> f64 {
        self.high()[j] - self.low()[j]
    }

    /// Whether `low_j ≤ x_j ≤ high_j` for every dimension (`x` must have
    /// [`dim`](Self::dim) entries).
    #[must_use]
    pub fn contains(&self, x: &[f64]) -> bool {
        self.bounds.contains(x)
    }

    /// Whether `low_j ≤ v ≤ high_j`.
    #[must_use]
    pub fn contains_in(&self, j: usize, v: f64) -> bool {
        self.low()[j] <= v && v <= self.high()[j]
    }

    /// Clips `v` to `[low_j, high_j]`.
    #[must_use]
    pub fn clamp_in(&self, j: usize, v: f64) -> f64 {
        v.clamp(self.low()[j], self.high()[j])
    }

    /// A uniform draw from the box (one `uniform` per dimension, in order).
    pub fn sample_uniform(&self, stream: &mut Stream) -> Vec<f64> {
        (0..self.dim()).map(|j| stream.uniform_in(self.low()[j], self.high()[j])).collect()
    }
}

#[cfg(test)]
mod tests {
    use curio_proto::{Purpose, StreamKey};

    use super::*;

    #[test]
    fn validation_containment_and_uniform_draws() {
        assert!(ContextBox::new(vec![], vec![]).is_err());
        assert_eq!(
            ContextBox::new(vec![0.0], vec![1.0, 2.0]),
            Err(ContextBoxError::Dims { low: 1, high: 2 })
        );
        assert_eq!(ContextBox::new(vec![0.0, 1.0], vec![1.0, 1.0]), Err(ContextBoxError::Bounds(1)));
        assert_eq!(ContextBox::new(vec![f64::NAN], vec![1.0]), Err(ContextBoxError::Bounds(0)));
        let b = ContextBox::new(vec![0.0, -3.0], vec![3.0, 3.0]).unwrap();
        assert!(b.contains(&[3.0, -3.0]));
        assert!(!b.contains(&[3.0 + 1e-12, 0.0]));
        assert!(!b.contains(&[1.0]));
        assert_eq!(b.clamp_in(1, 7.0), 3.0);
        let mut s = StreamKey::new(1, 0, 0, Purpose::TEST, 0).stream();
        for _ in 0..1000 {
            assert!(b.contains(&b.sample_uniform(&mut s)));
        }
    }
}
