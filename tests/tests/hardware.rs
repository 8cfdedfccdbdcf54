//! Process tests of hardware workers: leases that stay with a robot while
//! it lives, paused workers, the episode journal and resuming from it, and
//! external tasks refused in process. The robot is a
//! built-in task declared precious (`curio-worker --hardware`) whose
//! episodes sleep, as a robot's take time.

mod util;

use std::path::{Path, PathBuf};
use std::thread;
use std::time::{Duration, Instant};

use util::*;

/// A small toy experiment: few episodes, so that slow ones end soon.
fn small_toy(scratch: &Scratch, name: &str, iterations: u32) -> PathBuf {
    let path = scratch.path(&format!("{name}.toml"));
    let text = format!(
        "name = \"{name}\"\nseed = 7\ntrials = 1\niterations = {iterations}\nepisodes = 6\n[task]\nid = \"toy\"\n\
         [policy]\nlearner = \"reps\"\nepsilon = 1.0\nfeatures = {{ kind = \"linear\" }}\n[evaluation]\ncontexts = 2\n"
    );
    std::fs::write(&path, text).unwrap();
    path
}

/// The in-process run of `experiment`.
fn reference_of(scratch: &Scratch, experiment: &Path) -> PathBuf {
    let out = scratch.path("inproc");
    learner_of(experiment, &out, &["--transport", "inproc", "--threads", "1"]).success();
    out
}

#[test]
fn a_hardware_lease_outlives_the_adaptive_deadline_and_is_never_leased_again() {
    let scratch = Scratch::new("hw-lease");
    let experiment = small_toy(&scratch, "hw-lease", 2);
    let expected = reference_of(&scratch, &experiment);
    let out = scratch.path("hw");
    let run_id = scratch.run_id("hw");
    // One episode a lease, each 150 ms: three times the 50 ms a simulator's
    // lease would be allowed here.
    let mut learner = learner_of(
        &experiment,
        &out,
        &[
            "--transport",
            "shm",
            "--workers",
            "1",
            "--run-id",
            &run_id,
            "--lease-deadline-ms",
            "50",
            "--worker-arg=--hardware",
            "--worker-arg=--sleep-us=150000",
            "--worker-arg=--episodes-per-thread=1",
        ],
    );
    learner.success();
    assert_same_run(&expected, &out);
    let text = learner.text();
    assert!(
        learner.log.matching(&["joined with capacity 1", "hardware (150 ms per episode)"]).len() == 1,
        "{text}"
    );
    assert!(learner.log.matching(&["deadline"]).is_empty(), "no lease expired:\n{text}");
    assert_eq!(learner.log.matching(&["ran 16 episodes"]).len(), 1, "each episode ran once:\n{text}");
}

/// The complete lines of the run's episode journal.
fn journal(dir: &Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(dir.join("episodes.jsonl")).unwrap_or_default();
    text.split_inclusive('\n')
        .filter(|l| l.ends_with('\n'))
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect()
}

/// Kills `learner` with SIGKILL once the journal in `out` has `lines`
/// complete lines (failing if it ends first or takes longer than
/// [`PATIENCE`]).
fn kill_after_journal_lines(learner: &mut Proc, out: &Path, lines: usize) {
    let deadline = Instant::now() + PATIENCE;
    while journal(out).len() < lines {
        assert!(learner.child.try_wait().unwrap().is_none(), "the learner ended early:\n{}", learner.text());
        assert!(Instant::now() < deadline, "no {lines} journal lines:\n{}", learner.text());
        thread::sleep(Duration::from_millis(5));
    }
    learner.signal("KILL");
    learner.wait();
}

/// An entry's key: trial, iteration, round, episode.
fn key(entry: &serde_json::Value) -> (u64, u64, String, u64) {
    (
        entry["trial"].as_u64().unwrap(),
        entry["iteration"].as_u64().unwrap(),
        entry["round"].as_str().unwrap().to_owned(),
        entry["episode"].as_u64().unwrap(),
    )
}

/// Learner arguments for a run with one hardware worker whose episodes take
/// 100 ms each.
fn hardware_args(run_id: &str) -> Vec<String> {
    [
        "--transport",
        "shm",
        "--workers",
        "1",
        "--run-id",
        run_id,
        "--worker-arg=--hardware",
        "--worker-arg=--sleep-us=100000",
        "--worker-arg=--episodes-per-thread=1",
    ]
    .map(str::to_owned)
    .to_vec()
}

#[test]
fn a_learner_killed_during_a_hardware_run_resumes_from_the_journal_without_running_an_episode_twice() {
    let scratch = Scratch::new("hw-journal");
    // 3 iterations of 6 training and 2 evaluation episodes.
    let experiment = small_toy(&scratch, "hw-journal", 3);
    let expected = reference_of(&scratch, &experiment);
    let out = scratch.path("hw");
    let args = hardware_args(&scratch.run_id("first"));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let mut learner = learner_of(&experiment, &out, &args);
    // Two training episodes into the second iteration.
    kill_after_journal_lines(&mut learner, &out, 10);
    let before = journal(&out);
    let first = &before[0];
    assert_eq!(
        (first["round"].as_str(), first["worker"].as_str()),
        (Some("train"), Some("local-0")),
        "{first}"
    );
    assert!(first["reward"].is_f64() && first["failure"].is_null() && first["wall_time"].is_f64(), "{first}");
    assert_eq!(first["context"].as_array().map(Vec::len), Some(2));
    assert_eq!(first["policy_digest"].as_str().map(str::len), Some(64));

    let args = hardware_args(&scratch.run_id("resumed"));
    let mut all = vec!["resume", out.to_str().unwrap(), "--quiet"];
    all.extend(args.iter().map(String::as_str));
    let mut resumed = Proc::start(CURIO, &all);
    resumed.success();
    let text = resumed.text();
    // Killed within an iteration (8 episodes each), the resumed run fills
    // that iteration's journaled episodes.
    let took = resumed.log.matching(&["from episodes.jsonl instead of running them again"]);
    assert!(before.len().is_multiple_of(8) || !took.is_empty(), "{} lines before:\n{text}", before.len());
    assert_same_run(&expected, &out);
    let after = journal(&out);
    assert_eq!(after.len(), 24, "every episode journaled:\n{text}");
    let mut keys: Vec<_> = after.iter().map(key).collect();
    keys.sort();
    keys.dedup();
    assert_eq!(keys.len(), 24, "no episode journaled twice, so none ran twice");
    assert_eq!(after[..before.len()], before[..], "the journal was only appended to");
}

#[test]
fn a_journal_line_that_does_not_belong_to_the_run_is_not_used_and_said_so() {
    let scratch = Scratch::new("hw-foreign");
    let experiment = small_toy(&scratch, "hw-foreign", 2);
    let expected = reference_of(&scratch, &experiment);
    let out = scratch.path("hw");
    let args = hardware_args(&scratch.run_id("first"));
    let mut first: Vec<&str> = args.iter().map(String::as_str).collect();
    first.push("--iterations");
    first.push("1");
    learner_of(&experiment, &out, &first).success();
    // Entries of the next iteration: a training one copied from this one
    // (another context) and an evaluation one (the same fixed context, but
    // the policy has changed since).
    let lines = journal(&out);
    assert_eq!(lines.len(), 8);
    let mut forged = Vec::new();
    for round in ["train", "eval"] {
        let mut e = lines.iter().find(|l| l["round"] == round).unwrap().clone();
        e["iteration"] = (e["iteration"].as_u64().unwrap() + 1).into();
        forged.push(e.to_string());
    }
    let path = out.join("episodes.jsonl");
    let mut text = std::fs::read_to_string(&path).unwrap();
    text.push_str(&(forged.join("\n") + "\n"));
    std::fs::write(&path, text).unwrap();
    let mut all = vec!["resume", out.to_str().unwrap(), "--quiet", "--iterations", "2"];
    all.extend(args.iter().map(String::as_str));
    let mut resumed = Proc::start(CURIO, &all);
    resumed.success();
    let text = resumed.text();
    let warned = resumed.log.matching(&["does not belong to this run", "the episode runs again"]);
    assert_eq!(warned.len(), 2, "{text}");
    assert!(warned[0].contains("context") && warned[1].contains("policy_digest"), "{warned:?}");
    assert_same_run(&expected, &out);
    assert_eq!(journal(&out).len(), 8 + 2 + 8);
}

#[test]
fn an_external_task_in_process_is_refused_with_what_to_run_instead() {
    let scratch = Scratch::new("hw-external");
    let path = scratch.path("arm.toml");
    std::fs::write(
        &path,
        "iterations = 1\nepisodes = 4\n[task]\nid = \"arm\"\ncontext_low = [0.0]\ncontext_high = [1.0]\n\
         action_dim = 2\ninitial_mean = [0.0, 0.0]\ninitial_std = [1.0]\nexec = [\"python3\", \"arm.py\"]\n\
         [policy]\nlearner = \"reps\"\nepsilon = 1.0\nfeatures = { kind = \"linear\" }\n",
    )
    .unwrap();
    let mut learner = learner_of(&path, &scratch.path("out"), &[]);
    let status = learner.wait();
    let text = learner.text();
    assert!(!status.success() && status.code().is_some(), "{status}: {text}");
    assert!(
        text.contains("task \"arm\" is not built in") && text.contains("--transport shm --workers 1"),
        "{text}"
    );
    assert!(!text.contains("panicked"), "{text}");
}

#[test]
fn a_paused_worker_gets_no_work_and_the_run_waits_for_it() {
    use curio_proto::shm::{Mailbox, Route, RunId, ShmNode};
    use curio_proto::{Heartbeat, Message, WorkRequest, codec};

    let scratch = Scratch::new("hw-pause");
    let experiment = small_toy(&scratch, "hw-pause", 8);
    let expected = reference_of(&scratch, &experiment);
    let out = scratch.path("shm");
    let run_id = scratch.run_id("pause");
    let mut learner =
        learner_of(&experiment, &out, &["--transport", "shm", "--workers", "0", "--run-id", &run_id]);
    // The operator's worker, by hand: it joins, pauses and asks for work.
    let run = RunId::new(&run_id).unwrap();
    let me = Mailbox(0xa2);
    let node = ShmNode::open(&run, &curio_proto::shm::worker_node_name(&run, me)).unwrap();
    let inbox = node.receiver(Route::ToWorker(me)).unwrap();
    let tx = node.sender(Route::ToLearner, me).unwrap();
    let hello = curio_worker::runtime::hello(curio_worker::make_env("toy").unwrap().as_ref(), "arm", 8, true);
    let send = |m: &Message| tx.send(&codec::encode(m)).unwrap();
    let deadline = Instant::now() + PATIENCE;
    let welcome = 'joined: loop {
        assert!(Instant::now() < deadline, "no welcome:\n{}", learner.text());
        send(&Message::Hello(hello.clone()));
        for (_, frame) in inbox.recv_timeout(Duration::from_millis(200)).unwrap() {
            if let Ok(Message::Welcome(w)) = codec::decode_datagram(&frame) {
                break 'joined w;
            }
        }
    };
    let (worker_id, learner_token) = (welcome.worker_id, welcome.learner_token);
    let why = "needs the operator: reset the ball";
    let beat = |sequence, paused: Option<&str>| {
        Message::Heartbeat(Heartbeat {
            worker_id,
            sequence,
            learner_token,
            paused: paused.map(str::to_owned),
        })
    };
    send(&beat(1, Some(why)));
    send(&Message::WorkRequest(WorkRequest { worker_id, max_episodes: 8, learner_token }));
    learner.log.wait_for(&[&format!("(arm) paused: {why}")], 1);
    // Nothing is leased to it; the round waits. A worker that runs joins
    // and does the work.
    let mut helper = worker(&run_id, "toy", &["--sleep-us=20000", "--name", "sim"]);
    let mut sequence = 1;
    let mut leased = 0;
    let deadline = Instant::now() + PATIENCE;
    while metric_rows(&out) < 2 {
        assert!(Instant::now() < deadline, "no two iterations:\n{}", learner.text());
        for (_, frame) in inbox.recv_timeout(Duration::from_millis(100)).unwrap() {
            leased += usize::from(matches!(codec::decode_datagram(&frame), Ok(Message::Lease(_))));
        }
        sequence += 1;
        send(&beat(sequence, Some(why)));
    }
    assert_eq!(leased, 0, "a paused worker is leased nothing:\n{}", learner.text());
    // It resumes, asking for nothing, well before the run ends (six
    // iterations of 160 ms are left): the log says so.
    send(&Message::WorkRequest(WorkRequest { worker_id, max_episodes: 0, learner_token }));
    send(&beat(sequence + 1, None));
    learner.success();
    helper.wait();
    assert_same_run(&expected, &out);
    let resumed = learner.log.matching(&["(arm) resumed after", why]);
    assert_eq!(resumed.len(), 1, "{}", learner.text());
    assert!(
        learner.log.matching(&["(arm)", "gone"]).is_empty(),
        "a paused worker is not gone:\n{}",
        learner.text()
    );
}

/// A toy-poly experiment whose episodes a fake robot runs (hardware, one
/// episode at a time, 30 ms each), counting every episode it answers in
/// `count`.
fn fake_robot_experiment(scratch: &Scratch, name: &str, count: &Path) -> PathBuf {
    let path = scratch.path(&format!("{name}.toml"));
    let robot = root().join("tests/programs/fake_robot.py");
    let text = format!(
        "name = \"{name}\"\nseed = 7\ntrials = 1\niterations = 3\nepisodes = 6\n[task]\nid = \"toy-poly\"\n\
         exec = [\"python3\", \"{}\", \"--task\", \"toy-poly\", \"--hardware\", \"--delay-ms\", \"30\", \"--count\", \"{}\"]\n\
         [policy]\nlearner = \"reps\"\nepsilon = 1.0\nfeatures = {{ kind = \"linear\" }}\n[evaluation]\ncontexts = 2\n",
        robot.display(),
        count.display()
    );
    std::fs::write(&path, text).unwrap();
    path
}

/// The episodes a fake robot answered, one "ran TRIAL ITERATION EPISODE"
/// line each.
fn robot_ran(count: &Path) -> Vec<String> {
    std::fs::read_to_string(count).unwrap_or_default().lines().map(str::to_owned).collect()
}

#[test]
fn a_robot_never_runs_a_journaled_episode_again_after_the_learner_is_killed() {
    let scratch = Scratch::new("hw-robot");
    // The uninterrupted run, on a robot of its own.
    let whole_count = scratch.path("whole.count");
    let whole = scratch.path("whole");
    let experiment = fake_robot_experiment(&scratch, "whole", &whole_count);
    let args = ["--transport", "shm", "--workers", "1", "--run-id", &scratch.run_id("whole")];
    learner_of(&experiment, &whole, &args).success();
    assert_eq!(robot_ran(&whole_count).len(), 24, "3 iterations of 6 + 2 episodes");

    let count = scratch.path("robot.count");
    let experiment = fake_robot_experiment(&scratch, "robot", &count);
    let out = scratch.path("robot");
    let run_id = scratch.run_id("robot");
    let args = ["--transport", "shm", "--workers", "1", "--run-id", &run_id];
    let mut learner = learner_of(&experiment, &out, &args);
    kill_after_journal_lines(&mut learner, &out, 10);
    let journaled: Vec<String> = journal(&out)
        .iter()
        .map(|e| {
            // The robot counts an evaluation episode under its lease's index.
            format!("ran {} {} {}", e["trial"], e["iteration"], e["episode"])
        })
        .collect();
    let resumed_args = ["resume", out.to_str().unwrap(), "--quiet", "--transport", "shm", "--workers", "1"];
    let resumed_id = scratch.run_id("robot-resumed");
    let mut all = resumed_args.to_vec();
    all.extend(["--run-id", &resumed_id]);
    let mut resumed = Proc::start(CURIO, &all);
    resumed.success();
    // Every journaled episode was answered by the robot exactly once: the
    // resumed run took it from the journal. (An episode under way at the
    // kill was never journaled; it may run again.)
    let ran = robot_ran(&count);
    for line in &journaled {
        assert_eq!(ran.iter().filter(|r| *r == line).count(), 1, "{line} in {ran:?}");
    }
    assert!(ran.len() <= 24 + 1, "at most the episode under way ran twice: {ran:?}");
    assert_same_run(&whole, &out);
}
