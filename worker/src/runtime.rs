//! Running episodes of a batch: the one function every transport's worker
//! calls, in-process threads and worker processes alike.
//!
//! An episode's result depends only on its spec, its policy snapshot, the
//! run's seed and the task: the action of a sampled episode comes from the
//! stream `(seed, trial, iteration, ACTION, episode)`, so a re-run or a
//! re-dispatched episode gives the same bits.
//!
//! A NaN or infinite reward or diagnostic from the task becomes
//! [`EpisodeFailure::NonFinite`] here, the one place every transport
//! shares, so that in-process runs and worker processes report it alike.

use curio_proto::{
    ActionMode, EpisodeBatch, EpisodeFailure, EpisodeOutcome, EpisodeResult, EpisodeSpec, Lease, LeasePolicy,
    PolicyId, PolicySnapshot, Purpose, StreamKey,
};

use crate::env::{Env, EpisodeInput, Outcome};

/// The hello a worker sends for `env`: its task id and dimensions, the
/// protocol version, how many episodes it runs at once, and the host it
/// runs on ([`host_name`]).
#[must_use]
pub fn hello(env: &dyn Env, worker_name: &str, capacity: u32, hardware: bool) -> curio_proto::Hello {
    curio_proto::Hello {
        protocol_version: curio_proto::wire::version::PROTOCOL_VERSION,
        worker_name: worker_name.to_owned(),
        host: host_name(),
        task_id: env.task_id().to_owned(),
        context_dim: env.context_dim() as u32,
        action_dim: env.action_dim() as u32,
        capacity,
        hardware,
        context_box: env.context_bounds().clone(),
        action_bounds: env.action_bounds().cloned(),
        episode_ms: 0,
        facts: Vec::new(),
    }
}
/// This machine's host name, for the hello: the kernel's
/// (`/proc/sys/kernel/hostname`), else `/etc/hostname`, else `"unknown"`;
/// cut to the protocol's name limit at a character boundary.
#[must_use]
pub fn host_name() -> String {
    use curio_proto::codec::limits::MAX_NAME_LEN;
    let read = |path: &str| {
        std::fs::read_to_string(path).ok().map(|s| s.trim().to_owned()).filter(|s| !s.is_empty())
    };
    let mut name = read("/proc/sys/kernel/hostname")
        .or_else(|| read("/etc/hostname"))
        .unwrap_or_else(|| "unknown".to_owned());
    let mut end = name.len().min(MAX_NAME_LEN);
    while !name.is_char_boundary(end) {
        end -= 1;
    }
    name.truncate(end);
    name
}

/// `0..n` cut into at most `parts` contiguous ranges of equal length (the
/// last one shorter), in order; empty for `n == 0`. How a batch or a lease
/// is split over threads.
#[must_use]
pub fn split_evenly(n: usize, parts: usize) -> Vec<std::ops::Range<usize>> {
    if n == 0 {
        return Vec::new();
    }
    let chunk = n.div_ceil(parts.clamp(1, n));
    (0..n).step_by(chunk).map(|start| start..(start + chunk).min(n)).collect()
}

use crate::sampling::Sampler;

/// Runs episodes of batches on one environment, caching one validated
/// sampler per policy snapshot of the current batch.
#[derive(Debug)]
pub struct EpisodeRunner {
    env: Box<dyn Env>,
    samplers: Vec<Option<Result<Sampler, String>>>,
    /// The run of the lease being run (empty for a batch).
    run_id: String,
}

impl EpisodeRunner {
    /// A runner on `env`.
    #[must_use]
    pub fn new(env: Box<dyn Env>) -> Self {
        Self { env, samplers: Vec::new(), run_id: String::new() }
    }

    /// The environment.
    #[must_use]
    pub fn env(&self) -> &dyn Env {
        self.env.as_ref()
    }

    /// Runs `specs` (episodes of `batch`) in order. Call [`reset`](Self::reset)
    /// before using a new batch.
    ///
    /// Every action is drawn first; the episodes that have one then go to
    /// the environment together ([`Env::rollout_batch`]), which may run
    /// them one by one or pipeline them.
    pub fn run(&mut self, batch: &EpisodeBatch, specs: &[EpisodeSpec]) -> Vec<EpisodeResult> {
        if self.samplers.len() != batch.policies.len() {
            self.samplers = vec![None; batch.policies.len()];
        }
        let mut results: Vec<Option<EpisodeResult>> = Vec::with_capacity(specs.len());
        let mut drawn: Vec<(usize, Vec<f64>)> = Vec::with_capacity(specs.len());
        for (i, spec) in specs.iter().enumerate() {
            match self.draw(batch, spec) {
                Ok(action) => {
                    drawn.push((i, action));
                    results.push(None);
                }
                Err(failure) => results.push(Some(EpisodeResult {
                    trial: spec.trial,
                    iteration: spec.iteration,
                    episode: spec.episode,
                    action: Vec::new(),
                    outcome: Err(failure),
                })),
            }
        }
        let outcomes = {
            let mut inputs: Vec<EpisodeInput<'_>> = drawn
                .iter_mut()
                .map(|(i, action)| {
                    let spec = &specs[*i];
                    EpisodeInput {
                        run_id: &self.run_id,
                        trial: spec.trial,
                        iteration: spec.iteration,
                        episode: spec.episode,
                        context: &spec.context,
                        action,
                    }
                })
                .collect();
            self.env.rollout_batch(&mut inputs)
        };
        for ((i, action), outcome) in drawn.into_iter().zip(outcomes) {
            results[i] = Some(finish(&specs[i], action, outcome));
        }
        results.into_iter().map(|r| r.expect("every episode has a result")).collect()
    }

    /// Runs every episode of a lease. Inline policies travel with the lease;
    /// `published` resolves the ones the learner sent earlier in a policy
    /// update. An episode whose policy cannot be resolved fails with
    /// [`EpisodeFailure::UnknownPolicy`], as does one naming a position the
    /// lease does not have.
    pub fn run_lease(
        &mut self,
        lease: &Lease,
        published: &dyn Fn(&PolicyId) -> Option<PolicySnapshot>,
    ) -> Vec<EpisodeResult> {
        self.run_lease_part(lease, 0..lease.episodes.len(), published)
    }

    /// Runs the episodes `range` of a lease, as [`run_lease`](Self::run_lease)
    /// would; a worker with several threads splits a lease this way. Only the
    /// policies those episodes name are resolved. A range beyond the lease
    /// is cut to it.
    pub fn run_lease_part(
        &mut self,
        lease: &Lease,
        range: std::ops::Range<usize>,
        published: &dyn Fn(&PolicyId) -> Option<PolicySnapshot>,
    ) -> Vec<EpisodeResult> {
        let end = range.end.min(lease.episodes.len());
        let part = &lease.episodes[range.start.min(end)..end];
        // Lease position of each policy the part needs → position in the
        // part's batch, in order of first use.
        let mut needed: Vec<u32> = Vec::new();
        for e in part {
            if !needed.contains(&e.policy) {
                needed.push(e.policy);
            }
        }
        let mut known = Vec::with_capacity(needed.len());
        let policies = needed
            .iter()
            .map(|&p| {
                let snapshot = match lease.policies.get(p as usize) {
                    Some(LeasePolicy::Inline(s)) => Some(s.clone()),
                    Some(LeasePolicy::Published(id)) => published(id),
                    None => None,
                };
                known.push(snapshot.is_some());
                // A placeholder that no episode runs: its results are
                // replaced by `UnknownPolicy` below.
                snapshot.unwrap_or_else(|| {
                    PolicySnapshot::Gaussian(curio_proto::GaussianSnapshot {
                        mean: Vec::new(),
                        chol: Vec::new(),
                    })
                })
            })
            .collect();
        let episodes: Vec<EpisodeSpec> = part
            .iter()
            .map(|e| EpisodeSpec {
                trial: lease.trial,
                iteration: lease.iteration,
                episode: e.episode,
                context: e.context.clone(),
                policy: needed.iter().position(|&p| p == e.policy).unwrap_or(0) as u32,
                mode: e.mode,
            })
            .collect();
        let batch = EpisodeBatch { seed: lease.seed, policies, episodes };
        self.reset();
        lease.run_id.clone_into(&mut self.run_id);
        let mut results = self.run(&batch, &batch.episodes);
        for ((r, spec), leased) in results.iter_mut().zip(&batch.episodes).zip(part) {
            if !known[spec.policy as usize] {
                r.action.clear();
                r.outcome = Err(EpisodeFailure::UnknownPolicy(leased.policy));
            }
        }
        results
    }

    /// Forgets the samplers of the previous batch.
    pub fn reset(&mut self) {
        self.samplers.clear();
    }

    /// The action of `spec`, or why none could be drawn.
    fn draw(&mut self, batch: &EpisodeBatch, spec: &EpisodeSpec) -> Result<Vec<f64>, EpisodeFailure> {
        let index = spec.policy as usize;
        let Some(policy) = batch.policies.get(index) else {
            return Err(EpisodeFailure::UnknownPolicy(spec.policy));
        };
        let env = self.env.as_ref();
        let sampler = self.samplers[index]
            .get_or_insert_with(|| Sampler::for_env(policy.clone(), env).map_err(|e| e.to_string()));
        let sampler = match sampler {
            Ok(s) => s,
            Err(e) => return Err(EpisodeFailure::Sampling(e.clone())),
        };
        let action = match spec.mode {
            ActionMode::Mean => sampler.mean(&spec.context),
            ActionMode::Sample => {
                let key =
                    StreamKey::new(batch.seed, spec.trial, spec.iteration, Purpose::ACTION, spec.episode);
                sampler.sample(&spec.context, &mut key.stream())
            }
        };
        action.map_err(|e| EpisodeFailure::Sampling(e.to_string()))
    }
}

/// The result of an episode that ran (or was refused) with `action`.
fn finish(
    spec: &EpisodeSpec,
    action: Vec<f64>,
    outcome: Result<Outcome, crate::env::EnvError>,
) -> EpisodeResult {
    let outcome = match outcome {
        Ok(outcome) => match non_finite(&outcome) {
            Some(what) => Err(EpisodeFailure::NonFinite(what)),
            None => Ok(EpisodeOutcome { reward: outcome.reward, diagnostics: outcome.values().to_vec() }),
        },
        Err(e) => Err(EpisodeFailure::Environment(e.to_string())),
    };
    EpisodeResult { trial: spec.trial, iteration: spec.iteration, episode: spec.episode, action, outcome }
}

/// Which number of `outcome` is NaN or infinite, if any: the reward first,
/// then the diagnostics in order, e.g. `"reward is NaN"` or `"diagnostic
/// distance is inf"`.
///
/// A task that returns one has given the episode's outcome (the same inputs
/// give it again), so every transport reports it as
/// [`EpisodeFailure::NonFinite`] from here and the learner keeps the episode
/// out of the update; a result carrying the number itself would be a
/// malformed message.
fn non_finite(outcome: &Outcome) -> Option<String> {
    if !outcome.reward.is_finite() {
        return Some(format!("reward is {}", outcome.reward));
    }
    outcome.diagnostics().find(|(_, v)| !v.is_finite()).map(|(name, v)| format!("diagnostic {name} is {v}"))
}

#[cfg(test)]
mod tests {
    use curio_proto::{GaussianSnapshot, PolicySnapshot};

    use super::*;
    use crate::make_env;

    fn batch() -> EpisodeBatch {
        let policy = PolicySnapshot::Gaussian(GaussianSnapshot {
            mean: vec![0.1, -0.2, 0.3],
            chol: vec![0.5, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.5],
        });
        let episodes = (0..6)
            .map(|e| EpisodeSpec {
                trial: 1,
                iteration: 2,
                episode: e,
                context: vec![0.1 * e as f64, -0.5],
                policy: if e == 5 { 7 } else { 0 },
                mode: if e == 4 { ActionMode::Mean } else { ActionMode::Sample },
            })
            .collect();
        EpisodeBatch { seed: 9, policies: vec![policy], episodes }
    }

    #[test]
    fn results_depend_only_on_the_spec() {
        let b = batch();
        let mut runner = EpisodeRunner::new(make_env("toy").unwrap());
        let all = runner.run(&b, &b.episodes);
        // The same episodes alone, in reverse order, on a fresh runner.
        let mut other = EpisodeRunner::new(make_env("toy").unwrap());
        let mut reversed: Vec<EpisodeSpec> = b.episodes.clone();
        reversed.reverse();
        let mut again = other.run(&b, &reversed);
        again.reverse();
        assert_eq!(all, again);
        assert_eq!(all[4].action, vec![0.1, -0.2, 0.3], "mean mode runs the mean");
        assert_ne!(all[0].action, all[1].action);
        assert_eq!(all[5].outcome, Err(EpisodeFailure::UnknownPolicy(7)));
        assert!(all[..5].iter().all(|r| r.finite_reward().is_some()));
    }

    #[test]
    fn a_lease_runs_like_the_batch_it_came_from() {
        use curio_proto::{LeaseId, LeasedEpisode};
        let b = batch();
        let lease = Lease {
            lease_id: LeaseId(4),
            run_id: "r".into(),
            seed: b.seed,
            trial: 1,
            iteration: 2,
            policies: vec![LeasePolicy::Published(PolicyId {
                trial: 1,
                iteration: 2,
                index: 0,
                publication: 5,
            })],
            episodes: b.episodes[..5]
                .iter()
                .map(|e| LeasedEpisode {
                    episode: e.episode,
                    context: e.context.clone(),
                    policy: 0,
                    mode: e.mode,
                })
                .collect(),
            deadline_ms: 1000,
        };
        let direct = EpisodeRunner::new(make_env("toy").unwrap()).run(&b, &b.episodes[..5]);
        let mut runner = EpisodeRunner::new(make_env("toy").unwrap());
        let resolved = runner.run_lease(&lease, &|id| (id.index == 0).then(|| b.policies[0].clone()));
        assert_eq!(resolved, direct);
        let resolve = |id: &PolicyId| (id.index == 0).then(|| b.policies[0].clone());
        let mut parts = runner.run_lease_part(&lease, 0..2, &resolve);
        parts.extend(runner.run_lease_part(&lease, 2..99, &resolve));
        assert_eq!(parts, direct, "a lease split into parts runs like the whole");
        assert!(runner.run_lease_part(&lease, 7..9, &resolve).is_empty());
        let mut out_of_lease = lease.clone();
        out_of_lease.episodes[1].policy = 3;
        let r = runner.run_lease(&out_of_lease, &resolve);
        assert_eq!(r[1].outcome, Err(EpisodeFailure::UnknownPolicy(3)));
        assert_eq!(r[0], direct[0]);
        let missing = runner.run_lease(&lease, &|_| None);
        assert!(
            missing.iter().all(|r| r.outcome == Err(EpisodeFailure::UnknownPolicy(0)) && r.action.is_empty())
        );
    }

    #[test]
    #[allow(clippy::single_range_in_vec_init)] // a list of one range is meant
    fn batches_split_evenly_into_contiguous_parts() {
        assert_eq!(split_evenly(10, 3), [0..4, 4..8, 8..10]);
        assert_eq!(split_evenly(2, 5), [0..1, 1..2]);
        assert_eq!(split_evenly(7, 1), [0..7]);
        assert_eq!(split_evenly(7, 0), [0..7]);
        assert!(split_evenly(0, 4).is_empty());
    }

    #[test]
    fn a_non_finite_reward_or_diagnostic_is_a_failed_episode_with_its_action() {
        let mut b = batch();
        b.episodes.truncate(4);
        b.episodes[1].context = vec![0.7, 0.0]; // NaN reward
        b.episodes[2].context = vec![0.0, -0.9]; // infinite distance
        let mut runner = EpisodeRunner::new(make_env("toy-non-finite").unwrap());
        let got = runner.run(&b, &b.episodes);
        let plain = EpisodeRunner::new(make_env("toy").unwrap()).run(&b, &b.episodes);
        assert_eq!(got[0], plain[0]);
        assert_eq!(got[3], plain[3]);
        assert_eq!(got[1].outcome, Err(EpisodeFailure::NonFinite("reward is NaN".into())));
        assert_eq!(got[2].outcome, Err(EpisodeFailure::NonFinite("diagnostic distance is inf".into())));
        assert_eq!((&got[1].action, &got[2].action), (&plain[1].action, &plain[2].action));
    }

    #[test]
    fn a_snapshot_of_the_wrong_task_fails_every_episode_cleanly() {
        let b = batch();
        let mut runner = EpisodeRunner::new(make_env("reaching").unwrap());
        let results = runner.run(&b, &b.episodes[..2]);
        assert!(results.iter().all(|r| matches!(r.outcome, Err(EpisodeFailure::Sampling(_)))));
    }
}
