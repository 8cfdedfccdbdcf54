//! curio-worker: the worker side of curio.
//!
//! This crate runs episodes: it draws an episode's action from the policy the
//! learner published and simulates the task. Everything here is pure and
//! synchronous: no I/O, no clock, no global random generator and no state
//! carried from one episode to the next. Randomness arrives as a
//! [`curio_proto::Stream`] keyed by the episode.
//!
//! - [`env`](mod@env): the [`Env`] trait, [`make_env`] by task
//!   id, and the built-in tasks `toy`, `reaching`, `reaching-1d` and
//!   `table-tennis` (thesis §5).
//! - [`dmp`]: discrete dynamic movement primitives (eqs. 5.1–5.3) with a
//!   tabulated basis and imitation by ridge regression.
//! - [`exec`]: external environments: any program speaking the exec
//!   protocol (worker/PROTOCOL.md) on its stdin and stdout runs the
//!   episodes ([`exec::ExecEnv`]), behind the worker's safety envelope; and
//!   the worker's pause state ([`exec::Control`]).
//! - [`logging`]: the `tracing` subscriber of curio's processes (the
//!   worker's and the learner's), filtered by `CURIO_LOG`.
//! - [`runtime`]: [`EpisodeRunner`], which runs the episodes of a batch on
//!   one environment; every transport's worker calls it.
//! - [`sampling`]: actions and policy means from a
//!   [`PolicySnapshot`](curio_proto::PolicySnapshot), with a documented
//!   stream order.
//! - [`session`]: a worker's session with its learner over any
//!   [`WorkerLink`](curio_proto::WorkerLink): hello, leases over threads,
//!   results, heartbeats, shutdown.
//! - `serve` and `cli` (feature `shm`, on by default): the worker process,
//!   which runs the session over the shared-memory link, and the
//!   `curio-worker` command line; `connect` (feature `zenoh`, on by
//!   default) runs it over the network link to a learner on another host. With `session` they are the crate's edge:
//!   the only code here that reads the clock or touches a transport.
//!
//! **Same bits on every host.** Transcendental functions in simulators and
//! sampling come from the pure-Rust `libm` crate, never from `f64::exp`,
//! `f64::sin` and friends, which call the platform's C library and may differ
//! in the last bit between hosts. `sqrt` and `+ − × ÷` are correctly rounded
//! by IEEE 754 and are used freely; `mul_add` is not used, so results do not
//! depend on whether the target fuses multiply-adds. A test
//! (`tests/libm_only.rs`) scans the sources for the forbidden calls.

#[cfg(feature = "shm")]
pub mod cli;
#[cfg(feature = "zenoh")]
pub mod connect;
pub mod dmp;
pub mod env;
pub mod exec;
pub mod logging;
pub mod runtime;
pub mod sampling;
#[cfg(feature = "shm")]
pub mod serve;
pub mod session;

pub use env::{Env, EnvError, Outcome, make_env, task_spec};
pub use runtime::EpisodeRunner;
pub use sampling::{SampleError, Sampler};
