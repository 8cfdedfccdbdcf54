//! Throughput of the transports: what dispatching an episode costs in
//! process and over shared memory, and how worker processes scale.
//!
//! `cargo bench -p curio-tests --bench cluster`
//!
//! - `overhead/*`: a batch of 4096 `toy` episodes (35 ns each to simulate)
//!   run directly on one runner, on one in-process thread, and on one worker
//!   process over shared memory with leases of up to 1024 episodes. The
//!   per-episode overhead is (time per batch − direct time) / 4096.
//! - `scaling/*`: 400 episodes that each keep a core busy for 1 ms, on one
//!   and on two worker processes.
//! - `round/*`: one round of 20 `toy` episodes (a thesis iteration of one
//!   trial) in process and on one or two worker processes: the latency a
//!   transport adds to every iteration.

use std::ffi::OsString;
use std::hint::black_box;
use std::time::Duration;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use curio_learner::run::shm::{ShmDispatch, ShmSettings, WorkerCommand};
use curio_learner::run::{Dispatch, InProcess};
use curio_proto::{ActionMode, EpisodeBatch, EpisodeSpec, GaussianSnapshot, PolicySnapshot};
use curio_worker::{EpisodeRunner, make_env};

const WORKER: &str = env!("CARGO_BIN_EXE_curio-worker-under-test");

fn toy_batch(n: u64) -> EpisodeBatch {
    let policy = PolicySnapshot::Gaussian(GaussianSnapshot {
        mean: vec![0.1, -0.2, 0.3],
        chol: vec![0.5, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.5],
    });
    let episodes = (0..n)
        .map(|e| EpisodeSpec {
            trial: (e % 4) as u32,
            iteration: 0,
            episode: e / 4,
            context: vec![0.5 * ((e % 7) as f64 / 7.0), -0.25],
            policy: 0,
            mode: ActionMode::Sample,
        })
        .collect();
    EpisodeBatch { seed: 7, policies: vec![policy], episodes }
}

fn shm(tag: &str, workers: usize, extra: &[&str], lease: u32) -> ShmDispatch {
    let run_id = format!("bench-{tag}-{}", std::process::id());
    let mut settings = ShmSettings::new(&run_id, "toy");
    settings.workers = workers;
    settings.command = Some(WorkerCommand { program: WORKER.into(), args: Vec::new() });
    settings.worker_args = extra.iter().map(OsString::from).collect();
    settings.lease.max_episodes_per_lease = lease;
    let mut dispatch =
        ShmDispatch::open(settings, &curio_worker::task_spec("toy").unwrap()).expect("shm dispatch");
    // The first round waits for the workers to join.
    dispatch.run(toy_batch(64)).expect("warm-up round");
    dispatch
}

fn overhead(c: &mut Criterion) {
    let n = 4096;
    let batch = toy_batch(n);
    let mut group = c.benchmark_group("overhead");
    group.throughput(Throughput::Elements(n));
    group.measurement_time(Duration::from_secs(5));
    let mut runner = EpisodeRunner::new(make_env("toy").unwrap());
    group.bench_function("direct", |b| {
        b.iter(|| {
            runner.reset();
            black_box(runner.run(&batch, &batch.episodes))
        });
    });
    let mut inproc = InProcess::new("toy", 1).unwrap();
    group.bench_function("inproc_1_thread", |b| b.iter(|| black_box(inproc.run(batch.clone()).unwrap())));
    let mut inproc = InProcess::new("toy", 2).unwrap();
    group.bench_function("inproc_2_threads", |b| b.iter(|| black_box(inproc.run(batch.clone()).unwrap())));
    let mut one = shm("overhead", 1, &["--episodes-per-thread", "1024"], 1024);
    group.bench_function("shm_1_worker", |b| b.iter(|| black_box(one.run(batch.clone()).unwrap())));
    drop(one);
    group.finish();
}

fn scaling(c: &mut Criterion) {
    let n = 400;
    let batch = toy_batch(n);
    let mut group = c.benchmark_group("scaling");
    group.throughput(Throughput::Elements(n));
    group.sample_size(10);
    group.measurement_time(Duration::from_secs(8));
    for workers in [1, 2] {
        let mut dispatch = shm(&format!("scaling{workers}"), workers, &["--spin-us", "1000"], 64);
        group.bench_function(format!("spin_1ms_{workers}_workers"), |b| {
            b.iter(|| black_box(dispatch.run(batch.clone()).unwrap()));
        });
    }
    group.finish();
}

fn round(c: &mut Criterion) {
    let batch = toy_batch(20);
    let mut group = c.benchmark_group("round");
    group.measurement_time(Duration::from_secs(4));
    let mut inproc = InProcess::new("toy", 1).unwrap();
    group.bench_function("inproc_1_thread", |b| b.iter(|| black_box(inproc.run(batch.clone()).unwrap())));
    for workers in [1, 2] {
        let mut dispatch = shm(&format!("round{workers}"), workers, &[], 64);
        group.bench_function(format!("shm_{workers}_workers"), |b| {
            b.iter(|| black_box(dispatch.run(batch.clone()).unwrap()));
        });
    }
    group.finish();
}

criterion_group!(benches, overhead, scaling, round);
criterion_main!(benches);
