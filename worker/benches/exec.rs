//! The exec protocol's cost per episode: a batch of 1000 episodes sent to
//! a no-op Python program (worker/benches/noop_env.py) that answers each at
//! once, pipelined (8 in flight, the default) and one at a time (as for
//! hardware), by hand-written JSON and through the Python SDK. Needs
//! `python3`.
//!
//! `cargo bench -p curio-worker --bench exec`

use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};
use curio_worker::env::{Env, EpisodeInput};
use curio_worker::exec::{Control, ExecConfig, ExecEnv};

const EPISODES: usize = 1000;

fn exec(c: &mut Criterion) {
    let program = concat!(env!("CARGO_MANIFEST_DIR"), "/benches/noop_env.py");
    let mut group = c.benchmark_group("exec");
    group.sample_size(10).measurement_time(Duration::from_secs(8));
    for (name, raw) in [("raw", true), ("sdk", false)] {
        for window in [8, 1] {
            let mut command = vec!["python3".to_owned(), program.to_owned()];
            if raw {
                command.push("--raw".to_owned());
            }
            let mut config = ExecConfig::new(command);
            config.window = window;
            config.log = false;
            let env = ExecEnv::start(config, Control::new()).expect("the no-op program starts");
            let contexts: Vec<Vec<f64>> = (0..EPISODES).map(|i| vec![0.001 * i as f64, -0.5]).collect();
            let mut actions: Vec<Vec<f64>> =
                (0..EPISODES).map(|i| vec![0.1 / (1.0 + i as f64), -0.3, 1e-3 * i as f64]).collect();
            group.bench_function(format!("{name}/window-{window}/{EPISODES}-episodes"), |b| {
                b.iter(|| {
                    let mut inputs: Vec<EpisodeInput<'_>> = contexts
                        .iter()
                        .zip(actions.iter_mut())
                        .enumerate()
                        .map(|(i, (c, a))| EpisodeInput {
                            run_id: "bench",
                            trial: 0,
                            iteration: 0,
                            episode: i as u64,
                            context: c,
                            action: a,
                        })
                        .collect();
                    let out = env.rollout_batch(&mut inputs);
                    assert!(out.iter().all(Result::is_ok));
                });
            });
            env.handle().stop("benchmark over");
        }
    }
    group.finish();
}

criterion_group!(benches, exec);
criterion_main!(benches);
