//! A progress bar on stderr: trial count, iteration, train and eval reward,
//! episodes per second.

use std::io::{IsTerminal, Write};

use super::trial::IterationReport;

pub(crate) struct Progress {
    enabled: bool,
    terminal: bool,
    iterations: u32,
    trials: usize,
}

impl Progress {
    pub(crate) fn new(enabled: bool, iterations: u32, trials: usize) -> Self {
        Self { enabled, terminal: std::io::stderr().is_terminal(), iterations, trials }
    }

    pub(crate) fn update(&mut self, iteration: u32, reports: &[IterationReport], episodes: u64, wall_s: f64) {
        if !self.enabled {
            return;
        }
        let done = iteration + 1;
        // Without a terminal, print a line every tenth of the run.
        let step = (self.iterations / 10).max(1);
        if !self.terminal && !done.is_multiple_of(step) && done != self.iterations {
            return;
        }
        let mean = |f: fn(&IterationReport) -> f64| {
            reports.iter().map(f).filter(|x| x.is_finite()).sum::<f64>() / reports.len().max(1) as f64
        };
        let width = 24;
        let filled = (width as u64 * u64::from(done) / u64::from(self.iterations.max(1))) as usize;
        let bar: String = "#".repeat(filled) + &".".repeat(width - filled);
        let line = format!(
            "[{bar}] {done}/{} ({} trial{}) train {:.4} eval {:.4} {:.0} episodes/s",
            self.iterations,
            self.trials,
            if self.trials == 1 { "" } else { "s" },
            mean(|r| r.train_reward_mean),
            mean(|r| r.eval_reward_mean),
            if wall_s > 0.0 { episodes as f64 / wall_s } else { 0.0 },
        );
        let mut err = std::io::stderr().lock();
        if self.terminal {
            let _ = write!(err, "\r{line}\x1b[K");
        } else {
            let _ = writeln!(err, "{line}");
        }
        let _ = err.flush();
    }

    pub(crate) fn finish(&mut self) {
        if self.enabled && self.terminal {
            let _ = writeln!(std::io::stderr());
        }
    }
}
