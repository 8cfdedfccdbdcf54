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
/// fit's own kernels (see `tests/golden.rs`), and again when the last
/// library kernels, whose bits follow the processor, gave way to the
/// core's own (the same in-process runs' digests). A changed
/// bit anywhere in the independent fits, the duals or the episodes changes
/// them.
#[test]
fn the_independent_fit_gives_the_recorded_digests() {
    let cases = [
        (
            "reaching-localreps-active",
            [
                "fff75b061dd9fcfeb4e98379411058ab90e8eee00d56b8dac27225178e3ca8c0",
                "a667f0441836f210b34ace7988e493a4348da0e53dd94818abb0a8785184247a",
            ],
        ),
        (
            "reaching-localreps",
            [
                "b5fd20b1628a52a68f66209cd0904c7b74b4c2e475fd22d304db33884faf169c",
                "f664541ab1b2a6baad6f0f510b297608ef6c6e01eb41a49b83cface3c7c70ba6",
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
