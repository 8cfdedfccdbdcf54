//! curio-learner.
pub mod core;
