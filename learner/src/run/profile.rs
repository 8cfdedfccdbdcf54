//! Where a run's iterations spend their wall time (`curio run --profile`):
//! the trials' learner steps by stage, the episodes and the outputs.

use serde::Serialize;

use super::trial::StepProfile;

/// A learner step this many times longer than its iteration's episodes
/// makes more workers pointless; the run warns once.
pub(crate) const LEARNER_DOMINATES: f64 = 10.0;

/// Mean wall time per iteration, in seconds, over the iterations of this
/// invocation. The learner stages are summed over the trials (which may run
/// on several threads at once); `learner_s`, `episodes_s` and `outputs_s`
/// are wall time.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct RunProfile {
    /// Iterations measured.
    pub iterations: u32,
    /// Threads each trial's learner step may use.
    pub learner_threads: usize,
    /// The REPS dual.
    pub dual_s: f64,
    /// The policy fit (the mixture's weighted EM).
    pub fit_s: f64,
    /// LocalREPS: the queries' duals and local fits.
    pub local_s: f64,
    /// The ActiveREPS context step.
    pub context_step_s: f64,
    /// Policy snapshots.
    pub snapshot_s: f64,
    /// Drawing the training contexts.
    pub sampling_s: f64,
    /// The learner steps, wall time.
    pub learner_s: f64,
    /// Training and evaluation episodes (dispatch), wall time.
    pub episodes_s: f64,
    /// Handing the iteration to the writer (the tables and checkpoint are
    /// written while the next iteration runs: this is the wait for the
    /// previous one to reach the disk) and the progress line, wall time.
    pub outputs_s: f64,
}

/// The sums behind a [`RunProfile`].
#[derive(Clone, Debug, Default)]
pub(crate) struct ProfileSums {
    pub(crate) iterations: u32,
    pub(crate) stages: StepProfile,
    pub(crate) learner: f64,
    pub(crate) episodes: f64,
    pub(crate) outputs: f64,
}

impl ProfileSums {
    /// The means per iteration.
    pub(crate) fn profile(&self, learner_threads: usize) -> RunProfile {
        let n = f64::from(self.iterations.max(1));
        RunProfile {
            iterations: self.iterations,
            learner_threads,
            dual_s: self.stages.dual / n,
            fit_s: self.stages.fit / n,
            local_s: self.stages.local / n,
            context_step_s: self.stages.context_step / n,
            snapshot_s: self.stages.snapshot / n,
            sampling_s: self.stages.sampling / n,
            learner_s: self.learner / n,
            episodes_s: self.episodes / n,
            outputs_s: self.outputs / n,
        }
    }
}

impl RunProfile {
    /// A table for the terminal, a stage per line with its share of the
    /// iteration.
    #[must_use]
    pub fn to_text(&self) -> String {
        let total = self.learner_s + self.episodes_s + self.outputs_s;
        let share = |v: f64| if total > 0.0 { 100.0 * v / total } else { 0.0 };
        let mut out = format!(
            "profile: {:.3} ms per iteration over {} iteration(s), learner steps on {} thread(s) per trial\n",
            1e3 * total,
            self.iterations,
            self.learner_threads
        );
        let rows = [
            ("learner step (wall)", self.learner_s, true),
            ("  dual", self.dual_s, false),
            ("  mixture/policy fit", self.fit_s, false),
            ("  LocalREPS duals and fits", self.local_s, false),
            ("  context step", self.context_step_s, false),
            ("  snapshot", self.snapshot_s, false),
            ("  sampling", self.sampling_s, false),
            ("episodes (wall)", self.episodes_s, true),
            ("outputs (wall)", self.outputs_s, true),
        ];
        for (name, value, always) in rows {
            if always || value > 0.0 {
                out.push_str(&format!("  {name:<28} {:>10.3} ms  {:>5.1} %\n", 1e3 * value, share(value)));
            }
        }
        out
    }
}
