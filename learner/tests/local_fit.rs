//! LocalREPS' mixture fit per query: the thesis' independent fit gives its
//! recorded digests, and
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

/// Golden digests of the independent fit on these settings. The first
/// ones were recorded with `curio run` before the warm-started fit was added
/// (commit 3240725) and still held at edbb6fe; the digest then moved to the
/// canonical encoding of the policies (recorded at 4b7b1e5), and again when
/// the mixture fit moved to the batched kernels, which round in another
/// order: these are the same runs' digests at that commit (50bde35),
/// recorded with `curio run FILE --out DIR --threads 2`, FILE being the preset with
/// `trials = 2`, `iterations = 4` and `local_fit = "independent"`; then
/// re-recorded the same way when the REPS dual moved to sample blocks,
/// which rounds every local dual differently, together with the mixture
/// fit's own kernels (see `tests/golden.rs`). A changed
/// bit anywhere in the independent fits, the duals or the episodes changes
/// them.
#[test]
fn the_independent_fit_gives_the_recorded_digests() {
    let cases = [
        (
            "reaching-localreps-active",
            [
                "7d16ab531d5af1e3e16982468b803bce125693a72d4908c606e1cb77b6a00e53",
                "333ce75262ed277d6efb9eceeb1dffe037f1e7e81a7a2dda18e0c023a0822397",
            ],
        ),
        (
            "reaching-localreps",
            [
                "7e80be625a01ad9e6fa4f57b9f8fac5ee60c480227d84903f46e2ca0da7d5538",
                "45121ff4adb757cd2e68e74b939f5e660cdda1a780229f6b4c08b5e27f0ce381",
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
