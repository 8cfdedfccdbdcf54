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
    let (returns, phi) = reaching_data(n);
    RepsProblem::builder(&returns, phi.as_ref()).epsilon(EPSILON).build().unwrap()
}

/// The returns and RBF features of [`problem`]'s `n` samples.
fn reaching_data(n: usize) -> (Vec<f64>, Mat<f64>) {
    let mut s = StreamKey::new(1, 0, 0, Purpose::TEST, n as u64).stream();
    let contexts =
        Mat::from_fn(n, 2, |_, j| if j == 0 { s.uniform_in(0.0, 3.0) } else { s.uniform_in(-3.0, 3.0) });
    let map = FeatureMap::rbf_grid(&[0.0, -3.0], &[3.0, 3.0], &[5, 5], 1.0).unwrap();
    let phi = feature_matrix(&map, contexts.as_ref()).unwrap();
    let returns: Vec<f64> = (0..n)
        .map(|i| -(contexts[(i, 0)] - 1.5).powi(2) - 0.5 * contexts[(i, 1)].abs() + 0.3 * s.standard_normal())
        .collect();
    (returns, phi)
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
    // 14 samples, linear features, ε near log 14: the optimum at η's floor,
    // where the joint Newton method gives up and the continuation on η
    // solves it.
    let mut s = StreamKey::new(2014, 0, 0, Purpose::TEST, 451).stream();
    let contexts: Vec<[f64; 2]> =
        (0..14).map(|_| [s.uniform_in(0.0, 3.0), s.uniform_in(-3.0, 3.0)]).collect();
    let phi = Mat::from_fn(14, 3, |i, j| if j == 0 { 1.0 } else { contexts[i][j - 1] });
    let returns: Vec<f64> = contexts
        .iter()
        .map(|c| -(c[0] - 1.0).powi(2) - 0.3 * c[1].abs() + 0.5 * s.standard_normal())
        .collect();
    let p = RepsProblem::builder(&returns, phi.as_ref()).epsilon(2.2192275749178876).build().unwrap();
    let newton = NewtonSettings::default();
    let sol = newton.solve(&p).unwrap();
    assert!(!sol.kl_bound_active && sol.feature_error <= 1e-8, "not solved: {sol:?}");
    println!("floor, n = 14: {} Newton iterations, feature error {:.1e}", sol.iterations, sol.feature_error);
    c.benchmark_group("reps_dual_floor")
        .bench_function(BenchmarkId::new("newton", 14), |b| b.iter(|| newton.solve(black_box(&p)).unwrap()));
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
    // The same fit with its components on two threads (the same bits).
    let two = curio_learner::run::threads::Threads::new(2);
    c.bench_function("gmm_em_k10_it10_n420_d27_2threads", |b| {
        b.iter(|| {
            let mut stream = StreamKey::new(3, 0, 0, Purpose::GMM_INIT, 0).stream();
            params.fit_with(black_box(data.as_ref()), &weights, &mut stream, &two).unwrap()
        })
    });
    // The model alone, as a learner step fits it (the same model, without
    // the E-step of the last components that only the objective needs).
    c.bench_function("gmm_em_k10_it10_n420_d27_model", |b| {
        b.iter(|| {
            let mut stream = StreamKey::new(3, 0, 0, Purpose::GMM_INIT, 0).stream();
            params.fit_model(black_box(data.as_ref()), &weights, &mut stream).unwrap()
        })
    });
    c.bench_function("gmm_em_k10_it10_n420_d27_model_2threads", |b| {
        b.iter(|| {
            let mut stream = StreamKey::new(3, 0, 0, Purpose::GMM_INIT, 0).stream();
            params.fit_model_with(black_box(data.as_ref()), &weights, &mut stream, &two).unwrap()
        })
    });
}

/// The single-core f64 matmul rate of faer on the shapes of one EM
/// iteration at N = 420, K = 10, D = 27 (throughput in flops, so criterion
/// prints flop/s): the stacked whitening `(K D × D) · (D × N)` of the
/// E-step, one component's Gram `(D × N) · (N × D)` of the M-step, and one
/// component's triangular solve `L⁻¹ (D × N)`.
fn peak(c: &mut Criterion) {
    use criterion::Throughput;
    use faer::linalg::matmul::matmul;
    use faer::linalg::triangular_solve::solve_lower_triangular_in_place;
    use faer::{Accum, Par};
    let (n, k, d) = (420usize, 10usize, 27usize);
    let mut s = StreamKey::new(4, 0, 0, Purpose::TEST, 0).stream();
    let a = Mat::from_fn(k * d, d, |_, _| s.standard_normal());
    let x = Mat::from_fn(d, n, |_, _| s.standard_normal());
    let l = Mat::from_fn(d, d, |i, j| {
        if i == j {
            2.0
        } else if j < i {
            0.1 * s.standard_normal()
        } else {
            0.0
        }
    });
    let mut group = c.benchmark_group("f64_peak");
    group.throughput(Throughput::Elements((2 * k * d * d * n) as u64));
    let mut out = Mat::<f64>::zeros(k * d, n);
    group.bench_function("matmul_270x27x420", |b| {
        b.iter(|| matmul(&mut out, Accum::Replace, a.as_ref(), black_box(x.as_ref()), 1.0, Par::Seq))
    });
    group.throughput(Throughput::Elements((2 * d * d * n) as u64));
    let w = Mat::from_fn(d, d, |i, j| if j <= i { a[(i, j)] } else { 0.0 });
    let mut y = Mat::<f64>::zeros(d, n);
    group.bench_function("matmul_27x27x420", |b| {
        b.iter(|| matmul(&mut y, Accum::Replace, w.as_ref(), black_box(x.as_ref()), 1.0, Par::Seq))
    });
    group.bench_function("matmul_27x27x420_alloc", |b| {
        b.iter(|| {
            let mut y = Mat::<f64>::zeros(d, n);
            matmul(&mut y, Accum::Replace, w.as_ref(), black_box(x.as_ref()), 1.0, Par::Seq);
            y
        })
    });
    group.bench_function("trmm_27x27x420", |b| {
        use faer::linalg::matmul::triangular::{BlockStructure, matmul as tri_matmul};
        b.iter(|| {
            tri_matmul(
                &mut y,
                BlockStructure::Rectangular,
                Accum::Replace,
                w.as_ref(),
                BlockStructure::TriangularLower,
                black_box(x.as_ref()),
                BlockStructure::Rectangular,
                1.0,
                Par::Seq,
            )
        })
    });
    let xr = x.transpose().to_owned();
    let mut yr = Mat::<f64>::zeros(n, d);
    group.bench_function("matmul_420x27x27", |b| {
        b.iter(|| matmul(&mut yr, Accum::Replace, black_box(xr.as_ref()), w.transpose(), 1.0, Par::Seq))
    });
    let mut g = Mat::<f64>::zeros(d, d);
    group.bench_function("gram_27x420x27", |b| {
        b.iter(|| matmul(&mut g, Accum::Replace, black_box(x.as_ref()), x.transpose(), 1.0, Par::Seq))
    });
    group.throughput(Throughput::Elements((d * d * n) as u64));
    let mut z = x.clone();
    group.bench_function("trsm_27x27x420", |b| {
        b.iter(|| {
            z.copy_from(&x);
            solve_lower_triangular_in_place(l.as_ref(), z.as_mut(), Par::Seq)
        })
    });
    group.finish();
}

/// Reaching-like samples: 2-D contexts on the box, 25-D actions with some
/// structure, a smooth return with noise.
fn samples(n: usize) -> (Mat<f64>, Mat<f64>, Vec<f64>) {
    let mut s = StreamKey::new(7, 0, 0, Purpose::TEST, n as u64).stream();
    let contexts =
        Mat::from_fn(n, 2, |_, j| if j == 0 { s.uniform_in(0.0, 3.0) } else { s.uniform_in(-3.0, 3.0) });
    let actions = Mat::from_fn(n, 25, |i, j| 0.3 * s.standard_normal() + 0.1 * contexts[(i, j % 2)]);
    let returns = (0..n)
        .map(|i| -(contexts[(i, 0)] - 1.5).powi(2) - 0.5 * contexts[(i, 1)].abs() + 0.3 * s.standard_normal())
        .collect();
    (contexts, actions, returns)
}

/// How the learner step grows: REPS (the dual on 26 RBF features, then the
/// 10-component mixture fit over the 27-D joint samples) at N = 400, 2 000
/// and 10 000 kept samples, and warm-started LocalREPS (420 samples,
/// bandwidth 1.5, a shared fit and one EM iteration per query) with 20,
/// 100 and 500 query contexts; each on one thread.
fn growth(c: &mut Criterion) {
    use curio_learner::core::local_reps::{LocalFit, LocalModel, LocalReps};
    use curio_learner::core::reps::Solver;
    let mut group = c.benchmark_group("learner_step_growth");
    group.sample_size(10);
    let map = FeatureMap::rbf_grid(&[0.0, -3.0], &[3.0, 3.0], &[5, 5], 1.0).unwrap();
    let params = GmmParams::new(10).unwrap().iterations(10).unwrap();
    for n in [400, 2000, 10_000] {
        let (contexts, actions, returns) = samples(n);
        let joint = Mat::from_fn(n, 27, |i, j| if j < 2 { contexts[(i, j)] } else { actions[(i, j - 2)] });
        group.bench_with_input(BenchmarkId::new("reps_dual_and_mixture_fit", n), &n, |b, _| {
            b.iter(|| {
                let phi = feature_matrix(&map, contexts.as_ref()).unwrap();
                let problem = RepsProblem::builder(&returns, phi.as_ref()).epsilon(0.8).build().unwrap();
                let sol = NewtonSettings::default().solve(&problem).unwrap();
                let mut stream = StreamKey::new(3, 0, 0, Purpose::GMM_INIT, 0).stream();
                params.fit(joint.as_ref(), &sol.weights, &mut stream).unwrap()
            })
        });
    }
    let (contexts, actions, returns) = samples(420);
    let local = LocalReps {
        bandwidth: 1.5,
        epsilon: 0.8,
        features: curio_proto::FeatureMap::Quadratic,
        model: LocalModel::Gmm { params: params.clone(), fit: LocalFit::WarmStart { iterations: 1 } },
        kernel_cutoff: 1e-6,
        solver: Solver::default(),
    };
    for q in [20, 100, 500] {
        let mut s = StreamKey::new(8, 0, 0, Purpose::TEST, q as u64).stream();
        let queries: Vec<Vec<f64>> =
            (0..q).map(|_| vec![s.uniform_in(0.0, 3.0), s.uniform_in(-3.0, 3.0)]).collect();
        group.bench_with_input(BenchmarkId::new("localreps_warm_start_queries", q), &q, |b, _| {
            b.iter(|| {
                let mut shared = StreamKey::new(3, 0, 0, Purpose::GMM_INIT, 1).stream();
                local
                    .solve_batch(contexts.as_ref(), actions.as_ref(), &returns, &queries, &mut shared, |k| {
                        StreamKey::new(3, 0, 0, Purpose::GMM_INIT, k as u64).stream()
                    })
                    .unwrap()
            })
        });
    }
    group.finish();
}

/// The dual of the README preset (reaching, `deploy/experiments/reaching-reps.toml`):
/// N = 400 kept samples, 26 RBF features (25 after the bias vanishes in
/// the normalisation) and ε = 0.8. One solve, and its parts at the
/// solution: an evaluation with the gradient and one with the Hessian.
fn dual_reaching(c: &mut Criterion) {
    use curio_learner::core::reps::RepsDual;
    let mut group = c.benchmark_group("reps_dual_reaching");
    let n = 400;
    let (returns, phi) = reaching_data(n);
    let p = RepsProblem::builder(&returns, phi.as_ref()).epsilon(0.8).build().unwrap();
    let newton = NewtonSettings::default();
    let sol = newton.solve(&p).unwrap();
    println!("reaching, n = {n}: {} Newton iterations, {:?}", sol.iterations, sol.evaluations);
    group.bench_function("solve", |b| b.iter(|| newton.solve(black_box(&p)).unwrap()));
    // The same solve with each evaluation's two sample blocks on two
    // threads (the same bits).
    let two = curio_learner::run::threads::Threads::new(2);
    group.bench_function("solve_2threads", |b| b.iter(|| newton.solve_with(black_box(&p), &two).unwrap()));
    // The dual at the solution on the raw (not normalised) features: the
    // cost of one evaluation does not depend on the scaling.
    let dual = RepsDual::new(returns.clone(), phi.clone(), p.base(), p.target().to_vec(), 0.8);
    let mut x = vec![sol.eta];
    x.extend_from_slice(&sol.theta);
    group.bench_function("evaluate_gradient", |b| b.iter(|| dual.evaluate(black_box(&x), 1)));
    group.bench_function("evaluate_gradient_2threads", |b| {
        b.iter(|| dual.evaluate_with(black_box(&x), 1, &two))
    });
    group.bench_function("evaluate_hessian", |b| b.iter(|| dual.evaluate(black_box(&x), 2)));
    group.bench_function("evaluate_hessian_2threads", |b| {
        b.iter(|| dual.evaluate_with(black_box(&x), 2, &two))
    });
    group.finish();
}

/// The policy snapshot of the README preset: the conditional `p(a|s)` of
/// a 10-component mixture over 2 context and 25 action dimensions (fitted
/// on reaching-like samples), on one thread and on two.
fn snapshot(c: &mut Criterion) {
    use curio_learner::core::policy::Gmm;
    let (contexts, actions, _) = samples(400);
    let joint = Mat::from_fn(400, 27, |i, j| if j < 2 { contexts[(i, j)] } else { actions[(i, j - 2)] });
    let weights = vec![1.0 / 400.0; 400];
    let mut stream = StreamKey::new(3, 0, 0, Purpose::GMM_INIT, 0).stream();
    let fit = GmmParams::new(10)
        .unwrap()
        .iterations(10)
        .unwrap()
        .fit(joint.as_ref(), &weights, &mut stream)
        .unwrap();
    let g = fit.model;
    let mut group = c.benchmark_group("policy_snapshot_k10_d27");
    group.bench_function("mixture_new", |b| {
        b.iter(|| Gmm::new(g.weights().to_vec(), g.means().to_vec(), g.covariances().to_vec()).unwrap())
    });
    group.bench_function("conditional", |b| b.iter(|| black_box(&g).conditional(2).unwrap()));
    let cond = g.conditional(2).unwrap();
    group.bench_function("wire", |b| b.iter(|| black_box(&cond).snapshot()));
    // What the learner step does: the conditional straight from the
    // policy state's parts, its components on one and on two threads.
    use curio_learner::core::exec::Sequential;
    use curio_learner::core::policy::ConditionalGmm;
    let rows: Vec<Vec<f64>> = g
        .covariances()
        .iter()
        .map(|c| (0..27).flat_map(|i| (0..27).map(move |j| c[(i, j)])).collect())
        .collect();
    let two = curio_learner::run::threads::Threads::new(2);
    for (name, exec) in [
        ("from_joint", &Sequential as &dyn curio_learner::core::exec::Executor),
        ("from_joint_2threads", &two),
    ] {
        group.bench_function(name, |b| {
            b.iter(|| ConditionalGmm::from_joint(g.weights(), g.means(), black_box(&rows), 2, exec).unwrap())
        });
    }
    group.finish();
}

criterion_group!(benches, dual, dual_reaching, snapshot, em, peak, growth);
criterion_main!(benches);
