//! The exec environment against real Python programs: the ports of the
//! built-in tasks, the fake robot of tests/programs, and small programs
//! written here. Needs `python3` on the PATH.

#![allow(clippy::disallowed_methods)] // the clock, for bounds on waiting

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use curio_worker::env::{Env, EnvError, EpisodeInput};
use curio_worker::exec::{Control, ExecConfig, ExecEnv, ExecError, OutOfBounds};
use curio_worker::make_env;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_owned()
}

fn python(args: &[&str]) -> Vec<String> {
    let mut v = vec!["python3".to_owned()];
    v.extend(args.iter().map(|a| (*a).to_owned()));
    v
}

fn example(name: &str) -> String {
    root().join("worker/python/examples").join(name).to_str().unwrap().to_owned()
}

fn fake_robot() -> String {
    root().join("tests/programs/fake_robot.py").to_str().unwrap().to_owned()
}

fn quiet(command: Vec<String>) -> ExecConfig {
    let mut c = ExecConfig::new(command);
    c.log = false;
    c
}

/// A scratch file path for a fake robot's episode count.
fn count_file(tag: &str) -> PathBuf {
    let p = std::env::temp_dir().join(format!("curio-exec-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_file(&p);
    let _ = std::fs::remove_file(p.with_extension("n"));
    let n = PathBuf::from(format!("{}.n", p.display()));
    let _ = std::fs::remove_file(n);
    p
}

fn ran(count: &PathBuf) -> Vec<String> {
    std::fs::read_to_string(count).unwrap_or_default().lines().map(str::to_owned).collect()
}

/// A deterministic sequence of numbers in [-1, 1).
fn numbers(n: usize, seed: u64) -> Vec<f64> {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 52) as f64 - 1.0
        })
        .collect()
}

fn run_batch(
    env: &dyn Env,
    contexts: &[Vec<f64>],
    actions: &mut [Vec<f64>],
) -> Vec<Result<curio_worker::Outcome, EnvError>> {
    let mut inputs: Vec<EpisodeInput<'_>> = contexts
        .iter()
        .zip(actions.iter_mut())
        .enumerate()
        .map(|(i, (c, a))| EpisodeInput {
            run_id: "r",
            trial: 0,
            iteration: 1,
            episode: i as u64,
            context: c,
            action: a,
        })
        .collect();
    env.rollout_batch(&mut inputs)
}

#[test]
fn the_python_toy_port_gives_the_built_in_bits_through_the_pipeline() {
    let env = ExecEnv::start(quiet(python(&[&example("toy.py")])), Control::new()).unwrap();
    let builtin = make_env("toy-poly").unwrap();
    assert_eq!(env.spec(), {
        let mut s = builtin.spec();
        s.initial_mean = vec![0.0; 3];
        s.initial_std = vec![1.0; 3];
        s
    });
    let n = 200;
    let contexts: Vec<Vec<f64>> = numbers(2 * n, 1).chunks(2).map(<[f64]>::to_vec).collect();
    // Actions with awkward bits: subnormals, -0.0, huge and tiny numbers.
    let mut actions: Vec<Vec<f64>> = numbers(3 * n, 2).chunks(3).map(<[f64]>::to_vec).collect();
    actions[0] = vec![5e-324, -0.0, 1e150];
    actions[1] = vec![f64::from_bits(0x000F_FFFF_FFFF_FFFF), 1e-300, -1e100];
    actions[2] = vec![0.1, 1.0 / 3.0, f64::MAX.sqrt()];
    let got = run_batch(&env, &contexts, &mut actions);
    for ((c, a), o) in contexts.iter().zip(&actions).zip(got) {
        let (o, want) = (o.unwrap(), builtin.rollout(c, a).unwrap());
        assert_eq!(o.reward.to_bits(), want.reward.to_bits(), "{c:?} {a:?}");
        let bits = |x: &[f64]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(o.values()), bits(want.values()));
        assert_eq!(o.names(), want.names());
    }
}

#[test]
fn the_python_reaching_port_matches_the_built_in_rewards_to_1e_9() {
    let env = ExecEnv::start(quiet(python(&[&example("reaching.py")])), Control::new()).unwrap();
    let builtin = make_env("reaching").unwrap();
    let contexts: Vec<Vec<f64>> =
        numbers(60, 3).chunks(2).map(|g| vec![1.5 + 1.5 * g[0], 3.0 * g[1]]).collect();
    let mut actions: Vec<Vec<f64>> =
        numbers(25 * 30, 4).chunks(25).map(|a| a.iter().map(|x| 2.0 * x).collect()).collect();
    let got = run_batch(&env, &contexts, &mut actions);
    let mut worst = 0.0f64;
    for ((c, a), o) in contexts.iter().zip(&actions).zip(got) {
        let (o, want) = (o.unwrap(), builtin.rollout(c, a).unwrap());
        worst = worst.max((o.reward - want.reward).abs());
        for (x, y) in o.values().iter().zip(want.values()) {
            assert!((x - y).abs() <= 1e-9, "{x} vs {y}");
        }
    }
    assert!(worst <= 1e-9, "largest reward difference {worst}");
}

#[test]
fn out_of_bounds_and_non_finite_actions_never_reach_the_program() {
    for policy in [OutOfBounds::Refuse, OutOfBounds::Clip] {
        let count = count_file(&format!("oob-{policy:?}"));
        let mut config =
            quiet(python(&[&fake_robot(), "--task", "table-tennis", "--count", count.to_str().unwrap()]));
        config.out_of_bounds = Some(policy);
        let env = ExecEnv::start(config, Control::new()).unwrap();
        assert_eq!(env.out_of_bounds(), policy);
        let ctx = vec![-6.0, 0.0];
        let inside = vec![-1.2, 0.4, 0.4];
        let mut actions = vec![
            inside.clone(),
            vec![-2.0, 0.4, 0.4],
            vec![-1.2, 0.4, f64::NAN],
            vec![-1.2, 1.0 + 1e-12, 0.4],
        ];
        let contexts = vec![ctx; actions.len()];
        let got = run_batch(&env, &contexts, &mut actions);
        assert!(got[0].is_ok());
        assert!(matches!(got[2], Err(EnvError::NonFinite { input: "action", index: 2, .. })), "{:?}", got[2]);
        match policy {
            OutOfBounds::Refuse => {
                assert!(
                    matches!(got[1], Err(EnvError::OutOfBounds { input: "action", index: 0, .. })),
                    "{:?}",
                    got[1]
                );
                assert!(matches!(got[3], Err(EnvError::OutOfBounds { input: "action", index: 1, .. })));
                assert_eq!(ran(&count), ["ran 0 1 0"], "only the action inside reached the robot");
                assert_eq!(actions[1], [-2.0, 0.4, 0.4], "a refused action is reported as drawn");
            }
            OutOfBounds::Clip => {
                assert!(got[1].is_ok() && got[3].is_ok(), "{got:?}");
                assert_eq!(actions[1], [-1.65, 0.4, 0.4], "the clipped action is what ran");
                assert_eq!(actions[3], [-1.2, 1.0, 0.4]);
                assert_eq!(ran(&count), ["ran 0 1 0", "ran 0 1 1", "ran 0 1 3"]);
            }
        }
        // The robot asserts on every action: it is still alive and answers.
        assert!(run_batch(&env, &contexts[..1], &mut [inside]).pop().unwrap().is_ok());
        env.handle().stop("test over");
    }
}

#[test]
fn a_hardware_program_refuses_by_default_and_runs_one_episode_at_a_time() {
    let count = count_file("hw");
    let mut config = quiet(python(&[
        &fake_robot(),
        "--task",
        "table-tennis",
        "--hardware",
        "--delay-ms",
        "30",
        "--count",
        count.to_str().unwrap(),
    ]));
    config.hardware_pause = Duration::from_millis(60);
    let env = ExecEnv::start(config, Control::new()).unwrap();
    assert!(env.program_hello().hardware);
    assert_eq!(env.out_of_bounds(), OutOfBounds::Refuse);
    assert_eq!(env.episode_timeout(), Duration::from_millis(2 * 80) + Duration::from_secs(1));
    let start = Instant::now();
    let contexts = vec![vec![-6.0, 0.0]; 4];
    let mut actions = vec![vec![-1.2, 0.4, 0.4]; 4];
    assert!(run_batch(&env, &contexts, &mut actions).iter().all(Result::is_ok));
    // 4 × 30 ms of episodes and 3 × 60 ms of pauses between them.
    assert!(start.elapsed() >= Duration::from_millis(4 * 30 + 3 * 60), "{:?}", start.elapsed());
    assert_eq!(ran(&count).len(), 4);
}

#[test]
fn each_fault_fails_its_episode_with_the_reason_and_the_program_comes_back() {
    let count = count_file("faults");
    let mut config = quiet(python(&[
        &fake_robot(),
        "--count",
        count.to_str().unwrap(),
        "--faults",
        "2:crash,4:garbage,6:hang,8:nan,10:error,12:exit",
    ]));
    config.episode_timeout = Some(Duration::from_millis(800));
    config.window = 3;
    let env = ExecEnv::start(config, Control::new()).unwrap();
    let n = 12;
    let contexts = vec![vec![0.1, 0.2]; n];
    let mut actions: Vec<Vec<f64>> = (0..n).map(|i| vec![0.1 * i as f64, 0.0, 0.0]).collect();
    let got = run_batch(&env, &contexts, &mut actions);
    let text = |r: &Result<curio_worker::Outcome, EnvError>| match r {
        Err(e) => e.to_string(),
        Ok(o) => format!("ok {}", o.reward),
    };
    let texts: Vec<String> = got.iter().map(text).collect();
    let expect = |i: usize, needles: &[&str]| {
        assert!(needles.iter().all(|n| texts[i].contains(n)), "episode {i}: {}\nall: {texts:#?}", texts[i]);
    };
    // Requests are numbered as the robot takes them; the ones in flight
    // behind a failure are sent again to the restarted program, so every
    // other request is a fault here.
    expect(1, &["the program exited (exit status: 1)", "crash on purpose"]);
    expect(3, &["broke the protocol", "garbage on purpose"]);
    expect(5, &["no answer within the episode deadline of 0.8 s", "hang on purpose"]);
    assert!(got[7].as_ref().unwrap().reward.is_nan(), "a NaN reward is an outcome: {}", texts[7]);
    expect(9, &["the program failed the episode: the gripper slipped"]);
    expect(11, &["the program exited (exit status: 0)", "exit on purpose"]);
    for i in [0, 2, 4, 6, 8, 10] {
        assert!(got[i].as_ref().is_ok_and(|o| o.reward.is_finite()), "episode {i}: {}", texts[i]);
    }
    // Every episode answered once: none lost, none twice.
    let mut keys = ran(&count);
    keys.sort();
    let want: Vec<String> = [0, 10, 2, 4, 6, 7, 8].iter().map(|e| format!("ran 0 1 {e}")).collect();
    assert_eq!(keys, want);
}

#[test]
fn after_five_crashes_within_a_minute_the_worker_gives_up() {
    let count = count_file("crashes");
    let control = Control::new();
    let env = ExecEnv::start(
        quiet(python(&[&fake_robot(), "--always-crash", "--count", count.to_str().unwrap()])),
        Arc::clone(&control),
    )
    .unwrap();
    let contexts = vec![vec![0.0, 0.0]; 8];
    let mut actions = vec![vec![0.0; 3]; 8];
    let start = Instant::now();
    let got = run_batch(&env, &contexts, &mut actions);
    let why = control.failure().expect("the worker gave up");
    assert!(why.contains("failed 5 times within 60 s") && why.contains("crash on purpose"), "{why}");
    assert!(got.iter().all(Result::is_err));
    assert!(control.halted());
    // Backoff 0.1 + 0.2 + 0.4 + 0.8 s between the five.
    assert!(start.elapsed() >= Duration::from_millis(1500), "{:?}", start.elapsed());
    assert!(ran(&count).is_empty());
}

#[test]
fn a_bad_start_says_what_went_wrong() {
    let start =
        |code: &str| ExecEnv::start(quiet(python(&["-c", code])), Control::new()).unwrap_err().to_string();
    let e = start("import sys; sys.stderr.write('no robot on /dev/ttyUSB0\\n'); sys.exit(3)");
    assert!(
        e.contains("ended before its hello")
            && e.contains("exit status: 3")
            && e.contains("no robot on /dev/ttyUSB0"),
        "{e}"
    );
    let e = start("print('hello robot', flush=True); import time; time.sleep(30)");
    assert!(e.contains("hello is invalid") && e.contains("at byte 0"), "{e}");
    let e = start(
        r#"print('{"type":"hello","protocol":9,"task":"t","context_box":{"low":[0],"high":[1]},"action_dim":1}', flush=True)"#,
    );
    assert!(e.contains("exec protocol 9"), "{e}");
    let e = ExecEnv::start(quiet(vec!["/nonexistent/robot".into()]), Control::new()).unwrap_err().to_string();
    assert!(e.contains("cannot start") && e.contains("/nonexistent/robot"), "{e}");
    assert!(matches!(ExecEnv::start(quiet(vec![]), Control::new()), Err(ExecError::NoCommand)));
}

#[test]
fn stop_ends_the_program_and_a_deaf_one_is_killed_after_the_grace() {
    let env = ExecEnv::start(quiet(python(&[&example("toy.py")])), Control::new()).unwrap();
    let start = Instant::now();
    env.handle().stop("test over");
    assert!(start.elapsed() < Duration::from_secs(5));
    let deaf = r#"
import signal, sys, time
print('{"type":"hello","protocol":1,"task":"t","context_box":{"low":[0],"high":[1]},"action_dim":1}', flush=True)
sys.stdin.close()
while True: time.sleep(1)
"#;
    let mut config = quiet(python(&["-c", deaf]));
    config.stop_grace = Duration::from_millis(300);
    let env = ExecEnv::start(config, Control::new()).unwrap();
    let start = Instant::now();
    env.handle().stop("test over");
    let took = start.elapsed();
    assert!(took >= Duration::from_millis(300) && took < Duration::from_secs(5), "{took:?}");
}

#[test]
fn no_episode_starts_while_paused_and_a_call_for_the_operator_pauses() {
    use curio_worker::exec::PauseSource;
    let count = count_file("pause");
    let control = Control::new();
    let env = Arc::new(
        ExecEnv::start(
            quiet(python(&[&fake_robot(), "--count", count.to_str().unwrap(), "--faults", "2:operator"])),
            Arc::clone(&control),
        )
        .unwrap(),
    );
    control.set(PauseSource::Signal, Some("paused by the operator".into()));
    let runner = {
        let env = Arc::clone(&env);
        std::thread::spawn(move || {
            let contexts = vec![vec![0.0, 0.0]; 3];
            let mut actions = vec![vec![0.0; 3]; 3];
            run_batch(env.as_ref(), &contexts, &mut actions)
                .into_iter()
                .map(|r| r.map(|o| o.reward))
                .collect::<Vec<_>>()
        })
    };
    // Paused: nothing reaches the robot (a bounded look: absence has no event).
    std::thread::sleep(Duration::from_millis(400));
    assert!(ran(&count).is_empty());
    control.resume_operator();
    // The second request asks for the operator: the worker is paused with
    // the program's reason until the operator answers.
    let deadline = Instant::now() + Duration::from_secs(20);
    while control.paused().is_none() {
        assert!(Instant::now() < deadline, "no call for the operator");
        std::thread::sleep(Duration::from_millis(10));
    }
    assert_eq!(control.paused().as_deref(), Some("needs the operator: reset the ball"));
    assert_eq!(ran(&count).len(), 1);
    control.resume_operator();
    let got = runner.join().unwrap();
    assert!(got.iter().all(Result::is_ok), "every episode ran: {got:?}");
    assert_eq!(ran(&count).len(), 3);
}

#[test]
fn a_restarted_program_that_says_another_hello_ends_the_worker() {
    let flag = count_file("rehello");
    // Task "a" at the first start, "b" after; it crashes on every episode.
    let code = format!(
        r#"
import os, sys
first = not os.path.exists({flag:?})
open({flag:?}, "w").close()
task = "a" if first else "b"
print('{{"type":"hello","protocol":1,"task":"%s","context_box":{{"low":[0],"high":[1]}},"action_dim":1}}' % task, flush=True)
sys.stdin.readline()
sys.exit(1)
"#,
        flag = flag.to_str().unwrap()
    );
    let control = Control::new();
    let env = ExecEnv::start(quiet(python(&["-c", &code])), Arc::clone(&control)).unwrap();
    assert_eq!(env.task_id(), "a");
    let got = run_batch(&env, &[vec![0.5], vec![0.5]], &mut [vec![0.0], vec![0.0]]);
    assert!(got.iter().all(Result::is_err));
    let why = control.failure().expect("the worker gave up");
    assert!(why.contains("different hello") && why.contains("restart the worker"), "{why}");
    let _ = std::fs::remove_file(&flag);
}
