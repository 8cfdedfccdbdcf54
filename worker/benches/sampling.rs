//! Drawing one action from each kind of policy snapshot, seeded.
//!
//! `cargo bench -p curio-worker --bench sampling`

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use curio_proto::{
    ConditionalGmmSnapshot, FeatureMap, GaussianSnapshot, GmrComponent, LinearGaussianSnapshot,
    PolicySnapshot, Purpose, StreamKey,
};
use curio_worker::Sampler;

const CONTEXT_DIM: usize = 2;
const ACTION_DIM: usize = 25;

/// A diagonal-plus-first-column lower factor, `d × d`.
fn chol(d: usize, scale: f64) -> Vec<f64> {
    let mut l = vec![0.0; d * d];
    for i in 0..d {
        l[i * d + i] = scale;
        l[i * d] = 0.1 * scale;
    }
    l[0] = scale;
    l
}

fn policies() -> Vec<(&'static str, PolicySnapshot)> {
    let features = FeatureMap::rbf_grid(&[0.0, -3.0], &[3.0, 3.0], &[5, 5], 1.0).expect("valid grid");
    let nf = features.n_features(CONTEXT_DIM);
    let mut s = StreamKey::new(3, 0, 0, Purpose::TEST, 0).stream();
    let gain = (0..ACTION_DIM * nf).map(|_| 0.1 * s.standard_normal()).collect();
    let lg = PolicySnapshot::LinearGaussian(LinearGaussianSnapshot {
        context_dim: CONTEXT_DIM,
        action_dim: ACTION_DIM,
        features,
        gain,
        chol: chol(ACTION_DIM, 0.2),
    });
    let components = (0..10)
        .map(|k| GmrComponent {
            log_norm: -1.0 - 0.1 * k as f64,
            context_mean: vec![0.3 * k as f64, -3.0 + 0.6 * k as f64],
            context_whitener: vec![1.0, 0.0, 0.2, 0.8],
            regression: (0..ACTION_DIM * CONTEXT_DIM).map(|_| 0.1 * s.standard_normal()).collect(),
            offset: (0..ACTION_DIM).map(|_| s.standard_normal()).collect(),
            chol: chol(ACTION_DIM, 0.1),
        })
        .collect();
    let gmm = PolicySnapshot::ConditionalGmm(ConditionalGmmSnapshot {
        context_dim: CONTEXT_DIM,
        action_dim: ACTION_DIM,
        components,
    });
    let gauss = PolicySnapshot::Gaussian(GaussianSnapshot {
        mean: vec![0.0; ACTION_DIM],
        chol: chol(ACTION_DIM, 0.3),
    });
    vec![("linear-gaussian-rbf26", lg), ("conditional-gmm-10", gmm), ("gaussian", gauss)]
}

fn sampling(c: &mut Criterion) {
    for (name, policy) in policies() {
        let mut sampler = Sampler::new(policy, CONTEXT_DIM, ACTION_DIM, None).expect("valid snapshot");
        let mut out = vec![0.0; ACTION_DIM];
        let mut episode = 0u64;
        c.bench_function(&format!("sample/{name}/25d"), |b| {
            b.iter(|| {
                let mut stream = StreamKey::new(1, 0, 0, Purpose::ACTION, episode).stream();
                episode += 1;
                sampler.sample_into(black_box(&[1.5, 0.5]), &mut stream, &mut out).expect("valid context");
                black_box(out[0])
            });
        });
    }
}

criterion_group!(benches, sampling);
criterion_main!(benches);
