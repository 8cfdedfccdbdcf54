//! The math core: pure, synchronous estimators and solvers.
//!
//! Nothing in here does I/O, reads the clock or touches a global random
//! number generator; randomness is passed in as a [`curio_proto::Stream`].

pub mod active_reps;
pub mod context_box;
pub mod exec;
pub(crate) mod exp;
pub mod features;
pub mod gp;
pub mod kde;
pub(crate) mod kernels;
pub(crate) mod linalg;
pub mod local_reps;
pub mod policy;
pub mod reps;
pub mod retention;
pub mod sagg_riac;
pub mod samples;
pub mod stats;
