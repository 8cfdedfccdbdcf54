//! The run warns once when a learner step dominates its iteration's
//! episodes. Alone in its test binary: tracing caches whether a call site
//! is enabled, and other tests' threads without a subscriber would make
//! this one's capture miss the event.

use std::path::{Path, PathBuf};

use curio_learner::experiment::ExperimentFile;
use curio_learner::run::{self, RunOptions};

fn preset(name: &str) -> ExperimentFile {
    let path =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/experiments").join(format!("{name}.toml"));
    ExperimentFile::from_toml(&std::fs::read_to_string(&path).unwrap()).unwrap()
}

fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("dominating-step-tests").join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.parent().unwrap()).unwrap();
    dir
}

/// A log writer into a shared buffer.
struct Capture(std::sync::Arc<std::sync::Mutex<Vec<u8>>>);

impl std::io::Write for Capture {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(bytes);
        Ok(bytes.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// The mixture fit of the reaching preset takes far more than its 20
/// episodes of 2 µs: the run says so once, and that more workers would
/// not help.
#[test]
fn a_learner_step_that_dominates_its_episodes_is_reported_once() {
    let log = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let sink = std::sync::Arc::clone(&log);
    let subscriber = tracing_subscriber::fmt()
        .with_writer(move || Capture(std::sync::Arc::clone(&sink)))
        .with_ansi(false)
        .finish();
    // Long enough for the training set to fill (400 samples).
    let mut file = preset("reaching-reps");
    file.trials = 1;
    file.iterations = 30;
    tracing::subscriber::with_default(subscriber, || {
        run::start(&file, &scratch("dominates"), RunOptions::default()).unwrap();
    });
    let text = String::from_utf8(log.lock().unwrap().clone()).unwrap();
    let lines: Vec<&str> = text.lines().filter(|l| l.contains("the learner step took")).collect();
    assert_eq!(lines.len(), 1, "{text}");
    assert!(lines[0].contains("more workers will not make this run faster"), "{}", lines[0]);
}
