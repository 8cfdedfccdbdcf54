//! Workers on other hosts over zenoh, alone or with local worker processes
//! in one pool.
//!
//! [`NetDispatch`] is the learner's end of a cluster: the protocol driver
//! [`PoolDispatch`] over a [`NetLearnerLink`] (the learner is a zenoh
//! router listening on explicit endpoints), or over the pair of that link
//! and a [`ShmLearnerLink`] when the learner also starts worker processes
//! on its own host. Both kinds of worker take part in the same lease pool,
//! under the same rules; which worker ran an episode never shows in the
//! results.
//!
//! # Decisions
//!
//! **The run id names the run on the network.** It defaults to the run
//! directory's name, so `curio resume DIR --listen …` comes back under the
//! same keys and the workers that waited rejoin by themselves.
//!
//! **Policies are published.** The network link fans out: each
//! iteration's snapshots go to every worker in one publication, and leases
//! carry episode indices and contexts only. A worker that missed the
//! publication asks for it.
//!
//! **Waiting for workers.** The first round waits until `min_workers`
//! workers have joined, so a run started before its workers does not hand
//! everything to the first one that arrives.

use curio_proto::net::{NetLearnerLink, NetSettings};
#[cfg(feature = "shm")]
use curio_proto::shm::ShmLearnerLink;
use curio_proto::{EpisodeBatch, EpisodeResult, RunId, TaskSpec};

use super::dispatch::{Dispatch, DispatchError};
use super::lease::{LeaseSettings, TaskShape};
use super::pool::PoolDispatch;
#[cfg(feature = "shm")]
use super::shm::{RunIdClaim, ShmSettings, claim_run_id, start_workers};

/// How the cluster transport runs.
#[derive(Clone, Debug)]
pub struct NetTransportSettings {
    /// The run's id: the namespace of its keys, which workers may pass as
    /// `--run`.
    pub run_id: String,
    /// The task every worker must run.
    pub task_id: String,
    /// The zenoh endpoints and configuration file.
    pub net: NetSettings,
    /// Worker processes to start on this host over shared memory, in the
    /// same pool (`workers == 0`: none).
    #[cfg(feature = "shm")]
    pub local: ShmSettings,
    /// Workers that must have joined before the first iteration.
    pub min_workers: u32,
    /// Lease deadlines, sizes and quarantine; `run_id` is set from above.
    pub lease: LeaseSettings,
}

impl NetTransportSettings {
    /// Settings for `task_id` in run `run_id` listening on `endpoints`,
    /// starting no local workers and waiting for one worker.
    #[must_use]
    pub fn new(run_id: &str, task_id: &str, endpoints: &[&str]) -> Self {
        Self {
            run_id: run_id.to_owned(),
            task_id: task_id.to_owned(),
            net: NetSettings::with_endpoints(endpoints),
            #[cfg(feature = "shm")]
            local: ShmSettings::new(run_id, task_id),
            min_workers: 1,
            lease: LeaseSettings::default(),
        }
    }
}

/// The learner's end of a cluster (module docs).
pub struct NetDispatch {
    driver: Box<dyn Dispatch>,
    /// Held for the dispatch's life (dropped after the driver).
    #[cfg(feature = "shm")]
    _claim: RunIdClaim,
}

impl std::fmt::Debug for NetDispatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NetDispatch").finish_non_exhaustive()
    }
}

fn start(e: impl std::fmt::Display) -> DispatchError {
    DispatchError::Start(e.to_string())
}

impl NetDispatch {
    /// Opens the learner's router session for `task` (and the shared-memory
    /// services and worker processes of `settings.local`).
    ///
    /// # Errors
    /// [`DispatchError::Start`] for settings of another task, a bad run id,
    /// an endpoint that cannot be listened on, a run id another learner on
    /// this host uses, or a worker that cannot be started.
    pub fn open(settings: NetTransportSettings, task: &TaskSpec) -> Result<Self, DispatchError> {
        let run = RunId::new(&settings.run_id).map_err(start)?;
        if settings.task_id != task.task_id {
            return Err(DispatchError::Start(format!(
                "the network settings name task {:?} but the experiment describes task {:?}; pass the \
                 experiment's task",
                settings.task_id, task.task_id
            )));
        }
        let mut lease = settings.lease.clone();
        lease.run_id = settings.run_id.clone();
        lease.min_workers = u16::try_from(settings.min_workers).unwrap_or(u16::MAX);
        let endpoints = settings.net.endpoints.join(", ");
        let hint = format!(
            "start one with `curio-worker --connect {} --task {}`",
            settings.net.endpoints.first().map_or("tcp/HOST:7447", String::as_str),
            settings.task_id
        );
        // The claim comes first: a second learner with this run id on this
        // host refuses before it listens.
        #[cfg(feature = "shm")]
        let claim = claim_run_id(&run)?;
        let net = NetLearnerLink::open(&run, &settings.net)
            .map_err(|e| DispatchError::Start(format!("listening on {endpoints}: {e}")))?;
        let shape = TaskShape::from(task);
        #[cfg(feature = "shm")]
        let driver: Box<dyn Dispatch> = if settings.local.workers > 0 {
            let shm = ShmLearnerLink::open(&run).map_err(start)?;
            let mut local = settings.local.clone();
            local.run_id.clone_from(&settings.run_id);
            local.task_id.clone_from(&settings.task_id);
            let mut driver = PoolDispatch::new(curio_proto::link::Pair::new(shm, net), shape, lease, hint)?;
            start_workers(&local, driver.local_workers())?;
            Box::new(driver)
        } else {
            Box::new(PoolDispatch::new(net, shape, lease, hint)?)
        };
        #[cfg(not(feature = "shm"))]
        let driver: Box<dyn Dispatch> = Box::new(PoolDispatch::new(net, shape, lease, hint)?);
        Ok(Self {
            driver,
            #[cfg(feature = "shm")]
            _claim: claim,
        })
    }
}

impl Dispatch for NetDispatch {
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

impl Drop for NetDispatch {
    fn drop(&mut self) {
        // Stop the workers before the run id is given up.
        self.driver.finish(false);
    }
}
