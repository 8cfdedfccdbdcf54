//! The experiment loop end to end: determinism across thread counts,
//! resume after an interruption or a kill -9, presets, bad input.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use curio_learner::experiment::ExperimentFile;
use curio_learner::run::{self, RunOptions};
use sha2::Digest as _;

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_owned()
}

fn preset(name: &str) -> ExperimentFile {
    let path = workspace().join("deploy/experiments").join(format!("{name}.toml"));
    ExperimentFile::from_toml(&std::fs::read_to_string(&path).unwrap()).unwrap()
}

/// A fresh directory under the target dir, removed first if a previous run
/// left it.
fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("run-tests").join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.parent().unwrap()).unwrap();
    dir
}

fn small_toy() -> ExperimentFile {
    let mut f = preset("toy");
    f.trials = 3;
    f.iterations = 12;
    f
}

/// metrics.csv without the wall-time column.
fn metrics_without_time(dir: &Path) -> String {
    let text = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    let wall = text.lines().next().unwrap().split(',').position(|c| c == "wall_s").expect("a wall_s column");
    text.lines()
        .map(|l| {
            let mut cells: Vec<&str> = l.split(',').collect();
            cells.remove(wall);
            cells.join(",") + "\n"
        })
        .collect()
}

#[test]
fn the_same_seed_gives_the_same_digest_with_1_2_and_4_threads() {
    let file = small_toy();
    let mut digests = Vec::new();
    for threads in [1, 2, 4] {
        let dir = scratch(&format!("threads-{threads}"));
        let s = run::start(&file, &dir, RunOptions { threads, ..RunOptions::default() }).unwrap();
        assert_eq!(s.episodes, 3 * 12 * 20);
        digests.push((s.policy_digest.clone(), metrics_without_time(&dir)));
        assert!(dir.join("plots/learning_curve.png").exists() && dir.join("plots/contexts.png").exists());
        assert_eq!(
            std::fs::read_to_string(dir.join("contexts.csv")).unwrap().lines().count(),
            1 + 3 * 12 * 20
        );
    }
    assert_eq!(digests[0], digests[1]);
    assert_eq!(digests[0], digests[2]);
    // Trials differ from each other, and another seed changes everything.
    assert_ne!(digests[0].0[0], digests[0].0[1]);
    let mut other = small_toy();
    other.seed = 2;
    let s = run::start(&other, &scratch("seed-2"), RunOptions::default()).unwrap();
    assert_ne!(s.policy_digest, digests[0].0);
}

#[test]
fn resume_continues_to_the_same_digest_and_repairs_rows_after_the_checkpoint() {
    let file = small_toy();
    let whole = scratch("whole");
    let reference = run::start(&file, &whole, RunOptions::default()).unwrap();

    let split = scratch("split");
    let partial =
        run::start(&file, &split, RunOptions { stop_after: Some(5), ..RunOptions::default() }).unwrap();
    assert!(!split.join("summary.json").exists(), "an unfinished run has no summary");
    assert_ne!(partial.policy_digest, reference.policy_digest);
    // A crash after the tables were appended but before the checkpoint:
    // stray rows that resume must drop.
    use std::io::Write;
    let mut m = std::fs::OpenOptions::new().append(true).open(split.join("metrics.csv")).unwrap();
    writeln!(m, "0,5,120,-1,-1,0,0,0,0,0.0,0,0").unwrap();
    let resumed = run::resume(&split, RunOptions { threads: 2, ..RunOptions::default() }).unwrap();
    assert_eq!(resumed.policy_digest, reference.policy_digest);
    assert_eq!(metrics_without_time(&split), metrics_without_time(&whole));
    assert_eq!(
        std::fs::read_to_string(split.join("contexts.csv")).unwrap(),
        std::fs::read_to_string(whole.join("contexts.csv")).unwrap()
    );
}

/// Runs a 40-iteration toy with `args`, kills it with SIGKILL at its second
/// progress line, checks that `check(dir)` holds of what it left, resumes
/// it and compares with the uninterrupted run; what the resume printed.
fn kill_9_then_resume(name: &str, args: &[&str], check: impl Fn(&Path)) -> String {
    let mut file = small_toy();
    file.iterations = 40;
    let exp_path = scratch(&format!("{name}-exp")).with_extension("toml");
    std::fs::write(&exp_path, file.to_toml()).unwrap();
    let whole = scratch(&format!("{name}-whole"));
    let reference = run::start(&file, &whole, RunOptions::default()).unwrap();

    let dir = scratch(&format!("{name}-run"));
    let mut child = Command::new(env!("CARGO_BIN_EXE_curio"))
        .args(["run", exp_path.to_str().unwrap(), "--out", dir.to_str().unwrap(), "--threads", "2"])
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Progress lines come every tenth of the run; kill at the second one,
    // in the middle of whatever the run is doing then.
    let stderr = BufReader::new(child.stderr.take().unwrap());
    let mut seen = 0;
    for line in stderr.lines() {
        if line.unwrap().contains("episodes/s") {
            seen += 1;
            if seen == 2 {
                child.kill().unwrap();
                break;
            }
        }
    }
    let status = child.wait().unwrap();
    assert!(!status.success(), "the run finished before it could be killed");
    assert!(!dir.join("summary.json").exists());
    check(&dir);
    let out = Command::new(env!("CARGO_BIN_EXE_curio"))
        .args(["resume", dir.to_str().unwrap(), "--quiet"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    let digests: Vec<String> =
        summary["policy_digest"].as_array().unwrap().iter().map(|d| d.as_str().unwrap().to_owned()).collect();
    assert_eq!(digests, reference.policy_digest);
    assert_eq!(metrics_without_time(&dir), metrics_without_time(&whole));
    assert_eq!(
        std::fs::read_to_string(dir.join("contexts.csv")).unwrap(),
        std::fs::read_to_string(whole.join("contexts.csv")).unwrap()
    );
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn a_kill_9_mid_run_then_resume_gives_the_uninterrupted_digest() {
    kill_9_then_resume("kill", &["--checkpoint-every", "0"], |_| {});
}

/// With checkpoints far apart, a kill leaves the first iteration's
/// checkpoint and the rows of several iterations after it: resume drops
/// those rows and computes them again, to the same bits.
#[test]
fn a_kill_9_long_after_the_last_checkpoint_recomputes_the_rest_to_the_same_digest() {
    let said = kill_9_then_resume("kill-sparse", &["--checkpoint-every", "3600"], |dir| {
        let (_, trials) = run::checkpoint::latest(dir).unwrap();
        assert!(trials.iter().all(|t| t.next_iteration == 1), "the checkpoint is the first iteration's");
        // The kill came after the eighth iteration; the writer is at most
        // two behind.
        let rows = std::fs::read_to_string(dir.join("metrics.csv")).unwrap().lines().count() - 1;
        assert!(rows >= 3 * 6, "the rows of the iterations before the kill are in the table: {rows}");
    });
    // The resume says what it dropped: the rows after the first iteration's.
    let dropped = said
        .split("metrics.csv had ")
        .nth(1)
        .and_then(|rest| rest.split(' ').next())
        .and_then(|n| n.parse::<usize>().ok())
        .unwrap_or_else(|| panic!("no count of dropped rows in: {said}"));
    assert!(dropped >= 3 * 5, "{said}");
    assert!(said.contains("row(s) after the last checkpoint"), "{said}");
}

#[test]
fn every_preset_runs_with_a_tiny_budget() {
    let dir = workspace().join("deploy/experiments");
    let mut names: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    names.sort();
    assert!(names.len() >= 2);
    let mut external = Vec::new();
    for path in names {
        let mut file = ExperimentFile::from_toml(&std::fs::read_to_string(&path).unwrap())
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        if !file.task.exec.is_empty() {
            // A task run by a program of its own cannot run in process; it is
            // refused with what to run instead, and run end to end through
            // its program by tests/tests/exec.rs.
            let out = scratch(&format!("preset-{}", path.file_stem().unwrap().to_string_lossy()));
            let e = run::start(&file, &out, RunOptions::default()).unwrap_err().to_string();
            assert!(e.contains("--transport shm --workers 1"), "{}: {e}", path.display());
            external.push(path.file_stem().unwrap().to_string_lossy().into_owned());
            continue;
        }
        file.trials = 2;
        file.iterations = 3;
        file.evaluation.contexts = 4;
        let out = scratch(&format!("preset-{}", path.file_stem().unwrap().to_string_lossy()));
        let s = run::start(&file, &out, RunOptions { threads: 2, ..RunOptions::default() })
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert!(
            s.final_eval_reward.iter().all(|r| r.is_finite()),
            "{}: {:?}",
            path.display(),
            s.final_eval_reward
        );
    }
    assert_eq!(
        external,
        ["mujoco-reaching"],
        "a new external preset needs its end-to-end test in tests/tests/exec.rs"
    );
}

/// `metrics.csv` ends with the work of each iteration's duals: a REPS
/// iteration solves one, a LocalREPS one a dual per query, ActiveREPS its
/// context step's too; each solve takes a step and evaluates its dual at
/// least once.
#[test]
fn metrics_count_the_work_of_each_iterations_duals() {
    let column = |text: &str, name: &str| -> Vec<f64> {
        let mut lines = text.lines();
        let at = lines.next().unwrap().split(',').position(|c| c == name).unwrap();
        lines.map(|l| l.split(',').nth(at).unwrap().parse().unwrap()).collect()
    };
    for name in ["reaching-reps", "reaching-localreps", "table-tennis-active"] {
        let mut file = preset(name);
        file.trials = 1;
        file.iterations = 3;
        file.evaluation.contexts = 4;
        let out = scratch(&format!("dual-count-{name}"));
        run::start(&file, &out, RunOptions::default()).unwrap();
        let text = std::fs::read_to_string(out.join("metrics.csv")).unwrap();
        assert!(text.lines().next().unwrap().ends_with(",wall_s,dual_iterations,dual_evaluations"));
        let (its, evals, kl) =
            (column(&text, "dual_iterations"), column(&text, "dual_evaluations"), column(&text, "kl"));
        assert_eq!(its.len(), 3, "{name}");
        // One dual per episode's query for LocalREPS, at least one otherwise.
        let solves = if name == "reaching-localreps" { f64::from(file.episodes) } else { 1.0 };
        let mut solved = 0;
        for (i, ((it, ev), kl)) in its.iter().zip(&evals).zip(&kl).enumerate() {
            // KL 0 or NaN: no solve (no training set yet, or fewer samples
            // than features: the weights stay uniform), and no work counted.
            if !kl.is_finite() || *kl <= 0.0 {
                assert!(*it == 0.0 && *ev == 0.0, "{name} iteration {i}: work without a solve");
                continue;
            }
            solved += 1;
            assert!(*it >= 1.0 && *ev >= solves, "{name} iteration {i}: {it} iterations, {ev} evaluations");
        }
        assert!(solved >= 2, "{name}: {text}");
    }
}

#[test]
fn bad_input_stops_before_any_work_with_a_message_naming_the_key() {
    let dir = scratch("bad");
    std::fs::create_dir_all(&dir).unwrap();
    let exp = dir.join("bad.toml");
    std::fs::write(&exp, small_toy().to_toml().replace("epsilon = 1.0", "epsilon = -2.0")).unwrap();
    let out_dir = dir.join("out");
    let out = Command::new(env!("CARGO_BIN_EXE_curio"))
        .args(["run", exp.to_str().unwrap(), "--out", out_dir.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("policy.epsilon") && err.contains("> 0"), "{err}");
    assert!(!out_dir.exists(), "nothing is written for an invalid experiment");
    // Running into an existing run directory is refused too.
    let good = dir.join("good.toml");
    std::fs::write(&good, small_toy().to_toml()).unwrap();
    let first = Command::new(env!("CARGO_BIN_EXE_curio"))
        .args([
            "run",
            good.to_str().unwrap(),
            "--out",
            out_dir.to_str().unwrap(),
            "--iterations",
            "1",
            "--quiet",
        ])
        .output()
        .unwrap();
    assert!(first.status.success(), "{}", String::from_utf8_lossy(&first.stderr));
    let second = Command::new(env!("CARGO_BIN_EXE_curio"))
        .args(["run", good.to_str().unwrap(), "--out", out_dir.to_str().unwrap(), "--quiet"])
        .output()
        .unwrap();
    assert!(!second.status.success());
    assert!(String::from_utf8_lossy(&second.stderr).contains("curio resume"));
    // A checkpoint interval that is not a number of seconds from 0 to a day.
    for bad in ["-1", "NaN", "inf", "86401"] {
        let fresh = dir.join(format!("every{bad}"));
        let out = Command::new(env!("CARGO_BIN_EXE_curio"))
            .args(["run", good.to_str().unwrap(), "--out", fresh.to_str().unwrap(), "--quiet"])
            .arg(format!("--checkpoint-every={bad}"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{bad}: {err}");
        assert!(err.contains("--checkpoint-every must be between 0 and 86400 seconds"), "{bad}: {err}");
        assert!(!fresh.exists(), "{bad}: nothing is written");
    }
}

#[test]
fn active_reps_with_full_exploration_samples_exactly_the_uniform_contexts() {
    use curio_learner::experiment::SamplerKind;
    // Mode a leaves the policy to REPS, so drawing every context uniformly
    // must reproduce the uniform sampler's run bit for bit, while the
    // context steps still run in the background.
    let mut uniform = small_toy();
    uniform.trials = 2;
    uniform.iterations = 6;
    let mut active = uniform.clone();
    active.contexts.sampler = SamplerKind::ActiveReps;
    active.contexts.exploration = 1.0;
    let a = run::start(&uniform, &scratch("explore-uniform"), RunOptions::default()).unwrap();
    let b = run::start(&active, &scratch("explore-active"), RunOptions::default()).unwrap();
    assert_eq!(a.policy_digest, b.policy_digest);
    // Without exploration the learned distribution takes over and the
    // contexts differ.
    active.contexts.exploration = 0.0;
    let c = run::start(&active, &scratch("explore-none"), RunOptions::default()).unwrap();
    assert_ne!(c.policy_digest, a.policy_digest);
}

/// Rows of `metrics.csv` so far.
fn metric_rows(dir: &Path) -> usize {
    std::fs::read_to_string(dir.join("metrics.csv")).map_or(0, |t| t.lines().count().saturating_sub(1))
}

/// Waits (at most 60 s) until `metrics.csv` has `rows` rows while `child`
/// runs.
fn await_rows(dir: &Path, rows: usize, child: &mut std::process::Child) {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    while metric_rows(dir) < rows {
        assert!(child.try_wait().unwrap().is_none(), "the run ended before {rows} rows");
        assert!(std::time::Instant::now() < deadline, "no {rows} rows in {}", dir.display());
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
}

/// A child process killed when dropped, so a failing test leaves none
/// behind.
struct Killed(std::process::Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A long in-process toy run of `curio` into `dir`, from `exp_path`.
fn long_run(exp_path: &Path, dir: &Path, iterations: u32) -> Killed {
    let mut file = small_toy();
    file.trials = 1;
    file.iterations = iterations;
    std::fs::write(exp_path, file.to_toml()).unwrap();
    Killed(
        Command::new(env!("CARGO_BIN_EXE_curio"))
            .args([
                "run",
                exp_path.to_str().unwrap(),
                "--out",
                dir.to_str().unwrap(),
                "--threads",
                "1",
                "--quiet",
            ])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    )
}

/// Runs `curio ARGS…` to its end, killing it after `limit`; its status
/// (`None` if it was killed) and stderr.
fn run_within(args: &[&str], limit: std::time::Duration) -> (Option<std::process::ExitStatus>, String) {
    let mut child = Killed(
        Command::new(env!("CARGO_BIN_EXE_curio"))
            .args(args)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let mut stderr = child.0.stderr.take().unwrap();
    let reader = std::thread::spawn(move || {
        let mut text = String::new();
        let _ = std::io::Read::read_to_string(&mut stderr, &mut text);
        text
    });
    let deadline = std::time::Instant::now() + limit;
    let status = loop {
        if let Some(status) = child.0.try_wait().unwrap() {
            break Some(status);
        }
        if std::time::Instant::now() > deadline {
            break None;
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    };
    drop(child);
    (status, reader.join().unwrap())
}

#[test]
fn a_second_learner_on_a_locked_run_directory_fails_at_once_naming_the_holder() {
    let dir = scratch("locked");
    let exp = scratch("locked-exp").with_extension("toml");
    let mut first = long_run(&exp, &dir, 100_000);
    await_rows(&dir, 2, &mut first.0);
    let pid = first.0.id().to_string();
    let attempts: [&[&str]; 3] = [
        &["run", exp.to_str().unwrap(), "--out", dir.to_str().unwrap(), "--quiet"],
        &["run", exp.to_str().unwrap(), "--out", dir.to_str().unwrap(), "--quiet", "--overwrite"],
        &["resume", dir.to_str().unwrap(), "--quiet"],
    ];
    for args in attempts {
        // At once: well before the first learner's run could end.
        let (status, err) = run_within(args, std::time::Duration::from_secs(20));
        let status = status.unwrap_or_else(|| panic!("{args:?} ran beside the first learner: {err}"));
        assert!(!status.success(), "{args:?} ran beside the first learner: {err}");
        assert!(
            err.contains("in use by another curio process") && err.contains(&format!("pid {pid}")),
            "{err}"
        );
    }
    assert!(first.0.try_wait().unwrap().is_none(), "the first learner was disturbed");
    let rows = metric_rows(&dir);
    drop(first);
    // The lock file names its holder, and the lock dies with it.
    assert_eq!(std::fs::read_to_string(dir.join("lock")).unwrap().trim(), pid);
    assert!(rows >= 2);
    assert!(rundir_lock_is_free(&dir), "the lock outlived its holder");
}

/// Whether a new learner could take the lock of `dir` now.
fn rundir_lock_is_free(dir: &Path) -> bool {
    let f = std::fs::OpenOptions::new().write(true).open(dir.join("lock")).unwrap();
    f.try_lock().is_ok()
}

#[test]
fn a_directory_holding_run_output_is_reused_only_with_overwrite() {
    let mut file = small_toy();
    file.iterations = 3;
    let dir = scratch("reuse");
    let first = run::start(&file, &dir, RunOptions::default()).unwrap();
    // A plausible clean-up that deletes the checkpoint of a finished run.
    std::fs::remove_file(dir.join("checkpoint.bin")).unwrap();
    let before = std::fs::read(dir.join("metrics.csv")).unwrap();
    let mut other = file.clone();
    other.seed = 99;
    let err = run::start(&other, &dir, RunOptions::default()).unwrap_err().to_string();
    assert!(
        err.contains("already holds a run")
            && err.contains("config.toml")
            && err.contains("summary.json")
            && err.contains("--overwrite"),
        "{err}"
    );
    assert_eq!(std::fs::read(dir.join("metrics.csv")).unwrap(), before, "the old run was touched");
    // Any single output is enough to refuse.
    for name in ["summary.json", "metrics.csv", "plots"] {
        let lone = scratch(&format!("reuse-lone-{name}"));
        std::fs::create_dir_all(lone.join(name)).unwrap();
        let err = run::start(&file, &lone, RunOptions::default()).unwrap_err().to_string();
        assert!(err.contains("already holds a run") && err.contains(name), "{name}: {err}");
    }
    // --overwrite removes the old outputs and runs afresh.
    std::fs::write(dir.join("plots/stale.png"), b"old").unwrap();
    let replaced = run::start(&other, &dir, RunOptions { overwrite: true, ..RunOptions::default() }).unwrap();
    assert_ne!(replaced.policy_digest, first.policy_digest);
    assert!(!dir.join("plots/stale.png").exists());
    let fresh = scratch("reuse-fresh");
    let expected = run::start(&other, &fresh, RunOptions::default()).unwrap();
    assert_eq!(replaced.policy_digest, expected.policy_digest);
    assert_eq!(metrics_without_time(&dir), metrics_without_time(&fresh));
    // An empty directory, or one with unrelated files, is fine.
    let empty = scratch("reuse-empty");
    std::fs::create_dir_all(&empty).unwrap();
    std::fs::write(empty.join("notes.txt"), b"mine").unwrap();
    run::start(&file, &empty, RunOptions::default()).unwrap();
    assert_eq!(std::fs::read(empty.join("notes.txt")).unwrap(), b"mine");
    // A file is not a run directory.
    let not_dir = scratch("reuse-file");
    std::fs::write(&not_dir, b"x").unwrap();
    let err = run::start(&file, &not_dir, RunOptions::default()).unwrap_err().to_string();
    assert!(err.contains("is not a directory"), "{err}");
}

/// A small toy run of `iterations` stopped after `stop_after` of them.
fn partial(name: &str, iterations: u32, stop_after: u32) -> (PathBuf, ExperimentFile) {
    let mut file = small_toy();
    file.iterations = iterations;
    let dir = scratch(name);
    run::start(&file, &dir, RunOptions { stop_after: Some(stop_after), ..RunOptions::default() }).unwrap();
    (dir, file)
}

/// Flips, appends or cuts bytes: a small seeded generator.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

#[test]
fn a_damaged_checkpoint_is_refused_naming_the_file() {
    let (dir, file) = partial("damaged", 8, 3);
    let path = dir.join("checkpoint.bin");
    let good = std::fs::read(&path).unwrap();
    let metrics = std::fs::read(dir.join("metrics.csv")).unwrap();
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
    let mut damaged: Vec<Vec<u8>> = Vec::new();
    // 300 random corruptions of 1 to 8 bytes each.
    for _ in 0..300 {
        let mut bytes = good.clone();
        for _ in 0..1 + rng.below(8) {
            let at = rng.below(bytes.len());
            bytes[at] ^= 1 + rng.below(255) as u8;
        }
        damaged.push(bytes);
    }
    for extra in [1, 8, 1000] {
        let mut bytes = good.clone();
        bytes.extend((0..extra).map(|i| i as u8));
        damaged.push(bytes);
    }
    for keep in [0, 1, 8, 12, good.len() / 2, good.len() - 32, good.len() - 1] {
        damaged.push(good[..keep].to_vec());
    }
    for bytes in &damaged {
        if *bytes == good {
            continue;
        }
        std::fs::write(&path, bytes).unwrap();
        let err = run::resume(&dir, RunOptions::default()).expect_err("a damaged checkpoint was resumed");
        let msg = err.to_string();
        assert!(msg.contains("checkpoint.bin"), "{msg}");
        assert!(!dir.join("summary.json").exists());
        assert_eq!(std::fs::read(dir.join("metrics.csv")).unwrap(), metrics, "{msg}");
    }
    // A checkpoint of the previous format is refused as such.
    std::fs::write(&path, [&[1u8][..], &good[12..]].concat()).unwrap();
    let msg = run::resume(&dir, RunOptions::default()).unwrap_err().to_string();
    assert!(msg.contains("checkpoint.bin has format 1, this curio reads format 4"), "{msg}");
    // So is one of format 3 (its version in bytes 8..12, then a fresh
    // digest): its duals started cold, so this curio cannot continue it.
    let mut old = good[..good.len() - 32].to_vec();
    old[8..12].copy_from_slice(&3u32.to_le_bytes());
    let digest = sha2::Sha256::digest(&old);
    old.extend_from_slice(&digest);
    std::fs::write(&path, &old).unwrap();
    let msg = run::resume(&dir, RunOptions::default()).unwrap_err().to_string();
    assert!(msg.contains("checkpoint.bin has format 3, this curio reads format 4"), "{msg}");
    // The same through the command line: no exit 0.
    let mut bytes = good.clone();
    bytes[good.len() / 3] ^= 0x40;
    std::fs::write(&path, &bytes).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_curio"))
        .args(["resume", dir.to_str().unwrap(), "--quiet"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("checkpoint.bin is damaged (checksum mismatch"), "{err}");
    // The intact checkpoint still continues to the uninterrupted digest.
    std::fs::write(&path, &good).unwrap();
    let resumed = run::resume(&dir, RunOptions::default()).unwrap();
    let whole = run::start(&file, &scratch("damaged-whole"), RunOptions::default()).unwrap();
    assert_eq!(resumed.policy_digest, whole.policy_digest);
}

#[test]
fn resume_refuses_missing_truncated_or_edited_tables_and_writes_nothing() {
    let (dir, file) = partial("tables", 8, 3);
    let metrics = dir.join("metrics.csv");
    let contexts = dir.join("contexts.csv");
    let (m, c) = (std::fs::read(&metrics).unwrap(), std::fs::read(&contexts).unwrap());
    let cases: [(&Path, Vec<u8>, &str); 4] = [
        (
            &metrics,
            m[..m.len() - 1].to_vec(),
            &format!("has {} bytes; the checkpoint expects at least {}", m.len() - 1, m.len()),
        ),
        (&contexts, c[..10].to_vec(), &format!("has 10 bytes; the checkpoint expects at least {}", c.len())),
        (&metrics, [&m[..40], b"9", &m[41..]].concat(), &format!("differs in its first {} bytes", m.len())),
        (&contexts, Vec::new(), "has 0 bytes"),
    ];
    for (path, bytes, expected) in &cases {
        std::fs::write(path, bytes).unwrap();
        let msg = run::resume(&dir, RunOptions::default()).unwrap_err().to_string();
        assert!(msg.contains(&path.display().to_string()) && msg.contains(expected), "{msg}");
        assert_eq!(&std::fs::read(path).unwrap(), bytes, "resume wrote into {}", path.display());
        std::fs::write(&metrics, &m).unwrap();
        std::fs::write(&contexts, &c).unwrap();
    }
    for path in [&metrics, &contexts] {
        std::fs::remove_file(path).unwrap();
        let msg = run::resume(&dir, RunOptions::default()).unwrap_err().to_string();
        assert!(
            msg.contains(&path.display().to_string()) && msg.contains("is missing; the checkpoint expects"),
            "{msg}"
        );
        assert!(!path.exists(), "resume created {}", path.display());
        std::fs::write(&metrics, &m).unwrap();
        std::fs::write(&contexts, &c).unwrap();
    }
    let resumed = run::resume(&dir, RunOptions::default()).unwrap();
    let whole = scratch("tables-whole");
    assert_eq!(
        resumed.policy_digest,
        run::start(&file, &whole, RunOptions::default()).unwrap().policy_digest
    );
    assert_eq!(std::fs::read(&contexts).unwrap(), std::fs::read(whole.join("contexts.csv")).unwrap());
}

#[test]
fn resume_refuses_an_edited_config_naming_each_changed_key() {
    let (dir, file) = partial("edited", 8, 3);
    let config = dir.join("config.toml");
    let original = std::fs::read_to_string(&config).unwrap();
    type Edit = Box<dyn Fn(&mut ExperimentFile)>;
    let edits: Vec<(Edit, &[&str])> = vec![
        (Box::new(|f| f.task.id = "reaching".into()), &["task.id changed from \"toy\" to \"reaching\""]),
        (Box::new(|f| f.seed = 7), &["seed changed from 1 to 7"]),
        (Box::new(|f| f.episodes = 30), &["episodes changed from 20 to 30"]),
        (Box::new(|f| f.trials = 2), &["trials changed from 3 to 2"]),
        (
            Box::new(|f| f.training_set.max_samples = 100),
            &["training_set.max_samples changed from 200 to 100"],
        ),
        (Box::new(|f| f.evaluation.contexts += 1), &["evaluation.contexts changed"]),
        (Box::new(|f| f.policy.epsilon = 0.5), &["policy.epsilon changed from 1.0 to 0.5"]),
        (
            Box::new(|f| {
                f.seed = 2;
                f.episodes = 10;
            }),
            &["seed changed from 1 to 2", "episodes changed from 20 to 10"],
        ),
        (Box::new(|f| f.iterations = 20), &["iterations changed from 8 to 20", "--iterations N"]),
    ];
    for (edit, expected) in &edits {
        let mut edited = ExperimentFile::from_toml(&original).unwrap();
        edit(&mut edited);
        std::fs::write(&config, edited.to_toml()).unwrap();
        let msg = run::resume(&dir, RunOptions::default()).unwrap_err().to_string();
        for e in *expected {
            assert!(msg.contains("config.toml differs") && msg.contains(e), "{e}: {msg}");
        }
    }
    // The model, as a raw edit of the file.
    std::fs::write(&config, original.replace("model = \"linear-gaussian\"", "model = \"gmm\"")).unwrap();
    let msg = run::resume(&dir, RunOptions::default()).unwrap_err().to_string();
    assert!(msg.contains("policy.model changed from \"linear-gaussian\" to \"gmm\""), "{msg}");
    // A new name is only a label: the run continues to the same digest.
    let mut renamed = ExperimentFile::from_toml(&original).unwrap();
    renamed.name = "renamed".into();
    std::fs::write(&config, renamed.to_toml()).unwrap();
    let resumed = run::resume(&dir, RunOptions::default()).unwrap();
    let whole = run::start(&file, &scratch("edited-whole"), RunOptions::default()).unwrap();
    assert_eq!(resumed.policy_digest, whole.policy_digest);
}

#[test]
fn resume_with_more_iterations_extends_a_run_bit_for_bit() {
    let mut file = small_toy();
    let reference_dir = scratch("extend-whole");
    let reference = run::start(&file, &reference_dir, RunOptions::default()).unwrap();
    // A finished run of fewer iterations, extended.
    file.iterations = 5;
    let finished = scratch("extend-finished");
    run::start(&file, &finished, RunOptions::default()).unwrap();
    let msg = run::resume_to(&finished, Some(4), RunOptions::default()).unwrap_err().to_string();
    assert!(msg.contains("--iterations 4 is less than the 5 iterations"), "{msg}");
    let extended =
        run::resume_to(&finished, Some(12), RunOptions { threads: 2, ..RunOptions::default() }).unwrap();
    assert_eq!(extended.policy_digest, reference.policy_digest);
    assert_eq!(metrics_without_time(&finished), metrics_without_time(&reference_dir));
    assert_eq!(
        std::fs::read(finished.join("contexts.csv")).unwrap(),
        std::fs::read(reference_dir.join("contexts.csv")).unwrap()
    );
    let config =
        ExperimentFile::from_toml(&std::fs::read_to_string(finished.join("config.toml")).unwrap()).unwrap();
    assert_eq!(config.iterations, 12);
    // Recorded in the checkpoint too: a plain resume now agrees.
    run::resume(&finished, RunOptions::default()).unwrap();
    // An interrupted extension: summary.json goes, the extension is kept.
    let (interrupted, _) = partial("extend-interrupted", 5, 5);
    assert!(interrupted.join("summary.json").exists());
    let partial_run =
        run::resume_to(&interrupted, Some(12), RunOptions { stop_after: Some(3), ..RunOptions::default() })
            .unwrap();
    assert_ne!(partial_run.policy_digest, reference.policy_digest);
    assert!(!interrupted.join("summary.json").exists(), "a stale summary was left");
    let done = run::resume(&interrupted, RunOptions::default()).unwrap();
    assert_eq!(done.policy_digest, reference.policy_digest);
    // And on the command line.
    let cli = scratch("extend-cli");
    run::start(&file, &cli, RunOptions::default()).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_curio"))
        .args(["resume", cli.to_str().unwrap(), "--iterations", "12", "--quiet"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(metrics_without_time(&cli), metrics_without_time(&reference_dir));
}

#[test]
fn the_summary_line_lists_only_the_plots_that_were_written() {
    let (dir, _) = partial("no-plots", 6, 2);
    // Something in the way of plots/: drawing fails, the run does not.
    std::fs::write(dir.join("plots"), b"not a directory").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_curio"))
        .args(["resume", dir.to_str().unwrap(), "--quiet"])
        .output()
        .unwrap();
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("plots not written"), "{stderr}");
    let line = stdout.lines().find(|l| l.starts_with("results in")).unwrap_or_else(|| panic!("{stdout}"));
    assert!(line.ends_with(": metrics.csv, contexts.csv, summary.json"), "{line}");
    // With the way clear, both plots are listed.
    std::fs::remove_file(dir.join("plots")).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_curio"))
        .args(["resume", dir.to_str().unwrap(), "--quiet"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("summary.json, plots/learning_curve.png, plots/contexts.png"), "{stdout}");
    assert!(dir.join("plots/contexts.png").exists());
}
