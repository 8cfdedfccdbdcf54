//! `curio show`: the pictures of a run's policy, on a finished run, on an
//! interrupted one, and the runs it refuses.

use std::path::{Path, PathBuf};
use std::process::Command;

use curio_learner::experiment::ExperimentFile;
use curio_learner::run::{self, RunOptions};
use curio_learner::show::{ShowError, ShowOptions, show};

fn preset(name: &str) -> ExperimentFile {
    let path =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/experiments").join(format!("{name}.toml"));
    ExperimentFile::from_toml(&std::fs::read_to_string(&path).unwrap()).unwrap()
}

fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("show-tests").join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.parent().unwrap()).unwrap();
    dir
}

/// A run of `preset` with a tiny budget, stopped after `stop_after`
/// iterations if given.
fn tiny_run(preset_name: &str, name: &str, iterations: u32, stop_after: Option<u32>) -> PathBuf {
    let mut file = preset(preset_name);
    file.trials = 2;
    file.iterations = iterations;
    file.evaluation.contexts = 4;
    let dir = scratch(name);
    let options = RunOptions { threads: 2, stop_after, ..RunOptions::default() };
    let _ = run::start(&file, &dir, options).unwrap();
    dir
}

/// A PNG with more in it than a blank canvas: a white 900 × 760 image
/// compresses to a few kilobytes, a drawn one does not.
fn assert_drawn(path: &Path) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(bytes.starts_with(b"\x89PNG\r\n\x1a\n"), "{} is not a PNG", path.display());
    assert!(bytes.len() > 20_000, "{} holds only {} bytes", path.display(), bytes.len());
}

#[test]
fn a_finished_table_tennis_arm_run_shows_its_reward_map_and_paths() {
    let dir = tiny_run("table-tennis-arm-reps", "arm-finished", 3, None);
    let written = show(&dir, &ShowOptions { grid: 11, ..ShowOptions::default() }).unwrap();
    assert_eq!(
        written,
        [dir.join("plots/reward_map.png"), dir.join("plots/paths.png"), dir.join("plots/demonstration.png")]
    );
    for p in &written {
        assert_drawn(p);
    }
    // Another trial, chosen contexts, through the command line.
    let out = Command::new(env!("CARGO_BIN_EXE_curio"))
        .args(["show", dir.to_str().unwrap(), "--trial", "1", "--context=-6.2,0.3", "--context=-5.6,-0.7"])
        .args(["--grid", "5"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("paths.png"));
}

#[test]
fn an_interrupted_reaching_run_shows_its_checkpoint() {
    let dir = tiny_run("reaching-reps", "reaching-interrupted", 6, Some(2));
    let (_, trials) = run::checkpoint::latest(&dir).unwrap();
    assert!(trials.iter().all(|t| t.next_iteration == 2), "the run stopped after 2 of its 6 iterations");
    let written = show(&dir, &ShowOptions { grid: 9, ..ShowOptions::default() }).unwrap();
    assert_eq!(written, [dir.join("plots/reward_map.png"), dir.join("plots/poses.png")]);
    for p in &written {
        assert_drawn(p);
    }
}

#[test]
fn an_earlier_iteration_is_shown_from_a_bit_identical_replay() {
    // The policy after iteration 2 of a 4-iteration run is the final policy
    // of the same run stopped at 2: the same pixels.
    let long = tiny_run("table-tennis-reps", "replay-long", 4, None);
    let short = tiny_run("table-tennis-reps", "replay-short", 2, None);
    let opts = ShowOptions { grid: 7, ..ShowOptions::default() };
    let replayed = show(&long, &ShowOptions { iteration: Some(2), ..opts.clone() }).unwrap();
    assert_eq!(replayed[0], long.join("plots/iteration-2/reward_map.png"));
    let direct = show(&short, &opts).unwrap();
    for (a, b) in replayed.iter().zip(&direct) {
        assert_eq!(
            std::fs::read(a).unwrap(),
            std::fs::read(b).unwrap(),
            "{} differs from {}",
            a.display(),
            b.display()
        );
    }
    // And not those of the final policy, or the comparison shows nothing.
    let last = show(&long, &opts).unwrap();
    assert_ne!(std::fs::read(&last[0]).unwrap(), std::fs::read(&direct[0]).unwrap());
    assert!(!long.join("plots/.replay-2").exists(), "the replay's scratch directory is removed");
    let e = show(&long, &ShowOptions { iteration: Some(5), ..opts }).unwrap_err();
    assert!(e.to_string().contains("iterations 1 to 4"), "{e}");
}

#[test]
fn bad_requests_are_refused_with_what_to_do() {
    let dir = tiny_run("table-tennis-reps", "refusals", 2, None);
    let e = show(&dir, &ShowOptions { trial: 7, ..ShowOptions::default() }).unwrap_err();
    assert!(e.to_string().contains("no trial 7"), "{e}");
    let e =
        show(&dir, &ShowOptions { contexts: vec![vec![0.0, 0.0]], ..ShowOptions::default() }).unwrap_err();
    assert!(e.to_string().contains("not a point of the task's context box"), "{e}");
    let e = show(&dir, &ShowOptions { grid: 1, ..ShowOptions::default() }).unwrap_err();
    assert!(e.to_string().contains("at least 2"), "{e}");
    let local = tiny_run("reaching-localreps", "localreps", 2, None);
    assert!(matches!(show(&local, &ShowOptions::default()), Err(ShowError::LocalReps)));
    let empty = scratch("no-run");
    std::fs::create_dir_all(&empty).unwrap();
    let e = show(&empty, &ShowOptions::default()).unwrap_err();
    assert!(e.to_string().contains("checkpoint"), "{e}");
    let out = Command::new(env!("CARGO_BIN_EXE_curio"))
        .args(["show", dir.to_str().unwrap(), "--context", "x,1"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("finite numbers"));
}
