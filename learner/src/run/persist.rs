//! The run's writes off the iteration's critical path: each iteration's
//! rows, and for the iterations the loop checkpoints the fsyncs of both
//! tables and the checkpoint, are written by a thread of their own while
//! the next iteration runs.
//!
//! Order is what makes a run safe to kill, and it is kept: the rows of
//! iteration k are appended (and, if k is checkpointed, both tables
//! fsynced) before the checkpoint that records their lengths and digests
//! is written (atomically, see [`super::output::write_atomic`]); iteration
//! k+1 is handed over only once iteration k is written (a rendezvous
//! channel). The loop checkpoints a session's first and last iteration,
//! the one a stop ends, and otherwise at most every
//! `RunOptions::checkpoint_every` (a second by default): a checkpoint
//! holds every trial's training set, and writing one after every
//! iteration took a fifth of a one-trial run's CPU. A kill loses the
//! iterations after the last checkpoint; `curio resume` drops their rows
//! from the tables and computes them again bit for bit. The first failed
//! write ends the thread; the loop gets the error when it hands over the
//! next iteration or finishes, and the run stops with it.

use std::path::PathBuf;
use std::sync::mpsc;
use std::thread::{self, JoinHandle};

use super::checkpoint::{self, Checkpoint};
use super::output::Outputs;
use super::trial::{IterationReport, TrialState};
use super::{RunError, io_error};

/// One iteration's output: a row per trial, and the checkpoint after it.
pub(crate) struct Iteration {
    /// `(trial, episodes so far, report)` per trial, in trial order.
    pub rows: Vec<(u32, u64, IterationReport)>,
    /// The run's wall time at the end of the iteration.
    pub wall_s: f64,
    /// Every trial's state after the iteration, if it is checkpointed.
    pub trials: Option<Vec<TrialState>>,
}

/// The writer thread and the channel to it.
pub(crate) struct Persister {
    dir: PathBuf,
    tx: Option<mpsc::SyncSender<Iteration>>,
    thread: Option<JoinHandle<Result<(), RunError>>>,
}

impl Persister {
    /// Starts the writer of the run in `dir`, whose tables are `outputs` and
    /// whose checkpoints hold `config`, the experiment file as the
    /// checkpoint stores it (it does not change while the run runs).
    ///
    /// # Errors
    /// [`RunError::Io`] if the thread cannot be started.
    pub(crate) fn start(dir: PathBuf, config: String, mut outputs: Outputs) -> Result<Self, RunError> {
        let (tx, rx) = mpsc::sync_channel::<Iteration>(0);
        let at = dir.clone();
        let thread = thread::Builder::new()
            .name("run-writer".into())
            .spawn(move || {
                for it in rx {
                    for (trial, episodes, report) in &it.rows {
                        outputs.record(*trial, *episodes, report, it.wall_s)?;
                    }
                    let Some(trials) = it.trials else {
                        outputs.flush()?;
                        continue;
                    };
                    let (metrics, contexts) = outputs.sync()?;
                    checkpoint::write(
                        &dir,
                        &Checkpoint {
                            config: config.clone(),
                            trials,
                            metrics,
                            contexts,
                            elapsed_s: it.wall_s,
                        },
                    )?;
                }
                Ok(())
            })
            .map_err(io_error(&at))?;
        Ok(Self { dir: at, tx: Some(tx), thread: Some(thread) })
    }

    /// Hands over an iteration, once the previous one is on disk.
    ///
    /// # Errors
    /// The error that ended the writer, if a write failed.
    pub(crate) fn submit(&mut self, it: Iteration) -> Result<(), RunError> {
        let Some(tx) = &self.tx else { return self.finish() };
        if tx.send(it).is_err() {
            // The writer ended: a write failed.
            return self.finish();
        }
        Ok(())
    }

    /// Waits until everything handed over is on disk.
    ///
    /// # Errors
    /// The first write that failed.
    pub(crate) fn finish(&mut self) -> Result<(), RunError> {
        drop(self.tx.take());
        match self.thread.take().map(JoinHandle::join) {
            None | Some(Ok(Ok(()))) => Ok(()),
            Some(Ok(Err(e))) => Err(e),
            Some(Err(_)) => Err(io_error(&self.dir)(std::io::Error::other(
                "the run's writer thread panicked; the last checkpoint is intact, continue with `curio resume`",
            ))),
        }
    }
}

impl Drop for Persister {
    /// A run that ends with another error still leaves what it handed over
    /// on disk; a write error then is logged, the run's own error returned.
    fn drop(&mut self) {
        if self.thread.is_some()
            && let Err(e) = self.finish()
        {
            tracing::error!("writing the run's outputs failed: {e}");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experiment::ExperimentFile;

    fn toy() -> (crate::experiment::Experiment, Vec<TrialState>) {
        let text =
            std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/experiments/toy.toml"))
                .unwrap();
        let exp = ExperimentFile::from_toml(&text).unwrap().resolve().unwrap();
        let trials = vec![TrialState::new(&exp, 0).unwrap()];
        (exp, trials)
    }

    fn report(iteration: u32) -> IterationReport {
        IterationReport {
            iteration,
            train_reward_mean: -1.0,
            eval_reward_mean: -1.0,
            eval_reward_std: 0.0,
            eta: 1.0,
            kl: 0.5,
            samples: 4,
            dual: super::super::trial::DualCount::default(),
            contexts: vec![(0, vec![0.25, 0.5], -1.0)],
            excluded: Vec::new(),
        }
    }

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("curio-persist-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// A writer of the toy's run in a fresh directory `name`: the trials'
    /// states, the directory and the writer.
    fn started(name: &str) -> (Vec<TrialState>, PathBuf, Persister) {
        let (exp, trials) = toy();
        let dir = scratch(name);
        let outputs = Outputs::create(&dir, exp.context_dim()).unwrap();
        let p = Persister::start(dir.clone(), exp.file.to_toml(), outputs).unwrap();
        (trials, dir, p)
    }

    /// Iteration `i` of one trial, checkpointed with `trials` if given.
    fn iteration(i: u32, trials: Option<&[TrialState]>) -> Iteration {
        Iteration {
            rows: vec![(0, 20 * u64::from(i + 1), report(i))],
            wall_s: f64::from(i),
            trials: trials.map(<[TrialState]>::to_vec),
        }
    }

    #[test]
    fn each_iteration_reaches_the_disk_in_order_with_its_checkpoint() {
        let (trials, dir, mut p) = started("order");
        for i in 0..3 {
            p.submit(iteration(i, Some(&trials))).unwrap();
        }
        p.finish().unwrap();
        let metrics = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
        let iterations: Vec<&str> = metrics.lines().skip(1).map(|l| l.split(',').nth(1).unwrap()).collect();
        assert_eq!(iterations, ["0", "1", "2"]);
        let ck = checkpoint::read(&dir).unwrap();
        assert_eq!(ck.metrics.len, metrics.len() as u64, "the checkpoint covers every row");
        assert_eq!(ck.elapsed_s, 2.0);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Rows of iterations that are not checkpointed reach the tables; the
    /// checkpoint covers the rows up to its own iteration only, and the next
    /// one all of them.
    #[test]
    fn rows_between_checkpoints_reach_the_tables_and_the_next_checkpoint() {
        let (trials, dir, mut p) = started("between");
        let it = |i: u32, checkpoint: bool| iteration(i, checkpoint.then_some(&trials[..]));
        let rows =
            |dir: &std::path::Path| std::fs::read_to_string(dir.join("metrics.csv")).unwrap().len() as u64;
        p.submit(it(0, true)).unwrap();
        p.submit(it(1, false)).unwrap();
        // A hand-over waits until the one before it is written: iteration
        // 1's rows are in the table, iteration 0's checkpoint the latest.
        p.submit(it(2, false)).unwrap();
        let first = checkpoint::read(&dir).unwrap();
        assert_eq!(first.elapsed_s, 0.0, "only iteration 0 is checkpointed so far");
        assert!(first.metrics.len < rows(&dir), "iteration 1's row is past the checkpoint");
        p.submit(it(3, true)).unwrap();
        p.finish().unwrap();
        let last = checkpoint::read(&dir).unwrap();
        assert_eq!(last.elapsed_s, 3.0);
        assert_eq!(last.metrics.len, rows(&dir), "the last checkpoint covers every row");
        let metrics = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
        let iterations: Vec<&str> = metrics.lines().skip(1).map(|l| l.split(',').nth(1).unwrap()).collect();
        assert_eq!(iterations, ["0", "1", "2", "3"]);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_failed_write_is_returned_not_lost() {
        let (trials, dir, mut p) = started("fail");
        // A directory where the checkpoint's temporary file must go.
        std::fs::create_dir_all(dir.join("checkpoint.tmp")).unwrap();
        let it = |i| iteration(i, Some(&trials));
        p.submit(it(0)).unwrap();
        // The writer fails on the first checkpoint: the next hand-over, or
        // the finish, returns that error.
        let err = match p.submit(it(1)) {
            Err(e) => e,
            Ok(()) => p.finish().unwrap_err(),
        };
        assert!(err.to_string().contains("checkpoint.tmp"), "{err}");
        assert!(!dir.join("checkpoint.bin").exists());
        drop(p);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
