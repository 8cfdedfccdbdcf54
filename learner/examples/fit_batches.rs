//! How a mixture fit splits its time between its batches of tasks and the
//! serial work between them, on one thread and on two.
//!
//! The data and the fit are those of the criterion bench
//! `gmm_em_k10_it10_n420_d27` (10 components, 10 iterations, 27
//! dimensions); `N` sets the number of samples (420 by default). Each of six
//! rounds fits 200 times (10 times when `N` is over 2 000) on one thread,
//! then on two, and prints the shortest fit, the mean, and the mean time
//! inside and outside the executor's batches. With `FITS` set, it only fits
//! that many times on one thread and prints nothing: a run to count
//! instructions with, say, `valgrind --tool=callgrind` (the count of
//! `FITS=11` less that of `FITS=1`, over 10, is one fit's).
//!
//! `cargo run --release -p curio-learner --no-default-features --example fit_batches`

use std::cell::Cell;
use std::io::Write;
use std::time::{Duration, Instant};

use curio_learner::core::exec::{Executor, Sequential};
use curio_learner::core::policy::GmmParams;
use curio_learner::run::threads::Threads;
use curio_proto::{Purpose, StreamKey};
use faer::Mat;

/// An executor that times the batches of another.
struct Timed<'a> {
    inner: &'a dyn Executor,
    inside: Cell<Duration>,
    batches: Cell<usize>,
    tasks: Cell<usize>,
}

impl Executor for Timed<'_> {
    fn run<'a>(&self, tasks: Vec<Box<dyn FnOnce() + Send + 'a>>) {
        let started = Instant::now();
        self.tasks.set(self.tasks.get() + tasks.len());
        self.inner.run(tasks);
        self.inside.set(self.inside.get() + started.elapsed());
        self.batches.set(self.batches.get() + 1);
    }

    fn width(&self) -> usize {
        self.inner.width()
    }
}

fn env_count(name: &str) -> Option<usize> {
    let value = std::env::var(name).ok()?;
    match value.parse() {
        Ok(n) => Some(n),
        Err(_) => {
            eprintln!("{name}={value} is not a count");
            std::process::exit(2);
        }
    }
}

fn main() {
    let n = env_count("N").unwrap_or(420);
    let mut s = StreamKey::new(2, 0, 0, Purpose::TEST, 0).stream();
    let data = Mat::from_fn(n, 27, |i, j| (i % 7) as f64 * 0.1 * (j as f64).sin() + s.standard_normal());
    let weights: Vec<f64> = (0..n).map(|_| s.uniform()).collect();
    let params = GmmParams::new(10).expect("10 components").iterations(10).expect("10 iterations");
    let fit = |exec: &dyn Executor| {
        let mut stream = StreamKey::new(3, 0, 0, Purpose::GMM_INIT, 0).stream();
        std::hint::black_box(params.fit_with(data.as_ref(), &weights, &mut stream, exec).expect("the fit"));
    };
    if let Some(count) = env_count("FITS") {
        (0..count).for_each(|_| fit(&Sequential));
        return;
    }
    let two = Threads::new(2);
    let mut out = std::io::stdout().lock();
    let reps = if n > 2000 { 10 } else { 200 };
    for round in 0..6 {
        for (threads, exec) in [(1, &Sequential as &dyn Executor), (2, &two)] {
            let timed = Timed {
                inner: exec,
                inside: Cell::new(Duration::ZERO),
                batches: Cell::new(0),
                tasks: Cell::new(0),
            };
            let mut best = Duration::MAX;
            let started = Instant::now();
            for _ in 0..reps {
                let one = Instant::now();
                fit(&timed);
                best = best.min(one.elapsed());
            }
            let ms = |d: Duration| d.as_secs_f64() * 1e3 / reps as f64;
            let total = started.elapsed();
            // A closed stdout (`| head`) ends the run.
            let line = writeln!(
                out,
                "round {round}, {threads} thread(s): shortest {:.3} ms, mean {:.3} ms, in batches {:.3} ms, \
                 outside {:.3} ms, {} batches and {} tasks per fit",
                best.as_secs_f64() * 1e3,
                ms(total),
                ms(timed.inside.get()),
                ms(total - timed.inside.get()),
                timed.batches.get() / reps,
                timed.tasks.get() / reps,
            );
            if line.is_err() {
                return;
            }
        }
    }
}
