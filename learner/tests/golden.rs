//! Golden digests of the default paths: REPS with the mixture policy,
//! warm-started LocalREPS with ActiveREPS contexts, and ActiveREPS on table
//! tennis, each a preset with a tiny budget run in-process.
//!
//! A changed bit anywhere in the fits, the duals, the context steps or the
//! episodes changes a digest. When a change is meant to change results,
//! re-record the digests with the command below (on the commit that makes
//! the change) and say so in its commit message; otherwise a mismatch is a
//! regression.
//!
//! Every digest was recorded with `curio run FILE --out DIR`, FILE being
//! the preset with the budget that [`tiny`] sets (`trials = 2`,
//! `iterations = 3`), and compared with the in-process run's: the
//! ActiveREPS table-tennis digests at commit 4b7b1e5, the two mixture
//! presets' at commit 50bde35, which moved the mixture fit to the batched
//! kernels (their products and sums round in another order, so every
//! mixture fit changed in its last bits; the ActiveREPS one fits no
//! mixture and kept its digests). `policy_digest` is defined in
//! `learner/src/run/output.rs` (the canonical encoding of
//! `curio_proto::policy`).

use std::path::{Path, PathBuf};

use curio_learner::experiment::{ActiveMode, ExperimentFile, LocalFitKind, ModelKind, SamplerKind};
use curio_learner::run::{self, RunOptions};

fn preset(name: &str) -> ExperimentFile {
    let path =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/experiments").join(format!("{name}.toml"));
    ExperimentFile::from_toml(&std::fs::read_to_string(&path).unwrap()).unwrap()
}

fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("golden-tests").join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.parent().unwrap()).unwrap();
    dir
}

/// Two trials of three iterations: in each trial iterations 1 and 2 update
/// the policy from the episodes so far and (ActiveREPS) take a context
/// step, so every stage of an iteration enters the digest.
fn tiny(name: &str) -> ExperimentFile {
    let mut f = preset(name);
    f.trials = 2;
    f.iterations = 3;
    f
}

fn digests(name: &str, file: &ExperimentFile) -> Vec<String> {
    run::start(file, &scratch(name), RunOptions::default()).unwrap().policy_digest
}

#[test]
fn reps_with_the_mixture_policy_gives_the_recorded_digests() {
    let file = tiny("reaching-reps");
    assert_eq!(file.policy.model, ModelKind::Gmm, "the preset no longer fits a mixture: re-record");
    assert_eq!(
        digests("reaching-reps", &file),
        [
            "ed0099b86cedfdda7e12c5e2fbab9744647efbbea4f6c66bf643277dd751dec8",
            "2052a44c2e0baeb6615a1d4d6d6ac12ff7d74fbb1c8558ff38ceb59e8ce4b2f1",
        ]
    );
}

#[test]
fn warm_started_local_reps_gives_the_recorded_digests() {
    let file = tiny("reaching-localreps-active");
    assert_eq!(
        (file.policy.model, file.policy.local_fit, file.contexts.sampler),
        (ModelKind::Gmm, LocalFitKind::WarmStart, SamplerKind::ActiveReps),
        "the preset no longer runs the warm-started mixture fit: re-record"
    );
    assert_eq!(
        digests("reaching-localreps-active", &file),
        [
            "588bca0071cf1808ddd347183357a3390608290f71d58411c14677387e8eae3b",
            "b470ff00ace41fa58616c35807073db04f956d68395cdfabeb93c1fa98e6e1da",
        ]
    );
}

#[test]
fn active_reps_on_table_tennis_gives_the_recorded_digests() {
    let file = tiny("table-tennis-active");
    assert_eq!(
        (file.contexts.sampler, file.contexts.mode),
        (SamplerKind::ActiveReps, ActiveMode::B),
        "the preset no longer runs ActiveREPS mode b: re-record"
    );
    assert_eq!(
        digests("table-tennis-active", &file),
        [
            "d597b6950b0e8290b1f24e4060521f1577a35dbeb6b45aae1cffaa6c6554e32b",
            "4a0b888126976c5b65cca396f6f5922e6b59b3fcc9e84db154ed6fc0392a3eb0",
        ]
    );
}
