//! The math core.
