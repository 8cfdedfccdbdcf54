//! curio-learner: the learner of curio.
//!
//! - [`core`]: the math core (REPS, LocalREPS, policies, training set),
//!   pure and synchronous.
//! - [`experiment`]: experiment files and their validation.
//! - [`run`]: the experiment loop, the dispatch seam, outputs and
//!   checkpoints.
//! - [`plot`]: PNG plots of runs.
//! - [`cli`]: the `curio` command line.
pub mod cli;
pub mod core;
pub mod experiment;
pub mod plot;
pub mod run;
pub mod show;
