//! Process tests of external environments: a real `curio` learner over
//! shared memory and `curio-worker --env-exec` running the Python ports of
//! worker/python/examples and the fake robot of tests/programs. Needs
//! `python3` on the PATH.

mod util;

use std::path::{Path, PathBuf};
use std::thread;
use std::time::{Duration, Instant};

use util::*;

fn example(name: &str) -> String {
    root().join("worker/python/examples").join(name).to_str().unwrap().to_owned()
}

fn fake_robot() -> String {
    root().join("tests/programs/fake_robot.py").to_str().unwrap().to_owned()
}

/// `curio-worker --shm --run RUN ARGS… --env-exec python3 PROGRAM…`.
fn exec_worker(run_id: &str, args: &[&str], program: &[&str]) -> Proc {
    let mut all = vec!["--shm", "--run", run_id, "--join-timeout", "120"];
    all.extend_from_slice(args);
    all.extend_from_slice(&["--env-exec", "python3"]);
    all.extend_from_slice(program);
    Proc::start(WORKER, &all)
}

/// A copy of preset `name` with the task id `task`.
fn experiment_with_task(scratch: &Scratch, name: &str, task: &str) -> PathBuf {
    let text = std::fs::read_to_string(preset(name)).unwrap();
    let old = text.lines().find(|l| l.starts_with("id = ")).expect("a task id").to_owned();
    let path = scratch.path(&format!("{name}-{task}.toml"));
    std::fs::write(&path, text.replace(&old, &format!("id = \"{task}\""))).unwrap();
    path
}

/// `(trial, iteration, episode, reward)` of every row of contexts.csv.
fn rewards(dir: &Path) -> Vec<(String, f64)> {
    contexts(dir)
        .lines()
        .skip(1)
        .map(|l| {
            let (key, reward) = l.rsplit_once(',').unwrap();
            let key = key.splitn(4, ',').take(3).collect::<Vec<_>>().join(",");
            (key, reward.parse::<f64>().unwrap_or(f64::NAN))
        })
        .collect()
}

/// The episodes the fake robot answered, one line each.
fn ran(count: &Path) -> Vec<String> {
    std::fs::read_to_string(count).unwrap_or_default().lines().map(str::to_owned).collect()
}

fn wait_until(what: &str, mut done: impl FnMut() -> bool, others: &[&Proc]) {
    let deadline = Instant::now() + PATIENCE;
    while !done() {
        if Instant::now() >= deadline {
            let logs: Vec<String> = others.iter().map(|p| p.text()).collect();
            panic!("{what} did not happen; logs:\n{}", logs.join("\n---\n"));
        }
        thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn the_python_toy_poly_port_gives_the_built_in_policy_digest() {
    let scratch = Scratch::new("exec-digest");
    let experiment = experiment_with_task(&scratch, "toy", "toy-poly");
    let args = ["--iterations", "6", "--trials", "2"];
    let expected = scratch.path("inproc");
    let mut reference = vec!["--transport", "inproc", "--threads", "1"];
    reference.extend_from_slice(&args);
    learner_of(&experiment, &expected, &reference).success();
    let out = scratch.path("exec");
    let run_id = scratch.run_id("digest");
    let mut all = vec!["--transport", "shm", "--workers", "0", "--run-id", &run_id];
    all.extend_from_slice(&args);
    let mut learner = learner_of(&experiment, &out, &all);
    // --task may be given; it must be the program's.
    let mut worker = exec_worker(&run_id, &["--task", "toy-poly"], &[&example("toy.py")]);
    learner.success();
    worker.success();
    assert_same_run(&expected, &out);
    let log = worker.text();
    assert!(log.contains("runs task toy-poly (simulated"), "{log}");
    assert!(log.contains("the program stopped (exit status: 0)"), "the program was told to stop: {log}");
}

#[test]
fn the_python_reaching_port_learns_and_its_rewards_match_the_built_in_task() {
    let scratch = Scratch::new("exec-reaching");
    let args = ["--iterations", "8", "--trials", "1"];
    let expected = reference(&scratch, "reaching-reps", &args);
    let out = scratch.path("exec");
    let run_id = scratch.run_id("reaching");
    let mut all = vec!["--transport", "shm", "--workers", "0", "--run-id", &run_id];
    all.extend_from_slice(&args);
    let mut learner = learner("reaching-reps", &out, &all);
    let mut worker = exec_worker(&run_id, &[], &[&example("reaching.py")]);
    learner.success();
    worker.success();
    // The first iteration runs the same actions (the initial policy's): the
    // rewards agree to 1e-9 (libm against the C library's exp, sin, cos).
    let (want, got) = (rewards(&expected), rewards(&out));
    assert_eq!(want.len(), got.len());
    let first: Vec<_> = want.iter().zip(&got).filter(|((k, _), _)| k.starts_with("0,0,")).collect();
    assert_eq!(first.len(), 20);
    for ((k, w), (k2, g)) in first {
        assert_eq!(k, k2);
        assert!((w - g).abs() <= 1e-9, "episode {k}: {w} against {g}");
    }
    // And it learns: the evaluation reward rises.
    let eval = |dir: &Path| -> Vec<f64> {
        metrics(dir).iter().skip(1).map(|l| l.split(',').nth(4).unwrap().parse().unwrap()).collect()
    };
    let e = eval(&out);
    assert!(e.last().unwrap() > &e[0], "eval reward {e:?}");
}

#[test]
fn the_fake_robot_s_faults_each_end_with_a_clear_line_and_lose_no_episode() {
    let scratch = Scratch::new("exec-faults");
    let experiment = experiment_with_task(&scratch, "toy", "toy-poly");
    let out = scratch.path("exec");
    let run_id = scratch.run_id("faults");
    let count = scratch.path("count");
    let mut learner = learner_of(
        &experiment,
        &out,
        &["--transport", "shm", "--workers", "0", "--run-id", &run_id, "--iterations", "3", "--trials", "1"],
    );
    let mut worker = exec_worker(
        &run_id,
        &["--episode-timeout", "1"],
        &[
            &fake_robot(),
            "--delay-ms",
            "2",
            "--count",
            count.to_str().unwrap(),
            "--faults",
            "3:crash,8:hang,12:garbage,15:nan,18:error,22:exit",
        ],
    );
    learner.success();
    worker.success();
    let log = worker.text();
    for needle in [
        "episode failed: the program exited (exit status: 1)",
        "episode failed: the program gave no answer within the episode deadline of 1 s",
        "episode failed: the program broke the protocol",
        "episode failed: the program exited (exit status: 0)",
        "restarting the environment program in 100 ms",
        "the environment program is running again",
    ] {
        assert!(log.contains(needle), "no {needle:?} in:\n{log}");
    }
    let learned = learner.text();
    for needle in ["the program failed the episode: the gripper slipped", "crash on purpose", "reward is NaN"]
    {
        assert!(learned.contains(needle), "no {needle:?} in the learner's log:\n{learned}");
    }
    // Every training episode has its one row; none answered twice.
    let rows = rewards(&out);
    assert_eq!(rows.len(), 3 * 20, "{rows:?}");
    let mut keys = ran(&count);
    let n = keys.len();
    keys.sort();
    keys.dedup();
    assert_eq!(keys.len(), n, "an episode was answered twice");
    // Each row the robot answered carries the robot's reward.
    let answered = rows.iter().filter(|(_, r)| r.is_finite()).count();
    assert!(answered >= 3 * 20 - 6, "{rows:?}");
}

#[test]
fn a_program_that_keeps_crashing_ends_the_worker_with_exit_code_5() {
    let scratch = Scratch::new("exec-crashes");
    let experiment = experiment_with_task(&scratch, "toy", "toy-poly");
    let out = scratch.path("exec");
    let run_id = scratch.run_id("crashes");
    let count = scratch.path("count");
    let _learner = learner_of(
        &experiment,
        &out,
        &["--transport", "shm", "--workers", "0", "--run-id", &run_id, "--iterations", "2", "--trials", "1"],
    );
    let mut worker =
        exec_worker(&run_id, &[], &[&fake_robot(), "--always-crash", "--count", count.to_str().unwrap()]);
    let status = worker.wait();
    assert_eq!(status.code(), Some(5), "{}", worker.text());
    let log = worker.text();
    assert!(
        log.contains("curio-worker: the environment program failed 5 times within 60 s, giving up"),
        "{log}"
    );
    assert!(ran(&count).is_empty());
}

#[test]
fn a_program_of_another_task_than_asked_is_refused_with_exit_code_5() {
    let mut worker = exec_worker("t-exec-nobody", &["--task", "reaching"], &[&example("toy.py")]);
    assert_eq!(worker.wait().code(), Some(5));
    let log = worker.text();
    assert!(log.contains("--task reaching was asked for") && log.contains("\"toy-poly\""), "{log}");
}

#[test]
fn sigusr1_pauses_the_worker_sigusr2_resumes_it_and_the_run_waits() {
    let scratch = Scratch::new("exec-pause");
    let experiment = experiment_with_task(&scratch, "toy", "toy-poly");
    let out = scratch.path("exec");
    let run_id = scratch.run_id("pause");
    let count = scratch.path("count");
    let pause_file = scratch.path("paused");
    let mut learner = learner_of(
        &experiment,
        &out,
        &["--transport", "shm", "--workers", "0", "--run-id", &run_id, "--iterations", "4", "--trials", "1"],
    );
    let mut worker = exec_worker(
        &run_id,
        &["--pipeline", "2", "--pause-file", pause_file.to_str().unwrap()],
        &[&fake_robot(), "--delay-ms", "20", "--count", count.to_str().unwrap()],
    );
    wait_until("the first episodes", || ran(&count).len() >= 5, &[&learner, &worker]);
    worker.signal("USR1");
    let paused = worker.log.wait_for_or(&["paused: paused by the operator (SIGUSR1"], 1, &[&learner]);
    assert!(paused[0].contains(" WARN curio_worker: paused"), "a pause is a warning: {}", paused[0]);
    // The episodes in flight finish; then nothing starts (a bounded look:
    // an absence has no event to wait for).
    let mut settled = ran(&count).len();
    wait_until(
        "the episodes in flight to finish",
        || {
            thread::sleep(Duration::from_millis(200));
            let now = ran(&count).len();
            std::mem::replace(&mut settled, now) == now
        },
        &[&learner, &worker],
    );
    thread::sleep(Duration::from_millis(700));
    assert_eq!(ran(&count).len(), settled, "an episode started while paused");
    assert!(learner.child.try_wait().unwrap().is_none(), "the run waits: {}", learner.text());
    worker.signal("USR2");
    worker.log.wait_for(&["curio_worker: resumed"], 1);
    wait_until("more episodes", || ran(&count).len() > settled, &[&learner, &worker]);
    // The pause file pauses too, until it is removed.
    std::fs::write(&pause_file, "").unwrap();
    worker.log.wait_for(&["paused: paused by the operator (while", "exists)"], 1);
    std::fs::remove_file(&pause_file).unwrap();
    worker.log.wait_for(&["curio_worker: resumed"], 2);
    learner.success();
    worker.success();
    assert_eq!(rewards(&out).len(), 4 * 20);
}

#[test]
fn out_of_bounds_actions_never_reach_the_fake_robot() {
    let scratch = Scratch::new("exec-bounds");
    let out = scratch.path("exec");
    let run_id = scratch.run_id("bounds");
    let count = scratch.path("count");
    let mut learner = learner(
        "table-tennis-reps",
        &out,
        &["--transport", "shm", "--workers", "0", "--run-id", &run_id, "--iterations", "3", "--trials", "1"],
    );
    // The robot declares the table-tennis boxes, refuses (exits 7 on) any
    // action outside them, and says hardware: one episode at a time.
    let mut worker = exec_worker(
        &run_id,
        &[],
        &[&fake_robot(), "--task", "table-tennis", "--hardware", "--count", count.to_str().unwrap()],
    );
    learner.success();
    worker.success();
    let log = worker.text();
    assert!(!log.contains("OUT OF BOUNDS"), "{log}");
    assert!(log.contains("hardware: one episode at a time") && log.contains("are refused"), "{log}");
    assert!(ran(&count).len() >= 3 * 20, "{}", ran(&count).len());
}

#[test]
fn the_mujoco_preset_runs_end_to_end_with_the_workers_the_learner_starts() {
    // The preset names the program (`[task] exec`): `--workers 1` starts a
    // worker that runs it, and the run learns on MuJoCo's physics.
    let scratch = Scratch::new("exec-mujoco-preset");
    let out = scratch.path("run");
    let run_id = scratch.run_id("mujoco-preset");
    let args =
        ["--transport", "shm", "--workers", "1", "--iterations", "2", "--trials", "1", "--run-id", &run_id];
    learner_of(&preset("mujoco-reaching"), &out, &args).success();
    let rows = rewards(&out);
    assert_eq!(rows.len(), 2 * 20);
    assert!(rows.iter().all(|(_, r)| r.is_finite() && *r < 0.0), "{rows:?}");
}

#[test]
fn the_mujoco_arm_runs_a_reaching_experiment_end_to_end() {
    let scratch = Scratch::new("exec-mujoco");
    let out = scratch.path("exec");
    let run_id = scratch.run_id("mujoco");
    let mut learner = learner(
        "reaching-reps",
        &out,
        &["--transport", "shm", "--workers", "0", "--run-id", &run_id, "--iterations", "3", "--trials", "1"],
    );
    let mut worker = exec_worker(&run_id, &[], &[&example("mujoco_arm.py"), "--task-id", "reaching"]);
    learner.success();
    worker.success();
    let rows = rewards(&out);
    assert_eq!(rows.len(), 3 * 20);
    assert!(rows.iter().all(|(_, r)| r.is_finite() && *r < 0.0), "{rows:?}");
    // Physics, not the kinematic task: the rewards differ from the built-in's.
    let expected = reference(&scratch, "reaching-reps", &["--iterations", "1", "--trials", "1"]);
    assert_ne!(rewards(&expected)[0].1, rows[0].1);
}
