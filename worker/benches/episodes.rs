//! One episode of each task on one core, with seeded inputs.
//!
//! `cargo bench -p curio-worker --bench episodes`

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use curio_proto::{Purpose, StreamKey};
use curio_worker::env::{Env, make_env};

fn inputs(env: &dyn Env, seed: u64, n: usize) -> Vec<(Vec<f64>, Vec<f64>)> {
    (0..n as u64)
        .map(|i| {
            let mut s = StreamKey::new(seed, 0, 0, Purpose::TEST, i).stream();
            let b = env.context_bounds();
            let ctx = (0..b.dim()).map(|d| s.uniform_in(b.low()[d], b.high()[d])).collect();
            let act = match env.action_bounds() {
                Some(a) => (0..a.dim()).map(|d| s.uniform_in(a.low()[d], a.high()[d])).collect(),
                None => (0..env.action_dim()).map(|_| 0.3 * s.standard_normal()).collect(),
            };
            (ctx, act)
        })
        .collect()
}

fn episodes(c: &mut Criterion) {
    for id in ["toy", "reaching", "table-tennis", "table-tennis-arm"] {
        let env = make_env(id).expect("known task");
        let cases = inputs(env.as_ref(), 11, 64);
        let mut i = 0;
        c.bench_function(&format!("episode/{id}"), |b| {
            b.iter(|| {
                let (ctx, act) = &cases[i % cases.len()];
                i += 1;
                black_box(env.rollout(black_box(ctx), black_box(act)).expect("valid inputs"))
            });
        });
    }
}

criterion_group!(benches, episodes);
criterion_main!(benches);
