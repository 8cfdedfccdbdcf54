//! One learner iteration of a preset with a full training set: every dual,
//! the GP and KDE cross-validation and the policy fits, with episodes on one
//! in-process worker.
//!
//! `cargo bench -p curio-learner --bench iteration`

use std::hint::black_box;

use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use curio_learner::run::trial::TrialState;
use curio_learner::run::{Dispatch, InProcess};

mod support;
use support::{Steps, episode_batch, experiment, iterate};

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

/// One trial's learner step on the README preset's own data (reaching
/// REPS, its 400 kept samples, from iteration 100 on): the dual, the
/// mixture fit and the evaluation's snapshot, as `curio run --trials 1
/// --threads T` runs them, on one and on two threads; and the fit alone,
/// on the dual's weights, as a learner step calls it.
///
/// The steps are those of consecutive iterations, the episodes between
/// them run untimed, so that the trial's caches hold what they hold in a
/// run (the feature rows of the samples kept from the last iteration, the
/// last policy's snapshot); every 20 iterations the trial starts again
/// from iteration 100, so that the policy stays the one of that stage of a
/// run, and the first iteration after that, whose caches are empty, is not
/// timed.
fn one_trial(c: &mut Criterion) {
    use curio_learner::core::features::feature_matrix;
    use curio_learner::core::reps::newton::NewtonSettings;
    use curio_learner::core::reps::{DualSolver, RepsProblem};
    use curio_learner::experiment::{PolicyLearner, PolicyModel};
    use curio_learner::run::threads::Threads;
    use curio_proto::{Purpose, StreamKey};

    let exp = experiment("reaching-reps", 400);
    let mut dispatch = InProcess::new(&exp.file.task.id, 1).unwrap();
    let mut state = TrialState::new(&exp, 0).unwrap();
    while state.next_iteration < 100 {
        iterate(&exp, &mut state, &mut dispatch);
    }
    let threads = [Threads::new(1), Threads::new(2)];
    let mut group = c.benchmark_group("learner_step_reaching_reps");
    for (name, exec) in [("1thread", &threads[0]), ("2threads", &threads[1])] {
        let mut steps = Steps::new(&exp, &state);
        group.bench_function(name, |b| b.iter_custom(|iters| steps.time(iters, &mut dispatch, exec, false)));
    }
    group.finish();

    let prepared = state.prepare_training(&exp).unwrap();
    let results = dispatch.run(episode_batch(&exp, &prepared)).unwrap();
    // The training set and the dual's weights of that step.
    let mut t = state.clone();
    t.absorb_training(&exp, &prepared, &results).unwrap();
    let (PolicyLearner::Reps { epsilon, features, .. }, PolicyModel::Gmm(params)) =
        (&exp.learner, &exp.model)
    else {
        panic!("reaching-reps is REPS with a mixture policy")
    };
    let phi = feature_matrix(features, t.training.contexts().as_ref()).unwrap();
    let rewards = t.training.rewards();
    let problem = RepsProblem::builder(&rewards, phi.as_ref()).epsilon(*epsilon).build().unwrap();
    let weights = NewtonSettings::default().solve(&problem).unwrap().weights;
    let joint = t.training.joint();
    println!("reaching-reps after 100 iterations: {} samples × {} dimensions", joint.nrows(), joint.ncols());
    let mut group = c.benchmark_group("mixture_fit_reaching_reps_n400");
    for (name, exec) in [("1thread", &threads[0]), ("2threads", &threads[1])] {
        group.bench_function(name, |b| {
            b.iter(|| {
                let mut stream = StreamKey::new(exp.file.seed, 0, 100, Purpose::GMM_INIT, u64::MAX).stream();
                params.fit_model_with(black_box(joint.as_ref()), &weights, &mut stream, exec).unwrap()
            })
        });
    }
    group.finish();
}

/// One trial's whole learner step, as `curio run --trials 1 --threads T`
/// runs it, on one and on two threads, for the presets whose step is not
/// the README preset's: LocalREPS on reaching (the query batches' duals
/// and fits, for the training and the evaluation contexts) and ActiveREPS
/// on table tennis (the context step's GP, dual and KDE cross-validation).
/// Consecutive iterations from iteration 100 on, the episodes untimed, the
/// trial started again from iteration 100 every 20 steps (the first step
/// after that untimed), as in [`one_trial`].
fn one_trial_presets(c: &mut Criterion) {
    use curio_learner::run::threads::Threads;

    let threads = [Threads::new(1), Threads::new(2)];
    for preset in ["reaching-localreps", "table-tennis-active"] {
        let exp = experiment(preset, 400);
        let mut dispatch = InProcess::new(&exp.file.task.id, 1).unwrap();
        let mut state = TrialState::new(&exp, 0).unwrap();
        while state.next_iteration < 100 {
            iterate(&exp, &mut state, &mut dispatch);
        }
        let mut group = c.benchmark_group(format!("learner_step_{}", preset.replace('-', "_")));
        group.sample_size(20);
        for (name, exec) in [("1thread", &threads[0]), ("2threads", &threads[1])] {
            let mut steps = Steps::new(&exp, &state);
            group.bench_function(name, |b| {
                b.iter_custom(|iters| steps.time(iters, &mut dispatch, exec, true))
            });
        }
        group.finish();
    }
}

criterion_group!(benches, bench, one_trial, one_trial_presets);
criterion_main!(benches);
