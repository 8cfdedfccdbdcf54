//! Worker processes on the learner's host, over iceoryx2 shared memory.
//!
//! [`ShmDispatch`] is the learner's end of the shared-memory transport: the
//! protocol driver [`PoolDispatch`] over a [`ShmLearnerLink`] (the run's
//! inbox `Route::ToLearner` and one outbox per worker), and optionally the
//! worker processes it started itself. Each [`Dispatch::run`] is one round
//! of the driver's lease pool.
//!
//! # Decisions
//!
//! **The protocol lives in the pool driver.** Everything a worker and the
//! learner say to each other (hello and welcome, grants, results,
//! quarantine, liveness, shutdown) is [`PoolDispatch`]'s, over the
//! [`ShmLearnerLink`]; this module adds only what is particular to shared
//! memory on one host: the run-id lock and the worker processes it starts.
//!
//! **Who a frame is from.** Every frame carries its sender's mailbox (the
//! transport's, not the message's, idea of the sender), the link's peer id.
//! Any process of the host's user can write the run's shared memory (that
//! is how same-host IPC works), so this transport trusts the host.
//!
//! **Dead workers.** A welcomed worker whose iceoryx2 node is not among the
//! host's live nodes has departed. (So a worker must name its node
//! `worker_node_name(run, mailbox)`, as `curio-worker` does.) Dead nodes are
//! then cleaned up, so their stale ports neither count as connected nor hold
//! memory.
//!
//! **One learner per run id.** A learner claims its run id with an
//! exclusive lock on `learner-<run>.lock` in the user's state directory
//! (`curio_proto::shm::user_state_dir`) before it opens anything, and holds
//! it for its life (and removes the file when it ends in order); a second
//! learner with the same run id, started at the same moment or later,
//! refuses with the holder's pid. (Looking for a live
//! learner node first was a race both could pass.)
//!
//! **Never blocked by a worker.** Frames to a worker are dropped when its
//! buffer is full (see `curio_proto::shm`): the learner never waits for a
//! worker, and a lost lease comes back at its deadline.

use std::ffi::OsString;
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Command, Stdio};

use curio_proto::shm::{RunId, ShmError, ShmLearnerLink};
use curio_proto::{EpisodeBatch, EpisodeResult, TaskSpec};

use super::dispatch::{Dispatch, DispatchError};
use super::lease::{LeaseSettings, TaskShape};
pub use super::pool::LIVENESS_EVERY;
use super::pool::{LocalWorkers, PoolDispatch};

/// How to start a worker process: a program and the arguments before the
/// worker's own (`curio` itself with `worker`, or a `curio-worker` binary
/// with none).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct WorkerCommand {
    /// The program.
    pub program: PathBuf,
    /// Arguments before `--shm --run …`.
    pub args: Vec<OsString>,
}

/// How the shared-memory transport runs.
#[derive(Clone, Debug)]
pub struct ShmSettings {
    /// The run's id: the namespace of its services, which external workers
    /// pass as `--run`.
    pub run_id: String,
    /// The task every worker must run.
    pub task_id: String,
    /// Worker processes to start, 0 for none (external workers only).
    pub workers: usize,
    /// Threads of each started worker.
    pub worker_threads: u32,
    /// How to start a worker.
    pub command: Option<WorkerCommand>,
    /// Extra arguments for every started worker (e.g. `--sleep-us 500`).
    pub worker_args: Vec<OsString>,
    /// The program (and its arguments) every started worker runs the
    /// task's episodes with, `--env-exec PROGRAM ARG…` last on its command
    /// line; empty for a built-in task.
    pub env_exec: Vec<OsString>,
    /// Lease deadlines, sizes and quarantine; `run_id` is set from above.
    pub lease: LeaseSettings,
}

impl ShmSettings {
    /// Settings for `task_id` in run `run_id`, starting no workers.
    #[must_use]
    pub fn new(run_id: &str, task_id: &str) -> Self {
        Self {
            run_id: run_id.to_owned(),
            task_id: task_id.to_owned(),
            workers: 0,
            worker_threads: 1,
            command: None,
            worker_args: Vec::new(),
            env_exec: Vec::new(),
            lease: LeaseSettings::default(),
        }
    }
}

/// The learner's end of the shared-memory transport (module docs).
pub struct ShmDispatch {
    /// The locked claim on the run id, held for the dispatch's life.
    _claim: RunIdClaim,
    driver: PoolDispatch<ShmLearnerLink>,
}

impl std::fmt::Debug for ShmDispatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ShmDispatch").field("driver", &self.driver).finish_non_exhaustive()
    }
}

fn shm(e: ShmError) -> DispatchError {
    DispatchError::Transport(e.to_string())
}

/// A claimed run id: the locked `learner-<run>.lock`, removed again when
/// the claim is dropped (see [`claim_run_id`]).
#[derive(Debug)]
pub(crate) struct RunIdClaim {
    path: PathBuf,
    _file: std::fs::File,
}

impl Drop for RunIdClaim {
    fn drop(&mut self) {
        // Removed while still locked: a learner that opened the old file
        // and gets its lock after this sees that the path no longer names
        // it, and claims the path anew.
        let _ = std::fs::remove_file(&self.path);
    }
}

/// Whether `path` still names the open `file` (a departing holder may have
/// removed it after this process opened it).
fn names(path: &std::path::Path, file: &std::fs::File) -> bool {
    use std::os::unix::fs::MetadataExt;
    match (std::fs::metadata(path), file.metadata()) {
        (Ok(a), Ok(b)) => (a.dev(), a.ino()) == (b.dev(), b.ino()),
        _ => false,
    }
}

/// Claims `run` for this process: an exclusive advisory lock on
/// `learner-<run>.lock` in the user's state directory, with this process's
/// id inside, held as long as the returned claim lives (the kernel drops
/// the lock when the process dies, however it dies; a claim dropped in
/// order also removes the file). Two learners started at the same moment
/// cannot both get it.
///
/// # Errors
/// [`DispatchError::Start`] naming the holder's pid if another learner
/// holds the run id, or the file if it cannot be locked.
pub(crate) fn claim_run_id(run: &RunId) -> Result<RunIdClaim, DispatchError> {
    use super::rundir::{PidLockError, lock_with_pid};
    let dir = curio_proto::shm::user_state_dir()
        .map_err(|e| DispatchError::Start(format!("cannot use the directory for run-id locks: {e}")))?;
    let path = dir.join(format!("learner-{}.lock", run.as_str()));
    // A holder that leaves removes the file it locked; a lock won on such a
    // removed file claims nothing, so open the path again. Each round is a
    // holder that left in between, so a few rounds are plenty.
    for _ in 0..16 {
        match lock_with_pid(&path) {
            Ok(file) if !names(&path, &file) => {}
            Ok(file) => return Ok(RunIdClaim { path, _file: file }),
            Err(PidLockError::Held(pid)) => {
                let holder = pid.map_or_else(|| "unknown".to_owned(), |p| p.to_string());
                return Err(DispatchError::Start(format!(
                    "another learner (pid {holder}) is running with run id {:?}; choose another run id or \
                     stop it",
                    run.as_str()
                )));
            }
            Err(PidLockError::Io(e)) => {
                return Err(DispatchError::Start(format!("cannot lock {}: {e}", path.display())));
            }
        }
    }
    Err(DispatchError::Start(format!(
        "{} keeps being removed while this learner claims it; another program is changing {}",
        path.display(),
        dir.display()
    )))
}

/// Starts `settings.workers` worker processes of the run into `local`.
///
/// # Errors
/// [`DispatchError::Start`] if a worker cannot be started.
pub(crate) fn start_workers(settings: &ShmSettings, local: &mut LocalWorkers) -> Result<(), DispatchError> {
    if settings.workers == 0 {
        return Ok(());
    }
    let command = match &settings.command {
        Some(c) => c.clone(),
        None => WorkerCommand {
            program: std::env::current_exe().map_err(|e| DispatchError::Start(e.to_string()))?,
            args: vec!["worker".into()],
        },
    };
    for i in 0..settings.workers {
        let name = format!("local-{i}");
        let child = Command::new(&command.program)
            .args(&command.args)
            .args(["--shm", "--quiet", "--run", &settings.run_id, "--task", &settings.task_id])
            .arg("--threads")
            .arg(settings.worker_threads.to_string())
            .arg("--name")
            .arg(&name)
            .args(["--join-timeout", "60"])
            .args(&settings.worker_args)
            .args(if settings.env_exec.is_empty() { None } else { Some("--env-exec") })
            .args(&settings.env_exec)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            // Its own process group: a Ctrl-C meant for the learner does
            // not reach the workers, which the learner stops after the
            // iteration.
            .process_group(0)
            .spawn()
            .map_err(|e| DispatchError::Start(format!("cannot start {}: {e}", command.program.display())))?;
        local.push(child, name);
    }
    Ok(())
}

impl ShmDispatch {
    /// Opens the run's services and starts `settings.workers` worker
    /// processes for `task`, the experiment's task as data: workers are
    /// checked against its shape, and the learner never runs the task.
    ///
    /// # Errors
    /// [`DispatchError::Start`] for settings of another task, a bad run id, a run id
    /// another live learner uses, or a worker that cannot be started;
    /// [`DispatchError::Transport`] if shared memory fails.
    pub fn open(settings: ShmSettings, task: &TaskSpec) -> Result<Self, DispatchError> {
        let run = RunId::new(&settings.run_id).map_err(|e| DispatchError::Start(e.to_string()))?;
        if settings.task_id != task.task_id {
            return Err(DispatchError::Start(format!(
                "the shm settings name task {:?} but the experiment describes task {:?}; pass the \
                 experiment's task",
                settings.task_id, task.task_id
            )));
        }
        let mut lease = settings.lease.clone();
        lease.run_id = settings.run_id.clone();
        // Node names are not unique in iceoryx2, and looking for a live
        // learner first is a race: claim the run id with a lock instead.
        let claim = claim_run_id(&run)?;
        let link = ShmLearnerLink::open(&run).map_err(shm)?;
        let program = if settings.env_exec.is_empty() && curio_worker::task_spec(&task.task_id).is_err() {
            " --env-exec PROGRAM ARG…"
        } else {
            ""
        };
        let hint = format!(
            "start one with `curio-worker --shm --run {} --task {}{program}`",
            run.as_str(),
            settings.task_id
        );
        let mut driver = PoolDispatch::new(link, TaskShape::from(task), lease, hint)?;
        start_workers(&settings, driver.local_workers())?;
        Ok(Self { _claim: claim, driver })
    }

    /// Workers that may be leased episodes now.
    #[must_use]
    pub fn active_workers(&self) -> usize {
        self.driver.active_workers()
    }
}

impl Dispatch for ShmDispatch {
    fn run(&mut self, batch: EpisodeBatch) -> Result<Vec<EpisodeResult>, DispatchError> {
        self.driver.run(batch)
    }

    fn attach_journal(&mut self, journal: super::journal::Writer) {
        self.driver.attach_journal(journal);
    }

    fn round_kind(&mut self, kind: super::journal::RoundKind) {
        self.driver.round_kind(kind);
    }

    fn finish(&mut self, finished: bool) {
        self.driver.finish(finished);
    }
}

impl Drop for ShmDispatch {
    fn drop(&mut self) {
        // Stop the workers before the run id is given up.
        self.driver.finish(false);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_id_is_claimed_once_and_its_lock_file_goes_with_the_claim() {
        let run = RunId::new(&format!("test-claim-{}", std::process::id())).unwrap();
        let first = claim_run_id(&run).unwrap();
        let path = first.path.clone();
        assert_eq!(std::fs::read_to_string(&path).unwrap().trim(), std::process::id().to_string());
        let e = claim_run_id(&run).unwrap_err().to_string();
        assert!(e.contains(&format!("pid {}", std::process::id())), "{e}");
        drop(first);
        assert!(!path.exists(), "the lock file is removed with the claim");
        // A file that lost its name while this process held it open (what a
        // departing holder does) claims nothing: the path is claimed anew.
        let stale = std::fs::File::create(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        let again = claim_run_id(&run).unwrap();
        assert!(names(&again.path, &again._file) && !names(&path, &stale));
        drop(again);
        assert!(!path.exists());
    }

    #[test]
    fn started_workers_run_the_task_s_program_last_on_their_command_line() {
        let out = std::env::temp_dir().join(format!("curio-argv-{}", std::process::id()));
        let mut settings = ShmSettings::new("argv-run", "arm");
        settings.workers = 1;
        // A "worker" that writes its arguments, one a line.
        settings.command = Some(WorkerCommand {
            program: "/bin/sh".into(),
            args: vec!["-c".into(), format!("printf '%s\\n' \"$@\" > {}", out.display()).into(), "sh".into()],
        });
        settings.worker_args = vec!["--hardware".into()];
        settings.env_exec = vec!["python3".into(), "/lab/arm.py".into(), "--fast".into()];
        let mut local = LocalWorkers::default();
        start_workers(&settings, &mut local).unwrap();
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
        while !local.reap_and_all_exited() {
            assert!(std::time::Instant::now() < deadline, "the fake worker did not exit");
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        let args = std::fs::read_to_string(&out).unwrap();
        let _ = std::fs::remove_file(&out);
        let args: Vec<&str> = args.lines().collect();
        assert_eq!(&args[..5], ["--shm", "--quiet", "--run", "argv-run", "--task"], "{args:?}");
        assert_eq!(
            args[args.len() - 5..],
            ["--hardware", "--env-exec", "python3", "/lab/arm.py", "--fast"],
            "{args:?}"
        );
    }

    #[test]
    fn a_task_described_as_data_needs_no_simulator_in_the_learner() {
        let mut spec = curio_worker::task_spec("toy").unwrap();
        spec.task_id = "remote-sim".into();
        assert!(curio_worker::make_env("remote-sim").is_err(), "not a built-in task");
        let run_id = format!("test-spec-{}", std::process::id());
        let dispatch = ShmDispatch::open(ShmSettings::new(&run_id, "remote-sim"), &spec).unwrap();
        assert_eq!(dispatch.driver.shape(), &TaskShape::from(&spec));
        assert_eq!(dispatch.driver.shape().action_dim, 3);
        drop(dispatch);

        let e = ShmDispatch::open(ShmSettings::new(&run_id, "toy"), &spec).unwrap_err();
        assert!(e.to_string().contains("pass the experiment's task"), "{e}");
    }
}
