//! Process tests of hardware workers: leases that stay with a robot while
//! it lives, the episode journal and resuming from it. The robot is a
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
