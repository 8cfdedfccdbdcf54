//! Contextual REPS on the 5-link reaching task, end to end in one process.
//!
//! `cargo run --release -p curio-learner --example reaching_reps [ITERATIONS] [SEED]`
//!
//! Each iteration runs 20 episodes at uniform goals with actions drawn from
//! the linear-Gaussian policy, solves the REPS dual over the newest 400
//! samples (ε = 0.8, 26 RBF features, thesis §5.2), refits the policy by
//! weighted maximum likelihood and evaluates its mean on 20 fixed goals.

use curio_learner::core::features::{FeatureMap, feature_matrix};
use curio_learner::core::policy::{LinearGaussian, LinearGaussianParams};
use curio_learner::core::reps::{DualSolver, RepsProblem, Solver};
use curio_learner::core::samples::{Sample, TrainingSet};
use curio_proto::{PolicySnapshot, Purpose, StreamKey};
use curio_worker::{Sampler, make_env};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let iterations: u32 = args.next().map(|a| a.parse()).transpose()?.unwrap_or(100);
    let seed: u64 = args.next().map(|a| a.parse()).transpose()?.unwrap_or(1);
    let (episodes, trial, epsilon) = (20u64, 0u32, 0.8);

    let env = make_env("reaching")?;
    let bounds = env.context_bounds().clone();
    let (ds, da) = (env.context_dim(), env.action_dim());
    let dual_features = FeatureMap::rbf_grid(bounds.low(), bounds.high(), &[5, 5], 1.0)?;
    let fit = LinearGaussianParams::new(FeatureMap::Linear).covariance_regulariser(1e-6)?;
    let mut policy = LinearGaussian::isotropic(FeatureMap::Linear, ds, &vec![0.0; da], &vec![0.3; da])?;
    let mut set = TrainingSet::new(ds, da, 400)?;
    let uniform = |purpose, iteration, index| {
        let mut s = StreamKey::new(seed, trial, iteration, purpose, index).stream();
        (0..ds).map(|j| s.uniform_in(bounds.low()[j], bounds.high()[j])).collect::<Vec<f64>>()
    };
    let eval_contexts: Vec<Vec<f64>> = (0..20).map(|i| uniform(Purpose::EVAL_CONTEXT, 0, i)).collect();

    println!("iteration  train_reward  eval_reward      eta      kl");
    for iteration in 0..iterations {
        let mut sampler = Sampler::for_env(PolicySnapshot::LinearGaussian(policy.snapshot()), env.as_ref())?;
        let mut batch = Vec::with_capacity(episodes as usize);
        for episode in 0..episodes {
            let context = uniform(Purpose::CONTEXT, iteration, episode);
            let mut stream = StreamKey::new(seed, trial, iteration, Purpose::ACTION, episode).stream();
            let action = sampler.sample(&context, &mut stream)?;
            let reward = env.rollout(&context, &action)?.reward;
            batch.push(Sample { context, action, reward, iteration, episode });
        }
        let train = batch.iter().map(|s| s.reward).sum::<f64>() / episodes as f64;
        set.extend(batch)?;

        let contexts = set.contexts();
        let phi = feature_matrix(&dual_features, contexts.as_ref())?;
        let rewards = set.rewards();
        let problem = RepsProblem::builder(&rewards, phi.as_ref()).epsilon(epsilon).build()?;
        let solution = Solver::default().solve(&problem)?;
        policy = fit.fit(contexts.as_ref(), set.actions().as_ref(), &solution.weights)?;

        let mut mean_sampler =
            Sampler::for_env(PolicySnapshot::LinearGaussian(policy.snapshot()), env.as_ref())?;
        let mut eval = 0.0;
        for c in &eval_contexts {
            eval += env.rollout(c, &mean_sampler.mean(c)?)?.reward / eval_contexts.len() as f64;
        }
        if iteration % 10 == 0 || iteration + 1 == iterations {
            println!("{iteration:9}  {train:12.4}  {eval:11.4}  {:7.4}  {:6.4}", solution.eta, solution.kl);
        }
    }
    Ok(())
}
