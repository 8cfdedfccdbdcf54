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

/// Golden digests of the independent fit on these settings. The first
/// ones were recorded with `curio run` before the warm-started fit was added
/// (commit 3240725) and still held at edbb6fe; the digest then moved to the
/// canonical encoding of the policies, and these are the same runs' new
/// digests, recorded at 4b7b1e5 with
/// `curio run FILE --out DIR --threads 2`, FILE being the preset with
/// `trials = 2`, `iterations = 4` and `local_fit = "independent"`. A changed
/// bit anywhere in the independent fits, the duals or the episodes changes
/// them.
#[test]
fn the_independent_fit_gives_the_digests_recorded_before_the_warm_start() {
    let cases = [
        (
            "reaching-localreps-active",
            [
                "52e43f78b07d33c59811051341025fcf50260015addfd7b77b239c91266b6664",
                "05ab69257da6aa84cb8ae7a4d42f5374977d0693f83540e5f2db38edaf70ca14",
            ],
        ),
        (
            "reaching-localreps",
            [
                "91042d47139e85a785a94f7cad7237da9146c75679a75f521acf075187640d2e",
                "02d9a342f91f6920794c32873b98f7c5ba01c518477d4f8eb3f6022152cd8169",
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
