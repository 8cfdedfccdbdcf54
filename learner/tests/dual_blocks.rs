//! The REPS dual and the policy snapshot give the same bits on the
//! caller's thread alone and on 2 or 3 threads: their work is split by the
//! problem (sample blocks, mixture components), never by the executor.

use curio_learner::core::exec::{Executor, Sequential};
use curio_learner::core::features::{FeatureMap, feature_matrix};
use curio_learner::core::policy::GmmParams;
use curio_learner::core::reps::newton::NewtonSettings;
use curio_learner::core::reps::{DualSolver, RepsDual, RepsProblem, sample_blocks};
use curio_learner::run::threads::Threads;
use curio_proto::{Purpose, StreamKey};
use faer::Mat;

/// `n` reaching contexts, their 26 RBF features and a noisy smooth return.
fn problem(n: usize, epsilon: f64) -> RepsProblem {
    let mut s = StreamKey::new(11, 0, 0, Purpose::TEST, n as u64).stream();
    let contexts =
        Mat::from_fn(n, 2, |_, j| if j == 0 { s.uniform_in(0.0, 3.0) } else { s.uniform_in(-3.0, 3.0) });
    let map = FeatureMap::rbf_grid(&[0.0, -3.0], &[3.0, 3.0], &[5, 5], 1.0).unwrap();
    let phi = feature_matrix(&map, contexts.as_ref()).unwrap();
    let returns: Vec<f64> = (0..n)
        .map(|i| -(contexts[(i, 0)] - 1.5).powi(2) - 0.5 * contexts[(i, 1)].abs() + 0.3 * s.standard_normal())
        .collect();
    RepsProblem::builder(&returns, phi.as_ref()).epsilon(epsilon).build().unwrap()
}

#[test]
fn the_dual_is_the_same_bits_on_any_number_of_threads() {
    let executors: Vec<Box<dyn Executor>> =
        vec![Box::new(Sequential), Box::new(Threads::new(2)), Box::new(Threads::new(3))];
    for n in [350, 400, 1000] {
        let p = problem(n, 0.8);
        assert!(sample_blocks(n, p.n_features() - 1).len() >= 2, "n = {n}: one block");
        let newton = NewtonSettings::default();
        let reference = newton.solve(&p).unwrap();
        let dual =
            RepsDual::new(p.returns().to_vec(), p.features().to_owned(), p.base(), p.target().to_vec(), 0.8);
        let mut x = vec![reference.eta];
        x.extend_from_slice(&reference.theta);
        let eval = dual.evaluate(&x, 2);
        for exec in &executors {
            // Several rounds, so that a helper both spins and sleeps.
            for _ in 0..3 {
                let sol = newton.solve_with(&p, exec.as_ref()).unwrap();
                assert_eq!(sol, reference, "n = {n}, width {}", exec.width());
                let other = dual.evaluate_with(&x, 2, exec.as_ref());
                assert_eq!(other.value.to_bits(), eval.value.to_bits());
                assert_eq!(other.gradient, eval.gradient);
                assert_eq!(other.hessian, eval.hessian);
                assert_eq!(other.weights, eval.weights);
            }
        }
    }
}

#[test]
fn the_conditional_mixture_is_the_same_bits_on_any_number_of_threads() {
    let n = 300;
    let mut s = StreamKey::new(12, 0, 0, Purpose::TEST, 0).stream();
    let joint = Mat::from_fn(n, 9, |i, j| (i % 5) as f64 * (j as f64).cos() + s.standard_normal());
    let weights = vec![1.0 / n as f64; n];
    let mut stream = StreamKey::new(13, 0, 0, Purpose::GMM_INIT, 0).stream();
    let g = GmmParams::new(6).unwrap().fit(joint.as_ref(), &weights, &mut stream).unwrap().model;
    let reference = g.conditional(2).unwrap();
    for threads in [2, 3] {
        let exec = Threads::new(threads);
        for _ in 0..3 {
            assert_eq!(g.conditional_with(2, &exec).unwrap(), reference, "{threads} threads");
        }
    }
    assert!(g.conditional_with(0, &Sequential).is_err());
}
