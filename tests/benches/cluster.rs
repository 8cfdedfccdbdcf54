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
//! - `net_overhead/*`: the 4096-episode batch of `overhead` on one worker
//!   process over zenoh on loopback, leases of up to 1024 episodes.
//! - `net_scaling/*`: the 1 ms episodes of `scaling` on 1, 2 and 4 worker
//!   processes over zenoh on loopback.
//! - `net_ingest/*`: 64 worker sessions (one thread each, in the bench's
//!   process, each with its own zenoh client session) against one learner:
//!   how many results a second the learner absorbs.
//! - `net_round/*`: one 20-episode round over zenoh, with the bytes on the
//!   wire per round printed once.
//! - `net_link/*`: one 64-byte frame from the learner's link to a worker's
//!   and back, without the pool or the session.

use std::ffi::OsString;
use std::hint::black_box;
use std::time::Duration;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use curio_learner::run::lease::{LeaseSettings, TaskShape};
use curio_learner::run::pool::PoolDispatch;
use curio_learner::run::shm::{ShmDispatch, ShmSettings, WorkerCommand};
use curio_learner::run::{Dispatch, InProcess};
use curio_proto::RunId;
use curio_proto::net::{NetLearnerLink, NetSettings, NetWorkerLink};
use curio_proto::{ActionMode, EpisodeBatch, EpisodeSpec, GaussianSnapshot, PolicySnapshot};
use curio_worker::session::{Options, Session};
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

/// A loopback port nobody listens on now.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A learner listening on loopback, and `workers` `curio-worker --connect`
/// processes with `extra` arguments, joined.
struct NetBench {
    driver: PoolDispatch<NetLearnerLink>,
    children: Vec<std::process::Child>,
}

impl Drop for NetBench {
    fn drop(&mut self) {
        self.driver.finish(true);
        for c in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Where the learner listens and how workers are started: on loopback, or,
/// with `CURIO_BENCH_LISTEN=ADDR` and `CURIO_BENCH_WORKER_NETNS=NS` (what
/// `tests/benches/netns.sh` sets), on ADDR with the workers in network
/// namespace NS.
fn placement() -> (String, Option<String>) {
    match (std::env::var("CURIO_BENCH_LISTEN"), std::env::var("CURIO_BENCH_WORKER_NETNS")) {
        (Ok(addr), Ok(ns)) => (format!("tcp/{addr}:7447"), Some(ns)),
        _ => (format!("tcp/127.0.0.1:{}", free_port()), None),
    }
}

fn net(tag: &str, workers: usize, extra: &[&str], lease: u32) -> NetBench {
    let run = RunId::new(&format!("bench-{tag}-{}", std::process::id())).unwrap();
    let (endpoint, netns) = placement();
    let link = NetLearnerLink::open(&run, &NetSettings::with_endpoints(&[&endpoint])).expect("listen");
    let mut settings = LeaseSettings { run_id: run.as_str().to_owned(), ..LeaseSettings::default() };
    settings.max_episodes_per_lease = lease;
    settings.min_workers = workers as u16;
    let spec = curio_worker::task_spec("toy").unwrap();
    let driver = PoolDispatch::new(link, TaskShape::from(&spec), settings, "none".into()).expect("driver");
    let children = (0..workers)
        .map(|_| {
            let mut cmd = match &netns {
                Some(ns) => {
                    let mut c = std::process::Command::new("ip");
                    c.args(["netns", "exec", ns, WORKER]);
                    c
                }
                None => std::process::Command::new(WORKER),
            };
            cmd.args(["--connect", &endpoint, "--task", "toy", "--quiet", "--run", run.as_str()])
                .args(extra)
                .stdin(std::process::Stdio::null())
                .spawn()
                .expect("start a worker")
        })
        .collect();
    let mut bench = NetBench { driver, children };
    bench.driver.run(toy_batch(64)).expect("warm-up round");
    bench
}

fn net_overhead(c: &mut Criterion) {
    let n = 4096;
    let batch = toy_batch(n);
    let mut group = c.benchmark_group("net_overhead");
    group.throughput(Throughput::Elements(n));
    group.measurement_time(Duration::from_secs(5));
    let mut one = net("overhead", 1, &["--episodes-per-thread", "1024"], 1024);
    group.bench_function("zenoh_1_worker", |b| b.iter(|| black_box(one.driver.run(batch.clone()).unwrap())));
    drop(one);
    group.finish();
}

fn net_scaling(c: &mut Criterion) {
    let n = 400;
    let batch = toy_batch(n);
    let mut group = c.benchmark_group("net_scaling");
    group.throughput(Throughput::Elements(n));
    group.sample_size(10);
    group.measurement_time(Duration::from_secs(8));
    for workers in [1, 2, 4] {
        let mut bench = net(&format!("scaling{workers}"), workers, &["--spin-us", "1000"], 64);
        group.bench_function(format!("spin_1ms_{workers}_workers"), |b| {
            b.iter(|| black_box(bench.driver.run(batch.clone()).unwrap()));
        });
    }
    group.finish();
}

fn net_ingest(c: &mut Criterion) {
    use std::sync::Arc;
    use std::sync::atomic::AtomicBool;
    let sessions = 64;
    let run = RunId::new(&format!("bench-ingest-{}", std::process::id())).unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let link = NetLearnerLink::open(&run, &NetSettings::with_endpoints(&[&endpoint])).expect("listen");
    let mut settings = LeaseSettings { run_id: run.as_str().to_owned(), ..LeaseSettings::default() };
    settings.max_episodes_per_lease = 256;
    settings.min_workers = sessions as u16;
    let spec = curio_worker::task_spec("toy").unwrap();
    let mut driver =
        PoolDispatch::new(link, TaskShape::from(&spec), settings, "none".into()).expect("driver");
    let stop = Arc::new(AtomicBool::new(false));
    let threads: Vec<_> = (0..sessions)
        .map(|i| {
            let (run, endpoint, stop) = (run.clone(), endpoint.clone(), Arc::clone(&stop));
            std::thread::spawn(move || {
                let mut options = Options::new(run.as_str(), "toy");
                options.name = format!("synthetic-{i}");
                options.episodes_per_thread = 256;
                options.log = false;
                let link =
                    NetWorkerLink::open(&run, &NetSettings::with_endpoints(&[&endpoint])).expect("connect");
                let _ = Session::new(&options).expect("session").run(link, &stop);
            })
        })
        .collect();
    let n = 64 * 1024;
    let batch = toy_batch(n);
    driver.run(toy_batch(64)).expect("warm-up round");
    let mut group = c.benchmark_group("net_ingest");
    group.throughput(Throughput::Elements(n));
    group.sample_size(10);
    group.measurement_time(Duration::from_secs(10));
    group.bench_function("64_sessions", |b| b.iter(|| black_box(driver.run(batch.clone()).unwrap())));
    group.finish();
    driver.finish(true);
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    for t in threads {
        let _ = t.join();
    }
}

fn net_round(c: &mut Criterion) {
    let batch = toy_batch(20);
    let mut group = c.benchmark_group("net_round");
    group.measurement_time(Duration::from_secs(4));
    let mut bench = net("round", 1, &[], 64);
    let (sent, received) = (bench.driver.link().bytes_sent(), bench.driver.link().bytes_received());
    bench.driver.run(batch.clone()).unwrap();
    eprintln!(
        "net_round: one 20-episode toy round puts {} bytes on the wire from the learner and {} to it",
        bench.driver.link().bytes_sent() - sent,
        bench.driver.link().bytes_received() - received
    );
    group
        .bench_function("zenoh_1_worker", |b| b.iter(|| black_box(bench.driver.run(batch.clone()).unwrap())));
    group.finish();
}

/// One frame from the learner's link to a worker's and back, no pool, no
/// session: what the links themselves cost.
fn net_link(c: &mut Criterion) {
    use curio_proto::{LearnerLink, WorkerLink};
    let run = RunId::new(&format!("bench-link-{}", std::process::id())).unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let mut learner = NetLearnerLink::open(&run, &NetSettings::with_endpoints(&[&endpoint])).expect("listen");
    let mut worker = NetWorkerLink::open(&run, &NetSettings::with_endpoints(&[&endpoint])).expect("connect");
    // Learn the worker's peer.
    let peer = loop {
        worker.send(b"hello").unwrap();
        let mut got = None;
        learner.recv(Duration::from_millis(100), &mut |p, _| got = Some(p)).unwrap();
        if let Some(p) = got {
            break p;
        }
    };
    let frame = vec![7u8; 64];
    let mut group = c.benchmark_group("net_link");
    group.bench_function("round_trip_64B", |b| {
        b.iter(|| {
            learner.send(peer, &frame).unwrap();
            let mut n = 0;
            while n == 0 {
                n = worker.recv(Duration::from_secs(1), &mut |_| {}).unwrap();
            }
            worker.send(&frame).unwrap();
            let mut n = 0;
            while n == 0 {
                n = learner.recv(Duration::from_secs(1), &mut |_, _| {}).unwrap();
            }
        });
    });
    group.finish();
}

criterion_group!(
    benches,
    overhead,
    scaling,
    round,
    net_overhead,
    net_scaling,
    net_ingest,
    net_round,
    net_link
);
criterion_main!(benches);
