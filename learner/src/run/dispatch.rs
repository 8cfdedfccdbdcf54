//! The seam between the experiment loop and whatever runs episodes.
//!
//! The loop hands a [`Dispatch`] an [`EpisodeBatch`] and gets back one
//! result per episode, ordered by `(trial, episode)`. In-process threads
//! ([`InProcess`]) are the embedded default; worker processes on the same
//! host (`ShmDispatch`, feature `shm`) and remote hosts implement the same
//! trait.

use std::sync::Arc;
use std::sync::mpsc;
use std::thread;

use curio_proto::{EpisodeBatch, EpisodeResult};
use curio_worker::runtime::split_evenly;
use curio_worker::{EpisodeRunner, make_env};

/// Why a batch could not be run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DispatchError {
    /// A worker could not be started.
    #[error("could not start a worker: {0}")]
    Start(String),
    /// Workers stopped before the batch was done.
    #[error("workers stopped before the batch was done")]
    Lost,
    /// The transport failed.
    #[error("transport: {0}")]
    Transport(String),
    /// Results are missing or duplicated.
    #[error("the batch came back with {got} results for {expected} episodes")]
    Incomplete {
        /// Episodes in the batch.
        expected: usize,
        /// Results received.
        got: usize,
    },
}

/// Runs batches of episodes.
pub trait Dispatch {
    /// Runs every episode of `batch`; results come back ordered by
    /// `(trial, episode)` whatever order they finished in.
    ///
    /// # Errors
    /// [`DispatchError`] when the batch could not be completed.
    fn run(&mut self, batch: EpisodeBatch) -> Result<Vec<EpisodeResult>, DispatchError>;

    /// From now on, append every result a hardware worker sends to
    /// `journal`, fsynced before [`run`](Self::run) returns it (see
    /// `journal`). The default drops it: in-process threads run no
    /// hardware.
    fn attach_journal(&mut self, journal: super::journal::Writer) {
        let _ = journal;
    }

    /// The kind of round the next [`run`](Self::run) calls run, as the
    /// journal records it. The default does nothing.
    fn round_kind(&mut self, kind: super::journal::RoundKind) {
        let _ = kind;
    }

    /// Called once when the loop stops: `finished` when the run is complete,
    /// not when it stops early (to be resumed). Transports tell their workers
    /// here; the default does nothing.
    fn finish(&mut self, finished: bool) {
        let _ = finished;
    }
}

/// Sorts results into the order the loop reduces them in and checks that
/// every episode came back exactly once.
pub(crate) fn ordered(
    mut results: Vec<EpisodeResult>,
    expected: usize,
) -> Result<Vec<EpisodeResult>, DispatchError> {
    results.sort_by_key(|r| (r.trial, r.episode));
    results.dedup_by_key(|r| (r.trial, r.episode));
    if results.len() != expected {
        return Err(DispatchError::Incomplete { expected, got: results.len() });
    }
    Ok(results)
}

type Job = (Arc<EpisodeBatch>, std::ops::Range<usize>);

/// Worker threads in the learner's process, each with its own environment.
#[derive(Debug)]
pub struct InProcess {
    jobs: Vec<mpsc::Sender<Job>>,
    results: mpsc::Receiver<Vec<EpisodeResult>>,
    handles: Vec<thread::JoinHandle<()>>,
    inline: Option<EpisodeRunner>,
}

impl InProcess {
    /// `threads` workers on task `task_id`; with one thread episodes run
    /// on the caller's thread.
    ///
    /// # Errors
    /// [`DispatchError::Start`] if the task is unknown.
    pub fn new(task_id: &str, threads: usize) -> Result<Self, DispatchError> {
        let (result_tx, results) = mpsc::channel();
        let mut jobs = Vec::new();
        let mut handles = Vec::new();
        let mut inline = None;
        if threads <= 1 {
            inline =
                Some(EpisodeRunner::new(make_env(task_id).map_err(|e| DispatchError::Start(e.to_string()))?));
        } else {
            for i in 0..threads {
                let env = make_env(task_id).map_err(|e| DispatchError::Start(e.to_string()))?;
                let (tx, rx) = mpsc::channel::<Job>();
                let result_tx = result_tx.clone();
                let handle = thread::Builder::new()
                    .name(format!("curio-worker-{i}"))
                    .spawn(move || {
                        let mut runner = EpisodeRunner::new(env);
                        while let Ok((batch, range)) = rx.recv() {
                            runner.reset();
                            let out = runner.run(&batch, &batch.episodes[range]);
                            if result_tx.send(out).is_err() {
                                break;
                            }
                        }
                    })
                    .map_err(|e| DispatchError::Start(e.to_string()))?;
                jobs.push(tx);
                handles.push(handle);
            }
        }
        Ok(Self { jobs, results, handles, inline })
    }
}

impl Dispatch for InProcess {
    fn run(&mut self, batch: EpisodeBatch) -> Result<Vec<EpisodeResult>, DispatchError> {
        let n = batch.episodes.len();
        if let Some(runner) = &mut self.inline {
            runner.reset();
            let out = runner.run(&batch, &batch.episodes);
            return ordered(out, n);
        }
        let batch = Arc::new(batch);
        let parts = split_evenly(n, self.jobs.len());
        let sent = parts.len();
        for (job, range) in self.jobs.iter().zip(parts) {
            job.send((Arc::clone(&batch), range)).map_err(|_| DispatchError::Lost)?;
        }
        let mut all = Vec::with_capacity(n);
        for _ in 0..sent {
            all.extend(self.results.recv().map_err(|_| DispatchError::Lost)?);
        }
        ordered(all, n)
    }
}

impl Drop for InProcess {
    fn drop(&mut self) {
        self.jobs.clear();
        for h in self.handles.drain(..) {
            let _ = h.join();
        }
    }
}
