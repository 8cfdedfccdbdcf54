//! Tasks described as data.
//!
//! A [`TaskSpec`] is everything the learner needs to know about a task
//! without running it: the context box it samples contexts in, the action
//! dimension and bounds its policies live in, the initial exploration its
//! first policy starts from, and the names of the diagnostics every episode
//! reports. Built-in tasks declare theirs in the worker crate; a program
//! that runs episodes elsewhere (a remote simulator, a robot) declares its
//! own. Either way the learner reads the task's shape from this value, so
//! it never has to link the simulator.

use serde::{Deserialize, Serialize};

use crate::bounds::BoxBounds;
use crate::codec::limits::{MAX_DIAGNOSTICS, MAX_DIM, MAX_NAME_LEN};

/// A task's shape and starting point.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TaskSpec {
    /// The task id, e.g. `"reaching"`.
    pub task_id: String,
    /// The box contexts are drawn from; its dimension is the context
    /// dimension.
    pub context_box: BoxBounds,
    /// Number of action entries.
    pub action_dim: u32,
    /// The box actions must lie in, if the task has one; samplers clip to it.
    pub action_bounds: Option<BoxBounds>,
    /// Mean of the initial policy, one entry per action dimension.
    pub initial_mean: Vec<f64>,
    /// Standard deviation of the initial policy per action dimension.
    pub initial_std: Vec<f64>,
    /// Names of the diagnostics each episode reports, in order.
    pub diagnostics: Vec<String>,
}

/// Why a [`TaskSpec`] is unusable.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum TaskSpecError {
    /// The task id is empty, too long or not printable.
    #[error("task id {0:?} must be 1 to {MAX_NAME_LEN} bytes of letters, digits, '-', '_' or '.'")]
    TaskId(String),
    /// A dimension is zero or too large.
    #[error("{field} is {value}, it must lie in 1..={MAX_DIM}")]
    Dim {
        /// `"context dimension"` or `"action dimension"`.
        field: &'static str,
        /// The value given.
        value: usize,
    },
    /// A box does not have finite corners with `low <= high`.
    #[error("{field}: {reason}")]
    Bounds {
        /// Which box.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// A vector has the wrong number of entries.
    #[error("{field} has {got} entries, the action dimension is {expected}")]
    Length {
        /// Which vector.
        field: &'static str,
        /// The action dimension.
        expected: usize,
        /// Its length.
        got: usize,
    },
    /// The initial policy is not finite, has a standard deviation that is
    /// not positive, or a mean outside the action bounds.
    #[error("initial policy entry {index}: {reason}")]
    InitialPolicy {
        /// The action entry.
        index: usize,
        /// What is wrong with it.
        reason: &'static str,
    },
    /// Too many diagnostics, or a name that is empty or too long.
    #[error("diagnostics: {0}")]
    Diagnostics(String),
}

fn valid_id(id: &str) -> bool {
    !id.is_empty()
        && id.len() <= MAX_NAME_LEN
        && id.bytes().all(|b| b.is_ascii_alphanumeric() || matches!(b, b'-' | b'_' | b'.'))
}

/// Rebuilds a box through its checked constructor: a deserialised box has
/// not been through it.
fn checked_box(field: &'static str, b: &BoxBounds) -> Result<(), TaskSpecError> {
    BoxBounds::new(b.low().to_vec(), b.high().to_vec())
        .map(drop)
        .map_err(|e| TaskSpecError::Bounds { field, reason: e.to_string() })
}

impl TaskSpec {
    /// Context dimension.
    #[must_use]
    pub fn context_dim(&self) -> usize {
        self.context_box.dim()
    }

    /// Action dimension.
    #[must_use]
    pub fn action_dim(&self) -> usize {
        self.action_dim as usize
    }

    /// Checks every field: an id of at most [`MAX_NAME_LEN`] safe bytes,
    /// dimensions in `1..=MAX_DIM`, boxes with finite corners and
    /// `low <= high`, action bounds and initial policy of the action
    /// dimension, finite initial values with positive standard deviations
    /// and a mean inside the action bounds, at most [`MAX_DIAGNOSTICS`]
    /// non-empty diagnostic names.
    ///
    /// # Errors
    /// The first [`TaskSpecError`] found.
    pub fn validate(&self) -> Result<(), TaskSpecError> {
        if !valid_id(&self.task_id) {
            return Err(TaskSpecError::TaskId(self.task_id.chars().take(64).collect()));
        }
        for (field, value) in
            [("context dimension", self.context_dim()), ("action dimension", self.action_dim())]
        {
            if !(1..=MAX_DIM).contains(&value) {
                return Err(TaskSpecError::Dim { field, value });
            }
        }
        checked_box("context box", &self.context_box)?;
        let da = self.action_dim();
        if let Some(b) = &self.action_bounds {
            if b.dim() != da {
                return Err(TaskSpecError::Length { field: "action bounds", expected: da, got: b.dim() });
            }
            checked_box("action bounds", b)?;
        }
        for (field, v) in [("initial mean", &self.initial_mean), ("initial std", &self.initial_std)] {
            if v.len() != da {
                return Err(TaskSpecError::Length { field, expected: da, got: v.len() });
            }
        }
        for (index, (&m, &s)) in self.initial_mean.iter().zip(&self.initial_std).enumerate() {
            if !m.is_finite() {
                return Err(TaskSpecError::InitialPolicy { index, reason: "the mean is not finite" });
            }
            if !(s.is_finite() && s > 0.0) {
                return Err(TaskSpecError::InitialPolicy {
                    index,
                    reason: "the standard deviation must be finite and > 0",
                });
            }
            if let Some(b) = &self.action_bounds
                && !(b.low()[index] <= m && m <= b.high()[index])
            {
                return Err(TaskSpecError::InitialPolicy {
                    index,
                    reason: "the mean lies outside the action bounds",
                });
            }
        }
        if self.diagnostics.len() > MAX_DIAGNOSTICS {
            return Err(TaskSpecError::Diagnostics(format!(
                "{} names, at most {MAX_DIAGNOSTICS} are accepted",
                self.diagnostics.len()
            )));
        }
        if let Some(i) = self.diagnostics.iter().position(|d| d.is_empty() || d.len() > MAX_NAME_LEN) {
            return Err(TaskSpecError::Diagnostics(format!(
                "name {i} must be 1 to {MAX_NAME_LEN} bytes long"
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> TaskSpec {
        TaskSpec {
            task_id: "toy".into(),
            context_box: BoxBounds::new(vec![-1.0, -1.0], vec![1.0, 1.0]).unwrap(),
            action_dim: 3,
            action_bounds: Some(BoxBounds::new(vec![-2.0; 3], vec![2.0; 3]).unwrap()),
            initial_mean: vec![0.0; 3],
            initial_std: vec![1.0; 3],
            diagnostics: vec!["distance".into()],
        }
    }

    #[test]
    fn a_good_spec_validates_and_reports_its_dims() {
        let s = spec();
        s.validate().unwrap();
        assert_eq!((s.context_dim(), s.action_dim()), (2, 3));
    }

    #[test]
    fn every_bad_field_is_named() {
        type Edit = Box<dyn Fn(&mut TaskSpec)>;
        let cases: Vec<(Edit, &str)> = vec![
            (Box::new(|s| s.task_id = String::new()), "task id"),
            (Box::new(|s| s.task_id = "a b".into()), "task id"),
            (Box::new(|s| s.task_id = "x".repeat(MAX_NAME_LEN + 1)), "task id"),
            (Box::new(|s| s.action_dim = 0), "action dimension"),
            (Box::new(|s| s.action_dim = MAX_DIM as u32 + 1), "action dimension"),
            (Box::new(|s| s.context_box = BoxBounds::new(vec![], vec![]).unwrap()), "context dimension"),
            (
                Box::new(|s| s.action_bounds = Some(BoxBounds::new(vec![0.0], vec![1.0]).unwrap())),
                "action bounds",
            ),
            (Box::new(|s| s.initial_mean = vec![0.0; 2]), "initial mean"),
            (Box::new(|s| s.initial_std = vec![1.0; 4]), "initial std"),
            (Box::new(|s| s.initial_mean[1] = f64::NAN), "entry 1"),
            (Box::new(|s| s.initial_std[2] = 0.0), "entry 2"),
            (Box::new(|s| s.initial_std[0] = f64::INFINITY), "entry 0"),
            (Box::new(|s| s.initial_mean[0] = 3.0), "outside the action bounds"),
            (Box::new(|s| s.diagnostics = vec![String::new()]), "diagnostics"),
            (Box::new(|s| s.diagnostics = vec!["d".into(); MAX_DIAGNOSTICS + 1]), "diagnostics"),
        ];
        for (i, (edit, needle)) in cases.iter().enumerate() {
            let mut s = spec();
            edit(&mut s);
            let e = s.validate().expect_err(&format!("case {i} must be refused"));
            assert!(e.to_string().contains(needle), "case {i}: {e} should name {needle:?}");
        }
    }

    #[test]
    fn a_box_that_skipped_its_constructor_is_refused() {
        // What a forged wire value can hold: corners out of order.
        let forged: BoxBounds = serde_json::from_str(r#"{"low":[1.0,0.0],"high":[0.0,1.0]}"#).unwrap();
        let mut s = spec();
        s.context_box = forged;
        let e = s.validate().unwrap_err();
        assert!(e.to_string().contains("context box"), "{e}");
    }
}
