//! The experiment loop: trials, dispatch, outputs, checkpoints.
//!
//! Each iteration of every trial runs the same four steps: prepare the
//! training episodes (contexts and policies), run them through the
//! [`Dispatch`] seam, absorb the results in episode order (training set,
//! policy update), then evaluate the policy mean on the trial's fixed
//! contexts. Trials are independent, so their learner steps run on up to
//! `threads` threads and their episodes share one batch; nothing a trial
//! computes depends on how many threads there are.
//!
//! A run directory holds `config.toml` (the experiment with every default
//! written out), `metrics.csv`, `contexts.csv`, `checkpoint.bin` (written
//! atomically after a session's first and last iteration and otherwise at
//! most every [`RunOptions::checkpoint_every`], see `persist`),
//! `summary.json`, `plots/` and `lock`, which the learner holds locked for
//! as long as it runs (see `rundir`).

pub mod checkpoint;
pub mod dispatch;
pub mod journal;
pub mod lease;
#[cfg(feature = "zenoh")]
pub mod net;
mod output;
mod persist;
pub mod pool;
pub mod profile;
mod progress;
mod rundir;
#[cfg(feature = "shm")]
pub mod shm;
pub mod threads;
pub mod trial;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use curio_proto::{EpisodeBatch, EpisodeResult};

pub use checkpoint::CheckpointError;
pub use dispatch::{Dispatch, DispatchError, InProcess};
pub use lease::{
    LeaseError, LeasePool, LeaseSettings, PoolProgress, RejectReason, Rejected, ResultsOutcome, TaskShape,
};
pub use output::Summary;
use trial::{Prepared, TrialError, TrialState};

use crate::experiment::{ConfigError, Experiment, ExperimentFile, Machine};

/// Why a run stopped.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RunError {
    /// The experiment is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// A trial failed.
    #[error(transparent)]
    Trial(#[from] TrialError),
    /// Episodes could not be run.
    #[error(transparent)]
    Dispatch(#[from] DispatchError),
    /// Reading or writing the run directory failed.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Cause (printed in the message).
        error: std::io::Error,
    },
    /// The checkpoint is unusable.
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// The output directory already holds a run.
    #[error(
        "{dir} already holds a run ({}); continue it with `curio resume {dir}`, replace it with --overwrite or choose another --out",
        found.join(", ")
    )]
    Exists {
        /// The directory.
        dir: String,
        /// The run outputs in it.
        found: Vec<String>,
    },
    /// Another process holds the run directory's lock.
    #[error(
        "{dir} is in use by another curio process ({}); wait for it to end or stop it",
        pid.map_or_else(|| "pid unknown".to_owned(), |p| format!("pid {p}"))
    )]
    Locked {
        /// The directory.
        dir: String,
        /// The holder's pid, as written in the lock file.
        pid: Option<u32>,
    },
    /// The output path is not a directory.
    #[error("{0} exists and is not a directory; choose another --out")]
    NotADirectory(String),
    /// A table does not match the checkpoint.
    #[error(
        "{path} {problem}: it was truncated, replaced or edited; restore it, or start the run again with `curio run --overwrite`"
    )]
    Table {
        /// The table.
        path: PathBuf,
        /// What does not match.
        problem: String,
    },
    /// `config.toml` is not the experiment the checkpoint continues.
    #[error(
        "{path} differs from the experiment this run's checkpoint continues: {}; restore it (a run continues only with the experiment it started with; only its number of iterations can change, with `curio resume DIR --iterations N`) or start a new run",
        changes.join("; ")
    )]
    ConfigChanged {
        /// `config.toml`.
        path: PathBuf,
        /// Each changed key, with its old and new value.
        changes: Vec<String>,
    },
    /// `--iterations` asks for fewer iterations than the run has done.
    #[error(
        "--iterations {asked} is less than the {done} iterations this run has done; pass at least {done}"
    )]
    Iterations {
        /// Iterations done.
        done: u32,
        /// Asked for.
        asked: u32,
    },
    /// The transport cannot run the experiment's external task.
    #[error("task {task:?} is not built in: {advice}")]
    ExternalTask {
        /// The task id.
        task: String,
        /// What to run instead.
        advice: String,
    },
    /// A built-in task with a program of its own, asked to run in process.
    #[error(
        "[task] names a program (exec) for task {task:?}, which only worker processes run; add `--transport shm \
         --workers 1` to run the program, or remove exec to run the built-in {task} in process"
    )]
    ExecInProcess {
        /// The task id.
        task: String,
    },
    /// The directory to resume holds no run.
    #[error("{0} is not a run directory (it has no config.toml)")]
    NotARun(String),
}

pub(crate) fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> RunError + '_ {
    move |error| RunError::Io { path: path.to_owned(), error }
}

/// Where episodes run.
#[derive(Clone, Debug, Default)]
#[non_exhaustive]
pub enum Transport {
    /// Worker threads in the learner's process (the embedded default).
    #[default]
    InProcess,
    /// Worker processes on this host over shared memory.
    #[cfg(feature = "shm")]
    Shm(shm::ShmSettings),
    /// Workers on other hosts over zenoh, with optional worker processes
    /// on this host in the same pool.
    #[cfg(feature = "zenoh")]
    Net(net::NetTransportSettings),
}

/// How to run.
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// Where episodes run.
    pub transport: Transport,
    /// Worker threads (and learner threads across trials).
    pub threads: usize,
    /// Draw a progress bar on stderr.
    pub progress: bool,
    /// Time the stages of every iteration and report them in the summary
    /// ([`Summary::profile`]).
    pub profile: bool,
    /// Stop after this many iterations of this invocation (for tests of
    /// resume); `None` runs to the end.
    pub stop_after: Option<u32>,
    /// [`start`]: replace the outputs of a run already in the directory
    /// (they are removed first) instead of refusing.
    pub overwrite: bool,
    /// Set to stop after the current iteration (it is finished and
    /// checkpointed, workers are told the learner is stopping); the run can
    /// be resumed. The command line sets it on SIGINT and SIGTERM.
    pub stop: Arc<AtomicBool>,
    /// The least wall time between two checkpoints ([`DEFAULT_CHECKPOINT_EVERY`];
    /// zero checkpoints every iteration). The first and the last iteration
    /// of a `start` or `resume`, and the one a stop ends, are always
    /// checkpointed; every iteration's rows reach the tables as it ends. A
    /// crash loses the iterations after the last checkpoint, which `resume`
    /// computes again bit for bit (a hardware worker's episodes come from
    /// the journal, see [`journal`]): it changes nothing a run computes.
    pub checkpoint_every: Duration,
}

/// How often a run checkpoints by default: a checkpoint writes every
/// trial's state (its whole training set) and fsyncs three files, which
/// after every iteration cost a fifth of a one-trial run's CPU and a tenth
/// of the README preset's (BENCHMARKS.md); once a second, a crash loses at
/// most a second of computing, and an iteration that takes longer (a
/// robot's) is still checkpointed as it ends.
pub const DEFAULT_CHECKPOINT_EVERY: Duration = Duration::from_secs(1);

impl Default for RunOptions {
    fn default() -> Self {
        Self {
            transport: Transport::InProcess,
            threads: 1,
            progress: false,
            profile: false,
            stop_after: None,
            overwrite: false,
            stop: Arc::new(AtomicBool::new(false)),
            checkpoint_every: DEFAULT_CHECKPOINT_EVERY,
        }
    }
}

/// The message of a caught panic.
fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| (*s).to_owned())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "no message".to_owned())
}

/// Runs `f(position, trial)` for one trial, turning a panic into
/// [`TrialError::Panicked`] naming the trial and iteration.
fn guarded<T>(
    f: &(impl Fn(usize, &mut TrialState) -> Result<T, TrialError> + Sync),
    i: usize,
    t: &mut TrialState,
) -> Result<T, TrialError> {
    let (trial, iteration) = (t.trial, t.next_iteration);
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| f(i, t))).unwrap_or_else(|payload| {
        Err(TrialError::Panicked { trial, iteration, message: panic_message(&*payload) })
    })
}

/// Runs `f(position, trial)` over the trials on up to `threads` threads,
/// keeping their order. A trial whose step panics gives
/// [`TrialError::Panicked`] (the run stops with it; the trial's state is
/// not checkpointed).
fn for_trials<T: Send>(
    trials: &mut [TrialState],
    threads: usize,
    f: impl Fn(usize, &mut TrialState) -> Result<T, TrialError> + Sync,
) -> Vec<Result<T, TrialError>> {
    if threads <= 1 || trials.len() <= 1 {
        return trials.iter_mut().enumerate().map(|(i, t)| guarded(&f, i, t)).collect();
    }
    let chunk = trials.len().div_ceil(threads);
    std::thread::scope(|scope| {
        let handles: Vec<_> = trials
            .chunks_mut(chunk)
            .enumerate()
            .map(|(c, part)| {
                let f = &f;
                scope.spawn(move || {
                    part.iter_mut().enumerate().map(|(i, t)| guarded(f, c * chunk + i, t)).collect::<Vec<_>>()
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().expect("`guarded` catches every panic of a trial step"))
            .collect()
    })
}

/// Merges the trials' prepared episodes into one batch.
fn merge(seed: u64, prepared: &[Prepared]) -> EpisodeBatch {
    let mut batch = EpisodeBatch { seed, policies: Vec::new(), episodes: Vec::new() };
    for p in prepared {
        let offset = batch.policies.len() as u32;
        batch.policies.extend(p.policies.iter().cloned());
        batch.episodes.extend(p.episodes.iter().cloned().map(|mut e| {
            e.policy += offset;
            e
        }));
    }
    batch
}

/// Runs one round: the episodes `journal` holds (a resumed hardware run)
/// are taken from it, the others go to `dispatch`; results come back
/// ordered by `(trial, episode)`.
fn run_round(
    dispatch: &mut dyn Dispatch,
    journal: &journal::Index,
    mut batch: EpisodeBatch,
    kind: journal::RoundKind,
    action_dim: usize,
) -> Result<Vec<EpisodeResult>, DispatchError> {
    dispatch.round_kind(kind);
    if journal.is_empty() {
        return dispatch.run(batch);
    }
    let filled = journal.fill(kind, &batch.episodes, &batch.policies, action_dim);
    if filled.results.is_empty() {
        return dispatch.run(batch);
    }
    tracing::info!(
        "took {} {kind} episode(s) from {} instead of running them again",
        filled.results.len(),
        journal::JOURNAL
    );
    let episodes = std::mem::take(&mut batch.episodes);
    batch.episodes = filled.to_run.iter().map(|&pos| episodes[pos].clone()).collect();
    let mut results = filled.results;
    if !batch.episodes.is_empty() {
        results.extend(dispatch.run(batch)?);
    }
    results.sort_by_key(|r| (r.trial, r.episode));
    Ok(results)
}

/// Splits results ordered by `(trial, episode)` back into per-trial lists.
fn split(results: Vec<EpisodeResult>, trials: &[TrialState]) -> Vec<Vec<EpisodeResult>> {
    let mut out: Vec<Vec<EpisodeResult>> = trials.iter().map(|_| Vec::new()).collect();
    for r in results {
        if let Some(i) = trials.iter().position(|t| t.trial == r.trial) {
            out[i].push(r);
        }
    }
    out
}

/// A run in progress: the experiment, its directory and its trials.
struct Run<'a> {
    exp: Experiment,
    dir: PathBuf,
    trials: Vec<TrialState>,
    /// Writes the tables and checkpoints.
    persister: persist::Persister,
    dispatch: &'a mut dyn Dispatch,
    options: RunOptions,
    elapsed_before: f64,
    /// The episode journal as the run found it (empty for a new run).
    journal: journal::Index,
    /// Held for the life of the run.
    _lock: rundir::RunLock,
}

/// The dispatcher `options` ask for. An external task (not built in), or
/// any task with an `exec`, is refused in process (the built-in simulator
/// would silently stand in for the program); an external task is refused
/// with worker processes to start but no `exec` to start them with.
fn open_dispatch(exp: &Experiment, options: &RunOptions) -> Result<Box<dyn Dispatch>, RunError> {
    let task = &exp.task;
    let section = &exp.file.task;
    let external = !section.is_built_in();
    let external_error = |advice: String| RunError::ExternalTask { task: task.task_id.clone(), advice };
    #[cfg(feature = "shm")]
    let exec: Vec<std::ffi::OsString> = section.exec.iter().map(Into::into).collect();
    #[cfg(feature = "shm")]
    let check_local = |workers: usize| {
        if external && workers > 0 && section.exec.is_empty() {
            return Err(external_error(format!(
                "the learner cannot start workers for it without its program: add exec = [\"PROGRAM\", \
                 \"ARG\", …] to [task], or pass --workers 0 and start workers yourself with `curio-worker \
                 --shm --run RUN_ID --task {} --env-exec PROGRAM ARG…`",
                task.task_id
            )));
        }
        Ok(())
    };
    Ok(match &options.transport {
        Transport::InProcess if !external && !section.exec.is_empty() => {
            return Err(RunError::ExecInProcess { task: task.task_id.clone() });
        }
        Transport::InProcess if external => {
            let advice = if section.exec.is_empty() {
                format!(
                    "in-process threads cannot run it; add `--transport shm --workers 0` and start workers with \
                     `curio-worker --shm --run RUN_ID --task {} --env-exec PROGRAM ARG…`, or add exec = \
                     [\"PROGRAM\", …] to [task] and run with `--transport shm --workers 1`",
                    task.task_id
                )
            } else {
                "in-process threads cannot run its program; add `--transport shm --workers 1` (the learner \
                 starts workers that run the task's exec), or `--listen tcp/0.0.0.0:7447` for workers on \
                 other hosts"
                    .to_owned()
            };
            return Err(external_error(advice));
        }
        Transport::InProcess => Box::new(InProcess::new(&task.task_id, options.threads)?),
        #[cfg(feature = "shm")]
        Transport::Shm(settings) => {
            check_local(settings.workers)?;
            let mut settings = settings.clone();
            settings.task_id.clone_from(&task.task_id);
            settings.env_exec = exec;
            Box::new(shm::ShmDispatch::open(settings, task)?)
        }
        #[cfg(feature = "zenoh")]
        Transport::Net(settings) => {
            check_local(settings.local.workers)?;
            let mut settings = settings.clone();
            settings.task_id.clone_from(&task.task_id);
            settings.local.env_exec = exec;
            Box::new(net::NetDispatch::open(settings, task)?)
        }
    })
}

/// Starts a new run of `file` in `dir` with the transport of `options`.
///
/// `dir` is created if needed and locked for the life of the run. A
/// directory that already holds run output (`config.toml`, the tables,
/// `checkpoint.bin`, `summary.json`, `plots/`) is refused unless
/// `options.overwrite`, which removes that output first.
///
/// # Errors
/// Any [`RunError`]; nothing is written for an invalid experiment.
pub fn start(file: &ExperimentFile, dir: &Path, options: RunOptions) -> Result<Summary, RunError> {
    let exp = file.resolve()?;
    exp.check_resources(options.threads, &Machine::this())?;
    // Before any worker is started for it.
    let lock = rundir::claim_fresh(dir, options.overwrite)?;
    let mut dispatch = open_dispatch(&exp, &options)?;
    start_locked(exp, dir, options, dispatch.as_mut(), lock)
}

/// Starts a new run with a given dispatcher; the directory is treated as
/// in [`start`].
///
/// # Errors
/// Any [`RunError`].
pub fn start_with(
    exp: Experiment,
    dir: &Path,
    options: RunOptions,
    dispatch: &mut dyn Dispatch,
) -> Result<Summary, RunError> {
    let lock = rundir::claim_fresh(dir, options.overwrite)?;
    start_locked(exp, dir, options, dispatch, lock)
}

fn start_locked(
    exp: Experiment,
    dir: &Path,
    options: RunOptions,
    dispatch: &mut dyn Dispatch,
    lock: rundir::RunLock,
) -> Result<Summary, RunError> {
    let config = exp.file.to_toml();
    output::write_atomic(&dir.join("config.toml"), config.as_bytes())?;
    let trials = (0..exp.file.trials).map(|t| TrialState::new(&exp, t)).collect::<Result<Vec<_>, _>>()?;
    let outputs = output::Outputs::create(dir, exp.context_dim())?;
    dispatch.attach_journal(journal::Writer::new(dir));
    let persister = persist::Persister::start(dir.to_owned(), config, outputs)?;
    let mut run = Run {
        exp,
        dir: dir.to_owned(),
        trials,
        persister,
        dispatch,
        options,
        elapsed_before: 0.0,
        journal: journal::Index::default(),
        _lock: lock,
    };
    run.go()
}

/// Continues the run in `dir` from its last checkpoint, holding the
/// directory's lock while it runs.
///
/// # Errors
/// Any [`RunError`]; [`RunError::ConfigChanged`] if `config.toml` was
/// edited since the run started.
pub fn resume(dir: &Path, options: RunOptions) -> Result<Summary, RunError> {
    resume_to(dir, None, options)
}

/// [`resume`], and with `iterations` set the run's number of iterations
/// first: more extends a finished or interrupted run, bit-identically to a
/// run started with that many; fewer (but at least those done) ends it
/// sooner. The new number is recorded in `config.toml` and the checkpoint.
///
/// The experiment `config.toml` holds must be the one the checkpoint
/// continues, key for key; only `name` (a label for plots) may differ, and
/// `iterations` only through this argument.
///
/// # Errors
/// Any [`RunError`].
pub fn resume_to(dir: &Path, iterations: Option<u32>, options: RunOptions) -> Result<Summary, RunError> {
    let lock = rundir::claim_existing(dir)?;
    let config = dir.join("config.toml");
    let text = std::fs::read_to_string(&config).map_err(io_error(&config))?;
    let written = ExperimentFile::from_toml(&text)?;
    let mut ck = checkpoint::read(dir)?;
    let ran = ExperimentFile::from_toml(&ck.config).map_err(|e| CheckpointError::Corrupt {
        path: dir.join("checkpoint.bin").display().to_string(),
        reason: format!("its experiment does not parse: {e}"),
    })?;
    let mut compared = written.clone();
    if iterations.is_some() {
        compared.iterations = ran.iterations;
    }
    let changes = config_changes(&ran, &compared);
    if !changes.is_empty() {
        return Err(RunError::ConfigChanged { path: config, changes });
    }
    let mut file = ran;
    file.name = written.name.clone();
    let done = ck.trials.iter().map(|t| t.next_iteration).max().unwrap_or(0);
    if let Some(n) = iterations {
        if n < done {
            return Err(RunError::Iterations { done, asked: n });
        }
        file.iterations = n;
    }
    let exp = file.resolve()?;
    exp.check_resources(options.threads, &Machine::this())?;
    // The tables are checked before anything is written or started.
    let (outputs, dropped) = output::Outputs::reopen(dir, &ck.metrics, &ck.contexts)?;
    if dropped > 0 {
        tracing::warn!(
            "metrics.csv had {dropped} row(s) after the last checkpoint (the run ended without one, by a crash or a \
             kill): they were dropped, and their iterations run again to the same bits"
        );
    }
    if file.iterations > done {
        // The run is not finished (any more): a summary would be stale.
        let summary = dir.join("summary.json");
        if summary.exists() {
            std::fs::remove_file(&summary).map_err(io_error(&summary))?;
        }
    }
    if file != written {
        output::write_atomic(&config, file.to_toml().as_bytes())?;
    }
    if file.to_toml() != ck.config {
        ck.config = file.to_toml();
        checkpoint::write(dir, &ck)?;
    }
    let journal = journal::Index::read(dir).map_err(|(path, error)| RunError::Io { path, error })?;
    let mut dispatch = open_dispatch(&exp, &options)?;
    dispatch.attach_journal(journal::Writer::new(dir));
    let persister = persist::Persister::start(dir.to_owned(), exp.file.to_toml(), outputs)?;
    let mut run = Run {
        exp,
        dir: dir.to_owned(),
        trials: ck.trials,
        persister,
        dispatch: dispatch.as_mut(),
        options,
        elapsed_before: ck.elapsed_s,
        journal,
        _lock: lock,
    };
    run.go()
}

/// Every key whose value differs between `old` and `new` (but `name`), as
/// "key changed from A to B".
fn config_changes(old: &ExperimentFile, new: &ExperimentFile) -> Vec<String> {
    fn walk(prefix: &str, old: &toml::Value, new: &toml::Value, out: &mut Vec<String>) {
        match (old, new) {
            (toml::Value::Table(a), toml::Value::Table(b)) => {
                let mut keys: Vec<&String> = a.keys().chain(b.keys()).collect();
                keys.sort();
                keys.dedup();
                for key in keys {
                    let path = if prefix.is_empty() { key.clone() } else { format!("{prefix}.{key}") };
                    if path == "name" {
                        continue;
                    }
                    match (a.get(key), b.get(key)) {
                        (Some(x), Some(y)) => walk(&path, x, y, out),
                        (Some(x), None) => out.push(format!("{path} = {x} was removed")),
                        (None, Some(y)) => out.push(format!("{path} = {y} was added")),
                        (None, None) => {}
                    }
                }
            }
            (a, b) if a != b => out.push(format!("{prefix} changed from {a} to {b}")),
            _ => {}
        }
    }
    let value = |f: &ExperimentFile| toml::Value::try_from(f).expect("an experiment always serialises");
    let mut out = Vec::new();
    walk("", &value(old), &value(new), &mut out);
    out
}

impl Run<'_> {
    fn go(&mut self) -> Result<Summary, RunError> {
        let started = Instant::now();
        let iterations = self.exp.file.iterations;
        let first = self.trials.iter().map(|t| t.next_iteration).min().unwrap_or(iterations);
        let last = match self.options.stop_after {
            Some(n) => (first + n).min(iterations),
            None => iterations,
        };
        let mut progress = progress::Progress::new(self.options.progress, iterations, self.trials.len());
        let threads = self.options.threads.max(1);
        // Threads left to each trial's learner step by the trials running
        // at once; it changes which thread runs a task, never the result.
        let learner_threads = (threads / self.trials.len().clamp(1, threads)).max(1);
        let exec = threads::Threads::new(learner_threads);
        let mut sums = profile::ProfileSums::default();
        let mut warned = false;
        let mut checkpointed: Option<Instant> = None;
        for iteration in first..last {
            let exp = &self.exp;
            let seed = exp.file.seed;
            let exec = &exec;
            let step = |f: &dyn Fn(&mut trial::Step<'_>) -> Result<Prepared, TrialError>| {
                let mut p = trial::StepProfile::default();
                f(&mut trial::Step { exec, profile: &mut p }).map(|r| (r, p))
            };
            let clock = Instant::now();
            let (prepared, mut stages): (Vec<Prepared>, Vec<trial::StepProfile>) =
                for_trials(&mut self.trials, threads, |_, t| step(&|s| t.prepare_training_with(exp, s)))
                    .into_iter()
                    .collect::<Result<Vec<_>, _>>()?
                    .into_iter()
                    .unzip();
            let mut learner_s = clock.elapsed().as_secs_f64();
            let clock = Instant::now();
            let action_dim = exp.task.action_dim as usize;
            let batch = merge(seed, &prepared);
            let results =
                run_round(self.dispatch, &self.journal, batch, journal::RoundKind::Train, action_dim)?;
            let results = split(results, &self.trials);
            let mut episodes_s = clock.elapsed().as_secs_f64();
            let clock = Instant::now();
            let absorbed = for_trials(&mut self.trials, threads, |i, t| {
                let mut p = trial::StepProfile::default();
                t.absorb_training_with(
                    exp,
                    &prepared[i],
                    &results[i],
                    &mut trial::Step { exec, profile: &mut p },
                )
                .map(|r| (r, p))
            })
            .into_iter()
            .collect::<Result<Vec<_>, _>>()?;
            let mut reports = Vec::with_capacity(absorbed.len());
            for (i, (report, p)) in absorbed.into_iter().enumerate() {
                reports.push(report);
                stages[i].add(&p);
            }
            let eval: Vec<(Prepared, trial::StepProfile)> =
                for_trials(&mut self.trials, threads, |_, t| step(&|s| t.prepare_evaluation_with(exp, s)))
                    .into_iter()
                    .collect::<Result<_, _>>()?;
            let mut eval_prepared = Vec::with_capacity(eval.len());
            for (i, (p, profile)) in eval.into_iter().enumerate() {
                eval_prepared.push(p);
                stages[i].add(&profile);
            }
            learner_s += clock.elapsed().as_secs_f64();
            let clock = Instant::now();
            let batch = merge(seed, &eval_prepared);
            let eval_results =
                run_round(self.dispatch, &self.journal, batch, journal::RoundKind::Eval, action_dim)?;
            let eval_results = split(eval_results, &self.trials);
            episodes_s += clock.elapsed().as_secs_f64();
            let clock = Instant::now();
            if !warned && iteration > first && learner_s > profile::LEARNER_DOMINATES * episodes_s {
                warned = true;
                tracing::warn!(
                    iteration,
                    "the learner step took {:.1} ms, {:.0}x the {:.1} ms of this iteration's episodes: more workers \
                     will not make this run faster (--threads gives the learner step more cores)",
                    1e3 * learner_s,
                    learner_s / episodes_s.max(f64::MIN_POSITIVE),
                    1e3 * episodes_s
                );
            }
            for (((t, p), r), report) in
                self.trials.iter_mut().zip(eval_prepared).zip(eval_results).zip(reports.iter_mut())
            {
                t.absorb_evaluation(p, &r, report);
            }
            let wall_s = self.elapsed_before + started.elapsed().as_secs_f64();
            let episodes: u64 = self.trials.iter().map(|t| t.episodes).sum();
            for (t, report) in self.trials.iter().zip(&reports) {
                for (episode, reason) in &report.excluded {
                    tracing::warn!(trial = t.trial, iteration, episode, "episode excluded: {reason}");
                }
            }
            progress.update(iteration, &reports, episodes, wall_s);
            // Read once: the iteration a stop ends is the one checkpointed.
            let stopping = self.options.stop.load(Ordering::SeqCst);
            let due = iteration + 1 == last
                || stopping
                || checkpointed.is_none_or(|at| at.elapsed() >= self.options.checkpoint_every);
            if due {
                checkpointed = Some(Instant::now());
            }
            // On disk while the next iteration runs (see `persist`).
            self.persister.submit(persist::Iteration {
                rows: self.trials.iter().zip(reports).map(|(t, r)| (t.trial, t.episodes, r)).collect(),
                wall_s,
                trials: due.then(|| self.trials.clone()),
            })?;
            sums.iterations += 1;
            stages.iter().for_each(|p| sums.stages.add(p));
            sums.learner += learner_s;
            sums.episodes += episodes_s;
            sums.outputs += clock.elapsed().as_secs_f64();
            if stopping {
                break;
            }
        }
        progress.finish();
        self.persister.finish()?;
        let wall_s = self.elapsed_before + started.elapsed().as_secs_f64();
        let done = self.trials.iter().all(|t| t.next_iteration >= iterations);
        self.dispatch.finish(done);
        let mut summary = Summary::of(&self.trials, wall_s, done);
        if self.options.profile {
            summary.profile = Some(sums.profile(learner_threads));
        }
        if done {
            output::write_atomic(&self.dir.join("summary.json"), summary.to_json().as_bytes())?;
            match crate::plot::run_plots(&self.dir) {
                Ok(()) => {
                    summary.plots = vec!["plots/learning_curve.png".into(), "plots/contexts.png".into()]
                }
                Err(e) => tracing::warn!("plots not written: {e}"),
            }
        }
        Ok(summary)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An external task with a program, or without (`exec`).
    fn external(exec: &str) -> ExperimentFile {
        ExperimentFile::from_toml(&format!(
            "iterations = 1\nepisodes = 4\n[task]\nid = \"arm\"\ncontext_low = [0.0]\ncontext_high = [1.0]\n\
             action_dim = 2\ninitial_mean = [0.0, 0.0]\ninitial_std = [1.0]\n{exec}\n[policy]\nlearner = \"reps\"\n\
             epsilon = 1.0\nfeatures = {{ kind = \"linear\" }}\n"
        ))
        .unwrap()
    }

    #[test]
    fn an_external_task_is_refused_in_process_and_without_a_program_to_start() {
        let dir = std::env::temp_dir().join(format!("curio-external-{}", std::process::id()));
        for (exec, advice) in [
            ("exec = [\"python3\", \"arm.py\"]", "add `--transport shm --workers 1`"),
            (
                "",
                "`--transport shm --workers 0` and start workers with `curio-worker --shm --run RUN_ID --task arm --env-exec",
            ),
        ] {
            let e = start(&external(exec), &dir, RunOptions { overwrite: true, ..RunOptions::default() })
                .unwrap_err()
                .to_string();
            assert!(e.starts_with("task \"arm\" is not built in: in-process threads cannot run"), "{e}");
            assert!(e.contains(advice), "{e}");
        }
        #[cfg(feature = "shm")]
        {
            let mut settings = shm::ShmSettings::new(&format!("test-external-{}", std::process::id()), "arm");
            settings.workers = 1;
            let options =
                RunOptions { transport: Transport::Shm(settings), overwrite: true, ..RunOptions::default() };
            let e = start(&external(""), &dir, options).unwrap_err().to_string();
            assert!(e.contains("cannot start workers for it without its program: add exec"), "{e}");
        }
        let mut port = external("exec = [\"python3\", \"toy.py\"]");
        port.task =
            crate::experiment::TaskSection { id: "toy".into(), exec: port.task.exec, ..Default::default() };
        let e = start(&port, &dir, RunOptions { overwrite: true, ..RunOptions::default() })
            .unwrap_err()
            .to_string();
        assert!(e.contains("only worker processes run") && e.contains("remove exec"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_panicking_trial_step_is_an_error_naming_the_trial_and_the_message() {
        let exp = crate::experiment::ExperimentFile::from_toml(
            "iterations = 1\nepisodes = 4\ntrials = 3\n[task]\nid = \"toy\"\n[policy]\nlearner = \"reps\"\nepsilon = 1.0\nfeatures = { kind = \"linear\" }\n",
        )
        .unwrap()
        .resolve()
        .unwrap();
        for threads in [1, 3] {
            let mut trials: Vec<TrialState> = (0..3).map(|t| TrialState::new(&exp, t).unwrap()).collect();
            trials[1].next_iteration = 4;
            let out = for_trials(&mut trials, threads, |i, t| {
                if t.trial == 1 {
                    panic!("index {} out of bounds", i + 10);
                }
                Ok(t.trial)
            });
            assert_eq!(out.len(), 3);
            assert_eq!(out[0].as_ref().unwrap(), &0);
            assert_eq!(out[2].as_ref().unwrap(), &2);
            let msg = out[1].as_ref().unwrap_err().to_string();
            assert_eq!(
                msg, "trial 1, iteration 4: the learner panicked: index 11 out of bounds",
                "{threads}"
            );
        }
    }
}
