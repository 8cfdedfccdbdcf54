//! Axis-aligned boxes: context spaces and action bounds, shared by the
//! tasks that declare them and the learner that samples inside them.

use serde::{Deserialize, Serialize};

/// An axis-aligned box `[low_i, high_i]` per dimension (bounds inclusive).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BoxBounds {
    low: Vec<f64>,
    high: Vec<f64>,
}

/// Why a [`BoxBounds`] could not be built.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum BoundsError {
    /// `low` and `high` differ in length.
    #[error("low has {low} entries and high has {high}, give both the same length")]
    Length {
        /// Length of `low`.
        low: usize,
        /// Length of `high`.
        high: usize,
    },
    /// A bound pair is not finite with `low ≤ high`.
    #[error("bounds of dimension {index} are [{low}, {high}], use finite bounds with low <= high")]
    Invalid {
        /// The dimension.
        index: usize,
        /// Its lower bound.
        low: f64,
        /// Its upper bound.
        high: f64,
    },
}

impl BoxBounds {
    /// A box from its corners.
    ///
    /// # Errors
    /// If the lengths differ or a pair is not finite with `low ≤ high`.
    pub fn new(low: Vec<f64>, high: Vec<f64>) -> Result<Self, BoundsError> {
        if low.len() != high.len() {
            return Err(BoundsError::Length { low: low.len(), high: high.len() });
        }
        for (index, (&l, &h)) in low.iter().zip(&high).enumerate() {
            if !(l.is_finite() && h.is_finite() && l <= h) {
                return Err(BoundsError::Invalid { index, low: l, high: h });
            }
        }
        Ok(Self { low, high })
    }

    /// Number of dimensions.
    #[must_use]
    pub fn dim(&self) -> usize {
        self.low.len()
    }

    /// Lower corner.
    #[must_use]
    pub fn low(&self) -> &[f64] {
        &self.low
    }

    /// Upper corner.
    #[must_use]
    pub fn high(&self) -> &[f64] {
        &self.high
    }

    /// Whether `x` (of the box's dimension) lies inside, bounds included.
    #[must_use]
    pub fn contains(&self, x: &[f64]) -> bool {
        x.len() == self.dim() && x.iter().zip(&self.low).zip(&self.high).all(|((v, l), h)| l <= v && v <= h)
    }

    /// Clips every entry of `x` into the box in place (NaN stays NaN).
    pub fn clip(&self, x: &mut [f64]) {
        for ((v, &l), &h) in x.iter_mut().zip(&self.low).zip(&self.high) {
            if *v < l {
                *v = l;
            } else if *v > h {
                *v = h;
            }
        }
    }
}
