//! What the learner benches share: the presets, one iteration of a trial,
//! and a trial's consecutive learner steps timed on an executor.

use std::hint::black_box;
use std::path::Path;
use std::time::{Duration, Instant};

use curio_learner::core::exec::Executor;
use curio_learner::experiment::{Experiment, ExperimentFile, LocalFitKind};
use curio_learner::run::trial::{Step, StepProfile, TrialState};
use curio_learner::run::{Dispatch, InProcess};
use curio_proto::EpisodeBatch;

/// A preset with room for `max_samples`; a name ending in `/independent`
/// is the preset with the thesis' per-query mixture fits.
pub fn experiment(name: &str, max_samples: usize) -> Experiment {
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

/// The episodes of `p` as a batch for the workers.
pub fn episode_batch(exp: &Experiment, p: &curio_learner::run::trial::Prepared) -> EpisodeBatch {
    EpisodeBatch { seed: exp.file.seed, policies: p.policies.clone(), episodes: p.episodes.clone() }
}

pub fn iterate(exp: &Experiment, t: &mut TrialState, dispatch: &mut InProcess) {
    let prepared = t.prepare_training(exp).unwrap();
    let results = dispatch.run(episode_batch(exp, &prepared)).unwrap();
    let mut report = t.absorb_training(exp, &prepared, &results).unwrap();
    let eval = t.prepare_evaluation(exp).unwrap();
    let eval_results = dispatch.run(episode_batch(exp, &eval)).unwrap();
    t.absorb_evaluation(eval, &eval_results, &mut report);
}

/// Consecutive learner steps of one trial from `start`, as `curio run
/// --trials 1` runs them on an executor, the episodes between them untimed
/// so that the trial's caches hold what they hold in a run; every 20 steps
/// the trial starts again from `start`, its first step untimed (its caches
/// are empty then).
pub struct Steps<'a> {
    exp: &'a Experiment,
    start: &'a TrialState,
    trial: TrialState,
    count: usize,
}

impl<'a> Steps<'a> {
    pub fn new(exp: &'a Experiment, start: &'a TrialState) -> Self {
        Self { exp, start, trial: start.clone(), count: 0 }
    }

    /// The time of `iters` steps: absorbing the training episodes and
    /// preparing the evaluation's policies, and with `preparation` also
    /// preparing the training batch (where LocalREPS solves its queries).
    pub fn time(
        &mut self,
        iters: u64,
        dispatch: &mut InProcess,
        exec: &dyn Executor,
        preparation: bool,
    ) -> Duration {
        let exp = self.exp;
        let mut total = Duration::ZERO;
        for _ in 0..iters {
            if self.count.is_multiple_of(20) {
                self.trial = self.start.clone();
                iterate(exp, &mut self.trial, dispatch);
            }
            self.count += 1;
            let t = &mut self.trial;
            let mut profile = StepProfile::default();
            let mut step = Step { exec, profile: &mut profile };
            let prepared = if preparation {
                let started = Instant::now();
                let prepared = t.prepare_training_with(exp, &mut step).unwrap();
                total += started.elapsed();
                prepared
            } else {
                t.prepare_training(exp).unwrap()
            };
            let results = dispatch.run(episode_batch(exp, &prepared)).unwrap();
            let started = Instant::now();
            let mut report = t.absorb_training_with(exp, &prepared, &results, &mut step).unwrap();
            let eval = t.prepare_evaluation_with(exp, &mut step).unwrap();
            total += started.elapsed();
            let eval_results = dispatch.run(episode_batch(exp, &eval)).unwrap();
            t.absorb_evaluation(black_box(eval), &eval_results, &mut report);
        }
        total
    }
}
