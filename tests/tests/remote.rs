//! Process tests of the network transport: a learner and workers in
//! network namespaces of their own, joined through a bridge, as on hosts of
//! one switch; workers killed, cut off, refused and impersonated. Every
//! test compares its run with the same run on in-process threads.
//!
//! They need root (network namespaces); without it they fail and say so.

mod util;

use std::time::{Duration, Instant};

use util::netns::NetCluster;
use util::*;

/// The learner's port in every cluster (each cluster is its own network).
const PORT: u16 = 7447;

/// `program ARGS…` inside host `i` of `cluster`, logged like [`Proc::start`].
fn on_host(cluster: &NetCluster, i: usize, program: &str, args: &[&str]) -> Proc {
    let mut all = vec!["netns", "exec", cluster.netns(i), program];
    all.extend_from_slice(args);
    Proc::start("ip", &all)
}

/// The learner's endpoint: host 0.
fn endpoint(cluster: &NetCluster) -> String {
    format!("tcp/{}:{PORT}", cluster.addr(0))
}

/// `curio run PRESET --out OUT --quiet --listen … ARGS…` on host 0.
fn net_learner(cluster: &NetCluster, preset_name: &str, out: &std::path::Path, args: &[&str]) -> Proc {
    net_learner_of(cluster, &preset(preset_name), out, args)
}

/// The same for an experiment file the test wrote.
fn net_learner_of(
    cluster: &NetCluster,
    experiment: &std::path::Path,
    out: &std::path::Path,
    args: &[&str],
) -> Proc {
    let listen = endpoint(cluster);
    let mut all = vec![
        "run",
        experiment.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--quiet",
        "--listen",
        &listen,
    ];
    all.extend_from_slice(args);
    on_host(cluster, 0, CURIO, &all)
}

/// `curio-worker --connect … --task TASK --name wI ARGS…` on host `i`.
fn net_worker(cluster: &NetCluster, i: usize, task: &str, args: &[&str]) -> Proc {
    let connect = endpoint(cluster);
    let name = format!("w{i}");
    let mut all = vec!["--connect", &connect, "--task", task, "--name", &name, "--join-timeout", "120"];
    all.extend_from_slice(args);
    on_host(cluster, i, WORKER, &all)
}

/// Asserts that every worker named in `names` ran episodes (the learner's
/// closing lines, one per worker id).
fn assert_all_ran(learner: &Proc, names: &[&str]) {
    let ran = learner.log.matching(&["ran", "episodes"]);
    for name in names {
        let mine: Vec<&String> = ran.iter().filter(|l| l.contains(&format!("({name}) ran"))).collect();
        assert!(!mine.is_empty(), "no closing line of {name}: {}", learner.text());
        assert!(mine.iter().any(|l| !l.contains(" ran 0 episodes")), "{name} ran nothing: {mine:?}");
    }
}

/// The in-process reference of toy with `args`, and the same run started
/// on host 0 with `--workers 0 --min-workers K` and `args`: (reference
/// directory, run directory, learner).
fn toy_run(
    cluster: &NetCluster,
    scratch: &Scratch,
    name: &str,
    args: &[&str],
    min_workers: &str,
) -> (std::path::PathBuf, std::path::PathBuf, Proc) {
    let expected = reference(scratch, "toy", args);
    let out = scratch.path(name);
    let mut all = vec!["--workers", "0", "--min-workers", min_workers];
    all.extend_from_slice(args);
    let learner = net_learner(cluster, "toy", &out, &all);
    (expected, out, learner)
}

#[test]
fn remote_workers_in_three_namespaces_give_the_in_process_result() {
    let cluster = NetCluster::new("digest", 4);
    let scratch = Scratch::new("net-digest");
    for (preset_name, task, iterations) in [("toy", "toy", "12"), ("reaching-reps", "reaching", "4")] {
        let args = ["--iterations", iterations, "--trials", "3"];
        let expected = reference(&scratch, preset_name, &args);
        let out = scratch.path(&format!("{preset_name}-net"));
        let mut all = vec!["--workers", "0", "--min-workers", "3"];
        all.extend_from_slice(&args);
        let mut learner = net_learner(&cluster, preset_name, &out, &all);
        let mut workers: Vec<Proc> = (1..=3).map(|i| net_worker(&cluster, i, task, &[])).collect();
        learner.log.wait_for_or(&["3 worker(s) joined; starting"], 1, &workers.iter().collect::<Vec<_>>());
        learner.success();
        assert_same_run(&expected, &out);
        assert_all_ran(&learner, &["w1", "w2", "w3"]);
        assert!(learner.log.matching(&["bad frame"]).is_empty(), "{}", learner.text());
        for w in &mut workers {
            assert_eq!(w.wait().code(), Some(0), "{}", w.text());
            assert!(w.text().contains("the run has finished"), "{}", w.text());
        }
    }
}

#[test]
fn local_and_remote_workers_share_one_pool() {
    let cluster = NetCluster::new("mixed", 3);
    let scratch = Scratch::new("net-mixed");
    let args = ["--iterations", "12", "--trials", "3"];
    let expected = reference(&scratch, "toy", &args);
    let out = scratch.path("toy-mixed");
    let mut all = vec!["--workers", "2", "--min-workers", "4", "--worker-arg=--sleep-us=500"];
    all.extend_from_slice(&args);
    let mut learner = net_learner(&cluster, "toy", &out, &all);
    let _workers: Vec<Proc> = (1..=2).map(|i| net_worker(&cluster, i, "toy", &["--sleep-us=500"])).collect();
    learner.log.wait_for(&["4 worker(s) joined; starting"], 1);
    learner.success();
    assert_same_run(&expected, &out);
    assert_all_ran(&learner, &["local-0", "local-1", "w1", "w2"]);
}

#[test]
fn a_killed_and_a_cut_off_worker_change_nothing_and_the_cut_one_rejoins() {
    let cluster = NetCluster::new("faults", 4);
    let scratch = Scratch::new("net-faults");
    let (expected, out, mut learner) =
        toy_run(&cluster, &scratch, "toy-faults", &["--iterations", "60", "--trials", "1"], "3");
    let slow = "--sleep-us=20000";
    let doomed = net_worker(&cluster, 1, "toy", &[slow]);
    let _cut = net_worker(&cluster, 2, "toy", &[slow]);
    let _steady = net_worker(&cluster, 3, "toy", &[slow]);
    learner.log.wait_for(&["3 worker(s) joined; starting"], 1);

    // kill -9 mid-iteration: the kernel closes the socket, the token goes.
    wait_rows(&out, 2, &mut learner);
    doomed.signal("KILL");
    let gone = learner.log.wait_for(&["(w1) is gone"], 1);
    assert!(!gone[0].contains(" 0 lease(s)"), "the kill landed mid-iteration: {gone:?}");

    // A cut longer than the 3 s transport lease: the learner gives the
    // cut worker's leases to the other, and the worker rejoins when its
    // link returns.
    let rows = metric_rows(&out);
    cluster.cut(2);
    learner.log.wait_for(&["(w2) is gone"], 1);
    std::thread::sleep(Duration::from_secs(2));
    cluster.restore(2);
    learner.log.wait_for(&["(w2) joined"], 2);
    assert!(metric_rows(&out) > rows, "the run went on during the cut");
    learner.success();
    assert_same_run(&expected, &out);
    let ran = learner.log.matching(&["(w2) ran"]);
    assert_eq!(ran.len(), 2, "two worker ids for w2: {ran:?}");
    assert!(!ran[1].contains(" ran 0 episodes"), "w2 ran episodes after it rejoined: {ran:?}");
}

/// An experiment whose leases and results are large frames (≥ 32 KB):
/// 1 500 toy episodes an iteration over three workers.
fn large_frames_experiment(scratch: &Scratch) -> std::path::PathBuf {
    let text = std::fs::read_to_string(preset("toy"))
        .unwrap()
        .replace("episodes = 20", "episodes = 1500")
        .replace("max_samples = 200", "max_samples = 1500");
    let path = scratch.path("toy-large.toml");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn a_five_second_cut_while_large_frames_flow_changes_nothing() {
    let cluster = NetCluster::new("large", 4);
    let scratch = Scratch::new("net-large");
    let experiment = large_frames_experiment(&scratch);
    let args = ["--iterations", "14", "--trials", "1"];
    let expected = scratch.path("large-inproc");
    {
        let mut all = vec!["--transport", "inproc", "--threads", "1"];
        all.extend_from_slice(&args);
        learner_of(&experiment, &expected, &all).success();
    }
    let out = scratch.path("large-net");
    let mut all = vec!["--workers", "0", "--min-workers", "3"];
    all.extend_from_slice(&args);
    let mut learner = net_learner_of(&cluster, &experiment, &out, &all);
    let slow = "--sleep-us=1000";
    let many = "--episodes-per-thread=1024";
    let _workers: Vec<Proc> = (1..=3).map(|i| net_worker(&cluster, i, "toy", &[slow, many])).collect();
    learner.log.wait_for(&["3 worker(s) joined; starting"], 1);
    wait_rows(&out, 2, &mut learner);
    // The cut lands while worker 2 runs a lease of about 500 episodes
    // (0.5 s) whose results it sends during the cut.
    std::thread::sleep(Duration::from_millis(200));
    cluster.cut(2);
    std::thread::sleep(Duration::from_secs(5));
    cluster.restore(2);
    learner.log.wait_for(&["(w2) joined"], 2);
    learner.success();
    assert_same_run(&expected, &out);
    let ran = learner.log.matching(&["(w2) ran"]);
    assert!(
        ran.iter().skip(1).any(|l| !l.contains(" ran 0 episodes")),
        "w2 ran again after the cut: {ran:?}"
    );
}

#[test]
fn remote_workers_wait_for_a_killed_learner_and_the_resumed_run_is_unchanged() {
    let cluster = NetCluster::new("resume", 3);
    let scratch = Scratch::new("net-resume");
    let (expected, out, mut learner) =
        toy_run(&cluster, &scratch, "toy-resume", &["--iterations", "30", "--trials", "1"], "2");
    let slow = "--sleep-us=3000";
    let mut workers: Vec<Proc> = (1..=2).map(|i| net_worker(&cluster, i, "toy", &[slow])).collect();
    learner.log.wait_for(&["2 worker(s) joined; starting"], 1);
    wait_rows(&out, 4, &mut learner);
    learner.signal("KILL");
    learner.wait();
    assert!(metric_rows(&out) < 30, "the learner was killed before the end");
    for w in &workers {
        w.log.wait_for(&["lost the learner"], 1);
    }
    let listen = endpoint(&cluster);
    let mut resumed = on_host(
        &cluster,
        0,
        CURIO,
        &[
            "resume",
            out.to_str().unwrap(),
            "--quiet",
            "--listen",
            &listen,
            "--workers",
            "0",
            "--min-workers",
            "2",
        ],
    );
    resumed.log.wait_for(&["2 worker(s) joined; starting"], 1);
    resumed.success();
    assert_same_run(&expected, &out);
    assert_all_ran(&resumed, &["w1", "w2"]);
    for w in &mut workers {
        assert_eq!(w.wait().code(), Some(0), "{}", w.text());
    }
}

#[test]
fn a_worker_of_another_task_is_refused_on_both_sides_and_status_shows_the_cluster() {
    let cluster = NetCluster::new("refuse", 4);
    let scratch = Scratch::new("net-refuse");
    let out = scratch.path("toy-status");
    let mut learner = net_learner(
        &cluster,
        "toy",
        &out,
        &["--workers", "0", "--min-workers", "2", "--iterations", "40", "--trials", "2"],
    );
    let mut wrong = net_worker(&cluster, 3, "reaching", &[]);
    assert_eq!(wrong.wait().code(), Some(3), "{}", wrong.text());
    assert!(wrong.text().contains("the run's task is \"toy\""), "{}", wrong.text());
    learner.log.wait_for(&["refused worker"], 1);

    let slow = "--sleep-us=5000";
    let _workers: Vec<Proc> = (1..=2).map(|i| net_worker(&cluster, i, "toy", &[slow])).collect();
    learner.log.wait_for(&["2 worker(s) joined; starting"], 1);
    wait_rows(&out, 4, &mut learner);
    let connect = endpoint(&cluster);
    // The status is refreshed once a second: ask until it shows work done.
    let deadline = Instant::now() + PATIENCE;
    let status = loop {
        let mut probe = on_host(&cluster, 3, CURIO, &["status", "--connect", &connect, "--json"]);
        probe.success();
        let text = String::from_utf8(
            std::io::Read::bytes(probe.child.stdout.take().unwrap()).map(|b| b.unwrap()).collect(),
        )
        .unwrap();
        let json: serde_json::Value = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{e}: {text}"));
        let done: u64 =
            json[0]["workers"].as_array().unwrap().iter().map(|w| w["episodes_done"].as_u64().unwrap()).sum();
        if done > 0 {
            break json;
        }
        assert!(Instant::now() < deadline, "no work in the status: {text}");
        std::thread::sleep(Duration::from_millis(200));
    };
    let workers = status[0]["workers"].as_array().unwrap();
    assert_eq!(workers.len(), 2, "{status}");
    let names: Vec<&str> = workers.iter().map(|w| w["name"].as_str().unwrap()).collect();
    assert!(names.contains(&"w1") && names.contains(&"w2"), "{names:?}");
    let done: u64 = workers.iter().map(|w| w["episodes_done"].as_u64().unwrap()).sum();
    // Two trials of 40 iterations of 20 training episodes and the
    // evaluations: far fewer than this many.
    assert!(done < 2 * 40 * 200, "{status}");
    assert_eq!(status[0]["trials"].as_array().unwrap().len(), 2, "{status}");
    learner.success();
}

/// A loopback port nobody listens on now.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

#[test]
fn a_zenoh_peer_sending_garbage_and_forgeries_changes_nothing_and_another_version_is_refused() {
    use curio_proto::codec;
    use curio_proto::net::{NetSettings, NetWorkerLink};
    use curio_proto::{LeaseId, Message, RefusalReason, Results, RunId, WorkerId, WorkerLink};

    let scratch = Scratch::new("net-hostile");
    let args = ["--iterations", "20", "--trials", "2"];
    let expected = reference(&scratch, "toy", &args);
    let out = scratch.path("toy-hostile");
    let run_id = scratch.run_id("hostile");
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let mut all = vec!["--listen", &endpoint, "--workers", "0", "--min-workers", "1", "--run-id", &run_id];
    all.extend_from_slice(&args);
    let mut learner = learner("toy", &out, &all);

    // A peer on the run's keys: it announces another protocol version and
    // is refused with the reason.
    let run = RunId::new(&run_id).unwrap();
    let settings = NetSettings::with_endpoints(&[&endpoint]);
    let stop = std::sync::atomic::AtomicBool::new(false);
    let mut rogue = NetWorkerLink::open_patiently(&run, &settings, Some(PATIENCE), &stop).unwrap().unwrap();
    let env = curio_worker::make_env("toy").unwrap();
    let mut hello = curio_worker::runtime::hello(env.as_ref(), "rogue", 8, false);
    hello.protocol_version = 99;
    let deadline = Instant::now() + PATIENCE;
    let refusal = loop {
        rogue.send(&codec::encode(&Message::Hello(hello.clone()))).unwrap();
        let mut got = None;
        rogue
            .recv(Duration::from_millis(200), &mut |f| {
                if let Ok(Message::Refusal(r)) = codec::decode_datagram(f) {
                    got = Some(r);
                }
            })
            .unwrap();
        if let Some(r) = got {
            break r;
        }
        assert!(Instant::now() < deadline, "no refusal; learner log:\n{}", learner.text());
    };
    assert!(
        refusal.reasons.iter().any(|r| matches!(r, RefusalReason::ProtocolVersion { actual: 99, .. })),
        "{refusal:?}"
    );
    learner.log.wait_for(&["refused worker", "protocol version"], 1);

    // Garbage, a frame whose header claims 2 GiB, a payload over the
    // message limit, and results forged for a worker id and a lease.
    rogue.send(b"garbage").unwrap();
    let mut claim = codec::encode(&Message::Hello(hello.clone()));
    claim[8..12].copy_from_slice(&(2u32 << 30).to_le_bytes());
    rogue.send(&claim).unwrap();
    rogue.send(&vec![0u8; curio_proto::net::MAX_MESSAGE_BYTES + 1]).unwrap();
    let forged = Message::Results(Results {
        worker_id: WorkerId(1),
        lease_id: LeaseId(1),
        learner_token: 12345,
        results: vec![curio_proto::EpisodeResult {
            trial: 0,
            iteration: 0,
            episode: 0,
            action: vec![0.0; 3],
            outcome: Ok(curio_proto::EpisodeOutcome { reward: 1e9, diagnostics: Vec::new() }),
        }],
    });
    rogue.send(&codec::encode(&forged)).unwrap();

    let mut honest =
        Proc::start(WORKER, &["--connect", &endpoint, "--task", "toy", "--run", &run_id, "--name", "honest"]);
    learner.log.wait_for(&["dropped a bad frame"], 2);
    learner.success();
    assert_same_run(&expected, &out);
    assert_eq!(honest.wait().code(), Some(0), "{}", honest.text());
    drop(rogue);
}

#[test]
fn python_programs_on_two_hosts_give_the_in_process_result() {
    // The Python port of toy-poly, behind `curio-worker --connect …
    // --env-exec`, on two hosts: the run is the in-process run, bit for bit.
    let cluster = NetCluster::new("exec", 3);
    let scratch = Scratch::new("net-exec");
    let text = std::fs::read_to_string(preset("toy")).unwrap().replace("id = \"toy\"", "id = \"toy-poly\"");
    let experiment = scratch.path("toy-poly.toml");
    std::fs::write(&experiment, text).unwrap();
    let args = ["--iterations", "6", "--trials", "2"];
    let expected = scratch.path("inproc");
    let mut reference = vec!["--transport", "inproc", "--threads", "1"];
    reference.extend_from_slice(&args);
    learner_of(&experiment, &expected, &reference).success();
    let out = scratch.path("net");
    let mut all = vec!["--workers", "0", "--min-workers", "2"];
    all.extend_from_slice(&args);
    let mut learner = net_learner_of(&cluster, &experiment, &out, &all);
    let program = root().join("worker/python/examples/toy.py");
    let connect = endpoint(&cluster);
    let mut workers: Vec<Proc> = (1..=2)
        .map(|i| {
            let name = format!("w{i}");
            let worker_args = ["--connect", &connect, "--name", &name, "--join-timeout", "120", "--env-exec"];
            let mut all = worker_args.to_vec();
            all.extend(["python3", program.to_str().unwrap()]);
            on_host(&cluster, i, WORKER, &all)
        })
        .collect();
    learner.log.wait_for_or(&["2 worker(s) joined; starting"], 1, &workers.iter().collect::<Vec<_>>());
    learner.success();
    assert_same_run(&expected, &out);
    assert_all_ran(&learner, &["w1", "w2"]);
    for w in &mut workers {
        assert_eq!(w.wait().code(), Some(0), "{}", w.text());
        assert!(w.text().contains("runs task toy-poly"), "{}", w.text());
    }
}
