//! Experiment files that cannot run are refused before any work, naming the
//! keys: values of keys the configuration does not read, values that would
//! fail mid-run, and sizes whose product is beyond the machine.

use std::path::{Path, PathBuf};
use std::process::Command;

use curio_learner::experiment::{ConfigError, ExperimentFile, Machine};

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_owned()
}

fn presets() -> Vec<(String, ExperimentFile)> {
    let mut out: Vec<(String, ExperimentFile)> = std::fs::read_dir(workspace().join("deploy/experiments"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .map(|p| {
            let file = ExperimentFile::from_toml(&std::fs::read_to_string(&p).unwrap()).unwrap();
            (p.file_stem().unwrap().to_string_lossy().into_owned(), file)
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    assert!(out.len() >= 10, "the presets are in deploy/experiments");
    out
}

fn preset(name: &str) -> ExperimentFile {
    presets().into_iter().find(|p| p.0 == name).unwrap().1
}

fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("config-tests").join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// `curio run` of `text`: it must fail before writing anything; returns its
/// stderr.
fn refused(name: &str, text: &str) -> String {
    let dir = scratch(name);
    let exp = dir.join(format!("{name}.toml"));
    std::fs::write(&exp, text).unwrap();
    let out_dir = dir.join("out");
    let out = Command::new(env!("CARGO_BIN_EXE_curio"))
        .args(["run", exp.to_str().unwrap(), "--out", out_dir.to_str().unwrap(), "--quiet"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "{name} ran:\n{err}");
    assert!(!out_dir.exists(), "{name}: nothing is written for a refused experiment");
    err
}

/// Every size key at the largest value validation accepts, on the costliest
/// configuration (LocalREPS with a mixture, ActiveREPS with a
/// cross-validated KDE, local-activation retention).
fn every_key_at_its_maximum() -> ExperimentFile {
    let mut f = preset("reaching-localreps-active");
    f.trials = 1024;
    f.iterations = u32::MAX;
    f.episodes = 100_000;
    f.evaluation.contexts = 100_000;
    f.training_set.max_samples = 1_000_000;
    f.policy.features.kind = curio_learner::experiment::FeatureKind::Rbf;
    f.policy.features.per_dim = vec![64, 64];
    f.policy.components = 256;
    f.policy.em_iterations = 10_000;
    f.policy.local_em_iterations = 10_000;
    f.contexts.region_max_points = 1_000_000;
    f.contexts.window = 500_000;
    f.training_set.rule = curio_learner::experiment::RetentionKind::LocalActivation;
    f
}

#[test]
fn every_preset_passes_the_resource_estimate_with_room_to_spare() {
    // A small machine: 2 GiB, and as many learner threads as trials.
    let small = Machine { memory_bytes: 2 << 30, source: "test" };
    for (name, file) in presets() {
        let exp = file.resolve().unwrap();
        let estimate = exp
            .check_resources(file.trials as usize, &small)
            .unwrap_or_else(|e| panic!("preset {name} is refused: {e}"));
        assert!(estimate.memory_bytes < (1u64 << 30) as f64, "{name}: {estimate:?}");
        // The presets take seconds to an hour; the estimate errs high but
        // stays within a day.
        assert!(estimate.seconds < 86_400.0, "{name}: {estimate:?}");
        exp.check_resources(1, &Machine::this()).unwrap();
    }
}

#[test]
fn every_key_at_its_maximum_is_refused_up_front_naming_the_keys() {
    let file = every_key_at_its_maximum();
    let exp = file.resolve().expect("each value alone is within its limit");
    // Refused even on a machine with a petabyte.
    let huge = Machine { memory_bytes: 1 << 50, source: "test" };
    let e = exp.check_resources(2, &huge).unwrap_err();
    assert!(matches!(e, ConfigError::Resources { .. }), "{e}");
    let message = e.to_string();
    // Four billion iterations of 10⁵ episodes: the reward histories lead.
    for key in ["trials", "iterations", "episodes", "evaluation.contexts", "policy.components"] {
        assert!(message.contains(key), "{key} missing in: {message}");
    }
    assert!(message.contains("EiB"), "{message}");
    // With a thousand iterations the training set is full: the samples lead.
    let mut fewer = file.clone();
    fewer.iterations = 1000;
    let big = Machine { memory_bytes: 1 << 40, source: "test" };
    let message = fewer.resolve().unwrap().check_resources(2, &big).unwrap_err().to_string();
    assert!(message.contains("memory") && message.contains("training_set.max_samples"), "{message}");
    // On a machine with a petabyte it still needs billions of years.
    let message = fewer.resolve().unwrap().check_resources(2, &huge).unwrap_err().to_string();
    assert!(message.contains("years of computing") && message.contains("LocalREPS"), "{message}");
    // And by the command line, on this machine, before anything is written.
    let err = refused("maximum", &file.to_toml());
    assert!(err.contains("memory") && err.contains("MemTotal") && err.contains("lower these keys"), "{err}");
}

#[test]
fn one_size_too_many_is_refused_with_the_key_that_drives_it() {
    // The ActiveREPS value model is a Gaussian process over the previous
    // iteration's episodes: 10⁵ of them are a 10¹⁰-entry kernel matrix.
    let mut f = preset("table-tennis-active");
    f.episodes = 100_000;
    f.training_set.max_samples = 100_000;
    f.contexts.kde_bandwidth = curio_learner::experiment::Bandwidth::Fixed(0.1);
    let exp = f.resolve().unwrap();
    let machine = Machine { memory_bytes: 64 << 30, source: "test" };
    let e = exp.check_resources(1, &machine).unwrap_err().to_string();
    assert!(e.contains("value model") && e.contains("episodes²"), "{e}");
    // A cross-validated KDE over a million samples: 8 TB of distances.
    let mut f = preset("table-tennis-active");
    f.training_set.max_samples = 1_000_000;
    f.iterations = 100_000;
    let e = f.resolve().unwrap().check_resources(1, &machine).unwrap_err().to_string();
    assert!(e.contains("KDE") && e.contains("training_set.max_samples²"), "{e}");
    // Enough memory but centuries of work: a million iterations of
    // LocalREPS with 10⁵ queries.
    let mut f = preset("reaching-1d-localreps");
    f.iterations = 1_000_000;
    f.episodes = 2_000;
    f.training_set.max_samples = 2_000;
    let e = f.resolve().unwrap().check_resources(2, &Machine { memory_bytes: 1 << 50, source: "test" });
    let e = e.unwrap_err().to_string();
    assert!(e.contains("computing") && e.contains("LocalREPS") && e.contains("iterations"), "{e}");
}

#[test]
fn keys_the_configuration_does_not_read_are_refused_by_curio_run() {
    // Contextual REPS with uniform contexts reads none of these.
    let toy = preset("toy").to_toml();
    assert!(toy.contains("learner = \"reps\"") && toy.contains("sampler = \"uniform\""));
    for (name, from, to, key) in [
        ("bandwidth", "bandwidth = 1.5", "bandwidth = nan", "policy.bandwidth"),
        ("components", "components = 10", "components = 0", "policy.components"),
        ("exploration", "exploration = 0.0", "exploration = 7.0", "contexts.exploration"),
        ("kde-bandwidth", "kde_bandwidth = \"cv\"", "kde_bandwidth = -1.0", "contexts.kde_bandwidth"),
        ("window", "window = 15", "window = 0", "contexts.window"),
        (
            "activation-bound",
            "activation_bound = 10.0",
            "activation_bound = inf",
            "training_set.activation_bound",
        ),
    ] {
        assert!(toy.contains(from), "{from} in the toy config");
        let err = refused(name, &toy.replace(from, to));
        assert!(err.contains(&format!("`{key}`")), "{name}: {err}");
    }
}

#[test]
fn values_that_would_fail_mid_run_are_refused_by_curio_run_naming_the_key() {
    let toy = preset("toy").to_toml();
    let err = refused("epsilon", &toy.replacen("epsilon = 1.0", "epsilon = 1e300", 1));
    assert!(err.contains("`policy.epsilon`") && err.contains("at most 100"), "{err}");
    let active = toy
        .replace("sampler = \"uniform\"", "sampler = \"active-reps\"")
        .replace("episodes = 20", "episodes = 2");
    let err = refused("folds", &active);
    assert!(err.contains("`contexts.kde_bandwidth`") && err.contains("folds"), "{err}");
}
