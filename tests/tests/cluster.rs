//! Process tests of the shared-memory transport: real `curio` and
//! `curio-worker` processes, killed and misbehaving ones included. Every
//! test compares its run with the same run on in-process threads.

mod util;

use std::thread;
use std::time::{Duration, Instant};

use curio_proto::codec;
use curio_proto::shm::{Mailbox, Route, RunId, ShmNode};
use curio_proto::{EpisodeFailure, EpisodeResult, Hello, LeaseId, Message, Results, WorkRequest, WorkerId};
use util::*;

/// Episodes sleep this long in the tests that kill workers, so that an
/// iteration lasts long enough to be interrupted.
const SLOW: &str = "--sleep-us=1500";

#[test]
fn shm_runs_equal_the_in_process_run_with_one_and_three_workers() {
    let scratch = Scratch::new("digest");
    for (preset_name, iterations) in [("toy", "12"), ("reaching-reps", "4")] {
        let args = ["--iterations", iterations, "--trials", "3"];
        let expected = reference(&scratch, preset_name, &args);
        for workers in ["1", "3"] {
            let out = scratch.path(&format!("{preset_name}-shm-{workers}"));
            let run_id = scratch.run_id(&format!("{preset_name}-{workers}"));
            // Every started worker must run episodes: the first round waits
            // until all have joined.
            let mut all = vec![
                "--transport",
                "shm",
                "--workers",
                workers,
                "--min-workers",
                workers,
                "--run-id",
                &run_id,
            ];
            all.extend_from_slice(&args);
            let mut learner = learner(preset_name, &out, &all);
            learner.success();
            learner.log.wait_for(&[&format!("{workers} worker(s) joined; starting")], 1);
            assert_same_run(&expected, &out);
            let joined = learner.log.matching(&["joined with capacity"]);
            assert_eq!(joined.len(), workers.parse::<usize>().unwrap(), "{}", learner.text());
            // Every started worker ran episodes: the fair share spreads them.
            let ran = learner.log.matching(&["ran", "episodes"]);
            assert_eq!(ran.len(), joined.len(), "{}", learner.text());
            assert!(ran.iter().all(|l| !l.contains(" ran 0 episodes")), "{ran:?}");
            // Honest workers send no frame the learner drops (a busy
            // worker's request for 0 episodes included).
            assert!(learner.log.matching(&["bad frame"]).is_empty(), "{}", learner.text());
        }
    }
}

#[test]
fn a_worker_killed_mid_iteration_loses_nothing_and_changes_nothing() {
    let scratch = Scratch::new("kill-once");
    let ShmRun { expected, out, run_id, mut learner } =
        shm_run(&scratch, "toy", "0", &["--iterations", "6", "--trials", "2"], &[]);
    let slower = "--sleep-us=5000";
    let doomed = worker(&run_id, "toy", &[slower, "--name", "doomed"]);
    let survivor = worker(&run_id, "toy", &[slower, "--name", "survivor"]);
    learner.log.wait_for_or(&["joined"], 2, &[&doomed, &survivor]);
    // Two iterations of both trials are done; the third's training round
    // (40 episodes of 5 ms over two workers) has just begun.
    wait_rows(&out, 2 * 2, &mut learner);
    thread::sleep(Duration::from_millis(40));
    doomed.signal("KILL");
    let gone = learner.log.wait_for(&["(doomed) is gone"], 1);
    assert!(!gone[0].contains(" 0 lease(s)"), "the kill landed mid-iteration: {gone:?}");
    learner.success();
    assert_same_run(&expected, &out);
}

#[test]
fn a_worker_killed_in_every_iteration_loses_nothing_and_changes_nothing() {
    let scratch = Scratch::new("kill-each");
    let (iterations, trials) = (6, 2);
    let ShmRun { expected, out, run_id, mut learner } =
        shm_run(&scratch, "toy", "0", &["--iterations", "6", "--trials", "2"], &[]);
    let slower = "--sleep-us=10000";
    let _steady = worker(&run_id, "toy", &[slower, "--name", "steady"]);
    let mut victim = worker(&run_id, "toy", &[slower, "--name", "victim-0"]);
    let mut in_their_iteration = 0;
    for iteration in 0..iterations {
        let name = format!("victim-{iteration}");
        // Once iteration `iteration` has started and the victim has joined,
        // let the victim take leases, kill it, and start the next victim.
        wait_rows(&out, iteration * trials, &mut learner);
        learner.log.wait_for(&[&format!("({name}) joined")], 1);
        thread::sleep(Duration::from_millis(30));
        victim.signal("KILL");
        if metric_rows(&out) == iteration * trials {
            in_their_iteration += 1;
        }
        learner.log.wait_for(&[&format!("({name}) is gone")], 1);
        let next = format!("victim-{}", iteration + 1);
        victim = worker(&run_id, "toy", &[slower, "--name", &next]);
    }
    learner.success();
    assert_same_run(&expected, &out);
    let gone = learner.log.matching(&["is gone"]);
    assert_eq!(gone.len(), iterations, "{}", learner.text());
    let held_leases = gone.iter().filter(|l| !l.contains(" 0 lease(s)")).count();
    // One kill may miss its iteration or its leases on a loaded machine;
    // more would mean the test no longer tests what it says.
    assert!(in_their_iteration >= iterations - 1, "{in_their_iteration} kills in their iteration");
    assert!(held_leases >= iterations - 1, "kills must hit workers holding leases: {gone:#?}");
}

#[test]
fn a_late_worker_joins_and_gets_work() {
    let scratch = Scratch::new("late");
    let ShmRun { expected, out, run_id, mut learner } =
        shm_run(&scratch, "toy", "1", &["--iterations", "8", "--trials", "2"], &["--worker-arg", SLOW]);
    wait_rows(&out, 2 * 2, &mut learner);
    let mut late = worker(&run_id, "toy", &[SLOW, "--name", "late"]);
    learner.success();
    late.success();
    assert_same_run(&expected, &out);
    let ran = learner.log.wait_for(&["(late) ran"], 1);
    assert!(!ran[0].contains(" ran 0 episodes"), "{ran:?}");
    // It joined after the run had started.
    let lines = learner.log.lines();
    let first = lines.iter().position(|l| l.contains("(local-0) joined"));
    let joined = lines.iter().position(|l| l.contains("(late) joined"));
    assert!(matches!((first, joined), (Some(a), Some(b)) if a < b), "{}", learner.text());
}

#[test]
fn a_worker_of_another_task_is_refused_on_both_sides() {
    let scratch = Scratch::new("refuse");
    let out = scratch.path("shm");
    let run_id = scratch.run_id("refuse");
    let mut learner = learner(
        "reaching-reps",
        &out,
        &["--iterations", "2", "--trials", "1", "--transport", "shm", "--workers", "0", "--run-id", &run_id],
    );
    let mut wrong = worker(&run_id, "toy", &["--name", "wrong"]);
    let status = wrong.wait();
    assert_eq!(status.code(), Some(3), "{}", wrong.text());
    let said = wrong.text();
    assert!(said.contains("refused") && said.contains("\"reaching\"") && said.contains("\"toy\""), "{said}");
    let logged = learner.log.wait_for(&["refused worker \"wrong\""], 1);
    assert!(logged[0].contains("\"reaching\"") && logged[0].contains("\"toy\""), "{logged:?}");
    // The run goes on with a worker of the right task.
    let mut right = worker(&run_id, "reaching", &["--name", "right"]);
    learner.success();
    right.success();
    assert!(learner.log.matching(&["(wrong) joined"]).is_empty());
}

/// A worker's log goes through `tracing`: each line has its level and
/// target, and `CURIO_LOG` filters it like the learner's.
#[test]
fn a_worker_logs_with_levels_through_the_filter_it_is_given() {
    let scratch = Scratch::new("worker-log");
    let ShmRun { expected, out, run_id, mut learner } =
        shm_run(&scratch, "toy", "0", &["--iterations", "3", "--trials", "1"], &["--min-workers", "2"]);
    let args = ["--shm", "--run", &run_id, "--task", "toy", "--join-timeout", "120"];
    let mut chatty = Proc::start_with_log(WORKER, &[&args[..], &["--name", "chatty"]].concat(), "info");
    let mut terse = Proc::start_with_log(WORKER, &[&args[..], &["--name", "terse"]].concat(), "warn");
    learner.success();
    chatty.success();
    terse.success();
    assert_same_run(&expected, &out);
    let joined = chatty.log.matching(&[" INFO curio_worker: joined run"]);
    assert_eq!(joined.len(), 1, "{}", chatty.text());
    assert!(joined[0].starts_with("20"), "a timestamp first: {}", joined[0]);
    assert!(terse.log.matching(&["joined run"]).is_empty(), "{}", terse.text());
}

#[test]
fn workers_exit_on_sigterm_and_when_the_learner_dies_and_a_resumed_run_is_unchanged() {
    let scratch = Scratch::new("orphans");
    let ShmRun { expected, out, run_id, mut learner } =
        shm_run(&scratch, "toy", "0", &["--iterations", "30", "--trials", "1"], &[]);
    let mut leaving = worker(&run_id, "toy", &[SLOW, "--name", "leaving"]);
    let mut orphan = worker(&run_id, "toy", &[SLOW, "--name", "orphan"]);
    learner.log.wait_for(&["joined"], 2);
    wait_rows(&out, 2, &mut learner);
    leaving.signal("TERM");
    assert_eq!(leaving.wait().code(), Some(0), "{}", leaving.text());
    assert!(leaving.text().contains("stopped by a signal"), "{}", leaving.text());
    learner.log.wait_for(&["(leaving) left"], 1);
    wait_rows(&out, 4, &mut learner);
    learner.signal("KILL");
    learner.wait();
    assert!(metric_rows(&out) < 30, "the learner was killed before the end");
    let started = Instant::now();
    assert_eq!(orphan.wait().code(), Some(1), "{}", orphan.text());
    assert!(orphan.text().contains("learner's process is gone"), "{}", orphan.text());
    assert!(started.elapsed() < Duration::from_secs(10), "took {:?}", started.elapsed());

    // The killed run resumes over shared memory to the uninterrupted result.
    let mut resumed = Proc::start(
        CURIO,
        &[
            "resume",
            out.to_str().unwrap(),
            "--quiet",
            "--transport",
            "shm",
            "--workers",
            "2",
            "--run-id",
            &run_id,
        ],
    );
    resumed.success();
    assert_same_run(&expected, &out);
}

#[test]
fn a_malicious_local_publisher_neither_crashes_the_learner_nor_changes_the_run() {
    let scratch = Scratch::new("malice");
    let ShmRun { expected, out, run_id, mut learner } = shm_run(
        &scratch,
        "toy",
        "1",
        &["--iterations", "6", "--trials", "2"],
        &["--worker-arg", SLOW, "--lease-deadline-ms", "1500"],
    );
    learner.log.wait_for(&["(local-0) joined"], 1);

    // Mallory passes for a worker: a worker's node name and mailbox.
    let run = RunId::new(&run_id).unwrap();
    let me = Mailbox(0xbad);
    let node = ShmNode::open(&run, &curio_proto::shm::worker_node_name(&run, me)).unwrap();
    let inbox = node.receiver(Route::ToWorker(me)).unwrap();
    let tx = node.sender(Route::ToLearner, me).unwrap();
    let forged_learner = node.sender(Route::ToLearner, Mailbox::LEARNER).unwrap();
    let hello = Hello {
        protocol_version: curio_proto::wire::version::PROTOCOL_VERSION,
        worker_name: "mallory".into(),
        host: "mallory-host".into(),
        task_id: "toy".into(),
        context_dim: 2,
        action_dim: 3,
        capacity: 8,
        hardware: false,
        context_box: curio_worker::make_env("toy").unwrap().context_bounds().clone(),
        action_bounds: None,
        episode_ms: 0,
        facts: Vec::new(),
    };
    // Garbage, a header that claims 2 GiB, a frame over the size limit, a
    // frame with bytes after it, and a message with a NaN reward.
    let mut huge_header = codec::encode(&Message::Hello(hello.clone()));
    huge_header[8..12].copy_from_slice(&(1u32 << 31).to_le_bytes());
    let oversized = {
        let mut f = codec::encode(&Message::Hello(hello.clone()));
        f.resize(codec::MAX_PAYLOAD + 4096, 0xAB);
        let len = (f.len() - codec::HEADER_LEN) as u32;
        f[8..12].copy_from_slice(&len.to_le_bytes());
        f
    };
    let mut trailing = codec::encode(&Message::Hello(hello.clone()));
    trailing.extend_from_slice(b"tail");
    let nan = Message::Results(Results {
        worker_id: WorkerId(1),
        lease_id: LeaseId(0),
        learner_token: 0,
        results: vec![EpisodeResult {
            trial: 0,
            iteration: 0,
            episode: 0,
            action: vec![0.0; 3],
            outcome: Ok(curio_proto::EpisodeOutcome { reward: f64::NAN, diagnostics: vec![] }),
        }],
    });
    for frame in [b"not a frame at all".to_vec(), huge_header, oversized, trailing, codec::encode(&nan)] {
        tx.send(&frame).unwrap();
    }
    // Impersonating the learner, and claiming another worker's id.
    forged_learner.send(&codec::encode(&Message::Hello(hello.clone()))).unwrap();
    let claim = WorkRequest { worker_id: WorkerId(1), max_episodes: 9, learner_token: 0 };
    tx.send(&codec::encode(&Message::WorkRequest(claim))).unwrap();
    // Join for real, then answer every lease with results of the wrong
    // shape until quarantined; the episodes go to the honest worker.
    tx.send(&codec::encode(&Message::Hello(hello))).unwrap();
    let mut me_id = None;
    let mut token = 0;
    let mut quarantined = false;
    let deadline = Instant::now() + PATIENCE;
    while !quarantined && Instant::now() < deadline {
        for (from, frame) in inbox.recv_timeout(Duration::from_millis(100)).unwrap() {
            assert_eq!(from, Mailbox::LEARNER);
            match codec::decode_datagram(&frame).unwrap() {
                Message::Welcome(w) => {
                    me_id = Some(w.worker_id);
                    token = w.learner_token;
                    let request =
                        WorkRequest { worker_id: w.worker_id, max_episodes: 8, learner_token: token };
                    tx.send(&codec::encode(&Message::WorkRequest(request))).unwrap();
                }
                Message::Lease(lease) => {
                    let results = lease
                        .episodes
                        .iter()
                        .map(|e| EpisodeResult {
                            trial: lease.trial,
                            iteration: lease.iteration,
                            episode: e.episode,
                            action: vec![1.0; 7], // the task's action dimension is 3
                            outcome: Err(EpisodeFailure::Environment("lies".into())),
                        })
                        .collect();
                    // As if for another learner first: dropped, not held
                    // against mallory.
                    let worker_id = me_id.unwrap();
                    let mut msg =
                        Results { worker_id, lease_id: lease.lease_id, learner_token: !token, results };
                    tx.send(&codec::encode(&Message::Results(msg.clone()))).unwrap();
                    msg.learner_token = token;
                    tx.send(&codec::encode(&Message::Results(msg))).unwrap();
                }
                Message::Shutdown(s) => {
                    assert!(matches!(s.reason, curio_proto::ShutdownReason::Quarantined(_)), "{s:?}");
                    quarantined = true;
                }
                _ => {}
            }
        }
    }
    assert!(quarantined, "mallory was never quarantined; log:\n{}", learner.text());
    learner.success();
    assert_same_run(&expected, &out);
    // Garbage, the two oversized frames, the trailing bytes and the NaN.
    assert_eq!(learner.log.matching(&["dropped a bad frame"]).len(), 5, "{}", learner.text());
    assert_eq!(learner.log.matching(&["byte payload, at most"]).len(), 2, "{}", learner.text());
    assert_eq!(learner.log.matching(&["quarantined worker", "(mallory)"]).len(), 1, "{}", learner.text());
    // Results carrying another learner instance's token were dropped.
    assert!(!learner.log.matching(&["with another learner's token"]).is_empty(), "{}", learner.text());
}

#[test]
fn a_task_returning_nan_finishes_over_shm_with_the_in_process_result() {
    let scratch = Scratch::new("nan");
    // The toy task, with NaN rewards and infinite diagnostics in parts of
    // the context box (worker/src/env/toy.rs).
    let experiment = scratch.path("toy-non-finite.toml");
    let toy = std::fs::read_to_string(preset("toy")).unwrap();
    assert!(toy.contains("id = \"toy\""));
    std::fs::write(&experiment, toy.replace("id = \"toy\"", "id = \"toy-non-finite\"")).unwrap();
    let args = ["--iterations", "4", "--trials", "2"];
    let expected = scratch.path("inproc");
    let mut reference = vec!["--transport", "inproc", "--threads", "1"];
    reference.extend_from_slice(&args);
    learner_of(&experiment, &expected, &reference).success();
    assert!(contexts(&expected).contains("NaN"), "the task returned NaN rewards:\n{}", contexts(&expected));
    for workers in ["1", "2"] {
        let out = scratch.path(&format!("shm-{workers}"));
        let run_id = scratch.run_id(&format!("nan-{workers}"));
        let mut all = vec!["--transport", "shm", "--workers", workers, "--run-id", &run_id];
        all.extend_from_slice(&args);
        let mut learner = learner_of(&experiment, &out, &all);
        // Proc::wait gives up after PATIENCE: a run that re-leases its NaN
        // episodes forever fails here.
        learner.success();
        assert_same_run(&expected, &out);
        let text = learner.text();
        assert!(!text.contains("bad frame") && !text.contains("rejected"), "{text}");
    }
}

/// Starts `curio run toy` over shared memory with two workers of its own,
/// `steady` and `other`, and returns the three processes.
fn toy_with_two_workers(
    scratch: &Scratch,
    what: &str,
    args: &[&str],
) -> (std::path::PathBuf, Proc, Proc, Proc) {
    let out = scratch.path(what);
    let run_id = scratch.run_id(what);
    let mut all = vec!["--transport", "shm", "--workers", "0", "--run-id", &run_id];
    all.extend_from_slice(args);
    let learner = learner("toy", &out, &all);
    let steady = worker(&run_id, "toy", &[SLOW, "--name", "steady"]);
    let other = worker(&run_id, "toy", &[SLOW, "--name", "other"]);
    (out, learner, steady, other)
}

#[test]
fn a_stopped_worker_costs_the_run_about_one_lease_deadline() {
    let scratch = Scratch::new("sigstop");
    let args = ["--iterations", "10", "--trials", "2"];
    let expected = reference(&scratch, "toy", &args);

    // The run's normal time, with both workers well.
    let started = Instant::now();
    let (out, mut learner, mut steady, mut other) = toy_with_two_workers(&scratch, "normal", &args);
    learner.success();
    let normal = started.elapsed();
    assert_same_run(&expected, &out);
    steady.wait();
    other.wait();

    // The same run with one worker stopped once both joined and the first
    // iteration is done (so lease durations have been observed).
    let started = Instant::now();
    let (out, mut learner, mut steady, mut other) = toy_with_two_workers(&scratch, "stopped", &args);
    learner.log.wait_for_or(&["joined with capacity"], 2, &[&steady, &other]);
    wait_rows(&out, 2, &mut learner);
    other.signal("STOP");
    let status = learner.wait();
    let took = started.elapsed();
    other.signal("CONT");
    other.wait();
    steady.wait();
    assert!(status.success(), "{status}; log:\n{}", learner.text());
    assert_same_run(&expected, &out);
    // The stopped worker costs one adaptive lease deadline (1 s at least,
    // LeaseSettings::min_lease_deadline_ms) at most once: it gets no more
    // leases once it let one pass. Three times the normal time plus two
    // floors is far below one 30-s default deadline.
    let bound = normal * 3 + Duration::from_secs(2);
    assert!(took <= bound, "took {took:?}, normally {normal:?}; log:\n{}", learner.text());
    let suspected = learner.log.matching(&["(other) let lease", "suspected of hanging"]);
    assert_eq!(suspected.len(), 1, "{}", learner.text());
}

/// The mailbox of the one live worker node of `run`.
fn worker_mailbox(node: &ShmNode, run: &RunId) -> Mailbox {
    let prefix = format!("curio-worker-{}-", run.as_str());
    let names = node.alive_node_names().unwrap();
    let found: Vec<&String> = names.iter().filter(|n| n.starts_with(&prefix)).collect();
    assert_eq!(found.len(), 1, "{names:?}");
    Mailbox(u64::from_str_radix(&found[0][prefix.len()..], 16).unwrap())
}

#[test]
fn a_forged_shutdown_ends_the_run_with_what_became_of_its_workers() {
    let scratch = Scratch::new("forged-stop");
    let out = scratch.path("shm");
    let run_id = scratch.run_id("forged");
    let mut learner = learner(
        "toy",
        &out,
        &[
            "--iterations",
            "200",
            "--transport",
            "shm",
            "--workers",
            "1",
            "--run-id",
            &run_id,
            "--worker-arg",
            SLOW,
        ],
    );
    learner.log.wait_for(&["(local-0) joined"], 1);
    // Someone tells the worker, as if it were the learner, that the run is
    // over; the worker ends quietly with status 0.
    let run = RunId::new(&run_id).unwrap();
    let node = ShmNode::open(&run, "curio-test-forger").unwrap();
    let mailbox = worker_mailbox(&node, &run);
    let tx = node.sender(Route::ToWorker(mailbox), Mailbox::LEARNER).unwrap();
    let stop = codec::encode(&Message::Shutdown(curio_proto::Shutdown {
        reason: curio_proto::ShutdownReason::RunFinished,
    }));
    let deadline = Instant::now() + PATIENCE;
    while learner.child.try_wait().unwrap().is_none() {
        assert!(Instant::now() < deadline, "the learner went on; log:\n{}", learner.text());
        tx.send(&stop).unwrap();
        thread::sleep(Duration::from_millis(20));
    }
    let status = learner.wait();
    assert!(!status.success());
    let text = learner.text();
    assert!(!text.contains("their messages are above"), "{text}");
    let said = learner.log.matching(&["every worker process this run started has exited"]);
    assert_eq!(said.len(), 1, "{text}");
    assert!(said[0].contains("local-0 (pid") && said[0].contains("exit status: 0"), "{said:?}");
    assert!(said[0].contains("another learner with the same run id"), "{said:?}");
}

#[test]
fn a_stranger_cannot_subscribe_to_the_learner_s_inbox_and_the_run_goes_on() {
    let scratch = Scratch::new("stranger");
    // Long enough (about 20 × 400 ms) to outlast the stranger's 5-s attempt.
    let ShmRun { expected, out, run_id, mut learner } = shm_run(
        &scratch,
        "toy",
        "1",
        &["--iterations", "20", "--trials", "2"],
        &["--worker-arg", "--sleep-us=5000"],
    );
    learner.log.wait_for(&["(local-0) joined"], 1);
    // A local process subscribes to the run's inbox and never reads: were
    // it let in, every worker's send would wait for it.
    let run = RunId::new(&run_id).unwrap();
    let node = ShmNode::open(&run, "curio-test-stranger").unwrap();
    let stranger = node.receiver(Route::ToLearner);
    let still_running = learner.child.try_wait().unwrap().is_none();
    let status = learner.wait();
    assert!(status.success(), "{status}; log:\n{}", learner.text());
    assert_same_run(&expected, &out);
    match stranger {
        Err(e) => assert!(e.to_string().contains("another process reads"), "{e}"),
        Ok(_) => panic!("a second reader subscribed to the learner's inbox"),
    }
    assert!(still_running, "the learner ended before the stranger's attempt did");
}

#[test]
fn of_two_learners_started_at_once_with_one_run_id_exactly_one_runs() {
    let scratch = Scratch::new("race");
    for round in 0..8 {
        let run_id = scratch.run_id(&format!("race-{round}"));
        // No workers: a learner that wins waits for them until killed.
        let args = ["--transport", "shm", "--workers", "0", "--run-id", &run_id];
        let (a, b) = (scratch.path(&format!("a-{round}")), scratch.path(&format!("b-{round}")));
        let mut pair = [learner("toy", &a, &args), learner("toy", &b, &args)];
        let deadline = Instant::now() + PATIENCE;
        let loser = loop {
            if let Some(i) = (0..2).find(|&i| pair[i].child.try_wait().unwrap().is_some()) {
                break i;
            }
            assert!(Instant::now() < deadline, "round {round}: both learners run with one run id");
            thread::sleep(Duration::from_millis(10));
        };
        let status = pair[loser].wait();
        assert!(!status.success(), "round {round}");
        let said = pair[loser].text();
        let expected = format!("another learner (pid {}) is running with run id", pair[1 - loser].pid());
        assert!(said.contains(&expected), "round {round}: {said}");
        assert!(pair[1 - loser].child.try_wait().unwrap().is_none(), "round {round}: the winner runs on");
        // Dropping the pair kills the winner.
    }
}

/// The throwaway system user the multi-user test runs as.
const OTHER_USER: &str = "curio-test-user";

/// The uid and gid of [`OTHER_USER`], created first if it does not exist.
fn other_user() -> (u32, u32) {
    let id = |flag: &str| {
        let out = std::process::Command::new("id").args([flag, OTHER_USER]).output().expect("run id");
        out.status.success().then(|| String::from_utf8_lossy(&out.stdout).trim().parse::<u32>().unwrap())
    };
    if id("-u").is_none() {
        let created = std::process::Command::new("useradd")
            .args(["-r", "-M", "-s", "/usr/sbin/nologin", OTHER_USER])
            .status();
        assert!(
            matches!(created, Ok(s) if s.success()),
            "this test needs a second user: cannot create {OTHER_USER} with useradd ({created:?}); \
             run the tests as root on a host with useradd, or create the user by hand"
        );
    }
    (id("-u").unwrap(), id("-g").unwrap())
}

/// Removes a user's iceoryx2 state and run-id locks (see curio_proto::shm).
fn remove_user_state(uid: u32) {
    let _ = std::fs::remove_dir_all(format!("/tmp/iceoryx2-{uid}"));
    let _ = std::fs::remove_dir_all(std::env::temp_dir().join(format!("curio-{uid}")));
    let prefix = format!("iox2_{uid}_");
    for entry in std::fs::read_dir("/dev/shm").unwrap().flatten() {
        if entry.file_name().to_string_lossy().starts_with(&prefix) {
            let _ = std::fs::remove_file(entry.path());
        }
    }
}

#[test]
fn a_second_user_runs_over_shm_on_a_host_where_another_user_did() {
    let me = curio_proto::shm::user_id().unwrap();
    assert_eq!(me, 0, "this test runs as root (CI does) so that it can act as a second user");
    let scratch = Scratch::new("users");
    let args = ["--iterations", "3", "--trials", "1"];
    // Root's run creates root's shared-memory state first.
    let ShmRun { expected, out, mut learner, .. } = shm_run(&scratch, "toy", "2", &args, &[]);
    learner.success();
    assert_same_run(&expected, &out);

    let (uid, gid) = other_user();
    remove_user_state(uid);
    // The other user gets its own copies of the program and the experiment
    // in a directory it owns.
    let home = scratch.path("other-user");
    std::fs::create_dir_all(&home).unwrap();
    let program = home.join("curio");
    std::fs::copy(CURIO, &program).unwrap();
    let experiment = home.join("toy.toml");
    std::fs::copy(preset("toy"), &experiment).unwrap();
    for path in [&home, &program, &experiment] {
        std::os::unix::fs::chown(path, Some(uid), Some(gid)).unwrap();
    }
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&scratch.dir, std::fs::Permissions::from_mode(0o755)).unwrap();
    let theirs = home.join("out");
    let run_id = scratch.run_id("other-user");
    let mut run = vec![
        "-u",
        OTHER_USER,
        "--",
        program.to_str().unwrap(),
        "run",
        experiment.to_str().unwrap(),
        "--out",
        theirs.to_str().unwrap(),
        "--quiet",
        "--transport",
        "shm",
        "--workers",
        "2",
        "--run-id",
        &run_id,
    ];
    run.extend_from_slice(&args);
    let mut other = Proc::start("runuser", &run);
    let status = other.wait();
    remove_user_state(uid);
    assert!(status.success(), "{status}; log:\n{}", other.text());
    assert_same_run(&expected, &theirs);
}

#[test]
fn the_first_signal_stops_after_the_iteration_and_resume_reaches_the_uninterrupted_digest() {
    let scratch = Scratch::new("signal");
    let (iterations, trials) = (100, 1);
    let args = ["--iterations", "100", "--trials", "1"];
    let expected = reference(&scratch, "toy", &args);
    let shm_id = scratch.run_id("signal-shm");
    let cases: [(&str, Vec<&str>, &str, i32); 2] = [
        ("inproc", vec!["--transport", "inproc"], "INT", 130),
        (
            "shm",
            vec!["--transport", "shm", "--workers", "2", "--run-id", &shm_id, "--worker-arg", SLOW],
            "TERM",
            143,
        ),
    ];
    for (name, transport, signal, code) in cases {
        let out = scratch.path(name);
        let mut all = transport.clone();
        all.extend_from_slice(&args);
        let mut learner = learner("toy", &out, &all);
        wait_rows(&out, 3 * trials, &mut learner);
        learner.signal(signal);
        learner.log.wait_for(&["stopping after this iteration; continue with `curio resume"], 1);
        let status = learner.wait();
        assert_eq!(status.code(), Some(code), "{name}: {}", learner.text());
        let said = learner.log.wait_for(&["stopped after", "checkpointed", "curio resume"], 1);
        let rows = metric_rows(&out);
        assert!(rows < iterations * trials, "{name}: the run finished before the signal: {said:?}");
        assert!(said[0].contains(&format!("stopped after {} iteration(s)", rows / trials)), "{said:?}");
        assert!(!out.join("summary.json").exists());
        // The checkpoint holds every row written: nothing is recomputed.
        let resume_id = scratch.run_id(&format!("signal-resume-{name}"));
        let mut resume_args = vec!["resume", out.to_str().unwrap(), "--quiet", "--run-id", &resume_id];
        resume_args.extend_from_slice(&transport[..2]);
        let mut resumed = Proc::start(CURIO, &resume_args);
        resumed.success();
        assert_same_run(&expected, &out);
    }
}

#[test]
fn a_second_signal_stops_the_learner_at_once() {
    let scratch = Scratch::new("signal-twice");
    let out = scratch.path("twice");
    let run_id = scratch.run_id("twice");
    // Slow iterations: 40 episodes of 50 ms on one worker thread.
    let mut learner = learner(
        "toy",
        &out,
        &[
            "--iterations",
            "50",
            "--trials",
            "2",
            "--transport",
            "shm",
            "--workers",
            "1",
            "--run-id",
            &run_id,
            "--worker-arg=--sleep-us=50000",
        ],
    );
    wait_rows(&out, 2, &mut learner);
    learner.signal("INT");
    learner.log.wait_for(&["stopping after this iteration"], 1);
    let rows = metric_rows(&out);
    let second = Instant::now();
    learner.signal("INT");
    let status = learner.wait();
    assert_eq!(status.code(), Some(130), "{}", learner.text());
    // Well inside the two seconds the iteration takes.
    assert!(second.elapsed() < Duration::from_secs(1), "{:?}", second.elapsed());
    assert_eq!(metric_rows(&out), rows, "the iteration was finished after all");
    learner.log.wait_for(&["second signal: stopping now"], 1);
}

/// Runs `curio` with `args`, its stdout a pipe whose reading end is closed
/// and its stderr `stderr`.
fn closed_stdout(args: &[&str], stderr: std::process::Stdio) -> std::process::ExitStatus {
    use std::process::{Command, Stdio};
    let mut child = Command::new(CURIO).args(args).stdout(Stdio::piped()).stderr(stderr).spawn().unwrap();
    drop(child.stdout.take());
    child.wait().unwrap()
}

#[test]
fn a_closed_stdout_or_a_full_stderr_ends_quietly_on_every_command() {
    use std::process::Stdio;
    let scratch = Scratch::new("closed");
    let toy = preset("toy");
    let toy = toy.to_str().unwrap();
    let dir = scratch.path("run");
    let dir = dir.to_str().unwrap();
    let plot = scratch.path("cmp.png");
    let full = || Stdio::from(std::fs::OpenOptions::new().write(true).open("/dev/full").unwrap());
    let run = ["run", toy, "--out", dir, "--iterations", "2", "--trials", "1"];
    // A panic exits with 101; these end as they would with a terminal.
    let status = closed_stdout(&run, Stdio::piped());
    assert!(status.success(), "{status}");
    let status = closed_stdout(&["resume", dir, "--iterations", "3"], full());
    assert!(status.success(), "{status}");
    let status = closed_stdout(&["plot", dir, "--out", plot.to_str().unwrap()], full());
    assert!(status.success(), "{status}");
    assert!(closed_stdout(&["--help"], full()).success());
    assert!(closed_stdout(&["worker", "--help"], full()).success());
    // Errors, with nowhere to say them: a plain failure.
    let again = closed_stdout(&run, full());
    assert_eq!(again.code(), Some(1), "{again}");
    let worker =
        closed_stdout(&["worker", "--shm", "--run", &scratch.run_id("closed"), "--task", "nope"], full());
    assert_eq!(worker.code(), Some(1), "{worker}");
    assert_eq!(closed_stdout(&["--no-such-flag"], full()).code(), Some(2));
    // With stderr readable: nothing about a panic or a broken pipe.
    let out = std::process::Command::new(CURIO)
        .args(["plot", dir, "--out", plot.to_str().unwrap()])
        .stdout(Stdio::null())
        .output()
        .unwrap();
    assert!(out.status.success() && out.stderr.is_empty(), "{}", String::from_utf8_lossy(&out.stderr));
}

/// The error line `curio ARGS…` prints, after checking that it failed.
fn error_line(program: &str, args: &[&str]) -> String {
    let out = std::process::Command::new(program).args(args).output().unwrap();
    assert!(!out.status.success(), "{args:?} succeeded");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    stderr
        .lines()
        .find(|l| l.starts_with("error: ") || l.starts_with("curio-worker: "))
        .unwrap_or_else(|| panic!("{args:?} printed no error: {stderr}"))
        .to_owned()
}

#[test]
fn a_printed_error_names_each_cause_once() {
    let scratch = Scratch::new("chain");
    let toy = std::fs::read_to_string(preset("toy")).unwrap();
    let loose = scratch.path("loose.toml");
    std::fs::write(&loose, toy.replace("epsilon = 1.0", "epsilon = 1e300")).unwrap();
    let a_file = scratch.path("a-file");
    std::fs::write(&a_file, b"x").unwrap();
    let odd = scratch.path("odd");
    std::fs::create_dir_all(odd.join("config.toml")).unwrap();
    let toy_path = preset("toy");
    let (toy_path, loose, a_file, odd) = (
        toy_path.to_str().unwrap(),
        loose.to_str().unwrap(),
        a_file.to_str().unwrap(),
        odd.to_str().unwrap(),
    );
    let damaged = scratch.path("damaged");
    let damaged = damaged.to_str().unwrap();
    let run = ["run", toy_path, "--out", damaged, "--iterations", "2", "--trials", "1", "--quiet"];
    assert!(std::process::Command::new(CURIO).args(run).status().unwrap().success());
    let ck = std::path::Path::new(damaged).join("checkpoint.bin");
    let mut bytes = std::fs::read(&ck).unwrap();
    bytes[20] ^= 1;
    std::fs::write(&ck, bytes).unwrap();
    let run_id = scratch.run_id("chain");
    let lines = [
        error_line(CURIO, &["run", loose, "--out", &format!("{a_file}-out"), "--iterations", "2", "--quiet"]),
        error_line(CURIO, &["run", toy_path, "--out", "/dev/null/x", "--quiet"]),
        error_line(CURIO, &["run", toy_path, "--out", a_file, "--quiet"]),
        error_line(CURIO, &["resume", odd, "--quiet"]),
        error_line(CURIO, &["resume", damaged, "--quiet"]),
        error_line(CURIO, &["resume", a_file, "--quiet"]),
        error_line(WORKER, &["--shm", "--run", &run_id, "--task", "nope"]),
    ];
    for line in &lines {
        let parts: Vec<&str> = line.split(": ").map(str::trim).filter(|p| p.len() >= 8).collect();
        for (i, p) in parts.iter().enumerate() {
            assert!(!parts[i + 1..].contains(p), "{p:?} is said twice in {line:?}");
        }
        assert!(line.matches("(os error").count() <= 1, "{line}");
    }
    // The causes are there, once.
    assert!(lines[1].contains("/dev/null/x: Not a directory (os error 20)"), "{}", lines[1]);
    assert!(lines[3].contains("Is a directory (os error 21)"), "{}", lines[3]);
    assert!(lines[4].contains("checkpoint.bin is damaged"), "{}", lines[4]);
}
