//! The worker process over shared memory: opens the shm worker link and
//! runs the [`Session`] on it.
//!
//! The link ([`ShmWorkerLink`]) draws a random mailbox and opens the node
//! `curio-worker-<run>-<mailbox>`, the inbox `Route::ToWorker(mailbox)` and
//! the outbox to the learner; the learner is alive while its node is. A
//! frame towards a learner that does not read waits at most
//! `curio_proto::shm::limits::SEND_PATIENCE` and is then dropped.

use std::sync::atomic::AtomicBool;

use curio_proto::shm::{RunId, ShmError, ShmWorkerLink};

pub use crate::session::{EpisodeCost, Exit, Options, ServeError, Session};

/// Joins run `options.run_id` over shared memory and runs its leases until
/// the session ends (see [`crate::session`]). `stop` ends it from outside.
///
/// # Errors
/// [`ServeError`] if the task is unknown, the options are unusable or shared
/// memory fails.
pub fn serve_shm(options: &Options, stop: &AtomicBool) -> Result<Exit, ServeError> {
    let session = Session::new(options)?;
    let run = RunId::new(&options.run_id).map_err(ShmError::from)?;
    let link = ShmWorkerLink::open(&run)?;
    session.run(link, stop)
}

#[cfg(test)]
#[allow(clippy::disallowed_methods)] // the clock, for a timeout
mod tests {
    use std::time::{Duration, Instant};

    use super::*;
    use crate::env::EnvError;

    #[test]
    fn bad_options_are_errors() {
        let stop = AtomicBool::new(false);
        let mut o = Options::new("run", "toy");
        o.threads = 0;
        assert!(matches!(serve_shm(&o, &stop), Err(ServeError::Options(_))));
        let o = Options::new("bad/run", "toy");
        assert!(matches!(serve_shm(&o, &stop), Err(ServeError::Shm(ShmError::InvalidRunId(_)))));
        let o = Options::new("run", "chess");
        assert!(matches!(serve_shm(&o, &stop), Err(ServeError::Env(EnvError::UnknownTask { .. }))));
    }

    #[test]
    fn a_worker_without_a_learner_gives_up_after_its_join_timeout() {
        let stop = AtomicBool::new(false);
        let mut o = Options::new(&format!("lonely-{}", std::process::id()), "toy");
        o.join_timeout = Some(Duration::from_millis(300));
        let start = Instant::now();
        assert_eq!(serve_shm(&o, &stop).unwrap(), Exit::NoLearner(Duration::from_millis(300)));
        assert!(start.elapsed() >= Duration::from_millis(300));
    }
}
