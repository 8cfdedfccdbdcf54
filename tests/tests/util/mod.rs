//! A small harness for process tests: a temporary directory per test, unique
//! run ids, the `curio` and `curio-worker` programs, and their logs.

#![allow(dead_code)]

pub mod netns;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread;
use std::time::{Duration, Instant};

/// `curio` (the learner's command line).
pub const CURIO: &str = env!("CARGO_BIN_EXE_curio-under-test");
/// `curio-worker`.
pub const WORKER: &str = env!("CARGO_BIN_EXE_curio-worker-under-test");

/// Long enough for a loaded CI machine; a test that passes waits far less.
pub const PATIENCE: Duration = Duration::from_secs(30);

/// The repository's root.
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ has a parent").to_owned()
}

/// A preset of deploy/experiments.
pub fn preset(name: &str) -> PathBuf {
    root().join("deploy/experiments").join(format!("{name}.toml"))
}

/// A test's own directory and run-id namespace, removed when dropped.
pub struct Scratch {
    pub dir: PathBuf,
    tag: String,
}

impl Scratch {
    pub fn new(tag: &str) -> Self {
        static NEXT: AtomicU32 = AtomicU32::new(0);
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        let tag = format!("{tag}-{}-{n}", std::process::id());
        let dir = std::env::temp_dir().join(format!("curio-tests-{tag}"));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("create the test directory");
        Self { dir, tag }
    }

    /// A run id no other test uses.
    pub fn run_id(&self, what: &str) -> String {
        format!("t-{}-{what}", self.tag)
    }

    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if !thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

/// Lines a child writes to stderr, collected as they come.
#[derive(Clone, Default)]
pub struct Log(Arc<(Mutex<Vec<String>>, Condvar)>);

impl Log {
    fn push(&self, line: String) {
        let (lines, cv) = &*self.0;
        lines.lock().unwrap().push(line);
        cv.notify_all();
    }

    pub fn lines(&self) -> Vec<String> {
        self.0.0.lock().unwrap().clone()
    }

    /// Lines containing every one of `needles`.
    pub fn matching(&self, needles: &[&str]) -> Vec<String> {
        self.lines().into_iter().filter(|l| needles.iter().all(|n| l.contains(n))).collect()
    }

    /// Waits until `count` lines contain every one of `needles`.
    pub fn wait_for(&self, needles: &[&str], count: usize) -> Vec<String> {
        self.wait_for_or(needles, count, &[])
    }

    /// [`wait_for`](Self::wait_for), showing the logs of `others` too if the
    /// lines never come.
    pub fn wait_for_or(&self, needles: &[&str], count: usize, others: &[&Proc]) -> Vec<String> {
        let (lines, cv) = &*self.0;
        let deadline = Instant::now() + PATIENCE;
        let mut guard = lines.lock().unwrap();
        loop {
            let found: Vec<String> =
                guard.iter().filter(|l| needles.iter().all(|n| l.contains(n))).cloned().collect();
            if found.len() >= count {
                return found;
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                let others: Vec<String> = others
                    .iter()
                    .map(|p| format!("--- process {}:\n{}", p.pid(), p.log.lines().join("\n")))
                    .collect();
                panic!(
                    "no {count} log lines with {needles:?} in:\n{}\n{}",
                    guard.join("\n"),
                    others.join("\n")
                );
            }
            guard = cv.wait_timeout(guard, left).unwrap().0;
        }
    }
}

/// A started program whose stderr is collected; killed when dropped.
pub struct Proc {
    pub child: Child,
    pub log: Log,
    reader: Option<thread::JoinHandle<()>>,
}

impl Proc {
    pub fn start(program: &str, args: &[&str]) -> Self {
        Self::start_with_log(program, args, "info")
    }

    /// [`Proc::start`] with `CURIO_LOG` set to `filter`.
    pub fn start_with_log(program: &str, args: &[&str], filter: &str) -> Self {
        let mut child = Command::new(program)
            .args(args)
            .env("CURIO_LOG", filter)
            .env("NO_COLOR", "1")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {program}: {e}"));
        let log = Log::default();
        let stderr = child.stderr.take().expect("piped stderr");
        let sink = log.clone();
        let reader = thread::spawn(move || {
            for line in BufReader::new(stderr).lines() {
                let Ok(line) = line else { break };
                sink.push(line);
            }
        });
        Self { child, log, reader: Some(reader) }
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Waits for the program to end, at most [`PATIENCE`].
    pub fn wait(&mut self) -> ExitStatus {
        let deadline = Instant::now() + PATIENCE;
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                if let Some(r) = self.reader.take() {
                    let _ = r.join();
                }
                return status;
            }
            assert!(Instant::now() < deadline, "process {} did not end; log:\n{}", self.pid(), self.text());
            thread::sleep(Duration::from_millis(20));
        }
    }

    /// Waits for a successful end.
    pub fn success(&mut self) {
        let status = self.wait();
        assert!(status.success(), "{status}; log:\n{}", self.text());
    }

    pub fn text(&self) -> String {
        self.log.lines().join("\n")
    }

    /// Sends `signal` (a `kill` name such as `KILL` or `TERM`).
    pub fn signal(&self, signal: &str) {
        let status = Command::new("kill")
            .arg(format!("-{signal}"))
            .arg(self.pid().to_string())
            .status()
            .expect("kill");
        assert!(status.success(), "kill -{signal} {}", self.pid());
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `curio run PRESET --out DIR --quiet ARGS…`.
pub fn learner(preset_name: &str, out: &Path, args: &[&str]) -> Proc {
    let experiment = preset(preset_name);
    let mut all = vec!["run", experiment.to_str().unwrap(), "--out", out.to_str().unwrap(), "--quiet"];
    all.extend_from_slice(args);
    Proc::start(CURIO, &all)
}

/// `curio run EXPERIMENT --out DIR --quiet ARGS…` for an experiment file
/// the test wrote.
pub fn learner_of(experiment: &Path, out: &Path, args: &[&str]) -> Proc {
    let mut all = vec!["run", experiment.to_str().unwrap(), "--out", out.to_str().unwrap(), "--quiet"];
    all.extend_from_slice(args);
    Proc::start(CURIO, &all)
}

/// `curio-worker --shm --run RUN --task TASK ARGS…`.
pub fn worker(run_id: &str, task: &str, args: &[&str]) -> Proc {
    let mut all = vec!["--shm", "--run", run_id, "--task", task, "--join-timeout", "120"];
    all.extend_from_slice(args);
    Proc::start(WORKER, &all)
}

/// The `policy_digest` list of a finished run.
pub fn digests(dir: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(dir.join("summary.json"))
        .unwrap_or_else(|e| panic!("{}/summary.json: {e}", dir.display()));
    let start = text.find("\"policy_digest\"").expect("a policy_digest key");
    let list = &text[start..];
    let open = list.find('[').unwrap();
    let close = list.find(']').unwrap();
    list[open + 1..close].split(',').map(|s| s.trim().trim_matches('"').to_owned()).collect()
}

/// `metrics.csv` without the wall-clock column, which no two runs share.
pub fn metrics(dir: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(dir.join("metrics.csv")).expect("metrics.csv");
    let header = text.lines().next().unwrap_or("");
    let wall = header.split(',').position(|c| c == "wall_s").expect("metrics.csv has a wall_s column");
    text.lines()
        .map(|l| {
            let mut cells: Vec<&str> = l.split(',').collect();
            if wall < cells.len() {
                cells.remove(wall);
            }
            cells.join(",")
        })
        .collect()
}

/// `contexts.csv`: one row per training episode with its reward.
pub fn contexts(dir: &Path) -> String {
    std::fs::read_to_string(dir.join("contexts.csv")).expect("contexts.csv")
}

/// Rows of `metrics.csv` written so far (iterations × trials), 0 before the
/// file exists.
pub fn metric_rows(dir: &Path) -> usize {
    std::fs::read_to_string(dir.join("metrics.csv")).map_or(0, |t| t.lines().count().saturating_sub(1))
}

/// Waits until `metrics.csv` has at least `rows` rows.
pub fn wait_rows(dir: &Path, rows: usize, learner: &mut Proc) {
    let deadline = Instant::now() + PATIENCE;
    while metric_rows(dir) < rows {
        if let Some(status) = learner.child.try_wait().unwrap() {
            panic!("the learner ended ({status}) before {rows} rows; log:\n{}", learner.text());
        }
        assert!(Instant::now() < deadline, "no {rows} metric rows; log:\n{}", learner.text());
        thread::sleep(Duration::from_millis(5));
    }
}

/// The reference: the same run with in-process threads.
pub fn reference(scratch: &Scratch, preset_name: &str, args: &[&str]) -> PathBuf {
    let out = scratch.path(&format!("{preset_name}-inproc"));
    let mut all = vec!["--transport", "inproc", "--threads", "1"];
    all.extend_from_slice(args);
    learner(preset_name, &out, &all).success();
    out
}

/// Asserts that two finished runs agree bit for bit: digests, metrics (but
/// wall time) and every training episode's context and reward.
pub fn assert_same_run(expected: &Path, got: &Path) {
    assert_eq!(digests(got), digests(expected), "policy_digest of {}", got.display());
    assert_eq!(metrics(got), metrics(expected), "metrics of {}", got.display());
    assert!(contexts(got) == contexts(expected), "contexts.csv of {} differs", got.display());
}

/// A run over shared memory and its in-process reference.
pub struct ShmRun {
    /// The reference run's directory.
    pub expected: PathBuf,
    /// This run's directory.
    pub out: PathBuf,
    /// Its run id, for workers the test starts.
    pub run_id: String,
    /// The learner.
    pub learner: Proc,
}

/// Runs the in-process reference of `preset_name` with `args`, then starts
/// the same run over shared memory with `workers` worker processes (0: the
/// test starts them) and the learner options `extra`.
pub fn shm_run(scratch: &Scratch, preset_name: &str, workers: &str, args: &[&str], extra: &[&str]) -> ShmRun {
    let expected = reference(scratch, preset_name, args);
    let out = scratch.path(&format!("{preset_name}-shm-{workers}"));
    let run_id = scratch.run_id(&format!("{preset_name}-{workers}"));
    let mut all = vec!["--transport", "shm", "--workers", workers, "--run-id", &run_id];
    all.extend_from_slice(args);
    all.extend_from_slice(extra);
    let learner = learner(preset_name, &out, &all);
    ShmRun { expected, out, run_id, learner }
}
