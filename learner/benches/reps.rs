//! Benchmarks of the REPS dual solvers and the weighted EM fit.
//!
//! `cargo bench -p curio-learner --bench reps` (add `--features conic` for
//! the conic solver)

use std::hint::black_box;

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use curio_learner::core::features::{FeatureMap, feature_matrix};
use curio_learner::core::policy::GmmParams;
#[cfg(feature = "conic")]
use curio_learner::core::reps::conic::ConicSettings;
use curio_learner::core::reps::newton::NewtonSettings;
use curio_learner::core::reps::{DualSolver, RepsProblem};
use curio_proto::{Purpose, StreamKey};
use faer::Mat;

const EPSILON: f64 = 0.5;

/// `n` samples on the reaching context box [0,3]×[−3,3] with 26 RBF
/// features (5×5 grid plus bias) and a smooth return with noise.
fn problem(n: usize) -> RepsProblem {
    let mut s = StreamKey::new(1, 0, 0, Purpose::TEST, n as u64).stream();
    let contexts =
        Mat::from_fn(n, 2, |_, j| if j == 0 { s.uniform_in(0.0, 3.0) } else { s.uniform_in(-3.0, 3.0) });
    let map = FeatureMap::rbf_grid(&[0.0, -3.0], &[3.0, 3.0], &[5, 5], 1.0).unwrap();
    let phi = feature_matrix(&map, contexts.as_ref()).unwrap();
    let returns: Vec<f64> = (0..n)
        .map(|i| -(contexts[(i, 0)] - 1.5).powi(2) - 0.5 * contexts[(i, 1)].abs() + 0.3 * s.standard_normal())
        .collect();
    RepsProblem::builder(&returns, phi.as_ref()).epsilon(EPSILON).build().unwrap()
}

fn dual(c: &mut Criterion) {
    let mut group = c.benchmark_group("reps_dual_rbf26");
    for n in [50, 420, 2000] {
        let p = problem(n);
        let newton = NewtonSettings::default();
        let sol = newton.solve(&p).unwrap();
        assert!((sol.kl - EPSILON).abs() <= 1e-8 && sol.feature_error <= 1e-8, "not converged: {sol:?}");
        println!(
            "n = {n}: {} Newton iterations, |KL - eps| = {:.1e}, feature error {:.1e}",
            sol.iterations,
            (sol.kl - EPSILON).abs(),
            sol.feature_error
        );
        group.bench_with_input(BenchmarkId::new("newton", n), &p, |b, p| {
            b.iter(|| newton.solve(black_box(p)).unwrap())
        });
    }
    // The conic reference solver, built with `--features conic`.
    #[cfg(feature = "conic")]
    {
        group.sample_size(10);
        let p = problem(420);
        let conic = ConicSettings::default();
        group.bench_with_input(BenchmarkId::new("conic", 420), &p, |b, p| {
            b.iter(|| conic.solve(black_box(p)).unwrap())
        });
    }
    group.finish();
}

fn em(c: &mut Criterion) {
    let n = 420;
    let mut s = StreamKey::new(2, 0, 0, Purpose::TEST, 0).stream();
    // 2 context + 25 action dimensions with some structure.
    let data = Mat::from_fn(n, 27, |i, j| (i % 7) as f64 * 0.1 * (j as f64).sin() + s.standard_normal());
    let weights: Vec<f64> = (0..n).map(|_| s.uniform()).collect();
    let params = GmmParams::new(10).unwrap().iterations(10).unwrap();
    c.bench_function("gmm_em_k10_it10_n420_d27", |b| {
        b.iter(|| {
            let mut stream = StreamKey::new(3, 0, 0, Purpose::GMM_INIT, 0).stream();
            params.fit(black_box(data.as_ref()), &weights, &mut stream).unwrap()
        })
    });
}

criterion_group!(benches, dual, em);
criterion_main!(benches);
