//! A one-trial run spreads its learner step over `--threads` (the mixture
//! fit's components, LocalREPS' queries) and gives the same digest on 1, 2
//! and 4 threads; `--profile` reports where the iterations spent their time.

use std::path::{Path, PathBuf};

use curio_learner::experiment::{ExperimentFile, LocalFitKind};
use curio_learner::run::{self, RunOptions};

fn preset(name: &str) -> ExperimentFile {
    let path =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/experiments").join(format!("{name}.toml"));
    ExperimentFile::from_toml(&std::fs::read_to_string(&path).unwrap()).unwrap()
}

fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("parallel-tests").join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.parent().unwrap()).unwrap();
    dir
}

/// One trial of four iterations of a preset.
fn one_trial(name: &str) -> ExperimentFile {
    let mut f = preset(name);
    f.trials = 1;
    f.iterations = 4;
    f
}

#[test]
fn a_one_trial_run_gives_the_same_digest_with_1_2_and_4_threads() {
    let mut independent = one_trial("reaching-localreps");
    independent.policy.local_fit = LocalFitKind::Independent;
    let cases = [
        ("reps-mixture", one_trial("reaching-reps")),
        ("localreps-warm-start", one_trial("reaching-localreps-active")),
        ("localreps-independent", independent),
    ];
    for (name, file) in cases {
        let digests: Vec<Vec<String>> = [1, 2, 4]
            .into_iter()
            .map(|threads| {
                let dir = scratch(&format!("{name}-{threads}"));
                run::start(&file, &dir, RunOptions { threads, ..RunOptions::default() })
                    .unwrap()
                    .policy_digest
            })
            .collect();
        assert_eq!(digests[0], digests[1], "{name}: 1 vs 2 threads");
        assert_eq!(digests[0], digests[2], "{name}: 1 vs 4 threads");
    }
}

#[test]
fn the_profile_is_in_the_summary_only_when_asked_for() {
    let file = one_trial("reaching-reps");
    let dir = scratch("profile");
    let s =
        run::start(&file, &dir, RunOptions { threads: 2, profile: true, ..RunOptions::default() }).unwrap();
    let p = s.profile.as_ref().expect("a profile was asked for");
    assert_eq!(p.iterations, 4);
    assert_eq!(p.learner_threads, 2);
    assert!(p.fit_s > 0.0 && p.dual_s > 0.0 && p.snapshot_s > 0.0 && p.episodes_s > 0.0, "{p:?}");
    assert!(p.learner_s >= p.fit_s, "{p:?}");
    assert!(p.to_text().contains("mixture/policy fit"));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    for key in ["dual_s", "fit_s", "snapshot_s", "sampling_s", "learner_s", "episodes_s", "outputs_s"] {
        assert!(json["profile"][key].as_f64().is_some(), "summary.json profile lacks {key}");
    }
    let plain = scratch("no-profile");
    let s = run::start(&file, &plain, RunOptions::default()).unwrap();
    assert!(s.profile.is_none());
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(plain.join("summary.json")).unwrap()).unwrap();
    assert!(json.get("profile").is_none());
}
