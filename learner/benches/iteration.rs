//! One learner iteration of a preset with a full training set: every dual,
//! the GP and KDE cross-validation and the policy fits, with episodes on one
//! in-process worker.
//!
//! `cargo bench -p curio-learner --bench iteration`

use std::hint::black_box;
use std::path::Path;

use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use curio_learner::experiment::{Experiment, ExperimentFile, LocalFitKind};
use curio_learner::run::trial::TrialState;
use curio_learner::run::{Dispatch, InProcess};
use curio_proto::EpisodeBatch;

/// A preset with room for `max_samples`; a name ending in `/independent`
/// is the preset with the thesis' per-query mixture fits.
fn experiment(name: &str, max_samples: usize) -> Experiment {
    let (preset, independent) = match name.strip_suffix("/independent") {
        Some(preset) => (preset, true),
        None => (name, false),
    };
    let path =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/experiments").join(format!("{preset}.toml"));
    let mut file = ExperimentFile::from_toml(&std::fs::read_to_string(path).unwrap()).unwrap();
    file.training_set.max_samples = max_samples;
    if independent {
        file.policy.local_fit = LocalFitKind::Independent;
    }
    file.resolve().unwrap()
}

fn iterate(exp: &Experiment, t: &mut TrialState, dispatch: &mut InProcess) {
    let batch = |p: &curio_learner::run::trial::Prepared| EpisodeBatch {
        seed: exp.file.seed,
        policies: p.policies.clone(),
        episodes: p.episodes.clone(),
    };
    let prepared = t.prepare_training(exp).unwrap();
    let results = dispatch.run(batch(&prepared)).unwrap();
    let mut report = t.absorb_training(exp, &prepared, &results).unwrap();
    let eval = t.prepare_evaluation(exp).unwrap();
    let eval_results = dispatch.run(batch(&eval)).unwrap();
    t.absorb_evaluation(eval, &eval_results, &mut report);
}

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("learner_iteration_420_samples");
    group.sample_size(10);
    for preset in [
        "reaching-reps",
        "reaching-localreps-active",
        "reaching-localreps-active/independent",
        "table-tennis-active",
    ] {
        let exp = experiment(preset, 420);
        let mut dispatch = InProcess::new(&exp.file.task.id, 1).unwrap();
        let mut state = TrialState::new(&exp, 0).unwrap();
        while state.training.len() < 420 && state.next_iteration < 40 {
            iterate(&exp, &mut state, &mut dispatch);
        }
        group.bench_function(preset, |b| {
            b.iter_batched(
                || state.clone(),
                |mut t| {
                    iterate(&exp, &mut t, &mut dispatch);
                    black_box(t)
                },
                BatchSize::LargeInput,
            )
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
