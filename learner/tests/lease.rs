//! The lease pool driven end to end by simulated workers that pull leases,
//! run them with the real `toy` task, and die, leave, duplicate, dawdle or
//! send garbage: random interleavings (proptest) and a whole experiment run
//! whose digest must match in-process dispatch.

use std::path::{Path, PathBuf};

use curio_learner::experiment::ExperimentFile;
use curio_learner::run::{self, Dispatch, DispatchError, LeasePool, LeaseSettings, RunOptions, TaskShape};
use curio_proto::{
    ActionMode, EpisodeBatch, EpisodeResult, EpisodeSpec, GaussianSnapshot, Hello, Lease, PolicySnapshot,
    Results, WorkerId,
};
use curio_worker::{EpisodeRunner, make_env};
use proptest::prelude::*;

fn toy_shape() -> TaskShape {
    TaskShape::of(make_env("toy").unwrap().as_ref())
}

fn hello(capacity: u32) -> Hello {
    curio_worker::runtime::hello(make_env("toy").unwrap().as_ref(), "sim", capacity, false)
}

fn join(pool: &mut LeasePool, capacity: u32) -> WorkerId {
    pool.hello(&hello(capacity), &toy_shape()).unwrap().worker_id
}

/// What a worker does with a lease: rebuild the batch from the lease alone
/// and run it.
fn run_lease(runner: &mut EpisodeRunner, lease: &Lease) -> Vec<EpisodeResult> {
    // The pool sends every policy inline.
    runner.run_lease(lease, &|id| panic!("the pool sends policies inline, got {id:?}"))
}

fn results(worker: WorkerId, lease: &Lease, results: Vec<EpisodeResult>) -> Results {
    Results { worker_id: worker, lease_id: lease.lease_id, learner_token: 0, results }
}

/// Two trials of toy episodes, two policies each, the last one of a trial
/// run at the mean.
fn batch(seed: u64, episodes: u64) -> EpisodeBatch {
    let policies = (0..4)
        .map(|i| {
            PolicySnapshot::Gaussian(GaussianSnapshot {
                mean: vec![0.1 * f64::from(i), -0.2, 0.3],
                chol: vec![0.4, 0.0, 0.0, 0.1, 0.3, 0.0, 0.0, 0.0, 0.2],
            })
        })
        .collect();
    let specs = (0..2u32)
        .flat_map(|trial| {
            (0..episodes).map(move |episode| EpisodeSpec {
                trial,
                iteration: 5,
                episode,
                context: vec![0.9 - 0.1 * episode as f64, 0.3 * f64::from(trial) - 0.2],
                policy: 2 * trial + (episode % 2) as u32,
                mode: if episode + 1 == episodes { ActionMode::Mean } else { ActionMode::Sample },
            })
        })
        .collect();
    EpisodeBatch { seed, policies, episodes: specs }
}

fn in_order(b: &EpisodeBatch) -> Vec<EpisodeResult> {
    let mut out = EpisodeRunner::new(make_env("toy").unwrap()).run(b, &b.episodes);
    out.sort_by_key(|r| (r.trial, r.episode));
    out
}

#[derive(Clone, Debug)]
enum Op {
    /// A worker asks for work.
    Request { slot: usize, max: u32 },
    /// A worker reports one of its leases (all of it or its first half),
    /// and may keep it to report again (a duplicate).
    Report { slot: usize, pick: usize, half: bool, keep: bool },
    /// A worker sends a malformed or misaddressed result.
    Garbage { slot: usize, pick: usize, kind: u8 },
    /// The transport loses the worker; a new one joins in its slot. The
    /// old one's leases may still be reported (it was only partitioned).
    Die { slot: usize },
    /// The worker leaves; a new one joins in its slot.
    Leave { slot: usize },
    /// Time passes and due leases expire.
    Tick { ms: u64 },
}

fn op() -> impl Strategy<Value = Op> {
    let slot = 0..3usize;
    prop_oneof![
        4 => (slot.clone(), 1..6u32).prop_map(|(slot, max)| Op::Request { slot, max }),
        4 => (slot.clone(), 0..4usize, any::<bool>(), any::<bool>())
            .prop_map(|(slot, pick, half, keep)| Op::Report { slot, pick, half, keep }),
        1 => (slot.clone(), 0..4usize, 0..5u8).prop_map(|(slot, pick, kind)| Op::Garbage { slot, pick, kind }),
        1 => slot.clone().prop_map(|slot| Op::Die { slot }),
        1 => slot.prop_map(|slot| Op::Leave { slot }),
        2 => (1..80u64).prop_map(|ms| Op::Tick { ms }),
    ]
}

/// A simulated worker slot: the current worker and every lease any worker
/// of the slot was granted and has not reported for good.
struct Slot {
    id: WorkerId,
    held: Vec<(WorkerId, Lease)>,
}

fn corrupt(mut r: Vec<EpisodeResult>, kind: u8) -> Vec<EpisodeResult> {
    let first = &mut r[0];
    match kind {
        0 => {
            if let Ok(o) = &mut first.outcome {
                o.reward = f64::NAN;
            } else {
                first.action = vec![f64::NAN; 3];
            }
        }
        1 => first.action.push(1.0),
        2 => first.episode += 1000,
        _ => first.iteration += 1,
    }
    r
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(96))]

    /// Whatever the workers do, every episode ends with exactly one result,
    /// the same as running the batch in order; quarantine follows the count
    /// of rejected results. (The pool checks its own bookkeeping after every
    /// call in debug builds.)
    #[test]
    fn any_interleaving_gives_the_in_order_results(
        seed in 0..1000u64,
        episodes in 1..9u64,
        tolerated in 0..4u32,
        ops in prop::collection::vec(op(), 0..60),
    ) {
        let b = batch(seed, episodes);
        let reference = in_order(&b);
        let settings = LeaseSettings {
            lease_deadline_ms: 50,
            max_episodes_per_lease: 4,
            bad_results_before_quarantine: tolerated,
            ..LeaseSettings::default()
        };
        let mut pool = LeasePool::new(b.clone(), settings).unwrap();
        let mut runner = EpisodeRunner::new(make_env("toy").unwrap());
        let mut slots: Vec<Slot> =
            (0..3).map(|_| Slot { id: join(&mut pool, 4), held: Vec::new() }).collect();
        let mut bad: std::collections::BTreeMap<WorkerId, usize> = Default::default();
        let mut now = 0u64;
        for op in ops {
            match op {
                Op::Request { slot, max } => {
                    let s = &mut slots[slot];
                    let leases = pool.request(s.id, max, now);
                    prop_assert!(leases.iter().map(|l| l.episodes.len()).sum::<usize>() <= max.min(4) as usize);
                    s.held.extend(leases.into_iter().map(|l| (s.id, l)));
                }
                Op::Report { slot, pick, half, keep } => {
                    let s = &mut slots[slot];
                    if s.held.is_empty() {
                        continue;
                    }
                    let i = pick % s.held.len();
                    let (sender, lease) = s.held[i].clone();
                    let mut r = run_lease(&mut runner, &lease);
                    if half {
                        r.truncate(r.len().div_ceil(2));
                    }
                    let out = pool.results(sender, &results(sender, &lease, r), now);
                    prop_assert!(out.rejected.is_empty(), "{:?}", out.rejected);
                    if !keep {
                        s.held.remove(i);
                    }
                }
                Op::Garbage { slot, pick, kind } => {
                    let s = &slots[slot];
                    let Some((owner, lease)) = s.held.get(pick % s.held.len().max(1)).cloned() else {
                        continue;
                    };
                    let mut good = run_lease(&mut runner, &lease);
                    good.truncate(1);
                    // Kind 4: the slot's current worker reports a lease it does
                    // not hold (or, if it does, forges another sender).
                    let (sender, msg) = match kind {
                        4 if owner != s.id => (s.id, results(s.id, &lease, good)),
                        4 => (s.id, results(WorkerId(u64::MAX), &lease, good)),
                        k => (owner, results(owner, &lease, corrupt(good, k))),
                    };
                    let out = pool.results(sender, &msg, now);
                    prop_assert_eq!(out.accepted + out.duplicates, 0);
                    let n = bad.entry(sender).or_default();
                    let before = *n;
                    *n += out.rejected.len();
                    let limit = tolerated as usize;
                    let quarantined = pool.quarantine_reason(sender).is_some();
                    prop_assert_eq!(quarantined, *n > limit, "{} bad results", *n);
                    prop_assert_eq!(out.quarantined.is_some(), before <= limit && *n > limit);
                    if quarantined {
                        prop_assert!(pool.request(sender, 4, now).is_empty());
                    }
                }
                Op::Die { slot } => {
                    pool.dead(slots[slot].id);
                    slots[slot].id = join(&mut pool, 4);
                }
                Op::Leave { slot } => {
                    pool.leave(slots[slot].id);
                    slots[slot].id = join(&mut pool, 4);
                }
                Op::Tick { ms } => {
                    now += ms;
                    pool.expire(now);
                }
            }
        }
        // An honest worker finishes whatever is left; expiry frees what the
        // others still hold.
        let finisher = join(&mut pool, 4);
        for _ in 0..1000 {
            if pool.is_complete() {
                break;
            }
            now += 1000;
            pool.expire(now);
            for lease in pool.request(finisher, 4, now) {
                let out = pool.results(finisher, &results(finisher, &lease, run_lease(&mut runner, &lease)), now);
                prop_assert!(out.rejected.is_empty());
            }
        }
        prop_assert!(pool.is_complete());
        let p = pool.progress();
        prop_assert_eq!(p.accepted as usize, reference.len(), "each episode accepted exactly once");
        prop_assert_eq!(pool.into_results().unwrap(), reference);
    }
}

/// How a simulated worker misbehaves, deterministically.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Habit {
    /// Every third lease it is granted dies with it; a new worker joins on
    /// the next tick.
    Dies,
    /// Reports every lease twice.
    Echoes,
    /// Reports each lease only after its deadline.
    Dawdles,
    /// Sends one result with a NaN reward per lease, then the right ones.
    Garbles,
}

struct SimWorker {
    habit: Habit,
    id: Option<WorkerId>,
    runner: EpisodeRunner,
    held: Vec<(u64, Lease)>,
    granted: u64,
}

/// A dispatcher over a [`LeasePool`] and four simulated workers with bad
/// habits, on a simulated clock of 10 ms ticks.
struct Cluster {
    pool: Option<LeasePool>,
    settings: LeaseSettings,
    workers: Vec<SimWorker>,
    now: u64,
    deaths: u64,
}

impl Cluster {
    fn new(settings: LeaseSettings) -> Self {
        let workers = [Habit::Dies, Habit::Echoes, Habit::Dawdles, Habit::Garbles]
            .into_iter()
            .map(|habit| SimWorker {
                habit,
                id: None,
                runner: EpisodeRunner::new(make_env("toy").unwrap()),
                held: Vec::new(),
                granted: 0,
            })
            .collect();
        Self { pool: None, settings, workers, now: 0, deaths: 0 }
    }

    fn tick(&mut self) {
        self.now += 10;
        let now = self.now;
        let pool = self.pool.as_mut().unwrap();
        pool.expire(now);
        for w in &mut self.workers {
            let id = match w.id {
                Some(id) => id,
                None => {
                    let id = join(pool, 5);
                    w.id = Some(id);
                    id
                }
            };
            if w.held.is_empty() {
                let leases = pool.request(id, 5, now);
                w.granted += leases.len() as u64;
                w.held.extend(leases.into_iter().map(|l| (now, l)));
            }
            if w.habit == Habit::Dies && !w.held.is_empty() && w.granted % 3 == 0 {
                pool.dead(id);
                w.held.clear();
                w.id = None;
                self.deaths += 1;
                continue;
            }
            let due = self.settings.lease_deadline_ms + 10;
            let (ready, waiting): (Vec<_>, Vec<_>) = std::mem::take(&mut w.held)
                .into_iter()
                .partition(|(at, _)| w.habit != Habit::Dawdles || now >= at + due);
            w.held = waiting;
            for (_, lease) in ready {
                let good = run_lease(&mut w.runner, &lease);
                if w.habit == Habit::Garbles {
                    pool.results(id, &results(id, &lease, corrupt(good.clone(), 0)), now);
                }
                pool.results(id, &results(id, &lease, good.clone()), now);
                if w.habit == Habit::Echoes {
                    pool.results(id, &results(id, &lease, good), now);
                }
            }
        }
    }
}

impl Dispatch for Cluster {
    fn run(&mut self, batch: EpisodeBatch) -> Result<Vec<EpisodeResult>, DispatchError> {
        match &mut self.pool {
            Some(pool) => pool.start_round(batch).map_err(|e| DispatchError::Start(e.to_string()))?,
            None => {
                let pool = LeasePool::new(batch, self.settings.clone())
                    .map_err(|e| DispatchError::Start(e.to_string()))?;
                self.pool = Some(pool);
            }
        }
        for _ in 0..10_000 {
            if self.pool.as_ref().unwrap().is_complete() {
                return self.pool.as_mut().unwrap().take_results().map_err(|_| DispatchError::Lost);
            }
            self.tick();
        }
        Err(DispatchError::Lost)
    }
}

fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("lease-tests").join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.parent().unwrap()).unwrap();
    dir
}

#[test]
fn an_experiment_over_misbehaving_simulated_workers_matches_in_process_dispatch() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/experiments/toy.toml");
    let mut file = ExperimentFile::from_toml(&std::fs::read_to_string(path).unwrap()).unwrap();
    file.trials = 2;
    file.iterations = 4;
    let reference = run::start(&file, &scratch("in-process"), RunOptions::default()).unwrap();

    let settings = LeaseSettings {
        lease_deadline_ms: 25,
        max_episodes_per_lease: 5,
        bad_results_before_quarantine: 2,
        ..LeaseSettings::default()
    };
    let mut cluster = Cluster::new(settings);
    let summary =
        run::start_with(file.resolve().unwrap(), &scratch("leased"), RunOptions::default(), &mut cluster)
            .unwrap();
    assert_eq!(summary.policy_digest, reference.policy_digest);
    assert_eq!(summary.episodes, reference.episodes);

    // The habits did happen.
    let p = cluster.pool.as_ref().unwrap().progress();
    assert!(cluster.deaths > 0 && p.leases_revoked > 0, "{p:?}");
    assert!(p.duplicates > 0 && p.leases_expired > 0 && p.rejected > 0, "{p:?}");
    assert_eq!(p.quarantined, 1, "{p:?}");
}
