//! How much faster one trial's learner step is on two threads than on one,
//! measured in pairs: each round times a block of consecutive steps on one
//! thread and a block on two, in alternating order, from the same trial,
//! so that a host that slows down for a while slows both alike. On a
//! shared machine whose speed drifts by tens of percent within a minute,
//! timing one thread count for seconds after the other (as criterion's
//! groups do) moved the ratio by more than the differences it was meant to
//! show. A block's first step is not timed: the executor's helper thread
//! sleeps while the other block runs, and in a run it is still awake when
//! the next step starts (an iteration's episodes take about as long as it
//! spins).
//!
//! `cargo bench -p curio-learner --no-default-features --bench two_threads`
//! (`ROUNDS=n` for another number of rounds per preset than 40, each of
//! 1 + 10 steps per thread count, and `PRESETS=a,b` for other presets
//! than the three below).
//!
//! Per preset it prints the median step on one thread and on two, and the
//! median of the rounds' ratios (a block's time on one thread over its
//! time on two) with the 2.5 and 97.5 percentiles of that median over
//! 2 000 resamplings of the rounds.

mod support;

use std::time::Duration;

use curio_learner::experiment::{ContextSampler, PolicyLearner};
use curio_learner::run::InProcess;
use curio_learner::run::threads::Threads;
use curio_learner::run::trial::TrialState;
use curio_proto::{Purpose, StreamKey};
use support::{Steps, experiment, iterate};

/// The presets of `learner_step_*` in the `iteration` bench.
const PRESETS: &[&str] = &["reaching-reps", "reaching-localreps", "table-tennis-active"];

/// Timed steps per block.
const BLOCK: u64 = 10;

fn main() {
    // As `curio` sets them (learner/src/bin/curio.rs): the heap keeps what
    // a step frees for the next one.
    #[allow(unsafe_code)]
    // SAFETY: `mallopt` only sets two of the allocator's thresholds, before
    // any other thread runs.
    unsafe {
        libc::mallopt(libc::M_TRIM_THRESHOLD, 256 << 20);
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
    }
    // `cargo bench` passes `--bench`; a filter picks presets too.
    let filter: Option<String> = std::env::args().skip(1).find(|a| !a.starts_with('-'));
    let rounds = match std::env::var("ROUNDS") {
        Ok(v) => v.parse::<usize>().unwrap_or_else(|_| panic!("ROUNDS={v} is not a count")),
        Err(_) => 40,
    };
    let presets: Vec<String> = match std::env::var("PRESETS") {
        Ok(v) => v.split(',').map(str::to_owned).collect(),
        Err(_) => PRESETS.iter().map(|&p| p.to_owned()).collect(),
    };
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!(
        "{rounds} rounds of {BLOCK} steps per thread count and preset; load average at start {}",
        load.split_whitespace().take(3).collect::<Vec<_>>().join(" ")
    );
    println!("{:<22} {:>12} {:>12} {:>22}", "preset", "1 thread", "2 threads", "1 thread / 2 threads");
    let threads = [Threads::new(1), Threads::new(2)];
    for preset in presets.iter().filter(|p| filter.as_ref().is_none_or(|f| p.contains(f.as_str()))) {
        let exp = experiment(preset, 400);
        let mut dispatch = InProcess::new(&exp.file.task.id, 1).unwrap();
        let mut state = TrialState::new(&exp, 0).unwrap();
        while state.next_iteration < 100 {
            iterate(&exp, &mut state, &mut dispatch);
        }
        // LocalREPS and ActiveREPS prepare the training batch on the
        // executor too (the queries' duals and fits, the context step).
        let preparation = !matches!(exp.contexts, ContextSampler::Uniform)
            || matches!(exp.learner, PolicyLearner::LocalReps(_));
        let mut steps = [Steps::new(&exp, &state), Steps::new(&exp, &state)];
        let mut pairs: Vec<(Duration, Duration)> = Vec::with_capacity(rounds);
        for round in 0..rounds {
            let mut times = [Duration::ZERO; 2];
            for k in [round % 2, 1 - round % 2] {
                steps[k].time(1, &mut dispatch, &threads[k], preparation);
                times[k] = steps[k].time(BLOCK, &mut dispatch, &threads[k], preparation) / BLOCK as u32;
            }
            pairs.push((times[0], times[1]));
        }
        // Per step, medians over the rounds.
        let one = median(pairs.iter().map(|p| p.0.as_secs_f64()).collect());
        let two = median(pairs.iter().map(|p| p.1.as_secs_f64()).collect());
        let ratios: Vec<f64> = pairs.iter().map(|p| p.0.as_secs_f64() / p.1.as_secs_f64()).collect();
        let (low, mid, high) = resampled(&ratios);
        println!(
            "{preset:<22} {:>9.3} ms {:>9.3} ms {mid:>10.3}× [{low:.3}, {high:.3}]",
            one * 1e3,
            two * 1e3
        );
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        return f64::NAN;
    }
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

/// The median of `x`, and the 2.5 and 97.5 percentiles of the medians of
/// 2 000 resamplings of it with replacement (a fixed stream of draws).
fn resampled(x: &[f64]) -> (f64, f64, f64) {
    let n = x.len();
    if n == 0 {
        return (f64::NAN, f64::NAN, f64::NAN);
    }
    let mut draws = StreamKey::new(0, 0, 0, Purpose::TEST, 0).stream();
    let mut medians: Vec<f64> =
        (0..2000).map(|_| median((0..n).map(|_| x[draws.below(n as u64) as usize]).collect())).collect();
    medians.sort_by(f64::total_cmp);
    (medians[50], median(x.to_vec()), medians[1949])
}
