//! curio-worker: environments, DMPs and policy sampling.
