//! LocalREPS' mixture fit per query: the thesis' independent fit is
//! bit-identical to the runs made before the warm-started fit existed, and
//! the warm-started fit is deterministic across thread counts.

use std::path::{Path, PathBuf};

use curio_learner::experiment::{ExperimentFile, LocalFitKind};
use curio_learner::run::{self, RunOptions};

fn preset(name: &str) -> ExperimentFile {
    let path =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/experiments").join(format!("{name}.toml"));
    ExperimentFile::from_toml(&std::fs::read_to_string(&path).unwrap()).unwrap()
}

fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("local-fit-tests").join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.parent().unwrap()).unwrap();
    dir
}

/// Two trials of four iterations of a LocalREPS preset.
fn tiny(name: &str, fit: LocalFitKind) -> ExperimentFile {
    let mut f = preset(name);
    f.trials = 2;
    f.iterations = 4;
    f.policy.local_fit = fit;
    f
}

/// Golden digests recorded with `curio run` on these settings before the
/// warm-started fit was added (commit 3240725). A changed bit anywhere in the
/// independent fits, the duals or the episodes changes them.
#[test]
fn the_independent_fit_gives_the_digests_recorded_before_the_warm_start() {
    let cases = [
        (
            "reaching-localreps-active",
            [
                "0d4930f9e8b9e52d2a8206d2171959bd114fa1682ffc382fae15fdd3e6440853",
                "416cbdf6117a197942f0496ca4bb99446b50bdd4154f292f5e85f2312ee0b337",
            ],
        ),
        (
            "reaching-localreps",
            [
                "968e40c26167868bcb9b34490e3de2607f8c22181fb80f0eae4aa1c1f6adfb73",
                "f66a2a81ecbb59daec4eaa772eebaeb40ab943a7b74ca18c64377cdcae2d7621",
            ],
        ),
    ];
    for (name, golden) in cases {
        let file = tiny(name, LocalFitKind::Independent);
        let s =
            run::start(&file, &scratch(name), RunOptions { threads: 2, ..RunOptions::default() }).unwrap();
        assert_eq!(s.policy_digest, golden, "{name}");
    }
}

#[test]
fn the_warm_started_fit_gives_the_same_digest_with_1_and_2_threads() {
    let file = tiny("reaching-localreps-active", LocalFitKind::WarmStart);
    let digests: Vec<Vec<String>> = [1, 2]
        .into_iter()
        .map(|threads| {
            let dir = scratch(&format!("warm-start-{threads}"));
            run::start(&file, &dir, RunOptions { threads, ..RunOptions::default() }).unwrap().policy_digest
        })
        .collect();
    assert_eq!(digests[0], digests[1]);
    let independent = tiny("reaching-localreps-active", LocalFitKind::Independent);
    let s = run::start(&independent, &scratch("independent"), RunOptions::default()).unwrap();
    assert_ne!(s.policy_digest, digests[0]);
}
