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
/// core's own (the same in-process runs' digests), and when the kernels
/// began to fuse their hot multiply-adds (recorded with `curio run` as
/// above). A changed
/// bit anywhere in the independent fits, the duals or the episodes changes
/// them.
#[test]
fn the_independent_fit_gives_the_recorded_digests() {
    let cases = [
        (
            "reaching-localreps-active",
            [
                "8803ea1211b3f737d8af538c2f33a24bd06628d4dbbeb738e6e403fb6fe24d4b",
                "379a70540fcca4ac56beb596a55071decd640ff4fa53f4ecaf36ee34c9bd6818",
            ],
        ),
        (
            "reaching-localreps",
            [
                "10682ba3658e36e30578d2b8969129b69ec1d0b37a50379fa6deae04f96bee1e",
                "d8b1bceef72e9d8e6da5c09b51fbe07b26b6e0ad845cef57e8d04f50aae75b6b",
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
