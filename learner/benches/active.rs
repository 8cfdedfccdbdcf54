//! ActiveREPS hot paths: the value-function GP with LOO-CV, the KDE
//! bandwidth cross-validation, and one whole context step, on the sizes of
//! the table-tennis setup (20 new samples per iteration, 420 kept); the
//! last two also with the cross-validation's blocks on two threads.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use curio_learner::core::active_reps::{ActiveRepsParams, ContextData};
use curio_learner::core::context_box::ContextBox;
use curio_learner::core::exec::{Executor, Sequential};
use curio_learner::core::gp::GpParams;
use curio_learner::core::kde::{BandwidthRule, Kde};
use curio_learner::run::threads::Threads;
use curio_proto::{Purpose, StreamKey};
use faer::Mat;

fn contexts(n: usize, index: u64) -> (Mat<f64>, Vec<f64>) {
    let mut s = StreamKey::new(2014, 0, 0, Purpose::TEST, index).stream();
    let c = Mat::from_fn(n, 2, |_, j| if j == 0 { s.uniform_in(0.0, 3.0) } else { s.uniform_in(-3.0, 3.0) });
    let r = (0..n)
        .map(|i| -(c[(i, 0)] - 1.0).powi(2) - 0.3 * c[(i, 1)].abs() + 0.2 * s.standard_normal())
        .collect();
    (c, r)
}

fn benches(c: &mut Criterion) {
    let (prev_c, prev_r) = contexts(20, 1);
    c.bench_function("gp_loo_cv_fit_20x2", |b| {
        b.iter(|| GpParams::new().fit(black_box(prev_c.as_ref()), black_box(&prev_r)).unwrap())
    });

    let (train_c, train_r) = contexts(420, 2);
    let weights: Vec<f64> = train_r.iter().map(|r| libm::exp(*r)).collect();
    let two = Threads::new(2);
    let execs: [(&str, &dyn Executor); 2] = [("", &Sequential), ("_2threads", &two)];
    for (suffix, exec) in execs {
        c.bench_function(&format!("kde_cv_fit_420x2{suffix}"), |b| {
            b.iter(|| {
                let mut s = StreamKey::new(2014, 0, 1, Purpose::CROSS_VALIDATION, 0).stream();
                let rule = BandwidthRule::cross_validated();
                Kde::fit_with(black_box(train_c.as_ref()), &weights, &rule, &mut s, exec).unwrap()
            })
        });
    }

    let bounds = ContextBox::new(vec![0.0, -3.0], vec![3.0, 3.0]).unwrap();
    let params = ActiveRepsParams::new(1.0).unwrap();
    for (suffix, exec) in execs {
        c.bench_function(&format!("active_reps_context_step_420{suffix}"), |b| {
            b.iter(|| {
                let mut s = StreamKey::new(2014, 0, 1, Purpose::CROSS_VALIDATION, 0).stream();
                params
                    .context_step_with(
                        ContextData::new(prev_c.as_ref(), &prev_r),
                        ContextData::new(black_box(train_c.as_ref()), &train_r),
                        &bounds,
                        &mut s,
                        exec,
                    )
                    .unwrap()
            })
        });
    }
}

criterion_group!(active, benches);
criterion_main!(active);
