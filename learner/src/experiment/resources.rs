//! What a run will need: an estimate of its peak memory and its computing
//! time from the keys that drive them, checked before any work starts.
//!
//! Each key has an upper limit of its own (checked by
//! [`ExperimentFile::resolve`](super::ExperimentFile::resolve)), but the sizes
//! multiply: every key at its limit asks for petabytes. [`Experiment::estimate`]
//! adds up the largest allocations of a run (per trial, for the episode
//! batch of all trials, and for the learner steps that run at once on up to
//! `threads` threads) and the floating-point work of every iteration, each
//! term with the keys that drive it. The model is deliberately simple (it
//! counts the big matrices and vectors, not every small one) and errs on the
//! high side; its purpose is to refuse, with the reason, what cannot run on
//! this machine, not to predict the run time.
//!
//! Memory terms, `M` the training set bound reached (`min(max_samples,
//! episodes × iterations)`), `F` the REPS features, `Q` the queries of a
//! LocalREPS batch (`max(episodes, evaluation.contexts)`), `K` components,
//! `D` context plus action dimension:
//! - per trial, held for the whole run (twice: the checkpoint encodes a copy):
//!   the training set `M × D`, the reward history `episodes × iterations`
//!   (SAGG-RIAC also its context history), ActiveREPS' KDE points `M × d_s`,
//!   the last evaluation's policies;
//! - the episode batch of all trials with their policies (LocalREPS: one per
//!   episode) and results, twice (the dispatch holds an encoded copy);
//! - per learner step, times `min(threads, trials)`: the REPS feature matrix
//!   and its whitened copy `M × F`; a mixture fit `M × (D + K)`; LocalREPS'
//!   `Q` local duals over `M` samples and `Q` policies; the GP value model's
//!   `episodes²` kernel and pair differences; the cross-validated KDE's `M²`
//!   distances.
//!
//! Time is counted in floating-point operations at 10⁹ per second per
//! thread: Newton on the dual `≈ 25 M F²`, EM `≈ em_iterations · M K D²`,
//! per LocalREPS query a dual and a fit, the GP's hyperparameter search
//! `≈ 35 episodes³`, the KDE's `≈ 30 M²`, local-activation retention `M²`.
//!
//! The machine's memory is read from `/proc/meminfo` (`MemTotal`); where
//! that is not available, [`FALLBACK_MEMORY_BYTES`] is assumed.

use super::{ConfigError, ContextSampler, Experiment, LocalFitKind, PolicyLearner};
use crate::core::local_reps::LocalModel;

/// Memory assumed when `/proc/meminfo` cannot be read.
pub const FALLBACK_MEMORY_BYTES: u64 = 16 << 30;

/// Longest estimated computing time accepted: a run estimated to take
/// longer is surely a slip of a key, and the estimate names the keys.
pub const MAX_SECONDS: f64 = 365.0 * 24.0 * 3600.0;

/// Floating-point operations per second and thread the time estimate
/// assumes.
const FLOPS_PER_THREAD: f64 = 1e9;

/// The process itself, its threads' stacks and the tasks' tables.
const BASE_BYTES: f64 = 64.0 * 1024.0 * 1024.0;

/// One contribution to an estimate.
#[derive(Clone, Debug, PartialEq)]
pub struct Term {
    /// What it is.
    pub what: &'static str,
    /// The experiment keys that drive it.
    pub keys: &'static str,
    /// Bytes (memory) or seconds (time).
    pub amount: f64,
}

/// Peak memory and computing time of a run, with their largest terms.
#[derive(Clone, Debug, PartialEq)]
pub struct ResourceEstimate {
    /// Peak memory in bytes.
    pub memory_bytes: f64,
    /// The memory terms, largest first.
    pub memory: Vec<Term>,
    /// Computing time in seconds.
    pub seconds: f64,
    /// The time terms, largest first.
    pub time: Vec<Term>,
}

/// What the machine offers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Machine {
    /// Physical memory in bytes.
    pub memory_bytes: u64,
    /// Where that number comes from (for messages).
    pub source: &'static str,
}

impl Machine {
    /// This machine: `MemTotal` of `/proc/meminfo`, or
    /// [`FALLBACK_MEMORY_BYTES`] if that cannot be read.
    #[must_use]
    pub fn this() -> Self {
        std::fs::read_to_string("/proc/meminfo").ok().and_then(|text| mem_total(&text)).map_or(
            Self { memory_bytes: FALLBACK_MEMORY_BYTES, source: "assumed; /proc/meminfo unreadable" },
            |b| Self { memory_bytes: b, source: "MemTotal in /proc/meminfo" },
        )
    }
}

/// `MemTotal` of a `/proc/meminfo` text, in bytes.
fn mem_total(meminfo: &str) -> Option<u64> {
    let line = meminfo.lines().find(|l| l.starts_with("MemTotal:"))?;
    let mut fields = line["MemTotal:".len()..].split_whitespace();
    let value: u64 = fields.next()?.parse().ok()?;
    match fields.next() {
        Some("kB") | None => value.checked_mul(1024),
        _ => None,
    }
}

/// `bytes` for people: `1.5 GiB`.
fn bytes(b: f64) -> String {
    const UNITS: [&str; 7] = ["B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB"];
    let mut v = b;
    let mut unit = 0;
    while v >= 1024.0 && unit + 1 < UNITS.len() {
        v /= 1024.0;
        unit += 1;
    }
    if unit + 1 == UNITS.len() && v >= 1024.0 {
        format!("{v:.1e} {}", UNITS[unit])
    } else {
        format!("{v:.1} {}", UNITS[unit])
    }
}

/// `seconds` for people: `3.2 h`, `41 days`, `2.1e6 years`.
fn duration(s: f64) -> String {
    let days = s / 86_400.0;
    let years = days / 365.0;
    if s < 120.0 {
        format!("{s:.0} s")
    } else if s < 7_200.0 {
        format!("{:.0} min", s / 60.0)
    } else if days < 2.0 {
        format!("{:.1} h", s / 3600.0)
    } else if years < 2.0 {
        format!("{days:.0} days")
    } else if years < 1e6 {
        format!("{years:.0} years")
    } else {
        format!("{years:.1e} years")
    }
}

/// The largest terms, as `amount for what (keys)`, joined.
fn drivers(terms: &[Term], show: impl Fn(f64) -> String) -> String {
    terms
        .iter()
        .take(3)
        .map(|t| format!("{} for {} ({})", show(t.amount), t.what, t.keys))
        .collect::<Vec<_>>()
        .join(", ")
}

fn sorted(mut terms: Vec<Term>) -> Vec<Term> {
    terms.retain(|t| t.amount > 0.0);
    terms.sort_by(|a, b| b.amount.total_cmp(&a.amount));
    terms
}

impl Experiment {
    /// The peak memory and computing time of this experiment run with
    /// `threads` learner threads (see the module docs for the model).
    #[must_use]
    pub fn estimate(&self, threads: usize) -> ResourceEstimate {
        let f = &self.file;
        let ds = self.context_dim() as f64;
        let da = self.action_dim as f64;
        let d = ds + da;
        let trials = f64::from(f.trials);
        let iterations = f64::from(f.iterations);
        let episodes = f64::from(f.episodes);
        let evals = f64::from(f.evaluation.contexts);
        let em = f.policy.em_iterations as f64;
        let local_em = f.policy.local_em_iterations as f64;
        let parallel = (threads.max(1) as f64).min(trials);
        // The training set never holds more than the episodes run so far.
        let m = (f.training_set.max_samples as f64).min(episodes * iterations);
        let k = f.policy.components as f64;
        let gmm = matches!(self.model, super::PolicyModel::Gmm(_));
        let mean_features = match &self.model {
            super::PolicyModel::LinearGaussian(p) => p.features().n_features(self.context_dim()) as f64,
            super::PolicyModel::Gmm(_) => 0.0,
        };
        let (features, local) = match &self.learner {
            PolicyLearner::Reps { features, .. } => (features.n_features(self.context_dim()) as f64, None),
            PolicyLearner::LocalReps(l) => (l.features.n_features(self.context_dim()) as f64, Some(l)),
        };
        let queries = episodes.max(evals);
        // A policy snapshot: a conditional mixture, or a linear-Gaussian gain
        // and covariance (with its feature map's centres).
        let snapshot = 8.0
            * if gmm {
                k * (1.0 + ds + ds * ds + da * ds + da + da * da) + 16.0
            } else {
                da * mean_features + 2.0 * da * da + mean_features * ds + 16.0
            };
        // A fit of the policy model on `n` weighted samples.
        let fit_bytes = |n: f64| {
            8.0 * if gmm {
                2.0 * n * d + 2.0 * n * k + 2.0 * k * d * d
            } else {
                2.0 * n * (mean_features + da)
            }
        };
        let fit_flops = |n: f64, iterations: f64| {
            if gmm {
                iterations * n * k * d * d
            } else {
                2.0 * n * (mean_features * mean_features + mean_features * da)
            }
        };
        let dual_bytes = |n: f64, features: f64| 8.0 * n * (2.0 * features + 3.0);
        let dual_flops = |n: f64, features: f64| 25.0 * n * features * features + n * ds;

        let mut memory = Vec::new();
        let per_trial = 2.0 * trials;
        memory.push(Term {
            what: "the training sets",
            keys: "trials × training_set.max_samples × (context + action dimension)",
            amount: per_trial * m * (d + 13.0) * 8.0,
        });
        memory.push(Term {
            what: "the reward histories",
            keys: "trials × iterations × episodes",
            amount: per_trial * iterations * episodes * 8.0,
        });
        let eval_policies = if local.is_some() { evals } else { 1.0 };
        memory.push(Term {
            what: "the last evaluation's policies",
            keys: "trials × evaluation.contexts × policy.components",
            amount: per_trial * eval_policies * snapshot,
        });
        let batch_policies = if local.is_some() { queries } else { 1.0 };
        memory.push(Term {
            what: "the episode batch",
            keys: "trials × max(episodes, evaluation.contexts), with LocalREPS × policy.components",
            amount: 2.0 * trials * (batch_policies * snapshot + queries * (ds + da + 32.0) * 8.0),
        });

        // One iteration of one trial: its learner steps' peak memory and its work.
        let mut step_bytes = dual_bytes(m, features) + fit_bytes(m) + 8.0 * m * (d + 1.0);
        let mut flops = Vec::new();
        if let Some(l) = local {
            // The warm start keeps every query's dual (weights and support)
            // until the shared fit.
            let kept = match (&l.model, f.policy.local_fit) {
                (LocalModel::Gmm { .. }, LocalFitKind::WarmStart) => queries * m * 16.0,
                _ => 0.0,
            };
            step_bytes = step_bytes.max(
                dual_bytes(m, features)
                    + kept
                    + fit_bytes(m)
                    + 2.0 * queries * snapshot
                    + 8.0 * m * (d + 1.0),
            );
            // Per batch of `q` queries (the training and the evaluation
            // contexts): a local dual and a local fit at each.
            let warm =
                matches!((&l.model, f.policy.local_fit), (LocalModel::Gmm { .. }, LocalFitKind::WarmStart));
            let batch = |q: f64| {
                let fits =
                    if warm { fit_flops(m, em) + q * fit_flops(m, local_em) } else { q * fit_flops(m, em) };
                q * dual_flops(m, features) + fits
            };
            flops.push(Term {
                what: "LocalREPS' local duals and fits",
                keys: "trials × iterations × (episodes + evaluation.contexts) × training_set.max_samples × policy.features, policy.components, policy.em_iterations",
                amount: batch(episodes) + batch(evals),
            });
        } else {
            flops.push(Term {
                what: "the REPS dual and the policy fit",
                keys: "trials × iterations × training_set.max_samples × policy.features, policy.components, policy.em_iterations",
                amount: dual_flops(m, features) + fit_flops(m, em),
            });
        }
        if let ContextSampler::ActiveReps { kde_bandwidth, .. } = &self.contexts {
            let gp = 8.0 * episodes * episodes * (ds / 2.0 + 3.0);
            let kde = if kde_bandwidth.is_none() { 8.0 * m * m } else { 0.0 };
            step_bytes = step_bytes.max(gp + kde + dual_bytes(m, 1.0 + 2.0 * ds) + 8.0 * m * (ds + 8.0));
            memory.push(Term {
                what: "the ActiveREPS value model's kernel matrix",
                keys: "episodes² × min(threads, trials)",
                amount: parallel * gp,
            });
            memory.push(Term {
                what: "the cross-validated KDE's distances",
                keys: "training_set.max_samples² × min(threads, trials); a fixed contexts.kde_bandwidth needs none",
                amount: parallel * kde,
            });
            memory.push(Term {
                what: "the ActiveREPS context distributions",
                keys: "trials × training_set.max_samples",
                amount: per_trial * m * (ds + 8.0) * 8.0,
            });
            flops.push(Term {
                what: "the ActiveREPS value model",
                keys: "trials × iterations × episodes³",
                amount: 35.0 * episodes * episodes * episodes + m * episodes,
            });
            flops.push(Term {
                what: "the cross-validated KDE",
                keys: "trials × iterations × training_set.max_samples²",
                amount: if kde_bandwidth.is_none() { 30.0 * m * m * ds } else { 0.0 },
            });
        }
        if let ContextSampler::SaggRiac { .. } = &self.contexts {
            memory.push(Term {
                what: "the SAGG-RIAC histories",
                keys: "trials × iterations × episodes",
                amount: per_trial * iterations * episodes * (ds + 8.0) * 8.0
                    + parallel * iterations * episodes * (ds + 8.0) * 8.0,
            });
            flops.push(Term {
                what: "rebuilding the SAGG-RIAC regions",
                keys: "trials × iterations² × episodes",
                amount: 10.0 * iterations * episodes * ds,
            });
        }
        if self.retention.local_activation.is_some() {
            flops.push(Term {
                what: "the local-activation retention rule",
                keys: "trials × iterations × training_set.max_samples²",
                amount: m * m * ds,
            });
        }
        memory.push(Term {
            what: "the learner steps that run at once",
            keys: "min(threads, trials) × training_set.max_samples × policy.features, policy.components; LocalREPS × max(episodes, evaluation.contexts)",
            amount: parallel * step_bytes,
        });
        let memory = sorted(memory);
        let memory_bytes = BASE_BYTES + memory.iter().map(|t| t.amount).sum::<f64>();
        // Each iteration of each trial; trials run on up to `threads` threads.
        let scale = trials * iterations / (parallel * FLOPS_PER_THREAD);
        let time = sorted(
            flops
                .into_iter()
                .map(|t| Term { amount: t.amount * scale, ..t })
                .chain(std::iter::once(Term {
                    what: "the episodes",
                    keys: "trials × iterations × (episodes + evaluation.contexts)",
                    // A rollout costs some 10⁵ operations; episodes run on `threads` threads too.
                    amount: trials * iterations * (episodes + evals) * 1e5
                        / (threads.max(1) as f64 * FLOPS_PER_THREAD),
                }))
                .collect(),
        );
        let seconds = time.iter().map(|t| t.amount).sum();
        ResourceEstimate { memory_bytes, memory, seconds, time }
    }

    /// Refuses an experiment that would not fit in `machine`'s memory, or
    /// would compute for more than [`MAX_SECONDS`], with `threads` learner
    /// threads. Returns the estimate otherwise.
    ///
    /// # Errors
    /// [`ConfigError::Resources`] with the estimate and the keys that drive
    /// it.
    pub fn check_resources(
        &self,
        threads: usize,
        machine: &Machine,
    ) -> Result<ResourceEstimate, ConfigError> {
        let estimate = self.estimate(threads);
        if !(estimate.memory_bytes <= machine.memory_bytes as f64) {
            return Err(ConfigError::Resources {
                needed: format!("about {} of memory", bytes(estimate.memory_bytes)),
                limit: format!(
                    "this machine has {} ({})",
                    bytes(machine.memory_bytes as f64),
                    machine.source
                ),
                drivers: drivers(&estimate.memory, bytes),
            });
        }
        if !(estimate.seconds <= MAX_SECONDS) {
            return Err(ConfigError::Resources {
                needed: format!("roughly {} of computing on {threads} thread(s)", duration(estimate.seconds)),
                limit: format!("curio refuses runs estimated at more than {}", duration(MAX_SECONDS)),
                drivers: drivers(&estimate.time, duration),
            });
        }
        tracing::info!(
            "estimated peak memory {} (this machine: {}), roughly {} of computing on {threads} thread(s)",
            bytes(estimate.memory_bytes),
            bytes(machine.memory_bytes as f64),
            duration(estimate.seconds)
        );
        Ok(estimate)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mem_total_is_read_in_kib() {
        let text = "MemTotal:       24524416 kB\nMemFree:         8531200 kB\n";
        assert_eq!(mem_total(text), Some(24_524_416 * 1024));
        assert_eq!(mem_total("MemFree: 1 kB\n"), None);
        assert_eq!(mem_total("MemTotal: lots kB\n"), None);
        assert!(Machine::this().memory_bytes > 0);
    }

    #[test]
    fn amounts_read_well() {
        assert_eq!(bytes(512.0), "512.0 B");
        assert_eq!(bytes(1.5 * 1024.0 * 1024.0 * 1024.0), "1.5 GiB");
        assert!(bytes(1e30).ends_with("EiB"));
        assert_eq!(duration(30.0), "30 s");
        assert_eq!(duration(3.0 * 86_400.0), "3 days");
        assert!(duration(1e20).contains("e"));
    }
}
