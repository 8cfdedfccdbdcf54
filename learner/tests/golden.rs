//! Golden digests of the default paths: REPS with the mixture policy (and,
//! over six iterations, with its dual started at the last solution),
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
//! mixture and kept its digests). All three were re-recorded when the REPS
//! dual moved to sample blocks (partial sums per block of samples, each
//! with its own log-sum-exp shift, combined in block order; `Φᵀp` by faer;
//! four-lane sums; a vectorised exponential), which rounds every dual,
//! and so every weight, fit and episode after the first iteration,
//! differently; the two mixture presets' at the same commit also for the
//! mixture fit's own kernels (the triangle of the whitening, the Gram
//! tiles, the vectorised exponential in the join), which round the EM in
//! another order again. All three were re-recorded again when the learner's
//! last library kernels (faer's products, Cholesky factor and
//! eigendecomposition, which choose their blocking and fused multiply-adds
//! by the processor) gave way to the core's own: the mixture presets' old
//! digests, recorded on an AVX-512 machine, did not hold on an AVX2 one.
//! Since then the digests are the same on any processor. All three were
//! re-recorded once more when the kernels began to fuse their hot
//! multiply-adds (`f64::mul_add`, rounded once on every processor), which
//! rounds the Gram matrices, the factors and the fit differently, again
//! each compared with `curio run FILE --out DIR`. The six-iteration REPS
//! digests were recorded when the policy dual began to start at the last
//! iteration's solution (the three-iteration ones never do: the bound is
//! first active in iteration 2, so kept their digests). `policy_digest` is defined in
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
            "3af093e21c1f59682f87ef32e72056219dee458d5ea79dbb1c1722f4ed6be768",
            "6a96a8860f01acfba04cb9753259193f77759d23088681c45819d121db42c054",
        ]
    );
}

/// Iterations 3 to 5 start their duals at the last one's solution: a
/// start that changed, or was lost, changes these digests (from the cold
/// start they are `10dee868…` and `947563ed…`).
#[test]
fn reps_with_the_dual_started_at_the_last_solution_gives_the_recorded_digests() {
    let mut file = tiny("reaching-reps");
    file.iterations = 6;
    assert_eq!(
        digests("reaching-reps-six", &file),
        [
            "0b8f31eb3402a2f251749999cf6fb9cf5b1a1d3343ba1bd5b9ef89f843cb52c7",
            "1e839cec8a4f3f031f2333aff7a08214c7808e031921f330b32ff143d3f53afd",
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
            "af9bf2232e35997ea58dd5c6c64aaf1abfe6263f73cb6f576b52dbac50d3cf9b",
            "7af2164ab966f8a5914bdb1aa42470f76875b3e0113c38774f33f95a386759ac",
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
            "583c4ad3715b0dd791d0ccd231ecba52b905fd9e966d9607e64635b3bf8f04ae",
            "f4807b40a52553dc5dc0c12785edba4d75e0aa0320b50bd58c91876fe54598d9",
        ]
    );
}
