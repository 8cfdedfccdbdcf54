//! curio-worker: environments, DMPs and policy sampling.
pub mod dmp;
pub mod env;
